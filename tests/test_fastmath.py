"""The vectorisable log / atan2 of lpjax._fastmath against numpy (libm), in ulps.

numpy's float64 log and arctan2 are correctly rounded to within 1 ulp; the bounds
below (1 ulp for log, 4 for atan2) are what the algorithms give, measured on
~4e6 arguments spread over the whole float64 range, subnormals included.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lpjax import _fastmath as fm

_log = jax.jit(fm.log)
_atan2 = jax.jit(fm.atan2)


def _ulps(got, ref):
    return np.abs(got - ref) / np.spacing(np.abs(ref))


def test_log_within_one_ulp_over_the_float64_range():
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.uniform(0.0, 1.0, 500_000),
            1.0 + rng.uniform(-1e-6, 1e-6, 200_000),  # log near 0: relative error counts
            rng.uniform(0.7, 1.5, 300_000),  # both sides of the sqrt(2) reduction split
            10.0 ** rng.uniform(-307.0, 308.0, 500_000),
            10.0 ** rng.uniform(-323.5, -307.7, 100_000),  # subnormals
            np.array([1.0, 2.0, 0.5, np.sqrt(2.0), np.nextafter(np.sqrt(2.0), 2.0)]),
            np.array([5e-324, np.finfo(np.float64).tiny, np.finfo(np.float64).max]),
        ]
    )
    ref = np.log(x)
    got = np.asarray(_log(x))
    nz = ref != 0
    assert np.all(got[~nz] == 0.0)
    assert _ulps(got[nz], ref[nz]).max() <= 1.0


def test_log_special_values_match_numpy():
    x = np.array([0.0, -0.0, -1.0, -5e-324, np.inf, -np.inf, np.nan, 1.0])
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = np.log(x)
    got = np.asarray(_log(x))
    np.testing.assert_array_equal(got, ref)  # NaN == NaN here


def test_atan2_within_four_ulps_and_signed_zero_conventions():
    rng = np.random.default_rng(1)
    n = 400_000
    sign = rng.choice([-1.0, 1.0], (2, n))
    y = np.concatenate([rng.normal(size=n), sign[0] * 10.0 ** rng.uniform(-300, 300, n)])
    x = np.concatenate([rng.normal(size=n), sign[1] * 10.0 ** rng.uniform(-300, 300, n)])
    # near the reduction boundaries: |y/x| ~ tan(pi/8), 1, and the axes
    t = np.tan(np.pi / 8.0) * (1.0 + rng.uniform(-1e-9, 1e-9, n))
    y = np.concatenate([y, t, 1.0 + rng.uniform(-1e-9, 1e-9, n), rng.uniform(-1e-12, 1e-12, n)])
    x = np.concatenate([x, np.ones(n), np.ones(n), -np.ones(n)])
    ref = np.arctan2(y, x)
    got = np.asarray(_atan2(y, x))
    ok = np.abs(ref) > 1e-300  # below that XLA flushes subnormal results to 0
    assert _ulps(got[ok], ref[ok]).max() <= 4.0
    assert np.abs(got - ref).max() <= 4.0 * np.spacing(np.pi)

    vals = [0.0, -0.0, 1.0, -1.0, np.inf, -np.inf, np.nan]
    yy, xx = (a.ravel() for a in np.meshgrid(vals, vals))
    ref = np.arctan2(yy, xx)
    got = np.asarray(_atan2(yy, xx))
    same = (got == ref) & (np.signbit(got) == np.signbit(ref))
    assert np.all(same | (np.isnan(got) & np.isnan(ref)))


def _grad_n(f, argnum, order, *args):
    """The order-th derivative of f in argument argnum, elementwise over args."""
    g = f
    for _ in range(order):
        g = jax.grad(g, argnums=argnum)
    return jax.vmap(g)(*args)


def _assert_derivatives_like_jnp(log, atan2, order, x, y, atan2_rtol):
    """The order-th derivatives of ``log`` at x and of ``atan2`` at (y, x), in each
    argument, equal those of jnp.log / jnp.arctan2."""
    np.testing.assert_allclose(_grad_n(log, 0, order, x), _grad_n(jnp.log, 0, order, x), rtol=1e-14)
    for argnum in (0, 1):
        np.testing.assert_allclose(
            _grad_n(atan2, argnum, order, y, x),
            _grad_n(jnp.arctan2, argnum, order, y, x),
            rtol=atan2_rtol,
        )


@pytest.mark.parametrize("order", [1, 2])
def test_derivatives_are_those_of_the_jnp_functions(order):
    x = jnp.array([1e-3, 0.3, 1.0, 7.5, 1e200])
    y = jnp.array([-2.0, 0.5, 1e-8, -3.0, 1.0])
    _assert_derivatives_like_jnp(fm.log, fm.atan2, order, x, y, atan2_rtol=1e-13)


# order 3: 12-17 s of compilation (nested grads of the series), so make test-slow only
@pytest.mark.parametrize("order", [1, 2, pytest.param(3, marks=pytest.mark.slow)])
def test_implementations_differentiate_like_the_jnp_functions_without_their_rules(order):
    """The implementations under the custom JVPs, differentiated directly, as JAX does
    where it drops a custom rule (next test): the log's exponent and mantissa come
    from bit operations, which carry no derivative, unless the implementation adds one."""
    x = jnp.array([1e-100, 1e-3, 0.3, 1.0, 1.4142135, 7.5, 1e30])
    y = jnp.array([-2.0, 0.5, 1e-8, -3.0, 1.0, 4.0, -1e-3])
    _assert_derivatives_like_jnp(fm._log_impl, fm._atan2_impl, order, x, y, atan2_rtol=1e-12)


@pytest.mark.parametrize("fn", ["log", "atan2"])
def test_forward_over_reverse_through_a_scan_matches_forward_over_forward(fn):
    """jax 0.10's partial evaluation of a scan (``_scan_known_hoisting``) re-traces the
    known part of the body with its per-iteration inputs unknown, which inlines a
    custom_jvp function without its rule; the outer derivative of ``jax.hessian`` then
    differentiates the implementation. With a log whose mantissa carried no derivative,
    this Hessian was off by 0.39 on entries up to 0.38."""
    f1 = {
        "log": lambda z: fm.log(jnp.sum(z * z)),
        "atan2": lambda z: fm.atan2(z[0], z[1] + z[2]),
    }[fn]

    def one(z, c):
        return jnp.sum(jax.grad(lambda w: jnp.exp(0.5 * f1(w + c)))(z) * c)

    rng = np.random.default_rng(0)
    c = jnp.asarray(rng.normal(size=(2, 4, 3)))

    def total(x):
        z = jnp.broadcast_to(x, (2, 4, 3)) + 0.1 * c
        return jnp.sum(jax.lax.map(lambda zc: jax.vmap(one)(*zc), (z, c)))

    x0 = jnp.array([3.0, 1.5, -0.5])
    np.testing.assert_allclose(
        np.asarray(jax.hessian(total)(x0)),
        np.asarray(jax.jacfwd(jax.jacfwd(total))(x0)),
        rtol=1e-12,
        atol=1e-14,
    )
