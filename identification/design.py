"""Experiment design: an exciting joint trajectory for identification.

A least-squares fit (:mod:`identification.least_squares`) is only as good as
the motion it is fed: the condition number of the column-scaled base
regressor says how unevenly the data excite the base parameters (the factor
by which relative torque errors can grow into relative parameter errors).
This module designs, by gradient through the same regressor code, a periodic
motion that a user can record in free air to identify the 15 free-air base
parameters (9 inertial, 6 friction) well.

Trajectory (the classic finite Fourier series of Swevers et al. 1997 and
Gautier's excitation), per joint j and with ``w = 2 pi / period``::

    q_j(t) = q0_j + sum_{k=1..K} a_jk sin(k w t) + b_jk cos(k w t)

with exact analytic ``qd`` and ``qdd``. It is periodic, so the samples of one
period (or of an integer number of periods) form a closed loop that can be
repeated and averaged. With ``start_at_rest`` the first harmonic is tied to
the others, ``a_j1 = -sum_k k a_jk`` and ``b_j1 = -sum_k k^2 b_jk`` (k >= 2),
so ``qd = qdd = 0`` at ``t = 0`` and at every multiple of the period: the
machine can start from standstill at ``q(0)`` and stop at the end.

Cost (dimensionless, minimised by optax Adam over ``q0``, ``a``, ``b``)::

    log cond(Y_b S) + penalty_weight * sum_samples sum_limits relu(margin - f)^2

``Y_b`` is the stacked base regressor ``(3 N, 15)``: the columns of the
free-air base parameters, chosen once, before the optimisation, by
:func:`identification.regressor.structural_base_parameters` (random states),
so the cost is a smooth function of the coefficients. ``S`` scales every
column to unit norm, which makes the number the same one
:func:`~identification.least_squares.fit_least_squares` reports
(``LSResult.condition_number``) for unit weights. The condition number comes
from the singular values (``jnp.linalg.svd``, differentiable where they are
distinct).

Limits, each as a normalised margin ``f`` per sample and joint or ram
(``f >= 0`` inside the limit, ``f >= margin`` inside the margin):

* joint angles: ``f = min(q - lower, upper - q) / (upper - lower)``;
* ram strokes (:func:`exdyn_jax.rams.ram_lengths`):
  ``f = min(L - length_min, length_max - L) / (length_max - length_min)``;
* ram forces ``F = Gamma(q)^-1 tau``, ``tau`` the free-air inverse dynamics of
  the given (nominal) machine: ``f = min(F / pull + 1, 1 - F / push)``, i.e.
  one minus the utilisation of the relief force on that side;
* optionally joint speeds: ``f = 1 - |qd| / speed_limit``.

The penalty is soft, so the optimiser may step slightly past the margin; the
result is the iterate with the lowest cost among those inside every physical
limit (``f >= 0`` at every sample), and :func:`check_design` verifies it.

Shapes: ``t`` ``(N,)`` s; ``q``, ``qd``, ``qdd``, ram lengths and forces
``(N, 3)`` (rad, rad/s, rad/s^2, m, N); coefficients ``(3, K)`` rad. Run in
float64 (``jax.config.update("jax_enable_x64", True)``).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from exdyn_jax.io import atomic_write_bytes, atomic_write_text
from exdyn_jax.pytree import pytree_dataclass, static_field
from exdyn_jax.machine import Machine
from exdyn_jax.messages import shown
from exdyn_jax.rams import ram_force_limits, ram_forces_for_torques, ram_lengths
from identification.regressor import (
    BaseParameters,
    parameter_vector,
    regressor,
    structural_base_parameters,
)

JOINT_LABELS = ("theta2", "theta3", "theta4")
RAM_LABELS = ("boom", "arm", "bucket")
LIMIT_GROUPS = ("joint", "stroke", "force", "speed")


class ExcitationError(ValueError):
    """A designed excitation breaks a limit; the message names the time and the joint or ram."""


# ----------------------------------------------------------------------------- the trajectory


@pytree_dataclass
class FourierTrajectory:
    """A periodic joint trajectory as a finite Fourier series.

    Attributes:
        q0: ``(3,)`` offsets, rad.
        a: ``(3, K)`` sine coefficients of harmonics 1..K, rad.
        b: ``(3, K)`` cosine coefficients of harmonics 1..K, rad.
        period: the period ``2 pi / w``, s (static: it is an option, not a
            design variable).
    """

    q0: Any
    a: Any
    b: Any
    period: float = static_field(default=10.0)

    @property
    def n_harmonics(self) -> int:
        """Number of harmonics ``K``."""
        return int(jnp.shape(self.a)[-1])


def evaluate_trajectory(traj: FourierTrajectory, t):
    """``(q, qd, qdd)`` of a Fourier trajectory at times ``t`` ``(N,)`` s.

    Returns three ``(N, 3)`` arrays (rad, rad/s, rad/s^2), differentiated
    analytically (exact, not finite differences).
    """
    t = jnp.asarray(t)
    k = jnp.arange(1, traj.n_harmonics + 1, dtype=t.dtype)
    wk = (2.0 * math.pi / traj.period) * k  # (K,) rad/s
    phase = t[:, None] * wk[None, :]  # (N, K)
    s, c = jnp.sin(phase), jnp.cos(phase)
    a, b = jnp.asarray(traj.a), jnp.asarray(traj.b)
    q = jnp.asarray(traj.q0)[None, :] + s @ a.T + c @ b.T
    qd = (c * wk) @ a.T - (s * wk) @ b.T
    qdd = -(s * wk**2) @ a.T - (c * wk**2) @ b.T
    return q, qd, qdd


def rest_constrained(traj: FourierTrajectory) -> FourierTrajectory:
    """The trajectory with its first harmonic set so that ``qd(0) = qdd(0) = 0``.

    ``qd(0) = w sum_k k a_k`` and ``qdd(0) = -w^2 sum_k k^2 b_k``, so
    ``a_1 = -sum_{k>=2} k a_k`` and ``b_1 = -sum_{k>=2} k^2 b_k``; the value
    ``traj`` holds in ``a[:, 0]``, ``b[:, 0]`` is ignored. Needs ``K >= 2``.
    """
    a, b = jnp.asarray(traj.a), jnp.asarray(traj.b)
    k = jnp.arange(2, traj.n_harmonics + 1, dtype=a.dtype)
    a = a.at[:, 0].set(-(a[:, 1:] @ k))
    b = b.at[:, 0].set(-(b[:, 1:] @ k**2))
    return dataclasses.replace(traj, a=a, b=b)


def sample_times(duration: float, sample_rate: float) -> np.ndarray:
    """``t = 0, 1/sample_rate, ..., duration`` ``(N,)`` s (both ends included).

    ``duration * sample_rate`` must be a whole number of samples (to 1e-9)."""
    n = duration * sample_rate
    if abs(n - round(n)) > 1e-9 * max(1.0, n):
        raise ValueError(f"duration, sample_rate: duration * sample_rate must be a whole number of samples, got {n}")
    return np.arange(round(n) + 1, dtype=np.float64) / sample_rate


# ----------------------------------------------------------------------------- the problem


@pytree_dataclass
class ExcitationProblem:
    """Everything the cost needs, as a pytree (see :func:`excitation_problem`).

    Attributes:
        machine: the nominal machine (kinematics, rams, limits; its inertial
            and friction values set the ram forces).
        theta: ``(21,)`` its parameter vector (soil entries zero), SI.
        t: ``(N,)`` sample times, s.
        lower, upper: ``(4, 3)`` physical limits of the four groups
            (:data:`LIMIT_GROUPS`: joint rad, stroke m, force N, speed rad/s).
        lower_scale, upper_scale: ``(4, 3)`` the sizes the margins are
            fractions of (ranges for joints and strokes, the pull / push
            limits for forces, the speed limit for speeds).
        active: ``(4, 3)`` 1.0 where a limit is imposed (speeds only when a
            speed limit is given), else 0.0.
        margin: the wanted normalised margin (fraction).
        penalty_weight: weight of the squared-hinge penalty.
        columns: indices into ``theta`` of the base-parameter columns (static).
        rest: whether :func:`rest_constrained` is applied (static).
    """

    machine: Machine
    theta: Any
    t: Any
    lower: Any
    upper: Any
    lower_scale: Any
    upper_scale: Any
    active: Any
    margin: Any
    penalty_weight: Any
    columns: tuple = static_field(default=())
    rest: bool = static_field(default=True)


def _limit_arrays(machine: Machine, speed_limit):
    jl = np.asarray(machine.joints.lower, np.float64), np.asarray(machine.joints.upper, np.float64)
    sl = np.asarray(machine.rams.length_min, np.float64), np.asarray(machine.rams.length_max, np.float64)
    f_lo, f_hi = (np.asarray(x, np.float64) for x in ram_force_limits(machine))
    if speed_limit is None:
        speed = np.ones(3)
        speed_on = np.zeros(3)
    else:
        speed = np.broadcast_to(np.asarray(speed_limit, np.float64), (3,)).copy()
        speed_on = np.ones(3)
    lower = np.stack([jl[0], sl[0], f_lo, -speed])
    upper = np.stack([jl[1], sl[1], f_hi, speed])
    lower_scale = np.stack([jl[1] - jl[0], sl[1] - sl[0], -f_lo, speed])
    upper_scale = np.stack([jl[1] - jl[0], sl[1] - sl[0], f_hi, speed])
    active = np.stack([np.ones(3), np.ones(3), np.ones(3), speed_on])
    return lower, upper, lower_scale, upper_scale, active


def excitation_problem(
    machine: Machine,
    t,
    base: BaseParameters,
    *,
    margin: float = 0.05,
    speed_limit=None,
    penalty_weight: float = 100.0,
    rest: bool = True,
) -> ExcitationProblem:
    """Build the :class:`ExcitationProblem` for sample times ``t`` ``(N,)`` s
    and the base-parameter columns ``base.independent`` (free air)."""
    lower, upper, ls, us, active = _limit_arrays(machine, speed_limit)
    dtype = jnp.result_type(float)
    return ExcitationProblem(
        machine=machine,
        theta=jnp.asarray(parameter_vector(machine), dtype),
        t=jnp.asarray(t, dtype),
        lower=jnp.asarray(lower, dtype),
        upper=jnp.asarray(upper, dtype),
        lower_scale=jnp.asarray(ls, dtype),
        upper_scale=jnp.asarray(us, dtype),
        active=jnp.asarray(active, dtype),
        margin=jnp.asarray(margin, dtype),
        penalty_weight=jnp.asarray(penalty_weight, dtype),
        columns=tuple(int(c) for c in base.independent),
        rest=bool(rest),
    )


@pytree_dataclass
class ExcitationSignals:
    """What a trajectory makes the machine do at the samples (``(N, 3)`` each).

    Attributes:
        q, qd, qdd: joint motion, rad, rad/s, rad/s^2.
        torques: ``Y theta``, the free-air joint torques the rams supply, N m.
        ram_lengths: pin-to-pin lengths, m.
        ram_forces: ``Gamma^-1 torques``, N (positive extends).
        regressor: ``(N, 3, 21)`` the full regressor.
        fractions: ``(N, 4, 3)`` normalised margins ``f`` per limit group
            (:data:`LIMIT_GROUPS`); ``+inf`` where a group is not imposed.
    """

    q: Any
    qd: Any
    qdd: Any
    torques: Any
    ram_lengths: Any
    ram_forces: Any
    regressor: Any
    fractions: Any


def excitation_signals(problem: ExcitationProblem, traj: FourierTrajectory) -> ExcitationSignals:
    """Motion, regressor, ram lengths and forces and the limit margins of
    ``traj`` at ``problem.t`` (pure; jit- and grad-friendly)."""
    if problem.rest:
        traj = rest_constrained(traj)
    machine = problem.machine
    q, qd, qdd = evaluate_trajectory(traj, problem.t)
    Y = jax.vmap(lambda a, b, c: regressor(machine, a, b, c))(q, qd, qdd)  # (N, 3, 21)
    tau = Y @ problem.theta  # exact: the torque is linear in theta
    L = jax.vmap(lambda qq: ram_lengths(machine, qq))(q)
    F = jax.vmap(lambda qq, tt: ram_forces_for_torques(machine, qq, tt))(q, tau)
    x = jnp.stack([q, L, F, qd], axis=1)  # (N, 4, 3)
    frac = jnp.minimum((x - problem.lower) / problem.lower_scale, (problem.upper - x) / problem.upper_scale)
    frac = jnp.where(problem.active > 0, frac, jnp.inf)
    return ExcitationSignals(q, qd, qdd, tau, L, F, Y, frac)


def scaled_singular_values(problem: ExcitationProblem, Y):
    """Singular values ``(r,)`` (descending) of the base columns of a regressor
    ``(N, 3, 21)``, stacked to ``(3 N, r)`` and scaled to unit column norm."""
    Yb = Y.reshape(-1, Y.shape[-1])[:, jnp.asarray(problem.columns)]
    Yb = Yb / jnp.linalg.norm(Yb, axis=0)
    return jnp.linalg.svd(Yb, compute_uv=False)


def design_terms(problem: ExcitationProblem, traj: FourierTrajectory):
    """The parts of the cost: ``(log_cond, penalty, worst_fraction)``.

    ``log_cond``: natural log of the condition number of the column-scaled
    base regressor. ``penalty``: ``penalty_weight * sum relu(margin - f)^2``
    over samples and active limits. ``worst_fraction``: the smallest ``f`` over
    samples and limits (>= 0: inside every physical limit).
    """
    sig = excitation_signals(problem, traj)
    s = scaled_singular_values(problem, sig.regressor)
    log_cond = jnp.log(s[0]) - jnp.log(s[-1])
    # an inactive limit reads as exactly at the margin: no penalty, and no inf
    # enters the arithmetic (its gradient would be NaN)
    short = jax.nn.relu(problem.margin - jnp.where(problem.active > 0, sig.fractions, problem.margin))
    penalty = problem.penalty_weight * jnp.sum(short**2)
    return log_cond, penalty, jnp.min(sig.fractions)


def design_loss(problem: ExcitationProblem, traj: FourierTrajectory):
    """The cost minimised by :func:`design_excitation`: ``log_cond + penalty``."""
    log_cond, penalty, _ = design_terms(problem, traj)
    return log_cond + penalty


@jax.jit
def condition_number(problem: ExcitationProblem, traj: FourierTrajectory):
    """Condition number of the column-scaled base regressor of ``traj``."""
    s = scaled_singular_values(problem, excitation_signals(problem, traj).regressor)
    return s[0] / s[-1]


_signals = jax.jit(excitation_signals)


def _worst_fraction(problem: ExcitationProblem, traj: FourierTrajectory) -> float:
    # one compiled function (_signals) serves the starts and the result
    return float(np.min(np.asarray(_signals(problem, traj).fractions)))


def _scaled_singular_values_np(columns, Y) -> np.ndarray:
    Yb = np.asarray(Y).reshape(-1, np.shape(Y)[-1])[:, list(columns)]
    return np.linalg.svd(Yb / np.linalg.norm(Yb, axis=0), compute_uv=False)


# ----------------------------------------------------------------------------- the optimisation


@functools.partial(jax.jit, static_argnames=("steps",))
def _optimise(problem: ExcitationProblem, traj0: FourierTrajectory, learning_rate, *, steps: int):
    """Adam on ``design_loss`` from ``traj0``, keeping the best iterate inside
    every physical limit. Returns ``(best, best_loss, best_step, loss_hist, logcond_hist)``."""
    # cosine decay to 1 % of the step: Adam's steps shrink as it nears the
    # optimum instead of circling it at the full step length
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps, alpha=0.01))

    def loss_aux(tr):
        log_cond, penalty, worst = design_terms(problem, tr)
        return log_cond + penalty, (log_cond, worst)

    value_and_grad = jax.value_and_grad(loss_aux, has_aux=True)

    def step(carry, k):
        tr, state, best, best_loss, best_step = carry
        (loss, (log_cond, worst)), grad = value_and_grad(tr)
        better = (worst >= 0.0) & (loss < best_loss)
        best = jax.tree_util.tree_map(lambda new, old: jnp.where(better, new, old), tr, best)
        best_loss = jnp.where(better, loss, best_loss)
        best_step = jnp.where(better, k, best_step)
        updates, state = opt.update(grad, state, tr)
        return (optax.apply_updates(tr, updates), state, best, best_loss, best_step), (loss, log_cond)

    inf = jnp.asarray(jnp.inf, problem.t.dtype)
    init = (traj0, opt.init(traj0), traj0, inf, jnp.asarray(-1))
    (_, _, best, best_loss, best_step), (losses, log_conds) = jax.lax.scan(step, init, jnp.arange(steps))
    return best, best_loss, best_step, losses, log_conds


def _random_start(problem: ExcitationProblem, machine: Machine, n_harmonics: int, period: float, rng, margin: float):
    """A feasible random start: offsets at the middle of the joint ranges,
    coefficients falling off as 1 / k (so the accelerations stay moderate),
    scaled to 30 % of each joint's half-range and halved until every sample
    is inside the margin."""
    lo, hi = np.asarray(machine.joints.lower, np.float64), np.asarray(machine.joints.upper, np.float64)
    k = np.arange(1, n_harmonics + 1)
    a = rng.uniform(-1.0, 1.0, (3, n_harmonics)) / k
    b = rng.uniform(-1.0, 1.0, (3, n_harmonics)) / k
    traj = FourierTrajectory(q0=0.5 * (lo + hi), a=a, b=b, period=period)
    if problem.rest:
        traj = rest_constrained(traj)
    q = np.asarray(evaluate_trajectory(traj, problem.t)[0])
    excursion = np.max(np.abs(q - traj.q0), axis=0)
    scale = 0.3 * 0.5 * (hi - lo) / np.where(excursion > 0, excursion, 1.0)
    a, b = np.asarray(traj.a) * scale[:, None], np.asarray(traj.b) * scale[:, None]
    for _ in range(30):
        traj = FourierTrajectory(q0=0.5 * (lo + hi), a=a, b=b, period=period)
        worst = _worst_fraction(problem, traj)
        if worst >= margin:
            return traj
        a, b = 0.5 * a, 0.5 * b
    raise ValueError(
        f"margin: no start found inside the limits with margin {margin} (the machine cannot even hold still "
        f"at the middle of its joint ranges within them; worst normalised margin {worst:.3g})"
    )


def _initial_start(problem: ExcitationProblem, initial, n_harmonics: int, period: float) -> FourierTrajectory:
    if not isinstance(initial, FourierTrajectory):
        raise TypeError(f"initial: expected a FourierTrajectory, got {type(initial).__name__}")
    shape = (3, n_harmonics)
    if np.shape(initial.q0) != (3,) or np.shape(initial.a) != shape or np.shape(initial.b) != shape:
        raise ValueError(
            f"initial: expected q0 (3,) and a, b {shape} (n_harmonics = {n_harmonics}), got "
            f"{np.shape(initial.q0)}, {np.shape(initial.a)}, {np.shape(initial.b)}"
        )
    if abs(float(initial.period) - period) > 1e-12 * period:
        raise ValueError(f"initial: its period {initial.period} s differs from the design's {period} s")
    traj = jax.tree_util.tree_map(lambda x: jnp.asarray(x, problem.t.dtype), initial)
    worst = _worst_fraction(problem, traj)
    if not worst >= 0.0:
        raise ValueError(f"initial: the trajectory leaves the limits (worst normalised margin {worst:.3g}); start inside them")
    return traj


# ----------------------------------------------------------------------------- the result


@dataclasses.dataclass(frozen=True)
class ExcitationDesign:
    """A designed excitation trajectory (numpy, SI units).

    Attributes:
        machine: the nominal machine it was designed for.
        trajectory: the :class:`FourierTrajectory` (first harmonic already
            tied when ``start_at_rest``).
        t: ``(N,)`` s. q, qd, qdd: ``(N, 3)`` rad, rad/s, rad/s^2.
        ram_lengths: ``(N, 3)`` m. ram_forces: ``(N, 3)`` N (free-air inverse
            dynamics of ``machine``). torques: ``(N, 3)`` N m.
        base: the free-air :class:`~identification.regressor.BaseParameters`
            whose columns the condition number is taken over.
        singular_values: ``(r,)`` of the column-scaled base regressor.
        condition_number: at the result. condition_number_start: at the
            (feasible) start of the chosen run.
        worst_margin: group (:data:`LIMIT_GROUPS`) -> ``(3,)`` smallest
            normalised margin ``f`` over the samples per joint / ram (NaN for
            a group not imposed). worst_margin_time: the same -> ``(3,)`` s.
        loss_history, log_condition_history: ``(steps,)`` cost and log
            condition number at every Adam step of the chosen run.
        best_step: the step whose iterate was kept.
        start_index: which of the random starts gave the result.
        options: the options it was designed with.
        elapsed_s: wall time of the design (compilation included), s.
    """

    machine: Machine
    trajectory: FourierTrajectory
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    ram_lengths: np.ndarray
    ram_forces: np.ndarray
    torques: np.ndarray
    base: BaseParameters
    singular_values: np.ndarray
    condition_number: float
    condition_number_start: float
    worst_margin: dict
    worst_margin_time: dict
    loss_history: np.ndarray
    log_condition_history: np.ndarray
    best_step: int
    start_index: int
    options: dict
    elapsed_s: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (NaN becomes ``None``)."""
        f = lambda x: None if not np.isfinite(x) else float(x)
        tr = self.trajectory
        labels = {"joint": JOINT_LABELS, "stroke": RAM_LABELS, "force": RAM_LABELS, "speed": JOINT_LABELS}
        return {
            "method": "fourier-excitation",
            "machine": self.machine.name,
            "condition_number_start": f(self.condition_number_start),
            "condition_number": f(self.condition_number),
            "improvement": f(self.condition_number_start / self.condition_number),
            "singular_values": [f(x) for x in self.singular_values],
            "base_parameters": list(self.base.names),
            "worst_margin": {
                g: {lab: {"fraction": f(v), "t_s": f(tt)} for lab, v, tt in zip(labels[g], self.worst_margin[g], self.worst_margin_time[g])}
                for g in LIMIT_GROUPS
            },
            "coefficients": {
                "period_s": float(tr.period),
                "q0_rad": [float(x) for x in np.asarray(tr.q0)],
                "sin_rad": np.asarray(tr.a).tolist(),
                "cos_rad": np.asarray(tr.b).tolist(),
            },
            "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.options.items()},
            "n_samples": int(self.t.shape[0]),
            "best_step": self.best_step,
            "start_index": self.start_index,
            "final_loss": f(self.loss_history[self.best_step]) if self.best_step >= 0 else None,
            "elapsed_s": self.elapsed_s,
        }


