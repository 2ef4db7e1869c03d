"""Linear least squares on the dynamic regressor: the classical baseline.

Model (``identification.regressor``): the joint torques the rams deliver,
``tau = Gamma(q) F_ram`` (``Gamma`` from :func:`exdyn_jax.rams.ram_jacobian`,
diagonal lever arms), are linear in the parameters,
``tau = Y(q, qd, qdd, sum(dx)) theta = Y_b beta``, with ``Y_b`` the columns of
the base parameters ``beta`` (:func:`~identification.regressor.find_base_parameters`
on the data's own regressor). :func:`fit_least_squares` solves

    min_beta || w * (tau - Y_b beta) ||^2

(``w`` per-row weights, e.g. 1 / noise standard deviation of each joint) and
reports:

* the estimates of ``beta``, the residual variance
  ``sigma^2 = ||w r||^2 / (M - r)`` (M rows, r base parameters), the covariance
  ``sigma^2 (W^T W)^-1`` of the weighted base regressor ``W``, standard errors
  and correlations;
* the singular values of ``W`` with its columns scaled to unit norm, and the
  condition number (the ratio of the extreme ones): how well these data
  excite each direction;
* in plain words, what the data cannot determine: parameters without effect on
  the torques (e.g. the boom's mass; the soil products when the bucket never
  engages the soil), parameters that act only through a combination (a link's
  mass apart from the first moment and inertia of the links inboard; ``k_p mu N``
  apart from ``k_p k_s`` while ``b h`` is constant), and combinations of base
  parameters that these data leave undetermined (scaled singular value below
  ``rtol`` times the largest): the estimates and standard errors of the
  base parameters involved are NaN and infinity.

The solve is numpy float64 on the jit-compiled stacked regressor; enable
float64 in JAX (``jax.config.update("jax_enable_x64", True)``) before calling.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.kinematics import tip_position
from exdyn_jax.machine import Machine
from exdyn_jax.rams import ram_jacobian
from exdyn_jax.soil import AlekseevaSoil, SoilContact, engagement

from identification.regressor import (
    SOIL,
    SOIL_NAMES,
    BaseParameters,
    _as_samples,
    find_base_parameters,
    parameter_vector,
    stacked_regressor,
)

# A base parameter whose squared loading on the undetermined directions
# exceeds this is reported as undetermined (NaN estimate, infinite error).
_LOADING_TOL = 1e-6


@dataclasses.dataclass(frozen=True)
class LSResult:
    """The least-squares fit of the base parameters (numpy, SI units).

    Attributes:
        base: the :class:`~identification.regressor.BaseParameters` fitted.
        names: ``(r,)`` names of the base parameters (``base.names``).
        estimate: ``(r,)`` estimates of ``beta`` (NaN where undetermined).
        std_error: ``(r,)`` standard errors (``inf`` where undetermined).
        covariance: ``(r, r)`` ``sigma^2 (W^T W)^-1`` on the determined subspace.
        correlation: ``(r, r)`` correlation matrix (NaN rows where undetermined).
        residual_variance: ``sigma^2`` of the weighted residual (N^2 m^2 when
            unweighted; about 1 when the weights are 1 / noise std).
        dof: degrees of freedom ``M - rank``.
        residual: ``(N, 3)`` measured minus fitted joint torque, N m (unweighted).
        residual_rms: ``(3,)`` RMS of ``residual`` per joint, N m.
        singular_values: ``(r,)`` of the column-scaled weighted base regressor,
            descending (dimensionless).
        condition_number: largest over smallest singular value (``inf`` if one is 0).
        undetermined: plain statements of what these data cannot determine.
        undetermined_directions: ``(k, r)`` unit vectors (in the column-scaled
            coordinates of ``beta``) the data do not determine.
        soil: base parameters that carry the soil products, name ->
            ``(estimate, std_error)`` (N/m^2, N or N/m^3).
        n_samples: number of samples N.
        duration: ``t[-1] - t[0]``, s.
    """

    base: BaseParameters
    names: tuple[str, ...]
    estimate: np.ndarray
    std_error: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    residual_variance: float
    dof: int
    residual: np.ndarray
    residual_rms: np.ndarray
    singular_values: np.ndarray
    condition_number: float
    undetermined: tuple[str, ...]
    undetermined_directions: np.ndarray
    soil: dict[str, tuple[float, float]]
    n_samples: int
    duration: float

    def relative_error(self, theta_true) -> np.ndarray:
        """``(r,)`` ``|estimate - beta_true| / |beta_true|`` for a true ``theta`` ``(21,)``."""
        truth = self.base.project(theta_true)
        return np.abs(self.estimate - truth) / np.abs(truth)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (floats and lists; ``inf``/NaN become ``None``)."""
        f = lambda x: None if not np.isfinite(x) else float(x)  # noqa: E731
        return {
            "method": "ls",
            "n_samples": self.n_samples,
            "duration_s": self.duration,
            "base_parameters": [
                {"name": n, "estimate": f(e), "std_error": f(s)} for n, e, s in zip(self.names, self.estimate, self.std_error)
            ],
            "correlation": [[f(x) for x in row] for row in self.correlation],
            "residual_variance": f(self.residual_variance),
            "residual_rms_Nm": [f(x) for x in self.residual_rms],
            "dof": self.dof,
            "singular_values": [f(x) for x in self.singular_values],
            "condition_number": f(self.condition_number),
            "soil": {k: {"estimate": f(v[0]), "std_error": f(v[1])} for k, v in self.soil.items()},
            "undetermined": list(self.undetermined),
        }


