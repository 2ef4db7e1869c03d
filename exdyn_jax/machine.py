"""Machine parameters: the excavator as a pytree of numbers.

A :class:`Machine` holds everything the model needs about one excavator: the DH
link lengths, the mass properties of boom, arm and bucket, the pin geometry of
the three hydraulic rams and the bucket four-bar, ram bores and stroke limits,
joint limits, friction, the swing drive and the hydraulic drive's parameters
(:class:`Hydraulics`, ``docs/hydraulics.md``). Every number is a pytree leaf, so a
batch of machines is a ``Machine`` whose leaves carry a leading batch axis, and
``jax.grad`` can differentiate with respect to any of them.

Arrays of length 3 are ordered boom, arm, bucket (joints theta2, theta3, theta4).
All values are SI: m, kg, kg m^2, rad, N, Pa, N m s/rad.

The default machine :func:`koivo1996` is the paper's excavator exactly as
``docs/machine-koivo1996.md`` specifies it. Machines load from and save to TOML
(and JSON) with :func:`load_machine` / :func:`save_machine`; every load is
validated by :func:`validate_machine`, which names the offending field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

from exdyn_jax._io import atomic_write_text
from exdyn_jax._pytree import pytree_dataclass, static_field


__all__ = [
    "MachineError",
    "Links",
    "Linkage",
    "Rams",
    "Joints",
    "Friction",
    "Swing",
    "Hydraulics",
    "Machine",
    "koivo1996",
    "koivo1996_hydraulics",
    "KOIVO1996_PUMP_FLOW",
    "koivo1996_centroidal",
    "PRESETS",
    "preset",
    "validate_machine",
    "machine_to_dict",
    "machine_from_dict",
    "save_machine",
    "load_machine",
]


class MachineError(ValueError):
    """A machine description is invalid; the message names the field (and file)."""


@pytree_dataclass
class Links:
    """Mass properties and DH lengths of the digging chain.

    Attributes:
        a1: DH offset from the swing axis to the boom foot O1, m. Scalar.
        length: ``(3,)`` DH lengths a2, a3, a4 (O1O2, O2O3, O3O4), m.
        mass: ``(3,)`` link masses m2, m3, m4, kg.
        inertia_zz: ``(3,)`` centroidal moments of inertia about the joint-axis
            direction z_i (the planar inertias of eq. 18), kg m^2.
        inertia_xx: ``(3,)`` centroidal moments about x_i (along the link), kg m^2.
        inertia_yy: ``(3,)`` centroidal moments about y_i, kg m^2.
        com_distance: ``(3,)`` L_O1G2, L_O2G3, L_O3G4: distance of each centre of
            mass from the link's proximal joint, m.
        com_angle: ``(3,)`` sigma9, sigma5, sigma4: signed angle of the centre of
            mass from the link line O_{i-1} -> O_i, rad.
    """

    a1: Any
    length: Any
    mass: Any
    inertia_zz: Any
    inertia_xx: Any
    inertia_yy: Any
    com_distance: Any
    com_angle: Any


@pytree_dataclass
class Linkage:
    """Pin geometry of the rams and the bucket four-bar (Appendix IV names).

    Points are in the x0-z0 plane relative to the boom foot A = O1; C = O2 is the
    boom-arm pin, D = O3 the arm-bucket pin. All lengths m, angles rad.

    Attributes:
        d_AB, sigma11: boom-ram rod pin ``B = pol(d_AB, theta2 + sigma11)``.
        d_AH, d_EH: boom-ram base pin ``E = (d_EH, -d_AH)`` on the upper structure.
        d_AI, sigma10: arm-ram base pin ``I = pol(d_AI, theta2 + sigma10)``.
        d_CF, sigma8: arm-ram rod pin ``F = C + pol(d_CF, theta23 + sigma8)``.
        d_CJ, sigma7: bucket-ram base pin ``J = C + pol(d_CJ, theta23 + sigma7)``.
        d_CL, sigma6: four-bar pivot on the arm ``L = C + pol(d_CL, theta23 + sigma6)``.
        d_DP, phi_P: four-bar pin on the bucket ``P = D + pol(d_DP, theta234 + phi_P)``.
        l_LK, l_PK: lengths of the massless links L-K and P-K; K is the bucket-ram
            rod pin.
    """

    d_AB: Any
    sigma11: Any
    d_AH: Any
    d_EH: Any
    d_AI: Any
    sigma10: Any
    d_CF: Any
    sigma8: Any
    d_CJ: Any
    sigma7: Any
    d_CL: Any
    sigma6: Any
    d_DP: Any
    phi_P: Any
    l_LK: Any
    l_PK: Any


@pytree_dataclass
class Rams:
    """Hydraulic cylinders: bores, strokes and the relief pressure.

    Attributes:
        bore: ``(3,)`` piston diameters, m.
        rod: ``(3,)`` rod diameters, m.
        count: ``(3,)`` number of cylinders acting in parallel (the boom has two).
        relief_pressure: relief-valve pressure, Pa. Scalar.
        length_min, length_max: ``(3,)`` pin-to-pin length limits (end stops), m.
    """

    bore: Any
    rod: Any
    count: Any
    relief_pressure: Any
    length_min: Any
    length_max: Any

    @property
    def head_area(self):
        """``(3,)`` total piston (head-side) area, m^2."""
        return self.count * (math.pi / 4.0) * self.bore**2

    @property
    def rod_area(self):
        """``(3,)`` total annulus (rod-side) area, m^2."""
        return self.count * (math.pi / 4.0) * (self.bore**2 - self.rod**2)

    @property
    def force_push(self):
        """``(3,)`` largest extending force, N (relief pressure on the head side)."""
        return self.relief_pressure * self.head_area

    @property
    def force_pull(self):
        """``(3,)`` largest retracting force magnitude, N (relief on the rod side)."""
        return self.relief_pressure * self.rod_area


@pytree_dataclass
class Joints:
    """Joint limits of the digging joints, rad. ``lower``/``upper``: ``(3,)``."""

    lower: Any
    upper: Any


@pytree_dataclass
class Friction:
    """Joint friction ``B(qd) = viscous * qd + coulomb * tanh(qd / velocity_scale)``.

    Attributes:
        viscous: ``(3,)`` N m s/rad.
        coulomb: ``(3,)`` N m.
        velocity_scale: smoothing rate of the Coulomb term, rad/s. Scalar.
    """

    viscous: Any
    coulomb: Any
    velocity_scale: Any


@pytree_dataclass
class Swing:
    """The upper structure and its swing drive (full model only).

    Attributes:
        inertia: moment of inertia of the upper structure about the swing axis, kg m^2.
        mass: mass of the upper structure, kg (its centre of mass is on the axis).
        torque_limit: swing-motor torque limit, N m.
        viscous: swing viscous friction, N m s/rad.
    """

    inertia: Any
    mass: Any
    torque_limit: Any
    viscous: Any


@pytree_dataclass
class Hydraulics:
    """The hydraulic drive of the three rams in its reference configuration
    (``docs/hydraulics.md``; the equations are in :mod:`exdyn_jax.hydraulics`),
    and its extensions, off by default.

    Scalars unless marked ``(3,)`` (boom, arm, bucket). Pressures are absolute, Pa.

    Attributes:
        supply_pressure: ``p_s``, the pressure-compensated pump's pressure, Pa.
        tank_pressure: ``p_t``, the return line's pressure, Pa.
        bulk_modulus: ``beta``, effective bulk modulus of oil, hoses and steel, Pa.
        valve_rated_flow: ``(3,)`` ``Q_rated``, a metering land's flow at
            ``valve_rated_drop``, m^3/s.
        valve_rated_drop: ``dp_rated``, per metering land, Pa.
        laminar_drop: ``dp_lam``, below which the orifice law turns linear, Pa.
        spool_time_constant: ``(3,)`` ``tau_v``, the spool's first-order lag, s.
        dead_volume_head, dead_volume_rod: ``(3,)`` ``V_h0``, ``V_r0``, each
            chamber's volume at its stroke end, hoses included, m^3 (the boom's
            two cylinders together).
        leakage: ``(3,)`` ``C_leak``, internal leakage across the piston, m^3/(s Pa).
        relief_overpressure: ``dp_relief``: a port relief passes ``Q_rated`` at
            ``rams.relief_pressure + dp_relief + ramp_smoothing / 2``, Pa.
        makeup_underpressure: ``dp_makeup``: a make-up valve passes ``Q_rated`` at
            ``dp_makeup + ramp_smoothing / 2`` below tank pressure, Pa.
        ramp_smoothing: ``d_s``, width of the relief and make-up ramps, Pa.
        end_stop_stiffness: ``(3,)`` ``k_e``, the stroke-end cushions, N/m.
        end_stop_damping: ``(3,)`` ``c_e``, N s/m.
        end_stop_smoothing: ``d_e``, width of the end stops' ramp, m.
        pump_flow: ``Q_pump``, the pump's largest flow, m^3/s; used only with
            ``flow_sharing``.
        flow_sharing: static: the pump's flow is limited to ``pump_flow`` and
            shared by the three valves (an extension; ``False``, the default, is
            the reference configuration's ideal supply).
    """

    supply_pressure: Any
    tank_pressure: Any
    bulk_modulus: Any
    valve_rated_flow: Any
    valve_rated_drop: Any
    laminar_drop: Any
    spool_time_constant: Any
    dead_volume_head: Any
    dead_volume_rod: Any
    leakage: Any
    relief_overpressure: Any
    makeup_underpressure: Any
    ramp_smoothing: Any
    end_stop_stiffness: Any
    end_stop_damping: Any
    end_stop_smoothing: Any
    pump_flow: Any = dataclasses.field(default_factory=lambda: _arr(KOIVO1996_PUMP_FLOW))
    flow_sharing: bool = static_field(default=False)


#: The ``koivo1996`` pump's flow, m^3/s (210 L/min; ``docs/hydraulics.md``).
KOIVO1996_PUMP_FLOW = 3.5e-3


def koivo1996_hydraulics() -> Hydraulics:
    """The reference drive of the ``koivo1996`` machine (``docs/hydraulics.md``)."""
    return Hydraulics(
        supply_pressure=_arr(30e6),
        tank_pressure=_arr(0.5e6),
        bulk_modulus=_arr(1.0e9),
        valve_rated_flow=_arr([1.5e-3, 1.25e-3, 0.85e-3]),
        valve_rated_drop=_arr(3.5e6),
        laminar_drop=_arr(0.2e6),
        spool_time_constant=_arr([0.01, 0.01, 0.01]),
        dead_volume_head=_arr([2.0e-3, 1.5e-3, 1.0e-3]),
        dead_volume_rod=_arr([2.0e-3, 1.5e-3, 1.0e-3]),
        leakage=_arr([0.0, 0.0, 0.0]),
        relief_overpressure=_arr(1.0e6),
        makeup_underpressure=_arr(0.5e6),
        ramp_smoothing=_arr(0.05e6),
        end_stop_stiffness=_arr([2e8, 1e8, 1e8]),
        end_stop_damping=_arr([2e6, 1e6, 1e6]),
        end_stop_smoothing=_arr(1e-3),
        pump_flow=_arr(KOIVO1996_PUMP_FLOW),
        flow_sharing=False,
    )


@pytree_dataclass
class Machine:
    """One excavator: links, linkage, rams, joint limits, friction, swing, gravity
    and the hydraulic drive.

    ``gravity`` is the magnitude of g (m/s^2), acting along -z0.
    ``hydraulics`` is used only by the hydraulic plant (:mod:`exdyn_jax.hydraulics`);
    the paper's force-driven model ignores it. ``name`` is static metadata.
    """

    links: Links
    linkage: Linkage
    rams: Rams
    joints: Joints
    friction: Friction
    swing: Swing
    gravity: Any
    hydraulics: Hydraulics = dataclasses.field(default_factory=lambda: koivo1996_hydraulics())
    name: str = static_field(default="custom")

    def astype(self, dtype) -> "Machine":
        """The same machine with every leaf cast to ``dtype`` (e.g. ``jnp.float32``)."""
        return jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x, dtype), self)


_SECTIONS: dict[str, type] = {
    "links": Links,
    "linkage": Linkage,
    "rams": Rams,
    "joints": Joints,
    "friction": Friction,
    "swing": Swing,
    "hydraulics": Hydraulics,
}
#: sections a file may leave out: they take these defaults (and the loader says so)
_DEFAULT_SECTIONS = {"hydraulics": lambda: koivo1996_hydraulics()}
#: keys a section's table may leave out: they take the dataclass's defaults, silently
_OPTIONAL_KEYS = {"hydraulics": {"pump_flow", "flow_sharing"}}
#: static switches, true or false in a file; every other key is a number or a list of numbers
_SWITCHES = {"hydraulics": {"flow_sharing"}}
_VECTOR_FIELDS = {
    "links": {"length", "mass", "inertia_zz", "inertia_xx", "inertia_yy", "com_distance", "com_angle"},
    "rams": {"bore", "rod", "count", "length_min", "length_max"},
    "joints": {"lower", "upper"},
    "friction": {"viscous", "coulomb"},
    "hydraulics": {"valve_rated_flow", "spool_time_constant", "dead_volume_head", "dead_volume_rod", "leakage",
                   "end_stop_stiffness", "end_stop_damping"},
}


def _arr(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def koivo1996() -> Machine:
    """The paper's excavator (Koivo et al. 1996, App. IV) as completed in
    ``docs/machine-koivo1996.md``. Inertias are the printed values read as
    centroidal, as eq. (18) uses them."""
    izz = _arr([14250.6, 727.7, 224.6])
    links = Links(
        a1=_arr(0.05),
        length=_arr([5.16, 2.59, 1.33]),
        mass=_arr([1566.0, 735.0, 432.0]),
        inertia_zz=izz,
        inertia_xx=0.1 * izz,
        inertia_yy=izz.copy(),
        com_distance=_arr([2.50, 0.37, 0.65]),
        com_angle=_arr([0.20, 0.3316, 0.3933]),
    )
    linkage = Linkage(
        d_AB=_arr(2.71), sigma11=_arr(0.4957), d_AH=_arr(0.56), d_EH=_arr(0.42),
        d_AI=_arr(2.60), sigma10=_arr(0.4782), d_CF=_arr(0.77), sigma8=_arr(2.7105),
        d_CJ=_arr(0.63), sigma7=_arr(1.4661), d_CL=_arr(2.23), sigma6=_arr(0.1536),
        d_DP=_arr(0.50), phi_P=_arr(1.10), l_LK=_arr(0.70), l_PK=_arr(0.80),
    )
    rams = Rams(
        bore=_arr([0.110, 0.115, 0.100]),
        rod=_arr([0.075, 0.080, 0.070]),
        count=_arr([2.0, 1.0, 1.0]),
        relief_pressure=_arr(32e6),
        length_min=_arr([2.132, 2.461, 1.913]),
        length_max=_arr([3.270, 3.812, 2.843]),
    )
    joints = Joints(lower=_arr([-0.90, -2.70, -2.00]), upper=_arr([1.00, -0.50, 0.50]))
    friction = Friction(
        viscous=_arr([2000.0, 1200.0, 300.0]),
        coulomb=_arr([1200.0, 800.0, 200.0]),
        velocity_scale=_arr(0.01),
    )
    swing = Swing(inertia=_arr(40000.0), mass=_arr(7000.0), torque_limit=_arr(45e3), viscous=_arr(8000.0))
    return Machine(links, linkage, rams, joints, friction, swing, gravity=_arr(9.81), hydraulics=koivo1996_hydraulics(),
                   name="koivo1996")


def koivo1996_centroidal() -> Machine:
    """The default machine with the other reading of App. IV's inertias.

    The printed I02 = 14 250.6 kg m^2 is too large to be centroidal for a 5.16 m
    boom; it matches an inertia about the proximal joint. This preset takes all
    three printed values as being about the proximal joint axis and moves them to
    the centre of mass: ``I_G = I_printed - m L_com^2`` (boom 4463.1, arm 627.1,
    bucket 42.1 kg m^2). The 3-D moments keep the ratios of :func:`koivo1996`.
    """
    base = koivo1996()
    lk = base.links
    izz = lk.inertia_zz - lk.mass * lk.com_distance**2
    links = dataclasses.replace(lk, inertia_zz=izz, inertia_xx=0.1 * izz, inertia_yy=izz.copy())
    return dataclasses.replace(base, links=links, name="koivo1996_centroidal")


PRESETS = {"koivo1996": koivo1996, "koivo1996_centroidal": koivo1996_centroidal}


def preset(name: str) -> Machine:
    """A preset machine by name (``koivo1996`` or ``koivo1996_centroidal``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise MachineError(f"unknown machine preset {name!r}; known: {', '.join(PRESETS)}") from None


# ----------------------------------------------------------------------------- validation


def _four_bar_gap(linkage_vals: dict[str, float], a3: float, theta4: np.ndarray) -> np.ndarray:
    """How far the four-bar is from failing to assemble, per theta4 (m, > 0 assembles).

    The four-bar O3-L-K-P lives in the arm frame (x along O2->O3), so it depends
    on theta4 only: ``|P - L|`` must lie between ``|l_LK - l_PK|`` and ``l_LK + l_PK``.
    """
    g = linkage_vals
    L = g["d_CL"] * np.array([np.cos(g["sigma6"]), np.sin(g["sigma6"])])
    ang = theta4 + g["phi_P"]
    P = np.stack([a3 + g["d_DP"] * np.cos(ang), g["d_DP"] * np.sin(ang)], axis=-1)
    dist = np.linalg.norm(P - L, axis=-1)
    return np.minimum(g["l_LK"] + g["l_PK"] - dist, dist - abs(g["l_LK"] - g["l_PK"]))


def validate_machine(machine: Machine, source: str | None = None) -> Machine:
    """Check a machine and return it unchanged, or raise :class:`MachineError`.

    Checks: every leaf finite with the right shape; positive masses, inertias,
    lengths, bores and relief pressure; the drive's pressures, flows, volumes,
    time constants, ramp widths and pump flow positive (tank pressure, leakage and end-stop
    damping non-negative) with the tank below the supply pressure, ``flow_sharing`` a
    boolean; the principal moments of each link form a
    physical inertia (triangle inequality); rod smaller than bore; lower limit
    below upper limit for joints and ram lengths; the bucket four-bar assembles
    over the whole theta4 range. The message names the field as
    ``section.field[index]`` and, when given, the ``source`` file.
    """
    where = f"{source}: " if source else ""

    def fail(field: str, msg: str):
        raise MachineError(f"{where}{field}: {msg}")

    vals: dict[str, dict[str, np.ndarray]] = {}
    for sec, cls in _SECTIONS.items():
        obj = getattr(machine, sec)
        vals[sec] = {}
        for f in dataclasses.fields(cls):
            if f.name in _SWITCHES.get(sec, ()):
                v = getattr(obj, f.name)
                if not isinstance(v, (bool, np.bool_)):
                    fail(f"{sec}.{f.name}", f"must be true or false, got {v!r}")
                continue
            v = np.asarray(getattr(obj, f.name), dtype=np.float64)
            want = (3,) if f.name in _VECTOR_FIELDS.get(sec, ()) else ()
            if v.shape != want:
                fail(f"{sec}.{f.name}", f"expected shape {want or 'scalar'}, got {v.shape}")
            bad = np.flatnonzero(~np.isfinite(np.atleast_1d(v)))
            if bad.size:
                idx = f"[{bad[0]}]" if want else ""
                fail(f"{sec}.{f.name}{idx}", f"must be finite, got {np.atleast_1d(v)[bad[0]]}")
            vals[sec][f.name] = v
    g = np.asarray(machine.gravity, dtype=np.float64)
    if g.shape != () or not np.isfinite(g) or g <= 0:
        fail("gravity", f"must be a positive finite magnitude (m/s^2), got {g}")

    def positive(sec: str, name: str, allow_zero: bool = False):
        v = np.atleast_1d(vals[sec][name])
        bad = np.flatnonzero(v < 0 if allow_zero else v <= 0)
        if bad.size:
            idx = f"[{bad[0]}]" if vals[sec][name].ndim else ""
            kind = "non-negative" if allow_zero else "positive"
            fail(f"{sec}.{name}{idx}", f"must be {kind}, got {v[bad[0]]}")

    for name in ("length", "mass", "inertia_zz", "inertia_xx", "inertia_yy"):
        positive("links", name)
    positive("links", "a1", allow_zero=True)
    positive("links", "com_distance", allow_zero=True)
    lk = vals["links"]
    for i in range(3):
        ixx, iyy, izz = lk["inertia_xx"][i], lk["inertia_yy"][i], lk["inertia_zz"][i]
        if ixx + iyy < izz or iyy + izz < ixx or izz + ixx < iyy:
            fail(f"links.inertia_xx/inertia_yy/inertia_zz[{i}]", f"principal moments ({ixx}, {iyy}, {izz}) violate the triangle inequality")
    for name in ("d_AB", "d_AI", "d_CF", "d_CJ", "d_CL", "d_DP", "l_LK", "l_PK"):
        positive("linkage", name)
    for name in ("bore", "rod", "count", "relief_pressure", "length_min", "length_max"):
        positive("rams", name)
    rm = vals["rams"]
    bad = np.flatnonzero(rm["rod"] >= rm["bore"])
    if bad.size:
        fail(f"rams.rod[{bad[0]}]", f"rod diameter {rm['rod'][bad[0]]} must be smaller than the bore {rm['bore'][bad[0]]}")
    for sec, lo, hi in (("joints", "lower", "upper"), ("rams", "length_min", "length_max")):
        bad = np.flatnonzero(vals[sec][lo] >= vals[sec][hi])
        if bad.size:
            i = bad[0]
            fail(f"{sec}.{lo}[{i}]", f"inverted limits: {lo} {vals[sec][lo][i]} >= {hi} {vals[sec][hi][i]}")
    for name in ("viscous", "coulomb"):
        positive("friction", name, allow_zero=True)
    positive("friction", "velocity_scale")
    for name in ("inertia", "mass", "torque_limit"):
        positive("swing", name)
    positive("swing", "viscous", allow_zero=True)
    # the drive: positive where a law divides by it or takes its root; leakage,
    # tank pressure and the end stops' damping may be zero
    for name in ("supply_pressure", "bulk_modulus", "valve_rated_flow", "valve_rated_drop", "laminar_drop",
                 "spool_time_constant", "dead_volume_head", "dead_volume_rod", "relief_overpressure",
                 "makeup_underpressure", "ramp_smoothing", "end_stop_stiffness", "end_stop_smoothing", "pump_flow"):
        positive("hydraulics", name)
    for name in ("tank_pressure", "leakage", "end_stop_damping"):
        positive("hydraulics", name, allow_zero=True)
    hy = vals["hydraulics"]
    if hy["tank_pressure"] >= hy["supply_pressure"]:
        fail("hydraulics.tank_pressure", f"must be below the supply pressure {hy['supply_pressure']}, got {hy['tank_pressure']}")

    theta4 = np.linspace(vals["joints"]["lower"][2], vals["joints"]["upper"][2], 401)
    gap = _four_bar_gap(vals["linkage"], float(lk["length"][1]), theta4)
    if np.any(gap <= 0):
        t = theta4[np.argmax(gap <= 0)]
        fail(
            "linkage.l_LK/l_PK",
            f"the bucket four-bar cannot assemble at theta4 = {t:.4f} rad (inside the joint range "
            f"[{theta4[0]:.4f}, {theta4[-1]:.4f}]): |P-L| is outside [|l_LK - l_PK|, l_LK + l_PK]",
        )
    return machine


# ----------------------------------------------------------------------------- dict / file io


def machine_to_dict(machine: Machine) -> dict[str, Any]:
    """Plain nested dict of Python floats and lists (the TOML/JSON layout)."""
    out: dict[str, Any] = {"name": machine.name, "gravity": float(np.asarray(machine.gravity))}
    for sec, cls in _SECTIONS.items():
        obj = getattr(machine, sec)
        out[sec] = {f.name: bool(getattr(obj, f.name)) if f.name in _SWITCHES.get(sec, ())
                    else np.asarray(getattr(obj, f.name), dtype=np.float64).tolist() for f in dataclasses.fields(cls)}
    return out


def machine_from_dict(data: dict[str, Any], source: str | None = None) -> Machine:
    """Build and validate a machine from the nested-dict layout.

    Unknown or missing sections and keys raise :class:`MachineError` naming them,
    except a missing ``hydraulics`` section: it takes the ``koivo1996`` drive
    (:func:`koivo1996_hydraulics`) with a :class:`UserWarning` that says so; and
    the drive's extension keys (``pump_flow``, ``flow_sharing``), which may be
    left out silently and take their defaults. ``flow_sharing`` is a boolean.
    """
    where = f"{source}: " if source else ""
    if not isinstance(data, dict):
        raise MachineError(f"{where}machine description must be a table/object")
    known_top = {"name", "gravity", *_SECTIONS}
    unknown = sorted(set(data) - known_top)
    if unknown:
        raise MachineError(f"{where}unknown key {unknown[0]!r} (known: {', '.join(sorted(known_top))})")
    for key in ("gravity", *_SECTIONS):
        if key not in data and key not in _DEFAULT_SECTIONS:
            raise MachineError(f"{where}missing key {key!r}")
    parts = {}
    for sec, cls in _SECTIONS.items():
        if sec not in data:
            warnings.warn(f"{where}no [{sec}] table: using the koivo1996 defaults (docs/hydraulics.md)",
                          UserWarning, stacklevel=2)
            parts[sec] = _DEFAULT_SECTIONS[sec]()
            continue
        table = data[sec]
        if not isinstance(table, dict):
            raise MachineError(f"{where}{sec}: must be a table")
        names = [f.name for f in dataclasses.fields(cls)]
        extra = sorted(set(table) - set(names))
        if extra:
            raise MachineError(f"{where}{sec}.{extra[0]}: unknown key (known: {', '.join(names)})")
        optional = _OPTIONAL_KEYS.get(sec, set())
        missing = [n for n in names if n not in table and n not in optional]
        if missing:
            raise MachineError(f"{where}{sec}.{missing[0]}: missing key")
        fields = {}
        for n in names:
            if n not in table:
                continue
            if n in _SWITCHES.get(sec, ()):
                if not isinstance(table[n], bool):
                    raise MachineError(f"{where}{sec}.{n}: must be true or false, got {table[n]!r}")
                fields[n] = table[n]
                continue
            try:
                fields[n] = _arr(table[n])
            except (TypeError, ValueError):
                raise MachineError(f"{where}{sec}.{n}: not a number or list of numbers: {table[n]!r}") from None
        parts[sec] = cls(**fields)
    try:
        gravity = _arr(data["gravity"])
    except (TypeError, ValueError):
        raise MachineError(f"{where}gravity: not a number: {data['gravity']!r}") from None
    name = str(data.get("name", "custom"))
    return validate_machine(Machine(**parts, gravity=gravity, name=name), source)


def save_machine(machine: Machine, path: str | os.PathLike) -> Path:
    """Write ``machine`` as TOML (or JSON if the path ends in ``.json``), atomically."""
    import tomli_w

    path = Path(path)
    data = machine_to_dict(validate_machine(machine))
    text = json.dumps(data, indent=2) + "\n" if path.suffix.lower() == ".json" else tomli_w.dumps(data)
    atomic_write_text(path, text)
    return path


def load_machine(path: str | os.PathLike) -> Machine:
    """Read a machine from TOML (or JSON), validated; errors name the file and field.

    ``path`` may also be a preset name such as ``"koivo1996"``.
    """
    if isinstance(path, str) and path in PRESETS:
        return preset(path)
    path = Path(path)
    if not path.is_file():
        raise MachineError(f"{path}: no such file (and not a preset: {', '.join(PRESETS)})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise MachineError(f"{path}: cannot read: {exc}") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise MachineError(f"{path}: cannot parse: {exc}") from None
    return machine_from_dict(data, source=str(path))
