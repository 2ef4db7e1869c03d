"""Readers: the mapped signals of one log file as time series.

Formats, recognised by the path:

* ``*.mcap``: MCAP files (:mod:`mcap`), ROS 2 (CDR) or ROS 1 messages; the
  message definitions come from the file's schemas and register with rosbags'
  type system. ROS 2 messages of a repeating layout are decoded a chunk at a
  time (:mod:`~identification.log_import.cdr_batch`), the others one by one by
  rosbags' deserializer (see ``docs/benchmarks.md``).
* a folder with ``metadata.yaml`` or a ``*.db3`` file: ROS 2 bags; ``*.bag``:
  ROS 1 bags (both through :class:`rosbags.highlevel.AnyReader`).
* ``*.h5`` / ``*.hdf5`` / ``*.hdf``: HDF5 (:mod:`h5py`): a dataset per signal
  (1-D, a column of a 2-D dataset, or a field of a compound dataset) with a
  time dataset.
* ``*.csv``: CSV with its own column names; an empty cell is "no sample" (so
  one file may hold signals at several rates).

Every reader returns a :class:`Series` per mapped signal: the stamps in s from
the file's first stamp, the raw values (in the mapping's unit, not yet
converted), and for ROS messages the log (receive) time too, which the clock
checks compare with the header stamps. A missing topic, field, dataset or
column, or a NaN, is a :class:`LogReadError` naming the file and the signal's
address before anything is written.
"""

from __future__ import annotations

import csv
import dataclasses
import os
import struct
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from identification.log_import.mapping import UNITS, ClockSpec, SignalSpec

__all__ = ["LOGS_EXTRA", "FORMATS", "LogReadError", "Series", "detect_format", "missing_extra", "read_log"]

#: The optional dependency group that holds the readers.
LOGS_EXTRA = "logs"
#: format -> the modules it needs.
FORMATS = {"mcap": ("mcap", "rosbags"), "ros2": ("rosbags",), "ros1": ("rosbags",), "hdf5": ("h5py",), "csv": ()}


class LogReadError(ValueError):
    """A log lacks a mapped signal or holds a bad value; names file and address."""


@dataclasses.dataclass(frozen=True)
class Series:
    """One signal as logged.

    Attributes:
        t: ``(n,)`` s from the file's time origin, in message order (not yet sorted).
        values: ``(n,)`` raw values in the mapping's unit.
        log_t: ``(n,)`` receive (log) time, s from the same origin, or ``None``.
        origin: the file's time origin (s since the epoch for ROS logs and
            MCAP, else the time column's own zero).
    """

    t: np.ndarray
    values: np.ndarray
    log_t: np.ndarray | None
    origin: float


def detect_format(path: str | os.PathLike) -> str | None:
    """The format of ``path`` (a key of :data:`FORMATS`), or ``None``."""
    p = Path(path)
    if p.is_dir():
        return "ros2" if (p / "metadata.yaml").is_file() or any(p.glob("*.db3")) else None
    suffix = p.suffix.lower()
    return {".mcap": "mcap", ".db3": "ros2", ".bag": "ros1", ".h5": "hdf5", ".hdf5": "hdf5", ".hdf": "hdf5",
            ".csv": "csv"}.get(suffix)


def missing_extra(fmt: str) -> str | None:
    """The first module ``fmt`` needs that is not installed, else ``None``."""
    import importlib.util

    for mod in FORMATS[fmt]:
        if importlib.util.find_spec(mod) is None:
            return mod
    return None


# ----------------------------------------------------------------------------- messages


def _attr_path(msg, path: str):
    obj = msg
    for part in path.split("."):
        if not hasattr(obj, part):
            raise AttributeError(part)
        obj = getattr(obj, part)
    return obj


