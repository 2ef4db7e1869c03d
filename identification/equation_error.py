"""The physically consistent fit on the equation error (estimator b).

Where :mod:`identification.least_squares` fits the linear base parameters,
this module fits the *physical* constants themselves, so that every estimate
is a machine and a soil that exist:

* per link i = 2, 3, 4 (boom, arm, bucket): ``mass_i`` (kg),
  ``com_distance_i`` (m, from the proximal joint), ``com_angle_i`` (rad, signed
  from the link line O_{i-1} -> O_i) and the centroidal ``inertia_zz_i``
  (kg m^2);
* friction: ``viscous2..4`` (N m s/rad) and ``coulomb2..4`` (N m), the Coulomb
  shape ``tanh(qd / velocity_scale)`` fixed by the machine;
* soil (Alekseeva, eq. 86): ``k_s`` (N/m^2), ``mu N`` (N) and ``eps`` (N/m^3),
  with ``k_p``, ``N``, the slice ``b h``, ``V_b`` and the force direction taken
  from the given soil (``mu = (mu N) / N``): only the products with ``k_p``
  reach the forces, so ``k_p`` is held and the other three carry them.

Unknowns ``z`` ``(21,)``: the logarithm of every positive constant (all of the
above except the three centre-of-mass angles, which are free). Masses,
distances, inertias, friction and soil constants therefore stay positive by
construction, whatever the optimiser does.

Residual, per sample k and joint j::

    r_kj = w_kj * (Gamma(q_k) F_k - inverse_dynamics(machine(z), q_k, qd_k, qdd_k, f_tip=F_tip(soil(z))))_j

with ``w`` the weights (default: 1 / RMS of each joint's measured torque, so
the joints count alike and the loss is dimensionless), ``F_tip`` the
simulator's own soil force (:func:`exdyn_jax.soil.tip_force`) at the recorded
cut length. The loss, with optional Gaussian priors of width ``s_p`` around the
start values ``z0`` (relative widths for the log-parameters, radians for the
angles)::

    L(z) = [ sum r^2 + prior_weight * sum_p ((z_p - z0_p) / s_p)^2 ] / (2 M)

(M = 3 N equations). It is a nonlinear least-squares problem in ``z``, and
by default the project's Levenberg-Marquardt solves it (``method="lm"``:
:func:`exdyn_jax.levenberg_marquardt.least_squares` on the stacked residual,
exact Jacobians by forward mode, a dense solve, every entry of a step clipped
at :data:`LM_MAX_STEP`, one compiled call). Gradient descent with optax is
there too (``"lbfgs"``, ``optax.lbfgs`` with its zoom line search, or
``"adam"``), in one jit-compiled loop (``lax.while_loop`` or ``lax.scan``).
Both reach the same loss; Levenberg-Marquardt in far fewer steps (see
``docs/identification-ls.md``).

Uncertainty: the Gauss-Newton approximation at the optimum. ``J`` = ``jax.jacfwd``
of the stacked residual (data rows, then the prior rows
``sqrt(prior_weight) (z - z0) / s``) with respect to the fitted entries of
``z``; its columns are scaled to unit norm and factorised by SVD; singular
values at most ``rtol`` times the largest are directions the data (and
priors) do not determine, reported in words, and never inverted. On the
rest, ``cov_z = sigma^2 (J^T J)^+`` with ``sigma^2 = ||r||^2 / (M - rank)``
(the data residual): standard errors of the log-parameters are relative
errors; those of the physical values follow by the delta method
(``p * se(log p)``). A parameter whose squared loading on undetermined
directions exceeds 1e-6 gets an infinite standard error. Without priors the
physical constants are *not* all identifiable: the boom's mass has no effect,
the arm's and bucket's masses act only with the links inboard, and ``mu N``
only adds to ``k_s b h`` for one slice (see ``docs/identification-ls.md``);
the fit lands on one of the equivalent machines, and its base parameters are
what the data determine.

Several digs, one machine (``soil_groups``): an ``(N,)`` integer array gives
each sample's dig ``0..G-1``. The 18 machine constants stay shared and every
dig gets its own ``k_s``, ``mu N``, ``eps``: ``z`` has ``18 + 3 G`` entries
(:func:`physical_names`, e.g. ``"k_s[dig 1]"``) and the vmapped residual
gathers each sample's soil constants by its dig. ``k_p``, ``N`` and the
geometry are held as given (scalars, or ``(N,)`` leaves, e.g. each dig's
slice ``h``).

Enable float64 (``jax.config.update("jax_enable_x64", True)``) before calling.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from exdyn_jax.pytree import pytree_dataclass, static_field
from exdyn_jax.dynamics import inverse_dynamics
from exdyn_jax.kinematics import tip_position, tip_velocity
from exdyn_jax.levenberg_marquardt import LMOptions, least_squares
from exdyn_jax.machine import Machine
from exdyn_jax.soil import AlekseevaSoil, SoilContact, tip_force
from identification.least_squares import (
    _check_time,
    _row_weights,
    check_soil_groups,
    joint_torques,
)
from identification.progress import FitProgress, ProgressFn, run_in_blocks, strongly_typed
from identification.regressor import (
    FRICTION_NAMES,
    LINK_LABELS,
    TooFewEquations,
    _as_samples,
    _check_soil_inputs,
    _per_sample_axes,
    inertial_vector,
    parameter_vector,
)

_LINK_FIELDS = ("mass", "com_distance", "com_angle", "inertia_zz")
_LINK_UNITS = ("kg", "m", "rad", "kg m^2")
SOIL_PHYSICAL_NAMES = ("k_s", "mu N", "eps")
PHYSICAL_NAMES = (
    tuple(f"{field}{i}" for i in LINK_LABELS for field in _LINK_FIELDS) + FRICTION_NAMES + SOIL_PHYSICAL_NAMES
)
PHYSICAL_UNITS = (
    tuple(u for _ in LINK_LABELS for u in _LINK_UNITS) + ("N m s/rad",) * 3 + ("N m",) * 3 + ("N/m^2", "N", "N/m^3")
)
N_PHYSICAL = len(PHYSICAL_NAMES)  # 21
# True where z is the logarithm of the constant; the angles are free.
IS_LOG = np.array([not name.startswith("com_angle") for name in PHYSICAL_NAMES])
GROUPS = {
    "inertial": tuple(range(12)),
    "friction": tuple(range(12, 18)),
    "soil": tuple(range(18, 21)),
}
METHODS = ("lm", "lbfgs", "adam")
_DEFAULT_STEPS = {"lm": 200, "lbfgs": 1000, "adam": 3000}
_DEFAULT_LEARNING_RATE = {"lm": None, "lbfgs": None, "adam": 1e-2}
# lm: the solver's relative and absolute step and cost tolerances; lbfgs: the
# largest gradient entry of the loss
_DEFAULT_TOL = {"lm": 1e-8, "lbfgs": 1e-13, "adam": None}
# Levenberg-Marquardt's largest change of one unknown per step: a factor e of
# a physical constant (the unknowns are logarithms) or one radian of an angle.
# Marquardt's scaling damps a column of almost no effect (a constant in a
# direction the data hardly see) almost not at all, so without a limit one
# step can send such a constant to zero or infinity, where its column
# vanishes and the fit stalls at a stationary point with a nonzero residual.
LM_MAX_STEP = 1.0
# Levenberg-Marquardt's least ptol: a smaller promised reduction of the cost
# is lost in its rounding, so the trial could not be judged and the run would
# end on its damping limit instead of a stopping test.
LM_PTOL_FLOOR = 100 * float(np.finfo(np.float64).eps)
# A fitted parameter whose squared loading on the undetermined directions
# exceeds this gets an infinite standard error (as in least_squares).
_LOADING_TOL = 1e-6


N_MACHINE_PHYSICAL = 18  # the machine's constants, shared by all digs


def physical_names(n_digs: int | None = None) -> tuple[str, ...]:
    """Names of the physical constants: :data:`PHYSICAL_NAMES` (21) for one
    soil, else the 18 machine constants and per dig ``"k_s[dig g]"``,
    ``"mu N[dig g]"``, ``"eps[dig g]"`` (``18 + 3 G``)."""
    if n_digs is None:
        return PHYSICAL_NAMES
    return PHYSICAL_NAMES[:N_MACHINE_PHYSICAL] + tuple(
        f"{name}[dig {g}]" for g in range(n_digs) for name in SOIL_PHYSICAL_NAMES
    )


def physical_units(n_digs: int | None = None) -> tuple[str, ...]:
    """Units of :func:`physical_names` (SI)."""
    if n_digs is None:
        return PHYSICAL_UNITS
    return PHYSICAL_UNITS[:N_MACHINE_PHYSICAL] + PHYSICAL_UNITS[N_MACHINE_PHYSICAL:] * n_digs


def _is_log_mask(size: int) -> np.ndarray:
    """``IS_LOG`` for a vector of ``18 + 3 G`` constants (every soil constant is positive)."""
    if size < N_MACHINE_PHYSICAL or (size - N_MACHINE_PHYSICAL) % 3:
        raise ValueError(f"z: expected 18 + 3 G entries (G soils), got {size}")
    return np.concatenate([IS_LOG[:N_MACHINE_PHYSICAL], np.ones(size - N_MACHINE_PHYSICAL, bool)])


def unconstrained_names(n_digs: int | None = None) -> tuple[str, ...]:
    """Names of the entries of ``z``: ``"log mass2"``, ..., ``"com_angle2"``, ...
    (with ``n_digs``, the soil entries name their dig: ``"log k_s[dig 1]"``)."""
    names = physical_names(n_digs)
    return tuple(f"log {n}" if lg else n for n, lg in zip(names, _is_log_mask(len(names))))


# ----------------------------------------------------------------------------- parameter maps


def physical_values(machine: Machine, soil: AlekseevaSoil | None = None) -> np.ndarray:
    """The 21 physical constants of a machine and soil, ``(21,)`` numpy (SI).

    Order as :data:`PHYSICAL_NAMES`; the soil entries are ``k_s``, ``mu N``,
    ``eps`` (zero without a soil).
    """
    lk, fr = machine.links, machine.friction
    per_link = np.stack([np.asarray(getattr(lk, f), np.float64) for f in _LINK_FIELDS], axis=-1).reshape(-1)
    soil_part = np.zeros(3)
    if soil is not None:
        soil_part = np.array([np.asarray(x, np.float64) for x in (soil.k_s, soil.mu * soil.N, soil.eps)])
    return np.concatenate([per_link, np.asarray(fr.viscous, np.float64), np.asarray(fr.coulomb, np.float64), soil_part])


def to_unconstrained(p):
    """``z`` from physical values ``p`` ``(21,)`` (or ``(18 + 3 G,)``): log of the positive ones."""
    p = jnp.asarray(p)
    is_log = _is_log_mask(p.shape[-1])
    return jnp.where(is_log, jnp.log(jnp.where(is_log, p, 1.0)), p)


def to_physical(z):
    """Physical values ``(21,)`` (or ``(18 + 3 G,)``) from ``z``: exp of the log entries."""
    z = jnp.asarray(z)
    is_log = _is_log_mask(z.shape[-1])
    return jnp.where(is_log, jnp.exp(jnp.where(is_log, z, 0.0)), z)


def machine_with_physical(machine: Machine, p) -> Machine:
    """``machine`` with the inertial and friction constants of ``p`` ``(21,)``.

    The 3-D moments ``inertia_xx``, ``inertia_yy`` (unused by the digging
    model) keep their ratios to ``inertia_zz`` so that a saved machine stays
    physical. Everything else (kinematics, rams, limits, velocity scale) is
    ``machine``'s.
    """
    p = jnp.asarray(p)
    per_link = p[:12].reshape(3, 4)
    lk = machine.links
    izz = per_link[:, 3]
    ratio = izz / lk.inertia_zz
    links = dataclasses.replace(
        lk, mass=per_link[:, 0], com_distance=per_link[:, 1], com_angle=per_link[:, 2], inertia_zz=izz,
        inertia_xx=lk.inertia_xx * ratio, inertia_yy=lk.inertia_yy * ratio,
    )
    friction = dataclasses.replace(machine.friction, viscous=p[12:15], coulomb=p[15:18])
    return dataclasses.replace(machine, links=links, friction=friction)


def soil_with_physical(soil: AlekseevaSoil, p, dig: int = 0) -> AlekseevaSoil:
    """``soil`` with ``k_s``, ``mu = (mu N) / N`` and ``eps`` from ``p[18:21]``
    (``k_p``, ``N`` and the geometry are ``soil``'s); with several digs
    (``p`` ``(18 + 3 G,)``) those of dig ``dig``, ``p[18 + 3 dig : 21 + 3 dig]``."""
    p = jnp.asarray(p)
    i = N_MACHINE_PHYSICAL + 3 * int(dig)
    return dataclasses.replace(soil, k_s=p[i], mu=p[i + 1] / soil.N, eps=p[i + 2])


def theta_of_unconstrained(machine: Machine, z, k_p):
    """``theta`` ``(18 + 3 G,)`` of the log-parametrised physical constants
    ``z`` (``(18 + 3 G,)``, or ``(18,)`` for no soil terms) and ``k_p``
    ``(G,)``: the machine's through
    :func:`identification.regressor.inertial_vector`, the soil products
    ``k_p (k_s, mu N, eps)`` per dig (zeros for an ``(18,)`` ``z``)."""
    p = to_physical(z)
    g = k_p.shape[0]
    soil_p = p[N_MACHINE_PHYSICAL:].reshape(g, 3) if p.shape[0] > N_MACHINE_PHYSICAL else jnp.zeros((g, 3), p.dtype)
    inertial = inertial_vector(machine_with_physical(machine, p))
    return jnp.concatenate([inertial, p[12:N_MACHINE_PHYSICAL], (k_p[:, None] * soil_p).reshape(-1)])


# ----------------------------------------------------------------------------- the problem


@pytree_dataclass
class EquationProblem:
    """Data and settings of one equation-error fit (a pytree; see
    :func:`equation_problem`).

    Attributes:
        machine: the nominal machine (kinematics, rams, gravity, velocity scale).
        soil: the Alekseeva soil with every leaf ``(N,)`` (one per sample), or None.
        contact: the :class:`~exdyn_jax.soil.SoilContact` with leaves ``(N,)``, or None.
        q, qd, qdd: ``(N, 3)`` rad, rad/s, rad/s^2.
        cut_length: ``(N,)`` m (zeros without a soil).
        tau: ``(N, 3)`` measured joint torques ``Gamma F_ram``, N m.
        weights: ``(N, 3)`` weights of the torque equations, 1/(N m).
        z0: ``(P,)`` unconstrained start values (also the prior centre);
            ``P = 21``, or ``18 + 3 G`` with one soil per dig.
        prior_precision: ``(P,)`` ``prior_weight / s^2`` (0 where no prior).
        free: static, indices into ``z`` of the fitted entries.
        soil_group: ``(N,)`` integer dig of each sample (zeros for one soil).
        n_digs: static, ``G`` with one soil per dig, else ``None``.
    """

    machine: Machine
    soil: Any
    contact: Any
    q: Any
    qd: Any
    qdd: Any
    cut_length: Any
    tau: Any
    weights: Any
    z0: Any
    prior_precision: Any
    free: tuple[int, ...] = static_field()
    soil_group: Any = None
    n_digs: int | None = static_field(default=None)

    @property
    def n_equations(self) -> int:
        """``M = 3 N``."""
        return int(np.prod(np.shape(self.tau)))


def full_unconstrained(problem: EquationProblem, z_free):
    """``z`` ``(P,)``: the start values with the fitted entries ``z_free`` set."""
    return jnp.asarray(problem.z0).at[jnp.asarray(problem.free)].set(z_free)


def predicted_torques(problem: EquationProblem, z_free):
    """Model joint torques ``(N, 3)`` (N m) for the fitted entries ``z_free``."""
    p = to_physical(full_unconstrained(problem, z_free))
    machine = machine_with_physical(problem.machine, p)

    def one(q, qd, qdd, cut, soil, contact):
        if soil is None:
            return inverse_dynamics(machine, q, qd, qdd)
        soil = soil_with_physical(soil, p)
        f_tip = tip_force(soil, contact, tip_position(machine, q), tip_velocity(machine, q, qd), cut)
        return inverse_dynamics(machine, q, qd, qdd, f_tip=f_tip)

    if problem.n_digs is None or problem.soil is None:
        return jax.vmap(one)(problem.q, problem.qd, problem.qdd, problem.cut_length, problem.soil, problem.contact)

    # one soil per dig: each sample gathers the (k_s, mu N, eps) of its dig
    per_dig = p[N_MACHINE_PHYSICAL:].reshape(problem.n_digs, 3)
    per_sample = per_dig[problem.soil_group]  # (N, 3)

    def one_dig(q, qd, qdd, cut, soil, contact, constants):
        soil = dataclasses.replace(soil, k_s=constants[0], mu=constants[1] / soil.N, eps=constants[2])
        f_tip = tip_force(soil, contact, tip_position(machine, q), tip_velocity(machine, q, qd), cut)
        return inverse_dynamics(machine, q, qd, qdd, f_tip=f_tip)

    return jax.vmap(one_dig)(
        problem.q, problem.qd, problem.qdd, problem.cut_length, problem.soil, problem.contact, per_sample
    )


def equation_residual(problem: EquationProblem, z_free):
    """Weighted equation error ``(N, 3)``: ``w * (tau - model torque)``."""
    return problem.weights * (problem.tau - predicted_torques(problem, z_free))


def _prior_rows(problem: EquationProblem, z_free):
    free = jnp.asarray(problem.free)
    return jnp.sqrt(problem.prior_precision[free]) * (z_free - problem.z0[free])


def stacked_residual(problem: EquationProblem, z_free):
    """``(3 N + k,)``: the weighted equation error (sample-major) and the
    ``k`` prior rows ``sqrt(prior_weight) (z - z0) / s`` of the fitted entries;
    the loss is half its squared norm over ``3 N``."""
    return jnp.concatenate([equation_residual(problem, z_free).reshape(-1), _prior_rows(problem, z_free)])


def equation_loss(problem: EquationProblem, z_free):
    """The loss ``L(z)`` of the module docstring (dimensionless with the default
    weights): ``0.5 * (||r||^2 + prior) / (3 N)``."""
    r = stacked_residual(problem, z_free)
    return 0.5 * jnp.sum(r * r) / problem.n_equations


def _check_tol(method: str, tol):
    """``tol``, or ``method``'s default, checked: a positive finite number."""
    tol = _DEFAULT_TOL[method] if tol is None else tol
    if tol is not None and not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: must be a positive finite number, got {tol}")
    return tol


def _broadcast_leaves(tree, n: int, name: str):
    _per_sample_axes(tree, n, name)  # validates: scalar or (n,) per leaf, naming the argument
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.result_type(float)), (n,)), tree)


