"""The mapping file of ``exdyn import``: which part of a log gives each signal.

A mapping is a TOML file (read with :mod:`tomllib`). ``docs/importing-logs.md``
has a complete example; in short::

    [record]                  # the sidecar of every imported dig
    machine = "koivo1996"     # preset or machine file (relative to this file)
    ground_height = -1.5      # m
    [record.sidecar]          # further sidecar keys, copied as they are
    cut_depth_m = 0.3

    [clock]
    rate_hz = 200             # the sample clock (default: the joint angles' rate)
    max_gap_s = 0.1           # a continuous signal silent longer than this is a gap
    stamp = "header"          # ROS: "header" (header.stamp) or "log" (receive time)
    time = "t"                # CSV column / HDF5 dataset of the time
    time_unit = "s"

    [signals.theta2]          # one table per signal: the record's column name
    topic = "/joint_states"   # ROS / MCAP topic  (or dataset = ..., column = ...)
    field = "position"        # field path in the message ("a.b"), dataset field
    name = "boom_joint"       # JointState-style: the element of field with this name
    unit = "deg"
    offset = 0.0              # in `unit`: value = sign * raw + offset, then to SI
    sign = 1

A joint angle may instead come ``from = "stroke"`` (the signal is its ram's
pin-to-pin length) or ``from = "inclination"`` (the absolute inclination of the
link from x0). A signal with ``hold = true`` is a command: held (zero-order)
between its messages rather than interpolated, and exempt from gap checks.
Signals outside the record format (swing angle, spool commands, ...) become
extra columns in SI units.

:func:`load_mapping` parses and checks a mapping; :func:`to_si` converts
values. Errors are :class:`MappingError` naming the file and the key.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ANGLE_SOURCES",
    "CUT_MODES",
    "UNITS",
    "ClockSpec",
    "CutSpec",
    "LogMapping",
    "MappingError",
    "SignalSpec",
    "load_mapping",
    "si_unit",
    "to_si",
]


class MappingError(ValueError):
    """A mapping file is malformed; the message names the file and the key."""


#: unit -> (dimension, factor to SI, SI unit). Every conversion is a pure factor.
UNITS: dict[str, tuple[str, float, str]] = {
    "rad": ("angle", 1.0, "rad"), "deg": ("angle", math.pi / 180.0, "rad"),
    "mrad": ("angle", 1e-3, "rad"),
    "rad/s": ("angular_rate", 1.0, "rad/s"), "deg/s": ("angular_rate", math.pi / 180.0, "rad/s"),
    "Pa": ("pressure", 1.0, "Pa"), "kPa": ("pressure", 1e3, "Pa"), "bar": ("pressure", 1e5, "Pa"),
    "MPa": ("pressure", 1e6, "Pa"), "psi": ("pressure", 6894.757293168361, "Pa"),
    "N": ("force", 1.0, "N"), "kN": ("force", 1e3, "N"), "MN": ("force", 1e6, "N"),
    "m": ("length", 1.0, "m"), "cm": ("length", 1e-2, "m"), "mm": ("length", 1e-3, "m"),
    "m/s": ("speed", 1.0, "m/s"), "mm/s": ("speed", 1e-3, "m/s"),
    "s": ("time", 1.0, "s"), "ms": ("time", 1e-3, "s"), "us": ("time", 1e-6, "s"), "ns": ("time", 1e-9, "s"),
    "1": ("dimensionless", 1.0, "1"), "%": ("dimensionless", 1e-2, "1"),
}

_JOINTS = ("theta2", "theta3", "theta4")
_RAM_OF_JOINT = {"theta2": "L_boom", "theta3": "L_arm", "theta4": "L_bucket"}
#: Dimension of every record-format column (others are extras of any unit).
_DIMENSION = {
    **{j: "angle" for j in _JOINTS},
    **{f"{j}_dot": "angular_rate" for j in _JOINTS},
    **{f"F_{r}": "force" for r in ("boom", "arm", "bucket")},
    **{f"p_{s}_{r}": "pressure" for s in ("head", "rod") for r in ("boom", "arm", "bucket")},
    **{f"L_{r}": "length" for r in ("boom", "arm", "bucket")},
    "F_tip_x": "force", "F_tip_z": "force",
}
#: Where a joint angle comes from: the angle itself, its ram's length, or the
#: absolute inclination of its link.
ANGLE_SOURCES = ("angle", "stroke", "inclination")
CUT_MODES = ("none", "time", "below_ground", "signal")
#: Sidecar keys the import writes itself ([record.sidecar] may not set them).
_RESERVED_SIDECAR_KEYS = {"format", "version", "machine", "ground_height", "sample_rate_hz", "notes", "units", "source",
                          "extra_columns", "imported_from"}
_SIGNAL_KEYS = {"topic", "dataset", "column", "field", "name", "index", "unit", "offset", "sign", "hold", "from",
                "time", "stamp", "max_gap_s", "description"}


def si_unit(unit: str) -> str:
    """The SI unit of ``unit`` (``"deg"`` -> ``"rad"``)."""
    return UNITS[unit][2]


def to_si(values, unit: str, offset: float = 0.0, sign: float = 1.0) -> np.ndarray:
    """``(sign * values + offset) * factor(unit)``: raw log values in ``unit``
    (offset in the same unit) to SI, float64 of the input's shape."""
    return (sign * np.asarray(values, dtype=np.float64) + offset) * UNITS[unit][1]


