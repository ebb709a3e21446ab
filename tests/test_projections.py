"""The paper's analytic objects W, V, V_polar, Q-bar, U and the projections P (section VI).

Independent references: automatic derivatives of the *values* (level functions and
the bend map), central differences, numpy linear algebra (inverse, SVD), the polar
Jacobian derived by jacfwd of (R, theta) -> (x, y), and scipy's SLSQP for the
closest-point problem of Theorems 2 / 3.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

import lpjax  # noqa: F401  (x64)
from lpjax.geometry import (
    BentCuboid,
    Cuboid,
    P_bent,
    P_regular,
    Q_bar,
    Sphere,
    U,
    V_polar,
    V_regular,
    W,
    bent,
    lp_norm,
    paper,
)
from lpjax.se3 import Pose

HL = np.array([2.0, 1.0, 1.0])
K_FIG = 0.3927

_level = jax.jit(lambda sh, v: sh.level(v))
_ad_fwd = jax.jit(lambda sh, v: jax.vmap(jax.jacfwd(sh.level))(v))
_ad_rev = jax.jit(lambda sh, v: jax.vmap(jax.jacrev(sh.level))(v))
_surface = jax.jit(lambda sh: sh.surface_points(6))
_W = jax.jit(W)
_V = jax.jit(V_regular)
_Vp = jax.jit(V_polar)
_Q = jax.jit(Q_bar)
_U = jax.jit(U)
_Pr = jax.jit(P_regular)
_Pb = jax.jit(P_bent)
_unbend = jax.jit(lambda sh, v: sh.unbend(v))
_bend_ad = jax.jit(jax.vmap(jax.jacfwd(bent.bend), in_axes=(0, None)))
_lp_ad = jax.jit(jax.vmap(jax.jacrev(lp_norm), in_axes=(0, None, None)))


def fd(f, pts, h=1e-5):
    """4th-order central differences of a batched scalar function, (K, 3) -> (K, 3)."""
    w = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0
    out = np.zeros_like(pts)
    for i in range(3):
        e = np.eye(3)[i] * h
        vals = [np.asarray(f(pts + j * e)) for j in (-2, -1, 1, 2)]
        out[:, i] = sum(wi * vi for wi, vi in zip(w, vals, strict=True)) / h
    return out


def probe(shape, seed=0):
    """Surface points plus points inside and outside, (6 * 36 * 3, 3)."""
    s = np.asarray(_surface(shape))
    return np.concatenate([s, 0.9 * s, 1.1 * s]) if isinstance(shape, Cuboid) else s


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


# ----------------------------------------------------------------------------- W, V, U, Q
@pytest.mark.parametrize("p", [2.0, 10.0, 200.0])
def test_w_and_v_regular_three_ways(p):
    """W (eqn W_regular) and V (eqn V_regular) == jacfwd == jacrev == FD of the norm."""
    obstacle = Cuboid((10.0, 2.0, 5.0), p)
    robot = Cuboid(HL, p)
    for shape, fn in ((obstacle, _W), (robot, _V)):
        pts = probe(shape)
        g = np.asarray(fn(shape, pts))
        np.testing.assert_allclose(_ad_fwd(shape, pts), g, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(_ad_rev(shape, pts), g, rtol=1e-12, atol=1e-13)
        h = 1e-4 / min(p, 20.0)
        np.testing.assert_allclose(
            fd(lambda q, s=shape: _level(s, q), pts, h), g, rtol=1e-7, atol=1e-8
        )
    # Euler on the unit surface: v^T V = 1 (used by Prop. 3)
    s = np.asarray(_surface(robot))
    np.testing.assert_allclose(np.sum(s * np.asarray(_V(robot, s)), -1), 1.0, rtol=1e-13)
    # W of a sphere obstacle is the radial direction / r
    sph = Sphere(1.5)
    w = np.asarray(_surface(Cuboid(HL, 4.0)))
    np.testing.assert_allclose(_W(sph, w), unit(w) / 1.5, rtol=1e-13)


@pytest.mark.parametrize("k", [K_FIG, -K_FIG, 0.9, 1e-9, 0.0])
@pytest.mark.parametrize("p", [4.0, 10.0, 200.0])
def test_polar_objects_three_ways(k, p):
    """V_polar = grad N at nu = B^{-1}(v); Q-bar = dB/du at u = nu; U = V^T Q-bar^{-1}
    = grad F, each against AD of the values, numpy inversion and FD."""
    robot = BentCuboid(HL, k, p)
    v = np.asarray(_surface(robot))
    v = np.concatenate([v, 0.95 * v, 1.05 * v])
    nu = np.asarray(_unbend(robot, v))
    vp = np.asarray(_Vp(robot, v))
    np.testing.assert_allclose(vp, _lp_ad(nu, HL, p), rtol=1e-12, atol=1e-13)
    q = np.asarray(_Q(robot, v))
    np.testing.assert_allclose(q, _bend_ad(nu, k), rtol=0, atol=1e-13)
    u = np.asarray(_U(robot, v))
    np.testing.assert_allclose(u, np.einsum("ki,kij->kj", vp, np.linalg.inv(q)), atol=1e-12)
    np.testing.assert_allclose(_ad_fwd(robot, v), u, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(_ad_rev(robot, v), u, rtol=1e-12, atol=1e-12)
    h = 1e-4 / min(p, 20.0)
    np.testing.assert_allclose(fd(lambda x: _level(robot, x), v, h), u, rtol=1e-7, atol=1e-8)
    # eqn equality_psi, normalised: nu^T V = F (= 1 on the surface)
    np.testing.assert_allclose(np.sum(nu * vp, -1), _level(robot, v), rtol=1e-13)


# ----------------------------------------------------------------------------- projections
def check_projection(p_mat, normal, f):
    """P^2 = P, trace P = 3 - F (= 2 on the surface), P n = 0, null space = span(n)."""
    on = np.abs(f - 1.0) < 1e-12
    assert on.any()
    p2 = np.einsum("kij,kjl->kil", p_mat, p_mat)
    np.testing.assert_allclose(p2[on], p_mat[on], atol=1e-12)
    np.testing.assert_allclose(np.trace(p_mat, axis1=1, axis2=2), 3.0 - f, atol=1e-12)
    pn = np.einsum("kij,kj->ki", p_mat, unit(normal))
    np.testing.assert_allclose(pn[on], 0.0, atol=1e-12)
    # right null vector from the SVD equals the normal (up to sign); rank 2 (Cor. 1)
    _, sv, vt = np.linalg.svd(p_mat[on])
    assert np.all(sv[:, 1] > 1e-3) and np.all(sv[:, 2] < 1e-12)
    cos = np.abs(np.sum(vt[:, 2] * unit(normal[on]), -1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-12)
    # eigenvalues 1, 1, 0
    ev = np.sort(np.linalg.eigvals(p_mat[on]).real, axis=-1)
    np.testing.assert_allclose(ev, np.broadcast_to([0.0, 1.0, 1.0], ev.shape), atol=1e-10)


@pytest.mark.parametrize("p", [2.0, 4.0, 10.0, 200.0])
def test_p_regular_is_projection_with_normal_null_vector(p):
    """Prop. 3 / Cor. 1 for P = I - V v^T; the normal is AD of the level (independent)."""
    robot = Cuboid(HL, p)
    v = probe(robot)
    check_projection(
        np.asarray(_Pr(robot, v)), np.asarray(_ad_fwd(robot, v)), np.asarray(_level(robot, v))
    )


@pytest.mark.parametrize("k", [K_FIG, -K_FIG, 0.9, -0.9, 1e-9, 0.0])
@pytest.mark.parametrize("p", [4.0, 10.0, 200.0])
def test_p_bent_is_projection_with_normal_null_vector(k, p):
    """Prop. 5 / Cor. 3 for P = I - Q-bar^{-T} V nu^T Q-bar^T (normalised), both signs."""
    robot = BentCuboid(HL, k, p)
    v = np.asarray(_surface(robot))
    v = np.concatenate([v, 0.9 * v, 1.1 * v])
    check_projection(
        np.asarray(_Pb(robot, v)), np.asarray(_ad_fwd(robot, v)), np.asarray(_level(robot, v))
    )


def _literal_polar(robot, v, p):
    """The paper's nu = (R - 1, theta - theta0, |k| z) and V (eqn VSE3), literally."""
    k = float(robot.curvature)
    theta0 = np.sign(k) * np.pi / 2
    r = np.asarray(paper.radius_literal(v, k))
    t = np.asarray(paper.theta_literal(v, k))
    nu = np.stack([r - 1.0, t - theta0, abs(k) * v[:, 2]], -1)
    s = np.array([HL[1], HL[0], HL[2]])
    vv = np.sign(nu) * np.abs(nu) ** (p - 1) / s**p
    return nu, vv, t, r