def _fit_indices(fit, soil, n_digs: int | None = None) -> tuple[int, ...]:
    if isinstance(fit, str):
        fit = (fit,)
    fit = tuple(fit)
    unknown = [g for g in fit if g not in GROUPS]
    if unknown or not fit:
        raise ValueError(f"fit: expected a non-empty subset of {tuple(GROUPS)}, got {fit!r}")
    if soil is None:
        # without a soil model there are no soil constants to fit
        fit = tuple(g for g in fit if g != "soil")
        if not fit:
            raise ValueError("fit: 'soil' alone needs a soil (soil=None was given)")
    groups = dict(GROUPS)
    if n_digs is not None:
        groups["soil"] = tuple(range(N_MACHINE_PHYSICAL, N_MACHINE_PHYSICAL + 3 * n_digs))
    return tuple(sorted(i for g in fit for i in groups[g]))


def _prior_widths(prior, free, names: Sequence[str] = PHYSICAL_NAMES) -> np.ndarray:
    """``(P,)`` prior widths (inf where none) from None, a float or a mapping."""
    names = tuple(names)
    widths = np.full(len(names), np.inf)
    if prior is None:
        return widths
    if isinstance(prior, Mapping):
        for key, value in prior.items():
            if key not in names:
                raise ValueError(f"prior: unknown parameter {key!r}; names are {names}")
            widths[names.index(key)] = float(value)
    else:
        widths[list(free)] = float(prior)
    bad = np.flatnonzero(~(widths > 0))
    if bad.size:
        raise ValueError(f"prior: width of {names[bad[0]]} must be positive, got {widths[bad[0]]}")
    return widths


