"""The integral (momentum) form of identification: its identities, its rows,
and recovery from logs written by ``exdyn dig --record``.

* ``P theta = D(q) qd`` and ``Y(q, qd, qdd) theta = d/dt (P theta) + W theta``
  at random states, with and without soil (exact identities);
* the rows of an open-loop rollout integrated finely, forces held over each
  sample period: the true parameters satisfy them to the quadrature error;
* outlier rejection, interval bounds, bad input;
* noise-free run logs of ``exdyn dig --record`` at the simulator's rate
  (1 kHz, RK4 at 0.1 ms): the base parameters and soil products to 1e-4, by
  least squares and the equation-error fit alike;
* the shipped noisy example: every base parameter inside its 3-sigma interval.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax.sim_options import SimOptions
from exdyn_jax import scenario as sc
from exdyn_jax.dynamics import inverse_dynamics, mass_matrix
from exdyn_jax.kinematics import tip_position
from exdyn_jax.rams import ram_forces_for_torques
from exdyn_jax.simulation import rollout
from exdyn_jax.soil import SoilContact
from identification import momentum as M
from identification import regressor as R
from identification.least_squares import fit_least_squares_integral

jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="module")
def scen():
    return sc.paper_scenario()


@pytest.fixture(scope="module")
def states(scen):
    rng = np.random.default_rng(3)
    q0 = np.asarray(sc.plan_reference(scen).q[0])
    q = q0 + 0.3 * rng.uniform(-1, 1, (6, 3))
    qd = rng.normal(size=(6, 3))
    qdd = rng.normal(size=(6, 3))
    return q, qd, qdd


def test_momentum_regressor_is_d_times_qd(true_machine, nominal, states):
    q, qd, _ = states
    P, _ = M.momentum_regressors(nominal, q, qd)
    theta = R.parameter_vector(true_machine)
    for k in range(q.shape[0]):
        np.testing.assert_allclose(P[k] @ theta, np.asarray(mass_matrix(true_machine, q[k])) @ qd[k], rtol=1e-10, atol=1e-8)


@pytest.mark.slow
def test_momentum_and_drift_rebuild_the_acceleration_form(true_machine, nominal, states, scen):
    """Y theta = d/dt (P theta) + W theta, with d/dt along (qd, qdd), in free air and digging."""
    q, qd, qdd = states
    soil = dataclasses.replace(scen.soil, k_s=np.float64(30e3), mu=np.float64(0.4), N=np.float64(2000.0))
    tip_z = np.asarray(jax.vmap(lambda qq: tip_position(nominal, qq))(jnp.asarray(q)))[:, 1]
    contact = dataclasses.replace(scen.contact, ground_height=np.float64(tip_z.max() + 0.2))  # every edge in the soil
    cut = np.linspace(0.1, 0.5, q.shape[0])
    for s, c, cl in ((None, None, None), (soil, contact, cut)):
        theta = R.parameter_vector(true_machine, s)
        Y = np.asarray(R.regressor_batch(nominal, q, qd, qdd, soil=s, contact=c, cut_length=cl))
        _, W = M.momentum_regressors(nominal, q, qd, soil=s, contact=c, cut_length=cl)
        for k in range(q.shape[0]):
            rigid = jnp.asarray(theta[:18])
            dP = jax.jvp(lambda a, b, th=rigid: M._momentum_one(nominal, a, b) @ th, (q[k], qd[k]), (qd[k], qdd[k]))[1]
            lhs = Y[k] @ theta
            np.testing.assert_allclose(np.asarray(dP) + W[k] @ theta, lhs, rtol=1e-9, atol=1e-6 * np.abs(lhs).max())


@pytest.fixture(scope="module")
def open_loop(true_machine, scen):
    """0.5 s of free-air motion under held ram forces (gravity hold plus 2 %
    sinusoids), integrated by RK4 at 0.1 ms, sampled every 1 ms."""
    q0 = jnp.asarray(sc.plan_reference(scen).q[0])
    hold = ram_forces_for_torques(true_machine, q0, inverse_dynamics(true_machine, q0, jnp.zeros(3), jnp.zeros(3)))
    t = np.arange(501) * 1e-3
    wiggle = 1.0 + 0.02 * np.sin(2 * np.pi * np.array([3.0, 5.0, 7.0]) * t[:, None] + np.array([0.0, 1.0, 2.0]))
    forces = np.asarray(hold)[None, :] * wiggle
    traj = rollout(true_machine, q0, jnp.zeros(3), jnp.asarray(forces[:-1]), 1e-3, options=SimOptions.vmapped(substeps=10))
    return t, np.asarray(traj.q), np.asarray(traj.qd), forces


@pytest.mark.slow
def test_rows_of_an_exact_rollout(true_machine, nominal, open_loop):
    t, q, qd, forces = open_loop
    theta = R.parameter_vector(true_machine)
    rel = {}
    for hold in ("zero-order", "linear"):
        rows = M.integral_rows(nominal, t, q, qd, forces, interval=5, hold=hold)
        assert rows.Y.shape == (100, 3, 21) and np.all(rows.stop - rows.start == 5)
        err = np.einsum("mjp,p->mj", rows.Y, theta) - rows.target
        rel[hold] = np.abs(err).max() / np.abs(rows.target).max()
    assert rel["zero-order"] < 1e-6, rel  # the trapezoidal rule's error on the drift
    assert rel["linear"] > 10 * rel["zero-order"], rel  # a held force is not a linear one: the hold matters
    # least squares on them fits them to that error
    out = fit_least_squares_integral(nominal, t, q, qd, forces, interval=5, hold="zero-order")
    assert out.rows.shape == (100, 2) and out.residual.shape == (100, 3)
    target_rms = np.sqrt(np.mean(np.einsum("mjp,p->mj", rows.Y, theta) ** 2, axis=0))
    assert np.all(out.residual_rms < 1e-6 * target_rms.max()), out.residual_rms / target_rms.max()


def test_linear_held_rows_of_a_log_below_the_controller_rate(true_machine, nominal, open_loop):
    """The 1 kHz held forces logged every fifth sample (200 Hz): the
    ``"linear-held"`` quadrature (a staircase of five 1 ms steps on the line
    between samples) fits the exact rollout far closer than the trapezoid of
    ``"linear"``; with one hold period per sample period it is the zero-order
    hold's."""
    t, q, qd, forces = (a[::5] for a in open_loop)
    theta = R.parameter_vector(true_machine)
    rel = {}
    for hold in ("linear", "linear-held"):
        rows = M.integral_rows(nominal, t, q, qd, forces, interval=2, hold=hold, hold_period=1e-3)
        err = np.einsum("mjp,p->mj", rows.Y, theta) - rows.target
        rel[hold] = np.abs(err).max() / np.abs(rows.target).max()
    assert rel["linear-held"] < 0.2 * rel["linear"], rel  # measured 1.4e-5 against 1.8e-4
    one = M.integral_rows(nominal, t, q, qd, forces, interval=2, hold="linear-held", hold_period=5e-3)
    held = M.integral_rows(nominal, t, q, qd, forces, interval=2, hold="zero-order")
    np.testing.assert_allclose(one.target, held.target, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="hold_period"):
        M.integral_rows(nominal, t, q, qd, forces, hold="linear-held", hold_period=0.0)


