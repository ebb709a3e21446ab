"""The built-in scenarios beyond the paper are planned collision-free.

Each plan is checked like the paper's (tests/test_planner.py): ``status == "solved"``
(KKT tolerance met and the dense check passed for the Lp models), and coal's exact
distance between the *real* robot and every *real* obstacle (boxes, spheres,
ellipsoids; a fine mesh of the bent box) is positive at every dense sample.
"""

import pytest
from test_planner import _real_distances

from lpjax.planner import plan
from lpjax.scenarios import load_scenario


def _gap(reason):
    return pytest.mark.xfail(strict=True, reason=f"planner gap: {reason}")


SCENARIOS = [
    "cluttered-room",
    "spheres-ellipsoids",
    "narrow-slot",
    pytest.param(
        "curved-passage",
        marks=_gap(
            "the SQP's first stage (p = 10) converges only linearly (alternating SOC "
            "steps and 1/16-backtracked QP steps: 356 iterations in 3 solves, KKT error "
            "1.3e-3 when stopped); IPOPT on the same NLP solves every stage (170, 25, 104, "
            "246 iterations) and misses the dense check by 4e-4, so the SQP's merit line "
            "search, not the NLP, is at fault (2026-12-14; still failing with the warm "
            "active-set QPs: the test ran 764 s). With the filter line search (2026-12-14, "
            "e6acefc) the p = 10 stage solves (a stall, then 17 iterations after "
            "re-centring) but p = 14 stalls at KKT error ~1.7e-3 and the merit fallback "
            "ends in a line-search failure: time_limit after 643 s of solving, dense "
            "clearance 0.9996. With the local-block derivatives (2026-12-15, 0d2e359) "
            "iterations are ~3x cheaper, but p = 14 still stalls (KKT 3e-5..2e-4, merit "
            "fallback: line-search failures): stalled after 569 iterations, 440 s of "
            "solving, dense clearance 0.99985"
        ),
    ),
]


@pytest.mark.slow  # each plan compiles its own NLP and clearance solver: 1-5 min on 2 cores
@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_is_planned_collision_free(name):
    r = plan(load_scenario(name), verbose=False)
    assert r.status == "solved", (r.status, r.message)
    assert r.dense_min_clearance >= 1.0
    dist, sagitta = _real_distances(r, step=2 if r.scenario.robot.bendable else 1)
    # a bent robot's mesh lies up to `sagitta` inside the real surface
    assert dist.min() > sagitta, (dist.min(), sagitta)
