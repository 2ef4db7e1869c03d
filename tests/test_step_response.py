"""Step-response metrics and closed-loop joint steps (exdyn_jax.step_response), float64."""

import math

import control
import numpy as np
import pytest

from exdyn_jax import step_response as sr
from exdyn_jax.controller import Controller, PAPER_KD, PAPER_KP, damping_for_overshoot, second_order_gains
from exdyn_jax.reference import default_dig_plan
from exdyn_jax.scenario import drag_pose
from exdyn_jax.soil import silty_clay_1996

KEYS = ("RiseTime", "SettlingTime", "SettlingMin", "SettlingMax", "Overshoot", "Undershoot", "Peak", "PeakTime", "SteadyStateValue")


def _second_order(zeta, wn, t_end, n=4001):
    t = np.linspace(0.0, t_end, n)
    return t, sr.second_order_step(zeta, wn, t)


def _assert_same_as_control(t, y, yfinal=None, threshold=0.02, limits=(0.1, 0.9)):
    kwargs = dict(SettlingTimeThreshold=threshold, RiseTimeLimits=limits)
    if yfinal is not None:
        kwargs["yfinal"] = yfinal
    ref = control.step_info(y, t, **kwargs)
    ours = sr.step_info(t, y, target=yfinal, settling_threshold=threshold, rise_limits=limits).as_control_dict()
    for k in KEYS:
        np.testing.assert_allclose(ours[k], ref[k], rtol=1e-13, atol=0.0, equal_nan=True, err_msg=k)
    return ref


# ----------------------------------------------------------------------------- metrics vs python-control


@pytest.mark.parametrize("yfinal", [None, 1.0])
def test_underdamped_matches_control_and_theory(yfinal):
    zeta, wn = 0.3, 10.0
    t, y = _second_order(zeta, wn, 6.0, 60001)
    ref = _assert_same_as_control(t, y, yfinal)
    # and both agree with the analytic overshoot (sampling at 0.1 ms resolves the peak)
    assert ref["Overshoot"] == pytest.approx(100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)), rel=1e-6)
    assert ref["PeakTime"] == pytest.approx(math.pi / (wn * math.sqrt(1 - zeta**2)), abs=1e-4)


def test_overdamped_matches_control():
    t, y = _second_order(2.0, 5.0, 6.0)
    ref = _assert_same_as_control(t, y, 1.0)
    assert ref["Overshoot"] == 0.0 and math.isfinite(ref["SettlingTime"])


def test_never_settles_matches_control():
    # lightly damped: still ringing outside the 2 % band at the end of the horizon
    t, y = _second_order(0.02, 20.0, 2.0)
    ref = _assert_same_as_control(t, y, 1.0)
    assert math.isnan(ref["SettlingTime"])
    info = sr.step_info(t, y, target=1.0)
    assert not info.settled and math.isnan(info.settling_time)


@pytest.mark.parametrize("threshold, limits", [(0.05, (0.05, 0.95)), (0.01, (0.2, 0.8))])
def test_custom_band_and_rise_limits_match_control(threshold, limits):
    t, y = _second_order(0.45, 30.0, 1.0)
    _assert_same_as_control(t, y, 1.0, threshold, limits)


def test_negative_noisy_step_matches_control():
    rng = np.random.default_rng(1)
    t, y = _second_order(0.6, 12.0, 3.0, 3001)
    y = -0.02 * y + 2e-5 * rng.standard_normal(y.shape)
    _assert_same_as_control(t, y, -0.02)
    _assert_same_as_control(t, y)  # final value = last sample


def test_offset_and_step_time():
    """y0 and t_step shift the response; the metrics are those of the shifted one."""
    t, y = _second_order(0.5, 8.0, 3.0)
    base = sr.step_info(t, y, target=1.0)
    moved = sr.step_info(t + 2.5, y + 7.0, target=1.0, y0=7.0, t_step=2.5)
    for a, b in zip(base, moved):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, equal_nan=True)
    assert base.steady_state_error == pytest.approx(1.0 - y[-1], abs=1e-15)
    assert sr.percent_overshoot(t, y, target=1.0) == base.overshoot
    assert sr.settling_time(t, y, target=1.0) == base.settling_time
    assert sr.rise_time(t, y, target=1.0) == base.rise_time
    assert sr.peak(t, y, target=1.0) == (base.peak, base.peak_time)


