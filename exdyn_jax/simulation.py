"""The simulator's loops: closed-loop digs and open-loop rollouts.

Every loop here is a thin ``lax.scan`` over one pure function:
:func:`simulate` and :func:`simulate_batch` over the closed loop's
:func:`exdyn_jax.closed_loop.step` (for batches vmapped over the samples),
:func:`rollout` over the plant's RK4 step (:func:`exdyn_jax.integrator.rk4`).
What differs between them is only the layout of the compiled program
(:class:`~exdyn_jax.sim_options.SimOptions`): the same results to rounding.

:func:`simulate` is a pure function of (machine, soil, contact, controller,
reference): jit it, vmap it over any numeric leaf, differentiate it. It returns
a :class:`SimResult` with the recorded signals (if ``record``) and a
:class:`SimSummary` of figures of merit accumulated during the run, so that
batch runs need not store trajectories. Two ways a dig can fail are told
apart. Divergence, a non-finite state (numerics), freezes the state and is
reported with its time, instead of returning garbage. A stall, a joint whose
tracking error stays above ``stall_error`` for ``stall_window`` seconds while
its ram is at a limit (its force limit, on the drive its spool at its stop,
or the cushion at a stroke end: :func:`stall_held`), is the
machine unable to do the dig (physics): the run goes on to its end and the
summary says when the first stall began and which joint it was.

:func:`simulate_batch` runs the same closed loop for a batch of samples (soils,
machines, controllers, dig plans) and returns their summaries, equal to
``jax.vmap(simulate)`` to rounding.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from exdyn_jax import soil as soil_lib
from exdyn_jax._xla.barriers import runtime_identity
from exdyn_jax._xla.chunked_scan import chunk_rows, scan_in_chunks
from exdyn_jax._xla.flat_carry import follow, stack_scalars, unstack_scalars
from exdyn_jax._xla.packing import pack, unpack
from exdyn_jax.controller import Controller, controller_model, feedforward_torque
from exdyn_jax.drive_capability import ram_force_limits
from exdyn_jax.hydraulic_drive import DriveState
from exdyn_jax.hydraulics import SUBSTEPS as DRIVE_SUBSTEPS
from exdyn_jax.hydraulics import rest_state
from exdyn_jax.integrator import rk4
from exdyn_jax.kinematics import tip_jacobian
from exdyn_jax.machine import Machine
from exdyn_jax.plant import Plant, PlantState, force_model_machine, stroke_end_engaged
from exdyn_jax.reference import PathReference, Reference, reference_at, reference_outside
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.closed_loop import Signals, State, StepInputs, fusion_barrier, step

__all__ = [
    "ACTUATORS",
    "DriveSummary",
    "STALL_ERROR",
    "STALL_WINDOW",
    "SimResult",
    "SimSummary",
    "default_options",
    "desired_load",
    "reference_columns",
    "rollout",
    "simulate",
    "simulate_batch",
    "stall_held",
]


#: The plants a closed loop can drive: the paper's ideal force sources, or the
#: valve-controlled hydraulic drive (``docs/hydraulics.md``).
ACTUATORS = ("force", "hydraulic")


def _as_tuple_state(q, qd, cut) -> PlantState:
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    return PlantState(tuple(q[..., i] for i in range(3)), tuple(qd[..., i] for i in range(3)), jnp.asarray(cut, q.dtype))


# ----------------------------------------------------------------------------- open loop


@functools.partial(jax.jit, static_argnames=("options",))
def rollout(machine: Machine, q0, qd0, ram_forces, dt, soil=None, contact=None, cut0=0.0, *,
            options: SimOptions = SimOptions.vmapped()):
    """Open-loop simulation driven by a sampled ram-force history.

    Args:
        machine: the machine.
        q0, qd0: initial joint angles and rates ``(3,)``.
        ram_forces: ``(N, 3)`` ram forces (N), held over each sample period;
            or ``(N, substeps, 3)``, one force held over each RK4 sub-step (for
            example interpolated between the samples of a log recorded at a
            lower rate than its controller ran).
        dt: sample period, s; each period takes ``options.substeps`` RK4 steps.
        soil, contact: a soil and its :class:`~exdyn_jax.soil.SoilContact`
            (both or neither; neither = free air).
        cut0: initial cut length, m.
        options: static layout; ``substeps``, ``checkpoint`` (rematerialise
            each period in reverse mode) and ``fusion_barriers`` (``"full"``
            for a ``vmap`` over many rollouts, the identification's windows)
            apply. The default is :meth:`SimOptions.vmapped`.

    Returns:
        :class:`~exdyn_jax.plant.PlantState` of arrays with ``N + 1`` rows (the initial state first).
    """
    plant = Plant(machine, soil, contact)
    substeps = options.substeps
    q0 = jnp.asarray(q0)
    state0 = _as_tuple_state(q0, jnp.asarray(qd0, q0.dtype), cut0)
    h = dt / substeps
    forces = jnp.asarray(ram_forces, q0.dtype)
    if forces.ndim == 3 and forces.shape[1] != substeps:
        raise ValueError(f"ram_forces: (N, substeps, 3) needs {substeps} forces per period, got shape {forces.shape}")

    def period(state, xs):
        f, index = xs
        barrier = fusion_barrier(options, index)

        def sub_step(state, f):
            return rk4(plant, state, (f[0], f[1], f[2]), h, stages=options.stages, solve=options.solve,
                       barrier=barrier, barrier_solve=options.fusion_barriers == "full"), None

        if substeps == 1:
            new, _ = sub_step(state, f if f.ndim == 1 else f[0])
        else:  # a loop, not unrolled: one copy of the plant in the compiled program, half the compile time
            new, _ = jax.lax.scan(sub_step, state, f if f.ndim == 2 else jnp.broadcast_to(f, (substeps, f.shape[0])))
        return new, new

    if options.checkpoint:
        period = jax.checkpoint(period)
    _, traj = jax.lax.scan(period, state0, (forces, jnp.arange(forces.shape[0])))
    traj = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), state0, traj)
    return PlantState(jnp.stack(traj.q, axis=-1), jnp.stack(traj.qd, axis=-1), traj.cut)


# ----------------------------------------------------------------------------- closed loop


class SimSummary(NamedTuple):
    """Figures of merit accumulated over a closed-loop run.

    Attributes:
        mse_joint: ``(3,)`` mean squared tracking error per joint, rad^2.
        mse: mean over the three joints, rad^2 (the paper's figure).
        rms: ``sqrt(mse)``, rad.
        max_tip_error: ``(2,)`` largest |x| and |z| error of the edge, m.
        peak_ram_force: ``(3,)`` largest |F| applied per ram, N.
        peak_force_ratio: ``(3,)`` peak force over the limit in its direction.
        saturation_time: ``(3,)`` time each ram spent at a force limit, s.
        energy: hydraulic work delivered (positive ram power integrated), J.
        fill: bucket fill ``V_s / V_b`` at the end.
        dig_time: time the edge spent in the soil (engagement > 0.5), s.
        diverged: whether the run diverged: its state turned non-finite (the
            state froze there, and the figures of merit stop before it).
        divergence_time: time of divergence, s (``inf`` if none).
        stalled: whether a joint stalled: its tracking error ``|q_d - q|``
            stayed above ``stall_error`` for ``stall_window`` s of consecutive
            control periods while its ram was at a limit (at its force limit,
            on the drive its spool at its stop, or its cushion engaged at a
            stroke end; :func:`stall_held`). The run went on.
        stall_time: the start of the first stall's window, s (``inf`` if none).
        stall_joint: int32, the joint that stalled first (0 boom, 1 arm,
            2 bucket; the lowest of those that stalled in the same period), -1 if none.
        reference_outside: for a :class:`~exdyn_jax.reference.PathReference`
            (:func:`simulate_batch`), whether the reference left the reach, a
            joint limit or a ram stroke at some instant; ``None`` otherwise (a
            sampled reference is checked when it is made).
    """

    mse_joint: Any
    mse: Any
    rms: Any
    max_tip_error: Any
    peak_ram_force: Any
    peak_force_ratio: Any
    saturation_time: Any
    energy: Any
    fill: Any
    dig_time: Any
    diverged: Any
    divergence_time: Any
    stalled: Any
    stall_time: Any
    stall_joint: Any
    reference_outside: Any = None
    drive: Any = None


class DriveSummary(NamedTuple):
    """Figures of merit of the hydraulic drive over a closed-loop run (``(3,)`` per ram).

    Attributes:
        peak_p_head, peak_p_rod: highest chamber pressures, Pa.
        min_pressure: lowest pressure of either chamber, Pa (below zero
            would mean the loop sucks a chamber empty: a finding, not clipped).
        relief_pressure: the port reliefs' setting, Pa (scalar).
        relief_time: time each ram spent with a port relief open, s.
        spool_saturation_time: time each spool command spent at ``|u| = 1``, s.
        pump_energy: the pump's delivered energy ``int p_s Q_pump dt``, J.
        peak_pump_flow, mean_pump_flow: the pump's delivered flow, m^3/s.
        pump_limit_time: time the pump delivered within 2.5 % of
            ``hydraulics.pump_flow`` (flow sharing on: the valves shared it), s.
    """

    peak_p_head: Any
    peak_p_rod: Any
    min_pressure: Any
    relief_pressure: Any
    relief_time: Any
    spool_saturation_time: Any
    pump_energy: Any
    peak_pump_flow: Any
    mean_pump_flow: Any
    pump_limit_time: Any


class SimResult(NamedTuple):
    """Recorded signals of a closed-loop run (``N`` controller samples) and the summary.

    Attributes (when recorded; ``None`` otherwise):
        t ``(N,)`` s; q, qd, q_des, qd_des ``(N, 3)``; tip, tip_des ``(N, 2)`` m;
        ram_length ``(N, 3)`` m; ram_force ``(N, 3)`` N (what the ram carries:
        applied after clipping, plus a cushion's force at a stroke end; on the
        drive, its pressures' and cushion's); ram_force_cmd ``(N, 3)`` N (before clipping); f_tip ``(N, 2)``
        N (soil force on the edge); fill ``(N,)``; saturated ``(N, 3)`` bool;
        summary: :class:`SimSummary`; cut ``(N,)`` m, the cut length
        ``sum(dx)`` (the soil state; zeros without a soil); on the hydraulic
        drive ``p_head``, ``p_rod`` ``(N, 3)`` Pa, ``spool``, ``spool_cmd``
        ``(N, 3)``, ``pump_flow`` ``(N,)`` m^3/s (else ``None``).
    """

    t: Any
    q: Any
    qd: Any
    q_des: Any
    qd_des: Any
    tip: Any
    tip_des: Any
    ram_length: Any
    ram_force: Any
    ram_force_cmd: Any
    f_tip: Any
    fill: Any
    saturated: Any
    summary: SimSummary
    cut: Any = None
    p_head: Any = None
    p_rod: Any = None
    spool: Any = None
    spool_cmd: Any = None
    pump_flow: Any = None


def desired_load(nominal_soil, contact, machine: Machine, ref: Reference):
    """Desired soil force on the edge ``(N, 2)`` and load torque
    ``F_load_d = -J^T F_tip_d`` ``(N, 3)`` along the reference, from the
    controller's soil model (cut length integrated along the desired path)."""
    if nominal_soil is None:
        n = ref.q.shape[0]
        return jnp.zeros((n, 2), ref.q.dtype), jnp.zeros((n, 3), ref.q.dtype)
    dt = ref.t[1] - ref.t[0]
    pos = ref.cartesian[:, :2]
    vel = ref.cartesian_rate[:, :2]
    rate = soil_lib.cut_length_rate(contact, pos[:, 1], vel[:, 0])
    cut = jnp.concatenate([jnp.zeros(1, rate.dtype), jnp.cumsum(rate[:-1]) * dt])
    f = jax.vmap(lambda p, v, s: soil_lib.tip_force(nominal_soil, contact, p, v, s))(pos, vel, cut)
    load = jax.vmap(lambda q, ff: -(tip_jacobian(machine, q).T @ ff))(ref.q, f)
    return f, load


_ACC_FIELDS = ("sum_e2", "max_tip", "peak", "ratio", "sat", "energy", "engaged")
_DRIVE_ACC_FIELDS = ("peak_ph", "peak_pr", "min_p", "relief", "spool_sat", "pump_volume", "peak_pump", "pump_limit")

#: the stall test's accumulators (int32): per joint the run of consecutive periods
#: it has met the stall condition, the first period of the first stall's window
#: (``n`` while none) and the joint that stalled first (-1 while none)
_STALL_FIELDS = ("stall_run", "stalled_at", "stall_joint")

#: the stall test's defaults: rad of tracking error, s of consecutive control periods
STALL_ERROR = 0.05
STALL_WINDOW = 0.2


def _acc_fields(acc) -> tuple:
    return _ACC_FIELDS + (_DRIVE_ACC_FIELDS if "peak_ph" in acc else ())


def _initial_acc(dtype, n: int, drive: bool = False):
    """The figures-of-merit accumulators before the first step; ``diverged_at = n`` means alive."""
    zero = jnp.zeros((), dtype)
    acc = dict(
        sum_e2=(zero,) * 3, max_tip=(zero,) * 2, peak=(zero,) * 3, ratio=(zero,) * 3, sat=(zero,) * 3,
        energy=zero, engaged=zero, diverged_at=jnp.asarray(n, jnp.int32),
        # the stall test
        stall_run=(jnp.zeros((), jnp.int32),) * 3, stalled_at=jnp.asarray(n, jnp.int32),
        stall_joint=jnp.asarray(-1, jnp.int32),
    )
    if drive:
        acc.update(peak_ph=(zero,) * 3, peak_pr=(zero,) * 3, min_p=(jnp.full((), jnp.inf, dtype),) * 3,
                   relief=(zero,) * 3, spool_sat=(zero,) * 3, pump_volume=zero, peak_pump=zero, pump_limit=zero)
    return acc


def _stall_limits(stall_error, stall_window, period, dtype):
    """The stall test's thresholds: the tracking error (rad, ``dtype``) and the
    window as a whole number of control periods (int32, at least one)."""
    window = jnp.maximum(jnp.round(jnp.asarray(stall_window, dtype) / period), 1.0).astype(jnp.int32)
    return jnp.asarray(stall_error, dtype), window


def stall_held(machine: Machine, sig: Signals) -> tuple:
    """Whether each ram is held at a limit, as the stall test reads it (3-tuple of bool).

    On the force model: its force command clipped (``Signals.saturated``). On
    the hydraulic drive: its spool command at its stop, the valve open as far
    as it goes. Not a port relief by itself: the soil can hold one chamber at
    the relief setting while the other is pressurised, and the ram then still
    delivers what the controller asks, short of what the drive holds (were the
    load beyond that, the inner loop would open the spool to its stop). Nor a
    force command beyond the drive's limit while the spool has travel left:
    with stiff gains any lag commands that, and the drive still has reserve.
    And in either, its cushion engaged at a stroke end."""
    at_end = stroke_end_engaged(machine, sig.ram_length)
    if sig.drive is None:
        return tuple(sig.saturated[i] | at_end[i] for i in range(3))
    return tuple((jnp.abs(sig.drive.spool_cmd[i]) >= 1.0) | at_end[i] for i in range(3))


def _stall_test(acc, plant: Plant, sig: Signals, inputs: StepInputs, stall, n: int):
    """The stall accumulators after a period (:data:`_STALL_FIELDS`)."""
    error, window = stall
    held = stall_held(plant.machine, sig)
    run = tuple(
        jnp.where((jnp.abs(inputs.q_d[i] - sig.q[i]) > error) & held[i],
                  acc["stall_run"][i] + 1, 0).astype(jnp.int32)
        for i in range(3)
    )
    fired = tuple(run[i] >= window for i in range(3))
    first = (acc["stalled_at"] == n) & (fired[0] | fired[1] | fired[2])
    joint = jnp.where(fired[0], 0, jnp.where(fired[1], 1, 2)).astype(jnp.int32)
    return dict(
        stall_run=run,
        stalled_at=jnp.where(first, inputs.k - window + 1, acc["stalled_at"]).astype(jnp.int32),
        stall_joint=jnp.where(first, joint, acc["stall_joint"]),
    )


def _accumulate(acc, plant: Plant, sig: Signals, inputs: StepInputs, ok, period, stall, n: int):
    """The accumulators after a period; a diverging or frozen period does not count
    (the averages divide by the periods before divergence)."""
    dtype = jnp.result_type(sig.cut)
    rams = plant.machine.rams
    forces = sig.ram_force
    e = tuple(inputs.q_d[i] - sig.q[i] for i in range(3))
    push, pull = (rams.force_push, rams.force_pull) if sig.drive is None else ram_force_limits(plant.machine)
    limit = tuple(jnp.where(forces[i] >= 0, push[i], pull[i]) for i in range(3))
    power = sum(jnp.maximum(p, 0.0) for p in sig.ram_power)
    if plant.soil is None:
        engaged = jnp.zeros((), dtype)
    else:
        engaged = (soil_lib.engagement(plant.contact, sig.tip[1]) > 0.5).astype(dtype)
    old = acc
    new = dict(
        sum_e2=tuple(old["sum_e2"][i] + e[i] ** 2 for i in range(3)),
        max_tip=tuple(jnp.maximum(old["max_tip"][i], jnp.abs(sig.tip[i] - inputs.tip_d[i])) for i in range(2)),
        peak=tuple(jnp.maximum(old["peak"][i], jnp.abs(forces[i])) for i in range(3)),
        ratio=tuple(jnp.maximum(old["ratio"][i], jnp.abs(forces[i]) / limit[i]) for i in range(3)),
        sat=tuple(old["sat"][i] + sig.saturated[i].astype(dtype) * period for i in range(3)),
        energy=old["energy"] + power * period,
        engaged=old["engaged"] + engaged * period,
    )
    d = sig.drive
    if d is not None:
        new.update(
            peak_ph=tuple(jnp.maximum(old["peak_ph"][i], d.p_head[i]) for i in range(3)),
            peak_pr=tuple(jnp.maximum(old["peak_pr"][i], d.p_rod[i]) for i in range(3)),
            min_p=tuple(jnp.minimum(old["min_p"][i], jnp.minimum(d.p_head[i], d.p_rod[i])) for i in range(3)),
            relief=tuple(old["relief"][i] + d.relief[i].astype(dtype) * period for i in range(3)),
            spool_sat=tuple(old["spool_sat"][i] + (jnp.abs(d.spool_cmd[i]) >= 1.0).astype(dtype) * period
                            for i in range(3)),
            pump_volume=old["pump_volume"] + d.pump_flow * period,
            peak_pump=jnp.maximum(old["peak_pump"], d.pump_flow),
            pump_limit=old["pump_limit"] + (d.pump_flow >= 0.975 * plant.machine.hydraulics.pump_flow).astype(dtype)
            * period if plant.machine.hydraulics.flow_sharing else old["pump_limit"],
        )
    new.update(_stall_test(acc, plant, sig, inputs, stall, n))
    # jnp.where, not a 0/1 weight, so that a NaN of the diverging period cannot leak in
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, {k: old[k] for k in (*_acc_fields(old), *_STALL_FIELDS)})
    return new


def _closed_loop_period(plant: Plant, controller: Controller, state: State, acc, inputs: StepInputs, period, *,
                        n: int, stall, options: SimOptions, nominal=None, packed=None):
    """:func:`~exdyn_jax.closed_loop.step`, then the divergence test, the stall
    test (``stall``: :func:`_stall_limits`) and the figures of merit.

    A period that makes the state non-finite is not taken: the state stays
    frozen from then on and ``diverged_at`` keeps the index of that period."""
    new, sig = step(plant, controller, state, inputs, period, options, nominal=nominal, packed=packed)
    alive = acc["diverged_at"] == n
    ok = alive
    for leaf in jax.tree_util.tree_leaves(new.plant):
        ok = ok & jnp.isfinite(leaf)
    ok = runtime_identity(fusion_barrier(options, inputs.k), ok)  # read by every carry element: evaluated once
    frozen = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new.plant, state.plant)
    out = _accumulate(acc, plant, sig, inputs, ok, period, stall, n)
    out["diverged_at"] = jnp.where(alive & ~ok, inputs.k, acc["diverged_at"])
    return State(frozen, new.measured), out, sig


