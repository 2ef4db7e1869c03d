"""``exdyn identify``: fit a machine and soil to recorded digs.

Registered as a verb of the ``exdyn`` command (:mod:`exdyn_jax.cli.main`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["DESCRIPTION", "DRIVE_GROUP", "MIN_PRIOR_WIDTH", "MIN_CUTOFF_HZ", "add_parser", "drive_summary_table", "fitted_contact",
           "plot_angles", "plot_drive_fit", "plot_drive_pressures", "plot_drive_simulation", "plot_soil", "run", "sim_window", "soil_entries"]

DESCRIPTION = (
    "Fit the machine's masses, centres of mass, inertias and friction, and the soil's constants of\n"
    "eq. (86), to recorded digs (CSV + JSON sidecar, the recorded-dig format; e.g. from\n"
    "'exdyn dig --record'). Without LOG arguments it fits the example logs shipped with the package\n"
    "(three digs of a perturbed machine in sandy loam at cut depths 0.3, 0.4, 0.5 m, 200 Hz, noisy).\n\n"
    "Methods: ls (linear least squares on the identifiable base parameters; the machine file comes\n"
    "from the physically consistent fit on the same data), equation (physically consistent fit of\n"
    "the physical constants on the equation error, log-parametrised; Levenberg-Marquardt\n"
    "(exdyn_jax.levenberg_marquardt) by default, --optimizer lbfgs for optax's L-BFGS), simulation\n"
    "(multiple-shooting fit of the simulated joint angles, driven by the logged ram forces,\n"
    "Levenberg-Marquardt).\n\n"
    "ls and equation use the integral (momentum) form of the equation of motion by default: the\n"
    "change of D(q) qd over each --interval against the integrated ram torques, so only the rates\n"
    "are differentiated from the angles (a log's rate columns are used where it has them, and its\n"
    "cut_length column if any). --form acceleration uses one equation per sample with smoothed\n"
    "accelerations. Samples where the edge stalls in the soil or a ram force switches between\n"
    "samples are left out.\n\n"
    "The cut's slice depth h, width b and bucket volume V_b are taken as known per log: --cut-depth,\n"
    "else the sidecar's cut_depth_m / cut_width_m / bucket_volume_m3, else (h) the depth the edge\n"
    "reached, else the prior soil's.\n\n"
    "--fit hydraulic (alone or with the others, e.g. --fit inertial,friction,hydraulic) fits the\n"
    "hydraulic drive too: bulk modulus, valve rated flows, leakages, spool time constants and the\n"
    "spool commands' delay, by the equation error of the chamber pressure equations integrated over\n"
    "--drive-interval (docs/identification-hydraulic.md). It needs logs with the six chamber\n"
    "pressures and the spool commands u_cmd_boom, u_cmd_arm, u_cmd_bucket (exdyn dig --actuator\n"
    "hydraulic --record; best at the valve controller's rate, --record-rate 1000), at their own\n"
    "rate (no --rate), and a prior machine with the drive's configuration (flow sharing, pump flow)\n"
    "as the logged machine has it; the rest of the drive is taken as known. It adds a 'hydraulic'\n"
    "section to report.json (with the pressures simulated in windows by the fitted and the prior\n"
    "drive, as a check; the drive is fitted on the logs --holdout leaves, the held-out ones are\n"
    "simulated), the fitted drive to fitted_machine.toml, drive.png and pressures.png.\n"
    "--drive-method simulation refines that fit by the simulation error of the six pressures and the\n"
    "joint angles: windows of --drive-window rolled out open loop on the whole hydraulic plant\n"
    "(links, drive, soil) from the logged spool commands, tied by continuity (multiple shooting),\n"
    "the links and soil held at --machine and --soil (give the digs' soil: a wrong one biases the\n"
    "drive). Slower; its standard errors hold on long logs, where the equation error's are too small.\n"
    "It adds drive_simulation.png (the fitted rollouts against the logged pressures and angles).\n\n"
    "Writes into --out: fitted_machine.toml (usable as --machine by every command), fitted_soil.toml\n"
    "(or soil_<log>.toml per dig with --soil-per-dig), report.json (estimates with standard errors,\n"
    "base parameters, correlations, identifiability statements, residuals, held-out error),\n"
    "predictions.csv (measured and predicted ram forces per sample) and figures: forces.png,\n"
    "residuals.png, angles.png (measured against simulated joint angles) and soil.png. The fitted\n"
    "soil carries the ground line of the dig logs it was fitted on. An --out that exists and is not\n"
    "empty is refused unless --overwrite.\n\n"
    "Exit status: 0 done, 1 the fit failed numerically (nothing written), 2 bad input (nothing written),\n"
    "130 interrupted by Ctrl-C (nothing written)."
)

MIN_PRIOR_WIDTH = 1e-6
MIN_CUTOFF_HZ = 0.01
#: ``--fit``'s group of the hydraulic drive (:mod:`identification.drive`), beside the links' groups
DRIVE_GROUP = "hydraulic"


def add_parser(verbs, formatter, positive, non_negative, positive_int) -> argparse.ArgumentParser:
    """Add the ``identify`` verb to ``verbs`` (the ``exdyn`` sub-parsers)."""
    from exdyn_jax.cli.common import number_type

    # narrower priors than this overflow the prior term's weight (1 / width^2)
    # in the fit's float64 arithmetic, and pin the constants anyway
    prior_width = number_type(f"a relative width of at least {MIN_PRIOR_WIDTH:g}", lambda v: v >= MIN_PRIOR_WIDTH)
    # the spline pads each log by 1 / cutoff s: lower cutoffs smooth a log into
    # a straight line and pad it by more samples than memory holds
    cutoff = number_type(f"a frequency of at least {MIN_CUTOFF_HZ:g} Hz", lambda v: v >= MIN_CUTOFF_HZ)
    p = verbs.add_parser("identify", help="fit machine and soil parameters to recorded digs", description=DESCRIPTION,
                         formatter_class=formatter)
    p.add_argument("logs", nargs="*", metavar="LOG", help="recorded-dig CSV files (each with its .json sidecar), or machine logs with --map; none: the shipped example")
    g = p.add_argument_group("model")
    g.add_argument("--machine", default="koivo1996", metavar="NAME|FILE", help="prior machine: preset name or a TOML/JSON machine file")
    g.add_argument("--soil", default="silty_clay_1996", metavar="NAME|FILE|none",
                   help="prior soil (Alekseeva, eq. 86): 'silty_clay_1996', a soil class NAME, a soil TOML file, or 'none' (no soil terms)")
    g.add_argument("--fit", default="inertial,friction,soil", metavar="LIST",
                   help="parameter groups to fit: inertial, friction, soil, hydraulic (the drive)")
    g.add_argument("--soil-per-dig", action="store_true", help="one set of soil constants per log (the machine stays shared)")
    g.add_argument("--cut-depth", default=None, metavar="M[,M...]", help="slice depth h of each log's cut, m (one for all or one per log)")
    g = p.add_argument_group("method")
    g.add_argument("--method", choices=("ls", "equation", "simulation"), default="ls", help="estimator")
    g.add_argument("--holdout", type=int, default=None, metavar="K",
                   help="hold out the last K logs to measure the prediction error (default: 1 when there are at least 2 logs)")
    g.add_argument("--prior", type=prior_width, default=None, metavar="WIDTH",
                   help="Gaussian prior around the prior machine, relative width of every fitted constant (equation, simulation)")
    g.add_argument("--prior-weight", type=non_negative, default=1.0, metavar="W", help="weight of the prior term")
    g.add_argument("--steps", type=positive_int, default=None, metavar="N", help="iteration limit of the nonlinear fit")
    g.add_argument("--force-noise", type=positive, default=None, metavar="REL",
                   help="--method simulation: relative noise of the force sensors per sample (e.g. 0.005 for 0.5 %% "
                        "pressure noise; with pressure columns, of each pressure sensor); the angle and continuity rows "
                        "are then weighted by what that noise does to the rollouts (default: forces taken as exact)")
    g.add_argument("--optimizer", choices=("lm", "lbfgs", "adam"), default="lm",
                   help="optimiser of --method equation: lm (Levenberg-Marquardt, exdyn_jax.levenberg_marquardt), lbfgs or adam (optax; adam "
                        "with --form acceleration only)")
    g.add_argument("--window", type=positive, default=0.1, metavar="S",
                   help="window of the simulation-error fit, s (longer open-loop windows drift far from the data and can "
                        "diverge in the soil)")
    g.add_argument("--start", choices=("auto", "ls", "prior"), default="auto",
                   help="start of the simulation-error fit: 'ls', the physical machine nearest the prior with the "
                        "least-squares base parameters; 'prior', the prior machine and soil; 'auto', the one of "
                        "the two with the lower cost at the start")
    g.add_argument("--sensors", default="", metavar="LIST",
                   help="sensor terms of the simulation-error fit, comma-separated: encoder_offset, force_gain, force_bias, "
                        "delay (default: none)")
    g.add_argument("--form", choices=("integral", "acceleration"), default="integral",
                   help="equation of motion of ls and equation: 'integral' (momentum over intervals, rates only) or "
                        "'acceleration' (per sample, smoothed accelerations)")
    g.add_argument("--interval", type=positive, default=0.1, metavar="S", help="interval of the integral form, s")
    g.add_argument("--force-hold", choices=("auto", "linear", "zero-order", "linear-held"), default="auto",
                   help="how a logged force acts between samples, in the integral form and in the simulation-error "
                        "rollouts: linear (a continuously varying force), zero-order (held until the next sample), "
                        "linear-held (a faster controller's held outputs on the line between samples); auto: each "
                        "log's sidecar force_hold, else linear")
    g.add_argument("--reject", type=positive, default=None, metavar="K",
                   help="leave out least-squares equations whose residual exceeds K robust standard deviations")
    g.add_argument("--switch-fraction", type=non_negative, default=0.2, metavar="F",
                   help="leave out samples (ls, equation) and windows (simulation) where a ram force jumps by more "
                        "than F times its push limit between samples (0: keep them)")
    g.add_argument("--drive-interval", type=positive, default=0.02, metavar="S",
                   help="--fit hydraulic: interval of the pressure equations' integral form, s")
    g.add_argument("--drive-delay", choices=("fit", "zero"), default="fit",
                   help="--fit hydraulic: fit the delay of the logged spool commands behind the pressures, or take it as zero")
    g.add_argument("--drive-method", choices=("equation", "simulation"), default="equation",
                   help="--fit hydraulic: 'equation', the equation error of the pressure equations; 'simulation', that fit "
                        "refined by the simulation error of the pressures and angles (multiple shooting on the whole "
                        "hydraulic plant driven by the logged spool commands, the links and soil held at --machine and "
                        "--soil; slower, and free of the pressure noise's bias inside the valve functions)")
    g.add_argument("--drive-window", type=positive, default=None, metavar="S",
                   help="--drive-method simulation: window of the multiple shooting, s (default 0.1)")
    g.add_argument("--keep-stall", action="store_true",
                   help="use the samples where the edge is in the soil but nearly at rest (left out of ls/equation by default)")
    g = p.add_argument_group("data")
    g.add_argument("--rate", type=positive, default=None, metavar="HZ", help="resample every log to this rate (default: keep)")
    g.add_argument("--map", default=None, metavar="FILE",
                   help="LOGs are machine logs (MCAP, ROS bags, HDF5, CSV): import them with this mapping file into "
                        "--out/imported first (see 'exdyn import --help')")
    g.add_argument("--smoothing", choices=("savgol", "spline"), default="savgol", help="how qd, qdd are obtained from the angles")
    g.add_argument("--smoothing-window", type=positive, default=0.1, metavar="S", help="Savitzky-Golay window, s")
    g.add_argument("--smoothing-order", type=positive_int, default=3, metavar="N", help="Savitzky-Golay polynomial order (>= 2)")
    g.add_argument("--cutoff", type=cutoff, default=None, metavar="HZ", help="smoothing-spline cutoff, Hz (default 5)")
    g.add_argument("--angle-source", choices=("angles", "strokes"), default="angles",
                   help="joint angles from the angle columns or from the ram-length columns")
    g = p.add_argument_group("output")
    g.add_argument("--out", default="runs/id", metavar="DIR",
                   help="output folder; one that exists and is not empty is refused unless --overwrite")
    g.add_argument("--overwrite", action="store_true", help="write into a non-empty --out, replacing an earlier run's files")
    g.add_argument("--no-figures", action="store_true", help="skip the figures")
    g.add_argument("--no-progress", action="store_true", help="no progress messages")

    return p


# ----------------------------------------------------------------------------- preparing


def _list(text: str, option: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    from exdyn_jax.cli.common import UsageError

    items = tuple(x.strip() for x in text.split(",") if x.strip())
    bad = [x for x in items if x not in allowed]
    if bad:
        raise UsageError(f"{option}: unknown entry {bad[0]!r} (choose from {', '.join(allowed)})")
    return items


def _prior_soil(text: str):
    from exdyn_jax.cli.common import UsageError, load_option_file
    from exdyn_jax.config_io import ConfigError, load_soil
    from exdyn_jax.soil import AlekseevaSoil
    from exdyn_jax.soil_classes import PRESET_NAMES, soil_preset

    if text.lower() == "none":
        return None, None
    if text in PRESET_NAMES and not Path(text).exists():
        return soil_preset(text, "alekseeva"), None
    cfg = load_option_file(text, "--soil", load_soil, ConfigError, f" (and not 'none' or a soil class: {', '.join(PRESET_NAMES)})")
    if not isinstance(cfg.soil, AlekseevaSoil):
        raise UsageError(f"--soil {text}: identification fits eq. (86) (model = \"alekseeva\"), the file has a {type(cfg.soil).__name__}")
    return cfg.soil, cfg


def _prepare(args, staged: list):
    """Check every option and load every log; UsageError before any work.
    Also returns notes to print: what the data change of the options."""
    from exdyn_jax.cli.common import UsageError, check_out, machine_option
    from exdyn_jax.soil import SoilContact
    from identification.data import LogError, Smoothing, load_logs
    from identification.examples import example_logs
    from identification.identify import FIT_GROUPS, is_free_air
    from identification.simulation_error import SENSOR_TERMS

    notes: list[str] = []
    out = Path(args.out)
    check_out(out, overwrite=args.overwrite)
    machine = machine_option(args.machine)
    soil, soil_cfg = _prior_soil(args.soil)
    fit = _list(args.fit, "--fit", (*FIT_GROUPS, DRIVE_GROUP))
    if not fit:
        raise UsageError("--fit: give at least one of inertial, friction, soil, hydraulic")
    drive = DRIVE_GROUP in fit
    fit = tuple(g for g in fit if g != DRIVE_GROUP)
    if drive and machine.hydraulics is None:
        raise UsageError(f"--fit hydraulic: the prior machine {args.machine} has no [hydraulics] table")
    if drive and args.rate is not None:
        raise UsageError("--fit hydraulic: the drive fit uses each log at its own rate (the spool commands' hold); leave out --rate")
    if args.drive_method == "simulation" and not drive:
        raise UsageError("--drive-method simulation: fits the hydraulic drive; add hydraulic to --fit (e.g. --fit hydraulic)")
    if args.drive_window is not None and args.drive_method != "simulation":
        raise UsageError("--drive-window: the window of --drive-method simulation; give --drive-method simulation too")
    if soil is None and "soil" in fit:
        fit = tuple(g for g in fit if g != "soil")
        if not fit and not drive:
            raise UsageError("--fit soil needs a prior soil (--soil none was given)")
    if args.soil_per_dig and soil is None:
        raise UsageError("--soil-per-dig needs a prior soil (--soil none was given)")
    sensors = _list(args.sensors, "--sensors", SENSOR_TERMS)
    if sensors and args.method != "simulation":
        raise UsageError("--sensors: sensor terms are fitted by --method simulation only")
    if args.force_noise is not None and args.method != "simulation":
        raise UsageError("--force-noise: only --method simulation models the forces' noise (ls and equation fit the "
                         "integral or acceleration form, where it enters linearly)")
    if args.smoothing == "savgol" and args.smoothing_order < 2:
        raise UsageError(f"--smoothing-order {args.smoothing_order}: must be >= 2 (qdd needs a quadratic)")
    paths = [Path(p) for p in args.logs] or example_logs()
    pending = None
    if args.map is not None:  # machine logs: imported in memory now, written into --out/imported before loading
        from exdyn_jax.cli.common import import_for_identify

        if not args.logs:
            raise UsageError("--map: give the machine logs (LOG...) to import")
        pending = import_for_identify(paths, args.map, Path(args.out), rate=args.rate)
        paths = pending.paths
    for p in paths:
        if pending is None and not p.is_file():
            raise UsageError(f"LOG {p}: no such file")
    seen: dict[Path, Path] = {}
    for p in paths:
        # the same samples twice would be counted as independent data (standard errors too small)
        if p.resolve() in seen:
            raise UsageError(f"LOG {p}: given twice (also as {seen[p.resolve()]})")
        seen[p.resolve()] = p
    cut_depths = None
    if args.cut_depth is not None:
        try:
            cut_depths = [float(x) for x in args.cut_depth.split(",")]
        except ValueError:
            raise UsageError(f"--cut-depth {args.cut_depth!r}: expected numbers in m separated by commas") from None
        if len(cut_depths) not in (1, len(paths)):
            raise UsageError(f"--cut-depth: give one depth or one per log ({len(paths)}), got {len(cut_depths)}")
        if any(not (math.isfinite(h) and h > 0) for h in cut_depths):
            raise UsageError(f"--cut-depth {args.cut_depth}: depths must be positive finite numbers (m)")
    if args.holdout is not None and not 0 <= args.holdout < len(paths):
        raise UsageError(f"--holdout {args.holdout}: must leave at least one of the {len(paths)} logs to fit (0..{len(paths) - 1})")
    if args.smoothing == "savgol":
        smoothing = Smoothing(method="savgol", window=args.smoothing_window, order=args.smoothing_order)
    else:
        smoothing = Smoothing(method="spline", cutoff_hz=args.cutoff)
    contact = None
    if soil_cfg is not None:
        contact = soil_cfg.make_contact(0.0)  # mode, sharpness, velocity scale; each log's ground line replaces the height
    elif soil is not None:
        contact = SoilContact(ground_height=0.0)
    if pending is not None:
        staged.append(pending)  # removed again by _run if the fit does not end with its outputs written
        pending.write()
    try:
        logs = load_logs(paths, machine=machine, rate=args.rate, smoothing=smoothing, angle_source=args.angle_source, contact=contact)
    except LogError as exc:
        raise UsageError(str(exc)) from None
    # the windows of the simulation-error fit, of the held-out rollouts and of angles.png
    for log, p in zip(logs, paths):
        if round(args.window * log.sample_rate) < 1:
            raise UsageError(f"--window {args.window:g}: shorter than one sample period of {p} ({1 / log.sample_rate:g} s)")
    longest = max(float(log.t[-1] - log.t[0]) for log in logs)
    if args.window > longest:
        raise UsageError(f"--window {args.window:g}: longer than every log (the longest lasts {longest:g} s)")
    if "soil" in fit and all(is_free_air(log) for log in logs):
        notes.append("every log is in free air (sidecar free_air): the soil is not fitted and no soil file is written")
        fit = tuple(g for g in fit if g != "soil")
        if not fit and not drive:
            raise UsageError("--fit soil: every log is in free air (sidecar free_air), so there is no soil to fit")
    if fit and args.method == "simulation" and len({round(log.sample_rate, 9) for log in logs}) > 1:
        raise UsageError("--method simulation: the logs have different sample rates; give --rate HZ to resample them to one")
    drive_logs = _drive_logs(paths, logs, machine, notes) if drive else None
    if drive_logs is not None and args.drive_method == "simulation":
        drive_logs = (*drive_logs, _drive_soils(args, logs, soil, cut_depths))
    return machine, soil, fit, sensors, cut_depths, logs, paths, out, notes, drive_logs


def _drive_soils(args, logs, soil, cut_depths):
    """The simulation-error fit's logs as the plant must see them (a free-air
    log's ground line out of reach) and each one's soil with its cut geometry
    (:func:`identification.identify.log_soil`); UsageError naming a bad sidecar value."""
    from exdyn_jax.cli.common import UsageError
    from identification.drive_simulation import DEFAULT_WINDOW_S
    from identification.identify import IdentifyError, is_free_air, log_soil, without_soil

    window = DEFAULT_WINDOW_S if args.drive_window is None else args.drive_window
    if len({round(log.sample_rate, 9) for log in logs}) > 1:
        raise UsageError("--drive-method simulation: the logs have different sample rates; the multiple shooting needs "
                         "one (and the drive fit each log at its own: no --rate)")
    for log in logs:
        if round(window * log.sample_rate) < 2:
            raise UsageError(f"--drive-window {window:g}: shorter than two sample periods of {log.source} "
                             f"({1 / log.sample_rate:g} s)")
        if log.duration < window:
            raise UsageError(f"--drive-window {window:g}: longer than {log.source} ({log.duration:g} s)")
    plant_logs = [without_soil(log) if is_free_air(log) else log for log in logs]
    if soil is None:
        return plant_logs, None, None
    soils = []
    for i, log in enumerate(plant_logs):
        try:
            soils.append(log_soil(log, soil, None if cut_depths is None else cut_depths[i if len(cut_depths) > 1 else 0], i)[0])
        except IdentifyError as exc:
            raise UsageError(str(exc)) from None
    return plant_logs, soil, soils


def _drive_logs(paths, logs, machine, notes: list[str]):
    """The drive fit's signals of each log (:func:`identification.drive.drive_data`)
    and the true drive constants where every log is synthetic and names the same
    machine file (else None); UsageError naming the file and the missing column."""
    import numpy as np

    from exdyn_jax.cli.common import UsageError
    from exdyn_jax.records import RecordError, read_record
    from identification.drive import DriveError, drive_data, drive_parameter_values

    data, truths = [], []
    for p, log in zip(paths, logs):
        try:
            record = read_record(p)
            data.append(drive_data(record, log, machine))
        except (RecordError, DriveError) as exc:
            raise UsageError(str(exc)) from None
        truth = None
        if record.meta.get("source") == "simulation":
            try:
                true_machine = record.load_machine()
            except Exception:  # the sidecar's machine does not load: no truth to compare with, not an error of the fit
                true_machine = None
            if true_machine is not None and true_machine.hydraulics is not None:
                truth = drive_parameter_values(true_machine)
                if bool(true_machine.hydraulics.flow_sharing) != bool(machine.hydraulics.flow_sharing):
                    notes.append(f"{p}: the machine that simulated this log has flow sharing "
                                 f"{'on' if true_machine.hydraulics.flow_sharing else 'off'}, the prior machine "
                                 f"{'on' if machine.hydraulics.flow_sharing else 'off'}: the drive fit models the prior's")
        truths.append(truth)
    same = all(t is not None for t in truths) and all(np.array_equal(t, truths[0]) for t in truths)
    return data, (truths[0] if same else None)


# ----------------------------------------------------------------------------- outputs


def fitted_contact(logs) -> dict[str, Any]:
    """The ``[contact]`` table of a fitted soil file: the contact settings of
    the dig logs it was fitted on, with their ground line when they share one.

    Free-air logs do not count: their ground line is moved out of reach for
    the fit, and a soil file carrying it would make every dig run in air.
    When the digs' ground lines differ, the file has none and a dig uses its
    plan's."""
    import numpy as np

    from identification.identify import is_free_air

    digs = [log for log in logs if not is_free_air(log)]
    if not digs:
        return {}
    c = digs[0].contact
    out: dict[str, Any] = {"sharpness": float(np.asarray(c.sharpness)), "velocity_scale": float(np.asarray(c.velocity_scale)),
                           "mode": c.mode, "payload": bool(c.payload)}
    grounds = {float(log.ground_height) for log in digs}
    if len(grounds) == 1:
        out = {"ground_height": grounds.pop(), **out}
    return out


