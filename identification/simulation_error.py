"""The simulation-error fit by multiple shooting (estimator c).

For data whose accelerations are too noisy for the regressor fits (a, b),
this module compares *angles*: the open-loop rollout of the model
(:func:`exdyn_jax.simulation.rollout`, the simulator's own RK4), driven by the
recorded ram forces, against the measured joint angles. The recorded digs are
cut into windows (:func:`identification.data.split_windows`); every window is
simulated from its own initial state, and the states at the window boundaries
are tied together by continuity rows (multiple shooting), so that an error in
the start values or the parameters cannot grow over the whole log.

Unknowns ``x``:

* the fitted physical constants ``z`` of :mod:`identification.equation_error`
  (log of the positive constants, the centre-of-mass angles free; groups
  ``"inertial"``, ``"friction"``, ``"soil"``);
* sensor terms (any of :data:`SENSOR_TERMS`): encoder zero offsets ``(3,)``
  rad (added to the simulated angles before they are compared with the
  measured ones), per-ram force gain ``(3,)`` and bias ``(3,)`` N (the force
  that drives the rollout is ``gain * F_logged + bias``) and one delay ``d``
  (s) of the force channels behind the angle channels (the force applied at
  sample ``k`` is the logged force at ``t_k + d``, linearly interpolated
  between samples, so that the residual is differentiable in ``d``);
* per window ``w``: its initial state ``s_w = (q0, qd0, cut0)`` (``cut0``, the
  cut length ``sum(dx)`` of the soil model, only with a soil).

Residual rows (all dimensionless):

* data: ``(q_sim + offset - q_measured) / angle_noise`` at every sample of
  every window, its first sample included;
* continuity: ``continuity_weight * c * (end state of window w - s_{w+1})`` for
  consecutive windows of one log, with ``c = [1/angle_noise (3), T/angle_noise
  (3), 1/(angle_noise * 1 m)]`` (``T`` the window length: a rate error ``dqd``
  moves the angles by about ``T dqd`` over a window);
* pin: the cut length at the start of each log's first window is the log's
  (``Windows.cut_length[w, 0]``, normally 0: the log starts with an empty
  bucket), held by one row of the same weight; the cut length at the other
  window starts is an unknown tied by continuity (the cut length a log carries
  is integrated from smoothed angles with the log's contact, not the
  simulator's state, and serves only as the start value);
* priors ``sqrt(prior_weight) (z - z0) / s`` as in the equation-error fit.

Start values: the nominal machine and soil, sensors neutral (offset 0, gain 1,
bias 0, delay 0), window states from the smoothed ``q``, ``qd`` and the cut
length of the log at each window start.

The solver (``solver=``, only ``"block"``): the project's Levenberg-Marquardt
(:mod:`exdyn_jax.levenberg_marquardt`) with the block solve of multiple
shooting (:class:`identification.block_normal.BlockSolve`). Each window's rows
depend only on its own state and the shared parameters, so the Jacobian is
``jax.jvp``-pushed per window (``n_p + n_s`` directions instead of ``n_p + W
n_s``), the normal equations are assembled in block form, damped by
Marquardt's diagonal and solved by eliminating the window states (a block
Cholesky sweep) before the small Schur complement of the parameters, all in
one jit-compiled ``lax.while_loop``.

Uncertainty (Gauss-Newton at the optimum, marginal over the window states):
the parameter columns of the Jacobian are projected off the window-state
columns (``J_p - J_s X``, ``X`` the least-squares fit of ``J_p`` by ``J_s``
from the block normal equations, refined once), which makes the
normal matrix of the projection the Schur complement; it goes through the
equation-error fit's own statistics (column scaling, SVD, ``rtol`` cut,
``sigma^2`` from the data residual over its degrees of freedom
``rows - (window unknowns - continuity rows) - rank``) and plain statements of
the undetermined directions.

Enable float64 (``jax.config.update("jax_enable_x64", True)``) before calling.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.levenberg_marquardt import LMOptions, LMState, advance, init
from exdyn_jax.pytree import pytree_dataclass, static_field
from exdyn_jax.machine import Machine
from exdyn_jax.messages import shown
from exdyn_jax.names import JOINT_NAMES
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.simulation import rollout
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from exdyn_jax.xla_options import BATCH_COMPILER_OPTIONS
from identification import background_compile
from identification.block_normal import BlockNormal, BlockSolve, tridiagonal_solve
from identification.data import DigLog, Windows, split_windows
from identification.options import FORCE_HOLDS, SOLVERS, Prior, Shooting, Solver
from identification.equation_error import (
    IS_LOG,
    N_PHYSICAL,
    PHYSICAL_NAMES,
    PHYSICAL_UNITS,
    _describe_direction,
    _fit_indices,
    _prior_widths,
    _uncertainty,
    machine_with_physical,
    physical_values,
    soil_with_physical,
    to_physical,
    unconstrained_names,
)
from identification.progress import (
    FitProgress,
    ProgressFn,
    run_in_blocks,
)
from identification.regressor import LINK_LABELS, parameter_vector

# The three stages of the fit, as named in the progress reports.
STAGES = ("window states", "all unknowns, soft continuity", "all unknowns, full continuity")

SENSOR_TERMS = ("encoder_offset", "force_gain", "force_bias", "delay")
# The first two stages (window states; soft continuity) also stop when an
# accepted step lowers their cost by less than this fraction: with noisy forces
# they otherwise creep along a flat valley to their step limits, spending most
# of their steps on a negligible fraction of the cost, and the last stage
# finishes the job anyway (docs/identification-simulation.md, "Fewer
# evaluations").
SOFT_FTOL = 1e-5
# The last stage also stops when an accepted step lowered the cost by less than
# this fraction of it and the next step promises no more: with noisy logs it
# otherwise creeps on to its step limit while the estimates stay put. The
# tolerance is the loosest at which the stop leaves every determined constant
# well inside a fraction of its standard error of where the creep would have
# taken it, with about half the steps of a tighter one
# (docs/identification-simulation.md, "Fewer evaluations"). The predicted
# reduction is that of the damped step, and the damping shrinks after every
# good step, so a heavily damped early step does not end the fit.
FINAL_GTOL = 5e-6
# The same test when the forces' noise is modelled (``force_noise``): there
# the last stage creeps by moving the window states, not the shared unknowns,
# so its stop can be ten times looser: at this tolerance the base parameters end
# as close to the crept-on fit as at FINAL_GTOL, in fewer evaluations, while a
# looser one starts to move them by a visible part of their standard errors.
# Without the noise model the creep is real progress (this tolerance would
# stop that fit short of the cost it reaches), so FINAL_GTOL stays for it
# (docs/identification-simulation.md, "The last stage's stop", has the
# figures).
FINAL_GTOL_NOISE = 5e-5
_SENSOR_SIZES = {"encoder_offset": 3, "force_gain": 3, "force_bias": 3, "delay": 1}
_SENSOR_NAMES = {
    "encoder_offset": tuple(f"encoder_offset{i}" for i in LINK_LABELS),
    "force_gain": tuple(f"force_gain_{r}" for r in JOINT_NAMES),
    "force_bias": tuple(f"force_bias_{r}" for r in JOINT_NAMES),
    "delay": ("delay",),
}
_SENSOR_UNITS = {"encoder_offset": "rad", "force_gain": "-", "force_bias": "N", "delay": "s"}
# internal unit of an encoder offset (the unknowns are O(1) for the solver's damping)
_OFFSET_UNIT = 1e-3
# a parameter whose squared loading on the undetermined directions exceeds this
# gets an infinite standard error (as in equation_error)
_LOADING_TOL = 1e-6


def sensor_names(sensors: Sequence[str] = SENSOR_TERMS) -> tuple[str, ...]:
    """Names of the sensor unknowns of ``sensors`` (in :data:`SENSOR_TERMS` order),
    e.g. ``"encoder_offset2"``, ``"force_gain_boom"``, ``"delay"``."""
    return tuple(n for term in SENSOR_TERMS if term in sensors for n in _SENSOR_NAMES[term])


def sensor_units(sensors: Sequence[str] = SENSOR_TERMS) -> tuple[str, ...]:
    """Units of :func:`sensor_names` (rad, dimensionless, N, s)."""
    return tuple(_SENSOR_UNITS[term] for term in SENSOR_TERMS if term in sensors for _ in _SENSOR_NAMES[term])


# ----------------------------------------------------------------------------- the problem


@pytree_dataclass
class SimulationProblem:
    """Data and settings of one simulation-error fit (a pytree; build it with
    :func:`simulation_problem`). ``W`` windows of ``M`` samples; ``n_s`` = 7
    state entries per window with a soil (q, qd, cut), 6 without.

    Attributes:
        machine: the nominal machine (kinematics, rams, gravity, velocity scale).
        soil: the Alekseeva soil (scalar leaves) or None; contact: its
            :class:`~exdyn_jax.soil.SoilContact` or None.
        t: ``(W, M)`` s. q_measured: ``(W, M, 3)`` rad.
        weights: ``(W, M, 3)`` 1/rad, weights of the angle rows.
        forces: ``(W, M + 2 pad, 3)`` logged ram forces, N, padded by ``pad``
            samples each side (from the neighbouring windows of the same log,
            else the edge sample repeated) for the delay.
        states0: ``(W, n_s)`` start values of the window states.
        cut_start: ``(W,)`` the logs' cut length at the window starts, m.
        link: ``(W,)`` 1.0 where window ``w + 1`` continues window ``w``.
        first: ``(W,)`` 1.0 where a window starts its log: its cut length is
            pinned to the log's (a window that follows left-out windows
            starts a new chain of continuity, with its cut length free).
        defect_scale: ``(n_s,)`` weights of the continuity and pin rows, or
            ``(W, n_s)`` per window (with ``force_noise``: the smaller of the
            full weight and the defects' process-noise weight).
        force_scale: ``(3,)`` N, the internal unit of the force biases (RMS logged force).
        z0: ``(21,)`` unconstrained values of the given machine and soil: the
            prior centre, and the held (not fitted) entries.
        z_start: ``(21,)`` unconstrained start values (``z0`` unless a ``start`` is given).
        prior_precision: ``(21,)`` ``prior_weight / s^2`` (0 where no prior).
        dt: sample period, s.
        log_index, start: ``(W,)`` int, where each window comes from.
        window_geometry: ``(W, 4)`` the soil's ``b``, ``h``, ``V_b``,
            ``direction_offset`` in each window (its log's cut), or None.
        window_ground: ``(W,)`` the ground line of each window's log, m, or None.
        force_slope: ``(W, 2)`` per window, how its logged force drives the
            RK4 sub-steps (``force_hold``): the slope (1.0 interpolated
            linearly towards the next sample, 0.0 held over each sample
            period) and where in each sub-step the line is read (0.5 its
            middle for ``"linear"``, 0.0 its start for ``"linear-held"``).
        free: static, indices into ``z`` of the fitted physical entries.
        sensors: static, the fitted sensor terms (in :data:`SENSOR_TERMS` order).
        substeps: static, RK4 steps per sample period.
        pad: static, samples of force padding.
        whitened: static; True when ``weights`` is ``(W, 3 M, 3 M)``, each
            window's whitening matrix ``L^-1`` of its angle rows (``force_noise``),
            instead of ``(W, M, 3)`` per-sample weights.
    """

    machine: Machine
    soil: Any
    contact: Any
    t: Any
    q_measured: Any
    weights: Any
    forces: Any
    states0: Any
    cut_start: Any
    link: Any
    first: Any
    defect_scale: Any
    force_scale: Any
    z0: Any
    z_start: Any
    prior_precision: Any
    dt: Any
    log_index: Any
    start: Any
    window_geometry: Any
    window_ground: Any
    force_slope: Any
    free: tuple[int, ...] = static_field()
    sensors: tuple[str, ...] = static_field()
    substeps: int = static_field(default=1)
    pad: int = static_field(default=0)
    whitened: bool = static_field(default=False)

    @property
    def n_windows(self) -> int:
        return int(np.shape(self.q_measured)[0])

    @property
    def n_samples(self) -> int:
        """Samples per window ``M``."""
        return int(np.shape(self.q_measured)[1])

    @property
    def n_state(self) -> int:
        """State entries per window ``n_s``."""
        return 6 if self.soil is None else 7

    @property
    def n_sensor(self) -> int:
        return sum(_SENSOR_SIZES[t] for t in self.sensors)

    @property
    def n_parameters(self) -> int:
        """Shared unknowns ``n_p``: fitted physical entries, then sensor entries."""
        return len(self.free) + self.n_sensor

    @property
    def n_unknowns(self) -> int:
        return self.n_parameters + self.n_windows * self.n_state


def initial_unknowns(problem: SimulationProblem):
    """Start vector ``x0`` ``(n_p + W n_s,)``: ``z_start`` of the fitted entries,
    neutral sensors, the window start states."""
    z = jnp.asarray(problem.z_start)[jnp.asarray(problem.free, dtype=int)]
    return jnp.concatenate([z, jnp.zeros(problem.n_sensor, z.dtype), jnp.asarray(problem.states0).reshape(-1)])


def split_unknowns(problem: SimulationProblem, x):
    """``(z_free (k,), sensor (n_sensor,), states (W, n_s))`` from ``x``
    (sensor entries in internal units: offsets in mrad, gain - 1, bias over
    ``force_scale``, delay in samples)."""
    k, n_p = len(problem.free), problem.n_parameters
    return x[:k], x[k:n_p], x[n_p:].reshape(problem.n_windows, problem.n_state)


def sensor_values(problem: SimulationProblem, u) -> dict[str, Any]:
    """Physical sensor terms from the internal sensor entries ``u``:
    ``encoder_offset`` (3,) rad, ``force_gain`` (3,), ``force_bias`` (3,) N,
    ``delay`` () s; the terms not fitted are neutral."""
    dtype = jnp.result_type(float)
    out = {
        "encoder_offset": jnp.zeros(3, dtype), "force_gain": jnp.ones(3, dtype),
        "force_bias": jnp.zeros(3, dtype), "delay": jnp.zeros((), dtype),
    }
    i = 0
    for term in problem.sensors:
        n = _SENSOR_SIZES[term]
        v = u[i:i + n]
        if term == "encoder_offset":
            out[term] = _OFFSET_UNIT * v
        elif term == "force_gain":
            out[term] = 1.0 + v
        elif term == "force_bias":
            out[term] = problem.force_scale * v
        else:
            out[term] = problem.dt * v[0]
        i += n
    return out


def _sensor_unit_scale(problem: SimulationProblem) -> np.ndarray:
    """``(n_sensor,)`` physical units per internal unit (d physical / d u)."""
    parts = []
    for term in problem.sensors:
        if term == "encoder_offset":
            parts.append(np.full(3, _OFFSET_UNIT))
        elif term == "force_gain":
            parts.append(np.ones(3))
        elif term == "force_bias":
            parts.append(np.asarray(problem.force_scale, np.float64))
        else:
            parts.append(np.array([float(problem.dt)]))
    return np.concatenate(parts) if parts else np.zeros(0)


def _model(problem: SimulationProblem, z_free):
    z = jnp.asarray(problem.z0).at[jnp.asarray(problem.free, dtype=int)].set(z_free)
    p = to_physical(z)
    machine = machine_with_physical(problem.machine, p)
    soil = None if problem.soil is None else soil_with_physical(problem.soil, p)
    return machine, soil


def _driving_forces(problem: SimulationProblem, sens, forces_padded):
    """``(M, 3)`` forces that drive one window: delayed, gained, biased."""
    m, pad = problem.n_samples, problem.pad
    if "delay" in problem.sensors:
        shift = jnp.clip(sens["delay"] / problem.dt, -(pad - 1), pad - 1)  # samples
        i0 = jnp.floor(shift)
        frac = shift - i0
        base = pad + i0.astype(int)
        lo = jax.lax.dynamic_slice_in_dim(forces_padded, base, m, axis=0)
        hi = jax.lax.dynamic_slice_in_dim(forces_padded, base + 1, m, axis=0)
        f = (1.0 - frac) * lo + frac * hi
    else:
        f = forces_padded[pad:pad + m]
    return sens["force_gain"] * f + sens["force_bias"]


def _window_env(problem: SimulationProblem, soil, geometry, ground):
    """The soil and contact of one window: its log's cut geometry and ground line."""
    if soil is None:
        return None, None
    soil = dataclasses.replace(soil, b=geometry[0], h=geometry[1], V_b=geometry[2], direction_offset=geometry[3])
    return soil, dataclasses.replace(problem.contact, ground_height=ground)


def _window_run(problem: SimulationProblem, machine, soil, sens, state, forces_padded, geometry, ground, slope):
    """Predicted measured angles ``(M, 3)`` and end state ``(n_s,)`` of one window.

    The force of each sample period is the logged sample's, held (``slope``
    ``(0, 0)``), or interpolated linearly towards the next sample (``slope``
    ``(1, phase)``), read at ``phase`` of each RK4 sub-step (its middle, 0.5,
    or its start, 0)."""
    f = _driving_forces(problem, sens, forces_padded)
    cut0 = state[6] if soil is not None else 0.0
    soil, contact = _window_env(problem, soil, geometry, ground)
    s = problem.substeps
    # behind fusion barriers: vmapped over the windows (and the Jacobians'
    # directions), XLA:CPU would otherwise recompute the plant's shared values
    # in every fused kernel that reads them; the barriers materialise them once
    # per window, which costs less than the recomputation
    # (docs/identification-simulation.md, "The windows' rollouts behind fusion
    # barriers")
    traj = rollout(machine, state[:3], state[3:6], substep_forces(f, slope, s), problem.dt, soil, contact, cut0,
                   options=SimOptions.vmapped(substeps=s, fusion_barriers="full"))
    return traj.q + sens["encoder_offset"], _end_state(traj, soil is not None)


def _end_state(traj, with_soil: bool):
    """The last state ``(n_s,)`` of a rollout: angles, rates and, with a soil, the cut length."""
    return jnp.concatenate([traj.q[-1], traj.qd[-1]] + ([traj.cut[-1:]] if with_soil else []))


def _window_rows(problem: SimulationProblem, params, state, q_meas, weights, forces_padded, geometry, ground, slope):
    """Weighted angle rows ``(M * 3,)`` and end state ``(n_s,)`` of one window
    for the shared unknowns ``params`` ``(n_p,)``."""
    k = len(problem.free)
    machine, soil = _model(problem, params[:k])
    sens = sensor_values(problem, params[k:])
    q_pred, end = _window_run(problem, machine, soil, sens, state, forces_padded, geometry, ground, slope)
    if problem.whitened:  # weights: this window's L^-1 (3 M, 3 M)
        return weights @ (q_pred - q_meas).reshape(-1), end
    return (weights * (q_pred - q_meas)).reshape(-1), end


def _all_windows(problem: SimulationProblem, params, states):
    """Data rows ``(W, M * 3)`` and end states ``(W, n_s)``."""
    fun = functools.partial(_window_rows, problem, params)
    return jax.vmap(fun)(states, problem.q_measured, problem.weights, problem.forces, *_window_envs(problem))


def _window_envs(problem: SimulationProblem):
    """``(W, 4)`` geometry and ``(W,)`` ground lines (zeros without a soil), and
    the ``(W, 2)`` force slopes and phases."""
    w = problem.n_windows
    if problem.window_geometry is None:
        return jnp.zeros((w, 4)), jnp.zeros(w), problem.force_slope
    return problem.window_geometry, problem.window_ground, problem.force_slope


def _defect_scale(problem: SimulationProblem):
    """``(W, n_s)`` weights of each window's continuity rows (before ``link``)."""
    return jnp.broadcast_to(problem.defect_scale, (problem.n_windows, problem.n_state))


def _extra_rows(problem: SimulationProblem, params, states, ends):
    """Continuity ``(W n_s,)``, pin ``(W,)`` (with a soil) and prior ``(k,)`` rows."""
    nxt = jnp.roll(states, -1, axis=0)
    scale = _defect_scale(problem)
    cont = (problem.link[:, None] * scale * (ends - nxt)).reshape(-1)
    rows = [cont]
    if problem.soil is not None:
        rows.append(problem.first * scale[:, 6] * (states[:, 6] - problem.cut_start))
    free = jnp.asarray(problem.free, dtype=int)
    rows.append(jnp.sqrt(problem.prior_precision[free]) * (params[:len(problem.free)] - problem.z0[free]))
    return jnp.concatenate(rows)


def stacked_residual(problem: SimulationProblem, x):
    """All residual rows ``(W M 3 + W n_s [+ W] + k,)``: data rows (window-,
    then sample-major), continuity rows, pin rows (with a soil), prior rows.
    The fit minimises half its squared norm."""
    n_p = problem.n_parameters
    params, states = x[:n_p], x[n_p:].reshape(problem.n_windows, problem.n_state)
    data, ends = _all_windows(problem, params, states)
    return jnp.concatenate([data.reshape(-1), _extra_rows(problem, params, states, ends)])


def jacobian_sparsity(problem: SimulationProblem) -> np.ndarray:
    """Which entries of the Jacobian of :func:`stacked_residual` can be
    nonzero: ``(rows, n_p + W n_s)`` bool, rows in its order.

    A window's data rows depend on the shared unknowns and its own state; its
    continuity rows on those and the next window's state; its pin row on its
    own cut length; the prior rows on the fitted constants. For solvers that
    take the structure, such as ``scipy.optimize.least_squares(...,
    jac_sparsity=...)``, whose finite differences then perturb many window
    states at once."""
    n_p, n_s, w = problem.n_parameters, problem.n_state, problem.n_windows
    r, k = 3 * problem.n_samples, len(problem.free)
    n = n_p + w * n_s
    own = np.zeros((w, n), bool)  # per window: the shared unknowns and its own state
    own[:, :n_p] = True
    for i in range(w):
        own[i, n_p + i * n_s: n_p + (i + 1) * n_s] = True
    nxt = np.zeros((w, n), bool)
    nxt[:, n_p:] = np.roll(own[:, n_p:], n_s, axis=1)  # the next window's state (the last wraps, as the rows do)
    blocks = [np.repeat(own, r, axis=0), np.repeat(own | nxt, n_s, axis=0)]
    if problem.soil is not None:
        pin = np.zeros((w, n), bool)
        pin[np.arange(w), n_p + np.arange(w) * n_s + 6] = True
        blocks.append(pin)
    prior = np.zeros((k, n), bool)
    prior[np.arange(k), np.arange(k)] = True
    return np.concatenate(blocks + [prior])


def _cost(problem: SimulationProblem, x):
    r = stacked_residual(problem, x)
    return 0.5 * jnp.sum(r * r)


# The fit's programs below compute over all windows at once (vmapped), like the
# Monte-Carlo batch engine, and XLA:CPU's fusion emitters vectorise those wide
# kernels better than the older emitters that the exdyn commands pick for the
# single-trajectory programs: these programs run many times per fit, so their
# shorter run matters more than their somewhat longer compile
# (benchmarks/bench_block_normal.py --emitters; docs/benchmarks.md, "XLA:CPU
# options"). The force-noise weights, run once per fit, are the exception
# (see there).
_batch_jit = functools.partial(jax.jit, compiler_options=BATCH_COMPILER_OPTIONS)


# ----------------------------------------------------------------------------- block Jacobian

# Lanes (windows x tangent directions) that one batched kernel of the window
# Jacobians works on. The batch's temporaries must stay in the cores' L2
# caches: all windows in one kernel run slower than chunks of this size, with
# the same results to the bit, and chunk sizes within a factor of a few of it
# run alike (docs/identification-simulation.md, "The window programs").
CHUNK_LANES = 3072


def _vmap_in_chunks(fn, xs, lanes_per_item: int, chunk_lanes: int | None = None):
    """``jax.vmap(fn)(*xs)``, the items taken in equal chunks of about
    ``chunk_lanes / lanes_per_item`` (default :data:`CHUNK_LANES`; a
    ``lax.map`` over the chunks, each vmapped); the same results to the bit.
    The items are padded to a whole number of chunks by repeating the last
    one, and the padding is dropped."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    n_chunks = max(1, -(-(n * lanes_per_item) // (chunk_lanes or CHUNK_LANES)))
    if n_chunks == 1:
        return jax.vmap(fn)(*xs)
    size = -(-n // n_chunks)
    total = n_chunks * size

    def chunked(a):
        a = jnp.concatenate([a, jnp.broadcast_to(a[-1:], (total - n,) + a.shape[1:])])
        return a.reshape((n_chunks, size) + a.shape[1:])

    out = jax.lax.map(lambda c: jax.vmap(fn)(*c), jax.tree_util.tree_map(chunked, xs))
    return jax.tree_util.tree_map(lambda a: a.reshape((total,) + a.shape[2:])[:n], out)


def _window_blocks(problem: SimulationProblem, params, states, chunk_lanes: int | None = None):
    """Per window: rows ``(W, R)``, end ``(W, n_s)`` and their Jacobians
    ``(W, R + n_s, n_p + n_s)`` w.r.t. (shared unknowns, own state), by forward
    mode (one jvp per direction, vmapped; the windows in chunks, see
    :func:`_vmap_in_chunks`)."""
    n_p, n_s = problem.n_parameters, problem.n_state

    def one(state, q_meas, weights, forces_padded, geometry, ground, slope):
        def f(v):
            rows, end = _window_rows(problem, v[:n_p], v[n_p:], q_meas, weights, forces_padded, geometry, ground, slope)
            return jnp.concatenate([rows, end])

        v0 = jnp.concatenate([params, state])
        basis = jnp.eye(n_p + n_s, dtype=v0.dtype)
        out, jac = jax.vmap(lambda d: jax.jvp(f, (v0,), (d,)), out_axes=(None, 1))(basis)
        return out, jac

    xs = (states, problem.q_measured, problem.weights, problem.forces, *_window_envs(problem))
    out, jac = _vmap_in_chunks(one, xs, n_p + n_s, chunk_lanes)
    r = problem.n_samples * 3
    return out[:, :r], out[:, r:], jac


def _extra_jacobian(problem: SimulationProblem, jac_end):
    """Dense Jacobian ``(E, n_p + W n_s)`` of the continuity, pin and prior rows
    from the end-state blocks ``jac_end`` ``(W, n_s, n_p + n_s)``."""
    w, n_s, n_p, k = problem.n_windows, problem.n_state, problem.n_parameters, len(problem.free)
    dtype = jac_end.dtype
    scale = problem.link[:, None, None] * _defect_scale(problem)[:, :, None]  # (W, n_s, 1)
    cp = (scale * jac_end[:, :, :n_p]).reshape(w * n_s, n_p)
    own = scale * jac_end[:, :, n_p:]  # (W, n_s, n_s)
    nxt = -scale * jnp.eye(n_s, dtype=dtype)[None]  # d/ds_{w+1}
    eye_w = jnp.eye(w, dtype=dtype)
    cs = (jnp.einsum("wab,wv->wavb", own, eye_w) + jnp.einsum("wab,wv->wavb", nxt, jnp.eye(w, k=1, dtype=dtype)))
    blocks = [jnp.concatenate([cp, cs.reshape(w * n_s, w * n_s)], axis=1)]
    if problem.soil is not None:
        pin = jnp.zeros((w, n_p + w * n_s), dtype)
        cols = n_p + jnp.arange(w) * n_s + 6
        pin = pin.at[jnp.arange(w), cols].set(problem.first * _defect_scale(problem)[:, 6])
        blocks.append(pin)
    free = jnp.asarray(problem.free, dtype=int)
    prior = jnp.zeros((k, n_p + w * n_s), dtype).at[jnp.arange(k), jnp.arange(k)].set(jnp.sqrt(problem.prior_precision[free]))
    blocks.append(prior)
    return jnp.concatenate(blocks, axis=0)


def _assemble(problem: SimulationProblem, x, blocks):
    """``(H, g, cost)``: Gauss-Newton matrix ``J^T J`` ``(N, N)``, gradient
    ``J^T r`` and ``0.5 ||r||^2`` at ``x`` from its window ``blocks``."""
    n_p, n_s, w = problem.n_parameters, problem.n_state, problem.n_windows
    params, states = x[:n_p], x[n_p:].reshape(w, n_s)
    rows, ends, jac = blocks
    r_len = rows.shape[1]
    jr = jac[:, :r_len]  # (W, R, n_p + n_s)
    gram = jnp.einsum("wri,wrj->wij", jr, jr)  # (W, n_p + n_s, n_p + n_s)
    grad = jnp.einsum("wri,wr->wi", jr, rows)
    h_pp = gram[:, :n_p, :n_p].sum(0)
    h_ps = jnp.transpose(gram[:, :n_p, n_p:], (1, 0, 2)).reshape(n_p, w * n_s)
    h_ss = jnp.einsum("wab,wv->wavb", gram[:, n_p:, n_p:], jnp.eye(w, dtype=x.dtype)).reshape(w * n_s, w * n_s)
    H = jnp.block([[h_pp, h_ps], [h_ps.T, h_ss]])
    g = jnp.concatenate([grad[:, :n_p].sum(0), grad[:, n_p:].reshape(-1)])
    jx = _extra_jacobian(problem, jac[:, r_len:])
    rx = _extra_rows(problem, params, states, ends)
    cost = 0.5 * (jnp.sum(rows * rows) + jnp.sum(rx * rx))
    return H + jx.T @ jx, g + jx.T @ rx, cost


def _shift_prev(a):
    """Window ``w`` gets window ``w - 1``'s entry (zero for the first)."""
    return jnp.concatenate([jnp.zeros_like(a[:1]), a[:-1]])


def _shift_next(a):
    """Window ``w`` gets window ``w + 1``'s entry (zero for the last)."""
    return jnp.concatenate([a[1:], jnp.zeros_like(a[:1])])


def _continuity_weights(problem: SimulationProblem):
    """``(W, n_s)`` weights of each window's continuity rows ``scale * (end_w -
    s_{w+1})`` (zero where no window follows), and ``(W,)`` weights of the pin
    rows on the cut length (None without a soil)."""
    w = problem.n_windows
    defect = _defect_scale(problem)
    scale = problem.link[:, None] * defect * (jnp.arange(w) < w - 1)[:, None]
    c_pin = None if problem.soil is None else problem.first * defect[:, 6]
    return scale, c_pin


def _assemble_blocks(problem: SimulationProblem, x, blocks):
    """``(BlockNormal, cost)``: the Gauss-Newton matrix and gradient of
    :func:`_assemble` in block form (:mod:`identification.block_normal`),
    without ever forming the ``(W n_s)^2`` state block."""
    n_p, n_s, w = problem.n_parameters, problem.n_state, problem.n_windows
    k = len(problem.free)
    params, states = x[:n_p], x[n_p:].reshape(w, n_s)
    rows, ends, jac = blocks
    r_len = rows.shape[1]
    jr, je = jac[:, :r_len], jac[:, r_len:]  # data rows and end state against (p, s_w)
    gram = jnp.einsum("wri,wrj->wij", jr, jr)
    grad = jnp.einsum("wri,wr->wi", jr, rows)
    scale, c_pin = _continuity_weights(problem)
    rc = scale * (ends - _shift_next(states))  # continuity rows
    cp = scale[:, :, None] * je[:, :, :n_p]  # (W, n_s, n_p)
    cs = scale[:, :, None] * je[:, :, n_p:]  # (W, n_s, n_s) against s_w; against s_{w+1}: -diag(scale)
    hpp = gram[:, :n_p, :n_p].sum(0) + jnp.einsum("wsp,wsq->pq", cp, cp)
    hps = gram[:, :n_p, n_p:] + jnp.einsum("wsp,wst->wpt", cp, cs) - _shift_prev(cp * scale[:, :, None]).swapaxes(1, 2)
    hss = gram[:, n_p:, n_p:] + jnp.einsum("wsa,wsb->wab", cs, cs) + jax.vmap(jnp.diag)(_shift_prev(scale**2))
    hsn = -cs.swapaxes(1, 2) * scale[:, None, :]
    gp = grad[:, :n_p].sum(0) + jnp.einsum("wsp,ws->p", cp, rc)
    gs = grad[:, n_p:] + jnp.einsum("wsa,ws->wa", cs, rc) - _shift_prev(scale * rc)
    cost = jnp.sum(rows * rows) + jnp.sum(rc * rc)
    if c_pin is not None:  # pin rows on the cut length at each log's start
        r_pin = c_pin * (states[:, 6] - problem.cut_start)
        hss = hss.at[:, 6, 6].add(c_pin**2)
        gs = gs.at[:, 6].add(c_pin * r_pin)
        cost = cost + jnp.sum(r_pin * r_pin)
    free = jnp.asarray(problem.free, dtype=int)
    root = jnp.sqrt(problem.prior_precision[free])
    r_prior = root * (params[:k] - problem.z0[free])
    hpp = hpp.at[jnp.arange(k), jnp.arange(k)].add(root**2)
    gp = gp.at[:k].add(root * r_prior)
    cost = 0.5 * (cost + jnp.sum(r_prior * r_prior))
    return BlockNormal(hpp, hps, hss, hsn, gp, gs), cost


def _normal_equations(problem: SimulationProblem, x):
    """:func:`_assemble` at ``x`` (evaluating the window blocks)."""
    n_p = problem.n_parameters
    blocks = _window_blocks(problem, x[:n_p], x[n_p:].reshape(problem.n_windows, problem.n_state))
    return _assemble(problem, x, blocks)


def _run_block_lm(problem: SimulationProblem, x0, rtol, atol, max_step, states_only, *, max_steps: int,
                  progress: ProgressFn | None = None, stage: str = "Levenberg-Marquardt", ftol: float = 0.0,
                  gtol: float = 0.0, carry=None):
    """The shared Levenberg-Marquardt (:mod:`exdyn_jax.levenberg_marquardt`)
    on the block normal equations (:class:`~identification.block_normal.BlockSolve`).

    Its default rules: Marquardt's diagonal scaling, Nielsen's damping update
    (damping kept above 1e-9 so that the steps along directions the data
    barely see stay bounded), a trial taken when the cost fell by at least
    1e-4 of the predicted reduction. Every shared unknown moves by at most
    ``max_step`` per step (in ``z`` a factor e: a log-parameter the data push
    towards zero must not jump there in one step, where its column would
    vanish and it could never come back); the window states are not limited.
    ``states_only`` (a traced bool) holds the shared unknowns (fits the
    window states only). Each iteration evaluates the cost of one trial point
    (its rollouts alone); only a taken step's Jacobian blocks are pushed
    forward, so a rejected trial costs a primal rollout of every window,
    about a twentieth of an accepted one. Stops by the solver's tests with
    ``rtol``, ``atol``, ``ftol`` and ``gtol`` (0 disables the last two), or
    after ``max_steps`` evaluations.

    The loop (:func:`_lm_advance`) takes its step limit at run time, so one
    compiled program serves every stage and every ``max_steps``; with
    ``progress`` it runs in blocks of steps and reports a
    :class:`~identification.progress.FitProgress` named ``stage`` after each
    (:func:`identification.progress.run_in_blocks`).

    ``carry``: a loop state to go on from (``x0`` is then unused), such as
    :func:`_first_evaluation`'s on the same problem.

    Returns ``(x, evaluations, accepted, converged, cost, blocks)`` with
    ``blocks`` the window rows, end states and Jacobians at ``x``
    (:func:`_window_blocks`)."""
    if carry is None:
        carry = _lm_start(problem, jnp.asarray(x0))
    states_only = jnp.asarray(states_only)

    def advance_to(c, limit):
        return _lm_advance(problem, c, jnp.asarray(limit), rtol, atol, max_step, states_only, ftol, gtol)

    def status(c):
        return int(c.steps), float(c.cost), bool(c.done)

    c = run_in_blocks(advance_to, carry, max_steps=int(max_steps), status=status, stage=stage, progress=progress)
    return c.x, c.steps, c.accepted, c.converged, c.cost, c.aux


def _start_cost(problem: SimulationProblem, x0, rtol, atol, max_step):
    """The cost at ``x0`` alone (its windows' rollouts, no Jacobian), by the
    compiled loop: its first trial, flagged as a probe that takes no step."""
    carry = _lm_start(problem, jnp.asarray(x0))._replace(probe=jnp.asarray(True))
    return _lm_advance(problem, carry, jnp.asarray(1), rtol, atol, max_step, jnp.asarray(True), 0.0, 0.0).trial_cost


def _first_evaluation(problem: SimulationProblem, x0, rtol, atol, max_step):
    """The loop state after the first evaluation of the window-states stage
    (its cost, Jacobian blocks and first trial step) from ``x0``."""
    carry = _lm_start(problem, jnp.asarray(x0))
    return _lm_advance(problem, carry, jnp.asarray(1), rtol, atol, max_step, jnp.asarray(True), 0.0, 0.0)


@_batch_jit
def _lm_start(problem: SimulationProblem, x0) -> LMState:
    """The Levenberg-Marquardt loop state before the first evaluation."""
    n_p, dtype = problem.n_parameters, x0.dtype
    w, n_s = problem.n_windows, problem.n_state
    r = 3 * problem.n_samples
    zeros = lambda *shape: jnp.zeros(shape, dtype)
    # the shapes of _window_blocks' outputs, written out: tracing the window
    # Jacobians just to learn them costs seconds (docs/identification-
    # simulation.md, "The window programs")
    blocks = (zeros(w, r), zeros(w, n_s), zeros(w, r + n_s, n_p + n_s))
    normal = BlockNormal(jnp.eye(n_p, dtype=dtype), zeros(w, n_p, n_s), jnp.broadcast_to(jnp.eye(n_s, dtype=dtype), (w, n_s, n_s)),
                         zeros(w, n_s, n_s), zeros(n_p), zeros(w, n_s))
    return init(LMOptions(), x0, normal, blocks)


@_batch_jit
def _lm_advance(problem: SimulationProblem, carry: LMState, limit, rtol, atol, max_step, states_only, ftol=0.0, gtol=0.0):
    """Levenberg-Marquardt steps from ``carry`` until its counter reaches ``limit``
    or it stops (see :func:`_run_block_lm`). The normal equations stay in block
    form (:mod:`identification.block_normal`): each step costs ``O(W)`` in the
    number of windows, not ``O(W^3)``."""
    n_p, n = problem.n_parameters, carry.x.shape[0]
    w, n_s = problem.n_windows, problem.n_state
    shared = jnp.arange(n) < n_p
    options = LMOptions(rtol=rtol, atol=atol, ftol=ftol, gtol=gtol, max_step=jnp.where(shared, max_step, jnp.inf))

    def evaluate(x):
        blocks = _window_blocks(problem, x[:n_p], x[n_p:].reshape(w, n_s))
        normal, c = _assemble_blocks(problem, x, blocks)
        return normal, c, blocks

    return advance(options, BlockSolve(), functools.partial(_cost, problem), evaluate, carry, limit, held=shared & states_only)


def _compile_loop(problem: SimulationProblem):
    """Compile :func:`_lm_start` and :func:`_lm_advance` for problems shaped
    like ``problem``, by running the loop for no step (the argument types of
    :func:`_first_evaluation` and :func:`_run_block_lm`'s calls)."""
    carry = _lm_start(problem, initial_unknowns(problem))
    jax.block_until_ready(_lm_advance(problem, carry, jnp.asarray(0), 1.0, 1.0, 1.0, jnp.asarray(True), 0.0, 0.0))


def _loop_key(problem: SimulationProblem):
    return "simulation_error._lm_advance", background_compile.signature(problem)


def _loop_shaped(problem: SimulationProblem, whitened: bool) -> SimulationProblem:
    """``problem`` (before the force-noise weights) with the weights' shapes
    the fit will have: with ``whitened``, ``(W, 3 M, 3 M)`` whitening matrices
    and ``(W, n_s)`` continuity weights (zeros: only the shapes matter)."""
    if not whitened:
        return problem
    w, r, dtype = problem.n_windows, 3 * problem.n_samples, problem.states0.dtype
    return dataclasses.replace(problem, weights=jnp.zeros((w, r, r), dtype), defect_scale=jnp.zeros((w, problem.n_state), dtype),
                               whitened=True)


def precompile_simulation_fit(machine: Machine, logs_or_windows, **options):
    """Start compiling :func:`fit_simulation_error`'s loop in a
    background thread, and return at once.

    The loop's compilation is the largest single cost of a fit (figures in
    ``docs/identification-simulation.md``, "Compiling in the background").
    XLA compiles without holding the GIL, so started early, it runs beside the
    caller's own work: ``exdyn identify`` starts it before the least-squares
    fit that gives the simulation fit its start. A later
    :func:`fit_simulation_error` whose problem has the same shapes waits for
    it instead of compiling a copy; its values do not matter.

    Args:
        machine, logs_or_windows: as :func:`fit_simulation_error`'s.
        **options: its problem arguments (``soil``, ``contact``, ``fit``,
            ``sensors``, ``shooting``, ``prior``, ``force_noise``... as
            :func:`simulation_problem`); ``start`` is ignored.

    Returns:
        a :class:`concurrent.futures.Future` whose result is None. An error
        in the background is not raised: the fit then compiles for itself.
    """
    options = {k: v for k, v in options.items() if k != "start"}
    problem, _, force_noise = _unweighted_problem(machine, logs_or_windows, **options)
    return _start_loop_compilation(problem, force_noise is not None)


def _start_loop_compilation(problem: SimulationProblem, whitened: bool):
    shaped = _loop_shaped(problem, whitened)
    return background_compile.start(_loop_key(shaped), _compile_loop, shaped)


_blocks_jit = _batch_jit(_window_blocks)
_cost_jit = _batch_jit(_cost)
_extra_rows_jit = _batch_jit(_extra_rows)


@_batch_jit
def _predict(problem: SimulationProblem, x):
    z_free, u, states = split_unknowns(problem, x)
    machine, soil = _model(problem, z_free)
    sens = sensor_values(problem, u)
    run = lambda s, f, g, h, k: _window_run(problem, machine, soil, sens, s, f, g, h, k)
    return jax.vmap(run)(states, problem.forces, *_window_envs(problem))


# ----------------------------------------------------------------------------- building the problem


def _as_windows(logs_or_windows, window_s: float) -> Windows:
    """``logs_or_windows`` cut into windows of ``window_s`` (s, checked by :class:`Shooting`)."""
    if isinstance(logs_or_windows, Windows):
        return logs_or_windows
    if isinstance(logs_or_windows, DigLog):
        logs_or_windows = [logs_or_windows]
    if isinstance(logs_or_windows, (list, tuple)) and logs_or_windows and all(isinstance(g, DigLog) for g in logs_or_windows):
        return split_windows(list(logs_or_windows), float(window_s))
    raise TypeError(
        "logs_or_windows: expected a DigLog, a non-empty sequence of DigLog or a Windows "
        f"(identification.data), got {type(logs_or_windows).__name__}"
    )


def _links(win: Windows) -> tuple[np.ndarray, np.ndarray]:
    """``link[w]``: window ``w + 1`` continues ``w`` (same log, shared boundary
    sample); ``first[w]``: no window ends where ``w`` starts."""
    li, st = np.asarray(win.log_index), np.asarray(win.start)
    m = np.shape(win.q_measured)[1]
    link = np.zeros(li.shape[0])
    link[:-1] = (li[1:] == li[:-1]) & (st[1:] == st[:-1] + m - 1)
    first = np.ones(li.shape[0])
    first[1:] = 1.0 - link[:-1]
    return link, first


def _padded_forces(forces: np.ndarray, link: np.ndarray, first: np.ndarray, pad: int) -> np.ndarray:
    """``(W, M + 2 pad, 3)``: each window's forces with ``pad`` samples of its
    neighbours (same log), else its edge sample repeated."""
    if pad == 0:
        return forces
    w, m, _ = forces.shape
    left = np.repeat(forces[:, :1], pad, axis=1)
    right = np.repeat(forces[:, -1:], pad, axis=1)
    for i in range(w):
        if not first[i]:
            left[i] = forces[i - 1, m - 1 - pad:m - 1]
        if link[i]:
            right[i] = forces[i + 1, 1:1 + pad]
    return np.concatenate([left, forces, right], axis=1)


# (slope, phase) of each hold: see SimulationProblem.force_slope
_HOLD_SLOPES = {"zero-order": (0.0, 0.0), "linear": (1.0, 0.5), "linear-held": (1.0, 0.0)}


def hold_slope(hold: str) -> tuple[float, float]:
    """``(slope, phase)`` of a force hold of :data:`FORCE_HOLDS` (see
    :attr:`SimulationProblem.force_slope` and :func:`substep_forces`)."""
    if hold not in _HOLD_SLOPES:
        raise ValueError(f"force_hold: expected one of {FORCE_HOLDS}, got {hold!r}")
    return _HOLD_SLOPES[hold]


def substep_forces(f, slope, substeps: int):
    """The force of each RK4 sub-step, ``(M - 1, substeps, 3)``, from ``M``
    logged samples ``f`` ``(M, 3)`` and a hold's ``slope`` ``(slope, phase)``
    (:func:`hold_slope`): the sample's, or the line towards the next sample
    read at ``phase`` of each sub-step."""
    frac = (jnp.arange(substeps, dtype=f.dtype) + slope[1]) / substeps  # where each sub-step reads the line
    return f[:-1, None, :] + slope[0] * frac[None, :, None] * (f[1:] - f[:-1])[:, None, :]


def _force_slopes(force_hold, win: Windows) -> np.ndarray:
    """``(W, 2)`` each window's (slope, phase) from its log's ``force_hold``."""
    n_logs = int(np.max(win.log_index)) + 1
    holds = [force_hold] * n_logs if isinstance(force_hold, str) else list(force_hold)
    if len(holds) != n_logs:
        raise ValueError(f"force_hold: expected one of {FORCE_HOLDS} or one per log ({n_logs}), got {len(holds)}")
    for h in holds:
        if h not in FORCE_HOLDS:
            raise ValueError(f"force_hold: expected one of {FORCE_HOLDS}, got {h!r}")
    return np.asarray([_HOLD_SLOPES[h] for h in holds])[np.asarray(win.log_index)]


def _check_positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a positive number, got {shown(value)}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}: must be a positive number, got {shown(value)}")
    return v


def _sensor_terms(sensors) -> tuple[str, ...]:
    if isinstance(sensors, str):
        sensors = (sensors,)
    sensors = tuple(sensors)
    unknown = [s for s in sensors if s not in SENSOR_TERMS]
    if unknown:
        raise ValueError(f"sensors: expected a subset of {SENSOR_TERMS}, got {sensors!r}")
    return tuple(t for t in SENSOR_TERMS if t in sensors)


def simulation_problem(machine: Machine, logs_or_windows, **options) -> SimulationProblem:
    """Check the inputs and build the :class:`SimulationProblem` (keyword
    arguments as :func:`fit_simulation_error`: ``soil``, ``contact``,
    ``fit``, ``sensors``, ``angle_noise``, ``force_noise``, ``log_soils``,
    ``log_grounds``, ``start`` (one pair), ``shooting``, ``prior``)."""
    problem, noise_scale, force_noise = _unweighted_problem(machine, logs_or_windows, **options)
    return problem if force_noise is None else _with_force_noise(problem, force_noise, noise_scale)


def _unweighted_problem(
    machine: Machine,
    logs_or_windows,
    *,
    soil: AlekseevaSoil | None = None,
    contact: SoilContact | None = None,
    fit: Sequence[str] = ("inertial", "friction", "soil"),
    sensors: Sequence[str] = (),
    angle_noise=1e-4,
    force_noise: float | None = None,
    log_soils: Sequence[AlekseevaSoil | None] | None = None,
    log_grounds: Sequence[float] | None = None,
    start: tuple[Machine, AlekseevaSoil | None] | None = None,
    shooting: Shooting = Shooting(),
    prior: Prior = Prior(),
):
    """:func:`simulation_problem` before the force-noise weights: ``(problem,
    noise_scale, force_noise)``, the problem with per-sample angle weights, the
    ``(W, M + 2 pad, 3)`` force-noise scale, and the checked ``force_noise``."""
    if not isinstance(machine, Machine):
        raise TypeError(f"machine: expected an exdyn_jax Machine, got {type(machine).__name__}")
    if not isinstance(shooting, Shooting):
        raise TypeError(f"shooting: expected an identification.options.Shooting, got {type(shooting).__name__}")
    if not isinstance(prior, Prior):
        raise TypeError(f"prior: expected an identification.options.Prior, got {type(prior).__name__}")
    substeps = 1 if shooting.substeps is None else shooting.substeps
    force_hold = "zero-order" if shooting.force_hold is None else shooting.force_hold
    win = _as_windows(logs_or_windows, shooting.window_s)
    logs_given = None if isinstance(logs_or_windows, Windows) else (
        [logs_or_windows] if isinstance(logs_or_windows, DigLog) else list(logs_or_windows))
    if soil is not None:
        if not isinstance(soil, AlekseevaSoil):
            raise TypeError(f"soil: the simulation-error fit needs an AlekseevaSoil (or None), got {type(soil).__name__}")
        if contact is None:
            raise ValueError("contact: a SoilContact is required with a soil")
        for field in dataclasses.fields(soil):
            if np.shape(getattr(soil, field.name)) != ():
                raise ValueError(f"soil.{field.name}: must be a scalar (one soil for all windows), got shape {np.shape(getattr(soil, field.name))}")
        if not np.asarray(soil.N) > 0:
            raise ValueError(f"soil.N: must be positive (mu = (mu N) / N), got {soil.N}")
    elif contact is not None and not isinstance(contact, SoilContact):
        raise TypeError(f"contact: expected a SoilContact, got {type(contact).__name__}")
    fit = (fit,) if isinstance(fit, str) else tuple(fit)
    sensors = _sensor_terms(sensors)
    if fit:
        free = _fit_indices(fit, soil)
    elif sensors:
        free = ()
    else:
        raise ValueError("fit: empty, and no sensors to fit: nothing to estimate")
    continuity_weight = float(shooting.continuity_weight)
    if force_noise is not None:
        force_noise = _check_positive("force_noise", force_noise)
    noise = np.asarray(angle_noise, dtype=np.float64)
    if noise.shape not in ((), (3,)) or not np.all(np.isfinite(noise) & (noise > 0)):
        raise ValueError(f"angle_noise: must be a positive angle in rad, scalar or (3,), got {shown(angle_noise)}")
    noise = np.broadcast_to(noise, (3,))

    q_meas = np.asarray(win.q_measured, np.float64)
    w, m, _ = q_meas.shape
    dt = float(win.dt)
    if m < 3:
        raise ValueError(f"window_s: windows of {m} samples are too short (need at least 3)")
    pad = 0
    if "delay" in sensors:
        max_delay = float(shooting.max_delay)
        pad = math.ceil(max_delay / dt) + 1
        if pad > m - 2:
            raise ValueError(f"max_delay: {max_delay:g} s needs {pad} samples of padding, more than a window holds ({m} samples)")
    link, first = _links(win)
    forces = _padded_forces(np.asarray(win.ram_force, np.float64), link, first, pad)
    noise_scale = np.abs(np.asarray(win.ram_force, np.float64)) if win.force_noise_scale is None else win.force_noise_scale
    noise_scale = _padded_forces(np.asarray(noise_scale, np.float64), link, first, pad)
    force_rms = np.sqrt(np.mean(np.asarray(win.ram_force, np.float64) ** 2, axis=(0, 1)))
    force_scale = np.where(force_rms > 0, force_rms, 1.0)

    cut = np.zeros(w) if win.cut_length is None else np.asarray(win.cut_length, np.float64)[:, 0]
    states0 = [np.asarray(win.q, np.float64)[:, 0], np.asarray(win.qd, np.float64)[:, 0]]
    if soil is not None:
        states0.append(cut[:, None])
    states0 = np.concatenate(states0, axis=1)
    window_T = (m - 1) * dt
    scale = np.concatenate([1.0 / noise, window_T / noise] + ([[1.0 / noise.mean()]] if soil is not None else []))

    p0 = physical_values(machine, soil)
    for i in free:
        if IS_LOG[i] and not p0[i] > 0:
            raise ValueError(f"machine/soil: start value of {PHYSICAL_NAMES[i]} must be positive for the log parametrisation, got {p0[i]}")
    widths = _prior_widths(prior.width, free)
    z0 = np.where(IS_LOG, np.log(np.where(IS_LOG & (p0 > 0), p0, 1.0)), p0)
    z_start = z0
    if start is not None:
        z_start = _start_values(start, soil, free, z0)
    dtype = jnp.result_type(float)
    if dtype != jnp.float64:
        warnings.warn("fit_simulation_error: JAX is not in float64 (enable jax_enable_x64); accuracy is limited to float32", stacklevel=3)
    a = lambda v: jnp.asarray(v, dtype)
    window_geometry = window_ground = None
    if soil is not None:
        n_logs = int(np.max(win.log_index)) + 1
        if log_soils is not None and len(log_soils) != n_logs:
            raise ValueError(f"log_soils: expected one soil (or None) per log ({n_logs}), got {len(log_soils)}")
        if log_grounds is not None and len(log_grounds) != n_logs:
            raise ValueError(f"log_grounds: expected one ground height per log ({n_logs}), got {len(log_grounds)}")
        fields = ("b", "h", "V_b", "direction_offset")
        per_log = [[float(getattr(soil if (log_soils is None or log_soils[i] is None) else log_soils[i], f)) for f in fields]
                   for i in range(n_logs)]
        if log_grounds is not None:
            grounds = [float(g) for g in log_grounds]
        elif logs_given is not None:
            grounds = [float(log.contact.ground_height) for log in logs_given]
        else:
            grounds = [float(contact.ground_height)] * n_logs
        window_geometry = a(np.asarray(per_log)[np.asarray(win.log_index)])
        window_ground = a(np.asarray(grounds)[np.asarray(win.log_index)])
    problem = SimulationProblem(
        machine=machine, soil=soil, contact=contact if soil is not None else None,
        t=a(win.t), q_measured=a(q_meas), weights=a(np.broadcast_to(1.0 / noise, q_meas.shape)), forces=a(forces),
        states0=a(states0), cut_start=a(cut), link=a(link), first=a(first * (np.asarray(win.start) == 0)),
        defect_scale=a(continuity_weight * scale), force_scale=a(force_scale),
        z0=a(z0), z_start=a(z_start), prior_precision=a(prior.weight / widths**2), dt=a(dt),
        log_index=np.asarray(win.log_index), start=np.asarray(win.start),
        window_geometry=window_geometry, window_ground=window_ground,
        force_slope=a(_force_slopes(force_hold, win)),
        free=tuple(int(i) for i in free), sensors=sensors, substeps=int(substeps), pad=pad,
    )
    return problem, noise_scale, force_noise


def _force_sensitivity(problem: SimulationProblem, machine, soil, sens, state, forces_padded, geometry, ground, slope):
    """Jacobian ``(3 M + n_s, M + 2 pad, 3)`` of one window's predicted angles
    and end state (:func:`_window_run`) with respect to its logged forces.

    By the chain rule over the sample periods rather than by pushing every
    logged force forward through the whole window: along the window's rollout,
    each period's state-transition and input Jacobians (``x_{k+1}`` against
    ``x_k`` and the forces at both ends of the period: ``n_s + 6`` directions
    instead of ``3 (M + 2 pad)``) are composed by ``G_{k+1} = Phi_k G_k +
    B_k``. Each period is the same :func:`~exdyn_jax.simulation.rollout` as the
    window's, so the result is the forward-mode Jacobian of
    :func:`_window_run` to rounding (tested)."""
    m, n_s, s = problem.n_samples, problem.n_state, problem.substeps
    drive = functools.partial(_driving_forces, problem, sens)
    f = drive(forces_padded)  # (M, 3)
    drive_jac = jax.jacfwd(drive)(forces_padded).reshape(3 * m, -1)  # linear in the forces: cheap
    soil_w, contact_w = _window_env(problem, soil, geometry, ground)
    with_soil = soil is not None

    def period(v):  # v = (x_k, f_k, f_k+1) -> x_k+1
        x = v[:n_s]
        forces = substep_forces(v[n_s:].reshape(2, 3), slope, s)
        traj = rollout(machine, x[:3], x[3:6], forces, problem.dt, soil_w, contact_w, x[6] if with_soil else 0.0,
                       options=SimOptions.vmapped(substeps=s, fusion_barriers="full"))  # as the window's (one period: XLA folds the barrier's predicate)
        return _end_state(traj, with_soil)

    basis = jnp.eye(n_s + 6, dtype=f.dtype)

    def advance(carry, inputs):  # g: d x_k / d f, (n_s, M, 3)
        x, g = carry
        f_start, f_end, k = inputs
        v = jnp.concatenate([x, f_start, f_end])
        x_next, jac = jax.vmap(lambda d: jax.jvp(period, (v,), (d,)), out_axes=(None, 1))(basis)  # (n_s,), (n_s, n_s + 6)
        g = jnp.einsum("ij,jmc->imc", jac[:, :n_s], g).at[:, k].add(jac[:, n_s:n_s + 3]).at[:, k + 1].add(jac[:, n_s + 3:])
        return (x_next, g), g[:3]

    (_, g_end), g_angles = jax.lax.scan(advance, (state, jnp.zeros((n_s, m, 3), f.dtype)), (f[:-1], f[1:], jnp.arange(m - 1)))
    d_angles = jnp.concatenate([jnp.zeros((1, 3, m, 3), f.dtype), g_angles]).reshape(3 * m, 3 * m)  # the first sample is the state
    return (jnp.concatenate([d_angles, g_end.reshape(n_s, 3 * m)]) @ drive_jac).reshape(3 * m + n_s, *forces_padded.shape)


def _with_force_noise(problem: SimulationProblem, force_noise: float, noise_scale) -> SimulationProblem:
    """``problem`` with the weights of :func:`_force_noise_weights`."""
    dtype = problem.states0.dtype
    whiten, defect = _force_noise_weights(problem, jnp.asarray(force_noise, dtype), jnp.asarray(noise_scale, dtype))
    return dataclasses.replace(problem, weights=whiten, defect_scale=defect, whitened=True)


# Run once per fit, so compiled with the process's settings: its compile time
# counts more than its run, and the batch engine's options would save less run
# time than they add compile time (docs/identification-simulation.md, "The
# window programs").
@jax.jit
def _force_noise_weights(problem: SimulationProblem, force_noise, noise_scale):
    """Weights for logged forces with white noise of relative size ``force_noise``
    of ``noise_scale`` (``(W, M + 2 pad, 3)`` N: the forces' size, or for
    forces from chamber pressures :func:`exdyn_jax.records.pressure_force_scale`).

    Noise ``n`` on a window's forces moves its predicted angles by ``G n`` and
    its end state by ``H n`` (to first order; ``G``, ``H`` at the start values,
    :func:`_force_sensitivity`). So the angle rows have covariance ``C =
    diag(angle noise^2) + G S G^T`` (``S`` the forces' noise variances,
    ``(force_noise noise_scale)^2`` per sample and ram) and are whitened by
    ``L^-1``, ``L`` the Cholesky factor of ``C``; the continuity rows get ``1 /
    sqrt(diag(H S H^T))``, the process noise of the defects, where that is
    below their full weight. Returns the ``(W, 3 M, 3 M)`` whitening matrices
    and the ``(W, n_s)`` continuity weights. The noise of the sample two
    windows share, and the correlation of a window's angle rows with its
    defect, are left out."""
    machine, soil = _model(problem, problem.z_start[jnp.asarray(problem.free, dtype=int)])
    sens = sensor_values(problem, jnp.zeros(problem.n_sensor, problem.states0.dtype))

    sensitivity = functools.partial(_force_sensitivity, problem, machine, soil, sens)
    jac = jax.vmap(sensitivity)(problem.states0, problem.forces, *_window_envs(problem))
    w, r = problem.n_windows, 3 * problem.n_samples
    jac = jac.reshape(w, r + problem.n_state, -1)
    floor = 1e-6 * problem.force_scale  # a force logged as zero still has some noise
    sigma = force_noise * jnp.maximum(noise_scale, floor).reshape(w, -1)  # (W, (M + 2 pad) 3)
    g, h = jac[:, :r] * sigma[:, None, :], jac[:, r:] * sigma[:, None, :]
    angle_var = (1.0 / problem.weights**2).reshape(w, r)
    cov = jnp.einsum("wik,wjk->wij", g, g) + jax.vmap(jnp.diag)(angle_var)
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(r, dtype=cov.dtype), cov.shape)
    whiten = jax.scipy.linalg.solve_triangular(chol, eye, lower=True)
    defect_sd = jnp.sqrt(jnp.einsum("wik,wik->wi", h, h))
    return whiten, jnp.minimum(_defect_scale(problem), 1.0 / defect_sd)  # no spread (1 / 0 = inf): the full weight


