"""Closed-loop digging simulation and open-loop rollouts.

The plant is the digging model driven by ram forces and the soil:

    D qdd + C qd + G + B = Gamma(q) F_ram + J_tip^T F_tip(q, qd, s)
    ds/dt = engagement(z_tip) |xd_tip|          (s = cut length sum(dx))

integrated by fixed-step RK4 inside ``lax.scan``. The controller
(:mod:`exdyn_jax.controller`) runs at the reference's sample rate with
zero-order hold of the ram forces; each control period may be split into
``substeps`` RK4 steps.

:func:`simulate` is a pure function of (machine, soil, contact, controller,
reference): jit it, vmap it over any numeric leaf, differentiate it. It returns
a :class:`SimResult` with the recorded signals (if ``record``) and a
:class:`SimSummary` of figures of merit accumulated during the run, so that
batch runs need not store trajectories. Divergence (a non-finite state or a
joint beyond its limits by more than ``divergence_tolerance``) freezes the state
and is reported with its time, instead of returning garbage.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from exdyn_jax import soil as soil_lib
from exdyn_jax.controller import Controller, control_torque, nominal_machine
from exdyn_jax.dynamics import forward_dynamics
from exdyn_jax.kinematics import tip_jacobian, tip_position
from exdyn_jax.machine import Machine
from exdyn_jax.rams import clip_ram_forces, ram_lengths, ram_lever_arms
from exdyn_jax.reference import Reference


class PlantState(NamedTuple):
    """State of the plant: joint angles ``q`` ``(3,)`` rad, rates ``qd`` ``(3,)``
    rad/s, and the soil state: cut length ``cut`` (scalar, m)."""

    q: Any
    qd: Any
    cut: Any


class Environment(NamedTuple):
    """What the bucket digs: an Alekseeva soil and its contact settings, or
    ``None`` for free air."""

    soil: Any
    contact: Any


def tip_soil_force(machine: Machine, env: Environment | None, q, qd, cut):
    """Soil force on the edge ``(2,)`` N, zero in free air."""
    if env is None or env.soil is None:
        return jnp.zeros(2, dtype=jnp.result_type(q))
    pos = tip_position(machine, q)
    vel = tip_jacobian(machine, q) @ qd
    return soil_lib.tip_force(env.soil, env.contact, pos, vel, cut)


def plant_derivative(machine: Machine, env: Environment | None, state: PlantState, ram_forces) -> PlantState:
    """Time derivative of the plant state for held ram forces ``(3,)`` N."""
    q, qd, cut = state
    J = tip_jacobian(machine, q)
    pos = tip_position(machine, q)
    vel = J @ qd
    if env is None or env.soil is None:
        f_tip = jnp.zeros(2, dtype=q.dtype)
        cut_rate = jnp.zeros((), dtype=q.dtype)
        payload = 0.0
    else:
        f_tip = soil_lib.tip_force(env.soil, env.contact, pos, vel, cut)
        cut_rate = soil_lib.cut_length_rate(env.contact, pos[1], vel[0])
        payload = soil_lib.payload_mass(env.soil, env.contact, cut)
    tau = ram_lever_arms(machine, q) * ram_forces
    qdd = forward_dynamics(machine, q, qd, tau, f_tip=f_tip, payload_mass=payload)
    return PlantState(qd, qdd, cut_rate)


def rk4_step(machine: Machine, env: Environment | None, state: PlantState, ram_forces, dt) -> PlantState:
    """One classical Runge-Kutta step of length ``dt`` (s) with held ram forces."""
    f = lambda s: plant_derivative(machine, env, s, ram_forces)  # noqa: E731
    add = lambda s, k, h: jax.tree_util.tree_map(lambda a, b: a + h * b, s, k)  # noqa: E731
    k1 = f(state)
    k2 = f(add(state, k1, dt / 2))
    k3 = f(add(state, k2, dt / 2))
    k4 = f(add(state, k3, dt))
    return jax.tree_util.tree_map(lambda s, a, b, c, d: s + dt / 6 * (a + 2 * b + 2 * c + d), state, k1, k2, k3, k4)


def _integrate_period(machine, env, state, ram_forces, dt, substeps: int):
    for _ in range(substeps):  # static, small
        state = rk4_step(machine, env, state, ram_forces, dt)
    return state


# ----------------------------------------------------------------------------- open loop


@functools.partial(jax.jit, static_argnames=("substeps", "checkpoint"))
def rollout(machine: Machine, q0, qd0, ram_forces, dt, soil=None, contact=None, cut0=0.0, *, substeps: int = 1, checkpoint: bool = False):
    """Open-loop simulation driven by a sampled ram-force history.

    Args:
        machine: the machine.
        q0, qd0: initial joint angles and rates ``(3,)``.
        ram_forces: ``(N, 3)`` ram forces (N), held over each sample period.
        dt: sample period, s; each period takes ``substeps`` RK4 steps.
        soil, contact: an Alekseeva soil and its :class:`~exdyn_jax.soil.SoilContact`
            (both or neither; neither = free air).
        cut0: initial cut length, m.

    Returns:
        :class:`PlantState` of arrays with ``N + 1`` rows (the initial state first).
    """
    env = None if soil is None else Environment(soil, contact)
    q0 = jnp.asarray(q0)
    state0 = PlantState(q0, jnp.asarray(qd0, q0.dtype), jnp.asarray(cut0, q0.dtype))
    h = dt / substeps

    def step(state, forces):
        new = _integrate_period(machine, env, state, forces, h, substeps)
        return new, new

    if checkpoint:
        step = jax.checkpoint(step)
    _, traj = jax.lax.scan(step, state0, jnp.asarray(ram_forces, q0.dtype))
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), state0, traj)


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
        diverged: whether the run diverged.
        divergence_time: time of divergence, s (``inf`` if none).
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


class SimResult(NamedTuple):
    """Recorded signals of a closed-loop run (``N`` controller samples) and the summary.

    Attributes (when recorded; ``None`` otherwise):
        t ``(N,)`` s; q, qd, q_des, qd_des ``(N, 3)``; tip, tip_des ``(N, 2)`` m;
        ram_length ``(N, 3)`` m; ram_force ``(N, 3)`` N (applied, after
        clipping); ram_force_cmd ``(N, 3)`` N (before clipping); f_tip ``(N, 2)``
        N (soil force on the edge); fill ``(N,)``; saturated ``(N, 3)`` bool;
        summary: :class:`SimSummary`.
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