def _soil_products(soil) -> dict[str, float]:
    return {"k_p k_s": float(soil.k_p * soil.k_s), "k_p mu N": float(soil.k_p * soil.mu * soil.N), "k_p eps": float(soil.k_p * soil.eps)}


def _predicted_torques(machine, soil, contact, q, qd, qdd, cut):
    """Torques ``(N, 3)`` N m the fitted ``machine`` (and ``soil``, or None in
    free air) predicts at a log's smoothed motion, and the ram forces
    ``(N, 3)`` N that give them. Compiled once per log length and soil or
    none (see :func:`_predictions`)."""
    import jax

    from exdyn_jax.dynamics import inverse_dynamics
    from exdyn_jax.kinematics import tip_position, tip_velocity
    from exdyn_jax.rams import ram_forces_for_torques
    from exdyn_jax.soil import tip_force

    def one(q, qd, qdd, cut):
        if soil is None:
            tau = inverse_dynamics(machine, q, qd, qdd)
        else:
            f = tip_force(soil, contact, tip_position(machine, q), tip_velocity(machine, q, qd), cut)
            tau = inverse_dynamics(machine, q, qd, qdd, f_tip=f)
        return tau, ram_forces_for_torques(machine, q, tau)

    return jax.vmap(one)(q, qd, qdd, cut)