def _start_values(start, soil, free, z0):
    """``z`` of ``start = (machine, soil)`` on the fitted entries, ``z0`` elsewhere."""
    if not (isinstance(start, tuple) and len(start) == 2 and isinstance(start[0], Machine)):
        raise TypeError(f"start: expected (Machine, AlekseevaSoil or None), got {type(start).__name__}")
    start_machine, start_soil = start
    if (start_soil is None) != (soil is None) or (start_soil is not None and not isinstance(start_soil, AlekseevaSoil)):
        raise TypeError("start: its soil must be an AlekseevaSoil when the fit has a soil, and None when it has not")
    if start_soil is not None:
        for field in dataclasses.fields(start_soil):
            if np.shape(getattr(start_soil, field.name)) != ():
                raise ValueError(f"start: soil.{field.name} must be a scalar, got shape {np.shape(getattr(start_soil, field.name))}")
    p = physical_values(start_machine, start_soil)
    z = np.array(z0, dtype=np.float64)
    for i in free:
        if IS_LOG[i] and not p[i] > 0:
            raise ValueError(f"start: {PHYSICAL_NAMES[i]} must be positive for the log parametrisation, got {p[i]}")
        z[i] = np.log(p[i]) if IS_LOG[i] else p[i]
    return z


# ----------------------------------------------------------------------------- uncertainty


