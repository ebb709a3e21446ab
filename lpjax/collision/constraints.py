r"""Safety constraints in analytic form (paper section VI), for the planner.

For one robot pose ``g_t`` and one obstacle pose ``g_j`` the planner carries an
auxiliary closest point ``v`` (robot frame) and, in the multiplier form, a
Lagrange multiplier ``lam``. With

.. math::

    w = g_j^{-1}(g_t(v)) \quad\text{(obstacle frame)}, \qquad
    n = R_t^\top R_j \nabla N_j(w) \quad\text{(DESIGN.md item 4: a direction,
    rotations only)},

the residuals are (equalities ``== 0``, inequalities ``>= 0`` meaning satisfied):

**Multiplier form** (DESIGN.md item 3, well posed: 4 equations in 4 unknowns)::

    eq   = [n + lam * grad F(v)  (3),  F(v) - 1  (1)]
    ineq = [lam,  N_j(w) - 1 - margin,  (bent only) N_j(w(c_i)) - N_j(w), i = 1..8]

``lam > 0`` is the sign condition (the paper remarks after Prop. 4 and eqn
sufficient_bent1 that both sign tests say "the multiplier is positive").

**Paper form** (Theorems 2-3, Propositions 3-4; eqns necessary_regular /
necessary_bent, two_stage_equality_regular / two_stage_equality_bent,
sufficient_regular / sufficient_bent1, two_stage_inequality,
8_constraint_top / 8_constraint_bottom)::

    regular: eq   = [P n (3, rank 2),  F(v) - 1]          P = I - V v^T
             ineq = [-n^T v,  N_j(w) - 1 - margin]
    bent:    eq   = [P n (3, rank 2),  F(v) - 1]          P = I - Qbar^{-T} V nu^T Qbar^T
             ineq = [-n^T Qbar nu,  N_j(w) - 1 - margin,  N_j(w(c_i)) - N_j(w), i = 1..8]

with ``nu = B^{-1}(v)`` the unbent coordinates and ``Qbar = dB/du`` at ``nu``
(the corrected Q-bar of :mod:`lpjax.geometry.projections`).

Inequalities are always ordered ``sign, safety, corners`` (corners ``xi_1..4`` at
``z = +sigma_3`` then ``chi_1..4``, :meth:`BentCuboid.corners`); the names are in
:attr:`SafetyResiduals.names`.

Note:
    Normalisation. V, W and U are the gradients of the norms themselves, not of
    norm^p (DESIGN.md item 5), and F is the normalised body function
    (DESIGN.md item 2), level 1 for every curvature including 0. On the surface
    (F = 1) the paper's quantities are positive multiples of ours, so every
    equation and every sign is the paper's. In particular, at a KKT point with
    multiplier ``lam`` one has ``-n^T v = lam`` (regular) and
    ``-n^T Qbar nu = lam`` (bent), by Euler's relation ``nu^T grad N(nu) = N(nu)``.

Note:
    Corner inequalities are written non-strictly (``>= 0``), as an NLP needs,
    where the paper writes ``>``. They make sense for the bent body, whose only
    non-convex face is the concave one (Remark 5); for a regular body they are
    implied by convexity and are not emitted.

Note:
    Which corners. The paper's xi_i, chi_i are the corners of the *box*,
    B(+-sigma_1, +-sigma_2, +-sigma_3); for finite p they lie outside the Lp body
    it constrains, and N_j there can be lower than the true minimum over the body
    when the closest point is near a corner: the literal inequalities then cut off
    the correct closest point (observed at p = 200 on about 15 % of random poses,
    by up to 0.009 in N_j). We use the corners of the Lp model,
    B(3^(-1/p) (+-sigma)), which are body points, so the inequalities hold at the
    global minimum by definition (:func:`model_corners`).

Every kernel here is for one instance (one pose, one obstacle) and is written to
be ``jax.vmap``-ed and differentiated with ``jax.jacfwd``;
:func:`residuals_grid` and :func:`residuals_and_jacobian` are the vmapped twins
over (time nodes x obstacles).
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from .. import _validate as V_
from .._batch import blocks_in_place
from .._pytree import build, is_concrete, pytree_dataclass
from ..geometry.shapes import CORNER_SIGNS, BentCuboid, Cuboid
from ..se3 import Pose
from . import _kernels as K
from ._grid_jacobian import grid_jacobian

Array = jax.Array

FORMS = ("multiplier", "paper")

EQ_NAMES_MULTIPLIER = ("stationarity_x", "stationarity_y", "stationarity_z", "surface")
EQ_NAMES_PAPER = ("projection_x", "projection_y", "projection_z", "surface")
CORNER_NAMES = tuple(f"corner_xi{i}" for i in range(1, 5)) + tuple(
    f"corner_chi{i}" for i in range(1, 5)
)
INEQ_NAMES_REGULAR = ("sign", "safety")
INEQ_NAMES_BENT = INEQ_NAMES_REGULAR + CORNER_NAMES


@pytree_dataclass(static=("names",))
class SafetyResiduals:
    """Named safety residuals for one or many (pose, obstacle) pairs.

    Attributes:
        eq: equality residuals, (..., 4); 0 when satisfied.
        ineq: inequality residuals, (..., k), k = 2 (regular) or 10 (bent);
            >= 0 when satisfied (safe).
        names: static tuple of the ``4 + k`` component names, equalities first.
    """

    eq: Array  # (..., 4)
    ineq: Array  # (..., k)
    names: tuple[str, ...]

    @property
    def eq_names(self) -> tuple[str, ...]:
        return self.names[:4]

    @property
    def ineq_names(self) -> tuple[str, ...]:
        return self.names[4:]

    def stacked(self) -> Array:
        """``concatenate([eq, ineq], -1)``, (..., 4 + k), ordered like :attr:`names`."""
        return jnp.concatenate([self.eq, self.ineq], axis=-1)

    def as_dict(self) -> dict[str, Array]:
        """``{name: residual (...)}``."""
        s = self.stacked()
        return {n: s[..., i] for i, n in enumerate(self.names)}


@pytree_dataclass(static=("names",))
class SafetyJacobian:
    """Residuals and their Jacobians with respect to the planner's variables.

    Each Jacobian is of the stacked residual vector ``r = [eq, ineq]`` (size
    ``m = 4 + k``, ordered like ``names``).

    Attributes:
        residuals: the :class:`SafetyResiduals`, (..., 4) and (..., k).
        position: dr/d(robot position), (..., m, 3).
        quaternion: dr/d(robot quaternion, wxyz, unnormalised), (..., m, 4).
        curvature: dr/d(robot curvature), (..., m) (zeros for a regular robot).
        v: dr/dv, (..., m, 3).
        lam: dr/dlam, (..., m) (zeros for the paper form).
        names: static tuple of the residual names.
    """

    residuals: SafetyResiduals
    position: Array  # (..., m, 3)
    quaternion: Array  # (..., m, 4)
    curvature: Array  # (..., m)
    v: Array  # (..., m, 3)
    lam: Array  # (..., m)
    names: tuple[str, ...]


def residual_names(robot: Any, form: str = "multiplier") -> tuple[str, ...]:
    """Names of the residual components for this robot type and form."""
    _check_form(form)
    eq = EQ_NAMES_MULTIPLIER if form == "multiplier" else EQ_NAMES_PAPER
    return eq + (INEQ_NAMES_BENT if isinstance(robot, BentCuboid) else INEQ_NAMES_REGULAR)


# ----------------------------------------------------------------------------- validation
def _check_form(form: Any) -> None:
    if form not in FORMS:
        raise ValueError(f"form: expected one of {FORMS}, got {form!r}")


def _check_types(robot: Any, obstacle: Any) -> None:
    if not isinstance(robot, (Cuboid, BentCuboid)):
        raise ValueError(
            f"robot: expected lpjax.Cuboid or lpjax.BentCuboid, got {type(robot).__name__}"
        )
    if not isinstance(obstacle, Cuboid):
        raise ValueError(
            "obstacle: expected an lpjax.Cuboid (also Ellipsoid/Sphere, which are Cuboids "
            f"with p = 2); got {type(obstacle).__name__}"
        )


def _check_pose(name: str, pose: Any) -> None:
    if not isinstance(pose, Pose):
        raise ValueError(f"{name}: expected an lpjax.Pose, got {type(pose).__name__}")
    V_.check_finite(f"{name}.position", pose.position)
    V_.check_finite(f"{name}.quaternion", pose.quaternion)


def _check_single(robot, robot_pose, obstacle, obstacle_pose, v, lam, margin) -> None:
    _check_types(robot, obstacle)
    _check_pose("robot_pose", robot_pose)
    _check_pose("obstacle_pose", obstacle_pose)
    if is_concrete(robot_pose, obstacle_pose):
        for name, pose in (("robot_pose", robot_pose), ("obstacle_pose", obstacle_pose)):
            if pose.batch_shape != ():
                raise ValueError(
                    f"{name}: the single-instance kernel takes one pose (batch shape ()), got "
                    f"batch shape {pose.batch_shape}; use residuals_grid for batches"
                )
    V_.check_shape("v", v, (3,))
    V_.check_finite("v", v)
    if lam is not None:
        if np.ndim(lam) != 0:
            raise ValueError(f"lam: expected a scalar, got shape {np.shape(lam)}")
        V_.check_finite("lam", lam)
    if np.ndim(margin) != 0:
        raise ValueError(f"margin: expected a scalar, got shape {np.shape(margin)}")
    V_.check_finite("margin", margin)


# ----------------------------------------------------------------------------- kernels
def _frame(robot_pose: Pose, obstacle_pose: Pose) -> tuple[Array, Array]:
    """(A, b) with w = A v + b: A = R_j^T R_t, b = R_j^T (t_t - t_j)."""
    return K.relative_frame(
        robot_pose.position, robot_pose.quaternion, obstacle_pose.position, obstacle_pose.quaternion
    )


def _common(robot, robot_pose, obstacle, obstacle_pose, v):
    v = jnp.asarray(v, jnp.float64)
    a, b = _frame(robot_pose, obstacle_pose)
    w = K.mv(a, v) + b
    n_o, g_o = K.lp_value_grad(w, obstacle.half_lengths, obstacle.p)
    n = K.tv(a, g_o)  # R_t^T R_j grad N_j(w): rotations only (DESIGN.md item 4)
    return v, a, b, n_o, n


def model_corners(robot: BentCuboid) -> Array:
    """The 8 corners of the Lp model: B(3^(-1/p) (+-s1, +-s2, +-s3)), (8, 3).

    Ordered like :meth:`BentCuboid.corners` (xi_1..4 at z > 0, then chi_1..4). They
    lie on the modelled surface (the unbent Lp sphere meets the box diagonals at
    3^(-1/p) sigma), whereas the box corners B(+-sigma) lie outside the body.
    """
    scale = 3.0 ** (-1.0 / robot.p)
    u = jnp.asarray(CORNER_SIGNS) * (scale * robot.half_lengths)[None, :]
    return jax.vmap(lambda q: K.bend(q, robot.curvature))(u)


def _corner_ineq(robot, a, b, obstacle, n_o):
    corners = model_corners(robot)  # (8, 3)
    wc = K.mm(corners, a.T) + jnp.broadcast_to(b, (8, 3))
    nc = jax.vmap(lambda x: K.lp_value(x, obstacle.half_lengths, obstacle.p))(wc)
    return nc - n_o


def _robot_value_grad(robot, v):
    if isinstance(robot, BentCuboid):
        return K.bent_value_grad(v, robot.half_lengths, robot.curvature, robot.p)
    return K.lp_value_grad(v, robot.half_lengths, robot.p)


def _multiplier_kernel(robot, robot_pose, obstacle, obstacle_pose, v, lam, margin):
    v, a, b, n_o, n = _common(robot, robot_pose, obstacle, obstacle_pose, v)
    lam = jnp.asarray(lam, jnp.float64)
    f, gf = _robot_value_grad(robot, v)
    eq = jnp.concatenate([n + lam * gf, (f - 1.0)[None]])
    ineq = [lam[None], (n_o - 1.0 - margin)[None]]
    if isinstance(robot, BentCuboid):
        ineq.append(_corner_ineq(robot, a, b, obstacle, n_o))
    return SafetyResiduals(eq=eq, ineq=jnp.concatenate(ineq), names=residual_names(robot))


def _paper_kernel(robot, robot_pose, obstacle, obstacle_pose, v, margin):
    v, a, b, n_o, n = _common(robot, robot_pose, obstacle, obstacle_pose, v)
    f, gf = _robot_value_grad(robot, v)
    if isinstance(robot, BentCuboid):
        # eqn P_bent: P = I - Qbar^{-T} V nu^T Qbar^T with Qbar^{-T} V = grad F (= U).
        nu = K.unbend(v, robot.curvature)
        qnu = K.mv(K.bend_jacobian(nu, robot.curvature), nu)  # Qbar nu
        proj = n - gf * K.dot(qnu, n)
        sign = -K.dot(n, qnu)  # eqn sufficient_bent1 (x -1, normalised)
        extra = [_corner_ineq(robot, a, b, obstacle, n_o)]
    else:
        # eqn P_regular: P = I - V v^T, V = grad F.
        proj = n - gf * K.dot(v, n)
        sign = -K.dot(n, v)  # eqn sufficient_regular (x -1)
        extra = []
    eq = jnp.concatenate([proj, (f - 1.0)[None]])
    ineq = jnp.concatenate([sign[None], (n_o - 1.0 - margin)[None]] + extra)
    return SafetyResiduals(eq=eq, ineq=ineq, names=residual_names(robot, "paper"))


def multiplier_residuals(
    robot: Cuboid | BentCuboid,
    robot_pose: Pose,
    obstacle: Cuboid,
    obstacle_pose: Pose,
    v: Array,
    lam: Array,
    margin: float | Array = 0.0,
) -> SafetyResiduals:
    r"""Well-posed multiplier form of the safety constraints (DESIGN.md item 3).

    .. math::

        \text{eq} = [\,n + \lambda \nabla F(v),\; F(v) - 1\,], \qquad
        \text{ineq} = [\,\lambda,\; N_j(w) - 1 - \text{margin},\;
        N_j(w(c_i)) - N_j(w)\ (\text{bent})\,]

    with ``w = obstacle_pose^{-1}(robot_pose(v))`` and
    ``n = R_t^T R_j grad N_j(w)``. Four equations in the four unknowns
    ``(v, lam)``; their Jacobian is non-singular at a non-degenerate closest
    point, so LICQ holds, unlike the paper form (P n = 0 has rank 2).

    Args:
        robot: :class:`~lpjax.Cuboid` or :class:`~lpjax.BentCuboid` (any curvature,
            exactly 0 included).
        robot_pose: one :class:`~lpjax.Pose` (batch shape ()).
        obstacle: :class:`~lpjax.Cuboid` (ellipsoids and spheres are Cuboids with
            p = 2), with its own p.
        obstacle_pose: one :class:`~lpjax.Pose`.
        v: auxiliary closest point in the robot frame, (3,).
        lam: multiplier, scalar.
        margin: safety margin on the obstacle norm (traced), scalar.

    Returns:
        :class:`SafetyResiduals` with ``eq`` (4,) and ``ineq`` (2,) (regular) or
        (10,) (bent), ordered ``sign, safety, corners``.
    """
    _check_single(robot, robot_pose, obstacle, obstacle_pose, v, lam, margin)
    return _multiplier_jit(robot, robot_pose, obstacle, obstacle_pose, v, lam, margin)


def paper_residuals(
    robot: Cuboid | BentCuboid,
    robot_pose: Pose,
    obstacle: Cuboid,
    obstacle_pose: Pose,
    v: Array,
    margin: float | Array = 0.0,
) -> SafetyResiduals:
    r"""The paper's form of the safety constraints (Theorems 2-3, Props. 3-4).

    Regular robot (4 eq, 2 ineq):

    * eqn necessary_regular: ``P n = 0`` with ``P = I - V v^T`` (eqn P_regular),
      3 equations of rank 2;
    * eqn two_stage_equality_regular: ``F(v) - 1 = 0``;
    * eqn sufficient_regular (Prop. 4) as ``-n^T v >= 0``;
    * eqn two_stage_inequality: ``N_j(w) - 1 - margin >= 0``.

    Bent robot (4 eq, 10 ineq):

    * eqn necessary_bent: ``P n = 0`` with ``P = I - Qbar^{-T} V nu^T Qbar^T``
      (eqn P_bent), ``nu = B^{-1}(v)``, ``Qbar = dB/du`` (corrected Q-bar);
    * eqn two_stage_equality_bent in the normalised form ``F(v) - 1 = 0``;
    * eqn sufficient_bent1 as ``-n^T Qbar nu >= 0``;
    * eqn two_stage_inequality;
    * eqns 8_constraint_top / 8_constraint_bottom:
      ``N_j(w(xi_i)) - N_j(w) >= 0``, ``N_j(w(chi_i)) - N_j(w) >= 0`` at the Lp
      model's corners (module Note).

    Inequalities are ordered ``sign, safety, corners`` (see :attr:`names`).

    Args:
        robot, robot_pose, obstacle, obstacle_pose, v, margin: as in
            :func:`multiplier_residuals`.

    Returns:
        :class:`SafetyResiduals`.
    """
    _check_single(robot, robot_pose, obstacle, obstacle_pose, v, None, margin)
    return _paper_jit(robot, robot_pose, obstacle, obstacle_pose, v, margin)


def _compiled(kernel):
    """``kernel`` run as one compiled program when called on concrete arrays (an eager
    call of a bent kernel would dispatch, and the first time compile, hundreds of
    primitives one by one); inlined, as before, under an outer transformation (the
    planner's jitted, vmapped NLP functions), so those programs do not change."""
    jitted = jax.jit(kernel)

    def run(*args):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(args)):
            return kernel(*args)
        return jitted(*args)

    return run


