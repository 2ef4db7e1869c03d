"""The hydraulic drive's equations, as small pure functions (``docs/hydraulics.md``).

Each ram is a double-acting cylinder fed by a critically centred proportional
valve from a pump at ``p_s``, with port reliefs, make-up valves, piston
leakage and end-stop cushions. Its state is the head and rod pressures (Pa)
and the spool position (dimensionless, -1 .. 1); its force on the linkage is
``F = p_h A_h - p_r A_r + F_stop``. The functions work elementwise, on the
scalars of the simulator or on ``(3,)`` arrays of the three rams alike.

One extension sits on top of that reference configuration, off by default:
``Hydraulics.flow_sharing``, a pump of limited flow ``pump_flow`` feeding the
three valves through a flow-sharing valve block (every valve's meter-in flow
scaled by one common factor, :func:`sharing_factor`). :func:`supply_flows`
gives the pump's delivery and :func:`drive_power` the drive's power balance.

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
    "FLOW_SHARING_WIDTH",
    "DriveState",
    "LandFlows",
    "PowerTerms",
    "RamParameters",
    "chamber_volumes",
    "drive_derivative",
    "drive_power",
    "end_stop_force",
    "land_flows",
    "makeup_flow",
    "orifice",
    "pressure_rates",
    "ram_force",
    "ram_parameters",
    "ramp",
    "relief_flow",
    "sharing_factor",
    "spool_rate",
    "spool_zero_crossings",
    "supply_demand",
    "supply_flows",
    "supply_share",
    "valve_flows",
]

#: Width of the flow-sharing factor's smooth minimum, as a fraction of the pump
#: flow: the factor is exactly 1 while the valves ask for at most
#: ``(1 - FLOW_SHARING_WIDTH / 2)`` of ``pump_flow``, the pump delivers exactly
#: ``pump_flow`` once they ask for ``(1 + FLOW_SHARING_WIDTH / 2)`` of it or more,
#: and in between the delivery stays within ``FLOW_SHARING_WIDTH / 8`` of
#: ``pump_flow`` below ``min(demand, pump_flow)`` (:func:`sharing_factor`).
FLOW_SHARING_WIDTH = 0.05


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


class LandFlows(NamedTuple):
    """The flows through a valve's four metering lands, m^3/s (positive the way
    the spool meters them; negative where a chamber is above supply pressure,
    or below tank pressure, and the land passes flow backwards).

    ``supply_head`` supply to head (``u > 0``), ``head_tank`` head to tank
    (``u < 0``), ``supply_rod`` supply to rod (``u < 0``), ``rod_tank`` rod to
    tank (``u > 0``). The meter-in lands' flows carry the flow-sharing factor.
    """

    supply_head: Any
    head_tank: Any
    supply_rod: Any
    rod_tank: Any


def _openings(spool, share):
    """``(u+, u-)`` and the meter-in lands' openings ``(s u+, s u-)`` (``s = 1`` for ``share=None``)."""
    up, um = jnp.maximum(spool, 0.0), jnp.maximum(-spool, 0.0)
    if share is None:  # the reference configuration: an ideal supply
        return up, um, up, um
    return up, um, share * up, share * um


def valve_flows(spool, p_head, p_rod, p: RamParameters, share=None):
    """Flows into the head and rod chambers through the valve, ``(Q_h, Q_r)`` m^3/s.

    ``Q_h = K_v (u+ f(p_s - p_h) - u- f(p_h - p_t))``,
    ``Q_r = K_v (u- f(p_s - p_r) - u+ f(p_r - p_t))`` with ``u+ = max(u, 0)``,
    ``u- = max(-u, 0)``: positive spool opening extends the ram. With flow
    sharing, ``share`` is the common factor ``s`` (:func:`sharing_factor`) on
    the meter-in terms (``K_v s u+ f(p_s - p_h)``, ``K_v s u- f(p_s - p_r)``);
    ``None`` is the reference configuration's ideal supply."""
    up, um, in_h, in_r = _openings(spool, share)
    ps, pt, lam = p.supply_pressure, p.tank_pressure, p.laminar_drop
    q_h = p.valve_gain * (in_h * orifice(ps - p_head, lam) - um * orifice(p_head - pt, lam))
    q_r = p.valve_gain * (in_r * orifice(ps - p_rod, lam) - up * orifice(p_rod - pt, lam))
    return q_h, q_r


