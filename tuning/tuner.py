"""Gradient-based gain tuning through the closed-loop simulator.

The parameters are the logarithms of the per-joint gains ``theta = log [Kp; Kd;
Kf]`` ``(3 gains, 3 joints)``, so every gain stays positive. The objective, per
joint, built from the smooth metrics of :mod:`tuning.metrics`:

* ``((OS_nom - OS*) / tol)^2``: the nominal overshoot on target;
* ``relu((Ts_nom - (1 - m) Ts*) / s)^2``: nominal settling before the target,
  with a margin ``m`` (5 %) so that the exact metric is met too;
* ``relu((smax_e OS_e - (OS_r - 0.3)) / tol)^2`` and
  ``relu((smax_e Ts_e - (1 - m) Ts_r) / s)^2``: the worst case over the robust
  set, by the log-sum-exp maximum;
* a small pull towards settling (the mean squared error, in band widths, after
  the target settling time), which has a gradient even where a response is far
  from settled (a bucket stuck in soil);
* optionally a small control-effort term ``w log Kp`` (lowest gains that meet
  the spec).

Gradients come by forward-mode autodiff through the simulator: each experiment
steps one joint, and its metrics are differentiated with respect to that joint's
three gains (three tangents per experiment, carried alongside the simulation).
The dependence of an experiment on the *other* joints' gains (through the small
motion of the held joints) is left out of the gradient (a finite-difference
check agrees within about 5 %); the rest poses, which move with ``Kp``, are
differentiated. The verification is exact. The residuals take the exact
overshoot and settling time of the same simulation as their values (what the
spec is checked on) and the smooth metrics' derivatives. Unless the start is
the second-order design for the spec, that design is simulated as the second
iterate and the search goes on from the better of the two. The steps are the
project's Levenberg-Marquardt steps (:mod:`exdyn_jax.levenberg_marquardt`, with
the tuner's rules: :func:`lm_options`) on the residual vector (default) or Adam
steps (optax) on half its squared norm; after each, the exact metrics of the
same simulation (:func:`tuning.metrics.exact_metrics`) are checked against the
spec, and the run stops as soon as it holds. The result is the best iterate:
the first that meets the spec, else the lowest objective.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from exdyn_jax.controller import Gains, second_order_gains
from exdyn_jax.levenberg_marquardt import DenseNormal, DenseSolve, LMOptions, acceptance, propose, update_damping
from exdyn_jax.machine import Machine
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from exdyn_jax.inner_loop import InnerLoop, default_inner_loop, force_loop_bandwidths
from tuning.experiments import (
    StepExperiments,
    StepResponses,
    experiment_substeps,
    group_onehot,
    set_summary,
    baseline_of,
    drag_setup,
    simulate_runs,
    one_step,
    simulate_steps,
    step_contact,
)
from tuning.metrics import (
    ExactMetrics,
    exact_metrics,
    smooth_max,
    smooth_overshoot,
    smooth_settling_time,
)
from tuning.spec import SpecCheck, TuningSpec, check_spec



def evaluation_bar(desc: str, most: int, done: int = 0):
    """A tqdm bar that counts simulations of the set without a percentage or a
    time left: a search stops as soon as the spec holds, mostly long before
    ``most``, so a bar to ``most`` would promise a wait that does not come."""
    from tqdm.auto import tqdm

    return tqdm(total=most, initial=done, desc=desc, dynamic_ncols=True,
                bar_format="{desc}: evaluation {n} (at most {total}) [{elapsed}, {rate_inv_fmt}{postfix}]",
                unit="evaluation")


def gains_from_log(theta, space: str = "acceleration") -> Gains:
    """Gains from ``theta = log [Kp; Kd; Kf; ...]`` ``(3 or 4, 3)`` (rows: gain, columns: joint)."""
    g = jnp.exp(jnp.asarray(theta))
    return Gains(kp=g[0], kd=g[1], kf=g[2], space=space)


#: Bounds of the drive's force-loop bandwidth that the tuner searches, rad/s:
#: below 5 the loop is slower than any joint it serves; above 400 the spool's
#: 10 ms lag leaves it with a damping ratio of 0.08.
INNER_BANDWIDTH_BOUNDS = (5.0, 400.0)


def inner_from_log(machine: Machine, theta, like: InnerLoop | None = None) -> InnerLoop:
    """The drive's inner loop with force-loop bandwidths ``exp(theta[3])``
    ``(3,)`` rad/s (:func:`~exdyn_jax.inner_loop.force_loop_bandwidths`), the
    other settings from ``like`` (default: the drive's default loop)."""
    like = default_inner_loop(machine) if like is None else like
    theta = jnp.asarray(theta)
    gain = jnp.exp(theta[3]) / force_loop_bandwidths(machine, jnp.ones(3, theta.dtype))
    return InnerLoop(force_gain=gain, feedforward=like.feedforward, position_gain=like.position_gain, mode=like.mode)


def inner_bandwidths(machine: Machine, inner: InnerLoop | None) -> np.ndarray:
    """``(3,)`` force-loop bandwidths of ``inner`` (default loop for ``None``), rad/s."""
    inner = default_inner_loop(machine) if inner is None else inner
    return np.asarray(force_loop_bandwidths(machine, inner.force_gain), float)


def log_gains(gains: Gains, kf_floor: float = 0.1) -> np.ndarray:
    """``log [Kp; Kd; max(Kf, kf_floor)]`` ``(3, 3)`` (a force gain below ``kf_floor`` starts there: the log-gain of a zero gain has no gradient)."""
    kp = np.broadcast_to(np.asarray(gains.kp, float), (3,))
    kd = np.broadcast_to(np.asarray(gains.kd, float), (3,))
    kf = np.maximum(np.broadcast_to(np.asarray(gains.kf, float), (3,)), kf_floor)
    return np.log(np.stack([kp, kd, kf]))


METHODS = ("gauss-newton", "adam")

# The tuner's Levenberg-Marquardt rules (see lm_options). Each trial costs a
# simulation of the whole set and the spec check decides the run, so the
# damping moves by fixed factors, every trial that lowers the objective is
# taken, and the small ridge keeps the damped system regular where a column
# (a gain the metrics barely see) vanishes.
DAMPING_UP = 4.0
DAMPING_DOWN = 3.0
DAMPING_MIN = 1e-7
RIDGE = 1e-9


@dataclasses.dataclass(frozen=True)
class TunerOptions:
    """Settings of :func:`tune`.

    Attributes:
        method: ``"gauss-newton"`` (Levenberg-Marquardt steps on the residuals,
            the default: a handful of iterations) or ``"adam"`` (optax Adam on
            half the squared residual norm).
        iterations: most iterations (simulations of the whole set).
        learning_rate: Adam step size, log-gain units.
        damping: initial Levenberg-Marquardt damping (relative to the diagonal).
        max_step: largest change of any log-gain in one step (1: a factor e).
        duration: horizon of the experiments, s (the verification uses the same
            horizon, so a response must stay in the band to its end).
        rate: controller rate, Hz.
        settling_margin: fraction by which the smooth settling targets are
            tightened (so the exact ones hold).
        overshoot_margin: percentage points below the robust overshoot limit
            that the smooth worst case aims at.
        overshoot_band: half-width, in tolerances, of the dead band around the
            target in which the nominal overshoot is not penalised (0.7: within
            +-0.35 points for the default 0.5 tolerance).
        centre_weight: weight of the pull of the nominal overshoot to the target.
        late_weight: weight of the mean squared error after the target settling time.
        temperature_overshoot, temperature_settling: of the smooth maxima over
            experiments (percentage points, s).
        stop_when_met: stop at the first iterate where the exact spec holds.
        kf_max: upper bound of the force gains (the log-gains are projected onto
            it after every step). Default 0.9: in the paper's dig, feeding the
            measured soil load back at ``Kf >= 0.95`` (with the 1 kHz
            zero-order hold) drives the arm and bucket rams into their limits
            and the tracking error up a hundredfold, while ``Kf = 0.9`` still
            lowers it (``docs/tuning.md``); the small steps in soil alone do not
            show this, so the bound keeps the tuner away from it.
        shared_kf: one force gain for all three joints (default). In the dig,
            unequal force gains are what breaks the force loop: Kf = (0.68,
            0.84, 0.9) gives 4.2e-6 rad^2 and saturates the arm and bucket rams,
            (0.9, 0.9, 0.9) gives 3.5e-8 (the measured soil load is then
            compensated along its own direction, 0.9 J^T F).
        exact_values: the residuals take the *exact* overshoot and settling
            time of each iterate (what the spec is checked on) with the smooth
            metrics' derivatives (default). With the smooth values alone the
            steps stall where the smooth settling time is inside its target and
            the exact one a few ms outside (torque space: 60 iterations without
            meeting the spec, against 10 with exact values).
        design_start: also simulate the second-order design for the spec (in
            the start's space, with its force gains) as the second iterate and
            continue from the better of the two (default). From far-off starts,
            such as the paper's printed gains, the local steps find no way down.
        actuator: ``"force"`` (the paper's ideal rams) or ``"hydraulic"`` (the
            drive; its inner force loops' bandwidths are tuned too, a fourth
            log-gain per joint, within :data:`INNER_BANDWIDTH_BOUNDS`).
        tune_inner: on the drive, tune the inner loops' bandwidths (default);
            false keeps the start's.
        patience: stop after this many consecutive Levenberg-Marquardt trials
            that lower nothing (the spec is out of reach from here).
    """

    method: str = "gauss-newton"
    iterations: int = 60
    learning_rate: float = 0.03
    damping: float = 1e-2
    max_step: float = 1.0
    duration: float = 0.3
    rate: float = 1000.0
    settling_margin: float = 0.05
    overshoot_margin: float = 0.15
    overshoot_band: float = 0.7
    centre_weight: float = 0.3
    late_weight: float = 0.05
    temperature_overshoot: float = 0.1
    temperature_settling: float = 0.002
    stop_when_met: bool = True
    kf_max: float = 0.9
    shared_kf: bool = True
    exact_values: bool = True
    design_start: bool = True
    actuator: str = "force"
    tune_inner: bool = True
    patience: int = 8

    def __post_init__(self):
        if self.actuator not in ("force", "hydraulic"):
            raise ValueError(f"actuator: must be 'force' or 'hydraulic', got {self.actuator!r}")
        if self.method not in METHODS:
            raise ValueError(f"method: must be one of {METHODS}, got {self.method!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations: must be a positive integer, got {self.iterations!r}")
        for name in ("learning_rate", "damping", "duration", "rate", "kf_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be positive, got {getattr(self, name)}")


def lm_options(options: TunerOptions) -> LMOptions:
    """The Levenberg-Marquardt rules of :func:`tune` as
    :class:`~exdyn_jax.levenberg_marquardt.LMOptions`: damping from
    ``options.damping``, times :data:`DAMPING_UP` after a rejected trial and
    divided by :data:`DAMPING_DOWN` (not below :data:`DAMPING_MIN`) after a
    taken one; a trial is taken when it lowers the objective; Marquardt's
    diagonal without a floor plus :data:`RIDGE`; the whole step scaled down
    until no log-gain moves by more than ``options.max_step``."""
    return LMOptions(damping=options.damping, damping_rule="factors", damping_up=DAMPING_UP, damping_down=DAMPING_DOWN,
                     damping_min=DAMPING_MIN, accept_ratio=0.0, diagonal_floor=0.0, ridge=RIDGE, max_step=options.max_step,
                     step_limit="scale")


_propose = jax.jit(propose, static_argnames=("solve",))


def _experiment_metrics(machine, soil, contact, theta, space, band, late_after, rate, n, substeps, actuator, inner_like,
                        theta_own, ex, onehot, drag=None, baseline=None):
    """Smooth metrics ``(3,)`` of one experiment as a function of its joint's
    log-gains ``theta_own`` (``(R,)``: Kp, Kd, Kf and, on the drive, the
    force-loop bandwidth): overshoot %, settling time s, and the mean squared
    error (in band widths) after ``late_after`` s."""
    mix = theta * (1.0 - onehot)[None, :] + theta_own[:, None] * onehot[None, :]
    gains = gains_from_log(mix, space)
    inner = inner_from_log(machine, mix, inner_like) if mix.shape[0] > 3 else inner_like
    out = one_step(machine, soil, contact, gains, ex, onehot, rate=rate, n=n, substeps=substeps, actuator=actuator, inner=inner,
                   drag=drag, baseline=baseline)
    y, target = out.y, out.target
    t = jnp.arange(n, dtype=y.dtype) / rate
    r = y / target
    os_ = smooth_overshoot(r)
    ts = smooth_settling_time(t, r, band)
    late = jnp.sum(jnp.where(t > late_after, ((r - 1.0) / band) ** 2, 0.0)) / n
    metrics = jnp.stack([os_, ts, late])
    limits = _limit_times(out)
    return metrics, (metrics, y, target, jnp.max(out.peak_force_ratio), out.diverged, limits)


def _limit_times(out: StepResponses) -> Any:
    """``(4, 3)`` s per ram: at its force limit, relief open, spool at its stop,
    and (one column, repeated) the pump at its flow limit; zeros where the
    actuator has no such limit."""
    zero = jnp.zeros_like(out.saturation_time)
    if out.relief_time is None:
        return jnp.stack([out.saturation_time, zero, zero, zero])
    return jnp.stack([out.saturation_time, out.relief_time, out.spool_saturation_time, zero + out.pump_limit_time])


@functools.partial(jax.jit, static_argnames=("space", "duration", "rate", "substeps", "actuator"))
def metrics_and_jacobians(machine, soil, contact, theta, experiments: StepExperiments, space: str, band, late_after, duration: float,
                          rate: float, substeps: int = 1, actuator: str = "force", inner_like=None, drag=None, baseline=None):
    """The step-response metrics of every experiment at the design ``theta``
    ``(R, 3)``, with their Jacobians in the stepped joint's column of ``theta``
    (forward mode): what the tuner's Gauss-Newton steps are built from. Edge
    steps (no stepped joint) get zero Jacobians. Moving experiments take
    their inputs ``drag`` (:func:`~tuning.experiments.drag_inputs`) and are
    measured against their step-free runs ``baseline``
    (:func:`~tuning.experiments.baseline_of` at ``theta``), which the
    Jacobians hold constant."""
    n = int(round(duration * rate)) + 1
    onehot = group_onehot(experiments, theta.dtype)
    f = functools.partial(_experiment_metrics, machine, soil, contact, theta, space, band, late_after, rate, n, substeps, actuator,
                          inner_like)

    def one(ex, oh, d, b):
        own = theta @ oh  # (R,) this joint's log-gains
        return jax.jacfwd(lambda th: f(th, ex, oh, d, b), has_aux=True)(own)

    jac, aux = jax.vmap(one)(experiments, onehot, drag, baseline)
    return jac, aux


def _residuals(metrics, theta, nominal, joint_onehot, spec: TuningSpec, opts: TunerOptions):
    """Residual vector ``(18,)`` (six per joint) from the smooth metrics ``(E, 3)``;
    the objective is half its squared norm.

    Per joint: the nominal overshoot outside a dead band of half the tolerance
    around the target, plus a weak pull to the target itself (so the band's
    middle is preferred when the robust set allows); nominal settling past its
    tightened target; the smooth worst overshoot and settling of the robust set
    past theirs; the late error. Joints without experiments give zeros."""
    os_, ts, late = metrics[:, 0], metrics[:, 1], metrics[:, 2]
    s_t = 0.05 * spec.settling_time
    tol = spec.overshoot_tolerance
    big = 1e6
    # all three joints at once, (3, E) masks: a third of the operations of a
    # loop over joints, and the compile of this small program drops with them
    on = jnp.asarray(joint_onehot).T > 0
    nom = on & jnp.asarray(nominal)[None, :]
    n_nom = jnp.maximum(jnp.sum(nom, axis=1), 1)
    n_on = jnp.maximum(jnp.sum(on, axis=1), 1)
    has_nom, has_any = jnp.any(nom, axis=1), jnp.any(on, axis=1)
    os_nom = jnp.sum(jnp.where(nom, os_[None, :], 0.0), axis=1) / n_nom
    ts_nom = jnp.sum(jnp.where(nom, ts[None, :], 0.0), axis=1) / n_nom
    worst_os = smooth_max(jnp.where(on, os_[None, :], -big), opts.temperature_overshoot)
    worst_ts = smooth_max(jnp.where(on, ts[None, :], -big), opts.temperature_settling)
    dev = (os_nom - spec.overshoot) / tol
    r = jnp.stack([
        jax.nn.relu(jnp.abs(dev) - opts.overshoot_band) * 4.0,
        opts.centre_weight * dev,
        jax.nn.relu((ts_nom - (1 - opts.settling_margin) * spec.settling_time) / s_t),
        jax.nn.relu((worst_os - (spec.robust_overshoot - opts.overshoot_margin)) / tol) * 4.0,
        jax.nn.relu((worst_ts - (1 - opts.settling_margin) * spec.robust_settling_time) / s_t),
        opts.late_weight * jnp.sum(jnp.where(on, late[None, :], 0.0), axis=1) / n_on,
    ], axis=1)  # (3 joints, 6)
    mask = jnp.stack([has_nom, has_nom, has_nom, has_any, has_any, has_any], axis=1)
    return jnp.where(mask, r, 0.0).reshape(-1)


@dataclasses.dataclass
class TuneHistory:
    """Per-iteration record: objective, worst exact overshoot and settling per joint."""

    objective: list = dataclasses.field(default_factory=list)
    worst_overshoot: list = dataclasses.field(default_factory=list)
    worst_settling: list = dataclasses.field(default_factory=list)
    nominal_overshoot: list = dataclasses.field(default_factory=list)
    gains: list = dataclasses.field(default_factory=list)
    met: list = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class TuneResult:
    """Outcome of :func:`tune`.

    Attributes:
        gains: the tuned :class:`~exdyn_jax.controller.Gains` (the best found:
            the first that met the spec, else the lowest objective).
        initial: the starting gains.
        check: :class:`~tuning.spec.SpecCheck` of the verification.
        metrics: exact :class:`~tuning.metrics.ExactMetrics` of the verification.
        responses: :class:`~tuning.experiments.StepResponses` of the verification
            (``t``, ``y``, ``target``, ``peak_force_ratio``, ``diverged``).
        initial_check, initial_metrics, initial_y, initial_target: the same for the
            initial gains.
        iterations: Adam steps taken.
        wall_time: s, the whole run (compilation included).
        compile_time: s, the first evaluation (compilation and one run).
        history: :class:`TuneHistory`.
        message: what happened, in words (which constraint binds if the spec
            was not met).
        inner, initial_inner: on the hydraulic drive, the tuned and the
            starting :class:`~exdyn_jax.inner_loop.InnerLoop` (``None`` on the
            force model).
    """

    gains: Gains
    initial: Gains
    check: SpecCheck
    metrics: ExactMetrics
    responses: StepResponses
    initial_check: SpecCheck
    initial_metrics: ExactMetrics
    initial_y: Any
    initial_target: Any
    iterations: int
    wall_time: float
    compile_time: float
    history: TuneHistory
    message: str
    inner: Any = None
    initial_inner: Any = None

    @property
    def met(self) -> bool:
        return self.check.met


def describe_outcome(check: SpecCheck, peak_force_ratio, diverged, experiments: StepExperiments, spec: TuningSpec,
              metrics: ExactMetrics, horizon: float) -> str:
    """The outcome in words, naming what was checked: the nominal experiments
    against the spec, the rest against the relaxed robust limits only (how many
    of those lie outside the nominal limits), the step sizes, and whether a ram
    reached its force limit."""
    if np.any(np.asarray(diverged)):
        k = int(np.flatnonzero(np.asarray(diverged))[0])
        return f"the closed loop diverged on {int(np.sum(diverged))} experiment(s), first: {experiments.labels[k]}"
    peak = float(np.max(np.asarray(peak_force_ratio)))
    if check.met:
        nominal = np.asarray(experiments.nominal, bool)
        os_ = np.asarray(metrics.overshoot)
        ts = np.asarray(metrics.settling_or_horizon(horizon))
        inside = ((os_ >= spec.overshoot - spec.overshoot_tolerance) & (os_ <= spec.overshoot + spec.overshoot_tolerance)
                  & (ts <= spec.settling_time))
        others = int(np.sum(~nominal))
        msg = (f"spec met on the {int(nominal.sum())} nominal experiments ({spec.overshoot:g} +- "
               f"{spec.overshoot_tolerance:g} % overshoot, settling within {spec.settling_time:g} s)")
        if others:
            msg += (f"; the other {others} (model error, payload, soil) meet the robust limits "
                    f"({spec.robust_overshoot:g} %, {spec.robust_settling_time:g} s), "
                    f"{int(np.sum(~inside & ~nominal))} of them outside the nominal limits")
        msg += f"; {set_summary(experiments)}"
        msg += (", no ram at its force limit (small-signal)" if peak < 0.999
                else f", the rams at their force limits (large-step; peak force / limit {peak:.3f})")
        return msg
    parts = []
    for name in check.binding:
        c = check.constraints[name]
        parts.append(f"{name} (got {c['value']:.4g}, on {c['experiment']})")
    msg = f"spec NOT met ({set_summary(experiments)}); binding: " + "; ".join(parts)
    if peak >= 0.999:
        msg += f"; the rams reach their force limits (peak force / limit {peak:.3f}): the target asks for more force than they have"
    return msg


def verify(machine, soil, gains, experiments, spec: TuningSpec, *, contact=None, duration: float = 0.3, rate: float = 1000.0,
           actuator: str = "force", inner=None):
    """Exact metrics and spec check of ``gains`` on every experiment (one
    simulation of the set, ``duration`` s, on ``actuator`` with the drive's
    inner loop ``inner``). A diverged experiment fails the check.

    Returns ``(check, metrics, responses)``.
    """
    res = jax.device_get(simulate_steps(machine, soil, gains, experiments, contact=contact, duration=duration, rate=rate,
                                        actuator=actuator, inner=inner))
    metrics = exact_metrics(res.t, res.y, res.target, band=spec.band)
    check = check_spec(spec, experiments, metrics, duration)
    diverged = np.flatnonzero(np.asarray(res.diverged))
    if diverged.size:
        name = f"diverged on {diverged.size} experiment(s)"
        constraints = dict(check.constraints)
        constraints[name] = {"value": float(diverged.size), "limit": 0.0, "met": False, "joint": None, "experiment": experiments.labels[int(diverged[0])]}
        check = SpecCheck(False, constraints, [name, *check.binding], check.worst)
    return check, metrics, res


def design_for_spec(machine: Machine, experiments: StepExperiments, spec: TuningSpec, like: Gains) -> Gains:
    """The second-order design for ``spec`` in the space of ``like``, with its
    force gains (torque space: scaled by ``D`` at the first nominal experiment's
    pose, or the first experiment's)."""
    nominal = [i for i, flag in enumerate(experiments.nominal) if flag]
    q_op = np.asarray(experiments.q_operating)[nominal[0] if nominal else 0]
    design = second_order_gains(spec.overshoot / 100.0, spec.settling_time, space=like.space, machine=machine, q_operating=q_op, band=spec.band)
    return Gains(kp=design.kp, kd=design.kd, kf=np.broadcast_to(np.asarray(like.kf, float), (3,)), space=like.space)


def design_theta(machine: Machine, experiments: StepExperiments, spec: TuningSpec, initial: Gains, theta0, kf_max: float, shared_kf: bool,
                 inner_bandwidth=None):
    """Log-gains ``(R, 3)`` of :func:`design_for_spec` in the search space (the
    start's inner loops kept), or None when the start ``theta0`` already is
    that design (the design-start rule of the tuner and of the Nelder-Mead
    baseline)."""
    theta = np.asarray(search_space(design_for_spec(machine, experiments, spec, initial), kf_max, shared_kf, inner_bandwidth)[0])
    return None if np.allclose(theta, np.asarray(theta0), rtol=0, atol=1e-9) else theta


def project(theta, kf_max: float):
    """Clamp the force log-gains (row 2) at ``log(kf_max)`` and, with a fourth
    row, the inner loops' log-bandwidths to :data:`INNER_BANDWIDTH_BOUNDS`."""
    theta = jnp.asarray(theta)
    theta = theta.at[2].set(jnp.minimum(theta[2], math.log(kf_max)))
    if theta.shape[0] > 3:
        lo, hi = (math.log(b) for b in INNER_BANDWIDTH_BOUNDS)
        theta = theta.at[3].set(jnp.clip(theta[3], lo, hi))
    return theta


def search_space(initial: Gains, kf_max: float, shared_kf: bool, inner_bandwidth=None):
    """Starting log-gains ``(R, 3)`` and the map ``P`` from the search variables
    to the flat log-gains (``theta = P z``): the identity, or with ``shared_kf``
    a map whose last variable is the one force log-gain (the start's
    geometric mean), clamped at ``kf_max``. With ``inner_bandwidth`` ``(3,)``
    rad/s a fourth row holds the inner loops' log-bandwidths (``R = 4``)."""
    theta0 = log_gains(initial)
    if inner_bandwidth is not None:
        theta0 = np.concatenate([theta0, np.log(np.asarray(inner_bandwidth, float)).reshape(1, 3)])
    size = theta0.size
    tie = np.eye(size)
    if shared_kf:
        theta0[2] = np.mean(theta0[2])
        free = [k for k in range(size) if k // 3 != 2]  # every log-gain but the three Kf
        tie = np.zeros((size, len(free) + 1))
        for col, k in enumerate(free):
            tie[k, col] = 1.0
        tie[6:9, -1] = 1.0
    return project(theta0, kf_max), tie


class _Evaluation(NamedTuple):
    theta: Any
    residuals: Any
    jacobian: Any  # d residuals / d theta, (18, 3 gains, 3 joints)
    value: float
    check: SpecCheck
    exact: ExactMetrics
    y: Any
    target: Any
    peak_force_ratio: Any
    diverged: Any
    limit_times: Any  # (E, 4, 3) s: force limit, relief, spool stop, pump (see _limit_times)


def tune(
    machine: Machine,
    soil: AlekseevaSoil,
    experiments: StepExperiments,
    initial: Gains,
    spec: TuningSpec = TuningSpec(),
    *,
    contact: SoilContact | None = None,
    options: TunerOptions = TunerOptions(),
    progress: bool | Callable = False,
    inner: InnerLoop | None = None,
) -> TuneResult:
    """Tune per-joint ``Kp, Kd, Kf`` (log-gains; on the hydraulic drive also
    the inner force loops' bandwidths) to meet ``spec`` on ``experiments``.

    Args:
        machine: the true plant.
        soil: what an engaged bucket digs (and what weighs in it).
        experiments: the robust set (its ``nominal`` flags mark the nominal ones).
        initial: starting gains (their ``space`` is kept; a ``Kf`` below 0.1 starts at 0.1).
        spec: the targets.
        contact: soil contact settings (default :class:`~exdyn_jax.soil.SoilContact`).
        options: :class:`TunerOptions`.
        progress: show a progress bar (tqdm), or a callable ``f(iteration, objective, check)``.
        inner: on the drive, the starting inner loop (default
            :func:`~exdyn_jax.inner_loop.default_inner_loop`, force mode).

    Returns:
        :class:`TuneResult`. When the spec cannot be met the result holds the best
        gains found and ``message`` names the binding constraints.
    """
    t_start = time.perf_counter()
    if len(experiments) == 0:
        raise ValueError("experiments: the set is empty")
    contact = step_contact(contact)
    space = initial.space
    hydraulic = options.actuator == "hydraulic"
    if hydraulic and inner is None:
        inner = default_inner_loop(machine)
    if hydraulic and inner.mode != "force":
        raise ValueError("inner: the tuner tunes the force mode's inner loop; the velocity mode ignores the outer gains")
    start_bandwidth = inner_bandwidths(machine, inner) if hydraulic and options.tune_inner else None
    theta, tie = search_space(initial, options.kf_max, options.shared_kf, start_bandwidth)
    rows = theta.shape[0]
    kf_var = np.any(tie[6:9] > 0, axis=0)
    inner_var = np.any(tie[9:] > 0, axis=0)
    substeps = experiment_substeps(options.actuator, options.rate)
    nominal = jnp.asarray(experiments.nominal, bool)
    onehot = group_onehot(experiments, theta.dtype)
    n = int(round(options.duration * options.rate)) + 1
    t = np.arange(n) / options.rate
    joint = np.asarray(experiments.joint, int)
    is_nominal = np.asarray(experiments.nominal, bool)
    drag = drag_setup(machine, soil, contact, experiments, options.duration, options.rate)

    @jax.jit
    def residuals_and_jacobian(metrics, jac, th):
        res = lambda m: _residuals(m, th, nominal, onehot, spec, options)
        r = res(metrics)
        dr_dm = jax.jacrev(res)(metrics)  # (R, E, K): 18 cotangents rather than 3E tangents
        # chain rule through each experiment's own-joint Jacobian, onto its joint's column
        return r, jnp.einsum("rek,ekg,ej->rgj", dr_dm, jac, onehot)

    compile_time = math.nan

    def evaluate(th) -> _Evaluation:
        nonlocal compile_time
        own_drag = baseline = None
        if drag is not None:  # the step-free runs at this design (the primal program of the set, which verify runs too)
            runs = simulate_runs(machine, soil, contact, gains_from_log(th, space), drag, options.duration, options.rate, substeps,
                                 options.actuator, inner_from_log(machine, th, inner) if th.shape[0] > 3 else inner)
            baseline = baseline_of(drag, runs)
            own_drag = drag.experiment_inputs()
        jac, aux = metrics_and_jacobians(machine, soil, contact, th, experiments, space, spec.band, spec.settling_time, options.duration,
                                         options.rate, substeps, options.actuator, inner, own_drag, baseline)
        metrics, y, target, ratio, diverged, limits = aux
        y, target = np.asarray(y), np.asarray(target)
        exact = exact_metrics(t, y, target, band=spec.band)
        if options.exact_values:
            # the residuals take the exact overshoot and settling time (what the
            # spec is checked on) and the smooth metrics' derivatives
            smooth = np.asarray(metrics)
            metrics = np.stack([exact.overshoot, exact.settling_or_horizon(options.duration), smooth[:, 2]], axis=1)
            metrics = np.where(np.isfinite(metrics), metrics, smooth)
        r, jr = residuals_and_jacobian(jnp.asarray(metrics), jac, th)
        r_np = np.asarray(r)
        if math.isnan(compile_time):
            compile_time = time.perf_counter() - t_start
        check = check_spec(spec, experiments, exact, options.duration)
        return _Evaluation(th, r, jr, 0.5 * float(r_np @ r_np), check, exact, y, target, np.asarray(ratio), np.asarray(diverged),
                           np.asarray(limits))

    history = TuneHistory()
    bar = None

    def record(ev: _Evaluation, it: int):
        nonlocal bar
        nom_os = [float(np.mean(ev.exact.overshoot[is_nominal & (joint == j)])) if np.any(is_nominal & (joint == j)) else math.nan for j in range(3)]
        history.objective.append(ev.value)
        history.worst_overshoot.append([ev.check.worst[k]["overshoot"] for k in ev.check.worst])
        history.worst_settling.append([ev.check.worst[k]["settling_time"] for k in ev.check.worst])
        history.nominal_overshoot.append(nom_os)
        history.gains.append(np.exp(np.asarray(ev.theta)).tolist())
        history.met.append(bool(ev.check.met))
        if progress is True and bar is None:  # after the first evaluation, which is mostly compilation
            bar = evaluation_bar(f"tune ({options.method})", options.iterations, it - 1)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{ev.value:.3g}", worst_os=f"{max(history.worst_overshoot[-1]):.2f}", met=ev.check.met)
        elif callable(progress):
            progress(it, ev.value, ev.check)
        return ok(ev)

    def ok(ev: _Evaluation) -> bool:
        return bool(ev.check.met) and not bool(np.any(ev.diverged))

    def better(a: _Evaluation, b: _Evaluation) -> bool:
        return (0 if ok(a) else 1, a.value) < (0 if ok(b) else 1, b.value)

    try:
        current = evaluate(theta)
        first = current
        best = current
        done = record(current, 1) and options.stop_when_met
        it = 1
        if options.design_start and not done and it < options.iterations:
            # far-off starts (the paper's printed gains put the poles near the 1 kHz
            # sampling limit) leave the local steps nowhere to go: the textbook design
            # for the spec is one more simulation, and the search continues from the better
            theta_design = design_theta(machine, experiments, spec, initial, theta, options.kf_max, options.shared_kf,
                                        start_bandwidth)
            if theta_design is not None:
                candidate = evaluate(jnp.asarray(theta_design))
                it += 1
                done = record(candidate, it) and options.stop_when_met
                if better(candidate, current):
                    current = best = candidate
        if options.method == "adam":
            optimizer = optax.adam(options.learning_rate)
            z = jnp.asarray(np.linalg.lstsq(tie, np.asarray(current.theta).reshape(-1), rcond=None)[0])  # the start or the design
            opt_state = optimizer.init(z)
            while not done and it < options.iterations:
                grad = jnp.einsum("r,rgj->gj", current.residuals, current.jacobian).reshape(-1) @ jnp.asarray(tie)
                updates, opt_state = optimizer.update(grad, opt_state, z)
                z = optax.apply_updates(z, updates)
                theta_new = project((jnp.asarray(tie) @ z).reshape(rows, 3), options.kf_max)
                z = jnp.asarray(np.linalg.lstsq(tie, np.asarray(theta_new).reshape(-1), rcond=None)[0])
                current = evaluate(theta_new)
                it += 1
                best = current if better(current, best) else best
                done = record(current, it) and options.stop_when_met
        else:
            # the search variables z (theta = tie z): a tied log-gain is the
            # first entry of theta that it sets
            pick = np.argmax(tie > 0, axis=0)
            lm = lm_options(options)
            # the force log-gains are bounded above: one at its bound that the
            # step would raise is held there (the solver's active set), so the
            # other gains' step does not count on it
            upper = jnp.asarray(np.where(kf_var, math.log(options.kf_max),
                                         np.where(inner_var, math.log(INNER_BANDWIDTH_BOUNDS[1]), np.inf)))
            lower = jnp.asarray(np.where(inner_var, math.log(INNER_BANDWIDTH_BOUNDS[0]), -np.inf))
            lam, nu = jnp.asarray(lm.damping), jnp.asarray(lm.damping_up)
            idle = 0  # consecutive trials that lowered nothing
            while not done and it < options.iterations and idle < options.patience:
                jr = np.asarray(current.jacobian).reshape(current.jacobian.shape[0], 3 * rows) @ tie
                r = np.asarray(current.residuals)
                z = jnp.asarray(np.asarray(current.theta).reshape(-1)[pick])
                # a step limit in log-gain units: the metrics are strongly nonlinear far out
                z_trial, predicted = _propose(lm, DenseSolve(), z, DenseNormal(jnp.asarray(jr.T @ jr), jnp.asarray(jr.T @ r)), lam,
                                              upper=upper, lower=lower)
                trial = evaluate(jnp.asarray((tie @ np.asarray(z_trial)).reshape(rows, 3)))
                it += 1
                best = trial if better(trial, best) else best
                done = record(trial, it) and options.stop_when_met
                # a trial that meets the spec is taken even where the objective rose
                taken, rho, _ = acceptance(lm, current.value, trial.value, predicted)
                taken = bool(taken) or ok(trial)
                lam, nu = update_damping(lm, lam, nu, taken, rho)
                idle = 0 if taken else idle + 1
                if taken:
                    current = trial
    finally:  # also on Ctrl-C: the bar's line ends before what follows
        if bar is not None:
            bar.close()
    g = gains_from_log(best.theta, space)
    gains = Gains(kp=np.asarray(g.kp), kd=np.asarray(g.kd), kf=np.asarray(g.kf), space=space)
    tuned_inner = inner
    if hydraulic and rows > 3:
        tuned_inner = jax.tree_util.tree_map(np.asarray, inner_from_log(machine, best.theta, inner))
    lt = np.asarray(best.limit_times)
    responses = StepResponses(
        t=t, y=best.y, target=best.target, q=None, ram_force_cmd=None, peak_force_ratio=best.peak_force_ratio,
        saturation_time=lt[:, 0], diverged=best.diverged,
        relief_time=lt[:, 1] if hydraulic else None, spool_saturation_time=lt[:, 2] if hydraulic else None,
        pump_limit_time=lt[:, 3, 0] if hydraulic else None,
    )
    return TuneResult(
        gains=gains,
        inner=tuned_inner,
        initial_inner=inner,
        initial=initial,
        check=best.check,
        metrics=best.exact,
        responses=responses,
        initial_check=first.check,
        initial_metrics=first.exact,
        initial_y=first.y,
        initial_target=first.target,
        iterations=it,
        wall_time=time.perf_counter() - t_start,
        compile_time=compile_time,
        history=history,
        message=describe_outcome(best.check, best.peak_force_ratio, best.diverged, experiments, spec, best.exact,
                          options.duration),
    )


__all__ = ["INNER_BANDWIDTH_BOUNDS", "inner_bandwidths", "inner_from_log", "DAMPING_DOWN", "DAMPING_MIN", "DAMPING_UP", "RIDGE", "describe_outcome", "lm_options", "metrics_and_jacobians", "evaluation_bar", "design_for_spec", "design_theta", "project", "search_space", "TuneHistory", "TuneResult", "TunerOptions", "gains_from_log", "log_gains", "tune", "verify"]
