"""The planner's NLP solved by IPOPT (CasADi, exact Hessians) as an independent oracle.

The same compiled NLP (the same functions, derivatives and traced parameters) is solved
by lpjax's SQP and by IPOPT from the same starting point; where both converge they
must reach the same optimal cost within 1e-4 relative. Compared: the first
continuation stage from the penalty-phase point, and the last stage from the SQP's
solution of the stage before it (both solvers start there, with the same
multipliers).
"""

import numpy as np
import pytest

from lpjax.planner import Planner
from lpjax.scenarios import load_scenario

pytest.importorskip("casadi")


def _compare(name):
    pl = Planner(load_scenario(name))
    x0, _ = pl.initial_point()
    out = []
    first = pl.schedule[0]
    a = pl.solve_stage(x0, first, solver="sqp")
    b = pl.solve_stage(x0, first, solver="ipopt")
    out.append((first, a, b))
    # walk the SQP along the ladder to the stage before the last
    x, y = a.x, a
    for p in pl.schedule[1:-1]:
        r = pl.solve_stage(x, p, y0=y, solver="sqp")
        if not r.success:
            break
        x, y = r.x, r
    last = pl.schedule[-1]
    a2 = pl.solve_stage(x, last, y0=y, solver="sqp")
    b2 = pl.solve_stage(x, last, y0=y, solver="ipopt")
    out.append((last, a2, b2))
    return pl, out


def _check(pl, results):
    compared = 0
    for p, a, b in results:
        assert b.success, (p, b.message)  # the reference must converge
        if not a.success:
            continue
        compared += 1
        rel = abs(a.f - b.f) / abs(b.f)
        assert rel < 1e-4, (p, a.f, b.f, rel)
        # and the paths agree (the spline control points; closest points on flat
        # contacts are determined only weakly, so they are not compared)
        k = pl.transcription.layout.slices["v"].start
        assert np.max(np.abs(a.x[:k] - b.x[:k])) < 1e-2 * max(1.0, np.max(np.abs(b.x[:k]))), p
    assert compared >= 1


def test_sqp_and_ipopt_reach_the_same_optimum_rigid():
    _check(*_compare("paper-rigid"))


@pytest.mark.slow  # compiles the bent-robot NLP and clearance solver: ~2-3 min on 2 cores
def test_sqp_and_ipopt_reach_the_same_optimum_bendable():
    _check(*_compare("paper-bendable"))
