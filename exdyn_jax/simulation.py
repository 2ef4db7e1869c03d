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

:func:`simulate_batch` runs the same closed loop for a batch of samples (soils,
machines, controllers, dig plans) and returns their summaries: the layout
XLA:CPU runs fastest for batches (``benchmarks/bench_batch_step.py``), equal to
``jax.vmap(simulate)`` to rounding.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from exdyn_jax import _packed
from exdyn_jax import soil as soil_lib
from exdyn_jax._trig import primal_identity, runtime_identity
from exdyn_jax.controller import (
    Controller,
    control_torque_scalar,
    feedforward_torque,
    nominal_machine,
)
from exdyn_jax.dynamics import adjugate_solve_scalar, cholesky_solve_scalar, forward_dynamics_scalar
from exdyn_jax.kinematics import (
    ChainGeometry,
    chain_geometry,
    chain_tip_jacobian,
    tip_jacobian,
)
from exdyn_jax.machine import Machine
from exdyn_jax.rams import ram_lengths_and_levers
from exdyn_jax.reference import PathReference, Reference, reference_at, reference_outside


__all__ = [
    "PlantState",
    "Environment",
    "plant_derivative",
    "rk4_step",
    "rollout",
    "SimSummary",
    "SimResult",
    "desired_load",
    "simulate",
    "simulate_batch",
]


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


def _point(machine: Machine, q, barrier=None, *, rams_too: bool = False) -> _Point:
    """Kinematics and ram levers at joint angles ``q`` (3-tuple of scalars).

    ``barrier`` (an unbatched run-time ``True``, or ``None``) materialises the
    chain geometry once, so that XLA:CPU does not recompute it inside every
    fusion that reads it (see :func:`exdyn_jax._trig.runtime_identity`), and
    with ``rams_too`` the ram lengths, levers and tip Jacobian as well. Its
    tangents in forward mode pass it unmaterialised
    (:func:`exdyn_jax._trig.primal_identity`): a vmap over tangent directions
    then reads the values once per trajectory and fuses their tangents freely
    (the identification's window Jacobians ran 9 % faster so than with no
    barrier, 10 % slower with the tangents materialised too).
    """
    geo = chain_geometry(machine, *q)
    if barrier is not None:
        # joint O1 is the constant origin: kept out, so that XLA still sees the zeros
        c, s, joints, coms = primal_identity(barrier, (geo.c, geo.s, geo.joints[1:], geo.coms))
        geo = ChainGeometry(c, s, (geo.joints[0], *joints), coms)
    lengths, levers = ram_lengths_and_levers(machine, geo)
    jx, jz = chain_tip_jacobian(geo)
    if barrier is not None and rams_too:
        lengths, levers, jx, jz = primal_identity(barrier, (lengths, levers, jx, jz))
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


def _soil_at(env: Environment | None, pt: _Point, qd, cut, barrier=None):
    """:func:`_soil_terms`, materialised behind ``barrier`` (see :func:`_point`)."""
    f, rate, payload = _soil_terms(env, pt, qd, cut)
    if barrier is None or env is None or env.soil is None:
        return f, rate, payload
    if isinstance(payload, (int, float)):  # a Python zero: XLA should keep seeing it
        f, rate = primal_identity(barrier, (f, rate))
        return f, rate, payload
    return primal_identity(barrier, (f, rate, payload))


def plant_derivative(machine: Machine, env: Environment | None, state: PlantState, ram_forces, *, solve=None,
                     barrier=None) -> PlantState:
    """Time derivative of the plant state for held ram forces (3-tuple or ``(3,)``, N).

    ``state.q`` and ``state.qd`` may be 3-tuples of scalars or ``(3,)`` arrays;
    the result has 3-tuples. ``solve``: the inertia-matrix solve (see
    :func:`~exdyn_jax.dynamics.forward_dynamics_scalar`). ``barrier``: see
    :func:`_point` (for batches).
    """
    q, qd = tuple(state.q[i] for i in range(3)), tuple(state.qd[i] for i in range(3))
    pt = _point(machine, q, barrier, rams_too=True)
    f_tip, cut_rate, payload = _soil_at(env, pt, qd, state.cut, barrier)
    tau = tuple(pt.levers[i] * ram_forces[i] for i in range(3))
    if barrier is not None:
        solve = _behind_barrier(barrier, cholesky_solve_scalar if solve is None else solve)
    qdd = forward_dynamics_scalar(machine, pt.geo, qd, tau, f_tip=f_tip, payload_mass=payload, solve=solve)
    return PlantState(qd, qdd, cut_rate)


def _behind_barrier(barrier, solve):
    """``solve`` with its inputs (the inertia matrix, the torques) and its
    solution materialised (see :func:`_point`)."""
    def solve_once(D, b):
        return primal_identity(barrier, solve(*primal_identity(barrier, (D, b))))

    return solve_once