@dataclasses.dataclass(frozen=True)
class SignalSpec:
    """Where one signal is in a log and how to convert it.

    Attributes:
        name: the record column it becomes (``theta2``, ``p_head_boom``, ``swing``...).
        topic: ROS/MCAP topic, or ``None``.
        dataset: HDF5 dataset path, or ``None``.
        column: CSV column, or ``None``.
        field: field path inside a message (``"position"``, ``"data"``, ``"a.b"``)
            or of a compound HDF5 dataset; ``None`` for a plain dataset/column.
        element: ``name`` (an element of a JointState-style list, by the
            message's ``name`` list) or ``index`` (int) into an array field.
        unit: the raw values' unit (a key of :data:`UNITS`).
        offset, sign: ``SI = (sign * raw + offset) * factor(unit)``; offset in ``unit``.
        hold: a command: zero-order hold between messages, no gap check.
        source: for joint angles, one of :data:`ANGLE_SOURCES`.
        time: CSV column / HDF5 dataset of this signal's time (overrides the clock's).
        stamp: ROS stamp ("header" or "log"), overriding the clock's.
        max_gap_s: gap limit for this signal, s (overrides the clock's).
        description: free text for the sidecar's ``extra_columns``.
    """

    name: str
    topic: str | None = None
    dataset: str | None = None
    column: str | None = None
    field: str | None = None
    element: str | int | None = None
    unit: str = "1"
    offset: float = 0.0
    sign: float = 1.0
    hold: bool = False
    source: str = "angle"
    time: str | None = None
    stamp: str | None = None
    max_gap_s: float | None = None
    description: str = ""

    @property
    def where(self) -> str:
        """The signal's address for messages: ``topic /x, field position[boom]``."""
        parts = []
        for label, v in (("topic", self.topic), ("dataset", self.dataset), ("column", self.column)):
            if v is not None:
                parts.append(f"{label} {v}")
        field = self.field if self.field is not None or self.topic is None else "data"  # a message's default field
        if field is not None:
            el = "" if self.element is None else f"[{self.element}]"
            parts.append(f"field {field}{el}")
        elif self.element is not None:
            parts.append(f"[{self.element}]")
        return ", ".join(parts)

    @property
    def dimension(self) -> str:
        """Physical dimension of the raw values (``angle``, ``length``, ...)."""
        return UNITS[self.unit][0]


@dataclasses.dataclass(frozen=True)
class ClockSpec:
    """The sample clock and the clock checks.

    Attributes:
        rate_hz: sample rate of the imported digs, Hz (``None``: the median
            message rate of the joint-angle signals).
        max_gap_s: a continuous signal without a sample for longer than this
            is a gap, s; the digs are split there.
        stamp: ROS messages' time: ``"header"`` (``header.stamp`` where the
            message has one, else the log time) or ``"log"``.
        time: CSV column / HDF5 dataset with the time (CSV default ``"t"``).
        time_unit: its unit (s, ms, us, ns).
        min_samples: digs shorter than this many samples are dropped (reported).
    """

    rate_hz: float | None = None
    max_gap_s: float = 0.1
    stamp: str = "header"
    time: str | None = None
    time_unit: str = "s"
    min_samples: int = 20


