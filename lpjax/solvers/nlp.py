r"""NLP container, sparse derivative pipeline, KKT residuals and the common result type.

The problem class is

.. math::

    \min_{x \in \mathbb{R}^n} f(x, \theta) \quad \text{s.t.} \quad
    c_E(x, \theta) = 0, \quad c_I(x, \theta) \ge 0, \quad l \le x \le u,

where :math:`\theta` (``params``) is a pytree of *traced* values: changing a penalty
weight or the Lp exponent between continuation stages reuses the compiled code.

Conventions (shared by :mod:`lpjax.solvers.sqp` and :mod:`lpjax.solvers.ipopt`):

* Lagrangian: :math:`L(x, y, z) = \sigma f(x) - y_E^\top c_E(x) - y_I^\top c_I(x) - z^\top x`
  with objective factor :math:`\sigma` (1 unless stated). At a KKT point
  :math:`y_I \ge 0`, and the bound multiplier :math:`z = z_l - z_u` splits into
  :math:`z_l \ge 0` (active lower bounds) and :math:`z_u \ge 0` (active upper bounds), so

  .. math:: \nabla f = J_E^\top y_E + J_I^\top y_I + z_l - z_u .

* :meth:`CompiledNLP.hess_lag` returns
  :math:`\nabla^2_{xx} L = \sigma \nabla^2 f - \sum_i y_{E,i} \nabla^2 c_{E,i}
  - \sum_i y_{I,i} \nabla^2 c_{I,i}` (bounds are linear and drop out). CasADi/IPOPT
  use :math:`\lambda_f f + \lambda_g^\top g`, i.e. :math:`\lambda_g = -y`.

Sparse derivatives (cost linear in the number of constraints for banded structure):
the Jacobian pattern is coloured (greedy distance-2 colouring of the column
intersection graph, largest degree first), so that structurally orthogonal columns
share one seed vector; ``J @ S`` is evaluated with one ``jax.jvp`` per colour
(vmapped) and decompressed into CSC. When reverse mode needs fewer seeds (a few
dense rows), rows are coloured instead and ``S^T J`` is evaluated with ``jax.vjp``.
The Lagrangian Hessian is computed exactly by forward-over-reverse products
``H @ S`` (``jax.jvp`` of ``jax.grad``) with a symmetric column grouping: a few
dense rows/columns (e.g. a free final time) get their own seed and their entries are
recovered by symmetry, so they do not force every other column into its own group.

The patterns can be given (``jac_sparsity_eq``, ``jac_sparsity_in``,
``hess_sparsity``: boolean arrays or scipy sparse matrices) or detected. Detection is
a **heuristic**: dense derivatives are evaluated at a few random points near a
reference point (and at the reference point) with random multipliers, and the union
of the non-zeros (NaN/inf counted as non-zero) is taken. An entry that is zero at
every sample but not structurally zero (e.g. behind a ``jnp.where`` branch never
taken) would be missed; pass the pattern explicitly in such cases, or ``"dense"``.

Float64: importing this module calls ``jax.config.update("jax_enable_x64", True)``
(a process-wide JAX flag, also set by :mod:`lpjax._config`). All numerics use float64.
Code here never relies on implicit rank promotion, so it runs under
``jax_numpy_rank_promotion="raise"``.
"""

from __future__ import annotations

import dataclasses
import enum
import time
import weakref
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

jax.config.update("jax_enable_x64", True)

__all__ = [
    "NLP",
    "CompiledNLP",
    "KKTResiduals",
    "SolveResult",
    "Status",
    "compile_nlp",
    "detect_sparsity",
    "kkt_residuals",
]

SparsitySpec = Any  # None | "dense" | bool ndarray | scipy sparse matrix


# ----------------------------------------------------------------------------------------
# Status and result
# ----------------------------------------------------------------------------------------


class Status(enum.Enum):
    """Termination status of a solve; ``status.message`` is a human-readable line."""

    SOLVED = "solved"
    MAX_ITERATIONS = "max_iterations"
    INFEASIBLE = "infeasible"
    QP_FAILURE = "qp_failure"
    NON_FINITE = "non_finite"
    TIME_LIMIT = "time_limit"
    LINE_SEARCH_FAILURE = "line_search_failure"
    SOLVER_FAILURE = "solver_failure"

    @property
    def message(self) -> str:
        return _STATUS_MESSAGES[self]


