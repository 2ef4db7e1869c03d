"""Soil-tool interaction: the paper's Alekseeva resistance (Appendix III, eq. 86).

The soil force on the bucket edge O4 is

    F_r = k_p [ k_s b h + mu N + eps (1 + V_s / V_b) b h sum(dx) ]          (86)

acting while the edge is below the ground line, parallel to the digging
direction and against the edge's motion, turned by the paper's fixed 0.1 rad
offset (``docs/model-conventions.md``, "Soil force")::

    F_t = F_r cos(0.1),  F_n = -F_r sin(0.1)
    F45 = [F_t cos th_dg - F_n sin th_dg, F_t sin th_dg + F_n cos th_dg]    (47)
        = F_r [cos(th_dg - 0.1), sin(th_dg - 0.1)]

with ``th_dg`` the direction of the resistance (opposite to the edge velocity)
measured counter-clockwise from +x0 in the x0-z0 plane.

Soil state. The only state is the cut length ``sum(dx)`` (m): the horizontal
distance the edge has travelled while engaged. A simulator integrates
:func:`cut_length_rate` next to ``q`` and ``qd``; everything else (volume in the
bucket, fill, payload, force) is a function of it. ``V_s = b h sum(dx)`` capped at
``V_b`` (the paper leaves V_s undefined; ``docs/machine-koivo1996.md``).

Two contact modes (static, so they select code at trace time):

* ``"hard"``: the paper's on/off model. Engaged iff the edge is below the
  ground line; exact ``|xdot|`` and exact volume cap. Piecewise smooth only.
* ``"smooth"`` (default): every switch is replaced by a smooth one with a
  length scale ``1 / sharpness`` (engagement sigmoid, smooth min of the volume
  cap) or the velocity scale ``velocity_scale`` (smooth ``|xdot|``), so the force
  is infinitely differentiable in the state and the soil constants - needed by
  gradient-based identification and by adaptive ODE solvers. As ``sharpness``
  grows the smooth mode tends to the hard one.

In both modes the force direction is regularised at zero edge velocity,
``u = -v / sqrt(|v|^2 + velocity_scale^2)`` instead of ``-v / |v|``: the exact unit
vector is undefined at ``v = 0`` and its derivative blows up as ``1/|v|``, so the
regularised force fades smoothly to zero as the bucket stops (an idle bucket in
the ground is not pushed by the soil; static soil reaction is outside eq. 86). For
``|v| >> velocity_scale`` the factor ``|v| / sqrt(|v|^2 + vs^2)`` is 1 to
``vs^2 / (2 |v|^2)`` (2e-4 at 0.5 m/s with the default 0.01 m/s).

Shapes: ``q``, ``qd`` ``(3,)`` (rad, rad/s); ``tip_pos``, ``tip_vel``, ``f_tip``
``(2,)`` in (x0, z0) (m, m/s, N); scalars otherwise. All functions are pure and
work under ``jit``, ``vmap`` (e.g. over a batch of soils whose leaves carry a
leading axis) and ``grad``. Only three products of the constants are
identifiable from force data: see :func:`identifiable_products`.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax._pytree import pytree_dataclass, static_field
from exdyn_jax.kinematics import tip_jacobian, tip_position, tip_velocity
from exdyn_jax.machine import Machine

_MODES = ("smooth", "hard")


# ----------------------------------------------------------------------------- parameters


@pytree_dataclass
class AlekseevaSoil:
    """Constants of the Alekseeva resistance, eq. (86). Every field is a leaf.

    Attributes:
        k_p: specific-resistance factor, dimensionless (paper: 1.0005).
        k_s: specific cutting resistance, N/m^2 (paper: 5500).
        b: width of the cut slice, m (paper: 0.61, the bucket width).
        h: thickness of the cut slice (cut depth), m (paper: 0.5).
        mu: bucket-soil friction coefficient, dimensionless (paper: 0.1).
        N: pressure force of the bucket on the soil, N (paper: 1).
        eps: filling resistance coefficient, N/m^3 (paper: 55 000).
        V_b: bucket volume, m^3 (paper: 0.58).
        density: bulk soil density gamma, kg/m^3 (paper: 1921.8); only the
            optional payload uses it.
        direction_offset: angle by which the force is turned from the digging
            direction, rad (paper: 0.1; F_t = F_r cos, F_n = -F_r sin of it).
    """

    k_p: Any
    k_s: Any
    b: Any
    h: Any
    mu: Any
    N: Any
    eps: Any
    V_b: Any
    density: Any
    direction_offset: Any


def _f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def silty_clay_1996() -> AlekseevaSoil:
    """The paper's silty clay (Appendix IV, ``docs/machine-koivo1996.md``), exactly.

    Note k_s = 5500 N/m^2 is far below real silty clay and N = 1 N makes the
    friction term negligible (``docs/soil.md``); kept as printed to reproduce the
    paper's experiment.
    """
    return AlekseevaSoil(
        k_p=_f64(1.0005),
        k_s=_f64(5500.0),
        b=_f64(0.61),
        h=_f64(0.5),
        mu=_f64(0.1),
        N=_f64(1.0),
        eps=_f64(55000.0),
        V_b=_f64(0.58),
        density=_f64(1921.8),
        direction_offset=_f64(0.1),
    )


@pytree_dataclass
class SoilContact:
    """How the bucket edge meets the ground.

    Attributes:
        ground_height: z0 of the (horizontal) ground line, m. The origin is at the
            boom-foot height, so this is minus the height of the boom foot above
            grade. Default -1.5 m, the ground line of the default dig plan
            (:func:`exdyn_jax.reference.default_dig_plan`): a cut of the paper's
            depth h = 0.5 m (edge at z0 = -2.0 m) and the 1.90 m of drag that
            fills the bucket (V_b / (b h)) fit inside the joint and stroke limits.
        sharpness: steepness of the smooth switches, 1/m (smooth mode). Default
            50 /m: the engagement goes from 12 % to 88 % within +-4 cm of the ground
            line, and the smooth volume cap is at most ln 2 / 50 = 1.4 cm of cut
            length (0.7 % of a full bucket) below the exact one.
        velocity_scale: regularisation of the force direction and of ``|xdot|`` at
            zero velocity, m/s. Default 0.01 m/s (dig speeds are 0.1-1 m/s).
        mode: ``"smooth"`` or ``"hard"`` (static). ``"hard"`` is the paper's on/off
            contact: engaged iff the edge is strictly below the ground line.
        payload: static; when true the soil in the bucket, ``density * V_s``, is a
            point mass at G4 (pass :func:`payload_mass` to the dynamics). Off by
            default, as in the paper.
    """

    ground_height: Any = -1.5
    sharpness: Any = 50.0
    velocity_scale: Any = 0.01
    mode: str = static_field(default="smooth")
    payload: bool = static_field(default=False)


def _smooth(contact: SoilContact) -> bool:
    # mode is static metadata, so this is a Python branch chosen at trace time
    if contact.mode not in _MODES:
        raise ValueError(f"SoilContact.mode must be one of {_MODES}, got {contact.mode!r}")
    return contact.mode == "smooth"


# ----------------------------------------------------------------------------- contact and state


def engagement(contact: SoilContact, tip_z):
    """How much the edge is in the soil, in [0, 1] (dimensionless).

    Hard mode: ``1.0`` iff ``tip_z < ground_height`` else ``0.0`` (the paper).
    Smooth mode: ``sigmoid(sharpness * (ground_height - tip_z))``, which tends to
    the hard switch as ``sharpness -> inf`` (and is 0.5 on the line).

    Args:
        tip_z: z0 of the bucket edge, m. Any shape; the result has its shape.
    """
    tip_z = jnp.asarray(tip_z)
    depth = contact.ground_height - tip_z
    if _smooth(contact):
        return jax.nn.sigmoid(contact.sharpness * depth)
    return (depth > 0).astype(jnp.result_type(tip_z, float))


def _smooth_abs(x, scale):
    # sqrt(x^2 + s^2) - s: C-infinity, zero at 0, within s of |x| everywhere
    return jnp.sqrt(x * x + scale * scale) - scale


def cut_length_rate(contact: SoilContact, tip_z, tip_xdot):
    """Time derivative of the cut length ``sum(dx)``, m/s.

    ``engagement(tip_z) * |xdot|``: the horizontal distance travelled while in the
    soil, whatever the direction of travel. Smooth mode uses the smooth absolute
    value ``sqrt(xdot^2 + vs^2) - vs`` (``vs = velocity_scale``) so that the rate is
    differentiable at ``xdot = 0``; hard mode the exact ``|xdot|``.

    Args:
        tip_z: z0 of the edge, m. tip_xdot: x0-velocity of the edge, m/s.
    """
    tip_xdot = jnp.asarray(tip_xdot)
    if _smooth(contact):
        speed = _smooth_abs(tip_xdot, contact.velocity_scale)
    else:
        speed = jnp.abs(tip_xdot)
    return engagement(contact, tip_z) * speed


def soil_volume(soil: AlekseevaSoil, cut_length, contact: SoilContact):
    """Soil volume in the bucket ``V_s = min(b h sum(dx), V_b)``, m^3.

    Hard mode: the exact min. Smooth mode: the cap is applied to the cut length
    with a log-sum-exp smooth min of steepness ``sharpness`` (1/m), so the
    smoothing length is the same 1/sharpness as the engagement's:
    ``V_s = b h smin(sum(dx), V_b / (b h))``. The smooth min is never above the
    exact one and at most ``ln 2 / sharpness`` (of cut length) below it.

    Args:
        cut_length: ``sum(dx)``, m (>= 0).
    """
    cut_length = jnp.asarray(cut_length)
    bh = soil.b * soil.h
    if _smooth(contact):
        full = soil.V_b / bh  # cut length that fills the bucket, m
        k = contact.sharpness
        length = -jnp.logaddexp(-k * cut_length, -k * full) / k
        return bh * length
    return jnp.minimum(bh * cut_length, soil.V_b)


def bucket_fill(soil: AlekseevaSoil, cut_length, contact: SoilContact):
    """Fill fraction ``V_s / V_b`` in [0, 1] (dimensionless)."""
    return soil_volume(soil, cut_length, contact) / soil.V_b


def payload_mass(soil: AlekseevaSoil, contact: SoilContact, cut_length):
    """Mass of the soil in the bucket, kg: ``density * V_s`` if ``contact.payload``
    else 0 (the paper keeps the bucket mass constant). Pass it as ``payload_mass``
    to :mod:`exdyn_jax.dynamics`, which puts it at G4."""
    m = soil.density * soil_volume(soil, cut_length, contact)
    return m if contact.payload else 0.0 * m


# ----------------------------------------------------------------------------- force


def resistance_magnitude(soil: AlekseevaSoil, cut_length, contact: SoilContact):
    """Eq. (86): ``F_r = k_p [k_s b h + mu N + eps (1 + V_s/V_b) b h sum(dx)]``, N.

    Cutting, friction and filling terms. ``V_s`` is :func:`soil_volume` (capped);
    the last factor ``b h sum(dx)`` is the uncapped swept volume, as printed, so
    the filling term keeps growing if the stroke continues past a full bucket.
    This is the magnitude while engaged; :func:`tip_force` multiplies by the
    engagement.
    """
    cut_length = jnp.asarray(cut_length)
    bh = soil.b * soil.h
    fill = soil_volume(soil, cut_length, contact) / soil.V_b
    return soil.k_p * (soil.k_s * bh + soil.mu * soil.N + soil.eps * (1.0 + fill) * bh * cut_length)


def force_components(soil: AlekseevaSoil, F_r):
    """The paper's tangential and normal components ``(F_t, F_n)``, N:
    ``F_t = F_r cos(offset)``, ``F_n = -F_r sin(offset)`` (Appendix III)."""
    return F_r * jnp.cos(soil.direction_offset), -F_r * jnp.sin(soil.direction_offset)


def digging_angle(tip_vel):
    """``theta_dg``: direction of the resistance, i.e. of ``-tip_vel``, rad.

    Counter-clockwise from +x0 in the x0-z0 plane, in (-pi, pi]. Undefined
    (atan2(0, 0) = 0) for a stopped edge; :func:`tip_force` does not use it, it
    is for comparing with the paper's angle-based formulas (eqs. 20, 47, 53).
    """
    tip_vel = jnp.asarray(tip_vel)
    return jnp.arctan2(-tip_vel[..., 1], -tip_vel[..., 0])


def tip_force(soil: AlekseevaSoil, contact: SoilContact, tip_pos, tip_vel, cut_length):
    """Soil force ON the bucket edge O4 in (x0, z0), ``(2,)`` N.

    ``engagement(z) * F_r * R(-offset) u`` with ``F_r`` from eq. (86) and
    ``u = -v / sqrt(|v|^2 + velocity_scale^2)`` the regularised direction opposing
    the edge velocity ``v``. For ``|v| >> velocity_scale`` this is eq. (47) with
    ``theta_dg`` the direction of ``-v``:
    ``F45 = F_r [cos(theta_dg - offset), sin(theta_dg - offset)]``; at ``v -> 0``
    the force fades smoothly to zero (see the module docstring). Both modes use
    the same direction regularisation, so hard mode differs from smooth only in
    the engagement switch and the volume cap.

    Args:
        tip_pos: edge position ``(2,)`` m (only z0 matters: flat ground).
        tip_vel: edge velocity ``(2,)`` m/s.
        cut_length: ``sum(dx)``, m.
    """
    tip_pos, tip_vel = jnp.asarray(tip_pos), jnp.asarray(tip_vel)
    return jnp.stack(tip_force_xz(soil, contact, tip_pos[1], tip_vel[0], tip_vel[1], cut_length))


def tip_force_xz(soil: AlekseevaSoil, contact: SoilContact, tip_z, tip_vx, tip_vz, cut_length):
    """:func:`tip_force` on scalars: returns ``(fx, fz)``, N (for the simulator's
    inner loop, where a batch is a tuple of ``(B,)`` arrays)."""
    F_r = resistance_magnitude(soil, cut_length, contact)
    e = engagement(contact, tip_z)
    # regularised unit vector against the motion: |u| = |v| / sqrt(|v|^2 + vs^2) < 1
    inv = 1.0 / jnp.sqrt(tip_vx * tip_vx + tip_vz * tip_vz + contact.velocity_scale**2)
    ux, uz = -tip_vx * inv, -tip_vz * inv
    # turn by -offset: with F_t = F_r cos a, F_n = -F_r sin a, eq. (47) is R(theta_dg) [F_t, F_n]
    # = F_r R(theta_dg - a) e_x, i.e. the digging direction rotated clockwise by a
    c, s = jnp.cos(soil.direction_offset), jnp.sin(soil.direction_offset)
    scale = e * F_r
    return scale * (c * ux + s * uz), scale * (-s * ux + c * uz)


def soil_joint_torques(machine: Machine, q, f_tip):
    """Joint torques of a tip force, ``J_tip(q)^T f_tip``, ``(3,)`` N m.

    This is the term that enters the equation of motion on the right-hand side
    (``docs/model-conventions.md``). It is not the paper's printed eq. (20),
    whose rows 2 and 3 miss the lever arms of the outer links (errata).
    """
    return tip_jacobian(machine, q).T @ jnp.asarray(f_tip)


def load_torques(machine: Machine, q, f_tip):
    """The paper's loading torque ``F_load = -J_tip(q)^T f_tip``, ``(3,)`` N m
    (the torque the soil load demands from the joints; corrected eq. 20)."""
    return -soil_joint_torques(machine, q, f_tip)


def soil_force(machine: Machine, soil: AlekseevaSoil, contact: SoilContact, q, qd, cut_length):
    """Soil force and its joint torques for a machine state.

    Args:
        q, qd: ``(3,)`` joint angles (rad) and rates (rad/s).
        cut_length: ``sum(dx)``, m.

    Returns:
        ``(f_tip, tau)``: force on the edge ``(2,)`` N (x0, z0) and
        ``J_tip^T f_tip`` ``(3,)`` N m, to add on the right of the equation of
        motion (or pass ``f_tip`` to :mod:`exdyn_jax.dynamics`).
    """
    pos = tip_position(machine, q)
    vel = tip_velocity(machine, q, qd)
    f = tip_force(soil, contact, pos, vel, cut_length)
    return f, soil_joint_torques(machine, q, f)


def identifiable_products(soil: AlekseevaSoil) -> dict[str, Any]:
    """The combinations that force data can identify (``docs/soil.md``).

    Eq. (86) is linear in ``k_p k_s`` (N/m^2), ``k_p mu N`` (N) and ``k_p eps``
    (N/m^3) once b, h, V_b and the cut length are known; the individual factors
    are not separately identifiable. Keys ``"k_p_k_s"``, ``"k_p_mu_N"``,
    ``"k_p_eps"``.
    """
    return {
        "k_p_k_s": soil.k_p * soil.k_s,
        "k_p_mu_N": soil.k_p * soil.mu * soil.N,
        "k_p_eps": soil.k_p * soil.eps,
    }