def _check_options(duration, sample_rate, n_harmonics, period, steps, learning_rate, margin, speed_limit, n_starts, penalty_weight, rest):
    def positive(name, value):
        if not (isinstance(value, (int, float, np.floating, np.integer)) and np.isfinite(value) and value > 0):
            raise ValueError(f"{name}: must be a positive finite number, got {shown(value)}")

    positive("duration", duration)
    positive("sample_rate", sample_rate)
    positive("learning_rate", learning_rate)
    positive("penalty_weight", penalty_weight)
    for name, value in (("n_harmonics", n_harmonics), ("steps", steps), ("n_starts", n_starts)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name}: must be a positive integer, got {shown(value)}")
    if rest and n_harmonics < 2:
        raise ValueError(f"n_harmonics: start_at_rest needs at least 2 harmonics, got {n_harmonics}")
    if not (isinstance(margin, (int, float, np.floating)) and 0.0 <= margin < 0.5):
        raise ValueError(f"margin: must be a fraction in [0, 0.5), got {shown(margin)}")
    if period is not None:
        positive("period", period)
        ratio = duration / period
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValueError(f"period: the duration {duration} s must hold a whole number of periods, got {ratio:.6g}")
    if speed_limit is not None:
        s = np.asarray(speed_limit, dtype=np.float64)
        if s.shape not in ((), (3,)) or not np.all(np.isfinite(s) & (s > 0)):
            raise ValueError(f"speed_limit: must be a positive number or (3,) per joint (rad/s), got {shown(speed_limit)}")
    n = duration * sample_rate
    if round(n) + 1 < 8:
        raise ValueError(f"duration, sample_rate: {round(n) + 1} samples are too few (at least 8: 3 N rows must exceed 15 columns)")


