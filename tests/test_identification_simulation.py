"""The simulation-error fit by multiple shooting (identification/simulation_error.py).

Synthetic digs: the default dig plan in a dry sand (``soil_preset("dry_sand")``
with ``mu N = 800 N``), run closed loop at 200 Hz (second-order gains, RK4 at the
controller's 5 ms) by a machine whose 18 inertial and friction constants are
each scaled by its own factor in 0.8-1.25 (``perturbed`` of
tests/test_identification_ls.py). The soil's velocity regularisation is 0.2 m/s
(the default 0.01 m/s makes the soil force too stiff for RK4 at 5 ms: the
rollout chatters where the edge stops in the soil). The logs are written at
the simulator's own rate, so ``rollout`` with the logged forces reproduces
the states exactly. Every fit starts from the nominal ``koivo1996`` and a
dense sand (``k_s`` 40 % high, ``eps`` 15 % high, ``mu N`` 4 times low).

The fits share one compiled solver (same windows, same unknowns) where they can:
compile time dominates on a loaded 2-core machine.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from exdyn_jax import scenario as sc
from exdyn_jax.records import record_from_simulation
from exdyn_jax.simulation import rollout, simulate
from exdyn_jax.soil import FEESoil
from exdyn_jax.soil_classes import soil_preset
from identification import background_compile
from identification import regressor as R
from identification import simulation_error as S
from identification.data import log_from_record, split_windows
from identification.options import Prior, Shooting, Solver

RATE = 200.0
WINDOW = 0.1


@pytest.fixture(scope="module")
def true_soil():
    return dataclasses.replace(soil_preset("dry_sand"), mu=np.float64(0.4), N=np.float64(2000.0))


@pytest.fixture(scope="module")
def start_soil():
    return dataclasses.replace(soil_preset("dense_sand"), mu=np.float64(0.1), N=np.float64(2000.0))


@pytest.fixture(scope="module")
def scen(true_machine, true_soil):
    s = sc.paper_scenario("second-order")
    contact = dataclasses.replace(s.contact, velocity_scale=np.float64(0.2))
    return dataclasses.replace(s, machine=true_machine, soil=true_soil, contact=contact, rate=RATE)


@pytest.fixture(scope="module")
def sim(scen):
    ref = sc.plan_reference(scen)
    res = simulate(scen.machine, scen.soil, scen.contact, scen.controller, ref)
    assert not bool(res.summary.diverged)
    return res


def make_log(scen, sim, nominal, *, noise_q=0.0, noise_force=0.0, seed=0, offset=None, gain=None):
    """A log at the simulator's rate; ``offset`` (3,) rad is added to the logged
    angles, the logged forces are the applied ones over ``gain`` (3,)."""
    rec = record_from_simulation(
        scen.machine, sim, sample_rate=RATE, noise_q_std=noise_q, pressure_noise_rel=noise_force, seed=seed,
        use_pressures=False, ground_height=float(scen.contact.ground_height),
    )
    if offset is not None:
        rec = dataclasses.replace(rec, q=rec.q + np.asarray(offset))
    if gain is not None:
        rec = dataclasses.replace(rec, ram_force=rec.ram_force / np.asarray(gain))
    return log_from_record(rec, machine=nominal, contact=scen.contact)


@pytest.fixture(scope="module")
def exact_log(scen, sim, nominal):
    return make_log(scen, sim, nominal)


@pytest.fixture(scope="module")
def base(nominal, true_soil, scen):
    return R.structural_base_parameters(nominal, soil=true_soil, contact=scen.contact)


@pytest.fixture(scope="module")
def exact_fit_and_progress(nominal, exact_log, start_soil, scen):
    events = []
    out = S.fit_simulation_error(nominal, exact_log, soil=start_soil, contact=scen.contact, shooting=Shooting(window_s=WINDOW),
                                 progress=events.append)
    return out, events


@pytest.fixture(scope="module")
def exact_fit(exact_fit_and_progress):
    return exact_fit_and_progress[0]


@pytest.mark.slow
def test_rollout_reproduces_the_closed_loop(scen, sim):
    """The premise: the logged (applied) forces replayed open loop give the
    closed loop's states (same RK4, same step) to rounding: the closed loop
    solves its inertia matrix by the adjugate, the rollout, which
    identification vmaps, by the Cholesky factorisation."""
    traj = rollout(scen.machine, sim.q[0], sim.qd[0], sim.ram_force[:-1], 1.0 / RATE, scen.soil, scen.contact, 0.0)
    np.testing.assert_allclose(np.asarray(traj.q), np.asarray(sim.q), rtol=0, atol=1e-11)
    np.testing.assert_allclose(np.asarray(traj.qd), np.asarray(sim.qd), rtol=0, atol=1e-10)


@pytest.mark.slow
def test_noise_free_dig_recovers_base_parameters_and_soil(exact_fit, base, true_machine, true_soil, exact_log):
    out = exact_fit
    assert out.converged and out.solver == "block"
    assert np.all(out.residual_rms < 1e-9), out.residual_rms
    assert out.max_defect["q"] < 1e-9 and out.max_defect["qd"] < 1e-8 and out.max_defect["cut"] < 1e-9
    truth = base.project(R.parameter_vector(true_machine, true_soil))
    beta = base.project(out.theta())
    np.testing.assert_allclose(beta, truth, rtol=1e-6)
    # the soil: what one slice b h determines
    soil_rows = [i for i, n in enumerate(base.names) if n.startswith("k_p")]
    assert len(soil_rows) == 2
    np.testing.assert_allclose(beta[soil_rows], truth[soil_rows], rtol=1e-4)
    assert np.all(out.estimate[S.IS_LOG] > 0)
    # the window states are the simulator's
    w = split_windows(exact_log, WINDOW)
    np.testing.assert_allclose(out.q0, exact_log.q_measured[w.start], atol=1e-9)
    summary = out.as_dict()
    assert len(summary["parameters"]) == 21 and summary["windows"]["count"] == out.q0.shape[0] == 50
    assert summary["iterations"] == out.iterations > 0


@pytest.mark.slow
def test_progress_is_reported_per_stage_and_changes_nothing(exact_fit_and_progress):
    """Each stage reports its steps as it goes; running in blocks of steps gives
    the iterates of one uninterrupted loop."""
    out, events = exact_fit_and_progress
    stages = [e.stage for e in events]
    assert [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s] == list(S.STAGES)
    last = {}
    for stage in S.STAGES:
        mine = [e for e in events if e.stage == stage]
        steps = [e.step for e in mine]
        assert steps == sorted(set(steps)) and mine[-1].done and not any(e.done for e in mine[:-1])
        costs = [e.cost for e in mine if np.isfinite(e.cost)]
        assert costs and all(b <= a for a, b in zip(costs, costs[1:]))  # Levenberg-Marquardt keeps only descents
        last[stage] = mine[-1]
    assert sum(e.step for e in last.values()) == out.iterations
    np.testing.assert_allclose(last[S.STAGES[2]].cost, out.cost, rtol=1e-9)
    # the same compiled loop, in one call and in blocks, from the start of the last stage
    problem = out.problem
    x0 = S.initial_unknowns(problem)
    run = lambda progress: S._run_block_lm(problem, x0, 1e-10, 1e-12, 1.0, False, max_steps=6, progress=progress)
    seen = []
    a, b = run(None), run(seen.append)
    assert [e.step for e in seen][-1] == 6 and len(seen) >= 2
    np.testing.assert_array_equal(a[0], b[0])
    assert int(a[1]) == int(b[1]) == 6 and float(a[4]) == float(b[4])


@pytest.mark.slow
def test_rejected_trials_keep_the_jacobian_of_the_accepted_point(exact_fit):
    """The loop evaluates a trial's cost alone and pushes the Jacobian forward
    only at an accepted point: with trials rejected on the way (a start far
    from the optimum, an undamped first step), the blocks it returns are those
    of its final point, and its cost is the residual's there."""
    problem = exact_fit.problem
    n_p, n_s, w = problem.n_parameters, problem.n_state, problem.n_windows
    x0 = np.asarray(S.initial_unknowns(problem)).copy()
    x0[:len(problem.free)] += 0.3  # every fitted constant 35 % off
    x, evaluations, accepted, _, cost, blocks = S._run_block_lm(problem, jnp.asarray(x0), 1e-10, 1e-12, 1.0, False, max_steps=12)
    assert int(evaluations) == 12 and 0 < int(accepted) < 12, (int(evaluations), int(accepted))
    fresh = S._blocks_jit(problem, x[:n_p], x[n_p:].reshape(w, n_s))
    for got, want in zip(blocks, fresh):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(want))))
    np.testing.assert_allclose(float(cost), float(S._cost_jit(problem, x)), rtol=1e-12)


