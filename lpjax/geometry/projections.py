"""The paper's analytic objects W, V, Q-bar, U and the projections P (section VI).

All are evaluated in the normalised, bounded form (gradients of the norm, not of
norm^p; DESIGN.md item 5). On the surface they coincide with the paper's up to
a positive scale, so every identity of Theorems 2-3 / Propositions 3-4 holds:

* W (eqn W_regular): gradient of the obstacle norm at the obstacle-frame point w.
* V (eqn V_regular): gradient of the robot norm at v; v^T V = 1 on the surface.
* V for the polar case (eqn VSE3): gradient of N at the unbent coordinates
  nu = B^{-1}(v) = (X, Y, z); nu^T V = 1 on the surface (eqn equality_psi).
* Q-bar (eqns QSE3, Q): dB/du, the Jacobian of the bend map, so that
  Q-bar^{-1} = dB^{-1}/dv and U = V^T Q-bar^{-1} (eqn V_polar) is grad F.
* P_regular = I - V v^T (eqn P_regular) and
  P_bent = I - Q-bar^{-T} V nu^T Q-bar^T (eqn P_bent): idempotent, trace 2,
  null vector the outward surface normal (Prop. 3, Cor. 1).

Note:
    Ordering and sign. The paper orders the polar coordinates (radial, angular,
    z) and writes Q = [[cos t, R sin t], [sin t, -R cos t]]; with its own angle
    t = theta_T that matrix is the Jacobian with respect to (R, -theta), so its
    Q^{-T} V is not normal to the surface (the angular component has the wrong
    sign). We use the Jacobian of the bend map itself, ordered (along the
    centreline, radial, z), which makes Q-bar^{-T} V exactly grad F. The paper's
    1/|kappa|^p factor is absorbed by the normalisation nu = B^{-1}(v).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _validate as V_
from .._batch import broadcast_batch
from .lp import lp_norm_grad
from .shapes import BentCuboid, Cuboid, Shape

Array = jax.Array


def _outer_sub(a: Array, b: Array) -> Array:
    a, b = broadcast_batch([a, b], [1, 1])
    eye = jnp.broadcast_to(jnp.eye(3), a.shape[:-1] + (3, 3))
    return eye - a[..., :, None] * b[..., None, :]


def W(obstacle: Shape, w: Array) -> Array:
    """Gradient of the obstacle body function at obstacle-frame points w, (..., 3)."""
    return obstacle.grad(w)


def V_regular(robot: Cuboid, v: Array) -> Array:
    """V at robot-frame points v of a regular robot (eqn V_regular, normalised)."""
    return robot.grad(v)


def V_polar(robot: BentCuboid, v: Array) -> Array:
    """V for the polar case: grad N at nu = B^{-1}(v), ordered (X, Y, z), (..., 3)."""
    nu = robot.unbend(v)
    return lp_norm_grad(nu, robot.half_lengths, robot.p)


def Q_bar(robot: BentCuboid, v: Array) -> Array:
    """Q-bar at robot-frame points v: dB/du evaluated at u = B^{-1}(v), (..., 3, 3)."""
    return robot.bend_jacobian(robot.unbend(v))


def U(robot: BentCuboid, v: Array) -> Array:
    """U = V^T Q-bar^{-1} (eqn V_polar) = grad F(v), (..., 3)."""
    vp = V_polar(robot, v)
    j = robot.unbend_jacobian(v)
    return jnp.einsum("...k,...ki->...i", vp, j)


def P_regular(robot: Cuboid, v: Array) -> Array:
    """P = I - V v^T (eqn P_regular), (..., 3, 3)."""
    V_.check_last_dim("v", v, 3)
    return _outer_sub(V_regular(robot, v), jnp.asarray(v, jnp.float64))


def P_bent(robot: BentCuboid, v: Array) -> Array:
    """P = I - Q-bar^{-T} V nu^T Q-bar^T (eqn P_bent, normalised), (..., 3, 3)."""
    V_.check_last_dim("v", v, 3)
    nu = robot.unbend(v)
    q = robot.bend_jacobian(nu)
    normal = U(robot, v)  # = Q-bar^{-T} V
    row = jnp.einsum("...k,...ik->...i", nu, q)  # nu^T Q-bar^T
    return _outer_sub(normal, row)
