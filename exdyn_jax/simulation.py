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
from exdyn_jax.controller import Controller, control_torque_scalar, feedforward_torque, nominal_machine
from exdyn_jax.dynamics import forward_dynamics_scalar
from exdyn_jax.kinematics import ChainGeometry, chain_geometry, chain_tip_jacobian, tip_jacobian
from exdyn_jax.machine import Machine
from exdyn_jax.rams import ram_lengths_and_levers
from exdyn_jax.reference import Reference


class PlantState(NamedTuple):
    """State of the plant: joint angles ``q`` rad, rates ``qd`` rad/s, and the
    soil state ``cut`` (the cut length sum(dx), m).

    Inside the integrator ``q`` and ``qd`` are 3-tuples of scalars (so that a
    batch is a tuple of ``(B,)`` arrays); :func:`rollout` returns arrays.
    """

    q: Any
    qd: Any
    cut: Any


class Environment(NamedTuple):
    """What the bucket digs: an Alekseeva soil and its contact settings, or
    ``None`` for free air."""

    soil: Any
    contact: Any


class _Point(NamedTuple):
    """Everything the plant and the controller need at one configuration."""

    geo: ChainGeometry
    levers: tuple  # dL_k/dtheta_k, m/rad
    lengths: tuple  # ram lengths, m
    jx: tuple  # tip Jacobian rows
    jz: tuple


def _point(machine: Machine, q) -> _Point:
    geo = chain_geometry(machine, *q)
    lengths, levers = ram_lengths_and_levers(machine, geo)
    jx, jz = chain_tip_jacobian(geo)
    return _Point(geo, levers, lengths, jx, jz)


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _soil_terms(env: Environment | None, pt: _Point, qd, cut):
    """Soil force ``(fx, fz)`` on the edge, cut-length rate and payload mass."""
    vx, vz = _dot3(pt.jx, qd), _dot3(pt.jz, qd)
    z = pt.geo.joints[3][1]
    if env is None or env.soil is None:
        zero = 0.0 * z
        return (zero, zero), zero, 0.0
    f = soil_lib.tip_force_xz(env.soil, env.contact, z, vx, vz, cut)
    rate = soil_lib.cut_length_rate(env.contact, z, vx)
    return f, rate, soil_lib.payload_mass(env.soil, env.contact, cut)


def plant_derivative(machine: Machine, env: Environment | None, state: PlantState, ram_forces) -> PlantState:
    """Time derivative of the plant state for held ram forces (3-tuple or ``(3,)``, N).

    ``state.q`` and ``state.qd`` may be 3-tuples of scalars or ``(3,)`` arrays;
    the result has 3-tuples.
    """
    q, qd = tuple(state.q[i] for i in range(3)), tuple(state.qd[i] for i in range(3))
    pt = _point(machine, q)
    f_tip, cut_rate, payload = _soil_terms(env, pt, qd, state.cut)
    tau = tuple(pt.levers[i] * ram_forces[i] for i in range(3))
    qdd = forward_dynamics_scalar(machine, pt.geo, qd, tau, f_tip=f_tip, payload_mass=payload)
    return PlantState(qd, qdd, cut_rate)


def rk4_step(machine: Machine, env: Environment | None, state: PlantState, ram_forces, dt) -> PlantState:
    """One classical Runge-Kutta step of length ``dt`` (s) with held ram forces.

    The four stages run as a ``lax.scan`` over the stage coefficients, so the
    plant's right-hand side is traced and compiled once rather than four times
    (compile time drops about fourfold; the run time is the same).
    """
    dtype = jnp.result_type(state.cut)
    offsets = jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype=dtype) * dt  # where the next stage is
    weights = jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype=dtype) * (dt / 6)
    x0 = _flat(state)

    # the stage carry is one flat array: XLA:CPU emits a kernel per carry element
    def stage(carry, coef):
        trial, total = carry[:7], carry[7:]
        k = _flat(plant_derivative(machine, env, _unflat(trial), ram_forces))
        return jnp.concatenate([x0 + coef[0] * k, total + coef[1] * k]), None

    out, _ = jax.lax.scan(stage, jnp.concatenate([x0, x0]), jnp.stack([offsets, weights], axis=1))
    return _unflat(out[7:])


def _flat(state: PlantState):
    return jnp.stack([*state.q, *state.qd, state.cut])


def _unflat(x) -> PlantState:
    return PlantState((x[0], x[1], x[2]), (x[3], x[4], x[5]), x[6])


def _integrate_period(machine, env, state, ram_forces, dt, substeps: int):
    for _ in range(substeps):  # static, small
        state = rk4_step(machine, env, state, ram_forces, dt)
    return state