_multiplier_jit = _compiled(_multiplier_kernel)
_paper_jit = _compiled(_paper_kernel)


# ----------------------------------------------------------------------------- batching
def _shape_axes(shape: Any, batched: bool) -> Any:
    """vmap in_axes for a shape pytree: 0 on leaves that carry a leading batch axis."""
    core = {"half_lengths": 1, "curvature": 0, "p": 0}
    fields = {}
    for name in ("half_lengths", "curvature", "p"):
        if name == "curvature" and not isinstance(shape, BentCuboid):
            continue
        leaf = getattr(shape, name)
        fields[name] = 0 if (batched and jnp.ndim(leaf) > core[name]) else None
    return build(type(shape), **fields)


def _leading(shape: Any) -> tuple[int, ...]:
    sizes = set()
    core = {"half_lengths": 1, "curvature": 0, "p": 0}
    for name, k in core.items():
        if name == "curvature" and not isinstance(shape, BentCuboid):
            continue
        leaf = jnp.asarray(getattr(shape, name))
        if leaf.ndim > k + 1:
            raise ValueError(
                f"{type(shape).__name__}.{name}: at most one leading batch axis is allowed "
                f"here, got shape {leaf.shape}"
            )
        if leaf.ndim == k + 1:
            sizes.add(leaf.shape[0])
    return tuple(sizes)


