"""From recorded digs to a fitted machine and soil: the pipeline behind ``exdyn identify``.

:func:`identify` takes loaded logs (:func:`identification.data.load_logs`), a
prior machine and a prior soil, and runs one estimator on the training logs:

* ``"ls"``: linear least squares on the base parameters
  (:func:`identification.least_squares.fit_least_squares_integral`, or
  :func:`~identification.least_squares.fit_least_squares` with
  ``form="acceleration"``); the machine it writes is the physical machine
  nearest the prior with those base parameters (a machine file needs masses
  and inertias, not their combinations);
* ``"equation"``: the physically consistent equation-error fit
  (:func:`identification.equation_error.fit_equation_error_rows` on the
  integral form's equations, or
  :func:`~identification.equation_error.fit_equation_error` per sample);
* ``"simulation"``: the multiple-shooting simulation-error fit
  (:func:`identification.simulation_error.fit_simulation_error`).

Whatever the estimator, the report gives the *base parameters* (the
combinations the data determine, found by least squares on the training data)
with standard errors, so that methods compare on the same footing, plus the
estimator's own estimates, the identifiability statements and the prediction
error on held-out logs.

Known per log, not fitted: the cut's slice depth ``h``, width ``b`` and the
bucket volume ``V_b`` (eq. 86). Each comes from, in order: the caller's
``cut_depths``; the log's sidecar (``cut_depth_m``, ``cut_width_m``,
``bucket_volume_m3``); for ``h`` only, the depth the edge reached below the
ground line in the log; else the prior soil.

Samples the equation-error estimators leave out (:class:`~identification.options.Selection`,
``exclude_stall``): where the edge is in the soil but nearly at rest (edge
speed below ``stall_speed``). There
the soil force's direction is set by the regularised velocity of eq. (86) and
changes faster than the samples resolve (the plant is stiff), so the smoothed
accelerations do not describe it. Where a ram switches (its force jumps by more
than ``switch_fraction`` of its push limit from one sample to the next, as the
rams of a stiff closed loop do when they bang between their limits), the
samples around the jump go too: the motion between two samples is not what
the samples show. The first and last half smoothing window of each log go
too (the filter is one-sided there). The simulation-error fit leaves out
the windows with a stall in them (:func:`simulation_window_mask`): there the
open-loop rollout is too sensitive to linearise; and the windows in which a
ram switches: the rollout is driven by the logged samples, and how the force
went between two of them is not in the log.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.levenberg_marquardt import LMOptions, least_squares
from exdyn_jax.machine import Machine
from exdyn_jax.soil import AlekseevaSoil
from identification.data import DigLog, LogError, Windows, edge_kinematics, select_windows, split_windows
from identification.equation_error import theta_of_unconstrained
from identification.holdout import stack_logs
from identification.momentum import HOLDS, integral_rows
from identification.options import (  # the defaults stay importable from here
    DEFAULT_STALL_SPEED,
    DEFAULT_SWITCH_FRACTION,
    Equations,
    Prior,
    Selection,
    Shooting,
    Solver,
)

METHODS = ("ls", "equation", "simulation")
STARTS = ("auto", "ls", "prior")  # the simulation-error fit's start
EQUATION_OPTIMIZERS = ("lm", "lbfgs", "adam")  # the equation-error fit's optimiser
_OPTIMIZER_NAMES = {"lm": "Levenberg-Marquardt (exdyn_jax.levenberg_marquardt)", "lbfgs": "optax L-BFGS", "adam": "optax Adam"}
MISFIT_VARIANCE = 10.0  # above this residual variance (in angle-noise units) the simulation-error fit warns
FIT_GROUPS = ("inertial", "friction", "soil")
SIMULATION_STEP = 1e-3  # s: the RK4 step of the simulation-error fit is at most this (exdyn dig's default)


class IdentifyError(ValueError):
    """Bad options or data for :func:`identify` (names the option or log)."""


# ----------------------------------------------------------------------------- per-log soil geometry


def _label(log: DigLog, i: int) -> str:
    return str(log.source) if log.source is not None else f"log {i}"


def measured_cut_depth(log: DigLog) -> float | None:
    """Depth the edge reached below the log's ground line, m (``None`` if it
    never went below it)."""
    depth = float(log.ground_height - np.min(log.tip[:, 1]))
    return depth if depth > 0 else None


def log_soil(log: DigLog, prior: AlekseevaSoil, cut_depth: float | None = None, index: int = 0) -> tuple[AlekseevaSoil, dict[str, Any]]:
    """The prior soil with this log's cut geometry, and where each value came from.

    Returns ``(soil, sources)`` with ``sources`` = ``{"h": (value, source), ...}``
    (sources ``"option"``, ``"sidecar"``, ``"measured"``, ``"prior"``).
    """
    where = _label(log, index)
    if is_free_air(log):
        return prior, {f: {"value": float(getattr(prior, f)), "source": "free air (no soil)"} for f in ("h", "b", "V_b")}
    out: dict[str, Any] = {}
    values = {}
    for field, key in (("h", "cut_depth_m"), ("b", "cut_width_m"), ("V_b", "bucket_volume_m3")):
        side = log.meta.get(key)
        if field == "h" and cut_depth is not None:
            value, source = float(cut_depth), "option"
        elif side is not None:
            if isinstance(side, bool) or not isinstance(side, (int, float)) or not (math.isfinite(side) and side > 0):
                raise IdentifyError(f"{where}: sidecar {key}: must be a positive number, got {side!r}")
            value, source = float(side), "sidecar"
        elif field == "h" and measured_cut_depth(log) is not None:
            value, source = measured_cut_depth(log), "measured"
        else:
            value, source = float(getattr(prior, field)), "prior"
        values[field] = np.float64(value)
        out[field] = {"value": value, "source": source}
    return dataclasses.replace(prior, **values), out


FREE_AIR_GROUND = -1.0e6  # m: a ground line no edge reaches


def is_free_air(log: DigLog) -> bool:
    """Whether the log's sidecar says no soil was touched (``free_air: true``)."""
    return bool(log.meta.get("free_air", False))


