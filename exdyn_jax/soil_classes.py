"""Soil classes (the table of ``docs/soil-models.md``) as data, and soil presets for every model.

A :class:`SoilClass` holds, per property, the range ``(lo, hi)`` a Monte-Carlo
run samples from (SI units, angles in rad). :func:`make_soil` turns soil
properties (one soil, or ``(n,)`` arrays for a batch) into the pytree of any
model of :mod:`exdyn_jax.soil`; :func:`soil_preset` does so for a class's
central values, and also knows the paper's soil, ``"silty_clay_1996"``.

How the ranges follow from the published table (``docs/soil-models.md`` has the
full table and the reasons):

* ``density``, ``phi``, ``cohesion``, ``blow_count``: the table's rows. Its
  clay row ("soft to stiff") is split by undrained strength into soft (12.5-25
  kPa), medium (25-50 kPa) and stiff (50-100 kPa) clay, with overlapping
  sub-ranges of density (stiffer clays hold less water, so are denser), phi and
  blow count (soft clay is Zelenin category II, medium III, stiff IV).
* ``delta_ratio`` r (``delta = r phi``): within 0.5-0.8, narrowed so that
  ``r phi`` stays inside the table's delta range for every phi of the class
  (``r >= delta_lo / phi_lo``, ``r <= delta_hi / phi_hi``). Where that is
  impossible (silty clay and the clays, whose tabulated delta reaches or
  exceeds phi), r is 0.8-1.0: a tool cannot have more friction with the soil
  than the soil has in itself, so delta stays at most phi and falls partly
  below the table's delta for the lowest phi.
* ``adhesion_ratio`` s (``c_a = s c``): 0.3-0.7, clays 0.3-0.8.
* ``k_s``: 15 kPa per blow of the class's blow-count range. That one factor
  puts every Zelenin category's blow counts inside the published k_s band (``docs/soil-models.md``) for
  that category (I 15-60 in 10-60 kPa, II 75-120 in 50-150, III 135-240 in
  120-300, IV 255-525 in 250-500+); it is Zelenin's resistance per cut area of
  the default 0.61 m bucket at a 16 cm cut.
* ``eps``: 1 to 4 times the unit weight ``density g`` (low with the lightest,
  high with the densest soil of the class).
"""

from __future__ import annotations

import dataclasses
import math
import types
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.soil import (
    GRAVITY,
    SOIL_MODELS,
    AlekseevaSoil,
    FEESoil,
    MixedSoil,
    ZeleninSoil,
    mixed_soil,
    silty_clay_1996,
)

__all__ = [
    "DEFAULT_CUTTING_ANGLE",
    "MIN_WEDGE",
    "DEFAULT_RAKE",
    "KS_PER_BLOW",
    "MODEL_PROPERTIES",
    "PRESET_NAMES",
    "RANGE_KEYS",
    "SOIL_CLASSES",
    "SOIL_PROPERTIES",
    "ZELENIN_CATEGORIES",
    "SoilClass",
    "make_soil",
    "soil_preset",
]

SOIL_PROPERTIES = ("density", "phi", "cohesion", "delta", "adhesion", "blow_count", "k_s", "eps")
RANGE_KEYS = ("density", "phi", "cohesion", "delta_ratio", "adhesion_ratio", "blow_count", "k_s", "eps")

# Which soil properties each model reads (density: the FEE's wedge weight and,
# for all models, the payload of soil in the bucket).
MODEL_PROPERTIES: Mapping[str, tuple[str, ...]] = types.MappingProxyType(
    {
        "alekseeva": ("density", "k_s", "eps"),
        "fee": ("density", "phi", "cohesion", "delta", "adhesion"),
        "zelenin": ("density", "blow_count"),
        "mixed": SOIL_PROPERTIES,
    }
)

