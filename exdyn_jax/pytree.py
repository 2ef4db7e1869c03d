"""Frozen dataclasses as JAX pytrees (``pytree_dataclass``, ``static_field``)
and ``replace``, for the packages around ``exdyn_jax`` that define parameter
pytrees of their own.

The public face of :mod:`exdyn_jax._pytree`, where ``exdyn_jax``'s own
modules take them from.
"""

from exdyn_jax._pytree import pytree_dataclass, replace, static_field

__all__ = ["pytree_dataclass", "replace", "static_field"]