def design_excitation(
    machine: Machine,
    *,
    duration: float = 10.0,
    sample_rate: float = 100.0,
    n_harmonics: int = 5,
    period: float | None = None,
    steps: int = 1000,
    learning_rate: float = 0.002,
    seed: int = 0,
    margin: float = 0.05,
    speed_limit=None,
    start_at_rest: bool = True,
    n_starts: int = 1,
    penalty_weight: float = 100.0,
    base: BaseParameters | None = None,
    initial: FourierTrajectory | None = None,
    progress: Callable[[str], None] | None = None,
) -> ExcitationDesign:
    """Design an exciting periodic trajectory for free-air identification.

    Args:
        machine: the nominal machine: kinematics, rams and their limits, and
            the inertial and friction values that set the ram forces.
        duration: length of the record, s.
        sample_rate: samples per second, Hz (``duration * sample_rate``
            samples plus one: both ends are included).
        n_harmonics: harmonics ``K`` per joint.
        period: period of the Fourier series, s; ``None`` uses ``duration``.
            ``duration`` must hold a whole number of periods.
        steps: Adam steps per start.
        learning_rate: Adam step size (in rad: the coefficients' unit).
        seed: seed of the random starts.
        margin: normalised distance to keep from every limit (a fraction of
            the joint range, the stroke, the relief force on that side, the
            speed limit), in ``[0, 0.5)``; enforced by the penalty (soft).
        speed_limit: ``None``, or a joint speed limit (rad/s), scalar or ``(3,)``.
        start_at_rest: tie the first harmonic so that ``qd = qdd = 0`` at
            ``t = 0`` and at every multiple of the period (needs ``K >= 2``).
        n_starts: independent random starts (run one after the other); the
            best result is kept.
        penalty_weight: weight of the limit penalty.
        base: the base-parameter columns to condition; default
            :func:`~identification.regressor.structural_base_parameters` of the
            machine in free air (15 columns).
        initial: a trajectory to start the first run from instead of a random
            one (e.g. one a user already records); it must have ``K =
            n_harmonics``, the same period and every sample inside the physical
            limits. With ``start_at_rest`` its first harmonic is replaced.

    Returns:
        :class:`ExcitationDesign`, checked by :func:`check_design` (inside
        every physical limit at every sample).

        progress: called with a line of text at each stage (the optimiser's
            first run compiles it, which takes most of a first design's time).

    Errors for bad options are ``ValueError`` naming the option.
    """
    say = progress if progress is not None else (lambda msg: None)
    _check_options(duration, sample_rate, n_harmonics, period, steps, learning_rate, margin, speed_limit, n_starts, penalty_weight, start_at_rest)
    started = time.perf_counter()
    period = float(duration if period is None else period)
    t = sample_times(float(duration), float(sample_rate))
    if base is None:
        say("finding the base parameters of the machine")
        base = structural_base_parameters(machine)
    problem = excitation_problem(machine, t, base, margin=float(margin), speed_limit=speed_limit, penalty_weight=float(penalty_weight), rest=start_at_rest)
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(int(n_starts)):
        if i == 0 and initial is not None:
            traj0 = _initial_start(problem, initial, int(n_harmonics), period)
        else:
            traj0 = _random_start(problem, machine, int(n_harmonics), period, rng, float(margin))
        say(f"start {i + 1} of {n_starts}: {steps} Adam steps" + (" (compiling the design program first; cached for later runs "
                                                                 "of the same shapes)" if i == 0 else ""))
        best, best_loss, best_step, losses, log_conds = _optimise(problem, traj0, float(learning_rate), steps=int(steps))
        log_conds = np.asarray(log_conds)
        cond0 = float(np.exp(log_conds[0]))  # step 0 evaluates the start itself
        say(f"start {i + 1} of {n_starts}: condition number {cond0:.4g} at the start, "
            f"{float(np.exp(log_conds[best_step])) if best_step >= 0 else float('nan'):.4g} at the best step")
        runs.append((float(best_loss), i, best, int(best_step), cond0, np.asarray(losses), log_conds))
    feasible = [r for r in runs if r[3] >= 0]
    if not feasible:
        # cannot happen with a feasible start (step 0 is its own iterate), kept as a guard
        raise ExcitationError("design_excitation: no iterate stayed inside the limits")
    _, index, best, best_step, cond0, losses, log_conds = min(feasible, key=lambda r: r[0])
    say("checking the design against every limit")
    if problem.rest:
        best = rest_constrained(best)
    best = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), best)
    sig = _signals(problem, best)  # tying the first harmonic again changes nothing
    s = _scaled_singular_values_np(problem.columns, sig.regressor)
    frac = np.asarray(sig.fractions)  # (N, 4, 3)
    worst = {g: np.where(np.isinf(frac[:, i].min(axis=0)), np.nan, frac[:, i].min(axis=0)) for i, g in enumerate(LIMIT_GROUPS)}
    worst_t = {g: np.where(np.isnan(worst[g]), np.nan, t[np.argmin(frac[:, i], axis=0)]) for i, g in enumerate(LIMIT_GROUPS)}
    options = {
        "duration": float(duration), "sample_rate": float(sample_rate), "n_harmonics": int(n_harmonics),
        "period": period, "steps": int(steps), "learning_rate": float(learning_rate), "seed": int(seed),
        "margin": float(margin),
        "speed_limit": None if speed_limit is None else np.broadcast_to(np.asarray(speed_limit, np.float64), (3,)).tolist(),
        "start_at_rest": bool(start_at_rest), "n_starts": int(n_starts), "penalty_weight": float(penalty_weight),
    }
    design = ExcitationDesign(
        machine=machine,
        trajectory=best,
        t=t,
        q=np.asarray(sig.q),
        qd=np.asarray(sig.qd),
        qdd=np.asarray(sig.qdd),
        ram_lengths=np.asarray(sig.ram_lengths),
        ram_forces=np.asarray(sig.ram_forces),
        torques=np.asarray(sig.torques),
        base=base,
        singular_values=s,
        condition_number=float(s[0] / s[-1]),
        condition_number_start=cond0,
        worst_margin=worst,
        worst_margin_time=worst_t,
        loss_history=losses,
        log_condition_history=log_conds,
        best_step=best_step,
        start_index=index,
        options=options,
        elapsed_s=time.perf_counter() - started,
    )
    check_design(design)
    return design