def _check_grid(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin):
    _check_form(form)
    _check_types(robot, obstacles)
    _check_pose("robot_poses", robot_poses)
    _check_pose("obstacle_poses", obstacle_poses)
    if len(robot_poses.batch_shape) != 1:
        raise ValueError(f"robot_poses: expected batch shape (T,), got {robot_poses.batch_shape}")
    if len(obstacle_poses.batch_shape) != 1:
        raise ValueError(
            f"obstacle_poses: expected batch shape (M,), got {obstacle_poses.batch_shape}"
        )
    t, m = robot_poses.batch_shape[0], obstacle_poses.batch_shape[0]
    for name, shp, n in (("robot", robot, t), ("obstacles", obstacles, m)):
        for size in _leading(shp):
            if size != n:
                raise ValueError(
                    f"{name}: batched shape parameters have leading size {size}, but the "
                    f"poses give {n}"
                )
    V_.check_shape("v", v, (t, m, 3))
    V_.check_finite("v", v)
    if form == "multiplier":
        if lam is None:
            raise ValueError("lam: required for form='multiplier', shape (T, M)")
        V_.check_shape("lam", lam, (t, m))
        V_.check_finite("lam", lam)
    if np.ndim(margin) != 0:
        raise ValueError(f"margin: expected a scalar, got shape {np.shape(margin)}")
    V_.check_finite("margin", margin)