def without_soil(log: DigLog) -> DigLog:
    """A free-air log as the soil model must see it: ground line out of reach,
    never engaged, no cut (whatever ground line its sidecar gives)."""
    n = len(log)
    contact = dataclasses.replace(log.contact, ground_height=FREE_AIR_GROUND)
    return dataclasses.replace(log, contact=contact, ground_height=FREE_AIR_GROUND, engaged=np.zeros(n, bool), cut_length=np.zeros(n))


# ----------------------------------------------------------------------------- stacking logs


def _select(stacked, mask):
    """The samples ``mask`` of a :class:`identification.holdout.StackedLogs`."""
    m = np.asarray(mask, bool)
    per = lambda x: np.asarray(x)[m] if np.ndim(x) >= 1 and np.shape(x)[0] == m.shape[0] else x
    return stacked._replace(
        t=stacked.t[m], q=stacked.q[m], qd=stacked.qd[m], qdd=stacked.qdd[m], ram_force=stacked.ram_force[m],
        cut_length=stacked.cut_length[m], log_index=stacked.log_index[m],
        soil_groups=None if stacked.soil_groups is None else stacked.soil_groups[m],
        contact=jax.tree_util.tree_map(per, stacked.contact),
        soil=None if stacked.soil is None else jax.tree_util.tree_map(per, stacked.soil),
    )


def edge_speed(machine: Machine, q, qd) -> np.ndarray:
    """``(N,)`` speed of the bucket edge, m/s, at ``q``, ``qd`` ``(N, 3)``."""
    vel = edge_kinematics(machine, q, qd)[1]
    return np.hypot(vel[:, 0], vel[:, 1])


def _dilate(mask: np.ndarray, half: int) -> np.ndarray:
    if not half or not mask.any():
        return mask
    return np.convolve(mask.astype(float), np.ones(2 * half + 1), mode="same") > 0


def _stalled(machine: Machine, log: DigLog, stall_speed: float) -> np.ndarray:
    """``(N,)`` bool: the edge is in the soil and slower than ``stall_speed`` (m/s)."""
    speed = edge_speed(machine, log.q, log.qd)
    return log.engaged & (speed < stall_speed)


def equation_mask(machine: Machine, log: DigLog, selection: Selection = Selection()) -> np.ndarray:
    """``(N,)`` bool: the samples of ``log`` the equation-error estimators use
    with ``selection``'s ``exclude_stall``, ``stall_speed`` and
    ``switch_fraction`` (see the module docstring)."""
    from exdyn_jax.rams import ram_force_limits

    n = len(log)
    keep = np.ones(n, bool)
    w = log.smoothing.window_samples or 1
    half = w // 2
    if half:
        keep[:half] = False
        keep[n - half:] = False
    if selection.exclude_stall:
        keep &= ~_dilate(_stalled(machine, log, selection.stall_speed), half)  # the smoothing spreads a stall over its window
    if selection.switch_fraction:
        push = np.asarray(ram_force_limits(machine)[1], np.float64)
        jump = np.abs(np.diff(np.asarray(log.ram_force, np.float64), axis=0)) > selection.switch_fraction * push
        switching = np.zeros(n, bool)
        switching[:-1] |= jump.any(axis=1)
        switching[1:] |= jump.any(axis=1)
        keep &= ~_dilate(switching, max(half, 1))
    return keep


def _with_logged_rates(machine: Machine, log: DigLog) -> DigLog:
    """``log`` with its logged angles and rates as ``q``, ``qd`` (and the edge
    signals recomputed from them) when it has rate columns, else as it is."""
    from identification.data import edge_signals

    if log.qd_measured is None:
        return log
    q, qd = np.asarray(log.q_measured, np.float64), np.asarray(log.qd_measured, np.float64)
    tip, engaged, cut = edge_signals(machine, log.t, q, qd, log.contact, float(log.cut_length[0]))
    if log.meta.get("cut_length_from") == "column":
        cut = log.cut_length
    return dataclasses.replace(log, q=q, qd=qd, tip=tip, engaged=engaged, cut_length=cut)


def simulation_window_mask(machine: Machine, logs: Sequence[DigLog], windows, selection: Selection = Selection()) -> np.ndarray:
    """``(W,)`` bool: the windows the simulation-error fit uses, by
    ``selection`` (:class:`~identification.options.Selection`).

    With ``exclude_stall``, a window is left out if the edge is in the soil and
    slower than ``stall_speed`` anywhere in it or within half a smoothing window
    of it. There the soil force's direction follows the regularised edge
    velocity and turns within a fraction of a millisecond: the open-loop
    rollout of such a window is so sensitive to its start state (measured:
    end-state derivatives of 1e13 after the first stage on the 60 s benchmark)
    that one of them stalls Levenberg-Marquardt for every other window.

    With ``switch_fraction`` (as :func:`equation_mask`), a window is left out if
    a ram force jumps by more than that fraction of its push limit between two
    of its samples. When and how a ram switched between two samples is not in
    the log, so a rollout driven by the samples (held or interpolated) pushes
    the machine with the wrong force for part of a sample period. On the 60 s
    benchmark's noise-free logs, the 5 % of windows with the largest misfit
    held about 80 % of the fit's cost, and every one of them had such a jump."""
    stalled, switching = _window_exclusions(machine, logs, windows, selection)
    return ~(stalled | switching)


def _window_exclusions(machine: Machine, logs: Sequence[DigLog], windows, selection: Selection) -> tuple[np.ndarray, np.ndarray]:
    """``(W,)`` bool each: the windows with the edge stalled in the soil (all
    False without ``exclude_stall``) and those with a ram switching (all
    False without ``switch_fraction``); see :func:`simulation_window_mask`."""
    from exdyn_jax.rams import ram_force_limits

    stalled = np.zeros(np.shape(windows.start), bool)
    switching = np.zeros(np.shape(windows.start), bool)
    m = np.shape(windows.t)[1]
    push = np.asarray(ram_force_limits(machine)[1], np.float64)
    for i, log in enumerate(logs):
        mine = np.flatnonzero(np.asarray(windows.log_index) == i)
        if selection.exclude_stall:
            half = (log.smoothing.window_samples or 1) // 2
            stall = _dilate(_stalled(machine, log, selection.stall_speed), max(half, 1))
            for w in mine:
                a = int(windows.start[w])
                stalled[w] = stall[a:a + m].any()
        if selection.switch_fraction:
            # jump[j]: the force changes too much from sample j to j + 1
            jump = (np.abs(np.diff(np.asarray(log.ram_force, np.float64), axis=0)) > selection.switch_fraction * push).any(axis=1)
            for w in mine:
                a = int(windows.start[w])
                switching[w] = jump[a:a + m - 1].any()
    return stalled, switching


