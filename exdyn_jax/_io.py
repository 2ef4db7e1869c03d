"""Atomic file writes (a reader never sees a half-written output) and strict-JSON values."""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

__all__ = ["atomic_write_bytes", "atomic_write_text", "current_umask", "json_safe", "write_folder"]


def current_umask() -> int:
    """The process umask (read without changing it for longer than a call)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and
    an ``os.replace``, so the file is either the old one or the complete new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp makes 0600; give the usual mode
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Text version of :func:`atomic_write_bytes` (UTF-8)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def write_folder(out: str | os.PathLike, writer: Callable[[Path], None]) -> list[str]:
    """Run ``writer(tmp_dir)`` on a temporary sibling of ``out``, then move the
    files into place: a rename of the whole folder when ``out`` does not exist,
    else an atomic ``os.replace`` per file. Returns the names written; when
    ``writer`` raises, nothing reaches ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        os.chmod(tmp, 0o777 & ~current_umask())
        writer(tmp)
        names = sorted(p.name for p in tmp.iterdir())
        try:
            if out.exists():
                raise FileExistsError
            os.rename(tmp, out)
        except OSError:
            out.mkdir(parents=True, exist_ok=True)
            for name in names:
                os.replace(tmp / name, out / name)
            tmp.rmdir()
        return names
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def json_safe(x):
    """Non-finite floats as None (strict JSON); tuples as lists."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
