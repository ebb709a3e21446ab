"""Numerical-extremes fuzz of ``clearance`` and both safety-residual forms (issue 6).

For each shape family (robot Cuboid / BentCuboid x obstacle Cuboid / Ellipsoid /
Sphere) draws ``--poses`` random pairs (default 10^6) with

* Lp exponents p in {2, 4, 10, 20, 100, 200, 1000} (robot, and Cuboid obstacles);
* curvature in {-1, -0.5, -1e-9, 0, 1e-9, 0.5, 1} for bent robots, only where
  :func:`lpjax.geometry.shapes.check_bend_validity` accepts it for the drawn
  half-lengths (the invalid (half-lengths, curvature) combinations are listed in
  the output as ``skipped`` and never drawn);
* half-lengths with aspect ratios up to 1:1000;
* uniformly random rotations of both bodies and centre distances log-uniform in
  [1e-9, 1e6] along a uniformly random direction;

and counts non-finite entries of ``value``, ``point``, ``multiplier``, of the
multiplier-form and paper-form residuals evaluated at the returned
``(point, multiplier)``, and of the forward-mode gradient of ``value`` with respect
to the robot position (three ``jax.jvp`` calls on a subsample of
``--grad-fraction`` of the poses). Reverse mode is not used (``jax.grad`` of
``clearance`` is a known open issue).

Prints one JSON object per line: the skipped combinations, one line per family
(counts, converged fraction, seconds) and a total line. Not a test: nothing is
asserted; the small-sample version is tests/test_reliability.py.

    .venv/bin/python benchmarks/fuzz.py [--poses N] [--block B] [--chunk C] [--seed S]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

import lpjax  # noqa: F401  (x64)
from lpjax._pytree import build
from lpjax.collision import clearance, multiplier_residuals, paper_residuals
from lpjax.geometry import BentCuboid, Cuboid
from lpjax.geometry.shapes import check_bend_validity
from lpjax.se3 import Pose

P_VALUES = (2.0, 4.0, 10.0, 20.0, 100.0, 200.0, 1000.0)
CURVATURES = (-1.0, -0.5, -1e-9, 0.0, 1e-9, 0.5, 1.0)
#: Robot half-lengths: (1, .5, .5) makes |kappa| = 1 valid; the others reach 1:1000.
ROBOT_HALF_LENGTHS = (
    (1.0, 0.5, 0.5),
    (1.0, 1e-3, 1e-3),
    (1e-3, 0.5, 0.5),
    (1.0, 0.5, 5e-4),
    (1.0, 1.0, 1e-3),
    (1000.0, 1.0, 1.0),
)
OBSTACLE_HALF_LENGTHS = (
    (1.0, 1.0, 1.0),
    (1.0, 1e-3, 1e-3),
    (1e-3, 1.0, 1.0),
    (1000.0, 1000.0, 1.0),
    (0.3, 0.7, 300.0),
)
SPHERE_RADII = (1e-3, 1.0, 1e3)
ROBOTS = ("Cuboid", "BentCuboid")
OBSTACLES = ("Cuboid", "Ellipsoid", "Sphere")
FAMILIES = tuple((r, o) for r in ROBOTS for o in OBSTACLES)
DIST_RANGE = (1e-9, 1e6)


def bent_combos() -> tuple[list[tuple[int, float]], list[dict]]:
    """Valid (robot half-lengths index, curvature) pairs, and the skipped ones."""
    valid, skipped = [], []
    for i, hl in enumerate(ROBOT_HALF_LENGTHS):
        for k in CURVATURES:
            try:
                check_bend_validity(np.asarray(hl), k)
            except ValueError as err:
                skipped.append({"half_lengths": hl, "curvature": k, "reason": str(err)})
            else:
                valid.append((i, k))
    return valid, skipped


def _random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def sample(family: tuple[str, str], n: int, rng: np.random.Generator) -> dict:
    """Draw ``n`` random pairs of one family as a dict of numpy arrays (batched leaves)."""
    robot_kind, obstacle_kind = family
    if robot_kind == "BentCuboid":
        valid, _ = bent_combos()
        idx = rng.integers(len(valid), size=n)
        r_hl = np.array([ROBOT_HALF_LENGTHS[valid[j][0]] for j in idx])
        kappa = np.array([valid[j][1] for j in idx])
    else:
        r_hl = np.asarray(ROBOT_HALF_LENGTHS)[rng.integers(len(ROBOT_HALF_LENGTHS), size=n)]
        kappa = np.zeros(n)
    r_p = np.asarray(P_VALUES)[rng.integers(len(P_VALUES), size=n)]
    if obstacle_kind == "Sphere":
        rad = np.asarray(SPHERE_RADII)[rng.integers(len(SPHERE_RADII), size=n)]
        o_hl = np.repeat(rad[:, None], 3, axis=1)
        o_p = np.full(n, 2.0)
    else:
        o_hl = np.asarray(OBSTACLE_HALF_LENGTHS)[rng.integers(len(OBSTACLE_HALF_LENGTHS), size=n)]
        if obstacle_kind == "Ellipsoid":
            o_p = np.full(n, 2.0)
        else:
            o_p = np.asarray(P_VALUES)[rng.integers(len(P_VALUES), size=n)]
    o_pos = rng.uniform(-1.0, 1.0, size=(n, 3))
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    lo, hi = np.log(DIST_RANGE[0]), np.log(DIST_RANGE[1])
    dist = np.exp(rng.uniform(lo, hi, size=n))
    r_pos = o_pos + direction * dist[:, None]
    return {
        "robot_kind": robot_kind,
        "r_hl": r_hl,
        "r_p": r_p,
        "kappa": kappa,
        "r_pos": r_pos,
        "r_q": _random_quaternions(rng, n),
        "o_hl": o_hl,
        "o_p": o_p,
        "o_pos": o_pos,
        "o_q": _random_quaternions(rng, n),
    }


def make_robot(s: dict):
    """Batched robot shape (leaves carry the pose batch axis; built without validation:
    every drawn (half-lengths, curvature) combination was checked in :func:`bent_combos`)."""
    hl = jnp.asarray(s["r_hl"])
    p = jnp.asarray(s["r_p"])
    if s["robot_kind"] == "BentCuboid":
        return build(BentCuboid, half_lengths=hl, curvature=jnp.asarray(s["kappa"]), p=p)
    return build(Cuboid, half_lengths=hl, p=p)


def make_obstacle(s: dict) -> Cuboid:
    return build(Cuboid, half_lengths=jnp.asarray(s["o_hl"]), p=jnp.asarray(s["o_p"]))


def evaluate(s: dict, chunk: int) -> dict:
    """Clearance and both residual forms at the solution; numpy arrays."""
    robot, obstacle = make_robot(s), make_obstacle(s)
    rp = Pose(s["r_pos"], s["r_q"])
    op = Pose(s["o_pos"], s["o_q"])
    c = clearance(robot, rp, obstacle, op, chunk_size=chunk)
    mres = _residuals_m(robot, rp, obstacle, op, c.point, c.multiplier)
    pres = _residuals_p(robot, rp, obstacle, op, c.point)
    return {
        "value": np.asarray(c.value),
        "point": np.asarray(c.point),
        "multiplier": np.asarray(c.multiplier),
        "converged": np.asarray(c.converged),
        "multiplier_residuals": np.concatenate([np.asarray(mres.eq), np.asarray(mres.ineq)], 1),
        "paper_residuals": np.concatenate([np.asarray(pres.eq), np.asarray(pres.ineq)], 1),
    }


@jax.jit
def _residuals_m(robot, rp, obstacle, op, v, lam):
    return jax.vmap(multiplier_residuals)(robot, rp, obstacle, op, v, lam)


@jax.jit
def _residuals_p(robot, rp, obstacle, op, v):
    return jax.vmap(paper_residuals)(robot, rp, obstacle, op, v)


def position_gradient(s: dict, chunk: int) -> np.ndarray:
    """d value / d robot position, (n, 3), by three forward-mode jvps."""
    robot, obstacle = make_robot(s), make_obstacle(s)
    op = Pose(s["o_pos"], s["o_q"])
    pos, q = jnp.asarray(s["r_pos"]), jnp.asarray(s["r_q"])

    def value(x):
        return clearance(robot, Pose(x, q), obstacle, op, chunk_size=chunk).value

    cols = []
    for axis in range(3):
        tangent = jnp.zeros_like(pos).at[:, axis].set(1.0)
        cols.append(np.asarray(jax.jvp(value, (pos,), (tangent,))[1]))
    return np.stack(cols, axis=-1)


def nonfinite_counts(out: dict, grad: np.ndarray) -> dict:
    """Number of poses with any non-finite entry, per output."""
    counts = {}
    for key, arr in out.items():
        if key == "converged":
            continue
        bad = ~np.isfinite(arr)
        counts[key] = int(bad.reshape(bad.shape[0], -1).any(axis=1).sum())
    counts["grad_position"] = int((~np.isfinite(grad)).any(axis=1).sum())
    return counts


def run_family(family, n, block, chunk, grad_fraction, rng) -> dict:
    t0 = time.perf_counter()
    counts: dict[str, int] = {}
    n_conv = n_grad = done = 0
    while done < n:
        m = min(block, n - done)
        s = sample(family, m, rng)
        out = evaluate(s, chunk)
        g_m = max(1, int(round(grad_fraction * m)))
        sub = {k: (v[:g_m] if isinstance(v, np.ndarray) else v) for k, v in s.items()}
        grad = position_gradient(sub, chunk)
        for k, v in nonfinite_counts(out, grad).items():
            counts[k] = counts.get(k, 0) + v
        n_conv += int(out["converged"].sum())
        n_grad += g_m
        done += m
    return {
        "family": f"{family[0]}/{family[1]}",
        "poses": n,
        "gradient_poses": n_grad,
        "nonfinite": counts,
        "nonfinite_total": sum(counts.values()),
        "converged_fraction": n_conv / n,
        "seconds": round(time.perf_counter() - t0, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=10**6, help="random pairs per family")
    ap.add_argument("--block", type=int, default=65536, help="pairs per clearance call")
    ap.add_argument("--chunk", type=int, default=4096, help="clearance chunk_size")
    ap.add_argument("--grad-fraction", type=float, default=0.01, help="subsample for jvp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--families", default="all", help="comma list like Cuboid/Sphere, or all")
    args = ap.parse_args()
    families = FAMILIES
    if args.families != "all":
        wanted = set(args.families.split(","))
        families = tuple(f for f in FAMILIES if f"{f[0]}/{f[1]}" in wanted)
    rng = np.random.default_rng(args.seed)
    _, skipped = bent_combos()
    print(json.dumps({"skipped_bent_combinations": skipped}), flush=True)
    total = {"poses": 0, "gradient_poses": 0, "nonfinite_total": 0, "converged": 0.0}
    for fam in families:
        rec = run_family(fam, args.poses, args.block, args.chunk, args.grad_fraction, rng)
        print(json.dumps(rec), flush=True)
        total["poses"] += rec["poses"]
        total["gradient_poses"] += rec["gradient_poses"]
        total["nonfinite_total"] += rec["nonfinite_total"]
        total["converged"] += rec["converged_fraction"] * rec["poses"]
    total["converged_fraction"] = total.pop("converged") / max(total["poses"], 1)
    total["seed"] = args.seed
    print(json.dumps({"total": total}), flush=True)


if __name__ == "__main__":
    main()
