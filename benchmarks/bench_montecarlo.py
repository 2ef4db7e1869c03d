"""Benchmark: Monte-Carlo throughput of the closed-loop dig, next to two baselines.

In one run, on the same machine:

* **exdyn-jax**: the batch engine of ``exdyn montecarlo`` (:class:`montecarlo.engine.DigBatch`):
  the full closed loop (controller, rams, Alekseeva soil, RK4 at 1 ms), one
  soil per sample (``k_s`` varied), in calls of one compiled block sharded over
  the local devices, float64 and float32; compile time apart from run time;
  with one dig plan shared by every sample and with a plan per sample (the cut
  depth sampled in 0.3-0.6 m, as the shipped spec does), timed in turn;
* **NumPy**: the same closed loop written plainly in NumPy, stepped over the
  batch (``benchmarks/numpy_closed_loop.py``, tested equal to ``simulate``);
* **MuJoCo**: ``mujoco.rollout`` (multi-threaded C) of the same three-link arm
  with precomputed torques, RK4 and Euler (``benchmarks/mujoco_arm.py``): raw
  engine speed, without our controller or soil.

Throughput is in controller steps per second (batch x steps / run time) and in
digs per second (scaled to the 5 s dig). The resident memory after each batch
shows that the chunked engine stays flat in N.

Run: ``python benchmarks/bench_montecarlo.py [--batches 256,1024,4096,16384]
[--duration 1.0] [--devices 2] [--chunk 2048] [--plans shared,per-sample]``; the
CPU model and its vector extensions are printed first (``XLA_FLAGS=--xla_cpu_max_isa=AVX2``
caps what XLA uses). Results: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _rss_mib() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", default="256,1024,4096,16384", help="batch sizes (comma-separated)")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated seconds per dig (default 1; the 5 s dig's rate is the same per step)")
    ap.add_argument("--devices", type=int, default=os.cpu_count() or 1, help="host devices to shard over")
    ap.add_argument("--chunk", type=int, default=2048, help="samples per call of the engine (its block times the devices)")
    ap.add_argument("--plans", default="shared,per-sample", help="dig plans: one shared by every sample, one per sample (cut depth sampled)")
    ap.add_argument("--dtypes", default="float64,float32")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--numpy-batches", default="256,4096", help="batches of the NumPy baseline ('' to skip)")
    ap.add_argument("--mujoco-batches", default="256,4096", help="batches of the MuJoCo baseline ('' to skip)")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="MuJoCo rollout threads")
    ap.add_argument("--xla-defaults", action="store_true", help="keep XLA's default compiler settings (by default the ones exdyn uses, exdyn_jax.xla_options)")
    args = ap.parse_args(argv)
    if not args.xla_defaults:  # before the first computation: XLA reads its flags when the backend starts
        from exdyn_jax.xla_options import use_fast_compile

        use_fast_compile()

    import jax

    jax.config.update("jax_num_cpu_devices", args.devices)
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from exdyn_jax.reference import Reference
    from exdyn_jax.scenario import paper_scenario, plan_reference
    from exdyn_jax.soil_classes import SOIL_PROPERTIES
    from exdyn_jax import replace
    from montecarlo.engine import DigBatch
    from montecarlo.host import cpu_line

    scen = paper_scenario("paper-acceleration")
    devices = jax.local_devices()
    dev = devices[0]
    steps = int(round(args.duration * scen.rate)) + 1
    base = replace(scen, controller_soil=scen.soil, duration=args.duration)
    soil_defaults = dict(k_p=1.0005, mu=0.1, N=1.0)
    print(cpu_line())
    print(f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"device={dev.platform}:{dev.device_kind} x {len(devices)}  steps/dig={steps} (1 ms, RK4, Alekseeva soil, rams, "
          f"computed torque + PD, mass offset 10 %)  chunk={args.chunk}")
    print(f"{'engine':34s} {'dtype':8s} {'batch':>6s} {'compile s':>9s} {'run s':>8s} {'M steps/s':>9s} {'digs/s (5 s)':>12s} {'RSS MiB':>8s}")

    batches = [int(b) for b in args.batches.split(",") if b]
    paper = {k: float(v) for k, v in zip(("density", "k_s", "eps"), (scen.soil.density, scen.soil.k_s, scen.soil.eps))}
    compiled_for = {}
    ours = {}
    plans = [p for p in args.plans.split(",") if p]
    names = {"shared": tuple(SOIL_PROPERTIES), "per-sample": (*SOIL_PROPERTIES, "cut_depth")}
    for dtype in args.dtypes.split(","):
        for b in batches:
            size = int(math.ceil(min(args.chunk, b) / len(devices)))
            rng = np.random.default_rng(b)
            values = {k: np.full(b, 0.5) for k in SOIL_PROPERTIES}
            values.update(density=np.full(b, paper["density"]), eps=np.full(b, paper["eps"]),
                          k_s=paper["k_s"] * rng.uniform(0.5, 4.0, b), cut_depth=rng.uniform(0.3, 0.6, b))
            models = np.full(b, "alekseeva")
            fns, compile_s = {}, {}
            for plan in plans:
                key = (dtype, plan, size)
                compile_s[plan] = 0.0
                if key not in compiled_for:
                    t0 = time.perf_counter()
                    compiled_for[key] = DigBatch(base, names[plan], ("alekseeva",), np.dtype(dtype), devices, block=size,
                                                   soil_defaults=soil_defaults)
                    compiled_for[key].compile()
                    compile_s[plan] = time.perf_counter() - t0
                fns[plan] = compiled_for[key]
            runs = {plan: [] for plan in plans}
            for _ in range(args.repeats):  # the plans in turn, so that a busy minute hits both
                for plan, fn in fns.items():
                    t1 = time.perf_counter()
                    out = fn({k: values[k] for k in names[plan]}, models)
                    runs[plan].append(time.perf_counter() - t1)
                    assert np.all(np.isfinite(out["mse"]))
            for plan in plans:
                run_s = statistics.median(runs[plan])
                rate = b * steps / run_s
                ours[(dtype, plan, b)] = rate
                label = f"DigBatch {plan} plan ({len(devices)} dev)"
                print(f"{label:34s} {dtype:8s} {b:6d} {compile_s[plan]:9.2f} {run_s:8.3f} "
                      f"{rate / 1e6:9.3f} {rate / 5001:12.0f} {_rss_mib():8.0f}")
            if len(plans) == 2:
                print(f"{'  per-sample / shared run time':34s} {dtype:8s} {b:6d} {'':9s} "
                      f"{statistics.median(runs[plans[1]]) / statistics.median(runs[plans[0]]):8.2f}")

    import numpy_closed_loop as npl

    ref = plan_reference(scen)
    ref = Reference(*(a[:steps] for a in ref))
    for b in [int(x) for x in args.numpy_batches.split(",") if x]:
        for dtype in args.dtypes.split(","):
            k_s = float(scen.soil.k_s) * np.random.default_rng(b).uniform(0.5, 4.0, b)
            r = npl.time_numpy(scen.machine, scen.soil, scen.contact, scen.controller, ref, batch_k_s=k_s,
                               dtype=np.dtype(dtype), repeats=1, nominal_soil=scen.soil)
            print(f"{'NumPy closed loop (1 process)':34s} {dtype:8s} {b:6d} {'-':>9s} {r['median_s']:8.3f} "
                  f"{r['steps_per_s'] / 1e6:9.3f} {r['steps_per_s'] / 5001:12.0f} {_rss_mib():8.0f}")

    import mujoco_arm

    for integrator in ("RK4", "Euler"):
        model = mujoco_arm.make_model(scen.machine, integrator)
        for b in [int(x) for x in args.mujoco_batches.split(",") if x]:
            r = mujoco_arm.time_mujoco(model, b, steps, args.threads, repeats=args.repeats)
            print(f"{'MuJoCo rollout ' + integrator + ' (' + str(args.threads) + ' thr)':34s} {'float64':8s} {b:6d} {'-':>9s} "
                  f"{r['median_s']:8.3f} {r['steps_per_s'] / 1e6:9.3f} {r['steps_per_s'] / 5001:12.0f} {_rss_mib():8.0f}")


if __name__ == "__main__":
    main()
