"""Joint step responses of the closed loop and exact step-response metrics.

Three parts:

* :func:`step_info`: step-response metrics of a *sampled* response (numpy),
  defined exactly as python-control's ``control.step_info(y, T, yfinal=...,
  SettlingTimeThreshold=..., RiseTimeLimits=...)`` defines them on the same
  arrays (the tests check the two agree), with two additions: an initial value
  ``y0`` and a step time ``t_step`` (the metrics are those of ``y - y0`` on the
  time axis ``t - t_step``), and the steady-state error.
* :func:`joint_step_experiment`: a step of one joint's reference from an
  operating pose, through :func:`exdyn_jax.simulation.simulate` with the
  (mass-offset) primary controller, in free air unless a soil is given.
* :func:`printed_gain_step_report`: overshoot and 2 % settling time of small
  joint steps for the paper's printed gains ``Kp = 638 863``, ``Kv = 800`` read
  both ways (acceleration and torque space) and for the second-order design
  (10 % overshoot, 0.1 s settling, both spaces), at the operating pose in the
  middle of the default dig's drag, next to the ideal continuous second-order
  numbers (``docs/model-conventions.md``, "Controller").

Definitions (``d = y - y0``, ``yf`` the final value: ``target`` if given, else
the last sample of ``d``; ``tau = t - t_step``):

* rise time: ``tau`` of the first sample with ``sign(yf) (d - hi yf) >= 0``
  minus that of the first sample with ``sign(yf) (d - lo yf) >= 0``
  (``(lo, hi) = rise_limits``, default 10-90 %). NaN if a level is never reached
  (python-control raises ``IndexError`` there).
* settling time: the first sample time from which the response stays inside the
  band ``|d / yf - 1| < threshold`` until the end of the record, i.e. the sample
  after the last one outside the band (a sample *on* the band edge counts as
  outside); measured from the step. NaN (and ``settled = False``) when the last
  sample is still outside: the response does not settle inside the horizon.
  ``tau[0]`` if no sample is ever outside.
* overshoot: ``100 (max(sign(yf) d) - |yf|) / |yf|`` percent if positive, else 0.
* undershoot: ``-100 d_min / yf`` percent for the sample of least
  ``sign(yf) d`` if that is on the other side of zero, else 0.
* peak: ``max |d|``; peak time: ``tau`` of its first sample.
* settling min / max: min / max of ``d`` from the 90 % rise sample on, with
  ``yf`` included.
* steady-state error: ``yf - d[-1]`` (zero when ``yf`` is the last sample).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.sim_options import SimOptions
from exdyn_jax.controller import Controller
from exdyn_jax.kinematics import tip_position
from exdyn_jax.machine import Machine
from exdyn_jax.names import GAIN_CHOICES, JOINT_NAMES
from exdyn_jax.reference import Reference


#: Readings of the gains compared by :func:`printed_gain_step_report`.
READINGS = GAIN_CHOICES  # the named gain designs of exdyn_jax.scenario.named_gains


# ----------------------------------------------------------------------------- metrics


class StepInfo(NamedTuple):
    """Step-response metrics (see the module docstring for the definitions).

    Attributes:
        rise_time: s (NaN if the upper rise level is never reached).
        settling_time: s from the step (NaN if not settled inside the record).
        settling_min, settling_max: extremes of the response after the rise.
        overshoot: percent of the final value.
        undershoot: percent of the final value.
        peak: largest ``|y - y0|``.
        peak_time: s from the step.
        steady_state_value: the final value ``yf`` used (``target`` or last sample).
        steady_state_error: ``yf - (y[-1] - y0)``.
        settled: whether the response ends inside the settling band.
    """

    rise_time: float
    settling_time: float
    settling_min: float
    settling_max: float
    overshoot: float
    undershoot: float
    peak: float
    peak_time: float
    steady_state_value: float
    steady_state_error: float
    settled: bool

    def as_control_dict(self) -> dict[str, float]:
        """The same numbers under python-control's ``step_info`` keys."""
        return {
            "RiseTime": self.rise_time,
            "SettlingTime": self.settling_time,
            "SettlingMin": self.settling_min,
            "SettlingMax": self.settling_max,
            "Overshoot": self.overshoot,
            "Undershoot": self.undershoot,
            "Peak": self.peak,
            "PeakTime": self.peak_time,
            "SteadyStateValue": self.steady_state_value,
        }


