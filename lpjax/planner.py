r"""Shortest collision-free SE(3) paths for rigid and bendable cuboids: ``lpjax.plan``.

The pipeline (the paper's section VII done as a library, DESIGN.md item 9):

1. **Transcription** (:class:`lpjax.trajectory.transcription.Transcription`): clamped
   cubic B-splines for position, quaternion (normalised inside the formulas) and, for
   a bendable robot, curvature; the kinematics reduced to zero lateral velocity at
   the collocation nodes; per node and obstacle an auxiliary closest point (and
   multiplier) with the safety constraints of :mod:`lpjax.collision.constraints`;
   cost = path length (+ curvature term) + rotation regulariser. Sparse Jacobian and
   Hessian patterns from the B-spline support.
2. **Initial guess** (:mod:`lpjax.trajectory.initial`): the straight line and detours
   around each obstacle it hits, relaxed by an optax penalty phase on the control
   points (clearance penalty from :func:`lpjax.collision.clearance.clearance`); the
   best candidate's closest points and multipliers come from the same solver.
3. **Continuation in p** (``PlannerSpec.p_schedule``, ratios <= 1.5, inserted where
   needed): every stage is solved by the SQP of :mod:`lpjax.solvers.sqp` (or IPOPT,
   ``solver="ipopt"``) warm-started with the previous stage's point and multipliers.
   ``p`` is a traced parameter: one compilation for all stages.
4. **Safety between the nodes**: :func:`lpjax.collision.clearance.clearance` at
   ``dense_samples`` points in every interval between nodes. Where a sample is unsafe
   (clearance < 1) the margins of the two neighbouring nodes are raised by 1.5x the
   deficit and the last stage is re-solved warm-started (no recompilation: margins
   are traced). ``status == "solved"`` only if the last solve met the KKT tolerance
   *and* the dense check passed.

Status strings: ``solved``, ``max_iterations``, ``infeasible``, ``qp_failure``,
``non_finite``, ``time_limit``, ``unsafe`` (converged, but the dense check failed after
all refinements), ``line_search_failure``, ``solver_failure``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from . import _config  # noqa: F401  (x64)
from ._pytree import build
from .collision.clearance import clearance
from .io import atomic_savez, atomic_write_json, json_safe
from .scenarios.model import Scenario
from .se3 import Pose
from .solvers.nlp import CompiledNLP, SolveResult, Status, compile_nlp
from .trajectory.initial import PenaltyOptions, closest_points, detour_candidates, penalty_phase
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

_STATUS = {
    Status.SOLVED: "solved",
    Status.MAX_ITERATIONS: "max_iterations",
    Status.INFEASIBLE: "infeasible",
    Status.QP_FAILURE: "qp_failure",
    Status.NON_FINITE: "non_finite",
    Status.TIME_LIMIT: "time_limit",
    Status.LINE_SEARCH_FAILURE: "line_search_failure",
    Status.SOLVER_FAILURE: "solver_failure",
}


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
        rotation_cost: the regulariser rotation_weight * int |omega_tau|^2 dtau.
        final_time: T_f (honours the speed and rate bounds on the dense samples).
        iterations: NLP iterations over all stages and refinements.
        kkt_residual: KKT error of the last solve (max of scaled residuals).
        max_violation: constraint violation of the last solve.
        solve_seconds: wall time of the whole plan except compilation.
        compile_seconds: time spent compiling (NLP derivatives, penalty phase,
            clearance).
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
        stages: per-stage summaries (``p, status, iterations, seconds, objective``).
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
        self.clearance_seconds = 0.0

    # ------------------------------------------------------------------ description
    @property
    def formulation(self) -> str:
        tr = self.transcription
        t = "T_f variable" if tr.time_variable else "T_f eliminated (minimal feasible time)"
        return (
            f"flat B-spline transcription: degree {tr.degree}, {tr.n_ctrl} control points "
            f"(position, quaternion{', curvature' if tr.bendable else ''}), {tr.n_nodes} "
            f"nodes, lateral-velocity kinematics, {tr.form} collision form, {t}, "
            f"rotation regulariser {self.scenario.cost.rotation_weight:g}, "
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
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Penalty phase + closest points: the NLP's starting point ``x0``.

        Args:
            guess: a start (default: the straight line and the detour candidates).
            penalty: :class:`PenaltyOptions` (default from ``planner.penalty_steps``).
        """
        tr = self.transcription
        p0 = self.schedule[0]
        if penalty is None:
            penalty = PenaltyOptions(steps=int(self.scenario.planner.penalty_steps))
        cands = detour_candidates(tr, p0) if guess is None else [guess]
        if penalty.steps > 0:
            best, info = penalty_phase(tr, cands, p0, penalty)
        else:
            best, info = cands[0], {"candidates": len(cands), "best": 0}
        self.compile_seconds += info.get("compile_seconds", 0.0)
        t0 = time.perf_counter()
        cl = self.clearance_at(best, self.dense_tau(), p0)
        self.clearance_seconds += time.perf_counter() - t0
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

    def stage_params(self, x: np.ndarray, p: float, margin: Any = None) -> dict[str, Any]:
        """The traced parameters of a solve started at ``x``: exponent, margins, and the
        proximal term centred at ``x``'s closest points."""
        tr = self.transcription
        m = self.scenario.planner.safety_margin if margin is None else margin
        v = np.asarray(tr.unpack(np.asarray(x, dtype=np.float64))["v"])
        return tr.default_params(p=p, margin=m, v_ref=v)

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
    ) -> SolveResult:
        """Solve the NLP at exponent ``p`` (one continuation stage)."""
        cn = self.compile(x)
        pl = self.scenario.planner
        m = pl.safety_margin if margin is None else margin
        prm = self.stage_params(x, p, m)
        max_iter = pl.max_iterations if max_iter is None else max_iter
        tol = pl.tolerance if tol is None else tol
        tl = max(float(time_limit), 1e-3)
        if solver == "sqp":
            from .solvers.sqp import SQPOptions, solve

            opts = SQPOptions(max_iter=max_iter, tol=tol, time_limit=tl, verbose=verbose)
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

    def clearance_at(self, guess: SplineGuess, tau: np.ndarray, p: float) -> dict[str, Any]:
        """Clearance (K, M) of the Lp models at exponent ``p`` along the path."""
        tr = self.transcription
        samp = tr.sample(guess, tau)
        pos = jnp.asarray(samp["position"])
        quat = jnp.asarray(samp["quaternion"])
        kap = jnp.asarray(samp["curvature"])
        pr = min(p, self.scenario.robot.shape.p)
        vals, conv, pts, lam = [], [], [], []
        for j in range(tr.n_obs):
            obs, opose = tr.obstacle(j, jnp.asarray(min(p, tr._obs[j]["p"])))
            robot = tr.robot_shape(kap if tr.bendable else 0.0, jnp.asarray(pr))
            c = clearance(robot, build(Pose, position=pos, quaternion=quat), obs, opose)
            vals.append(np.asarray(c.value))
            conv.append(np.asarray(c.converged))
            pts.append(np.asarray(c.point))
            lam.append(np.asarray(c.multiplier))
        return {
            "value": np.stack(vals, axis=1),
            "converged": np.stack(conv, axis=1),
            "point": np.stack(pts, axis=1),
            "multiplier": np.stack(lam, axis=1),
            "samples": samp,
        }

    # ------------------------------------------------------------------ results
    def _collocation(self, x: np.ndarray, p: float, margin: np.ndarray, tf: float) -> Any:
        tr = self.transcription
        u = tr.unpack(jnp.asarray(x))
        nodes = tr.node_states(u)
        qn = np.asarray(nodes["q"]) / np.linalg.norm(np.asarray(nodes["q"]), axis=1)[:, None]
        V = np.asarray(u["v"])
        pr = jnp.asarray(min(p, self.scenario.robot.shape.p))
        g = tr.guess_from_x(x)
        cl = self.clearance_at(g, tr.tau, p)
        nr = np.zeros_like(V)
        no = np.zeros_like(V)
        lam = np.zeros(V.shape[:2])
        for j in range(tr.n_obs):
            obs, opose = tr.obstacle(j, jnp.asarray(min(p, tr._obs[j]["p"])))
            for i in range(tr.n_nodes):
                robot = tr.robot_shape(float(nodes["kappa"][i]) if tr.bendable else 0.0, pr)
                pose = Pose(np.asarray(nodes["pos"][i]), qn[i])
                gf = np.asarray(robot.grad(jnp.asarray(V[i, j])))
                w = opose.apply_inverse(pose.apply(jnp.asarray(V[i, j])))
                go = np.asarray(opose.rotate(obs.grad(w)))
                nr[i, j] = np.asarray(pose.rotate(jnp.asarray(gf)))
                no[i, j] = go
                gr = np.asarray(pose.rotate_inverse(jnp.asarray(go)))
                lam[i, j] = -float(gr @ gf) / max(float(gf @ gf), 1e-300)
        if u["lam"] is not None:
            lam = np.asarray(u["lam"])
        return CollocationData(
            t=tr.tau * tf,
            closest_points=V,
            multipliers=lam,
            clearance=cl["value"],
            normals_robot=nr,
            normals_obstacle=no,
            margins=np.asarray(margin, dtype=np.float64),
        )

    def _trajectory(self, guess: SplineGuess, tau: np.ndarray, s_nodes: Any) -> Any:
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

    def _costs(self, x: np.ndarray, p: float, traj: Trajectory) -> dict[str, float]:
        """Pure (unsmoothed) path length and paper cost, and the regulariser."""
        tr = self.transcription
        prm = tr.default_params(p=p)
        terms = {k: float(v) for k, v in tr.objective_terms(jnp.asarray(x), prm).items()}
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
        return {
            "length": length,
            "paper": length + w * kint,
            "curvature_integral": kint,
            "rotation": terms["rotation"],
        }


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
        time_limit: wall-clock budget in seconds (default ``planner.time_limit``).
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
        return budget - (time.perf_counter() - t_start)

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
    t0 = time.perf_counter()
    x, pinfo = pl_.initial_point(guess, penalty)
    log(
        f"  initial guess: {pinfo.get('candidates')} candidates, best #{pinfo.get('best')}, "
        f"min clearance {pinfo.get('min_node_clearance', float('nan')):.4f} (nodes), "
        f"{pinfo.get('min_dense_clearance', float('nan')):.4f} (dense) "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    pl_.compile(x)
    compile_s = pl_.compile_seconds

    history: list[dict[str, Any]] = []
    stages: list[dict[str, Any]] = []
    notes = list(tr.notes)
    y = None
    res: SolveResult | None = None
    iters = 0
    margin = np.full((tr.n_nodes, tr.n_obs), float(spec.safety_margin))
    t_hist = 0.0
    stage_k = 0
    failed = False
    for p_k in pl_.schedule:
        log(f"  stage {stage_k}: p = {p_k:g}")
        r = pl_.solve_stage(
            x, p_k, y0=y, margin=margin, solver=solver, verbose=verbose, time_limit=remaining()
        )
        history += _history_rows(r, stage_k, p_k, iters, t_hist)
        iters += r.iterations
        t_hist += r.solve_seconds
        stages.append(
            {
                "p": p_k,
                "status": _STATUS.get(r.status, r.status.value),
                "iterations": r.iterations,
                "seconds": r.solve_seconds,
                "objective": r.f,
            }
        )
        res = r
        stage_k += 1
        if not r.success:
            failed = True
            break
        x, y = r.x, r
    assert res is not None
    p_last = pl_.schedule[-1] if not failed else stages[-1]["p"]

    # dense safety check, with margin refinement
    dense_tau = pl_.dense_tau()
    dense_min = float("nan")
    unsafe_msg = ""
    if not failed:
        for k in range(int(spec.max_refinements) + 1):
            g = tr.guess_from_x(x)
            cl = pl_.clearance_at(g, dense_tau, p_last)
            val = cl["value"]
            conv = cl["converged"]
            dense_min = float(np.min(val))
            bad = (val < 1.0) | ~conv
            if not np.any(bad):
                break
            if k == int(spec.max_refinements) or remaining() <= 0:
                unsafe_msg = (
                    f"dense check failed after {k} refinements: min clearance {dense_min:.6f}"
                    f"{'' if np.all(conv) else ', some clearance solves did not converge'}"
                )
                break
            # raise the margins at the nodes bracketing each unsafe sample, once per
            # node by 1.5x the worst deficit next to it (the deficit is measured with
            # the current margins, so the raise is cumulative over refinements)
            idx = np.clip(np.searchsorted(tr.tau, dense_tau, side="right") - 1, 0, tr.n_nodes - 2)
            need = np.zeros_like(margin)
            for s_i, j in zip(*np.nonzero(bad), strict=True):
                deficit = max(1.0 - float(val[s_i, j]), 0.0)
                for node in (idx[s_i], idx[s_i] + 1):
                    need[node, j] = max(need[node, j], 1.5 * deficit + 1e-3)
            margin = np.minimum(margin + need, 0.5)
            log(
                f"  dense check: min clearance {dense_min:.6f} < 1 at {int(np.sum(bad))} "
                f"samples; margins raised (max {margin.max():.4f}), re-solving"
            )
            notes.append(
                f"refinement {k + 1}: dense min clearance {dense_min:.6f}, node margins "
                f"raised to at most {margin.max():.4f}"
            )
            r = pl_.solve_stage(
                x,
                p_last,
                y0=y,
                margin=margin,
                solver=solver,
                verbose=verbose,
                time_limit=remaining(),
            )
            history += _history_rows(r, stage_k, p_last, iters, t_hist)
            iters += r.iterations
            t_hist += r.solve_seconds
            stages.append(
                {
                    "p": p_last,
                    "status": _STATUS.get(r.status, r.status.value),
                    "iterations": r.iterations,
                    "seconds": r.solve_seconds,
                    "objective": r.f,
                    "refinement": k + 1,
                }
            )
            stage_k += 1
            res = r
            if not r.success:
                failed = True
                break
            x, y = r.x, r
    if failed:
        x = res.x

    g = tr.guess_from_x(x)
    s_nodes = np.asarray(tr.unpack(x)["s"]) if tr.time_variable else None
    traj, tf, s_dense = pl_._trajectory(g, dense_tau, s_nodes)
    if failed or not math.isfinite(dense_min):
        cl = pl_.clearance_at(g, dense_tau, p_last)
        dense_min = float(np.min(cl["value"]))
    colloc = pl_._collocation(x, p_last, margin, tf)
    costs = pl_._costs(x, p_last, traj)

    if failed:
        status = _STATUS.get(res.status, res.status.value)
        message = res.message
    elif unsafe_msg:
        status = "unsafe"
        message = unsafe_msg
    else:
        status = "solved"
        message = (
            f"Converged at p = {p_last:g} (KKT error {res.kkt.error:.2e}); dense check passed "
            f"(min clearance {dense_min:.6f} over {dense_tau.size} samples)."
        )
    total = time.perf_counter() - t_start
    log(
        f"lpjax.plan: {status}: cost {res.f:.6f}, path length {costs['length']:.6f}, "
        f"T_f {tf:.4f}, {iters} iterations, dense min clearance {dense_min:.6f}, "
        f"{total - compile_s:.2f} s (+ {compile_s:.2f} s compile)"
    )
    return PlanResult(
        status=status,
        message=message,
        cost=float(res.f),
        path_length=costs["length"],
        paper_cost=costs["paper"],
        rotation_cost=costs["rotation"],
        final_time=float(tf),
        iterations=int(iters),
        kkt_residual=float(res.kkt.error),
        max_violation=float(res.max_violation),
        solve_seconds=float(total - compile_s),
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
