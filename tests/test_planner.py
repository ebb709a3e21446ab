"""lpjax.planner.plan on the paper's two experiments, checked against independent oracles.

* coal: exact distances between the *real* boxes (rigid robot: coal.Box; bendable robot:
  a fine triangle mesh of the real bent box, coal.BVHModelOBBRSS) at every dense sample;
* the control bounds of the paper, on the returned trajectory;
* the behaviour the paper reports (section VII), measured on the trajectory.

Each scenario is planned once per module (fixtures); the plans take most of this
file's run time (compilation of the NLP derivatives and of the clearance solver).
"""

import copy
import dataclasses
import json
import math

import coal
import numpy as np
import pytest

from lpjax.geometry.shapes import BentCuboid
from lpjax.planner import Planner, PlanResult, continuation_schedule, plan
from lpjax.scenarios import load_scenario
from lpjax.se3 import quat_to_matrix
from lpjax.trajectory.initial import PenaltyOptions


@pytest.fixture(scope="module")
def rigid():
    return plan(load_scenario("paper-rigid"), verbose=False)


@pytest.fixture(scope="module")
def bendable():
    return plan(load_scenario("paper-bendable"), verbose=False)


def _rot(q):
    return np.asarray(quat_to_matrix(np.asarray(q, dtype=np.float64)))


def _box_mesh(hl, kappa, n_long=80, n_short=6):
    """Triangle mesh of the real bent box B([-s1, s1] x [-s2, s2] x [-s3, s3]).

    Returns (vertices, triangles, sagitta): the largest chord-to-arc gap of the mesh
    (convex faces lie up to that far inside the real surface).
    """
    hl = np.asarray(hl, dtype=np.float64)
    body = BentCuboid(hl, kappa, 200.0)
    verts, tris = [], []
    axes_n = {0: n_long, 1: n_short, 2: n_short}
    for axis in range(3):
        for sign in (1.0, -1.0):
            a1, a2 = [i for i in range(3) if i != axis]
            s1 = np.linspace(-1, 1, axes_n[a1] + 1)
            s2 = np.linspace(-1, 1, axes_n[a2] + 1)
            g1, g2 = np.meshgrid(s1, s2, indexing="ij")
            u = np.zeros(g1.shape + (3,))
            u[..., axis] = sign * hl[axis]
            u[..., a1] = g1 * hl[a1]
            u[..., a2] = g2 * hl[a2]
            v = np.asarray(body.bend(u)).reshape(-1, 3)
            base = sum(len(x) for x in verts)
            n1, n2 = g1.shape
            idx = base + np.arange(n1 * n2).reshape(n1, n2)
            for i in range(n1 - 1):
                for j in range(n2 - 1):
                    tris.append([idx[i, j], idx[i + 1, j], idx[i + 1, j + 1]])
                    tris.append([idx[i, j], idx[i + 1, j + 1], idx[i, j + 1]])
            verts.append(v)
    r_out = 1.0 / max(abs(kappa), 1e-12) + hl[1]
    dtheta = 2 * hl[0] * abs(kappa) / n_long
    sagitta = r_out * (1 - math.cos(dtheta / 2)) if abs(kappa) > 1e-12 else 0.0
    return np.concatenate(verts), np.asarray(tris, dtype=np.int64), sagitta


def _coal_mesh(verts, tris):
    m = coal.BVHModelOBBRSS()
    m.beginModel(len(tris), len(verts))
    m.addVertices(np.asarray(verts, dtype=np.float64))
    m.addTriangles(np.asarray(tris, dtype=np.int64))
    m.endModel()
    return m


def _coal_shape(spec):
    """The real obstacle (not its Lp model) as a coal geometry."""
    hl = [float(h) for h in spec.half_lengths]
    if spec.kind == "sphere":
        return coal.Sphere(hl[0])
    if spec.kind == "ellipsoid":
        return coal.Ellipsoid(*hl)
    return coal.Box(*(2 * h for h in hl))


