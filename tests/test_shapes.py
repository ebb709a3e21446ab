"""Shape classes: construction and validation, surfaces, corners, enclosing models,
convergence to the box as p grows (DESIGN.md items 7, 8), pytree behaviour and the
recompilation guard."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import brentq

import lpjax
from lpjax.geometry import (
    BentCuboid,
    Cuboid,
    Ellipsoid,
    P_regular,
    Sphere,
    check_bend_validity,
    max_valid_curvature,
)

HL = np.array([2.0, 1.0, 1.0])
_level = jax.jit(lambda sh, v: sh.level(v))
_surface = jax.jit(lambda sh: sh.surface_points(121))  # 6 * 121^2 samples


def box_surface_samples(hl, n=41):
    """Dense samples of the faces of the real box [-hl, hl] (numpy)."""
    s = np.linspace(-1.0, 1.0, n)
    a, b = np.meshgrid(s, s, indexing="ij")
    out = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        for sgn in (1.0, -1.0):
            pts = np.empty((n * n, 3))
            pts[:, axis] = sgn
            pts[:, others[0]] = a.ravel()
            pts[:, others[1]] = b.ravel()
            out.append(pts)
    return np.concatenate(out) * hl


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: Cuboid((2.0, 0.0, 1.0), 10.0), r"half_lengths: .*> 0"),
        (lambda: Cuboid((2.0, -1.0, 1.0), 10.0), r"half_lengths: .*> 0"),
        (lambda: Cuboid((2.0, np.nan, 1.0), 10.0), r"half_lengths: .*finite"),
        (lambda: Cuboid((2.0, np.inf, 1.0), 10.0), r"half_lengths: .*finite"),
        (lambda: Cuboid((2.0, 1.0), 10.0), r"half_lengths: expected shape \(3,\)"),
        (lambda: Cuboid(np.ones((2, 3)), 10.0), r"half_lengths: expected shape \(3,\)"),
        (lambda: Cuboid(HL, 0.5), r"p: .*1 <= p < inf"),
        (lambda: Cuboid(HL, -3.0), r"p: .*1 <= p < inf"),
        (lambda: Cuboid(HL, np.inf), r"p: .*finite"),
        (lambda: Cuboid(HL, np.nan), r"p: .*finite"),
        (lambda: Cuboid(HL, np.array([2.0, 4.0])), r"p: expected a scalar"),
        (lambda: Cuboid.enclosing(HL, 0.9), r"p: .*1 <= p < inf"),
        (lambda: Cuboid.enclosing((1.0, 0.0, 1.0), 10.0), r"half_lengths: .*> 0"),
        (lambda: Sphere(-1.0), r"radius: .*> 0"),
        (lambda: Sphere((1.0, 2.0)), r"radius: expected a scalar"),
        (lambda: Ellipsoid((1.0, 2.0, 0.0)), r"half_lengths: .*> 0"),
        (lambda: BentCuboid((2.0, 0.0, 1.0), 0.1, 10.0), r"half_lengths: .*> 0"),
        (lambda: BentCuboid(HL, 0.1, 0.99), r"p: .*1 <= p < inf"),
        (lambda: BentCuboid(HL, np.nan, 10.0), r"curvature: .*finite"),
        (lambda: BentCuboid(HL, (0.1, 0.2), 10.0), r"curvature: expected a scalar"),
        # inner radius 1/|kappa| - sigma_2 must stay positive: |kappa| < 1/sigma_2 = 1
        (lambda: BentCuboid(HL, 1.0, 10.0), r"curvature: \|curvature\| must be < 1/half_"),
        (lambda: BentCuboid(HL, -1.5, 10.0), r"curvature: \|curvature\| must be < 1/half_"),
        # bend angle 2 sigma_1 |kappa| < 2 pi: for sigma = (5, 0.1, 1), |kappa| < pi / 5
        (lambda: BentCuboid((5.0, 0.1, 1.0), math.pi / 5, 10.0), r"curvature: the bend angle"),
        (lambda: BentCuboid((5.0, 0.1, 1.0), -0.7, 10.0), r"curvature: the bend angle"),
        (lambda: BentCuboid.enclosing(HL, 1.0, 10.0), r"curvature: "),
    ],
)
def test_bad_input_raises_value_error_naming_argument_and_range(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_curvature_messages_state_the_allowed_bound():
    with pytest.raises(ValueError, match=r"< 1/half_lengths\[1\] = 0\.5 .*got 2\.5"):
        BentCuboid((1.0, 2.0, 1.0), 2.5, 10.0)
    with pytest.raises(ValueError, match=r"\|curvature\| < 0\.628319, got 0\.7"):
        BentCuboid((5.0, 0.1, 1.0), 0.7, 10.0)
    assert max_valid_curvature((5.0, 1.0, 1.0)) == pytest.approx(math.pi / 5)
    assert max_valid_curvature((1.0, 2.0, 1.0)) == pytest.approx(0.5)
    check_bend_validity((5.0, 1.0, 1.0), 0.999 * math.pi / 5)  # valid: no error
    BentCuboid((5.0, 1.0, 1.0), -0.999 * math.pi / 5, 10.0)


@pytest.mark.parametrize("name", ["level", "grad", "hess", "contains"])
def test_wrong_point_shape_raises(name):
    for shape in (Cuboid(HL, 10.0), BentCuboid(HL, 0.3, 10.0)):
        with pytest.raises(ValueError, match=r"v: expected an array of shape \(\.\.\., 3\)"):
            getattr(shape, name)(np.ones((4, 2)))
        with pytest.raises(ValueError, match=r"v: expected an array of shape \(\.\.\., 3\)"):
            getattr(shape, name)(1.0)
    body = BentCuboid(HL, 0.3, 10.0)
    with pytest.raises(ValueError, match=r"u: expected an array of shape"):
        body.bend(np.ones(2))
    with pytest.raises(ValueError, match=r"v: expected an array of shape"):
        P_regular(Cuboid(HL, 4.0), np.ones((3, 4)))


def test_valid_edge_cases_construct():
    Cuboid(HL, 1.0)  # p = 1 is allowed (octahedron)
    Cuboid(HL, 1000.0)
    BentCuboid(HL, 0.0, 200.0)
    BentCuboid(HL, 0.999, 200.0)
    BentCuboid(HL, -0.999, 200.0)


# ----------------------------------------------------------------------------- surfaces
@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 10.0, 200.0, 1000.0])
def test_cuboid_surface_samples_lie_on_level_one(p):
    body = Cuboid(HL, p)
    grid = np.asarray(body.surface_grid(9))
    assert grid.shape == (6, 9, 9, 3)
    pts = grid.reshape(-1, 3)
    # independent: Definition 1 in numpy (max-scaled so p = 1000 does not underflow)
    a = np.abs(pts) / HL
    m = a.max(-1)
    n = m * np.sum((a / m[:, None]) ** p, -1) ** (1 / p)
    np.testing.assert_allclose(n, 1.0, rtol=1e-14)
    np.testing.assert_allclose(_level(body, pts), 1.0, rtol=1e-14)
    assert np.all(np.abs(pts) <= HL * (1 + 1e-15))  # inside the real box
    assert float(body.bounding_radius()) >= np.linalg.norm(pts, axis=-1).max()
    assert np.asarray(body.contains(0.999 * pts)).all()
    assert not np.asarray(body.contains(1.001 * pts)).any()


def test_ellipsoid_and_sphere():
    rng = np.random.default_rng(0)
    v = rng.standard_normal((50, 3))
    e = Ellipsoid((3.0, 2.0, 0.5))
    np.testing.assert_allclose(
        e.level(v), np.sqrt(np.sum((v / [3.0, 2.0, 0.5]) ** 2, -1)), rtol=1e-14
    )
    np.testing.assert_allclose(e.grad(v), (v / [9.0, 4.0, 0.25]) / e.level(v)[:, None], rtol=1e-13)
    s = Sphere(1.7)
    np.testing.assert_allclose(s.level(v), np.linalg.norm(v, axis=-1) / 1.7, rtol=1e-14)
    np.testing.assert_allclose(
        s.grad(v), v / np.linalg.norm(v, axis=-1, keepdims=True) / 1.7, rtol=1e-13
    )
    assert float(s.p) == 2.0 and float(e.p) == 2.0
    # Remark 2: a sphere under jit with a traced radius
    r = jax.jit(lambda rad, q: Sphere(rad).level(q))(2.0, v)
    np.testing.assert_allclose(r, np.linalg.norm(v, axis=-1) / 2.0, rtol=1e-14)


def test_cuboid_corners_order_and_values():
    c = np.asarray(Cuboid(HL, 10.0).corners())
    want = (
        np.array(
            [[1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1]]
            + [[1, -1, -1]]
        )
        * HL
    )
    np.testing.assert_array_equal(c, want)


# ----------------------------------------------------------------------------- p -> box
def exact_max_gap(hl, p):
    """max over the Lp surface of the distance to the box boundary, min_i s_i (1 - a_i).

    On the surface sum a_i^p = 1; the max of min_i s_i (1 - a_i) = d has
    a_i = 1 - d / s_i, i.e. sum_i (1 - d / s_i)^p = 1 (solved with brentq).
    """
    return brentq(lambda d: np.sum((1 - d / hl) ** p) - 1.0, 1e-12, hl.min() * (1 - 1e-12))


def test_surface_approaches_the_box_as_p_grows():
    """Measured max distance from Lp surface samples to the real box boundary at p = 10, 50,
    200: decreasing, below the analytic bound (1 - 3^(-1/p)) |corner|, at least the
    diagonal shortfall min(s) (1 - 3^(-1/p)), and below the exact maximum (root of
    sum (1 - d / s_i)^p = 1). The maximum sits at a kink within ~1/p of the corner
    direction, so a uniform grid of 121^2 per face reaches 99% / 90% / 79% of it at
    p = 10 / 50 / 200; more than 75% is asserted."""
    corner = np.linalg.norm(HL)
    measured = []
    for p in (10.0, 50.0, 200.0):
        pts = np.asarray(_surface(Cuboid(HL, p)))
        gap = np.min(HL - np.abs(pts), axis=-1)  # distance to the box boundary (inside it)
        assert np.all(gap >= -1e-15)
        d = float(gap.max())
        shortfall = 1 - 3 ** (-1 / p)
        exact = exact_max_gap(HL, p)
        print(
            f"p={p:g}: max distance from {len(pts)} surface samples to the box {d:.6f} "
            f"(exact maximum {exact:.6f}); bound = diagonal corner shortfall "
            f"(1-3^(-1/p))|corner| = {shortfall * corner:.6f} ({100 * shortfall:.2f}%)"
        )
        assert HL.min() * shortfall * (1 - 1e-12) <= d <= exact * (1 + 1e-12)
        assert exact <= shortfall * corner
        assert d >= 0.75 * exact
        measured.append(d)
    assert measured[0] > measured[1] > measured[2]
    # the box corner is outside the plain model by exactly the radial factor 3^(1/p)
    np.testing.assert_allclose(
        _level(Cuboid(HL, 200.0), Cuboid(HL, 200.0).corners()), 3 ** (1 / 200), rtol=1e-14
    )


@pytest.mark.parametrize("p", [2.0, 10.0, 50.0, 200.0, 1000.0])
def test_enclosing_model_contains_the_box(p):
    """DESIGN.md item 8: half-lengths scaled by 3^(1/p); every corner on its surface,
    every sample of the box inside; the plain model misses the corners."""
    enc = Cuboid.enclosing(HL, p)
    plain = Cuboid(HL, p)
    corners = np.asarray(plain.corners())
    np.testing.assert_allclose(_level(enc, corners), 1.0, rtol=1e-14)
    assert np.all(np.asarray(_level(plain, corners)) > 1.0)
    box = box_surface_samples(HL)
    assert np.all(np.asarray(_level(enc, box)) <= 1.0 + 1e-14)
    np.testing.assert_allclose(enc.half_lengths, HL * 3 ** (1 / p), rtol=1e-15)


# ----------------------------------------------------------------------------- pytrees, jit
def test_shapes_are_pytrees_with_traced_parameters():
    c = Cuboid(HL, 10.0)
    leaves, tree = jax.tree_util.tree_flatten(c)
    assert len(leaves) == 2
    b = BentCuboid(HL, 0.3, 10.0)
    assert len(jax.tree_util.tree_leaves(b)) == 3
    rebuilt = jax.tree_util.tree_unflatten(tree, [x * 2 for x in leaves])
    np.testing.assert_array_equal(rebuilt.half_lengths, 2 * HL)
    # differentiable in the shape parameters: d level / d sigma against differences
    v = np.array([1.2, -0.4, 0.3])
    g = jax.grad(lambda sh: sh.level(v))(b)
    for i in range(3):
        e = np.eye(3)[i] * 1e-6
        fd = (
            float(BentCuboid(HL + e, 0.3, 10.0).level(v))
            - float(BentCuboid(HL - e, 0.3, 10.0).level(v))
        ) / 2e-6
        assert float(g.half_lengths[i]) == pytest.approx(fd, rel=1e-7, abs=1e-10)
    fdk = (
        float(BentCuboid(HL, 0.3 + 1e-6, 10.0).level(v))
        - float(BentCuboid(HL, 0.3 - 1e-6, 10.0).level(v))
    ) / 2e-6
    assert float(g.curvature) == pytest.approx(fdk, rel=1e-7)


def test_vmap_over_a_batch_of_shapes():
    """Shapes stack along a leading axis and vmap: one body per p, same point."""
    ps = jnp.array([2.0, 10.0, 200.0])
    stacked = jax.tree_util.tree_map(
        lambda *xs: jnp.stack(xs), *[BentCuboid(HL, 0.3, p) for p in (2.0, 10.0, 200.0)]
    )
    v = jnp.array([0.5, 0.7, 0.2])
    got = jax.vmap(lambda sh: sh.level(v))(stacked)
    want = [float(BentCuboid(HL, 0.3, float(p)).level(v)) for p in ps]
    np.testing.assert_allclose(got, want, rtol=1e-15)


def test_jit_does_not_recompile_for_new_parameter_values():
    """Recompilation guard: p, half-lengths and curvature (including exactly 0) are traced
    leaves, so a jitted function traces once per shape type and batch shape."""
    traces = {"n": 0}

    def f(shape, v):
        traces["n"] += 1
        return shape.level(v), shape.grad(v)

    jf = jax.jit(f)
    v = jnp.ones((5, 3)) * 0.4
    for hl, p in (((2.0, 1.0, 1.0), 2.0), ((3.0, 0.5, 1.5), 10.0), ((1.0, 1.0, 1.0), 200.0)):
        jax.block_until_ready(jf(Cuboid(hl, p), v))
    assert traces["n"] == 1
    for k in (0.3, -0.3, 0.0, 1e-12, -0.9):
        jax.block_until_ready(jf(BentCuboid(HL, k, 10.0), v))
    jax.block_until_ready(jf(BentCuboid((4.0, 0.5, 2.0), 0.1, 1000.0), v))
    assert traces["n"] == 2  # one more trace for the BentCuboid treedef, then none
    assert jf._cache_size() == 2
    # a different batch shape is a different program (expected)
    jax.block_until_ready(jf(Cuboid(HL, 4.0), jnp.ones((2, 3))))
    assert traces["n"] == 3


def test_level_of_top_level_exports():
    """The public names in lpjax are the geometry classes."""
    assert lpjax.Cuboid is Cuboid and lpjax.BentCuboid is BentCuboid
    v = np.array([[0.1, 0.2, 0.3]])
    np.testing.assert_allclose(lpjax.lp_norm(v, HL, 4.0), Cuboid(HL, 4.0).level(v))


# ----------------------------------------------------------------------------- blocks
_BLOCKED_SHAPES = [
    Cuboid(HL, 200.0),  # integer exponent: repeated squaring
    BentCuboid(HL, 0.0, 7.5),  # the series branch of unbend, exp(e log r) powers
]


def _has_while(fn, *args) -> bool:
    """Whether the program of ``fn`` loops (a fori_loop with static bounds is a scan)."""
    text = str(jax.make_jaxpr(fn)(*args))
    return "while[" in text or "scan[" in text


@pytest.mark.parametrize("shape", _BLOCKED_SHAPES, ids=lambda s: f"{type(s).__name__}")
def test_large_batches_run_in_blocks_with_the_results_of_one_pass(shape, monkeypatch):
    """From 2 * POINT_BLOCK points on, level / grad / level_and_grad / hess run block
    by block (the last block shifted back to overlap its neighbour). With the block
    made small, a (3, 71) batch takes 4 blocks; every output, its jvp / grad in the
    points and the shape's parameters, jit and vmap over shapes must equal the
    one-pass evaluation (the same block made larger than the batch) to rounding
    (XLA fuses the two programs differently: 1.4e-14 relative seen in a Hessian)."""
    import lpjax._batch as B

    rng = np.random.default_rng(11)
    pts = jnp.asarray(rng.uniform(-1.6, 1.6, (3, 71, 3)) * HL)
    methods = ("level", "grad", "level_and_grad")
    if isinstance(shape, Cuboid):  # the bent Hessian's blocks: same helper, 5 s to compile
        methods += ("hess",)

    def evaluate(sh, v):
        return tuple(getattr(sh, m)(v) for m in methods)

    def param_grads(sh, v):
        # d/d(parameters) and d/d(points) through the block loop
        def total(s, w):
            return jnp.sum(s.level(w) ** 2)

        return jax.grad(total, argnums=(0, 1))(sh, v)

    monkeypatch.setattr(B, "POINT_BLOCK", 10**9)
    assert not _has_while(lambda v: shape.level(v), pts)
    ref = jax.tree.leaves(jax.jit(lambda s, v: (evaluate(s, v), param_grads(s, v)))(shape, pts))

    monkeypatch.setattr(B, "POINT_BLOCK", 64)
    for m in methods:
        assert _has_while(lambda v, m=m: getattr(shape, m)(v), pts), m
    got = jax.tree.leaves(jax.jit(lambda s, v: (evaluate(s, v), param_grads(s, v)))(shape, pts))
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape
        # relative to each output's scale: the derivatives of the Hessian sum terms
        # of very different sizes, whose rounding differs between the programs
        assert np.max(np.abs(a - b)) <= 1e-13 * np.max(np.abs(b)), np.max(np.abs(a - b))

    # vmap over two shapes of the same type (their leaves stacked)
    other = jax.tree.map(lambda x: x * 1.0, shape)
    other = type(shape)(*(np.asarray(x) for x in jax.tree.leaves(other)))
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), shape, other)
    lv = jax.jit(jax.vmap(lambda s: s.level(pts)))(stacked)
    np.testing.assert_allclose(np.asarray(lv[0]), np.asarray(ref[0]), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(lv[1]), np.asarray(ref[0]), rtol=1e-14)


@pytest.mark.parametrize("shape", _BLOCKED_SHAPES, ids=lambda s: f"{type(s).__name__}")
def test_a_shape_closed_over_by_jit_runs_the_blocks_of_a_traced_one(shape, monkeypatch):
    """A shape that the caller's jit closes over (its parameters compile-time
    constants) reaches the block loop behind an optimization_barrier, so the loop is
    compiled as for a shape passed as an argument (folded constants made it 3-5x
    slower: lpjax._batch.opaque_if_blocked); one-pass batches keep their constants.
    The values equal those of the shape passed as an argument."""
    import lpjax._batch as B

    monkeypatch.setattr(B, "POINT_BLOCK", 64)
    rng = np.random.default_rng(12)
    big = jnp.asarray(rng.uniform(-1.6, 1.6, (3, 71, 3)) * HL)  # blocked: 213 >= 2 * 64
    small = big[0, :100]  # one pass
    for m in ("level", "grad", "level_and_grad", "hess"):
        closed = lambda v, m=m: getattr(shape, m)(v)  # noqa: E731
        assert "optimization_barrier" in str(jax.make_jaxpr(closed)(big)), m
        assert "optimization_barrier" not in str(jax.make_jaxpr(closed)(small)), m
    # the values and the derivatives in the points of the blocked programs (those in
    # the shape parameters through the barrier: the test above); the bent Hessian is
    # left out (its blocks take 5 s to compile, and it goes through the same helper)
    methods = ("level_and_grad", "hess") if isinstance(shape, Cuboid) else ("level_and_grad",)

    def closed_all(v):
        return [getattr(shape, m)(v) for m in methods], jax.grad(
            lambda w: jnp.sum(shape.level(w) ** 2)
        )(v)

    def passed_all(s, v):
        return [getattr(s, m)(v) for m in methods], jax.grad(lambda w: jnp.sum(s.level(w) ** 2))(v)

    got = jax.tree.leaves(jax.jit(closed_all)(big))
    ref = jax.tree.leaves(jax.jit(passed_all)(shape, big))
    assert len(got) == len(ref)
    for a, b in zip(got, ref, strict=True):
        b = np.asarray(b)
        assert np.max(np.abs(np.asarray(a) - b)) <= 1e-13 * np.max(np.abs(b))


@pytest.mark.parametrize("shape", [Cuboid(HL, 200.0), BentCuboid(HL, 0.3927, 200.0)],
                         ids=["Cuboid", "BentCuboid"])  # fmt: skip
def test_level_and_grad_of_a_million_points_needs_bounded_temporary_memory(shape):
    """Compiled for 10^6 points, level + gradient keeps its temporaries to a few
    blocks (XLA writes each unfused intermediate to memory: one pass over all the
    points needed 48 MB (Cuboid) and 88 MB (BentCuboid) of temporaries)."""
    pts = jax.ShapeDtypeStruct((10**6, 3), jnp.float64)
    compiled = jax.jit(lambda s, v: s.level_and_grad(v)).lower(shape, pts).compile()
    temp = compiled.memory_analysis().temp_size_in_bytes
    assert temp < 12e6, temp


def _scanned_level_and_grad(kind):
    """f(theta): the level of a shape with exponent theta[3], summed over 8 points
    shifted by theta[:3], in a ``lax.map`` over two tiles of 4 points."""
    pts = jnp.asarray(np.random.default_rng(0).normal(size=(2, 4, 3)))

    def f(theta):
        hl = jnp.array([2.0, 1.0, 1.0])
        shape = Cuboid(hl, theta[3]) if kind == "cuboid" else BentCuboid(hl, 0.3, theta[3])

        return jnp.sum(jax.lax.map(lambda w: shape.level(w + theta[None, :3]), pts))

    return f


@pytest.mark.parametrize(
    ("kind", "p"),
    [("cuboid", 8.5), pytest.param("bent", 8.0, marks=pytest.mark.slow)],  # bent: 12 s
)
def test_hessian_through_a_scan_is_forward_over_forward(kind, p):
    """jax.hessian (forward over reverse) through a ``lax.map`` equals jacfwd(jacfwd).
    jax drops custom JVP rules inside a scan there (lpjax._fastmath.log's docstring);
    the fast log's own implementation now carries the derivative. Before, the position
    block was off by 12.4 (cuboid; entries up to 6.8) and 4.4 (bent; up to 5.4). The
    exponent's row is checked for a non-integer p only (next test)."""
    f = _scanned_level_and_grad(kind)
    theta = jnp.array([0.1, -0.2, 0.3, p])
    a, b = np.asarray(jax.hessian(f)(theta)), np.asarray(jax.jacfwd(jax.jacfwd(f))(theta))
    rows = slice(None) if p != round(p) else slice(0, 3)
    np.testing.assert_allclose(
        a[rows, rows], b[rows, rows], rtol=1e-12, atol=1e-12 * np.abs(b).max()
    )


@pytest.mark.xfail(
    strict=True, raises=AssertionError, reason="integer p: squarings carry no d/dp without a rule"
)
def test_hessian_through_a_scan_in_an_integer_exponent():
    """Known limitation (lpjax.geometry.lp docstring): for an integer p the powers are
    repeated squarings, whose implementation has no derivative in p; where jax drops
    their custom rule (forward over reverse through a scan) d/dp is lost."""
    f = _scanned_level_and_grad("cuboid")
    theta = jnp.array([0.1, -0.2, 0.3, 8.0])
    a, b = np.asarray(jax.hessian(f)(theta)), np.asarray(jax.jacfwd(jax.jacfwd(f))(theta))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
