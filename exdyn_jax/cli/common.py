"""What the ``exdyn`` verbs share: one-line usage errors, the parser and help
formatter, numeric argument types, checks of input files and of the output
folder, writing a run's outputs all at once, JSON-safe values, the
``--machine`` and ``--gains`` options, and the machine logs that both
``exdyn import`` and ``exdyn identify --map`` read.

Every verb module imports this module and library modules only; nothing here
imports a verb.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

from exdyn_jax.dig_run import float64
from exdyn_jax.io import json_safe
from exdyn_jax.names import GAIN_CHOICES

__all__ = [
    "UsageError",
    "Parser",
    "Formatter",
    "number_type",
    "integer_type",
    "positive",
    "non_negative",
    "positive_int",
    "existing_file",
    "check_out",
    "write_outputs",
    "write_run",
    "json_safe",
    "machine_option",
    "gains_option",
    "float64",
    "stamped_progress",
    "IDENTIFY_FOLDER",
    "PendingImport",
    "import_in_memory",
    "import_for_identify",
]


class UsageError(Exception):
    """A bad input: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: message``) and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows defaults, except where there is none to show (None, an empty list, flags): the help says it."""

    def _get_help_string(self, action):
        if action.default in (None, False, "") or isinstance(action, argparse._HelpAction):
            return action.help
        return super()._get_help_string(action)


# ----------------------------------------------------------------------------- argument types


def number_type(kind: str, test, cast=float):
    """An argparse type for a numeric option: ``cast`` of the text, finite and
    admitted by ``test``; ``kind`` names what ``test`` admits ("positive") in
    the messages."""

    def parse(text: str):
        try:
            v = cast(text)
        except ValueError:
            # an integer option given "2.5" or "1e3" is a number, just not a whole one
            raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}" if cast is int else f"not a number: {text!r}") from None
        if not ((cast is int or math.isfinite(v)) and test(v)):
            raise argparse.ArgumentTypeError(f"must be {kind}, got {text}")
        return v

    parse.__name__ = kind
    return parse


def integer_type(kind: str, test):
    """An argparse type for a verb's own integer option: ``kind`` names what
    ``test`` admits ("a non-negative integer"), in the shared messages."""
    return number_type(kind, test, int)


positive = number_type("positive", lambda v: v > 0)
non_negative = number_type("non-negative", lambda v: v >= 0)
positive_int = number_type("a positive integer", lambda v: v >= 1, int)


# ----------------------------------------------------------------------------- files and the output folder


def existing_file(text: str, option: str, hint: str = "") -> Path:
    """The path ``text`` given to ``option``; UsageError unless it is a file
    (``hint`` follows "no such file" in the message)."""
    p = Path(text)
    if not p.exists():
        raise UsageError(f"{option} {text}: no such file{hint}")
    if not p.is_file():
        raise UsageError(f"{option} {text}: not a file")
    return p


def load_option_file(text: str, option: str, load, errors, hint: str = ""):
    """``load(text)`` for the file given to ``option``; UsageError naming the
    option if it is not a file (``hint`` as in :func:`existing_file`) or if
    ``load`` raises one of ``errors`` (an exception class or a tuple of them)."""
    existing_file(text, option, hint)
    try:
        return load(text)
    except errors as exc:
        raise UsageError(f"{option}: {exc}") from None


def check_out(out: Path, overwrite: bool | None = None) -> None:
    """UsageError unless ``--out`` can be created or written as a folder, and,
    unless ``overwrite`` (``None``: no such rule), unless it is new or empty.

    A run's outputs replace those of an earlier run in the same folder; doing
    that without being asked loses results, so a verb with ``--overwrite``
    refuses a folder that holds anything."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    parent = out.resolve().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: cannot write into {parent}")
    if out.exists() and not os.access(out, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: folder is not writable")
    if overwrite is False and out.is_dir():
        held = sorted(p.name for p in out.iterdir())
        if held:
            shown = " ".join(held[:4]) + (f" and {len(held) - 4} more" if len(held) > 4 else "")
            raise UsageError(f"--out {out}: holds an earlier run or other files ({shown}); give --overwrite to replace "
                             f"them, or another --out")


def write_outputs(out: Path, writer) -> list[str]:
    """Run ``writer(tmp_dir)`` on a temporary sibling of ``out``, then move the
    files into place (:func:`exdyn_jax.io.write_folder`): a run interrupted
    or failing while it writes leaves nothing of itself in ``out``."""
    from exdyn_jax.io import write_folder

    return write_folder(out, writer)


def write_run(prog: str, out: Path, writer, *, ours: tuple[str, ...] = ()) -> list[str]:
    """Write a run's outputs into ``out`` (as :func:`write_outputs`) and say on
    stderr what became of an earlier run's files there: which were replaced
    and which this run does not write and so were left as they were.
    ``ours``: names in ``out`` that this run has already written itself."""
    before = ({p.name for p in out.iterdir()} if out.is_dir() else set()) - set(ours)
    names = write_outputs(out, writer)
    replaced, left = sorted(before & set(names)), sorted(before - set(names))
    if replaced:
        print(f"{prog}: replaced {len(replaced)} files of an earlier run in {out}", file=sys.stderr)
    if left:
        print(f"{prog}: left as they were in {out} (not written by this run): {' '.join(left)}", file=sys.stderr)
    return names


# ----------------------------------------------------------------------------- model options


def machine_option(text: str, option: str = "--machine"):
    """The machine a ``--machine NAME|FILE`` option names; UsageError otherwise."""
    from exdyn_jax.machine import PRESETS, MachineError, load_machine

    if text in PRESETS:
        try:
            return load_machine(text)
        except MachineError as exc:
            raise UsageError(f"{option}: {exc}") from None
    return load_option_file(text, option, load_machine, MachineError, f" (and not a preset: {', '.join(PRESETS)})")


def gains_option(text: str, machine, plan, option: str = "--gains"):
    """The gains a ``--gains NAME|FILE`` option names, as ``(gains, mass_offset)``
    (``mass_offset`` from a gains file, else ``None``); UsageError otherwise."""
    from exdyn_jax.config_io import ConfigError, load_gains
    from exdyn_jax.controller import GainsError
    from exdyn_jax.kinematics import ReachError
    from exdyn_jax.scenario import drag_pose, named_gains

    if text in GAIN_CHOICES:
        try:
            q_op = drag_pose(machine, plan) if text == "second-order-torque" else None
            return named_gains(text, machine, q_op), None
        except (ReachError, GainsError) as exc:
            raise UsageError(f"{option} {text}: {exc}") from None
    if Path(text).suffix.lower() == ".toml" or Path(text).exists():
        cfg = load_option_file(text, option, load_gains, ConfigError)
        return cfg.gains, cfg.mass_offset
    raise UsageError(f"{option} {text!r}: not one of {', '.join(GAIN_CHOICES)} and no such gains file")


# ----------------------------------------------------------------------------- running a verb


def stamped_progress(t_start: float):
    """A progress printer: each line to stderr after the seconds since ``t_start``."""
    return lambda msg: print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- machine logs (import, identify --map)


def _check_log_inputs(paths: list[Path], map_path: str, rate: float | None):
    """The parsed mapping, after checking the logs and the extras; UsageError otherwise."""
    from identification.log_import.mapping import MappingError, load_mapping
    from identification.log_import.readers import LOGS_EXTRA, detect_format, missing_extra

    for p in paths:
        if not p.exists():
            raise UsageError(f"LOG {p}: no such file")
        fmt = detect_format(p)
        if fmt is None:
            raise UsageError(f"LOG {p}: unknown log format (expected .mcap, a ROS 2 bag folder or .db3, .bag, "
                             ".h5/.hdf5, .csv)")
        mod = missing_extra(fmt)
        if mod is not None:
            raise UsageError(f"LOG {p}: reading {fmt} logs needs the module {mod!r}: install the optional extra "
                             f"'{LOGS_EXTRA}' (pip install 'exdyn-jax[{LOGS_EXTRA}]')")
    if not Path(map_path).is_file():
        raise UsageError(f"--map {map_path}: no such file")
    try:
        return load_mapping(map_path, rate_hz=rate)
    except MappingError as exc:
        raise UsageError(f"--map: {exc}") from None


def import_in_memory(paths: list[Path], map_path: str, rate: float | None, out: Path, progress: bool = False):
    """Check the inputs and import every log in memory (``exdyn import``, and
    ``exdyn identify --map`` for its ``out/imported``); UsageError on bad input."""
    from identification.log_import.importer import IMPORT_ERRORS, import_logs

    mapping = _check_log_inputs(paths, map_path, rate)
    for folder in (out.parent, out):
        if folder.exists() and not folder.is_dir():
            raise UsageError(f"--out {folder}: exists and is not a folder")
    try:
        logs = import_logs(paths, mapping, progress=progress)
    except IMPORT_ERRORS as exc:
        raise UsageError(str(exc)) from None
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
            raise UsageError(str(exc)) from None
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
    logs = import_in_memory(paths, map_path, rate, folder)
    return PendingImport(logs=logs, out=folder, paths=[folder / f"{d.name}.csv" for log in logs for d in log.digs])