def _summary(plant: Plant, t0, period, n: int, final: PlantState, acc) -> SimSummary:
    """The figures of merit from the accumulators (one sample)."""
    st = jnp.stack
    dtype = jnp.result_type(final.cut)
    steps_done = jnp.minimum(acc["diverged_at"], n).astype(dtype)
    mse_joint = st(acc["sum_e2"]) / jnp.maximum(steps_done, 1.0)
    mse = jnp.mean(mse_joint)
    diverged = acc["diverged_at"] < n
    stalled = acc["stalled_at"] < n
    fill_end = jnp.zeros((), dtype) if plant.soil is None else soil_lib.bucket_fill(plant.soil, final.cut, plant.contact)
    drive = None
    if "peak_ph" in acc:
        drive = DriveSummary(peak_p_head=st(acc["peak_ph"]), peak_p_rod=st(acc["peak_pr"]), min_pressure=st(acc["min_p"]),
                             relief_pressure=jnp.asarray(plant.machine.rams.relief_pressure, dtype),
                             relief_time=st(acc["relief"]), spool_saturation_time=st(acc["spool_sat"]),
                             pump_energy=plant.machine.hydraulics.supply_pressure * acc["pump_volume"],
                             peak_pump_flow=acc["peak_pump"], mean_pump_flow=acc["pump_volume"] / (jnp.maximum(steps_done, 1.0) * period),
                             pump_limit_time=acc["pump_limit"])
    return SimSummary(
        mse_joint=mse_joint,
        mse=mse,
        rms=jnp.sqrt(mse),
        max_tip_error=st(acc["max_tip"]),
        peak_ram_force=st(acc["peak"]),
        peak_force_ratio=st(acc["ratio"]),
        saturation_time=st(acc["sat"]),
        energy=acc["energy"],
        fill=fill_end,
        dig_time=acc["engaged"],
        diverged=diverged,
        divergence_time=jnp.where(diverged, t0 + (acc["diverged_at"] + 1) * period, jnp.inf),
        drive=drive,
        stalled=stalled,
        stall_time=jnp.where(stalled, t0 + acc["stalled_at"] * period, jnp.inf),
        stall_joint=acc["stall_joint"],
    )


