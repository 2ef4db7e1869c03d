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
from exdyn_jax.dynamics import friction_scalar, friction_torques, mass_matrix, rnea, rnea_scalar
from exdyn_jax.kinematics import ChainGeometry, chain_geometry
from exdyn_jax.machine import Machine

__all__ = [
    "SPACES",
    "PAPER_KP",
    "PAPER_KD",
    "GainsError",
    "Gains",
    "paper_gains",
    "damping_for_overshoot",
    "second_order_gains",
    "Controller",
    "nominal_machine",
    "controller_model",
    "feedforward_torque",
    "control_torque_scalar",
    "control_torque",
]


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
        inertia_offset: fractional offset of the nominal model's centroidal
            link inertias (0: the plant's inertias, as in the paper's +10 %
            model, which scales the masses only).
        friction_scale: the nominal model's joint friction (viscous and
            Coulomb) over the plant's (1: the plant's exact friction; 0: a
            model without friction).
        noise_q: ``(3,)`` standard deviation of the joint-angle sensor noise, rad.
        noise_qd: ``(3,)`` standard deviation of the joint-rate sensor noise, rad/s.
        noise_p: ``(3,)`` standard deviation of the chamber-pressure sensors'
            noise per ram (both chambers), Pa; read on the hydraulic drive only.
        inner: the hydraulic drive's :class:`~exdyn_jax.inner_loop.InnerLoop`,
            or ``None`` for :func:`~exdyn_jax.inner_loop.default_inner_loop`
            (read on the hydraulic drive only).
        delay: static; when true the controller acts on the previous sample's
            measurement (one-sample delay), pressures included.
    """

    gains: Gains
    mass_offset: Any = 0.1
    inertia_offset: Any = 0.0
    friction_scale: Any = 1.0
    noise_q: Any = dataclasses.field(default_factory=lambda: np.zeros(3))
    noise_qd: Any = dataclasses.field(default_factory=lambda: np.zeros(3))
    noise_p: Any = dataclasses.field(default_factory=lambda: np.zeros(3))
    inner: Any = None
    delay: bool = static_field(default=False)


def nominal_machine(machine: Machine, mass_offset, inertia_offset=0.0, friction_scale=1.0) -> Machine:
    """The controller's model: ``machine`` with every link mass scaled by
    ``1 + mass_offset``, the centroidal inertias by ``1 + inertia_offset`` and
    the joint friction (viscous and Coulomb; the smoothing rate kept) by
    ``friction_scale``. Python-number defaults leave those parts untouched."""
    links = dataclasses.replace(machine.links, mass=machine.links.mass * (1.0 + mass_offset))
    if not (isinstance(inertia_offset, (int, float)) and inertia_offset == 0.0):
        scale = 1.0 + inertia_offset
        links = dataclasses.replace(links, inertia_zz=links.inertia_zz * scale, inertia_xx=links.inertia_xx * scale,
                                    inertia_yy=links.inertia_yy * scale)
    out = dataclasses.replace(machine, links=links)
    if not (isinstance(friction_scale, (int, float)) and friction_scale == 1.0):
        f = machine.friction
        out = dataclasses.replace(out, friction=dataclasses.replace(f, viscous=f.viscous * friction_scale,
                                                                     coulomb=f.coulomb * friction_scale))
    return out


def controller_model(machine: Machine, controller: "Controller") -> Machine:
    """The model the controller's inverse dynamics uses:
    :func:`nominal_machine` with the controller's mass and inertia offsets and
    friction scale."""
    return nominal_machine(machine, controller.mass_offset, controller.inertia_offset, controller.friction_scale)


def feedforward_torque(nominal: Machine, gains: Gains, q_d, qd_d, qdd_d, load_d):
    """The part of the command that depends on the reference only, ``(..., 3)`` N m.

    Torque space: ``ID_hat(q_d, qd_d, qdd_d) + F_load_d`` (the primary controller
    of Fig. 4); acceleration space: ``F_load_d`` (the inverse dynamics is
    evaluated at the measured state, see :func:`control_torque_scalar`).
    Vectorised over leading axes, so a simulator computes it once per run.
    """
    load_d = jnp.asarray(load_d)
    if gains.space == "acceleration":
        return load_d
    tau = rnea(nominal, q_d, qd_d, qdd_d) + friction_torques(nominal, qd_d)
    return tau + load_d


def control_torque_scalar(nominal: Machine, gains: Gains, geo_m: ChainGeometry, qd_m, e, ed, qdd_d, ff, load, load_d):
    """Joint torque command of Fig. 4 on scalars (3-tuples), N m.

    Args:
        nominal: the controller's (mass-offset) model.
        geo_m: chain geometry at the measured angles.
        qd_m: measured rates.
        e, ed: tracking error ``q_d - q`` and its rate.
        qdd_d: reference acceleration.
        ff: :func:`feedforward_torque` at this sample.
        load, load_d: measured and desired load torques ``-J^T F_tip``.
    """
    kp, kd, kf = gains.kp, gains.kd, gains.kf
    force = tuple(ff[i] + kf[i] * (load[i] - load_d[i]) for i in range(3))
    if gains.space == "torque":
        return tuple(force[i] + kp[i] * e[i] + kd[i] * ed[i] for i in range(3))
    v = tuple(qdd_d[i] + kd[i] * ed[i] + kp[i] * e[i] for i in range(3))
    inv = rnea_scalar(nominal, geo_m, qd_m, v)  # D_hat v + C_hat qd + G_hat
    fr = friction_scalar(nominal, qd_m)
    return tuple(inv[i] + fr[i] + force[i] for i in range(3))


def control_torque(nominal: Machine, gains: Gains, q, qd, q_d, qd_d, qdd_d, load, load_d):
    """Joint torque command of Fig. 4 for one sample, ``(3,)`` N m.

    Args:
        nominal: the controller's (mass-offset) model.
        q, qd: measured joint state ``(3,)``.
        q_d, qd_d, qdd_d: reference ``(3,)``.
        load: measured load torque ``F_load = -J^T F_tip`` ``(3,)`` N m.
        load_d: desired load torque ``(3,)`` N m.
    """
    t = lambda x: tuple(jnp.asarray(x)[i] for i in range(3))  # noqa: E731
    ff = feedforward_torque(nominal, gains, q_d, qd_d, qdd_d, load_d)
    geo = chain_geometry(nominal, *t(q))
    e = t(jnp.asarray(q_d) - jnp.asarray(q))
    ed = t(jnp.asarray(qd_d) - jnp.asarray(qd))
    tau = control_torque_scalar(nominal, gains, geo, t(qd), e, ed, t(qdd_d), t(ff), t(load), t(load_d))
    return jnp.stack(tau)