_predicted_torques_jit = None


def _predictions(ident) -> list[dict[str, Any]]:
    """Per log (training then held out): measured and predicted ram forces and
    torques with the fitted machine and soil, at the smoothed motion."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from identification.least_squares import joint_torques

    global _predicted_torques_jit
    if _predicted_torques_jit is None:
        # one program for every log of a length (the machine, soil and contact
        # are its arguments), not one per log: a compilation per log costs as
        # much as a whole least-squares fit once there are a few logs
        # (docs/benchmarks.md, "Compile times and the compilation cache")
        _predicted_torques_jit = jax.jit(_predicted_torques)
    out = []
    for kind, logs, soils in (("fit", ident.train, ident.soils), ("held-out", ident.holdout, ident.holdout_soils)):
        for log, soil in zip(logs, soils):
            args = (jnp.asarray(log.q), jnp.asarray(log.qd), jnp.asarray(log.qdd), jnp.asarray(log.cut_length))
            tau_pred, f_pred = _predicted_torques_jit(ident.machine, soil, None if soil is None else log.contact, *args)
            out.append({"kind": kind, "log": log, "tau_measured": joint_torques(ident.machine, log.q, log.ram_force),
                        "tau_predicted": np.asarray(tau_pred), "force_predicted": np.asarray(f_pred)})
    return out


def _predictions_csv(preds) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    names = ("boom", "arm", "bucket")
    w.writerow(["log", "kind", "t"] + [f"F_{n}_measured" for n in names] + [f"F_{n}_predicted" for n in names]
               + [f"tau_{n}_measured" for n in names] + [f"tau_{n}_predicted" for n in names])
    for i, p in enumerate(preds):
        log = p["log"]
        name = log.source.parent.name + "/" + log.source.name if log.source is not None else f"log{i}"
        for k in range(len(log)):
            w.writerow([name, p["kind"], repr(float(log.t[k]))] + [repr(float(x)) for x in log.ram_force[k]]
                       + [repr(float(x)) for x in p["force_predicted"][k]] + [repr(float(x)) for x in p["tau_measured"][k]]
                       + [repr(float(x)) for x in p["tau_predicted"][k]])
    return buf.getvalue()


def _report(ident, paths, logs, wall_s: float) -> dict[str, Any]:
    import numpy as np

    from exdyn_jax import __version__

    f = lambda x: None if x is None or not np.isfinite(x) else float(x)
    res = ident.result
    estimator = res.as_dict()
    report: dict[str, Any] = {
        "exdyn_version": __version__,
        "verb": "identify",
        "method": ident.method,
        "options": ident.options,
        "logs": [{**log.to_dict(), "role": "held-out" if log in ident.holdout else "fit"} for log in logs],
        "cut_geometry": ident.soil_sources,
        "samples_used_by_equation_error": [int(np.sum(m)) for m in ident.masks],
        "base_parameters": [
            {"name": n, "estimate": f(e), "std_error": f(s),
             "relative_std_error": f(s / abs(e)) if e and np.isfinite(e) and np.isfinite(s) else None}
            for n, e, s in zip(ident.base_names, ident.base_estimate, ident.base_std_error)
        ],
        "least_squares": ident.ls.as_dict(),
        "estimator": estimator,
        "identifiability": {
            "undetermined": list(getattr(res, "undetermined", ())),
            "least_squares_undetermined": list(ident.ls.undetermined),
            "singular_values": [f(x) for x in np.asarray(getattr(res, "singular_values", ident.ls.singular_values))],
        },
        "soil": [None if s is None else {"log": str(log.source) if log.source else None, **_soil_products(s)}
                 for log, s in zip(ident.train, ident.soils)],
        "held_out": ident.holdout_error,
        "timing_s": {**{k: float(v) for k, v in ident.timing.items()}, "total": wall_s},
    }
    return report


def _plot(ident, preds, d: Path, say=lambda msg: None) -> None:
    import numpy as np

    from exdyn_jax.names import JOINT_NAMES
    from exdyn_jax.plotting import new_figure, save_figure

    ram_names = ("boom", "arm", "bucket")
    # forces: measured against predicted, per ram, logs one after another
    fig = new_figure((10, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    labelled: set[str] = set()
    for p, t in zip(preds, _end_to_end([p["log"] for p in preds])):
        log = p["log"]
        label = "predicted (held out)" if p["kind"] == "held-out" else "predicted (fit)"
        for j, ax in enumerate(axes):
            ax.plot(t, log.ram_force[:, j] / 1e3, color="0.6", lw=0.8, label=None if "measured" in labelled else "measured")
            ax.plot(t, p["force_predicted"][:, j] / 1e3, color="C1" if p["kind"] == "held-out" else "C0", lw=1.0,
                    label=None if label in labelled else label)
            ax.axvline(t[-1] + 0.5 * LOG_GAP_S, color="0.85", lw=0.8)
        labelled |= {label, "measured"}
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"F {ram_names[j]} (kN)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"ram forces: measured and predicted by the fitted machine ({ident.method})")
    axes[-1].set_xlabel("time, logs one after another (s)")
    save_figure(fig, d / "forces.png")

    # residuals of the joint torques
    fig = new_figure((10, 6))
    axes = fig.subplots(3, 2, gridspec_kw={"width_ratios": [3, 1]})
    for p, t in zip(preds, _end_to_end([p["log"] for p in preds])):
        r = (p["tau_measured"] - p["tau_predicted"]) / 1e3
        for j in range(3):
            axes[j, 0].plot(t, r[:, j], lw=0.6, color="C1" if p["kind"] == "held-out" else "C0")
    allr = np.concatenate([(p["tau_measured"] - p["tau_predicted"]) / 1e3 for p in preds])
    for j in range(3):
        axes[j, 0].set_ylabel(f"{JOINT_NAMES[j]} (kN m)")
        axes[j, 0].grid(alpha=0.3)
        axes[j, 1].hist(allr[:, j], bins=60, color="C0")
        axes[j, 1].set_yticks([])
    axes[0, 0].set_title("joint-torque residual, measured - predicted (blue: fit, orange: held out)")
    axes[-1, 0].set_xlabel("time, logs one after another (s)")
    save_figure(fig, d / "residuals.png")

    # joint angles: measured against the open-loop simulation of the fitted machine, in windows
    say(f"figures: simulating the joint angles open loop in {sim_window(ident):g} s windows (compiling the rollout on the "
        f"first run; cached afterwards)")
    save_figure(plot_angles(_simulated_angles(ident), sim_window(ident), ident.method), d / "angles.png")
    if any(s is not None for s in ident.soils):
        save_figure(plot_soil(soil_entries(ident), per_dig=bool(ident.options["soil_per_dig"]), method=ident.method), d / "soil.png")


#: gap between consecutive logs on the figures' shared time axis, s
LOG_GAP_S = 0.2


def _end_to_end(logs) -> list:
    """Each log's times on one axis, the logs one after another ``LOG_GAP_S``
    apart (a separator line goes in the middle of each gap)."""
    import numpy as np

    out, offset = [], 0.0
    for log in logs:
        t = np.asarray(log.t) - log.t[0] + offset
        out.append(t)
        offset = t[-1] + LOG_GAP_S
    return out


def plot_angles(sim, window_s: float, method: str):
    """Measured joint angles against the fitted machine's open-loop rollouts
    from each window's start, logs one after another; ``sim`` as
    :func:`_simulated_angles` returns it. Returns the Figure.

    The measured line is drawn above the simulated one (dashed, thin), so
    that it stays visible where the two agree."""
    from exdyn_jax.names import JOINT_NAMES
    from exdyn_jax.plotting import new_figure

    fig = new_figure((10, 7))
    axes = fig.subplots(3, 1, sharex=True)
    labelled: set[str] = set()
    for (log, q_sim, kind), t in zip(sim, _end_to_end([log for log, _, _ in sim])):
        sim_label = "simulated, held-out log" if kind == "held-out" else "simulated, fitted log"
        for j, ax in enumerate(axes):
            ax.plot(t[: q_sim.shape[0]], q_sim[:, j], color="C1" if kind == "held-out" else "C0", lw=1.6, zorder=2,
                    label=sim_label if sim_label not in labelled else None)
            ax.plot(t, log.q_measured[:, j], color="k", lw=0.7, ls=(0, (4, 2)), zorder=3,
                    label="measured" if "measured" not in labelled else None)
            ax.axvline(t[-1] + 0.5 * LOG_GAP_S, color="0.85", lw=0.8)
        labelled |= {sim_label, "measured"}
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"{JOINT_NAMES[j]} (rad)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"joint angles: measured, and simulated open loop by the fitted machine ({method}) from the measured "
                      f"state every {window_s:g} s", fontsize=10)
    axes[-1].set_xlabel("time, logs one after another (s)")
    return fig


def soil_entries(ident) -> list[dict[str, Any]]:
    """One entry per dig, fitted then held out, for :func:`plot_soil`: its
    label, role, the soil products the fit gives it (or uses to predict it,
    held out) and least squares' estimate with its standard error."""
    import numpy as np

    per_dig = ident.ls.soil_by_dig()
    shared = not ident.options["soil_per_dig"]
    out = []
    g = 0
    for kind, logs, soils in (("fit", ident.train, ident.soils), ("held-out", ident.holdout, ident.holdout_soils)):
        for i, (log, s) in enumerate(zip(logs, soils)):
            if s is None:
                continue
            ls = {}
            if kind == "fit":
                entry = per_dig.get(0 if shared else g, {})
                for name in _soil_products(s):
                    hit = next(((e, se) for n, (e, se) in entry.items() if n.startswith(name)), None)
                    if hit is not None and np.isfinite(hit[0]):
                        ls[name] = (float(hit[0]), float(hit[1]))
                g += 1
            label = log.source.parent.name if log.source is not None else f"log {i}"
            out.append({"label": label, "kind": kind, "products": _soil_products(s), "least_squares": ls})
    return out


