"""Fusion barriers: identities that XLA cannot see through.

Trade-off. XLA:CPU fuses elementwise work into kernels and, when a value has
several readers in different kernels, recomputes it inside each of them. In a
batched time loop the chain geometry, the soil force and the inertia solve
each have dozens of readers, so without a barrier they are evaluated many
times per step. A barrier materialises them once, at the cost of a
``lax.cond`` (a few microseconds per evaluation whatever the batch size): it
pays from a few hundred samples up and costs time on one trajectory. The
simulator places them where :class:`exdyn_jax.sim_options.SimOptions`
``fusion_barriers`` asks for them; ``flag=None`` makes each one a no-op.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

__all__ = ["primal_identity", "runtime_identity"]


def runtime_identity(flag, tree):
    """An identity XLA cannot see through: a fusion barrier on CPU.

    ``lax.cond`` on a run-time predicate that is always true, with branches that
    are not pure pass-throughs (JAX would forward those and drop the cond);
    floating, integer and boolean leaves keep their dtype.
    Every value crossing it is materialised once, so downstream fusions read it
    instead of recomputing it. It costs microseconds per evaluation, so it pays
    only for large batches; ``flag=None`` makes it a no-op.
    """
    if flag is None:
        return tree
    return lax.cond(flag, lambda t: jax.tree_util.tree_map(_touch, t), lambda t: t, tree)


def _touch(v):
    # an operation that is the identity but that neither JAX nor XLA folds away
    # (x + 0.0 is not x for x = -0.0; x ^ 0 on booleans and integers keeps the dtype)
    if jnp.issubdtype(jnp.result_type(v), jnp.inexact):
        return v + 0.0
    return v ^ jnp.zeros_like(v)


@jax.custom_jvp
def primal_identity(flag, tree):
    """:func:`runtime_identity` on the values only: in forward mode the
    tangents pass straight through (no barrier), so that a batch of tangent
    directions reads the values materialised once per trajectory instead of
    recomputing them in every direction's lane, while the tangent arithmetic
    still fuses freely."""
    return runtime_identity(flag, tree)


@primal_identity.defjvp
def _primal_identity_jvp(primals, tangents):
    flag, tree = primals
    return runtime_identity(flag, tree), tangents[1]
