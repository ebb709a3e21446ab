"""Weighted Lp norm (paper Definition 1), scaled for any real p >= 1.

    N(x) = ||x||_(sigma, p) = (sum_i (|x_i| / sigma_i)^p)^(1/p)

Note:
    The paper writes the gradient of N^p (its W and V, eqns W_regular and
    V_regular: x_i^(p-1) / sigma_i^p). For p = 200 that under/overflows almost
    everywhere in float64 and is badly scaled for a solver (DESIGN.md item 5).
    We evaluate N as m * (sum_i (a_i / m)^p)^(1/p) with a_i = |x_i| / sigma_i and
    m = max_i a_i, and use the gradient of N itself,

        dN/dx_i = sign(x_i) / sigma_i * (a_i / N)^(p-1),

    which is bounded (each factor a_i / N <= 1). On the unit surface N = 1 the two
    agree, so every identity of the paper that holds on the surface still holds.
    Using |x_i| makes every real p >= 1 valid (the paper's even p are a special
    case).

Each function is written for one point and vectorised with ``jnp.vectorize``:
``x`` (..., n), ``sigma`` (..., n) and ``p`` (...) broadcast against each other
explicitly, so the functions are safe under ``jax_numpy_rank_promotion="raise"``.
``p`` is traced: changing it does not recompile.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _config  # noqa: F401  (x64)
from .._batch import vectorize

Array = jax.Array


def _norm1(x: Array, sigma: Array, p: Array) -> Array:
    a = jnp.abs(x) / sigma
    m = jnp.max(a)
    safe = m > 0
    # Double-where guard: at the origin use a harmless scale so no 0/0 is formed.
    # m is held constant in the derivative: m * S(a/m)^(1/p) equals N(a) for every
    # m > 0, so all derivatives are exact and we never differentiate through max.
    m_safe = jax.lax.stop_gradient(jnp.where(safe, m, 1.0))
    r = jnp.where(safe, a / m_safe, 0.5)
    n = m_safe * jnp.sum(r**p) ** (1.0 / p)
    return jnp.where(safe, n, 0.0)


def _grad1(x: Array, sigma: Array, p: Array) -> Array:
    a = jnp.abs(x) / sigma
    n = _norm1(x, sigma, p)
    safe = n > 0
    n_safe = jnp.where(safe, n, 1.0)
    g = jnp.sign(x) / sigma * (a / n_safe) ** (p - 1.0)
    return jnp.where(safe, g, 0.0)


def _hess1(x: Array, sigma: Array, p: Array) -> Array:
    a = jnp.abs(x) / sigma
    n = _norm1(x, sigma, p)
    safe = n > 0
    n_safe = jnp.where(safe, n, 1.0)
    g = _grad1(x, sigma, p)
    diag = (a / n_safe) ** (p - 2.0) / sigma**2
    h = (p - 1.0) / n_safe * (jnp.diag(diag) - jnp.outer(g, g))
    return jnp.where(safe, h, 0.0)


def _vectorised(kernel, signature):
    vk = vectorize(kernel, signature)

    def f(x, sigma, p):
        x = jnp.asarray(x, dtype=jnp.float64)
        return vk(x, jnp.asarray(sigma, dtype=x.dtype), jnp.asarray(p, dtype=x.dtype))

    return f


_norm_v = _vectorised(_norm1, "(n),(n),()->()")
_grad_v = _vectorised(_grad1, "(n),(n),()->(n)")
_hess_v = _vectorised(_hess1, "(n),(n),()->(n,n)")


def lp_norm(x: Array, sigma: Array, p: Array | float) -> Array:
    """Weighted Lp norm along the last axis, overflow-free for any p >= 1.

    Args:
        x: points, shape (..., n).
        sigma: positive weights (half-lengths), shape (..., n).
        p: exponent >= 1, shape (...) (usually a scalar).

    Returns:
        N(x), shape (...). Exactly 0 at the origin, with gradient 0 there.
    """
    return _norm_v(x, sigma, p)


def lp_norm_grad(x: Array, sigma: Array, p: Array | float) -> Array:
    """Closed-form gradient dN/dx, shape (..., n); bounded, and 0 at the origin.

    dN/dx_i = sign(x_i) / sigma_i * (a_i / N)^(p-1), with a_i = |x_i| / sigma_i.
    """
    return _grad_v(x, sigma, p)


def lp_norm_hess(x: Array, sigma: Array, p: Array | float) -> Array:
    """Closed-form Hessian d^2N/dx^2, shape (..., n, n).

        H_ij = (p - 1) / N * (delta_ij (a_i / N)^(p-2) / sigma_i^2 - g_i g_j)

    with g = dN/dx. N is positively homogeneous of degree 1, so H x = 0. For
    1 <= p < 2 the diagonal term is unbounded where a coordinate vanishes (the
    norm is not twice differentiable there); for p >= 2 it is finite everywhere
    except at the origin, where we return 0.
    """
    return _hess_v(x, sigma, p)