def plot_soil(entries, *, per_dig: bool, method: str):
    """The soil products of eq. (86) of every dig (bars: the fit's values, for
    a held-out dig the values used to predict it; points: least squares with
    two standard errors). Returns the Figure."""
    import numpy as np

    from exdyn_jax.plotting import new_figure
    from identification.regressor import PARAMETER_NAMES, PARAMETER_UNITS

    units = dict(zip(PARAMETER_NAMES, PARAMETER_UNITS))
    fig = new_figure((9, 4.8))
    axes = fig.subplots(1, 3)
    labels = [e["label"] for e in entries]
    legend: dict[str, Any] = {}
    held_label = "held out: the values used to predict it" + ("" if not per_dig else " (mean of the fitted digs)")
    for k, name in enumerate(("k_p k_s", "k_p mu N", "k_p eps")):
        ax = axes[k]
        seen: set[str] = set()
        for x, e in enumerate(entries):
            held = e["kind"] == "held-out"
            lab = held_label if held else f"fitted ({method})"
            ax.bar([x], [e["products"][name]], color="C1" if held else "C0", alpha=0.7, hatch="//" if held else None,
                   label=lab if lab not in seen else None)
            seen.add(lab)
            if name in e["least_squares"]:
                est, se = e["least_squares"][name]
                lab = "least squares, 2 standard errors"
                ax.errorbar([x], [est], yerr=[2 * se if np.isfinite(se) else 0], fmt="o", color="C3",
                            label=lab if lab not in seen else None)
                seen.add(lab)
        ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=8)
        ax.set_title(name, fontsize=10)
        ax.set_ylabel(f"{name} ({units[name]})")
        ax.grid(alpha=0.3)
        for h, lab in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(lab, h)
    # below the axes, not over one of them: the held-out entry's text is long
    fig.legend(list(legend.values()), list(legend), loc="outside lower center", ncol=3, fontsize=7)
    n_fit = sum(e["kind"] == "fit" for e in entries)
    fig.suptitle("soil constants of eq. (86), " + ("fitted per dig" if per_dig else f"one set shared by the {n_fit} fitted digs"))
    return fig