def _real_distances(result: PlanResult, step: int = 1):
    """coal distance between the real robot and each real obstacle at the dense samples."""
    sc = result.scenario
    tr = result.trajectory
    obstacles = [(_coal_shape(o.shape), o.pose) for o in sc.obstacles]
    out = []
    worst_sagitta = 0.0
    for k in range(0, tr.t.size, step):
        ta = coal.Transform3s(_rot(tr.quaternion[k]), np.asarray(tr.position[k], float))
        if sc.robot.bendable:
            v, t, sag = _box_mesh(sc.robot.shape.half_lengths, float(tr.curvature[k]))
            geom = _coal_mesh(v, t)
            worst_sagitta = max(worst_sagitta, sag)
        else:
            geom = coal.Box(*map(float, 2 * np.asarray(sc.robot.shape.half_lengths)))
        row = []
        for box, pose in obstacles:
            tb = coal.Transform3s(_rot(pose.quaternion), np.asarray(pose.position, float))
            req, res = coal.DistanceRequest(), coal.DistanceResult()
            row.append(coal.distance(geom, ta, box, tb, req, res))
        out.append(row)
    return np.asarray(out), worst_sagitta


# ----------------------------------------------------------------------------- cheap
def test_continuation_schedule_ratios():
    s = continuation_schedule((4.0, 6.0, 10.0, 14.0, 20.0), 20.0)
    assert s[0] == 4.0 and s[-1] == 20.0
    assert all(b / a <= 1.5 + 1e-12 for a, b in zip(s, s[1:], strict=False))
    assert continuation_schedule((4.0,), 100.0)[-1] == 100.0
    # 10 / 4 = 2.5 needs three steps of ratio 2.5^(1/3) = 1.357 (two would be 1.58 > 1.5)
    np.testing.assert_allclose(
        continuation_schedule((4.0, 50.0), 10.0), [4.0 * 2.5 ** (i / 3) for i in range(4)]
    )
    with pytest.raises(ValueError, match="p"):
        continuation_schedule((4.0,), float("nan"))


def test_stage_falls_back_to_the_merit_line_search_when_the_filter_fails(monkeypatch):
    """run_stage: the SQP stage solves use the filter line search; a stage it does not
    solve is solved again from its start (same x, multipliers and active pairs) with
    the l1 merit line search, and the note says so. A time limit is not retried."""
    from types import SimpleNamespace

    from lpjax.planner import STAGE_GLOBALIZATION
    from lpjax.solvers import Status

    assert STAGE_GLOBALIZATION == "filter"
    pl = Planner(load_scenario("paper-rigid"))
    pl.active = np.ones((3, 1), bool)
    calls = []

    def fake(x, p, *, y0, margin, solver, verbose, time_limit, max_iter, globalization):
        calls.append((x.copy(), y0, globalization, pl.active.copy()))
        pl.active = np.zeros((3, 1), bool)  # a solve may switch pairs on or off
        status = outcome[globalization]
        return SimpleNamespace(
            x=x + 1.0,
            iterations=5,
            success=status is Status.SOLVED,
            status=status,
            kkt=SimpleNamespace(error=float("nan")),  # no pair waking, no re-centring
        )

    monkeypatch.setattr(pl, "solve_stage", fake)
    x0 = np.zeros(4)
    outcome = {"filter": Status.QP_FAILURE, "merit": Status.SOLVED}
    out = pl.run_stage(x0, 4.0, y0="y")
    assert [c[2] for c in calls] == ["filter", "merit"]
    assert all(np.array_equal(c[0], x0) and c[1] == "y" for c in calls)
    assert calls[1][3].all()  # the stage's own active pairs restored
    assert out[-1][0].success and len(out) == 2
    assert "merit line search" in out[0][1]["note"]
    calls.clear()
    outcome = {"filter": Status.TIME_LIMIT, "merit": Status.SOLVED}
    out = pl.run_stage(x0, 4.0)
    assert [c[2] for c in calls] == ["filter"] and not out[-1][0].success
    calls.clear()
    pl.sqp_options = {"globalization": "merit"}  # the caller's choice is kept: no fallback
    outcome = {"merit": Status.QP_FAILURE}
    pl.run_stage(x0, 4.0)
    assert [c[2] for c in calls] == ["merit"]