def _statistics_key(problem: SimulationProblem):
    return "simulation_error._projected_rows", background_compile.signature(problem)


def _compile_statistics(problem: SimulationProblem):
    """Compile the end of the fit, :func:`_extra_rows` and
    :func:`_projected_rows`, for ``problem``'s shapes (they fill the jits'
    caches; the fit's calls later find them)."""
    w, n_s, n_p, r = problem.n_windows, problem.n_state, problem.n_parameters, 3 * problem.n_samples
    shaped = lambda *shape: jax.ShapeDtypeStruct(shape, problem.states0.dtype)
    _extra_rows_jit.lower(problem, shaped(n_p), shaped(w, n_s), shaped(w, n_s)).compile()
    blocks = (shaped(w, r), shaped(w, n_s), shaped(w, r + n_s, n_p + n_s))
    _projected_rows.lower(problem, blocks, shaped(n_p + w * n_s)).compile()


def _marginal_jacobian(problem: SimulationProblem, blocks, x):
    """The parameter columns of the full Jacobian projected off the window-state
    columns, ``(rows, n_p)`` (data rows, then continuity, pin and prior rows),
    and the data residual ``(W R,)``, from the window ``blocks`` at the solution ``x``."""
    background_compile.wait(_statistics_key(problem))
    red = _projected_rows(problem, tuple(jnp.asarray(b) for b in blocks), jnp.asarray(x))
    return np.asarray(red), np.asarray(blocks[0]).reshape(-1)


