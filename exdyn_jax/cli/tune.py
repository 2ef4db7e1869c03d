"""``exdyn tune``: tune the controller gains to a step-response spec and write the evidence.

Registered as a verb of the ``exdyn`` command (:mod:`exdyn_jax.cli.main`). Writes
into ``--out``: ``gains.toml`` (usable by ``exdyn dig --gains``),
``report.json`` (spec, per joint and experiment the metrics before and after,
the baselines, timings), ``steps.csv`` (the sampled step responses before and
after) and ``steps.png`` (the nominal responses before and after with the band
and the overshoot target).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

from exdyn_jax.names import GROUP_NAMES, JOINT_NAMES

__all__ = ["DESCRIPTION", "add_parser", "run"]

DESCRIPTION = (
    "Tune per-joint Kp, Kd, Kf (and, on the hydraulic drive, the inner force loops' bandwidths) so\n"
    "that steps of the closed loop meet an overshoot and settling spec, robustly over a set of\n"
    "experiments. The default set ('--set realistic', 180 experiments): joint steps of +1, -2 and +5 deg\n"
    "and edge steps along the dig of +5, -10 and +20 cm, at the start, middle and end of the dig's drag,\n"
    "with the rams' limits acting, noisy sensors read one sample late, and a controller model wrong in\n"
    "masses, inertias and friction, with up to a full bucket it does not know of, in free air, at rest\n"
    "in soil, and during a drag through the soil (the soil reacting from the start). '--set small-signal' is the older set of steps too small to saturate a ram (0.25-5 mrad;\n"
    "--mass-offsets, --payload, --soil-depth, --steps apply to it).\n\n"
    "On the realistic set it first sweeps second-order designs (zeta from an overshoot target, omega_n\n"
    "from a settling target, Kf = 0.9) and says, per joint, the best settling they reach within the\n"
    "robust overshoot and the limit that binds at the spec (--frontier: the whole front, frontier.png);\n"
    "the tuner starts from the design nearest the limits. On the small-signal set it starts from the\n"
    "design for the spec and sweeps only when the spec is not met. It tunes the log-gains by\n"
    "Gauss-Newton steps through the simulator and verifies every experiment with the exact metrics.\n\n"
    "Writes into --out: gains.toml (for 'exdyn dig --gains'), report.json, steps.csv, steps.png.\n"
    "Also verifies the paper's printed gains (--compare) on the same set and reports what they give;\n"
    "with --baseline also runs scipy's Nelder-Mead on the same exact objective and reports it.\n\n"
    "Exit status: 0 spec met, 1 spec not met (best gains and the binding constraints written),\n"
    "2 bad input (nothing written), 130 interrupted by Ctrl-C (nothing written)."
)


def add_parser(verbs, formatter, positive, non_negative, positive_int) -> argparse.ArgumentParser:
    """Add the ``tune`` verb to ``verbs`` (the ``exdyn`` sub-parsers)."""
    from exdyn_jax.names import GAIN_CHOICES

    p = verbs.add_parser("tune", help="tune the controller gains to an overshoot/settling spec", description=DESCRIPTION, formatter_class=formatter)
    g = p.add_argument_group("spec")
    g.add_argument("--overshoot", type=float, default=10.0, metavar="PCT", help="target overshoot of the nominal steps, percent")
    g.add_argument("--settling", type=float, default=0.1, metavar="S", help="settling time of the nominal steps, s")
    g.add_argument("--band", type=float, default=2.0, metavar="PCT", help="settling band, percent of the step")
    g.add_argument("--tolerance", type=float, default=0.5, metavar="PCT", help="allowed deviation of the nominal overshoot, points")
    g.add_argument("--robust-overshoot", type=float, default=12.0, metavar="PCT", help="largest overshoot on any experiment, percent")
    g.add_argument("--robust-settling", type=float, default=0.12, metavar="S", help="latest settling on any experiment, s")
    g = p.add_argument_group("experiments")
    g.add_argument("--set", dest="experiment_set", default="realistic", choices=("realistic", "small-signal"),
                   help="the experiment set: realistic large steps with limits, noise and delay, or small-signal steps")
    g.add_argument("--actuator", default="force", choices=("force", "hydraulic"),
                   help="the rams: the paper's ideal force sources, or the hydraulic drive (its inner loops tuned too)")
    g.add_argument("--machine", default="koivo1996", metavar="NAME|FILE", help="machine: preset name or a TOML/JSON machine file")
    g.add_argument("--soil", default="silty_clay_1996", metavar="NAME|FILE", help="soil of the engaged experiments: 'silty_clay_1996' or a soil TOML file")
    g.add_argument("--mass-offsets", default=None, metavar="LIST", help="small-signal set: controller-model mass offsets (fractions, comma-separated; default 0.05,0.10,0.15); the nominal is 0.10")
    g.add_argument("--payload", type=non_negative, default=None, metavar="KG", help="small-signal set: unmodelled soil in the bucket in the loaded experiments, kg (default 20; 0: none)")
    g.add_argument("--soil-depth", type=non_negative, default=None, metavar="M", help="small-signal set: edge depth in soil of the engaged experiments, m (default 0.1; 0: free air only)")
    g.add_argument("--steps", default=None, metavar="LIST", help="small-signal set: step sizes boom,arm,bucket in rad (default 2.5e-4,1.2e-3,5e-3: a quarter of what saturates a ram)")
    g.add_argument("--horizon", type=positive, default=0.3, metavar="S", help="recorded time after each step, s")
    g.add_argument("--rate", type=positive, default=1000.0, metavar="HZ", help="controller rate, Hz")
    g = p.add_argument_group("tuner")
    g.add_argument("--start", default="second-order", metavar="NAME|FILE", help=f"starting gains: 'second-order' (the design for the spec, Kf = 0.9), one of {', '.join(GAIN_CHOICES)}, or a gains TOML file")
    g.add_argument("--method", default="gauss-newton", choices=("gauss-newton", "adam"), help="optimiser of the log-gains")
    g.add_argument("--kf-max", type=positive, default=0.9, metavar="KF",
                   help="upper bound of the force gains (at 0.95 and above the paper's dig drives the rams into their limits)")
    g.add_argument("--per-joint-kf", action="store_true",
                   help="tune a force gain per joint (default: one shared Kf; unequal ones destabilise the dig's force loop)")
    g.add_argument("--iterations", type=positive_int, default=60, metavar="N", help="most iterations (simulations of the set)")
    g.add_argument("--no-design-start", action="store_true",
                   help="search from --start only (default: the second-order design for the spec is tried as the second iterate, and the search goes on from the better)")
    g.add_argument("--compare", default="paper-acceleration,paper-torque", metavar="LIST",
                   help=f"named gains also verified on the set and reported, comma-separated from {', '.join(GAIN_CHOICES)} ('none': no comparison)")
    g.add_argument("--baseline", action="store_true", help="also run the gradient-free baseline (scipy Nelder-Mead) on the same objective")
    g.add_argument("--baseline-evaluations", type=positive_int, default=600, metavar="N", help="most simulations of the baseline")
    g.add_argument("--no-inner-tuning", action="store_true", help="hydraulic drive: keep the inner force loops at --inner-bandwidth")
    g.add_argument("--inner-bandwidth", type=positive, default=60.0, metavar="RAD_S",
                   help="hydraulic drive: the inner force loops' starting bandwidth, rad/s")
    g.add_argument("--feasibility", action="store_true",
                   help="small-signal set: sweep the second-order designs even when the spec is met (done anyway when it is not, and always first on the realistic set)")
    g.add_argument("--frontier", action="store_true",
                   help="sweep the designs over several overshoot targets too and draw the achievable front (frontier.png, frontier.csv)")
    g.add_argument("--sweep-horizon", type=positive, default=1.5, metavar="S",
                   help="recorded time after each step in the design sweep, s (at least 1.5 x its slowest target, 1 s)")
    g.add_argument("--no-dig-check", action="store_true", help="skip the check of the tuned gains on the default dig (tracking error, ram saturation)")
    g.add_argument("--no-progress", action="store_true", help="no progress bars")
    g = p.add_argument_group("output")
    g.add_argument("--out", default="runs/tune", metavar="DIR", help="output folder")
    return p


def _floats(text: str, option: str, n: int | None = None) -> list[float]:
    from exdyn_jax.cli.common import UsageError

    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{option} {text!r}: not a comma-separated list of numbers") from None
    if not values or (n is not None and len(values) != n) or not all(math.isfinite(v) for v in values):
        want = f"{n} finite numbers" if n else "one or more finite numbers"
        raise UsageError(f"{option} {text!r}: needs {want}")
    return values


def _prepare(args):
    """Check every input and build what the run needs; raise UsageError naming the option."""
    from exdyn_jax.cli.common import UsageError, check_out, existing_file, load_option_file, machine_option
    from exdyn_jax.config_io import ConfigError, load_gains, load_soil
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.scenario import drag_pose, named_gains
    from exdyn_jax.soil import silty_clay_1996
    from tuning.baselines import second_order_design
    from tuning.experiments import (
        DEFAULT_STEP_SIZES,
        ExperimentError,
        dig_poses,
        make_experiments,
        realistic_experiments,
    )
    from tuning.spec import SpecError, TuningSpec

    try:
        spec = TuningSpec(
            overshoot=args.overshoot, settling_time=args.settling, band=args.band / 100.0, overshoot_tolerance=args.tolerance,
            robust_overshoot=args.robust_overshoot, robust_settling_time=args.robust_settling,
        )
    except SpecError as exc:
        option = {"overshoot": "--overshoot", "settling_time": "--settling", "band": "--band", "overshoot_tolerance": "--tolerance",
                  "robust_overshoot": "--robust-overshoot", "robust_settling_time": "--robust-settling"}
        name = str(exc).split(":", 1)[0]
        raise UsageError(f"{option.get(name, name)}: {str(exc).split(':', 1)[1].strip()}") from None
    if args.rate * args.settling < 10:  # the metrics are read from the responses at the control rate
        raise UsageError(f"--rate {args.rate:g}: the settling time --settling {args.settling:g} s spans "
                         f"{args.rate * args.settling:.3g} control periods; the metrics need at least 10 "
                         f"(--rate {10 / args.settling:g} Hz or more)")
    if args.horizon < 1.5 * args.robust_settling:
        raise UsageError(f"--horizon {args.horizon}: must be at least 1.5 x --robust-settling ({1.5 * args.robust_settling:g} s) to see a response settle")
    out = Path(args.out)
    check_out(out)
    machine = machine_option(args.machine)
    if args.soil == "silty_clay_1996":
        soil, contact = silty_clay_1996(), None
    else:
        cfg = load_option_file(args.soil, "--soil", load_soil, ConfigError, " (and not 'silty_clay_1996')")
        soil, contact = cfg.soil, cfg.make_contact()
    plan = default_dig_plan(soil)
    small = {"--mass-offsets": args.mass_offsets, "--payload": args.payload, "--soil-depth": args.soil_depth, "--steps": args.steps}
    if args.experiment_set == "realistic":
        given = [name for name, value in small.items() if value is not None]
        if given:
            raise UsageError(f"{given[0]}: applies to '--set small-signal' only (the realistic set is fixed; see docs/tuning.md)")
        try:
            experiments = realistic_experiments(machine, plan, soil)
        except ExperimentError as exc:
            raise UsageError(f"experiments: {exc}") from None
    else:
        offsets = _floats(args.mass_offsets or "0.05,0.10,0.15", "--mass-offsets")
        if any(not v > -1 for v in offsets):
            raise UsageError(f"--mass-offsets {args.mass_offsets!r}: each must be greater than -1")
        if 0.1 not in offsets:
            offsets = sorted([*offsets, 0.1])  # the nominal experiments use the paper's +10 %
        sizes = DEFAULT_STEP_SIZES if args.steps is None else _floats(args.steps, "--steps", 3)
        payload = 20.0 if args.payload is None else args.payload
        depth = 0.1 if args.soil_depth is None else args.soil_depth
        try:
            experiments = make_experiments(
                machine, dig_poses(machine, plan), sizes=sizes, mass_offsets=offsets,
                payloads=(0.0,) if payload == 0 else (0.0, payload),
                depths=(None,) if depth == 0 else (None, depth), nominal_pose="drag-middle",
            )
        except ExperimentError as exc:
            raise UsageError(f"experiments: {exc}") from None
    if args.sweep_horizon < 1.5:
        raise UsageError(f"--sweep-horizon {args.sweep_horizon:g}: must be at least 1.5 s (1.5 x the sweep's slowest target, 1 s)")
    compare = [] if args.compare.strip().lower() == "none" else [c.strip() for c in args.compare.split(",") if c.strip()]
    from exdyn_jax.names import GAIN_CHOICES

    for name in compare:
        if name not in GAIN_CHOICES:
            raise UsageError(f"--compare {name!r}: not one of {', '.join(GAIN_CHOICES)} (or 'none')")
    q_drag = drag_pose(machine, plan)
    compare = {name: named_gains(name, machine, q_drag) for name in compare}
    if args.start == "second-order":
        initial, start_label = second_order_design(spec, kf=min(0.9, args.kf_max)), "second-order design for the spec, Kf = 0.9"
    elif Path(args.start).suffix == ".toml" or Path(args.start).exists():
        existing_file(args.start, "--start")
        try:
            initial, start_label = load_gains(args.start).gains, args.start
        except ConfigError as exc:
            raise UsageError(f"--start: {exc}") from None
    else:
        try:
            initial = named_gains(args.start, machine, drag_pose(machine, plan))
        except ValueError as exc:
            raise UsageError(f"--start: {exc}") from None
        start_label = args.start
    import numpy as np

    for name in ("kp", "kd"):  # the tuner searches the gains' logarithms (a Kf below 0.1 starts at 0.1)
        values = np.broadcast_to(np.asarray(getattr(initial, name), float), (3,))
        if not np.all(values > 0):
            k = int(np.flatnonzero(~(values > 0))[0])
            raise UsageError(f"--start {args.start}: {name}[{k}] = {values[k]:g}; the tuner starts from positive Kp and Kd")
    return spec, machine, soil, contact, experiments, initial, start_label, out, compare


def _metrics_rows(experiments, metrics, peak_ratio) -> list[dict[str, Any]]:
    import numpy as np

    rows = []
    for i, row in enumerate(experiments.rows()):
        rows.append({
            **row,
            "overshoot_pct": float(metrics.overshoot[i]),
            "settling_time_s": float(metrics.settling_time[i]) if metrics.settled[i] else None,
            "rise_time_s": float(metrics.rise_time[i]) if math.isfinite(metrics.rise_time[i]) else None,
            "steady_state_error": float(metrics.steady_state_error[i]),
            "peak_force_over_limit": None if peak_ratio is None else float(np.max(peak_ratio[i])),
        })
    return rows


def _steps_csv(t, experiments, before, after) -> str:
    """Long-format CSV: one row per sample of each experiment, before and after."""
    import numpy as np

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["experiment", "label", "joint", "gains", "t_s", "reference_rad", "final_value_rad", "response_rad"])
    sizes = experiments.size
    for name, (y, target) in (("before", before), ("after", after)):
        y, target = np.asarray(y), np.asarray(target)
        for i in range(len(experiments)):
            head = [i, experiments.labels[i], GROUP_NAMES[experiments.joint[i]], name]
            tail = [repr(float(sizes[i])), repr(float(target[i]))]
            w.writerows([*head, f"{t[k]:.4f}", *tail, repr(float(y[i, k]))] for k in range(len(t)))
    return buf.getvalue()


def _gains_dict(g) -> dict[str, Any]:
    import numpy as np

    return {"space": g.space, "kp": np.asarray(g.kp, float).tolist(), "kd": np.asarray(g.kd, float).tolist(), "kf": np.asarray(g.kf, float).tolist()}


def _table(rows: list[tuple], horizon: float) -> str:
    def ts(v):
        return f">{horizon:g}" if v >= horizon else f"{v:.3f}"

    head = f"{'gains':<22} {'joint':<7} {'nominal OS %':>12} {'nominal Ts s':>12} {'worst OS %':>10} {'worst Ts s':>10} {'spec':>5}"
    lines = [head, "-" * len(head)]
    for name, check, nominal in rows:
        for j, w in check.worst.items():
            nom = nominal.get(j, {})
            lines.append(f"{name:<22} {j:<7} {nom.get('overshoot', math.nan):>12.2f} {ts(nom.get('settling_time', math.nan)):>12} "
                         f"{w['overshoot']:>10.2f} {ts(w['settling_time']):>10} {'met' if check.met else 'no':>5}")
    return "\n".join(lines)


def _nominal(experiments, metrics, horizon) -> dict[str, dict[str, float]]:
    import numpy as np

    out = {}
    ts = metrics.settling_or_horizon(horizon)
    for i in np.flatnonzero(np.asarray(experiments.nominal)):
        out[GROUP_NAMES[experiments.joint[i]]] = {"overshoot": float(metrics.overshoot[i]), "settling_time": float(ts[i])}
    return out


def _point_dict(p) -> dict[str, Any]:
    return {"overshoot_target_pct": p.overshoot_target, "settling_target_s": p.settling_target, "gains": _gains_dict(p.gains),
            "worst_overshoot_pct": p.worst_overshoot, "worst_settling_s": p.worst_settling,
            "nominal_overshoot_pct": p.nominal_overshoot, "nominal_settling_s": p.nominal_settling,
            "met_robust": p.met_robust, "limit_counts": p.limit_counts, "diverged": p.diverged,
            "free_air_worst_overshoot_pct": p.free_air_overshoot, "free_air_worst_settling_s": p.free_air_settling}


def _frontier_csv(points) -> str:
    """One row per design and group: targets, worst and nominal metrics, whether on the front."""
    from tuning.feasibility import pareto_front

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["group", "overshoot_target_pct", "settling_target_s", "worst_overshoot_pct", "worst_settling_s",
                "nominal_overshoot_pct", "nominal_settling_s", "met_robust", "on_front"])
    for g in points[0].worst_settling:
        on_front = {id(p) for p in pareto_front(points, g)}
        for p in points:
            w.writerow([g, p.overshoot_target, p.settling_target, repr(p.worst_overshoot[g]), repr(p.worst_settling[g]),
                        repr(p.nominal_overshoot[g]), repr(p.nominal_settling[g]), int(p.met_robust[g]), int(id(p) in on_front)])
    return buf.getvalue()


def _dig_check(machine, soil, contact, gains: dict, actuator: str = "force", inner: dict | None = None) -> dict[str, Any]:
    """The default dig of ``soil`` with each set of gains on ``actuator`` (on
    the drive with ``inner[name]``, the default loop where absent): tracking
    and saturation."""
    import jax

    from exdyn_jax.controller import Controller
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.scenario import Scenario, plan_reference, summarize
    from exdyn_jax.simulation import simulate
    from exdyn_jax.soil import SoilContact

    plan = default_dig_plan(soil)
    con = SoilContact(ground_height=plan.ground_height) if contact is None else contact
    out, ref = {}, None
    for name, g in gains.items():
        ctrl = Controller(gains=g, mass_offset=0.1, inner=(inner or {}).get(name))
        scenario = Scenario(machine=machine, soil=soil, contact=con, plan=plan, controller=ctrl)
        ref = plan_reference(scenario) if ref is None else ref  # the same path for every set of gains
        result = simulate(machine, soil, con, scenario.controller, ref, actuator=actuator)
        summary = summarize(scenario, jax.device_get(result))
        out[name] = {
            **{k: summary["tracking"][k] for k in ("mse_rad2", "rms_rad", "max_tip_error_x_m", "max_tip_error_z_m")},
            "saturation_time_s": {k: v["saturation_time_s"] for k, v in summary["rams"].items()},
            "diverged": summary["diverged"],
            "stalled": summary["stalled"],
        }
    return out


def run(args) -> int:
    import jax

    prev = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", True)
    try:
        return _run(args)
    finally:
        jax.config.update("jax_enable_x64", prev)


def _run(args) -> int:
    import numpy as np

    from exdyn_jax import __version__
    from exdyn_jax.cli.common import UsageError, json_safe, write_outputs
    from exdyn_jax.io import atomic_write_text
    from exdyn_jax.config_io import save_gains
    from tuning.baselines import nelder_mead
    from tuning.experiments import set_summary
    from tuning.plotting import plot_frontier, plot_step_responses
    from tuning.tuner import TunerOptions, inner_bandwidths, tune, verify

    prog = "exdyn tune"
    try:
        spec, machine, soil, contact, experiments, initial, start_label, out, compare = _prepare(args)
    except UsageError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    options = TunerOptions(method=args.method, iterations=args.iterations, duration=args.horizon, rate=args.rate, kf_max=args.kf_max,
                           shared_kf=not args.per_joint_kf, design_start=not args.no_design_start, actuator=args.actuator,
                           tune_inner=not args.no_inner_tuning)
    hydraulic = args.actuator == "hydraulic"
    inner0 = None
    if hydraulic:
        from exdyn_jax.inner_loop import InnerLoopError, default_inner_loop

        try:
            inner0 = default_inner_loop(machine, bandwidth=args.inner_bandwidth)
        except InnerLoopError as exc:
            print(f"{prog}: error: --inner-bandwidth: {exc}", file=sys.stderr)
            return 2
    progress = not args.no_progress

    def say(line: str) -> None:  # what the run is doing where it waits without a bar
        print(f"{prog}: {line}", file=sys.stderr, flush=True)

    import jax

    def sweep():
        """The design sweep, its feasibility and (with --frontier) its front."""
        from tuning.feasibility import (
            DEFAULT_SETTLING_TARGETS,
            FEASIBILITY_OVERSHOOTS,
            FRONTIER_OVERSHOOTS,
            design_sweep,
            feasibility,
        )

        overshoots = sorted({*(FRONTIER_OVERSHOOTS if args.frontier else FEASIBILITY_OVERSHOOTS), spec.overshoot})
        overshoots = [v for v in overshoots if v <= spec.overshoot or args.frontier]
        targets = sorted({*DEFAULT_SETTLING_TARGETS, spec.settling_time})
        total = len(overshoots) * len(targets)
        say(f"sweeping {total} second-order designs ({', '.join(f'{v:g}' for v in overshoots)} % overshoot; settling "
            f"{targets[0]:g}-{targets[-1]:g} s) over the set for the feasibility" + (" and the front" if args.frontier else ""))
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc="design sweep", unit="design", dynamic_ncols=True)
        try:
            points = design_sweep(machine, soil, experiments, spec, overshoots=overshoots, settling_targets=targets,
                                  kf=min(0.9, args.kf_max), contact=contact, duration=max(args.sweep_horizon, 1.5 * targets[-1]),
                                  rate=args.rate, actuator=args.actuator, inner=inner0,
                                  progress=None if bar is None else (lambda done, n: bar.update(1)))
        finally:
            if bar is not None:
                bar.close()
        return feasibility(points, spec, args.actuator), (points if args.frontier else None)

    feas = front = None
    # on the realistic set the design for the spec is far out of reach: sweep first,
    # and start the tuner from the design nearest the robust limits
    swept = args.experiment_set == "realistic" and args.start == "second-order"
    if swept:
        from tuning.feasibility import best_start

        feas, front = sweep()
        nearest = best_start(feas.points, spec)
        initial = nearest.gains
        start_label = (f"the sweep's design nearest the robust limits: second-order for {nearest.overshoot_target:g} % / "
                       f"{nearest.settling_target:g} s, Kf = {min(0.9, args.kf_max):g}")
        options = dataclasses.replace(options, design_start=False)  # the spec's own design is in the sweep
        say(f"starting the tuner from {start_label}")
    say(f"compiling the simulation of the {len(experiments)} step experiments and its derivatives "
        f"(slow on a first run, cached afterwards), then tuning (evaluations: at most {args.iterations})")
    try:
        result = tune(machine, soil, experiments, initial, spec, contact=contact, options=options, progress=progress, inner=inner0)
    except jax.errors.JaxRuntimeError as exc:
        if "RESOURCE_EXHAUSTED" not in str(exc):
            raise
        steps = int(round(args.horizon * args.rate)) + 1
        print(f"{prog}: error: out of memory simulating {len(experiments)} experiments of {steps} steps "
              f"(--horizon x --rate) with their derivatives; lower --rate or --horizon, or use fewer experiments",
              file=sys.stderr)
        return 2
    compared = {}
    if compare:
        say(f"verifying {', '.join(compare)} on the same experiments")
    for name, gains in compare.items():
        check, metrics, res = verify(machine, soil, gains, experiments, spec, contact=contact, duration=args.horizon, rate=args.rate,
                                     actuator=args.actuator, inner=inner0)
        compared[name] = (gains, check, metrics, res)
    baseline = None
    if not swept and (args.frontier or args.feasibility or not result.met):
        feas, front = sweep()
    if args.baseline:
        say(f"running the Nelder-Mead baseline: at most {args.baseline_evaluations} evaluations")
        baseline = nelder_mead(machine, soil, experiments, initial, spec, contact=contact, duration=args.horizon, rate=args.rate,
                               max_evaluations=args.baseline_evaluations, kf_max=args.kf_max,
                               shared_kf=not args.per_joint_kf, design_start=not args.no_design_start, progress=progress)
    if not args.no_dig_check:
        say("checking the gains on the default dig")
    dig_check = None if args.no_dig_check else _dig_check(machine, soil, contact, {"start": initial, "tuned": result.gains, **compare},
                                                          args.actuator, {"start": inner0, "tuned": result.inner})
    horizon = args.horizon
    t = np.asarray(result.responses.t)
    rows = [(name, check, _nominal(experiments, metrics, horizon)) for name, (_, check, metrics, _) in compared.items()]
    rows.append(("start: " + ("sweep's nearest" if swept else "second-order" if args.start == "second-order" else args.start)[:15],
                 result.initial_check, _nominal(experiments, result.initial_metrics, horizon)))
    if baseline is not None:
        rows.append(("nelder-mead", baseline.check, _nominal(experiments, baseline.metrics, horizon)))
    rows.append((f"tuned ({args.method})", result.check, _nominal(experiments, result.metrics, horizon)))
    report = {
        "exdyn_version": __version__,
        "verb": "tune",
        "spec": {"overshoot_pct": spec.overshoot, "settling_time_s": spec.settling_time, "band": spec.band,
                 "overshoot_tolerance_pct": spec.overshoot_tolerance, "robust_overshoot_pct": spec.robust_overshoot,
                 "robust_settling_time_s": spec.robust_settling_time},
        "met": result.met,
        "message": result.message,
        "binding": result.check.binding,
        "gains": {"before": _gains_dict(initial), "after": _gains_dict(result.gains), "start": start_label},
        "constraints": {"before": result.initial_check.constraints, "after": result.check.constraints},
        "worst": {"before": result.initial_check.worst, "after": result.check.worst},
        "actuator": args.actuator,
        "inner_loop": None if not hydraulic else {
            "tuned": not args.no_inner_tuning,
            "bandwidth_rad_s": {"before": inner_bandwidths(machine, inner0).tolist(),
                                "after": inner_bandwidths(machine, result.inner).tolist()},
            "force_gain_per_N": {"before": np.asarray(inner0.force_gain, float).tolist(),
                                 "after": np.asarray(result.inner.force_gain, float).tolist()},
        },
        "experiments": {
            "set": args.experiment_set, "summary": set_summary(experiments),
            "count": len(experiments), "horizon_s": horizon, "rate_hz": args.rate,
            "before": _metrics_rows(experiments, result.initial_metrics, None),
            "after": _metrics_rows(experiments, result.metrics, result.responses.peak_force_ratio),
        },
        "tuner": {"method": args.method, "iterations": result.iterations, "wall_time_s": result.wall_time,
                  "compile_time_s": result.compile_time, "objective": result.history.objective},
        "compared": {
            name: {"gains": _gains_dict(gains), "met": check.met, "worst": check.worst, "binding": check.binding,
                   "nominal": _nominal(experiments, metrics, horizon),
                   "experiments": _metrics_rows(experiments, metrics, res.peak_force_ratio)}
            for name, (gains, check, metrics, res) in compared.items()
        },
        "dig_check": dig_check,
        "feasibility": None if feas is None else {
            "method": "second-order designs, worst case over the set per group; best settling among the designs within the robust overshoot",
            "feasible": feas.feasible, "groups": feas.rows,
            "designs": [_point_dict(p) for p in feas.points],
        },
        "baseline": None if baseline is None else {
            "method": "scipy Nelder-Mead on the exact objective", "gains": _gains_dict(baseline.gains), "met": baseline.met,
            "evaluations": baseline.evaluations, "wall_time_s": baseline.wall_time, "time_to_spec_s": baseline.time_to_spec,
            "worst": baseline.check.worst, "binding": baseline.check.binding,
        },
        "options": {k: v for k, v in vars(args).items() if k != "func"},
    }

    def writer(d: Path):
        save_gains(d / "gains.toml", result.gains, mass_offset=0.1,
                   meta={"source": "exdyn tune", "met": bool(result.met), "overshoot_pct": spec.overshoot, "settling_time_s": spec.settling_time,
                         "experiments": len(experiments)})
        before = (result.initial_y, result.initial_target)
        atomic_write_text(d / "steps.csv", _steps_csv(t, experiments, before, (result.responses.y, result.responses.target)))
        plot_step_responses(t, experiments, result.initial_y, result.responses.y, result.responses.target, spec, d / "steps.png")
        if front is not None:
            atomic_write_text(d / "frontier.csv", _frontier_csv(front))
            plot_frontier(front, spec, d / "frontier.png",
                          title=f"second-order designs on the {args.experiment_set} set, {args.actuator} drive")
        names = sorted(p.name for p in d.iterdir())
        report["files"] = sorted([*names, "report.json"])
        atomic_write_text(d / "report.json", json.dumps(json_safe(report), indent=2, allow_nan=False) + "\n")

    names = write_outputs(out, writer)
    print(_table(rows, horizon))
    print(f"\ntuner: {result.iterations} iterations, {result.wall_time:.1f} s (first evaluation incl. compilation {result.compile_time:.1f} s)")
    if baseline is not None:
        tts = f"{baseline.time_to_spec:.1f} s" if math.isfinite(baseline.time_to_spec) else "never"
        print(f"nelder-mead: {baseline.evaluations} simulations, {baseline.wall_time:.1f} s, spec reached: {tts}")
    if dig_check is not None:
        print("\nthe default dig with these gains (MSE of the three joints, ram time at a force limit):")
        for name, d in dig_check.items():
            sat = ", ".join(f"{k} {v:.3f} s" for k, v in d["saturation_time_s"].items())
            print(f"  {name:<20} MSE {d['mse_rad2']:.3e} rad^2, largest edge error x {d['max_tip_error_x_m'] * 1e3:.1f} / z {d['max_tip_error_z_m'] * 1e3:.1f} mm; saturated: {sat}")
    print(result.message)
    if feas is not None:
        print(f"\nfeasibility within {spec.robust_overshoot:g} % worst overshoot (second-order designs aimed at "
              f"{', '.join(f'{v:g}' for v in sorted({p.overshoot_target for p in feas.points}))} %, worst case over the set; "
              f"binding limit read at the {spec.overshoot:g} % / {spec.settling_time:g} s design):")
        print(feas.table())
    g = result.gains
    print(f"gains ({g.space} space): Kp = {np.round(np.asarray(g.kp), 1).tolist()}, Kd = {np.round(np.asarray(g.kd), 2).tolist()}, "
          f"Kf = {np.round(np.asarray(g.kf), 3).tolist()}")
    if hydraulic:
        print(f"inner force loops: bandwidth {np.round(inner_bandwidths(machine, result.inner), 1).tolist()} rad/s"
              + (" (not tuned)" if args.no_inner_tuning else ""))
    print(f"\nwrote {out}/: {' '.join(names)}")
    return 0 if result.met else 1

