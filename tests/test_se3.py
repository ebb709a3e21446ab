"""SE(3) poses and quaternion kinematics, against scipy.spatial.transform.Rotation and
4x4 homogeneous matrices (paper eqns kinematicsSE3, kinematicsSE32)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.spatial.transform import Rotation

import lpjax  # noqa: F401  (x64)
from lpjax.se3 import (
    QUAT_NORM_TOL,
    Pose,
    axis_angle_to_quat,
    body_angular_velocity,
    matrix_to_quat,
    position_derivative,
    quat_conjugate,
    quat_derivative,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_matrix,
)

RNG = np.random.default_rng(0)
ROTS = Rotation.random(20, random_state=1)
# include the identity and rotations by ~pi (Shepperd's branches) and tiny angles
ROTS = Rotation.concatenate(
    [
        ROTS,
        Rotation.identity(),
        Rotation.from_rotvec([np.pi, 0, 0]),
        Rotation.from_rotvec([0, np.pi - 1e-9, 0]),
        Rotation.from_rotvec(np.array([1.0, -2.0, 0.5]) / np.sqrt(5.25) * np.pi),
        Rotation.from_rotvec([1e-12, 0, 0]),
    ]
)
N = len(ROTS)
POS = RNG.standard_normal((N, 3)) * 3.0


def wxyz(r):
    q = r.as_quat()  # scipy: (x, y, z, w)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def hom(r, t):
    m = np.zeros(r.as_matrix().shape[:-2] + (4, 4))
    m[..., :3, :3] = r.as_matrix()
    m[..., :3, 3] = t
    m[..., 3, 3] = 1.0
    return m


def poses():
    return Pose(POS, wxyz(ROTS))


# ----------------------------------------------------------------------------- conversions
def test_quaternion_to_matrix_and_back_match_scipy():
    np.testing.assert_allclose(quat_to_matrix(wxyz(ROTS)), ROTS.as_matrix(), atol=1e-14)
    q = np.asarray(matrix_to_quat(ROTS.as_matrix()))
    assert np.all(q[:, 0] >= 0)  # canonical hemisphere
    ref = wxyz(ROTS)
    ref = ref * np.where(ref[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(q, ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)


def test_axis_angle_matches_scipy_rotvec():
    axes = RNG.standard_normal((10, 3)) * RNG.uniform(0.1, 10, (10, 1))  # any length
    angles = RNG.uniform(-2 * np.pi, 2 * np.pi, 10)
    ref = Rotation.from_rotvec(
        axes / np.linalg.norm(axes, axis=-1, keepdims=True) * angles[:, None]
    )
    np.testing.assert_allclose(
        quat_to_matrix(axis_angle_to_quat(axes, angles)), ref.as_matrix(), atol=1e-14
    )
    p = Pose.from_axis_angle(axes, angles, np.ones((10, 3)))
    np.testing.assert_allclose(p.rotation_matrix(), ref.as_matrix(), atol=1e-14)
    np.testing.assert_array_equal(p.position, np.ones((10, 3)))


def test_round_trips_matrix_scipy_order():
    p = poses()
    m = np.asarray(p.to_matrix())
    np.testing.assert_allclose(m, hom(ROTS, POS), atol=1e-14)
    back = Pose.from_matrix(m)
    np.testing.assert_allclose(back.to_matrix(), m, atol=1e-13)
    back3 = Pose.from_matrix(ROTS.as_matrix())
    np.testing.assert_allclose(back3.rotation_matrix(), ROTS.as_matrix(), atol=1e-13)
    np.testing.assert_array_equal(back3.position, np.zeros((N, 3)))
    xyzw = np.asarray(p.to_scipy())
    np.testing.assert_allclose(xyzw, ROTS.as_quat(), atol=1e-15)
    np.testing.assert_allclose(Pose.from_scipy(xyzw, POS).quaternion, p.quaternion, atol=1e-15)
    assert Pose.from_scipy(xyzw, POS).batch_shape == (N,)


# ----------------------------------------------------------------------------- group ops
def test_apply_rotate_and_inverse_match_4x4_matrices():
    p = poses()
    pts = RNG.standard_normal((N, 3))
    m = hom(ROTS, POS)
    homog = np.concatenate([pts, np.ones((N, 1))], -1)
    want = np.einsum("kij,kj->ki", m, homog)[:, :3]
    np.testing.assert_allclose(p.apply(pts), want, atol=1e-13)
    np.testing.assert_allclose(p.apply_inverse(want), pts, atol=1e-13)
    np.testing.assert_allclose(p.rotate(pts), ROTS.apply(pts), atol=1e-14)
    np.testing.assert_allclose(p.rotate_inverse(pts), ROTS.inv().apply(pts), atol=1e-14)
    np.testing.assert_allclose(p.inverse().to_matrix(), np.linalg.inv(m), atol=1e-13)
    np.testing.assert_allclose(quat_rotate(wxyz(ROTS), pts), ROTS.apply(pts), atol=1e-14)
    # directions ignore the translation (DESIGN.md item 4)
    np.testing.assert_allclose(p.rotate(pts), p.apply(pts) - p.apply(np.zeros(3)), atol=1e-13)


def test_compose_matches_scipy_and_matrix_product():
    a, b = poses(), Pose(POS[::-1], wxyz(ROTS[::-1]))
    ab = a @ b
    ma, mb = hom(ROTS, POS), hom(ROTS[::-1], POS[::-1])
    np.testing.assert_allclose(ab.to_matrix(), ma @ mb, atol=1e-12)
    np.testing.assert_allclose(
        quat_to_matrix(quat_multiply(wxyz(ROTS), wxyz(ROTS[::-1]))),
        (ROTS * ROTS[::-1]).as_matrix(),
        atol=1e-14,
    )
    pts = RNG.standard_normal((N, 3))
    np.testing.assert_allclose(ab.apply(pts), a.apply(b.apply(pts)), atol=1e-12)
    np.testing.assert_allclose(b.relative_to(a).to_matrix(), np.linalg.inv(ma) @ mb, atol=1e-12)
    ident = a @ a.inverse()
    np.testing.assert_allclose(ident.to_matrix(), np.broadcast_to(np.eye(4), (N, 4, 4)), atol=1e-12)


def test_batch_broadcasting_and_identity():
    single = Pose.from_axis_angle((0.0, 0.0, 1.0), 0.3, (1.0, 2.0, 3.0))
    pts = RNG.standard_normal((4, 5, 3))
    out = single.apply(pts)
    assert out.shape == (4, 5, 3)
    many = Pose(np.zeros((5, 3)), np.broadcast_to(wxyz(ROTS[0]), (5, 4)))
    assert many.apply(pts).shape == (4, 5, 3)
    assert many.apply(np.ones(3)).shape == (5, 3)
    ident = Pose.identity((2, 3))
    assert ident.batch_shape == (2, 3)
    np.testing.assert_array_equal(ident.apply(np.ones((2, 3, 3))), np.ones((2, 3, 3)))
    # a batch of positions with one quaternion broadcasts in the constructor
    p = Pose(np.zeros((7, 3)), (1.0, 0.0, 0.0, 0.0))
    assert p.quaternion.shape == (7, 4)


def test_pose_is_a_pytree_under_jit_and_vmap():
    p = poses()
    pts = RNG.standard_normal((N, 3))
    f = jax.jit(lambda pose, x: pose.apply(x))
    np.testing.assert_allclose(f(p, pts), p.apply(pts), atol=1e-15)
    g = jax.vmap(lambda pose, x: pose.inverse().apply(x))(p, pts)
    np.testing.assert_allclose(g, p.apply_inverse(pts), atol=1e-13)
    leaves = jax.tree_util.tree_leaves(p)
    assert [x.shape for x in leaves] == [(N, 3), (N, 4)]


# ----------------------------------------------------------------------------- validation
def test_quaternion_normalised_within_tolerance_rejected_beyond():
    q = np.array([1.0, 0.0, 0.0, 0.0]) * (1.0 + 0.5 * QUAT_NORM_TOL)
    p = Pose(np.zeros(3), q)
    assert float(jnp.linalg.norm(p.quaternion)) == pytest.approx(1.0, abs=1e-15)
    with pytest.raises(ValueError, match=r"quaternion: .*unit norm within 1e-06"):
        Pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]) * (1.0 + 10 * QUAT_NORM_TOL))
    with pytest.raises(ValueError, match=r"quaternion: .*found norm 2\.0"):
        Pose(np.zeros((2, 3)), [[1.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"quaternion: .*unit norm"):
        Pose.from_scipy([0.0, 0.0, 0.0, 0.5])


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Pose(np.zeros(2)), r"position: expected an array of shape \(\.\.\., 3\)"),
        (lambda: Pose(np.zeros(3), np.ones(3)), r"quaternion: expected an array of shape"),
        (lambda: Pose([np.nan, 0, 0]), r"position: every entry must be finite"),
        (lambda: Pose(np.zeros(3), [np.inf, 0, 0, 0]), r"quaternion: every entry must be"),
        (lambda: Pose.from_axis_angle((0.0, 0.0, 0.0), 1.0), r"axis: .*non-zero"),
        (lambda: Pose.from_axis_angle((1.0, 0.0), 1.0), r"axis: expected an array of shape"),
        (lambda: Pose.from_axis_angle((1.0, 0.0, 0.0), np.nan), r"angle: .*finite"),
        (lambda: Pose.from_matrix(np.eye(3) * 2), r"matrix: .*orthonormal"),
        (lambda: Pose.from_matrix(np.diag([1.0, 1.0, -1.0])), r"matrix: .*det \+1"),
        (lambda: Pose.from_matrix(np.eye(2)), r"matrix: expected shape"),
        (lambda: Pose.from_scipy(np.ones(3)), r"quat_xyzw: expected an array of shape"),
    ],
)
def test_bad_input(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_quat_normalize_guards_zero():
    q = np.asarray(quat_normalize(np.array([[0.0, 0.0, 0.0, 0.0], [0.0, 3.0, 0.0, 4.0]])))
    np.testing.assert_array_equal(q[0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(q[1], [0.0, 0.6, 0.0, 0.8], atol=1e-16)
    g = jax.grad(lambda x: quat_normalize(x)[0])(jnp.zeros(4))
    assert np.all(np.isfinite(np.asarray(g)))


# ----------------------------------------------------------------------------- kinematics
def _rk4(f, y0, t_end, steps):
    y, h = y0, t_end / steps
    for _ in range(steps):
        k1 = f(y)
        k2 = f(y + 0.5 * h * k1)
        k3 = f(y + 0.5 * h * k2)
        k4 = f(y + h * k3)
        y = y + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def test_quaternion_kinematics_match_scipy_body_rate_rotation():
    """q_dot = 0.5 q (x) (0, omega) with constant body rate omega for T: RK4 (200 steps)
    gives R(T) = R0 exp(T omega^), i.e. scipy's R0 * from_rotvec(T omega)."""
    r0 = ROTS[:5]
    omega = RNG.uniform(-np.pi / 2, np.pi / 2, (5, 3))
    t_end = 0.8
    step = jax.jit(lambda y: quat_derivative(y, omega))
    q = np.asarray(_rk4(step, jnp.asarray(wxyz(r0)), t_end, 200))
    want = r0 * Rotation.from_rotvec(omega * t_end)
    np.testing.assert_allclose(quat_to_matrix(q), want.as_matrix(), atol=1e-11)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-11)
    # the inverse map recovers omega
    qd = quat_derivative(wxyz(r0), omega)
    np.testing.assert_allclose(body_angular_velocity(wxyz(r0), qd), omega, atol=1e-14)


