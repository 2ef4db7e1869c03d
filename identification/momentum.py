"""The integral (generalised-momentum) form of the equation of motion.

The acceleration form of :mod:`identification.regressor`,
``Gamma F = Y(q, qd, qdd) theta``, needs ``qdd``: the second derivative of
sampled angles, which noise, a sharp change of force (a ram reaching its
limit, the controller switching) and the smoothing window all spoil. The
generalised momentum ``p = D(q) qd`` obeys, with ``Ddot = C + C^T``,

    dp/dt = Gamma F - (G + B(qd) + S - dT/dq),     dT/dq = C^T qd,

(``S = -J_tip^T F_tip``, the torque the rams spend on the soil). Integrated
over an interval ``[t_a, t_b]`` of the samples::

    P(q_b, qd_b) theta - P(q_a, qd_a) theta + int_a^b W(q, qd, s) theta dt = int_a^b Gamma(q) F dt

with ``P theta = D(q) qd`` (the momentum regressor, ``(3, 21)``, zero in the
friction and soil columns) and ``W theta = Y(q, qd, 0) theta - Ddot qd`` (the
drift: gravity, friction, soil and ``-C^T qd``). Both sides are linear in the
same ``theta`` as the acceleration form, so the base parameters, the
least-squares machinery and every statement carry over; what changes is that
only ``qd`` enters (one derivative, not two) and the interval integrates the
force noise down.

Both regressors come by forward-mode autodiff: ``P`` is the Jacobian of
:func:`exdyn_jax.dynamics.mass_matrix` times ``qd`` in the parameters,
``Ddot qd`` the directional derivative of ``D(q) qd`` along ``qd``
(``jax.jvp`` in ``q``), and the rest of ``W`` is the acceleration form's
regressor at ``qdd = 0``.

Quadrature over each sample period ``[t_k, t_k+1]``: the trapezoidal rule for
``W``; for the force side either the trapezoidal rule on ``Gamma F``
(``hold="linear"``: forces sampled from a signal that varies between
samples, e.g. pressures logged from the hydraulics) or the zero-order hold
``(Gamma_k + Gamma_k+1)^T F_k / 2`` (``hold="zero-order"``: the force of
sample k acts until sample k+1, as when a log is taken at the controller's
rate of a simulated or commanded force). Both are second order in the sample
period. ``hold="linear-held"`` is a controller faster than the log that holds
each output for ``hold_period`` (``n`` periods per sample period), its
outputs on the line between the samples: a staircase that starts at ``F_k``.
Its integral against a ``Gamma`` linear over the period is
``(Gamma_k + Gamma_k+1)^T F_k / 2 + c Gamma_k^T dF + e dGamma^T dF`` (times
the period) with ``c = (n - 1) / (2 n)`` and ``e = (n - 1)(4 n + 1) / (12 n^2)``:
the zero-order hold for ``n = 1``. For a 1 kHz controller logged at 200 Hz
(``c = 0.4`` against the trapezoid's 0.5), the least-squares fit of the 60 s
benchmark's logs had its largest base-parameter error fall from 31 % (the
boom's viscous friction, with ``"linear"``) to 7 %.

Shapes: ``q``, ``qd`` ``(N, 3)`` rad, rad/s; ``t`` ``(N,)`` s; rows ``(M, 3)``
in N m s. Run in float64.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.dynamics import mass_matrix
from exdyn_jax.machine import Machine
from exdyn_jax.rams import ram_jacobian
from identification.regressor import (
    _THETA_REF,
    N_FRICTION,
    N_INERTIAL,
    N_PARAMETERS,
    TooFewEquations,
    _as_samples,
    _with_rigid_body_parameters,
    regressor_batch,
)
from identification.sample_chunks import in_chunks

__all__ = [
    "ram_torque_batch",
    "HOLDS",
    "momentum_regressors",
    "IntegralRows",
    "interval_bounds",
    "ram_torques_and_jacobians",
    "integral_rows",
]


HOLDS = ("linear", "zero-order", "linear-held")
_N_RIGID = N_INERTIAL + N_FRICTION  # 18


def _momentum_one(machine: Machine, q, qd):
    """``(3, 18)``: ``D(q) qd`` per unit of each rigid-body parameter (zero
    in the friction columns)."""
    theta = jnp.asarray(_THETA_REF, jnp.result_type(q, float))
    return jax.jacfwd(lambda th: mass_matrix(_with_rigid_body_parameters(machine, th), q) @ qd)(theta)


def _momentum_and_ddot_one(machine: Machine, q, qd):
    """``P`` and the regressor of ``Ddot qd``, each ``(3, 18)``."""
    return jax.jvp(lambda qq: _momentum_one(machine, qq, qd), (q,), (qd,))


@jax.jit
def _momentum_batch(machine: Machine, part):
    return jax.vmap(_momentum_and_ddot_one, in_axes=(None, 0, 0))(machine, *part)


def _pad(a):
    """``(N, 3, 18)`` -> ``(N, 3, 21)`` with zero soil columns."""
    return np.concatenate([a, np.zeros(a.shape[:2] + (N_PARAMETERS - _N_RIGID,))], axis=2)


def momentum_regressors(machine: Machine, q, qd, *, soil=None, contact=None, cut_length=None):
    """The momentum and drift regressors of ``N`` samples.

    Args:
        machine: the machine (only its kinematics, gravity and friction
            velocity scale enter).
        q, qd: ``(N, 3)`` rad, rad/s.
        soil, contact, cut_length: as for
            :func:`identification.regressor.regressor_batch` (per-sample leaves
            allowed); ``soil=None`` leaves the soil columns zero.

    Returns:
        ``(P, W)``, each ``(N, 3, 21)`` numpy: ``P theta = D(q) qd`` (N m s)
        and ``W theta = G + B(qd) + S - C^T qd`` (N m).
    """
    q = _as_samples(q, "q")
    n = q.shape[0]
    qd = _as_samples(qd, "qd", n)
    dtype = jnp.result_type(float)
    q, qd = np.asarray(q, dtype), np.asarray(qd, dtype)
    # fixed-size chunks (identification.sample_chunks): one compilation serves
    # every number of samples, and the nested autodiff takes seconds to compile
    P, Ddot = in_chunks(_momentum_batch, machine, (q, qd), n)
    Y0 = regressor_batch(machine, q, qd, np.zeros((n, 3)), soil=soil, contact=contact, cut_length=cut_length)
    return _pad(P), Y0 - _pad(Ddot)


class IntegralRows(NamedTuple):
    """The integral equations of a set of intervals (numpy).

    Attributes:
        Y: ``(M, 3, 21)`` regressor of each interval, N m s per unit parameter.
        target: ``(M, 3)`` ``int Gamma F dt`` over it, N m s.
        start, stop: ``(M,)`` sample indices of its ends (``stop > start``).
    """

    Y: np.ndarray
    target: np.ndarray
    start: np.ndarray
    stop: np.ndarray


def interval_bounds(segments, interval: int) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive, non-overlapping intervals of ``interval`` sample periods
    inside each run of equal ``segments`` ids (a shorter last one where a run
    does not divide evenly; runs of one sample give none).

    Args:
        segments: ``(N,)`` integers; samples ``k`` and ``k + 1`` are joined only
            when ``segments[k] == segments[k + 1]``.
        interval: sample periods per interval, >= 1.

    Returns:
        ``(start, stop)`` index arrays.
    """
    seg = np.asarray(segments)
    if interval < 1:
        raise ValueError(f"interval: must be at least 1 sample period, got {interval}")
    breaks = np.flatnonzero(seg[1:] != seg[:-1]) + 1
    starts, stops = [], []
    for a, b in zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [seg.shape[0]]])):
        last = b - 1  # the run's last sample
        s = np.arange(a, last, interval)
        starts.append(s)
        stops.append(np.minimum(s + interval, last))
    return np.concatenate(starts).astype(np.int64), np.concatenate(stops).astype(np.int64)


