"""Baselines the tuner is compared with, on the same experiments and spec.

* :func:`second_order_design`: the textbook design, ``zeta`` from the overshoot
  (0.5912 for 10 %) and ``omega_n = -ln(band) / (zeta T_s)``, with the force
  gain given (default 0.9: most of the measured soil load fed back, at the
  tuner's bound ``TunerOptions.kf_max``).
* :func:`nelder_mead`: scipy's gradient-free Nelder-Mead on the log-gains, on the
  *exact* metrics (the same residuals as the tuner's, with hard maxima), stopped
  as soon as the exact spec holds (the tuner's own stopping rule), or after
  ``max_evaluations``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.controller import Gains, second_order_gains
from exdyn_jax.machine import Machine
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from tuning.experiments import StepExperiments, simulate_steps, step_contact
from tuning.metrics import ExactMetrics, exact_metrics
from tuning.spec import SpecCheck, TuningSpec, check_spec
from tuning.tuner import TunerOptions, _residuals, design_theta, evaluation_bar, gains_from_log, project, search_space, verify


def second_order_design(spec: TuningSpec = TuningSpec(), *, kf: float = 0.9, space: str = "acceleration", machine=None, q_operating=None) -> Gains:
    """Per-joint gains from the ideal second-order formulas for ``spec``'s
    overshoot and settling time (see :func:`exdyn_jax.controller.second_order_gains`)."""
    return second_order_gains(
        spec.overshoot / 100.0, spec.settling_time, space=space, machine=machine, q_operating=q_operating, kf=kf, band=spec.band
    )


@dataclasses.dataclass
class BaselineResult:
    """Outcome of :func:`nelder_mead`.

    Attributes:
        gains: best gains found (the first meeting the spec, else the lowest objective).
        check, metrics: exact verification of ``gains``.
        evaluations: simulations of the whole set.
        wall_time: s, the whole search (compilation included).
        time_to_spec: s until the spec first held (NaN if never).
        met: whether the spec holds.
    """

    gains: Gains
    check: SpecCheck
    metrics: ExactMetrics
    evaluations: int
    wall_time: float
    time_to_spec: float
    met: bool


class _Reached(Exception):
    pass


def exact_objective_metrics(t, y, target, spec: TuningSpec, horizon: float) -> tuple[ExactMetrics, np.ndarray]:
    """Exact metrics and the ``(E, 3)`` array the residuals take: overshoot %,
    settling time (the horizon if unsettled), late mean squared error in band widths."""
    m = exact_metrics(t, y, target, band=spec.band)
    r = np.asarray(y) / np.asarray(target)[:, None]
    late = np.sum(np.where(np.asarray(t)[None, :] > spec.settling_time, ((r - 1.0) / spec.band) ** 2, 0.0), axis=1) / r.shape[1]
    return m, np.stack([m.overshoot, m.settling_or_horizon(horizon), late], axis=1)


def nelder_mead(
    machine: Machine,
    soil: AlekseevaSoil,
    experiments: StepExperiments,
    initial: Gains,
    spec: TuningSpec = TuningSpec(),
    *,
    contact: SoilContact | None = None,
    duration: float = 0.3,
    rate: float = 1000.0,
    max_evaluations: int = 600,
    initial_step: float = 0.1,
    kf_max: float = TunerOptions.kf_max,
    shared_kf: bool = TunerOptions.shared_kf,
    design_start: bool = TunerOptions.design_start,
    progress: bool | Callable = False,
) -> BaselineResult:
    """Gradient-free search (scipy Nelder-Mead) of the log-gains on the exact objective.

    ``initial_step`` is the size of the initial simplex in log-gain units (0.1:
    about 10 % per gain). The force gains are clamped at ``kf_max`` and, with
    ``shared_kf``, searched as one gain, as in the tuner. With ``design_start``
    the second-order design for the spec is simulated too and the simplex
    starts from the better of the two, as the tuner does.
    """
    from scipy.optimize import minimize

    t_start = time.perf_counter()
    contact = step_contact(contact)
    space = initial.space
    theta0, tie = search_space(initial, kf_max, shared_kf)
    theta0 = np.asarray(theta0)
    x0 = np.linalg.lstsq(tie, theta0.reshape(-1), rcond=None)[0]
    exact_opts = dataclasses.replace(TunerOptions(), temperature_overshoot=1e-9, temperature_settling=1e-12)
    nominal = jnp.asarray(experiments.nominal, bool)
    onehot = jax.nn.one_hot(jnp.asarray(experiments.joint), 3, dtype=jnp.float64)
    residuals = jax.jit(lambda m, th: _residuals(m, th, nominal, onehot, spec, exact_opts))
    state = {"n": 0, "best": (math.inf, theta0, False), "time_to_spec": math.nan}
    bar = None
    if progress is True:
        bar = evaluation_bar("nelder-mead", max_evaluations)

    def evaluate(x):
        th = np.asarray(project((tie @ np.asarray(x, float)).reshape(3, 3), kf_max))
        res = jax.device_get(simulate_steps(machine, soil, gains_from_log(th, space), experiments, contact=contact, duration=duration, rate=rate))
        metrics, arr = exact_objective_metrics(res.t, res.y, res.target, spec, duration)
        r = np.asarray(residuals(jnp.asarray(arr), jnp.asarray(th)))
        value = 0.5 * float(r @ r)
        check = check_spec(spec, experiments, metrics, duration)
        ok = bool(check.met) and not bool(np.any(res.diverged))
        state["n"] += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{value:.3g}", met=ok)
        elif callable(progress):
            progress(state["n"], value, check)
        b = state["best"]
        if (0 if ok else 1, value) < (0 if b[2] else 1, b[0]):
            state["best"] = (value, th, ok)
        if ok:
            state["time_to_spec"] = time.perf_counter() - t_start
            raise _Reached
        return value if math.isfinite(value) else 1e12

    try:
        if design_start:  # the tuner's rule: the second-order design too, and go on from the better
            theta_d = design_theta(machine, experiments, spec, initial, theta0, kf_max, shared_kf)
            if theta_d is not None:
                x_d = np.linalg.lstsq(tie, theta_d.reshape(-1), rcond=None)[0]
                if evaluate(x0) > evaluate(x_d):
                    x0 = x_d
        simplex = np.vstack([x0] + [x0 + initial_step * e for e in np.eye(len(x0))])
        minimize(evaluate, x0, method="Nelder-Mead", options={"maxfev": max_evaluations, "initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-6})
    except _Reached:
        pass
    finally:  # also on Ctrl-C: the bar's line ends before what follows
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t_start
    g = gains_from_log(state["best"][1], space)
    gains = Gains(kp=np.asarray(g.kp), kd=np.asarray(g.kd), kf=np.asarray(g.kf), space=space)
    check, metrics, _ = verify(machine, soil, gains, experiments, spec, contact=contact, duration=duration, rate=rate)
    return BaselineResult(gains, check, metrics, state["n"], wall, state["time_to_spec"], bool(check.met))


__all__ = ["BaselineResult", "exact_objective_metrics", "nelder_mead", "second_order_design"]
