"""Result tables on disk: one file per finished chunk, written atomically.

A table is a ``dict`` of equal-length 1-D numpy columns. Files are Parquet when
``pyarrow`` is installed (``format="auto"``), CSV otherwise; both keep every
float exactly (CSV writes 17 significant digits). A run folder holds::

    manifest.json            what was asked (spec, n, seed, chunk, dtype, ...)
    chunks/chunk-000000.*    one file per chunk, written as soon as it is done

Every file goes through a temporary file and ``os.replace``
(:mod:`exdyn_jax.io`), so a chunk file that exists is complete: resuming only
needs to look for them.
"""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from exdyn_jax.io import atomic_write_bytes, atomic_write_text
from montecarlo.engine import FLAGS

FORMATS = ("auto", "parquet", "csv")
MANIFEST = "manifest.json"


def have_parquet() -> bool:
    """Whether ``pyarrow`` can be imported (Parquet output)."""
    try:
        import pyarrow
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_format(fmt: str) -> str:
    """``"parquet"`` or ``"csv"`` for a requested format (``auto``: Parquet if possible)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "auto":
        return "parquet" if have_parquet() else "csv"
    if fmt == "parquet" and not have_parquet():
        raise ValueError("format 'parquet' needs pyarrow (pip install pyarrow); use 'csv' or 'auto'")
    return fmt


def column_kinds(table: Mapping[str, np.ndarray]) -> dict[str, str]:
    """``{column: "int" | "float" | "bool" | "str"}``."""
    kinds = {}
    for k, v in table.items():
        a = np.asarray(v)
        if a.dtype == bool:
            kinds[k] = "bool"
        elif np.issubdtype(a.dtype, np.integer):
            kinds[k] = "int"
        elif np.issubdtype(a.dtype, np.floating):
            kinds[k] = "float"
        else:
            kinds[k] = "str"
    return kinds


def _csv_text(table: Mapping[str, np.ndarray]) -> str:
    kinds = column_kinds(table)
    cols = list(table)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    fmt = {
        "float": lambda x: repr(float(x)),
        "int": lambda x: str(int(x)),
        "bool": lambda x: "1" if x else "0",
        "str": str,
    }
    n = len(next(iter(table.values()))) if table else 0
    conv = [(fmt[kinds[c]], np.asarray(table[c])) for c in cols]
    for i in range(n):
        w.writerow([f(a[i]) for f, a in conv])
    return buf.getvalue()


def write_table(path: str | os.PathLike, table: Mapping[str, np.ndarray]) -> Path:
    """Write ``table`` atomically; the suffix (``.parquet`` or ``.csv``) picks the format."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        buf = io.BytesIO()
        pq.write_table(pa.table({k: np.asarray(v) for k, v in table.items()}), buf)
        return atomic_write_bytes(path, buf.getvalue())
    if path.suffix == ".csv":
        return atomic_write_text(path, _csv_text(table))
    raise ValueError(f"{path}: unknown table format (use .parquet or .csv)")


# the types of a result table's columns that are not float
RESULT_KINDS = {"sample": "int", "soil_class": "str", "model": "str", "actuator": "str", **{flag: "bool" for flag in FLAGS}}


def read_table(path: str | os.PathLike, kinds: Mapping[str, str] | None = None) -> dict[str, np.ndarray]:
    """Read a table written by :func:`write_table`. CSV columns are typed by
    ``kinds`` (default :data:`RESULT_KINDS`: the result tables' index, labels and
    flags); every other column is read as float."""
    path = Path(path)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        t = pq.read_table(path)
        out = {}
        for name in t.column_names:
            a = t.column(name).to_numpy(zero_copy_only=False)
            out[name] = a.astype(str) if a.dtype == object else a
        return out
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(header):
        col = [r[j] for r in body]
        kind = (RESULT_KINDS if kinds is None else kinds).get(name, "float")
        if kind == "str":
            out[name] = np.asarray(col, dtype=str)
        elif kind == "int":
            out[name] = np.asarray([int(x) for x in col], dtype=np.int64)
        elif kind == "bool":
            out[name] = np.asarray([x == "1" for x in col], dtype=bool)
        else:
            out[name] = np.asarray([float(x) for x in col], dtype=np.float64)
    return out


def concat_tables(tables: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Row-wise concatenation (same columns)."""
    if not tables:
        return {}
    return {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in tables[0]}


def chunk_path(out: str | os.PathLike, index: int, fmt: str) -> Path:
    """File of chunk ``index`` in run folder ``out``."""
    return Path(out) / "chunks" / f"chunk-{index:06d}.{fmt}"


def write_manifest(out: str | os.PathLike, manifest: Mapping[str, Any]) -> Path:
    return atomic_write_text(Path(out) / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def read_manifest(out: str | os.PathLike) -> dict[str, Any] | None:
    """The run folder's manifest, or ``None`` if it has none.

    Raises:
        ValueError: naming the file, when it is not a manifest this module wrote.
    """
    p = Path(out) / MANIFEST
    if not p.exists():
        return None
    try:
        manifest = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{p}: not a Monte-Carlo run manifest ({exc})") from None
    identity = manifest.get("identity") if isinstance(manifest, dict) else None
    fields = ("n", "seed", "chunk", "dtype", "format", "spec")
    if (not isinstance(identity, dict) or any(k not in identity for k in fields)
            or identity["format"] not in FORMATS[1:] or not isinstance(manifest.get("n_chunks"), int)):
        raise ValueError(f"{p}: not a Monte-Carlo run manifest (it needs identity.{', identity.'.join(fields)} and n_chunks)")
    return manifest


__all__ = [
    "FORMATS",
    "MANIFEST",
    "RESULT_KINDS",
    "chunk_path",
    "column_kinds",
    "concat_tables",
    "have_parquet",
    "read_manifest",
    "read_table",
    "resolve_format",
    "write_manifest",
    "write_table",
]