def test_position_kinematics_p_dot_is_r_e0_u():
    """p_dot = R(q) e0 u (eqn kinematicsSE3): along with the rotation, RK4 of the joint
    state equals p0 + int_0^T R0 exp(t omega^) e0 u dt (scipy quad_vec + Rotation)."""
    r0 = ROTS[3]
    q0 = wxyz(r0)
    omega = np.array([0.3, -1.1, 0.7])
    u = 2.5
    e0 = np.array([1.0, 0.0, 0.0])
    p0 = np.array([-4.0, -4.0, -4.0])
    np.testing.assert_allclose(position_derivative(q0, u), r0.apply(e0) * u, atol=1e-14)
    np.testing.assert_allclose(
        position_derivative(q0, u, (0.0, 1.0, 0.0)), r0.apply([0.0, 1.0, 0.0]) * u, atol=1e-14
    )

    @jax.jit
    def rhs(y):
        q = y[3:]
        return jnp.concatenate([position_derivative(q, u, e0), quat_derivative(q, omega)])

    t_end = 1.0
    y = np.asarray(_rk4(rhs, jnp.concatenate([p0, q0]), t_end, 200))
    integral, _ = quad_vec(
        lambda t: (r0 * Rotation.from_rotvec(omega * t)).apply(e0) * u, 0.0, t_end, epsabs=1e-13
    )
    np.testing.assert_allclose(y[:3], p0 + integral, atol=1e-10)
    batch = position_derivative(wxyz(ROTS), np.full(N, 2.0))
    np.testing.assert_allclose(batch, ROTS.apply(np.tile(e0, (N, 1))) * 2.0, atol=1e-14)


def test_conjugate_is_inverse():
    q = wxyz(ROTS)
    prod = np.asarray(quat_multiply(q, quat_conjugate(q)))
    np.testing.assert_allclose(prod, np.broadcast_to([1.0, 0, 0, 0], prod.shape), atol=1e-15)