def reference_columns(ref: Reference):
    """The per-step inputs that depend on the reference only, ``(N, 11)``: q_d, qd_d,
    qdd_d (3 each) and the desired edge position (2)."""
    return jnp.concatenate([ref.q, ref.qd, ref.qdd, ref.cartesian[:, :2]], axis=1)


def _load_columns(machine, soil, contact, controller: Controller, ref: Reference, nominal_soil, key, drive=False):
    """Per-step inputs that depend on the soil and the controller: ``(N, K)`` = load_d
    (3), then ff (3) in torque space only (in acceleration space ff is load_d), then
    the sensor noise of q and qd (3 + 3) if ``key`` is given, and on the drive
    that of the head and rod pressures (3 + 3)."""
    nominal = controller_model(machine, controller)
    ctrl_soil = soil if nominal_soil is None else nominal_soil
    _, load_d = desired_load(None if soil is None else ctrl_soil, contact, nominal, ref)
    columns = [load_d]
    if controller.gains.space != "acceleration":
        columns.append(feedforward_torque(nominal, controller.gains, ref.q, ref.qd, ref.qdd, load_d))
    if key is not None:
        columns.append(_noise_columns(key, controller, ref.q.shape[0], jnp.result_type(ref.q), drive))
    return jnp.concatenate(columns, axis=1)


