r"""Shortest collision-free SE(3) paths for rigid and bendable cuboids: ``lpjax.plan``.

The pipeline (the paper's section VII done as a library, DESIGN.md item 9):

1. **Transcription** (:class:`lpjax.trajectory.transcription.Transcription`): clamped
   cubic B-splines for position, quaternion (normalised inside the formulas) and, for
   a bendable robot, curvature; the kinematics reduced to zero lateral velocity at
   the collocation nodes; per node and obstacle an auxiliary closest point and
   multiplier with the safety constraints of :mod:`lpjax.collision.constraints`;
   cost = path length (+ 0.1 int |kappa| dt) + small regularisers that make the
   problem well posed (rotation and translation effort in tau, bending rate).
   Sparse Jacobian and Hessian patterns from the B-spline support.
2. **Initial guess** (:mod:`lpjax.trajectory.initial`): the straight line and detours
   around each obstacle it hits (or the user's guess), relaxed by an optax penalty
   phase on the control points, with shortcuts that take out a winding around an
   obstacle; closest points and multipliers from :func:`lpjax.collision.clearance`.
3. **Continuation in p** (``PlannerSpec.p_schedule``, ratios <= 1.5, inserted where
   needed): each stage is solved by the SQP of :mod:`lpjax.solvers.sqp` (or IPOPT,
   ``solver="ipopt"``) warm-started with the previous stage's point and multipliers,
   with the filter line search and, for a stage it does not solve, the l1 merit line
   search as a fallback (:data:`STAGE_GLOBALIZATION`, :meth:`Planner.run_stage`).
   ``p`` is a traced parameter: one compilation for all stages.

   Every stage adds the proximal term ``proximal_weight / N * sum |v - v_ref|^2`` on
   the closest points, centred at the stage's starting point. On flat-on-flat contacts
   (the Lp bodies' faces are flat to high order at their centres, for every p > 2) the
   closest point is determined only to high order: the reduced Hessian has eigenvalues
   of 1e-6 in those directions, which the SQP's convexification turns into tiny steps.
   The term removes that flatness; it does not touch the safety constraints (they hold
   exactly at every solution), only the optimality of the path, by about 1e-3
   relative (measured: the benchmark compares with the unregularised optimum).
   It can also leave a stage without a KKT point: where the closest-point equations
   determine ``v`` uniquely but with a singular Jacobian (two flat face centres facing
   each other, or a far obstacle), the term's gradient ``v - v_ref`` cannot be
   balanced by any multiplier. The SQP then stalls (status ``stalled``: the primal
   point converged, the dual residual sits on those ``v`` components), or creeps
   (linear convergence while ``v`` slides along a flat face against the term's pull).
   A solve that ends stalled, after :data:`RESOLVE_ITERATIONS` iterations or in a
   line-search failure is therefore solved again from its best iterate with the term
   re-centred there, where its gradient vanishes (a proximal-point step), at most
   :data:`MAX_RESOLVES` times per stage (the last solve gets the rest of
   ``planner.max_iterations``).

   Pairs far from contact are switched off (:meth:`Planner.prepare_stage`): their
   closest-point equations are often the degenerate ones, and they constrain the
   path's orientation without protecting anything. Pairs that come close during a
   solve are switched on again and the stage re-solved (:meth:`Planner.wake_pairs`),
   from that solve's start when the path ran into them.
4. **Safety between the nodes**: :func:`lpjax.collision.clearance.clearance` at
   ``dense_samples`` points in every interval between nodes. Where a sample is unsafe
   (clearance < 1, or its Newton solve did not converge twice) the planner inserts a
   node at the worst sample when the deficit exceeds :data:`INSERT_DEFICIT` (a fast
   turn or bend between two nodes; the NLP is rebuilt and recompiled, the path, closest
   points and multipliers are carried over), and otherwise raises the margins of the two
   neighbouring nodes by 1.5x the deficit (the dip of a path sliding along a face).
   Then the last stage is solved again. ``status == "solved"`` only if the last solve
   met the KKT tolerance *and* the dense check passed.

Time: for the rigid experiment nothing in the cost depends on time, and the reported
trajectory follows the time-optimal reparametrisation of the planned path under the
speed and rate bounds (so ``final_time`` is the least time in which this path can be
driven); for the bendable one the node time scales are NLP unknowns
(:mod:`lpjax.trajectory.transcription`, "Final time").

Status strings: ``solved``, ``max_iterations``, ``infeasible``, ``qp_failure``,
``non_finite``, ``time_limit``, ``unsafe`` (converged, but the dense check failed after
all refinements), ``line_search_failure``, ``stalled`` (the SQP stopped making progress,
also after re-centring), ``solver_failure``.

``infeasible`` has two sources. Before anything is solved, :mod:`lpjax.reachability`
tries to prove that the goal is sealed off from the start (the robot's inscribed ball
cannot pass between the obstacles' inscribed boxes on a voxel grid); when it succeeds
the plan ends at once with the proof as message, iterations 0, the straight-line
guess as the (unsafe) trajectory and NaN KKT residual and violation (no NLP was
solved). Otherwise a solver may end in local infeasibility (a stationary point of the
constraint violation), which is not a proof.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import _config  # noqa: F401  (x64)
from ._pytree import build
from .collision.bounds import clearance_lower_bound
from .collision.clearance import clearance
from .io import atomic_savez, atomic_write_json, json_safe
from .reachability import Reachability, corridor_path, reachability
from .scenarios.model import Scenario
from .se3 import Pose
from .solvers.nlp import CompiledNLP, SolveResult, Status, compile_nlp
from .trajectory.initial import (
    PenaltyOptions,
    closest_points,
    corridor_candidate,
    detour_candidates,
    penalty_phase,
)
from .trajectory.transcription import SplineGuess, Transcription

__all__ = [
    "CollocationData",
    "PlanResult",
    "Planner",
    "Trajectory",
    "continuation_schedule",
    "plan",
]

#: Largest ratio between consecutive exponents of the continuation (DESIGN.md item 9).
MAX_P_RATIO = 1.5

#: Clearance configurations already compiled in this process (see
#: :meth:`Planner._timed_clearance`).
_CLEARANCE_COMPILED: set[tuple[Any, ...]] = set()

#: Newton iterations of the clearance solver's second try on unconverged samples.
RETRY_ITERATIONS = 40

#: Clearance requests along the path are padded to a multiple of this many samples,
#: and to at least the dense check's count (:meth:`Planner._clearance_size`).
CLEARANCE_BLOCK = 512

#: Dense-check deficit (1 - clearance) above which a node is inserted instead of
#: raising margins (see :meth:`Planner.refine`).
INSERT_DEFICIT = 0.01
#: A node's clearance this far below the value at its tracked closest point means
#: the NLP follows another (local) minimum than the global one (:meth:`Planner.refine`).
BRANCH_TOLERANCE = 1e-4

_STATUS = {
    Status.SOLVED: "solved",
    Status.MAX_ITERATIONS: "max_iterations",
    Status.INFEASIBLE: "infeasible",
    Status.QP_FAILURE: "qp_failure",
    Status.NON_FINITE: "non_finite",
    Status.TIME_LIMIT: "time_limit",
    Status.LINE_SEARCH_FAILURE: "line_search_failure",
    Status.STALLED: "stalled",
    Status.SOLVER_FAILURE: "solver_failure",
}

#: Re-solves allowed per stage (proximal term re-centred, or pairs switched back on;
#: see :func:`plan`).
MAX_RESOLVES = 3

#: Line search of the stage solves: the filter (IPOPT's), with the l1 merit line
#: search as the fallback for a stage the filter does not solve (:meth:`Planner.run_stage`).
#: Measured 2026-12-14 from the same starts: paper-rigid 59 SQP iterations over the
#: ladder instead of 140, paper-bendable 73 instead of 107; perturbed starts in the
#: module docstring.
STAGE_GLOBALIZATION = "filter"

#: SQP iterations of one solve before the proximal term is re-centred (a solve that
#: has not converged by then creeps: see :func:`plan`); ``planner.max_iterations``
#: bounds the stage's iterations over all its solves.
RESOLVE_ITERATIONS = 150

#: A collision pair (node, obstacle) is in the NLP only while the clearance of some
#: dense sample between the node's neighbours is below this; the others are
#: switched off (see :meth:`Planner.prepare_stage`).
ACTIVE_CLEARANCE = 1.5

#: After a solve, a switched-off pair whose clearance fell below this is switched on
#: again and the stage re-solved.
WAKE_CLEARANCE = 1.25

# Failures after which a stage is re-solved with the proximal term re-centred.
_RECENTRE = (
    Status.STALLED,
    Status.MAX_ITERATIONS,
    Status.LINE_SEARCH_FAILURE,
    Status.SOLVER_FAILURE,
)


# ----------------------------------------------------------------------------- results
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """The planned path sampled densely (K >= 10 x the collocation nodes).

    Attributes:
        t: time (K,), from 0 to ``final_time``.
        position: centre position (K, 3), world frame.
        quaternion: orientation (K, 4), unit, wxyz.
        curvature: kappa (K,) (zeros for a rigid robot).
        speed: u (K,) along e0 (eqn kinematicsSE3).
        omega: body angular velocity (K, 3) (eqn kinematicsSE32).
        lateral: body-frame velocity across e0 (K, 2) (zero at the nodes; between them
            the transcription error of the kinematics).
    """

    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    curvature: np.ndarray
    speed: np.ndarray
    omega: np.ndarray
    lateral: np.ndarray


@dataclasses.dataclass(frozen=True)
class CollocationData:
    """Per collocation node and obstacle, the collision data at the solution.

    Attributes:
        t: node times (N,).
        closest_points: auxiliary closest points (N, M, 3), robot frame.
        multipliers: lambda of the multiplier form (N, M) (for the projection form,
            recovered from the stationarity equation).
        clearance: :func:`lpjax.collision.clearance.clearance` value (N, M) (> 1 safe).
        normals_robot: grad F at the closest point (N, M, 3), world frame.
        normals_obstacle: grad N_o at the closest point (N, M, 3), world frame.
        margins: safety margins used at the nodes (N, M).
    """

    t: np.ndarray
    closest_points: np.ndarray
    multipliers: np.ndarray
    clearance: np.ndarray
    normals_robot: np.ndarray
    normals_obstacle: np.ndarray
    margins: np.ndarray


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """Result of :func:`plan`.

    Attributes:
        status: ``"solved"`` or a failure string (module docstring).
        message: human-readable explanation.
        cost: NLP objective at the returned point (smoothed terms and regulariser
            included: the value both solvers minimise).
        path_length: pure path length of the centre, int |p_dot| dt (dense quadrature).
        paper_cost: path length + curvature_weight * int |kappa| dt (the paper's cost,
            unsmoothed, no regulariser).
        rotation_cost: the rotation regulariser rotation_weight * int |omega_tau|^2 dtau.
        regulariser_cost: all regularisers together (rotation, translation, bending rate,
            quaternion gauge, proximal): ``cost`` minus the smoothed paper terms.
        final_time: T_f (honours the speed and rate bounds on the dense samples).
        iterations: NLP iterations over all stages and refinements.
        kkt_residual: KKT error of the last solve (max of scaled residuals); NaN when
            no NLP was solved (goal proven unreachable).
        max_violation: constraint violation of the last solve; NaN likewise.
        solve_seconds: wall time of the whole plan except compilation.
        compile_seconds: time spent compiling (NLP derivatives, penalty phase, and the
            first call of each clearance configuration in this process).
        dense_min_clearance: smallest clearance over the dense samples (> 1: safe for
            the Lp models used).
        shape_models: ``{name: description}`` of every body model, with the p used.
        scenario: the :class:`~lpjax.scenarios.model.Scenario`.
        trajectory: :class:`Trajectory`.
        collocation: :class:`CollocationData`.
        history: per-iteration dicts (``iter, stage, stage_p, objective, inf_pr, inf_du,
            step, alpha, qp_status, time``).
        formulation: a one-line description of the transcription.
        notes: remarks (bounds intersected, margins raised, ...).
        stages: one summary per NLP solve (``p, status, iterations, seconds,
            objective, active_pairs``; ``resolve: k`` for the k-th re-solve of a
            stage, ``refinement, nodes`` for the solves after a dense-check
            refinement).
        solver: ``"sqp"`` or ``"ipopt"``.
        controls: the spline control points of the result (a warm start for
            ``plan(..., initial_guess=result.controls)``).
    """

    status: str
    message: str
    cost: float
    path_length: float
    paper_cost: float
    rotation_cost: float
    regulariser_cost: float
    final_time: float
    iterations: int
    kkt_residual: float
    max_violation: float
    solve_seconds: float
    compile_seconds: float
    dense_min_clearance: float
    shape_models: dict[str, str]
    scenario: Scenario
    trajectory: Trajectory
    collocation: CollocationData
    history: list[dict[str, Any]]
    formulation: str
    notes: list[str]
    stages: list[dict[str, Any]]
    solver: str
    controls: SplineGuess

    @property
    def success(self) -> bool:
        return self.status == "solved"

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-safe summary (what ``result.json`` holds)."""
        d = {
            "status": self.status,
            "message": self.message,
            "scenario": self.scenario.name,
            "scenario_source": self.scenario.source,
            "solver": self.solver,
            "formulation": self.formulation,
            "cost": self.cost,
            "path_length": self.path_length,
            "paper_cost": self.paper_cost,
            "rotation_cost": self.rotation_cost,
            "regulariser_cost": self.regulariser_cost,
            "final_time": self.final_time,
            "iterations": self.iterations,
            "kkt_residual": self.kkt_residual,
            "max_violation": self.max_violation,
            "solve_seconds": self.solve_seconds,
            "compile_seconds": self.compile_seconds,
            "dense_min_clearance": self.dense_min_clearance,
            "shape_models": dict(self.shape_models),
            "notes": list(self.notes),
            "stages": self.stages,
            "history": self.history,
        }
        return json_safe(d)

    def save(self, out_dir: str | os.PathLike[str]) -> list[Path]:
        """Write ``result.json`` and ``trajectory.npz`` into ``out_dir`` atomically.

        Each file is written to a temporary file in the same folder and renamed onto
        its final name (:mod:`lpjax.io`), so an interrupted save never leaves a
        truncated file.
        """
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        tr, co = self.trajectory, self.collocation
        p1 = atomic_savez(
            d / "trajectory.npz",
            t=tr.t,
            position=tr.position,
            quaternion=tr.quaternion,
            curvature=tr.curvature,
            speed=tr.speed,
            omega=tr.omega,
            collocation_t=co.t,
            collocation_closest_points=co.closest_points,
            collocation_multipliers=co.multipliers,
            collocation_clearance=co.clearance,
            collocation_normals_robot=co.normals_robot,
            collocation_normals_obstacle=co.normals_obstacle,
        )
        p2 = atomic_write_json(d / "result.json", self.to_json_dict())
        return [p2, p1]


