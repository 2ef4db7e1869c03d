"""The ``exdyn`` command line.

``exdyn dig`` runs a closed-loop dig (by default the paper's experiment: the
``koivo1996`` excavator in the paper's silty clay, the printed gains read as
computed-torque gains, +10 % mass offset in the controller's model, 1 kHz
control with RK4 at 1 ms), prints a summary table next to the paper's figure,
and writes figures, a run log in the recorded-dig format and ``summary.json``
into the output folder. See ``exdyn dig --help``.

Every input is checked before anything is simulated or written; a bad input
prints one ``exdyn dig: error: ...`` line naming the option or file and exits
with status 2. A run that diverges still writes its outputs (marked in
``summary.json``) and exits with status 1. Ctrl-C ends every verb with one line
saying what was kept and how to go on, and exit status 130.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["build_parser", "main"]

from exdyn_jax._io import write_folder
from exdyn_jax.names import GAIN_CHOICES, PAPER_MSE

SOIL_PRESET = "silty_clay_1996"

# A run records every control period in memory (some 30 float64 signals each):
# a bound that a typo in --rate or --duration meets long before the machine's
# memory does, and a real study (hours at 1 kHz) does not.
MAX_CONTROL_PERIODS = 1e7
# likewise for the integration steps, which cost time rather than memory
MAX_RK4_STEPS = 1e9


class UsageError(Exception):
    """A bad input: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: message``) and exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows defaults, except where there is none to show (None, an empty list, flags): the help says it."""

    def _get_help_string(self, action):
        if action.default in (None, False, "") or isinstance(action, argparse._HelpAction):
            return action.help
        return super()._get_help_string(action)


# ----------------------------------------------------------------------------- argument types


def _number(kind: str, test, cast=float):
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


number_type = _number  # for the verbs' own argument types (identification.cli)


def integer_type(kind: str, test):
    """An argparse type for a verb's own integer option: ``kind`` names what
    ``test`` admits ("a non-negative integer"), in the shared messages."""
    return _number(kind, test, int)


_positive = _number("positive", lambda v: v > 0)
_non_negative = _number("non-negative", lambda v: v >= 0)
_mass_offset = _number("greater than -1", lambda v: v > -1)
_positive_int = _number("a positive integer", lambda v: v >= 1, int)
_seed = _number("a non-negative integer", lambda v: v >= 0, int)


def build_parser() -> argparse.ArgumentParser:
    """The ``exdyn`` argument parser."""
    parser = _Parser(
        prog="exdyn",
        description="Differentiable simulator of a hydraulic excavator digging soil (Koivo et al. 1996).",
        epilog="Run 'exdyn dig' for the paper's experiment, 'exdyn tune' to tune the gains, 'exdyn montecarlo' for many digs over sampled soils; 'exdyn VERB --help' lists the options. Compiled programs are cached in ~/.cache/exdyn-jax/xla (EXDYN_COMPILE_CACHE=DIR moves it, =off turns it off). XLA:CPU starts with settings that compile faster (EXDYN_FAST_COMPILE=off keeps its defaults).",
        formatter_class=_Formatter,
    )
    from exdyn_jax import __version__

    parser.add_argument("--version", action="version", version=f"exdyn-jax {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", title="verbs", parser_class=_Parser)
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
            "Exit status: 0 ok, 1 the run diverged (outputs still written), 2 bad input (nothing written)."
        ),
        formatter_class=_Formatter,
    )
    g = dig.add_argument_group("model")
    g.add_argument("--machine", default="koivo1996", metavar="NAME|FILE",
                   help="machine: preset name (koivo1996, koivo1996_centroidal) or a TOML/JSON machine file")
    g.add_argument("--soil", default=SOIL_PRESET, metavar="NAME|FILE",
                   help="soil: 'silty_clay_1996' (the paper's), a soil class NAME[:MODEL] (dry_sand, dense_sand, "
                        "sandy_loam, silty_clay, soft_clay, medium_clay, stiff_clay, gravel; MODEL alekseeva, fee or "
                        "zelenin, default alekseeva), 'none' (free air) or a soil TOML file ([soil] and optional [contact])")
    g = dig.add_argument_group("controller")
    g.add_argument("--gains", default="paper-acceleration", metavar="NAME|FILE",
                   help=f"gains: one of {', '.join(GAIN_CHOICES)} or a gains TOML file ([gains] space, kp, kd, kf)")
    g.add_argument("--kf", type=_non_negative, default=None, metavar="KF",
                   help="load-force gain on every joint (default: the gains' own, 0 for the named gains)")
    g.add_argument("--mass-offset", type=_mass_offset, default=None, metavar="FRAC",
                   help="mass offset of the controller's nominal model as a fraction (default: the gains file's "
                        "mass_offset, else 0.1 = the paper's +10 %%)")
    g.add_argument("--rate", type=_positive, default=1000.0, metavar="HZ", help="controller rate, Hz")
    g = dig.add_argument_group("path")
    src = g.add_mutually_exclusive_group()
    src.add_argument("--plan", default=None, metavar="FILE",
                     help="dig plan TOML file ([plan] with every DigPlan field) (default: the built-in plan "
                          "for the soil)")
    src.add_argument("--waypoints", default=None, metavar="CSV",
                     help="CSV with header t,x,z,phi (s, m, m, rad) of the bucket edge: a C2 spline path "
                          "replaces the plan")
    g.add_argument("--duration", type=_positive, default=None, metavar="S",
                   help="simulated time, s (default: the path's duration)")
    g = dig.add_argument_group("integration")
    step = g.add_mutually_exclusive_group()
    step.add_argument("--dt", type=_positive, default=None, metavar="S",
                      help="RK4 step, s; must divide the control period (default: one step per period)")
    step.add_argument("--substeps", type=_positive_int, default=None, metavar="N",
                      help="RK4 steps per control period (default: 1)")
    g.add_argument("--float32", action="store_true", help="simulate in float32 (default: float64)")
    g = dig.add_argument_group("output")
    g.add_argument("--out", default="runs/dig", metavar="DIR",
                   help="output folder; one that exists and is not empty is refused unless --overwrite")
    g.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty --out, replacing the files of an earlier run there")
    g.add_argument("--record", action="store_true",
                   help="also write a noisy sensor log record.csv + record.json (pressures, angles) and the true "
                        "machine/soil beside it")
    g.add_argument("--record-rate", type=_positive, default=200.0, metavar="HZ",
                   help="sample rate of the sensor log, Hz; must divide --rate")
    g.add_argument("--encoder-noise", type=_non_negative, default=1e-4, metavar="RAD",
                   help="standard deviation of the joint-angle noise in the sensor log, rad")
    g.add_argument("--encoder-resolution", type=_non_negative, default=0.0, metavar="RAD",
                   help="quantisation step of the logged joint angles, rad (0: none)")
    g.add_argument("--pressure-noise", type=_non_negative, default=0.005, metavar="REL",
                   help="relative standard deviation of the logged chamber pressures")
    g.add_argument("--seed", type=_seed, default=0, help="seed of the sensor-log noise")
    g.add_argument("--no-progress", action="store_true", help="no progress messages (on stderr)")

    from tuning.cli import add_parser as add_tune_parser

    add_tune_parser(verbs, _Formatter, _positive, _non_negative, _positive_int)

    from montecarlo.cli import add_parser as add_montecarlo_parser

    add_montecarlo_parser(verbs, _Formatter, _positive, _non_negative, _positive_int)

    from identification.cli import add_parser as add_identify_parser

    add_identify_parser(verbs, _Formatter, _positive, _non_negative, _positive_int)

    from identification.log_import.cli import add_parser as add_import_parser

    add_import_parser(verbs, _Formatter, _positive, _non_negative, _positive_int)
    return parser


# ----------------------------------------------------------------------------- preparing a run


@dataclasses.dataclass
class _Run:
    scenario: Any
    reference: Any
    machine_np: Any  # the machine as loaded (float64 NumPy), for saving
    machine_is_preset: bool
    soil_label: str
    gains_label: str
    substeps: int
    dt: float
    options: dict[str, Any]
    warnings: list[str] = dataclasses.field(default_factory=list)


def _existing_file(text: str, option: str, hint: str = "") -> Path:
    p = Path(text)
    if not p.exists():
        raise UsageError(f"{option} {text}: no such file{hint}")
    if not p.is_file():
        raise UsageError(f"{option} {text}: not a file")
    return p


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    parent = out.resolve().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: cannot write into {parent}")
    if out.exists() and not os.access(out, os.W_OK | os.X_OK):
        raise UsageError(f"--out {out}: folder is not writable")


def check_out(out: Path, overwrite: bool | None = None) -> None:
    """UsageError unless ``--out`` can be created or written as a folder, and,
    unless ``overwrite`` (``None``: no such rule), unless it is new or empty.

    A run's outputs replace those of an earlier run in the same folder; doing
    that without being asked loses results, so a verb with ``--overwrite``
    refuses a folder that holds anything."""
    _check_out(out)
    if overwrite is False and out.is_dir():
        held = sorted(p.name for p in out.iterdir())
        if held:
            shown = " ".join(held[:4]) + (f" and {len(held) - 4} more" if len(held) > 4 else "")
            raise UsageError(f"--out {out}: holds an earlier run or other files ({shown}); give --overwrite to replace "
                             f"them, or another --out")


def write_run(prog: str, out: Path, writer, *, ours: tuple[str, ...] = ()) -> list[str]:
    """Write a run's outputs into ``out`` (as ``_write_outputs``) and say on
    stderr what became of an earlier run's files there: which were replaced
    and which this run does not write and so were left as they were.
    ``ours``: names in ``out`` that this run has already written itself."""
    before = ({p.name for p in out.iterdir()} if out.is_dir() else set()) - set(ours)
    names = _write_outputs(out, writer)
    replaced, left = sorted(before & set(names)), sorted(before - set(names))
    if replaced:
        print(f"{prog}: replaced {len(replaced)} files of an earlier run in {out}", file=sys.stderr)
    if left:
        print(f"{prog}: left as they were in {out} (not written by this run): {' '.join(left)}", file=sys.stderr)
    return names


def machine_option(text: str, option: str = "--machine"):
    """The machine a ``--machine NAME|FILE`` option names; UsageError otherwise."""
    from exdyn_jax.machine import PRESETS, MachineError, load_machine

    if text not in PRESETS:
        _existing_file(text, option, f" (and not a preset: {', '.join(PRESETS)})")
    try:
        return load_machine(text)
    except MachineError as exc:
        raise UsageError(f"{option}: {exc}") from None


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
        _existing_file(text, option)
        try:
            cfg = load_gains(text)
        except ConfigError as exc:
            raise UsageError(f"{option}: {exc}") from None
        return cfg.gains, cfg.mass_offset
    raise UsageError(f"{option} {text!r}: not one of {', '.join(GAIN_CHOICES)} and no such gains file")


def _prepare(args) -> _Run:
    """Load, check and assemble everything; raise :class:`UsageError` on any bad input."""
    import numpy as np

    from exdyn_jax.config_io import ConfigError, load_plan, load_soil
    from exdyn_jax.controller import Controller
    from exdyn_jax.kinematics import ReachError
    from exdyn_jax.machine import PRESETS
    from exdyn_jax.reference import TrajectoryError, default_dig_plan, load_path_csv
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
        _existing_file(args.soil, "--soil", f" (and not 'none' or a preset NAME[:MODEL] with NAME one of {', '.join(PRESET_NAMES)})")
        try:
            soil_cfg = load_soil(args.soil)
        except ConfigError as exc:
            raise UsageError(f"--soil: {exc}") from None
        soil, soil_label = soil_cfg.soil, args.soil

    # plan / path
    path = None
    if args.plan is not None:
        _existing_file(args.plan, "--plan")
        try:
            plan = load_plan(args.plan)
        except ConfigError as exc:
            raise UsageError(f"--plan: {exc}") from None
    else:
        plan = default_dig_plan(soil)
    if args.waypoints is not None:
        _existing_file(args.waypoints, "--waypoints")
        try:
            path = load_path_csv(args.waypoints)
        except TrajectoryError as exc:
            raise UsageError(f"--waypoints: {exc}") from None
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
    else:
        substeps = args.substeps or 1
    dt = period / substeps
    if args.record:
        ratio = args.rate / args.record_rate
        if abs(ratio - round(ratio)) > 1e-6 * ratio or round(ratio) < 1:
            raise UsageError(f"--record-rate {args.record_rate:g}: must divide the controller rate "
                             f"--rate {args.rate:g} Hz by a whole number (got {ratio:g})")

    scenario = Scenario(
        machine=machine,
        soil=soil,
        contact=contact,
        plan=plan,
        controller=Controller(gains=gains, mass_offset=float(mass_offset)),
        path=path,
        rate=float(args.rate),
        substeps=substeps,
        duration=args.duration,
    )
    if args.float32:
        scenario = _cast_scenario(scenario, np.float32)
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
    options = {
        "machine": args.machine,
        "soil": args.soil,
        "gains": args.gains,
        "kf": args.kf,
        "mass_offset": float(mass_offset),
        "plan": args.plan,
        "waypoints": args.waypoints,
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
    return _Run(scenario, reference, machine, is_preset, soil_label, gains_label, substeps, dt, options, notices)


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


def _cast_scenario(scenario, dtype):
    """Every floating leaf of the scenario's pytrees cast to ``dtype``."""
    import jax
    import numpy as np

    def cast(tree):
        if tree is None:
            return None
        return jax.tree_util.tree_map(lambda x: np.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else x, tree)

    return dataclasses.replace(
        scenario,
        machine=cast(scenario.machine),
        soil=cast(scenario.soil),
        contact=cast(scenario.contact),
        plan=cast(scenario.plan),
        controller=cast(scenario.controller),
        path=cast(scenario.path),
    )