@pytest.mark.slow
def test_jacobian_sparsity_covers_the_jacobian(exact_fit):
    """``jacobian_sparsity``: every nonzero of the residual's Jacobian lies in
    the pattern, and every block of the pattern holds nonzeros (the pattern is
    the structure, not a superset of everything)."""
    problem, x = exact_fit.problem, jnp.asarray(exact_fit.x)
    jac = np.asarray(jax.jacfwd(lambda v: S.stacked_residual(problem, v))(x))
    pattern = S.jacobian_sparsity(problem)
    assert pattern.shape == jac.shape and pattern.dtype == bool
    assert not np.any((jac != 0) & ~pattern)
    n_p, n_s, w, r = problem.n_parameters, problem.n_state, problem.n_windows, 3 * problem.n_samples
    data = jac[: w * r].reshape(w, r, -1)
    for i in range(w):  # a window's rows see its own state and, the data rows, the shared unknowns
        assert np.any(data[i][:, n_p + i * n_s: n_p + (i + 1) * n_s])
    assert np.any(data[:, :, :n_p])
    linked = np.flatnonzero(np.asarray(problem.link)[:-1] > 0)
    cont = jac[w * r: w * r + w * n_s].reshape(w, n_s, -1)
    for i in linked:  # a linked window's continuity rows see the next window's state
        assert np.any(cont[i][:, n_p + (i + 1) * n_s: n_p + (i + 2) * n_s])


