"""Recorded digs made ready for identification: load, check, convert, smooth, cut.

A log in the recorded-dig format (``docs/recorded-dig-format.md``: a CSV with a
JSON sidecar) is read by :func:`exdyn_jax.records.read_record`, which already
rejects missing or duplicate columns, incomplete column groups, values that are
not finite numbers, times that do not increase strictly and a sidecar that is
malformed or disagrees with the time column. :func:`load_logs` adds the checks
an identification needs before it trusts a log (``docs/identification-data.md``):

* gaps: a time step longer than ``gap_factor`` times the median step;
* units: angles that look like degrees, chamber pressures that look like bar
  or MPa, ram lengths that look like mm (the message names the column and the
  factor that converts to SI);
* joint limits: samples outside the machine's joint range by more than
  ``limit_tolerance``;
* ram strokes that the linkage cannot reach, when the angles come from them.

Every error is a :class:`LogError` that names the file, and for a value also
the row (the header is row 1, as in a spreadsheet) and the column.

Then it converts the log into a :class:`DigLog` (NumPy arrays, ``N`` samples on
a uniform time grid):

* joint angles: the angle columns, or (``angle_source="strokes"``) the ram
  lengths inverted through the ram kinematics
  (:func:`joint_angles_from_ram_lengths`, Newton's method in JAX);
* ram forces: the force columns, else the head/rod pressures through the bore
  and annulus areas (:func:`exdyn_jax.records.pressures_to_forces`);
* a uniform sample grid (:func:`resample`);
* smoothed angles and their first two derivatives (:class:`Smoothing`:
  Savitzky-Golay or a cubic smoothing spline, recorded for the report);
* the bucket edge, the ``engaged`` mask (edge below the ground line) and the
  cut length ``sum(dx)`` integrated as the simulator's soil state.

:func:`split_windows` cuts one or many logs into equal windows for multiple
shooting. Everything here is NumPy/SciPy except the kinematics, which reuse the
simulator's JAX code (so a float64 session gives float64 conversions).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import make_interp_spline, make_smoothing_spline
from scipy.signal import savgol_filter

from exdyn_jax.pytree import pytree_dataclass
from exdyn_jax.kinematics import tip_position, tip_velocity
from exdyn_jax.machine import Machine, MachineError, load_machine
from exdyn_jax.messages import shown
from exdyn_jax.rams import ram_lengths
from exdyn_jax.records import (
    COLS_L,
    COLS_PH,
    COLS_PR,
    COLS_Q,
    DigRecord,
    RecordError,
    pressure_force_scale,
    pressures_to_forces,
    read_record,
)
from exdyn_jax.soil import SoilContact, cut_length_rate
from identification.sample_chunks import in_chunks

__all__ = [
    "ANGLE_SOURCES",
    "MPA_BELOW_PA",
    "PA_LOG_MIN",
    "SMOOTHING_METHODS",
    "DigLog",
    "LogError",
    "Smoothing",
    "Windows",
    "check_record",
    "edge_kinematics",
    "edge_signals",
    "joint_angles_from_ram_lengths",
    "load_log",
    "load_logs",
    "log_from_record",
    "resample",
    "smooth_and_differentiate",
    "select_windows",
    "split_windows",
]

CUT_LENGTH_COLUMN = "cut_length"  # optional column: the soil state sum(dx), m (exdyn dig's run log has it)
ANGLE_SOURCES = ("angles", "strokes")
SMOOTHING_METHODS = ("savgol", "spline")
#: A log whose largest chamber pressure (any column) is below this is not in Pa.
PA_LOG_MIN = 1e5
#: A largest value below this suggests MPa (1e2-1e3 suggests bar), for the log or
#: for a single column among columns in Pa.
MPA_BELOW_PA = 100.0
#: One psi in Pa.
PSI_PA = 6894.757
#: Relative tolerance of "already on a uniform grid" (of the sample period).
_UNIFORM_RTOL = 1e-6


class LogError(RecordError):
    """A log is unfit for identification; the message names the file, and for a
    value the row (header = row 1) and the column. A :class:`ValueError` (via
    :class:`exdyn_jax.records.RecordError`, which read errors also are)."""


# ----------------------------------------------------------------------------- smoothing


@dataclasses.dataclass(frozen=True)
class Smoothing:
    """How joint rates and accelerations are obtained from sampled angles.

    Attributes:
        method: ``"savgol"`` (Savitzky-Golay: a least-squares polynomial over a
            sliding window, differentiated; ``scipy.signal.savgol_filter``) or
            ``"spline"`` (a cubic smoothing spline,
            ``scipy.interpolate.make_smoothing_spline``, differentiated).
        window: Savitzky-Golay window, s; the filter uses the odd number of
            samples nearest to ``window * rate + 1``, and more than ``order``.
        order: Savitzky-Golay polynomial order (>= 2, since ``qdd`` is wanted).
        lam: spline penalty on ``int f''^2 dt`` against the sum of squared
            residuals (scipy's ``lam``, s^3). Give ``lam`` or ``cutoff_hz``.
        cutoff_hz: spline cutoff, Hz: for samples at rate ``r`` the spline acts as
            the low-pass ``1 / (1 + (f / f_c)^4)`` with ``lam = r / (2 pi f_c)^4``,
            i.e. it halves a sinusoid at ``f_c``. Default 5 Hz when neither is given.
        window_samples: filled in by :meth:`resolve`: the Savitzky-Golay window
            in samples.
        rate: filled in by :meth:`resolve`: the sample rate, Hz, it was resolved
            for (``None`` for a choice not yet applied).

    A choice is given rate-independently (window in s, cutoff in Hz);
    :meth:`resolve` turns it into the numbers the filter uses at one rate, and
    the log keeps the resolved one (:meth:`to_dict` for the report).
    """

    method: str = "savgol"
    window: float = 0.1
    order: int = 3
    lam: float | None = None
    cutoff_hz: float | None = None
    window_samples: int | None = None
    rate: float | None = None

    def __post_init__(self):
        if self.method not in SMOOTHING_METHODS:
            raise ValueError(f"Smoothing.method must be one of {SMOOTHING_METHODS}, got {self.method!r}")
        if self.method == "savgol":
            if isinstance(self.order, bool) or not isinstance(self.order, (int, np.integer)) or self.order < 2:
                raise ValueError(f"Smoothing.order must be an integer >= 2 (qdd needs a quadratic), got {self.order!r}")
            if not (math.isfinite(self.window) and self.window > 0):
                raise ValueError(f"Smoothing.window must be a positive time in s, got {self.window!r}")
        else:
            for name in ("lam", "cutoff_hz"):
                v = getattr(self, name)
                if v is not None and not (math.isfinite(v) and v > 0):
                    raise ValueError(f"Smoothing.{name} must be positive, got {v!r}")
            if self.lam is not None and self.cutoff_hz is not None and self.rate is None:
                raise ValueError("Smoothing: give lam or cutoff_hz, not both")

    def resolve(self, rate: float) -> Smoothing:
        """The filter's numbers at sample rate ``rate`` (Hz).

        Savitzky-Golay: ``window_samples`` (``window`` stays the span asked
        for). Spline: ``lam`` and ``cutoff_hz``, one from the other. A choice
        resolved before (``self.rate`` set) is re-resolved from its
        rate-independent part (window in s, cutoff in Hz), so a resampled log
        keeps the same frequency response.
        """
        rate = float(rate)
        if self.method == "savgol":
            # a window of w seconds spans w * rate sample periods: the nearest odd
            # number of samples to w * rate + 1, and more samples than the order
            n = 2 * int(round(self.window * rate / 2.0)) + 1
            n = max(n, self.order + 1 if self.order % 2 == 0 else self.order + 2)
            return dataclasses.replace(self, window_samples=n, rate=rate)
        if self.rate is not None or self.lam is None:  # from the cutoff (re-resolving: always)
            cutoff = 5.0 if self.cutoff_hz is None else float(self.cutoff_hz)
            lam = rate / (2.0 * math.pi * cutoff) ** 4
        else:  # lam given: report the cutoff it amounts to at this rate
            lam = float(self.lam)
            cutoff = (rate / lam) ** 0.25 / (2.0 * math.pi)
        return dataclasses.replace(self, lam=float(lam), cutoff_hz=float(cutoff), rate=rate)

    def to_dict(self) -> dict[str, Any]:
        """The choice as plain numbers for ``report.json`` (only the fields the
        method uses)."""
        if self.method == "savgol":
            out = {"method": "savgol", "window_s": float(self.window), "order": int(self.order)}
            if self.window_samples is not None:
                out["window_samples"] = int(self.window_samples)
        else:
            out = {"method": "spline", "lam": self.lam, "cutoff_hz": self.cutoff_hz}
        out["rate_hz"] = self.rate
        return out


def _uniform_step(t: np.ndarray) -> float | None:
    """The sample period if ``t`` is uniform to ``_UNIFORM_RTOL``, else ``None``."""
    n = t.shape[0]
    dt = (t[-1] - t[0]) / (n - 1)
    ok = np.max(np.abs(t - (t[0] + dt * np.arange(n)))) <= _UNIFORM_RTOL * dt
    return float(dt) if ok else None


def _polynomial_pad(t: np.ndarray, y: np.ndarray, n_fit: int, n_pad: int):
    """``(t, y)`` extended at both ends by ``n_pad`` samples of a cubic fitted to
    the ``n_fit`` samples at that end (least squares): a natural smoothing
    spline forces ``f'' = 0`` at its ends, and the padding moves that bias out of
    the data."""
    dt = t[1] - t[0]
    deg = min(3, n_fit - 1)
    k = np.arange(1, n_pad + 1)
    t_lo, t_hi = t[0] - dt * k[::-1], t[-1] + dt * k
    pads = []
    for tt, sl, t_end in ((t_lo, slice(0, n_fit), t[0]), (t_hi, slice(-n_fit, None), t[-1])):
        # fit in time relative to the end point: better conditioned
        coef = np.polynomial.polynomial.polyfit(t[sl] - t_end, y[sl], deg)
        pads.append(np.polynomial.polynomial.polyval(tt - t_end, coef).T)
    return np.concatenate([t_lo, t, t_hi]), np.concatenate([pads[0], y, pads[1]], axis=0)


def smooth_and_differentiate(t, q, smoothing: Smoothing = Smoothing()):
    """Smoothed angles and their first two time derivatives.

    Args:
        t: ``(N,)`` s, uniform.
        q: ``(N, k)`` (e.g. joint angles, rad).
        smoothing: the choice (resolved here at the rate of ``t``).

    Returns:
        ``(q_s, qd, qdd, resolved)``: ``(N, k)`` each (units of ``q`` per s^0,
        s^1, s^2) and the resolved :class:`Smoothing`.

    Savitzky-Golay evaluates the window polynomial and its derivatives; at the
    ends it uses the polynomial of the first/last full window (``mode="interp"``).
    The spline is fitted to the data padded at each end by ``1 / cutoff`` s of a
    cubic fitted to the last ``1 / (2 cutoff)`` s (see :func:`_polynomial_pad`), then
    differentiated analytically.
    """
    t = np.asarray(t, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    dt = _uniform_step(t)
    if dt is None:
        raise ValueError("smooth_and_differentiate: t must be uniform (resample the log first)")
    resolved = smoothing.resolve(1.0 / dt)
    n = t.shape[0]
    if resolved.method == "savgol":
        w = resolved.window_samples
        if n < w:
            raise ValueError(f"Smoothing.window: {w} samples ({resolved.window:g} s) is longer than the log ({n} samples)")
        out = [savgol_filter(q, w, resolved.order, deriv=d, delta=dt, axis=0, mode="interp") for d in (0, 1, 2)]
        return (*out, resolved)
    if n < 5:
        raise ValueError(f"Smoothing.method='spline' needs at least 5 samples, got {n}")
    n_fit = int(min(n, max(5, round(0.5 / (resolved.cutoff_hz * dt)))))
    n_pad = int(max(4, round(1.0 / (resolved.cutoff_hz * dt))))
    tp, qp = _polynomial_pad(t, q, n_fit, n_pad)
    spl = make_smoothing_spline(tp, qp, lam=resolved.lam, axis=0)
    return spl(t), spl.derivative(1)(t), spl.derivative(2)(t), resolved


# ----------------------------------------------------------------------------- ram strokes -> angles


@functools.partial(jax.jit, static_argnames=("iterations", "grid_points"))
def joint_angles_from_ram_lengths(machine: Machine, lengths, *, iterations: int = 6, grid_points: int = 65):
    """Joint angles ``[theta2, theta3, theta4]`` for pin-to-pin ram lengths.

    Inverts :func:`exdyn_jax.rams.ram_lengths` joint by joint (each ram spans one
    relative joint, and its length is monotonic in that joint over the joint
    range): a start by linear interpolation in a table of ``grid_points`` lengths
    over the joint range, then ``iterations`` Newton steps
    ``theta <- theta - (L(theta) - L) / (dL/dtheta)``, all three joints and every
    sample at once (one forward-mode derivative gives the three lever arms, since
    ``dL/dq`` is diagonal). Lengths outside the range reached within the joint
    limits start at the limit and extrapolate; lengths the linkage cannot reach at
    all give NaN or an unconverged angle. Check ``ram_lengths(machine, q)`` against the input when that
    matters (:func:`load_logs` does).

    Args:
        machine: the machine (linkage and joint limits).
        lengths: ``(..., 3)`` ram lengths boom, arm, bucket, m.

    Returns:
        ``(..., 3)`` rad. With float64 the round trip is exact to ~1e-14 rad.
    """
    lengths = jnp.asarray(lengths)
    lo, hi = jnp.asarray(machine.joints.lower, lengths.dtype), jnp.asarray(machine.joints.upper, lengths.dtype)
    grid = lo + (hi - lo) * jnp.linspace(0.0, 1.0, grid_points, dtype=lengths.dtype)[:, None]  # (G, 3)
    table = ram_lengths(machine, grid)  # (G, 3)
    starts = []
    for j in range(3):
        rising = table[-1, j] > table[0, j]  # jnp.interp wants increasing abscissae
        xp = jnp.where(rising, table[:, j], table[::-1, j])
        fp = jnp.where(rising, grid[:, j], grid[::-1, j])
        starts.append(jnp.interp(lengths[..., j], xp, fp))
    q = jnp.stack(starts, axis=-1)
    ones = jnp.ones_like(q)

    def newton(_, qq):
        L, lever = jax.jvp(lambda x: ram_lengths(machine, x), (qq,), (ones,))
        return qq - (L - lengths) / lever

    return jax.lax.fori_loop(0, iterations, newton, q)


# ----------------------------------------------------------------------------- edge and cut length


@jax.jit
def _edge_kinematics(machine: Machine, part):
    one = lambda qq, qqd: (tip_position(machine, qq), tip_velocity(machine, qq, qqd))
    return jax.vmap(one)(*part)


def edge_kinematics(machine: Machine, q, qd) -> tuple[np.ndarray, np.ndarray]:
    """Bucket-edge position ``(N, 2)`` m and velocity ``(N, 2)`` m/s at ``q``,
    ``qd`` ``(N, 3)`` rad, rad/s (float64 numpy; compiled once for every
    number of samples, :mod:`identification.sample_chunks`)."""
    q, qd = np.asarray(q), np.asarray(qd)
    tip, vel = in_chunks(_edge_kinematics, machine, (q, qd), q.shape[0])
    return np.asarray(tip, dtype=np.float64), np.asarray(vel, dtype=np.float64)


def edge_signals(machine: Machine, t, q, qd, contact: SoilContact, cut0: float = 0.0):
    """Bucket-edge position, engagement mask and cut length along a log.

    Args:
        machine: the machine.
        t: ``(N,)`` s. q, qd: ``(N, 3)`` rad, rad/s (smoothed).
        contact: ground line and contact mode for the cut length
            (:func:`exdyn_jax.soil.cut_length_rate`).
        cut0: cut length at ``t[0]``, m (0: the log starts with an empty bucket).

    Returns:
        ``(tip (N, 2) m, engaged (N,) bool, cut_length (N,) m)``: ``engaged`` is
        ``tip_z < ground_height`` (the paper's hard contact, whatever
        ``contact.mode``); ``cut_length`` integrates ``cut_length_rate`` (the
        horizontal edge speed while engaged) by the trapezoidal rule.
    """
    tip, vel = edge_kinematics(machine, q, qd)
    engaged = tip[:, 1] < float(np.asarray(contact.ground_height))
    rate = np.asarray(cut_length_rate(contact, tip[:, 1], vel[:, 0]), dtype=np.float64)
    dt = np.diff(np.asarray(t, dtype=np.float64))
    cut = float(cut0) + np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
    return tip, engaged, cut


# ----------------------------------------------------------------------------- the log


@dataclasses.dataclass(frozen=True, eq=False)
class DigLog:
    """One recorded dig, checked and converted for identification (``N`` samples).

    Attributes:
        t: ``(N,)`` s, uniform at ``sample_rate``.
        q: ``(N, 3)`` smoothed joint angles theta2..theta4, rad.
        qd: ``(N, 3)`` joint rates from the smoothing, rad/s.
        qdd: ``(N, 3)`` joint accelerations from the smoothing, rad/s^2.
        ram_force: ``(N, 3)`` ram forces boom/arm/bucket, N (positive extends), as
            logged or from the pressures; not smoothed.
        f_tip: ``(N, 2)`` soil force on the edge (x0, z0), N, or ``None`` if not logged.
        q_measured: ``(N, 3)`` the angles before smoothing (from the angle columns
            or the ram lengths), rad.
        qd_measured: ``(N, 3)`` logged joint rates, rad/s, or ``None``.
        ram_length: ``(N, 3)`` logged ram lengths, m, or ``None``.
        tip: ``(N, 2)`` bucket-edge position (x0, z0) from ``q``, m.
        engaged: ``(N,)`` bool, the edge below the ground line.
        cut_length: ``(N,)`` cut length ``sum(dx)``, m (see :func:`edge_signals`).
        ground_height: z0 of the ground line, m (the sidecar's).
        sample_rate: Hz.
        source: the CSV the log came from (``None`` for one built in memory).
        smoothing: the resolved :class:`Smoothing`.
        machine: the machine used for the conversions and checks.
        machine_ref: the sidecar's machine reference (preset name or file).
        angle_source: ``"angles"`` or ``"strokes"``.
        force_source: ``"forces"`` or ``"pressures"``.
        force_noise_scale: ``(N, 3)`` N, what a relative error of the force
            sensors scales with, for logs with pressures
            (:func:`exdyn_jax.records.pressure_force_scale`: both chambers'
            sensors); ``None`` for logged forces (the force itself).
        contact: the contact settings used for ``cut_length``.
        meta: the sidecar's other keys (e.g. ``source``, ``synthetic``).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    ram_force: np.ndarray
    f_tip: np.ndarray | None
    q_measured: np.ndarray
    qd_measured: np.ndarray | None
    ram_length: np.ndarray | None
    tip: np.ndarray
    engaged: np.ndarray
    cut_length: np.ndarray
    ground_height: float
    sample_rate: float
    source: Path | None
    smoothing: Smoothing
    machine: Machine
    machine_ref: str
    angle_source: str
    force_source: str
    contact: SoilContact
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    force_noise_scale: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]``, s."""
        return float(self.t[-1] - self.t[0])

    def to_dict(self) -> dict[str, Any]:
        """What the report says about this log (no arrays)."""
        return {
            "source": None if self.source is None else str(self.source),
            "samples": len(self),
            "duration_s": self.duration,
            "sample_rate_hz": self.sample_rate,
            "ground_height_m": self.ground_height,
            "machine": self.machine_ref,
            "angle_source": self.angle_source,
            "force_source": self.force_source,
            "has_tip_force": self.f_tip is not None,
            "engaged_fraction": float(np.mean(self.engaged)),
            "cut_length_m": float(self.cut_length[-1]),
            "contact_mode": self.contact.mode,
            "smoothing": self.smoothing.to_dict(),
        }


# ----------------------------------------------------------------------------- checks


def _where(record: DigRecord) -> str:
    return str(record.path) if record.path is not None else "<record>"


def _row_numbers(record: DigRecord) -> np.ndarray:
    """File row of each sample (header = row 1; blank lines counted as
    :func:`read_record` counts them), or ``index + 2`` for an in-memory record."""
    n = len(record)
    if record.path is None:
        return np.arange(n) + 2
    rows = []
    with Path(record.path).open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        next(reader, None)
        for line_no, row in enumerate(reader, start=2):
            if row and any(cell.strip() for cell in row):
                rows.append(line_no)
    if len(rows) != n:  # the file changed since it was read: fall back to indices
        return np.arange(n) + 2
    return np.asarray(rows)


def _check_gaps(record: DigRecord, rows, gap_factor: float) -> None:
    dt = np.diff(record.t)
    median = float(np.median(dt))
    bad = np.flatnonzero(dt > gap_factor * median)
    if bad.size:
        k = int(bad[0]) + 1
        raise LogError(
            f"{_where(record)}: row {rows[k]}, column 't': gap in the samples: t = {shown(record.t[k])} s follows "
            f"t = {shown(record.t[k - 1])} s, a step of {dt[k - 1]:.6g} s, more than {gap_factor:g} x the median step "
            f"{median:.6g} s (split the log at the gap)"
        )


def _check_angle_units(where: str, rows, q: np.ndarray, columns, lo, hi, tol: float) -> None:
    """Angles that look like degrees: beyond 2 pi, or mostly outside the joint
    range in rad but all inside it read as degrees."""
    deg = math.pi / 180.0
    for j, name in enumerate(columns):
        col = q[:, j]
        beyond = np.flatnonzero(np.abs(col) > 2.0 * math.pi)
        if beyond.size:
            k = int(beyond[0])  # the first bad row, where the user looks first
            raise LogError(
                f"{where}: row {rows[k]}, column {name!r}: angle {col[k]:.6g} exceeds 2 pi: looks like degrees "
                f"(multiply by pi/180 = {deg:.6g} to get rad)"
            )
        # a few samples out of range are a limit violation; most of them out, and
        # all in range read as degrees, is a column in degrees
        outside = (col < lo[j] - tol) | (col > hi[j] + tol)
        as_rad = col * deg
        if np.mean(outside) > 0.5 and np.all((as_rad >= lo[j] - tol) & (as_rad <= hi[j] + tol)):
            k = int(np.flatnonzero(outside)[0])
            raise LogError(
                f"{where}: row {rows[k]}, column {name!r}: angle {col[k]:.6g} is outside the joint range "
                f"[{lo[j]:.4f}, {hi[j]:.4f}] rad but the whole column fits it read as degrees "
                f"([{lo[j] / deg:.1f}, {hi[j] / deg:.1f}] deg): looks like degrees (multiply by pi/180 = {deg:.6g})"
            )


def _pressure_unit_guess(peak: float, relief: float) -> str:
    """Which unit a largest chamber pressure ``peak`` (read as a number) fits:
    the units in which it lies below 1.5 x the relief pressure, smallest first."""
    if peak < MPA_BELOW_PA and peak <= 1.5 * relief / 1e6:
        return "MPa (multiply by 1e6 to get Pa)"
    if peak <= 1.5 * relief / 1e5:
        return "bar (multiply by 1e5 to get Pa)"
    if peak <= 1.5 * relief / PSI_PA:
        return f"psi or kPa (multiply by {PSI_PA:g} or 1e3 to get Pa)"
    return "kPa (multiply by 1e3 to get Pa)"


def _check_pressure_units(record: DigRecord, rows, machine: Machine) -> None:
    """Pressures that are not in Pa. In a dig the loaded chamber holds the
    front up, so some chamber exceeds 1 bar: if none does (in Pa), the log's
    unit is guessed from its largest value. A single column far below the rest
    (nonzero but under 100) is a column in another unit."""
    where = _where(record)
    cols = {name: arr[:, j] for arr, names in ((record.pressure_head, COLS_PH), (record.pressure_rod, COLS_PR))
            for j, name in enumerate(names)}
    peaks = {name: float(np.max(np.abs(c))) for name, c in cols.items()}
    top = max(peaks, key=peaks.get)
    relief = float(np.asarray(machine.rams.relief_pressure))
    if peaks[top] == 0.0:
        raise LogError(f"{where}: column {top!r}: every pressure in the log is 0 (sensors not connected?)")
    if peaks[top] < PA_LOG_MIN:
        k = int(np.argmax(np.abs(cols[top])))
        raise LogError(
            f"{where}: row {rows[k]}, column {top!r}: the largest pressure in the log is {cols[top][k]:.6g}, below "
            f"{PA_LOG_MIN:g} if in Pa (the loaded chamber of a dig is at 1e6-4e7 Pa): looks like "
            f"{_pressure_unit_guess(peaks[top], relief)}"
        )
    for name, peak in peaks.items():
        if 0.0 < peak < MPA_BELOW_PA:
            k = int(np.argmax(np.abs(cols[name])))
            raise LogError(
                f"{where}: row {rows[k]}, column {name!r}: the largest value is {cols[name][k]:.6g} while {top!r} "
                f"reaches {peaks[top]:.6g} Pa: this column looks like {_pressure_unit_guess(peak, relief)}"
            )


def _check_length_units(where: str, rows, lengths: np.ndarray, length_max: np.ndarray) -> None:
    """Ram lengths that look like mm: beyond 100 times the longest stroke in m."""
    for j, name in enumerate(COLS_L):
        k = int(np.argmax(np.abs(lengths[:, j])))
        if abs(lengths[k, j]) > 100.0 * length_max[j]:
            raise LogError(
                f"{where}: row {rows[k]}, column {name!r}: ram length {lengths[k, j]:.6g} is over 100 times the "
                f"longest stroke {length_max[j]:.4f} m: looks like mm (multiply by 1e-3 to get m)"
            )


def _check_joint_limits(where: str, rows, q: np.ndarray, columns, lo, hi, tol: float) -> None:
    outside = (q < lo - tol) | (q > hi + tol)
    if outside.any():
        k, j = (int(v) for v in np.argwhere(outside)[0])
        side = "lower" if q[k, j] < lo[j] else "upper"
        limit = lo[j] if side == "lower" else hi[j]
        raise LogError(
            f"{where}: row {rows[k]}, column {columns[j]!r}: theta{j + 2} = {q[k, j]:.6g} rad is outside the joint "
            f"limits [{lo[j]:.4f}, {hi[j]:.4f}] rad ({side} limit {limit:.4f}, tolerance {tol:g} rad)"
        )


def check_record(
    record: DigRecord,
    machine: Machine,
    *,
    angle_source: str = "angles",
    limit_tolerance: float = 0.01,
    gap_factor: float = 1.5,
    check_units: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """The checks :func:`read_record` does not make, then the angles and forces.

    Args:
        record: a record as :func:`exdyn_jax.records.read_record` returns it (or
            one built in memory).
        machine: joint limits, linkage (strokes) and ram areas (pressures).
        angle_source: ``"angles"`` (the angle columns) or ``"strokes"`` (the
            ram-length columns through :func:`joint_angles_from_ram_lengths`).
        limit_tolerance: how far (rad) a sample may lie outside the joint limits.
        gap_factor: a time step longer than this times the median step is a gap.
        check_units: look for degrees and for bar/MPa (turn off only for a log
            known to be in SI whose values defeat the heuristics).

    Returns:
        ``(q, ram_force)``, each ``(N, 3)``: the measured angles (rad) and the ram
        forces (N).

    Raises:
        LogError: naming the file, row and column.
    """
    where = _where(record)
    if angle_source not in ANGLE_SOURCES:
        raise LogError(f"{where}: angle_source must be one of {ANGLE_SOURCES}, got {angle_source!r}")
    if not (math.isfinite(gap_factor) and gap_factor > 1.0):
        raise LogError(f"{where}: gap_factor must be a number > 1, got {gap_factor!r}")
    if not (math.isfinite(limit_tolerance) and limit_tolerance >= 0.0):
        raise LogError(f"{where}: limit_tolerance must be a non-negative angle in rad, got {limit_tolerance!r}")
    rows = _row_numbers(record)
    lo = np.asarray(machine.joints.lower, dtype=np.float64)
    hi = np.asarray(machine.joints.upper, dtype=np.float64)
    _check_gaps(record, rows, gap_factor)

    if angle_source == "angles":
        q = np.asarray(record.q, dtype=np.float64)
        columns = COLS_Q
        if check_units:
            _check_angle_units(where, rows, q, columns, lo, hi, limit_tolerance)
    else:
        if record.ram_length is None:
            raise LogError(f"{where}: angle_source='strokes' needs the ram-length columns {', '.join(COLS_L)}")
        lengths = np.asarray(record.ram_length, dtype=np.float64)
        if check_units:
            _check_length_units(where, rows, lengths, np.asarray(machine.rams.length_max, dtype=np.float64))
        q_jax = joint_angles_from_ram_lengths(machine, jnp.asarray(lengths))
        q = np.asarray(q_jax, dtype=np.float64)
        back = np.asarray(ram_lengths(machine, q_jax), dtype=np.float64)
        # Newton converges to rounding (of the precision JAX runs in): a residual
        # above a thousand ulps means there is no solution
        tol = 1e3 * np.finfo(q_jax.dtype).eps * np.maximum(1.0, np.abs(lengths))
        bad = ~(np.abs(back - lengths) <= tol)
        if bad.any():
            k, j = (int(v) for v in np.argwhere(bad)[0])
            reach = np.asarray(ram_lengths(machine, jnp.asarray(np.stack([lo, hi]))))
            a, b = sorted((float(reach[0, j]), float(reach[1, j])))
            raise LogError(
                f"{where}: row {rows[k]}, column {COLS_L[j]!r}: ram length {lengths[k, j]:.6g} m cannot be "
                f"converted to an angle: the linkage does not reach it (within the joint limits the {COLS_L[j][2:]} ram "
                f"spans [{a:.4f}, {b:.4f}] m)"
            )
        columns = tuple(f"{c} (as theta{j + 2})" for j, c in enumerate(COLS_L))
    _check_joint_limits(where, rows, q, columns, lo, hi, limit_tolerance)

    if record.ram_force is not None:
        force = np.asarray(record.ram_force, dtype=np.float64)
    else:
        if check_units:
            _check_pressure_units(record, rows, machine)
        force = pressures_to_forces(machine, record.pressure_head, record.pressure_rod)
    return q, force


# ----------------------------------------------------------------------------- resampling


def _interp_cubic(t, y, t_new):
    if t.shape[0] < 4:
        return np.stack([np.interp(t_new, t, y[:, j]) for j in range(y.shape[1])], axis=1)
    return make_interp_spline(t, y, k=3, axis=0)(t_new)


def _interp_linear(t, y, t_new):
    if y is None:
        return None
    return np.stack([np.interp(t_new, t, y[:, j]) for j in range(y.shape[1])], axis=1)


def _time_grid(t: np.ndarray, rate: float) -> np.ndarray:
    n = int(math.floor((t[-1] - t[0]) * rate * (1.0 + 1e-12))) + 1
    return t[0] + np.arange(n) / rate


def _build(
    t, q_meas, force, f_tip, qd_meas, lengths, *, machine, smoothing, contact, cut0, ground_height, source, machine_ref,
    angle_source, force_source, meta, force_noise_scale=None,
) -> DigLog:
    q, qd, qdd, resolved = smooth_and_differentiate(t, q_meas, smoothing)
    tip, engaged, cut = edge_signals(machine, t, q, qd, contact, cut0)
    return DigLog(
        t=t, q=q, qd=qd, qdd=qdd, ram_force=force, f_tip=f_tip, q_measured=q_meas, qd_measured=qd_meas,
        ram_length=lengths, tip=tip, engaged=engaged, cut_length=cut, ground_height=float(ground_height),
        sample_rate=float(resolved.rate), source=source, smoothing=resolved, machine=machine, machine_ref=machine_ref,
        angle_source=angle_source, force_source=force_source, contact=contact, meta=dict(meta),
        force_noise_scale=force_noise_scale,
    )


def _regrid(t, rate, cubic, linear):
    """The signals on the grid ``t[0] + k / rate``: unchanged when ``t`` is that
    grid already; else the ``cubic`` ones (angles, lengths) by a cubic
    interpolating spline and the ``linear`` ones (forces, rates) linearly, which
    cannot overshoot a step. ``None`` entries stay ``None``.
    Returns ``(t, cubic, linear)``."""
    dt = _uniform_step(t)
    if dt is not None and abs(dt * rate - 1.0) <= _UNIFORM_RTOL:
        return t, list(cubic), list(linear)
    t_new = _time_grid(t, rate)
    if t_new.shape[0] < 2:
        raise LogError(f"resampling at {rate:g} Hz leaves fewer than two samples")
    return (t_new, [None if y is None else _interp_cubic(t, y, t_new) for y in cubic],
            [_interp_linear(t, y, t_new) for y in linear])


def resample(log: DigLog, rate: float, *, smoothing: Smoothing | None = None) -> DigLog:
    """The log on the uniform grid ``t[0] + k / rate`` (up to its last sample).

    The measured signals are interpolated (angles and ram lengths by a cubic
    interpolating spline, forces and rates linearly, which cannot overshoot a
    step in pressure), then smoothed and differentiated again with
    ``smoothing`` (default: the log's, re-resolved at the new rate: same window
    in s, same cutoff in Hz) and the edge signals recomputed. There is no
    anti-alias filter: going down in rate, noise above the new Nyquist
    frequency folds back, as it would in a slower logger (a rate whose samples
    are a subset of the log's just keeps those samples).

    Args:
        log: the log.
        rate: new sample rate, Hz (> 0).
    """
    if not (math.isfinite(rate) and rate > 0):
        raise LogError(f"{log.source or '<log>'}: resample rate must be a positive number of Hz, got {rate!r}")
    try:
        t, (q, lengths), (force, f_tip, qd, noise_scale) = _regrid(
            log.t, float(rate), (log.q_measured, log.ram_length), (log.ram_force, log.f_tip, log.qd_measured, log.force_noise_scale))
    except LogError as exc:
        raise LogError(f"{log.source or '<log>'}: {exc}") from None
    meta = _meta_on_grid(log.meta, log.t, t)
    return _build(
        t, q, force, f_tip, qd, lengths, machine=log.machine,
        smoothing=log.smoothing if smoothing is None else smoothing, contact=log.contact, cut0=float(log.cut_length[0]),
        ground_height=log.ground_height, source=log.source, machine_ref=log.machine_ref, angle_source=log.angle_source,
        force_source=log.force_source, meta=meta, force_noise_scale=noise_scale,
    )


def _with_cut_column(log: DigLog, record: DigRecord, t_rec: np.ndarray) -> DigLog:
    """A logged ``cut_length`` column (the simulator's soil state, in the
    run log of ``exdyn dig``) replaces the cut length integrated from the
    smoothed motion; ``meta["cut_length_from"]`` says which it is."""
    cut = record.extra.get(CUT_LENGTH_COLUMN)
    if cut is None:
        return dataclasses.replace(log, meta={**log.meta, "cut_length_from": "motion"})
    cut = np.asarray(cut, dtype=np.float64)
    bad = np.flatnonzero(~np.isfinite(cut) | (cut < 0))
    if bad.size:
        rows = _row_numbers(record)
        raise LogError(f"{_where(record)}: row {rows[bad[0]]}, column {CUT_LENGTH_COLUMN!r}: must be a finite length >= 0 m, got {cut[bad[0]]}")
    return dataclasses.replace(log, cut_length=np.interp(log.t, t_rec, cut), meta={**log.meta, "cut_length_from": "column"})


def _meta_on_grid(meta: dict, t_old: np.ndarray, t_new: np.ndarray) -> dict:
    """The sidecar keys that stay true on a new time grid: a force held from
    one sample to the next (``force_hold``) no longer is after resampling."""
    if t_old.shape == t_new.shape and np.array_equal(t_old, t_new):
        return dict(meta)
    return {k: v for k, v in meta.items() if k != "force_hold"}


# ----------------------------------------------------------------------------- loading


def _resolve_machine(machine, record: DigRecord) -> Machine:
    if isinstance(machine, Machine):
        return machine
    try:
        if machine is None:
            return record.load_machine()
        return load_machine(machine)
    except MachineError as exc:
        raise LogError(f"{_where(record)}: cannot load the machine: {exc}") from None


def log_from_record(
    record: DigRecord,
    *,
    machine: Machine | str | os.PathLike | None = None,
    rate: float | None = None,
    smoothing: Smoothing = Smoothing(),
    angle_source: str = "angles",
    contact: SoilContact | None = None,
    cut0: float = 0.0,
    limit_tolerance: float = 0.01,
    gap_factor: float = 1.5,
    check_units: bool = True,
) -> DigLog:
    """A :class:`DigLog` from a :class:`~exdyn_jax.records.DigRecord` (read or in memory).

    Args and checks as :func:`load_logs`, for one record.
    """
    m = _resolve_machine(machine, record)
    q_meas, force = check_record(
        record, m, angle_source=angle_source, limit_tolerance=limit_tolerance, gap_factor=gap_factor,
        check_units=check_units,
    )
    if rate is not None and not (math.isfinite(rate) and rate > 0):
        raise LogError(f"{_where(record)}: rate must be a positive number of Hz, got {rate!r}")
    ground = float(record.ground_height)
    if contact is None:
        contact = SoilContact(ground_height=ground, mode="hard")
    else:  # the sidecar's ground line is the log's truth
        contact = dataclasses.replace(contact, ground_height=ground)
    t = np.asarray(record.t, dtype=np.float64)
    target = float(record.sample_rate) if rate is None else float(rate)
    if rate is None and _uniform_step(t) is not None:
        target = 1.0 / _uniform_step(t)  # already uniform: keep the samples exactly
    f_tip = None if record.f_tip is None else np.asarray(record.f_tip, dtype=np.float64)
    qd_meas = None if record.qd is None else np.asarray(record.qd, dtype=np.float64)
    lengths = None if record.ram_length is None else np.asarray(record.ram_length, dtype=np.float64)
    noise_scale = None
    if record.ram_force is None:  # forces from two pressure sensors per ram: their relative errors add in quadrature
        noise_scale = pressure_force_scale(m, record.pressure_head, record.pressure_rod)
    try:
        t_rec = t
        t, (q_meas, lengths), (force, f_tip, qd_meas, noise_scale) = _regrid(
            t, target, (q_meas, lengths), (force, f_tip, qd_meas, noise_scale))
        log = _build(
            t, q_meas, force, f_tip, qd_meas, lengths, machine=m, smoothing=smoothing, contact=contact, cut0=cut0,
            ground_height=ground, source=record.path, machine_ref=record.machine, angle_source=angle_source,
            force_source="forces" if record.ram_force is not None else "pressures", meta=_meta_on_grid(record.meta, t_rec, t),
            force_noise_scale=noise_scale,
        )
        return _with_cut_column(log, record, t_rec)
    except ValueError as exc:  # a log too short for the smoothing, or for the new rate
        raise LogError(f"{_where(record)}: {exc}") from None


def load_log(path: str | os.PathLike, **options) -> DigLog:
    """One log file (CSV with its JSON sidecar): :func:`load_logs` for one path."""
    try:
        record = read_record(path)
    except RecordError as exc:
        raise LogError(str(exc)) from None
    return log_from_record(record, **options)


def load_logs(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    machine: Machine | str | os.PathLike | None = None,
    rate: float | None = None,
    smoothing: Smoothing = Smoothing(),
    angle_source: str = "angles",
    contact: SoilContact | None = None,
    cut0: float = 0.0,
    limit_tolerance: float = 0.01,
    gap_factor: float = 1.5,
    check_units: bool = True,
) -> list[DigLog]:
    """Read, check and convert recorded digs for identification.

    Args:
        paths: one CSV path or a sequence of them (each with its ``.json`` sidecar).
        machine: a :class:`~exdyn_jax.machine.Machine`, a preset name or a machine
            file, used for every log (e.g. the prior of a fit); default: each
            log's sidecar machine.
        rate: put every log on a uniform grid at this rate, Hz (:func:`resample`);
            default: keep a log that is already uniform, else resample it at its
            sidecar's ``sample_rate_hz``.
        smoothing: how ``q``, ``qd``, ``qdd`` are obtained (:class:`Smoothing`).
        angle_source: ``"angles"`` uses the angle columns (which the format
            requires); ``"strokes"`` uses the ram-length columns ``L_boom``,
            ``L_arm``, ``L_bucket`` through the ram kinematics instead (for
            machines whose stroke sensors are the better measurement).
        contact: contact settings for the cut length; default: hard contact at
            the sidecar's ground line. A given one keeps its mode, sharpness and
            velocity scale but always takes the sidecar's ground height.
        cut0: cut length at the first sample, m.
        limit_tolerance: rad a sample may lie outside the joint limits.
        gap_factor: a time step above this times the median step is a gap.
        check_units: look for degrees and for pressures in bar or MPa.

    Returns:
        One :class:`DigLog` per path, in order.

    Raises:
        LogError: for the first problem found, naming the file (and row, column).
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise LogError("load_logs: no log files given")
    options = dict(rate=rate, smoothing=smoothing, angle_source=angle_source, contact=contact, cut0=cut0,
                   limit_tolerance=limit_tolerance, gap_factor=gap_factor, check_units=check_units)
    machines: dict[str, Machine] = {}
    logs = []
    for p in paths:
        try:
            record = read_record(p)
        except RecordError as exc:
            raise LogError(str(exc)) from None
        m = machine
        if m is None:  # logs beside one machine file share one loaded machine
            key = str(record.machine_path())
            if key not in machines:
                machines[key] = _resolve_machine(None, record)
            m = machines[key]
        logs.append(log_from_record(record, machine=m, **options))
    return logs


# ----------------------------------------------------------------------------- windows


@pytree_dataclass
class Windows:
    """Equal windows cut from one or many logs, stacked for ``vmap`` (``W``
    windows of ``M`` samples; every field is a leaf, NumPy arrays).

    Consecutive windows of one log share their boundary sample (window ``w``
    ends where ``w + 1`` starts), which is where multiple shooting imposes
    continuity. Driving :func:`exdyn_jax.simulation.rollout` from a window's
    first state with ``ram_force[w, :-1]`` gives its ``M`` states.

    Attributes:
        log_index: ``(W,)`` which log (index into the list given) each window is from.
        start: ``(W,)`` index of the window's first sample in its log.
        t: ``(W, M)`` s.
        q, qd, qdd: ``(W, M, 3)`` smoothed angles and their derivatives.
        q_measured: ``(W, M, 3)`` angles before smoothing, rad.
        ram_force: ``(W, M, 3)`` N.
        force_noise_scale: ``(W, M, 3)`` N, what a relative error of the force
            sensors scales with (:attr:`DigLog.force_noise_scale`, else
            ``|ram_force|``).
        f_tip: ``(W, M, 2)`` N, or ``None`` unless every log has it.
        cut_length: ``(W, M)`` m. engaged: ``(W, M)`` bool.
        dt: sample period, s (the same for all logs).
    """

    log_index: Any
    start: Any
    t: Any
    q: Any
    qd: Any
    qdd: Any
    q_measured: Any
    ram_force: Any
    f_tip: Any
    cut_length: Any
    engaged: Any
    dt: Any
    force_noise_scale: Any = None


def select_windows(win: Windows, keep) -> Windows:
    """The windows where ``keep`` ``(W,)`` is true, in order. A window whose
    predecessor is left out starts a new chain of continuity (the simulation-
    error fit links windows only where one ends where the next starts)."""
    keep = np.asarray(keep, bool)
    if keep.shape != np.shape(win.start):
        raise ValueError(f"keep: expected shape {np.shape(win.start)}, got {keep.shape}")
    if not keep.any():
        raise LogError("keep: no window left")
    pick = lambda a: a if a is None or np.ndim(a) == 0 else np.asarray(a)[keep]
    return Windows(**{f.name: pick(getattr(win, f.name)) for f in dataclasses.fields(win)})


def split_windows(logs: DigLog | Sequence[DigLog], length_s: float) -> Windows:
    """Cut logs into windows of ``length_s`` seconds for multiple shooting.

    Each window has ``M = round(length_s * rate) + 1`` samples; a log of ``N``
    samples gives ``(N - 1) // (M - 1)`` windows, its tail shorter than a window
    is left out. All logs must share one sample rate (:func:`resample` them).

    Raises:
        LogError: bad ``length_s``, rates that differ, or no log long enough.
    """
    if isinstance(logs, DigLog):
        logs = [logs]
    logs = list(logs)
    if not logs:
        raise LogError("split_windows: no logs given")
    rate = logs[0].sample_rate
    for log in logs[1:]:
        if abs(log.sample_rate / rate - 1.0) > 1e-9:
            raise LogError(f"split_windows: {log.source or '<log>'} is sampled at {log.sample_rate:g} Hz, "
                           f"{logs[0].source or '<log>'} at {rate:g} Hz: resample them to one rate")
    if not (math.isfinite(length_s) and length_s > 0):
        raise LogError(f"split_windows: length_s must be a positive time in s, got {length_s!r}")
    m = int(round(length_s * rate)) + 1
    if m < 2:
        raise LogError(f"split_windows: length_s = {length_s:g} s is shorter than one sample period ({1 / rate:g} s)")
    picks = [(i, s) for i, log in enumerate(logs) for s in range(0, len(log) - m + 1, m - 1)]
    if not picks:
        raise LogError(f"split_windows: every log is shorter than one window of {length_s:g} s ({m} samples)")

    def stack(attr):
        if any(getattr(log, attr) is None for log in logs):
            return None
        return np.stack([getattr(logs[i], attr)[s:s + m] for i, s in picks])

    return Windows(
        log_index=np.asarray([i for i, _ in picks]), start=np.asarray([s for _, s in picks]), t=stack("t"), q=stack("q"),
        qd=stack("qd"), qdd=stack("qdd"), q_measured=stack("q_measured"), ram_force=stack("ram_force"),
        f_tip=stack("f_tip"), cut_length=stack("cut_length"), engaged=stack("engaged"), dt=np.float64(1.0 / rate),
        force_noise_scale=np.stack([_force_noise_scale(logs[i])[s:s + m] for i, s in picks]),
    )


def _force_noise_scale(log: DigLog) -> np.ndarray:
    """``(N, 3)`` N: :attr:`DigLog.force_noise_scale`, else the force's size."""
    if log.force_noise_scale is not None:
        return np.asarray(log.force_noise_scale, np.float64)
    return np.abs(np.asarray(log.ram_force, np.float64))