def _log_hold(log: DigLog, hold: str | None) -> str:
    """The force hold of a log (the integral form's and the simulation-error
    rollout's): ``hold`` when given, else the sidecar's ``force_hold``
    (``"zero-order"`` or ``"linear-held"``), else ``"linear"``."""
    return hold or (log.meta["force_hold"] if log.meta.get("force_hold") in HOLDS else "linear")


def _rollout_substeps(logs: Sequence[DigLog], hold: str | None) -> int:
    """RK4 sub-steps per sample period of the open-loop rollouts (one sample
    rate for all logs): one per control period where the logs are
    ``"linear-held"``, else steps of at most :data:`SIMULATION_STEP`."""
    dt = 1.0 / logs[0].sample_rate
    held_steps = {round(dt / _hold_period(log)) for log in logs if _log_hold(log, hold) == "linear-held"}
    if len(held_steps) > 1:
        raise IdentifyError(f"logs: the 'linear-held' logs' controllers hold for different numbers of sample sub-periods "
                            f"({sorted(held_steps)}); the rollouts take one sub-step per hold period, one count for all logs")
    if held_steps:  # one RK4 sub-step per period the controller held its output
        return max(1, held_steps.pop())
    return max(1, math.ceil(dt / SIMULATION_STEP - 1e-9))


def _simulation_windows(machine: Machine, train: Sequence[DigLog], window_s: float,
                        selection: Selection) -> tuple[Windows, dict[str, int], list[str]]:
    """The simulation-error fit's windows of ``train`` (those with the edge
    stalled in the soil or a ram switching left out), their counts for the
    report, and what was left out, in words."""
    try:
        windows = split_windows(train, window_s)
    except LogError as exc:
        raise IdentifyError(f"window_s: {exc}") from exc
    stalls, switching = _window_exclusions(machine, train, windows, selection)
    keep = ~(stalls | switching)
    if not keep.any():
        raise IdentifyError(f"logs: every one of the {keep.size} simulation windows has the edge stalled in the soil "
                            "or a ram switching; use --keep-stall, --switch-fraction 0 or other logs")
    switches = switching & ~stalls  # counted once: a window with both is a stall
    counts = {"used": int(keep.sum()), "of": int(keep.size), "stall": int(stalls.sum()), "switching": int(switches.sum())}
    why = [f"{int(n.sum())} with the edge stalled in the soil" if n is stalls else f"{int(n.sum())} with a ram switching"
           for n in (stalls, switches) if n.any()]
    return select_windows(windows, keep), counts, why


def _hold_period(log: DigLog) -> float:
    """s: how long the log's controller held each output (``"linear-held"``):
    one over the sidecar's ``controller_rate_hz``, else :data:`SIMULATION_STEP`."""
    rate = log.meta.get("controller_rate_hz")
    if rate is None:
        return SIMULATION_STEP
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (math.isfinite(rate) and rate > 0):
        raise IdentifyError(f"{log.source or 'log'}: sidecar controller_rate_hz: expected a positive number (Hz), got {rate!r}")
    return 1.0 / float(rate)


def interval_segments(keep: np.ndarray, log_index: np.ndarray) -> np.ndarray:
    """Segment ids of the kept samples: a new segment at each left-out sample
    and at each new log, so that no integral-form interval spans either."""
    idx = np.flatnonzero(keep)
    new = (np.diff(idx) != 1) | (np.diff(log_index[idx]) != 0)
    return np.concatenate([[0], np.cumsum(new)])


# ----------------------------------------------------------------------------- base parameters of any fit


def nearest_physical(machine: Machine, soil: AlekseevaSoil | None, B, beta, fit: Sequence[str], n_digs: int | None,
                     *, prior_rel: float = 1e-4, max_steps: int = 200):
    """The physical machine (and soil constants) whose base parameters are
    ``beta``, nearest the prior where the data leave freedom.

    Solves ``min_z sum_i ((B theta(z) - beta)_i / |beta_i|)^2 + prior_rel^2
    |z - z0|^2`` over the fitted entries of the log-parametrised physical
    constants ``z`` (the project's Levenberg-Marquardt,
    :func:`exdyn_jax.levenberg_marquardt.least_squares`), so masses, distances,
    inertias, friction and soil constants stay positive. Undetermined base
    parameters (NaN) are left out.

    Returns:
        ``(machine, soil, p, mismatch)``: the fitted machine, the soil with the
        fitted constants (``(G,)`` leaves with ``n_digs``) or None, the
        physical values ``p`` and the largest relative mismatch
        ``|B theta - beta| / |beta|`` left.
    """
    from identification.equation_error import GROUPS, N_MACHINE_PHYSICAL, physical_values, to_unconstrained

    g = 1 if n_digs is None else n_digs
    p0 = np.asarray(physical_values(machine, soil), dtype=np.float64)
    p0 = np.concatenate([p0[:N_MACHINE_PHYSICAL], np.tile(p0[N_MACHINE_PHYSICAL:], g)]) if soil is not None else p0[:N_MACHINE_PHYSICAL]
    z0 = np.asarray(to_unconstrained(jnp.asarray(p0)))
    free = [i for grp in fit if grp != "soil" for i in GROUPS[grp]]
    if "soil" in fit and soil is not None:
        free += list(range(N_MACHINE_PHYSICAL, N_MACHINE_PHYSICAL + 3 * g))
    free = np.asarray(sorted(free))
    beta = np.asarray(beta, dtype=np.float64)
    rows = np.isfinite(beta) & (beta != 0)
    Bj = jnp.asarray(np.asarray(B)[rows])
    target, scale = jnp.asarray(beta[rows]), jnp.asarray(np.abs(beta[rows]))
    k_p = jnp.full(g, 1.0 if soil is None else float(soil.k_p))
    p, fitted_machine, predicted = _nearest_physical_solve(machine, Bj, target, scale, jnp.asarray(z0), k_p, prior_rel,
                                                           free=tuple(int(i) for i in free), max_steps=int(max_steps))
    p = np.asarray(p)
    mismatch = float(np.max(np.abs(np.asarray(predicted) - beta[rows]) / np.abs(beta[rows]))) if rows.any() else 0.0
    fitted_machine = jax.tree_util.tree_map(np.asarray, fitted_machine)
    fitted_soil = None
    if soil is not None:
        sp = p[N_MACHINE_PHYSICAL:].reshape(g, 3)
        pick = (lambda col: np.float64(sp[0, col])) if n_digs is None else (lambda col: sp[:, col].copy())
        fitted_soil = dataclasses.replace(soil, k_s=pick(0), mu=pick(1) / soil.N, eps=pick(2))
    return fitted_machine, fitted_soil, p, mismatch


