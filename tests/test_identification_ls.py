"""The dynamic regressor, the base parameters and the least-squares baseline.

Synthetic data are exact: the paper's closed-loop dig is simulated with a
perturbed machine (every inertial and friction parameter scaled by its own
factor in 0.8-1.25) in a soil other than the paper's; the recorded ram forces
then drive the open-loop ``rollout`` (the same RK4 steps), whose states and
cut lengths are the data, and ``qdd`` comes from ``forward_dynamics`` at each
sample with the held ram force and the soil force. The fit is given the
nominal machine ``koivo1996`` and the paper's soil (whose constants it does not
use), and the recovered base parameters are compared with those of the true
machine and soil.

Compile time dominates: all simulations share one compiled ``simulate`` and
one ``rollout`` (same reference length, soil given, traced constants).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax import koivo1996, validate_machine
from exdyn_jax import scenario as sc
from exdyn_jax.dynamics import forward_dynamics, inverse_dynamics
from exdyn_jax.kinematics import tip_position, tip_velocity
from exdyn_jax.rams import ram_lengths, ram_lever_arms
from exdyn_jax.simulation import rollout, simulate
from exdyn_jax.soil import FEESoil, SoilContact, identifiable_products, tip_force
from identification import regressor as R
from identification.least_squares import fit_least_squares, joint_torques, predict_torques, solve_least_squares

N_LINKS = 3


# ----------------------------------------------------------------------------- fixtures


def perturbed(machine, seed=1):
    """Every inertial and friction parameter scaled by a different factor in 0.8-1.25."""
    f = np.random.default_rng(seed).permutation(np.linspace(0.8, 1.25, 18))
    lk, fr = machine.links, machine.friction
    links = dataclasses.replace(
        lk, mass=lk.mass * f[0:3], com_distance=lk.com_distance * f[3:6], com_angle=lk.com_angle * f[6:9],
        inertia_zz=lk.inertia_zz * f[9:12], inertia_xx=lk.inertia_xx * f[9:12], inertia_yy=lk.inertia_yy * f[9:12],
    )
    friction = dataclasses.replace(fr, viscous=fr.viscous * f[12:15], coulomb=fr.coulomb * f[15:18])
    return validate_machine(dataclasses.replace(machine, links=links, friction=friction))


@pytest.fixture(scope="module")
def scen():
    return sc.paper_scenario()


@pytest.fixture(scope="module")
def true_soil(scen):
    """Another soil than the paper's: firmer cutting, less filling resistance,
    a friction term that matters (the paper's N = 1 N makes it vanish)."""
    f = lambda x: np.asarray(x, dtype=np.float64)  # noqa: E731
    return dataclasses.replace(scen.soil, k_s=f(30e3), eps=f(40e3), mu=f(0.4), N=f(2000.0))


@pytest.fixture(scope="module")
def reference(scen):
    return sc.plan_reference(scen)


def record_dig(machine, soil, contact, scen, ref):
    """Exact samples of a closed-loop dig: t, q, qd, qdd, ram forces, cut length."""
    res = simulate(machine, soil, contact, scen.controller, ref, record=True)
    assert not bool(res.summary.diverged)
    dt = ref.t[1] - ref.t[0]
    traj = rollout(machine, ref.q[0], ref.qd[0], res.ram_force, dt, soil, contact)
    q, qd, cut = traj.q[:-1], traj.qd[:-1], traj.cut[:-1]  # state at the start of each hold period
    forces = res.ram_force

    def acc(qq, vv, ff, cc):
        f_tip = tip_force(soil, contact, tip_position(machine, qq), tip_velocity(machine, qq, vv), cc)
        return forward_dynamics(machine, qq, vv, ram_lever_arms(machine, qq) * ff, f_tip=f_tip)

    qdd = jax.jit(jax.vmap(acc))(q, qd, forces, cut)
    out = dict(t=ref.t, q=q, qd=qd, qdd=qdd, F=forces, cut=cut, fill=res.fill)
    return {k: np.asarray(v) for k, v in out.items()}


@pytest.fixture(scope="module")
def dig(true_machine, true_soil, scen, reference):
    return record_dig(true_machine, true_soil, scen.contact, scen, reference)


@pytest.fixture(scope="module")
def shallow_dig(true_machine, true_soil, scen, reference):
    """The same dig in a soil whose slice is thinner (h = 0.3 m instead of 0.5 m)."""
    return record_dig(true_machine, dataclasses.replace(true_soil, h=np.float64(0.3)), scen.contact, scen, reference)


@pytest.fixture(scope="module")
def far_ground(scen):
    """A ground line 10 m below the boom foot: the same motion is a free-air log."""
    return dataclasses.replace(scen.contact, ground_height=np.float64(-10.0))


@pytest.fixture(scope="module")
def air_dig(true_machine, true_soil, scen, reference, far_ground):
    return record_dig(true_machine, true_soil, far_ground, scen, reference)


def sub(data, step, start=0):
    return {k: v[start::step] for k, v in data.items()}


def fit(data, scen, soil=None, contact=None, **kw):
    soil = scen.soil if soil is None else soil
    contact = scen.contact if contact is None else contact
    return fit_least_squares(
        koivo1996(), data["t"], data["q"], data["qd"], data["qdd"], data["F"],
        soil=soil, contact=contact, cut_length=data["cut"], **kw,
    )


# ----------------------------------------------------------------------------- parameters and regressor


def test_inertial_vector_round_trip(nominal, true_machine):
    pi = R.inertial_vector(nominal)
    lk = nominal.links
    expect = np.stack([
        lk.mass, lk.mass * lk.com_distance * np.cos(lk.com_angle), lk.mass * lk.com_distance * np.sin(lk.com_angle),
        lk.inertia_zz + lk.mass * lk.com_distance**2,
    ], axis=1).reshape(-1)
    np.testing.assert_allclose(pi, expect, rtol=1e-15)
    back = R.machine_with_inertial(nominal, pi)
    for a, b in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(nominal)):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
    # and the other way: another machine's parameters land exactly, physically
    pi_true = R.inertial_vector(true_machine)
    moved = validate_machine(R.machine_with_inertial(nominal, pi_true))
    np.testing.assert_allclose(R.inertial_vector(moved), pi_true, rtol=1e-12)
    np.testing.assert_allclose(moved.links.com_angle, true_machine.links.com_angle, rtol=1e-12)
    np.testing.assert_allclose(moved.links.inertia_zz, true_machine.links.inertia_zz, rtol=1e-11)
    theta = R.parameter_vector(true_machine)
    m2 = R.machine_with_parameters(nominal, theta)
    np.testing.assert_allclose(R.parameter_vector(m2), theta, rtol=1e-12)
    assert len(R.parameter_names()) == len(R.PARAMETER_UNITS) == theta.shape[0] == R.N_PARAMETERS == 21