# ----------------------------------------------------------------------------- writing outputs


def _write_outputs(out: Path, writer) -> list[str]:
    """Run ``writer(tmp_dir)`` on a temporary sibling of ``out``, then move the
    files into place (:func:`exdyn_jax._io.write_folder`)."""
    return write_folder(out, writer)


def _cut_geometry(soil) -> dict[str, float]:
    """The sidecar keys of the cut's geometry (recorded-dig format, optional)."""
    return {"cut_depth_m": float(soil.h), "cut_width_m": float(soil.b), "bucket_volume_m3": float(soil.V_b)}


_RUN_LOG_EXTRAS = {
    "theta2_ref, theta3_ref, theta4_ref": "desired joint angles, rad",
    "x_edge, z_edge": "bucket-edge position, m",
    "x_edge_ref, z_edge_ref": "desired bucket-edge position, m",
    "F_boom_cmd, F_arm_cmd, F_bucket_cmd": "commanded ram forces before clipping, N",
    "fill": "bucket fill V_s / V_b",
    "cut_length": "cut length sum(dx) of eq. (86), the soil state, m",
}


def _run_log_columns(result):
    """The run log: recorded-dig columns plus reference, edge, fill and command extras."""
    import numpy as np

    a = lambda x: np.asarray(x, dtype=np.float64)
    cols = {
        "t": a(result.t), "q": a(result.q), "qd": a(result.qd), "ram_force": a(result.ram_force),
        "ram_length": a(result.ram_length), "f_tip": a(result.f_tip),
    }
    extras = {}
    for j, n in enumerate(("theta2", "theta3", "theta4")):
        extras[f"{n}_ref"] = a(result.q_des)[:, j]
    extras["x_edge"], extras["z_edge"] = a(result.tip)[:, 0], a(result.tip)[:, 1]
    extras["x_edge_ref"], extras["z_edge_ref"] = a(result.tip_des)[:, 0], a(result.tip_des)[:, 1]
    for j, n in enumerate(("boom", "arm", "bucket")):
        extras[f"F_{n}_cmd"] = a(result.ram_force_cmd)[:, j]
    extras["fill"] = a(result.fill)
    extras["cut_length"] = a(result.cut)
    cols.update(extras)
    # keep the rows up to the first non-finite value (only possible after a divergence)
    n = cols["t"].shape[0]
    finite = np.ones(n, bool)
    for v in cols.values():
        finite &= np.isfinite(v).reshape(n, -1).all(axis=1)
    stop = n if finite.all() else int(np.argmin(finite))
    return {k: v[:stop] for k, v in cols.items()}