def test_a_creeping_filter_stage_falls_back_at_once(monkeypatch):
    """A filter solve that ends STALLED because it creeps (every Hessian shifted) is not
    re-centred: the stage goes straight to the merit fallback. Other stalls are
    re-centred first (up to MAX_RESOLVES times), as before."""
    from types import SimpleNamespace

    from lpjax.planner import MAX_RESOLVES
    from lpjax.solvers import Status

    pl = Planner(load_scenario("paper-rigid"))
    pl.active = np.ones((3, 1), bool)
    calls = []

    def fake(x, p, *, y0, margin, solver, verbose, time_limit, max_iter, globalization):
        calls.append(globalization)
        ok = globalization == "merit"
        return SimpleNamespace(
            x=x + 1.0,
            iterations=5,
            success=ok,
            status=Status.SOLVED if ok else Status.STALLED,
            kkt=SimpleNamespace(error=0.07),  # finite: a re-centring is possible
            info={"stall": None if ok else kind},
        )

    monkeypatch.setattr(pl, "solve_stage", fake)
    monkeypatch.setattr(pl, "wake_pairs", lambda x, p, start=None: (0, x, False))
    kind = "creep"
    out = pl.run_stage(np.zeros(4), 4.0)
    assert calls == ["filter", "merit"] and out[-1][0].success
    calls.clear()
    kind = "no_progress"
    out = pl.run_stage(np.zeros(4), 4.0)
    assert calls == ["filter"] * (MAX_RESOLVES + 1) + ["merit"] and out[-1][0].success


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"solver": "newton"}, "solver"),
        ({"time_limit": -1.0}, "time_limit"),
        ({"p": 1.0}, "p"),
        ({"collocation": 2}, "collocation"),
        ({"initial_guess": "line"}, "initial_guess"),
    ],
)
def test_bad_arguments_raise_before_any_work(kw, match):
    with pytest.raises(ValueError, match=match):
        plan(load_scenario("paper-rigid"), verbose=False, **kw)
    with pytest.raises(ValueError, match="scenario"):
        plan("paper-rigid", verbose=False)


# ----------------------------------------------------------------------------- rigid
def test_rigid_solves_from_the_straight_line(rigid):
    r = rigid
    assert r.status == "solved", r.message
    assert r.kkt_residual <= r.scenario.planner.tolerance
    assert r.max_violation <= r.scenario.planner.tolerance
    assert r.dense_min_clearance >= 1.0
    # the enclosing Lp models were used and are reported with the p actually used
    assert "enclosing" in r.shape_models["robot"] and "p_used" in r.shape_models
    # a detour: longer than the straight line, shorter than going around the far side
    d = np.linalg.norm(np.subtract(r.scenario.goal.position, r.scenario.start.position))
    assert d < r.path_length < 1.8 * d


def test_rigid_real_boxes_do_not_collide(rigid):
    dist, _ = _real_distances(rigid)
    assert dist.min() > 0.0, dist.min()


def test_far_collision_pairs_are_switched_off_and_woken_when_close(rigid):
    """Pairs far from contact leave the NLP; a pair that comes close is switched on."""
    from lpjax.planner import ACTIVE_CLEARANCE, WAKE_CLEARANCE, Planner

    M = len(rigid.scenario.obstacles)
    n0 = rigid.scenario.planner.collocation
    on = [(s["active_pairs"], s.get("nodes", n0) * M) for s in rigid.stages]
    assert all(0 < a < n for a, n in on), on  # some pairs off, some on, every solve
    co = rigid.collocation
    pl = Planner(
        rigid.scenario,
        collocation=co.closest_points.shape[0],
        control_points=rigid.controls.position.shape[0],
    )
    tr = pl.transcription
    x = tr.pack(rigid.controls, co.closest_points, co.multipliers)
    p = pl.schedule[-1]
    x2 = pl.prepare_stage(x, p, fresh=False)
    np.testing.assert_array_equal(x2, x)
    _, near = pl._node_clearance(x, p)
    # the end nodes' pairs are pinned by the transcription: never switched on
    inner = np.ones_like(near, dtype=bool)
    inner[[0, -1]] = False
    np.testing.assert_array_equal(np.broadcast_to(pl._interior(), inner.shape), inner)
    np.testing.assert_array_equal(pl.active, (near < ACTIVE_CLEARANCE) & inner)
    assert pl.active.any() and not pl.active.all()
    pl.active = np.zeros_like(pl.active)  # all off: the close ones must wake
    woke, xw, restart = pl.wake_pairs(x, p)
    assert woke == int(np.sum((near < WAKE_CLEARANCE) & inner)) > 0 and not restart
    np.testing.assert_array_equal(pl.active, (near < WAKE_CLEARANCE) & inner)
    # only the woken pairs got fresh closest points
    vw, v0 = tr.unpack(xw)["v"], tr.unpack(x)["v"]
    np.testing.assert_array_equal(np.asarray(vw)[~pl.active], np.asarray(v0)[~pl.active])
    assert pl.wake_pairs(x, p)[0] == 0  # nothing left to wake
    prm = pl.stage_params(x, p)
    np.testing.assert_array_equal(prm["active"], pl.active.astype(float))

    # a solve that ran the robot into an obstacle through switched-off pairs: the
    # re-solve starts from the solve's start (given), with fresh points for them
    n_s = tr.layout.slices["v"].start
    inside = x.copy()
    inside[tr.layout.slices["pos"]] *= 0.2  # towards the obstacle's centre (origin)
    _, near_in = pl._node_clearance(inside, p)
    pl.active = np.zeros_like(pl.active)
    assert np.all(near_in[[0, -1]] < WAKE_CLEARANCE)  # the end nodes come close too
    woken = (near_in < WAKE_CLEARANCE) & inner
    assert np.min(near_in[woken]) < 1.0
    woke, xs, restart = pl.wake_pairs(inside, p, start=x)
    assert restart and woke == int(np.sum(woken))
    np.testing.assert_array_equal(xs[:n_s], x[:n_s])  # the start's path
    ref = pl.fresh_closest_points(x, p)
    np.testing.assert_allclose(tr.unpack(xs)["v"][woken], tr.unpack(ref)["v"][woken])
    np.testing.assert_array_equal(tr.unpack(xs)["v"][~woken], tr.unpack(x)["v"][~woken])
    # without a start the re-solve begins where that solve ended
    pl.active = np.zeros_like(pl.active)
    woke, xe, restart = pl.wake_pairs(inside, p)
    assert not restart and woke == int(np.sum(woken))
    np.testing.assert_array_equal(xe[:n_s], inside[:n_s])


