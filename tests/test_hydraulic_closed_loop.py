"""The closed loop on the hydraulic drive (docs/hydraulics.md, "The closed loop
on the drive"): the inner loop, the drive's capability and a plan's
feasibility, digs at the paper's pace and slowed, and ``exdyn dig --actuator
hydraulic`` end to end."""

import dataclasses
import json

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import exdyn_jax as ex  # noqa: E402
from exdyn_jax.controller import Controller, second_order_gains  # noqa: E402
from exdyn_jax.drive_capability import plan_feasibility, ram_force_limits, ram_speed_limits  # noqa: E402
from exdyn_jax.hydraulics import SUBSTEPS, ram_parameters, rest_state, valve_flows  # noqa: E402
from exdyn_jax.inner_loop import (  # noqa: E402
    InnerLoop,
    InnerLoopError,
    default_inner_loop,
    flow_feedforward,
    force_loop_bandwidths,
    force_loop_gains,
)
from exdyn_jax.reference import Reference, scale_plan  # noqa: E402
from exdyn_jax.scenario import drive_feasibility, paper_scenario, plan_reference  # noqa: E402
from exdyn_jax.simulation import simulate  # noqa: E402

#: outer gains the drive can follow: 10 % overshoot, 0.3 s settling (about 22 rad/s)
SLOW_GAINS = second_order_gains(0.10, 0.3)


@pytest.fixture(scope="module")
def machine():
    return ex.koivo1996()


def test_speed_limits_solve_the_valve_at_full_spool(machine):
    """At the speed ram_speed_limits gives for a load, the valve's own flows at
    full spool (turbulent law) are what the ram displaces and the pressures give the load."""
    p = ram_parameters(machine)
    force = np.array([2.0e5, 1.0e5, 5.0e4])
    extend, retract = (np.asarray(x) for x in ram_speed_limits(machine, force))
    kv = np.asarray(p.valve_gain)
    a_h, a_r = np.asarray(p.area_head), np.asarray(p.area_rod)
    ps, pt = float(p.supply_pressure), float(p.tank_pressure)
    p_h = ps - (a_h * extend / kv) ** 2  # meter-in land carries A_h v
    p_r = pt + (a_r * extend / kv) ** 2  # meter-out land carries A_r v
    np.testing.assert_allclose(p_h * a_h - p_r * a_r, force, rtol=1e-12)
    q_h, q_r = valve_flows(jnp.ones(3), jnp.asarray(p_h), jnp.asarray(p_r), p)
    np.testing.assert_allclose(np.asarray(q_h), a_h * extend, rtol=2e-3)  # the laminar correction only
    np.testing.assert_allclose(-np.asarray(q_r), a_r * extend, rtol=2e-2)
    # retracting, the roles swap; beyond the holding force there is no speed
    p_r2 = ps - (a_r * retract / kv) ** 2
    p_h2 = pt + (a_h * retract / kv) ** 2
    np.testing.assert_allclose(p_h2 * a_h - p_r2 * a_r, force, rtol=1e-12)
    push, pull = (np.asarray(x) for x in ram_force_limits(machine))
    e, r = ram_speed_limits(machine, np.stack([push * 1.01, -pull * 1.01]))
    assert np.all(np.asarray(e)[0] == 0) and np.all(np.asarray(r)[1] == 0)


def test_no_load_speeds_match_the_reference_document(machine):
    extend, retract = (np.asarray(x) for x in ram_speed_limits(machine, np.zeros(3)))
    assert np.all((extend > 0.20) & (extend < 0.34)), extend
    assert np.all((retract > 0.14) & (retract < 0.24)), retract


def test_plan_feasibility_names_the_worst_sample(machine):
    t = np.linspace(0.0, 1.0, 11)
    extend, _ = (np.asarray(x) for x in ram_speed_limits(machine, np.zeros(3)))
    speed = np.zeros((11, 3))
    speed[4, 2] = 2.0 * extend[2]
    f = plan_feasibility(machine, t, speed, np.zeros((11, 3)))
    assert not f.feasible
    assert f.worst_speed_ratio[2] == pytest.approx(2.0) and f.worst_speed_time[2] == pytest.approx(0.4)
    assert f.time_scale == pytest.approx(2.0)
    push, _ = (np.asarray(x) for x in ram_force_limits(machine))
    force = np.zeros((11, 3))
    force[7, 0] = 1.1 * push[0]
    g = plan_feasibility(machine, t, np.zeros((11, 3)), force)
    assert g.worst_force_ratio[0] == pytest.approx(1.1) and g.worst_force_time[0] == pytest.approx(0.7)
    assert g.time_scale == np.inf