@pytest.mark.slow
def test_regressor_equals_inverse_dynamics(nominal, true_machine, true_soil, scen):
    """Y(nominal kinematics) theta(true) = inverse dynamics of the true machine with
    the true soil force, at random states with the edge in and out of the soil."""
    contact = scen.contact
    q, qd, qdd, cut = R.random_states(nominal, 64, seed=3, soil=true_soil)
    Y = np.asarray(R.regressor_batch(nominal, q, qd, qdd, soil=scen.soil, contact=contact, cut_length=cut))
    assert Y.shape == (64, 3, 21)
    theta = R.parameter_vector(true_machine, true_soil)

    def truth(qq, vv, aa, cc):
        f = tip_force(true_soil, contact, tip_position(true_machine, qq), tip_velocity(true_machine, qq, vv), cc)
        return inverse_dynamics(true_machine, qq, vv, aa, f_tip=f)

    tau = np.asarray(jax.vmap(truth)(q, qd, qdd, cut))
    scale = np.abs(tau).max()
    np.testing.assert_allclose(Y @ theta, tau, rtol=0, atol=1e-9 * scale)
    engaged = np.abs(Y[:, :, R.SOIL]).max(axis=(1, 2)) > 1e-3
    assert 10 < engaged.sum() < 60  # the check covered digging and free-air states
    # the soil part alone is -J^T F_tip
    tau_air = np.asarray(jax.vmap(lambda a, b, c: inverse_dynamics(true_machine, a, b, c))(q, qd, qdd))
    np.testing.assert_allclose(Y[:, :, R.SOIL] @ theta[R.SOIL], tau - tau_air, rtol=0, atol=1e-9 * scale)
    # one sample alone equals its row of the batch; free air has zero soil columns
    k = 5
    one = np.asarray(R.regressor(nominal, q[k], qd[k], qdd[k], soil=scen.soil, contact=contact, cut_length=cut[k]))
    np.testing.assert_allclose(one, Y[k], rtol=1e-13, atol=1e-12)
    air = np.asarray(R.regressor(nominal, q[k], qd[k], qdd[k]))
    np.testing.assert_allclose(air[:, :18], Y[k, :, :18], rtol=1e-13, atol=1e-12)
    assert np.all(air[:, R.SOIL] == 0.0)


