"""Atomic file writes (a reader never sees a half-written output) and
strict-JSON values, for the packages around ``exdyn_jax`` (the command line,
identification, tuning, Monte-Carlo).

The public face of :mod:`exdyn_jax._io`, where ``exdyn_jax``'s own modules
take them from.
"""

from exdyn_jax._io import atomic_write_bytes, atomic_write_text, current_umask, json_safe, write_folder

__all__ = ["atomic_write_bytes", "atomic_write_text", "current_umask", "json_safe", "write_folder"]
