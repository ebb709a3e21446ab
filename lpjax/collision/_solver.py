r"""Single-pair closest-point kernel behind :func:`lpjax.collision.clearance`.

Problem (paper eqn two_stage_opt): with ``w = A v + b`` the obstacle-frame image
of a robot-frame point,

.. math::  t^* = \min_{v \in \text{robot body}} N_o(A v + b).

**Why not Newton on the KKT system in v.** For p = 200..1000 the Lp surfaces are
flat faces joined by roundings of width ~ sigma / p: in point coordinates the
normal turns through 90 degrees over a distance sigma / p (basin of Newton ~
sigma / p), in normal coordinates a face shrinks to an exponentially small set.
Point-Newton, trust regions and p-continuation all need tens of iterations and
still stall on some edge-edge pairs (measured while designing this module).

**The chart.** On the Lp sphere ``sum_i a_i^p = 1`` (``a_i = |u_i| / sigma_i``) the
normal has components ``m_i = a_i^(p-1)`` (times ``sign(u_i) / sigma_i``). Each pair
``(a_i, m_i)`` lies on the "hockey stick" ``m = a^(p-1)``, and we parametrise it
per axis by a scalar ``y`` with **both** ``a`` and ``m`` Lipschitz with constant 1:

.. math::

    |y| \le a_0:\ a = |y|,\ m = a^{p-1}; \qquad
    |y| > a_0:\ m = m_0 + |y| - a_0,\ a = m^{1/(p-1)},

with ``a_0 = (p-1)^{-1/(p-2)}`` (where ``dm/da = 1``) and ``m_0 = a_0^{p-1}``; the
map is C^1 and ``u_i = sigma_i sign(y_i) a(|y_i|)``. A free coordinate (on a
face) is a point coordinate, a saturated one (on an edge or corner) is a normal
coordinate, and Newton never has to know which. The surface equation is
``sum_i a_i m_i = 1``, exact on the chart.

**The system.** Unknowns ``y_r`` (robot, unbent coordinates ``u``), ``y_o``
(obstacle point ``w~`` on its unit surface), the level ``t`` and ``log kappa``
(kappa > 0 is the sign condition, Prop. 4; the log keeps Newton away from the
stationary points where the normals point the same way, e.g. the maximum):

.. math::

    A B(u) + b - t\,\tilde w = 0 \ (3), \qquad
    n_u + \kappa\, J_B(u)^\top A^\top n_o = 0 \ (3), \qquad
    \textstyle\sum a_r m_r = 1,\ \sum a_o m_o = 1,

with ``n_u = sign(u) m_r / sigma_r`` the gradient of the unbent norm,
``n_o = sign(w~) m_o / sigma_o``, ``B`` the bend map (identity for a regular
robot) and ``J_B = dB/du``. Eight equations, eight unknowns, every Jacobian
entry bounded. Newton with the step clipped to 0.5 per chart coordinate.

**The seed.** For boxes (p = inf) the growth distance is a linear program whose
dual is ``max_d (d.b - h_r(-A^T d)) / h_o(d)`` with L1 support functions; the
maximum is attained on one of 30 directions (the 3 obstacle axes, the 3 robot
axes and their 9 cross products, both signs), so it is found exactly by
evaluating 30 candidates (no transcendental function). The seed is the pair of
exact Lp support points in the winning direction, with matched normals. For a
bent robot the body is cut into ``pieces`` straight boxes along its arc; the best
``starts`` (piece, direction) candidates (cut faces excluded), the best points of
a fixed grid on the unbent surface (ranked by the obstacle's box norm) and the
surface point below the obstacle centre are all solved, and the lowest surface
value wins (the body is not convex: Remark 5).

Everything is fixed-size and branch-free, so the kernel vmaps and jits.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import _config  # noqa: F401  (x64)
from .. import _fastmath as _fm
from ..geometry import bent as _bent
from . import _kernels as K

Array = jax.Array

CLIP = 0.5  # maximal Newton step per chart coordinate (the hockey stick has unit speed)
TOL = 1e-10  # residual norm counted as converged (residuals are O(1)-scaled)


# ----------------------------------------------------------------------------- the chart
# Traced once per argument signature (jax.jit; see lpjax/collision/_kernels.py).
@jax.jit
def curve_consts(p: Array) -> tuple[Array, Array]:
    """(a0, m0) of the hockey-stick chart; a0 = 1 at p = 2 (the curve is then a = m)."""
    big = p > 2.0 + 1e-9
    pp = jnp.where(big, p, 3.0)
    a0 = jnp.where(big, jnp.exp(-_fm.log(pp - 1.0) / (pp - 2.0)), 1.0)
    m0 = jnp.where(big, jnp.exp((pp - 1.0) * _fm.log(a0)), 1.0)
    return a0, m0


@jax.jit
def curve(y: Array, p: Array, a0: Array, m0: Array):
    """Chart y -> (sign, a, m, da/d|y|, dm/d|y|), elementwise. One log and one exp."""
    s = jnp.where(y < 0, -1.0, 1.0)
    ay = jnp.abs(y)
    low = ay <= a0
    z = jnp.where(low, ay, m0 + ay - a0)
    lz = _fm.log(jnp.maximum(z, K._FLOOR))
    e = jnp.exp(jnp.where(low, (p - 1.0) * lz, lz / (p - 1.0)))
    a = jnp.where(low, ay, e)
    m = jnp.where(low, e, z)
    da = jnp.where(low, 1.0, a / ((p - 1.0) * jnp.maximum(z, K._FLOOR)))
    # dm/da = (p-1) a^(p-2) = (p-1) m / a on the low branch (0 at a = 0 for p > 2).
    dm = jnp.where(low, (p - 1.0) * m / jnp.maximum(ay, K._FLOOR), 1.0)
    return s, a, m, da, dm


@jax.jit
def curve_inv(a: Array, p: Array, a0: Array, m0: Array) -> Array:
    """|y| of a normalised coordinate a >= 0 (inverse of :func:`curve` on the stick)."""
    m = jnp.exp((p - 1.0) * _fm.log(jnp.maximum(a, K._FLOOR)))
    return jnp.where(a <= a0, a, a0 + m - m0)


# ----------------------------------------------------------------------------- linear algebra
@jax.jit(static_argnames=("barrier",))
def solve_dense(m: list[list[Array]], r: list[Array], barrier: bool = True) -> list[Array]:
    """Solve M x = r (small, unrolled) by Gaussian elimination with partial pivoting.

    Written on scalars so that, vmapped, every operation is elementwise over the
    batch (``jnp.linalg.solve`` would issue one LAPACK call per small matrix on CPU).
    """
    n = len(r)
    m = [list(row) for row in m]
    r = list(r)
    tiny = 1e-300
    for k in range(n):
        best = jnp.abs(m[k][k])
        idx = jnp.zeros_like(best, dtype=jnp.int32) + k
        for i in range(k + 1, n):
            cand = jnp.abs(m[i][k])
            take = cand > best
            best = jnp.where(take, cand, best)
            idx = jnp.where(take, i, idx)
        row_k = m[k][k:]
        rk = r[k]
        new_k = list(row_k)
        new_rk = rk
        for i in range(k + 1, n):
            sel = idx == i
            new_k = [jnp.where(sel, m[i][k + j], new_k[j]) for j in range(n - k)]
            new_rk = jnp.where(sel, r[i], new_rk)
            m[i][k:] = [jnp.where(sel, row_k[j], m[i][k + j]) for j in range(n - k)]
            r[i] = jnp.where(sel, rk, r[i])
        m[k][k:] = new_k
        r[k] = new_rk
        piv = m[k][k]
        piv = jnp.where(jnp.abs(piv) > tiny, piv, jnp.where(piv < 0, -tiny, tiny))
        m[k][k] = piv
        for i in range(k + 1, n):
            f = m[i][k] / piv
            for j in range(k + 1, n):
                m[i][j] = m[i][j] - f * m[k][j]
            r[i] = r[i] - f * r[k]
        # Materialise each reduced system: otherwise XLA fuses every later entry
        # with its whole elimination history, once per consumer (slow to compile).
        if barrier:
            m, r = jax.lax.optimization_barrier((m, r))
    x = [None] * n
    for k in range(n - 1, -1, -1):
        acc = r[k]
        for j in range(k + 1, n):
            acc = acc - m[k][j] * x[j]
        x[k] = acc / m[k][k]
    return x


def solve_matrix(mat: Array, rhs: Array) -> Array:
    """:func:`solve_dense` for an (n, n) array and an (n,) right-hand side.

    Without optimisation barriers: used on tangents (the implicit-function step),
    where a barrier holding primal and tangent values together would not transpose.
    """
    n = mat.shape[0]
    x = solve_dense(
        [[mat[i, j] for j in range(n)] for i in range(n)], [rhs[i] for i in range(n)], False
    )
    return jnp.stack(x)


# ----------------------------------------------------------------------------- seeding
def _surface_grid(counts: tuple[int, int, int]):
    """Points of the unit cube's surface on a grid with counts[i] points along axis i, (k, 3)."""
    import numpy as np

    axes = [np.linspace(-1.0, 1.0, c) for c in counts]
    pts = set()
    for axis in range(3):
        o1, o2 = [i for i in range(3) if i != axis]
        for sign in (-1.0, 1.0):
            for x in axes[o1]:
                for y in axes[o2]:
                    q = [0.0, 0.0, 0.0]
                    q[axis] = sign
                    q[o1] = float(x)
                    q[o2] = float(y)
                    pts.add(tuple(q))
    return np.array(sorted(pts))


