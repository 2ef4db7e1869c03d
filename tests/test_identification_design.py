"""Experiment design (identification/design.py): the exciting trajectory, its
limits, the gradient of its cost, and least squares along it."""

import csv
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from exdyn_jax.dynamics import inverse_dynamics
from exdyn_jax.rams import ram_force_limits, ram_forces_for_torques, ram_lengths
from identification import design as D
from identification.least_squares import fit_least_squares
from identification.regressor import (
    parameter_vector,
    stacked_regressor,
    structural_base_parameters,
)

# 101 samples: small, yet 303 rows for 15 columns. Every design in this file
# uses these sizes and step count, so the optimiser compiles once.
DURATION, RATE, K, STEPS = 4.0, 25.0, 4, 150
SIZES = {"duration": DURATION, "sample_rate": RATE, "n_harmonics": K, "steps": STEPS, "start_at_rest": False}


def _sinusoid(machine, k=K, period=DURATION):
    """Every joint on one sine at the base frequency, 30 % of its half-range
    around the middle of its range: the plain excitation to beat."""
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    a = np.zeros((3, k))
    a[:, 0] = 0.3 * 0.5 * (hi - lo)
    return D.FourierTrajectory(q0=0.5 * (lo + hi), a=a, b=np.zeros((3, k)), period=period)


@pytest.fixture(scope="module")
def from_sinusoid(machine):
    return D.design_excitation(machine, initial=_sinusoid(machine), **SIZES)


@jax.jit
def _forces(machine, q, qd, qdd):
    tau = jax.vmap(lambda a, b, c: inverse_dynamics(machine, a, b, c))(q, qd, qdd)
    return jax.vmap(lambda a, t: ram_forces_for_torques(machine, a, t))(q, tau)


def _independent_forces(machine, q, qd, qdd):
    """Free-air ram forces by the simulator's own inverse dynamics and Gamma^-1."""
    return np.asarray(_forces(machine, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)))


def _condition_number(machine, base, traj, t):
    """Condition number of the unit-column base regressor, by the regressor
    module and numpy (independently of the design's own code path)."""
    q, qd, qdd = (np.asarray(x) for x in D.evaluate_trajectory(traj, t))
    Yb = base.base_columns(stacked_regressor(machine, q, qd, qdd))
    s = np.linalg.svd(Yb / np.linalg.norm(Yb, axis=0), compute_uv=False)
    return s[0] / s[-1]


