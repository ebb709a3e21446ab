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

SCENARIOS = [
    "cluttered-room",
    "spheres-ellipsoids",
    "narrow-slot",
    "curved-passage",
]


# each plan compiles its own NLP and clearance solver: 1-5 min on 2 cores, curved-passage
# 15-30 min (four dense-check refinements; see its [planner] time_limit)
@pytest.mark.slow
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