def land_flows(spool, p_head, p_rod, p: RamParameters, share=None) -> LandFlows:
    """The four lands' flows of :func:`valve_flows` one by one (:class:`LandFlows`,
    m^3/s): ``Q_h = supply_head - head_tank``, ``Q_r = supply_rod - rod_tank``."""
    up, um, in_h, in_r = _openings(spool, share)
    ps, pt, lam, k = p.supply_pressure, p.tank_pressure, p.laminar_drop, p.valve_gain
    return LandFlows(k * (in_h * orifice(ps - p_head, lam)), k * (um * orifice(p_head - pt, lam)),
                     k * (in_r * orifice(ps - p_rod, lam)), k * (up * orifice(p_rod - pt, lam)))


def supply_demand(spool, p_head, p_rod, p: RamParameters):
    """A valve's demand on the pump, m^3/s: the meter-in flow an ideal supply at
    ``p_s`` would give it, ``K_v (u+ f(p_s - p_h) + u- f(p_s - p_r))`` (one of
    the two terms is zero). Negative where the fed chamber is above ``p_s``."""
    up, um = jnp.maximum(spool, 0.0), jnp.maximum(-spool, 0.0)
    ps, lam = p.supply_pressure, p.laminar_drop
    return p.valve_gain * (up * orifice(ps - p_head, lam) + um * orifice(ps - p_rod, lam))


def sharing_factor(demand, pump_flow, width=FLOW_SHARING_WIDTH):
    """The flow-sharing factor ``s``, a smooth ``min(1, Q_pump / demand)`` (dimensionless).

    ``s = Q_pump / (Q_pump + s_w(D - Q_pump + w / 2))`` for the valves' total
    demand ``D`` (m^3/s, :func:`supply_demand` summed) and the pump's flow
    ``Q_pump`` (m^3/s), with the ramp :func:`ramp` of width
    ``w = width * Q_pump``. The denominator is a smooth ``max(D, Q_pump)``,
    never below either, so ``s`` is exactly 1 for ``D <= Q_pump - w / 2``
    (zero demand included: no 0/0), exactly ``Q_pump / D`` for
    ``D >= Q_pump + w / 2``, once differentiable in between, and the delivered
    flow ``s D`` never exceeds ``min(D, Q_pump)`` nor falls more than
    ``w / 8`` below it.
    """
    w = width * pump_flow
    return pump_flow / (pump_flow + ramp(demand - pump_flow + 0.5 * w, w))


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


def pressure_rates(length, rate, p_head, p_rod, spool, p: RamParameters, share=None):
    """``(dp_h/dt, dp_r/dt)``, Pa/s: the chambers' flow balances through the
    bulk modulus,

        dp_h/dt = beta / V_h (Q_h - A_h Ldot - Q_leak - Q_relief(p_h) + Q_makeup(p_h))
        dp_r/dt = beta / V_r (Q_r + A_r Ldot + Q_leak - Q_relief(p_r) + Q_makeup(p_r))

    with ``Q_leak = C_leak (p_h - p_r)``; ``share`` the flow-sharing factor on
    the valve's meter-in flows (:func:`valve_flows`; ``None``: the reference)."""
    v_h, v_r = chamber_volumes(length, p)
    q_h, q_r = valve_flows(spool, p_head, p_rod, p, share)
    leak = p.leakage * (p_head - p_rod)
    net_h = q_h - p.area_head * rate - leak - relief_flow(p_head, p) + makeup_flow(p_head, p)
    net_r = q_r + p.area_rod * rate + leak - relief_flow(p_rod, p) + makeup_flow(p_rod, p)
    return p.bulk_modulus / v_h * net_h, p.bulk_modulus / v_r * net_r


def spool_rate(spool, command, p: RamParameters):
    """``du/dt = (clip(u_cmd, -1, 1) - u) / tau_v``, 1/s."""
    return (jnp.clip(command, -1.0, 1.0) - spool) / p.spool_time_constant