def _noise_columns(key, controller: Controller, n: int, dtype, drive: bool = False):
    """The sensor noise of q and qd for ``n`` steps, ``(n, 6)``; on the drive also
    of the head and rod pressures, ``(n, 12)`` (the joints' draws unchanged)."""
    nz = jax.random.normal(key, (2, n, 3), dtype)
    columns = [nz[0] * controller.noise_q, nz[1] * controller.noise_qd]
    if drive:
        nzp = jax.random.normal(jax.random.fold_in(key, 1), (2, n, 3), dtype)
        columns += [nzp[0] * controller.noise_p, nzp[1] * controller.noise_p]
    return jnp.concatenate(columns, axis=1)


def _three(row, i):
    return (row[i], row[i + 1], row[i + 2])


def _split_inputs(k, ref_row, load_row, *, torque_space: bool, noisy: bool, drive: bool = False) -> StepInputs:
    """A period's :class:`~exdyn_jax.closed_loop.StepInputs` from its rows of the tables."""
    load_d = _three(load_row, 0)
    ff, i = (_three(load_row, 3), 6) if torque_space else (load_d, 3)  # feedforward_torque is load_d in acceleration space
    noise = (_three(load_row, i), _three(load_row, i + 3)) if noisy else (None, None)
    noise_p = (_three(load_row, i + 6), _three(load_row, i + 9)) if noisy and drive else None
    return StepInputs(k, _three(ref_row, 0), _three(ref_row, 3), _three(ref_row, 6), (ref_row[9], ref_row[10]),
                      load_d, ff, *noise, noise_p)


def _flatten_carry(state: State, acc):
    """The closed loop's carry as a few stacked arrays (:mod:`exdyn_jax._xla.flat_carry`)."""
    floats = {k: acc[k] for k in _acc_fields(acc)}
    stall = stack_scalars({k: acc[k] for k in _STALL_FIELDS})  # int32
    return stack_scalars(state.plant), stack_scalars(state.measured), stack_scalars(floats), acc["diverged_at"], stall


def _unflatten_carry(carry, like_state: State, like_acc):
    x, m, a, diverged_at, stall = carry
    state = State(unstack_scalars(x, like_state.plant), None if m is None else unstack_scalars(m, like_state.measured))
    acc = unstack_scalars(a, {k: like_acc[k] for k in _acc_fields(like_acc)})
    acc["diverged_at"] = diverged_at
    acc.update(unstack_scalars(stall, {k: like_acc[k] for k in _STALL_FIELDS}))
    return state, acc


