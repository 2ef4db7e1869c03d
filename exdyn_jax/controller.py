"""The paper's controller (Fig. 4, eq. 21): inverse-dynamics primary plus PD and
force-P secondary, with the torques turned into ram forces and clipped.

Primary controller: the inverse dynamics of a *nominal* model whose link masses
are offset by ``mass_offset`` (the paper: +10 %), fed with the desired load
torque. Secondary controller, per joint, with ``e = q_d - q`` (so positive gains
stabilise): ``Kp e + Kd edot + Kf (F_load - F_load_d)``.

Two readings of the gains (static ``Gains.space``):

* ``"torque"``: eq. (21) as printed, gains in N m/rad and N m s/rad::

      tau = ID_hat(q_d, qd_d, qdd_d) + F_load_d + Kp e + Kd edot + Kf (F_load - F_load_d)

* ``"acceleration"``: computed torque, gains in 1/s^2 and 1/s::

      tau = D_hat(q) (qdd_d + Kd edot + Kp e) + C_hat qd + G_hat + B_hat
            + F_load_d + Kf (F_load - F_load_d)

``F_load = -J_tip^T F_tip`` is the load torque of the soil (measured, e.g. by a
force sensor at the edge); ``F_load_d`` the one the controller's soil model
predicts along the reference. Ram forces are ``Gamma(q)^-1 tau`` clipped at the
push/pull limits.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
import numpy as np

from exdyn_jax._pytree import pytree_dataclass, static_field
from exdyn_jax.dynamics import bias_forces, friction_torques, inverse_dynamics, mass_matrix
from exdyn_jax.machine import Machine

SPACES = ("torque", "acceleration")

#: Printed gains of the paper (App. IV): K_p = 638 863, K_v = 800.
PAPER_KP = 638863.0
PAPER_KD = 800.0


class GainsError(ValueError):
    """Controller gains are malformed; the message names the field."""


@pytree_dataclass
class Gains:
    """Per-joint gains of the secondary controller.

    Attributes:
        kp: ``(3,)`` proportional gains (N m/rad in torque space, 1/s^2 in
            acceleration space).
        kd: ``(3,)`` derivative gains (N m s/rad, or 1/s).
        kf: ``(3,)`` load-force gains (dimensionless: torque per torque).
        space: ``"torque"`` or ``"acceleration"`` (static).
    """

    kp: Any
    kd: Any
    kf: Any
    space: str = static_field(default="acceleration")

    def __post_init__(self):
        if self.space not in SPACES:
            raise GainsError(f"gains space must be one of {SPACES}, got {self.space!r}")


def paper_gains(space: str = "acceleration", kf: float = 0.0) -> Gains:
    """The printed gains ``Kp = 638 863``, ``Kv = 800`` on every joint, read in
    ``space``. The paper prints no force gain; ``kf`` defaults to 0."""
    ones = np.ones(3)
    return Gains(kp=PAPER_KP * ones, kd=PAPER_KD * ones, kf=kf * ones, space=space)


def damping_for_overshoot(overshoot: float) -> float:
    """Damping ratio of an ideal second-order loop with the given fractional
    overshoot: ``zeta = -ln(OS) / sqrt(pi^2 + ln(OS)^2)`` (0.5912 for 10 %)."""
    if not 0.0 < overshoot < 1.0:
        raise GainsError(f"overshoot must be a fraction in (0, 1), got {overshoot}")
    lo = math.log(overshoot)
    return -lo / math.sqrt(math.pi**2 + lo**2)


def second_order_gains(
    overshoot: float = 0.10,
    settling_time: float = 0.1,
    *,
    space: str = "acceleration",
    machine: Machine | None = None,
    q_operating=None,
    kf: float = 0.0,
    band: float = 0.02,
) -> Gains:
    """Per-joint gains from the ideal second-order formulas.

    ``zeta`` from the overshoot, ``omega_n = -ln(band) / (zeta T_s)`` (the
    envelope reaches the settling band at ``T_s``; ``4 / (zeta T_s)`` for 2 %).
    Acceleration space: ``Kp = omega_n^2``, ``Kd = 2 zeta omega_n``. Torque space:
    the same scaled by the diagonal of ``D(q_operating)`` of ``machine`` (the
    inertia each joint sees at the operating pose).
    """
    if not settling_time > 0:
        raise GainsError(f"settling time must be positive, got {settling_time}")
    zeta = damping_for_overshoot(overshoot)
    wn = -math.log(band) / (zeta * settling_time)
    kp, kd = np.full(3, wn**2), np.full(3, 2 * zeta * wn)
    if space == "torque":
        if machine is None or q_operating is None:
            raise GainsError("torque-space second-order gains need a machine and an operating pose")
        d = np.diag(np.asarray(mass_matrix(machine, jnp.asarray(q_operating))))
        kp, kd = kp * d, kd * d
    return Gains(kp=kp, kd=kd, kf=np.full(3, float(kf)), space=space)


@pytree_dataclass
class Controller:
    """Controller configuration (all numbers are leaves).

    Attributes:
        gains: :class:`Gains`.
        mass_offset: fractional offset of the nominal model's link masses
            (0.1 = the paper's +10 %).
        noise_q: ``(3,)`` standard deviation of the joint-angle sensor noise, rad.
        noise_qd: ``(3,)`` standard deviation of the joint-rate sensor noise, rad/s.
        delay: static; when true the controller acts on the previous sample's
            measurement (one-sample delay).
    """

    gains: Gains
    mass_offset: Any = 0.1
    noise_q: Any = dataclasses.field(default_factory=lambda: np.zeros(3))
    noise_qd: Any = dataclasses.field(default_factory=lambda: np.zeros(3))
    delay: bool = static_field(default=False)


def nominal_machine(machine: Machine, mass_offset) -> Machine:
    """The controller's model: ``machine`` with every link mass scaled by ``1 + mass_offset``."""
    links = dataclasses.replace(machine.links, mass=machine.links.mass * (1.0 + mass_offset))
    return dataclasses.replace(machine, links=links)


def control_torque(nominal: Machine, gains: Gains, q, qd, q_d, qd_d, qdd_d, load, load_d):
    """Joint torque command of Fig. 4, ``(3,)`` N m.

    Args:
        nominal: the controller's (mass-offset) model.
        q, qd: measured joint state ``(3,)``.
        q_d, qd_d, qdd_d: reference ``(3,)``.
        load: measured load torque ``F_load = -J^T F_tip`` ``(3,)`` N m.
        load_d: desired load torque ``(3,)`` N m.
    """
    e = q_d - q
    ed = qd_d - qd
    force_term = load_d + gains.kf * (load - load_d)
    if gains.space == "torque":
        return inverse_dynamics(nominal, q_d, qd_d, qdd_d) + gains.kp * e + gains.kd * ed + force_term
    v = qdd_d + gains.kd * ed + gains.kp * e
    return mass_matrix(nominal, q) @ v + bias_forces(nominal, q, qd) + friction_torques(nominal, qd) + force_term
