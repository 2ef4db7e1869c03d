"""The hydraulic drive's inner loop: from the outer controller to spool commands.

The paper's controller asks for ram forces. A hydraulic machine has no force
input: each ram's force follows from its chamber pressures, which the valve
fills and drains. Two ways to close the loop on the drive
(``docs/hydraulics.md``, "The closed loop on the drive"):

* ``"force"``: the outer controller's ram forces are tracked by a force
  (pressure-difference) loop with a flow feedforward from the desired ram
  speed::

      u_cmd = u_flow(v_d) + k_F (F_cmd - F_meas),   F_meas = p_h A_h - p_r A_r

* ``"velocity"``: the outer loop commands ram speeds (what most machines do:
  the operator's lever, or an automation, sets the spool, and the spool sets
  the flow)::

      v_cmd = dL/dq (qd_d + lambda (q_d - q)),      u_cmd = v_cmd / v_0

``u_flow(v)`` inverts the valve's meter-in orifice at the measured pressures:
``A_h v / (K_v f(p_s - p_h))`` to extend, ``A_r v / (K_v f(p_s - p_r))`` to
retract (the flow the chamber on the supply side needs for speed ``v``).
``v_0`` is the ram's no-load speed at full spool in the direction of ``v``
(:func:`exdyn_jax.drive_capability.ram_speed_limits`): a fixed spool-to-speed
map, as a machine without pressure sensors has. (Dividing by the measured
pressure drop there would close a second, positive, loop through the
pressures.) The spool command is clipped to ``|u| <= 1`` by the valve.
"""

from __future__ import annotations

import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from exdyn_jax._pytree import pytree_dataclass, static_field
from exdyn_jax.drive_capability import ram_speed_limits
from exdyn_jax.hydraulic_drive import RamParameters, chamber_volumes, orifice, ram_parameters
from exdyn_jax.machine import Machine

__all__ = [
    "MODES",
    "InnerLoop",
    "InnerLoopError",
    "default_inner_loop",
    "flow_feedforward",
    "force_loop_bandwidths",
    "force_loop_gains",
    "spool_commands",
]

MODES = ("force", "velocity")

#: The force loop's default bandwidth, rad/s: below the spool's own (1 / tau_v)
#: so that the spool lag adds little phase, above the outer loop's
#: joint bandwidth so that the ram forces follow the outer controller.
DEFAULT_FORCE_BANDWIDTH = 60.0

#: The least pressure drop (Pa) the flow feedforward divides by: a chamber at
#: supply pressure cannot take flow, and the command saturates instead of
#: dividing by zero.
_MIN_DROP = 0.2e6


class InnerLoopError(ValueError):
    """The inner loop's configuration is malformed; the message names the field."""


@pytree_dataclass
class InnerLoop:
    """Gains of the drive's inner loop (numbers are leaves).

    Attributes:
        force_gain: ``(3,)`` ``k_F``, spool opening per newton of force error,
            1/N (``"force"`` mode).
        feedforward: ``(3,)`` scale of the force mode's flow feedforward (1 =
            the valve's inverse, 0 = none), dimensionless.
        position_gain: ``(3,)`` ``lambda``, the velocity mode's position gain, 1/s.
        mode: static; ``"force"`` or ``"velocity"``.
    """

    force_gain: Any
    feedforward: Any = 1.0
    position_gain: Any = 5.0
    mode: str = static_field(default="force")

    def __post_init__(self):
        if self.mode not in MODES:
            raise InnerLoopError(f"inner loop mode must be one of {MODES}, got {self.mode!r}")


def _mid_stroke(p: RamParameters):
    return 0.5 * (p.length_min + p.length_max)


