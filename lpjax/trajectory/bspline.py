r"""Clamped B-splines over normalised time :math:`\tau \in [0, 1]`.

A spline of degree :math:`d` with control points :math:`P_0, \dots, P_{n-1}` is

.. math:: s(\tau) = \sum_{j=0}^{n-1} N_{j,d}(\tau) P_j ,

with the Cox--de Boor basis on a *clamped* knot vector (the first and last knots
repeated :math:`d + 1` times), so that :math:`s(0) = P_0`, :math:`s(1) = P_{n-1}`.

Locality is what makes the planning NLP sparse: on the knot span
:math:`[t_k, t_{k+1})` only :math:`N_{k-d}, \dots, N_k` are non-zero, so a value or
derivative at one :math:`\tau` touches :math:`d + 1` consecutive control points. The
*banded* form (:class:`BandedBasis`: the first index and the :math:`d + 1` weights per
sample) is what the transcription evaluates: its cost is linear in the number of
samples, independent of the number of control points.

Convex hull: the basis functions are non-negative and sum to one, so
:math:`\min_j P_j \le s(\tau) \le \max_j P_j` componentwise; bounding the control
points bounds the whole curve (:func:`convex_hull_bounds`). The derivative of a
clamped spline is a clamped spline of degree :math:`d - 1` with control points
:math:`d (P_{j+1} - P_j) / (t_{j+d+1} - t_{j+1})` (:func:`derivative_control_points`),
so derivative bounds follow the same way.

The basis is computed in NumPy (the sample times of an NLP are fixed data) and
evaluated in JAX (:meth:`BandedBasis.evaluate` is jit/vmap/grad compatible).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)

Array = jax.Array

__all__ = [
    "BSpline",
    "BandedBasis",
    "basis_matrix",
    "banded_basis",
    "banded_evaluate",
    "clamped_knots",
    "convex_hull_bounds",
    "derivative_control_points",
    "greville_abscissae",
]


def clamped_knots(n_ctrl: int, degree: int = 3) -> np.ndarray:
    """Uniform clamped knot vector on [0, 1] for ``n_ctrl`` control points.

    Args:
        n_ctrl: number of control points, ``> degree``.
        degree: spline degree ``>= 0``.

    Returns:
        Knots, shape ``(n_ctrl + degree + 1,)``: ``degree + 1`` zeros, the
        ``n_ctrl - degree - 1`` uniform interior knots, ``degree + 1`` ones.
    """
    degree = _check_degree(degree)
    if int(n_ctrl) != n_ctrl or n_ctrl <= degree:
        raise ValueError(
            f"n_ctrl: need an integer number of control points > degree = {degree}, got {n_ctrl!r}"
        )
    n_int = int(n_ctrl) - degree - 1
    interior = np.linspace(0.0, 1.0, n_int + 2)[1:-1]
    return np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])


def greville_abscissae(knots: np.ndarray, degree: int) -> np.ndarray:
    """Greville abscissae ``(t_{j+1} + ... + t_{j+d}) / d`` (``(n_ctrl,)``).

    Setting ``P_j = f(g_j)`` reproduces any polynomial ``f`` of degree <= 1 exactly
    (used for the straight-line initial guess).
    """
    knots = np.asarray(knots, dtype=np.float64)
    n = knots.size - degree - 1
    if degree == 0:
        return 0.5 * (knots[:n] + knots[1 : n + 1])
    return np.array([knots[j + 1 : j + degree + 1].mean() for j in range(n)])


def _check_degree(degree: Any) -> int:
    if int(degree) != degree or degree < 0:
        raise ValueError(f"degree: expected an integer >= 0, got {degree!r}")
    return int(degree)


def _check_knots(knots: Any, degree: int) -> np.ndarray:
    t = np.asarray(knots, dtype=np.float64)
    if t.ndim != 1 or t.size < 2 * degree + 2:
        raise ValueError(
            f"knots: expected a 1-D array of at least 2*degree+2 = {2 * degree + 2} knots, "
            f"got shape {t.shape}"
        )
    if np.any(np.diff(t) < 0):
        raise ValueError("knots: must be non-decreasing")
    return t


def _span(t: np.ndarray, degree: int, tau: np.ndarray) -> np.ndarray:
    """Index k with t_k <= tau < t_{k+1}, clipped to the valid range [d, n-1]."""
    n = t.size - degree - 1
    k = np.searchsorted(t, tau, side="right") - 1
    return np.clip(k, degree, n - 1)


def _local_basis(t: np.ndarray, degree: int, tau: np.ndarray, deriv: int) -> np.ndarray:
    """The d+1 non-zero basis values (or derivatives) per sample, Cox--de Boor.

    Returns (K, d+1): entry [i, r] is N^{(deriv)}_{k_i - d + r, d}(tau_i).
    """
    k = _span(t, degree, tau)
    K = tau.size
    # Triangular table of the non-zero basis functions of degrees 0..d
    # (de Boor, "A Practical Guide to Splines", algorithm BSPLVB), kept per degree
    # because derivatives are combinations of the lower-degree values.
    tables = [np.ones((K, 1))]
    for q in range(1, degree + 1):
        prev = tables[-1]
        cur = np.zeros((K, q + 1))
        for r in range(q):
            # basis index j = k - q + 1 + r (degree q - 1), support [t_j, t_{j+q}]
            j = k - q + 1 + r
            left = t[j]
            right = t[j + q]
            den = right - left
            w = np.where(den > 0, prev[:, r] / np.where(den > 0, den, 1.0), 0.0)
            cur[:, r] += w * (right - tau)
            cur[:, r + 1] += w * (tau - left)
        tables.append(cur)
    if deriv == 0:
        return tables[degree]
    if deriv > degree:
        return np.zeros((K, degree + 1))
    # Derivative of order m = deriv: start from the degree-(d - m) values and climb
    # one degree per step with N^{(r)}_{j,q} = q (N^{(r-1)}_{j,q-1} / (t_{j+q} - t_j)
    # - N^{(r-1)}_{j+1,q-1} / (t_{j+q+1} - t_{j+1})) (zero-length spans contribute 0).
    cur = tables[degree - deriv]
    for q in range(degree - deriv + 1, degree + 1):
        nxt = np.zeros((K, q + 1))
        for r in range(q + 1):
            j = k - q + r  # degree-q function index; old row r-1 is N_j, row r is N_{j+1}
            den1 = t[j + q] - t[j]
            den2 = t[j + q + 1] - t[j + 1]
            if r >= 1:
                nxt[:, r] += (
                    np.where(den1 > 0, q / np.where(den1 > 0, den1, 1.0), 0.0) * cur[:, r - 1]
                )
            if r <= q - 1:
                nxt[:, r] -= np.where(den2 > 0, q / np.where(den2 > 0, den2, 1.0), 0.0) * cur[:, r]
        cur = nxt
    return cur


# Traced once per argument signature (jax.jit; see lpjax/collision/_kernels.py).
@jax.jit
def banded_evaluate(indices: Array, weights: Array, ctrl: Array) -> Array:
    """``sum_r weights[i, r] ctrl[indices[i, r]]``: (K, d+1) indices and weights,
    ``ctrl`` (n_ctrl, ...) -> (K, ...). Traceable in all three (a compiled caller can
    pass the basis of any sample times as arguments)."""
    g = ctrl[indices]  # (K, d+1, ...)
    w = weights.reshape(weights.shape + (1,) * (ctrl.ndim - 1))
    return jnp.sum(g * w, axis=1)


@dataclasses.dataclass(frozen=True)
class BandedBasis:
    """Banded B-spline basis at fixed samples: ``s(tau_i) = sum_r w[i, r] P[first[i] + r]``.

    Attributes:
        tau: sample times (K,).
        first: index of the first non-zero control point per sample (K,) int.
        weights: the d+1 non-zero basis values (or derivatives) per sample (K, d+1).
        n_ctrl: number of control points.
        deriv: derivative order the weights represent.
    """

    tau: np.ndarray
    first: np.ndarray
    weights: np.ndarray
    n_ctrl: int
    deriv: int

    @property
    def indices(self) -> np.ndarray:
        """Control point indices touched by each sample, (K, d+1)."""
        d1 = self.weights.shape[1]
        return self.first[:, None] + np.arange(d1)[None, :]

    def evaluate(self, ctrl: Array) -> Array:
        """Spline values at the samples: ``ctrl`` (n_ctrl, ...) -> (K, ...).

        A gather and a (d+1)-term weighted sum: cost O(K (d+1)), differentiable.
        """
        ctrl = jnp.asarray(ctrl)
        if ctrl.shape[0] != self.n_ctrl:
            raise ValueError(
                f"ctrl: expected {self.n_ctrl} control points along axis 0, got {ctrl.shape}"
            )
        return banded_evaluate(jnp.asarray(self.indices), jnp.asarray(self.weights), ctrl)

    def dense(self) -> np.ndarray:
        """The dense (K, n_ctrl) basis matrix."""
        K, d1 = self.weights.shape
        m = np.zeros((K, self.n_ctrl))
        np.put_along_axis(m, self.indices, self.weights, axis=1)
        return m

    def sparsity(self) -> np.ndarray:
        """Boolean (K, n_ctrl): which control points each sample depends on."""
        K = self.first.size
        m = np.zeros((K, self.n_ctrl), dtype=bool)
        np.put_along_axis(m, self.indices, True, axis=1)
        return m


def banded_basis(knots: Any, degree: int, tau: Any, deriv: int = 0) -> BandedBasis:
    """Banded basis (values or ``deriv``-th derivatives) at the samples ``tau``.

    Args:
        knots: knot vector (clamped, non-decreasing), ``(n_ctrl + degree + 1,)``.
        degree: spline degree.
        tau: sample times in [knots[0], knots[-1]], any shape (flattened).
        deriv: derivative order ``>= 0``.

    Returns:
        :class:`BandedBasis`. At ``tau = 1`` the last non-degenerate span is used
        (the left limit), so clamped splines interpolate their last control point.
    """
    degree = _check_degree(degree)
    t = _check_knots(knots, degree)
    if int(deriv) != deriv or deriv < 0:
        raise ValueError(f"deriv: expected an integer >= 0, got {deriv!r}")
    tau = np.asarray(tau, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(tau)):
        raise ValueError("tau: must be finite")
    lo, hi = t[degree], t[-degree - 1]
    if np.any(tau < lo - 1e-12) or np.any(tau > hi + 1e-12):
        raise ValueError(f"tau: samples must lie in [{lo}, {hi}]")
    tau = np.clip(tau, lo, hi)
    n = t.size - degree - 1
    k = _span(t, degree, tau)  # at tau = hi the last span (left limit)
    w = _local_basis(t, degree, tau, int(deriv))
    return BandedBasis(
        tau=tau, first=(k - degree).astype(np.int64), weights=w, n_ctrl=n, deriv=int(deriv)
    )


def basis_matrix(knots: Any, degree: int, tau: Any, deriv: int = 0) -> np.ndarray:
    """Dense basis matrix ``B[i, j] = N_j^{(deriv)}(tau_i)``, shape ``(K, n_ctrl)``."""
    return banded_basis(knots, degree, tau, deriv).dense()


def derivative_control_points(ctrl: Any, knots: Any, degree: int) -> Any:
    """Control points of the derivative spline (degree - 1, knots[1:-1]).

    ``Q_j = d (P_{j+1} - P_j) / (t_{j+d+1} - t_{j+1})``, shape ``(n_ctrl - 1, ...)``.
    Works on NumPy or JAX arrays (linear in ``ctrl``).
    """
    degree = _check_degree(degree)
    if degree == 0:
        raise ValueError("degree: a degree-0 spline has no derivative spline")
    t = _check_knots(knots, degree)
    n = t.size - degree - 1
    den = t[degree + 1 : degree + n] - t[1:n]
    scale = np.where(den > 0, degree / np.where(den > 0, den, 1.0), 0.0)
    xp = jnp if isinstance(ctrl, jax.Array) else np
    ctrl = xp.asarray(ctrl)
    s = scale.reshape((n - 1,) + (1,) * (ctrl.ndim - 1))
    return (ctrl[1:] - ctrl[:-1]) * s


def convex_hull_bounds(
    lower: Any, upper: Any, n_ctrl: int, dim: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Control-point bounds that keep the whole spline in ``[lower, upper]``.

    By the convex-hull property, ``lower <= P_j <= upper`` for all ``j`` implies
    ``lower <= s(tau) <= upper`` for every ``tau`` (a sufficient condition).

    Returns:
        ``(lb, ub)`` of shape ``(n_ctrl,)`` or ``(n_ctrl, dim)``.
    """
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    if np.any(lo > hi):
        raise ValueError(f"lower must be <= upper, got {lower!r} > {upper!r}")
    shape = (n_ctrl,) if dim is None else (n_ctrl, dim)
    return np.broadcast_to(lo, shape).copy(), np.broadcast_to(hi, shape).copy()


