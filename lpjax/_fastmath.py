"""Vectorisable float64 ``log`` and ``atan2`` for the geometry kernels.

XLA:CPU lowers float64 ``exp`` to a vectorised polynomial but ``log`` and ``atan2``
(and ``sin`` / ``cos``) to scalar libm calls, one element at a time: in the
level + gradient kernel of a bent cuboid, libm's ``atan2`` and ``log`` took a fifth
of the run time (``perf record``, 2026-12-14), and ``jnp.log`` of 3e6 numbers took
4x as long as ``jnp.exp``. The two functions here are written in elementwise
arithmetic and bit operations only, so XLA fuses and vectorises them with their
neighbours.

Both are accurate to a few units in the last place over the whole float64 range
(tests/test_fastmath.py measures the error against numpy on 10^6+ arguments,
subnormals and special values included), handle 0, negative numbers, inf and NaN
like ``jnp.log`` / ``jnp.arctan2``, and carry custom JVPs with the exact
derivatives (``dx / x``; ``(x dy - y dx) / (x^2 + y^2)``), so autodiff of every
order works as it does for the jnp functions. Their implementations also
differentiate correctly without those rules, which jax sometimes drops
(:func:`log`).

Method:
    ``log``: x = 2^e m with m in [sqrt(1/2), sqrt(2)), taken from the bits
    (subnormals are scaled by 2^54 through an exact integer-to-float conversion,
    since XLA:CPU flushes subnormal arithmetic to zero); then
    log m = 2 atanh(s), s = f / (2 + f), f = m - 1, summed as
    f - f^2/2 + s (f^2/2 + R(s^2)) with the atanh series R to degree 23 in s
    (|s| <= 0.172: the first omitted term is below 2^-60 of the result), and
    e ln 2 added in two parts (ln 2 = hi + lo, hi with a short mantissa).

    ``atan2``: t = min(|x|, |y|) / max(|x|, |y|) in [0, 1]; t > tan(pi/8) is
    reduced by atan t = pi/4 + atan((t - 1) / (t + 1)), then one half-angle step
    atan t = 2 atan(t / (1 + sqrt(1 + t^2))) leaves |t| <= tan(pi/16) ~ 0.199,
    where the Taylor series to degree 25 is below 2^-60 relative; the octant and
    quadrant are restored by reflections with pi / 2 and pi split in two parts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _config  # noqa: F401  (x64)

Array = jax.Array

# ln 2 = _LN2_HI + _LN2_LO with _LN2_HI having its low 32 mantissa bits zero, so
# e * _LN2_HI is exact for every exponent |e| < 2^11.
_LN2_HI = float(np.frombuffer(np.array([np.log(2.0)]).view(np.uint64) & ~np.uint64(2**32 - 1),
                              dtype=np.float64)[0])  # fmt: skip
_LN2_LO = float(np.float64(np.log(np.longdouble(2)) - np.longdouble(_LN2_HI)))
_SQRT2 = float(np.sqrt(2.0))
# 2 atanh(s) = 2 s + sum_{k>=1} 2 s^(2k+1) / (2k+1): coefficients of s^2, s^4, ...
_ATANH = tuple(2.0 / (2 * k + 1) for k in range(1, 12))
# atan(s) = s + sum_{k>=1} (-1)^k s^(2k+1) / (2k+1)
_ATAN = tuple((-1.0) ** k / (2 * k + 1) for k in range(1, 13))
_TAN_PI_8 = float(np.sqrt(2.0) - 1.0)
_PI = float(np.pi)
_PI_LO = 1.2246467991473532e-16  # pi - float64(pi)
_PI_2, _PI_2_LO = 0.5 * _PI, 0.5 * _PI_LO
_PI_4, _PI_4_LO = 0.25 * _PI, 0.25 * _PI_LO


def _horner(z: Array, coefs: tuple[float, ...]) -> Array:
    """sum_k coefs[k] z^(k+1)."""
    acc = jnp.full_like(z, coefs[-1])
    for c in coefs[-2::-1]:
        acc = acc * z + c
    return acc * z


_TWO52 = 4503599627370496.0  # 2^52
_INT64_MIN = -0x8000000000000000  # the bits of -0.0
_TWO52_BITS = 0x4330000000000000  # the bits of 2^52: OR-ing an integer k < 2^52 in gives 2^52 + k


def _small_int_to_float(k: Array) -> Array:
    """Exact int64 -> float64 for 0 <= k < 2^52 without a conversion instruction
    (the vector form of which AVX2 lacks): bits(2^52) | k is the double 2^52 + k."""
    return jax.lax.bitcast_convert_type(k | _TWO52_BITS, jnp.float64) - _TWO52


# Traced once per argument signature (jax.jit; see lpjax/collision/_kernels.py).
@jax.jit
def _log_impl(x: Array) -> Array:
    # Classify by the bits alone: XLA:CPU flushes subnormal operands of float
    # arithmetic and comparisons to zero, so x > 0 is False for a subnormal x.
    bits = jax.lax.bitcast_convert_type(x, jnp.int64)
    sub = (bits > 0) & (bits < 0x0010000000000000)  # positive subnormal
    # A subnormal's bits are its mantissa as an integer, x = bits * 2^-1074: as a
    # float (exact, normal) it has the same mantissa digits and exponent e + 1074.
    bits_n = jnp.where(
        sub, jax.lax.bitcast_convert_type(_small_int_to_float(bits), jnp.int64), bits
    )
    field = (bits_n >> 52) & 0x7FF
    m = jax.lax.bitcast_convert_type(
        (bits_n & 0x000FFFFFFFFFFFFF) | 0x3FF0000000000000, jnp.float64
    )  # [1, 2)
    # m = x 2^-e exactly, but from the bits, so it carries no derivative. Add one that
    # is zero in value (x - x = 0 for every finite x; the rest is overwritten below):
    # slope 2^-e (0 for subnormals and x >= 2^1023, where 1/x is not a normal
    # number), so that differentiating this implementation itself gives d log = dx / x
    # to rounding, at every order (why: the docstring of :func:`log`).
    scale = jax.lax.bitcast_convert_type((2046 - field) << 52, jnp.float64)  # field <= 2046
    m = m + (x - jax.lax.stop_gradient(x)) * jax.lax.stop_gradient(jnp.where(sub, 0.0, scale))
    big = m > _SQRT2
    m = jnp.where(big, 0.5 * m, m)
    ef = _small_int_to_float(field) - jnp.where(sub, 1023.0 + 1074.0, 1023.0)
    ef = ef + jnp.where(big, 1.0, 0.0)
    f = m - 1.0
    s = f / (2.0 + f)
    hf = 0.5 * f * f
    log_m = f - (hf - s * (hf + _horner(s * s, _ATANH)))
    out = ef * _LN2_HI + (log_m + ef * _LN2_LO)
    inf = jnp.float64(jnp.inf)
    special = jnp.where(bits == 0x7FF0000000000000, inf, jnp.nan)
    out = jnp.where(bits >= 0x7FF0000000000000, special, out)  # +inf, NaN
    out = jnp.where(bits < 0, jnp.nan, out)  # negative (or a NaN with the sign bit)
    # +-0, and not a subnormal of either sign: with the float arithmetic on x above,
    # the plain test (bits & 0x7FF...F) == 0 came out true for subnormal x as compiled
    # (as if x were 0, which is what XLA:CPU's denormals-are-zero arithmetic sees);
    # the subnormal ranges, tested on the integers, keep them apart.
    sub_neg = (bits > _INT64_MIN) & (bits < _INT64_MIN + 0x0010000000000000)
    zero = (bits_n & 0x7FFFFFFFFFFFFFFF == 0) & ~sub & ~sub_neg
    return jnp.where(zero, -inf, out)


@jax.custom_jvp
def log(x: Array) -> Array:
    """Natural logarithm, float64, vectorisable; the same special values as jnp.log.

    The custom JVP gives ``dx / x``. The implementation under it differentiates to the
    same derivatives by itself (to rounding, every order), because jax does not always
    use the rule: under forward-over-reverse (``jax.hessian``) through a ``lax.scan``
    or ``lax.map``, jax 0.10's partial evaluation of the scan re-traces the known part
    of its body with the per-iteration inputs unknown (``_scan_known_hoisting``),
    which inlines every custom_jvp function there without its rule, so the outer
    derivative differentiates the implementation. With the mantissa taken from bits
    alone that derivative was 0, and ``jax.hessian`` of the clearance value (whose
    tangent program is such a ``lax.map``) was wrong by more than its size.
    :func:`atan2` is written in differentiable arithmetic and needs nothing extra.
    """
    return _log_impl(jnp.asarray(x, jnp.float64))


@log.defjvp
def _log_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    x = jnp.asarray(x, jnp.float64)
    return log(x), dx / x


def _atan_unit(t: Array) -> tuple[Array, Array]:
    """atan(t) for t in [0, 1] as (hi, lo) parts: pi/4 reduction, one half-angle."""
    upper = t > _TAN_PI_8
    t1 = jnp.where(upper, (t - 1.0) / (t + 1.0), t)  # |t1| <= tan(pi/8)
    t2 = t1 / (1.0 + jnp.sqrt(1.0 + t1 * t1))  # |t2| <= tan(pi/16)
    small = 2.0 * (t2 + t2 * _horner(t2 * t2, _ATAN))
    hi = jnp.where(upper, _PI_4, 0.0)
    lo = jnp.where(upper, _PI_4_LO, 0.0)
    return hi, small + lo


@jax.jit
def _atan2_impl(y: Array, x: Array) -> Array:
    ax, ay = jnp.abs(x), jnp.abs(y)
    swap = ay > ax
    num = jnp.where(swap, ax, ay)
    den = jnp.where(swap, ay, ax)
    both_inf = jnp.isinf(ax) & jnp.isinf(ay)
    den_safe = jnp.where((den == 0) | both_inf, 1.0, den)
    t = jnp.where(both_inf, 1.0, num / den_safe)  # [0, 1]; 0/0 -> 0
    hi, lo = _atan_unit(t)
    # octant: swap -> pi/2 - atan t
    hi = jnp.where(swap, _PI_2 - hi, hi)
    lo = jnp.where(swap, _PI_2_LO - lo, lo)
    # x < 0 (or -0): pi - angle
    neg_x = jnp.signbit(x)
    hi = jnp.where(neg_x, _PI - hi, hi)
    lo = jnp.where(neg_x, _PI_LO - lo, lo)
    angle = hi + lo
    out = jnp.where(jnp.signbit(y), -angle, angle)
    return jnp.where(jnp.isnan(x) | jnp.isnan(y), jnp.nan, out)


@jax.custom_jvp
def atan2(y: Array, x: Array) -> Array:
    """Four-quadrant arctangent, float64, vectorisable; jnp.arctan2's conventions
    (signed zeros, infinities), arguments broadcast like jnp.arctan2."""
    y, x = jnp.broadcast_arrays(jnp.asarray(y, jnp.float64), jnp.asarray(x, jnp.float64))
    return _atan2_impl(y, x)


@atan2.defjvp
def _atan2_jvp(primals, tangents):
    (y, x), (dy, dx) = primals, tangents
    y, x = jnp.broadcast_arrays(jnp.asarray(y, jnp.float64), jnp.asarray(x, jnp.float64))
    r2 = x * x + y * y
    return atan2(y, x), (x * dy - y * dx) / r2