def sim_window(ident) -> float:
    return float(ident.options.get("window_s", 1.0))


def _simulated_angles(ident):
    """Per log: the measured log, the angles of open-loop rollouts of the fitted
    machine from the smoothed state at each window start, driven by the logged
    forces, and the log's role."""
    import jax.numpy as jnp
    import numpy as np

    from exdyn_jax.simulation import rollout

    out = []
    for kind, logs, soils in (("fit", ident.train, ident.soils), ("held-out", ident.holdout, ident.holdout_soils)):
        for log, soil in zip(logs, soils):
            m = max(2, int(round(sim_window(ident) * log.sample_rate)))
            pieces = []
            for s in range(0, len(log) - 1, m):
                e = min(s + m, len(log) - 1)
                traj = rollout(ident.machine, jnp.asarray(log.q[s]), jnp.asarray(log.qd[s]), jnp.asarray(log.ram_force[s:e]),
                               1.0 / log.sample_rate, soil, None if soil is None else log.contact, float(log.cut_length[s]))
                pieces.append(np.asarray(traj.q)[:-1])
            q_sim = np.concatenate(pieces)
            out.append((log, q_sim, kind))
    return out


# ----------------------------------------------------------------------------- run


def run(args) -> int:
    """Run ``exdyn identify``; returns the exit status."""
    from exdyn_jax.cli.common import float64

    with float64():
        return _run(args)