def test_band_edge_counts_as_outside():
    t = np.arange(6) * 0.1
    y = np.array([0.0, 0.5, 1.02, 1.0, 1.0, 1.0])
    # 1.02 is exactly on the 2 % edge: outside, so the response settles at the next sample
    assert sr.step_info(t, y, target=1.0).settling_time == pytest.approx(0.3)
    assert control.step_info(y, t, yfinal=1.0)["SettlingTime"] == pytest.approx(0.3)


def test_metric_errors():
    t = np.linspace(0, 1, 11)
    with pytest.raises(ValueError, match="non-zero"):
        sr.step_info(t, np.zeros(11))
    with pytest.raises(ValueError, match="one length"):
        sr.step_info(t, np.zeros(10), target=1.0)
    with pytest.raises(ValueError, match="finite"):
        sr.step_info(t, np.full(11, np.nan), target=1.0)
    # never reaching 90 %: rise time NaN (python-control raises IndexError here)
    assert math.isnan(sr.step_info(t, 0.5 * np.ones(11), target=1.0).rise_time)


def test_ideal_second_order_numbers():
    printed = sr.ideal_second_order(PAPER_KD / (2 * math.sqrt(PAPER_KP)), math.sqrt(PAPER_KP))
    assert printed.zeta == pytest.approx(0.5004, abs=1e-4) and printed.wn == pytest.approx(799.29, abs=0.01)
    assert printed.overshoot == pytest.approx(16.27, abs=0.01)
    assert printed.settling_time == pytest.approx(0.0101, abs=2e-4)
    assert printed.settling_envelope == pytest.approx(0.00978, abs=1e-4)
    z = damping_for_overshoot(0.10)
    design = sr.ideal_second_order(z, -math.log(0.02) / (z * 0.1))
    assert design.overshoot == pytest.approx(10.0, abs=1e-9)
    # the exact 2 % settling time is a little shorter than the envelope's 0.1 s
    assert 0.085 < design.settling_time < 0.1 and design.settling_envelope == pytest.approx(0.1)
    # sampled computed-torque loop tends to the continuous one as wn T -> 0
    fine = sr.sampled_pd_metrics(design.wn**2, 2 * z * design.wn, 1e-5, 0.3)
    assert fine.overshoot == pytest.approx(10.0, abs=0.01)


# ----------------------------------------------------------------------------- closed-loop steps


@pytest.fixture(scope="module")
def q_op(machine):
    return drag_pose(machine, default_dig_plan(silty_clay_1996()))


@pytest.mark.slow
def test_second_order_step_exact_model(machine, q_op):
    """Second-order acceleration-space gains, exact nominal model, unsaturated step.

    Measured (1 kHz, 0.5 s): overshoot 10.32-10.57 %, 2 % settling 0.088-0.089 s for steps of
    1e-3 rad (bucket: 10.32 % / 0.088 s at 0.01 rad), against 10.31 % / 0.088 s of the ideal
    sampled loop (double integrator, zero-order hold, 1 kHz) and 10.00 % / 0.0895 s continuous.
    The extra few tenths of a percent on the arm and bucket come from the Coulomb friction
    (tanh, 0.01 rad/s scale) that the held torque compensates only at the sample instants.
    """
    gains = second_order_gains(0.10, 0.1, space="acceleration")
    ctrl = Controller(gains=gains, mass_offset=0.0)
    ideal = sr.sampled_pd_metrics(float(gains.kp[0]), float(gains.kd[0]), 1e-3, 0.5)
    assert ideal.overshoot == pytest.approx(10.31, abs=0.01) and ideal.settling_time == pytest.approx(0.088)
    for joint, size in ((0, 1e-3), (1, 1e-3), (2, 1e-3), (2, 0.01), (1, -1e-3)):
        exp = sr.joint_step_experiment(machine, ctrl, joint, size, q_op)
        assert not exp.any_saturated
        assert exp.t[0] == 0.0 and exp.t.shape == (501,) and np.all(exp.reference == size)
        assert exp.response[0] == 0.0
        info = exp.info()
        assert info.overshoot == pytest.approx(ideal.overshoot, abs=0.5), (joint, size)
        assert info.settling_time == pytest.approx(ideal.settling_time, abs=0.0025), (joint, size)
        assert info.rise_time == pytest.approx(ideal.rise_time, abs=0.0015)
        assert abs(info.steady_state_error) < 1e-6 * abs(size)
        # computed torque decouples: the other joints barely move
        others = np.delete(np.abs(exp.q - q_op).max(axis=0), joint)
        assert np.all(others < 0.01 * abs(size))