def _grid_fn(form, robot, obstacles, kernel_args_fn):
    """vmap a single-instance kernel over obstacles (inner) then nodes (outer)."""
    r_axes = _shape_axes(robot, True)
    o_axes = _shape_axes(obstacles, True)

    def inner(rob, pose_t, obs, pose_j, v, lam, margin):
        return kernel_args_fn(rob, pose_t, obs, pose_j, v, lam, margin)

    over_obstacles = jax.vmap(inner, in_axes=(None, None, o_axes, 0, 0, 0, None))
    r_axes_inner = r_axes
    return jax.vmap(over_obstacles, in_axes=(r_axes_inner, 0, None, None, 0, 0, None))


def _kernel_for(form):
    if form == "multiplier":
        return _multiplier_kernel
    return lambda rob, pt, obs, pj, v, lam, margin: _paper_kernel(rob, pt, obs, pj, v, margin)


def residuals_grid(
    form: str,
    robot: Cuboid | BentCuboid,
    robot_poses: Pose,
    obstacles: Cuboid,
    obstacle_poses: Pose,
    v: Array,
    lam: Array | None = None,
    margin: float | Array = 0.0,
) -> SafetyResiduals:
    """Safety residuals over (time nodes x obstacles), vmapped.

    Args:
        form: ``"multiplier"`` (:func:`multiplier_residuals`) or ``"paper"``
            (:func:`paper_residuals`).
        robot: one shape, or one with a leading time axis on its leaves (e.g. a
            BentCuboid with ``curvature`` (T,)).
        robot_poses: poses with batch shape (T,).
        obstacles: a Cuboid whose leaves carry a leading obstacle axis
            (``half_lengths`` (M, 3), ``p`` (M,)) or a single Cuboid shared by all.
        obstacle_poses: batch shape (M,).
        v: closest points, (T, M, 3).
        lam: multipliers, (T, M) (multiplier form only).
        margin: scalar.

    Returns:
        :class:`SafetyResiduals` with ``eq`` (T, M, 4), ``ineq`` (T, M, k).
    """
    _check_grid(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin)
    return _residuals_grid(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin)


