"""The realistic tuning set, the step experiments on the hydraulic drive, and the feasibility front."""

import json
import math

import jax
import numpy as np
import pytest

from exdyn_jax.cli import main
from exdyn_jax.controller import second_order_gains
from exdyn_jax.kinematics import tip_position
from exdyn_jax.machine import koivo1996
from exdyn_jax.reference import default_dig_plan
from exdyn_jax.soil import silty_clay_1996
from tuning.experiments import (
    EDGE,
    Condition,
    dig_poses,
    ExperimentError,
    full_bucket,
    realistic_experiments,
    set_summary,
    simulate_steps,
)
from tuning.feasibility import DesignPoint, binding_limit, design_sweep, feasibility, miss_cause, pareto_front
from tuning.spec import TuningSpec


@pytest.fixture(scope="module")
def plant():
    m, soil = koivo1996(), silty_clay_1996()
    return m, soil, default_dig_plan(soil)


def test_the_realistic_set_has_large_steps_model_errors_a_full_bucket_noise_and_delay(plant):
    m, soil, plan = plant
    ex = realistic_experiments(m, plan, soil)
    groups = np.asarray(ex.joint)
    # 5 conditions x 3 poses x (3 joints x 3 steps + 3 edge steps)
    assert len(ex) == 180 and [int(np.sum(groups == g)) for g in range(4)] == [45, 45, 45, 45]
    joint_deg = sorted({round(math.degrees(v), 9) for v in ex.size[groups < EDGE]})
    assert joint_deg == [-2.0, 1.0, 5.0]
    assert sorted({round(v, 9) for v in ex.size[groups == EDGE]}) == [0.05, 0.1, 0.2]
    # one nominal experiment per group: the first step, drag middle, the first condition
    nominal = np.flatnonzero(ex.nominal)
    assert sorted(groups[nominal].tolist()) == [0, 1, 2, 3]
    assert all("drag-middle" in ex.labels[i] and "nominal model" in ex.labels[i] for i in nominal)
    # the model is wrong in masses, inertias and friction; up to a full bucket; free air and soil
    assert {float(v) for v in ex.inertia_offset} >= {0.1, -0.1, 0.25}
    assert 0.0 in set(ex.friction_scale.tolist()) and 1.0 not in set(ex.friction_scale.tolist())
    assert np.max(ex.payload) == pytest.approx(full_bucket(soil, plan)) and 1000 < full_bucket(soil, plan) < 1200
    assert np.any(ex.engaged) and np.any(~ex.engaged)
    # in the soil at rest, and stepped during a drag with a quarter bucket
    assert np.sum(ex.moving) == 36 and np.all(ex.engaged[ex.moving]) and set(ex.drag_speed[ex.moving].tolist()) == {0.3}
    assert np.any(ex.engaged & ~ex.moving) and all("dragging at 0.3 m/s" in ex.labels[i] for i in np.flatnonzero(ex.moving))
    assert ex.delay and np.all(ex.noise_q > 0) and np.all(ex.noise_qd > 0) and len(set(ex.seed.tolist())) == 180
    assert set_summary(ex) == "joint steps of 1-5 deg, edge steps of 5-20 cm, noisy sensors, one-sample delay"


def test_an_edge_step_moves_the_edge_along_the_dig_at_a_fixed_bucket_angle(plant):
    m, soil, plan = plant
    ex = realistic_experiments(m, plan, soil)
    for i in np.flatnonzero(ex.is_edge):
        q0, q1 = np.asarray(ex.q_operating[i]), np.asarray(ex.q_operating[i] + ex.step[i])
        moved = np.asarray(tip_position(m, q1)) - np.asarray(tip_position(m, q0))
        np.testing.assert_allclose(moved, ex.edge_step[i], atol=1e-9)
        assert ex.edge_step[i][1] == 0.0 and np.sum(q1) == pytest.approx(np.sum(q0), abs=1e-12)