def test_rigid_controls_within_the_paper_bounds(rigid):
    tr = rigid.trajectory
    assert np.all(np.abs(tr.speed) <= 30.0 * (1 + 1e-9))
    assert np.all(np.abs(tr.omega) <= math.pi / 2 * (1 + 1e-9))
    assert rigid.final_time == pytest.approx(tr.t[-1])
    # the kinematics hold: the velocity is along e0 up to the transcription error
    lat = np.linalg.norm(tr.lateral, axis=1)
    assert np.max(lat) < 0.05 * 30.0
    # start and goal poses are met
    np.testing.assert_allclose(tr.position[0], rigid.scenario.start.position, atol=1e-12)
    np.testing.assert_allclose(tr.position[-1], rigid.scenario.goal.position, atol=1e-12)
    assert tr.t.size >= 10 * rigid.collocation.t.size


def _rotation_vs_distance(result):
    tr = result.trajectory
    dt = np.diff(tr.t)
    ds = np.abs(tr.speed[1:] + tr.speed[:-1]) / 2 * dt
    dth = np.linalg.norm(tr.omega[1:] + tr.omega[:-1], axis=1) / 2 * dt
    return np.concatenate([[0], np.cumsum(ds)]), np.concatenate([[0], np.cumsum(dth)])


def test_rigid_rotates_first_travels_then_rotates_back(rigid):
    """Paper VII-A: rotate (almost) on the spot, travel, rotate back at the goal.

    A path that rotated while travelling (e.g. the straight-line start: slerp and linear
    motion) turns 2% of its total angle over 2% of its length; ours turns far more
    before it has moved 2% of the way, and after the last 2%.
    """
    s, th = _rotation_vs_distance(rigid)
    L, TH = s[-1], th[-1]
    first = th[np.searchsorted(s, 0.02 * L)] / TH
    last = 1 - th[np.searchsorted(s, 0.98 * L)] / TH
    assert first > 0.1 and last > 0.1, (first, last)
    # and the speed vanishes at both ends: the robot starts and stops by rotating
    assert abs(rigid.trajectory.speed[0]) < 1.0 and abs(rigid.trajectory.speed[-1]) < 1.0