def _run(args) -> int:
    """``exdyn identify``; with ``--map``, the logs imported into ``--out``
    stay only when the fit's own outputs are written too."""
    staged: list = []
    status = 1
    try:
        status = _identify(args, staged)
        return status
    finally:
        if status != 0:  # an error, a failed fit or Ctrl-C: nothing of this run stays
            for pending in staged:
                pending.discard()


def _identify(args, staged: list) -> int:
    from exdyn_jax.cli.common import UsageError, json_safe, stamped_progress, write_run
    from exdyn_jax.io import atomic_write_text
    from exdyn_jax.config_io import save_soil
    from exdyn_jax.machine import save_machine
    from identification.identify import IdentifyError, identify
    from identification.regressor import TooFewEquations

    prog = "exdyn identify"
    t_start = time.perf_counter()
    try:
        machine, soil, fit, sensors, cut_depths, logs, paths, out, notes, drive_logs = _prepare(args, staged)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    for note in notes:
        print(f"{prog}: note: {note}", file=sys.stderr)
    if not args.logs:
        print(f"{prog}: no LOG given: fitting the shipped example ({len(paths)} logs in {paths[0].parent.parent})", file=sys.stderr)
    say = (lambda msg: None) if args.no_progress else stamped_progress(t_start)
    try:
        options = _fit_options(args)
    except ValueError as exc:  # the option objects name the field
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    ident = None
    if fit:
        try:
            ident = identify(logs, machine, soil, method=args.method, fit=fit, soil_per_dig=args.soil_per_dig, holdout=args.holdout,
                             cut_depths=cut_depths, hold=None if args.force_hold == "auto" else args.force_hold, sensors=sensors,
                             force_noise=args.force_noise, start=args.start, optimizer=args.optimizer,
                             steps=None if args.method == "simulation" else args.steps, progress=say, **options)
        except IdentifyError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        except TooFewEquations as exc:  # the logs, as resampled and selected, cannot determine the parameters
            hint = (" (a larger --reject)" if args.reject is not None else
                    " (longer logs, or a higher --rate)" if args.rate is not None else " (longer or more logs)")
            print(f"{prog}: error: {exc}{hint}", file=sys.stderr)
            return 2
        except FloatingPointError as exc:  # a fit's cost went non-finite: not an input error, but no traceback either
            print(f"{prog}: the fit failed: {exc} (nothing written; try --method ls, or a wider --prior)", file=sys.stderr)
            return 1
    drive_fit, drive_time, drive_time_sim, simulated, held_drive = None, 0.0, 0.0, None, None
    if drive_logs is not None:
        from identification.drive import PRESSURE_WINDOW_S, DriveError, drive_parameter_values, fit_drive, pressure_errors

        # the links' convention: the last log held out when there are two or more, the last --holdout K else
        n_logs = len(drive_logs[0])
        n_held = (1 if n_logs >= 2 else 0) if args.holdout is None else args.holdout
        train, held = drive_logs[0][:n_logs - n_held], drive_logs[0][n_logs - n_held:]
        t0 = time.perf_counter()
        try:
            drive_fit = fit_drive(train, machine, interval_s=args.drive_interval, fit_delay=args.drive_delay == "fit", progress=say)
        except DriveError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        if args.drive_method == "simulation":
            from identification.drive_simulation import DEFAULT_WINDOW_S, fit_drive_simulation

            plant_logs, drive_soil, drive_soils = drive_logs[2]
            n_train = len(train)
            try:
                drive_fit = fit_drive_simulation(
                    plant_logs[:n_train], train, machine, start=drive_fit, soil=drive_soil,
                    log_soils=None if drive_soils is None else drive_soils[:n_train],
                    window_s=DEFAULT_WINDOW_S if args.drive_window is None else args.drive_window,
                    fit_delay=args.drive_delay == "fit", progress=say)
            except DriveError as exc:
                print(f"{prog}: error: {exc}", file=sys.stderr)
                return 2
            except FloatingPointError as exc:
                print(f"{prog}: the fit failed: {exc} (nothing written; try --drive-method equation)", file=sys.stderr)
                return 1
        drive_time = time.perf_counter() - t0
        say(f"drive: simulating the pressures open loop in {PRESSURE_WINDOW_S:g} s windows, fitted and prior drive")
        t0 = time.perf_counter()

        def simulated_rms(data):
            rms = {"fitted": pressure_errors(machine, drive_fit.estimate, data),
                   "prior": pressure_errors(machine, drive_parameter_values(machine), data)}
            return {"window_s": PRESSURE_WINDOW_S,
                    "what": "RMS of the simulated minus the logged pressures, each window started from the logged ones",
                    "rms_pa": {k: {n: {"head": float(v[j, 0]), "rod": float(v[j, 1])} for j, n in enumerate(("boom", "arm", "bucket"))}
                               for k, v in rms.items()}}

        simulated = simulated_rms(train)
        if held:
            held_drive = {"logs": [d.source for d in held], "simulated_pressures": simulated_rms(held)}
        drive_time_sim = time.perf_counter() - t0
    fitted_machine = ident.machine if ident is not None else machine
    if drive_fit is not None:  # the links' fit with the drive's
        fitted_machine = dataclasses.replace(fitted_machine, hydraulics=drive_fit.machine.hydraulics)
    preds = None
    if ident is not None:
        say("predicting every log's ram forces with the fitted machine (compiling the prediction program on the first run; "
            "cached afterwards)")
        preds = _predictions(ident)
        report = _report(ident, paths, logs, time.perf_counter() - t_start)
    else:
        report = _drive_only_report(args, paths, logs, time.perf_counter() - t_start)
    if drive_fit is not None:
        report["options"] = {**report["options"], "fit": [*report["options"]["fit"], DRIVE_GROUP],
                             "drive_interval_s": float(args.drive_interval), "drive_delay": args.drive_delay,
                             "drive_method": args.drive_method,
                             "drive_window_s": None if args.drive_method != "simulation" else drive_fit.window_s}
        report["hydraulic"] = {**drive_fit.as_dict(drive_logs[1]), "logs": [d.source for d in train],
                               "truth": "the machine file of the synthetic logs' sidecars" if drive_logs[1] is not None else None}
        report["hydraulic"]["drive_method"] = args.drive_method
        report["hydraulic"]["simulated_pressures"] = simulated
        report["hydraulic"]["held_out"] = held_drive
        report["timing_s"]["drive_s"] = drive_time
        report["timing_s"]["drive_pressures_s"] = drive_time_sim
        report["timing_s"]["total"] = time.perf_counter() - t_start

    def writer(d: Path) -> None:
        save_machine(fitted_machine, d / "fitted_machine.toml")
        if ident is not None:
            fitted = [s for s in ident.soils if s is not None]
            if fitted:
                if args.soil_per_dig:
                    for log, s in zip(ident.train, ident.soils):
                        if s is None:
                            continue
                        save_soil(d / f"soil_{log.source.parent.name if log.source else 'log'}_{log.source.stem if log.source else ''}.toml",
                                  s, fitted_contact([log]))
                else:
                    save_soil(d / "fitted_soil.toml", fitted[0], fitted_contact(ident.train))
            atomic_write_text(d / "predictions.csv", _predictions_csv(preds))
            if not args.no_figures:
                _plot(ident, preds, d, say)
        if drive_fit is not None and not args.no_figures:
            from exdyn_jax.plotting import save_figure

            # the pressure equations of the equation-error fit (the simulation-error fit's start)
            save_figure(plot_drive_fit(getattr(drive_fit, "start", None) or drive_fit, drive_logs[0], machine), d / "drive.png")
            save_figure(plot_drive_pressures(drive_fit, drive_logs[0], machine), d / "pressures.png")
            if hasattr(drive_fit, "angle_rms"):  # the simulation-error fit's own windows
                save_figure(plot_drive_simulation(drive_fit), d / "drive_simulation.png")
        names = sorted(p.name for p in d.iterdir())
        report["files"] = sorted([*names, "report.json"])
        atomic_write_text(d / "report.json", json.dumps(json_safe(report), indent=2, allow_nan=False) + "\n")

    say(f"writing {out}")
    names = write_run(prog, out, writer, ours=tuple(p.out.name for p in staged))
    if ident is not None:
        print(_summary_table(ident))
    if drive_fit is not None:
        if ident is not None:
            print()
        print(drive_summary_table(drive_fit, drive_logs[1]))
        for what, sim in (("", simulated), (", held-out logs", None if held_drive is None else held_drive["simulated_pressures"])):
            if sim is not None:
                worst = {k: max([x for c in v.values() for x in c.values() if math.isfinite(x)], default=math.nan) / 1e6
                         for k, v in sim["rms_pa"].items()}
                print(f"  simulated pressures ({sim['window_s']:g} s windows{what}), worst chamber's RMS error: "
                      f"{worst['fitted']:.3g} MPa fitted, {worst['prior']:.3g} MPa prior")
    print(f"\nwrote {out}/: {' '.join(names)}")
    return 0