def _unit(v: Array) -> tuple[Array, Array]:
    n = jnp.sqrt(jnp.sum(v * v, axis=-1))
    ok = n > 1e-6
    return v / jnp.where(ok, n, 1.0)[..., None], ok


@jax.jit
def seed_directions(a: Array) -> tuple[Array, Array]:
    """The 30 candidate contact normals (obstacle frame) of the box dual, (30, 3), valid mask."""
    eye = jnp.eye(3, dtype=a.dtype)
    cols = [eye[j] for j in range(3)] + [a[:, i] for i in range(3)]
    cols += [jnp.cross(eye[j], a[:, i]) for j in range(3) for i in range(3)]
    d, ok = _unit(jnp.stack(cols))
    return jnp.concatenate([d, -d]), jnp.concatenate([ok, ok])


@jax.jit
def box_dual(a: Array, b: Array, s_r: Array, s_o: Array, d: Array, ok: Array) -> Array:
    """phi(d) = (d.b - h_r(-A^T d)) / h_o(d) with box support functions, (30,)."""
    h_r = jnp.sum(s_r[None, :] * jnp.abs(K.mm(d, a)), axis=-1)  # rows: A^T d
    h_o = jnp.sum(s_o[None, :] * jnp.abs(d), axis=-1)
    phi = (K.mv(d, b) - h_r) / h_o
    return jnp.where(ok, phi, -jnp.inf)


