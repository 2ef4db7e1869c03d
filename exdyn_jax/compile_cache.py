"""A persistent cache of XLA compilations for the command-line tools.

Compiling the closed-loop simulator and its derivatives takes seconds, while
running it often takes less (figures in ``docs/benchmarks.md``, "Compile times
and the compilation cache"). JAX can keep compiled executables on disk, keyed by the
program, the options and the device, so that the second ``exdyn`` run with the
same shapes loads them instead of compiling again. The CLI turns this on; the
library leaves the choice to the caller.

The folder is, in order of precedence: one already configured in JAX (for
example by ``$JAX_COMPILATION_CACHE_DIR``), ``$EXDYN_COMPILE_CACHE``, then
``$XDG_CACHE_HOME/exdyn-jax/xla``, then ``~/.cache/exdyn-jax/xla``. Setting
``EXDYN_COMPILE_CACHE=off`` (or ``0``, ``none``, empty) turns it off. Entries
are only written for compilations of at least ``min_compile_time_s``; the
folder can be deleted at any time.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

__all__ = ["cache_dir", "enable_compile_cache"]

_OFF = {"", "0", "off", "none", "false", "no"}


def cache_dir() -> Path | None:
    """The folder the CLI would cache compilations in, or None when turned off."""
    env = os.environ.get("EXDYN_COMPILE_CACHE")
    if env is not None:
        return None if env.strip().lower() in _OFF else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "exdyn-jax" / "xla"


def enable_compile_cache(path: str | os.PathLike | None = None, *, min_compile_time_s: float = 0.5) -> Path | None:
    """Point JAX's persistent compilation cache at ``path`` (default :func:`cache_dir`).

    Must run before the first compilation of the process to take effect for it.
    Returns the folder in use, or None when caching is off or the folder cannot
    be created (a read-only home, say): the tools then simply compile as usual.
    """
    configured = jax.config.jax_compilation_cache_dir
    if path is None and configured:
        return Path(configured)
    folder = Path(path) if path is not None else cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_time_s))
    return folder