def test_outliers_are_left_out(nominal, open_loop):
    t, q, qd, forces = open_loop
    bad = forces.copy()
    bad[[50, 51, 200, 330]] *= 1.5  # four corrupted force samples
    kw = dict(interval=5, hold="zero-order")
    clean = fit_least_squares_integral(nominal, t, q, qd, forces, **kw)
    plain = fit_least_squares_integral(nominal, t, q, qd, bad, **kw)
    robust = fit_least_squares_integral(nominal, t, q, qd, bad, reject=4.0, **kw)
    assert not robust.kept[[10, 40, 66]].any()  # the intervals holding them
    assert robust.kept.sum() >= 80  # exact data: the rest is consistent to the quadrature error
    close = lambda a, b: np.max(np.abs(a.estimate - b.estimate) / np.abs(b.estimate))
    assert close(plain, clean) > 10.0 and close(robust, clean) < 1e-2  # some of these 0.5 s barely excites
    assert any("left out as outliers" in s for s in robust.undetermined)
    with pytest.raises(ValueError, match="reject"):
        fit_least_squares_integral(nominal, t, q, qd, bad, reject=-1.0, **kw)


def test_interval_bounds_keep_to_segments():
    start, stop = M.interval_bounds([0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 3, 3], 2)
    assert start.tolist() == [0, 2, 4, 6, 10] and stop.tolist() == [2, 4, 5, 8, 11]
    with pytest.raises(ValueError, match="interval"):
        M.interval_bounds([0, 0], 0)