def test_statistics_undefined_at_an_ill_conditioned_end_point_are_nan_with_a_warning(exact_fit, monkeypatch):
    """Where the window states' normal block cannot be factorised at the end
    point (a fit gone astray: window sensitivities of 1e10 and more), the
    projection is not finite: the result keeps its estimates, reports NaN
    standard errors and says why, instead of failing inside the SVD."""
    out = exact_fit
    problem, x = out.problem, out.x
    n_p, n_s, w = problem.n_parameters, problem.n_state, problem.n_windows
    blocks = tuple(np.asarray(b) for b in S._blocks_jit(problem, jnp.asarray(x[:n_p]), jnp.asarray(x[n_p:].reshape(w, n_s))))
    red, r_data = S._marginal_jacobian(problem, blocks, x)
    monkeypatch.setattr(S, "_marginal_jacobian", lambda *a: (np.full_like(red, np.nan), r_data))
    with pytest.warns(UserWarning, match="no standard errors"):
        bad = S._result(problem, x, blocks, cost=out.cost, steps=1, n_jac=1, converged=False, solver="block", svd_rtol=1e-7)
    np.testing.assert_array_equal(bad.estimate, out.estimate)
    assert np.all(np.isnan(bad.std_error[list(bad.fitted)])) and np.all(np.isnan(bad.covariance))
    assert np.isfinite(bad.residual_variance) and not bad.converged
    assert bad.as_dict()["parameters"][bad.fitted[0]]["std_error"] is None


@pytest.mark.slow
def test_nonfinite_start_stops_at_once_and_names_the_window(exact_fit):
    """Rollouts that are not finite from the start values end the fit's first
    stage after one evaluation, and the error says which window and from when."""
    problem = exact_fit.problem
    n_p, n_s = problem.n_parameters, problem.n_state
    x0 = np.asarray(S.initial_unknowns(problem)).copy()
    x0[n_p + 7 * n_s + 3] = np.nan  # window 7's boom rate
    out = S._run_block_lm(problem, jnp.asarray(x0), 1e-10, 1e-12, 1.0, True, max_steps=20)
    assert int(out[1]) == 1 and int(out[2]) == 0 and not np.isfinite(float(out[4]))
    msg = S._nonfinite_message(problem, x0)
    assert f"not finite in 1 of {problem.n_windows} windows: window 7 (log 0, t = 0.700-0.800 s) from t = 0.705 s" in msg, msg
    assert "shorter windows" in msg


