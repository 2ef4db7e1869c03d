"""One control period of the closed loop: :func:`step`.

    measure -> control -> clip to the rams' force limits -> integrate the plant

On the hydraulic drive (a plant state with a ``drive``) the clipped ram
forces go through the inner loop (:mod:`exdyn_jax.inner_loop`) to spool
commands, and the plant integrates the pressures too.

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

import jax
import jax.numpy as jnp

from exdyn_jax.controller import Controller, control_torque_scalar, controller_model
from exdyn_jax.drive_capability import ram_force_limits
from exdyn_jax.hydraulic_drive import end_stop_force, ram_force, ram_parameters, spool_zero_crossings, supply_flows
from exdyn_jax.inner_loop import default_inner_loop, spool_commands
from exdyn_jax.integrator import rk4, step_lengths
from exdyn_jax.plant import Plant, PlantState, configuration, end_stop_forces, soil_terms
from exdyn_jax.sim_options import SimOptions

__all__ = ["DriveSignals", "Signals", "State", "StepInputs", "fusion_barrier", "step"]


class State(NamedTuple):
    """What a closed loop carries from one control period to the next.

    Attributes:
        plant: the :class:`~exdyn_jax.plant.PlantState` (joints as 3-tuples of scalars).
        measured: the previous period's measurement ``(q, qd)`` (3-tuples) for a
            controller with a one-sample delay, on the hydraulic drive
            ``(q, qd, (p_head, p_rod))``; ``None`` without a delay.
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
        noise_p: on the hydraulic drive, the pressure sensors' noise
            ``(head, rod)`` (3-tuples, Pa), or ``None``.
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
    noise_p: Any = None


class DriveSignals(NamedTuple):
    """The hydraulic drive's signals at a period's start (3-tuples per ram).

    Attributes:
        p_head, p_rod: chamber pressures, Pa (absolute); spool: spool
        positions; spool_cmd: spool commands (after the valve's clip);
        relief: whether a port relief of the ram is open (a chamber above
        ``rams.relief_pressure``); pump_flow: the pump's delivered flow, m^3/s
        (scalar; :func:`~exdyn_jax.hydraulic_drive.supply_flows`).
    """

    p_head: tuple
    p_rod: tuple
    spool: tuple
    spool_cmd: tuple
    relief: tuple
    pump_flow: Any


