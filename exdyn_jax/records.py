"""Recorded digs: the sensor-log format that identification reads.

A record is two files with one stem: ``dig.csv`` (the signals, one row per
sample, a header row naming the columns) and ``dig.json`` (the sidecar: which
machine, where the ground is, the sample rate, notes, the format version).
``docs/recorded-dig-format.md`` describes the format; in short:

========================  =====  ===========================================
column                    unit   required
========================  =====  ===========================================
t                         s      yes, strictly increasing
theta2, theta3, theta4    rad    yes
F_boom, F_arm, F_bucket   N      these three, or the six pressures (or both)
p_head_boom ... p_rod_*   Pa     the six chamber pressures
theta2_dot ... _dot       rad/s  optional (all three)
L_boom, L_arm, L_bucket   m      optional (all three)
F_tip_x, F_tip_z          N      optional (both)
========================  =====  ===========================================

Other columns are kept in :attr:`DigRecord.extra` and otherwise ignored.

:func:`write_record` writes a record atomically, :func:`read_record` reads and
validates one (errors name the file, and for values the row and column), and
:func:`record_from_simulation` turns a simulated run into the record a real
machine's sensors would give: down-sampled, with encoder noise and quantisation
and noisy chamber pressures.

Pressures and forces. With total head and annulus areas ``A_head``, ``A_rod``
(``machine.rams.head_area`` / ``rod_area``; the boom's two cylinders summed),
the ram force is ``F = p_head A_head - p_rod A_rod``. Synthetic records keep the
low-pressure chamber at the return pressure ``p_0 = 0.5 MPa``
(:data:`RETURN_PRESSURE`): for ``F >= p_0 (A_head - A_rod)`` the rod side is at
``p_0`` and the head side carries the load, below that the head side is at ``p_0``
and the rod side carries it. The switch point is where both chambers are at
``p_0``, so both pressures are continuous in ``F``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from exdyn_jax._io import atomic_write_text
from exdyn_jax.messages import shown
from exdyn_jax.names import RAMS

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "RETURN_PRESSURE",
    "DigRecord",
    "RecordError",
    "forces_to_pressures",
    "pressures_to_forces",
    "read_record",
    "record_from_simulation",
    "sidecar_path",
    "write_record",
]

FORMAT_NAME = "exdyn-dig-record"
FORMAT_VERSION = 1
#: Return (tank) pressure of the low-pressure chamber in synthetic records, Pa.
RETURN_PRESSURE = 0.5e6

COLS_T = ("t",)
COLS_Q = ("theta2", "theta3", "theta4")
COLS_QD = ("theta2_dot", "theta3_dot", "theta4_dot")
COLS_F = ("F_boom", "F_arm", "F_bucket")
COLS_PH = ("p_head_boom", "p_head_arm", "p_head_bucket")
COLS_PR = ("p_rod_boom", "p_rod_arm", "p_rod_bucket")
COLS_L = ("L_boom", "L_arm", "L_bucket")
COLS_TIP = ("F_tip_x", "F_tip_z")
#: Column groups: record attribute -> columns (all or none of a group).
GROUPS: dict[str, tuple[str, ...]] = {
    "q": COLS_Q,
    "qd": COLS_QD,
    "ram_force": COLS_F,
    "pressure_head": COLS_PH,
    "pressure_rod": COLS_PR,
    "ram_length": COLS_L,
    "f_tip": COLS_TIP,
}
#: Column order in written files.
COLUMN_ORDER = (*COLS_T, *COLS_Q, *COLS_QD, *COLS_F, "p_head_boom", "p_rod_boom", "p_head_arm", "p_rod_arm",
                "p_head_bucket", "p_rod_bucket", *COLS_L, *COLS_TIP)
UNITS = {"t": "s", **{c: "rad" for c in COLS_Q}, **{c: "rad/s" for c in COLS_QD}, **{c: "N" for c in COLS_F},
         **{c: "Pa" for c in (*COLS_PH, *COLS_PR)}, **{c: "m" for c in COLS_L}, **{c: "N" for c in COLS_TIP}}
_SIDECAR_REQUIRED = ("format", "version", "machine", "ground_height", "sample_rate_hz")


class RecordError(ValueError):
    """A recorded dig is malformed; the message names the file (and row, column)."""


def sidecar_path(path: str | os.PathLike) -> Path:
    """The JSON sidecar of a record CSV: same folder and stem, ``.json``."""
    return Path(path).with_suffix(".json")


# ----------------------------------------------------------------------------- pressures


def _areas(machine) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(machine.rams.head_area, dtype=float), np.asarray(machine.rams.rod_area, dtype=float)


def pressures_to_forces(machine, p_head, p_rod) -> np.ndarray:
    """Ram forces ``F = p_head A_head - p_rod A_rod`` ``(N, 3)`` N from chamber
    pressures ``(N, 3)`` Pa (``A`` the machine's total head/annulus areas)."""
    a_head, a_rod = _areas(machine)
    return np.asarray(p_head, dtype=float) * a_head - np.asarray(p_rod, dtype=float) * a_rod


def pressure_force_scale(machine, p_head, p_rod) -> np.ndarray:
    """``sqrt((p_head A_head)^2 + (p_rod A_rod)^2)`` ``(N, 3)`` N: how much a
    ram force from two chamber pressures moves with a relative error of each
    pressure sensor (the two errors independent). Where one chamber is near
    the return pressure and the other nearly balances it, this is many times
    the net force."""
    a_head, a_rod = _areas(machine)
    return np.hypot(np.asarray(p_head, dtype=float) * a_head, np.asarray(p_rod, dtype=float) * a_rod)


def forces_to_pressures(machine, forces, return_pressure: float = RETURN_PRESSURE) -> tuple[np.ndarray, np.ndarray]:
    """Chamber pressures ``(p_head, p_rod)`` (each ``(N, 3)`` Pa) that give ``forces``.

    The low-pressure chamber is at ``return_pressure``: the rod side when
    ``F >= return_pressure (A_head - A_rod)`` (pushing), else the head side. Exact
    inverse of :func:`pressures_to_forces`.
    """
    a_head, a_rod = _areas(machine)
    f = np.asarray(forces, dtype=float)
    p0 = float(return_pressure)
    push = f >= p0 * (a_head - a_rod)
    p_head = np.where(push, (f + p0 * a_rod) / a_head, p0)
    p_rod = np.where(push, p0, (p0 * a_head - f) / a_rod)
    return p_head, p_rod


# ----------------------------------------------------------------------------- the record


@dataclasses.dataclass(frozen=True, eq=False)
class DigRecord:
    """A recorded dig: signals (NumPy arrays, ``N`` samples) and metadata.

    Attributes:
        t: ``(N,)`` s, strictly increasing.
        q: ``(N, 3)`` joint angles theta2..theta4, rad.
        qd: ``(N, 3)`` joint rates, rad/s, or ``None``.
        ram_force: ``(N, 3)`` ram forces boom/arm/bucket, N, or ``None``.
        pressure_head, pressure_rod: ``(N, 3)`` chamber pressures, Pa, or ``None``.
        ram_length: ``(N, 3)`` pin-to-pin ram lengths, m, or ``None``.
        f_tip: ``(N, 2)`` soil force on the edge (x0, z0), N, or ``None``.
        machine: the sidecar's machine reference (preset name or file path;
            a relative path is relative to the record's folder).
        ground_height: z0 of the ground line, m.
        sample_rate: Hz.
        notes: free text.
        version: format version.
        meta: every other sidecar key.
        extra: columns outside the format, by name.
        path: the CSV the record was read from (``None`` if built in memory).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray | None = None
    ram_force: np.ndarray | None = None
    pressure_head: np.ndarray | None = None
    pressure_rod: np.ndarray | None = None
    ram_length: np.ndarray | None = None
    f_tip: np.ndarray | None = None
    machine: str = "koivo1996"
    ground_height: float = -1.5
    sample_rate: float = 1000.0
    notes: str = ""
    version: int = FORMAT_VERSION
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    path: Path | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def has_pressures(self) -> bool:
        return self.pressure_head is not None and self.pressure_rod is not None

    def machine_path(self) -> str | Path:
        """The machine reference resolved: a preset name as is, a relative file
        path against the record's folder."""
        from exdyn_jax.machine import PRESETS

        if self.machine in PRESETS:
            return self.machine
        p = Path(self.machine)
        if not p.is_absolute() and self.path is not None:
            p = Path(self.path).parent / p
        return p

    def load_machine(self):
        """The machine the sidecar names (:func:`exdyn_jax.machine.load_machine`)."""
        from exdyn_jax.machine import load_machine

        return load_machine(self.machine_path())

    def forces(self, machine=None) -> np.ndarray:
        """Ram forces ``(N, 3)`` N: the force columns if present, else computed
        from the pressures with ``machine``'s areas (default: the sidecar's machine)."""
        if self.ram_force is not None:
            return self.ram_force
        if not self.has_pressures:
            raise RecordError(f"{self.path or 'record'}: has neither ram forces nor pressures")
        return pressures_to_forces(self.load_machine() if machine is None else machine, self.pressure_head, self.pressure_rod)

    def columns(self) -> dict[str, np.ndarray]:
        """The record as named 1-D columns, in the file's order (extras last)."""
        cols: dict[str, np.ndarray] = {"t": self.t}
        for attr, names in GROUPS.items():
            arr = getattr(self, attr)
            if arr is not None:
                for j, name in enumerate(names):
                    cols[name] = arr[:, j]
        ordered = {c: cols[c] for c in COLUMN_ORDER if c in cols}
        ordered.update(self.extra)
        return ordered


# ----------------------------------------------------------------------------- validation


def _check_columns(header: list[str], where: str) -> None:
    seen: set[str] = set()
    for name in header:
        if name == "":
            raise RecordError(f"{where}: empty column name in the header")
        if name in seen:
            raise RecordError(f"{where}: duplicate column {name!r}")
        seen.add(name)
    for name in ("t", *COLS_Q):
        if name not in seen:
            raise RecordError(f"{where}: missing column {name!r} (header: {', '.join(header)})")
    for attr, names in GROUPS.items():
        if attr.startswith("pressure_"):
            continue  # the six pressures are one group, below
        present = [n for n in names if n in seen]
        if present and len(present) != len(names):
            missing = [n for n in names if n not in seen]
            raise RecordError(f"{where}: missing column {missing[0]!r} (the group {', '.join(names)} is all or nothing)")
    pressures = (*COLS_PH, *COLS_PR)
    missing_p = [n for n in pressures if n not in seen]
    if missing_p and len(missing_p) < len(pressures):
        raise RecordError(f"{where}: missing column {missing_p[0]!r} (pressures come as all six: {', '.join(pressures)})")
    if missing_p and not all(n in seen for n in COLS_F):
        raise RecordError(f"{where}: missing ram-force columns: need {', '.join(COLS_F)} or the six pressures "
                          f"{', '.join(pressures)}")


def _check_time(t: np.ndarray, where: str, line_nos=None) -> None:
    if t.shape[0] < 2:
        raise RecordError(f"{where}: need at least two samples, got {t.shape[0]}")
    bad = np.flatnonzero(~(np.diff(t) > 0))
    if bad.size:
        k = bad[0] + 1
        row = k + 2 if line_nos is None else line_nos[k]
        raise RecordError(f"{where}: row {row}, column 't': time must increase strictly: "
                          f"t = {shown(t[k])} s follows t = {shown(t[k - 1])} s")


def _check_rate(t: np.ndarray, rate: float, where: str) -> None:
    step = float(np.median(np.diff(t)))
    if abs(step * rate - 1.0) > 0.01:
        raise RecordError(f"{where}: sample_rate_hz = {rate} Hz disagrees with the time column "
                          f"(median step {step:.6g} s, i.e. {1.0 / step:.6g} Hz)")


def _check_meta(meta: Mapping[str, Any], where: str) -> dict[str, Any]:
    if not isinstance(meta, Mapping):
        raise RecordError(f"{where}: the sidecar must be a JSON object")
    for key in _SIDECAR_REQUIRED:
        if key not in meta:
            raise RecordError(f"{where}: missing key {key!r}")
    if meta["format"] != FORMAT_NAME:
        raise RecordError(f"{where}: format: expected {FORMAT_NAME!r}, got {meta['format']!r}")
    v = meta["version"]
    if isinstance(v, bool) or not isinstance(v, int):
        raise RecordError(f"{where}: version: must be an integer, got {v!r}")
    if v > FORMAT_VERSION or v < 1:
        raise RecordError(f"{where}: version: this reader knows version {FORMAT_VERSION}, got {v}")
    if not isinstance(meta["machine"], str) or not meta["machine"]:
        raise RecordError(f"{where}: machine: must be a preset name or a file path, got {meta['machine']!r}")
    for key in ("ground_height", "sample_rate_hz"):
        x = meta[key]
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise RecordError(f"{where}: {key}: must be a finite number, got {x!r}")
    if not meta["sample_rate_hz"] > 0:
        raise RecordError(f"{where}: sample_rate_hz: must be positive, got {meta['sample_rate_hz']!r}")
    notes = meta.get("notes", "")
    if not isinstance(notes, str):
        raise RecordError(f"{where}: notes: must be a string, got {notes!r}")
    return dict(meta)


# ----------------------------------------------------------------------------- read


def read_record(path: str | os.PathLike) -> DigRecord:
    """Read and validate a recorded dig (``path`` = the CSV; its sidecar beside it).

    Raises :class:`RecordError` for a missing file or sidecar, missing or
    duplicate columns, an incomplete column group, a value that is not a finite
    number (naming the row and column; rows count from 1 = the header), times
    that do not increase strictly, or a sidecar that is malformed or whose
    sample rate disagrees with the time column.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordError(f"{path}: no such record file")
    side = sidecar_path(path)
    if side == path:
        raise RecordError(f"{path}: a record is a .csv file with a .json sidecar")
    if not side.is_file():
        raise RecordError(f"{path}: missing sidecar {side.name} (machine, ground height, sample rate)")
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordError(f"{side}: cannot parse JSON: {exc}") from None
    meta = _check_meta(meta, str(side))

    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise RecordError(f"{path}: empty file") from None
        _check_columns(header, str(path))
        rows: list[list[float]] = []
        line_nos: list[int] = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            line_nos.append(line_no)
            if len(row) != len(header):
                raise RecordError(f"{path}: row {line_no}: {len(row)} values for {len(header)} columns")
            vals = []
            for name, cell in zip(header, row):
                try:
                    v = float(cell)
                except ValueError:
                    raise RecordError(f"{path}: row {line_no}, column {name!r}: not a number: {cell.strip()!r}") from None
                if not math.isfinite(v):
                    raise RecordError(f"{path}: row {line_no}, column {name!r}: not finite: {cell.strip()!r}")
                vals.append(v)
            rows.append(vals)
    data = np.asarray(rows, dtype=np.float64).reshape(-1, len(header))
    col = {name: data[:, j] for j, name in enumerate(header)}
    _check_time(col["t"], str(path), line_nos)
    _check_rate(col["t"], float(meta["sample_rate_hz"]), str(side))
    known = {"t", *(n for names in GROUPS.values() for n in names)}
    arrays = {
        attr: (np.stack([col[n] for n in names], axis=1) if names[0] in col else None) for attr, names in GROUPS.items()
    }
    extras = {name: col[name] for name in header if name not in known}
    other = {k: v for k, v in meta.items() if k not in (*_SIDECAR_REQUIRED, "notes")}
    return DigRecord(
        t=col["t"], **arrays,
        machine=meta["machine"], ground_height=float(meta["ground_height"]), sample_rate=float(meta["sample_rate_hz"]),
        notes=meta.get("notes", ""), version=int(meta["version"]), meta=other, extra=extras, path=path,
    )


# ----------------------------------------------------------------------------- write


def _as_columns(data: Any) -> dict[str, np.ndarray]:
    """Named 1-D columns from a DigRecord, a SimResult or a mapping."""
    if isinstance(data, DigRecord):
        return data.columns()
    if hasattr(data, "_fields") and "summary" in data._fields:  # SimResult
        if data.t is None:
            raise RecordError("the simulation result has no recorded signals (simulate with record=True)")
        mapping = {"t": data.t, "q": data.q, "qd": data.qd, "ram_force": data.ram_force,
                   "ram_length": data.ram_length, "f_tip": data.f_tip}
    elif isinstance(data, Mapping):
        mapping = dict(data)
    else:
        raise RecordError(f"cannot write a record from a {type(data).__name__}: give a DigRecord, SimResult or mapping of arrays")
    cols: dict[str, np.ndarray] = {}
    for key, value in mapping.items():
        if value is None:
            continue
        arr = np.asarray(value, dtype=np.float64)
        if key in GROUPS:
            names = GROUPS[key]
            if arr.ndim != 2 or arr.shape[1] != len(names):
                raise RecordError(f"{key}: expected shape (N, {len(names)}), got {arr.shape}")
            for j, name in enumerate(names):
                cols[name] = arr[:, j]
        else:
            if arr.ndim != 1:
                raise RecordError(f"column {key!r}: expected a 1-D array, got shape {arr.shape}")
            cols[key] = arr
    return cols


def _fmt(v: float) -> str:
    return repr(float(v))


def write_record(
    path: str | os.PathLike,
    data: Any,
    machine_ref: str | os.PathLike | None = None,
    ground_height: float | None = None,
    sample_rate: float | None = None,
    notes: str | None = None,
    *,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write a recorded dig: ``path`` (CSV) and its JSON sidecar, each atomically.

    Args:
        path: the CSV path (``.csv``); the sidecar is ``path`` with ``.json``.
        data: a :class:`DigRecord`, a :class:`~exdyn_jax.simulation.SimResult`
            (writes t, angles, rates, ram forces and lengths, tip force) or a
            mapping of column names (``"t"``, ``"F_boom"``, ...) or group names
            (``"q"``, ``"ram_force"``, ``"pressure_head"``, ... with ``(N, k)``
            arrays) to arrays.
        machine_ref: preset name or machine file path (relative paths are read
            relative to the record's folder). Required unless ``data`` is a
            :class:`DigRecord` (whose metadata are the defaults of this and the
            next three arguments).
        ground_height: z0 of the ground line, m. Required likewise.
        sample_rate: Hz (default: the record's, else from the time column).
        notes: free text.
        meta: further sidecar keys (JSON-serialisable), added to a record's own.

    The data are validated as :func:`read_record` would; nothing is written
    when they are invalid.
    """
    path = Path(path)
    if path.suffix.lower() != ".csv":
        raise RecordError(f"{path}: a record file must end in .csv")
    if isinstance(data, DigRecord):
        machine_ref = data.machine if machine_ref is None else machine_ref
        ground_height = data.ground_height if ground_height is None else ground_height
        sample_rate = data.sample_rate if sample_rate is None else sample_rate
        notes = data.notes if notes is None else notes
        meta = {**{k: v for k, v in data.meta.items() if k != "units"}, **(dict(meta) if meta else {})}
    if machine_ref is None:
        raise RecordError(f"{path}: give machine_ref (a preset name or machine file) for the sidecar")
    if ground_height is None:
        raise RecordError(f"{path}: give ground_height (z0 of the ground line, m) for the sidecar")
    cols = _as_columns(data)
    header = list(cols)
    _check_columns(header, str(path))
    n = {c: v.shape[0] for c, v in cols.items()}
    if len(set(n.values())) != 1:
        raise RecordError(f"{path}: columns have different lengths: {n}")
    table = np.stack([cols[c] for c in header], axis=1)
    bad = np.argwhere(~np.isfinite(table))
    if bad.size:
        i, j = bad[0]
        raise RecordError(f"{path}: row {i + 2}, column {header[j]!r}: not finite: {table[i, j]}")
    t = cols["t"]
    _check_time(t, str(path))
    rate = float(sample_rate) if sample_rate is not None else 1.0 / float(np.median(np.diff(t)))
    side = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "machine": str(machine_ref),
        "ground_height": float(ground_height),
        "sample_rate_hz": rate,
        "notes": "" if notes is None else str(notes),
        "units": {c: UNITS[c] for c in header if c in UNITS},
        **(dict(meta) if meta else {}),
    }
    _check_meta(side, str(sidecar_path(path)))
    _check_rate(t, rate, str(sidecar_path(path)))
    buf = io.StringIO()
    buf.write(",".join(header) + "\n")
    for row in table:
        buf.write(",".join(map(_fmt, row)) + "\n")
    sidecar_text = json.dumps(side, indent=2, allow_nan=False) + "\n"
    atomic_write_text(path, buf.getvalue())
    atomic_write_text(sidecar_path(path), sidecar_text)
    return path


