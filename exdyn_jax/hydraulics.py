"""The hydraulic drive of the rams: parameters, rest state and open-loop rollout.

The paper's digging model takes the ram forces as inputs. Here each ram is a
double-acting cylinder behind a proportional valve, and its force comes from
the two chamber pressures (``docs/hydraulics.md``, the reference configuration):

    F = p_h A_h - p_r A_r + F_stop
    dp_h/dt = beta / V_h (Q_h - A_h Ldot - Q_leak - Q_relief(p_h) + Q_makeup(p_h))
    dp_r/dt = beta / V_r (Q_r + A_r Ldot + Q_leak - Q_relief(p_r) + Q_makeup(p_r))
    du/dt   = (clip(u_cmd, -1, 1) - u) / tau_v

The drive's state is one more field of the plant state
(:class:`~exdyn_jax.plant.PlantState` ``drive``, a :class:`DriveState`), so the
one RK4 (:func:`~exdyn_jax.integrator.rk4`) integrates it as it integrates the
links. The parameters are ``machine.hydraulics`` (:class:`Hydraulics`); the
equations' pieces are small pure functions, re-exported here from
:mod:`exdyn_jax.hydraulic_drive`.

Entry points: :func:`rest_state` (a pose held still with the valves closed)
and :func:`hydraulic_rollout` (the open loop driven by sampled spool commands).
Both follow ``machine.hydraulics.flow_sharing`` (off in the reference
configuration): with it, the pump's limited flow is shared by the valves, and
:func:`supply_flows` and :func:`drive_power` give the pump's delivery and the
drive's power balance at any state.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from exdyn_jax.closed_loop import fusion_barrier
from exdyn_jax.dynamics import gravity_torques
from exdyn_jax.hydraulic_drive import (
    FLOW_SHARING_WIDTH,
    DriveState,
    LandFlows,
    PowerTerms,
    RamParameters,
    chamber_volumes,
    drive_derivative,
    drive_power,
    end_stop_force,
    land_flows,
    makeup_flow,
    orifice,
    pressure_rates,
    ram_force,
    ram_parameters,
    ramp,
    relief_flow,
    sharing_factor,
    spool_rate,
    spool_zero_crossings,
    supply_demand,
    supply_flows,
    supply_share,
    valve_flows,
)
from exdyn_jax.integrator import rk4, step_lengths
from exdyn_jax.machine import Hydraulics, Machine, koivo1996_hydraulics
from exdyn_jax.plant import Plant, PlantState
from exdyn_jax.rams import ram_lengths, ram_lever_arms, ram_velocities
from exdyn_jax.sim_options import SimOptions

__all__ = [
    "FLOW_SHARING_WIDTH",
    "SUBSTEPS",
    "drive_substeps",
    "DriveState",
    "HydraulicTrajectory",
    "Hydraulics",
    "LandFlows",
    "PowerTerms",
    "RamParameters",
    "chamber_volumes",
    "drive_derivative",
    "drive_power",
    "end_stop_force",
    "holding_forces",
    "hydraulic_rollout",
    "hydraulic_stiffness",
    "koivo1996_hydraulics",
    "land_flows",
    "makeup_flow",
    "orifice",
    "pressure_rates",
    "ram_force",
    "ram_parameters",
    "ramp",
    "relief_flow",
    "rest_state",
    "flowing_state",
    "sharing_factor",
    "spool_rate",
    "spool_zero_crossings",
    "supply_demand",
    "supply_flows",
    "supply_share",
    "valve_flows",
]

#: RK4 steps per 1 ms sample or control period on the drive by default (62.5 us,
#: and a step end at each spool reversal, ``SimOptions.spool_crossings``): the
#: step at which the paper's dig on the drive is converged, a stalled bucket's
#: soil mode included (``docs/hydraulics.md``, "Integration").
SUBSTEPS = 16


def drive_substeps(period: float) -> int:
    """RK4 steps per control period of ``period`` s that keep the drive's steps
    at ``1 ms / SUBSTEPS`` or shorter."""
    return max(1, math.ceil(float(period) * 1e3 * SUBSTEPS * (1 - 1e-9)))


class HydraulicTrajectory(NamedTuple):
    """An open-loop run of the hydraulic plant, ``N + 1`` rows (the initial state first).

    Attributes:
        t: ``(N+1,)`` s; q ``(N+1, 3)`` rad; qd ``(N+1, 3)`` rad/s;
        p_head, p_rod: ``(N+1, 3)`` chamber pressures, Pa (absolute);
        spool: ``(N+1, 3)`` spool positions (dimensionless);
        cut: ``(N+1,)`` the cut length, m (zeros in free air).
    """

    t: Any
    q: Any
    qd: Any
    p_head: Any
    p_rod: Any
    spool: Any
    cut: Any


def holding_forces(machine: Machine, q, payload_mass=0.0):
    """Ram forces that hold pose ``q`` (3,) still against gravity, ``F_hold = Gamma^-1 G``, ``(3,)`` N
    (``payload_mass`` kg of soil in the bucket included)."""
    q = jnp.asarray(q)
    return gravity_torques(machine, q, payload_mass=payload_mass) / ram_lever_arms(machine, q)


def hydraulic_stiffness(machine: Machine, lengths):
    """Each sealed ram's stiffness ``k_h = beta (A_h^2 / V_h + A_r^2 / V_r)`` at ram
    lengths ``(3,)`` m, ``(3,)`` N/m."""
    p = ram_parameters(machine)
    v_h, v_r = chamber_volumes(jnp.asarray(lengths), p)
    return p.bulk_modulus * (p.area_head**2 / v_h + p.area_rod**2 / v_r)


def rest_state(machine: Machine, q0, payload_mass=0.0) -> PlantState:
    """The plant at rest at pose ``q0`` ``(3,)`` rad with the valves closed
    (holding ``payload_mass`` kg of soil in the bucket besides the links).

    ``qd = 0``, spools at 0, cut length 0, and the chamber pressures that give
    the holding force ``F_hold = Gamma^-1 G`` (:func:`holding_forces`) with the
    low-pressure chamber at tank pressure: ``p_r = p_t``,
    ``p_h = (F_hold + p_t A_r) / A_h`` if ``F_hold >= p_t (A_h - A_r)``, else
    ``p_h = p_t``, ``p_r = (p_t A_h - F_hold) / A_r``. Inside the strokes and
    with no leakage this is an exact equilibrium of the drive (every ramp is
    zero there); the caller keeps ``q0`` inside the strokes and the pressures
    below the relief setting.

    Returns:
        :class:`~exdyn_jax.plant.PlantState` of arrays: ``q``, ``qd`` ``(3,)``,
        ``cut`` scalar, ``drive`` a :class:`DriveState` of ``(3,)`` arrays.
    """
    q0 = jnp.asarray(q0)
    p = ram_parameters(machine)
    f_hold = holding_forces(machine, q0, payload_mass)
    pt = jnp.asarray(p.tank_pressure, q0.dtype)
    head_loaded = f_hold >= pt * (p.area_head - p.area_rod)
    p_head = jnp.where(head_loaded, (f_hold + pt * p.area_rod) / p.area_head, pt)
    p_rod = jnp.where(head_loaded, pt, (pt * p.area_head - f_hold) / p.area_rod)
    zero = jnp.zeros_like(q0)
    return PlantState(q0, zero, jnp.zeros((), q0.dtype), DriveState(p_head, p_rod, zero))


def flowing_state(machine: Machine, q, qd, forces, iterations: int = 8) -> DriveState:
    """The drive in steady flow: chamber pressures and spool openings ``(3,)``
    at which each ram moves at the speed that ``qd`` ``(3,)`` rad/s gives at
    pose ``q`` ``(3,)`` rad while it delivers ``forces`` ``(3,)`` N, with both
    chamber pressures constant (every flow balance of
    :func:`~exdyn_jax.hydraulic_drive.pressure_rates` zero, flow sharing as the
    machine has it).

    The start of a run that begins in motion (a step during a drag): starting
    there instead of at :func:`rest_state`, the valves already pass the flow
    that the motion needs. Found by damped Newton steps from the turbulent
    orifices' closed form (meter-in and meter-out drops in the ratio
    ``(A_h / A_r)^2``); where a ram hardly moves, the damping keeps its
    pressures near :func:`rest_state`'s. The caller keeps the forces within
    what the supply and relief pressures allow.
    """
    q = jnp.asarray(q)
    dtype = q.dtype
    p = ram_parameters(machine)
    lengths = ram_lengths(machine, q)
    speed = ram_velocities(machine, q, jnp.asarray(qd, dtype))
    forces = jnp.asarray(forces, dtype)
    a, b = p.area_head, p.area_rod
    ps, pt = p.supply_pressure, p.tank_pressure
    r2 = (a / b) ** 2
    extend = speed >= 0
    # meter-in to the head and out of the rod (extend), or the reverse
    p_rod = jnp.where(extend, (a * ps + a * r2 * pt - forces) / (a * r2 + b), (a * pt + a * r2 * ps - forces) / (a * r2 + b))
    p_rod = jnp.clip(p_rod, pt, ps)
    p_head = jnp.clip((forces + b * p_rod) / a, pt, ps)
    drop = jnp.where(extend, ps - p_head, p_head - pt)
    spool = a * speed / (p.valve_gain * orifice(jnp.maximum(drop, 0.1e6), p.laminar_drop))
    scale = jnp.asarray([1e7, 1e7, 1.0], dtype)  # Pa, Pa, spool: unknowns of order one

    def residual(x):
        x = x.reshape(3, 3) * scale[:, None]
        drive = DriveState(x[0], x[1], x[2])
        share = supply_share(machine, drive)
        rh, rr = pressure_rates(lengths, speed, x[0], x[1], x[2], p, share)
        v_h, v_r = chamber_volumes(lengths, p)
        # the flow balances (m^3/s, over 1e-3) and the force balance (N, over 1e5)
        return jnp.concatenate([rh * v_h / p.bulk_modulus / 1e-3, rr * v_r / p.bulk_modulus / 1e-3,
                                (ram_force(x[0], x[1], 0.0, p) - forces) / 1e5])

    x = (jnp.stack([p_head, p_rod, spool]) / scale[:, None]).reshape(-1)
    for _ in range(iterations):
        r = residual(x)
        jac = jax.jacfwd(residual)(x)
        normal = jac.T @ jac
        x = x - jnp.linalg.solve(normal + 1e-9 * jnp.trace(normal) * jnp.eye(9, dtype=dtype), jac.T @ r)
    x = x.reshape(3, 3) * scale[:, None]
    return DriveState(x[0], x[1], x[2])


def _three(x):
    return tuple(x[..., i] for i in range(3))


@functools.partial(jax.jit, static_argnames=("options",))
def hydraulic_rollout(machine: Machine, s0: PlantState, u_cmd, dt, soil=None, contact=None, *,
                      options: SimOptions = SimOptions.vmapped(substeps=SUBSTEPS)) -> HydraulicTrajectory:
    """Open-loop simulation of the hydraulic plant driven by sampled spool commands.

    The hydraulic sibling of :func:`exdyn_jax.simulation.rollout`: a scan over
    the one RK4 with the drive's state in the plant state.

    Args:
        machine: the machine (``machine.hydraulics`` the drive).
        s0: the initial :class:`~exdyn_jax.plant.PlantState` with a ``drive``
            (e.g. :func:`rest_state`): ``q``, ``qd`` ``(3,)``, ``cut`` scalar,
            ``drive`` a :class:`DriveState` of ``(3,)`` arrays.
        u_cmd: ``(N, 3)`` spool commands (dimensionless, clipped to -1 .. 1),
            each held for one ``dt`` (zero-order hold).
        dt: sample period, s; each takes ``options.substeps`` RK4 steps
            (default :data:`SUBSTEPS`, chosen for ``dt = 1 ms``: keep
            ``dt / substeps`` at 62.5 us or less), and with
            ``options.spool_crossings`` (the default) one more for each spool
            that reverses within the sample.
        soil, contact: a soil and its :class:`~exdyn_jax.soil.SoilContact`
            (both or neither; neither = free air), as for ``rollout``.
        options: static layout; ``substeps``, ``spool_crossings``, ``stages``,
            ``solve``, ``checkpoint`` and ``fusion_barriers`` apply.

    Returns:
        :class:`HydraulicTrajectory` with ``N + 1`` rows.
    """
    if s0.drive is None:
        raise ValueError("hydraulic_rollout: s0 has no drive state (start from rest_state(machine, q0))")
    plant = Plant(machine, soil, contact)
    q0 = jnp.asarray(s0.q)
    dtype = q0.dtype
    d = s0.drive
    state0 = PlantState(_three(q0), _three(jnp.asarray(s0.qd, dtype)), jnp.asarray(s0.cut, dtype),
                        DriveState(*(_three(jnp.asarray(x, dtype)) for x in (d.p_head, d.p_rod, d.spool))))
    u = jnp.asarray(u_cmd, dtype)
    if u.ndim != 2 or u.shape[1] != 3:
        raise ValueError(f"hydraulic_rollout: u_cmd must have shape (N, 3), got {u.shape}")
    substeps = options.substeps
    h = dt / substeps

    def period(state, xs):
        command, index = xs
        barrier = fusion_barrier(options, index)

        def sub_step(state, length):
            return rk4(plant, state, _three(command), length, stages=options.stages, solve=options.solve,
                       barrier=barrier, barrier_solve=options.fusion_barriers == "full"), None

        if options.spool_crossings:  # steps also end where a spool reverses (SimOptions.spool_crossings)
            lengths = step_lengths(dt, substeps, spool_zero_crossings(machine, state.drive.spool, _three(command), dt))
            new, _ = jax.lax.scan(sub_step, state, lengths)
        elif substeps == 1:
            new, _ = sub_step(state, h)
        else:  # a loop, not unrolled: one copy of the plant in the compiled program
            new, _ = jax.lax.scan(lambda x, _: sub_step(x, h), state, None, length=substeps)
        return new, new

    if options.checkpoint:
        period = jax.checkpoint(period)
    _, traj = jax.lax.scan(period, state0, (u, jnp.arange(u.shape[0])))
    traj = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), state0, traj)
    t = jnp.arange(u.shape[0] + 1, dtype=dtype) * dt

    def stack(x):
        return jnp.stack(x, axis=-1)

    return HydraulicTrajectory(t, stack(traj.q), stack(traj.qd), stack(traj.drive.p_head), stack(traj.drive.p_rod),
                               stack(traj.drive.spool), traj.cut)