def test_force_loop_gains_give_the_bandwidth(machine):
    k = force_loop_gains(machine, 40.0)
    np.testing.assert_allclose(np.asarray(force_loop_bandwidths(machine, k)), 40.0, rtol=1e-12)
    with pytest.raises(InnerLoopError, match="bandwidth"):
        force_loop_gains(machine, -1.0)
    with pytest.raises(InnerLoopError, match="mode"):
        InnerLoop(force_gain=np.ones(3), mode="pressure")


def test_flow_feedforward_inverts_the_meter_in_land(machine):
    p = ram_parameters(machine, 1)
    for speed, ph, pr in ((0.1, 12e6, 3e6), (-0.08, 4e6, 15e6)):
        u = flow_feedforward(speed, ph, pr, p)
        q_h, q_r = valve_flows(u, ph, pr, p)
        meter_in = q_h if speed > 0 else q_r
        area = p.area_head if speed > 0 else p.area_rod
        np.testing.assert_allclose(float(meter_in), float(area) * abs(speed), rtol=1e-12)


def _hold_reference(machine, q, n=301, rate=1000.0):
    from exdyn_jax.kinematics import bucket_angle, tip_position

    t = jnp.arange(n) / rate
    q = jnp.broadcast_to(jnp.asarray(q), (n, 3))
    zero = jnp.zeros((n, 3))
    tip = jax.vmap(lambda x: jnp.concatenate([tip_position(machine, x)[:2], bucket_angle(x)[None]]))(q)
    return Reference(t, tip, zero, q, zero, zero)


def test_holding_a_pose_at_rest_is_an_equilibrium(machine):
    """Started at the rest pressures with the reference still, the loop holds the
    pose: the inner loop's force error is the controller's gravity compensation
    error only (the nominal model's +10 % masses), and the pose moves by little."""
    q0 = np.array([0.0053, -1.47, -0.2265])
    ref = _hold_reference(machine, q0)
    ctrl = Controller(gains=SLOW_GAINS, mass_offset=0.0)
    r = simulate(machine, None, ex.SoilContact(), ctrl, ref, actuator="hydraulic")
    assert np.max(np.abs(np.asarray(r.q) - q0)) < 1e-9
    np.testing.assert_allclose(np.asarray(r.p_head[-1]), np.asarray(rest_state(machine, q0).drive.p_head), rtol=1e-9)
    assert np.max(np.abs(np.asarray(r.spool_cmd))) < 1e-9


@pytest.fixture(scope="module")
def slowed_dig():
    """The paper's dig slowed four times, with gains the drive can follow."""
    s = paper_scenario(SLOW_GAINS)
    s = dataclasses.replace(s, plan=scale_plan(s.plan, 4.0))
    ref = plan_reference(s)
    return s, ref, simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator="hydraulic")


def test_slowed_dig_tracks_and_keeps_pressures_positive(slowed_dig):
    s, ref, r = slowed_dig
    sm = r.summary
    assert not bool(sm.diverged)
    assert np.all(np.asarray(sm.max_tip_error) < 0.05), np.asarray(sm.max_tip_error)
    d = sm.drive
    assert np.all(np.asarray(d.min_pressure) > 0.0), np.asarray(d.min_pressure)
    # the drive's pressures, not the force model's limits, bound the force: no ram beyond its relief flow
    assert np.all(np.asarray(d.peak_p_head) < 34e6) and np.all(np.asarray(d.peak_p_rod) < 34e6)
    np.testing.assert_allclose(np.asarray(sm.mse), float(jnp.mean((r.q - r.q_des) ** 2)), rtol=1e-9)


@pytest.mark.slow
def test_paper_pace_is_flow_limited():
    """At the paper's pace the plan asks the bucket ram for more than its valve
    passes: the feasibility check says so, and in the run the spools saturate."""
    s = paper_scenario(SLOW_GAINS)
    ref = plan_reference(s)
    f = drive_feasibility(s, ref)
    assert f.worst_speed_ratio[2] > 2.0 and not f.feasible
    r = simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator="hydraulic", record=False)
    assert float(r.summary.drive.spool_saturation_time[2]) > 0.2
    assert float(np.max(r.summary.max_tip_error)) > 0.1


