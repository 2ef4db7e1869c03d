"""Gain tuning: metrics, spec validation, experiments, and `exdyn tune` end to end."""

from __future__ import annotations

import csv
import json
import math

import jax
import numpy as np
import pytest

from exdyn_jax.cli import main
from exdyn_jax.config_io import load_gains
from exdyn_jax.controller import Gains, nominal_machine, second_order_gains
from exdyn_jax.dynamics import gravity_torques, mass_matrix
from exdyn_jax.machine import koivo1996
from exdyn_jax.reference import default_dig_plan
from exdyn_jax.soil import silty_clay_1996
from exdyn_jax.step_response import second_order_step
from tuning.experiments import (
    ExperimentError,
    closed_loop_equilibrium,
    dig_poses,
    make_experiments,
    simulate_steps,
)
from tuning.metrics import (
    exact_metrics,
    smooth_max,
    smooth_overshoot,
    smooth_settling_time,
)
from tuning.spec import SpecError, TuningSpec

control = pytest.importorskip("control")


@pytest.fixture(autouse=True)
def _x64():
    prev = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)


def _responses():
    t = np.arange(0.0, 0.3, 1e-3)
    zw = [(0.5912, 66.2), (0.45, 90.0), (0.8, 50.0), (0.3, 40.0)]
    return t, np.stack([second_order_step(z, w, t) for z, w in zw])


def test_exact_metrics_equal_python_control():
    t, y = _responses()
    scale = np.array([1e-3, 2.0, 0.5, 1.0])
    m = exact_metrics(t, y * scale[:, None], scale)
    for i in range(y.shape[0]):
        ref = control.step_info(y[i] * scale[i], t, yfinal=scale[i], SettlingTimeThreshold=0.02)
        assert m.overshoot[i] == pytest.approx(ref["Overshoot"], rel=1e-12, abs=1e-12)
        assert m.rise_time[i] == pytest.approx(ref["RiseTime"], rel=1e-12)
        if m.settled[i]:
            assert m.settling_time[i] == pytest.approx(ref["SettlingTime"], rel=1e-12)


def test_smooth_metrics_tend_to_the_exact_ones():
    t, y = _responses()
    exact = exact_metrics(t, y, np.ones(len(y)))
    os_ = np.asarray(smooth_overshoot(y, temperature=1e-5))
    np.testing.assert_allclose(os_, exact.overshoot, atol=0.01)  # percentage points
    ts = np.asarray(smooth_settling_time(t, y, band=0.02, width=1e-5, temperature=1e-5))
    settled = exact.settled
    # the smooth one locates the last exit, the exact one the first sample inside: one sample apart at most
    assert np.all(np.abs(ts[settled] - exact.settling_time[settled]) <= 1.01e-3)
    # overdamped responses still have an overshoot gradient (no clipping at zero)
    grad = jax.grad(lambda s: smooth_overshoot(s * np.asarray(y[2]) / np.max(y[2]) * 0.9))(1.0)
    assert grad > 0