# ----------------------------------------------------------------------------- helpers
def continuation_schedule(
    schedule: Any, p_final: float, max_ratio: float = MAX_P_RATIO
) -> tuple[float, ...]:
    """The exponents of the continuation, ending at ``p_final``.

    Entries of ``schedule`` below ``p_final`` are kept, ``p_final`` is appended, and
    geometric steps are inserted wherever consecutive entries differ by more than
    ``max_ratio``.
    """
    if not (p_final >= 1.0 and math.isfinite(p_final)):
        raise ValueError(f"p: expected a finite exponent >= 1, got {p_final!r}")
    base = sorted({float(s) for s in schedule if float(s) < p_final * (1 - 1e-12)})
    base.append(float(p_final))
    out = [base[0]]
    for s in base[1:]:
        k = max(1, math.ceil(math.log(s / out[-1]) / math.log(max_ratio) - 1e-9))
        r = (s / out[-1]) ** (1.0 / k)
        start = out[-1]
        out += [start * r**i for i in range(1, k)] + [s]
    return tuple(out)


def _with_p(scenario: Scenario, p: float) -> Scenario:
    """Scenario with every non-exact shape's p set to ``p``."""

    def fix(shape: Any) -> Any:
        return shape if shape.exact else dataclasses.replace(shape, p=float(p))

    robot = dataclasses.replace(scenario.robot, shape=fix(scenario.robot.shape))
    obstacles = tuple(dataclasses.replace(o, shape=fix(o.shape)) for o in scenario.obstacles)
    return dataclasses.replace(scenario, robot=robot, obstacles=obstacles)


def _final_p(scenario: Scenario) -> float:
    ps = [scenario.robot.shape.p] + [o.shape.p for o in scenario.obstacles if not o.shape.exact]
    return float(max(ps))