# ----------------------------------------------------------------------------- checking and writing


def check_design(design: ExcitationDesign, *, margin: float = 0.0) -> ExcitationDesign:
    """Check that every sample of ``design`` is inside the machine's limits.

    Checks the joint angles, the ram lengths (strokes), the ram forces and,
    when the design had one, the speed limit, each shrunk by ``margin`` (the
    same normalised margin as :func:`design_excitation`; 0 checks the physical
    limits). Returns ``design`` or raises :class:`ExcitationError` naming the
    first offending time, the joint or ram and the limit.
    """
    m = design.machine
    speed = design.options.get("speed_limit")
    lower, upper, ls, us, active = _limit_arrays(m, speed)
    values = (design.q, design.ram_lengths, design.ram_forces, design.qd)
    rams = tuple(f"the {r} ram" for r in RAM_LABELS)
    what = (
        (tuple(f"angle {j}" for j in JOINT_LABELS), "rad", "lower limit", "upper limit"),
        (tuple(f"length of {r}" for r in rams), "m", "stroke limit length_min", "stroke limit length_max"),
        (tuple(f"force of {r}" for r in rams), "N", "pull limit", "push limit"),
        (tuple(f"speed of {j}" for j in JOINT_LABELS), "rad/s", "speed limit", "speed limit"),
    )
    for g, x in enumerate(values):
        if not active[g].any():
            continue
        x = np.asarray(x, np.float64)
        lo = lower[g] + margin * ls[g]
        hi = upper[g] - margin * us[g]
        bad = (x < lo) | (x > hi) | ~np.isfinite(x)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            subjects, unit, lo_name, hi_name = what[g]
            side, limit = (lo_name, lo[j]) if x[i, j] < lo[j] else (hi_name, hi[j])
            with_margin = f" less a margin of {margin:g}" if margin > 0 else ""
            raise ExcitationError(
                f"excitation: at t = {design.t[i]:.4f} s the {subjects[j]} is {x[i, j]:.6g} {unit}, "
                f"outside its {side}{with_margin} ({limit:.6g} {unit})"
            )
    return design