@jax.jit
def lp_support(c: Array, sigma: Array, p: Array) -> Array:
    """Point of the unit Lp surface whose outward normal is along c (closed form).

    S(c) = sigma * grad ||sigma * c||_q, q = p / (p - 1) (the dual norm).
    """
    q = p / (p - 1.0)
    _, g = K.lp_value_grad(sigma * c, jnp.ones_like(sigma), q)
    return sigma * g


# ----------------------------------------------------------------------------- Newton
@jax.jit(static_argnames=("bent",))
def _step(x, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent):
    """One Newton step on the contact system, by structured elimination.

    Per obstacle axis j the unknown dy_o,j enters only row j of e1 (coefficient
    -alpha_j = -t sigma_j da_j) and row j of P e2 (beta_j = kappa dm_j / sigma_j),
    where P = (J_B^T A^T)^{-1} = A J_B^{-T} maps e2 to the obstacle frame. Since
    max(da, dm) = 1 on the chart, alpha_j^2 + beta_j^2 never vanishes: the pair of
    rows is combined into one equation free of dy_o,j, and dy_o,j is recovered by
    least squares from the two. What is left is 5 x 5 in (dy_r, dt, dlog kappa),
    solved with partial pivoting. Returns (dx (8,), residual norm).
    """
    a0r, m0r, a0o, m0o = consts
    y_r, y_o, t, lk = x[:3], x[3:6], x[6], x[7]
    kap = jnp.exp(lk)
    sr_, ar, mr, dar, dmr = curve(y_r, p_r, a0r, m0r)
    so_, ao, mo, dao, dmo = curve(y_o, p_o, a0o, m0o)
    sr_, ar, mr, dar, dmr, so_, ao, mo, dao, dmo = jax.lax.optimization_barrier(
        (sr_, ar, mr, dar, dmr, so_, ao, mo, dao, dmo)
    )
    u = s_r * sr_ * ar
    wt = s_o * so_ * ao
    n_u = sr_ * mr / s_r
    n_o = so_ * mo / s_o
    d_r = s_r * dar
    m_r = dmr / s_r
    g = K.tv(a, n_o)
    if bent:
        v = _bent.bend(u, kappa_r)
        jb = _bent.bend_jacobian(u, kappa_r)
        th = kappa_r * u[0]
        c, s = jnp.cos(th), jnp.sin(th)
        r = 1.0 + kappa_r * u[1]
        gx, gy, gz = g[0], g[1], g[2]
        jtg = jnp.stack([-r * c * gx - r * s * gy, -s * gx + c * gy, gz])
        zero = 0.0 * gz
        h = jnp.stack(
            [
                jnp.stack([kappa_r * r * (s * gx - c * gy), -kappa_r * (c * gx + s * gy), zero]),
                jnp.stack([-kappa_r * (c * gx + s * gy), zero, zero]),
                jnp.stack([zero, zero, zero]),
            ]
        )  # h[k, comp] = d (J^T g)_comp / d u_k
        jinvt = jnp.stack(
            [
                jnp.stack([-c / r, -s, zero]),
                jnp.stack([-s / r, c, zero]),
                jnp.stack([zero, zero, zero + 1.0]),
            ]
        )
        pmat = K.mm(a, jinvt)
        l1 = K.mm(a, jb) * d_r[None, :]
        l2 = K.mm(pmat, jnp.diag(m_r) + kap * h.T * d_r[None, :])
    else:
        v = u
        jtg = g
        pmat = a
        l1 = a * d_r[None, :]
        l2 = a * m_r[None, :]
    e1 = K.mv(a, v) + b - t * wt
    e2 = n_u + kap * jtg
    pe2 = K.mv(pmat, e2)
    e3 = jnp.sum(ar * mr) - 1.0
    e4 = jnp.sum(ao * mo) - 1.0
    rnorm = jnp.sqrt(jnp.sum(e1 * e1) + jnp.sum(e2 * e2) + e3 * e3 + e4 * e4)
    c3 = sr_ * (dar * mr + ar * dmr)
    c4 = so_ * (dao * mo + ao * dmo)
    alpha = t * s_o * dao
    beta = kap * dmo / s_o
    wgt = c4 / (alpha * alpha + beta * beta)
    kn = kap * n_o
    rows = []
    rhs = []
    for j in range(3):
        cr = beta[j] * l1[j] + alpha[j] * l2[j]
        rows.append([cr[0], cr[1], cr[2], -beta[j] * wt[j], alpha[j] * kn[j]])
        rhs.append(-(beta[j] * e1[j] + alpha[j] * pe2[j]))
    z = 0.0 * e3
    rows.append([c3[0], c3[1], c3[2], z, z])
    rhs.append(-e3)
    c4r = K.tv(l1, wgt * alpha) - K.tv(l2, wgt * beta)
    rows.append([c4r[0], c4r[1], c4r[2], -jnp.sum(wgt * alpha * wt), -jnp.sum(wgt * beta * kn)])
    rhs.append(-e4 - jnp.sum(wgt * (alpha * e1 - beta * pe2)))
    rows, rhs = jax.lax.optimization_barrier((rows, rhs))
    sol = solve_dense(rows, rhs)
    dyr = jnp.stack(sol[:3])
    dt, dk = sol[3], sol[4]
    r1 = K.mv(l1, dyr) - wt * dt + e1
    r2 = -(K.mv(l2, dyr) + kn * dk + pe2)
    dyo = (alpha * r1 + beta * r2) / (alpha * alpha + beta * beta)
    return jnp.concatenate([dyr, dyo, jnp.stack([dt, dk])]), rnorm, v


