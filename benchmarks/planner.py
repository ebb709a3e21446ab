"""Planner benchmark: SQP vs IPOPT on the same NLP, robustness, scaling (JSON lines).

Usage::

    python benchmarks/planner.py                       # everything (long: ~1 h on 2 cores)
    python benchmarks/planner.py --quick               # 1 repeat, 4 seeds, N = 40, 80
    python benchmarks/planner.py --only solve --scenarios paper-rigid
    python benchmarks/planner.py --only solve --no-plan   # the SQP / IPOPT ratio alone

Every line is one JSON object with ``name``, the parameters, the measured values and
their ``unit``. What is measured (all on this machine, in this run):

* ``planner.solve`` (per scenario and solver): the continuation ladder of
  :class:`lpjax.planner.Planner` from the *same* starting point (the output of the
  penalty phase) on the *same* compiled NLP, solved by the SQP
  (:mod:`lpjax.solvers.sqp`) and by IPOPT through CasADi (:mod:`lpjax.solvers.ipopt`,
  exact Hessians); wall time of the NLP solves (median over ``--repeats``, compile
  excluded and reported separately), iterations, final objective; then
  ``planner.ratio`` = SQP time / IPOPT time (target <= 0.5) and the relative cost
  difference where both converged; and ``planner.plan``: one full :func:`lpjax.plan`
  per scenario (status, cost, path length, T_f, dense min clearance).
* ``planner.robustness``: ``--seeds`` perturbed initial guesses (the straight line with
  Gaussian noise on the interior control points: position sigma = 0.15 x the
  start-goal distance, quaternion sigma = 0.15), each relaxed by the penalty phase
  (with its shortcuts: ``shortcuts`` counts those taken) and then solved along the
  ladder by both solvers from the same point; a success is a ladder that ends
  SOLVED. Target: SQP >= 18 of 20.
* ``planner.scaling``: time per SQP iteration (median of the iteration table's time
  steps, 15 iterations at the first continuation stage) for 40, 80, 160, 320
  collocation nodes with as many control points, and the log-log slope (target <= 1.1).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

import numpy as np

from lpjax.planner import Planner, plan
from lpjax.scenarios import load_scenario
from lpjax.trajectory.transcription import SplineGuess


def emit(**rec: Any) -> None:
    print(json.dumps(rec, default=float), flush=True)


def ladder(pl: Planner, x0: np.ndarray, solver: str) -> dict[str, Any]:
    """Solve the continuation stages from x0 as lpjax.plan does (pairs switched off
    far from contact, fresh closest points where pairs are switched on, re-solves);
    returns the NLP solve times, iterations, status (the clearance calls between
    solves are not counted: they are the same for both solvers)."""
    x, y = x0, None
    secs, its, status, f = 0.0, 0, "solved", float("nan")
    for p in pl.schedule:
        x = pl.prepare_stage(x, p, fresh=y is not None)
        solves = pl.run_stage(x, p, y0=y, solver=solver)
        secs += sum(r.solve_seconds for r, _ in solves)
        its += sum(r.iterations for r, _ in solves)
        r = solves[-1][0]
        f = r.f
        if not r.success:
            status = r.status.value
            break
        x, y = r.x, r
    return {"seconds": secs, "iterations": its, "status": status, "objective": f, "x": x}


def bench_solve(name: str, repeats: int, full_plan: bool = True) -> None:
    sc = load_scenario(name)
    pl = Planner(sc)
    t0 = time.perf_counter()
    x0, info = pl.initial_point()
    t_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    pl.compile(x0)
    emit(
        name="planner.setup",
        scenario=name,
        n=pl.transcription.layout.n,
        nodes=pl.transcription.n_nodes,
        initial_point_seconds=t_init,
        nlp_compile_seconds=time.perf_counter() - t0,
        penalty_compile_seconds=info.get("compile_seconds"),
        unit="s",
    )
    res = {}
    for solver in ("sqp", "ipopt"):
        runs = [ladder(pl, x0, solver) for _ in range(repeats)]
        t = [r["seconds"] for r in runs]
        res[solver] = runs[0] | {"median": statistics.median(t)}
        emit(
            name="planner.solve",
            scenario=name,
            solver=solver,
            status=runs[0]["status"],
            objective=runs[0]["objective"],
            iterations=runs[0]["iterations"],
            median_seconds=statistics.median(t),
            min_seconds=min(t),
            max_seconds=max(t),
            repeats=repeats,
            unit="s",
        )
    a, b = res["sqp"], res["ipopt"]
    both = a["status"] == "solved" and b["status"] == "solved"
    emit(
        name="planner.ratio",
        scenario=name,
        sqp_over_ipopt=a["median"] / b["median"],
        target=0.5,
        both_solved=both,
        relative_cost_difference=(
            abs(a["objective"] - b["objective"]) / abs(b["objective"]) if both else None
        ),
        unit="ratio",
    )
    if not full_plan:
        return
    r = plan(sc, verbose=False)
    emit(
        name="planner.plan",
        scenario=name,
        solver="sqp",
        status=r.status,
        cost=r.cost,
        path_length=r.path_length,
        paper_cost=r.paper_cost,
        final_time=r.final_time,
        iterations=r.iterations,
        dense_min_clearance=r.dense_min_clearance,
        solve_seconds=r.solve_seconds,
        compile_seconds=r.compile_seconds,
        nodes=r.collocation.t.size,
        unit="s",
    )


def perturbed(pl: Planner, rng: np.random.Generator) -> SplineGuess:
    tr = pl.transcription
    g = tr.straight_line()
    P = g.position.copy()
    Q = g.quaternion.copy()
    P[1:-1] += 0.15 * tr.L_ref * rng.standard_normal(P[1:-1].shape)
    Q[1:-1] += 0.15 * rng.standard_normal(Q[1:-1].shape)
    return SplineGuess(P, Q, g.curvature.copy())


def bench_robustness(name: str, seeds: int) -> None:
    pl = Planner(load_scenario(name))
    wins = {"sqp": 0, "ipopt": 0}
    costs: dict[str, list[float]] = {"sqp": [], "ipopt": []}
    for seed in range(seeds):
        guess = perturbed(pl, np.random.default_rng(seed))
        x0, pinfo = pl.initial_point(guess)
        for solver in ("sqp", "ipopt"):
            r = ladder(pl, x0, solver)
            ok = r["status"] == "solved"
            wins[solver] += ok
            if ok:
                costs[solver].append(r["objective"])
            emit(
                name="planner.robustness.run",
                scenario=name,
                solver=solver,
                seed=seed,
                shortcuts=len(pinfo["shortcuts"]),
                status=r["status"],
                objective=r["objective"],
                iterations=r["iterations"],
                seconds=r["seconds"],
                unit="s",
            )
    for solver in ("sqp", "ipopt"):
        c = costs[solver]
        emit(
            name="planner.robustness",
            scenario=name,
            solver=solver,
            successes=wins[solver],
            seeds=seeds,
            target=int(np.ceil(0.9 * seeds)) if solver == "sqp" else None,
            cost_min=min(c) if c else None,
            cost_max=max(c) if c else None,
            unit="count",
        )


def bench_scaling(sizes: list[int], iters: int = 15) -> None:
    sc = load_scenario("paper-rigid")
    rows = []
    for n in sizes:
        pl = Planner(sc, collocation=n, control_points=n)
        x0, _ = pl.initial_point()
        t0 = time.perf_counter()
        pl.compile(x0)
        tc = time.perf_counter() - t0
        r = pl.solve_stage(x0, pl.schedule[0], max_iter=iters)
        times = np.diff([h["time"] for h in r.history])
        per = float(np.median(times)) if times.size else float("nan")
        rows.append((n, per))
        emit(
            name="planner.scaling.point",
            collocation=n,
            variables=pl.transcription.layout.n,
            iterations=r.iterations,
            median_seconds_per_iteration=per,
            compile_seconds=tc,
            unit="s",
        )
    if len(rows) >= 2:
        ln = np.log([r[0] for r in rows])
        lt = np.log([r[1] for r in rows])
        slope = float(np.polyfit(ln, lt, 1)[0])
        emit(
            name="planner.scaling",
            collocation=[r[0] for r in rows],
            seconds_per_iteration=[r[1] for r in rows],
            loglog_slope=slope,
            target=1.1,
            unit="slope",
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", default="paper-rigid,paper-bendable")
    ap.add_argument("--only", choices=["solve", "robustness", "scaling"], action="append")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--sizes", default="40,80,160,320")
    ap.add_argument("--quick", action="store_true", help="1 repeat, 4 seeds, N = 40, 80")
    ap.add_argument(
        "--no-plan",
        action="store_true",
        help="solve: skip the closing full lpjax.plan per scenario (the ratio alone)",
    )
    a = ap.parse_args(argv)
    if a.quick:
        a.repeats, a.seeds, a.sizes = 1, 4, "40,80"
    what = set(a.only or ["solve", "robustness", "scaling"])
    names = [s for s in a.scenarios.split(",") if s]
    if "solve" in what:
        for name in names:
            bench_solve(name, a.repeats, full_plan=not a.no_plan)
    if "robustness" in what:
        for name in names:
            bench_robustness(name, a.seeds)
    if "scaling" in what:
        bench_scaling([int(s) for s in a.sizes.split(",")])
    return 0


if __name__ == "__main__":
    sys.exit(main())