def test_rigid_collocation_data_consistent(rigid):
    c = rigid.collocation
    n, m = c.clearance.shape
    assert c.closest_points.shape == (n, m, 3) and c.multipliers.shape == (n, m)
    assert np.all(c.clearance >= 1.0 + c.margins - 1e-6)
    assert np.all(c.multipliers >= 0.0)
    # at the nodes where the safety constraint is active, the two normals are opposite
    # (paper, Prop. 4: the multiplier is positive)
    act = c.clearance < 1.0 + c.margins + 1e-5
    assert np.any(act)
    cos = np.sum(c.normals_robot * c.normals_obstacle, axis=-1) / (
        np.linalg.norm(c.normals_robot, axis=-1) * np.linalg.norm(c.normals_obstacle, axis=-1)
    )
    assert np.all(cos[act] < -0.999)
    # and every reported closest point is one of the final path, also for the pairs
    # the planner switched off (their NLP auxiliaries were pinned, not solved)
    assert np.all(cos < -0.999), cos.max()


def test_result_json_and_atomic_save(rigid, tmp_path):
    d = rigid.to_json_dict()
    text = json.dumps(d, allow_nan=False)
    back = json.loads(text)
    for key in (
        "status",
        "cost",
        "final_time",
        "iterations",
        "kkt_residual",
        "max_violation",
        "solve_seconds",
        "compile_seconds",
        "dense_min_clearance",
        "shape_models",
        "path_length",
        "message",
        "scenario",
        "formulation",
    ):
        assert key in back
    assert back["scenario"] == "paper-rigid"
    files = rigid.save(tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["result.json", "trajectory.npz"], names  # no temporary leftovers
    assert sorted(f.name for f in files) == names
    z = np.load(tmp_path / "trajectory.npz", allow_pickle=False)
    for k in ("t", "position", "quaternion", "curvature", "speed", "omega"):
        assert z[k].shape[0] == rigid.trajectory.t.size
    h = rigid.history[0]
    for k in ("iter", "stage_p", "objective", "inf_pr", "inf_du", "step", "alpha", "qp_status"):
        assert k in h
    assert {row["stage_p"] for row in rigid.history} >= {4.0, 20.0}


# ----------------------------------------------------------------------------- bendable
@pytest.mark.slow  # the bendable plan: ~4 min on 2 cores (bent-robot compile)
def test_bendable_solves_from_the_straight_line(bendable):
    r = bendable
    assert r.status == "solved", r.message
    assert r.kkt_residual <= r.scenario.planner.tolerance
    assert r.dense_min_clearance >= 1.0
    # the curvature bound actually used is stated (DESIGN.md item 7)
    assert any("DESIGN.md item 7" in n for n in r.notes)
    k = r.trajectory.curvature
    assert k[0] == pytest.approx(0.5) and k[-1] == pytest.approx(-0.5)
    assert np.max(np.abs(k)) < math.pi / (5.0 * 3.0 ** (1 / 9))  # valid bend everywhere


@pytest.mark.slow  # the bendable plan: ~4 min on 2 cores (bent-robot compile)
def test_bendable_real_bent_box_does_not_collide(bendable):
    dist, sagitta = _real_distances(bendable, step=2)
    # the mesh's convex faces lie up to `sagitta` inside the real surface
    assert dist.min() > sagitta, (dist.min(), sagitta)


@pytest.mark.slow  # the bendable plan: ~4 min on 2 cores (bent-robot compile)
def test_bendable_flattens_along_the_way_then_bends_to_the_goal(bendable):
    """Paper VII-B: |kappa| is driven near 0 along the way, then to -0.5 at the end.

    Measured along the path length: over its middle 60% the median |kappa| is small
    (the straight-line start, kappa linear from 0.5 to -0.5, has 0.25 there), and the
    final bend happens in the last part of the path.
    """
    s, _ = _rotation_vs_distance(bendable)
    k = bendable.trajectory.curvature
    L = s[-1]
    mid = (s > 0.2 * L) & (s < 0.8 * L)
    assert np.median(np.abs(k[mid])) < 0.05, np.median(np.abs(k[mid]))
    assert np.max(k[s < 0.8 * L]) > -0.25  # not yet bent to -0.5 before the last fifth
    tr = bendable.trajectory
    assert np.all(np.abs(tr.speed) <= 30.0 * (1 + 1e-9))
    assert np.all(np.abs(tr.omega) <= math.pi / 2 * (1 + 1e-9))


# ----------------------------------------------------------------------------- honest failure
def _with_planner(scenario, **kw):
    return dataclasses.replace(scenario, planner=dataclasses.replace(scenario.planner, **kw))


@pytest.mark.slow  # a second full planner set-up (~1-3 min of compilation on 2 cores)
def test_iteration_budget_too_small_is_max_iterations_with_the_best_iterate():
    r = plan(_with_planner(load_scenario("paper-rigid"), max_iterations=3), verbose=False)
    assert r.status == "max_iterations", r.message
    assert "best iterate" in r.message
    assert r.iterations <= 3 and r.kkt_residual > r.scenario.planner.tolerance
    assert r.stages[-1]["status"] == "max_iterations" and len(r.stages) == 1
    # the iterate is returned, complete, and can be saved for inspection
    assert r.trajectory.t.size > 0 and np.all(np.isfinite(r.trajectory.position))


def test_wall_clock_limit_is_honoured():
    """Every phase the planner can interrupt stops once the budget is spent.

    Checked on the phases themselves (the penalty phase's step count, the NLP stages'
    own clocks), not on the process's wall time: that also holds first-call JAX
    compilations, which are not interruptible and vary with the machine's load.
    """
    limit = 2.0
    # a penalty phase far longer than the budget (10^5 Adam steps: minutes) ...
    penalty = PenaltyOptions(steps=100_000)
    r = plan(load_scenario("paper-rigid"), verbose=False, time_limit=limit, penalty=penalty)
    assert r.status == "time_limit", (r.status, r.message)
    assert "best iterate" in r.message
    # ... was cut short
    assert any("penalty phase stopped" in n for n in r.notes), r.notes
    # ... and the NLP stage that followed stopped at once
    assert len(r.stages) == 1 and r.stages[0]["status"] == "time_limit"
    assert sum(s["seconds"] for s in r.stages) < limit


def test_auxiliaries_are_projected_onto_the_next_exponent_along_their_branch():
    """Planner.project_auxiliaries moves (v, lambda) onto the next exponent's
    closest-point equations with the path fixed. Oracle: for the convex rigid robot the
    closest point is unique, so the projected points must be the clearance solver's
    (lpjax.clearance, global, a separate code path) at the new exponent."""
    pl = Planner(load_scenario("paper-rigid"))
    x0, _ = pl.initial_point()
    p0, p1 = pl.schedule[0], pl.schedule[1]
    pl.prepare_stage(x0, p0, fresh=False)  # chooses the active pairs
    tr, cn = pl.transcription, pl.compile(x0)
    npair = tr.n_nodes * tr.n_obs
    act = np.broadcast_to(pl.active & pl._interior(), (tr.n_nodes, tr.n_obs))
    assert act.any()

    def residual(x):
        _, ce, _ = cn.eval_fc(x, pl.stage_params(x, p1))
        return np.abs(ce[cn.m_eq - 4 * npair :]).reshape(tr.n_nodes, tr.n_obs, 4).max(-1)

    assert residual(x0)[act].max() > 1e-3  # the exponent's change matters
    x1 = pl.project_auxiliaries(x0, p1)
    assert residual(x1)[act].max() <= 1e-10
    aux = np.concatenate([tr.layout.index("v").ravel(), tr.layout.index("lam").ravel()])
    path = np.setdiff1d(np.arange(x0.size), aux)
    np.testing.assert_array_equal(x1[path], x0[path])
    fresh = tr.unpack(pl.fresh_closest_points(x0, p1))
    got = tr.unpack(x1)
    np.testing.assert_allclose(np.asarray(got["v"])[act], np.asarray(fresh["v"])[act], atol=1e-6)


def test_clearance_memo_serves_only_identical_requests(monkeypatch):
    """The dense clearance asked for twice (wake_pairs, then the dense check) is
    computed once; any change of path, exponent or transcription recomputes it, and
    callers never share (or corrupt) the memoised arrays."""
    from lpjax.planner import Planner

    pl = Planner(load_scenario("paper-rigid"))
    calls = []

    def fake(guess, tau, p, iterations):
        calls.append(p)
        k = np.asarray(tau).size
        return {
            "value": np.full((k, 1), 2.0 + p),
            "converged": np.ones((k, 1), bool),
            "lower": np.full((k, 1), 2.0 + p),
            "point": np.zeros((k, 1, 3)),
            "multiplier": np.ones((k, 1)),
            "samples": {"position": np.zeros((k, 3))},
        }

    monkeypatch.setattr(pl, "_timed_clearance", fake)
    g = pl.transcription.straight_line()
    tau = pl.dense_tau()
    a = pl.clearance_at(g, tau, 6.0)
    a["value"][:] = -1.0  # a caller's in-place change must not leak into the memo
    a["samples"]["position"][:] = 7.0
    b = pl.clearance_at(g, tau, 6.0)
    assert len(calls) == 1
    assert (b["value"] == 8.0).all() and (b["samples"]["position"] == 0.0).all()
    pl.clearance_at(g, tau, 8.0)  # another exponent
    moved = dataclasses.replace(g, position=g.position + 1e-12)
    pl.clearance_at(moved, tau, 8.0)  # a path that differs in the last bits
    pl.clearance_at(moved, tau[:-1], 8.0)  # other samples
    assert calls == [6.0, 8.0, 8.0, 8.0]
    pl.transcription = copy.copy(pl.transcription)  # e.g. rebuilt by a node insertion
    pl.clearance_at(moved, tau[:-1], 8.0)
    assert len(calls) == 5


def test_a_node_touching_with_another_part_gets_a_second_contact_column(monkeypatch):
    """Planner.refine's branch rule: where a node's clearance is below 1 and below the
    value at the closest point the NLP tracks, that obstacle gets a second contact
    column (the tracked points kept, the clearance solver's points added); a second
    miss moves that column instead of adding a third, and the reported collocation
    column per obstacle is the one with the lower value. (The points here are made
    up: the rule is checked, not a plan.)"""
    pl = Planner(load_scenario("paper-rigid"))
    tr = pl.transcription
    N = tr.n_nodes
    g = tr.straight_line()
    V = np.zeros((N, 1, 3))  # robot centres: tracked value N_o(centre), below 1 inside
    x = tr.pack(g, V, np.ones((N, 1)))
    p = pl.schedule[-1]
    tracked = pl.tracked_values(x, p)
    assert tracked.shape == (N, 1)
    dense_tau = pl.dense_tau()
    at = np.searchsorted(dense_tau, tr.tau)
    val = np.full((dense_tau.size, 1), 2.0)
    miss = (tracked[:, 0] < 0.99) & (tr.end_mask[:, 0] > 0)
    assert 0 < miss.sum() < N - 2
    val[at[miss], 0] = tracked[miss, 0] - 0.01
    conv = np.ones_like(val, dtype=bool)
    global_point = np.array([0.0, 0.0, 1.0])

    def fake(guess, tau, p, iterations):
        k = np.asarray(tau).size
        return {
            "value": np.full((k, pl.transcription.n_obs), 2.0),
            "converged": np.ones((k, pl.transcription.n_obs), bool),
            "lower": np.full((k, pl.transcription.n_obs), 2.0),
            "point": np.broadcast_to(global_point, (k, pl.transcription.n_obs, 3)).copy(),
            "multiplier": np.full((k, pl.transcription.n_obs), 0.5),
            "samples": {},
        }

    monkeypatch.setattr(pl, "_timed_clearance", fake)
    monkeypatch.setattr(
        "lpjax.planner.closest_points",
        lambda tr_, g_, p_, cl: (np.asarray(cl["point"]), np.asarray(cl["multiplier"])),
    )
    margin = np.full((N, 1), 0.01)
    x2, m2, inserted, y2 = pl.refine(x, margin, dense_tau, val, conv, y=object())
    tr2 = pl.transcription
    assert inserted == 0 and y2 is None and pl.switched == int(miss.sum())
    assert list(tr2.contacts) == [0, 0] and tr2.n_nodes == N and pl.compiled is None
    u2 = tr2.unpack(x2)
    np.testing.assert_array_equal(np.asarray(u2["v"])[:, 0], V[:, 0])
    np.testing.assert_array_equal(np.asarray(u2["v"])[:, 1], np.tile(global_point, (N, 1)))
    np.testing.assert_array_equal(m2, np.concatenate([margin, margin], 1))
    # the path is kept
    np.testing.assert_array_equal(tr2.guess_from_x(x2).position, g.position)
    # per obstacle, the column with the lower value is reported
    lv = np.stack([np.ones(N), np.where(miss, 0.5, 2.0)], 1)
    np.testing.assert_array_equal(pl.real_obstacle_columns(lv)[:, 0], np.where(miss, 1, 0))
    # a second miss (both columns above the node's clearance) moves column 1, no third
    t2 = pl.tracked_values(x2, p)
    val2 = np.full((dense_tau.size, 2), 2.0)
    k = int(np.nonzero(miss)[0][0])
    val2[at[k]] = t2[k].min() - 0.01
    global_point = np.array([0.0, 1.0, 0.0])  # the clearance solver's point moved
    x3, _, _, _ = pl.refine(x2, m2, dense_tau, val2, np.ones_like(val2, bool))
    assert list(pl.transcription.contacts) == [0, 0] and pl.switched == 1
    v3 = np.asarray(pl.transcription.unpack(x3)["v"])
    np.testing.assert_array_equal(v3[k, 1], global_point)
    np.testing.assert_array_equal(np.delete(v3, k, 0), np.delete(np.asarray(u2["v"]), k, 0))
    np.testing.assert_array_equal(v3[:, 0], V[:, 0])
    # nothing below the tracked values: no change
    x4, _, _, _ = pl.refine(x3, m2, dense_tau, np.full_like(val2, 2.0), np.ones_like(val2, bool))
    assert pl.switched == 0


def test_an_inserted_node_gets_the_time_scale_its_rates_require(monkeypatch):
    """Node insertion keeps the path; the new node's dt/dtau is the larger of the
    interpolated one and what the rate bounds need there (they held at the old nodes
    only), so its control-bound rows start feasible."""
    pl = Planner(load_scenario("paper-bendable"))
    tr = pl.transcription
    assert tr.time_variable
    N, M = tr.n_nodes, tr.n_obs
    g = tr.straight_line()
    x = tr.pack(g, np.zeros((N, M, 3)), np.ones((N, M)), s=np.full(N, 1e-3))  # too fast
    dense_tau = pl.dense_tau()
    val = np.full((dense_tau.size, M), 2.0)
    k = N // 2
    inside = np.nonzero((dense_tau > tr.tau[k]) & (dense_tau < tr.tau[k + 1]))[0]
    worst = inside[len(inside) // 2]
    val[worst, 0] = 0.9  # deficit 0.1 > INSERT_DEFICIT: a node goes there

    def fake(guess, tau, p, iterations):
        n = np.asarray(tau).size
        return {
            "value": np.full((n, M), 2.0),
            "converged": np.ones((n, M), bool),
            "lower": np.full((n, M), 2.0),
            "point": np.zeros((n, M, 3)),
            "multiplier": np.ones((n, M)),
            "samples": {},
        }

    monkeypatch.setattr(pl, "_timed_clearance", fake)
    monkeypatch.setattr(
        "lpjax.planner.closest_points",
        lambda tr_, g_, p_, cl: (np.asarray(cl["point"]), np.asarray(cl["multiplier"])),
    )
    x2, _, inserted, _ = pl.refine(
        x, np.zeros((N, M)), dense_tau, val, np.ones_like(val, dtype=bool)
    )
    tr2 = pl.transcription
    assert inserted == 1 and tr2.n_nodes == N + 1
    new = int(np.searchsorted(tr2.tau, dense_tau[worst]))
    assert tr2.tau[new] == dense_tau[worst]
    s2 = np.asarray(tr2.unpack(x2)["s"])
    need = tr2.required_time_scale(tr2.sample(tr2.guess_from_x(x2), tr2.tau))
    assert need[new] > 1e-3  # the interpolated 1e-3 would violate the bounds
    assert s2[new] == need[new]
    np.testing.assert_array_equal(np.delete(s2, new), np.full(N, 1e-3))  # old nodes kept


def test_a_second_contact_column_shares_its_obstacles_dense_clearance():
    """clearance_at solves each obstacle once: a second contact column reports the same
    arrays as its obstacle's first column (the real solver, not a fake)."""
    pl = Planner(load_scenario("spheres-ellipsoids"))
    pl.transcription = pl._rebuilt(pl.transcription.tau, [0, 1, 2, 1])
    g = pl.transcription.straight_line()
    tau = pl.transcription.tau
    cl = pl.clearance_at(g, tau, pl.schedule[0])
    assert cl["value"].shape == (tau.size, 4)
    for key in ("value", "converged", "lower", "point", "multiplier", "certified"):
        np.testing.assert_array_equal(cl[key][:, 3], cl[key][:, 1])
    assert not np.array_equal(cl["value"][:, 1], cl["value"][:, 2])
