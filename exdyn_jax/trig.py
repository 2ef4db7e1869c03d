"""Trigonometry for the inner loop: ``sincos`` (one range reduction for both)
and the identities that keep XLA from duplicating or differentiating through
it (``runtime_identity``, ``primal_identity``).

The public face of :mod:`exdyn_jax._trig`, where ``exdyn_jax``'s own modules
take them from.
"""

from exdyn_jax._trig import primal_identity, runtime_identity, sincos

__all__ = ["primal_identity", "runtime_identity", "sincos"]