@pytest.mark.slow
def test_linear_force_hold_follows_a_log_sampled_below_the_controller_rate(true_machine, true_soil, nominal):
    """The controller runs at 1 kHz, the log has every fifth sample (200 Hz):
    holding each logged force over its 5 ms period is a model error of the
    rollout; interpolating it linearly per 1 ms sub-step follows the true
    machine about 3.5 times closer (true parameters and window states), and
    reading the line at each sub-step's start (``"linear-held"``: the
    controller's staircase) closer again."""
    s = sc.paper_scenario("second-order")
    contact = dataclasses.replace(s.contact, velocity_scale=np.float64(0.2))
    scen = dataclasses.replace(s, machine=true_machine, soil=true_soil, contact=contact, rate=1000.0, duration=2.0)
    res = simulate(true_machine, true_soil, contact, scen.controller, sc.plan_reference(scen))
    rec = record_from_simulation(true_machine, res, sample_rate=RATE, noise_q_std=0.0, pressure_noise_rel=0.0, use_pressures=False,
                                 ground_height=float(contact.ground_height))
    log = log_from_record(rec, machine=nominal, contact=contact)
    err = {}
    for hold in S.FORCE_HOLDS:
        problem = S.simulation_problem(true_machine, log, soil=true_soil, contact=contact,
                                       shooting=Shooting(window_s=WINDOW, substeps=5, force_hold=hold))
        n_p = problem.n_parameters
        k = 5 * np.asarray(problem.start)  # 1 kHz sample of each window's start
        states = np.concatenate([np.asarray(res.q)[k], np.asarray(res.qd)[k], np.asarray(res.cut)[k, None]], axis=1)
        x = np.concatenate([np.asarray(S.initial_unknowns(problem))[:n_p], states.reshape(-1)])
        pred = S.simulate_windows(problem, x)
        d = pred["q_predicted"] - pred["q_measured"]
        err[hold] = (float(np.sqrt(np.mean(d**2))), float(np.max(np.abs(d))))
    # measured: RMS 0.123 -> 0.035 -> 0.0035 mrad, largest 1.97 -> 0.55 -> 0.039 mrad
    assert err["linear"][0] < 0.4 * err["zero-order"][0] and err["linear"][1] < 0.4 * err["zero-order"][1], err
    assert err["linear-held"][0] < 0.2 * err["linear"][0] and err["linear-held"][1] < 0.2 * err["linear"][1], err
    with pytest.raises(ValueError, match="Shooting.force_hold: expected one of"):
        Shooting(window_s=WINDOW, force_hold="cubic")
    with pytest.raises(ValueError, match=r"force_hold: expected .* one per log \(1\), got 2"):
        S.simulation_problem(true_machine, log, soil=true_soil, contact=contact, shooting=Shooting(window_s=WINDOW, force_hold=["linear"] * 2))


def test_undetermined_directions_are_reported(exact_fit):
    """17 base parameters of 21 physical constants: four directions the angles
    cannot see (the masses that only act with the links inboard, and mu N
    against k_s for one slice), with the boom's mass among them."""
    out = exact_fit
    assert out.singular_values.shape == (21,)
    assert out.singular_values[16] > 1e-4 * out.singular_values[0] > 1e6 * out.singular_values[17]
    assert out.undetermined_directions.shape == (4, 21)
    assert len(out.undetermined) == 4 and all("do not determine the combination" in s for s in out.undetermined)
    assert any("[log mass2]" in s for s in out.undetermined)
    assert any("[log mu N]" in s and "[log k_s]" in s for s in out.undetermined)
    mass2 = out.names.index("mass2")
    assert np.isinf(out.std_error[mass2])
    friction = [out.names.index(n) for n in R.FRICTION_NAMES]
    assert np.all(np.isfinite(out.std_error[friction]))


@pytest.mark.slow
def test_noisy_angles_within_two_percent_and_three_sigma(scen, sim, nominal, start_soil, base, true_machine, true_soil):
    """0.1 mrad encoder noise at 200 Hz: the well-determined base parameters
    (relative standard error below 0.5 %) within 2 %, every one inside its
    3-sigma interval, and the residual variance near 1 (the weights are
    1 / noise)."""
    log = make_log(scen, sim, nominal, noise_q=1e-4, seed=3)
    out = S.fit_simulation_error(nominal, log, soil=start_soil, contact=scen.contact, shooting=Shooting(window_s=WINDOW))
    assert out.converged
    assert 0.8 < out.residual_variance < 1.25
    np.testing.assert_allclose(out.residual_rms, 1e-4, rtol=0.1)
    truth = base.project(R.parameter_vector(true_machine, true_soil))
    beta, std = out.base_parameters(base)
    assert np.all(np.isfinite(std)) and np.all(std > 0)
    z = (beta - truth) / std
    assert np.all(np.abs(z) < 3.0), z
    rel = np.abs(beta / truth - 1.0)
    good = std / np.abs(truth) < 5e-3
    assert good.sum() >= 14
    assert np.all(rel[good] < 0.02), rel