def equation_problem(
    machine: Machine,
    t,
    q,
    qd,
    qdd,
    ram_forces,
    *,
    soil: AlekseevaSoil | None = None,
    contact: SoilContact | None = None,
    cut_length=None,
    fit: Sequence[str] = ("inertial", "friction", "soil"),
    prior=None,
    prior_weight: float = 1.0,
    weights=None,
    soil_groups=None,
) -> EquationProblem:
    """Check the data and build the :class:`EquationProblem` (see
    :func:`fit_equation_error` for the arguments)."""
    q = _as_samples(q, "q")
    n = q.shape[0]
    _check_time(t, n)
    qd, qdd = _as_samples(qd, "qd", n), _as_samples(qdd, "qdd", n)
    _check_soil_inputs(soil, contact, cut_length, "fit_equation_error")
    groups, n_digs = np.zeros(n, np.int64), None
    if soil_groups is not None:
        if soil is None:
            raise ValueError("soil_groups: one soil per dig needs a soil (soil=None was given)")
        groups, n_digs = check_soil_groups(soil_groups, n)
    free = _fit_indices(fit, soil, n_digs)
    names = physical_names(n_digs)
    dtype = jnp.result_type(float)
    if dtype != jnp.float64:
        warnings.warn("fit_equation_error: JAX is not in float64 (enable jax_enable_x64); accuracy is limited to float32", stacklevel=3)
    tau = joint_torques(machine, q, ram_forces)
    if weights is None:
        rms = np.sqrt(np.mean(tau**2, axis=0))
        if np.any(rms == 0):
            raise ValueError(f"ram_forces: joint {int(np.flatnonzero(rms == 0)[0])} has zero torque throughout; give weights")
        w = np.broadcast_to(1.0 / rms, (n, 3))
    else:
        w = _row_weights(weights, n).reshape(n, 3)
    cut = np.zeros(n)
    p0 = physical_values(machine)
    if soil is not None:
        # with one soil per dig, k_s, mu, eps may be (G,): each dig's start value
        per_dig = ("k_s", "mu", "eps") if n_digs is not None else ()
        for field in ("k_p", "k_s", "mu", "N", "eps"):
            shape = np.shape(getattr(soil, field))
            if shape != () and not (field in per_dig and shape == (n_digs,)):
                want = f"a scalar or ({n_digs},) (one start value per dig)" if field in per_dig else "a scalar"
                raise ValueError(f"soil.{field}: must be {want} (the soil's constants are fitted), got shape {shape}")
        if not np.asarray(soil.N) > 0:
            raise ValueError(f"soil.N: must be positive (mu = (mu N) / N), got {soil.N}")
        cut = np.asarray(cut_length, dtype=np.float64)
        if cut.shape != (n,):
            raise ValueError(f"cut_length: expected shape ({n},), got {cut.shape}")
        bad = np.flatnonzero(~np.isfinite(cut) | (cut < 0))
        if bad.size:
            raise ValueError(f"cut_length[{bad[0]}]: must be finite and >= 0, got {cut[bad[0]]}")
        if n_digs is None:
            p0 = physical_values(machine, soil)
        else:
            starts = [np.broadcast_to(np.asarray(x, np.float64), (n_digs,)) for x in (soil.k_s, soil.mu * soil.N, soil.eps)]
            p0 = np.concatenate([p0[:N_MACHINE_PHYSICAL], np.stack(starts, axis=1).reshape(-1)])
            # the fitted constants come from z; the per-sample soil keeps scalars there
            soil = dataclasses.replace(soil, k_s=np.float64(1.0), mu=np.float64(1.0), eps=np.float64(1.0))
    is_log = _is_log_mask(len(names))
    for i in free:
        if is_log[i] and not p0[i] > 0:
            raise ValueError(
                f"machine/soil: start value of {names[i]} must be positive for the log parametrisation, got {p0[i]}"
            )
    if not (np.isfinite(prior_weight) and prior_weight >= 0):
        raise ValueError(f"prior_weight: must be finite and >= 0, got {prior_weight}")
    widths = _prior_widths(prior, free, names)
    z0 = np.where(is_log, np.log(np.where(is_log & (p0 > 0), p0, 1.0)), p0)
    return EquationProblem(
        machine=machine,
        soil=None if soil is None else _broadcast_leaves(soil, n, "soil"),
        contact=None if contact is None else _broadcast_leaves(contact, n, "contact"),
        q=jnp.asarray(q, dtype), qd=jnp.asarray(qd, dtype), qdd=jnp.asarray(qdd, dtype),
        cut_length=jnp.asarray(cut, dtype), tau=jnp.asarray(tau, dtype), weights=jnp.asarray(w, dtype),
        z0=jnp.asarray(z0, dtype), prior_precision=jnp.asarray(prior_weight / widths**2, dtype),
        free=free, soil_group=jnp.asarray(groups), n_digs=n_digs,
    )