@functools.partial(jax.jit, static_argnames=("substeps", "record", "checkpoint", "unroll"))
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
    key=None,
    substeps: int = 1,
    divergence_tolerance=0.1,
    record: bool = True,
    checkpoint: bool = False,
    unroll: int = 1,
) -> SimResult:
    """Simulate the closed-loop dig.

    Args:
        machine: the true plant.
        soil, contact: the Alekseeva soil and its contact settings (``soil=None``
            for free air).
        controller: gains, mass offset of the nominal model, sensor noise, delay.
        reference: joint-space reference sampled at the controller rate
            (:func:`exdyn_jax.reference.sample_reference`); its sample period is
            the control period.
        nominal_soil: the controller's soil model for the desired load (default:
            the true soil).
        q0, qd0: initial state (default: the reference's first sample).
        key: PRNG key for the sensor noise (no noise when ``None``).
        substeps: RK4 steps per control period (static).
        divergence_tolerance: how far (rad) a joint may leave its limits before
            the run is declared diverged.
        record: store the signals (static); ``False`` keeps only the summary.
        checkpoint: rematerialise each step in reverse mode (static; saves memory).
        unroll: ``lax.scan`` unroll factor (static).

    Returns:
        :class:`SimResult`.
    """
    ref = reference
    dtype = jnp.result_type(ref.q)
    env = None if soil is None else Environment(soil, contact)
    nominal = nominal_machine(machine, controller.mass_offset)
    ctrl_soil = soil if nominal_soil is None else nominal_soil
    f_tip_d, load_d = desired_load(None if soil is None else ctrl_soil, contact, nominal, ref)
    tip_d = ref.cartesian[:, :2]
    n = ref.q.shape[0]
    period = ref.t[1] - ref.t[0]
    h = period / substeps

    if key is None:
        noise = jnp.zeros((n, 2, 3), dtype)
    else:
        noise = jax.random.normal(key, (n, 2, 3), dtype) * jnp.stack([controller.noise_q, controller.noise_qd])
    q_init = ref.q[0] if q0 is None else jnp.asarray(q0, dtype)
    qd_init = ref.qd[0] if qd0 is None else jnp.asarray(qd0, dtype)
    state0 = PlantState(q_init, qd_init, jnp.zeros((), dtype))
    lo = jnp.asarray(machine.joints.lower, dtype) - divergence_tolerance
    hi = jnp.asarray(machine.joints.upper, dtype) + divergence_tolerance
    push, pull = machine.rams.force_push, machine.rams.force_pull
    zeros3 = jnp.zeros(3, dtype)
    acc0 = dict(
        sum_e2=zeros3, max_tip=jnp.zeros(2, dtype), peak=zeros3, ratio=zeros3, sat=zeros3,
        energy=jnp.zeros((), dtype), engaged=jnp.zeros((), dtype),
        diverged_at=jnp.asarray(n, jnp.int32),
    )
    meas0 = (q_init, qd_init)

    def step(carry, xs):
        state, meas_prev, acc = carry
        k, q_d, qd_d, qdd_d, ld, tipd, nz = xs
        alive = acc["diverged_at"] == n
        meas_now = (state.q + nz[0], state.qd + nz[1])
        q_m, qd_m = meas_prev if controller.delay else meas_now
        f_tip = tip_soil_force(machine, env, state.q, state.qd, state.cut)
        load = -(tip_jacobian(machine, q_m).T @ f_tip)
        tau = control_torque(nominal, controller.gains, q_m, qd_m, q_d, qd_d, qdd_d, load, ld)
        cmd = tau / ram_lever_arms(machine, q_m)  # Gamma^-1 tau (Gamma is diagonal)
        forces, saturated = clip_ram_forces(machine, cmd)
        new = _integrate_period(machine, env, state, forces, h, substeps)
        ok = jnp.all(jnp.isfinite(new.q)) & jnp.all(jnp.isfinite(new.qd)) & jnp.all((new.q >= lo) & (new.q <= hi))
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(alive & ok, a, b), new, state)

        tip = tip_position(machine, state.q)
        e = q_d - state.q
        rate = ram_lever_arms(machine, state.q) * state.qd  # dL/dt
        limit = jnp.where(forces >= 0, push, pull)
        engaged = 0.0 if env is None else (soil_lib.engagement(env.contact, tip[1]) > 0.5).astype(dtype)
        w = alive.astype(dtype)
        acc = dict(
            sum_e2=acc["sum_e2"] + w * e**2,
            max_tip=jnp.maximum(acc["max_tip"], w * jnp.abs(tip - tipd)),
            peak=jnp.maximum(acc["peak"], w * jnp.abs(forces)),
            ratio=jnp.maximum(acc["ratio"], w * jnp.abs(forces) / limit),
            sat=acc["sat"] + w * saturated.astype(dtype) * period,
            energy=acc["energy"] + w * jnp.sum(jnp.maximum(forces * rate, 0.0)) * period,
            engaged=acc["engaged"] + w * engaged * period,
            diverged_at=jnp.where(alive & ~ok, k, acc["diverged_at"]),
        )
        rec = None
        if record:
            fill = jnp.zeros((), dtype) if env is None else soil_lib.bucket_fill(env.soil, state.cut, env.contact)
            rec = (state.q, state.qd, tip, ram_lengths(machine, state.q), forces, cmd, f_tip, fill, saturated)
        return (new, meas_now, acc), rec

    if checkpoint:
        step = jax.checkpoint(step)
    xs = (jnp.arange(n, dtype=jnp.int32), ref.q, ref.qd, ref.qdd, load_d, tip_d, noise)
    (final, _, acc), rec = jax.lax.scan(step, (state0, meas0, acc0), xs, unroll=unroll)

    steps_done = jnp.minimum(acc["diverged_at"], n).astype(dtype)
    mse_joint = acc["sum_e2"] / jnp.maximum(steps_done, 1.0)
    mse = jnp.mean(mse_joint)
    diverged = acc["diverged_at"] < n
    fill_end = jnp.zeros((), dtype) if env is None else soil_lib.bucket_fill(env.soil, final.cut, env.contact)
    summary = SimSummary(
        mse_joint=mse_joint,
        mse=mse,
        rms=jnp.sqrt(mse),
        max_tip_error=acc["max_tip"],
        peak_ram_force=acc["peak"],
        peak_force_ratio=acc["ratio"],
        saturation_time=acc["sat"],
        energy=acc["energy"],
        fill=fill_end,
        dig_time=acc["engaged"],
        diverged=diverged,
        divergence_time=jnp.where(diverged, ref.t[0] + (acc["diverged_at"] + 1) * period, jnp.inf),
    )
    if not record:
        return SimResult(*([None] * 12), summary=summary)
    q, qd, tip, L, F, cmd, f_tip, fill, sat = rec
    return SimResult(ref.t, q, qd, ref.q, ref.qd, tip, tip_d, L, F, cmd, f_tip, fill, sat, summary)


def tracking_loss(result: SimResult):
    """Mean squared joint tracking error of a run, rad^2 (a differentiable scalar)."""
    return result.summary.mse
