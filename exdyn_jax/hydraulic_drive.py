"""The hydraulic drive's equations, as small pure functions (``docs/hydraulics.md``).

Each ram is a double-acting cylinder fed by a critically centred proportional
valve from a pump at ``p_s``, with port reliefs, make-up valves, piston
leakage and end-stop cushions. Its state is the head and rod pressures (Pa)
and the spool position (dimensionless, -1 .. 1); its force on the linkage is
``F = p_h A_h - p_r A_r + F_stop``. The functions work elementwise, on the
scalars of the simulator or on ``(3,)`` arrays of the three rams alike.

This module holds the equations only; :mod:`exdyn_jax.plant` calls
:func:`drive_derivative` when the plant state carries a :class:`DriveState`,
and :mod:`exdyn_jax.hydraulics` is the public face (the rest state and the
open-loop rollout).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from exdyn_jax.machine import Machine

__all__ = [
    "DriveState",
    "RamParameters",
    "chamber_volumes",
    "drive_derivative",
    "end_stop_force",
    "makeup_flow",
    "orifice",
    "pressure_rates",
    "ram_force",
    "ram_parameters",
    "ramp",
    "relief_flow",
    "spool_rate",
    "valve_flows",
]


class DriveState(NamedTuple):
    """State of the three rams' drive: head pressures ``p_head`` and rod
    pressures ``p_rod`` (Pa, absolute) and spool positions ``spool``
    (dimensionless, positive extends). 3-tuples of scalars inside the
    simulator, ``(3,)`` or ``(N, 3)`` arrays outside it."""

    p_head: Any
    p_rod: Any
    spool: Any


class RamParameters(NamedTuple):
    """One ram's drive constants (or, unindexed, ``(3,)`` arrays of all three), SI.

    ``area_head``, ``area_rod`` m^2; ``length_min``, ``length_max`` m;
    pressures Pa; ``valve_gain`` ``K_v = Q_rated / sqrt(dp_rated)`` m^3/(s Pa^0.5);
    ``relief_gain`` ``K_rel = Q_rated / dp_relief`` and ``makeup_gain``
    ``K_mu = Q_rated / dp_makeup`` m^3/(s Pa); the rest as in
    :class:`~exdyn_jax.machine.Hydraulics`.
    """

    area_head: Any
    area_rod: Any
    length_min: Any
    length_max: Any
    supply_pressure: Any
    tank_pressure: Any
    relief_pressure: Any
    bulk_modulus: Any
    valve_gain: Any
    laminar_drop: Any
    relief_gain: Any
    makeup_gain: Any
    ramp_smoothing: Any
    spool_time_constant: Any
    dead_volume_head: Any
    dead_volume_rod: Any
    leakage: Any
    end_stop_stiffness: Any
    end_stop_damping: Any
    end_stop_smoothing: Any


def ram_parameters(machine: Machine, i: int | None = None) -> RamParameters:
    """The drive constants of ram ``i`` (0 boom, 1 arm, 2 bucket) as scalars, or
    of all three as ``(3,)`` arrays (``i=None``), from ``machine.rams`` and
    ``machine.hydraulics``."""
    r, h = machine.rams, machine.hydraulics

    def pick(x):  # a per-ram (3,) field (a batch's leading axes kept)
        return x if i is None else jnp.asarray(x)[..., i]

    count, bore, rod = pick(r.count), pick(r.bore), pick(r.rod)
    q_rated = pick(h.valve_rated_flow)
    return RamParameters(
        area_head=count * (math.pi / 4.0) * bore**2,
        area_rod=count * (math.pi / 4.0) * (bore**2 - rod**2),
        length_min=pick(r.length_min),
        length_max=pick(r.length_max),
        supply_pressure=h.supply_pressure,
        tank_pressure=h.tank_pressure,
        relief_pressure=r.relief_pressure,
        bulk_modulus=h.bulk_modulus,
        valve_gain=q_rated / jnp.sqrt(h.valve_rated_drop),
        laminar_drop=h.laminar_drop,
        relief_gain=q_rated / h.relief_overpressure,
        makeup_gain=q_rated / h.makeup_underpressure,
        ramp_smoothing=h.ramp_smoothing,
        spool_time_constant=pick(h.spool_time_constant),
        dead_volume_head=pick(h.dead_volume_head),
        dead_volume_rod=pick(h.dead_volume_rod),
        leakage=pick(h.leakage),
        end_stop_stiffness=pick(h.end_stop_stiffness),
        end_stop_damping=pick(h.end_stop_damping),
        end_stop_smoothing=h.end_stop_smoothing,
    )


def orifice(dp, laminar_drop):
    """The regularised orifice law ``f(dp) = dp / (dp^2 + dp_lam^2)^(1/4)``, Pa^0.5.

    ``sign(dp) sqrt|dp|`` (turbulent) for ``|dp| >> dp_lam``, ``dp / sqrt(dp_lam)``
    (laminar) near zero; smooth everywhere."""
    return dp / jnp.sqrt(jnp.sqrt(dp * dp + laminar_drop * laminar_drop))


def ramp(x, width):
    """The once differentiable ramp ``s_d``: 0 for ``x <= 0``, ``x^2 / (2 d)``
    for ``0 < x < d``, ``x - d / 2`` beyond (units of ``x``).

    Written without branches, so that both it and its derivative are exactly
    zero below the threshold (the rest state is an exact equilibrium)."""
    c = jnp.clip(x, 0.0, width)
    return c * c / (2.0 * width) + jnp.maximum(x - width, 0.0)


def valve_flows(spool, p_head, p_rod, p: RamParameters):
    """Flows into the head and rod chambers through the valve, ``(Q_h, Q_r)`` m^3/s.

    ``Q_h = K_v (u+ f(p_s - p_h) - u- f(p_h - p_t))``,
    ``Q_r = K_v (u- f(p_s - p_r) - u+ f(p_r - p_t))`` with ``u+ = max(u, 0)``,
    ``u- = max(-u, 0)``: positive spool opening extends the ram."""
    up, um = jnp.maximum(spool, 0.0), jnp.maximum(-spool, 0.0)
    ps, pt, lam = p.supply_pressure, p.tank_pressure, p.laminar_drop
    q_h = p.valve_gain * (up * orifice(ps - p_head, lam) - um * orifice(p_head - pt, lam))
    q_r = p.valve_gain * (um * orifice(ps - p_rod, lam) - up * orifice(p_rod - pt, lam))
    return q_h, q_r


def relief_flow(pressure, p: RamParameters):
    """Flow out of a chamber through its port relief, ``K_rel s_ds(p - p_relief)``, m^3/s."""
    return p.relief_gain * ramp(pressure - p.relief_pressure, p.ramp_smoothing)


def makeup_flow(pressure, p: RamParameters):
    """Flow into a chamber through its make-up valve, ``K_mu s_ds(p_t - p)``, m^3/s."""
    return p.makeup_gain * ramp(p.tank_pressure - pressure, p.ramp_smoothing)


def chamber_volumes(length, p: RamParameters):
    """``(V_h, V_r)``, m^3: ``V_h0 + A_h (L - L_min)`` and ``V_r0 + A_r (L_max - L)``
    for the pin-to-pin ram length ``L`` (m)."""
    return (p.dead_volume_head + p.area_head * (length - p.length_min),
            p.dead_volume_rod + p.area_rod * (p.length_max - length))


def end_stop_force(length, rate, p: RamParameters):
    """The stroke-end cushions' force on the ram (N, positive extends) at length
    ``L`` (m) and rate ``Ldot`` (m/s): with ``e_lo = s_de(L_min - L)`` and
    ``e_hi = s_de(L - L_max)``,
    ``k_e (e_lo - e_hi) - c_e Ldot (e_lo + e_hi) / (e_lo + e_hi + d_e)``;
    exactly zero inside the stroke."""
    d = p.end_stop_smoothing
    e_lo, e_hi = ramp(p.length_min - length, d), ramp(length - p.length_max, d)
    e = e_lo + e_hi
    return p.end_stop_stiffness * (e_lo - e_hi) - p.end_stop_damping * rate * e / (e + d)


def ram_force(p_head, p_rod, f_stop, p: RamParameters):
    """Force of the ram on the linkage, ``p_h A_h - p_r A_r + F_stop``, N (positive extends)."""
    return p_head * p.area_head - p_rod * p.area_rod + f_stop


def pressure_rates(length, rate, p_head, p_rod, spool, p: RamParameters):
    """``(dp_h/dt, dp_r/dt)``, Pa/s: the chambers' flow balances through the
    bulk modulus,

        dp_h/dt = beta / V_h (Q_h - A_h Ldot - Q_leak - Q_relief(p_h) + Q_makeup(p_h))
        dp_r/dt = beta / V_r (Q_r + A_r Ldot + Q_leak - Q_relief(p_r) + Q_makeup(p_r))

    with ``Q_leak = C_leak (p_h - p_r)``."""
    v_h, v_r = chamber_volumes(length, p)
    q_h, q_r = valve_flows(spool, p_head, p_rod, p)
    leak = p.leakage * (p_head - p_rod)
    net_h = q_h - p.area_head * rate - leak - relief_flow(p_head, p) + makeup_flow(p_head, p)
    net_r = q_r + p.area_rod * rate + leak - relief_flow(p_rod, p) + makeup_flow(p_rod, p)
    return p.bulk_modulus / v_h * net_h, p.bulk_modulus / v_r * net_r


def spool_rate(spool, command, p: RamParameters):
    """``du/dt = (clip(u_cmd, -1, 1) - u) / tau_v``, 1/s."""
    return (jnp.clip(command, -1.0, 1.0) - spool) / p.spool_time_constant


def drive_derivative(machine: Machine, lengths, rates, drive: DriveState, commands):
    """The three rams' forces and the drive's time derivative.

    Args:
        machine: the machine (``rams`` and ``hydraulics``).
        lengths, rates: ram lengths ``L`` (m) and rates ``Ldot`` (m/s), 3-tuples.
        drive: the :class:`DriveState` (entries 3-tuples of scalars).
        commands: spool commands ``u_cmd`` (3-tuple, dimensionless).

    Returns:
        ``(forces, DriveState)``: the ram forces (3-tuple, N) and the rates
        ``(dp_h/dt, dp_r/dt, du/dt)`` (3-tuples, Pa/s and 1/s).
    """
    forces, dp_h, dp_r, du = [], [], [], []
    for i in range(3):
        p = ram_parameters(machine, i)
        L, Ld = lengths[i], rates[i]
        ph, pr, u = drive.p_head[i], drive.p_rod[i], drive.spool[i]
        forces.append(ram_force(ph, pr, end_stop_force(L, Ld, p), p))
        rh, rr = pressure_rates(L, Ld, ph, pr, u, p)
        dp_h.append(rh)
        dp_r.append(rr)
        du.append(spool_rate(u, commands[i], p))
    return tuple(forces), DriveState(tuple(dp_h), tuple(dp_r), tuple(du))