# ----------------------------------------------------------------------------- optimisers


def _run_lbfgs(problem, z_init, tol, *, steps: int, learning_rate, memory_size: int = 20, loss=None,
               progress: ProgressFn | None = None, stage: str = "L-BFGS"):
    """``optax.lbfgs`` on ``loss`` (default :func:`equation_loss`) from ``z_init``
    until the largest gradient entry is at most ``tol`` or after ``steps``
    iterations. Returns ``(z, iterations, history)``, ``history`` the ``(steps,)``
    loss per iteration (NaN after the last). With ``progress``, reports a
    :class:`~identification.progress.FitProgress` between blocks of iterations
    (:func:`identification.progress.run_in_blocks`)."""
    static = dict(steps=steps, learning_rate=learning_rate, memory_size=memory_size, loss=loss)
    carry = _lbfgs_start(problem, z_init, **static)

    def status(c):
        _, _, k, history, gnorm = c
        k = int(k)
        return k, float(history[k - 1]) if k else float("inf"), not float(gnorm) > float(tol)

    carry = run_in_blocks(lambda c, limit: _lbfgs_advance(problem, c, jnp.asarray(limit), tol, **static), carry,
                          max_steps=int(steps), status=status, stage=stage, progress=progress)
    z, _, k, history, _ = carry
    return z, k, history


def _lbfgs_parts(problem, learning_rate, memory_size, loss):
    fun = functools.partial(equation_loss if loss is None else loss, problem)
    return fun, optax.lbfgs(learning_rate=learning_rate, memory_size=memory_size)


@functools.partial(jax.jit, static_argnames=("steps", "learning_rate", "memory_size", "loss"))
def _lbfgs_start(problem, z_init, *, steps: int, learning_rate, memory_size: int, loss):
    _, opt = _lbfgs_parts(problem, learning_rate, memory_size, loss)
    history = jnp.full((steps,), jnp.nan, z_init.dtype)
    return strongly_typed((z_init, opt.init(z_init), jnp.asarray(0), history, jnp.asarray(jnp.inf, z_init.dtype)))


@functools.partial(jax.jit, static_argnames=("steps", "learning_rate", "memory_size", "loss"))
def _lbfgs_advance(problem, carry, limit, tol, *, steps: int, learning_rate, memory_size: int, loss):
    """L-BFGS iterations from ``carry`` until its counter reaches ``limit`` (a
    run-time value: one compiled loop for every block) or the gradient test holds."""
    fun, opt = _lbfgs_parts(problem, learning_rate, memory_size, loss)
    value_and_grad = optax.value_and_grad_from_state(fun)

    def cond(carry):
        _, _, k, _, gnorm = carry
        return (k < limit) & (gnorm > tol)

    def body(carry):
        z, state, k, history, _ = carry
        value, grad = value_and_grad(z, state=state)
        updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=fun)
        return optax.apply_updates(z, updates), state, k + 1, history.at[k].set(value), jnp.max(jnp.abs(grad))

    return jax.lax.while_loop(cond, body, carry)


@functools.partial(jax.jit, static_argnames=("residual", "steps", "tol"))
def solve_levenberg_marquardt(problem, z_init, *, residual, steps: int = 200, tol: float = 1e-8):
    """Minimise half the squared norm of ``residual(problem, z)`` from ``z_init``
    (``(k,)``) by the project's Levenberg-Marquardt
    (:func:`exdyn_jax.levenberg_marquardt.least_squares`: exact Jacobians by
    forward mode, a dense solve) in one compiled call.

    ``residual``: e.g. :func:`stacked_residual` with an :class:`EquationProblem`
    or :func:`rows_residual` with a :class:`RowsProblem` (static: a function).
    ``tol``: the solver's ``rtol`` and ``atol`` (a taken step that changes
    every entry of ``z`` and the cost by at most ``atol + rtol |.|`` ends the
    run, the test that a zero residual meets) and its ``ptol``, ``tol^2`` but
    at least :data:`LM_PTOL_FLOOR` (the run ends when the next step would
    change the residuals by at most about ``tol |r|``, the test that a
    minimum with noise meets). Every entry of a step is clipped at
    :data:`LM_MAX_STEP`. Returns ``(z, trial points evaluated, converged)``,
    the last two as arrays."""
    options = LMOptions(max_steps=steps, rtol=tol, atol=tol, ptol=max(tol * tol, LM_PTOL_FLOOR), max_step=LM_MAX_STEP)
    sol = least_squares(lambda z, pr: residual(pr, z), z_init, problem, options)
    return sol.x, sol.steps, sol.converged


def _run_lm(problem, z_init, tol, *, steps: int, residual, loss, progress: ProgressFn | None = None,
            stage: str = "Levenberg-Marquardt"):
    """:func:`solve_levenberg_marquardt` on ``residual(problem, z)`` from ``z_init``.

    One compiled call (no host callback inside it, so the persistent
    compilation cache keeps it); ``progress`` gets a report before it and one
    after. Returns ``(z, steps taken, converged, history)``, ``history`` the
    loss at the start and at the end."""
    loss_jit = jax.jit(loss)
    start = float(loss_jit(problem, z_init))
    if progress is not None:
        progress(FitProgress(stage, 0, steps, start, False))
    z, taken, converged = solve_levenberg_marquardt(problem, z_init, residual=residual, steps=steps, tol=float(tol))
    taken, end = int(taken), float(loss_jit(problem, z))
    if progress is not None:
        progress(FitProgress(stage, taken, steps, end, True))
    return z, taken, bool(converged), np.array([start, end])


