"""Benchmark: where the simulation-error fit's time goes, stage by stage.

Runs ``identification.identify.identify(..., method="simulation",
force_noise=0.005, holdout=0)`` once, cold, on the 60 s benchmark logs of
``bench_identify.py`` and prints:

* every progress report with its time since the call started (the start
  candidates, each stage's steps);
* the wall time of each stage (from the reports);
* the largest tracing and compilation times, per program, and how often (JAX's
  ``/jax/core/compile/*`` monitoring events);
* the evaluations, whether the fit converged, and the median and largest
  relative error of the base parameters and soil products.

Run: ``python benchmarks/bench_simulation_stages.py [--cache /tmp/idcache]``
(the logs are made once, as by ``bench_identify.py``). To compare two
commits, run it on each, in turn, more than once: this machine's speed drifts
by tens of percent between runs minutes apart.
"""

from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

import jax


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="benchmarks/.cache/identify60", help="folder of the generated logs (made once)")
    ap.add_argument("--top", type=int, default=12, help="how many compile and trace entries to print")
    args = ap.parse_args(argv)

    from exdyn_jax.xla_options import use_fast_compile

    use_fast_compile()  # the exdyn commands' settings, before the backend starts
    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from bench_identify import make_data
    from exdyn_jax.config_io import load_soil
    from exdyn_jax.machine import koivo1996, load_machine
    from exdyn_jax.soil import SoilContact
    from exdyn_jax.soil_classes import soil_preset
    from identification.data import load_logs
    from identification.identify import identify
    from identification.regressor import parameter_vector

    compile_s: dict[tuple[str, str], float] = collections.defaultdict(float)
    compile_n: dict[tuple[str, str], int] = collections.defaultdict(int)

    def listen(event, duration, **kw):
        if event.startswith("/jax/core/compile/"):
            key = (event.rsplit("/", 1)[-1].replace("_duration", ""), str(kw.get("fun_name")))
            compile_s[key] += duration
            compile_n[key] += 1

    jax.monitoring.register_event_duration_secs_listener(listen)

    paths = make_data(Path(args.cache))
    truth = load_machine(paths[1].parent / "true_machine.toml")
    true_soil = load_soil(paths[1].parent / "true_soil.toml")
    contact = SoilContact(**{**true_soil.contact, "ground_height": 0.0})
    logs = load_logs(paths, machine=koivo1996(), contact=contact)
    print(f"device {jax.devices()[0].platform}, float64, {len(paths)} logs")

    compile_s.clear()  # the fit's programs only, not those that made the logs
    compile_n.clear()
    t0 = time.perf_counter()
    ends: dict[str, float] = {}

    def progress(line: str):
        now = time.perf_counter() - t0
        print(f"{now:8.2f} s  {line}", flush=True)
        if line.endswith("(done)"):  # a stage's last report: "  <stage>: step i of at most n, cost c (done)"
            ends[line.strip().split(": step")[0]] = now
        elif line.startswith("simulation error:") and not ends:
            ends["data and least squares (the start)"] = now

    ident = identify(logs, koivo1996(), soil_preset("dry_sand", "alekseeva"), method="simulation", holdout=0,
                     force_noise=0.005, progress=progress)
    total = time.perf_counter() - t0

    print()
    print("stage                                        ends at s   took s")
    last = 0.0
    for stage, end in ends.items():
        print(f"{stage[:44]:<44} {end:>9.2f} {end - last:>8.2f}")
        last = end
    print(f"{'whole call':<44} {total:>9.2f}")
    print("(the first row after least squares includes building the problem, the force-noise weights among it,")
    print(" and compiling the fit's loop)")
    print()
    print("tracing and compiling, largest first (s in all, times, event, program)")
    for (event, fun), seconds in sorted(compile_s.items(), key=lambda kv: -kv[1])[: args.top]:
        print(f"{seconds:8.2f} {compile_n[event, fun]:>3}  {event:<28} {fun}")
    r = ident.result
    rel = ident.base_relative_error(parameter_vector(truth, true_soil.soil))
    print()
    print(f"evaluations {r.iterations} ({r.jacobians} with Jacobians), converged {r.converged}; base parameters and soil products: "
          f"median relative error {np.median(rel):.2e}, largest {np.max(rel):.2e}")


if __name__ == "__main__":
    main()