@jax.jit
def ram_torque_batch(machine: Machine, part):
    """``(Gamma^T, Gamma^T f)`` of each sample of ``part = (q, f)``: the ram
    Jacobians and the joint torques of the ram forces ``f``."""
    q, f = part
    gamma = jax.vmap(lambda qq: ram_jacobian(machine, qq).T)(q)  # (N, 3, 3)
    return gamma, jnp.einsum("nij,nj->ni", gamma, f)


def ram_torques_and_jacobians(machine: Machine, q, ram_forces) -> tuple[np.ndarray, np.ndarray]:
    """``Gamma(q)`` ``(N, 3, 3)`` and the joint torques ``Gamma(q) F_ram``
    ``(N, 3)`` N m of ``N`` samples (``q``, ``ram_forces``: ``(N, 3)`` rad, N;
    ``Gamma = ram_jacobian(machine, q)^T``), numpy. Compiled once for every
    ``N`` (:mod:`identification.sample_chunks`)."""
    dtype = jnp.result_type(float)
    q, f = np.asarray(q, dtype), np.asarray(ram_forces, dtype)
    return in_chunks(ram_torque_batch, machine, (q, f), q.shape[0])


def integral_rows(
    machine: Machine,
    t,
    q,
    qd,
    ram_forces,
    *,
    soil=None,
    contact=None,
    cut_length=None,
    interval: int = 10,
    segments=None,
    hold="linear",
    hold_period=1e-3,
) -> IntegralRows:
    """The integral equations over consecutive intervals of the samples.

    Args:
        machine: the nominal machine (kinematics, rams, gravity, velocity scale).
        t: ``(N,)`` s, strictly increasing. q, qd: ``(N, 3)`` rad, rad/s.
        ram_forces: ``(N, 3)`` N.
        soil, contact, cut_length: as for :func:`momentum_regressors`.
        interval: sample periods per interval (>= 1).
        segments: ``(N,)`` integers: intervals never join samples of different
            ids (logs, or runs of samples between left-out ones); default
            one segment.
        hold: ``"linear"``, ``"zero-order"``, ``"linear-held"`` (see the
            module docstring), or ``(N,)`` of those, per sample (e.g. per log).
        hold_period: s, how long the controller holds each output, for
            ``"linear-held"`` (default 1 ms, ``exdyn dig``'s controller), or
            ``(N,)`` per sample; each sample period holds
            ``max(1, round(dt / hold_period))`` of them.

    Returns:
        :class:`IntegralRows`.
    """
    q = _as_samples(q, "q")
    n = q.shape[0]
    qd = _as_samples(qd, "qd", n)
    f = _as_samples(ram_forces, "ram_forces", n)
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f"t: expected shape ({n},), got {t.shape}")
    seg = np.zeros(n, np.int64) if segments is None else np.asarray(segments)
    if seg.shape != (n,):
        raise ValueError(f"segments: expected shape ({n},), got {seg.shape}")
    holds = np.broadcast_to(np.asarray(hold, dtype=object), (n,))
    bad = [h for h in set(holds.tolist()) if h not in HOLDS]
    if bad:
        raise ValueError(f"hold: expected {' or '.join(HOLDS)}, got {bad[0]!r}")
    staircase = holds[:-1] == "linear-held"
    period = np.broadcast_to(np.asarray(hold_period, dtype=np.float64), (n,))[:-1]
    if staircase.any() and not np.all(np.isfinite(period[staircase]) & (period[staircase] > 0)):
        raise ValueError(f"hold_period: must be a positive time in s for hold 'linear-held', got {hold_period!r}")
    start, stop = interval_bounds(seg, int(interval))
    if start.size == 0:
        raise TooFewEquations("integral_rows: no interval of two or more samples in the data")
    P, W = momentum_regressors(machine, q, qd, soil=soil, contact=contact, cut_length=cut_length)
    gamma, tau = ram_torques_and_jacobians(machine, q, f)
    dt = np.diff(t)
    # per sample period k -> k+1 (the period after the last sample is never used)
    w_step = 0.5 * (W[1:] + W[:-1]) * dt[:, None, None]
    linear = 0.5 * (tau[1:] + tau[:-1]) * dt[:, None]
    held = 0.5 * np.einsum("nij,nj->ni", gamma[1:] + gamma[:-1], f[:-1]) * dt[:, None]
    f_step = np.where((holds[:-1] == "zero-order")[:, None], held, linear)
    if staircase.any():
        n_held = np.maximum(1.0, np.round(dt / period))
        c = (n_held - 1.0) / (2.0 * n_held)
        e = (n_held - 1.0) * (4.0 * n_held + 1.0) / (12.0 * n_held**2)
        df = np.diff(f, axis=0)
        stairs = (held + (c[:, None] * np.einsum("nij,nj->ni", gamma[:-1], df)
                          + e[:, None] * np.einsum("nij,nj->ni", gamma[1:] - gamma[:-1], df)) * dt[:, None])
        f_step = np.where(staircase[:, None], stairs, f_step)
    # sums over each interval from cumulative sums (exact to rounding for these sizes)
    cw = np.concatenate([np.zeros((1,) + w_step.shape[1:]), np.cumsum(w_step, axis=0)])
    cf = np.concatenate([np.zeros((1, 3)), np.cumsum(f_step, axis=0)])
    Y = P[stop] - P[start] + cw[stop] - cw[start]
    target = cf[stop] - cf[start]
    return IntegralRows(Y=Y, target=target, start=start, stop=stop)