@pytest.mark.slow
@pytest.mark.parametrize("with_soil", [True, False])
def test_force_sensitivity_is_forward_mode_through_the_window(scen, sim, true_machine, true_soil, with_soil):
    """The force-noise weights' Jacobian of a window's angles and end state
    with respect to its logged forces, composed period by period
    (``_force_sensitivity``), equals forward mode through the whole window
    (``jax.jacfwd`` of ``_window_run``): with a soil and in free air, with
    RK4 sub-steps, a linear force hold and padded forces (the delay term)."""
    log = make_log(scen, sim, true_machine, noise_q=1e-4, noise_force=0.005, seed=5)
    win = split_windows(log, WINDOW)
    kw = dict(soil=true_soil, contact=scen.contact) if with_soil else {}
    problem = S.simulation_problem(true_machine, win, **kw, sensors=S.SENSOR_TERMS,
                                   shooting=Shooting(max_delay=0.01, substeps=2, force_hold="linear-held"))
    assert problem.pad > 0 and problem.substeps == 2 and (problem.soil is not None) == with_soil
    machine, soil = S._model(problem, problem.z_start[jnp.asarray(problem.free)])
    sens = S.sensor_values(problem, jnp.zeros(problem.n_sensor))
    envs = S._window_envs(problem)
    picks = [0, problem.n_windows // 2, problem.n_windows - 1]

    def window(i):
        return problem.states0[i], problem.forces[i], envs[0][i], envs[1][i], envs[2][i]

    def direct(state, forces, geometry, ground, slope):
        def run(f):
            q, end = S._window_run(problem, machine, soil, sens, state, f, geometry, ground, slope)
            return jnp.concatenate([q.reshape(-1), end])
        return jax.jacfwd(run)(forces)

    for i in picks:
        want = np.asarray(jax.jit(direct)(*window(i)))
        got = np.asarray(jax.jit(lambda *a: S._force_sensitivity(problem, machine, soil, sens, *a))(*window(i)))
        assert got.shape == want.shape == (3 * problem.n_samples + problem.n_state, problem.n_samples + 2 * problem.pad, 3)
        scale = np.max(np.abs(want), axis=(1, 2), keepdims=True)  # per output row
        assert np.all(scale[:3] == 0)  # the first sample is the window's state
        rel = np.max(np.abs(got - want), axis=(1, 2)) / np.where(scale[:, 0, 0] > 0, scale[:, 0, 0], 1.0)
        assert np.all(rel < 1e-12), rel  # measured 1.3e-15 to 2.8e-15


@pytest.mark.slow
def test_force_noise_model_whitens_the_rows_at_the_truth(scen, sim, true_machine, true_soil, nominal, start_soil):
    """``force_noise``: at the true machine, soil and window states of a log
    with 0.5 % force noise (and 0.1 mrad encoder noise), the whitened angle
    rows and the noise-weighted continuity rows each have a mean square near
    1, as the noise model says; without the model the angle rows are many
    times their weights and the continuity rows thousands of times."""
    log = make_log(scen, sim, true_machine, noise_q=1e-4, noise_force=0.005, seed=5)
    win = split_windows(log, WINDOW)
    kw = dict(soil=true_soil, contact=scen.contact)
    plain = S.simulation_problem(true_machine, win, **kw)
    noisy = S.simulation_problem(true_machine, win, **kw, force_noise=0.005)
    assert noisy.whitened and not plain.whitened
    assert noisy.weights.shape == (noisy.n_windows, 3 * noisy.n_samples, 3 * noisy.n_samples)
    assert noisy.defect_scale.shape == (noisy.n_windows, noisy.n_state)
    assert np.all(np.asarray(noisy.defect_scale) <= np.asarray(plain.defect_scale)[None, :] * (1 + 1e-12))
    k = win.start
    truth = np.concatenate([np.asarray(sim.q)[k], np.asarray(sim.qd)[k], np.asarray(sim.cut)[k][:, None]], axis=1)
    w, r = noisy.n_windows, 3 * noisy.n_samples
    link = np.asarray(noisy.link)[:-1] > 0

    def mean_squares(problem):
        x = jnp.concatenate([problem.z_start[jnp.asarray(problem.free)], jnp.asarray(truth).reshape(-1)])
        rows = np.asarray(S.stacked_residual(problem, x))
        cont = rows[w * r: w * r + w * 7].reshape(w, 7)[:-1][link]
        return np.mean(rows[: w * r] ** 2), np.mean(cont[:, :6] ** 2)

    data_plain, cont_plain = mean_squares(plain)
    data_noisy, cont_noisy = mean_squares(noisy)
    assert data_plain > 3.0 and cont_plain > 1e3, (data_plain, cont_plain)  # measured 4.3 and 1.8e7
    assert 0.8 < data_noisy < 1.25 and 0.5 < cont_noisy < 2.5, (data_noisy, cont_noisy)  # measured 1.00 and 1.35
    with pytest.raises(ValueError, match="force_noise"):
        S.simulation_problem(true_machine, win, **kw, force_noise=-0.01)
    # the loop compiled ahead, in the background, for the weighted problem's shapes
    assert S._loop_key(S._loop_shaped(plain, True)) == S._loop_key(noisy)
    assert S._loop_key(S._loop_shaped(plain, False)) == S._loop_key(plain)
    before, pending = S._lm_advance._cache_size(), background_compile.pending()
    assert S.precompile_simulation_fit(true_machine, win, **kw, force_noise=0.005, start=[(true_machine, true_soil)]).result() is None
    compiled = S._lm_advance._cache_size()
    assert compiled - before <= 1
    # the fit with the model softens no stage: its continuity rows carry their
    # noise weights from the start (a few steps from the truth), so the start
    # candidates' costs, the window-states stage's, are the weighted problem's
    events = []
    candidates = [(nominal, start_soil), (true_machine, true_soil)]
    out = S.fit_simulation_error(true_machine, win, **kw, force_noise=0.005, solver=Solver(state_steps=2, max_steps=3),
                                 progress=events.append,
                                 start=candidates)
    assert S._lm_advance._cache_size() == compiled  # the fit ran the program compiled ahead
    assert background_compile.pending() == pending  # and collected what was started (the loop, the statistics)
    assert [e.stage for e in events if e.done and not e.stage.startswith("start candidate")] == [S.STAGES[0], S.STAGES[2]]
    for got, cand in zip(out.start_costs, candidates):  # each candidate ranked by its cost alone
        at = dataclasses.replace(noisy, z_start=jnp.asarray(S._start_values(cand, noisy.soil, noisy.free, np.asarray(noisy.z0))))
        np.testing.assert_allclose(got, float(S._cost_jit(at, S.initial_unknowns(at))), rtol=1e-12)
    assert out.start_costs[1] < out.start_costs[0]
    # and the fit goes on from the better one exactly as if it had been given alone
    alone = S.fit_simulation_error(true_machine, win, **kw, force_noise=0.005, solver=Solver(state_steps=2, max_steps=3),
                                   start=(true_machine, true_soil))
    assert alone.iterations == out.iterations
    np.testing.assert_array_equal(alone.estimate, out.estimate)
    assert out.problem.whitened and out.iterations <= 2 + 3
    assert np.all(np.isfinite(out.estimate)) and np.isfinite(out.cost)
    # its residual is the angles' misfit, not the whitened rows
    pred = S.simulate_windows(out)
    np.testing.assert_allclose(out.residual, pred["q_predicted"] - pred["q_measured"], rtol=0, atol=1e-10)


@pytest.mark.slow
def test_sensor_terms_are_recovered(scen, sim, true_machine, true_soil):
    """An encoder zero offset and a force-gain error put into the log are
    recovered, with the machine and soil known."""
    offset, gain = np.array([2e-3, -1.5e-3, 3e-3]), np.array([1.0, 1.04, 0.97])
    log = make_log(scen, sim, true_machine, offset=offset, gain=gain)
    out = S.fit_simulation_error(
        true_machine, log, soil=true_soil, contact=scen.contact, shooting=Shooting(window_s=WINDOW), fit=(),
        sensors=("encoder_offset", "force_gain"),
    )
    assert out.converged and out.fitted == ()
    assert out.sensor_names == ("encoder_offset2", "encoder_offset3", "encoder_offset4",
                                "force_gain_boom", "force_gain_arm", "force_gain_bucket")
    np.testing.assert_allclose(out.sensors["encoder_offset"], offset, atol=1e-9)
    np.testing.assert_allclose(out.sensors["force_gain"], gain, rtol=1e-8)
    np.testing.assert_allclose(out.sensor_estimate, np.concatenate([offset, gain]), rtol=1e-7, atol=1e-9)
    assert np.all(np.isfinite(out.sensor_std_error))
    np.testing.assert_allclose(out.theta(), R.parameter_vector(true_machine, true_soil), rtol=1e-14)
    pred = S.simulate_windows(out)
    assert pred["q_predicted"].shape == pred["q_measured"].shape == out.residual.shape
    np.testing.assert_allclose(pred["q_predicted"], pred["q_measured"], atol=1e-9)


@pytest.fixture(scope="module")
def tiny(scen, sim, nominal, start_soil):
    """Two windows of 6 samples from the start of the drag, every sensor term."""
    log = make_log(scen, sim, nominal)
    k0 = int(1.4 * RATE)
    win = split_windows(log, 5.0 / RATE)
    pick = np.arange(k0 // 5, k0 // 5 + 2)
    win = dataclasses.replace(win, **{f.name: (getattr(win, f.name)[pick] if np.ndim(getattr(win, f.name)) else getattr(win, f.name))
                                     for f in dataclasses.fields(win) if getattr(win, f.name) is not None})
    return S.simulation_problem(nominal, win, soil=start_soil, contact=scen.contact, sensors=S.SENSOR_TERMS,
                                shooting=Shooting(max_delay=0.01), prior=Prior(0.5))


def test_window_jacobians_in_chunks_are_the_vmapped_ones():
    """The window Jacobians are computed in chunks of windows (the last chunk
    padded) to keep their temporaries in cache (``_vmap_in_chunks``): the
    same values to the bit as all windows vmapped at once, in the windows'
    order, for a vmapped jvp through a scan like the windows' rollouts. (On
    the 60 s benchmark's 527 windows the two window-Jacobian programs agree
    to the bit too; compiling those full programs here would cost more than
    this small case, which checks the same rule.)"""
    def one(state, force, gain):
        def run(v):
            def step(x, f):
                x = x + 1e-2 * jnp.stack([x[1], -jnp.sin(x[0]) * v[0] + gain * f - v[1] * x[1]])
                return x, x[0]
            end, q = jax.lax.scan(step, state, force)
            return jnp.concatenate([q, end])
        basis = jnp.eye(2)
        return jax.vmap(lambda d: jax.jvp(run, (jnp.array([9.8, 0.3]),), (d,)), out_axes=(None, 1))(basis)

    rng = np.random.default_rng(0)
    xs = (jnp.asarray(rng.normal(size=(7, 2))), jnp.asarray(rng.normal(size=(7, 5))), jnp.asarray(rng.normal(size=7)))
    plain = jax.jit(lambda *a: S._vmap_in_chunks(one, a, 2, chunk_lanes=100))(*xs)  # one chunk: a plain vmap
    chunked = jax.jit(lambda *a: S._vmap_in_chunks(one, a, 2, chunk_lanes=6))(*xs)  # three chunks of three, two padded
    assert plain[1].shape == chunked[1].shape == (7, 7, 2)
    for a, b in zip(plain, chunked):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # and each window's entry is its own (no shift from the padding)
    np.testing.assert_allclose(np.asarray(chunked[0][6]), np.asarray(jax.jit(one)(*(a[6] for a in xs))[0]), rtol=1e-13)


@pytest.mark.slow  # three compiles of the residual (jvp, vjp, dense jacfwd)
def test_residual_gradients(tiny):
    problem = tiny
    assert problem.n_windows == 2 and problem.n_samples == 6 and problem.link[0] == 1.0
    assert problem.n_parameters == 21 + 10
    x0 = S.initial_unknowns(problem)
    # away from the start: a fractional delay of 0.3 samples, sensors off neutral
    x = x0.at[jnp.arange(31)].add(0.02 * jnp.sin(jnp.arange(31.0))).at[30].set(0.3)
    res = jax.jit(S.stacked_residual)
    check_grads(lambda xx: res(problem, xx), (x,), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)
    # the block Jacobian the solver uses is the dense one
    n_p = problem.n_parameters
    H, g, cost = jax.jit(S._normal_equations)(problem, x)
    J = jax.jacfwd(lambda xx: res(problem, xx))(x)
    r = res(problem, x)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(H))))
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(g))))
    np.testing.assert_allclose(cost, 0.5 * r @ r, rtol=1e-12)
    assert x.shape == (n_p + 2 * 7,)


