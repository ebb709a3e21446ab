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

Problems made of many small local terms (each a function of a few coordinates that
are affine in ``x``, like a trajectory transcription's per-node constraints) can
instead supply them as :class:`LocalConstraints` and :class:`LocalHessian`: dense
blocks in the local coordinates, computed batched, scattered into the CSC data. Their
cost does not depend on the number of colours, and the compiled programs are small.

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
    "LocalConstraints",
    "LocalHessian",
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
    STALLED = "stalled"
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
    Status.STALLED: "The iterates stopped making progress: over the stall window the "
    "objective (almost) did not change and the KKT error did not halve.",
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
        return bool(
            np.all(np.isfinite(vals))
            and self.inf_pr <= cv
            and self.inf_du <= tol
            and self.compl <= tol
        )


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
class LocalHessian:
    r"""A Lagrangian made of many small local terms, for an exact Hessian at low cost.

    The Lagrangian (the sign convention of the module docstring) is split as

    .. math::

        L(x) = L_{\text{rest}}(x) + \sum_{g} \sum_{k=1}^{K_g} \ell_{g,k}(z_{g,k}),
        \qquad z_{g,k,a} = \sum_{s} w_{g,k,a,s}\, x_{i_{g,k,a,s}} + \text{const},

    in families ``g`` of terms, each :math:`\ell_{g,k}` a function of ``d_g`` local
    coordinates :math:`z_{g,k}` that are *affine* in :math:`x` (e.g. B-spline values
    at one collocation node and that node's auxiliary variables). Then

    .. math::

        \nabla^2 L = \nabla^2 L_{\text{rest}}
        + \sum_{g,k} A_{g,k}^\top \nabla^2 \ell_{g,k}(z_{g,k}) A_{g,k} ,

    where :math:`A_{g,k}` holds the weights :math:`w`. ``blocks`` returns the small
    dense Hessians :math:`\nabla^2 \ell_{g,k}` (e.g. ``jax.vmap(jax.hessian(...))``:
    ``d_g`` products of one small function, batched over ``k``), which are scattered
    into the sparse pattern; :math:`\nabla^2 L_{\text{rest}}` (if any) is compressed
    as usual, with the colouring of its own pattern. The cost no longer grows with
    the number of colours of the whole Hessian (75 for paper-rigid, 267 for
    curved-passage), and the compiled program is a few small vmapped Hessians.

    Attributes:
        blocks: ``blocks(x, y_eq, y_in, sigma, params)`` -> a tuple of arrays
            ``(K_g, d_g, d_g)``, the Hessians of the local terms with respect to their
            own coordinates, one array per family.
        index: tuple of ``(K_g, d_g, r_g)`` int arrays, the variable behind each
            coefficient (``-1``: none, i.e. a constant or padding).
        weight: tuple of ``(K_g, d_g, r_g)`` float arrays, the coefficients :math:`w`.
        rest: ``rest(x, y_eq, y_in, sigma, params) -> ()``, the Lagrangian without the
            local terms (with its objective factor and multiplier signs), or ``None``
            when the local terms are the whole Lagrangian.
        rest_sparsity: ``(n, n)`` pattern of the Hessian of ``rest`` (with ``rest``).
    """

    blocks: Callable[..., Any]
    index: tuple[np.ndarray, ...]
    weight: tuple[np.ndarray, ...]
    rest: Callable[..., Any] | None = None
    rest_sparsity: SparsitySpec = None


@dataclasses.dataclass(frozen=True, eq=False)
class LocalConstraints:
    r"""Constraints made of small local blocks, for cheap exact sparse Jacobians.

    As in :class:`LocalHessian`, each family ``g`` of blocks has local coordinates
    :math:`z_{g,k} = A_{g,k} x + \text{const}` (``index``, ``weight``), and block
    ``k`` computes ``R_g`` constraint rows as a function of :math:`z_{g,k}` alone, with
    their small dense Jacobian :math:`\partial c / \partial z` (e.g. ``jax.jacfwd``:
    ``d_g`` tangents, batched over ``k``); the sparse Jacobian is
    :math:`(\partial c / \partial z) A`, scattered into the CSC patterns. Together the
    blocks must produce every row of ``[c_eq; c_in]`` exactly once; ``c_eq`` and
    ``c_in`` themselves are still used for the values alone (``fc``).

    Attributes:
        blocks: ``blocks(x, params)`` -> a tuple, per family, of ``(values (K_g, R_g),
            jacobian (K_g, R_g, d_g))``.
        index, weight: tuples of ``(K_g, d_g, r_g)`` arrays (see :class:`LocalHessian`).
        rows: tuple of ``(K_g, R_g)`` int arrays: the row of each block output in the
            stacked ``[c_eq; c_in]`` (``0 .. m_eq + m_in - 1``).
        structure: tuple of ``(R_g, d_g)`` bool arrays: which local coordinates each
            row of a block depends on (the others are structural zeros, left out of
            the sparse pattern).
    """

    blocks: Callable[..., Any]
    index: tuple[np.ndarray, ...]
    weight: tuple[np.ndarray, ...]
    rows: tuple[np.ndarray, ...]
    structure: tuple[np.ndarray, ...]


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
        local_hessian: optional :class:`LocalHessian`, the Lagrangian's split into
            local terms (``hess_sparsity`` must then be given and cover both parts);
            ``None`` compresses the whole Hessian.
        local_constraints: optional :class:`LocalConstraints`, the constraints as
            local blocks (both Jacobian patterns must then be given); ``None``
            compresses the Jacobians.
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
    local_hessian: LocalHessian | None = None
    local_constraints: LocalConstraints | None = None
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
        lh = self.local_hessian
        if lh is not None:
            if not isinstance(lh, LocalHessian):
                raise ValueError("local_hessian must be a LocalHessian or None")
            if self.hess_sparsity is None:
                raise ValueError("local_hessian needs an explicit hess_sparsity")
            if len(lh.index) != len(lh.weight):
                raise ValueError("local_hessian.index and .weight: one array per family")
            for g, (idx, w) in enumerate(zip(lh.index, lh.weight, strict=True)):
                idx, w = np.asarray(idx), np.asarray(w)
                if idx.ndim != 3 or w.shape != idx.shape:
                    raise ValueError(
                        f"local_hessian.index[{g}] and .weight[{g}] must have the same "
                        f"shape (K, d, r), got {idx.shape} and {w.shape}"
                    )
                if idx.size and (idx.min() < -1 or idx.max() >= self.n):
                    raise ValueError(
                        f"local_hessian.index[{g}]: entries must lie in [-1, {self.n})"
                    )
            if (lh.rest is None) != (lh.rest_sparsity is None):
                raise ValueError("local_hessian: give rest and rest_sparsity together")
        lc = self.local_constraints
        if lc is not None:
            if not isinstance(lc, LocalConstraints):
                raise ValueError("local_constraints must be a LocalConstraints or None")
            if self.jac_sparsity_eq is None or self.jac_sparsity_in is None:
                raise ValueError("local_constraints needs explicit Jacobian sparsity patterns")
            fams = (lc.index, lc.weight, lc.rows, lc.structure)
            if len({len(f) for f in fams}) != 1:
                raise ValueError("local_constraints: index, weight, rows, structure per family")
            for g, (idx, w, rw, st) in enumerate(zip(*fams, strict=True)):
                idx, w, rw, st = (np.asarray(a) for a in (idx, w, rw, st))
                if idx.ndim != 3 or w.shape != idx.shape:
                    raise ValueError(
                        f"local_constraints.index[{g}] and .weight[{g}] must have the same "
                        f"shape (K, d, r), got {idx.shape} and {w.shape}"
                    )
                if rw.shape[:1] != idx.shape[:1] or st.shape != (rw.shape[1], idx.shape[1]):
                    raise ValueError(
                        f"local_constraints family {g}: rows (K, R) = {rw.shape} and "
                        f"structure (R, d) = {st.shape} do not fit index (K, d, r) = "
                        f"{idx.shape}"
                    )
                if idx.size and (idx.min() < -1 or idx.max() >= self.n):
                    raise ValueError(
                        f"local_constraints.index[{g}]: entries must lie in [-1, {self.n})"
                    )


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
    a user passes ``0.5`` once, ``np.float64(0.7)`` or ``jnp.asarray(0.9)`` (weakly
    typed) the next time: all become strong 0-d float64 arrays.
    """

    def conv(a: Any) -> Any:
        if isinstance(a, jax.Array):
            # a weakly typed array (e.g. jnp.asarray(0.5)) has a different abstract value
            # from a strong one of the same dtype: make it strong
            return jnp.asarray(a, dtype=a.dtype) if getattr(a, "weak_type", False) else a
        return np.asarray(a)

    return jax.tree_util.tree_map(conv, params)


def _sample_points(
    n: int, x_ref: Any, lo: np.ndarray, hi: np.ndarray, n_points: int, seed: int
) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    xr = np.zeros(n) if x_ref is None else np.asarray(x_ref, dtype=np.float64).reshape(n)
    xr = np.clip(np.where(np.isfinite(xr), xr, 0.0), lo, hi)
    points = [xr]
    box = np.isfinite(lo) & np.isfinite(hi)
    for _ in range(n_points):
        xp = xr + 0.1 * (1.0 + np.abs(xr)) * rng.standard_normal(n)
        xp[box] = rng.uniform(lo[box], hi[box])
        points.append(np.clip(xp, lo, hi))
    return points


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
    """Heuristic sparsity detection from dense derivatives at sample points.

    The samples are ``x_ref`` and ``n_points`` random points
    ``x_ref + 0.1 (1 + |x_ref|) N(0, 1)`` (uniform in ``[lb, ub]`` for variables with both
    bounds finite), clipped into the bounds. The union of the non-zeros of the dense
    derivative over the samples is returned; NaN/inf entries count as non-zero.
    **Heuristic**: an entry that vanishes at every sample (but not structurally) is
    missed, which would make the compressed derivative wrong; give the pattern
    explicitly when in doubt.

    Args:
        fun: ``fun(x, params)``; returns ``(m,)`` for ``kind="jacobian"`` (pattern of
            ``jax.jacfwd(fun)``) or a scalar for ``kind="hessian"`` (symmetrised pattern
            of ``jax.hessian(fun)``, diagonal always included).
        n: number of variables.
        params: parameter pytree passed through.
        x_ref: reference point (default zeros).
        lb, ub: optional bounds keeping the samples in the domain.
        n_points: number of random samples besides ``x_ref``.
        seed: random seed (the detection is deterministic for a given seed).
        kind: ``"jacobian"`` or ``"hessian"``.

    Returns:
        Boolean CSC pattern of shape ``(m, n)`` (Jacobian) or ``(n, n)`` (Hessian).
    """
    lo = _bounds(lb, n, -np.inf, "lb")
    hi = _bounds(ub, n, np.inf, "ub")
    points = _sample_points(n, x_ref, lo, hi, n_points, seed)
    params = _as_float_params(params)
    if kind == "jacobian":
        d = jax.jit(jax.jacfwd(fun))
    elif kind == "hessian":
        d = jax.jit(jax.hessian(fun))
    else:
        raise ValueError(f"kind must be 'jacobian' or 'hessian', got {kind!r}")
    acc = None
    for p in points:
        m = np.asarray(d(jnp.asarray(p), params))
        nz = (m != 0) | ~np.isfinite(m)
        acc = nz if acc is None else acc | nz
    assert acc is not None
    if kind == "hessian":
        acc = acc | acc.T | np.eye(n, dtype=bool)
    return sp.csc_matrix(acc)


def _csc_coords(pattern: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    rows = pattern.indices.astype(np.int64)
    cols = np.repeat(np.arange(pattern.shape[1], dtype=np.int64), np.diff(pattern.indptr))
    return rows, cols


@dataclasses.dataclass(frozen=True)
class _JacPlan:
    """How to evaluate one compressed Jacobian: mode, seeds and gather indices."""

    pattern: sp.csc_matrix
    mode: str  # "fwd" (J @ S via jvp), "rev" (S^T J via vjp), "empty" or "local" (blocks)
    seeds: np.ndarray  # (n, p) for fwd, (p, m) for rev
    gather: np.ndarray  # flat indices into the compressed matrix, CSC order

    @property
    def n_seeds(self) -> int:
        if self.mode in ("empty", "local"):
            return 0
        return int(self.seeds.shape[1 if self.mode == "fwd" else 0])


def _jac_plan(pattern: sp.csc_matrix) -> _JacPlan:
    m, n = pattern.shape
    if m == 0 or pattern.nnz == 0:
        return _JacPlan(pattern, "empty", np.zeros((n, 0)), np.zeros(0, dtype=np.int64))
    rows, cols = _csc_coords(pattern)
    col_c = _greedy_colouring(pattern)
    row_c = _greedy_colouring(sp.csc_matrix(pattern.T))
    p_f, p_r = int(col_c.max()) + 1, int(row_c.max()) + 1
    if p_f <= p_r:
        return _JacPlan(pattern, "fwd", _seed_matrix(col_c), rows * p_f + col_c[cols])
    return _JacPlan(pattern, "rev", _seed_matrix(row_c).T, row_c[rows] * n + cols)


def _compressed_jacobian(fun: Callable[[Any], Any], x: Any, plan: _JacPlan) -> tuple[Any, Any]:
    """(fun(x), CSC data of its Jacobian) from ``plan.n_seeds`` directional derivatives."""
    if plan.mode == "fwd":
        y, jvp = jax.linearize(fun, x)
        b = jax.vmap(jvp, in_axes=1, out_axes=1)(jnp.asarray(plan.seeds))
        return y, b.reshape(-1)[plan.gather]
    if plan.mode == "rev":
        y, vjp = jax.vjp(fun, x)
        w = jax.vmap(lambda s: vjp(s)[0])(jnp.asarray(plan.seeds))
        return y, w.reshape(-1)[plan.gather]
    return fun(x), jnp.zeros((0,), dtype=x.dtype)


def _positions(upper: sp.csc_matrix, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Index of each entry ``(rows[i], cols[i])`` in the CSC data of ``upper`` (-1: absent)."""
    if rows.size == 0:
        return np.zeros(0, dtype=np.int64)
    ri, cj = _csc_coords(upper)
    n = upper.shape[0]
    keys = cj * n + ri  # CSC order: sorted when indices are sorted
    want = cols.astype(np.int64) * n + rows.astype(np.int64)
    at = np.searchsorted(keys, want)
    at_c = np.minimum(at, keys.size - 1)
    return np.where((at < keys.size) & (keys[at_c] == want), at_c, -1)


def _local_scatter(
    upper: sp.csc_matrix, index: np.ndarray, weight: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Scatter plan of :math:`\sum_k A_k^\top h_k A_k` into the upper-triangle data.

    For every block ``k`` and local pair ``(a, b)`` with coefficients ``(s, t)``, the
    product :math:`w_{k,a,s} w_{k,b,t} h_{k,a,b}` goes to entry
    :math:`(i_{k,a,s}, i_{k,b,t})` when that lies in the upper triangle (the mirrored
    term lands in the lower one and is dropped; on the diagonal both count). Returns
    ``(src, dst, coef)``: flat index into ``h``, data position, coefficient.
    """
    idx = np.asarray(index, dtype=np.int64)
    w = np.asarray(weight, dtype=np.float64)
    K, d, r = idx.shape
    ia = idx[:, :, :, None, None]  # (K, d, r, 1, 1)
    ib = idx[:, None, None, :, :]  # (K, 1, 1, d, r)
    keep = (ia >= 0) & (ib >= 0) & (ia <= ib)
    coef = w[:, :, :, None, None] * w[:, None, None, :, :]
    keep &= coef != 0.0
    src = (
        np.arange(K)[:, None, None, None, None] * d * d
        + np.arange(d)[None, :, None, None, None] * d
        + np.arange(d)[None, None, None, :, None]
    )
    shape = (K, d, r, d, r)
    rows = np.broadcast_to(ia, shape)[keep]
    cols = np.broadcast_to(ib, shape)[keep]
    dst = _positions(upper, rows, cols)
    if np.any(dst < 0):
        raise ValueError(
            "hess_sparsity must contain every entry of the local Hessian terms "
            f"({int(np.sum(dst < 0))} products outside it)"
        )
    return np.broadcast_to(src, shape)[keep], dst, np.broadcast_to(coef, shape)[keep]


def _local_jacobian_plan(
    lc: LocalConstraints, m_eq: int, pat_eq: sp.csc_matrix, pat_in: sp.csc_matrix
) -> list[dict[str, np.ndarray]]:
    r"""Scatter plans of the local constraint blocks into the two CSC patterns.

    Block ``k`` of a family, row ``rho``, coordinate ``a``, coefficient ``s``:
    :math:`J_{\text{row}(k,\rho),\, i_{k,a,s}} \mathrel{+}= w_{k,a,s}\,
    (\partial c_\rho / \partial z_a)`, for the coordinates the row depends on
    (``structure``). Checks that the rows cover ``[c_eq; c_in]`` exactly once and that
    every entry lies in the patterns.
    """
    m_all = m_eq + pat_in.shape[0]
    all_rows = np.concatenate([np.asarray(r, dtype=np.int64).reshape(-1) for r in lc.rows])
    if all_rows.size != m_all or not np.array_equal(np.sort(all_rows), np.arange(m_all)):
        raise ValueError(
            f"local_constraints.rows must cover the {m_all} rows of [c_eq; c_in] exactly "
            f"once (got {all_rows.size} entries)"
        )
    plans = []
    for idx, w, rw, st in zip(lc.index, lc.weight, lc.rows, lc.structure, strict=True):
        idx = np.asarray(idx, dtype=np.int64)
        w = np.asarray(w, dtype=np.float64)
        rw = np.asarray(rw, dtype=np.int64)
        st = np.asarray(st, dtype=bool)
        K, d, r = idx.shape
        R = rw.shape[1]
        shape = (K, R, d, r)
        row = np.broadcast_to(rw[:, :, None, None], shape)
        col = np.broadcast_to(idx[:, None, :, :], shape)
        coef = np.broadcast_to(w[:, None, :, :], shape)
        keep = (col >= 0) & (coef != 0.0) & st[None, :, :, None]
        src = np.broadcast_to(
            (np.arange(K)[:, None, None, None] * R + np.arange(R)[None, :, None, None]) * d
            + np.arange(d)[None, None, :, None],
            shape,
        )
        plan: dict[str, np.ndarray] = {"rows": rw.reshape(-1)}
        for name, pat, sel, off in (
            ("eq", pat_eq, keep & (row < m_eq), 0),
            ("in", pat_in, keep & (row >= m_eq), m_eq),
        ):
            dst = _positions(pat, row[sel] - off, col[sel])
            if np.any(dst < 0):
                raise ValueError(
                    f"jac_sparsity_{name} must contain every entry of the local constraint "
                    f"blocks ({int(np.sum(dst < 0))} outside it)"
                )
            plan[f"src_{name}"], plan[f"dst_{name}"] = src[sel], dst
            plan[f"coef_{name}"] = coef[sel]
        plans.append(plan)
    return plans


def _params_key(params: Any) -> Any:
    return jax.tree_util.tree_structure(params)


class CompiledNLP:
    r"""Jit-compiled derivative pipeline of an :class:`NLP` (create with :func:`compile_nlp`).

    All methods take float64 numpy inputs and return numpy / scipy.sparse outputs.
    The underlying jitted functions take ``params`` as a traced argument, so calling
    with new parameter *values* never recompiles (see ``trace_counts``).

    Attributes:
        nlp: the source problem.
        n, m_eq, m_in: sizes.
        lb, ub: bounds (float64 arrays).
        jac_eq_pattern, jac_in_pattern: boolean CSC patterns ``(m, n)``.
        hess_pattern: boolean CSC pattern of the *upper triangle* (diagonal included)
            of the Lagrangian Hessian.
        n_seeds: number of directional derivatives per evaluation, by name
            (``jac_eq``, ``jac_in``, ``hess``) — the compression achieved.
        jac_modes: ``"fwd"``/``"rev"``/``"empty"`` per Jacobian.
        compile_seconds: first-call times (trace + XLA compile + one run) of each
            jitted function, plus ``"sparsity_detection"`` and ``"total"``.
        trace_counts: how many times each jitted function was traced (a Python
            side effect inside the traced body): constant after warm-up unless shapes,
            dtypes or the params structure change.
    """

    def __init__(
        self, nlp: NLP, params: Any = (), x_ref: Any = None, *, n_points: int = 3, seed: int = 0
    ) -> None:
        t_start = time.perf_counter()
        self.nlp = nlp
        n = self.n = nlp.n
        self.lb = np.asarray(nlp.lb, dtype=np.float64)
        self.ub = np.asarray(nlp.ub, dtype=np.float64)
        params = _as_float_params(params)
        xs = _sample_points(n, x_ref, self.lb, self.ub, 0, seed)[0]
        self.x_ref = xs
        f = nlp.f
        zeros = lambda x, p: jnp.zeros((0,), dtype=jnp.float64)
        ceq = nlp.c_eq if nlp.c_eq is not None else zeros
        cin = nlp.c_in if nlp.c_in is not None else zeros
        self._f, self._ceq, self._cin = f, ceq, cin

        spec = jax.ShapeDtypeStruct((n,), jnp.float64)
        fs = jax.eval_shape(f, spec, params)
        if getattr(fs, "shape", None) != ():
            raise ValueError(f"f(x, params) must return a scalar, got shape {fs.shape}")
        shapes = []
        for nm, c in (("c_eq", ceq), ("c_in", cin)):
            s = jax.eval_shape(c, spec, params)
            if len(s.shape) != 1:
                raise ValueError(f"{nm}(x, params) must return a 1-D array, got {s.shape}")
            shapes.append(int(s.shape[0]))
        self.m_eq, self.m_in = shapes

        # ---- sparsity patterns (given or detected) ----
        t0 = time.perf_counter()
        pats = []
        for nm, c, m, given in (
            ("jac_sparsity_eq", ceq, self.m_eq, nlp.jac_sparsity_eq),
            ("jac_sparsity_in", cin, self.m_in, nlp.jac_sparsity_in),
        ):
            pat = _pattern(given, (m, n), nm)
            if pat is None:
                if m == 0:
                    pat = sp.csc_matrix((0, n), dtype=bool)
                else:
                    pat = detect_sparsity(
                        lambda x, p, c=c: jnp.asarray(c(x, p), dtype=jnp.float64),
                        n,
                        params,
                        xs,
                        self.lb,
                        self.ub,
                        n_points,
                        seed,
                    )
            pats.append(_pattern(pat, (m, n), nm))
        self.jac_eq_pattern, self.jac_in_pattern = pats

        hpat = _pattern(nlp.hess_sparsity, (n, n), "hess_sparsity")
        if hpat is None:
            rng = np.random.default_rng(seed + 1)
            w = (rng.standard_normal(self.m_eq), rng.standard_normal(self.m_in))

            def lag_w(x: Any, pw: Any) -> Any:
                p, (we, wi) = pw
                return f(x, p) + jnp.dot(we, ceq(x, p)) + jnp.dot(wi, cin(x, p))

            hpat = detect_sparsity(
                lag_w, n, (params, w), xs, self.lb, self.ub, n_points, seed, kind="hessian"
            )
        full = (hpat + hpat.T + sp.identity(n, format="csc", dtype=bool)).astype(bool)
        full = _pattern(full, (n, n), "hess_sparsity")
        assert full is not None
        t_detect = time.perf_counter() - t0

        # ---- colouring (or the local blocks' scatter plan) ----
        lc = nlp.local_constraints
        if lc is None:
            self._jplan_eq = _jac_plan(self.jac_eq_pattern)
            self._jplan_in = _jac_plan(self.jac_in_pattern)
            self._local_jac = None
        else:
            empty = _JacPlan(sp.csc_matrix((0, n), dtype=bool), "local", np.zeros((n, 0)), None)
            self._jplan_eq = self._jplan_in = empty
            self._local_jac = _local_jacobian_plan(
                lc, self.m_eq, self.jac_eq_pattern, self.jac_in_pattern
            )
        upper = sp.csc_matrix(sp.triu(full, format="csc"))
        upper.sort_indices()
        self.hess_pattern = upper
        ri, cj = _csc_coords(upper)
        local = nlp.local_hessian
        if local is None:
            compressed = full
        elif local.rest is None:
            compressed = sp.csc_matrix((n, n), dtype=bool)
        else:
            rest = _pattern(local.rest_sparsity, (n, n), "local_hessian.rest_sparsity")
            assert rest is not None
            compressed = sp.csc_matrix(
                (rest + rest.T + sp.identity(n, format="csc", dtype=bool)).astype(bool)
            )
        if compressed.nnz:
            colours, dense = _hessian_colouring(compressed)
        else:
            colours, dense = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool)
        # compressed entries: those of the upper triangle of `compressed`, found in the
        # (larger or equal) global pattern `upper`
        cu = sp.csc_matrix(sp.triu(compressed, format="csc"))
        cu.sort_indices()
        c_ri, c_cj = _csc_coords(cu)
        pos_c = _positions(upper, c_ri, c_cj)
        if np.any(pos_c < 0):
            raise ValueError(
                "hess_sparsity must contain local_hessian.rest_sparsity "
                f"({int(np.sum(pos_c < 0))} entries outside it)"
            )
        direct = dense[c_cj] | ~dense[c_ri]
        src_row = np.where(direct, c_ri, c_cj)
        src_col = np.where(direct, colours[c_cj], colours[c_ri])
        hp = int(colours.max()) + 1 if compressed.nnz else 0
        self._hess_seeds = _seed_matrix(colours)
        self._hess_gather = src_row * hp + src_col
        self._hess_rest_pos = pos_c
        if local is not None:
            self._local_scatter = [
                _local_scatter(upper, i, w) for i, w in zip(local.index, local.weight, strict=True)
            ]
        self.n_seeds = {
            "jac_eq": self._jplan_eq.n_seeds,
            "jac_in": self._jplan_in.n_seeds,
            "hess": hp,
        }
        if lc is not None:  # local constraint blocks: (K, R, d) per family
            self.n_seeds["jac_blocks"] = [
                f"{np.shape(r)[0]}x({np.shape(r)[1]}x{np.shape(i)[1]})"
                for r, i in zip(lc.rows, lc.index, strict=True)
            ]
        if local is not None:  # local Hessian blocks, by size d
            self.n_seeds["hess_blocks"] = [
                f"{np.shape(i)[0]}x({np.shape(i)[1]}x{np.shape(i)[1]})" for i in local.index
            ]
        self.jac_modes = {"jac_eq": self._jplan_eq.mode, "jac_in": self._jplan_in.mode}
        # index of each diagonal entry in the upper-triangle data (for shifts)
        diag_mask = ri == cj
        self.hess_diag_index = np.flatnonzero(diag_mask)[np.argsort(ri[diag_mask])]

        # ---- jitted functions ----
        self.trace_counts: dict[str, int] = {"fc": 0, "derivs": 0, "hess": 0}
        counts = self.trace_counts
        jeq, jin = self._jplan_eq, self._jplan_in
        hseeds, hgather = self._hess_seeds, self._hess_gather

        def fc(x: Any, p: Any) -> Any:
            counts["fc"] += 1
            return (
                jnp.asarray(f(x, p), dtype=jnp.float64),
                jnp.asarray(ceq(x, p), dtype=jnp.float64),
                jnp.asarray(cin(x, p), dtype=jnp.float64),
            )

        m_eq, m_all = self.m_eq, self.m_eq + self.m_in
        nnz_eq, nnz_in = self.jac_eq_pattern.nnz, self.jac_in_pattern.nnz
        jplans = self._local_jac

        def derivs(x: Any, p: Any) -> Any:
            counts["derivs"] += 1
            fv, g = jax.value_and_grad(lambda x: jnp.asarray(f(x, p), dtype=jnp.float64))(x)
            if jplans is None:
                ce, je = _compressed_jacobian(lambda x: jnp.asarray(ceq(x, p), jnp.float64), x, jeq)
                ci, ji = _compressed_jacobian(lambda x: jnp.asarray(cin(x, p), jnp.float64), x, jin)
                return fv, g, ce, ci, je, ji
            c = jnp.zeros(m_all, dtype=jnp.float64)
            je = jnp.zeros(nnz_eq, dtype=jnp.float64)
            ji = jnp.zeros(nnz_in, dtype=jnp.float64)
            for (val, jac), pl in zip(lc.blocks(x, p), jplans, strict=True):
                c = c.at[pl["rows"]].set(jnp.asarray(val, dtype=jnp.float64).reshape(-1))
                jf = jnp.asarray(jac, dtype=jnp.float64).reshape(-1)
                je = je.at[pl["dst_eq"]].add(pl["coef_eq"] * jf[pl["src_eq"]])
                ji = ji.at[pl["dst_in"]].add(pl["coef_in"] * jf[pl["src_in"]])
            return fv, g, c[:m_eq], c[m_eq:], je, ji

        def lagrangian(x: Any, ye: Any, yi: Any, sigma: Any, p: Any) -> Any:
            return sigma * f(x, p) - jnp.dot(ye, ceq(x, p)) - jnp.dot(yi, cin(x, p))

        nnz = upper.nnz
        rest_pos = self._hess_rest_pos
        rest_l = lagrangian if local is None else local.rest
        scatter = None if local is None else self._local_scatter

        def compressed_hess(x: Any, ye: Any, yi: Any, sigma: Any, p: Any) -> Any:
            grad_l = lambda x: jax.grad(rest_l)(x, ye, yi, sigma, p)
            _, hvp = jax.linearize(grad_l, x)
            b = jax.vmap(hvp, in_axes=1, out_axes=1)(jnp.asarray(hseeds))
            return b.reshape(-1)[hgather]

        def hess(x: Any, ye: Any, yi: Any, sigma: Any, p: Any) -> Any:
            counts["hess"] += 1
            if scatter is None:
                return compressed_hess(x, ye, yi, sigma, p)
            out = jnp.zeros(nnz, dtype=jnp.float64)
            if rest_l is not None:
                out = out.at[rest_pos].add(compressed_hess(x, ye, yi, sigma, p))
            hs = local.blocks(x, ye, yi, sigma, p)
            for h, (src, dst, coef) in zip(hs, scatter, strict=True):
                h = jnp.asarray(h, dtype=jnp.float64)
                out = out.at[dst].add(coef * h.reshape(-1)[src])
            return out

        self._fc = jax.jit(fc)
        self._derivs = jax.jit(derivs)
        self._hess = jax.jit(hess)
        self._lagrangian = lagrangian

        # ---- warm-up (compile) ----
        self.compile_seconds: dict[str, float] = {"sparsity_detection": t_detect}
        ye0, yi0 = np.zeros(self.m_eq), np.zeros(self.m_in)
        for name, call in (
            ("fc", lambda: self._fc(xs, params)),
            ("derivs", lambda: self._derivs(xs, params)),
            ("hess", lambda: self._hess(xs, ye0, yi0, np.asarray(1.0), params)),
        ):
            t0 = time.perf_counter()
            jax.block_until_ready(call())
            self.compile_seconds[name] = time.perf_counter() - t0
        self.compile_seconds["total"] = time.perf_counter() - t_start
        self._params_structure = _params_key(params)

    # ------------------------------------------------------------------ raw evaluation
    def eval_fc(self, x: np.ndarray, params: Any = ()) -> tuple[float, np.ndarray, np.ndarray]:
        """``(f, c_eq, c_in)`` at ``x`` (one jitted call)."""
        fv, ce, ci = self._fc(np.asarray(x, dtype=np.float64), _as_float_params(params))
        return float(fv), np.asarray(ce), np.asarray(ci)

    def eval_derivs(self, x: np.ndarray, params: Any = ()) -> tuple[Any, ...]:
        """``(f, grad f, c_eq, c_in, J_eq data, J_in data)``; data in the CSC pattern order."""
        out = self._derivs(np.asarray(x, dtype=np.float64), _as_float_params(params))
        fv, g, ce, ci, je, ji = (np.asarray(o) for o in out)
        return float(fv), g, ce, ci, je, ji

    def eval_hess_upper(
        self,
        x: np.ndarray,
        y_eq: np.ndarray,
        y_in: np.ndarray,
        params: Any = (),
        obj_factor: float = 1.0,
    ) -> np.ndarray:
        """Data of the upper triangle of the Lagrangian Hessian (``hess_pattern`` order)."""
        out = self._hess(
            np.asarray(x, dtype=np.float64),
            np.asarray(y_eq, dtype=np.float64).reshape(self.m_eq),
            np.asarray(y_in, dtype=np.float64).reshape(self.m_in),
            np.asarray(obj_factor, dtype=np.float64),
            _as_float_params(params),
        )
        return np.asarray(out)

    # ------------------------------------------------------------------ public API
    @staticmethod
    def with_data(pattern: sp.csc_matrix, data: np.ndarray) -> sp.csc_matrix:
        """A float CSC matrix with ``pattern``'s structure and the given data."""
        return sp.csc_matrix(
            (np.asarray(data, dtype=np.float64), pattern.indices, pattern.indptr),
            shape=pattern.shape,
        )

    def objective(self, x: np.ndarray, params: Any = ()) -> float:
        """:math:`f(x)`."""
        return self.eval_fc(x, params)[0]

    def gradient(self, x: np.ndarray, params: Any = ()) -> np.ndarray:
        r""":math:`\nabla f(x)`, shape ``(n,)``."""
        return self.eval_derivs(x, params)[1]

    def constraints(self, x: np.ndarray, params: Any = ()) -> tuple[np.ndarray, np.ndarray]:
        """``(c_eq(x), c_in(x))``."""
        _, ce, ci = self.eval_fc(x, params)
        return ce, ci

    def jacobians(self, x: np.ndarray, params: Any = ()) -> tuple[sp.csc_matrix, sp.csc_matrix]:
        """``(J_eq, J_in)`` as scipy CSC matrices, from the compressed evaluation."""
        *_, je, ji = self.eval_derivs(x, params)
        return self.with_data(self.jac_eq_pattern, je), self.with_data(self.jac_in_pattern, ji)

    def hess_lag(
        self,
        x: np.ndarray,
        y_eq: np.ndarray,
        y_in: np.ndarray,
        params: Any = (),
        obj_factor: float = 1.0,
        triangle: str = "full",
    ) -> sp.csc_matrix:
        r"""Exact :math:`\sigma\nabla^2 f - \sum y_E \nabla^2 c_E - \sum y_I \nabla^2 c_I` (CSC).

        Args:
            x: point.
            y_eq, y_in: multipliers (module sign convention).
            params: parameter pytree.
            obj_factor: :math:`\sigma`.
            triangle: ``"full"`` (symmetric matrix) or ``"upper"`` (upper triangle with
                diagonal, the layout OSQP and IPOPT take).
        """
        u = self.with_data(
            self.hess_pattern, self.eval_hess_upper(x, y_eq, y_in, params, obj_factor)
        )
        if triangle == "upper":
            return u
        if triangle != "full":
            raise ValueError("triangle must be 'full' or 'upper'")
        return sp.csc_matrix(u + sp.triu(u, k=1, format="csc").T)

    def lagrangian_gradient(
        self, x: np.ndarray, y_eq: np.ndarray, y_in: np.ndarray, params: Any = ()
    ) -> np.ndarray:
        r""":math:`\nabla f - J_E^\top y_E - J_I^\top y_I` (bound terms excluded)."""
        je, ji = self.jacobians(x, params)
        return self.gradient(x, params) - je.T @ y_eq - ji.T @ y_in


_CACHE: weakref.WeakKeyDictionary[NLP, CompiledNLP] = weakref.WeakKeyDictionary()


def compile_nlp(
    nlp: NLP,
    params: Any = (),
    x0: Any = None,
    *,
    n_points: int = 3,
    seed: int = 0,
    cache: bool = True,
) -> CompiledNLP:
    """Detect/validate sparsity, colour, jit-compile and warm up the derivative pipeline.

    Args:
        nlp: the problem.
        params: an example parameter pytree (values used for sparsity detection and the
            warm-up call; later calls may pass other values of the same structure).
        x0: reference point for detection and warm-up (default zeros, projected into the
            bounds).
        n_points: random samples for sparsity detection (in addition to ``x0``).
        seed: random seed for detection.
        cache: reuse a previous compilation of the same ``nlp`` object (keyed on
            identity; the first compilation's patterns are kept).

    Returns:
        :class:`CompiledNLP`; ``compile_seconds`` holds the first-call timings.
    """
    if cache and nlp in _CACHE:
        return _CACHE[nlp]
    c = CompiledNLP(nlp, params, x0, n_points=n_points, seed=seed)
    if cache:
        _CACHE[nlp] = c
    return c


# ----------------------------------------------------------------------------------------
# KKT residuals
# ----------------------------------------------------------------------------------------


def ensure_compiled(nlp: Any, params: Any, x0: Any) -> tuple[CompiledNLP, float]:
    """``(compiled NLP, seconds spent compiling)`` for an :class:`NLP` or a
    :class:`CompiledNLP` (returned as is, 0 s): the entry of both solvers."""
    if isinstance(nlp, CompiledNLP):
        return nlp, 0.0
    if isinstance(nlp, NLP):
        t = time.perf_counter()
        cnlp = compile_nlp(nlp, params, x0)
        return cnlp, time.perf_counter() - t
    raise ValueError("nlp must be an NLP or a CompiledNLP")


def kkt_residuals(
    x: np.ndarray,
    grad: np.ndarray,
    jac_eq: sp.spmatrix,
    jac_in: sp.spmatrix,
    c_eq: np.ndarray,
    c_in: np.ndarray,
    y_eq: np.ndarray,
    y_in: np.ndarray,
    z: np.ndarray,
    lb: np.ndarray,
    ub: np.ndarray,
    s_max: float = 100.0,
) -> KKTResiduals:
    r"""Scaled KKT residuals (see :class:`KKTResiduals`) with signed bound multiplier ``z``.

    ``z = z_l - z_u``; the split uses the sign (:math:`z_l = z^+`, :math:`z_u = z^-`).
    """
    n = x.size
    m_e, m_i = c_eq.size, c_in.size
    zl = np.maximum(z, 0.0)
    zu = np.maximum(-z, 0.0)
    r = grad - jac_eq.T @ y_eq - jac_in.T @ y_in - z
    stat = float(np.max(np.abs(r))) if n else 0.0
    ysum = float(np.sum(np.abs(y_eq)) + np.sum(np.abs(y_in)) + np.sum(np.abs(z)))
    s_d = max(s_max, ysum / max(1, m_e + m_i + n)) / s_max
    sign = float(np.max(np.maximum(-y_in, 0.0))) if m_i else 0.0
    inf_du = max(stat, sign) / s_d
    parts = [0.0]
    if m_e:
        parts.append(float(np.max(np.abs(c_eq))))
    if m_i:
        parts.append(float(np.max(np.maximum(-c_in, 0.0))))
    parts.append(float(np.max(np.maximum(lb - x, 0.0))))
    parts.append(float(np.max(np.maximum(x - ub, 0.0))))
    inf_pr = max(parts)
    with np.errstate(invalid="ignore"):
        comp = [0.0]
        if m_i:
            comp.append(float(np.max(np.abs(y_in) * np.maximum(c_in, 0.0))))
        comp.append(float(np.max(np.where(zl > 0, zl * np.maximum(x - lb, 0.0), 0.0))))
        comp.append(float(np.max(np.where(zu > 0, zu * np.maximum(ub - x, 0.0), 0.0))))
    ysum_c = float(np.sum(np.abs(y_in)) + np.sum(np.abs(z)))
    s_c = max(s_max, ysum_c / max(1, m_i + n)) / s_max
    compl = max(comp) / s_c
    if not np.all(np.isfinite(r)):
        inf_du = stat = float("nan")
    return KKTResiduals(
        inf_pr=float(inf_pr),
        inf_du=float(inf_du),
        compl=float(compl),
        stationarity=float(stat),
        s_d=float(s_d),
        s_c=float(s_c),
    )
