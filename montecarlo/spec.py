"""What a Monte-Carlo run samples: the TOML spec, its validation and the draws.

A spec is a mixture over soil classes (``exdyn_jax.soil_classes``), a mixture
over the soil-model form (``exdyn_jax.soil.SOIL_MODELS``) and optional
distributions that replace a soil property's default draw or add a non-soil
parameter (cut depth, ground height, controller and plant factors)::

    [classes]                 # weights, normalised; at least one > 0
    dry_sand = 0.25
    silty_clay = 0.75
    [models]                  # optional, default {alekseeva = 1}
    alekseeva = 0.5
    fee = 0.5
    [parameters.phi]          # optional: every class ...
    dist = "truncnormal"
    mean = 0.5
    std = 0.05
    low = 0.35
    high = 0.65
    [parameters.phi.by_class.silty_clay]   # ... or one class
    dist = "uniform"
    low = 0.2
    high = 0.4
    [parameters.cut_depth]    # a non-soil parameter: sampled only when named
    dist = "uniform"
    low = 0.3
    high = 0.6

Per sample the class is drawn from the class mixture, the model from the model
mixture, then every soil property from its distribution for that class: by
default uniform over the class's range, with ``delta = delta_ratio * phi`` and
``adhesion = adhesion_ratio * cohesion`` (the correlations of ``docs/soil-models.md``)
unless ``delta`` / ``adhesion`` are given a distribution themselves. The format,
every key and every check are described in ``docs/montecarlo-spec.md``.

Determinism: sample ``i`` of seed ``s`` is a function of ``(s, i)`` only. Each
sampled quantity has a fixed stream number, and its uniform variate comes from
JAX's counter-based generator: the key of ``s`` folded with the stream and with
``i`` (``jax.random.fold_in``), for all samples at once; distributions are
applied by their quantile function. So a sample does not depend on ``n``, on
how a run is chunked (:meth:`Samples.slice`, ``draw_samples(start=...)``), nor
on which other parameters the spec samples.

Every error is a :class:`SpecError` whose message names the file (or ``spec``)
and the entry: ``soils.toml: parameters.phi.low: must be below high = 0.4, got 0.5``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import ndtri
from scipy.stats import truncnorm

from exdyn_jax.soil import SOIL_MODELS

# MIN_WEDGE: the FEE's smallest failure wedge, the same bound make_soil applies
from exdyn_jax.soil_classes import (
    MIN_WEDGE,
    DEFAULT_RAKE,
    MODEL_PROPERTIES,
    SOIL_CLASSES,
    SOIL_PROPERTIES,
)

__all__ = [
    "ACTUATORS",
    "DISTRIBUTIONS",
    "DRIVE_PARAMETERS",
    "DOMAINS",
    "MODEL_USES",
    "NON_SOIL_PARAMETERS",
    "RATIO_PARAMETERS",
    "SOIL_QUANTITIES",
    "STREAMS",
    "LogNormal",
    "MonteCarloSpec",
    "Normal",
    "ParameterSpec",
    "Samples",
    "SpecError",
    "TruncNormal",
    "Uniform",
    "default_spec_path",
    "hydraulic_spec_path",
    "draw_samples",
    "load_spec",
    "spec_from_dict",
    "spec_to_dict",
]


class SpecError(ValueError):
    """A Monte-Carlo spec is invalid; the message names the file and the entry."""


# ----------------------------------------------------------------------------- names and domains

#: ratios that derive delta (= delta_ratio * phi) and adhesion (= adhesion_ratio * cohesion)
RATIO_PARAMETERS = ("delta_ratio", "adhesion_ratio")
#: every per-class quantity: the soil properties and the two ratios
SOIL_QUANTITIES = (*SOIL_PROPERTIES, *RATIO_PARAMETERS)
#: parameters outside the soil, sampled only when a spec names them (else the engine's base value)
#: the hydraulic drive's parameters, as factors on the machine's (``actuator = "hydraulic"`` only)
DRIVE_PARAMETERS = ("bulk_modulus_scale", "valve_flow_scale", "dead_volume_scale", "pump_flow_scale")
NON_SOIL_PARAMETERS = ("cut_depth", "ground_height", "mass_offset", "kp_scale", "kd_scale", "kf", "mass_scale",
                       *DRIVE_PARAMETERS)
#: what drives the rams: the paper's ideal force sources, or the hydraulic drive (docs/hydraulics.md);
#: a spec names one, or a mixture of both (``actuator = {force = 1, hydraulic = 1}``)
ACTUATORS = ("force", "hydraulic")
_ALL_NAMES = (*SOIL_QUANTITIES, *NON_SOIL_PARAMETERS)
# derived property -> (its ratio, the property the ratio multiplies)
_DERIVED = {"delta": ("delta_ratio", "phi"), "adhesion": ("adhesion_ratio", "cohesion")}

#: the random stream of each drawn quantity (:func:`draw_samples`). Fixed numbers
#: (append only, never renumber): a quantity's draws then do not change when a
#: spec adds or drops another quantity.
STREAMS = {"soil_class": 0, "model": 1, **{name: 2 + k for k, name in enumerate(_ALL_NAMES)}}
# the actuator of a mixture came after the 21 quantities above, so its number is 23 for good: a
# quantity added to _ALL_NAMES later must take a number after it (tested: the numbers are distinct)
STREAMS["actuator"] = 23

#: which soil quantities each model form reads (``soil_classes.MODEL_PROPERTIES``,
#: plus a ratio where its derived property is read); the non-soil parameters act
#: on every model
MODEL_USES: Mapping[str, frozenset[str]] = {
    m: frozenset(MODEL_PROPERTIES[m]) | {r for d, (r, _) in _DERIVED.items() if d in MODEL_PROPERTIES[m]}
    for m in SOIL_MODELS
}
# the FEE needs a failure wedge: rake + delta + phi <= pi - its smallest wedge
# (checked with the default rake; a run that changes the rake is the engine's business)
_FEE_MAX_PHI_DELTA = math.pi - DEFAULT_RAKE - MIN_WEDGE


@dataclasses.dataclass(frozen=True)
class _Domain:
    """The values a quantity may take: an interval with open or closed ends."""

    low: float
    high: float
    low_open: bool
    high_open: bool
    unit: str

    def text(self) -> str:
        lo = "(" if self.low_open else "["
        hi = ")" if self.high_open else "]"
        return f"{lo}{self.low:g}, {self.high:g}{hi}{' ' + self.unit if self.unit else ''}"


_HALF_PI = math.pi / 2
#: the admissible values of every sampled quantity (SI; angles rad)
DOMAINS: Mapping[str, _Domain] = {
    "density": _Domain(0.0, math.inf, True, True, "kg/m^3"),
    # undrained clay is modelled with phi = 0, so 0 is admitted; pi/2 would make
    # the FEE's cot(rho + phi) and the failure wedge degenerate
    "phi": _Domain(0.0, _HALF_PI, False, True, "rad"),
    "cohesion": _Domain(0.0, math.inf, False, True, "Pa"),
    "delta": _Domain(0.0, _HALF_PI, False, True, "rad"),
    "adhesion": _Domain(0.0, math.inf, False, True, "Pa"),
    "blow_count": _Domain(0.0, math.inf, True, True, ""),
    "k_s": _Domain(0.0, math.inf, False, True, "Pa"),
    "eps": _Domain(0.0, math.inf, False, True, "N/m^3"),
    # soil-tool friction and adhesion cannot exceed the soil's own (the soil would shear first)
    "delta_ratio": _Domain(0.0, 1.0, False, False, ""),
    "adhesion_ratio": _Domain(0.0, 1.0, False, False, ""),
    "cut_depth": _Domain(0.0, math.inf, True, True, "m"),
    "ground_height": _Domain(-math.inf, math.inf, True, True, "m"),
    # the controller's masses are (1 + mass_offset) times the true ones: must stay positive
    "mass_offset": _Domain(-1.0, math.inf, True, True, ""),
    "kp_scale": _Domain(0.0, math.inf, True, True, ""),
    "kd_scale": _Domain(0.0, math.inf, True, True, ""),
    "kf": _Domain(0.0, math.inf, False, True, ""),
    "mass_scale": _Domain(0.0, math.inf, True, True, ""),
    **{name: _Domain(0.0, math.inf, True, True, "") for name in DRIVE_PARAMETERS},
}


# ----------------------------------------------------------------------------- distributions


def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


@dataclasses.dataclass(frozen=True)
class Uniform:
    """Uniform on ``[low, high]`` (``low < high`` in a spec; a class's own range
    may be one point, which then is always drawn)."""

    low: float
    high: float
    kind: ClassVar[str] = "uniform"
    keys: ClassVar[tuple[str, ...]] = ("low", "high")

    def check(self, where: str) -> None:
        if not self.low < self.high:
            raise SpecError(f"{where}.low: must be below high = {self.high:g}, got {self.low:g} (empty range)")

    def support(self) -> tuple[float, float, bool, bool]:
        """``(low, high, low attained, high attained)``."""
        return self.low, self.high, True, True

    def quantile(self, u: np.ndarray) -> np.ndarray:
        """Values at the probabilities ``u`` (``(m,)`` in (0, 1))."""
        return self.low + (self.high - self.low) * u


@dataclasses.dataclass(frozen=True)
class Normal:
    """Normal with mean ``mean`` and standard deviation ``std`` (unbounded)."""

    mean: float
    std: float
    kind: ClassVar[str] = "normal"
    keys: ClassVar[tuple[str, ...]] = ("mean", "std")

    def check(self, where: str) -> None:
        if not self.std > 0:
            raise SpecError(f"{where}.std: must be positive, got {self.std:g}")

    def support(self) -> tuple[float, float, bool, bool]:
        return -math.inf, math.inf, False, False

    def quantile(self, u: np.ndarray) -> np.ndarray:
        return self.mean + self.std * ndtri(u)


@dataclasses.dataclass(frozen=True)
class LogNormal:
    """Log-normal given by its ``median`` (> 0, the unit of the quantity) and
    ``log_std`` (> 0, the standard deviation of the natural log):
    ``X = median exp(log_std Z)``, Z standard normal. The mean of ``ln X`` is
    ``ln median``; the mean of X is ``median exp(log_std^2 / 2)``."""

    median: float
    log_std: float
    kind: ClassVar[str] = "lognormal"
    keys: ClassVar[tuple[str, ...]] = ("median", "log_std")

    def check(self, where: str) -> None:
        if not self.median > 0:
            raise SpecError(f"{where}.median: must be positive, got {self.median:g}")
        if not self.log_std > 0:
            raise SpecError(f"{where}.log_std: must be positive, got {self.log_std:g}")

    def support(self) -> tuple[float, float, bool, bool]:
        return 0.0, math.inf, False, False

    def quantile(self, u: np.ndarray) -> np.ndarray:
        return self.median * np.exp(self.log_std * ndtri(u))


@dataclasses.dataclass(frozen=True)
class TruncNormal:
    """A normal of ``mean`` and ``std`` (before truncation) restricted to
    ``[low, high]``; the mean may lie outside the interval."""

    mean: float
    std: float
    low: float
    high: float
    kind: ClassVar[str] = "truncnormal"
    keys: ClassVar[tuple[str, ...]] = ("mean", "std", "low", "high")

    def check(self, where: str) -> None:
        if not self.std > 0:
            raise SpecError(f"{where}.std: must be positive, got {self.std:g}")
        if not self.low < self.high:
            raise SpecError(f"{where}.low: must be below high = {self.high:g}, got {self.low:g} (empty range)")

    def support(self) -> tuple[float, float, bool, bool]:
        return self.low, self.high, True, True

    def quantile(self, u: np.ndarray) -> np.ndarray:
        a, b = (self.low - self.mean) / self.std, (self.high - self.mean) / self.std
        # scipy's truncnorm.ppf stays accurate far in the tails, where 1 - Phi(a) underflows
        x = truncnorm.ppf(u, a, b, loc=self.mean, scale=self.std)
        return np.clip(x, self.low, self.high)  # rounding must not step outside the bounds


Distribution = Uniform | Normal | LogNormal | TruncNormal
#: the distribution kinds of ``dist = "..."``
DISTRIBUTIONS: Mapping[str, type] = {d.kind: d for d in (Uniform, Normal, LogNormal, TruncNormal)}


def _dist_to_dict(dist: Distribution) -> dict[str, Any]:
    return {"dist": dist.kind, **{k: float(getattr(dist, k)) for k in dist.keys}}


def _check_domain(dist: Distribution, name: str, where: str) -> None:
    """Raise unless every value ``dist`` can give is admissible for ``name``."""
    dom = DOMAINS[name]
    lo, hi, lo_hit, hi_hit = dist.support()
    below = lo < dom.low or (lo == dom.low and lo_hit and dom.low_open)
    above = hi > dom.high or (hi == dom.high and hi_hit and dom.high_open)
    if not (below or above):
        return
    allowed = f"{name} must lie in {dom.text()}"
    if isinstance(dist, (Uniform, TruncNormal)):
        key, value = ("low", lo) if below else ("high", hi)
        raise SpecError(f"{where}.{key}: {allowed}, got {value:.10g}")
    hint = "use truncnormal with bounds inside that range"
    if isinstance(dist, Normal) and not math.isinf(dom.low) and math.isinf(dom.high):
        hint += ", or lognormal"
    side = "below" if below else "above"
    raise SpecError(f"{where}.dist: a {dist.kind} distribution can give values {side} the range ({allowed}); {hint}")


# ----------------------------------------------------------------------------- the spec


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """The distribution(s) a spec gives one quantity.

    Attributes:
        dist: for every class (``None``: only ``by_class`` entries, the other
            classes keep their default draw).
        by_class: ``{class: distribution}`` overriding ``dist`` for those classes
            (soil quantities only).
    """

    dist: Distribution | None = None
    by_class: Mapping[str, Distribution] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class MonteCarloSpec:
    """What to sample. Built by :func:`spec_from_dict` / :func:`load_spec`;
    validated on construction (a :class:`SpecError` names the entry).

    Attributes:
        classes: ``{soil class: weight}`` as written (>= 0, not all 0); see
            :meth:`class_probabilities` for the normalised mixture.
        models: ``{model form: weight}`` as written (default ``{"alekseeva": 1}``).
        parameters: ``{quantity: ParameterSpec}``, the explicit distributions.
        source: where the spec came from (file path), for messages; not compared.
        description: free text of the spec (optional).
        actuator: ``"force"`` (the paper's model, the default) or ``"hydraulic"``
            (the valve-controlled drive with the shared pump, at its default step),
            or a mixture ``{actuator: weight}`` as written (>= 0, not all 0,
            normalised like ``classes``): each sample draws its actuator from it
            (:meth:`actuator_probabilities`, :meth:`actuators`).
        time_scale: the dig plan's pace: every phase's duration times this (1:
            the plan as given; the paper's dig needs about 4 on the drive).
    """

    classes: Mapping[str, float]
    models: Mapping[str, float] = dataclasses.field(default_factory=lambda: {"alekseeva": 1.0})
    parameters: Mapping[str, ParameterSpec] = dataclasses.field(default_factory=dict)
    source: str | None = dataclasses.field(default=None, compare=False)
    description: str | None = None
    actuator: str | Mapping[str, float] = "force"
    time_scale: float = 1.0

    def __post_init__(self):
        _validate(self)

    # -- queries ---------------------------------------------------------------

    def class_probabilities(self) -> dict[str, float]:
        """``{class: probability}``, the weights normalised to sum 1."""
        return _normalised(self.classes)

    def model_probabilities(self) -> dict[str, float]:
        """``{model: probability}``, the weights normalised to sum 1."""
        return _normalised(self.models)

    def actuator_probabilities(self) -> dict[str, float]:
        """``{actuator: probability}``: ``{name: 1}`` for one actuator, a mixture's weights normalised."""
        if isinstance(self.actuator, str):
            return {self.actuator: 1.0}
        return _normalised(self.actuator)

    def actuators(self) -> tuple[str, ...]:
        """The actuators a sample can draw (probability > 0), in :data:`ACTUATORS` order."""
        p = self.actuator_probabilities()
        return tuple(a for a in ACTUATORS if p.get(a, 0.0) > 0)

    def sampled_names(self) -> tuple[str, ...]:
        """The value columns of :func:`draw_samples`: every soil property and
        both ratios always, then the non-soil parameters the spec names."""
        return (*SOIL_QUANTITIES, *(n for n in NON_SOIL_PARAMETERS if n in self.parameters))

    def distribution(self, name: str, soil_class: str | None = None) -> Distribution | None:
        """The distribution ``name`` is drawn from in ``soil_class``: the class
        entry, else the all-class entry, else (soil quantities) uniform over the
        class's range. ``None`` for ``delta`` / ``adhesion`` when they are derived
        from their ratio in that class, and for a non-soil parameter the spec
        does not name."""
        p = self.parameters.get(name)
        if p is not None and soil_class in p.by_class:
            return p.by_class[soil_class]
        if p is not None and p.dist is not None:
            return p.dist
        if name in NON_SOIL_PARAMETERS or name in _DERIVED:
            return None
        if soil_class is None:
            raise ValueError(f"{name}: the default draw depends on the soil class; give soil_class")
        return Uniform(*map(float, SOIL_CLASSES[soil_class].ranges[name]))

    def derived_in(self, name: str, soil_class: str) -> bool:
        """Whether ``delta`` / ``adhesion`` come from their ratio in ``soil_class``."""
        return name in _DERIVED and self.distribution(name, soil_class) is None

    def unused(self) -> dict[str, str]:
        """``{quantity: why}`` for the explicit distributions that no model form of
        the mixture (weight > 0) reads: allowed, but they do not change a dig."""
        models = [m for m, w in self.models.items() if w > 0]
        used: set[str] = set().union(*(MODEL_USES[m] for m in models))
        drawn = [c for c, w in self.classes.items() if w > 0]
        out = {}
        for name in self.parameters:
            if name in NON_SOIL_PARAMETERS:
                continue
            if name not in used:
                users = [m for m in SOIL_MODELS if name in MODEL_USES.get(m, ())]
                out[name] = (f"parameters.{name}: only the {' and '.join(users)} model{'s' * (len(users) > 1)} "
                             f"read{'s' * (len(users) == 1)} {name}; the spec's models are {', '.join(models)}")
            elif name in RATIO_PARAMETERS:
                target = next(d for d, (r, _) in _DERIVED.items() if r == name)
                if not any(self.derived_in(target, c) for c in drawn):
                    out[name] = f"parameters.{name}: {target} is given its own distribution in every class, so {name} is not used"
        return out


def _normalised(weights: Mapping[str, float]) -> dict[str, float]:
    total = math.fsum(weights.values())
    return {k: float(w) / total for k, w in weights.items()}


def _prefix(source: str | None) -> str:
    return f"{source if source is not None else 'spec'}: "


def _unknown(what: str, name: str, known) -> str:
    close = difflib.get_close_matches(name, list(known), n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return f"unknown {what}{hint}; known: {', '.join(known)}"


def _validate(spec: MonteCarloSpec) -> None:
    """The semantic checks (the parser has checked types and keys)."""
    pre = _prefix(spec.source)

    def weights(table: Mapping[str, float], section: str, known) -> None:
        if not isinstance(table, Mapping) or not table:
            raise SpecError(f"{pre}{section}: must name at least one entry with a weight")
        for k, w in table.items():
            if k not in known:
                what = {"classes": "soil class", "models": "model", "actuator": "actuator"}[section]
                raise SpecError(f"{pre}{section}.{k}: {_unknown(what, k, known)}")
            if not _is_number(w) or not math.isfinite(w):
                raise SpecError(f"{pre}{section}.{k}: weight must be a finite number, got {w!r}")
            if w < 0:
                raise SpecError(f"{pre}{section}.{k}: weight must be >= 0, got {w:g}")
        if not any(w > 0 for w in table.values()):
            raise SpecError(f"{pre}{section}: the weights are all zero; give at least one a positive weight")

    weights(spec.classes, "classes", tuple(SOIL_CLASSES))
    weights(spec.models, "models", SOIL_MODELS)
    for name, p in spec.parameters.items():
        where = f"parameters.{name}"
        if name not in _ALL_NAMES:
            raise SpecError(f"{pre}{where}: {_unknown('parameter', name, _ALL_NAMES)}")
        if not isinstance(p, ParameterSpec):
            raise SpecError(f"{pre}{where}: must be a ParameterSpec, got {type(p).__name__}")
        entries = ([(where, p.dist)] if p.dist is not None else []) + [(f"{where}.by_class.{c}", d) for c, d in p.by_class.items()]
        if not entries:
            raise SpecError(f"{pre}{where}: gives no distribution (needs dist = ... or by_class entries)")
        if p.by_class and name in NON_SOIL_PARAMETERS:
            raise SpecError(f"{pre}{where}.by_class: only soil quantities can differ by class; {name} is not one")
        for c in p.by_class:
            if c not in SOIL_CLASSES:
                raise SpecError(f"{pre}{where}.by_class.{c}: {_unknown('soil class', c, tuple(SOIL_CLASSES))}")
            if c not in spec.classes:
                raise SpecError(f"{pre}{where}.by_class.{c}: {c} is not in [classes]; add it there or drop this entry")
        for w, d in entries:
            if not isinstance(d, tuple(DISTRIBUTIONS.values())):
                raise SpecError(f"{pre}{w}: not a distribution ({type(d).__name__})")
            for k in d.keys:
                v = getattr(d, k)
                if not _is_number(v) or not math.isfinite(v):
                    raise SpecError(f"{pre}{w}.{k}: must be a finite number, got {v!r}")
            try:
                d.check(w)
                _check_domain(d, name, w)
            except SpecError as exc:
                raise SpecError(pre + str(exc)) from None
    # a ratio entry that no class uses is a mistake (its property is given directly there)
    for target, (ratio, _) in _DERIVED.items():
        rp = spec.parameters.get(ratio)
        if rp is None:
            continue
        classes = [c for c in spec.classes if c in rp.by_class] if rp.dist is None else list(spec.classes)
        dead = [c for c in classes if not spec.derived_in(target, c)]
        for c in dead:
            if c in rp.by_class:
                raise SpecError(f"{pre}parameters.{ratio}.by_class.{c}: has no effect, parameters.{target} gives {target} "
                                f"directly in {c}; drop one of them")
        if rp.dist is not None and len(dead) == len(classes):
            raise SpecError(f"{pre}parameters.{ratio}: has no effect, parameters.{target} gives {target} directly in "
                            f"every class; drop one of them")
    if spec.models.get("fee", 0.0) > 0:
        _check_fee_wedge(spec, pre)
    if spec.description is not None and not isinstance(spec.description, str):
        raise SpecError(f"{pre}description: must be a string, got {spec.description!r}")
    if isinstance(spec.actuator, str):
        if spec.actuator not in ACTUATORS:
            raise SpecError(f"{pre}actuator: {_unknown('actuator ' + repr(spec.actuator), str(spec.actuator), ACTUATORS)}")
    elif isinstance(spec.actuator, Mapping):
        weights(spec.actuator, "actuator", ACTUATORS)
    else:
        raise SpecError(f"{pre}actuator: must be one of {', '.join(ACTUATORS)} or a table of their weights, "
                        f"got {spec.actuator!r}")
    if not _is_number(spec.time_scale) or not math.isfinite(spec.time_scale) or spec.time_scale <= 0:
        raise SpecError(f"{pre}time_scale: must be a positive number (the plan's durations times it), got {spec.time_scale!r}")
    if "hydraulic" not in spec.actuators():
        what = (f"the spec's actuator is {spec.actuator!r}" if isinstance(spec.actuator, str)
                else "the spec's actuator mixture gives hydraulic no weight")
        for name in DRIVE_PARAMETERS:
            if name in spec.parameters:
                raise SpecError(f"{pre}parameters.{name}: samples the hydraulic drive, but {what}; "
                                f"add actuator = \"hydraulic\" (or a mixture with it) or drop this entry")


def _check_fee_wedge(spec: MonteCarloSpec, pre: str) -> None:
    """The largest phi + delta a class can draw must leave the FEE a failure wedge
    (else its force is undefined, and under ``jit`` nothing would say so)."""
    for c, w in spec.classes.items():
        if w <= 0:
            continue
        phi_hi = spec.distribution("phi", c).support()[1]
        if spec.derived_in("delta", c):
            delta_hi = spec.distribution("delta_ratio", c).support()[1] * phi_hi
            names = ("phi", "delta_ratio")
        else:
            delta_hi = spec.distribution("delta", c).support()[1]
            names = ("phi", "delta")
        if phi_hi + delta_hi <= _FEE_MAX_PHI_DELTA:
            continue
        entry = f"classes.{c}"
        for name in names:
            p = spec.parameters.get(name)
            if p is not None and (c in p.by_class or p.dist is not None):
                entry = f"parameters.{name}.by_class.{c}" if c in p.by_class else f"parameters.{name}"
                break
        raise SpecError(
            f"{pre}{entry}: with the fee model, phi + delta can reach {math.degrees(phi_hi + delta_hi):.1f} deg in {c}; "
            f"the FEE needs rake ({math.degrees(DEFAULT_RAKE):.0f} deg) + phi + delta <= "
            f"{math.degrees(math.pi - MIN_WEDGE):.0f} deg, i.e. phi + delta <= {math.degrees(_FEE_MAX_PHI_DELTA):.1f} deg"
        )


# ----------------------------------------------------------------------------- parsing


def _parse_weights(value, section: str, known, pre: str) -> dict[str, float]:
    if isinstance(value, str):  # shorthand: one entry with weight 1
        value = {value: 1.0}
    if not isinstance(value, Mapping):
        raise SpecError(f"{pre}{section}: must be a table of weights or one name, got {value!r}")
    out = {}
    for k, w in value.items():
        if not _is_number(w) or not math.isfinite(float(w)):
            raise SpecError(f"{pre}{section}.{k}: weight must be a finite number, got {w!r}")
        out[str(k)] = float(w)
    return out


def _parse_distribution(table, where: str, pre: str) -> Distribution:
    if not isinstance(table, Mapping):
        raise SpecError(f"{pre}{where}: must be a table with dist = ..., got {table!r}")
    if "dist" not in table:
        raise SpecError(f"{pre}{where}.dist: missing; one of {', '.join(DISTRIBUTIONS)}")
    kind = table["dist"]
    if not isinstance(kind, str) or kind not in DISTRIBUTIONS:
        raise SpecError(f"{pre}{where}.dist: {_unknown('distribution ' + repr(kind), str(kind), tuple(DISTRIBUTIONS))}")
    cls = DISTRIBUTIONS[kind]
    for k in table:
        if k != "dist" and k not in cls.keys:
            raise SpecError(f"{pre}{where}.{k}: unknown key for dist = {kind!r} (its keys: {', '.join(cls.keys)})")
    args = {}
    for k in cls.keys:
        if k not in table:
            raise SpecError(f"{pre}{where}.{k}: missing (dist = {kind!r} needs {', '.join(cls.keys)})")
        v = table[k]
        if not _is_number(v) or not math.isfinite(float(v)):
            raise SpecError(f"{pre}{where}.{k}: must be a finite number, got {v!r}")
        args[k] = float(v)
    return cls(**args)


def _parse_parameter(name: str, table, pre: str) -> ParameterSpec:
    where = f"parameters.{name}"
    if name not in _ALL_NAMES:
        raise SpecError(f"{pre}{where}: {_unknown('parameter', name, _ALL_NAMES)}")
    if not isinstance(table, Mapping):
        raise SpecError(f"{pre}{where}: must be a table, got {table!r}")
    rest = {k: v for k, v in table.items() if k != "by_class"}
    dist = _parse_distribution(rest, where, pre) if rest else None
    by_class = {}
    if "by_class" in table:
        bc = table["by_class"]
        if not isinstance(bc, Mapping) or not bc:
            raise SpecError(f"{pre}{where}.by_class: must be a table of [{where}.by_class.<class>] tables")
        by_class = {str(c): _parse_distribution(t, f"{where}.by_class.{c}", pre) for c, t in bc.items()}
    return ParameterSpec(dist=dist, by_class=by_class)


_SECTIONS = ("description", "actuator", "time_scale", "classes", "models", "parameters")


def spec_from_dict(data: Mapping, source: str | None = None) -> MonteCarloSpec:
    """Build and validate a spec from its table (as :mod:`tomllib` reads it).

    Args:
        data: ``{"classes": ..., "models": ..., "parameters": ..., "description": ...}``.
        source: the file it came from, used in messages (``spec`` when omitted).

    Raises:
        SpecError: naming the file and the first invalid entry.
    """
    pre = _prefix(source)
    if not isinstance(data, Mapping):
        raise SpecError(f"{pre}must be a table, got {type(data).__name__}")
    for k in data:
        if k not in _SECTIONS:
            raise SpecError(f"{pre}{k}: {_unknown('section', k, _SECTIONS)}")
    if "classes" not in data:
        raise SpecError(f"{pre}classes: missing; give [classes] with at least one soil class and its weight "
                        f"(known: {', '.join(SOIL_CLASSES)})")
    classes = _parse_weights(data["classes"], "classes", tuple(SOIL_CLASSES), pre)
    models = _parse_weights(data.get("models", {"alekseeva": 1.0}), "models", SOIL_MODELS, pre)
    params_table = data.get("parameters", {})
    if not isinstance(params_table, Mapping):
        raise SpecError(f"{pre}parameters: must be a table of [parameters.<name>] tables")
    parameters = {str(name): _parse_parameter(str(name), t, pre) for name, t in params_table.items()}
    description = data.get("description")
    if description is not None and not isinstance(description, str):
        raise SpecError(f"{pre}description: must be a string, got {description!r}")
    actuator = data.get("actuator", "force")
    if isinstance(actuator, Mapping):  # a mixture: weights, as [classes]
        actuator = _parse_weights(actuator, "actuator", ACTUATORS, pre)
    elif not isinstance(actuator, str):
        raise SpecError(f"{pre}actuator: must be one of {', '.join(ACTUATORS)} (a string) or a table of their weights "
                        f"(actuator = {{force = 0.5, hydraulic = 0.5}}), got {actuator!r}")
    time_scale = data.get("time_scale", 1.0)
    if not _is_number(time_scale):
        raise SpecError(f"{pre}time_scale: must be a positive number, got {time_scale!r}")
    return MonteCarloSpec(classes=classes, models=models, parameters=parameters, source=source, description=description,
                          actuator=actuator, time_scale=float(time_scale))


def load_spec(path: str | os.PathLike) -> MonteCarloSpec:
    """Read and validate a TOML spec file (errors name ``path``)."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(f"{path}: no such spec file" if not path.exists() else f"{path}: not a file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise SpecError(f"{path}: not a UTF-8 text file: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: cannot parse TOML: {exc}") from None
    return spec_from_dict(data, source=str(path))


def spec_to_dict(spec: MonteCarloSpec) -> dict[str, Any]:
    """The spec as a plain table that :func:`spec_from_dict` reads back to an
    equal spec (and ``tomli_w`` can write): weights as given, every distribution
    with its ``dist`` and keys."""
    out: dict[str, Any] = {}
    if spec.description is not None:
        out["description"] = spec.description
    if spec.actuator != "force":  # the defaults are left out: a force-model spec reads as it always did
        out["actuator"] = spec.actuator if isinstance(spec.actuator, str) else {k: float(w) for k, w in spec.actuator.items()}
    if spec.time_scale != 1.0:
        out["time_scale"] = float(spec.time_scale)
    out["classes"] = {k: float(w) for k, w in spec.classes.items()}
    out["models"] = {k: float(w) for k, w in spec.models.items()}
    params = {}
    for name, p in spec.parameters.items():
        t = _dist_to_dict(p.dist) if p.dist is not None else {}
        if p.by_class:
            t["by_class"] = {c: _dist_to_dict(d) for c, d in p.by_class.items()}
        params[name] = t
    if params:
        out["parameters"] = params
    return out


def default_spec_path() -> Path:
    """The shipped example spec, ``montecarlo/data/soils.toml``."""
    return Path(__file__).resolve().parent / "data" / "soils.toml"


def hydraulic_spec_path() -> Path:
    """The shipped example spec on the hydraulic drive, ``montecarlo/data/hydraulic.toml``."""
    return Path(__file__).resolve().parent / "data" / "hydraulic.toml"


# ----------------------------------------------------------------------------- random numbers

@jax.jit
def _stream_bits(seed_words, index_words, stream):
    # key(seed) -> stream -> sample index, each by fold_in: a counter-based
    # derivation, so sample i's numbers depend on (seed, stream, i) only
    def one(lo, hi):
        k = jax.random.fold_in(jax.random.fold_in(jax.random.key(0), seed_words[0]), seed_words[1])
        k = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(k, stream), lo), hi)
        return jax.random.bits(k, (2,), jnp.uint32)

    return jax.vmap(one)(index_words[0], index_words[1])


class _Uniforms:
    """Uniform variates in the open interval (0, 1) for a run of sample indices.

    Stream ``k`` of sample ``i`` comes from JAX's counter-based generator
    (threefry): the key of ``seed`` folded with ``k`` and with ``i``. Its two
    32-bit words give 53 bits, centred in their cell so that neither 0 nor 1
    occurs (the quantile functions are infinite there). Works with or without
    ``jax_enable_x64`` (the bits are combined in numpy).
    """

    def __init__(self, seed: int, index: np.ndarray):
        self.seed = int(seed)
        self.index = np.asarray(index, dtype=np.uint64)
        m32 = np.uint64(0xFFFFFFFF)
        self._seed_words = np.asarray([self.seed & 0xFFFFFFFF, self.seed >> 32], dtype=np.uint32)
        # padded to a power of two (>= 256) so that runs of many sizes share a few compiled shapes
        size = max(256, 1 << int(np.ceil(np.log2(max(self.index.size, 1)))))
        padded = np.concatenate([self.index, np.zeros(size - self.index.size, np.uint64)])
        self._index_words = (
            (padded & m32).astype(np.uint32),
            (padded >> np.uint64(32)).astype(np.uint32),
        )

    def __call__(self, stream: int) -> np.ndarray:
        """``(n,)`` float64 of stream ``stream``, one per sample index."""
        if self.index.size == 0:
            return np.zeros(0)
        words = np.asarray(_stream_bits(self._seed_words, self._index_words, np.uint32(stream)))[: self.index.size].astype(np.uint64)
        bits = ((words[:, 0] >> np.uint64(5)) << np.uint64(26)) | (words[:, 1] >> np.uint64(6))
        return (bits.astype(np.float64) + 0.5) * 2.0**-53


def _categorical(u: np.ndarray, probabilities) -> np.ndarray:
    """Indices drawn with ``probabilities`` by inverting their cumulative sum;
    a zero-probability entry owns an empty interval and is never drawn."""
    cum = np.cumsum(np.asarray(probabilities, dtype=np.float64))
    cum /= cum[-1]
    return np.minimum(np.searchsorted(cum, u, side="right"), len(cum) - 1)


# ----------------------------------------------------------------------------- samples


@dataclasses.dataclass(frozen=True, eq=False)
class Samples:
    """Drawn samples, one row per dig.

    Attributes:
        soil_class: ``(n,)`` unicode, the class of each sample.
        model: ``(n,)`` unicode, the soil-model form of each sample.
        values: ``{name: (n,) float64}`` for ``spec.sampled_names()`` (SI; angles rad);
            the drive's parameters are NaN in the rows of force-model samples.
        start: global index of the first row (sample ``start + k`` is row ``k``).
        actuator: ``(n,)`` unicode, what drives each sample's rams (``ACTUATORS``;
            default: ``"force"`` in every row).
    """

    soil_class: np.ndarray
    model: np.ndarray
    values: dict[str, np.ndarray]
    start: int = 0
    actuator: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.soil_class)
        if self.actuator is None:
            object.__setattr__(self, "actuator", np.full(n, "force"))
        bad = [k for k, v in (("model", self.model), ("actuator", self.actuator),
                              *((f"values[{k!r}]", v) for k, v in self.values.items())) if len(v) != n]
        if bad:
            raise ValueError(f"Samples: {bad[0]} has a different length than soil_class ({n})")

    def __len__(self) -> int:
        return len(self.soil_class)

    @property
    def index(self) -> np.ndarray:
        """``(n,)`` int64 global sample indices."""
        return np.arange(self.start, self.start + len(self), dtype=np.int64)

    def slice(self, start: int, stop: int) -> Samples:
        """Rows ``start:stop`` (positions in this object, clipped like a Python slice)."""
        lo, hi, _ = slice(start, stop).indices(len(self))
        hi = max(lo, hi)
        return Samples(
            soil_class=self.soil_class[lo:hi],
            model=self.model[lo:hi],
            values={k: v[lo:hi] for k, v in self.values.items()},
            start=self.start + lo,
            actuator=self.actuator[lo:hi],
        )

    def columns(self) -> dict[str, np.ndarray]:
        """``{"sample", "soil_class", "model", "actuator", *names}``: the leading columns of a results table."""
        return {"sample": self.index, "soil_class": self.soil_class, "model": self.model, "actuator": self.actuator,
                **self.values}

    def __eq__(self, other) -> bool:
        if not isinstance(other, Samples):
            return NotImplemented
        return (
            self.start == other.start
            and np.array_equal(self.soil_class, other.soil_class)
            and np.array_equal(self.model, other.model)
            and np.array_equal(self.actuator, other.actuator)
            and self.values.keys() == other.values.keys()
            and all(np.array_equal(v, other.values[k], equal_nan=True) for k, v in self.values.items())
        )

    __hash__ = None


def _check_int(value, name: str, lo: int, hi: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: must be an integer, got {value!r}")
    value = int(value)
    if not lo <= value < hi:
        raise ValueError(f"{name}: must be in [{lo}, {hi}), got {value}")
    return value


def draw_samples(spec: MonteCarloSpec, n: int, seed: int, *, start: int = 0) -> Samples:
    """Draw samples ``start .. start + n - 1`` of ``spec`` with ``seed``.

    Per sample: the class from the class mixture, the model from the model
    mixture, each soil quantity from its distribution in that class
    (:meth:`MonteCarloSpec.distribution`), ``delta = delta_ratio * phi`` and
    ``adhesion = adhesion_ratio * cohesion`` where they are derived (where they
    are drawn directly, the ratio columns hold the implied ``delta / phi`` and
    ``adhesion / cohesion``, NaN where the divisor is 0), then the named non-soil
    parameters. With a mixture of actuators each sample draws its actuator too,
    from a stream of its own, and the drive's parameters (drawn for every
    sample, so a sample's value does not depend on the mixture) are NaN where it
    is the force model. Sample ``i`` depends on ``(spec, seed, i)`` only.

    Args:
        spec: the spec.
        n: number of samples (>= 0).
        seed: 0 <= seed < 2**64.
        start: index of the first sample (for drawing one chunk of a run).

    Returns:
        :class:`Samples` with ``start`` set.
    """
    n = _check_int(n, "n", 0, 2**63)
    seed = _check_int(seed, "seed", 0, 2**64)
    start = _check_int(start, "start", 0, 2**63 - n)
    uniforms = _Uniforms(seed, np.arange(start, start + n, dtype=np.uint64))

    def u(name: str) -> np.ndarray:
        return uniforms(STREAMS[name])

    classes = list(spec.classes)
    models = list(spec.models)
    ci = _categorical(u("soil_class"), [spec.classes[c] for c in classes])
    mi = _categorical(u("model"), [spec.models[m] for m in models])
    rows = [np.flatnonzero(ci == k) for k in range(len(classes))]
    values: dict[str, np.ndarray] = {}

    def per_class(name: str, skip=lambda c: False) -> np.ndarray:
        out = np.full(n, np.nan)
        uu = u(name)
        for c, r in zip(classes, rows):
            if r.size and not skip(c):
                out[r] = spec.distribution(name, c).quantile(uu[r])
        return out

    for name in SOIL_PROPERTIES:
        if name not in _DERIVED:
            values[name] = per_class(name)
    for name, (ratio, base) in _DERIVED.items():
        direct = per_class(name, skip=lambda c, nm=name: spec.derived_in(nm, c))
        drawn = per_class(ratio, skip=lambda c, nm=name: not spec.derived_in(nm, c))
        prop, rat = np.empty(n), np.empty(n)
        for c, r in zip(classes, rows):
            if spec.derived_in(name, c):
                prop[r], rat[r] = drawn[r] * values[base][r], drawn[r]
            else:
                b = values[base][r]
                with np.errstate(divide="ignore", invalid="ignore"):
                    rat[r] = np.where(b > 0, direct[r] / np.where(b > 0, b, 1.0), np.nan)
                prop[r] = direct[r]
        values[name], values[ratio] = prop, rat
    if isinstance(spec.actuator, str):
        actuator = np.full(n, spec.actuator)
    else:
        names = list(spec.actuator)
        actuator = np.asarray(names, dtype=str)[_categorical(u("actuator"), [spec.actuator[a] for a in names])]
    for name in NON_SOIL_PARAMETERS:
        if name in spec.parameters:
            values[name] = spec.distribution(name).quantile(u(name))
            if name in DRIVE_PARAMETERS:  # a factor on the drive: none for a force-model sample
                values[name] = np.where(actuator == "hydraulic", values[name], np.nan)
    ordered = {k: values[k] for k in spec.sampled_names()}
    return Samples(
        soil_class=np.asarray(classes, dtype=str)[ci],
        model=np.asarray(models, dtype=str)[mi],
        values=ordered,
        start=start,
        actuator=actuator,
    )