def default_options(actuator: str = "force", *, batch: bool = False) -> SimOptions:
    """The layout :func:`simulate` (or, with ``batch``, :func:`simulate_batch`)
    takes for ``actuator`` when given none: :meth:`SimOptions.single` or
    :meth:`SimOptions.batch`; on the drive with :data:`exdyn_jax.hydraulics.SUBSTEPS`
    sub-steps, and in the layout measured faster there (``docs/benchmarks.md``):
    the Cholesky solve for one trajectory, scanned stages for batches (the step
    ends at spool reversals leave no first stage to reuse)."""
    if actuator != "hydraulic":
        return SimOptions.batch() if batch else SimOptions.single()
    if batch:
        return SimOptions.batch(substeps=DRIVE_SUBSTEPS, stages="scan")
    return SimOptions.single(substeps=DRIVE_SUBSTEPS, solve="cholesky")


def _drive_asked(caller: str, machine: Machine, actuator: str) -> bool:
    """Whether ``actuator`` is the hydraulic drive; a ValueError naming ``caller``
    for an unknown actuator or a drive the machine does not have."""
    if actuator not in ACTUATORS:
        raise ValueError(f"{caller}: actuator must be one of {ACTUATORS}, got {actuator!r}")
    if actuator == "hydraulic" and machine.hydraulics is None:
        raise ValueError(f"{caller}: actuator='hydraulic' needs a machine with a hydraulic drive (machine.hydraulics)")
    return actuator == "hydraulic"


@functools.partial(jax.jit, static_argnames=("record", "actuator", "options"))
def simulate(
    machine: Machine,
    soil,
    contact,
    controller: Controller,
    reference: Reference,
    *,
    nominal_soil=None,
    q0=None,
    qd0=None,
    cut0=0.0,
    drive0=None,
    key=None,
    stall_error=STALL_ERROR,
    stall_window=STALL_WINDOW,
    record: bool = True,
    actuator: str = "force",
    options: SimOptions | None = None,
) -> SimResult:
    """Simulate the closed-loop dig.

    Args:
        machine: the true plant.
        soil, contact: the soil and its contact settings (``soil=None`` for free air).
        controller: gains, mass offset of the nominal model, sensor noise, delay.
        reference: joint-space reference sampled at the controller rate
            (:func:`exdyn_jax.reference.sample_reference`); its sample period is
            the control period.
        nominal_soil: the controller's soil model for the desired load (default:
            the true soil).
        q0, qd0: initial state (default: the reference's first sample).
        cut0: initial cut length sum(dx), m (soil already in the bucket; with
            ``contact.payload`` its mass rides at G4 from the start).
        drive0: the drive's initial :class:`~exdyn_jax.hydraulic_drive.DriveState`
            of ``(3,)`` arrays (hydraulic drive only; default: at rest,
            :func:`exdyn_jax.hydraulics.rest_state`; for a start in motion see
            :func:`exdyn_jax.hydraulics.flowing_state`).
        key: PRNG key for the sensor noise (no noise when ``None``).
        stall_error, stall_window: the stall test (see :class:`SimSummary`):
            a joint stalls when its tracking error exceeds ``stall_error`` rad
            for ``stall_window`` s (rounded to whole control periods, at least
            one) while its ram is at a limit. Traced: changing them does not
            recompile.
        record: store the signals (static); ``False`` keeps only the summary.
        actuator: static; ``"force"`` (the paper's rams as ideal force
            sources) or ``"hydraulic"``: the drive of ``machine.hydraulics``,
            started at rest pressures for the holding forces at ``q0``
            (:func:`exdyn_jax.hydraulics.rest_state`, spools closed; soil
            already in the bucket, ``cut0``, held too where ``contact.payload``), with the
            controller's ram forces turned into spool commands by its inner
            loop (:mod:`exdyn_jax.inner_loop`).
        options: the static layout (:class:`~exdyn_jax.sim_options.SimOptions`):
            RK4 ``substeps`` per control period, ``checkpoint`` for gradients of
            long runs; :meth:`SimOptions.single` for one trajectory (the
            default; on the hydraulic drive with
            :data:`exdyn_jax.hydraulics.SUBSTEPS` sub-steps and the Cholesky solve),
            :meth:`SimOptions.vmapped` under ``jax.vmap``.

    Returns:
        :class:`SimResult`. For many runs at once see :func:`simulate_batch`.
    """
    hydraulic = _drive_asked("simulate", machine, actuator)
    if options is None:
        options = default_options(actuator)
    ref = reference
    dtype = jnp.result_type(ref.q)
    if not hydraulic:
        # the force model reads only the end stops of the drive's parameters: the others,
        # kept out of the loop's constants, would be packed, unpacked and carried through reverse mode
        machine = force_model_machine(machine)
    plant = Plant(machine, soil, contact)
    nominal = controller_model(machine, controller)
    n = ref.q.shape[0]
    period = ref.t[1] - ref.t[0]
    noisy = key is not None
    torque_space = controller.gains.space != "acceleration"

    q_init = ref.q[0] if q0 is None else jnp.asarray(q0, dtype)
    qd_init = ref.qd[0] if qd0 is None else jnp.asarray(qd0, dtype)
    plant0 = _as_tuple_state(q_init, qd_init, cut0)
    measured0 = (plant0.q, plant0.qd)
    if hydraulic:
        # at rest with the soil already in the bucket (cut0) held as well
        if drive0 is None:
            held = 0.0 if soil is None else soil_lib.payload_mass(soil, contact, jnp.asarray(cut0, dtype))
            drive0 = rest_state(machine, q_init, held).drive
        drive0 = DriveState(*(tuple(jnp.asarray(x, dtype)[i] for i in range(3)) for x in drive0))
        plant0 = plant0._replace(drive=drive0)
        measured0 = (*measured0, (drive0.p_head, drive0.p_rod))
    state0 = State(plant0, measured0 if controller.delay else None)
    acc0 = _initial_acc(dtype, n, drive=hydraulic)

    # per-step inputs packed into one (N, K) array: one slice a step instead of ~20
    ref_cols = reference_columns(ref)
    xs = (jnp.arange(n, dtype=jnp.int32),
          jnp.concatenate([ref_cols, _load_columns(machine, soil, contact, controller, ref, nominal_soil, key,
                                                   drive=hydraulic)], axis=1))
    n_ref = ref_cols.shape[1]

    consts = (plant, nominal, controller, _stall_limits(stall_error, stall_window, period, dtype))
    if options.constants == "packed":
        vectors, others, layout = pack(consts)
        packed = (vectors, others, layout, _first)  # what the RK4 stages unpack
    else:
        packed = None

    def body(carry, inputs):
        k, row = inputs
        plant_s, nominal_s, controller_s, stall_s = unpack(vectors, others, layout) if packed else consts
        x = _split_inputs(k, row[:n_ref], row[n_ref:], torque_space=torque_space, noisy=noisy, drive=hydraulic)
        state, acc = _unflatten_carry(carry, state0, acc0) if options.flat_carry else carry
        new, acc, sig = _closed_loop_period(plant_s, controller_s, state, acc, x, period, n=n, stall=stall_s,
                                            options=options, nominal=nominal_s, packed=packed)
        rec = _record(plant_s, sig) if record else None
        return (_flatten_carry(new, acc) if options.flat_carry else (new, acc)), rec

    if options.checkpoint:
        # the step runs inside a scan, which already keeps the recomputation apart
        body = jax.checkpoint(body, prevent_cse=False)
    carry0 = _flatten_carry(state0, acc0) if options.flat_carry else (state0, acc0)
    carry0 = follow(carry0, state0.plant.q[0])  # saves re-tracing under vmap and jvp
    varying = _varying_axes((machine, soil, contact, controller, reference, nominal_soil, q0, qd0, cut0, drive0, key))
    if varying:  # vmapped inside shard_map: the carry varies over the same mesh axes as the inputs
        carry0 = _as_varying(carry0, varying)
    chunk = chunk_rows(xs[1]) if options.chunk is None else options.chunk
    carry, rec = scan_in_chunks(body, carry0, xs, chunk, unroll=options.unroll)
    final, acc = _unflatten_carry(carry, state0, acc0) if options.flat_carry else carry
    summary = _summary(plant, ref.t[0], period, n, final.plant, acc)
    if not record:
        return SimResult(**dict.fromkeys(SimResult._fields))._replace(summary=summary)
    q, qd, tip, L, F, cmd, f_tip, fill, sat, cut = rec[:10]
    drive_rec = rec[10] if hydraulic else (None,) * 5
    return SimResult(ref.t, q, qd, ref.q, ref.qd, tip, ref.cartesian[:, :2], L, F, cmd, f_tip, fill, sat, summary, cut,
                     *drive_rec)


