"""Loop carries as a few flat arrays, and initial carries that trace like the state.

Trade-off. XLA:CPU emits at least one kernel per element of a loop carry, so a
carry of forty scalars costs forty kernel launches a step. Stacked into one
array per group (the plant state, the measurement, the figures of merit) it
costs a few, and the unstacking is slicing that XLA fuses into its readers.
Under ``vmap`` each scalar is a ``(B,)`` array and the stacking would copy the
batch every step, so the batch loops carry the pytrees as they are
(:class:`exdyn_jax.sim_options.SimOptions` ``flat_carry``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["follow", "stack_scalars", "unstack_scalars"]


def stack_scalars(tree):
    """The scalar leaves of ``tree`` as one ``(n,)`` array (``None`` for an empty tree)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.stack(leaves) if leaves else None


def unstack_scalars(flat, like):
    """The pytree of the structure of ``like`` whose scalar leaves are the entries of ``flat``."""
    treedef = jax.tree_util.tree_structure(like)
    if flat is None:
        return jax.tree_util.tree_unflatten(treedef, [])
    return jax.tree_util.tree_unflatten(treedef, [flat[i] for i in range(treedef.num_leaves)])


def follow(tree, ref):
    """``tree`` unchanged in value, but traced as depending on the scalar ``ref``.

    Why: a scan's initial accumulators are constants, so under ``vmap`` they
    start unbatched and under ``jvp`` without a tangent; the body makes them
    batched and differentiated, and JAX then traces the body again (once per
    transformation, and an inner scan again within each pass). Started batched
    and with a tangent, like the state they follow, they trace once. ``ref`` is
    read only through ``isfinite`` and ``0 * ref`` where finite, so a
    non-finite initial state still leaves the accumulators at their values.
    """
    ok = jnp.isfinite(ref)

    def one(leaf):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            return leaf + jnp.where(ok, 0.0 * ref, 0.0).astype(leaf.dtype)
        return jnp.where(ok, leaf, leaf)
    return jax.tree.map(one, tree)