@pytest.mark.slow
def test_pump_flow_sharing_in_the_closed_loop():
    """At the paper's pace the valves ask for more than the pump gives: with flow
    sharing the delivered flow stays at the limit (within the sharing's smoothing)
    and the dig falls further behind than on an ideal pump."""
    s = paper_scenario(SLOW_GAINS)
    ref = plan_reference(s)
    h = s.machine.hydraulics
    runs = {}
    for sharing in (False, True):
        m = dataclasses.replace(s.machine, hydraulics=dataclasses.replace(h, flow_sharing=sharing))
        runs[sharing] = simulate(m, s.soil, s.contact, s.controller, ref, actuator="hydraulic")
    limit = float(h.pump_flow)
    shared, ideal = runs[True], runs[False]
    assert float(jnp.max(shared.pump_flow)) <= limit * (1 + 1e-9)
    assert float(jnp.max(ideal.pump_flow)) > 1.2 * limit
    assert float(shared.summary.drive.pump_limit_time) > 0.5 and float(ideal.summary.drive.pump_limit_time) == 0.0
    np.testing.assert_allclose(float(shared.summary.drive.pump_energy),
                               float(h.supply_pressure) * float(jnp.sum(shared.pump_flow)) * 1e-3, rtol=1e-12)
    assert float(shared.summary.mse) > float(ideal.summary.mse)


@pytest.mark.slow
def test_velocity_mode_and_sensor_effects_run(slowed_dig, machine):
    s, ref, _ = slowed_dig
    ctrl = dataclasses.replace(s.controller, inner=default_inner_loop(machine, "velocity"), delay=True,
                               noise_p=np.full(3, 0.05e6), noise_q=np.full(3, 1e-5), noise_qd=np.full(3, 1e-4))
    r = simulate(s.machine, s.soil, s.contact, ctrl, ref, actuator="hydraulic", key=jax.random.key(3), record=False)
    assert not bool(r.summary.diverged)
    assert np.all(np.asarray(r.summary.max_tip_error) < 0.5)


def test_hydraulic_needs_a_drive_and_a_known_actuator(slowed_dig):
    s, ref, _ = slowed_dig
    with pytest.raises(ValueError, match="actuator"):
        simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator="electric")
    with pytest.raises(ValueError, match="hydraulic drive"):
        simulate(dataclasses.replace(s.machine, hydraulics=None), s.soil, s.contact, s.controller, ref,
                 actuator="hydraulic")


@pytest.mark.slow
def test_default_substeps_are_the_drive_s(slowed_dig):
    s, ref, r = slowed_dig
    from exdyn_jax.sim_options import SimOptions

    again = simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator="hydraulic",
                     options=SimOptions.single(substeps=SUBSTEPS, solve="cholesky"), record=False)
    assert float(again.summary.mse) == float(r.summary.mse)


def test_exdyn_dig_actuator_hydraulic(tmp_path):
    from tests.test_cli import run_main
    from exdyn_jax.records import read_record

    out = tmp_path / "run"
    code, stdout, stderr = run_main(["dig", "--actuator", "hydraulic", "--duration", "0.5", "--time-scale", "4",
                                     "--gains", "second-order", "--out", out, "--record", "--no-progress"])
    assert code == 0, stderr
    assert "hydraulic drive, force inner loop" in stdout and "relief open / spool at +-1" in stdout
    assert "pump flow peak / mean (L/min)" in stdout and "limit 210 L/min" in stdout
    assert (out / "hydraulics.png").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["actuator"] == "hydraulic" and summary["options"]["time_scale"] == 4.0
    assert set(summary["drive"]["rams"]) == {"boom", "arm", "bucket"}
    assert summary["drive"]["pump"]["flow_sharing"] and summary["options"]["pump"] == "shared"
    log = read_record(out / "dig.csv")
    assert log.has_pressures and {"u_cmd_boom", "u_bucket"} <= set(log.extra)
    rec = read_record(out / "record.csv")
    assert rec.meta["synthetic"]["pressures"] == "the hydraulic plant's"
    np.testing.assert_allclose(rec.pressure_head, log.pressure_head[::5], rtol=0.05)
    # the options that belong to the drive are refused without it
    code, _, stderr = run_main(["dig", "--inner-loop", "velocity", "--out", tmp_path / "x"])
    assert code == 2 and "--actuator hydraulic" in stderr


def test_plan_time_scale_in_files_and_code():
    from exdyn_jax.config_io import ConfigError, plan_from_dict, plan_to_dict
    from exdyn_jax.reference import TrajectoryError, default_dig_plan

    plan = default_dig_plan()
    data = plan_to_dict(plan)
    data["plan"]["time_scale"] = 2.5
    slowed = plan_from_dict(data, source="slow.toml")
    np.testing.assert_allclose(np.asarray(slowed.durations), 2.5 * np.asarray(plan.durations), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(scale_plan(plan, 2.5).durations), np.asarray(slowed.durations), rtol=1e-15)
    data["plan"]["time_scale"] = -1.0
    with pytest.raises(ConfigError, match=r"slow\.toml.*plan\.time_scale"):
        plan_from_dict(data, source="slow.toml")
    with pytest.raises(TrajectoryError, match="time scale"):
        scale_plan(plan, 0.0)


