"""Small machine logs for the import tests, written with each library's own writer.

A log is described neutrally as topics (:class:`Topic`): a message kind
(``joint_state``, ``multi`` for Float64MultiArray, ``float64``, ``named`` for
a message with named float fields), the header stamps and the values, and
optionally receive times that differ from the stamps. :func:`write_mcap`
(mcap + mcap-ros2-support), :func:`write_mcap_ros1` (mcap with rosbags' ROS 1
serializer), :func:`write_ros2_bag` and :func:`write_ros1_bag`
(rosbags writers), :func:`write_hdf5` (h5py) and :func:`write_csv` turn it into
a file.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

__all__ = ["EPOCH_NS", "MSGDEFS", "Topic", "message_dict", "write_csv", "write_hdf5", "write_mcap", "write_mcap_ros1", "write_ros1_bag", "write_ros2_bag"]

#: Stamps start here (a realistic wall-clock epoch), ns.
EPOCH_NS = 1_766_000_000_000_000_000

_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_SEP = "=" * 80 + "\n"
MSGDEFS = {
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
        + _SEP + "MSG: std_msgs/Header\n" + _HEADER + _SEP + "MSG: builtin_interfaces/Time\n" + _TIME),
    "std_msgs/msg/Float64MultiArray": (
        "std_msgs/MultiArrayLayout layout\nfloat64[] data\n" + _SEP + "MSG: std_msgs/MultiArrayLayout\n"
        "std_msgs/MultiArrayDimension[] dim\nuint32 data_offset\n" + _SEP + "MSG: std_msgs/MultiArrayDimension\n"
        "string label\nuint32 size\nuint32 stride\n"),
    "std_msgs/msg/Float64": "float64 data\n",
}
_KIND_TYPE = {"joint_state": "sensor_msgs/msg/JointState", "multi": "std_msgs/msg/Float64MultiArray",
              "float64": "std_msgs/msg/Float64"}


@dataclasses.dataclass
class Topic:
    """One topic: ``values`` ``(n, k)`` at ``stamps`` ``(n,)`` s from the epoch.

    ``names`` are the JointState names or the named message's fields;
    ``receive`` ``(n,)`` s the log times (default: the stamps).
    """

    name: str
    kind: str
    stamps: np.ndarray
    values: np.ndarray
    names: tuple[str, ...] = ()
    receive: np.ndarray | None = None

    def ns(self, t) -> list[int]:
        return [EPOCH_NS + int(round(x * 1e9)) for x in np.asarray(t)]


def _named_type(topic: Topic) -> tuple[str, str]:
    # a message with a header and named float64 fields (e.g. a pressure-sensor message)
    return "exdyn_test/msg/Pressures", "std_msgs/Header header\n" + "".join(f"float64 {n}\n" for n in topic.names) + \
        _SEP + "MSG: std_msgs/Header\n" + _HEADER + _SEP + "MSG: builtin_interfaces/Time\n" + _TIME


def message_dict(topic: Topic, k: int, ns: int) -> dict:
    """Message ``k`` of ``topic`` as mcap_ros2's writer takes it, stamped ``ns``."""
    stamp = {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}
    row = [float(x) for x in topic.values[k]]
    if topic.kind == "joint_state":
        return {"header": {"stamp": stamp, "frame_id": ""}, "name": list(topic.names), "position": row, "velocity": [],
                "effort": []}
    if topic.kind == "multi":
        return {"layout": {"dim": [], "data_offset": 0}, "data": row}
    if topic.kind == "float64":
        return {"data": row[0]}
    return {"header": {"stamp": stamp, "frame_id": ""}, **dict(zip(topic.names, row))}


def write_mcap_ros1(path: Path, topics: list[Topic]) -> Path:
    """An MCAP file with ROS 1 messages: mcap's writer, rosbags' ROS 1 serializer
    and message definitions, messages in receive-time order."""
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    events = []
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros1", library="exdyn tests")
        for topic in topics:
            mt = _KIND_TYPE[topic.kind]
            text, _md5 = ts.generate_msgdef(mt)
            schema = w.register_schema(name=mt.replace("/msg/", "/"), encoding="ros1msg", data=text.encode())
            channel = w.register_channel(topic=topic.name, message_encoding="ros1", schema_id=schema)
            stamps, recv = topic.ns(topic.stamps), topic.ns(topic.receive if topic.receive is not None else topic.stamps)
            for k in range(len(stamps)):
                data = ts.serialize_ros1(_rosbags_message(ts, topic, k, stamps[k], ros1=True), mt)
                events.append((recv[k], channel, data))
        events.sort(key=lambda e: e[0])
        for recv, channel, data in events:
            w.add_message(channel_id=channel, log_time=recv, publish_time=recv, data=bytes(data))
        w.finish()
    return path