# Zelenin's soil categories: blow-count range and the Alekseeva-form k_s band
# (Pa) that docs/soil-models.md gives for each (category IV is open-ended, "500+").
ZELENIN_CATEGORIES: Mapping[str, tuple[tuple[float, float], tuple[float, float]]] = types.MappingProxyType(
    {
        "I": ((1.0, 4.0), (10e3, 60e3)),
        "II": ((5.0, 8.0), (50e3, 150e3)),
        "III": ((9.0, 16.0), (120e3, 300e3)),
        "IV": ((17.0, 35.0), (250e3, 500e3)),
    }
)

KS_PER_BLOW = 15e3  # Pa per blow: k_s range = KS_PER_BLOW * blow-count range

# Rake of the bucket during the drag of the default plan (reference.default_dig_plan):
# the bucket angle phi = theta234 (direction of the line from the bucket pin O3 to the
# edge O4) goes from -1.9 rad at entry to -2.3 rad at the end of the drag; the tool face
# seen from the edge runs along O4 -> O3, at phi + pi = 71 deg .. 48 deg above the
# horizontal behind the edge (the edge leads toward the machine). Mid-drag: pi - 2.1 rad
# = 59.7 deg; rounded to 60 deg.
DEFAULT_RAKE = math.radians(60.0)
# Zelenin's cutting angle is that of the cutting edge itself (lip and teeth, sharper
# than the bucket chord); 45 deg is mid-range of the 30-60 deg his tables cover.
DEFAULT_CUTTING_ANGLE = math.radians(45.0)


@dataclasses.dataclass(frozen=True)
class SoilClass:
    """A soil class: sampling ranges of its properties.

    Attributes:
        name: identifier (``"dry_sand"``, ...).
        description: one line for people.
        ranges: ``{key: (lo, hi)}`` for every key of :data:`RANGE_KEYS`, SI:
            ``density`` kg/m^3, ``phi`` rad, ``cohesion`` Pa, ``delta_ratio`` r in
            ``delta = r phi`` (1), ``adhesion_ratio`` s in ``c_a = s c`` (1),
            ``blow_count`` Zelenin's C (1), ``k_s`` Pa, ``eps`` N/m^3.
    """

    name: str
    description: str
    ranges: Mapping[str, tuple[float, float]]

    def __post_init__(self):
        keys = tuple(self.ranges)
        for key in keys:
            if key not in RANGE_KEYS:
                raise ValueError(f"soil class {self.name!r}: unknown range {key!r} (known: {', '.join(RANGE_KEYS)})")
        for key in RANGE_KEYS:
            if key not in self.ranges:
                raise ValueError(f"soil class {self.name!r}: missing range {key!r}")
            lo, hi = self.ranges[key]
            if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi):
                raise ValueError(f"soil class {self.name!r}: range {key!r} must satisfy 0 <= lo <= hi, got ({lo}, {hi})")
        frozen = {key: (float(self.ranges[key][0]), float(self.ranges[key][1])) for key in RANGE_KEYS}
        object.__setattr__(self, "ranges", types.MappingProxyType(frozen))

    def mid(self, key: str) -> float:
        """Middle of the range ``key`` (a :data:`RANGE_KEYS` entry)."""
        lo, hi = self.ranges[key]
        return 0.5 * (lo + hi)

    def central(self) -> dict[str, float]:
        """The eight :data:`SOIL_PROPERTIES` at mid-range, SI; ``delta`` is the
        mid ratio times the mid phi, ``adhesion`` the mid ratio times the mid
        cohesion."""
        out = {key: self.mid(key) for key in ("density", "phi", "cohesion", "blow_count", "k_s", "eps")}
        out["delta"] = self.mid("delta_ratio") * out["phi"]
        out["adhesion"] = self.mid("adhesion_ratio") * out["cohesion"]
        return {key: out[key] for key in SOIL_PROPERTIES}