@dataclasses.dataclass(frozen=True)
class CutSpec:
    """How a log is cut into digs (after splitting at gaps).

    Attributes:
        mode: one of :data:`CUT_MODES`: ``none`` (whole log), ``time``
            (``ranges``), ``below_ground`` (while the bucket edge is below the
            ground line), ``signal`` (while ``signal`` is above ``above`` /
            below ``below``).
        ranges: ``((start, end), ...)`` s from the log's first stamp.
        signal, above, below: the signal (SI units) and threshold of ``signal`` mode.
        pad_s: time kept before and after each detected run, s.
        min_duration_s: detected runs shorter than this are dropped, s.
    """

    mode: str = "none"
    ranges: tuple[tuple[float, float], ...] = ()
    signal: str | None = None
    above: float | None = None
    below: float | None = None
    pad_s: float = 0.5
    min_duration_s: float = 1.0


@dataclasses.dataclass(frozen=True)
class LogMapping:
    """A parsed mapping file.

    Attributes:
        path: the file.
        machine: preset name or absolute machine-file path.
        ground_height: z0 of the ground line, m.
        notes: sidecar notes.
        sidecar: further sidecar keys.
        clock: :class:`ClockSpec`.
        cut: :class:`CutSpec`.
        signals: name -> :class:`SignalSpec`, in file order.
    """

    path: Path
    machine: str
    ground_height: float
    notes: str
    sidecar: dict[str, Any]
    clock: ClockSpec
    cut: CutSpec
    signals: dict[str, SignalSpec]

    def joint_source(self, joint: str) -> str:
        """Where ``joint`` (theta2..4) comes from: one of :data:`ANGLE_SOURCES`."""
        return self.signals[joint].source

    def machine_needed(self) -> bool:
        """Whether the conversions need the machine (strokes, or cutting by the edge height)."""
        return any(self.signals[j].source == "stroke" for j in _JOINTS) or self.cut.mode == "below_ground"


# ----------------------------------------------------------------------------- parsing


def _number(tbl, key, where, default=None, positive=False, integer=False):
    if key not in tbl:
        return default
    v = tbl[key]
    ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
    if integer:
        ok = ok and isinstance(v, int)
    if not ok or (positive and not v > 0):
        kind = "a positive integer" if integer else ("a positive number" if positive else "a finite number")
        raise MappingError(f"{where}.{key}: must be {kind}, got {v!r}")
    return v


def _string(tbl, key, where, default=None, choices=None):
    if key not in tbl:
        return default
    v = tbl[key]
    if not isinstance(v, str) or not v:
        raise MappingError(f"{where}.{key}: must be a non-empty string, got {v!r}")
    if choices is not None and v not in choices:
        raise MappingError(f"{where}.{key}: {v!r} is not one of {', '.join(choices)}")
    return v


def _table(doc, key, where, required=False) -> dict:
    if key not in doc:
        if required:
            raise MappingError(f"{where}: missing table [{key}]")
        return {}
    v = doc[key]
    if not isinstance(v, dict):
        raise MappingError(f"{where}: [{key}] must be a table")
    return v


def _unknown(tbl, allowed, where):
    bad = sorted(set(tbl) - set(allowed))
    if bad:
        raise MappingError(f"{where}: unknown key {bad[0]!r} (allowed: {', '.join(sorted(allowed))})")


