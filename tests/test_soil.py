"""Tests of the Alekseeva soil model (exdyn_jax.soil), float64."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from exdyn_jax.dynamics import gravity_torques
from exdyn_jax.kinematics import inverse_kinematics, tip_jacobian, tip_position, tip_velocity
from exdyn_jax.soil import (
    AlekseevaSoil,
    SoilContact,
    bucket_fill,
    cut_length_rate,
    digging_angle,
    engagement,
    force_components,
    identifiable_products,
    load_torques,
    payload_mass,
    resistance_magnitude,
    silty_clay_1996,
    soil_force,
    soil_joint_torques,
    soil_volume,
    tip_force,
)

# finite-difference step of check_grads: the default 1e-4 is too coarse for the sharp (50 /m) smooth
# switch seen through 8 m of lever arm (the tip moves 0.8 mm per 1e-4 rad)
EPS = 1e-6

GROUND = -1.0  # the tests place the ground line here explicitly
SMOOTH = SoilContact(ground_height=GROUND)
HARD = SoilContact(ground_height=GROUND, mode="hard")


@pytest.fixture(scope="module")
def soil():
    return silty_clay_1996()


@pytest.fixture(scope="module")
def dig_state(machine):
    """A pose with the edge 2 cm below the default ground line (inside the smooth
    switch, so every derivative is exercised) and a digging velocity."""
    q = np.asarray(inverse_kinematics(machine, 5.5, -1.02, -2.0))
    qd = np.array([0.05, 0.30, 0.50])
    return q, qd, 0.8


def _paper_eq47(F_t, F_n, theta_dg):
    """Eq. (47) as printed, planar part (x0, z0)."""
    return np.array(
        [
            F_t * math.cos(theta_dg) - F_n * math.sin(theta_dg),
            F_t * math.sin(theta_dg) + F_n * math.cos(theta_dg),
        ]
    )


def _paper_eq20(machine, q, F_t, F_n, theta_dg):
    """The paper's printed eq. (20) rows 2-4 (F_load)."""
    a2, a3, a4 = np.asarray(machine.links.length)
    th2, th23, th234 = np.cumsum(q)
    th_b = th234 - math.pi - theta_dg
    return np.array(
        [
            a2 * (F_t * math.sin(th2 - theta_dg) - F_n * math.cos(th2 - theta_dg)),
            a3 * (F_t * math.sin(th23 - theta_dg) - F_n * math.cos(th23 - theta_dg)),
            a4 * (-F_t * math.sin(th_b) + F_n * math.cos(th_b)),
        ]
    )


# ----------------------------------------------------------------------------- constants and eq. (86)


def test_preset_values_exact(soil):
    want = dict(
        k_p=1.0005, k_s=5500.0, b=0.61, h=0.5, mu=0.1, N=1.0, eps=55000.0, V_b=0.58,
        density=1921.8, direction_offset=0.1,
    )
    assert {f.name for f in dataclasses.fields(AlekseevaSoil)} == set(want)
    for name, value in want.items():
        assert float(getattr(soil, name)) == value, name


def test_contact_defaults_and_static_fields():
    c = SoilContact()
    assert c.mode == "smooth" and c.payload is False
    assert float(c.ground_height) == -1.5  # the default dig plan's ground line
    leaves, treedef = jax.tree_util.tree_flatten(c)
    assert len(leaves) == 3  # ground_height, sharpness, velocity_scale; mode/payload static
    with pytest.raises(ValueError, match="mode"):
        engagement(SoilContact(mode="soft"), 0.0)