@pytest.mark.parametrize(
    "options, fragment",
    [
        ({"joint_steps_deg": (1.0, 0.0)}, "joint_steps_deg"),
        ({"edge_steps": (math.nan,)}, "edge_steps"),
        ({"conditions": ()}, "conditions"),
        ({"conditions": (Condition("bad", -1.5, 0.0, 1.0, 0.0, None),)}, "conditions['bad']"),
        ({"conditions": (Condition("deep", 0.1, 0.0, 1.0, 0.0, -0.1),)}, "conditions['deep']: depth"),
        ({"conditions": (Condition("air", 0.1, 0.0, 1.0, 0.0, None, drag_speed=0.3),)}, "conditions['air']: a drag"),
        ({"joint_steps_deg": (80.0,)}, "leaves the joint limits"),
        ({"noise_q": -1.0}, "noise_q"),
    ],
)
def test_bad_realistic_options_are_named(plant, options, fragment):
    m, soil, plan = plant
    with pytest.raises(ExperimentError) as err:
        realistic_experiments(m, plan, soil, **options)
    assert fragment in str(err.value)


def test_the_final_value_is_where_the_loop_comes_to_rest(plant):
    """With a full bucket the controller does not know of and a model wrong in
    masses, inertias and friction, each response ends at the closed-loop
    equilibrium the experiments measure against (the model's inertias weigh
    its PD term; the plant carries the full bucket's capped volume)."""
    m, soil, plan = plant
    cond = Condition("light model, full bucket", -0.05, -0.1, 0.5, 1.0, None)
    ex = realistic_experiments(m, plan, soil, conditions=(cond,), noise_q=0.0, noise_qd=0.0, delay=False, edge_steps=(0.05,))
    r = jax.device_get(simulate_steps(m, soil, second_order_gains(0.10, 0.45, kf=0.9), ex, duration=3.0))
    ratio = r.y[:, -1] / r.target
    assert np.all(np.abs(ratio - 1.0) < 2e-3), {ex.labels[i]: float(ratio[i]) for i in np.flatnonzero(np.abs(ratio - 1) >= 2e-3)}
    # the model error is in the loop: another inertia offset changes the responses
    other = realistic_experiments(m, plan, soil, conditions=(Condition("x", -0.05, 0.2, 0.5, 1.0, None),), noise_q=0.0,
                                  noise_qd=0.0, delay=False, edge_steps=(0.05,))
    r2 = jax.device_get(simulate_steps(m, soil, second_order_gains(0.10, 0.45, kf=0.9), other, duration=0.3))
    assert np.max(np.abs(r2.y - r.y[:, :301])) > 1e-4


def test_on_the_drive_a_held_pose_with_a_full_bucket_stays_put(plant):
    """The drive starts at the rest pressures that hold the links and the
    payload, so a (vanishing) step leaves the pose where it is."""
    m, soil, plan = plant
    cond = Condition("full bucket", 0.1, 0.0, 1.0, 1.0, None)
    ex = realistic_experiments(m, plan, soil, conditions=(cond,), joint_steps_deg=(1e-9,), edge_steps=(), noise_q=0.0,
                               noise_qd=0.0, delay=False)
    r = jax.device_get(simulate_steps(m, soil, second_order_gains(0.10, 0.3, kf=0.9), ex, duration=0.2, actuator="hydraulic"))
    drift = np.max(np.abs(r.q - r.q[:, :1]))
    assert drift < 2e-5, drift
    assert r.relief_time.shape == (9, 3) and r.spool_saturation_time.shape == (9, 3) and np.all(r.relief_time == 0)
    force = jax.device_get(simulate_steps(m, soil, second_order_gains(0.10, 0.3, kf=0.9), ex, duration=0.05))
    assert force.relief_time is None and force.spool_saturation_time is None


def _dragging(plant, **options):
    m, soil, plan = plant
    cond = Condition("nominal model, quarter bucket", 0.10, 0.10, 0.8, 0.25, 0.10, drag_speed=0.3)
    return realistic_experiments(m, plan, soil, conditions=(cond,), poses={"drag-start": dig_poses(m, plan)["drag-start"]},
                                 noise_q=0.0, noise_qd=0.0, **options)


def _baseline_run(plant, ex, actuator, duration):
    """The step-free run of the moving experiments ``ex`` (one pose: one run)."""
    from tuning.experiments import drag_setup, experiment_substeps, simulate_runs, step_contact

    m, soil, _ = plant
    contact = step_contact(None)
    setup = drag_setup(m, soil, contact, ex, duration, 1000.0)
    assert len(setup.runs) == len(ex) + 1
    runs = simulate_runs(m, soil, contact, second_order_gains(0.10, 0.45, kf=0.9), setup, duration, 1000.0,
                         experiment_substeps(actuator, 1000.0), actuator)
    return jax.tree_util.tree_map(lambda x: np.asarray(x)[-1] if np.ndim(x) and np.shape(x)[0] == len(setup.runs) else x, runs)


