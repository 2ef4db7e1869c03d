"""The two baselines of the Monte-Carlo benchmark (``benchmarks/numpy_closed_loop.py``
and ``benchmarks/mujoco_arm.py``) compute what they claim to.

(a) The NumPy loop is the closed loop of ``simulate``: over a batch of soils it
agrees with ``vmap(simulate)`` in float64 (final state, tracking MSE, peak ram
forces), on the first second of the default dig and through the drag with force
feedback, a perturbed start, soil already in the bucket and a fixed controller
soil; its plant derivative and controller agree with the JAX ones state by state
(both gain spaces, both contact modes); float32 runs in float32.

(b) The MuJoCo arm is our arm: its hinge angles are the DH angles (edge and
centres of mass where our kinematics puts them), its accelerations are our
forward dynamics (Coulomb friction left out, viscous friction as joint
damping), and a 0.2 s RK4 rollout under held torques follows our RK4.

float64 is enabled here explicitly (``conftest.py`` also does).
"""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exdyn_jax import forward_dynamics, gravity_torques, tip_position  # noqa: E402
from exdyn_jax.controller import Controller, Gains, control_torque, nominal_machine, second_order_gains  # noqa: E402
from exdyn_jax.dynamics import com_positions  # noqa: E402
from exdyn_jax.rams import ram_lever_arms  # noqa: E402
from exdyn_jax.reference import Reference  # noqa: E402
from exdyn_jax.scenario import paper_scenario, plan_reference  # noqa: E402
from exdyn_jax.plant import Plant, PlantState, plant_derivative  # noqa: E402
from exdyn_jax.simulation import desired_load, simulate  # noqa: E402
from exdyn_jax.soil import SoilContact, soil_force  # noqa: E402

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    """Import ``benchmarks/<name>.py`` under its own name (as the benchmark script does)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


ncl = _load("numpy_closed_loop")
N_SAMPLES = 1001  # 1.0 s at 1 kHz


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b) / np.abs(b)))


def _replace_gains(controller: Controller, **changes) -> Controller:
    return dataclasses.replace(controller, gains=dataclasses.replace(controller.gains, **changes))


@pytest.fixture(scope="module")
def scen():
    return paper_scenario("paper-acceleration")


@pytest.fixture(scope="module")
def full_ref(scen):
    return Reference(*(np.asarray(a) for a in plan_reference(scen)))


def _slice(ref: Reference, start: int, n: int) -> Reference:
    return Reference(*(a[start : start + n] for a in ref))


@jax.jit
def _jax_batch(machine, soil, contact, controller, ref, k_s, nominal_k_s, q0, cut0):
    """``vmap(simulate)`` over the true soil's k_s (and the controller soil's).

    Returns the state at the start of the last period (the last recorded sample),
    the per-joint MSE and the peak ram forces, ``(B, 3)`` each.
    """

    def one(k, nk):
        res = simulate(
            machine, dataclasses.replace(soil, k_s=k), contact, controller, ref,
            nominal_soil=dataclasses.replace(soil, k_s=nk), q0=q0, cut0=cut0, record=True,
        )
        return res.q[-1], res.qd[-1], res.summary.mse_joint, res.summary.peak_ram_force, res.summary.diverged

    return jax.vmap(one)(k_s, nominal_k_s)


def _compare(scen, ref, controller, k_s, *, nominal_k_s=None, q0=None, cut0=0.0):
    """Run both loops; return (jax outputs, numpy summary run, numpy state run).

    The JAX run records the state at the start of each period, so its last
    sample is the state after N - 1 periods: the NumPy run over the first N - 1
    samples ends there.
    """
    q0 = ref.q[0] if q0 is None else q0
    nominal_soil = None if nominal_k_s is None else dataclasses.replace(scen.soil, k_s=np.asarray(nominal_k_s))
    nk = k_s if nominal_k_s is None else np.full_like(k_s, nominal_k_s)
    out_jax = jax.device_get(_jax_batch(scen.machine, scen.soil, scen.contact, controller, ref, k_s, nk, q0, cut0))
    kw = dict(batch_k_s=k_s, nominal_soil=nominal_soil, q0=q0, cut0=cut0)
    summary = ncl.simulate_numpy(scen.machine, scen.soil, scen.contact, controller, ref, **kw)
    state = ncl.simulate_numpy(scen.machine, scen.soil, scen.contact, controller, _slice(ref, 0, ref.q.shape[0] - 1), **kw)
    return out_jax, summary, state


# ============================================================================= (a) the NumPy closed loop


@pytest.mark.slow
def test_numpy_loop_matches_simulate_on_default_dig(scen, full_ref):
    ref = _slice(full_ref, 0, N_SAMPLES)
    k_s = 5500.0 * np.array([0.5, 1.0, 2.0, 4.0])
    (q_end, qd_end, mse, peak, diverged), summary, state = _compare(scen, ref, scen.controller, k_s)
    assert not diverged.any() and not summary["diverged"].any()
    assert np.max(np.abs(state["q_final"] - q_end)) < 1e-9
    assert np.max(np.abs(state["qd_final"] - qd_end)) < 1e-7
    assert _rel(summary["mse_joint"], mse) < 1e-9
    assert _rel(summary["peak_ram_force"], peak) < 1e-8
    # the soils do act: the peak forces differ between them
    assert np.ptp(peak[:, 0]) > 1e-3


@pytest.mark.slow
def test_numpy_loop_matches_simulate_through_the_drag(scen, full_ref):
    """Deep in the soil (category II k_s), with force feedback, a perturbed start,
    soil already in the bucket and the controller's own fixed soil; rams saturate
    and clip. Gains: the 10 % / 0.1 s design. (With the printed gains,
    omega_n dt = 0.8, a saturated boom ram chatters between its push and pull
    limits from one period to the next, which amplifies the 1-ulp differences of
    the two sine implementations to about 1e-9 rad; the loops are still the same.)"""
    ref = _slice(full_ref, 1500, N_SAMPLES)
    controller = dataclasses.replace(scen.controller, gains=second_order_gains(0.10, 0.1, kf=0.4))
    k_s = 55e3 * np.array([0.5, 1.0, 2.0, 4.0])
    q0 = ref.q[0] + np.array([0.01, -0.02, 0.03])
    (q_end, qd_end, mse, peak, diverged), summary, state = _compare(
        scen, ref, controller, k_s, nominal_k_s=27.5e3, q0=q0, cut0=0.2
    )
    assert not diverged.any()
    limits = np.concatenate([np.asarray(scen.machine.rams.force_push), np.asarray(scen.machine.rams.force_pull)])
    assert np.any(np.isclose(peak[:, :, None], limits, rtol=1e-12)), "expected a ram at its limit"
    assert np.max(np.abs(state["q_final"] - q_end)) < 1e-9
    assert np.max(np.abs(state["qd_final"] - qd_end)) < 1e-7
    assert _rel(summary["mse_joint"], mse) < 1e-9
    assert _rel(summary["peak_ram_force"], peak) < 1e-8


def _random_batch(full_ref, batch, seed):
    """States around the drag (the edge in the soil), rates, cut lengths and soils."""
    rng = np.random.default_rng(seed)
    rows = rng.integers(1500, 3000, batch)
    q = full_ref.q[rows] + rng.normal(0.0, 0.02, (batch, 3))
    qd = full_ref.qd[rows] + rng.normal(0.0, 0.2, (batch, 3))
    cut = rng.uniform(0.0, 2.5, batch)
    k_s = rng.uniform(5e3, 2e5, batch)
    return rows, q, qd, cut, k_s


@pytest.mark.parametrize("mode", ["smooth", "hard"])
def test_numpy_plant_derivative_matches_jax(scen, full_ref, mode):
    contact = SoilContact(ground_height=scen.contact.ground_height, mode=mode)
    _, q, qd, cut, k_s = _random_batch(full_ref, 16, seed=1)
    forces = np.random.default_rng(2).uniform(-1e5, 2e5, (16, 3))
    inp = ncl.numpy_inputs(scen.machine, scen.soil, contact, scen.controller, _slice(full_ref, 0, 10), batch_k_s=k_s)
    state = (*q.T, *qd.T, cut)
    got = np.stack(ncl._plant_derivative(inp, state, tuple(forces.T)), axis=1)

    def one(qq, ww, cc, kk, ff):
        plant = Plant(scen.machine, dataclasses.replace(scen.soil, k_s=kk), contact)
        d = plant_derivative(plant, PlantState(qq, ww, cc), ff)
        return jnp.stack([*d.q, *d.qd, d.cut])

    want = np.asarray(jax.jit(jax.vmap(one))(q, qd, cut, k_s, forces))
    assert np.max(np.abs(got - want) / (np.abs(want) + 1e-12)) < 1e-10
    assert np.all(got[:, 6] > 0), "the edge should be cutting in every sample"


def test_numpy_plant_derivative_matches_jax_at_the_stroke_ends(scen, full_ref):
    """Joints within 0.02 rad of their limits (the rams' stroke ends): the cushions engage in
    some rams and not in others, in both implementations alike."""
    rng = np.random.default_rng(4)
    m = scen.machine
    ends = np.where(rng.uniform(size=(16, 3)) < 0.5, np.asarray(m.joints.lower), np.asarray(m.joints.upper))
    q = ends + rng.uniform(-0.02, 0.02, (16, 3))
    qd = rng.normal(0.0, 0.3, (16, 3))
    forces = rng.uniform(-1e5, 2e5, (16, 3))
    k_s = np.full(16, float(scen.soil.k_s))
    inp = ncl.numpy_inputs(m, scen.soil, scen.contact, scen.controller, _slice(full_ref, 0, 10), batch_k_s=k_s)
    got = np.stack(ncl._plant_derivative(inp, (*q.T, *qd.T, np.zeros(16)), tuple(forces.T)), axis=1)

    def one(qq, ww, ff):
        d = plant_derivative(Plant(m, scen.soil, scen.contact), PlantState(qq, ww, jnp.zeros(())), ff)
        return jnp.stack([*d.q, *d.qd, d.cut])

    want = np.asarray(jax.jit(jax.vmap(one))(q, qd, forces))
    assert np.max(np.abs(got - want) / (np.abs(want) + 1e-9)) < 1e-10
    # the cushions make the difference: without them the accelerations are others
    bare = dataclasses.replace(m, hydraulics=dataclasses.replace(m.hydraulics, end_stop_stiffness=np.zeros(3),
                                                                 end_stop_damping=np.zeros(3)))
    free = ncl.numpy_inputs(bare, scen.soil, scen.contact, scen.controller, _slice(full_ref, 0, 10), batch_k_s=k_s)
    other = np.stack(ncl._plant_derivative(free, (*q.T, *qd.T, np.zeros(16)), tuple(forces.T)), axis=1)
    assert np.sum(np.any(np.abs(other - got) > 1e-3 * np.abs(got) + 1e-6, axis=1)) >= 4


@pytest.mark.slow
@pytest.mark.parametrize("space", ["acceleration", "torque"])
def test_numpy_controller_matches_jax(scen, full_ref, space):
    """Ram forces of one control period against ``control_torque``, ``Gamma^-1`` and
    the clipping; the desired load of each sample's own soil against ``desired_load``."""
    kp, kd = (np.array([400.0, 300.0, 200.0]), np.array([30.0, 25.0, 20.0]))
    if space == "torque":
        kp, kd = kp * 3e3, kd * 3e3
    controller = dataclasses.replace(
        scen.controller, gains=Gains(kp=kp, kd=kd, kf=np.array([0.3, 0.2, 0.1]), space=space)
    )
    ref = _slice(full_ref, 1500, 1500)
    rows, q, qd, cut, k_s = _random_batch(full_ref, 12, seed=3)
    rows = rows - 1500
    inp = ncl.numpy_inputs(scen.machine, scen.soil, scen.contact, controller, ref, batch_k_s=k_s)
    ref_rows = (
        inp.q_d.tolist(), inp.qd_d.tolist(), inp.qdd_d.tolist(), inp.ff_base.tolist(), inp.load_d_base.tolist(),
        inp.load_d_slope.tolist(),
    )
    # one period k per check, every sample of the batch at its own state
    nominal = nominal_machine(scen.machine, controller.mass_offset)
    load_d_jax = np.asarray(
        jax.jit(jax.vmap(lambda kk: desired_load(dataclasses.replace(scen.soil, k_s=kk), scen.contact, nominal, ref)[1]))(k_s)
    )

    def one_forces(qq, ww, cc, kk, q_d, qd_d, qdd_d, load_d):
        soil = dataclasses.replace(scen.soil, k_s=kk)
        f_tip, _ = soil_force(scen.machine, soil, scen.contact, qq, ww, cc)
        load = -(jax.jacfwd(lambda x: tip_position(scen.machine, x))(qq).T @ f_tip)
        tau = control_torque(nominal, controller.gains, qq, ww, q_d, qd_d, qdd_d, load, load_d)
        push, pull = scen.machine.rams.force_push, scen.machine.rams.force_pull
        return jnp.clip(tau / ram_lever_arms(scen.machine, qq), -pull, push)

    jax_forces = jax.jit(jax.vmap(one_forces, in_axes=(0, 0, 0, 0, None, None, None, 0)))
    for k in (0, 700, 1400):
        got, _, _ = ncl._control(inp, (*q.T, *qd.T, cut), k, ref_rows)
        got = np.stack(got, axis=1)
        want = np.asarray(jax_forces(q, qd, cut, k_s, ref.q[k], ref.qd[k], ref.qdd[k], load_d_jax[:, k]))
        assert np.max(np.abs(got - want) / (np.abs(want) + 1.0)) < 1e-9, (space, k)
        load_d = inp.load_d_base[k] + k_s[:, None] * inp.load_d_slope[k]
        np.testing.assert_allclose(load_d, load_d_jax[:, k], rtol=1e-12, atol=1e-9)


@pytest.mark.slow
def test_numpy_loop_float32(scen, full_ref):
    ref = _slice(full_ref, 0, 400)
    k_s = 5500.0 * np.array([0.5, 1.0, 2.0, 4.0])
    out64 = ncl.simulate_numpy(scen.machine, scen.soil, scen.contact, scen.controller, ref, batch_k_s=k_s)
    out32 = ncl.simulate_numpy(scen.machine, scen.soil, scen.contact, scen.controller, ref, batch_k_s=k_s, dtype=np.float32)
    for key in ("q_final", "qd_final", "mse_joint", "peak_ram_force"):
        assert out32[key].dtype == np.float32, key
        assert out64[key].dtype == np.float64, key
    dq = np.max(np.abs(out32["q_final"] - out64["q_final"]))
    assert 0.0 < dq < 1e-4  # rounded in float32, yet the same run
    # the large boom and arm forces agree; float32 rounding of q (2e-7 rad) times
    # the printed Kp makes a few hundred N of noise on the small bucket force
    assert _rel(out32["peak_ram_force"][:, :2], out64["peak_ram_force"][:, :2]) < 1e-3
    assert np.max(np.abs(out32["peak_ram_force"] - out64["peak_ram_force"])) < 1e3


def test_numpy_inputs_name_bad_fields(scen, full_ref):
    ref = _slice(full_ref, 0, 10)
    args = (scen.machine, scen.soil, scen.contact, scen.controller, ref)
    k_s = np.array([5500.0, 6000.0])
    with pytest.raises(ValueError, match="batch_k_s"):
        ncl.numpy_inputs(*args, batch_k_s=np.ones((2, 2)))
    with pytest.raises(ValueError, match="batch_k_s"):
        ncl.numpy_inputs(*args, batch_k_s=np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="dtype"):
        ncl.numpy_inputs(*args, batch_k_s=k_s, dtype=np.float16)
    with pytest.raises(ValueError, match="q0"):
        ncl.numpy_inputs(*args, batch_k_s=k_s, q0=np.zeros((3, 3)))
    with_payload = dataclasses.replace(scen.contact, payload=True)
    with pytest.raises(ValueError, match="contact.payload"):
        ncl.numpy_inputs(scen.machine, scen.soil, with_payload, scen.controller, ref, batch_k_s=k_s)
    delayed = dataclasses.replace(scen.controller, delay=True)
    with pytest.raises(ValueError, match="controller.delay"):
        ncl.numpy_inputs(scen.machine, scen.soil, scen.contact, delayed, ref, batch_k_s=k_s)
    with pytest.raises(ValueError, match="reference.q"):
        ncl.numpy_inputs(*args[:4], _slice(full_ref, 0, 1), batch_k_s=k_s)


def test_time_numpy_reports_throughput(scen, full_ref):
    ref = _slice(full_ref, 0, 30)
    k_s = np.linspace(3e3, 8e3, 8)
    res = ncl.time_numpy(scen.machine, scen.soil, scen.contact, scen.controller, ref, batch_k_s=k_s, repeats=2)
    assert (res["batch"], res["steps"], res["dtype"], len(res["run_s"])) == (8, 30, "float64", 2)
    assert res["best_s"] <= res["median_s"]
    assert res["steps_per_s"] == pytest.approx(8 * 30 / res["median_s"])
    assert res["digs_per_s"] == pytest.approx(8 / res["median_s"])
    assert res["mse"].shape == (8,) and np.all(np.isfinite(res["mse"]))
    with pytest.raises(ValueError, match="repeats"):
        ncl.time_numpy(scen.machine, scen.soil, scen.contact, scen.controller, ref, batch_k_s=k_s, repeats=0)


# ============================================================================= (b) the MuJoCo arm

@pytest.fixture(scope="module")
def ma():
    """``benchmarks/mujoco_arm.py`` (the MuJoCo tests skip where mujoco is missing)."""
    pytest.importorskip("mujoco")
    return _load("mujoco_arm")


def _without_coulomb(machine, viscous=True):
    fr = machine.friction
    fr = dataclasses.replace(fr, coulomb=np.zeros(3), viscous=fr.viscous if viscous else np.zeros(3))
    return dataclasses.replace(machine, friction=fr)


def _random_states(machine, n, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(np.asarray(machine.joints.lower), np.asarray(machine.joints.upper), (n, 3))
    return q, rng.normal(0.0, 1.0, (n, 3)), rng.normal(0.0, 2e4, (n, 3))


def test_mujoco_angles_are_dh_angles(ma, machine):
    """Map: qpos = [theta2, theta3, theta4]. The edge site and the centres of mass
    sit where our kinematics puts them (x0 -> world x, z0 -> world z, y = 0)."""
    import mujoco

    model = ma.make_model(machine)
    data = mujoco.MjData(model)
    tip = model.site("tip").id
    bodies = [model.body(name).id for name in ("boom", "arm", "bucket")]
    for q, _, _ in zip(*_random_states(machine, 5, seed=4)):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.site_xpos[tip][[0, 2]], np.asarray(tip_position(machine, q)), atol=1e-12)
        assert abs(data.site_xpos[tip][1]) < 1e-12
        np.testing.assert_allclose(data.xipos[bodies][:, [0, 2]], np.asarray(com_positions(machine, q)), atol=1e-12)


@pytest.mark.parametrize("damping", [True, False])
def test_mujoco_accelerations_match_forward_dynamics(ma, machine, damping):
    """qacc of mj_forward against forward_dynamics with the Coulomb friction zeroed
    (and the viscous friction too when the MJCF has no damping)."""
    import mujoco

    ours = _without_coulomb(machine, viscous=damping)
    model = ma.make_model(machine, damping=damping)
    data = mujoco.MjData(model)
    for q, qd, tau in zip(*_random_states(machine, 6, seed=5)):
        data.qpos[:], data.qvel[:], data.ctrl[:] = q, qd, tau
        mujoco.mj_forward(model, data)
        want = np.asarray(forward_dynamics(ours, q, qd, tau))
        assert np.max(np.abs(data.qacc - want)) / np.max(np.abs(want)) < 1e-6


@jax.jit
def _rk4_rollout(machine, q0, qd0, torques, h):
    """Our plant without soil and rams: RK4 of forward_dynamics under held torques,
    ``(B, T, 6)`` states after each step."""

    def f(x, tau):
        return jnp.concatenate([x[3:], forward_dynamics(machine, x[:3], x[3:], tau)])

    def step(x, tau):
        k1 = f(x, tau)
        k2 = f(x + 0.5 * h * k1, tau)
        k3 = f(x + 0.5 * h * k2, tau)
        k4 = f(x + h * k3, tau)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x, x

    def one(q, qd, tq):
        return jax.lax.scan(step, jnp.concatenate([q, qd]), tq)[1]

    return jax.vmap(one)(q0, qd0, torques)


@pytest.mark.slow
def test_mujoco_rollout_follows_our_rk4(ma, machine, full_ref):
    import mujoco

    ours = _without_coulomb(machine)
    rng = np.random.default_rng(6)
    q0 = full_ref.q[[0, 1500, 2500]]
    qd0 = rng.normal(0.0, 0.3, (3, 3))
    steps = 200  # 0.2 s
    G = np.stack([np.asarray(gravity_torques(machine, q)) for q in q0])
    torques = G[:, None, :] + rng.normal(0.0, 2e3, (3, steps, 3))
    want = np.asarray(_rk4_rollout(ours, q0, qd0, torques, 1e-3))
    model = ma.make_model(machine, "RK4")
    q, qd = ma.split_state(model, ma.rollout_torques(model, q0, qd0, torques, nthread=2))
    assert q.shape == (3, steps, 3)
    assert np.max(np.abs(want[:, -1, :3] - q0)) > 1e-2, "the arm should move"
    assert np.max(np.abs(q - want[..., :3])) < 1e-6
    assert np.max(np.abs(qd - want[..., 3:])) < 1e-5
    # the Euler option is a different (first-order) integrator of the same arm
    euler = ma.make_model(machine, "Euler")
    assert euler.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    qe, _ = ma.split_state(euler, ma.rollout_torques(euler, q0, qd0, torques, nthread=0))
    assert 1e-8 < np.max(np.abs(qe - want[..., :3])) < 1e-2


def test_mujoco_state_layout_and_errors(ma, machine):
    import mujoco

    model = ma.make_model(machine)
    q0, qd0, _ = _random_states(machine, 4, seed=7)
    q, qd = ma.split_state(model, ma.initial_states(model, q0, qd0))
    np.testing.assert_array_equal(q, q0)
    np.testing.assert_array_equal(qd, qd0)
    # a rollout continued from a recorded (q, qd) is the same rollout: q and qd
    # are the whole state of this model
    torques = np.random.default_rng(8).normal(0.0, 1e3, (4, 10, 3))
    qa, qda = ma.split_state(model, ma.rollout_torques(model, q0, qd0, torques, nthread=0))
    qb, _ = ma.split_state(model, ma.rollout_torques(model, qa[:, 3], qda[:, 3], torques[:, 4:], nthread=0))
    np.testing.assert_array_equal(qb, qa[:, 4:])
    with pytest.raises(ValueError, match="integrator"):
        ma.arm_mjcf(machine, "implicit")
    with pytest.raises(ValueError, match="torques"):
        ma.rollout_torques(model, q0, qd0, np.zeros((4, 5, 2)), nthread=0)
    with pytest.raises(ValueError, match="torques"):
        ma.rollout_torques(model, q0, qd0, np.zeros((3, 5, 3)), nthread=0)
    with pytest.raises(ValueError, match="q0"):
        ma.initial_states(model, q0[:, :2], qd0)
    assert "<geom" not in ma.arm_mjcf(machine) and "<geom" in ma.arm_mjcf(machine, geoms=True)
    mujoco.MjModel.from_xml_string(ma.arm_mjcf(machine, geoms=True))


def test_time_mujoco_reports_throughput(ma, machine):
    model = ma.make_model(machine)
    res = ma.time_mujoco(model, batch=8, steps=20, nthread=2, repeats=2)
    assert (res["batch"], res["steps"], res["nthread"], res["integrator"], len(res["run_s"])) == (8, 20, 2, "RK4", 2)
    assert res["steps_per_s"] == pytest.approx(8 * 20 / res["median_s"])
    assert res["best_steps_per_s"] >= res["steps_per_s"]
    assert ma.time_mujoco(ma.make_model(machine, "Euler"), 4, 10, 0, 1)["integrator"] == "Euler"
    chunked = ma.time_mujoco(model, batch=4, steps=25, nthread=0, repeats=1, chunk=10)  # 10 + 10 + 5 steps
    assert chunked["steps_per_s"] == pytest.approx(4 * 25 / chunked["median_s"])
    with pytest.raises(ValueError, match="chunk"):
        ma.time_mujoco(model, batch=4, steps=25, nthread=0, chunk=0)