@functools.partial(jax.jit, static_argnames=("steps", "learning_rate"))
def _run_adam(problem: EquationProblem, z_init, *, steps: int, learning_rate: float):
    opt = optax.adam(learning_rate)
    value_and_grad = jax.value_and_grad(functools.partial(equation_loss, problem))

    def step(carry, _):
        z, state = carry
        value, grad = value_and_grad(z)
        updates, state = opt.update(grad, state, z)
        return (optax.apply_updates(z, updates), state), value

    (z, _), history = jax.lax.scan(step, (z_init, opt.init(z_init)), None, length=steps)
    return z, history


@jax.jit
def _jacobian(problem: EquationProblem, z_free):
    return jax.jacfwd(functools.partial(stacked_residual, problem))(z_free)


_loss_jit = jax.jit(equation_loss)
_to_physical_jit = jax.jit(to_physical)
_residual_jit = jax.jit(equation_residual)
_predicted_jit = jax.jit(predicted_torques)


# ----------------------------------------------------------------------------- result


@dataclasses.dataclass(frozen=True)
class EquationFitResult:
    """The physically consistent fit (numpy arrays, SI units).

    Attributes:
        machine: the fitted :class:`~exdyn_jax.machine.Machine` (usable by every
            other part of the project).
        soil: the fitted :class:`~exdyn_jax.soil.AlekseevaSoil` (``k_p``, ``N``
            and geometry as given), or None without a soil or with one soil
            per dig (see ``soils``).
        names: ``(P,)`` :func:`physical_names` (``P = 21``, or ``18 + 3 G``
            with one soil per dig); units from :func:`physical_units`.
        fitted: indices of the entries that were fitted (the rest are held).
        estimate: ``(21,)`` physical values (held ones at their start values).
        z: ``(21,)`` unconstrained values (log of the positive constants).
        std_error: ``(21,)`` of ``estimate`` (delta method); ``inf`` where the
            data do not determine it, NaN where it was held.
        log_std_error: ``(21,)`` of ``z``: relative errors of the log entries,
            rad for the angles; same ``inf``/NaN convention.
        covariance: ``(k, k)`` of the fitted entries of ``z`` (``k = len(fitted)``),
            on the determined subspace.
        correlation: ``(k, k)`` (NaN rows for undetermined entries).
        loss: final value of the loss.
        loss_history: ``(iterations,)`` loss before each iteration (L-BFGS,
            Adam); ``(2,)`` the loss at the start and at the end (``"lm"``,
            which runs in one compiled call).
        iterations: optimiser iterations taken.
        method: ``"lm"``, ``"lbfgs"`` or ``"adam"``.
        residual: ``(N, 3)`` measured minus fitted joint torque, N m (unweighted).
        residual_rms: ``(3,)`` per joint, N m.
        relative_residual_rms: ``(3,)`` ``residual_rms`` over the RMS measured torque.
        residual_variance: ``sigma^2`` of the weighted data residual over
            ``dof = 3 N - rank``.
        dof: degrees of freedom.
        singular_values: ``(k,)`` of the column-scaled Gauss-Newton Jacobian
            (data and prior rows), descending.
        undetermined_directions: ``(d, k)`` unit vectors (column-scaled
            coordinates of the fitted ``z``) with singular value at most
            ``rtol`` times the largest; the step in ``z`` they stand for is
            ``direction / column_norms``.
        column_norms: ``(k,)`` norms of the Jacobian's columns (1 for a zero column).
        undetermined: plain statements of what the data cannot determine.
        n_digs: ``G`` with one soil per dig (``soil_groups``), else ``None``.
        soils: ``(G,)`` tuple of fitted soils, one per dig (geometry as
            given), or ``None``.
        converged: the optimiser's own stopping test held before its step
            limit (``"lm"``: the solver's step and cost tolerances;
            ``"lbfgs"``: the gradient tolerance); ``None`` for Adam, which
            runs all its steps.
    """

    machine: Machine
    soil: AlekseevaSoil | None
    names: tuple[str, ...]
    fitted: tuple[int, ...]
    estimate: np.ndarray
    z: np.ndarray
    std_error: np.ndarray
    log_std_error: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    loss: float
    loss_history: np.ndarray
    iterations: int
    method: str
    residual: np.ndarray
    residual_rms: np.ndarray
    relative_residual_rms: np.ndarray
    residual_variance: float
    dof: int
    singular_values: np.ndarray
    undetermined_directions: np.ndarray
    column_norms: np.ndarray
    undetermined: tuple[str, ...]
    n_digs: int | None = None
    soils: tuple[AlekseevaSoil, ...] | None = None
    converged: bool | None = None

    def theta(self) -> np.ndarray:
        """The linear parameter vector ``(21,)`` of the fitted machine and soil
        (:func:`identification.regressor.parameter_vector`), for comparison
        with the least-squares base parameters (``base.project(theta)``).
        With one soil per dig: ``(18 + 3 G,)``, the machine's 18 entries and
        each dig's ``k_p (k_s, mu N, eps)``, in the order of
        :func:`identification.least_squares.grouped_parameter_names`."""
        if self.n_digs is None:
            return parameter_vector(self.machine, self.soil)
        machine_part = parameter_vector(self.machine)[:N_MACHINE_PHYSICAL]
        if self.soils is None:
            return np.concatenate([machine_part, np.zeros(3 * self.n_digs)])
        k_p = np.asarray([np.asarray(s.k_p, np.float64) for s in self.soils])
        constants = self.estimate[N_MACHINE_PHYSICAL:].reshape(self.n_digs, 3)
        return np.concatenate([machine_part, (k_p[:, None] * constants).reshape(-1)])

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (``inf``/NaN become ``None``)."""
        f = lambda x: None if not np.isfinite(x) else float(x)
        return {
            "method": f"equation-{self.method}",
            "n_digs": self.n_digs,
            "parameters": [
                {"name": n, "unit": u, "estimate": f(e), "std_error": f(s), "fitted": i in self.fitted}
                for i, (n, u, e, s) in enumerate(zip(self.names, physical_units(self.n_digs), self.estimate, self.std_error))
            ],
            "loss": f(self.loss),
            "iterations": self.iterations,
            "residual_rms_Nm": [f(x) for x in self.residual_rms],
            "relative_residual_rms": [f(x) for x in self.relative_residual_rms],
            "residual_variance": f(self.residual_variance),
            "dof": self.dof,
            "singular_values": [f(x) for x in self.singular_values],
            "undetermined": list(self.undetermined),
        }


def _describe_direction(direction, names) -> str:
    parts = [f"{direction[i]:+.3g} [{names[i]}]" for i in np.argsort(-np.abs(direction)) if abs(direction[i]) > 1e-3]
    return " ".join(parts)


def _uncertainty(J, r_data, n_rows: int, rtol: float):
    """Gauss-Newton statistics of the fitted entries from ``J`` ``(M + k, k)``."""
    k = J.shape[1]
    norms = np.linalg.norm(J, axis=0)
    zero = norms == 0
    norms = np.where(zero, 1.0, norms)  # a zero column stays zero: singular value 0
    _, s, Vt = np.linalg.svd(J / norms, full_matrices=False)
    ok = s > rtol * s[0] if s.size and s[0] > 0 else np.zeros(k, bool)
    rank = int(ok.sum())
    dof = n_rows - rank
    if dof <= 0:
        raise TooFewEquations(f"fit_equation_error: {n_rows} torque equations for {rank} determined parameters: need more samples")
    sigma2 = float(r_data @ r_data) / dof
    V = Vt[ok].T
    cov = sigma2 * (V / s[ok] ** 2) @ V.T / np.outer(norms, norms)
    null = Vt[~ok]
    lost = np.sum(null**2, axis=0) > _LOADING_TOL
    std = np.where(lost, np.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr[lost, :] = np.nan
    corr[:, lost] = np.nan
    return std, cov, corr, sigma2, dof, s, null, zero, norms


def fit_equation_error(
    machine: Machine,
    t,
    q,
    qd,
    qdd,
    ram_forces,
    *,
    soil: AlekseevaSoil | None = None,
    contact: SoilContact | None = None,
    cut_length=None,
    fit: Sequence[str] = ("inertial", "friction", "soil"),
    prior: float | Mapping[str, float] | None = None,
    prior_weight: float = 1.0,
    weights=None,
    steps: int | None = None,
    learning_rate: float | None = None,
    method: str = "lm",
    tol: float | None = None,
    rtol: float = 1e-8,
    soil_groups=None,
    progress: ProgressFn | None = None,
) -> EquationFitResult:
    """Fit the physical constants to recorded motion and ram forces.

    Args:
        machine: the nominal machine: the start point (and prior centre) of
            the fit; its kinematics, rams, gravity and friction velocity scale
            are taken as known. Its masses, distances, inertias and friction
            coefficients that are fitted must be positive.
        t: ``(N,)`` sample times, s, strictly increasing.
        q, qd, qdd: ``(N, 3)`` rad, rad/s, rad/s^2.
        ram_forces: ``(N, 3)`` N (positive extends).
        soil, contact, cut_length: the Alekseeva soil (start values of
            ``k_s``, ``mu N``, ``eps``; ``k_p``, ``N``, ``b``, ``h``, ``V_b``,
            ``direction_offset`` held), its :class:`~exdyn_jax.soil.SoilContact`
            and the ``(N,)`` cut length, m. Geometry and contact leaves may be
            ``(N,)``; the fitted constants are scalars (or ``(G,)`` start
            values with ``soil_groups``). ``soil=None``: no soil
            terms (the ``"soil"`` group is then dropped from ``fit``).
        fit: groups to fit, any of ``"inertial"`` (12 link constants),
            ``"friction"`` (6), ``"soil"`` (3, or 3 G); the rest are held.
        prior: Gaussian prior widths around the start values: None (no prior),
            one number for every fitted entry, or ``{name: width}`` with names
            from :func:`physical_names` (:data:`PHYSICAL_NAMES` for one soil).
            Width of ``log p`` (relative: 0.2 is about 20 %) for the positive
            constants, rad for ``com_angle*``.
        prior_weight: factor on the prior term (1 with calibrated weights
            gives the posterior mode).
        weights: ``None`` (1 / RMS measured torque of each joint), ``(3,)`` or
            ``(N, 3)``: weights of the torque equations, 1/(N m); 1 / noise
            standard deviation makes ``residual_variance`` about 1.
        steps: maximum iterations (default 200 for Levenberg-Marquardt, 1000
            for L-BFGS, 3000 for Adam).
        learning_rate: Adam's step (default 1e-2, in the log-parameters);
            L-BFGS: None uses the zoom line search's step (default); unused
            by ``"lm"``.
        method: ``"lm"`` (default: the project's Levenberg-Marquardt on the
            stacked residual, stops when a taken step changes ``z`` and the
            cost by at most ``tol`` relative and absolute), ``"lbfgs"``
            (``optax.lbfgs``, stops when the largest gradient entry of the loss
            is at most ``tol``) or ``"adam"`` (``optax.adam``, runs all steps).
        tol: the stopping tolerance of ``method`` (default 1e-8 for ``"lm"``,
            1e-13 for ``"lbfgs"``).
        rtol: relative singular-value tolerance of the undetermined directions.
        soil_groups: ``None`` (one soil for all samples) or an ``(N,)``
            integer array, each sample's dig ``0..G-1`` (no gaps): the machine
            stays shared and every dig gets its own ``k_s``, ``mu N``, ``eps``
            (``z`` grows by ``3 (G - 1)``; names from :func:`physical_names`).
            The soil's ``k_s``, ``mu``, ``eps`` may then be ``(G,)``, each
            dig's start value. Needs a soil.
        progress: called with an
            :class:`~identification.progress.FitProgress`: L-BFGS about twice
            a second while it iterates, and at the end; Levenberg-Marquardt
            before and after its one compiled call; Adam not at all.

    Returns:
        :class:`EquationFitResult` (with groups: ``soil`` is None and
        ``soils`` holds one fitted soil per dig).
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    steps = _DEFAULT_STEPS[method] if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    tol = _check_tol(method, tol)
    learning_rate = _DEFAULT_LEARNING_RATE[method] if learning_rate is None else float(learning_rate)
    if learning_rate is not None and not learning_rate > 0:
        raise ValueError(f"learning_rate: must be positive, got {learning_rate}")
    problem = equation_problem(
        machine, t, q, qd, qdd, ram_forces, soil=soil, contact=contact, cut_length=cut_length,
        fit=fit, prior=prior, prior_weight=prior_weight, weights=weights, soil_groups=soil_groups,
    )
    free = list(problem.free)
    z_init = problem.z0[jnp.asarray(free)]
    if method == "lm":
        z_free, iterations, converged, history = _run_lm(problem, z_init, tol, steps=steps, residual=stacked_residual,
                                                         loss=equation_loss, progress=progress)
    elif method == "lbfgs":
        z_free, iterations, history = _run_lbfgs(problem, z_init, tol, steps=steps, learning_rate=learning_rate, progress=progress)
        iterations = int(iterations)
        history = np.asarray(history)[:iterations]
        converged = iterations < steps
    else:
        z_free, history = _run_adam(problem, z_init, steps=steps, learning_rate=learning_rate)
        iterations, history, converged = steps, np.asarray(history), None
    loss = float(_loss_jit(problem, z_free))
    if not np.isfinite(loss):
        raise FloatingPointError(f"fit_equation_error: the loss is {loss} after {iterations} iterations; lower learning_rate")

    z = np.asarray(full_unconstrained(problem, z_free))
    p = np.asarray(_to_physical_jit(z))
    n_digs = problem.n_digs
    names = physical_names(n_digs)
    is_log = _is_log_mask(len(names))
    fitted_machine = machine_with_physical(machine, p)
    fitted_soil, fitted_soils = None, None
    if soil is not None and n_digs is None:
        fitted_soil = soil_with_physical(soil, p)
    elif soil is not None:
        fitted_soils = tuple(soil_with_physical(soil, p, dig=g) for g in range(n_digs))

    residual = np.asarray(problem.tau - _predicted_jit(problem, z_free))
    r_data = np.asarray(_residual_jit(problem, z_free)).reshape(-1)
    J = np.asarray(_jacobian(problem, z_free))
    std_f, cov, corr, sigma2, dof, s, null, zero, norms = _uncertainty(J, r_data, problem.n_equations, rtol)

    log_std = np.full(len(names), np.nan)
    log_std[free] = std_f
    std = np.where(is_log, p * log_std, log_std)
    znames = unconstrained_names(n_digs)
    free_names = [znames[i] for i in free]
    statements = [
        f"{names[i]}: not determined: it has no effect on the joint torques of these data"
        for i, z_col in zip(free, zero) if z_col
    ]
    for d in null:
        if np.sum(d[~zero] ** 2) < 1e-12:
            continue  # the direction of a zero column, stated above
        statements.append(f"these data do not determine the combination {_describe_direction(d, free_names)}")
    tau_rms = np.sqrt(np.mean(np.asarray(problem.tau) ** 2, axis=0))
    rms = np.sqrt(np.mean(residual**2, axis=0))
    return EquationFitResult(
        machine=fitted_machine,
        soil=fitted_soil,
        names=names,
        fitted=tuple(free),
        estimate=p,
        z=z,
        std_error=std,
        log_std_error=log_std,
        covariance=cov,
        correlation=corr,
        loss=loss,
        loss_history=history,
        iterations=iterations,
        method=method,
        residual=residual,
        residual_rms=rms,
        relative_residual_rms=rms / np.where(tau_rms > 0, tau_rms, 1.0),
        residual_variance=sigma2,
        dof=dof,
        singular_values=s,
        undetermined_directions=null,
        column_norms=norms,
        undetermined=tuple(statements),
        n_digs=n_digs,
        soils=fitted_soils,
        converged=converged,
    )