# ----------------------------------------------------------------------------- synthetic records


def record_from_simulation(
    machine,
    result,
    sample_rate: float = 200.0,
    noise_q_std: float = 1e-4,
    pressure_noise_rel: float = 0.005,
    quantization_rad: float | None = None,
    *,
    key=None,
    seed: int | None = 0,
    use_pressures: bool = True,
    include_rates: bool = False,
    return_pressure: float = RETURN_PRESSURE,
    machine_ref: str = "koivo1996",
    ground_height: float = -1.5,
    notes: str = "",
) -> DigRecord:
    """The sensor log of a simulated dig: what identification would get from a machine.

    Args:
        machine: the simulated (true) machine (its ram areas convert forces to pressures).
        result: a recorded :class:`~exdyn_jax.simulation.SimResult`.
        sample_rate: Hz; must divide the simulation's rate (every k-th sample is kept).
        noise_q_std: encoder noise, rad (Gaussian, independent per sample and joint).
        pressure_noise_rel: relative pressure noise (``p (1 + rel n)``, n standard normal);
            applied to the forces when ``use_pressures`` is false.
        quantization_rad: encoder resolution, rad (angles rounded to multiples of
            it after the noise); ``None`` or 0 for none.
        key: a JAX PRNG key for the noise (overrides ``seed``).
        seed: NumPy seed for the noise when no ``key`` is given.
        use_pressures: log chamber pressures (default) instead of ram forces:
            a run on the hydraulic drive logs its own pressures, and its spool
            commands and positions as the optional columns ``u_cmd_*``,
            ``u_*``; a run of the force model pressures that give its forces
            (:func:`forces_to_pressures`).
        include_rates: also log the (noise-free) joint rates.
        return_pressure: low-chamber pressure, Pa (see :func:`forces_to_pressures`).
        machine_ref, ground_height, notes: sidecar metadata of the record.

    Returns:
        :class:`DigRecord` (write it with :func:`write_record`).
    """
    if getattr(result, "t", None) is None:
        raise RecordError("the simulation result has no recorded signals (simulate with record=True)")
    for name, v in (("noise_q_std", noise_q_std), ("pressure_noise_rel", pressure_noise_rel)):
        if not (math.isfinite(v) and v >= 0):
            raise RecordError(f"{name} must be non-negative and finite, got {v}")
    if quantization_rad is not None and not (math.isfinite(quantization_rad) and quantization_rad >= 0):
        raise RecordError(f"quantization_rad must be non-negative and finite, got {quantization_rad}")
    t_sim = np.asarray(result.t, dtype=np.float64)
    sim_rate = 1.0 / float(t_sim[1] - t_sim[0])
    if not (math.isfinite(sample_rate) and sample_rate > 0):
        raise RecordError(f"sample rate must be positive, got {sample_rate}")
    ratio = sim_rate / sample_rate
    k = int(round(ratio))
    if k < 1 or abs(ratio - k) > 1e-6 * max(1.0, ratio):
        raise RecordError(f"sample rate {sample_rate:g} Hz must divide the simulation rate {sim_rate:g} Hz "
                          f"by an integer (ratio {ratio:g})")
    idx = np.arange(0, t_sim.shape[0], k)
    if key is not None:
        import jax

        seed_words = np.asarray(jax.random.key_data(key)).ravel().astype(np.uint64).tolist()
        rng = np.random.default_rng(seed_words)
    else:
        rng = np.random.default_rng(seed)

    t = t_sim[idx]
    q = np.asarray(result.q, dtype=np.float64)[idx]
    q = q + noise_q_std * rng.standard_normal(q.shape)
    if quantization_rad:
        q = np.round(q / quantization_rad) * quantization_rad
    force = np.asarray(result.ram_force, dtype=np.float64)[idx]
    fields: dict[str, Any] = {"t": t, "q": q}
    if include_rates:
        fields["qd"] = np.asarray(result.qd, dtype=np.float64)[idx]
    drive = getattr(result, "p_head", None) is not None  # the hydraulic plant's own pressures
    if use_pressures:
        if drive:
            p_head = np.asarray(result.p_head, dtype=np.float64)[idx]
            p_rod = np.asarray(result.p_rod, dtype=np.float64)[idx]
        else:
            p_head, p_rod = forces_to_pressures(machine, force, return_pressure)
        fields["pressure_head"] = p_head * (1.0 + pressure_noise_rel * rng.standard_normal(p_head.shape))
        fields["pressure_rod"] = p_rod * (1.0 + pressure_noise_rel * rng.standard_normal(p_rod.shape))
    else:
        fields["ram_force"] = force * (1.0 + pressure_noise_rel * rng.standard_normal(force.shape))
    extra = {}
    if drive:  # the spools as the machine's valve controller logs them
        for j, name in enumerate(RAMS):
            extra[f"u_cmd_{name}"] = np.asarray(result.spool_cmd, dtype=np.float64)[idx, j]
        for j, name in enumerate(RAMS):
            extra[f"u_{name}"] = np.asarray(result.spool, dtype=np.float64)[idx, j]
    meta = {
        "source": "simulation",
        "synthetic": {
            "simulation_rate_hz": sim_rate,
            "encoder_noise_rad": float(noise_q_std),
            "encoder_quantization_rad": float(quantization_rad or 0.0),
            "pressure_noise_rel": float(pressure_noise_rel),
            "return_pressure_pa": float(return_pressure),
            "pressures": "the hydraulic plant's" if drive else "from the ram forces, low chamber at the return pressure",
            "seed": None if key is not None else seed,
        },
    }
    return DigRecord(**fields, machine=str(machine_ref), ground_height=float(ground_height),
                     sample_rate=float(sample_rate), notes=notes, meta=meta, extra=extra)