def spool_zero_crossings(machine: Machine, spool, commands, period):
    """When each spool passes through zero within a period of held commands, s (3-tuple).

    With the command ``u_c = clip(u_cmd, -1, 1)`` held, the spool follows
    ``u(t) = u_c + (u_0 - u_c) exp(-t / tau_v)`` and crosses zero at
    ``t* = tau_v ln((u_c - u_0) / u_c)`` where ``u_0`` and ``u_c`` have opposite
    signs; ``period`` where it does not cross within the period. There the
    valve's flows have a kink (``u+ = max(u, 0)``): an integrator step that
    straddles it loses RK4's order, one that ends on it does not.

    Args:
        machine: the machine (``hydraulics.spool_time_constant``).
        spool, commands: the spool positions and commands at the period's
            start (3-tuples, dimensionless).
        period: the period's length, s.
    """
    out = []
    for i in range(3):
        tau = jnp.asarray(machine.hydraulics.spool_time_constant)[..., i]
        c = jnp.clip(commands[i], -1.0, 1.0)
        u0 = spool[i]
        crosses = u0 * c < 0.0
        ratio = jnp.where(crosses, (c - u0) / jnp.where(crosses, c, 1.0), 1.0)
        out.append(jnp.minimum(jnp.where(crosses, tau * jnp.log(ratio), period), period))
    return tuple(out)


def _ram(x, i):
    """Ram ``i``'s entry of a 3-tuple, or of an array's last axis."""
    return x[i] if isinstance(x, (tuple, list)) else jnp.asarray(x)[..., i]


def supply_share(machine: Machine, drive: DriveState):
    """The flow-sharing factor ``s`` at a drive state (:func:`sharing_factor` of
    the three valves' summed :func:`supply_demand` and ``pump_flow``), or
    ``None`` when ``machine.hydraulics.flow_sharing`` is off (the reference
    configuration's ideal supply). ``drive``'s entries are 3-tuples or arrays
    with the rams on their last axis; ``s`` has their leading shape."""
    if not machine.hydraulics.flow_sharing:
        return None
    demand = 0.0
    for i in range(3):
        p = ram_parameters(machine, i)
        demand = demand + supply_demand(_ram(drive.spool, i), _ram(drive.p_head, i), _ram(drive.p_rod, i), p)
    return sharing_factor(demand, machine.hydraulics.pump_flow)


def drive_derivative(machine: Machine, lengths, rates, drive: DriveState, commands):
    """The three rams' forces and the drive's time derivative.

    With ``machine.hydraulics.flow_sharing`` the valves' demands on the pump
    come first, then the common factor (:func:`supply_share`), then each ram's
    flows; without it (the reference configuration) the rams are independent
    and the arithmetic is the reference's.

    Args:
        machine: the machine (``rams`` and ``hydraulics``).
        lengths, rates: ram lengths ``L`` (m) and rates ``Ldot`` (m/s), 3-tuples.
        drive: the :class:`DriveState` (entries 3-tuples of scalars).
        commands: spool commands ``u_cmd`` (3-tuple, dimensionless).

    Returns:
        ``(forces, DriveState)``: the ram forces (3-tuple, N) and the rates
        ``(dp_h/dt, dp_r/dt, du/dt)`` (3-tuples, Pa/s and 1/s).
    """
    share = supply_share(machine, drive)
    forces, dp_h, dp_r, du = [], [], [], []
    for i in range(3):
        p = ram_parameters(machine, i)
        L, Ld = lengths[i], rates[i]
        ph, pr, u = drive.p_head[i], drive.p_rod[i], drive.spool[i]
        forces.append(ram_force(ph, pr, end_stop_force(L, Ld, p), p))
        rh, rr = pressure_rates(L, Ld, ph, pr, u, p, share)
        dp_h.append(rh)
        dp_r.append(rr)
        du.append(spool_rate(u, commands[i], p))
    return tuple(forces), DriveState(tuple(dp_h), tuple(dp_r), tuple(du))


