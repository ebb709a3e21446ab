"""Tests of the NLP container and the sparse derivative pipeline (lpjax.solvers.nlp).

Every derivative is checked against an independent reference: dense ``jax.jacfwd`` /
``jax.hessian`` and central finite differences of the Lagrangian gradient.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from lpjax.solvers import NLP, Status, compile_nlp, detect_sparsity, kkt_residuals
from lpjax.solvers.nlp import LocalConstraints, LocalHessian

N = 40  # banded test problem: N points + one global variable (like a free final time)


def _banded_f(x, p):
    u, t = x[:-1], x[-1]
    return jnp.sum((u[1:] - u[:-1]) ** 2) * t + p["w"] * jnp.sum(jnp.cos(u)) + t**2


def _banded_eq(x, p):
    u, t = x[:-1], x[-1]
    return u[2:] - 2.0 * u[1:-1] + u[:-2] - p["w"] * t * jnp.sin(u[1:-1])


def _banded_in(x, p):
    u = x[:-1]
    return jnp.concatenate([u[1:] * u[:-1] + 1.0, jnp.stack([4.0 - u[0] ** 2])])


def _banded_nlp(**kw):
    return NLP(_banded_f, N + 1, _banded_eq, _banded_in, lb=-3.0, ub=3.0, name="banded", **kw)


PARAMS = {"w": 0.7}


@pytest.fixture(scope="module")
def banded():
    nlp = _banded_nlp()
    rng = np.random.default_rng(0)
    x0 = rng.uniform(-1, 1, N + 1)
    return nlp, compile_nlp(nlp, PARAMS, x0)


def _lagrangian(x, ye, yi, sigma, p):
    return sigma * _banded_f(x, p) - ye @ _banded_eq(x, p) - yi @ _banded_in(x, p)


def test_compressed_jacobians_equal_dense_jacfwd(banded):
    _, c = banded
    rng = np.random.default_rng(1)
    for _ in range(3):
        x = rng.uniform(-2, 2, N + 1)
        je, ji = c.jacobians(x, {"w": 0.3})
        assert sp.isspmatrix_csc(je) and sp.isspmatrix_csc(ji)
        dense_e = np.asarray(jax.jacfwd(_banded_eq)(jnp.asarray(x), {"w": 0.3}))
        dense_i = np.asarray(jax.jacfwd(_banded_in)(jnp.asarray(x), {"w": 0.3}))
        np.testing.assert_allclose(je.toarray(), dense_e, rtol=0, atol=1e-13)
        np.testing.assert_allclose(ji.toarray(), dense_i, rtol=0, atol=1e-13)
    # banded structure: the number of directional derivatives does not grow with N
    assert c.n_seeds["jac_eq"] <= 5
    assert c.n_seeds["jac_in"] <= 4
    # the dense column of the global variable is in the detected pattern
    assert c.jac_eq_pattern[:, N].nnz == N - 2


def test_hessian_is_exact_with_dense_row_and_column(banded):
    _, c = banded
    rng = np.random.default_rng(2)
    x = rng.uniform(-2, 2, N + 1)
    ye = rng.standard_normal(c.m_eq)
    yi = rng.uniform(0, 1, c.m_in)
    h = c.hess_lag(x, ye, yi, {"w": 0.3}, obj_factor=1.7).toarray()
    ref = np.asarray(jax.hessian(_lagrangian)(jnp.asarray(x), ye, yi, 1.7, {"w": 0.3}))
    np.testing.assert_allclose(h, ref, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(h, h.T)
    upper = c.hess_lag(x, ye, yi, {"w": 0.3}, obj_factor=1.7, triangle="upper")
    assert sp.tril(upper, k=-1).nnz == 0
    # symmetric grouping: the dense row/column does not force N separate seeds
    assert c.n_seeds["hess"] <= 6


def test_hessian_matches_finite_differences_of_lagrangian_gradient(banded):
    _, c = banded
    rng = np.random.default_rng(3)
    x = rng.uniform(-2, 2, N + 1)
    ye = rng.standard_normal(c.m_eq)
    yi = rng.uniform(0, 1, c.m_in)
    prm = {"w": 0.3}
    h = c.hess_lag(x, ye, yi, prm).toarray()

    def grad_l(xx):
        je, ji = c.jacobians(xx, prm)
        return c.gradient(xx, prm) - je.T @ ye - ji.T @ yi

    assert np.allclose(grad_l(x), c.lagrangian_gradient(x, ye, yi, prm))
    eps = 1e-6
    fd = np.empty_like(h)
    for j in range(N + 1):
        e = np.zeros(N + 1)
        e[j] = eps
        fd[:, j] = (grad_l(x + e) - grad_l(x - e)) / (2 * eps)
    np.testing.assert_allclose(h, fd, rtol=0, atol=1e-6 * max(1.0, np.abs(h).max()))


def test_reverse_mode_is_used_for_dense_rows():
    n = 30

    def c_in(x, p):  # one dense row (a sum) on top of a diagonal block
        return jnp.concatenate([x**2 - 1.0, jnp.stack([jnp.sum(jnp.sin(x))])])

    nlp = NLP(lambda x, p: jnp.sum(x**2), n, c_in=c_in)
    c = compile_nlp(nlp, (), np.ones(n))
    assert c.jac_modes["jac_in"] == "rev"
    assert c.n_seeds["jac_in"] == 2
    x = np.linspace(-1, 1, n)
    _, ji = c.jacobians(x)
    np.testing.assert_allclose(ji.toarray(), np.asarray(jax.jacfwd(c_in)(x, ())), atol=1e-14)


def test_given_patterns_bool_and_scipy(banded):
    nlp0, c0 = banded
    pat_e = c0.jac_eq_pattern.toarray()
    pat_i = sp.coo_matrix(c0.jac_in_pattern)  # any scipy format
    nlp = _banded_nlp(jac_sparsity_eq=pat_e, jac_sparsity_in=pat_i, hess_sparsity="dense")
    c = compile_nlp(nlp, PARAMS, cache=False)
    assert c.compile_seconds["sparsity_detection"] < c0.compile_seconds["sparsity_detection"] + 1
    x = np.random.default_rng(4).uniform(-2, 2, N + 1)
    for a, b in zip(c.jacobians(x, PARAMS), c0.jacobians(x, PARAMS), strict=True):
        np.testing.assert_allclose(a.toarray(), b.toarray(), atol=1e-14)
    ye, yi = np.ones(c.m_eq), np.ones(c.m_in)
    np.testing.assert_allclose(
        c.hess_lag(x, ye, yi, PARAMS).toarray(),
        c0.hess_lag(x, ye, yi, PARAMS).toarray(),
        atol=1e-12,
    )
    assert c.n_seeds["hess"] == N + 1  # "dense": no compression
    with pytest.raises(ValueError, match="shape"):
        compile_nlp(_banded_nlp(jac_sparsity_eq=np.ones((3, 3))), PARAMS, cache=False)
    with pytest.raises(ValueError, match="sparsity"):
        compile_nlp(_banded_nlp(jac_sparsity_eq="banded"), PARAMS, cache=False)


def test_detection_takes_union_over_random_points():
    # at x_ref = 0 the derivative of x0*x1 w.r.t. either variable vanishes
    pat = detect_sparsity(lambda x, p: jnp.stack([x[0] * x[1], x[2] ** 3]), 3, x_ref=np.zeros(3))
    np.testing.assert_array_equal(pat.toarray(), [[1, 1, 0], [0, 0, 1]])
    hpat = detect_sparsity(lambda x, p: x[0] * x[1] + x[2] ** 4, 3, kind="hessian")
    np.testing.assert_array_equal(hpat.toarray(), [[1, 1, 0], [1, 1, 0], [0, 0, 1]])


def test_params_do_not_retrace(banded):
    traces = {"f": 0}

    def f(x, p):
        traces["f"] += 1  # Python side effect: runs only while tracing
        return p["a"] * jnp.sum(x**2) + p["b"][0] * x[0]

    nlp = NLP(f, 3, c_eq=lambda x, p: jnp.stack([x[0] + p["a"] * x[1]]))
    c = compile_nlp(nlp, {"a": 1.0, "b": np.array([2.0])})
    after_compile = (traces["f"], dict(c.trace_counts))
    x = np.array([0.1, 0.2, 0.3])
    vals = []
    for a in (0.5, np.float64(2.0), jnp.asarray(3.0)):
        p = {"a": a, "b": jnp.array([float(a)])}
        vals.append(c.objective(x, p))
        c.gradient(x, p)
        c.jacobians(x, p)
        c.hess_lag(x, np.ones(1), np.zeros(0), p)
    assert (traces["f"], dict(c.trace_counts)) == after_compile
    np.testing.assert_allclose(vals, [0.5 * 0.14 + 0.05, 2 * 0.14 + 0.2, 3 * 0.14 + 0.3])


def test_compile_report_and_validation(banded):
    _, c = banded
    for key in ("fc", "derivs", "hess", "sparsity_detection", "total"):
        assert c.compile_seconds[key] >= 0.0
    assert c.compile_seconds["total"] >= c.compile_seconds["fc"]
    assert compile_nlp(banded[0], PARAMS) is c  # cached per NLP object
    with pytest.raises(ValueError, match="lb > ub"):
        NLP(_banded_f, N + 1, lb=1.0, ub=0.0)
    with pytest.raises(ValueError, match="shape"):
        NLP(_banded_f, N + 1, lb=np.zeros(3))
    with pytest.raises(ValueError, match="scalar"):
        compile_nlp(NLP(lambda x, p: x, 2), cache=False)
    with pytest.raises(ValueError, match="1-D"):
        compile_nlp(NLP(lambda x, p: x[0], 2, c_eq=lambda x, p: jnp.outer(x, x)), cache=False)


# ------------------------------------------------------------------- local Hessian terms
def _banded_local(pattern_fn=None):
    """The banded problem's Lagrangian split into local terms of affine coordinates:
    (u[i+1] - u[i])^2 t (weights +1/-1 on two variables), w cos(u[i]), the equality
    rows' -w t sin(u[i+1]) (their linear part drops out), and the rest (t^2 and the
    inequalities) compressed on its own pattern."""
    n, t = N + 1, N
    i = np.arange(N - 1)
    fam_a = (
        np.stack(
            [np.stack([i + 1, i], 1), np.stack([np.full(N - 1, t), np.full(N - 1, -1)], 1)], 1
        ),
        np.stack([np.tile([1.0, -1.0], (N - 1, 1)), np.tile([1.0, 0.0], (N - 1, 1))], 1),
    )
    fam_b = (
        np.stack([np.arange(N), np.full(N, -1)], 1)[:, None, :],
        np.tile([1.0, 0.0], (N, 1))[:, None, :],
    )
    j = np.arange(N - 2)
    fam_c = (
        np.stack(
            [
                np.stack([j + 1, np.full(N - 2, -1)], 1),
                np.stack([np.full(N - 2, t), np.full(N - 2, -1)], 1),
            ],
            1,
        ),
        np.tile([[1.0, 0.0], [1.0, 0.0]], (N - 2, 1, 1)),
    )

    def blocks(x, ye, yi, sigma, p):
        u, tt = x[:-1], x[-1]
        za = jnp.stack([u[1:] - u[:-1], jnp.broadcast_to(tt, (N - 1,))], 1)
        ha = jax.vmap(jax.hessian(lambda z: sigma * z[0] ** 2 * z[1]))(za)
        hb = jax.vmap(jax.hessian(lambda z: sigma * p["w"] * jnp.cos(z[0])))(u[:, None])
        zc = jnp.stack([u[1:-1], jnp.broadcast_to(tt, (N - 2,))], 1)
        hc = jax.vmap(jax.hessian(lambda z, y: y * p["w"] * z[1] * jnp.sin(z[0])))(zc, ye)
        return ha, hb, hc

    def rest(x, ye, yi, sigma, p):
        return sigma * x[-1] ** 2 - yi @ _banded_in(x, p)

    rp = np.zeros((n, n), dtype=bool)
    rp[i, i + 1] = rp[i + 1, i] = True
    rp[0, 0] = rp[t, t] = True
    return LocalHessian(
        blocks=blocks,
        index=(fam_a[0], fam_b[0], fam_c[0]),
        weight=(fam_a[1], fam_b[1], fam_c[1]),
        rest=rest,
        rest_sparsity=rp,
    )


def test_local_hessian_terms_give_the_same_exact_hessian(banded):
    nlp, c = banded
    full = np.ones((N + 1, N + 1), dtype=bool)  # a pattern that covers both parts
    loc = compile_nlp(
        _banded_nlp(hess_sparsity=full, local_hessian=_banded_local()), PARAMS, cache=False
    )
    assert loc.n_seeds["hess"] <= 4  # the rest alone: a tridiagonal pattern
    assert loc.n_seeds["hess_blocks"] == [f"{N - 1}x(2x2)", f"{N}x(1x1)", f"{N - 2}x(2x2)"]
    rng = np.random.default_rng(5)
    for _ in range(3):
        x = rng.uniform(-1, 1, N + 1)
        ye, yi = rng.standard_normal(c.m_eq), rng.standard_normal(c.m_in)
        Hd = np.asarray(jax.hessian(_lagrangian)(jnp.asarray(x), ye, yi, 0.6, PARAMS))
        H = loc.hess_lag(x, ye, yi, PARAMS, obj_factor=0.6).toarray()
        np.testing.assert_allclose(H, Hd, rtol=1e-12, atol=1e-12)
    # with the local terms' weights zeroed the Hessian is wrong: they are not ignored
    bad = dataclasses.replace(_banded_local(), weight=tuple(w * 0 for w in _banded_local().weight))
    loc_bad = compile_nlp(_banded_nlp(hess_sparsity=full, local_hessian=bad), PARAMS, cache=False)
    x = rng.uniform(-1, 1, N + 1)
    assert not np.allclose(
        loc_bad.hess_lag(x, np.ones(c.m_eq), np.ones(c.m_in), PARAMS).toarray(),
        c.hess_lag(x, np.ones(c.m_eq), np.ones(c.m_in), PARAMS).toarray(),
    )


def test_local_hessian_validation(banded):
    lh = _banded_local()
    full = np.ones((N + 1, N + 1), dtype=bool)
    with pytest.raises(ValueError, match="explicit hess_sparsity"):
        _banded_nlp(local_hessian=lh)
    with pytest.raises(ValueError, match="same shape"):
        _banded_nlp(
            hess_sparsity=full,
            local_hessian=dataclasses.replace(lh, weight=(lh.weight[0][:, :1],) + lh.weight[1:]),
        )
    with pytest.raises(ValueError, match=r"lie in \[-1, 41\)"):
        idx = (lh.index[0] + 100,) + lh.index[1:]
        _banded_nlp(hess_sparsity=full, local_hessian=dataclasses.replace(lh, index=idx))
    with pytest.raises(ValueError, match="together"):
        _banded_nlp(hess_sparsity=full, local_hessian=dataclasses.replace(lh, rest=None))
    diag = np.eye(N + 1, dtype=bool)  # misses the couplings of the local terms
    with pytest.raises(ValueError, match="every entry of the local Hessian terms"):
        compile_nlp(
            _banded_nlp(hess_sparsity=diag | lh.rest_sparsity, local_hessian=lh),
            PARAMS,
            cache=False,
        )
    with pytest.raises(ValueError, match="must contain local_hessian.rest_sparsity"):
        compile_nlp(_banded_nlp(hess_sparsity=diag, local_hessian=lh), PARAMS, cache=False)


def _banded_local_constraints():
    """The banded problem's rows as local blocks: the equality rows of (u[i], u[i+1],
    u[i+2], t), the inequality rows u[i+1] u[i] + 1 of (u[i], u[i+1]) and 4 - u[0]^2;
    rows listed in a shuffled family order (inequalities first)."""
    t = N
    i2 = np.arange(N - 2)
    eq_idx = np.stack([i2, i2 + 1, i2 + 2, np.full(N - 2, t)], 1)[:, :, None]
    i1 = np.arange(N - 1)
    in_idx = np.stack([i1, i1 + 1], 1)[:, :, None]

    def blocks(x, p):
        u, tt = x[:-1], x[-1]

        def eq(z):
            c = z[2:3] - 2.0 * z[1:2] + z[0:1] - p["w"] * z[3] * jnp.sin(z[1:2])
            return c, c

        def pr(z):
            c = z[1:2] * z[0:1] + 1.0
            return c, c

        def last(z):
            c = 4.0 - z[0:1] ** 2
            return c, c

        ze = jnp.stack([u[:-2], u[1:-1], u[2:], jnp.broadcast_to(tt, (N - 2,))], 1)
        zi = jnp.stack([u[:-1], u[1:]], 1)
        je, ve = jax.vmap(jax.jacfwd(eq, has_aux=True))(ze)
        ji, vi = jax.vmap(jax.jacfwd(pr, has_aux=True))(zi)
        jl, vl = jax.jacfwd(last, has_aux=True)(u[:1])
        return (vi, ji), (ve, je), (vl[None], jl[None])

    m_eq = N - 2
    return LocalConstraints(
        blocks=blocks,
        index=(in_idx, eq_idx, np.zeros((1, 1, 1), dtype=np.int64)),
        weight=(np.ones(in_idx.shape), np.ones(eq_idx.shape), np.ones((1, 1, 1))),
        rows=(m_eq + i1[:, None], i2[:, None], np.array([[m_eq + N - 1]])),
        structure=(np.ones((1, 2), bool), np.ones((1, 4), bool), np.ones((1, 1), bool)),
    )


def test_local_constraint_blocks_give_the_same_values_and_jacobians(banded):
    nlp, c = banded
    kw = dict(jac_sparsity_eq=c.jac_eq_pattern, jac_sparsity_in=c.jac_in_pattern)
    loc = compile_nlp(
        _banded_nlp(local_constraints=_banded_local_constraints(), **kw), PARAMS, cache=False
    )
    assert loc.jac_modes == {"jac_eq": "local", "jac_in": "local"}
    assert loc.n_seeds["jac_blocks"] == [f"{N - 1}x(1x2)", f"{N - 2}x(1x4)", "1x(1x1)"]
    rng = np.random.default_rng(6)
    for _ in range(3):
        x = rng.uniform(-1, 1, N + 1)
        for a, b in zip(loc.eval_derivs(x, PARAMS), c.eval_derivs(x, PARAMS), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-13)
        ce, ci = loc.constraints(x, PARAMS)  # the values from c_eq / c_in (fc)
        np.testing.assert_allclose(loc.eval_derivs(x, PARAMS)[2], ce, rtol=1e-14)
        np.testing.assert_allclose(loc.eval_derivs(x, PARAMS)[3], ci, rtol=1e-14)


def test_local_constraints_validation(banded):
    _, c = banded
    lc = _banded_local_constraints()
    kw = dict(jac_sparsity_eq=c.jac_eq_pattern, jac_sparsity_in=c.jac_in_pattern)
    with pytest.raises(ValueError, match="explicit Jacobian sparsity"):
        _banded_nlp(local_constraints=lc)
    with pytest.raises(ValueError, match="per family"):
        _banded_nlp(local_constraints=dataclasses.replace(lc, rows=lc.rows[:2]), **kw)
    with pytest.raises(ValueError, match="do not fit"):
        bad = dataclasses.replace(lc, structure=(np.ones((2, 2), bool),) + lc.structure[1:])
        _banded_nlp(local_constraints=bad, **kw)
    rows = (lc.rows[0], lc.rows[1] * 0, lc.rows[2])  # equality rows 1.. missing, row 0 repeated
    with pytest.raises(ValueError, match="exactly once"):
        compile_nlp(
            _banded_nlp(local_constraints=dataclasses.replace(lc, rows=rows), **kw),
            PARAMS,
            cache=False,
        )
    narrow = dict(kw, jac_sparsity_eq=sp.eye(N - 2, N + 1, format="csc"))
    with pytest.raises(ValueError, match="jac_sparsity_eq must contain every entry"):
        compile_nlp(_banded_nlp(local_constraints=lc, **narrow), PARAMS, cache=False)


def test_kkt_residuals_sign_convention():
    # min x0 + x1 s.t. x0^2 + x1^2 - 2 >= 0 is unbounded; use c_in = 2 - |x|^2 >= 0:
    # optimum (-1, -1), grad f = (1, 1) = y * grad c = y * (2, 2)  =>  y = 1/2 >= 0
    nlp = NLP(lambda x, p: x[0] + x[1], 2, c_in=lambda x, p: jnp.stack([2.0 - x @ x]))
    c = compile_nlp(nlp)
    x = np.array([-1.0, -1.0])
    g = c.gradient(x)
    je, ji = c.jacobians(x)
    ce, ci = c.constraints(x)
    k = kkt_residuals(x, g, je, ji, ce, ci, np.zeros(0), np.array([0.5]), np.zeros(2), c.lb, c.ub)
    assert k.satisfied(1e-12)
    bad = kkt_residuals(
        x, g, je, ji, ce, ci, np.zeros(0), np.array([-0.5]), np.zeros(2), c.lb, c.ub
    )
    assert not bad.satisfied(1e-3)  # wrong sign: dual infeasible
    assert all(s.message for s in Status)
