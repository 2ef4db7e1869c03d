"""Levenberg-Marquardt for every least-squares problem of the project.

One algorithm serves the gain tuner (:mod:`tuning.tuner`), the
simulation-error fit by multiple shooting
(:mod:`identification.simulation_error`), the equation-error fit
(:mod:`identification.equation_error`) and the nearest physical machine of
the least-squares pipeline (:mod:`identification.identify`). They differ only
in how the damped normal equations are solved, so that part is pluggable: a
*normal-equations solve* (:class:`NormalSolve`) says how to take the diagonal
of ``H = J^T J``, how to multiply by ``H``, and how to solve ``(H + diag(d))
step = -g``. :class:`DenseSolve` works on dense ``(n, n)`` matrices
(:class:`DenseNormal`); :class:`identification.block_normal.BlockSolve` keeps
multiple shooting's block-tridiagonal structure. The unknowns are always one
flat vector ``x`` ``(n,)``.

One iteration, given the current point ``x`` (cost ``f = 0.5 |r|^2``, normal
equations ``H``, ``g = J^T r``) and a trial point ``x + s`` proposed from them:

* the trial's cost alone is evaluated; the step is taken when the ratio
  ``rho`` of the actual to the predicted reduction ``-(g.s) - s.H.s / 2``
  exceeds :attr:`LMOptions.accept_ratio` (with 0: when the cost falls at
  all), and only then are the normal equations evaluated at the new point, so
  a rejected trial costs one residual evaluation;
* the damping ``lam`` is updated (:attr:`LMOptions.damping_rule`): Nielsen's
  rule, ``lam max(1/down, 1 - (2 rho - 1)^3)`` after a taken step and ``lam
  nu`` with ``nu`` doubling after each rejection, or fixed factors;
* the next trial solves ``(H + diag(lam d + ridge)) s = -g`` with Marquardt's
  scaling ``d = max(diag(H), floor max(diag(H)))`` (a column without effect
  is still damped), limits the step (:attr:`LMOptions.step_limit`) and, with
  bounds, holds the unknowns at a bound that the step would cross (an active
  set) and projects the trial onto the bounds.

The loop (:func:`advance`) stops when a taken step moves every unknown by at
most ``atol + rtol |x|`` and the cost by at most ``atol + rtol f``; when a
taken step lowers the cost by at most ``ftol f``; when it lowers it by at most
``gtol f`` and the next step promises no more; when a taken step leaves a
next trial that promises at most ``ptol f`` (the residuals would change by at
most ``sqrt(ptol) |r|``: a minimum with a nonzero residual, where the cost's
rounding would soon hide any reduction); when the damping exceeds
``damping_max``; or at its step limit. It runs in one ``lax.while_loop`` whose
step limit is a run-time value, so one compiled program serves every block of
steps between progress reports. Callers that must judge each trial on the host
(the tuner checks its spec after every simulation) use the pieces directly:
:func:`propose`, :func:`acceptance`, :func:`update_damping`.

:func:`least_squares` is the whole solver for a residual function with a
dense Jacobian (forward mode). Enable float64 before calling for the default
tolerances to make sense.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp

from exdyn_jax._pytree import pytree_dataclass, static_field

DAMPING_RULES = ("nielsen", "factors")  # how the damping changes after a taken or rejected step
STEP_LIMITS = ("clip", "scale")  # how a step larger than max_step is limited

# Rounds of the active set on the bounds: each round holds the unknowns at a
# bound that the last solve's step would cross, and solves again.
ACTIVE_SET_ROUNDS = 4


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@pytree_dataclass
class LMOptions:
    """Settings of the Levenberg-Marquardt solver (a pytree).

    The numbers are leaves, so a compiled loop takes them at run time (one
    program for every stage of a fit and every tolerance); the two rules are
    static. Plain Python numbers are checked when the object is made.

    Attributes:
        max_steps: most iterations (evaluated trial points) of
            :func:`least_squares`; :func:`advance` takes its limit per call.
        rtol, atol: stop when a taken step changes every unknown by at most
            ``atol + rtol |x|`` and the cost by at most ``atol + rtol f``.
        ftol: stop when a taken step lowers the cost by at most ``ftol f``
            (0: off).
        gtol: stop when a taken step lowers the cost by at most ``gtol f`` and
            the next trial's predicted reduction is at most ``gtol f`` too (0: off).
        ptol: stop when, after a taken step, the next trial's predicted
            reduction is at most ``ptol f`` in magnitude (0: off). That reduction is at
            least ``|J s|^2 / 2`` for the damped step ``s``, so the step would
            change the residuals by at most ``sqrt(ptol) |r|`` to first order:
            a test of the gradient in the metric of the damped normal
            equations, for fits whose minimum has a nonzero residual.
        max_step: the step limit, a scalar or ``(n,)`` per unknown (``inf``: none).
        damping: the initial damping ``lam`` (relative to the scaled diagonal).
        damping_up: ``"nielsen"``: the first growth factor after a rejection
            (it doubles with every further one); ``"factors"``: the factor of
            every rejection.
        damping_down: the largest division of the damping after a taken step
            (``"factors"``: the division of every taken step).
        damping_min: the damping never goes below this after a taken step.
        damping_max: the loop stops when the damping exceeds this.
        accept_ratio: least ratio of actual to predicted reduction of a taken
            step; 0 takes every step that lowers the cost.
        diagonal_floor: Marquardt's scale of an unknown is at least this
            fraction of the largest diagonal entry of ``H``; ``None``: the
            dtype's machine epsilon.
        ridge: added to the damped diagonal, independent of ``lam``.
        bound_tol: an unknown within this of a bound counts as on it.
        damping_rule: one of :data:`DAMPING_RULES` (static).
        step_limit: one of :data:`STEP_LIMITS` (static): ``"clip"`` each
            entry at ``max_step``, or ``"scale"`` the whole step until its
            largest entry is ``max_step``.
    """

    max_steps: Any = 100
    rtol: Any = 1e-10
    atol: Any = 1e-12
    ftol: Any = 0.0
    gtol: Any = 0.0
    ptol: Any = 0.0
    max_step: Any = math.inf
    damping: Any = 1e-3
    damping_up: Any = 2.0
    damping_down: Any = 3.0
    damping_min: Any = 1e-9
    damping_max: Any = 1e16
    accept_ratio: Any = 1e-4
    diagonal_floor: Any = None
    ridge: Any = 0.0
    bound_tol: Any = 1e-9
    damping_rule: str = static_field(default="nielsen")
    step_limit: str = static_field(default="clip")

    def __post_init__(self):
        if self.damping_rule not in DAMPING_RULES:
            raise ValueError(f"LMOptions.damping_rule: expected one of {DAMPING_RULES}, got {self.damping_rule!r}")
        if self.step_limit not in STEP_LIMITS:
            raise ValueError(f"LMOptions.step_limit: expected one of {STEP_LIMITS}, got {self.step_limit!r}")
        if _is_number(self.max_steps) and not (isinstance(self.max_steps, int) and self.max_steps >= 0):
            raise ValueError(f"LMOptions.max_steps: must be an integer >= 0, got {self.max_steps!r}")
        for name in ("rtol", "atol", "ftol", "gtol", "ptol", "ridge", "accept_ratio", "bound_tol", "damping_min"):
            value = getattr(self, name)
            if _is_number(value) and not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"LMOptions.{name}: must be a finite number >= 0, got {value!r}")
        for name in ("damping", "damping_max", "max_step"):
            value = getattr(self, name)
            if _is_number(value) and not value > 0:
                raise ValueError(f"LMOptions.{name}: must be positive, got {value!r}")
        for name in ("damping_up", "damping_down"):
            value = getattr(self, name)
            if _is_number(value) and not value > 1:
                raise ValueError(f"LMOptions.{name}: must be a factor above 1, got {value!r}")
        if _is_number(self.diagonal_floor) and not 0 <= self.diagonal_floor < 1:
            raise ValueError(f"LMOptions.diagonal_floor: must be in [0, 1) or None, got {self.diagonal_floor!r}")


# ----------------------------------------------------------------------------- normal equations


class NormalSolve(Protocol):
    """How the solver works with one form of the normal equations.

    ``normal`` is whatever the evaluation returns (a pytree: :class:`DenseNormal`,
    :class:`identification.block_normal.BlockNormal`); vectors are flat ``(n,)``.
    An implementation is a hashable object without array fields (it is a
    static argument of compiled functions).
    """

    def diagonal(self, normal) -> jax.Array:
        """``diag(H)`` ``(n,)``."""

    def gradient(self, normal) -> jax.Array:
        """``g = J^T r`` ``(n,)``."""

    def curvature(self, normal, v) -> jax.Array:
        """``v^T H v`` (a scalar) for ``v`` ``(n,)``."""

    def solve(self, normal, damping) -> jax.Array:
        """The step ``-(H + diag(damping))^{-1} g`` ``(n,)`` for ``damping`` ``(n,)``."""

    def hold(self, normal, held) -> Any:
        """``normal`` with the unknowns where ``held`` ``(n,)`` (bool) is true
        held: their rows and columns those of the identity, their gradient
        zero, so that a step leaves them where they are."""


class DenseNormal(NamedTuple):
    """Dense normal equations: ``hessian`` ``(n, n)`` (``J^T J``) and ``gradient`` ``(n,)`` (``J^T r``)."""

    hessian: jax.Array
    gradient: jax.Array


@dataclasses.dataclass(frozen=True)
class DenseSolve:
    """:class:`NormalSolve` of :class:`DenseNormal`: an LU solve of the damped ``(n, n)`` system."""

    def diagonal(self, normal: DenseNormal):
        return jnp.diag(normal.hessian)

    def gradient(self, normal: DenseNormal):
        return normal.gradient

    def curvature(self, normal: DenseNormal, v):
        return v @ (normal.hessian @ v)

    def solve(self, normal: DenseNormal, damping):
        return -jnp.linalg.solve(normal.hessian + jnp.diag(damping), normal.gradient)

    def hold(self, normal: DenseNormal, held):
        h = normal.hessian
        cross = held[:, None] | held[None, :]
        return DenseNormal(jnp.where(cross, jnp.eye(h.shape[0], dtype=h.dtype), h), jnp.where(held, 0.0, normal.gradient))


def dense_normal(jacobian, residual) -> tuple[DenseNormal, jax.Array]:
    """``(DenseNormal(J^T J, J^T r), 0.5 |r|^2)`` from ``J`` ``(m, n)`` and ``r`` ``(m,)``."""
    return DenseNormal(jacobian.T @ jacobian, jacobian.T @ residual), 0.5 * (residual @ residual)


# ----------------------------------------------------------------------------- the pieces of one iteration


def acceptance(options: LMOptions, cost, trial_cost, predicted):
    """Whether a trial is taken: ``(accepted, rho, actual)``.

    ``actual = cost - trial_cost``; ``rho`` is ``actual / predicted`` (0 where
    the predicted reduction is not positive, 1 at the start point, whose cost
    ``inf`` means not yet evaluated). A trial is taken where its cost is
    finite and ``rho > accept_ratio``, or with ``accept_ratio`` 0 where the
    cost fell."""
    actual = cost - trial_cost
    rho = actual / jnp.where(predicted > 0, predicted, jnp.inf)
    rho = jnp.where(jnp.isinf(cost), 1.0, rho)
    taken = jnp.where(options.accept_ratio > 0, rho > options.accept_ratio, (actual > 0) | jnp.isinf(cost))
    return jnp.isfinite(trial_cost) & taken, rho, actual


def update_damping(options: LMOptions, damping, growth, accepted, rho):
    """The damping and its growth factor after a trial: ``(damping, growth)``.

    ``"nielsen"``: taken, ``max(damping_min, lam max(1/damping_down, 1 - (2
    rho - 1)^3))`` and the growth factor back to ``damping_up``; rejected,
    ``lam nu`` and ``nu`` doubled. ``"factors"``: taken, ``max(lam /
    damping_down, damping_min)``; rejected, ``lam damping_up`` (``nu`` unused)."""
    if options.damping_rule == "nielsen":
        shrink = jnp.maximum(1.0 / options.damping_down, 1.0 - (2.0 * rho - 1.0) ** 3)
        damping = jnp.where(accepted, jnp.maximum(options.damping_min, damping * shrink), damping * growth)
        growth = jnp.where(accepted, options.damping_up, 2.0 * growth)
        return damping, growth
    damping = jnp.where(accepted, jnp.maximum(damping / options.damping_down, options.damping_min), damping * options.damping_up)
    return damping, growth


def propose(options: LMOptions, solve: NormalSolve, x, normal, damping, *, lower=None, upper=None):
    """The next trial point from ``x`` ``(n,)``: ``(trial, predicted)``.

    Solves the damped normal equations with Marquardt's scaling (see the
    module docstring), limits the step, and with ``lower``/``upper`` (scalars
    or ``(n,)``; ``None``: unbounded) holds the unknowns on a bound that the
    step would cross (:data:`ACTIVE_SET_ROUNDS` rounds) and projects the trial
    onto the bounds. ``predicted`` is the reduction ``-(g.s) - s.H.s / 2`` that
    the quadratic model promises for the step ``s`` taken."""
    d = solve.diagonal(normal)
    floor = jnp.finfo(d.dtype).eps if options.diagonal_floor is None else options.diagonal_floor
    d = jnp.maximum(d, floor * jnp.max(d))
    scaled = damping * d + options.ridge
    bounded = lower is not None or upper is not None
    if not bounded:
        step = solve.solve(normal, scaled)
    else:
        lo = -jnp.inf if lower is None else lower
        hi = jnp.inf if upper is None else upper
        at_lower = jnp.broadcast_to(x <= lo + options.bound_tol, x.shape)
        at_upper = jnp.broadcast_to(x >= hi - options.bound_tol, x.shape)
        held = jnp.zeros(x.shape, bool)
        for _ in range(ACTIVE_SET_ROUNDS):
            step = jnp.where(held, 0.0, solve.solve(solve.hold(normal, held), scaled))
            held = held | (at_upper & (step > 0)) | (at_lower & (step < 0))
    if options.step_limit == "clip":
        step = jnp.clip(step, -options.max_step, options.max_step)
    else:
        step = step * jnp.minimum(1.0, options.max_step / jnp.maximum(jnp.max(jnp.abs(step)), 1e-300))
    trial = x + step
    if bounded:
        trial = jnp.clip(trial, lo, hi)
        step = trial - x
    predicted = -(solve.gradient(normal) @ step) - 0.5 * solve.curvature(normal, step)
    return trial, predicted


# ----------------------------------------------------------------------------- the loop


class LMState(NamedTuple):
    """The loop state of :func:`advance` (a pytree of arrays).

    Attributes:
        x: ``(n,)`` the current point. cost: its ``0.5 |r|^2`` (``inf``
            before the first evaluation).
        normal: the normal equations at ``x`` (with the held unknowns held).
        aux: what the evaluation returns beside them at ``x`` (e.g. the
            window blocks of the simulation-error fit), or ``None``.
        trial: ``(n,)`` the next point to try; predicted: its predicted reduction.
        damping, growth: ``lam`` and Nielsen's ``nu``.
        steps: trial points evaluated; accepted: of them taken.
        done: the loop has stopped; converged: by a stopping test (not by
            its damping or a non-finite start).
        probe: evaluate the trial's cost and stop without taking it (the cost
            of a point by the same compiled program).
        trial_cost: the cost of the last trial evaluated.
    """

    x: jax.Array
    cost: jax.Array
    normal: Any
    aux: Any
    trial: jax.Array
    predicted: jax.Array
    damping: jax.Array
    growth: jax.Array
    steps: jax.Array
    accepted: jax.Array
    done: jax.Array
    converged: jax.Array
    probe: jax.Array
    trial_cost: jax.Array


def init(options: LMOptions, x0, normal, aux=None) -> LMState:
    """The state before the first evaluation, from ``x0`` ``(n,)``.

    ``normal`` and ``aux``: placeholders with the shapes and dtypes of the
    evaluation's outputs (their values are never used: the first iteration
    evaluates ``x0`` itself). Every leaf is strongly typed, so the state a
    compiled loop returns has the types of the one it was given."""
    x0 = jnp.asarray(x0)
    dtype = x0.dtype
    state = LMState(
        x=x0, cost=jnp.asarray(jnp.inf, dtype), normal=normal, aux=aux, trial=x0, predicted=jnp.asarray(1.0, dtype),
        damping=jnp.asarray(options.damping, dtype), growth=jnp.asarray(options.damping_up, dtype),
        steps=jnp.asarray(0), accepted=jnp.asarray(0), done=jnp.asarray(False), converged=jnp.asarray(False),
        probe=jnp.asarray(False), trial_cost=jnp.asarray(jnp.inf, dtype),
    )
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=jnp.result_type(a)), state)


def advance(options: LMOptions, solve: NormalSolve, cost_fn: Callable, evaluate: Callable, state: LMState, limit, *,
            held=None, lower=None, upper=None) -> LMState:
    """Iterations from ``state`` until its step counter reaches ``limit`` or it stops.

    Args:
        options: :class:`LMOptions` (``max_steps`` unused: ``limit`` counts).
        solve: the :class:`NormalSolve` of the normal equations ``evaluate`` returns.
        cost_fn: ``cost_fn(x) -> 0.5 |r(x)|^2`` (the cheap evaluation of a trial).
        evaluate: ``evaluate(x) -> (normal, cost, aux)`` at a taken point.
        state: from :func:`init` or an earlier call.
        limit: the step counter to stop at (traced: one program for every limit).
        held: ``(n,)`` bool, unknowns to leave where they are, or ``None``.
        lower, upper: bounds (scalars or ``(n,)``), or ``None``.

    Returns:
        the :class:`LMState` after the last iteration. Traceable (use it inside
        ``jax.jit``)."""

    def evaluate_held(x):
        normal, cost, aux = evaluate(x)
        return (normal if held is None else solve.hold(normal, held)), cost, aux

    def cond(s: LMState):
        return (s.steps < limit) & ~s.done

    def body(s: LMState):
        cost_trial = cost_fn(s.trial)
        ok, rho, actual = acceptance(options, s.cost, cost_trial, s.predicted)
        ok = ok & ~s.probe
        # the normal equations only where the step is taken (a conditional: one branch runs)
        normal, cost_new, aux = jax.lax.cond(ok, lambda: evaluate_held(s.trial), lambda: (s.normal, s.cost, s.aux))
        ok = ok & jnp.isfinite(cost_new) & jnp.all(jnp.isfinite(solve.gradient(normal)))
        step = s.trial - s.x
        small = jnp.all(jnp.abs(step) <= options.atol + options.rtol * jnp.abs(s.x)) & (
            jnp.abs(actual) <= options.atol + options.rtol * cost_trial)
        # the cost has stopped falling: a creep along a flat valley of the cost
        small = small | (jnp.isfinite(s.cost) & (actual <= options.ftol * cost_trial))
        pick = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)
        x, normal, aux, cost = pick((s.trial, normal, aux, cost_new), (s.x, s.normal, s.aux, s.cost))
        damping, growth = update_damping(options, s.damping, s.growth, ok, rho)
        trial, predicted = propose(options, solve, x, normal, damping, lower=lower, upper=upper)
        # the cost has stopped falling and the next step promises no more
        small = small | (jnp.isfinite(s.cost) & (actual <= options.gtol * cost_trial) & (predicted <= options.gtol * cost))
        # the next step would hardly change the residuals (off at ptol 0; the magnitude, since a
        # clipped step, whose direction changed, can promise a rise)
        small = small | ((options.ptol > 0) & (jnp.abs(predicted) <= options.ptol * cost))
        # a start point whose residuals are not finite ends the loop: nothing to descend from
        done = (ok & small) | (damping > options.damping_max) | (jnp.isinf(s.cost) & ~ok)
        return LMState(x=x, cost=cost, normal=normal, aux=aux, trial=trial, predicted=predicted, damping=damping, growth=growth,
                       steps=s.steps + 1, done=done | s.probe, accepted=s.accepted + ok.astype(s.accepted.dtype),
                       converged=ok & small, probe=s.probe, trial_cost=cost_trial)

    return jax.lax.while_loop(cond, body, state)


class LMResult(NamedTuple):
    """What :func:`least_squares` returns (arrays).

    Attributes:
        x: ``(n,)`` the solution. cost: ``0.5 |r(x)|^2``.
        steps: trial points evaluated (residual evaluations after the first).
        accepted: steps taken (Jacobian evaluations after the first).
        converged: a stopping test held before the step limit.
    """

    x: jax.Array
    cost: jax.Array
    steps: jax.Array
    accepted: jax.Array
    converged: jax.Array


def least_squares(residual: Callable, x0, args=None, options: LMOptions = LMOptions(), *, held=None, lower=None,
                  upper=None) -> LMResult:
    """Minimise ``0.5 |residual(x, args)|^2`` from ``x0`` ``(n,)``.

    The Jacobian is ``jax.jacfwd``'s (``(m, n)``, dense), the normal equations
    are solved by :class:`DenseSolve`, for at most ``options.max_steps``
    trial points. Traceable: call it inside ``jax.jit`` for one compiled
    program. ``held``, ``lower``, ``upper`` as :func:`advance`'s."""
    x0 = jnp.asarray(x0)
    fun = lambda x: residual(x, args)

    def cost_fn(x):
        r = fun(x)
        return 0.5 * (r @ r)

    def evaluate(x):
        normal, cost = dense_normal(jax.jacfwd(fun)(x), fun(x))
        return normal, cost, None

    n = x0.shape[0]
    placeholder = DenseNormal(jnp.eye(n, dtype=x0.dtype), jnp.zeros(n, x0.dtype))
    state = advance(options, DenseSolve(), cost_fn, evaluate, init(options, x0, placeholder), options.max_steps,
                    held=held, lower=lower, upper=upper)
    return LMResult(state.x, state.cost, state.steps, state.accepted, state.converged)


__all__ = [
    "ACTIVE_SET_ROUNDS",
    "DAMPING_RULES",
    "STEP_LIMITS",
    "DenseNormal",
    "DenseSolve",
    "LMOptions",
    "LMResult",
    "LMState",
    "NormalSolve",
    "acceptance",
    "advance",
    "dense_normal",
    "init",
    "least_squares",
    "propose",
    "update_damping",
]
