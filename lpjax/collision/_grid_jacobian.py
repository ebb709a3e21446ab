r"""Closed-form Jacobians of the regular robot's safety residuals over a (T, M) grid.

:func:`lpjax.collision.residuals_and_jacobian` for a regular robot (a
:class:`~lpjax.Cuboid`) is evaluated here by hand instead of by ``jax.jacfwd``,
in structure-of-arrays form: every scalar of a pair is its own (T, M) array (node
quantities (T, 1), obstacle quantities (1, M)), so every operation is a fused
elementwise loop over contiguous pairs. The forward-mode version carries the
eleven tangent directions as a minor axis of length 11 next to coordinate axes of
length 3 and ran at ~1/8 of the residuals' own rate; this one at about 1/3, 1.7-2.3x
the forward-mode rate (``benchmarks/clearance.py --only jacobian``, 2026-12-14).

With ``A = R_j^T R_t(q)``, ``b = R_j^T (t - t_j)``, ``w = A v + b``,
``(N_j, g_j, H_j)`` the obstacle norm, gradient and Hessian at ``w`` and
``(F, g_F, H_F)`` the robot's at ``v`` (formulas of :mod:`lpjax.geometry.lp`, the
Hessian diagonal in its cancellation-free form), ``n = A^T g_j`` and for a
direction ``d`` of ``(t, q, v)``:

.. math::

    dw = R_j^T dt + R_j^T (dR_t\,v) + A\,dv, \qquad
    dn = A^T H_j\,dw + dR_t^T R_j g_j, \qquad dN_j = g_j \cdot dw .

The residuals are those of :func:`~lpjax.collision.multiplier_residuals`
(``[n + lam g_F, F - 1]``, ``[lam, N_j - 1 - margin]``) and
:func:`~lpjax.collision.paper_residuals` (``[n - g_F (v.n), F - 1]``,
``[-(n.v), N_j - 1 - margin]``), differentiated by the product rule with
``d g_F = H_F dv``. The quaternion derivative is that of the homogeneous rotation
formula used everywhere in lpjax (:func:`lpjax.se3.quat_to_matrix`), i.e. of the
unnormalised quaternion, exactly as autodiff of the residual kernels gives it.
Checked against ``jax.jacfwd`` of the kernels in ``tests/test_constraints.py``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _config  # noqa: F401  (x64)
from .. import _fastmath as _fm
from ..se3 import _quat_to_matrix1
from ._kernels import _FLOOR

Array = jax.Array


def _lp_all(x: list[Array], s: list[Array], p: Array):
    """(N, grad N, Hessian N as {(i, j): H_ij, i <= j}) of coordinate lists (SoA)."""
    a = [jnp.abs(xi) / si for xi, si in zip(x, s, strict=True)]
    m = jnp.maximum(jnp.maximum(a[0], a[1]), a[2])
    safe = m > 0
    m_s = jnp.where(safe, m, 1.0)
    r = [jnp.maximum(jnp.where(safe, ai / m_s, 0.5), _FLOOR) for ai in a]
    la = [_fm.log(ri) for ri in r]
    big_s = jnp.exp(p * la[0]) + jnp.exp(p * la[1]) + jnp.exp(p * la[2])
    ls_p = _fm.log(big_s) / p
    c = jnp.exp(-ls_p)  # m / N
    n = jnp.where(safe, m_s / c, 0.0)
    gm = [jnp.exp((p - 1.0) * (lai - ls_p)) for lai in la]  # q_i^(p-1), q_i = a_i / N
    q = [ri * c for ri in r]
    g = [jnp.where(safe, jnp.sign(xi) / si * gi, 0.0) for xi, si, gi in zip(x, s, gm, strict=True)]
    k = jnp.where(safe, (p - 1.0) / jnp.where(safe, n, 1.0), 0.0)
    qp = [gi * qi for gi, qi in zip(gm, q, strict=True)]  # q_i^p, summing to 1
    h = {}
    for i in range(3):
        others = qp[(i + 1) % 3] + qp[(i + 2) % 3]  # 1 - q_i^p without cancellation
        h[i, i] = k * gm[i] / (q[i] * s[i] * s[i]) * others
        for j in range(i + 1, 3):
            h[i, j] = -k * g[i] * g[j]
    return n, g, h


def _hv(h: dict, d: list[Array]) -> list[Array]:
    def hij(i, j):
        return h[min(i, j), max(i, j)]

    return [hij(i, 0) * d[0] + hij(i, 1) * d[1] + hij(i, 2) * d[2] for i in range(3)]


def _rows(shape_leaf: Array, axis: int) -> list[Array]:
    """Split a (3,) or batched (K, 3) leaf into three arrays broadcasting over the grid."""
    x = jnp.asarray(shape_leaf, jnp.float64)
    if x.ndim == 1:
        return [x[..., i].reshape(1, 1) for i in range(3)]
    return [jnp.expand_dims(x[:, i], axis) for i in range(3)]


def _scalar(leaf: Array, axis: int) -> Array:
    x = jnp.asarray(leaf, jnp.float64)
    return x.reshape(1, 1) if x.ndim == 0 else jnp.expand_dims(x, axis)


def regular_grid_jacobian(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin):
    """Residuals and Jacobians, (T, M, 6) and (T, M, 6, k), for a regular robot.

    Returns ``(eq, ineq, d_pos, d_quat, d_v, d_lam)`` (``d_lam`` zero for the paper
    form). Arguments as in :func:`lpjax.collision.residuals_and_jacobian`.

    The scalar columns are computed inside a ``lax.cond`` (taken whenever ``v`` and
    ``lam`` are finite; otherwise every output is NaN) only to make them a
    materialisation boundary: without it XLA:CPU fuses the 60 column computations
    into the concatenation that lays them out and recomputes their shared terms
    for every output element (measured 1.0e6 against 1.6e6 pairs/s; an
    ``optimization_barrier`` is removed by the compiler).
    """
    args = (robot, robot_poses, obstacles, obstacle_poses, v, lam, margin)

    def compute(args):
        return _columns(form, *args)

    def nan(args):
        return jax.tree.map(lambda x: jnp.full(x.shape, jnp.nan), jax.eval_shape(compute, args))

    ok = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(lam))
    eq, ineq, cols, d_lam = jax.lax.cond(ok, compute, nan, args)

    def stack(xs):
        return jnp.stack(xs, axis=-1)

    def block(ds):  # directions -> (T, M, 6, len(ds))
        return jnp.stack([stack(cols[d]) for d in ds], axis=-1)

    return (
        stack(eq),
        stack(ineq),
        block(range(3)),
        block(range(3, 7)),
        block(range(7, 10)),
        stack(d_lam),
    )


def _columns(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin):
    """The residuals and derivative columns as lists of (T, M) arrays."""
    # node (T, 1) and obstacle (1, M) quantities
    qr = jnp.asarray(robot_poses.quaternion, jnp.float64)
    rr = jax.vmap(_quat_to_matrix1)(qr)  # (T, 3, 3)
    drr = jax.vmap(jax.jacfwd(_quat_to_matrix1))(qr)  # (T, 3, 3, 4)
    ro = jax.vmap(_quat_to_matrix1)(jnp.asarray(obstacle_poses.quaternion, jnp.float64))
    t = [robot_poses.position[:, i][:, None] for i in range(3)]
    to = [obstacle_poses.position[:, i][None, :] for i in range(3)]
    R = [[rr[:, i, j][:, None] for j in range(3)] for i in range(3)]
    dR = [[[drr[:, i, j, k][:, None] for k in range(4)] for j in range(3)] for i in range(3)]
    Ro = [[ro[:, i, j][None, :] for j in range(3)] for i in range(3)]
    s_r = _rows(robot.half_lengths, 1)
    p_r = _scalar(robot.p, 1)
    s_o = _rows(obstacles.half_lengths, 0)
    p_o = _scalar(obstacles.p, 0)
    vv = [v[..., i] for i in range(3)]
    lam = jnp.asarray(lam, jnp.float64)
    zero = jnp.zeros_like(vv[0])

    # pair quantities (T, M)
    A = [[sum(Ro[k][i] * R[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
    dt = [t[k] - to[k] for k in range(3)]
    w = [
        sum(A[i][j] * vv[j] for j in range(3)) + sum(Ro[k][i] * dt[k] for k in range(3))
        for i in range(3)
    ]
    n_o, g_o, h_o = _lp_all(w, s_o, p_o)
    f, g_f, h_f = _lp_all(vv, s_r, p_r)
    nrm = [sum(A[i][j] * g_o[i] for i in range(3)) for j in range(3)]  # n = A^T g_o
    hvec = [sum(Ro[i][k] * g_o[k] for k in range(3)) for i in range(3)]  # R_j g_o

    # directions: position (3), quaternion (4), v (3)
    dws = [[Ro[j][i] for i in range(3)] for j in range(3)]
    dRv = [[sum(dR[i][j][l] * vv[j] for j in range(3)) for i in range(3)] for l in range(4)]
    dws += [[sum(Ro[k][i] * dRv[l][k] for k in range(3)) for i in range(3)] for l in range(4)]
    dws += [[A[i][j] for i in range(3)] for j in range(3)]
    extra = (
        [None] * 3
        + [[sum(dR[k][j][l] * hvec[k] for k in range(3)) for j in range(3)] for l in range(4)]
        + [None] * 3
    )

    vn = sum(vv[i] * nrm[i] for i in range(3))
    cols = []  # one list of 6 residual derivatives per direction
    for d, (dw, ex) in enumerate(zip(dws, extra, strict=True)):
        hd = _hv(h_o, dw)
        dn = [sum(A[i][j] * hd[i] for i in range(3)) for j in range(3)]
        if ex is not None:
            dn = [dn[j] + ex[j] for j in range(3)]
        dno = sum(g_o[i] * dw[i] for i in range(3))
        jv = d - 7  # index of the v direction, or negative
        if jv >= 0:
            hcol = [h_f[min(i, jv), max(i, jv)] for i in range(3)]  # d g_F / d v_jv
        if form == "multiplier":
            if jv >= 0:
                eq = [dn[i] + lam * hcol[i] for i in range(3)] + [g_f[jv]]
            else:
                eq = dn + [zero]
            cols.append(eq + [zero, dno])
        else:
            vdn = sum(vv[i] * dn[i] for i in range(3))
            if jv >= 0:
                dvn = vdn + nrm[jv]
                eq = [dn[i] - hcol[i] * vn - g_f[i] * dvn for i in range(3)] + [g_f[jv]]
                sign = -dvn
            else:
                eq = [dn[i] - g_f[i] * vdn for i in range(3)] + [zero]
                sign = -vdn
            cols.append(eq + [sign, dno])
    margin = jnp.asarray(margin, jnp.float64)
    if form == "multiplier":
        eq = [nrm[i] + lam * g_f[i] for i in range(3)] + [f - 1.0]
        ineq = [lam, n_o - 1.0 - margin]
        d_lam = g_f + [zero, jnp.ones_like(zero), zero]
    else:
        eq = [nrm[i] - g_f[i] * vn for i in range(3)] + [f - 1.0]
        ineq = [-vn, n_o - 1.0 - margin]
        d_lam = [zero] * 6
    shape = vv[0].shape

    def full(xs):
        return [jnp.broadcast_to(x, shape) for x in xs]

    return full(eq), full(ineq), [full(c) for c in cols], full(d_lam)