# The published table (docs/soil-models.md) in its own units: density kg/m^3, phi and delta deg,
# cohesion kPa, Zelenin's blow count; plus the clay split described in the module docstring.
_TABLE = (
    # name, description, density, phi, cohesion, delta (table), blow count, clay
    ("dry_sand", "dry sand", (1450, 1750), (28, 38), (0, 1), (15, 28), (1, 4), False),
    ("dense_sand", "moist or dense sand", (1700, 2000), (32, 42), (0, 5), (20, 30), (2, 5), False),
    ("sandy_loam", "sandy loam", (1600, 1900), (25, 35), (2, 10), (15, 25), (3, 6), False),
    ("silty_clay", "silty clay (the paper's soil type; its printed constants are the preset silty_clay_1996)",
     (1750, 2050), (10, 25), (10, 60), (10, 20), (5, 12), False),
    ("soft_clay", "soft clay, undrained strength 12.5-25 kPa", (1600, 1850), (4, 12), (12.5, 25), (10, 20), (5, 8), True),
    ("medium_clay", "medium (firm) clay, undrained strength 25-50 kPa", (1750, 1950), (8, 16), (25, 50), (10, 20), (9, 16), True),
    ("stiff_clay", "stiff clay, undrained strength 50-100 kPa", (1850, 2100), (12, 20), (50, 100), (10, 20), (17, 26), True),
    ("gravel", "gravel or sandy gravel", (1800, 2200), (35, 45), (0, 0), (25, 35), (5, 16), False),
)


def _delta_ratio(phi_deg, delta_deg) -> tuple[float, float]:
    # narrow 0.5-0.8 so that r * phi stays inside the tabulated delta for every phi of the class
    lo = max(0.5, delta_deg[0] / phi_deg[0]) if phi_deg[0] > 0 else math.inf
    hi = min(0.8, delta_deg[1] / phi_deg[1])
    if lo <= hi:
        return lo, hi
    return 0.8, 1.0  # tabulated delta >= phi: keep delta <= phi (see the module docstring)


def _build_classes() -> dict[str, SoilClass]:
    out = {}
    for name, text, dens, phi, coh, delta, blows, clay in _TABLE:
        out[name] = SoilClass(
            name=name,
            description=text,
            ranges={
                "density": (float(dens[0]), float(dens[1])),
                "phi": (math.radians(phi[0]), math.radians(phi[1])),
                "cohesion": (1e3 * coh[0], 1e3 * coh[1]),
                "delta_ratio": _delta_ratio(phi, delta),
                "adhesion_ratio": (0.3, 0.8 if clay else 0.7),
                "blow_count": (float(blows[0]), float(blows[1])),
                "k_s": (KS_PER_BLOW * blows[0], KS_PER_BLOW * blows[1]),
                "eps": (1.0 * dens[0] * GRAVITY, 4.0 * dens[1] * GRAVITY),
            },
        )
    return out


SOIL_CLASSES: Mapping[str, SoilClass] = types.MappingProxyType(_build_classes())
PRESET_NAMES: tuple[str, ...] = (*SOIL_CLASSES, "silty_clay_1996")

# smallest admissible FEE wedge: as rake + delta + phi approaches pi the wedge
# degenerates (McKyes' Den vanishes for every failure angle) and the force diverges
MIN_WEDGE = math.radians(5.0)


# ----------------------------------------------------------------------------- building soils


def _is_jax(v) -> bool:
    return isinstance(v, jax.Array)


def _broadcast(values: dict[str, Any], weights=None) -> tuple[dict[str, Any], Any]:
    """All values as float arrays of one common (batch) shape; ``weights`` to that
    shape plus a trailing 3. numpy float64 unless some input is a JAX array."""
    jax_inputs = [v for v in (*values.values(), weights) if _is_jax(v)]
    use_jax = bool(jax_inputs)
    # JAX inputs (e.g. traced samples) keep their floating dtype; the rest follows it
    dtype = jnp.result_type(*jax_inputs, float) if use_jax else np.float64
    arrs = {k: (jnp.asarray(v, dtype=dtype) if use_jax else np.asarray(v, dtype=np.float64)) for k, v in values.items()}
    shapes = [a.shape for a in arrs.values()]
    w = None
    if weights is not None:
        w = jnp.asarray(weights, dtype=dtype) if use_jax else np.asarray(weights, dtype=np.float64)
        if w.ndim == 0 or w.shape[-1] != 3:
            raise ValueError(f"weights must have shape (3,) or (n, 3) for (alekseeva, fee, zelenin), got {w.shape}")
        shapes.append(w.shape[:-1])
    try:
        shape = np.broadcast_shapes(*shapes)
    except ValueError:
        detail = ", ".join(f"{k} {a.shape}" for k, a in arrs.items()) + (f", weights {w.shape}" if w is not None else "")
        raise ValueError(f"soil properties do not broadcast to a common shape: {detail}") from None
    if use_jax:
        out = {k: jnp.broadcast_to(a, shape) for k, a in arrs.items()}
        w = None if w is None else jnp.broadcast_to(w, (*shape, 3))
    else:
        out = {k: np.array(np.broadcast_to(a, shape), dtype=np.float64) for k, a in arrs.items()}
        w = None if w is None else np.array(np.broadcast_to(w, (*shape, 3)), dtype=np.float64)
    return out, w