def _signal(name: str, tbl: dict, where: str) -> SignalSpec:
    if not isinstance(tbl, dict):
        raise MappingError(f"{where}: must be a table")
    _unknown(tbl, _SIGNAL_KEYS, where)
    addresses = [k for k in ("topic", "dataset", "column") if k in tbl]
    if not addresses:
        raise MappingError(f"{where}: give topic (ROS/MCAP), dataset (HDF5) or column (CSV)")
    if "name" in tbl and "index" in tbl:
        raise MappingError(f"{where}: give name or index, not both")
    element = _string(tbl, "name", where)
    if element is None and "index" in tbl:
        element = _number(tbl, "index", where, integer=True)
        if element < 0:
            raise MappingError(f"{where}.index: must be >= 0, got {element}")
    unit = tbl.get("unit", "1")
    if unit not in UNITS:
        raise MappingError(f"{where}.unit: cannot convert {unit!r} (known units: {', '.join(UNITS)})")
    source = _string(tbl, "from", where, "angle", ANGLE_SOURCES)
    if source != "angle" and name not in _JOINTS:
        raise MappingError(f"{where}.from: only the joint angles {', '.join(_JOINTS)} may come from a stroke or inclination")
    need = {"angle": _DIMENSION.get(name), "stroke": "length", "inclination": "angle"}[source]
    if need is not None and UNITS[unit][0] != need:
        what = {"stroke": "a ram length", "inclination": "an inclination"}.get(source, name)
        raise MappingError(f"{where}.unit: {what} needs a unit of {need.replace('_', ' ')}, got {unit!r} "
                           f"({UNITS[unit][0].replace('_', ' ')})")
    sign = _number(tbl, "sign", where, 1.0)
    if sign not in (1, -1):
        raise MappingError(f"{where}.sign: must be 1 or -1, got {sign!r}")
    hold = tbl.get("hold", False)
    if not isinstance(hold, bool):
        raise MappingError(f"{where}.hold: must be true or false, got {hold!r}")
    if hold and name in _DIMENSION:
        raise MappingError(f"{where}.hold: {name} is a measured signal (interpolated); hold is for commands")
    return SignalSpec(
        name=name, topic=_string(tbl, "topic", where), dataset=_string(tbl, "dataset", where),
        column=_string(tbl, "column", where), field=_string(tbl, "field", where), element=element, unit=unit,
        offset=float(_number(tbl, "offset", where, 0.0)), sign=float(sign), hold=hold, source=source,
        time=_string(tbl, "time", where), stamp=_string(tbl, "stamp", where, None, ("header", "log")),
        max_gap_s=_number(tbl, "max_gap_s", where, None, positive=True),
        description=str(tbl.get("description", "")),
    )


def _check_groups(signals: dict[str, SignalSpec], where: str) -> None:
    for j in _JOINTS:
        if j not in signals:
            raise MappingError(f"{where}: missing [signals.{j}] (the three joint angles are required)")
    groups = [
        tuple(f"{j}_dot" for j in _JOINTS), tuple(f"F_{r}" for r in ("boom", "arm", "bucket")),
        tuple(f"p_{s}_{r}" for r in ("boom", "arm", "bucket") for s in ("head", "rod")),
        tuple(f"L_{r}" for r in ("boom", "arm", "bucket")), ("F_tip_x", "F_tip_z"),
    ]
    for g in groups:
        present = [n for n in g if n in signals]
        if present and len(present) != len(g):
            missing = [n for n in g if n not in signals]
            raise MappingError(f"{where}: missing [signals.{missing[0]}] (the group {', '.join(g)} is all or nothing)")
    if not any(n in signals for n in ("F_boom", "p_head_boom")):
        raise MappingError(f"{where}: map the ram forces F_boom, F_arm, F_bucket or the six chamber pressures "
                           "p_head_boom ... p_rod_bucket")
    for j in _JOINTS:
        if signals[j].source == "stroke" and _RAM_OF_JOINT[j] in signals:
            raise MappingError(f"{where}: {j} comes from a stroke and {_RAM_OF_JOINT[j]} is mapped too: map the ram length once")