def _drive_only_report(args, paths, logs, wall_s: float) -> dict[str, Any]:
    """report.json of a fit of the drive alone (``--fit hydraulic``)."""
    from exdyn_jax import __version__

    return {"exdyn_version": __version__, "verb": "identify", "method": "drive",
            "options": {"fit": []},
            "logs": [{**log.to_dict(), "role": "fit"} for log in logs], "timing_s": {"total": wall_s}}


def drive_summary_table(drive_fit, truth=None) -> str:
    """The drive fit's estimates as printed by ``exdyn identify`` (with the true values when known)."""
    import numpy as np

    head = f"  {'drive parameter':28s} {'estimate':>12s} {'std error':>11s} {'unit':>11s}" + (f" {'true':>12s}" if truth is not None else "")
    simulation = hasattr(drive_fit, "angle_rms")  # an identification.drive_simulation.DriveSimulationFit
    what = ("simulation error of the pressures and angles (from the equation-error fit)" if simulation
            else "equation error of the pressure equations")
    lines = [f"exdyn identify: hydraulic drive, {what}", "", head]
    for i, (n, u) in enumerate(zip(drive_fit.names, drive_fit.units)):
        e, s = drive_fit.estimate[i], drive_fit.std_error[i]
        se = "held" if not drive_fit.fitted[i] else "undetermined" if not np.isfinite(s) else f"{s:11.3g}"
        lines.append(f"  {n:28s} {e:12.5g} {se:>11s} {u:>11s}" + (f" {truth[i]:12.5g}" if truth is not None else ""))
    for statement in drive_fit.undetermined:
        lines.append(f"  note: {statement}")
    if simulation:
        lines.append(f"  fit RMS: angles {', '.join(f'{1e3 * x:.3g}' for x in drive_fit.angle_rms)} mrad; pressures "
                     f"{np.min(drive_fit.pressure_rms) / 1e3:.3g} to {np.max(drive_fit.pressure_rms) / 1e3:.3g} kPa "
                     f"(residual variance {drive_fit.residual_variance:.3g})")
        if drive_fit.misfit is not None:
            lines.append(f"  warning: {drive_fit.misfit}")
    return "\n".join(lines)


