"""The planning NLP: kinematics, boundary data, sparsity and derivatives.

Oracles: closed-form kinematics of simple paths, dense ``jax.jacfwd`` / ``jax.hessian``
of the same functions, and central finite differences.
"""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lpjax.scenarios import load_scenario
from lpjax.se3 import axis_angle_to_quat, quat_to_matrix
from lpjax.solvers.nlp import _greedy_colouring, compile_nlp
from lpjax.trajectory.kinematics import body_rates, body_velocity, lateral_axes, slerp
from lpjax.trajectory.transcription import SplineGuess, Transcription


def _random_x(tr, rng, scale=0.05):
    """A point near the straight line with plausible auxiliaries (no solve needed)."""
    g = tr.straight_line()
    P = g.position + scale * tr.L_ref * rng.standard_normal(g.position.shape)
    Q = g.quaternion + scale * rng.standard_normal(g.quaternion.shape)
    K = g.curvature + 0.02 * rng.standard_normal(g.curvature.shape)
    v = rng.standard_normal((tr.n_nodes, tr.n_obs, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    lam = rng.uniform(0.2, 1.0, (tr.n_nodes, tr.n_obs))
    return tr.pack(SplineGuess(P, Q, K), v, lam, s=rng.uniform(0.5, 2.0, tr.n_nodes))


@pytest.fixture(scope="module")
def rigid():
    tr = Transcription(load_scenario("paper-rigid"), collocation=8, control_points=8, p_min=4)
    prm = tr.default_params(p=6.0)
    x = _random_x(tr, np.random.default_rng(0))
    return tr, prm, compile_nlp(tr.nlp, prm, x, cache=False)


@pytest.fixture(scope="module")
def bendable():
    tr = Transcription(load_scenario("paper-bendable"), collocation=6, control_points=7, p_min=9)
    prm = tr.default_params(p=10.0)
    x = _random_x(tr, np.random.default_rng(1))
    return tr, prm, compile_nlp(tr.nlp, prm, x, cache=False)


@pytest.fixture(scope="module")
def several_projection():
    """Three obstacles of three kinds (pairs ordered node-major), the projection form."""
    tr = Transcription(
        load_scenario("spheres-ellipsoids"),
        collocation=5,
        control_points=6,
        p_min=4,
        constraint_form="projection",
    )
    prm = tr.default_params(p=6.0)
    x = _random_x(tr, np.random.default_rng(2))
    return tr, prm, compile_nlp(tr.nlp, prm, x, cache=False)


# ----------------------------------------------------------------------------- kinematics
def test_lateral_axes_are_orthonormal():
    for e0 in ([1, 0, 0], [0, 1, 0], [0.0, 0.6, 0.8], [1, 1, 1]):
        E = lateral_axes(e0)
        np.testing.assert_allclose(E @ E.T, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(E[0], np.asarray(e0) / np.linalg.norm(e0))
    with pytest.raises(ValueError, match="e0"):
        lateral_axes([0, 0, 0])


def test_body_rates_and_velocity_closed_form():
    # q(tau) = s(tau) * exp(tau * theta/2 * axis): a constant body rate theta * axis
    # for any positive scale s (the rate formula normalises q)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    theta = 1.3
    for tau in (0.0, 0.4, 0.9):
        q = np.asarray(axis_angle_to_quat(axis, theta * tau))
        dq = 0.5 * theta * np.concatenate([[-q[1:] @ axis], q[0] * axis + np.cross(axis, q[1:])])
        s, ds = 2.0 + tau, 1.0
        w = np.asarray(body_rates(jnp.asarray(s * q), jnp.asarray(ds * q + s * dq)))
        np.testing.assert_allclose(w, theta * axis, atol=1e-12)
        R = np.asarray(quat_to_matrix(jnp.asarray(q)))
        dp = np.array([1.0, 2.0, -0.5])
        np.testing.assert_allclose(
            np.asarray(body_velocity(jnp.asarray(3.0 * q), jnp.asarray(dp))), R.T @ dp, atol=1e-12
        )


def test_slerp_endpoints_and_constant_rate():
    q0 = np.asarray(axis_angle_to_quat(np.array([1.0, 0, 0]), 0.3))
    q1 = -np.asarray(axis_angle_to_quat(np.array([0, 0, 1.0]), 1.1))  # sign flip: short way
    s = np.linspace(0, 1, 11)
    q = slerp(q0, q1, s)
    np.testing.assert_allclose(q[0], q0, atol=1e-14)
    np.testing.assert_allclose(q[-1], -q1, atol=1e-14)
    ang = 2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), -1, 1))
    np.testing.assert_allclose(ang, ang[0], atol=1e-12)