@functools.partial(jax.jit, static_argnames=("free", "max_steps"))
def _nearest_physical_solve(machine: Machine, Bj, target, scale, z0, k_p, prior_rel, *, free: tuple[int, ...], max_steps: int):
    """:func:`nearest_physical`'s solve as one compiled program (run op by op,
    each small step compiles on its own: seconds beside a background
    compilation). Returns the physical values ``p``, the machine with them,
    and its base parameters ``Bj theta``."""
    from identification.equation_error import machine_with_physical, to_physical

    idx = jnp.asarray(free, dtype=int)

    def theta_of(z):
        return theta_of_unconstrained(machine, z, k_p)[: Bj.shape[1]]

    def residual(zf, _args):
        z = z0.at[idx].set(zf)
        return jnp.concatenate([(Bj @ theta_of(z) - target) / scale, prior_rel * (zf - z0[idx])])

    sol = least_squares(residual, z0[idx], None, LMOptions(max_steps=max_steps, rtol=1e-12, atol=1e-12))
    z = z0.at[idx].set(sol.x)
    p = to_physical(z)
    return p, machine_with_physical(machine, p), Bj @ theta_of(z)


# ----------------------------------------------------------------------------- the result


@dataclasses.dataclass
class Identification:
    """What :func:`identify` found (NumPy arrays, SI units).

    Attributes:
        method: ``"ls"``, ``"equation"`` or ``"simulation"``.
        machine: the fitted :class:`~exdyn_jax.machine.Machine`.
        soils: the fitted soil of each training log (the same constants for
            all when the soil is shared), or ``None`` entries without a soil.
        base_names: ``(r,)`` the base parameters (the combinations the data
            determine), from least squares on the training data.
        base_estimate, base_std_error: ``(r,)`` this method's values of them
            (NaN / ``inf`` where undetermined).
        result: the estimator's own result object.
        ls: the least-squares result on the training data (the reference of
            ``base_names``).
        train, holdout: the training and held-out logs.
        masks: per training log, the samples the equation-error fits used.
        soil_sources: per training log, where ``h``, ``b``, ``V_b`` came from.
        holdout_error: the held-out prediction error (``{}`` without held-out logs).
        timing: wall times, s.
        data: the training samples the equation-error fits used
            (:class:`identification.holdout.StackedLogs`).
        weights: ``(N, 3)`` their equation weights, 1/(N m) (None unweighted).
        holdout_soils: per held-out log, its cut geometry with the fitted soil
            constants (their mean over the digs of a per-dig fit), or None.
    """

    method: str
    machine: Machine
    soils: list
    base_names: tuple[str, ...]
    base_estimate: np.ndarray
    base_std_error: np.ndarray
    result: Any
    ls: Any
    train: list
    holdout: list
    masks: list
    soil_sources: list
    holdout_error: dict
    timing: dict
    options: dict
    data: Any = None
    weights: Any = None
    holdout_soils: list = dataclasses.field(default_factory=list)

    def base_relative_error(self, theta_true) -> np.ndarray:
        """``(r,)`` relative error of the base parameters against a true
        ``theta`` (``(21,)`` for a shared soil, ``(18 + 3 G,)`` per dig)."""
        truth = self.ls.base.project(theta_true)
        return np.abs(self.base_estimate - truth) / np.abs(truth)


def _split(logs: Sequence[DigLog], holdout) -> tuple[list[DigLog], list[DigLog], list[int]]:
    n = len(logs)
    if holdout is None:
        held = [n - 1] if n >= 2 else []
    elif isinstance(holdout, int):
        if holdout < 0 or holdout >= n:
            raise IdentifyError(f"holdout: {holdout} held-out logs out of {n} leaves none to fit (need 0 <= holdout < {n})")
        held = list(range(n - holdout, n))
    else:
        held = sorted(set(int(i) for i in holdout))
        bad = [i for i in held if not 0 <= i < n]
        if bad:
            raise IdentifyError(f"holdout: log index {bad[0]} out of range 0..{n - 1}")
        if len(held) == n:
            raise IdentifyError("holdout: every log is held out; none is left to fit")
    train = [log for i, log in enumerate(logs) if i not in held]
    return train, [logs[i] for i in held], held