def rk4_step(machine: Machine, env: Environment | None, state: PlantState, ram_forces, dt, *, packed=None,
             barrier=None) -> PlantState:
    """One classical Runge-Kutta step of length ``dt`` (s) with held ram forces.

    The four stages run as a ``lax.scan`` over the stage coefficients, so the
    plant's right-hand side is traced and compiled once rather than four times
    (compile time drops about fourfold; the run time is the same).
    ``barrier``: see :func:`_point` (for batches; not with ``packed``).
    """
    dtype = jnp.result_type(state.cut)
    offsets = jnp.asarray([0.5, 0.5, 1.0, 0.0], dtype=dtype) * dt  # where the next stage is
    weights = jnp.asarray([1.0, 2.0, 2.0, 1.0], dtype=dtype) * (dt / 6)
    x0 = _flat(state)

    # the stage carry is one flat array: XLA:CPU emits a kernel per carry element
    def stage(carry, coef):
        trial, total = carry[:7], carry[7:]
        if packed is None:
            k = _stage_derivative(trial, (machine, env), ram_forces, None, None, barrier)
        else:  # (vectors, others, layout, pick): see exdyn_jax._packed
            k = _stage_derivative(trial, packed[:2], ram_forces, packed[2], packed[3])
        return jnp.concatenate([x0 + coef[0] * k, total + coef[1] * k]), None

    out, _ = jax.lax.scan(stage, jnp.concatenate([x0, x0]), jnp.stack([offsets, weights], axis=1))
    return _unflat(out[7:])


# Rematerialised in reverse mode (the forward pass is unchanged): otherwise the
# stage scan stacks every intermediate of the right-hand side, about 280
# scalars, as a (4,) residual, and XLA:CPU copies each of them between the
# forward and the backward stage loops, a kernel apiece every step. Saving
# only the stage's 7 inputs is much faster to run and to compile
# (docs/benchmarks.md, "Layout choices of the single dig").
# ``operands`` is ``(machine, env)``, or with a ``layout`` the packed
# ``(vectors, others)`` of exdyn_jax._packed, from which ``pick`` takes them.
# The packed constants are the single-trajectory program, which solves for the
# accelerations by the adjugate; the plain one may be vmapped, and keeps the
# Cholesky factorisation (see exdyn_jax.dynamics.adjugate_solve_scalar).
@functools.partial(jax.checkpoint, prevent_cse=False, static_argnums=(3, 4))  # inside a scan, which already keeps it apart
def _stage_derivative(trial, operands, ram_forces, layout, pick, barrier=None):
    if layout is None:
        return _flat(plant_derivative(*operands, _unflat(trial), ram_forces, barrier=barrier))
    machine, env = pick(_packed.unpack(*operands, layout))
    return _flat(plant_derivative(machine, env, _unflat(trial), ram_forces, solve=adjugate_solve_scalar))


def _pick_plant(consts):
    """``(machine, env)`` of the constants ``simulate`` packs."""
    return consts[0], consts[2]


def _flat(state: PlantState):
    return jnp.stack([*state.q, *state.qd, state.cut])


def _unflat(x) -> PlantState:
    return PlantState((x[0], x[1], x[2]), (x[3], x[4], x[5]), x[6])


def _integrate_period(machine, env, state, ram_forces, dt, substeps: int, packed=None):
    for _ in range(substeps):  # static, small
        state = rk4_step(machine, env, state, ram_forces, dt, packed=packed)
    return state


def _as_tuple_state(q, qd, cut) -> PlantState:
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    return PlantState(tuple(q[..., i] for i in range(3)), tuple(qd[..., i] for i in range(3)), jnp.asarray(cut, q.dtype))


# ----------------------------------------------------------------------------- open loop


@functools.partial(jax.jit, static_argnames=("substeps", "checkpoint", "fusion_barrier"))
def rollout(machine: Machine, q0, qd0, ram_forces, dt, soil=None, contact=None, cut0=0.0, *, substeps: int = 1, checkpoint: bool = False,
            fusion_barrier: bool = False):
    """Open-loop simulation driven by a sampled ram-force history.

    Args:
        machine: the machine.
        q0, qd0: initial joint angles and rates ``(3,)``.
        ram_forces: ``(N, 3)`` ram forces (N), held over each sample period;
            or ``(N, substeps, 3)``, one force held over each RK4 sub-step (for
            example interpolated between the samples of a log recorded at a
            lower rate than its controller ran).
        dt: sample period, s; each period takes ``substeps`` RK4 steps.
        soil, contact: an Alekseeva soil and its :class:`~exdyn_jax.soil.SoilContact`
            (both or neither; neither = free air).
        cut0: initial cut length, m.
        substeps: static, RK4 steps per sample period.
        checkpoint: static, rematerialise each period in reverse mode.
        fusion_barrier: static; for a ``vmap`` over many rollouts (the
            identification's windows): the chain geometry, the ram levers
            and tip Jacobian, the soil terms and the inertia-matrix solve's
            inputs and solution of every right-hand side pass a run-time
            identity (:func:`exdyn_jax._trig.primal_identity`), so that
            XLA:CPU computes them once instead of inside every fused kernel
            that reads them (their tangents pass freely). The same results
            to rounding.

    Returns:
        :class:`PlantState` of arrays with ``N + 1`` rows (the initial state first).
    """
    env = None if soil is None else Environment(soil, contact)
    q0 = jnp.asarray(q0)
    state0 = _as_tuple_state(q0, jnp.asarray(qd0, q0.dtype), cut0)
    h = dt / substeps
    forces = jnp.asarray(ram_forces, q0.dtype)
    if forces.ndim == 3 and forces.shape[1] != substeps:
        raise ValueError(f"ram_forces: (N, substeps, 3) needs {substeps} forces per period, got shape {forces.shape}")

    def step(state, xs):
        f, index = xs
        # a run-time True that no vmap batches: the period's index
        barrier = (index >= 0) if fusion_barrier else None

        def sub_step(state, f):
            return rk4_step(machine, env, state, (f[0], f[1], f[2]), h, barrier=barrier), None

        if substeps == 1:
            new, _ = sub_step(state, f if f.ndim == 1 else f[0])
        else:  # a loop, not unrolled: one copy of the plant in the compiled program, half the
            # compile time of the simulation-error fit's window programs at the same run time
            new, _ = jax.lax.scan(sub_step, state, f if f.ndim == 2 else jnp.broadcast_to(f, (substeps, f.shape[0])))
        return new, new

    if checkpoint:
        step = jax.checkpoint(step)
    _, traj = jax.lax.scan(step, state0, (forces, jnp.arange(forces.shape[0])))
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
    reference_outside: Any = None


