"""The tuning target: what step responses the gains must give, and the check.

A :class:`TuningSpec` says what the nominal experiments must reach (overshoot
within a tolerance of the target, settling no later than the target) and what
the worst experiment of the robust set may reach. :func:`check_spec` applies it
to exact metrics and says which constraints hold and by how much the others fail.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from tuning.experiments import GROUP_NAMES, StepExperiments
from tuning.metrics import ExactMetrics


class SpecError(ValueError):
    """A tuning spec is invalid; the message names the option."""


@dataclasses.dataclass(frozen=True)
class TuningSpec:
    """Step-response targets (percent and seconds).

    Attributes:
        overshoot: target percent overshoot of the nominal experiments (10).
        settling_time: latest settling time of the nominal experiments, s (0.1).
        band: settling band, a fraction of the step (0.02: 2 %).
        overshoot_tolerance: the nominal overshoot must lie within this many
            percentage points of the target (0.5).
        robust_overshoot: largest overshoot allowed on any experiment of the
            robust set, percent (12).
        robust_settling_time: latest settling time allowed on any experiment of
            the robust set, s (0.12).
    """

    overshoot: float = 10.0
    settling_time: float = 0.1
    band: float = 0.02
    overshoot_tolerance: float = 0.5
    robust_overshoot: float = 12.0
    robust_settling_time: float = 0.12

    def __post_init__(self):
        validate_spec(self)


def validate_spec(spec: TuningSpec) -> TuningSpec:
    """Raise :class:`SpecError` naming the first invalid option."""

    def finite(name):
        v = getattr(spec, name)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SpecError(f"{name}: must be a finite number, got {v!r}")
        return float(v)

    os_ = finite("overshoot")
    if not 0.0 < os_ < 100.0:
        raise SpecError(f"overshoot: must be a percentage in (0, 100), got {os_}")
    if not finite("settling_time") > 0.0:
        raise SpecError(f"settling_time: must be positive (s), got {spec.settling_time}")
    if not 0.0 < finite("band") < 1.0:
        raise SpecError(f"band: must be a fraction in (0, 1), got {spec.band}")
    if not finite("overshoot_tolerance") > 0.0:
        raise SpecError(f"overshoot_tolerance: must be positive (percentage points), got {spec.overshoot_tolerance}")
    ro = finite("robust_overshoot")
    if not os_ <= ro < 100.0:
        raise SpecError(f"robust_overshoot: must be in [overshoot = {os_}, 100), got {ro}")
    rs = finite("robust_settling_time")
    if not rs >= spec.settling_time:
        raise SpecError(f"robust_settling_time: must be at least settling_time = {spec.settling_time} s, got {rs}")
    return spec


@dataclasses.dataclass(frozen=True)
class SpecCheck:
    """Result of :func:`check_spec`.

    Attributes:
        met: every constraint holds.
        constraints: ``{name: {"value", "limit", "met", "joint", "experiment"}}``
            per joint: ``nominal overshoot low/high``, ``nominal settling``,
            ``robust overshoot``, ``robust settling``.
        binding: names of the constraints that fail (empty when met), worst first.
        worst: per joint, ``{"overshoot", "settling_time"}`` over the robust set.
    """

    met: bool
    constraints: dict[str, Any]
    binding: list[str]
    worst: dict[str, Any]


def check_spec(spec: TuningSpec, experiments: StepExperiments, metrics: ExactMetrics, horizon: float) -> SpecCheck:
    """Check exact metrics of ``experiments`` against ``spec``. Unsettled
    responses count as settling at ``horizon``."""
    nominal = np.asarray(experiments.nominal, bool)
    joint = np.asarray(experiments.joint, int)
    ts = metrics.settling_or_horizon(horizon)
    os_ = np.asarray(metrics.overshoot)
    constraints: dict[str, Any] = {}
    violations: list[tuple[float, str]] = []
    worst = {}

    def add(name, value, limit, upper, j, k):
        met = bool(value <= limit) if upper else bool(value >= limit)
        scale = spec.overshoot_tolerance if "overshoot" in name else spec.settling_time
        constraints[name] = {"value": float(value), "limit": float(limit), "met": met, "joint": GROUP_NAMES[j], "experiment": experiments.labels[k]}
        if not met:
            violations.append((abs(value - limit) / scale, name))

    for j in sorted(set(joint.tolist())):
        name = GROUP_NAMES[j]
        on_joint = np.flatnonzero(joint == j)
        k_r_os = on_joint[int(np.argmax(os_[on_joint]))]
        k_r_ts = on_joint[int(np.argmax(ts[on_joint]))]
        worst[name] = {"overshoot": float(os_[k_r_os]), "settling_time": float(ts[k_r_ts])}
        nom = np.flatnonzero(nominal & (joint == j))
        for k in nom:
            add(f"{name}: nominal overshoot >= {spec.overshoot - spec.overshoot_tolerance:g} %", os_[k], spec.overshoot - spec.overshoot_tolerance, False, j, k)
            add(f"{name}: nominal overshoot <= {spec.overshoot + spec.overshoot_tolerance:g} %", os_[k], spec.overshoot + spec.overshoot_tolerance, True, j, k)
            add(f"{name}: nominal settling <= {spec.settling_time:g} s", ts[k], spec.settling_time, True, j, k)
        add(f"{name}: robust overshoot <= {spec.robust_overshoot:g} %", os_[k_r_os], spec.robust_overshoot, True, j, k_r_os)
        add(f"{name}: robust settling <= {spec.robust_settling_time:g} s", ts[k_r_ts], spec.robust_settling_time, True, j, k_r_ts)
    binding = [name for _, name in sorted(violations, reverse=True)]
    return SpecCheck(met=not binding, constraints=constraints, binding=binding, worst=worst)


__all__ = ["SpecCheck", "SpecError", "TuningSpec", "check_spec", "validate_spec"]
