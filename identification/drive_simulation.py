"""Identification of the hydraulic drive by simulation error, multiple shooting.

:mod:`identification.drive` fits the drive's constants by the equation error
of the chamber pressure equations: the valve functions are evaluated at the
*logged* pressures, so the pressure noise enters them (errors in the
variables), and on long logs the estimates move by more than their standard
errors say. This module compares instead what the whole hydraulic plant
*simulates* with what was logged: every window of a log is rolled out open
loop on the coupled plant (links, drive and, in a dig, the soil:
:func:`exdyn_jax.hydraulics.hydraulic_rollout`, the simulator's own RK4),
driven by the logged spool commands, and its chamber pressures and joint
angles are compared with the logged ones at every sample. The logged
pressures enter only as the targets of the comparison, never inside a valve
function.

Unknowns ``x``:

* the drive's constants of :data:`identification.drive.DRIVE_PARAMETERS` in
  the same internal units as the equation-error fit (``log beta``,
  ``log Q_rated``, ``C_leak / LEAKAGE_SCALE``, ``log tau_v``,
  ``d / DELAY_SCALE``); the links' and the soil's constants are held at the
  given machine and soil;
* per window ``w`` its start state ``s_w``: joint angles and rates ``(3 + 3)``,
  head and rod pressures ``(3 + 3)``, in MPa (:data:`PRESSURE_UNIT`), spool
  positions ``(3)`` and, with a soil, the cut length ``sum(dx)`` (m).

The command delay ``d``: the valve sees the command logged ``d`` earlier. The
command of each control period is the logged staircase shifted by ``d`` and
averaged over the period, i.e. linear interpolation between the two logged
periods it straddles: differentiable in ``d``, and exact for the spool's
lag to first order in the period (the spool integrates the command).

Residual rows (dimensionless):

* data: ``(q_sim - q_logged) / angle_noise`` and ``(p_sim - p_logged) /
  (pressure_noise |p_logged|)`` (six chambers; ``|p|`` floored at the tank
  pressure) at every sample of every window, its first sample included;
* continuity: ``continuity_weight * c * (end state of window w - s_{w+1})`` for
  consecutive windows of one log, ``c`` one over the angle noise (angles), the
  window length over it (rates), the pressure noise at each chamber's RMS
  logged pressure (pressures), :data:`SPOOL_SCALE` (spools) and the links'
  ``1 / (angle_noise 1 m)`` (cut length);
* pin: the cut length at each log's start is the log's (normally 0);
* a weak prior ``(z - z0) / width`` around the given machine's drive
  (:data:`PRIOR_WIDTH`), which only bounds the steps along what the data do
  not see; it is left out of the standard errors.

The solver: the project's Levenberg-Marquardt
(:mod:`exdyn_jax.levenberg_marquardt`) on the block normal equations
(:class:`identification.block_normal.BlockSolve`), each window's Jacobian
pushed forward over its own state and the shared constants, as
:mod:`identification.simulation_error` does for the links: first the window
states alone with the continuity softened, then everything with full
continuity. The fit starts from the equation-error fit's estimate
(:func:`identification.drive.fit_drive`), which it refines.

Uncertainty: Gauss-Newton at the optimum, marginal over the window states
(the constants' columns projected off the window states' columns: the Schur
complement), column scaling, SVD with ``rtol`` and plain statements of what
the data leave undetermined, as :class:`~identification.drive.DriveFit`; the
covariance is scaled by the data rows' residual variance.

Enable float64 (``jax.config.update("jax_enable_x64", True)``) before calling.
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

from exdyn_jax.hydraulic_drive import DriveState, ram_parameters
from exdyn_jax.hydraulics import hydraulic_rollout
from exdyn_jax.levenberg_marquardt import LMOptions, LMState, advance, init
from exdyn_jax.machine import Machine
from exdyn_jax.names import RAMS as RAM_NAMES
from exdyn_jax.plant import PlantState
from exdyn_jax.pytree import pytree_dataclass, static_field
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from identification.block_normal import BlockNormal, BlockSolve, tridiagonal_solve
from identification.data import DigLog, LogError, split_windows
from identification.drive import (
    _LOG,
    _N,
    _SCALE,
    DELAY_SCALE,
    DRIVE_PARAMETERS,
    DRIVE_UNITS,
    MAX_DELAY_S,
    DriveData,
    DriveError,
    DriveFit,
    _fitted_machine,
    parameter_entries,
    report_number,
    _hold_grid,
    _spool_path,
    _statements,
    _to_p,
    _to_z,
    drive_parameter_values,
    machine_with_drive,
)
from identification.equation_error import _uncertainty
from identification.options import Solver
from identification.progress import FitProgress, run_in_blocks, throttled

__all__ = [
    "DEFAULT_PRESSURE_NOISE",
    "DEFAULT_WINDOW_S",
    "FINAL_GTOL",
    "MISFIT_VARIANCE",
    "PRESSURE_UNIT",
    "PRIOR_WIDTH",
    "SPOOL_SCALE",
    "STATES_FTOL",
    "STEPS_PER_MS",
    "DriveShooting",
    "DriveSimulationFit",
    "drive_shooting_problem",
    "drive_substeps",
    "fit_drive_simulation",
    "initial_unknowns",
    "simulate_drive_windows",
]

#: Window of the multiple shooting, s (100 samples at 1 kHz).
DEFAULT_WINDOW_S = 0.1
#: Relative noise of each logged pressure per sample (``exdyn dig --record``'s default: 0.5 %).
DEFAULT_PRESSURE_NOISE = 0.005
#: RK4 steps per millisecond of the rollouts. Measured on the 2 s recovery dig
#: (soil, reliefs, flow sharing), windows of 0.1 s from the noise-free run
#: log's exact states: 4 steps per 1 ms miss the simulator's own 16 by at most
#: 0.8 kPa and 2.5e-7 rad, 2 steps by 5.7 kPa and 7.9e-7 rad, against a
#: pressure noise of 50 to 100 kPa and an angle noise of 1e-4 rad
#: (docs/identification-hydraulic.md, "The simulation-error fit").
STEPS_PER_MS = 4
#: The window states' pressures are in this unit, Pa (the unknowns O(1)..O(10)).
PRESSURE_UNIT = 1e6
#: A continuity defect of this much spool (dimensionless) weighs as one angle noise.
SPOOL_SCALE = 1e-3
#: Width of the weak prior around the given drive, in the internal units:
#: a factor e on beta, Q_rated and tau_v, 10 LEAKAGE_SCALE, 10 DELAY_SCALE.
PRIOR_WIDTH = np.array([1.0] * 4 + [10.0] * 3 + [1.0] * 3 + [10.0])
#: Above this residual variance of the data rows the fit says that its rollouts
#: miss the log by more than the sensors' noise. Measured on the 2 s recovery
#: dig: 0.97 with the true links and soil, 3.0 with the soil's k_s 20 % off
#: (docs/identification-hydraulic.md, "What this rests on").
MISFIT_VARIANCE = 1.5
_STAGES = ("window states", "drive constants and window states")
#: The window-states stage stops when a taken step lowers its cost by less than
#: this fraction (it only prepares the start of the full stage).
STATES_FTOL = 1e-5
#: The full stage also stops when a taken step lowered the cost by less than this
#: fraction and the next step promises no more: on noisy logs it otherwise creeps
#: on for tens of steps, lowering the cost by a few parts in a million each. The
#: links' tolerance (:data:`identification.simulation_error.FINAL_GTOL`); on the
#: 2 s recovery dig it stops after 33 steps instead of 50, every constant within
#: 0.15 of its standard error of where the creep ends.
FINAL_GTOL = 5e-6
_SOFT = 1e-3  # the continuity's factor in the window-states stage
_LOADING_TOL = 1e-6


def drive_substeps(period: float) -> int:
    """RK4 steps per control period of ``period`` s: :data:`STEPS_PER_MS` per ms, at least one."""
    return max(1, math.ceil(float(period) * 1e3 * STEPS_PER_MS * (1 - 1e-9)))


# ----------------------------------------------------------------------------- the problem


@pytree_dataclass
class DriveShooting:
    """Data and settings of one simulation-error fit of the drive (a pytree;
    build it with :func:`drive_shooting_problem`). ``W`` windows of ``M``
    samples, ``k`` control periods per sample; ``n_s`` = 16 state entries with
    a soil, 15 without (:attr:`n_state`).

    Attributes:
        machine: the given machine (links, rams, the drive's fixed constants).
        soil, contact: the soil and its contact, or None (free air).
        t: ``(W, M)`` s.
        measured: ``(W, M, 9)`` the logged angles (rad), head and rod
            pressures (Pa), in that order (boom, arm, bucket each).
        weights: ``(W, M, 9)`` one over each row's noise.
        commands: ``(W, (M - 1) k + 2 pad, 3)`` the logged command of each
            control period, padded by ``pad`` periods each side (from the
            neighbouring windows of the same log, else the edge repeated).
        states0: ``(W, n_s)`` start values of the window states (internal units).
        cut_start: ``(W,)`` the log's cut length at each window start, m.
        link: ``(W,)`` 1.0 where window ``w + 1`` continues window ``w``.
        first: ``(W,)`` 1.0 where a window starts its log (its cut length pinned).
        defect_scale: ``(n_s,)`` weights of the continuity rows.
        z0: ``(11,)`` the prior centre (the given machine's drive, delay 0).
        z_start: ``(11,)`` the start (the equation-error fit's), and the held entries.
        prior_root: ``(11,)`` one over the prior's widths.
        h: the control period, s.
        window_geometry: ``(W, 4)`` the soil's ``b``, ``h``, ``V_b``,
            ``direction_offset`` of each window's log, or None.
        window_ground: ``(W,)`` each window's ground line, m, or None.
        log_index, start: ``(W,)`` where each window comes from.
        held: static, per constant whether it is held at ``z_start``.
        periods: static, control periods per sample ``k``.
        substeps: static, RK4 steps per control period.
        pad: static, periods of command padding (the delay's reach).
    """

    machine: Machine
    soil: Any
    contact: Any
    t: Any
    measured: Any
    weights: Any
    commands: Any
    states0: Any
    cut_start: Any
    link: Any
    first: Any
    defect_scale: Any
    z0: Any
    z_start: Any
    prior_root: Any
    h: Any
    window_geometry: Any
    window_ground: Any
    log_index: Any
    start: Any
    held: tuple[bool, ...] = static_field()
    periods: int = static_field(default=1)
    substeps: int = static_field(default=STEPS_PER_MS)
    pad: int = static_field(default=0)

    @property
    def n_windows(self) -> int:
        return int(np.shape(self.measured)[0])

    @property
    def n_samples(self) -> int:
        return int(np.shape(self.measured)[1])

    @property
    def n_state(self) -> int:
        return 15 if self.soil is None else 16

    @property
    def n_parameters(self) -> int:
        return _N


def _windows_of(problem: DriveShooting):
    """The per-window arrays the rollouts are vmapped over."""
    w = problem.n_windows
    geometry = jnp.zeros((w, 4)) if problem.window_geometry is None else problem.window_geometry
    ground = jnp.zeros(w) if problem.window_ground is None else problem.window_ground
    return problem.measured, problem.weights, problem.commands, geometry, ground


def _delayed_commands(problem: DriveShooting, delay, padded):
    """``((M - 1) k, 3)`` the commands the valves see over one window's
    periods: the logged staircase shifted by ``delay`` s, averaged over each
    period (linear between the two logged periods it straddles)."""
    n = (problem.n_samples - 1) * problem.periods
    pad = problem.pad
    shift = jnp.clip(delay / problem.h, -(pad - 1), pad - 1) if pad else 0.0 * delay  # periods
    i0 = jnp.floor(shift)
    frac = shift - i0
    base = pad - i0.astype(int)  # the period k sees the logged period k - shift
    now = jax.lax.dynamic_slice_in_dim(padded, base, n, axis=0)
    before = jax.lax.dynamic_slice_in_dim(padded, base - 1, n, axis=0)
    return (1.0 - frac) * now + frac * before


def _window_run(problem: DriveShooting, machine, delay, state, padded, geometry, ground):
    """One window's rollout from ``state`` ``(n_s,)``: the predicted rows
    ``(M, 9)`` (angles, head, rod pressures, SI) and its end state ``(n_s,)``."""
    soil = contact = None
    if problem.soil is not None:
        soil = dataclasses.replace(problem.soil, b=geometry[0], h=geometry[1], V_b=geometry[2], direction_offset=geometry[3])
        contact = dataclasses.replace(problem.contact, ground_height=ground)
    cut0 = state[15] if problem.soil is not None else jnp.zeros((), state.dtype)
    s0 = PlantState(state[0:3], state[3:6], cut0, DriveState(PRESSURE_UNIT * state[6:9], PRESSURE_UNIT * state[9:12], state[12:15]))
    cmd = _delayed_commands(problem, delay, padded)
    # behind fusion barriers, as the links' windows: vmapped over the windows and
    # the Jacobians' directions, XLA:CPU would otherwise recompute the plant's
    # shared values in every fused kernel that reads them
    traj = hydraulic_rollout(machine, s0, cmd, problem.h, soil, contact,
                             options=SimOptions.vmapped(substeps=problem.substeps, fusion_barriers="full"))
    k = problem.periods
    rows = jnp.concatenate([traj.q[::k], traj.p_head[::k], traj.p_rod[::k]], axis=1)
    end = jnp.concatenate([traj.q[-1], traj.qd[-1], traj.p_head[-1] / PRESSURE_UNIT, traj.p_rod[-1] / PRESSURE_UNIT,
                           traj.spool[-1]] + ([traj.cut[-1:]] if problem.soil is not None else []))
    return rows, end


def _constants(problem: DriveShooting, z):
    """The machine with the drive of ``z`` (held entries at ``z_start``) and the delay, s."""
    z = jnp.where(jnp.asarray(problem.held), problem.z_start, z)
    p = _to_p(z)
    return machine_with_drive(problem.machine, p), p[10]


def _window_rows(problem: DriveShooting, z, state, measured, weights, padded, geometry, ground):
    """Weighted data rows ``(M 9,)`` and end state ``(n_s,)`` of one window."""
    machine, delay = _constants(problem, z)
    rows, end = _window_run(problem, machine, delay, state, padded, geometry, ground)
    return ((rows - measured) * weights).reshape(-1), end


def _continuity(problem: DriveShooting, soft):
    """``(W, n_s)`` weights of the continuity rows (zero where no window follows)
    and ``(W,)`` of the cut length's pin rows (None without a soil)."""
    w = problem.n_windows
    scale = soft * problem.link[:, None] * problem.defect_scale[None, :] * (jnp.arange(w) < w - 1)[:, None]
    pin = None if problem.soil is None else soft * problem.first * problem.defect_scale[15]
    return scale, pin


def _shift_prev(a):
    return jnp.concatenate([jnp.zeros_like(a[:1]), a[:-1]])


def _shift_next(a):
    return jnp.concatenate([a[1:], jnp.zeros_like(a[:1])])


def _split(problem: DriveShooting, x):
    return x[:_N], x[_N:].reshape(problem.n_windows, problem.n_state)


def _cost(problem: DriveShooting, soft, x):
    """``0.5 |r|^2`` of every row at ``x`` (the rollouts alone)."""
    z, states = _split(problem, x)
    data, ends = jax.vmap(functools.partial(_window_rows, problem, z))(states, *_windows_of(problem))
    scale, pin = _continuity(problem, soft)
    rc = scale * (ends - _shift_next(states))
    total = jnp.sum(data * data) + jnp.sum(rc * rc) + jnp.sum((problem.prior_root * (z - problem.z0)) ** 2)
    if pin is not None:
        total = total + jnp.sum((pin * (states[:, 15] - problem.cut_start)) ** 2)
    return 0.5 * total


def _window_blocks(problem: DriveShooting, z, states):
    """Per window: data rows ``(W, R)``, end states ``(W, n_s)`` and their
    Jacobian ``(W, R + n_s, 11 + n_s)`` against (the constants, its own
    state), by forward mode (one jvp per direction, vmapped)."""
    n_s = problem.n_state

    def one(state, measured, weights, padded, geometry, ground):
        def f(v):
            rows, end = _window_rows(problem, v[:_N], v[_N:], measured, weights, padded, geometry, ground)
            return jnp.concatenate([rows, end])

        v0 = jnp.concatenate([z, state])
        basis = jnp.eye(_N + n_s, dtype=v0.dtype)
        return jax.vmap(lambda d: jax.jvp(f, (v0,), (d,)), out_axes=(None, 1))(basis)

    out, jac = jax.vmap(one)(states, *_windows_of(problem))
    r = 9 * problem.n_samples
    return out[:, :r], out[:, r:], jac


def _assemble(problem: DriveShooting, soft, x, blocks):
    """``(BlockNormal, cost)`` of every row at ``x`` from the window ``blocks``
    (the block-tridiagonal Gauss-Newton matrix, never the dense one)."""
    z, states = _split(problem, x)
    rows, ends, jac = blocks
    r_len = rows.shape[1]
    jr, je = jac[:, :r_len], jac[:, r_len:]
    gram = jnp.einsum("wri,wrj->wij", jr, jr)
    grad = jnp.einsum("wri,wr->wi", jr, rows)
    scale, pin = _continuity(problem, soft)
    rc = scale * (ends - _shift_next(states))
    cp = scale[:, :, None] * je[:, :, :_N]
    cs = scale[:, :, None] * je[:, :, _N:]  # against s_w; against s_{w+1}: -diag(scale)
    hpp = gram[:, :_N, :_N].sum(0) + jnp.einsum("wsp,wsq->pq", cp, cp)
    hps = gram[:, :_N, _N:] + jnp.einsum("wsp,wst->wpt", cp, cs) - _shift_prev(cp * scale[:, :, None]).swapaxes(1, 2)
    hss = gram[:, _N:, _N:] + jnp.einsum("wsa,wsb->wab", cs, cs) + jax.vmap(jnp.diag)(_shift_prev(scale**2))
    hsn = -cs.swapaxes(1, 2) * scale[:, None, :]
    gp = grad[:, :_N].sum(0) + jnp.einsum("wsp,ws->p", cp, rc)
    gs = grad[:, _N:] + jnp.einsum("wsa,ws->wa", cs, rc) - _shift_prev(scale * rc)
    cost = jnp.sum(rows * rows) + jnp.sum(rc * rc)
    if pin is not None:
        r_pin = pin * (states[:, 15] - problem.cut_start)
        hss = hss.at[:, 15, 15].add(pin**2)
        gs = gs.at[:, 15].add(pin * r_pin)
        cost = cost + jnp.sum(r_pin * r_pin)
    root = problem.prior_root
    r_prior = root * (z - problem.z0)
    hpp = hpp + jnp.diag(root**2)
    gp = gp + root * r_prior
    cost = 0.5 * (cost + jnp.sum(r_prior * r_prior))
    return BlockNormal(hpp, hps, hss, hsn, gp, gs), cost


@jax.jit
def _lm_start(problem: DriveShooting, x0) -> LMState:
    n_s, w, dtype = problem.n_state, problem.n_windows, x0.dtype
    r = 9 * problem.n_samples
    zeros = lambda *shape: jnp.zeros(shape, dtype)
    blocks = (zeros(w, r), zeros(w, n_s), zeros(w, r + n_s, _N + n_s))
    normal = BlockNormal(jnp.eye(_N, dtype=dtype), zeros(w, _N, n_s), jnp.broadcast_to(jnp.eye(n_s, dtype=dtype), (w, n_s, n_s)),
                         zeros(w, n_s, n_s), zeros(_N), zeros(w, n_s))
    return init(LMOptions(), x0, normal, blocks)


@jax.jit
def _lm_advance(problem: DriveShooting, carry: LMState, limit, soft, states_only, rtol, atol, max_step, ftol, gtol):
    """Levenberg-Marquardt steps from ``carry`` until its counter reaches
    ``limit`` or it stops; ``soft`` multiplies the continuity rows and
    ``states_only`` holds the drive's constants. One compiled program for
    both stages and every block of steps."""
    n = carry.x.shape[0]
    shared = jnp.arange(n) < _N
    held = jnp.concatenate([jnp.asarray(problem.held), jnp.zeros(n - _N, bool)])
    options = LMOptions(rtol=rtol, atol=atol, ftol=ftol, gtol=gtol, max_step=jnp.where(shared, max_step, jnp.inf))

    def evaluate(x):
        blocks = _window_blocks(problem, *_split(problem, x))
        normal, c = _assemble(problem, soft, x, blocks)
        return normal, c, blocks

    return advance(options, BlockSolve(), functools.partial(_cost, problem, soft), evaluate, carry, limit,
                   held=held | (shared & states_only))


@jax.jit
def _predict(problem: DriveShooting, x):
    z, states = _split(problem, x)
    machine, delay = _constants(problem, z)
    return jax.vmap(lambda s, c, g, h: _window_run(problem, machine, delay, s, c, g, h))(
        states, problem.commands, *_windows_of(problem)[3:])


@jax.jit
def _projected_rows(problem: DriveShooting, blocks, x):
    """The constants' columns of the Jacobian of the data, continuity and pin
    rows projected off the window states' columns, ``(rows, 11)``: their
    normal matrix is the Schur complement, so their statistics are marginal
    over the window states.

    ``X`` ``(W, n_s, 11)`` solves ``T X = C^T`` (``T`` the states' block
    tridiagonal normal matrix, ``C`` the constants' coupling to them), scaled
    to unit diagonal; a state with no effect gets a unit pivot. Rounds of
    iterative refinement make the projection exact to rounding (as
    :mod:`identification.simulation_error`'s)."""
    rows, _, jac = blocks
    r_len = rows.shape[1]
    A, B = jac[:, :r_len, _N:], jac[:, :r_len, :_N]
    cs, cp = jac[:, r_len:, _N:], jac[:, r_len:, :_N]
    scale, pin = _continuity(problem, 1.0)
    cs, cp = scale[:, :, None] * cs, scale[:, :, None] * cp
    normal, _ = _assemble(problem, 1.0, x, blocks)
    d = jnp.sqrt(jnp.diagonal(normal.hss, axis1=1, axis2=2))
    unit = jnp.where(d > 0, d, 1.0)
    # the cut length of a window chain in free air acts on almost nothing: a ridge keeps T factorable
    ridge = jnp.where(jnp.arange(d.shape[1]) == 15, 1e-14, 0.0)
    t_diag = normal.hss / (unit[:, :, None] * unit[:, None, :]) + jax.vmap(jnp.diag)(jnp.where(d > 0, ridge, 1.0))
    t_up = normal.hsn / (unit[:, :, None] * _shift_next(unit)[:, None, :].at[-1].set(1.0))

    def solve(rhs):
        return tridiagonal_solve(t_diag, t_up, rhs / unit[:, :, None]) / unit[:, :, None]

    def reduced(X):
        data = B - jnp.einsum("wra,wap->wrp", A, X)
        cont = cp - jnp.einsum("wsa,wap->wsp", cs, X) + scale[:, :, None] * _shift_next(X)
        p = None if pin is None else -pin[:, None] * X[:, 15, :]
        return data, cont, p

    def back(data, cont, p):
        out = jnp.einsum("wra,wrp->wap", A, data) + jnp.einsum("wsa,wsp->wap", cs, cont) - _shift_prev(scale[:, :, None] * cont)
        if p is not None:
            out = out.at[:, 15, :].add(pin[:, None] * p)
        return out

    # T X = C^T without the prior (it is no part of the statistics): hps holds only data and continuity terms
    X = solve(jnp.swapaxes(normal.hps, 1, 2))
    for _ in range(6):
        X = X + solve(back(*reduced(X)))
    data, cont, p = reduced(X)
    parts = [data.reshape(-1, _N), cont.reshape(-1, _N)] + ([p] if p is not None else [])
    return jnp.concatenate(parts)


# ----------------------------------------------------------------------------- building the problem


def _padded(cmd: np.ndarray, link: np.ndarray, first: np.ndarray, pad: int) -> np.ndarray:
    """``(W, n + 2 pad, 3)`` each window's commands with ``pad`` periods of its
    neighbours (same log, contiguous), else its edge period repeated."""
    if pad == 0:
        return cmd
    w, n, _ = cmd.shape
    left = np.repeat(cmd[:, :1], pad, axis=1)
    right = np.repeat(cmd[:, -1:], pad, axis=1)
    for i in range(w):
        if not first[i]:
            left[i] = cmd[i - 1, n - pad:]
        if link[i]:
            right[i] = cmd[i + 1, :pad]
    return np.concatenate([left, cmd, right], axis=1)


def drive_shooting_problem(
    logs: Sequence[DigLog],
    data: Sequence[DriveData],
    machine: Machine,
    *,
    start: np.ndarray | None = None,
    soil: AlekseevaSoil | None = None,
    log_soils: Sequence[AlekseevaSoil | None] | None = None,
    window_s: float = DEFAULT_WINDOW_S,
    angle_noise: float = 1e-4,
    pressure_noise: float = DEFAULT_PRESSURE_NOISE,
    substeps: int | None = None,
    fit_delay: bool = True,
    continuity_weight: float = 1e3,
) -> DriveShooting:
    """Check the inputs and build the :class:`DriveShooting` problem.

    Args:
        logs: the logs (:func:`identification.data.load_logs`, each at its own
            samples); their smoothed ``q``, ``qd`` start the window states.
        data: per log, :func:`identification.drive.drive_data`'s signals.
        machine: the given machine: the links, the rams and every drive
            constant not fitted; the prior's centre.
        start: ``(11,)`` the drive's start (:data:`DRIVE_PARAMETERS`, SI; the
            equation-error fit's estimate), default the machine's, delay 0.
        soil: the soil of the digs (its cut geometry per log from
            ``log_soils``), or None: free air. A log whose ground line is out
            of reach (:func:`identification.identify.without_soil`) never
            touches it.
        log_soils: per log, the soil with that log's cut geometry (None: ``soil``).
        window_s: window length, s (rounded to whole samples).
        angle_noise: encoder noise, rad; pressure_noise: relative pressure
            noise per sample.
        substeps: RK4 steps per control period (default :func:`drive_substeps`).
        fit_delay: fit the command delay (else held at the start's).
        continuity_weight: factor on the continuity and pin rows.

    Raises:
        DriveError: an option or a log the fit cannot use (names it).
    """
    if not logs or len(logs) != len(data):
        raise DriveError(f"logs: expected one DriveData per log, got {len(logs)} logs and {len(data)} DriveData")
    if machine.hydraulics is None:
        raise DriveError("machine: the given machine has no [hydraulics] table")
    for name, v in (("window_s", window_s), ("angle_noise", angle_noise), ("pressure_noise", pressure_noise),
                    ("continuity_weight", continuity_weight)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise DriveError(f"{name}: must be a positive number, got {v!r}")
    if soil is not None and log_soils is not None and len(log_soils) != len(logs):
        raise DriveError(f"log_soils: expected one per log ({len(logs)}), got {len(log_soils)}")
    periods = {d.periods for d in data}
    holds = {d.hold for d in data}
    if len(periods) > 1 or len(holds) > 1:
        raise DriveError("logs: the simulation-error fit of the drive needs every log at one rate and command hold; "
                         f"got {sorted(holds)} with {sorted(periods)} control periods per sample")
    k = periods.pop()
    try:
        win = split_windows(list(logs), float(window_s))
    except LogError as exc:
        raise DriveError(f"logs: {exc}") from None
    w, m = np.shape(win.q)[:2]
    if m < 3:
        raise DriveError(f"--drive-window {window_s:g}: windows of {m} samples are too short (need at least 3)")
    h = data[0].dt / k
    sub = drive_substeps(h) if substeps is None else int(substeps)
    if sub < 1:
        raise DriveError(f"substeps: must be at least 1, got {substeps!r}")
    li, st = np.asarray(win.log_index), np.asarray(win.start)
    link = np.zeros(w)
    link[:-1] = (li[1:] == li[:-1]) & (st[1:] == st[:-1] + m - 1)
    first = np.ones(w)
    first[1:] = 1.0 - link[:-1]
    p_start = drive_parameter_values(machine) if start is None else np.asarray(start, np.float64)
    if p_start.shape != (_N,) or not np.all(np.isfinite(p_start)):
        raise DriveError(f"start: expected {_N} finite drive constants, got {p_start!r}")
    rp = ram_parameters(machine_with_drive(machine, jnp.asarray(p_start)))
    # per log: the commands per control period, the spool from them (the start's lag and delay)
    periods_cmd, spools = [], []
    for d in data:
        cmd, _, _, hh = _hold_grid(d)
        u_start, _, _, _ = _spool_path(jnp.asarray(cmd), jnp.asarray(cmd[0]), rp.spool_time_constant, p_start[10], hh)
        periods_cmd.append(cmd)
        spools.append(np.asarray(u_start)[::k])  # at the samples (period starts), (N - 1, 3)
    n_per = (m - 1) * k
    cmd_w = np.stack([periods_cmd[i][s * k:s * k + n_per] for i, s in zip(li, st)])
    # the delay reaches MAX_DELAY_S (a held one, its own value), or as far as the neighbouring window's commands go
    reach = MAX_DELAY_S if fit_delay else abs(float(p_start[10]))
    pad = min(math.ceil(reach / h) + 1, n_per) if reach > 0 else 0
    commands = _padded(cmd_w, link, first, pad)
    ph = np.stack([data[i].p_head[s:s + m] for i, s in zip(li, st)])
    pr = np.stack([data[i].p_rod[s:s + m] for i, s in zip(li, st)])
    measured = np.concatenate([np.asarray(win.q_measured), ph, pr], axis=2)
    floor = float(np.asarray(machine.hydraulics.tank_pressure))
    p_weight = 1.0 / (pressure_noise * np.maximum(np.abs(np.concatenate([ph, pr], axis=2)), floor))
    weights = np.concatenate([np.full(ph.shape, 1.0 / angle_noise), p_weight], axis=2)
    spool0 = np.stack([spools[i][min(s, spools[i].shape[0] - 1)] for i, s in zip(li, st)])
    cut = np.zeros(w) if win.cut_length is None else np.asarray(win.cut_length, np.float64)[:, 0]
    states0 = [np.asarray(win.q)[:, 0], np.asarray(win.qd)[:, 0], ph[:, 0] / PRESSURE_UNIT, pr[:, 0] / PRESSURE_UNIT, spool0]
    if soil is not None:
        states0.append(cut[:, None])
    states0 = np.concatenate(states0, axis=1)
    T = (m - 1) * data[0].dt
    p_rms = np.sqrt(np.mean(np.concatenate([ph, pr], axis=2) ** 2, axis=(0, 1)))
    scale = np.concatenate([np.full(3, 1.0 / angle_noise), np.full(3, T / angle_noise),
                            PRESSURE_UNIT / (pressure_noise * np.maximum(p_rms, floor)), np.full(3, 1.0 / SPOOL_SCALE)]
                           + ([[1.0 / angle_noise]] if soil is not None else []))
    window_geometry = window_ground = None
    if soil is not None:
        fields = ("b", "h", "V_b", "direction_offset")
        per_log = [[float(getattr(soil if (log_soils is None or log_soils[i] is None) else log_soils[i], f)) for f in fields]
                   for i in range(len(logs))]
        window_geometry = np.asarray(per_log)[li]
        window_ground = np.asarray([float(log.contact.ground_height) for log in logs])[li]
    held = tuple([False] * (_N - 1) + [not fit_delay])
    a = lambda v: jnp.asarray(v, jnp.float64)
    return DriveShooting(
        machine=machine, soil=soil, contact=None if soil is None else logs[0].contact,
        t=a(win.t), measured=a(measured), weights=a(weights), commands=a(commands), states0=a(states0), cut_start=a(cut),
        link=a(link), first=a(first * (st == 0)), defect_scale=a(continuity_weight * scale),
        z0=a(_to_z(drive_parameter_values(machine))), z_start=a(_to_z(p_start)), prior_root=a(1.0 / PRIOR_WIDTH), h=a(h),
        window_geometry=None if window_geometry is None else a(window_geometry),
        window_ground=None if window_ground is None else a(window_ground),
        log_index=li, start=st, held=held, periods=int(k), substeps=int(sub), pad=int(pad),
    )


# ----------------------------------------------------------------------------- the result


@dataclasses.dataclass
class DriveSimulationFit:
    """What :func:`fit_drive_simulation` found (NumPy arrays, SI units; order
    :data:`~identification.drive.DRIVE_PARAMETERS`).

    Attributes:
        names, units: ``(11,)``.
        estimate, std_error: ``(11,)`` the fitted values and their standard
            errors, marginal over the window states (``inf`` undetermined,
            ``0`` held).
        prior: ``(11,)`` the given machine's drive (delay 0): the weak prior's centre.
        start: the equation-error fit it started from (:class:`~identification.drive.DriveFit`).
        fitted: ``(11,)`` bool.
        correlation: ``(11, 11)`` (NaN for held or undetermined entries).
        undetermined: plain statements of what these data leave undetermined.
        singular_values: of the column-scaled marginal Jacobian.
        angle_rms: ``(3,)`` rad, RMS of the simulated minus the logged angles.
        pressure_rms: ``(3, 2)`` Pa, of each ram's head and rod pressure.
        residual_variance: of the data rows over ``dof`` (about 1 when the
            noise levels are right and the model holds).
        dof: degrees of freedom of the data rows.
        max_defect: largest continuity defect (``q`` rad, ``qd`` rad/s, ``p`` Pa,
            ``spool``, and ``cut`` m with a soil).
        windows, samples: windows used and samples per window; window_s: s;
        substeps: RK4 steps per control period; pressure_noise, angle_noise.
        machine: the given machine with the fitted drive (a negative leakage as 0).
        converged, steps, jacobians: the solver's (all stages).
        problem: the :class:`DriveShooting`; x: the solution.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    estimate: np.ndarray
    std_error: np.ndarray
    prior: np.ndarray
    start: DriveFit | None
    fitted: np.ndarray
    correlation: np.ndarray
    undetermined: tuple[str, ...]
    singular_values: np.ndarray
    angle_rms: np.ndarray
    pressure_rms: np.ndarray
    residual_variance: float
    dof: int
    max_defect: dict[str, float]
    windows: int
    samples: int
    window_s: float
    substeps: int
    pressure_noise: float
    angle_noise: float
    machine: Machine
    converged: bool
    steps: int
    jacobians: int
    problem: DriveShooting
    x: np.ndarray

    @property
    def misfit(self) -> str | None:
        """A warning when the rollouts miss the log by more than the sensors'
        noise (residual variance above :data:`MISFIT_VARIANCE`), else None."""
        if not self.residual_variance > MISFIT_VARIANCE:
            return None
        return (f"the simulated pressures and angles miss the logged ones by {self.residual_variance:.3g} times the "
                f"variance the sensors' noise ({self.pressure_noise:g} of each pressure, {self.angle_noise:g} rad) "
                "explains: an error of the held model (the links, the soil, the drive's fixed constants) or of the "
                "assumed noise levels; the drive's estimates then carry a bias larger than their standard errors")

    def as_dict(self, truth: np.ndarray | None = None) -> dict[str, Any]:
        """The report's ``hydraulic`` section; ``truth`` ``(11,)`` adds true values and errors in standard errors."""
        f = report_number
        params = parameter_entries(self, truth)
        for i, entry in enumerate(params):  # where the refinement started: the equation-error fit
            entry["start"] = None if self.start is None else f(self.start.estimate[i])
        return {
            "method": "simulation",
            "what": ("simulation error of the chamber pressures and joint angles, multiple shooting on the coupled "
                     "hydraulic plant driven by the logged spool commands (identification.drive_simulation), started "
                     "from the equation-error fit"),
            "window_s": self.window_s,
            "windows": self.windows,
            "samples_per_window": self.samples,
            "substeps_per_control_period": self.substeps,
            "noise": {"angle_rad": self.angle_noise, "pressure_relative": self.pressure_noise},
            "parameters": params,
            "correlation": [[f(x) for x in row] for row in self.correlation],
            "identifiability": {"undetermined": list(self.undetermined), "singular_values": [f(x) for x in self.singular_values]},
            "fit_rms": {"angle_rad": {n: f(self.angle_rms[j]) for j, n in enumerate(RAM_NAMES)},
                        "pressure_pa": {n: {"head": f(self.pressure_rms[j, 0]), "rod": f(self.pressure_rms[j, 1])}
                                        for j, n in enumerate(RAM_NAMES)}},
            "residual_variance": f(self.residual_variance),
            "misfit": self.misfit,
            "dof": int(self.dof),
            "max_defect": {k: f(v) for k, v in self.max_defect.items()},
            "converged": bool(self.converged),
            "steps": int(self.steps),
            "jacobians": int(self.jacobians),
            "equation_error": None if self.start is None else self.start.as_dict(truth),
        }


def initial_unknowns(problem: DriveShooting) -> jax.Array:
    """The start vector ``(11 + W n_s,)``: ``z_start``, then the window states' start values."""
    return jnp.concatenate([jnp.asarray(problem.z_start), jnp.asarray(problem.states0).reshape(-1)])


def simulate_drive_windows(fit_or_problem, x=None) -> dict[str, np.ndarray]:
    """Every window's simulated against logged signals.

    Args:
        fit_or_problem: a :class:`DriveSimulationFit` (its solution is used) or
            a :class:`DriveShooting` (with ``x``, default :func:`initial_unknowns`).
        x: ``(11 + W n_s,)`` unknowns, only with a problem.

    Returns:
        ``{"t": (W, M) s, "predicted": (W, M, 9), "measured": (W, M, 9),
        "log_index": (W,), "start": (W,)}``: angles (rad), head and rod
        pressures (Pa), boom, arm, bucket each.
    """
    if isinstance(fit_or_problem, DriveSimulationFit):
        if x is not None:
            raise ValueError("x: give it only with a DriveShooting (a fit carries its solution)")
        problem, x = fit_or_problem.problem, fit_or_problem.x
    elif isinstance(fit_or_problem, DriveShooting):
        problem = fit_or_problem
        x = initial_unknowns(problem) if x is None else x
    else:
        raise TypeError(f"fit_or_problem: expected a DriveSimulationFit or DriveShooting, got {type(fit_or_problem).__name__}")
    x = jnp.asarray(x, jnp.float64)
    n = _N + problem.n_windows * problem.n_state
    if x.shape != (n,):
        raise ValueError(f"x: expected shape ({n},), got {x.shape}")
    rows, _ = _predict(problem, x)
    return {"t": np.asarray(problem.t), "predicted": np.asarray(rows), "measured": np.asarray(problem.measured),
            "log_index": np.asarray(problem.log_index), "start": np.asarray(problem.start)}


# ----------------------------------------------------------------------------- the fit


def _run(problem, carry, soft, states_only, solver: Solver, max_steps: int, stage: str, progress, ftol=0.0, gtol=0.0):
    def advance_to(c, limit):
        return _lm_advance(problem, c, jnp.asarray(limit), jnp.asarray(soft, jnp.float64), jnp.asarray(states_only),
                           solver.rtol, solver.atol, solver.max_step, ftol, gtol)

    status = lambda c: (int(c.steps), float(c.cost), bool(c.done))
    return run_in_blocks(advance_to, carry, max_steps=int(max_steps), status=status, stage=stage, progress=progress)


def fit_drive_simulation(
    logs: Sequence[DigLog],
    data: Sequence[DriveData],
    machine: Machine,
    *,
    start: DriveFit | None = None,
    soil: AlekseevaSoil | None = None,
    log_soils: Sequence[AlekseevaSoil | None] | None = None,
    window_s: float = DEFAULT_WINDOW_S,
    angle_noise: float = 1e-4,
    pressure_noise: float = DEFAULT_PRESSURE_NOISE,
    substeps: int | None = None,
    fit_delay: bool = True,
    continuity_weight: float = 1e3,
    solver: Solver = Solver(),
    progress: Callable[[str], None] | None = None,
) -> DriveSimulationFit:
    """Fit the drive's constants by the simulation error of the pressures and
    angles (see the module docstring).

    Args:
        logs, data, machine, soil, log_soils, window_s, angle_noise,
            pressure_noise, substeps, fit_delay, continuity_weight: as
            :func:`drive_shooting_problem`'s.
        start: the equation-error fit to start from (:func:`identification.drive.fit_drive`
            on the same logs); None: the machine's drive, delay 0.
        solver: a :class:`~identification.options.Solver`: ``state_steps``
            (the window-states stage), ``max_steps`` (the full stage),
            ``max_step``, ``rtol``, ``atol``, ``svd_rtol``.
        progress: called with a line of text at each stage and about once a second.

    Raises:
        DriveError: bad input; FloatingPointError: the rollouts are not finite.
    """
    say = progress or (lambda _m: None)
    steps_progress = None if progress is None else throttled(progress)
    problem = drive_shooting_problem(logs, data, machine, start=None if start is None else start.estimate, soil=soil,
                                     log_soils=log_soils, window_s=window_s, angle_noise=angle_noise,
                                     pressure_noise=pressure_noise, substeps=substeps, fit_delay=fit_delay,
                                     continuity_weight=continuity_weight)
    w, m, n_s = problem.n_windows, problem.n_samples, problem.n_state
    say(f"drive, simulation error: {w} windows of {m} samples ({window_s:g} s), {problem.substeps} RK4 steps per control "
        f"period, {_N} constants and {w * n_s} window states")
    carry = _lm_start(problem, initial_unknowns(problem))
    carry = _run(problem, carry, _SOFT, True, solver, solver.state_steps, _STAGES[0], steps_progress, ftol=STATES_FTOL)
    if not np.isfinite(float(carry.cost)):
        raise FloatingPointError("drive, simulation error: the open-loop rollouts from the start are not finite: "
                                 "use a shorter --drive-window or start nearer the data")
    say("drive, simulation error: the drive's constants and the window states, full continuity")
    # a fresh loop state: the cost and normal equations change with the continuity's weight
    first = int(carry.steps), int(carry.accepted)
    carry = _lm_start(problem, carry.x)
    carry = _run(problem, carry, 1.0, False, solver, solver.max_steps, _STAGES[1], steps_progress, gtol=FINAL_GTOL)
    x = np.asarray(carry.x)
    blocks = tuple(np.asarray(b) for b in carry.aux)
    cost = float(carry.cost)
    if not np.isfinite(cost):
        raise FloatingPointError(f"drive, simulation error: the cost is {cost} at the end (the rollouts diverged)")
    return _result(problem, x, blocks, start=start, solver=solver, steps=first[0] + int(carry.steps),
                   jacobians=first[1] + int(carry.accepted), converged=bool(carry.converged), window_s=float(window_s),
                   pressure_noise=float(pressure_noise), angle_noise=float(angle_noise), data=data)


def _result(problem: DriveShooting, x, blocks, *, start, solver, steps, jacobians, converged, window_s, pressure_noise,
            angle_noise, data) -> DriveSimulationFit:
    w, n_s, m = problem.n_windows, problem.n_state, problem.n_samples
    z = np.where(np.asarray(problem.held), np.asarray(problem.z_start), x[:_N])
    p_hat = np.asarray(_to_p(jnp.asarray(z)))
    free = np.flatnonzero(~np.asarray(problem.held))
    red = np.asarray(_projected_rows(problem, tuple(jnp.asarray(b) for b in blocks), jnp.asarray(x)))[:, free]
    r_data = blocks[0].reshape(-1)
    n_links = int(np.sum(np.asarray(problem.link)))
    n_pins = int(np.sum(np.asarray(problem.first))) if problem.soil is not None else 0
    n_rows = r_data.size - (w * n_s - n_links * n_s - n_pins)  # the data rows less the window states they fix
    if n_rows - free.size <= 0:
        raise DriveError(f"logs: {r_data.size} data rows leave no degrees of freedom for {free.size} drive constants and "
                         f"{w} window states: give longer logs or longer windows (--drive-window)")
    std_z, cov, corr_f, sigma2, dof, s, null, zero, norms = _uncertainty(red, r_data, n_rows, solver.svd_rtol)
    dp_dz = np.where(_LOG, p_hat, _SCALE)[free]
    std = np.zeros(_N)
    std[free] = np.where(np.isfinite(std_z), std_z * np.abs(dp_dz), np.inf)
    std[free[zero]] = np.inf
    corr = np.full((_N, _N), np.nan)
    corr[np.ix_(free, free)] = corr_f
    lost = (np.sum(null**2, axis=0) > _LOADING_TOL) | zero
    statements = _statements(free, lost, zero, null, s[s <= solver.svd_rtol * s[0]] if s.size else s, p_hat, std, data)
    rows = blocks[0].reshape(w, m, 9) / np.asarray(problem.weights)
    angle_rms = np.sqrt(np.mean(rows[:, :, :3] ** 2, axis=(0, 1)))
    pressure_rms = np.sqrt(np.mean(rows[:, :, 3:] ** 2, axis=(0, 1))).reshape(2, 3).T
    ends, states = blocks[1], x[_N:].reshape(w, n_s)
    link = np.asarray(problem.link) > 0
    defect = (ends[:-1] - states[1:])[link[:-1]] if w > 1 else np.zeros((0, n_s))
    absmax = lambda a: float(np.max(np.abs(a))) if a.size else 0.0
    max_defect = {"q": absmax(defect[:, :3]), "qd": absmax(defect[:, 3:6]), "p": PRESSURE_UNIT * absmax(defect[:, 6:12]),
                  "spool": absmax(defect[:, 12:15])}
    if problem.soil is not None:
        max_defect["cut"] = absmax(defect[:, 15])
    return DriveSimulationFit(
        names=DRIVE_PARAMETERS, units=DRIVE_UNITS, estimate=p_hat, std_error=std,
        prior=np.asarray(_to_p(problem.z0)), start=start, fitted=~np.asarray(problem.held), correlation=corr,
        undetermined=tuple(statements), singular_values=s, angle_rms=angle_rms, pressure_rms=pressure_rms,
        residual_variance=float(sigma2), dof=int(dof), max_defect=max_defect, windows=w, samples=m, window_s=window_s,
        substeps=problem.substeps, pressure_noise=pressure_noise, angle_noise=angle_noise,
        machine=_fitted_machine(problem.machine, p_hat), converged=converged, steps=steps, jacobians=jacobians,
        problem=problem, x=x,
    )
