"""Per-sample programs run in fixed-size chunks: one compilation for any number of samples.

A jitted function of ``N`` samples compiles once per ``N``, and the
identification meets many: the stacked training samples, each held-out log,
each log of the outputs. Its per-sample programs (the regressor, the ram
torques) are slow to trace and compile and quick to run, so compiling them
again for a log of another length costs far more than the work itself
(figures in ``docs/benchmarks.md``, "Compile times and the compilation
cache"). :func:`in_chunks` calls such a
program on consecutive chunks of :data:`SAMPLE_CHUNK` samples, the last one
padded with copies of the last sample (valid inputs, whose outputs are
dropped), so one compiled program serves every length.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

__all__ = ["SAMPLE_CHUNK", "in_chunks", "per_sample_leaves"]

#: Samples per compiled call. Per-sample work is microseconds, so padding a
#: short log up to a whole chunk costs far less than another compilation.
SAMPLE_CHUNK = 1024


def in_chunks(fn: Callable[[Any, Any], Any], shared: Any, per_sample: Any, n: int, chunk: int = SAMPLE_CHUNK) -> Any:
    """``fn(shared, part)`` for consecutive chunks ``part`` of ``per_sample``.

    Args:
        fn: a jitted function of ``(shared, part)`` returning a pytree of
            arrays whose leading axis is the chunk's samples.
        shared: passed whole to every call (the machine, say).
        per_sample: a pytree whose every leaf has ``n`` rows (``(n, ...)``);
            None leaves stay None.
        n: the number of samples (0 makes one call on the empty inputs).
        chunk: samples per call.

    Returns:
        ``fn``'s outputs as numpy arrays with ``n`` rows: the chunks'
        concatenated, the padding dropped.
    """
    if n == 0:  # nothing to pad from: the empty call itself
        return jax.tree_util.tree_map(np.asarray, fn(shared, per_sample))
    pad = (-n) % chunk

    def padded(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]) if pad else x

    per_sample = jax.tree_util.tree_map(padded, per_sample)
    outs = [fn(shared, jax.tree_util.tree_map(lambda x, a=a: x[a:a + chunk], per_sample)) for a in range(0, n + pad, chunk)]
    return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs])[:n], *outs)


def per_sample_leaves(tree: Any, n: int) -> Any:
    """``tree`` with every scalar leaf repeated to ``(n,)`` (leaves already
    ``(n,)`` as they are), so that one vmapped program serves a constant and a
    per-sample value alike; None stays None."""
    if tree is None:
        return None
    return jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (n,)) if np.shape(x) == () else np.asarray(x), tree)