@pytest.mark.parametrize("k", [K_FIG, -K_FIG, 0.6])
def test_paper_literal_q_gives_a_projection_but_not_the_normal(k):
    """Documents the correction of eqn Q. On the half of the body where the literal
    arctan branch is right (x > 0), the paper's P_bent (eqn P_bent with literal Q, V, nu)
    is still idempotent with trace 2 (eqn equality_psi holds), but its null vector
    Q-bar^{-T} V is not the surface normal: Q = [[cos t, R sin t], [sin t, -R cos t]]
    is |k| times the Jacobian of (R, -theta) -> (x, y). With the true polar Jacobian
    (jacfwd of (R, theta) -> (R cos t / k, (R sin t - 1) / k)) and 1/|k| for z, the same
    construction gives the normal; lpjax's Q_bar (dB/du) gives it directly."""
    p = 10.0
    robot = BentCuboid(HL, k, p)
    v = np.asarray(_surface(robot))
    v = v[v[:, 0] > 1e-3]  # the principal-branch half
    normal = unit(np.asarray(_ad_fwd(robot, v)))
    nu, vv, t, r = _literal_polar(robot, v, p)
    # on this half the literal Psi is right: nu^T V = |k|^p (eqn equality_psi)
    np.testing.assert_allclose(np.sum(nu * vv, -1), abs(k) ** p, rtol=1e-12)
    q2 = np.asarray(paper.q_literal(v, k))
    qbar = np.zeros((len(v), 3, 3))
    qbar[:, :2, :2] = q2
    qbar[:, 2, 2] = 1.0
    qinv_t = np.linalg.inv(np.swapaxes(qbar, 1, 2))
    null = np.einsum("kij,kj->ki", qinv_t, vv)
    p_lit = (
        np.eye(3) - np.einsum("ki,kj->kij", null, np.einsum("kj,kij->ki", nu, qbar)) / abs(k) ** p
    )
    np.testing.assert_allclose(np.einsum("kij,kjl->kil", p_lit, p_lit), p_lit, atol=1e-9)
    np.testing.assert_allclose(np.trace(p_lit, axis1=1, axis2=2), 2.0, atol=1e-9)
    cos_lit = np.sum(unit(null) * normal, -1)
    # (near face centres one component dominates and a flipped small one hardly shows)
    assert np.mean(np.abs(cos_lit) < 0.999) > 0.25 and np.min(np.abs(cos_lit)) < 0.5

    # The literal Q is |k| d(x, y)/d(R, -theta). (k x, 1 + k y) = R (cos phi, sin phi) with
    # phi the true polar angle; on this half phi = t for k > 0 and t + pi for k < 0.
    delta = np.pi if k < 0 else 0.0

    def polar_to_xy(rt):
        phi = rt[1] + delta
        return jnp.stack([rt[0] * jnp.cos(phi) / k, (rt[0] * jnp.sin(phi) - 1.0) / k])

    jac = np.asarray(jax.vmap(jax.jacfwd(polar_to_xy))(np.stack([r, t], -1)))
    np.testing.assert_allclose(jax.vmap(polar_to_xy)(np.stack([r, t], -1)), v[:, :2], atol=1e-12)
    np.testing.assert_allclose(q2, abs(k) * jac * [1.0, -1.0], atol=1e-12)
    # corrected: Q-bar = blockdiag(d(x, y)/d(R, theta), 1/|k|) gives the normal
    good = np.zeros((len(v), 3, 3))
    good[:, :2, :2] = jac
    good[:, 2, 2] = 1.0 / abs(k)
    n_good = np.einsum("kij,kj->ki", np.linalg.inv(np.swapaxes(good, 1, 2)), vv)
    np.testing.assert_allclose(np.sum(unit(n_good) * normal, -1), 1.0, atol=1e-10)
    np.testing.assert_allclose(unit(np.asarray(_U(robot, v))), normal, atol=1e-12)