@partial(jax.jit, static_argnums=0)
def _residuals_grid(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin):
    # jitted: one compiled program per shape, where an eager vmap of the kernel would
    # dispatch (and, the first time, compile) each of its primitives separately
    v = jnp.asarray(v, jnp.float64)
    lam = jnp.zeros(v.shape[:2]) if lam is None else jnp.asarray(lam, jnp.float64)
    margin = jnp.asarray(margin, jnp.float64)
    fn = _grid_fn(form, robot, obstacles, _kernel_for(form))
    return fn(robot, robot_poses, obstacles, obstacle_poses, v, lam, margin)


def _jac_kernel(form):
    kern = _kernel_for(form)

    def f(rob, pose_t, obs, pose_j, v, lam, margin):
        def stacked(pos, quat, kappa, vv, ll):
            if isinstance(rob, BentCuboid):
                r = build(BentCuboid, half_lengths=rob.half_lengths, curvature=kappa, p=rob.p)
            else:
                r = rob
            pt = build(Pose, position=pos, quaternion=quat)
            return kern(r, pt, obs, pose_j, vv, ll, margin).stacked()

        bent = isinstance(rob, BentCuboid)
        kappa = rob.curvature if bent else jnp.zeros(())
        args = (pose_t.position, pose_t.quaternion, kappa, v, lam)
        res = kern(rob, pose_t, obs, pose_j, v, lam, margin)
        # Tangents only where the residuals depend on the argument: no curvature for a
        # regular robot, no multiplier in the paper form (fewer jvp directions).
        argnums = (0, 1) + ((2,) if bent else ()) + (3,) + ((4,) if form != "paper" else ())
        jac = dict(zip(argnums, jax.jacfwd(stacked, argnums=argnums)(*args), strict=True))
        n_res = res.stacked().shape[0]
        d_pos, d_quat, d_v = jac[0], jac[1], jac[3]
        d_k = jac[2] if bent else jnp.zeros((n_res,))
        d_lam = jac[4] if form != "paper" else jnp.zeros((n_res,))
        return res, d_pos, d_quat, d_k, d_v, d_lam

    return f