@dataclasses.dataclass(frozen=True)
class BSpline:
    """A clamped B-spline space: degree, knots, number of control points.

    Example:
        >>> sp = BSpline.uniform(n_ctrl=10, degree=3)
        >>> B = sp.basis(np.linspace(0, 1, 5), deriv=1)   # BandedBasis
        >>> vel = B.evaluate(ctrl)                           # (5, dim)
    """

    knots: np.ndarray
    degree: int

    @classmethod
    def uniform(cls, n_ctrl: int, degree: int = 3) -> BSpline:
        return cls(clamped_knots(n_ctrl, degree), _check_degree(degree))

    @property
    def n_ctrl(self) -> int:
        return int(self.knots.size - self.degree - 1)

    def basis(self, tau: Any, deriv: int = 0) -> BandedBasis:
        return banded_basis(self.knots, self.degree, tau, deriv)

    def matrix(self, tau: Any, deriv: int = 0) -> np.ndarray:
        return basis_matrix(self.knots, self.degree, tau, deriv)

    def greville(self) -> np.ndarray:
        return greville_abscissae(self.knots, self.degree)

    def __call__(self, ctrl: Any, tau: Any, deriv: int = 0) -> Array:
        """Evaluate at arbitrary ``tau`` (NumPy basis, JAX evaluation)."""
        return self.basis(tau, deriv).evaluate(jnp.asarray(ctrl))
