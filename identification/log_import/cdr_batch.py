"""Batch decoding of ROS 2 (CDR) messages: one layout for many messages.

Decoding every message of an hour-long log one at a time costs more than the
rest of an import (rosbags' generated deserializers take some 10 us per
``JointState``; see ``docs/benchmarks.md``). But a topic's messages mostly
share one layout: the same joint names, the same array lengths, so the same
byte offset for each number. :func:`message_layout` walks one message along
its type definition from rosbags' type store (:attr:`Typestore.fielddefs`) and
finds the offset and type of every number in it; every other byte (lengths,
strings, padding, the encapsulation header) is *structural*. Messages of the
same size whose structural bytes equal the walked message's have the same
layout, and :func:`decode_batch` reads a field from all of them with one NumPy
view. A layout is used only after the walked message's numbers have been
checked against rosbags' own deserializer, so a walk that disagrees with the
library falls back to it.
"""

from __future__ import annotations

import dataclasses
import struct

import numpy as np

__all__ = ["MessageLayout", "decode_batch", "field_values", "message_layout", "same_layout"]

# rosbags' node types of a field definition
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4
_PRIMITIVES = {
    "bool": "u1", "byte": "u1", "char": "u1", "octet": "u1", "int8": "i1", "uint8": "u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "int64": "<i8", "uint64": "<u8", "float32": "<f4",
    "float64": "<f8",
}
_CDR_LE = b"\x00\x01"  # little-endian plain CDR


@dataclasses.dataclass(frozen=True)
class MessageLayout:
    """Where the numbers of one message are.

    Attributes:
        size: payload length, bytes (encapsulation header included).
        leaves: path (``"position[1]"``, ``"header.stamp.sec"``) -> ``(offset, dtype)``.
        strings: path -> text of every string (``"name[0]"`` -> ``"boom"``).
        lengths: path -> element count of every sequence.
        structural: ``(size,)`` bool, the bytes that are not numbers.
        reference: ``(size,)`` uint8, the walked message's bytes.
    """

    size: int
    leaves: dict[str, tuple[int, str]]
    strings: dict[str, str]
    lengths: dict[str, int]
    structural: np.ndarray
    reference: np.ndarray


class _Unsupported(Exception):
    pass


def message_layout(typestore, msgtype: str, payload: bytes) -> MessageLayout | None:
    """The layout of one CDR ``payload`` of ``msgtype``, or ``None`` where the
    walk cannot follow it (big-endian CDR, wide strings, unknown types)."""
    if payload[:2] != _CDR_LE:
        return None
    leaves: dict[str, tuple[int, str]] = {}
    strings: dict[str, str] = {}
    lengths: dict[str, int] = {}
    numeric = np.zeros(len(payload), bool)
    pos = 4

    def align(n: int) -> None:
        nonlocal pos
        pos += (-(pos - 4)) % n

    def u32() -> int:
        nonlocal pos
        align(4)
        (n,) = struct.unpack_from("<I", payload, pos)
        pos += 4
        return n

    def visit(nodetype: int, detail, path: str) -> None:
        nonlocal pos
        if nodetype == _BASE:
            name = detail[0]
            if name == "string":
                n = u32()
                strings[path] = payload[pos:pos + n - 1].decode("utf-8", "replace")
                pos += n
                return
            dt = _PRIMITIVES.get(name)
            if dt is None:
                raise _Unsupported(name)
            size = np.dtype(dt).itemsize
            align(size)
            leaves[path] = (pos, dt)
            numeric[pos:pos + size] = True
            pos += size
        elif nodetype == _NAME:
            walk(detail, path + ".")
        elif nodetype == _ARRAY:
            sub, count = detail
            for i in range(count):
                visit(*sub, f"{path}[{i}]")
        elif nodetype == _SEQUENCE:
            sub, _bound = detail
            n = u32()
            lengths[path] = n
            for i in range(n):
                visit(*sub, f"{path}[{i}]")
        else:
            raise _Unsupported(nodetype)

    def walk(typename: str, prefix: str) -> None:
        try:
            fields = typestore.fielddefs[typename][1]
        except KeyError:
            raise _Unsupported(typename) from None
        for name, (nodetype, detail) in fields:
            visit(nodetype, detail, f"{prefix}{name}")

    try:
        walk(msgtype, "")
    except (_Unsupported, struct.error, IndexError):
        return None
    if not 0 <= len(payload) - pos < 8:  # at most trailing padding
        return None
    return MessageLayout(size=len(payload), leaves=leaves, strings=strings, lengths=lengths, structural=~numeric,
                         reference=np.frombuffer(payload, np.uint8).copy())


def _value_at(msg, path: str):
    obj = msg
    for part in path.replace("]", "").replace("[", ".").split("."):
        obj = obj[int(part)] if part.isdigit() else getattr(obj, part)
    return obj


def same_layout(layout: MessageLayout, msg, payload: bytes) -> bool:
    """Whether ``layout``'s numbers read from ``payload`` equal ``msg`` (the
    library's decoding of the same payload) everywhere."""
    for path, (off, dt) in layout.leaves.items():
        try:
            ref = _value_at(msg, path)
        except (AttributeError, IndexError, TypeError):
            return False
        got = np.frombuffer(payload, dtype=dt, count=1, offset=off)[0]
        if not (got == ref or (np.isnan(got) and np.isnan(ref))):
            return False
    for path, text in layout.strings.items():
        try:
            if _value_at(msg, path) != text:
                return False
        except (AttributeError, IndexError, TypeError):
            return False
    return True


def decode_batch(buffer: np.ndarray, offsets: np.ndarray, layout: MessageLayout) -> tuple[np.ndarray, np.ndarray]:
    """The messages of ``layout.size`` bytes at ``offsets`` ``(n,)`` in ``buffer``
    (uint8) as a ``(n, size)`` byte matrix, and ``(n,)`` bool: which of them
    have ``layout`` (their structural bytes equal the walked message's)."""
    rows = buffer[offsets[:, None] + np.arange(layout.size)]
    ok = np.all(rows[:, layout.structural] == layout.reference[layout.structural], axis=1)
    return rows, ok


def field_values(rows: np.ndarray, layout: MessageLayout, path: str) -> np.ndarray:
    """The number at ``path`` of every row of a byte matrix, float64 ``(n,)``."""
    off, dt = layout.leaves[path]
    size = np.dtype(dt).itemsize
    return np.ascontiguousarray(rows[:, off:off + size]).view(dt)[:, 0].astype(np.float64)