def test_regressor_per_sample_soil_matches_separate_batches(nominal, scen):
    q, qd, qdd, cut = R.random_states(nominal, 20, seed=4, soil=scen.soil)
    thin = dataclasses.replace(scen.soil, h=np.float64(0.3))
    h = np.where(np.arange(20) < 10, scen.soil.h, thin.h)
    mixed = dataclasses.replace(scen.soil, h=h)
    Y = np.asarray(R.regressor_batch(nominal, q, qd, qdd, soil=mixed, contact=scen.contact, cut_length=cut))
    Y_a = np.asarray(R.regressor_batch(nominal, q[:10], qd[:10], qdd[:10], soil=scen.soil, contact=scen.contact, cut_length=cut[:10]))
    Y_b = np.asarray(R.regressor_batch(nominal, q[10:], qd[10:], qdd[10:], soil=thin, contact=scen.contact, cut_length=cut[10:]))
    np.testing.assert_allclose(Y, np.concatenate([Y_a, Y_b]), rtol=1e-14, atol=1e-12)
    with pytest.raises(ValueError, match=r"soil: each leaf must be a scalar or have one value per sample \(20,\)"):
        R.regressor_batch(nominal, q, qd, qdd, soil=dataclasses.replace(scen.soil, h=h[:5]), contact=scen.contact, cut_length=cut)


@pytest.mark.slow
def test_regressor_batch_compiles_once_for_every_length_and_soil_form(nominal, scen):
    """One compiled program serves every number of samples and a soil whose
    leaves are shared or per sample (without that, a held-out log of another
    length than the training data pays a compilation of its own for a few
    milliseconds of work), with the same rows
    as one sample at a time; so do the joint torques."""
    q, qd, qdd, cut = R.random_states(nominal, 1500, seed=6, soil=scen.soil)
    forces = np.random.default_rng(6).normal(scale=1e5, size=(1500, 3))
    R.regressor_batch(nominal, q[:7], qd[:7], qdd[:7], soil=scen.soil, contact=scen.contact, cut_length=cut[:7])
    joint_torques(nominal, q[:7], forces[:7])
    before = R._regressor_batch._cache_size()
    from identification.momentum import ram_torque_batch
    torques_before = ram_torque_batch._cache_size()
    h = np.where(np.arange(1500) % 2 == 0, scen.soil.h, 0.3)
    Y = np.asarray(R.regressor_batch(nominal, q, qd, qdd, soil=dataclasses.replace(scen.soil, h=h), contact=scen.contact,
                                     cut_length=cut))  # two chunks, the second padded
    Y_one = np.asarray(R.regressor_batch(nominal, q[:1], qd[:1], qdd[:1], soil=scen.soil, contact=scen.contact, cut_length=cut[:1]))
    tau = joint_torques(nominal, q, forces)
    assert R._regressor_batch._cache_size() == before and ram_torque_batch._cache_size() == torques_before
    assert Y.shape == (1500, 3, 21) and tau.shape == (1500, 3)
    for k in (0, 1, 1023, 1024, 1499):
        soil_k = dataclasses.replace(scen.soil, h=h[k])
        want = np.asarray(R.regressor(nominal, q[k], qd[k], qdd[k], soil=soil_k, contact=scen.contact, cut_length=cut[k]))
        np.testing.assert_allclose(Y[k], want, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(Y_one[0], Y[0])
    gamma = np.asarray(jax.vmap(lambda a: jax.jacfwd(lambda x: ram_lengths(nominal, x))(a).T)(jnp.asarray(q[[0, 1499]])))
    np.testing.assert_allclose(tau[[0, 1499]], np.einsum("nij,nj->ni", gamma, forces[[0, 1499]]), rtol=1e-12)


def test_regressor_input_errors(nominal, scen):
    q, qd, qdd, cut = R.random_states(nominal, 4, soil=scen.soil)
    soil, contact = scen.soil, scen.contact
    with pytest.raises(ValueError, match=r"qd: expected shape \(4, 3\)"):
        R.regressor_batch(nominal, q, qd[:3], qdd)
    bad = qdd.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"qdd\[2, 1\]: must be finite"):
        R.regressor_batch(nominal, q, qd, bad)
    with pytest.raises(ValueError, match="contact is required"):
        R.regressor_batch(nominal, q, qd, qdd, soil=soil, cut_length=cut)
    with pytest.raises(ValueError, match="cut_length is required"):
        R.regressor_batch(nominal, q, qd, qdd, soil=soil, contact=contact)
    with pytest.raises(ValueError, match=r"cut_length: expected shape \(4,\)"):
        R.regressor_batch(nominal, q, qd, qdd, soil=soil, contact=contact, cut_length=cut[:2])
    with pytest.raises(ValueError, match=r"cut_length\[0\]: must be finite and >= 0"):
        R.regressor_batch(nominal, q, qd, qdd, soil=soil, contact=contact, cut_length=-cut)
    with pytest.raises(ValueError, match="contact.payload=True is not supported"):
        R.regressor_batch(nominal, q, qd, qdd, soil=soil, contact=SoilContact(payload=True), cut_length=cut)
    fee = FEESoil(*(np.float64(v) for v in (0.5, 1e3, 0.3, 0.0, 0.0, 0.8, 0.61, 0.5, 0.58, 1800.0, 0.1)))
    with pytest.raises(TypeError, match="soil: the regressor is linear only in the Alekseeva constants.*fee soil"):
        R.regressor(nominal, q[0], qd[0], qdd[0], soil=fee, contact=contact, cut_length=cut[0])


