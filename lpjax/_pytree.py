"""Frozen dataclasses registered as JAX pytrees.

Every array field is a pytree leaf; fields listed in ``static`` are auxiliary
data (part of the treedef, so changing them recompiles). Unflattening bypasses
``__init__``/``__post_init__`` so that validation, which runs eagerly when a
user constructs an object, is never run on tracers or on the placeholder
leaves that ``jax.vmap`` and ``jax.tree_util`` pass around.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def pytree_dataclass(cls: type[T] | None = None, *, static: tuple[str, ...] = ()) -> Any:
    """Decorator: frozen dataclass + pytree registration (see module docstring)."""

    def wrap(klass: type[T]) -> type[T]:
        klass = dataclasses.dataclass(frozen=True)(klass)
        names = [f.name for f in dataclasses.fields(klass)]
        leaves = tuple(n for n in names if n not in static)
        aux = tuple(n for n in names if n in static)

        def flatten(obj: Any) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
            return tuple(getattr(obj, n) for n in leaves), tuple(getattr(obj, n) for n in aux)

        def flatten_with_keys(obj: Any) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
            children = tuple((jax.tree_util.GetAttrKey(n), getattr(obj, n)) for n in leaves)
            return children, tuple(getattr(obj, n) for n in aux)

        def unflatten(aux_data: tuple[Any, ...], children: tuple[Any, ...]) -> Any:
            obj = object.__new__(klass)
            for n, v in zip(leaves, children, strict=True):
                object.__setattr__(obj, n, v)
            for n, v in zip(aux, aux_data, strict=True):
                object.__setattr__(obj, n, v)
            return obj

        jax.tree_util.register_pytree_with_keys(klass, flatten_with_keys, unflatten, flatten)
        return klass

    if cls is not None:
        return wrap(cls)
    return wrap


def replace(obj: T, **changes: Any) -> T:
    """Like :func:`dataclasses.replace` but without re-running validation."""
    new = object.__new__(type(obj))
    for f in dataclasses.fields(obj):  # type: ignore[arg-type]
        object.__setattr__(new, f.name, changes.get(f.name, getattr(obj, f.name)))
    return new


def is_concrete(*xs: Any) -> bool:
    """True when none of ``xs`` is a JAX tracer (so eager validation can run)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def build(cls: type[T], **fields: Any) -> T:
    """Construct ``cls`` from field values without running its validation."""
    obj = object.__new__(cls)
    for name, value in fields.items():
        object.__setattr__(obj, name, value)
    return obj
