"""What a Monte-Carlo run says: statistics, failure counts, sensitivities, figures.

Input is the results table of a run, ``{column: (n,) array}``: ``sample``,
``soil_class``, ``model``, optionally ``actuator`` (``force`` / ``hydraulic``;
a table without it is the force model's), the sampled parameters (``montecarlo.spec``), the
outputs of each dig (:data:`OUTPUTS`), the failure times ``divergence_time`` and
``stall_time``, the ``stall_joint`` and the flags ``diverged`` (numerics: the
state turned non-finite), ``stalled`` (physics: the machine could not do the
dig), ``unreachable``, ``saturated`` and ``failed`` (``diverged or stalled or
unreachable``: the dig was not done).

* :func:`summarize` gives the content of ``summary.json``: failure counts (in
  total, by soil class, by model; stalls apart from divergences, with their
  times and joints), per output the count, mean, standard deviation, min,
  5/50/95th percentiles and max over the samples that did not fail (in total,
  by class, by model and, with an ``actuator`` column, by actuator), the ram
  peaks against their force limits, and Spearman
  rank correlations of every sampled parameter with the key outputs. Failed
  samples are counted but excluded from every output statistic (a diverged
  dig's errors and forces say nothing about the machine; a stalled one's
  describe a dig that was not done). Every non-finite number becomes ``None``
  (JSON ``null``), so ``json.dumps(summary, allow_nan=False)`` always works.
* :func:`plot_summary` writes the figures (PNG, Agg canvas, atomic writes).

The layout of ``summary.json`` and the figures are described in
``docs/montecarlo-spec.md``.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as _stats

from exdyn_jax.plotting import DPI, save_figure
from exdyn_jax.plotting import new_figure as _new_figure
from exdyn_jax.names import RAMS
from exdyn_jax.soil import SOIL_MODELS
from exdyn_jax.soil_classes import SOIL_CLASSES
from montecarlo.engine import DRIVE_OUTPUTS  # the hydraulic drive's columns (a run with actuator = "hydraulic")
from montecarlo.spec import ACTUATORS

__all__ = [
    "ACTUATORS",
    "FAILURE_TIMES",
    "DRIVE_OUTPUTS",
    "FLAGS",
    "KEY_OUTPUTS",
    "OUTPUTS",
    "RAMS",
    "STALL_JOINTS",
    "UNITS",
    "actuator_table",
    "class_table",
    "jsonable",
    "plot_summary",
    "rank_correlations",
    "summarize",
]

#: numeric outputs of a dig (SI) that get statistics
OUTPUTS = (
    "mse", "rms", "max_edge_error_x", "max_edge_error_z",
    *(f"peak_force_{r}" for r in RAMS),
    *(f"peak_ratio_{r}" for r in RAMS),
    *(f"saturation_time_{r}" for r in RAMS),
    "fill", "dig_time", "energy",
)
#: boolean columns; ``failed`` is the one that excludes a sample
FLAGS = ("failed", "diverged", "stalled", "unreachable", "saturated")
#: the failures' times, s (``inf`` where none)
FAILURE_TIMES = ("divergence_time", "stall_time")
#: the joints, by their index in the ``stall_joint`` column (-1: none)
STALL_JOINTS = RAMS
#: outputs whose rank correlation with each sampled parameter is reported;
#: ``failed`` (0/1, over every sample) says which parameters drive the failures
KEY_OUTPUTS = (
    "mse", "max_edge_error_x", "max_edge_error_z",
    *(f"peak_ratio_{r}" for r in RAMS),
    "fill", "energy", "failed",
)
#: SI unit of every output column
UNITS = {
    "mse": "rad^2", "rms": "rad", "max_edge_error_x": "m", "max_edge_error_z": "m",
    **{f"peak_force_{r}": "N" for r in RAMS},
    **{f"peak_ratio_{r}": "1" for r in RAMS},
    **{f"saturation_time_{r}": "s" for r in RAMS},
    "fill": "1", "dig_time": "s", "energy": "J", "divergence_time": "s", "stall_time": "s", "stall_joint": "1",
    **{f"peak_pressure_{r}": "Pa" for r in RAMS},
    **{f"relief_time_{r}": "s" for r in RAMS},
    **{f"spool_saturation_time_{r}": "s" for r in RAMS},
    "min_pressure": "Pa", "pump_energy": "J", "pump_limit_time": "s",
}
# a peak within 0.1 % of the limit counts as reaching it: the controller clips at
# the limit, and the ratio of the clipped force to the limit is 1 up to rounding
_AT_LIMIT = 1.0 - 1e-3
_IDENTITY = ("sample", "soil_class", "model")


# ----------------------------------------------------------------------------- table checks


def _as_bool(col: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(col)
    if a.dtype == bool:
        return a
    if a.dtype.kind in "iuf":
        if not np.all(np.isin(a, (0, 1))):
            raise ValueError(f"table column {name!r}: a flag must be 0/1 or bool")
        return a.astype(bool)
    if a.dtype.kind in "US":  # e.g. read back from CSV
        low = np.char.lower(a.astype(str))
        ok = np.isin(low, ("true", "false", "1", "0"))
        if not np.all(ok):
            raise ValueError(f"table column {name!r}: cannot read {a[~ok][0]!r} as a flag")
        return np.isin(low, ("true", "1"))
    raise ValueError(f"table column {name!r}: a flag must be bool, got dtype {a.dtype}")


def _checked(table: Mapping[str, Any], sampled: Sequence[str]) -> tuple[dict[str, np.ndarray], int]:
    """The table with every used column as a 1-D array of one length."""
    if not isinstance(table, Mapping):
        raise ValueError(f"table: must be a mapping of column name to array, got {type(table).__name__}")
    sampled = list(sampled)
    dup = {s for s in sampled if sampled.count(s) > 1}
    if dup:
        raise ValueError(f"sampled: {min(dup)!r} is named twice")
    clash = [s for s in sampled if s in (*_IDENTITY, *OUTPUTS, *FLAGS, *FAILURE_TIMES, "stall_joint")]
    if clash:
        raise ValueError(f"sampled: {clash[0]!r} is a result column, not a sampled parameter")
    need = (*_IDENTITY, *sampled, *OUTPUTS, *FAILURE_TIMES, "stall_joint", *FLAGS)
    missing = [c for c in need if c not in table]
    if missing:
        raise ValueError(f"table: missing column(s) {', '.join(map(repr, missing))}")
    cols: dict[str, np.ndarray] = {}
    n = None
    for c in need:
        a = np.asarray(table[c])
        if a.ndim != 1:
            raise ValueError(f"table column {c!r}: must be 1-D, got shape {a.shape}")
        if n is None:
            n = len(a)
        elif len(a) != n:
            raise ValueError(f"table column {c!r}: has {len(a)} rows, {need[0]!r} has {n}")
        if c in ("soil_class", "model"):
            a = a.astype(str)
        elif c in FLAGS:
            a = _as_bool(a, c)
        elif c == "stall_joint":
            if a.dtype.kind not in "iuf" or not np.all(np.isin(a, np.arange(-1, len(STALL_JOINTS)))):
                raise ValueError(f"table column 'stall_joint': must hold joint indices -1 (none), 0 .. {len(STALL_JOINTS) - 1}")
            a = a.astype(np.int64)
        elif c != "sample":
            if a.dtype.kind not in "iuf":
                raise ValueError(f"table column {c!r}: must be numeric, got dtype {a.dtype}")
            a = a.astype(np.float64)
        cols[c] = a
    if "actuator" in table:  # optional: a table without it is the force model's
        a = np.asarray(table["actuator"])
        if a.ndim != 1 or len(a) != n:
            raise ValueError(f"table column 'actuator': must be 1-D with {n} rows, got shape {a.shape}")
        a = a.astype(str)
        unknown = sorted(set(a.tolist()) - set(ACTUATORS))
        if unknown:
            raise ValueError(f"table column 'actuator': unknown actuator {unknown[0]!r}; known: {', '.join(ACTUATORS)}")
        cols["actuator"] = a
    bad = np.flatnonzero((cols["diverged"] | cols["stalled"] | cols["unreachable"]) & ~cols["failed"])
    if bad.size:
        raise ValueError(f"table column 'failed': sample {cols['sample'][bad[0]]} is diverged, stalled or unreachable "
                         f"but not failed")
    bad = np.flatnonzero(cols["stalled"] != (cols["stall_joint"] >= 0))
    if bad.size:
        raise ValueError(f"table column 'stall_joint': sample {cols['sample'][bad[0]]} has a stall joint that its "
                         f"'stalled' flag does not match")
    return cols, int(n)


def _groups(values: np.ndarray, order: Sequence[str] = ()) -> list[str]:
    """Distinct labels: those of ``order`` first (in that order), then the rest sorted."""
    present = set(values.tolist())
    return [g for g in order if g in present] + sorted(present - set(order))


# ----------------------------------------------------------------------------- statistics


def jsonable(obj):
    """``obj`` with numpy scalars and arrays turned into Python numbers and lists,
    and every non-finite float (NaN, +-inf) into ``None``: what ``json.dumps(...,
    allow_nan=False)`` accepts."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [jsonable(v) for v in obj.tolist()]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, np.str_):
        return str(obj)
    return obj