def test_a_step_during_a_drag_settles_on_the_quasi_static_final_value(plant):
    """Stepped while the bucket drags through the soil at 0.3 m/s, each
    response (against the run without the step) ends on the final value that
    the two runs' quasi-static tracking errors give, although the step changes
    the cut: the bucket's final value is 10 % short of its step."""
    m, soil, plan = plant
    ex = _dragging(plant, joint_steps_deg=(5.0,), edge_steps=(0.2,))
    r = jax.device_get(simulate_steps(m, soil, second_order_gains(0.10, 0.45, kf=0.9), ex, duration=3.0))
    assert not np.any(r.diverged)
    ratio = r.y[:, -1] / r.target
    assert np.all(np.abs(ratio - 1) < 0.008), ratio
    assert np.all(np.abs(r.y[:, 0]) < 1e-12)  # both runs start together
    shift = r.target / ex.size
    assert shift[2] < 0.92 and np.max(np.abs(shift - 1)) > 0.08, shift
    # the run without the step drags at 0.3 m/s from the start, the soil reacting
    base = _baseline_run(plant, ex, "force", 0.05)
    tip = np.asarray([tip_position(m, q) for q in base.q[::10]])
    assert np.all(np.abs(np.linalg.norm(np.diff(tip, axis=0), axis=1) / 0.01 - 0.3) < 0.01)


def test_on_the_drive_a_drag_starts_in_steady_flow(plant):
    """On the drive the moving experiments start with the valves passing the
    drag's flow at the pressures that carry its load: the step-free run
    follows its drag without a start-up transient."""
    m, soil, plan = plant
    ex = _dragging(plant, joint_steps_deg=(1.0,), edge_steps=())
    base = _baseline_run(plant, ex, "hydraulic", 0.1)
    assert not base.diverged and np.all(base.relief_time == 0)
    tip = np.asarray([tip_position(m, q) for q in base.q[::20]])
    speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) / 0.02
    assert np.all(np.abs(speed - 0.3) < 0.01), speed


def _point(os_t, ts_t, worst_os, worst_ts):
    return DesignPoint(os_t, ts_t, None, {"boom": worst_os}, {"boom": worst_ts}, {"boom": worst_os}, {"boom": worst_ts},
                       {"boom": worst_os <= 12 and worst_ts <= 0.12}, {"boom": {"failing": 0}}, 0)


def test_the_front_keeps_the_designs_no_other_beats_in_both():
    pts = [_point(10, 0.1, 40.0, 0.3), _point(10, 0.2, 11.0, 0.35), _point(10, 0.3, 9.0, 0.5), _point(5, 0.2, 12.0, 0.4),
           _point(5, 0.3, 4.0, 0.6)]
    front = pareto_front(pts, "boom")
    assert [(p.overshoot_target, p.settling_target) for p in front] == [(10, 0.1), (10, 0.2), (10, 0.3), (5, 0.3)]


def test_each_miss_has_one_cause_and_the_group_the_most_frequent():
    spec = TuningSpec()
    both = {"valve opening": True, "ram force": True}
    assert miss_cause(both, 50.0, spec, True) == "valve opening"
    assert miss_cause({}, 50.0, spec, True) == "hydraulic resonance"
    assert miss_cause({}, 50.0, spec, False) == "model error and delay"
    assert miss_cause({}, 3.0, spec, True) == "inner force loop"
    assert miss_cause({}, 3.0, spec, False) == "soil or friction creep"
    assert binding_limit({"failing": 0}) is None
    assert binding_limit({"failing": 7, "ram force": 5, "valve opening": 2}) == "ram force"
    assert binding_limit({"failing": 6, "relief valve": 3, "valve opening": 3}) == "relief valve"


