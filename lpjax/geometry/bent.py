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

Every function here is a kernel for one point (shape (3,)) and one scalar kappa;
the shape classes vectorise them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _config  # noqa: F401  (x64)

Array = jax.Array

_EPS = float(jnp.finfo(jnp.float64).eps)
# Below this |t| the Taylor series of atan(t)/t and sin(t)/t are used: the first
# omitted terms are t^10/11 and t^10/10!, far below eps at |t| = 1e-2.
_SERIES = 1e-2


def atan_over(t: Array) -> Array:
    """atan(t) / t, smooth at t = 0 (Taylor branch with a double-where guard)."""
    small = jnp.abs(t) < _SERIES
    ts = jnp.where(small, 1.0, t)
    t2 = t * t
    series = 1.0 - t2 / 3.0 + t2**2 / 5.0 - t2**3 / 7.0 + t2**4 / 9.0
    return jnp.where(small, series, jnp.arctan(ts) / ts)


def sin_over(t: Array) -> Array:
    """sin(t) / t, smooth at t = 0."""
    small = jnp.abs(t) < _SERIES
    ts = jnp.where(small, 1.0, t)
    t2 = t * t
    series = 1.0 - t2 / 6.0 + t2**2 / 120.0 - t2**3 / 5040.0 + t2**4 / 362880.0
    return jnp.where(small, series, jnp.sin(ts) / ts)


def bend(u: Array, kappa: Array) -> Array:
    """B(u): unbent body coordinates -> bent robot-frame point. Smooth in kappa."""
    ux, uy, uz = u[0], u[1], u[2]
    th = kappa * ux
    c = jnp.cos(th)
    # -(1/k + u_y) sin(k u_x) = -(1 + k u_y) u_x sinc(k u_x)
    x = -(1.0 + kappa * uy) * ux * sin_over(th)
    # (1/k + u_y) cos(k u_x) - 1/k = u_y cos(k u_x) - (k u_x^2 / 2) sinc(k u_x / 2)^2
    y = uy * c - 0.5 * kappa * ux * ux * sin_over(0.5 * th) ** 2
    return jnp.stack([x, y, uz])


def bend_jacobian(u: Array, kappa: Array) -> Array:
    """dB/du (3, 3): the corrected paper's Q-bar (eqn QSE3), det = -(1 + kappa u_y).

    Columns are d/du_x (along the centreline) and d/du_y (radial), then z.
    """
    ux, uy = u[0], u[1]
    th = kappa * ux
    c, s = jnp.cos(th), jnp.sin(th)
    r = 1.0 + kappa * uy
    zero = jnp.zeros_like(th)
    one = jnp.ones_like(th)
    return jnp.array(
        [
            [-r * c, -s, zero],
            [-r * s, c, zero],
            [zero, zero, one],
        ]
    )


def _polar(v: Array, kappa: Array) -> tuple[Array, Array, Array, Array]:
    """a = 1 + kappa y, b = -kappa x, R_T^2, and a guarded R_T."""
    x, y = v[0], v[1]
    a = 1.0 + kappa * y
    b = -kappa * x
    r2 = b * b + a * a
    tiny = jnp.finfo(v.dtype).tiny
    # The centre of curvature (R_T = 0) lies outside every valid body; guard it
    # so that values and derivatives stay finite if an iterate lands there.
    r = jnp.sqrt(jnp.maximum(r2, tiny))
    return a, b, r2, r


def unbend(v: Array, kappa: Array) -> Array:
    """B^{-1}(v) = (Delta_theta / kappa, (R_T - 1) / kappa, z), smooth in kappa.

    For 1 + kappa y > 0 (the half plane holding the body) Delta_theta / kappa is
    s * atan(t) / t with s = -x / (1 + kappa y), t = kappa s, which is exact for
    every kappa including 0. Elsewhere kappa != 0 necessarily and atan2 / kappa is
    used directly.
    """
    x, y, z = v[0], v[1], v[2]
    a, b, r2, r = _polar(v, kappa)
    front = a > 0
    a_f = jnp.where(front, a, 1.0)
    s = -x / a_f
    x_front = s * atan_over(kappa * s)
    k_back = jnp.where(front, 1.0, kappa)
    ok = r2 > jnp.finfo(v.dtype).tiny
    b_back = jnp.where(front | ~ok, 0.0, b)
    a_back = jnp.where(front, -1.0, jnp.where(ok, a, -1.0))
    x_back = jnp.arctan2(b_back, a_back) / k_back
    X = jnp.where(front, x_front, x_back)
    Y = (kappa * x * x + 2.0 * y + kappa * y * y) / (r + 1.0)
    return jnp.stack([X, Y, z])


def unbend_jacobian(v: Array, kappa: Array) -> Array:
    """d(B^{-1})/dv (3, 3) in closed form: the inverse of the bend Jacobian.

        dX/dx = -a / R^2,    dX/dy = kappa x / R^2
        dY/dx = kappa x / R, dY/dy = a / R,         a = 1 + kappa y

    No kappa in any denominator, so it is smooth through kappa = 0 (where it is
    diag(-1, 1, 1)).
    """
    x = v[0]
    a, _, _, r = _polar(v, kappa)
    r2 = r * r
    kx = kappa * x
    zero = jnp.zeros_like(a)
    one = jnp.ones_like(a)
    return jnp.array(
        [
            [-a / r2, kx / r2, zero],
            [kx / r, a / r, zero],
            [zero, zero, one],
        ]
    )


def unbend_hessian(v: Array, kappa: Array) -> Array:
    """Second derivatives d^2(B^{-1})_k / dv_i dv_j, shape (3, 3, 3) [k, i, j].

    X_xx = 2 k^2 x a / R^4, X_xy = k (a^2 - k^2 x^2) / R^4, X_yy = -X_xx
    Y_xx = k a^2 / R^3,     Y_xy = -k^2 x a / R^3,         Y_yy = k^3 x^2 / R^3
    """
    x = v[0]
    a, _, _, r = _polar(v, kappa)
    k = kappa
    r3 = r**3
    r4 = r**4
    xxx = 2.0 * k * k * x * a / r4
    xxy = k * (a * a - k * k * x * x) / r4
    yxx = k * a * a / r3
    yxy = -k * k * x * a / r3
    yyy = k**3 * x * x / r3
    zero = jnp.zeros_like(a)
    hx = jnp.array([[xxx, xxy, zero], [xxy, -xxx, zero], [zero, zero, zero]])
    hy = jnp.array([[yxx, yxy, zero], [yxy, yyy, zero], [zero, zero, zero]])
    hz = jnp.zeros((3, 3), dtype=v.dtype)
    return jnp.stack([hx, hy, hz])
