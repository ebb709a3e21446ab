r"""Certified lower bounds of the clearance from separating planes (weak duality).

:func:`lpjax.clearance` returns ``value``, the obstacle's body function at an
actual robot point: an *upper* bound of the minimum, equal to it when the Newton
solve converged. Where it did not (flat-on-flat contacts, on which the minimiser
is barely determined, are the common case), :func:`clearance_lower_bound` says how
low the minimum can be.

**The bound.** In the obstacle frame the robot is ``{A v + b : v in B_r}`` and the
obstacle scaled to level ``t`` is ``t O`` (``O`` its unit Lp body). For any unit
direction ``n`` every robot point ``w`` with ``N_o(w) = t`` lies in ``t O``, so
``<n, w> <= t h_O(n)``, while ``<n, w> >= <n, b> - h_R(-A^T n)`` for every robot
point. Hence, whenever ``h_O(n) > 0``,

.. math::  \min_{v \in B_r} N_o(A v + b) \;\ge\; L(n) = \frac{\langle n, b\rangle
           - h_R(-A^\top n)}{h_O(n)},

with ``h`` the support functions: ``h_O(n) = ||sigma_o * n||_q``, ``q = p/(p-1)``
(the dual norm, exact), ``h_R`` the same for a regular robot (exact) and, for a
:class:`~lpjax.BentCuboid`, the support of the bent *box* (the image under the
bend map of the unbent box ``[-sigma, sigma]^3``, which contains the bent Lp body):
an over-estimate of the body's support, so the bound stays valid, loose only where
the robot's supporting point is one of its rounded edges or corners.

Nothing here assumes the robot is convex: ``h_R`` is a maximum over its points.
The bound is the largest ``L(n)`` over the obstacle normal at ``point`` (the
solver's point), the robot normal there, and the 30 candidate normals of the box
dual (the 3 + 3 face normals and their 9 cross products, both signs), floored at
0 (the clearance is never negative). At a converged closest point of a regular
robot the obstacle normal gives the exact value (strong duality for two convex
bodies: the supporting plane at the contact separates them).

For a bent robot the support is closed form: ``d . B(u)`` is linear in ``u_y``
and ``u_z``, and in ``u_x`` its stationary points satisfy
``d_x cos(kappa u_x) + d_y sin(kappa u_x) = 0`` for every ``u_y``, so the maximum
over the box is attained at ``u_y = +-sigma_2``, ``u_z = +-sigma_3`` and ``u_x``
one of ``+-sigma_1`` or the (at most two) stationary ones in range; it is written
in the series-safe form of :func:`lpjax.geometry.bent.bend` (no ``1 / kappa``), so
``kappa = 0`` is an ordinary value.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from ..geometry import bent as _bent
from ..geometry.bent import sin_over
from ..geometry.shapes import BentCuboid, Cuboid
from ..se3 import Pose
from . import _kernels as K
from . import _solver as S
from .clearance import _check_inputs, _leaves

Array = jax.Array

#: Pieces along the arc of a bent robot (each bounded by its own plane).
DEFAULT_PIECES = 16


def lp_dual_norm(d: Array, sigma: Array, p: Array) -> Array:
    """Support function of the unit Lp body with half-lengths ``sigma``:
    ``h(d) = ||sigma * d||_q``, ``q = p / (p - 1)``, along the last axis."""
    q = p / (p - 1.0)
    return K.lp_value(sigma * d, jnp.ones_like(sigma), q)


def bent_box_support(
    d: Array, sigma: Array, kappa: Array, lo: Array | None = None, hi: Array | None = None
) -> Array:
    """``max d . B(u)`` over ``lo <= u_x <= hi`` (default the whole length ``+-sigma_1``),
    ``|u_y| <= sigma_2``, ``|u_z| <= sigma_3``, for one direction ``d`` (3,), robot frame.

    With ``th = kappa u_x``: ``d . B(u) = u_y g(th) - d_x u_x sinc(th)
    - d_y (kappa u_x^2 / 2) sinc(th / 2)^2 + d_z u_z``, ``g = -d_x sin th + d_y cos th``.
    """
    dx, dy, dz = d[0], d[1], d[2]
    s2, s3 = sigma[1], sigma[2]
    lo = -sigma[0] if lo is None else lo
    hi = sigma[0] if hi is None else hi
    # Stationary bend angles: d_x cos th + d_y sin th = 0, th = atan2(-d_x, d_y) and
    # the one half a turn away (|th| < pi on every valid body: the bend angle is below
    # 2 pi).
    t1 = jnp.arctan2(-dx, dy)
    t2 = t1 - jnp.where(t1 > 0, jnp.pi, -jnp.pi)
    k_safe = jnp.where(kappa == 0.0, 1.0, kappa)

    def cand(th_stat):
        x = th_stat / k_safe
        ok = (kappa != 0.0) & (x >= lo) & (x <= hi)
        return jnp.where(ok, x, hi), ok

    x1, ok1 = cand(t1)
    x2, ok2 = cand(t2)
    xs = jnp.stack([lo, hi, x1, x2])
    oks = jnp.stack([True, True, ok1, ok2])
    th = kappa * xs
    g = -dx * jnp.sin(th) + dy * jnp.cos(th)
    rest = -dx * xs * sin_over(th) - dy * 0.5 * kappa * xs * xs * sin_over(0.5 * th) ** 2
    val = s2 * jnp.abs(g) + rest
    return jnp.max(jnp.where(oks, val, -jnp.inf)) + s3 * jnp.abs(dz)


def _bound_over(dirs, ok, a, b, h_r, hl_o, p_o):
    """max over unit directions n of L(n) = (n.b - h_R(-A^T n)) / h_O(n)."""
    nrm = jnp.sqrt(jnp.sum(dirs * dirs, axis=-1))
    ok = ok & (nrm > 1e-12)
    d = dirs / jnp.where(ok, nrm, 1.0)[:, None]
    hr = jax.vmap(h_r)(-K.mm(d, a))  # rows: -A^T n (robot frame)
    ho = jax.vmap(lambda e: lp_dual_norm(e, hl_o, p_o))(d)
    low = (K.mv(d, b) - hr) / jnp.maximum(ho, 1e-300)
    return jnp.max(jnp.where(ok & (ho > 0), low, -jnp.inf))


def _pair_bound(th, point, bent, pieces):
    hl_r, p_r, k_r, pos_r, q_r, hl_o, p_o, pos_o, q_o = th
    a, b = K.relative_frame(pos_r, q_r, pos_o, q_o)
    w = K.mv(a, point) + b
    _, n_o = K.lp_value_grad(w, hl_o, p_o)
    if bent:
        _, g_f = K.bent_value_grad(point, hl_r, k_r, p_r)
    else:
        _, g_f = K.lp_value_grad(point, hl_r, p_r)
    at_point = jnp.stack([n_o, -K.mv(a, g_f)])
    if not bent:
        d_box, ok_box = S.seed_directions(a)
        dirs = jnp.concatenate([at_point, d_box])
        ok = jnp.concatenate([jnp.array([True, True]), ok_box])
        lower = _bound_over(dirs, ok, a, b, lambda e: lp_dual_norm(e, hl_r, p_r), hl_o, p_o)
    else:
        # The bent body is not convex: one plane cannot separate a concave face
        # wrapped around an obstacle. Cut it into `pieces` along the arc; each piece
        # gets its own best plane, the bound is the smallest over the pieces.
        edges = hl_r[0] * (2.0 * jnp.arange(pieces + 1) / pieces - 1.0)

        def piece(lo, hi):
            mid = 0.5 * (lo + hi)
            frame = _bent.bend_jacobian(jnp.stack([mid, 0.0 * mid, 0.0 * mid]), k_r)
            d_box, ok_box = S.seed_directions(K.mm(a, frame))
            dirs = jnp.concatenate([at_point, d_box])
            ok = jnp.concatenate([jnp.array([True, True]), ok_box])
            return _bound_over(
                dirs, ok, a, b, lambda e: bent_box_support(e, hl_r, k_r, lo, hi), hl_o, p_o
            )

        lower = jnp.min(jax.vmap(piece)(edges[:-1], edges[1:]))
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in th]))
    return jnp.where(finite, jnp.maximum(lower, 0.0), jnp.nan)


def clearance_lower_bound(
    robot: Cuboid | BentCuboid,
    robot_pose: Pose,
    obstacle: Cuboid,
    obstacle_pose: Pose,
    point: Array | None = None,
    *,
    pieces: int = DEFAULT_PIECES,
) -> Array:
    r"""A certified lower bound of :func:`lpjax.clearance`'s minimum, batched.

    .. math::  0 \le \text{lower} \le \min_{v \in \mathcal{B}_r}
               N_o(g_o^{-1}(g_r(v))) \le \text{value}

    for every input, whether or not the clearance solve converged (module
    docstring: supporting planes, weak duality). ``lower > 1`` certifies that the
    two Lp bodies do not touch.

    Args:
        robot, robot_pose, obstacle, obstacle_pose: as for :func:`lpjax.clearance`
            (leading batch axes broadcast against each other).
        point: robot-frame points (..., 3) whose normals are tried first, e.g.
            ``clearance(...).point``; default the robot centre (the bound then rests
            on the 30 box-dual normals alone and is looser).
        pieces: bent robots only: the body is cut into this many pieces along its
            arc, each separated from the obstacle by its own plane (more: tighter
            on concave contacts, slower).

    Returns:
        (...) float64, the broadcast batch shape; at a converged closest point of
        a regular robot it equals the clearance to rounding.

    Raises:
        ValueError: as :func:`lpjax.clearance` for the poses and shapes; ``point``
            without a trailing axis of 3 or with a batch shape that does not
            broadcast.
    """
    _check_inputs(robot, robot_pose, obstacle, obstacle_pose)
    bent = isinstance(robot, BentCuboid)
    if int(pieces) < 1:
        raise ValueError(f"pieces: expected a positive integer, got {pieces!r}")
    pair_batch, leaves = _leaves(robot, robot_pose, obstacle, obstacle_pose)
    batch = pair_batch
    pt = jnp.zeros(3) if point is None else jnp.asarray(point, jnp.float64)
    if pt.ndim < 1 or pt.shape[-1] != 3:
        raise ValueError(f"point: expected shape (..., 3), got {tuple(pt.shape)}")
    try:
        batch = tuple(np.broadcast_shapes(batch, pt.shape[:-1]))
    except ValueError:
        raise ValueError(
            f"point: batch shape {tuple(pt.shape[:-1])} does not broadcast against the "
            f"pairs' batch shape {batch}"
        ) from None
    n = int(np.prod(batch)) if batch else 1
    cores = [x.shape[len(pair_batch) :] for x in leaves]  # as _leaves broadcast them
    flat = [
        jnp.broadcast_to(x, batch + c).reshape((n,) + c) for x, c in zip(leaves, cores, strict=True)
    ]
    pts = jnp.broadcast_to(pt, batch + (3,)).reshape(n, 3)
    out = _bound_flat(tuple(flat), pts, bent=bent, pieces=int(pieces))
    return out.reshape(batch)


@functools.partial(jax.jit, static_argnames=("bent", "pieces"))
def _bound_flat(leaves, pts, *, bent, pieces):
    return jax.vmap(lambda th, v: _pair_bound(th, v, bent, pieces))(leaves, pts)
