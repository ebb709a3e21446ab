"""Safety constraints (paper section VI) against independent computations.

* at the closest point found by :func:`lpjax.collision.clearance` the residuals
  vanish / hold (P n = 0, the sign condition, the 8 corner inequalities), and
  P n agrees with the projection matrices of :mod:`lpjax.geometry.projections`;
* at the other stationary points (paper Fig. 4: the maximum and the other
  aligned-normal points, found here by root finding from many seeds with
  scipy), P n = 0 still holds but the sign condition fails;
* Jacobians vs central finite differences; the vmapped grid vs single calls;
* curvature exactly 0 reproduces the regular cuboid; bad input is rejected.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import root
from scipy.spatial.transform import Rotation

import lpjax
from lpjax._pytree import build
from lpjax.collision import (
    SafetyResiduals,
    clearance,
    multiplier_residuals,
    paper_residuals,
    residual_names,
    residuals_and_jacobian,
    residuals_grid,
)
from lpjax.geometry.projections import P_bent, P_regular

OBSTACLE = lpjax.Cuboid((10.0, 2.0, 5.0), 200.0)
OBSTACLE_POSE = lpjax.Pose.from_axis_angle((1.0, 1.0, 0.0), np.pi / 4, (0.3, -0.2, 0.1))


def robot_poses(n, seed):
    rng = np.random.default_rng(seed)
    quat = Rotation.random(n, random_state=seed).as_quat()[:, [3, 0, 1, 2]]
    return rng.uniform(-1, 1, (n, 3)) * np.array([13.0, 7.0, 9.0]), quat


def test_shapes_and_names():
    v = jnp.array([1.0, 0.5, 0.2])
    pose = lpjax.Pose.from_axis_angle((1, 0, 0), 0.7, (-4, -4, -4))
    reg = lpjax.Cuboid((2, 1, 1), 200.0)
    bent = lpjax.BentCuboid((5, 1, 1), 0.5, 200.0)
    for robot, k in ((reg, 2), (bent, 10)):
        m = multiplier_residuals(robot, pose, OBSTACLE, OBSTACLE_POSE, v, 0.3)
        p = paper_residuals(robot, pose, OBSTACLE, OBSTACLE_POSE, v)
        for r in (m, p):
            assert isinstance(r, SafetyResiduals)
            assert r.eq.shape == (4,) and r.ineq.shape == (k,)
            assert len(r.names) == 4 + k and r.ineq_names[:2] == ("sign", "safety")
        assert m.names == residual_names(robot, "multiplier")
        assert p.eq_names[0] == "projection_x"
        if k == 10:
            assert m.ineq_names[2:] == tuple(f"corner_xi{i}" for i in range(1, 5)) + tuple(
                f"corner_chi{i}" for i in range(1, 5)
            )
        # the multiplier is returned as the sign residual, the safety one as N_o - 1
        assert float(m.ineq[0]) == pytest.approx(0.3)


@pytest.mark.parametrize("bent", [False, True])
def test_residuals_hold_at_the_solver_closest_point(bent):
    pos, quat = robot_poses(64, seed=3)
    if bent:
        robot = lpjax.BentCuboid((5.0, 1.0, 1.0), 0.4, 200.0)
    else:
        robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    res = clearance(robot, lpjax.Pose(pos, quat), OBSTACLE, OBSTACLE_POSE)
    ok = np.asarray(res.converged) & (np.asarray(res.value) > 0)
    assert ok.sum() >= 50
    margin = 0.05
    literal_violated = 0
    for i in np.where(ok)[0]:
        pose = lpjax.Pose(pos[i], quat[i])
        v = res.point[i]
        lam = res.multiplier[i]
        m = multiplier_residuals(robot, pose, OBSTACLE, OBSTACLE_POSE, v, lam, margin)
        p = paper_residuals(robot, pose, OBSTACLE, OBSTACLE_POSE, v, margin)
        np.testing.assert_allclose(np.asarray(m.eq), 0.0, atol=1e-7)
        np.testing.assert_allclose(np.asarray(p.eq), 0.0, atol=1e-7)  # P n = 0, F = 1
        assert float(m.ineq[0]) > 0 and float(p.ineq[0]) > 0  # sign condition
        # -n^T v (regular) and -n^T Qbar nu (bent) equal the multiplier (Euler)
        assert float(p.ineq[0]) == pytest.approx(float(lam), rel=1e-6)
        assert float(p.ineq[1]) == pytest.approx(float(res.value[i]) - 1 - margin, abs=1e-12)
        if bent:
            assert np.all(np.asarray(p.ineq[2:]) >= -1e-12)  # 8 corner inequalities
            np.testing.assert_allclose(np.asarray(p.ineq[2:]), np.asarray(m.ineq[2:]))
            # the paper's literal corners (of the box, outside the Lp body) would not
            wc = OBSTACLE_POSE.apply_inverse(pose.apply(robot.corners()))
            literal_violated += bool(np.any(np.asarray(OBSTACLE.level(wc)) < float(res.value[i])))
        # P n with the geometry layer's projection matrices (independent code path)
        a = pose.rotation_matrix()
        r_o = OBSTACLE_POSE.rotation_matrix()
        w = OBSTACLE_POSE.apply_inverse(pose.apply(v))
        n = a.T @ r_o @ OBSTACLE.grad(w)
        proj = P_bent(robot, v) if bent else P_regular(robot, v)
        np.testing.assert_allclose(np.asarray(proj @ n), np.asarray(p.eq[:3]), atol=1e-12)
    if bent:
        assert literal_violated > 0  # why lpjax uses the Lp model's corners


def _stationary_points(robot, pose, obstacle, obstacle_pose, seeds):
    """All solutions of the multiplier-form equations reached from ``seeds`` (scipy)."""
    bent = isinstance(robot, lpjax.BentCuboid)

    def g(z):
        return multiplier_residuals(robot, pose, obstacle, obstacle_pose, z[:3], z[3]).eq

    g_j = jax.jit(g)
    jac = jax.jit(jax.jacfwd(g))
    found = []
    for s in seeds:
        u = s / float(lpjax.lp_norm(s, robot.half_lengths, robot.p))
        v0 = np.asarray(robot.bend(u)) if bent else u
        for lam0 in (1.0, -1.0):
            sol = root(
                lambda z: np.asarray(g_j(jnp.asarray(z))),
                np.concatenate([v0, [lam0]]),
                jac=lambda z: np.asarray(jac(jnp.asarray(z))),
                method="hybr",
            )
            if not sol.success or np.max(np.abs(np.asarray(g_j(jnp.asarray(sol.x))))) > 1e-10:
                continue
            if not any(np.linalg.norm(sol.x[:3] - f[:3]) < 1e-5 for f in found):
                found.append(sol.x)
    return found


@pytest.mark.parametrize("bent", [False, True])
def test_sign_condition_fails_at_the_other_stationary_points(bent):
    """Paper Fig. 4: every stationary point has P n = 0; only the minimum passes the sign test."""
    p = 6.0  # smooth enough for root finding from coarse seeds
    if bent:
        robot = lpjax.BentCuboid((2.0, 1.0, 1.0), 0.3, p)
    else:
        robot = lpjax.Cuboid((2.0, 1.0, 1.0), p)
    obstacle = lpjax.Cuboid((3.0, 2.0, 2.0), p)
    pose = lpjax.Pose.from_axis_angle((0.2, 0.3, 1.0), 0.6, (0.5, 4.5, 0.8))
    obstacle_pose = lpjax.Pose(np.zeros(3))
    sigma = np.asarray(robot.half_lengths)
    seeds = [np.array(e) * sigma for e in itertools.product([-1, 0, 1], repeat=3) if any(e)]
    points = _stationary_points(robot, pose, obstacle, obstacle_pose, seeds)
    assert len(points) >= 2  # the minimum and the maximum at least (Morse: min - saddles + max = 2)
    best = clearance(robot, pose, obstacle, obstacle_pose)
    values, signs = [], []
    for z in points:
        r = paper_residuals(robot, pose, obstacle, obstacle_pose, jnp.asarray(z[:3]))
        np.testing.assert_allclose(np.asarray(r.eq), 0.0, atol=1e-8)  # necessary condition
        values.append(float(r.ineq[1]) + 1.0)
        signs.append(float(r.ineq[0]))
    values, signs = np.array(values), np.array(signs)
    i_min, i_max = int(np.argmin(values)), int(np.argmax(values))
    assert values[i_min] == pytest.approx(float(best.value), abs=1e-9)
    assert signs[i_min] > 0
    assert signs[i_max] < 0  # the maximum: normals point the same way
    if not bent:
        # regular (convex) body: the minimum is the only stationary point passing
        assert np.sum(signs > 0) == 1
    else:
        # the corner inequalities hold at the minimum and fail at the maximum
        r_min = paper_residuals(
            robot, pose, obstacle, obstacle_pose, jnp.asarray(points[i_min][:3])
        )
        r_max = paper_residuals(
            robot, pose, obstacle, obstacle_pose, jnp.asarray(points[i_max][:3])
        )
        assert np.all(np.asarray(r_min.ineq[2:]) >= 0)
        assert np.any(np.asarray(r_max.ineq[2:]) < 0)


def test_curvature_zero_reproduces_the_regular_cuboid():
    pose = lpjax.Pose.from_axis_angle((1, 2, 3), 0.4, (5.0, 3.0, -1.0))
    v = jnp.array([1.3, -0.7, 0.9])
    reg = lpjax.Cuboid((5.0, 1.0, 1.0), 50.0)
    bent = lpjax.BentCuboid((5.0, 1.0, 1.0), 0.0, 50.0)
    for fn, args in ((multiplier_residuals, (v, 0.7)), (paper_residuals, (v,))):
        a = fn(reg, pose, OBSTACLE, OBSTACLE_POSE, *args)
        b = fn(bent, pose, OBSTACLE, OBSTACLE_POSE, *args)
        np.testing.assert_allclose(np.asarray(b.eq), np.asarray(a.eq), atol=1e-14)
        np.testing.assert_allclose(np.asarray(b.ineq[:2]), np.asarray(a.ineq), atol=1e-14)


def _grid_inputs(t=5, m=3, bent=True, seed=0):
    rng = np.random.default_rng(seed)
    pos, quat = robot_poses(t, seed)
    if bent:
        robot = build(
            lpjax.BentCuboid,
            half_lengths=jnp.array([5.0, 1.0, 1.0]),
            curvature=jnp.linspace(-0.5, 0.5, t),
            p=jnp.asarray(200.0),
        )
    else:
        robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    obstacles = build(
        lpjax.Cuboid,
        half_lengths=jnp.asarray(rng.uniform(1, 6, (m, 3))),
        p=jnp.asarray(rng.choice([2.0, 20.0, 200.0], m)),
    )
    opos = lpjax.Pose(
        rng.normal(size=(m, 3)) * 4,
        Rotation.random(m, random_state=seed + 1).as_quat()[:, [3, 0, 1, 2]],
    )
    v = jnp.asarray(rng.normal(size=(t, m, 3)))
    lam = jnp.asarray(rng.uniform(0.1, 2.0, (t, m)))
    return robot, lpjax.Pose(pos, quat), obstacles, opos, v, lam


@pytest.mark.parametrize("form", ["multiplier", "paper"])
@pytest.mark.parametrize("bent", [False, True])
def test_grid_matches_single_calls(form, bent):
    robot, rp, obstacles, op, v, lam = _grid_inputs(bent=bent)
    r = residuals_grid(form, robot, rp, obstacles, op, v, lam, margin=0.1)
    k = 10 if bent else 2
    assert r.eq.shape == (5, 3, 4) and r.ineq.shape == (5, 3, k)
    for t in range(5):
        rob = lpjax.BentCuboid((5.0, 1.0, 1.0), robot.curvature[t], 200.0) if bent else robot
        for j in range(3):
            obs = lpjax.Cuboid(obstacles.half_lengths[j], obstacles.p[j])
            pt = lpjax.Pose(rp.position[t], rp.quaternion[t])
            pj = lpjax.Pose(op.position[j], op.quaternion[j])
            if form == "multiplier":
                s = multiplier_residuals(rob, pt, obs, pj, v[t, j], lam[t, j], 0.1)
            else:
                s = paper_residuals(rob, pt, obs, pj, v[t, j], 0.1)
            np.testing.assert_allclose(
                np.asarray(r.stacked()[t, j]), np.asarray(s.stacked()), rtol=1e-12, atol=1e-13
            )


@pytest.mark.parametrize("form", ["multiplier", "paper"])
@pytest.mark.parametrize("bent", [False, True])
def test_jacobian_matches_finite_differences(form, bent):
    # the closed-form Jacobians (collision/_grid_jacobian.py) of both robot kinds
    # against central differences. The grid has the sizes and the per-node shape
    # parameters of the per-node cases of the closed-form-vs-autodiff tests below,
    # so the Jacobian is the program compiled there (the persistent compilation cache
    # serves it; only the values differ).
    t, m = (8, 4) if bent else (6, 4)
    robot, rp, obstacles, op, v, lam = _grid_inputs(t=t, m=m, bent=bent, seed=4)
    per_node = dict(
        half_lengths=jnp.tile(robot.half_lengths, (t, 1)), p=jnp.asarray(np.full(t, 200.0))
    )
    if bent:
        robot = build(lpjax.BentCuboid, curvature=robot.curvature, **per_node)
    else:
        robot = build(lpjax.Cuboid, **per_node)
    jac = residuals_and_jacobian(form, robot, rp, obstacles, op, v, lam)
    base = jac.residuals.stacked()
    k = 14 if bent else 6
    assert jac.v.shape == (t, m, k, 3) and jac.quaternion.shape == (t, m, k, 4)
    assert jac.position.shape == (t, m, k, 3) and jac.curvature.shape == (t, m, k)
    h = 1e-6

    def stacked(
        position=rp.position,
        quaternion=rp.quaternion,
        curvature=robot.curvature if bent else None,
        vv=v,
        ll=lam,
    ):
        rb = (
            build(lpjax.BentCuboid, half_lengths=robot.half_lengths, curvature=curvature, p=robot.p)
            if bent
            else robot
        )
        pose = build(lpjax.Pose, position=position, quaternion=quaternion)
        return residuals_grid(form, rb, pose, obstacles, op, vv, ll).stacked()

    np.testing.assert_allclose(np.asarray(stacked()), np.asarray(base), atol=1e-14)
    for name, arr, kw, d_an in (
        ("position", rp.position, "position", jac.position),
        ("quaternion", rp.quaternion, "quaternion", jac.quaternion),
        ("v", v, "vv", jac.v),
    ):
        arr = np.asarray(arr)
        for idx in [(1, 0), (2, 2)] if arr.ndim == 2 else [(1, 1, 0), (2, 0, 2)]:
            e = np.zeros_like(arr)
            e[idx] = h
            fd = (np.asarray(stacked(**{kw: arr + e})) - np.asarray(stacked(**{kw: arr - e}))) / (
                2 * h
            )
            if arr.ndim == 2:  # per node: d r[t, j, :] / d arr[t, c]
                t, c = idx
                np.testing.assert_allclose(
                    np.asarray(d_an)[t, :, :, c], fd[t], atol=2e-6, rtol=1e-5, err_msg=name
                )
            else:
                t, j, c = idx
                np.testing.assert_allclose(
                    np.asarray(d_an)[t, j, :, c], fd[t, j], atol=2e-6, rtol=1e-5, err_msg=name
                )
    if bent:
        kap = np.asarray(robot.curvature)
        e = np.zeros_like(kap)
        e[1] = h
        fd = (np.asarray(stacked(curvature=kap + e)) - np.asarray(stacked(curvature=kap - e))) / (
            2 * h
        )
        np.testing.assert_allclose(np.asarray(jac.curvature)[1], fd[1], atol=2e-6, rtol=1e-5)
    else:
        assert np.all(np.asarray(jac.curvature) == 0)
    if form == "multiplier":
        e = np.zeros_like(np.asarray(lam))
        e[0, 1] = h
        fd = (np.asarray(stacked(ll=lam + e)) - np.asarray(stacked(ll=lam - e))) / (2 * h)
        np.testing.assert_allclose(np.asarray(jac.lam)[0, 1], fd[0, 1], atol=1e-8)
    else:
        assert np.all(np.asarray(jac.lam) == 0)


def _special_points(rp, op, v):
    """Closest points on the robot's centre and on a coordinate axis (where the norms'
    guards and the sign(x) terms act), and one at the obstacle's centre (w = 0 up to
    rounding: there the Hessian ~ (p - 1) / |w| is ill-conditioned, so only finiteness
    is compared); returns (v, index of the w = 0 pair)."""
    v = np.array(v)
    v[0, 0] = 0.0
    v[1, 0, 1:] = 0.0
    r_t = np.asarray(lpjax.se3.quat_to_matrix(rp.quaternion[2]))
    v[2, 1] = r_t.T @ (np.asarray(op.position[1]) - np.asarray(rp.position[2]))
    return jnp.asarray(v), (2, 1)


def _assert_jacobians_equal(got, ref, centre, tol, res_tol):
    """Every Jacobian block and the residuals of two SafetyJacobians agree; at the
    obstacle-centre pair ``centre`` (ill-conditioned Hessian) only finiteness."""
    assert got.names == ref.names
    for name in ("position", "quaternion", "curvature", "v", "lam"):
        a, b = np.array(getattr(got, name)), np.array(getattr(ref, name))
        assert a.shape == b.shape, name
        assert np.all(np.isfinite(a)), name
        a[centre], b[centre] = 0.0, 0.0
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol, err_msg=name)
    np.testing.assert_allclose(
        np.asarray(got.residuals.stacked()), np.asarray(ref.residuals.stacked()), atol=res_tol
    )


@pytest.mark.parametrize("form", ["multiplier", "paper"])
@pytest.mark.parametrize("shared", [False, True])
def test_regular_closed_form_jacobian_equals_autodiff(form, shared):
    """The closed-form regular-robot Jacobian equals jax.jacfwd of the single-pair
    kernels (the reference path kept for bent robots): batched and shared shape
    parameters, p from 1.5 to 200, degenerate closest points."""
    from lpjax.collision.constraints import _residuals_and_jacobian_autodiff

    t, m = 6, 4
    _, rp, obstacles, op, v, lam = _grid_inputs(t=t, m=m, bent=False, seed=7)
    rng = np.random.default_rng(7)
    if shared:  # one robot and one obstacle shape for every node / obstacle
        robot = lpjax.Cuboid((2.0, 1.0, 0.5), 20.0)
        obstacles = lpjax.Cuboid((3.0, 1.0, 2.0), 1.5)
    else:  # per-node robot shapes and per-obstacle exponents 1.5 .. 200
        robot = build(
            lpjax.Cuboid,
            half_lengths=jnp.asarray(rng.uniform(0.5, 3, (t, 3))),
            p=jnp.asarray([2.0, 4.0, 7.5, 20.0, 200.0, 1.5]),
        )
        obstacles = build(
            lpjax.Cuboid, half_lengths=obstacles.half_lengths, p=jnp.asarray([2.0, 200.0, 1.5, 9.0])
        )
    v, centre = _special_points(rp, op, v)
    margin = jnp.asarray(0.05)
    ref = _residuals_and_jacobian_autodiff(form, robot, rp, obstacles, op, v, lam, margin)
    got = residuals_and_jacobian(form, robot, rp, obstacles, op, v, lam, margin=0.05)
    _assert_jacobians_equal(got, ref, centre, tol=1e-10, res_tol=1e-13)
    # and the same under an outer jit
    jitted = jax.jit(lambda v_: residuals_and_jacobian(form, robot, rp, obstacles, op, v_, lam))
    np.testing.assert_allclose(
        np.asarray(jitted(v).quaternion),
        np.asarray(residuals_and_jacobian(form, robot, rp, obstacles, op, v, lam).quaternion),
        atol=1e-14,
    )


@pytest.mark.parametrize("form", ["multiplier", "paper"])
@pytest.mark.parametrize(
    "curvatures",
    [
        # per-node curvatures through 0 (series branch of unbend: every |kappa| < 0.05
        # is not the case, so both branches are evaluated), both signs, near the limit
        # |kappa| < 1/sigma_2 = 1
        (-0.9, -0.3, -1e-10, 0.0, 1e-10, 0.04, 0.5, 0.95),
        # all |kappa| >= 0.05: the atan2 branch alone
        (-0.9, -0.3, -0.05, 0.05, 0.1, 0.3, 0.6, 0.95),
        # one curvature shared by every node, exactly 0
        0.0,
    ],
)
def test_bent_closed_form_jacobian_equals_autodiff(form, curvatures):
    """The closed-form bent-robot Jacobian (structure of arrays, the robot's own
    terms by jvp) equals jax.jacfwd of the single-pair kernels: every block, the
    eight corner rows included, with batched and shared curvature, exponents 1.5 to
    200, closest points on the centreline, on an axis and at an obstacle centre."""
    from lpjax.collision.constraints import _residuals_and_jacobian_autodiff

    t, m = 8, 4
    _, rp, obstacles, op, v, lam = _grid_inputs(t=t, m=m, bent=False, seed=11)
    rng = np.random.default_rng(11)
    shared = np.ndim(curvatures) == 0
    if shared:
        half_lengths, p = jnp.array([3.0, 1.0, 0.5]), jnp.asarray(20.0)
    else:  # per-node shapes and exponents 1.5 .. 200
        sizes = np.c_[rng.uniform(1.0, 4.0, t), np.ones(t), rng.uniform(0.3, 1.5, t)]
        half_lengths = jnp.asarray(sizes)
        p = jnp.asarray([2.0, 4.0, 7.5, 20.0, 200.0, 1.5, 60.0, 3.0])
    robot = build(
        lpjax.BentCuboid, half_lengths=half_lengths, curvature=jnp.asarray(curvatures), p=p
    )
    obstacles = build(
        lpjax.Cuboid, half_lengths=obstacles.half_lengths, p=jnp.asarray([2.0, 200.0, 1.5, 9.0])
    )
    v, centre = _special_points(rp, op, v)
    v = v.at[3, 2, 0].set(0.0)  # x = 0: on the bend's symmetry plane
    margin = jnp.asarray(0.05)
    ref = _residuals_and_jacobian_autodiff(form, robot, rp, obstacles, op, v, lam, margin)
    got = residuals_and_jacobian(form, robot, rp, obstacles, op, v, lam, margin=0.05)
    assert len(got.names) == 14
    _assert_jacobians_equal(got, ref, centre, tol=1e-9, res_tol=1e-12)
    assert np.any(np.asarray(got.curvature)[..., 6:] != 0)  # the corners move with kappa


def test_bent_jacobian_by_node_chunks_equals_one_piece(monkeypatch):
    """Large bent grids are evaluated in chunks of nodes (the last one overlapping
    its predecessor when T does not divide): the dispatcher chunks, per-node shape
    parameters travel with their nodes, every block equals the one-piece
    evaluation, and a NaN in one chunk still makes every output NaN."""
    from lpjax.collision import constraints as C

    t, m = 8, 4
    _, rp, obstacles, op, v, lam = _grid_inputs(t=t, m=m, bent=False, seed=5)
    rng = np.random.default_rng(5)
    robot = build(
        lpjax.BentCuboid,
        half_lengths=jnp.asarray(np.c_[rng.uniform(1.0, 4.0, t), np.ones(t), np.full(t, 0.7)]),
        curvature=jnp.asarray([-0.9, -0.3, -1e-10, 0.0, 0.04, 0.3, 0.6, 0.95]),
        p=jnp.asarray([2.0, 4.0, 7.5, 20.0, 200.0, 1.5, 60.0, 3.0]),
    )
    # one piece at the default size (the program of the per-node case of
    # test_bent_closed_form_jacobian_equals_autodiff: same shapes, so the persistent
    # compilation cache can serve it)
    assert C._node_chunks(t, m)[1] == 1
    assert C._node_chunks(0, m) == (0, 1)  # an empty grid is one (empty) piece
    whole = residuals_and_jacobian("multiplier", robot, rp, obstacles, op, v, lam, margin=0.05)
    monkeypatch.setattr(C, "_JACOBIAN_CHUNK_PAIRS", 12)
    chunk, count = C._node_chunks(t, m)
    assert (chunk, count) == (3, 3) and t % chunk != 0  # starts 0, 3 and 5
    # a fresh trace of the dispatcher, under the patched size
    chunked = jax.jit(C._residuals_and_jacobian.__wrapped__, static_argnums=0)
    args = (robot, rp, obstacles, op, v, lam, jnp.asarray(0.05))
    jaxpr = jax.make_jaxpr(C._residuals_and_jacobian.__wrapped__, static_argnums=0)
    loops = [e for e in jaxpr("multiplier", *args).jaxpr.eqns if e.primitive.name == "scan"]
    assert len(loops) == 1 and loops[0].params["length"] == count  # it did chunk
    got = chunked("multiplier", *args)
    for name in ("position", "quaternion", "curvature", "v", "lam"):
        a, b = getattr(got, name), getattr(whole, name)
        assert a.shape == b.shape, name
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-13,
                                   err_msg=name)  # fmt: skip
    np.testing.assert_allclose(
        np.asarray(got.residuals.stacked()), np.asarray(whole.residuals.stacked()), atol=1e-13
    )
    assert np.any(np.asarray(got.curvature) != 0)
    bad = chunked("multiplier", *args[:4], v.at[7, 3, 0].set(jnp.nan), *args[5:])  # last chunk
    for leaf in jax.tree.leaves(bad):
        assert np.all(np.isnan(np.asarray(leaf)))


def test_regular_closed_form_jacobian_propagates_nan_under_jit():
    """Inside a jit (no boundary check) a NaN closest point gives NaN, not numbers."""
    _, rp, obstacles, op, v, lam = _grid_inputs(t=2, m=2, bent=False, seed=3)
    robot = lpjax.Cuboid((2.0, 1.0, 1.0), 200.0)
    f = jax.jit(lambda v_: residuals_and_jacobian("multiplier", robot, rp, obstacles, op, v_, lam))
    out = f(v.at[0, 0, 0].set(jnp.nan))
    assert np.all(np.isnan(np.asarray(out.v)))
    assert np.all(np.isfinite(np.asarray(f(v).v)))


def test_bad_input_raises_clear_errors():
    pose = lpjax.Pose(np.zeros(3))
    reg = lpjax.Cuboid((2, 1, 1), 200.0)
    with pytest.raises(ValueError, match="v: expected shape"):
        multiplier_residuals(reg, pose, OBSTACLE, pose, np.zeros(2), 1.0)
    with pytest.raises(ValueError, match="lam: expected a scalar"):
        multiplier_residuals(reg, pose, OBSTACLE, pose, np.zeros(3), np.ones(2))
    with pytest.raises(ValueError, match="obstacle: expected an lpjax.Cuboid"):
        paper_residuals(reg, pose, lpjax.BentCuboid((5, 1, 1), 0.1), pose, np.zeros(3))
    with pytest.raises(ValueError, match="robot: expected"):
        paper_residuals("box", pose, OBSTACLE, pose, np.zeros(3))
    with pytest.raises(ValueError, match="v: every entry must be finite"):
        paper_residuals(reg, pose, OBSTACLE, pose, np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="single-instance"):
        paper_residuals(reg, lpjax.Pose(np.zeros((2, 3))), OBSTACLE, pose, np.zeros(3))
    with pytest.raises(ValueError, match="form"):
        residuals_grid(
            "both",
            reg,
            lpjax.Pose(np.zeros((2, 3))),
            OBSTACLE,
            lpjax.Pose(np.zeros((1, 3))),
            np.zeros((2, 1, 3)),
        )
    with pytest.raises(ValueError, match="v: expected shape \\(2, 1, 3\\)"):
        residuals_grid(
            "paper",
            reg,
            lpjax.Pose(np.zeros((2, 3))),
            OBSTACLE,
            lpjax.Pose(np.zeros((1, 3))),
            np.zeros((2, 2, 3)),
        )
    with pytest.raises(ValueError, match="lam: required"):
        residuals_grid(
            "multiplier",
            reg,
            lpjax.Pose(np.zeros((2, 3))),
            OBSTACLE,
            lpjax.Pose(np.zeros((1, 3))),
            np.zeros((2, 1, 3)),
        )
