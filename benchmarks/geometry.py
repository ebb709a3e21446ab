"""Throughput of the geometry kernel: body level + gradient for 10^6 points.

Compares ``jax.jit`` of ``shape.level`` + ``shape.grad`` (the public, vectorised API;
float64) with a straightforward vectorised numpy implementation of the same
mathematics (overflow-free scaled Lp norm, its bounded gradient, the
cancellation-free inverse bend map and its closed-form Jacobian), measured in the
same run on the same points, with the shape passed to the jitted function and
closed over by it (its parameters then compile-time constants). Compile time is
measured separately
(``jax.jit(f).lower(...).compile()``); run times are medians over repeats.

Prints one JSON object per line: the compile time, the timing of each
implementation (median, min, max, interquartile range over repeats, points/s),
interleaved (a, b, a, b: each call follows the other implementation's, so caches,
the allocator's free memory and the thread pool are cold) and back to back (groups of
calls of one implementation in a row: the steady state of a loop of evaluations), the
timing of a "memory floor" kernel with the same inputs and outputs and almost no
arithmetic (what writing the outputs alone costs here), and the speed-up jax / numpy
with the ceiling numpy / floor that no kernel can pass. Not a test: nothing is
asserted.

    .venv/bin/python benchmarks/geometry.py [--points N] [--repeats R] [--malloc-tuned]

``--malloc-tuned`` re-runs the script with glibc's ``MALLOC_MMAP_THRESHOLD_`` and
``MALLOC_TRIM_THRESHOLD_`` raised (set before the process starts, so for numpy and
JAX alike; every record then carries ``"malloc_tuned": true``). By default glibc
serves each buffer above its mmap threshold (at most 32 MiB) with fresh pages and
unmaps it when freed, so every call of a 10^6-point kernel page-faults its
temporaries and outputs in again: ``perf`` showed 41 % of the JAX run time in the
kernel (page faults, page clearing) on 2026-12-21.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import sys
import time

_MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(2**32), "MALLOC_TRIM_THRESHOLD_": str(2**33)}
if "--malloc-tuned" in sys.argv and any(os.environ.get(k) != v for k, v in _MALLOC_ENV.items()):
    # glibc reads these once, at start-up: re-execute with them set
    os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **_MALLOC_ENV})

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import lpjax  # noqa: E402, F401  (x64)
from lpjax.geometry import BentCuboid, Cuboid  # noqa: E402


def _floor_kernel(v):
    """The least work with the kernel's inputs and outputs: (n, 3) in, (n,) and (n, 3)
    out, one add and one abs per coordinate. Its run time bounds from below what any
    jitted level + gradient can take here (the outputs must be written), so
    numpy_time / floor_time is the highest ratio reachable on this machine."""
    return jnp.abs(v[:, 0]) + jnp.abs(v[:, 1]) + jnp.abs(v[:, 2]), v + 1.0


# ----------------------------------------------------------------------------- numpy peer
def np_lp_level_grad(x, sigma, p):
    """Weighted Lp norm and its gradient, vectorised numpy, scaled so p = 200 is safe."""
    a = np.abs(x) / sigma
    m = a.max(axis=-1, keepdims=True)
    safe = m > 0
    m_safe = np.where(safe, m, 1.0)
    n = m_safe * np.sum((a / m_safe) ** p, axis=-1, keepdims=True) ** (1.0 / p)
    n = np.where(safe, n, 0.0)
    n_safe = np.where(safe, n, 1.0)
    g = np.where(safe, np.sign(x) / sigma * (a / n_safe) ** (p - 1.0), 0.0)
    return n[..., 0], g


def np_bent_level_grad(v, sigma, kappa, p):
    """F(v) = ||B^{-1}(v)|| and J^T grad N, vectorised numpy (kappa != 0 here)."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    a = 1.0 + kappa * y
    b = -kappa * x
    r = np.hypot(a, b)
    big_x = np.arctan2(b, a) / kappa
    big_y = (kappa * x * x + y * (1.0 + a)) / (r + 1.0)
    u = np.stack([big_x, big_y, z], axis=-1)
    n, gu = np_lp_level_grad(u, sigma, p)
    r2 = r * r
    gx = gu[:, 0] * (-a / r2) + gu[:, 1] * (kappa * x / r)
    gy = gu[:, 0] * (kappa * x / r2) + gu[:, 1] * (a / r)
    return n, np.stack([gx, gy, gu[:, 2]], axis=-1)


# ----------------------------------------------------------------------------- timing
def timed_pair(fn_a, fn_b, repeats):
    """Interleaved repeats (a, b, a, b, ...): on a shared machine both see the same load."""
    times_a, times_b = [], []
    out_a = out_b = None
    for _ in range(repeats):
        for fn, times in ((fn_a, times_a), (fn_b, times_b)):
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn())
            times.append(time.perf_counter() - t0)
            if fn is fn_a:
                out_a = out
            else:
                out_b = out
    return np.array(times_a), out_a, np.array(times_b), out_b


def timed_back_to_back(fn_a, fn_b, repeats, groups=3):
    """``groups`` rounds of ``repeats`` calls of a in a row, then of b in a row: each
    implementation in its steady state (caches, allocator and thread pool warm from
    its own previous call), as a loop of batch evaluations sees it."""
    times_a, times_b = [], []
    for _ in range(groups):
        for fn, times in ((fn_a, times_a), (fn_b, times_b)):
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn())
                times.append(time.perf_counter() - t0)
    return np.array(times_a), np.array(times_b)