def identify(
    logs: Sequence[DigLog],
    machine: Machine,
    soil: AlekseevaSoil | None = None,
    *,
    method: str = "ls",
    fit: Sequence[str] = FIT_GROUPS,
    soil_per_dig: bool = False,
    holdout: int | Sequence[int] | None = None,
    cut_depths: Sequence[float] | None = None,
    hold: str | None = None,
    sensors: Sequence[str] = (),
    angle_noise: float = 1e-4,
    force_noise: float | None = None,
    start: str = "auto",
    optimizer: str = "lm",
    steps: int | None = None,
    selection: Selection = Selection(),
    equations: Equations = Equations(),
    prior: Prior = Prior(),
    shooting: Shooting = Shooting(),
    solver: Solver = Solver(),
    progress: Callable[[str], None] | None = None,
) -> Identification:
    """Fit a machine (and soil) to recorded digs.

    Args:
        logs: loaded logs (one sample rate for ``"simulation"``).
        machine: the prior machine: the start of the nonlinear fits and the
            source of everything not fitted (kinematics, rams, gravity).
        soil: the prior Alekseeva soil (start values of the soil constants;
            ``k_p`` and ``N`` held); ``None`` fits without soil terms.
        method: one of :data:`METHODS`.
        fit: groups to fit (:data:`FIT_GROUPS`).
        soil_per_dig: one set of soil constants per training log (else shared).
        holdout: ``None`` holds out the last log when there are at least two;
            an int holds out that many last logs; a sequence gives their indices.
        cut_depths: per log, the slice depth ``h``, m (overrides the sidecar).
        hold: how the logged force acts between samples in the integral form
            and in the simulation-error fit's rollouts:
            ``"linear"``, ``"zero-order"`` or ``"linear-held"``
            (:func:`identification.momentum.integral_rows`,
            :func:`identification.simulation_error.fit_simulation_error`);
            ``None`` takes each log's sidecar ``force_hold`` (``exdyn dig
            --record`` writes ``"zero-order"`` when it logs at the controller's
            rate, ``"linear-held"`` with ``controller_rate_hz`` below it),
            else ``"linear"``. A ``"linear-held"`` log's controller holds each
            output for one over its sidecar's ``controller_rate_hz`` (default
            1 ms); the rollouts then take one RK4 sub-step per such period.
        sensors: sensor terms of the simulation-error fit.
        angle_noise: encoder noise, rad: the simulation-error fit's weights.
        force_noise: the simulation-error fit's model of the logged forces'
            noise: relative standard deviation per sample, or None (exact
            forces; see :func:`identification.simulation_error.fit_simulation_error`).
            Method ``"simulation"`` only.
        start: where the simulation-error fit starts (one of :data:`STARTS`):
            ``"ls"``, the physical machine and soil nearest the prior with the
            least-squares fit's base parameters (which every method computes
            first); ``"prior"``, the prior machine and soil; ``"auto"``
            (default), whichever of the two has the lower cost at the start.
            The prior stays centred on ``machine`` and ``soil`` either way.
        optimizer: the equation-error fit's optimiser (one of
            :data:`EQUATION_OPTIMIZERS`): ``"lm"`` (default), the project's
            Levenberg-Marquardt (:mod:`exdyn_jax.levenberg_marquardt`); ``"lbfgs"``, optax's L-BFGS; ``"adam"``
            (acceleration form only). Unused by the other methods.
        steps: iteration limit of the equation-error fit (default: the
            optimiser's). The simulation-error fit's are ``solver``'s.
        selection: the samples and windows left out
            (:class:`~identification.options.Selection`: ``exclude_stall``,
            ``stall_speed``, m/s, and ``switch_fraction``, see the module
            docstring; the simulation-error fit leaves out the windows with
            such samples, :func:`simulation_window_mask`) and least squares'
            outlier threshold ``reject``.
        equations: how least squares and the equation-error fit write the
            equations of motion (:class:`~identification.options.Equations`):
            the ``form``, ``"integral"`` (the momentum form over intervals of
            ``interval_s``, :mod:`identification.momentum`: no accelerations)
            or ``"acceleration"`` (one equation per sample, smoothed ``qdd``);
            and ``reweight``: weight each training log's joint equations by 1
            / the RMS of its least-squares residual and fit again (two-step
            weighted least squares; the equation-error fit uses the same
            weights).
        prior: Gaussian prior widths around the prior machine
            (:class:`~identification.options.Prior`; see
            :func:`identification.equation_error.fit_equation_error`).
        shooting: the simulation-error fit's windows
            (:class:`~identification.options.Shooting`): their length, the
            delay padding, the continuity weight, and the RK4 sub-steps per
            sample period (default ``None``: steps of at most 1 ms, or one per
            control period of ``"linear-held"`` logs). Its ``force_hold``
            must be left ``None``: the hold is ``hold``'s.
        solver: the simulation-error fit's solver
            (:class:`~identification.options.Solver`).
        progress: called with a line of text at each stage, and while the
            iterative fits run (L-BFGS, Levenberg-Marquardt) with their step and
            cost, at most once a second per stage.

    Raises:
        IdentifyError: bad options, naming the option.
    """
    from identification.equation_error import fit_equation_error
    from identification.least_squares import fit_least_squares, fit_least_squares_integral
    from identification.progress import throttled

    say = progress or (lambda _msg: None)
    # the iterative fits report their steps through the same channel, at most once a second
    steps_progress = None if progress is None else throttled(progress)
    logs = [without_soil(log) if is_free_air(log) else log for log in logs]
    if not logs:
        raise IdentifyError("logs: no logs given")
    if method not in METHODS:
        raise IdentifyError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    for name, value, kind in (("selection", selection, Selection), ("equations", equations, Equations), ("prior", prior, Prior),
                              ("shooting", shooting, Shooting), ("solver", solver, Solver)):
        if not isinstance(value, kind):
            raise IdentifyError(f"{name}: expected an identification.options.{kind.__name__}, got {type(value).__name__}")
    if shooting.force_hold is not None:
        raise IdentifyError("shooting.force_hold: identify takes the force hold from hold= (or each log's sidecar); leave it None")
    if steps is not None and method == "simulation":
        raise IdentifyError("steps: the simulation-error fit's step limits are solver's (solver=Solver(max_steps=...))")
    form = equations.form
    if start not in STARTS:
        raise IdentifyError(f"start: expected one of {', '.join(STARTS)}, got {start!r}")
    if optimizer not in EQUATION_OPTIMIZERS:
        raise IdentifyError(f"optimizer: expected one of {', '.join(EQUATION_OPTIMIZERS)}, got {optimizer!r}")
    if force_noise is not None:
        if method != "simulation":
            raise IdentifyError(f"force_noise: only method 'simulation' models the forces' noise, got method {method!r}")
        if not (isinstance(force_noise, (int, float)) and math.isfinite(force_noise) and force_noise > 0):
            raise IdentifyError(f"force_noise: must be a positive relative noise (e.g. 0.005), got {force_noise!r}")
    if method == "equation" and form == "integral" and optimizer == "adam":
        raise IdentifyError("optimizer: 'adam' works on the acceleration form only (--form acceleration); use 'lm' or 'lbfgs'")
    fit = tuple(fit)
    unknown = [g for g in fit if g not in FIT_GROUPS]
    if unknown or not fit:
        raise IdentifyError(f"fit: expected a non-empty list of {', '.join(FIT_GROUPS)}, got {','.join(fit) or '(empty)'}")
    if "soil" in fit and soil is None:
        raise IdentifyError("fit: 'soil' needs a prior soil (give soil=..., --soil)")
    if soil is not None and not isinstance(soil, AlekseevaSoil):
        raise IdentifyError(f"soil: the identification model is eq. (86) (Alekseeva); got a {type(soil).__name__}")
    if cut_depths is not None:
        cut_depths = list(cut_depths)
        if len(cut_depths) not in (1, len(logs)):
            raise IdentifyError(f"cut_depths: give one depth or one per log ({len(logs)}), got {len(cut_depths)}")
        if any(not (math.isfinite(h) and h > 0) for h in cut_depths):
            raise IdentifyError(f"cut_depths: must be positive depths in m, got {cut_depths}")
        if len(cut_depths) == 1:
            cut_depths = cut_depths * len(logs)
    if hold is not None and hold not in HOLDS:
        raise IdentifyError(f"hold: expected one of {', '.join(HOLDS)} or None, got {hold!r}")
    timing: dict[str, float] = {}
    timing_notes: dict[str, float] = {}

    # per-log soils (all logs, so the held-out ones are predicted with their own geometry)
    soils_all, sources_all = [], []
    for i, log in enumerate(logs):
        if soil is None:
            soils_all.append(None)
            sources_all.append({})
            continue
        s, src = log_soil(log, soil, None if cut_depths is None else cut_depths[i], i)
        soils_all.append(s)
        sources_all.append(src)
    train, held, held_idx = _split(logs, holdout)
    train_soils = [s for i, s in enumerate(soils_all) if i not in held_idx]
    held_soils = [soils_all[i] for i in held_idx]
    # one soil per training dig; free-air logs never engage, so they join dig 0's group harmlessly
    dig_of_log = np.cumsum([not is_free_air(log) for log in train]) - 1
    n_digs = int(dig_of_log[-1] + 1) if (soil is not None and soil_per_dig) else None
    if n_digs is not None and n_digs < 1:
        raise IdentifyError("soil_per_dig: no training log touches the soil")
    dig_of_log = np.maximum(dig_of_log, 0)
    if soil_per_dig and soil is None:
        raise IdentifyError("soil_per_dig: needs a prior soil")
    if soil_per_dig and method == "simulation":
        raise IdentifyError("soil_per_dig: the simulation-error fit shares one soil over all logs; use method 'ls' or 'equation'")
    if method == "simulation" and len({round(log.sample_rate, 9) for log in logs}) > 1:
        raise IdentifyError("method 'simulation': the logs have different sample rates; resample them to one")

    if form == "integral":  # one derivative only: where a log has rate columns, they replace the smoothed rates
        train = [_with_logged_rates(machine, log) for log in train]
    masks = [equation_mask(machine, log, selection) for log in train]
    data = stack_logs(train, soil=None if soil is None else train_soils, soil_groups=list(dig_of_log) if n_digs is not None else "shared")
    keep = np.concatenate(masks)
    used = _select(data, keep)
    groups = used.soil_groups
    say(f"data: {len(train)} training log{'s' if len(train) != 1 else ''}, {data.t.shape[0]} samples ({keep.mean():.0%} used by the equation error), "
        f"{len(held)} held out")

    if method == "simulation":
        from identification.simulation_error import precompile_simulation_fit

        sim_windows, sim_counts, sim_why = _simulation_windows(machine, train, shooting.window_s, selection)
        # the rollouts' sub-steps and each log's force hold, from the logs
        substeps = _rollout_substeps(train, hold) if shooting.substeps is None else shooting.substeps
        shooting = dataclasses.replace(shooting, substeps=substeps, force_hold=tuple(_log_hold(log, hold) for log in train))
        sim_problem = dict(soil=soil, contact=None if soil is None else train[0].contact, fit=fit, sensors=tuple(sensors),
                           angle_noise=angle_noise, force_noise=force_noise, log_soils=None if soil is None else train_soils,
                           log_grounds=None if soil is None else [float(log.contact.ground_height) for log in train],
                           shooting=shooting, prior=prior)
        # the fit's loop compiles in the background while least squares finds its start
        precompile_simulation_fit(machine, sim_windows, **sim_problem)

    # the least-squares reference: base parameters of the training data
    t0 = time.perf_counter()
    say("least squares: base parameters")
    ls_kwargs = dict(soil=used.soil, contact=used.contact if soil is not None else None,
                     cut_length=used.cut_length if soil is not None else None, soil_groups=groups, reject=selection.reject)
    if form == "integral":
        rate = max(log.sample_rate for log in train)
        interval = max(1, round(equations.interval_s * rate))
        holds = [_log_hold(log, hold) for log in train]
        periods = np.asarray([_hold_period(log) for log in train])
        rows = integral_rows(machine, used.t, used.q, used.qd, used.ram_force, soil=ls_kwargs["soil"], contact=ls_kwargs["contact"],
                             cut_length=ls_kwargs["cut_length"], interval=interval, segments=interval_segments(keep, data.log_index),
                             hold=np.asarray(holds, object)[used.log_index], hold_period=periods[used.log_index])
        ls_kwargs.update(rows=rows)
        timing_notes.update(interval_samples=interval, hold=sorted(set(holds)))

        def fit_ls(weights=None):
            return fit_least_squares_integral(machine, used.t, used.q, used.qd, used.ram_force, weights=weights, **ls_kwargs)
    else:
        def fit_ls(weights=None):
            return fit_least_squares(machine, used.t, used.q, used.qd, used.qdd, used.ram_force, weights=weights, **ls_kwargs)

    ls = fit_ls()
    weights = None
    if equations.reweight:
        # logs differ in how well the model fits them (a free-air excitation
        # against a dig with saturating rams): weight each log's joint
        # equations by 1 / its residual RMS and fit again (two-step weighted
        # least squares), so that the errors are calibrated per log
        row_log = used.log_index if ls.rows is None else used.log_index[ls.rows[:, 0]]
        kept = np.ones(row_log.shape[0], bool) if ls.kept is None else ls.kept
        rms = np.stack([np.sqrt(np.mean(ls.residual[(row_log == i) & kept] ** 2, axis=0)) if np.any((row_log == i) & kept)
                        else np.full(3, np.nan) for i in range(len(train))])
        rms = np.where(np.isfinite(rms), rms, np.nanmax(rms))
        rms = np.maximum(rms, 1e-12 * np.max(rms))
        weights = 1.0 / rms[used.log_index]
        say("least squares: reweighted by each log's residual")
        ls = fit_ls(weights)
    timing["ls_s"] = time.perf_counter() - t0
    B = ls.base.matrix()

    def soil_start(s: AlekseevaSoil | None):
        if s is None or n_digs is None:
            return s
        return dataclasses.replace(s, k_s=np.full(n_digs, float(s.k_s)), mu=np.full(n_digs, float(s.mu)), eps=np.full(n_digs, float(s.eps)))

    eq_kwargs = dict(soil=soil_start(used.soil), contact=used.contact if soil is not None else None,
                     cut_length=used.cut_length if soil is not None else None, fit=fit, prior=prior.width,
                     prior_weight=prior.weight, soil_groups=groups, steps=steps, weights=weights)
    result: Any
    if method == "ls":
        result = ls
        base_est, base_se = ls.estimate, ls.std_error
        t0 = time.perf_counter()
        say("the physical machine nearest the prior with these base parameters")
        fitted_machine, fitted_soil, _, mismatch = nearest_physical(machine, soil, B, ls.estimate, fit, n_digs)
        timing["machine_s"] = time.perf_counter() - t0
        timing_notes["machine_base_mismatch"] = mismatch
    elif method == "equation" and optimizer != "adam":
        # Both forms' equations are linear in the base parameters (least
        # squares fits them so), so the fit runs on them compressed to the R
        # factor of one QR factorisation: for the acceleration form the same
        # optimum as the per-sample residual (tested), and each
        # Levenberg-Marquardt step works on a few rows instead of three per
        # sample (docs/benchmarks.md, "(b) equation error").
        from identification.equation_error import fit_equation_error_rows
        from identification.least_squares import joint_torques, serial_blocks, split_soil_columns
        from identification.regressor import stacked_regressor

        t0 = time.perf_counter()
        say(f"equation error ({form} form): {_OPTIMIZER_NAMES[optimizer]}")
        if form == "integral":  # the least-squares equations: one triple per interval
            Yr, yr, row_sample, blocks = rows.Y.reshape(-1, rows.Y.shape[-1]), rows.target.reshape(-1), rows.start, \
                serial_blocks(ls.rows, ls.kept)
        else:  # one triple per sample
            Yr = stacked_regressor(machine, used.q, used.qd, used.qdd, soil=ls_kwargs["soil"], contact=ls_kwargs["contact"],
                                   cut_length=ls_kwargs["cut_length"])
            yr, row_sample, blocks = joint_torques(machine, used.q, used.ram_force).reshape(-1), np.arange(used.t.shape[0]), None
        if n_digs is not None:
            Yr = split_soil_columns(Yr, groups[row_sample], n_digs)
        kept = np.ones(yr.shape[0], bool) if ls.kept is None else np.repeat(ls.kept, 3)
        w_rows = None if weights is None else np.broadcast_to(weights, used.q.shape)[row_sample].reshape(-1)[kept]
        result = fit_equation_error_rows(machine, Yr[kept], yr[kept], soil=soil_start(soil), weights=w_rows, fit=fit, prior=prior.width,
                                         prior_weight=prior.weight, n_digs=n_digs, steps=steps, method=optimizer, blocks=blocks,
                                         progress=steps_progress)
        timing["fit_s"] = time.perf_counter() - t0
        fitted_machine, fitted_soil = result.machine, (result.soil if result.soils is None else result.soils)
        base_est, base_se = _base_from_physical(machine, result, B, used.soil, n_digs)
    elif method == "equation":
        t0 = time.perf_counter()
        say(f"equation error: {_OPTIMIZER_NAMES[optimizer]}")
        result = fit_equation_error(machine, used.t, used.q, used.qd, used.qdd, used.ram_force, **eq_kwargs, method=optimizer,
                                    progress=steps_progress)
        timing["fit_s"] = time.perf_counter() - t0
        fitted_machine, fitted_soil = result.machine, (result.soil if result.soils is None else result.soils)
        base_est, base_se = _base_from_physical(machine, result, B, used.soil, n_digs)
    else:
        from identification.simulation_error import fit_simulation_error

        t0 = time.perf_counter()
        say("simulation error: multiple shooting, Levenberg-Marquardt")
        timing_notes["simulation_windows"] = sim_counts
        say(f"simulation error: {sim_counts['used']} of {sim_counts['of']} windows of {shooting.window_s:g} s"
            + (f" ({' and '.join(sim_why)} left out)" if sim_why else ""))
        start_values: Any = None
        if start != "prior":
            # the nonlinear fit from the linear one's estimate: nearer the optimum
            # than the prior when the data determine it well, so fewer steps
            # (on little data it can be farther: "auto" keeps the better of the two)
            t1 = time.perf_counter()
            start_machine, start_soil, _, mismatch = nearest_physical(machine, soil, B, ls.estimate, fit, None)
            start_values = (start_machine, start_soil) if start == "ls" else [(machine, soil), (start_machine, start_soil)]
            timing["start_s"] = time.perf_counter() - t1
            timing_notes["start_base_mismatch"] = mismatch
        try:
            result = fit_simulation_error(machine, sim_windows, **sim_problem, solver=solver, progress=steps_progress, start=start_values)
        except FloatingPointError as exc:  # the rollouts diverge from the start: say which logs
            names = "; ".join(f"log {i} = {log.source or '(in memory)'}" for i, log in enumerate(train))
            raise IdentifyError(f"{exc} ({names})") from exc
        timing_notes["substeps"] = shooting.substeps
        if start == "auto":
            costs = result.start_costs
            chosen = "ls" if costs[1] < costs[0] else "prior"
            timing_notes["start_chosen"] = chosen
            timing_notes["start_costs"] = {"prior": costs[0], "ls": costs[1]}
            say(f"simulation error: started from the {'least-squares' if chosen == 'ls' else 'prior'} machine "
                f"(start candidates: 1 the prior, 2 least squares'; cost {min(costs):.6g} against {max(costs):.6g})")
        if result.residual_variance > MISFIT_VARIANCE:
            # the angle rows' model (white encoder noise only) does not hold: most often
            # noise on the logged forces, which drives the open-loop rollouts off the path
            rms = ", ".join(f"{1e3 * v:.3g}" for v in result.residual_rms)
            note = (f"the simulated angles miss the logged ones by {rms} mrad RMS (residual variance "
                    f"{result.residual_variance:.3g} times the angle noise's): the rollouts cannot follow these logs, "
                    "and the errors assume they can. Noise on the logged forces does this; the integral-form fits "
                    "('ls', 'equation') do not integrate the forces and suit such logs better")
            timing_notes["misfit"] = note
            say(f"simulation error: warning: {note}")
        timing["fit_s"] = time.perf_counter() - t0
        fitted_machine, fitted_soil = result.machine, result.soil
        base_est, base_se = _base_from_physical(machine, result, B, used.soil, n_digs)

    fitted_soils = _per_log_soils(fitted_soil, train, train_soils, dig_of_log, n_digs)
    holdout_soils = _holdout_soils(fitted_soils, held, held_soils)
    # truth-free check of the fit: predicted against measured on held-out logs
    holdout_error: dict[str, Any] = {}
    if held:
        from identification.holdout import prediction_error

        say(f"held-out prediction: {len(held)} log{'s' if len(held) != 1 else ''}")
        t0 = time.perf_counter()
        integral_kw, held_logs = {}, held
        if form == "integral":
            held_logs = [_with_logged_rates(machine, log) for log in held]
            integral_kw = dict(
                interval=interval, hold_period=[_hold_period(log) for log in held],
                masks=[equation_mask(machine, log, selection) for log in held_logs])
        # each log's hold (integral form and simulated windows); the windows' sub-steps as the fit's rollouts'
        substeps = _rollout_substeps(held, hold) if shooting.substeps is None else shooting.substeps
        sim_kw = dict(hold=[_log_hold(log, hold) for log in held], substeps=substeps)
        holdout_error = prediction_error(ls if method == "ls" else result, held_logs, machine=machine if method == "ls" else None,
                                         soil=None if soil is None else held_soils, window_s=shooting.window_s, **integral_kw, **sim_kw)
        timing["holdout_s"] = time.perf_counter() - t0
    options = dict(method=method, form=form, interval_s=float(equations.interval_s), reject=selection.reject, fit=list(fit),
                   soil_per_dig=bool(soil_per_dig), holdout=[int(i) for i in held_idx],
                   exclude_stall=bool(selection.exclude_stall), stall_speed_m_s=float(selection.stall_speed),
                   switch_fraction=selection.switch_fraction, reweight=bool(equations.reweight),
                   prior=prior.as_dict()["width"], prior_weight=prior.weight,
                   window_s=float(shooting.window_s), sensors=list(sensors), start=start if method == "simulation" else None,
                   optimizer=optimizer if method == "equation" else None,
                   force_noise=force_noise if method == "simulation" else None,
                   converged=None if method == "ls" or getattr(result, "converged", None) is None else bool(result.converged),
                   **timing_notes)
    return Identification(
        method=method, machine=fitted_machine, soils=fitted_soils, base_names=tuple(ls.names), base_estimate=np.asarray(base_est),
        base_std_error=np.asarray(base_se), result=result, ls=ls, train=train, holdout=held, masks=masks,
        soil_sources=[src for i, src in enumerate(sources_all) if i not in held_idx], holdout_error=holdout_error, timing=timing,
        options=options, data=used, weights=weights, holdout_soils=holdout_soils,
    )