def test_path_along_the_heading_has_no_lateral_velocity(rigid):
    tr, prm, _ = rigid
    # start pose kept, positions along R(q_start) e0: u > 0, lateral = 0, omega = 0
    q = tr.q_start
    head = np.asarray(quat_to_matrix(jnp.asarray(q))) @ np.array([1.0, 0.0, 0.0])
    g = tr.spline.greville()
    P = tr.p_start[None] + 5.0 * g[:, None] * head[None]
    Q = np.tile(q, (tr.n_ctrl, 1))
    s = tr.sample(SplineGuess(P, Q, np.zeros(tr.n_ctrl)), np.linspace(0, 1, 31))
    np.testing.assert_allclose(s["lateral_tau"], 0.0, atol=1e-12)
    np.testing.assert_allclose(s["u_tau"], 5.0, rtol=1e-12)
    np.testing.assert_allclose(s["omega_tau"], 0.0, atol=1e-12)
    # time-optimal reparametrisation: at the speed bound everywhere, T_f = 5 / 30
    scale, t = tr.time_map(s)
    np.testing.assert_allclose(scale, 5.0 / 30.0, rtol=1e-12)
    assert t[-1] == pytest.approx(5.0 / 30.0, rel=1e-12)


def test_sample_matches_dense_basis_and_compiles_once_per_block(bendable):
    """sample() against the dense basis matrix and the kinematics one sample at a
    time, for sample counts on both sides of a padding block; counts within one block
    share a compiled program."""
    from lpjax.trajectory import transcription as trm

    tr, _prm, _ = bendable
    g = tr.guess_from_x(_random_x(tr, np.random.default_rng(3), scale=0.3))
    block = trm.SAMPLE_BLOCK
    sizes = []
    for k in (1, 7, block, 3 * block + 1):
        tau = np.sort(np.random.default_rng(k).uniform(0.0, 1.0, k))
        s = tr.sample(g, tau)
        sizes.append(trm._sample_kernel._cache_size())
        B0, B1 = tr.spline.matrix(tau, 0), tr.spline.matrix(tau, 1)
        q, dq = B0 @ g.quaternion, B1 @ g.quaternion
        np.testing.assert_allclose(s["tau"], tau, rtol=0, atol=0)
        np.testing.assert_allclose(s["position"], B0 @ g.position, atol=1e-12)
        np.testing.assert_allclose(s["dposition"], B1 @ g.position, atol=1e-11)
        np.testing.assert_allclose(s["curvature"], B0 @ g.curvature, atol=1e-12)
        np.testing.assert_allclose(s["quat_norm"], np.linalg.norm(q, axis=1), atol=1e-12)
        np.testing.assert_allclose(
            s["quaternion"], q / np.linalg.norm(q, axis=1)[:, None], atol=1e-12
        )
        for i in (0, k - 1):
            vb = np.asarray(body_velocity(jnp.asarray(q[i]), jnp.asarray(B1[i] @ g.position)))
            np.testing.assert_allclose(s["u_tau"][i], vb @ tr.axes[0], atol=1e-10)
            np.testing.assert_allclose(s["lateral_tau"][i], tr.axes[1:] @ vb, atol=1e-10)
            w = np.asarray(body_rates(jnp.asarray(q[i]), jnp.asarray(dq[i])))
            np.testing.assert_allclose(s["omega_tau"][i], w, atol=1e-10)
    # 1, 7 and `block` samples: one program; `3 block + 1` (padded to 4 blocks): another
    assert sizes[1] == sizes[0] and sizes[2] == sizes[0] and sizes[3] == sizes[0] + 1, sizes
    with pytest.raises(ValueError, match="tau"):
        tr.sample(g, [])
    with pytest.raises(ValueError, match="guess.position"):
        tr.sample(SplineGuess(g.position[:-1], g.quaternion, g.curvature), [0.5])


