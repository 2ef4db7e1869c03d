"""Options of the fits, as small frozen objects.

:func:`identification.identify.identify` and
:func:`identification.simulation_error.fit_simulation_error` take their
settings grouped by idea, as diffrax takes ``SaveAt`` or a step-size
controller, instead of a long list of keywords:

* :class:`Prior`: the Gaussian prior on the physical constants;
* :class:`Shooting`: the multiple-shooting problem of the simulation-error fit
  (window length, RK4 sub-steps, force hold, delay padding, continuity weight);
* :class:`Solver`: the simulation-error fit's solver and its stopping rules;
* :class:`Selection`: which samples and windows of the logs the fits leave out;
* :class:`Equations`: how the equation-based fits (``"ls"``, ``"equation"``)
  write and weight the equations of motion.

Each checks its fields when made and raises a :class:`ValueError` naming the
field. The defaults are the fits' defaults. This module imports nothing
heavy (no JAX), so the objects can be made before a fit is set up.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from types import MappingProxyType

import numpy as np

FORCE_HOLDS = ("zero-order", "linear", "linear-held")  # how a logged force acts between samples
SOLVERS = ("block",)  # the simulation-error fit's solvers
FORMS = ("integral", "acceleration")  # the equation of motion of the equation-based fits
DEFAULT_INTERVAL_S = 0.1  # s: integral-form interval (20 samples at 200 Hz)
DEFAULT_STALL_SPEED = 0.05  # m/s: five times the soil's default velocity scale
DEFAULT_SWITCH_FRACTION = 0.2  # a ram force jumping by this fraction of its push limit in one sample is switching


def _number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _positive(name: str, value) -> float:
    """``value`` as a float, if it is a positive finite number."""
    if not (_number(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be a positive finite number, got {value!r}")
    return float(value)


def _count(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: must be an integer >= 1, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class Prior:
    """Gaussian prior on the fitted physical constants, centred on the prior
    machine and soil: the rows ``sqrt(weight) (z - z0) / width`` with ``z`` the
    log-parametrised constants (see
    :func:`identification.equation_error.fit_equation_error`).

    Attributes:
        width: ``None`` (default: no prior), one width for every fitted
            constant (in ``z`` units: 0.5 lets a positive constant move by
            about a factor e^0.5 at one standard deviation), or a mapping of
            :data:`identification.equation_error.PHYSICAL_NAMES` to widths.
        weight: factor on the prior rows' squares, >= 0 (default 1).
    """

    width: float | Mapping[str, float] | None = None
    weight: float = 1.0

    def __post_init__(self):
        if isinstance(self.width, Mapping):
            for key, value in self.width.items():
                if not isinstance(key, str):
                    raise ValueError(f"Prior.width: parameter names must be strings, got {key!r}")
                _positive(f"Prior.width[{key!r}]", value)
            object.__setattr__(self, "width", MappingProxyType(dict(self.width)))
        elif self.width is not None:
            object.__setattr__(self, "width", _positive("Prior.width", self.width))
        if not (_number(self.weight) and math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"Prior.weight: must be finite and >= 0, got {self.weight!r}")
        object.__setattr__(self, "weight", float(self.weight))

    def as_dict(self) -> dict:
        """``{"width", "weight"}`` for a report (a mapping as a plain dict)."""
        width = dict(self.width) if isinstance(self.width, Mapping) else self.width
        return {"width": width, "weight": float(self.weight)}


@dataclasses.dataclass(frozen=True)
class Shooting:
    """The multiple-shooting problem of the simulation-error fit.

    Attributes:
        window_s: window length, s, when logs are cut into windows (default
            0.1: long open-loop windows drift far from the data from a poor
            start and can diverge in the soil).
        substeps: RK4 steps per sample period of the rollouts (the
            simulator's step: the same as the data were simulated with), or
            ``None`` (default): one for
            :func:`~identification.simulation_error.fit_simulation_error`;
            for :func:`~identification.identify.identify`, steps of at most
            1 ms, or one per control period of ``"linear-held"`` logs.
        force_hold: how the logged force acts between samples, one of
            :data:`FORCE_HOLDS` or one per log, or ``None`` (default):
            ``"zero-order"`` for ``fit_simulation_error``; ``identify`` takes
            its ``hold`` or each log's sidecar instead, and refuses this field.
        max_delay: largest force delay that can be fitted, s (the forces'
            padding; used with the ``"delay"`` sensor term; default 0.05).
        continuity_weight: factor on the continuity and pin rows, relative to
            an angle row (default 1e3).
    """

    window_s: float = 0.1
    substeps: int | None = None
    force_hold: str | tuple[str, ...] | None = None
    max_delay: float = 0.05
    continuity_weight: float = 1e3

    def __post_init__(self):
        object.__setattr__(self, "window_s", _positive("Shooting.window_s", self.window_s))
        if self.substeps is not None:
            object.__setattr__(self, "substeps", _count("Shooting.substeps", self.substeps))
        if self.force_hold is not None:
            holds = (self.force_hold,) if isinstance(self.force_hold, str) else tuple(self.force_hold)
            bad = [h for h in holds if h not in FORCE_HOLDS]
            if bad or not holds:
                raise ValueError(f"Shooting.force_hold: expected one of {FORCE_HOLDS} or one per log, got {self.force_hold!r}")
            if not isinstance(self.force_hold, str):
                object.__setattr__(self, "force_hold", holds)
        object.__setattr__(self, "max_delay", _positive("Shooting.max_delay", self.max_delay))
        object.__setattr__(self, "continuity_weight", _positive("Shooting.continuity_weight", self.continuity_weight))


@dataclasses.dataclass(frozen=True)
class Solver:
    """The simulation-error fit's solver and its stopping rules.

    Attributes:
        name: ``"block"``, the only one (:data:`SOLVERS`): the project's
            Levenberg-Marquardt (:mod:`exdyn_jax.levenberg_marquardt`) with
            the block solve of multiple shooting.
        max_steps: step limit of each of the two parameter stages (default 100).
        state_steps: step limit of the first stage, the window states alone
            (default 20).
        max_step: largest change of a shared unknown per step (``z`` units:
            1 is a factor e on a positive constant; default 1).
        rtol, atol: stop when a step changes every unknown by at most
            ``atol + rtol |x|`` and the cost by at most ``atol + rtol cost``
            (defaults 1e-10, 1e-12).
        svd_rtol: relative singular-value threshold of the undetermined
            directions (default 1e-7).
    """

    name: str = "block"
    max_steps: int = 100
    state_steps: int = 20
    max_step: float = 1.0
    rtol: float = 1e-10
    atol: float = 1e-12
    svd_rtol: float = 1e-7

    def __post_init__(self):
        if self.name not in SOLVERS:
            raise ValueError(f"Solver.name: expected one of {SOLVERS}, got {self.name!r}")
        object.__setattr__(self, "max_steps", _count("Solver.max_steps", self.max_steps))
        object.__setattr__(self, "state_steps", _count("Solver.state_steps", self.state_steps))
        for field in ("max_step", "rtol", "atol", "svd_rtol"):
            object.__setattr__(self, field, _positive(f"Solver.{field}", getattr(self, field)))


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which samples (equation-based fits) and windows (simulation-error fit)
    the fits leave out; see :mod:`identification.identify`.

    Attributes:
        exclude_stall: leave out where the edge is in the soil but nearly at
            rest (default True).
        stall_speed: the edge speed below which it counts as at rest, m/s
            (default 0.05).
        switch_fraction: leave out where a ram force jumps by more than this
            fraction of its push limit from one sample to the next (default
            0.2); ``None`` or 0 keeps such samples.
        reject: least squares' outlier threshold in robust standard deviations
            (:func:`identification.least_squares.fit_least_squares`), or
            ``None`` (default: no rejection).
    """

    exclude_stall: bool = True
    stall_speed: float = DEFAULT_STALL_SPEED
    switch_fraction: float | None = DEFAULT_SWITCH_FRACTION
    reject: float | None = None

    def __post_init__(self):
        if not isinstance(self.exclude_stall, (bool, np.bool_)):
            raise ValueError(f"Selection.exclude_stall: must be True or False, got {self.exclude_stall!r}")
        if not (_number(self.stall_speed) and math.isfinite(self.stall_speed) and self.stall_speed >= 0):
            raise ValueError(f"Selection.stall_speed: must be >= 0 m/s, got {self.stall_speed!r}")
        object.__setattr__(self, "stall_speed", float(self.stall_speed))
        if self.switch_fraction is not None and not (
                _number(self.switch_fraction) and math.isfinite(self.switch_fraction) and self.switch_fraction >= 0):
            raise ValueError(f"Selection.switch_fraction: must be >= 0 (a fraction of the push limit) or None, got {self.switch_fraction!r}")
        if self.reject is not None:
            object.__setattr__(self, "reject", _positive("Selection.reject", self.reject))


@dataclasses.dataclass(frozen=True)
class Equations:
    """How the equation-based fits (least squares, which every method of
    :func:`~identification.identify.identify` runs first, and the
    equation-error fit) write and weight the equations of motion.

    Attributes:
        form: ``"integral"`` (default: the momentum form over intervals of
            ``interval_s``, :mod:`identification.momentum`: no accelerations)
            or ``"acceleration"`` (one equation per sample, smoothed ``qdd``).
        interval_s: integral-form interval, s (rounded to whole sample
            periods; default 0.1).
        reweight: weight each training log's joint equations by 1 / the RMS
            of its least-squares residual and fit again (two-step weighted
            least squares; default True).
    """

    form: str = "integral"
    interval_s: float = DEFAULT_INTERVAL_S
    reweight: bool = True

    def __post_init__(self):
        if self.form not in FORMS:
            raise ValueError(f"Equations.form: expected one of {', '.join(FORMS)}, got {self.form!r}")
        object.__setattr__(self, "interval_s", _positive("Equations.interval_s", self.interval_s))
        if not isinstance(self.reweight, (bool, np.bool_)):
            raise ValueError(f"Equations.reweight: must be True or False, got {self.reweight!r}")


__all__ = [
    "DEFAULT_INTERVAL_S",
    "DEFAULT_STALL_SPEED",
    "DEFAULT_SWITCH_FRACTION",
    "FORCE_HOLDS",
    "FORMS",
    "SOLVERS",
    "Equations",
    "Prior",
    "Selection",
    "Shooting",
    "Solver",
]