@pytest.mark.parametrize("L", [0.0, 0.4, 1.2, 3.0])
def test_eq86_hand_computation(soil, L):
    k_p, k_s, b, h, mu, N, eps, V_b = 1.0005, 5500.0, 0.61, 0.5, 0.1, 1.0, 55000.0, 0.58
    V_s = min(b * h * L, V_b)
    want = k_p * (k_s * b * h + mu * N + eps * (1 + V_s / V_b) * b * h * L)
    got = resistance_magnitude(soil, L, HARD)
    assert float(got) == pytest.approx(want, rel=1e-14)
    # smooth mode only differs through the (smooth) volume cap, which is tiny away from the kink
    if L in (0.0, 0.4, 3.0):
        assert float(resistance_magnitude(soil, L, SMOOTH)) == pytest.approx(want, rel=1e-12)
    # literal numbers for one case: 1.0005 * (1677.5 + 0.1 + 55000 * (1 + 0.366/0.58) * 0.366)
    if L == 1.2:
        assert want == pytest.approx(1.0005 * (1677.6 + 55000 * (1 + 0.366 / 0.58) * 0.366), rel=1e-14)


def test_identifiable_products(soil):
    p = identifiable_products(soil)
    assert set(p) == {"k_p_k_s", "k_p_mu_N", "k_p_eps"}
    assert float(p["k_p_k_s"]) == pytest.approx(1.0005 * 5500)
    assert float(p["k_p_mu_N"]) == pytest.approx(1.0005 * 0.1)
    assert float(p["k_p_eps"]) == pytest.approx(1.0005 * 55000)
    # F_r depends on the soil only through these products (b, h, V_b fixed)
    other = dataclasses.replace(soil, k_p=2.0 * soil.k_p, k_s=soil.k_s / 2, N=soil.N / 2, eps=soil.eps / 2)
    for L in (0.3, 1.5, 2.5):
        assert float(resistance_magnitude(other, L, SMOOTH)) == pytest.approx(
            float(resistance_magnitude(soil, L, SMOOTH)), rel=1e-13
        )


# ----------------------------------------------------------------------------- volume, fill, payload


def test_volume_cap(soil):
    bh = 0.61 * 0.5
    full = 0.58 / bh
    assert float(soil_volume(soil, 0.5, HARD)) == pytest.approx(bh * 0.5, rel=1e-15)
    assert float(soil_volume(soil, 5.0, HARD)) == 0.58
    assert float(bucket_fill(soil, 5.0, HARD)) == 1.0
    L = jnp.linspace(0.0, 2 * full, 201)
    exact = np.minimum(bh * np.asarray(L), 0.58)
    prev = None
    for k in (10.0, 50.0, 500.0, 5000.0):
        c = SoilContact(ground_height=GROUND, sharpness=k)
        v = np.asarray(jax.vmap(lambda x: soil_volume(soil, x, c))(L))
        assert np.all(v <= exact + 1e-15)  # smooth min is below the exact min
        err = np.max(exact - v)
        assert err <= bh * math.log(2) / k * (1 + 1e-12)  # bounded by ln2/k of cut length
        assert np.all(np.diff(v) >= -1e-15)  # monotone
        if prev is not None:
            assert err < prev
        prev = err
        fill = np.asarray(jax.vmap(lambda x: bucket_fill(soil, x, c))(L))
        # the log-sum-exp min is off by exp(-k * full) / k at both ends (1e-10 at k = 10, 0 at k >= 50)
        tail = math.exp(-k * full) / k / full * 2
        assert np.all(fill <= 1.0) and fill[-1] == pytest.approx(1.0, abs=tail + 1e-15)
        assert abs(v[0]) <= bh * math.exp(-k * full) / k * (1 + 1e-9)


def test_payload(soil, machine):
    assert float(payload_mass(soil, SMOOTH, 1.0)) == 0.0
    on = SoilContact(ground_height=GROUND, mode="hard", payload=True)
    assert float(payload_mass(soil, on, 1.0)) == pytest.approx(1921.8 * 0.61 * 0.5 * 1.0)
    assert float(payload_mass(soil, on, 10.0)) == pytest.approx(1921.8 * 0.58)
    # feeds the dynamics: a full bucket adds gravity torque, and is differentiable
    q = np.asarray(inverse_kinematics(machine, 5.0, -1.5, -2.0))
    m = payload_mass(soil, dataclasses.replace(SMOOTH, payload=True), 10.0)
    assert np.all(np.abs(gravity_torques(machine, q, payload_mass=m) - gravity_torques(machine, q)) > 1.0)
    dm = jax.grad(lambda L: payload_mass(soil, dataclasses.replace(SMOOTH, payload=True), L))(1.0)
    assert float(dm) == pytest.approx(1921.8 * 0.61 * 0.5, rel=1e-9)