CSV_COLUMNS = (
    ("t",)
    + JOINT_LABELS
    + tuple(f"{j}_dot" for j in JOINT_LABELS)
    + tuple(f"{j}_ddot" for j in JOINT_LABELS)
    + tuple(f"L_{r}" for r in RAM_LABELS)
    + tuple(f"F_{r}" for r in RAM_LABELS)
)


def _figure_png(design: ExcitationDesign) -> bytes:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    m = design.machine
    t = design.t
    fig = Figure(figsize=(10.0, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 2, sharex=True)
    lo, hi = np.asarray(m.joints.lower), np.asarray(m.joints.upper)
    f_lo, f_hi = (np.asarray(x) / 1e3 for x in ram_force_limits(m))
    mg = design.options["margin"]
    for j in range(3):
        ax = axes[j, 0]
        ax.plot(t, design.q[:, j], color="tab:blue", lw=1.1)
        ax.axhline(lo[j], color="tab:red", ls="--", lw=1.0, label=f"limits {lo[j]:.2f} / {hi[j]:.2f} rad")
        ax.axhline(hi[j], color="tab:red", ls="--", lw=1.0)
        if mg > 0:
            span = hi[j] - lo[j]
            ax.axhspan(lo[j], lo[j] + mg * span, color="tab:red", alpha=0.08, lw=0)
            ax.axhspan(hi[j] - mg * span, hi[j], color="tab:red", alpha=0.08, lw=0)
        ax.set_ylabel(f"{JOINT_LABELS[j]} (rad)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7)
        ax = axes[j, 1]
        ax.plot(t, design.ram_forces[:, j] / 1e3, color="tab:blue", lw=1.1)
        ax.axhline(f_hi[j], color="tab:red", ls="--", lw=1.0, label=f"push {f_hi[j]:.0f} kN")
        ax.axhline(f_lo[j], color="tab:purple", ls="--", lw=1.0, label=f"pull {-f_lo[j]:.0f} kN")
        ax.set_ylim(1.15 * f_lo[j], 1.15 * f_hi[j])
        ax.set_ylabel(f"{RAM_LABELS[j]} ram force (kN)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7, ncol=2)
    axes[0, 0].set_title("joint angles (margin shaded)")
    axes[0, 1].set_title("ram forces in free air (positive extends)")
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    fig.suptitle(
        f"excitation: condition number {design.condition_number_start:.4g} at the start, "
        f"{design.condition_number:.4g} designed", fontsize=10,
    )
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    return buf.getvalue()


def edge_path(design: ExcitationDesign) -> np.ndarray:
    """The design as a bucket-edge path ``(N, 4)``: ``t, x, z, phi`` (s, m, m,
    rad; ``phi = theta2 + theta3 + theta4``), the waypoint format of
    ``exdyn dig --waypoints``, so that the closed loop can be made to follow
    (and record) it in simulation. The edge may pass below the ground line:
    run it with ``--soil none``."""
    from exdyn_jax.kinematics import tip_position

    q = jnp.asarray(design.q)
    xz = np.asarray(jax.vmap(lambda qq: tip_position(design.machine, qq))(q))
    return np.column_stack([design.t, xz[:, 0], xz[:, 1], np.asarray(design.q).sum(axis=1)])


def write_excitation(design: ExcitationDesign, out_dir: str | os.PathLike) -> dict[str, Path]:
    """Write ``excitation.csv``, ``excitation.json``, ``excitation.png`` and
    ``excitation_path.csv`` (:func:`edge_path`) into ``out_dir`` (created if
    needed), each atomically.

    The CSV has one row per sample and the columns :data:`CSV_COLUMNS` (s, rad,
    rad/s, rad/s^2, m, N); the JSON :meth:`ExcitationDesign.as_dict` (condition
    numbers, options, worst margins, coefficients); the PNG the joint angles and
    ram forces against time with their limits. Returns ``{"csv", "json",
    "png", "path"}`` -> path.
    """
    check_design(design)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir: {out} exists and is not a folder")
    data = np.column_stack([design.t, design.q, design.qd, design.qdd, design.ram_lengths, design.ram_forces])
    buf = io.StringIO()
    buf.write(",".join(CSV_COLUMNS) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.17g")
    paths = {"csv": out / "excitation.csv", "json": out / "excitation.json", "png": out / "excitation.png"}
    atomic_write_text(paths["csv"], buf.getvalue())
    atomic_write_text(paths["json"], json.dumps(design.as_dict(), indent=2) + "\n")
    atomic_write_bytes(paths["png"], _figure_png(design))
    path_buf = io.StringIO()
    path_buf.write("t,x,z,phi\n")
    np.savetxt(path_buf, edge_path(design), delimiter=",", fmt="%.17g")
    paths["path"] = out / "excitation_path.csv"
    atomic_write_text(paths["path"], path_buf.getvalue())
    return paths


__all__ = [
    "CSV_COLUMNS",
    "LIMIT_GROUPS",
    "ExcitationDesign",
    "ExcitationError",
    "ExcitationProblem",
    "ExcitationSignals",
    "FourierTrajectory",
    "check_design",
    "condition_number",
    "design_excitation",
    "design_loss",
    "design_terms",
    "edge_path",
    "evaluate_trajectory",
    "excitation_problem",
    "excitation_signals",
    "rest_constrained",
    "sample_times",
    "scaled_singular_values",
    "write_excitation",
]
