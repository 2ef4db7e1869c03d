"""Loop constants packed into a few short vectors for reverse mode
(``pack``, ``unpack``, their ``Layout`` and the vector length ``CHUNK``).

The public face of :mod:`exdyn_jax._xla.packing`, which the simulator uses.
"""

from exdyn_jax._xla.packing import CHUNK, Layout, pack, unpack

__all__ = ["CHUNK", "Layout", "pack", "unpack"]