# ----------------------------------------------------------------------------- engagement and cut length


def test_engagement_smooth_tends_to_hard():
    z = jnp.concatenate([jnp.linspace(-3.0, -1.01, 50), jnp.linspace(-0.99, 1.0, 50)])
    hard = np.asarray(engagement(HARD, z))
    np.testing.assert_array_equal(hard, (np.asarray(z) < -1.0).astype(float))
    assert float(engagement(HARD, -1.0)) == 0.0  # on the line: not below it
    assert float(engagement(SMOOTH, -1.0)) == 0.5
    errs = []
    for k in (10.0, 100.0, 1000.0, 1e4):
        e = np.asarray(engagement(SoilContact(ground_height=GROUND, sharpness=k), z))
        assert np.all((e >= 0) & (e <= 1))
        errs.append(np.max(np.abs(e - hard)))
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-40


def test_cut_length_rate():
    # engaged, moving either way horizontally: rate = |xdot|
    assert float(cut_length_rate(HARD, -1.5, -0.7)) == pytest.approx(0.7, rel=1e-15)
    assert float(cut_length_rate(HARD, -1.5, 0.7)) == pytest.approx(0.7, rel=1e-15)
    assert float(cut_length_rate(HARD, -0.5, 0.7)) == 0.0
    deep = -1.0 - 1.0  # 1 m below: smooth engagement is 1 to rounding
    vs = float(SMOOTH.velocity_scale)
    assert float(cut_length_rate(SMOOTH, deep, -0.7)) == pytest.approx(math.sqrt(0.49 + vs**2) - vs, rel=1e-14)
    assert float(cut_length_rate(SMOOTH, deep, 0.0)) == 0.0
    # differentiable at xdot = 0 in smooth mode (zero slope there)
    assert float(jax.grad(lambda v: cut_length_rate(SMOOTH, deep, v))(0.0)) == 0.0


# ----------------------------------------------------------------------------- force direction, eqs. (47) and (53)