PAPER_EXPERIMENT_DOC = "docs/paper-experiment.md"


def gains_reading(gains: str, space: str) -> dict[str, str]:
    """Which reading of the paper's printed gains a run used, and what the other
    gives: the paper does not say in which space Kp = 638 863, Kv = 800 act, and
    the two readings differ by orders of magnitude in tracking error, so a
    summary that compares with the paper must say which one ran."""
    doc = PAPER_EXPERIMENT_DOC
    if gains == "paper-acceleration":
        return {"gains": gains, "reading": "the paper's printed gains read as computed-torque (acceleration-space) gains",
                "other": f"read as torque gains (eq. 21 as printed, --gains paper-torque) they track far worse, near the "
                         f"paper's figure: that reading reproduces the paper ({doc})"}
    if gains == "paper-torque":
        return {"gains": gains, "reading": "the paper's printed gains read as torque gains (eq. 21 as printed), the reading "
                                           "that reproduces the paper's figure",
                "other": f"read as computed-torque gains (--gains paper-acceleration) they track orders of magnitude "
                         f"better ({doc})"}
    if gains in ("second-order", "second-order-torque"):
        return {"gains": gains, "reading": f"not the paper's gains: a 10 % overshoot / 0.1 s settling design ({space} space)",
                "other": f"the paper's printed gains: --gains paper-torque reproduces its figure, --gains paper-acceleration "
                         f"reads them as computed-torque gains ({doc})"}
    return {"gains": gains, "reading": f"gains from the file {gains} ({space} space), not the paper's",
            "other": f"the paper's printed gains: --gains paper-torque reproduces its figure ({doc})"}