# (pose, obstacle) pairs per node chunk of the closed-form Jacobian of a bent robot.
# Every term of a grid is materialised (collision/_grid_jacobian.py), ~1.3 kB per
# pair besides the 1.5 kB of output: in one piece a 4000 x 8 grid held 42 MB of
# temporaries and 47 MB of output, and the fresh pages of both (glibc serves blocks
# above 32 MB by mmap, zero-filled on first touch) took 40 % of its run time (perf,
# 2026-12-22). In chunks of ~2000 pairs the temporaries stay in cache and are
# reused. A rigid robot's grid (~0.6 kB of output per pair) measured no faster in
# chunks, so it stays in one piece.
_JACOBIAN_CHUNK_PAIRS = 2048


def _node_chunks(t: int, m: int) -> tuple[int, int]:
    """(nodes per chunk, number of chunks) for a (t, m) grid: equal chunks of at
    most about _JACOBIAN_CHUNK_PAIRS pairs (one chunk when the grid is that small)."""
    n = -(-t * m // _JACOBIAN_CHUNK_PAIRS)
    if n <= 1:  # small (or empty) grids: one piece
        return t, 1
    c = -(-t // n)
    return c, -(-t // c)


def _grid_jacobian_by_node_chunks(form, robot, robot_poses, obstacles, obstacle_poses, v, lam,
                                  margin):  # fmt: skip
    """:func:`grid_jacobian` over chunks of consecutive nodes, written in place into
    the (T, M, ...) outputs. The last chunk starts at T - chunk (overlapping its
    predecessor, whose pairs it recomputes), so T need not divide and no padded
    copy is made. A non-finite ``v`` or ``lam`` anywhere still makes every output
    NaN, as in one piece."""
    t = v.shape[0]
    c, n = _node_chunks(t, v.shape[1])
    axes = _shape_axes(robot, True)  # 0 on the per-node shape leaves, None on shared
    finite = jnp.all(jnp.isfinite(v)) & jnp.all(jnp.isfinite(lam))

    def block(start):
        def take(x):
            return jax.lax.dynamic_slice_in_dim(x, start, c, axis=0)

        rob = jax.tree.map(
            lambda a, x: x if a is None else take(x), axes, robot, is_leaf=lambda a: a is None
        )
        v_c = jnp.where(finite, take(v), jnp.nan)
        return grid_jacobian(form, rob, jax.tree.map(take, robot_poses), obstacles,
                             obstacle_poses, v_c, take(lam), margin)  # fmt: skip

    return blocks_in_place(block, n, lambda i: jnp.minimum(i * c, t - c), t)


@partial(jax.jit, static_argnums=0)
def _residuals_and_jacobian(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin):
    # closed form, structure of arrays (collision/_grid_jacobian.py), by node chunks
    # on large grids
    t, m = v.shape[:2]
    chunked = isinstance(robot, BentCuboid) and _node_chunks(t, m)[1] > 1
    fn = _grid_jacobian_by_node_chunks if chunked else grid_jacobian
    eq, ineq, d_pos, d_quat, d_k, d_v, d_lam = fn(
        form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin
    )
    names = residual_names(robot, form)
    return SafetyJacobian(
        residuals=SafetyResiduals(eq=eq, ineq=ineq, names=names),
        position=d_pos,
        quaternion=d_quat,
        curvature=d_k,
        v=d_v,
        lam=d_lam,
        names=names,
    )


@partial(jax.jit, static_argnums=0)
def _residuals_and_jacobian_autodiff(
    form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin
):
    """``jax.jacfwd`` of the single-pair kernels, vmapped: the reference for the
    closed form of :mod:`lpjax.collision._grid_jacobian` in the tests and the
    benchmark."""
    fn = _grid_fn(form, robot, obstacles, _jac_kernel(form))
    res, d_pos, d_quat, d_k, d_v, d_lam = fn(
        robot, robot_poses, obstacles, obstacle_poses, v, lam, margin
    )
    return SafetyJacobian(
        residuals=res,
        position=d_pos,
        quaternion=d_quat,
        curvature=d_k,
        v=d_v,
        lam=d_lam,
        names=res.names,
    )


def residuals_and_jacobian(
    form: str,
    robot: Cuboid | BentCuboid,
    robot_poses: Pose,
    obstacles: Cuboid,
    obstacle_poses: Pose,
    v: Array,
    lam: Array | None = None,
    margin: float | Array = 0.0,
) -> SafetyJacobian:
    """Jitted residuals and their exact Jacobians over (time nodes x obstacles).

    Arguments as in :func:`residuals_grid`. The Jacobians are of the stacked
    residuals ``[eq, ineq]`` with respect to the robot position, quaternion,
    curvature, ``v`` and ``lam``, i.e. the blocks a collocation NLP needs, in
    closed form on structure-of-arrays grids (:mod:`lpjax.collision._grid_jacobian`;
    equal to ``jax.jacfwd`` of the single-pair kernels to rounding). Obstacles are
    data (no derivative). A non-finite ``v`` or ``lam`` inside a jit gives NaN
    everywhere. For a bent robot, grids above ~2000 pairs are evaluated in chunks of
    consecutive nodes written in place into the outputs, so the temporaries stay
    bounded: 3.8 MB for M = 8 at T = 4000 and at T = 16000 (XLA's memory analysis),
    against 42 MB at T = 4000 in one piece.

    Returns:
        :class:`SafetyJacobian` with leading shape (T, M).
    """
    _check_grid(form, robot, robot_poses, obstacles, obstacle_poses, v, lam, margin)
    v = jnp.asarray(v, jnp.float64)
    lam = jnp.zeros(v.shape[:2]) if lam is None else jnp.asarray(lam, jnp.float64)
    return _residuals_and_jacobian(
        form, robot, robot_poses, obstacles, obstacle_poses, v, lam, jnp.asarray(margin, float)
    )
