"""XLA:CPU compiler settings that make the tools compile faster at the same speed.

XLA:CPU generates the code of each fused kernel with one of two emitters: the
newer MLIR-based "fusion emitters" (the default in this jaxlib) or the older
LLVM IR emitters. For this project's programs, a few hundred small fused
kernels per simulator step, the older emitters compile markedly faster and
give bit-identical results at about the same run time: with so many small
kernels, compilation is what a user waits for (figures in
``docs/benchmarks.md``, "XLA:CPU options").

The exception is the Monte-Carlo batch engine (:class:`montecarlo.engine.DigBatch`,
built on :func:`exdyn_jax.simulation.simulate_batch`), whose long, wide kernels
the newer emitters vectorise better: with thousands of digs at once the run
time, not the compile, is what counts, and it is clearly shorter with them
(same section of the docs). Its chunks are compiled with
:data:`BATCH_COMPILER_OPTIONS`, which overrides the process-wide flag for that
program only (JAX accepts compiler options on top-level jits only, so a direct
caller of ``simulate_batch`` gets the process's settings).

XLA reads its flags once, when JAX creates the CPU backend, so the choice has to
be made before the first computation of the process. The ``exdyn`` command does
it on start; library users call :func:`use_fast_compile` first thing (the
notebooks do), or set ``XLA_FLAGS`` themselves. ``EXDYN_FAST_COMPILE=off``
(``0``, ``no``, ``false``) keeps XLA's defaults, and a flag the user's
``XLA_FLAGS`` already sets is left as it is. GPU and other backends ignore it.
"""

from __future__ import annotations

import os

__all__ = ["BATCH_COMPILER_OPTIONS", "FAST_COMPILE_FLAGS", "fast_compile_xla_flags", "use_fast_compile"]

#: ``XLA_FLAGS`` entries that :func:`use_fast_compile` adds.
FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)

#: ``jax.jit(..., compiler_options=...)`` of the batch engine: XLA:CPU's
#: fusion emitters whatever the process-wide flags say (throughput first).
BATCH_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": True}

_OFF = {"0", "off", "no", "false"}


def fast_compile_xla_flags(current: str = "", flags=FAST_COMPILE_FLAGS) -> str:
    """``current`` (an ``XLA_FLAGS`` value) with ``flags`` (default: the
    fast-compile flags) added, except those whose option it already sets."""
    present = {tok.split("=", 1)[0] for tok in current.split()}
    extra = [flag for flag in flags if flag.split("=", 1)[0] not in present]
    return " ".join([current.strip(), *extra]).strip()


def _backend_started() -> bool:
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - a JAX without the module: assume not started
        return False
    return bool(xla_bridge.backends_are_initialized())


def use_fast_compile() -> bool:
    """Add :data:`FAST_COMPILE_FLAGS` to ``$XLA_FLAGS`` for this process.

    Returns True when the flags will apply: JAX has not created its backend
    yet and ``$EXDYN_FAST_COMPILE`` does not turn them off. Otherwise it
    changes nothing and returns False (computations already run keep the
    backend's settings for the life of the process).
    """
    if os.environ.get("EXDYN_FAST_COMPILE", "").strip().lower() in _OFF or _backend_started():
        return False
    os.environ["XLA_FLAGS"] = fast_compile_xla_flags(os.environ.get("XLA_FLAGS", ""))
    return True
