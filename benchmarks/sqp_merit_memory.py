"""SQP line searches on the planner's NLPs: l1 merit (monotone or not) vs the filter.

For one scenario, solves the continuation ladder (as ``benchmarks/planner.py`` does) with
``SQPOptions(globalization="merit", merit_memory=M)`` for each M given, and with
``globalization="filter"`` when ``--filter`` is given, from the straight-line start or
from the seeded perturbed starts of the robustness benchmark, and prints one JSON line
per solve (status, objective, SQP iterations, NLP solve seconds). A filter ladder
includes the planner's fallback to the merit line search for a stage it does not solve.
Not a test.

    .venv/bin/python benchmarks/sqp_merit_memory.py [paper-rigid] [--memory 1,16] [--filter]
    .venv/bin/python benchmarks/sqp_merit_memory.py paper-bendable --memory 1 --filter --seeds 0,5
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
from planner import ladder, perturbed

from lpjax.planner import Planner
from lpjax.scenarios import load_scenario


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario", nargs="?", default="paper-rigid")
    ap.add_argument("--memory", default="1,16", help="comma-separated merit_memory values")
    ap.add_argument("--filter", action="store_true", help="also the filter line search")
    ap.add_argument("--seeds", default="", help="perturbed starts (default: straight line)")
    a = ap.parse_args(argv)
    memories = [int(m) for m in a.memory.split(",") if m]
    seeds = [int(s) for s in a.seeds.split(",") if s] or [None]
    pl = Planner(load_scenario(a.scenario))
    for seed in seeds:
        guess = None if seed is None else perturbed(pl, np.random.default_rng(seed))
        x0, _ = pl.initial_point(guess)
        variants = [("merit", m) for m in memories] + ([("filter", 1)] if a.filter else [])
        for glob, m in variants:
            pl.sqp_options = {"globalization": glob, "merit_memory": m}
            t0 = time.perf_counter()
            r = ladder(pl, x0, "sqp")
            rec = {
                "name": "planner.merit_memory",
                "scenario": a.scenario,
                "seed": seed,
                "globalization": glob,
                "merit_memory": m,
                "status": r["status"],
                "objective": r["objective"],
                "iterations": r["iterations"],
                "solve_seconds": r["seconds"],
                "wall_seconds": time.perf_counter() - t0,
            }
            print(json.dumps(rec), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
