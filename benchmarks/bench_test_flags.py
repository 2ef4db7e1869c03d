"""Benchmark: the test suite's extra XLA:CPU flag against the CLI's settings.

The tests compile with ``--xla_llvm_disable_expensive_passes=true`` on top of
the CLI's flags (``tests/conftest.py``, ``TEST_XLA_FLAGS``) because most of a
clean clone's test time is compilation. This script compiles, in one process,
the paper's dig (forward, summary only and recorded) and the checkpointed
reverse-mode gradient of its tracking loss with respect to every machine leaf
and the gains, once with the CLI's settings and once with the flag added (as a
per-program compiler option), and reports:

* the compile time of each program;
* whether the two builds give the same results to the bit;
* the run times, interleaved (median of ``--repeats``).

Run: ``python benchmarks/bench_test_flags.py [--duration 5] [--repeats 7]``.
Results are recorded in ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax

from exdyn_jax.sim_options import SimOptions
from exdyn_jax.xla_options import use_fast_compile


def _same(a, b) -> bool:
    import numpy as np

    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    use_fast_compile()  # the CLI's settings: before the backend starts
    jax.config.update("jax_enable_x64", True)

    from exdyn_jax.reference import Reference
    from exdyn_jax.scenario import paper_scenario, plan_reference
    from exdyn_jax.simulation import simulate

    scen = paper_scenario("paper-acceleration")
    n = int(round(args.duration * scen.rate))
    ref = Reference(*(a[: n + 1] for a in plan_reference(scen)))
    m, soil, contact, ctrl = scen.machine, scen.soil, scen.contact, scen.controller
    fargs = (m, soil, contact, ctrl, ref)

    def loss(machine, gains):
        return simulate(machine, soil, contact, dataclasses.replace(ctrl, gains=gains), ref, record=False, options=SimOptions(checkpoint=True)).summary.mse

    builds = {"cli": {}, "tests": {"xla_llvm_disable_expensive_passes": True}}
    programs = {}
    print(f"device={jax.devices()[0].platform} steps={ref.q.shape[0]} dtype=float64")
    for name, options in builds.items():
        t0 = time.perf_counter()
        forward = simulate.lower(*fargs, record=False).compile(compiler_options=options)
        t1 = time.perf_counter()
        gradient = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(m, ctrl.gains).compile(compiler_options=options)
        t2 = time.perf_counter()
        recorded = simulate.lower(*fargs, record=True).compile(compiler_options=options)
        programs[name] = (forward, gradient, recorded)
        print(f"{name:5s} compile: forward {t1 - t0:6.2f} s  checkpointed gradient {t2 - t1:6.2f} s")

    cli, tests = programs["cli"], programs["tests"]
    print("same to the bit: forward", _same(cli[0](*fargs), tests[0](*fargs)),
          " gradient", _same(cli[1](m, ctrl.gains), tests[1](m, ctrl.gains)),
          " recorded", _same(cli[2](*fargs), tests[2](*fargs)))

    times = {name: ([], []) for name in programs}
    for _ in range(args.repeats):
        for name, (forward, gradient, _) in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(forward(*fargs))
            t1 = time.perf_counter()
            jax.block_until_ready(gradient(m, ctrl.gains))
            t2 = time.perf_counter()
            times[name][0].append(t1 - t0)
            times[name][1].append(t2 - t1)
    for name, (tf, tg) in times.items():
        print(f"{name:5s} run: forward {statistics.median(tf) * 1e3:8.2f} ms  gradient {statistics.median(tg) * 1e3:8.1f} ms")


if __name__ == "__main__":
    main()