@pytest.mark.parametrize("vel", [(-0.8, 0.0), (-0.6, 0.25), (0.3, -0.5), (0.0, 1.2), (-1.0, -1.0)])
def test_direction_opposes_motion_with_offset(soil, vel):
    v = np.asarray(vel)
    pos = np.array([5.0, -1.5])
    L = 0.9
    c = SoilContact(ground_height=GROUND, mode="hard")
    f = np.asarray(tip_force(soil, c, pos, v, L))
    F_r = float(resistance_magnitude(soil, L, c))
    speed = np.linalg.norm(v)
    vs = float(c.velocity_scale)
    # magnitude: F_r times the regularisation factor |v| / sqrt(|v|^2 + vs^2)
    assert np.linalg.norm(f) == pytest.approx(F_r * speed / math.sqrt(speed**2 + vs**2), rel=1e-13)
    # direction: opposite to the motion, turned clockwise by 0.1 rad
    ang_f = math.atan2(f[1], f[0])
    ang_back = math.atan2(-v[1], -v[0])
    d = (ang_f - (ang_back - 0.1) + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 1e-13
    assert f @ v < 0  # dissipative: opposes the edge's motion
    assert float(digging_angle(v)) == pytest.approx(ang_back, abs=1e-15)
    # smooth mode deep in the soil gives the same force (engagement 1, no cap active)
    deep = np.array([5.0, -3.0])
    np.testing.assert_allclose(tip_force(soil, SMOOTH, deep, v, L), f, rtol=1e-12)
    # out of the soil: no force
    np.testing.assert_array_equal(tip_force(soil, c, np.array([5.0, 0.0]), v, L), 0.0)


def test_force_fades_at_zero_velocity(soil):
    pos = np.array([5.0, -1.5])
    f0 = np.asarray(tip_force(soil, HARD, pos, np.zeros(2), 1.0))
    np.testing.assert_array_equal(f0, 0.0)
    g = jax.jacobian(lambda v: tip_force(soil, SMOOTH, pos, v, 1.0))(jnp.zeros(2))
    assert np.all(np.isfinite(g))  # finite (large) slope F_r / velocity_scale, no NaN


@pytest.mark.parametrize("theta_dg", [0.0, 0.4, -0.3, 2.5, -2.0])
def test_eq47_and_eq53_literal(soil, machine, theta_dg):
    L = 1.3
    F_r = float(resistance_magnitude(soil, L, HARD))
    F_t, F_n = (float(x) for x in force_components(soil, F_r))
    assert F_t == pytest.approx(F_r * math.cos(0.1)) and F_n == pytest.approx(-F_r * math.sin(0.1))
    F45 = _paper_eq47(F_t, F_n, theta_dg)
    # identity: eq. (47) = F_r [cos(theta_dg - 0.1), sin(theta_dg - 0.1)]
    np.testing.assert_allclose(F45, F_r * np.array([math.cos(theta_dg - 0.1), math.sin(theta_dg - 0.1)]), rtol=1e-14)
    # tip_force with the edge moving along -(cos theta_dg, sin theta_dg) reproduces eq. (47) up to the
    # regularisation factor |v| / sqrt(|v|^2 + vs^2) (1 - 6e-6 at 3 m/s), divided out here
    speed = 3.0
    v = -speed * np.array([math.cos(theta_dg), math.sin(theta_dg)])
    factor = speed / math.sqrt(speed**2 + float(HARD.velocity_scale) ** 2)
    f = np.asarray(tip_force(soil, HARD, np.array([5.0, -1.5]), v, L)) / factor
    np.testing.assert_allclose(f, F45, rtol=1e-13, atol=1e-13 * F_r)
    # eq. (53): the same force in frame 4, with theta_b = theta234 - pi - theta_dg
    q = np.asarray(inverse_kinematics(machine, 5.0, -1.5, -2.0))
    phi = float(np.sum(q))
    th_b = phi - math.pi - theta_dg
    R04 = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])  # x4, y4 in (x0, z0)
    F4 = R04.T @ f
    eq53 = np.array([-F_t * math.cos(th_b) - F_n * math.sin(th_b), F_t * math.sin(th_b) - F_n * math.cos(th_b)])
    np.testing.assert_allclose(F4, eq53, rtol=1e-13, atol=1e-13 * F_r)
    # eq. (54): moment about O3 of F45 = a4 (F_t sin th_b - F_n cos th_b) = the bucket-joint torque
    a4 = float(machine.links.length[2])
    tau = np.asarray(soil_joint_torques(machine, q, f))
    assert tau[2] == pytest.approx(a4 * (F_t * math.sin(th_b) - F_n * math.cos(th_b)), rel=1e-12)


# ----------------------------------------------------------------------------- joint torques and eq. (20)


def test_joint_torques_jacobian_and_virtual_work(soil, machine, dig_state):
    q, qd, L = dig_state
    f, tau = soil_force(machine, soil, SMOOTH, q, qd, L)
    f, tau = np.asarray(f), np.asarray(tau)
    assert np.linalg.norm(f) > 100.0  # a real force at this state
    J = np.asarray(tip_jacobian(machine, q))
    np.testing.assert_allclose(tau, J.T @ f, rtol=1e-14)
    np.testing.assert_allclose(load_torques(machine, q, f), -tau, rtol=1e-15)
    # same force as tip_force at the state's tip position and velocity
    pos, vel = tip_position(machine, q), tip_velocity(machine, q, qd)
    np.testing.assert_allclose(f, tip_force(soil, SMOOTH, pos, vel, L), rtol=1e-15)
    # virtual work: tau_j = f . dp/dq_j by central differences of the tip position
    h = 1e-6
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = h
        dp = (np.asarray(tip_position(machine, q + dq)) - np.asarray(tip_position(machine, q - dq))) / (2 * h)
        assert tau[j] == pytest.approx(f @ dp, rel=1e-8, abs=1e-6)


