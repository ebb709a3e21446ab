r"""A line-search SQP method with OSQP subproblems, for :class:`~lpjax.solvers.nlp.NLP`.

At an iterate :math:`x_k` with multipliers :math:`(y_E, y_I, z)` the QP subproblem is

.. math::

    \min_d\; g^\top d + \tfrac12 d^\top H d \quad\text{s.t.}\quad
    c_E + J_E d = 0,\quad c_I + J_I d \ge 0,\quad l - x_k \le d \le u - x_k,

solved by OSQP (one OSQP object per problem, reused: the sparsity patterns of P and
A are fixed, only values are updated; warm-started with the previous multipliers).
Its multipliers, in the sign convention of :mod:`lpjax.solvers.nlp`
(``y = -y_osqp``), become the next estimates (``multiplier_step="full"``; or
:math:`y + \alpha(y_{QP} - y)`). Without ``y0`` the first estimate is the
least-squares multiplier (IPOPT-style, sign-constrained, zero if larger than 1e3).

**Hessian** (``SQPOptions.hessian``):

* ``"exact"``: the exact Lagrangian Hessian from the JAX pipeline, made positive
  definite for OSQP (ADMM needs a convex QP, not just a unique minimiser, so the
  *full* matrix is convexified). ``convexify="shift"`` (default) tries, in order:
  (1) H itself; (2) the augmented-Lagrangian matrix :math:`H + \rho \hat J^\top W \hat J`
  (rows normalised by :math:`W`) over the equality rows and the rows predicted active
  at this and the previous iteration (inequalities with :math:`y_I > 0`, bounds with
  :math:`z \ne 0`), with :math:`\tfrac12\rho\|W^{1/2}(\hat J d + \hat c)\|^2` added to
  the QP: this term vanishes when the prediction is right, so the QP solution and
  multipliers are unchanged and fast local convergence is kept, while by Finsler's
  lemma the matrix is positive definite for large :math:`\rho` whenever the reduced
  Hessian is; :math:`\rho` grows tenfold from :math:`\max(1, \max|H_{ii}|)` up to
  ``augment_rho_max`` times that; (3) if the reduced Hessian is indefinite,
  :math:`H + \rho_{max} \hat J^\top W \hat J + \delta I` with :math:`\delta` chosen
  IPOPT-style (start at ``delta_init`` or :math:`\delta_{last}/3`, multiply by 100 the
  first time and by 8 afterwards), so :math:`\delta` only covers the negative
  curvature left in the null space (what IPOPT's inertia correction achieves on its
  KKT matrix). Between (2) and (3), near feasibility: if the matrix over the previous
  QP's working set is positive definite for some :math:`\rho` up to
  ``augment_rho_exact`` (the reduced Hessian is positive definite, only too weakly for
  an augmentation OSQP can take), the step is first sought as the exact solution of the
  QP with :math:`H + \delta_t I` (:math:`\delta_t` from 1e-5 down to 1e-10 of
  :math:`\max(1, \max|H_{ii}|)`) by the active-set iteration alone, without OSQP
  (:meth:`_SQP.exact_qp`, ``"ex"`` in the table): a shift :math:`\delta` makes the
  iteration converge only linearly, at about :math:`\delta/(\delta + \sigma)` for the
  weakest reduced curvature :math:`\sigma`. Positive definiteness is tested by a banded
  Cholesky factorisation (LAPACK ``pbtrf``) after a reverse Cuthill-McKee order fixed
  for the pattern, dense columns last through their Schur complement
  (:class:`_BandedPD`; a B-spline transcription is a narrow band), else by the pivots of
  a sparse symmetric :math:`LDL^\top` (SuperLU, symmetric mode, diagonal pivots). On top
  of that an adaptive proximal term (``proximal``, Levenberg-Marquardt-like soft trust
  region) grows after short steps and vanishes after full steps.
  ``convexify="eigen"`` clips the eigenvalues of the dense matrix at
  ``eigen_floor``:math:`\cdot\max(1, \|H\|)` (small problems only).
* ``"bfgs"``: damped BFGS (Powell), dense (small problems): with
  :math:`s = x_{k+1} - x_k`, :math:`r = \nabla_x L(x_{k+1}) - \nabla_x L(x_k)` (both at
  the new multipliers), :math:`\theta = 1` if :math:`s^\top r \ge 0.2\, s^\top B s`,
  else :math:`\theta = 0.8\, s^\top B s / (s^\top B s - s^\top r)`,
  :math:`\bar r = \theta r + (1-\theta) B s`,
  :math:`B \leftarrow B - B s s^\top B / s^\top B s + \bar r \bar r^\top / s^\top \bar r`.

**Globalisation**: the :math:`\ell_1` merit function
:math:`\phi_\nu(x) = f(x) + \nu\,(\|c_E\|_1 + \|\min(c_I, 0)\|_1)` (bounds hold exactly:
trial points are clipped into :math:`[l, u]`), backtracking Armijo line search
:math:`\phi(x + \alpha d) \le \phi(x) + \eta\alpha D\phi`, with
:math:`D\phi = g^\top d + \nu(v_{lin}(d) - v(x))` where :math:`v_{lin}` is the
:math:`\ell_1` violation of the linearised constraints at the computed step (0 for an
exact consistent QP). The required penalty is
:math:`\nu_{req} = \max(1.1\|y\|_\infty,\ g^\top d / (0.9 (v - v_{lin})))` (the second
term only when :math:`g^\top d > 0`; it guarantees :math:`D\phi \le -0.1\nu(v - v_{lin})`);
``penalty_update="powell"`` sets :math:`\nu \leftarrow \max(\nu_{req}, (\nu +
\nu_{req})/2)` (may decrease), ``"monotone"`` only increases it. A rejected full step
gets one second-order correction (SOC): the QP is re-solved with constants
:math:`c(x + d) - J d` (Maratos effect).

With ``merit_memory > 1`` the test is non-monotone (Grippo, Lampariello and Lucidi):
:math:`\phi(x)` on its right-hand side is replaced by the largest merit, at the
current penalty, of the last ``merit_memory`` iterates. Measured 2026-12-14: with
the monotone test (the default) the paper scenarios' iterates alternate between an
accepted SOC step and a QP step cut back to 1/16..1/64 (a linear crawl); with memory 16
paper-rigid takes 55 SQP iterations over its continuation ladder instead of 140 (same
optimum to 6e-9 relative) and paper-bendable 68 instead of 107. But from perturbed
starts memory 16 solved paper-rigid seeds 0..16 15 times (monotone: 16; seed 3 is lost)
and paper-bendable seeds 0..8, 12, 14, 16 7 times (monotone: also 7 of these 12;
seeds 14 and 16 are won, 7 and 8 lost), so the monotone test stays the default.

**Filter line search** (``globalization="filter"``; what :func:`lpjax.plan` uses): the
line search of IPOPT (Waechter and Biegler, Math. Program. 106, 2006) on the SQP step,
with :math:`\theta = \|c_E\|_1 + \|\min(c_I, 0)\|_1`. A trial point
:math:`x + \alpha d` is accepted when it is not dominated by a filter entry
:math:`(\theta_j, f_j)` (:math:`\theta \ge \theta_j` and :math:`f \ge f_j`), has
:math:`\theta \le \theta_{max} = 10^4 \max(1, \theta_0)`, and either (f-type) the
switching condition :math:`g^\top d < 0`, :math:`\alpha (-g^\top d)^{2.3} > \theta_k^{1.1}`
holds at a nearly feasible point (:math:`\theta_k \le 10^{-4} \max(1, \theta_0)`) and
Armijo holds for f, or (h-type) :math:`\theta \le (1 - 10^{-5})\theta_k` or
:math:`f \le f_k - 10^{-5}\theta_k`; h-type steps add
:math:`((1 - 10^{-5})\theta_k, f_k - 10^{-5}\theta_k)` to the filter. A rejected full step
with :math:`\theta \ge \theta_k` gets one SOC. Below IPOPT's minimal step the l1 merit
line search above is the restoration step (and the filter is emptied). There is no
penalty parameter to steer, so the alternation of SOC steps and cut-back QP steps that
the merit test causes on the paper scenarios does not arise: measured 2026-12-14 from
the same starts, paper-rigid 59 SQP iterations over its continuation ladder instead of
140 (2.2 s against 7.0 s), paper-bendable 73 instead of 107; from 20 perturbed starts
(``benchmarks/planner.py`` robustness) paper-rigid solved 19 with 109-267 iterations
(merit: 19 with 295-1048); the one it lost is solved by the planner's fallback to the
merit line search (:meth:`lpjax.planner.Planner.run_stage`). On HS7 it takes 34
iterations against 8 (an excursion to large infeasibility that theta_max allows).
paper-bendable's perturbed starts 13 and 14 crept under the filter (``creep_iterations``
now ends that, and the planner falls back to merit at once): 13 is then solved, 14
stalled in the cost-64 basin where starts 0 and 5 ended too (a path wound around the
box, which the penalty phase's shortcuts now take out before the SQP starts:
:mod:`lpjax.trajectory.initial`).

**Accuracy / polishing**: OSQP's tolerance is ``qp_eps_factor`` times the KKT error
(clipped to ``[qp_eps_min, qp_eps_max]``), so it tightens as the iterates converge.
With ``polish=True`` each QP is solved first without polishing; then OSQP's
polishing runs warm-started from that solution and, when it fails or does not
verify, an exact primal-dual active-set refinement on the sparse KKT system
(:func:`_active_set_refine`). The polished step is accepted only if it passes the
merit test at the full step (Armijo, possibly after SOC); otherwise the unpolished
ADMM solution is used with the backtracking line search.

**Warm active set** (``warm_active_set=True``): near feasibility (every constraint
violated by at most 1e-2), each normal QP is first solved by that exact active-set
iteration alone, started from the previous QP's multipliers; when its solution verifies
(and its multipliers stay below 1e3 times ``max(1, |q|)``) it is the QP's solution and
OSQP is not called; otherwise OSQP runs as above. Near a solution the active set
settles and one or two sparse factorisations replace two ADMM solves
(paper-bendable's continuation: 21.7 s -> 8.0 s of SQP time, same optimum).
The working sets of one refinement, and of the refinements of one QP's P and A
(second-order corrections, OSQP after a failed warm start), share one sparse
factorisation: a set that differs from the factorised one in a few rows is solved
by bordering it (:class:`_WorkingSetKKT`). On paper-bendable's continuation that
took a refinement from ~19 to ~11 ms (3.4 working sets and 1.1 factorisations per
refinement, against one factorisation per set).

**Elastic mode**: when the QP is primal infeasible (or ADMM does not converge, or the
multipliers exceed ``elastic_multiplier_threshold``: a nearly inconsistent
linearisation, SNOPT's rule), the :math:`\ell_1`-relaxed QP

.. math::

    \min_{d, p, q, t}\; g^\top d + \tfrac12 d^\top H d + \rho\,(1^\top p + 1^\top q + 1^\top t)
    \;\text{s.t.}\; c_E + J_E d = p - q,\; c_I + J_I d + t \ge 0,\; p, q, t \ge 0

is solved instead (always feasible), increasing :math:`\rho` tenfold (up to
``elastic_penalty_max``) until the linearised violation drops by 10% of the
first-order achievable decrease, and the iteration continues from its step.
**Local infeasibility** is declared when the violation :math:`v(x)` exceeds the
tolerance and cannot be reduced to first order:
:math:`\chi(x) = v(x) - \min_{\|d\|_\infty \le 1} v_{lin}(d) \le`
``infeasibility_tol``:math:`\cdot v(x)` (an LP, solved with HiGHS), checked when the
QP is infeasible or the line search stalls (step < 1e-3) at an infeasible point.

**Termination**: IPOPT-style scaled KKT residuals
(:func:`lpjax.solvers.nlp.kkt_residuals`) at the current point, with the newest
multipliers (also those of the QP just solved at that point); SOLVED requires the
primal infeasibility <= ``constr_viol_tol`` (default ``tol``) and the scaled dual
infeasibility and complementarity <= ``tol``. Every other outcome returns the best
iterate seen (smallest KKT error), ``best_iterate=True``, with the failing status;
INFEASIBLE returns the point where infeasibility was detected. STALLED ends two kinds
of non-progress: no change of the objective while the KKT error does not halve
(``stall_iterations``: an active-set cycle), and a creep, every Hessian shifted by the
inertia correction while the objective hardly moves (``creep_iterations``;
``info["stall"]`` says which).
"""

from __future__ import annotations

import dataclasses
import math
import time
import weakref
from typing import Any

import jax
import numpy as np
import osqp
import scipy.sparse as sp

from .nlp import (
    NLP,
    CompiledNLP,
    KKTResiduals,
    SolveResult,
    Status,
    _csc_coords,
    ensure_compiled,
    kkt_residuals,
)

jax.config.update("jax_enable_x64", True)

__all__ = ["SQPOptions", "solve"]

_OSQP_SOLVED = 1
_OSQP_SOLVED_INACCURATE = 2
_OSQP_PRIMAL_INFEASIBLE = (3, 4)
_OSQP_DUAL_INFEASIBLE = (5, 6)
_OSQP_MAX_ITER = 7
_OSQP_TIME_LIMIT = 8
_OSQP_NON_CVX = 9
_OSQP_INF = 1e30


