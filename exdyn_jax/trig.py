"""Trigonometry for the inner loop: ``sincos`` (one range reduction for both),
``atan2`` (selects and polynomials that vectorise) and the identities that keep
XLA from duplicating or differentiating through it (``runtime_identity``,
``primal_identity``).

The public face of :mod:`exdyn_jax._trig`, where ``exdyn_jax``'s own modules
take them from.
"""

from exdyn_jax._trig import atan2, primal_identity, runtime_identity, sincos

__all__ = ["atan2", "primal_identity", "runtime_identity", "sincos"]