def test_start_moves_the_start_not_the_prior(scen, sim, nominal, true_machine, true_soil, start_soil):
    """``start`` sets the fitted constants' start values; the prior centre and the
    constants not fitted stay those of the machine and soil given."""
    log = make_log(scen, sim, nominal)
    kw = dict(soil=start_soil, contact=scen.contact, shooting=Shooting(window_s=0.1), fit=("inertial", "friction"), prior=Prior(0.5))
    plain = S.simulation_problem(nominal, log, **kw)
    moved = S.simulation_problem(nominal, log, **kw, start=(true_machine, true_soil))
    np.testing.assert_array_equal(moved.z0, plain.z0)
    z_true = np.asarray(S.simulation_problem(true_machine, log, **{**kw, "soil": true_soil}).z0)
    free = np.asarray(moved.free)
    np.testing.assert_allclose(np.asarray(moved.z_start)[free], z_true[free], rtol=1e-15)
    held = np.setdiff1d(np.arange(np.size(moved.z0)), free)  # the soil constants are not fitted here
    assert held.size and np.array_equal(np.asarray(moved.z_start)[held], np.asarray(plain.z0)[held])
    np.testing.assert_allclose(S.initial_unknowns(moved)[:free.size], z_true[free], rtol=1e-15)
    with pytest.raises(TypeError, match="start: expected"):
        S.simulation_problem(nominal, log, **kw, start=true_machine)
    with pytest.raises(TypeError, match="start: its soil must be"):
        S.simulation_problem(nominal, log, **kw, start=(true_machine, None))


