"""The classical fourth-order Runge-Kutta step of the plant (:func:`rk4`).

One set of coefficients and one order of the sums, in two layouts of the same
arithmetic (they agree to rounding): the stages as a ``lax.scan`` over their
coefficients, so that the plant's right-hand side is compiled once, or written
out, so that the first stage can reuse the kinematics and soil force the
controller has already evaluated (:class:`exdyn_jax.sim_options.SimOptions`
``stages``).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from exdyn_jax._xla.flat_carry import stack_scalars, unstack_scalars
from exdyn_jax._xla.packing import unpack
from exdyn_jax.plant import Plant, PlantState, plant_derivative

__all__ = ["rk4", "step_lengths"]

_OFFSETS = (0.5, 0.5, 1.0, 0.0)  # where the next stage is, in steps
_WEIGHTS = (1.0, 2.0, 2.0, 1.0)  # in sixths of a step


def rk4(plant: Plant, state: PlantState, ram_forces, dt, *, stages: str = "scan", solve: str = "cholesky",
        barrier=None, barrier_solve: bool = False, first=None, packed=None) -> PlantState:
    """One RK4 step of length ``dt`` (s) with held ram forces (3-tuple, N).

    Args:
        plant: the machine and the soil (unused with ``packed``).
        state: the plant state, entries scalars (joints as 3-tuples).
        ram_forces: the held ram forces.
        dt: step, s.
        stages: ``"scan"`` or ``"unrolled"``.
        solve, barrier, barrier_solve: see :func:`exdyn_jax.plant.plant_derivative`.
        first: ``(Configuration, SoilTerms)`` at ``state`` for the first stage
            (``"unrolled"`` only).
        packed: ``(vectors, others, layout, pick)``: the plant packed with the
            loop's other constants (:mod:`exdyn_jax._xla.packing`); each stage
            unpacks it and ``pick`` takes the :class:`Plant` out (``"scan"`` only).
    """
    dtype = jnp.result_type(state.cut)
    if stages == "unrolled":
        return _rk4_written_out(plant, state, ram_forces, dt, dtype, solve=solve, barrier=barrier,
                                barrier_solve=barrier_solve, first=first)
    offsets = jnp.asarray(_OFFSETS, dtype=dtype) * dt
    weights = jnp.asarray(_WEIGHTS, dtype=dtype) * (dt / 6)
    x0 = stack_scalars(state)
    size = x0.shape[0]

    if packed is None:
        operands, layout, pick = plant, None, None
    else:
        vectors, others, layout, pick = packed
        operands = (vectors, others)
    treedef = jax.tree_util.tree_structure(state)
    rule = _StageRule(treedef, layout, pick, solve, barrier_solve)

    # the stage carry is one flat array: XLA:CPU emits a kernel per carry element
    def stage(carry, coef):
        trial, total = carry[:size], carry[size:]
        k = _stage_derivative(trial, operands, ram_forces, barrier, rule)
        return jnp.concatenate([x0 + coef[0] * k, total + coef[1] * k]), None

    out, _ = jax.lax.scan(stage, jnp.concatenate([x0, x0]), jnp.stack([offsets, weights], axis=1))
    return unstack_scalars(out[size:], state)


class _StageRule(NamedTuple):
    """The static part of a scanned stage: the state's structure, the packing and the solve."""

    treedef: Any
    layout: Any
    pick: Any
    solve: str
    barrier_solve: bool


# Rematerialised in reverse mode: otherwise the stage scan stacks every
# intermediate of the right-hand side as a (4,) residual, and XLA:CPU copies
# each of them between the forward and backward stage loops, a kernel apiece
# every step; saving only the stage's inputs is faster to run and to compile.
# prevent_cse is off because the scan already keeps the recomputation apart.
@functools.partial(jax.checkpoint, prevent_cse=False, static_argnums=(4,))
def _stage_derivative(trial, operands, ram_forces, barrier, rule: _StageRule):
    plant = operands if rule.layout is None else rule.pick(unpack(operands[0], operands[1], rule.layout))
    state = jax.tree_util.tree_unflatten(rule.treedef, [trial[i] for i in range(rule.treedef.num_leaves)])
    k = plant_derivative(plant, state, ram_forces, solve=rule.solve, barrier=barrier, barrier_solve=rule.barrier_solve)
    return stack_scalars(k)


def _rk4_written_out(plant, state, ram_forces, dt, dtype, *, solve, barrier, barrier_solve, first):
    offsets = [jnp.asarray(c, dtype) * dt for c in _OFFSETS[:3]]
    weights = [jnp.asarray(c, dtype) * (dt / 6) for c in _WEIGHTS]
    trial, total = state, state
    for i in range(4):
        k = plant_derivative(plant, trial, ram_forces, solve=solve, barrier=barrier, barrier_solve=barrier_solve,
                             at=first if i == 0 else None)
        if i < 3:
            trial = jax.tree_util.tree_map(lambda x, d, c=offsets[i]: x + c * d, state, k)
        total = jax.tree_util.tree_map(lambda x, d, c=weights[i]: x + c * d, total, k)
    return total


def step_lengths(period, substeps: int, breaks):
    """The lengths (s) of ``substeps + len(breaks)`` steps that cover ``period``:
    the uniform grid of ``substeps`` steps with the times ``breaks`` (each in
    ``0 .. period``) added as step ends. A break on a grid point, or at the
    period's end, gives a step of zero length, which leaves the state as it is.
    ``(substeps + len(breaks),)``, in the dtype of the breaks."""
    dtype = jnp.result_type(*breaks)
    grid = [jnp.asarray(period * k / substeps, dtype) + 0.0 * breaks[0] for k in range(substeps + 1)]
    points = jnp.sort(jnp.stack(grid + [jnp.clip(b, 0.0, period) for b in breaks]))
    return points[1:] - points[:-1]
