"""Clocks: checking each signal's stamps, one sample clock, and cutting into digs.

Every topic of a log runs on its own stamps. :func:`check_stamps` sorts a
signal's samples and reports what it found (:class:`Finding`):

* out-of-order messages (a stamp before its predecessor by less than the gap
  limit): reported and sorted in;
* repeated stamps: the later message is kept;
* gaps: a continuous signal without a sample for longer than the gap limit
  (commands, held between messages, may be silent);
* clock jumps: the stamps step back by more than the gap limit, or (where the
  log's receive times are known) the stamps move against the receive times by
  more than the gap limit. A jump makes the stamps meaningless across it: a
  :class:`ClockError`, with the hint to use the receive times.

:func:`sample_clock` lays one clock at a given rate over the span all signals
cover; :func:`resample` interpolates continuous signals linearly and holds
commands (zero-order, the latest message at or before each tick). Ticks inside
a gap are invalid, and :func:`runs` splits the valid ticks into digs, each
intersected with a cut mask (:func:`time_mask`, :func:`threshold_mask`, with
:func:`pad_mask` around detected events).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "ClockError",
    "Finding",
    "check_stamps",
    "gap_mask",
    "median_rate",
    "pad_mask",
    "resample",
    "runs",
    "sample_clock",
    "threshold_mask",
    "time_mask",
]


#: Stamps closer than this are the same time (ROS and MCAP stamps are in ns).
_STAMP_RESOLUTION_S = 1e-9


class ClockError(ValueError):
    """The stamps of a signal cannot be put on one clock (a clock jump...)."""


@dataclasses.dataclass(frozen=True)
class Finding:
    """Something the clock checks found in one signal.

    Attributes:
        kind: ``"out_of_order"``, ``"repeated_stamp"`` or ``"gap"``.
        signal: the signal's name.
        t: s from the log's origin, where it starts.
        duration: the gap's length, s (0 for the others).
        count: how many messages (out of order, repeated) it covers.
    """

    kind: str
    signal: str
    t: float
    duration: float = 0.0
    count: int = 1

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    def __str__(self) -> str:
        if self.kind == "gap":
            return f"{self.signal}: gap of {self.duration:.4g} s at t = {self.t:.4f} s"
        what = "messages out of order" if self.kind == "out_of_order" else "repeated stamps"
        return f"{self.signal}: {self.count} {what} (first at t = {self.t:.4f} s)"


def check_stamps(name: str, t: np.ndarray, values: np.ndarray, log_t: np.ndarray | None, *, max_gap_s: float,
                 hold: bool, where: str) -> tuple[np.ndarray, np.ndarray, list[Finding]]:
    """Sort one signal's samples and report its clock's defects.

    Args:
        name: the signal, for the findings.
        t, values: ``(n,)`` stamps, s, and values in message order.
        log_t: ``(n,)`` receive times, s, or ``None``.
        max_gap_s: the gap limit, s.
        hold: a command (no gap findings).
        where: prefix of error messages (file and signal address).

    Returns:
        ``(t, values, findings)``: sorted, strictly increasing stamps and their values.

    Raises:
        ClockError: a clock jump.
    """
    findings: list[Finding] = []
    step = np.diff(t)
    back = np.flatnonzero(step < 0)
    if back.size:
        big = back[-step[back] > max_gap_s]
        if big.size:
            k = big[0]
            raise ClockError(f"{where}: clock jump: the stamps step back by {-step[k]:.6g} s at t = {t[k]:.6f} s "
                             f"(more than the gap limit {max_gap_s:g} s); use the receive times (stamp = \"log\") "
                             f"or cut the log before the jump")
        findings.append(Finding("out_of_order", name, float(t[back[0] + 1]), count=int(back.size)))
    if log_t is not None and t.size > 1:
        drift = np.diff(t - log_t)
        jump = np.flatnonzero(np.abs(drift) > max_gap_s)
        if jump.size:
            k = jump[0]
            raise ClockError(f"{where}: clock jump: the stamps move by {drift[k]:+.6g} s against the receive times "
                             f"at t = {t[k + 1]:.6f} s (more than the gap limit {max_gap_s:g} s); use the receive "
                             f"times (stamp = \"log\") or cut the log before the jump")
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    same = np.flatnonzero(np.diff(t) == 0)
    if same.size:
        findings.append(Finding("repeated_stamp", name, float(t[same[0]]), count=int(same.size)))
        keep = np.ones(t.shape[0], bool)
        keep[same] = False  # keep the later message of each repeated stamp
        t, values = t[keep], values[keep]
    if not hold:
        step = np.diff(t)
        for k in np.flatnonzero(step > max_gap_s):
            findings.append(Finding("gap", name, float(t[k]), duration=float(step[k])))
    return t, values, findings


def median_rate(t: np.ndarray) -> float:
    """``1 / median(diff(t))``, Hz, rounded to a whole Hz when within 0.5 % of one."""
    rate = 1.0 / float(np.median(np.diff(t)))
    whole = round(rate)
    return float(whole) if whole > 0 and abs(rate - whole) <= 0.005 * rate else rate


def sample_clock(spans: list[tuple[float, float]], rate_hz: float) -> np.ndarray:
    """Ticks ``t0 + k / rate_hz`` ``(N,)`` s over the span every signal covers
    (``spans``: each signal's ``(first, last)`` stamp, s)."""
    start = max(a for a, _ in spans)
    end = min(b for _, b in spans)
    if not end > start:
        return np.zeros(0)
    n = int(np.floor((end - start) * rate_hz * (1.0 + 1e-12))) + 1
    return start + np.arange(n) / rate_hz


def resample(ticks: np.ndarray, t: np.ndarray, values: np.ndarray, *, hold: bool) -> np.ndarray:
    """``values`` ``(n,)`` at ``t`` ``(n,)`` on ``ticks`` ``(N,)``: linear
    interpolation, or with ``hold`` the latest value at or before each tick
    (a message stamped within a nanosecond after a tick counts as at it)."""
    if hold:
        # the clock's ticks and nanosecond stamps differ by rounding; a command
        # sent at a tick's time must act from that tick, not the next
        k = np.searchsorted(t, ticks + _STAMP_RESOLUTION_S, side="right") - 1
        return values[np.clip(k, 0, t.shape[0] - 1)]
    return np.interp(ticks, t, values)


def gap_mask(ticks: np.ndarray, gaps: list[Finding]) -> np.ndarray:
    """``(N,)`` bool: ticks outside every gap (a tick strictly inside a gap has no data)."""
    ok = np.ones(ticks.shape[0], bool)
    for g in gaps:
        eps = _STAMP_RESOLUTION_S  # the samples at the gap's ends are data
        ok &= ~((ticks > g.t + eps) & (ticks < g.t + g.duration - eps))
    return ok


def time_mask(ticks: np.ndarray, ranges) -> np.ndarray:
    """``(N,)`` bool: ticks inside any ``(start, end)`` range, s."""
    ok = np.zeros(ticks.shape[0], bool)
    for a, b in ranges:
        ok |= (ticks >= a) & (ticks <= b)
    return ok


def threshold_mask(values: np.ndarray, *, above: float | None = None, below: float | None = None) -> np.ndarray:
    """``(N,)`` bool: ``values > above`` or ``values < below``."""
    return values > above if above is not None else values < below


def pad_mask(ticks: np.ndarray, mask: np.ndarray, pad_s: float, min_duration_s: float) -> np.ndarray:
    """``mask`` with its runs shorter than ``min_duration_s`` dropped and the
    others widened by ``pad_s`` on each side."""
    out = np.zeros_like(mask)
    for i0, i1 in runs(mask, 1):
        if ticks[i1 - 1] - ticks[i0] < min_duration_s:
            continue
        slack = 1e-9 * max(1.0, abs(float(ticks[-1])))  # a tick exactly pad_s away stays in despite rounding
        out |= (ticks >= ticks[i0] - pad_s - slack) & (ticks <= ticks[i1 - 1] + pad_s + slack)
    return out


def runs(mask: np.ndarray, min_samples: int) -> list[tuple[int, int]]:
    """``[(i0, i1), ...]``: the runs of true in ``mask`` (``i1`` exclusive) with
    at least ``min_samples`` ticks."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, ends) if b - a >= min_samples]
