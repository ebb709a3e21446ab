r"""Fused single-point kernels shared by the constraints and the clearance solver.

The weighted Lp norm, its gradient and Hessian (the formulas of
:mod:`lpjax.geometry.lp`) are evaluated here from one set of logarithms, because
the solver evaluates all three at every Newton iterate of every pair and the
transcendental functions dominate its cost:

.. math::

    r_i = a_i / m,\ a_i = |x_i| / \sigma_i,\ m = \max_i a_i, \qquad
    S = \sum_i e^{p \log r_i}, \qquad N = m\, S^{1/p},

    \log q_i = \log r_i - \tfrac{1}{p}\log S \quad (q_i = a_i / N), \qquad
    G_i = e^{(p-1)\log q_i} = q_i^{p-1}, \qquad H_i = G_i / q_i = q_i^{p-2},

    \nabla N = \operatorname{sign}(x) \odot G / \sigma, \qquad
    \nabla^2 N = \tfrac{p-1}{N}\,(\operatorname{diag}(H / \sigma^2) - \nabla N \nabla N^\top).

Eleven transcendental calls for value, gradient and Hessian (against 20 for three
separate calls). ``r_i`` is floored at ``sqrt(finfo.tiny)`` so that no ``log 0``
or ``0 / 0`` is formed (the "double where" of STYLE.md); the floored terms are
``~1e-154^(p-1)``, negligible for every p > 1, and ``H = G / q = 1`` is the right
limit at p = 2.

Every function takes one point (3,) (or one pose) and is written to be vmapped.

Trace once: the kernels here, and those of the solver, the bend map, the Lp norm,
the fast log / atan2, the rotations and the spline evaluation, are wrapped in
``jax.jit``. Inside a traced program a jitted call is one equation, traced once per
argument signature and batched once per ``vmap`` (JAX caches both), instead of its
few hundred elementwise operations traced, and batched, again at every call site;
XLA inlines the calls before fusing, so the compiled program runs as before. The
bent clearance program traced in 8.3 s before (1.7 s after), its ``jax.jacfwd`` in
about 14 s (6 s): tracing is paid in every process, the persistent compilation
cache does not save it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from .. import _fastmath as _fm
from ..geometry import bent as _bent
from ..geometry.lp import _huge_scale
from ..se3 import quat_to_matrix

Array = jax.Array

# Floor for r_i: sqrt(tiny), not tiny, because XLA on CPU flushes subnormals to 0
# and q_i = r_i * m / N must stay a normal number for the division G / q.
_FLOOR = float(np.sqrt(np.finfo(np.float64).tiny))

unbend = _bent.unbend
bend = _bent.bend
bend_jacobian = _bent.bend_jacobian
unbend_jacobian = _bent.unbend_jacobian
unbend_hessian = _bent.unbend_hessian


# Tiny matrix products written out elementwise: under vmap, ``@`` on (3, 3) blocks
# becomes one batched dot_general per product, which XLA:CPU runs as a loop of tiny
# GEMMs (measured ~20x slower here than the fused elementwise form).
def mv(a: Array, x: Array) -> Array:
    """a @ x for a (n, 3), x (3,)."""
    return a[:, 0] * x[0] + a[:, 1] * x[1] + a[:, 2] * x[2]


def tv(a: Array, x: Array) -> Array:
    """a.T @ x for a (3, n), x (3,)."""
    return a[0] * x[0] + a[1] * x[1] + a[2] * x[2]


def mm(a: Array, b: Array) -> Array:
    """a @ b for a (n, 3), b (3, m)."""
    return a[:, 0:1] * b[0:1, :] + a[:, 1:2] * b[1:2, :] + a[:, 2:3] * b[2:3, :]


def dot(x: Array, y: Array) -> Array:
    """Inner product along the last axis."""
    return jnp.sum(x * y, axis=-1)


@jax.jit
def _logs(x: Array, sigma: Array, p: Array):
    a = jnp.abs(x) / sigma
    m = jnp.max(a)
    safe = m > 0
    # m is held constant in derivatives: m * S(a/m)^(1/p) = N(a) for every m > 0.
    m_s = jax.lax.stop_gradient(jnp.where(safe, m, 1.0))
    c = _huge_scale(m_s)  # 1 / m is a flushed subnormal beyond 2^1022 (see there)
    r = jnp.where(safe, (a * c) / (m_s * c), 0.5)
    la = _fm.log(jnp.maximum(r, _FLOOR))
    ls = _fm.log(jnp.sum(jnp.exp(p * la)))
    return a, m_s, safe, la, ls


@jax.jit
def lp_value(x: Array, sigma: Array, p: Array) -> Array:
    """N(x) = ||x||_(sigma, p); 0 at the origin."""
    _, m_s, safe, _, ls = _logs(x, sigma, p)
    return jnp.where(safe, m_s * jnp.exp(ls / p), 0.0)


@jax.jit
def lp_value_grad(x: Array, sigma: Array, p: Array) -> tuple[Array, Array]:
    """(N, grad N); grad is bounded (|dN/dx_i| <= 1/sigma_i) and 0 at the origin."""
    _, m_s, safe, la, ls = _logs(x, sigma, p)
    n = jnp.where(safe, m_s * jnp.exp(ls / p), 0.0)
    g = jnp.sign(x) / sigma * jnp.exp((p - 1.0) * (la - ls / p))
    return n, jnp.where(safe, g, 0.0)


@jax.jit
def lp_all(x: Array, sigma: Array, p: Array) -> tuple[Array, Array, Array]:
    """(N, grad N, Hessian N) in one pass (module docstring). Hessian 0 at the origin."""
    _, m_s, safe, la, ls = _logs(x, sigma, p)
    c = jnp.exp(-ls / p)  # = m / N
    n = jnp.where(safe, m_s / c, 0.0)
    lq = la - ls / p
    gmag = jnp.exp((p - 1.0) * lq)  # q^(p-1)
    q = jnp.exp(la) * c  # q = a / N >= floor / 3 > 0
    hmag = gmag / q  # q^(p-2)
    g = jnp.sign(x) / sigma * gmag
    n_s = jnp.where(safe, n, 1.0)
    h = (p - 1.0) / n_s * (jnp.diag(hmag / (sigma * sigma)) - jnp.outer(g, g))
    return n, jnp.where(safe, g, 0.0), jnp.where(safe, h, 0.0)


@jax.jit
def bent_value_grad(v: Array, sigma: Array, kappa: Array, p: Array) -> tuple[Array, Array]:
    """(F, grad F) of the bent body: F = N(B^{-1}(v)), grad F = J^T grad N, J = dB^{-1}/dv."""
    u = _bent.unbend(v, kappa)
    n, g = lp_value_grad(u, sigma, p)
    return n, tv(_bent.unbend_jacobian(v, kappa), g)


def relative_frame(pos_r: Array, quat_r: Array, pos_o: Array, quat_o: Array) -> tuple[Array, Array]:
    """(A, b) with w = A v + b the obstacle-frame image of robot-frame v.

    A = R_o^T R_r, b = R_o^T (t_r - t_o). Directions map with A alone.
    """
    r_r = quat_to_matrix(quat_r)
    r_o = quat_to_matrix(quat_o)
    return mm(r_o.T, r_r), tv(r_o, pos_r - pos_o)
