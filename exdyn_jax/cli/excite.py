"""``exdyn excite``: design an exciting trajectory to record, for ``exdyn identify``.

Registered as a verb of the ``exdyn`` command (:mod:`exdyn_jax.cli.main`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

__all__ = ["DESCRIPTION", "MIN_SAMPLES", "MAX_SAMPLES", "add_parser", "run"]

DESCRIPTION = (
    "Design a periodic exciting joint trajectory (a Fourier series per joint, in free air) that\n"
    "minimises the condition number of the column-scaled base regressor, within the joint, stroke and\n"
    "ram-force limits, by gradient descent through the same regressor code. Record this motion on\n"
    "the machine to identify its inertial and friction parameters well.\n\n"
    "Writes into --out: excitation.csv (t, angles, rates, accelerations, ram lengths and forces),\n"
    "excitation.json (condition numbers before and after, options, limit margins), excitation.png,\n"
    "and excitation_path.csv, the bucket-edge path as waypoints: 'exdyn dig --soil none --waypoints\n"
    "excitation_path.csv --record --out runs/excitation' records it in simulation. An --out that\n"
    "exists and is not empty is refused unless --overwrite.\n\n"
    "Exit status: 0 done, 2 bad input (nothing written), 130 interrupted by Ctrl-C (nothing written)."
)

MIN_SAMPLES = 8  # identification.design: 3 N regressor rows must exceed its 15 columns
# the design holds the regressor of every sample and its gradient in memory: a
# bound that a typo meets before the machine's memory does
MAX_SAMPLES = 1e6


def add_parser(verbs, formatter, positive, non_negative, positive_int) -> argparse.ArgumentParser:
    """Add the ``excite`` verb to ``verbs`` (the ``exdyn`` sub-parsers)."""
    from exdyn_jax.cli.common import number_type

    # the design's own limits (identification.design), checked while parsing so
    # that a bad value is a usage error before anything compiles
    margin = number_type("a fraction in [0, 0.5)", lambda v: 0 <= v < 0.5)
    harmonics = number_type("an integer >= 2 (the trajectory starts at rest, which ties the first harmonic)",
                            lambda v: v >= 2, int)
    seed = number_type("a non-negative integer", lambda v: v >= 0, int)
    e = verbs.add_parser("excite", help="design an exciting trajectory for identification", description=DESCRIPTION,
                         formatter_class=formatter)
    e.add_argument("--machine", default="koivo1996", metavar="NAME|FILE", help="machine: preset name or a TOML/JSON machine file")
    e.add_argument("--duration", type=positive, default=10.0, metavar="S", help="length of the trajectory, s (one period)")
    e.add_argument("--sample-rate", type=positive, default=100.0, metavar="HZ", help="sample rate of the design and of excitation.csv")
    e.add_argument("--harmonics", type=harmonics, default=5, metavar="N", help="Fourier harmonics per joint")
    e.add_argument("--steps", type=positive_int, default=1000, metavar="N", help="optimiser steps (Adam)")
    e.add_argument("--starts", type=positive_int, default=1, metavar="N", help="random starts (the best is kept)")
    e.add_argument("--margin", type=margin, default=0.05, metavar="FRAC", help="margin kept from every limit, fraction of its range")
    e.add_argument("--seed", type=seed, default=0, help="seed of the random starts")
    e.add_argument("--out", default="runs/excite", metavar="DIR",
                   help="output folder; one that exists and is not empty is refused unless --overwrite")
    e.add_argument("--overwrite", action="store_true", help="write into a non-empty --out, replacing an earlier run's files")
    e.add_argument("--no-progress", action="store_true", help="no progress messages")
    return e


def run(args) -> int:
    """Run ``exdyn excite``; returns the exit status."""
    from exdyn_jax.cli.common import float64

    with float64():
        return _excite(args)


def _excite(args) -> int:
    from exdyn_jax.cli.common import UsageError, check_out, machine_option, stamped_progress, write_run
    from identification.design import (
        ExcitationError,
        design_excitation,
        write_excitation,
    )

    prog = "exdyn excite"
    try:
        machine = machine_option(args.machine)
        out = Path(args.out)
        check_out(out, overwrite=args.overwrite)
        samples = round(args.duration * args.sample_rate) + 1
        if samples > MAX_SAMPLES:
            raise UsageError(f"--duration {args.duration:g} at --sample-rate {args.sample_rate:g}: {samples:.3g} samples, "
                             f"more than {MAX_SAMPLES:.0e} (the design differentiates through every one)")
        if samples < MIN_SAMPLES:
            raise UsageError(f"--duration {args.duration:g} at --sample-rate {args.sample_rate:g}: {samples} samples are too few "
                             f"(at least {MIN_SAMPLES}: the regressor's 3 rows per sample must outnumber its 15 columns)")
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    say = None if args.no_progress else stamped_progress(time.perf_counter())
    try:
        design = design_excitation(machine, duration=args.duration, sample_rate=args.sample_rate, n_harmonics=args.harmonics,
                                   steps=args.steps, seed=args.seed, margin=args.margin, n_starts=args.starts, progress=say)
    except ExcitationError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    names = write_run(prog, out, lambda d: write_excitation(design, d))
    print(f"condition number of the scaled base regressor: {design.condition_number_start:.4g} at the start, {design.condition_number:.4g} designed ({design.elapsed_s:.1f} s)")
    print(f"\nwrote {out}/: {' '.join(names)}")
    return 0
