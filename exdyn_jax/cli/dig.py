"""``exdyn dig``: one closed-loop dig, summarised next to the paper's figure.

``exdyn dig`` runs a closed-loop dig (by default the paper's experiment: the
``koivo1996`` excavator in the paper's silty clay, the printed gains read as
computed-torque gains, +10 % mass offset in the controller's model, 1 kHz
control with RK4 at 1 ms), prints a summary table next to the paper's figure,
and writes figures, a run log in the recorded-dig format and ``summary.json``
into the output folder. See ``exdyn dig --help``. Registered as a verb of the
``exdyn`` command (:mod:`exdyn_jax.cli.main`); the run itself and the files it
writes are :mod:`exdyn_jax.dig_run`'s, shared with
:func:`identification.examples.record_digs`.

Every input is checked before anything is simulated or written; a bad input
prints one ``exdyn dig: error: ...`` line naming the option or file and exits
with status 2. A run that diverges (its state turns non-finite: numerics)
still writes its outputs (marked in ``summary.json``) and exits with status 1.
A run in which a joint stalls (the machine cannot do the dig: physics) runs to
its end, says when, which joint and which limit held its ram, and exits with 0.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

from exdyn_jax.cli.common import (
    UsageError,
    check_out,
    float64,
    gains_option,
    load_option_file,
    machine_option,
    number_type,
    write_run,
)
from exdyn_jax.names import GAIN_CHOICES, PAPER_MSE

__all__ = ["MAX_CONTROL_PERIODS", "MAX_RK4_STEPS", "SOIL_PRESET", "add_parser", "run"]

SOIL_PRESET = "silty_clay_1996"

# A run records every control period in memory (some 30 float64 signals each):
# a bound that a typo in --rate or --duration meets long before the machine's
# memory does, and a real study (hours at 1 kHz) does not.
MAX_CONTROL_PERIODS = 1e7
# likewise for the integration steps, which cost time rather than memory
MAX_RK4_STEPS = 1e9

_mass_offset = number_type("greater than -1", lambda v: v > -1)
_seed = number_type("a non-negative integer", lambda v: v >= 0, int)


def add_parser(verbs, formatter, positive, non_negative, positive_int) -> argparse.ArgumentParser:
    """Add the ``dig`` verb to ``verbs`` (the ``exdyn`` sub-parsers)."""
    dig = verbs.add_parser(
        "dig",
        help="simulate a closed-loop dig (default: the paper's experiment) and write figures, logs and a summary",
        description=(
            "Simulate a closed-loop dig and summarise it next to the paper's figure (MSE 8.095e-4 rad^2).\n\n"
            "Default: machine koivo1996, soil silty_clay_1996, the planned 5 s dig of the default plan,\n"
            "the printed gains Kp = 638 863, Kv = 800 read as computed-torque gains, +10 % mass offset,\n"
            "1 kHz control, RK4 at 1 ms, float64.\n\n"
            "Writes into --out: fig5.png (edge path and x/z errors, the paper's Fig. 5), joints.png,\n"
            "rams.png, soil.png, the run log dig.csv + dig.json (recorded-dig format, controller rate,\n"
            "noise-free), gains.toml (the gains used) and summary.json. With --record also a noisy\n"
            "sensor log record.csv + record.json and the true machine and soil (true_machine.toml,\n"
            "true_soil.toml). An --out that exists and is not empty is refused unless --overwrite.\n\n"
            "The summary names the reading of the printed gains that ran and the option for the other;\n"
            "a soil whose ground line the planned edge path never goes below is refused (--soil none runs\n"
            "in free air).\n\n"
            "A joint stalls when its tracking error stays above 0.05 rad for 0.2 s while its ram is at a\n"
            "limit (its force limit, or the cushion at a stroke end): the machine cannot do the dig. The\n"
            "run goes on to its end; the summary says when the stall began, which joint and which limit.\n"
            "A run diverges when its state turns non-finite (numerics): it stops there.\n\n"
            "Exit status: 0 ok (a stalled dig included), 1 the run diverged (outputs still written),\n"
            "2 bad input (nothing written), 130 interrupted by Ctrl-C (nothing written)."
        ),
        formatter_class=formatter,
    )
    g = dig.add_argument_group("model")
    g.add_argument("--machine", default="koivo1996", metavar="NAME|FILE",
                   help="machine: preset name (koivo1996, koivo1996_centroidal) or a TOML/JSON machine file")
    g.add_argument("--soil", default=SOIL_PRESET, metavar="NAME|FILE",
                   help="soil: 'silty_clay_1996' (the paper's), a soil class NAME[:MODEL] (dry_sand, dense_sand, "
                        "sandy_loam, silty_clay, soft_clay, medium_clay, stiff_clay, gravel; MODEL alekseeva, fee or "
                        "zelenin, default alekseeva), 'none' (free air) or a soil TOML file ([soil] and optional [contact])")
    g.add_argument("--actuator", choices=("force", "hydraulic"), default="force",
                   help="force: the paper's rams as ideal force sources; hydraulic: valve-controlled rams "
                        "with pressure dynamics, reliefs and end stops (the machine's [hydraulics] table), the "
                        "controller's ram forces turned into spool commands by an inner loop")
    g.add_argument("--pump", choices=("shared", "ideal"), default="shared",
                   help="with --actuator hydraulic: shared = a pump of limited flow (the [hydraulics] pump_flow) whose "
                        "flow the valves share when they ask for more; ideal = unlimited flow at supply pressure (the "
                        "reference configuration)")
    g = dig.add_argument_group("controller")
    g.add_argument("--gains", default="paper-acceleration", metavar="NAME|FILE",
                   help=f"gains: one of {', '.join(GAIN_CHOICES)} or a gains TOML file ([gains] space, kp, kd, kf)")
    g.add_argument("--kf", type=non_negative, default=None, metavar="KF",
                   help="load-force gain on every joint (default: the gains' own, 0 for the named gains)")
    g.add_argument("--mass-offset", type=_mass_offset, default=None, metavar="FRAC",
                   help="mass offset of the controller's nominal model as a fraction (default: the gains file's "
                        "mass_offset, else 0.1 = the paper's +10 %%)")
    g.add_argument("--rate", type=positive, default=1000.0, metavar="HZ", help="controller rate, Hz")
    g.add_argument("--inner-loop", choices=("force", "velocity"), default="force",
                   help="with --actuator hydraulic: force = a ram-force loop on the measured pressures plus a flow "
                        "feedforward; velocity = the outer loop commands ram speeds through a fixed "
                        "spool-to-speed map (the gains' kp, kd then unused)")
    g.add_argument("--inner-bandwidth", type=positive, default=None, metavar="RAD/S",
                   help="with --actuator hydraulic: the force loop's bandwidth, rad/s (default 60)")
    g = dig.add_argument_group("path")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--plan", default=None, metavar="FILE",
                     help="dig plan TOML file ([plan] with every DigPlan field) (default: the built-in plan "
                          "for the soil)")
    src.add_argument("--waypoints", default=None, metavar="CSV",
                     help="CSV with header t,x,z,phi (s, m, m, rad) of the bucket edge: a C2 spline path "
                          "replaces the plan")
    g.add_argument("--duration", type=positive, default=None, metavar="S",
                   help="simulated time, s (default: the path's duration)")
    g.add_argument("--time-scale", type=positive, default=None, metavar="F",
                   help="slow the plan by this factor (every phase's duration times F; a plan file's own "
                        "time_scale multiplies with it); with --actuator hydraulic the check before the run says "
                        "which factor the drive needs")
    g = dig.add_argument_group("integration")
    step = g.add_mutually_exclusive_group()
    step.add_argument("--dt", type=positive, default=None, metavar="S",
                      help="RK4 step, s; must divide the control period (default: one step per period)")
    step.add_argument("--substeps", type=positive_int, default=None, metavar="N",
                      help="RK4 steps per control period (default: 1; with --actuator hydraulic steps of "
                           "62.5 us or less, 16 at 1 kHz, plus a step end at each spool reversal)")
    g.add_argument("--float32", action="store_true", help="simulate in float32 (default: float64)")
    g = dig.add_argument_group("output")
    g.add_argument("--out", default="runs/dig", metavar="DIR",
                   help="output folder; one that exists and is not empty is refused unless --overwrite")
    g.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out, replacing the files of an earlier run there")
    g.add_argument("--record", action="store_true",
                   help="also write a noisy sensor log record.csv + record.json (pressures, angles) and the true "
                        "machine/soil beside it")
    g.add_argument("--record-rate", type=positive, default=200.0, metavar="HZ",
                   help="sample rate of the sensor log, Hz; must divide --rate")
    g.add_argument("--encoder-noise", type=non_negative, default=1e-4, metavar="RAD",
                   help="standard deviation of the joint-angle noise in the sensor log, rad")
    g.add_argument("--encoder-resolution", type=non_negative, default=0.0, metavar="RAD",
                   help="quantisation step of the logged joint angles, rad (0: none)")
    g.add_argument("--pressure-noise", type=non_negative, default=0.005, metavar="REL",
                   help="relative standard deviation of the logged chamber pressures")
    g.add_argument("--seed", type=_seed, default=0, help="seed of the sensor-log noise")
    g.add_argument("--no-progress", action="store_true", help="no progress messages (on stderr)")

    return dig


# ----------------------------------------------------------------------------- preparing a run


def _prepare(args):
    """Load, check and assemble everything into a :class:`~exdyn_jax.dig_run.DigRun`;
    raise :class:`UsageError` on any bad input."""
    import numpy as np

    from exdyn_jax.config_io import ConfigError, load_plan, load_soil
    from exdyn_jax.controller import Controller
    from exdyn_jax.dig_run import DigRun, cast_scenario
    from exdyn_jax.kinematics import ReachError
    from exdyn_jax.machine import PRESETS
    from exdyn_jax.inner_loop import DEFAULT_FORCE_BANDWIDTH, default_inner_loop
    from exdyn_jax.reference import TrajectoryError, default_dig_plan, load_path_csv, scale_plan
    from exdyn_jax.scenario import Scenario, plan_reference
    from exdyn_jax.soil import SoilContact, silty_clay_1996
    from exdyn_jax.soil_classes import PRESET_NAMES, soil_preset

    out = Path(args.out)
    check_out(out, overwrite=args.overwrite)

    # machine
    is_preset = args.machine in PRESETS
    machine = machine_option(args.machine)

    # soil
    soil_cfg = None
    preset, _, model = args.soil.partition(":")
    if args.soil == SOIL_PRESET:
        soil, soil_label = silty_clay_1996(), SOIL_PRESET
    elif preset in PRESET_NAMES and not Path(args.soil).exists():
        try:
            soil = soil_preset(preset, model or "alekseeva")
        except ValueError as exc:
            raise UsageError(f"--soil {args.soil}: {exc}") from None
        soil_label = args.soil
    elif args.soil.lower() == "none":
        soil, soil_label = None, "none (free air)"
    else:
        soil_cfg = load_option_file(args.soil, "--soil", load_soil, ConfigError,
                                    f" (and not 'none' or a preset NAME[:MODEL] with NAME one of {', '.join(PRESET_NAMES)})")
        soil, soil_label = soil_cfg.soil, args.soil

    # plan / path
    path = None
    if args.plan is not None:
        plan = load_option_file(args.plan, "--plan", load_plan, ConfigError)
    else:
        plan = default_dig_plan(soil)
    if args.time_scale is not None:
        if args.waypoints is not None:
            raise UsageError(f"--time-scale {args.time_scale:g}: scales a dig plan; a --waypoints path carries its own times")
        plan = scale_plan(plan, args.time_scale)
    hydraulic = args.actuator == "hydraulic"
    if hydraulic and machine.hydraulics is None:
        raise UsageError(f"--actuator hydraulic: the machine {args.machine} has no hydraulic drive")
    if not hydraulic and (args.inner_bandwidth is not None or args.inner_loop != "force" or args.pump != "shared"):
        raise UsageError("--inner-loop, --inner-bandwidth and --pump set the hydraulic drive: give --actuator hydraulic")
    if hydraulic:
        machine = dataclasses.replace(
            machine, hydraulics=dataclasses.replace(machine.hydraulics, flow_sharing=args.pump == "shared"))
    if args.waypoints is not None:
        path = load_option_file(args.waypoints, "--waypoints", load_path_csv, TrajectoryError)
    contact = soil_cfg.make_contact(plan.ground_height) if soil_cfg is not None else SoilContact(ground_height=plan.ground_height)

    # gains
    gains, file_offset = gains_option(args.gains, machine, plan)
    gains_label = args.gains
    if args.kf is not None:
        gains = dataclasses.replace(gains, kf=np.full(3, float(args.kf)))
    mass_offset = args.mass_offset if args.mass_offset is not None else (file_offset if file_offset is not None else 0.1)

    # timing
    period = 1.0 / args.rate
    if args.dt is not None:
        ratio = period / args.dt
        substeps = int(round(ratio))
        if substeps < 1 or abs(ratio - substeps) > 1e-6 * ratio:
            raise UsageError(f"--dt {args.dt:g}: must divide the control period {period:g} s (1 / --rate) "
                             f"into a whole number of steps (got {ratio:g})")
    elif args.substeps is not None:
        substeps = args.substeps
    elif hydraulic:  # the drive's step (docs/hydraulics.md, "Integration")
        from exdyn_jax.hydraulics import drive_substeps

        substeps = drive_substeps(period)
    else:
        substeps = 1
    dt = period / substeps
    if args.record:
        ratio = args.rate / args.record_rate
        if abs(ratio - round(ratio)) > 1e-6 * ratio or round(ratio) < 1:
            raise UsageError(f"--record-rate {args.record_rate:g}: must divide the controller rate "
                             f"--rate {args.rate:g} Hz by a whole number (got {ratio:g})")

    inner = None
    if hydraulic:
        bandwidth = DEFAULT_FORCE_BANDWIDTH if args.inner_bandwidth is None else args.inner_bandwidth
        inner = default_inner_loop(machine, args.inner_loop, bandwidth)
    scenario = Scenario(
        machine=machine,
        soil=soil,
        contact=contact,
        plan=plan,
        controller=Controller(gains=gains, mass_offset=float(mass_offset), inner=inner),
        path=path,
        rate=float(args.rate),
        substeps=substeps,
        duration=args.duration,
        actuator=args.actuator,
    )
    if args.float32:
        scenario = cast_scenario(scenario, np.float32)
    # a run (and a sensor log) needs two samples at least
    try:
        planned = args.duration if args.duration is not None else float(np.asarray(scenario.reference_path().duration))
    except (ReachError, TrajectoryError):
        planned = None  # the plan's own error is raised below, with its option
    if planned is not None:
        what = f"--duration {args.duration:g}: " if args.duration is not None else f"the path's {planned:g} s: "
        periods = planned * args.rate
        if periods > MAX_CONTROL_PERIODS:
            where = (f"--duration {args.duration:g} at --rate {args.rate:g}" if args.duration is not None
                     else f"--rate {args.rate:g}: the path's {planned:g} s")
            raise UsageError(f"{where}: {periods:.3g} control periods, more than {MAX_CONTROL_PERIODS:.0e} (every period "
                             f"is recorded in memory)")
        if periods * substeps > MAX_RK4_STEPS:
            raise UsageError(f"{'--dt' if args.dt is not None else '--substeps'} {args.dt if args.dt is not None else substeps:g}: "
                             f"{periods * substeps:.3g} RK4 steps over {planned:g} s, more than {MAX_RK4_STEPS:.0e} "
                             f"(the bound on one run's integration steps)")
        if round(planned * args.rate) < 1:
            raise UsageError(f"{what if args.duration is not None else f'--rate {args.rate:g}: ' + what}shorter than "
                             f"one control period ({period:g} s, 1 / --rate): a run needs at least two samples")
        if args.record and round(planned * args.record_rate) < 1:
            raise UsageError(f"{what if args.duration is not None else f'--record-rate {args.record_rate:g}: ' + what}"
                             f"shorter than one sample period of the sensor log ({1 / args.record_rate:g} s, "
                             f"1 / --record-rate): a log needs at least two samples")
    where = f"--waypoints {args.waypoints}" if path is not None else (f"--plan {args.plan}" if args.plan else "dig plan")
    try:
        reference = plan_reference(scenario)
    except (ReachError, TrajectoryError) as exc:
        raise UsageError(f"{where}: {exc}") from None
    file_ground = soil_cfg is not None and "ground_height" in soil_cfg.contact
    notices = _soil_reach(scenario, reference, f"--soil {args.soil}", where if where != "dig plan" else "the built-in dig plan",
                          file_ground=file_ground)
    if file_ground and path is None and abs(float(contact.ground_height) - float(plan.ground_height)) > 1e-9:
        # the plan's depths are measured from its own ground line, the soil from the file's
        notices.insert(0, f"--soil {args.soil}: its ground line z0 = {float(contact.ground_height):g} m differs from the "
                          f"plan's ({float(plan.ground_height):g} m): the soil starts at the file's, the plan's path "
                          f"is laid out from the plan's")
    if hydraulic:
        notices += _drive_notices(scenario, reference)
    options = {
        "machine": args.machine,
        "soil": args.soil,
        "gains": args.gains,
        "kf": args.kf,
        "mass_offset": float(mass_offset),
        "plan": args.plan,
        "waypoints": args.waypoints,
        "time_scale": args.time_scale,
        "actuator": args.actuator,
        "inner_loop": args.inner_loop if hydraulic else None,
        "pump": args.pump if hydraulic else None,
        "inner_bandwidth_rad_s": (DEFAULT_FORCE_BANDWIDTH if args.inner_bandwidth is None else args.inner_bandwidth)
        if hydraulic else None,
        "duration_s": float(np.asarray(reference.t[-1] - reference.t[0])),
        "rate_hz": float(args.rate),
        "dt_s": dt,
        "substeps": substeps,
        "float32": bool(args.float32),
        "out": str(out),
        "record": bool(args.record),
        "record_rate_hz": float(args.record_rate),
        "encoder_noise_rad": float(args.encoder_noise),
        "encoder_resolution_rad": float(args.encoder_resolution),
        "pressure_noise_rel": float(args.pressure_noise),
        "seed": int(args.seed),
    }
    return DigRun(scenario, reference, machine, is_preset, soil_label, gains_label, substeps, dt, options, notices)


def _drive_notices(scenario, reference) -> list[str]:
    """Where the planned dig asks more of the hydraulic drive than it gives
    (:func:`exdyn_jax.scenario.drive_feasibility`), as notices to print and record."""
    import numpy as np

    from exdyn_jax.names import RAMS
    from exdyn_jax.scenario import drive_feasibility

    f = drive_feasibility(scenario, reference)
    if f.feasible:
        return []
    parts = []
    for i, name in enumerate(RAMS):
        if f.worst_force_ratio[i] > 1.0:
            parts.append(f"the {name} ram needs {100 * f.worst_force_ratio[i]:.0f} % of the force the drive holds "
                         f"(t = {f.worst_force_time[i]:.3f} s)")
        elif f.worst_speed_ratio[i] > 1.0:
            parts.append(f"the {name} ram {f.worst_speed_ratio[i]:.2f} times the speed it reaches at full spool "
                         f"(t = {f.worst_speed_time[i]:.3f} s)")
    if np.isfinite(f.time_scale):
        advice = f"the drive reaches these speeds with --time-scale {math.ceil(10 * f.time_scale) / 10:g} or more"
    else:
        advice = ("a force beyond the drive's does not go away with a slower pace (the soil and gravity loads stay): "
                  "expect a ram at its relief and a stall")
    return [f"--actuator hydraulic: the planned dig asks more than the drive gives: {'; '.join(parts)}; {advice}"]


def _soil_reach(scenario, reference, soil_text: str, path_text: str, *, file_ground: bool) -> list[str]:
    """Check that the planned edge path goes below the ground line of the soil.

    A path that never does would run a dig that touches no soil (zero fill,
    zero dig time) and look like a normal run: that is a :class:`UsageError`.
    A path that does, but only after ``--duration``, is allowed (a short run
    of the approach) and returns a warning to print and record."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from exdyn_jax.reference import evaluate_path

    if scenario.soil is None:
        return []
    ground = float(np.asarray(scenario.contact.ground_height))
    path = jax.tree_util.tree_map(jnp.asarray, scenario.reference_path())  # a waypoint spline's leaves are NumPy
    t0, t1 = float(np.asarray(path.breaks[0])), float(np.asarray(path.breaks[-1]))
    # the whole path, whatever --duration cuts, at 1 ms or finer
    t = np.linspace(t0, t1, max(2, int(round((t1 - t0) * max(scenario.rate, 1000.0))) + 1))
    z = np.asarray(jax.vmap(lambda s: evaluate_path(path, s))(jnp.asarray(t, path.breaks.dtype)))[:, 1]
    below = np.flatnonzero(z < ground)
    if below.size == 0:
        whose = (f"{soil_text}: its ground line z0 = {ground:g} m (the file's [contact] ground_height)" if file_ground
                 else f"the ground line z0 = {ground:g} m")
        raise UsageError(f"{whose} lies below the lowest point of the planned edge path "
                         f"({path_text}: z = {z.min():.3f} m): "
                         f"the dig would never touch the soil (give --soil none to run in free air)")
    notes = []
    if below[0] == 0:
        notes.append(f"the edge path starts below the ground line z0 = {ground:g} m (edge at z = {z[0]:.3f} m): the bucket "
                     f"starts in the soil" + (" and never leaves it" if below.size == z.size else ""))
    t_in = float(t[below[0]])
    t_end = float(np.asarray(reference.t[-1]))
    if t_in > t_end:
        notes.append(f"the edge path enters the soil at t = {t_in:.3f} s, after the {t_end - t0:g} s simulated (--duration): "
                     f"this run ends before the edge touches the soil")
    return notes


