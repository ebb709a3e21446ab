r"""The planning NLP: a flat B-spline transcription of the paper's section VII problem.

Unknowns (the vector ``x``, see :class:`Layout`):

* interior control points of the position spline :math:`p(\tau)` ((n_c - 2, 3)) and of
  the (unnormalised) quaternion spline :math:`q(\tau)` ((n_c - 2, 4)); for a bendable
  robot also of the curvature spline :math:`\kappa(\tau)` ((n_c - 2,)). The first and
  last control points of a clamped spline are its end values: they are the boundary
  poses/curvatures and are *not* unknowns (eliminated, not constrained);
* when the cost depends on time (``curvature_weight > 0`` for a bendable robot, or
  ``time_weight > 0``): the time scales :math:`s_i = dt/d\tau > 0` at the nodes;
* per collocation node :math:`i` and obstacle :math:`j`: the auxiliary closest point
  :math:`v_{ij}` (robot frame, 3) and, in the multiplier form, its multiplier
  :math:`\lambda_{ij} \ge 0` (a variable bound: the sign condition).

Constraints at the collocation nodes :math:`\tau_i` (uniform on [0, 1]):

* kinematics (eqn kinematicsSE3, flat form, :mod:`lpjax.trajectory.kinematics`): the two
  lateral components :math:`e_{1,2}^\top R(\hat q)^\top p' = 0`, divided by the
  start-goal distance :math:`L_{ref}` (scaling);
* safety: :func:`lpjax.collision.constraints.multiplier_residuals` (default) or
  :func:`~lpjax.collision.constraints.paper_residuals` (``constraint_form =
  "projection"``) per node and obstacle, with a traced margin per (node, obstacle);
* control bounds, when the :math:`s_i` are variables (linear in :math:`s_i`):
  :math:`u_{min} s_i \le e_0^\top R^\top p' \le u_{max} s_i` and
  :math:`\omega_{min} s_i \le \omega_{\tau,k} \le \omega_{max} s_i`, divided by the
  largest bound magnitude;
* curvature bounds on the control points (convex hull: the whole spline obeys them),
  intersected with the valid range of the bent body (DESIGN.md item 7).

Cost (Gauss--Legendre quadrature on every knot span; the time-dependent terms by the
trapezoidal rule on the nodes, where the :math:`s_i` live):

.. math::

    \int_0^1 \sqrt{|p'|^2 + \epsilon_L^2}\, d\tau
    + w_\kappa \sum_i a_i s_i \sqrt{\kappa_i^2 + \epsilon_\kappa^2}
    + w_\omega \int_0^1 |\omega_\tau|^2 d\tau
    + w_q \int_0^1 (|q|^2 - 1)^2 d\tau + w_T \sum_i a_i s_i .

The first term is the paper's path length :math:`\int |\dot p|\,dt` (it does not
depend on the time parametrisation); the second is its :math:`\lambda \int
|\kappa|\,dt`; both are smoothed (:math:`\epsilon_L = ` ``length_smoothing``
:math:`\cdot L_{ref}`, :math:`\epsilon_\kappa` = ``curvature_smoothing``) so that the
NLP is :math:`C^2`. The rotation term (:math:`w_\omega` = ``CostSpec.rotation_weight``)
is the well-posedness regulariser of DESIGN.md item 9: with the path length alone
turning on the spot costs nothing, the infimum is a polyline with point turns and
:math:`\tau` is not determined along them. The quaternion term only fixes the scale
of the unnormalised quaternion spline (a gauge freedom, since every formula uses
:math:`q/|q|`).

Final time. The time map :math:`t(\tau)` is free (the paper's :math:`T_f` is free
and its controls are arbitrary functions of time). When nothing in the cost depends
on time (the rigid experiment) it is *eliminated*: the reported trajectory uses the
time-optimal reparametrisation of the planned geometric path under the bounds,
:math:`dt/d\tau = \max(|u_\tau|/u_{max}, |\omega_{\tau,k}|/\omega_{max})` on the dense
samples, :math:`T_f = \int_0^1 dt/d\tau\, d\tau`, so the bounds hold everywhere
(:meth:`Transcription.time_map`). When the cost depends on time (bendable:
:math:`\int |\kappa|\,dt`) the node time scales :math:`s_i` are unknowns with the linear
bound constraints above (a single :math:`T_f` would be a dense column and would force
the speed profile into the spline's :math:`\tau`-parametrisation).

Sparsity. Every node touches ``degree + 1`` consecutive control points of each spline
and its own :math:`(v_{ij}, \lambda_{ij})`; :meth:`Transcription.jacobian_patterns` and
:meth:`Transcription.hessian_pattern` give the exact structural patterns (from the
B-spline support) to :class:`lpjax.solvers.nlp.NLP`, so the compressed Jacobian needs a
number of directional derivatives independent of the number of nodes.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from .. import _config  # noqa: F401  (x64)
from .._pytree import build
from ..collision.constraints import multiplier_residuals, paper_residuals
from ..geometry.shapes import BentCuboid, Cuboid, max_valid_curvature
from ..scenarios.model import Scenario
from ..se3 import Pose, quat_normalize
from ..solvers.nlp import NLP, LocalConstraints, LocalHessian
from .bspline import BSpline, banded_evaluate
from .kinematics import body_rates, body_velocity, lateral_axes, slerp

Array = jax.Array

__all__ = ["Layout", "SplineGuess", "Transcription"]

#: Fraction of the valid curvature range the planner allows (DESIGN.md item 7): the
#: bent body degenerates at the limit itself.
CURVATURE_VALID_FRACTION = 0.98


@dataclasses.dataclass(frozen=True)
class SplineGuess:
    """Full control points of a path (end points included).

    Attributes:
        position: (n_c, 3).
        quaternion: (n_c, 4) (wxyz, unnormalised allowed).
        curvature: (n_c,) (zeros for a rigid robot).
    """

    position: np.ndarray
    quaternion: np.ndarray
    curvature: np.ndarray


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each unknown lives in ``x`` (slices of the flat vector)."""

    n_ctrl: int
    n_nodes: int
    n_obs: int
    bendable: bool
    time_variable: bool
    has_lambda: bool

    @property
    def n_int(self) -> int:
        return self.n_ctrl - 2

    def _sizes(self) -> list[tuple[str, int]]:
        k = self.n_int
        s = [("pos", 3 * k), ("quat", 4 * k)]
        if self.bendable:
            s.append(("kappa", k))
        if self.time_variable:
            s.append(("s", self.n_nodes))
        s.append(("v", 3 * self.n_nodes * self.n_obs))
        if self.has_lambda:
            s.append(("lam", self.n_nodes * self.n_obs))
        return s

    @property
    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in self._sizes():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def n(self) -> int:
        return sum(size for _, size in self._sizes())

    def index(self, name: str) -> np.ndarray:
        """Indices of a block, shaped like the block ((k, 3), (N, M, 3), ...)."""
        s = self.slices[name]
        idx = np.arange(s.start, s.stop)
        k, nn, m = self.n_int, self.n_nodes, self.n_obs
        shapes = {
            "pos": (k, 3),
            "quat": (k, 4),
            "kappa": (k,),
            "s": (nn,),
            "v": (nn, m, 3),
            "lam": (nn, m),
        }
        return idx.reshape(shapes[name])


