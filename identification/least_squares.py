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

Several digs, one machine (``soil_groups``): an ``(N,)`` integer array gives
each sample's dig ``0..G-1``. The 18 inertial and friction parameters stay
shared, and the 3 soil columns are split into ``3 G``: column ``k`` of dig
``g`` is the soil column ``k`` on the samples of dig ``g`` and zero elsewhere
(:func:`split_soil_columns`). The parameter vector is then
``(18 + 3 G,)`` (:func:`grouped_parameter_names`, e.g. ``"k_p k_s [dig 1]"``;
:func:`grouped_parameter_vector`), the base-parameter analysis runs on the
split regressor, so every statement names its dig, and with one slice ``b h``
per dig each dig's ``k_p mu N [dig g]`` folds into its own ``k_p k_s [dig g]``.
``soil_groups=None`` is one soil for all samples (21 parameters).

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
from exdyn_jax.soil import AlekseevaSoil, SoilContact, engagement
from identification.momentum import ram_torques_and_jacobians
from identification.regressor import (
    N_FRICTION,
    N_INERTIAL,
    N_SOIL,
    PARAMETER_NAMES,
    PARAMETER_UNITS,
    PREFERRED_ORDER,
    SOIL,
    SOIL_NAMES,
    BaseParameters,
    TooFewEquations,
    _as_samples,
    find_base_parameters,
    parameter_vector,
    stacked_regressor,
)

