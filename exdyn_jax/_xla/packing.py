"""Loop constants packed into a few short vectors, for reverse mode.

Why: in a reverse-mode ``lax.scan`` every closed-over constant gets its own
cotangent accumulator in the backward loop, and XLA:CPU spends one kernel per
accumulator per iteration. The dig's machine, controller and soil hold about
80 scalars, so the gradient of a dig spent most of its backward steps adding
them up. Packed into vectors of at most :data:`CHUNK` elements (a vector of
64 float64 is 512 bytes, the most XLA:CPU's sequential thunk executor
accepts), they accumulate as a few vector adds, and the unpacking's
transpose (the vectors back to the leaves) runs once, outside the loops.
Inside a loop body the unpacked leaves are slices of the vectors, which XLA
fuses into their readers: the forward program is unchanged in cost.

Trade-off: under ``vmap`` the batched leaves no longer fit in the short
vectors, and the unpacking then costs more than it saves; the batch layouts
pass the constants as they are (:class:`exdyn_jax.sim_options.SimOptions`
``constants="plain"``).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["CHUNK", "Layout", "pack", "unpack"]

CHUNK = 64


class Layout(NamedTuple):
    """Static description of a packed pytree (hashable)."""

    treedef: Any
    slots: tuple  # per leaf: (dtype name, offset, shape) if packed, else None
    chunk: int


def pack(tree, chunk: int = CHUNK):
    """``(vectors, others, layout)``: the floating leaves of ``tree`` as a
    tuple of 1-D vectors of at most ``chunk`` elements per dtype, the other
    leaves as they are, and the static :class:`Layout` to :func:`unpack` them."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    flat: dict[str, list] = {}
    sizes: dict[str, int] = {}
    slots, others = [], []
    for leaf in leaves:
        arr = jnp.asarray(leaf)
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            slots.append(None)
            others.append(leaf)
            continue
        name = jnp.dtype(arr.dtype).name
        off = sizes.get(name, 0)
        slots.append((name, off, tuple(arr.shape)))
        flat.setdefault(name, []).append(jnp.ravel(arr))
        sizes[name] = off + math.prod(arr.shape)
    vectors = {}
    for name, parts in flat.items():
        v = jnp.concatenate(parts)
        vectors[name] = tuple(v[i:i + chunk] for i in range(0, v.shape[0], chunk))
    return vectors, tuple(others), Layout(treedef, tuple(slots), chunk)


def unpack(vectors, others, layout: Layout):
    """The pytree :func:`pack` packed."""
    leaves, rest = [], iter(others)
    for slot in layout.slots:
        if slot is None:
            leaves.append(next(rest))
            continue
        name, off, shape = slot
        size = math.prod(shape)
        pieces, o = [], off
        while o < off + size:
            c, r = divmod(o, layout.chunk)
            take = min(layout.chunk - r, off + size - o)
            pieces.append(vectors[name][c][r:r + take])
            o += take
        v = pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces)
        leaves.append(v.reshape(shape))
    return jax.tree_util.tree_unflatten(layout.treedef, leaves)