@_batch_jit
def _projected_rows(problem: SimulationProblem, blocks, x):
    """:func:`_marginal_jacobian`'s projection, in block form.

    ``X`` (``(W, n_s, n_p)``) is the least-squares fit of the parameter columns
    by the state columns, ``T X = C^T`` with ``T = J_s^T J_s`` the block
    tridiagonal state part of the normal matrix and ``C^T = J_s^T J_p``; the
    projected rows are ``J_p - J_s X``. ``T`` is scaled to unit diagonal (the
    continuity rows make it stiff), a state without any effect (zero
    diagonal) gets a unit pivot and so a zero row of ``X``, and rounds of
    iterative refinement make the projection exact to rounding.

    The cut lengths' diagonal gets a ridge of ``1e-14`` (in the unit-diagonal
    scaling), and the refinement runs six rounds. Where a stretch of linked
    windows starts after a left-out window (no pin row) or ends at one and
    lies in free air, or nearly so, its cut lengths act on nothing, or on
    almost nothing, and their common shift leaves ``T`` singular to rounding
    (pivots of -1e-16 and less were measured on the 60 s benchmark with its
    switching windows left out). Along such a direction ``C^T`` is as small,
    so leaving it out changes nothing; elsewhere the refinement removes the
    ridge's effect (the smallest other eigenvalues of the scaled ``T``
    measured were 1e-13: a factor 1e-2 per round)."""
    n_p = problem.n_parameters
    rows, _, jac = blocks
    r_len = rows.shape[1]
    A, B = jac[:, :r_len, n_p:], jac[:, :r_len, :n_p]  # data rows against s_w and p
    cs, cp = jac[:, r_len:, n_p:], jac[:, r_len:, :n_p]  # end state against s_w and p
    scale, c_pin = _continuity_weights(problem)
    cs, cp = scale[:, :, None] * cs, scale[:, :, None] * cp  # continuity rows; against s_{w+1}: -diag(scale)
    has_pin = c_pin is not None
    normal, _ = _assemble_blocks(problem, x, blocks)
    d = jnp.sqrt(jnp.diagonal(normal.hss, axis1=1, axis2=2))  # (W, n_s)
    unit = jnp.where(d > 0, d, 1.0)
    ridge = jnp.where(jnp.arange(d.shape[1]) == 6, 1e-14, 0.0) if problem.soil is not None else 0.0
    t_diag = normal.hss / (unit[:, :, None] * unit[:, None, :]) + jax.vmap(jnp.diag)(jnp.where(d > 0, ridge, 1.0))
    nxt_unit = jnp.concatenate([unit[1:], jnp.ones_like(unit[:1])])
    t_up = normal.hsn / (unit[:, :, None] * nxt_unit[:, None, :])

    def solve(rhs):  # T^{-1} rhs, rhs (W, n_s, n_p)
        return tridiagonal_solve(t_diag, t_up, rhs / unit[:, :, None]) / unit[:, :, None]

    def reduced(X):
        data = B - jnp.einsum("wra,wap->wrp", A, X)
        cont = cp - jnp.einsum("wsa,wap->wsp", cs, X) + scale[:, :, None] * _shift_next(X)
        pin = -c_pin[:, None] * X[:, 6, :] if has_pin else None
        return data, cont, pin

    def back(data, cont, pin):  # J_s^T (reduced rows)
        out = jnp.einsum("wra,wrp->wap", A, data) + jnp.einsum("wsa,wsp->wap", cs, cont) - _shift_prev(scale[:, :, None] * cont)
        if has_pin:
            out = out.at[:, 6, :].add(c_pin[:, None] * pin)
        return out

    X = solve(jnp.swapaxes(normal.hps, 1, 2))
    for _ in range(6):  # iterative refinement: the projection must be exact to rounding
        X = X + solve(back(*reduced(X)))
    data, cont, pin = reduced(X)
    k = len(problem.free)
    free = jnp.asarray(problem.free, dtype=int)
    prior = jnp.zeros((k, n_p), x.dtype).at[jnp.arange(k), jnp.arange(k)].set(jnp.sqrt(problem.prior_precision[free]))
    parts = [data.reshape(-1, n_p), cont.reshape(-1, n_p)] + ([pin] if has_pin else []) + [prior]
    return jnp.concatenate(parts)