def test_smooth_max_bounds():
    x = np.array([1.0, 3.0, 2.5, -4.0])
    for tau in (1.0, 0.1, 0.01):
        v = float(smooth_max(x, tau))
        assert 3.0 <= v <= 3.0 + tau * math.log(len(x)) + 1e-12


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"overshoot": 0.0}, "overshoot"),
        ({"overshoot": -5.0}, "overshoot"),
        ({"overshoot": 100.0}, "overshoot"),
        ({"settling_time": 0.0}, "settling_time"),
        ({"settling_time": -0.1}, "settling_time"),
        ({"band": 0.0}, "band"),
        ({"overshoot_tolerance": 0.0}, "overshoot_tolerance"),
        ({"robust_overshoot": 9.0}, "robust_overshoot"),
        ({"robust_settling_time": 0.05}, "robust_settling_time"),
        ({"settling_time": float("nan")}, "settling_time"),
    ],
)
def test_invalid_spec_names_the_option(kwargs, name):
    with pytest.raises(SpecError, match=f"^{name}:"):
        TuningSpec(**kwargs)


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--overshoot", "100"], "--overshoot"),
        (["--overshoot", "-1"], "--overshoot"),
        (["--settling", "0"], "--settling"),
        (["--robust-overshoot", "5"], "--robust-overshoot"),
        (["--set", "small-signal", "--mass-offsets", "a,b"], "--mass-offsets"),
        (["--set", "small-signal", "--steps", "1e-3,2e-3"], "--steps"),
        (["--payload", "20"], "--payload: applies to '--set small-signal' only"),
        (["--machine", "nope.toml"], "--machine"),
        (["--horizon", "0.1"], "--horizon"),
        (["--compare", "nope"], "--compare"),
    ],
)
def test_cli_bad_input_is_one_clear_error(tmp_path, capsys, argv, fragment):
    out = tmp_path / "tune"
    assert main(["tune", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("exdyn tune: error:") and fragment in err
    assert not out.exists()


def test_experiment_validation():
    m = koivo1996()
    poses = dig_poses(m, default_dig_plan(silty_clay_1996()))
    with pytest.raises(ExperimentError, match="payloads"):
        make_experiments(m, poses, payloads=(-1.0,))
    with pytest.raises(ExperimentError, match="sizes"):
        make_experiments(m, poses, sizes=(0.0, 1e-3, 1e-3))
    with pytest.raises(ExperimentError, match="nominal_pose"):
        make_experiments(m, poses, nominal_pose="nowhere")
    with pytest.raises(ExperimentError, match="poses"):
        make_experiments(m, {"far": np.array([3.0, 0.0, 0.0])})


@pytest.mark.slow
def test_experiments_start_at_rest_and_end_at_the_final_value():
    """Held reference (step 0): the loop stays at its rest pose; stepped: the
    response ends at the equilibrium of the stepped reference."""
    m, soil = koivo1996(), silty_clay_1996()
    poses = dig_poses(m, default_dig_plan(soil))
    kinds = dict(mass_offsets=(0.1,), payloads=(0.0, 20.0), depths=(None,))
    ex = make_experiments(m, {"drag-middle": poses["drag-middle"]}, **kinds)
    gains = second_order_gains(0.1, 0.1, kf=0.9)
    res = simulate_steps(m, soil, gains, ex, duration=0.6)
    y, target = np.asarray(res.y), np.asarray(res.target)
    assert y.shape == (6, 601)
    np.testing.assert_allclose(y[:, 0], 0.0, atol=1e-15)
    np.testing.assert_allclose(y[:, -1], target, rtol=1e-5)
    # the mass mismatch leaves a static offset, so the final value is not exactly the step
    assert np.all(np.abs(target / ex.size - 1) < 1e-3)
    # the same set of experiments and duration: the compiled program is reused
    hold = make_experiments(m, {"drag-middle": poses["drag-middle"]}, sizes=(1e-12, 1e-12, 1e-12), **kinds)
    q = np.asarray(simulate_steps(m, soil, gains, hold, duration=0.6).q)
    assert np.max(np.abs(q - q[:, :1])) < 1e-9


def test_scenario_steps_run_the_scenarios_parts():
    """The step experiments of a dig scenario: poses along its plan's drag, run on
    its machine, soil, contact and gains; the same responses as simulate_steps
    given those parts."""
    from exdyn_jax import replace
    from exdyn_jax.scenario import paper_scenario
    from tuning.experiments import nominal_experiments, scenario_experiments, scenario_steps, step_contact

    scen = paper_scenario("second-order")
    ex = scenario_experiments(scen, robust=False)
    want_ex = nominal_experiments(scen.machine, scen.plan)
    np.testing.assert_array_equal(ex.q_operating, want_ex.q_operating)
    assert ex.labels == want_ex.labels
    got = scenario_steps(scen, ex, duration=0.05)
    want = simulate_steps(scen.machine, scen.soil, scen.controller.gains, ex, contact=scen.contact, duration=0.05)
    for a, b in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert step_contact(scen.contact).payload
    with pytest.raises(ExperimentError, match="need a soil"):
        scenario_steps(replace(scen, soil=None), ex)


@pytest.mark.slow
@pytest.mark.parametrize("space", ["acceleration", "torque"])
@pytest.mark.parametrize("settling, payload", [(0.1, 20.0), (0.5, 300.0)])
def test_closed_loop_equilibrium_balances_gravity_and_differentiates(space, settling, payload):
    """The rest pose solves the statics of the simulator's own recursion (not the
    closed forms it is computed with), and its derivative with respect to the
    gains is the implicit one (finite differences agree, forward and reverse)."""
    from jax.test_util import check_grads

    m = koivo1996()
    q_d = np.asarray(dig_poses(m, default_dig_plan(silty_clay_1996()))["drag-end"])
    gains = second_order_gains(0.1, settling, kf=0.9, space=space, machine=m, q_operating=q_d)
    offset = 0.15
    q = np.asarray(closed_loop_equilibrium(m, gains, offset, q_d, payload))
    nominal = nominal_machine(m, offset)
    kp = np.asarray(gains.kp)
    if space == "acceleration":
        command = np.asarray(mass_matrix(nominal, q)) @ (kp * (q_d - q)) + np.asarray(gravity_torques(nominal, q))
    else:
        command = kp * (q_d - q) + np.asarray(gravity_torques(nominal, q_d))
    g = np.asarray(gravity_torques(m, q, payload_mass=payload))
    assert np.max(np.abs(q - q_d)) > 1e-5  # a real static offset (soft gains, heavy payload: about 10 mrad)
    np.testing.assert_allclose(command, g, rtol=0, atol=1e-9 * np.max(np.abs(g)))
    # both rows at once: a step's start and end
    both = np.asarray(closed_loop_equilibrium(m, gains, offset, np.stack([q_d, q_d + 1e-3]), payload))
    np.testing.assert_array_equal(both[0], q)

    def rest(log_kp):
        return closed_loop_equilibrium(m, Gains(jax.numpy.exp(log_kp), gains.kd, gains.kf, space), offset, q_d, payload)

    check_grads(rest, (np.log(kp),), order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-9, rtol=1e-5)


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """One full `exdyn tune` run on the small-signal set (108 experiments), otherwise the defaults."""
    prev = bool(jax.config.read("jax_enable_x64"))
    out = tmp_path_factory.mktemp("tune") / "run"
    rc = main(["tune", "--set", "small-signal", "--no-progress", "--out", str(out)])
    jax.config.update("jax_enable_x64", prev)
    return rc, out


@pytest.mark.slow
def test_tune_meets_the_spec_nominal_and_robust(tuned):
    rc, out = tuned
    report = json.loads((out / "report.json").read_text())
    assert rc == 0 and report["met"], report["message"]
    rows = report["experiments"]["after"]
    assert len(rows) >= 64
    for r in rows:
        if r["nominal"]:
            assert abs(r["overshoot_pct"] - 10.0) <= 0.5, r
            assert r["settling_time_s"] is not None and r["settling_time_s"] <= 0.100 + 1e-12, r
        assert r["overshoot_pct"] <= 12.0, r
        assert r["settling_time_s"] is not None and r["settling_time_s"] <= 0.120 + 1e-12, r
    assert {r["joint"] for r in rows if r["nominal"]} == {"boom", "arm", "bucket"}
    # the force gains stay at or below the bound that keeps the dig's force loop sane
    assert max(report["gains"]["after"]["kf"]) <= 0.9 + 1e-12


@pytest.mark.slow
def test_tune_reports_the_printed_gains_and_the_dig(tuned):
    rc, out = tuned
    report = json.loads((out / "report.json").read_text())
    paper = report["compared"]["paper-acceleration"]
    # as computed-torque gains the printed Kp, Kv overshoot far beyond the spec on these steps
    assert not paper["met"] and max(w["overshoot"] for w in paper["worst"].values()) > 50.0
    assert not report["compared"]["paper-torque"]["met"]
    dig = report["dig_check"]
    assert set(dig) == {"start", "tuned", "paper-acceleration", "paper-torque"}
    assert not dig["tuned"]["diverged"] and not dig["tuned"]["stalled"]
    # mm-level tracking in the dig (the unstable force-feedback regime, Kf >= 0.95, gives ~1e-5)
    assert dig["tuned"]["mse_rad2"] < 1e-6 and dig["tuned"]["max_tip_error_z_m"] < 0.01


@pytest.mark.slow
def test_tune_outputs_recompute_and_feed_dig(tuned, tmp_path):
    rc, out = tuned
    report = json.loads((out / "report.json").read_text())
    assert sorted(report["files"]) == ["gains.toml", "report.json", "steps.csv", "steps.png"]
    cfg = load_gains(out / "gains.toml")
    np.testing.assert_allclose(np.asarray(cfg.gains.kp), report["gains"]["after"]["kp"], rtol=1e-12)
    # anyone can recompute the metrics from steps.csv
    with open(out / "steps.csv", newline="") as f:
        data = list(csv.DictReader(f))
    rows = report["experiments"]["after"]
    for i in (0, len(rows) // 2, len(rows) - 1):
        sel = [d for d in data if d["gains"] == "after" and int(d["experiment"]) == i]
        assert sel[0]["label"] == rows[i]["label"]
        t = np.array([float(d["t_s"]) for d in sel])
        y = np.array([float(d["response_rad"]) for d in sel])
        final = float(sel[0]["final_value_rad"])
        m = exact_metrics(t, y[None, :], np.array([final]))
        assert m.overshoot[0] == pytest.approx(rows[i]["overshoot_pct"], abs=1e-9)
        ref = control.step_info(y, t, yfinal=final)
        assert m.overshoot[0] == pytest.approx(ref["Overshoot"], abs=1e-9)
    assert (out / "steps.png").stat().st_size > 10_000
    dig_out = tmp_path / "dig"
    assert main(["dig", "--gains", str(out / "gains.toml"), "--duration", "0.3", "--out", str(dig_out)]) == 0
    summary = json.loads((dig_out / "summary.json").read_text())
    np.testing.assert_allclose(summary["controller"]["kp"], report["gains"]["after"]["kp"], rtol=1e-12)


@pytest.mark.slow
def test_infeasible_target_reports_the_binding_constraint(tmp_path, capsys):
    """A settling time the ram force limits cannot deliver ends with the best gains and the binding constraint."""
    out = tmp_path / "tune"
    rc = main([
        "tune", "--set", "small-signal", "--no-progress", "--settling", "0.01", "--robust-settling", "0.012", "--horizon", "0.05",
        "--mass-offsets", "0.1", "--payload", "0", "--soil-depth", "0", "--iterations", "3", "--compare", "none",
        "--no-dig-check", "--out", str(out),
    ])
    assert rc == 1
    report = json.loads((out / "report.json").read_text())
    assert not report["met"]
    assert any("settling" in b for b in report["binding"])
    assert "NOT met" in capsys.readouterr().out
    assert load_gains(out / "gains.toml").gains.space == "acceleration"


@pytest.mark.slow
def test_adam_lowers_the_objective_on_the_nominal_steps():
    """The optax path: Adam steps on the same residuals, from a detuned start."""
    from tuning.experiments import nominal_experiments
    from tuning.tuner import TunerOptions, tune

    m, soil = koivo1996(), silty_clay_1996()
    ex = nominal_experiments(m, default_dig_plan(soil))
    start = second_order_gains(0.25, 0.1, kf=0.5)  # about 25 % overshoot: far from the spec
    opts = TunerOptions(method="adam", iterations=8, learning_rate=0.05, design_start=False)  # Adam's own steps only; the default horizon: the paper-gains test below reuses the compiled program
    res = tune(m, soil, ex, start, TuningSpec(), options=opts)
    obj = res.history.objective
    assert len(obj) == 8 or res.met
    assert min(obj) < 0.5 * obj[0]
    assert max(res.metrics.overshoot) < max(res.initial_metrics.overshoot)


@pytest.mark.slow
@pytest.mark.parametrize("start", ["paper-acceleration", "second-order-torque"])
def test_tune_meets_the_spec_from_the_paper_gains_and_in_torque_space(start):
    """From the printed gains (poles near the 1 kHz sampling limit: tens of per
    cent overshoot) the search continues from the second-order design; in torque
    space the exact values drive the last milliseconds of settling."""
    from exdyn_jax.scenario import drag_pose, named_gains
    from tuning.experiments import nominal_experiments
    from tuning.tuner import tune

    m, soil = koivo1996(), silty_clay_1996()
    plan = default_dig_plan(soil)
    ex = nominal_experiments(m, plan)
    gains = named_gains(start, m, drag_pose(m, plan))
    res = tune(m, soil, ex, gains, TuningSpec())
    assert res.met, res.message
    assert res.gains.space == gains.space
    assert np.all(np.abs(res.metrics.overshoot - 10.0) <= 0.5)
    assert np.all(res.metrics.settling_time <= 0.100)
    if start == "paper-acceleration":
        assert max(res.initial_metrics.overshoot) > 20.0  # the printed gains are far from the spec


def test_the_report_names_what_was_checked():
    """A met spec is reported as checked: the nominal experiments against the
    spec, the others against the robust limits only, with the count of those
    outside the nominal limits, the step sizes and whether a ram saturated."""
    from tuning.experiments import StepExperiments
    from tuning.metrics import ExactMetrics
    from tuning.spec import TuningSpec, check_spec
    from tuning.tuner import describe_outcome

    ex = StepExperiments(q_operating=np.zeros((4, 3)), step=np.array([[1e-3, 0, 0], [-2e-3, 0, 0], [0, 5e-3, 0], [0, 0, 3e-4]]),
                         mass_offset=np.full(4, 0.1), payload=np.zeros(4), depth=np.full(4, -1.0), joint=(0, 0, 1, 2),
                         nominal=(True, False, True, True), labels=("a", "b", "c", "d"))
    ones = np.ones(4, bool)
    metrics = ExactMetrics(overshoot=np.array([10.2, 11.5, 9.8, 10.0]), settling_time=np.array([0.09, 0.11, 0.1, 0.08]),
                           rise_time=np.zeros(4), steady_state_error=np.zeros(4), peak_time=np.zeros(4), settled=ones)
    spec = TuningSpec()
    check = check_spec(spec, ex, metrics, 0.3)
    assert check.met
    msg = describe_outcome(check, np.full(4, 0.5), np.zeros(4, bool), ex, spec, metrics, 0.3)
    assert "every experiment" not in msg
    assert "3 nominal experiments" in msg and "the other 1" in msg and "1 of them outside the nominal limits" in msg
    assert "joint steps of 0.3-5 mrad" in msg and "exact sensors, no delay" in msg and "small-signal" in msg
    saturated = describe_outcome(check, np.array([0.5, 1.0, 0.2, 0.3]), np.zeros(4, bool), ex, spec, metrics, 0.3)
    assert "force limits (large-step; peak force / limit 1.000)" in saturated and "small-signal" not in saturated
