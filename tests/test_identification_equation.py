"""The physically consistent equation-error fit (identification/equation_error.py).

Exact synthetic data as in tests/test_identification_ls.py: the paper's dig
simulated with a machine whose 18 inertial and friction constants are each
scaled by its own factor in 0.8-1.25, in a soil other than the paper's
(k_s = 30 kPa, eps = 40 kN/m^3, mu N = 800 N), the recorded ram forces replayed
open loop, ``qdd`` from ``forward_dynamics``. The fit starts from the nominal
``koivo1996`` and the paper's soil.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from test_identification_ls import record_dig, sub

from exdyn_jax import validate_machine
from exdyn_jax import scenario as sc
from identification import equation_error as E
from identification import regressor as R
from identification.least_squares import fit_least_squares, joint_torques


@pytest.fixture(scope="module")
def scen():
    return sc.paper_scenario()


@pytest.fixture(scope="module")
def true_soil(scen):
    f = lambda x: np.asarray(x, dtype=np.float64)
    return dataclasses.replace(scen.soil, k_s=f(30e3), eps=f(40e3), mu=f(0.4), N=f(2000.0))


@pytest.fixture(scope="module")
def data(true_machine, true_soil, scen):
    return sub(record_dig(true_machine, true_soil, scen.contact, scen, sc.plan_reference(scen)), 5)


def arguments(machine, d):
    return (machine, d["t"], d["q"], d["qd"], d["qdd"], d["F"])


@pytest.fixture(scope="module")
def fitted_and_progress(nominal, data, scen):
    events = []
    out = E.fit_equation_error(
        *arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"], method="lbfgs",
        progress=events.append,
    )
    return out, events


@pytest.fixture(scope="module")
def fitted(fitted_and_progress):
    return fitted_and_progress[0]


def theta_of_z(problem, z_free):
    """The linear parameters (21,) of the machine and soil at ``z`` (jax, differentiable)."""
    p = E.to_physical(E.full_unconstrained(problem, z_free))
    m = E.machine_with_physical(problem.machine, p)
    k_p = problem.soil.k_p[0]
    return jnp.concatenate([
        R.inertial_vector(m), m.friction.viscous, m.friction.coulomb,
        jnp.stack([k_p * p[18], k_p * p[19], k_p * p[20]]),
    ])


def test_parameter_maps_round_trip(nominal, true_machine, true_soil):
    p = E.physical_values(true_machine, true_soil)
    assert p.shape == (E.N_PHYSICAL,) == (len(E.PHYSICAL_NAMES),) == (len(E.PHYSICAL_UNITS),)
    z = np.asarray(E.to_unconstrained(p))
    assert np.all(z[~E.IS_LOG] == p[~E.IS_LOG])  # the angles are free
    np.testing.assert_allclose(E.to_physical(z), p, rtol=1e-15)
    m = E.machine_with_physical(nominal, p)
    np.testing.assert_allclose(R.inertial_vector(m), R.inertial_vector(true_machine), rtol=1e-13)
    np.testing.assert_allclose(m.links.inertia_xx, true_machine.links.inertia_xx, rtol=1e-13)
    soil = E.soil_with_physical(true_soil, p)
    np.testing.assert_allclose(R.parameter_vector(m, soil), R.parameter_vector(true_machine, true_soil), rtol=1e-13)


@pytest.mark.slow
def test_exact_dig_reaches_true_torques_and_least_squares_base(fitted, nominal, data, scen, true_machine, true_soil):
    out = fitted
    assert out.method == "lbfgs" and 0 < out.iterations <= 1000
    assert out.loss_history.shape == (out.iterations,) and out.loss < 1e-6 * out.loss_history[0]
    assert np.all(out.relative_residual_rms < 1e-6), out.relative_residual_rms
    # the physical constants stay physical
    p = out.estimate
    assert np.all(p[E.IS_LOG] > 0)
    validate_machine(out.machine)
    assert np.all(np.asarray(out.machine.links.inertia_zz) > 0) and float(out.soil.k_s) > 0 and float(out.soil.eps) > 0
    # its base parameters are those of the least-squares baseline (and of the truth)
    ls = fit_least_squares(*arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    beta = ls.base.project(out.theta())
    np.testing.assert_allclose(beta, ls.estimate, rtol=1e-4)
    truth = ls.base.project(R.parameter_vector(true_machine, true_soil))
    np.testing.assert_allclose(beta, truth, rtol=1e-4)
    summary = out.as_dict()
    assert len(summary["parameters"]) == 21 and summary["iterations"] == out.iterations


@pytest.mark.slow
def test_undetermined_directions_are_the_base_parameter_null_space(fitted, nominal, data, scen):
    """21 physical constants, 17 base parameters while digging: 4 directions the
    torques cannot see, and they are exactly the directions that leave the base
    parameters unchanged. Their constants have infinite standard errors."""
    out = fitted
    assert out.singular_values.shape == (21,)
    assert out.undetermined_directions.shape == (4, 21)
    assert out.singular_values[16] > 1e-3 * out.singular_values[0] > 1e6 * out.singular_values[17]
    assert len(out.undetermined) == 4 and all("do not determine the combination" in s for s in out.undetermined)
    problem = E.equation_problem(*arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    ls = fit_least_squares(*arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    z_free = jnp.asarray(out.z)[jnp.asarray(problem.free)]
    dbeta = ls.base.matrix() @ np.asarray(jax.jacfwd(lambda z: theta_of_z(problem, z))(z_free))  # (17, 21)
    steps = out.undetermined_directions / out.column_norms  # (4, 21) in z
    steps /= np.linalg.norm(steps, axis=1, keepdims=True)
    scale = np.linalg.norm(dbeta, axis=1, keepdims=True)
    assert np.abs((dbeta / scale) @ steps.T).max() < 1e-6
    # ... and they span that whole null space (rank of dbeta is 17)
    assert np.linalg.matrix_rank(dbeta / scale, tol=1e-8) == 17
    assert np.isinf(out.std_error).sum() >= 4 and np.all(np.isfinite(out.std_error) | np.isinf(out.std_error))
    friction = [out.names.index(n) for n in R.FRICTION_NAMES]
    assert np.all(np.isfinite(out.std_error[friction]))  # friction does not mix with the null space


@pytest.mark.slow
def test_loss_gradient_matches_finite_differences(nominal, data, scen):
    problem = E.equation_problem(
        *arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"], prior=0.5,
    )
    z = problem.z0[jnp.asarray(problem.free)] + 0.05 * jnp.sin(jnp.arange(21.0))  # away from the start
    loss = jax.jit(E.equation_loss)
    check_grads(lambda zz: loss(problem, zz), (z,), order=1, modes=("rev",))


@pytest.mark.slow
def test_prior_determines_every_constant(nominal, data, scen):
    """With a prior the Gauss-Newton matrix is full rank: no undetermined
    direction, finite errors; a heavy prior keeps the constants at the start."""
    args = arguments(nominal, data)
    kw = dict(soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    out = E.fit_equation_error(*args, **kw, prior=0.3)
    assert out.undetermined == () and out.undetermined_directions.shape == (0, 21)
    assert np.all(np.isfinite(out.std_error)) and np.all(out.std_error > 0)
    heavy = E.fit_equation_error(*args, **kw, prior=0.3, prior_weight=1e8)
    start = E.physical_values(nominal, scen.soil)
    drift = np.abs(np.asarray(heavy.z) - np.asarray(E.to_unconstrained(start)))
    free_drift = np.abs(np.asarray(out.z) - np.asarray(E.to_unconstrained(start)))
    assert drift.max() < 1e-2 < free_drift.max()


@pytest.mark.slow
def test_fit_groups_hold_the_others(true_machine, true_soil, data, scen, nominal):
    """Friction alone, with the true inertial constants and soil given: the true
    friction is recovered and nothing else moves."""
    start = dataclasses.replace(true_machine, friction=nominal.friction)
    out = E.fit_equation_error(
        *arguments(start, data), soil=true_soil, contact=scen.contact, cut_length=data["cut"], fit=("friction",)
    )
    assert out.fitted == tuple(range(12, 18))
    np.testing.assert_allclose(out.machine.friction.viscous, true_machine.friction.viscous, rtol=1e-6)
    np.testing.assert_allclose(out.machine.friction.coulomb, true_machine.friction.coulomb, rtol=1e-6)
    held = [i for i in range(21) if i not in out.fitted]
    np.testing.assert_allclose(out.estimate[held], E.physical_values(true_machine, true_soil)[held], rtol=1e-14)
    assert np.all(np.isnan(out.std_error[held]))
    assert out.undetermined == () and np.all(out.relative_residual_rms < 1e-6)


@pytest.mark.slow
def test_progress_is_reported_and_changes_nothing(fitted_and_progress, nominal, data, scen):
    """L-BFGS runs in blocks of iterations between the reports; the iterates
    are those of one uninterrupted run."""
    out, events = fitted_and_progress
    assert len(events) >= 2 and all(e.stage == "L-BFGS" for e in events)
    steps = [e.step for e in events]
    assert steps == sorted(set(steps)) and steps[-1] == out.iterations
    assert events[-1].done and not any(e.done for e in events[:-1])
    assert events[-1].max_steps == E._DEFAULT_STEPS["lbfgs"]
    np.testing.assert_allclose(events[-1].cost, out.loss_history[-1], rtol=0, atol=0)
    quiet = E.fit_equation_error(*arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"], method="lbfgs")
    assert quiet.iterations == out.iterations
    np.testing.assert_array_equal(quiet.z, out.z)


@pytest.mark.slow
def test_levenberg_marquardt_is_the_default_and_agrees_with_lbfgs(fitted, nominal, data, scen, true_machine, true_soil):
    """The project's Levenberg-Marquardt (the default) reaches the L-BFGS fit's
    torques and base parameters in far fewer steps, says it converged, and
    reports before and after its one compiled call."""
    events = []
    out = E.fit_equation_error(*arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"],
                               progress=events.append)
    assert out.method == "lm" and out.converged is True and 0 < out.iterations < E._DEFAULT_STEPS["lm"]
    assert out.iterations < fitted.iterations
    assert [(e.stage, e.step, e.done) for e in events] == [("Levenberg-Marquardt", 0, False), ("Levenberg-Marquardt", out.iterations, True)]
    assert out.loss_history.shape == (2,) and out.loss_history[-1] == events[-1].cost < 1e-6 * out.loss_history[0]
    assert np.all(out.relative_residual_rms < 1e-6), out.relative_residual_rms
    validate_machine(out.machine)
    ls = fit_least_squares(*arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    np.testing.assert_allclose(ls.base.project(out.theta()), ls.base.project(fitted.theta()), rtol=1e-6)
    np.testing.assert_allclose(ls.base.project(out.theta()), ls.base.project(R.parameter_vector(true_machine, true_soil)), rtol=1e-4)
    assert len(out.undetermined) == len(fitted.undetermined) == 4


@pytest.mark.slow
def test_rows_fit_levenberg_marquardt_and_lbfgs_agree(nominal, data, scen):
    """The fit on linear equation rows (here the acceleration form's stacked
    regressor of the exact dig): both optimisers reach a zero residual and
    the least-squares base parameters."""
    kw = dict(soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    ls = fit_least_squares(*arguments(nominal, data), **kw)
    Y = R.stacked_regressor(nominal, data["q"], data["qd"], data["qdd"], **kw)
    y = joint_torques(nominal, data["q"], data["F"]).reshape(-1)
    fits = {m: E.fit_equation_error_rows(nominal, Y, y, soil=scen.soil, method=m) for m in ("lm", "lbfgs")}
    assert fits["lm"].method == "lm" and fits["lm"].converged is True and fits["lm"].iterations < fits["lbfgs"].iterations
    assert fits["lm"].loss <= fits["lbfgs"].loss < 1e-20  # exact data: both reach a zero residual
    for out in fits.values():
        np.testing.assert_allclose(ls.base.project(out.theta()), ls.estimate, rtol=1e-6)
    with pytest.raises(ValueError, match="method: expected 'lm' or 'lbfgs'"):
        E.fit_equation_error_rows(nominal, Y, y, soil=scen.soil, method="adam")
    with pytest.raises(ValueError, match="tol: must be a positive finite number"):
        E.fit_equation_error_rows(nominal, Y, y, soil=scen.soil, tol=0.0)


@pytest.mark.slow
def test_adam_descends(nominal, data, scen):
    out = E.fit_equation_error(
        *arguments(nominal, data), soil=scen.soil, contact=scen.contact, cut_length=data["cut"], method="adam", steps=300,
    )
    assert out.method == "adam" and out.iterations == 300 and out.loss_history.shape == (300,)
    assert out.loss < 1e-2 * out.loss_history[0]
    assert np.all(out.estimate[E.IS_LOG] > 0)


def test_input_errors(nominal, data, scen):
    args = arguments(nominal, data)
    kw = dict(soil=scen.soil, contact=scen.contact, cut_length=data["cut"])
    with pytest.raises(ValueError, match="method: expected one of"):
        E.fit_equation_error(*args, **kw, method="newton")
    with pytest.raises(ValueError, match="tol: must be a positive finite number"):
        E.fit_equation_error(*args, **kw, tol=-1.0)
    with pytest.raises(ValueError, match="fit: expected a non-empty subset"):
        E.fit_equation_error(*args, **kw, fit=("mass",))
    with pytest.raises(ValueError, match=r"fit: 'soil' alone needs a soil"):
        E.fit_equation_error(*args, fit=("soil",))
    with pytest.raises(ValueError, match="prior: unknown parameter 'm2'"):
        E.fit_equation_error(*args, **kw, prior={"m2": 0.1})
    with pytest.raises(ValueError, match="prior: width of mass2 must be positive"):
        E.fit_equation_error(*args, **kw, prior={"mass2": 0.0})
    with pytest.raises(ValueError, match="prior_weight: must be finite"):
        E.fit_equation_error(*args, **kw, prior=0.1, prior_weight=-1.0)
    with pytest.raises(ValueError, match="steps: must be >= 1"):
        E.fit_equation_error(*args, **kw, steps=0)
    bad = dataclasses.replace(nominal, friction=dataclasses.replace(nominal.friction, coulomb=np.array([1200.0, 0.0, 200.0])))
    with pytest.raises(ValueError, match="start value of coulomb3 must be positive"):
        E.fit_equation_error(*arguments(bad, data), **kw)
    with pytest.raises(ValueError, match=r"soil.k_s: must be a scalar"):
        E.fit_equation_error(*args, **{**kw, "soil": dataclasses.replace(scen.soil, k_s=np.ones(3))})
    with pytest.raises(ValueError, match=r"cut_length: expected shape"):
        E.fit_equation_error(*args, **{**kw, "cut_length": data["cut"][:5]})
    with pytest.raises(ValueError, match=r"qd: expected shape"):
        E.fit_equation_error(nominal, data["t"], data["q"], data["qd"][:4], data["qdd"], data["F"], **kw)
    with pytest.raises(ValueError, match="contact is required"):
        E.fit_equation_error(*args, soil=scen.soil, cut_length=data["cut"])
