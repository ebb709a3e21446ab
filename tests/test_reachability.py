"""lpjax.reachability: the infeasibility certificate (a proof, so it must be sound).

Soundness of each step is checked against the shapes' own level functions (the ball
inside every robot pose, the box inside every obstacle model); the verdicts on
the enclosed goal (proof), on the same cage with one wall removed and on every
built-in scenario (no verdict) show that it neither misses the sealed pocket nor
claims one that is not there; and plan() on the enclosed goal stops with the proof.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import lpjax  # noqa: F401  (x64)
from lpjax.geometry import BentCuboid, Cuboid
from lpjax.geometry.shapes import max_valid_curvature
from lpjax.planner import plan
from lpjax.reachability import corridor_path, reachability, robot_ball_radius
from lpjax.scenarios import load_scenario
from lpjax.scenarios.loader import builtin_names

ENCLOSED = Path(__file__).parent / "data" / "goal-enclosed.toml"


def _sphere(n=4000, seed=0):
    d = np.random.default_rng(seed).standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # and the worst directions of a box: axes, edge and corner diagonals
    extra = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, 1, 1]])
    extra = extra / np.linalg.norm(extra, axis=1, keepdims=True)
    return np.concatenate([d, extra, -extra])


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 4.0, 20.0, 200.0])
def test_ball_lies_in_every_regular_robot(p):
    hl = np.array([2.0, 1.0, 0.4])
    shape = Cuboid(hl, p)
    rho = robot_ball_radius(shape)
    level = np.asarray(shape.level(jnp.asarray(rho * _sphere())))
    assert np.all(level <= 1.0 + 1e-12), level.max()
    # and it is the largest such ball (not an arbitrarily small one): touching for p >= 2
    if p >= 2.0:
        assert np.max(level) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("frac", [0.25, 0.6, 0.99])
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_ball_lies_in_the_bent_robot_for_every_curvature_up_to_the_bound(frac, sign):
    hl = np.array([2.0, 1.0, 0.5])
    k_max = frac * max_valid_curvature(hl)
    rho = robot_ball_radius(Cuboid(hl, 20.0), k_max)
    pts = jnp.asarray(rho * _sphere(2000))
    for k in np.linspace(0.0, k_max, 5):
        level = np.asarray(BentCuboid(hl, sign * k, 20.0).level(pts))
        assert np.all(level <= 1.0 + 1e-12), (k, level.max())


@pytest.mark.parametrize("p", [1.0, 2.0, 20.0, 1000.0])
def test_obstacle_inscribed_box_corners_lie_in_the_body(p):
    hl = np.array([3.0, 0.5, 1.2])
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * 3)).reshape(3, -1).T * hl * 3.0 ** (-1.0 / p)
    level = np.asarray(Cuboid(hl, p).level(jnp.asarray(corners)))
    assert np.all(level <= 1.0 + 1e-12)


def test_enclosed_goal_is_proven_unreachable():
    r = reachability(load_scenario(ENCLOSED))
    assert r.reachable is False
    assert set(r.enclosing) == {"east", "west", "north", "south", "top", "bottom"}
    assert "unreachable (proof)" in r.reason and "\n" not in r.reason
    assert r.blocked > 0 and r.radius > 1.0


@pytest.mark.parametrize("wall", ["east", "top"])
def test_an_open_cage_gets_no_verdict(wall):
    sc = load_scenario(ENCLOSED)
    opened = dataclasses.replace(sc, obstacles=tuple(o for o in sc.obstacles if o.name != wall))
    r = reachability(opened)
    assert r.reachable is None, r.reason
    assert "connected" in r.reason


@pytest.mark.parametrize("name", builtin_names())
def test_no_builtin_scenario_is_claimed_unreachable(name):
    r = reachability(load_scenario(name))
    assert r.reachable is None, r.reason


def test_coarse_grids_stay_sound_and_bad_sizes_are_rejected():
    sc = load_scenario(ENCLOSED)
    coarse = reachability(sc, max_voxels=1000)
    assert coarse.voxel > reachability(sc).voxel
    assert coarse.reachable in (False, None)  # weaker, never a wrong "reachable"
    with pytest.raises(ValueError, match="max_voxels"):
        reachability(sc, max_voxels=10)
    with pytest.raises(ValueError, match="max_abs_curvature"):
        robot_ball_radius(Cuboid([1.0, 1.0, 1.0], 4.0), -1.0)


@pytest.fixture(scope="module")
def enclosed_plan():
    return plan(load_scenario(ENCLOSED), verbose=False)


def test_plan_on_the_enclosed_goal_stops_with_the_proof(enclosed_plan, tmp_path):
    r = enclosed_plan
    assert r.status == "infeasible" and not r.success
    assert "unreachable (proof)" in r.message
    assert r.iterations == 0 and r.stages == [] and r.history == []
    assert math.isnan(r.kkt_residual) and math.isnan(r.max_violation)
    # the returned (straight-line) path is labelled and indeed crosses the cage
    assert r.dense_min_clearance < 1.0
    r.save(tmp_path)
    d = json.loads((tmp_path / "result.json").read_text())
    assert d["status"] == "infeasible" and d["kkt_residual"] is None


# ----------------------------------------------------------------------- corridor path
def test_corridor_path_goes_round_the_divider_through_the_u():
    """curved-passage: the only way from the start (above the divider) to the goal
    (below it) is the U around the pillar. The path is checked against the geometry
    kernel's level function of each obstacle grown by the robot's thickness (not the
    search's own numpy formula), and for continuity on the grid."""
    sc = load_scenario("curved-passage")
    path = corridor_path(sc)
    assert path is not None
    start, goal = sc.start.build(), sc.goal.build()
    np.testing.assert_array_equal(path[0], np.asarray(start.position))
    np.testing.assert_array_equal(path[-1], np.asarray(goal.position))
    r = float(np.min(np.asarray(sc.build_robot(curvature=0.0).half_lengths)))
    for shape, pose in sc.build_obstacles():
        grown = Cuboid(np.asarray(shape.half_lengths) + r, shape.p)
        local = (path[1:-1] - np.asarray(pose.position)) @ np.asarray(pose.rotation_matrix())
        assert np.all(np.asarray(grown.level(jnp.asarray(local))) >= 1.0 - 1e-9)
    steps = np.linalg.norm(np.diff(path[1:-1], axis=0), axis=1)
    assert steps.max() < 0.6 * r  # neighbouring voxels (edge r / 3, diagonal < 0.58 r)
    # round the pillar (radius 2.6) on its far side, not round the divider's end
    assert path[:, 0].max() > 2.6 + 0.9 * r
    assert path[:, 0].min() > -20.0


def test_corridor_path_is_none_for_a_sealed_goal_and_checks_its_arguments():
    sc = load_scenario(ENCLOSED)
    assert corridor_path(sc) is None
    with pytest.raises(ValueError, match="inflate"):
        corridor_path(sc, inflate=-1.0)
    with pytest.raises(ValueError, match="max_voxels"):
        corridor_path(sc, max_voxels=10)


def test_corridor_candidate_follows_the_path_with_continuous_orientations():
    from lpjax.planner import Planner
    from lpjax.se3 import quat_rotate
    from lpjax.trajectory.initial import corridor_candidate

    sc = load_scenario("curved-passage")
    tr = Planner(sc).transcription
    path = corridor_path(sc)
    g = corridor_candidate(tr, path)
    n = tr.n_ctrl
    assert g.position.shape == (n, 3) and g.quaternion.shape == (n, 4)
    np.testing.assert_allclose(g.position[[0, -1]], [tr.p_start, tr.p_goal])
    np.testing.assert_allclose(g.quaternion[[0, -1]], [tr.q_start, tr.q_goal])
    np.testing.assert_allclose(np.linalg.norm(g.quaternion, axis=1), 1.0, atol=1e-12)
    # no sign flips between neighbours (the spline of quaternions never passes near 0)
    assert np.all(np.sum(g.quaternion[1:] * g.quaternion[:-1], axis=1) > 0.5)
    # the robot's axis e0 along the path's tangent at the interior control points
    e0 = np.asarray(quat_rotate(jnp.asarray(g.quaternion), jnp.asarray([1.0, 0.0, 0.0])))
    t = np.gradient(g.position, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    assert np.all(np.abs(np.sum(e0[1:-1] * t[1:-1], axis=1)) > 0.95)
    # the control points lie on (near) the polyline: within a voxel after smoothing
    d = np.min(np.linalg.norm(g.position[:, None] - path[None], axis=-1), axis=1)
    assert d.max() < 0.5
    with pytest.raises(ValueError, match="path"):
        corridor_candidate(tr, path[:, :2])