def _fmt_table(run, summary: dict[str, Any], timing: dict[str, float]) -> str:
    tr = summary["tracking"]
    s = run.scenario
    opts = run.options
    ctrl = summary["controller"]
    lines = [
        f"exdyn dig: machine {opts['machine']}, soil {run.soil_label}, gains {run.gains_label} ({ctrl['space']} space), "
        f"mass offset {100 * ctrl['mass_offset']:+.1f} %",
        *([f"           hydraulic drive, {opts['inner_loop']} inner loop"
           + (f" ({opts['inner_bandwidth_rad_s']:g} rad/s)" if opts['inner_loop'] == 'force' else "")
           + (f", plan slowed {opts['time_scale']:g}x" if opts.get('time_scale') else "")]
          if opts.get("actuator") == "hydraulic" else []),
        f"           {s.rate:g} Hz control, RK4 {1e3 * run.dt:g} ms ({run.substeps} per period"
        f"{', steps ending at spool reversals' if opts.get('actuator') == 'hydraulic' else ''}), "
        f"{opts['duration_s']:.3f} s simulated, {'float32' if opts['float32'] else 'float64'}",
        "",
    ]
    per_joint = ", ".join(f"th{j + 2} {v:.2e}" for j, v in enumerate(tr["mse_per_joint_rad2"]))
    rows: list[tuple[str, str, str]] = [
        ("tracking MSE (rad^2)", f"{tr['mse_rad2']:.4e}", f"paper {PAPER_MSE:.4e}  (ratio {tr['ratio_to_paper_mse']:.3g})"),
        ("  per joint (rad^2)", "", per_joint),
        ("tracking RMS (rad)", f"{tr['rms_rad']:.4e}", f"paper {math.sqrt(PAPER_MSE):.4e}"),
        ("largest x edge error (mm)", f"{1e3 * tr['max_tip_error_x_m']:.3f}", ""),
        ("largest z edge error (mm)", f"{1e3 * tr['max_tip_error_z_m']:.3f}", ""),
    ]
    for name, r in summary["rams"].items():
        rows.append((
            f"{name} ram peak |F| (kN)",
            f"{r['peak_force_N'] / 1e3:.1f}",
            f"{100 * r['peak_over_limit']:5.1f} % of limit (push {r['push_limit_N'] / 1e3:.1f} / pull "
            f"{r['pull_limit_N'] / 1e3:.1f} kN)",
        ))
        rows.append((f"  {name} ram at its limit (s)", f"{r['saturation_time_s']:.3f}", ""))
    drive = summary.get("drive")
    if drive is not None:
        relief = drive["relief_pressure_Pa"]
        for name, r in drive["rams"].items():
            rows.append((f"{name} peak p head / rod (MPa)", f"{r['peak_p_head_Pa'] / 1e6:.1f} / {r['peak_p_rod_Pa'] / 1e6:.1f}",
                         f"{100 * r['peak_over_relief']:5.1f} % of relief ({relief / 1e6:g} MPa); "
                         f"lowest {r['min_pressure_Pa'] / 1e6:.2f} MPa"))
            rows.append((f"  {name} relief open / spool at +-1 (s)",
                         f"{r['relief_time_s']:.3f} / {r['spool_saturation_time_s']:.3f}", ""))
        pump = drive["pump"]
        limit = (f"limit {6e4 * pump['pump_flow_limit_m3_s']:.0f} L/min, reached for {pump['time_at_limit_s']:.3f} s"
                 if pump["flow_sharing"] else "ideal pump (no flow limit)")
        rows.append(("pump flow peak / mean (L/min)", f"{6e4 * pump['peak_flow_m3_s']:.0f} / {6e4 * pump['mean_flow_m3_s']:.0f}",
                     limit))
        rows.append(("pump energy (kJ)", f"{pump['energy_J'] / 1e3:.1f}", ""))
    rows += [
        ("bucket fill V_s/V_b", f"{summary['bucket_fill']:.3f}", ""),
        ("dig time, edge in soil (s)", f"{summary['dig_time_s']:.3f}", ""),
        ("hydraulic work (kJ)", f"{summary['hydraulic_energy_J'] / 1e3:.1f}", ""),
        ("wall time compile+run (s)", f"{timing['first_call_s']:.2f}", ""),
        ("wall time run (s)", f"{timing['run_s']:.3f}", ""),
    ]
    if summary["stalled"]:
        rows.append(("STALLED at t (s)", f"{summary['stall_time_s']:.3f}",
                     f"{summary['stall_joint']} joint, {_stall_held(summary)}; the run went on"))
    if summary["diverged"]:
        rows.append(("DIVERGED at t (s)", f"{summary['divergence_time_s']:.3f}", "figures of merit cover the run up to it"))
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    lines.append(f"  {'quantity'.ljust(w0)}  {'this run'.rjust(w1)}  paper / limit")
    lines.append(f"  {'-' * w0}  {'-' * w1}  {'-' * 13}")
    for a, b, c in rows:
        lines.append(f"  {a.ljust(w0)}  {b.rjust(w1)}  {c}".rstrip())
    reading = summary["gains_reading"]
    lines += ["", f"  gains: {reading['reading']};", f"  {reading['other']}."]
    return "\n".join(lines)