# A base parameter whose squared loading on the undetermined directions
# exceeds this is reported as undetermined (NaN estimate, infinite error).
_LOADING_TOL = 1e-6
N_MACHINE = N_INERTIAL + N_FRICTION  # 18 parameters shared by all digs
_MAX_REJECT_ROUNDS = 20
SERIAL_BLOCK = 10  # integral-form intervals per block of the serial (batch-means) covariance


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
        residual: ``(N, 3)`` measured minus fitted joint torque, N m (unweighted);
            ``(M, 3)`` N m s per interval for the integral form.
        residual_rms: ``(3,)`` RMS of ``residual`` per joint over the kept
            equations, N m (N m s for the integral form).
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
        n_digs: ``G`` when the fit had one soil per dig (``soil_groups``),
            else ``None`` (one soil shared by all samples).
        rows: ``(M, 2)`` first and last sample of each interval of the
            integral form (:func:`fit_least_squares_integral`), else ``None``
            (one row of ``residual`` per sample).
        kept: ``(M,)`` bool, the equations the fit used (all but the
            outliers left out by ``reject``), or ``None``.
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
    n_digs: int | None = None
    rows: np.ndarray | None = None
    kept: np.ndarray | None = None

    def relative_error(self, theta_true) -> np.ndarray:
        """``(r,)`` ``|estimate - beta_true| / |beta_true|`` for a true ``theta``
        (``(21,)``, or ``(18 + 3 G,)`` from :func:`grouped_parameter_vector`
        for a fit with ``soil_groups``)."""
        truth = self.base.project(theta_true)
        return np.abs(self.estimate - truth) / np.abs(truth)

    def soil_by_dig(self) -> dict[int, dict[str, tuple[float, float]]]:
        """The soil entries per dig: ``{g: {name: (estimate, std_error)}}``
        with the ``" [dig g]"`` tags removed from the names (a fit without
        ``soil_groups`` gives ``{0: soil}``). A dig whose soil the data do not
        determine has an empty dict."""
        if self.n_digs is None:
            return {0: dict(self.soil)}
        out: dict[int, dict[str, tuple[float, float]]] = {g: {} for g in range(self.n_digs)}
        for name, value in self.soil.items():
            g = _dig_of_name(name)
            out[g][name.replace(f" [dig {g}]", "")] = value
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (floats and lists; ``inf``/NaN become ``None``)."""
        f = lambda x: None if not np.isfinite(x) else float(x)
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
            "n_digs": self.n_digs,
            "form": "acceleration" if self.rows is None else "integral",
            "equations_left_out": 0 if self.kept is None else int((~self.kept).sum()),
            "undetermined": list(self.undetermined),
        }


def joint_torques(machine: Machine, q, ram_forces) -> np.ndarray:
    """``Gamma(q) F_ram`` for ``N`` samples, ``(N, 3)`` N m (jit-compiled, once
    for every ``N``; ``Gamma = ram_jacobian(machine, q)^T``, used in full so that
    the torques stay right for a linkage where a ram spans two joints).
    ``q``, ``ram_forces``: ``(N, 3)`` rad, N."""
    q = _as_samples(q, "q")
    f = _as_samples(ram_forces, "ram_forces", q.shape[0])
    return ram_torques_and_jacobians(machine, q, f)[1]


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


def _magnitudes(machine: Machine, soil, groups: np.ndarray | None = None, n_digs: int | None = None) -> np.ndarray:
    """``(21,)`` (or ``(18 + 3 G,)`` with groups) nominal parameter sizes: the
    machine's values and the soil's products (their largest over the samples,
    of each dig with groups, when the soil varies per sample)."""
    mags = np.abs(parameter_vector(machine))
    if soil is not None:
        products = (soil.k_p * soil.k_s, soil.k_p * soil.mu * soil.N, soil.k_p * soil.eps)
        mags[SOIL] = [np.max(np.abs(np.asarray(p, dtype=np.float64))) for p in products]
    if n_digs is None:
        return mags
    out = np.concatenate([mags[:N_MACHINE], np.zeros(N_SOIL * n_digs)])
    for g in range(n_digs):
        mask = groups == g
        for k, p in enumerate(products):
            p = np.abs(np.asarray(p, dtype=np.float64))
            out[N_MACHINE + N_SOIL * g + k] = np.max(p[mask]) if p.shape == mask.shape else np.max(p)
    return out


# ----------------------------------------------------------------------------- several digs

def check_soil_groups(soil_groups, n: int, *, n_digs: int | None = None) -> tuple[np.ndarray, int]:
    """Validate a per-sample dig index and return ``(groups (N,) int64, G)``.

    ``soil_groups`` must be an integer array of shape ``(n,)`` with values
    ``>= 0``. Without ``n_digs`` (a fit) the digs must be numbered ``0..G-1``
    without gaps, ``G`` = the largest value + 1; with ``n_digs`` (a prediction
    from a fit with that many digs) every value must be below ``n_digs``, and
    ``G = n_digs``. Errors name ``soil_groups`` and the first bad sample.
    """
    g = np.asarray(soil_groups)
    if g.shape != (n,):
        raise ValueError(f"soil_groups: expected shape ({n},) (one dig index per sample), got {g.shape}")
    if g.dtype == bool or not np.issubdtype(g.dtype, np.integer):
        raise ValueError(f"soil_groups: expected integers (each sample's dig 0..G-1), got dtype {g.dtype}")
    g = g.astype(np.int64)
    neg = np.flatnonzero(g < 0)
    if neg.size:
        raise ValueError(f"soil_groups[{neg[0]}]: dig indices must be >= 0, got {g[neg[0]]}")
    if n_digs is not None:
        over = np.flatnonzero(g >= n_digs)
        if over.size:
            raise ValueError(f"soil_groups[{over[0]}]: the fit has {n_digs} digs (0..{n_digs - 1}), got {g[over[0]]}")
        return g, int(n_digs)
    count = int(g.max()) + 1 if n else 0
    missing = np.setdiff1d(np.arange(count), g)
    if missing.size:
        raise ValueError(
            f"soil_groups: digs must be numbered 0..G-1 without gaps; no sample has dig {missing[0]} (largest is {count - 1})"
        )
    return g, count


def _dig_of_name(name: str) -> int:
    return int(name.rsplit("[dig ", 1)[1].split("]", 1)[0])


def grouped_parameter_names(n_digs: int) -> tuple[str, ...]:
    """Names of the ``18 + 3 G`` parameters of a fit with ``G`` digs: the 18
    machine names, then per dig ``"k_p k_s [dig g]"``, ``"k_p mu N [dig g]"``,
    ``"k_p eps [dig g]"``."""
    return PARAMETER_NAMES[:N_MACHINE] + tuple(f"{name} [dig {g}]" for g in range(n_digs) for name in SOIL_NAMES)


def grouped_parameter_units(n_digs: int) -> tuple[str, ...]:
    """Units of :func:`grouped_parameter_names` (SI)."""
    return PARAMETER_UNITS[:N_MACHINE] + PARAMETER_UNITS[N_MACHINE:] * n_digs


def grouped_preferred_order(n_digs: int) -> tuple[int, ...]:
    """:data:`~identification.regressor.PREFERRED_ORDER` for ``G`` digs: the
    machine columns first, then each dig's soil columns in the same order
    (``k_p k_s``, ``k_p eps``, ``k_p mu N`` last, so that with one slice it
    folds into that dig's ``k_p k_s``)."""
    soil_order = [i - N_MACHINE for i in PREFERRED_ORDER if i >= N_MACHINE]
    return tuple(i for i in PREFERRED_ORDER if i < N_MACHINE) + tuple(
        N_MACHINE + N_SOIL * g + k for g in range(n_digs) for k in soil_order
    )


def grouped_parameter_vector(machine: Machine, soils) -> np.ndarray:
    """``theta`` ``(18 + 3 G,)`` of a machine and one Alekseeva soil per dig
    (a sequence of ``G`` soils, scalar constants): the machine's 18 entries of
    :func:`~identification.regressor.parameter_vector`, then each soil's
    ``(k_p k_s, k_p mu N, k_p eps)``."""
    soils = list(soils)
    if not soils:
        raise ValueError("soils: need one soil per dig, got none")
    parts = [parameter_vector(machine)[:N_MACHINE]] + [parameter_vector(machine, s)[SOIL] for s in soils]
    return np.concatenate(parts)


def split_soil_columns(Y, soil_groups, n_digs: int) -> np.ndarray:
    """The regressor of a fit with one soil per dig.

    Args:
        Y: ``(N, 3, 21)`` (or the stacked ``(3 N, 21)``) regressor.
        soil_groups: ``(N,)`` integer dig of each sample, ``0..n_digs-1``.
        n_digs: ``G``.

    Returns:
        ``(N, 3, 18 + 3 G)`` (or ``(3 N, 18 + 3 G)``): the machine columns
        unchanged, and soil column ``k`` of dig ``g`` equal to ``Y[..., 18 + k]``
        on the samples of dig ``g``, zero elsewhere.
    """
    Y = np.asarray(Y)
    stacked = Y.ndim == 2
    Y3 = Y.reshape(-1, 3, Y.shape[-1]) if stacked else Y
    groups = np.asarray(soil_groups)
    onehot = (groups[:, None] == np.arange(n_digs)[None, :]).astype(Y.dtype)  # (N, G)
    soil = onehot[:, None, :, None] * Y3[:, :, None, SOIL]  # (N, 3, G, 3)
    out = np.concatenate([Y3[..., :N_MACHINE], soil.reshape(Y3.shape[0], 3, N_SOIL * n_digs)], axis=-1)
    return out.reshape(-1, out.shape[-1]) if stacked else out


@jax.jit
def _engagements(machine: Machine, contact: SoilContact, q):
    z = jax.vmap(lambda qq: tip_position(machine, qq))(q)[:, 1]
    return engagement(contact, z)


def _max_engagement(machine: Machine, contact: SoilContact, q, groups: np.ndarray | None = None, n_digs: int | None = None):
    """Largest engagement over the samples (contact leaves may be per sample);
    with groups, ``(G,)`` the largest of each dig."""
    e = np.asarray(_engagements(machine, contact, jnp.asarray(q, jnp.result_type(float))))
    if n_digs is None:
        return float(np.max(e))
    return np.array([np.max(e[groups == g]) for g in range(n_digs)])


def _statements(base: BaseParameters, soil_given: bool, max_engagement, n_digs: int | None = None) -> list[str]:
    names = base.parameter_names
    out = []
    negl = set(base.negligible)
    if n_digs is None:
        blocks = [(set(range(SOIL.start, SOIL.stop)), "", max_engagement)]
    else:
        blocks = [
            (set(range(N_MACHINE + N_SOIL * g, N_MACHINE + N_SOIL * (g + 1))), f"dig {g}: ", max_engagement[g])
            for g in range(n_digs)
        ]
    for soil_idx, lead, max_e in blocks:
        if soil_given and soil_idx <= negl:
            out.append(
                f"{lead}the bucket does not engage the soil in these data (largest engagement {max_e:.3g}): "
                f"{', '.join(names[j] for j in sorted(soil_idx))} are not determined"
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
    soil_groups=None,
    reject: float | None = None,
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
        soil_groups: ``None`` (one soil for all samples) or an ``(N,)``
            integer array, each sample's dig ``0..G-1`` (no gaps): the machine
            stays shared and every dig gets its own three soil products (see
            the module docstring; :func:`split_soil_columns`). Needs a soil.
        reject: ``None`` (keep every equation) or a threshold in robust
            standard deviations: fit, leave out the samples whose weighted
            residual on any joint exceeds ``reject`` times 1.4826 times the
            median absolute residual of that joint, fit again, until the set
            stops changing (at most 20 rounds). For the few samples where the
            smoothed motion cannot follow the force (a ram switching between
            its limits from one control period to the next).

    Returns:
        :class:`LSResult` (``n_digs = G`` with groups).
    """
    q = _as_samples(q, "q")
    n = q.shape[0]
    t = _check_time(t, n)
    qd, qdd = _as_samples(qd, "qd", n), _as_samples(qdd, "qdd", n)
    tau = joint_torques(machine, q, ram_forces).reshape(-1)
    w = _row_weights(weights, n)
    groups, n_digs = _groups(soil, soil_groups, n)
    Y = stacked_regressor(machine, q, qd, qdd, soil=soil, contact=contact, cut_length=cut_length)
    return _fit_rows(machine, Y, tau, w, groups, n_digs, q=q, t=t, soil=soil, contact=contact, rtol=rtol, reject=reject,
                     what=f"{n} samples give")


def fit_least_squares_integral(
    machine: Machine,
    t,
    q,
    qd,
    ram_forces,
    *,
    soil: AlekseevaSoil | None = None,
    contact: SoilContact | None = None,
    cut_length=None,
    weights=None,
    rtol: float = 1e-8,
    soil_groups=None,
    interval: int = 10,
    segments=None,
    hold="linear",
    reject: float | None = None,
    rows=None,
) -> LSResult:
    """Fit the base parameters to the integral (momentum) form of the
    equation of motion (:mod:`identification.momentum`): no accelerations.

    The rows are the integral equations of consecutive intervals of
    ``interval`` sample periods inside each run of equal ``segments`` ids
    (:func:`identification.momentum.integral_rows`); everything else (base
    parameters, statements, several digs, weights, outlier rejection) is as in
    :func:`fit_least_squares`. An interval takes the dig (``soil_groups``)
    and the weights of its first sample. ``LSResult.residual`` is then the
    ``(M, 3)`` integrated torque residual of the intervals, N m s, and
    ``LSResult.rows`` their first and last sample.

    Args:
        machine, t, q, qd, ram_forces, soil, contact, cut_length, weights,
            rtol, soil_groups: as for :func:`fit_least_squares` (no ``qdd``).
        interval: sample periods per interval (>= 1). Longer intervals average
            more force noise against the same rate noise at their two ends.
        segments: ``(N,)`` integers; an interval never joins samples of
            different ids (logs, or runs between left-out samples). Default:
            one segment.
        hold: how the force acts between samples: ``"linear"`` or
            ``"zero-order"``, or one of those per sample.
        reject: outlier threshold (see :func:`fit_least_squares`).
        rows: the :class:`~identification.momentum.IntegralRows` of these
            samples when already built (then ``interval``, ``segments`` and
            ``hold`` are not used).
    """
    from identification.momentum import integral_rows

    q = _as_samples(q, "q")
    n = q.shape[0]
    t = _check_time(t, n)
    qd = _as_samples(qd, "qd", n)
    w_samples = _row_weights(weights, n).reshape(n, 3)
    groups, n_digs = _groups(soil, soil_groups, n)
    if rows is None:
        rows = integral_rows(machine, t, q, qd, ram_forces, soil=soil, contact=contact, cut_length=cut_length,
                             interval=interval, segments=segments, hold=hold)
    m = rows.start.shape[0]
    Y = rows.Y.reshape(3 * m, -1)
    row_groups = None if groups is None else groups[rows.start]
    w = w_samples[rows.start].reshape(-1)
    return _fit_rows(machine, Y, rows.target.reshape(-1), w, row_groups, n_digs, q=q, t=t, soil=soil, contact=contact,
                     rtol=rtol, reject=reject, what=f"{m} intervals give", engagement_groups=groups,
                     rows=np.stack([rows.start, rows.stop], axis=1))


def _groups(soil, soil_groups, n: int):
    if soil_groups is None:
        return None, None
    if soil is None:
        raise ValueError("soil_groups: one soil per dig needs a soil (soil=None was given)")
    return check_soil_groups(soil_groups, n)


def _outliers(residual_w: np.ndarray, keep: np.ndarray, reject: float) -> np.ndarray:
    """``(M,)`` rows whose weighted residual on some joint exceeds ``reject``
    robust standard deviations (1.4826 times the median absolute residual of
    the kept rows, per joint)."""
    scale = 1.4826 * np.median(np.abs(residual_w[keep]), axis=0)
    scale = np.maximum(scale, 1e-12 * np.max(np.abs(residual_w[keep])))
    return np.any(np.abs(residual_w) > reject * scale, axis=1)


def serial_blocks(rows: np.ndarray, keep: np.ndarray, block: int = None) -> np.ndarray:
    """Block id of each kept interval for the serial covariance: runs of
    intervals that share their ends (``rows[i, 1] == rows[i + 1, 0]``), cut
    into blocks of ``block`` intervals (default :data:`SERIAL_BLOCK`).

    Args:
        rows: ``(M, 2)`` first and last sample of each interval.
        keep: ``(M,)`` bool, the intervals used.

    Returns:
        ``(K,)`` integers ``0..B-1`` for the ``K`` kept intervals, in order.
    """
    block = SERIAL_BLOCK if block is None else int(block)
    kept = np.flatnonzero(keep)
    joined = np.concatenate([[False], (rows[kept[1:], 0] == rows[kept[:-1], 1]) & (np.diff(kept) == 1)])
    run = np.cumsum(~joined)
    pos = np.arange(kept.size) - np.concatenate([[0], np.flatnonzero(np.diff(run)) + 1])[run - 1]
    return np.unique(np.stack([run, pos // block], axis=1), axis=0, return_inverse=True)[1].reshape(-1)


def block_scores_outer(g: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """``S = sum_b G_b G_b^T`` with ``G_b`` the sum of the rows of ``g``
    ``(K, r)`` in block ``b``: the meat of the batch-means sandwich."""
    G = np.zeros((int(blocks.max()) + 1, g.shape[1]))
    np.add.at(G, blocks, g)
    return G.T @ G


def _with_serial_covariance(sol: Solution, Xw: np.ndarray, rw: np.ndarray, rows: np.ndarray, keep: np.ndarray,
                            block: int = SERIAL_BLOCK) -> Solution:
    """``sol`` with the covariance of the integral form's equations.

    Two consecutive intervals share an end: the same rate noise enters the
    momentum of both, with opposite signs, so their residuals are correlated
    and a sum of consecutive equations telescopes it away. Treating the
    equations as independent overstates the errors (about twice on the
    shipped example). The sandwich estimator over blocks of ``block``
    consecutive intervals (batch means: the blocks' scores are nearly
    independent, and their sum is positive semi-definite) gives
    ``cov = A^+ S A^+ * M / dof`` with ``A^+ = cov_iid / sigma^2``,
    ``S = sum_b G_b G_b^T`` and ``G_b = sum_(i in b) X_i^T r_i`` (weighted).
    """
    m = keep.shape[0]
    kept = np.flatnonzero(keep)
    g = np.einsum("mjr,mj->mr", Xw.reshape(m, 3, -1)[kept], rw.reshape(m, 3)[kept])
    S = block_scores_outer(g, serial_blocks(rows, keep, block))
    bread = sol.covariance / sol.residual_variance if sol.residual_variance > 0 else np.zeros_like(sol.covariance)
    cov = bread @ S @ bread * (3 * kept.size / max(sol.dof, 1))
    lost = ~np.isfinite(sol.std_error)
    std = np.where(lost, np.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    corr[lost, :] = np.nan
    corr[:, lost] = np.nan
    return sol._replace(std_error=std, covariance=cov, correlation=corr)


def _fit_rows(machine, Y, tau, w, groups, n_digs, *, q, t, soil, contact, rtol, reject, what,
              engagement_groups=None, rows=None) -> LSResult:
    """The weighted least-squares fit of rows ``Y beta = tau`` (3 rows per
    sample or interval), with the base-parameter analysis and the statements."""
    n = q.shape[0]
    m = Y.shape[0] // 3
    names, order = PARAMETER_NAMES, PREFERRED_ORDER
    if n_digs is not None:
        Y = split_soil_columns(Y, groups, n_digs)
        names, order = grouped_parameter_names(n_digs), grouped_preferred_order(n_digs)
    if Y.dtype != np.float64:
        warnings.warn("fit_least_squares: the regressor is not float64 (enable jax_enable_x64); accuracy is limited to float32", stacklevel=3)
    if reject is not None and not (np.isfinite(reject) and reject > 0):
        raise ValueError(f"reject: must be a positive number of standard deviations or None, got {reject}")
    mags = _magnitudes(machine, soil, groups if engagement_groups is None else engagement_groups, n_digs)
    keep = np.ones(m, bool)
    for _ in range(_MAX_REJECT_ROUNDS):
        rows_kept = np.repeat(keep, 3)
        if int(rows_kept.sum()) <= Y.shape[1]:
            raise TooFewEquations(f"fit_least_squares: {what} {int(rows_kept.sum())} torque equations for {Y.shape[1]} parameters: need more samples")
        # One QR of the weighted system [Y, tau]: the analysis and the solve need
        # only its (P + 1, P + 1) R factor (same norms, spans and residual norm).
        packed = np.linalg.qr(np.concatenate([w[rows_kept, None] * Y[rows_kept], (w * tau)[rows_kept, None]], axis=1), mode="r")
        Yw, tw = packed[:, :-1], packed[:, -1]
        base = find_base_parameters(Yw, magnitudes=mags, names=names, order=order, rtol=rtol)
        if base.count == 0:
            raise ValueError("fit_least_squares: the data determine no parameter (every regressor column is zero)")
        sol = solve_least_squares(base.base_columns(Yw), tw, rtol=rtol, rows=int(rows_kept.sum()))
        residual = (tau - Y[:, list(base.independent)] @ sol.beta).reshape(m, 3)
        if reject is None:
            break
        new_keep = ~_outliers((w * residual.reshape(-1)).reshape(m, 3), keep, reject)
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep

    if rows is not None:  # the integral form: neighbouring intervals share an end, and its rate noise
        sol = _with_serial_covariance(sol, w[:, None] * Y[:, list(base.independent)], w * residual.reshape(-1), rows, keep)
    max_e = _max_engagement(machine, contact, q, engagement_groups if engagement_groups is not None else groups, n_digs) if soil is not None else None
    statements = _statements(base, soil is not None, max_e, n_digs)
    for d, sv in zip(sol.null_directions, sol.null_singular_values):
        parts = [f"{d[i]:+.3g} [{base.names[i]}]" for i in np.argsort(-np.abs(d)) if abs(d[i]) > 1e-3]
        statements.append(f"these data do not determine the combination {' '.join(parts)} (scaled singular value {sv:.3g})")
    if not keep.all():
        statements.append(f"{int((~keep).sum())} of {m} equations left out as outliers (weighted residual over {reject:g} robust standard deviations)")
    soil_out = {}
    for i, c in enumerate(base.independent):
        if c >= N_MACHINE:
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
        residual_rms=np.sqrt(np.mean(residual[keep] ** 2, axis=0)),
        singular_values=sol.singular_values,
        condition_number=sol.condition_number,
        undetermined=tuple(statements),
        undetermined_directions=sol.null_directions,
        soil=soil_out,
        n_samples=n,
        duration=float(t[-1] - t[0]),
        n_digs=n_digs,
        rows=rows,
        kept=keep,
    )


def predict_torques(
    result: LSResult, machine: Machine, q, qd, qdd, *, soil=None, contact=None, cut_length=None, soil_groups=None
) -> np.ndarray:
    """Joint torques ``(N, 3)`` (N m) the fitted base parameters predict for a
    motion (e.g. a held-out dig): ``Y_b beta``. Undetermined base parameters
    make the prediction NaN only where their columns are non-zero.

    For a fit with one soil per dig (``result.n_digs`` set), ``soil_groups``
    ``(N,)`` says which fitted dig's soil each sample is in (values below
    ``n_digs``; not every dig needs to appear); a soil that was not fitted is
    what :func:`identification.holdout.prediction_error` handles."""
    Y = stacked_regressor(machine, q, qd, qdd, soil=soil, contact=contact, cut_length=cut_length)
    if result.n_digs is not None and soil is not None:
        if soil_groups is None:
            raise ValueError(f"soil_groups: the fit has one soil per dig ({result.n_digs} digs): say which dig each sample is in")
        groups, _ = check_soil_groups(soil_groups, Y.shape[0] // 3, n_digs=result.n_digs)
        Y = split_soil_columns(Y, groups, result.n_digs)
    elif result.n_digs is not None:
        Y = np.concatenate([Y[:, :N_MACHINE], np.zeros((Y.shape[0], N_SOIL * result.n_digs), Y.dtype)], axis=1)
    elif soil_groups is not None:
        raise ValueError("soil_groups: the fit had one soil for all samples (no soil_groups); leave it out")
    Wb = result.base.base_columns(Y)
    est = np.where(np.isnan(result.estimate), 0.0, result.estimate)
    pred = Wb @ est
    unknown = np.isnan(result.estimate)
    if unknown.any():
        touched = np.any(Wb[:, unknown] != 0.0, axis=1)
        pred = np.where(touched, np.nan, pred)
    return pred.reshape(-1, 3)


__all__ = [
    "N_MACHINE",
    "LSResult",
    "Solution",
    "check_soil_groups",
    "fit_least_squares",
    "grouped_parameter_names",
    "grouped_parameter_units",
    "grouped_parameter_vector",
    "grouped_preferred_order",
    "joint_torques",
    "predict_torques",
    "solve_least_squares",
    "split_soil_columns",
]