def stats(times, n_points):
    q1, med, q3 = np.percentile(times, [25, 50, 75])
    return {
        "median_s": float(med),
        "min_s": float(times.min()),
        "max_s": float(times.max()),
        "iqr_s": float(q3 - q1),
        "repeats": int(times.size),
        "points_per_s": float(n_points / med),
    }


def emit(record):
    print(json.dumps(record), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument(
        "--malloc-tuned",
        action="store_true",
        help="raise glibc's mmap and trim thresholds (module docstring)",
    )
    args = parser.parse_args()
    n = args.points
    common = {
        "n_points": n,
        "dtype": "float64",
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "malloc_tuned": bool(args.malloc_tuned),
    }
    rng = np.random.default_rng(0)
    hl = np.array([2.0, 1.0, 1.0])
    cases = [
        ("Cuboid", Cuboid(hl, 200.0), {"half_lengths": hl.tolist(), "p": 200.0}),
        # a non-integer p: every power by exp(e log r) (no repeated squaring)
        ("Cuboid", Cuboid(hl, 200.5), {"half_lengths": hl.tolist(), "p": 200.5}),
        (
            "BentCuboid",
            BentCuboid(hl, 0.3927, 200.0),
            {"half_lengths": hl.tolist(), "curvature": 0.3927, "p": 200.0},
        ),
    ]

    def level_and_grad(shape, v):
        return shape.level_and_grad(v)  # one pass: the shared powers are computed once

    for name, shape, params in cases:
        # points in a box 1.5x the body: a mix of inside and outside
        pts_np = rng.uniform(-1.5, 1.5, (n, 3)) * hl
        pts = jnp.asarray(pts_np)
        head = {"shape": name, **params, **common}

        t0 = time.perf_counter()
        compiled = jax.jit(level_and_grad).lower(shape, pts).compile()
        emit({"name": "geometry_level_grad_compile", **head,
              "compile_s": time.perf_counter() - t0, "unit": "s"})  # fmt: skip

        run_jax = functools.partial(compiled, shape, pts)
        if name == "Cuboid":
            run_np = functools.partial(np_lp_level_grad, pts_np, hl, params["p"])
        else:
            run_np = functools.partial(
                np_bent_level_grad, pts_np, hl, params["curvature"], params["p"]
            )
        jax.block_until_ready(run_jax())  # warm-up (allocator, caches)
        run_np()
        jax_times, (lv, gv), np_times, (ln, gn) = timed_pair(run_jax, run_np, args.repeats)
        jax_stats = stats(jax_times, n)
        np_stats = stats(np_times, n)
        emit({"name": "geometry_level_grad", "impl": "jax.jit(shape.level_and_grad)", **head,
              **jax_stats, "unit": "s"})  # fmt: skip
        emit({"name": "geometry_level_grad", "impl": "numpy (vectorised)", **head,
              **np_stats, "unit": "s"})  # fmt: skip

        b2b_jax, b2b_np = timed_back_to_back(run_jax, run_np, max(3, args.repeats // 3))
        b2b_jax_stats = stats(b2b_jax, n)
        b2b_np_stats = stats(b2b_np, n)
        emit({"name": "geometry_level_grad_back_to_back", "impl": "jax.jit(shape.level_and_grad)",
              **head, **b2b_jax_stats, "unit": "s"})  # fmt: skip
        emit({"name": "geometry_level_grad_back_to_back", "impl": "numpy (vectorised)", **head,
              **b2b_np_stats, "unit": "s"})  # fmt: skip

        # the shape closed over by the jitted function (its parameters compile-time
        # constants), the other way a user writes it
        closed = jax.jit(lambda v, shape=shape: shape.level_and_grad(v)).lower(pts).compile()
        run_closed = functools.partial(closed, pts)
        jax.block_until_ready(run_closed())
        closed_times, _, np_times_c, _ = timed_pair(run_closed, run_np, args.repeats)
        closed_stats = stats(closed_times, n)
        emit({"name": "geometry_level_grad", "impl": "jax.jit(shape closed over)", **head,
              **closed_stats, "unit": "s"})  # fmt: skip

        floor = jax.jit(_floor_kernel).lower(pts).compile()
        jax.block_until_ready(floor(pts))
        floor_times, _, _, _ = timed_pair(functools.partial(floor, pts), lambda: 0, args.repeats)
        floor_stats = stats(floor_times, n)
        emit({"name": "geometry_memory_floor", "impl": "jax.jit(abs-sum, v + 1)", **head,
              **floor_stats, "unit": "s"})  # fmt: skip

        # same answers (so the comparison is of equal work)
        emit(
            {
                "name": "geometry_level_grad_speedup",
                **head,
                "ratio_jax_over_numpy": np_stats["median_s"] / jax_stats["median_s"],
                "ceiling_ratio_numpy_over_memory_floor": (
                    np_stats["median_s"] / floor_stats["median_s"]
                ),
                "ratio_of_paired_repeats_median": float(np.median(np_times / jax_times)),
                "ratio_back_to_back": b2b_np_stats["median_s"] / b2b_jax_stats["median_s"],
                "ratio_closed_over": float(np.median(np_times_c)) / closed_stats["median_s"],
                "target_ratio": 20.0,
                "max_rel_diff_level": float(
                    np.max(np.abs(np.asarray(lv) - ln) / np.maximum(ln, 1e-300))
                ),
                "max_abs_diff_grad": float(np.max(np.abs(np.asarray(gv) - gn))),
            }
        )


if __name__ == "__main__":
    main()