def force_loop_bandwidths(machine: Machine, force_gain):
    """Each ram's force-loop bandwidth ``(3,)`` rad/s at gains ``k_F`` ``(3,)`` 1/N.

    With the ram held still at mid-stroke and both chambers at half the supply
    pressure, a spool opening ``u`` changes the force at the rate
    ``dF/dt = beta K_v (A_h f_h / V_h + A_r f_r / V_r) u`` (``f`` the orifice
    law of the drop to supply resp. tank, equal here), so the proportional
    loop ``u = k_F (F_cmd - F)`` is first order with bandwidth
    ``k_F beta K_v (A_h / V_h + A_r / V_r) f(p_s / 2 - p_t / 2)``."""
    p = ram_parameters(machine)
    v_h, v_r = chamber_volumes(_mid_stroke(p), p)
    drop = 0.5 * (p.supply_pressure - p.tank_pressure)
    rate = p.bulk_modulus * p.valve_gain * (p.area_head / v_h + p.area_rod / v_r) * orifice(drop, p.laminar_drop)
    return jnp.asarray(force_gain) * rate


def force_loop_gains(machine: Machine, bandwidth: float = DEFAULT_FORCE_BANDWIDTH):
    """The gains ``k_F`` ``(3,)`` 1/N that give each ram's force loop ``bandwidth`` rad/s
    (:func:`force_loop_bandwidths`)."""
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise InnerLoopError(f"inner loop bandwidth must be a positive number of rad/s, got {bandwidth!r}")
    return bandwidth / force_loop_bandwidths(machine, np.ones(3))


def default_inner_loop(machine: Machine, mode: str = "force", bandwidth: float = DEFAULT_FORCE_BANDWIDTH) -> InnerLoop:
    """The inner loop the simulator uses when the controller names none: force
    gains for ``bandwidth`` rad/s (:func:`force_loop_gains`), the full flow
    feedforward, and a velocity-mode position gain of 5 1/s."""
    dtype = jnp.result_type(machine.hydraulics.bulk_modulus)
    return InnerLoop(force_gain=jnp.asarray(force_loop_gains(machine, bandwidth), dtype),
                     feedforward=jnp.ones(3, dtype), position_gain=jnp.full(3, 5.0, dtype), mode=mode)


def flow_feedforward(speed, p_head, p_rod, p: RamParameters):
    """The spool opening that gives ram speed ``speed`` (m/s, positive extends) at
    the chamber pressures ``p_head``, ``p_rod`` (Pa): the meter-in orifice's
    inverse, ``A_h v / (K_v f(p_s - p_h))`` to extend and
    ``A_r v / (K_v f(p_s - p_r))`` to retract (dimensionless, unclipped)."""
    ps, lam = p.supply_pressure, p.laminar_drop
    drop_h = jnp.maximum(ps - p_head, _MIN_DROP)
    drop_r = jnp.maximum(ps - p_rod, _MIN_DROP)
    extend = p.area_head * speed / (p.valve_gain * orifice(drop_h, lam))
    retract = p.area_rod * speed / (p.valve_gain * orifice(drop_r, lam))
    return jnp.where(speed >= 0, extend, retract)


def spool_commands(loop: InnerLoop, machine: Machine, *, force_cmd, speed_d, speed_cmd, p_head, p_rod):
    """The three spool commands (3-tuple, dimensionless, clipped to -1 .. 1).

    Args:
        loop: the :class:`InnerLoop`.
        machine: the machine the controller believes (its drive's constants).
        force_cmd: ram force commands of the outer controller, N (``"force"`` mode).
        speed_d: desired ram speeds ``dL/dq qd_d``, m/s (the flow feedforward).
        speed_cmd: commanded ram speeds, m/s (``"velocity"`` mode).
        p_head, p_rod: measured chamber pressures, Pa.

    All per-ram arguments are 3-tuples of scalars.
    """
    if loop.mode == "velocity":  # the fixed spool-to-speed map: the no-load speeds at full spool
        extend, retract = ram_speed_limits(machine, jnp.zeros(3))
    out = []
    for i in range(3):
        p = ram_parameters(machine, i)
        if loop.mode == "force":
            f_meas = p_head[i] * p.area_head - p_rod[i] * p.area_rod
            u = (loop.feedforward[i] * flow_feedforward(speed_d[i], p_head[i], p_rod[i], p)
                 + loop.force_gain[i] * (force_cmd[i] - f_meas))
        else:
            u = jnp.where(speed_cmd[i] >= 0, speed_cmd[i] / extend[i], speed_cmd[i] / retract[i])
        out.append(jnp.clip(u, -1.0, 1.0))
    return tuple(out)
