"""Property tests (hypothesis) over shape type x p x batch shape [(), (1,), (3, 1, 2)].

One family, in the spirit of jaxlie's general group tests: for every drawn body and
batch of points, output shapes, level 1 on surface points, level 1/2 at half a
surface point of the (star-shaped) regular bodies, analytic gradient == jacfwd,
jit == eager and vmap == batch.

Compile cost: every jitted function below is created once at import; shapes are
pytrees whose half-lengths, p and curvature are traced, so only the shape type and
the batch shape select a program (2 types x 3 batch shapes), never the drawn values.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import lpjax  # noqa: F401  (x64)
from lpjax.geometry import BentCuboid, Cuboid, Ellipsoid, Sphere, lp_norm, max_valid_curvature
from lpjax.se3 import Pose

BATCH_SHAPES = [(), (1,), (3, 1, 2)]
SETTINGS = settings(
    max_examples=30,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)

_level = jax.jit(lambda sh, v: sh.level(v))
_grad = jax.jit(lambda sh, v: sh.grad(v))
_hess = jax.jit(lambda sh, v: sh.hess(v))
_level_and_grad = jax.jit(lambda sh, v: sh.level_and_grad(v))
_jacfwd = jax.jit(lambda sh, v: jax.vmap(jax.jacfwd(sh.level))(v.reshape(-1, 3)))
_vmap_level = jax.jit(lambda sh, v: jax.vmap(sh.level)(v))
_vmap_grad = jax.jit(lambda sh, v: jax.vmap(sh.grad)(v))
_lp = jax.jit(lp_norm)
_bend = jax.jit(lambda sh, u: sh.bend(u))
_pose_round_trip = jax.jit(lambda ps, x: ps.apply_inverse(ps.apply(x)))


@st.composite
def cases(draw):
    kind = draw(st.sampled_from(["cuboid", "ellipsoid", "sphere", "bent"]))
    hl = np.array(draw(st.lists(st.floats(0.2, 5.0), min_size=3, max_size=3)))
    p = draw(st.sampled_from([1.0, 1.5, 2.0, 3.7, 10.0, 20.0, 200.0, 1000.0]))
    batch = draw(st.sampled_from(BATCH_SHAPES))
    seed = draw(st.integers(0, 2**31 - 1))
    if kind == "cuboid":
        shape = Cuboid(hl, p)
    elif kind == "ellipsoid":
        shape = Ellipsoid(hl)
    elif kind == "sphere":
        shape = Sphere(hl[0])
    else:
        frac = draw(st.one_of(st.just(0.0), st.floats(-0.98, 0.98)))
        shape = BentCuboid(hl, frac * max_valid_curvature(hl), p)
    return shape, batch, np.random.default_rng(seed)


def surface_points(shape, batch, rng):
    """Points on the surface with the given batch shape, by an independent route:
    a random direction scaled by the Lp norm (numpy), bent for the bent body."""
    hl = np.asarray(shape.half_lengths)
    p = float(shape.p)
    u = rng.standard_normal(batch + (3,)) * hl
    a = np.abs(u) / hl
    m = a.max(-1, keepdims=True)
    n = m * np.sum((a / m) ** p, -1, keepdims=True) ** (1 / p)
    u = u / n
    return u if isinstance(shape, Cuboid) else np.asarray(_bend(shape, u))


def random_points(shape, batch, rng):
    return rng.standard_normal(batch + (3,)) * float(shape.bounding_radius())


@SETTINGS
@given(cases())
def test_output_shapes(case):
    shape, batch, rng = case
    v = random_points(shape, batch, rng)
    assert _level(shape, v).shape == batch
    assert _grad(shape, v).shape == batch + (3,)
    assert _hess(shape, v).shape == batch + (3, 3)


@SETTINGS
@given(cases())
def test_level_is_one_on_surface_and_half_at_half_a_surface_point(case):
    shape, batch, rng = case
    s = surface_points(shape, batch, rng)
    np.testing.assert_allclose(_level(shape, s), np.ones(batch), rtol=1e-12)
    if isinstance(shape, Cuboid):  # regular bodies: star-shaped, homogeneous
        half = np.asarray(_level(shape, 0.5 * s))
        assert np.all(half < 1.0)
        np.testing.assert_allclose(half, 0.5, rtol=1e-13)
        assert np.all(np.asarray(_level(shape, 1.01 * s)) > 1.0)
    else:  # bent: F(B(c u)) = c ||u||, inside and outside along the unbent ray
        u = np.asarray(shape.unbend(s))
        for c in (0.5, 1.01):
            np.testing.assert_allclose(_level(shape, _bend(shape, c * u)), c, rtol=1e-12)


@SETTINGS
@given(cases())
def test_gradient_equals_jacfwd(case):
    shape, batch, rng = case
    v = np.concatenate(
        [random_points(shape, batch, rng)[None], surface_points(shape, batch, rng)[None]]
    )
    for x in v:
        g = np.asarray(_grad(shape, x)).reshape(-1, 3)
        ad = np.asarray(_jacfwd(shape, x))
        assert np.all(np.isfinite(g))
        np.testing.assert_allclose(ad, g, rtol=1e-11, atol=1e-12)


@SETTINGS
@given(cases())
def test_jit_equals_eager(case):
    shape, batch, rng = case
    v = random_points(shape, batch, rng)
    np.testing.assert_allclose(_level(shape, v), shape.level(v), rtol=1e-13, atol=0)
    np.testing.assert_allclose(_grad(shape, v), shape.grad(v), rtol=1e-13, atol=1e-15)


@SETTINGS
@given(cases())
def test_level_and_grad_equals_level_and_grad_separately(case):
    shape, batch, rng = case
    v = random_points(shape, batch, rng)
    n, g = _level_and_grad(shape, v)
    np.testing.assert_allclose(n, _level(shape, v), rtol=1e-15, atol=0)
    np.testing.assert_allclose(g, _grad(shape, v), rtol=1e-15, atol=1e-300)


@SETTINGS
@given(cases())
def test_vmap_equals_batch(case):
    shape, batch, rng = case
    v = random_points(shape, batch, rng)
    if not batch:
        v = v[None]  # vmap needs an axis: a batch of one
    np.testing.assert_allclose(_vmap_level(shape, v), _level(shape, v), rtol=1e-14, atol=0)
    np.testing.assert_allclose(_vmap_grad(shape, v), _grad(shape, v), rtol=1e-14, atol=1e-16)


@SETTINGS
@given(st.sampled_from(BATCH_SHAPES), st.integers(0, 2**31 - 1))
def test_pose_apply_inverse_round_trip(batch, seed):
    rng = np.random.default_rng(seed)
    q = rng.standard_normal(batch + (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    pose = Pose(rng.standard_normal(batch + (3,)), q)
    pts = rng.standard_normal(batch + (3,))
    out = _pose_round_trip(pose, pts)
    assert out.shape == batch + (3,)
    np.testing.assert_allclose(out, pts, atol=1e-13)
    np.testing.assert_allclose(
        jnp.linalg.norm(pose.rotate(pts), axis=-1), np.linalg.norm(pts, axis=-1), rtol=1e-14
    )