def _check_wedge(v: Mapping[str, Any]):
    # only for concrete values: traced ones (sampling under jit) are the caller's business
    try:
        total = np.asarray(v["rake"], float) + np.asarray(v["delta"], float) + np.asarray(v["phi"], float)
    except jax.errors.TracerArrayConversionError:
        return
    bad = np.flatnonzero(~(np.atleast_1d(total) <= math.pi - MIN_WEDGE))
    if bad.size:
        i = bad[0]
        where = f"[{i}]" if np.ndim(total) else ""
        raise ValueError(
            f"FEE soil: rake + delta + phi{where} = {math.degrees(float(np.atleast_1d(total)[i])):.2f} deg leaves no "
            f"failure wedge; it must be at most {180.0 - math.degrees(MIN_WEDGE):.0f} deg"
        )


def make_soil(
    model: str,
    props: Mapping[str, Any],
    *,
    b=0.61,
    h=0.5,
    V_b=0.58,
    k_p=1.0,
    mu=0.1,
    N=1.0,
    direction_offset=0.1,
    rake=DEFAULT_RAKE,
    surcharge=0.0,
    cutting_angle=DEFAULT_CUTTING_ANGLE,
    edge_factor=1.0,
    weights=None,
) -> AlekseevaSoil | FEESoil | ZeleninSoil | MixedSoil:
    """The soil pytree of ``model`` from soil properties and geometry.

    Args:
        model: ``"alekseeva"``, ``"fee"``, ``"zelenin"`` or ``"mixed"``.
        props: soil properties by :data:`SOIL_PROPERTIES` name (SI, angles in
            rad); the model's :data:`MODEL_PROPERTIES` are required, the others
            may be present and are then ignored. Scalars or ``(n,)`` arrays:
            every leaf of the result is broadcast to one common shape, so
            arrays give a batch (leading axis) for ``vmap``.
        b, h, V_b: cut width (m), cut depth (m), bucket volume (m^3).
        k_p, mu, N: the Alekseeva factors (1, 1, N) of eq. (86).
        direction_offset: turn of the force from the digging direction, rad.
        rake: FEE tool rake angle, rad (default :data:`DEFAULT_RAKE`, 60 deg).
        surcharge: FEE surcharge q0 on open ground, Pa.
        cutting_angle: Zelenin cutting angle, rad (default 45 deg).
        edge_factor: Zelenin edge factor z.
        weights: ``"mixed"`` only: ``(3,)`` or ``(n, 3)`` weights of
            (alekseeva, fee, zelenin).

    Returns:
        :class:`~exdyn_jax.soil.AlekseevaSoil`, ``FEESoil``, ``ZeleninSoil`` or
        ``MixedSoil``, with float64 numpy leaves (JAX arrays if any input is one).

    Raises:
        ValueError: unknown model or property, missing property, weights
            missing or given to a pure model, shapes that do not broadcast, or
            (concrete values) an FEE ``rake + delta + phi`` leaving no wedge.
        TypeError: ``props`` is not a mapping.
    """
    known = (*SOIL_MODELS, "mixed")
    if model not in known:
        raise ValueError(f"unknown soil model {model!r}; choose one of {', '.join(repr(m) for m in known)}")
    if not isinstance(props, Mapping):
        raise TypeError(f"soil properties must be a mapping of {', '.join(SOIL_PROPERTIES)}, got {type(props).__name__}")
    for key in props:
        if key not in SOIL_PROPERTIES:
            raise ValueError(f"unknown soil property {key!r} (known: {', '.join(SOIL_PROPERTIES)})")
    for key in MODEL_PROPERTIES[model]:
        if key not in props:
            raise ValueError(f"soil property {key!r} is missing (the {model} model needs {', '.join(MODEL_PROPERTIES[model])})")
    if model == "mixed" and weights is None:
        raise ValueError("the mixed model needs weights: (3,) or (n, 3) for (alekseeva, fee, zelenin)")
    if model != "mixed" and weights is not None:
        raise ValueError(f"weights are for the mixed model only, not for {model!r}")

    geometry = dict(b=b, h=h, V_b=V_b, density=props["density"], direction_offset=direction_offset)
    values: dict[str, Any] = dict(geometry)
    if model in ("alekseeva", "mixed"):
        values.update(k_p=k_p, k_s=props["k_s"], mu=mu, N=N, eps=props["eps"])
    if model in ("fee", "mixed"):
        values.update(
            phi=props["phi"], cohesion=props["cohesion"], delta=props["delta"], adhesion=props["adhesion"],
            surcharge=surcharge, rake=rake, gravity=GRAVITY,
        )
        _check_wedge(values)
    if model in ("zelenin", "mixed"):
        values.update(blow_count=props["blow_count"], cutting_angle=cutting_angle, edge_factor=edge_factor)
    v, w = _broadcast(values, weights)

    def build(cls):
        return cls(**{f.name: v[f.name] for f in dataclasses.fields(cls)})

    if model == "alekseeva":
        return build(AlekseevaSoil)
    if model == "fee":
        return build(FEESoil)
    if model == "zelenin":
        return build(ZeleninSoil)
    return mixed_soil(build(AlekseevaSoil), build(FEESoil), build(ZeleninSoil), w)