def test_boundary_poses_are_fixed_by_elimination(rigid, bendable):
    for tr, _prm, _ in (rigid, bendable):
        x = _random_x(tr, np.random.default_rng(5), scale=0.3)
        s = tr.sample(tr.guess_from_x(x), [0.0, 1.0])
        np.testing.assert_allclose(s["position"][0], tr.p_start, atol=1e-14)
        np.testing.assert_allclose(s["position"][1], tr.p_goal, atol=1e-14)
        np.testing.assert_allclose(s["quaternion"][0], tr.q_start, atol=1e-14)
        np.testing.assert_allclose(s["quaternion"][1], tr.q_goal, atol=1e-14)
        np.testing.assert_allclose(s["curvature"], [tr.k_start, tr.k_goal], atol=1e-14)
        # pack / unpack round trip
        u = tr.unpack(x)
        x2 = tr.pack(tr.guess_from_x(x), u["v"], u["lam"], s=u["s"])
        np.testing.assert_array_equal(x2, x)


def test_straight_line_cost_is_the_distance(rigid):
    tr, prm, _ = rigid
    x = tr.pack(tr.straight_line(), np.zeros((tr.n_nodes, tr.n_obs, 3)))
    terms = tr.objective_terms(jnp.asarray(x), prm)
    d = np.linalg.norm(tr.p_goal - tr.p_start)
    # sqrt(|p'|^2 + eps^2) with eps = 1% of d: relative bias 5e-5
    assert float(terms["length"]) == pytest.approx(d, rel=1e-4)
    assert float(terms["quaternion"]) < 1e-2  # slerp at the Greville points: |q| ~ 1


def test_curvature_bound_is_intersected_with_the_valid_range(bendable):
    tr, _, _ = bendable
    lo, hi = tr.kappa_bound
    # enclosing body at p_min = 9: sigma_1 = 5 * 3^(1/9); valid |k| < pi / sigma_1
    kv = math.pi / (5.0 * 3.0 ** (1.0 / 9.0))
    assert hi == pytest.approx(0.98 * kv) and lo == pytest.approx(-0.98 * kv)
    assert hi < 1.0 and any("DESIGN.md item 7" in n for n in tr.notes)
    lb, ub = tr.nlp.lb, tr.nlp.ub
    sl = tr.layout.slices["kappa"]
    assert np.all(lb[sl] == lo) and np.all(ub[sl] == hi)
    with pytest.raises(ValueError, match="curvature"):
        Transcription(load_scenario("paper-bendable"), collocation=6, control_points=7, p_min=4)


def test_projection_form_sizes():
    sc = load_scenario("paper-rigid")
    trm = Transcription(sc, collocation=8, control_points=8)
    trp = Transcription(sc, collocation=8, control_points=8, constraint_form="projection")
    assert trp.layout.n == trm.layout.n - 8  # no multipliers
    x = _random_x(trp, np.random.default_rng(0))
    prm = trp.default_params(p=6.0)
    ce = jax.eval_shape(trp.c_eq, x, prm)
    ci = jax.eval_shape(trp.c_in, x, prm)
    assert ce.shape == (8 * 2 + 8 * 4,)  # lateral (2) + P n = 0 and F = 1 (4)
    assert ci.shape == (8 * 2,)  # sign condition + safety
    with pytest.raises(ValueError, match="constraint_form"):
        Transcription(sc, collocation=8, control_points=8, constraint_form="literal")