class _FieldGetter:
    """Extract one signal's raw value from a decoded message (rosbags object).

    ``element`` by name looks the name up in the ``name`` list beside the
    field (the JointState convention), remembering the index per name list.
    A message without that name holds no sample of the signal (``None``):
    several publishers may share a ``/joint_states`` topic, each with its own
    joints. :attr:`names_seen` keeps the name lists, for the error when no
    message has the name.
    """

    def __init__(self, spec: SignalSpec, where: Callable[[str], str]):
        self.spec, self.where = spec, where
        self.field = spec.field or "data"
        parent, _, _ = self.field.rpartition(".")
        self.names_path = f"{parent}.name" if parent else "name"
        self._index_of: dict[tuple, int | None] = {}
        self.names_seen: set[tuple] = set()

    def __call__(self, msg) -> float | None:
        spec = self.spec
        try:
            v = _attr_path(msg, self.field)
        except AttributeError as exc:
            raise LogReadError(self.where(f"no field {exc.args[0]!r} in {getattr(msg, '__msgtype__', 'the message')}")) from None
        el = spec.element
        if isinstance(el, str):
            try:
                names = tuple(_attr_path(msg, self.names_path))
            except AttributeError:
                raise LogReadError(self.where(f"name = {el!r} needs a {self.names_path!r} list beside the field")) from None
            if names not in self._index_of:
                self.names_seen.add(names)
                self._index_of[names] = names.index(el) if el in names else None
            el = self._index_of[names]
            if el is None:
                return None
        if el is not None:
            try:
                v = v[el]
            except (IndexError, TypeError):
                n = len(v) if hasattr(v, "__len__") else 0
                raise LogReadError(self.where(f"element {spec.element!r} out of range (the field has {n} values)")) from None
        elif hasattr(v, "__len__"):
            raise LogReadError(self.where(f"the field is an array of {len(v)} values: give index = K or name = NAME"))
        try:
            return float(v)
        except (TypeError, ValueError):
            raise LogReadError(self.where(f"not a number: {type(v).__name__}")) from None