# ----------------------------------------------------------------------------- Theorems 2, 3
def _closest_point(robot, robot_pose, obstacle, obstacle_pose, x0):
    """Theorem 2/3 problem solved by scipy SLSQP: min N_j(w(v)) s.t. F(v) = 1."""
    rel = obstacle_pose.inverse() @ robot_pose

    def cost(v):
        return float(obstacle.level(rel.apply(v)))

    def cons(v):
        return float(robot.level(v)) - 1.0

    res = minimize(
        cost, x0, method="SLSQP", constraints=[{"type": "eq", "fun": cons}],
        options={"ftol": 1e-14, "maxiter": 500},
    )  # fmt: skip
    assert res.success, res.message
    return res.x, rel


@pytest.mark.parametrize("robot", [Cuboid(HL, 10.0), BentCuboid(HL, K_FIG, 10.0)])
def test_necessary_condition_holds_at_the_closest_point(robot):
    """At the SLSQP minimiser P (R_t^T R_j W) = 0 (eqns necessary_regular / necessary_bent),
    with only the rotations applied to the direction W (DESIGN.md item 4); at another
    surface point it does not hold. For the convex robot the sign condition of Prop. 4
    (W . v < 0 in the robot frame) holds at the minimiser."""
    obstacle = Cuboid((1.0, 0.7, 0.5), 10.0)
    robot_pose = Pose.from_axis_angle((1.0, 0.0, 0.0), np.pi / 4, (-0.5, -0.3, 0.2))
    obstacle_pose = Pose.from_axis_angle((1.0, 1.0, 0.0), np.pi / 4, (3.0, 2.5, 1.0))
    x0 = np.array([1.0, 1.0, 0.0])
    x0 = x0 / float(robot.level(x0))
    v, rel = _closest_point(robot, robot_pose, obstacle, obstacle_pose, x0)
    w = rel.apply(v)
    n = np.asarray(rel.rotate_inverse(W(obstacle, w)))  # R_t^T R_j W, a direction
    pm = P_regular(robot, v) if isinstance(robot, Cuboid) else P_bent(robot, v)
    assert np.linalg.norm(np.asarray(pm) @ n) <= 1e-6 * np.linalg.norm(n)
    other = np.asarray(_surface(robot))[5]
    w2 = rel.apply(other)
    n2 = np.asarray(rel.rotate_inverse(W(obstacle, w2)))
    pm2 = P_regular(robot, other) if isinstance(robot, Cuboid) else P_bent(robot, other)
    assert np.linalg.norm(np.asarray(pm2) @ n2) > 1e-2 * np.linalg.norm(n2)
    if isinstance(robot, Cuboid):
        assert float(n @ v) < 0.0
