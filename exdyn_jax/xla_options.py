"""XLA:CPU compiler settings that make the tools compile faster at the same speed
(``use_fast_compile``, ``FAST_COMPILE_FLAGS``, ``fast_compile_xla_flags``) and the
batch engine's per-program options (``BATCH_COMPILER_OPTIONS``), and the
steps per inner scan the simulator picks by default (``chunk_rows``).

The public face of :mod:`exdyn_jax._xla.compiler` and
:mod:`exdyn_jax._xla.chunked_scan`, whose docstrings give the trade-offs.
"""

from exdyn_jax._xla.chunked_scan import chunk_rows
from exdyn_jax._xla.compiler import BATCH_COMPILER_OPTIONS, FAST_COMPILE_FLAGS, fast_compile_xla_flags, use_fast_compile

__all__ = ["BATCH_COMPILER_OPTIONS", "FAST_COMPILE_FLAGS", "chunk_rows", "fast_compile_xla_flags", "use_fast_compile"]