def _first(consts):
    return consts[0]


def _record(plant: Plant, sig: Signals):
    """The recorded row of a period: the signals stacked, and the bucket fill."""
    st = jnp.stack
    dtype = jnp.result_type(sig.cut)
    fill = jnp.zeros((), dtype) if plant.soil is None else soil_lib.bucket_fill(plant.soil, sig.cut, plant.contact)
    row = (st(sig.q), st(sig.qd), st(sig.tip), st(sig.ram_length), st(sig.ram_force), st(sig.ram_force_cmd),
           st(sig.f_tip), fill, st(sig.saturated), sig.cut)
    d = sig.drive
    if d is not None:
        row = (*row, (st(d.p_head), st(d.p_rod), st(d.spool), st(d.spool_cmd), d.pump_flow))
    return row


# ----------------------------------------------------------------------------- batches


_BATCH_ARGS = ("machine", "soil", "contact", "controller", "reference")


def _is_none(v) -> bool:
    return v is None


def _leaf_axes(in_axes, args):
    """Broadcast the ``in_axes`` prefix over ``args``: one axis (None or 0) per leaf."""
    if not isinstance(in_axes, (tuple, list)) or len(in_axes) != len(args):
        raise ValueError(
            f"simulate_batch: in_axes must be a tuple of {len(args)} entries, one for each of "
            f"{', '.join(_BATCH_ARGS)}; got {in_axes!r}"
        )
    out = []
    for name, prefix, arg in zip(_BATCH_ARGS, in_axes, args):
        try:
            full = jax.tree_util.tree_map(
                lambda ax, sub: jax.tree_util.tree_map(lambda _: ax, sub), prefix, arg, is_leaf=_is_none
            )
        except ValueError as err:
            raise ValueError(f"simulate_batch: in_axes entry for {name} is not a pytree prefix of {name}: {err}") from None
        for ax in jax.tree_util.tree_leaves(full, is_leaf=_is_none):
            if ax is not None and not (isinstance(ax, int) and not isinstance(ax, bool) and ax == 0):
                raise ValueError(f"simulate_batch: in_axes entry for {name} may hold only None or 0, got {ax!r}")
        out.append(full)
    return tuple(out)


def _batched(axes) -> bool:
    return any(a == 0 for a in jax.tree_util.tree_leaves(axes, is_leaf=_is_none))


def _batch_size(axes, args) -> int:
    sizes: dict[int, str] = {}
    for name, ax_tree, arg in zip(_BATCH_ARGS, axes, args):
        for ax, leaf in zip(jax.tree_util.tree_leaves(ax_tree, is_leaf=_is_none), jax.tree_util.tree_leaves(arg)):
            if ax == 0:
                shape = jnp.shape(leaf)
                if not shape:
                    raise ValueError(f"simulate_batch: a leaf of {name} that in_axes marks batched (0) is a scalar")
                sizes.setdefault(shape[0], name)
    if not sizes:
        raise ValueError(f"simulate_batch: in_axes marks no leaf of {', '.join(_BATCH_ARGS)} as batched")
    if len(sizes) > 1:
        found = ", ".join(f"{size} ({name})" for size, name in sizes.items())
        raise ValueError(f"simulate_batch: the batched leaves disagree on the batch size: {found}")
    return next(iter(sizes))


def _leaf_varying(leaf) -> set:
    aval = jax.typeof(leaf)
    manual = getattr(aval, "manual_axis_type", None)
    return set(getattr(manual, "varying", None) or getattr(aval, "vma", None) or ())


def _as_varying(tree, axes: tuple):
    """Mark every leaf of ``tree`` as varying over the mesh ``axes`` (inside
    ``shard_map``): a leaf that varies over some of them already is cast over
    the rest only (``pcast`` refuses a leaf that already varies)."""

    def cast(leaf):
        missing = tuple(a for a in axes if a not in _leaf_varying(leaf))
        return jax.lax.pcast(leaf, missing, to="varying") if missing else leaf

    return jax.tree_util.tree_map(cast, tree)


def _varying_axes(tree) -> tuple:
    """Mesh axes over which some leaf of ``tree`` varies: inside ``shard_map``, else ``()``."""
    names: set = set()
    for leaf in jax.tree_util.tree_leaves(tree):
        aval = jax.typeof(leaf)
        manual = getattr(aval, "manual_axis_type", None)
        names |= set(getattr(manual, "varying", None) or getattr(aval, "vma", None) or ())
    return tuple(sorted(names))