class SimResult(NamedTuple):
    """Recorded signals of a closed-loop run (``N`` controller samples) and the summary.

    Attributes (when recorded; ``None`` otherwise):
        t ``(N,)`` s; q, qd, q_des, qd_des ``(N, 3)``; tip, tip_des ``(N, 2)`` m;
        ram_length ``(N, 3)`` m; ram_force ``(N, 3)`` N (applied, after
        clipping); ram_force_cmd ``(N, 3)`` N (before clipping); f_tip ``(N, 2)``
        N (soil force on the edge); fill ``(N,)``; saturated ``(N, 3)`` bool;
        summary: :class:`SimSummary`; cut ``(N,)`` m, the cut length
        ``sum(dx)`` (the soil state; zeros without a soil).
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


# XLA:CPU runs a loop body's kernels one after the other, without the cost of
# its concurrent scheduler, only if every buffer they touch is at most 512
# bytes (ThunkExecutor's execute_sequential_buffer_threshold). Slicing each
# step's row out of the (N, K) table of per-step inputs touches the whole
# table. An inner scan over chunks of a few rows touches only the chunk.
_SEQUENTIAL_BYTES = 512


def _chunk_rows(table) -> int:
    """Rows of the per-step input ``table`` ``(N, K)`` per inner scan: as many as
    fit in XLA:CPU's sequential-execution threshold, or 1 (no chunks)."""
    rows = _SEQUENTIAL_BYTES // (table.shape[1] * table.dtype.itemsize)
    return rows if rows >= 2 else 1