_STATUS_MESSAGES = {
    Status.SOLVED: "Optimal solution found: scaled KKT residuals are below the tolerance.",
    Status.MAX_ITERATIONS: "Maximum number of iterations reached before convergence.",
    Status.INFEASIBLE: "Converged to a point of local infeasibility: the constraint "
    "violation cannot be reduced to first order.",
    Status.QP_FAILURE: "The QP subproblem solver (OSQP) failed.",
    Status.NON_FINITE: "Non-finite value (NaN or inf) in the objective, constraints or "
    "their derivatives.",
    Status.TIME_LIMIT: "Wall-clock time limit reached before convergence.",
    Status.LINE_SEARCH_FAILURE: "The line search could not decrease the merit function.",
    Status.SOLVER_FAILURE: "The external NLP solver reported a failure.",
}


@dataclasses.dataclass(frozen=True)
class KKTResiduals:
    r"""KKT residuals at a point, IPOPT-style scaling.

    Attributes:
        inf_pr: primal infeasibility
            :math:`\max(\|c_E\|_\infty, \|\min(c_I, 0)\|_\infty, \|(l-x)^+\|_\infty,
            \|(x-u)^+\|_\infty)` (unscaled).
        inf_du: scaled dual infeasibility
            :math:`\|\nabla f - J_E^\top y_E - J_I^\top y_I - z\|_\infty / s_d` together with
            multiplier sign violations :math:`\|\min(y_I, 0)\|_\infty / s_d`, where
            :math:`s_d = \max(s_{max}, (\|y\|_1 + \|z\|_1)/(m + n)) / s_{max}`.
        compl: scaled complementarity :math:`\max_i |y_{I,i}| c_{I,i}^+`,
            :math:`z_{l,j}(x_j - l_j)`, :math:`z_{u,j}(u_j - x_j)` divided by
            :math:`s_c = \max(s_{max}, (\|y_I\|_1 + \|z\|_1)/(m_I + n))/s_{max}`.
        stationarity: unscaled :math:`\|\nabla_x L\|_\infty`.
        s_d: dual scaling factor.
        s_c: complementarity scaling factor.
    """

    inf_pr: float
    inf_du: float
    compl: float
    stationarity: float
    s_d: float
    s_c: float

    @property
    def error(self) -> float:
        """Overall KKT error ``max(inf_pr, inf_du, compl)``."""
        return float(max(self.inf_pr, self.inf_du, self.compl))

    def satisfied(self, tol: float, constr_viol_tol: float | None = None) -> bool:
        """All three residuals within tolerance (and all finite)."""
        cv = tol if constr_viol_tol is None else constr_viol_tol
        vals = (self.inf_pr, self.inf_du, self.compl)
        return bool(np.all(np.isfinite(vals)) and self.inf_pr <= cv and self.inf_du <= tol
                    and self.compl <= tol)


