"""Reference trajectories: a planned dig in Cartesian space, mapped to joint space.

A path is a piecewise polynomial in time of the bucket edge ``(x, z)`` and the
bucket angle ``phi`` (:class:`PiecewisePath`). Two builders make one:

* :func:`min_jerk_path` through waypoints: every segment is a minimum-jerk
  quintic, starting and ending at rest, so the path is C2 (continuous
  acceleration) everywhere;
* :func:`spline_path` through dense samples (e.g. a CSV of ``t, x, z, phi``):
  a C2 cubic spline (``scipy.interpolate.CubicSpline``, clamped at rest).

:func:`dig_waypoints` lays out the paper's dig: approach, penetration to the cut
depth, drag through the soil until the bucket is full (``b h x = V_b``), curl,
lift out. :func:`sample_reference` samples a path at the controller rate and
maps it to joint space by closed-form inverse kinematics; ``qd_d`` and ``qdd_d``
are exact derivatives of the smooth path (forward-mode autodiff through the
path and the IK), not finite differences. Any sample that is out of reach or
breaks a joint or stroke limit is an error naming its time and coordinates.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax._pytree import pytree_dataclass
from exdyn_jax._xla.barriers import runtime_identity
from exdyn_jax._xla.elementary import atan2, sincos
from exdyn_jax.kinematics import ReachError, _ik_raw, _is_traced, check_joint_targets
from exdyn_jax.machine import Machine
from exdyn_jax.rams import ram_lengths


class TrajectoryError(ValueError):
    """A reference path is malformed (bad waypoints, CSV or timing)."""


@pytree_dataclass
class PiecewisePath:
    """Piecewise polynomial ``p(t) = sum_k c[k] (t - t_i)^k`` on ``[t_i, t_{i+1}]``.

    Attributes:
        breaks: ``(K + 1,)`` segment boundaries, s, increasing.
        coeffs: ``(K, 6, 3)`` polynomial coefficients per segment in powers of
            the local time ``t - breaks[i]`` (ascending), for ``(x, z, phi)`` in
            m, m, rad. Outside ``[breaks[0], breaks[-1]]`` the path holds its end
            values.
    """

    breaks: Any
    coeffs: Any

    @property
    def duration(self):
        return self.breaks[-1] - self.breaks[0]


def evaluate_path(path: PiecewisePath, t):
    """``(x, z, phi)`` of ``path`` at scalar time ``t`` (s). Returns ``(3,)``.

    Smooth in ``t`` within segments and C2 across them, so ``jax.jvp`` gives the
    exact velocity and acceleration.
    """
    breaks = path.breaks
    t = jnp.clip(t, breaks[0], breaks[-1])
    i = jnp.clip(jnp.searchsorted(breaks, t, side="right") - 1, 0, breaks.shape[0] - 2)
    c = path.coeffs[i]
    tau = t - breaks[i]
    acc = c[-1]
    for k in range(c.shape[0] - 2, -1, -1):  # Horner
        acc = acc * tau + c[k]
    return acc


def _min_jerk_segments(times, points) -> PiecewisePath:
    """Quintics through ``points`` ``(K + 1, 3)`` at ``times`` ``(K + 1,)``, each at
    rest (zero velocity and acceleration) at both ends. Traceable, unchecked."""
    T = jnp.diff(times)[:, None]
    d = points[1:] - points[:-1]
    z = jnp.zeros_like(d)
    coeffs = jnp.stack([points[:-1], z, z, 10 * d / T**3, -15 * d / T**4, 6 * d / T**5], axis=1)
    return PiecewisePath(breaks=times, coeffs=coeffs)


def min_jerk_path(times: Sequence[float], points) -> PiecewisePath:
    """Minimum-jerk segments through waypoints ``points`` ``(K + 1, 3)`` of
    ``(x, z, phi)`` reached at ``times`` ``(K + 1,)`` (s, strictly increasing)."""
    times = np.asarray(times, dtype=float)
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise TrajectoryError(f"waypoints must have shape (K, 3) for (x, z, phi), got {points.shape}")
    if times.shape != (points.shape[0],):
        raise TrajectoryError(f"need one time per waypoint: {times.shape[0]} times for {points.shape[0]} waypoints")
    if points.shape[0] < 2:
        raise TrajectoryError("need at least two waypoints")
    bad = np.flatnonzero(~np.isfinite(points).all(axis=1) | ~np.isfinite(times))
    if bad.size:
        raise TrajectoryError(f"waypoint {bad[0]} is not finite: t = {times[bad[0]]}, (x, z, phi) = {points[bad[0]]}")
    steps = np.diff(times)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        k = bad[0] + 1
        raise TrajectoryError(f"waypoint times must increase strictly: waypoint {k} at t = {times[k]} s follows t = {times[k - 1]} s")
    return _min_jerk_segments(jnp.asarray(times), jnp.asarray(points))


def spline_path(times, points) -> PiecewisePath:
    """C2 cubic spline through dense samples ``(t, x, z, phi)``, at rest at both ends."""
    from scipy.interpolate import CubicSpline

    times = np.asarray(times, dtype=float)
    points = np.asarray(points, dtype=float)
    if points.shape[0] < 2 or points.shape != (times.shape[0], 3):
        raise TrajectoryError(f"need (N, 3) samples with N >= 2 matching the times, got {points.shape}")
    steps = np.diff(times)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        k = bad[0] + 1
        raise TrajectoryError(f"sample times must increase strictly: row {k} at t = {times[k]} s follows t = {times[k - 1]} s")
    cs = CubicSpline(times, points, axis=0, bc_type="clamped")
    # scipy stores descending powers c[3 - k] for (t - t_i)^k; pad to degree 5
    c = np.transpose(cs.c[::-1], (1, 0, 2))  # (K, 4, 3), ascending powers
    coeffs = np.concatenate([c, np.zeros((c.shape[0], 2, 3))], axis=1)
    return PiecewisePath(breaks=times, coeffs=coeffs)


def load_path_csv(path: str | os.PathLike) -> PiecewisePath:
    """Read a CSV with header ``t, x, z, phi`` (s, m, m, rad) into a spline path.

    Errors name the file, row and column.
    """
    path = Path(path)
    if not path.exists():
        raise TrajectoryError(f"{path}: no such file")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise TrajectoryError(f"{path}: empty file") from None
        need = ["t", "x", "z", "phi"]
        for col in need:
            if col not in header:
                raise TrajectoryError(f"{path}: missing column {col!r} (header: {', '.join(header)})")
        idx = [header.index(c) for c in need]
        rows = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            vals = []
            for c, j in zip(need, idx):
                try:
                    v = float(row[j])
                except (IndexError, ValueError):
                    raise TrajectoryError(f"{path}: row {line_no}, column {c!r}: not a number: {row[j] if j < len(row) else ''!r}") from None
                if not math.isfinite(v):
                    raise TrajectoryError(f"{path}: row {line_no}, column {c!r}: not finite: {v}")
                vals.append(v)
            if rows and not vals[0] > rows[-1][0]:
                raise TrajectoryError(
                    f"{path}: row {line_no}, column 't': times must increase strictly: "
                    f"t = {vals[0]} s follows t = {rows[-1][0]} s"
                )
            rows.append(vals)
    data = np.asarray(rows, dtype=float).reshape(-1, 4)
    try:
        return spline_path(data[:, 0], data[:, 1:])
    except TrajectoryError as exc:
        raise TrajectoryError(f"{path}: {exc}") from None


@pytree_dataclass
class DigPlan:
    """The planned dig of the paper's experiment, in the x0-z0 plane.

    Attributes (m, rad, s):
        ground_height: z0 of the ground line.
        start: ``(3,)`` ``(x, z, phi)`` where the motion starts, above the ground.
        entry_x: x0 where the edge enters the soil.
        clearance: height above the ground at the end of the approach.
        cut_depth: depth of the cut below the ground line (the slice thickness h).
        phi_entry: bucket angle while penetrating.
        phi_drag_end: bucket angle at the end of the drag.
        phi_curl: bucket angle after the curl.
        curl_back: how far the edge moves toward the machine while it curls and
            rises out of the soil to ``clearance`` above the ground.
        phi_lift: bucket angle at the end of the lift-out (fully curled).
        lift: ``(2,)`` ``(x, z)`` of the edge after lifting out.
        durations: ``(5,)`` approach, penetration, drag, curl, lift-out.
        fill_volume: soil volume to cut (the bucket volume ``V_b``), m^3.
        cut_width: width of the cut slice ``b``, m. The drag length is
            ``fill_volume / (cut_width cut_depth)`` (``b h x = V_b``).
    """

    ground_height: Any
    start: Any
    entry_x: Any
    clearance: Any
    cut_depth: Any
    phi_entry: Any
    phi_drag_end: Any
    phi_curl: Any
    curl_back: Any
    phi_lift: Any
    lift: Any
    durations: Any
    fill_volume: Any
    cut_width: Any

    @property
    def drag_length(self):
        return self.fill_volume / (self.cut_width * self.cut_depth)


def default_dig_plan(soil=None) -> DigPlan:
    """The default 5 s dig for ``koivo1996``: enter at x0 = 6.3 m, cut 0.5 m deep
    below a ground line at z0 = -1.5 m, drag toward the machine until
    ``b h x = V_b`` (1.90 m for the paper's soil), curl while rising out of the
    soil toward the machine, lift out.

    Once the bucket is full, eq. (86) resists with ``2 eps V_b = 64 kN``
    whatever the cut depth, which is close to what this machine's rams can
    give at the bottom of the cut: the layout (searched over entry point,
    bucket angles and exit direction) keeps the feed-forward ram forces within
    1 % of the limits; the boom ram still touches its limit briefly while the
    full bucket rises out of the soil.

    ``soil`` (an Alekseeva soil) supplies ``b``, ``h`` and ``V_b``; the paper's
    constants are used when it is omitted.
    """
    b, h, vb = (0.61, 0.5, 0.58) if soil is None else (float(soil.b), float(soil.h), float(soil.V_b))
    f = lambda v: np.asarray(v, dtype=float)  # noqa: E731
    return DigPlan(
        ground_height=f(-1.5),
        start=f([6.7, -0.6, -1.65]),
        entry_x=f(6.3),
        clearance=f(0.25),
        cut_depth=f(h),
        phi_entry=f(-1.9),
        phi_drag_end=f(-2.3),
        phi_curl=f(-2.0),
        curl_back=f(0.3),
        phi_lift=f(-2.8),
        lift=f([3.9, -0.2]),
        durations=f([0.75, 0.75, 1.75, 1.0, 0.75]),
        fill_volume=f(vb),
        cut_width=f(b),
    )


def dig_waypoints(plan: DigPlan):
    """``(times (6,), points (6, 3))`` of the dig: start, above the entry point,
    at cut depth, end of drag, curled out of the soil, lifted. Traceable."""
    zg = plan.ground_height
    z_cut = zg - plan.cut_depth
    x_end = plan.entry_x - plan.drag_length
    row = lambda x, z, phi: jnp.stack([x, z, phi])  # noqa: E731
    pts = jnp.stack(
        [
            row(plan.start[0], plan.start[1], plan.start[2]),
            row(plan.entry_x, zg + plan.clearance, plan.phi_entry),
            row(plan.entry_x, z_cut, plan.phi_entry),
            row(x_end, z_cut, plan.phi_drag_end),
            row(x_end - plan.curl_back, zg + plan.clearance, plan.phi_curl),
            row(plan.lift[0], plan.lift[1], plan.phi_lift),
        ]
    )
    times = jnp.concatenate([jnp.zeros(1, pts.dtype), jnp.cumsum(jnp.asarray(plan.durations, pts.dtype))])
    return times, pts


def scale_plan(plan: DigPlan, time_scale: float) -> DigPlan:
    """The same dig at another pace: every phase's duration times ``time_scale``
    (> 1 slower; the path in space is unchanged, its speeds divide by the factor
    and its accelerations by its square)."""
    if not (math.isfinite(time_scale) and time_scale > 0):
        raise TrajectoryError(f"time scale must be a positive number, got {time_scale!r}")
    return dataclasses.replace(plan, durations=np.asarray(plan.durations) * time_scale)


def validate_plan(plan: DigPlan) -> DigPlan:
    """Raise :class:`TrajectoryError` naming the field of an unusable plan."""
    for name in ("durations", "cut_depth", "fill_volume", "cut_width"):
        v = np.atleast_1d(np.asarray(getattr(plan, name), dtype=float))
        bad = np.flatnonzero(~(v > 0))
        if bad.size:
            idx = f"[{bad[0]}]" if v.size > 1 else ""
            raise TrajectoryError(f"dig plan {name}{idx} must be positive and finite, got {v[bad[0]]}")
    return plan


@jax.jit
def dig_path(plan: DigPlan) -> PiecewisePath:
    """The planned dig as minimum-jerk segments between :func:`dig_waypoints`
    (the same quintics as :func:`min_jerk_path`)."""
    return _min_jerk_segments(*dig_waypoints(plan))


class Reference(NamedTuple):
    """A joint-space reference sampled at the controller rate.

    Attributes (``N`` samples):
        t: ``(N,)`` s.
        cartesian: ``(N, 3)`` desired ``(x, z, phi)`` of the edge.
        cartesian_rate: ``(N, 3)`` its time derivative.
        q, qd, qdd: ``(N, 3)`` desired joint angles, rates, accelerations.
    """

    t: Any
    cartesian: Any
    cartesian_rate: Any
    q: Any
    qd: Any
    qdd: Any


def _joint_path(machine: Machine, path: PiecewisePath, t):
    """q(t) through the path and closed-form IK, with exact first and second
    derivatives by nested forward-mode autodiff."""

    def q_of(tt):
        p = evaluate_path(path, tt)
        return _ik_raw(machine, p[0], p[1], p[2])[0]

    def q_and_rate(tt):
        return jax.jvp(q_of, (tt,), (jnp.ones_like(tt),))

    (q, qd), (_, qdd) = jax.jvp(q_and_rate, (t,), (jnp.ones_like(t),))
    p, pd = jax.jvp(lambda tt: evaluate_path(path, tt), (t,), (jnp.ones_like(t),))
    return p, pd, q, qd, qdd


@jax.jit
def _sample_joint_path(machine: Machine, path: PiecewisePath, t):
    return jax.vmap(lambda tt: _joint_path(machine, path, tt))(t)


def sample_reference(
    machine: Machine,
    path: PiecewisePath,
    rate: float = 1000.0,
    duration: float | None = None,
    *,
    check: bool = True,
) -> Reference:
    """Sample ``path`` every ``1 / rate`` s and map it to joint space.

    Args:
        machine: the machine (its IK, joint and stroke limits).
        path: the Cartesian path.
        rate: controller rate, Hz; the samples are the controller instants.
        duration: total time, s (default: the path's duration; after its end the
            path holds its last point).
        check: with concrete inputs, raise :class:`ReachError` naming the first
            sample (time and coordinates) that is out of reach, outside the joint
            limits or outside the ram stroke limits.

    Returns:
        :class:`Reference` with ``N = round(duration * rate) + 1`` samples.
    """
    if duration is None:
        duration = float(np.asarray(path.breaks[-1]) - np.asarray(path.breaks[0]))
    if not (rate > 0 and duration > 0):
        raise TrajectoryError(f"rate and duration must be positive, got rate={rate} Hz, duration={duration} s")
    n = int(round(duration * rate)) + 1
    t = jnp.asarray(np.asarray(path.breaks)[0] + np.arange(n) / rate) if not _is_traced(path) else path.breaks[0] + jnp.arange(n) / rate
    p, pd, q, qd, qdd = _sample_joint_path(machine, path, t)
    if check and not _is_traced(machine, path):
        check_reference(machine, Reference(t, p, pd, q, qd, qdd))
    return Reference(t, p, pd, q, qd, qdd)


class PathReference(NamedTuple):
    """A reference kept as its Cartesian path: the batch simulator
    (:func:`exdyn_jax.simulation.simulate_batch`) evaluates it at each controller
    instant inside its time loop (:func:`reference_at`), the values
    :func:`sample_reference` would store, so that a batch of dig plans needs a
    few numbers per sample instead of an ``(N, 17)`` table.

    Attributes:
        t: ``(N,)`` the controller instants, s (one grid for every sample).
        path: the :class:`PiecewisePath`; in a batch typically only its
            ``coeffs`` carry the batch axis (the breaks follow the durations).
    """

    t: Any
    path: PiecewisePath


def path_reference(path: PiecewisePath, rate: float = 1000.0, duration: float | None = None) -> PathReference:
    """:class:`PathReference` on the instants of :func:`sample_reference` (same
    ``rate`` and ``duration``); nothing is checked (see :func:`reference_outside`)."""
    if duration is None:
        duration = float(np.asarray(path.breaks[-1]) - np.asarray(path.breaks[0]))
    if not (rate > 0 and duration > 0):
        raise TrajectoryError(f"rate and duration must be positive, got rate={rate} Hz, duration={duration} s")
    n = int(round(duration * rate)) + 1
    t = path.breaks[0] + jnp.arange(n) / rate if _is_traced(path) else jnp.asarray(np.asarray(path.breaks)[0] + np.arange(n) / rate)
    return PathReference(t=t, path=path)


class ReferencePoint(NamedTuple):
    """One instant of a reference (:func:`reference_at`): ``cartesian``,
    ``cartesian_rate``, ``q``, ``qd``, ``qdd`` (each ``(3,)``, as in
    :class:`Reference`) and ``c3``, the IK's cosine of theta3 (``|c3| > 1``: out
    of reach)."""

    cartesian: Any
    cartesian_rate: Any
    q: Any
    qd: Any
    qdd: Any
    c3: Any


def _ik_polynomial(machine: Machine, x, z, phi, barrier=None):
    """:func:`exdyn_jax.kinematics`' closed-form IK (the same branch, theta3 < 0)
    with ``sin``/``cos`` from one shared reduction and ``atan2`` from polynomials
    (:mod:`exdyn_jax._xla.elementary`), so that it vectorises inside a batched time loop;
    equal to it to about an ulp. ``theta3 = -acos(c3)`` is taken as
    ``atan2(-sqrt((1 - c3)(1 + c3)), c3)``, whose sine and cosine are then known."""
    lk = machine.links
    a2, a3, a4 = lk.length[0], lk.length[1], lk.length[2]
    s_phi, c_phi = sincos(phi)
    xw = x - lk.a1 - a4 * c_phi
    zw = z - a4 * s_phi
    c3 = (xw**2 + zw**2 - a2**2 - a3**2) / (2 * a2 * a3)
    s3 = -jnp.sqrt((1 - c3) * (1 + c3))  # NaN out of reach, as acos
    # the barriers (see exdyn_jax._xla.barriers.runtime_identity) keep XLA from copying
    # these polynomials, and their derivatives, into every kernel that reads them
    xw, zw, c3, s3 = runtime_identity(barrier, (xw, zw, c3, s3))
    theta3 = atan2(s3, c3)
    theta2 = atan2(zw, xw) - atan2(a3 * s3, a2 + a3 * c3)
    theta3, theta2 = runtime_identity(barrier, (theta3, theta2))
    theta4 = phi - theta2 - theta3
    return jnp.stack([theta2, theta3, theta4], axis=-1), c3


def reference_at(machine: Machine, path: PiecewisePath, t, barrier=None) -> ReferencePoint:
    """The reference of ``path`` at the scalar time ``t``: the row
    :func:`sample_reference` stores there (to about an ulp: the IK's
    trigonometry is computed by polynomials that vectorise, for evaluation
    inside a batched time loop), with exact derivatives by nested forward mode.
    ``barrier``: see :func:`exdyn_jax._xla.barriers.runtime_identity` (for large batches)."""

    def point(tt):
        p = runtime_identity(barrier, evaluate_path(path, tt))
        q, c3 = _ik_polynomial(machine, p[0], p[1], p[2], barrier)
        return q, p, c3

    def point_and_rate(tt):
        return jax.jvp(point, (tt,), (jnp.ones_like(tt),))

    ((q, p, c3), (qd, pd, _)), (_, (qdd, _, _)) = jax.jvp(point_and_rate, (t,), (jnp.ones_like(t),))
    return ReferencePoint(p, pd, q, qd, qdd, c3)


def reference_outside(machine: Machine, cartesian, q, *, c3=None, tolerance: float = 1e-9):
    """``True`` where a reference point ``(..., 3)`` is out of reach, beyond a joint
    limit (by more than ``tolerance`` rad) or beyond a ram stroke (by more than
    1e-6 m): the test of :func:`check_reference`, traceable and without raising.
    ``c3``: the IK's cosine of theta3 at the point, if the caller has it."""
    cartesian, q = jnp.asarray(cartesian), jnp.asarray(q)
    if c3 is None:
        _, c3 = _ik_raw(machine, cartesian[..., 0], cartesian[..., 1], cartesian[..., 2])
    lengths = ram_lengths(machine, q)
    lo, hi = jnp.asarray(machine.joints.lower), jnp.asarray(machine.joints.upper)
    lmin, lmax = jnp.asarray(machine.rams.length_min), jnp.asarray(machine.rams.length_max)
    bad = ~(jnp.abs(c3) <= 1.0)
    bad = bad | jnp.any((q < lo - tolerance) | (q > hi + tolerance) | ~jnp.isfinite(q), axis=-1)
    return bad | jnp.any((lengths < lmin - 1e-6) | (lengths > lmax + 1e-6), axis=-1)


