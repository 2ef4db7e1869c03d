"""One control period of the closed loop: :func:`step`.

    measure -> control -> clip to the rams' force limits -> integrate the plant

In the style of MuJoCo MJX, the model data (:class:`~exdyn_jax.plant.Plant`,
:class:`~exdyn_jax.controller.Controller`) are kept apart from the
:class:`State` (the plant's state and the controller's memory) and from the
static layout (:class:`~exdyn_jax.sim_options.SimOptions`); ``step`` is pure.
Every closed loop of the project is a scan (and for batches a vmap) over it:
:func:`~exdyn_jax.simulation.simulate`, :func:`~exdyn_jax.simulation.simulate_batch`
and, through them, the Monte-Carlo engine and the tuner's step experiments.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from exdyn_jax.controller import Controller, control_torque_scalar, nominal_machine
from exdyn_jax.integrator import rk4
from exdyn_jax.plant import Plant, PlantState, configuration, soil_terms
from exdyn_jax.sim_options import SimOptions

__all__ = ["Signals", "State", "StepInputs", "fusion_barrier", "step"]


class State(NamedTuple):
    """What a closed loop carries from one control period to the next.

    Attributes:
        plant: the :class:`~exdyn_jax.plant.PlantState` (joints as 3-tuples of scalars).
        measured: the previous period's measurement ``(q, qd)`` (3-tuples) for a
            controller with a one-sample delay; ``None`` otherwise.
    """

    plant: PlantState
    measured: Any = None


class StepInputs(NamedTuple):
    """What one control period reads besides the state (entries scalars; 3-tuples per joint).

    Attributes:
        k: the period's index (int32), read by the fusion barriers and the divergence report.
        q_d, qd_d, qdd_d: the reference and its rates, rad, rad/s, rad/s^2.
        tip_d: the desired edge position ``(x0, z)``, m.
        load_d: the desired load torque ``-J^T F_tip_d``, N m.
        ff: the feed-forward torque (torque-space gains) or ``load_d``
            (computed-torque gains), N m.
        noise_q, noise_qd: the sensor noise added to the measurement, or ``None``.
    """

    k: Any
    q_d: tuple
    qd_d: tuple
    qdd_d: tuple
    tip_d: tuple
    load_d: tuple
    ff: tuple
    noise_q: Any = None
    noise_qd: Any = None


class Signals(NamedTuple):
    """The period's signals, at its start (3-tuples per joint or ram, scalars).

    Attributes:
        q, qd: joint angles and rates; tip: the edge ``(x0, z)``, m;
        ram_length: m; ram_force: applied (clipped) force, N; ram_force_cmd:
        commanded force, N; ram_power: ``F_k * dL_k/dt``, W; f_tip: soil force
        on the edge ``(fx, fz)``, N; saturated: whether each ram is at a force
        limit; cut: the cut length, m.
    """

    q: tuple
    qd: tuple
    tip: tuple
    ram_length: tuple
    ram_force: tuple
    ram_force_cmd: tuple
    ram_power: tuple
    f_tip: tuple
    saturated: tuple
    cut: Any


def fusion_barrier(options: SimOptions, k):
    """The run-time ``True`` the fusion barriers branch on (the period index is never
    negative; unbatched under ``vmap``, so the barriers stay conditionals), or ``None``."""
    return None if options.fusion_barriers == "off" else (k >= 0)


def step(plant: Plant, controller: Controller, state: State, inputs: StepInputs, period,
         options: SimOptions = SimOptions(), *, nominal=None, packed=None) -> tuple[State, Signals]:
    """One control period: measure, control, clip, integrate ``options.substeps`` RK4 steps.

    Args:
        plant: the true machine and the soil.
        controller: gains, mass offset, sensor noise, delay.
        state: the :class:`State` at the period's start.
        inputs: the period's :class:`StepInputs`.
        period: the control period, s (the ram forces are held over it).
        options: the static layout.
        nominal: the controller's model of the machine, when the caller has it
            (default: ``nominal_machine(plant.machine, controller.mass_offset)``).
        packed: the loop's constants packed for reverse mode (see
            :func:`exdyn_jax.integrator.rk4`), with ``options.constants == "packed"``.

    Returns:
        ``(state after the period, Signals at its start)``.
    """
    barrier = fusion_barrier(options, inputs.k)
    machine = plant.machine
    nominal = nominal_machine(machine, controller.mass_offset) if nominal is None else nominal
    q, qd, cut = state.plant.q, state.plant.qd, state.plant.cut
    here = configuration(machine, q, barrier)
    if inputs.noise_q is not None:
        measured = (tuple(q[i] + inputs.noise_q[i] for i in range(3)), tuple(qd[i] + inputs.noise_qd[i] for i in range(3)))
    else:
        measured = (q, qd)
    q_m, qd_m = state.measured if controller.delay else measured
    at_m = here if q_m is q else configuration(machine, q_m, barrier)

    soil = soil_terms(plant, here, qd, cut, barrier)
    f_tip = soil.force  # what a force sensor at the edge reads
    load = tuple(-(at_m.jx[i] * f_tip[0] + at_m.jz[i] * f_tip[1]) for i in range(3))
    e_m = tuple(inputs.q_d[i] - q_m[i] for i in range(3))
    ed_m = tuple(inputs.qd_d[i] - qd_m[i] for i in range(3))
    tau = control_torque_scalar(nominal, controller.gains, at_m.geo, qd_m, e_m, ed_m, inputs.qdd_d, inputs.ff, load,
                                inputs.load_d)
    cmd = tuple(tau[i] / at_m.levers[i] for i in range(3))  # Gamma^-1 tau (Gamma is diagonal)
    push, pull = machine.rams.force_push, machine.rams.force_pull
    forces = tuple(jnp.clip(cmd[i], -pull[i], push[i]) for i in range(3))
    saturated = tuple(forces[i] != cmd[i] for i in range(3))

    h = period / options.substeps
    new = state.plant
    for i in range(options.substeps):  # static, small
        reuse = i == 0 and options.stages == "unrolled"
        new = rk4(plant, new, forces, h, stages=options.stages, solve=options.solve, barrier=barrier,
                  barrier_solve=options.fusion_barriers == "full", first=(here, soil) if reuse else None, packed=packed)

    tip = (here.tip[0] + machine.links.a1, here.tip[1])
    power = tuple(forces[i] * here.levers[i] * qd[i] for i in range(3))
    signals = Signals(q, qd, tip, here.lengths, forces, cmd, power, f_tip, saturated, cut)
    return State(new, measured if controller.delay else None), signals
