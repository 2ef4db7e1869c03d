"""Trigonometry for the inner loop: ``sincos`` (one range reduction for both),
``atan2`` (selects and polynomials that vectorise), ``inv_sqrt`` and
``vector_sqrt`` (square roots that stay vectorised in float64 without
AVX-512) and the fusion barriers (``runtime_identity``, ``primal_identity``).

The public face of :mod:`exdyn_jax._xla.elementary` and
:mod:`exdyn_jax._xla.barriers`, for the other packages and the tests.
"""

from exdyn_jax._xla.barriers import primal_identity, runtime_identity
from exdyn_jax._xla.elementary import atan2, inv_sqrt, sincos, vector_sqrt

__all__ = ["atan2", "inv_sqrt", "primal_identity", "runtime_identity", "sincos", "vector_sqrt"]
