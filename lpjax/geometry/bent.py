"""The bend map of a constant-curvature cuboid and its inverse, curvature-continuous.

Coordinates: ``u = (u_x, u_y, u_z)`` are the unbent body coordinates (u_x along the
centreline, arc length), ``v = (x, y, z)`` the robot-frame coordinates of the bent
body. The bend is in the x-y plane about the centre of curvature (0, -1/kappa).

Bend map (DESIGN.md item 2; the paper's eqn warping_x, continuous in signed
kappa, for kappa < 0 it is the paper's map applied to -u, the same body):

    B(u) = (-(1/kappa + u_y) sin(kappa u_x),
             (1/kappa + u_y) cos(kappa u_x) - 1/kappa,
             u_z)

Its inverse, written without the paper's branch error (DESIGN.md item 1) and
without the 0/0 at kappa = 0:

    X = Delta_theta / kappa,  Delta_theta = atan2(-kappa x, 1 + kappa y)
    Y = (R_T - 1) / kappa = (kappa x^2 + 2 y + kappa y^2) / (R_T + 1)
    R_T = sqrt((kappa x)^2 + (1 + kappa y)^2)

Note:
    The paper's theta_T = arctan((kappa y + 1) / (kappa x)) with principal-value
    arctan is off by pi on the half of the body with x < 0 (for either sign of
    kappa); atan2 is the branch-free form and equals kappa * u_x on the body.

Every function takes points with leading batch dimensions (``u`` or ``v`` of
shape (..., 3), (3,) for one point) and a curvature that is a scalar or broadcasts
against the batch (...). All operations are elementwise on the coordinate arrays
(no per-point 3 x 3 algebra), which is what makes the batched kernels fast.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _config  # noqa: F401  (x64)
from .. import _fastmath as _fm

Array = jax.Array

_EPS = float(jnp.finfo(jnp.float64).eps)
# Below this |t| the Taylor series of atan(t)/t and sin(t)/t are used: the first
# omitted terms are t^10/11 and t^10/10!, far below eps at |t| = 1e-2.
_SERIES = 1e-2
# Below this |kappa| the bend angle uses the series form s atan(t) / t (see unbend).
_KAPPA_SERIES = 0.05


# Traced once per argument signature (jax.jit; see lpjax/collision/_kernels.py).
@jax.jit
def atan_over(t: Array) -> Array:
    """atan(t) / t, smooth at t = 0 (Taylor branch with a double-where guard)."""
    small = jnp.abs(t) < _SERIES
    ts = jnp.where(small, 1.0, t)
    t2 = t * t
    series = 1.0 - t2 / 3.0 + t2**2 / 5.0 - t2**3 / 7.0 + t2**4 / 9.0
    return jnp.where(small, series, jnp.arctan(ts) / ts)


@jax.jit
def sin_over(t: Array) -> Array:
    """sin(t) / t, smooth at t = 0."""
    small = jnp.abs(t) < _SERIES
    ts = jnp.where(small, 1.0, t)
    t2 = t * t
    series = 1.0 - t2 / 6.0 + t2**2 / 120.0 - t2**3 / 5040.0 + t2**4 / 362880.0
    return jnp.where(small, series, jnp.sin(ts) / ts)


def _rows(*rows: list[Array]) -> Array:
    """Stack rows of equally shaped arrays into (..., len(rows), len(row)) matrices."""
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


@jax.jit
def bend(u: Array, kappa: Array) -> Array:
    """B(u): unbent body coordinates -> bent robot-frame point. Smooth in kappa."""
    u = jnp.asarray(u, jnp.float64)
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    th = kappa * ux
    c = jnp.cos(th)
    # -(1/k + u_y) sin(k u_x) = -(1 + k u_y) u_x sinc(k u_x)
    x = -(1.0 + kappa * uy) * ux * sin_over(th)
    # (1/k + u_y) cos(k u_x) - 1/k = u_y cos(k u_x) - (k u_x^2 / 2) sinc(k u_x / 2)^2
    y = uy * c - 0.5 * kappa * ux * ux * sin_over(0.5 * th) ** 2
    return jnp.stack([x, y, uz], axis=-1)


@jax.jit
def bend_jacobian(u: Array, kappa: Array) -> Array:
    """dB/du (..., 3, 3): the corrected paper's Q-bar (eqn QSE3), det = -(1 + kappa u_y).

    Columns are d/du_x (along the centreline) and d/du_y (radial), then z.
    """
    u = jnp.asarray(u, jnp.float64)
    ux, uy = u[..., 0], u[..., 1]
    th = kappa * ux
    c, s = jnp.cos(th), jnp.sin(th)
    r = 1.0 + kappa * uy
    zero = jnp.zeros_like(th)
    one = jnp.ones_like(th)
    return _rows([-r * c, -s, zero], [-r * s, c, zero], [zero, zero, one])


@jax.jit
def _polar_xy(x: Array, y: Array, kappa: Array) -> tuple[Array, Array, Array]:
    """a = 1 + kappa y, b = -kappa x and R_T = sqrt(a^2 + b^2), overflow-free.

    R_T is evaluated as m sqrt((a/m)^2 + (b/m)^2) with m = max(|a|, |b|) held
    constant in the derivative (the expression equals R_T for every m > 0, so its
    derivatives are exact), so it neither overflows for huge |v| nor underflows.
    The centre of curvature (a = b = 0, R_T = 0) lies outside every valid body; it
    is guarded (R_T floored at sqrt(tiny), zero derivative) so that values and
    derivatives stay finite if an iterate lands there.
    """
    a = 1.0 + kappa * y
    b = -kappa * x
    tiny = jnp.finfo(jnp.float64).tiny
    m = jnp.maximum(jnp.abs(a), jnp.abs(b))
    ok = m > tiny
    m_safe = jax.lax.stop_gradient(jnp.where(ok, m, 1.0))
    a_s = jnp.where(ok, a, 1.0) / m_safe
    b_s = jnp.where(ok, b, 0.0) / m_safe
    r = jnp.where(ok, m_safe * jnp.sqrt(a_s * a_s + b_s * b_s), jnp.sqrt(tiny))
    return a, b, jnp.maximum(r, jnp.sqrt(tiny))


def unbend(v: Array, kappa: Array) -> Array:
    """B^{-1}(v) = (Delta_theta / kappa, (R_T - 1) / kappa, z), smooth in kappa.

    Delta_theta / kappa: for |kappa| >= 0.05 (every kappa, when kappa is a batch)
    it is atan2(-kappa x, 1 + kappa y) / kappa, one transcendental per point. For
    smaller |kappa| (a run-time branch on the scalar kappa, so kappa stays traced),
    where 1 + kappa y > 0 and |t| < 1/2, t = -kappa x / (1 + kappa y), it is
    s * atan(t) / t with s = -x / (1 + kappa y), which is exact for every kappa
    including 0 and keeps d/dkappa free of the cancellation of
    (d Delta_theta / dkappa) / kappa - Delta_theta / kappa^2; elsewhere kappa != 0
    necessarily (|kappa x| >= |1 + kappa y| / 2 or kappa y <= -1) and atan2 / kappa is
    used.

    Note:
        The split at |t| = 1/2 (rather than at 1 + kappa y = 0) keeps the automatic
        derivatives accurate: for large |t|, d(s atan(t)/t) is the difference of two
        O(1/t) terms equal to O(1/t^2), which loses all digits as 1 + kappa y -> 0+,
        i.e. where the bend half-angle |kappa u_x| reaches pi / 2 (reachable for the
        paper's bendable robot).

    (R_T - 1) / kappa is evaluated as (kappa x^2 + 2 y + kappa y^2) / (R_T + 1)
    (no cancellation, no 0/0 at kappa = 0) while R_T <= 2, and directly as
    (R_T - 1) / kappa beyond (no cancellation there, R_T - 1 >= R_T / 2, and
    kappa != 0 necessarily); the direct form cannot overflow for huge |v|.
    """
    v = jnp.asarray(v, jnp.float64)
    big_x, big_y = unbend_xy(v[..., 0], v[..., 1], kappa)
    return jnp.stack([big_x, big_y, v[..., 2]], axis=-1)


@jax.jit
def unbend_xy(x: Array, y: Array, kappa: Array) -> tuple[Array, Array]:
    """(X, Y) of :func:`unbend` from the coordinate arrays x, y (structure of arrays:
    any broadcasting shapes, no (..., 3) axis), with the same branches; u_z = z."""
    x = jnp.asarray(x, jnp.float64)
    y = jnp.asarray(y, jnp.float64)
    kappa = jnp.asarray(kappa, jnp.float64)
    bent_enough = jnp.all(jnp.abs(kappa) >= _KAPPA_SERIES)
    return jax.lax.cond(bent_enough, _unbend_atan2, _unbend_series, x, y, kappa)


def _angle_atan2(a, b, r, kappa):
    """Delta_theta / kappa = atan2(b, a) / kappa where kappa != 0 (guarded at R_T = 0)."""
    ok = r > jnp.sqrt(jnp.finfo(jnp.float64).tiny)
    k_safe = jnp.where(kappa == 0, 1.0, kappa)
    return _fm.atan2(jnp.where(ok, b, 0.0), jnp.where(ok, a, -1.0)) / k_safe


def _radial(x, y, a, r, kappa):
    """(R_T - 1) / kappa without cancellation or overflow (see :func:`unbend`)."""
    far = r > 2.0
    # Double-where: each branch gets harmless inputs where it is not taken, so
    # neither its value nor its derivative can overflow or divide by zero.
    k_far = jnp.where(far, kappa, 1.0)
    y_far = (jnp.where(far, r, 2.0) - 1.0) / k_far
    x_n = jnp.where(far, 0.0, x)
    y_n = jnp.where(far, 0.0, y)
    a_n = 1.0 + kappa * y_n
    r_n = jnp.where(far, 1.0, r)
    # kappa x^2 + 2 y + kappa y^2 = (kappa x) x + y (1 + a), each factor bounded here.
    y_near = ((kappa * x_n) * x_n + y_n * (1.0 + a_n)) / (r_n + 1.0)
    return jnp.where(far, y_far, y_near)


def _unbend_atan2(x: Array, y: Array, kappa: Array) -> tuple[Array, Array]:
    a, b, r = _polar_xy(x, y, kappa)
    return _angle_atan2(a, b, r, kappa), _radial(x, y, a, r, kappa)


def _unbend_series(x: Array, y: Array, kappa: Array) -> tuple[Array, Array]:
    a, b, r = _polar_xy(x, y, kappa)
    # series branch: a > 0 and |b| < a / 2 (so |t| < 1/2); double-where guards give
    # each branch harmless inputs where it is not taken (finite values and derivatives)
    series = (a > 0) & (2.0 * jnp.abs(b) < a)
    a_s = jnp.where(series, a, 1.0)
    x_s = jnp.where(series, x, 0.0)
    s = -x_s / a_s
    x_series = s * atan_over(kappa * s)
    # kappa != 0 wherever the atan2 branch is taken; harmless inputs elsewhere
    x_polar = _angle_atan2(
        jnp.where(series, 1.0, a), jnp.where(series, 0.0, b), jnp.where(series, 1.0, r), kappa
    )
    return jnp.where(series, x_series, x_polar), _radial(x, y, a, r, kappa)


def _ratios(v: Array, kappa: Array) -> tuple[Array, Array, Array]:
    """ca = a / R_T, cb = kappa x / R_T (both bounded by 1) and R_T."""
    v = jnp.asarray(v, jnp.float64)
    return ratios_xy(v[..., 0], v[..., 1], kappa)


@jax.jit
def ratios_xy(x: Array, y: Array, kappa: Array) -> tuple[Array, Array, Array]:
    """:func:`_ratios` from the coordinate arrays x, y (structure of arrays)."""
    a, _, r = _polar_xy(x, y, kappa)
    return a / r, kappa * x / r, r


@jax.jit
def unbend_jacobian(v: Array, kappa: Array) -> Array:
    """d(B^{-1})/dv (..., 3, 3) in closed form: the inverse of the bend Jacobian.

        dX/dx = -a / R^2,    dX/dy = kappa x / R^2
        dY/dx = kappa x / R, dY/dy = a / R,         a = 1 + kappa y

    No kappa in any denominator, so it is smooth through kappa = 0 (where it is
    diag(-1, 1, 1)). Evaluated with the bounded ratios a / R and kappa x / R so
    that nothing overflows for huge |v|.
    """
    ca, cb, r = _ratios(v, kappa)
    zero = jnp.zeros_like(ca)
    one = jnp.ones_like(ca)
    return _rows([-ca / r, cb / r, zero], [cb, ca, zero], [zero, zero, one])


@jax.jit
def unbend_jacobian_transpose_apply(v: Array, kappa: Array, g: Array) -> Array:
    """J^T g with J = d(B^{-1})/dv, elementwise (no 3 x 3 matrices formed), (..., 3).

    This is the chain rule grad F(v) = J^T grad N(B^{-1}(v)).
    """
    ca, cb, r = _ratios(v, kappa)
    gx, gy, gz = g[..., 0], g[..., 1], g[..., 2]
    return jnp.stack([-gx * ca / r + gy * cb, gx * cb / r + gy * ca, gz], axis=-1)


@jax.jit
def unbend_hessian(v: Array, kappa: Array) -> Array:
    """Second derivatives d^2(B^{-1})_k / dv_i dv_j, shape (..., 3, 3, 3) [k, i, j].

    X_xx = 2 k^2 x a / R^4, X_xy = k (a^2 - k^2 x^2) / R^4, X_yy = -X_xx
    Y_xx = k a^2 / R^3,     Y_xy = -k^2 x a / R^3,         Y_yy = k^3 x^2 / R^3

    evaluated with the bounded ratios ca = a / R, cb = k x / R (e.g.
    X_xx = 2 k ca cb / R^2) so that nothing overflows for huge |v|.
    """
    ca, cb, r = _ratios(v, kappa)
    k = kappa
    xxx = 2.0 * k * ca * cb / r / r
    xxy = k * (ca * ca - cb * cb) / r / r
    yxx = k * ca * ca / r
    yxy = -k * cb * ca / r
    yyy = k * cb * cb / r
    zero = jnp.zeros_like(ca)
    hx = _rows([xxx, xxy, zero], [xxy, -xxx, zero], [zero, zero, zero])
    hy = _rows([yxx, yxy, zero], [yxy, yyy, zero], [zero, zero, zero])
    hz = jnp.zeros_like(hx)
    return jnp.stack([hx, hy, hz], axis=-3)