def _per_log_soils(fitted_soil, train, train_soils, dig_of_log, n_digs):
    """One fitted soil per training log (its own geometry; None in free air).
    ``fitted_soil``: one soil (scalar or ``(G,)`` constants) or a tuple of G soils."""
    out = []
    for log, s, g in zip(train, train_soils, dig_of_log):
        if fitted_soil is None or s is None or is_free_air(log):
            out.append(None)
            continue
        src = fitted_soil[g] if isinstance(fitted_soil, (tuple, list)) else fitted_soil
        pick = (lambda x: np.float64(np.asarray(x).reshape(-1)[g if np.size(x) > 1 else 0]))
        out.append(dataclasses.replace(s, k_p=pick(src.k_p), k_s=pick(src.k_s), mu=pick(src.mu), N=pick(src.N), eps=pick(src.eps)))
    return out


def _holdout_soils(fitted_soils, held, held_soils):
    """Each held-out log's geometry with the fitted constants (averaged over
    the digs of a per-dig fit: a held-out dig has no constants of its own)."""
    fitted = [s for s in fitted_soils if s is not None]
    out = []
    for log, s in zip(held, held_soils):
        if s is None or not fitted or is_free_air(log):
            out.append(None)
            continue
        mean = {f: np.float64(np.mean([float(getattr(x, f)) for x in fitted])) for f in ("k_p", "k_s", "mu", "N", "eps")}
        out.append(dataclasses.replace(s, **mean))
    return out