@pytest.mark.slow
def test_cut_length_from_motion_is_second_order(nominal, scen):
    """On a smooth motion through the ground line the trapezoidal cut length
    converges as dt^2 to the integral of the simulator's cut rate."""
    from exdyn_jax.kinematics import inverse_kinematics

    q_mid = np.asarray(inverse_kinematics(nominal, 5.5, float(scen.contact.ground_height) - 0.1, -2.0))
    amp, omega = np.array([0.06, 0.15, 0.4]), np.array([2.0, 3.0, 5.0])

    def motion(n):
        t = np.linspace(0.0, 2.0, n)
        return t, q_mid + amp * np.sin(omega * t[:, None]), amp * omega * np.cos(omega * t[:, None])

    def final_cut(n):
        return R.cut_length_from_motion(nominal, scen.contact, *motion(n))[-1]

    exact = final_cut(64001)
    err = [abs(final_cut(n) - exact) for n in (1001, 2001, 4001)]
    assert exact > 0.5  # the edge cut through the soil
    assert err[0] < 1e-4
    assert 3.0 < err[0] / err[1] < 5.0 and 3.0 < err[1] / err[2] < 5.0


@pytest.mark.slow
def test_cut_length_from_motion_follows_the_simulator(dig, nominal, scen):
    """Through the drag the recorded motion integrates to the simulator's cut
    length. (Where the edge nearly stops in the soil, at the end of the drag,
    the simulator's 1 ms RK4 chatters - the regularised soil force is stiff
    there - and sampled rates no longer describe the steps.)"""
    cut = R.cut_length_from_motion(nominal, scen.contact, dig["t"], dig["q"], dig["qd"])
    drag = dig["t"] <= 3.1
    assert dig["cut"][drag].max() > 1.5  # the bucket filled
    assert np.abs(cut - dig["cut"])[drag].max() < 1e-3


# ----------------------------------------------------------------------------- base parameters