__all__ = [
    "GROUPS",
    "IS_LOG",
    "LM_MAX_STEP",
    "LM_PTOL_FLOOR",
    "PHYSICAL_NAMES",
    "PHYSICAL_UNITS",
    "SOIL_PHYSICAL_NAMES",
    "EquationFitResult",
    "EquationProblem",
    "RowsProblem",
    "equation_loss",
    "equation_problem",
    "equation_residual",
    "fit_equation_error",
    "fit_equation_error_rows",
    "full_unconstrained",
    "machine_with_physical",
    "physical_names",
    "physical_units",
    "physical_values",
    "predicted_torques",
    "rows_loss",
    "rows_problem",
    "rows_residual",
    "soil_with_physical",
    "solve_levenberg_marquardt",
    "stacked_residual",
    "to_physical",
    "to_unconstrained",
    "unconstrained_names",
]


# ----------------------------------------------------------------------------- the fit on equation rows


@pytree_dataclass
class RowsProblem:
    """A physical fit to linear equation rows ``Y theta = y``, compressed.

    Any set of equations linear in ``theta`` (the integral form of
    :mod:`identification.momentum`, or the acceleration form's stacked
    regressor) reaches the fit only through the ``R`` factor of the QR
    factorisation of the weighted ``[Y, y]``: ``||w (y - Y theta)||^2 =
    ||R_11 theta - r_1||^2 + rho^2``. So a fit over thousands of equations is a
    fit over ``P + 1`` rows, exactly.

    Attributes:
        machine: the nominal machine (its kinematics: ``theta(z)``).
        R: ``(P + 1, P + 1)`` the triangular factor of ``[w Y, w y]``.
        k_p: ``(G,)`` each dig's ``k_p`` (held).
        z0, prior_precision, free: as in :class:`EquationProblem`.
        n_equations: static, the number of equations ``M``.
    """

    machine: Machine
    R: Any
    k_p: Any
    z0: Any
    prior_precision: Any
    free: tuple[int, ...] = static_field()
    n_equations: int = static_field(default=0)


