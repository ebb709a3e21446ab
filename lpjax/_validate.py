"""Eager validation of user input at the public API boundary.

Each check raises ``ValueError`` naming the argument, what was wrong and what is
allowed. Checks run only on concrete values: under ``jax.jit`` the inputs are
tracers and the documented behaviour is that non-finite values propagate to a
non-finite result or a ``non_finite`` status instead.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._pytree import is_concrete


def as_float_array(name: str, x: Any) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected a real number or array of reals, got {x!r}") from e
    return arr


def check_finite(name: str, x: Any) -> None:
    if is_concrete(x):
        arr = as_float_array(name, x)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: every entry must be finite, got {arr!r}")


def check_last_dim(name: str, x: Any, n: int) -> None:
    shape = np.shape(x)
    if len(shape) == 0 or shape[-1] != n:
        raise ValueError(f"{name}: expected an array of shape (..., {n}), got shape {tuple(shape)}")


def check_shape(name: str, x: Any, shape: tuple[int, ...]) -> None:
    if tuple(np.shape(x)) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got shape {tuple(np.shape(x))}")


def check_positive(name: str, x: Any) -> None:
    check_finite(name, x)
    if is_concrete(x) and not np.all(as_float_array(name, x) > 0):
        raise ValueError(f"{name}: every entry must be > 0 and finite, got {np.asarray(x)!r}")


def check_p(name: str, p: Any) -> None:
    if np.ndim(p) != 0:
        raise ValueError(f"{name}: expected a scalar exponent, got shape {np.shape(p)}")
    check_finite(name, p)
    if is_concrete(p) and not float(p) >= 1.0:
        raise ValueError(f"{name}: the Lp exponent must satisfy 1 <= p < inf, got {float(p)!r}")
