"""TOML files for controller gains, soils and dig plans.

Three small formats, each one table (plus optional ones), read with
:mod:`tomllib` and written atomically (:mod:`exdyn_jax._io`). Every load is
validated; a :class:`ConfigError` names the file and the field
(``gains.toml: gains.kp[1]: must be non-negative, got -3.0``).

Gains (``gains.toml``; also what ``exdyn tune`` writes)::

    [gains]
    space = "acceleration"        # or "torque": how kp/kd are read (controller.py)
    kp = [638863.0, 638863.0, 638863.0]   # 1/s^2 (acceleration) or N m/rad (torque)
    kd = [800.0, 800.0, 800.0]            # 1/s or N m s/rad
    kf = [0.0, 0.0, 0.0]                  # optional, default 0: load-force gain
    mass_offset = 0.1                     # optional: nominal-model mass offset (> -1)

    [meta]                        # optional, free-form: who/what made the gains
    source = "exdyn tune"

Soil (``soil.toml``), one of three models (SI units, angles in rad)::

    [soil]
    model = "alekseeva"  # the paper's eq. (86)
    k_p = 1.0005        # -
    k_s = 5500.0        # N/m^2
    b = 0.61            # m
    h = 0.5             # m
    mu = 0.1            # -
    N = 1.0             # N
    eps = 55000.0       # N/m^3
    V_b = 0.58          # m^3
    density = 1921.8    # kg/m^3
    direction_offset = 0.1  # rad

    [soil]
    model = "fee"       # Reece / McKyes
    phi = 0.576         # rad, [0, pi/2)
    cohesion = 500.0    # Pa
    delta = 0.366       # rad, [0, pi/2)
    adhesion = 250.0    # Pa
    surcharge = 0.0     # Pa
    rake = 1.047        # rad, (0, pi); rake + delta + phi <= 175 deg
    gravity = 9.81      # m/s^2, optional
    b = 0.61
    h = 0.5
    V_b = 0.58
    density = 1600.0
    direction_offset = 0.1

    [soil]
    model = "zelenin"
    blow_count = 2.5    # -
    cutting_angle = 0.785  # rad, (0, pi/2]
    edge_factor = 1.0   # -, optional
    b = 0.61
    h = 0.5
    V_b = 0.58
    density = 1600.0
    direction_offset = 0.1

    [soil]              # or a preset (exdyn_jax.soil_classes.PRESET_NAMES) ...
    preset = "dry_sand"
    model = "fee"       # ... optional (default "alekseeva") ...
    rake = 0.9          # ... and optional overrides of that model's fields

    [contact]           # optional; every key optional (SoilContact defaults)
    ground_height = -1.5
    sharpness = 50.0
    velocity_scale = 0.01
    mode = "smooth"     # or "hard"
    payload = false

Dig plan (``plan.toml``): one ``[plan]`` table with every
:class:`~exdyn_jax.reference.DigPlan` field (``start`` 3 numbers, ``lift`` 2,
``durations`` 5, the others scalars; m, rad, s, m^3).

All three formats reject unknown and missing keys, non-numbers (booleans
included), non-finite numbers and lists of the wrong length.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from exdyn_jax._io import atomic_write_text
from exdyn_jax.controller import SPACES, Gains
from exdyn_jax.reference import DigPlan, TrajectoryError, validate_plan
from exdyn_jax.soil import AlekseevaSoil, FEESoil, SoilContact, ZeleninSoil
from exdyn_jax.soil_classes import MIN_WEDGE, PRESET_NAMES, soil_preset

__all__ = [
    "ConfigError",
    "GainsConfig",
    "SoilConfig",
    "gains_from_dict",
    "gains_to_dict",
    "load_gains",
    "load_plan",
    "load_soil",
    "plan_from_dict",
    "plan_to_dict",
    "save_gains",
    "save_plan",
    "save_soil",
    "soil_from_dict",
    "soil_to_dict",
]


class ConfigError(ValueError):
    """A gains, soil or plan file is invalid; the message names the file and field."""


# ----------------------------------------------------------------------------- helpers


class _Checker:
    """Field checks that raise :class:`ConfigError` with ``file: table.key`` in front."""

    def __init__(self, source: str | None):
        self.where = f"{source}: " if source else ""

    def fail(self, field: str, msg: str):
        raise ConfigError(f"{self.where}{field}: {msg}")

    def table(self, data: Any, name: str) -> Mapping[str, Any]:
        if not isinstance(data, Mapping):
            self.fail(name, f"must be a table, got {type(data).__name__}")
        return data

    def keys(self, table: Mapping[str, Any], prefix: str, required: tuple[str, ...], optional: tuple[str, ...] = ()):
        known = (*required, *optional)
        for key in table:
            if key not in known:
                self.fail(f"{prefix}{key}", f"unknown key (known: {', '.join(known)})")
        for key in required:
            if key not in table:
                self.fail(f"{prefix}{key}", "missing key")

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f"not a number: {value!r}")
        v = float(value)
        if not math.isfinite(v):
            self.fail(field, f"must be finite, got {v}")
        return v

    def vector(self, value: Any, field: str, n: int) -> np.ndarray:
        if not isinstance(value, (list, tuple)):
            self.fail(field, f"must be a list of {n} numbers, got {value!r}")
        if len(value) != n:
            self.fail(field, f"must have {n} entries, got {len(value)}")
        return np.asarray([self.number(v, f"{field}[{i}]") for i, v in enumerate(value)], dtype=np.float64)

    def bounded(self, v: np.ndarray | float, field: str, *, positive: bool = False, non_negative: bool = False):
        arr = np.atleast_1d(np.asarray(v, dtype=float))
        bad = np.flatnonzero(arr <= 0) if positive else np.flatnonzero(arr < 0) if non_negative else np.array([], int)
        if bad.size:
            idx = f"[{bad[0]}]" if np.ndim(v) else ""
            kind = "positive" if positive else "non-negative"
            self.fail(f"{field}{idx}", f"must be {kind}, got {arr[bad[0]]}")


def _read_toml(path: str | os.PathLike, what: str) -> tuple[dict[str, Any], str]:
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: no such {what} file")
    if not path.is_file():
        raise ConfigError(f"{path}: not a file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a UTF-8 text file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: cannot parse TOML: {exc}") from None
    return data, str(path)


def _write_toml(path: str | os.PathLike, data: dict[str, Any]) -> Path:
    import tomli_w

    path = Path(path)
    atomic_write_text(path, tomli_w.dumps(data))
    return path


def _floats(x) -> Any:
    a = np.asarray(x, dtype=np.float64)
    return a.tolist() if a.ndim else float(a)


# ----------------------------------------------------------------------------- gains


@dataclasses.dataclass(frozen=True)
class GainsConfig:
    """A gains file: the gains, the optional mass offset and the free ``[meta]`` table.

    Attributes:
        gains: :class:`~exdyn_jax.controller.Gains`.
        mass_offset: the nominal model's mass offset, or ``None`` when the file
            gives none (use the scenario's).
        meta: the ``[meta]`` table (empty if absent).
    """

    gains: Gains
    mass_offset: float | None = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)


_GAIN_REQUIRED = ("space", "kp", "kd")
_GAIN_OPTIONAL = ("kf", "mass_offset")


def gains_from_dict(data: Mapping[str, Any], source: str | None = None) -> GainsConfig:
    """Build a :class:`GainsConfig` from the TOML layout (``{"gains": {...}, "meta": {...}}``)."""
    c = _Checker(source)
    c.table(data, "(top level)")
    c.keys(data, "", ("gains",), ("meta",))
    g = c.table(data["gains"], "gains")
    c.keys(g, "gains.", _GAIN_REQUIRED, _GAIN_OPTIONAL)
    space = g["space"]
    if space not in SPACES:
        c.fail("gains.space", f"must be one of {', '.join(repr(s) for s in SPACES)}, got {space!r}")
    vecs = {}
    for name in ("kp", "kd", "kf"):
        if name not in g:
            vecs[name] = np.zeros(3)
            continue
        v = c.vector(g[name], f"gains.{name}", 3)
        c.bounded(v, f"gains.{name}", non_negative=True)
        vecs[name] = v
    mass_offset = None
    if "mass_offset" in g:
        mass_offset = c.number(g["mass_offset"], "gains.mass_offset")
        if not mass_offset > -1.0:
            c.fail("gains.mass_offset", f"must be greater than -1 (a fraction of the link masses), got {mass_offset}")
    meta = dict(c.table(data.get("meta", {}), "meta"))
    return GainsConfig(Gains(kp=vecs["kp"], kd=vecs["kd"], kf=vecs["kf"], space=space), mass_offset, meta)


def gains_to_dict(gains: Gains, mass_offset: float | None = None, meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The TOML layout of ``gains`` (validated on the way: it must load back)."""
    table: dict[str, Any] = {
        "space": gains.space,
        "kp": _floats(np.broadcast_to(np.asarray(gains.kp, float), (3,))),
        "kd": _floats(np.broadcast_to(np.asarray(gains.kd, float), (3,))),
        "kf": _floats(np.broadcast_to(np.asarray(gains.kf, float), (3,))),
    }
    if mass_offset is not None:
        table["mass_offset"] = float(mass_offset)
    data: dict[str, Any] = {"gains": table}
    if meta:
        data["meta"] = dict(meta)
    gains_from_dict(data, source="(gains to save)")
    return data


def load_gains(path: str | os.PathLike) -> GainsConfig:
    """Read a gains TOML file; errors name the file and field."""
    data, source = _read_toml(path, "gains")
    return gains_from_dict(data, source)


def save_gains(path: str | os.PathLike, gains: Gains | GainsConfig, mass_offset: float | None = None, meta: Mapping[str, Any] | None = None) -> Path:
    """Write gains (and optionally the mass offset and a ``[meta]`` table) as TOML, atomically."""
    if isinstance(gains, GainsConfig):
        mass_offset = gains.mass_offset if mass_offset is None else mass_offset
        meta = gains.meta if meta is None else meta
        gains = gains.gains
    return _write_toml(path, gains_to_dict(gains, mass_offset, meta))


# ----------------------------------------------------------------------------- soil

_SOIL_CLASSES = {"alekseeva": AlekseevaSoil, "fee": FEESoil, "zelenin": ZeleninSoil}
_SOIL_MODEL_FIELDS = {m: tuple(f.name for f in dataclasses.fields(cls)) for m, cls in _SOIL_CLASSES.items()}
_SOIL_FIELDS = _SOIL_MODEL_FIELDS["alekseeva"]
# fields with a default in the dataclass: optional in a file
_SOIL_OPTIONAL = {"alekseeva": (), "fee": ("gravity",), "zelenin": ("edge_factor",)}
_SOIL_POSITIVE = ("k_p", "b", "h", "V_b", "gravity", "blow_count", "edge_factor")
_SOIL_NON_NEGATIVE = ("k_s", "mu", "N", "eps", "density", "cohesion", "adhesion", "surcharge")
# angles, rad: (low, high, low_open, high_open, how the message writes the interval)
_SOIL_ANGLES = {
    "direction_offset": (-math.pi / 2, math.pi / 2, True, True, "(-pi/2, pi/2)"),
    "phi": (0.0, math.pi / 2, False, True, "[0, pi/2)"),
    "delta": (0.0, math.pi / 2, False, True, "[0, pi/2)"),
    "rake": (0.0, math.pi, True, True, "(0, pi)"),
    "cutting_angle": (0.0, math.pi / 2, True, False, "(0, pi/2]"),
}
_CONTACT_FIELDS = ("ground_height", "sharpness", "velocity_scale", "mode", "payload")
_CONTACT_MODES = ("smooth", "hard")


@dataclasses.dataclass(frozen=True)
class SoilConfig:
    """A soil file: the soil and the contact settings it gives.

    Attributes:
        soil: :class:`~exdyn_jax.soil.AlekseevaSoil`, ``FEESoil`` or
            ``ZeleninSoil`` (float64 numpy leaves).
        contact: the ``[contact]`` keys the file sets (validated), possibly empty.
    """

    soil: AlekseevaSoil | FEESoil | ZeleninSoil
    contact: dict[str, Any] = dataclasses.field(default_factory=dict)

    def make_contact(self, ground_height: float | None = None) -> SoilContact:
        """A :class:`SoilContact` from the file's settings; ``ground_height`` is
        used when the file does not set one (else the SoilContact default)."""
        kw = dict(self.contact)
        if "ground_height" not in kw and ground_height is not None:
            kw["ground_height"] = float(ground_height)
        return SoilContact(**{k: (np.float64(v) if isinstance(v, float) else v) for k, v in kw.items()})


def _soil_model(c: _Checker, value: Any) -> str:
    if not isinstance(value, str) or value not in _SOIL_CLASSES:
        known = ", ".join(repr(m) for m in _SOIL_CLASSES)
        c.fail("soil.model", f"unknown model {value!r}: supported are only {known}")
    return value


def _soil_value(c: _Checker, name: str, value: Any) -> np.float64:
    """One validated soil field (a finite number within its field's range)."""
    field = f"soil.{name}"
    v = c.number(value, field)
    if name in _SOIL_POSITIVE:
        c.bounded(v, field, positive=True)
    elif name in _SOIL_NON_NEGATIVE:
        c.bounded(v, field, non_negative=True)
    elif name in _SOIL_ANGLES:
        lo, hi, lo_open, hi_open, text = _SOIL_ANGLES[name]
        ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if not ok:
            c.fail(field, f"must lie within {text} rad, got {v}")
    return np.float64(v)


def _check_soil_whole(c: _Checker, soil) -> None:
    """Checks across fields: the FEE's failure wedge must exist."""
    if isinstance(soil, FEESoil):
        total = float(soil.rake) + float(soil.delta) + float(soil.phi)
        if not total <= math.pi - MIN_WEDGE:
            c.fail(
                "soil.rake",
                f"rake + delta + phi = {math.degrees(total):.2f} deg leaves no failure wedge "
                f"(at most {180.0 - math.degrees(MIN_WEDGE):.0f} deg)",
            )


def _soil_table_from_preset(c: _Checker, s: Mapping[str, Any]):
    name = s["preset"]
    if not isinstance(name, str) or name not in PRESET_NAMES:
        c.fail("soil.preset", f"unknown preset {name!r} (known: {', '.join(PRESET_NAMES)})")
    model = _soil_model(c, s.get("model", "alekseeva"))
    if name == "silty_clay_1996" and model != "alekseeva":
        c.fail("soil.model", f"preset 'silty_clay_1996' exists only as an 'alekseeva' soil, got {model!r} (use preset 'silty_clay')")
    fields = _SOIL_MODEL_FIELDS[model]
    c.keys(s, "soil.", ("preset",), ("model", *fields))
    base = soil_preset(name, model)
    overrides = {k: _soil_value(c, k, s[k]) for k in fields if k in s}
    return dataclasses.replace(base, **overrides)


def _soil_table_explicit(c: _Checker, s: Mapping[str, Any]):
    if "model" not in s:
        c.fail("soil.model", "missing key (or give a preset)")
    model = _soil_model(c, s["model"])
    fields = _SOIL_MODEL_FIELDS[model]
    optional = _SOIL_OPTIONAL[model]
    c.keys(s, "soil.", ("model", *(f for f in fields if f not in optional)), optional)
    vals = {name: _soil_value(c, name, s[name]) for name in fields if name in s}
    return _SOIL_CLASSES[model](**vals)


def soil_from_dict(data: Mapping[str, Any], source: str | None = None) -> SoilConfig:
    """Build a :class:`SoilConfig` from the TOML layout (``{"soil": {...}, "contact": {...}}``).

    ``[soil]`` either names a ``model`` (``"alekseeva"``, ``"fee"``,
    ``"zelenin"``) with every field of that model (FEE ``gravity`` and Zelenin
    ``edge_factor`` optional), or a ``preset`` (:data:`~exdyn_jax.soil_classes.PRESET_NAMES`)
    with an optional ``model`` (default ``"alekseeva"``) and optional overrides
    of any field of that model.
    """
    c = _Checker(source)
    c.table(data, "(top level)")
    c.keys(data, "", ("soil",), ("contact",))
    s = c.table(data["soil"], "soil")
    soil = _soil_table_from_preset(c, s) if "preset" in s else _soil_table_explicit(c, s)
    _check_soil_whole(c, soil)
    contact: dict[str, Any] = {}
    if "contact" in data:
        t = c.table(data["contact"], "contact")
        c.keys(t, "contact.", (), _CONTACT_FIELDS)
        if "ground_height" in t:
            contact["ground_height"] = c.number(t["ground_height"], "contact.ground_height")
        for name in ("sharpness", "velocity_scale"):
            if name in t:
                v = c.number(t[name], f"contact.{name}")
                c.bounded(v, f"contact.{name}", positive=True)
                contact[name] = v
        if "mode" in t:
            if t["mode"] not in _CONTACT_MODES:
                c.fail("contact.mode", f"must be one of {', '.join(repr(m) for m in _CONTACT_MODES)}, got {t['mode']!r}")
            contact["mode"] = t["mode"]
        if "payload" in t:
            if not isinstance(t["payload"], bool):
                c.fail("contact.payload", f"must be true or false, got {t['payload']!r}")
            contact["payload"] = t["payload"]
    return SoilConfig(soil, contact)


def soil_to_dict(soil, contact: SoilContact | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The TOML layout of a soil (every field of its model written out) and,
    optionally, its contact settings. A :class:`~exdyn_jax.soil.MixedSoil` has
    no file form: save its members."""
    model = next((m for m, cls in _SOIL_CLASSES.items() if isinstance(soil, cls)), None)
    if model is None:
        raise ConfigError(f"(soil to save): soil: no file form for {type(soil).__name__} (supported are only {', '.join(repr(m) for m in _SOIL_CLASSES)})")
    data: dict[str, Any] = {"soil": {"model": model, **{n: _floats(getattr(soil, n)) for n in _SOIL_MODEL_FIELDS[model]}}}
    if contact is not None:
        if isinstance(contact, SoilContact):
            contact = {
                "ground_height": _floats(contact.ground_height),
                "sharpness": _floats(contact.sharpness),
                "velocity_scale": _floats(contact.velocity_scale),
                "mode": contact.mode,
                "payload": bool(contact.payload),
            }
        data["contact"] = dict(contact)
    soil_from_dict(data, source="(soil to save)")
    return data


def load_soil(path: str | os.PathLike) -> SoilConfig:
    """Read a soil TOML file; errors name the file and field."""
    data, source = _read_toml(path, "soil")
    return soil_from_dict(data, source)


def save_soil(path: str | os.PathLike, soil, contact: SoilContact | Mapping[str, Any] | None = None) -> Path:
    """Write a soil (and its contact settings) as TOML, atomically."""
    return _write_toml(path, soil_to_dict(soil, contact))


# ----------------------------------------------------------------------------- plan

_PLAN_FIELDS = tuple(f.name for f in dataclasses.fields(DigPlan))
_PLAN_LENGTHS = {"start": 3, "lift": 2, "durations": 5}


def plan_from_dict(data: Mapping[str, Any], source: str | None = None) -> DigPlan:
    """Build and validate a :class:`DigPlan` from the TOML layout (``{"plan": {...}}``)."""
    c = _Checker(source)
    c.table(data, "(top level)")
    c.keys(data, "", ("plan",))
    p = c.table(data["plan"], "plan")
    c.keys(p, "plan.", _PLAN_FIELDS, ("time_scale",))
    vals = {}
    for name in _PLAN_FIELDS:
        n = _PLAN_LENGTHS.get(name)
        vals[name] = c.vector(p[name], f"plan.{name}", n) if n else np.float64(c.number(p[name], f"plan.{name}"))
    for name in ("durations", "cut_depth", "fill_volume", "cut_width"):
        c.bounded(vals[name], f"plan.{name}", positive=True)
    c.bounded(vals["clearance"], "plan.clearance", non_negative=True)
    c.bounded(vals["curl_back"], "plan.curl_back", non_negative=True)
    if "time_scale" in p:  # the plan's pace: every phase's duration times this factor
        scale = np.float64(c.number(p["time_scale"], "plan.time_scale"))
        c.bounded(scale, "plan.time_scale", positive=True)
        vals["durations"] = vals["durations"] * scale
    plan = DigPlan(**vals)
    try:
        return validate_plan(plan)
    except TrajectoryError as exc:
        msg = str(exc).removeprefix("dig plan ")
        raise ConfigError(f"{c.where}plan.{msg}") from None


def plan_to_dict(plan: DigPlan) -> dict[str, Any]:
    """The TOML layout of a dig plan."""
    data = {"plan": {n: _floats(getattr(plan, n)) for n in _PLAN_FIELDS}}
    plan_from_dict(data, source="(plan to save)")
    return data


def load_plan(path: str | os.PathLike) -> DigPlan:
    """Read a dig-plan TOML file; errors name the file and field."""
    data, source = _read_toml(path, "plan")
    return plan_from_dict(data, source)


def save_plan(path: str | os.PathLike, plan: DigPlan) -> Path:
    """Write a dig plan as TOML, atomically."""
    return _write_toml(path, plan_to_dict(plan))