def simulate_batch(
    machine: Machine,
    soil,
    contact,
    controller: Controller,
    reference: Reference,
    *,
    in_axes,
    nominal_soil=None,
    q0=None,
    qd0=None,
    cut0=0.0,
    key=None,
    stall_error=STALL_ERROR,
    stall_window=STALL_WINDOW,
    actuator: str = "force",
    options: SimOptions | None = None,
) -> SimSummary:
    """Closed-loop digs of a batch of samples; summaries only.

    The same runs as ``jax.vmap(simulate, in_axes=...)(...).summary`` with
    ``record=False``, equal to rounding: a scan over the closed loop's step
    vmapped over the samples, laid out for XLA:CPU by ``options``
    (:meth:`SimOptions.batch`: the RK4 stages written out, the first reusing
    the controller's kinematics and soil force, and fusion barriers).
    Jit-able, and usable inside ``shard_map`` over the batch axis.

    Args:
        machine, soil, contact, controller, reference: as for :func:`simulate`;
            the leaves that ``in_axes`` marks carry a leading batch axis of one
            common size ``B``.
        in_axes: five entries, for (machine, soil, contact, controller,
            reference): each ``None`` (shared by every sample), ``0`` (every
            leaf batched) or a pytree prefix of that argument with ``None`` or
            ``0`` at its leaves, e.g. ``(None, soil_axes, None, None, None)`` with
            ``soil_axes = dataclasses.replace(jax.tree_util.tree_map(lambda _:
            None, soil), k_s=0)``. A batched reference gives each sample its own
            dig plan (all of one length ``N``, one rate per sample). A
            :class:`~exdyn_jax.reference.PathReference` is evaluated inside the
            time loop instead (its path may be batched, its ``t`` is shared),
            together with the controller's desired load along it, and the
            summary's ``reference_outside`` says whether it left the reach, a
            joint limit or a ram stroke.
        nominal_soil: the controller's soil model, shared by every sample
            (default: each sample's true soil).
        q0, qd0, cut0: initial state shared by every sample (default: each
            sample's reference at its first sample; no soil in the bucket).
        key: ``None`` (no sensor noise) or one PRNG key; sample ``i`` draws its
            noise with ``jax.random.split(key, B)[i]``.
        stall_error, stall_window: as for :func:`simulate` (shared by every sample).
        actuator: ``"force"`` or ``"hydraulic"``, as for :func:`simulate`.
        options: the static layout (default :meth:`SimOptions.batch`, on the
            drive with :data:`exdyn_jax.hydraulics.SUBSTEPS` sub-steps and scanned stages). Its
            fusion barriers cost a few microseconds each per control step,
            whatever the batch size, and save far more from a few hundred
            samples up; ``options.replace(fusion_barriers="off")`` for a
            handful of samples.

    Returns:
        :class:`SimSummary` whose leaves carry the leading batch axis ``B``.

    Mark only the leaves that vary: a batched leaf turns the arithmetic on it
    into per-sample work in every step (all five arguments batched ran about
    1.5 times slower than only ``k_s`` batched, on the same samples).

    Memory: with a sampled :class:`~exdyn_jax.reference.Reference`, the per-step
    inputs that depend on the soil or the controller (the desired load, in
    torque space also the feed-forward, and the sensor noise) are precomputed
    per sample when anything they depend on is batched: ``3 N B`` numbers each
    (123 MB for a 5 s dig at 1 kHz and B = 1024 in float64), and a batched
    reference ``11 N B`` more. With a ``PathReference`` only the sensor noise
    is precomputed. Split larger batches into chunks.
    """
    hydraulic = _drive_asked("simulate_batch", machine, actuator)
    if options is None:
        options = default_options(actuator, batch=True)
    args = (machine, soil, contact, controller, reference)
    axes = _leaf_axes(in_axes, args)
    if isinstance(reference, PathReference):
        if _batched(axes[4].t) or jnp.ndim(reference.t) != 1:
            raise ValueError("simulate_batch: a PathReference's t is one (N,) grid shared by every sample (in_axes None)")
    elif jnp.ndim(reference.q) != (3 if _batched(axes[4]) else 2):
        raise ValueError(
            f"simulate_batch: reference.q has shape {jnp.shape(reference.q)}; expected (N, 3), or (B, N, 3) "
            "when in_axes batches the reference"
        )
    batch = _batch_size(axes, args)
    spec = tuple(
        (jax.tree_util.tree_structure(a, is_leaf=_is_none), tuple(jax.tree_util.tree_leaves(a, is_leaf=_is_none)))
        for a in axes
    )
    return _simulate_batch(
        machine, soil, contact, controller, reference, nominal_soil, q0, qd0, cut0, key, stall_error, stall_window,
        axes_spec=spec, batch=batch, options=options, hydraulic=hydraulic,
    )