def _newton(x, args, iters):
    """``iters`` Newton steps (a Python int or a traced integer: one program for every
    count)."""

    def body(_, carry):
        x, count = carry
        dx, rnorm, _ = _step(x, *args)
        big = jnp.maximum(jnp.max(jnp.abs(dx[:6])), 0.25 * jnp.abs(dx[7]))
        scale = jnp.minimum(1.0, CLIP / jnp.maximum(big, 1e-300))
        # t stays positive: the contact level of a body that does not hold the
        # obstacle centre.
        x_new = x + scale * dx
        x_new = x_new.at[6].set(jnp.maximum(x_new[6], 0.1 * x[6]))
        x_new = jnp.where(jnp.all(jnp.isfinite(x_new)), x_new, x)
        return x_new, count + (rnorm > TOL).astype(jnp.int32)

    x, count = jax.lax.fori_loop(0, iters, body, (x, jnp.zeros((), jnp.int32)))
    _, rnorm, v = _step(x, *args)
    a0r, m0r = args[-2][0], args[-2][1]
    sr_, ar, _, _, _ = curve(x[:3], args[3], a0r, m0r)
    u = args[2] * sr_ * ar
    return x, u, v, rnorm, count


@jax.jit
def _gauss_seidel(u, wt, t, a, b, s_r, p_r, kappa_r, s_o, p_o, a0r, a0o):
    """Bent seeds: take the free coordinates of each support point from the other body.

    A piece's support map fixes its saturated coordinates (edges and corners seen
    along the contact normal) but not the free ones (position along the arc, on a
    face); one Gauss-Seidel pass takes those from the other body.
    """
    free_r = jnp.abs(u) / s_r < a0r
    v_o = K.tv(a, t * wt - b)
    u_o = _bent.unbend(v_o, kappa_r)
    u = jnp.where(free_r, jnp.clip(u_o, -s_r, s_r), u)
    u = u / jnp.maximum(K.lp_value(u, s_r, p_r), 1e-300)
    v = _bent.bend(u, kappa_r)
    w_r = (K.mv(a, v) + b) / t
    free_o = jnp.abs(wt) / s_o < a0o
    wt = jnp.where(free_o, jnp.clip(w_r, -s_o, s_o), wt)
    wt = wt / jnp.maximum(K.lp_value(wt, s_o, p_o), 1e-300)
    return u, wt