def _stats_of(x: np.ndarray) -> dict[str, Any]:
    """count, mean, std (ddof = 1), min, p5, p50, p95, max of the finite values
    of ``x`` (percentiles: numpy's linear interpolation), and how many were not
    finite. Empty: every statistic ``None``; one value: ``std`` ``None``."""
    finite = np.isfinite(x)
    v = x[finite]
    out: dict[str, Any] = {"count": int(v.size), "non_finite": int(x.size - v.size)}
    if v.size == 0:
        return out | dict.fromkeys(("mean", "std", "min", "p5", "p50", "p95", "max"))
    p5, p50, p95 = np.percentile(v, [5.0, 50.0, 95.0])
    return out | {
        "mean": float(np.mean(v)),
        "std": float(np.std(v, ddof=1)) if v.size > 1 else None,
        "min": float(np.min(v)),
        "p5": float(p5),
        "p50": float(p50),
        "p95": float(p95),
        "max": float(np.max(v)),
    }


def _flag_counts(cols: Mapping[str, np.ndarray], rows: np.ndarray) -> dict[str, int]:
    return {"n": int(rows.sum()), **{f: int(np.sum(cols[f] & rows)) for f in FLAGS}}


def rank_correlations(table: Mapping[str, Any], *, sampled: Sequence[str], outputs: Sequence[str] = KEY_OUTPUTS) -> dict[str, Any]:
    """Spearman rank correlation of every sampled parameter with every output.

    Outputs are taken over the samples that did not fail, ``failed`` (as 0/1)
    over all samples; each pair uses the rows where both are finite. A pair with
    fewer than 3 rows or a constant column has no correlation (``None``), not a
    NaN and no warning.

    Returns:
        ``{"method": "spearman", "parameters": [...], "outputs": [...],
        "rho": {parameter: {output: r | None}}, "p_value": {...same...},
        "count": {output: rows used (the most over the parameters)},
        "ranking": {output: [parameters by |rho|, largest first, None last]}}``.
    """
    cols, _ = _checked(table, sampled)
    ok = ~cols["failed"]
    rho: dict[str, dict[str, float | None]] = {p: {} for p in sampled}
    pval: dict[str, dict[str, float | None]] = {p: {} for p in sampled}
    count: dict[str, int] = {}
    for o in outputs:
        if o == "failed":
            y, rows = cols["failed"].astype(np.float64), np.ones_like(ok)
        else:
            y, rows = cols[o], ok
        count[o] = 0
        for p in sampled:
            x = cols[p]
            use = rows & np.isfinite(x) & np.isfinite(y)
            count[o] = max(count[o], int(use.sum()))
            xs, ys = x[use], y[use]
            if xs.size < 3 or np.ptp(xs) == 0 or np.ptp(ys) == 0:
                rho[p][o] = pval[p][o] = None
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # constant inputs are handled above
                res = _stats.spearmanr(xs, ys)
            r, pv = float(res.statistic), float(res.pvalue)
            rho[p][o] = r if math.isfinite(r) else None
            pval[p][o] = pv if math.isfinite(pv) else None
    ranking = {
        o: sorted(sampled, key=lambda p, o=o: (rho[p][o] is None, -abs(rho[p][o] or 0.0)))
        for o in outputs
    }
    return {"method": "spearman", "parameters": list(sampled), "outputs": list(outputs),
            "rho": rho, "p_value": pval, "count": count, "ranking": ranking}


