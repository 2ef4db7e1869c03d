"""Many digs into one fit, and the prediction error on digs the fit never saw.

Three pieces:

* :func:`stack_logs`: a list of :class:`~identification.data.DigLog` joined
  into the arrays the fits take (``fit_least_squares``, ``fit_equation_error``):
  ``t`` made strictly increasing across the logs (each log starts one sample
  period after the previous one ends), ``q``, ``qd``, ``qdd``, ``ram_force``,
  ``cut_length`` ``(N, ...)``, each sample's dig ``soil_groups`` ``(N,)``, and
  the contact (and, given, the soil geometry) with one value per sample, so
  that every log keeps its own ground line and slice.
* :func:`holdout_split`: which logs are fitted and which are held out.
* :func:`prediction_error`: how well a fitted result (an
  :class:`~identification.least_squares.LSResult` or an
  :class:`~identification.equation_error.EquationFitResult`) predicts held-out
  logs:

  - torque: ``Gamma(q) F_ram`` measured against the model's
    ``Y(q, qd, qdd, sum dx) theta``, RMS per joint in N m and relative to the
    RMS measured torque;
  - simulation (optional, ``window_s``): the fitted machine driven open loop
    (:func:`exdyn_jax.simulation.rollout`) by the logged ram forces from each
    window's logged start state (smoothed ``q``, ``qd`` and the cut length),
    RMS and largest angle error per joint against the measured angles, rad.

The fitted machine. An equation-error result is a machine and a soil already.
A least-squares result holds base parameters ``beta`` only; the machine used
here is the one closest to the nominal that has them: ``theta = theta0 + S
dz`` with ``dz`` the minimum-norm solution of ``B S dz = beta - B theta0``
(``B`` the base-parameter map, ``S`` the nominal magnitudes; soil products
start from 0). Torques and the simulated motion depend on ``theta`` only
through the base parameters wherever the held-out data have the fit's
dependencies (always, for the structural ones), so the choice inside the null
space does not matter there.

The soil of a held-out log (``held_out_soil``): ``"shared"`` uses the fitted
soil (a fit with one soil for all samples); an integer (or one per log) uses
that fitted dig's soil; ``"refit"`` keeps the fitted machine and fits only the
held-out log's three soil products to its own torques (linear least squares,
minimum norm): the machine is then what is tested, with the soil calibrated
per dig, as a per-dig fit implies. The default is ``"shared"`` for a fit with
one soil and ``"refit"`` for one with a soil per dig.

Enable float64 (``jax.config.update("jax_enable_x64", True)``) before calling.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.machine import Machine
from exdyn_jax.messages import shown
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.simulation import rollout
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from exdyn_jax.xla_options import BATCH_COMPILER_OPTIONS
from identification.data import DigLog, split_windows
from identification.equation_error import EquationFitResult
from identification.least_squares import (
    N_MACHINE,
    LSResult,
    check_soil_groups,
    joint_torques,
)
from identification.regressor import (
    N_SOIL,
    machine_with_parameters,
    parameter_vector,
    regressor_batch,
    soil_with_products,
)
from identification.simulation_error import SimulationFitResult, hold_slope, substep_forces

_SOIL_CONSTANTS = ("k_p", "k_s", "mu", "N", "eps")
_CONTACT_LEAVES = ("ground_height", "sharpness", "velocity_scale")


# ----------------------------------------------------------------------------- stacking


class StackedLogs(NamedTuple):
    """Several logs as one data set (numpy; ``N`` samples in all).

    Attributes:
        t: ``(N,)`` s, strictly increasing across the logs.
        q, qd, qdd: ``(N, 3)`` rad, rad/s, rad/s^2 (smoothed).
        ram_force: ``(N, 3)`` N.
        cut_length: ``(N,)`` m, each log's own.
        soil_groups: ``(N,)`` int, each sample's dig, or ``None`` (one soil).
        contact: :class:`~exdyn_jax.soil.SoilContact` with ``(N,)`` leaves
            (each log's ground line, sharpness, velocity scale).
        soil: the :class:`~exdyn_jax.soil.AlekseevaSoil` given, geometry leaves
            ``(N,)`` when one soil per log was given; ``None`` if none was.
        log_index: ``(N,)`` int, which log each sample came from.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    ram_force: np.ndarray
    cut_length: np.ndarray
    soil_groups: np.ndarray | None
    contact: SoilContact
    soil: AlekseevaSoil | None
    log_index: np.ndarray

    def fit_arguments(self) -> tuple:
        """``(t, q, qd, qdd, ram_force)``, the positional data of the fits
        (after the machine)."""
        return self.t, self.q, self.qd, self.qdd, self.ram_force

    def fit_options(self) -> dict[str, Any]:
        """``soil``, ``contact``, ``cut_length``, ``soil_groups`` as keywords of
        the fits."""
        return {"soil": self.soil, "contact": self.contact, "cut_length": self.cut_length, "soil_groups": self.soil_groups}


def _as_logs(logs, where: str) -> list[DigLog]:
    if isinstance(logs, DigLog):
        logs = [logs]
    logs = list(logs)
    if not logs:
        raise ValueError(f"{where}: no logs given")
    for i, log in enumerate(logs):
        if not isinstance(log, DigLog):
            raise TypeError(f"{where}: logs[{i}] must be a DigLog, got {type(log).__name__}")
    return logs


def _soils_per_log(soil, n_logs: int, where: str) -> list[AlekseevaSoil | None]:
    """``soil`` as one entry per log: None, one soil for all, or a sequence."""
    if soil is None or isinstance(soil, AlekseevaSoil):
        return [soil] * n_logs
    soils = list(soil)
    if len(soils) != n_logs:
        raise ValueError(f"{where}: soil: expected one soil or one per log ({n_logs}), got {len(soils)}")
    for i, s in enumerate(soils):
        if not isinstance(s, AlekseevaSoil):
            raise TypeError(f"{where}: soil[{i}] must be an AlekseevaSoil, got {type(s).__name__}")
    return soils


def _log_name(log: DigLog, i: int) -> str:
    return f"logs[{i}]" + ("" if log.source is None else f" ({log.source})")


def _stack_contacts(logs: list[DigLog]) -> SoilContact:
    first = logs[0].contact
    for i, log in enumerate(logs[1:], start=1):
        if (log.contact.mode, log.contact.payload) != (first.mode, first.payload):
            raise ValueError(
                f"stack_logs: {_log_name(log, i)} has contact mode={log.contact.mode!r}, payload={log.contact.payload}; "
                f"logs[0] has mode={first.mode!r}, payload={first.payload}: one fit needs one contact model"
            )
    leaves = {
        name: np.concatenate([np.broadcast_to(np.asarray(getattr(log.contact, name), np.float64), (len(log),)) for log in logs])
        for name in _CONTACT_LEAVES
    }
    return dataclasses.replace(first, **leaves)


def _stack_soils(soils: list[AlekseevaSoil], logs: list[DigLog]) -> AlekseevaSoil:
    """One soil whose geometry leaves are ``(N,)`` (each log's), constants the first soil's."""
    out = {}
    for field in dataclasses.fields(AlekseevaSoil):
        values = [np.asarray(getattr(s, field.name), np.float64) for s in soils]
        for i, v in enumerate(values):
            if v.shape != ():
                raise ValueError(f"stack_logs: soil[{i}].{field.name}: one soil per log must have scalar leaves, got shape {v.shape}")
        if field.name in _SOIL_CONSTANTS:
            out[field.name] = values[0]  # start values / magnitudes only: the fits estimate them
        else:
            out[field.name] = np.concatenate([np.full(len(log), v) for v, log in zip(values, logs)])
    return AlekseevaSoil(**out)


def stack_logs(logs: DigLog | Sequence[DigLog], *, soil=None, soil_groups="per_log") -> StackedLogs:
    """Join logs into one data set for a fit over many digs.

    Args:
        logs: the :class:`~identification.data.DigLog` s (or one).
        soil: the Alekseeva soil geometry the fit is to use: ``None``, one
            :class:`~exdyn_jax.soil.AlekseevaSoil` for every log, or one per log
            (e.g. different slices ``h``; scalar leaves): its geometry
            (``b``, ``h``, ``V_b``, ``density``, ``direction_offset``) then gets
            one value per sample and its constants (``k_p``, ``k_s``, ``mu``,
            ``N``, ``eps``, only start values and magnitudes to the fits) are
            those of the first soil.
        soil_groups: ``"per_log"`` (log ``i`` is dig ``i``: a soil per log),
            ``"shared"`` (one soil for all: ``soil_groups`` is ``None``), or one
            integer per log (logs with the same number share a soil; numbered
            ``0..G-1`` without gaps).

    Returns:
        :class:`StackedLogs`; ``stacked.fit_arguments()`` and
        ``stacked.fit_options()`` are what the fits take after the machine.

    Raises:
        ValueError: logs with different contact modes, bad ``soil_groups``.
    """
    logs = _as_logs(logs, "stack_logs")
    soils = _soils_per_log(soil, len(logs), "stack_logs")
    if isinstance(soil_groups, str):
        if soil_groups not in ("per_log", "shared"):
            raise ValueError(f"soil_groups: expected 'per_log', 'shared' or one integer per log, got {shown(soil_groups)}")
        per_log = None if soil_groups == "shared" else np.arange(len(logs))
    else:
        per_log = np.asarray(soil_groups)
        if per_log.shape != (len(logs),):
            raise ValueError(f"soil_groups: expected one dig index per log ({len(logs)},), got shape {per_log.shape}")
        check_soil_groups(per_log, len(logs))
    # each log starts one of its sample periods after the previous one ends
    times, end = [], None
    for log in logs:
        t = np.asarray(log.t, np.float64)
        t = t if end is None else t - t[0] + end + 1.0 / log.sample_rate
        times.append(t)
        end = t[-1]
    cat = lambda name: np.concatenate([np.asarray(getattr(log, name), np.float64) for log in logs])
    counts = [len(log) for log in logs]
    log_index = np.repeat(np.arange(len(logs)), counts)
    if soil is None or isinstance(soil, AlekseevaSoil):
        stacked_soil = soil
    else:
        stacked_soil = _stack_soils(soils, logs)
    return StackedLogs(
        t=np.concatenate(times), q=cat("q"), qd=cat("qd"), qdd=cat("qdd"), ram_force=cat("ram_force"),
        cut_length=cat("cut_length"), soil_groups=None if per_log is None else per_log.astype(np.int64)[log_index],
        contact=_stack_contacts(logs), soil=stacked_soil, log_index=log_index,
    )


# ----------------------------------------------------------------------------- split


class Split(NamedTuple):
    """Logs to fit and logs held out (and their indices in the list given)."""

    train: list[DigLog]
    test: list[DigLog]
    train_indices: tuple[int, ...]
    test_indices: tuple[int, ...]


def holdout_split(logs: Sequence[DigLog], held_out=0.25, *, seed: int | None = None) -> Split:
    """Split logs into a fitted and a held-out set.

    Args:
        logs: the logs (two or more).
        held_out: a fraction in (0, 1): ``max(1, round(fraction * L))`` logs are
            held out, the last ones (logs are usually in recording order, so
            the test is on later digs), or randomly chosen with ``seed``; or
            a sequence of log indices to hold out. At least one log is left to fit.
        seed: with a fraction, pick the held-out logs at random
            (``numpy.random.default_rng(seed)``).
    """
    logs = _as_logs(logs, "holdout_split")
    n = len(logs)
    if n < 2:
        raise ValueError(f"holdout_split: need at least two logs (one to fit, one to hold out), got {n}")
    if isinstance(held_out, (float, int, np.floating, np.integer)) and not isinstance(held_out, bool) and np.ndim(held_out) == 0:
        frac = float(held_out)
        if not 0.0 < frac < 1.0:
            raise ValueError(f"held_out: a fraction must lie in (0, 1), got {shown(held_out)} (give indices as a list)")
        k = min(max(1, round(frac * n)), n - 1)
        if seed is None:
            test = list(range(n - k, n))
        else:
            test = sorted(int(i) for i in np.random.default_rng(seed).choice(n, size=k, replace=False))
    else:
        test = [int(i) for i in held_out]
        bad = [i for i in test if not 0 <= i < n]
        if bad:
            raise ValueError(f"held_out: index {bad[0]} is outside 0..{n - 1}")
        if len(set(test)) != len(test):
            raise ValueError(f"held_out: indices must be distinct, got {list(held_out)}")
        if not test or len(test) == n:
            raise ValueError(f"held_out: hold out at least one log and keep at least one to fit, got {list(held_out)} of {n}")
        test = sorted(test)
    train = [i for i in range(n) if i not in test]
    return Split([logs[i] for i in train], [logs[i] for i in test], tuple(train), tuple(test))


# ----------------------------------------------------------------------------- the fitted parameters


def _result_digs(result) -> int:
    return 1 if result.n_digs is None else int(result.n_digs)


def _has_soil(result) -> bool:
    if isinstance(result, LSResult):
        return any(c >= N_MACHINE for c in result.base.independent)
    return result.soil is not None or result.soils is not None


def fitted_parameters(result, machine: Machine | None = None, soil: AlekseevaSoil | None = None):
    """The linear parameters of a fitted result: ``(theta_machine (18,),
    soil_products (G, 3))`` (SI; ``G = 1`` for one soil; zeros without soil terms).

    An :class:`~identification.equation_error.EquationFitResult` gives its
    machine and soils (``result.theta()``). An
    :class:`~identification.least_squares.LSResult` gives the parameters
    closest to the nominal ``machine`` that have its base parameters (see the
    module docstring; undetermined base parameters are left out); ``soil``
    (optional) sets the scale of the soil products in that choice.
    """
    if isinstance(result, (EquationFitResult, SimulationFitResult)):
        theta = np.asarray(result.theta(), np.float64)
        return theta[:N_MACHINE], theta[N_MACHINE:].reshape(_result_digs(result), N_SOIL)
    if not isinstance(result, LSResult):
        raise TypeError(f"result: expected an LSResult or an EquationFitResult, got {type(result).__name__}")
    if machine is None:
        raise ValueError("machine: an LSResult holds base parameters only; give the nominal machine it was fitted with")
    n_digs = _result_digs(result)
    n_par = len(result.base.parameter_names)
    theta0 = np.zeros(n_par)
    theta0[:N_MACHINE] = parameter_vector(machine)[:N_MACHINE]
    scale = np.abs(theta0)
    if soil is not None:
        products = parameter_vector(machine, _scalar_constants(soil))[N_MACHINE:]
        scale[N_MACHINE:] = np.tile(np.abs(products), n_digs)
    scale = np.where(scale > 0, scale, 1.0)
    B = result.base.matrix()
    known = np.isfinite(result.estimate)
    Bs = B[known] * scale[None, :]
    dz = np.linalg.lstsq(Bs, result.estimate[known] - B[known] @ theta0, rcond=None)[0]
    theta = theta0 + scale * dz
    return theta[:N_MACHINE], theta[N_MACHINE:].reshape(n_digs, N_SOIL)


def _scalar_constants(soil: AlekseevaSoil) -> AlekseevaSoil:
    """The soil with its constants reduced to scalars (their largest magnitude), for scales only."""
    vals = {f: np.float64(np.max(np.abs(np.asarray(getattr(soil, f), np.float64)))) for f in _SOIL_CONSTANTS}
    return dataclasses.replace(soil, **vals)


# ----------------------------------------------------------------------------- prediction error


def _refit_products(Ys, residual) -> np.ndarray:
    """Minimum-norm least squares of the soil columns ``(3 n, 3)`` on a torque residual."""
    norms = np.linalg.norm(Ys, axis=0)
    if not np.any(norms > 0):
        return np.zeros(N_SOIL)  # the bucket never engages: nothing to fit, nothing to predict
    norms = np.where(norms > 0, norms, 1.0)
    sol = np.linalg.lstsq(Ys / norms, residual, rcond=1e-10)[0]
    return sol / norms


def _soil_choice(result, held_out_soil, n_logs: int) -> tuple[str, list[int] | None]:
    n_digs = _result_digs(result)
    if held_out_soil is None:
        held_out_soil = "shared" if result.n_digs is None else "refit"
    if isinstance(held_out_soil, str):
        if held_out_soil not in ("shared", "refit"):
            raise ValueError(f"held_out_soil: expected 'shared', 'refit', a dig index or one per log, got {shown(held_out_soil)}")
        if held_out_soil == "shared" and result.n_digs is not None and n_digs > 1:
            raise ValueError(
                f"held_out_soil: 'shared' needs a fit with one soil; this one has {n_digs} digs: "
                "use 'refit' or say which fitted dig's soil each held-out log is in"
            )
        return held_out_soil, None
    digs = np.broadcast_to(np.asarray(held_out_soil), (n_logs,)) if np.ndim(held_out_soil) == 0 else np.asarray(held_out_soil)
    if digs.shape != (n_logs,) or not np.issubdtype(digs.dtype, np.integer):
        raise ValueError(f"held_out_soil: expected a dig index or one per log ({n_logs}), got {shown(held_out_soil)}")
    bad = np.flatnonzero((digs < 0) | (digs >= n_digs))
    if bad.size:
        raise ValueError(f"held_out_soil[{bad[0]}]: the fit has {n_digs} digs (0..{n_digs - 1}), got {digs[bad[0]]}")
    return "dig", [int(g) for g in digs]


@functools.partial(jax.jit, static_argnames=("substeps",), compiler_options=BATCH_COMPILER_OPTIONS)  # vmapped: see simulation_error._batch_jit
def _window_rollouts(machine: Machine, soils, contacts, q0, qd0, forces, slopes, dt, cut0, *, substeps: int):
    def one(soil, contact, q_start, qd_start, f, slope, c0):
        return rollout(machine, q_start, qd_start, substep_forces(f, slope, substeps), dt, soil, contact, c0,
                       options=SimOptions.vmapped(substeps=substeps, fusion_barriers="full")).q  # vmapped over the windows

    return jax.vmap(one)(soils, contacts, q0, qd0, forces, slopes, cut0)


def _stack_trees(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.result_type(float)) for x in xs]), *trees)