def test_delay_shifts_the_forces(tiny):
    """A delay of exactly one sample drives each window with the next samples."""
    problem = tiny
    sens = S.sensor_values(problem, jnp.concatenate([jnp.zeros(9), jnp.ones(1)]))
    assert float(sens["delay"]) == pytest.approx(1.0 / RATE)
    f = S._driving_forces(problem, sens, problem.forces[0])
    np.testing.assert_allclose(f, problem.forces[0][problem.pad + 1:problem.pad + 1 + problem.n_samples])


def test_input_errors(nominal, exact_log, start_soil, scen):
    kw = dict(soil=start_soil, contact=scen.contact)
    fit = S.fit_simulation_error
    with pytest.raises(TypeError, match="machine: expected"):
        fit("koivo1996", exact_log, **kw)
    with pytest.raises(TypeError, match="logs_or_windows: expected"):
        fit(nominal, np.zeros((10, 3)), **kw)
    with pytest.raises(ValueError, match="Shooting.window_s: must be a positive"):
        Shooting(window_s=-1.0)
    with pytest.raises(TypeError, match="shooting: expected an identification.options.Shooting"):
        fit(nominal, exact_log, **kw, shooting=0.1)
    with pytest.raises(TypeError, match="prior: expected an identification.options.Prior"):
        fit(nominal, exact_log, **kw, prior=0.5)
    with pytest.raises(TypeError, match="solver: expected an identification.options.Solver"):
        fit(nominal, exact_log, **kw, solver="block")
    fee = FEESoil(*(np.float64(v) for v in (0.5, 1e3, 0.3, 0.0, 0.0, 0.8, 0.61, 0.5, 0.58, 1800.0, 0.1)))
    with pytest.raises(TypeError, match="soil: the simulation-error fit needs an AlekseevaSoil"):
        fit(nominal, exact_log, soil=fee, contact=scen.contact)
    with pytest.raises(ValueError, match="contact: a SoilContact is required"):
        fit(nominal, exact_log, soil=start_soil)
    with pytest.raises(ValueError, match="soil.k_s: must be a scalar"):
        fit(nominal, exact_log, soil=dataclasses.replace(start_soil, k_s=np.ones(2)), contact=scen.contact)
    with pytest.raises(ValueError, match="fit: expected a non-empty subset"):
        fit(nominal, exact_log, **kw, fit=("mass",))
    with pytest.raises(ValueError, match="fit: empty, and no sensors"):
        fit(nominal, exact_log, **kw, fit=())
    with pytest.raises(ValueError, match="sensors: expected a subset"):
        fit(nominal, exact_log, **kw, sensors=("gyro",))
    with pytest.raises(ValueError, match="angle_noise: must be a positive angle"):
        fit(nominal, exact_log, **kw, angle_noise=-1e-4)
    with pytest.raises(ValueError, match="Solver.name: expected one of"):
        Solver("newton")
    with pytest.raises(ValueError, match="Solver.max_steps: must be an integer >= 1"):
        Solver(max_steps=0)
    with pytest.raises(ValueError, match="Shooting.substeps: must be an integer >= 1"):
        Shooting(substeps=0)
    with pytest.raises(ValueError, match="prior: unknown parameter 'm2'"):
        fit(nominal, exact_log, **kw, prior=Prior({"m2": 0.1}))
    with pytest.raises(ValueError, match="Prior.width\\['mass2'\\]: must be a positive"):
        Prior({"mass2": 0.0})
    with pytest.raises(ValueError, match="Prior.weight: must be finite and >= 0"):
        Prior(0.5, weight=-1.0)
    with pytest.raises(ValueError, match="Shooting.continuity_weight: must be a positive"):
        Shooting(continuity_weight=0.0)
    with pytest.raises(ValueError, match="max_delay: .* more than a window holds"):
        fit(nominal, exact_log, **kw, sensors=("delay",), shooting=Shooting(max_delay=1.0))
    with pytest.raises(ValueError, match="Solver.rtol: must be a positive"):
        Solver(rtol=0.0)
    with pytest.raises(TypeError, match="result_or_problem: expected"):
        S.simulate_windows(exact_log)