def _rows_theta(problem: RowsProblem, z_free):
    z = jnp.asarray(problem.z0).at[jnp.asarray(problem.free)].set(z_free)
    p_cols = problem.R.shape[1] - 1
    return theta_of_unconstrained(problem.machine, z, problem.k_p)[:p_cols]


def rows_residual(problem: RowsProblem, z_free):
    """``(P + 1 + k,)``: the compressed data residual ``R_11 theta(z) - r_1``,
    the constant ``rho`` and the ``k`` prior rows."""
    R = problem.R
    data = R[:-1, :-1] @ _rows_theta(problem, z_free) - R[:-1, -1]
    free = jnp.asarray(problem.free)
    prior = jnp.sqrt(problem.prior_precision[free]) * (z_free - problem.z0[free])
    return jnp.concatenate([data, R[-1:, -1], prior])


def rows_loss(problem: RowsProblem, z_free):
    """``0.5 (||w r||^2 + prior) / M``, as :func:`equation_loss`."""
    r = rows_residual(problem, z_free)
    return 0.5 * jnp.sum(r * r) / problem.n_equations


@jax.jit
def _rows_at_optimum(problem: RowsProblem, z_free):
    """What the statistics need at the optimum, in one compiled call (called
    op by op, every small operation of the two Jacobians would be dispatched
    on its own, which costs far more than the compiled call):
    ``z``, ``theta``, the residual, its Jacobian and ``d theta / d z_free``."""
    z = jnp.asarray(problem.z0).at[jnp.asarray(problem.free)].set(z_free)
    theta = functools.partial(_rows_theta, problem)
    return (z, theta(z_free), rows_residual(problem, z_free), jax.jacfwd(functools.partial(rows_residual, problem))(z_free),
            jax.jacfwd(theta)(z_free))


def rows_problem(
    machine: Machine,
    Y,
    y,
    *,
    soil: AlekseevaSoil | None = None,
    weights=None,
    fit: Sequence[str] = ("inertial", "friction", "soil"),
    prior: float | Mapping[str, float] | None = None,
    prior_weight: float = 1.0,
    n_digs: int | None = None,
) -> RowsProblem:
    """The :class:`RowsProblem` that :func:`fit_equation_error_rows` solves
    (same arguments), for use with :func:`rows_residual` by any solver."""
    return _rows_problem(machine, Y, y, soil=soil, weights=weights, fit=fit, prior=prior, prior_weight=prior_weight, n_digs=n_digs)[0]