# ----------------------------------------------------------------------------- planner
def _memo_key(guess: SplineGuess, tau: Any, p: float, iterations: int | None) -> bytes:
    """Exact key of a :meth:`Planner.clearance_at` call: a digest of its inputs' bytes."""
    h = hashlib.blake2b(digest_size=20)
    for a in (guess.position, guess.quaternion, guess.curvature, tau):
        a = np.ascontiguousarray(np.asarray(a, dtype=np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr((float(p), iterations)).encode())
    return h.digest()


def _copy_tree(d: dict[str, Any]) -> dict[str, Any]:
    """Copy of a (nested) dict of arrays: memoised results are never shared."""
    return {k: _copy_tree(v) if isinstance(v, dict) else np.copy(v) for k, v in d.items()}


class Planner:
    """The planning pipeline, step by step (:func:`plan` runs all of it).

    Args:
        scenario: the scenario.
        p: final exponent for every non-exact shape (default: the scenario's).
        collocation: number of nodes (default ``planner.collocation``); the number of
            control points is scaled with it (``control_points * collocation /
            planner.collocation``).
        control_points: override the number of control points.
        constraint_form: override ``planner.constraint_form``.

    Attributes:
        scenario: the scenario actually planned (p overridden).
        schedule: the continuation exponents.
        transcription: the :class:`Transcription`.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        p: float | None = None,
        collocation: int | None = None,
        control_points: int | None = None,
        constraint_form: str | None = None,
    ) -> None:
        if not isinstance(scenario, Scenario):
            raise ValueError(
                f"scenario: expected an lpjax Scenario (lpjax.load_scenario), got "
                f"{type(scenario).__name__}"
            )
        if p is not None:
            p = float(p)
            if not (2.0 <= p <= 1000.0):
                raise ValueError(f"p: expected 2 <= p <= 1000, got {p!r}")
            scenario = _with_p(scenario, p)
        self.scenario = scenario
        # extra lpjax.solvers.SQPOptions fields for every SQP stage solve (experiments,
        # e.g. {"globalization": "merit", "merit_memory": 16}); validated by SQPOptions
        self.sqp_options: dict[str, Any] = {}
        pl = scenario.planner
        if collocation is not None:
            if int(collocation) != collocation or collocation < 4:
                raise ValueError(f"collocation: expected an integer >= 4, got {collocation!r}")
            collocation = int(collocation)
        n_nodes = pl.collocation if collocation is None else collocation
        if control_points is None:
            ratio = pl.control_points / pl.collocation
            control_points = max(pl.degree + 2, int(round(ratio * n_nodes)))
        self.schedule = continuation_schedule(pl.p_schedule, _final_p(scenario))
        self.transcription = Transcription(
            scenario,
            collocation=n_nodes,
            control_points=control_points,
            constraint_form=constraint_form,
            p_min=self.schedule[0],
        )
        self.compiled: CompiledNLP | None = None
        self.compile_seconds = 0.0
        self.switched = 0  # node pairs moved to another branch by the last refine()
        self.clearance_seconds = 0.0
        self._clearance_memo: tuple[Transcription, bytes, dict[str, Any]] | None = None
        #: collision pairs (N, M) in the NLP (None: all); see :meth:`prepare_stage`
        self.active: np.ndarray | None = None
        self._raised_nodes: set[float] = set()  # tau of nodes whose margins refine raised

    # ------------------------------------------------------------------ description
    @property
    def formulation(self) -> str:
        tr = self.transcription
        c = self.scenario.cost
        t = (
            "node time scales dt/dtau as unknowns (the cost depends on time)"
            if tr.time_variable
            else "time map eliminated (time-optimal reparametrisation of the path)"
        )
        reg = f"rotation {c.rotation_weight:g}, translation {c.translation_weight:g}"
        if tr.bendable:
            reg += f", bending rate {c.curvature_rate_weight:g}"
        return (
            f"flat B-spline transcription: degree {tr.degree}, {tr.n_ctrl} control points "
            f"(position, quaternion{', curvature' if tr.bendable else ''}), {tr.n_nodes} "
            f"nodes, lateral-velocity kinematics, {tr.form} collision form, {t}; "
            f"regularisers {reg}, proximal {self.scenario.planner.proximal_weight:g}; "
            f"p schedule {', '.join(f'{p:g}' for p in self.schedule)}"
        )

    def shape_models(self) -> dict[str, str]:
        d = dict(self.scenario.shape_models())
        d["p_used"] = f"{self.schedule[-1]:g} (continuation {list(self.schedule)})"
        return d

    # ------------------------------------------------------------------ steps
    def compile(self, x0: np.ndarray) -> CompiledNLP:
        """Compile the NLP's derivative pipeline (once; cached on the NLP object)."""
        if self.compiled is None:
            t0 = time.perf_counter()
            prm = self.transcription.default_params(p=self.schedule[0])
            self.compiled = compile_nlp(self.transcription.nlp, prm, x0)
            self.compile_seconds += time.perf_counter() - t0
        return self.compiled

    def initial_point(
        self,
        guess: SplineGuess | None = None,
        penalty: PenaltyOptions | None = None,
        deadline: float = math.inf,
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Penalty phase + closest points: the NLP's starting point ``x0``.

        Args:
            guess: a start (default: the straight line and the detour candidates,
                and when all of those still collide after the penalty phase, the
                voxel-corridor start of :meth:`_corridor_fallback`).
            penalty: :class:`PenaltyOptions` (default from ``planner.penalty_steps``).
            deadline: ``time.perf_counter()`` value after which the penalty phase
                stops early (``info["stopped_early"]``).
        """
        tr = self.transcription
        p0 = self.schedule[0]
        if penalty is None:
            penalty = PenaltyOptions(steps=int(self.scenario.planner.penalty_steps))
        cands = detour_candidates(tr, p0) if guess is None else [guess]
        if penalty.steps > 0:
            best, info = penalty_phase(tr, cands, p0, penalty, deadline=deadline)
            if guess is None and info["min_margin"] < 1.0:
                best, info = self._corridor_fallback(best, info, p0, penalty, deadline)
        else:
            best, info = cands[0], {"candidates": len(cands), "best": 0}
        self.compile_seconds += info.get("compile_seconds", 0.0)
        cl = self.clearance_at(best, self.dense_tau(), p0)
        nodes = self.node_index()
        info["min_node_clearance"] = float(np.min(cl["value"][nodes]))
        info["min_dense_clearance"] = float(np.min(cl["value"]))
        V, L = closest_points(
            tr, best, p0, {"point": cl["point"][nodes], "multiplier": cl["multiplier"][nodes]}
        )
        # node time scales: the rate requirement of the guess (10% slack)
        s0 = 1.1 * tr.required_time_scale(tr.sample(best, tr.tau)) + 1e-3
        x0 = tr.pack(best, V, L if tr.layout.has_lambda else None, s=s0)
        return x0, info

    def _corridor_fallback(
        self,
        best: SplineGuess,
        info: dict[str, Any],
        p0: float,
        penalty: PenaltyOptions,
        deadline: float,
    ) -> tuple[SplineGuess, dict[str, Any]]:
        """When every detour candidate still collides after the penalty phase: a start
        along a voxel path around the obstacles (:func:`lpjax.reachability.corridor_path`,
        :func:`~lpjax.trajectory.initial.corridor_candidate`), relaxed the same way; it
        replaces the winner if its smallest surface-sample margin is larger."""
        path = corridor_path(self.scenario, p=p0)
        if path is None:
            info["corridor"] = "no voxel path"
            return best, info
        cand = corridor_candidate(self.transcription, path)
        best2, info2 = penalty_phase(self.transcription, [cand], p0, penalty, deadline=deadline)
        self.compile_seconds += info2.get("compile_seconds", 0.0)
        if info2["min_margin"] <= info["min_margin"]:
            info["corridor"] = f"voxel path relaxed to margin {info2['min_margin']:.4f}: not better"
            return best, info
        n = info["candidates"]
        info2.update(
            candidates=n + 1,
            best=n,
            objectives=[*info["objectives"], *info2["objectives"]],
            corridor=f"voxel path ({path.shape[0]} voxels) relaxed to margin "
            f"{info2['min_margin']:.4f}; the detours reached {info['min_margin']:.4f}",
        )
        return best2, info2

    def _node_clearance(self, x: np.ndarray, p: float) -> tuple[dict[str, Any], np.ndarray]:
        """Dense clearance along ``x``'s path, and per node the smallest value over the
        dense samples between its two neighbours (N, M)."""
        tr = self.transcription
        tau = self.dense_tau()
        cl = self.clearance_at(tr.guess_from_x(x), tau, p)
        # unconverged: the certified lower bound (a pair that may be close is kept)
        val = np.where(cl["converged"], cl["value"], cl["lower"])
        t = tr.tau
        lo = np.searchsorted(tau, t[np.maximum(np.arange(t.size) - 1, 0)], side="left")
        hi = np.searchsorted(tau, t[np.minimum(np.arange(t.size) + 1, t.size - 1)], "right")
        near = np.stack([val[a:b].min(axis=0) for a, b in zip(lo, hi, strict=True)])
        return cl, near

    def fresh_closest_points(
        self,
        x: np.ndarray,
        p: float,
        cl: dict[str, Any] | None = None,
        pairs: np.ndarray | None = None,
    ) -> np.ndarray:
        """``x`` with its closest points (and multipliers) re-solved at exponent ``p``.

        The previous stage's auxiliaries satisfy the closest-point equations of the
        previous exponent, not of ``p``: started from them, a stage begins with
        equality residuals of order 0.1-1 (the body changed shape) and the SQP's first
        steps can wander far from the path. :func:`lpjax.collision.clearance` gives
        the closest points of the new models (the path is kept). ``cl``: the dense
        clearance of this path at ``p``, if already computed; ``pairs`` (N, M): replace
        only these pairs (default all).
        """
        tr = self.transcription
        g = tr.guess_from_x(x)
        nodes = self.node_index()
        if cl is None:
            cl = self.clearance_at(g, self.dense_tau(), p)
        V, L = closest_points(
            tr, g, p, {"point": cl["point"][nodes], "multiplier": cl["multiplier"][nodes]}
        )
        sl = tr.layout.slices
        out = np.array(x, dtype=np.float64, copy=True)
        if pairs is not None:
            u = tr.unpack(out)
            V = np.where(pairs[..., None], V, np.asarray(u["v"]))
            if tr.layout.has_lambda:
                L = np.where(pairs, L, np.asarray(u["lam"]))
        out[sl["v"]] = V.reshape(-1)
        if tr.layout.has_lambda:
            out[sl["lam"]] = L.reshape(-1)
        return out

    def prepare_stage(self, x: np.ndarray, p: float, fresh: bool = True) -> np.ndarray:
        r"""Choose the collision pairs of the next solve; returns its starting point.

        A pair (node i, obstacle j) is kept when some dense sample between nodes
        i - 1 and i + 1 has clearance below :data:`ACTIVE_CLEARANCE` (or its clearance
        solve did not converge); the others are switched off
        (``Transcription.default_params(active=...)``: their auxiliaries are pinned);
        the end nodes' pairs are always off (:meth:`_interior`). Far pairs matter for
        safety only if the path moves a long way towards them, which :meth:`wake_pairs`
        checks after every solve, and the dense check at the end covers every pair
        anyway. Far pairs are not harmless in the NLP: where the closest point sits on
        a flat face centre of an Lp body (p > 2) the closest-point equations have a
        singular Jacobian in ``v`` and turn into spurious constraints on the robot's
        orientation, on which the SQP creeps.
        With ``fresh`` closest points are re-solved at ``p``
        (:meth:`fresh_closest_points`): for a rigid robot every pair's (the tracked
        ones solve the previous p's equations; on narrow-slot the p = 14 stage then
        took 6 iterations instead of creeping past 1000); for a bendable robot only
        those of pairs switched on now but off before (their pinned auxiliaries are
        stale), the others keep the ones the NLP tracked (on paper-bendable the
        clearance solver's points cost 63 + 38 iterations at p = 13.5, the tracked
        ones 12: for the non-convex bent body the global minimiser is not always the
        stationary point the NLP followed), moved onto the new exponent's equations by
        :meth:`project_auxiliaries`.
        """
        before = self.active
        cl, near = self._node_clearance(x, p)
        self.active = (near < ACTIVE_CLEARANCE) & self._interior()
        if not fresh or before is None or before.shape != self.active.shape:
            return x
        if not self.transcription.bendable:
            return self.fresh_closest_points(x, p, cl)
        stale = self.active & ~before
        x = self.fresh_closest_points(x, p, cl, pairs=stale) if stale.any() else x
        return self.project_auxiliaries(x, p)

    def project_auxiliaries(self, x: np.ndarray, p: float, max_iter: int = 10) -> np.ndarray:
        r"""``x`` with the auxiliaries :math:`(v, \lambda)` moved, path fixed, onto the
        closest-point equations at exponent ``p`` along the branch they follow.

        The tracked closest points of a bendable robot (:meth:`prepare_stage`) solve
        the previous exponent's equations: on curved-passage the p = 14 stage started
        with residuals up to 0.87 and the SQP went into elastic mode and away
        (2026-12-21). Per pair the multiplier form has 4 equations in its 4 unknowns
        (pinned pairs: ``v = v_ref``, ``lambda = lambda_ref``), so this is Newton's
        method on the collision rows of ``c_eq`` in those columns (a block-diagonal
        sparse system, one compiled Jacobian a step), with a backtracking step per
        pair (halved while that pair's residual grows, at most 5 times; a pair whose
        residual still grows keeps its values), until every pair's residual is
        below 1e-12 or ``max_iter`` steps. Measured there: 10 steps, 0.24 s, all pairs
        but one below 1e-10, and the stage then solved in 39 iterations. The paper's
        projection form (4 equations in 3 unknowns) is returned unchanged.
        """
        tr = self.transcription
        if tr.form != "multiplier" or not tr.layout.has_lambda:
            return x
        cn = self.compile(x)
        n_nodes, n_obs = tr.n_nodes, tr.n_obs
        npair = n_nodes * n_obs
        rows = np.arange(cn.m_eq - 4 * npair, cn.m_eq)  # (N, M, 4) after the kinematics
        cols = np.concatenate([tr.layout.index("v").ravel(), tr.layout.index("lam").ravel()])
        colpair = np.concatenate([np.arange(3 * npair) // 3, np.arange(npair)])
        prm = self.stage_params(x, p)
        x = np.array(x, dtype=np.float64, copy=True)

        def pair_res(xx: np.ndarray) -> np.ndarray:
            _, ce, _ = cn.eval_fc(xx, prm)
            r = np.abs(ce[rows]).reshape(npair, 4).max(axis=1)
            return np.where(np.isfinite(r), r, np.inf)

        res = pair_res(x)
        for _ in range(max_iter):
            if not np.max(res, initial=0.0) > 1e-12:
                break
            _, _, ce, _, je, _ = cn.eval_derivs(x, prm)
            J = CompiledNLP.with_data(cn.jac_eq_pattern, je)
            A = sp.csc_matrix(J[rows][:, cols])
            with warnings.catch_warnings():  # a singular block: NaNs, handled below
                warnings.simplefilter("ignore", spla.MatrixRankWarning)
                try:
                    step = spla.spsolve(A, -ce[rows])
                except RuntimeError:
                    break
            if not np.all(np.isfinite(step)):
                break
            t = np.ones(npair)
            for _ in range(6):
                xt = x.copy()
                xt[cols] = np.clip(x[cols] + t[colpair] * step, cn.lb[cols], cn.ub[cols])
                rt = pair_res(xt)
                worse = rt > res
                if not worse.any():
                    break
                t[worse] *= 0.5
            t[rt > res] = 0.0
            if not t.any():
                break
            x[cols] = np.clip(x[cols] + t[colpair] * step, cn.lb[cols], cn.ub[cols])
            res = np.where(t > 0, rt, res)
        return x

    def _interior(self) -> np.ndarray:
        """(N, 1) bool: False at the end nodes, whose pairs the transcription pins
        whatever ``active`` says (``Transcription.end_mask``; their poses are the given
        boundary poses), so switching them on would only cost a re-solve."""
        return self.transcription.end_mask > 0.0

    def wake_pairs(
        self, x: np.ndarray, p: float, start: np.ndarray | None = None
    ) -> tuple[int, np.ndarray, bool]:
        """Switch on the pairs whose clearance fell below :data:`WAKE_CLEARANCE` along
        the solved path ``x``. Returns how many (0: nothing to re-solve), the point
        the re-solve starts from, and whether that is ``start``: ``x`` with fresh
        closest points for them (:meth:`fresh_closest_points`), or, when ``start``
        (the solve's starting point) is given and a woken pair's clearance along ``x``
        is below 1, ``start`` with fresh closest points for them. Such a solve has run
        the robot into an obstacle it did not see; from there the re-solve would begin
        deep inside it (paper-rigid, a perturbed start: infeasibility 0.92, then 1000
        iterations without a solution), while at ``start`` those pairs were clear by
        :data:`ACTIVE_CLEARANCE`. The re-solve from ``start`` is warm-started with that
        solve's multipliers, not the collided ones.
        """
        inner = self._interior()
        if self.active is None or np.all(self.active | ~inner):
            return 0, x, False
        cl, near = self._node_clearance(x, p)
        wake = ~self.active & (near < WAKE_CLEARANCE) & inner
        if not wake.any():
            return 0, x, False
        self.active = self.active | wake
        n = int(np.sum(wake))
        if start is not None and np.min(near[wake]) < 1.0:
            return n, self.fresh_closest_points(start, p, pairs=wake), True
        return n, self.fresh_closest_points(x, p, cl, pairs=wake), False

    def stage_params(self, x: np.ndarray, p: float, margin: Any = None) -> dict[str, Any]:
        """The traced parameters of a solve started at ``x``: exponent, margins, and the
        proximal term centred at ``x``'s closest points."""
        tr = self.transcription
        m = self.scenario.planner.safety_margin if margin is None else margin
        u = tr.unpack(np.asarray(x, dtype=np.float64))
        act = self.active
        if act is not None and act.shape != (tr.n_nodes, tr.n_obs):  # nodes inserted
            act = None
        return tr.default_params(
            p=p,
            margin=m,
            v_ref=np.asarray(u["v"]),
            active=None if act is None else act.astype(np.float64),
            lam_ref=None if u["lam"] is None else np.asarray(u["lam"]),
        )

    def solve_stage(
        self,
        x: np.ndarray,
        p: float,
        *,
        y0: Any = None,
        margin: Any = None,
        solver: str = "sqp",
        verbose: bool = False,
        time_limit: float = math.inf,
        max_iter: int | None = None,
        tol: float | None = None,
        globalization: str | None = None,
    ) -> SolveResult:
        """Solve the NLP at exponent ``p`` (one continuation stage).

        ``globalization`` is the SQP line search (:class:`lpjax.solvers.SQPOptions`);
        default: ``sqp_options["globalization"]``, else :data:`STAGE_GLOBALIZATION`.
        """
        cn = self.compile(x)
        pl = self.scenario.planner
        m = pl.safety_margin if margin is None else margin
        prm = self.stage_params(x, p, m)
        max_iter = pl.max_iterations if max_iter is None else max_iter
        tol = pl.tolerance if tol is None else tol
        tl = max(float(time_limit), 1e-3)
        if solver == "sqp":
            from .solvers.sqp import SQPOptions, solve

            base = {"max_iter": max_iter, "tol": tol, "time_limit": tl, "verbose": verbose}
            opts = SQPOptions(
                **base
                | {"globalization": STAGE_GLOBALIZATION}
                | self.sqp_options
                | ({} if globalization is None else {"globalization": globalization})
            )
            return solve(cn, x, prm, opts, y0=y0)
        if solver == "ipopt":
            from .solvers.ipopt import IpoptOptions, solve_ipopt

            iopts = IpoptOptions(
                max_iter=max(max_iter, 3000),
                tol=tol,
                time_limit=tl,
                print_level=5 if verbose else 0,
            )
            return solve_ipopt(cn, x, prm, iopts, y0=y0)
        raise ValueError(f"solver: expected 'sqp' or 'ipopt', got {solver!r}")

    def run_stage(
        self,
        x: np.ndarray,
        p: float,
        *,
        y0: Any = None,
        margin: Any = None,
        solver: str = "sqp",
        verbose: bool = False,
        remaining: Callable[[], float] = lambda: math.inf,
        log: Callable[..., None] | None = None,
    ) -> list[tuple[SolveResult, dict[str, Any]]]:
        """One continuation stage: :meth:`solve_stage`, then the re-solves of :func:`plan`.

        After a solve, switched-off pairs that came close are switched on and the
        stage re-solved from the fresh closest points (:meth:`wake_pairs`); a solve
        that stalled, hit :data:`RESOLVE_ITERATIONS` or failed its line search is
        re-solved from its best iterate with the proximal term re-centred there. At
        most :data:`MAX_RESOLVES` re-solves, ``planner.max_iterations`` iterations
        in all. ``remaining()`` gives the seconds left. Returns every solve with a
        record ``{"resolve": k, "active_pairs": int | None, "note": str | None}``
        (the note says why the next solve followed).

        The SQP solves use :data:`STAGE_GLOBALIZATION` (the filter line search); when
        they end without success (other than a time limit or proven infeasibility),
        the stage is solved once more from its start with the l1 merit line search,
        with what is left of the stage's ``planner.max_iterations`` (none left: no
        fallback), and those solves are appended. A
        filter solve that creeps (STALLED with ``info["stall"] == "creep"``: every
        Hessian shifted, :class:`~lpjax.solvers.SQPOptions` ``creep_iterations``) goes
        to that fallback at once instead of being re-centred.
        """
        say = log if log is not None else (lambda *a, **k: None)
        glob = self.sqp_options.get("globalization", STAGE_GLOBALIZATION)
        active0 = None if self.active is None else self.active.copy()
        budget = int(self.scenario.planner.max_iterations)
        out = self._stage_solves(x, p, y0, margin, solver, verbose, remaining, say, glob, budget)
        r = out[-1][0]
        used = sum(s.iterations for s, _ in out)
        if (
            solver == "sqp"
            and glob == "filter"
            and not r.success
            and r.status not in (Status.TIME_LIMIT, Status.INFEASIBLE)
            and remaining() > 0
            and used < budget
        ):
            st = _STATUS.get(r.status, r.status.value)
            note = (
                f"p = {p:g}: the filter line search ended in {st}; stage re-solved from its "
                "start with the l1 merit line search"
            )
            out[-1][1]["note"] = note
            say(f"  {note}")
            self.active = active0  # the pairs of the stage's start (x has their points)
            out += self._stage_solves(
                x, p, y0, margin, solver, verbose, remaining, say, "merit", budget - used
            )
        return out

    def _stage_solves(
        self,
        x: np.ndarray,
        p: float,
        y0: Any,
        margin: Any,
        solver: str,
        verbose: bool,
        remaining: Callable[[], float],
        say: Callable[..., None],
        globalization: str,
        budget: int,
    ) -> list[tuple[SolveResult, dict[str, Any]]]:
        """The solve and re-solves of :meth:`run_stage` with one SQP line search, at
        most ``budget`` iterations in all."""
        out: list[tuple[SolveResult, dict[str, Any]]] = []
        its = 0
        y = y0
        for k in range(MAX_RESOLVES + 1):
            cap = budget - its
            if k < MAX_RESOLVES:
                cap = min(cap, RESOLVE_ITERATIONS)
            r = self.solve_stage(
                x,
                p,
                y0=y,
                margin=margin,
                solver=solver,
                verbose=verbose,
                time_limit=remaining(),
                max_iter=cap,
                globalization=globalization,
            )
            its += r.iterations
            rec: dict[str, Any] = {
                "resolve": k,
                "active_pairs": None if self.active is None else int(np.sum(self.active)),
                "note": None,
            }
            out.append((r, rec))
            if k == MAX_RESOLVES or remaining() <= 0 or its >= budget:
                break
            woke, x_woke, restart = (0, r.x, False)
            if np.isfinite(r.kkt.error):
                woke, x_woke, restart = self.wake_pairs(r.x, p, start=x)
            st = _STATUS.get(r.status, r.status.value)
            if woke:
                rec["note"] = f"p = {p:g}: {woke} collision pairs switched on again" + (
                    " (they collided: re-solved from the solve's start)" if restart else ""
                )
                say(
                    f"  {woke} switched-off collision pairs came within clearance "
                    f"{WAKE_CLEARANCE:g}: switched on, re-solving p = {p:g}"
                    + (" from the start of that solve (they collided)" if restart else "")
                )
                x = x_woke
                if not restart:
                    y = r
                continue
            if r.success or r.status not in _RECENTRE or not np.isfinite(r.kkt.error):
                break
            if globalization == "filter" and r.info.get("stall") == "creep":
                break  # the Hessian's shift, not the proximal centre, holds it: fall back
            rec["note"] = (
                f"p = {p:g}: {st} at KKT error {r.kkt.error:.2e}; proximal term re-centred"
            )
            say(
                f"  {st} at KKT error {r.kkt.error:.2e}: re-centring the proximal term at the "
                f"best iterate, re-solving p = {p:g}"
            )
            x, y = r.x, r
        return out

    # ------------------------------------------------------------------ dense check
    def node_index(self) -> np.ndarray:
        """Positions of the collocation nodes in :meth:`dense_tau`."""
        return np.searchsorted(self.dense_tau(), self.transcription.tau)

    def dense_tau(self) -> np.ndarray:
        """Nodes plus ``dense_samples`` points inside every interval between nodes."""
        tr = self.transcription
        s = max(10, int(self.scenario.planner.dense_samples))
        inner = np.linspace(0.0, 1.0, s + 2)[1:-1]
        t = tr.tau
        mids = (t[:-1, None] + np.diff(t)[:, None] * inner[None, :]).reshape(-1)
        return np.sort(np.concatenate([t, mids]))

    def clearance_at(
        self, guess: SplineGuess, tau: np.ndarray, p: float, iterations: int | None = None
    ) -> dict[str, Any]:
        """Clearance (K, M) of the Lp models at exponent ``p`` along the path.

        Samples whose Newton solve did not converge within the default iteration count
        (degenerate flat-on-flat contacts need more) are solved again with
        ``RETRY_ITERATIONS``; ``converged`` reports the final state. ``lower`` is the
        certified lower bound of :func:`~lpjax.collision.clearance_lower_bound` (at
        the returned points), and ``certified`` is ``converged | (lower >= 1)``: the
        sample's value is exact, or the pair is proven clear whatever the Newton
        solve did (on curved-passage 35 of 5200 dense pairs, flat along z on both
        bodies, ended unconverged at values 1.19-1.22 with bounds within 0.003 of
        them; before the bound each of them forced a node insertion).

        The last result is memoised (keyed by the bytes of the path, ``tau``, ``p`` and
        ``iterations``): after a stage, :meth:`wake_pairs` and the dense safety check
        ask for the same path at the same exponent.
        """
        tr = self.transcription  # the path's sampling depends on it (knots, degree)
        key = _memo_key(guess, tau, p, iterations)
        memo = self._clearance_memo
        if memo is not None and memo[0] is tr and memo[1] == key:
            return _copy_tree(memo[2])
        out = self._clearance_at_uncached(guess, tau, p, iterations)
        self._clearance_memo = (tr, key, _copy_tree(out))
        return out

    def _clearance_at_uncached(
        self, guess: SplineGuess, tau: np.ndarray, p: float, iterations: int | None
    ) -> dict[str, Any]:
        out = self._timed_clearance(guess, tau, p, iterations)
        if iterations is None and not np.all(out["converged"]):
            again = self._timed_clearance(guess, tau, p, RETRY_ITERATIONS)
            keep = out["converged"]
            for key in ("value", "converged", "point", "multiplier"):
                out[key] = np.where(
                    keep.reshape(keep.shape + (1,) * (out[key].ndim - 2)), out[key], again[key]
                )
            out["lower"] = np.maximum(out["lower"], again["lower"])  # both are valid bounds
        out["certified"] = out["converged"] | (out["lower"] >= 1.0)
        return out

    def _timed_clearance(
        self, guess: SplineGuess, tau: np.ndarray, p: float, iterations: int | None
    ) -> dict[str, Any]:
        """:meth:`_clearance_at`; the first call of a configuration counts as compile
        time (it traces and compiles the clearance solver: tens of seconds; the run
        itself is well under a second). The iteration count is traced: the retry with
        :data:`RETRY_ITERATIONS` runs the same program."""
        key = (self.transcription.bendable, self._clearance_size(np.size(tau)))
        t0 = time.perf_counter()
        out = self._clearance_at(guess, tau, p, iterations)
        dt = time.perf_counter() - t0
        if key in _CLEARANCE_COMPILED:
            self.clearance_seconds += dt
        else:
            _CLEARANCE_COMPILED.add(key)
            self.compile_seconds += dt
        return out

    def _clearance_size(self, k: int) -> int:
        """Padded size of a request for ``k`` samples: a multiple of
        :data:`CLEARANCE_BLOCK` and at least the dense check's sample count, so that
        node-only requests (refinement, the result's collocation data) and the dense
        checks, before and after refinements, share one compiled spline sampler and
        lower bound (both compiled per size; the clearance solver itself, 20-50 s to
        compile for a bent robot, is one program for every eager batch size)."""
        size = max(int(k), self.dense_tau().size)
        return -(-size // CLEARANCE_BLOCK) * CLEARANCE_BLOCK

    def _clearance_at(
        self, guess: SplineGuess, tau: np.ndarray, p: float, iterations: int | None
    ) -> dict[str, Any]:
        tr = self.transcription
        tau = np.asarray(tau, dtype=np.float64)
        k = tau.size
        pad = self._clearance_size(k) - k
        samp = tr.sample(guess, np.concatenate([tau, np.full(pad, tau[-1])]))
        pos = jnp.asarray(samp["position"])
        quat = jnp.asarray(samp["quaternion"])
        kap = jnp.asarray(samp["curvature"])
        pr = min(p, self.scenario.robot.shape.p)
        vals, conv, pts, lam, low = [], [], [], [], []
        for j in range(tr.n_obs):
            first = int(tr.contacts[j])
            if first != j:  # a second contact column of obstacle `first`: same clearance
                for lst in (vals, conv, pts, lam, low):
                    lst.append(lst[first])
                continue
            obs, opose = tr.obstacle(j, jnp.asarray(min(p, tr._obs[j]["p"])))
            robot = tr.robot_shape(kap if tr.bendable else 0.0, jnp.asarray(pr))
            rpose = build(Pose, position=pos, quaternion=quat)
            c = clearance(robot, rpose, obs, opose, iterations=iterations)
            vals.append(np.asarray(c.value))
            conv.append(np.asarray(c.converged))
            pts.append(np.asarray(c.point))
            lam.append(np.asarray(c.multiplier))
            low.append(np.asarray(clearance_lower_bound(robot, rpose, obs, opose, c.point)))
        return {
            "value": np.stack(vals, axis=1)[:k],
            "converged": np.stack(conv, axis=1)[:k],
            "lower": np.stack(low, axis=1)[:k],
            "point": np.stack(pts, axis=1)[:k],
            "multiplier": np.stack(lam, axis=1)[:k],
            "samples": {key: val[:k] for key, val in samp.items()},
        }

    # ------------------------------------------------------------------ refinement
    def refine(
        self,
        x: np.ndarray,
        margin: np.ndarray,
        dense_tau: np.ndarray,
        val: np.ndarray,
        conv: np.ndarray,
        y: Any = None,
    ) -> tuple[np.ndarray, np.ndarray, int, Any]:
        """React to a failed dense check; returns ``(x, margin, nodes inserted, y)``.

        First, branches: where a node's own clearance is below 1 and below the value
        at every closest point the NLP tracks for that obstacle
        (:meth:`_branch_mismatch`), the obstacle gets a second contact column started
        at the clearance solver's points, or its existing second column is moved
        there at those nodes (:meth:`_add_contacts`; ``self.switched`` counts the
        pairs), and nothing else changes: the re-solve then keeps both parts of the
        body clear. Otherwise:

        In every interval between nodes with an unsafe sample: if the deficit
        ``1 - clearance`` exceeds ``INSERT_DEFICIT`` (or a clearance solve did not
        converge), or a bracketing node already had its margins raised by an earlier
        refinement (the re-solve moved the dip instead of removing it), a node is
        inserted at the worst sample (the path moves too much between the nodes for
        margins to help: e.g. a fast rotation or bend); otherwise the margins of the
        two bracketing nodes are raised by 1.5x the deficit (the dip between nodes of
        a path sliding along a face). Insertion rebuilds the
        transcription (same control points: the spline part of ``x`` is kept; new
        nodes get closest points from the clearance solver) and recompiles the NLP.
        """
        tr = self.transcription
        t = tr.tau
        self.switched = 0
        switch = self._branch_mismatch(x, dense_tau, val, conv)
        if switch.any():
            # The tracked closest points are stationary points the NLP followed, not
            # the global minimisers: the robot touches that obstacle in a second place.
            # Give each such obstacle a second contact column (its own closest points,
            # started at the clearance solver's global ones), so that both places are
            # kept clear (moving the one column over makes the other dip: on
            # curved-passage the two ends of the concave face then took turns).
            self.switched = int(switch.sum())
            return self._add_contacts(x, margin, switch)
        idx = np.clip(np.searchsorted(t, dense_tau, side="right") - 1, 0, t.size - 2)
        bad = (val < 1.0) | ~conv
        deficit = np.where(bad, np.maximum(1.0 - val, 0.0), 0.0)
        new_tau = []
        need = np.zeros_like(margin)
        for k in np.unique(idx[np.any(bad, axis=1)]):
            in_k = idx == k
            d_k = deficit[in_k].max(axis=0)  # (M,)
            again = bool(self._raised_nodes.intersection((float(t[k]), float(t[k + 1]))))
            if np.any(d_k > INSERT_DEFICIT) or not np.all(conv[in_k]) or again:
                worst = np.argmax(deficit[in_k].max(axis=1) + (~conv[in_k]).any(axis=1))
                tk = float(dense_tau[in_k][worst])
                if t[k] < tk < t[k + 1]:
                    new_tau.append(tk)
                    continue
            for node in (k, k + 1):
                need[node] = np.maximum(need[node], np.where(d_k > 0, 1.5 * d_k + 1e-3, 0.0))
                self._raised_nodes.add(float(t[node]))
        margin = np.minimum(margin + need, 0.5)
        if not new_tau:
            return x, margin, 0, y
        # rebuild with the inserted nodes
        g = tr.guess_from_x(x)
        u = tr.unpack(np.asarray(x))
        nodes = np.unique(np.concatenate([t, new_tau]))
        tr2 = self._rebuilt(nodes, tr.contacts)
        p = self.schedule[-1]
        old = np.searchsorted(nodes, t)  # where the old nodes went
        fresh = np.setdiff1d(np.arange(nodes.size), old)
        cl = self.clearance_at(g, nodes, p)
        V, L = closest_points(tr2, g, p, {"point": cl["point"], "multiplier": cl["multiplier"]})
        V[old] = np.asarray(u["v"])
        if u["lam"] is not None:
            L[old] = np.asarray(u["lam"])
        m2 = np.zeros((nodes.size, tr.n_obs))
        m2[old] = margin
        for i in fresh:  # a new node inherits the larger margin of its neighbours
            m2[i] = np.maximum(m2[i - 1], m2[min(i + 1, nodes.size - 1)])
        s_nodes = None
        if tr.time_variable:
            # The rate bounds held at the old nodes only: between them the rates of the
            # same path exceed the interpolated time scale (curved-passage: omega by up
            # to 46% of its bound). A new node gets the time scale its rates require.
            s_nodes = np.interp(nodes, t, np.asarray(u["s"]))
            need = tr2.required_time_scale(tr2.sample(g, nodes))
            s_nodes[fresh] = np.maximum(s_nodes[fresh], need[fresh])
        x2 = tr2.pack(g, V, L if tr2.layout.has_lambda else None, s=s_nodes)
        y2 = None if y is None else _carry_multipliers(tr, tr2, old, y)
        self.transcription = tr2
        self.compiled = None
        self.active = None  # re-chosen by prepare_stage for the new nodes
        return x2, m2, len(new_tau), y2

    def _add_contacts(
        self, x: np.ndarray, margin: np.ndarray, switch: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, int, Any]:
        """Rebuild the transcription with a new contact column per obstacle that has a
        branch mismatch (or, where that obstacle already has a second column, move that
        column's closest points at the mismatched nodes onto the global ones). The path
        and every tracked closest point are kept; returns ``refine``'s tuple (the SQP's
        multipliers are not carried over: the constraint layout changed)."""
        tr = self.transcription
        p = self.schedule[-1]
        g = tr.guess_from_x(x)
        u = tr.unpack(np.asarray(x))
        cl = self.clearance_at(g, tr.tau, p)
        Vg, Lg = closest_points(tr, g, p, {"point": cl["point"], "multiplier": cl["multiplier"]})
        V = np.array(u["v"])
        L = None if u["lam"] is None else np.array(u["lam"])
        contacts = list(tr.contacts)
        margin = np.array(margin, dtype=np.float64)
        n_real = len(self.scenario.obstacles)
        new_cols = []
        for j in np.unique(np.nonzero(switch)[1]):  # real obstacle j (= its first column)
            extra = [c for c in range(n_real, len(contacts)) if contacts[c] == j]
            rows = switch[:, j]
            if extra:  # move the existing second column where this one misses
                c = extra[0]
                V[rows, c] = Vg[rows, j]
                if L is not None:
                    L[rows, c] = Lg[rows, j]
                continue
            contacts.append(int(j))
            new_cols.append(j)
        if new_cols:
            V = np.concatenate([V, Vg[:, new_cols]], axis=1)
            if L is not None:
                L = np.concatenate([L, Lg[:, new_cols]], axis=1)
            margin = np.concatenate([margin, margin[:, new_cols]], axis=1)
            tr = self._rebuilt(tr.tau, contacts)
            self.transcription = tr
            self.compiled = None
            self.active = None  # re-chosen by prepare_stage for the new columns
        s_nodes = np.asarray(u["s"]) if tr.time_variable else None
        x2 = tr.pack(g, V, L if tr.layout.has_lambda else None, s=s_nodes)
        return x2, margin, 0, None

    def _rebuilt(self, nodes: np.ndarray, contacts: Any) -> Transcription:
        """The current transcription's NLP with other nodes or contact columns."""
        tr = self.transcription
        return Transcription(
            self.scenario,
            control_points=tr.n_ctrl,
            degree=tr.degree,
            constraint_form=tr.form,
            p_min=self.schedule[0],
            nodes=nodes,
            contacts=contacts,
        )

    def real_obstacle_columns(self, values: np.ndarray) -> np.ndarray:
        """(N, M) column indices: per node and real obstacle, the one of its contact
        columns with the smallest ``values`` (N, number of columns)."""
        tr = self.transcription
        n_real = len(self.scenario.obstacles)
        out = np.tile(np.arange(n_real), (tr.n_nodes, 1))
        for c in range(n_real, tr.n_obs):
            j = int(tr.contacts[c])
            lower = values[:, c] < values[np.arange(tr.n_nodes), out[:, j]]
            out[lower, j] = c
        return out

    def tracked_values(self, x: np.ndarray, p: float) -> np.ndarray:
        """(N, M): each obstacle's body function at the NLP's closest points ``v`` of
        ``x`` (robot frame, mapped through the node poses), at exponent ``p``: the
        clearance the NLP constrains, which for a bendable robot (not convex) may be a
        local minimum above the global one."""
        tr = self.transcription
        u = tr.unpack(jnp.asarray(x))
        nodes = tr.node_states(u)
        q = nodes["q"] / jnp.linalg.norm(nodes["q"], axis=1, keepdims=True)
        pose = build(Pose, position=nodes["pos"], quaternion=q)
        out = np.empty((tr.n_nodes, tr.n_obs))
        for j in range(tr.n_obs):
            obs, opose = tr.obstacle(j, jnp.asarray(min(p, tr._obs[j]["p"])))
            w = opose.apply_inverse(pose.apply(u["v"][:, j]))
            out[:, j] = np.asarray(obs.level(w))
        return out

    def _branch_mismatch(
        self, x: np.ndarray, dense_tau: np.ndarray, val: np.ndarray, conv: np.ndarray
    ) -> np.ndarray:
        """(N, M) real obstacles whose node clearance (converged, below 1) is below the
        value at every one of its tracked closest points (contact columns) by more than
        :data:`BRANCH_TOLERANCE`: the robot touches there with another part of its
        body than the ones the NLP keeps clear (curved-passage: the bent robot hugs
        the pillar with the middle of its concave face, tracked at 1.003, while its
        end dips to 0.982)."""
        tr = self.transcription
        n_real = len(self.scenario.obstacles)
        at = np.minimum(np.searchsorted(dense_tau, tr.tau), dense_tau.size - 1)
        ok = np.isclose(dense_tau[at], tr.tau, rtol=0.0, atol=1e-12)
        vn, cn = val[at, :n_real], conv[at, :n_real]
        tracked = self.tracked_values(x, self.schedule[-1])
        rows = np.arange(tr.n_nodes)[:, None]
        best = tracked[rows, self.real_obstacle_columns(tracked)]
        return ok[:, None] & cn & (vn < 1.0) & (best - vn > BRANCH_TOLERANCE) & self._interior()

    # ------------------------------------------------------------------ results
    def collocation_data(self, x: np.ndarray, p: float, margin: np.ndarray, tf: float) -> Any:
        tr = self.transcription
        u = tr.unpack(jnp.asarray(x))
        nodes = tr.node_states(u)
        qn = np.asarray(nodes["q"]) / np.linalg.norm(np.asarray(nodes["q"]), axis=1)[:, None]
        V = np.array(u["v"])
        pr = jnp.asarray(min(p, self.scenario.robot.shape.p))
        g = tr.guess_from_x(x)
        cl = self.clearance_at(g, tr.tau, p)
        off = None
        if self.active is not None and self.active.shape == V.shape[:2]:
            # switched-off pairs carry pinned (stale) auxiliaries: report the closest
            # points of the final path from the clearance solver instead
            off = ~self.active
            V[off] = np.asarray(cl["point"])[off]
        nr = np.zeros_like(V)
        no = np.zeros_like(V)
        lam = np.zeros(V.shape[:2])
        level = np.zeros(V.shape[:2])
        for j in range(tr.n_obs):
            obs, opose = tr.obstacle(j, jnp.asarray(min(p, tr._obs[j]["p"])))
            for i in range(tr.n_nodes):
                robot = tr.robot_shape(float(nodes["kappa"][i]) if tr.bendable else 0.0, pr)
                pose = Pose(np.asarray(nodes["pos"][i]), qn[i])
                gf = np.asarray(robot.grad(jnp.asarray(V[i, j])))
                w = opose.apply_inverse(pose.apply(jnp.asarray(V[i, j])))
                level[i, j] = float(obs.level(w))
                go = np.asarray(opose.rotate(obs.grad(w)))
                nr[i, j] = np.asarray(pose.rotate(jnp.asarray(gf)))
                no[i, j] = go
                gr = np.asarray(pose.rotate_inverse(jnp.asarray(go)))
                lam[i, j] = -float(gr @ gf) / max(float(gf @ gf), 1e-300)
        if u["lam"] is not None:
            lam = np.array(u["lam"])
            if off is not None:
                lam[off] = np.asarray(cl["multiplier"])[off]
        # one column per real obstacle: the contact (of two, where a second one was
        # added) with the lower value at its closest point
        cols = self.real_obstacle_columns(level)
        rows = np.arange(tr.n_nodes)[:, None]
        return CollocationData(
            t=tr.tau * tf,
            closest_points=V[rows, cols],
            multipliers=lam[rows, cols],
            clearance=np.asarray(cl["value"])[rows, cols],
            normals_robot=nr[rows, cols],
            normals_obstacle=no[rows, cols],
            margins=np.asarray(margin, dtype=np.float64)[rows, cols],
        )

    def trajectory(self, guess: SplineGuess, tau: np.ndarray, s_nodes: Any) -> Any:
        tr = self.transcription
        smp = tr.sample(guess, tau)
        s, t = tr.time_map(smp, s_nodes)
        traj = Trajectory(
            t=t,
            position=smp["position"],
            quaternion=smp["quaternion"],
            curvature=smp["curvature"],
            speed=smp["u_tau"] / s,
            omega=smp["omega_tau"] / s[:, None],
            lateral=smp["lateral_tau"] / s[:, None],
        )
        return traj, float(t[-1]), s

    def costs(self, x: np.ndarray, p: float, traj: Trajectory) -> dict[str, float]:
        """Pure (unsmoothed) path length and paper cost, and the regulariser."""
        tr = self.transcription
        prm = tr.default_params(p=p)
        # one compiled call per transcription (eager, the terms compile ~40 small programs)
        cache = tr.__dict__.setdefault("_jit_cache", {})
        if "objective_terms" not in cache:
            cache["objective_terms"] = jax.jit(tr.objective_terms)
        terms = {k: float(v) for k, v in cache["objective_terms"](jnp.asarray(x), prm).items()}
        g = tr.guess_from_x(x)
        # path length: fine Gauss quadrature of |p'| (independent of the time map)
        xg, wg = np.polynomial.legendre.leggauss(8)
        edges = np.linspace(0.0, 1.0, 4 * tr.n_ctrl + 1)
        a, b = edges[:-1], edges[1:]
        tq = ((0.5 * (b - a))[:, None] * xg[None] + (0.5 * (a + b))[:, None]).reshape(-1)
        wq = ((0.5 * (b - a))[:, None] * wg[None]).reshape(-1)
        length = float(np.sum(wq * np.linalg.norm(tr.sample(g, tq)["dposition"], axis=1)))
        # int |kappa| dt along the reported time map (trapezoid on the dense samples)
        k = np.abs(traj.curvature)
        kint = float(np.sum(0.5 * (k[1:] + k[:-1]) * np.diff(traj.t)))
        w = self.scenario.cost.curvature_weight if tr.bendable else 0.0
        smooth = terms["length"] + terms.get("curvature", 0.0) + terms.get("time", 0.0)
        return {
            "length": length,
            "paper": length + w * kint,
            "curvature_integral": kint,
            "rotation": terms["rotation"],
            "regularisers": float(sum(terms.values()) - smooth),
            "terms": terms,
        }


def _carry_multipliers(tr: Transcription, tr2: Transcription, old: np.ndarray, y: Any) -> Any:
    """Multipliers of ``tr`` mapped onto ``tr2`` (old node i became node ``old[i]``).

    Rows and variables of the old nodes keep their multipliers, the spline variables
    keep their bound multipliers, the inserted nodes start at 0.
    """
    ye, yi, z = y.multipliers if isinstance(y, SolveResult) else y
    e1, i1, v1 = tr.row_nodes()
    e2, i2, v2 = tr2.row_nodes()
    ye2, yi2, z2 = np.zeros(e2.size), np.zeros(i2.size), np.zeros(v2.size)
    z2[v2 < 0] = np.asarray(z)[v1 < 0]
    for k, o in enumerate(old):
        ye2[e2 == o] = np.asarray(ye)[e1 == k]
        yi2[i2 == o] = np.asarray(yi)[i1 == k]
        z2[v2 == o] = np.asarray(z)[v1 == k]
    return ye2, yi2, z2


def _history_rows(res: SolveResult, stage: int, p: float, it0: int, t0: float) -> list[dict]:
    rows = []
    for h in res.history:
        rows.append(
            {
                "iter": it0 + int(h.get("iter", 0)),
                "stage": stage,
                "stage_p": float(p),
                "objective": h.get("f", h.get("objective")),
                "inf_pr": h.get("inf_pr"),
                "inf_du": h.get("inf_du"),
                "step": h.get("step"),
                "alpha": h.get("alpha"),
                "qp_status": h.get("qp", h.get("qp_status")),
                "time": t0 + float(h.get("time", 0.0)),
            }
        )
    return rows


def _assemble_result(
    pl_: Planner,
    x: np.ndarray,
    p_last: float,
    margin: np.ndarray,
    dense_min: float | None,
    *,
    status: str,
    message: str,
    cost: float | None,
    iterations: int,
    kkt_residual: float,
    max_violation: float,
    history: list[dict[str, Any]],
    notes: list[str],
    stages: list[dict[str, Any]],
    solver: str,
    t_start: float,
) -> PlanResult:
    """The :class:`PlanResult` at ``x`` and exponent ``p_last``: trajectory on the
    dense samples, collocation data, costs. ``dense_min`` None: evaluated here;
    ``cost`` None: the objective terms at ``x``."""
    tr = pl_.transcription
    dense_tau = pl_.dense_tau()
    g = tr.guess_from_x(x)
    s_nodes = np.asarray(tr.unpack(x)["s"]) if tr.time_variable else None
    traj, tf, _ = pl_.trajectory(g, dense_tau, s_nodes)
    if dense_min is None:
        dense_min = float(np.min(pl_.clearance_at(g, dense_tau, p_last)["value"]))
    colloc = pl_.collocation_data(x, p_last, margin, tf)
    costs = pl_.costs(x, p_last, traj)
    compile_s = pl_.compile_seconds
    return PlanResult(
        status=status,
        message=message,
        cost=float(sum(costs["terms"].values()) if cost is None else cost),
        path_length=costs["length"],
        paper_cost=costs["paper"],
        rotation_cost=costs["rotation"],
        regulariser_cost=costs["regularisers"],
        final_time=float(tf),
        iterations=int(iterations),
        kkt_residual=float(kkt_residual),
        max_violation=float(max_violation),
        solve_seconds=float(time.perf_counter() - t_start - compile_s),
        compile_seconds=float(compile_s),
        dense_min_clearance=float(dense_min),
        shape_models=pl_.shape_models(),
        scenario=pl_.scenario,
        trajectory=traj,
        collocation=colloc,
        history=history,
        formulation=pl_.formulation,
        notes=notes,
        stages=stages,
        solver=solver,
        controls=g,
    )


def _infeasible_result(
    pl_: Planner, guess: SplineGuess | None, cert: Reachability, solver: str, t_start: float
) -> PlanResult:
    """The result of a plan proven infeasible before any solve: status ``infeasible``,
    the proof as message, and the start guess (straight line, no penalty phase) as
    the labelled, unsafe trajectory. No NLP was solved: ``kkt_residual`` and
    ``max_violation`` are NaN (``null`` in result.json), ``iterations`` 0."""
    tr = pl_.transcription
    x, _ = pl_.initial_point(guess, PenaltyOptions(steps=0))
    margin = np.full((tr.n_nodes, tr.n_obs), float(pl_.scenario.planner.safety_margin))
    return _assemble_result(
        pl_,
        x,
        pl_.schedule[-1],
        margin,
        None,
        status="infeasible",
        message=cert.reason,
        cost=None,
        iterations=0,
        kkt_residual=math.nan,
        max_violation=math.nan,
        history=[],
        notes=[*tr.notes, "no NLP solved: the goal is proven unreachable (lpjax.reachability)"],
        stages=[],
        solver=solver,
        t_start=t_start,
    )


def plan(
    scenario: Scenario,
    *,
    p: float | None = None,
    collocation: int | None = None,
    verbose: bool = True,
    time_limit: float | None = None,
    initial_guess: SplineGuess | PlanResult | None = None,
    solver: str = "sqp",
    constraint_form: str | None = None,
    penalty: PenaltyOptions | None = None,
) -> PlanResult:
    """Plan a shortest safe path for the scenario's robot (module docstring).

    Args:
        scenario: from :func:`lpjax.scenarios.load_scenario`.
        p: final Lp exponent of every non-exact shape (default: the scenario's).
        collocation: number of collocation nodes (default ``planner.collocation``).
        verbose: print the stages and the solver's iteration table live.
        time_limit: wall-clock budget in seconds, compilation excluded (default
            ``planner.time_limit``). It bounds the penalty phase (checked every
            ``initial.BLOCK`` Adam steps), every NLP stage (checked every
            iteration, in the line search and inside OSQP) and the refinements; a
            run that hits it ends with status ``time_limit`` and its last iterate,
            labelled as such (``unsafe`` if it came during the dense-check
            refinements, with the reason in the message). JAX compilations are not
            interruptible and do not count against the budget (``compile_seconds``;
            cached after the first call); the result assembly after the limit (one
            dense clearance evaluation) is not bounded either.
        initial_guess: spline control points (:class:`SplineGuess`) or a previous
            :class:`PlanResult` to start from instead of the automatic detours (the
            penalty phase still runs on it).
        solver: ``"sqp"`` (lpjax.solvers.sqp) or ``"ipopt"`` (CasADi, a test extra).
        constraint_form: ``"multiplier"`` or ``"projection"`` (default from the file).
        penalty: options of the penalty phase.

    Returns:
        :class:`PlanResult`; ``status == "solved"`` only for a converged, dense-checked
        path.
    """
    t_start = time.perf_counter()
    if solver not in ("sqp", "ipopt"):
        raise ValueError(f"solver: expected 'sqp' or 'ipopt', got {solver!r}")
    if time_limit is not None and not (time_limit > 0):
        raise ValueError(f"time_limit: expected a positive number of seconds, got {time_limit!r}")
    pl_ = Planner(scenario, p=p, collocation=collocation, constraint_form=constraint_form)
    tr = pl_.transcription
    spec = pl_.scenario.planner
    budget = float(spec.time_limit if time_limit is None else time_limit)

    def remaining() -> float:
        # compilation is not interruptible and does not count against the budget
        return budget - (time.perf_counter() - t_start - pl_.compile_seconds)

    log = print if verbose else (lambda *a, **k: None)
    log(f"lpjax.plan: {pl_.scenario.name}: {pl_.formulation}")
    for note in tr.notes:
        log(f"  note: {note}")

    guess = initial_guess.controls if isinstance(initial_guess, PlanResult) else initial_guess
    if guess is not None and not isinstance(guess, SplineGuess):
        raise ValueError(
            "initial_guess: expected a SplineGuess or a PlanResult, got "
            f"{type(initial_guess).__name__}"
        )
    if guess is not None and guess.position.shape != (tr.n_ctrl, 3):
        raise ValueError(
            f"initial_guess: expected {tr.n_ctrl} control points, got {guess.position.shape[0]}"
        )
    # A proof that no safe path exists (the goal sealed off from the start) ends the
    # plan before any solve: a local NLP solver could only fail without a verdict.
    cert = reachability(pl_.scenario, p=pl_.schedule[-1])
    if cert.reachable is False:
        log(f"  {cert.reason}")
        return _infeasible_result(pl_, guess, cert, solver, t_start)
    t0 = time.perf_counter()
    x, pinfo = pl_.initial_point(guess, penalty, deadline=t_start + budget)  # + its compile
    log(
        f"  initial guess: {pinfo.get('candidates')} candidates, best #{pinfo.get('best')}, "
        f"min clearance {pinfo.get('min_node_clearance', float('nan')):.4f} (nodes), "
        f"{pinfo.get('min_dense_clearance', float('nan')):.4f} (dense) "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    cuts = [
        f"control points {c['pair'][0]}-{c['pair'][1]} (penalty objective "
        f"{c['before']:.4g} -> {c['after']:.4g})"
        for c in pinfo.get("shortcuts", [])
    ]
    if cuts:
        log(f"  shortcuts: {'; '.join(cuts)}")
    if pinfo.get("corridor"):
        log(f"  every detour candidate collided; corridor start: {pinfo['corridor']}")
    pl_.compile(x)

    history: list[dict[str, Any]] = []
    stages: list[dict[str, Any]] = []
    notes = list(tr.notes)
    if cuts:
        notes.append(f"penalty phase: the path was shortcut between {'; '.join(cuts)}")
    if pinfo.get("corridor"):
        notes.append(f"initial guess: every detour candidate collided; {pinfo['corridor']}")
    if pinfo.get("stopped_early"):
        notes.append(
            f"penalty phase stopped after {pinfo['steps']} Adam steps: time limit of "
            f"{budget:g} s reached"
        )
    y = None
    res: SolveResult | None = None
    iters = 0
    margin = np.full((tr.n_nodes, tr.n_obs), float(spec.safety_margin))
    t_hist = 0.0
    stage_k = 0
    failed = False

    def run_stage(x: np.ndarray, p: float, y: Any, margin: np.ndarray, **extra: Any) -> Any:
        """One stage (its solve and re-solves, :meth:`Planner.run_stage`), logged."""
        nonlocal iters, t_hist, stage_k
        solves = pl_.run_stage(
            x,
            p,
            y0=y,
            margin=margin,
            solver=solver,
            verbose=verbose,
            remaining=remaining,
            log=log,
        )
        for r, rec in solves:
            history.extend(_history_rows(r, stage_k, p, iters, t_hist))
            iters += r.iterations
            t_hist += r.solve_seconds
            row = {
                "p": p,
                "status": _STATUS.get(r.status, r.status.value),
                "iterations": r.iterations,
                "seconds": r.solve_seconds,
                "objective": r.f,
                **extra,
            }
            if rec["resolve"]:
                row["resolve"] = rec["resolve"]
            row["active_pairs"] = rec["active_pairs"]
            stages.append(row)
            stage_k += 1
            if rec["note"]:
                notes.append(rec["note"])
        return solves[-1][0]

    for p_k in pl_.schedule:
        log(f"  stage {stage_k}: p = {p_k:g}")
        # active pairs; for a later stage also the closest points of the new models
        x = pl_.prepare_stage(x, p_k, fresh=y is not None)
        r = run_stage(x, p_k, y, margin)
        res = r
        if not r.success:
            failed = True
            break
        x, y = r.x, r
    assert res is not None
    p_last = pl_.schedule[-1] if not failed else stages[-1]["p"]

    # dense safety check, with refinement: nodes inserted where the deficit is large,
    # margins raised where it is small
    dense_min = float("nan")
    unsafe_msg = ""
    if not failed:
        for k in range(int(spec.max_refinements) + 1):
            tr = pl_.transcription
            dense_tau = pl_.dense_tau()
            g = tr.guess_from_x(x)
            cl = pl_.clearance_at(g, dense_tau, p_last)
            val = cl["value"]
            conv = cl["certified"]  # converged, or proven clear by the lower bound
            dense_min = float(np.min(val))
            bad = (val < 1.0) | ~conv
            if not np.any(bad):
                break
            if k == int(spec.max_refinements) or remaining() <= 0:
                unsafe_msg = (
                    f"dense check failed after {k} refinements: min clearance {dense_min:.6f}"
                    f"{'' if np.all(conv) else ', some clearance solves did not converge'}"
                    f"{'' if remaining() > 0 else f' (time limit of {budget:g} s reached)'}"
                )
                break
            x, margin, inserted, y = pl_.refine(x, margin, dense_tau, val, conv, y)
            if pl_.switched:
                what = (
                    f"{pl_.switched} node pairs moved to the global closest point (the "
                    "NLP tracked another local minimum)"
                )
            elif inserted:
                what = f"{inserted} nodes inserted (N = {pl_.transcription.n_nodes})"
            else:
                what = f"node margins raised to at most {margin.max():.4f}"
            log(
                f"  dense check: min clearance {dense_min:.6f} < 1 at {int(np.sum(bad))} "
                f"samples; {what}; re-solving"
            )
            notes.append(f"refinement {k + 1}: dense min clearance {dense_min:.6f}, {what}")
            x = pl_.prepare_stage(x, p_last, fresh=False)
            r = run_stage(x, p_last, y, margin, refinement=k + 1, nodes=pl_.transcription.n_nodes)
            res = r
            if not r.success:
                failed = True
                break
            x, y = r.x, r
    if failed:
        x = res.x
        status = _STATUS.get(res.status, res.status.value)
        message = res.message
    elif unsafe_msg:
        status = "unsafe"
        message = unsafe_msg
    else:
        status = "solved"
        message = (
            f"Converged at p = {p_last:g} (KKT error {res.kkt.error:.2e}); dense check passed "
            f"(min clearance {dense_min:.6f} over {pl_.dense_tau().size} samples)."
        )
    result = _assemble_result(
        pl_,
        x,
        p_last,
        margin,
        None if failed or not math.isfinite(dense_min) else dense_min,
        status=status,
        message=message,
        cost=float(res.f),
        iterations=iters,
        kkt_residual=float(res.kkt.error),
        max_violation=float(res.max_violation),
        history=history,
        notes=notes,
        stages=stages,
        solver=solver,
        t_start=t_start,
    )
    log(
        f"lpjax.plan: {status}: cost {result.cost:.6f}, path length {result.path_length:.6f}, "
        f"T_f {result.final_time:.4f}, {iters} iterations, dense min clearance "
        f"{result.dense_min_clearance:.6f}, {result.solve_seconds:.2f} s "
        f"(+ {result.compile_seconds:.2f} s compile)"
    )
    return result