@pytest.mark.slow
def test_gradients_of_a_hydraulic_dig_loss_equal_finite_differences():
    """d(mse)/d(bulk modulus, valve flows, dead volumes, kp) of a short dig on
    the drive against central differences."""
    s = paper_scenario(SLOW_GAINS)
    s = dataclasses.replace(s, plan=scale_plan(s.plan, 4.0), duration=0.4)
    ref = plan_reference(s)
    h0 = s.machine.hydraulics

    def loss(x):
        beta, q_scale, v_scale, kp_scale = x[0], x[1], x[2], x[3]
        h = dataclasses.replace(h0, bulk_modulus=beta, valve_rated_flow=h0.valve_rated_flow * q_scale,
                                dead_volume_head=h0.dead_volume_head * v_scale)
        m = dataclasses.replace(s.machine, hydraulics=h)
        ctrl = dataclasses.replace(s.controller, gains=dataclasses.replace(SLOW_GAINS, kp=SLOW_GAINS.kp * kp_scale))
        r = simulate(m, s.soil, s.contact, ctrl, ref, actuator="hydraulic", record=False)
        return r.summary.mse

    x0 = jnp.array([float(h0.bulk_modulus), 1.0, 1.0, 1.0])
    g = np.asarray(jax.jit(jax.grad(loss))(x0))
    f = jax.jit(loss)
    for i, step in enumerate((1e6, 1e-4, 1e-4, 1e-4)):
        e = jnp.zeros(4).at[i].set(step)
        fd = float(f(x0 + e) - f(x0 - e)) / (2 * step)
        np.testing.assert_allclose(g[i], fd, rtol=1e-4, atol=1e-9 * abs(float(f(x0))) / step), i


@pytest.mark.slow
def test_exdyn_dig_hydraulic_in_stiff_clay_stalls_and_says_so(tmp_path):
    """The drive cannot dig the stiff clay at the paper's pace: the run ends
    normally (exit 0) with the stall reported, and nothing is marked diverged."""
    from tests.test_cli import run_main

    out = tmp_path / "stiff"
    code, stdout, stderr = run_main(["dig", "--actuator", "hydraulic", "--soil", "stiff_clay", "--duration", "1.5",
                                     "--out", out, "--no-progress"])
    assert code == 0, stderr
    assert "needs" in stderr and "of the force the drive holds" in stderr  # the plan check before the run
    assert "STALLED at t (s)" in stdout and "stalled at t =" in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stalled"] and not summary["diverged"]
    assert summary["stall_joint"] == "arm" and 0.5 < summary["stall_time_s"] < 1.3
    assert "spool at its stop" in summary["stall_limit"]


def test_batch_on_the_drive_equals_single_runs(slowed_dig):
    """simulate_batch(actuator="hydraulic") over three soils gives each one's
    simulate summary (the batch's layout differs: rounding only)."""
    from exdyn_jax.simulation import simulate_batch

    s, ref, _ = slowed_dig
    ref = jax.tree_util.tree_map(lambda x: x[:600], ref)  # 0.6 s: into the soil
    ks = jnp.asarray(s.soil.k_s) * jnp.array([0.5, 1.0, 2.0])
    soil_ax = dataclasses.replace(jax.tree_util.tree_map(lambda _: None, s.soil), k_s=0)
    soils = dataclasses.replace(s.soil, k_s=ks)
    batch = simulate_batch(s.machine, soils, s.contact, s.controller, ref, in_axes=(None, soil_ax, None, None, None),
                           actuator="hydraulic")
    for i in range(3):
        one = simulate(s.machine, dataclasses.replace(s.soil, k_s=ks[i]), s.contact, s.controller, ref,
                       actuator="hydraulic", record=False).summary
        np.testing.assert_allclose(float(batch.mse[i]), float(one.mse), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(batch.drive.peak_p_head[i]), np.asarray(one.drive.peak_p_head), rtol=1e-9)
        np.testing.assert_allclose(float(batch.drive.pump_energy[i]), float(one.drive.pump_energy), rtol=1e-9)
        assert bool(batch.stalled[i]) == bool(one.stalled)


