"""What CPU a run or a benchmark ran on: its model and its vector extensions.

A Monte-Carlo run's numbers are bit-identical only on CPUs for which XLA emits
the same code, and its speed depends on the vector width XLA can use, so
``summary.json`` and the benchmarks record both. XLA:CPU targets the host's
widest extensions unless ``--xla_cpu_max_isa`` (in ``XLA_FLAGS``) caps them;
the cap is reported beside them.
"""

from __future__ import annotations

import os
import platform

__all__ = ["VECTOR_FLAGS", "cpu_info", "cpu_line"]

#: the /proc/cpuinfo flags that say which vector instructions XLA may use
VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512bw", "avx512vl", "avx512_bf16",
                "avx512_fp16", "amx_tile", "asimd", "sve")


def _cpuinfo() -> tuple[str, set[str]]:
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "Model", "cpu model") and not model:
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), flags


def _max_isa() -> str | None:
    for token in os.environ.get("XLA_FLAGS", "").split():
        if token.startswith("--xla_cpu_max_isa="):
            return token.split("=", 1)[1]
    return None


def cpu_info() -> dict:
    """``{"model", "cores", "vector_extensions", "xla_max_isa"}`` of this host
    (``xla_max_isa``: the ``--xla_cpu_max_isa`` cap, ``None`` when XLA uses them all)."""
    model, flags = _cpuinfo()
    return {
        "model": model,
        "cores": os.cpu_count(),
        "vector_extensions": [f for f in VECTOR_FLAGS if f in flags],
        "xla_max_isa": _max_isa(),
    }


def cpu_line() -> str:
    """:func:`cpu_info` in one line, for benchmark output."""
    info = cpu_info()
    isa = " ".join(info["vector_extensions"]) or "unknown"
    cap = f", XLA capped at {info['xla_max_isa']}" if info["xla_max_isa"] else ""
    return f"cpu={info['model']} ({info['cores']} cores; {isa}{cap})"
