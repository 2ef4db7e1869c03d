"""Progress of the iterative fits, reported between compiled blocks of steps.

The optimisers (the simulation-error fit's Levenberg-Marquardt, the
equation-error fit's L-BFGS) run their iterations in a jit-compiled
``lax.while_loop``. A host callback inside that loop would report every step,
but JAX does not write programs with host callbacks to the persistent
compilation cache, and these are the programs that take longest to compile.
So the loop takes a run-time step limit instead: :func:`run_in_blocks` calls
it repeatedly, each call advancing the loop state by a block of steps, and
reports between calls. The limit is traced, so every block runs the same
compiled program, and the iterates are those of one uninterrupted loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple


class FitProgress(NamedTuple):
    """One report of an iterative fit.

    Attributes:
        stage: what is being fitted, e.g. ``"window states"`` (simulation error,
            first stage) or ``"L-BFGS"``.
        step: iterations (Levenberg-Marquardt: evaluated trial points) done
            in this stage.
        max_steps: the stage's iteration limit.
        cost: the objective at the current iterate (half the squared norm of the
            weighted residual; ``inf`` before the first evaluation).
        done: the stage has converged or reached its limit.
    """

    stage: str
    step: int
    max_steps: int
    cost: float
    done: bool


ProgressFn = Callable[[FitProgress], None]

# A block of steps aims at this much wall time between reports, s.
BLOCK_SECONDS = 0.5


def run_in_blocks(advance: Callable[[Any, int], Any], state, *, max_steps: int, status: Callable[[Any], tuple[int, float, bool]],
                  stage: str, progress: ProgressFn | None):
    """Run a step-limited loop to ``max_steps``, reporting between blocks.

    Args:
        advance: ``advance(state, limit) -> state``: runs the compiled loop
            from ``state`` until its step counter reaches ``limit`` (or it stops
            by itself).
        state: the loop state.
        max_steps: the iteration limit of the whole stage.
        status: ``status(state) -> (step, cost, stopped)``, read on the host.
        stage: the stage's name in the reports.
        progress: called with a :class:`FitProgress` after every block; ``None``
            runs the loop in one call.

    Returns:
        The final loop state.

    Blocks start at one step and double while a block takes less than
    :data:`BLOCK_SECONDS`, so that a fast loop pays for few calls and a slow one
    still reports about twice a second.
    """
    if progress is None:
        return advance(state, max_steps)
    block, step = 1, 0
    while True:
        t0 = time.perf_counter()
        state = advance(state, min(max_steps, step + block))
        step, cost, stopped = status(state)
        done = stopped or step >= max_steps
        progress(FitProgress(stage, step, max_steps, cost, done))
        if done:
            return state
        if time.perf_counter() - t0 < BLOCK_SECONDS:
            block *= 2


def strongly_typed(tree):
    """``tree`` with every leaf's weak type made strong (same dtype and values).

    A loop's start state must have exactly the types of the state the loop
    returns, or the second block would compile the loop again: JAX promotes a
    weakly typed start value (``jnp.asarray(0)``) to the strong type the body
    gives it, and the returned state then no longer matches the first call's.
    Use inside the jitted function that builds the start state."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.result_type(a)), tree)


def throttled(say: Callable[[str], None], every_s: float = 1.0) -> ProgressFn:
    """A :data:`ProgressFn` that prints a line through ``say`` at most every
    ``every_s`` seconds, and always the last report of a stage."""
    last = [-float("inf")]

    def report(p: FitProgress) -> None:
        now = time.perf_counter()
        if p.done or now - last[0] >= every_s:
            last[0] = now
            state = "done" if p.done else "running"
            say(f"  {p.stage}: step {p.step} of at most {p.max_steps}, cost {p.cost:.6g} ({state})")

    return report


__all__ = ["BLOCK_SECONDS", "FitProgress", "ProgressFn", "run_in_blocks", "strongly_typed", "throttled"]