@jax.jit(static_argnames=("bent", "refine"))
def _seed_state(u, wt, t, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent, refine=True):
    a0r, m0r, a0o, m0o = consts
    if bent and refine:
        u, wt = _gauss_seidel(u, wt, t, a, b, s_r, p_r, kappa_r, s_o, p_o, a0r, a0o)
    y_r = jnp.where(u < 0, -1.0, 1.0) * curve_inv(jnp.abs(u) / s_r, p_r, a0r, m0r)
    y_o = jnp.where(wt < 0, -1.0, 1.0) * curve_inv(jnp.abs(wt) / s_o, p_o, a0o, m0o)
    sr_, _, mr, _, _ = curve(y_r, p_r, a0r, m0r)
    so_, _, mo, _, _ = curve(y_o, p_o, a0o, m0o)
    n_u = sr_ * mr / s_r
    g = K.tv(a, so_ * mo / s_o)
    if bent:
        g = K.tv(_bent.bend_jacobian(u, kappa_r), g)
    kap = -K.dot(n_u, g) / jnp.maximum(K.dot(g, g), 1e-300)
    lk = _fm.log(jnp.clip(jnp.abs(kap), 1e-8, 1e8))
    return jnp.concatenate([y_r, y_o, jnp.stack([t, lk])])