@jax.jit
def _ram_torques(machine: Machine, q, ram_forces):
    # Gamma = (dL/dq)^T; diagonal for this linkage, used in full so that the
    # torques stay right for a linkage where a ram spans two joints
    return jax.vmap(lambda qq, ff: ram_jacobian(machine, qq).T @ ff)(q, ram_forces)


def joint_torques(machine: Machine, q, ram_forces) -> np.ndarray:
    """``Gamma(q) F_ram`` for ``N`` samples, ``(N, 3)`` N m (jit-compiled;
    ``Gamma = ram_jacobian(machine, q)^T``). ``q``, ``ram_forces``: ``(N, 3)`` rad, N."""
    q = _as_samples(q, "q")
    f = _as_samples(ram_forces, "ram_forces", q.shape[0])
    dtype = jnp.result_type(float)
    return np.asarray(_ram_torques(machine, jnp.asarray(q, dtype), jnp.asarray(f, dtype)))


def _row_weights(weights, n: int) -> np.ndarray:
    if weights is None:
        return np.ones(3 * n)
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == (3,):
        w = np.broadcast_to(w, (n, 3))
    if w.shape != (n, 3):
        raise ValueError(f"weights: expected shape (3,) or ({n}, 3), got {w.shape}")
    bad = np.argwhere(~(np.isfinite(w) & (w > 0)))
    if bad.size:
        i, j = bad[0]
        raise ValueError(f"weights[{i}, {j}]: must be positive and finite, got {w[i, j]}")
    return w.reshape(-1)


def _check_time(t, n: int) -> np.ndarray:
    t = np.asarray(t, dtype=np.float64)
    if t.shape != (n,):
        raise ValueError(f"t: expected shape ({n},), got {t.shape}")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise ValueError(f"t[{bad[0]}]: must be finite, got {t[bad[0]]}")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = back[0] + 1
        raise ValueError(f"t[{i}]: time must be strictly increasing, got {t[i]} after {t[i - 1]}")
    return t


def _magnitudes(machine: Machine, soil) -> np.ndarray:
    """``(21,)`` nominal parameter sizes: the machine's values and the soil's
    products (their largest over the samples when the soil varies per sample)."""
    mags = np.abs(parameter_vector(machine))
    if soil is not None:
        products = (soil.k_p * soil.k_s, soil.k_p * soil.mu * soil.N, soil.k_p * soil.eps)
        mags[SOIL] = [np.max(np.abs(np.asarray(p, dtype=np.float64))) for p in products]
    return mags


@jax.jit
def _engagements(machine: Machine, contact: SoilContact, q):
    z = jax.vmap(lambda qq: tip_position(machine, qq))(q)[:, 1]
    return engagement(contact, z)


def _max_engagement(machine: Machine, contact: SoilContact, q) -> float:
    """Largest engagement over the samples (contact leaves may be per sample)."""
    return float(jnp.max(_engagements(machine, contact, jnp.asarray(q, jnp.result_type(float)))))


def _statements(base: BaseParameters, soil_given: bool, max_engagement: float | None) -> list[str]:
    names = base.parameter_names
    out = []
    soil_idx = set(range(SOIL.start, SOIL.stop))
    negl = set(base.negligible)
    if soil_given and soil_idx <= negl:
        out.append(
            f"the bucket does not engage the soil in these data (largest engagement {max_engagement:.3g}): "
            f"{', '.join(SOIL_NAMES)} are not determined"
        )
        negl -= soil_idx
    elif not soil_given:
        negl -= soil_idx  # no soil model given: nothing to say about its products
    for j in sorted(negl):
        out.append(f"{names[j]}: not determined: it has no effect on the joint torques of these data")
    for j in base.dependent:
        into = base.folded_into(j)
        if into:
            out.append(f"{names[j]}: not identifiable on its own; it enters only through {'; '.join(into)}")
        else:
            out.append(f"{names[j]}: not determined: its column is zero after removing the others")
    return out