def test_trajectory_derivatives_and_rest():
    rng = np.random.default_rng(3)
    traj = D.FourierTrajectory(q0=rng.normal(size=3), a=rng.normal(size=(3, 5)), b=rng.normal(size=(3, 5)), period=2.5)
    t = jnp.linspace(0.0, 5.0, 37)
    q, qd, qdd = D.evaluate_trajectory(traj, t)
    one = lambda s: D.evaluate_trajectory(traj, jnp.atleast_1d(s))[0][0]
    np.testing.assert_allclose(qd, jax.jit(jax.vmap(jax.jacfwd(one)))(t), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(qdd, jax.jit(jax.vmap(jax.jacfwd(jax.jacfwd(one))))(t), rtol=1e-12, atol=1e-11)
    # periodic: the state at t = 2 periods equals the state at 0
    ends = [np.asarray(x)[[0, -1]] for x in (q, qd, qdd)]
    for x in ends:
        np.testing.assert_allclose(x[0], x[1], atol=1e-12)
    rest = D.rest_constrained(traj)
    _, qd_r, qdd_r = D.evaluate_trajectory(rest, jnp.array([0.0, 2.5, 5.0]))
    np.testing.assert_allclose(qd_r, 0.0, atol=1e-12)
    np.testing.assert_allclose(qdd_r, 0.0, atol=1e-11)
    np.testing.assert_array_equal(np.asarray(rest.a)[:, 1:], traj.a[:, 1:])  # only the first harmonic moves


@pytest.mark.slow
def test_design_beats_start_and_sinusoid(machine, from_sinusoid):
    d = from_sinusoid
    base = structural_base_parameters(machine)
    cond_sine = _condition_number(machine, base, _sinusoid(machine), d.t)
    assert d.condition_number_start == pytest.approx(cond_sine, rel=1e-9)
    assert cond_sine > 100.0  # one frequency for every joint barely separates the columns
    assert d.condition_number * 3.0 <= d.condition_number_start
    assert d.condition_number < 10.0
    # the reported number is the one of the stored trajectory
    assert _condition_number(machine, base, d.trajectory, d.t) == pytest.approx(d.condition_number, rel=1e-9)
    assert d.base.count == 15 and len(d.singular_values) == 15
    assert len(d.loss_history) == STEPS and 0 <= d.best_step < STEPS
    q, _, qdd = (np.asarray(x) for x in D.evaluate_trajectory(d.trajectory, d.t))
    np.testing.assert_allclose(d.q, q, atol=1e-12)
    np.testing.assert_allclose(d.qdd, qdd, atol=1e-12)


def test_design_inside_every_limit(machine, from_sinusoid):
    d = from_sinusoid
    assert D.check_design(d) is d
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    assert np.all(d.q >= lo) and np.all(d.q <= hi)
    L = np.asarray(jax.vmap(lambda qq: ram_lengths(machine, qq))(jnp.asarray(d.q)))
    np.testing.assert_allclose(d.ram_lengths, L, rtol=1e-12)
    assert np.all(L >= np.asarray(machine.rams.length_min)) and np.all(L <= np.asarray(machine.rams.length_max))
    F = _independent_forces(machine, d.q, d.qd, d.qdd)
    np.testing.assert_allclose(d.ram_forces, F, rtol=1e-9, atol=1e-6 * np.abs(F).max())
    f_lo, f_hi = (np.asarray(x) for x in ram_force_limits(machine))
    assert np.all(F >= f_lo) and np.all(F <= f_hi)
    for g in ("joint", "stroke", "force"):
        assert np.all(d.worst_margin[g] >= 0.0), g
    assert np.all(np.isnan(d.worst_margin["speed"]))  # no speed limit was asked for
    # the margin is soft, but the optimiser may only nibble at it
    assert min(d.worst_margin[g].min() for g in ("joint", "stroke", "force")) > 0.5 * d.options["margin"]


def test_least_squares_recovers_free_air_base_parameters(machine, from_sinusoid):
    d = from_sinusoid
    F = _independent_forces(machine, d.q, d.qd, d.qdd)
    ls = fit_least_squares(machine, d.t, d.q, d.qd, d.qdd, F)
    assert ls.names == d.base.names
    truth = d.base.project(parameter_vector(machine))
    np.testing.assert_allclose(ls.estimate, truth, rtol=1e-7)
    # the design conditions the very matrix the fit solves
    assert ls.condition_number == pytest.approx(d.condition_number, rel=1e-6)


@pytest.mark.slow
def test_cost_gradient(machine):
    t = D.sample_times(2.0, 6.0)  # 13 samples
    base = structural_base_parameters(machine)
    # margin 0.45: a joint that leaves mid-range enters the penalty band, so
    # the gradient of the hinge is checked along with that of log cond
    problem = D.excitation_problem(machine, t, base, margin=0.45, rest=True)
    rng = np.random.default_rng(7)
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    q0, a, b = 0.5 * (lo + hi), 0.03 * rng.normal(size=(3, 3)), 0.03 * rng.normal(size=(3, 3))
    q = np.asarray(D.evaluate_trajectory(D.rest_constrained(D.FourierTrajectory(q0, a, b, period=2.0)), t)[0])
    assert (np.minimum(q - lo, hi - q) / (hi - lo)).min() < 0.45
    fn = jax.jit(lambda q0, a, b: D.design_loss(problem, D.FourierTrajectory(q0, a, b, period=2.0)))
    assert np.isfinite(float(fn(q0, a, b)))
    check_grads(fn, (q0, a, b), order=1, modes=("rev",), eps=1e-5, rtol=1e-5)


def test_random_starts_speed_limit_and_files(machine, tmp_path):
    d = D.design_excitation(machine, speed_limit=0.5, n_starts=2, seed=1, **SIZES)
    assert d.start_index in (0, 1)
    assert d.condition_number < d.condition_number_start
    assert np.all(np.abs(d.qd) <= 0.5)
    assert np.all(d.worst_margin["speed"] >= 0.0)
    assert np.abs(d.qd).max() > 0.25  # the limit is met, not avoided by standing still
    paths = D.write_excitation(d, tmp_path / "out")
    assert sorted(paths) == ["csv", "json", "path", "png"]
    # the edge path is the waypoint file of `exdyn dig --waypoints`, and its inverse kinematics gives the design back
    from exdyn_jax.kinematics import inverse_kinematics_unchecked
    from exdyn_jax.reference import load_path_csv

    load_path_csv(paths["path"])
    wp = np.loadtxt(paths["path"], delimiter=",", skiprows=1)
    q_back = np.asarray(jax.vmap(lambda x, z, p: inverse_kinematics_unchecked(machine, x, z, p))(wp[:, 1], wp[:, 2], wp[:, 3]))
    np.testing.assert_allclose(q_back, d.q, atol=1e-9)
    with open(paths["csv"], newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == D.CSV_COLUMNS
    data = np.array(rows[1:], dtype=float)
    assert data.shape == (101, 16)
    np.testing.assert_array_equal(data[:, 0], d.t)
    np.testing.assert_array_equal(data[:, 1:4], d.q)
    np.testing.assert_array_equal(data[:, 13:16], d.ram_forces)
    info = json.loads(paths["json"].read_text())
    assert info["condition_number"] == pytest.approx(d.condition_number)
    assert info["condition_number_start"] == pytest.approx(d.condition_number_start)
    assert info["options"]["speed_limit"] == [0.5, 0.5, 0.5]
    assert set(info["worst_margin"]) == {"joint", "stroke", "force", "speed"}
    assert paths["png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.endswith(".tmp")]

    # a trajectory pushed past the boom ram's push limit is refused, naming time and ram
    F = d.ram_forces.copy()
    F[7, 0] = 1.01 * float(machine.rams.force_push[0])
    bad = dataclasses.replace(d, ram_forces=F)
    with pytest.raises(D.ExcitationError, match=rf"t = {d.t[7]:.4f} s the force of the boom ram is .*push limit"):
        D.check_design(bad)
    with pytest.raises(D.ExcitationError):
        D.write_excitation(bad, tmp_path / "bad")
    q = d.q.copy()
    q[3, 2] = float(machine.joints.lower[2]) - 0.01
    with pytest.raises(D.ExcitationError, match=r"the angle theta4 is .*lower limit"):
        D.check_design(dataclasses.replace(d, q=q))


@pytest.mark.parametrize(
    "options, name",
    [
        ({"duration": -1.0}, "duration"),
        ({"sample_rate": 0.0}, "sample_rate"),
        ({"n_harmonics": 0}, "n_harmonics"),
        ({"n_harmonics": 1}, "n_harmonics"),  # start_at_rest needs two
        ({"steps": 0}, "steps"),
        ({"margin": 0.5}, "margin"),
        ({"margin": -0.1}, "margin"),
        ({"period": 3.0}, "period"),  # 10 s is not a whole number of 3 s periods
        ({"speed_limit": -1.0}, "speed_limit"),
        ({"speed_limit": [1.0, 1.0]}, "speed_limit"),
        ({"n_starts": 0}, "n_starts"),
        ({"learning_rate": float("nan")}, "learning_rate"),
        ({"penalty_weight": 0.0}, "penalty_weight"),
        ({"duration": 0.1, "sample_rate": 20.0}, "duration, sample_rate"),
    ],
)
def test_bad_options_name_the_option(machine, options, name):
    with pytest.raises(ValueError, match=rf"^{name}:"):
        D.design_excitation(machine, **options)


def test_bad_initial_is_refused(machine):
    hi = np.asarray(machine.joints.upper)
    outside = dataclasses.replace(_sinusoid(machine), q0=hi)  # oscillates about the upper limits
    with pytest.raises(ValueError, match="^initial:.*leaves the limits"):
        D.design_excitation(machine, initial=outside, **SIZES)
    with pytest.raises(ValueError, match="^initial:.*n_harmonics"):
        D.design_excitation(machine, initial=_sinusoid(machine, k=3), **SIZES)
    with pytest.raises(ValueError, match="^initial:.*period"):
        D.design_excitation(machine, initial=_sinusoid(machine, period=2.0), **SIZES)
