"""Explicit broadcasting of leading batch dimensions, and block loops over them.

lpjax is tested under ``jax_numpy_rank_promotion="raise"``; every public function
that mixes a batch of points with a single shape or pose broadcasts the leading
dimensions here, on purpose, instead of relying on implicit rank promotion.
"""

from __future__ import annotations

import math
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


# Points per block of :func:`pointwise_in_blocks`: the intermediates of a level +
# gradient kernel over one block (a dozen arrays of 8 bytes a point, ~5 MB) stay in
# the last-level cache. Of 2e4 - 2e5, 5e4 was fastest here with other work between
# calls, 2e4 - 5e4 back to back (benchmarks/geometry.py's kernels, 2026-12-22).
POINT_BLOCK = 50_000


def pointwise_in_blocks(
    kernel: Callable[[Any], Any],
    v: Any,
    block: int | None = None,
    block_kernel: Callable[[Any], Any] | None = None,
) -> Any:
    """``kernel(v)`` for a pointwise kernel, evaluated block by block for large batches.

    ``v`` is (..., k); ``kernel`` maps (m, k) points to an array or a tuple of arrays
    with leading axis m, each row depending on its own point only. From
    ``2 * block`` points on (``block`` defaults to :data:`POINT_BLOCK`, read at call
    time), the flattened points run through :func:`blocks_in_place` in blocks of
    ``block``; the last block is shifted back to end at the last point, so it
    overlaps its neighbour instead of being padded (no copy of the input).
    Smaller batches call ``kernel`` once. ``block_kernel`` (default ``kernel``), the
    same function compiled differently, serves the blocks.

    Why: XLA:CPU does not fuse a level + gradient kernel into one loop; it writes
    each intermediate to memory, which for 10^6 points meant 50-100 MB of fresh
    temporaries per call. Per block they stay in cache, and the temporary memory
    is bounded by the block.
    """
    block = POINT_BLOCK if block is None else int(block)
    v = jnp.asarray(v, jnp.float64)
    batch = v.shape[:-1]
    n = math.prod(batch)
    if n < 2 * block:
        return kernel(v)
    kernel = kernel if block_kernel is None else block_kernel
    flat = v.reshape(n, v.shape[-1])
    one = jax.eval_shape(kernel, jax.ShapeDtypeStruct((block, v.shape[-1]), v.dtype))
    outs = blocks_in_place(
        lambda at: _as_tuple(kernel(jax.lax.dynamic_slice_in_dim(flat, at, block))),
        -(-n // block),
        lambda i: jnp.minimum(i * block, n - block),
        n,
    )
    shaped = tuple(o.reshape(batch + o.shape[1:]) for o in outs)
    return shaped if isinstance(one, tuple) else shaped[0]


def opaque_if_blocked(v: Any, tree: Any, block: int | None = None) -> Any:
    """``tree`` (the parameters a pointwise kernel closes over) behind an
    ``optimization_barrier`` when :func:`pointwise_in_blocks` will evaluate the batch
    ``v`` in blocks, else ``tree`` itself.

    Why: parameters that are compile-time constants (a shape closed over by the
    caller's ``jax.jit``, the natural way to write it) are folded into the block
    loop, and XLA:CPU then compiled it into much slower code: level + gradient of
    10^6 points 188 ms against 53 ms with the same shape passed as an argument
    (BentCuboid; its level alone 127 against 19 ms; the Lp norm of a Cuboid 69
    against 27 ms; 2026-12-25, this 2-core machine). Behind the barrier the loop is
    compiled as for traced parameters (29 ms for that bent level;
    ``benchmarks/geometry.py``, closed-over line: bent level + gradient 230-236 ->
    54-58 ms). Values and derivatives are unchanged: the barrier is the identity.
    """
    block = POINT_BLOCK if block is None else int(block)
    n = math.prod(jnp.shape(v)[:-1])
    return jax.lax.optimization_barrier(tree) if n >= 2 * block else tree


def _as_tuple(x: Any) -> tuple[Any, ...]:
    return x if isinstance(x, tuple) else (x,)
