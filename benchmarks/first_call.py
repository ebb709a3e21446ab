"""Benchmark: what the first call of a program costs (trace, lower, compile), JSON lines.

Run: ``.venv/bin/python benchmarks/first_call.py [--repeats 7]``

Every process pays tracing and lowering again (the persistent compilation cache
saves only the XLA compilation), so they decide how long a fresh interpreter, a
notebook kernel or a test worker waits before its first result. For each program
(clearance of the paper's rigid and bendable robots, value and gradient with respect
to the poses, under ``jax.jit``; the level + gradient of both shapes) one line gives:

* ``trace_seconds``: ``jax.jit(f).trace(*args)`` (Python tracing to a jaxpr);
* ``lower_seconds``: ``.lower()`` (jaxpr to StableHLO);
* ``compile_seconds``: ``.compile()`` (XLA), with the persistent cache disabled;
* ``run_ms``: median and minimum of ``--repeats`` calls of the compiled program,
  the peer measured in the same run: ``first_call_over_run`` is
  (trace + lower + compile) / median run time.

To compare two versions of the package, run this script once per version in
alternation (``PYTHONPATH=<worktree of the other commit>``), as recorded in
benchmarks/results/README.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

os.environ["JAX_COMPILATION_CACHE_DIR"] = ""  # every compile is a real compile

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

# The paper's obstacle, the pose sampler, the timing loop and the record format of
# the clearance benchmark (importing it starts nothing: coal is imported on use).
import clearance as bench  # noqa: E402

import lpjax  # noqa: E402
from lpjax.collision import clearance  # noqa: E402


def measure(name, fn, args, repeats, **params):
    t0 = time.perf_counter()
    traced = jax.jit(fn).trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    ts = bench.timed(compiled, args, repeats)
    run = statistics.median(ts)
    bench.emit(
        name=name,
        params=params,
        trace_seconds=t1 - t0,
        lower_seconds=t2 - t1,
        compile_seconds=t3 - t2,
        run_ms=[1e3 * run, 1e3 * float(ts.min())],
        first_call_over_run=(t3 - t0) / run,
        units="s",
    )


def clearance_programs(repeats):
    obstacle = lpjax.Cuboid(bench.OBSTACLE_HL, 200.0)
    robots = (
        (lpjax.Cuboid((2.0, 1.0, 1.0), 200.0), 20_000),
        (lpjax.BentCuboid((5.0, 1.0, 1.0), 0.35, 200.0), 2_000),
    )
    for robot, n in robots:
        _, pos, quat = bench.poses(n, seed=n)
        args = (jnp.asarray(pos), jnp.asarray(quat))

        def value(a, b, robot=robot):
            return clearance(robot, lpjax.Pose(a, b), obstacle, bench.OBSTACLE_POSE).value

        def grad(a, b, value=value):
            return jax.grad(lambda a, b: jnp.sum(value(a, b)), argnums=(0, 1))(a, b)

        for label, fn in (("value", value), ("value+grad", grad)):
            measure(
                "first_call.clearance",
                fn,
                args,
                repeats,
                robot=type(robot).__name__,
                variant=label,
                batch=n,
            )


def shape_programs(repeats):
    pts = jnp.asarray(np.random.default_rng(0).normal(size=(100_000, 3)) * 3.0)
    for shape in (
        lpjax.Cuboid((2.0, 1.0, 1.0), 200.0),
        lpjax.BentCuboid((5.0, 1.0, 1.0), 0.35, 200.0),
    ):
        measure(
            "first_call.level_and_grad",
            lambda v, shape=shape: shape.level_and_grad(v),
            (pts,),
            repeats,
            shape=type(shape).__name__,
            batch=pts.shape[0],
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    shape_programs(args.repeats)
    clearance_programs(args.repeats)


if __name__ == "__main__":
    main()
