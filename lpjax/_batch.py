"""Explicit broadcasting of leading batch dimensions, and block loops over them.

lpjax is tested under ``jax_numpy_rank_promotion="raise"``; every public function
that mixes a batch of points with a single shape or pose broadcasts the leading
dimensions here, on purpose, instead of relying on implicit rank promotion.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp


def broadcast_batch(arrays: Sequence[Any], core_ndims: Sequence[int]) -> list[Any]:
    """Broadcast the leading (batch) dimensions of ``arrays`` against each other.

    ``core_ndims[i]`` trailing dimensions of ``arrays[i]`` are its core shape and
    are left alone.
    """
    arrays = [jnp.asarray(a) for a in arrays]
    batch_shapes = [a.shape[: a.ndim - k] for a, k in zip(arrays, core_ndims, strict=True)]
    try:
        batch = jnp.broadcast_shapes(*batch_shapes)
    except ValueError as e:
        shapes = ", ".join(str(a.shape) for a in arrays)
        raise ValueError(f"batch dimensions do not broadcast: shapes {shapes}") from e
    return [
        jnp.broadcast_to(a, batch + a.shape[a.ndim - k :])
        for a, k in zip(arrays, core_ndims, strict=True)
    ]


def vectorize(kernel: Callable[..., Any], signature: str) -> Callable[..., Any]:
    """``jnp.vectorize`` with explicit broadcasting of the batch dimensions first."""
    vk = jnp.vectorize(kernel, signature=signature)
    groups = re.findall(r"\(([^)]*)\)", signature.split("->")[0])
    core = [len([d for d in g.split(",") if d.strip()]) for g in groups]

    def f(*args: Any) -> Any:
        return vk(*broadcast_batch(args, core))

    return f


def blocks_in_place(
    block: Callable[[Any], tuple[Any, ...]],
    count: Any,
    start: Callable[[Any], Any],
    total: int,
) -> tuple[Any, ...]:
    """``block(start(i))`` for ``i < count`` (a ``fori_loop``; ``count`` static or
    traced), each output written at ``start(i)`` along the leading axis of a
    zero-filled ``(total, ...)`` buffer. ``block`` returns a tuple of arrays whose
    leading axis is the block size; blocks may overlap (the later one wins). Bounds
    the live intermediates to one block, and no concatenation copy is made."""
    shapes = jax.eval_shape(block, jnp.zeros((), jnp.int32))
    init = tuple(jnp.zeros((total,) + s.shape[1:], s.dtype) for s in shapes)

    def body(i: Any, outs: tuple[Any, ...]) -> tuple[Any, ...]:
        at = start(i)
        return tuple(
            jax.lax.dynamic_update_slice_in_dim(o, b, at, axis=0)
            for o, b in zip(outs, block(at), strict=True)
        )

    return jax.lax.fori_loop(0, count, body, init)