def plot_drive_pressures(drive_fit, data, machine):
    """Per ram, the logged chamber pressures against those the fitted drive
    simulates open loop in windows from the logged ones
    (:func:`identification.drive.simulated_pressures`), logs one after
    another. Returns the Figure."""
    import numpy as np

    from exdyn_jax.names import RAMS
    from exdyn_jax.plotting import new_figure
    from identification.drive import PRESSURE_WINDOW_S, simulated_pressures

    fig = new_figure((10, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    offset = 0.0
    for k, d in enumerate(data):
        ph, pr = simulated_pressures(machine, drive_fit.estimate, d)
        t = d.t - d.t[0] + offset
        for j, ax in enumerate(axes):
            for c, (chamber, logged, sim, color) in enumerate((("head", d.p_head, ph, "C0"), ("rod", d.p_rod, pr, "C1"))):
                ax.plot(t, logged[:, j] / 1e6, color="0.55", lw=0.6, label="logged" if (k, c) == (0, 0) else None)
                ax.plot(t, sim[:, j] / 1e6, color=color, lw=0.9, ls=(0, (4, 2)),
                        label=f"simulated, {chamber} chamber" if k == 0 else None)
        offset = float(t[-1]) + LOG_GAP_S
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"{RAMS[j]} (MPa)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"chamber pressures: logged, and simulated by the fitted drive from the logged motion and spool "
                      f"commands,\nrestarted from the logged pressures every {PRESSURE_WINDOW_S:g} s", fontsize=10)
    axes[-1].set_xlabel("time, logs one after another (s)")
    return fig


def plot_drive_simulation(drive_fit):
    """The simulation-error fit's windows (:func:`identification.drive_simulation.simulate_drive_windows`):
    per ram, the logged chamber pressures and the fitted rollouts', and the
    simulated minus logged joint angles, logs one after another. Returns the Figure."""
    import numpy as np

    from exdyn_jax.names import RAMS
    from exdyn_jax.plotting import new_figure
    from identification.drive_simulation import simulate_drive_windows

    sim = simulate_drive_windows(drive_fit)
    fig = new_figure((10, 9))
    axes = fig.subplots(4, 1, sharex=True)
    offset, last_log = 0.0, None
    t0 = {}
    for w in range(sim["t"].shape[0]):
        log = int(sim["log_index"][w])
        if log != last_log:
            if last_log is not None:
                offset = end + LOG_GAP_S
            t0[log] = float(sim["t"][w, 0]) - offset
            last_log = log
        t = sim["t"][w] - t0[log]
        end = float(t[-1])
        for j, ax in enumerate(axes[:3]):
            for c, color in ((0, "C0"), (1, "C1")):
                k = 3 + 3 * c + j
                ax.plot(t, sim["measured"][w, :, k] / 1e6, color="0.55", lw=0.6, label="logged" if (w, c) == (0, 0) else None)
                ax.plot(t, sim["predicted"][w, :, k] / 1e6, color=color, lw=0.9, ls=(0, (4, 2)),
                        label=f"simulated, {('head', 'rod')[c]} chamber" if w == 0 else None)
        for j in range(3):
            axes[3].plot(t, 1e3 * (sim["predicted"][w, :, j] - sim["measured"][w, :, j]), color=f"C{j}", lw=0.5,
                         label=("boom", "arm", "bucket")[j] if w == 0 else None)
    for j, ax in enumerate(axes[:3]):
        ax.set_ylabel(f"{RAMS[j]} (MPa)")
    axes[3].set_ylabel("angle: simulated\n- logged (mrad)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[3].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"simulation-error fit: the fitted plant's rollouts from the logged spool commands, windows of "
                      f"{drive_fit.window_s:g} s tied by continuity", fontsize=10)
    axes[-1].set_xlabel("time, logs one after another (s)")
    return fig


def plot_drive_fit(drive_fit, data, machine):
    """Per ram, the two sides of the fitted pressure equations over each interval
    (``1/beta int V dp`` measured against the flow volume the fitted drive
    gives), head and rod chambers, logs one after another. Returns the Figure."""
    import numpy as np

    from exdyn_jax.plotting import new_figure
    from identification.drive import drive_equation_sides

    fig = new_figure((10, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    offset = 0.0
    for k, d in enumerate(data):
        t, lhs, rhs = drive_equation_sides(drive_fit, d, machine)
        t = t - d.t[0] + offset
        # a gap where intervals were left out, not a line across it
        gap = np.flatnonzero(np.diff(t) > 1.5 * drive_fit.interval_s) + 1
        t, lhs, rhs = (np.insert(x.astype(float), gap, np.nan, axis=0) for x in (t, lhs, rhs))
        for j, ax in enumerate(axes):
            for c, (chamber, color) in enumerate((("head", "C0"), ("rod", "C1"))):
                ax.plot(t, 1e3 * lhs[:, j, c], ".", ms=2, color="0.4", label="measured, 1/beta int V dp" if (k, c) == (0, 0) else None)
                ax.plot(t, 1e3 * rhs[:, j, c], lw=0.9, color=color, label=f"fitted drive, {chamber} chamber" if k == 0 else None)
        offset = float(d.t[-1] - d.t[0]) + offset + LOG_GAP_S
    for j, ax in enumerate(axes):
        ax.set_ylabel(f"{('boom', 'arm', 'bucket')[j]} (L)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(f"pressure equations over {drive_fit.interval_s:g} s intervals: compressed volume against the fitted "
                      "drive's net flow", fontsize=10)
    axes[-1].set_xlabel("time, logs one after another (s)")
    return fig


def _fit_options(args) -> dict:
    """The option objects of :func:`identification.identify.identify` from
    ``exdyn identify``'s options (``--steps`` is the simulation-error fit's
    step limit with ``--method simulation``, else the equation-error fit's)."""
    from identification.options import Equations, Prior, Selection, Shooting, Solver

    return dict(
        selection=Selection(exclude_stall=not args.keep_stall, switch_fraction=args.switch_fraction or None, reject=args.reject),
        equations=Equations(form=args.form, interval_s=args.interval),
        prior=Prior(args.prior, args.prior_weight),
        shooting=Shooting(window_s=args.window),
        solver=Solver(max_steps=args.steps) if args.method == "simulation" and args.steps is not None else Solver(),
    )


def _summary_table(ident) -> str:
    import numpy as np

    n = len(ident.train)
    lines = [f"exdyn identify: {ident.method}, {n} log{'s' if n != 1 else ''} fitted, {len(ident.holdout)} held out", "",
             f"  {'base parameter':44s} {'estimate':>12s} {'std error':>10s}"]
    for n, e, s in zip(ident.base_names, ident.base_estimate, ident.base_std_error):
        rel = f"{100 * s / abs(e):9.2f}%" if np.isfinite(s) and np.isfinite(e) and e else "  undetermined"
        lines.append(f"  {n[:44]:44s} {e:12.5g} {rel}")
    if ident.holdout_error:
        tq = ident.holdout_error.get("torque", {})
        rel = tq.get("relative_rms")
        if rel:
            lines.append("")
            lines.append("  held-out torque error (RMS / RMS measured): " + ", ".join(f"{x:.3f}" if x is not None else "-" for x in rel))
        integ = (ident.holdout_error.get("integral") or {}).get("relative_rms")
        if integ:
            lines.append("  held-out integral-form error (RMS / RMS measured): "
                         + ", ".join(f"{x:.3f}" if x is not None else "-" for x in integ))
    return "\n".join(lines)