# ----------------------------------------------------------------------------- sparsity
@functools.cache
def _dense_jacobian_fns(tr):
    # jitted once per transcription: the eager, op-by-op jacfwd of the whole NLP is
    # several times slower than compiling it
    return jax.jit(jax.jacfwd(tr.c_eq)), jax.jit(jax.jacfwd(tr.c_in))


def _dense_jacobians(tr, prm, x):
    fe, fi = _dense_jacobian_fns(tr)
    return np.asarray(fe(jnp.asarray(x), prm)), np.asarray(fi(jnp.asarray(x), prm))


DENSE = ["rigid", "bendable"]


@pytest.mark.parametrize("which", DENSE)
def test_sparse_jacobians_equal_dense_and_patterns_cover_them(which, request):
    """The Jacobians from local blocks (``Transcription._local_constraints``) against
    dense ``jax.jacfwd`` of ``c_eq`` / ``c_in``, all pairs on and a third off; the
    values that come with them equal ``c_eq`` / ``c_in`` (the ``fc`` program)."""
    tr, prm, cn = request.getfixturevalue(which)
    assert cn.jac_modes == {"jac_eq": "local", "jac_in": "local"}
    rng = np.random.default_rng(11)
    off = (np.arange(tr.n_nodes * tr.n_obs) % 3 != 1).reshape(tr.n_nodes, tr.n_obs)
    for active in (None, off):
        x = _random_x(tr, rng, scale=0.2)
        if active is not None:
            v_ref = np.asarray(tr.unpack(x)["v"]) + 0.1
            prm = tr.default_params(p=float(prm["p_robot"]), active=active, v_ref=v_ref)
        _, _, ce, ci, _, _ = cn.eval_derivs(x, prm)
        ce0, ci0 = cn.constraints(x, prm)
        np.testing.assert_allclose(ce, ce0, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(ci, ci0, rtol=1e-13, atol=1e-13)
        je, ji = _dense_jacobians(tr, prm, x)
        Je, Ji = cn.jacobians(x, prm)
        pe, pi = tr.jacobian_patterns()
        assert not np.any((je != 0) & ~pe.toarray())
        assert not np.any((ji != 0) & ~pi.toarray())
        np.testing.assert_allclose(Je.toarray(), je, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Ji.toarray(), ji, rtol=1e-12, atol=1e-12)


def _check_jacobians_fd(cn, x, prm, d, h=1e-6):
    """Sparse constraint Jacobians times ``d`` against central differences along ``d``."""
    Je, Ji = cn.jacobians(x, prm)
    ce_p, ci_p = cn.constraints(x + h * d, prm)
    ce_m, ci_m = cn.constraints(x - h * d, prm)
    np.testing.assert_allclose(Je @ d, (ce_p - ce_m) / (2 * h), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(Ji @ d, (ci_p - ci_m) / (2 * h), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("which", ["rigid", "bendable", "several_projection"])
def test_jacobian_matches_finite_differences(which, request):
    tr, prm, cn = request.getfixturevalue(which)
    rng = np.random.default_rng(12)
    x = _random_x(tr, rng, scale=0.2)
    h = 1e-6
    for _ in range(4):
        d = rng.standard_normal(x.size)
        _check_jacobians_fd(cn, x, prm, d, h)
        g = cn.gradient(x, prm)
        fd = (cn.objective(x + h * d, prm) - cn.objective(x - h * d, prm)) / (2 * h)
        assert g @ d == pytest.approx(fd, rel=1e-6, abs=1e-7)


@pytest.mark.parametrize("which", DENSE + ["several_projection"])
def test_hessian_matches_dense_and_finite_differences(which, request):
    """The NLP's Hessian (local blocks scattered into the sparse pattern,
    ``Transcription._local_hessian``), with a third of the pairs switched off, against
    central differences of the Lagrangian gradient (from the compiled first
    derivatives, which do not use the local blocks) and, for the paper's robots, the
    dense ``jax.hessian`` of the whole Lagrangian."""
    tr, prm, cn = request.getfixturevalue(which)
    assert cn.n_seeds["hess"] == 0 and len(cn.n_seeds["hess_blocks"]) == 3
    rng = np.random.default_rng(13)
    x = _random_x(tr, rng, scale=0.2)
    active = (np.arange(tr.n_nodes * tr.n_obs) % 3 != 1).reshape(tr.n_nodes, tr.n_obs)
    v_ref = np.asarray(tr.unpack(x)["v"]) + 0.1
    prm = tr.default_params(p=float(prm["p_robot"]), active=active, v_ref=v_ref)
    ye = rng.standard_normal(cn.m_eq)
    yi = rng.uniform(0, 1, cn.m_in)
    H = cn.hess_lag(x, ye, yi, prm).toarray()
    h = 1e-5
    for _ in range(3):
        d = rng.standard_normal(x.size)
        fd = cn.lagrangian_gradient(x + h * d, ye, yi, prm)
        fd = fd - cn.lagrangian_gradient(x - h * d, ye, yi, prm)
        np.testing.assert_allclose(H @ d, fd / (2 * h), rtol=1e-5, atol=1e-5)
    if which not in DENSE:  # (compiling the dense Hessian of 3 obstacles takes ~20 s)
        return

    def lag(x):
        return tr.objective(x, prm) - ye @ tr.c_eq(x, prm) - yi @ tr.c_in(x, prm)

    Hd = np.asarray(jax.jit(jax.hessian(lag))(jnp.asarray(x)))
    np.testing.assert_allclose(H, Hd, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(Hd).max()))
    assert not np.any((Hd != 0) & ~tr.hessian_pattern().toarray())


def test_jacobian_compression_does_not_grow_with_the_nodes():
    """Seeds (colours) of the compressed Jacobian are independent of N: linear cost."""
    sc = load_scenario("paper-rigid")
    counts = []
    for n in (40, 80, 160):
        tr = Transcription(sc, collocation=n, control_points=n)
        pe, pi = tr.jacobian_patterns()
        colours = _greedy_colouring(pe.tocsc())
        counts.append((int(colours.max()) + 1, int(np.diff(pe.tocsr().indptr).max())))
    assert counts[0] == counts[1] == counts[2], counts


def test_new_parameter_values_do_not_recompile(rigid):
    """p, margins and the proximal centre are traced: new values reuse the compilation."""
    tr, prm, cn = rigid
    x = _random_x(tr, np.random.default_rng(3))
    cn.eval_derivs(x, prm)
    cn.eval_hess_upper(x, np.zeros(cn.m_eq), np.zeros(cn.m_in), prm)
    before = dict(cn.trace_counts)
    for p in (4.0, 9.5, 20.0):
        prm2 = tr.default_params(p=p, margin=0.01, v_ref=tr.unpack(x)["v"])
        f1 = cn.objective(x, prm2)
        cn.eval_derivs(x, prm2)
        cn.eval_hess_upper(x, np.zeros(cn.m_eq), np.zeros(cn.m_in), prm2)
        assert np.isfinite(f1)
    assert cn.trace_counts == before
    # and the values did change with p (the parameter is really used)
    _, c4 = cn.constraints(x, tr.default_params(p=4.0))
    _, c20 = cn.constraints(x, tr.default_params(p=20.0))
    assert np.max(np.abs(c4 - c20)) > 1e-3


@pytest.mark.parametrize("which", ["rigid", "bendable"])
def test_switched_off_pairs_pin_their_auxiliaries(which, request):
    """active = 0 turns a pair's rows into v - v_ref = 0, lam - lam_ref = 0 and the
    constant inequality 1; the other pairs' rows and the kinematics are unchanged, and
    the compiled sparse Jacobian is still exact (finite differences). The pairs of the
    two end nodes (fixed boundary poses) are pinned whatever ``active`` says."""
    tr, prm, cn = request.getfixturevalue(which)
    rng = np.random.default_rng(21)
    x = _random_x(tr, rng, scale=0.2)
    u = tr.unpack(x)
    N, M = tr.n_nodes, tr.n_obs
    v_ref = np.asarray(u["v"]) + 0.1 * rng.standard_normal((N, M, 3))
    lam_ref = np.asarray(u["lam"]) + 0.05
    active = np.ones((N, M))
    active[::2] = 0.0
    end = np.zeros((N, M), dtype=bool)
    end[[0, -1]] = True
    off = (active == 0) | end
    p = float(prm["p_robot"])
    on_prm = tr.default_params(p=p, v_ref=v_ref)
    off_prm = tr.default_params(p=p, v_ref=v_ref, active=active, lam_ref=lam_ref)
    ce_on, ci_on = cn.constraints(x, on_prm)
    ce, ci = cn.constraints(x, off_prm)
    k = tr.n_col_ineq
    col, col_on = ce[2 * N :].reshape(N, M, 4), ce_on[2 * N :].reshape(N, M, 4)
    np.testing.assert_allclose(ce[: 2 * N], ce_on[: 2 * N], atol=1e-15)
    np.testing.assert_allclose(col[off][:, :3], (np.asarray(u["v"]) - v_ref)[off], atol=1e-15)
    np.testing.assert_allclose(col[off][:, 3], (np.asarray(u["lam"]) - lam_ref)[off], atol=1e-15)
    np.testing.assert_allclose(col[~off], col_on[~off], atol=1e-15)
    cin, cin_on = ci[: N * M * k].reshape(N, M, k), ci_on[: N * M * k].reshape(N, M, k)
    assert np.all(cin[off] == 1.0)
    np.testing.assert_allclose(cin[~off], cin_on[~off], atol=1e-15)
    assert np.max(np.abs(col[off] - col_on[off])) > 1e-3  # the switch really acts
    # all pairs on: the end nodes are pinned all the same, the interior ones are not
    np.testing.assert_allclose(col_on[end][:, :3], (np.asarray(u["v"]) - v_ref)[end], atol=1e-15)
    assert np.all(cin_on[end] == 1.0)
    assert np.max(np.abs(col_on[~end][:, :3] - (np.asarray(u["v"]) - v_ref)[~end])) > 1e-3
    for _ in range(3):
        _check_jacobians_fd(cn, x, off_prm, rng.standard_normal(x.size))
    with pytest.raises(ValueError, match="active"):
        tr.default_params(p=p, active=active)


def test_closest_point_repair_puts_points_on_the_surface_with_least_squares_multipliers():
    """trajectory.initial.closest_points keeps the (point, multiplier) pairs that are on
    the robot surface with a positive multiplier; every other pair gets the surface
    point towards the obstacle centre (checked with a numpy Lp norm: for a Cuboid that
    is c / ||c||_{p, sigma}) and the least-squares multiplier of n + lam grad F = 0,
    floored at 1e-3."""
    from lpjax.trajectory.initial import closest_points

    sc = load_scenario("cluttered-room")  # several obstacles, rigid robot
    tr = Transcription(sc, collocation=9, control_points=8, p_min=4)
    g = tr.straight_line()
    rng = np.random.default_rng(5)
    N, M = tr.n_nodes, tr.n_obs
    p = 6.0
    rob = tr.robot_shape(0.0, jnp.asarray(p))
    hl = np.asarray(rob.half_lengths)
    V = rng.standard_normal((N, M, 3))
    V /= (np.sum(np.abs(V / hl) ** p, axis=-1, keepdims=True)) ** (1 / p)  # on F = 1
    L = rng.uniform(0.1, 2.0, (N, M))
    bad = rng.random((N, M)) < 0.5
    L[bad & (rng.random((N, M)) < 0.5)] = -1.0  # wrong sign
    V[bad & (L > 0)] *= 1.5  # off the surface
    V2, L2 = closest_points(tr, g, p, {"point": V, "multiplier": L})
    keep = ~bad
    np.testing.assert_array_equal(V2[keep], V[keep])
    np.testing.assert_array_equal(L2[keep], L[keep])
    s = tr.sample(g, tr.tau)
    for i, j in zip(*np.nonzero(bad), strict=True):
        R = quat_to_matrix(jnp.asarray(s["quaternion"][i]))
        obs, opose = tr.obstacle(int(j), jnp.asarray(min(p, tr._obs[j]["p"])))
        c = np.asarray(R).T @ (np.asarray(opose.position) - s["position"][i])
        if np.linalg.norm(c) < 1e-9:  # coincident centres: the documented +x direction
            c = np.array([1.0, 0.0, 0.0])
        expect = c / np.sum(np.abs(c / hl) ** p) ** (1 / p)
        np.testing.assert_allclose(V2[i, j], expect, rtol=1e-12, atol=1e-12)
        gf = np.asarray(rob.grad(jnp.asarray(V2[i, j])))
        w = np.asarray(quat_to_matrix(opose.quaternion)).T @ (
            np.asarray(R) @ V2[i, j] + s["position"][i] - np.asarray(opose.position)
        )
        n = (
            np.asarray(R).T
            @ np.asarray(quat_to_matrix(opose.quaternion))
            @ np.asarray(obs.grad(jnp.asarray(w)))
        )
        lam = -(n @ gf) / (gf @ gf)
        np.testing.assert_allclose(L2[i, j], max(lam, 1e-3), rtol=1e-10)


def test_extra_contact_column_repeats_its_obstacles_rows():
    """``contacts=[0, ..., M-1, j]`` adds a second closest point on obstacle j: with the
    same auxiliaries as column j its collision rows equal column j's; with other
    auxiliaries they change and the rest does not. Bad ``contacts`` are rejected."""
    sc = load_scenario("spheres-ellipsoids")
    tr = Transcription(sc, collocation=5, control_points=6, p_min=4)
    tr2 = Transcription(sc, collocation=5, control_points=6, p_min=4, contacts=[0, 1, 2, 1])
    N, M = tr.n_nodes, tr.n_obs
    assert tr2.n_obs == M + 1 and tr2.layout.n == tr.layout.n + 4 * N
    rng = np.random.default_rng(8)
    x = _random_x(tr, rng, scale=0.2)
    u = tr.unpack(x)
    g = tr.guess_from_x(x)
    V, L = np.asarray(u["v"]), np.asarray(u["lam"])
    x2 = tr2.pack(g, np.concatenate([V, V[:, 1:2]], 1), np.concatenate([L, L[:, 1:2]], 1), u["s"])
    prm, prm2 = tr.default_params(p=6.0), tr2.default_params(p=6.0)
    ce, ci = (np.asarray(a) for a in (tr.nlp.c_eq(x, prm), tr.nlp.c_in(x, prm)))
    ce2, ci2 = (np.asarray(a) for a in (tr2.nlp.c_eq(x2, prm2), tr2.nlp.c_in(x2, prm2)))
    k = tr.n_col_ineq
    col, col2 = ce[2 * N :].reshape(N, M, 4), ce2[2 * N :].reshape(N, M + 1, 4)
    np.testing.assert_array_equal(ce2[: 2 * N], ce[: 2 * N])
    np.testing.assert_array_equal(col2[:, :M], col)
    np.testing.assert_array_equal(col2[:, M], col[:, 1])
    cin, cin2 = ci[: N * M * k].reshape(N, M, k), ci2[: N * (M + 1) * k].reshape(N, M + 1, k)
    np.testing.assert_array_equal(cin2[:, M], cin[:, 1])
    W = np.concatenate([V, rng.standard_normal((N, 1, 3))], 1)
    x3 = tr2.pack(g, W, np.concatenate([L, L[:, 1:2]], 1), u["s"])
    col3 = np.asarray(tr2.nlp.c_eq(x3, prm2))[2 * N :].reshape(N, M + 1, 4)
    np.testing.assert_array_equal(col3[:, :M], col)
    assert np.max(np.abs(col3[1:-1, M] - col[1:-1, 1])) > 1e-3
    for bad in ([0, 1], [1, 0, 2], [0, 1, 2, 3], [0.0, 1.0, 2.0]):
        with pytest.raises(ValueError, match="contacts"):
            Transcription(sc, collocation=5, control_points=6, p_min=4, contacts=bad)