_PAPER_OVERRIDES = ("b", "h", "V_b", "k_p", "mu", "N", "direction_offset")


def soil_preset(name: str, model: str = "alekseeva", **geometry) -> AlekseevaSoil | FEESoil | ZeleninSoil | MixedSoil:
    """A preset soil: a class's :meth:`SoilClass.central` values as ``model``.

    Args:
        name: a class of :data:`SOIL_CLASSES`, or ``"silty_clay_1996"`` for the
            paper's soil exactly (:func:`exdyn_jax.soil.silty_clay_1996`;
            Alekseeva only, with optional overrides of b, h, V_b, k_p, mu, N,
            direction_offset).
        model: ``"alekseeva"`` (default), ``"fee"``, ``"zelenin"`` or ``"mixed"``.
        **geometry: keyword arguments of :func:`make_soil` (``b``, ``h``,
            ``rake``, ``weights``, ...).

    Raises:
        ValueError: unknown preset, or a combination that does not exist
            (``silty_clay_1996`` with another model or a non-Alekseeva option).
    """
    if name == "silty_clay_1996":
        if model != "alekseeva":
            raise ValueError(
                f"preset 'silty_clay_1996' with model {model!r}: the paper's soil exists only as an Alekseeva soil; "
                "use the class 'silty_clay' for the other models"
            )
        for key in geometry:
            if key not in _PAPER_OVERRIDES:
                raise ValueError(f"preset 'silty_clay_1996' takes no option {key!r} (it may override {', '.join(_PAPER_OVERRIDES)})")
        soil = silty_clay_1996()
        return dataclasses.replace(soil, **{k: np.asarray(v, dtype=np.float64) for k, v in geometry.items()})
    if name not in SOIL_CLASSES:
        raise ValueError(f"unknown soil preset {name!r}; choose one of {', '.join(PRESET_NAMES)}")
    return make_soil(model, SOIL_CLASSES[name].central(), **geometry)