def _check_limits(limits) -> dict[str, tuple[float, float]]:
    if limits is None:
        return {}
    if not isinstance(limits, Mapping):
        raise ValueError(f"limits: must map ram name to (push, pull) force limits in N, got {type(limits).__name__}")
    out = {}
    for r, v in limits.items():
        if r not in RAMS:
            raise ValueError(f"limits[{r!r}]: unknown ram; known: {', '.join(RAMS)}")
        try:
            push, pull = (float(x) for x in v)
        except (TypeError, ValueError):
            raise ValueError(f"limits[{r!r}]: must be two numbers (push, pull) in N, got {v!r}") from None
        if not (math.isfinite(push) and math.isfinite(pull) and push > 0 and pull > 0):
            raise ValueError(f"limits[{r!r}]: the force limits must be positive finite numbers (N), got {(push, pull)}")
        out[r] = (push, pull)
    return out


def _group_table(table: Mapping[str, Any], column: str, order: Sequence[str]) -> dict[str, np.ndarray]:
    """One row per label of ``column`` (``order`` first, then ``all``): count,
    MSE median and 90th percentile over the digs that did not fail, flag counts."""
    labels = np.asarray(table[column]).astype(str)
    mse = np.asarray(table["mse"], dtype=float)
    flags = {f: _as_bool(np.asarray(table[f]), f) for f in FLAGS}
    rows = [(c, labels == c) for c in _groups(labels, tuple(order))]
    rows.append(("all", np.ones(labels.shape, bool)))
    out: dict[str, list] = {column: [], "count": [], "mse_p50": [], "mse_p90": [], **{f: [] for f in FLAGS}}
    for name, sel in rows:
        good = mse[sel & ~flags["failed"] & np.isfinite(mse)]
        p50, p90 = np.percentile(good, [50.0, 90.0]) if good.size else (np.nan, np.nan)
        out[column].append(name)
        out["count"].append(int(sel.sum()))
        out["mse_p50"].append(float(p50))
        out["mse_p90"].append(float(p90))
        for f in FLAGS:
            out[f].append(int(flags[f][sel].sum()))
    return {k: np.asarray(v, dtype=str if k == column else (float if k.startswith("mse") else np.int64))
            for k, v in out.items()}