def _scan_in_chunks(step, carry, xs, chunk: int, unroll: int = 1):
    """``lax.scan(step, carry, xs)`` as an outer scan over chunks of ``chunk``
    steps and an inner scan over each chunk; the same results to the bit.

    The steps are padded to a whole number of chunks by repeating the last
    input; a padded step leaves the carry as it was, and its outputs are
    dropped. Why: the inner loop's body then touches only its chunk of the
    inputs, small enough for XLA:CPU's sequential executor (see
    ``_SEQUENTIAL_BYTES``), which makes the single dig's forward run faster;
    the gradient is unchanged (docs/benchmarks.md, "Layout choices of the
    single dig")."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    if chunk <= 1 or n < 2 * chunk:
        return jax.lax.scan(step, carry, xs, unroll=unroll)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n

    def blocks(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)], axis=0)
        return a.reshape((n_chunks, chunk) + a.shape[1:])

    live = (jnp.arange(n_chunks * chunk) < n).reshape(n_chunks, chunk)

    def inner(c, inputs):
        x, ok = inputs
        new, y = step(c, x)
        if pad:
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, c)
        return new, y

    def outer(c, inputs):
        return jax.lax.scan(inner, c, inputs, unroll=unroll)

    carry, ys = jax.lax.scan(outer, carry, (jax.tree_util.tree_map(blocks, xs), live))
    ys = jax.tree_util.tree_map(lambda a: a.reshape((n_chunks * chunk,) + a.shape[2:])[:n], ys)
    return carry, ys


def _follow(tree, ref):
    """``tree`` unchanged in value, but traced as depending on the scalar ``ref``.

    Why: the scan's initial accumulators are constants, so under ``vmap`` they
    start unbatched and under ``jvp`` without a tangent; the body makes them
    batched and differentiated, and JAX then traces the body again (once per
    transformation, and the inner RK4 scan again within each pass). Started
    batched and with a tangent, like the state they follow, the tuner's
    forward-mode simulation traces in about a second less. ``ref`` is read
    only through ``isfinite`` and ``0 * ref`` where finite, so a non-finite
    initial state still leaves the accumulators at their values.
    """
    ok = jnp.isfinite(ref)

    def one(leaf):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            return leaf + jnp.where(ok, 0.0 * ref, 0.0).astype(leaf.dtype)
        return jnp.where(ok, leaf, leaf)
    return jax.tree.map(one, tree)


def _loop_constants(machine: Machine, dtype, divergence_tolerance):
    """Joint bounds of the divergence test (``(3,)`` rad) and ram force limits (``(3,)`` N)."""
    lo = jnp.asarray(machine.joints.lower, dtype) - divergence_tolerance
    hi = jnp.asarray(machine.joints.upper, dtype) + divergence_tolerance
    return lo, hi, machine.rams.force_push, machine.rams.force_pull


def _initial_acc(dtype, n: int):
    """The figures-of-merit accumulators before the first step; ``diverged_at = n`` means alive."""
    zero = jnp.zeros((), dtype)
    return dict(
        sum_e2=(zero,) * 3, max_tip=(zero,) * 2, peak=(zero,) * 3, ratio=(zero,) * 3, sat=(zero,) * 3,
        energy=zero, engaged=zero, diverged_at=jnp.asarray(n, jnp.int32),
    )


def _reference_columns(ref: Reference):
    """Per-step inputs that depend on the reference only: ``(N, 11)`` = q_d, qd_d, qdd_d, tip_d."""
    return jnp.concatenate([ref.q, ref.qd, ref.qdd, ref.cartesian[:, :2]], axis=1)


def _load_columns(machine, soil, contact, controller: Controller, ref: Reference, nominal_soil, key):
    """Per-step inputs that depend on the soil and the controller: ``(N, K)`` = load_d
    (3), then ff (3) in torque space only (in acceleration space ff is load_d), then
    the sensor noise of q and qd (3 + 3) if ``key`` is given."""
    nominal = nominal_machine(machine, controller.mass_offset)
    ctrl_soil = soil if nominal_soil is None else nominal_soil
    _, load_d = desired_load(None if soil is None else ctrl_soil, contact, nominal, ref)
    columns = [load_d]
    if controller.gains.space != "acceleration":
        columns.append(feedforward_torque(nominal, controller.gains, ref.q, ref.qd, ref.qdd, load_d))
    if key is not None:
        columns.append(_noise_columns(key, controller, ref.q.shape[0], jnp.result_type(ref.q)))
    return jnp.concatenate(columns, axis=1)


def _noise_columns(key, controller: Controller, n: int, dtype):
    """The sensor noise of q and qd for ``n`` steps, ``(n, 6)``."""
    nz = jax.random.normal(key, (2, n, 3), dtype)
    return jnp.concatenate([nz[0] * controller.noise_q, nz[1] * controller.noise_qd], axis=1)


def _split_inputs(k, ref_row, load_row, *, torque_space: bool, noisy: bool):
    """The per-step inputs as 3-tuples (2-tuple for tip_d) of scalars."""
    r = lambda row, i: (row[i], row[i + 1], row[i + 2])
    x = dict(k=k, q_d=r(ref_row, 0), qd_d=r(ref_row, 3), qdd_d=r(ref_row, 6), tip_d=(ref_row[9], ref_row[10]))
    x["load_d"] = r(load_row, 0)
    i = 3
    if torque_space:
        x["ff"], i = r(load_row, 3), 6
    else:
        x["ff"] = x["load_d"]  # feedforward_torque in acceleration space
    if noisy:
        x["noise_q"], x["noise_qd"] = r(load_row, i), r(load_row, i + 3)
    return x


def _control_step(machine, nominal, env, controller: Controller, period, bounds, x, state: PlantState, meas_prev, acc,
                  *, n: int, noisy: bool, record: bool, integrate, barrier=None):
    """One control period on scalars: measure, control, integrate, check, accumulate.

    ``integrate(state, pt, soil_terms, forces)`` advances the plant over the
    period (``pt`` and ``soil_terms``: the kinematics and the soil terms at
    ``state``, for integrators that reuse them as the first RK4 stage).
    ``barrier``: see :func:`_point`; it also materialises the divergence test.
    Returns ``(new_state, meas_now, acc, signals)``.
    """
    lo, hi, push, pull = bounds
    dtype = jnp.result_type(state.cut)
    zero = jnp.zeros((), dtype)
    alive = acc["diverged_at"] == n
    q, qd = state.q, state.qd
    pt = _point(machine, q, barrier)
    if noisy:
        meas_now = (tuple(q[i] + x["noise_q"][i] for i in range(3)), tuple(qd[i] + x["noise_qd"][i] for i in range(3)))
    else:
        meas_now = (q, qd)
    q_m, qd_m = meas_prev if controller.delay else meas_now
    pt_m = pt if (q_m is q) else _point(machine, q_m, barrier)

    soil_terms = _soil_at(env, pt, qd, state.cut, barrier)
    f_tip = soil_terms[0]  # what a force sensor at the edge reads
    load = tuple(-(pt_m.jx[i] * f_tip[0] + pt_m.jz[i] * f_tip[1]) for i in range(3))
    e_m = tuple(x["q_d"][i] - q_m[i] for i in range(3))
    ed_m = tuple(x["qd_d"][i] - qd_m[i] for i in range(3))
    tau = control_torque_scalar(nominal, controller.gains, pt_m.geo, qd_m, e_m, ed_m, x["qdd_d"], x["ff"], load, x["load_d"])
    cmd = tuple(tau[i] / pt_m.levers[i] for i in range(3))  # Gamma^-1 tau (Gamma is diagonal)
    forces = tuple(jnp.clip(cmd[i], -pull[i], push[i]) for i in range(3))
    saturated = tuple(forces[i] != cmd[i] for i in range(3))

    new = integrate(state, pt, soil_terms, forces)
    ok = alive
    for i in range(3):
        ok = ok & jnp.isfinite(new.q[i]) & jnp.isfinite(new.qd[i]) & (new.q[i] >= lo[i]) & (new.q[i] <= hi[i])
    ok = runtime_identity(barrier, ok)  # read by every carry element: evaluated once
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, state)

    # the diverging step and a frozen run do not count (the averages divide by
    # the steps before divergence); jnp.where, not a 0/1 weight, so that a NaN
    # there cannot leak into the figures of merit
    keep = lambda new_value, old_value: jnp.where(ok, new_value, old_value)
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
        rec = (q, qd, tip, pt.lengths, forces, cmd, f_tip, fill, saturated, state.cut)
    return new, meas_now, acc, rec


def _summary(env, t0, period, n: int, final: PlantState, acc) -> SimSummary:
    """The figures of merit from the accumulators (one sample)."""
    st = jnp.stack
    dtype = jnp.result_type(final.cut)
    steps_done = jnp.minimum(acc["diverged_at"], n).astype(dtype)
    mse_joint = st(acc["sum_e2"]) / jnp.maximum(steps_done, 1.0)
    mse = jnp.mean(mse_joint)
    diverged = acc["diverged_at"] < n
    fill_end = jnp.zeros((), dtype) if env is None else soil_lib.bucket_fill(env.soil, final.cut, env.contact)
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
    )


@functools.partial(jax.jit, static_argnames=("substeps", "record", "checkpoint", "unroll", "chunk", "pack"))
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
    chunk: int | None = None,
    pack: bool = True,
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
        chunk: steps per inner scan (static). ``None`` picks the most that keep
            XLA:CPU's loop body on its sequential executor (see
            :func:`_scan_in_chunks`; 4 for the paper's dig in float64), 1 is a
            plain scan. Pass 1 under ``vmap``: batched, the chunks no longer fit,
            and they only add compile time.
        pack: the single-trajectory program (static). The loops get the
            machine, controller and soil as a few short vectors
            (:mod:`exdyn_jax._packed`), so that reverse mode accumulates their
            cotangents as vectors (a faster gradient), and the plant solves
            for its accelerations by the adjugate
            (:func:`~exdyn_jax.dynamics.adjugate_solve_scalar`, faster for one
            trajectory). Pass False under ``vmap``: batched, the vectors no
            longer fit and the Cholesky solve is the faster one. The two agree
            to rounding (figures: docs/benchmarks.md, "Layout choices of the
            single dig").

    Returns:
        :class:`SimResult`. For many runs at once see :func:`simulate_batch`.
    """
    ref = reference
    dtype = jnp.result_type(ref.q)
    env = None if soil is None else Environment(soil, contact)
    nominal = nominal_machine(machine, controller.mass_offset)
    n = ref.q.shape[0]
    period = ref.t[1] - ref.t[0]
    h = period / substeps
    noisy = key is not None
    torque_space = controller.gains.space != "acceleration"

    q_init = ref.q[0] if q0 is None else jnp.asarray(q0, dtype)
    qd_init = ref.qd[0] if qd0 is None else jnp.asarray(qd0, dtype)
    state0 = _as_tuple_state(q_init, qd_init, cut0)
    bounds = _loop_constants(machine, dtype, divergence_tolerance)
    acc0 = _initial_acc(dtype, n)

    # Per-step inputs packed into one (N, K) array: one slice a step instead of ~20.
    ref_columns = _reference_columns(ref)
    xs = (jnp.arange(n, dtype=jnp.int32), jnp.concatenate([ref_columns, _load_columns(machine, soil, contact, controller, ref, nominal_soil, key)], axis=1))
    n_ref = ref_columns.shape[1]

    # The loops' constants as a few vectors: one cotangent accumulator each in
    # reverse mode instead of one per scalar (see exdyn_jax._packed).
    consts = (machine, nominal, env, controller, bounds, h)
    vectors, others, layout = _packed.pack(consts) if pack else ({}, consts, None)
    plant_consts = (vectors, others, layout, _pick_plant) if pack else None  # what rk4_step's stages unpack

    # The carry is packed into three flat arrays: XLA:CPU emits one fusion per
    # carry element, so a tuple of ~40 scalars costs ~40 kernel launches a step.
    def step(carry, inputs):
        k, row = inputs
        m_s, nominal_s, env_s, controller_s, bounds_s, h_s = _packed.unpack(vectors, others, layout) if pack else others

        def integrate(state, pt, soil_terms, forces):
            return _integrate_period(m_s, env_s, state, forces, h_s, substeps, packed=plant_consts)

        x = _split_inputs(k, row[:n_ref], row[n_ref:], torque_space=torque_space, noisy=noisy)
        state, meas_prev, acc = _unpack_carry(carry)
        new, meas_now, acc, sig = _control_step(
            m_s, nominal_s, env_s, controller_s, period, bounds_s, x, state, meas_prev, acc,
            n=n, noisy=noisy, record=record, integrate=integrate,
        )
        rec = None
        if record:
            st = jnp.stack
            q, qd, tip, L, F, cmd, f_tip, fill, sat, cut = sig
            rec = (st(q), st(qd), st(tip), st(L), st(F), st(cmd), st(f_tip), fill, st(sat), cut)
        return _pack_carry(new, meas_now, acc), rec

    if checkpoint:
        # the step runs inside a scan, which already keeps the recomputation
        # apart, and the CSE barriers only slowed the gradient down
        step = jax.checkpoint(step, prevent_cse=False)
    packed0 = _pack_carry(state0, (state0.q, state0.qd), acc0)
    packed0 = _follow(packed0, packed0[0][0])  # see _follow: saves re-tracing under vmap and jvp
    varying = _varying_axes((machine, soil, contact, controller, reference, nominal_soil, q0, qd0, cut0, key))
    if varying:  # vmapped inside shard_map: the carry varies over the same mesh axes as the inputs
        packed0 = _as_varying(packed0, varying)
    packed, rec = _scan_in_chunks(step, packed0, xs, _chunk_rows(xs[1]) if chunk is None else int(chunk), unroll=unroll)
    final, _, acc = _unpack_carry(packed)
    summary = _summary(env, ref.t[0], period, n, final, acc)
    if not record:
        return SimResult._make([None] * (len(SimResult._fields) - 2) + [summary, None])
    q, qd, tip, L, F, cmd, f_tip, fill, sat, cut = rec
    return SimResult(ref.t, q, qd, ref.q, ref.qd, tip, ref.cartesian[:, :2], L, F, cmd, f_tip, fill, sat, summary, cut)