def _base_from_physical(machine: Machine, result, B: np.ndarray, soil, n_digs):
    """Base parameters ``B theta(p)`` of a physical fit and their standard
    errors by the delta method through ``z`` (the fit's log-parameters)."""
    z = np.asarray(result.z, dtype=np.float64)
    g = 1 if n_digs is None else n_digs
    k_p = jnp.full(g, 1.0 if soil is None else float(np.asarray(soil.k_p).reshape(-1)[0]))

    def beta(zz):
        return jnp.asarray(B) @ theta_of_unconstrained(machine, zz, k_p)[: B.shape[1]]

    est = np.asarray(beta(jnp.asarray(z)))
    fitted = list(result.fitted)
    k = len(fitted)  # the covariance may go on with sensor terms
    cov = np.asarray(result.covariance)[:k, :k]
    J = np.asarray(jax.jacfwd(beta)(jnp.asarray(z)))[:, fitted]
    var = np.einsum("ij,jk,ik->i", J, cov, J)
    se = np.sqrt(np.maximum(var, 0.0))
    # a base parameter that moves along an undetermined direction of the fit is undetermined
    und = np.asarray(result.undetermined_directions)
    if und.size:
        und = und[:, :k]
        steps = und / np.asarray(result.column_norms)[None, :k]
        moving = np.abs(J @ steps.T).max(axis=1) > 1e-6 * np.maximum(np.abs(est), 1e-300)
        se = np.where(moving, np.inf, se)
    return est, se


__all__ = [
    "edge_speed",
    "interval_segments",
    "DEFAULT_STALL_SPEED",
    "FIT_GROUPS",
    "METHODS",
    "Identification",
    "IdentifyError",
    "equation_mask",
    "identify",
    "log_soil",
    "measured_cut_depth",
]