def _f(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _fl(xs):
    return [_f(x) for x in np.asarray(xs, np.float64)]


def prediction_error(
    result,
    logs: DigLog | Sequence[DigLog],
    *,
    machine: Machine | None = None,
    soil=None,
    held_out_soil=None,
    window_s: float | None = None,
    substeps: int = 1,
    interval: int | None = None,
    masks=None,
    hold="linear",
    hold_period=1e-3,
) -> dict[str, Any]:
    """Prediction error of a fitted result on held-out logs (JSON-ready).

    Args:
        result: an :class:`~identification.least_squares.LSResult` or an
            :class:`~identification.equation_error.EquationFitResult`.
        logs: the held-out :class:`~identification.data.DigLog` s; each keeps
            its contact (ground line) and cut length.
        machine: the nominal machine of the fit (kinematics, rams, gravity,
            friction shape): required for an LSResult; default for an
            equation-error result: its fitted machine.
        soil: the Alekseeva soil geometry of the held-out logs (``b``, ``h``,
            ``V_b``, ``direction_offset``; the constants are not used): one for
            all, or one per log; required when the fit has soil terms.
        held_out_soil: ``"shared"``, ``"refit"``, a fitted dig's index or one
            per log; default ``"shared"`` for a fit with one soil, ``"refit"``
            with a soil per dig (module docstring).
        window_s: with a length in s, also the simulation error over windows of
            that length (:func:`identification.data.split_windows`; the logs
            must share one sample rate); ``None`` skips it.
        substeps: RK4 steps per sample period in the simulation.
        interval: with a number of sample periods, also the error of the
            integral (momentum) form over intervals of that length
            (:func:`identification.momentum.integral_rows`); ``None`` skips it.
        masks: per log, ``(n,)`` bool, the samples the integral form may use
            (intervals never span a left-out one); default all.
        hold: ``"linear"``, ``"zero-order"`` or ``"linear-held"``, one for all
            logs or one per log: how the logged force acted between samples,
            in the integral form and in the simulated windows (as in
            :func:`identification.simulation_error.fit_simulation_error`);
            hold_period: s, the controller's hold period for
            ``"linear-held"``, one or one per log (see
            :func:`identification.momentum.integral_rows`).

    Returns:
        ``{"method", "held_out_soil", "n_logs", "n_samples", "torque":
        {"rms_Nm", "measured_rms_Nm", "relative_rms"}, "logs": [per log: index,
        source, n_samples, torque_rms_Nm, relative_rms, soil_products],
        "simulation": None or {"window_s", "n_windows", "substeps",
        "rms_rad", "max_abs_rad", "non_finite_windows", "per_log_rms_rad"}}``;
        vectors are per joint (boom, arm, bucket), non-finite numbers ``None``.
    """
    logs = _as_logs(logs, "prediction_error")
    if not isinstance(result, (LSResult, EquationFitResult, SimulationFitResult)):
        raise TypeError(f"result: expected an LSResult, EquationFitResult or SimulationFitResult, got {type(result).__name__}")
    if machine is None:
        if isinstance(result, LSResult):
            raise ValueError("machine: an LSResult holds base parameters only; give the nominal machine it was fitted with")
        machine = result.machine
    soils = _soils_per_log(soil, len(logs), "prediction_error")
    with_soil = _has_soil(result)
    if with_soil and soils[0] is None:
        raise ValueError("soil: the fit has soil terms; give the held-out logs' soil geometry (b, h, V_b, direction_offset)")
    for i, s in enumerate(soils):
        if s is not None:
            shapes = {f.name: np.shape(getattr(s, f.name)) for f in dataclasses.fields(s)}
            bad = [k for k, v in shapes.items() if v != ()]
            if bad:
                raise ValueError(f"soil: the soil of logs[{i}] must have scalar leaves (one log, one soil); {bad[0]} has shape {shapes[bad[0]]}")
    choice, digs = _soil_choice(result, held_out_soil, len(logs))
    theta_m, products = fitted_parameters(result, machine, soils[0])

    per_log, errors, measured, used_products = [], [], [], []
    for i, (log, s) in enumerate(zip(logs, soils)):
        use_soil = s if with_soil or choice == "refit" else None
        Y = np.asarray(regressor_batch(
            machine, log.q, log.qd, log.qdd, soil=use_soil, contact=None if use_soil is None else log.contact,
            cut_length=None if use_soil is None else log.cut_length,
        ))  # (n, 3, 21)
        tau = joint_torques(machine, log.q, log.ram_force)
        pred = Y[..., :N_MACHINE] @ theta_m
        p = np.zeros(N_SOIL)
        if use_soil is not None:
            Ys = Y[..., N_MACHINE:].reshape(-1, N_SOIL)
            if choice == "refit":
                p = _refit_products(Ys, (tau - pred).reshape(-1))
            elif choice == "dig":
                p = products[digs[i]]
            else:
                p = products[0]
            pred = pred + Y[..., N_MACHINE:] @ p
        err = tau - pred
        errors.append(err)
        measured.append(tau)
        used_products.append(p)
        rms = np.sqrt(np.mean(err**2, axis=0))
        tau_rms = np.sqrt(np.mean(tau**2, axis=0))
        per_log.append({
            "index": i, "source": None if log.source is None else str(log.source), "n_samples": len(log),
            "torque_rms_Nm": _fl(rms), "relative_rms": _fl(rms / np.where(tau_rms > 0, tau_rms, np.nan)),
            "soil_products": None if use_soil is None else dict(zip(("k_p k_s", "k_p mu N", "k_p eps"), _fl(p))),
        })
    err_all, tau_all = np.concatenate(errors), np.concatenate(measured)
    rms = np.sqrt(np.mean(err_all**2, axis=0))
    tau_rms = np.sqrt(np.mean(tau_all**2, axis=0))
    out: dict[str, Any] = {
        "method": result.as_dict()["method"],
        "held_out_soil": choice if digs is None else digs,
        "n_logs": len(logs),
        "n_samples": int(tau_all.shape[0]),
        "torque": {
            "rms_Nm": _fl(rms), "measured_rms_Nm": _fl(tau_rms),
            "relative_rms": _fl(rms / np.where(tau_rms > 0, tau_rms, np.nan)),
        },
        "logs": per_log,
        "simulation": None,
        "integral": None,
    }
    if interval is not None:
        out["integral"] = _integral_error(machine, logs, soils, use_soils=[s if with_soil or choice == "refit" else None for s in soils],
                                          theta_m=theta_m, products=used_products, interval=int(interval), masks=masks, hold=hold,
                                          hold_period=hold_period)
    if window_s is None:
        return out

    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps: must be an integer >= 1, got {shown(substeps)}")
    windows = split_windows(logs, float(window_s))
    fitted_machine = machine_with_parameters(machine, theta_m)
    w_log = np.asarray(windows.log_index)
    if with_soil or choice == "refit":
        win_soils = _stack_trees([soil_with_products(soils[i], used_products[i]) for i in w_log])
        win_contacts = _stack_trees([logs[i].contact for i in w_log])
    else:
        win_soils = win_contacts = None
    dtype = jnp.result_type(float)
    holds = [hold] * len(logs) if isinstance(hold, str) else list(hold)
    slopes = np.asarray([hold_slope(holds[i]) for i in w_log])
    q_sim = np.asarray(_window_rollouts(
        fitted_machine, win_soils, win_contacts, jnp.asarray(windows.q[:, 0], dtype), jnp.asarray(windows.qd[:, 0], dtype),
        jnp.asarray(windows.ram_force, dtype), jnp.asarray(slopes, dtype), jnp.asarray(windows.dt, dtype),
        jnp.asarray(windows.cut_length[:, 0], dtype), substeps=int(substeps),
    ))  # (W, M, 3)
    diff = q_sim - np.asarray(windows.q_measured)
    finite = np.all(np.isfinite(diff), axis=(1, 2))
    d = diff[finite]
    sim_rms = np.sqrt(np.mean(d**2, axis=(0, 1))) if d.size else np.full(3, np.nan)
    sim_max = np.max(np.abs(d), axis=(0, 1)) if d.size else np.full(3, np.nan)
    per_log_rms = []
    for i in range(len(logs)):
        sel = diff[finite & (w_log == i)]
        per_log_rms.append(_fl(np.sqrt(np.mean(sel**2, axis=(0, 1)))) if sel.size else None)
    out["simulation"] = {
        "window_s": float(window_s), "n_windows": int(diff.shape[0]), "substeps": int(substeps), "hold": sorted(set(holds)),
        "rms_rad": _fl(sim_rms), "max_abs_rad": _fl(sim_max), "non_finite_windows": int((~finite).sum()),
        "per_log_rms_rad": per_log_rms,
    }
    return out


def _integral_error(machine, logs, soils, *, use_soils, theta_m, products, interval: int, masks, hold,
                    hold_period) -> dict[str, Any]:
    """Held-out error of the integral form with each log's soil products as
    used for its torque error (N m s per interval)."""
    from identification.momentum import integral_rows

    holds = [hold] * len(logs) if isinstance(hold, str) else list(hold)
    periods = list(np.broadcast_to(np.asarray(hold_period, dtype=np.float64), (len(logs),)))
    errors, targets = [], []
    for i, log in enumerate(logs):
        keep = np.ones(len(log), bool) if masks is None else np.asarray(masks[i], bool)
        idx = np.flatnonzero(keep)
        if idx.size < 2:
            continue
        seg = np.concatenate([[0], np.cumsum(np.diff(idx) != 1)])
        s = use_soils[i]
        rows = integral_rows(machine, log.t[idx], log.q[idx], log.qd[idx], log.ram_force[idx], soil=s,
                             contact=None if s is None else log.contact, cut_length=None if s is None else log.cut_length[idx],
                             interval=interval, segments=seg, hold=holds[i], hold_period=periods[i])
        pred = rows.Y[..., :N_MACHINE] @ theta_m
        if s is not None:
            pred = pred + rows.Y[..., N_MACHINE:] @ products[i]
        errors.append(rows.target - pred)
        targets.append(rows.target)
    if not errors:
        return {"interval_samples": interval, "n_intervals": 0, "rms_Nms": None, "measured_rms_Nms": None, "relative_rms": None}
    err, tgt = np.concatenate(errors), np.concatenate(targets)
    rms, tgt_rms = np.sqrt(np.mean(err**2, axis=0)), np.sqrt(np.mean(tgt**2, axis=0))
    return {
        "interval_samples": interval, "n_intervals": int(err.shape[0]), "rms_Nms": _fl(rms), "measured_rms_Nms": _fl(tgt_rms),
        "relative_rms": _fl(rms / np.where(tgt_rms > 0, tgt_rms, np.nan)),
    }


__all__ = ["Split", "StackedLogs", "fitted_parameters", "holdout_split", "prediction_error", "stack_logs"]
