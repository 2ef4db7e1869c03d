"""From a log file and a mapping to recorded digs: the import pipeline.

:func:`import_log` reads one log (:mod:`~identification.log_import.readers`),
checks and sorts each signal's stamps, converts the values to SI units,
checks them (NaN and constant signals, angles that look like degrees given as
radians), puts every signal on one sample clock (:mod:`~identification.log_import.clock`),
derives the joint angles from ram lengths or inclinations where the mapping
says so (:mod:`~identification.log_import.angles`), splits the log at gaps and
cuts it into digs. Each dig is a :class:`~exdyn_jax.records.DigRecord`; other
signals (swing, spool commands, ...) become its extra columns, described in the
sidecar's ``extra_columns`` and ``units``.

:func:`import_logs` does this for several logs, entirely in memory, so that
every error is raised before anything is written; :func:`write_imports` then
writes the digs and ``import_report.json`` into a folder atomically (through a
temporary sibling folder, :func:`exdyn_jax.io.write_folder`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from exdyn_jax.records import RecordError, DigRecord, write_record
from identification.log_import.angles import AngleError, joint_angle_from_ram_length, relative_from_inclination
from identification.log_import.clock import (ClockError, Finding, check_stamps, gap_mask, median_rate, pad_mask, resample,
                                             runs, sample_clock, threshold_mask, time_mask)
from identification.log_import.mapping import LogMapping, MappingError, si_unit, to_si
from identification.log_import.readers import LogReadError, detect_format, read_log

__all__ = ["IMPORT_ERRORS", "ImportedDig", "ImportedLog", "LogImportError", "import_log", "import_logs",
           "write_imports"]

JOINTS = ("theta2", "theta3", "theta4")
RAM_OF_JOINT = {"theta2": "L_boom", "theta3": "L_arm", "theta4": "L_bucket"}
#: Columns of the record format (every other signal is an extra column).
FORMAT_COLUMNS = {
    *JOINTS, *(f"{j}_dot" for j in JOINTS), "F_boom", "F_arm", "F_bucket", "L_boom", "L_arm", "L_bucket",
    "F_tip_x", "F_tip_z", *(f"p_{s}_{r}" for s in ("head", "rod") for r in ("boom", "arm", "bucket")),
}
REPORT_NAME = "import_report.json"


class LogImportError(ValueError):
    """A log cannot be imported; the message names the file and the signal."""


#: Every error an import raises for bad input (the CLI turns them into one line).
IMPORT_ERRORS = (LogImportError, MappingError, LogReadError, ClockError, AngleError, RecordError)


@dataclasses.dataclass(frozen=True)
class ImportedDig:
    """One dig cut from a log.

    Attributes:
        name: the output stem (``<log stem>`` or ``<log stem>_<k>``).
        record: the dig (t in s from the log's first stamp).
    """

    name: str
    record: DigRecord


@dataclasses.dataclass(frozen=True)
class ImportedLog:
    """The digs of one log and what the import found in it.

    Attributes:
        path: the log.
        digs: :class:`ImportedDig` list, in time order.
        report: JSON-ready summary: format, per-signal message counts and
            rates, clock findings, the digs' and dropped stretches' times.
    """

    path: Path
    digs: list[ImportedDig]
    report: dict[str, Any]


def _angle_looks_like_degrees(x: np.ndarray) -> bool:
    # a joint of the digging model never turns more than a full turn, so an
    # angle in "rad" beyond 2 pi is almost certainly in degrees
    return bool(np.nanmax(np.abs(x)) > 2.0 * math.pi)


def _log_stem(path: Path) -> str:
    return path.name if path.is_dir() else path.stem


def _edge_height_one(machine, q):
    from exdyn_jax.kinematics import tip_position

    return tip_position(machine, q)[1]


_edge_height_jit = None


def _edge_height(machine, q: np.ndarray) -> np.ndarray:
    """z0 of the bucket edge ``(N,)`` m at ``q`` ``(N, 3)`` (one program per length)."""
    global _edge_height_jit
    import jax

    if _edge_height_jit is None:
        _edge_height_jit = jax.jit(jax.vmap(_edge_height_one, in_axes=(None, 0)))
    return np.asarray(_edge_height_jit(machine, q))


def import_log(path: str | os.PathLike, mapping: LogMapping, *, machine=None, progress: bool = False) -> ImportedLog:
    """Import one log into recorded digs (nothing is written).

    Args:
        path: the log file (or ROS 2 bag folder).
        mapping: the parsed mapping (:func:`~identification.log_import.mapping.load_mapping`).
        machine: the machine for stroke conversion and edge-height cutting
            (default: the mapping's, loaded when needed).
        progress: progress bars while decoding.

    Raises:
        one of :data:`IMPORT_ERRORS`, naming the file, signal and address.
    """
    path = Path(path)
    specs = list(mapping.signals.values())
    raw = read_log(path, specs, mapping.clock, progress=progress)
    clock = mapping.clock
    findings: list[Finding] = []
    sorted_: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    signal_report = {}
    for s in specs:
        ser = raw[s.name]
        where = f"{path}: signal {s.name} ({s.where})"
        if ser.t.shape[0] < 2:
            raise LogImportError(f"{where}: too few samples ({ser.t.shape[0]})")
        gap = s.max_gap_s or clock.max_gap_s
        t, v, found = check_stamps(s.name, ser.t, ser.values, ser.log_t, max_gap_s=gap, hold=s.hold, where=where)
        findings += found
        if t.shape[0] < 2:
            raise LogImportError(f"{where}: too few samples ({t.shape[0]} distinct stamps)")
        v = to_si(v, s.unit, s.offset, s.sign)
        if not s.hold and float(np.ptp(v)) == 0.0:
            raise LogImportError(f"{where}: constant signal (every one of {v.size} samples is {v[0]:.6g} "
                                 f"{si_unit(s.unit)}): a dead sensor or the wrong field?")
        if s.name in JOINTS and s.source != "stroke" and s.unit in ("rad", "mrad") and _angle_looks_like_degrees(v):
            raise LogImportError(f"{where}: the angle reaches {np.abs(v).max():.4g} rad ({v.min():.4g} .. {v.max():.4g}), "
                                 f"beyond a full turn: degrees given as radians? (set unit = \"deg\")")
        sorted_[s.name] = (t, v)
        signal_report[s.name] = {"messages": int(ser.t.shape[0]), "rate_hz": median_rate(t), "first_s": float(t[0]),
                                 "last_s": float(t[-1]), "unit": s.unit, "address": s.where, "hold": s.hold}
    rate = clock.rate_hz or median_rate(sorted_["theta2"][0])
    ticks = sample_clock([(t[0], t[-1]) for t, _ in sorted_.values()], rate)
    if ticks.shape[0] < clock.min_samples:
        raise LogImportError(f"{path}: too few samples: the signals overlap for {ticks.shape[0]} ticks at {rate:g} Hz "
                             f"(at least {clock.min_samples} needed; [clock] min_samples)")
    on_clock = {name: resample(ticks, t, v, hold=mapping.signals[name].hold) for name, (t, v) in sorted_.items()}

    if mapping.machine_needed() and machine is None:
        from exdyn_jax.machine import MachineError, load_machine

        try:
            machine = load_machine(mapping.machine)
        except (MachineError, OSError) as exc:
            raise LogImportError(f"{mapping.path}: record.machine: {exc}") from None
    q = np.zeros((ticks.shape[0], 3))
    absolute = np.zeros(ticks.shape[0])  # the previous link's absolute angle phi_(k-1)
    for k, j in enumerate(JOINTS):
        s = mapping.signals[j]
        if s.source == "angle":
            q[:, k] = on_clock[j]
        elif s.source == "inclination":
            q[:, k] = relative_from_inclination(on_clock[j], absolute)
        else:
            try:
                q[:, k] = joint_angle_from_ram_length(machine, k, on_clock[j])
            except AngleError as exc:
                raise LogImportError(f"{path}: signal {j} ({s.where}): {exc}") from None
        absolute = absolute + q[:, k]
    columns: dict[str, np.ndarray] = {"theta2": q[:, 0], "theta3": q[:, 1], "theta4": q[:, 2]}
    if all(mapping.signals[j].source == "stroke" for j in JOINTS):
        columns.update({RAM_OF_JOINT[j]: on_clock[j] for j in JOINTS})
    for name, v in on_clock.items():
        if name not in JOINTS:
            columns[name] = v
    extras = [n for n in columns if n not in FORMAT_COLUMNS]

    valid = gap_mask(ticks, [f for f in findings if f.kind == "gap"])
    cut = mapping.cut
    if cut.mode == "none":
        wanted = np.ones(ticks.shape[0], bool)
    elif cut.mode == "time":
        wanted = time_mask(ticks, cut.ranges)
    else:
        if cut.mode == "below_ground":
            event = _edge_height(machine, q) < mapping.ground_height
        else:
            event = threshold_mask(columns[cut.signal], above=cut.above, below=cut.below)
        wanted = pad_mask(ticks, event, cut.pad_s, cut.min_duration_s)
    stretches = runs(valid & wanted, 1)
    kept = [(a, b) for a, b in stretches if b - a >= clock.min_samples]
    dropped = [(a, b) for a, b in stretches if b - a < clock.min_samples]
    if not kept:
        why = {"none": "", "time": " inside the cut ranges", "below_ground": " with the bucket edge below the ground line",
               "signal": f" where {cut.signal} passes its threshold"}[cut.mode]
        raise LogImportError(f"{path}: too few samples: no stretch of at least {clock.min_samples} gap-free samples"
                             f"{why} (longest: {max((b - a for a, b in stretches), default=0)})")

    stem = _log_stem(path)
    units = {n: si_unit(mapping.signals[n].unit) for n in extras}
    base_meta = {
        **mapping.sidecar,
        "source": "import",
        "extra_columns": {n: mapping.signals[n].description or f"from {mapping.signals[n].where} ({units[n]})" for n in extras},
    }
    digs = []
    for k, (a, b) in enumerate(kept):
        name = stem if len(kept) == 1 else f"{stem}_{k + 1:02d}"
        rec_units = {"t": "s", **{c: u for c, u in _format_units().items() if c in columns}, **units}
        meta = {**base_meta, "units": rec_units,
                "imported_from": {"log": path.name, "format": detect_format(path), "mapping": mapping.path.name,
                                  "start_s": float(ticks[a]), "end_s": float(ticks[b - 1]),
                                  "time_origin_s": float(raw["theta2"].origin)}}
        data = {"t": ticks[a:b], **{c: v[a:b] for c, v in columns.items()}}
        record = DigRecord(t=data["t"], q=q[a:b], machine=mapping.machine, ground_height=mapping.ground_height,
                           sample_rate=float(rate), notes=mapping.notes, meta=meta,
                           extra={c: data[c] for c in extras}, **_groups(data))
        digs.append(ImportedDig(name=name, record=record))
    report = {
        "log": str(path), "format": detect_format(path), "sample_rate_hz": float(rate), "ticks": int(ticks.shape[0]),
        "signals": signal_report, "findings": [f.as_dict() | {"text": str(f)} for f in findings],
        "digs": [{"name": d.name, "start_s": float(d.record.t[0]), "end_s": float(d.record.t[-1]),
                  "samples": len(d.record)} for d in digs],
        "dropped": [{"start_s": float(ticks[a]), "end_s": float(ticks[b - 1]), "samples": b - a,
                     "reason": f"fewer than {clock.min_samples} samples"} for a, b in dropped],
    }
    return ImportedLog(path=path, digs=digs, report=report)


def _format_units() -> dict[str, str]:
    from exdyn_jax.records import UNITS

    return dict(UNITS)


def _groups(data: dict[str, np.ndarray]) -> dict[str, np.ndarray | None]:
    from exdyn_jax.records import GROUPS

    out = {}
    for attr, names in GROUPS.items():
        if attr == "q":
            continue
        out[attr] = np.stack([data[n] for n in names], axis=1) if names[0] in data else None
    return out


def import_logs(paths: Sequence[str | os.PathLike], mapping: LogMapping, *, machine=None,
                progress: bool = False) -> list[ImportedLog]:
    """:func:`import_log` for each path; the output names must not collide."""
    logs = [import_log(p, mapping, machine=machine, progress=progress) for p in paths]
    seen: dict[str, Path] = {}
    for log in logs:
        for d in log.digs:
            if d.name in seen:
                raise LogImportError(f"{log.path}: its dig {d.name!r} has the name of one from {seen[d.name]} "
                                     f"(rename one of the logs)")
            seen[d.name] = log.path
    return logs


def write_imports(logs: Sequence[ImportedLog], out: str | os.PathLike) -> list[Path]:
    """Write every dig (``<name>.csv`` + ``.json``) and ``import_report.json``
    into ``out``, all or nothing; returns the CSV paths in ``out``."""
    from exdyn_jax.io import atomic_write_text, write_folder

    out = Path(out)
    report = {"logs": [log.report for log in logs]}

    def writer(d: Path) -> None:
        for log in logs:
            for dig in log.digs:
                # write_record keeps the units of the format's columns only; the extras' come along
                write_record(d / f"{dig.name}.csv", dig.record, meta={"units": dig.record.meta["units"]})
        atomic_write_text(d / REPORT_NAME, json.dumps(report, indent=2, allow_nan=False) + "\n")

    write_folder(out, writer)
    return [out / f"{dig.name}.csv" for log in logs for dig in log.digs]
