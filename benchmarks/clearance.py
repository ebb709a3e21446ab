"""Benchmark: batch clearance and safety-constraint Jacobians vs coal, one JSON line each.

Run: ``.venv/bin/python benchmarks/clearance.py [--max-batch 1000000] [--repeats 5]``

Measurements (median and spread over ``--repeats`` runs, after one warm-up run;
compile time measured separately with ``jax.jit(f).lower(...).compile()``):

* ``clearance``: pairs/s of :func:`lpjax.collision.clearance` for the paper's
  rigid robot (2, 1, 1) vs obstacle (10, 2, 5), p = 200, random poses (half near
  the obstacle), batches 1e3 .. ``--max-batch``; with and without the gradient
  with respect to the robot poses (``jax.grad`` of the summed values);
* ``coal_distance``: ``coal.distance`` on the two boxes over the same poses in a
  Python loop (the alternative a user has today); batches above 20 000 are
  subsampled (20 000 poses) and the per-pair rate is reported;
* ``ratio``: clearance pairs/s over coal pairs/s, same batch;
* ``bent_clearance``: the same for the bendable robot (5, 1, 1), kappa = 0.35;
* ``safety_jacobian``: residuals + forward-mode Jacobians of the safety
  constraints (:func:`lpjax.collision.residuals_and_jacobian`), pairs/s;
* ``verdict_agreement``: value > 1 vs coal's exact box verdict on 20 000 poses;
* ``eager_clearance`` (``--only eager``): eager calls (concrete input, no ``jit``) of
  batch sizes 1 .. 3000 one after the other in a fresh process: the first call's
  seconds (compilation included), the median of ``--repeats`` further calls, and
  how many programs the eager path compiled in all (``programs_compiled``; one
  per robot kind since the eager program computes only the tiles that hold pairs).

``--devices N`` (N > 1) runs JAX on N CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=N``, set before JAX starts)
with the poses sharded across them: :func:`lpjax.collision.clearance` runs one
loop per device, which is how it uses more than one core (XLA:CPU runs a loop on
one core). Every record then carries ``"devices": N``; coal stays one Python loop.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time


def _devices_from_argv(argv: list[str]) -> int:
    for i, arg in enumerate(argv):
        if arg == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if arg.startswith("--devices="):
            return int(arg.split("=", 1)[1])
    return 1


DEVICES = _devices_from_argv(sys.argv)
if DEVICES > 1:  # before JAX starts: the flag is read once
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}"
    )

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

import lpjax  # noqa: E402
from lpjax._pytree import build  # noqa: E402
from lpjax.collision import clearance, residuals_and_jacobian  # noqa: E402

OBSTACLE_HL = np.array([10.0, 2.0, 5.0])
OBSTACLE_POSE = lpjax.Pose.from_axis_angle((1.0, 1.0, 0.0), np.pi / 4)


def emit(**record):
    record.setdefault("machine", f"{platform.machine()} {os.cpu_count()} cpus")
    record.setdefault("devices", jax.device_count())
    print(json.dumps(record), flush=True)


def poses(n, seed):
    from test_clearance_oracle import sample_poses

    return sample_poses(n, seed)


def timed(fn, args, repeats):
    jax.block_until_ready(fn(*args))  # warm-up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return np.array(ts)


def stats(n, ts):
    rates = n / ts
    return {
        "median": float(np.median(rates)),
        "spread": [float(rates.min()), float(rates.max())],
        "units": "pairs/s",
        "median_seconds": float(np.median(ts)),
    }


def coal_rate(rot, pos, repeats, limit=20_000):
    import coal

    m = min(len(pos), limit)
    robot = coal.Box(4.0, 2.0, 2.0)
    obstacle = coal.Box(*(2.0 * OBSTACLE_HL))
    t_o = coal.Transform3s(
        np.asarray(OBSTACLE_POSE.rotation_matrix()), np.asarray(OBSTACLE_POSE.position)
    )
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(m):
            res.clear()
            coal.distance(robot, coal.Transform3s(rot[i], pos[i]), obstacle, t_o, req, res)
        ts.append(time.perf_counter() - t)
    return m, np.array(ts)


def bench_clearance(robot, name, batches, repeats, with_coal):
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)

    def value(position, quaternion):
        return clearance(robot, lpjax.Pose(position, quaternion), obstacle, OBSTACLE_POSE).value

    def grad(position, quaternion):
        return jax.grad(lambda a, b: jnp.sum(value(a, b)), argnums=(0, 1))(position, quaternion)

    for n in batches:
        rot, pos, quat = poses(n, seed=n)
        args = (jnp.asarray(pos), jnp.asarray(quat))
        if jax.device_count() > 1 and n % jax.device_count() == 0:
            from jax.sharding import Mesh, NamedSharding, PartitionSpec

            mesh = Mesh(np.array(jax.devices()), ("pairs",))
            args = tuple(
                jax.device_put(x, NamedSharding(mesh, PartitionSpec("pairs"))) for x in args
            )
        params = {"batch": n, "robot": type(robot).__name__, "p": 200.0}
        if isinstance(robot, lpjax.BentCuboid):
            params["curvature"] = float(robot.curvature)
        results = {}
        for label, f in (("value", value), ("value+grad", grad)):
            t0 = time.perf_counter()
            compiled = jax.jit(f).lower(*args).compile()
            compile_s = time.perf_counter() - t0
            ts = timed(compiled, args, repeats)
            results[label] = stats(n, ts)
            emit(
                name=name, variant=label, params=params, compile_seconds=compile_s, **results[label]
            )
        if with_coal:
            m, ts = coal_rate(rot, pos, repeats)
            c = stats(m, ts)
            emit(name="coal_distance", params={**params, "measured_pairs": m}, **c)
            for label in ("value", "value+grad"):
                emit(
                    name="ratio",
                    variant=f"clearance[{label}] / coal_distance",
                    params=params,
                    median=results[label]["median"] / c["median"],
                    units="x",
                )


def bench_jacobian(repeats):
    t, m = 4000, 8
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    obstacles = build(
        lpjax.Cuboid,
        half_lengths=jnp.asarray(rng.uniform(1, 6, (m, 3))),
        p=jnp.full((m,), 200.0),
    )
    op = lpjax.Pose(
        rng.normal(size=(m, 3)) * 4, Rotation.random(m, random_state=1).as_quat()[:, [3, 0, 1, 2]]
    )
    rp = lpjax.Pose(
        rng.normal(size=(t, 3)) * 5, Rotation.random(t, random_state=2).as_quat()[:, [3, 0, 1, 2]]
    )
    v = jnp.asarray(rng.normal(size=(t, m, 3)))
    lam = jnp.asarray(rng.uniform(0.1, 2, (t, m)))
    robots = {
        "Cuboid": lpjax.Cuboid((2.0, 1.0, 1.0), 200.0),
        "BentCuboid": build(
            lpjax.BentCuboid,
            half_lengths=jnp.array([5.0, 1.0, 1.0]),
            curvature=jnp.linspace(-0.5, 0.5, t),
            p=jnp.asarray(200.0),
        ),
    }
    from lpjax.collision.constraints import _residuals_and_jacobian_autodiff

    zero = jnp.asarray(0.0)
    for rname, robot in robots.items():
        for form in ("multiplier", "paper"):
            params = {"robot": rname, "form": form, "nodes": t, "obstacles": m}
            fn = lambda rp_, v_, lam_, robot=robot, form=form: residuals_and_jacobian(  # noqa: E731
                form, robot, rp_, obstacles, op, v_, lam_
            )
            ts = timed(fn, (rp, v, lam), repeats)
            ours = stats(t * m, ts)
            emit(name="safety_jacobian", params=params, **ours)
            # peer: jax.jacfwd of the single-pair kernels, vmapped (what the closed
            # form replaced, for both robot kinds)
            ref = lambda rp_, v_, lam_, robot=robot, form=form: (  # noqa: E731
                _residuals_and_jacobian_autodiff(form, robot, rp_, obstacles, op, v_, lam_, zero)
            )
            peer = stats(t * m, timed(ref, (rp, v, lam), repeats))
            emit(name="safety_jacobian_jacfwd", params=params, **peer)
            emit(
                name="ratio",
                variant="safety_jacobian / safety_jacobian_jacfwd",
                params=params,
                median=ours["median"] / peer["median"],
                units="x",
            )


def bench_eager(repeats):
    import importlib

    mod = importlib.import_module("lpjax.collision.clearance")  # the module, not the function
    obstacle = lpjax.Cuboid(OBSTACLE_HL, 200.0)
    robots = {
        "Cuboid": lpjax.Cuboid((2.0, 1.0, 1.0), 200.0),
        "BentCuboid": lpjax.BentCuboid((5.0, 1.0, 1.0), 0.35, 200.0),
    }
    _, pos, quat = poses(3000, seed=11)
    for rname, robot in robots.items():
        # the eager program (before it existed, eager calls ran _clearance_flat)
        prog = getattr(mod, "_clearance_eager", mod._clearance_flat)
        before = prog._cache_size()
        for n in (1, 40, 300, 1000, 3000):
            pose = lpjax.Pose(pos[:n], quat[:n])
            t = time.perf_counter()
            jax.block_until_ready(clearance(robot, pose, obstacle, OBSTACLE_POSE).value)
            first = time.perf_counter() - t
            ts = []
            for _ in range(repeats):
                t = time.perf_counter()
                jax.block_until_ready(clearance(robot, pose, obstacle, OBSTACLE_POSE).value)
                ts.append(time.perf_counter() - t)
            emit(
                name="eager_clearance",
                params={"batch": n, "robot": rname, "p": 200.0},
                first_call_seconds=first,
                **stats(n, np.array(ts)),
            )
        emit(
            name="eager_clearance_programs",
            params={"robot": rname, "batches": [1, 40, 300, 1000, 3000]},
            programs_compiled=prog._cache_size() - before,
        )


def bench_agreement():
    import coal
    from test_clearance_oracle import coal_signed_distance

    n = 20_000
    rot, pos, quat = poses(n, seed=2024)
    d = coal_signed_distance(coal.Box(4.0, 2.0, 2.0), rot, pos)
    pz = lpjax.Pose(pos, quat)
    v = np.asarray(
        clearance(
            lpjax.Cuboid((2.0, 1.0, 1.0), 200.0),
            pz,
            lpjax.Cuboid(OBSTACLE_HL, 200.0),
            OBSTACLE_POSE,
        ).value
    )
    ve = np.asarray(
        clearance(
            lpjax.Cuboid.enclosing((2.0, 1.0, 1.0), 200.0),
            pz,
            lpjax.Cuboid.enclosing(OBSTACLE_HL, 200.0),
            OBSTACLE_POSE,
        ).value
    )
    tested = np.abs(d) > 0.1
    emit(
        name="verdict_agreement",
        params={"poses": n, "band": 0.1, "p": 200.0},
        tested=int(tested.sum()),
        in_band=int((~tested).sum()),
        agree=int((tested & ((v > 1) == (d > 0))).sum()),
        disagree=int((tested & ((v > 1) != (d > 0))).sum()),
        colliding=int((d <= 0).sum()),
        enclosing_claimed_safe=int((ve > 1).sum()),
        enclosing_claimed_safe_but_colliding=int(((ve > 1) & (d <= 0)).sum()),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-batch", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-bent", action="store_true")
    ap.add_argument("--devices", type=int, default=1, help="CPU devices, poses sharded across them")
    ap.add_argument(
        "--only",
        choices=("clearance", "jacobian", "agreement", "eager"),
        help="run one part only (default: all)",
    )
    a = ap.parse_args()
    if a.only == "jacobian":
        bench_jacobian(a.repeats)
        return
    if a.only == "agreement":
        bench_agreement()
        return
    if a.only == "eager":
        bench_eager(a.repeats)
        return
    batches = [n for n in (1_000, 10_000, 100_000, 1_000_000) if n <= a.max_batch]
    bench_clearance(lpjax.Cuboid((2.0, 1.0, 1.0), 200.0), "clearance", batches, a.repeats, True)
    if not a.skip_bent:
        bent = lpjax.BentCuboid((5.0, 1.0, 1.0), 0.35, 200.0)
        bench_clearance(
            bent, "bent_clearance", [b for b in batches if b <= 10_000], a.repeats, False
        )
    if a.only == "clearance":
        return
    bench_jacobian(a.repeats)
    bench_agreement()


if __name__ == "__main__":
    main()
