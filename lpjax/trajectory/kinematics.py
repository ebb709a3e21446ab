r"""SE(3) kinematics of a spline path, in the *flat* form used by the planner.

The paper's kinematics (eqns kinematicsSE3, kinematicsSE32) with a unit quaternion,

.. math:: \dot p = R(q)\, e_0\, u, \qquad \dot q = \tfrac12\, q \otimes (0, \omega),

are not imposed as differential equations on splines for ``p, q, u, omega``: only
``p`` and ``q`` are splines in normalised time :math:`\tau = t / T_f`, and the
controls are *derived* from them (primes are :math:`d/d\tau`):

.. math::

    u = e_0^\top R(\hat q)^\top p' / T_f, \qquad
    \omega = 2\,\mathrm{Im}(\hat q^{*} \otimes \hat q') / T_f
           = 2\,\mathrm{Im}(q^{*} \otimes q') / (|q|^2\, T_f),

with :math:`\hat q = q/|q|` (the quaternion spline is normalised inside the
formulas instead of being constrained to the unit sphere; the identity on the
right holds because :math:`\mathrm{Im}(q^* \otimes q) = 0`). What remains of
eqn kinematicsSE3 is that the velocity has no component across :math:`e_0`:

.. math:: e_1^\top R(\hat q)^\top p' = 0, \qquad e_2^\top R(\hat q)^\top p' = 0,

with :math:`(e_0, e_1, e_2)` orthonormal (:func:`lateral_axes`).

All kernels are written for one sample and vectorised by the caller (``jax.vmap``).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import _config  # noqa: F401  (x64)
from ..se3 import quat_conjugate, quat_multiply, quat_normalize, quat_rotate

Array = jax.Array

__all__ = [
    "body_rates",
    "body_velocity",
    "lateral_axes",
    "slerp",
]


def lateral_axes(e0: Any) -> np.ndarray:
    """Orthonormal frame ``(e0, e1, e2)`` (rows, (3, 3)) with ``e0`` normalised.

    ``e1`` is the unit vector orthogonal to ``e0`` closest to the coordinate axis
    least aligned with ``e0`` (for ``e0 = (1, 0, 0)``: ``e1 = (0, 1, 0)``,
    ``e2 = (0, 0, 1)``).
    """
    e = np.asarray(e0, dtype=np.float64).reshape(3)
    n = np.linalg.norm(e)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"e0: expected a finite non-zero 3-vector, got {e0!r}")
    e = e / n
    a = np.eye(3)[int(np.argmin(np.abs(e)))]  # first least-aligned axis (y for e0 = x)
    e1 = a - e * (a @ e)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e, e1)
    return np.stack([e, e1, e2])


def body_velocity(q: Array, dp: Array) -> Array:
    r"""Body-frame velocity :math:`R(\hat q)^\top p'`, (3,), for one sample.

    Args:
        q: quaternion spline value (4,) (any non-zero norm; normalised here).
        dp: position derivative :math:`p'` (3,).
    """
    return quat_rotate(quat_conjugate(quat_normalize(q)), dp)


def body_rates(q: Array, dq: Array) -> Array:
    r"""Body angular rate in :math:`\tau`: :math:`2\,\mathrm{Im}(q^* \otimes q')/|q|^2`, (3,).

    Equals :math:`2\,\mathrm{Im}(\hat q^* \otimes \hat q')` for the normalised spline
    :math:`\hat q = q / |q|` (eqn kinematicsSE32 solved for omega). Divide by
    :math:`T_f` for the rate in time.
    """
    n2 = jnp.sum(q * q)
    # q is kept near the unit sphere by the planner; guard only the origin
    n2 = jnp.where(n2 > jnp.finfo(jnp.float64).tiny, n2, 1.0)
    return 2.0 * quat_multiply(quat_conjugate(q), dq)[1:] / n2


def slerp(q0: Any, q1: Any, s: Any) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (wxyz), NumPy.

    Takes the shorter arc (``q1`` is negated when ``q0 . q1 < 0``). ``s`` (K,) ->
    (K, 4).
    """
    a = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    b = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    if a @ b < 0:
        b = -b
    s = np.asarray(s, dtype=np.float64).reshape(-1, 1)
    c = float(np.clip(a @ b, -1.0, 1.0))
    th = np.arccos(c)
    if th < 1e-9:
        out = (1 - s) * a + s * b
    else:
        out = (np.sin((1 - s) * th) * a + np.sin(s * th) * b) / np.sin(th)
    return out / np.linalg.norm(out, axis=1, keepdims=True)
