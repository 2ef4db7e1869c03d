"""``exdyn montecarlo``: many digs over sampled soil conditions, chunked, sharded, resumable.

Registered as a verb of the ``exdyn`` command (:mod:`exdyn_jax.cli.main`).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

DESCRIPTION = (
    "Run N closed-loop digs over soil conditions sampled from a TOML spec (soil classes, model\n"
    "forms, parameter distributions, and optionally cut depth, ground line, mass offset and gains),\n"
    "vmapped, sharded over the local devices, in chunks. Each chunk is written as soon as it is done;\n"
    "--resume continues an interrupted run. Results are bit-identical for a seed whatever the chunk\n"
    "size, device count or process count (for one --block, on CPUs with the same vector extensions).\n\n"
    "Default spec: the shipped example (a mixture of sands, loams and clays; Alekseeva, FEE and\n"
    "Zelenin models; cut depth 0.3-0.6 m; mass offset 0-20 %), on the default dig of 'exdyn dig'.\n"
    "The controller plans its desired load with --controller-soil (default: the paper's silty clay),\n"
    "not with the sampled soil. A spec with actuator = \"hydraulic\" runs the digs on the hydraulic\n"
    "drive (the shared pump; its bulk modulus, valve flows, dead volumes and pump flow may be sampled)\n"
    "and adds per dig the peak chamber pressures, time at relief, spool saturation, pump energy and the\n"
    "stall report, with a figure (drive.png); '--spec hydraulic' is the shipped example. A mixture,\n"
    "actuator = {force = 1, hydraulic = 1}, draws each dig's actuator, runs each group through its own\n"
    "program and breaks the summary down by actuator (actuators.csv, *_by_actuator.png).\n\n"
    "Writes into --out: manifest.json, chunks/chunk-*.parquet|csv, samples.csv (and samples.parquet\n"
    "with pyarrow): one row per sample with the sampled values, tracking MSE, largest edge error,\n"
    "peak ram forces and their ratio to the limits, saturation time, bucket fill, dig time, energy and\n"
    "the failure flags; classes.csv (per soil class: digs, MSE median and 90th percentile, failure\n"
    "counts; also printed at the end); summary.json (statistics by soil class and model, failure\n"
    "counts, rank correlations of each sampled parameter with each output, throughput, what\n"
    "reproduces the run) and figures (histograms by soil class, peak ram force against its limit,\n"
    "sensitivity chart).\n\n"
    "A dig fails when its plan leaves the reach (unreachable), when the machine cannot do it\n"
    "(stalled: a joint's tracking error stays above 0.05 rad for 0.2 s while its ram is at its force\n"
    "limit or a stroke end; the dig runs on to its end) or when the simulation's state turns\n"
    "non-finite (diverged: numerics). Failed digs are counted apart and left out of the statistics.\n\n"
    "Several processes (a cluster): start one per node with --coordinator HOST:PORT --num-processes P\n"
    "--process-id I (jax.distributed); they share the chunks and process 0 writes the summary.\n\n"
    "Exit status: 0 done (failed samples are flagged, not fatal, and counted at the end), 2 bad input\n"
    "(nothing written), 130 interrupted by Ctrl-C (finished chunks kept; the line printed says the\n"
    "command with --resume that goes on)."
)


def add_parser(verbs, formatter, positive, non_negative, positive_int) -> argparse.ArgumentParser:
    """Add the ``montecarlo`` verb to ``verbs`` (the ``exdyn`` sub-parsers)."""
    from exdyn_jax.cli.common import integer_type
    from exdyn_jax.names import GAIN_CHOICES

    # draw_samples takes seeds of 64 bits
    seed = integer_type("an integer in [0, 2^64)", lambda v: 0 <= v < 2**64)
    p = verbs.add_parser("montecarlo", help="run many digs over sampled soil conditions and summarise the spread",
                         description=DESCRIPTION, formatter_class=formatter)
    g = p.add_argument_group("sampling")
    g.add_argument("--spec", default=None, metavar="FILE|hydraulic",
                   help="sampling spec TOML (default: the shipped example, montecarlo/data/soils.toml; 'hydraulic': the "
                        "shipped example on the hydraulic drive, montecarlo/data/hydraulic.toml)")
    g.add_argument("--n", type=positive_int, default=1000, metavar="N", help="number of sampled digs")
    g.add_argument("--seed", type=seed, default=0, metavar="SEED", help="seed; sample i depends on (seed, i) only")
    g = p.add_argument_group("base scenario")
    g.add_argument("--machine", default="koivo1996", metavar="NAME|FILE", help="machine: preset name or a TOML/JSON machine file")
    g.add_argument("--gains", default="paper-acceleration", metavar="NAME|FILE",
                   help=f"gains: one of {', '.join(GAIN_CHOICES)} or a gains TOML file (e.g. from 'exdyn tune')")
    g.add_argument("--mass-offset", type=float, default=None, metavar="FRAC",
                   help="mass offset of the controller's model (default: the gains file's, else 0.1); a sampled mass_offset replaces it")
    g.add_argument("--controller-soil", default="silty_clay_1996", metavar="NAME|FILE|true",
                   help="the soil the controller plans its desired load with: a preset, a soil TOML file, or 'true' (each sample's own soil)")
    g.add_argument("--plan", default=None, metavar="FILE", help="dig plan TOML (default: the built-in plan); sampled cut_depth/ground_height replace its fields")
    g.add_argument("--duration", type=positive, default=None, metavar="S", help="simulated time per dig, s (default: the plan's)")
    g.add_argument("--rate", type=positive, default=1000.0, metavar="HZ", help="controller rate, Hz (RK4 at the same step)")
    g = p.add_argument_group("execution")
    g.add_argument("--devices", type=positive_int, default=None, metavar="N",
                   help="local devices to shard over (default: all; on a CPU, one host device per core)")
    g.add_argument("--chunk", type=positive_int, default=None, metavar="N",
                   help="samples per chunk file, the unit of resuming (at most --n); it does not change the results or the "
                        "memory (default: one compiled call, --block times the devices; a resumed run keeps its own)")
    g.add_argument("--block", type=positive_int, default=None, metavar="N",
                   help="samples per device in each compiled call: sets the memory (default 512, halved while it does not fit "
                        "in half the free memory; results are bit-identical for one block, whatever --chunk, --devices "
                        "or processes; a resumed run keeps its own)")
    g.add_argument("--dtype", choices=("float64", "float32"), default="float64", help="simulation precision")
    g.add_argument("--resume", action="store_true", help="continue the run in --out, skipping finished chunks")
    g.add_argument("--format", choices=("auto", "parquet", "csv"), default=None,
                   help="chunk files: auto = Parquet when pyarrow is installed, else CSV (default: auto; a resumed run keeps its own)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="jax.distributed coordinator (with --num-processes, --process-id)")
    g.add_argument("--num-processes", type=positive_int, default=None, metavar="P", help="number of processes (jax.distributed)")
    g.add_argument("--process-id", type=integer_type("a non-negative integer", lambda v: v >= 0), default=None, metavar="I", help="this process's id in 0..P-1 (jax.distributed)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--no-figures", action="store_true", help="skip the figures")
    g = p.add_argument_group("output")
    g.add_argument("--out", default="runs/mc", metavar="DIR", help="output folder")
    return p


def _setup_devices(args) -> None:
    """Choose the device count and start jax.distributed before any backend exists."""
    import jax
    from jax._src import xla_bridge

    from exdyn_jax.cli.common import UsageError

    dist = [args.coordinator, args.num_processes, args.process_id]
    if any(v is not None for v in dist) and not all(v is not None for v in dist):
        raise UsageError("--coordinator, --num-processes and --process-id go together")
    if args.process_id is not None and not (0 <= args.process_id < args.num_processes):
        raise UsageError(f"--process-id {args.process_id}: must lie in 0..{args.num_processes - 1}")
    if not xla_bridge.backends_are_initialized():
        # host devices: one per core (XLA:CPU spreads one device over the cores badly);
        # --devices then picks the first N local devices, whatever the platform
        jax.config.update("jax_num_cpu_devices", int(os.cpu_count() or 1))
        if args.coordinator is not None:
            jax.config.update("jax_cpu_collectives_implementation", "gloo")
            jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                                       process_id=args.process_id)
    elif args.coordinator is not None and jax.process_count() == 1:
        raise UsageError("--coordinator: jax is already initialised in this process; run exdyn montecarlo in a fresh process")
    if args.devices is not None and args.devices > jax.local_device_count():
        raise UsageError(f"--devices {args.devices}: only {jax.local_device_count()} local device(s) here")


def _prepare(args):
    """Check every input; build the base scenario and the spec. Raises UsageError naming the option."""
    import numpy as np

    from exdyn_jax.cli.common import UsageError, check_out, existing_file, gains_option, load_option_file, machine_option
    from exdyn_jax.config_io import ConfigError, load_plan, load_soil
    from exdyn_jax.controller import Controller
    from exdyn_jax.kinematics import ReachError
    from exdyn_jax.reference import (
        TrajectoryError,
        default_dig_plan,
        dig_path,
        sample_reference,
        validate_plan,
    )
    from exdyn_jax.soil import SoilContact
    from exdyn_jax.soil_classes import PRESET_NAMES, soil_preset
    from exdyn_jax.scenario import Scenario
    from montecarlo.spec import SpecError, default_spec_path, hydraulic_spec_path, load_spec

    out = Path(args.out)
    check_out(out)
    if args.spec is None:
        spec_path = default_spec_path()
    elif args.spec == "hydraulic" and not Path(args.spec).exists():  # a file of that name wins
        spec_path = hydraulic_spec_path()
    else:
        existing_file(args.spec, "--spec")
        spec_path = Path(args.spec)
    try:
        spec = load_spec(spec_path)
    except SpecError as exc:
        raise UsageError(f"--spec: {exc}") from None

    machine = machine_option(args.machine)

    if args.plan is not None:
        plan = load_option_file(args.plan, "--plan", lambda p: validate_plan(load_plan(p)), (ConfigError, TrajectoryError))
    else:
        plan = default_dig_plan()
    duration = args.duration
    if duration is None:
        duration = float(np.sum(np.asarray(plan.durations)))
    if round(duration * args.rate) < 1:  # a dig of no controller step
        what = f"--duration {duration:g}" if args.duration is not None else f"--rate {args.rate:g}"
        raise UsageError(f"{what}: the dig of {duration:g} s is shorter than one control period ({1 / args.rate:g} s at {args.rate:g} Hz)")
    try:
        sample_reference(machine, dig_path(plan), args.rate, duration)  # the base plan must be feasible
    except (ReachError, TrajectoryError) as exc:
        raise UsageError(f"{'--plan ' + args.plan if args.plan else 'dig plan'}: {exc}") from None

    gains, file_offset = gains_option(args.gains, machine, plan)
    mass_offset = args.mass_offset if args.mass_offset is not None else (file_offset if file_offset is not None else 0.1)
    if not (math.isfinite(mass_offset) and mass_offset > -1):
        raise UsageError(f"--mass-offset {mass_offset}: must be a finite number greater than -1")

    cs = args.controller_soil
    if cs == "true":
        controller_soil = None
    elif cs in PRESET_NAMES:
        controller_soil = soil_preset(cs)
    else:
        controller_soil = load_option_file(cs, "--controller-soil", load_soil, ConfigError,
                                           f" (and not 'true' or a preset: {', '.join(PRESET_NAMES)})").soil

    base = Scenario(
        machine=machine,
        soil=None,  # each sample's soil is built from its draws
        plan=plan,
        contact=SoilContact(ground_height=plan.ground_height),
        controller=Controller(gains=gains, mass_offset=np.float64(mass_offset)),
        controller_soil=controller_soil,
        rate=float(args.rate),
        duration=float(duration),
    )
    description = {
        "machine": args.machine,
        "gains": args.gains,
        "mass_offset": float(mass_offset),
        "controller_soil": cs,
        "plan": args.plan,
        "duration_s": float(duration),
        "rate_hz": float(args.rate),
    }
    return base, spec, spec_path, description


def _fmt(x: Any, spec: str = ".3g") -> str:
    return "-" if x is None else format(x, spec)


def _print_summary(result, spec_path) -> None:
    s = result.summary
    run = s["run"]
    print(f"exdyn montecarlo: {run['n']} digs from {spec_path} (seed {run['seed']}, {run['dtype']}, "
          f"{run['devices']} {run['platform']} device(s) x {run['processes']} process(es), chunks of {run['chunk']})")
    if result.chunks_skipped:
        print(f"  resumed: {result.chunks_skipped} chunk(s) were done already, {result.chunks_run} run now")
    if run["steps_per_s"]:
        print(f"  compile {run['compile_s']:.1f} s; run {run['run_s']:.1f} s = {run['digs_per_s']:.0f} digs/s, "
              f"{run['steps_per_s'] / 1e6:.2f} M controller steps/s")
    outs = s.get("outputs", {})
    rows = [("mse", "tracking MSE rad^2"), ("max_edge_error_x", "max edge error x m"), ("max_edge_error_z", "max edge error z m"),
            ("peak_ratio_boom", "peak boom force / limit"), ("peak_ratio_arm", "peak arm force / limit"),
            ("peak_ratio_bucket", "peak bucket force / limit"), ("fill", "bucket fill"), ("energy", "energy J")]
    print(f"  {'output':28s} {'p5':>10s} {'median':>10s} {'p95':>10s}")
    for key, label in rows:
        st = outs.get(key, {}).get("all") if isinstance(outs.get(key), dict) else None
        if st:
            print(f"  {label:28s} {_fmt(st.get('p5')):>10s} {_fmt(st.get('p50')):>10s} {_fmt(st.get('p95')):>10s}")
    drive = s.get("drive")
    if drive and len(s.get("actuators", [])) > 1:
        print(f"  on the hydraulic drive ({drive['n']} digs that ran their course):")
    if drive:
        for r, d in drive["rams"].items():
            peak = d["peak_pressure"]
            print(f"  {r + ' peak pressure MPa':28s} {_fmt(peak['p5'] and peak['p5'] / 1e6):>10s} "
                  f"{_fmt(peak['p50'] and peak['p50'] / 1e6):>10s} {_fmt(peak['p95'] and peak['p95'] / 1e6):>10s}"
                  f"   relief opened in {d['relief_opened']} digs")
        pe = drive["pump_energy"]
        print(f"  {'pump energy kJ':28s} {_fmt(pe['p5'] and pe['p5'] / 1e3):>10s} {_fmt(pe['p50'] and pe['p50'] / 1e3):>10s} "
              f"{_fmt(pe['p95'] and pe['p95'] / 1e3):>10s}")
        if drive["below_zero"]:
            print(f"  a chamber pressure went below zero in {drive['below_zero']} digs (the make-up valves fell short)")
    _print_timing_and_classes(result)
    # the flags last, where they are read: a run with failed digs still exits 0
    fails, n = s["failures"], run["n"]
    if fails["failed"]:
        print(f"  failed: {fails['failed']} of {n} digs ({fails['stalled']} stalled, {fails['diverged']} diverged, "
              f"{fails['unreachable']} unreachable), flagged in samples.csv and left out of the statistics above")
    else:
        print(f"  failed: none of the {n} digs")
    if fails["stalled"]:
        joints = ", ".join(f"{j} {k}" for j, k in fails["stall_joint"].items() if k)
        print(f"  stalled: {fails['stalled']} of {n} digs, the machine could not do them (physics; the joint that "
              f"stalled first: {joints})")
    if fails["diverged"]:
        print(f"  diverged: {fails['diverged']} of {n} digs, the simulation's state turned non-finite (numerics)")
    print(f"  saturated: {fails['saturated']} of {n} digs held a ram at its force limit for a while")
    print(f"  written to {result.out}/ (samples.csv, classes.csv, summary.json{', figures' if 'figures' in s else ''})")


def interrupted(args, argv: list[str]) -> str:
    """What an interrupted run (Ctrl-C) kept in ``--out`` and the command that goes on.

    Every file of a run is written through a temporary file and a rename, so what
    is there is whole: the manifest, then each finished chunk."""
    import shlex

    from montecarlo import storage

    command = "exdyn " + shlex.join(argv)
    try:
        manifest = storage.read_manifest(args.out)
    except ValueError:
        manifest = None
    if manifest is None:  # stopped before the manifest: this run wrote nothing
        return f"interrupted before the first chunk; nothing was written to {args.out}; run again with: {command}"
    fmt = manifest["identity"]["format"]
    kept = sum(storage.chunk_path(args.out, c, fmt).exists() for c in range(manifest["n_chunks"]))
    if not args.resume:
        command += " --resume"
    return (f"interrupted; {kept} of {manifest['n_chunks']} chunk(s) are done and kept in {args.out}; "
            f"go on with: {command}")


def _print_timing_and_classes(result) -> None:
    """How long the user waited (the first chunk on disk, the whole run) and the
    end-of-run table by soil class, also written to classes.csv."""
    run = result.summary["run"]
    first, total = run.get("first_chunk_s"), run.get("total_s")
    rate = f"; {run['steps_per_s'] / 1e6:.2f} M controller steps/s" if run.get("steps_per_s") else ""
    print(f"  first chunk written after {_fmt(first, '.1f')} s; all done in {_fmt(total, '.1f')} s{rate}")
    for t, column, label in ((result.classes, "soil_class", "soil class"), (result.actuators, "actuator", "actuator")):
        if t is None:
            continue
        print(f"  {label:14s} {'digs':>6s} {'MSE p50':>10s} {'MSE p90':>10s} {'failed':>7s} {'stalled':>8s} "
              f"{'diverged':>9s} {'unreach.':>9s} {'saturated':>10s}")
        for i, name in enumerate(t[column]):
            p50, p90 = (None if t[k][i] != t[k][i] else float(t[k][i]) for k in ("mse_p50", "mse_p90"))
            print(f"  {name:14s} {t['count'][i]:6d} {_fmt(p50):>10s} {_fmt(p90):>10s} {t['failed'][i]:7d} "
                  f"{t['stalled'][i]:8d} {t['diverged'][i]:9d} {t['unreachable'][i]:9d} {t['saturated'][i]:10d}")


def run(args) -> int:
    """Run ``exdyn montecarlo``; returns the exit status."""
    from exdyn_jax.cli.common import UsageError

    import jax  # no backend yet: _setup_devices configures it

    prog = "exdyn montecarlo"
    try:
        _setup_devices(args)

        jax.config.update("jax_enable_x64", True)
        base, spec, spec_path, description = _prepare(args)
        from montecarlo.runner import RunError, run_montecarlo
        from montecarlo.storage import resolve_format

        try:
            resolve_format(args.format or "auto")
        except ValueError as exc:
            raise UsageError(f"--format: {exc}") from None
        devices = jax.local_devices()[: args.devices] if args.devices else None
        try:
            result = run_montecarlo(
                base, spec, args.n, args.out, seed=args.seed, chunk=args.chunk, block=args.block, dtype=args.dtype, devices=devices,
                resume=args.resume, fmt=args.format, progress=not args.no_progress, description=description,
                figures=not args.no_figures, status=lambda line: print(f"{prog}: {line}", file=sys.stderr, flush=True),
            )
        except RunError as exc:
            raise UsageError(str(exc)) from None
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except jax.errors.JaxRuntimeError as exc:  # XLA's out-of-memory error, e.g. planning a dig of 10^8 steps
        if "RESOURCE_EXHAUSTED" not in str(exc):
            raise
        duration = f"--duration {args.duration:g} s" if args.duration is not None else "the plan's duration"
        print(f"{prog}: error: out of memory with digs of {duration} at --rate {args.rate:g} Hz; "
              "lower --rate, --duration or --block", file=sys.stderr)
        return 2
    if result.summary is not None:
        _print_summary(result, spec_path)
    return 0


__all__ = ["add_parser", "interrupted", "run"]
