"""Accuracy and wall time of the identification estimators on 60 s of noisy logs, in one run.

The data set: a machine perturbed from koivo1996 (every inertial and friction
constant scaled by its own factor in 0.8-1.25) follows a designed exciting
trajectory in free air for 10 s, then digs ten times in sandy loam at cut depths
0.30-0.50 m (5 s each): 60 s of logs at 200 Hz with 0.1 mrad encoder noise and
0.5 % pressure noise, made with ``exdyn dig --record`` (controller at 1 kHz)
and cached in ``--cache``. The prior is koivo1996 and the dry-sand class.

Estimators, each through :func:`identification.identify.identify` on all logs:

* (a) ``ls``: linear least squares on the base parameters (two-step weighted),
  in the integral form (the default) and in the acceleration form;
* (b) ``equation``: the physically consistent equation-error fit (optax
  L-BFGS), in both forms;
* (c) ``simulation``: the multiple-shooting simulation-error fit;
* the baseline: ``scipy.optimize.least_squares`` (trust-region reflective)
  with finite-difference Jacobians (``jac="2-point"``) from the same start
  (the approach of ``mujoco.sysid``) on the same residuals: (b)'s in the
  integral form (the weighted equations ``w (y - Y theta(z))``, uncompressed),
  (b)'s in the acceleration form (inverse dynamics per sample) and (c)'s.

Prints, per method, the wall time (compilation included; the first call of
each estimator compiles) and the relative error of every base parameter
against the truth, with how many lie inside their reported 3-sigma interval.

    python benchmarks/bench_identify.py [--cache benchmarks/.cache/identify60] [--skip-simulation] [--skip-scipy-simulation]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np


def make_data(cache: Path) -> list[Path]:
    from exdyn_jax.machine import koivo1996
    from identification.examples import (
        example_soil,
        excitation_waypoints,
        perturbed_machine,
        record_digs,
    )

    depths = np.linspace(0.30, 0.50, 10)
    names = ["excitation"] + [f"dig{i:02d}_h{round(100 * h)}" for i, h in enumerate(depths)]
    paths = [cache / n / "record.csv" for n in names]
    if all(p.is_file() for p in paths):
        return paths
    cache.mkdir(parents=True, exist_ok=True)
    truth = perturbed_machine(koivo1996(), seed=1)
    path = excitation_waypoints(cache / "excitation_path.csv", koivo1996(), duration=10.0)
    soils = [None] + [example_soil(depth=float(h)) for h in depths]
    return record_digs(cache, truth, soils, names=names, seed=100, waypoints=[path] + [None] * len(depths))


def ident_segments(ident) -> np.ndarray:
    """The segment ids the pipeline gave the integral form (its samples between
    left-out ones, per log)."""
    from identification.identify import _segments

    keep = np.concatenate(ident.masks)
    log_index = np.concatenate([np.full(len(m), i) for i, m in enumerate(ident.masks)])
    return _segments(keep, log_index)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="benchmarks/.cache/identify60", help="folder of the generated logs (made once)")
    ap.add_argument("--skip-simulation", action="store_true", help="skip (c) and its baseline (about 15 minutes here)")
    ap.add_argument("--skip-scipy-simulation", action="store_true", help="skip the finite-difference baseline on the simulation residual")
    ap.add_argument("--scipy-max-nfev", type=int, default=200, help="iteration cap of the finite-difference baselines")
    ap.add_argument("--xla-defaults", action="store_true", help="keep XLA's default compiler settings (by default the ones exdyn uses, exdyn_jax.xla_options)")
    args = ap.parse_args()
    if not args.xla_defaults:  # before the first computation: XLA reads its flags when the backend starts
        from exdyn_jax.xla_options import use_fast_compile

        use_fast_compile()
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from scipy.optimize import least_squares

    from exdyn_jax.config_io import load_soil
    from exdyn_jax.machine import koivo1996, load_machine
    from exdyn_jax.soil import SoilContact
    from exdyn_jax.soil_classes import soil_preset
    from identification import equation_error as ee
    from identification.data import load_logs
    from identification.identify import identify
    from identification.regressor import parameter_vector

    cache = Path(args.cache)
    t0 = time.perf_counter()
    paths = make_data(cache)
    print(f"data: {len(paths)} logs in {cache} ({time.perf_counter() - t0:.1f} s to make or find)")
    truth = load_machine(paths[1].parent / "true_machine.toml")
    true_soil_cfg = load_soil(paths[1].parent / "true_soil.toml")
    contact = SoilContact(**{**true_soil_cfg.contact, "ground_height": 0.0})
    prior_machine, prior_soil = koivo1996(), soil_preset("dry_sand", "alekseeva")
    logs = load_logs(paths, machine=prior_machine, contact=contact)
    seconds = sum(log.duration for log in logs)
    print(f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}")
    print(f"device {jax.devices()[0].platform} ({platform.processor() or platform.machine()}), float64, "
          f"{len(logs)} logs, {seconds:.1f} s of data, {sum(len(log) for log in logs)} samples at {logs[0].sample_rate:g} Hz")
    theta_true = parameter_vector(truth, true_soil_cfg.soil)

    rows = []

    def report(name, base, est, se, wall, extra=""):
        truth_b = base.project(theta_true)
        rel = np.abs(est - truth_b) / np.abs(truth_b)
        inside = np.abs(est - truth_b) <= 3 * se if se is not None else np.zeros(rel.shape, bool)
        rows.append((name, wall, rel, inside, extra))

    idents = {}
    runs = [("(a) ls", "ls", "integral"), ("(b) equation", "equation", "integral"),
            ("(a) ls, acceleration form", "ls", "acceleration"), ("(b) equation, acceleration", "equation", "acceleration")]
    if not args.skip_simulation:
        runs.append(("(c) simulation", "simulation", "integral"))
    for label, method, form in runs:
        t0 = time.perf_counter()
        ident = identify(logs, prior_machine, prior_soil, method=method, holdout=0, form=form)
        wall = time.perf_counter() - t0
        idents[label] = ident
        report(label, idents["(a) ls"].ls.base, ident.base_estimate, ident.base_std_error, wall,
               f"fit {ident.timing.get('fit_s', ident.timing.get('ls_s')):.1f} s")
    base = idents["(a) ls"].ls.base
    B = base.matrix()

    # the finite-difference baseline on (b)'s integral-form residual: the same
    # weighted equations, uncompressed, same start
    ident = idents["(b) equation"]
    ls_i = ident.ls
    d = ident.data
    from identification.momentum import integral_rows

    equations = integral_rows(prior_machine, d.t, d.q, d.qd, d.ram_force, soil=d.soil, contact=d.contact, cut_length=d.cut_length,
                              interval=ident.options["interval_samples"], segments=ident_segments(ident), hold="linear")
    Yr, yr = equations.Y.reshape(-1, equations.Y.shape[-1]), equations.target.reshape(-1)
    wr = ident.weights[equations.start].reshape(-1)
    assert Yr.shape[0] == 3 * ls_i.rows.shape[0]
    k_p = jnp.full(1, float(prior_soil.k_p))
    z_start = np.asarray(ee.to_unconstrained(jnp.asarray(ee.physical_values(prior_machine, prior_soil))))
    free = list(ident.result.fitted)

    @jax.jit
    def rows_residual(zf):
        z = jnp.asarray(z_start).at[jnp.asarray(free)].set(zf)
        return jnp.asarray(wr) * (jnp.asarray(yr) - jnp.asarray(Yr) @ ee.theta_of_unconstrained(prior_machine, z, k_p))

    rows_residual(jnp.asarray(z_start[free])).block_until_ready()
    t0 = time.perf_counter()
    sol = least_squares(lambda z: np.asarray(rows_residual(jnp.asarray(z))), z_start[free], jac="2-point", method="trf",
                        max_nfev=args.scipy_max_nfev, x_scale="jac")
    wall = time.perf_counter() - t0
    z = z_start.copy()
    z[free] = sol.x
    theta = np.asarray(ee.theta_of_unconstrained(prior_machine, jnp.asarray(z), k_p))
    report("scipy FD on (b)'s residual", base, B @ theta, None, wall, f"{sol.nfev} evaluations, {Yr.shape[0]} equations")

    # the finite-difference baseline on the acceleration-form (b)'s residual: same data, weights, start
    ident = idents["(b) equation, acceleration"]
    d = ident.data
    problem = ee.equation_problem(prior_machine, d.t, d.q, d.qd, d.qdd, d.ram_force, soil=d.soil, contact=d.contact,
                                  cut_length=d.cut_length, weights=ident.weights)
    residual = jax.jit(lambda z: ee.stacked_residual(problem, z))
    z0 = np.asarray(problem.z0)[list(problem.free)]
    residual(jnp.asarray(z0)).block_until_ready()
    t0 = time.perf_counter()
    sol = least_squares(lambda z: np.asarray(residual(jnp.asarray(z))), z0, jac="2-point", method="trf", max_nfev=args.scipy_max_nfev,
                        x_scale="jac")
    wall = time.perf_counter() - t0
    z = np.asarray(problem.z0).copy()
    z[list(problem.free)] = sol.x
    p = np.asarray(ee.to_physical(z))
    theta = parameter_vector(ee.machine_with_physical(prior_machine, p), ee.soil_with_physical(prior_soil, p))
    report("scipy FD on (b) accel. residual", base, B @ theta, None, wall, f"{sol.nfev} evaluations, {sol.status=}")

    if not (args.skip_simulation or args.skip_scipy_simulation):
        from identification import simulation_error as se

        res_c = idents["(c) simulation"].result
        prob = res_c.problem
        fun = jax.jit(lambda x: se.stacked_residual(prob, x))
        x0 = np.asarray(se.initial_unknowns(prob))
        fun(jnp.asarray(x0)).block_until_ready()
        t0 = time.perf_counter()
        sol = least_squares(lambda x: np.asarray(fun(jnp.asarray(x))), x0, jac="2-point", method="trf", max_nfev=args.scipy_max_nfev,
                            x_scale="jac")
        wall = time.perf_counter() - t0
        z_free, _, _ = (np.asarray(a) for a in se.split_unknowns(prob, jnp.asarray(sol.x)))
        z = np.asarray(prob.z0).copy()
        z[list(prob.free)] = z_free
        p = np.asarray(ee.to_physical(z))
        theta = parameter_vector(ee.machine_with_physical(prior_machine, p), ee.soil_with_physical(prior_soil, p))
        report("scipy FD on (c)'s residual", base, B @ theta, None, wall, f"{sol.nfev} evaluations, {x0.size} unknowns")

    names = base.names
    print()
    head = f"{'method':<28} {'wall s':>8} {'median rel':>11} {'max rel':>9} {'in 3 sigma':>10}  notes"
    print(head)
    print("-" * len(head))
    for name, wall, rel, inside, extra in rows:
        sigma = f"{int(inside.sum())}/{inside.size}" if inside.any() else "-"
        print(f"{name:<28} {wall:>8.1f} {np.median(rel):>11.2e} {np.max(rel):>9.2e} {sigma:>10}  {extra}")
    print()
    print("relative error per base parameter:")
    print(f"{'base parameter':<44} " + " ".join(f"{r[0][:12]:>12}" for r in rows))
    for i, n in enumerate(names):
        print(f"{n[:44]:<44} " + " ".join(f"{r[2][i]:>12.2e}" for r in rows))


if __name__ == "__main__":
    main()