@jax.jit
def _reach_and_strokes(machine: Machine, cartesian, q):
    # cos(theta3) of the IK tells "out of reach" from "out of limits"
    _, c3 = _ik_raw(machine, cartesian[:, 0], cartesian[:, 1], cartesian[:, 2])
    return c3, jax.vmap(lambda qq: ram_lengths(machine, qq))(q)


def check_reference(machine: Machine, ref: Reference, *, tolerance: float = 1e-9) -> None:
    """Raise :class:`ReachError` for the first sample of ``ref`` that is out of
    reach, outside the joint limits, or outside the ram stroke limits."""
    p = np.asarray(ref.cartesian)
    q = np.asarray(ref.q)
    c3, L = (np.asarray(v) for v in _reach_and_strokes(machine, ref.cartesian, ref.q))
    check_joint_targets(
        machine, q, c3, p[:, 0], p[:, 1], p[:, 2], tolerance=tolerance, times=np.asarray(ref.t), ram_lengths=L
    )


__all__ = [
    "scale_plan",
    "DigPlan",
    "PathReference",
    "PiecewisePath",
    "ReachError",
    "Reference",
    "ReferencePoint",
    "TrajectoryError",
    "check_reference",
    "default_dig_plan",
    "dig_path",
    "dig_waypoints",
    "evaluate_path",
    "load_path_csv",
    "min_jerk_path",
    "path_reference",
    "reference_at",
    "reference_outside",
    "sample_reference",
    "spline_path",
    "validate_plan",
]
