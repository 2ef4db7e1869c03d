"""Benchmark: one Levenberg-Marquardt solve of the simulation-error fit, block against dense.

The normal equations of multiple shooting are block tridiagonal in the window
states with a dense border for the shared unknowns
(:mod:`identification.block_normal`). This times, for a problem of the size of
the issue's 60 s benchmark (the logs of ``bench_identify.py``, made once and
cached, cut into windows of ``--window`` s), the assembly of the normal
equations from the window blocks and the damped solve:

* block: ``simulation_error._assemble_blocks`` + ``block_normal.solve`` (what the fit runs);
* dense: ``simulation_error._assemble`` (the dense ``(n_p + W n_s)^2`` matrix,
  with the continuity rows as a dense Jacobian) + Cholesky, what the fit ran before.

The window blocks are random (the cost does not depend on their values); both
give the same step (the relative difference is printed). Compile time is
printed separately from run time.

``--emitters`` also times, at the start values, what each step of the fit
evaluates: the window Jacobians (``simulation_error._window_blocks``, forward
mode, ``n_p + n_s`` directions per window) and the cost (the rollouts alone),
compiled with the process's settings (the exdyn commands': XLA:CPU's older
kernel emitters) and with the batch engine's ``BATCH_COMPILER_OPTIONS``
(the fusion emitters, what the fit compiles with), interleaved in one process.

    python benchmarks/bench_block_normal.py [--window 0.1] [--repeats 3] [--emitters]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="benchmarks/.cache/identify60", help="folder of the generated logs (made once)")
    ap.add_argument("--window", type=float, default=0.1, help="window length, s")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--emitters", action="store_true",
                    help="also time the window Jacobians and the cost with the process's and the batch engine's compiler options")
    args = ap.parse_args()
    from exdyn_jax.xla_options import use_fast_compile

    use_fast_compile()
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from bench_identify import make_data
    from exdyn_jax.config_io import load_soil
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.soil import SoilContact
    from exdyn_jax.soil_classes import soil_preset
    from identification import block_normal as BN
    from identification import simulation_error as S
    from identification.data import load_logs
    from identification.options import Shooting

    paths = make_data(Path(args.cache))
    soil_cfg = load_soil(paths[1].parent / "true_soil.toml")
    contact = SoilContact(**{**soil_cfg.contact, "ground_height": 0.0})
    machine, soil = koivo1996(), soil_preset("dry_sand", "alekseeva")
    logs = load_logs(paths, machine=machine, contact=contact)
    problem = S.simulation_problem(machine, logs, soil=soil, contact=contact, shooting=Shooting(window_s=args.window, substeps=5))
    w, n_s, n_p, r = problem.n_windows, problem.n_state, problem.n_parameters, problem.n_samples * 3
    print(f"device {jax.devices()[0].platform} ({platform.processor() or platform.machine()}), float64; "
          f"{w} windows of {args.window:g} s, {problem.n_unknowns} unknowns ({n_p} shared, {n_s} per window)")
    rng = np.random.default_rng(0)
    x = S.initial_unknowns(problem)
    blocks = (jnp.asarray(rng.normal(size=(w, r))), jnp.asarray(rng.normal(size=(w, n_s))),
              jnp.asarray(rng.normal(size=(w, r + n_s, n_p + n_s))))
    lam = 1e-3

    def block_step(problem, x, blocks):
        normal, _ = S._assemble_blocks(problem, x, blocks)
        dp, ds = BN.diagonal(normal)
        step_p, step_s = BN.solve(normal, lam * dp, lam * ds)
        return jnp.concatenate([step_p, step_s.reshape(-1)])

    def dense_step(problem, x, blocks):
        H, g, _ = S._assemble(problem, x, blocks)
        chol = jnp.linalg.cholesky(H + lam * jnp.diag(jnp.diag(H)))
        return -jax.scipy.linalg.cho_solve((chol, True), g)

    steps = {}
    for name, fn in (("block", block_step), ("dense", dense_step)):
        t0 = time.perf_counter()
        compiled = jax.jit(fn).lower(problem, x, blocks).compile()
        compile_s = time.perf_counter() - t0
        steps[name] = np.asarray(compiled(problem, x, blocks))
        runs = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(problem, x, blocks))
            runs.append(time.perf_counter() - t0)
        print(f"{name:5s}  compile {compile_s:6.2f} s  run {statistics.median(runs) * 1e3:9.1f} ms")
    diff = np.linalg.norm(steps["block"] - steps["dense"]) / np.linalg.norm(steps["dense"])
    print(f"relative difference of the steps: {diff:.1e}")
    if args.emitters:
        time_emitters(problem, x, args.repeats)


def time_emitters(problem, x, repeats: int) -> None:
    """The window Jacobians and the cost at ``x``, compiled with the process's
    settings and with the batch engine's compiler options, timed interleaved."""
    import jax
    import numpy as np

    from exdyn_jax.xla_options import BATCH_COMPILER_OPTIONS
    from identification import simulation_error as S

    n_p = problem.n_parameters
    states = x[n_p:].reshape(problem.n_windows, problem.n_state)
    programs = {"jacobians": (S._window_blocks, (problem, x[:n_p], states)), "cost": (S._cost, (problem, x))}
    settings = {"process settings": None, "BATCH_COMPILER_OPTIONS": BATCH_COMPILER_OPTIONS}
    compiled, outputs = {}, {}
    for prog, (fn, args) in programs.items():
        for label, options in settings.items():
            t0 = time.perf_counter()
            compiled[prog, label] = jax.jit(fn, compiler_options=options).lower(*args).compile()
            print(f"{prog:9s}  {label:22s}  compile {time.perf_counter() - t0:6.2f} s", flush=True)
            outputs[prog, label] = jax.tree_util.tree_leaves(compiled[prog, label](*args))
    runs = {key: [] for key in compiled}
    for _ in range(repeats):
        for key, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*programs[key[0]][1]))
            runs[key].append(time.perf_counter() - t0)
    for (prog, label), ts in runs.items():
        print(f"{prog:9s}  {label:22s}  run {statistics.median(ts) * 1e3:9.1f} ms  (runs: {', '.join(f'{t * 1e3:.0f}' for t in ts)})")
    # per window: rounding differences grow without bound in the few windows whose
    # rollouts run away from these start values (the prior machine, stall windows included)
    w = problem.n_windows
    for prog in programs:
        a, b = (outputs[prog, label] for label in settings)
        if prog == "cost":
            print(f"cost: relative difference between the two builds {abs(float(a[0]) / float(b[0]) - 1.0):.1e}")
            continue
        per_window = np.max([np.max(np.abs(np.asarray(u) - np.asarray(v)).reshape(w, -1), axis=1)
                             / np.maximum(np.max(np.abs(np.asarray(v)).reshape(w, -1), axis=1), 1e-300) for u, v in zip(a, b)], axis=0)
        print(f"{prog}: difference between the two builds per window, relative to its largest entry: median "
              f"{np.median(per_window):.1e}, {np.sum(per_window > 1e-8)} of {w} windows above 1e-8, largest {per_window.max():.1e}")


if __name__ == "__main__":
    main()
