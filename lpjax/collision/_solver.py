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
entry bounded. Newton with the step clipped to 0.5 per chart coordinate; a
regular pair, and each start of a bent pair, stops when its residual is below TOL
(:func:`solve_tile`, :func:`solve_tile_bent`).

**The seed.** For boxes (p = inf) the growth distance is a linear program whose
dual is ``max_d (d.b - h_r(-A^T d)) / h_o(d)`` with L1 support functions; the
maximum is attained on one of 30 directions (the 3 obstacle axes, the 3 robot
axes and their 9 cross products, both signs), so it is found exactly by
evaluating 30 candidates (no transcendental function). The seed is the pair of
exact Lp support points in the winning direction, with matched normals. For a
bent robot the body is cut into ``pieces`` straight boxes along its arc; the best
``starts`` (piece, direction) candidates (cut faces excluded), the best points of
a fixed grid on the unbent surface (ranked by the obstacle's box norm), the best
few of those refined by a pattern search on their face (:func:`_refine_on_face`)
and the surface point below the obstacle centre are all solved, and the lowest
surface value wins (the body is not convex: Remark 5).

Everything is fixed-size, so the kernel vmaps and jits; the only data-dependent
loops are the compacted groups of :func:`_newton_compact` and the sweeps of
:func:`_newton_lanes` (bounded by the iteration count).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from .. import _fastmath as _fm
from ..geometry import bent as _bent
from . import _kernels as K

Array = jax.Array

CLIP = 0.5  # maximal Newton step per chart coordinate (the hockey stick has unit speed)
TOL = 1e-10  # residual norm at which Newton stops (the converged flag: _converged)
T_MIN = 1e-3  # floor of the seeds' contact level
#: Regular tiles (:func:`solve_tile`): Newton evaluations every pair gets before the
#: tile is compacted, and the slots of one compacted group.
COMPACT_AFTER = 4
COMPACT_SLOTS = 32
#: Bent tiles (:func:`solve_tile_bent`, :func:`_newton_lanes`): the starts evaluated
#: side by side in one gathered group. Groups much narrower than this pay XLA:CPU's
#: fixed cost per operation of the bent step (32 slots were no faster than running
#: every start the full count). Sweeps over every start without the gather (nearly
#: every start takes 3 steps) were not faster and compiled the step twice (+4 s).
BENT_SLOTS = 128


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
def _keep(tree, one=None):
    """Materialise every leaf of ``tree`` once.

    Without ``one``: ``lax.optimization_barrier``, which XLA:CPU removes before fusing
    (its compiled programs hold none), so a value feeding several fusions is
    recomputed in each: in the regular Newton step the rows of the system and the
    pivoting were recomputed into fusions of 300-460 operations per element. With
    ``one`` (a 1.0 XLA cannot see, :func:`_opaque_one`): every leaf divided by it,
    exact, and XLA does not duplicate a division into several consumers.
    """
    if one is None:
        return jax.lax.optimization_barrier(tree)
    return jax.tree.map(lambda v: v / one, tree)


def _opaque_one(n: Array) -> Array:
    """1.0 from an iteration counter n >= 0, which the compiler cannot fold away."""
    return jnp.where(n >= 0, 1.0, 2.0)


@jax.jit(static_argnames=("barrier",))
def solve_dense(
    m: list[list[Array]], r: list[Array], barrier: bool = True, one: Array | None = None
) -> list[Array]:
    """Solve M x = r (small, unrolled) by Gaussian elimination with partial pivoting.

    Written on scalars so that, vmapped, every operation is elementwise over the
    batch (``jnp.linalg.solve`` would issue one LAPACK call per small matrix on CPU).
    """
    n = len(r)
    m = [list(row) for row in m]
    r = list(r)
    tiny = 1e-300
    for k in range(n):
        # Partial pivoting by adjacent conditional swaps from the bottom row up: the
        # first row of largest |m[i][k]| arrives in row k (the pivot argmax picks)
        # and the other rows keep their relative order. Two selects per entry and
        # swap, where choosing the pivot row by index took one per candidate row:
        # 75 against 215 ns per 5 x 5 solve in a tile of 256 systems.
        for i in range(n - 1, k, -1):
            sw = jnp.abs(m[i][k]) > jnp.abs(m[i - 1][k])
            for j in range(k, n):
                hi, lo = m[i - 1][j], m[i][j]
                m[i - 1][j] = jnp.where(sw, lo, hi)
                m[i][j] = jnp.where(sw, hi, lo)
            hi, lo = r[i - 1], r[i]
            r[i - 1] = jnp.where(sw, lo, hi)
            r[i] = jnp.where(sw, hi, lo)
        if barrier:  # the swapped rows once, not the chain of swaps in every update
            m, r = _keep((m, r), one)
        piv = m[k][k]
        piv = jnp.where(jnp.abs(piv) > tiny, piv, jnp.where(piv < 0, -tiny, tiny))
        m[k][k] = piv
        for i in range(k + 1, n):
            f = m[i][k] / piv
            for j in range(k + 1, n):
                m[i][j] = m[i][j] - f * m[k][j]
            r[i] = r[i] - f * r[k]
        # Materialise each reduced system: otherwise XLA fuses every later entry
        # with its whole elimination history, once per consumer (slow to compile;
        # ``one``: see _keep).
        if barrier:
            m, r = _keep((m, r), one)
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


def _top_k(x: Array, k: int) -> tuple[Array, Array]:
    """``jax.lax.top_k(x, k)`` of a vector ``x`` (n,), by ``k`` passes of argmax: the
    same values and indices, ties to the lower index, ``-inf`` entries after all finite
    ones in index order, whatever the batch (vmap) around it.

    XLA:CPU's TopK sorts: under vmap it took 68 us per row of 470 (k = 8) and 33 us
    per row of 240 (k = 10), most of a bent pair's seeding; an argmax pass over such a
    row takes about 1 us (single core, 2026-12-24).
    """
    n = x.shape[-1]
    ids = jnp.arange(n)
    taken = jnp.zeros((n,), bool)
    vals, idx = [], []
    for _ in range(k):
        key = jnp.where(taken, -jnp.inf, x)
        i = jnp.argmax(key)
        # Every untaken entry is -inf: top_k goes on with them in index order.
        i = jnp.where(key[i] == -jnp.inf, jnp.argmin(taken), i)
        vals.append(x[i])
        idx.append(i)
        taken = taken | (ids == i)
    return jnp.stack(vals), jnp.stack(idx).astype(jnp.int32)


def _refine_on_face(score, q, spacing, levels):
    """Pattern search from a point ``q`` of the unit cube's surface (a point of
    :func:`_surface_grid`) for a lower ``score(q)``: at level l the 3 x 3 points
    spaced ``spacing * 2**-(l + 1)`` (per axis) around the current point along the
    two axes of its face, clipped to the cube, and the best of them is kept. The
    current point is among the candidates, so the score never increases; after
    ``levels`` levels the point is resolved to ``spacing * 2**-levels``."""
    k = jnp.argmax(jnp.abs(q))  # the axis normal to q's face
    o1 = jnp.where(k == 0, 1, 0)
    o2 = jnp.where(k == 2, 1, 2)
    steps = jnp.asarray([(i, j) for i in (-1.0, 0.0, 1.0) for j in (-1.0, 0.0, 1.0)])

    def level(lev, q):
        h = spacing * 0.5 ** (lev + 1)

        def candidate(st):
            d = jnp.zeros(3).at[o1].set(st[0] * h[o1]).at[o2].set(st[1] * h[o2])
            return jnp.clip(q + d, -1.0, 1.0)

        cands = jax.vmap(candidate)(steps)
        return cands[jnp.argmin(jax.vmap(score)(cands))]

    return jax.lax.fori_loop(0, levels, level, q)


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
def box_seed(a: Array, b: Array, s_r: Array, s_o: Array) -> tuple[Array, Array, Array]:
    """max of :func:`box_dual` over the 30 directions of :func:`seed_directions`, the
    maximising direction d (obstacle frame, not normalised) and A^T d (robot frame),
    for one regular pair.

    The same candidates in the same order (first maximum wins), written on the
    entries of A: phi is homogeneous of degree 0 in d and h(-x) = h(x), so each of
    the 15 directions d serves both signs, max(phi(d), phi(-d)) = (|d.b| - h_r) / h_o,
    and no direction is normalised. For d = e_j, A^T d is row j of A; for d = a_i
    (a column), A^T d = e_i; for d = e_j x a_i, (A^T d)_i = 0. Those zeros are exact
    here: the Lp support point of a direction with a rounding-level component
    1e-17 sits at 1e-17^(1/(p-1)) ~ 0.8 of the face at p = 200, not at its centre,
    so a computed A^T d made the seed depend on how the program was compiled.
    Scalar arithmetic on the batch, where the (30, 3) arrays of the general form
    vectorised badly under vmap (2.4 us of a pair's 9 us, against 0.4 us).
    """
    col = [[a[j, i] for j in range(3)] for i in range(3)]  # col[i][j] = A_ji
    cands = []  # (d.b, h_o, d, A^T d, valid)
    one, zero = jnp.ones_like(b[0]), jnp.zeros_like(b[0])
    for j in range(3):
        d = [one if k == j else zero for k in range(3)]
        cands.append((b[j], s_o[j] + zero, d, [col[i][j] for i in range(3)], None))
    for i in range(3):
        d = col[i]
        h_o = sum(s_o[j] * jnp.abs(d[j]) for j in range(3))
        c = [one if k == i else zero for k in range(3)]
        cands.append((sum(d[j] * b[j] for j in range(3)), h_o, d, c, None))
    for j in range(3):
        for i in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            d = [zero, zero, zero]
            d[j1], d[j2] = -col[i][j2], col[i][j1]  # e_j x a_i
            db = d[j1] * b[j1] + d[j2] * b[j2]
            c = [zero if k == i else col[k][j1] * d[j1] + col[k][j2] * d[j2] for k in range(3)]
            h_o = s_o[j1] * jnp.abs(d[j1]) + s_o[j2] * jnp.abs(d[j2])
            cands.append((db, h_o, d, c, d[j1] * d[j1] + d[j2] * d[j2] > 1e-12))
    best = None
    for db, h_o, d, c, valid in cands:
        h_r = sum(s_r[k] * jnp.abs(c[k]) for k in range(3))
        phi = (jnp.abs(db) - h_r) / h_o
        if valid is not None:
            phi = jnp.where(valid, phi, -jnp.inf)
        sgn = jnp.where(db < 0, -1.0, 1.0)
        dc = [sgn * x for x in d + c]
        if best is None:
            best, best_dc = phi, dc
            continue
        take = phi > best
        best = jnp.where(take, phi, best)
        best_dc = [jnp.where(take, x, y) for x, y in zip(dc, best_dc, strict=True)]
    return best, jnp.stack(best_dc[:3]), jnp.stack(best_dc[3:])


@jax.jit
def lp_support(c: Array, sigma: Array, p: Array) -> Array:
    """Point of the unit Lp surface whose outward normal is along c (closed form).

    S(c) = sigma * grad ||sigma * c||_q, q = p / (p - 1) (the dual norm).
    """
    q = p / (p - 1.0)
    _, g = K.lp_value_grad(sigma * c, jnp.ones_like(sigma), q)
    return sigma * g


# ----------------------------------------------------------------------------- Newton
@jax.jit
def _step(x, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, one=None):
    """One Newton step on the contact system of a bent robot, by structured
    elimination (regular robots: :func:`_step_regular`).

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
    sr_, ar, mr, dar, dmr, so_, ao, mo, dao, dmo = _keep(
        (sr_, ar, mr, dar, dmr, so_, ao, mo, dao, dmo), one
    )
    u = s_r * sr_ * ar
    wt = s_o * so_ * ao
    n_u = sr_ * mr / s_r
    n_o = so_ * mo / s_o
    d_r = s_r * dar
    m_r = dmr / s_r
    g = K.tv(a, n_o)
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
    rows, rhs = _keep((rows, rhs), one)
    sol = solve_dense(rows, rhs, True, one)
    dyr = jnp.stack(sol[:3])
    dt, dk = sol[3], sol[4]
    r1 = K.mv(l1, dyr) - wt * dt + e1
    r2 = -(K.mv(l2, dyr) + kn * dk + pe2)
    dyo = (alpha * r1 + beta * r2) / (alpha * alpha + beta * beta)
    return jnp.concatenate([dyr, dyo, jnp.stack([dt, dk])]), rnorm, v


def _damped_update(x, dx):
    """The Newton update of both robot kinds: ``x + scale * dx`` with the step clipped
    to CLIP per chart coordinate (a quarter of that weight on log kappa), and t kept
    positive (the contact level of a body that does not hold the obstacle centre;
    at least 0.1 of its old value). ``x`` and ``dx`` are sequences of the 8 unknowns
    (scalars per pair). Returns (the 8 new unknowns as a list, whether all are
    finite); the caller keeps the old x where they are not."""
    big = jnp.maximum(jnp.max(jnp.abs(jnp.stack(dx[:6]))), 0.25 * jnp.abs(dx[7]))
    scale = jnp.minimum(1.0, CLIP / jnp.maximum(big, 1e-300))
    x_new = [xi + scale * di for xi, di in zip(x, dx, strict=True)]
    x_new[6] = jnp.maximum(x_new[6], 0.1 * x[6])
    return x_new, jnp.all(jnp.isfinite(jnp.stack(x_new)))


@jax.jit
def _step_regular(x, a, b, s_r, p_r, s_o, p_o, consts, one):
    """The Newton step of a regular robot (:func:`_step` with the bend map the
    identity) on scalars: ``x`` the 8 unknowns, ``a`` the rows of A, ``b``, ``s_r``,
    ``s_o`` triples, each entry a scalar per pair.

    The same equations and elimination; vmapped, every quantity is one (tile,) array,
    where the (3,)- and (3, 3)-shaped intermediates of :func:`_step` became strided
    (tile, 3) and (tile, 3, 3) arrays that XLA:CPU vectorised badly (an evaluation
    took about 0.6 us per pair). Returns (dx as 8 scalars, residual norm).
    """
    a0r, m0r, a0o, m0o = consts
    t, lk = x[6], x[7]
    kap = jnp.exp(lk)
    cr = [curve(x[i], p_r, a0r, m0r) for i in range(3)]
    co = [curve(x[3 + i], p_o, a0o, m0o) for i in range(3)]
    cr, co = _keep((cr, co), one)
    sr_, ar, mr, dar, dmr = zip(*cr, strict=True)
    so_, ao, mo, dao, dmo = zip(*co, strict=True)
    r3 = range(3)
    u = [s_r[i] * sr_[i] * ar[i] for i in r3]
    wt = [s_o[j] * so_[j] * ao[j] for j in r3]
    n_u = [sr_[i] * mr[i] / s_r[i] for i in r3]
    n_o = [so_[j] * mo[j] / s_o[j] for j in r3]
    d_r = [s_r[i] * dar[i] for i in r3]
    m_r = [dmr[i] / s_r[i] for i in r3]
    g = [sum(a[j][i] * n_o[j] for j in r3) for i in r3]  # A^T n_o
    e1 = [sum(a[j][i] * u[i] for i in r3) + b[j] - t * wt[j] for j in r3]
    e2 = [n_u[i] + kap * g[i] for i in r3]
    pe2 = [sum(a[j][i] * e2[i] for i in r3) for j in r3]
    e3 = sum(ar[i] * mr[i] for i in r3) - 1.0
    e4 = sum(ao[j] * mo[j] for j in r3) - 1.0
    rnorm = jnp.sqrt(sum(e * e for e in e1 + e2) + e3 * e3 + e4 * e4)
    c3 = [sr_[i] * (dar[i] * mr[i] + ar[i] * dmr[i]) for i in r3]
    c4 = [so_[j] * (dao[j] * mo[j] + ao[j] * dmo[j]) for j in r3]
    alpha = [t * s_o[j] * dao[j] for j in r3]
    beta = [kap * dmo[j] / s_o[j] for j in r3]
    den = [alpha[j] * alpha[j] + beta[j] * beta[j] for j in r3]
    wgt = [c4[j] / den[j] for j in r3]
    kn = [kap * n_o[j] for j in r3]
    l1 = [[a[j][i] * d_r[i] for i in r3] for j in r3]
    l2 = [[a[j][i] * m_r[i] for i in r3] for j in r3]
    rows, rhs = [], []
    for j in r3:
        cr_j = [beta[j] * l1[j][i] + alpha[j] * l2[j][i] for i in r3]
        rows.append(cr_j + [-beta[j] * wt[j], alpha[j] * kn[j]])
        rhs.append(-(beta[j] * e1[j] + alpha[j] * pe2[j]))
    z = 0.0 * e3
    rows.append(c3 + [z, z])
    rhs.append(-e3)
    c4r = [
        sum(l1[j][i] * (wgt[j] * alpha[j]) for j in r3)
        - sum(l2[j][i] * (wgt[j] * beta[j]) for j in r3)
        for i in r3
    ]
    rows.append(
        c4r
        + [-sum(wgt[j] * alpha[j] * wt[j] for j in r3), -sum(wgt[j] * beta[j] * kn[j] for j in r3)]
    )
    rhs.append(-e4 - sum(wgt[j] * (alpha[j] * e1[j] - beta[j] * pe2[j]) for j in r3))
    rows, rhs = _keep((rows, rhs), one)
    sol = solve_dense(rows, rhs, True, one)
    dyr, dt, dk = sol[:3], sol[3], sol[4]
    r1 = [sum(l1[j][i] * dyr[i] for i in r3) - wt[j] * dt + e1[j] for j in r3]
    r2 = [-(sum(l2[j][i] * dyr[i] for i in r3) + kn[j] * dk + pe2[j]) for j in r3]
    dyo = [(alpha[j] * r1[j] + beta[j] * r2[j]) / den[j] for j in r3]
    return tuple(dyr) + tuple(dyo) + (dt, dk), rnorm


def _until_converged(x, n, rn, args, iters):
    """One evaluation of Newton-until-converged for one regular pair, state (x, n, rn)
    with ``x`` the 8 unknowns as scalars and ``args`` those of :func:`_step_regular`.

    The step is applied while the residual at x exceeds TOL and fewer than ``iters``
    steps were taken; otherwise the pair is finished and its state stays as it is
    (evaluating again gives the same state). ``rn`` is the residual at the x it was
    evaluated at, so a finished pair holds its final residual and ``n`` counts the
    iterations with residual above TOL. Returns the state and whether a step was
    taken (False: finished).
    """
    dx, rnorm = _step_regular(x, *args, _opaque_one(n))
    go = (rnorm > TOL) & (n < iters)
    x_new, finite = _damped_update(x, dx)
    keep = go & finite
    x_new = tuple(jnp.where(keep, xn, xi) for xn, xi in zip(x_new, x, strict=True))
    return x_new, n + go.astype(jnp.int32), rnorm, go


def _newton_compact(x, args, iters):
    """Newton until converged (:func:`_until_converged`) for a tile of regular pairs
    (leading axis of ``x`` and of every leaf of ``args``), without every pair paying
    for the slowest.

    Each pair's iterates depend on that pair alone (same steps, same stopping rule),
    so results do not depend on which pairs share a tile. Every pair gets
    COMPACT_AFTER evaluations side by side; most have finished by then (about 90 % of
    the benchmark's poses). The others are gathered, COMPACT_SLOTS at a time, and
    iterated in a loop that ends when every pair of the group has finished, then
    scattered back. One loop over the whole tile would run as long as its slowest
    pair: a tile of 256 pairs almost always holds one that needs all ``iters``.
    ``x`` is the 8 unknowns, each a (tile,) array, ``args`` those of
    :func:`_step_regular` in the same layout. Returns (x, iterations, final
    residual).
    """
    tile = x[0].shape[0]
    body = jax.vmap(lambda x, n, rn, a: _until_converged(x, n, rn, a, iters))

    def evaluate(state):
        x, n, rn, _ = state
        return body(x, n, rn, args)

    n = jnp.zeros((tile,), jnp.int32)
    rn = jnp.full((tile,), jnp.inf)
    state = (x, n, rn, jnp.ones((tile,), bool))
    state = jax.lax.fori_loop(0, COMPACT_AFTER, lambda _, st: evaluate(st), state)

    def group(state):
        x, n, rn, active = state
        idx = jnp.nonzero(active, size=COMPACT_SLOTS, fill_value=tile)[0]
        valid = idx < tile
        take = jnp.minimum(idx, tile - 1)
        g_args = jax.tree.map(lambda z: z[take], args)

        def g_body(st):
            xg, ng, rng, _ = st
            return body(xg, ng, rng, g_args)

        # Empty slots (a copy of the last pair) count as finished from the start.
        xg0 = tuple(z[take] for z in x)
        g0 = (xg0, jnp.where(valid, n[take], iters), rn[take], valid)
        xg, ng, rng, _ = jax.lax.while_loop(lambda st: jnp.any(st[3]), g_body, g0)
        x = tuple(z.at[idx].set(zg, mode="drop") for z, zg in zip(x, xg, strict=True))
        n = n.at[idx].set(ng, mode="drop")
        rn = rn.at[idx].set(rng, mode="drop")
        active = active.at[idx].set(False, mode="drop")
        return x, n, rn, active

    x, n, rn, _ = jax.lax.while_loop(lambda st: jnp.any(st[3]), group, state)
    return x, n, rn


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


def _bent_seeds(
    a: Array,
    b: Array,
    s_r: Array,
    p_r: Array,
    kappa_r: Array,
    s_o: Array,
    p_o: Array,
    *,
    pieces: int,
    starts: int,
    grid: tuple[int, int, int] = (21, 5, 5),
    grid_starts: int = 8,
    refined_starts: int = 3,
    refine_levels: int = 5,
):
    """The Newton starts of one bent pair (module docstring, The seed): ``(x0s, consts)``
    with ``x0s`` (starts + grid_starts + 1 + refined_starts, 8)."""
    consts = curve_consts(p_r) + curve_consts(p_o)
    t_min = T_MIN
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
    top, idx = _top_k(flat, starts)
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
        return _seed_state(u, wt, t0, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, True)

    x0s = jax.vmap(make_seed)(pi, di, top)

    # Plus the best points of a fixed grid on the unbent surface, ranked by the
    # box norm of the obstacle (minima sit on edges, corners and the concave face,
    # Remark 5), each seeded with its own normal: the diversity the box dual of
    # straight pieces lacks on a strongly bent body.
    def image(q):  # a point of the unit cube's surface -> (u, w)
        u = q * s_r
        u = u / K.lp_value(u, s_r, p_r)  # radially onto the unbent Lp surface
        return u, K.mv(a, _bent.bend(u, kappa_r)) + b

    def box_norm(w):  # of the obstacle, at an obstacle-frame point w
        return jnp.max(jnp.abs(w) / s_o)

    qg = jnp.asarray(_surface_grid(grid))
    gu, gw = jax.vmap(image)(qg)
    _, gi = _top_k(-jax.vmap(box_norm)(gw), grid_starts)

    def surface_seed(u, w):  # u on the unbent surface, w its obstacle-frame image
        t0 = jnp.maximum(K.lp_value(w, s_o, p_o), t_min)
        return _seed_state(
            u, w / t0, t0, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, True, refine=False
        )

    # And the surface point radially below the obstacle centre (unbent
    # coordinates): the start for deep penetrations, where N_o is a cone.
    uc = _bent.unbend(-K.tv(a, b), kappa_r)
    uc = uc / jnp.maximum(K.lp_value(uc, s_r, p_r), 1e-300)
    xc = surface_seed(uc, K.mv(a, _bent.bend(uc, kappa_r)) + b)

    # And the best grid points refined on their face: a grid point only lands in the
    # basin of a minimum that lies within about a grid spacing of it, and the basins
    # of this chart are small where the obstacle is deep inside the robot.
    spacing = 2.0 / (jnp.asarray(grid, jnp.float64) - 1.0)

    def score(q):
        return box_norm(image(q)[1])

    qs = jax.vmap(lambda q: _refine_on_face(score, q, spacing, refine_levels))(
        qg[gi[:refined_starts]]
    )
    x0s = jnp.concatenate(
        [
            x0s,
            jax.vmap(surface_seed)(gu[gi], gw[gi]),
            xc[None],
            jax.vmap(lambda q: surface_seed(*image(q)))(qs),
        ]
    )

    return x0s, consts


_B_ROUNDING = 64.0 * float(np.finfo(np.float64).eps)  # see _converged


def _converged(rn, x, b):
    """The residual ``rn`` at the iterate ``x`` counts as converged: below 1e-8, or
    below the rounding of the frame equation A v + b - t w (64 eps |b|, larger only
    for pairs more than ~7e5 apart, where 1e-8 is below what float64 can resolve)."""
    tol = jnp.maximum(1e-8, _B_ROUNDING * jnp.max(jnp.abs(b)))
    return (rn < tol) & jnp.all(jnp.isfinite(x), axis=-1)


def _bent_pick(xs, rns, cnts, a, b, s_r, p_r, kappa_r, s_o, p_o, consts):
    """The result of one bent pair from its starts' final iterates ``xs`` (S, 8),
    residuals and counts: the lowest surface value wins, converged or not (a
    non-converged start still gives an achieved value)."""
    sr_, ar, _, _, _ = curve(xs[:, :3], p_r, consts[0], consts[1])
    us = s_r[None, :] * sr_ * ar
    vals = jax.vmap(lambda q: _surface_value(q, a, b, s_r, kappa_r, s_o, p_r, p_o, True)[0])(us)
    oks = _converged(rns, xs, b)
    vals = jnp.where(jnp.isfinite(vals), vals, jnp.inf)
    j = jnp.argmin(jnp.where(oks, vals, vals + 1e-9))
    return _result(xs[j], us[j], rns[j], cnts[j], a, b, s_r, kappa_r, s_o, p_r, p_o, True)


def _until_converged_bent(x, n, rn, done, args, iters):
    """:func:`_until_converged` for one start of a bent pair: ``x`` the (8,) unknowns,
    ``args`` those of :func:`_step`, ``done`` whether the start is finished.

    The step is applied while the residual at x exceeds TOL and fewer than ``iters``
    steps were taken (``n`` counts them); a start that reaches TOL takes one more,
    uncounted step and is finished (Newton converges quadratically: the point is then
    exact to rounding, as finite differences of it need, where one that stopped at
    TOL would be exact to about TOL). ``rn`` is the residual last evaluated (at most
    TOL once converged). A start whose step is not finite would repeat it (same x,
    same step) until ``iters``: it is finished at once with that count. Returns the
    state and whether the start goes on.
    """
    dx, rnorm, _ = _step(x, *args, _opaque_one(n))
    run = ~done
    go = run & (rnorm > TOL) & (n < iters)
    polish = run & (rnorm <= TOL)
    x_new, finite = _damped_update(list(x), list(dx))
    keep = (go | polish) & finite
    x_new = jnp.where(keep, jnp.stack(x_new), x)
    n_new = jnp.where(go & ~finite, iters, n + go.astype(jnp.int32))
    rn = jnp.where(run, rnorm, rn)
    more = go & finite
    return x_new, n_new, rn, done | ~more, more


def _newton_lanes(x, args, iters, slots):
    """Newton until converged (:func:`_until_converged_bent`) for ``x`` (L, 8) starts
    with per-start ``args`` (leading axis L), at the cost of the starts still running.

    Each sweep gathers the unfinished starts (in index order) into groups of
    ``slots`` and evaluates only ceil(unfinished / slots) groups, so finished starts
    cost nothing. Each start's iterates depend on that start alone (same steps, same
    stopping rule as a loop over it; every group has the same width), so results do
    not depend on which starts share a group. Returns (x, iterations, final
    residual).
    """
    lanes = x.shape[0]
    ngroups = -(-lanes // slots)
    body = jax.vmap(lambda x, n, rn, d, a: _until_converged_bent(x, n, rn, d, a, iters))

    def sweep(state):
        x, n, rn, done, active = state
        idx = jnp.nonzero(active, size=ngroups * slots, fill_value=lanes)[0]

        def group(g, st):
            x, n, rn, done, act = st
            sel = jax.lax.dynamic_slice_in_dim(idx, g * slots, slots)
            take = jnp.minimum(sel, lanes - 1)
            # Empty slots (a copy of the last start) count as finished from the start.
            dg0 = jnp.where(sel < lanes, done[take], True)
            ga = jax.tree.map(lambda z: z[take], args)
            xg, ng, rng, dg, go = body(x[take], n[take], rn[take], dg0, ga)
            x = x.at[sel].set(xg, mode="drop")
            n = n.at[sel].set(ng, mode="drop")
            rn = rn.at[sel].set(rng, mode="drop")
            done = done.at[sel].set(dg, mode="drop")
            act = act.at[sel].set(go, mode="drop")
            return x, n, rn, done, act

        count = -(-jnp.sum(active.astype(jnp.int32)) // slots)
        return jax.lax.fori_loop(0, count, group, (x, n, rn, done, active))

    state = (
        x,
        jnp.zeros((lanes,), jnp.int32),
        jnp.full((lanes,), jnp.inf),
        jnp.zeros((lanes,), bool),
        jnp.ones((lanes,), bool),
    )
    x, n, rn, _, _ = jax.lax.while_loop(lambda st: jnp.any(st[4]), sweep, state)
    return x, n, rn


def solve_tile_bent(a, b, s_r, p_r, kappa_r, s_o, p_o, *, iters, pieces, starts):
    """The closest points of a tile of bent pairs (every argument with one leading
    axis): every pair's starts (:func:`_bent_seeds`) iterated together across the
    tile (:func:`_newton_lanes`), then each pair's best (:func:`_bent_pick`).
    Returns a dict of (tile, ...) arrays."""
    args = (a, b, s_r, p_r, kappa_r, s_o, p_o)
    x0s, consts = jax.vmap(lambda *z: _bent_seeds(*z, pieces=pieces, starts=starts))(*args)
    tile, k = x0s.shape[:2]
    full = args + (consts,)
    per_start = jax.tree.map(lambda z: jnp.repeat(z, k, axis=0), full)
    xs, cnt, rn = _newton_lanes(x0s.reshape(tile * k, 8), per_start, iters, BENT_SLOTS)
    xs, cnt, rn = xs.reshape(tile, k, 8), cnt.reshape(tile, k), rn.reshape(tile, k)
    return jax.vmap(_bent_pick)(xs, rn, cnt, *full)


def _surface_value(u, a, b, s_r, kappa_r, s_o, p_r, p_o, bent):
    # Radially projected onto the unbent surface: a body point even when the
    # start has not converged, so its value is a valid upper bound.
    u = u / jnp.maximum(K.lp_value(u, s_r, p_r), 1e-300)
    v = _bent.bend(u, kappa_r) if bent else u
    return K.lp_value(K.mv(a, v) + b, s_o, p_o), u, v


def _result(x, u, rn, cnt, a, b, s_r, kappa_r, s_o, p_r, p_o, bent):
    val, u_s, v_s = _surface_value(u, a, b, s_r, kappa_r, s_o, p_r, p_o, bent)
    conv = _converged(rn, x, b)
    # A non-finite point (an iterate that overflowed, e.g. a bent pair ~1e308 apart)
    # has no value: N_o's guards would make it 0 ('touching'). inf instead, so the
    # robot-centre guard of the caller reports N_o(b), an achieved value.
    val = jnp.where(jnp.isfinite(val) & jnp.all(jnp.isfinite(v_s)), val, jnp.inf)
    return dict(value=val, u=u_s, v=v_s, rnorm=rn, converged=conv, count=cnt)


def _seed_regular(a, b, s_r, p_r, kappa_r, s_o, p_o, consts):
    """Newton start of a regular pair: the exact Lp support points of the box dual's
    best direction (module docstring, The seed)."""
    phi, d, atd = box_seed(a, b, s_r, s_o)
    u0 = lp_support(-atd, s_r, p_r)
    wt0 = lp_support(d, s_o, p_o)
    t0 = jnp.maximum(phi, T_MIN)
    return _seed_state(u0, wt0, t0, a, b, s_r, p_r, kappa_r, s_o, p_o, consts, False)


def solve_tile(a, b, s_r, p_r, kappa_r, s_o, p_o, *, iters):
    """The closest points of a tile of regular pairs (every argument with one leading
    axis), the Newton iterations compacted across the tile (:func:`_newton_compact`).
    Returns a dict of (tile, ...) arrays: ``value`` is N_o at the returned surface
    point (an achieved value, hence an upper bound of the minimum), ``rnorm`` the
    final residual, ``count`` the iterations with residual above TOL."""

    def consts_of(pr, po):
        return curve_consts(pr) + curve_consts(po)

    consts = jax.vmap(consts_of)(p_r, p_o)
    args = (a, b, s_r, p_r, kappa_r, s_o, p_o, consts)
    x0 = jax.vmap(_seed_regular)(*args)

    def cols(z):  # (tile, k) -> k arrays (tile,)
        return tuple(z[:, i] for i in range(z.shape[1]))

    soa = (tuple(cols(a[:, j]) for j in range(3)), cols(b), cols(s_r), p_r, cols(s_o), p_o, consts)
    xs, cnt, rn = _newton_compact(cols(x0), soa, iters)
    x = jnp.stack(xs, axis=1)

    def finish(x, rn, cnt, a, b, s_r, p_r, kappa_r, s_o, p_o, consts):
        sr_, ar, _, _, _ = curve(x[:3], p_r, consts[0], consts[1])
        u = s_r * sr_ * ar
        return _result(x, u, rn, cnt, a, b, s_r, kappa_r, s_o, p_r, p_o, False)

    return jax.vmap(finish)(x, rn, cnt, *args)