def test_printed_eq20_rows(soil, machine, dig_state):
    q, qd, L = dig_state
    vel = np.asarray(tip_velocity(machine, q, qd))
    pos = np.array([5.0, -3.0])  # fully engaged
    f = np.asarray(tip_force(soil, HARD, pos, vel, L))
    theta_dg = float(digging_angle(vel))
    # F_t, F_n of the regularised force (eq. 47 with the force's own magnitude)
    mag = np.linalg.norm(f)
    F_t, F_n = mag * math.cos(0.1), -mag * math.sin(0.1)
    np.testing.assert_allclose(_paper_eq47(F_t, F_n, theta_dg), f, rtol=1e-12)
    printed = _paper_eq20(machine, q, F_t, F_n, theta_dg)
    F_load = np.asarray(load_torques(machine, q, f))
    # row 4 (bucket) of the printed eq. (20) is right
    assert printed[2] == pytest.approx(F_load[2], rel=1e-12)
    # rows 2 and 3 miss the outer links' lever arms: they differ ...
    assert abs(printed[0] - F_load[0]) > 0.05 * abs(F_load[0])
    assert abs(printed[1] - F_load[1]) > 0.05 * abs(F_load[1])
    # ... and the correct row i is the sum of the printed rows j >= i
    np.testing.assert_allclose(F_load, np.cumsum(printed[::-1])[::-1], rtol=1e-12)


# ----------------------------------------------------------------------------- differentiability, jit, vmap


@pytest.mark.slow
def test_check_grads_state(soil, machine, dig_state):
    q, qd, L = dig_state
    scale = 1e-4  # N -> order-one numbers for the finite-difference comparison

    def f_tip_of_state(q, qd, L):
        pos, vel = tip_position(machine, q), tip_velocity(machine, q, qd)
        return scale * tip_force(soil, SMOOTH, pos, vel, L)

    def total(q, qd, L):
        f, tau = soil_force(machine, soil, SMOOTH, q, qd, L)
        return scale * jnp.concatenate([f, tau])

    args = (jnp.asarray(q), jnp.asarray(qd), jnp.asarray(L))
    check_grads(f_tip_of_state, args, order=2, modes=("fwd", "rev"), eps=EPS)
    check_grads(total, args, order=1, modes=("fwd", "rev"), eps=EPS)
    # near the bucket-full kink of the smooth cap, too
    check_grads(total, (args[0], args[1], jnp.asarray(0.58 / 0.305)), order=2, modes=("fwd", "rev"), eps=EPS)
    rate = lambda z, xd: cut_length_rate(SMOOTH, z, xd)
    check_grads(rate, (jnp.asarray(-1.01), jnp.asarray(-0.4)), order=2, modes=("fwd", "rev"), eps=EPS)