@pytest.mark.slow
def test_force_model_is_the_limit_of_a_stiff_fast_drive(slowed_dig):
    """Scaling the drive by ``k`` (bulk modulus and valve flows times ``k``, spool
    time constant and force-loop period over ``k``) moves the hydraulic dig onto
    the force model's: over the slowed dig's first 2 s (free air, then into the
    soil, no ram at a relief or a spool stop) the joint angles' largest
    difference falls with every doubling of ``k``, below 6e-4 rad at ``k = 4``
    (1.4e-3 at ``k = 1``), and the ram forces agree to 1.5 % of their peak."""
    from exdyn_jax.sim_options import SimOptions

    s, ref, _ = slowed_dig
    ref = jax.tree_util.tree_map(lambda a: a[:2000], ref)
    force = simulate(s.machine, s.soil, s.contact, s.controller, ref, actuator="force")
    peak = np.max(np.abs(np.asarray(force.ram_force)), axis=0)
    dq, df = [], []
    for k in (1, 2, 4):
        h = s.machine.hydraulics
        h = dataclasses.replace(h, bulk_modulus=h.bulk_modulus * k, valve_rated_flow=h.valve_rated_flow * k,
                                spool_time_constant=h.spool_time_constant / k)
        m = dataclasses.replace(s.machine, hydraulics=h)
        ctrl = dataclasses.replace(s.controller, inner=default_inner_loop(m, bandwidth=60.0 * k))
        # one step for all k, short enough for the stiffest (the pressure slopes grow as k^2)
        r = simulate(m, s.soil, s.contact, ctrl, ref, actuator="hydraulic", options=SimOptions.single(substeps=64))
        assert float(np.max(r.summary.drive.relief_time)) == 0.0
        assert float(np.max(r.summary.drive.spool_saturation_time)) == 0.0
        dq.append(float(np.max(np.abs(np.asarray(r.q - force.q)))))
        # after the first 0.1 s: the force model applies its first command at once, the drive builds it up
        df.append(float(np.max(np.abs(np.asarray(r.ram_force - force.ram_force))[100:] / peak)))
    assert dq[0] > dq[1] > dq[2], dq
    assert dq[2] < 6e-4 and dq[2] < 0.5 * dq[0], dq
    assert df[2] < 0.015 and df[2] < 0.6 * df[0], df


@pytest.mark.slow
def test_planned_paths_on_the_drive_match_the_sampled_ones(slowed_dig):
    """simulate_batch on the drive with per-sample dig plans given as paths
    (each instant evaluated inside the time loop, as the Monte-Carlo engine does
    for sampled cut depths) against the same plans sampled beforehand, with
    sensor noise on the joints and the pressures: equal to rounding, which the
    closed loop carries to about 1e-9."""
    from exdyn_jax.pytree import replace
    from exdyn_jax.reference import PathReference, PiecewisePath, dig_path, path_reference, sample_reference
    from exdyn_jax.simulation import simulate_batch

    s, _, _ = slowed_dig
    m, duration = s.machine, 0.8
    depths = np.array([0.4, 0.55])
    paths = [dig_path(replace(s.plan, cut_depth=np.float64(d))) for d in depths]
    sampled = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[sample_reference(m, p, s.rate, duration, check=False)
                                                                 for p in paths])
    grid = path_reference(paths[0], s.rate, duration)
    planned = PathReference(t=grid.t, path=PiecewisePath(breaks=paths[0].breaks, coeffs=jnp.stack([p.coeffs for p in paths])))
    soils = dataclasses.replace(s.soil, h=jnp.asarray(depths))
    soil_ax = dataclasses.replace(jax.tree_util.tree_map(lambda _: None, s.soil), h=0)
    ctrl = dataclasses.replace(s.controller, noise_q=np.full(3, 1e-5), noise_qd=np.full(3, 1e-4), noise_p=np.full(3, 0.05e6))
    key = jax.random.key(7)

    def run(ref, ref_ax):
        return jax.device_get(simulate_batch(m, soils, s.contact, ctrl, ref, in_axes=(None, soil_ax, None, None, ref_ax),
                                             nominal_soil=s.soil, key=key, actuator="hydraulic"))

    want = run(sampled, 0)
    got = run(planned, PathReference(t=None, path=PiecewisePath(breaks=None, coeffs=0)))
    np.testing.assert_allclose(got.mse, want.mse, rtol=1e-7)
    np.testing.assert_allclose(got.drive.peak_p_head, want.drive.peak_p_head, rtol=1e-7)
    np.testing.assert_allclose(got.drive.pump_energy, want.drive.pump_energy, rtol=1e-7)
    np.testing.assert_array_equal(got.reference_outside, [False, False])
    assert np.all(got.drive.peak_p_head[:, 0] > 5e6) and got.mse[0] != got.mse[1]  # the boom works; the plans differ