def _rows_problem(machine, Y, y, *, soil, weights, fit, prior, prior_weight, n_digs):
    """:func:`rows_problem` and the ``(M,)`` row weights it used."""
    Y = np.asarray(Y, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    m = y.shape[0]
    if Y.ndim != 2 or Y.shape[0] != m or m % 3:
        raise ValueError(f"Y, y: expected (M, P) and (M,) with M a multiple of 3, got {Y.shape} and {y.shape}")
    names = physical_names(n_digs)
    g = 1 if n_digs is None else n_digs
    want_cols = N_MACHINE_PHYSICAL + 3 * g
    if Y.shape[1] != want_cols:
        raise ValueError(f"Y: expected {want_cols} columns ({'one soil' if n_digs is None else f'{n_digs} digs'}), got {Y.shape[1]}")
    bad = np.argwhere(~np.isfinite(Y))
    if bad.size or not np.all(np.isfinite(y)):
        raise ValueError("Y, y: must be finite")
    if weights is None:
        rms = np.sqrt(np.mean(y.reshape(-1, 3) ** 2, axis=0))
        if np.any(rms == 0):
            raise ValueError(f"y: joint {int(np.flatnonzero(rms == 0)[0])} has zero right-hand side throughout; give weights")
        w = np.tile(1.0 / rms, m // 3)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (m,) or not np.all(np.isfinite(w) & (w > 0)):
            raise ValueError(f"weights: expected ({m},) positive finite values, got shape {w.shape}")
    free = _fit_indices(fit, soil, n_digs)
    p0 = physical_values(machine)
    k_p = np.ones(g)
    if soil is not None:
        for field in ("k_p", "N"):
            if np.shape(getattr(soil, field)) != ():
                raise ValueError(f"soil.{field}: must be a scalar (it is held), got shape {np.shape(getattr(soil, field))}")
        if not np.asarray(soil.N) > 0:
            raise ValueError(f"soil.N: must be positive (mu = (mu N) / N), got {soil.N}")
        starts = [np.broadcast_to(np.asarray(x, np.float64), (g,)) for x in (soil.k_s, soil.mu * soil.N, soil.eps)]
        p0 = np.concatenate([p0[:N_MACHINE_PHYSICAL], np.stack(starts, axis=1).reshape(-1)])
        k_p = np.full(g, float(soil.k_p))
    else:
        p0 = np.concatenate([p0[:N_MACHINE_PHYSICAL], np.zeros(3 * g)])
    is_log = _is_log_mask(len(names))
    for i in free:
        if is_log[i] and not p0[i] > 0:
            raise ValueError(f"machine/soil: start value of {names[i]} must be positive for the log parametrisation, got {p0[i]}")
    if not (np.isfinite(prior_weight) and prior_weight >= 0):
        raise ValueError(f"prior_weight: must be finite and >= 0, got {prior_weight}")
    widths = _prior_widths(prior, free, names)
    z0 = np.where(is_log, np.log(np.where(is_log & (p0 > 0), p0, 1.0)), p0)
    R = np.linalg.qr(np.concatenate([w[:, None] * Y, (w * y)[:, None]], axis=1), mode="r")
    dtype = jnp.result_type(float)
    problem = RowsProblem(
        machine=machine, R=jnp.asarray(R, dtype), k_p=jnp.asarray(k_p, dtype), z0=jnp.asarray(z0, dtype),
        prior_precision=jnp.asarray(prior_weight / widths**2, dtype), free=free, n_equations=m,
    )
    return problem, w


def fit_equation_error_rows(
    machine: Machine,
    Y,
    y,
    *,
    soil: AlekseevaSoil | None = None,
    weights=None,
    fit: Sequence[str] = ("inertial", "friction", "soil"),
    prior: float | Mapping[str, float] | None = None,
    prior_weight: float = 1.0,
    n_digs: int | None = None,
    steps: int | None = None,
    method: str = "lm",
    tol: float | None = None,
    rtol: float = 1e-8,
    blocks=None,
    progress: ProgressFn | None = None,
) -> EquationFitResult:
    """The physically consistent fit (estimator b) on equations linear in ``theta``.

    Minimises ``||w (y - Y theta(z))||^2`` plus the priors over the fitted
    entries of ``z`` (the log-parametrised physical constants of the module
    docstring) by Levenberg-Marquardt or ``optax.lbfgs``, on the
    compressed problem of
    :class:`RowsProblem`; the Gauss-Newton statistics are those of the full
    set of equations (``sigma^2 = ||w r||^2 / (M - rank)``).

    Args:
        machine: the nominal machine (start and prior centre; kinematics known).
        Y: ``(M, 21)`` (``(M, 18 + 3 G)`` with ``n_digs``) equation rows,
            e.g. :class:`identification.momentum.IntegralRows` ``.Y`` reshaped,
            split per dig by :func:`identification.least_squares.split_soil_columns`.
        y: ``(M,)`` right-hand sides (N m, or N m s for the integral form).
        soil: the Alekseeva soil: start values of ``k_s``, ``mu N``, ``eps``
            (scalars, or ``(G,)`` per dig), with ``k_p`` and ``N`` held
            (scalars); ``None``: no soil terms.
        weights: ``(M,)`` positive weights of the rows; default 1 / the RMS of
            ``y`` over each third of the rows' joint (rows are joint-major
            within each equation: row ``3 i + j`` is joint ``j``).
        fit, prior, prior_weight, steps, tol, rtol: as for
            :func:`fit_equation_error`.
        method: ``"lm"`` (default) or ``"lbfgs"``, as for :func:`fit_equation_error`.
        n_digs: ``G`` soils (the columns of ``Y`` split per dig), or ``None``.
        blocks: ``(M / 3,)`` integer block of each row triple: the covariance
            is then the batch-means sandwich over those blocks, as
            least squares computes it for the integral form
            (:func:`identification.least_squares.serial_blocks`); ``None``:
            the rows are independent.
        progress: as for :func:`fit_equation_error`.

    Returns:
        :class:`EquationFitResult`; ``residual`` is ``(M / 3, 3)``, in the
        rows' units.
    """
    if method not in ("lm", "lbfgs"):
        raise ValueError(f"method: expected 'lm' or 'lbfgs', got {method!r}")
    steps = _DEFAULT_STEPS[method] if steps is None else int(steps)
    if steps < 1:
        raise ValueError(f"steps: must be >= 1, got {steps}")
    tol = _check_tol(method, tol)
    problem, w = _rows_problem(machine, Y, y, soil=soil, weights=weights, fit=fit, prior=prior, prior_weight=prior_weight,
                               n_digs=n_digs)
    Y, y = np.asarray(Y, dtype=np.float64), np.asarray(y, dtype=np.float64)
    m, free, R = y.shape[0], problem.free, np.asarray(problem.R)
    names = physical_names(n_digs)
    is_log = _is_log_mask(len(names))
    z_init = problem.z0[jnp.asarray(free)]
    if method == "lm":
        z_free, iterations, converged, history = _run_lm(problem, z_init, tol, steps=steps, residual=rows_residual, loss=rows_loss,
                                                         progress=progress)
    else:
        z_free, iterations, history = _run_lbfgs(problem, z_init, tol, steps=steps, learning_rate=None, loss=rows_loss, progress=progress)
        iterations = int(iterations)
        history = np.asarray(history)[:iterations]
        converged = iterations < steps
    loss = float(jax.jit(rows_loss)(problem, z_free))
    if not np.isfinite(loss):
        raise FloatingPointError(f"fit_equation_error_rows: the loss is {loss} after {iterations} iterations")

    z, theta, r_all, J, dtheta = (np.asarray(a) for a in _rows_at_optimum(problem, z_free))
    p = np.asarray(_to_physical_jit(z))
    residual = (y - Y @ theta).reshape(-1, 3)
    # the constant rho row has a zero Jacobian row; the data residual's norm is that of the first P + 1 entries
    std_f, cov, corr, sigma2, dof, sv, null, zero, norms = _uncertainty(J, r_all[: R.shape[0]], m, rtol)
    if blocks is not None:
        from identification.least_squares import block_scores_outer

        # scores of the full equations: d(w (y - Y theta))/dz^T w (y - Y theta), per row triple
        # dtheta: (P, k)
        Jw = -(w[:, None] * Y) @ dtheta
        g = np.einsum("mjk,mj->mk", Jw.reshape(m // 3, 3, -1), (w * residual.reshape(-1)).reshape(m // 3, 3))
        S = block_scores_outer(g, np.asarray(blocks))
        bread = cov / sigma2 if sigma2 > 0 else np.zeros_like(cov)
        cov = bread @ S @ bread * (m / max(dof, 1))
        finite = np.isfinite(std_f)
        std_f = np.where(finite, np.sqrt(np.maximum(np.diag(cov), 0.0)), std_f)
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = np.where(np.outer(finite, finite), cov / np.outer(std_f, std_f), np.nan)
    log_std = np.full(len(names), np.nan)
    log_std[list(free)] = std_f
    std = np.where(is_log, p * log_std, log_std)
    znames = unconstrained_names(n_digs)
    free_names = [znames[i] for i in free]
    statements = [f"{names[i]}: not determined: it has no effect on these equations" for i, z_col in zip(free, zero) if z_col]
    for d in null:
        if np.sum(d[~zero] ** 2) < 1e-12:
            continue
        statements.append(f"these data do not determine the combination {_describe_direction(d, free_names)}")
    fitted_machine = machine_with_physical(machine, p)
    fitted_soil, fitted_soils = None, None
    if soil is not None:
        base_soil = dataclasses.replace(soil, k_s=np.float64(1.0), mu=np.float64(1.0), eps=np.float64(1.0))
        if n_digs is None:
            fitted_soil = soil_with_physical(base_soil, p)
        else:
            fitted_soils = tuple(soil_with_physical(base_soil, p, dig=d) for d in range(n_digs))
    y_rms = np.sqrt(np.mean(y.reshape(-1, 3) ** 2, axis=0))
    rms = np.sqrt(np.mean(residual**2, axis=0))
    return EquationFitResult(
        machine=fitted_machine, soil=fitted_soil, names=names, fitted=tuple(free), estimate=p, z=z, std_error=std,
        log_std_error=log_std, covariance=cov, correlation=corr, loss=loss, loss_history=np.asarray(history),
        iterations=iterations, method=method, residual=residual, residual_rms=rms,
        relative_residual_rms=rms / np.where(y_rms > 0, y_rms, 1.0), residual_variance=sigma2, dof=dof,
        singular_values=sv, undetermined_directions=null, column_norms=norms, undetermined=tuple(statements),
        n_digs=n_digs, soils=fitted_soils, converged=converged,
    )
