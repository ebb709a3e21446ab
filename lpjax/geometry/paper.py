"""The paper's formulas transcribed literally, kept for fidelity tests and figures.

Do not use these for computation: they carry the defects DESIGN.md lists.

* :func:`theta_literal` is eqn theta_polar with principal-value arctan: off by pi
  on half of the body (DESIGN.md item 1).
* :func:`psi_literal` is Definition 3 (eqn polar_Lp_SE3) with theta_0 =
  sign(kappa) pi/2; its |kappa|-level set degenerates at kappa = 0.
* :func:`bend_literal` is eqn warping_x with alpha = sign(kappa).
* :func:`v_literal` is eqn V_regular: x^(p-1) / sigma^p, which over/underflows at
  large p (DESIGN.md item 5).
* :func:`q_literal` is eqn Q.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .lp import lp_norm

Array = jax.Array


def theta_literal(v: Array, kappa: Array) -> Array:
    """theta_T(v) = arctan((kappa y + 1) / (kappa x)) (eqn theta_polar, literal)."""
    v = jnp.asarray(v, jnp.float64)  # jnp division: x = 0 gives +-inf -> +-pi/2, no warning
    return jnp.arctan((kappa * v[..., 1] + 1.0) / (kappa * v[..., 0]))


def radius_literal(v: Array, kappa: Array) -> Array:
    """R_T(v) = sqrt((kappa x)^2 + (kappa y + 1)^2) (eqn R_polar)."""
    v = jnp.asarray(v, jnp.float64)
    return jnp.sqrt((kappa * v[..., 0]) ** 2 + (kappa * v[..., 1] + 1.0) ** 2)


def psi_literal(v: Array, half_lengths: Array, kappa: Array, p: Array) -> Array:
    """Psi (eqn polar_Lp_SE3) with the literal angle; the body is Psi <= |kappa|."""
    theta0 = jnp.where(kappa >= 0, 1.0, -1.0) * jnp.pi / 2
    nu = jnp.stack(
        [
            radius_literal(v, kappa) - 1.0,
            theta_literal(v, kappa) - theta0,
            jnp.abs(kappa) * v[..., 2],
        ],
        axis=-1,
    )
    s = jnp.asarray(half_lengths)
    return lp_norm(nu, jnp.stack([s[1], s[0], s[2]]), p)


def bend_literal(u: Array, half_lengths: Array, kappa: Array) -> Array:
    """The paper's bend map (eqn warping_x), alpha = sign(kappa), planar (..., 2)."""
    alpha = jnp.where(kappa >= 0, 1.0, -1.0)
    r = 1.0 / jnp.abs(kappa)
    theta_k = 2.0 * half_lengths[0] * jnp.abs(kappa)  # eqn bending_angle
    ang = alpha * jnp.pi / 2 + (theta_k / 2) * (u[..., 0] / half_lengths[0])
    return jnp.stack(
        [(r + u[..., 1]) * jnp.cos(ang), (r + u[..., 1]) * jnp.sin(ang) - alpha * r], axis=-1
    )


def v_literal(v: Array, half_lengths: Array, p: Array) -> Array:
    """V of eqn V_regular, literally: sign(v) |v|^(p-1) / sigma^p (overflows at large p)."""
    v = jnp.asarray(v, jnp.float64)
    s = jnp.broadcast_to(jnp.asarray(half_lengths, jnp.float64), v.shape)  # explicit batch
    return jnp.sign(v) * jnp.abs(v) ** (p - 1.0) / s**p


def q_literal(v: Array, kappa: Array) -> Array:
    """Q of eqn Q with the literal angle: [[cos t, R sin t], [sin t, -R cos t]]."""
    t = theta_literal(v, kappa)
    r = radius_literal(v, kappa)
    c, s = jnp.cos(t), jnp.sin(t)
    return jnp.stack([jnp.stack([c, r * s], -1), jnp.stack([s, -r * c], -1)], -2)
