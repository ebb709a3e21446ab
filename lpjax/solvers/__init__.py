"""Generic NLP layer: problem container, sparse JAX derivatives, SQP (OSQP) and IPOPT.

* :class:`NLP` / :func:`compile_nlp` / :class:`CompiledNLP` — problem definition and the
  jit-compiled, sparsity-compressed derivative pipeline (:mod:`lpjax.solvers.nlp`);
  :class:`LocalConstraints` / :class:`LocalHessian` — the same from small dense blocks
  for problems made of local terms.
* :func:`solve` with :class:`SQPOptions` — the hand-written SQP method
  (:mod:`lpjax.solvers.sqp`).
* :func:`solve_ipopt` with :class:`IpoptOptions` — the same NLP through CasADi/IPOPT
  (:mod:`lpjax.solvers.ipopt`; CasADi is imported only when called).
* :class:`SolveResult`, :class:`Status`, :class:`KKTResiduals` — the common result.

Sign convention: ``grad f = J_eq^T y_eq + J_in^T y_in + z_lb - z_ub`` with
``y_in, z_lb, z_ub >= 0`` (constraints ``c_eq = 0``, ``c_in >= 0``).
"""

from .ipopt import IpoptOptions, solve_ipopt
from .nlp import (
    NLP,
    CompiledNLP,
    KKTResiduals,
    LocalConstraints,
    LocalHessian,
    SolveResult,
    Status,
    compile_nlp,
    detect_sparsity,
    kkt_residuals,
)
from .sqp import SQPOptions, solve

__all__ = [
    "NLP",
    "CompiledNLP",
    "IpoptOptions",
    "KKTResiduals",
    "LocalConstraints",
    "LocalHessian",
    "SQPOptions",
    "SolveResult",
    "Status",
    "compile_nlp",
    "detect_sparsity",
    "kkt_residuals",
    "solve",
    "solve_ipopt",
]
