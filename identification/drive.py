"""Identification of the hydraulic drive from logged pressures and spool commands.

The drive's model is :mod:`exdyn_jax.hydraulic_drive` (``docs/hydraulics.md``).
Per ram, with the pin-to-pin length ``L`` from the logged joint angles
(:func:`exdyn_jax.rams.ram_lengths`), the logged chamber pressures ``p_h``,
``p_r`` and the logged spool commands ``u_cmd``, the two chamber equations
integrated over an interval ``[t_a, t_b]`` read::

    1/beta int V_h dp_h = int (Q_h - Q_relief(p_h) + Q_makeup(p_h)) dt - A_h (L_b - L_a) - C_leak int (p_h - p_r) dt
    1/beta int V_r dp_r = int (Q_r - Q_relief(p_r) + Q_makeup(p_r)) dt + A_r (L_b - L_a) + C_leak int (p_h - p_r) dt

(the integral form, as :mod:`identification.momentum` writes the links'
equations: no derivative of a noisy pressure is taken; ``int V dp`` by the
trapezoidal rule is ``V_b p_b - V_a p_a - int p dV``, so the pressure noise
enters at the interval's ends and averaged inside it). The valve flows ``Q``
are the simulator's own (:func:`exdyn_jax.hydraulic_drive.valve_flows`, flow
sharing as the prior machine has it, the relief and make-up gains
``Q_rated / dp_relief``, ``Q_rated / dp_makeup`` moving with the fitted rated
flow), evaluated at the spool positions that the commands give through the
spool's first-order lag: with each command held for one control period, the
spool at any time is the exact solution of ``du/dt = (u_cmd(t - d) - u) /
tau_v``, ``d`` the delay of the logged commands behind the pressures. The
flows are integrated by the midpoint rule over each control period (the
midpoints stay half a period from the commands' steps, so the residual is
smooth in ``d`` near zero).

Unknowns (:data:`DRIVE_PARAMETERS`): the effective bulk modulus ``beta``
(one, as ``machine.hydraulics`` has it), per ram the valve's rated flow
``Q_rated`` (``K_v = Q_rated / sqrt(dp_rated)``), the leakage ``C_leak`` and
the spool time constant ``tau_v``, and the command delay ``d`` (one for the
log's commands). Internally ``log beta``, ``log Q_rated``, ``log tau_v``,
``C_leak / LEAKAGE_SCALE`` and ``d / DELAY_SCALE``: the leakage and the delay
may come out negative (a true zero is then inside the error bars). The rest
of the drive (areas, dead volumes, pressures of supply, tank and reliefs,
``dp_rated``, ``dp_lam``, the pump flow) is known from the prior machine.

The residuals (m^3, six per interval) are weighted per chamber by one over
their RMS, and the fit (the project's Levenberg-Marquardt,
:func:`exdyn_jax.levenberg_marquardt.least_squares`) is done twice: from the
prior machine with the weights at the prior, then with the weights of the
first fit's residuals (two-step weighted least squares, as the links'
``reweight``). Standard errors: Gauss-Newton at the optimum with the columns
scaled to unit norm; directions of scaled singular value at most ``rtol``
times the largest are undetermined (reported, never inverted; a parameter
loading on them gets an infinite standard error). Consecutive intervals share
their end samples, so their residuals are correlated; the covariance is the
batch-means sandwich over blocks of consecutive intervals
(:func:`identification.least_squares.block_scores_outer`), as for the links'
integral form.

Samples left out: the first :data:`SPOOL_SETTLE_S` of each log (the spool's
start is not logged: it is taken at the first command, and the error has
died out after some time constants) and, where ``exclude_relief``, a ram's
two equations over the intervals in which one of its logged pressures is
above the relief setting (the relief valve's characteristic is then what the
equations are about, and it is taken as known; the other rams' equations of
the interval stay).

:func:`drive_data` makes the per-log arrays (:class:`DriveData`) from a record
and its loaded :class:`~identification.data.DigLog`; :func:`fit_drive` fits
them. ``exdyn identify --fit hydraulic`` runs both.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.hydraulic_drive import (
    DriveState,
    makeup_flow,
    pressure_rates,
    ram_parameters,
    relief_flow,
    supply_share,
    valve_flows,
)
from exdyn_jax.levenberg_marquardt import LMOptions, least_squares
from exdyn_jax.machine import Machine
from exdyn_jax.names import RAMS as RAM_NAMES

__all__ = [
    "COMMAND_COLUMNS",
    "DEFAULT_INTERVAL_S",
    "DELAY_SCALE",
    "DRIVE_PARAMETERS",
    "DRIVE_UNITS",
    "DriveData",
    "DriveError",
    "DriveFit",
    "LEAKAGE_SCALE",
    "MAX_DELAY_S",
    "PRESSURE_SUBSTEPS",
    "PRESSURE_WINDOW_S",
    "SPOOL_SETTLE_S",
    "drive_data",
    "drive_equation_sides",
    "drive_parameter_values",
    "drive_residuals",
    "fit_drive",
    "machine_with_drive",
    "missing_drive_columns",
    "parameter_entries",
    "report_number",
    "pressure_errors",
    "simulated_pressures",
    "spool_midpoints",
]

#: The log's spool-command columns (dimensionless, the valve's -1 .. 1), boom, arm, bucket.
COMMAND_COLUMNS = tuple(f"u_cmd_{name}" for name in RAM_NAMES)
#: Interval of the integral form of the pressure equations, s (20 samples at 1 kHz).
DEFAULT_INTERVAL_S = 0.02
#: Left out at each log's start, s: the spool's unlogged start has died out (five default time constants).
SPOOL_SETTLE_S = 0.05
#: The leakage's unknown is ``C_leak / LEAKAGE_SCALE``, m^3/(s Pa) (0.6 L/min at 10 MPa).
LEAKAGE_SCALE = 1e-12
#: The delay's unknown is ``d / DELAY_SCALE``, s.
DELAY_SCALE = 1e-3
#: The fitted delay stays within +- this, s.
MAX_DELAY_S = 0.05

DRIVE_PARAMETERS = ("bulk_modulus", *(f"valve_rated_flow[{n}]" for n in RAM_NAMES), *(f"leakage[{n}]" for n in RAM_NAMES),
                    *(f"spool_time_constant[{n}]" for n in RAM_NAMES), "command_delay")
DRIVE_UNITS = ("Pa", *("m^3/s",) * 3, *("m^3/(s Pa)",) * 3, *("s",) * 3, "s")
_N = len(DRIVE_PARAMETERS)
_LOG = np.array([True, True, True, True, False, False, False, True, True, True, False])  # log-parametrised unknowns
_SCALE = np.array([1.0] * 4 + [LEAKAGE_SCALE] * 3 + [1.0] * 3 + [DELAY_SCALE])
_LOADING_TOL = 1e-6  # squared loading on the undetermined directions above which a parameter is undetermined


class DriveError(ValueError):
    """A log or an option the drive fit cannot use (names the file, column or option)."""


# ----------------------------------------------------------------------------- data


def missing_drive_columns(record) -> list[str]:
    """The columns a :class:`~exdyn_jax.records.DigRecord` lacks for the drive
    fit: the six chamber pressures (as one group) and the three spool commands."""
    from exdyn_jax.records import COLS_PH, COLS_PR

    missing = [] if record.has_pressures else [*COLS_PH, *COLS_PR]
    return missing + [c for c in COMMAND_COLUMNS if c not in record.extra]


@dataclasses.dataclass(frozen=True)
class DriveData:
    """One log's signals for the drive fit, ``N`` samples at ``dt`` (NumPy, SI).

    Attributes:
        t: ``(N,)`` s.
        p_head, p_rod: ``(N, 3)`` logged chamber pressures, Pa.
        command: ``(N, 3)`` logged spool commands (dimensionless).
        length: ``(N, 3)`` ram lengths, m, from the logged joint angles.
        hold: ``"zero-order"`` (each command held until the next sample) or
            ``"linear-held"`` (a faster controller's held outputs on the line
            between samples).
        periods: control periods per sample period (1 for ``"zero-order"``).
        source: where the log came from (for messages).
    """

    t: np.ndarray
    p_head: np.ndarray
    p_rod: np.ndarray
    command: np.ndarray
    length: np.ndarray
    hold: str
    periods: int
    source: str

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


def drive_data(record, log, machine: Machine) -> DriveData:
    """The drive fit's signals of one log: its record's pressures and spool
    commands, and the ram lengths of its logged joint angles.

    Args:
        record: the :class:`~exdyn_jax.records.DigRecord` (``read_record``).
        log: its :class:`~identification.data.DigLog` (``load_logs``), on the
            record's own samples (not resampled).
        machine: the prior machine (the ram linkage).

    Raises:
        DriveError: a missing column, or the log resampled.
    """
    from exdyn_jax.rams import ram_lengths

    where = str(record.path or log.source or "log")
    missing = missing_drive_columns(record)
    if missing:
        raise DriveError(f"{where}: missing column {missing[0]!r}: the drive fit (--fit hydraulic) needs the six chamber "
                         f"pressures and the spool commands {', '.join(COMMAND_COLUMNS)}")
    t = np.asarray(record.t, np.float64)
    if len(log) != t.shape[0] or not np.allclose(np.asarray(log.t) - log.t[0], t - t[0], rtol=0, atol=1e-9 * max(1.0, t[-1])):
        raise DriveError(f"{where}: the drive fit uses each log at its own samples; do not resample it (--rate)")
    hold = log.meta.get("force_hold")
    periods = 1
    if hold == "linear-held":
        rate = log.meta.get("controller_rate_hz", 1000.0)
        periods = max(1, round(float(rate) / float(log.sample_rate)))
    else:
        hold = "zero-order"
    # the logged angles, not the smoothed ones: the lengths enter the equations
    # as A (L_b - L_a), linearly, so their noise adds to the residual without
    # bias, where a smoothing window lags a fast stroke (measured: a bias of
    # 1e-5 m^3 per interval on a noise-free log, a fifth of A dL)
    length = np.asarray(jax.vmap(lambda x: ram_lengths(machine, x))(jnp.asarray(log.q_measured)))
    command = np.stack([np.asarray(record.extra[c], np.float64) for c in COMMAND_COLUMNS], axis=1)
    return DriveData(t=t, p_head=np.asarray(record.pressure_head, np.float64), p_rod=np.asarray(record.pressure_rod, np.float64),
                     command=np.clip(command, -1.0, 1.0), length=length, hold=hold, periods=int(periods), source=where)


# ----------------------------------------------------------------------------- parameters


def drive_parameter_values(machine: Machine, delay: float = 0.0) -> np.ndarray:
    """``(11,)`` the :data:`DRIVE_PARAMETERS` of ``machine.hydraulics`` (and ``delay``, s)."""
    h = machine.hydraulics
    return np.concatenate([[float(h.bulk_modulus)], np.asarray(h.valve_rated_flow, np.float64).reshape(3),
                           np.asarray(h.leakage, np.float64).reshape(3), np.asarray(h.spool_time_constant, np.float64).reshape(3),
                           [float(delay)]])


def _to_z(p):
    p = jnp.asarray(p)
    return jnp.where(_LOG, jnp.log(jnp.where(_LOG, p, 1.0)), p / _SCALE)


def _to_p(z):
    return jnp.where(_LOG, jnp.exp(jnp.where(_LOG, z, 0.0)), z * _SCALE)


def machine_with_drive(machine: Machine, p) -> Machine:
    """``machine`` with the drive constants of ``p`` (:data:`DRIVE_PARAMETERS`; the delay is not a machine's)."""
    h = dataclasses.replace(machine.hydraulics, bulk_modulus=p[0], valve_rated_flow=p[1:4], leakage=p[4:7],
                            spool_time_constant=p[7:10])
    return dataclasses.replace(machine, hydraulics=h)


# ----------------------------------------------------------------------------- the equations


def _hold_grid(d: DriveData):
    """The control periods of a log: their commands ``(H, 3)``, the pressures
    at their midpoints ``(H, 3)`` (linear between samples) and the period
    ``h``, s (``H = (N - 1) periods``)."""
    n, k = d.t.shape[0], d.periods
    frac = (np.arange(k) + 0.5) / k  # midpoints within a sample period
    lo = np.repeat(np.arange(n - 1), k)
    w = np.tile(frac, n - 1)[:, None]
    mid = lambda x: x[lo] * (1 - w) + x[lo + 1] * w
    if d.hold == "linear-held":  # a staircase starting at each row's value, on the line to the next row
        step = np.tile(np.arange(k) / k, n - 1)[:, None]
        cmd = d.command[lo] * (1 - step) + d.command[lo + 1] * step
    else:
        cmd = d.command[lo]
    return cmd, mid(d.p_head), mid(d.p_rod), d.dt / k


def _interval_pieces(d: DriveData, machine: Machine, interval: int, exclude_relief: bool):
    """The known sides of each interval's two equations per ram and which
    intervals are used. Returns a dict of NumPy arrays (M intervals)."""
    p = ram_parameters(machine)
    a_h, a_r = np.asarray(p.area_head, np.float64), np.asarray(p.area_rod, np.float64)
    v_h = np.asarray(p.dead_volume_head) + a_h * (d.length - np.asarray(p.length_min))
    v_r = np.asarray(p.dead_volume_rod) + a_r * (np.asarray(p.length_max) - d.length)
    n = d.t.shape[0]
    starts = np.arange(0, n - interval, interval)
    ends = starts + interval
    # per sample period: int V dp (trapezoid in V), int (p_h - p_r) dt (trapezoid)
    vdp_h = 0.5 * (v_h[1:] + v_h[:-1]) * np.diff(d.p_head, axis=0)
    vdp_r = 0.5 * (v_r[1:] + v_r[:-1]) * np.diff(d.p_rod, axis=0)
    dp = d.p_head - d.p_rod
    leak = 0.5 * (dp[1:] + dp[:-1]) * d.dt
    cs = lambda x: np.concatenate([np.zeros((1, 3)), np.cumsum(x, axis=0)])
    span = lambda x: cs(x)[ends] - cs(x)[starts]
    settled = d.t[starts] - d.t[0] >= SPOOL_SETTLE_S
    use = np.broadcast_to(settled[:, None], (starts.size, 3)).copy()  # per interval and ram
    if exclude_relief:  # a ram's relief is in its own two equations only
        relief = np.asarray(p.relief_pressure, np.float64)
        over = (d.p_head > relief) | (d.p_rod > relief)
        over_c = np.concatenate([np.zeros((1, 3)), np.cumsum(over, axis=0)])
        use &= (over_c[ends + 1] - over_c[starts]) == 0
    return dict(starts=starts, ends=ends, keep=use.any(axis=1), mask=np.concatenate([use, use], axis=1).astype(np.float64),
                vdp_h=span(vdp_h), vdp_r=span(vdp_r), leak=span(leak), dl=d.length[ends] - d.length[starts], a_h=a_h, a_r=a_r)


def _spool_path(cmd, u0, tau, delay, h):
    """The spool's exact lag over the control periods: the position at each
    period's start ``(H, 3)``, the commands the valve sees before and after
    the delayed switch within each period ``(H, 3)`` each, and the switch's
    time into the period, s (see :func:`spool_midpoints`)."""
    H = cmd.shape[0]
    shift = jnp.floor(delay / h)
    phase = delay - shift * h  # in [0, h): when in each period the delayed command switches
    idx = jnp.arange(H) - shift.astype(jnp.int32)
    new = cmd[jnp.clip(idx, 0, H - 1)]
    old = cmd[jnp.clip(idx - 1, 0, H - 1)]
    c_end = _spool_within(jnp.zeros_like(cmd), old, new, phase, h, tau)  # the commands' part of u_(j+1)
    a = jnp.exp(-h / tau)

    def step(u, c):  # u_(j+1) = a u_j + c_end_j
        return a * u + c, u

    _, u_start = jax.lax.scan(step, u0, c_end)
    return u_start, old, new, phase


def _spool_within(u_start, old, new, phase, s, tau):
    """The spool ``s`` s into a period (``0 <= s <= h``) from ``u_start``: the
    command ``old`` until ``phase``, ``new`` after it, the lag solved exactly
    on each piece."""
    e = lambda x: jnp.exp(-x / tau)
    a = jnp.minimum(phase, s)  # time under the old command
    b = s - a
    return u_start * e(s) + old * (1 - e(a)) * e(b) + new * (1 - e(b))


def spool_midpoints(cmd, u0, tau, delay, h):
    """Spool positions at the midpoints of the control periods, ``(H, 3)``.

    ``cmd`` ``(H, 3)``: each period's command as logged; the valve sees it
    ``delay`` s later (``delay`` may be negative), so within each period the
    command switches once, at ``t_j + (delay mod h)``. The lag ``du/dt = (c -
    u) / tau`` is solved exactly on each piece, so ``u_(j+1) = a u_j + b_j``
    with ``a = exp(-h / tau)``: a linear recurrence (a scan)."""
    u_start, old, new, phase = _spool_path(cmd, u0, tau, delay, h)
    return _spool_within(u_start, old, new, phase, 0.5 * h, tau)


def _valve_integrals(machine: Machine, p, cmd, ph, pr, h, delay, starts, ends, periods):
    """``int (Q - Q_relief + Q_makeup) dt`` of each chamber over each interval,
    ``(M, 3)`` each, m^3, by the midpoint rule over the control periods."""
    m = machine_with_drive(machine, p)
    rp = ram_parameters(m)
    u = spool_midpoints(cmd, cmd[0], rp.spool_time_constant, delay, h)
    share = supply_share(m, DriveState(ph, pr, u))
    q_h, q_r = valve_flows(u, ph, pr, rp, None if share is None else share[..., None])
    net_h = (q_h - relief_flow(ph, rp) + makeup_flow(ph, rp)) * h
    net_r = (q_r - relief_flow(pr, rp) + makeup_flow(pr, rp)) * h
    cs = lambda x: jnp.concatenate([jnp.zeros((1, 3), x.dtype), jnp.cumsum(x, axis=0)])
    ch, cr = cs(net_h), cs(net_r)
    a, b = starts * periods, ends * periods
    return ch[b] - ch[a], cr[b] - cr[a]


def drive_residuals(machine: Machine, p, arrays) -> jax.Array:
    """``(M, 6)`` residuals of the interval equations (head of boom, arm,
    bucket, then rod of boom, arm, bucket per row), m^3, at the drive
    parameters ``p`` ``(11,)``, for one log's used intervals (``arrays`` from
    :func:`_log_arrays`); an equation left out (a relief open) is 0."""
    ih, ir = _valve_integrals(machine, p, arrays["cmd"], arrays["ph"], arrays["pr"], arrays["h"], p[10],
                              arrays["starts"], arrays["ends"], arrays["periods"])
    inv_beta = 1.0 / p[0]
    leak = p[4:7] * arrays["leak"]
    r_h = inv_beta * arrays["vdp_h"] - (ih - arrays["a_h"] * arrays["dl"] - leak)
    r_r = inv_beta * arrays["vdp_r"] - (ir + arrays["a_r"] * arrays["dl"] + leak)
    return (jnp.concatenate([r_h, r_r], axis=1) * arrays["mask"])[arrays["keep"]]


def drive_equation_sides(fit: "DriveFit", d: DriveData, machine: Machine):
    """The two sides of the fitted interval equations of one log (the used intervals).

    Returns ``(t, measured, predicted)``: ``(M,)`` each interval's middle, s;
    ``(M, 3, 2)`` ``1/beta int V dp`` (m^3) of each ram's head and rod chamber,
    and the net flow volume into it that the fitted drive gives
    (valve, relief, make-up, piston and leakage; m^3); NaN for a ram's
    equations left out (its relief open)."""
    interval = max(1, round(fit.interval_s / d.dt))
    a = _log_arrays(d, machine, interval, fit.exclude_relief)
    p = jnp.asarray(fit.estimate)
    r = np.asarray(drive_residuals(machine, p, a))
    keep = a["keep"]
    used = a["mask"][keep] > 0
    measured = np.where(used, np.concatenate([a["vdp_h"][keep], a["vdp_r"][keep]], axis=1) / float(fit.estimate[0]), np.nan)
    predicted = measured - r
    t = 0.5 * (d.t[a["starts"][keep]] + d.t[a["ends"][keep]])
    return t, measured.reshape(-1, 2, 3).transpose(0, 2, 1), predicted.reshape(-1, 2, 3).transpose(0, 2, 1)


def _log_arrays(d: DriveData, machine: Machine, interval: int, exclude_relief: bool) -> dict[str, Any]:
    cmd, ph, pr, h = _hold_grid(d)
    pieces = _interval_pieces(d, machine, interval, exclude_relief)
    keep = np.flatnonzero(pieces.pop("keep"))
    return dict(cmd=cmd, ph=ph, pr=pr, h=h, periods=d.periods, keep=keep, **pieces)


# ----------------------------------------------------------------------------- simulated pressures


#: Window of the simulated-pressure check, s: each window starts from the logged pressures.
PRESSURE_WINDOW_S = 0.1
#: RK4 steps per control period of the simulated-pressure check.
PRESSURE_SUBSTEPS = 4


@functools.partial(jax.jit, static_argnames=("window", "periods", "substeps"))
def _simulate(machine, p, cmd, p_head, p_rod, length, h, *, window, periods, substeps):
    """The chambers' pressures simulated over the control periods, reset to
    the logged ones every ``window`` samples; returns the pressures at the
    periods' ends ``(H, 3)`` each."""
    m = machine_with_drive(machine, p)
    rp = ram_parameters(m)
    tau = rp.spool_time_constant
    u_start, old, new, phase = _spool_path(cmd, cmd[0], tau, p[10], h)
    H = cmd.shape[0]
    j = jnp.arange(H)
    reset = (j % (window * periods)) == 0
    lo, frac = j // periods, ((j % periods) / periods)[:, None]
    at = lambda x: x[lo] * (1 - frac) + x[jnp.minimum(lo + 1, x.shape[0] - 1)] * frac  # a row signal at the periods' starts
    frac1 = (((j + 1) % periods) / periods)[:, None]
    lo1 = (j + 1) // periods
    at_end = lambda x: x[jnp.minimum(lo1, x.shape[0] - 1)] * (1 - frac1) + x[jnp.minimum(lo1 + 1, x.shape[0] - 1)] * frac1
    dt = h / substeps

    def period(state, xs):
        ph, pr = state
        restart, ph0, pr0, l0, l1, us, o, nw, ph_ = xs
        ph, pr = jnp.where(restart, ph0, ph), jnp.where(restart, pr0, pr)
        rate = (l1 - l0) / h  # the ram's rate, held over the period (the logged lengths at its ends)

        def f(t, y):
            u = _spool_within(us, o, nw, ph_, t, tau)
            share = supply_share(m, DriveState(y[0], y[1], u))
            return jnp.stack(pressure_rates(l0 + rate * t, rate, y[0], y[1], u, rp, share))

        def rk4(y, i):
            t = i * dt
            k1 = f(t, y)
            k2 = f(t + dt / 2, y + dt / 2 * k1)
            k3 = f(t + dt / 2, y + dt / 2 * k2)
            k4 = f(t + dt, y + dt * k3)
            return y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

        y, _ = jax.lax.scan(rk4, jnp.stack([ph, pr]), jnp.arange(substeps))
        return (y[0], y[1]), y

    xs = (reset, at(p_head), at(p_rod), at(length), at_end(length), u_start, old, new, jnp.broadcast_to(phase, cmd.shape))
    _, ys = jax.lax.scan(period, (p_head[0], p_rod[0]), xs)
    return ys[:, 0], ys[:, 1]


def simulated_pressures(machine: Machine, p, d: DriveData, window_s: float = PRESSURE_WINDOW_S,
                        substeps: int = PRESSURE_SUBSTEPS) -> tuple[np.ndarray, np.ndarray]:
    """The chamber pressures the drive ``p`` (:data:`DRIVE_PARAMETERS`)
    simulates for one log, open loop in windows: a check of a fit on the
    pressures themselves, not a fit.

    Each window of ``window_s`` starts from the logged pressures and the exact
    spool of the logged (delayed) commands; the chamber equations
    (:func:`exdyn_jax.hydraulic_drive.pressure_rates`, flow sharing as the
    machine has it) are integrated by RK4, ``substeps`` steps per control
    period, with the ram lengths linear between the logged ones.

    Returns:
        ``(p_head, p_rod)``, ``(N, 3)`` each, Pa: row 0 the logged, each later
        row simulated from its window's start.
    """
    cmd, _, _, h = _hold_grid(d)
    window = max(1, round(window_s / d.dt))
    ph, pr = _simulate(machine, jnp.asarray(p, jnp.float64), jnp.asarray(cmd), jnp.asarray(d.p_head), jnp.asarray(d.p_rod),
                       jnp.asarray(d.length), h, window=window, periods=d.periods, substeps=int(substeps))
    rows = np.arange(d.periods - 1, cmd.shape[0], d.periods)  # the periods ending on a row
    out_h = np.concatenate([d.p_head[:1], np.asarray(ph)[rows]])
    out_r = np.concatenate([d.p_rod[:1], np.asarray(pr)[rows]])
    return out_h, out_r


def pressure_errors(machine: Machine, p, data: Sequence[DriveData], window_s: float = PRESSURE_WINDOW_S) -> np.ndarray:
    """``(3, 2)`` RMS of the simulated minus the logged pressures (:func:`simulated_pressures`)
    of each ram's head and rod chamber over all logs, Pa (the first
    :data:`SPOOL_SETTLE_S` of each log left out; NaN if nothing is left)."""
    sq, n = np.zeros((3, 2)), 0
    for d in data:
        ph, pr = simulated_pressures(machine, p, d, window_s)
        use = d.t - d.t[0] >= SPOOL_SETTLE_S
        sq += np.stack([np.sum((ph - d.p_head)[use] ** 2, axis=0), np.sum((pr - d.p_rod)[use] ** 2, axis=0)], axis=1)
        n += int(use.sum())
    return np.sqrt(sq / n) if n else np.full((3, 2), np.nan)


# ----------------------------------------------------------------------------- the fit


@dataclasses.dataclass
class DriveFit:
    """What :func:`fit_drive` found (NumPy arrays, SI units; order :data:`DRIVE_PARAMETERS`).

    Attributes:
        names, units: ``(11,)`` the parameters and their units.
        estimate, std_error: ``(11,)`` the fitted values and their standard
            errors (``inf`` where undetermined, ``0`` for held parameters).
        prior: ``(11,)`` the start (the prior machine's values, delay 0).
        fitted: ``(11,)`` bool, the parameters fitted (the others held at the prior).
        correlation: ``(11, 11)`` of the fitted parameters (NaN elsewhere).
        undetermined: statements of what these data cannot determine.
        singular_values: of the column-scaled, weighted Jacobian.
        residual_rms: ``(3, 2)`` m^3, RMS of each ram's head and rod equation at the fit.
        intervals: intervals used, per log; of: intervals in all;
            equations: equations used, per log (six per interval, less
            those of a ram with its relief open).
        machine: the prior machine with the fitted drive (a negative
            leakage estimate taken as 0, as a machine's leakage must be).
        converged, steps: the final Levenberg-Marquardt fit's.
        interval_s: the integral form's interval, s.
        weights: ``(6,)`` the final weights of the head (boom, arm, bucket)
            and rod equations, 1/m^3.
        exclude_relief: a ram's equations with its relief open were left out.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    estimate: np.ndarray
    std_error: np.ndarray
    prior: np.ndarray
    fitted: np.ndarray
    correlation: np.ndarray
    undetermined: tuple[str, ...]
    singular_values: np.ndarray
    residual_rms: np.ndarray
    intervals: list[int]
    of: list[int]
    equations: list[int]
    machine: Machine
    converged: bool
    steps: int
    interval_s: float
    weights: np.ndarray
    exclude_relief: bool = True

    def as_dict(self, truth: np.ndarray | None = None) -> dict[str, Any]:
        """The report's ``hydraulic`` section; ``truth`` ``(11,)`` adds true values and errors in standard errors."""
        f = report_number
        params = parameter_entries(self, truth)
        return {
            "method": "equation error of the integral form of the chamber pressure equations (identification.drive)",
            "interval_s": self.interval_s,
            "parameters": params,
            "correlation": [[f(x) for x in row] for row in self.correlation],
            "identifiability": {"undetermined": list(self.undetermined), "singular_values": [f(x) for x in self.singular_values]},
            "residual_rms_m3": {n: {"head": f(self.residual_rms[j, 0]), "rod": f(self.residual_rms[j, 1])}
                                for j, n in enumerate(RAM_NAMES)},
            "intervals_used": list(self.intervals),
            "equations_used": list(self.equations),
            "intervals": list(self.of),
            "converged": bool(self.converged),
            "steps": int(self.steps),
        }


def report_number(x):
    """A float for a report, or ``None`` for a missing or non-finite value."""
    return None if x is None or not np.isfinite(x) else float(x)


def parameter_entries(fit, truth: np.ndarray | None = None) -> list[dict[str, Any]]:
    """The report's per-parameter entries of a drive fit (``names``, ``units``,
    ``estimate``, ``std_error``, ``fitted`` and ``prior``, order
    :data:`DRIVE_PARAMETERS`); ``truth`` ``(11,)`` adds true values and errors
    in standard errors."""
    f = report_number
    params = []
    for i, (n, u) in enumerate(zip(fit.names, fit.units)):
        e, s = fit.estimate[i], fit.std_error[i]
        entry = {"name": n, "unit": u, "fitted": bool(fit.fitted[i]), "estimate": f(e), "std_error": f(s),
                 "relative_std_error": f(s / abs(e)) if e and np.isfinite(s) and fit.fitted[i] else None,
                 "prior": f(fit.prior[i])}
        if truth is not None:
            entry["true"] = f(truth[i])
            entry["error"] = f(e - truth[i])
            entry["error_in_std_errors"] = f((e - truth[i]) / s) if np.isfinite(s) and s > 0 else None
        params.append(entry)
    return params


@functools.partial(jax.jit, static_argnames=("held",))
def _solve(machine, z0, lower, upper, arrays, weights, *, held):
    """One weighted fit from ``z0``: the Levenberg-Marquardt result, and each
    log's weighted residuals ``(M, 6)`` and their Jacobian ``(M, 6, 11)`` at it
    (one compiled program for the fit and its statistics)."""
    def per_log(z, a):
        return drive_residuals(machine, _to_p(z), a) * weights

    def residual(z, _):
        return jnp.concatenate([per_log(z, a).reshape(-1) for a in arrays])

    sol = least_squares(residual, z0, None, LMOptions(max_steps=100, rtol=1e-10, atol=1e-12, max_step=1.0),
                        held=jnp.asarray(held), lower=lower, upper=upper)
    return sol, [(per_log(sol.x, a), jax.jacfwd(per_log)(sol.x, a)) for a in arrays]


def _rms(machine, z, arrays) -> np.ndarray:
    """``(6,)`` RMS of each equation over the intervals where it is used, m^3."""
    r = np.concatenate([np.asarray(drive_residuals(machine, _to_p(jnp.asarray(z)), a)) for a in arrays])
    n = np.concatenate([np.asarray(a["mask"])[np.asarray(a["keep"])] for a in arrays]).sum(axis=0)
    return np.sqrt(np.sum(r**2, axis=0) / np.maximum(n, 1))


def fit_drive(
    data: Sequence[DriveData],
    machine: Machine,
    *,
    interval_s: float = DEFAULT_INTERVAL_S,
    fit_delay: bool = True,
    exclude_relief: bool = True,
    rtol: float = 1e-7,
    block: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> DriveFit:
    """Fit the drive's constants to logs (see the module docstring).

    Args:
        data: per log, :func:`drive_data`'s signals.
        machine: the prior machine: the start, and every constant not fitted
            (``machine.hydraulics.flow_sharing`` and ``pump_flow`` included).
        interval_s: the integral form's interval, s (rounded to whole samples).
        fit_delay: fit the command delay (else held at 0).
        exclude_relief: leave out a ram's equations over the intervals with
            one of its logged pressures above the relief setting.
        rtol: relative singular-value threshold of the undetermined directions.
        block: intervals per block of the serial covariance (default the links').
        progress: called with a line of text at each stage.

    Raises:
        DriveError: no usable intervals, or a bad option.
    """
    from identification.least_squares import block_scores_outer, serial_blocks

    say = progress or (lambda _m: None)
    if machine.hydraulics is None:
        raise DriveError("machine: the prior machine has no [hydraulics] table to start the drive fit from")
    if not data:
        raise DriveError("logs: no logs given to the drive fit")
    if not (math.isfinite(interval_s) and interval_s > 0):
        raise DriveError(f"interval_s: must be a positive number of seconds, got {interval_s!r}")
    arrays, counts, of, equations = [], [], [], []
    for d in data:
        interval = max(1, round(interval_s / d.dt))
        a = _log_arrays(d, machine, interval, exclude_relief)
        if not a["keep"].size:
            raise DriveError(f"{d.source}: no usable interval of {interval_s:g} s (the log lasts {d.t[-1] - d.t[0]:g} s, its "
                             f"first {SPOOL_SETTLE_S:g} s are left out, and a ram with its relief open leaves out its "
                             "equations): give a longer log or a shorter --drive-interval")
        counts.append(int(a["keep"].size))
        equations.append(int(np.asarray(a["mask"])[a["keep"]].sum()))
        of.append(int(a["starts"].size))
        arrays.append(jax.tree_util.tree_map(lambda x: jnp.asarray(x) if isinstance(x, np.ndarray) else x, a))
    if sum(equations) < 2 * _N:
        raise DriveError(f"logs: {sum(equations)} usable equations over intervals of {interval_s:g} s for {_N} drive "
                         "parameters: give longer logs")
    say(f"drive: {sum(equations)} equations over {sum(counts)} of {sum(of)} intervals of {interval_s:g} s"
        + (" (the spool's settling and each ram's relief openings left out)" if exclude_relief else " (the spool's settling left out)"))
    p0 = drive_parameter_values(machine)
    z0 = np.asarray(_to_z(p0))
    held = tuple(bool(x) for x in np.r_[np.zeros(_N - 1, bool), [not fit_delay]])
    lower = np.full(_N, -np.inf)
    upper = np.full(_N, np.inf)
    lower[-1], upper[-1] = -MAX_DELAY_S / DELAY_SCALE, MAX_DELAY_S / DELAY_SCALE
    arrays_t = tuple(arrays)
    # the weights: one over each chamber equation's RMS, first at the prior, then at the first fit
    z = jnp.asarray(z0)
    sol = None
    for stage in ("at the prior", "at the first fit"):
        rms = _rms(machine, z, arrays_t)
        w = 1.0 / np.maximum(rms, 1e-12 * np.nanmax(rms))
        say(f"drive: Levenberg-Marquardt, equations weighted by their RMS {stage}")
        sol, pieces = _solve(machine, jnp.asarray(z0 if sol is None else sol.x), jnp.asarray(lower), jnp.asarray(upper),
                             arrays_t, jnp.asarray(w), held=held)
        z = sol.x
    weights = w
    # Gauss-Newton statistics at the fit, with the batch-means sandwich over consecutive intervals
    free = np.flatnonzero(~np.asarray(held))
    r = np.concatenate([np.asarray(res) for res, _ in pieces])  # (M, 6)
    J = np.concatenate([np.asarray(jac) for _, jac in pieces])[:, :, free]  # (M, 6, k)
    M = r.shape[0]
    Jf = J.reshape(M * 6, -1)
    norms = np.linalg.norm(Jf, axis=0)
    safe = np.where(norms > 0, norms, 1.0)
    U, s, Vt = np.linalg.svd(Jf / safe, full_matrices=False)
    ok = s > rtol * s[0]
    zero_cols = norms == 0
    V = Vt[ok].T
    bread = (V / s[ok] ** 2) @ V.T / np.outer(safe, safe)
    g = np.einsum("mjk,mj->mk", J, r)
    rows = []
    offset = 0
    for a in arrays:
        keep = np.asarray(a["keep"])
        rows.append(np.stack([np.asarray(a["starts"])[keep], np.asarray(a["ends"])[keep]], axis=1) + offset)
        offset += int(np.asarray(a["ends"])[-1]) + 10
    rows = np.concatenate(rows)
    S = block_scores_outer(g, serial_blocks(rows, np.ones(M, bool), block))
    n_eq = sum(equations)
    dof = max(n_eq - int(ok.sum()), 1)
    cov_z = bread @ S @ bread * (n_eq / dof)
    null = Vt[~ok]
    lost = (np.sum(null**2, axis=0) > _LOADING_TOL) | zero_cols
    p_hat = np.asarray(_to_p(z))
    dp_dz = np.where(_LOG, p_hat, _SCALE)[free]
    se_free = np.where(lost, np.inf, np.sqrt(np.maximum(np.diag(cov_z), 0.0)) * np.abs(dp_dz))
    std = np.zeros(_N)
    std[free] = se_free
    corr = np.full((_N, _N), np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.sqrt(np.diag(cov_z))
        c = cov_z / np.outer(d, d)
    c[lost, :] = np.nan
    c[:, lost] = np.nan
    corr[np.ix_(free, free)] = c
    estimate = p_hat.copy()
    statements = _statements(free, lost, zero_cols, null, s[~ok], estimate, std, data)
    rms = _rms(machine, z, arrays_t).reshape(2, 3).T
    fitted_mask = ~np.asarray(held)
    return DriveFit(names=DRIVE_PARAMETERS, units=DRIVE_UNITS, estimate=estimate, std_error=std, prior=p0, fitted=fitted_mask,
                    correlation=corr, undetermined=tuple(statements), singular_values=s, residual_rms=rms, intervals=counts, of=of,
                    equations=equations,
                    machine=_fitted_machine(machine, estimate),
                    converged=bool(sol.converged), steps=int(sol.steps), interval_s=float(interval_s), weights=weights,
                    exclude_relief=bool(exclude_relief))


def _fitted_machine(machine: Machine, estimate) -> Machine:
    """The prior machine with the fitted drive, a negative leakage (a true zero
    within its error bars) taken as zero: a machine's leakage is non-negative."""
    p = np.asarray(estimate, np.float64).copy()
    p[4:7] = np.maximum(p[4:7], 0.0)
    return jax.tree_util.tree_map(np.asarray, machine_with_drive(machine, jnp.asarray(p)))


def _statements(free, lost, zero_cols, null, null_sv, estimate, std, data) -> list[str]:
    """Plain statements of what the data leave undetermined, and of leakages and
    delays that the data cannot tell from zero."""
    out = []
    names = np.asarray(DRIVE_PARAMETERS)[free]
    for j in np.flatnonzero(zero_cols):
        name = names[j]
        why = ""
        for i, ram in enumerate(RAM_NAMES):
            if name.endswith(f"[{ram}]") and not any(np.any(np.abs(d.command[:, i]) > 0) for d in data):
                why = f": the {ram} valve's command is zero throughout (its valve never opened)"
        out.append(f"these data do not determine {name}{why}")
    for i, ram in enumerate(RAM_NAMES):
        name = f"valve_rated_flow[{ram}]"
        j = np.flatnonzero(names == name)
        if j.size and not zero_cols[j[0]] and not any(np.any(np.abs(d.command[:, i]) > 0) for d in data):
            out.append(f"{name}: the {ram} valve's command is zero throughout; the rated flow acts only through the "
                       f"gains it sets of the {ram} ram's relief and make-up valves")
    for v, sv in zip(null, null_sv):
        big = np.flatnonzero(v**2 > 0.01)
        if big.size and not all(zero_cols[big]):
            parts = " ".join(f"{v[k]:+.2f}*{names[k]}" for k in big)
            out.append(f"these data do not determine the combination {parts} (scaled singular value {sv:.3g})")
    for i, name in enumerate(DRIVE_PARAMETERS):
        if (name.startswith("leakage") or name == "command_delay") and i in free and np.isfinite(std[i]) and std[i] > 0 \
                and abs(estimate[i]) < 2 * std[i]:
            out.append(f"{name} = {estimate[i]:.3g} +- {std[i]:.2g}: not distinguishable from zero by these data")
    return out