def test_step_experiment_errors(machine, q_op):
    ctrl = Controller(gains=second_order_gains())
    with pytest.raises(ValueError, match="joint"):
        sr.joint_step_experiment(machine, ctrl, 3, 0.01, q_op)
    with pytest.raises(ValueError, match="joint limits"):
        sr.joint_step_experiment(machine, ctrl, "boom", 5.0, q_op)


@pytest.fixture(scope="module")
def report():
    return sr.printed_gain_step_report()


@pytest.mark.slow
def test_printed_gain_report(report):
    """The report at 0.01 rad from the drag pose, +10 % nominal masses (measured values).

    * paper-acceleration: the 0.01 rad step saturates every ram (the unsaturated limit is
      7e-6 / 3e-5 / 1.4e-4 rad for boom / arm / bucket) and overshoots 77-106 %. Below the
      limit the overshoot is 28.3-28.9 %, that of the ideal loop sampled at 1 kHz (29.1 %:
      wn T = 0.8), not the continuous 16.3 %.
    * paper-torque: unsaturated, 61-138 % overshoot, boom and arm not settled in 0.5 s.
    * second-order (both spaces): bucket unsaturated, ~8-10 % and ~0.09-0.11 s.
    """
    print("\n" + report.table())
    assert len(report.rows) == 12
    ideal = {(i.name.split()[0], i.note.split(",")[0]): i for i in report.ideal}
    assert ideal[("printed", "continuous")].overshoot == pytest.approx(16.27, abs=0.01)
    assert ideal[("printed", "continuous")].settling_time == pytest.approx(0.010, abs=3e-4)
    sampled = ideal[("printed", "sampled at 1000 Hz")]
    assert sampled.overshoot == pytest.approx(29.08, abs=0.02)
    for joint in range(3):
        acc = report.row("paper-acceleration", joint)
        assert acc.saturated and acc.linear_limit < 2e-4 and not acc.linear_saturated
        assert acc.overshoot > 50.0
        assert acc.linear_overshoot == pytest.approx(sampled.overshoot, abs=1.5)
        assert acc.linear_overshoot > ideal[("printed", "continuous")].overshoot + 10
        assert acc.linear_settling_time == pytest.approx(sampled.settling_time, abs=0.002)
        tq = report.row("paper-torque", joint)
        assert not tq.saturated and tq.overshoot > 50.0
        so = report.row("second-order", joint)
        assert so.linear_overshoot == pytest.approx(10.0, abs=1.5)
        assert so.linear_settling_time == pytest.approx(0.09, abs=0.01)
    assert math.isnan(report.row("paper-torque", "boom").settling_time)
    assert not report.row("second-order", "bucket").saturated
    assert report.row("second-order", "bucket").overshoot == pytest.approx(10.0, abs=0.5)
    assert report.row("second-order", "boom").saturated  # 0.01 rad is 10x the boom's unsaturated limit
    table = report.table()
    assert table.count("unsettled") >= 2 and "ideal loops" in table
