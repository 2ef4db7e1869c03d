"""Compile a program in a background thread while the caller does other work.

XLA compiles in C++ without holding Python's GIL, so on a machine with more
than one core a compilation started early runs beside the caller's own work
(the least-squares fit, the force-noise weights). JAX's caches are per
process, not per thread: once the background call has run, the caller's call
with the same argument types finds the compiled program. Until then the
caller must not make that call itself, or it compiles a second copy; it waits
for the background one with :func:`wait` first.

One worker thread runs the calls in the order they were started. The thread
gets the caller's ``jax_enable_x64`` setting (a ``jax.enable_x64`` context is
thread-local). A call that fails is only forgotten: the caller then compiles
in its own thread and meets the error there, reported the ordinary way. A
compilation still running when the interpreter exits delays the exit until it
ends.

``EXDYN_BACKGROUND_COMPILE=off`` (``0``, ``no``, ``false``) turns it off: then
:func:`start` runs nothing and the caller compiles as it goes, as it must on a
machine with one core, where there is nothing to overlap with.
"""

from __future__ import annotations

import concurrent.futures
import os
import threading
from collections.abc import Callable, Hashable
from typing import Any

import jax

__all__ = ["enabled", "pending", "signature", "start", "wait"]

_LOCK = threading.Lock()
_PENDING: dict[Hashable, concurrent.futures.Future] = {}
_EXECUTOR: concurrent.futures.ThreadPoolExecutor | None = None
_OFF = {"0", "off", "no", "false"}


def enabled() -> bool:
    """Whether background compilation is on: more than one CPU core, and
    ``$EXDYN_BACKGROUND_COMPILE`` does not turn it off."""
    return (os.cpu_count() or 1) > 1 and os.environ.get("EXDYN_BACKGROUND_COMPILE", "").strip().lower() not in _OFF


def signature(*trees: Any) -> Hashable:
    """What a jitted call on ``trees`` is compiled for: their tree structure
    (static fields included) and each leaf's type (shape, dtype, weak type)."""
    leaves, treedef = jax.tree_util.tree_flatten(trees)
    return treedef, tuple(jax.typeof(leaf) for leaf in leaves)


def start(key: Hashable, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
    """Run ``fn(*args)`` in the background thread, unless a call for ``key``
    is pending already (its future is returned then). ``fn`` should compile
    what the caller will run, by calling it on arguments of the same types at
    negligible cost (a loop run for zero steps, say). When not
    :func:`enabled`, runs nothing and returns a finished future."""
    global _EXECUTOR
    if not enabled():
        done: concurrent.futures.Future = concurrent.futures.Future()
        done.set_result(None)
        return done
    x64 = bool(jax.config.jax_enable_x64)

    def run():
        with jax.enable_x64(x64):
            return fn(*args)

    with _LOCK:
        future = _PENDING.get(key)
        if future is None:
            if _EXECUTOR is None:
                _EXECUTOR = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="exdyn-compile")
            future = _PENDING[key] = _EXECUTOR.submit(run)
        return future


def wait(key: Hashable) -> bool:
    """Wait for the background call started for ``key``, if any, and forget
    it. Returns True when one ran and succeeded."""
    with _LOCK:
        future = _PENDING.pop(key, None)
    if future is None:
        return False
    try:
        future.result()
    except Exception:  # noqa: BLE001 - the caller compiles itself and meets the error there
        return False
    return True


def pending() -> int:
    """How many started calls no :func:`wait` has collected yet."""
    with _LOCK:
        return len(_PENDING)
