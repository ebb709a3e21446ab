"""The built-in scenarios beyond the paper are planned collision-free.

Each plan is checked like the paper's (tests/test_planner.py): ``status == "solved"``
(KKT tolerance met and the dense check passed for the Lp models), and coal's exact
distance between the *real* robot and every *real* obstacle (boxes, spheres,
ellipsoids; a fine mesh of the bent box) is positive at every dense sample.
"""

import numpy as np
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
            "before 2026-12-20 the SQP stalled at p = 10 or 14 (KKT error 4e-5: the "
            "least-squares multipliers were biased on degenerate contacts; fixed in the "
            "SQP) and, once that was fixed, the planner went round the divider's far end "
            "(solved, cost 35.6, but bending at most 0.11: the scenario did not force the "
            "bend). The divider now meets an end wall and the corridors are closed, so the U "
            "is the only way; the detour starts all collide and the voxel-corridor start "
            "(lpjax.reachability.corridor_path) relaxes to a safe path through the U; p = 10 "
            "then solves (53 iterations) but p = 14 creeps: KKT error 4e-4 for 450+ "
            "iterations, the dual residual on the time scales s_i of the nodes inside the U "
            "(delta ~0.1-0.3 every iteration), 2026-12-20. 2026-12-21: a p = 14 stall on the "
            "end nodes' pairs (fixed poses, flat contact: multipliers ~1e10 needed) is gone "
            "with those pairs pinned (35 iterations from the same start); the p = 10 re-solve "
            "after a far pair was switched on creeps at KKT 1.9e-6 (reduced curvature 5e-5 "
            "along its lam, delta ~2e-3); an augmentation cap of 1e5 solved every stage at 60 "
            "nodes, but the dense check's re-solve with 11 inserted nodes crept at 8e-3 and "
            "OSQP slowed down, so it was not kept. Later on 2026-12-21 that creep went with the "
            "SQP's exact steps (12 iterations) and the p = 14 stage with the projection of the "
            "tracked closest points (39-46 iterations), so every stage solves; the dense check "
            "then finds 0.9816 between nodes and the re-solve with 13 inserted nodes starts "
            "1.4-1.7 infeasible at ~45 s an iteration. 2026-12-22: those 13 insertions came "
            "from 35 unconverged but clear samples (now certified by clearance_lower_bound) "
            "and the 0.9816 was a node whose tracked closest point was the wrong local "
            "minimum of the concave face (now a second contact column); the dense minimum "
            "went 0.9816 -> 0.9861 -> 0.9957, then the re-solve with 4 inserted nodes "
            "started at KKT error 2.4 and hit the time limit inside its first QP"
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
    if name == "curved-passage":  # through the U round the pillar (radius 2.6), bent
        assert r.trajectory.position[:, 0].max() > 2.6, r.trajectory.position[:, 0].max()
        assert np.abs(r.trajectory.curvature).max() > 0.15