def test_the_sweep_reads_the_force_limit_and_the_best_settling(plant):
    """Three boom steps of 5 deg: at 0.1 s the design asks more force than the
    boom ram has; a slower design settles within the robust limit."""
    m, soil, plan = plant
    ex = realistic_experiments(m, plan, soil, joint_steps_deg=(5.0,), edge_steps=(), conditions=(
        Condition("nominal model", 0.10, 0.10, 0.8, 0.0, None),), noise_q=0.0, noise_qd=0.0)
    spec = TuningSpec(robust_settling_time=0.5)
    points = design_sweep(m, soil, ex, spec, settling_targets=(0.1, 0.3), duration=0.8)
    feas = feasibility(points, spec)
    boom = feas.rows["boom"]
    assert boom["binding_limit"] == "ram force" and boom["limit_counts"]["ram force"] >= 1
    fast, slow = points
    assert fast.worst_overshoot["boom"] > spec.robust_overshoot
    assert set(feas.rows) == {"boom", "arm", "bucket"}
    for name, row in feas.rows.items():
        if row["best_settling_s"] is not None:
            assert row["worst_overshoot_pct"] <= spec.robust_overshoot
    assert "ram force" in feas.table()
    with pytest.raises(ValueError, match="duration"):
        design_sweep(m, soil, ex, spec, settling_targets=(1.0,), duration=1.0)


@pytest.mark.slow
def test_tune_on_the_realistic_set_says_what_is_out_of_reach_and_draws_the_front(tmp_path, capsys):
    out = tmp_path / "tune"
    rc = main(["tune", "--no-progress", "--iterations", "2", "--compare", "none", "--no-dig-check", "--frontier",
               "--out", str(out)])
    assert rc == 1
    report = json.loads((out / "report.json").read_text())
    assert not report["met"] and report["experiments"]["set"] == "realistic" and report["experiments"]["count"] == 180
    assert report["gains"]["start"].startswith("the sweep's design nearest the robust limits")
    assert "NOT met (joint steps of 1-5 deg, edge steps of 5-20 cm, noisy sensors, one-sample delay)" in report["message"]
    feas = report["feasibility"]
    assert set(feas["groups"]) == {"boom", "arm", "bucket", "edge"} and not feas["feasible"]
    from tuning.feasibility import LIMITS

    assert all(row["binding_limit"] in LIMITS for row in feas["groups"].values())
    assert {"frontier.png", "frontier.csv", "steps.png", "report.json", "gains.toml", "steps.csv"} <= set(report["files"])
    assert (out / "frontier.png").stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "feasibility within 12 % worst overshoot" in text and "binding limit" in text


@pytest.mark.slow
def test_on_the_drive_the_tuner_differentiates_the_inner_loop_bandwidth(plant):
    """The fourth log-gain of a joint, its force loop's bandwidth, has the
    derivative finite differences of the simulation give."""
    from tuning.experiments import nominal_experiments, step_contact
    from tuning.tuner import inner_bandwidths, log_gains, metrics_and_jacobians

    m, soil, plan = plant
    ex = nominal_experiments(m, plan, sizes=(1e-2, 1.2e-3, 5e-3))
    ex = type(ex)(q_operating=ex.q_operating[:1], step=ex.step[:1], mass_offset=ex.mass_offset[:1], payload=ex.payload[:1],
                  depth=ex.depth[:1], joint=ex.joint[:1], nominal=ex.nominal[:1], labels=ex.labels[:1])
    theta = np.concatenate([log_gains(second_order_gains(0.10, 0.3, kf=0.9)), np.log(inner_bandwidths(m, None))[None, :]])
    contact = step_contact(None)

    def run(th):
        return metrics_and_jacobians(m, soil, contact, jax.numpy.asarray(th), ex, "acceleration", 0.02, 0.05, 0.15, 1000.0,
                                     16, "hydraulic", None)

    jac, aux = run(theta)
    assert jac.shape == (1, 3, 4)
    h = 1e-5
    up, down = theta.copy(), theta.copy()
    up[3, 0] += h
    down[3, 0] -= h
    fd = (np.asarray(run(up)[1][0]) - np.asarray(run(down)[1][0])) / (2 * h)
    # the late error (third metric) is smooth in the gains; it must move with the inner bandwidth
    assert abs(fd[0, 2]) > 1e-6
    np.testing.assert_allclose(np.asarray(jac)[0, 2, 3], fd[0, 2], rtol=1e-4)


def test_the_tuner_starts_from_the_sweeps_design_nearest_the_limits():
    from tuning.feasibility import best_start, spec_excess

    spec = TuningSpec()
    far = _point(10, 0.1, 200.0, 0.3)
    near = _point(2, 0.3, 12.5, 0.3)
    inside = _point(2, 0.45, 8.0, 0.11)
    assert spec_excess(inside, spec) == 0.0
    assert spec_excess(near, spec) == pytest.approx(0.5 / 0.5 + (0.3 - 0.12) / 0.005)
    assert best_start([far, near, inside], spec) is inside
    assert best_start([far, near], spec) is near