@functools.partial(jax.jit, static_argnames=("axes_spec", "batch", "options", "hydraulic"))
def _simulate_batch(machine, soil, contact, controller, reference, nominal_soil, q0, qd0, cut0, key, stall_error,
                    stall_window, *, axes_spec, batch: int, options: SimOptions, hydraulic: bool = False):
    m_ax, s_ax, c_ax, k_ax, r_ax = (jax.tree_util.tree_unflatten(tree, leaves) for tree, leaves in axes_spec)
    ref = reference
    planned = isinstance(ref, PathReference)
    dtype = jnp.result_type(ref.path.coeffs if planned else ref.q)
    n = ref.t.shape[-1]
    noisy = key is not None
    torque_space = controller.gains.space != "acceleration"
    keys = jax.random.split(key, batch) if noisy else None

    if planned:
        path_ax = r_ax.path
        period = ref.t[1] - ref.t[0]
        noise = None
        if noisy:  # (N, 6, B): the sensor noise of q and qd (and on the drive (N, 12, B) with the pressures')
            noise = jax.vmap(lambda k_, c: _noise_columns(k_, c, n, dtype, hydraulic), in_axes=(0, k_ax),
                             out_axes=2)(keys, controller)
        xs = (jnp.arange(n, dtype=jnp.int32), ref.t, noise)
        sample_args, sample_axes = (ref.path,), (path_ax,)
        row_axes = (None, 1 if noisy else None)

        def first_sample(m, r_path):
            first = reference_at(m, r_path, ref.t[0])
            return first.q, first.qd, (jnp.zeros((), dtype), jnp.zeros((), bool))

        start_args, start_axes = (machine, ref.path), (m_ax, path_ax)

        def inputs_of(m, s, c, k_, path, rows, step_index, plan):
            t, noise_row = rows
            x, plan = _planned_inputs(m, s, c, k_, path, t, period, plan, nominal_soil, torque_space=torque_space,
                                      barrier=fusion_barrier(options, step_index))
            if noisy:
                x = x._replace(noise_q=_three(noise_row, 0), noise_qd=_three(noise_row, 3))
                if hydraulic:
                    x = x._replace(noise_p=(_three(noise_row, 6), _three(noise_row, 9)))
            return x._replace(k=step_index), plan
    else:
        ref_batched = _batched(r_ax)
        # the soil/controller columns are per sample if anything they depend on is
        load_batched = noisy or any(_batched(a) for a in (m_ax, c_ax, k_ax, r_ax)) or (nominal_soil is None and _batched(s_ax))
        # per-step inputs, time first: the reference's (N, 11) or (N, 11, B); the others (N, K) or (N, K, B)
        ref_cols = jax.vmap(reference_columns, in_axes=(r_ax,), out_axes=2)(ref) if ref_batched else reference_columns(ref)
        if load_batched:
            load_cols = jax.vmap(
                lambda m, s, c, k_, r, key_: _load_columns(m, s, c, k_, r, nominal_soil, key_, drive=hydraulic),
                in_axes=(m_ax, s_ax, c_ax, k_ax, r_ax, 0 if noisy else None), out_axes=2,
            )(machine, soil, contact, controller, ref, keys)
        else:
            load_cols = _load_columns(machine, soil, contact, controller, ref, nominal_soil, None, drive=hydraulic)
        periods = jax.vmap(lambda r: r.t[1] - r.t[0], in_axes=(r_ax,))(ref) if ref_batched else ref.t[1] - ref.t[0]
        xs = (jnp.arange(n, dtype=jnp.int32), ref_cols, load_cols)
        sample_args, sample_axes = (periods,), (0 if ref_batched else None,)
        row_axes = (1 if ref_batched else None, 1 if load_batched else None)

        def first_sample(m, r):
            return r.q[0], r.qd[0], ()

        start_args, start_axes = (machine, ref), (m_ax, r_ax)

        def inputs_of(m, s, c, k_, period, rows, step_index, extra):
            ref_row, load_row = rows
            return _split_inputs(step_index, ref_row, load_row, torque_space=torque_space, noisy=noisy,
                                 drive=hydraulic), extra

    def start(m, *args):
        q_r, qd_r, extra = first_sample(m, *args)
        q_init = q_r if q0 is None else jnp.asarray(q0, dtype)
        qd_init = qd_r if qd0 is None else jnp.asarray(qd0, dtype)
        plant0 = _as_tuple_state(q_init, qd_init, cut0)
        measured0 = (plant0.q, plant0.qd)
        if hydraulic:  # the drive at its rest pressures for the first pose, spools closed
            rest = rest_state(m, q_init).drive
            drive0 = DriveState(*(tuple(jnp.asarray(x, dtype)[i] for i in range(3)) for x in rest))
            plant0 = plant0._replace(drive=drive0)
            measured0 = (*measured0, (drive0.p_head, drive0.p_rod))
        state0 = State(plant0, measured0 if controller.delay else None)
        return state0, _initial_acc(dtype, n, drive=hydraulic), extra

    carry0 = jax.vmap(start, in_axes=start_axes, axis_size=batch)(*start_args)
    varying = _varying_axes((machine, soil, contact, controller, reference, keys))
    if varying:  # inside shard_map the carry varies over the same mesh axes as the inputs
        carry0 = _as_varying(carry0, varying)

    def one(m, s, c, k_, sample, rows, step_index, carry):
        """One control period of one sample (vmapped over the batch)."""
        state, acc, extra = carry
        x, extra = inputs_of(m, s, c, k_, sample, rows, step_index, extra)
        period = sample if not planned else ref.t[1] - ref.t[0]
        new, acc, _ = _closed_loop_period(Plant(m, s, c), k_, state, acc, x, period, n=n,
                                          stall=_stall_limits(stall_error, stall_window, period, dtype), options=options)
        return new, acc, extra

    step_one = jax.vmap(one, in_axes=(m_ax, s_ax, c_ax, k_ax, *sample_axes, row_axes, None, 0))

    def body(carry, inputs):
        step_index, *rows = inputs
        return step_one(machine, soil, contact, controller, *sample_args, tuple(rows), step_index, carry), None

    (final, acc, extra), _ = jax.lax.scan(body, carry0, xs, unroll=options.unroll)

    if planned:
        def summarize(m, s, c, fin, a):
            return _summary(Plant(m if hydraulic else None, s, c), ref.t[0], ref.t[1] - ref.t[0], n, fin.plant, a)

        summary = jax.vmap(summarize, in_axes=(m_ax, s_ax, c_ax, 0, 0))(machine, soil, contact, final, acc)
        return summary._replace(reference_outside=extra[1])

    def summarize(m, s, c, r, fin, a):
        return _summary(Plant(m if hydraulic else None, s, c), r.t[0], r.t[1] - r.t[0], n, fin.plant, a)

    return jax.vmap(summarize, in_axes=(m_ax, s_ax, c_ax, r_ax, 0, 0))(machine, soil, contact, ref, final, acc)


def _planned_inputs(machine, soil, contact, controller: Controller, path, t, period, plan_carry, nominal_soil, *,
                    torque_space: bool, barrier=None):
    """One sample's :class:`~exdyn_jax.closed_loop.StepInputs` from its path at instant ``t``
    (what :func:`reference_columns` and :func:`_load_columns` store for a sampled
    reference) and the planned-path carry: ``(inputs, plan_carry)``.

    ``plan_carry`` = ``(rate_sum, outside)``: the sum of the desired cut-length
    rates before this instant (the desired cut length is it times the period,
    as :func:`desired_load` integrates it) and whether the reference has left
    its limits so far."""
    rate_sum, outside = plan_carry
    p, pd, q_d, qd_d, qdd_d, c3 = runtime_identity(barrier, tuple(reference_at(machine, path, t, barrier)))
    nominal = controller_model(machine, controller)
    ctrl_soil = soil if nominal_soil is None else nominal_soil
    if soil is None:  # free air: no desired load (as desired_load without a soil)
        load = jnp.zeros(3, q_d.dtype)
    else:
        # behind a barrier: each of the load's entries would recompute the force's exponentials
        f = runtime_identity(barrier, soil_lib.tip_force(ctrl_soil, contact, p[:2], pd[:2], rate_sum * period))
        load = -(tip_jacobian(nominal, q_d).T @ f)
        rate_sum = rate_sum + soil_lib.cut_length_rate(contact, p[1], pd[0])
    ff = feedforward_torque(nominal, controller.gains, q_d, qd_d, qdd_d, load) if torque_space else load
    outside = outside | reference_outside(machine, p, q_d, c3=c3)
    r = lambda a: (a[0], a[1], a[2])  # noqa: E731
    x = StepInputs(None, r(q_d), r(qd_d), r(qdd_d), (p[0], p[1]), r(load), r(ff))
    # materialised once: every stage of the step reads them
    x, rate_sum, outside = runtime_identity(barrier, (x, rate_sum, outside))
    return x, (rate_sum, outside)
