"""Lp models of cuboids, ellipsoids, spheres and bent cuboids (paper sections V, VI).

Every shape is a frozen dataclass pytree whose array fields (half-lengths,
curvature, p) are traced leaves: changing their values does not recompile, and
``jax.grad`` flows into them. The body function ``level(v)`` takes body-frame
points (..., 3) and is 1 on the surface, < 1 inside and > 1 outside.

Construction validates eagerly (``ValueError`` naming the argument and the
allowed range); objects rebuilt by JAX transformations skip validation.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from .. import _validate as V
from .._batch import opaque_if_blocked, pointwise_in_blocks
from .._pytree import build, is_concrete, pytree_dataclass
from . import bent as _bent
from . import lp as _lp
from .lp import lp_norm, lp_norm_and_grad, lp_norm_grad, lp_norm_hess

Array = jax.Array


def _face_grid(n: int) -> np.ndarray:
    """Points on the 6 faces of the unit cube [-1, 1]^3: shape (6, n, n, 3)."""
    s = np.linspace(-1.0, 1.0, n)
    a, b = np.meshgrid(s, s, indexing="ij")
    one = np.ones_like(a)
    faces = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            pts = np.empty((n, n, 3))
            others = [i for i in range(3) if i != axis]
            pts[..., axis] = sign * one
            pts[..., others[0]] = a
            pts[..., others[1]] = b
            faces.append(pts)
    return np.stack(faces)


#: Corner sign pattern: top face (z = +sigma_3) counter-clockwise, then the bottom face.
CORNER_SIGNS = np.array(
    [
        [1, 1, 1],
        [-1, 1, 1],
        [-1, -1, 1],
        [1, -1, 1],
        [1, 1, -1],
        [-1, 1, -1],
        [-1, -1, -1],
        [1, -1, -1],
    ],
    dtype=np.float64,
)


class Shape:
    """Common interface of lpjax bodies (not instantiated directly)."""

    def level(self, v: Array) -> Array:  # pragma: no cover - interface
        raise NotImplementedError

    def grad(self, v: Array) -> Array:  # pragma: no cover - interface
        raise NotImplementedError

    def hess(self, v: Array) -> Array:  # pragma: no cover - interface
        raise NotImplementedError

    def level_and_grad(self, v: Array) -> tuple[Array, Array]:
        """(level(v), grad(v)) in one pass over the points (shared intermediates)."""
        return self.level(v), self.grad(v)  # pragma: no cover - overridden

    def surface_grid(self, n: int = 24) -> Array:  # pragma: no cover - interface
        raise NotImplementedError

    def surface_points(self, n: int = 24) -> Array:
        """Surface samples, shape (6 * n * n, 3) (see :meth:`surface_grid`)."""
        return self.surface_grid(n).reshape(-1, 3)

    def contains(self, v: Array) -> Array:
        """Boolean mask: ``level(v) <= 1`` (closed body)."""
        return self.level(v) <= 1.0


@pytree_dataclass
class Cuboid(Shape):
    """Weighted-Lp model of a cuboid: {v : ||v||_(sigma, p) <= 1} (eqn regular_cuboid).

    ``p = 2`` gives an ellipsoid (Remark 2), large p approaches the box
    [-sigma, sigma]. For finite p the body lies strictly inside the box; use
    :meth:`enclosing` for a model that contains the real box (DESIGN.md item 8).

    Attributes:
        half_lengths: sigma, shape (3,), each > 0.
        p: Lp exponent, scalar, 1 <= p < inf.
    """

    half_lengths: Array  # (3,)
    p: Array  # ()

    def __init__(self, half_lengths: Any, p: Any = 200.0):
        if is_concrete(half_lengths, p):
            V.check_shape("half_lengths", half_lengths, (3,))
            V.check_positive("half_lengths", half_lengths)
            V.check_p("p", p)
        object.__setattr__(self, "half_lengths", jnp.asarray(half_lengths, dtype=jnp.float64))
        object.__setattr__(self, "p", jnp.asarray(p, dtype=jnp.float64))

    @classmethod
    def enclosing(cls, half_lengths: Any, p: Any = 200.0) -> Cuboid:
        """Lp model that contains the box with these half-lengths.

        The half-lengths are scaled by 3^(1/p): the box corners then lie on the
        Lp surface and, by convexity, the whole box lies inside the body.
        """
        V.check_p("p", p)
        V.check_shape("half_lengths", half_lengths, (3,))
        V.check_positive("half_lengths", half_lengths)
        scale = 3.0 ** (1.0 / jnp.asarray(p, dtype=jnp.float64))
        return cls(jnp.asarray(half_lengths, dtype=jnp.float64) * scale, p)

    @property
    def curvature(self) -> Array:
        return jnp.zeros((), dtype=jnp.float64)

    def _in_blocks(self, v: Array, kernel, block_kernel=None):
        """``kernel(v, sigma, p)`` by :func:`pointwise_in_blocks` (``block_kernel``
        for the blocks of large batches)."""
        V.check_last_dim("v", v, 3)
        sigma, p = opaque_if_blocked(v, (self.half_lengths, self.p))
        blocks = None if block_kernel is None else (lambda x: block_kernel(x, sigma, p))
        return pointwise_in_blocks(lambda x: kernel(x, sigma, p), v, block_kernel=blocks)

    def level(self, v: Array) -> Array:
        """||v||_(sigma, p), shape (...)."""
        return self._in_blocks(v, lp_norm, _lp.norm_hoisted)

    def grad(self, v: Array) -> Array:
        """Analytic gradient of :meth:`level` (the normalised V of eqn V_regular)."""
        return self._in_blocks(v, lp_norm_grad, _lp.grad_hoisted)

    def hess(self, v: Array) -> Array:
        """Analytic Hessian of :meth:`level`, shape (..., 3, 3)."""
        return self._in_blocks(v, lp_norm_hess)

    def level_and_grad(self, v: Array) -> tuple[Array, Array]:
        """(level, grad) in one pass: the powers are shared (see :mod:`lpjax.geometry.lp`)."""
        return self._in_blocks(v, lp_norm_and_grad, _lp.norm_and_grad_hoisted)

    def surface_grid(self, n: int = 24) -> Array:
        """Surface patches (6, n, n, 3): a grid on each box face projected radially."""
        box = jnp.asarray(_face_grid(n)) * jnp.broadcast_to(self.half_lengths, (6, n, n, 3))
        return box / self.level(box)[..., None]

    def corners(self) -> Array:
        """The 8 corners of the modelled box, (8, 3) (top four, then bottom four)."""
        return CORNER_SIGNS * jnp.broadcast_to(self.half_lengths, (8, 3))

    def bounding_radius(self) -> Array:
        """Radius of a sphere about the origin that contains the body."""
        return jnp.linalg.norm(self.half_lengths)


def Ellipsoid(half_lengths: Any) -> Cuboid:  # noqa: N802 - a shape constructor
    """An ellipsoid with semi-axes ``half_lengths``: the Lp model with p = 2."""
    return Cuboid(half_lengths, 2.0)


def Sphere(radius: Any) -> Cuboid:  # noqa: N802 - a shape constructor
    """A sphere of the given radius: the Lp model with p = 2 and equal half-lengths."""
    if is_concrete(radius):
        if np.ndim(radius) != 0:
            raise ValueError(f"radius: expected a scalar, got shape {np.shape(radius)}")
        V.check_positive("radius", radius)
    r = jnp.asarray(radius, dtype=jnp.float64)
    return Cuboid(jnp.stack([r, r, r]), 2.0)


def check_bend_validity(half_lengths: Any, curvature: Any) -> None:
    """Raise ``ValueError`` if the bent body is not well defined (DESIGN.md item 7).

    Valid while the inner radius is positive, |kappa| * sigma_2 < 1, and the bend
    angle 2 * sigma_1 * |kappa| < 2 pi (atan2 covers one turn).
    """
    if not is_concrete(half_lengths, curvature):
        return
    k = float(np.asarray(curvature))
    s = np.asarray(half_lengths, dtype=np.float64)
    if abs(k) * s[1] >= 1.0:
        raise ValueError(
            f"curvature: |curvature| must be < 1/half_lengths[1] = {1.0 / s[1]:.6g} "
            f"(inner radius positive), got {k!r}"
        )
    if 2.0 * s[0] * abs(k) >= 2.0 * math.pi:
        raise ValueError(
            f"curvature: the bend angle 2*half_lengths[0]*|curvature| must be < 2*pi, i.e. "
            f"|curvature| < {math.pi / s[0]:.6g}, got {k!r}"
        )


def max_valid_curvature(half_lengths: Any) -> float:
    """The supremum of |kappa| for which a bent body with these half-lengths is valid."""
    s = np.asarray(half_lengths, dtype=np.float64)
    return float(min(1.0 / s[1], math.pi / s[0]))


def _bent_hess(v, sigma, kappa, p):
    """J^T H_N J + sum_k dN/du_k d^2 u_k / dv^2 at u = B^{-1}(v), batched."""
    u = _bent.unbend(v, kappa)
    j = _bent.unbend_jacobian(v, kappa)
    g = lp_norm_grad(u, sigma, p)
    h = lp_norm_hess(u, sigma, p)
    jhj = jnp.einsum("...ki,...kl,...lj->...ij", j, h, j)
    return jhj + jnp.einsum("...k,...kij->...ij", g, _bent.unbend_hessian(v, kappa))


def _inf_at_infinity(x: Array, level: Array) -> Array:
    """``level`` with inf where a coordinate of x is infinite and none is NaN.

    The bend map's polar coordinates of such a point are inf - inf (NaN); the body is
    bounded, so its level there is inf. (Gradient and Hessian there stay NaN: the limit
    depends on how the point goes to infinity.)
    """
    a = jnp.abs(x)
    far = jnp.maximum(jnp.maximum(a[..., 0], a[..., 1]), a[..., 2]) == jnp.inf  # NaN: False
    return jnp.where(far, jnp.inf, level)


@pytree_dataclass
class BentCuboid(Shape):
    """Lp model of a cuboid bent with constant curvature in its x-y plane.

    Body function (DESIGN.md item 2, the normalised form of the paper's
    Definition 3):

        F(v) = || B^{-1}(v) ||_(sigma, p)
             = || (Delta_theta / kappa, (R_T - 1) / kappa, z) ||_(sigma, p),

    level 1 on the surface for every curvature. For kappa != 0,
    F = Psi / |kappa| (paper eqn polar_Lp_SE3 with the corrected angle); as
    kappa -> 0 it tends smoothly to the regular Lp norm.

    Attributes:
        half_lengths: sigma, (3,): half arc length of the centreline, half
            thickness in the bending plane, half height.
        curvature: kappa, scalar; valid while |kappa| sigma_2 < 1 and
            2 sigma_1 |kappa| < 2 pi. kappa > 0 bends towards -y.
        p: Lp exponent, scalar >= 1.
    """

    half_lengths: Array  # (3,)
    curvature: Array  # ()
    p: Array  # ()

    def __init__(self, half_lengths: Any, curvature: Any = 0.0, p: Any = 200.0):
        if is_concrete(half_lengths, curvature, p):
            V.check_shape("half_lengths", half_lengths, (3,))
            V.check_positive("half_lengths", half_lengths)
            if np.ndim(curvature) != 0:
                raise ValueError(f"curvature: expected a scalar, got shape {np.shape(curvature)}")
            V.check_finite("curvature", curvature)
            V.check_p("p", p)
            check_bend_validity(half_lengths, curvature)
        object.__setattr__(self, "half_lengths", jnp.asarray(half_lengths, dtype=jnp.float64))
        object.__setattr__(self, "curvature", jnp.asarray(curvature, dtype=jnp.float64))
        object.__setattr__(self, "p", jnp.asarray(p, dtype=jnp.float64))

    @classmethod
    def enclosing(cls, half_lengths: Any, curvature: Any = 0.0, p: Any = 200.0) -> BentCuboid:
        """Bent Lp model containing the real bent box (half-lengths scaled by 3^(1/p)).

        The bend map sends the unbent box onto the real bent box, and the unbent
        enclosing Lp body contains the unbent box, so the image contains it too.
        """
        V.check_p("p", p)
        V.check_shape("half_lengths", half_lengths, (3,))
        V.check_positive("half_lengths", half_lengths)
        scale = 3.0 ** (1.0 / jnp.asarray(p, dtype=jnp.float64))
        return cls(jnp.asarray(half_lengths, dtype=jnp.float64) * scale, curvature, p)

    # The kernels in lpjax.geometry.bent are elementwise on the coordinate arrays and
    # take the scalar curvature (so unbend's run-time choice of angle formula is a
    # real branch, not a per-point select), and the Lp norm is called once on the
    # whole batch.
    def level(self, v: Array) -> Array:
        """F(v), shape (...); inf where a coordinate of v is infinite (none NaN)."""
        V.check_last_dim("v", v, 3)
        hl, kappa, p = opaque_if_blocked(v, (self.half_lengths, self.curvature, self.p))

        def kernel(x, norm=lp_norm):
            return _inf_at_infinity(x, norm(_bent.unbend(x, kappa), hl, p))

        return pointwise_in_blocks(kernel, v, block_kernel=partial(kernel, norm=_lp.norm_hoisted))

    def grad(self, v: Array) -> Array:
        """Analytic gradient dF/dv = J^T grad N (J = dB^{-1}/dv), shape (..., 3)."""
        V.check_last_dim("v", v, 3)
        hl, kappa, p = opaque_if_blocked(v, (self.half_lengths, self.curvature, self.p))

        def kernel(x, grad=lp_norm_grad):
            g = grad(_bent.unbend(x, kappa), hl, p)
            return _bent.unbend_jacobian_transpose_apply(x, kappa, g)

        return pointwise_in_blocks(kernel, v, block_kernel=partial(kernel, grad=_lp.grad_hoisted))

    def level_and_grad(self, v: Array) -> tuple[Array, Array]:
        """(F(v), grad F(v)) in one pass over the points."""
        V.check_last_dim("v", v, 3)
        hl, kappa, p = opaque_if_blocked(v, (self.half_lengths, self.curvature, self.p))

        def kernel(x, both=lp_norm_and_grad):
            n, g = both(_bent.unbend(x, kappa), hl, p)
            return _inf_at_infinity(x, n), _bent.unbend_jacobian_transpose_apply(x, kappa, g)

        hoisted = partial(kernel, both=_lp.norm_and_grad_hoisted)
        return pointwise_in_blocks(kernel, v, block_kernel=hoisted)

    def hess(self, v: Array) -> Array:
        """Analytic Hessian J^T H_N J + sum_k dN/du_k d^2 u_k/dv^2, (..., 3, 3)."""
        V.check_last_dim("v", v, 3)
        hl, kappa, p = opaque_if_blocked(v, (self.half_lengths, self.curvature, self.p))
        return pointwise_in_blocks(lambda x: _bent_hess(x, hl, kappa, p), v)

    def bend(self, u: Array) -> Array:
        """Forward bend map B: unbent body coordinates (..., 3) -> robot frame."""
        V.check_last_dim("u", u, 3)
        return _bent.bend(u, self.curvature)

    def unbend(self, v: Array) -> Array:
        """Inverse bend map B^{-1}: robot-frame points (..., 3) -> unbent coordinates."""
        V.check_last_dim("v", v, 3)
        return _bent.unbend(v, self.curvature)

    def bend_jacobian(self, u: Array) -> Array:
        """dB/du at unbent coordinates, (..., 3, 3) (the corrected Q-bar)."""
        V.check_last_dim("u", u, 3)
        return _bent.bend_jacobian(u, self.curvature)

    def unbend_jacobian(self, v: Array) -> Array:
        """d(B^{-1})/dv at robot-frame points, (..., 3, 3) (= Q-bar^{-1})."""
        V.check_last_dim("v", v, 3)
        return _bent.unbend_jacobian(v, self.curvature)

    def unbent(self) -> Cuboid:
        """The straight Lp cuboid this body is bent from (same sigma and p)."""
        return build(Cuboid, half_lengths=self.half_lengths, p=self.p)

    def surface_grid(self, n: int = 24) -> Array:
        """Surface patches (6, n, n, 3): the unbent surface grid, bent by B."""
        box = jnp.asarray(_face_grid(n)) * jnp.broadcast_to(self.half_lengths, (6, n, n, 3))
        u = box / lp_norm(box, self.half_lengths, self.p)[..., None]
        return self.bend(u)

    def corners(self) -> Array:
        """The 8 corners (xi_1..4 at z = +sigma_3, then chi_1..4 at z = -sigma_3), (8, 3).

        xi_i = (B(u_i), sigma_3), chi_i = (B(u_i), -sigma_3), with u_i the corners
        (+-sigma_1, +-sigma_2) of the unbent rectangle (paper, before eqn
        8_constraint_top).
        """
        return self.bend(CORNER_SIGNS * jnp.broadcast_to(self.half_lengths, (8, 3)))

    def centerline(self, n: int = 101) -> Array:
        """Points of the centreline B(s, 0, 0), s in [-sigma_1, sigma_1], (n, 3)."""
        s = jnp.linspace(-1.0, 1.0, n) * self.half_lengths[0]
        u = jnp.stack([s, jnp.zeros_like(s), jnp.zeros_like(s)], axis=-1)
        return self.bend(u)

    def bounding_radius(self) -> Array:
        """Radius of a sphere about the origin that contains the body.

        A body point is reached from the origin by |u_y| radially and then an arc
        of length |u_x| (1 + kappa u_y), so |B(u)| <= |u_y| + |u_x| (1 + |kappa| |u_y|).
        """
        s = self.half_lengths
        planar = s[1] + s[0] * (1.0 + jnp.abs(self.curvature) * s[1])
        return jnp.sqrt(planar**2 + s[2] ** 2)