def test_structural_base_parameters_count_and_names(nominal, scen):
    """Planar chain, n = 3 revolute joints, horizontal axes (gravity in the plane):
    3 n inertial base parameters (each link's mass folds into the link inboard,
    the boom's has no effect), 2 n friction coefficients, and 2 soil combinations
    for one slice b h (k_p mu N only adds to k_p k_s b h)."""
    a2, a3 = (float(x) for x in nominal.links.length[:2])
    base = R.structural_base_parameters(nominal, soil=scen.soil, contact=scen.contact)
    assert base.count == base.rank == 3 * N_LINKS + 2 * N_LINKS + 2 == 17
    air = R.structural_base_parameters(nominal)
    assert air.count == air.rank == 3 * N_LINKS + 2 * N_LINKS == 15

    # cross-check with the rank of the column-scaled stacked regressor
    q, qd, qdd, cut = R.random_states(nominal, 300, seed=7, soil=scen.soil)
    Y = R.stacked_regressor(nominal, q, qd, qdd, soil=scen.soil, contact=scen.contact, cut_length=cut)
    norms = np.linalg.norm(Y, axis=0)
    nonzero = norms > 1e-9 * norms.max()
    assert np.linalg.matrix_rank(Y[:, nonzero] / norms[nonzero], tol=1e-8) == 17
    assert list(np.flatnonzero(~nonzero)) == [0]  # the boom's mass m2

    bh = float(scen.soil.b * scen.soil.h)
    g = lambda x: f"{x:.6g}"  # noqa: E731
    expected = [
        f"m2 x2 + {g(a2)} m3 + {g(a2)} m4", "m2 y2", f"I2 + {g(a2**2)} m3 + {g(a2**2)} m4",
        f"m3 x3 + {g(a3)} m4", "m3 y3", f"I3 + {g(a3**2)} m4",
        "m4 x4", "m4 y4", "I4",
        "viscous2", "viscous3", "viscous4", "coulomb2", "coulomb3", "coulomb4",
        f"k_p k_s + {g(1 / bh)} k_p mu N", "k_p eps",
    ]
    assert list(base.names) == expected
    assert base.negligible == (0,)
    names = R.parameter_names()
    assert [names[j] for j in base.dependent] == ["m3", "m4", "k_p mu N"]
    # the fold-in coefficients are the link lengths, exactly
    B = base.matrix()
    row = {n: i for i, n in enumerate(base.names)}
    col = {n: j for j, n in enumerate(names)}
    np.testing.assert_allclose(B[row[expected[0]], [col["m3"], col["m4"]]], [a2, a2], rtol=1e-9)
    np.testing.assert_allclose(B[row[expected[2]], [col["m3"], col["m4"]]], [a2**2, a2**2], rtol=1e-9)
    np.testing.assert_allclose(B[row[expected[3]], col["m4"]], a3, rtol=1e-9)
    np.testing.assert_allclose(B[row[expected[5]], col["m4"]], a3**2, rtol=1e-9)
    np.testing.assert_allclose(B[row[expected[15]], col["k_p mu N"]], 1 / bh, rtol=1e-9)
    # Y theta = Y_b beta for any theta
    theta = np.random.default_rng(0).normal(size=21)
    np.testing.assert_allclose(base.base_columns(Y) @ base.project(theta), Y @ theta, rtol=0, atol=1e-9 * np.abs(Y @ theta).max())


