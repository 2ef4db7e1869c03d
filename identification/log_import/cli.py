"""``exdyn import``: logs from real machines (MCAP, ROS bags, HDF5, CSV) into recorded digs.

Registered as a verb of the ``exdyn`` command (:mod:`exdyn_jax.cli`);
:func:`import_for_identify` is what ``exdyn identify --map`` runs first: the
import in memory, written into ``--out/imported`` once identify has checked
its other options.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

__all__ = ["DESCRIPTION", "IDENTIFY_FOLDER", "PendingImport", "add_parser", "import_for_identify", "run"]

DESCRIPTION = (
    "Turn logs from real machines into recorded digs (CSV + JSON sidecar, docs/recorded-dig-format.md)\n"
    "that 'exdyn identify' reads. LOG is an MCAP file (.mcap, ROS 2 or ROS 1 messages), a ROS 2 bag\n"
    "(its folder or .db3), a ROS 1 bag (.bag), an HDF5 file (.h5, .hdf5) or a CSV file with its own\n"
    "column names. The mapping file (TOML) says which topic/field, dataset or column gives each\n"
    "signal, its unit, offset and sign, where the joint angles come from (encoders, ram strokes or\n"
    "link inclinations), the sample clock and how to cut the log into digs; see\n"
    "docs/importing-logs.md for a complete example.\n\n"
    "Every signal is put on one sample clock (measured signals interpolated, commands held);\n"
    "out-of-order messages, repeated stamps and gaps are reported (the log is split at gaps), a clock\n"
    "jump is an error. Signals outside the record format (swing angle, spool commands, ...) are kept\n"
    "as extra columns.\n\n"
    "Writes into --out: <log>.csv + <log>.json per dig (<log>_01, <log>_02, ... when a log gives\n"
    "several) and import_report.json (per log: signals, message rates, clock findings, digs).\n"
    "Needs the optional extra 'logs' for MCAP, bags and HDF5: pip install 'exdyn-jax[logs]'.\n\n"
    "Exit status: 0 done, 2 bad input (nothing written)."
)


def add_parser(verbs, formatter, positive, non_negative, positive_int) -> argparse.ArgumentParser:
    """Add the ``import`` verb to ``verbs`` (the ``exdyn`` sub-parsers)."""
    p = verbs.add_parser("import", help="turn machine logs (MCAP, ROS bags, HDF5, CSV) into recorded digs",
                         description=DESCRIPTION, formatter_class=formatter)
    p.add_argument("logs", nargs="+", metavar="LOG", help="log files (or ROS 2 bag folders)")
    p.add_argument("--map", required=True, metavar="FILE", help="mapping file (TOML): signals, units, clock, cuts")
    p.add_argument("--rate", type=positive, default=None, metavar="HZ",
                   help="sample rate of the digs (default: the mapping's [clock] rate_hz, else the joint angles' rate)")
    p.add_argument("--out", default="runs/import", metavar="DIR", help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _usage_error(message: str):
    from exdyn_jax.cli import UsageError

    return UsageError(message)


def _check_inputs(paths: list[Path], map_path: str, rate: float | None):
    """The parsed mapping, after checking the logs and the extras; UsageError otherwise."""
    from identification.log_import.mapping import MappingError, load_mapping
    from identification.log_import.readers import LOGS_EXTRA, detect_format, missing_extra

    for p in paths:
        if not p.exists():
            raise _usage_error(f"LOG {p}: no such file")
        fmt = detect_format(p)
        if fmt is None:
            raise _usage_error(f"LOG {p}: unknown log format (expected .mcap, a ROS 2 bag folder or .db3, .bag, "
                               ".h5/.hdf5, .csv)")
        mod = missing_extra(fmt)
        if mod is not None:
            raise _usage_error(f"LOG {p}: reading {fmt} logs needs the module {mod!r}: install the optional extra "
                               f"'{LOGS_EXTRA}' (pip install 'exdyn-jax[{LOGS_EXTRA}]')")
    if not Path(map_path).is_file():
        raise _usage_error(f"--map {map_path}: no such file")
    try:
        return load_mapping(map_path, rate_hz=rate)
    except MappingError as exc:
        raise _usage_error(f"--map: {exc}") from None


def _import_in_memory(paths: list[Path], map_path: str, rate: float | None, out: Path, progress: bool = False):
    """Check the inputs and import every log in memory; UsageError on bad input."""
    from identification.log_import.importer import IMPORT_ERRORS, import_logs

    mapping = _check_inputs(paths, map_path, rate)
    for folder in (out.parent, out):
        if folder.exists() and not folder.is_dir():
            raise _usage_error(f"--out {folder}: exists and is not a folder")
    try:
        logs = import_logs(paths, mapping, progress=progress)
    except IMPORT_ERRORS as exc:
        raise _usage_error(str(exc)) from None
    for log in logs:
        for f in log.report["findings"]:
            print(f"exdyn import: {log.path}: {f['text']}", file=sys.stderr)
        for d in log.report["dropped"]:
            print(f"exdyn import: {log.path}: dropped {d['samples']} samples at {d['start_s']:.3f} .. {d['end_s']:.3f} s "
                  f"({d['reason']})", file=sys.stderr)
    return logs


#: The folder of ``exdyn identify --out`` that ``--map`` imports into.
IDENTIFY_FOLDER = "imported"


@dataclasses.dataclass(frozen=True)
class PendingImport:
    """Digs imported in memory, to be written into ``out`` (``exdyn identify --map``).

    Attributes:
        logs: the :class:`~identification.log_import.importer.ImportedLog` of each log.
        out: the folder they go to.
        paths: the CSV path each dig will have there.
    """

    logs: list
    out: Path
    paths: list[Path]
    _written: list[Path] = dataclasses.field(default_factory=list, repr=False)
    _created: list[Path] = dataclasses.field(default_factory=list, repr=False)

    def write(self) -> list[Path]:
        """Write the digs and the import report (all or nothing)."""
        from identification.log_import.importer import IMPORT_ERRORS, write_imports

        # what was there before, so that discard() removes this import's files only
        self._created.extend(p for p in (self.out, *self.out.parents) if not p.exists())  # innermost first
        try:
            written = write_imports(self.logs, self.out)
        except IMPORT_ERRORS as exc:  # the record writer's own checks; nothing reaches the folder
            raise _usage_error(str(exc)) from None
        self._written.extend(written)
        print(f"exdyn identify: imported {len(written)} digs into {self.out}/", file=sys.stderr)
        return written

    def discard(self) -> None:
        """Remove what :meth:`write` wrote (the digs, their sidecars, the
        report) and the folders it created: a fit that fails or is
        interrupted after the import leaves ``--out`` as it found it."""
        from identification.log_import.importer import REPORT_NAME

        if not self._written:
            return
        for csv in self._written:
            csv.unlink(missing_ok=True)
            csv.with_suffix(".json").unlink(missing_ok=True)
        (self.out / REPORT_NAME).unlink(missing_ok=True)
        for folder in self._created:
            try:
                folder.rmdir()
            except OSError:  # not empty: someone else's files are there
                break
        self._written.clear()


def import_for_identify(paths: list[Path], map_path: str, out: Path, rate: float | None = None) -> PendingImport:
    """``exdyn identify LOG... --map FILE``: import the logs in memory for
    ``out/imported`` (written by :meth:`PendingImport.write` once every other
    option has been checked); UsageError on bad input."""
    folder = out / IDENTIFY_FOLDER
    logs = _import_in_memory(paths, map_path, rate, folder)
    return PendingImport(logs=logs, out=folder, paths=[folder / f"{d.name}.csv" for log in logs for d in log.digs])


def run(args) -> int:
    """Run ``exdyn import``; returns the exit status."""
    import jax

    from exdyn_jax.cli import UsageError
    from identification.log_import.importer import IMPORT_ERRORS, write_imports

    prog = "exdyn import"
    t0 = time.perf_counter()
    prev = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", True)  # stroke inversion and edge heights in float64
    try:
        logs = _import_in_memory([Path(p) for p in args.logs], args.map, args.rate, Path(args.out),
                                 progress=not args.no_progress)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        jax.config.update("jax_enable_x64", prev)
    try:
        written = write_imports(logs, Path(args.out))
    except IMPORT_ERRORS as exc:  # the record writer's own checks; nothing reaches --out
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    for log in logs:
        r = log.report
        print(f"{log.path}: {r['format']}, {len(r['signals'])} signals, {r['ticks']} samples at {r['sample_rate_hz']:g} Hz, "
              f"{len(log.digs)} digs, {len(r['findings'])} clock findings")
        for d in r["digs"]:
            print(f"  {d['name']}.csv  {d['start_s']:9.3f} .. {d['end_s']:9.3f} s  {d['samples']} samples")
    print(f"\nwrote {args.out}/: {len(written)} digs and import_report.json ({time.perf_counter() - t0:.1f} s)")
    return 0