def _fmt_table(run: _Run, summary: dict[str, Any], timing: dict[str, float]) -> str:
    tr = summary["tracking"]
    s = run.scenario
    opts = run.options
    ctrl = summary["controller"]
    lines = [
        f"exdyn dig: machine {opts['machine']}, soil {run.soil_label}, gains {run.gains_label} ({ctrl['space']} space), "
        f"mass offset {100 * ctrl['mass_offset']:+.1f} %",
        f"           {s.rate:g} Hz control, RK4 {1e3 * run.dt:g} ms ({run.substeps} per period), "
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
    rows += [
        ("bucket fill V_s/V_b", f"{summary['bucket_fill']:.3f}", ""),
        ("dig time, edge in soil (s)", f"{summary['dig_time_s']:.3f}", ""),
        ("hydraulic work (kJ)", f"{summary['hydraulic_energy_J'] / 1e3:.1f}", ""),
        ("wall time compile+run (s)", f"{timing['first_call_s']:.2f}", ""),
        ("wall time run (s)", f"{timing['run_s']:.3f}", ""),
    ]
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


def _json_safe(x):
    """Non-finite floats as None (strict JSON); tuples as lists."""
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _dig(args) -> int:
    import jax

    prev_x64 = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", not args.float32)
    try:
        return _dig_impl(args)
    finally:
        jax.config.update("jax_enable_x64", prev_x64)


def _dig_impl(args) -> int:
    import numpy as np

    from exdyn_jax import __version__
    from exdyn_jax._io import atomic_write_text
    from exdyn_jax.config_io import save_gains, save_soil
    from exdyn_jax.machine import save_machine
    from exdyn_jax.plotting import (
        plot_fig5,
        plot_joint_tracking,
        plot_ram_forces,
        plot_soil_force,
    )
    from exdyn_jax.records import record_from_simulation, write_record
    from exdyn_jax.scenario import run_scenario, summarize
    from exdyn_jax.soil import AlekseevaSoil

    prog = "exdyn dig"
    try:
        run = _prepare(args)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2

    for w in run.warnings:
        print(f"{prog}: warning: {w}", file=sys.stderr)
    say = (lambda msg: None) if args.no_progress else (lambda msg: print(f"{prog}: {msg}", file=sys.stderr, flush=True))
    s = run.scenario
    n = int(np.asarray(run.reference.t).shape[0])
    say(f"compiling the simulation program for {n} control steps (first run of these shapes and settings; cached "
        f"afterwards), then running it twice (the second run is timed)")
    ref, result, timing = run_scenario(s, reference=run.reference)
    say(f"simulated in {timing['first_call_s']:.1f} s (compile and run), {timing['run_s']:.3f} s (run); "
        f"writing figures and logs")
    summary = summarize(s, result)
    summary["gains_reading"] = gains_reading(run.gains_label, summary["controller"]["space"])
    ground = float(np.asarray(s.contact.ground_height))
    machine_ref = args.machine if run.machine_is_preset else "true_machine.toml"
    out = Path(args.out)
    summary_doc = {
        "exdyn_version": __version__,
        "verb": "dig",
        **summary,
        "timing": timing,
        "options": run.options,
        "warnings": list(run.warnings),
    }

    def writer(d: Path):
        plot_fig5(ref, result, ground, d / "fig5.png", machine=s.machine)
        plot_joint_tracking(result, d / "joints.png")
        plot_ram_forces(s.machine, result, d / "rams.png")
        plot_soil_force(result, d / "soil.png")
        # what identification takes as known of the cut, or that there is no soil
        # (the edge may pass the ground line in free air)
        cut_meta = _cut_geometry(s.soil) if isinstance(s.soil, AlekseevaSoil) else {"free_air": True} if s.soil is None else {}
        write_record(
            d / "dig.csv", _run_log_columns(result), machine_ref, ground, s.rate,
            notes=f"exdyn dig run log (noise-free, controller rate); gains {run.gains_label}, soil {run.soil_label}",
            meta={"source": "simulation", "run_log": True, "diverged": summary["diverged"],
                  "extra_columns": _RUN_LOG_EXTRAS, "force_hold": "zero-order", **cut_meta},
        )
        save_gains(d / "gains.toml", s.controller.gains, mass_offset=float(s.controller.mass_offset),
                   meta={"source": "exdyn dig", "gains": run.gains_label})
        if not run.machine_is_preset or args.record:
            save_machine(run.machine_np, d / "true_machine.toml")
        if args.record:
            if s.soil is not None:
                save_soil(d / "true_soil.toml", s.soil, s.contact)
            rec = record_from_simulation(
                run.machine_np, result, args.record_rate, args.encoder_noise, args.pressure_noise,
                args.encoder_resolution or None, seed=args.seed, use_pressures=True,
                machine_ref="true_machine.toml", ground_height=ground,
                notes=f"synthetic sensor log of an exdyn dig; true soil in {'true_soil.toml' if s.soil is not None else '(free air)'}",
            )
            rec = dataclasses.replace(rec, meta={**rec.meta, **cut_meta})
            if abs(args.record_rate - s.rate) <= 1e-9 * s.rate:  # each logged force held until the next sample
                rec = dataclasses.replace(rec, meta={**rec.meta, "force_hold": "zero-order"})
            else:  # between samples the controller's held outputs: a staircase
                rec = dataclasses.replace(rec, meta={**rec.meta, "force_hold": "linear-held", "controller_rate_hz": float(s.rate)})
            write_record(d / "record.csv", rec)
        names = sorted(p.name for p in d.iterdir())
        summary_doc["files"] = sorted([*names, "summary.json"])
        atomic_write_text(d / "summary.json", json.dumps(_json_safe(summary_doc), indent=2, allow_nan=False) + "\n")

    names = write_run(prog, out, writer)
    print(_fmt_table(run, summary, timing))
    print(f"\nwrote {out}/: {' '.join(names)}")
    if summary["diverged"]:
        print(f"{prog}: the run diverged at t = {summary['divergence_time_s']:.4f} s "
              f"(outputs written, marked diverged in summary.json)", file=sys.stderr)
        return 1
    return 0


# ----------------------------------------------------------------------------- entry point


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``exdyn`` console script; returns the exit status.

    Called without ``argv`` (the console script, ``python -m exdyn_jax.cli``),
    it owns the process: after Ctrl-C it ends it at once with status 130."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    if args.verb is None:
        parser.print_help(sys.stderr)
        print("\nexdyn: error: choose a verb (dig, tune, montecarlo, identify, excite, import)", file=sys.stderr)
        return 2
    unraisable_hook = sys.unraisablehook
    sys.unraisablehook = _keep_ctrl_c
    try:
        return _run_verb(args)
    except KeyboardInterrupt:  # Ctrl-C: one line on what was kept and how to go on, not JAX's traceback
        if args.verb == "montecarlo":
            from montecarlo.cli import interrupted

            message = interrupted(args, sys.argv[1:] if argv is None else list(argv))
        else:  # these verbs write their outputs all at once at the end (_write_outputs)
            message = f"interrupted; nothing was written to {args.out}"
        print(f"exdyn {args.verb}: {message}", file=sys.stderr)
        if argv is None:
            # a compilation that Ctrl-C cut short goes on in XLA's threads and
            # crashes the interpreter's shutdown; every output is already whole
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130  # the shell's status for a command ended by SIGINT
    finally:
        sys.unraisablehook = unraisable_hook


def _keep_ctrl_c(unraisable) -> None:
    """A Ctrl-C that lands in a callback whose exceptions Python ignores (JAX's
    garbage-collection callback) would be printed and lost, and the run go on:
    deliver it again, to be raised where the run is."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt):
        import signal
        import threading

        # from another thread and a moment later: a signal raised here would be
        # handled inside this hook, whose exceptions are ignored too
        threading.Timer(0.01, os.kill, (os.getpid(), signal.SIGINT)).start()
    else:
        sys.__unraisablehook__(unraisable)


def _run_verb(args) -> int:
    # XLA:CPU's older kernel emitters compile our many small kernels faster at
    # the same run time, and a command's user waits on the compile
    # (EXDYN_FAST_COMPILE=off; docs/benchmarks.md, "XLA:CPU options"); read
    # when the backend starts
    from exdyn_jax.xla_options import use_fast_compile

    use_fast_compile()
    # compiled programs are kept on disk, so that a second run with the same
    # shapes starts in a fraction of the compile time (EXDYN_COMPILE_CACHE=off)
    from exdyn_jax.compile_cache import enable_compile_cache

    enable_compile_cache()
    if args.verb == "dig":
        return _dig(args)
    if args.verb == "tune":
        from tuning.cli import run as tune

        return tune(args)
    if args.verb == "montecarlo":
        from montecarlo.cli import run as montecarlo

        return montecarlo(args)
    if args.verb in ("identify", "excite"):
        from identification.cli import run as identify

        return identify(args)
    if args.verb == "import":
        from identification.log_import.cli import run as import_logs

        return import_logs(args)
    raise AssertionError(args.verb)  # pragma: no cover


if __name__ == "__main__":
    sys.exit(main())
