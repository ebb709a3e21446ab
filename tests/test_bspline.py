"""Clamped B-splines: bases and derivatives against scipy.interpolate.BSpline."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline as SciBSpline

from lpjax.trajectory.bspline import (
    BSpline,
    banded_basis,
    basis_matrix,
    clamped_knots,
    convex_hull_bounds,
    derivative_control_points,
    greville_abscissae,
)


def _taus(knots):
    return np.concatenate([np.linspace(0.0, 1.0, 53), knots, [1e-9, 1.0 - 1e-9]])


@pytest.mark.parametrize("degree", [0, 1, 2, 3, 4, 5])
@pytest.mark.parametrize("extra", [0, 1, 7])
def test_basis_and_derivatives_match_scipy(degree, extra):
    n = degree + 1 + extra
    t = clamped_knots(n, degree)
    tau = _taus(t)
    c = np.random.default_rng(degree * 10 + extra).standard_normal((n, 3))
    ref = SciBSpline(t, c, degree)
    for m in range(degree + 2):
        B = basis_matrix(t, degree, tau, m)
        want = ref.derivative(m)(tau) if 0 < m <= degree else ref(tau)
        if m > degree:
            want = np.zeros_like(want)
        np.testing.assert_allclose(B @ c, want, rtol=1e-10, atol=1e-9 * (1 + np.abs(want).max()))


def test_nonuniform_knots_match_scipy():
    t = np.array([0, 0, 0, 0, 0.1, 0.15, 0.5, 0.5, 0.9, 1, 1, 1, 1.0])
    degree, n = 3, 9
    c = np.random.default_rng(3).standard_normal(n)
    tau = _taus(t)
    ref = SciBSpline(t, c, degree)
    for m in range(3):
        want = ref.derivative(m)(tau) if m else ref(tau)
        np.testing.assert_allclose(basis_matrix(t, degree, tau, m) @ c, want, atol=1e-9)


def test_partition_of_unity_nonnegative_and_clamped_ends():
    for degree in range(5):
        t = clamped_knots(11, degree)
        B = basis_matrix(t, degree, np.linspace(0, 1, 301))
        assert np.all(B >= -1e-15)
        np.testing.assert_allclose(B.sum(axis=1), 1.0, atol=1e-13)
        np.testing.assert_allclose(B[0], np.eye(11)[0], atol=1e-14)
        np.testing.assert_allclose(B[-1], np.eye(11)[-1], atol=1e-14)


def test_banded_support_is_local():
    t = clamped_knots(20, 3)
    bb = banded_basis(t, 3, np.linspace(0, 1, 97), 1)
    dense = basis_matrix(t, 3, np.linspace(0, 1, 97), 1)
    # every non-zero of the dense matrix lies in the band, and the band has d+1 entries
    assert bb.indices.shape == (97, 4)
    outside = dense.copy()
    np.put_along_axis(outside, bb.indices, 0.0, axis=1)
    assert np.all(outside == 0.0)
    assert np.all(bb.sparsity()[dense != 0])


def test_convex_hull_bounds_contain_the_curve():
    rng = np.random.default_rng(0)
    lb, ub = convex_hull_bounds([-1.0, 0.0], [0.5, 2.0], 12, dim=2)
    c = rng.uniform(lb, ub)
    s = basis_matrix(clamped_knots(12, 3), 3, np.linspace(0, 1, 1001)) @ c
    assert np.all(s >= np.array([-1.0, 0.0]) - 1e-14)
    assert np.all(s <= np.array([0.5, 2.0]) + 1e-14)
    with pytest.raises(ValueError, match="lower"):
        convex_hull_bounds(1.0, 0.0, 3)


def test_derivative_control_points_define_the_derivative_spline():
    degree, n = 3, 10
    t = clamped_knots(n, degree)
    c = np.random.default_rng(1).standard_normal((n, 2))
    d = derivative_control_points(c, t, degree)
    tau = np.linspace(0, 1, 77)
    direct = basis_matrix(t, degree, tau, 1) @ c
    via = basis_matrix(t[1:-1], degree - 1, tau) @ d
    np.testing.assert_allclose(via, direct, atol=1e-10)
    # JAX input gives JAX output with the same values
    dj = derivative_control_points(jnp.asarray(c), t, degree)
    assert isinstance(dj, jax.Array)
    np.testing.assert_allclose(np.asarray(dj), d)


def test_greville_reproduces_linear_functions():
    for degree in (1, 2, 3, 5):
        sp = BSpline.uniform(9, degree)
        g = greville_abscissae(sp.knots, degree)
        c = 2.0 - 3.0 * g
        tau = np.linspace(0, 1, 41)
        np.testing.assert_allclose(sp.matrix(tau) @ c, 2.0 - 3.0 * tau, atol=1e-12)


def test_evaluate_is_jittable_and_differentiable():
    sp = BSpline.uniform(8, 3)
    b = sp.basis(np.linspace(0, 1, 13), 0)
    c = jnp.asarray(np.random.default_rng(2).standard_normal((8, 3)))
    f = jax.jit(lambda c: jnp.sum(b.evaluate(c) ** 2))
    g = jax.grad(f)(c)
    dense = jnp.asarray(b.dense())
    np.testing.assert_allclose(np.asarray(g), np.asarray(2 * dense.T @ (dense @ c)), atol=1e-12)
    np.testing.assert_allclose(np.asarray(sp(c, [0.0, 1.0])), np.asarray(c[jnp.array([0, -1])]))


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: clamped_knots(3, 3), "n_ctrl"),
        (lambda: clamped_knots(5, -1), "degree"),
        (lambda: banded_basis(clamped_knots(5, 3), 3, [1.5]), "tau"),
        (lambda: banded_basis(clamped_knots(5, 3), 3, [np.nan]), "tau"),
        (lambda: banded_basis(clamped_knots(5, 3), 3, [0.5], deriv=-1), "deriv"),
        (lambda: banded_basis([0.0, 1.0], 3, [0.5]), "knots"),
        (lambda: BSpline.uniform(5).basis([0.5]).evaluate(jnp.zeros((4, 3))), "ctrl"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()