def write_mcap(path: Path, topics: list[Topic]) -> Path:
    """An MCAP file with ROS 2 messages (mcap_ros2's writer), messages in receive-time order."""
    from mcap_ros2.writer import Writer

    events = []
    with open(path, "wb") as fh:
        w = Writer(fh)
        for topic in topics:
            mt, mdef = _named_type(topic) if topic.kind == "named" else (_KIND_TYPE[topic.kind], MSGDEFS[_KIND_TYPE[topic.kind]])
            schema = w.register_msgdef(mt, mdef)
            stamps, recv = topic.ns(topic.stamps), topic.ns(topic.receive if topic.receive is not None else topic.stamps)
            events += [(recv[k], topic.name, schema, message_dict(topic, k, stamps[k])) for k in range(len(stamps))]
        events.sort(key=lambda e: e[0])
        for recv, name, schema, msg in events:
            w.write_message(name, schema, msg, log_time=recv, publish_time=recv)
        w.finish()
    return path


def _rosbags_message(ts, topic: Topic, k: int, ns: int, ros1: bool):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    header = Header(seq=k, stamp=stamp, frame_id="") if ros1 else Header(stamp=stamp, frame_id="")
    row = np.asarray(topic.values[k], dtype=np.float64)
    if topic.kind == "joint_state":
        return ts.types["sensor_msgs/msg/JointState"](header=header, name=list(topic.names), position=row,
                                                      velocity=np.zeros(0), effort=np.zeros(0))
    if topic.kind == "multi":
        layout = ts.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return ts.types["std_msgs/msg/Float64MultiArray"](layout=layout, data=row)
    if topic.kind == "float64":
        return ts.types["std_msgs/msg/Float64"](data=float(row[0]))
    raise ValueError(f"the bag writers here do not write {topic.kind!r} messages")


def _write_bag(path: Path, topics: list[Topic], ros1: bool) -> Path:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import Writer

        writer = Writer(path, version=9)
    events = []
    with writer:
        for topic in topics:
            mt = _KIND_TYPE[topic.kind]
            conn = writer.add_connection(topic.name, mt, typestore=ts)
            stamps, recv = topic.ns(topic.stamps), topic.ns(topic.receive if topic.receive is not None else topic.stamps)
            for k in range(len(stamps)):
                msg = _rosbags_message(ts, topic, k, stamps[k], ros1)
                data = ts.serialize_ros1(msg, mt) if ros1 else ts.serialize_cdr(msg, mt)
                events.append((recv[k], conn, data))
        events.sort(key=lambda e: e[0])
        for recv, conn, data in events:
            writer.write(conn, recv, data)
    return path


def write_ros2_bag(path: Path, topics: list[Topic]) -> Path:
    """A ROS 2 bag folder (rosbags' rosbag2 writer, SQLite storage)."""
    return _write_bag(path, topics, ros1=False)


def write_ros1_bag(path: Path, topics: list[Topic]) -> Path:
    """A ROS 1 bag (rosbags' rosbag1 writer)."""
    return _write_bag(path, topics, ros1=True)


def write_hdf5(path: Path, topics: list[Topic]) -> Path:
    """HDF5: per topic a group with ``t`` (s from the log's start) and ``values`` ``(n, k)``."""
    import h5py

    with h5py.File(path, "w") as f:
        for topic in topics:
            g = f.create_group(topic.name.strip("/"))
            g.create_dataset("t", data=np.asarray(topic.stamps, dtype=np.float64))
            g.create_dataset("values", data=np.asarray(topic.values, dtype=np.float64))
    return path


def write_csv(path: Path, topics: list[Topic], time_column: str = "Time_ms") -> Path:
    """One CSV: a time column in ms and a column per topic value (``<topic>_<k>``),
    empty cells where a topic has no sample at a row's time."""
    rows: dict[float, dict[str, str]] = {}
    header = [time_column]
    for topic in topics:
        cols = [f"{topic.name.strip('/')}_{k}" for k in range(topic.values.shape[1])]
        header += cols
        for t, row in zip(topic.stamps, topic.values):
            key = round(float(t) * 1e3, 6)
            rows.setdefault(key, {}).update({c: repr(float(x)) for c, x in zip(cols, row)})
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for key in sorted(rows):
            w.writerow([repr(key)] + [rows[key].get(c, "") for c in header[1:]])
    return path