def load_mapping(path: str | os.PathLike, *, rate_hz: float | None = None) -> LogMapping:
    """Read and check a mapping file; ``rate_hz`` overrides ``[clock] rate_hz``.

    Raises :class:`MappingError` (file and key named) for a file that is not
    TOML, unknown keys, a unit that cannot be converted or has the wrong
    dimension for its signal, missing joint angles or ram loads, incomplete
    column groups.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MappingError(f"{path}: no such mapping file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MappingError(f"{path}: not a TOML file: {exc}") from None
    where = str(path)
    _unknown(doc, {"record", "clock", "cut", "signals"}, where)
    rec = _table(doc, "record", where, required=True)
    _unknown(rec, {"machine", "ground_height", "notes", "sidecar"}, f"{where}: [record]")
    machine = _string(rec, "machine", f"{where}: record", "koivo1996")
    from exdyn_jax.machine import PRESETS

    if machine not in PRESETS:
        mp = Path(machine)
        mp = mp if mp.is_absolute() else path.parent / mp
        if not mp.is_file():
            raise MappingError(f"{where}: record.machine {machine!r}: not a preset ({', '.join(PRESETS)}) and no such file")
        machine = str(mp.resolve())
    if "ground_height" not in rec:
        raise MappingError(f"{where}: record.ground_height: missing (z0 of the ground line, m)")
    ground = float(_number(rec, "ground_height", f"{where}: record"))
    sidecar = _table(rec, "sidecar", f"{where}: [record]")
    reserved = sorted(set(sidecar) & _RESERVED_SIDECAR_KEYS)
    if reserved:
        raise MappingError(f"{where}: record.sidecar.{reserved[0]}: the import writes this key itself"
                           + (" (give it in [record])" if reserved[0] in ("machine", "ground_height", "notes") else ""))
    clk = _table(doc, "clock", where)
    w = f"{where}: clock"
    _unknown(clk, {f.name for f in dataclasses.fields(ClockSpec)}, w)
    time_unit = _string(clk, "time_unit", w, "s")
    if time_unit not in UNITS or UNITS[time_unit][0] != "time":
        raise MappingError(f"{w}.time_unit: must be a unit of time (s, ms, us, ns), got {time_unit!r}")
    clock = ClockSpec(
        rate_hz=rate_hz if rate_hz is not None else _number(clk, "rate_hz", w, None, positive=True),
        max_gap_s=float(_number(clk, "max_gap_s", w, 0.1, positive=True)),
        stamp=_string(clk, "stamp", w, "header", ("header", "log")), time=_string(clk, "time", w),
        time_unit=time_unit, min_samples=int(_number(clk, "min_samples", w, 20, positive=True, integer=True)),
    )
    ct = _table(doc, "cut", where)
    w = f"{where}: cut"
    _unknown(ct, {"by", "ranges", "signal", "above", "below", "pad_s", "min_duration_s"}, w)
    mode = _string(ct, "by", w, "time" if "ranges" in ct else "none", CUT_MODES)
    ranges: list[tuple[float, float]] = []
    if mode == "time":
        raw = ct.get("ranges")
        if not isinstance(raw, list) or not raw:
            raise MappingError(f"{w}.ranges: give a list of [start, end] pairs in s, e.g. [[10, 25], [40, 55]]")
        for k, pair in enumerate(raw):
            if (not isinstance(pair, list) or len(pair) != 2
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in pair)
                    or not pair[0] < pair[1]):
                raise MappingError(f"{w}.ranges[{k}]: must be [start, end] in s with start < end, got {pair!r}")
            ranges.append((float(pair[0]), float(pair[1])))
    signal = _string(ct, "signal", w)
    above, below = _number(ct, "above", w), _number(ct, "below", w)
    if mode == "signal" and (signal is None or (above is None) == (below is None)):
        raise MappingError(f"{w}: by = \"signal\" needs signal = NAME and one of above = X or below = X (SI units)")
    cut = CutSpec(mode=mode, ranges=tuple(ranges), signal=signal, above=above, below=below,
                  pad_s=float(_number(ct, "pad_s", w, 0.5)), min_duration_s=float(_number(ct, "min_duration_s", w, 1.0)))
    sig_tbl = _table(doc, "signals", where, required=True)
    signals = {name: _signal(name, tbl, f"{where}: signals.{name}") for name, tbl in sig_tbl.items()}
    _check_groups(signals, where)
    if mode == "signal" and signal not in signals:
        raise MappingError(f"{where}: cut.signal {signal!r}: no such signal in [signals]")
    return LogMapping(path=path, machine=machine, ground_height=ground, notes=str(rec.get("notes", "")),
                   sidecar=dict(sidecar), clock=clock, cut=cut, signals=signals)
