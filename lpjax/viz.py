"""Figures and animation for lpjax: shapes, scenarios, planned paths, convergence, benchmarks.

Every ``plot_*`` function returns a :class:`matplotlib.figure.Figure` and, given
``path``, also writes it as a PNG (atomically, :func:`lpjax.io.save_figure`).
:func:`animate` writes a GIF. The backend is whatever matplotlib is configured
with; scripts and the CLI use Agg.

Colours follow the paper's Figures 5 and 6: the obstacles are red, the robot is
blue at the start and green at the goal, black (translucent) in between, and the
path of the robot's centre is a blue curve. In the normal-vector panels the
robot's outward normal at the closest point is blue and the obstacle's is red.

The functions take a plan result duck-typed as :class:`lpjax.planner.PlanResult`
(``trajectory``, ``collocation``, ``history``, ``scenario``) or the
:class:`SavedResult` that :func:`load_result` reads back from a result folder.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from . import io as _io
from .geometry import BentCuboid, Cuboid
from .geometry.shapes import max_valid_curvature
from .trajectory.transcription import usable_curvature_range

START_COLOR = "#1f4fd8"
GOAL_COLOR = "#1e9e3a"
OBSTACLE_COLOR = "#d62728"
BODY_COLOR = "#222222"
PATH_COLOR = "#1f4fd8"
ROBOT_NORMAL_COLOR = "#1f4fd8"
OBSTACLE_NORMAL_COLOR = "#d62728"

#: File names written by :func:`save_result_figures`.
FIGURE_FILES = {
    "snapshots": "snapshots.png",
    "normals": "normals.png",
    "controls": "controls.png",
    "convergence": "convergence.png",
    "animation": "animation.gif",
}


# --------------------------------------------------------------------------- data


@dataclass
class SavedTrajectory:
    """Dense trajectory arrays (see DESIGN.md "Public names")."""

    t: np.ndarray  # (K,)
    position: np.ndarray  # (K, 3)
    quaternion: np.ndarray  # (K, 4) wxyz
    curvature: np.ndarray  # (K,)
    speed: np.ndarray | None = None  # (K,)
    omega: np.ndarray | None = None  # (K, 3)


@dataclass
class SavedCollocation:
    """Per-collocation-point collision data (robot frame points, world normals)."""

    t: np.ndarray  # (N,)
    closest_points: np.ndarray  # (N, n_obs, 3) robot frame
    clearance: np.ndarray | None = None  # (N, n_obs)
    normals_robot: np.ndarray | None = None  # (N, n_obs, 3) world
    normals_obstacle: np.ndarray | None = None  # (N, n_obs, 3) world
    multipliers: np.ndarray | None = None


@dataclass
class SavedResult:
    """A plan result read back from ``result.json`` + ``trajectory.npz``."""

    scenario: Any
    trajectory: SavedTrajectory
    collocation: SavedCollocation | None = None
    history: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)

    def __getattr__(self, name: str) -> Any:
        # result.status, result.cost, ... come from result.json
        summary = self.__dict__.get("summary", {})
        if name in summary:
            return summary[name]
        raise AttributeError(name)


def _first(d: dict[str, np.ndarray], *keys: str) -> np.ndarray | None:
    for k in keys:
        if k in d:
            return np.asarray(d[k])
    return None


def load_result(out_dir: str | os.PathLike[str], scenario: Any = None) -> SavedResult:
    """Read a result folder written by ``lpjax solve`` / ``PlanResult.save``.

    Reads ``result.json`` and ``trajectory.npz`` (``allow_pickle=False``). The
    scenario is, in order: the ``scenario`` argument, ``scenario.toml`` in the
    folder (a copy written by ``lpjax solve``), or the built-in named in
    ``result.json``.

    Raises:
        lpjax.io.InputError: a missing or malformed file, naming it.
    """
    from .scenarios import load_scenario

    d = Path(out_dir)
    if not d.is_dir():
        raise _io.InputError(f"{d}: no such folder (expected result.json and trajectory.npz)")
    summary = _io.read_json(d / "result.json")
    if not isinstance(summary, dict):
        raise _io.InputError(f"{d / 'result.json'}: expected a JSON object")
    arrays = _io.load_npz(d / "trajectory.npz")
    npz = d / "trajectory.npz"
    for k in ("t", "position", "quaternion"):
        if k not in arrays:
            raise _io.InputError(f"{npz}: missing array {k!r}; has {', '.join(sorted(arrays))}")
    t = arrays["t"]
    k_len = t.shape[0] if t.ndim == 1 else -1
    shapes = {"t": (k_len,), "position": (k_len, 3), "quaternion": (k_len, 4)}
    for k, shp in shapes.items():
        if arrays[k].shape != shp or k_len < 2:
            raise _io.InputError(
                f"{npz}: array {k!r} has shape {arrays[k].shape}; expected {shp} with K >= 2"
            )
    curv = _first(arrays, "curvature")
    traj = SavedTrajectory(
        t=t,
        position=arrays["position"],
        quaternion=arrays["quaternion"],
        curvature=np.zeros_like(t) if curv is None else curv,
        speed=_first(arrays, "speed", "u"),
        omega=_first(arrays, "omega"),
    )
    colloc = None
    cp = _first(arrays, "collocation_closest_points", "closest_points")
    ct = _first(arrays, "collocation_t", "t_collocation")
    if cp is not None and ct is not None:
        colloc = SavedCollocation(
            t=ct,
            closest_points=cp,
            clearance=_first(arrays, "collocation_clearance", "clearance"),
            normals_robot=_first(arrays, "collocation_normals_robot", "normals_robot"),
            normals_obstacle=_first(arrays, "collocation_normals_obstacle", "normals_obstacle"),
            multipliers=_first(arrays, "collocation_multipliers", "multipliers"),
        )
    if scenario is None:
        toml = d / "scenario.toml"
        if toml.is_file():
            scenario = load_scenario(toml)
        else:
            sc = summary.get("scenario")
            name = sc.get("name") if isinstance(sc, dict) else sc
            if not isinstance(name, str):
                raise _io.InputError(
                    f"{d}: no scenario.toml and result.json names no scenario; pass one"
                )
            scenario = load_scenario(name)
    history = summary.get("history") or []
    if not isinstance(history, list):
        history = []
    return SavedResult(scenario, traj, colloc, [h for h in history if isinstance(h, dict)], summary)


# --------------------------------------------------------------------------- helpers


def _np(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def quat_to_matrix_np(q: Any) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) wxyz (NumPy)."""
    q = _np(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _world(grid: np.ndarray, position: Any, quaternion: Any) -> np.ndarray:
    """Body-frame points (..., 3) -> world, R v + t."""
    r = quat_to_matrix_np(quaternion)
    return grid @ r.T + _np(position)


def _pose_at(traj: Any, t: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, quaternion (normalised lerp, sign-aligned) and curvature at times t."""
    tt = _np(traj.t)
    t = np.clip(_np(t), tt[0], tt[-1])
    pos = np.stack([np.interp(t, tt, _np(traj.position)[:, i]) for i in range(3)], -1)
    q = _np(traj.quaternion).copy()
    # neighbouring samples on the same hemisphere, so that interpolation is short
    flip = np.cumprod(np.where(np.sum(q[1:] * q[:-1], axis=-1) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]
    qi = np.stack([np.interp(t, tt, q[:, i]) for i in range(4)], -1)
    qi /= np.linalg.norm(qi, axis=-1, keepdims=True)
    k = np.interp(t, tt, _np(traj.curvature)) if traj.curvature is not None else np.zeros_like(t)
    return pos, qi, k


def _final_p(result: Any) -> float | None:
    for name in ("p", "p_final", "final_p"):
        v = getattr(result, name, None)
        if isinstance(v, (int, float)) and math.isfinite(v):
            return float(v)
    hist = getattr(result, "history", None) or []
    if hist and isinstance(hist[-1], dict) and "stage_p" in hist[-1]:
        try:
            return float(hist[-1]["stage_p"])
        except (TypeError, ValueError):
            return None
    return None


_SURFACE_JIT: dict[int, Any] = {}


def surface_grid(shape: Any, n: int) -> np.ndarray:
    """``shape.surface_grid(n)`` as NumPy, jit-compiled once per shape type and n.

    The shape is a pytree whose sizes, curvature and p are traced leaves, so new
    values (a new curvature for every animation frame) reuse the compiled code.
    """
    import jax

    fn = _SURFACE_JIT.get(n)
    if fn is None:
        fn = _SURFACE_JIT[n] = jax.jit(lambda sh: sh.surface_grid(n))
    return np.asarray(fn(shape), dtype=np.float64)


class _RobotSurfaces:
    """Robot surface grids in the body frame, cached by curvature (for snapshots)."""

    def __init__(self, scenario: Any, p: float | None, n: int):
        self.scenario, self.p, self.n = scenario, p, n
        shape = scenario.robot.shape
        self.bendable = shape.kind == "bent_cuboid"
        if self.bendable:
            pp = shape.p if p is None else p
            probe = scenario.build_robot(curvature=0.0, p=pp)
            self.kmax = max_valid_curvature(np.asarray(probe.half_lengths)) * (1 - 1e-6)
        self._cache: dict[float, np.ndarray] = {}

    def grid(self, kappa: float) -> np.ndarray:
        if not self.bendable:
            kappa = 0.0
        k = float(np.clip(round(float(kappa), 4), -self.kmax, self.kmax)) if self.bendable else 0.0
        if k not in self._cache:
            robot = self.scenario.build_robot(curvature=k, p=self.p)
            self._cache[k] = surface_grid(robot, self.n)
        return self._cache[k]


def _obstacle_grids(scenario: Any, p: float | None, n: int) -> list[np.ndarray]:
    out = []
    for shape, pose in scenario.build_obstacles(p=p):
        out.append(_world(surface_grid(shape, n), pose.position, pose.quaternion))
    return out


_LIGHT = np.array([-0.45, -0.55, 0.70]) / np.linalg.norm([-0.45, -0.55, 0.70])


class _Surfaces:
    """Quads of several bodies gathered into one Poly3DCollection.

    One collection sorts its polygons by depth individually, so overlapping bodies
    occlude each other correctly; separate plot_surface calls are sorted only as
    whole collections and draw back faces over front ones.

    Horizontal slabs under or over all the robot bodies (floors, ceilings) are
    drawn nearly transparent so that they do not hide the robot.
    """

    def __init__(self) -> None:
        self.items: list[tuple[np.ndarray, str, float, bool]] = []

    def add(self, grid: np.ndarray, color: str, alpha: float, obstacle: bool = False) -> None:
        self.items.append((_np(grid), color, alpha, obstacle))

    @staticmethod
    def _quads(g: np.ndarray, color: str, alpha: float) -> tuple[np.ndarray, np.ndarray]:
        quads = np.stack([g[:, :-1, :-1], g[:, 1:, :-1], g[:, 1:, 1:], g[:, :-1, 1:]], axis=-2)
        quads = quads.reshape(-1, 4, 3)
        nrm = np.cross(quads[:, 2] - quads[:, 0], quads[:, 3] - quads[:, 1])
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-300)
        # two-sided Lambert shading: face orientation differs between patches
        shade = 0.35 + 0.65 * np.abs(nrm @ _LIGHT)
        rgb = np.asarray(matplotlib.colors.to_rgb(color))
        rgba = np.concatenate([shade[:, None] * rgb, np.full((len(quads), 1), alpha)], axis=1)
        return quads, rgba

    def _slab(self, g: np.ndarray) -> bool:
        """A horizontal slab (floor, ceiling) under or over all the robot bodies."""
        bodies = [b for b, _, _, obstacle in self.items if not obstacle]
        if not bodies:
            return False
        core = np.concatenate([b.reshape(-1, 3) for b in bodies])
        c_lo, c_hi = core.min(0), core.max(0)
        pts = g.reshape(-1, 3)
        lo, hi = pts.min(0), pts.max(0)
        span = hi - lo
        thin = span[2] < 0.2 * min(span[0], span[1])
        covers = np.all(lo[:2] <= c_lo[:2]) and np.all(hi[:2] >= c_hi[:2])
        return bool(thin and covers)

    def draw(self, ax: Any, clip: bool = True) -> Any:
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        if not self.items:
            return None
        polys, colors = [], []
        for g, color, alpha, obstacle in self.items:
            if obstacle and self._slab(g):
                alpha = min(alpha, 0.06)
            q, c = self._quads(g, color, alpha)
            polys.append(q)
            colors.append(c)
        col = Poly3DCollection(
            np.concatenate(polys),
            facecolors=np.concatenate(colors),
            edgecolors="none",
            linewidths=0.0,
            antialiased=False,
            zorder=1,
        )
        ax.add_collection3d(col, axlim_clip=clip)
        return col


def _auto_elev(core: Iterable[np.ndarray], elev: float | None) -> float:
    """A view from higher up when the robot moves in a horizontal plane, else 22 deg.

    "Horizontal" means the robot bodies (start, goal, snapshots) span little in z
    compared with both x and y: a corridor or room seen from above. Motion along
    one horizontal line (through a wall) is better seen from the side.
    """
    if elev is not None:
        return elev
    pts = np.concatenate([np.reshape(c, (-1, 3)) for c in core])
    span = np.ptp(pts, axis=0)
    return 55.0 if span[2] < 0.3 * min(span[0], span[1]) else 22.0


def _draw_grid(ax: Any, grid: np.ndarray, color: str, alpha: float, clip: bool = True) -> Any:
    surf = _Surfaces()
    surf.add(grid, color, alpha)
    return surf.draw(ax, clip)


def _view_box(core: Iterable[np.ndarray], extra: Iterable[np.ndarray], pad: float):
    """Axis box: the core points (padded), widened by the extra points within 50%."""
    core_pts = np.concatenate([c.reshape(-1, 3) for c in core])
    lo, hi = core_pts.min(0) - pad, core_pts.max(0) + pad
    size = float(np.max(hi - lo))
    elo, ehi = lo - 0.5 * size, hi + 0.5 * size
    for e in extra:
        pts = e.reshape(-1, 3)
        lo = np.minimum(lo, np.maximum(pts.min(0), elo))
        hi = np.maximum(hi, np.minimum(pts.max(0), ehi))
    return lo, hi


def set_equal_3d(ax: Any, lo: Any, hi: Any) -> None:
    """Limits [lo, hi] per axis with one length scale on all three (set_box_aspect)."""
    lo, hi = _np(lo), _np(hi)
    span = np.maximum(hi - lo, 1e-9)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(span / span.max()))
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")


def _figure(path: str | os.PathLike[str] | None, fig: Figure) -> Figure:
    if path is not None:
        _io.save_figure(fig, path)
    return fig


def _new_3d(figsize=(7.0, 6.0)) -> tuple[Figure, Any]:
    fig = plt.figure(figsize=figsize)
    ax = fig.add_subplot(projection="3d")
    # surfaces are depth-sorted inside one collection; lines and arrows are drawn
    # on top of them so that the path and the normals stay visible
    ax.computed_zorder = False
    return fig, ax


def _snapshot_indices(k: int, n: int) -> np.ndarray:
    return np.unique(np.linspace(0, k - 1, max(n, 2)).round().astype(int))


# --------------------------------------------------------------------------- geometry


def plot_shapes(
    half_lengths: Sequence[float] = (2.0, 1.0, 1.0),
    p_values: Sequence[float] = (2.0, 4.0, 10.0, 200.0),
    curvature: float = 0.3927,
    *,
    n: int = 24,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Gallery of Lp models (paper Figures 2-4): cuboids and bent cuboids at several p.

    Top row: ``Cuboid(half_lengths, p)``; bottom row: ``BentCuboid(half_lengths,
    curvature, p)`` with the real bent box's corners (red dots) for comparison.
    """
    cols = len(p_values)
    fig = plt.figure(figsize=(3.2 * cols, 6.4))
    hl = _np(half_lengths)
    for j, p in enumerate(p_values):
        for row, shape in enumerate((Cuboid(hl, p), BentCuboid(hl, curvature, max(float(p), 1.0)))):
            ax = fig.add_subplot(2, cols, row * cols + j + 1, projection="3d")
            ax.computed_zorder = False
            g = surface_grid(shape, n)
            _draw_grid(ax, g, "#3b6fd8", 1.0, clip=False)
            c = _np(shape.corners())
            ax.scatter(
                c[:, 0], c[:, 1], c[:, 2], color=OBSTACLE_COLOR, s=10, depthshade=False, zorder=3
            )
            if row == 1:
                cl = _np(shape.centerline(41))
                ax.plot(cl[:, 0], cl[:, 1], cl[:, 2], color=OBSTACLE_COLOR, lw=1.5, zorder=3)
            lo = np.minimum(g.reshape(-1, 3).min(0), c.min(0))
            hi = np.maximum(g.reshape(-1, 3).max(0), c.max(0))
            set_equal_3d(ax, lo, hi)
            kind = "cuboid" if row == 0 else f"bent, $\\kappa$={curvature:g}"
            ax.set_title(f"{kind}, p = {p:g}", fontsize=10)
            ax.view_init(elev=22, azim=-60)
            ax.tick_params(labelsize=6, pad=0)
            for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
                axis.set_major_locator(matplotlib.ticker.MaxNLocator(3))
    fig.suptitle(f"Lp models of a cuboid with half-lengths {tuple(float(h) for h in hl)}")
    fig.tight_layout()
    return _figure(path, fig)


def plot_scenario(
    scenario: Any,
    *,
    n: int = 16,
    elev: float | None = None,
    azim: float = -55.0,
    path: str | os.PathLike[str] | None = None,
    ax: Any = None,
) -> Figure:
    """A scenario before planning: obstacles (red), robot at start (blue) and goal (green).

    The dashed line is the straight segment from start to goal that the planner
    starts from.
    """
    fig, ax = _new_3d() if ax is None else (ax.figure, ax)
    obst = _obstacle_grids(scenario, None, n)
    surf = _Surfaces()
    for g in obst:
        surf.add(g, OBSTACLE_COLOR, 0.35, obstacle=True)
    robot_grids = []
    for spec, kappa, color in (
        (scenario.start, scenario.robot.curvature_start, START_COLOR),
        (scenario.goal, scenario.robot.curvature_goal, GOAL_COLOR),
    ):
        body = surface_grid(scenario.build_robot(curvature=kappa), n)
        g = _world(body, spec.position, spec.quaternion)
        robot_grids.append(g)
        surf.add(g, color, 0.9)
    a, b = _np(scenario.start.position), _np(scenario.goal.position)
    ax.plot(*np.stack([a, b]).T, color=PATH_COLOR, ls="--", lw=1.2, zorder=5)
    lo, hi = _view_box(robot_grids, obst, pad=1.0)
    surf.draw(ax)
    set_equal_3d(ax, lo, hi)
    ax.set_title(f"{scenario.name}: {len(scenario.obstacles)} obstacle(s)", fontsize=10)
    ax.view_init(elev=_auto_elev(robot_grids, elev), azim=azim)
    return _figure(path, fig)


# --------------------------------------------------------------------------- results


def plot_snapshots(
    result: Any,
    *,
    n_snapshots: int = 7,
    n: int = 14,
    elev: float | None = None,
    azim: float = -55.0,
    ax: Any = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Path snapshots (paper Figure 5a / 6a).

    The robot's Lp model at ``n_snapshots`` times along the trajectory (start blue,
    goal green, black in between, bent with the planned curvature), the obstacles
    in red and the path of the centre in blue.
    """
    sc, traj = result.scenario, result.trajectory
    p = _final_p(result)
    fig, ax = _new_3d() if ax is None else (ax.figure, ax)
    obst = _obstacle_grids(sc, p, n)
    surf = _Surfaces()
    for g in obst:
        surf.add(g, OBSTACLE_COLOR, 0.3, obstacle=True)
    robots = _RobotSurfaces(sc, p, n)
    pos, quat, kap = _np(traj.position), _np(traj.quaternion), _np(traj.curvature)
    idx = _snapshot_indices(len(pos), n_snapshots)
    grids = []
    for j, i in enumerate(idx):
        g = _world(robots.grid(kap[i]), pos[i], quat[i])
        grids.append(g)
        if j == 0:
            color, alpha = START_COLOR, 0.85
        elif j == len(idx) - 1:
            color, alpha = GOAL_COLOR, 0.85
        else:
            color, alpha = BODY_COLOR, 0.25
        surf.add(g, color, alpha)
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=PATH_COLOR, lw=2.0, zorder=5)
    lo, hi = _view_box(grids, obst, pad=0.5)
    surf.draw(ax)
    set_equal_3d(ax, lo, hi)
    ax.view_init(elev=_auto_elev(grids, elev), azim=azim)
    status = getattr(result, "status", "")
    at_p = "" if p is None else f", drawn at p = {p:g}"
    ax.set_title(f"{sc.name}: path snapshots ({status}{at_p})", fontsize=10)
    return _figure(path, fig)


def _active_pairs(colloc: Any) -> list[tuple[int, int]]:
    """Per collocation point, the obstacle with the smallest clearance."""
    cp = _np(colloc.closest_points)
    n_pts, n_obs = cp.shape[0], cp.shape[1]
    if colloc.clearance is not None and n_obs > 1:
        j = np.argmin(_np(colloc.clearance), axis=1)
    else:
        j = np.zeros(n_pts, dtype=int)
    return [(i, int(j[i])) for i in range(n_pts)]


def plot_normals(
    result: Any,
    *,
    n: int = 12,
    n_bodies: int = 5,
    elev: float | None = None,
    azim: float | None = None,
    path: str | os.PathLike[str] | None = None,
) -> Figure:
    """Normals at the closest points (paper Figure 5b / 6b).

    At each collocation point, for the nearest obstacle: the closest point on the
    robot (black dot), the robot's outward normal there (blue) and the outward
    normal of the obstacle's level set through it (red). At a correct closest
    point they are anti-parallel (Theorem 2 and 3: the sign condition).
    """
    sc, traj, colloc = result.scenario, result.trajectory, getattr(result, "collocation", None)
    p = _final_p(result)
    fig, ax = _new_3d()
    obst = _obstacle_grids(sc, p, n)
    surf = _Surfaces()
    for g in obst:
        surf.add(g, OBSTACLE_COLOR, 0.2, obstacle=True)
    robots = _RobotSurfaces(sc, p, n)
    pos = _np(traj.position)
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=PATH_COLOR, lw=1.2, zorder=5)
    grids = [pos]
    if colloc is None or colloc.closest_points is None or np.size(colloc.closest_points) == 0:
        ax.text2D(0.05, 0.92, "no collocation data in this result", transform=ax.transAxes)
    else:
        ct = _np(colloc.t)
        cpos, cquat, ckap = _pose_at(traj, ct)
        for i in _snapshot_indices(len(ct), n_bodies):
            g = _world(robots.grid(ckap[i]), cpos[i], cquat[i])
            grids.append(g)
            surf.add(g, BODY_COLOR, 0.15)
        pairs = _active_pairs(colloc)
        cp = _np(colloc.closest_points)
        pts = np.array([_world(cp[i, j], cpos[i], cquat[i]) for i, j in pairs])
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], color="k", s=8, depthshade=False, zorder=6)
        lo, hi = _view_box(grids, obst, pad=0.5)
        length = 0.08 * float(np.max(hi - lo))
        normals: list[np.ndarray] = []
        for arr, color in (
            (colloc.normals_robot, ROBOT_NORMAL_COLOR),
            (colloc.normals_obstacle, OBSTACLE_NORMAL_COLOR),
        ):
            if arr is None:
                continue
            a = _np(arr)
            v = np.array([a[i, j] for i, j in pairs])
            v = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)
            normals.append(v)
            ax.quiver(
                pts[:, 0],
                pts[:, 1],
                pts[:, 2],
                v[:, 0],
                v[:, 1],
                v[:, 2],
                length=length,
                color=color,
                lw=1.2,
                arrow_length_ratio=0.3,
                zorder=6,
            )
    lo, hi = _view_box(grids, obst, pad=0.5)
    surf.draw(ax)
    set_equal_3d(ax, lo, hi)
    e_auto, a_auto = _side_view(normals if colloc is not None else [], pos)
    ax.view_init(
        elev=_auto_elev(grids[1:] or grids, elev) if e_auto is None or elev is not None else e_auto,
        azim=(azim if azim is not None else (a_auto if a_auto is not None else -55.0)),
    )
    ax.set_title(
        f"{sc.name}: closest points; robot normal (blue), obstacle normal (red)", fontsize=10
    )
    return _figure(path, fig)


def _side_view(normals: list[np.ndarray], path: np.ndarray) -> tuple[float | None, float | None]:
    """(elev, azim) looking along (mean normal x path direction): arrows seen side-on."""
    if not normals:
        return None, None
    n = np.concatenate(normals)
    n_bar = np.mean(n * np.sign(n @ n[0])[:, None], axis=0)  # robot and obstacle normals
    d_path = path[-1] - path[0]
    d = np.cross(n_bar, d_path)
    if np.linalg.norm(d) < 1e-9 * max(np.linalg.norm(d_path), 1.0):
        return None, None
    d /= np.linalg.norm(d)
    d = d if d[2] >= 0 else -d
    elev = float(np.degrees(np.arcsin(np.clip(d[2], -1, 1))))
    return min(elev, 60.0), float(np.degrees(np.arctan2(d[1], d[0])))


def _curvature_limits(result: Any) -> tuple[float, float] | None:
    """The curvature bounds the planner enforced: the file's bounds intersected with
    the valid range at the smallest p the result was solved at (its stages)."""
    sc = result.scenario
    if sc.robot.shape.kind != "bent_cuboid":
        return None
    ps = [float(s["p"]) for s in (getattr(result, "stages", None) or []) if "p" in s]
    p_lo = min(ps + [float(sc.robot.shape.p)])
    lo, hi, _, _ = usable_curvature_range(sc.robot, p_lo)
    return lo, hi


def plot_controls(result: Any, *, path: str | os.PathLike[str] | None = None) -> Figure:
    """Controls over time with their bounds (paper Figure 5c / 6c), and the clearance.

    Panels: speed u, body rates omega_1..3, curvature kappa (bendable robots; the
    dashed bounds are the ones the planner enforced: the file's bounds intersected
    with 0.98 x the valid range at the smallest p solved at), and
    the minimum clearance over the obstacles at the collocation points (must stay
    above 1).
    """
    sc, traj = result.scenario, result.trajectory
    t = _np(traj.t)
    panels: list[tuple[str, np.ndarray | None, tuple[float, float] | None]] = []
    speed = None if traj.speed is None else _np(traj.speed)
    omega = None if traj.omega is None else _np(traj.omega)
    panels.append(("speed $u$", speed, tuple(sc.bounds.speed)))
    for i in range(3):
        panels.append(
            (f"$\\omega_{i + 1}$", None if omega is None else omega[:, i], tuple(sc.bounds.omega))
        )
    klim = _curvature_limits(result)
    if klim is not None:
        panels.append(("curvature $\\kappa$", _np(traj.curvature), klim))
    n_panels = len(panels) + 1
    cols = 3
    rows = math.ceil(n_panels / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(11.0, 3.0 * rows), squeeze=False)
    flat = list(axes.ravel())
    for ax, (label, y, lim) in zip(flat, panels, strict=False):
        if y is None:
            ax.text(0.5, 0.5, "not in this result", ha="center", transform=ax.transAxes)
        else:
            ax.plot(t, y, color=PATH_COLOR, lw=1.6)
        if lim is not None:
            for b in lim:
                ax.axhline(b, color="0.4", ls="--", lw=0.9)
            lo, hi = min(lim), max(lim)
            if y is not None and np.all(np.isfinite(y)):
                lo, hi = min(lo, float(np.min(y))), max(hi, float(np.max(y)))
            pad = 0.08 * (hi - lo) if hi > lo else 1.0
            ax.set_ylim(lo - pad, hi + pad)  # the bounds inside the frame, not on it
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("t")
        ax.grid(alpha=0.3)
    ax = flat[len(panels)]
    colloc = getattr(result, "collocation", None)
    if colloc is not None and colloc.clearance is not None and np.size(colloc.clearance):
        c = _np(colloc.clearance)
        ax.plot(_np(colloc.t), c.min(axis=1), "o-", color=OBSTACLE_COLOR, ms=3, lw=1.0)
    else:
        ax.text(0.5, 0.5, "no clearance data", ha="center", transform=ax.transAxes)
    ax.axhline(1.0, color="k", lw=1.0)
    dense = getattr(result, "dense_min_clearance", None)
    title = "min clearance at collocation points"
    if isinstance(dense, (int, float)) and math.isfinite(dense):
        title += f"\n(dense check min {dense:.4g})"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t")
    ax.grid(alpha=0.3)
    for extra in flat[len(panels) + 1 :]:
        extra.set_visible(False)
    fig.suptitle(f"{sc.name}: controls and clearance", fontsize=11)
    fig.tight_layout()
    return _figure(path, fig)


def plot_convergence(result: Any, *, path: str | os.PathLike[str] | None = None) -> Figure:
    """SQP convergence: primal and dual infeasibility (log) and objective per iteration.

    Iterations of all continuation stages are numbered consecutively; a dotted
    vertical line marks where a new stage p starts.
    """
    hist = list(getattr(result, "history", None) or [])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8.0, 6.0), sharex=True)

    def col(*keys: str) -> np.ndarray:
        out = []
        for h in hist:
            v = next((h[k] for k in keys if k in h), None)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
            out.append(float(v) if ok else np.nan)
        return np.asarray(out, dtype=np.float64)

    if not hist:
        a1.text(
            0.5, 0.5, "no iteration history in this result", ha="center", transform=a1.transAxes
        )
    else:
        x = np.arange(len(hist))
        for key, color, label in (
            ("inf_pr", OBSTACLE_COLOR, "primal infeasibility"),
            ("inf_du", PATH_COLOR, "dual infeasibility (stationarity)"),
        ):
            y = col(key)
            ok = np.isfinite(y) & (y > 0)
            if ok.any():
                a1.semilogy(x[ok], y[ok], ".-", color=color, label=label, lw=1.2, ms=4)
        a1.legend(fontsize=8)
        a2.plot(x, col("objective", "f"), ".-", color="k", lw=1.2, ms=4)
        stages = [h.get("stage_p") for h in hist]
        for i in range(len(hist)):
            if i == 0 or stages[i] != stages[i - 1]:
                for ax in (a1, a2):
                    ax.axvline(i, color="0.5", ls=":", lw=1.0)
                a2.annotate(
                    f"p={stages[i]:g}" if isinstance(stages[i], (int, float)) else "stage",
                    (i, 1.0),
                    xycoords=("data", "axes fraction"),
                    xytext=(2, -12),
                    textcoords="offset points",
                    fontsize=8,
                    color="0.3",
                )
    a1.set_ylabel("infeasibility")
    a2.set_ylabel("objective")
    a2.set_xlabel("SQP iteration (all stages)")
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
    sc = getattr(result, "scenario", None)
    fig.suptitle(f"{getattr(sc, 'name', '')}: convergence", fontsize=11)
    fig.tight_layout()
    return _figure(path, fig)


def make_animation(
    result: Any,
    *,
    frames: int = 30,
    fps: int = 12,
    n: int = 9,
    elev: float | None = None,
    azim: float = -55.0,
    figsize: tuple[float, float] = (6.0, 5.0),
):
    """Build the animation of the robot moving (and bending) along the path.

    Returns:
        (figure, :class:`matplotlib.animation.FuncAnimation`); in a notebook show
        it with ``IPython.display.HTML(anim.to_jshtml())``.
    """
    from matplotlib.animation import FuncAnimation

    sc, traj = result.scenario, result.trajectory
    p = _final_p(result)
    fig, ax = _new_3d(figsize)
    obst = _obstacle_grids(sc, p, n)
    robots = _RobotSurfaces(sc, p, n)
    pos, quat, kap, t = (
        _np(traj.position),
        _np(traj.quaternion),
        _np(traj.curvature),
        _np(traj.t),
    )
    idx = _snapshot_indices(len(pos), frames)
    bodies = [_world(robots.grid(kap[i]), pos[i], quat[i]) for i in idx]
    lo, hi = _view_box(bodies, obst, pad=0.5)
    set_equal_3d(ax, lo, hi)
    ax.view_init(elev=_auto_elev(bodies, elev), azim=azim)
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color=PATH_COLOR, lw=0.8, alpha=0.4, zorder=5)
    (trail,) = ax.plot([], [], [], color=PATH_COLOR, lw=2.0, zorder=6)
    title = ax.set_title("", fontsize=10)
    current: list[Any] = []
    bendable = sc.robot.shape.kind == "bent_cuboid"

    def draw(f: int):
        for a in current:
            a.remove()
        current.clear()
        i = idx[f]
        # static and moving bodies in one collection, so that they are depth-sorted
        surf = _Surfaces()
        for g in obst:
            surf.add(g, OBSTACLE_COLOR, 0.3, obstacle=True)
        surf.add(bodies[0], START_COLOR, 0.25)
        surf.add(bodies[-1], GOAL_COLOR, 0.25)
        surf.add(bodies[f], BODY_COLOR, 0.8)
        current.append(surf.draw(ax))
        trail.set_data_3d(pos[: i + 1, 0], pos[: i + 1, 1], pos[: i + 1, 2])
        txt = f"{sc.name}   t = {t[i]:.2f}"
        if bendable:
            txt += f"   $\\kappa$ = {kap[i]:+.3f}"
        title.set_text(txt)
        return current

    anim = FuncAnimation(fig, draw, frames=len(idx), interval=1000 / fps, blit=False)
    anim._lpjax_fps = fps  # type: ignore[attr-defined]
    return fig, anim


def animate(
    result: Any,
    path: str | os.PathLike[str] | None = None,
    *,
    frames: int = 30,
    fps: int = 12,
    dpi: int = 80,
    **kw: Any,
) -> Figure:
    """Animation of the robot along the path; with ``path``, written as a GIF (Pillow).

    The GIF is written to a temporary file beside ``path`` and renamed onto it, so
    an interrupted run leaves no truncated GIF. Returns the figure (showing the
    last frame).
    """
    from matplotlib.animation import PillowWriter

    fig, anim = make_animation(result, frames=frames, fps=fps, **kw)
    if path is None:
        anim._draw_was_started = True  # nothing will be rendered: silence the warning
        return fig
    with _io.atomic_path(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=dpi)
    return fig


def save_result_figures(
    result: Any,
    out_dir: str | os.PathLike[str],
    *,
    animation: bool = True,
    frames: int = 30,
) -> list[Path]:
    """Write every figure of a plan result into ``out_dir``; returns the paths.

    Files: ``snapshots.png``, ``normals.png``, ``controls.png``,
    ``convergence.png`` and (with ``animation``) ``animation.gif``.
    """
    out = Path(out_dir)
    written = []
    for key, fn in (
        ("snapshots", plot_snapshots),
        ("normals", plot_normals),
        ("controls", plot_controls),
        ("convergence", plot_convergence),
    ):
        fig = fn(result, path=out / FIGURE_FILES[key])
        plt.close(fig)
        written.append(out / FIGURE_FILES[key])
    if animation:
        fig = animate(result, out / FIGURE_FILES["animation"], frames=frames)
        plt.close(fig)
        written.append(out / FIGURE_FILES["animation"])
    return written


# --------------------------------------------------------------------------- benchmarks

_TIME_KEYS = ("median_s", "median", "seconds", "wall_s", "time_s", "time", "mean_s", "mean")
_UNIT_SCALE = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}


def _flat(rec: dict[str, Any]) -> dict[str, Any]:
    out = dict(rec)
    for k in ("params", "parameters"):
        if isinstance(rec.get(k), dict):
            out.update(rec[k])
    return out


def _seconds(rec: dict[str, Any]) -> float | None:
    unit = rec.get("unit", rec.get("units", "s"))
    scale = _UNIT_SCALE.get(unit, 1.0) if isinstance(unit, str) else 1.0
    for k in _TIME_KEYS:
        v = rec.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return float(v) * scale
    return None


def _num(rec: dict[str, Any], *keys: str) -> float | None:
    for k in keys:
        v = rec.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            return float(v)
    return None


def bench_series(records: Iterable[dict[str, Any]]) -> dict[str, dict[str, list]]:
    """Sort benchmark JSON records into the three plotted series.

    A record (one JSON line; ``params``/``parameters`` sub-objects are merged in)
    goes into:

    * ``throughput``: it has ``batch_size`` (or ``batch``, ``n_poses``) and either
      ``throughput`` (items/s) or a time (``median_s``, ``median``, ``seconds``,
      ``wall_s``, ``time_s``; ``unit`` s/ms/us/ns) from which batch/time is taken;
      one line per ``name`` (+ ``shape``/``device`` when present);
    * ``collocation``: it has ``collocation`` (or ``n_collocation``) and a time;
      one line per ``name`` (+ ``solver``, ``scenario``);
    * ``solvers``: it has ``solver`` (e.g. ``sqp``, ``ipopt``) and a time and no
      collocation sweep; one bar per (``scenario``, ``solver``).
    """
    series: dict[str, dict[str, list]] = {"throughput": {}, "collocation": {}, "solvers": {}}
    for raw in records:
        if not isinstance(raw, dict):
            continue
        r = _flat(raw)
        name = str(r.get("name", r.get("benchmark", "?")))
        secs = _seconds(r)
        batch = _num(r, "batch_size", "batch", "n_poses")
        ncol = _num(r, "collocation", "n_collocation", "collocation_points")
        if batch is not None:
            thr = _num(r, "throughput", "poses_per_s", "per_second")
            if thr is None and secs is not None and secs > 0:
                thr = batch / secs
            if thr is not None:
                label = " ".join(str(x) for x in (name, r.get("shape"), r.get("device")) if x)
                series["throughput"].setdefault(label, []).append((batch, thr))
            continue
        if ncol is not None and secs is not None:
            label = " ".join(str(x) for x in (name, r.get("solver"), r.get("scenario")) if x)
            series["collocation"].setdefault(label, []).append((ncol, secs))
            continue
        if "solver" in r and secs is not None:
            key = f"{r.get('scenario', name)}"
            series["solvers"].setdefault(key, []).append((str(r["solver"]), secs))
    return series


def plot_bench(
    records: Iterable[dict[str, Any]], out_dir: str | os.PathLike[str] | None = None
) -> dict[str, Figure]:
    """Benchmark figures from JSON records (see :func:`bench_series` for the keys).

    Returns ``{"throughput": fig, "collocation": fig, "solvers": fig}`` for the
    series that have data; with ``out_dir``, writes ``bench_<series>.png`` there.
    """
    s = bench_series(records)
    figs: dict[str, Figure] = {}
    if s["throughput"]:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for label, pts in sorted(s["throughput"].items()):
            pts = sorted(pts)
            ax.loglog([a for a, _ in pts], [b for _, b in pts], "o-", label=label, ms=4)
        ax.set_xlabel("batch size")
        ax.set_ylabel("throughput (per second)")
        ax.set_title("Batch throughput vs batch size")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        figs["throughput"] = fig
    if s["collocation"]:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for label, pts in sorted(s["collocation"].items()):
            pts = sorted(pts)
            xs, ys = np.array([a for a, _ in pts]), np.array([b for _, b in pts])
            if len(xs) >= 2 and np.all(xs > 0) and np.all(ys > 0):
                slope = np.polyfit(np.log(xs), np.log(ys), 1)[0]
                label = f"{label} (slope {slope:.2f})"
            ax.loglog(xs, ys, "o-", label=label, ms=4)
        ax.set_xlabel("collocation points")
        ax.set_ylabel("time (s)")
        ax.set_title("Time vs collocation points")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        figs["collocation"] = fig
    if s["solvers"]:
        fig, ax = plt.subplots(figsize=(7, 4.5))
        groups = sorted(s["solvers"])
        solvers = sorted({sv for g in groups for sv, _ in s["solvers"][g]})
        width = 0.8 / max(len(solvers), 1)
        for k, sv in enumerate(solvers):
            vals = []
            for g in groups:
                ts = [b for a, b in s["solvers"][g] if a == sv]
                vals.append(float(np.median(ts)) if ts else np.nan)
            ax.bar(np.arange(len(groups)) + k * width, vals, width, label=sv)
        ax.set_xticks(np.arange(len(groups)) + width * (len(solvers) - 1) / 2)
        ax.set_xticklabels(groups, fontsize=8)
        ax.set_ylabel("wall time (s)")
        ax.set_title("SQP vs IPOPT (same NLP, same machine)")
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8)
        figs["solvers"] = fig
    for fig in figs.values():
        fig.tight_layout()
    if out_dir is not None:
        for key, fig in figs.items():
            _io.save_figure(fig, Path(out_dir) / f"bench_{key}.png")
    return figs


__all__ = [
    "FIGURE_FILES",
    "SavedResult",
    "animate",
    "bench_series",
    "load_result",
    "make_animation",
    "plot_bench",
    "plot_controls",
    "plot_convergence",
    "plot_normals",
    "plot_scenario",
    "plot_shapes",
    "plot_snapshots",
    "save_result_figures",
    "set_equal_3d",
]
