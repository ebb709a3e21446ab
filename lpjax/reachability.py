"""A proof that a scenario's goal cannot be reached (or no verdict), before any solve.

The planner's local NLP solver cannot prove that no safe path exists: on a goal
enclosed by obstacles it just fails (a QP failure, an unconverged restoration).
:func:`reachability` looks for a *certificate* of infeasibility instead, cheap and
sound:

1. **The robot holds a ball.** Every pose of the robot body contains the ball of
   radius ``rho`` around its centre: ``rho = min(sigma)`` for an Lp cuboid with
   p >= 2 (``||a||_p <= ||a||_2``), ``min(sigma) 3^(1/2 - 1/p)`` for 1 <= p < 2, and
   for a bendable robot with ``|kappa| <= K`` the straight value divided by
   ``1 + K rho`` (the unbend map stretches lengths by at most ``1 / (1 - K |v|)``
   within ``|v| < 1 / K``, so the image of the ball ``|v| <= rho / (1 + K rho)``
   stays inside the straight body's ball).
2. **Each obstacle holds a box.** The Lp body with half-lengths ``sigma`` contains
   the box ``sigma 3^(-1/p)`` (if every ``a_i <= 3^(-1/p)`` then
   ``sum a_i^p <= 1``), for the model and exponent the planner uses.
3. **So the centre keeps away from the boxes.** A safe pose has
   ``dist(centre, box_j) >= rho`` for every obstacle. On a grid of cubic voxels
   (half-diagonal ``h``) a voxel whose centre has ``dist(c, box_j) + h < rho`` for
   some ``j`` holds no admissible centre: it is *blocked*.
4. **Connectivity.** A continuous path of admissible centres only crosses
   unblocked voxels, and consecutive voxels share a face, an edge or a corner
   (26-connectivity). The grid is surrounded by one layer of free voxels, so
   paths that leave the grid are accounted for. If the start and goal centres
   lie in different 26-connected components of the unblocked voxels, **no safe
   path exists** (for any orientation and bending history), and the verdict is a
   proof, not a heuristic.

When the components are the same the result says nothing about feasibility (the
robot is larger than its ball, and may not turn in a corridor): ``reachable`` is
then ``None``, never ``True``.

The same kind of grid also gives the planner a *guess* (not a proof):
:func:`corridor_path` searches the voxels outside the obstacles' own Lp models grown
by the robot's smallest half-length for a path from start to goal, the start of
last resort when every straight-line detour collides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry.shapes import BentCuboid, Cuboid, max_valid_curvature
from .scenarios.model import Scenario

#: default largest number of voxels of the grid (the voxel grows to stay below)
MAX_VOXELS = 2_000_000


@dataclass(frozen=True)
class Reachability:
    """Outcome of :func:`reachability`.

    Attributes:
        reachable: ``False`` when the goal is proven unreachable; ``None`` otherwise
            (no verdict: the test is one-sided).
        reason: one line: the proof when unreachable, else why there is no verdict.
        radius: the ball radius ``rho`` every robot pose contains.
        voxel: edge length of the voxels.
        grid: grid shape (without the free outer layer).
        blocked: number of blocked voxels.
        enclosing: names of the obstacles whose blocked voxels border the goal's
            component (empty unless unreachable).
    """

    reachable: bool | None
    reason: str
    radius: float
    voxel: float
    grid: tuple[int, int, int]
    blocked: int
    enclosing: tuple[str, ...] = field(default_factory=tuple)


def robot_ball_radius(shape: Cuboid | BentCuboid, max_abs_curvature: float = 0.0) -> float:
    """Radius of a ball around the centre that every pose of ``shape`` contains.

    With ``max_abs_curvature = K > 0`` the radius holds for the body bent to any
    curvature with ``|kappa| <= K`` (module docstring, item 1).
    """
    sigma = np.asarray(shape.half_lengths, dtype=np.float64)
    p = float(np.asarray(shape.p))
    r = float(np.min(sigma)) * (1.0 if p >= 2.0 else 3.0 ** (0.5 - 1.0 / p))
    k = float(max_abs_curvature)
    if not (k >= 0.0 and math.isfinite(k)):
        raise ValueError(f"max_abs_curvature: expected a finite number >= 0, got {k!r}")
    return r / (1.0 + k * r)


def _box_distance(pts: np.ndarray, centre: np.ndarray, rot: np.ndarray, half: np.ndarray):
    """Euclidean distance from points (k, 3) to a rotated box (0 inside)."""
    local = (pts - centre) @ rot  # rot: columns = box axes in the world frame
    excess = np.maximum(np.abs(local) - half, 0.0)
    return np.sqrt(np.sum(excess * excess, axis=-1))


def reachability(
    scenario: Scenario, p: float | None = None, max_voxels: int = MAX_VOXELS
) -> Reachability:
    """Try to prove that no safe path joins the scenario's start and goal.

    Args:
        scenario: a loaded :class:`~lpjax.scenarios.model.Scenario`.
        p: the Lp exponent of the obstacle models (default: the file's), as in
            :meth:`~lpjax.scenarios.model.Scenario.build_obstacles`.
        max_voxels: bound on the grid size; the voxel is ``rho / 4`` or larger so
            that the grid stays below it (a coarser grid only weakens the test).

    Returns:
        :class:`Reachability`; ``reachable is False`` is a proof (module docstring).
    """
    import scipy.ndimage as ndi

    if not (isinstance(max_voxels, int) and max_voxels >= 1000):
        raise ValueError(f"max_voxels: expected an integer >= 1000, got {max_voxels!r}")
    rs = scenario.robot
    robot = scenario.build_robot(curvature=0.0, p=p)
    if rs.bendable:
        lo, hi = rs.curvature_bounds
        k_max = max(abs(float(lo)), abs(float(hi)))
        k_max = min(k_max, max_valid_curvature(np.asarray(robot.half_lengths)))
    else:
        k_max = 0.0
    rho = robot_ball_radius(robot, k_max)

    boxes, names = [], []
    for spec, (shape, pose) in zip(scenario.obstacles, scenario.build_obstacles(p), strict=True):
        if not isinstance(shape, Cuboid):  # any other body: left out (weakens the test only)
            continue
        sigma = np.asarray(shape.half_lengths, dtype=np.float64)
        po = float(np.asarray(shape.p))
        rot = np.asarray(pose.rotation_matrix(), dtype=np.float64)
        boxes.append((np.asarray(pose.position, dtype=np.float64), rot, sigma * 3.0 ** (-1.0 / po)))
        names.append(spec.name)
    start = np.asarray(scenario.start.build().position, dtype=np.float64)
    goal = np.asarray(scenario.goal.build().position, dtype=np.float64)

    # grid over start, goal and every obstacle's box grown by rho (outside it nothing
    # is blocked), plus two voxels
    lo_pts = [start, goal] + [c - (np.abs(r) @ h) - rho for c, r, h in boxes]
    hi_pts = [start, goal] + [c + (np.abs(r) @ h) + rho for c, r, h in boxes]
    lo = np.min(np.stack(lo_pts), axis=0)
    hi = np.max(np.stack(hi_pts), axis=0)
    extent = hi - lo
    s = rho / 4.0
    vol = float(np.prod(extent + 4.0 * s))
    if vol / s**3 > max_voxels:
        s = (vol / max_voxels) ** (1.0 / 3.0)
    lo = lo - 2.0 * s
    shape3 = tuple(int(math.ceil(e / s)) + 4 for e in extent)
    h = 0.5 * math.sqrt(3.0) * s

    axes = [lo[i] + s * (np.arange(shape3[i]) + 0.5) for i in range(3)]
    owner = np.full(shape3, -1, dtype=np.int32)
    for j, (c, r, hb) in enumerate(boxes):
        # only the voxels within the box's bounding box grown by rho can be blocked
        reach = np.abs(r) @ hb + rho
        i0 = np.clip(np.floor((c - reach - lo) / s).astype(int), 0, np.array(shape3))
        i1 = np.clip(np.ceil((c + reach - lo) / s).astype(int) + 1, 0, np.array(shape3))
        sub = np.stack(
            np.meshgrid(*[axes[i][i0[i] : i1[i]] for i in range(3)], indexing="ij"), axis=-1
        )
        blocked = _box_distance(sub.reshape(-1, 3), c, r, hb).reshape(sub.shape[:3]) + h < rho
        view = owner[i0[0] : i1[0], i0[1] : i1[1], i0[2] : i1[2]]
        view[blocked & (view < 0)] = j
    free = np.pad(owner < 0, 1, constant_values=True)  # the free outer layer
    n_blocked = int(np.sum(owner >= 0))
    labels, _ = ndi.label(free, structure=np.ones((3, 3, 3), dtype=bool))

    def cell(x: np.ndarray) -> tuple[int, int, int]:
        idx = np.floor((x - lo) / s).astype(int) + 1  # +1: the padding layer
        return tuple(int(i) for i in idx)

    ls, lg = labels[cell(start)], labels[cell(goal)]
    common = {"radius": rho, "voxel": s, "grid": shape3, "blocked": n_blocked}
    if ls == 0 or lg == 0:
        return Reachability(
            None, "no verdict: the start or goal voxel is blocked (grid too coarse)", **common
        )
    if ls == lg:
        return Reachability(
            None,
            "no verdict: start and goal are connected on the voxel grid (the test can only "
            "prove unreachability)",
            **common,
        )
    comp = labels == lg
    ring = ndi.binary_dilation(comp, structure=np.ones((3, 3, 3), dtype=bool)) & ~free
    touching = np.unique(np.pad(owner, 1, constant_values=-1)[ring])
    enclosing = tuple(names[j] for j in touching if j >= 0)
    reason = (
        "goal unreachable (proof): every robot pose contains a ball of radius "
        f"{rho:.4g} about its centre, so the centre must keep that distance from each "
        f"obstacle's inscribed box; on a {shape3[0]}x{shape3[1]}x{shape3[2]} grid of "
        f"{s:.3g} voxels the goal lies in a pocket of {int(comp.sum())} voxels cut off "
        f"from the start by {', '.join(enclosing) or 'the obstacles'}"
    )
    return Reachability(False, reason, enclosing=enclosing, **common)


#: default largest number of voxels of the corridor search grid
CORRIDOR_VOXELS = 400_000

_NEIGHBOURS = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if i or j or k]
)


def _lp_level(local: np.ndarray, half: np.ndarray, p: float) -> np.ndarray:
    """``||local / half||_p`` for points (k, 3), scaled by the largest entry (no overflow)."""
    a = np.abs(local) / half
    m = np.max(a, axis=-1)
    safe = np.where(m > 0, m, 1.0)
    return m * np.sum((a / safe[:, None]) ** p, axis=-1) ** (1.0 / p)


def corridor_path(
    scenario: Scenario,
    p: float | None = None,
    inflate: float | None = None,
    max_voxels: int = CORRIDOR_VOXELS,
) -> np.ndarray | None:
    """A polyline of robot centres from start to goal around the obstacles, or None.

    A breadth-first search (26-connected voxels) for the fewest-voxel path of a point
    that keeps out of every obstacle body (its own Lp model at exponent ``p``) grown by
    ``inflate`` (default: the robot's smallest half-length, so that the robot's
    thickness passes; its length and orientation are ignored). It is a *guess*, not a
    proof of anything: it gives the planner's penalty phase a start in the right
    homotopy class where the straight line and its detours around single obstacles do
    not (a U-turn around a pillar behind a divider). Obstacles of every kind count
    (ellipsoids and spheres too), with the inflated body ``||x / (sigma + r)||_p < 1``.

    The voxel path is then shortened by string pulling (each vertex joined straight to
    the farthest later voxel whose segment, sampled at half a voxel, stays clear).

    Returns:
        (k, 3) points from the start to the goal position, at most half a voxel apart:
        samples of the segments found clear and, where no longer segment was clear,
        the midpoint of the step between two neighbouring free voxels (which may graze
        a grown body by a fraction of a voxel); None when no path exists on the grid
        (or the start or goal is inside a grown body).
    """
    if not (isinstance(max_voxels, int) and max_voxels >= 1000):
        raise ValueError(f"max_voxels: expected an integer >= 1000, got {max_voxels!r}")
    robot = scenario.build_robot(curvature=0.0, p=p)
    r = float(np.min(np.asarray(robot.half_lengths))) if inflate is None else float(inflate)
    if not (r >= 0.0 and math.isfinite(r)):
        raise ValueError(f"inflate: expected a finite number >= 0, got {inflate!r}")
    bodies = []
    for shape, pose in scenario.build_obstacles(p):
        half = np.asarray(shape.half_lengths, dtype=np.float64) + r
        rot = np.asarray(pose.rotation_matrix(), dtype=np.float64)
        bodies.append((np.asarray(pose.position, dtype=np.float64), rot, half, float(shape.p)))
    start = np.asarray(scenario.start.build().position, dtype=np.float64)
    goal = np.asarray(scenario.goal.build().position, dtype=np.float64)
    lo_pts = [start, goal] + [c - np.abs(rot) @ h for c, rot, h, _ in bodies]
    hi_pts = [start, goal] + [c + np.abs(rot) @ h for c, rot, h, _ in bodies]
    lo, hi = np.min(np.stack(lo_pts), 0), np.max(np.stack(hi_pts), 0)
    s = max(r / 3.0, 1e-3)
    vol = float(np.prod(hi - lo + 4.0 * s))
    if vol / s**3 > max_voxels:
        s = (vol / max_voxels) ** (1.0 / 3.0)
    lo = lo - 2.0 * s  # two free layers around everything: paths may go round
    shape3 = tuple(int(math.ceil(e / s)) + 4 for e in hi - lo)
    axes = [lo[i] + s * (np.arange(shape3[i]) + 0.5) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    free = np.ones(pts.shape[0], dtype=bool)
    for c, rot, h, po in bodies:
        free &= _lp_level((pts - c) @ rot, h, po) >= 1.0
    # one blocked layer outside the grid: the search stays inside
    free = np.pad(free.reshape(shape3), 1, constant_values=False)
    dims = free.shape
    strides = np.array([dims[1] * dims[2], dims[2], 1])
    offsets = _NEIGHBOURS @ strides

    def cell(x: np.ndarray) -> int:
        idx = np.clip(np.floor((x - lo) / s).astype(int), 0, np.array(shape3) - 1) + 1
        return int(idx @ strides)

    flat = free.reshape(-1)
    i_s, i_g = cell(start), cell(goal)
    if not (flat[i_s] and flat[i_g]):
        return None
    parent = np.full(flat.size, -1, dtype=np.int64)
    parent[i_s] = i_s
    front = np.array([i_s])
    while front.size and parent[i_g] < 0:
        nb = (front[:, None] + offsets[None, :]).reshape(-1)
        src = np.repeat(front, offsets.size)
        ok = flat[nb] & (parent[nb] < 0)
        nb, src = nb[ok], src[ok]
        nb, first = np.unique(nb, return_index=True)
        parent[nb] = src[first]
        front = nb
    if parent[i_g] < 0:
        return None
    chain = [i_g]
    while chain[-1] != i_s:
        chain.append(int(parent[chain[-1]]))
    idx = np.stack(np.unravel_index(np.array(chain[::-1]), dims), -1) - 1
    cells = lo[None, :] + s * (idx + 0.5)
    cells[0], cells[-1] = start, goal

    def segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        k = max(2, int(math.ceil(2.0 * np.linalg.norm(b - a) / s)) + 1)
        return a[None] + np.linspace(0.0, 1.0, k)[:, None] * (b - a)[None]

    def clear(pts: np.ndarray) -> bool:
        return all(
            bool(np.all(_lp_level((pts - c) @ rot, h, po) >= 1.0)) for c, rot, h, po in bodies
        )

    # string pulling: from each vertex straight to the farthest cell in sight (the
    # breadth-first path is fewest-voxel, not shortest: it zigzags between diagonals)
    verts, i = [0], 0
    last = cells.shape[0] - 1
    while i < last:
        j = last
        while j > i + 1 and not clear(segment(cells[i], cells[j])[1:-1]):
            j -= 1
        verts.append(j)
        i = j
    parts = [segment(cells[a], cells[b])[:-1] for a, b in zip(verts[:-1], verts[1:], strict=True)]
    return np.concatenate([*parts, goal[None]])