def test_bad_rows_input(nominal, open_loop):
    t, q, qd, forces = open_loop
    with pytest.raises(ValueError, match="hold"):
        M.integral_rows(nominal, t, q, qd, forces, hold="cubic")
    with pytest.raises(ValueError, match="segments"):
        M.integral_rows(nominal, t, q, qd, forces, segments=np.zeros(3))
    with pytest.raises(ValueError, match="no interval"):
        M.integral_rows(nominal, t, q, qd, forces, segments=np.arange(t.shape[0]))


# ----------------------------------------------------------------------------- logs of exdyn dig --record


@pytest.fixture(scope="module")
def run_logs(tmp_path_factory):
    """The example's perturbed machine: the shipped excitation path in free
    air, then digs at 0.3, 0.4, 0.5 m in sandy loam; the noise-free run logs
    ``dig.csv`` (controller rate 1 kHz, RK4 at 0.1 ms)."""
    from exdyn_jax.machine import koivo1996
    from identification.examples import (
        EXCITATION_PATH,
        example_soil,
        perturbed_machine,
        record_digs,
    )

    out = tmp_path_factory.mktemp("runlogs")
    truth = perturbed_machine(koivo1996(), seed=1)
    soils = [None] + [example_soil(depth=h) for h in (0.3, 0.4, 0.5)]
    record_digs(out, truth, soils, waypoints=[EXCITATION_PATH, None, None, None], encoder_noise=0.0, pressure_noise=0.0,
                record_rate=1000.0, substeps=10, keep_figures=True)
    return truth, [out / f"dig{i}" / "dig.csv" for i in range(4)], soils[-1]


@pytest.mark.slow
def test_noise_free_run_logs_recover_base_parameters_and_soil(run_logs):
    from exdyn_jax.machine import koivo1996
    from identification.data import Smoothing, load_logs, resample
    from identification.identify import identify, log_soil
    from identification.options import Equations

    truth, paths, soil = run_logs
    logs = load_logs(paths, machine=koivo1996(), contact=SoilContact(ground_height=0.0), smoothing=Smoothing(window=0.01))
    assert all(log.meta["force_hold"] == "zero-order" and log.meta["cut_length_from"] == "column" for log in logs)
    assert logs[0].meta["free_air"] is True and logs[0].qd_measured is not None
    assert "force_hold" not in resample(logs[1], 500.0).meta  # no longer held from sample to sample
    theta = R.parameter_vector(truth, log_soil(logs[-1], soil)[0])
    fits = {m: identify(logs, koivo1996(), soil, method=m, holdout=0, equations=Equations(interval_s=0.005)) for m in ("ls", "equation")}
    for m, ident in fits.items():
        assert ident.options["form"] == "integral" and ident.options["hold"] == ["zero-order"]
        rel = ident.base_relative_error(theta)
        assert len(rel) == 18 and rel.max() < 1e-4, (m, dict(zip(ident.base_names, rel)))
        assert {"k_p k_s", "k_p mu N", "k_p eps"} <= set(ident.base_names)  # three depths: each product alone
    np.testing.assert_allclose(fits["equation"].base_estimate, fits["ls"].base_estimate, rtol=1e-7)


def test_shipped_noisy_example_is_inside_its_error_bars(nominal):
    from exdyn_jax.config_io import load_soil
    from exdyn_jax.machine import load_machine
    from exdyn_jax.soil_classes import soil_preset
    from identification.data import load_logs
    from identification.examples import EXAMPLE_DIR, example_logs
    from identification.identify import identify

    logs = load_logs(example_logs(), machine=nominal, contact=SoilContact(ground_height=0.0))
    truth = load_machine(EXAMPLE_DIR / "excitation" / "true_machine.toml")
    theta = R.parameter_vector(truth, load_soil(EXAMPLE_DIR / "dig_h30" / "true_soil.toml").soil)
    ident = identify(logs, nominal, soil_preset("silty_clay", "alekseeva"), method="ls", holdout=0)
    err = np.abs(ident.base_estimate - ident.ls.base.project(theta))
    assert np.all(err <= 3 * ident.base_std_error), dict(zip(ident.base_names, err / ident.base_std_error))
    assert np.median(ident.base_relative_error(theta)) < 0.01
