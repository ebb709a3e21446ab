r"""Solve an :class:`~lpjax.solvers.nlp.NLP` with IPOPT through CasADi (reference solver).

CasADi is imported lazily (a test/benchmark dependency only). The NLP is handed to
``casadi.nlpsol("ipopt")`` as ``casadi.Callback`` objects that call the *same*
compiled JAX functions as the SQP solver:

* ``fg(x) -> (f, g)`` with ``g = [c_eq; c_in]``, ``lbg = [0; 0]``, ``ubg = [0; inf]``;
* ``grad_f(x, p) -> (f, grad f)`` (dense column);
* ``jac_g(x, p) -> (g, J)`` with the exact sparsity pattern of ``[J_eq; J_in]``;
* ``hess_lag(x, p, lam_f, lam_g) -> triu(H)`` with CasADi's sign convention
  :math:`H = \lambda_f \nabla^2 f + \sum_i \lambda_{g,i} \nabla^2 g_i`, i.e. our
  ``hess_lag`` with ``obj_factor = lam_f`` and ``y = -lam_g``; upper triangle in the
  exact pattern, so IPOPT uses exact Hessians (``hessian_approximation = exact``).

Multipliers are converted to the lpjax convention: ``y = -lam_g`` and
``z = -lam_x`` (``z_lb = max(z, 0)``, ``z_ub = max(-z, 0)``).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np
import scipy.sparse as sp

from .nlp import NLP, CompiledNLP, SolveResult, Status, ensure_compiled, kkt_residuals

jax.config.update("jax_enable_x64", True)

__all__ = ["IpoptOptions", "solve_ipopt"]


@dataclasses.dataclass(frozen=True)
class IpoptOptions:
    """Options of :func:`solve_ipopt` (defaults in brackets).

    Attributes:
        max_iter: IPOPT ``max_iter`` [3000].
        tol: IPOPT ``tol`` (scaled NLP error) [1e-8].
        print_level: IPOPT ``print_level`` 0-12 [0].
        time_limit: IPOPT ``max_wall_time`` in seconds [1e20].
        warm_start: use ``warm_start_init_point`` with the multipliers given as ``y0``
            [True when ``y0`` is given].
        mu_init: IPOPT ``mu_init`` (small values suit warm starts) [None: default].
        extra: further IPOPT options, e.g. ``{"mu_strategy": "adaptive"}`` [{}].
    """

    max_iter: int = 3000
    tol: float = 1e-8
    print_level: int = 0
    time_limit: float = 1e20
    warm_start: bool | None = None
    mu_init: float | None = None
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


_STATUS_MAP = {
    "Solve_Succeeded": Status.SOLVED,
    "Maximum_Iterations_Exceeded": Status.MAX_ITERATIONS,
    "Infeasible_Problem_Detected": Status.INFEASIBLE,
    "Maximum_CpuTime_Exceeded": Status.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": Status.TIME_LIMIT,
    "Invalid_Number_Detected": Status.NON_FINITE,
}


def _ca_sparsity(ca: Any, m: sp.spmatrix) -> Any:
    c = sp.csc_matrix(m)
    c.sort_indices()
    return ca.Sparsity(c.shape[0], c.shape[1], c.indptr.tolist(), c.indices.tolist())


def _make_callbacks(ca: Any, cnlp: CompiledNLP, params: Any) -> dict[str, Any]:
    """CasADi Callback objects wrapping the compiled JAX functions (kept alive by caller)."""
    n, me, mi = cnlp.n, cnlp.m_eq, cnlp.m_in
    m = me + mi
    jpat = sp.csc_matrix(sp.vstack([cnlp.jac_eq_pattern, cnlp.jac_in_pattern], format="csc"))
    jpat.sort_indices()
    # map stacked CSC data <- (J_eq data, J_in data)
    ids_e = np.arange(1, cnlp.jac_eq_pattern.nnz + 1, dtype=np.float64)
    ids_i = np.arange(1, cnlp.jac_in_pattern.nnz + 1, dtype=np.float64) + ids_e.size
    stacked = sp.csc_matrix(
        sp.vstack(
            [
                CompiledNLP.with_data(cnlp.jac_eq_pattern, ids_e),
                CompiledNLP.with_data(cnlp.jac_in_pattern, ids_i),
            ],
            format="csc",
        )
    )
    stacked.sort_indices()
    jperm = stacked.data.astype(np.int64) - 1
    hpat = cnlp.hess_pattern
    sp_j = _ca_sparsity(ca, stacked)
    sp_h = _ca_sparsity(ca, hpat)
    counts = {"fg": 0, "grad": 0, "jac": 0, "hess": 0}

    def col(v: np.ndarray) -> Any:
        return ca.DM(np.asarray(v, dtype=np.float64).reshape(-1, 1))

    def xof(arg: Any) -> np.ndarray:
        return np.asarray(arg, dtype=np.float64).reshape(n)

    class _Base(ca.Callback):  # type: ignore[misc,name-defined]
        def __init__(self, name: str) -> None:
            ca.Callback.__init__(self)
            self.construct(name, {})

        def get_n_in(self) -> int:
            return len(self.ins)

        def get_n_out(self) -> int:
            return len(self.outs)

        def get_sparsity_in(self, i: int) -> Any:
            return self.ins[i]

        def get_sparsity_out(self, i: int) -> Any:
            return self.outs[i]

    dense = ca.Sparsity.dense
    x_sp, p_sp = dense(n, 1), dense(0, 1)

    class FG(_Base):
        ins = [x_sp]
        outs = [dense(1, 1), dense(m, 1)]

        def eval(self, arg: Any) -> Any:
            counts["fg"] += 1
            f, ce, ci = cnlp.eval_fc(xof(arg[0]), params)
            return [ca.DM(f), col(np.concatenate([ce, ci]))]

    class GradF(_Base):
        ins = [x_sp, p_sp]
        outs = [dense(1, 1), dense(n, 1)]

        def eval(self, arg: Any) -> Any:
            counts["grad"] += 1
            f, g, *_ = cnlp.eval_derivs(xof(arg[0]), params)
            return [ca.DM(f), col(g)]

    class JacG(_Base):
        ins = [x_sp, p_sp]
        outs = [dense(m, 1), sp_j]

        def eval(self, arg: Any) -> Any:
            counts["jac"] += 1
            _, _, ce, ci, je, ji = cnlp.eval_derivs(xof(arg[0]), params)
            data = np.concatenate([je, ji])[jperm]
            return [col(np.concatenate([ce, ci])), ca.DM(sp_j, data)]

    class HessL(_Base):
        ins = [x_sp, p_sp, dense(1, 1), dense(m, 1)]
        outs = [sp_h]

        def eval(self, arg: Any) -> Any:
            counts["hess"] += 1
            lam_f = float(np.asarray(arg[2]).reshape(()))
            lam_g = np.asarray(arg[3], dtype=np.float64).reshape(m)
            data = cnlp.eval_hess_upper(xof(arg[0]), -lam_g[:me], -lam_g[me:], params, lam_f)
            return [ca.DM(sp_h, data)]

    return {
        "fg": FG("lpjax_fg"),
        "grad_f": GradF("lpjax_grad_f"),
        "jac_g": JacG("lpjax_jac_g"),
        "hess_lag": HessL("lpjax_hess_lag"),
        "counts": counts,
    }


def solve_ipopt(
    nlp: NLP | CompiledNLP,
    x0: Any,
    params: Any = (),
    options: IpoptOptions | None = None,
    y0: Any = None,
) -> SolveResult:
    r"""Solve the NLP with IPOPT (via CasADi) using the exact JAX derivatives.

    Args:
        nlp: an :class:`NLP` (compiled and cached on first use) or a :class:`CompiledNLP`.
        x0: starting point ``(n,)``.
        params: parameter pytree.
        options: :class:`IpoptOptions`.
        y0: multipliers to warm start: ``(y_eq, y_in)``, ``(y_eq, y_in, z)`` or a
            :class:`SolveResult` (lpjax signs; converted to ``lam_g = -y``,
            ``lam_x = -z``).

    Returns:
        :class:`SolveResult` with ``solver="ipopt"``; ``status`` is SOLVED iff IPOPT
        returns ``Solve_Succeeded``; ``info`` holds IPOPT's ``return_status``,
        iteration count, wall time and callback counts. The KKT residuals are
        recomputed in the lpjax convention at IPOPT's point.
    """
    import casadi as ca

    o = options if options is not None else IpoptOptions()
    cnlp, t_compile = ensure_compiled(nlp, params, x0)
    n, me, mi = cnlp.n, cnlp.m_eq, cnlp.m_in
    x0 = np.asarray(x0, dtype=np.float64).reshape(-1)
    if x0.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {x0.shape}")
    t0 = time.perf_counter()
    cb = _make_callbacks(ca, cnlp, params)
    X = ca.MX.sym("x", n)
    fg = cb["fg"](X)
    ipopt_opts: dict[str, Any] = {
        "max_iter": int(o.max_iter),
        "tol": float(o.tol),
        "print_level": int(o.print_level),
        "max_wall_time": float(o.time_limit),
        "sb": "yes",
        "hessian_approximation": "exact",
    }
    if o.mu_init is not None:
        ipopt_opts["mu_init"] = float(o.mu_init)
    warm = o.warm_start if o.warm_start is not None else y0 is not None
    args: dict[str, Any] = {
        "x0": x0,
        "lbx": cnlp.lb,
        "ubx": cnlp.ub,
        "lbg": np.zeros(me + mi),
        "ubg": np.concatenate([np.zeros(me), np.full(mi, np.inf)]),
    }
    if y0 is not None:
        from .sqp import _initial_multipliers

        ye, yi, z, _ = _initial_multipliers(y0, n, me, mi)
        args["lam_g0"] = -np.concatenate([ye, yi])
        args["lam_x0"] = -z
        if warm:
            # A warm start from a (near-)solution: keep the point and multipliers where
            # they are (IPOPT's default pushes of 1e-3 and mu_init = 0.1 move the
            # iterate far enough to fall into a different local optimum).
            ipopt_opts["warm_start_init_point"] = "yes"
            for key in ("bound_push", "mult_bound_push", "slack_bound_push"):
                ipopt_opts[f"warm_start_{key}"] = 1e-9
            ipopt_opts.setdefault("mu_init", 1e-6)
    ipopt_opts.update(o.extra)
    solver = ca.nlpsol(
        "lpjax_ipopt",
        "ipopt",
        {"x": X, "f": fg[0], "g": fg[1]},
        {
            "grad_f": cb["grad_f"],
            "jac_g": cb["jac_g"],
            "hess_lag": cb["hess_lag"],
            "calc_lam_p": False,
            "no_nlp_grad": True,
            "print_time": False,
            "error_on_fail": False,
            "ipopt": ipopt_opts,
        },
    )
    sol = solver(**args)
    stats = solver.stats()
    wall = time.perf_counter() - t0
    x = np.asarray(sol["x"], dtype=np.float64).reshape(n)
    lam_g = np.asarray(sol["lam_g"], dtype=np.float64).reshape(me + mi)
    lam_x = np.asarray(sol["lam_x"], dtype=np.float64).reshape(n)
    y_eq, y_in, z = -lam_g[:me], -lam_g[me:], -lam_x
    ret = str(stats.get("return_status", "unknown"))
    status = _STATUS_MAP.get(ret, Status.SOLVER_FAILURE)
    f, g, ce, ci, je, ji = cnlp.eval_derivs(x, params)
    kkt = kkt_residuals(
        x,
        g,
        CompiledNLP.with_data(cnlp.jac_eq_pattern, je),
        CompiledNLP.with_data(cnlp.jac_in_pattern, ji),
        ce,
        ci,
        y_eq,
        y_in,
        z,
        cnlp.lb,
        cnlp.ub,
    )
    iters = int(stats.get("iter_count", -1))
    msg = f"{status.message} IPOPT: {ret} after {iters} iterations."
    if status is not Status.SOLVED:
        msg += " Returning IPOPT's final iterate, not a solution."
    info = {
        "return_status": ret,
        "iter_count": iters,
        "t_wall_total": float(stats.get("t_wall_total", wall)),
        "callback_counts": dict(cb["counts"]),
    }
    return SolveResult(
        x=x,
        f=float(f),
        y_eq=y_eq,
        y_in=y_in,
        z_lb=np.maximum(z, 0.0),
        z_ub=np.maximum(-z, 0.0),
        c_eq=ce,
        c_in=ci,
        status=status,
        message=msg,
        iterations=iters,
        kkt=kkt,
        solve_seconds=wall,
        compile_seconds=t_compile,
        history=(),
        best_iterate=False,
        best_iteration=iters,
        solver="ipopt",
        info=info,
    )