def solve_pair(
    a: Array,
    b: Array,
    s_r: Array,
    p_r: Array,
    kappa_r: Array,
    s_o: Array,
    p_o: Array,
    *,
    bent: bool,
    iters: int | Array,
    pieces: int,
    starts: int,
    grid: tuple[int, int, int] = (21, 5, 5),
    grid_starts: int = 8,
):
    """Closest point of one pair on the robot surface. Returns a dict of arrays.

    ``value`` is N_o at the returned surface point (an achieved value, hence an
    upper bound of the minimum); ``rnorm`` the final residual; ``kappa`` the
    normal ratio; ``count`` the iterations with residual above TOL.
    """
    consts = curve_consts(p_r) + curve_consts(p_o)
    t_min = 1e-3
    if not bent:
        d_all, ok = seed_directions(a)
        phi = box_dual(a, b, s_r, s_o, d_all, ok)
        k = jnp.argmax(phi)
        d = d_all[k]
        u0 = lp_support(-K.tv(a, d), s_r, p_r)
        wt0 = lp_support(d, s_o, p_o)
        t0 = jnp.maximum(phi[k], t_min)
        x0s = _seed_state(u0, wt0, t0, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent)[None]
    else:
        # Cut the bent body into `pieces` straight boxes along the arc (local frame =
        # the bend Jacobian on the centreline), rank (piece, direction) by the box dual.
        h = 1.0 / pieces
        centres = (-1.0 + h * (2.0 * jnp.arange(pieces) + 1.0)) * s_r[0]
        zeros = jnp.zeros_like(centres)
        cu = jnp.stack([centres, zeros, zeros], axis=-1)
        origins = jax.vmap(lambda q: _bent.bend(q, kappa_r))(cu)
        frames = jax.vmap(lambda q: _bent.bend_jacobian(q, kappa_r))(cu)
        half = jnp.stack([s_r[0] * h, s_r[1], s_r[2]])
        # The sagitta of each piece is added to its thickness so the boxes cover it.
        sag = 0.5 * jnp.abs(kappa_r) * (s_r[0] * h) ** 2
        half = half + jnp.stack([0.0 * sag, sag, 0.0 * sag])

        def piece_scores(o, f, first, last):
            ak = K.mm(a, f)
            bk = K.mv(a, o) + b
            dk, okk = seed_directions(ak)
            # The cut faces between pieces are not body surface: a middle piece only
            # proposes normals perpendicular to its axis, an end piece also those of
            # its outer end face (support at -sign(A_k^T d)).
            atx = K.mm(dk, ak)[:, 0]
            perp = jnp.abs(atx) <= 1e-9
            okk = okk & (perp | (first & (atx > 0)) | (last & (atx < 0)))
            return box_dual(ak, bk, half, s_o, dk, okk), dk, ak, bk

        ids = jnp.arange(pieces)
        phis, ds, aks, bks = jax.vmap(piece_scores)(
            origins, frames, ids == 0, ids == pieces - 1
        )  # (P, 30), (P, 30, 3)
        flat = phis.reshape(-1)
        top, idx = jax.lax.top_k(flat, starts)
        pi = idx // phis.shape[1]
        di = idx % phis.shape[1]

        def make_seed(pk, dk_i, phik):
            d = ds[pk, dk_i]
            ak = aks[pk]
            xi = lp_support(-K.tv(ak, d), half, p_r)
            u = jnp.stack([centres[pk] + xi[0], xi[1], xi[2]])
            # Onto the unbent Lp surface (the piece box is thicker by its sagitta).
            u = u / jnp.maximum(K.lp_value(u, s_r, p_r), 1e-300)
            wt = lp_support(d, s_o, p_o)
            t0 = jnp.maximum(phik, t_min)
            return _seed_state(u, wt, t0, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent)

        x0s = jax.vmap(make_seed)(pi, di, top)
        # Plus the best points of a fixed grid on the unbent surface, ranked by the
        # box norm of the obstacle (minima sit on edges, corners and the concave face,
        # Remark 5), each seeded with its own normal: the diversity the box dual of
        # straight pieces lacks on a strongly bent body.
        gu = jnp.asarray(_surface_grid(grid)) * s_r[None, :]
        gu = gu / jax.vmap(lambda q: K.lp_value(q, s_r, p_r))(gu)[:, None]
        gv = jax.vmap(lambda q: _bent.bend(q, kappa_r))(gu)
        gw = K.mm(gv, a.T) + b[None, :]
        ginf = jnp.max(jnp.abs(gw) / s_o[None, :], axis=-1)
        _, gi = jax.lax.top_k(-ginf, grid_starts)

        def grid_seed(i):
            w = gw[i]
            t0 = jnp.maximum(K.lp_value(w, s_o, p_o), t_min)
            return _seed_state(
                gu[i], w / t0, t0, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent, refine=False
            )

        # And the surface point radially below the obstacle centre (unbent
        # coordinates): the start for deep penetrations, where N_o is a cone.
        uc = _bent.unbend(-K.tv(a, b), kappa_r)
        uc = uc / jnp.maximum(K.lp_value(uc, s_r, p_r), 1e-300)
        wc = K.mv(a, _bent.bend(uc, kappa_r)) + b
        tc = jnp.maximum(K.lp_value(wc, s_o, p_o), t_min)
        xc = _seed_state(
            uc, wc / tc, tc, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent, refine=False
        )
        x0s = jnp.concatenate([x0s, jax.vmap(grid_seed)(gi), xc[None]])

    args = (a, b, s_r, p_r, kappa_r, s_o, p_o, consts, bent)

    def surface_value(u):
        # Radially projected onto the unbent surface: a body point even when the
        # start has not converged, so its value is a valid upper bound.
        u = u / jnp.maximum(K.lp_value(u, s_r, p_r), 1e-300)
        v = _bent.bend(u, kappa_r) if bent else u
        return K.lp_value(K.mv(a, v) + b, s_o, p_o), u, v

    if bent:
        # Every start runs the full count; the lowest surface value wins, converged
        # or not (a non-converged start still gives an achieved value).
        xs, us, _, rns, cnts = jax.vmap(lambda x0: _newton(x0, args, iters))(x0s)
        vals = jax.vmap(lambda q: surface_value(q)[0])(us)
        oks = (rns < 1e-8) & jnp.all(jnp.isfinite(xs), axis=-1)
        vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
        j = jnp.argmin(jnp.where(oks, vals, vals + 1e-9))
        x, u, rn, cnt = xs[j], us[j], rns[j], cnts[j]
    else:
        x, u, v, rn, cnt = _newton(x0s[0], args, iters)
    val, u_s, v_s = surface_value(u)
    conv = (rn < 1e-8) & jnp.all(jnp.isfinite(x))
    val = jnp.where(jnp.isfinite(val), val, jnp.inf)
    return dict(value=val, u=u_s, v=v_s, rnorm=rn, converged=conv, count=cnt, seeds=x0s)
