"""Peak memory of batch ``clearance`` over many poses (issue 6, bounded resources).

Each measurement runs in a **fresh subprocess** (so the peak is not inherited from
an earlier, larger run): it builds ``count`` random robot poses against one
obstacle and evaluates :func:`lpjax.clearance` in host-side blocks of ``--block``
poses (each block chunked by the library, ``chunk_size``), keeping only running
reductions (min value, non-finite count, converged count) so the figure measures
the solver, not storage of 10^7 results. Peak resident set size is
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) at the end.

The baseline is the same run at ``--baseline`` poses (default 10^5); the
reported ``increase`` is the difference. The bound asserted by issue 6 is 4 GiB.

Prints one JSON object per line (baseline, measurement, summary). Not a test.

    .venv/bin/python benchmarks/memory.py [--count N] [--baseline B] [--block K] [--chunk C]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

LIMIT_BYTES = 4 * 1024**3

_CHILD = r"""
import json, resource, sys, time
import numpy as np
import jax.numpy as jnp
import lpjax
from lpjax import BentCuboid, Cuboid
from lpjax.se3 import Pose

count, block, chunk, bent, seed = (int(a) for a in sys.argv[1:6])
robot = BentCuboid((1.0, 0.5, 0.5), 0.5, 20.0) if bent else Cuboid((1.0, 0.5, 0.5), 20.0)
obstacle = Cuboid((0.5, 0.5, 0.5), 4.0)
obstacle_pose = Pose(np.zeros(3))
rng = np.random.default_rng(seed)
t0 = time.perf_counter()
done = nonfinite = converged = 0
vmin = np.inf
while done < count:
    m = min(block, count - done)
    pos = rng.uniform(-5.0, 5.0, size=(block, 3))  # full blocks: one compilation
    q = rng.normal(size=(block, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    c = lpjax.clearance(robot, Pose(pos, q), obstacle, obstacle_pose, chunk_size=chunk)
    value = np.asarray(c.value)[:m]
    nonfinite += int((~np.isfinite(value)).sum())
    converged += int(np.asarray(c.converged)[:m].sum())
    vmin = min(vmin, float(value.min()))
    done += m
rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"count": count, "block": block, "chunk_size": chunk, "bent": bool(bent),
                  "peak_rss_bytes": rss_kib * 1024, "seconds": time.perf_counter() - t0,
                  "nonfinite_values": nonfinite, "converged_fraction": converged / count,
                  "min_value": vmin}))
"""


def measure(count: int, block: int, chunk: int, bent: bool, seed: int) -> dict:
    """Run one measurement in a fresh interpreter and return its JSON record."""
    args = [str(count), str(block), str(chunk), str(int(bent)), str(seed)]
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, *args], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=10**7, help="poses in the measured run")
    ap.add_argument("--baseline", type=int, default=10**5, help="poses in the baseline run")
    ap.add_argument("--block", type=int, default=10**5, help="poses per clearance call")
    ap.add_argument("--chunk", type=int, default=4096, help="clearance chunk_size")
    ap.add_argument("--bent", action="store_true", help="use a BentCuboid robot")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    base = measure(args.baseline, min(args.block, args.baseline), args.chunk, args.bent, args.seed)
    print(json.dumps({"baseline": base}), flush=True)
    run = measure(args.count, args.block, args.chunk, args.bent, args.seed)
    print(json.dumps({"measured": run}), flush=True)
    summary = {
        "count": args.count,
        "peak_rss_gib": run["peak_rss_bytes"] / 1024**3,
        "baseline_peak_rss_gib": base["peak_rss_bytes"] / 1024**3,
        "increase_mib": (run["peak_rss_bytes"] - base["peak_rss_bytes"]) / 1024**2,
        "under_4_gib": run["peak_rss_bytes"] < LIMIT_BYTES,
        "wall_seconds": time.perf_counter() - t0,
    }
    print(json.dumps({"summary": summary}), flush=True)


if __name__ == "__main__":
    main()