def test_find_base_parameters_folds_a_small_proportional_column():
    """A column whose nominal magnitude says 'negligible' but which is
    proportional to a kept one is folded, not dropped (the parameter may be far
    larger than its nominal value)."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 50))
    Y = np.stack([a, b, 1e-9 * a, np.zeros(50), 1e-30 * rng.normal(size=50)], axis=1)
    base = R.find_base_parameters(Y, magnitudes=[1, 1, 1e-6, 1, 1], names=list("abcde"), order=None)
    assert base.independent == (0, 1)
    assert base.dependent == (2,)
    assert base.negligible == (3, 4)
    assert base.names[0] == "a + 1e-09 c"


# ----------------------------------------------------------------------------- least squares, exact data


def test_noise_free_dig_recovers_base_parameters(dig, true_machine, true_soil, scen, nominal):
    data = sub(dig, 5)
    out = fit(data, scen)
    structural = R.structural_base_parameters(nominal, soil=scen.soil, contact=scen.contact)
    assert out.base.names == structural.names
    np.testing.assert_allclose(out.base.matrix(), structural.matrix(), rtol=1e-8, atol=1e-10)
    theta = R.parameter_vector(true_machine, true_soil)
    assert out.relative_error(theta).max() < 1e-6
    # the soil: the cutting-plus-friction force per unit slice area and k_p eps
    p = identifiable_products(true_soil)
    bh = float(true_soil.b * true_soil.h)
    (name_c, (est_c, _)), (name_e, (est_e, _)) = out.soil.items()
    assert name_c.startswith("k_p k_s + ") and name_e == "k_p eps"
    assert abs(est_c - (p["k_p_k_s"] + p["k_p_mu_N"] / bh)) < 1e-6 * est_c
    assert abs(est_e - p["k_p_eps"]) < 1e-6 * est_e
    assert any(s.startswith("k_p mu N: not identifiable on its own") for s in out.undetermined)
    assert any(s.startswith("m3: not identifiable on its own") for s in out.undetermined)
    assert any(s.startswith("m2: not determined") for s in out.undetermined)
    assert np.all(out.std_error < 1e-6 * np.abs(out.estimate))  # exact data: tiny errors
    assert out.undetermined_directions.shape == (0, 17)
    assert 1 <= out.condition_number < 1e3
    # held-out samples (between the fitted ones) are predicted exactly
    held = sub(dig, 5, start=2)
    pred = predict_torques(out, nominal, held["q"], held["qd"], held["qdd"], soil=scen.soil, contact=scen.contact, cut_length=held["cut"])
    tau = joint_torques(nominal, held["q"], held["F"])
    np.testing.assert_allclose(pred, tau, rtol=0, atol=1e-8 * np.abs(tau).max())
    summary = out.as_dict()
    assert summary["base_parameters"][0]["name"] == out.names[0] and len(summary["undetermined"]) == len(out.undetermined)


def test_two_slice_thicknesses_identify_all_three_soil_products(dig, shallow_dig, true_machine, true_soil, scen):
    a, b = sub(dig, 10), sub(shallow_dig, 10)
    n_a = a["t"].shape[0]
    both = {k: np.concatenate([a[k], b[k]]) for k in a}
    both["t"] = np.concatenate([a["t"], a["t"][-1] + 0.01 + b["t"] - b["t"][0]])
    h = np.where(np.arange(both["t"].shape[0]) < n_a, true_soil.h, 0.3)
    soil = dataclasses.replace(scen.soil, h=h)
    out = fit(both, scen, soil=soil)
    assert out.base.count == 18
    assert [n for n in out.names if n.startswith("k_p")] == list(R.SOIL_NAMES)
    p = identifiable_products(true_soil)
    truth = {"k_p k_s": p["k_p_k_s"], "k_p mu N": p["k_p_mu_N"], "k_p eps": p["k_p_eps"]}
    for name, (est, err) in out.soil.items():
        assert abs(est - truth[name]) < 1e-6 * truth[name], name
    theta = R.parameter_vector(true_machine, true_soil)
    assert out.relative_error(theta).max() < 1e-6


def test_free_air_log_cannot_determine_the_soil(air_dig, true_machine, true_soil, scen, far_ground):
    data = sub(air_dig, 5)
    out = fit(data, scen, contact=far_ground)
    assert out.base.count == 15
    assert out.soil == {}
    soil_cols = set(range(R.SOIL.start, R.SOIL.stop))
    assert soil_cols <= set(out.base.negligible)
    statement = out.undetermined[0]
    assert "does not engage the soil" in statement and all(n in statement for n in R.SOIL_NAMES)
    theta = R.parameter_vector(true_machine, true_soil)
    assert out.relative_error(theta).max() < 1e-6  # the machine is still recovered


# ----------------------------------------------------------------------------- noise


def torque_noise(data, machine, rel):
    """Per-joint noise std (N m): ``rel`` times each joint's RMS torque."""
    tau = joint_torques(machine, data["q"], data["F"])
    return rel * np.sqrt(np.mean(tau**2, axis=0))


