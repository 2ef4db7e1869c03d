"""Benchmark: throughput of the batched closed-loop dig (controller steps per second).

The full closed loop of the paper's scenario (computed-torque controller, rams,
Alekseeva soil, RK4 at 1 ms, summary only), for a batch of soils with k_s spread
over 0.5-1.5 times the paper's value, through two paths:

* ``old``: ``jax.jit(jax.vmap(simulate))``, the single-trajectory simulator vmapped;
* ``new``: :func:`exdyn_jax.simulation.simulate_batch` (tuple carry, written-out
  RK4 stages, fusion barriers); ``new-nobarrier`` is the same without barriers.

For each dtype and batch size it prints the compile time (lower + compile) and
the run time after compilation (median and best of ``--repeats`` interleaved
runs), controller steps per second (batch * steps / run time), nanoseconds per
sample-step, and how far the new path's summaries are from the old path's.
``--devices 2`` splits the batch over two XLA host devices with ``shard_map``
(one per core; set here through ``XLA_FLAGS`` before JAX is imported, so run it
as its own process). ``--hlo`` also prints op counts of the compiled programs.

Run: ``python benchmarks/bench_batch_step.py 256 1024 4096 [--dtype float64 float32]
[--devices 2] [--duration 1.0] [--repeats 3] [--paths old new] [--hlo]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

PATHS = ("old", "new", "new-nobarrier")
HLO_OPS = ("fusion", "conditional", "divide", "sqrt", "rsqrt", "exponential", "log-plus-one", "tanh", "multiply", "add")


def _args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("batch", type=int, nargs="+", help="batch sizes (samples per run)")
    ap.add_argument("--duration", type=float, default=1.0, help="simulated seconds per sample (default 1)")
    ap.add_argument("--start", type=float, default=0.0, help="start of the window of the dig, s (default 0)")
    ap.add_argument("--dtype", nargs="+", default=["float64"], choices=["float64", "float32"])
    ap.add_argument("--devices", type=int, default=1, help="XLA host devices to split the batch over (default 1)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--paths", nargs="+", default=["old", "new"], choices=PATHS)
    ap.add_argument("--hlo", action="store_true", help="print op counts of the compiled programs")
    args = ap.parse_args(argv)
    if args.devices < 1:
        ap.error("--devices must be at least 1")
    for b in args.batch:
        if b < 1 or b % args.devices:
            ap.error(f"batch size {b} must be a positive multiple of --devices {args.devices}")
    return args


def _hlo_counts(text: str) -> str:
    """Instructions of each kind in the optimised HLO (all computations: the old path's
    RK4 stages are one scanned body, counted once)."""
    return " ".join(f"{op}={text.count(' ' + op + '(')}" for op in HLO_OPS)


def main(argv=None):
    args = _args(argv)
    if args.devices > 1:
        if "jax" in sys.modules:
            raise SystemExit("--devices needs a fresh process: JAX is already imported")
        os.environ["XLA_FLAGS"] = (
            os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={args.devices}"
        ).strip()

    import dataclasses

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec

    from exdyn_jax.sim_options import SimOptions
    from exdyn_jax.reference import Reference
    from exdyn_jax.scenario import paper_scenario, plan_reference
    from exdyn_jax.simulation import simulate, simulate_batch

    devices = jax.devices()
    if len(devices) != args.devices:
        raise SystemExit(f"asked for {args.devices} devices, JAX has {len(devices)}")
    scen = paper_scenario("paper-acceleration")
    full = plan_reference(scen)
    first = round(args.start * scen.rate)
    n = round(args.duration * scen.rate) + 1
    if first + n > full.q.shape[0]:
        raise SystemExit(f"--start {args.start} + --duration {args.duration} runs past the end of the dig")
    steps = n
    mesh = Mesh(np.array(devices), ("batch",))
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from montecarlo.host import cpu_line

    print(cpu_line())
    print(
        f"device={devices[0].platform} x{len(devices)} steps={steps} (1 ms, RK4, soil, rams, controller; "
        f"batch of soils, k_s 0.5-1.5x; record=False)"
    )
    header = (
        f"{'path':14s} {'dtype':8s} {'dev':>3s} {'batch':>6s} {'compile':>8s} {'run med':>9s} {'run best':>9s} "
        f"{'steps/s med':>12s} {'steps/s best':>12s} {'ns/step':>8s}  vs old"
    )
    print(header)
    print(f"{'':14s} {'':8s} {'':>3s} {'':>6s} {'[s]':>8s} {'[ms]':>9s} {'[ms]':>9s} {'[M]':>12s} {'[M]':>12s} {'(best)':>8s}  max rel (field)")

    def cast(tree, dtype):
        return jax.tree_util.tree_map(
            lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree
        )

    for dtype_name in args.dtype:
        dtype = jnp.dtype(dtype_name)
        machine, soil, contact, ctrl = (cast(x, dtype) for x in (scen.machine, scen.soil, scen.contact, scen.controller))
        ref = cast(Reference(*(a[first : first + n] for a in full)), dtype)
        soil_axes = dataclasses.replace(jax.tree_util.tree_map(lambda _: None, soil), k_s=0)

        def make(path, machine=machine, soil=soil, contact=contact, ctrl=ctrl, ref=ref, soil_axes=soil_axes):
            if path == "old":

                def run(values):
                    def one(k):
                        return simulate(machine, dataclasses.replace(soil, k_s=k), contact, ctrl, ref, record=False).summary

                    return jax.vmap(one)(values)

            else:

                def run(values):
                    return simulate_batch(
                        machine, dataclasses.replace(soil, k_s=values), contact, ctrl, ref,
                        in_axes=(None, soil_axes, None, None, None),
                        options=SimOptions.batch(fusion_barriers="kinematics" if path == "new" else "off"),
                    )

            if len(devices) > 1:
                run = jax.shard_map(run, mesh=mesh, in_specs=PartitionSpec("batch"), out_specs=PartitionSpec("batch"))
            return jax.jit(run)

        for batch in args.batch:
            k_s = jnp.linspace(0.5, 1.5, batch, dtype=dtype) * soil.k_s
            compiled, compile_s, outputs = {}, {}, {}
            for path in args.paths:
                t0 = time.perf_counter()
                compiled[path] = make(path).lower(k_s).compile()
                compile_s[path] = time.perf_counter() - t0
                outputs[path] = jax.device_get(jax.block_until_ready(compiled[path](k_s)))  # warm-up
            runs = {path: [] for path in args.paths}
            for _ in range(args.repeats):  # interleaved: the machine's speed drifts
                for path in args.paths:
                    t0 = time.perf_counter()
                    jax.block_until_ready(compiled[path](k_s))
                    runs[path].append(time.perf_counter() - t0)
            for path in args.paths:
                med, best = statistics.median(runs[path]), min(runs[path])
                agree = "-"
                if "old" in outputs and path != "old":
                    rel, worst = 0.0, ""
                    for name, a, b in zip(outputs["old"]._fields, outputs[path], outputs["old"]):
                        if a is None or b is None:  # reference_outside: a PathReference's only
                            continue
                        a, b = np.asarray(a, float), np.asarray(b, float)
                        ok = np.isfinite(b) & np.isfinite(a)
                        if ok.any():
                            r = float(np.max(np.abs(a[ok] - b[ok]) / np.maximum(np.abs(b[ok]), 1e-300)))
                            rel, worst = max((rel, worst), (r, name))
                    agree = f"{rel:8.1e} ({worst})"
                print(
                    f"{path:14s} {dtype_name:8s} {len(devices):3d} {batch:6d} {compile_s[path]:8.2f} {med * 1e3:9.1f} "
                    f"{best * 1e3:9.1f} {batch * steps / med / 1e6:12.3f} {batch * steps / best / 1e6:12.3f} "
                    f"{best / (batch * steps) * 1e9:8.1f}  {agree}",
                    flush=True,
                )
            if args.hlo:
                for path in args.paths:
                    print(f"  hlo {path:14s} {_hlo_counts(compiled[path].as_text())}")


if __name__ == "__main__":
    main()
