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
* (c) ``simulation``: the multiple-shooting simulation-error fit, with the
  logged forces taken as exact, and with their 0.5 % noise modelled
  (``force_noise=0.005``);
* the baseline: ``scipy.optimize.least_squares`` (trust-region reflective)
  with finite-difference Jacobians (``jac="2-point"``) from the same start
  (the approach of ``mujoco.sysid``) on the same residuals: (b)'s in the
  integral form (the weighted equations ``w (y - Y theta(z))``, uncompressed),
  (b)'s in the acceleration form (inverse dynamics per sample) and (c)'s (the
  plain one's, or with ``--skip-plain-simulation`` the force-noise one's;
  with the Jacobian's sparsity, ``simulation_error.jacobian_sparsity``, so
  that one finite-difference Jacobian costs tens of evaluations, not one per
  unknown, and ``max_nfev`` from ``--scipy-max-nfev``).

Prints, per method, the wall time of a first call (after ``jax.clear_caches()``,
so compilation included) and of a second one (compiled; for (c) only with
``--warm-simulation``), and
the relative error of every base parameter against the truth, with how many
lie inside their reported 3-sigma interval; then the solvers of (b) and
scipy's on the same compiled residuals, compilation apart (for (c): the fit's
stages, :func:`identification.simulation_error.solve_stages`, on the fitted
problem from its start, against scipy on its residual from the same start).

    python benchmarks/bench_identify.py [--cache benchmarks/.cache/identify60] [--skip-simulation] [--skip-scipy-simulation]
                                        [--skip-plain-simulation] [--warm-simulation]