def noisy(data, machine, sigma, key):
    """Ram forces whose joint torques carry Gaussian noise of std ``sigma`` ``(3,)``."""
    tau = joint_torques(machine, data["q"], data["F"])
    noise = np.asarray(jax.random.normal(key, tau.shape, dtype=jnp.float64)) * sigma
    levers = np.asarray(jax.vmap(lambda qq: ram_lever_arms(machine, qq))(data["q"]))
    return data["F"] + noise / levers


@pytest.mark.slow
def test_noisy_torques_estimates_inside_three_sigma(dig, true_machine, true_soil, scen, nominal):
    theta = R.parameter_vector(true_machine, true_soil)
    data = sub(dig, 2)
    sigma = torque_noise(dig, nominal, 0.005)
    forces = noisy(data, nominal, sigma, jax.random.PRNGKey(0))
    out = fit(dict(data, F=forces), scen, weights=1 / sigma)
    truth = out.base.project(theta)
    z = (out.estimate - truth) / out.std_error
    assert np.all(np.abs(z) < 3), dict(zip(out.names, z))
    assert 0.9 < out.residual_variance < 1.1  # weights 1 / sigma: unit variance
    assert np.all(np.abs(out.correlation) <= 1 + 1e-12)
    np.testing.assert_allclose(np.diag(out.correlation), 1.0, rtol=1e-12)


@pytest.mark.slow
def test_standard_errors_calibrated_and_shrink_like_one_over_root_n(dig, true_machine, true_soil, scen, nominal):
    theta = R.parameter_vector(true_machine, true_soil)
    coarse, fine = sub(dig, 8), sub(dig, 2)  # 4x the samples over the same dig
    sigma = torque_noise(dig, nominal, 0.005)
    z, errors = [], {}
    for k in range(24):
        out = fit(dict(coarse, F=noisy(coarse, nominal, sigma, jax.random.PRNGKey(100 + k))), scen, weights=1 / sigma)
        z.append((out.estimate - out.base.project(theta)) / out.std_error)
        errors["coarse"] = out.std_error
    z = np.asarray(z)  # (draws, 17)
    assert np.mean(np.abs(z) < 3) > 0.98
    spread = z.std(axis=0)
    assert np.all((spread > 0.5) & (spread < 1.6)), spread  # 24 draws: the std of z is about 1 +- 0.15
    assert 0.85 < np.sqrt(np.mean(z**2)) < 1.15  # over all 408: +- 0.035
    errors["fine"] = fit(dict(fine, F=noisy(fine, nominal, sigma, jax.random.PRNGKey(7))), scen, weights=1 / sigma).std_error
    ratio = errors["coarse"] / errors["fine"]
    np.testing.assert_allclose(ratio, np.sqrt(fine["t"].size / coarse["t"].size), rtol=0.1)


# ----------------------------------------------------------------------------- solver and inputs


def test_solver_reports_undetermined_direction():
    rng = np.random.default_rng(2)
    a, b, c = rng.normal(size=(3, 200))
    W = np.stack([a, b, a + 1e-12 * c], axis=1)  # columns 0 and 2 agree to 1e-12
    y = W @ np.array([1.0, 2.0, 3.0]) + 1e-3 * rng.normal(size=200)
    sol = solve_least_squares(W, y, rtol=1e-8)
    assert sol.null_directions.shape == (1, 3)
    np.testing.assert_allclose(np.abs(sol.null_directions[0]), [2**-0.5, 0, 2**-0.5], atol=1e-6)
    assert np.isnan(sol.estimate[0]) and np.isnan(sol.estimate[2]) and np.isinf(sol.std_error[[0, 2]]).all()
    assert abs(sol.estimate[1] - 2.0) < 5 * sol.std_error[1]
    assert sol.condition_number > 1e11


def test_fit_input_errors(dig, scen):
    d = sub(dig, 50)
    with pytest.raises(ValueError, match=r"t\[3\]: time must be strictly increasing"):
        t = d["t"].copy()
        t[3] = t[2]
        fit(dict(d, t=t), scen)
    with pytest.raises(ValueError, match=r"ram_forces: expected shape"):
        fit(dict(d, F=d["F"][:, :2]), scen)
    with pytest.raises(ValueError, match=r"weights\[0, 1\]: must be positive"):
        fit(d, scen, weights=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"weights: expected shape \(3,\) or"):
        fit(d, scen, weights=np.ones(4))
