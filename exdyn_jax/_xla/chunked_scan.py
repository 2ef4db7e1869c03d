"""A time loop as an outer scan over chunks of steps and an inner scan over each chunk.

Trade-off. XLA:CPU runs a loop body's kernels one after the other, without the
overhead of its concurrent thunk scheduler, only if every buffer they touch is
at most :data:`SEQUENTIAL_BYTES` (the executor's sequential-execution
threshold). A scan that slices each step's row out of an ``(N, K)`` table of
per-step inputs touches the whole table in every step; an inner scan over a
chunk of a few rows touches only the chunk. That makes one trajectory's forward
run faster and leaves its gradient unchanged. Batched, the chunks no longer fit
under the threshold and only add compile time, so the batch layouts use a plain
scan (:class:`exdyn_jax.sim_options.SimOptions` ``chunk=1``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["SEQUENTIAL_BYTES", "chunk_rows", "scan_in_chunks"]

#: The largest buffer (bytes) that XLA:CPU's sequential executor accepts.
SEQUENTIAL_BYTES = 512


def chunk_rows(table) -> int:
    """Rows of the per-step input ``table`` ``(N, K)`` per inner scan: as many as
    fit in :data:`SEQUENTIAL_BYTES`, or 1 (no chunks)."""
    rows = SEQUENTIAL_BYTES // (table.shape[1] * table.dtype.itemsize)
    return rows if rows >= 2 else 1


def scan_in_chunks(step, carry, xs, chunk: int, unroll: int = 1):
    """``lax.scan(step, carry, xs)`` as an outer scan over chunks of ``chunk``
    steps and an inner scan over each chunk; the same results to the bit.

    The steps are padded to a whole number of chunks by repeating the last
    input; a padded step leaves the carry as it was, and its outputs are
    dropped."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if chunk <= 1 or n < 2 * chunk:
        return jax.lax.scan(step, carry, xs, unroll=unroll)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n

    def blocks(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    live = (jnp.arange(n_chunks * chunk) < n).reshape(n_chunks, chunk)

    def inner(c, inputs):
        x, ok = inputs
        new, y = step(c, x)
        if pad:
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, c)
        return new, y

    def outer(c, inputs):
        return jax.lax.scan(inner, c, inputs, unroll=unroll)

    carry, ys = jax.lax.scan(outer, carry, (jax.tree_util.tree_map(blocks, xs), live))
    ys = jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:n], ys)
    return carry, ys