``--skip-plain-simulation`` leaves out (c) with the forces taken as exact
(10 minutes here on these force-noisy logs), keeping (c) with their noise modelled.
"""

from __future__ import annotations

import argparse
import functools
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
    from identification.identify import interval_segments

    keep = np.concatenate(ident.masks)
    log_index = np.concatenate([np.full(len(m), i) for i, m in enumerate(ident.masks)])
    return interval_segments(keep, log_index)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default="benchmarks/.cache/identify60", help="folder of the generated logs (made once)")
    ap.add_argument("--skip-simulation", action="store_true", help="skip (c) and its baseline (about 15 minutes here)")
    ap.add_argument("--skip-scipy-simulation", action="store_true", help="skip the finite-difference baseline on the simulation residual")
    ap.add_argument("--skip-plain-simulation", action="store_true",
                    help="skip (c) with the forces taken as exact (keeps (c) with their noise modelled; the baseline then runs on its residual)")
    ap.add_argument("--warm-simulation", action="store_true",
                    help="call (c) a second time too, its programs compiled (as a repeat run with the compilation cache filled)")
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
    from identification.options import Equations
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

    rows = []  # end to end: (name, cold s, warm s or None, rel, inside, notes)
    solvers = []  # solver against solver on one compiled residual: (name, compile s, run s, evaluations, rel)

    def rel_error(base, est):
        truth_b = base.project(theta_true)
        return np.abs(est - truth_b) / np.abs(truth_b)

    def report(name, base, est, se, cold, warm, extra=""):
        truth_b = base.project(theta_true)
        inside = np.abs(est - truth_b) <= 3 * se if se is not None else np.zeros(truth_b.shape, bool)
        rows.append((name, cold, warm, rel_error(base, est), inside, extra))

    def median_time(fn, repeats=5):
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t0)
        return float(np.median(times)), out

    idents = {}
    runs = [("(a) ls", "ls", "integral", "lm", None), ("(b) equation", "equation", "integral", "lm", None),
            ("(b) equation, L-BFGS", "equation", "integral", "lbfgs", None),
            ("(a) ls, acceleration form", "ls", "acceleration", "lm", None),
            ("(b) equation, acceleration", "equation", "acceleration", "lm", None),
            ("(b) equation, accel., L-BFGS", "equation", "acceleration", "lbfgs", None)]
    if not args.skip_simulation:
        # the data set's pressure noise is 0.5 %: (c) with the forces taken as exact, and with that noise modelled
        runs += [] if args.skip_plain_simulation else [("(c) simulation", "simulation", "integral", "lm", None)]
        runs += [("(c) simulation, force noise", "simulation", "integral", "lm", 0.005)]
    for label, method, form, optimizer, force_noise in runs:
        walls, fits = [], []
        jax.clear_caches()  # cold: every program this method needs is compiled in its first call
        for _ in range(1 if method == "simulation" and not args.warm_simulation else 2):  # the first call compiles; the second runs compiled
            t0 = time.perf_counter()
            ident = identify(logs, prior_machine, prior_soil, method=method, holdout=0, equations=Equations(form=form),
                             optimizer=optimizer, force_noise=force_noise)
            walls.append(time.perf_counter() - t0)
            fits.append(ident.timing.get("fit_s", ident.timing.get("ls_s")))
        idents[label] = ident
        res = ident.result
        steps = "" if method == "ls" else f", {res.iterations} steps, converged {ident.options.get('converged')}"
        fit_note = "/".join(f"{f:.3g}" for f in fits)
        report(label, idents["(a) ls"].ls.base, ident.base_estimate, ident.base_std_error, walls[0], walls[1] if len(walls) > 1 else None,
               f"fit {fit_note} s{steps}")
    base = idents["(a) ls"].ls.base
    B = base.matrix()
    k_p = jnp.full(1, float(prior_soil.k_p))
    z_start = np.asarray(ee.to_unconstrained(jnp.asarray(ee.physical_values(prior_machine, prior_soil))))

    def scipy_fd(residual, z0):
        """scipy's trust-region reflective with 2-point differences on the
        compiled ``residual``: compile time, warm run time, residual
        evaluations (trial points plus difference columns) and the solution."""
        jax.clear_caches()
        t0 = time.perf_counter()
        residual(jnp.asarray(z0)).block_until_ready()
        compile_s = time.perf_counter() - t0
        run = lambda: least_squares(lambda z: np.asarray(residual(jnp.asarray(z))), z0, jac="2-point", method="trf",  # noqa: E731
                                    max_nfev=args.scipy_max_nfev, x_scale="jac")
        run_s, sol = median_time(run, repeats=3)
        return compile_s, run_s, sol.nfev + sol.njev * z0.size, sol

    def ours_lm(problem, residual, z0):
        """The project's Levenberg-Marquardt as the equation-error fit runs it."""
        jax.clear_caches()
        t0 = time.perf_counter()
        compiled = ee.solve_levenberg_marquardt.lower(problem, jnp.asarray(z0), residual=residual, steps=200, tol=1e-8).compile()
        compile_s = time.perf_counter() - t0
        run_s, (z, taken, ok) = median_time(lambda: jax.block_until_ready(compiled(problem, jnp.asarray(z0))))
        return compile_s, run_s, int(taken), bool(ok), np.asarray(z)

    # (b)'s integral form: the weighted equations the pipeline fits, compressed
    # (what the fit solves) and uncompressed (w (y - Y theta(z)), 1512 rows)
    ident = idents["(b) equation"]
    ls_i, d = ident.ls, ident.data
    from identification.momentum import integral_rows

    equations = integral_rows(prior_machine, d.t, d.q, d.qd, d.ram_force, soil=d.soil, contact=d.contact, cut_length=d.cut_length,
                              interval=ident.options["interval_samples"], segments=ident_segments(ident), hold="linear")
    Yr, yr = equations.Y.reshape(-1, equations.Y.shape[-1]), equations.target.reshape(-1)
    wr = ident.weights[equations.start].reshape(-1)
    assert Yr.shape[0] == 3 * ls_i.rows.shape[0]
    kept = np.repeat(ls_i.kept, 3)
    Yr, yr, wr = Yr[kept], yr[kept], wr[kept]
    free = list(ident.result.fitted)
    problem_r = ee.rows_problem(prior_machine, Yr, yr, soil=prior_soil, weights=wr)
    z0 = z_start[free]

    def theta_of(zf):
        z = z_start.copy()
        z[free] = zf
        return np.asarray(ee.theta_of_unconstrained(prior_machine, jnp.asarray(z), k_p))

    c_s, r_s, taken, ok, zf = ours_lm(problem_r, ee.rows_residual, z0)
    solvers.append(("ours: LM, exact Jacobian", "integral, compressed (22 rows)", c_s, r_s, f"{taken} steps, converged {ok}",
                    rel_error(base, B @ theta_of(zf))))
    compressed = jax.jit(lambda z: ee.rows_residual(problem_r, z))
    c_s, r_s, n_eval, sol = scipy_fd(compressed, z0)
    solvers.append(("scipy TRF, 2-point FD", "integral, compressed (22 rows)", c_s, r_s, f"{n_eval} residual evaluations",
                    rel_error(base, B @ theta_of(sol.x))))
    uncompressed = jax.jit(lambda zf: jnp.asarray(wr) * (jnp.asarray(yr) - jnp.asarray(Yr) @ ee.theta_of_unconstrained(
        prior_machine, jnp.asarray(z_start).at[jnp.asarray(free)].set(zf), k_p)))
    c_s, r_s, n_eval, sol = scipy_fd(uncompressed, z0)
    solvers.append(("scipy TRF, 2-point FD", f"integral, uncompressed ({Yr.shape[0]} rows)", c_s, r_s, f"{n_eval} residual evaluations",
                    rel_error(base, B @ theta_of(sol.x))))

    # (b)'s acceleration form: what the pipeline fits (the stacked regressor,
    # compressed), and the per-sample residual (inverse dynamics per sample)
    ident = idents["(b) equation, acceleration"]
    d = ident.data
    from identification.least_squares import joint_torques
    from identification.regressor import stacked_regressor

    Ya = stacked_regressor(prior_machine, d.q, d.qd, d.qdd, soil=d.soil, contact=d.contact, cut_length=d.cut_length)
    ya = joint_torques(prior_machine, d.q, d.ram_force).reshape(-1)
    wa = np.broadcast_to(ident.weights, d.q.shape).reshape(-1)
    problem_a = ee.rows_problem(prior_machine, Ya, ya, soil=prior_soil, weights=wa)
    problem = ee.equation_problem(prior_machine, d.t, d.q, d.qd, d.qdd, d.ram_force, soil=d.soil, contact=d.contact,
                                  cut_length=d.cut_length, weights=ident.weights)
    assert list(problem.free) == list(problem_a.free) == free
    np.testing.assert_allclose(np.asarray(problem.z0), z_start)  # one start for every solver
    z0 = z_start[free]
    n_rows = 3 * d.t.shape[0]
    for label, prob, res in ((f"acceleration, compressed ({problem_a.R.shape[0]} rows)", problem_a, ee.rows_residual),
                             (f"acceleration, per sample ({n_rows} rows)", problem, ee.stacked_residual)):
        c_s, r_s, taken, ok, zf = ours_lm(prob, res, z0)
        solvers.append(("ours: LM, exact Jacobian", label, c_s, r_s, f"{taken} steps, converged {ok}",
                        rel_error(base, B @ theta_of(zf))))
        fun = jax.jit(functools.partial(res, prob))
        c_s, r_s, n_eval, sol = scipy_fd(fun, z0)
        solvers.append(("scipy TRF, 2-point FD", label, c_s, r_s, f"{n_eval} residual evaluations, status {sol.status}",
                        rel_error(base, B @ theta_of(sol.x))))

    sim_label = next((lb for lb in ("(c) simulation", "(c) simulation, force noise") if lb in idents), None)
    if sim_label is not None and not args.skip_scipy_simulation:
        from identification import simulation_error as se

        res_c = idents[sim_label].result
        prob = res_c.problem
        # ours on the same problem from the same start: the fit's stages alone
        # (no least squares, weights or statistics), its loop compiled
        t0 = time.perf_counter()
        se._compile_loop(prob)
        c_s = time.perf_counter() - t0
        r_s, (x_ours, evals, jacobians, _, _) = median_time(lambda: se.solve_stages(prob), repeats=3)

        def theta_of_unknowns(x):  # the parameter vector of the fitted constants in x
            z_free, _, _ = (np.asarray(a) for a in se.split_unknowns(prob, jnp.asarray(x)))
            z = np.asarray(prob.z0).copy()
            z[list(prob.free)] = z_free
            p = np.asarray(ee.to_physical(z))
            return parameter_vector(ee.machine_with_physical(prior_machine, p), ee.soil_with_physical(prior_soil, p))

        theta = theta_of_unknowns(x_ours)
        sim_resid = f"{sim_label[:3]}'s windows ({prob.n_windows}), same start"
        solvers.append(("ours: block LM, forward-mode Jacobian", sim_resid, c_s, r_s,
                        f"{evals} evaluations, {jacobians} Jacobians", rel_error(base, B @ theta)))
        fun = jax.jit(lambda x: se.stacked_residual(prob, x))
        x0 = np.asarray(se.initial_unknowns(prob))  # the start (the least-squares machine) our fit took
        t0 = time.perf_counter()
        fun(jnp.asarray(x0)).block_until_ready()
        c_fd = time.perf_counter() - t0
        # the Jacobian's structure: the differences perturb many window states at once
        # (dense, one Jacobian would be one evaluation per unknown, thousands)
        sparsity = se.jacobian_sparsity(prob)
        t0 = time.perf_counter()
        sol = least_squares(lambda x: np.asarray(fun(jnp.asarray(x))), x0, jac="2-point", method="trf", max_nfev=args.scipy_max_nfev,
                            x_scale="jac", jac_sparsity=sparsity, tr_solver="lsmr")
        wall = time.perf_counter() - t0
        theta = theta_of_unknowns(sol.x)
        report(f"scipy FD on {sim_label[:3]}'s residual", base, B @ theta, None, wall, None,
               f"{sol.nfev} evaluations, {x0.size} unknowns, status {sol.status}, cost {sol.cost:.6g} (ours {res_c.cost:.6g})")
        solvers.append(("scipy TRF, 2-point FD (sparse)", sim_resid, c_fd, wall,
                        f"one run: {sol.nfev} evaluations + {sol.njev} difference Jacobians, cost {sol.cost:.6g} "
                        f"(ours {res_c.cost:.6g})", rel_error(base, B @ theta)))

    names = base.names
    print()
    print("end to end, through identification.identify.identify (cold: the first call, compilation included; warm: the second)")
    head = f"{'method':<30} {'cold s':>7} {'warm s':>7} {'median rel':>11} {'max rel':>9} {'in 3 sigma':>10}  notes"
    print(head)
    print("-" * len(head))
    for name, cold, warm, rel, inside, extra in rows:
        sigma = f"{int(inside.sum())}/{inside.size}" if inside.any() else "-"
        warm_s = f"{warm:>7.2f}" if warm is not None else f"{'-':>7}"
        print(f"{name:<30} {cold:>7.2f} {warm_s} {np.median(rel):>11.2e} {np.max(rel):>9.2e} {sigma:>10}  {extra}")
    print()
    print("solver against solver on the same compiled residual, same start (run: median of warm runs, compilation apart)")
    head = f"{'solver':<40} {'residual':<34} {'compile s':>9} {'run s':>8} {'median rel':>11} {'max rel':>9}  work"
    print(head)
    print("-" * len(head))
    for name, resid, c_s, r_s, work, rel in solvers:
        print(f"{name:<40} {resid:<34} {c_s:>9.2f} {r_s:>8.4f} {np.median(rel):>11.2e} {np.max(rel):>9.2e}  {work}")
    by = {(n.startswith("ours"), r): r_s for n, r, _, r_s, _, _ in solvers}
    for resid in dict.fromkeys(r for _, r, *_ in solvers):
        if (True, resid) in by and (False, resid) in by:
            print(f"  {resid}: scipy / ours = {by[False, resid] / by[True, resid]:.1f}")
    print()
    print("relative error per base parameter:")
    print(f"{'base parameter':<44} " + " ".join(f"{r[0][:12]:>12}" for r in rows))
    for i, n in enumerate(names):
        print(f"{n[:44]:<44} " + " ".join(f"{r[3][i]:>12.2e}" for r in rows))


if __name__ == "__main__":
    main()
