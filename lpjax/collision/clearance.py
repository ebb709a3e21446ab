r"""Batch clearance: the minimum of the obstacle's body function over the robot.

.. math::

    \text{value} = \min_{v \in \mathcal{B}_r} N_o\big(g_o^{-1}(g_r(v))\big)

over the robot's **solid** body ``B_r`` (a :class:`~lpjax.Cuboid` or a
:class:`~lpjax.BentCuboid`), with ``N_o`` the obstacle's Lp norm in its own frame
(paper eqns two_stage_opt / two_stage_inequality). ``value > 1`` means the two
Lp bodies do not touch; ``value = 1`` touching; ``< 1`` overlap, with ``value = 0``
exactly when the obstacle's centre lies in the robot.

What is returned, case by case (DESIGN.md item 6, containment):

* **obstacle centre inside the robot** (``F_r(c_o) <= 1``): the minimum is 0,
  attained at ``c_o`` itself. ``value = 0``, ``point = c_o`` (robot frame),
  ``multiplier = 0``, ``converged = True``, ``iterations = 0``.
* **otherwise** the minimum lies on the robot surface (N_o is convex, so an
  interior local minimum of N_o would be its global one, the obstacle centre).
  The surface problem is solved by the Newton method of
  :mod:`lpjax.collision._solver`; ``value`` is N_o at the returned surface
  point, ``point`` that point, ``multiplier`` the lambda of the multiplier form
  (``n + lambda grad F = 0``, :func:`~lpjax.collision.multiplier_residuals`).
* **guard**: the robot's centre (the origin of its frame) is a body point, so
  the minimum is at most ``N_o(robot centre)``. If the surface solve returned
  more than that (it did not converge), ``value = N_o(robot centre)``,
  ``point = 0``, ``multiplier = 0`` and ``converged = False``. Hence a robot
  whose centre is inside the obstacle always gets ``value < 1``.

``value`` is therefore always N_o of an actual body point (an upper bound of
the minimum that equals it whenever ``converged``), never NaN or inf for finite
input.

Algorithm (see :mod:`lpjax.collision._solver`): seed from the exact box (p = inf)
growth distance, found among 30 candidate contact normals; then Newton
iterations (at most 10 regular, 20 bent by default) on the 8-equation
contact system in a C^1 point/normal chart of both Lp surfaces; no
p-continuation is needed (p = 2..1000). A regular pair stops as soon as its
residual is below tolerance, and the iterations are compacted across each tile
(the few pairs still running after 4 are gathered and finished in groups of 32),
so a tile does not run as long as its slowest pair; the starts of bent pairs stop
likewise (each sweep gathers a tile's unfinished starts into groups of 128).
A bent robot (not convex,
Remark 5) is solved from several starts at once: the best ``starts`` (default
10) of its ``pieces`` (default 8) straight boxes' box-dual candidates, the 8
best points of a fixed surface grid and the surface point below the obstacle
centre; the lowest value wins. On random poses this finds the global minimum on about 99 % of bent
pairs (all regular ones); the others get a local minimum, an achieved value
(never below the true minimum), within 0.02 of it in the tests.

Gradients: ``jax.custom_jvp``. The value's tangent is the envelope theorem
``d value = d_theta [N_o(w(v*)) + lambda* (F(v*) - 1)]`` (implicit
differentiation of the KKT system, first order), the point's and the
multiplier's tangents solve the linearised KKT system of the multiplier form;
no derivative flows through the iterations. Differentiable in both poses
(position, and the quaternion through the homogeneous rotation formula) and in
every shape parameter (half-lengths, curvature, p). The rule is defined on the
whole batch: its primal is solved as an undifferentiated call would solve it
(eagerly, by the one eager program below, when ``jax.jvp`` / ``jax.grad`` /
``jax.jacfwd`` / ``jax.jacrev`` are applied to an eager call), and the tangents
come from a separate program without the Newton iterations. Where the rule sees
concrete primals (an eager ``jax.jvp``, ``jax.grad``, ``jax.vjp``, ``jax.jacrev``)
that program is, like the eager primal one, a single compiled program per robot
kind: it returns each pair's (5, 23) Jacobian of (value, point, multiplier) with
respect to its leaves, chunk by chunk, and the tangents are its contraction with
the leaves' tangents (chunk by chunk for a ``jvp``; over the whole batch for reverse
mode, which keeps 40 bytes a pair per differentiated coordinate: 120 for a gradient in
the robot position, 920 at most), so no batch size and no choice of differentiated
inputs compiles another one. Where JAX traces the rule (``jax.jacfwd`` and any other
``vmap`` of a ``jvp``, which turn the rule into a jaxpr; a ``jit`` of the
derivative; a second derivative) the tangents are a traced ``lax.map`` over the
padded batch, compiled per bucket of batch sizes (regular robot: ~3.5 s on a
2-core CPU, 2026-12-24). Second derivatives (tested by ``make test-slow`` only):
``jax.hessian``, ``jax.jacfwd(jax.jacfwd(f))`` and ``jax.jacrev(jax.jacfwd(f))``
agree with finite differences of the gradient and with each other, in the poses,
the curvature and both exponents (regular and bent robots, 2026-12-24). The
tangent program is a ``lax.map``, inside which jax 0.10 drops the custom JVP
rules of the kernels under forward-over-reverse (:func:`lpjax._fastmath.log`);
``jax.hessian`` was wrong here until the fast log's implementation carried its own
derivative.

Batching: every leaf (poses, shape parameters) may carry leading batch axes;
they are broadcast against each other explicitly (mismatch -> ``ValueError``).
The pairs are processed one tile of :data:`TILE` pairs at a time (a loop over
tiles, ``vmap`` inside), so memory is bounded by the tile, not the batch.
Compilations: an eager call (concrete input) runs one chunk per lane per call of
*one* compiled program, whatever the batch size: the chunk's pairs fill the first
tiles of each lane and only those are computed (the loop's trip count is an
argument), so a batch of 1 pair costs one tile and a batch of 10^6 pairs needs no
other program (a bent robot's program takes ~20 s to compile on a 2-core CPU, a
regular one's ~7 s); differentiating an eager call adds only the tangent program
(Gradients, above). Under ``jit`` or ``vmap`` the pairs are padded (with copies of
the first pair, dropped afterwards) to at least two tiles per lane, a power of two
of tiles up to one chunk and whole chunks beyond, and the whole padded batch is one
program, a ``lax.map`` over all its tiles.

Devices: there is one lane (an independent loop over tiles) per device of the
default backend. A batch sharded across devices (``jax.sharding``, e.g. on CPU
with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``) is partitioned
along the lanes, so each device loops over its own share; eager calls with
several devices spread the batch over all of them by themselves (the result
comes back replicated on those devices). XLA:CPU runs one loop on one core, so this is how a call
uses more than one core; ``lpjax check`` sets the device count to the number
of cores.

Reproducibility: for a given number of devices, every eager result is
bit-identical whatever the batch size and ``chunk_size`` (a pair alone, in any
batch, in any position), converged or not, ``iterations`` included: each tile
runs the same compiled loop body (between device counts the compiled kernel
differs: last bits, amplified on non-converged pairs as follows). XLA's fusion
decisions depend on the array widths and on whether the kernel sits in a loop
body, and another fusion can round differently (measured: last-bit differences
between vmap widths 64, 128 and 2048, and between a loop body and top level),
which a non-converged Newton solve amplifies to ~1e-4 (and which moves
``iterations``, the step where the residual crosses the tolerance, on ~0.5 % of
pairs). So the kernel is only ever compiled for one width (the tile) inside a
loop that XLA cannot inline (a traced trip count eagerly, at least two trips
under a transformation: XLA inlines a one-trip loop). Results under a
transformation (a user's own ``jit``/``vmap``/``grad`` of :func:`clearance`) are
compiled in another program and may differ from the eager ones in the last bits
(and by more on non-converged pairs). Same process or a fresh one, same machine:
same bits.

Non-finite input: eager calls raise ``ValueError``. Under ``jax.jit`` (where
the values are tracers and cannot be checked) a pair with any non-finite pose
or shape entry gets ``value``, ``point`` and ``multiplier`` NaN and
``converged = False``, never a finite value.
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from .. import _validate as V_
from .._batch import blocks_in_place
from .._pytree import build, is_concrete, pytree_dataclass
from ..geometry.shapes import BentCuboid, Cuboid
from ..se3 import Pose
from . import _kernels as K
from . import _solver as S

Array = jax.Array

#: Pairs per lane in one call of the eager program (:func:`_clearance_eager`), and
#: the largest bucket of traced calls (:func:`_num_tiles`). It changes no eager
#: result and no memory bound.
DEFAULT_CHUNK_SIZE = 1024
#: Pairs per tile, the one width the kernel is ever compiled for (``lax.map`` over
#: tiles, ``vmap`` inside), per robot kind: results do not depend on the batch size
#: or ``chunk_size`` (module docstring, Batching). Live intermediates are bounded by
#: the tile (about 1.5 kB per pair regular; a bent pair solves 22 starts). Regular
#: tiles are wide enough for the compaction of their Newton iterations to pay
#: (lpjax.collision._solver.solve_tile); a bent tile's 64 x 22 starts are swept in
#: groups of 128 (lpjax.collision._solver.solve_tile_bent).
TILE = {"regular": 256, "bent": 64}
#: Newton iterations at most per pair (regular) / start (bent). A pair (a start)
#: stops once its residual reaches TOL, so the cap only matters for pairs that need
#: more, mostly pairs of unequal exponents: against a sphere or an ellipsoid, 0.3 %
#: of random pairs of a p = 200 robot took 11-15 iterations. A pair whose residual
#: reaches TOL within a cap takes the same steps under a higher one (same results;
#: of the 1e5 poses of benchmarks/clearance.py, p = 200, one pair took an 11th
#: step). Converged fraction of benchmarks/fuzz.py's regular families (2e5 pairs
#: each: exponents 2-1000, aspect ratios to 1:1000, distances 1e-9-1e6; Cuboid /
#: Ellipsoid / Sphere obstacles), by cap: 10: 98.76 / 96.32 / 92.14 %; 16: 99.44 /
#: 98.36 / 96.61 %; 24: 99.57 / 98.70 / 97.33 %; 40: 99.59 / 98.78 / 97.54 %, at
#: twice the time of 24 for the last two (2026-12-25,
#: benchmarks/results/fuzz-regular-iterations-2026-12-25.jsonl).
DEFAULT_ITERATIONS = {"regular": 24, "bent": 20}
# The evaluation trace as the current one (``jax.core.eval_context``, exported by jax
# 0.10; without it an eager gradient compiles the eager program twice, same results).
_EVAL_CONTEXT = getattr(jax.core, "eval_context", contextlib.nullcontext)
DEFAULT_PIECES = 8
DEFAULT_STARTS = 10


@pytree_dataclass
class Clearance:
    """Result of :func:`clearance` for a batch of (robot pose, obstacle) pairs.

    Attributes:
        value: min over the robot body of the obstacle's body function, (...);
            > 1 means no contact (module docstring for the containment cases).
        point: robot-frame body point attaining ``value``, (..., 3).
        multiplier: lambda of ``n + lambda grad F(point) = 0``, (...); > 0 at a
            surface minimum (the sign condition), 0 in the containment cases.
        converged: the Newton residual fell below tolerance (or the obstacle
            centre is inside the robot), (...) bool; False for non-finite input.
            The residual must fall below max(1e-8, 64 eps |b|), b the separation
            in the obstacle frame (the frame equation cannot resolve less), so
            pairs up to ~1e14 apart converge as near ones do. At extreme
            separations (1e100 and beyond) it is often False again, with
            ``value`` still accurate: an achieved value, the obstacle's body
            function of the separation to rounding.
        iterations: Newton iterations until the residual fell below tolerance,
            (...) int32, of the start that gave the result (each start stops
            there).
    """

    value: Array  # (...)
    point: Array  # (..., 3)
    multiplier: Array  # (...)
    converged: Array  # (...)
    iterations: Array  # (...)


# ----------------------------------------------------------------------------- validation
def _check_inputs(robot, robot_pose, obstacle, obstacle_pose):
    if not isinstance(robot, (Cuboid, BentCuboid)):
        raise ValueError(
            "robot: expected lpjax.Cuboid (also Ellipsoid/Sphere) or lpjax.BentCuboid, got "
            f"{type(robot).__name__}"
        )
    if not isinstance(obstacle, Cuboid):
        raise ValueError(
            "obstacle: expected lpjax.Cuboid (also Ellipsoid/Sphere: Cuboids with p = 2), got "
            f"{type(obstacle).__name__}; bent obstacles are not supported"
        )
    for name, pose in (("robot_pose", robot_pose), ("obstacle_pose", obstacle_pose)):
        if not isinstance(pose, Pose):
            raise ValueError(f"{name}: expected an lpjax.Pose, got {type(pose).__name__}")
        V_.check_last_dim(f"{name}.position", pose.position, 3)
        V_.check_last_dim(f"{name}.quaternion", pose.quaternion, 4)
        V_.check_finite(f"{name}.position", pose.position)
        V_.check_finite(f"{name}.quaternion", pose.quaternion)
    for name, shape in (("robot", robot), ("obstacle", obstacle)):
        V_.check_last_dim(f"{name}.half_lengths", shape.half_lengths, 3)
        V_.check_finite(f"{name}.half_lengths", shape.half_lengths)
        V_.check_finite(f"{name}.p", shape.p)
        if is_concrete(shape.p) and not np.all(np.asarray(shape.p, float) >= 2.0):
            raise ValueError(
                f"{name}.p: clearance supports Lp exponents 2 <= p < inf (its chart and "
                f"Newton system need p >= 2), got {np.asarray(shape.p)!r}"
            )
        if is_concrete(shape.half_lengths) and not np.all(
            np.asarray(shape.half_lengths, float) > 0
        ):
            raise ValueError(f"{name}.half_lengths: every entry must be > 0")
    if isinstance(robot, BentCuboid):
        V_.check_finite("robot.curvature", robot.curvature)


def _leaves(robot, robot_pose, obstacle, obstacle_pose):
    bent = isinstance(robot, BentCuboid)
    kappa = robot.curvature if bent else jnp.zeros(())
    named = [
        ("robot.half_lengths", robot.half_lengths, 1),
        ("robot.p", robot.p, 0),
        ("robot.curvature", kappa, 0),
        ("robot_pose.position", robot_pose.position, 1),
        ("robot_pose.quaternion", robot_pose.quaternion, 1),
        ("obstacle.half_lengths", obstacle.half_lengths, 1),
        ("obstacle.p", obstacle.p, 0),
        ("obstacle_pose.position", obstacle_pose.position, 1),
        ("obstacle_pose.quaternion", obstacle_pose.quaternion, 1),
    ]
    arrays = [jnp.asarray(x, jnp.float64) for _, x, _ in named]
    batches = [a.shape[: a.ndim - k] for a, (_, _, k) in zip(arrays, named, strict=True)]
    try:
        batch = tuple(np.broadcast_shapes(*batches))
    except ValueError:
        desc = ", ".join(
            f"{n} batch {bs}" for (n, _, _), bs in zip(named, batches, strict=True) if bs != ()
        )
        raise ValueError(
            "clearance: the leading batch dimensions of the arguments do not broadcast: "
            f"{desc}. Give poses and shape parameters batch shapes that broadcast "
            "(e.g. (N,) poses against a single obstacle, or (T, 1) robot poses against "
            "(1, M) obstacle poses)."
        ) from None
    out = [
        jnp.broadcast_to(a, batch + a.shape[a.ndim - k :])
        for a, (_, _, k) in zip(arrays, named, strict=True)
    ]
    return batch, out


# ----------------------------------------------------------------------------- one pair
def _frame(th):
    hl_r, p_r, k_r, pos_r, q_r, hl_o, p_o, pos_o, q_o = th
    return K.relative_frame(pos_r, q_r, pos_o, q_o)


def _robot_level_grad(v, hl_r, p_r, k_r, bent):
    if bent:
        return K.bent_value_grad(v, hl_r, k_r, p_r)
    return K.lp_value_grad(v, hl_r, p_r)


def _kkt(z, th, bent):
    """Multiplier-form residuals G(v, lambda; theta) (DESIGN.md item 3)."""
    v, lam = z[:3], z[3]
    hl_r, p_r, k_r, _, _, hl_o, p_o, _, _ = th
    a, b = _frame(th)
    _, g_o = K.lp_value_grad(K.mv(a, v) + b, hl_o, p_o)
    f, g_f = _robot_level_grad(v, hl_r, p_r, k_r, bent)
    return jnp.concatenate([K.tv(a, g_o) + lam * g_f, (f - 1.0)[None]])


def _lagrangian(v, lam, th, bent):
    hl_r, p_r, k_r, _, _, hl_o, p_o, _, _ = th
    a, b = _frame(th)
    f, _ = _robot_level_grad(v, hl_r, p_r, k_r, bent)
    return K.lp_value(K.mv(a, v) + b, hl_o, p_o) + lam * (f - 1.0)


def _primal_tile(ths, iters, bent, pieces, starts):
    """The outcomes (:func:`_outcome`) of a tile of pairs (leading axis): one
    :func:`lpjax.collision._solver.solve_tile` (regular) or
    :func:`~lpjax.collision._solver.solve_tile_bent` call, their Newton iterations
    compacted across the tile."""
    hl_r, p_r, k_r, _, _, hl_o, p_o, _, _ = ths
    a, b = jax.vmap(_frame)(ths)
    if bent:
        sol = S.solve_tile_bent(
            a, b, hl_r, p_r, k_r, hl_o, p_o, iters=iters, pieces=pieces, starts=starts
        )
    else:
        sol = S.solve_tile(a, b, hl_r, p_r, k_r, hl_o, p_o, iters=iters)
    return jax.vmap(lambda *z: _outcome(*z, bent, iters))(ths, a, b, sol)


def _outcome(th, a, b, sol, bent, iters):
    """The pair's results from its surface solution (``a, b``: its frame,
    :func:`_frame`): containment (obstacle centre inside the robot), the robot-centre
    guard, the multiplier and the NaN rule."""
    hl_r, p_r, k_r, _, _, hl_o, p_o, _, _ = th
    c_o = -K.tv(a, b)  # obstacle centre in the robot frame
    f_co, _ = _robot_level_grad(c_o, hl_r, p_r, k_r, bent)
    inside = f_co <= 1.0
    v_centre = K.lp_value(b, hl_o, p_o)  # robot centre (v = 0) in the obstacle frame
    use_centre = (~inside) & ((v_centre < sol["value"]) | ~jnp.isfinite(sol["value"]))
    v_s = jnp.where(jnp.all(jnp.isfinite(sol["v"])), sol["v"], jnp.zeros(3))
    _, g_o = K.lp_value_grad(K.mv(a, v_s) + b, hl_o, p_o)
    _, g_f = _robot_level_grad(v_s, hl_r, p_r, k_r, bent)
    lam = -K.dot(K.tv(a, g_o), g_f) / jnp.maximum(K.dot(g_f, g_f), 1e-300)
    value = jnp.where(inside, 0.0, jnp.where(use_centre, v_centre, sol["value"]))
    point = jnp.where(inside, c_o, jnp.where(use_centre, jnp.zeros(3), v_s))
    mult = jnp.where(inside | use_centre, 0.0, lam)
    conv = inside | (sol["converged"] & ~use_centre)
    count = jnp.where(inside, 0, sol["count"])
    # Non-finite input (reachable only under jit, where the eager checks cannot run):
    # the kernels' guards would turn it into a finite value (N_o(NaN) = 0, "inside").
    # Report NaN, not converged, instead.
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in th]))
    nan = jnp.nan
    value = jnp.where(finite, value, nan)
    point = jnp.where(finite, point, nan)
    mult = jnp.where(finite, mult, nan)
    conv = conv & finite
    count = jnp.where(finite, count, iters)
    masks = (inside, use_centre)
    return (value, point, mult, conv.astype(jnp.float64), count.astype(jnp.float64)), masks


def _with_masks(out, masks):
    """The 5 outputs and the 2 case masks (obstacle centre inside the robot,
    robot-centre guard) as floats: the masks are what :func:`_tangents` needs of the
    primal solve."""
    return out + tuple(m.astype(jnp.float64) for m in masks)


def _tile_outputs(ths, iters, bent, pieces, starts):
    """The 7 outputs (:func:`_with_masks`) of a tile of pairs (leading axis), the
    Newton iterations compacted across the tile (:func:`_primal_tile`)."""
    return _with_masks(*_primal_tile(ths, iters, bent, pieces, starts))


def _tangents(th, dth, out, masks, bent):
    """Tangents of one pair's outputs ``out`` (value, point, multiplier, converged,
    iterations) along ``dth``, from its primal results and masks."""
    inside, use_centre = masks
    value, point, mult, conv, count = out
    # Every derivative below is a primal array (jax.grad / jax.jacrev) contracted
    # with the tangents afterwards, so the linear part of this rule is plain
    # products: it transposes for reverse mode whatever the kernels contain
    # (lax.cond, stop_gradient).
    v = jnp.where(inside | use_centre, jnp.zeros(3), point)
    lam = mult

    def contract(jac, out_ndim):
        parts = [
            jnp.tensordot(j, t, axes=t.ndim) if out_ndim else jnp.sum(j * t)
            for j, t in zip(jac, dth, strict=True)
        ]
        return sum(parts[1:], parts[0])

    # Surface case: envelope theorem for the value, IFT for (v, lambda).
    g_lag = jax.grad(lambda t: _lagrangian(v, lam, t, bent))(th)
    dval_s = contract(g_lag, 0)
    z = jnp.concatenate([v, lam[None]])
    jz = jax.jacfwd(lambda zz: _kkt(zz, th, bent))(z)
    # Masks come from primal values only (a tangent-dependent predicate would
    # not transpose): a non-finite KKT matrix gives zero point/multiplier tangents.
    ok = jnp.all(jnp.isfinite(jz))
    jz = jnp.where(ok, jz, jnp.eye(4))
    j_th = jax.jacrev(lambda t: _kkt(z, t, bent))(th)
    gth = contract(j_th, 1)
    dz = jnp.where(ok, S.solve_matrix(jz, -gth), 0.0)
    # Guard case (robot centre) and containment case (obstacle centre).
    g_c = jax.grad(lambda t: K.lp_value(_frame(t)[1], t[5], t[6]))(th)
    dval_c = contract(g_c, 0)

    def centre(t):
        a, b = _frame(t)
        return -K.tv(a, b)

    dco = contract(jax.jacrev(centre)(th), 1)
    dvalue = jnp.where(inside, 0.0, jnp.where(use_centre, dval_c, dval_s))
    dpoint = jnp.where(inside, dco, jnp.where(use_centre, jnp.zeros(3), dz[:3]))
    dmult = jnp.where(inside | use_centre, 0.0, dz[3])
    zero = jnp.zeros(())
    return dvalue, dpoint, dmult, zero, zero


def _tiled_pairs(leaves, *, bent, iters, pieces, starts, lanes, loop, min_tiles):
    """``loop(tiles, vpair)`` over the pairs of ``leaves`` (lanes * m * tile of them,
    m >= ``min_tiles``) reshaped to (m, tile, ...) tiles, ``vmap``-ed over the
    ``lanes`` leading blocks when there are several: the lane axis is what a batch
    sharded across devices is partitioned along, so each device runs its own loop.
    ``vpair`` is the kernel of one tile (:func:`_tile_outputs`)."""

    def vpair(ths):
        return _tile_outputs(ths, iters, bent, pieces, starts)

    tile = TILE["bent" if bent else "regular"]
    n = leaves[0].shape[0]
    m = n // (tile * lanes)
    assert m >= min_tiles and m * tile * lanes == n, (n, tile, lanes)
    return _by_lane(leaves, tile, lanes, functools.partial(loop, vpair=vpair))


def _by_lane(arrays, tile, lanes, run):
    """``run`` over the pairs of ``arrays`` (leading axis ``lanes * m * tile``),
    reshaped to (m, tile, ...) tiles, ``vmap``-ed over the ``lanes`` leading blocks when
    there are several; its outputs (m, tile, ...) per lane are flattened back."""
    n = arrays[0].shape[0]
    m = n // (tile * lanes)
    lead = (m, tile) if lanes == 1 else (lanes, m, tile)
    tiles = tuple(x.reshape(lead + x.shape[1:]) for x in arrays)
    outs = run(tiles) if lanes == 1 else jax.vmap(run)(tiles)
    return tuple(o.reshape((n,) + o.shape[len(lead) :]) for o in outs)


@functools.partial(jax.jit, static_argnames=("bent", "pieces", "starts", "lanes"))
def _clearance_flat(leaves, *, bent, iters, pieces, starts, lanes):
    """The program of traced calls: every pair of ``leaves`` (at least two tiles per
    lane), one ``lax.map`` over the tiles per lane (differentiated through the batch
    rule of :func:`_batch_fn`, not through its iterations)."""

    def loop(tiles, vpair):
        return jax.lax.map(vpair, tiles)

    return _tiled_pairs(
        leaves, bent=bent, iters=iters, pieces=pieces, starts=starts, lanes=lanes, loop=loop,
        min_tiles=2,
    )  # fmt: skip


@functools.partial(jax.jit, static_argnames=("bent", "pieces", "starts", "lanes"))
def _clearance_eager(leaves, active, *, bent, iters, pieces, starts, lanes):
    """The program every eager call runs: ``leaves`` hold one chunk per lane
    (``lanes * m * tile`` pairs, whatever the batch), and only the first ``active``
    tiles of each lane are computed (``active`` is traced: one compiled program serves
    every batch size; the outputs of the other tiles are zeros, dropped by the caller).

    A ``fori_loop`` with a traced trip count, so XLA never inlines it (a trip count it
    cannot see), and the kernel is compiled once, for one tile inside one loop: every
    tile of every eager call runs the same code. Never differentiated itself (a loop
    with a traced trip count has no transpose): the batch rule of :func:`_batch_fn`
    runs it for concrete primals and adds the tangents; traced calls go through
    :func:`_clearance_flat`, which is only ever given tracers."""

    def loop(tiles, vpair):
        return _first_tiles(tiles, active, vpair)

    return _tiled_pairs(
        leaves, bent=bent, iters=iters, pieces=pieces, starts=starts, lanes=lanes, loop=loop,
        min_tiles=1,
    )  # fmt: skip


def _first_tiles(tiles, active, per_tile):
    """``per_tile`` (a tuple of one tile's arrays -> a tuple of outputs) over the first
    ``active`` (traced) of the ``m`` tiles of ``tiles`` (arrays of shape
    ``(m, tile, ...)``), in one :func:`blocks_in_place` loop; the outputs of the other
    tiles are zeros."""
    m, tile = tiles[0].shape[:2]
    flat = tuple(x.reshape((m * tile,) + x.shape[2:]) for x in tiles)

    def block(at):
        return per_tile(tuple(jax.lax.dynamic_slice_in_dim(x, at, tile) for x in flat))

    outs = blocks_in_place(block, active, lambda i: i * tile, m * tile)
    return tuple(o.reshape((m, tile) + o.shape[1:]) for o in outs)


@functools.partial(jax.jit, static_argnames=("bent", "lanes"))
def _clearance_tangents(leaves, dleaves, outs, *, bent, lanes):
    """Tangents of the 5 outputs of every pair of ``leaves`` (padded like the traced
    primal, :func:`_num_tiles`) along ``dleaves``, from the primal outputs and masks
    ``outs`` (the 7 arrays of :func:`_tile_outputs`): :func:`_tangents`, one ``lax.map`` over
    tiles per lane. No Newton iteration is in this program."""
    k, j = len(leaves), len(leaves) + len(dleaves)

    def one(th, dth, o):
        return _tangents(th, dth, o[:5], (o[5] > 0.5, o[6] > 0.5), bent)

    def one_tile(ts):
        return jax.vmap(one)(ts[:k], ts[k:j], ts[j:])

    def run(ts):
        return jax.lax.map(one_tile, ts)

    tile = TILE["bent" if bent else "regular"]
    return _by_lane(tuple(leaves) + tuple(dleaves) + tuple(outs), tile, lanes, run)


def _pair_jacobian(th, o, bent):
    """(5, D): the tangents of one pair's (value, point, multiplier) as a linear map
    of the tangents of its leaves ``th`` (flattened and concatenated, D = 23), at its
    primal outputs and masks ``o`` (the 7 of :func:`_tile_outputs`): the Jacobian of
    :func:`_tangents`, which is linear in the leaf tangents (only the contraction
    with them is evaluated per column; the KKT matrices do not depend on them)."""
    sizes = [int(np.prod(x.shape)) for x in th]
    cuts = np.cumsum(sizes)[:-1].tolist()

    def lin(d):
        parts = tuple(p.reshape(x.shape) for p, x in zip(jnp.split(d, cuts), th, strict=True))
        dv, dp, dm, _, _ = _tangents(th, parts, o[:5], (o[5] > 0.5, o[6] > 0.5), bent)
        return jnp.concatenate([dv[None], dp, dm[None]])

    return jax.jacfwd(lin)(jnp.zeros(sum(sizes)))


@functools.partial(jax.jit, static_argnames=("bent", "lanes"))
def _jacobian_eager(arrays, active, *, bent, lanes):
    """The program every eager derivative runs: :func:`_pair_jacobian` of every pair of
    one chunk per lane (``arrays``: the 9 leaves, then the 7 primal outputs), only the
    first ``active`` tiles of each lane computed (traced, as in
    :func:`_clearance_eager`: one program for every batch size, and for whichever
    inputs are differentiated, forward or reverse)."""
    k = len(arrays) - 7

    def one_tile(ts):
        return (jax.vmap(lambda *z: _pair_jacobian(z[:k], z[k:], bent))(*ts),)

    def run(tiles):
        return _first_tiles(tiles, active, one_tile)

    return _by_lane(arrays, TILE["bent" if bent else "regular"], lanes, run)


@functools.cache
def _batch_fn(bent: bool, pieces: int, starts: int, lanes: int, chunk: int):
    """``batch(flat, iters)``: the 7 outputs of :func:`_tile_outputs` (5 results and 2 case
    masks) for every pair of the flattened leaves ``flat``, with the
    implicit-differentiation rule at the level of the whole batch.

    The rule solves the primal the way an undifferentiated call does (the one eager
    program :func:`_clearance_eager` when the primal inputs are concrete, as they are
    in an eager ``jax.jvp`` / ``jax.grad``; :func:`_clearance_flat` under ``jit``) and
    adds the tangents: from the pairs' Jacobians of the one eager program
    :func:`_jacobian_eager` for concrete primals, by :func:`_clearance_tangents` for
    traced ones. Differentiating an eager call so compiles one small program per robot
    kind, not a second copy of the Newton solver (bent robot, 2-core CPU: ~30 s each
    for ``jvp`` and for ``grad`` before). ``iters`` is
    a traced integer argument (its tangent, float0, is ignored): a custom_jvp
    function may not close over a traced value that a differentiation transform then
    sees."""
    tile = TILE["bent" if bent else "regular"]

    def solve(flat, iters):
        n = flat[0].shape[0]
        static = dict(bent=bent, iters=iters, pieces=pieces, starts=starts, lanes=lanes)
        if is_concrete(flat, iters):
            # Concrete primals inside a differentiation rule: eager jax.grad runs this
            # under its partial-evaluation trace, whose rule for a jit call rebuilds the
            # program (a second compilation of the eager program). Evaluate here, with
            # the one compiled program.
            def call(piece, k):
                return _clearance_eager(tuple(_spread(piece, lanes)), k, **static)

            with _EVAL_CONTEXT():
                return _eager_chunks(list(flat), n, chunk, lanes, tile, call)
        total = _num_tiles(n, chunk, tile, lanes) * tile
        outs = _clearance_flat(tuple(_spread(_pad(list(flat), total), lanes)), **static)
        return [o[:n] for o in outs]

    def _eager_tangents(arrays, dflat, n):
        """(n, 5) tangents of (value, point, multiplier) along ``dflat`` from the
        concrete leaves and primal outputs ``arrays``: the pairs' Jacobians
        (:func:`_pair_jacobian`) by :func:`_jacobian_eager`, chunk by chunk.
        Only the columns of the leaves that have tangents are kept (the others'
        tangents are concrete zeros: a gradient in the robot position keeps 3 of the 23
        columns). Concrete tangents (an eager jvp) are contracted chunk by chunk, so
        only the tangents are kept; traced ones (reverse mode: grad, vjp, jacrev
        linearise the rule) are contracted with the whole batch's kept columns,
        (n, 5, k)."""

        def call(piece, k):
            return _jacobian_eager(tuple(_spread(piece, lanes)), k, bent=bent, lanes=lanes)

        keep = [i for i, x in enumerate(dflat) if not is_concrete(x) or np.any(np.asarray(x))]
        if not keep:  # every tangent is zero
            return jnp.zeros((n, 5), dtype=arrays[0].dtype)
        ends = np.cumsum([0] + [int(np.prod(x.shape[1:])) for x in dflat])
        cols = np.concatenate([np.arange(ends[i], ends[i + 1]) for i in keep])
        parts = [dflat[i].reshape(n, -1) for i in keep]
        if is_concrete(dflat):
            dcat = np.concatenate([np.asarray(x) for x in parts], axis=1)

            def contract(i, c, kept):
                return [np.einsum("nod,nd->no", kept[0][:, :, cols], dcat[i : i + c])]

            with _EVAL_CONTEXT():
                return _eager_chunks(arrays, n, chunk, lanes, tile, call, contract)[0]

        def take(i, c, kept):
            return [kept[0][:, :, cols]]

        with _EVAL_CONTEXT():
            jac = _eager_chunks(arrays, n, chunk, lanes, tile, call, take)[0]
        return jnp.einsum("nod,nd->no", jac, jnp.concatenate(parts, axis=1))

    @jax.custom_jvp
    def batch(flat, iters):
        return tuple(solve(flat, iters))

    @batch.defjvp
    def batch_jvp(primals, tangents):
        (flat, iters), (dflat, _) = primals, tangents
        # Through ``batch`` itself, not ``solve``: a derivative of this rule (second
        # order) then differentiates the primal by this rule again, not through the
        # Newton iterations.
        outs = batch(flat, iters)
        n = flat[0].shape[0]
        masks = tuple(jnp.zeros_like(x) for x in outs[5:])  # piecewise constant
        if is_concrete(flat, outs):
            # Concrete primals (an eager jvp, grad, vjp or jacrev; jacfwd traces this
            # rule): each pair's Jacobian from the one eager program, then contracted
            # with the tangents.
            d = _eager_tangents(list(flat) + list(outs), dflat, n)
            zero = jnp.zeros_like(outs[3])
            return tuple(outs), (d[:, 0], d[:, 1:4], d[:, 4], zero, zero) + masks
        total = _num_tiles(n, chunk, tile, lanes) * tile
        zeros = [jnp.zeros((total - n,) + x.shape[1:], x.dtype) for x in dflat]
        d = _clearance_tangents(
            tuple(_pad(list(flat), total)),
            tuple(jnp.concatenate([x, z]) for x, z in zip(dflat, zeros, strict=True)),
            tuple(_pad(list(outs), total)),
            bent=bent,
            lanes=lanes,
        )
        return tuple(outs), tuple(x[:n] for x in d) + masks

    return batch


def _eager_chunks(flat, n, chunk, lanes, tile, call, post=None) -> list[Array]:
    """Eager batches (module docstring, Batching): ``lanes * chunk`` pairs of ``flat``
    per ``call(piece, k)`` of one compiled program (:func:`_clearance_eager`,
    :func:`_jacobian_eager`), each lane computing only the tiles that hold pairs.
    The pairs of a call fill the first ``k`` tiles of every lane (``k`` as small as
    they allow), the other tiles carry copies of the first pair and are not
    computed. ``post(i, c, outs)``, if given, maps the host outputs of the ``c``
    pairs from ``i`` on before they are kept (so that only its result is kept)."""
    per_chunk = chunk // tile
    step = lanes * chunk
    host = [np.asarray(x) for x in flat]
    parts: list[list[np.ndarray]] | None = None
    for i in range(0, n, step):
        c = min(step, n - i)
        k = -(-c // (tile * lanes))  # tiles per lane that hold pairs (<= per_chunk)
        full = k == per_chunk and c == step  # a whole chunk: the slices as they are
        piece = []
        for x in host:
            seg = x[i : i + c]
            if not full:
                core = x.shape[1:]
                pad = np.broadcast_to(seg[:1], (lanes * k * tile - c,) + core)
                seg = np.concatenate([seg, pad]).reshape((lanes, k, tile) + core)
                buf = np.array(np.broadcast_to(seg[:1, :1, :1], (lanes, per_chunk, tile) + core))
                buf[:, :k] = seg
                seg = buf.reshape((step,) + core)
            piece.append(seg)
        outs = call(piece, jnp.asarray(k, dtype=jnp.int32))
        kept = []
        for o in outs:
            o = np.asarray(o)
            if not full:
                o = o.reshape((lanes, per_chunk, tile) + o.shape[1:])[:, :k]
                o = o.reshape((lanes * k * tile,) + o.shape[3:])[:c]
            kept.append(o)
        if post is not None:
            kept = post(i, c, kept)
        if parts is None:
            parts = [[] for _ in kept]
        for acc, o in zip(parts, kept, strict=True):
            acc.append(o)
    assert parts is not None
    return [jnp.asarray(acc[0] if len(acc) == 1 else np.concatenate(acc)) for acc in parts]


def _pad(flat: list[Array], size: int) -> list[Array]:
    """Pad pairs (leading axis) to ``size`` by repeating the first pair (its results are
    dropped afterwards)."""
    pad = size - flat[0].shape[0]
    return [jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) for x in flat]


def _lanes() -> int:
    """Independent loops per call: one per device of the default backend."""
    return jax.device_count()


def _spread(flat: list[Array], lanes: int) -> list[Array]:
    """Eager calls with several devices: split the (padded) batch across all of them.

    Under ``jit`` the caller's input shardings decide instead (XLA partitions the
    lane axis when the batch is sharded)."""
    if lanes == 1 or not is_concrete(flat):
        return flat
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.devices()
    if len(devices) != lanes:
        return flat
    sharding = NamedSharding(Mesh(np.array(devices), ("pairs",)), PartitionSpec("pairs"))
    return [jax.device_put(x, sharding) for x in flat]


def _chunk_tiles(chunk: int, tile: int) -> int:
    """Tiles per lane in one chunk: ``chunk`` pairs rounded up to whole tiles, at least
    two (so that one chunk is never a one-trip loop, see :func:`_num_tiles`)."""
    return max(2, -(-chunk // tile))


def _num_tiles(n: int, chunk: int, tile: int, lanes: int = 1) -> int:
    """Tiles a traced batch is padded to: at least 2 per lane, per lane a power of two
    up to one chunk, whole chunks beyond (a chunk is ``chunk`` pairs rounded up to
    whole tiles, at least two).

    At least 2 per lane so that XLA never inlines a lane's loop (it does for a trip
    count of 1, and the inlined kernel is compiled, hence rounded, differently). The
    buckets bound the number of distinct shapes, hence of compilations, over traced
    calls with varying batch sizes (eager calls need no buckets: one program,
    :func:`_clearance_eager`).
    """
    need = -(-n // (tile * lanes))  # tiles per lane
    per_chunk = _chunk_tiles(chunk, tile)
    if need > per_chunk:
        per_lane = max(2, -(-need // per_chunk) * per_chunk)
    else:
        per_lane = max(2, min(per_chunk, 1 << (need - 1).bit_length()))
    return per_lane * lanes


def clearance(
    robot: Cuboid | BentCuboid,
    robot_pose: Pose,
    obstacle: Cuboid,
    obstacle_pose: Pose,
    *,
    chunk_size: int | None = None,
    iterations: int | None = None,
    pieces: int | None = None,
    starts: int | None = None,
) -> Clearance:
    r"""Minimum of the obstacle's body function over the robot's solid body, batched.

    .. math::  \text{value} = \min_{v \in \mathcal{B}_r} N_o(g_o^{-1}(g_r(v)))

    (paper eqn two_stage_opt over the solid body; value > 1: no contact). See
    the module docstring for exactly what is returned when one body contains the
    other's centre, for the algorithm and for the gradients.

    Args:
        robot: :class:`~lpjax.Cuboid` (p >= 2; Ellipsoid, Sphere) or
            :class:`~lpjax.BentCuboid` (any valid curvature, 0 included).
        robot_pose: :class:`~lpjax.Pose` with any batch shape.
        obstacle: :class:`~lpjax.Cuboid` (p >= 2), own p and half-lengths; its
            leaves may carry batch axes (``half_lengths`` (..., 3), ``p`` (...)).
        obstacle_pose: :class:`~lpjax.Pose`.
        chunk_size: pairs per lane that one call of the compiled program takes
            (rounded up to whole tiles, at least two; default
            :data:`DEFAULT_CHUNK_SIZE`). Eager calls run every batch through the
            one program of this size, chunk by chunk, computing only the tiles
            that hold pairs; under a transformation, batches above it are padded
            to whole chunks and smaller ones to a power of two of tiles (one
            program per bucket). It changes no eager result; the kernel's
            intermediates are bounded by the tile (:data:`TILE`), an eager call's
            inputs and outputs by one chunk per lane (about 240 bytes a pair, padding
            included: a chunk far above the batch only wastes that memory).
        iterations: Newton iterations at most, per pair (regular robots; default
            24) or per start (bent robots; default 20); a pair or start stops once
            converged (:data:`DEFAULT_ITERATIONS`). A traced count: every value
            runs the same compiled program.
        pieces: bent robots only: straight boxes used for seeding (default 8).
        starts: bent robots only: box-dual seeds solved per pair (default 10;
            8 grid seeds, 3 seeds at the best grid points refined on their
            face and 1 centre seed are added).

    Returns:
        :class:`Clearance` with the broadcast batch shape of all arguments.

    Raises:
        ValueError: unsupported shape types, p < 2, non-finite poses or shape
            parameters (eager calls; under ``jit`` such a pair gets a NaN value
            and ``converged = False``), or batch shapes that do not broadcast
            (naming them).
    """
    _check_inputs(robot, robot_pose, obstacle, obstacle_pose)
    bent = isinstance(robot, BentCuboid)
    chunk = DEFAULT_CHUNK_SIZE if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError(f"chunk_size: expected a positive integer, got {chunk_size!r}")
    iters = DEFAULT_ITERATIONS["bent" if bent else "regular"] if iterations is None else iterations
    if int(iters) < 1:
        raise ValueError(f"iterations: expected a positive integer, got {iterations!r}")
    pieces = DEFAULT_PIECES if pieces is None else int(pieces)
    starts = DEFAULT_STARTS if starts is None else int(starts)
    if pieces < 1 or not 1 <= starts <= 30 * pieces:
        raise ValueError(
            f"pieces, starts: need pieces >= 1 and 1 <= starts <= 30 * pieces, got "
            f"{pieces!r}, {starts!r}"
        )
    batch, leaves = _leaves(robot, robot_pose, obstacle, obstacle_pose)
    n = int(np.prod(batch)) if batch else 1
    core = [x.shape[len(batch) :] for x in leaves]
    flat = [x.reshape((n,) + c) for x, c in zip(leaves, core, strict=True)]
    tile = TILE["bent" if bent else "regular"]
    if n == 0:  # an empty batch: nothing to compute (and no first pair to pad with)
        outs = [jnp.zeros((0,) + core, jnp.float64) for core in ((), (3,), (), (), ())]
    else:
        batch_fn = _batch_fn(
            bent,
            pieces if bent else 1,
            starts if bent else 1,
            _lanes(),
            _chunk_tiles(chunk, tile) * tile,
        )
        outs = batch_fn(tuple(flat), jnp.asarray(int(iters), dtype=jnp.int32))
    value, point, mult, conv, count = outs[:5]
    return build(
        Clearance,
        value=value.reshape(batch),
        point=point.reshape(batch + (3,)),
        multiplier=mult.reshape(batch),
        converged=jax.lax.stop_gradient(conv).reshape(batch) > 0.5,
        iterations=jax.lax.stop_gradient(count).astype(jnp.int32).reshape(batch),
    )
