"""Trigonometry for the inner loop: ``sincos`` (one range reduction for both),
``atan2`` (selects and polynomials that vectorise), ``inv_sqrt`` and
``vector_sqrt`` (square roots that stay vectorised in float64 without
AVX-512) and the identities that keep XLA from duplicating or differentiating
through it (``runtime_identity``, ``primal_identity``).

The public face of :mod:`exdyn_jax._trig`, where ``exdyn_jax``'s own modules
take them from.
"""

from exdyn_jax._trig import atan2, inv_sqrt, primal_identity, runtime_identity, sincos, vector_sqrt

__all__ = ["atan2", "inv_sqrt", "primal_identity", "runtime_identity", "sincos", "vector_sqrt"]
