"""Soil-tool interaction: the soil force on the bucket edge, four soil models.

Every model gives the magnitude ``F_r`` (N) of the resistance while the edge is
in the soil, as a function of the cut length ``sum(dx)``;
:func:`tip_force_xz` then applies one engagement, direction and offset rule for
all of them (``docs/model-conventions.md``, "Soil force")::

    F_t = F_r cos(offset),  F_n = -F_r sin(offset)
    F45 = [F_t cos th_dg - F_n sin th_dg, F_t sin th_dg + F_n cos th_dg]    (47)
        = F_r [cos(th_dg - offset), sin(th_dg - offset)]

with ``th_dg`` the direction of the resistance (opposite to the edge velocity)
measured counter-clockwise from +x0 in the x0-z0 plane, and ``offset`` the
soil's ``direction_offset`` (the paper's 0.1 rad).

Models (``docs/soil-models.md`` has the formulas, units and the choices made):

* :class:`AlekseevaSoil`: the paper's eq. (86),
  ``F_r = k_p [k_s b h + mu N + eps (1 + V_s / V_b) b h sum(dx)]``.
* :class:`FEESoil`: Reece's fundamental earthmoving equation with McKyes'
  factors; the soil already in the bucket loads the failure wedge as a
  surcharge, and the failure-plane angle minimises the force (a smooth minimum
  over a fixed grid, :func:`fee_force`).
* :class:`ZeleninSoil`: Zelenin's empirical blow-count formula (cutting only).
* :class:`MixedSoil`: a weighted sum of the three, so that a Monte-Carlo batch
  can vary the model form per sample (one-hot weights) in one compiled program.

The type of the soil pytree selects the model at trace time (Python
``isinstance``), so every function below takes any of them. Each carries the
common geometry leaves ``b`` (cut width, m), ``h`` (cut depth = slice
thickness, m), ``V_b`` (bucket volume, m^3), ``density`` (kg/m^3) and
``direction_offset`` (rad); :class:`MixedSoil` reads them from its Alekseeva
member.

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
leading axis) and ``grad``. Only three products of the Alekseeva constants are
identifiable from force data: see :func:`identifiable_products`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax._pytree import pytree_dataclass, static_field
from exdyn_jax._xla.elementary import inv_sqrt, sincos
from exdyn_jax.kinematics import tip_jacobian, tip_position, tip_velocity
from exdyn_jax.machine import Machine

__all__ = [
    "AlekseevaSoil",
    "silty_clay_1996",
    "GRAVITY",
    "GEOMETRY_FIELDS",
    "SOIL_MODELS",
    "FEESoil",
    "ZeleninSoil",
    "MixedSoil",
    "mixed_soil",
    "soil_model_name",
    "FEE_ANGLE_RANGE",
    "fee_failure_angle",
    "fee_factors",
    "fee_force",
    "fee_surcharge",
    "zelenin_force",
    "SoilContact",
    "engagement",
    "cut_length_rate",
    "soil_volume",
    "bucket_fill",
    "payload_mass",
    "resistance_magnitude",
    "force_components",
    "digging_angle",
    "tip_force",
    "tip_force_xz",
    "soil_joint_torques",
    "load_torques",
    "soil_force",
    "identifiable_products",
]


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
    friction term negligible (``docs/soil-models.md``); kept as printed to reproduce the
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


# ----------------------------------------------------------------------------- other soil models

GRAVITY = 9.81  # m/s^2, the magnitude the dynamics use
GEOMETRY_FIELDS = ("b", "h", "V_b", "density", "direction_offset")
SOIL_MODELS = ("alekseeva", "fee", "zelenin")


@pytree_dataclass
class FEESoil:
    """Reece's fundamental earthmoving equation with McKyes' factors. Every field is a leaf.

    ``F = w (gamma g d^2 N_gamma + c d N_c + q d N_q + c_a d N_ca)`` for a blade
    of width ``w = b`` cutting at depth ``d = h`` (:func:`fee_force`). The soil
    already in the bucket loads the failure wedge: the surcharge is
    ``q = surcharge + density g V_s / (b h)`` (:func:`resistance_magnitude`).

    Attributes:
        phi: internal friction angle of the soil, rad, in [0, pi/2).
        cohesion: cohesion c, Pa.
        delta: soil-tool friction angle, rad, in [0, pi/2).
        adhesion: soil-tool adhesion c_a, Pa.
        surcharge: surcharge q0 on the soil surface ahead of the blade, Pa
            (0 for open ground).
        rake: rake angle beta of the tool face from the horizontal, rad
            (``rake + delta + phi`` must stay below pi: the wedge must exist).
        b: cut width = blade width w, m.
        h: cut depth d = slice thickness, m.
        V_b: bucket volume, m^3.
        density: bulk density gamma, kg/m^3 (weight of the wedge, payload).
        direction_offset: angle by which the force is turned from the digging
            direction, rad (as for :class:`AlekseevaSoil`).
        gravity: g, m/s^2 (default 9.81).
    """

    phi: Any
    cohesion: Any
    delta: Any
    adhesion: Any
    surcharge: Any
    rake: Any
    b: Any
    h: Any
    V_b: Any
    density: Any
    direction_offset: Any
    gravity: Any = GRAVITY


@pytree_dataclass
class ZeleninSoil:
    """Zelenin's empirical cutting resistance. Every field is a leaf.

    ``P = 10 C h^1.35 (1 + 2.6 b) (1 + 0.0075 alpha) z`` with P in N, h in cm,
    b in m and alpha in degrees (:func:`zelenin_force` converts from SI).

    Attributes:
        blow_count: C, the blow count of the soil category (dimensionless):
            I 1-4, II 5-8, III 9-16, IV 17-35.
        cutting_angle: cutting angle alpha of the edge, rad (stored in SI; the
            formula reads it in degrees).
        b: cut width, m.
        h: cut depth = slice thickness, m.
        V_b: bucket volume, m^3.
        density: bulk density, kg/m^3 (payload only).
        direction_offset: angle by which the force is turned from the digging
            direction, rad.
        edge_factor: z, the edge factor (1 for a plain sharp edge; default 1).
    """

    blow_count: Any
    cutting_angle: Any
    b: Any
    h: Any
    V_b: Any
    density: Any
    direction_offset: Any
    edge_factor: Any = 1.0


@pytree_dataclass
class MixedSoil:
    """A weighted sum of the three models: ``F_r = sum_k weights[k] F_r_k``.

    For Monte-Carlo runs that vary the model form per sample inside one
    compiled batch: give each sample one-hot ``weights`` and it behaves exactly
    as the chosen model (every member is still evaluated, so a mixed soil costs
    the three models together). The geometry (``b``, ``h``, ``V_b``,
    ``density``, ``direction_offset``) is the Alekseeva member's; build one
    with :func:`mixed_soil`, which makes the three members' geometry equal.

    Attributes:
        alekseeva, fee, zelenin: the members.
        weights: ``(3,)`` (or ``(..., 3)`` for a batch) weights of
            (alekseeva, fee, zelenin), dimensionless; one-hot selects a model.
    """

    alekseeva: AlekseevaSoil
    fee: FEESoil
    zelenin: ZeleninSoil
    weights: Any

    @property
    def b(self):
        return self.alekseeva.b

    @property
    def h(self):
        return self.alekseeva.h

    @property
    def V_b(self):
        return self.alekseeva.V_b

    @property
    def density(self):
        return self.alekseeva.density

    @property
    def direction_offset(self):
        return self.alekseeva.direction_offset


Soil = AlekseevaSoil | FEESoil | ZeleninSoil | MixedSoil


def mixed_soil(alekseeva: AlekseevaSoil, fee: FEESoil, zelenin: ZeleninSoil, weights) -> MixedSoil:
    """A :class:`MixedSoil` whose FEE and Zelenin members take the Alekseeva
    member's geometry (``GEOMETRY_FIELDS``), so that all three cut the same slice.

    Args:
        weights: ``(3,)`` or ``(n, 3)`` weights of (alekseeva, fee, zelenin).
    """
    geometry = {name: getattr(alekseeva, name) for name in GEOMETRY_FIELDS}
    return MixedSoil(
        alekseeva=alekseeva,
        fee=dataclasses.replace(fee, **geometry),
        zelenin=dataclasses.replace(zelenin, **geometry),
        weights=weights,
    )


def soil_model_name(soil) -> str:
    """``"alekseeva"``, ``"fee"``, ``"zelenin"`` or ``"mixed"`` for a soil pytree."""
    if isinstance(soil, AlekseevaSoil):
        return "alekseeva"
    if isinstance(soil, FEESoil):
        return "fee"
    if isinstance(soil, ZeleninSoil):
        return "zelenin"
    if isinstance(soil, MixedSoil):
        return "mixed"
    raise TypeError(f"not a soil model: {type(soil).__name__} (expected AlekseevaSoil, FEESoil, ZeleninSoil or MixedSoil)")


# ----------------------------------------------------------------------------- FEE

# Range of the failure-plane angle, rad: the exact minimiser is clipped to it (the
# wedge degenerates at 0 and 90 deg).
FEE_ANGLE_RANGE = (np.radians(1.0), np.radians(88.0))


def _fee_leaf_terms(soil: FEESoil):
    """``(tan phi, cot beta, cos(beta + delta), sin(beta + delta))``: all the
    trigonometry of the leaves an FEE evaluation needs (three sine/cosine pairs,
    each from one shared range reduction)."""
    s_phi, c_phi = sincos(soil.phi)
    s_b, c_b = sincos(soil.rake)
    s_a, c_a = sincos(soil.rake + soil.delta)
    return s_phi / c_phi, c_b / s_b, c_a, s_a


def _fee_rational(soil: FEESoil, depth, surcharge, terms):
    """The FEE force as a rational function of ``x = cot(rho)``:
    ``F(x) = b d (p2 x^2 + p1 x + p0) / (A1 x + A0)``, returned as
    ``(b d, (p2, p1, p0), (A1, A0))``.

    With ``t = tan(phi)``, ``cot(rho + phi) = (x - t) / (1 + x t)``; multiplying
    McKyes' numerator and ``Den`` by ``1 + x t`` leaves a quadratic over a
    linear function: ``Den (1 + x t) = x (sin a + t cos a) + (cos a - t sin a)``
    (``a = beta + delta``), and with ``W = gamma g d / 2 + q``
    ``p2 = W t + c``, ``p1 = W (1 + t cot beta) + c_a (t - cot beta)``,
    ``p0 = W cot beta + c + c_a (1 + t cot beta)``.
    """
    t, cot_b, cos_a, sin_a = terms
    W = 0.5 * soil.density * soil.gravity * depth + surcharge  # gamma g d / 2 + q, Pa
    c, ca = soil.cohesion, soil.adhesion
    p2 = W * t + c
    p1 = W * (1.0 + t * cot_b) + ca * (t - cot_b)
    p0 = W * cot_b + c + ca * (1.0 + t * cot_b)
    return soil.b * depth, (p2, p1, p0), (sin_a + t * cos_a, cos_a - t * sin_a)


def _fee_defaults(soil: FEESoil, depth, surcharge):
    return (soil.h if depth is None else jnp.asarray(depth)), (soil.surcharge if surcharge is None else jnp.asarray(surcharge))


def _fee_min_cot(soil: FEESoil, depth, surcharge, terms):
    """``x* = cot(rho*)`` of the failure plane that minimises the force, exactly.

    In ``u = A1 x + A0`` (``= Den (1 + x t) > 0``) the force is
    ``b d (alpha u + beta + gamma / u)`` with ``alpha = p2 / A1^2`` and
    ``gamma = P(-A0 / A1)``; for ``alpha, gamma > 0`` its minimum is at
    ``u* = sqrt(gamma / alpha)``. Otherwise (no cohesion and no friction) the
    force only grows with ``u``, so the smallest admissible ``u`` (the steepest
    failure plane) wins. The result is clipped to :data:`FEE_ANGLE_RANGE`.
    Smooth in every leaf inside that range: the minimum needs no smoothing.
    """
    _, (p2, p1, p0), (A1, A0) = _fee_rational(soil, depth, surcharge, terms)
    r = A0 / A1
    alpha = p2 / (A1 * A1)
    gamma = (p2 * r - p1) * r + p0
    ok = (alpha > 0) & (gamma > 0)
    u = jnp.sqrt(jnp.where(ok, gamma, 1.0) / jnp.where(ok, alpha, 1.0))
    # Python floats (weakly typed) so that a float32 soil stays float32
    x_lo, x_hi = float(1.0 / np.tan(FEE_ANGLE_RANGE[1])), float(1.0 / np.tan(FEE_ANGLE_RANGE[0]))
    x = jnp.where(ok, (u - A0) / A1, x_lo)
    return jnp.clip(x, x_lo, x_hi)


def fee_failure_angle(soil: FEESoil, depth=None, surcharge=None):
    """The failure-plane angle rho that minimises the FEE force, rad.

    Exact, in closed form (see :func:`_fee_min_cot`: in ``cot rho`` the force is
    a quadratic over a linear function), clipped to :data:`FEE_ANGLE_RANGE`
    (1-88 deg). The minimiser is a smooth function of every leaf, so the force
    at it is differentiable without a smoothed minimum.

    Args:
        depth: cut depth d, m (default ``soil.h``).
        surcharge: q, Pa (default ``soil.surcharge``, i.e. an empty bucket).
    """
    depth, surcharge = _fee_defaults(soil, depth, surcharge)
    x = _fee_min_cot(soil, depth, surcharge, _fee_leaf_terms(soil))
    return jnp.arctan2(1.0, x)


def fee_factors(soil: FEESoil, rho):
    """McKyes' factors ``(N_gamma, N_c, N_q, N_ca)`` at failure angle ``rho`` (rad), dimensionless.

    ``Den = cos(beta + delta) + sin(beta + delta) cot(rho + phi)``,
    ``N_gamma = (cot beta + cot rho) / (2 Den)``, ``N_c = (1 + cot rho cot(rho + phi)) / Den``,
    ``N_q = (cot beta + cot rho) / Den``, ``N_ca = (1 - cot beta cot(rho + phi)) / Den``.
    """
    tan_phi, cot_b, cos_a, sin_a = _fee_leaf_terms(soil)
    s, c = sincos(jnp.asarray(rho))
    cot_rho = c / s
    cot_rp = (cot_rho - tan_phi) / (1.0 + cot_rho * tan_phi)
    den = cos_a + sin_a * cot_rp
    n_q = (cot_b + cot_rho) / den
    return 0.5 * n_q, (1.0 + cot_rho * cot_rp) / den, n_q, (1.0 - cot_b * cot_rp) / den


def fee_force(soil: FEESoil, depth=None, surcharge=None, rho=None):
    """The FEE force on the blade and McKyes' components ``(F, F_h, F_v)``, N.

    ``F = w (gamma g d^2 N_gamma + c d N_c + q d N_q + c_a d N_ca)`` with
    ``w = soil.b``, ``gamma g = density * gravity``; ``F_h = F sin(beta + delta)``
    (horizontal, against the motion) and ``F_v = F cos(beta + delta)``.

    Without ``rho`` F is the exact minimum over the failure angle
    (:func:`fee_failure_angle`: one square root, no search); with ``rho`` (rad)
    F is evaluated at that angle.

    Args:
        depth: cut depth d, m (default ``soil.h``).
        surcharge: q, Pa (default ``soil.surcharge``).
        rho: failure-plane angle, rad (default: the minimiser).
    """
    depth, surcharge = _fee_defaults(soil, depth, surcharge)
    terms = _fee_leaf_terms(soil)
    if rho is None:
        x = _fee_min_cot(soil, depth, surcharge, terms)
    else:
        s, c = sincos(jnp.asarray(rho))
        x = c / s
    bd, (p2, p1, p0), (A1, A0) = _fee_rational(soil, depth, surcharge, terms)
    F = bd * ((p2 * x + p1) * x + p0) / (A1 * x + A0)
    _, _, cos_a, sin_a = terms
    return F, F * sin_a, F * cos_a


def fee_surcharge(soil: FEESoil, cut_length, contact: SoilContact):
    """Surcharge on the failure wedge, Pa: ``q0 + density g V_s / (b h)``.

    The soil already in the bucket rests on the wedge in front of the blade;
    its weight ``density g V_s`` is spread over a strip as wide as the cut and as
    long as the cut is deep (``b h``), so the surcharge grows with the fill as
    eq. (86)'s filling term does and stops growing when the bucket is full.
    """
    return soil.surcharge + soil.density * soil.gravity * soil_volume(soil, cut_length, contact) / (soil.b * soil.h)


# ----------------------------------------------------------------------------- Zelenin


def zelenin_force(soil: ZeleninSoil, depth=None):
    """Zelenin's cutting resistance ``P = 10 C h^1.35 (1 + 2.6 b)(1 + 0.0075 alpha) z``, N.

    The formula is empirical with mixed units: h in cm (``100 * depth``), b in
    m, alpha in degrees (``cutting_angle`` converted from rad); P comes out in
    N (the original formula gives kgf without the factor 10, about 9.81 N/kgf).

    Args:
        depth: cut depth, m (default ``soil.h``).
    """
    h_cm = 100.0 * jnp.asarray(soil.h if depth is None else depth)
    alpha_deg = jnp.asarray(soil.cutting_angle) * (180.0 / np.pi)
    return 10.0 * soil.blow_count * h_cm**1.35 * (1.0 + 2.6 * soil.b) * (1.0 + 0.0075 * alpha_deg) * soil.edge_factor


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


def soil_volume(soil: Soil, cut_length, contact: SoilContact):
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


def bucket_fill(soil: Soil, cut_length, contact: SoilContact):
    """Fill fraction ``V_s / V_b`` in [0, 1] (dimensionless)."""
    return soil_volume(soil, cut_length, contact) / soil.V_b


def payload_mass(soil: Soil, contact: SoilContact, cut_length):
    """Mass of the soil in the bucket, kg: ``density * V_s`` if ``contact.payload``
    else 0 (the paper keeps the bucket mass constant). Pass it as ``payload_mass``
    to :mod:`exdyn_jax.dynamics`, which puts it at G4."""
    m = soil.density * soil_volume(soil, cut_length, contact)
    return m if contact.payload else 0.0 * m


# ----------------------------------------------------------------------------- force


def resistance_magnitude(soil: Soil, cut_length, contact: SoilContact):
    """Magnitude of the resistance while engaged, N, for any soil model.

    * :class:`AlekseevaSoil`, eq. (86):
      ``F_r = k_p [k_s b h + mu N + eps (1 + V_s/V_b) b h sum(dx)]`` - cutting,
      friction and filling terms. ``V_s`` is :func:`soil_volume` (capped); the
      last factor ``b h sum(dx)`` is the uncapped swept volume, as printed, so
      the filling term keeps growing if the stroke continues past a full bucket.
    * :class:`FEESoil`: :func:`fee_force` at depth ``h`` under the surcharge
      :func:`fee_surcharge` (grows with the soil in the bucket, capped with it).
    * :class:`ZeleninSoil`: :func:`zelenin_force` at depth ``h``; cutting only,
      independent of the cut length.
    * :class:`MixedSoil`: ``sum_k weights[k] F_r_k`` over its three members.

    :func:`tip_force` multiplies by the engagement.
    """
    cut_length = jnp.asarray(cut_length)
    if isinstance(soil, AlekseevaSoil):
        bh = soil.b * soil.h
        fill = soil_volume(soil, cut_length, contact) / soil.V_b
        return soil.k_p * (soil.k_s * bh + soil.mu * soil.N + soil.eps * (1.0 + fill) * bh * cut_length)
    if isinstance(soil, FEESoil):
        return fee_force(soil, soil.h, fee_surcharge(soil, cut_length, contact))[0]
    if isinstance(soil, ZeleninSoil):
        return zelenin_force(soil) + jnp.zeros_like(cut_length)
    if isinstance(soil, MixedSoil):
        w = jnp.asarray(soil.weights)
        return (
            w[..., 0] * resistance_magnitude(soil.alekseeva, cut_length, contact)
            + w[..., 1] * resistance_magnitude(soil.fee, cut_length, contact)
            + w[..., 2] * resistance_magnitude(soil.zelenin, cut_length, contact)
        )
    soil_model_name(soil)  # raises, naming the type
    raise AssertionError("unreachable")


def force_components(soil: Soil, F_r):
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


def tip_force(soil: Soil, contact: SoilContact, tip_pos, tip_vel, cut_length):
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


def tip_force_xz(soil: Soil, contact: SoilContact, tip_z, tip_vx, tip_vz, cut_length):
    """:func:`tip_force` on scalars: returns ``(fx, fz)``, N (for the simulator's
    inner loop, where a batch is a tuple of ``(B,)`` arrays)."""
    F_r = resistance_magnitude(soil, cut_length, contact)
    e = engagement(contact, tip_z)
    # regularised unit vector against the motion: |u| = |v| / sqrt(|v|^2 + vs^2) < 1
    inv = inv_sqrt(tip_vx * tip_vx + tip_vz * tip_vz + contact.velocity_scale**2)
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


def soil_force(machine: Machine, soil: Soil, contact: SoilContact, q, qd, cut_length):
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
    """The combinations that force data can identify (``docs/soil-models.md``).

    Eq. (86) is linear in ``k_p k_s`` (N/m^2), ``k_p mu N`` (N) and ``k_p eps``
    (N/m^3) once b, h, V_b and the cut length are known; the individual factors
    are not separately identifiable. Keys ``"k_p_k_s"``, ``"k_p_mu_N"``,
    ``"k_p_eps"``. Alekseeva soils only.
    """
    if not isinstance(soil, AlekseevaSoil):
        raise TypeError(f"identifiable_products needs an AlekseevaSoil, got {type(soil).__name__} ({soil_model_name(soil)} model)")
    return {
        "k_p_k_s": soil.k_p * soil.k_s,
        "k_p_mu_N": soil.k_p * soil.mu * soil.N,
        "k_p_eps": soil.k_p * soil.eps,
    }