def supply_flows(machine: Machine, drive: DriveState):
    """The pump's delivery at a drive state: ``(per_ram, total)``, m^3/s.

    ``per_ram`` is a 3-tuple of the valves' meter-in flows from the supply
    (``K_v s u+ f(p_s - p_h) + K_v s u- f(p_s - p_r)``, after flow sharing, the
    flows the pressure equations use), ``total`` their sum, the pump's
    delivered flow; the pump's power is ``p_s * total`` (W). Without flow
    sharing it is what the ideal supply delivers (no limit). ``drive``'s entries
    are 3-tuples or arrays with the rams on their last axis (a trajectory's
    ``(N, 3)`` columns give ``(N,)`` flows).
    """
    share = supply_share(machine, drive)
    per_ram = []
    for i in range(3):
        p = ram_parameters(machine, i)
        lands = land_flows(_ram(drive.spool, i), _ram(drive.p_head, i), _ram(drive.p_rod, i), p, share)
        per_ram.append(lands.supply_head + lands.supply_rod)
    return tuple(per_ram), per_ram[0] + per_ram[1] + per_ram[2]


class PowerTerms(NamedTuple):
    """The drive's power balance at one state, each term summed over the three rams, W.

    ``pump = mechanical + meter_in + meter_out + relief + makeup + leakage + tank + compression``
    holds identically (to rounding), pressures absolute:

    Attributes:
        pump: ``p_s Q_s``, the pump's delivered power (``Q_s`` of :func:`supply_flows`).
        mechanical: ``(p_h A_h - p_r A_r) Ldot``, the pressure forces' power on the links.
        meter_in: ``(p_s - p) Q``, throttled across the supply-to-chamber lands.
        meter_out: ``(p - p_t) Q``, throttled across the chamber-to-tank lands.
        relief: ``(p - p_t) Q_relief``, throttled by the port reliefs.
        makeup: ``(p_t - p) Q_makeup``, throttled by the make-up valves.
        leakage: ``(p_h - p_r) Q_leak``, throttled across the pistons.
        tank: ``p_t (Q_out + Q_relief - Q_makeup)``, carried by the net flow into
            the tank line at its back-pressure.
        compression: ``p V / beta dp/dt`` per chamber (``dp/dt`` of
            :func:`pressure_rates`), into the oil's compression.
    """

    pump: Any
    mechanical: Any
    meter_in: Any
    meter_out: Any
    relief: Any
    makeup: Any
    leakage: Any
    tank: Any
    compression: Any


def drive_power(machine: Machine, lengths, rates, drive: DriveState) -> PowerTerms:
    """The drive's power terms at a state (:class:`PowerTerms`, W), flow sharing as the machine has it.

    Args:
        machine: the machine (``rams`` and ``hydraulics``).
        lengths, rates: ram lengths ``L`` (m) and rates ``Ldot`` (m/s),
            3-tuples or arrays with the rams on their last axis.
        drive: the :class:`DriveState`, entries of the same kind.

    Returns:
        :class:`PowerTerms` of the leading shape (scalars for 3-tuples of scalars).
    """
    share = supply_share(machine, drive)
    terms = [0.0] * len(PowerTerms._fields)
    for i in range(3):
        p = ram_parameters(machine, i)
        L, Ld = _ram(lengths, i), _ram(rates, i)
        ph, pr, u = _ram(drive.p_head, i), _ram(drive.p_rod, i), _ram(drive.spool, i)
        ps, pt = p.supply_pressure, p.tank_pressure
        q = land_flows(u, ph, pr, p, share)
        rel_h, rel_r = relief_flow(ph, p), relief_flow(pr, p)
        mu_h, mu_r = makeup_flow(ph, p), makeup_flow(pr, p)
        leak = p.leakage * (ph - pr)
        v_h, v_r = chamber_volumes(L, p)
        rh, rr = pressure_rates(L, Ld, ph, pr, u, p, share)
        ram = (ps * (q.supply_head + q.supply_rod),
               (ph * p.area_head - pr * p.area_rod) * Ld,
               (ps - ph) * q.supply_head + (ps - pr) * q.supply_rod,
               (ph - pt) * q.head_tank + (pr - pt) * q.rod_tank,
               (ph - pt) * rel_h + (pr - pt) * rel_r,
               (pt - ph) * mu_h + (pt - pr) * mu_r,
               (ph - pr) * leak,
               pt * (q.head_tank + q.rod_tank + rel_h + rel_r - mu_h - mu_r),
               (ph * v_h * rh + pr * v_r * rr) / p.bulk_modulus)
        terms = [a + b for a, b in zip(terms, ram)]
    return PowerTerms(*terms)