def _as_tuple_state(q, qd, cut) -> PlantState:
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    return PlantState(tuple(q[..., i] for i in range(3)), tuple(qd[..., i] for i in range(3)), jnp.asarray(cut, q.dtype))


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
    state0 = _as_tuple_state(q0, jnp.asarray(qd0, q0.dtype), cut0)
    h = dt / substeps
    forces = jnp.asarray(ram_forces, q0.dtype)

    def step(state, f):
        new = _integrate_period(machine, env, state, (f[0], f[1], f[2]), h, substeps)
        return new, new

    if checkpoint:
        step = jax.checkpoint(step)
    _, traj = jax.lax.scan(step, state0, forces)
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


_ACC_SIZES = (("sum_e2", 3), ("max_tip", 2), ("peak", 3), ("ratio", 3), ("sat", 3), ("energy", 0), ("engaged", 0))


def _pack_carry(state: PlantState, meas, acc):
    m = jnp.stack([*meas[0], *meas[1]])
    a = jnp.stack([v for name, size in _ACC_SIZES for v in (acc[name] if size else (acc[name],))])
    return _flat(state), m, a, acc["diverged_at"]


def _unpack_carry(packed):
    x, m, a, diverged_at = packed
    state = _unflat(x)
    meas = ((m[0], m[1], m[2]), (m[3], m[4], m[5]))
    acc, i = {}, 0
    for name, size in _ACC_SIZES:
        acc[name] = tuple(a[i + j] for j in range(size)) if size else a[i]
        i += max(size, 1)
    acc["diverged_at"] = diverged_at
    return state, meas, acc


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
    cut0=0.0,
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
        cut0: initial cut length sum(dx), m (soil already in the bucket; with
            ``contact.payload`` its mass rides at G4 from the start).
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
    gains = controller.gains
    ctrl_soil = soil if nominal_soil is None else nominal_soil
    _, load_d = desired_load(None if soil is None else ctrl_soil, contact, nominal, ref)
    ff = feedforward_torque(nominal, gains, ref.q, ref.qd, ref.qdd, load_d)
    n = ref.q.shape[0]
    period = ref.t[1] - ref.t[0]
    h = period / substeps
    noisy = key is not None

    q_init = ref.q[0] if q0 is None else jnp.asarray(q0, dtype)
    qd_init = ref.qd[0] if qd0 is None else jnp.asarray(qd0, dtype)
    state0 = _as_tuple_state(q_init, qd_init, cut0)
    lo = jnp.asarray(machine.joints.lower, dtype) - divergence_tolerance
    hi = jnp.asarray(machine.joints.upper, dtype) + divergence_tolerance
    push, pull = machine.rams.force_push, machine.rams.force_pull
    zero = jnp.zeros((), dtype)
    acc0 = dict(
        sum_e2=(zero,) * 3, max_tip=(zero,) * 2, peak=(zero,) * 3, ratio=(zero,) * 3, sat=(zero,) * 3,
        energy=zero, engaged=zero, diverged_at=jnp.asarray(n, jnp.int32),
    )

    # Per-step inputs packed into one (N, K) array: one slice a step instead of ~20.
    columns = [ref.q, ref.qd, ref.qdd, ff, load_d, ref.cartesian[:, :2]]
    if noisy:
        nz = jax.random.normal(key, (2, n, 3), dtype)
        columns += [nz[0] * controller.noise_q, nz[1] * controller.noise_qd]
    xs = (jnp.arange(n, dtype=jnp.int32), jnp.concatenate(columns, axis=1))

    def split_inputs(k, row):
        r = lambda i: (row[i], row[i + 1], row[i + 2])  # noqa: E731
        x = dict(k=k, q_d=r(0), qd_d=r(3), qdd_d=r(6), ff=r(9), load_d=r(12), tip_d=(row[15], row[16]))
        if noisy:
            x["noise_q"], x["noise_qd"] = r(17), r(20)
        return x

    # The carry is packed into three flat arrays: XLA:CPU emits one fusion per
    # carry element, so a tuple of ~40 scalars costs ~40 kernel launches a step.
    def step(packed, inputs):
        x = split_inputs(*inputs)
        state, meas_prev, acc = _unpack_carry(packed)
        alive = acc["diverged_at"] == n
        q, qd = state.q, state.qd
        pt = _point(machine, q)
        if noisy:
            meas_now = (tuple(q[i] + x["noise_q"][i] for i in range(3)), tuple(qd[i] + x["noise_qd"][i] for i in range(3)))
        else:
            meas_now = (q, qd)
        q_m, qd_m = meas_prev if controller.delay else meas_now
        pt_m = pt if (q_m is q) else _point(machine, q_m)

        f_tip, _, _ = _soil_terms(env, pt, qd, state.cut)  # what a force sensor at the edge reads
        load = tuple(-(pt_m.jx[i] * f_tip[0] + pt_m.jz[i] * f_tip[1]) for i in range(3))
        e_m = tuple(x["q_d"][i] - q_m[i] for i in range(3))
        ed_m = tuple(x["qd_d"][i] - qd_m[i] for i in range(3))
        tau = control_torque_scalar(nominal, gains, pt_m.geo, qd_m, e_m, ed_m, x["qdd_d"], x["ff"], load, x["load_d"])
        cmd = tuple(tau[i] / pt_m.levers[i] for i in range(3))  # Gamma^-1 tau (Gamma is diagonal)
        forces = tuple(jnp.clip(cmd[i], -pull[i], push[i]) for i in range(3))
        saturated = tuple(forces[i] != cmd[i] for i in range(3))

        new = _integrate_period(machine, env, state, forces, h, substeps)
        ok = alive
        for i in range(3):
            ok = ok & jnp.isfinite(new.q[i]) & jnp.isfinite(new.qd[i]) & (new.q[i] >= lo[i]) & (new.q[i] <= hi[i])
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, state)

        # the diverging step and a frozen run do not count (the averages divide by
        # the steps before divergence); jnp.where, not a 0/1 weight, so that a NaN
        # there cannot leak into the figures of merit
        keep = lambda new_value, old_value: jnp.where(ok, new_value, old_value)  # noqa: E731
        e = tuple(x["q_d"][i] - q[i] for i in range(3))
        tip = (pt.geo.joints[3][0] + machine.links.a1, pt.geo.joints[3][1])
        limit = tuple(jnp.where(forces[i] >= 0, push[i], pull[i]) for i in range(3))
        power = sum(jnp.maximum(forces[i] * pt.levers[i] * qd[i], 0.0) for i in range(3))
        engaged = zero if env is None else (soil_lib.engagement(env.contact, tip[1]) > 0.5).astype(dtype)
        old = acc
        acc = dict(
            sum_e2=tuple(old["sum_e2"][i] + e[i] ** 2 for i in range(3)),
            max_tip=tuple(jnp.maximum(old["max_tip"][i], jnp.abs(tip[i] - x["tip_d"][i])) for i in range(2)),
            peak=tuple(jnp.maximum(old["peak"][i], jnp.abs(forces[i])) for i in range(3)),
            ratio=tuple(jnp.maximum(old["ratio"][i], jnp.abs(forces[i]) / limit[i]) for i in range(3)),
            sat=tuple(old["sat"][i] + saturated[i].astype(dtype) * period for i in range(3)),
            energy=old["energy"] + power * period,
            engaged=old["engaged"] + engaged * period,
        )
        acc = jax.tree_util.tree_map(keep, acc, {k: old[k] for k in acc})
        acc["diverged_at"] = jnp.where(alive & ~ok, x["k"], old["diverged_at"])
        rec = None
        if record:
            fill = zero if env is None else soil_lib.bucket_fill(env.soil, state.cut, env.contact)
            st = jnp.stack
            rec = (st(q), st(qd), st(tip), st(pt.lengths), st(forces), st(cmd), st(f_tip), fill, st(saturated))
        return _pack_carry(new, meas_now, acc), rec

    if checkpoint:
        step = jax.checkpoint(step)
    packed, rec = jax.lax.scan(step, _pack_carry(state0, (state0.q, state0.qd), acc0), xs, unroll=unroll)
    final, _, acc = _unpack_carry(packed)

    st = jnp.stack
    steps_done = jnp.minimum(acc["diverged_at"], n).astype(dtype)
    mse_joint = st(acc["sum_e2"]) / jnp.maximum(steps_done, 1.0)
    mse = jnp.mean(mse_joint)
    diverged = acc["diverged_at"] < n
    fill_end = zero if env is None else soil_lib.bucket_fill(env.soil, final.cut, env.contact)
    summary = SimSummary(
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
        divergence_time=jnp.where(diverged, ref.t[0] + (acc["diverged_at"] + 1) * period, jnp.inf),
    )
    if not record:
        return SimResult._make([None] * (len(SimResult._fields) - 1) + [summary])
    q, qd, tip, L, F, cmd, f_tip, fill, sat = rec
    return SimResult(ref.t, q, qd, ref.q, ref.qd, tip, ref.cartesian[:, :2], L, F, cmd, f_tip, fill, sat, summary)
