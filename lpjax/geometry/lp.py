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

Evaluation (one pass for value and gradient). With r_i = a_i / m in [0, 1] and
S = sum_i r_i^p in [1, n]:

    N = m S^(1/p),      (a_i / N)^(p-1) = r_i^(p-1) * S^(1/p) / S,

so a point costs one log and one exp per coordinate (r_i^(p-1) = exp((p-1) log r_i),
r_i^p = r_i^(p-1) r_i) and one log and one exp for S^(1/p), all shared between the
value and the gradient (:func:`lp_norm_and_grad`). The logs are
:func:`lpjax._fastmath.log` (vectorised; XLA:CPU's float64 log is a scalar libm
call, 1.7x slower on 3e6 numbers; the fast log made the level + gradient at
p = 200.5 1.1-1.3x faster, benchmarks/geometry.py on an idle machine). For a scalar
integer exponent (the paper's even p) r_i^(p-1) is formed by repeated squaring
instead (ten multiplications, no log or exp; still faster than the general path
with the fast log); the test for an integer exponent is a run-time branch per power,
and one around the whole kernel in the kernels of the shape methods' large batches
(:func:`_by_exponent`, ``norm_hoisted`` and its siblings). Zero
coordinates are guarded with a double where (no log 0 is formed), and the powers
carry a custom JVP written with powers (d r^e = e r^(e-1) dr + r^e log r de), so
derivatives in x, sigma and p are exact, finite and well scaled to every order.
One exception: under forward-over-reverse (``jax.hessian``) through a ``lax.scan`` /
``lax.map``, jax drops the custom rules (:func:`lpjax._fastmath.log`) and
differentiates the implementations; they give the same derivatives in x and sigma,
and in p for a non-integer p, but the repeated squarings of an integer p carry no
derivative in p, so the p row of such a Hessian is wrong (use
``jax.jacfwd(jax.jacfwd(f))`` there; tests/test_shapes.py pins this).

Inputs broadcast explicitly: ``x`` (..., n), ``sigma`` (..., n), ``p`` (...), so the
functions are safe under ``jax_numpy_rank_promotion="raise"``. The n coordinates are
handled as n separate arrays (structure of arrays), which XLA vectorises far
better than reductions over a minor axis of length 3.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .. import _config  # noqa: F401  (x64)
from .. import _fastmath as _fm
from .._batch import broadcast_batch

Array = jax.Array


# Powers with a custom JVP, d r^e = e r^(e-1) dr + r^e log r de, written with powers
# (never e / r): derivatives of every order stay as well scaled as the values, e.g.
# near the origin, where r = a / m is differentiated with tangents ~ 1 / |x|.
Arrays = tuple[Array, ...]


# Traced once per argument signature (jax.jit; see lpjax/collision/_kernels.py).
@jax.jit
def _power1(r: Array, e: Array) -> Array:
    """r^e = exp(e log r) for r >= 0, with the limits at r = 0 (0, 1 or inf)."""
    pos = r > 0
    power = jnp.exp(e * _fm.log(jnp.where(pos, r, 1.0)))
    return jnp.where(pos, power, jnp.where(e > 0, 0.0, jnp.where(e == 0, 1.0, jnp.inf)))


@jax.jit
def _log_r(r: Array) -> Array:
    """log r where r > 0, and 0 at r = 0 (where r^e log r -> 0 multiplies it)."""
    pos = r > 0
    return jnp.where(pos, _fm.log(jnp.where(pos, r, 1.0)), 0.0)


# Integer exponents below 2^_INT_BITS (the paper's even p, and p - 1, p - 2 for them)
# take repeated squaring: _INT_BITS multiplications per coordinate instead of a
# log and an exp. Relative error <= ~e * 2^-53 (the squarings double it), the same
# order as exp(e log r) at these e; r <= 1 here, so nothing overflows.
_INT_BITS = 10


@jax.jit
def _power_int(rs: Arrays, e: Array) -> Arrays:
    k = e.astype(jnp.int32)
    out = []
    for r in rs:
        res = jnp.ones_like(r)
        b = r
        for bit in range(_INT_BITS):
            res = res * jnp.where((k >> bit) & 1 == 1, b, 1.0)
            if bit + 1 < _INT_BITS:
                b = b * b
        out.append(res)
    return tuple(out)


@jax.jit
def _power_general(rs: Arrays, e: Array) -> Arrays:
    return tuple(_power1(r, e) for r in rs)


# The power formula of a kernel: repeated squaring ("int"), exp(e log r) ("general"),
# or None: chosen at run time by a branch on the scalar exponent. XLA writes the
# operands and results of a branch to memory instead of fusing them with their
# neighbours (here the r_i and r_i^(p-1), six arrays the size of the batch), so the
# kernels of large batches branch once, around the whole kernel (:func:`_by_exponent`),
# and pass the choice down.
def _int_exponent(e: Array) -> Array:
    """True where repeated squaring computes r^e: e an integer in [0, 2^_INT_BITS)."""
    return (e == jnp.round(e)) & (e >= 0) & (e < 2.0**_INT_BITS)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _pow(rs: Arrays, e: Array, mode: str | None = None) -> Arrays:
    """r^e for each 0 <= r <= 1 in ``rs`` (the n coordinates); e traced.

    ``mode`` "int" requires e to be an integer in [0, 2^_INT_BITS) (every exponent
    the derivatives form from it is then one too: they decrease to 0).
    """
    e = jnp.asarray(e, jnp.float64)
    if e.ndim or mode == "general":  # a batch of exponents, or known non-integer
        return _power_general(rs, e)
    if mode == "int":
        return _power_int(rs, e)
    return jax.lax.cond(_int_exponent(e), _power_int, _power_general, rs, e)


def _dpow_dr(rs: Arrays, e: Array, mode: str | None) -> Arrays:
    """e r^(e-1) for each r, exactly 0 for e = 0 (no 0 * inf at r = 0)."""
    lower = _pow(rs, jnp.where(e == 0, 1.0, e) - 1.0, mode)
    return tuple(jnp.where(e == 0, 0.0, e * y) for y in lower)


@_pow.defjvp
def _pow_jvp(mode, primals, tangents):
    rs, e = primals
    drs, de = tangents
    ys = _pow(rs, e, mode)
    slopes = _dpow_dr(rs, e, mode)
    dys = tuple(
        k * dr + y * _log_r(r) * de for r, y, k, dr in zip(rs, ys, slopes, drs, strict=True)
    )
    return ys, dys


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _powers(rs: Arrays, p: Array, mode: str | None = None) -> tuple[Arrays, Arrays]:
    """(r^p, r^(p-1)) for each r >= 0: one log and one exp each (r^p = r^(p-1) r).

    ``mode`` is the power formula of r^(p-1) (see :func:`_pow`)."""
    rpm1 = _pow(rs, p - 1.0, mode)
    return tuple(t * r for t, r in zip(rpm1, rs, strict=True)), rpm1


@_powers.defjvp
def _powers_jvp(mode, primals, tangents):
    # Differentiate each power on its own: the product rule on r^(p-1) r would form
    # (p-1) r^(p-2) * r = inf * 0 at r = 0 for p < 2, where d(r^p) = p r^(p-1) dr is 0.
    rs, p = primals
    drs, dp = tangents
    rp, rpm1 = _powers(rs, p, mode)
    slopes = _dpow_dr(rs, p - 1.0, mode)
    d_rp, d_rpm1 = [], []
    for r, dr, y, t, k in zip(rs, drs, rp, rpm1, slopes, strict=True):
        lr = _log_r(r)
        d_rp.append(p * t * dr + y * lr * dp)
        d_rpm1.append(k * dr + t * lr * dp)
    return (rp, rpm1), (tuple(d_rp), tuple(d_rpm1))


def _by_exponent(kernel, p: Array, *args):
    """``kernel(*args, mode=...)`` with the power formula chosen once for the kernel.

    A scalar p gets one run-time branch around the whole kernel, so no branch
    inside it splits its fusions; a batch of exponents takes exp(e log r). Under
    ``vmap`` over exponents the branch becomes a select of both (correct, and the
    price of batching a branch).
    """
    p = jnp.asarray(p, jnp.float64)
    if p.ndim:
        return kernel(*args, mode="general")
    return jax.lax.cond(
        _int_exponent(p - 1.0),
        functools.partial(kernel, mode="int"),
        functools.partial(kernel, mode="general"),
        *args,
    )


def _huge_scale(d: Array) -> Array:
    """2^-64 where d > 2^1000, else 1: the exact factor that keeps 1 / d normal.

    XLA:CPU divides a vector by d as a product with 1 / d, and 1 / d is subnormal,
    flushed to 0, for d > 2^1022: at |x_i| / sigma_i ~ 1e308 every r_i = a_i / m
    came out 0 and N(x) = 0, a point far outside reported at the centre. Dividing
    a_i c by m c instead is exact (c a power of two) and 1 / (m c) is normal.
    """
    return jnp.where(d > 2.0**1000, 2.0**-64, 1.0)


@functools.partial(jax.jit, static_argnames=("mode",))
def _parts(x: Array, sigma: Array, p: Array, mode: str | None = None):
    """Shared intermediates of N and dN/dx, coordinates as a list of arrays."""
    x = jnp.asarray(x, jnp.float64)
    sigma = jnp.asarray(sigma, jnp.float64)
    p = jnp.asarray(p, jnp.float64)
    if p.ndim:  # a batch of exponents; a scalar p stays scalar (nothing to broadcast)
        x, sigma, p = broadcast_batch([x, sigma, p], [1, 1, 0])
    else:
        x, sigma = broadcast_batch([x, sigma], [1, 1])
    n = x.shape[-1]
    xs = [x[..., i] for i in range(n)]
    ss = [sigma[..., i] for i in range(n)]
    a = [jnp.abs(xi) / si for xi, si in zip(xs, ss, strict=True)]
    m = a[0]
    for ai in a[1:]:
        m = jnp.maximum(m, ai)
    safe = m > 0
    # Double-where guard: at the origin use r_i = 1 (S = n), so no 0/0 or log 0 is
    # formed. m is held constant in the derivative: m S(a/m)^(1/p) equals N(a) for
    # every m > 0, so all derivatives are exact and we never differentiate max.
    # An infinite coordinate has r_i = 1 (not inf / inf): N = m q = inf, the gradient
    # its limit along the infinite coordinates (finite ones have r_i = 0).
    m_safe = jax.lax.stop_gradient(jnp.where(safe, m, 1.0))
    c = _huge_scale(m_safe)
    mc = m_safe * c
    r = [jnp.where(safe & (ai != jnp.inf), (ai * c) / mc, 1.0) for ai in a]
    rp, rpm1 = _powers(tuple(r), p, mode)  # r_i^p, r_i^(p-1)
    big_s = rp[0]
    for rpi in rp[1:]:
        big_s = big_s + rpi
    q = jnp.exp(_fm.log(big_s) / p)  # S^(1/p) = N / m, in [1, n^(1/p)]
    nan = jnp.isnan(m)
    return xs, ss, m_safe, safe, nan, rp, rpm1, big_s, q


def _value(m_safe, safe, nan, q):
    # m is 0 (origin) or NaN (NaN input) when not safe: return 0 at the origin but
    # let NaN propagate, so a NaN point is never reported as lying on the body.
    return jnp.where(safe, m_safe * q, jnp.where(nan, jnp.nan, 0.0))


def _gradient(xs, ss, safe, nan, rpm1, big_s, q):
    c = q / big_s  # (m / N)^(p-1) = S^(1/p) / S
    fill = jnp.where(nan, jnp.nan, 0.0)
    g = [
        jnp.where(safe, jnp.sign(xi) / si * ti * c, fill)
        for xi, si, ti in zip(xs, ss, rpm1, strict=True)
    ]
    return jnp.stack(g, axis=-1)


def _primal_hoisted(kernel):
    """``kernel`` (x, sigma, p, mode) as f(x, sigma, p) whose value takes the power
    formula once around the whole kernel (:func:`_by_exponent`) and whose
    derivatives are those of ``kernel`` with the per-power branch (mode None).

    Differentiating the hoisted branch would put the whole kernel's derivative
    into both branches: compiling ``jax.hessian`` of a level took 2-4x as long.
    """

    @jax.custom_jvp
    def f(x, sigma, p):
        return _by_exponent(kernel, p, x, sigma, p)

    @f.defjvp
    def f_jvp(primals, tangents):
        return jax.jvp(functools.partial(kernel, mode=None), primals, tangents)

    def call(x, sigma, p):
        as64 = functools.partial(jnp.asarray, dtype=jnp.float64)
        return f(as64(x), as64(sigma), as64(p))

    return call


def _norm_kernel(x, sigma, p, mode=None):
    _, _, m_safe, safe, nan, _, _, _, q = _parts(x, sigma, p, mode)
    return _value(m_safe, safe, nan, q)


def _grad_kernel(x, sigma, p, mode=None):
    xs, ss, _, safe, nan, _, rpm1, big_s, q = _parts(x, sigma, p, mode)
    return _gradient(xs, ss, safe, nan, rpm1, big_s, q)


def _norm_and_grad_kernel(x, sigma, p, mode=None):
    xs, ss, m_safe, safe, nan, _, rpm1, big_s, q = _parts(x, sigma, p, mode)
    return _value(m_safe, safe, nan, q), _gradient(xs, ss, safe, nan, rpm1, big_s, q)


# The kernels of the shape methods' large batches (lpjax._batch.pointwise_in_blocks):
# the power branch taken once per block. Small batches and direct calls keep the
# per-power branch, whose programs compile faster (two whole-kernel branches made the
# geometry tests' compilation 15-25 % slower).
norm_hoisted = _primal_hoisted(_norm_kernel)
grad_hoisted = _primal_hoisted(_grad_kernel)
norm_and_grad_hoisted = _primal_hoisted(_norm_and_grad_kernel)


def lp_norm(x: Array, sigma: Array, p: Array | float) -> Array:
    """Weighted Lp norm along the last axis, overflow-free for any p >= 1.

    Args:
        x: points, shape (..., n).
        sigma: positive weights (half-lengths), shape (..., n).
        p: exponent >= 1, shape (...) (usually a scalar).

    Returns:
        N(x), shape (...). Exactly 0 at the origin, with gradient 0 there; inf
        where a coordinate is infinite (the gradient there is its limit along the
        infinite coordinates, the Hessian 0); NaN where a coordinate is NaN.
    """
    return _norm_kernel(x, sigma, p)


def lp_norm_grad(x: Array, sigma: Array, p: Array | float) -> Array:
    """Closed-form gradient dN/dx, shape (..., n); bounded, and 0 at the origin.

    dN/dx_i = sign(x_i) / sigma_i * (a_i / N)^(p-1), with a_i = |x_i| / sigma_i.
    """
    return _grad_kernel(x, sigma, p)


def lp_norm_and_grad(x: Array, sigma: Array, p: Array | float) -> tuple[Array, Array]:
    """(N(x), dN/dx) in one pass: the shared powers are computed once."""
    return _norm_and_grad_kernel(x, sigma, p)


def lp_norm_hess(x: Array, sigma: Array, p: Array | float) -> Array:
    """Closed-form Hessian d^2N/dx^2, shape (..., n, n).

        H_ij = (p - 1) / N * (delta_ij (a_i / N)^(p-2) / sigma_i^2 - g_i g_j)

    with g = dN/dx; the diagonal is evaluated as
    (p - 1) / N (a_i / N)^(p-2) / sigma_i^2 sum_{j != i} (a_j / N)^p, free of the
    cancellation of the difference. N is positively homogeneous of degree 1, so H x = 0. For
    1 <= p < 2 the diagonal term is unbounded where a coordinate vanishes (the
    norm is not twice differentiable there); for p >= 2 it is finite everywhere
    except at the origin, where we return 0.
    """
    xs, ss, m_safe, safe, nan, rp, rpm1, big_s, q = _parts(x, sigma, p)
    n = _value(m_safe, safe, nan, q)
    g = _gradient(xs, ss, safe, nan, rpm1, big_s, q)
    p = broadcast_batch([jnp.asarray(p, jnp.float64), n], [0, 0])[0]
    n_safe = jnp.where(safe, n, 1.0)
    # Diagonal without cancellation: with t_i = a_i / N, sum_j t_j^p = 1, so
    # t_i^(p-2) / sigma_i^2 - g_i^2 = t_i^(p-2) / sigma_i^2 * sum_{j != i} t_j^p
    # (the plain difference loses every digit in the dominant coordinate).
    # t_i = 0 gives t_i^(p-2) = 0 (p > 2), 1 (p = 2) or inf (p < 2); t_j^p = r_j^p / S.
    w = [rpi / big_s for rpi in rp]
    cn = _huge_scale(n_safe)
    t = [(jnp.abs(xi) / si * cn) / (n_safe * cn) for xi, si in zip(xs, ss, strict=True)]
    k = len(xs)
    tpm2 = _pow(tuple(t), p - 2.0)
    diag = [tpm2[i] / ss[i] ** 2 * sum(w[j] for j in range(k) if j != i) for i in range(k)]
    outer = -g[..., :, None] * g[..., None, :]
    eye = jnp.broadcast_to(jnp.eye(k, dtype=bool), outer.shape)
    bracket = jnp.where(
        eye, jnp.broadcast_to(jnp.stack(diag, -1)[..., :, None], outer.shape), outer
    )
    # Divide last: for tiny N (e.g. 1e-307) (p - 1) / N overflows, and inf times an
    # exact 0 of the bracket would give NaN where the true entry is finite (or 0).
    h = ((p - 1.0)[..., None, None] * bracket) / n_safe[..., None, None]
    # p = 1 on a coordinate plane: unbounded like every p < 2 there, not 0 * inf = NaN.
    h = jnp.where(bracket == jnp.inf, jnp.inf, h)
    fill = jnp.where(nan, jnp.nan, 0.0)[..., None, None]
    # At infinity (N = inf) H = 0, the limit of H ~ 1 / N (the formula gives inf / inf).
    return jnp.where((safe & (n != jnp.inf))[..., None, None], h, fill)
