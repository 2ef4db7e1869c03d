"""Wall time of a full tuning run against the gradient-free baseline, in one run.

Both start from the second-order design (Kf = 1) on the default robust set
(108 joint-step experiments, 0.3 s at 1 kHz, float64) and stop as soon as the
exact spec holds. Prints wall time (first evaluation, i.e. compilation plus one
simulation, apart), iterations / simulations, and the worst metrics per joint.

    python benchmarks/bench_tune.py [--start second-order|paper-acceleration|second-order-torque] [--baseline-evaluations 600]
"""

from __future__ import annotations

import argparse
import os
import platform

import jax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline-evaluations", type=int, default=600)
    ap.add_argument("--start", default="second-order", help="starting gains: the second-order design (Kf = 0.9) or a named design")
    ap.add_argument("--xla-defaults", action="store_true", help="keep XLA's default compiler settings (by default the ones exdyn uses, exdyn_jax.xla_options)")
    args = ap.parse_args()
    if not args.xla_defaults:  # before the first computation: XLA reads its flags when the backend starts
        from exdyn_jax.xla_options import use_fast_compile

        use_fast_compile()
    jax.config.update("jax_enable_x64", True)
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.soil import silty_clay_1996
    from tuning.baselines import nelder_mead, second_order_design
    from tuning.experiments import robust_experiments
    from tuning.spec import TuningSpec
    from tuning.tuner import tune

    machine, soil = koivo1996(), silty_clay_1996()
    experiments = robust_experiments(machine, default_dig_plan(soil))
    spec = TuningSpec()
    if args.start == "second-order":
        start = second_order_design(spec)
    else:
        from exdyn_jax.scenario import drag_pose, named_gains

        start = named_gains(args.start, machine, drag_pose(machine, default_dig_plan(soil)))
    print(f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"device {jax.devices()[0].platform} ({platform.processor() or platform.machine()}), float64, {len(experiments)} experiments, start {args.start}")
    tuned = tune(machine, soil, experiments, start, spec)
    base = nelder_mead(machine, soil, experiments, start, spec, max_evaluations=args.baseline_evaluations)
    head = f"{'method':<24} {'met':>4} {'evals':>6} {'wall s':>7} {'first eval s':>12} " + " ".join(f"{j + ' OS/Ts':>16}" for j in ("boom", "arm", "bucket"))
    print(head)
    print("-" * len(head))

    def row(name, met, n, wall, first, check):
        w = " ".join(f"{v['overshoot']:>8.2f}/{v['settling_time']:.3f}" for v in check.worst.values())
        print(f"{name:<24} {'yes' if met else 'no':>4} {n:>6} {wall:>7.1f} {first:>12} {w}")

    row("gauss-newton (ours)", tuned.met, tuned.iterations, tuned.wall_time, f"{tuned.compile_time:.1f}", tuned.check)
    row("scipy Nelder-Mead", base.met, base.evaluations, base.wall_time, "-", base.check)
    print(f"time to spec: tuner {tuned.wall_time:.1f} s, Nelder-Mead {base.time_to_spec:.1f} s; ratio {base.time_to_spec / tuned.wall_time:.2f}")


if __name__ == "__main__":
    main()
