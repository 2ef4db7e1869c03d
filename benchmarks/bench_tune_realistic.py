"""What `exdyn tune` costs on the realistic set, on either actuator, against the small-signal set in the same run.

Times, float64 on the local CPU device:

1. one primal simulation of the whole set (the verification's and the sweep's
   program): compile apart from run, control steps per second, for the realistic
   set (180 experiments) and, as the baseline, the small-signal set (108);
2. the tuner from the second-order design (first evaluation, i.e. tracing,
   compiling and one forward-mode simulation, apart from the rest);
3. the feasibility sweep (the 21 designs `exdyn tune` runs when the spec is not met).

    python benchmarks/bench_tune_realistic.py [--actuator force|hydraulic] [--iterations 60] [--skip tuner sweep]
"""

from __future__ import annotations

import argparse
import platform
import time

import jax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--actuator", default="force", choices=("force", "hydraulic"))
    ap.add_argument("--iterations", type=int, default=60, help="most tuner iterations")
    ap.add_argument("--horizon", type=float, default=0.3, help="experiment horizon of the primal timing and the tuner, s")
    ap.add_argument("--skip", nargs="*", default=(), choices=("primal", "tuner", "sweep"))
    args = ap.parse_args()
    from exdyn_jax.xla_options import use_fast_compile

    use_fast_compile()
    jax.config.update("jax_enable_x64", True)
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.soil import silty_clay_1996
    from tuning.baselines import second_order_design
    from tuning.experiments import experiment_substeps, realistic_experiments, robust_experiments, simulate_steps
    from tuning.feasibility import DEFAULT_SETTLING_TARGETS, FEASIBILITY_OVERSHOOTS, design_sweep, feasibility
    from tuning.spec import TuningSpec
    from tuning.tuner import TunerOptions, tune

    machine, soil = koivo1996(), silty_clay_1996()
    plan = default_dig_plan(soil)
    spec = TuningSpec()
    start = second_order_design(spec)
    realistic = realistic_experiments(machine, plan, soil)
    small = robust_experiments(machine, plan)
    sub = experiment_substeps(args.actuator, 1000.0)
    print(f"device {jax.devices()[0].platform} ({platform.processor() or platform.machine()}), float64, actuator {args.actuator}, "
          f"{sub} RK4 sub-step(s) per 1 ms period, horizon {args.horizon} s")
    if "primal" not in args.skip:
        print(f"{'set':<14} {'batch':>5} {'compile s':>9} {'run s':>7} {'control steps/s':>15}")
        for name, ex in (("small-signal", small), ("realistic", realistic)):
            t0 = time.perf_counter()
            jax.block_until_ready(simulate_steps(machine, soil, start, ex, duration=args.horizon, actuator=args.actuator))
            first = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(simulate_steps(machine, soil, start, ex, duration=args.horizon, actuator=args.actuator))
            run = time.perf_counter() - t0
            steps = len(ex) * (round(args.horizon * 1000) + 1)
            print(f"{name:<14} {len(ex):>5} {first - run:>9.2f} {run:>7.3f} {steps / run:>15.3g}")
    if "tuner" not in args.skip:
        t0 = time.perf_counter()
        res = tune(machine, soil, realistic, start, spec, options=TunerOptions(actuator=args.actuator, iterations=args.iterations,
                                                                                 duration=args.horizon))
        wall = time.perf_counter() - t0
        per = (wall - res.compile_time) / max(res.iterations - 1, 1)
        print(f"tuner: {res.iterations} evaluations, {wall:.1f} s (first evaluation incl. compilation {res.compile_time:.1f} s, "
              f"then {per:.2f} s per evaluation); met: {res.met}")
    if "sweep" not in args.skip:
        overshoots = sorted({*FEASIBILITY_OVERSHOOTS, spec.overshoot})
        t0 = time.perf_counter()
        points = design_sweep(machine, soil, realistic, spec, overshoots=overshoots, settling_targets=DEFAULT_SETTLING_TARGETS,
                              duration=1.5, actuator=args.actuator)
        wall = time.perf_counter() - t0
        print(f"feasibility sweep: {len(points)} designs of {len(realistic)} experiments x 1.5 s in {wall:.1f} s")
        print(feasibility(points, spec, args.actuator).table())


if __name__ == "__main__":
    main()
