"""What the hydraulic drive can do: each ram's speed at full spool under a load,
and a plan's feasibility against it (``docs/hydraulics.md``, "Capability").

At full spool and steady motion the valve's two metering lands carry the
flows the ram displaces. With the turbulent orifice law (the laminar region
is a small correction at these drops), extending at speed ``v``:

    A_h v = K_v sqrt(p_s - p_h),   A_r v = K_v sqrt(p_r - p_t),   F = p_h A_h - p_r A_r

so that ``v_max(F) = K_v sqrt((p_s A_h - p_t A_r - F) / (A_h^3 + A_r^3))``;
retracting, ``v_max(F) = K_v sqrt((F + p_s A_r - p_t A_h) / (A_h^3 + A_r^3))``
(speeds as magnitudes). A force beyond ``p_s A_h - p_t A_r`` (push) or
``p_s A_r - p_t A_h`` (pull) cannot be held at any speed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from exdyn_jax.hydraulic_drive import ram_parameters
from exdyn_jax.machine import Machine

__all__ = ["Feasibility", "plan_feasibility", "ram_force_limits", "ram_speed_limits"]


def ram_force_limits(machine: Machine):
    """``(push, pull)`` ``(3,)`` N: the largest forces the drive holds, one chamber at
    supply and the other at tank pressure."""
    p = ram_parameters(machine)
    push = p.supply_pressure * p.area_head - p.tank_pressure * p.area_rod
    pull = p.supply_pressure * p.area_rod - p.tank_pressure * p.area_head
    return push, pull


def ram_speed_limits(machine: Machine, force):
    """``(extend, retract)``: the rams' steady speeds at full spool against a ram force
    ``force`` (``(..., 3)`` N, positive pushes), m/s as magnitudes; zero where
    the force is beyond what the drive holds in that direction."""
    p = ram_parameters(machine)
    f = jnp.asarray(force)
    cubes = p.area_head**3 + p.area_rod**3
    extend = p.valve_gain * jnp.sqrt(jnp.maximum(p.supply_pressure * p.area_head - p.tank_pressure * p.area_rod - f, 0.0)
                                     / cubes)
    retract = p.valve_gain * jnp.sqrt(jnp.maximum(f + p.supply_pressure * p.area_rod - p.tank_pressure * p.area_head, 0.0)
                                      / cubes)
    return extend, retract


class Feasibility(NamedTuple):
    """A plan against the drive (NumPy, per ram ``(3,)`` unless said).

    Attributes:
        speed_ratio: ``(N, 3)`` the planned ram speed over the speed the drive
            reaches at full spool against the planned force (> 1: too fast).
        force_ratio: ``(N, 3)`` the planned force over the drive's limit in
            its direction (> 1: too strong).
        worst_speed_ratio, worst_speed_time: the largest ``speed_ratio`` per
            ram and when, s.
        worst_force_ratio, worst_force_time: the same for the force.
        time_scale: the least factor on the plan's durations that brings every
            speed within reach (1 if it already is; ``inf`` where a force is
            out of reach, which slowing down does not cure).
    """

    speed_ratio: np.ndarray
    force_ratio: np.ndarray
    worst_speed_ratio: np.ndarray
    worst_speed_time: np.ndarray
    worst_force_ratio: np.ndarray
    worst_force_time: np.ndarray
    time_scale: float

    @property
    def feasible(self) -> bool:
        return bool(np.all(self.worst_speed_ratio <= 1.0) and np.all(self.worst_force_ratio <= 1.0))


def plan_feasibility(machine: Machine, t, ram_speed, ram_force) -> Feasibility:
    """Check planned ram speeds ``(N, 3)`` m/s and forces ``(N, 3)`` N at times ``t``
    ``(N,)`` s against the drive.

    The forces are those the plan needs (inverse dynamics along it, soil load
    included); slowing the plan by a factor ``c`` divides the speeds by ``c``
    and leaves the quasi-static forces about where they are, so the least time
    scale is the largest speed ratio (at least 1)."""
    t = np.asarray(t)
    v = np.asarray(ram_speed)
    f = np.asarray(ram_force)
    push, pull = (np.asarray(x) for x in ram_force_limits(machine))
    extend, retract = (np.asarray(x) for x in ram_speed_limits(machine, f))
    reach = np.where(v >= 0, extend, retract)
    with np.errstate(divide="ignore", invalid="ignore"):
        speed_ratio = np.where(np.abs(v) > 0, np.abs(v) / reach, 0.0)
    force_ratio = np.where(f >= 0, f / push, -f / pull)
    i_s, i_f = np.argmax(speed_ratio, axis=0), np.argmax(force_ratio, axis=0)
    worst_s, worst_f = speed_ratio[i_s, np.arange(3)], force_ratio[i_f, np.arange(3)]
    scale = float(np.inf) if np.any(worst_f > 1.0) else max(1.0, float(np.max(worst_s)))
    return Feasibility(speed_ratio, force_ratio, worst_s, t[i_s], worst_f, t[i_f], scale)