def _stamp_ns(msg) -> int | None:
    header = getattr(msg, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return None
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class _Samples:
    """One signal's samples as they are decoded, batch by batch or one by one,
    with the message's position in the file (the message order, which the
    clock checks need, survives batches decoded out of file order)."""

    def __init__(self):
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.one: tuple[list, list, list, list] = ([], [], [], [])

    def add_batch(self, order, stamp_ns, log_ns, values) -> None:
        self.parts.append((np.asarray(order, np.int64), np.asarray(stamp_ns, np.int64), np.asarray(log_ns, np.int64),
                           np.asarray(values, np.float64)))

    def add_one(self, order: int, stamp_ns: int, log_ns: int, value: float) -> None:
        for lst, v in zip(self.one, (order, stamp_ns, log_ns, value)):
            lst.append(v)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        parts = self.parts + ([tuple(np.asarray(x) for x in self.one)] if self.one[0] else [])
        if not parts:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        order, stamp, log, val = (np.concatenate([p[i] for p in parts]) for i in range(4))
        k = np.argsort(order, kind="stable")
        return stamp[k].astype(np.int64), log[k].astype(np.int64), val[k].astype(np.float64)


def _series_from_samples(path: Path, specs: Sequence[SignalSpec], samples: dict[str, _Samples],
                         decoders) -> dict[str, Series]:
    arrays = {s.name: samples[s.name].arrays() for s in specs}
    names_seen: dict[str, set] = {}
    for dec in decoders:
        for s, get in zip(dec.specs, dec.getters):
            names_seen.setdefault(s.name, set()).update(get.names_seen)
    for s in specs:
        if arrays[s.name][0].size == 0:
            if names_seen.get(s.name):
                seen = sorted({n for names in names_seen[s.name] for n in names})
                raise LogReadError(f"{path}: signal {s.name} ({s.where}): no message has an element named "
                                   f"{s.element!r} (names: {', '.join(seen) or 'none'})")
            raise LogReadError(f"{path}: signal {s.name} ({s.where}): no messages on this topic")
    origin_ns = min(int(a[0].min()) for a in arrays.values())
    out = {}
    for s in specs:
        stamp, log, val = arrays[s.name]
        out[s.name] = Series(t=(stamp - origin_ns) * 1e-9, values=val, log_t=(log - origin_ns) * 1e-9,
                             origin=origin_ns * 1e-9)
    return out


class _TopicDecoder:
    """The signals of one topic from its messages, one message at a time
    (the library's deserializer) or, for ROS 2 messages, a batch at a time
    (:mod:`identification.log_import.cdr_batch`)."""

    def __init__(self, path: Path, specs: list[SignalSpec], clock: ClockSpec, samples: dict[str, _Samples],
                 deserialize, typestore=None, msgtype: str | None = None):
        self.path, self.specs, self.clock, self.samples = path, specs, clock, samples
        self.deserialize, self.typestore, self.msgtype = deserialize, typestore, msgtype
        self.getters = [_FieldGetter(s, lambda m, s=s: f"{path}: signal {s.name} ({s.where}): {m}") for s in specs]
        self.use_header = [(s.stamp or clock.stamp) == "header" for s in specs]
        self.layouts: dict[int, object] = {}  # payload size -> layout and leaf paths, or None

    def one(self, order: int, log_ns: int, data) -> None:
        msg = self.deserialize(data)
        header_ns = _stamp_ns(msg)
        for s, get, use_header in zip(self.specs, self.getters, self.use_header):
            value = get(msg)
            if value is not None:
                self.samples[s.name].add_one(order, header_ns if use_header and header_ns is not None else log_ns,
                                             log_ns, value)

    def _plan(self, payload: bytes):
        """A layout for messages of this payload's size with the leaf path of every
        signal, checked against the library's decoding of ``payload``; else None."""
        from identification.log_import.cdr_batch import message_layout, same_layout

        layout = message_layout(self.typestore, self.msgtype, payload)
        if layout is None or not same_layout(layout, self.deserialize(payload), payload):
            return None
        paths: list[str | None] = []
        for s, get in zip(self.specs, self.getters):
            field = s.field or "data"
            el = s.element
            if isinstance(el, str):
                parent, _, _ = field.rpartition(".")
                prefix = f"{parent}.name" if parent else "name"
                if prefix not in layout.lengths:
                    return None  # the one-by-one path names the error
                names = tuple(layout.strings.get(f"{prefix}[{i}]") for i in range(layout.lengths[prefix]))
                get.names_seen.add(names)
                if el not in names:
                    paths.append(None)  # these messages hold no sample of this signal
                    continue
                el = names.index(el)
            leaf = field if el is None else f"{field}[{el}]"
            if leaf not in layout.leaves:
                return None
            paths.append(leaf)
        stamp = ("header.stamp.sec", "header.stamp.nanosec")
        has_stamp = all(p in layout.leaves for p in stamp)
        return layout, paths, has_stamp

    def batch(self, buffer: np.ndarray, order: np.ndarray, log_ns: np.ndarray, offsets: np.ndarray,
              sizes: np.ndarray, raw: bytes) -> None:
        """Messages at ``offsets`` (with ``sizes`` bytes) of ``buffer`` (``raw`` as uint8)."""
        from identification.log_import.cdr_batch import decode_batch, field_values

        for size in np.unique(sizes):
            sel = np.flatnonzero(sizes == size)
            first = int(offsets[sel[0]])
            if int(size) not in self.layouts:
                self.layouts[int(size)] = self._plan(raw[first:first + int(size)])
            plan = self.layouts[int(size)]
            if plan is None:
                for k in sel:
                    self.one(int(order[k]), int(log_ns[k]), raw[int(offsets[k]):int(offsets[k] + size)])
                continue
            layout, paths, has_stamp = plan
            rows, ok = decode_batch(buffer, offsets[sel], layout)
            good = sel[ok]
            if good.size:
                rows_ok = rows[ok]
                header_ns = None
                if has_stamp:
                    header_ns = (field_values(rows_ok, layout, "header.stamp.sec").astype(np.int64) * 1_000_000_000
                                 + field_values(rows_ok, layout, "header.stamp.nanosec").astype(np.int64))
                for s, leaf, use_header in zip(self.specs, paths, self.use_header):
                    if leaf is None:
                        continue
                    stamps = header_ns if use_header and header_ns is not None else log_ns[good]
                    self.samples[s.name].add_batch(order[good], stamps, log_ns[good], field_values(rows_ok, layout, leaf))
            for k in sel[~ok]:  # another layout of the same size (other names, other lengths)
                self.one(int(order[k]), int(log_ns[k]), raw[int(offsets[k]):int(offsets[k] + size)])


def _progress(progress, total, desc, unit="msg"):
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, unit_scale=True, leave=False, mininterval=0.5, delay=1.0)


def _check_topics(path: Path, specs: Sequence[SignalSpec], available: dict[str, str]) -> None:
    for s in specs:
        if s.topic is None:
            raise LogReadError(f"{path}: signal {s.name}: no topic in the mapping (this log is a ROS/MCAP log; "
                               f"the mapping gives {s.where})")
        if s.topic not in available:
            raise LogReadError(f"{path}: signal {s.name} ({s.where}): no such topic (topics: {', '.join(sorted(available))})")