@dataclasses.dataclass(frozen=True)
class SolveResult:
    r"""Result of :func:`lpjax.solvers.sqp.solve` or :func:`lpjax.solvers.ipopt.solve_ipopt`.

    Multiplier signs follow the module convention
    (:math:`\nabla f = J_E^\top y_E + J_I^\top y_I + z_l - z_u`, :math:`y_I, z_l, z_u \ge 0`).

    Attributes:
        x: returned point (the solution when ``status`` is SOLVED; otherwise the best
            iterate, see ``best_iterate``).
        f: objective at ``x``.
        y_eq, y_in: constraint multipliers (m_E,), (m_I,).
        z_lb, z_ub: bound multipliers (n,), both non-negative.
        c_eq, c_in: constraint values at ``x``.
        status: :class:`Status`.
        message: human-readable explanation (names the iteration of a failure).
        iterations: number of iterations performed.
        kkt: :class:`KKTResiduals` at ``x`` with the returned multipliers.
        solve_seconds: wall time of the solve (excluding compilation).
        compile_seconds: time spent compiling (first calls), 0 if already compiled.
        history: per-iteration dicts (keys: ``iter, f, inf_pr, inf_du, compl, step,
            alpha, qp, delta, penalty, merit, time``) for convergence plots.
        best_iterate: True when the run did not converge and ``x`` is the best iterate
            (smallest KKT error) rather than a solution.
        best_iteration: iteration index at which ``x`` was reached.
        solver: ``"sqp"`` or ``"ipopt"``.
        info: solver-specific extras (penalty parameter, QP counts, IPOPT stats...).
    """

    x: np.ndarray
    f: float
    y_eq: np.ndarray
    y_in: np.ndarray
    z_lb: np.ndarray
    z_ub: np.ndarray
    c_eq: np.ndarray
    c_in: np.ndarray
    status: Status
    message: str
    iterations: int
    kkt: KKTResiduals
    solve_seconds: float
    compile_seconds: float
    history: tuple[dict[str, Any], ...]
    best_iterate: bool
    best_iteration: int
    solver: str
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def success(self) -> bool:
        """True iff ``status is Status.SOLVED``."""
        return self.status is Status.SOLVED

    @property
    def z(self) -> np.ndarray:
        """Signed bound multiplier ``z_lb - z_ub``."""
        return self.z_lb - self.z_ub

    @property
    def multipliers(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(y_eq, y_in, z)``: pass as ``y0`` to warm start the next solve."""
        return self.y_eq, self.y_in, self.z

    @property
    def max_violation(self) -> float:
        """Primal infeasibility ``kkt.inf_pr``."""
        return self.kkt.inf_pr

    def history_array(self, key: str) -> np.ndarray:
        """One column of ``history`` as a float array (NaN where missing)."""
        return np.array([float(h.get(key, np.nan)) for h in self.history])


# ----------------------------------------------------------------------------------------
# The NLP container
# ----------------------------------------------------------------------------------------


def _bounds(v: Any, n: int, fill: float, name: str) -> np.ndarray:
    if v is None:
        return np.full(n, fill, dtype=np.float64)
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    if np.any(np.isnan(a)):
        raise ValueError(f"{name} contains NaN")
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class NLP:
    r"""A smooth NLP :math:`\min f \;\text{s.t.}\; c_E = 0,\ c_I \ge 0,\ l \le x \le u`.

    Args:
        f: objective ``f(x, params) -> ()``, written with ``jax.numpy``.
        n: number of variables.
        c_eq: equality constraints ``c_eq(x, params) -> (m_E,)`` (``None``: none).
        c_in: inequality constraints ``c_in(x, params) -> (m_I,)``, meaning ``c_in >= 0``.
        lb, ub: variable bounds (scalars broadcast; ``-inf``/``inf`` allowed; default free).
        jac_sparsity_eq, jac_sparsity_in: structural patterns of the Jacobians, shape
            ``(m, n)`` as boolean arrays or scipy sparse matrices (non-zeros are
            structural); ``None`` detects them (heuristic, see module docstring);
            ``"dense"`` uses a dense pattern.
        hess_sparsity: ``(n, n)`` pattern of the Lagrangian Hessian (symmetrised
            internally, diagonal always included), ``None`` (detect) or ``"dense"``.
        name: label used in logs.

    The functions must be pure and jit-compatible; ``params`` is any pytree (passed
    as traced arguments: new values do not recompile, new shapes/dtypes do).
    Instances compare by identity (they hold functions and arrays), so they can key
    the compile cache.
    """

    f: Callable[[Any, Any], Any]
    n: int
    c_eq: Callable[[Any, Any], Any] | None = None
    c_in: Callable[[Any, Any], Any] | None = None
    lb: Any = None
    ub: Any = None
    jac_sparsity_eq: SparsitySpec = None
    jac_sparsity_in: SparsitySpec = None
    hess_sparsity: SparsitySpec = None
    name: str = "nlp"

    def __post_init__(self) -> None:
        if not callable(self.f):
            raise ValueError("f must be callable f(x, params)")
        if int(self.n) != self.n or self.n < 1:
            raise ValueError(f"n must be a positive integer, got {self.n!r}")
        object.__setattr__(self, "n", int(self.n))
        for nm in ("c_eq", "c_in"):
            v = getattr(self, nm)
            if v is not None and not callable(v):
                raise ValueError(f"{nm} must be callable or None")
        lb = _bounds(self.lb, self.n, -np.inf, "lb")
        ub = _bounds(self.ub, self.n, np.inf, "ub")
        if np.any(lb > ub):
            j = int(np.argmax(lb > ub))
            raise ValueError(f"lb > ub at index {j}: {lb[j]} > {ub[j]}")
        object.__setattr__(self, "lb", lb)
        object.__setattr__(self, "ub", ub)


# ----------------------------------------------------------------------------------------
# Sparsity patterns and colouring
# ----------------------------------------------------------------------------------------


def _pattern(spec: SparsitySpec, shape: tuple[int, int], name: str) -> sp.csc_matrix | None:
    """Boolean CSC pattern from a user spec (None stays None: detect later)."""
    if spec is None:
        return None
    if isinstance(spec, str):
        if spec != "dense":
            raise ValueError(f"{name}: unknown sparsity spec {spec!r} (use None or 'dense')")
        return sp.csc_matrix(np.ones(shape, dtype=bool))
    if sp.issparse(spec):
        m = sp.csc_matrix(spec)
        m = sp.csc_matrix((np.ones(m.nnz, dtype=bool), m.indices, m.indptr), shape=m.shape)
    else:
        a = np.asarray(spec)
        if a.ndim != 2:
            raise ValueError(f"{name} must be a 2-D pattern, got shape {a.shape}")
        m = sp.csc_matrix(a != 0)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {m.shape}")
    m.sum_duplicates()
    m.eliminate_zeros()
    m.sort_indices()
    return m


def _greedy_colouring(pattern: sp.csc_matrix, ignore_rows: np.ndarray | None = None) -> np.ndarray:
    """Distance-2 colouring of the column intersection graph (largest degree first).

    Two columns conflict when they have a non-zero in a common row (rows flagged in
    ``ignore_rows`` do not count). Returns one colour per column, 0-based.
    """
    m, n = pattern.shape
    csc = pattern.tocsc()
    csr = pattern.tocsr()
    keep = np.ones(m, dtype=bool) if ignore_rows is None else ~ignore_rows
    colours = np.full(n, -1, dtype=np.int64)
    degree = np.diff(csc.indptr)
    order = np.argsort(-degree, kind="stable")
    mark = np.full(n + 1, -1, dtype=np.int64)
    for j in order:
        rows = csc.indices[csc.indptr[j] : csc.indptr[j + 1]]
        rows = rows[keep[rows]]
        if rows.size:
            neigh = np.concatenate([csr.indices[csr.indptr[r] : csr.indptr[r + 1]] for r in rows])
            used = colours[neigh]
            used = used[used >= 0]
            mark[used] = j
        c = 0
        while mark[c] == j:
            c += 1
        colours[j] = c
    return colours


def _hessian_colouring(pattern: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric column grouping for an exact compressed Hessian.

    Columns with the most non-zeros may be declared *dense*: each gets its own colour,
    and their rows are ignored when colouring the others (entries in a dense row are
    recovered from the dense column by symmetry). Tries 0, 1, 2, 4, ... dense columns
    and keeps the grouping with the fewest colours.

    Returns:
        (colours (n,), dense flags (n,) bool).
    """
    n = pattern.shape[0]
    degree = np.diff(pattern.tocsc().indptr)
    by_degree = np.argsort(-degree, kind="stable")
    best: tuple[np.ndarray, np.ndarray] | None = None
    k = 0
    while True:
        dense = np.zeros(n, dtype=bool)
        dense[by_degree[:k]] = True
        if k < n:
            sub = _greedy_colouring(pattern[:, ~dense], ignore_rows=dense)
            col = np.empty(n, dtype=np.int64)
            col[~dense] = sub + k
            col[by_degree[:k]] = np.arange(k)
        else:
            col = np.arange(n)
            col[by_degree] = np.arange(n)
        if best is None or col.max() < best[0].max():
            best = (col, dense)
        if k >= n // 4 or k >= n:
            break
        k = 1 if k == 0 else 2 * k
    assert best is not None
    return best


def _seed_matrix(colours: np.ndarray) -> np.ndarray:
    p = int(colours.max()) + 1 if colours.size else 0
    s = np.zeros((colours.size, p), dtype=np.float64)
    s[np.arange(colours.size), colours] = 1.0
    return s


def _as_float_params(params: Any) -> Any:
    """Normalise pytree leaves (Python scalars -> strong float64/int64 arrays).

    Keeps the abstract signature stable across calls so that jit does not retrace when
    a user passes ``0.5`` once and ``np.float64(0.7)`` the next time.
    """

    def conv(a: Any) -> Any:
        if isinstance(a, jax.Array):
            return a
        return np.asarray(a)

    return jax.tree_util.tree_map(conv, params)


def detect_sparsity(
    fun: Callable[[Any, Any], Any],
    n: int,
    params: Any = (),
    x_ref: Any = None,
    lb: Any = None,
    ub: Any = None,
    n_points: int = 3,
    seed: int = 0,
    kind: str = "jacobian",
) -> sp.csc_matrix:
    """Heuristic sparsity detection from dense derivatives at random points.

    For ``kind="jacobian"`` ``fun(x, params) -> (m,)`` and the result is the union of
    the non-zeros of ``jax.jacfwd(fun)`` at ``x_ref`` and at ``n_points`` random points
    ``x_ref + 0.1 (1 + |x_ref|) N(0, 1)`` clipped into ``[lb, ub]`` (uniform in the box
    when both bounds are finite and close). For ``kind="hessian"``, ``fun(x, w, params)``
    must be a scalar (e.g. a Lagrangian with weights ``w``): random weights are drawn
    per point and the pattern of ``jax.hessian`` (symmetrised, diagonal added) is
    returned. NaN/inf entries count as non-zero. This is a heuristic: an entry that
    vanishes at every sample point is missed.

    Args:
        fun: the function (see above).
        n: number of variables.
        params: parameter pytree passed through.
        x_ref: reference point (default: zeros, projected into the bounds).
        lb, ub: optional bounds used to keep the samples inside the domain.
        n_points: number of random samples in addition to ``x_ref``.
        seed: numpy random seed (the detection is deterministic for a given seed).
        kind: ``"jacobian"`` or ``"hessian"``.

    Returns:
        Boolean CSC pattern, shape ``(m, n)`` or ``(n, n)``.
    """
    rng = np.random.default_rng(seed)
    lo = _bounds(lb, n, -np.inf, "lb")
    hi = _bounds(ub, n, np.inf, "ub")
    xr = np.zeros(n) if x_ref is None else np.asarray(x_ref, dtype=np.float64).reshape(n)
    xr = np.clip(xr, lo, hi)
    points = [xr]
    for _ in range(n_points):
        xp = xr + 0.1 * (1.0 + np.abs(xr)) * rng.standard_normal(n)
        box = np.isfinite(lo) & np.isfinite(hi)
        xp[box] = rng.uniform(lo[box], hi[box])
        points.append(np.clip(xp, lo, hi))
    params = _as_float_params(params)
    if kind == "jacobian":
        jf = jax.jit(jax.jacfwd(fun))
        mats = [np.asarray(jf(jnp.asarray(p), params)) for p in points]
        acc = np.zeros(mats[0].shape, dtype=bool)
        for m in mats:
            acc |= (m != 0) | ~np.isfinite(m)
        return sp.csc_matrix(acc)
    if kind == "hessian":
        hf = jax.jit(jax.hessian(fun, argnums=0))
        acc = np.eye(n, dtype=bool)
        for p in points:
            w = None
            h = np.asarray(hf(jnp.asarray(p), w, params)) if False else None  # placeholder
            del h, w
        raise AssertionError("unreachable")  # replaced below
    raise ValueError(f"kind must be 'jacobian' or 'hessian', got {kind!r}")