def step_info(
    t,
    y,
    *,
    target: float | None = None,
    y0: float = 0.0,
    t_step: float | None = None,
    settling_threshold: float = 0.02,
    rise_limits: tuple[float, float] = (0.1, 0.9),
) -> StepInfo:
    """Step-response metrics of a sampled response.

    Args:
        t: ``(N,)`` sample times, s, increasing.
        y: ``(N,)`` response samples.
        target: final (steady-state) value of ``y - y0``, e.g. the step size; by
            default the last sample of ``y - y0``.
        y0: value of ``y`` before the step (subtracted).
        t_step: time of the step, s (times are measured from it; default ``t[0]``).
        settling_threshold: half-width of the settling band as a fraction of the
            final value (0.02: the 2 % band).
        rise_limits: ``(lo, hi)`` fractions of the final value for the rise time.

    Returns:
        :class:`StepInfo`. With ``y0 = 0`` and ``t_step = t[0] = 0`` its fields
        equal ``control.step_info(y, t, yfinal=target,
        SettlingTimeThreshold=settling_threshold, RiseTimeLimits=rise_limits)``.

    Raises:
        ValueError: mismatched or empty arrays, non-finite samples, a final value
            of zero, or a non-positive threshold.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if t.shape != y.shape or t.size == 0:
        raise ValueError(f"t and y must be non-empty 1-D arrays of one length, got {t.shape} and {y.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise ValueError("t and y must be finite")
    if not settling_threshold > 0:
        raise ValueError(f"settling_threshold must be positive, got {settling_threshold}")
    lo, hi = (float(v) for v in rise_limits)
    tau = t - (t[0] if t_step is None else float(t_step))
    d = y - float(y0)
    yf = float(d[-1]) if target is None else float(target)
    if not math.isfinite(yf) or yf == 0.0:
        raise ValueError(f"the final value must be finite and non-zero, got {yf}")
    sgn = math.copysign(1.0, yf)

    # rise time
    i_lo = np.flatnonzero(sgn * (d - lo * yf) >= 0)
    i_hi = np.flatnonzero(sgn * (d - hi * yf) >= 0)
    rise_time = float(tau[i_hi[0]] - tau[i_lo[0]]) if (i_lo.size and i_hi.size) else math.nan

    # settling time: the sample after the last one outside the band
    outside = np.flatnonzero(np.abs(d / yf - 1.0) >= settling_threshold)
    first_in = 0 if outside.size == 0 else int(outside[-1]) + 1
    settled = first_in < d.size
    settling_time = float(tau[first_in]) if settled else math.nan

    if i_hi.size:
        settling_min = float(min(d[i_hi[0]:].min(), yf))
        settling_max = float(max(d[i_hi[0]:].max(), yf))
    else:
        settling_min = settling_max = math.nan

    dy_os = abs(float((sgn * d).max())) - abs(yf)
    overshoot = abs(100.0 * dy_os / yf) if dy_os > 0 else 0.0

    y_us = float(d[int(np.argmin(sgn * d))])
    undershoot = -100.0 * y_us / yf if sgn * y_us < 0 else 0.0

    i_pk = int(np.argmax(np.abs(d)))
    return StepInfo(
        rise_time=rise_time,
        settling_time=settling_time,
        settling_min=settling_min,
        settling_max=settling_max,
        overshoot=float(overshoot),
        undershoot=float(undershoot),
        peak=float(abs(d[i_pk])),
        peak_time=float(tau[i_pk]),
        steady_state_value=yf,
        steady_state_error=float(yf - d[-1]),
        settled=bool(settled),
    )


def percent_overshoot(t, y, **kwargs) -> float:
    """Percent overshoot (:func:`step_info`)."""
    return step_info(t, y, **kwargs).overshoot


def settling_time(t, y, **kwargs) -> float:
    """Settling time from the step, s (NaN if not settled; :func:`step_info`)."""
    return step_info(t, y, **kwargs).settling_time


def rise_time(t, y, **kwargs) -> float:
    """Rise time, s (10-90 % by default; :func:`step_info`)."""
    return step_info(t, y, **kwargs).rise_time


def steady_state_error(t, y, **kwargs) -> float:
    """Final value minus the last sample (:func:`step_info`)."""
    return step_info(t, y, **kwargs).steady_state_error


def peak(t, y, **kwargs) -> tuple[float, float]:
    """``(peak, peak_time)`` (:func:`step_info`)."""
    s = step_info(t, y, **kwargs)
    return s.peak, s.peak_time


# ----------------------------------------------------------------------------- ideal second order


def second_order_step(zeta: float, wn: float, t):
    """Unit step response of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` at times ``t`` (numpy)."""
    t = np.asarray(t, dtype=float)
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta**2)
        phase = math.acos(zeta)
        return 1.0 - np.exp(-zeta * wn * t) * np.sin(wd * t + phase) / math.sqrt(1.0 - zeta**2)
    if zeta == 1.0:
        return 1.0 - np.exp(-wn * t) * (1.0 + wn * t)
    r = math.sqrt(zeta**2 - 1.0)
    p1, p2 = -wn * (zeta - r), -wn * (zeta + r)
    return 1.0 + (p2 * np.exp(p1 * t) - p1 * np.exp(p2 * t)) / (p1 - p2)


class IdealSecondOrder(NamedTuple):
    """Step metrics of the ideal continuous second-order loop.

    Attributes:
        zeta, wn: damping ratio and natural frequency, rad/s.
        overshoot: percent, ``100 exp(-zeta pi / sqrt(1 - zeta^2))``.
        settling_time: exact time of the last exit from the band, s.
        settling_envelope: ``-ln(threshold) / (zeta wn)`` (the envelope
            estimate, ``4 / (zeta wn)`` for 2 %), s.
    """

    zeta: float
    wn: float
    overshoot: float
    settling_time: float
    settling_envelope: float


def ideal_second_order(zeta: float, wn: float, threshold: float = 0.02) -> IdealSecondOrder:
    """Overshoot and exact settling time of the continuous second-order loop
    (the last crossing of ``|y - 1| = threshold``, located on a dense grid and
    refined by bisection)."""
    from scipy.optimize import brentq

    if not (zeta > 0 and wn > 0):
        raise ValueError(f"zeta and wn must be positive, got {zeta}, {wn}")
    os_pct = 100.0 * math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta**2)) if zeta < 1.0 else 0.0
    horizon = 3.0 * max(-math.log(threshold), 4.0) / (zeta * wn) + 20.0 / wn
    t = np.linspace(0.0, horizon, 400_001)
    g = np.abs(second_order_step(zeta, wn, t) - 1.0) - threshold
    k = int(np.flatnonzero(g >= 0)[-1])
    ts = brentq(lambda s: abs(float(second_order_step(zeta, wn, s)) - 1.0) - threshold, t[k], t[k + 1], xtol=1e-15)
    return IdealSecondOrder(zeta, wn, os_pct, float(ts), -math.log(threshold) / (zeta * wn))


# ----------------------------------------------------------------------------- closed-loop step


class StepExperiment(NamedTuple):
    """A joint step through the closed loop.

    Attributes:
        t: ``(N,)`` s, the controller instants (the step is at ``t = 0``).
        reference: ``(N,)`` the stepped joint's reference relative to the
            operating pose (``size`` everywhere: the reference jumps at ``t = 0``).
        response: ``(N,)`` the stepped joint's angle relative to the operating
            pose, rad.
        q_des, q: ``(N, 3)`` reference and joint angles, rad.
        ram_force_cmd, ram_force: ``(N, 3)`` commanded and applied ram forces, N.
        saturated: ``(N, 3)`` bool, the ram command hit a force limit.
        joint: index of the stepped joint (0 boom, 1 arm, 2 bucket).
        size: step size, rad.
        q_operating: ``(3,)`` the operating pose.
        result: the :class:`~exdyn_jax.simulation.SimResult`.
    """

    t: Any
    reference: Any
    response: Any
    q_des: Any
    q: Any
    ram_force_cmd: Any
    ram_force: Any
    saturated: Any
    joint: int
    size: float
    q_operating: Any
    result: Any

    @property
    def any_saturated(self) -> bool:
        return bool(np.any(self.saturated))

    def info(self, threshold: float = 0.02, rise_limits=(0.1, 0.9)) -> StepInfo:
        """Metrics of the response against the step size as the final value."""
        return step_info(self.t, self.response, target=self.size, settling_threshold=threshold, rise_limits=rise_limits)


def joint_index(joint) -> int:
    """Joint index 0, 1, 2 from an index or a name (boom, arm, bucket); ValueError otherwise."""
    if isinstance(joint, str):
        if joint not in JOINT_NAMES:
            raise ValueError(f"joint must be one of {JOINT_NAMES} or 0, 1, 2, got {joint!r}")
        return JOINT_NAMES.index(joint)
    j = int(joint)
    if j not in (0, 1, 2):
        raise ValueError(f"joint must be 0 (boom), 1 (arm) or 2 (bucket), got {joint!r}")
    return j


def step_reference(machine: Machine, q_operating, joint, size: float, duration: float = 0.5, rate: float = 1000.0) -> Reference:
    """A held joint reference ``q_d = q_operating + size e_joint`` sampled at
    ``rate`` for ``duration`` s (``N = round(duration rate) + 1`` samples from
    ``t = 0``), with zero rates and accelerations (``size = 0`` holds the
    pose). ``cartesian`` is the forward kinematics ``(x, z, phi)`` of ``q_d``
    and ``cartesian_rate`` zero."""
    j = joint_index(joint)
    if not math.isfinite(size):
        raise ValueError(f"step size must be finite, got {size}")
    if not (rate > 0 and duration > 0):
        raise ValueError(f"rate and duration must be positive, got rate={rate} Hz, duration={duration} s")
    q_op = np.asarray(q_operating, dtype=float).reshape(3)
    q_d = q_op.copy()
    q_d[j] += size
    lo, hi = np.asarray(machine.joints.lower, float), np.asarray(machine.joints.upper, float)
    if np.any(q_d < lo) or np.any(q_d > hi):
        raise ValueError(f"stepped reference {q_d} leaves the joint limits [{lo}, {hi}]")
    n = int(round(duration * rate)) + 1
    t = np.arange(n) / rate
    tip = np.asarray(tip_position(machine, jnp.asarray(q_d)))
    cart = np.array([tip[0], tip[1], q_d.sum()])
    zeros = np.zeros((n, 3))
    return Reference(
        t=t,
        cartesian=np.tile(cart, (n, 1)),
        cartesian_rate=zeros,
        q=np.tile(q_d, (n, 1)),
        qd=zeros.copy(),
        qdd=zeros.copy(),
    )


def joint_step_experiment(
    machine: Machine,
    controller: Controller,
    joint,
    size: float,
    q_operating,
    duration: float = 0.5,
    rate: float = 1000.0,
    soil=None,
    contact=None,
    *,
    substeps: int = 1,
) -> StepExperiment:
    """Step one joint's reference by ``size`` rad at ``t = 0`` from rest at
    ``q_operating`` (the other joints held) and simulate the closed loop.

    The controller is used as given: its primary controller is the inverse
    dynamics of the mass-offset nominal model (``controller.mass_offset``).
    Free air unless ``soil`` (and ``contact``) are given; the desired load is
    then the controller's soil model along the (motionless) reference, i.e. zero.

    Returns:
        :class:`StepExperiment` (numpy arrays).
    """
    from exdyn_jax.simulation import simulate

    j = joint_index(joint)
    q_op = np.asarray(q_operating, dtype=float).reshape(3)
    ref = step_reference(machine, q_op, j, size, duration, rate)
    if soil is not None and contact is None:
        from exdyn_jax.soil import SoilContact

        contact = SoilContact()
    res = simulate(machine, soil, contact, controller, ref, q0=q_op, qd0=np.zeros(3), options=SimOptions(substeps=substeps))
    res = jax.device_get(res)
    q = np.asarray(res.q)
    return StepExperiment(
        t=np.asarray(ref.t),
        reference=np.full(q.shape[0], float(size)),
        response=q[:, j] - q_op[j],
        q_des=np.asarray(ref.q),
        q=q,
        ram_force_cmd=np.asarray(res.ram_force_cmd),
        ram_force=np.asarray(res.ram_force),
        saturated=np.asarray(res.saturated),
        joint=j,
        size=float(size),
        q_operating=q_op,
        result=res,
    )


# ----------------------------------------------------------------------------- printed-gain report


def _limit_from_sensitivity(machine: Machine, c0, sens) -> float:
    push = np.asarray(machine.rams.force_push, float)
    pull = np.asarray(machine.rams.force_pull, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        up = np.where(sens > 0, (push - c0) / sens, np.inf)
        down = np.where(sens < 0, (-pull - c0) / sens, np.inf)
    return float(max(np.min(np.minimum(up, down)), 0.0))


def linear_step_limit(
    machine: Machine, controller: Controller, joint, q_operating, *, sign: float = 1.0, duration=0.5, rate=1000.0, probe=1e-6
) -> float:
    """Largest step (rad, magnitude) of ``joint`` whose ram commands stay inside
    the force limits, from the linearity of the loop: a run with no step (the
    operating pose held) gives the holding commands ``c0(t)``, a tiny ``probe``
    step their sensitivity ``s(t) = (c(t) - c0(t)) / probe``; the limit is the
    largest ``a`` with ``-pull <= c0 + a sign s <= push`` at every sample and ram."""
    j = joint_index(joint)
    hold = joint_step_experiment(machine, controller, j, 0.0, q_operating, duration, rate)
    tiny = joint_step_experiment(machine, controller, j, math.copysign(probe, sign), q_operating, duration, rate)
    return _limit_from_sensitivity(machine, hold.ram_force_cmd, (tiny.ram_force_cmd - hold.ram_force_cmd) / probe)


def sampled_pd_step(kp: float, kd: float, period: float, n: int):
    """Unit step response, at the sample instants ``k period`` (``k < n``), of the
    ideal computed-torque loop as the simulator runs it: a double integrator
    driven through a zero-order hold by ``u_k = kp (1 - x_k) - kd v_k`` computed
    from the sampled state (exact discretisation, no other dynamics). With
    ``kp = wn^2``, ``kd = 2 zeta wn`` it tends to :func:`second_order_step` as
    ``wn period -> 0``; at ``wn period = 0.8`` (the printed gains at 1 kHz) it is
    much less damped."""
    x = v = 0.0
    out = np.empty(int(n))
    for k in range(int(n)):
        out[k] = x
        u = kp * (1.0 - x) - kd * v
        x, v = x + period * v + 0.5 * period**2 * u, v + period * u
    return out


def sampled_pd_metrics(kp: float, kd: float, period: float, duration: float, threshold: float = 0.02) -> StepInfo:
    """:func:`step_info` of :func:`sampled_pd_step` over ``duration`` s."""
    n = int(round(duration / period)) + 1
    return step_info(np.arange(n) * period, sampled_pd_step(kp, kd, period, n), target=1.0, settling_threshold=threshold)


class StepRow(NamedTuple):
    """One line of :func:`printed_gain_step_report`.

    Attributes:
        reading: gains reading (see :data:`READINGS`).
        joint: joint name.
        size: step size, rad.
        overshoot: percent (against the step size), raw response.
        settling_time: 2 % (``threshold``) settling time around the step size,
            s (NaN: not settled inside the horizon).
        rise_time: 10-90 % rise time, s.
        steady_state_error: step size minus the response at the end, rad.
        saturated: whether any ram command hit a force limit during the step.
        saturation_time: ``(3,)`` time each ram spent at a limit, s.
        linear_limit: largest step (rad) that would not saturate any ram.
        linear_size: the unsaturated step used for the linear-regime metrics.
        linear_overshoot, linear_settling_time: metrics of the response to
            ``linear_size`` minus the response with no step (superposition: this
            removes the static offset that the mass mismatch leaves when the
            pose is held, which swamps steps of a few microradians).
        linear_saturated: whether the ``linear_size`` run saturated (it should not).
    """

    reading: str
    joint: str
    size: float
    overshoot: float
    settling_time: float
    rise_time: float
    steady_state_error: float
    saturated: bool
    saturation_time: Any
    linear_limit: float
    linear_size: float
    linear_overshoot: float
    linear_settling_time: float
    linear_saturated: bool


class IdealRow(NamedTuple):
    """Ideal loop for comparison: ``zeta``, ``wn`` (rad/s), overshoot (%),
    settling time (s) and how it was obtained (``note``)."""

    name: str
    zeta: float
    wn: float
    overshoot: float
    settling_time: float
    note: str


class StepReport(NamedTuple):
    """Result of :func:`printed_gain_step_report`.

    Attributes:
        rows: list of :class:`StepRow` (reading x joint).
        ideal: list of :class:`IdealRow`: the printed gains' ideal loop
            (zeta 0.50, wn 799.3 rad/s) and the design target's (zeta 0.5912),
            each continuous and sampled at the controller rate.
        q_operating: ``(3,)`` the operating pose, rad.
        duration, threshold, mass_offset, rate: settings used.
    """

    rows: list
    ideal: list
    q_operating: Any
    duration: float
    threshold: float
    mass_offset: float
    rate: float

    def row(self, reading: str, joint) -> StepRow:
        name = JOINT_NAMES[joint_index(joint)]
        for r in self.rows:
            if r.reading == reading and r.joint == name:
                return r
        raise KeyError((reading, name))

    def table(self) -> str:
        """A plain-text table of the report."""

        late = 0.95 * self.duration  # entered the band in the last 5 % of the record: unreliable

        def fmt_t(v):
            if not math.isfinite(v):
                return f">{self.duration:g} (unsettled)"
            return f"{v:.4f}" + ("*" if v > late else "")

        head = (
            f"{'reading':<20} {'joint':<7} {'step rad':>8} {'OS %':>7} {'Ts s':>16} {'sat?':>4} "
            f"{'unsat. limit':>12} {'lin. step':>9} {'OS % lin':>8} {'Ts s lin':>16}"
        )
        lines = [
            f"joint steps from rest at the drag pose q = {np.round(np.asarray(self.q_operating), 4).tolist()} rad, free air, "
            f"nominal masses {self.mass_offset:+.0%}, {self.rate:g} Hz, {self.threshold:.0%} band, horizon {self.duration:g} s",
            head,
            "-" * len(head),
        ]
        for r in self.rows:
            lines.append(
                f"{r.reading:<20} {r.joint:<7} {r.size:>8.3g} {r.overshoot:>7.2f} {fmt_t(r.settling_time):>16} "
                f"{'yes' if r.saturated else 'no':>4} {r.linear_limit:>12.3g} {r.linear_size:>9.3g} "
                f"{r.linear_overshoot:>8.2f} {fmt_t(r.linear_settling_time):>16}"
            )
        lines.append(f"* entered the band after {late:g} s, near the end of the record: not a reliable settling time")
        lines.append("ideal loops for comparison:")
        for i in self.ideal:
            lines.append(
                f"  {i.name:<30} zeta = {i.zeta:.4f}, wn = {i.wn:7.1f} rad/s: overshoot {i.overshoot:6.2f} %, "
                f"settling {i.settling_time:.4f} s ({i.note})"
            )
        return "\n".join(lines)


def printed_gain_step_report(
    machine: Machine | None = None,
    *,
    size: float = 0.01,
    q_operating=None,
    duration: float = 0.5,
    rate: float = 1000.0,
    mass_offset: float = 0.1,
    threshold: float = 0.02,
    readings: Sequence[str] = READINGS,
    joints: Sequence = (0, 1, 2),
    linear_fraction: float = 0.5,
    probe: float = 1e-6,
) -> StepReport:
    """Overshoot and settling time of small joint steps for the printed gains
    (both readings) and the second-order design (both spaces).

    Each joint in turn is stepped by ``size`` rad from rest at ``q_operating``
    (default: the middle of the default dig's drag, ``scenario.drag_pose``) in
    free air, with the nominal model's masses offset by ``mass_offset`` (the
    paper's +10 %). A row says whether a ram saturated. Because a saturated step
    says little about the loop itself, each row also gives the largest
    unsaturated step (:func:`linear_step_limit`) and the metrics of a step of
    ``linear_fraction`` of it (or of ``size`` if that is smaller), with the
    no-step response subtracted.

    Returns:
        :class:`StepReport`; ``report.table()`` formats it.
    """
    from exdyn_jax.controller import PAPER_KD, PAPER_KP, damping_for_overshoot
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.scenario import drag_pose, named_gains
    from exdyn_jax.soil import silty_clay_1996

    machine = koivo1996() if machine is None else machine
    if q_operating is None:
        q_operating = drag_pose(machine, default_dig_plan(silty_clay_1996()))
    q_op = np.asarray(q_operating, dtype=float).reshape(3)
    sign = math.copysign(1.0, size)
    rows = []
    for reading in readings:
        ctrl = Controller(gains=named_gains(reading, machine, q_op), mass_offset=mass_offset)
        for joint in joints:
            j = joint_index(joint)
            run = lambda a: joint_step_experiment(machine, ctrl, j, a, q_op, duration, rate)  # noqa: E731
            exp = run(size)
            info = exp.info(threshold)
            hold, tiny = run(0.0), run(sign * probe)
            limit = _limit_from_sensitivity(machine, hold.ram_force_cmd, (tiny.ram_force_cmd - hold.ram_force_cmd) / probe)
            lin = sign * min(abs(size), linear_fraction * limit)
            lin_exp = exp if lin == size else run(lin)
            if lin != 0.0:
                lin_info = step_info(exp.t, lin_exp.response - hold.response, target=lin, settling_threshold=threshold)
            else:
                lin_info = None
            rows.append(
                StepRow(
                    reading=reading,
                    joint=JOINT_NAMES[j],
                    size=float(size),
                    overshoot=info.overshoot,
                    settling_time=info.settling_time,
                    rise_time=info.rise_time,
                    steady_state_error=info.steady_state_error,
                    saturated=exp.any_saturated,
                    saturation_time=np.sum(exp.saturated, axis=0) / rate,
                    linear_limit=limit,
                    linear_size=float(lin),
                    linear_overshoot=math.nan if lin_info is None else lin_info.overshoot,
                    linear_settling_time=math.nan if lin_info is None else lin_info.settling_time,
                    linear_saturated=lin_exp.any_saturated,
                )
            )
    ideal = []
    zeta_d = damping_for_overshoot(0.10)
    wn_d = -math.log(0.02) / (zeta_d * 0.1)
    for name, kp, kd in (("printed Kp, Kv (acceleration)", PAPER_KP, PAPER_KD), ("10 % / 0.1 s design", wn_d**2, 2 * zeta_d * wn_d)):
        wn, zeta = math.sqrt(kp), kd / (2.0 * math.sqrt(kp))
        cont = ideal_second_order(zeta, wn, threshold)
        ideal.append(IdealRow(name, zeta, wn, cont.overshoot, cont.settling_time, "continuous, exact"))
        samp = sampled_pd_metrics(kp, kd, 1.0 / rate, duration, threshold)
        ideal.append(IdealRow(name, zeta, wn, samp.overshoot, samp.settling_time, f"sampled at {rate:g} Hz, zero-order hold"))
    return StepReport(rows, ideal, q_op, float(duration), float(threshold), float(mass_offset), float(rate))


__all__ = [
    "IdealRow",
    "IdealSecondOrder",
    "JOINT_NAMES",
    "READINGS",
    "StepExperiment",
    "StepInfo",
    "StepReport",
    "StepRow",
    "ideal_second_order",
    "joint_index",
    "joint_step_experiment",
    "linear_step_limit",
    "peak",
    "percent_overshoot",
    "printed_gain_step_report",
    "sampled_pd_metrics",
    "sampled_pd_step",
    "rise_time",
    "second_order_step",
    "settling_time",
    "steady_state_error",
    "step_info",
    "step_reference",
]