def _stall_held(summary: dict[str, Any]) -> str:
    """Which limit held the stalled joint's ram, in words."""
    words = {"force limit": "its ram at its force limit", "stroke end": "its ram at a stroke end",
             "spool at its stop": "its spool at its stop"}
    limit = summary.get("stall_limit")
    return " and ".join(words[x] for x in limit.split(" and ")) if limit else "its ram at a limit"


def run(args) -> int:
    """Run ``exdyn dig``; returns the exit status."""
    with float64(not args.float32):
        return _dig(args)


def _dig(args) -> int:
    import numpy as np

    from exdyn_jax.dig_run import SensorLog, dig_summary, summary_document, write_dig
    from exdyn_jax.scenario import run_scenario

    prog = "exdyn dig"
    try:
        run = _prepare(args)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2

    for w in run.warnings:
        print(f"{prog}: warning: {w}", file=sys.stderr)
    say = (lambda msg: None) if args.no_progress else (lambda msg: print(f"{prog}: {msg}", file=sys.stderr, flush=True))
    n = int(np.asarray(run.reference.t).shape[0])
    say(f"compiling the simulation program for {n} control steps (first run of these shapes and settings; cached "
        f"afterwards), then running it twice (the second run is timed)")
    ref, result, timing = run_scenario(run.scenario, reference=run.reference)
    say(f"simulated in {timing['first_call_s']:.1f} s (compile and run), {timing['run_s']:.3f} s (run); "
        f"writing figures and logs")
    summary = dig_summary(run, result)
    out = Path(args.out)
    summary_doc = summary_document(run, summary, timing)
    record = (SensorLog(rate=args.record_rate, encoder_noise=args.encoder_noise, encoder_resolution=args.encoder_resolution,
                        pressure_noise=args.pressure_noise, seed=args.seed) if args.record else None)
    names = write_run(prog, out, lambda d: write_dig(d, run, ref, result, summary_doc, record=record))
    print(_fmt_table(run, summary, timing))
    print(f"\nwrote {out}/: {' '.join(names)}")
    if summary["stalled"]:
        print(f"{prog}: the {summary['stall_joint']} joint stalled at t = {summary['stall_time_s']:.4f} s "
              f"({_stall_held(summary)}): the machine cannot do this dig "
              f"(marked stalled in summary.json)", file=sys.stderr)
    if summary["diverged"]:
        print(f"{prog}: the run diverged at t = {summary['divergence_time_s']:.4f} s "
              f"(outputs written, marked diverged in summary.json)", file=sys.stderr)
        return 1
    return 0