@pytest.mark.slow
def test_check_grads_soil_parameters(soil, machine, dig_state):
    q, qd, L = dig_state
    pos, vel = tip_position(machine, q), tip_velocity(machine, q, qd)

    def f_of_params(k_s, eps, k_p):
        s = dataclasses.replace(soil, k_s=k_s, eps=eps, k_p=k_p)
        return 1e-4 * tip_force(s, SMOOTH, pos, vel, L)

    def total_of_params(log_k_s, log_eps, k_p):
        s = dataclasses.replace(soil, k_s=jnp.exp(log_k_s), eps=jnp.exp(log_eps), k_p=k_p)
        f, tau = soil_force(machine, s, SMOOTH, q, qd, L)
        return 1e-4 * jnp.concatenate([f, tau])

    check_grads(f_of_params, (soil.k_s, soil.eps, soil.k_p), order=2, modes=("fwd", "rev"))
    check_grads(total_of_params, (jnp.log(soil.k_s), jnp.log(soil.eps), soil.k_p), order=1, modes=("fwd", "rev"))
    # eq. (86) is linear in k_s: d f / d k_s = f(k_s) - f(0) per unit k_s (at fixed everything else)
    g = jax.jacobian(lambda k: tip_force(dataclasses.replace(soil, k_s=k), SMOOTH, pos, vel, L))(soil.k_s)
    f1 = tip_force(soil, SMOOTH, pos, vel, L)
    f0 = tip_force(dataclasses.replace(soil, k_s=0.0), SMOOTH, pos, vel, L)
    np.testing.assert_allclose(g * soil.k_s, f1 - f0, rtol=1e-10)
    # grad through the whole soil pytree
    grads = jax.grad(lambda s: jnp.sum(soil_force(machine, s, SMOOTH, q, qd, L)[1]))(soil)
    assert isinstance(grads, AlekseevaSoil)
    assert all(np.isfinite(np.asarray(x)) for x in jax.tree_util.tree_leaves(grads))


def test_jit_both_modes(soil, machine, dig_state):
    q, qd, L = dig_state
    for c in (SMOOTH, HARD):
        eager = soil_force(machine, soil, c, q, qd, L)
        jitted = jax.jit(soil_force)(machine, soil, c, q, qd, L)
        for a, b in zip(eager, jitted):
            np.testing.assert_allclose(a, b, rtol=1e-13)


def test_vmap_over_soils(soil, machine, dig_state):
    q, qd, L = dig_state
    n = 5
    k_s = jnp.linspace(5500.0, 150e3, n)
    eps = jnp.linspace(15e3, 80e3, n)
    batch = jax.tree_util.tree_map(lambda x: jnp.full((n,), x), soil)
    batch = dataclasses.replace(batch, k_s=k_s, eps=eps)
    f, tau = jax.vmap(soil_force, in_axes=(None, 0, None, None, None, None))(machine, batch, SMOOTH, q, qd, L)
    assert f.shape == (n, 2) and tau.shape == (n, 3)
    for i in range(n):
        s = dataclasses.replace(soil, k_s=k_s[i], eps=eps[i])
        fi, ti = soil_force(machine, s, SMOOTH, q, qd, L)
        np.testing.assert_allclose(f[i], fi, rtol=1e-13)
        np.testing.assert_allclose(tau[i], ti, rtol=1e-13)
    # and over contacts (e.g. sampled ground heights) and states at once
    contacts = SoilContact(ground_height=jnp.array([-1.2, -1.0, -0.5]), sharpness=jnp.full(3, 50.0), velocity_scale=jnp.full(3, 0.01))
    f2, _ = jax.vmap(soil_force, in_axes=(None, None, 0, None, None, None))(machine, soil, contacts, q, qd, L)
    assert f2.shape == (3, 2)
    assert np.linalg.norm(f2[0]) < np.linalg.norm(f2[1]) < np.linalg.norm(f2[2])


def test_smooth_force_tends_to_hard(soil, machine, dig_state):
    q, qd, _ = dig_state
    vel = tip_velocity(machine, q, qd)
    for z, L in ((-1.1, 0.5), (-0.9, 0.5), (-1.3, 3.0)):
        pos = jnp.array([5.0, z])
        hard = np.asarray(tip_force(soil, HARD, pos, vel, L))
        errs = [
            np.max(np.abs(np.asarray(tip_force(soil, SoilContact(ground_height=GROUND, sharpness=k), pos, vel, L)) - hard))
            for k in (50.0, 500.0, 5000.0)
        ]
        assert errs[-1] < 1e-6 * max(1.0, np.max(np.abs(hard))) and errs[-1] <= errs[0]
