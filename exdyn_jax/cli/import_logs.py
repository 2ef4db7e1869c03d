"""``exdyn import``: logs from real machines (MCAP, ROS bags, HDF5, CSV) into recorded digs.

Registered as a verb of the ``exdyn`` command (:mod:`exdyn_jax.cli.main`). The
import in memory is shared with ``exdyn identify --map``
(:func:`exdyn_jax.cli.common.import_for_identify`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["DESCRIPTION", "add_parser", "run"]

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
    "Exit status: 0 done, 2 bad input (nothing written), 130 interrupted by Ctrl-C (nothing written)."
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


def run(args) -> int:
    """Run ``exdyn import``; returns the exit status."""
    from exdyn_jax.cli.common import UsageError, float64, import_in_memory
    from identification.log_import.importer import IMPORT_ERRORS, write_imports

    prog = "exdyn import"
    t0 = time.perf_counter()
    try:
        with float64():  # stroke inversion and edge heights in float64
            logs = import_in_memory([Path(p) for p in args.logs], args.map, args.rate, Path(args.out),
                                    progress=not args.no_progress)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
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