def class_table(table: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The end-of-run table, one row per soil class (in :data:`SOIL_CLASSES`
    order, then ``all``): ``soil_class``, ``count``, ``mse_p50`` and ``mse_p90``
    (rad^2, over the samples that did not fail; NaN if none) and the count of
    each flag of :data:`FLAGS`. A table like any other (``montecarlo.storage``)."""
    return _group_table(table, "soil_class", tuple(SOIL_CLASSES))


def actuator_table(table: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """:func:`class_table` by actuator: one row per actuator of the table's
    ``actuator`` column (in :data:`ACTUATORS` order), then ``all``."""
    if "actuator" not in table:
        raise ValueError("table: no 'actuator' column")
    return _group_table(table, "actuator", ACTUATORS)


def summarize(table: Mapping[str, Any], *, sampled: Sequence[str], limits: Mapping[str, tuple[float, float]] | None = None,
              limits_by_actuator: Mapping[str, Mapping[str, tuple[float, float]]] | None = None) -> dict:
    """Statistics of a Monte-Carlo results table, JSON-ready.

    Args:
        table: ``{column: (n,)}`` with ``sample``, ``soil_class``, ``model``,
            the ``sampled`` columns, :data:`OUTPUTS`, :data:`FAILURE_TIMES`,
            ``stall_joint`` and :data:`FLAGS` (SI; see :data:`UNITS`).
        sampled: the sampled parameter columns (e.g. ``spec.sampled_names()``).
        limits: optional ``{ram: (push, pull)}`` force limits, N (positive
            magnitudes), reported next to the ram peaks.
        limits_by_actuator: optional ``{actuator: {ram: (push, pull)}}``, the
            limits of each actuator, reported in each ram's ``by_actuator``
            (with an ``actuator`` column).

    Returns:
        ``{"n", "n_ok", "failures", "outputs", "parameters", "rams",
        "sensitivity"}`` (layout in ``docs/montecarlo-spec.md``); every
        non-finite number is ``None``.

    Raises:
        ValueError: naming the missing or malformed column or limit.
    """
    cols, n = _checked(table, sampled)
    lim = _check_limits(limits)
    if limits_by_actuator is not None and not isinstance(limits_by_actuator, Mapping):
        raise ValueError(f"limits_by_actuator: must map actuator to {{ram: (push, pull)}}, got {type(limits_by_actuator).__name__}")
    lim_by = {a: _check_limits(v) for a, v in (limits_by_actuator or {}).items()}
    unknown = sorted(set(lim_by) - set(ACTUATORS))
    if unknown:
        raise ValueError(f"limits_by_actuator[{unknown[0]!r}]: unknown actuator; known: {', '.join(ACTUATORS)}")
    ok = ~cols["failed"]
    classes = _groups(cols["soil_class"], tuple(SOIL_CLASSES))
    models = _groups(cols["model"], SOIL_MODELS)
    by = {"by_class": [(c, cols["soil_class"] == c) for c in classes],
          "by_model": [(m, cols["model"] == m) for m in models]}
    actuators = _groups(cols["actuator"], ACTUATORS) if "actuator" in cols else []
    if actuators:
        by["by_actuator"] = [(a, cols["actuator"] == a) for a in actuators]

    failures: dict[str, Any] = {f: int(cols[f].sum()) for f in FLAGS}
    for key, groups in by.items():
        failures[key] = {g: _flag_counts(cols, rows) for g, rows in groups}
    failures["divergence_time"] = _stats_of(cols["divergence_time"][cols["diverged"]])
    failures["stall_time"] = _stats_of(cols["stall_time"][cols["stalled"]])
    failures["stall_joint"] = {j: int(np.sum(cols["stall_joint"] == i)) for i, j in enumerate(STALL_JOINTS)}

    outputs: dict[str, Any] = {}
    for o in OUTPUTS:
        y = cols[o]
        entry: dict[str, Any] = {"unit": UNITS[o], "all": _stats_of(y[ok])}
        for key, groups in by.items():
            entry[key] = {g: _stats_of(y[ok & rows]) for g, rows in groups}
        outputs[o] = entry

    parameters = {p: _stats_of(cols[p]) for p in sampled}  # as drawn: every sample

    def ram_entry(r: str, rows: np.ndarray, limit: Mapping[str, tuple[float, float]]) -> dict[str, Any]:
        ratio = cols[f"peak_ratio_{r}"][ok & rows]
        at = int(np.sum(ratio >= _AT_LIMIT))
        return {
            "limit_push": limit[r][0] if r in limit else None,
            "limit_pull": limit[r][1] if r in limit else None,
            "at_limit": at,
            "fraction_at_limit": at / ratio.size if ratio.size else None,
            "peak_ratio_p95": _stats_of(ratio)["p95"],
        }

    rams: dict[str, Any] = {}
    everyone = np.ones(n, bool)
    for r in RAMS:
        rams[r] = ram_entry(r, everyone, lim)
        if actuators:  # each actuator against its own limits (the ratios are to them already)
            rams[r]["by_actuator"] = {a: ram_entry(r, rows, lim_by.get(a, lim if len(actuators) == 1 else {}))
                                      for a, rows in by["by_actuator"]}

    drive = _drive_summary(table, cols) if "pump_energy" in table else None
    summary = {
        "n": n,
        "n_ok": int(ok.sum()),
        **({"drive": drive} if drive is not None else {}),
        "classes": classes,
        "models": models,
        **({"actuators": actuators} if actuators else {}),
        "failures": failures,
        "outputs": outputs,
        "parameters": parameters,
        "rams": rams,
        "sensitivity": rank_correlations(cols, sampled=sampled),
    }
    return jsonable(summary)


def _drive_rows(cols: Mapping[str, np.ndarray]) -> np.ndarray:
    """The rows of digs on the drive (every row of a table without an ``actuator`` column)."""
    n = len(cols["failed"])
    return cols["actuator"] == "hydraulic" if "actuator" in cols else np.ones(n, bool)


def _drive_columns(table: Mapping[str, Any], n: int) -> dict[str, np.ndarray]:
    out = {}
    for c in DRIVE_OUTPUTS:
        if c not in table:
            raise ValueError(f"table: a run on the hydraulic drive needs column {c!r}")
        a = np.asarray(table[c])
        if a.ndim != 1 or len(a) != n or a.dtype.kind not in "iuf":
            raise ValueError(f"table column {c!r}: must be a numeric column of {n} rows")
        out[c] = a.astype(np.float64)
    return out


def _drive_summary(table: Mapping[str, Any], cols: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The drive's statistics over every dig on the drive that ran its course
    (stalled ones included: a stall against a relief is what the drive does;
    unreachable and diverged ones excluded; the force model's rows of a mixture
    have no drive)."""
    rows = _drive_rows(cols) & ~(cols["unreachable"] | cols["diverged"])
    d = _drive_columns(table, len(rows))
    rams = {}
    for r in RAMS:
        relief = d[f"relief_time_{r}"][rows]
        rams[r] = {
            "peak_pressure": _stats_of(d[f"peak_pressure_{r}"][rows]),
            "relief_time": _stats_of(relief),
            "relief_opened": int(np.sum(relief > 0)),
            "spool_saturation_time": _stats_of(d[f"spool_saturation_time_{r}"][rows]),
            "stalled": int(np.sum(cols["stalled"] & rows & (cols["stall_joint"] == RAMS.index(r)))),
        }
    low = d["min_pressure"][rows]
    return {
        "n": int(rows.sum()),
        "rams": rams,
        "min_pressure": _stats_of(low),
        "below_zero": int(np.sum(low < 0)),
        "pump_energy": _stats_of(d["pump_energy"][rows]),
        "pump_limit_time": _stats_of(d["pump_limit_time"][rows]),
        "stall_time": _stats_of(cols["stall_time"][rows & cols["stalled"]]),
    }


# ----------------------------------------------------------------------------- figures

# display scale and label of each output (figures only; summary.json stays SI)
_DISPLAY = {
    "mse": (1e6, r"tracking MSE, $10^{-6}$ rad$^2$"),
    "rms": (1e3, "tracking RMS error, mrad"),
    "max_edge_error_x": (1e3, "largest edge error x, mm"),
    "max_edge_error_z": (1e3, "largest edge error z, mm"),
    "fill": (100.0, "bucket fill, %"),
    "energy": (1e-3, "hydraulic work delivered, kJ"),
    "dig_time": (1.0, "time in the soil, s"),
    **{f"peak_ratio_{r}": (1.0, f"peak {r} force / limit") for r in RAMS},
    **{f"peak_force_{r}": (1e-3, f"peak {r} ram force, kN") for r in RAMS},
}
_SHORT = {
    "mse": "MSE", "max_edge_error_x": "edge err x", "max_edge_error_z": "edge err z",
    **{f"peak_ratio_{r}": f"{r} F/limit" for r in RAMS},
    "fill": "fill", "energy": "energy", "failed": "failed",
}
_HIST_OUTPUTS = ("rms", "max_edge_error_x", "max_edge_error_z", "fill", "energy", "dig_time")


def _colors(groups: Sequence[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {g: cmap(k % 10) for k, g in enumerate(groups)}


def _bins(v: np.ndarray, count: int = 30) -> np.ndarray:
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
    if hi <= lo:  # all equal: one narrow bin around the value
        pad = abs(lo) * 0.05 or 0.5
        lo, hi = lo - pad, hi + pad
    return np.linspace(lo, hi, count + 1)


def _no_data(ax, text="no successful digs") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


def _hist_by_group(cols, ok, group_col: str, groups, names, title: str, path: Path, dpi: int) -> Path:
    colors = _colors(groups)
    ncol = 3
    nrow = -(-len(names) // ncol)
    fig = _new_figure((4.0 * ncol, 3.0 * nrow + 0.6))
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    for ax, name in zip(axes, names):
        scale, label = _DISPLAY[name]
        y = cols[name] * scale
        good = ok & np.isfinite(y)
        bins = _bins(y[good])
        for g in groups:
            v = y[good & (cols[group_col] == g)]
            if v.size:
                ax.hist(v, bins=bins, histtype="step", lw=1.4, color=colors[g], label=f"{g} ({v.size})")
                ax.hist(v, bins=bins, histtype="stepfilled", alpha=0.12, color=colors[g])
        if not good.any():
            _no_data(ax)
        ax.set_xlabel(label)
        ax.set_ylabel("digs")
        ax.grid(alpha=0.3)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8, title=group_col.replace("_", " "))
    fig.suptitle(title)
    return save_figure(fig, path, dpi)


def _ram_figure(cols, ok, classes, sampled, sens, path: Path, dpi: int) -> Path:
    colors = _colors(classes)
    fig = _new_figure((13.0, 7.0))
    axes = fig.subplots(2, len(RAMS), squeeze=False)
    for j, r in enumerate(RAMS):
        y = cols[f"peak_ratio_{r}"]
        good = ok & np.isfinite(y)
        ax = axes[0, j]
        top = max(1.05, float(y[good].max()) * 1.02) if good.any() else 1.2
        bins = np.linspace(0.0, top, 31)
        data = [y[good & (cols["soil_class"] == c)] for c in classes]
        if good.any():
            ax.hist(data, bins=bins, stacked=True, color=[colors[c] for c in classes], label=classes)
            at = np.mean(y[good] >= _AT_LIMIT)
            ax.text(0.03, 0.95, f"{at:.1%} of digs reach the limit", transform=ax.transAxes, va="top", fontsize=8,
                    bbox={"boxstyle": "round", "fc": "white", "ec": "0.8"})
        else:
            _no_data(ax)
        ax.axvline(1.0, color="k", ls="--", lw=1.2, label="force limit")
        ax.set_title(f"{r} ram")
        ax.set_xlabel(f"peak {r} force / limit in its direction")
        ax.set_ylabel("digs (stacked by soil class)")
        ax.grid(alpha=0.3)
        # below: the peak against the parameter it is most rank-correlated with
        ax = axes[1, j]
        key = f"peak_ratio_{r}"
        ranked = [p for p in sens["ranking"].get(key, []) if sens["rho"][p][key] is not None]
        if ranked and good.any():
            p = ranked[0]
            x = cols[p]
            for c in classes:
                m = good & (cols["soil_class"] == c)
                ax.scatter(x[m], y[m], s=6, alpha=0.6, color=colors[c], lw=0)
            ax.set_xlabel(f"{p} (most rank-correlated, rho = {sens['rho'][p][key]:+.2f})")
        else:
            _no_data(ax, "no rank correlation available")
            ax.set_xlabel("sampled parameter")
        ax.axhline(1.0, color="k", ls="--", lw=1.2)
        ax.set_ylabel(f"peak {r} force / limit")
        ax.grid(alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8, title="soil class")
    fig.suptitle(f"Peak ram forces against their limits ({int(ok.sum())} successful digs)")
    return save_figure(fig, path, dpi)


def _sensitivity_figure(sens, path: Path, dpi: int) -> Path:
    params, outs = sens["parameters"], sens["outputs"]
    m = np.array([[np.nan if sens["rho"][p][o] is None else sens["rho"][p][o] for o in outs] for p in params], float).reshape(len(params), len(outs))
    fig = _new_figure((1.1 * len(outs) + 3.0, 0.45 * max(len(params), 1) + 2.0))
    ax = fig.subplots()
    from matplotlib import colormaps

    cmap = colormaps["RdBu_r"].with_extremes(bad="0.85")
    im = ax.imshow(np.ma.masked_invalid(m), cmap=cmap, vmin=-1.0, vmax=1.0, aspect="auto")
    for i in range(len(params)):
        for k in range(len(outs)):
            v = m[i, k]
            ax.text(k, i, "n/a" if np.isnan(v) else f"{v:+.2f}", ha="center", va="center", fontsize=7,
                    color="0.35" if np.isnan(v) else ("white" if abs(v) > 0.6 else "black"))
    ax.set_xticks(range(len(outs)), [_SHORT.get(o, o) for o in outs], rotation=35, ha="right")
    ax.set_yticks(range(len(params)), params)
    ax.set_xlabel("output (failed: over all digs; others: successful digs)")
    ax.set_ylabel("sampled parameter")
    fig.colorbar(im, ax=ax, label="Spearman rank correlation")
    ax.set_title("Sensitivity: rank correlation of each sampled parameter with each output")
    return save_figure(fig, path, dpi)


def _flags_figure(cols, column: str, classes, path: Path, dpi: int) -> Path:
    """Per label of ``column`` (soil class or actuator) the share of digs flagged."""
    what = column.replace("_", " ")
    fig = _new_figure((max(6.0, 0.9 * len(classes) + 3.0), 3.8))
    ax = fig.subplots()
    flags = ("stalled", "diverged", "unreachable", "saturated")
    width = 0.8 / len(flags)
    x = np.arange(len(classes))
    top = 0.0
    for k, f in enumerate(flags):
        frac = [np.mean(cols[f][cols[column] == c]) * 100.0 for c in classes]
        top = max(top, *frac) if frac else top
        bars = ax.bar(x + (k - (len(flags) - 1) / 2) * width, frac, width, label=f)
        for b, c in zip(bars, classes):
            cnt = int(np.sum(cols[f][cols[column] == c]))
            if cnt:
                ax.annotate(str(cnt), (b.get_x() + b.get_width() / 2, b.get_height()), ha="center", va="bottom", fontsize=7)
    counts = [int(np.sum(cols[column] == c)) for c in classes]
    ax.set_xticks(x, [f"{c}\n(n = {k})" for c, k in zip(classes, counts)], fontsize=8)
    ax.set_ylabel(f"digs flagged, % of the {what}")
    ax.set_ylim(0, min(105.0, max(5.0, 1.2 * top)))  # small rates stay readable
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Failure and saturation flags by {what} ({int(cols['failed'].sum())} of {len(cols['failed'])} digs failed)")
    return save_figure(fig, path, dpi)


def plot_summary(table: Mapping[str, Any], out_dir: str | os.PathLike, *, sampled: Sequence[str], dpi: int = DPI) -> list[Path]:
    """Write the figures of a run into ``out_dir`` and return their paths.

    * ``outputs_by_class.png`` / ``outputs_by_model.png``: histograms of the RMS
      tracking error, the largest edge errors, the fill, the energy and the dig
      time, one outline per soil class / model form (successful digs).
    * ``ram_peaks.png``: per ram, the peak force over its limit (stacked by soil
      class, the limit at 1) and, below, against the sampled parameter it is
      most rank-correlated with.
    * ``sensitivity.png``: heat map of the Spearman correlations (sampled
      parameters x key outputs), annotated; grey ``n/a`` where undefined.
    * ``flags_by_class.png``: stalled / diverged / unreachable / saturated, % per class.
    * ``outputs_by_actuator.png``, ``flags_by_actuator.png`` (a table of more
      than one actuator): the histograms and the flags per actuator.
    * ``drive.png`` (a run on the hydraulic drive): per ram the peak chamber
      pressure and the time at its relief, the pump's energy and the stall
      times, stacked by soil class.

    Each PNG is written atomically (temporary file in ``out_dir``, ``os.replace``).
    """
    cols, _ = _checked(table, sampled)
    out_dir = Path(out_dir)
    ok = ~cols["failed"]
    classes = _groups(cols["soil_class"], tuple(SOIL_CLASSES))
    models = _groups(cols["model"], SOIL_MODELS)
    sens = rank_correlations(cols, sampled=sampled)
    n, n_ok = len(ok), int(ok.sum())
    actuators = _groups(cols["actuator"], ACTUATORS) if "actuator" in cols else []

    def by_actuator(actuators):
        return [
            _hist_by_group(cols, ok, "actuator", actuators, _HIST_OUTPUTS,
                           f"Monte-Carlo digs by actuator ({n_ok} of {n} successful; failed digs excluded)",
                           out_dir / "outputs_by_actuator.png", dpi),
            _flags_figure(cols, "actuator", actuators, out_dir / "flags_by_actuator.png", dpi),
        ]

    return [
        _hist_by_group(cols, ok, "soil_class", classes, _HIST_OUTPUTS,
                       f"Monte-Carlo digs by soil class ({n_ok} of {n} successful; failed digs excluded)",
                       out_dir / "outputs_by_class.png", dpi),
        _hist_by_group(cols, ok, "model", models, _HIST_OUTPUTS,
                       f"Monte-Carlo digs by soil-model form ({n_ok} of {n} successful; failed digs excluded)",
                       out_dir / "outputs_by_model.png", dpi),
        _ram_figure(cols, ok, classes, sampled, sens, out_dir / "ram_peaks.png", dpi),
        _sensitivity_figure(sens, out_dir / "sensitivity.png", dpi),
        _flags_figure(cols, "soil_class", classes, out_dir / "flags_by_class.png", dpi),
        *(by_actuator(actuators) if len(actuators) > 1 else []),
        *([_drive_figure(table, cols, classes, out_dir / "drive.png", dpi)] if "pump_energy" in table else []),
    ]


def _drive_figure(table, cols, classes, path: Path, dpi: int) -> Path:
    """The drive's figure: per ram the peak chamber pressure and the time at its
    relief, the pump's energy and the stall times, stacked by soil class (every
    dig on the drive that ran its course, stalled ones included)."""
    rows = _drive_rows(cols) & ~(cols["unreachable"] | cols["diverged"])
    d = _drive_columns(table, len(rows))
    colors = _colors(classes)
    fig = _new_figure((13.0, 6.6))
    axes = fig.subplots(2, 4).ravel()
    panels = [(f"peak_pressure_{r}", 1e-6, f"peak {r} chamber pressure, MPa") for r in RAMS]
    panels.append(("pump_energy", 1e-3, "pump energy, kJ"))
    panels += [(f"relief_time_{r}", 1.0, f"{r} at its relief, s") for r in RAMS]
    panels.append(("stall_time", 1.0, "stall time, s (stalled digs)"))
    for ax, (name, scale, label) in zip(axes, panels):
        y = (cols[name] if name == "stall_time" else d[name]) * scale
        use = rows & np.isfinite(y) & (cols["stalled"] if name == "stall_time" else True)
        bins = _bins(y[use])
        stack = [y[use & (cols["soil_class"] == c)] for c in classes]
        if use.any():
            ax.hist(stack, bins=bins, stacked=True, color=[colors[c] for c in classes], label=classes)
        else:
            _no_data(ax, "none")
        ax.set_xlabel(label)
        ax.set_ylabel("digs")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside right upper", fontsize=8, title="soil class")
    n_stall = int(np.sum(cols["stalled"] & rows))
    fig.suptitle(f"The hydraulic drive over {int(rows.sum())} digs ({n_stall} stalled)")
    return save_figure(fig, path, dpi)
