"""Where the tuner's first evaluation goes: tracing, lowering, compiling, running.

For the default robust set (108 joint-step experiments, 0.3 s at 1 kHz,
float64), times each stage of the two programs of a tuning run: the primal
simulation of the set (``tuning.experiments.simulate_steps``, what Nelder-Mead
runs) and the forward-mode metrics and Jacobians (``tuning.tuner.metrics_and_jacobians``,
what the tuner runs), then two calls of each compiled program.

    python benchmarks/bench_tune_compile.py [--xla-defaults]

No persistent compilation cache is used (every stage is timed cold).
"""

from __future__ import annotations

import argparse
import os
import time

import jax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--xla-defaults", action="store_true", help="keep XLA's default compiler settings (by default the ones exdyn uses, exdyn_jax.xla_options)")
    args = ap.parse_args()
    if not args.xla_defaults:  # before the first computation: XLA reads its flags when the backend starts
        from exdyn_jax.xla_options import use_fast_compile

        use_fast_compile()
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_compilation_cache_dir", None)
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.soil import silty_clay_1996
    from tuning.baselines import second_order_design
    from tuning.experiments import simulate_steps, robust_experiments, step_contact
    from tuning.spec import TuningSpec
    from tuning.tuner import metrics_and_jacobians, search_space

    machine, soil = koivo1996(), silty_clay_1996()
    experiments = robust_experiments(machine, default_dig_plan(soil))
    spec = TuningSpec()
    gains = second_order_design(spec)
    contact = step_contact(None)
    theta, _ = search_space(gains, 0.9, True)
    print(f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"device={jax.devices()[0].platform} float64 experiments={len(experiments)} steps/experiment=301")
    programs = [
        ("primal (Nelder-Mead)", simulate_steps, (machine, soil, contact, gains, experiments), dict(duration=0.3, rate=1000.0, substeps=1), {}),
        ("forward-mode (tuner)", metrics_and_jacobians, (machine, soil, contact, theta, experiments),
         dict(space=gains.space, band=spec.band, late_after=spec.settling_time, duration=0.3, rate=1000.0),
         dict(band=spec.band, late_after=spec.settling_time)),
    ]
    print(f"{'program':<22} {'trace s':>8} {'lower s':>8} {'compile s':>10} {'run 1 s':>8} {'run 2 s':>8}")
    for name, fn, call_args, kwargs, dynamic in programs:
        t0 = time.perf_counter()
        traced = fn.trace(*call_args, **kwargs)
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        compiled = lowered.compile()
        t3 = time.perf_counter()
        runs = []
        for _ in range(2):
            a = time.perf_counter()
            jax.block_until_ready(compiled(*call_args, **dynamic))
            runs.append(time.perf_counter() - a)
        print(f"{name:<22} {t1 - t0:>8.2f} {t2 - t1:>8.2f} {t3 - t2:>10.2f} {runs[0]:>8.2f} {runs[1]:>8.2f}")


if __name__ == "__main__":
    main()