_RECORD = struct.Struct("<BQ")  # MCAP record: opcode, content length
_MESSAGE = struct.Struct("<HIQQ")  # MCAP message: channel id, sequence, log time, publish time
_MESSAGE_OPCODE = 0x05


def _read_mcap(path: Path, specs, clock, progress) -> dict[str, Series]:
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, get_chunk_data_stream
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.EMPTY)
    samples = {s.name: _Samples() for s in specs}
    with path.open("rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception as exc:  # the mcap package's own errors for a damaged file
            raise LogReadError(f"{path}: cannot read the MCAP file: {exc}") from None
        if summary is None:
            raise LogReadError(f"{path}: an MCAP file without a summary section (unfinished recording?)")
        channels, schemas = summary.channels, summary.schemas
        available = {c.topic: schemas[c.schema_id].name if c.schema_id in schemas else "" for c in channels.values()}
        _check_topics(path, specs, available)
        decoders: dict[int, _TopicDecoder] = {}
        for c in channels.values():
            on_topic = [s for s in specs if s.topic == c.topic]
            if not on_topic:
                continue
            schema = schemas.get(c.schema_id)
            if schema is None or schema.encoding not in ("ros2msg", "ros1msg"):
                raise LogReadError(f"{path}: topic {c.topic}: schema encoding "
                                   f"{getattr(schema, 'encoding', 'none')!r} (this reader decodes ROS 1 and ROS 2 messages)")
            msgtype = schema.name if "/msg/" in schema.name else schema.name.replace("/", "/msg/", 1)
            typestore.register(get_types_from_msg(schema.data.decode(), msgtype))
            if c.message_encoding == "cdr":
                dec = (lambda data, mt=msgtype: typestore.deserialize_cdr(bytes(data), mt))
            elif c.message_encoding == "ros1":
                dec = (lambda data, mt=msgtype: typestore.deserialize_ros1(bytes(data), mt))
            else:
                raise LogReadError(f"{path}: topic {c.topic}: message encoding {c.message_encoding!r} (expected cdr or ros1)")
            decoders[c.id] = _TopicDecoder(path, on_topic, clock, samples, dec,
                                           typestore if c.message_encoding == "cdr" else None, msgtype)
        batchable = {cid for cid, d in decoders.items() if d.typestore is not None}
        fh.seek(0)
        bar = _progress(progress, fh.seek(0, 2) or None, f"reading {path.name}", unit="B")
        fh.seek(0)
        order_base = 0
        chunk_indexes = sorted(summary.chunk_indexes, key=lambda ci: ci.chunk_start_offset)
        if chunk_indexes:
            # straight to the chunks that hold a wanted channel: reading the file
            # as a stream parses every message index entry too, in Python, which
            # cost more than decoding the messages
            for ci in chunk_indexes:
                if bar is not None:
                    bar.update(ci.chunk_length)
                if not any(cid in decoders for cid in ci.message_index_offsets):
                    continue
                fh.seek(ci.chunk_start_offset + _RECORD.size)
                stream, n = get_chunk_data_stream(Chunk.read(ReadDataStream(fh)))
                _mcap_chunk(stream.read(n), decoders, batchable, order_base)
                order_base += 1 << 40  # positions within a chunk stay below this
        else:  # an unchunked file: its records in file order
            for record in StreamReader(fh, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    stream, n = get_chunk_data_stream(record)
                    _mcap_chunk(stream.read(n), decoders, batchable, order_base)
                    order_base += 1 << 40
                elif isinstance(record, Message) and record.channel_id in decoders:
                    decoders[record.channel_id].one(order_base, record.log_time, record.data)
                    order_base += 1
        if bar is not None:
            bar.close()
    return _series_from_samples(path, specs, samples, decoders.values())


def _mcap_chunk(raw: bytes, decoders: dict, batchable: set, order_base: int) -> None:
    """The message records of one decompressed MCAP chunk, by channel."""
    cids, logs, offsets, sizes = [], [], [], []
    pos, end = 0, len(raw)
    record, message = _RECORD.unpack_from, _MESSAGE.unpack_from
    while pos < end:
        opcode, length = record(raw, pos)
        pos += 9
        if opcode == _MESSAGE_OPCODE:
            cid, _seq, log_ns, _pub = message(raw, pos)
            if cid in decoders:
                cids.append(cid)
                logs.append(log_ns)
                offsets.append(pos + _MESSAGE.size)
                sizes.append(length - _MESSAGE.size)
        pos += length
    if not cids:
        return
    cids_a, logs_a = np.asarray(cids), np.asarray(logs, np.int64)
    offsets_a, sizes_a = np.asarray(offsets, np.int64), np.asarray(sizes, np.int64)
    order = order_base + offsets_a
    buffer = np.frombuffer(raw, np.uint8)
    for cid in np.unique(cids_a):
        sel = np.flatnonzero(cids_a == cid)
        dec = decoders[int(cid)]
        if int(cid) in batchable:
            dec.batch(buffer, order[sel], logs_a[sel], offsets_a[sel], sizes_a[sel], raw)
        else:
            for k in sel:
                dec.one(int(order[k]), int(logs_a[k]), raw[int(offsets_a[k]):int(offsets_a[k] + sizes_a[k])])


def _read_rosbag(path: Path, specs, clock, progress) -> dict[str, Series]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own errors for unreadable bags
        raise LogReadError(f"{path}: cannot open the bag: {exc}") from None
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        _check_topics(path, specs, available)
        samples = {s.name: _Samples() for s in specs}
        decoders = {}
        for c in reader.connections:
            on_topic = [s for s in specs if s.topic == c.topic]
            if on_topic:
                decoders[c.id] = _TopicDecoder(path, on_topic, clock, samples,
                                               lambda raw, mt=c.msgtype: reader.deserialize(raw, mt))
        conns = [c for c in reader.connections if c.id in decoders]
        bar = _progress(progress, sum(c.msgcount for c in conns) or None, f"reading {path.name}")
        for k, (conn, log_ns, raw) in enumerate(reader.messages(connections=conns)):
            decoders[conn.id].one(k, log_ns, raw)
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        return _series_from_samples(path, specs, samples, decoders.values())
    finally:
        reader.close()


# ----------------------------------------------------------------------------- tables


def _check_values(path: Path, s: SignalSpec, t: np.ndarray, v: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise LogReadError(f"{path}: signal {s.name} ({s.where}): not finite at t = {t[bad[0]]:.6g} s "
                           f"({bad.size} of {v.size} samples)")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LogReadError(f"{path}: signal {s.name}: time not finite at sample {bad[0]}")


def _read_hdf5(path: Path, specs, clock, progress) -> dict[str, Series]:
    import h5py

    out = {}
    with h5py.File(path, "r") as f:
        for s in specs:
            if s.dataset is None:
                raise LogReadError(f"{path}: signal {s.name}: no dataset in the mapping (this log is HDF5; the mapping gives {s.where})")
            time_name = s.time or clock.time
            if time_name is None:
                raise LogReadError(f"{path}: signal {s.name}: give the time dataset ([clock] time or time in the signal)")
            for name in (s.dataset, time_name):
                if name not in f or not isinstance(f[name], h5py.Dataset):
                    raise LogReadError(f"{path}: signal {s.name} ({s.where}): no such dataset {name!r}")
            ds = f[s.dataset]
            data = ds[()]
            if s.field is not None:
                if data.dtype.names is None or s.field not in data.dtype.names:
                    raise LogReadError(f"{path}: signal {s.name} ({s.where}): no field {s.field!r} in the dataset "
                                       f"(fields: {', '.join(data.dtype.names or ()) or 'none'})")
                data = data[s.field]
            if isinstance(s.element, str):
                raise LogReadError(f"{path}: signal {s.name} ({s.where}): HDF5 columns are selected by index, not name")
            if data.ndim == 2:
                if s.element is None:
                    raise LogReadError(f"{path}: signal {s.name} ({s.where}): a 2-D dataset of {data.shape[1]} columns: give index = K")
                if not s.element < data.shape[1]:
                    raise LogReadError(f"{path}: signal {s.name} ({s.where}): index {s.element} out of range ({data.shape[1]} columns)")
                data = data[:, s.element]
            elif data.ndim != 1:
                raise LogReadError(f"{path}: signal {s.name} ({s.where}): expected a 1-D or 2-D dataset, got shape {data.shape}")
            t_raw = f[time_name][()]
            if t_raw.dtype.names is not None or t_raw.ndim != 1:
                raise LogReadError(f"{path}: signal {s.name} ({s.where}): time dataset {time_name!r} must be a 1-D array "
                                   f"of numbers (got {'a compound dataset' if t_raw.dtype.names else f'shape {t_raw.shape}'})")
            t = np.asarray(t_raw, dtype=np.float64) * UNITS[clock.time_unit][1]
            if t.shape[0] != data.shape[0]:
                raise LogReadError(f"{path}: signal {s.name} ({s.where}): {data.shape[0]} values but {t.shape[0]} "
                                   f"times in {time_name!r}")
            try:
                v = np.asarray(data, dtype=np.float64)
            except (TypeError, ValueError):
                raise LogReadError(f"{path}: signal {s.name} ({s.where}): not numeric ({data.dtype})") from None
            _check_values(path, s, t, v)
            out[s.name] = Series(t=t, values=v, log_t=None, origin=0.0)
    return _shift_origin(out)


def _shift_origin(series: dict[str, Series]) -> dict[str, Series]:
    origin = min(float(s.t.min()) for s in series.values() if s.t.size)
    return {k: dataclasses.replace(s, t=s.t - origin, origin=s.origin + origin) for k, s in series.items()}


def _read_csv(path: Path, specs, clock, progress) -> dict[str, Series]:
    for s in specs:
        if s.column is None:
            raise LogReadError(f"{path}: signal {s.name}: no column in the mapping (this log is CSV; the mapping gives {s.where})")
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise LogReadError(f"{path}: empty file") from None
        index = {h: j for j, h in enumerate(header)}
        for s in specs:
            for name in (s.column, s.time or clock.time or "t"):
                if name not in index:
                    raise LogReadError(f"{path}: signal {s.name} ({s.where}): no column {name!r} (header: {', '.join(header)})")
        # one pass, keeping only the mapped columns' cells (a rig's CSV may be large)
        wanted = {name: index[name] for s in specs for name in (s.column, s.time or clock.time or "t")}
        cells: dict[str, list[str]] = {name: [] for name in wanted}
        lines: list[int] = []
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            lines.append(line_no)
            for name, j in wanted.items():
                cells[name].append(row[j].strip() if j < len(row) else "")
    columns = {name: np.asarray(v, dtype=object) for name, v in cells.items()}
    line_of = np.asarray(lines)
    out = {}
    for s in specs:
        time_name = s.time or clock.time or "t"
        tc, vc = columns[time_name], columns[s.column]
        present = np.flatnonzero(vc != "")  # an empty cell: no sample of this signal in this row
        if not present.size:
            raise LogReadError(f"{path}: signal {s.name} ({s.where}): the column has no values")
        t, v = _numbers(path, tc[present], line_of[present], time_name), _numbers(path, vc[present], line_of[present], s.column)
        ta = t * UNITS[clock.time_unit][1]
        _check_values(path, s, ta, v)
        out[s.name] = Series(t=ta, values=v, log_t=None, origin=0.0)
    return _shift_origin(out)


def _numbers(path: Path, text: np.ndarray, lines: np.ndarray, column: str) -> np.ndarray:
    """CSV cells ``(n,)`` as float64; a cell that is not a number names its row."""
    try:
        return text.astype(np.float64)
    except ValueError:
        for cell, line in zip(text, lines):
            try:
                float(cell)
            except ValueError:
                raise LogReadError(f"{path}: row {line}, column {column!r}: not a number: {cell!r}") from None
        raise


_READERS = {"mcap": _read_mcap, "ros2": _read_rosbag, "ros1": _read_rosbag, "hdf5": _read_hdf5, "csv": _read_csv}


def read_log(path: str | os.PathLike, specs: Sequence[SignalSpec], clock: ClockSpec, *,
             progress: bool = False) -> dict[str, Series]:
    """The raw :class:`Series` of every spec from one log file.

    Args:
        path: the log (see the module docstring for the formats).
        specs: the mapped signals.
        clock: the mapping's clock (stamp choice, time column/dataset and unit).
        progress: show a progress bar while decoding messages.

    Raises:
        LogReadError: unknown format, missing topic/field/dataset/column, NaN.
    """
    path = Path(path)
    fmt = detect_format(path)
    if fmt is None:
        raise LogReadError(f"{path}: unknown log format (expected .mcap, a ROS 2 bag folder or .db3, .bag, .h5/.hdf5, .csv)")
    out = _READERS[fmt](path, list(specs), clock, progress)
    for s in specs:
        if fmt in ("mcap", "ros1", "ros2"):
            _check_values(path, s, out[s.name].t, out[s.name].values)
    return out
