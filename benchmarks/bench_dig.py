"""Benchmark: one closed-loop dig, forward and reverse mode.

Measures, for the paper's scenario (5 s at 1 kHz, RK4, soil, rams, controller):

* compile time (lower + compile) and run time of one dig after compilation,
  in float64 and float32, with controller steps per second;
* the reverse-mode gradient of the tracking loss with respect to every machine
  leaf and the gains: compile time, run time, its ratio to the forward run, and
  the compiled program's temporary memory (XLA's memory analysis), with and
  without ``jax.checkpoint`` on the step.

Run: ``python benchmarks/bench_dig.py [--repeats 5] [--duration 5.0]``.
Results are recorded in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import os
import dataclasses
import statistics
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from exdyn_jax.sim_options import SimOptions  # noqa: E402
from exdyn_jax.reference import Reference  # noqa: E402
from exdyn_jax.scenario import paper_scenario, plan_reference  # noqa: E402
from exdyn_jax.simulation import simulate  # noqa: E402



def _layout(pack: bool, **changes) -> SimOptions:
    """The single-trajectory layout, with its constants packed or plain."""
    return SimOptions(**changes) if pack else SimOptions(constants="plain", solve="cholesky", **changes)

def _cast(tree, dtype):
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) else x, tree)


def _time(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    ap.add_argument("--batch", type=int, default=0, help="also time a vmap over this many soils (k_s varied)")
    ap.add_argument("--no-gradient", action="store_true", help="skip the reverse-mode rows")
    ap.add_argument("--chunk-ab", action="store_true",
                    help="also time the float64 forward run with a plain scan (chunk=1) against the default chunked scan, interleaved")
    ap.add_argument("--pack-ab", action="store_true",
                    help="also time the float64 forward run and checkpointed gradient of the plain program (pack=False: "
                         "constants unpacked, Cholesky solve) against the single-trajectory one (the default: packed "
                         "constants, adjugate solve), interleaved")
    ap.add_argument("--xla-defaults", action="store_true", help="keep XLA's default compiler settings (by default the ones exdyn uses, exdyn_jax.xla_options)")
    args = ap.parse_args(argv)
    if not args.xla_defaults:  # before the first computation: XLA reads its flags when the backend starts
        from exdyn_jax.xla_options import use_fast_compile

        use_fast_compile()

    device = jax.devices()[0]
    scen = paper_scenario("paper-acceleration")
    ref64 = plan_reference(scen)
    n = int(round(args.duration * scen.rate))
    ref64 = Reference(*(a[: n + 1] for a in ref64))
    steps = ref64.q.shape[0]
    print(f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"device={device.platform}:{device.device_kind} steps={steps} (dt=1 ms, RK4, soil, rams, controller)")

    forward_s = {}
    for dtype in (jnp.float64, jnp.float32):
        name = jnp.dtype(dtype).name
        m, soil, contact, ctrl, ref = (_cast(x, dtype) for x in (scen.machine, scen.soil, scen.contact, scen.controller, ref64))
        fargs = (m, soil, contact, ctrl, ref)
        t0 = time.perf_counter()
        compiled = simulate.lower(*fargs, record=False).compile()
        compile_s = time.perf_counter() - t0
        run_s = _time(compiled, fargs, args.repeats)
        forward_s[name] = run_s
        mse = float(compiled(*fargs).summary.mse)
        print(
            f"forward  dtype={name:7s} batch=1 compile={compile_s:6.2f} s  run={run_s * 1e3:8.2f} ms  "
            f"steps/s={steps / run_s / 1e6:6.3f} M  mse={mse:.4e}"
        )

    m, soil, contact, ctrl, ref = scen.machine, scen.soil, scen.contact, scen.controller, ref64

    if args.chunk_ab:
        fargs = (m, soil, contact, ctrl, ref)
        progs = {c: simulate.lower(*fargs, record=False, options=SimOptions(chunk=c)).compile() for c in (1, None)}
        times = {c: [] for c in progs}
        for _ in range(max(3, args.repeats)):
            for c, prog in progs.items():
                times[c].append(_time(prog, fargs, 1))
        for c, ts in times.items():
            label = "plain scan (chunk=1)" if c == 1 else "chunked (default)"
            print(f"chunk-ab float64 {label:22s} run={statistics.median(ts) * 1e3:8.2f} ms")

    if args.pack_ab:
        def pack_loss(machine, gains, pack):
            c = dataclasses.replace(ctrl, gains=gains)
            return simulate(machine, soil, contact, c, ref, record=False, options=_layout(pack, checkpoint=True)).summary.mse

        programs = {}
        for pack in (False, True):
            fwd = simulate.lower(m, soil, contact, ctrl, ref, record=False, options=_layout(pack)).compile()
            grad = jax.jit(jax.grad(pack_loss, argnums=(0, 1)), static_argnums=2).lower(m, ctrl.gains, pack).compile()
            programs[pack] = ((fwd, (m, soil, contact, ctrl, ref)), (grad, (m, ctrl.gains)))
        times = {pack: ([], []) for pack in programs}
        for _ in range(max(3, args.repeats)):
            for pack, progs in programs.items():
                for j, (prog, pargs) in enumerate(progs):
                    times[pack][j].append(_time(prog, pargs, 1))
        for pack, (tf, tg) in times.items():
            f, g = statistics.median(tf), statistics.median(tg)
            print(f"pack-ab  float64 pack={str(pack):5s} forward run={f * 1e3:8.2f} ms  gradient checkpoint=True run={g * 1e3:8.2f} ms  "
                  f"ratio={g / f:5.2f}")

    if args.batch:
        # a batch of digs over soils: the Monte-Carlo shape of the work
        k_s = jnp.linspace(0.5, 1.5, args.batch) * soil.k_s

        def batch_mse(ks):
            one = lambda k: simulate(m, dataclasses.replace(soil, k_s=k), contact, ctrl, ref, record=False, options=SimOptions.vmapped()).summary.mse  # noqa: E731
            return jax.vmap(one)(ks)

        t0 = time.perf_counter()
        compiled = jax.jit(batch_mse).lower(k_s).compile()
        compile_s = time.perf_counter() - t0
        run_s = _time(compiled, (k_s,), max(1, args.repeats // 2))
        print(
            f"batch    dtype=float64 batch={args.batch} compile={compile_s:6.2f} s  run={run_s * 1e3:8.1f} ms  "
            f"steps/s={args.batch * steps / run_s / 1e6:6.3f} M  digs/s={args.batch / run_s:8.1f}"
        )
    if args.no_gradient:
        return

    for checkpoint in (False, True):

        def loss(machine, gains):
            c = ctrl.__class__(gains=gains, mass_offset=ctrl.mass_offset, noise_q=ctrl.noise_q, noise_qd=ctrl.noise_qd, delay=ctrl.delay)
            return simulate(machine, soil, contact, c, ref, record=False, options=SimOptions(checkpoint=checkpoint)).summary.mse

        grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
        t0 = time.perf_counter()
        compiled = grad.lower(m, ctrl.gains).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        temp_mb = getattr(mem, "temp_size_in_bytes", float("nan")) / 2**20 if mem is not None else float("nan")
        run_s = _time(compiled, (m, ctrl.gains), args.repeats)
        n_leaves = len(jax.tree_util.tree_leaves((m, ctrl.gains)))
        print(
            f"gradient float64 checkpoint={str(checkpoint):5s} leaves={n_leaves} compile={compile_s:6.2f} s  "
            f"run={run_s * 1e3:8.2f} ms  ratio_to_forward={run_s / forward_s['float64']:5.2f}  temp_memory={temp_mb:8.1f} MiB"
        )


if __name__ == "__main__":
    main()