def _gauss_legendre(knots: np.ndarray, n_per_span: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature nodes and weights on every non-degenerate knot span of [0, 1]."""
    xg, wg = np.polynomial.legendre.leggauss(n_per_span)
    u = np.unique(knots)
    a, b = u[:-1], u[1:]
    t = (0.5 * (b - a))[:, None] * xg[None, :] + (0.5 * (a + b))[:, None]
    w = (0.5 * (b - a))[:, None] * wg[None, :]
    return t.reshape(-1), w.reshape(-1)


def _scaled_half_lengths(half_lengths: Any, model: str, exact: bool, p: Array) -> Array:
    """Effective half-lengths with a traced p (enclosing: x 3^(1/p), DESIGN.md item 8)."""
    hl = jnp.asarray(half_lengths, dtype=jnp.float64)
    if model == "enclosing" and not exact:
        return hl * 3.0 ** (1.0 / p)
    return hl


def _shape_scale(model: str, exact: bool, p: float) -> float:
    return 3.0 ** (1.0 / p) if (model == "enclosing" and not exact) else 1.0


def usable_curvature_range(robot: Any, p_min: float) -> tuple[float, float, float, np.ndarray]:
    """The curvature range the planner enforces for a bendable robot spec.

    The file's ``curvature_bounds`` intersected with ``CURVATURE_VALID_FRACTION`` x
    the valid range ``|kappa| < kv`` of the bent body at the smallest ``p`` of the
    continuation (the enclosing model is largest there, so its limit is tightest;
    DESIGN.md item 7). Returns ``(lo, hi, kv, half_lengths_at_p_min)``.
    """
    hl_eff = np.asarray(robot.shape.half_lengths) * _shape_scale(robot.shape.model, False, p_min)
    kv = max_valid_curvature(hl_eff)
    lo, hi = (float(b) for b in robot.curvature_bounds)
    k = CURVATURE_VALID_FRACTION * kv
    return max(lo, -k), min(hi, k), float(kv), hl_eff


class Transcription:
    """The planning NLP of a scenario (see the module docstring for the mathematics).

    Args:
        scenario: the :class:`~lpjax.scenarios.model.Scenario`.
        collocation: number of collocation nodes N (default ``planner.collocation``).
        control_points: control points per spline (default ``planner.control_points``).
        degree: spline degree (default ``planner.degree``).
        constraint_form: ``"multiplier"`` or ``"projection"`` (default from the scenario).
        p_min: smallest p the NLP will be solved at (continuation); the curvature
            bound is intersected with the valid range of the *largest* (enclosing)
            body over the stages, i.e. at ``p_min``.
        nodes: explicit collocation times (strictly increasing, 0 ... 1), e.g. after
            nodes were inserted where the dense check failed (default: uniform).
        contacts: the obstacle of each collision column: ``0 ... M - 1`` then extra
            columns, each a second closest point (with its own auxiliaries and rows)
            on an obstacle that a bendable robot touches in two places (default one
            column per obstacle). Per-pair arrays (margins, ``active``, ``v``) are
            (N, len(contacts)).

    Attributes:
        nlp: the :class:`lpjax.solvers.nlp.NLP` (``f, c_eq, c_in`` take ``(x, params)``).
        layout: :class:`Layout`.
        spline: the :class:`~lpjax.trajectory.bspline.BSpline` space.
        tau: collocation nodes (N,).
        kappa_bound: the curvature bound actually used (``(lo, hi)``), or ``None``.
        notes: human-readable notes on bounds intersected etc.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        collocation: int | None = None,
        control_points: int | None = None,
        degree: int | None = None,
        constraint_form: str | None = None,
        p_min: float | None = None,
        nodes: Any = None,
        contacts: Any = None,
    ) -> None:
        pl = scenario.planner
        self.scenario = scenario
        if nodes is not None:
            t = np.asarray(nodes, dtype=np.float64).reshape(-1)
            if t.size < 2 or t[0] != 0.0 or t[-1] != 1.0 or np.any(np.diff(t) <= 0):
                raise ValueError(
                    "nodes: expected strictly increasing collocation times from 0 to 1, "
                    f"got {t.size} values"
                )
            collocation = t.size
        self.n_nodes = int(pl.collocation if collocation is None else collocation)
        self.degree = int(pl.degree if degree is None else degree)
        self.n_ctrl = int(pl.control_points if control_points is None else control_points)
        self.form = pl.constraint_form if constraint_form is None else constraint_form
        if self.form not in ("multiplier", "projection"):
            raise ValueError(
                f"constraint_form: expected 'multiplier' or 'projection', got {self.form!r}"
            )
        if self.n_nodes < 2:
            raise ValueError(f"collocation: need at least 2 nodes, got {self.n_nodes}")
        if self.n_ctrl < self.degree + 1 or self.n_ctrl < 3:
            raise ValueError(
                f"control_points: need at least max(3, degree + 1) = "
                f"{max(3, self.degree + 1)}, got {self.n_ctrl}"
            )
        rob = scenario.robot
        self.bendable = rob.bendable
        n_real = len(scenario.obstacles)
        if n_real == 0:
            raise ValueError("scenario: the planner needs at least one obstacle")
        # Contact columns: one per obstacle, then extra ones (a second closest point of
        # the same obstacle, for a non-convex robot touching it in two places).
        self.contacts = np.arange(n_real)
        if contacts is not None:
            c = np.asarray(contacts).reshape(-1)
            if (
                c.dtype.kind not in "iu"
                or c.size < n_real
                or np.any(c[:n_real] != np.arange(n_real))
                or np.any((c < 0) | (c >= n_real))
            ):
                raise ValueError(
                    f"contacts: expected the obstacle indices 0 ... {n_real - 1} in order, "
                    f"then any extra ones in that range, got {c.tolist()}"
                )
            self.contacts = c.astype(np.int64)
        self.n_obs = int(self.contacts.size)  # collision columns (pairs per node)
        cost = scenario.cost
        self.time_weight = float(getattr(cost, "time_weight", 0.0))
        self.time_variable = (self.bendable and cost.curvature_weight > 0) or self.time_weight > 0
        self.layout = Layout(
            n_ctrl=self.n_ctrl,
            n_nodes=self.n_nodes,
            n_obs=self.n_obs,
            bendable=self.bendable,
            time_variable=self.time_variable,
            has_lambda=self.form == "multiplier",
        )
        self.spline = BSpline.uniform(self.n_ctrl, self.degree)
        self.tau = np.linspace(0.0, 1.0, self.n_nodes) if nodes is None else t
        # The end nodes carry the given boundary poses (and curvatures): their pairs
        # are pinned like switched-off ones (see default_params). Their auxiliaries
        # are determined by constants, so they are no decision of the NLP; at a
        # flat contact (a face of a high-p body parallel to a wall) the tangential
        # coordinates of v are fixed only by rows of slope ~1e-14, and the proximal
        # term's pull towards the stage's starting closest point could be balanced
        # only by multipliers ~1e10: the SQP stalled there (curved-passage, p = 14,
        # dual residual 2.5e-4 on the first and last node's pairs, everything else
        # converged). Their safety is the scenario's own; the dense check measures it.
        self.end_mask = np.where((self.tau <= 0.0) | (self.tau >= 1.0), 0.0, 1.0)[:, None]
        h = np.diff(self.tau)
        self.node_weights = np.concatenate([h, [0.0]]) / 2 + np.concatenate([[0.0], h]) / 2
        self._b0 = self.spline.basis(self.tau, 0)
        self._b1 = self.spline.basis(self.tau, 1)
        self.tau_quad, self.w_quad = _gauss_legendre(self.spline.knots, self.degree + 1)
        self._q0 = self.spline.basis(self.tau_quad, 0)
        self._q1 = self.spline.basis(self.tau_quad, 1)

        # boundary data
        start, goal = scenario.start.build(), scenario.goal.build()
        self.p_start = np.asarray(start.position, dtype=np.float64)
        self.p_goal = np.asarray(goal.position, dtype=np.float64)
        qs = np.asarray(start.quaternion, dtype=np.float64)
        qg = np.asarray(goal.quaternion, dtype=np.float64)
        if qs @ qg < 0:  # q and -q are the same rotation: take the short way
            qg = -qg
        self.q_start, self.q_goal = qs, qg
        self.k_start = float(rob.curvature_start) if self.bendable else 0.0
        self.k_goal = float(rob.curvature_goal) if self.bendable else 0.0
        self.L_ref = max(float(np.linalg.norm(self.p_goal - self.p_start)), 1.0)
        self.axes = lateral_axes(rob.velocity_direction)

        # bounds of the controls
        self.speed_bounds = tuple(float(b) for b in scenario.bounds.speed)
        self.omega_bounds = tuple(float(b) for b in scenario.bounds.omega)
        self.notes: list[str] = []
        self.kappa_bound: tuple[float, float] | None = None
        if self.bendable:
            p_lo = float(rob.shape.p if p_min is None else min(p_min, rob.shape.p))
            klo, khi, kv, hl_eff = usable_curvature_range(rob, p_lo)
            lo, hi = (float(b) for b in rob.curvature_bounds)
            if klo > min(self.k_start, self.k_goal) or khi < max(self.k_start, self.k_goal):
                raise ValueError(
                    f"robot.curvature_start/goal ({self.k_start}, {self.k_goal}) lie outside "
                    f"the usable curvature range [{klo:.4g}, {khi:.4g}] (user bounds "
                    f"[{lo}, {hi}] intersected with {CURVATURE_VALID_FRACTION} x the valid "
                    f"range |kappa| < {kv:.4g} of the body at "
                    f"p = {p_lo:g}); raise the smallest p of the schedule"
                )
            self.kappa_bound = (klo, khi)
            if klo > lo or khi < hi:
                self.notes.append(
                    f"curvature bound [{lo:g}, {hi:g}] intersected with the valid range of the "
                    f"bent body (|kappa| <= {CURVATURE_VALID_FRACTION:g} x "
                    f"{kv:.4f}, the validity limit of the "
                    f"enclosing body at p = {p_lo:g}, half-lengths "
                    f"({', '.join(f'{float(h):.4f}' for h in hl_eff)})): "
                    f"[{klo:.4f}, {khi:.4f}] (DESIGN.md item 7)"
                )

        # obstacles: fixed poses, shapes with traced p
        self._obs = []
        for o in scenario.obstacles:
            pose = o.pose.build()
            self._obs.append(
                dict(
                    half_lengths=np.asarray(o.shape.half_lengths, dtype=np.float64),
                    model=o.shape.model,
                    exact=o.shape.exact,
                    p=float(o.shape.p) if not o.shape.exact else 2.0,
                    position=np.asarray(pose.position),
                    quaternion=np.asarray(pose.quaternion),
                )
            )
        self._obs = [self._obs[j] for j in self.contacts]
        self.n_col_ineq = self._collision_ineq_count()
        self.nlp = self._build_nlp()

    # ------------------------------------------------------------------ params
    def default_params(
        self,
        p: float | None = None,
        margin: Any = 0.0,
        v_ref: Any = None,
        active: Any = None,
        lam_ref: Any = None,
    ) -> dict[str, Any]:
        """Traced parameters: exponents (robot, obstacles), margins (N, M), weights.

        ``p`` sets every non-exact shape's exponent to ``min(p, shape.p)`` (one
        continuation stage); ``None`` uses the scenario's own p. ``v_ref`` (N, M, 3)
        switches on the proximal term ``planner.proximal_weight / N * sum |v - v_ref|^2``
        on the auxiliary closest points (off when ``None``).

        ``active`` (N, M) of 0/1 (default all 1) switches collision pairs off: an
        inactive pair's equality rows become ``v - v_ref = 0`` and (multiplier form)
        ``lam - lam_ref = 0`` (the paper form's surface row becomes ``0 = 0``), its
        inequality rows the constant 1. The NLP's structure (and compilation) is the
        same; the caller is responsible for safety of inactive pairs (the planner
        switches off only pairs far from contact and checks them after every solve).
        The pairs of the two end nodes (the given boundary poses) are always switched
        off (``end_mask``): nothing in the NLP can change them, and their safety is
        the scenario's (the planner's dense check includes the end nodes). Their
        auxiliaries stay at ``v_ref`` (zeros without it).
        """
        rob = self.scenario.robot.shape
        pr = float(rob.p if p is None else min(p, rob.p))
        po = np.array(
            [2.0 if o["exact"] else (o["p"] if p is None else min(p, o["p"])) for o in self._obs]
        )
        if active is not None and v_ref is None:
            raise ValueError("active: needs v_ref (the pinned closest points of inactive pairs)")
        cost = self.scenario.cost
        return {
            "p_robot": np.asarray(pr),
            "p_obs": po,
            "margin": np.broadcast_to(
                np.asarray(margin, dtype=np.float64), (self.n_nodes, self.n_obs)
            ).copy(),
            "rotation_weight": np.asarray(float(cost.rotation_weight)),
            "translation_weight": np.asarray(float(getattr(cost, "translation_weight", 0.0))),
            "curvature_rate_weight": np.asarray(float(getattr(cost, "curvature_rate_weight", 0.0))),
            "curvature_weight": np.asarray(float(cost.curvature_weight)),
            "quat_weight": np.asarray(float(getattr(cost, "quaternion_weight", 1.0))),
            "eps_length": np.asarray(float(getattr(cost, "length_smoothing", 1e-2)) * self.L_ref),
            "eps_kappa": np.asarray(float(getattr(cost, "curvature_smoothing", 1e-2))),
            "time_weight": np.asarray(self.time_weight),
            "proximal_weight": np.asarray(
                0.0 if v_ref is None else float(self.scenario.planner.proximal_weight)
            ),
            "v_ref": (
                np.zeros((self.n_nodes, self.n_obs, 3))
                if v_ref is None
                else np.asarray(v_ref, dtype=np.float64).reshape(self.n_nodes, self.n_obs, 3)
            ),
            "active": (
                np.ones((self.n_nodes, self.n_obs))
                if active is None
                else np.asarray(active, dtype=np.float64).reshape(self.n_nodes, self.n_obs)
            ),
            "lam_ref": (
                np.ones((self.n_nodes, self.n_obs))
                if lam_ref is None
                else np.asarray(lam_ref, dtype=np.float64).reshape(self.n_nodes, self.n_obs)
            ),
        }

    # ------------------------------------------------------------------ pack / unpack
    def unpack(self, x: Array) -> dict[str, Array]:
        """Full control points and auxiliaries from ``x`` (JAX or NumPy)."""
        lay = self.layout
        sl = lay.slices
        xp = jnp if isinstance(x, jax.Array) else np
        x = xp.asarray(x)
        k = lay.n_int
        pos = x[sl["pos"]].reshape(k, 3)
        quat = x[sl["quat"]].reshape(k, 4)
        P = xp.concatenate([self.p_start[None], pos, self.p_goal[None]], axis=0)
        Q = xp.concatenate([self.q_start[None], quat, self.q_goal[None]], axis=0)
        if lay.bendable:
            kk = x[sl["kappa"]]
            K = xp.concatenate([xp.asarray([self.k_start]), kk, xp.asarray([self.k_goal])])
        else:
            K = xp.zeros(self.n_ctrl)
        out = {"P": P, "Q": Q, "K": K}
        out["s"] = x[sl["s"]] if lay.time_variable else None
        out["v"] = x[sl["v"]].reshape(self.n_nodes, self.n_obs, 3)
        if lay.has_lambda:
            out["lam"] = x[sl["lam"]].reshape(self.n_nodes, self.n_obs)
        else:
            out["lam"] = None
        return out

    def pack(
        self,
        guess: SplineGuess,
        v: Any,
        lam: Any = None,
        s: Any = None,
    ) -> np.ndarray:
        """Flat ``x`` from full control points (end points ignored) and auxiliaries.

        ``s``: time scales dt/dtau at the nodes (scalar or (N,); default 1), used only
        when the cost depends on time.
        """
        lay = self.layout
        sl = lay.slices
        x = np.zeros(lay.n)
        x[sl["pos"]] = np.asarray(guess.position, dtype=np.float64)[1:-1].reshape(-1)
        x[sl["quat"]] = np.asarray(guess.quaternion, dtype=np.float64)[1:-1].reshape(-1)
        if lay.bendable:
            x[sl["kappa"]] = np.asarray(guess.curvature, dtype=np.float64)[1:-1]
        if lay.time_variable:
            x[sl["s"]] = np.broadcast_to(np.asarray(1.0 if s is None else s, float), (lay.n_nodes,))
        x[sl["v"]] = np.asarray(v, dtype=np.float64).reshape(-1)
        if lay.has_lambda:
            lam = np.ones((self.n_nodes, self.n_obs)) if lam is None else lam
            x[sl["lam"]] = np.asarray(lam, dtype=np.float64).reshape(-1)
        return x

    def guess_from_x(self, x: Any) -> SplineGuess:
        u = self.unpack(np.asarray(x, dtype=np.float64))
        return SplineGuess(np.asarray(u["P"]), np.asarray(u["Q"]), np.asarray(u["K"]))

    # ------------------------------------------------------------------ geometry
    def robot_shape(self, kappa: Array, p: Array) -> Cuboid | BentCuboid:
        """The robot's Lp model at curvature ``kappa`` and exponent ``p`` (traced)."""
        rs = self.scenario.robot.shape
        hl = _scaled_half_lengths(rs.half_lengths, rs.model, False, p)
        if self.bendable:
            return build(BentCuboid, half_lengths=hl, curvature=jnp.asarray(kappa), p=p)
        return build(Cuboid, half_lengths=hl, p=p)

    def obstacle(self, j: int, p: Array) -> tuple[Cuboid, Pose]:
        o = self._obs[j]
        hl = _scaled_half_lengths(o["half_lengths"], o["model"], o["exact"], p)
        shape = build(Cuboid, half_lengths=hl, p=jnp.asarray(p, dtype=jnp.float64))
        pose = build(
            Pose,
            position=jnp.asarray(o["position"]),
            quaternion=jnp.asarray(o["quaternion"]),
        )
        return shape, pose

    def _collision_ineq_count(self) -> int:
        k = 10 if self.bendable else 2
        return k - 1 if self.form == "multiplier" else k

    # ------------------------------------------------------------------ evaluation
    def node_states(self, u: dict[str, Array]) -> dict[str, Array]:
        """Spline values at the collocation nodes."""
        return {
            "pos": self._b0.evaluate(u["P"]),
            "dpos": self._b1.evaluate(u["P"]),
            "q": self._b0.evaluate(u["Q"]),
            "dq": self._b1.evaluate(u["Q"]),
            "kappa": self._b0.evaluate(u["K"]),
        }

    def _collision(self, nodes: dict[str, Array], u: dict[str, Array], prm: dict[str, Any]):
        """Stacked collision residuals: eq (N, M, 4), ineq (N, M, k')."""
        qn = quat_normalize(nodes["q"])
        p_r = jnp.asarray(prm["p_robot"], dtype=jnp.float64)
        lam = u["lam"] if u["lam"] is not None else jnp.zeros((self.n_nodes, self.n_obs))
        act = self._active(prm)
        v_ref = jnp.asarray(prm["v_ref"], dtype=jnp.float64)
        lam_ref = jnp.asarray(prm["lam_ref"], dtype=jnp.float64)
        eqs, ins = [], []
        for j in range(self.n_obs):
            obs, opose = self.obstacle(j, jnp.asarray(prm["p_obs"])[j])

            def kern(pos, q, kappa, v, lam, a, margin, vr, lr, obs=obs, opose=opose):
                return self._pair_rows(pos, q, kappa, v, lam, a, margin, vr, lr, obs, opose, p_r)

            e, i = jax.vmap(kern)(
                nodes["pos"], qn, nodes["kappa"], u["v"][:, j], lam[:, j], act[:, j],
                prm["margin"][:, j], v_ref[:, j], lam_ref[:, j],
            )  # fmt: skip
            eqs.append(e)
            ins.append(i)
        return jnp.stack(eqs, axis=1), jnp.stack(ins, axis=1)

    def _active(self, prm: dict[str, Any]) -> Array:
        """The pairs' on/off switches (N, M): ``prm["active"]`` with the end nodes off."""
        act = jnp.asarray(prm["active"], dtype=jnp.float64)
        return act * jnp.asarray(self.end_mask, dtype=jnp.float64)

    def _pair_rows(self, pos, q, kappa, v, lam, a, margin, v_ref, lam_ref, obs, opose, p_r):
        """(eq (4,), ineq (k',)) of one pair, switched off when ``a = 0`` (see
        default_params: the auxiliaries are pinned, the inequalities are the constant 1)."""
        e, i = self._pair_residuals(pos, q, kappa, v, lam, margin, obs, opose, p_r)
        last = lam - lam_ref if self.form == "multiplier" else jnp.zeros(())
        pinned = jnp.concatenate([v - v_ref, last[None]])
        return a * e + (1.0 - a) * pinned, a * i + (1.0 - a)

    def _pair_residuals(self, pos, q, kappa, v, lam, margin, obs, opose, p_r):
        """(eq (4,), ineq (k',)) of one (node, obstacle) pair, ``q`` already normalised."""
        robot = self.robot_shape(kappa, p_r)
        pose = build(Pose, position=pos, quaternion=q)
        if self.form == "multiplier":
            r = multiplier_residuals(robot, pose, obs, opose, v, lam, margin)
            return r.eq, r.ineq[1:]  # lam >= 0 is a variable bound
        r = paper_residuals(robot, pose, obs, opose, v, margin)
        return r.eq, r.ineq

    def _kinematics(self, nodes: dict[str, Array]) -> Array:
        vb = jax.vmap(body_velocity)(nodes["q"], nodes["dpos"])  # (N, 3)
        lat = vb @ jnp.asarray(self.axes[1:].T)  # (N, 2)
        return lat / self.L_ref

    def _control_bounds(self, nodes: dict[str, Array], s: Array) -> Array:
        """u_min s <= u_tau <= u_max s and the same for each omega_tau (N, 8), scaled."""
        vb = jax.vmap(body_velocity)(nodes["q"], nodes["dpos"])
        u_tau = vb @ jnp.asarray(self.axes[0])
        w_tau = jax.vmap(body_rates)(nodes["q"], nodes["dq"])  # (N, 3)
        umin, umax = self.speed_bounds
        wmin, wmax = self.omega_bounds
        su = max(abs(umin), abs(umax))
        sw = max(abs(wmin), abs(wmax))
        cu = jnp.stack([(umax * s - u_tau) / su, (u_tau - umin * s) / su], axis=-1)  # (N, 2)
        s3 = jnp.broadcast_to(s[:, None], w_tau.shape)
        cw = jnp.concatenate([(wmax * s3 - w_tau) / sw, (w_tau - wmin * s3) / sw], axis=-1)
        return jnp.concatenate([cu, cw], axis=-1)  # (N, 8)

    def _quad_terms(self, dp, q, dq, dk, prm) -> dict[str, Array]:
        """Integrands of the cost at one quadrature sample (before the weight)."""
        wt = body_rates(q, dq)
        qq = jnp.sum(q * q) - 1.0
        terms = {
            "length": jnp.sqrt(jnp.sum(dp * dp) + prm["eps_length"] ** 2),
            "rotation": prm["rotation_weight"] * jnp.sum(wt * wt),
            "translation": prm["translation_weight"] * jnp.sum(dp * dp) / self.L_ref**2,
            "quaternion": prm["quat_weight"] * qq * qq,
        }
        if self.bendable:
            # bending-rate regulariser: with the time scale free, a change of kappa
            # while the robot stands still costs nothing in int |kappa| dt, so without
            # it the bend would be squeezed between two nodes (unchecked shapes)
            terms["curvature_rate"] = prm["curvature_rate_weight"] * dk * dk
        return terms

    def _node_terms(self, kappa, s, prm) -> dict[str, Array]:
        """Integrands of the cost at one node, in tau (``g s``; trapezoidal weights)."""
        terms = {}
        if self.bendable:
            kabs = jnp.sqrt(kappa * kappa + prm["eps_kappa"] ** 2)
            terms["curvature"] = prm["curvature_weight"] * s * kabs
        terms["time"] = prm["time_weight"] * s
        return terms

    def _proximal(self, dv, prm) -> Array:
        """Proximal term on the auxiliary closest points (see default_params)."""
        return prm["proximal_weight"] * jnp.sum(dv * dv) / self.n_nodes

    def objective_terms(self, x: Array, prm: dict[str, Any]) -> dict[str, Array]:
        """The cost terms (smoothed as in the NLP), each a scalar."""
        u = self.unpack(x)
        w = jnp.asarray(self.w_quad)
        dp = self._q1.evaluate(u["P"])
        q = self._q0.evaluate(u["Q"])
        dq = self._q1.evaluate(u["Q"])
        dk = self._q1.evaluate(u["K"])
        per = jax.vmap(lambda a, b, c, d: self._quad_terms(a, b, c, d, prm))(dp, q, dq, dk)
        terms = {k: jnp.sum(w * v) for k, v in per.items()}
        terms["proximal"] = self._proximal(u["v"] - prm["v_ref"], prm)
        if self.time_variable:
            # int g dt = int g s dtau, trapezoidal rule on the nodes (s lives there)
            a = jnp.asarray(self.node_weights)
            kn = self._b0.evaluate(u["K"])
            per = jax.vmap(lambda k, s: self._node_terms(k, s, prm))(kn, u["s"])
            terms.update({k: jnp.sum(a * v) for k, v in per.items()})
        return terms

    def objective(self, x: Array, prm: dict[str, Any]) -> Array:
        t = self.objective_terms(x, prm)
        return sum(t.values())

    def c_eq(self, x: Array, prm: dict[str, Any]) -> Array:
        u = self.unpack(x)
        nodes = self.node_states(u)
        ce, _ = self._collision(nodes, u, prm)
        return jnp.concatenate([self._kinematics(nodes).reshape(-1), ce.reshape(-1)])

    def c_in(self, x: Array, prm: dict[str, Any]) -> Array:
        u = self.unpack(x)
        nodes = self.node_states(u)
        _, ci = self._collision(nodes, u, prm)
        parts = [ci.reshape(-1)]
        if self.time_variable:
            parts.append(self._control_bounds(nodes, u["s"]).reshape(-1))
        return jnp.concatenate(parts)

    # ------------------------------------------------------------------ sparsity
    def _node_deps(self, basis, i: int, blocks: tuple[str, ...]) -> list[np.ndarray]:
        """Variable indices that spline values at sample ``i`` depend on."""
        lay = self.layout
        ctrl = basis.indices[i]
        inner = ctrl[(ctrl >= 1) & (ctrl <= self.n_ctrl - 2)] - 1
        out = []
        for b in blocks:
            if b == "kappa" and not lay.bendable:
                continue
            out.append(lay.index(b)[inner].reshape(-1))
        return out

    def _row_deps(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Dependency index sets of every equality and inequality row."""
        lay = self.layout
        N, M = self.n_nodes, self.n_obs
        eq_rows: list[np.ndarray] = []
        in_rows: list[np.ndarray] = []
        for i in range(N):
            d = np.concatenate(self._node_deps(self._b1, i, ("pos", "quat")))
            d0 = np.concatenate(self._node_deps(self._b0, i, ("quat",)))
            dep = np.unique(np.concatenate([d, d0]))
            eq_rows += [dep, dep]
        col_eq: list[np.ndarray] = []
        col_in: list[np.ndarray] = []
        for i in range(N):
            base = np.concatenate(
                self._node_deps(self._b0, i, ("pos", "quat", "kappa")) + [np.zeros(0, int)]
            )
            for j in range(M):
                aux = [lay.index("v")[i, j]]
                if lay.has_lambda:
                    aux.append(np.atleast_1d(lay.index("lam")[i, j]))
                dep = np.unique(np.concatenate([base] + aux))
                col_eq += [dep] * 4
                dep_in = np.unique(np.concatenate([base, lay.index("v")[i, j]]))
                col_in += [dep_in] * self.n_col_ineq
        # order must match c_eq / c_in: kinematics (N, 2) then collision (N, M, 4)
        eq_rows = eq_rows + col_eq
        in_rows = col_in
        if self.time_variable:
            for i in range(N):
                d = np.concatenate(self._node_deps(self._b1, i, ("pos", "quat")))
                d0 = np.concatenate(self._node_deps(self._b0, i, ("quat",)))
                dep = np.unique(np.concatenate([d, d0, lay.index("s")[i : i + 1]]))
                in_rows += [dep] * 8
        return eq_rows, in_rows

    def row_nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Node index of every equality row, inequality row and variable (-1: splines).

        Rows of one node come in the same order for every transcription of a scenario,
        so multipliers can be carried over when nodes are inserted.
        """
        N, M = self.n_nodes, self.n_obs
        nodes = np.arange(N)
        eq = np.concatenate([np.repeat(nodes, 2), np.repeat(nodes, 4 * M)])
        parts = [np.repeat(nodes, self.n_col_ineq * M)]
        if self.time_variable:
            parts.append(np.repeat(nodes, 8))
        ineq = np.concatenate(parts)
        var = np.full(self.layout.n, -1)
        for name in ("s", "v", "lam"):
            if name in self.layout.slices:
                idx = self.layout.index(name)
                var[idx.reshape(N, -1)] = nodes[:, None]
        return eq, ineq, var

    @staticmethod
    def _pattern(rows: list[np.ndarray], n: int) -> sp.csc_matrix:
        if not rows:
            return sp.csc_matrix((0, n), dtype=bool)
        r = np.concatenate([np.full(d.size, i) for i, d in enumerate(rows)])
        c = np.concatenate(rows)
        return sp.csc_matrix(
            (np.ones(r.size, dtype=bool), (r, c)), shape=(len(rows), n), dtype=bool
        )

    def jacobian_patterns(self) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """Structural patterns of the equality and inequality Jacobians (CSC, bool)."""
        eq_rows, in_rows = self._row_deps()
        n = self.layout.n
        return self._pattern(eq_rows, n), self._pattern(in_rows, n)

    def hessian_pattern(self) -> sp.csc_matrix:
        """Structural pattern of the Lagrangian Hessian (CSC, bool, symmetric)."""
        lay = self.layout
        n = lay.n
        eq_rows, in_rows = self._row_deps()
        groups = []
        seen = set()
        for d in eq_rows + in_rows:
            key = d.tobytes()
            if key not in seen:
                seen.add(key)
                groups.append(d)
        # objective: each quadrature sample couples its local control points
        for i in range(self.tau_quad.size):
            d = [
                *self._node_deps(self._q1, i, ("pos", "quat")),
                *self._node_deps(self._q0, i, ("quat", "kappa")),
            ]
            groups.append(np.unique(np.concatenate(d)))
        if self.time_variable and lay.bendable:
            # the curvature term couples s_i with the curvature control points at node i
            for i in range(self.n_nodes):
                d = self._node_deps(self._b0, i, ("kappa",)) + [lay.index("s")[i : i + 1]]
                groups.append(np.unique(np.concatenate(d)))
        r = np.concatenate([np.repeat(g, g.size) for g in groups])
        c = np.concatenate([np.tile(g, g.size) for g in groups])
        m = sp.csc_matrix((np.ones(r.size, dtype=bool), (r, c)), shape=(n, n), dtype=bool)
        m = (m + sp.identity(n, dtype=bool, format="csc")).astype(bool)
        return sp.csc_matrix(m)

    # ------------------------------------------------------------------ NLP
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lay = self.layout
        sl = lay.slices
        lb = np.full(lay.n, -np.inf)
        ub = np.full(lay.n, np.inf)
        if lay.bendable:
            assert self.kappa_bound is not None
            lb[sl["kappa"]], ub[sl["kappa"]] = self.kappa_bound
        if lay.time_variable:
            lb[sl["s"]] = 1e-6
        if lay.has_lambda:
            lb[sl["lam"]] = 0.0
        return lb, ub

    def _local_coords(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``(index, weight)`` (K, d, r) of the local coordinates of each term family
        (see :class:`~lpjax.solvers.nlp.LocalHessian`): ``pair`` (node-major),
        ``quad`` (quadrature samples), ``node`` (nodes; the cost's curvature last)."""
        lay = self.layout
        N, M = self.n_nodes, self.n_obs
        r = self.degree + 1

        def spline_rows(basis, block: str) -> tuple[np.ndarray, np.ndarray]:
            ctrl, wts = basis.indices, basis.weights  # (K, r)
            inner = (ctrl >= 1) & (ctrl <= self.n_ctrl - 2)  # end points are fixed
            safe = np.clip(ctrl - 1, 0, lay.n_int - 1)
            ix = lay.index(block).reshape(lay.n_int, -1)[safe]  # (K, r, c)
            ix = np.where(inner[:, :, None], ix, -1).transpose(0, 2, 1)  # (K, c, r)
            w = np.where(inner, wts, 0.0)[:, None, :]
            return ix, np.broadcast_to(w, ix.shape)

        def aux_rows(ix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # ix (K, c): coefficient 1 on one variable per coordinate, padded to r
            out = np.full(ix.shape + (r,), -1, dtype=np.int64)
            out[..., 0] = ix
            w = np.zeros(ix.shape + (r,))
            w[..., 0] = 1.0
            return out, w

        def family(parts):
            return (
                np.concatenate([a for a, _ in parts], axis=1),
                np.concatenate([b for _, b in parts], axis=1),
            )

        node0 = [spline_rows(self._b0, "pos"), spline_rows(self._b0, "quat")]
        if self.bendable:
            node0.append(spline_rows(self._b0, "kappa"))
        pi, pw = [], []
        for j in range(M):
            parts = node0 + [aux_rows(lay.index("v")[:, j])]
            if lay.has_lambda:
                parts.append(aux_rows(lay.index("lam")[:, j : j + 1]))
            a, b = family(parts)
            pi.append(a)
            pw.append(b)
        d_pair = pi[0].shape[1]
        quad = [
            spline_rows(self._q1, "pos"),
            spline_rows(self._q0, "quat"),
            spline_rows(self._q1, "quat"),
        ]
        if self.bendable:
            quad.append(spline_rows(self._q1, "kappa"))
        node = [
            spline_rows(self._b0, "quat"),
            spline_rows(self._b1, "pos"),
            spline_rows(self._b1, "quat"),
        ]
        if self.time_variable:
            node.append(aux_rows(lay.index("s")[:, None]))
            if self.bendable:
                node.append(spline_rows(self._b0, "kappa"))
        return {
            "pair": (
                np.stack(pi, axis=1).reshape(N * M, d_pair, r),
                np.stack(pw, axis=1).reshape(N * M, d_pair, r),
            ),
            "quad": family(quad),
            "node": family(node),
        }

    def _local_states(self, x: Array, prm: dict[str, Any]) -> dict[str, Any]:
        """The local coordinates of every term (the layout of :meth:`_local_coords`)
        and the per-pair parameters, from ``x``."""
        u = self.unpack(x)
        nodes = self.node_states(u)
        N, M = self.n_nodes, self.n_obs
        node = [nodes["pos"], nodes["q"]]
        if self.bendable:
            node.append(nodes["kappa"][:, None])
        pair = []
        for j in range(M):
            zc = node + [u["v"][:, j]]
            if u["lam"] is not None:
                zc.append(u["lam"][:, j, None])
            pair.append(jnp.concatenate(zc, axis=1))
        zq = [self._q1.evaluate(u["P"]), self._q0.evaluate(u["Q"]), self._q1.evaluate(u["Q"])]
        if self.bendable:
            zq.append(self._q1.evaluate(u["K"])[:, None])
        zn = [nodes["q"], nodes["dpos"], nodes["dq"]]
        if self.time_variable:
            zn.append(u["s"][:, None])
            if self.bendable:
                zn.append(nodes["kappa"][:, None])
        f64 = functools.partial(jnp.asarray, dtype=jnp.float64)
        return {
            "pair": pair,  # M arrays (N, d)
            "quad": jnp.concatenate(zq, axis=1),
            "node": jnp.concatenate(zn, axis=1),
            "pair_args": (
                self._active(prm),
                f64(prm["margin"]).reshape(N, M),
                f64(prm["v_ref"]).reshape(N, M, 3),
                f64(prm["lam_ref"]).reshape(N, M),
            ),
        }

    def _pair_fn(self, j: int, prm: dict[str, Any]):
        """Rows of pair ``(., j)`` as a function of its local coordinates ``z``."""
        obs, opose = self.obstacle(j, jnp.asarray(prm["p_obs"])[j])
        p_r = jnp.asarray(prm["p_robot"], dtype=jnp.float64)
        nk = 8 if self.bendable else 7  # node coordinates before the auxiliaries

        def rows(z, a, margin, vr, lr):
            kappa = z[7] if self.bendable else jnp.zeros(())
            lam = z[nk + 3] if self.layout.has_lambda else jnp.zeros(())
            q = quat_normalize(z[3:7])
            v = z[nk : nk + 3]
            return self._pair_rows(z[:3], q, kappa, v, lam, a, margin, vr, lr, obs, opose, p_r)

        return rows, nk

    def _node_rows(self, z: Array) -> Array:
        """Kinematic rows (2) and control bounds (8, with a free time scale) of one node,
        from its local coordinates (q, p', q'[, s])."""
        st = {"q": z[None, :4], "dpos": z[None, 4:7], "dq": z[None, 7:11]}
        out = [self._kinematics(st)[0]]
        if self.time_variable:
            out.append(self._control_bounds(st, z[11:12])[0])
        return jnp.concatenate(out)

    def _local_hessian(self, coords: dict[str, tuple[np.ndarray, np.ndarray]]) -> LocalHessian:
        r"""The Lagrangian as a sum of local terms (:class:`~lpjax.solvers.nlp.LocalHessian`).

        Every term depends on ``x`` only through a few B-spline values at one sample
        (fixed weights on ``degree + 1`` control points) and that sample's
        auxiliaries, so its Hessian is :math:`A^\top \nabla^2_z \ell\, A` with a small
        dense :math:`\nabla^2_z \ell`. Three families:

        * one term per (node, obstacle) pair: the collision residuals times their
          multipliers, and the proximal term; ``z`` = (position, quaternion[,
          curvature]) at the node and the pair's ``v``[, ``lambda``] (11 or 12
          coordinates). The pinned auxiliaries of switched-off pairs are linear.
        * one per quadrature sample: the integrands of the cost; ``z`` = (p', q, q'[,
          kappa']).
        * one per node: the kinematic rows, the control bounds and the time and
          curvature cost; ``z`` = (q, p', q'[, s][, kappa]).
        """
        N, M = self.n_nodes, self.n_obs
        k_in = self.n_col_ineq
        d_pair = coords["pair"][0].shape[1]
        wq = jnp.asarray(self.w_quad)
        wn = jnp.asarray(self.node_weights)

        def blocks(x, ye, yi, sigma, prm):
            st = self._local_states(x, prm)
            act, margin, v_ref, lam_ref = st["pair_args"]
            ye_c = ye[2 * N :].reshape(N, M, 4)
            yi_c = yi[: N * M * k_in].reshape(N, M, k_in)
            out = []
            for j in range(M):
                rows, nk = self._pair_fn(j, prm)

                def lag(z, ye4, yik, a, mg, vr, lr, rows=rows, nk=nk):
                    e, i = rows(z, a, mg, vr, lr)
                    prox = sigma * self._proximal(z[nk : nk + 3] - vr, prm)
                    return prox - jnp.dot(ye4, e) - jnp.dot(yik, i)

                args = (act[:, j], margin[:, j], v_ref[:, j], lam_ref[:, j])
                out.append(
                    jax.vmap(_small_hessian(lag))(st["pair"][j], ye_c[:, j], yi_c[:, j], *args)
                )
            h_pair = jnp.stack(out, axis=1).reshape(N * M, d_pair, d_pair)

            def quad_l(z, w):
                dk = z[11] if self.bendable else jnp.zeros(())
                t = self._quad_terms(z[:3], z[3:7], z[7:11], dk, prm)
                return sigma * w * sum(t.values())

            h_quad = jax.vmap(_small_hessian(quad_l))(st["quad"], wq)
            m_node = 10 if self.time_variable else 2
            y_node = jnp.concatenate(
                [ye[: 2 * N].reshape(N, 2)]
                + ([yi[N * M * k_in :].reshape(N, 8)] if self.time_variable else []),
                axis=1,
            )

            def node_l(z, y, a):
                val = -jnp.dot(y, self._node_rows(z[:12]))
                if self.time_variable:
                    kap = z[12] if self.bendable else jnp.zeros(())
                    val = val + sigma * a * sum(self._node_terms(kap, z[11], prm).values())
                return val

            assert y_node.shape == (N, m_node)
            h_node = jax.vmap(_small_hessian(node_l))(st["node"], y_node, wn)
            return h_pair, h_quad, h_node

        return LocalHessian(
            blocks=blocks,
            index=tuple(coords[k][0] for k in ("pair", "quad", "node")),
            weight=tuple(coords[k][1] for k in ("pair", "quad", "node")),
        )

    def _local_constraints(
        self, coords: dict[str, tuple[np.ndarray, np.ndarray]]
    ) -> LocalConstraints:
        """The constraint rows by (node, obstacle) pair and by node, each a function of
        the local coordinates of :meth:`_local_coords` (the node family without the
        curvature, which no row uses): Jacobians from small forward-mode blocks
        (:class:`~lpjax.solvers.nlp.LocalConstraints`)."""
        lay = self.layout
        N, M = self.n_nodes, self.n_obs
        k_in = self.n_col_ineq
        m_eq = 2 * N + 4 * N * M
        pair_i, pair_w = coords["pair"]
        d_pair = pair_i.shape[1]
        d_node = 12 if self.time_variable else 11
        node_i, node_w = (c[:, :d_node] for c in coords["node"])
        pair_k = np.arange(N * M)
        pair_rows = np.concatenate(
            [
                2 * N + 4 * pair_k[:, None] + np.arange(4)[None],
                m_eq + k_in * pair_k[:, None] + np.arange(k_in)[None],
            ],
            axis=1,
        )
        node_k = np.arange(N)
        node_rows = [2 * node_k[:, None] + np.arange(2)[None]]
        if self.time_variable:
            node_rows.append(m_eq + N * M * k_in + 8 * node_k[:, None] + np.arange(8)[None])
        node_rows = np.concatenate(node_rows, axis=1)
        # which local coordinates each row depends on (the rest are structural zeros)
        pair_dep = np.ones((4 + k_in, d_pair), dtype=bool)
        if lay.has_lambda:
            pair_dep[4:, -1] = False  # the inequalities do not involve lambda
        node_dep = np.ones((node_rows.shape[1], d_node), dtype=bool)
        node_dep[:2, 7:] = False  # kinematics: q and p' only

        def blocks(x, prm):
            st = self._local_states(x, prm)
            act, margin, v_ref, lam_ref = st["pair_args"]
            vals, jacs = [], []
            for j in range(M):
                rows, _ = self._pair_fn(j, prm)

                def flat(z, a, mg, vr, lr, rows=rows):
                    e, i = rows(z, a, mg, vr, lr)
                    c = jnp.concatenate([e, i])
                    return c, c

                args = (act[:, j], margin[:, j], v_ref[:, j], lam_ref[:, j])
                jac, val = jax.vmap(jax.jacfwd(flat, has_aux=True))(st["pair"][j], *args)
                vals.append(val)
                jacs.append(jac)
            v_pair = jnp.stack(vals, axis=1).reshape(N * M, -1)
            j_pair = jnp.stack(jacs, axis=1).reshape(N * M, 4 + k_in, d_pair)

            def node_flat(z):
                c = self._node_rows(z)
                return c, c

            j_node, v_node = jax.vmap(jax.jacfwd(node_flat, has_aux=True))(st["node"][:, :d_node])
            return (v_pair, j_pair), (v_node, j_node)

        return LocalConstraints(
            blocks=blocks,
            index=(pair_i, node_i),
            weight=(pair_w, node_w),
            rows=(pair_rows, node_rows),
            structure=(pair_dep, node_dep),
        )

    def _build_nlp(self) -> NLP:
        je, ji = self.jacobian_patterns()
        lb, ub = self.bounds()
        coords = self._local_coords()  # shared by the local Hessian and Jacobians
        return NLP(
            f=self.objective,
            n=self.layout.n,
            c_eq=self.c_eq,
            c_in=self.c_in,
            lb=lb,
            ub=ub,
            jac_sparsity_eq=je,
            jac_sparsity_in=ji,
            hess_sparsity=self.hessian_pattern(),
            local_hessian=self._local_hessian(coords),
            local_constraints=self._local_constraints(coords),
            name=f"{self.scenario.name}[N={self.n_nodes},n_c={self.n_ctrl},{self.form}]",
        )

    # ------------------------------------------------------------------ initial guess
    def straight_line(self) -> SplineGuess:
        """Position linear, quaternion slerp, curvature linear (at the Greville points)."""
        g = self.spline.greville()
        P = self.p_start[None] + g[:, None] * (self.p_goal - self.p_start)[None]
        Q = slerp(self.q_start, self.q_goal, g)
        if Q[0] @ self.q_start < 0:
            Q = -Q
        Q[0], Q[-1] = self.q_start, self.q_goal
        K = self.k_start + g * (self.k_goal - self.k_start)
        return SplineGuess(P, Q, K)

    def sample(self, guess: SplineGuess, tau: Any) -> dict[str, np.ndarray]:
        """Position, normalised quaternion, curvature and tau-rates at samples ``tau``.

        One compiled call (:func:`_sample_kernel`); the samples are padded to a multiple
        of :data:`SAMPLE_BLOCK` so that every length up to the next multiple shares it
        (called eagerly op by op this would compile some 40 small programs for every
        new number of samples).
        """
        tau = np.asarray(tau, dtype=np.float64).reshape(-1)
        k = tau.size
        if k == 0:
            raise ValueError("tau: expected at least one sample time, got none")
        for name, a, tail in (
            ("position", guess.position, (3,)),
            ("quaternion", guess.quaternion, (4,)),
            ("curvature", guess.curvature, ()),
        ):
            if np.shape(a) != (self.n_ctrl,) + tail:  # a gather would clamp, not fail
                raise ValueError(
                    f"guess.{name}: expected shape {(self.n_ctrl,) + tail} (one row per "
                    f"control point), got {np.shape(a)}"
                )
        padded = np.concatenate([tau, np.full(-k % SAMPLE_BLOCK, tau[-1])])
        b0 = self.spline.basis(padded, 0)
        b1 = self.spline.basis(padded, 1)
        out = _sample_kernel(
            jnp.asarray(b0.indices),
            jnp.asarray(b0.weights),
            jnp.asarray(b1.indices),
            jnp.asarray(b1.weights),
            jnp.asarray(guess.position, dtype=jnp.float64),
            jnp.asarray(guess.quaternion, dtype=jnp.float64),
            jnp.asarray(guess.curvature, dtype=jnp.float64),
            jnp.asarray(self.axes),
        )
        res = {key: np.asarray(val)[:k] for key, val in out.items()}
        res["tau"] = np.asarray(b0.tau)[:k]
        return res

    def required_time_scale(self, samples: dict[str, np.ndarray]) -> np.ndarray:
        """Smallest dt/dtau at each sample for which u and omega obey their bounds.

        ``max(u_tau / u_max, -u_tau / -u_min, omega_tau,k / omega_max, ...)``, (K,).
        """
        umin, umax = self.speed_bounds
        wmin, wmax = self.omega_bounds
        u = samples["u_tau"]
        w = samples["omega_tau"]
        req = [np.maximum(u / umax, u / umin), np.max(np.maximum(w / wmax, w / wmin), axis=1)]
        return np.maximum(np.maximum(req[0], req[1]), 0.0)

    def time_map(
        self, samples: dict[str, np.ndarray], s_nodes: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Time scale s(tau) = dt/dtau and time t(tau) at the samples.

        Without ``s_nodes`` (the cost does not depend on time) this is the time-optimal
        reparametrisation of the geometric path under the rate bounds: s is the
        pointwise requirement :meth:`required_time_scale` and
        T_f = int_0^1 s dtau. With ``s_nodes`` (the NLP's time scales) s is
        the larger of their linear interpolation and the requirement, so the bounds
        hold at every sample. t is the trapezoidal integral of s.
        """
        tau = samples["tau"]
        s = self.required_time_scale(samples)
        if s_nodes is not None:
            s = np.maximum(s, np.interp(tau, self.tau, np.asarray(s_nodes, dtype=np.float64)))
        # a path that stands still in both position and orientation: any time works
        s = np.maximum(s, 1e-9 * max(float(np.max(s, initial=0.0)), 1e-9))
        t = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]) * np.diff(tau))])
        return s, t


def _small_hessian(f):
    """Hessian of a function of a few (<= 13) coordinates, forward over forward.

    For so few coordinates ``jacfwd(jacfwd)`` compiles faster than ``jax.hessian``
    (forward over reverse) and runs as fast: the NLP's Hessian program took 5.5 s
    instead of 7.2 s to compile for paper-rigid and 12.5 s instead of 18.8 s for
    paper-bendable (2026-12-15, this 2-core machine).
    """
    return jax.jacfwd(jax.jacfwd(f))


#: Sample counts are padded to a multiple of this in :meth:`Transcription.sample`.
SAMPLE_BLOCK = 128


@jax.jit
def _sample_kernel(
    i0: Any, w0: Any, i1: Any, w1: Any, P: Any, Q: Any, K: Any, axes: Any
) -> dict[str, Any]:
    """:meth:`Transcription.sample` for banded bases ``(indices, weights)`` of values
    (``i0, w0``) and first derivatives (``i1, w1``); ``axes`` = (e0, e1, e2) rows."""

    pos, dpos = banded_evaluate(i0, w0, P), banded_evaluate(i1, w1, P)
    q, dq = banded_evaluate(i0, w0, Q), banded_evaluate(i1, w1, Q)
    vb = jax.vmap(body_velocity)(q, dpos)
    return {
        "position": pos,
        "dposition": dpos,
        "quaternion": quat_normalize(q),
        "quat_norm": jnp.linalg.norm(q, axis=-1),
        "curvature": banded_evaluate(i0, w0, K),
        "u_tau": vb @ axes[0],
        "lateral_tau": vb @ axes[1:].T,
        "omega_tau": jax.vmap(body_rates)(q, dq),
    }