# ----------------------------------------------------------------------------- result


@dataclasses.dataclass(frozen=True)
class SimulationFitResult:
    """The simulation-error fit (numpy arrays, SI units).

    Attributes:
        machine, soil: the fitted machine and soil (``k_p``, ``N``, geometry
            as given; None without a soil).
        names: ``(21,)`` :data:`~identification.equation_error.PHYSICAL_NAMES`.
        fitted: indices of the fitted physical entries.
        estimate: ``(21,)`` physical values (held ones at their start values).
        z: ``(21,)`` unconstrained values.
        std_error, log_std_error: ``(21,)`` as in
            :class:`~identification.equation_error.EquationFitResult` (``inf``
            undetermined, NaN held), marginal over the window states.
        sensor_names: names of the fitted sensor entries (:func:`sensor_names`).
        sensor_estimate, sensor_std_error: ``(n_sensor,)`` physical units
            (:func:`sensor_units`).
        sensors: the terms as arrays: ``encoder_offset`` (3,) rad,
            ``force_gain`` (3,), ``force_bias`` (3,) N, ``delay`` s (neutral
            values for the terms not fitted).
        parameter_names: ``(k + n_sensor,)`` the covariance's entries: the
            unconstrained names of the fitted ``z``, then the sensor names.
        covariance, correlation: ``(k + n_sensor,)`` square, of the fitted
            ``z`` (log units) and the sensor terms (physical units), on the
            determined subspace; NaN rows for undetermined entries in ``correlation``.
        singular_values: ``(k + n_sensor,)`` of the column-scaled marginal
            Jacobian (parameter columns projected off the window states), descending.
        undetermined_directions: ``(d, k + n_sensor)`` unit vectors in the
            column-scaled coordinates (divide by ``column_norms`` for a step).
        column_norms: ``(k + n_sensor,)``.
        undetermined: plain statements of what the data cannot determine.
        q0, qd0: ``(W, 3)`` fitted initial state of each window (true angles,
            without the encoder offset), rad, rad/s; cut0: ``(W,)`` m (zeros without a soil).
        residual: ``(W, M, 3)`` predicted minus measured angles, rad.
        residual_rms: ``(3,)`` per joint, rad.
        max_defect: largest continuity defect ``{"q": rad, "qd": rad/s, "cut": m}``.
        residual_variance: ``sigma^2`` of the weighted angle rows over ``dof``.
        dof: degrees of freedom.
        cost: ``0.5 ||r||^2`` at the end (all rows).
        iterations: trial points evaluated, all stages; jacobians: steps accepted
            (each taken step includes the Jacobian blocks).
        converged: whether the solver met its tolerances.
        solver: ``"block"`` (:data:`~identification.options.SOLVERS`).
        problem: the :class:`SimulationProblem`; x: ``(n_p + W n_s,)`` the solution.
        start_costs: with several ``start`` candidates, the window-states
            stage's cost at each (soft continuity, or with ``force_noise`` the
            full weights; ``inf`` where its rollouts are not finite; the fit
            started from the lowest, the first of equal ones); else ``()``.
    """

    machine: Machine
    soil: AlekseevaSoil | None
    names: tuple[str, ...]
    fitted: tuple[int, ...]
    estimate: np.ndarray
    z: np.ndarray
    std_error: np.ndarray
    log_std_error: np.ndarray
    sensor_names: tuple[str, ...]
    sensor_estimate: np.ndarray
    sensor_std_error: np.ndarray
    sensors: dict[str, np.ndarray]
    parameter_names: tuple[str, ...]
    covariance: np.ndarray
    correlation: np.ndarray
    singular_values: np.ndarray
    undetermined_directions: np.ndarray
    column_norms: np.ndarray
    undetermined: tuple[str, ...]
    q0: np.ndarray
    qd0: np.ndarray
    cut0: np.ndarray
    residual: np.ndarray
    residual_rms: np.ndarray
    max_defect: dict[str, float]
    residual_variance: float
    dof: int
    cost: float
    iterations: int
    jacobians: int
    converged: bool
    solver: str
    problem: SimulationProblem
    x: np.ndarray
    start_costs: tuple[float, ...] = ()

    def theta(self) -> np.ndarray:
        """The linear parameter vector ``(21,)`` of the fitted machine and soil
        (:func:`identification.regressor.parameter_vector`), for comparison
        with least-squares base parameters (``base.project(theta)``)."""
        return parameter_vector(self.machine, self.soil)

    @property
    def n_digs(self) -> None:
        """One soil shared by all windows (the per-dig form is the equation-error fit's)."""
        return None

    @property
    def soils(self) -> None:
        return None

    def base_parameters(self, base) -> tuple[np.ndarray, np.ndarray]:
        """Estimates and standard errors ``(r,)`` of the base parameters
        ``beta = base.project(theta)`` of a
        :class:`~identification.regressor.BaseParameters`, by the delta method
        through ``theta(z)`` (``inf`` where ``beta`` leans on an undetermined
        direction of the fitted ``z``; sensor terms do not enter ``theta``)."""
        k = len(self.fitted)
        problem = self.problem
        free = jnp.asarray(self.fitted, dtype=int)

        def theta_of(z_free):
            machine, soil = _model(problem, z_free)
            return _theta_jax(machine, soil)

        z_free = jnp.asarray(self.z)[free]
        B = base.matrix()
        beta = B @ self.theta()
        if k == 0:
            return beta, np.zeros_like(beta)
        G = B @ np.asarray(jax.jacfwd(theta_of)(z_free))  # (r, k)
        cov = self.covariance[:k, :k]
        std = np.sqrt(np.maximum(np.einsum("ri,ij,rj->r", G, cov, G), 0.0))
        if self.undetermined_directions.shape[0]:
            # a base parameter that changes along an undetermined direction is not determined
            steps = self.undetermined_directions[:, :k] / self.column_norms[:k]
            size = np.linalg.norm(self.undetermined_directions / self.column_norms, axis=1)
            lean = np.abs(G @ steps.T) / size > _LOADING_TOL * np.linalg.norm(G, axis=1, keepdims=True)
            std = np.where(lean.any(axis=1), np.inf, std)
        return beta, std

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (``inf``/NaN become ``None``)."""
        f = lambda v: None if not np.isfinite(v) else float(v)
        return {
            "method": f"simulation-{self.solver}",
            "parameters": [
                {"name": n, "unit": u, "estimate": f(e), "std_error": f(s), "fitted": i in self.fitted}
                for i, (n, u, e, s) in enumerate(zip(self.names, PHYSICAL_UNITS, self.estimate, self.std_error))
            ],
            "sensors": [
                {"name": n, "unit": u, "estimate": f(e), "std_error": f(s)}
                for n, u, e, s in zip(self.sensor_names, sensor_units(self.problem.sensors), self.sensor_estimate, self.sensor_std_error)
            ],
            "windows": {
                "count": int(self.q0.shape[0]), "samples": int(self.residual.shape[1]),
                "log_index": [int(i) for i in np.asarray(self.problem.log_index)],
                "start": [int(i) for i in np.asarray(self.problem.start)],
            },
            "residual_rms_rad": [f(v) for v in self.residual_rms],
            "max_defect": {k: f(v) for k, v in self.max_defect.items()},
            "residual_variance": f(self.residual_variance),
            "dof": self.dof,
            "cost": f(self.cost),
            "iterations": self.iterations,
            "converged": bool(self.converged),
            "singular_values": [f(v) for v in self.singular_values],
            "correlation": [[f(v) for v in row] for row in self.correlation],
            "undetermined": list(self.undetermined),
        }


def _theta_jax(machine: Machine, soil):
    """:func:`identification.regressor.parameter_vector` in JAX (differentiable)."""
    from identification.regressor import inertial_vector

    parts = [inertial_vector(machine), machine.friction.viscous, machine.friction.coulomb]
    if soil is None:
        parts.append(jnp.zeros(3))
    else:
        parts.append(jnp.stack([soil.k_p * soil.k_s, soil.k_p * soil.mu * soil.N, soil.k_p * soil.eps]))
    return jnp.concatenate([jnp.asarray(p, jnp.result_type(float)).reshape(-1) for p in parts])


def simulate_windows(result_or_problem, x=None) -> dict[str, np.ndarray]:
    """Predicted against measured angles of every window, for plots.

    Args:
        result_or_problem: a :class:`SimulationFitResult` (its solution is used)
            or a :class:`SimulationProblem` (with ``x``, default the start values).
        x: ``(n_p + W n_s,)`` unknowns, only with a problem.

    Returns:
        ``{"t": (W, M) s, "q_predicted": (W, M, 3) rad (with the encoder offset,
        comparable with the measurement), "q_measured": (W, M, 3) rad,
        "log_index": (W,), "start": (W,)}``.
    """
    if isinstance(result_or_problem, SimulationFitResult):
        if x is not None:
            raise ValueError("x: give it only with a SimulationProblem (a result carries its solution)")
        problem, x = result_or_problem.problem, result_or_problem.x
    elif isinstance(result_or_problem, SimulationProblem):
        problem = result_or_problem
        x = initial_unknowns(problem) if x is None else x
    else:
        raise TypeError(f"result_or_problem: expected a SimulationFitResult or SimulationProblem, got {type(result_or_problem).__name__}")
    x = jnp.asarray(x, jnp.result_type(float))
    if x.shape != (problem.n_unknowns,):
        raise ValueError(f"x: expected shape ({problem.n_unknowns},), got {x.shape}")
    q_pred, _ = _predict(problem, x)
    return {
        "t": np.asarray(problem.t), "q_predicted": np.asarray(q_pred), "q_measured": np.asarray(problem.q_measured),
        "log_index": np.asarray(problem.log_index), "start": np.asarray(problem.start),
    }


# ----------------------------------------------------------------------------- the fit


def fit_simulation_error(
    machine: Machine,
    logs_or_windows,
    *,
    soil: AlekseevaSoil | None = None,
    contact: SoilContact | None = None,
    fit: Sequence[str] = ("inertial", "friction", "soil"),
    sensors: Sequence[str] = (),
    angle_noise=1e-4,
    force_noise: float | None = None,
    log_soils: Sequence[AlekseevaSoil | None] | None = None,
    log_grounds: Sequence[float] | None = None,
    start: tuple[Machine, AlekseevaSoil | None] | Sequence[tuple[Machine, AlekseevaSoil | None]] | None = None,
    shooting: Shooting = Shooting(),
    prior: Prior = Prior(),
    solver: Solver = Solver(),
    progress: ProgressFn | None = None,
) -> SimulationFitResult:
    """Fit the physical constants (and sensor terms) to recorded angles by
    multiple shooting through the open-loop rollout.

    Args:
        machine: the nominal machine: prior centre (and start point, unless
            ``start`` is given); its kinematics, rams, gravity and friction
            velocity scale are known.
        logs_or_windows: a :class:`~identification.data.DigLog`, a sequence of
            them (cut into windows of ``shooting.window_s``), or
            :class:`~identification.data.Windows` already cut. Uses
            ``q_measured``, ``ram_force``, the smoothed ``q``, ``qd`` and
            ``cut_length`` at the window starts (start values; the cut length
            also pins each log's first window).
        soil, contact: the Alekseeva soil (start values of ``k_s``, ``mu N``,
            ``eps``; ``k_p``, ``N``, geometry held) and its contact (use
            ``mode="smooth"``: the hard switch has no derivative), or None (free
            air; ``"soil"`` is then dropped from ``fit``).
        fit: groups of physical constants to fit (``"inertial"``,
            ``"friction"``, ``"soil"``); may be empty when ``sensors`` are fitted.
        sensors: sensor terms to fit, a subset of :data:`SENSOR_TERMS`.
        prior: a :class:`~identification.options.Prior`: Gaussian priors on the
            physical constants as in
            :func:`~identification.equation_error.fit_equation_error`
            (default: none).
        angle_noise: encoder noise, rad, scalar or ``(3,)``: the angle rows are
            divided by it (so ``residual_variance`` is about 1 when it is right).
        force_noise: relative standard deviation of the logged forces' white
            noise per sample (0.005 for 0.5 % pressure noise), or None (the
            forces are taken as exact). For forces from chamber pressures it
            is each pressure sensor's (the force's noise is then
            ``force_noise * sqrt((p_head A_head)^2 + (p_rod A_rod)^2)``,
            :attr:`~identification.data.Windows.force_noise_scale`), else the
            force sensor's. Given, each window's angle rows are
            whitened by the covariance that noise adds to them, and the
            continuity rows are weighted by the defects it causes (where
            that is below ``shooting.continuity_weight``): see ``_force_noise_weights``
            and ``docs/identification-simulation.md``. The fit then softens
            no stage's continuity (and skips the soft-continuity stage): the
            continuity rows are weighted by their noise from the start.
        log_soils: per log, the soil whose cut geometry (``b``, ``h``, ``V_b``,
            ``direction_offset``) that log's windows use (None: ``soil``'s);
            the fitted constants are ``soil``'s, shared.
        log_grounds: per log, its ground line z0, m (default: each log's
            ``contact.ground_height`` when logs are given, else ``contact``'s).
        start: ``(machine, soil)`` whose fitted constants start the fit (for
            example the least-squares fit's nearest physical machine); a list
            of such pairs, of which the fit starts from the one with the lowest
            cost of the window-states stage (soft continuity; with
            ``force_noise``, the full weights) at the window states' start values (one
            evaluation each; ``exdyn identify`` offers the prior and least
            squares' machine); ``None`` starts from ``machine`` and ``soil``.
            The prior stays centred on ``machine`` and ``soil``, and the
            constants not fitted are theirs.
        shooting: a :class:`~identification.options.Shooting`: the window
            length (when logs are given), the RK4 sub-steps per sample period
            (default one: use the same as the data were simulated with), the
            force hold (default ``"zero-order"``), the largest delay
            that can be fitted (the forces' padding) and the continuity rows'
            weight relative to an angle row. The force hold says how the
            logged force acts between samples: ``"zero-order"`` (held over
            each sample period, as a controller running at the log's rate
            holds it: exact for ``exdyn dig --record`` logs at the
            controller's rate), ``"linear"`` (a force that varies
            continuously, interpolated between samples; each RK4 sub-step
            gets the line's value at its middle) or ``"linear-held"`` (a
            controller faster than the log that holds its output over each
            sub-step, such as ``exdyn dig --record`` logs below the
            controller's rate with one sub-step per control period: each
            sub-step gets the line's value at its start, so the first gets
            the logged sample itself); one value, or one per log.
        solver: a :class:`~identification.options.Solver`: the step limits
            of the stages, the largest step of a shared unknown, the stopping
            tolerances and the threshold of the undetermined directions.
        progress: called with an :class:`~identification.progress.FitProgress`
            (stage, step, cost) about twice a second while each stage runs, and
            at its end (the stages are :data:`STAGES`); with several ``start``
            candidates, first one report each, ``"start candidate i of n"``, with
            its cost.

    Returns:
        :class:`SimulationFitResult`.
    """
    if not isinstance(solver, Solver):
        raise TypeError(f"solver: expected an identification.options.Solver, got {type(solver).__name__}")
    problem, noise_scale, force_noise = _unweighted_problem(
        machine, logs_or_windows, soil=soil, contact=contact, fit=fit, sensors=sensors, angle_noise=angle_noise,
        force_noise=force_noise, log_soils=log_soils, log_grounds=log_grounds, start=start if isinstance(start, tuple) else None,
        shooting=shooting, prior=prior,
    )
    rtol, atol, max_step = solver.rtol, solver.atol, solver.max_step
    # the loop compiles beside the force-noise weights (or was started by the caller)
    _start_loop_compilation(problem, force_noise is not None)
    if force_noise is not None:
        problem = _with_force_noise(problem, force_noise, noise_scale)
    background_compile.wait(_loop_key(problem))
    # soft continuity (as much as one angle sample) for the first two stages;
    # with the forces' noise modelled, the continuity rows are weighted by the
    # defects that noise causes, and the window-states stage keeps those
    # weights: softened, it let the states part at the windows' joins, and the
    # last stage began by pulling them together again, spending more
    # evaluations and Jacobians for the same accuracy
    # (docs/identification-simulation.md, "Fewer evaluations")
    soft = problem if problem.whitened else dataclasses.replace(problem, defect_scale=problem.defect_scale / float(shooting.continuity_weight))
    start_costs: tuple[float, ...] = ()
    if start is not None and not isinstance(start, tuple):
        candidates = list(start)
        if not candidates:
            raise ValueError("start: an empty list of start candidates")
        starts = [jnp.asarray(_start_values(c, problem.soil, problem.free, np.asarray(problem.z0))) for c in candidates]
        costs = []
        for z in starts:  # the cost of each, by the compiled loop the first stage runs anyway
            trial = dataclasses.replace(soft, z_start=z)
            cost = float(_start_cost(trial, initial_unknowns(trial), rtol, atol, max_step))
            costs.append(cost if np.isfinite(cost) else np.inf)  # a diverging start ranks last
        start_costs = tuple(costs)
        if progress is not None:  # before the stages: which start, and why, is known now
            for i, c in enumerate(start_costs):
                progress(FitProgress(f"start candidate {i + 1} of {len(start_costs)}", 1, 1, c, True))
        best = int(np.argmin(start_costs))  # the first of equal costs
        problem = dataclasses.replace(problem, z_start=starts[best])
        soft = dataclasses.replace(soft, z_start=starts[best])
        # the first stage starts from the best one's first evaluation, the only
        # Jacobian of the candidates: ranking by cost alone spares a Jacobian
        # per other candidate (docs/identification-simulation.md, "Starting
        # from least squares")
        first = _first_evaluation(soft, initial_unknowns(soft), rtol, atol, max_step)
    else:
        first = None
    x, steps, n_jac, converged, blocks = solve_stages(problem, soft, solver=solver, first=first, progress=progress)
    x = np.asarray(x)
    steps, converged = int(steps), bool(converged)
    blocks = tuple(np.asarray(b) for b in blocks)
    states = x[problem.n_parameters:].reshape(problem.n_windows, problem.n_state)
    background_compile.wait(_statistics_key(problem))
    extra = np.asarray(_extra_rows_jit(problem, jnp.asarray(x[:problem.n_parameters]), jnp.asarray(states), jnp.asarray(blocks[1])))
    cost = 0.5 * float(np.sum(blocks[0] ** 2) + extra @ extra)
    if not np.isfinite(cost):
        raise FloatingPointError(f"fit_simulation_error: the cost is {cost} after {steps} steps (the rollout diverged)")
    if not converged:
        warnings.warn(f"fit_simulation_error: {solver.name} solver stopped after {steps} steps without meeting rtol/atol", stacklevel=2)
    out = _result(problem, x, blocks, cost=cost, steps=steps, n_jac=n_jac, converged=converged, solver=solver.name,
                  svd_rtol=solver.svd_rtol)
    return dataclasses.replace(out, start_costs=start_costs)


def solve_stages(problem: SimulationProblem, soft: SimulationProblem | None = None, *, solver: Solver = Solver(), first=None,
                 progress: ProgressFn | None = None):
    """The fit's stages from ``problem``'s start values (:func:`initial_unknowns`):
    the window states alone, then (forces taken as exact) all unknowns with
    the continuity softened, then all unknowns with ``problem``'s own weights
    (see :func:`fit_simulation_error`, whose options these are).

    Args:
        problem: the weighted problem (with its force-noise weights, if any).
        soft: the problem of the first two stages (default ``problem``).
        solver: the :class:`~identification.options.Solver` (its ``svd_rtol``
            is unused here).
        first: a loop state to go on from in the first stage, such as
            :func:`_first_evaluation`'s on ``soft``.

    Returns:
        ``(x, evaluations, Jacobians, converged, blocks)``, ``blocks`` the
        window rows, end states and Jacobians at ``x``. The statistics'
        programs start compiling in the background after the first stage.

    Raises:
        FloatingPointError: the rollouts are not finite at the start values
        (naming the windows)."""
    soft = problem if soft is None else soft
    rtol, atol, max_step, state_steps, max_steps = solver.rtol, solver.atol, solver.max_step, solver.state_steps, solver.max_steps
    lm = functools.partial(_run_block_lm, rtol=rtol, atol=atol, max_step=max_step, progress=progress)
    x0 = initial_unknowns(problem)
    x, s0, j0, _, cost0, _ = lm(soft, x0, states_only=True, max_steps=int(state_steps), stage=STAGES[0], ftol=SOFT_FTOL,
                                carry=first)
    if not np.isfinite(float(cost0)):
        raise FloatingPointError(_nonfinite_message(problem, x0))
    # the statistics' programs compile while the last stage runs
    background_compile.start(_statistics_key(problem), _compile_statistics, problem)
    # the soft stage need not be converged tightly: the last stage finishes the job
    if problem.whitened:  # the continuity rows are weighted by their noise already: no soft stage
        s1 = j1 = 0
    else:
        x, s1, j1, _, _, _ = _run_block_lm(soft, x, 1e3 * rtol, 1e3 * atol, max_step, False, max_steps=int(max_steps),
                                           progress=progress, stage=STAGES[1], ftol=SOFT_FTOL)
    x, s2, j2, converged, _, blocks = lm(problem, x, states_only=False, max_steps=int(max_steps), stage=STAGES[2],
                                         gtol=FINAL_GTOL_NOISE if problem.whitened else FINAL_GTOL)
    steps, n_jac = int(s0) + int(s1) + int(s2), int(j0) + int(j1) + int(j2)
    return x, steps, n_jac, converged, blocks


def _nonfinite_message(problem: SimulationProblem, x) -> str:
    """Which windows' rollouts are not finite at ``x``, and from when."""
    q_pred, _ = _predict(problem, jnp.asarray(x))
    bad_sample = ~np.all(np.isfinite(np.asarray(q_pred)), axis=2)  # (W, M)
    bad = np.flatnonzero(bad_sample.any(axis=1))
    t = np.asarray(problem.t)
    where = []
    for w in bad[:3]:
        k = int(np.argmax(bad_sample[w]))
        where.append(f"window {w} (log {int(problem.log_index[w])}, t = {t[w, 0]:.3f}-{t[w, -1]:.3f} s) from t = {t[w, k]:.3f} s")
    more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
    return (f"fit_simulation_error: the open-loop rollouts from the start values are not finite in {len(bad)} of "
            f"{problem.n_windows} windows: {'; '.join(where)}{more}. The start machine drifts too far over a window: use "
            f"shorter windows (window_s, --window), more RK4 substeps, or a start machine nearer the data")


def _result(problem: SimulationProblem, x, blocks, *, cost, steps, n_jac, converged, solver, svd_rtol) -> SimulationFitResult:
    k, n_s, w = len(problem.free), problem.n_state, problem.n_windows
    z_free, u, states = (np.asarray(a) for a in split_unknowns(problem, jnp.asarray(x)))
    z = np.asarray(problem.z0).copy()
    z[list(problem.free)] = z_free
    p = np.asarray(to_physical(z))
    machine = machine_with_physical(problem.machine, p)
    soil = None if problem.soil is None else soil_with_physical(problem.soil, p)

    red, r_data = _marginal_jacobian(problem, blocks, x)
    n_links = int(np.sum(np.asarray(problem.link)))
    n_pins = int(np.sum(np.asarray(problem.first))) if problem.soil is not None else 0
    n_rows = r_data.size - (w * n_s - n_links * n_s - n_pins)
    names = [unconstrained_names()[i] for i in problem.free] + list(sensor_names(problem.sensors))
    if n_rows - len(names) <= 0:
        raise ValueError(f"logs_or_windows: {r_data.size} angle rows leave no degrees of freedom for {len(names)} parameters "
                         f"and {w} window states: give longer windows or more data")
    if np.all(np.isfinite(red)):
        std_f, cov, corr, sigma2, dof, s, null, zero, norms = _uncertainty(red, r_data, n_rows, svd_rtol)
    else:
        # The window states' block of the normal matrix is not positive definite in
        # floating point at x (a fit that went astray: sensitivities of 1e10 and more
        # in some windows), so the marginal statistics are not defined. The estimates
        # are returned, their standard errors as NaN, and the user is told.
        n = len(names)
        warnings.warn(f"fit_simulation_error: no standard errors: the window states' sensitivities at the end point "
                      f"({'converged' if converged else 'not converged'}, cost {cost:.6g}) are too ill-conditioned to "
                      f"marginalise; check the fit's residuals, or start nearer the data", stacklevel=3)
        std_f, cov, corr = np.full(n, np.nan), np.full((n, n), np.nan), np.full((n, n), np.nan)
        dof = n_rows - n
        sigma2 = float(r_data @ r_data) / max(dof, 1)
        s, null, zero, norms = np.full(n, np.nan), np.zeros((0, n)), np.zeros(n, bool), np.ones(n)

    # the sensor entries: from internal to physical units
    unit = np.concatenate([np.ones(k), _sensor_unit_scale(problem)])
    cov = cov * np.outer(unit, unit)
    std_f = std_f * unit
    log_std = np.full(N_PHYSICAL, np.nan)
    log_std[list(problem.free)] = std_f[:k]
    std = np.where(IS_LOG, p * log_std, log_std)
    sens = {key: np.asarray(v) for key, v in sensor_values(problem, jnp.asarray(u)).items()}
    sens_est = np.concatenate([np.atleast_1d(sens[t]) for t in problem.sensors]) if problem.sensors else np.zeros(0)

    statements = [
        f"{names[i]}: not determined: it has no effect on the simulated angles of these data"
        for i, z_col in enumerate(zero) if z_col
    ]
    for d in null:
        if np.sum(d[~zero] ** 2) < 1e-12:
            continue
        statements.append(f"these data do not determine the combination {_describe_direction(d, names)}")

    rows, ends = blocks[0], blocks[1]
    if problem.whitened:  # the rows are L^-1 (predicted - measured): undo the whitening (no rollout to compile)
        residual = np.linalg.solve(np.asarray(problem.weights), rows[:, :, None])[:, :, 0].reshape(problem.q_measured.shape)
    else:
        residual = rows.reshape(problem.q_measured.shape) / np.asarray(problem.weights)
    link = np.asarray(problem.link) > 0
    defect = (ends[:-1] - states[1:])[link[:-1]] if w > 1 else np.zeros((0, n_s))
    absmax = lambda a: float(np.max(np.abs(a))) if a.size else 0.0
    max_defect = {"q": absmax(defect[:, :3]), "qd": absmax(defect[:, 3:6])}
    if problem.soil is not None:
        max_defect["cut"] = absmax(defect[:, 6])
    return SimulationFitResult(
        machine=machine, soil=soil, names=PHYSICAL_NAMES, fitted=tuple(problem.free), estimate=p, z=z,
        std_error=std, log_std_error=log_std, sensor_names=sensor_names(problem.sensors), sensor_estimate=sens_est,
        sensor_std_error=std_f[k:], sensors=sens, parameter_names=tuple(names), covariance=cov, correlation=corr,
        singular_values=s, undetermined_directions=null, column_norms=norms, undetermined=tuple(statements),
        q0=states[:, :3], qd0=states[:, 3:6], cut0=states[:, 6] if problem.soil is not None else np.zeros(w),
        residual=residual, residual_rms=np.sqrt(np.mean(residual**2, axis=(0, 1))), max_defect=max_defect,
        residual_variance=sigma2, dof=dof, cost=cost, iterations=steps, jacobians=n_jac, converged=converged,
        solver=solver, problem=problem, x=np.asarray(x),
    )


__all__ = [
    "FORCE_HOLDS",
    "SENSOR_TERMS",
    "SOLVERS",
    "STAGES",
    "SimulationFitResult",
    "SimulationProblem",
    "fit_simulation_error",
    "hold_slope",
    "initial_unknowns",
    "jacobian_sparsity",
    "precompile_simulation_fit",
    "sensor_names",
    "sensor_units",
    "sensor_values",
    "simulate_windows",
    "simulation_problem",
    "solve_stages",
    "split_unknowns",
    "stacked_residual",
    "substep_forces",
]