@dataclasses.dataclass(frozen=True)
class SQPOptions:
    """Options of :func:`solve` (defaults in brackets).

    Attributes:
        max_iter: maximum number of SQP iterations [200].
        tol: tolerance on the scaled KKT residuals [1e-6].
        constr_viol_tol: tolerance on the (unscaled) primal infeasibility [``tol``].
        time_limit: wall-clock limit in seconds, checked every iteration, in the line
            search and passed to OSQP [inf].
        verbose: print an IPOPT-style iteration table [False].
        hessian: ``"exact"`` (sparse, exact Lagrangian Hessian) or ``"bfgs"`` (damped
            BFGS, dense: small problems) ["exact"].
        convexify: for the exact Hessian, ``"shift"`` (augmentation, then delta*I until
            the sparse LDL^T has positive pivots) or ``"eigen"`` (eigenvalue clipping,
            dense: small problems) ["shift"].
        augment: with ``"shift"``, first try the augmented-Lagrangian convexification
            on the predicted active rows (keeps superlinear convergence) [True].
        augment_rho_max: largest augmentation weight, relative to
            ``rho_0 = max(1, max|diag H|)`` (rows of J-hat are normalised); when the
            augmented matrix is still indefinite there, delta*I is added to it [1e3].
        augment_rho_exact: where ``augment_rho_max`` is not enough, the largest weight
            (same scale) at which positive definiteness of the augmented matrix is
            still tested; if it holds, the reduced Hessian is positive definite and,
            near feasibility, the step is first sought as the exact active-set solution
            of the QP with the unconvexified Hessian (no delta: local convergence stays
            fast); OSQP never sees that matrix. At most ``augment_rho_max``: off [1e6].
        proximal: adaptive proximal term ``prox * I`` added to the convexified exact
            Hessian (Levenberg-Marquardt-like, a soft trust region in the null space of
            the active constraints): multiplied by 4 after a step with alpha < 0.1
            (from 1e-4 max(1, max|diag H|) when it is 0), divided by 4 after a full step
            (and dropped below 1e-8 of that scale), so it vanishes near a solution and
            the local convergence stays superlinear [True].
        delta_init, delta_min, delta_max: shift parameters [1e-4, 1e-20, 1e20].
        eigen_floor: relative eigenvalue floor for ``"eigen"`` [1e-4].
        bfgs_damping: Powell damping threshold [0.2].
        penalty_init: initial l1 merit penalty [1.0].
        penalty_update: ``"powell"`` (nu = max(nu_req, (nu + nu_req)/2), may decrease)
            or ``"monotone"`` (never decreases) ["powell"].
        multiplier_step: ``"auto"`` (the QP multipliers, except after a delta-shifted
            Hessian, whose QP multipliers carry an O(delta * step) error: then
            least-squares multipliers on the QP's active set at the new point),
            ``"full"`` (always the QP multipliers) or ``"alpha"``
            (y + alpha (y_qp - y)) ["auto"].
        armijo: sufficient-decrease constant eta [1e-4].
        backtrack: step reduction factor [0.5].
        min_alpha: smallest step before the line search fails [1e-10].
        second_order_correction: try a SOC when the full step is rejected [True].
        merit_memory: non-monotone line search (Grippo-Lampariello-Lucidi): a trial
            point is tested against the largest merit value, at the current penalty,
            of the current and the ``merit_memory - 1`` previous iterates; 1 is the
            monotone Armijo test [1]. 16 takes the paper scenarios from the straight
            line in far fewer iterations but solved fewer perturbed starts (module
            docstring), so it is not the default.
        globalization: ``"merit"`` (the l1 merit line search above) or ``"filter"``
            (the filter line search of Waechter and Biegler, as in IPOPT: a trial point
            is accepted when it reduces the violation or the objective enough and is
            not dominated by a filter entry; the merit line search serves as its
            restoration step) ["merit"].
        ls_multipliers: without ``y0``, start from least-squares multipliers [True].
        polish: polish each QP solution (OSQP polishing, else an exact active-set
            refinement); the polished step is used only if it passes the merit test
            at the full step [True].
        warm_active_set: solve each normal QP first by the exact active-set iteration
            of the polishing step, started from the previous QP's multipliers (their
            active set); OSQP runs only when that solution does not verify (the
            active set changed too much). Near a solution the active set settles, and
            one sparse factorisation replaces two ADMM solves [True].
        elastic_penalty_max: largest elastic penalty rho [1e8].
        elastic_multiplier_threshold: QP multipliers larger than this times
            ``max(1, ||grad f||_inf)`` signal a nearly inconsistent linearisation: the
            elastic QP is used instead (SNOPT's rule) [1e6].
        infeasibility_tol: relative first-order decrease below which an infeasible
            point is declared locally infeasible [1e-6].
        qp_eps_max, qp_eps_min, qp_eps_factor: OSQP eps_abs = eps_rel =
            clip(factor * KKT error, min, max) [1e-3, 1e-10, 1e-2].
        qp_max_iter: OSQP iteration limit (one retry with 4x more; a normal QP that still
            does not converge is treated like an infeasible one: elastic mode) [5000].
        osqp_settings: extra OSQP settings (e.g. ``{"rho": 0.1}``) [{}].
        s_max: IPOPT's multiplier scaling threshold [100.0].
        stall_iterations: stop with status STALLED when, over this many iterations,
            the smallest KKT error seen has not halved while the objective changed by
            at most 1e-10 relative (an active-set cycle, or a point where stationarity
            cannot be reached, e.g. a degenerate constraint Jacobian); 0 disables the
            test [25].
        creep_iterations: stop with status STALLED (``info["stall"] == "creep"``) when,
            over this many iterations, the smallest KKT error seen has not halved, the
            objective changed by less than ``creep_objective`` relative in all, every
            one of them needed the inertia correction (delta > 0) and the median
            delta was at least ``creep_delta``: a Hessian shifted that much holds the
            steps to a gradient-like crawl that does not end (paper-bendable from a
            perturbed start, 2026-12-14: dual infeasibility 0.075 for 400+ iterations,
            delta 1e1..1e4 with max|H_ii| ~1e10, 0.3-2 s an iteration). A crawl under
            a tiny shift (another start: delta ~1e-5, the same slow objective
            decrease) is left alone: it converged in a few hundred iterations. 0
            disables the test [50].
        creep_objective: see ``creep_iterations`` [1e-4].
        creep_delta: see ``creep_iterations``; absolute, like ``delta_init`` [1.0].
    """

    max_iter: int = 200
    tol: float = 1e-6
    constr_viol_tol: float | None = None
    time_limit: float = math.inf
    verbose: bool = False
    hessian: str = "exact"
    convexify: str = "shift"
    augment: bool = True
    augment_rho_max: float = 1e3
    augment_rho_exact: float = 1e6
    proximal: bool = True
    delta_init: float = 1e-4
    delta_min: float = 1e-20
    delta_max: float = 1e20
    eigen_floor: float = 1e-4
    bfgs_damping: float = 0.2
    penalty_init: float = 1.0
    penalty_update: str = "powell"
    multiplier_step: str = "auto"
    armijo: float = 1e-4
    backtrack: float = 0.5
    min_alpha: float = 1e-10
    second_order_correction: bool = True
    merit_memory: int = 1
    globalization: str = "merit"
    ls_multipliers: bool = True
    polish: bool = True
    warm_active_set: bool = True
    elastic_penalty_max: float = 1e8
    elastic_multiplier_threshold: float = 1e6
    infeasibility_tol: float = 1e-6
    qp_eps_max: float = 1e-3
    qp_eps_min: float = 1e-10
    qp_eps_factor: float = 1e-2
    qp_max_iter: int = 5000
    osqp_settings: dict[str, Any] = dataclasses.field(default_factory=dict)
    s_max: float = 100.0
    stall_iterations: int = 25
    creep_iterations: int = 50
    creep_objective: float = 1e-4
    creep_delta: float = 1.0

    def __post_init__(self) -> None:
        if self.hessian not in ("exact", "bfgs"):
            raise ValueError(f"hessian must be 'exact' or 'bfgs', got {self.hessian!r}")
        if self.convexify not in ("shift", "eigen"):
            raise ValueError(f"convexify must be 'shift' or 'eigen', got {self.convexify!r}")
        if self.max_iter < 0 or int(self.max_iter) != self.max_iter:
            raise ValueError("max_iter must be a non-negative integer")
        if not self.tol > 0:
            raise ValueError("tol must be positive")
        if not self.time_limit > 0:
            raise ValueError("time_limit must be positive (seconds)")
        if self.penalty_update not in ("powell", "monotone"):
            raise ValueError("penalty_update must be 'powell' or 'monotone'")
        if self.multiplier_step not in ("auto", "full", "alpha"):
            raise ValueError("multiplier_step must be 'auto', 'full' or 'alpha'")
        if self.globalization not in ("merit", "filter"):
            raise ValueError(
                f"globalization must be 'merit' or 'filter', got {self.globalization!r}"
            )
        if self.stall_iterations < 0 or int(self.stall_iterations) != self.stall_iterations:
            raise ValueError("stall_iterations must be a non-negative integer")
        if self.creep_iterations < 0 or int(self.creep_iterations) != self.creep_iterations:
            raise ValueError(
                f"creep_iterations must be a non-negative integer, got {self.creep_iterations!r}"
            )
        if not self.creep_objective >= 0:
            raise ValueError(
                f"creep_objective must be >= 0 (relative change), got {self.creep_objective!r}"
            )
        if not self.creep_delta >= 0:
            raise ValueError(f"creep_delta must be >= 0, got {self.creep_delta!r}")
        for nm in ("augment_rho_max", "augment_rho_exact"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{nm} must be a finite positive number, got {v!r}")
        if not 0 < self.backtrack < 1 or not 0 < self.armijo < 0.5:
            raise ValueError("need 0 < backtrack < 1 and 0 < armijo < 0.5")
        if (
            isinstance(self.merit_memory, bool)
            or int(self.merit_memory) != self.merit_memory
            or self.merit_memory < 1
        ):
            raise ValueError(
                f"merit_memory must be an integer >= 1 (1: monotone), got {self.merit_memory!r}"
            )


# ----------------------------------------------------------------------------------------
# OSQP wrapper with a fixed sparsity pattern
# ----------------------------------------------------------------------------------------


def _assemble(shape: tuple[int, int], blocks: list[tuple[np.ndarray, np.ndarray]]) -> Any:
    """CSC structure from coordinate blocks; returns (indices, indptr, perm).

    The k-th coordinate over all blocks (in order) refers to value ``k`` of the value
    vector; ``perm`` maps CSC positions to value indices (``data = values[perm]``).
    """
    rows = np.concatenate([b[0] for b in blocks]) if blocks else np.zeros(0, np.int64)
    cols = np.concatenate([b[1] for b in blocks]) if blocks else np.zeros(0, np.int64)
    ids = np.arange(1, rows.size + 1, dtype=np.float64)
    m = sp.csc_matrix(sp.coo_matrix((ids, (rows, cols)), shape=shape))
    m.sort_indices()
    if m.nnz != rows.size:
        raise AssertionError("duplicate coordinates in QP assembly")
    return m.indices.copy(), m.indptr.copy(), m.data.astype(np.int64) - 1


@dataclasses.dataclass
class _QPSol:
    x: np.ndarray
    y: np.ndarray
    status: int
    status_str: str
    iters: int
    x_pol: np.ndarray | None = None
    y_pol: np.ndarray | None = None


def _qp_residuals(
    P: sp.csc_matrix,
    q: np.ndarray,
    A: sp.csc_matrix,
    l: np.ndarray,
    u: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
) -> tuple[float, float, float]:
    """(stationarity, primal violation, complementarity) of an OSQP-form QP solution.

    OSQP convention: ``P x + q + A^T y = 0``, ``y_i < 0`` only at ``l_i``, ``> 0`` only at
    ``u_i``; ``P`` is the full symmetric matrix.
    """
    ax = A @ x
    stat = float(np.max(np.abs(P @ x + q + A.T @ y), initial=0.0))
    with np.errstate(invalid="ignore", over="ignore"):  # inf: not a solution
        prim = float(np.max(np.maximum(l - ax, 0.0), initial=0.0))
        prim = max(prim, float(np.max(np.maximum(ax - u, 0.0), initial=0.0)))
        gl = np.where(y < 0, -y * (ax - l), 0.0)
        gu = np.where(y > 0, y * (u - ax), 0.0)
    comp = float(np.max(np.abs(np.concatenate([gl, gu])), initial=0.0))
    return stat, prim, comp


def _saddle_matrix(
    top: tuple[np.ndarray, np.ndarray, np.ndarray],
    side: tuple[np.ndarray, np.ndarray, np.ndarray],
    n: int,
    k: int,
    eps: float,
) -> sp.csc_matrix:
    """The symmetric saddle-point matrix ``[H, B; B^T, -eps I]`` (CSC, n + k square)
    from triplets ``(data, row, col)`` of the n x n block ``H`` (both triangles) and
    of the n x k block ``B``: one construction, where ``sp.bmat`` cost ~2 ms a call
    on paper-rigid."""
    (hd, hr, hc), (bd, br, bc) = top, side
    diag = n + np.arange(k)
    return sp.csc_matrix(
        (
            np.concatenate([hd, bd, bd, np.full(k, -eps)]),
            (np.concatenate([hr, br, n + bc, diag]), np.concatenate([hc, n + bc, br, diag])),
        ),
        shape=(n + k, n + k),
    )


class _WorkingSetKKT:
    r"""Solves of the regularised working-set KKT systems of :func:`_active_set_refine`,
    most of them without a new factorisation.

    The system of a working set ``W`` is
    :math:`K_W = [P, A_W^\top; A_W, -\epsilon I]`. One sparse LU of a base set
    :math:`W_0` serves every later set that differs from it in at most
    :data:`BORDER_MAX` rows, by bordering: a row of :math:`W_0` that left is
    deleted by the border column :math:`e_i` (which forces its multiplier to 0 and
    frees its equation), a row that joined is added by the column
    :math:`[a_j; 0]` with diagonal :math:`-\epsilon`. The bordered system
    :math:`[K_0, C; C^\top, D]` is :math:`K_W` up to the order of its unknowns, and
    is solved through the Schur complement :math:`D - C^\top K_0^{-1} C` (r solves
    with the base factor for r changed rows, against one factorisation per set).
    A larger change, or a Schur complement that is not safely invertible, makes
    ``W`` the new base. ``factorisations`` counts the sparse LUs."""

    BORDER_MAX = 40

    def __init__(self, P: sp.csc_matrix, A: sp.csc_matrix) -> None:
        """The systems of ``P`` (full symmetric) and ``A``, with the dual
        regularisation small against the Schur complement A P^-1 A^T ~ 1/|P|."""
        self.n = P.shape[0]
        self.reg = 1e-10 / (1.0 + float(np.max(np.abs(P.diagonal()), initial=0.0)))
        self.Pc, self.Ac, self.A = sp.coo_matrix(P), sp.coo_matrix(A), sp.csr_matrix(A)
        self.base: np.ndarray | None = None  # W_0 as a mask
        self.factorisations = 0

    def _factor(self, W: np.ndarray) -> None:
        import scipy.sparse.linalg as spla

        Pc, Ac, n = self.Pc, self.Ac, self.n
        sel = W[Ac.row]  # the working set's rows of A, renumbered 0..k-1
        aw_row = (np.cumsum(W) - 1)[Ac.row[sel]]
        k = int(np.count_nonzero(W))
        K = _saddle_matrix(
            (Pc.data, Pc.row, Pc.col), (Ac.data[sel], Ac.col[sel], aw_row), n, k, self.reg
        )
        self.factorisations += 1
        self.lu = spla.splu(K)
        self.base, self.k0 = W.copy(), k
        self.pos = np.cumsum(W) - 1  # row -> place in W_0 (where W_0 holds it)
        self.border = None
        self.z_cols: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # row -> (c, K_0^-1 c)

    def set(self, W: np.ndarray) -> None:
        """Prepare solves for working set ``W`` (a boolean mask over the rows)."""
        if self.base is None:
            return self._factor(W)
        leave = np.flatnonzero(self.base & ~W)
        join = np.flatnonzero(W & ~self.base)
        r = leave.size + join.size
        if r == 0:
            self.border = None
            return None
        if r > self.BORDER_MAX:
            return self._factor(W)
        # K_0^-1 of each changed row's border column, once per row and base: a row
        # that stays changed over several sets is not solved for again
        changed = np.concatenate([leave, join])
        new = np.asarray([i for i in changed if i not in self.z_cols], dtype=np.int64)
        if new.size:
            n = self.n
            C_new = np.zeros((n + self.k0, new.size))
            gone = self.base[new]
            C_new[n + self.pos[new[gone]], np.flatnonzero(gone)] = 1.0
            if np.any(~gone):
                C_new[:n, ~gone] = self.A[new[~gone]].toarray().T
            Z_new = self.lu.solve(C_new)
            for j, i in enumerate(new):
                self.z_cols[int(i)] = (C_new[:, j], Z_new[:, j])
        C = np.column_stack([self.z_cols[int(i)][0] for i in changed])
        Z = np.column_stack([self.z_cols[int(i)][1] for i in changed])
        S = -(C.T @ Z)
        S[leave.size :, leave.size :] -= self.reg * np.eye(join.size)
        # Not safely invertible (a deleted row whose removal leaves K_W singular
        # up to the regularisation, or rounding): factorise W itself instead.
        if not np.all(np.isfinite(S)) or np.linalg.cond(S) > 1e12:
            return self._factor(W)
        self.border = (leave, join, C, Z, np.linalg.inv(S))
        return None

    def solve(self, W: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """K_W^-1 rhs for the set of the last :meth:`set` (``rhs`` in the order of
        :func:`_active_set_refine`: x, then the rows of ``W`` in increasing order)."""
        if self.border is None:
            return self.lu.solve(rhs)
        n = self.n
        leave, join, C, Z, S_inv = self.border
        rows = np.flatnonzero(W)
        in_base = self.base[rows]
        r0 = np.zeros(n + self.k0)
        r0[:n] = rhs[:n]
        r0[n + self.pos[rows[in_base]]] = rhs[n:][in_base]
        rb = np.concatenate([np.zeros(leave.size), rhs[n:][~in_base]])
        v = self.lu.solve(r0)
        z = S_inv @ (rb - C.T @ v)
        s0 = v - Z @ z
        out = np.empty(n + rows.size)
        out[:n] = s0[:n]
        out[n:][in_base] = s0[n + self.pos[rows[in_base]]]
        out[n:][~in_base] = z[leave.size :]  # join is rows[~in_base], both increasing
        return out


def _active_set_refine(
    P: sp.csc_matrix,
    q: np.ndarray,
    A: sp.csc_matrix,
    l: np.ndarray,
    u: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    max_iter: int = 15,
    stats: dict | None = None,
    kkt: _WorkingSetKKT | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    r"""Exact QP solution by a primal-dual active-set (semismooth Newton) iteration.

    Started from an approximate ADMM solution ``(x, y)`` (OSQP signs), the working set is
    ``{i: y_i + (a_i^T x - l_i) < 0}`` (lower) and ``{i: y_i + (a_i^T x - u_i) > 0}``
    (upper), equality rows always; each step solves the equality-constrained KKT system
    :math:`[P, A_W^\top; A_W, -\epsilon I]` (tiny dual regularisation for dependent
    rows, up to five steps of iterative refinement against the unregularised system)
    until the working set repeats. The systems are solved by :class:`_WorkingSetKKT`:
    one sparse LU, then bordered solves for sets that differ from its set in a few
    rows. The result is returned only if it verifies (stationarity, feasibility and
    complementarity to ~1e-9 relative); otherwise None. The iteration is abandoned
    (None) as soon as the working set changes in more than ``max(32, 2 x)`` rows, or in
    more than 64 and at least ``x`` (``x`` the previous step's change): from a start
    outside its region of convergence the full Newton steps make it churn (hundreds of
    rows changing every step, never settling; 6 of 25 refinements sampled on
    paper-bendable, 2026-12-14), whereas a converging run changes fewer rows every
    step. Such a start cost 15 factorisations (~150 ms there) before, now 2-4. It is
    abandoned too when a working set comes back (a cycle, e.g. the changes 5, 5, 2,
    5, 5, 2, ... seen on paper-bendable until the iteration limit, 2026-12-24). The
    refinement stops early once the residual is at rounding level
    (1e-14 relative). ``stats`` (a dict), if given, receives the number of working
    sets solved (``"sets"``) and of sparse factorisations (``"factorisations"``).
    ``kkt``: the :class:`_WorkingSetKKT` of an earlier call on the same ``P`` and
    ``A`` (its factorisation does not depend on ``q``, ``l``, ``u``), reused.
    """
    n, m = x.size, l.size
    big = 1e29
    fl = l > -big
    fu = u < big
    eq = fl & fu & (l == u)
    scale_b = 1.0 + float(np.max(np.abs(np.concatenate([l[fl], u[fu]])), initial=0.0))
    scale_q = 1.0 + float(np.max(np.abs(q), initial=0.0))
    W_prev: np.ndarray | None = None
    seen: set[bytes] = set()  # working sets met so far
    changed_prev = m  # rows whose working-set membership changed in the last step
    if kkt is None:
        kkt = _WorkingSetKKT(P, A)
    sets, f0 = 0, kkt.factorisations
    try:
        for _ in range(max_iter):
            ax = A @ x
            lo = eq | (fl & (y + (ax - l) < 0))
            up = ~lo & fu & (y + (ax - u) > 0)
            W = lo | up
            if W_prev is not None:
                changed = int(np.count_nonzero(W != W_prev))
                if changed == 0:
                    break
                if changed > max(32, 2 * changed_prev) or changed_prev <= changed > 64:
                    return None  # churning: not converging from this start
                changed_prev = changed
            key = np.packbits(W).tobytes()
            if key in seen:
                return None  # a cycle of working sets: it cannot settle
            seen.add(key)
            W_prev = W
            b = np.where(lo, l, u)[W]
            rhs = np.concatenate([-q, b])
            sets += 1
            try:
                kkt.set(W)
                s = kkt.solve(W, rhs)
                tol_r = 1e-14 * (1.0 + float(np.max(np.abs(rhs), initial=0.0)))
                for _ in range(5):
                    # residual of the unregularised system [P, A_W^T; A_W, 0]
                    xs, yw = s[:n], s[n:]
                    y_full = np.zeros(m)
                    y_full[W] = yw
                    res = rhs - np.concatenate([P @ xs + A.T @ y_full, (A @ xs)[W]])
                    if float(np.max(np.abs(res), initial=0.0)) <= tol_r:
                        break
                    s = s + kkt.solve(W, res)
            except Exception:
                return None
            if not np.all(np.isfinite(s)):
                return None
            x = s[:n]
            y = np.zeros(m)
            y[W] = s[n:]
    finally:
        if stats is not None:
            stats.update(sets=sets, factorisations=kkt.factorisations - f0)
    stat, prim, comp = _qp_residuals(P, q, A, l, u, x, y)
    if stat <= 1e-9 * scale_q and prim <= 1e-9 * scale_b and comp <= 1e-9 * scale_q * scale_b:
        return x, y
    return None


def _sign_constrained_lstsq(
    A: sp.csc_matrix,
    g: np.ndarray,
    nonneg: np.ndarray,
    max_drop: int = 5,
    refine_steps: int = 20,
    atol: float = 0.0,
) -> np.ndarray | None:
    r""":math:`\min_w \|A w - g\|_2` with :math:`w_j \ge 0` where ``nonneg`` (approximately).

    Each pass factorises the regularised augmented system
    :math:`K_\epsilon = [I, A; A^\top, -\epsilon I]` once (sparse LU; the tiny
    Tikhonov term keeps it non-singular for dependent columns) and then refines
    :math:`(r, w)` against the *unregularised* system :math:`[I, A; A^\top, 0]
    [r; w] = [g; 0]` with that factor (a proximal-point iteration: each step
    shrinks the error along a singular direction sigma of A by
    :math:`\epsilon / (\sigma^2 + \epsilon)`), at most ``refine_steps`` times, until
    the fit :math:`\|g - A w\|_\infty` is at most ``atol`` or falls by less than
    half in a step (it has reached the least-squares residual). Without the refinement the estimate
    is biased by :math:`O(\epsilon / \sigma^2)` along the nearly dependent columns of
    degenerate contacts: on curved-passage that bias (1e-5 in the multipliers,
    negative signs, then clipping) left a dual residual of 4.8e-5 at a point where
    the exact least squares residual is 7e-12, and the SQP stalled there.
    Columns whose sign-constrained coefficient comes out negative are fixed at 0 and
    the system is re-solved, at most ``max_drop`` times (an NNLS-style active-set
    loop; the remaining negatives are clipped). Returns None if the factorisation
    fails.
    """
    import scipy.sparse.linalg as spla

    n, k = A.shape
    keep = np.ones(k, dtype=bool)
    w = np.zeros(k)
    scale = 1.0 + float(np.max(np.abs(A.data), initial=0.0)) ** 2
    for _ in range(max_drop + 1):
        idx = np.flatnonzero(keep)
        Ak = A[:, idx]
        Ac = Ak.tocoo()
        dg = np.arange(n)
        K = _saddle_matrix(
            (np.ones(n), dg, dg), (Ac.data, Ac.row, Ac.col), n, idx.size, 1e-12 * scale
        )
        try:
            lu = spla.splu(K)
        except RuntimeError:
            return None
        sol = lu.solve(np.concatenate([g, np.zeros(idx.size)]))
        if not np.all(np.isfinite(sol)):
            return None
        last = np.inf
        for _ in range(refine_steps):
            r, wk = sol[:n], sol[n:]
            fit = g - Ak @ wk
            err = float(np.max(np.abs(fit), initial=0.0))
            if err <= atol or err > 0.5 * last:
                break
            last = err
            step = lu.solve(np.concatenate([fit - r, -(Ak.T @ r)]))
            if not np.all(np.isfinite(step)):
                break
            sol = sol + step
        w = np.zeros(k)
        w[idx] = sol[n:]
        bad = nonneg & (w < 0.0)
        if not np.any(bad):
            break
        keep &= ~bad
    w[nonneg] = np.maximum(w[nonneg], 0.0)
    return w


class _SymLayout:
    """Full symmetric CSC matrices from the values of one fixed upper-triangle pattern.

    ``rows``, ``cols`` (``rows <= cols``) are the pattern's coordinates; value ``k`` of
    a value vector belongs to ``(rows[k], cols[k])`` and to its mirror image. The
    full structure and the map from its entries to the values are built once, so a
    matrix costs one gather (no sparse addition, transpose or format conversion per
    matrix, which cost ~1 ms a time in the SQP's convexification loop).
    """

    def __init__(self, n: int, rows: np.ndarray, cols: np.ndarray) -> None:
        if np.any(rows > cols):
            raise AssertionError("_SymLayout takes upper-triangle coordinates")
        off = np.flatnonzero(rows < cols)  # mirrored into the lower triangle
        self.n = n
        self.indices, self.indptr, perm = _assemble((n, n), [(rows, cols), (cols[off], rows[off])])
        self.map = np.concatenate([np.arange(rows.size), off])[perm]

    def full(self, vals: np.ndarray) -> sp.csc_matrix:
        """The full symmetric matrix with upper-triangle values ``vals``."""
        # (own index arrays: a caller's in-place edit, e.g. eliminate_zeros, must not
        # reach the layout)
        return sp.csc_matrix(
            (vals[self.map], self.indices.copy(), self.indptr.copy()), shape=(self.n, self.n)
        )


class _BandedPD:
    r"""Positive-definiteness test by a banded Cholesky factorisation (LAPACK ``pbtrf``).

    Built once per sparsity pattern (the union of every matrix the SQP tests), and
    called with the values of that pattern's upper triangle (``rows <= cols``, in
    the given order): rows and columns with more than ``max(32, 4 x median)``
    entries (e.g. a free final time) are *dense* and ordered last, the others by
    reverse Cuthill-McKee, which leaves the B-spline transcription's Hessians a
    narrow band (half-bandwidth 43 for paper-rigid's n = 426). With that order,
    ``M = [[A, B], [B^T, C]]`` (``A`` banded) is positive definite iff ``A`` is and
    so is the Schur complement ``C - B^T A^-1 B`` (dense, one row per dense
    column). Where each value goes (band, ``B`` or ``C``) is computed once. The
    Cholesky factorisation stops at the first non-positive pivot, so an indefinite
    matrix costs less than a definite one; against SuperLU's symmetric-mode
    ``LDL^T`` the answer is the same (all 281 tests of a paper-rigid solve,
    2026-12-14) at about half the time. ``usable`` is False where the band is not
    narrow (half-bandwidth above ``max(8, n // 4)``) or more than 64 columns are
    dense: the caller keeps SuperLU there.
    """

    def __init__(self, n: int, rows: np.ndarray, cols: np.ndarray) -> None:
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        self.usable = False
        if n == 0:
            return
        S = sp.csr_matrix((np.ones(rows.size, dtype=bool), (rows, cols)), shape=(n, n), dtype=bool)
        S = sp.csr_matrix(S + S.T + sp.identity(n, dtype=bool, format="csr"))
        deg = np.diff(S.indptr)
        dense = deg > max(32, 4 * int(np.median(deg)))
        rest = np.flatnonzero(~dense)
        order = reverse_cuthill_mckee(sp.csr_matrix(S[rest][:, rest]), symmetric_mode=True)
        perm = np.concatenate([rest[order], np.flatnonzero(dense)])
        self.inv = np.empty(n, dtype=np.int64)
        self.inv[perm] = np.arange(n)
        self.ns = ns = int(rest.size)
        self.k = n - ns
        # each value's place in the lower triangle of the permuted matrix
        a, b = self.inv[rows], self.inv[cols]
        i, j = np.maximum(a, b), np.minimum(a, b)
        band = i < ns
        self.bw = int(np.max(i[band] - j[band], initial=0))
        self.usable = self.bw <= max(8, n // 4) and self.k <= 64
        self.band = np.flatnonzero(band)
        self.band_at = (i[band] - j[band], j[band])
        rb = ~band & (j < ns)
        self.b_sel = np.flatnonzero(rb)
        self.b_at = (j[rb], i[rb] - ns)
        rc = ~band & (j >= ns)
        self.c_sel = np.flatnonzero(rc)
        self.c_at = (i[rc] - ns, j[rc] - ns)

    def __call__(self, vals: np.ndarray) -> bool:
        """Whether the symmetric matrix with these upper-triangle values is positive
        definite."""
        import scipy.linalg as sla

        ab = np.zeros((self.bw + 1, self.ns))
        ab[self.band_at] = vals[self.band]
        cb, info = sla.lapack.dpbtrf(ab, lower=1)
        if info != 0:
            return False
        if self.k:
            k = self.k
            B = np.zeros((self.ns, k))
            B[self.b_at] = vals[self.b_sel]
            C = np.zeros((k, k))
            C[self.c_at] = vals[self.c_sel]
            C = C + np.tril(C, -1).T
            Y, info = sla.lapack.dpbtrs(cb, B, lower=1)
            if info != 0:
                return False
            try:
                np.linalg.cholesky(C - B.T @ Y)
            except np.linalg.LinAlgError:
                return False
        return True


class _Gram:
    r"""Upper-triangle values of :math:`\sum_{r \in R} w_r a_r a_r^\top` (rows ``a_r`` of
    a Jacobian with a fixed CSC pattern) in a fixed upper-triangle layout.

    Every pair of non-zeros that share a row is listed once (grouped by row), with
    the place of its product in the layout; a sum over any set of rows is then one
    weighted ``bincount`` (no sparse products, transposes or format conversions).
    """

    def __init__(self, pattern: sp.csc_matrix, keys: np.ndarray, n: int) -> None:
        m = pattern.shape[0]
        rows, cols = _csc_coords(pattern)
        self.m, self.rows = m, rows
        order = np.argsort(rows, kind="stable")  # by row, columns ascending within a row
        ptr = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=m), out=ptr[1:])
        row_s = rows[order]
        # entry g (sorted) pairs with g, g + 1, ..., the end of its row
        cnt = ptr[row_s + 1] - np.arange(order.size)
        first = np.repeat(np.arange(order.size), cnt)
        starts = np.repeat(np.cumsum(cnt) - cnt, cnt)
        second = first + (np.arange(first.size) - starts)
        self.k1, self.k2 = order[first], order[second]
        self.pair_row = row_s[first]
        self.pair_ptr = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(np.bincount(self.pair_row, minlength=m), out=self.pair_ptr[1:])
        # layout keys are col * n + row, ascending in CSC order; here row <= col
        want = cols[self.k2] * n + cols[self.k1]
        self.pos = np.searchsorted(keys, want)
        found = keys[np.minimum(self.pos, keys.size - 1)] == want if keys.size else want < 0
        if not np.all(found):
            raise AssertionError("_Gram: a product outside the layout")
        self.size = keys.size

    def row_norms2(self, data: np.ndarray) -> np.ndarray:
        """Squared norm of every row."""
        return np.bincount(self.rows, weights=data * data, minlength=self.m)

    def values(self, data: np.ndarray, w: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        r"""Layout values of :math:`\sum_r w_r a_r a_r^\top` over ``rows`` (default: all;
        ``w`` is indexed by row number)."""
        if rows is None:
            sel = slice(None)
        else:
            lens = self.pair_ptr[rows + 1] - self.pair_ptr[rows]
            starts = np.repeat(self.pair_ptr[rows] - (np.cumsum(lens) - lens), lens)
            sel = starts + np.arange(int(lens.sum()))
        k1, k2, r = self.k1[sel], self.k2[sel], self.pair_row[sel]
        return np.bincount(self.pos[sel], weights=w[r] * data[k1] * data[k2], minlength=self.size)


class _HessianLayout:
    r"""The sparse SQP's Hessian layout for one compiled NLP (built once per NLP and
    augmentation setting, :func:`_hessian_layout`): the upper-triangle pattern of the
    QP's P (the union of the Lagrangian Hessian and, with augmentation, of
    :math:`J^\top J`), the place of the Hessian's values in it, the symmetric
    assembly, the banded positive-definiteness test and the Gram structures of the
    two Jacobians."""

    def __init__(self, cnlp: CompiledNLP, augment: bool) -> None:
        n = cnlp.n
        pat = cnlp.hess_pattern
        if augment:
            jp = sp.vstack([cnlp.jac_eq_pattern, cnlp.jac_in_pattern]).astype(np.float64)
            jtj = sp.triu(sp.csc_matrix(jp.T @ jp), format="csc")
            union = sp.csc_matrix((pat.astype(np.float64) + jtj) != 0)
            if union.nnz <= max(4 * pat.nnz, 20 * n):
                pat = union
            else:
                augment = False
        self.augment = augment
        pat = sp.csc_matrix(pat)
        pat.sort_indices()
        self.h_r, self.h_c = _csc_coords(pat)
        self.sym = _SymLayout(n, self.h_r, self.h_c)
        self.banded_pd = _BandedPD(n, self.h_r, self.h_c)
        keys = self.h_c * n + self.h_r
        hp_r, hp_c = _csc_coords(cnlp.hess_pattern)
        self.h_map = np.searchsorted(keys, hp_c * n + hp_r)
        self.gram_e = self.gram_i = None
        if augment:
            self.gram_e = _Gram(cnlp.jac_eq_pattern, keys, n)
            self.gram_i = _Gram(cnlp.jac_in_pattern, keys, n)


_LAYOUTS: weakref.WeakKeyDictionary[Any, dict[bool, _HessianLayout]] = weakref.WeakKeyDictionary()


def _hessian_layout(cnlp: CompiledNLP, augment: bool) -> _HessianLayout:
    """:class:`_HessianLayout` of ``cnlp``, kept while ``cnlp`` lives (a planner
    solves one NLP several times: stages, re-solves)."""
    per = _LAYOUTS.setdefault(cnlp, {})
    if augment not in per:
        per[augment] = _HessianLayout(cnlp, augment)
    return per[augment]


class _QP:
    """An OSQP problem whose P (upper triangle) and A patterns are fixed."""

    def __init__(
        self, n: int, m: int, p_blocks: list[Any], a_blocks: list[Any], settings: dict[str, Any]
    ) -> None:
        self.n, self.m = n, m
        self.p_ind, self.p_ptr, self.p_perm = _assemble((n, n), p_blocks)
        self.a_ind, self.a_ptr, self.a_perm = _assemble((m, n), a_blocks)
        p_pat = sp.csc_matrix((np.ones(self.p_ind.size), self.p_ind, self.p_ptr), shape=(n, n))
        self.p_sym = _SymLayout(n, *_csc_coords(p_pat))
        self.settings = settings
        self.solver: osqp.OSQP | None = None
        self.y_last: np.ndarray | None = None
        self.refine = True
        self.n_refined = 0
        self.n_active_set = 0
        self._kkt_of: tuple[np.ndarray, np.ndarray, _WorkingSetKKT] | None = None

    def _kkt(
        self, px: np.ndarray, ax: np.ndarray, P: sp.csc_matrix, A: sp.csc_matrix
    ) -> _WorkingSetKKT:
        """The :class:`_WorkingSetKKT` of these P and A values: the last one again when
        they are unchanged (a QP re-solved with new q, l, u: second-order corrections,
        OSQP after a failed warm active set), so its factorisation is reused."""
        c = self._kkt_of
        if c is not None and np.array_equal(c[0], px) and np.array_equal(c[1], ax):
            return c[2]
        kkt = _WorkingSetKKT(P, A)
        self._kkt_of = (px.copy(), ax.copy(), kkt)
        return kkt

    def _full_data(
        self, px: np.ndarray, ax: np.ndarray, l: np.ndarray, u: np.ndarray
    ) -> tuple[sp.csc_matrix, sp.csc_matrix, np.ndarray, np.ndarray]:
        """(full symmetric P, A, l, u) with OSQP's infinities, for the exact refinement."""
        P = self.p_sym.full(px)
        A = sp.csc_matrix((ax, self.a_ind, self.a_ptr), shape=(self.m, self.n))
        return P, A, np.maximum(l, -_OSQP_INF), np.minimum(u, _OSQP_INF)

    def active_set_only(
        self, pvals: np.ndarray, q: np.ndarray, avals: np.ndarray, l: np.ndarray, u: np.ndarray
    ) -> _QPSol | None:
        """The warm active-set iteration alone (no OSQP): a verified KKT point of the
        QP, started from the previous QP's multipliers, or None. ``P`` need not be
        convex: the caller vouches for the curvature (:meth:`_SQP.exact_qp`)."""
        if self.y_last is None:
            return None
        px = np.ascontiguousarray(pvals[self.p_perm], dtype=np.float64)
        ax = np.ascontiguousarray(avals[self.a_perm], dtype=np.float64)
        P, A, lc, uc = self._full_data(px, ax, l, u)
        ref = _active_set_refine(
            P, q, A, lc, uc, np.zeros(self.n), self.y_last, kkt=self._kkt(px, ax, P, A)
        )
        cap = _WARM_MULTIPLIER_CAP * max(1.0, float(np.max(np.abs(q), initial=0.0)))
        if ref is None or float(np.max(np.abs(ref[1]), initial=0.0)) > cap:
            return None
        return _QPSol(ref[0], ref[1], _OSQP_SOLVED, "solved (exact active set)", 0)

    def accept(self, sol: _QPSol) -> None:
        """Take an :meth:`active_set_only` solution: its multipliers warm the next QP."""
        self.n_active_set += 1
        self.y_last = sol.y.copy()

    def solve(
        self,
        pvals: np.ndarray,
        q: np.ndarray,
        avals: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        *,
        eps: float,
        max_iter: int,
        time_limit: float,
        polish: bool,
        warm: bool = True,
        active_set_first: bool = False,
    ) -> _QPSol:
        px = np.ascontiguousarray(pvals[self.p_perm], dtype=np.float64)
        ax = np.ascontiguousarray(avals[self.a_perm], dtype=np.float64)
        if active_set_first and warm and self.y_last is not None:
            # the previous QP's active set first: an exact, verified solution or None
            P, A, lc, uc = self._full_data(px, ax, l, u)
            ref = _active_set_refine(
                P, q, A, lc, uc, np.zeros(self.n), self.y_last, kkt=self._kkt(px, ax, P, A)
            )
            # (large multipliers, a nearly inconsistent linearisation: left to OSQP, whose
            # status the caller turns into elastic mode or an infeasibility test)
            cap = _WARM_MULTIPLIER_CAP * max(1.0, float(np.max(np.abs(q), initial=0.0)))
            if ref is not None and float(np.max(np.abs(ref[1]), initial=0.0)) <= cap:
                self.n_active_set += 1
                self.y_last = ref[1].copy()
                return _QPSol(ref[0], ref[1], _OSQP_SOLVED, "solved (warm active set)", 0)
        run = dict(
            eps_abs=eps,
            eps_rel=eps,
            max_iter=int(max_iter),
            time_limit=max(float(time_limit), 1e-3),
        )
        if self.solver is None:
            P = sp.csc_matrix((px, self.p_ind, self.p_ptr), shape=(self.n, self.n))
            A = sp.csc_matrix((ax, self.a_ind, self.a_ptr), shape=(self.m, self.n))
            s = osqp.OSQP()
            s.setup(
                P,
                q,
                A,
                l,
                u,
                verbose=False,
                polishing=False,
                warm_starting=True,
                **run,
                **self.settings,
            )
            self.solver = s
        else:
            s = self.solver
            s.update(Px=px, Ax=ax, q=q, l=l, u=u)
            s.update_settings(polishing=False, check_termination=25, **run)
            if warm and self.y_last is not None:
                s.warm_start(x=np.zeros(self.n), y=self.y_last)
        r = s.solve(raise_error=False)
        sol = _QPSol(
            np.array(r.x, dtype=np.float64),
            np.array(r.y, dtype=np.float64),
            int(r.info.status_val),
            str(r.info.status),
            int(r.info.iter),
        )
        usable = (_OSQP_SOLVED, _OSQP_SOLVED_INACCURATE, _OSQP_MAX_ITER)
        if sol.status in usable and polish and _finite(sol.x, sol.y):
            P, A, lc, uc = self._full_data(px, ax, l, u)
            start = (sol.x, sol.y)
            zc = np.clip(A @ sol.x, lc, uc)
            margin = 1e-9 * (1.0 + float(np.max(np.abs(sol.y), initial=0.0)))
            # OSQP's polishing guesses the active set as z - l < -y or u - z < y; when
            # none is active it only prints a notice, so it is skipped (the exact
            # refinement below covers that case)
            any_active = bool(np.any(zc - lc < -sol.y - margin) or np.any(uc - zc < sol.y - margin))
            if sol.status != _OSQP_MAX_ITER and any_active:  # OSQP polishing, warm start
                s.update_settings(polishing=True, check_termination=1)
                rp = s.solve(raise_error=False)
                s.update_settings(polishing=False, check_termination=25)
                if int(rp.info.status_polish) == 1:
                    xp = np.array(rp.x, dtype=np.float64)
                    yp = np.array(rp.y, dtype=np.float64)
                    start = (xp, yp)
                    st_, pr_, co_ = _qp_residuals(P, q, A, lc, uc, xp, yp)
                    tol_ = 1e-9 * (1.0 + float(np.max(np.abs(q), initial=0.0)))
                    if max(st_, pr_) <= tol_ and co_ <= tol_:
                        sol.x_pol, sol.y_pol = xp, yp
            if sol.x_pol is None and self.refine:
                ref = _active_set_refine(
                    P, q, A, lc, uc, start[0], start[1], kkt=self._kkt(px, ax, P, A)
                )
                if ref is not None:
                    sol.x_pol, sol.y_pol = ref
                    self.n_refined += 1
            if sol.status == _OSQP_MAX_ITER and sol.x_pol is not None:
                sol.status, sol.status_str = _OSQP_SOLVED_INACCURATE, "solved (refined)"
        if sol.status in (_OSQP_SOLVED, _OSQP_SOLVED_INACCURATE):
            self.y_last = (sol.y_pol if sol.y_pol is not None else sol.y).copy()
        return sol


# ----------------------------------------------------------------------------------------
# The solver
# ----------------------------------------------------------------------------------------


class _Failure(Exception):
    """Ends the solve with ``status`` unless ``retry`` (more regularisation may help)."""

    def __init__(
        self, status: Status, detail: str, retry: bool = False, retry_limit: int = 4
    ) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.retry = retry
        self.retry_limit = retry_limit  # retries of one iteration that may follow


#: Largest constraint violation (max norm) at which a QP is first tried on the previous
#: QP's active set (``SQPOptions.warm_active_set``).
_WARM_VIOLATION = 1e-2
#: Largest multiplier (relative to max(1, |q|)) accepted from that solve: IPOPT's
#: constr_mult_init_max; larger ones (a nearly inconsistent linearisation) go to OSQP.
_WARM_MULTIPLIER_CAP = 1e3
# the shift (relative to max(1, max|H_ii|)) of the exact step's Hessian (_SQP._exact_test):
# starts at _EXACT_DELTA, falls tenfold after every exact step down to _EXACT_DELTA_MIN,
# returns to _EXACT_DELTA when an exact step fails
_EXACT_DELTA = 1e-5
_EXACT_DELTA_MIN = 1e-10


def _viol(ce: np.ndarray, ci: np.ndarray) -> float:
    return float(np.sum(np.abs(ce)) + np.sum(np.maximum(-ci, 0.0)))


def _finite(*arrays: Any) -> bool:
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


@dataclasses.dataclass
class _Point:
    x: np.ndarray
    f: float
    g: np.ndarray
    ce: np.ndarray
    ci: np.ndarray
    je: np.ndarray  # CSC data
    ji: np.ndarray
    Je: sp.csc_matrix
    Ji: sp.csc_matrix


@dataclasses.dataclass
class _Step:
    d: np.ndarray
    ye: np.ndarray
    yi: np.ndarray
    z: np.ndarray
    vlin: float
    kind: str  # "qp", "pol", "el"
    dHd: float
    raw: _QPSol | None = None


class _SQP:
    def __init__(self, cnlp: CompiledNLP, params: Any, opts: SQPOptions, t0: float) -> None:
        self.c = cnlp
        self.p = params
        self.o = opts
        self.t0 = t0
        self.n, self.me, self.mi = cnlp.n, cnlp.m_eq, cnlp.m_in
        self.lb, self.ub = cnlp.lb, cnlp.ub
        self.cv_tol = opts.tol if opts.constr_viol_tol is None else opts.constr_viol_tol
        n, me, mi = self.n, self.me, self.mi
        self.bidx = np.flatnonzero(np.isfinite(self.lb) | np.isfinite(self.ub))
        nb = self.bidx.size
        # Hessian layout (upper triangle coordinates)
        self.dense_h = opts.hessian == "bfgs" or opts.convexify == "eigen"
        if self.dense_h:
            ri, cj = np.triu_indices(n)
            order = np.lexsort((ri, cj))
            self.h_r, self.h_c = ri[order], cj[order]
        self.augment = False
        self.banded_pd: _BandedPD | None = None
        if not self.dense_h:
            lay = _hessian_layout(cnlp, bool(opts.augment and (me + mi) > 0))
            self.augment = lay.augment
            self.h_r, self.h_c, self.h_map = lay.h_r, lay.h_c, lay.h_map
            self.sym, self.banded_pd = lay.sym, lay.banded_pd
            self.gram_e, self.gram_i = lay.gram_e, lay.gram_i
        self.h_diag = np.flatnonzero(self.h_r == self.h_c)
        self.h_diag = self.h_diag[np.argsort(self.h_r[self.h_diag])]
        er, ec = _csc_coords(cnlp.jac_eq_pattern)
        ir, ic = _csc_coords(cnlp.jac_in_pattern)
        self.je_rc, self.ji_rc = (er, ec), (ir, ic)
        self.je_pat, self.ji_pat = cnlp.jac_eq_pattern, cnlp.jac_in_pattern
        settings = dict(opts.osqp_settings)
        # normal QP: rows [eq; in; bounded vars]
        a_blocks = [(er, ec), (ir + me, ic), (np.arange(nb) + me + mi, self.bidx)]
        self.qp = _QP(n, me + mi + nb, [(self.h_r, self.h_c)], a_blocks, settings)
        self.nb = nb
        # elastic QP: variables [d, p (me), q (me), t (mi)], rows [eq; in; all vars; slacks]
        ns = 2 * me + mi
        self.ns = ns
        ar = np.arange
        ea_blocks = [
            (er, ec),
            (ir + me, ic),
            (ar(n) + me + mi, ar(n)),
            (ar(me), n + ar(me)),  # -p
            (ar(me), n + me + ar(me)),  # +q
            (me + ar(mi), n + 2 * me + ar(mi)),  # +t
            (me + mi + n + ar(ns), n + ar(ns)),  # slack >= 0
        ]
        self.eqp = _QP(n + ns, me + mi + n + ns, [(self.h_r, self.h_c)], ea_blocks, settings)
        self.aug: dict[str, Any] | None = None
        self.exact: dict[str, Any] | None = None  # see _exact_test / exact_qp
        self.exact_delta = _EXACT_DELTA
        self.exact_fails = 0  # consecutive failed exact attempts (test or QP)
        self.exact_wait = 0  # iterations to skip before the next attempt
        self.shift_run = 0  # consecutive accepted steps whose Hessian was shifted
        self.last_exact = False  # the last accepted step was an exact one
        self.active_sig: Any = None
        self.rho_aug = 0.0
        self.delta_last = 0.0
        self.prox = 0.0
        self.merit_hist: list[tuple[float, float]] = []  # (f, violation) of recent iterates
        self.filter: list[tuple[float, float]] = []  # (theta, f) entries, margins included
        self.theta_max = math.inf  # set from the first iterate (filter line search)
        self.theta_min = 0.0
        self.h_scale = 1.0  # max(1, max|diag H|) of the raw (unconvexified) Hessian
        self.B = np.eye(n) if opts.hessian == "bfgs" else None
        self.penalty = opts.penalty_init
        self.rho_el = 0.0
        self.counts = {
            "qp": 0,
            "elastic": 0,
            "soc": 0,
            "filter_fallback": 0,
            "polished": 0,
            "lp": 0,
            "exact": 0,
            "qp_iter": 0,
            "f_evals": 0,
            "deriv_evals": 0,
            "hess_evals": 0,
        }

    # ------------------------------------------------------------------ helpers
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def remaining(self) -> float:
        return self.o.time_limit - self.elapsed()

    def point(self, x: np.ndarray) -> _Point:
        f, g, ce, ci, je, ji = self.c.eval_derivs(x, self.p)
        self.counts["deriv_evals"] += 1
        Je = CompiledNLP.with_data(self.je_pat, je)
        Ji = CompiledNLP.with_data(self.ji_pat, ji)
        return _Point(x, f, g, ce, ci, je, ji, Je, Ji)

    def fc(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        self.counts["f_evals"] += 1
        return self.c.eval_fc(x, self.p)

    def kkt(self, pt: _Point, ye: np.ndarray, yi: np.ndarray, z: np.ndarray) -> KKTResiduals:
        return kkt_residuals(
            pt.x, pt.g, pt.Je, pt.Ji, pt.ce, pt.ci, ye, yi, z, self.lb, self.ub, self.o.s_max
        )

    def qp_eps(self, kkt: KKTResiduals) -> float:
        """OSQP tolerance: a fraction of the KKT error (tightened as it falls)."""
        o = self.o
        return float(np.clip(o.qp_eps_factor * kkt.error, o.qp_eps_min, o.qp_eps_max))

    # ------------------------------------------------------------------ Hessian
    def hessian_values(
        self, pt: _Point, ye: np.ndarray, yi: np.ndarray, z: np.ndarray, extra_delta: float
    ) -> tuple[np.ndarray, float, Any]:
        """Convexified Hessian: (upper values in the QP layout, delta used, full matrix).

        The full matrix is sparse (scipy CSC) for ``convexify="shift"`` and dense for
        ``"eigen"`` and BFGS. Order of attempts for ``"shift"``: H itself; the augmented
        matrix ``H + rho M`` for increasing rho (see :meth:`_augment_matrix`); then
        ``H + rho_0 M + delta I`` (``rho_0 = 0`` without augmentation) with delta grown
        IPOPT-style from the last successful value until :meth:`is_pd` holds. Every
        candidate is a vector of upper-triangle values on the fixed P layout
        (:class:`_HessianLayout`), so trying one costs a vector sum and a banded
        Cholesky factorisation, no sparse matrix arithmetic. ``extra_delta``
        (retries) is a temporary lower bound on delta and is not remembered. Sets
        ``self.aug`` (the augmentation entering the QP linear term) or None.
        """
        n, o = self.n, self.o
        self.aug = None
        self.exact = None
        if self.B is not None:
            Hb = self.B + extra_delta * np.eye(n) if extra_delta > 0 else self.B
            return Hb[self.h_r, self.h_c].copy(), 0.0, Hb
        data = self.c.eval_hess_upper(pt.x, ye, yi, self.p)
        self.counts["hess_evals"] += 1
        if not _finite(data):
            raise _Failure(Status.NON_FINITE, "non-finite Lagrangian Hessian")
        if o.convexify == "eigen":
            U = CompiledNLP.with_data(self.c.hess_pattern, data)
            Hs = sp.csc_matrix(U + sp.triu(U, k=1, format="csc").T)
            self.h_scale = max(1.0, float(np.max(np.abs(Hs.diagonal()), initial=0.0)))
            w, V = np.linalg.eigh(Hs.toarray())
            floor = o.eigen_floor * max(1.0, float(np.max(np.abs(w))))
            wc = np.maximum(w, floor) + extra_delta
            Hc = (V * wc) @ V.T
            Hc = 0.5 * (Hc + Hc.T)
            return Hc[self.h_r, self.h_c].copy(), float(max(0.0, floor - w.min())), Hc
        # every matrix below is a vector of upper-triangle values in the QP's P layout
        # (the union pattern of H and the augmentation); _SymLayout makes the full
        # matrix where one is needed
        vals = self._layout(data, 0.0)
        dg = self.h_diag
        self.h_scale = max(1.0, float(np.max(np.abs(vals[dg]), initial=0.0)))
        if extra_delta <= 0.0 and self.is_pd(vals):
            return vals, 0.0, self.sym.full(vals)
        if self.augment:
            aug = self._augment_matrix(pt, vals, yi, z)
            if aug is not None:
                mvals, rho0, info = aug
                rho_max = rho0 * o.augment_rho_max
                rho = rho0 if self.rho_aug <= 0 else max(rho0 * 1e-2, self.rho_aug / 10.0)
                rho = min(rho, rho_max)
                while extra_delta <= 0.0:
                    av = vals + rho * mvals
                    if self.is_pd(av):
                        self.rho_aug = rho
                        self.aug = dict(info, rho=rho)
                        return av, 0.0, self.sym.full(av)
                    if rho >= rho_max:
                        break
                    rho = min(10.0 * rho, rho_max)
                if extra_delta <= 0.0 and self.exact_candidate(pt):
                    self._exact_test(pt, vals, rho_max, rho0 * o.augment_rho_exact)
                # the reduced Hessian is indefinite or needs more than rho_max (or extra
                # regularisation is asked for): delta on top of the largest augmentation,
                # so that delta only has to cover the negative curvature left in the null
                # space of J-hat
                vals = vals + rho_max * mvals
                self.aug = dict(info, rho=rho_max)
        # delta shift: IPOPT-like inertia correction on the full matrix
        if self.delta_last == 0.0:
            delta = o.delta_init
        else:
            delta = max(o.delta_min, self.delta_last / 3.0)
        delta = max(delta, extra_delta)
        first = self.delta_last == 0.0
        while True:
            dv = vals.copy()
            dv[dg] += delta
            if self.is_pd(dv):
                break
            delta *= 100.0 if first else 8.0
            if delta > o.delta_max:
                raise _Failure(
                    Status.NON_FINITE, "Hessian could not be convexified (delta > delta_max)"
                )
        if extra_delta <= 0.0:
            self.delta_last = delta
        return dv, delta, self.sym.full(dv)

    def exact_candidate(self, pt: _Point) -> bool:
        """Whether an exact step (:meth:`exact_qp`) may be tried at ``pt``: the warm
        active set is on, a previous QP's multipliers exist and ``pt`` is nearly
        feasible (the same rule as the warm active set's), the shift has persisted (the
        last two steps were shifted) or the last step was exact, and no back-off is
        pending (after ``k`` consecutive failures the next ``min(2^(k-1), 8)`` chances
        are skipped). Each attempt costs a few positive-definiteness tests and possibly
        active-set factorisations: on paper-rigid, attempts at every shifted iteration
        cost 0.6 s of 3.9 s of SQP time (2026-12-21), and on paper-bendable exact steps
        saved no iteration."""
        o = self.o
        if self.exact_wait > 0:
            self.exact_wait -= 1
            return False
        return (
            (self.shift_run >= 2 or self.last_exact)
            and o.warm_active_set
            and o.augment_rho_exact > o.augment_rho_max
            and self.qp.y_last is not None
            and float(np.max(np.abs(pt.ce), initial=0.0)) <= _WARM_VIOLATION
            and float(np.max(-pt.ci, initial=0.0)) <= _WARM_VIOLATION
        )

    def _exact_test(self, pt: _Point, vals: np.ndarray, rho_from: float, rho_to: float) -> None:
        r"""Finsler's test beyond ``augment_rho_max``: sets ``self.exact`` when
        :math:`H + \rho M` is positive definite for some :math:`\rho \le` ``rho_to``
        (tenfold steps from ``rho_from``), i.e. the reduced Hessian on the null space
        of :math:`\hat J` is positive definite although too weakly for an augmentation
        OSQP could use. Here :math:`\hat J` holds the rows of the previous QP's working
        set (its non-zero multipliers): the multiplier estimates can have dropped
        weakly active rows (least squares, sign-constrained, after a shifted step).
        Both matrices carry a small shift :math:`\delta_t` (``exact_delta`` times
        ``h_scale``): directions of zero curvature that no working-set row fixes yet
        (curved-passage: the time scales of straight stretches, whose cost weight
        ``0.1 eps_kappa`` is small and linear, so the delta-shifted QP moves them by
        ``g / delta`` a step towards their speed bounds, 2026-12-21) are then settled
        by the QP itself, which takes them to their bounds. ``exact_delta`` starts at
        ``_EXACT_DELTA`` = 1e-5 and falls tenfold after each exact step (to 1e-10), so
        the convergence becomes superlinear once the working set holds those rows; a
        fixed 1e-8 made the first active-set solves churn (full Newton steps of
        ``g / delta`` along those directions), a fixed 1e-5 or 1e-4 converged only
        linearly (rates ~0.5 and ~0.9 on curved-passage's p = 10 re-solve)."""
        y = self.qp.y_last
        assert y is not None
        me, mi = self.me, self.mi
        act_i = np.flatnonzero(y[me : me + mi] < 0.0)
        yb = y[me + mi :]
        lo_b = self.bidx[yb < 0.0]
        up_b = self.bidx[yb > 0.0]
        mvals, info = self._jhat_matrix(pt, act_i, lo_b, up_b)
        hv = vals.copy()
        hv[self.h_diag] += self.exact_delta * self.h_scale
        rho = rho_from
        while rho < rho_to:
            rho = min(10.0 * rho, rho_to)
            if self.is_pd(hv + rho * mvals):
                self.exact = dict(info, vals=hv, H=self.sym.full(hv))
                return
        self._exact_failed()

    def _exact_failed(self) -> None:
        self.exact_fails += 1
        self.exact_wait = min(2 ** (self.exact_fails - 1), 8)

    def _augment_matrix(
        self, pt: _Point, vals: np.ndarray, yi: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, float, dict[str, Any]] | None:
        r"""Augmented-Lagrangian convexification data :math:`M = \hat J^\top W \hat J`.

        :math:`\hat J` stacks the equality rows and the rows predicted active (inequality
        rows with positive multiplier, bounds with non-zero multiplier) at this *and*
        the previous iteration. The
        equality part is exact for every QP-feasible step; the inequality part only
        when the prediction is right, hence the stability requirement (far from a
        solution a wrong prediction would pull the step onto inactive constraints).
        :math:`W` normalises the rows (:math:`1/\|\hat a_i\|^2`). The QP objective gets
        :math:`\tfrac12\rho\|W^{1/2}(\hat J d + \hat c)\|^2`,
        which vanishes where those constraints are active: neither the QP solution nor
        its multipliers change when the prediction is right, while
        :math:`H + \rho M` is positive definite for large :math:`\rho` whenever the
        reduced Hessian is (Finsler's lemma), so fast local convergence is kept.
        Returns ``(M, rho_0, active-set info)`` with ``rho_0 = max(1, max|diag H|)``, or
        None.
        """
        act_i = np.flatnonzero(yi > 0.0)
        lo_b = np.flatnonzero(z > 0.0)
        up_b = np.flatnonzero(z < 0.0)
        prev = self.active_sig
        self.active_sig = (act_i, lo_b, up_b)
        if prev is None:  # only the (always active) equality rows: exact for any step
            act_i = lo_b = up_b = np.zeros(0, dtype=np.int64)
        else:  # rows predicted active at this and at the previous iteration
            act_i = np.intersect1d(act_i, prev[0])
            lo_b = np.intersect1d(lo_b, prev[1])
            up_b = np.intersect1d(up_b, prev[2])
        mvals, info = self._jhat_matrix(pt, act_i, lo_b, up_b)
        dg = self.h_diag
        if not float(np.max(mvals[dg], initial=0.0)) > 0:
            return None
        rho0 = max(1.0, float(np.max(np.abs(vals[dg]))))
        return mvals, rho0, info

    def _jhat_matrix(
        self, pt: _Point, act_i: np.ndarray, lo_b: np.ndarray, up_b: np.ndarray
    ) -> tuple[np.ndarray, dict[str, Any]]:
        r""":math:`M = \hat J^\top W \hat J` over the equality rows, the inequality rows
        ``act_i`` and the bounds ``lo_b``, ``up_b`` (upper-triangle values in the P
        layout), and the row data (``info``)."""
        assert self.gram_e is not None and self.gram_i is not None
        # rows are normalised (weights w = 1/||row||^2), so every constraint direction
        # gets the same curvature rho: M = sum_i w_i a_i a_i^T
        mv = np.zeros(self.h_r.size)
        w_e = np.zeros(0)
        if self.me:
            w_e = self._row_weights(self.gram_e.row_norms2(pt.je))
            mv += self.gram_e.values(pt.je, w_e)
        w_i = np.zeros(0)
        if act_i.size:
            w_all = self._row_weights(self.gram_i.row_norms2(pt.ji))
            w_i = w_all[act_i]
            mv += self.gram_i.values(pt.ji, w_all, act_i)
        mv[self.h_diag[lo_b]] += 1.0
        mv[self.h_diag[up_b]] += 1.0
        info = {"act_i": act_i, "lo_b": lo_b, "up_b": up_b, "w_e": w_e, "w_i": w_i}
        return mv, info

    @staticmethod
    def _row_weights(nrm2: np.ndarray) -> np.ndarray:
        return np.where(nrm2 > 0, 1.0 / np.maximum(nrm2, 1e-300), 0.0)

    def _layout(self, data: np.ndarray, delta: float) -> np.ndarray:
        """Hessian data (``hess_pattern`` order) placed in the QP's P layout, plus delta*I."""
        vals = np.zeros(self.h_r.size)
        vals[self.h_map] = data
        if delta:
            vals[self.h_diag] += delta
        return vals

    def aug_q(self, pt: _Point, ce: np.ndarray, ci: np.ndarray) -> np.ndarray:
        r"""QP linear-term change :math:`\rho \hat J^\top W \hat c` of the augmentation."""
        if self.aug is None:
            return np.zeros(self.n)
        a = self.aug
        r = pt.Je.T @ (a["w_e"] * ce) if self.me else np.zeros(self.n)
        if a["act_i"].size:
            r = r + pt.Ji[a["act_i"]].T @ (a["w_i"] * ci[a["act_i"]])
        x = pt.x
        lo_b, up_b = a["lo_b"], a["up_b"]
        r[lo_b] -= self.lb[lo_b] - x[lo_b]
        r[up_b] -= self.ub[up_b] - x[up_b]
        return a["rho"] * r

    def is_pd(self, vals: np.ndarray) -> bool:
        """Positive definiteness of the symmetric matrix with upper-triangle values
        ``vals`` (P layout): the banded Cholesky test (:class:`_BandedPD`) where the
        band is narrow, else :meth:`_is_pd`."""
        if not np.all(np.isfinite(vals)):
            return False
        b = self.banded_pd
        if b is not None and b.usable:
            return b(vals)
        return self._is_pd(self.sym.full(vals))

    @staticmethod
    def _is_pd(M: Any) -> bool:
        """Positive definiteness via the pivots of a sparse symmetric LDL^T.

        SuperLU in symmetric mode with a fill-reducing symmetric ordering and forced
        diagonal pivots computes ``P M P^T = L D L^T`` (as ``L U``); M is positive
        definite iff every pivot (the diagonal of U) is positive. Sparse and
        single-threaded, so it scales with the band structure and avoids BLAS
        thread contention.
        """
        import scipy.sparse.linalg as spla

        Ms = sp.csc_matrix(M)
        if not np.all(np.isfinite(Ms.data)):
            return False
        # A positive definite matrix has a positive diagonal. Checking it first is not
        # only cheaper: SuperLU's forced diagonal pivoting on a matrix with a
        # non-positive diagonal entry can call BLAS with an invalid leading dimension
        # (DTRSV / DGEMV "parameter ... had an illegal value", printed on stdout).
        if not np.all(Ms.diagonal() > 0.0):
            return False
        try:
            lu = spla.splu(
                Ms,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError:  # exactly singular pivot
            return False
        piv = lu.U.diagonal()
        return bool(np.all(piv > 0.0) and np.all(np.isfinite(piv)))

    # ------------------------------------------------------------------ QPs
    def _check_qp(self, sol: _QPSol, what: str) -> None:
        if sol.status == _OSQP_TIME_LIMIT:
            raise _Failure(Status.TIME_LIMIT, f"time limit reached inside the {what}")
        if sol.status not in (_OSQP_SOLVED, _OSQP_SOLVED_INACCURATE):
            # unbounded / non-convex verdicts: a more regularised Hessian may cure them;
            # so may it ADMM running out of iterations (after its own retry with 4x the
            # budget), but that costs 5x qp_max_iter ADMM iterations a time: twice at most
            max_iter = sol.status == _OSQP_MAX_ITER
            retry = max_iter or sol.status in _OSQP_DUAL_INFEASIBLE or sol.status == _OSQP_NON_CVX
            raise _Failure(
                Status.QP_FAILURE,
                f"OSQP {what}: status '{sol.status_str}'",
                retry,
                retry_limit=2 if max_iter else 4,
            )
        if not _finite(sol.x, sol.y):
            raise _Failure(Status.QP_FAILURE, f"OSQP {what}: non-finite solution")

    def _run(
        self,
        qp: _QP,
        pvals: np.ndarray,
        q: np.ndarray,
        avals: np.ndarray,
        l: np.ndarray,
        u: np.ndarray,
        eps: float,
        polish: bool,
        what: str,
        active_set_first: bool = False,
    ) -> _QPSol:
        rem = self.remaining()
        if rem <= 0:
            raise _Failure(Status.TIME_LIMIT, f"time limit reached before the {what}")
        try:
            sol = qp.solve(
                pvals,
                q,
                avals,
                l,
                u,
                eps=eps,
                max_iter=self.o.qp_max_iter,
                time_limit=min(rem, 1e10),
                polish=polish,
                active_set_first=active_set_first,
            )
            if sol.status == _OSQP_MAX_ITER:  # one retry, continuing from the ADMM state
                sol = qp.solve(
                    pvals,
                    q,
                    avals,
                    l,
                    u,
                    eps=eps,
                    max_iter=4 * self.o.qp_max_iter,
                    time_limit=min(max(self.remaining(), 1e-3), 1e10),
                    polish=polish,
                    warm=False,
                )
        except Exception as e:  # OSQPException, ValueError from bad data, ...
            msg = f"OSQP {what} raised {type(e).__name__}: {e}"
            code = e.args[0] if e.args else None
            raise _Failure(Status.QP_FAILURE, msg, retry=code == 4) from e  # 4: non-convex
        self.counts["qp_iter"] += sol.iters
        return sol

    def _lin_viol(
        self, pt: _Point, d: np.ndarray, ce: np.ndarray | None = None, ci: np.ndarray | None = None
    ) -> float:
        ce = pt.ce if ce is None else ce
        ci = pt.ci if ci is None else ci
        return _viol(ce + pt.Je @ d, ci + pt.Ji @ d)

    def _qp_data(
        self, pt: _Point, ce: np.ndarray | None, ci: np.ndarray | None
    ) -> tuple[np.ndarray, ...]:
        """(c_eq, c_in, A values, l, u) of the normal QP at ``pt``; rows [eq; in; bounds],
        with the constants ``ce``, ``ci`` (default: the point's)."""
        ce = pt.ce if ce is None else ce
        ci = pt.ci if ci is None else ci
        x, b = pt.x, self.bidx
        avals = np.concatenate([pt.je, pt.ji, np.ones(self.nb)])
        lo = np.concatenate([-ce, -ci, self.lb[b] - x[b]])
        hi = np.concatenate([-ce, np.full(self.mi, np.inf), self.ub[b] - x[b]])
        return ce, ci, avals, lo, hi

    def solve_qp(
        self,
        pt: _Point,
        pvals: np.ndarray,
        Hd: Any,
        eps: float,
        ce: np.ndarray | None = None,
        ci: np.ndarray | None = None,
        polish: bool | None = None,
    ) -> tuple[_Step | None, _Step | None, _QPSol]:
        """Normal QP. Returns (unpolished step, polished step or None, raw solution)."""
        ce, ci, avals, lo, hi = self._qp_data(pt, ce, ci)
        pol = self.o.polish if polish is None else polish
        q = pt.g + self.aug_q(pt, ce, ci)
        # the warm active set only near feasibility (the local phase, where the active
        # set settles); far from it OSQP's statuses drive elastic mode and the
        # infeasibility test as before
        first = (
            self.o.warm_active_set
            and float(np.max(np.abs(ce), initial=0.0)) <= _WARM_VIOLATION
            and float(np.max(-ci, initial=0.0)) <= _WARM_VIOLATION
        )
        sol = self._run(self.qp, pvals, q, avals, lo, hi, eps, pol, "QP", first)
        self.counts["qp"] += 1
        if sol.status in _OSQP_PRIMAL_INFEASIBLE or sol.status == _OSQP_MAX_ITER:
            # infeasible, or so ill-conditioned (nearly inconsistent) that ADMM stalls:
            # the caller switches to the elastic QP
            return None, None, sol
        self._check_qp(sol, "QP")

        s_u = self._step(pt, sol, sol.x, sol.y, "qp", Hd, ce, ci)
        s_p = None
        if sol.x_pol is not None and sol.y_pol is not None and _finite(sol.x_pol, sol.y_pol):
            s_p = self._step(pt, sol, sol.x_pol, sol.y_pol, "pol", Hd, ce, ci)
        return s_u, s_p, sol

    def _step(
        self,
        pt: _Point,
        sol: _QPSol,
        dx: np.ndarray,
        y: np.ndarray,
        kind: str,
        Hd: Any,
        ce: np.ndarray,
        ci: np.ndarray,
    ) -> _Step:
        """A normal QP's step from its solution ``(dx, y)`` (OSQP signs, rows [eq; in;
        bounds]): multipliers in the NLP's convention, linearised violation, d^T H d."""
        me, mi = self.me, self.mi
        z = np.zeros(self.n)
        z[self.bidx] = -y[me + mi :]
        return _Step(
            dx,
            -y[:me],
            -y[me : me + mi],
            self._clean_z(z),
            self._lin_viol(pt, dx, ce, ci),
            kind,
            float(dx @ (Hd @ dx)),
            sol,
        )

    def exact_qp(
        self,
        pt: _Point,
        pvals: np.ndarray,
        Hd: Any,
        ce: np.ndarray | None = None,
        ci: np.ndarray | None = None,
        adapt: bool = True,
    ) -> _Step | None:
        r"""The QP with the Hessian shifted only by :math:`\delta_t`, solved by the
        active-set iteration alone (:meth:`_QP.active_set_only`), when
        :meth:`_exact_test` found :math:`H + \delta_t I + \rho M` positive definite;
        None when it does not verify. With ``adapt`` (not for second-order
        corrections) the outcome moves ``exact_delta``.

        A verified KKT point ``d`` of that QP at which every row of :math:`\hat J`
        (equalities, predicted active inequalities and bounds) holds with equality is
        also a KKT point of the QP with :math:`H + \rho M` and the augmentation's linear
        term (that term's gradient :math:`\rho \hat J^\top W (\hat J d + \hat c)`
        vanishes there), which is convex: ``d`` is its unique minimiser, the SQP step
        that the augmentation would give if OSQP could take that :math:`\rho`. Without
        it, the iteration would add :math:`\delta I` and converge only linearly (rate
        about :math:`\delta / (\delta + \sigma)`, :math:`\sigma` the weakest reduced
        curvature): curved-passage's p = 10 re-solve crept at KKT error ~2e-6 for 150
        iterations with delta ~3e-3 (2026-12-21). ``pvals`` (the QP layout of
        :math:`H`, plus the proximal term if any) and ``Hd`` come from the caller.
        """
        ex = self.exact
        if ex is None:
            return None
        ce, ci, avals, lo, hi = self._qp_data(pt, ce, ci)
        x = pt.x
        sol = self.qp.active_set_only(pvals, pt.g, avals, lo, hi)
        # a verified solution that is no long step along weak curvature (not a Newton
        # step), with every row of J-hat active at d (the equality rows are, by the
        # verification)
        ok = sol is not None and float(np.max(np.abs(sol.x), initial=0.0)) <= max(
            1.0, float(np.max(np.abs(x), initial=0.0))
        )
        if ok:
            assert sol is not None
            d = sol.x
            act_i, lo_b, up_b = ex["act_i"], ex["lo_b"], ex["up_b"]
            r = np.concatenate(
                [
                    ci[act_i] + pt.Ji[act_i] @ d if act_i.size else np.zeros(0),
                    d[lo_b] - (self.lb[lo_b] - x[lo_b]),
                    d[up_b] - (self.ub[up_b] - x[up_b]),
                ]
            )
            scale = 1.0 + float(np.max(np.abs(np.concatenate([ce, ci])), initial=0.0))
            ok = float(np.max(np.abs(r), initial=0.0)) <= 1e-9 * scale
        if not ok:
            if adapt:
                self.exact_delta = _EXACT_DELTA
                self._exact_failed()
            return None
        assert sol is not None
        self.qp.accept(sol)
        if adapt:
            self.counts["exact"] += 1
            self.exact_fails = 0
            self.exact_delta = max(_EXACT_DELTA_MIN, 0.1 * self.exact_delta)
        return self._step(pt, sol, sol.x, sol.y, "ex", Hd, ce, ci)

    def _elastic_data(self, pt: _Point, rho: float, trust: float | None) -> tuple[Any, ...]:
        n, me, mi, ns = self.n, self.me, self.mi, self.ns
        x = pt.x
        avals = np.concatenate(
            [pt.je, pt.ji, np.ones(n), -np.ones(me), np.ones(me), np.ones(mi), np.ones(ns)]
        )
        dl, du = self.lb - x, self.ub - x
        if trust is not None:
            dl, du = np.maximum(dl, -trust), np.minimum(du, trust)
        lo = np.concatenate([-pt.ce, -pt.ci, dl, np.zeros(ns)])
        hi = np.concatenate([-pt.ce, np.full(mi, np.inf), du, np.full(ns, np.inf)])
        gq = pt.g + self.aug_q(pt, pt.ce, pt.ci) if trust is None else np.zeros(n)
        q = np.concatenate([gq, np.full(ns, rho)])
        return q, avals, lo, hi

    def solve_elastic(
        self, pt: _Point, pvals: np.ndarray, Hd: Any, eps: float, v0: float, chi: float
    ) -> _Step:
        """Elastic (l1-relaxed) QP; rho grows tenfold until the linearised violation drops
        by 10% of the first-order achievable decrease ``chi`` (or rho reaches its cap)."""
        n, me, mi = self.n, self.me, self.mi
        rho = min(max(self.penalty, self.rho_el, 10.0), self.o.elastic_penalty_max)
        best: _Step | None = None
        while True:
            q, avals, lo, hi = self._elastic_data(pt, rho, None)
            try:
                sol = self._run(self.eqp, pvals, q, avals, lo, hi, eps, False, "elastic QP")
                self.counts["elastic"] += 1
                self._check_qp(sol, "elastic QP")
            except _Failure as e:
                if e.status is Status.TIME_LIMIT:
                    raise
                if best is None:
                    # a penalty carried over from earlier iterations can be too large
                    # for ADMM at a nearly degenerate point: start once more from the
                    # merit penalty
                    base = min(max(self.penalty, 10.0), self.o.elastic_penalty_max)
                    if rho > base:
                        rho = self.rho_el = base
                        continue
                    raise
                break  # keep the last successful (smaller rho) elastic step
            d = sol.x[:n]
            y = sol.y
            st = _Step(
                d,
                -y[:me],
                -y[me : me + mi],
                -y[me + mi : me + mi + n],
                self._lin_viol(pt, d),
                "el",
                float(d @ (Hd @ d)),
                sol,
            )
            best = st
            self.rho_el = rho
            if v0 - st.vlin >= 0.1 * min(chi, v0) or rho >= self.o.elastic_penalty_max:
                break
            rho = min(10.0 * rho, self.o.elastic_penalty_max)
        best.z = self._clean_z(best.z)
        return best

    def _clean_z(self, z: np.ndarray) -> np.ndarray:
        """Zero the bound multipliers of infinite bounds (ADMM noise on free sides)."""
        return np.where(
            ((z > 0) & ~np.isfinite(self.lb)) | ((z < 0) & ~np.isfinite(self.ub)), 0.0, z
        )

    def huge_multipliers(self, pt: _Point, st: _Step) -> bool:
        """True when the QP multipliers exceed ``elastic_multiplier_threshold`` (scaled)."""
        ymax = max(
            float(np.max(np.abs(st.ye), initial=0.0)), float(np.max(np.abs(st.yi), initial=0.0))
        )
        gmax = float(np.max(np.abs(pt.g), initial=0.0))
        return ymax > self.o.elastic_multiplier_threshold * max(1.0, gmax)

    def criticality(self, pt: _Point, v0: float) -> float:
        r"""Infeasibility criticality :math:`\chi = v(x) - \min_{\|d\|_\infty \le 1} v_{lin}(d)`.

        The LP :math:`\min 1^\top(p + q + t)` s.t. :math:`J_E d - p + q = -c_E`,
        :math:`J_I d + t \ge -c_I`, :math:`p, q, t \ge 0`, within the bounds and the unit
        box, is solved with HiGHS (``scipy.optimize.linprog``): ADMM (OSQP) is slow and
        inaccurate on such degenerate LPs. Returns inf when the LP fails.
        """
        import scipy.optimize

        n, me, mi = self.n, self.me, self.mi
        rem = self.remaining()
        if rem <= 0:
            raise _Failure(Status.TIME_LIMIT, "time limit reached before the infeasibility LP")
        cost = np.concatenate([np.zeros(n), np.ones(2 * me + mi)])
        Z = sp.csr_matrix
        a_eq = b_eq = a_ub = b_ub = None
        if me:
            a_eq = sp.hstack([pt.Je, -sp.identity(me), sp.identity(me), Z((me, mi))], "csr")
            b_eq = -pt.ce
        if mi:
            a_ub = sp.hstack([-pt.Ji, Z((mi, 2 * me)), -sp.identity(mi)], "csr")
            b_ub = pt.ci
        dl = np.maximum(self.lb - pt.x, -1.0)
        du = np.minimum(self.ub - pt.x, 1.0)
        bounds = np.concatenate(
            [np.stack([dl, du], 1), np.tile([0.0, np.inf], (2 * me + mi, 1))], 0
        )
        self.counts["lp"] += 1
        try:
            res = scipy.optimize.linprog(
                cost,
                A_ub=a_ub,
                b_ub=b_ub,
                A_eq=a_eq,
                b_eq=b_eq,
                bounds=bounds,
                method="highs",
                options={"time_limit": float(min(rem, 1e6))},
            )
        except Exception:
            return math.inf
        if res.status != 0 or res.x is None or not _finite(res.x):
            return math.inf
        d = np.clip(res.x[:n], dl, du)
        return max(0.0, v0 - self._lin_viol(pt, d))

    def update_prox(self, alpha: float) -> None:
        """Adaptive proximal weight after a step of length ``alpha`` (see ``proximal``).

        Levenberg-Marquardt-like: times 4 after a short step (alpha < 0.1), divided by 4
        after a full one. It starts at ``1e-4 * h_scale`` only when it is 0: restarting
        there after every short step (it was) threw away the level the full steps had
        decayed it to, and the iterates crept in a sawtooth (each short step followed by
        some eight tiny ones; paper-bendable from perturbed start 4: 946 iterations and
        an OSQP failure, now solved).
        """
        scale = self.h_scale
        if alpha < 0.1:
            start = 1e-4 * scale if self.prox == 0.0 else 0.0
            self.prox = min(max(4.0 * self.prox, start), 1e2 * scale)
        elif alpha == 1.0:
            self.prox = self.prox / 4.0 if self.prox > 1e-8 * scale else 0.0

    # ------------------------------------------------------------------ line search
    def remember(self, pt: _Point) -> None:
        """Record an accepted iterate's (f, l1 violation) for the non-monotone test."""
        self.merit_hist.append((pt.f, _viol(pt.ce, pt.ci)))
        del self.merit_hist[: -self.o.merit_memory]  # validated >= 1

    def merit_ref(self, phi0: float) -> float:
        """Reference merit of the Armijo test: phi0, or the largest recent merit."""
        past = [f + self.penalty * v for f, v in self.merit_hist[:-1]]
        return max([phi0, *past])

    def merit(self, f: float, ce: np.ndarray, ci: np.ndarray) -> float:
        if not (np.isfinite(f) and _finite(ce, ci)):
            return math.inf
        return f + self.penalty * _viol(ce, ci)

    def update_penalty(self, pt: _Point, st: _Step, v0: float) -> float:
        ymax = max(
            float(np.max(np.abs(st.ye), initial=0.0)), float(np.max(np.abs(st.yi), initial=0.0))
        )
        dv = v0 - st.vlin
        gd = float(pt.g @ st.d)
        req = 1.1 * ymax
        if dv > 1e-12 * max(1.0, v0) and gd > 0:
            req = max(req, gd / (0.9 * dv))  # => D phi <= -0.1 nu (v - v_lin) < 0
        if self.o.penalty_update == "powell":
            self.penalty = max(req, 0.5 * (self.penalty + req))
        elif self.penalty < req:
            self.penalty = 1.25 * req
        return gd + self.penalty * (st.vlin - v0)

    def line_search(
        self,
        pt: _Point,
        st: _Step,
        v0: float,
        pvals: np.ndarray,
        Hd: Any,
        eps: float,
        full_only: bool = False,
    ) -> tuple[Any, ...] | None:
        """Returns (alpha, x_new, f, ce, ci, step) or None (rejected)."""
        o = self.o
        dphi = self.update_penalty(pt, st, v0)
        phi0 = pt.f + self.penalty * v0
        phi_ref = self.merit_ref(phi0)
        tiny = abs(dphi) <= 1e2 * np.finfo(float).eps * max(1.0, abs(phi0))
        alpha = 1.0
        while True:
            if self.remaining() <= 0:
                raise _Failure(Status.TIME_LIMIT, "time limit reached in the line search")
            xt = np.clip(pt.x + alpha * st.d, self.lb, self.ub)
            ft, cet, cit = self.fc(xt)
            phit = self.merit(ft, cet, cit)
            if phit <= phi_ref + o.armijo * alpha * min(dphi, 0.0) or (
                tiny
                and alpha == 1.0
                and phit <= phi0 + 1e2 * np.finfo(float).eps * max(1.0, abs(phi0))
            ):
                return alpha, xt, ft, cet, cit, st
            if alpha == 1.0 and o.second_order_correction and st.kind != "el" and np.isfinite(phit):
                soc = self._soc(
                    pt,
                    st,
                    xt,
                    cet,
                    cit,
                    pvals,
                    Hd,
                    eps,
                    lambda f, ce, ci: self.merit(f, ce, ci) <= phi_ref + o.armijo * min(dphi, 0.0),
                )
                if soc is not None:
                    return soc
            if full_only:
                return None
            alpha *= o.backtrack
            if alpha < o.min_alpha:
                return None

    def _soc(
        self,
        pt: _Point,
        st: _Step,
        xt: np.ndarray,
        cet: np.ndarray,
        cit: np.ndarray,
        pvals: np.ndarray,
        Hd: Any,
        eps: float,
        accept: Any,
    ) -> tuple[Any, ...] | None:
        """Second-order correction of a rejected full step: the QP re-solved with
        constants ``c(x + d) - J d``; the corrected point is taken when
        ``accept(f, c_eq, c_in)`` (the caller's merit or filter test) is True."""
        d = xt - pt.x
        if st.kind == "ex":  # pvals is the unconvexified H: never for OSQP
            cand = self.exact_qp(pt, pvals, Hd, cet - pt.Je @ d, cit - pt.Ji @ d, adapt=False)
            s_p = None
        else:
            try:
                s_u, s_p, _ = self.solve_qp(pt, pvals, Hd, eps, cet - pt.Je @ d, cit - pt.Ji @ d)
            except _Failure as e:
                if e.status is Status.TIME_LIMIT:
                    raise
                return None
            cand = s_p if s_p is not None else s_u
        self.counts["soc"] += 1
        if cand is None:
            return None
        xs = np.clip(pt.x + cand.d, self.lb, self.ub)
        fs, ces, cis = self.fc(xs)
        if not accept(fs, ces, cis):
            return None
        # keep the multipliers of the original QP, the step of the corrected one
        return 1.0, xs, fs, ces, cis, dataclasses.replace(st, d=xs - pt.x, kind="soc")

    # ------------------------------------------------------------------ filter
    # IPOPT's constants (Waechter and Biegler 2006, section 2.3)
    _GAMMA_THETA = 1e-5
    _GAMMA_F = 1e-5
    _S_THETA = 1.1
    _S_PHI = 2.3
    _DELTA_SW = 1.0
    _GAMMA_ALPHA = 0.05

    def start_filter(self, theta0: float) -> None:
        self.filter = []
        self.theta_max = 1e4 * max(1.0, theta0)
        self.theta_min = 1e-4 * max(1.0, theta0)

    def _filter_test(
        self, ft: float, tht: float, f0: float, th0: float, gd: float, alpha: float
    ) -> tuple[bool, bool]:
        """(accepted, f-type) for a trial point (f, theta) from (f0, th0), step alpha."""
        if not (np.isfinite(ft) and np.isfinite(tht)) or tht > self.theta_max:
            return False, False
        if any(tht >= th_j and ft >= f_j for th_j, f_j in self.filter):
            return False, False
        switching = gd < 0 and alpha * (-gd) ** self._S_PHI > self._DELTA_SW * th0**self._S_THETA
        armijo = ft <= f0 + self.o.armijo * alpha * gd
        if switching and th0 <= self.theta_min:
            return armijo, True
        ok = tht <= (1.0 - self._GAMMA_THETA) * th0 or ft <= f0 - self._GAMMA_F * th0
        return ok, bool(switching and armijo)

    def filter_line_search(
        self,
        pt: _Point,
        st: _Step,
        v0: float,
        pvals: np.ndarray,
        Hd: Any,
        eps: float,
        full_only: bool = False,
    ) -> tuple[Any, ...] | None:
        """Filter line search (``globalization="filter"``); None when it fails.

        Backtracks from the full step until the trial point is acceptable to the filter
        and makes sufficient progress in the violation theta or the objective (or, when
        the step is a descent direction of f that dominates theta and theta is small,
        the Armijo condition on f: an f-type step). Steps that are not f-type add
        ``((1 - gamma_theta) theta_k, f_k - gamma_f theta_k)`` to the filter. A rejected
        full step gets one second-order correction. It fails below IPOPT's minimal
        step ``alpha_min``; the caller then takes the merit line search (restoration).
        """
        o = self.o
        self.update_penalty(pt, st, v0)  # kept current for the fallback and the table
        gd = float(pt.g @ st.d)
        f0, th0 = pt.f, v0
        ga, gth, gf = self._GAMMA_ALPHA, self._GAMMA_THETA, self._GAMMA_F
        if gd < 0:
            terms = [gth, gf * th0 / -gd]
            if th0 > 0:
                terms.append(self._DELTA_SW * th0**self._S_THETA / (-gd) ** self._S_PHI)
            alpha_min = ga * min(terms)
        else:
            alpha_min = ga * gth
        alpha_min = max(alpha_min, o.min_alpha)

        def filter_accept(fs: float, ces: np.ndarray, cis: np.ndarray) -> bool:  # SOC point
            ths = _viol(ces, cis) if _finite(ces, cis) else math.inf
            ok, ftype = self._filter_test(fs, ths, f0, th0, gd, 1.0)
            if ok:
                self._accept_filter(ftype, f0, th0)
            return ok

        alpha = 1.0
        while True:
            if self.remaining() <= 0:
                raise _Failure(Status.TIME_LIMIT, "time limit reached in the line search")
            xt = np.clip(pt.x + alpha * st.d, self.lb, self.ub)
            ft, cet, cit = self.fc(xt)
            tht = _viol(cet, cit) if _finite(cet, cit) else math.inf
            ok, ftype = self._filter_test(ft, tht, f0, th0, gd, alpha)
            if ok:
                self._accept_filter(ftype, f0, th0)
                return alpha, xt, ft, cet, cit, st
            if (
                alpha == 1.0
                and o.second_order_correction
                and st.kind != "el"
                and np.isfinite(tht)
                and tht >= th0
            ):
                soc = self._soc(pt, st, xt, cet, cit, pvals, Hd, eps, filter_accept)
                if soc is not None:
                    return soc
            if full_only:
                return None
            alpha *= o.backtrack
            if alpha < alpha_min:
                return None

    def _accept_filter(self, ftype: bool, f0: float, th0: float) -> None:
        if not ftype:
            entry = ((1.0 - self._GAMMA_THETA) * th0, f0 - self._GAMMA_F * th0)
            # drop the entries the new one dominates
            self.filter = [e for e in self.filter if not (e[0] >= entry[0] and e[1] >= entry[1])]
            self.filter.append(entry)

    # ------------------------------------------------------------------ multipliers
    def ls_multipliers(
        self, pt: _Point, like: _Step | None = None, cap: float = 1e3
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        r"""Sign-constrained least-squares multiplier estimate.

        Solves :math:`\min \|\nabla f - J_E^\top y_E - J_{I,A}^\top y_{I,A} - z_A\|_2`
        over the equality rows, the inequality rows of an active set A
        (:math:`y_I \ge 0`) and the active bounds (sign-constrained). Without ``like``
        (initialisation, IPOPT-style) A holds the violated or active rows and bounds
        (within 1e-8); with ``like`` (a QP step) A is that QP's active set. Returns None
        when the solve fails or the estimate exceeds ``cap`` in magnitude (IPOPT's
        ``constr_mult_init_max`` = 1e3 for the initialisation).
        """
        n, me, mi = self.n, self.me, self.mi
        ye, yi, z = np.zeros(me), np.zeros(mi), np.zeros(n)
        if like is None:
            act = np.flatnonzero(pt.ci <= 1e-8)
            lo_b = np.flatnonzero(pt.x - self.lb <= 1e-8)
            up_b = np.flatnonzero(self.ub - pt.x <= 1e-8)
        else:
            act = np.flatnonzero(like.yi > 0.0)
            lo_b = np.flatnonzero(like.z > 0.0)
            up_b = np.flatnonzero(like.z < 0.0)
        up_b = np.setdiff1d(up_b, lo_b)
        # A = [J_E^T, J_I[act]^T, I[:, lo_b], -I[:, up_b]] from triplets
        k = me + act.size + lo_b.size + up_b.size
        if k == 0:
            return ye, yi, z
        (er, ec), (ir, ic) = self.je_rc, self.ji_rc
        col_of = np.full(mi, -1, dtype=np.int64)
        col_of[act] = me + np.arange(act.size)
        keep = col_of[ir] >= 0
        o = me + act.size
        A = sp.csc_matrix(
            (
                np.concatenate([pt.je, pt.ji[keep], np.ones(lo_b.size), -np.ones(up_b.size)]),
                (
                    np.concatenate([ec, ic[keep], lo_b, up_b]),
                    np.concatenate([er, col_of[ir[keep]], o + np.arange(lo_b.size + up_b.size)]),
                ),
            ),
            shape=(n, k),
        )
        nonneg = np.concatenate([np.zeros(me, bool), np.ones(A.shape[1] - me, bool)])
        w = _sign_constrained_lstsq(A, pt.g, nonneg, atol=0.1 * self.o.tol)
        if w is None:
            return None
        if not _finite(w) or float(np.max(np.abs(w), initial=0.0)) > cap:
            return None
        ye = w[:me]
        yi[act] = w[me : me + act.size]
        o = me + act.size
        z[lo_b] = w[o : o + lo_b.size]
        z[up_b] = -w[o + lo_b.size :]
        return ye, yi, z

    # ------------------------------------------------------------------ BFGS
    def bfgs_update(self, old: _Point, new: _Point, ye: np.ndarray, yi: np.ndarray) -> None:
        assert self.B is not None
        s = new.x - old.x
        r = (new.g - new.Je.T @ ye - new.Ji.T @ yi) - (old.g - old.Je.T @ ye - old.Ji.T @ yi)
        Bs = self.B @ s
        sBs = float(s @ Bs)
        if not (sBs > 1e-300 and np.isfinite(sBs)):
            return
        sr = float(s @ r)
        th = 1.0
        if sr < self.o.bfgs_damping * sBs:
            th = (1.0 - self.o.bfgs_damping) * sBs / (sBs - sr)
        rb = th * r + (1.0 - th) * Bs
        srb = float(s @ rb)
        if not np.isfinite(srb) or srb <= 0:
            return
        B = self.B - np.outer(Bs, Bs) / sBs + np.outer(rb, rb) / srb
        self.B = 0.5 * (B + B.T)


# ----------------------------------------------------------------------------------------
# Iteration table
# ----------------------------------------------------------------------------------------

_HEADER = (
    f"{'iter':>4} {'objective':>14} {'inf_pr':>9} {'inf_du':>9} {'compl':>9} "
    f"{'||d||':>9} {'alpha':>9} {'lg(dl)':>6} {'qp':>4} {'time[s]':>8}"
)


def _row(h: dict[str, Any]) -> str:
    def e(v: Any) -> str:
        return f"{v:9.2e}" if v is not None and np.isfinite(v) else f"{'-':>9}"

    dl = h.get("delta")
    lg = f"{math.log10(dl):6.1f}" if dl else f"{'-':>6}"
    return (
        f"{h['iter']:4d} {h['f']:14.7e} {e(h['inf_pr'])} {e(h['inf_du'])} {e(h['compl'])} "
        f"{e(h.get('step'))} {e(h.get('alpha'))} {lg} {h.get('qp', '-'):>4} {h['time']:8.3f}"
    )


# ----------------------------------------------------------------------------------------
# Public entry point
# ----------------------------------------------------------------------------------------


def _initial_multipliers(y0: Any, n: int, me: int, mi: int) -> tuple[Any, ...]:
    ye, yi, z = np.zeros(me), np.zeros(mi), np.zeros(n)
    pen = None
    if y0 is None:
        return ye, yi, z, pen
    if isinstance(y0, SolveResult):
        pen = y0.info.get("penalty")
        y0 = y0.multipliers
    parts = tuple(y0)
    if len(parts) not in (2, 3):
        raise ValueError("y0 must be (y_eq, y_in), (y_eq, y_in, z) or a SolveResult")
    ye = np.asarray(parts[0], dtype=np.float64).reshape(-1)
    yi = np.asarray(parts[1], dtype=np.float64).reshape(-1)
    if ye.shape != (me,) or yi.shape != (mi,):
        raise ValueError(f"y0 shapes {ye.shape}, {yi.shape} do not match ({me},), ({mi},)")
    if len(parts) == 3 and parts[2] is not None:
        z = np.asarray(parts[2], dtype=np.float64).reshape(-1)
        if z.shape != (n,):
            raise ValueError(f"y0 bound multipliers must have shape ({n},)")
    if not _finite(ye, yi, z):
        raise ValueError("y0 contains non-finite values")
    return ye.copy(), yi.copy(), z.copy(), pen


def solve(
    nlp: NLP | CompiledNLP,
    x0: Any,
    params: Any = (),
    options: SQPOptions | None = None,
    y0: Any = None,
) -> SolveResult:
    r"""Solve an NLP with SQP (OSQP subproblems); see the module docstring for the method.

    Args:
        nlp: an :class:`NLP` (compiled on first use, cached per object) or a
            :class:`CompiledNLP` from :func:`lpjax.solvers.nlp.compile_nlp`.
        x0: starting point ``(n,)`` (projected into the bounds).
        params: parameter pytree passed to f, c_eq, c_in (traced: new values do not
            recompile).
        options: :class:`SQPOptions`.
        y0: initial multipliers for warm starts: ``(y_eq, y_in)``, ``(y_eq, y_in, z)``
            with ``z = z_lb - z_ub``, or a previous :class:`SolveResult` (its merit
            penalty is reused too). Signs follow
            :math:`\nabla f = J_E^\top y_E + J_I^\top y_I + z`.

    Returns:
        :class:`SolveResult`. ``status`` is SOLVED only if the KKT tolerances hold at
        the returned ``x``; otherwise ``x`` is the best iterate (``best_iterate``).
    """
    o = options if options is not None else SQPOptions()
    cnlp, t_compile = ensure_compiled(nlp, params, x0)
    n = cnlp.n
    x = np.asarray(x0, dtype=np.float64).reshape(-1)
    if x.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {np.shape(x0)}")
    ye, yi, z, pen0 = _initial_multipliers(y0, n, cnlp.m_eq, cnlp.m_in)
    t0 = time.perf_counter()
    S = _SQP(cnlp, params, o, t0)
    if pen0 is not None and np.isfinite(pen0):
        S.penalty = max(S.penalty, float(pen0))
    if y0 is not None:
        S.penalty = max(
            S.penalty, 1.25 * float(np.max(np.abs(np.concatenate([ye, yi])), initial=0.0))
        )
    history: list[dict[str, Any]] = []
    best: dict[str, Any] | None = None
    stall_kind: str | None = None  # "no_progress" or "creep" when STALLED (info["stall"])

    def finish(
        status: Status,
        detail: str,
        k: int,
        pt: _Point | None,
        ye: np.ndarray,
        yi: np.ndarray,
        z: np.ndarray,
        kkt: KKTResiduals | None,
        use_best: bool,
    ) -> SolveResult:
        returned = "solution" if status is Status.SOLVED else "last"
        best_it = k
        if use_best and best is not None:
            pt, ye, yi, z, kkt, best_it = (
                best["pt"],
                best["ye"],
                best["yi"],
                best["z"],
                best["kkt"],
                best["k"],
            )
            returned = "best"
        if pt is None:  # failure before the first evaluation succeeded
            xx = np.clip(np.where(np.isfinite(x), x, 0.0), cnlp.lb, cnlp.ub)
            fv, ce, ci = np.nan, np.full(cnlp.m_eq, np.nan), np.full(cnlp.m_in, np.nan)
            nan = float("nan")
            kkt = KKTResiduals(nan, nan, nan, nan, 1.0, 1.0)
        else:
            xx, fv, ce, ci = pt.x, pt.f, pt.ce, pt.ci
        assert kkt is not None
        msg = status.message
        if detail:
            msg += f" {detail}"
        if status is not Status.SOLVED:
            if returned == "best":
                msg += (
                    f" Returning the best iterate (iteration {best_it}, KKT error "
                    f"{kkt.error:.3e}), not a solution."
                )
            else:
                msg += f" Returning the last iterate (iteration {best_it}), not a solution."
        if o.verbose:
            print(f"SQP: {status.name} after {k} iterations: {msg}")
        info = dict(S.counts)
        info["refined"] = S.qp.n_refined
        info["stall"] = stall_kind if status is Status.STALLED else None
        info["warm_active_set"] = S.qp.n_active_set
        info.update(
            penalty=S.penalty,
            delta=S.delta_last,
            returned=returned,
            elastic_penalty=S.rho_el,
            compile_detail=dict(cnlp.compile_seconds),
        )
        return SolveResult(
            x=np.array(xx),
            f=float(fv),
            y_eq=np.array(ye),
            y_in=np.array(yi),
            z_lb=np.maximum(z, 0.0),
            z_ub=np.maximum(-z, 0.0),
            c_eq=np.array(ce),
            c_in=np.array(ci),
            status=status,
            message=msg,
            iterations=k,
            kkt=kkt,
            solve_seconds=time.perf_counter() - t0,
            compile_seconds=t_compile,
            history=tuple(history),
            best_iterate=returned == "best" and status is not Status.SOLVED,
            best_iteration=best_it,
            solver="sqp",
            info=info,
        )

    # ---- starting point ----
    if not np.all(np.isfinite(x)):
        return finish(Status.NON_FINITE, "x0 contains NaN or inf.", 0, None, ye, yi, z, None, False)
    x = np.clip(x, cnlp.lb, cnlp.ub)
    pt = S.point(x)
    if not (np.isfinite(pt.f) and _finite(pt.g, pt.ce, pt.ci, pt.je, pt.ji)):
        bad = [
            nm
            for nm, v in (
                ("f", pt.f),
                ("grad f", pt.g),
                ("c_eq", pt.ce),
                ("c_in", pt.ci),
                ("J_eq", pt.je),
                ("J_in", pt.ji),
            )
            if not _finite(v)
        ]
        return finish(
            Status.NON_FINITE,
            f"At the starting point: {', '.join(bad)}.",
            0,
            None,
            ye,
            yi,
            z,
            None,
            False,
        )
    S.remember(pt)
    S.start_filter(_viol(pt.ce, pt.ci))
    if o.verbose:
        print(
            f"SQP on '{cnlp.nlp.name}': n={n}, m_eq={S.me}, m_in={S.mi}, "
            f"hessian={o.hessian}, seeds={cnlp.n_seeds}"
        )
        print(_HEADER)

    if y0 is None and o.ls_multipliers:
        init = S.ls_multipliers(pt)
        if init is not None:
            ye, yi, z = init
    k = 0
    extra_delta = 0.0
    tight_qp = False
    retries = 0
    exact_ok = True  # False for a retry after an exact step failed its line search
    last: dict[str, Any] = {"step": None, "alpha": None, "qp": "-", "delta": None}
    progress: list[tuple[float, float]] = []  # (best KKT error, f) after each iteration
    shifts: list[float] = []  # the inertia correction delta of each iteration (0: none)
    it_shift = 0.0
    while True:
        kkt = S.kkt(pt, ye, yi, z)
        if best is None or kkt.error < best["kkt"].error or not np.isfinite(best["kkt"].error):
            best = {"pt": pt, "ye": ye, "yi": yi, "z": z, "kkt": kkt, "k": k}
        if retries == 0:
            progress.append((best["kkt"].error, pt.f))
        if retries == 0:
            h = {
                "iter": k,
                "f": pt.f,
                "inf_pr": kkt.inf_pr,
                "inf_du": kkt.inf_du,
                "compl": kkt.compl,
                "penalty": S.penalty,
                "merit": pt.f + S.penalty * _viol(pt.ce, pt.ci),
                "time": S.elapsed(),
                **last,
            }
            history.append(h)
            if o.verbose:
                print(_row(h))
        if kkt.satisfied(o.tol, S.cv_tol):
            return finish(Status.SOLVED, "", k, pt, ye, yi, z, kkt, False)
        if k >= o.max_iter:
            return finish(
                Status.MAX_ITERATIONS, f"({o.max_iter} iterations).", k, pt, ye, yi, z, kkt, True
            )
        stall: tuple[str, str] | None = None  # (kind, detail)
        w = o.stall_iterations
        if w and len(progress) > w:
            (e_then, f_then), (e_now, f_now) = progress[-1 - w], progress[-1]
            if e_now > 0.5 * e_then and abs(f_now - f_then) <= 1e-10 * max(1.0, abs(f_now)):
                stall = (
                    "no_progress",
                    f"(iterations {k - w} to {k}: best KKT error {e_now:.3e}, objective "
                    f"change {abs(f_now - f_then):.1e}).",
                )
        w = o.creep_iterations
        if stall is None and w and len(shifts) >= w and min(shifts[-w:]) > 0.0:
            (e_then, f_then), (e_now, f_now) = progress[-1 - w], progress[-1]
            df = abs(f_now - f_then)
            med = float(np.median(shifts[-w:]))
            if (
                e_now > 0.5 * e_then
                and df <= o.creep_objective * max(1.0, abs(f_now))
                and med >= o.creep_delta
            ):
                stall = (
                    "creep",
                    f"(creeping: over iterations {k - w} to {k} every Hessian needed the "
                    f"inertia correction (median delta {med:.1e}), best KKT error "
                    f"{e_now:.3e}, objective change {df:.1e}).",
                )
        if stall is not None:
            stall_kind, detail = stall
            return finish(Status.STALLED, detail, k, pt, ye, yi, z, kkt, True)
        if S.remaining() <= 0:
            return finish(
                Status.TIME_LIMIT,
                f"({o.time_limit:g} s) at iteration {k}.",
                k,
                pt,
                ye,
                yi,
                z,
                kkt,
                True,
            )
        Hd = None
        delta = 0.0
        try:
            v0 = _viol(pt.ce, pt.ci)
            pvals, delta, Hd = S.hessian_values(pt, ye, yi, z, extra_delta)
            it_shift = delta
            if S.prox > 0.0 and S.B is None:  # line-search-driven proximal term
                pvals = pvals.copy()
                pvals[S.h_diag] += S.prox
                Hd = Hd + S.prox * (sp.identity(n, format="csc") if sp.issparse(Hd) else np.eye(n))
                delta = delta + S.prox
            eps = o.qp_eps_min if tight_qp else S.qp_eps(kkt)
            s_u = s_p = None
            if S.exact is not None and exact_ok:  # the shift is avoidable: exact step
                ev, He = S.exact["vals"], S.exact["H"]
                if S.prox > 0.0:
                    ev = ev.copy()
                    ev[S.h_diag] += S.prox
                    He = He + S.prox * sp.identity(n, format="csc")
                s_e = S.exact_qp(pt, ev, He)
                if s_e is not None and not S.huge_multipliers(pt, s_e):
                    # (pvals, Hd are then never handed to OSQP: see _soc)
                    s_u, pvals, Hd, delta, it_shift = s_e, ev, He, S.prox, 0.0
                    S.aug = None
            if s_u is None:
                s_u, s_p, _ = S.solve_qp(pt, pvals, Hd, eps)
            if s_u is not None and S.huge_multipliers(pt, s_p if s_p is not None else s_u):
                s_u = s_p = None  # nearly inconsistent linearisation (SNOPT's rule)
            if s_u is None:  # primal infeasible linearisation -> elastic mode
                chi = S.criticality(pt, v0) if v0 > S.cv_tol else math.inf
                if chi <= o.infeasibility_tol * v0:
                    return finish(
                        Status.INFEASIBLE,
                        f"At iteration {k} the linearised constraints are inconsistent and "
                        f"the l1 violation {v0:.3e} cannot be reduced to first order "
                        f"(decrease {chi:.2e} within a unit step).",
                        k,
                        pt,
                        ye,
                        yi,
                        z,
                        kkt,
                        False,
                    )
                s_u = S.solve_elastic(pt, pvals, Hd, eps, v0, chi)
                s_p = None
            # KKT test at the current point with the new multipliers
            for cand in (s_p, s_u):
                if cand is None:
                    continue
                kkt_new = S.kkt(pt, cand.ye, cand.yi, cand.z)
                if kkt_new.satisfied(o.tol, S.cv_tol):
                    history[-1].update(inf_du=kkt_new.inf_du, compl=kkt_new.compl)
                    return finish(
                        Status.SOLVED, "", k, pt, cand.ye, cand.yi, cand.z, kkt_new, False
                    )
            # polished step first (full Armijo line search), else the unpolished one
            res = None
            for cand in (s_p, s_u):
                if cand is None:
                    continue
                pen_before = S.penalty
                full_only = cand.kind == "pol"  # polished: accepted only at the full step
                if o.globalization == "filter":
                    res = S.filter_line_search(pt, cand, v0, pvals, Hd, eps, full_only)
                    if res is None and not full_only:
                        # restoration: the l1 merit line search, then a fresh filter
                        res = S.line_search(pt, cand, v0, pvals, Hd, eps)
                        if res is not None:
                            S.counts["filter_fallback"] += 1
                            S.filter = []
                else:
                    res = S.line_search(pt, cand, v0, pvals, Hd, eps, full_only)
                if res is not None:
                    if cand.kind == "pol":
                        S.counts["polished"] += 1
                    break
                S.penalty = pen_before
            if res is None or (res[0] < 1e-3 and v0 > S.cv_tol):
                chi = S.criticality(pt, v0) if v0 > S.cv_tol else math.inf
                if chi <= o.infeasibility_tol * v0:
                    return finish(
                        Status.INFEASIBLE,
                        f"At iteration {k} the l1 violation {v0:.3e} cannot be reduced to "
                        f"first order (decrease {chi:.2e} within a unit step).",
                        k,
                        pt,
                        ye,
                        yi,
                        z,
                        kkt,
                        False,
                    )
            if res is None:
                # retries without moving: exact QP, then (temporarily) more regularisation
                if retries < 4:
                    retries += 1
                    if s_u is not None and s_u.kind == "ex":
                        exact_ok = False  # the shifted QP's step next (same Hessian)
                        continue
                    if not tight_qp:
                        tight_qp = True
                    elif S.B is not None:
                        S.B = np.eye(n)
                    else:
                        scale = S.h_scale
                        extra_delta = max(10.0 * max(delta, extra_delta), 1e-4 * scale)
                    continue
                raise _Failure(
                    Status.LINE_SEARCH_FAILURE,
                    f"At iteration {k} no step decreased the merit function.",
                )
            alpha, xn, _, _, _, st = res
            new = S.point(xn)
            if not (np.isfinite(new.f) and _finite(new.g, new.ce, new.ci, new.je, new.ji)):
                raise _Failure(
                    Status.NON_FINITE,
                    f"At iteration {k + 1} the gradient or a Jacobian is not finite.",
                )
            ls = None
            if o.multiplier_step == "auto" and delta > 0:
                # the shift contaminates the QP multipliers by O(delta * d): use
                # least-squares multipliers on the QP's active set at the new point
                ls = S.ls_multipliers(new, st, cap=math.inf)
            if ls is not None:
                ye, yi, z = ls
            else:  # "full" (alpha = 1) or "alpha": y + alpha (y_qp - y) (SNOPT-style)
                am = alpha if o.multiplier_step == "alpha" else 1.0
                ye = ye + am * (st.ye - ye)
                yi = yi + am * (st.yi - yi)
                z = z + am * (st.z - z)
            if S.B is not None:
                S.bfgs_update(pt, new, ye, yi)
            last = {
                "step": float(np.max(np.abs(xn - pt.x))),
                "alpha": alpha,
                "qp": st.kind,
                "delta": delta if delta > 0 else None,
                "rho_aug": S.aug["rho"] if S.aug else None,
                "qp_iter": S.counts["qp_iter"],
            }
            if o.proximal and S.B is None:
                S.update_prox(alpha)
            pt = new
            S.remember(pt)
            shifts.append(it_shift)
            S.shift_run = S.shift_run + 1 if it_shift > 0 else 0
            S.last_exact = s_u is not None and s_u.kind == "ex"
            k += 1
            extra_delta = 0.0
            tight_qp = False
            retries = 0
            exact_ok = True
        except _Failure as e:
            if e.retry and retries < e.retry_limit and S.remaining() > 0:
                retries += 1
                scale = S.h_scale
                extra_delta = max(10.0 * max(delta, extra_delta), 1e-4 * scale)
                if S.B is not None:
                    S.B = np.eye(n)
                continue
            detail = (
                e.detail
                if e.detail.startswith("At iteration")
                else (f"At iteration {k}: {e.detail}.")
            )
            return finish(e.status, detail, k, pt, ye, yi, z, kkt, True)