class Signals(NamedTuple):
    """The period's signals, at its start (3-tuples per joint or ram, scalars).

    Attributes:
        q, qd: joint angles and rates; tip: the edge ``(x0, z)``, m;
        ram_length: m; ram_force: the force the ram carries, N: the applied
        (clipped) force plus, at a stroke end, its cushion's; ram_force_cmd:
        commanded force, N; ram_power: ``F_k * dL_k/dt``, W; f_tip: soil force
        on the edge ``(fx, fz)``, N; saturated: whether each ram is at a force
        limit (on the hydraulic drive: its spool command saturated or a relief
        open); cut: the cut length, m; drive: :class:`DriveSignals` on the
        hydraulic drive, else ``None``. On the drive ``ram_force`` is the
        force of the pressures and end stops.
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
    drive: Any = None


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
            (default: ``controller_model(plant.machine, controller)``).
        packed: the loop's constants packed for reverse mode (see
            :func:`exdyn_jax.integrator.rk4`), with ``options.constants == "packed"``.

    Returns:
        ``(state after the period, Signals at its start)``.
    """
    barrier = fusion_barrier(options, inputs.k)
    machine = plant.machine
    nominal = controller_model(machine, controller) if nominal is None else nominal
    q, qd, cut, drive = state.plant.q, state.plant.qd, state.plant.cut, state.plant.drive
    here = configuration(machine, q, barrier)
    if inputs.noise_q is not None:
        measured = (tuple(q[i] + inputs.noise_q[i] for i in range(3)), tuple(qd[i] + inputs.noise_qd[i] for i in range(3)))
    else:
        measured = (q, qd)
    if drive is not None:
        if inputs.noise_p is not None:
            n_h, n_r = inputs.noise_p
            pressures = (tuple(drive.p_head[i] + n_h[i] for i in range(3)), tuple(drive.p_rod[i] + n_r[i] for i in range(3)))
        else:
            pressures = (drive.p_head, drive.p_rod)
        measured = (*measured, pressures)
    used = state.measured if controller.delay else measured
    q_m, qd_m = used[0], used[1]
    at_m = here if q_m is q else configuration(machine, q_m, barrier)

    soil = soil_terms(plant, here, qd, cut, barrier)
    f_tip = soil.force  # what a force sensor at the edge reads
    load = tuple(-(at_m.jx[i] * f_tip[0] + at_m.jz[i] * f_tip[1]) for i in range(3))
    e_m = tuple(inputs.q_d[i] - q_m[i] for i in range(3))
    ed_m = tuple(inputs.qd_d[i] - qd_m[i] for i in range(3))
    tau = control_torque_scalar(nominal, controller.gains, at_m.geo, qd_m, e_m, ed_m, inputs.qdd_d, inputs.ff, load,
                                inputs.load_d)
    cmd = tuple(tau[i] / at_m.levers[i] for i in range(3))  # Gamma^-1 tau (Gamma is diagonal)
    if drive is None:
        push, pull = machine.rams.force_push, machine.rams.force_pull
    else:
        push, pull = ram_force_limits(machine)  # the drive's, not the rams' relief limits
    forces = tuple(jnp.clip(cmd[i], -pull[i], push[i]) for i in range(3))
    ram_rates = tuple(here.levers[i] * qd[i] for i in range(3))
    drive_signals = None
    if drive is None:
        inputs_held = forces
        # what the ram carries: the clipped force and, at a stroke end, its cushion (zero inside the stroke)
        stop = end_stop_forces(machine, here.lengths, ram_rates)
        applied = tuple(forces[i] + stop[i] for i in range(3))
        saturated = tuple(forces[i] != cmd[i] for i in range(3))
    else:
        loop = default_inner_loop(machine) if controller.inner is None else controller.inner
        p_h_m, p_r_m = used[2]
        speed_d = tuple(at_m.levers[i] * inputs.qd_d[i] for i in range(3))
        speed_cmd = tuple(at_m.levers[i] * (inputs.qd_d[i] + loop.position_gain[i] * e_m[i]) for i in range(3))
        inputs_held = spool_commands(loop, machine, force_cmd=forces, speed_d=speed_d, speed_cmd=speed_cmd,
                                     p_head=p_h_m, p_rod=p_r_m)
        applied, relief = [], []
        for i in range(3):
            p = ram_parameters(machine, i)
            stop = end_stop_force(here.lengths[i], ram_rates[i], p)
            applied.append(ram_force(drive.p_head[i], drive.p_rod[i], stop, p))
            relief.append((drive.p_head[i] > p.relief_pressure) | (drive.p_rod[i] > p.relief_pressure))
        applied, relief = tuple(applied), tuple(relief)
        saturated = tuple((jnp.abs(inputs_held[i]) >= 1.0) | relief[i] for i in range(3))
        _, pump_flow = supply_flows(machine, drive)
        drive_signals = DriveSignals(drive.p_head, drive.p_rod, drive.spool, inputs_held, relief, pump_flow)

    h = period / options.substeps

    def sub_step(x, first=None, length=h):
        return rk4(plant, x, inputs_held, length, stages=options.stages, solve=options.solve, barrier=barrier,
                   barrier_solve=options.fusion_barriers == "full", first=first, packed=packed)

    new = state.plant
    if drive is not None and options.spool_crossings:
        # steps end where a spool reverses: a loop over their lengths, one copy of the plant in the program
        lengths = step_lengths(period, options.substeps, spool_zero_crossings(machine, drive.spool, inputs_held, period))
        new, _ = jax.lax.scan(lambda x, length: (sub_step(x, length=length), None), new, lengths)
    elif drive is not None and options.substeps > 1:
        # the drive needs several sub-steps a period: a loop keeps one copy of the plant in the program
        new, _ = jax.lax.scan(lambda x, _: (sub_step(x), None), new, None, length=options.substeps)
    else:
        for i in range(options.substeps):  # static, small
            reuse = i == 0 and options.stages == "unrolled"
            new = sub_step(new, (here, soil) if reuse else None)

    tip = (here.tip[0] + machine.links.a1, here.tip[1])
    power = tuple(applied[i] * here.levers[i] * qd[i] for i in range(3))
    signals = Signals(q, qd, tip, here.lengths, applied, cmd, power, f_tip, saturated, cut, drive_signals)
    return State(new, measured if controller.delay else None), signals