class Solution(NamedTuple):
    """What :func:`solve_least_squares` returns (numpy; ``r`` unknowns).

    Attributes:
        beta: ``(r,)`` solution on the determined subspace (0 along the rest).
        estimate: ``(r,)`` ``beta`` with NaN for the unknowns that load on an
            undetermined direction.
        std_error: ``(r,)`` standard errors (``inf`` for those unknowns).
        covariance, correlation: ``(r, r)``.
        residual_variance: ``sigma^2 = ||y - W beta||^2 / dof``.
        dof: rows minus the rank used.
        singular_values: ``(r,)`` of ``W`` with unit-norm columns, descending.
        condition_number: their extreme ratio (``inf`` if the smallest is 0).
        null_directions: ``(k, r)`` right singular vectors (unit-scaled
            coordinates) with singular value at most ``rtol`` times the largest.
        null_singular_values: ``(k,)`` their singular values.
    """

    beta: np.ndarray
    estimate: np.ndarray
    std_error: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    residual_variance: float
    dof: int
    singular_values: np.ndarray
    condition_number: float
    null_directions: np.ndarray
    null_singular_values: np.ndarray


def solve_least_squares(W, y, *, rtol: float = 1e-8, rows: int | None = None) -> Solution:
    """Least squares ``min ||y - W beta||`` with its Gauss-Markov statistics.

    The columns of ``W`` ``(M, r)`` are scaled to unit norm and the problem is
    solved by SVD, truncated at singular values ``<= rtol * s_max`` (those
    directions are not determined by the rows: reported, never solved for).
    ``cov = sigma^2 (W^T W)^-1`` on the determined subspace with
    ``sigma^2 = ||r||^2 / (M - rank)``. An unknown whose squared loading on the
    undetermined directions exceeds 1e-6 gets a NaN estimate and an infinite
    standard error.

    ``rows``: the number of equations ``W`` and ``y`` stand for, when they are
    a compressed form (the R factor of ``[W, y]``; default ``W.shape[0]``).
    """
    W = np.asarray(W, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if W.ndim != 2 or y.shape != (W.shape[0],):
        raise ValueError(f"W, y: expected (M, r) and (M,), got {W.shape} and {y.shape}")
    norms = np.linalg.norm(W, axis=0)
    if np.any(norms == 0):
        raise ValueError(f"W: column {int(np.flatnonzero(norms == 0)[0])} is zero")
    U, s, Vt = np.linalg.svd(W / norms, full_matrices=False)
    ok = s > rtol * s[0]
    coef = (U[:, ok].T @ y) / s[ok]
    beta = (Vt[ok].T @ coef) / norms
    resid = y - W @ beta
    rows = W.shape[0] if rows is None else int(rows)
    dof = rows - int(ok.sum())
    if dof <= 0:
        raise ValueError(f"{rows} equations for {int(ok.sum())} unknowns: need more rows (samples)")
    sigma2 = float(resid @ resid) / dof
    V = Vt[ok].T
    cov = sigma2 * (V / s[ok] ** 2) @ V.T / np.outer(norms, norms)
    null = Vt[~ok]
    lost = np.sum(null**2, axis=0) > _LOADING_TOL
    std = np.where(lost, np.inf, np.sqrt(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr[lost, :] = np.nan
    corr[:, lost] = np.nan
    return Solution(
        beta=beta,
        estimate=np.where(lost, np.nan, beta),
        std_error=std,
        covariance=cov,
        correlation=corr,
        residual_variance=sigma2,
        dof=dof,
        singular_values=s,
        condition_number=float(s[0] / s[-1]) if s[-1] > 0 else float("inf"),
        null_directions=null,
        null_singular_values=s[~ok],
    )


def fit_least_squares(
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
    weights=None,
    rtol: float = 1e-8,
) -> LSResult:
    """Fit the base parameters to recorded motion and ram forces.

    Args:
        machine: the nominal machine: its kinematics, ram geometry, gravity and
            friction velocity scale are taken as known; its inertial, friction
            values (and the soil's constants) only set the magnitudes that decide
            which columns are negligible.
        t: ``(N,)`` sample times, s, strictly increasing.
        q, qd, qdd: ``(N, 3)`` joint angles, rates, accelerations (rad, rad/s,
            rad/s^2), e.g. smoothed and differentiated logs.
        ram_forces: ``(N, 3)`` ram forces, N (positive extends).
        soil, contact, cut_length: the Alekseeva soil (its b, h, V_b,
            direction_offset), its contact settings and the ``(N,)`` cut length
            (see :func:`identification.regressor.regressor_batch`; soil and contact
            leaves may be per sample); ``soil=None`` fits without soil terms.
        weights: ``None``, ``(3,)`` per joint or ``(N, 3)`` per row: positive
            weights on the torque equations (1 / noise standard deviation makes
            ``residual_variance`` about 1 and the errors calibrated).
        rtol: tolerance of the base-parameter analysis and of the undetermined
            directions (relative, on unit-scaled columns).

    Returns:
        :class:`LSResult`.
    """
    q = _as_samples(q, "q")
    n = q.shape[0]
    t = _check_time(t, n)
    qd, qdd = _as_samples(qd, "qd", n), _as_samples(qdd, "qdd", n)
    tau = joint_torques(machine, q, ram_forces).reshape(-1)
    w = _row_weights(weights, n)
    Y = stacked_regressor(machine, q, qd, qdd, soil=soil, contact=contact, cut_length=cut_length)
    if Y.dtype != np.float64:
        warnings.warn("fit_least_squares: the regressor is not float64 (enable jax_enable_x64); accuracy is limited to float32", stacklevel=2)
    if Y.shape[0] <= Y.shape[1]:
        raise ValueError(f"fit_least_squares: {n} samples give {Y.shape[0]} torque equations for {Y.shape[1]} parameters: need more samples")
    # One QR of the weighted system [Y, tau]: the analysis and the solve need
    # only its (22, 22) R factor (same norms, spans and residual norm).
    packed = np.linalg.qr(np.concatenate([w[:, None] * Y, (w * tau)[:, None]], axis=1), mode="r")
    Yw, tw = packed[:, :-1], packed[:, -1]
    base = find_base_parameters(Yw, magnitudes=_magnitudes(machine, soil), rtol=rtol)
    r = base.count
    if r == 0:
        raise ValueError("fit_least_squares: the data determine no parameter (every regressor column is zero)")
    sol = solve_least_squares(base.base_columns(Yw), tw, rtol=rtol, rows=Y.shape[0])
    beta = sol.beta
    residual = (tau - Y[:, list(base.independent)] @ beta).reshape(n, 3)

    max_e = _max_engagement(machine, contact, q) if soil is not None else None
    statements = _statements(base, soil is not None, max_e)
    for d, sv in zip(sol.null_directions, sol.null_singular_values):
        parts = [f"{d[i]:+.3g} [{base.names[i]}]" for i in np.argsort(-np.abs(d)) if abs(d[i]) > 1e-3]
        statements.append(f"these data do not determine the combination {' '.join(parts)} (scaled singular value {sv:.3g})")
    soil_cols = set(range(SOIL.start, SOIL.stop))
    soil_out = {}
    for i, c in enumerate(base.independent):
        if c in soil_cols:
            soil_out[base.names[i]] = (float(sol.estimate[i]), float(sol.std_error[i]))
    return LSResult(
        base=base,
        names=base.names,
        estimate=sol.estimate,
        std_error=sol.std_error,
        covariance=sol.covariance,
        correlation=sol.correlation,
        residual_variance=sol.residual_variance,
        dof=sol.dof,
        residual=residual,
        residual_rms=np.sqrt(np.mean(residual**2, axis=0)),
        singular_values=sol.singular_values,
        condition_number=sol.condition_number,
        undetermined=tuple(statements),
        undetermined_directions=sol.null_directions,
        soil=soil_out,
        n_samples=n,
        duration=float(t[-1] - t[0]),
    )


def predict_torques(result: LSResult, machine: Machine, q, qd, qdd, *, soil=None, contact=None, cut_length=None) -> np.ndarray:
    """Joint torques ``(N, 3)`` (N m) the fitted base parameters predict for a
    motion (e.g. a held-out dig): ``Y_b beta``. Undetermined base parameters
    make the prediction NaN only where their columns are non-zero."""
    Y = stacked_regressor(machine, q, qd, qdd, soil=soil, contact=contact, cut_length=cut_length)
    Wb = result.base.base_columns(Y)
    est = np.where(np.isnan(result.estimate), 0.0, result.estimate)
    pred = Wb @ est
    unknown = np.isnan(result.estimate)
    if unknown.any():
        touched = np.any(Wb[:, unknown] != 0.0, axis=1)
        pred = np.where(touched, np.nan, pred)
    return pred.reshape(-1, 3)


__all__ = ["LSResult", "Solution", "fit_least_squares", "joint_torques", "predict_torques", "solve_least_squares"]