# ----------------------------------------------------------------------------- batches


def _derivative_at(machine: Machine, pt: _Point, qd, soil_terms, ram_forces) -> PlantState:
    """:func:`plant_derivative` from the kinematics and soil terms already evaluated."""
    f_tip, cut_rate, payload = soil_terms
    tau = tuple(pt.levers[i] * ram_forces[i] for i in range(3))
    qdd = forward_dynamics_scalar(machine, pt.geo, qd, tau, f_tip=f_tip, payload_mass=payload)
    return PlantState(qd, qdd, cut_rate)


def _rk4_unrolled(machine, env, state: PlantState, ram_forces, dt, *, first=None, barrier=None) -> PlantState:
    """:func:`rk4_step` with the four stages written out, on tuples of scalars.

    The same arithmetic as the scanned stages (same coefficients, same order of
    the sums), so the two agree to rounding. ``first``: ``(pt, soil_terms)`` at
    ``state`` when the caller has them (the controller does), reused by the first
    stage. ``barrier``: see :func:`_point`.
    """
    dtype = jnp.result_type(state.cut)
    offsets = [jnp.asarray(c, dtype) * dt for c in (0.5, 0.5, 1.0)]
    weights = [jnp.asarray(c, dtype) * (dt / 6) for c in (1.0, 2.0, 2.0, 1.0)]
    x0 = (*state.q, *state.qd, state.cut)
    trial, total = x0, x0
    for i in range(4):
        q, qd, cut = trial[:3], trial[3:6], trial[6]
        if i == 0 and first is not None:
            pt, soil_terms = first
        else:
            pt = _point(machine, q, barrier)
            soil_terms = _soil_at(env, pt, qd, cut, barrier)
        d = _derivative_at(machine, pt, qd, soil_terms, ram_forces)
        k = (*d.q, *d.qd, d.cut)
        if i < 3:
            trial = tuple(x0[j] + offsets[i] * k[j] for j in range(7))
        total = tuple(total[j] + weights[i] * k[j] for j in range(7))
    return PlantState(total[:3], total[3:6], total[6])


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
    substeps: int = 1,
    divergence_tolerance=0.1,
    fusion_barrier: bool = True,
) -> SimSummary:
    """Closed-loop digs of a batch of samples; summaries only.

    The same runs as ``jax.vmap(simulate, in_axes=...)(...).summary`` with
    ``record=False``, equal to rounding, laid out for XLA:CPU: the state and the
    figures of merit are carried as tuples of ``(B,)`` arrays, the four RK4
    stages are written out and the first reuses the controller's kinematics and
    soil force at the measured state, and with ``fusion_barrier`` the chain
    geometry, the soil terms and the divergence test of every stage pass through
    a run-time identity (:func:`exdyn_jax._trig.runtime_identity`), so that
    XLA:CPU evaluates them once instead of inside every fusion that reads them.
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
        substeps, divergence_tolerance: as for :func:`simulate`.
        fusion_barrier: static. The barriers cost a few microseconds each per
            control step, whatever the batch size, and save far more from a few
            hundred samples up (about 2x at B = 2048, see
            ``benchmarks/bench_batch_step.py``); off for a handful of samples.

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
        machine, soil, contact, controller, reference, nominal_soil, q0, qd0, cut0, key, divergence_tolerance,
        axes_spec=spec, batch=batch, substeps=substeps, fusion_barrier=fusion_barrier,
    )


@functools.partial(jax.jit, static_argnames=("axes_spec", "batch", "substeps", "fusion_barrier"))
def _simulate_batch(machine, soil, contact, controller, reference, nominal_soil, q0, qd0, cut0, key, divergence_tolerance,
                    *, axes_spec, batch: int, substeps: int, fusion_barrier: bool):
    m_ax, s_ax, c_ax, k_ax, r_ax = (jax.tree_util.tree_unflatten(tree, leaves) for tree, leaves in axes_spec)
    ref = reference
    planned = isinstance(ref, PathReference)
    if planned:
        return _simulate_planned_batch(machine, soil, contact, controller, ref, nominal_soil, q0, qd0, cut0, key,
                                       divergence_tolerance, axes=(m_ax, s_ax, c_ax, k_ax, r_ax), batch=batch,
                                       substeps=substeps, fusion_barrier=fusion_barrier)
    dtype = jnp.result_type(ref.q)
    n = ref.q.shape[-2]
    noisy = key is not None
    torque_space = controller.gains.space != "acceleration"
    ref_batched = _batched(r_ax)
    keys = jax.random.split(key, batch) if noisy else None
    # the soil/controller columns are per sample if anything they depend on is
    load_batched = noisy or any(_batched(a) for a in (m_ax, c_ax, k_ax, r_ax)) or (nominal_soil is None and _batched(s_ax))

    # per-step inputs, time first: the reference's (N, 11) or (N, 11, B); the others (N, K) or (N, K, B)
    ref_columns = jax.vmap(_reference_columns, in_axes=(r_ax,), out_axes=2)(ref) if ref_batched else _reference_columns(ref)
    if load_batched:
        load_columns = jax.vmap(
            lambda m, s, c, k, r, key_: _load_columns(m, s, c, k, r, nominal_soil, key_),
            in_axes=(m_ax, s_ax, c_ax, k_ax, r_ax, 0 if noisy else None), out_axes=2,
        )(machine, soil, contact, controller, ref, keys)
    else:
        load_columns = _load_columns(machine, soil, contact, controller, ref, nominal_soil, None)
    periods = jax.vmap(lambda r: r.t[1] - r.t[0], in_axes=(r_ax,))(ref) if ref_batched else ref.t[1] - ref.t[0]

    def start(r):
        q_init = r.q[0] if q0 is None else jnp.asarray(q0, dtype)
        qd_init = r.qd[0] if qd0 is None else jnp.asarray(qd0, dtype)
        state0 = _as_tuple_state(q_init, qd_init, cut0)
        meas0 = (state0.q, state0.qd) if controller.delay else None
        return state0, meas0, _initial_acc(dtype, n)

    carry0 = jax.vmap(start, in_axes=(r_ax,), axis_size=batch)(ref)
    varying = _varying_axes((machine, soil, contact, controller, reference, keys))
    if varying:  # inside shard_map the carry varies over the same mesh axes as the inputs
        carry0 = _as_varying(carry0, varying)

    def one(m, s, c, k, period, ref_row, load_row, step_index, barrier, carry):
        """One control period of one sample (vmapped over the batch)."""
        state, meas_prev, acc = carry
        env = None if s is None else Environment(s, c)
        x = _split_inputs(step_index, ref_row, load_row, torque_space=torque_space, noisy=noisy)
        return _batch_period(m, env, k, period, x, state, meas_prev, acc, substeps=substeps, n=n, noisy=noisy,
                             bounds=_loop_constants(m, dtype, divergence_tolerance), delay=controller.delay,
                             barrier=barrier)

    step_one = jax.vmap(
        one, in_axes=(m_ax, s_ax, c_ax, k_ax, 0 if ref_batched else None, 1 if ref_batched else None,
                      1 if load_batched else None, None, None, 0),
    )

    def body(carry, inputs):
        step_index, ref_row, load_row = inputs
        # unbatched and known only at run time (the step index is never negative),
        # so the identity conds stay conds under vmap
        barrier = (step_index >= 0) if fusion_barrier else None
        return step_one(machine, soil, contact, controller, periods, ref_row, load_row, step_index, barrier, carry), None

    xs = (jnp.arange(n, dtype=jnp.int32), ref_columns, load_columns)
    (final, _, acc), _ = jax.lax.scan(body, carry0, xs)

    def summarize(s, c, r, fin, a):
        env = None if s is None else Environment(s, c)
        return _summary(env, r.t[0], r.t[1] - r.t[0], n, fin, a)

    return jax.vmap(summarize, in_axes=(s_ax, c_ax, r_ax, 0, 0))(soil, contact, ref, final, acc)


def _batch_period(m, env, k, period, x, state, meas_prev, acc, *, substeps: int, n: int, noisy: bool, bounds, delay,
                  barrier):
    """One control period of one sample of a batch from its per-step inputs
    ``x`` (as :func:`_split_inputs` gives them), ``substeps`` unrolled RK4 steps
    (the first reusing the controller's kinematics and soil terms): ``(state,
    measurement carried for the delay or None, figure-of-merit accumulators)``."""
    h = period / substeps

    def integrate(st, pt, soil_terms, forces):
        for i in range(substeps):  # static, small
            st = _rk4_unrolled(m, env, st, forces, h, first=(pt, soil_terms) if i == 0 else None, barrier=barrier)
        return st

    new, meas_now, acc, _ = _control_step(m, nominal_machine(m, k.mass_offset), env, k, period, bounds, x, state,
                                          meas_prev, acc, n=n, noisy=noisy, record=False, integrate=integrate,
                                          barrier=barrier)
    return new, (meas_now if delay else None), acc


def _planned_inputs(machine, soil, contact, controller: Controller, path, t, period, plan_carry, nominal_soil, *,
                    torque_space: bool, barrier=None):
    """One sample's per-step inputs from its path at instant ``t`` (what
    :func:`_reference_columns` and :func:`_load_columns` store for a sampled
    reference) and the planned-path carry: ``(x, plan_carry)``.

    ``plan_carry`` = ``(rate_sum, outside)``: the sum of the desired cut-length
    rates before this instant (the desired cut length is it times the period,
    as :func:`desired_load` integrates it) and whether the reference has left
    its limits so far."""
    rate_sum, outside = plan_carry
    p, pd, q_d, qd_d, qdd_d, c3 = runtime_identity(barrier, tuple(reference_at(machine, path, t, barrier)))
    nominal = nominal_machine(machine, controller.mass_offset)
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
    r = lambda a: (a[0], a[1], a[2])
    x = dict(q_d=r(q_d), qd_d=r(qd_d), qdd_d=r(qdd_d), tip_d=(p[0], p[1]), load_d=r(load), ff=r(ff))
    # materialised once: every stage of the step reads them
    x, rate_sum, outside = runtime_identity(barrier, (x, rate_sum, outside))
    return x, (rate_sum, outside)


def _simulate_planned_batch(machine, soil, contact, controller, ref: PathReference, nominal_soil, q0, qd0, cut0, key,
                            divergence_tolerance, *, axes, batch: int, substeps: int, fusion_barrier: bool):
    """:func:`_simulate_batch` for a :class:`PathReference`: the reference and the
    desired load are evaluated inside the time loop from each sample's path, so
    a batch of dig plans reads no per-step table (only the sensor noise, if
    any, is precomputed)."""
    m_ax, s_ax, c_ax, k_ax, r_ax = axes
    path_ax = r_ax.path
    dtype = jnp.result_type(ref.path.coeffs)
    n = ref.t.shape[0]
    noisy = key is not None
    torque_space = controller.gains.space != "acceleration"
    period = ref.t[1] - ref.t[0]
    keys = jax.random.split(key, batch) if noisy else None
    noise = None
    if noisy:  # (N, 6, B): the sensor noise of q and qd, as a sampled reference's columns hold it
        noise = jax.vmap(lambda k_, c: _noise_columns(k_, c, n, dtype), in_axes=(0, k_ax), out_axes=2)(keys, controller)

    def start(m, r_path):
        first = reference_at(m, r_path, ref.t[0])
        q_r, qd_r = first.q, first.qd
        q_init = q_r if q0 is None else jnp.asarray(q0, dtype)
        qd_init = qd_r if qd0 is None else jnp.asarray(qd0, dtype)
        state0 = _as_tuple_state(q_init, qd_init, cut0)
        meas0 = (state0.q, state0.qd) if controller.delay else None
        plan0 = (jnp.zeros((), dtype), jnp.zeros((), bool))
        return state0, meas0, _initial_acc(dtype, n), plan0

    carry0 = jax.vmap(start, in_axes=(m_ax, path_ax), axis_size=batch)(machine, ref.path)
    varying = _varying_axes((machine, soil, contact, controller, ref, keys))
    if varying:  # inside shard_map the carry varies over the same mesh axes as the inputs
        carry0 = _as_varying(carry0, varying)

    def one(m, s, c, k, path, t, noise_row, step_index, barrier, carry):
        """One control period of one sample (vmapped over the batch)."""
        state, meas_prev, acc, plan = carry
        env = None if s is None else Environment(s, c)
        x, plan = _planned_inputs(m, s, c, k, path, t, period, plan, nominal_soil, torque_space=torque_space,
                                  barrier=barrier)
        x["k"] = step_index
        if noisy:
            x["noise_q"], x["noise_qd"] = tuple(noise_row[i] for i in range(3)), tuple(noise_row[i] for i in range(3, 6))
        new, meas, acc = _batch_period(m, env, k, period, x, state, meas_prev, acc, substeps=substeps, n=n, noisy=noisy,
                                       bounds=_loop_constants(m, dtype, divergence_tolerance), delay=controller.delay,
                                       barrier=barrier)
        return new, meas, acc, plan

    step_one = jax.vmap(one, in_axes=(m_ax, s_ax, c_ax, k_ax, path_ax, None, 1 if noisy else None, None, None, 0))

    def body(carry, inputs):
        step_index, t, noise_row = inputs
        # unbatched and known only at run time (the step index is never negative),
        # so the identity conds stay conds under vmap
        barrier = (step_index >= 0) if fusion_barrier else None
        return step_one(machine, soil, contact, controller, ref.path, t, noise_row, step_index, barrier, carry), None

    xs = (jnp.arange(n, dtype=jnp.int32), ref.t, noise)
    (final, _, acc, (_, outside)), _ = jax.lax.scan(body, carry0, xs)

    def summarize(s, c, fin, a):
        env = None if s is None else Environment(s, c)
        return _summary(env, ref.t[0], period, n, fin, a)

    summary = jax.vmap(summarize, in_axes=(s_ax, c_ax, 0, 0))(soil, contact, final, acc)
    return summary._replace(reference_outside=outside)
