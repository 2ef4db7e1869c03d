"""Loading recorded digs for identification: checks, conversions, smoothing, windows.

The physical checks use one short simulated dig (1.5 s at 1 kHz through the
soil entry and the start of the drag, the paper's machine and soil, the
second-order controller), written as records with
:func:`exdyn_jax.records.record_from_simulation` / :func:`write_record`. The
validation errors use small hand-written CSV files, one defect each.
"""

from __future__ import annotations

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax import scenario as sc
from exdyn_jax.dynamics import forward_dynamics
from exdyn_jax.machine import save_machine
from exdyn_jax.rams import ram_lengths, ram_lever_arms
from exdyn_jax.records import DigRecord, RecordError, forces_to_pressures, record_from_simulation, sidecar_path, write_record
from exdyn_jax.reference import Reference
from exdyn_jax.simulation import rollout, simulate
from exdyn_jax.soil import SoilContact
from identification.data import (
    DigLog,
    LogError,
    Smoothing,
    joint_angles_from_ram_lengths,
    load_log,
    load_logs,
    log_from_record,
    resample,
    smooth_and_differentiate,
    split_windows,
)

# slice of the default 5 s dig: from 0.6 s (above the ground) through the
# entry into the soil (about 1 s) to 2.1 s (drag under way)
SLICE = slice(600, 2101)


# ----------------------------------------------------------------------------- the simulated dig


@pytest.fixture(scope="module")
def dig():
    """A simulated dig (SimResult, NumPy), its scenario and the accelerations
    ``forward_dynamics`` gives from the recorded state and forces."""
    s = sc.paper_scenario("second-order")
    ref = sc.plan_reference(s)
    part = Reference(*(np.asarray(a)[SLICE] for a in ref))
    result = jax.device_get(simulate(s.machine, s.soil, s.contact, s.controller, part))
    assert not bool(result.summary.diverged)
    m = s.machine

    def acc(q, qd, f, f_tip):
        return forward_dynamics(m, q, qd, ram_lever_arms(m, q) * f, f_tip=f_tip)

    qdd = np.asarray(jax.jit(jax.vmap(acc))(result.q, result.qd, result.ram_force, result.f_tip))
    return s, result, qdd


@pytest.fixture(scope="module")
def files(dig, tmp_path_factory):
    """Record files of the dig: ``pressures`` (noise-free sensor log at 1 kHz,
    pressures only) and ``forces`` (the SimResult itself: angles, rates, forces,
    ram lengths, tip force), beside the machine file they name."""
    s, result, _ = dig
    d = tmp_path_factory.mktemp("digs")
    save_machine(s.machine, d / "true_machine.toml")
    ground = float(s.contact.ground_height)
    rec = record_from_simulation(s.machine, result, 1000.0, 0.0, 0.0, None, machine_ref="true_machine.toml",
                                 ground_height=ground)
    return {
        "pressures": write_record(d / "pressures.csv", rec),
        "forces": write_record(d / "forces.csv", result, "true_machine.toml", ground),
    }


SAVGOL = Smoothing("savgol", window=0.014, order=5)  # 15 samples at 1 kHz
SPLINE = Smoothing("spline", cutoff_hz=30.0)


def rel_rms(err, ref):
    return np.sqrt(np.mean(err**2, axis=0) / np.mean(ref**2, axis=0))


@pytest.mark.slow
def test_pressures_to_forces_match_the_simulator(dig, files):
    _, result, _ = dig
    (log,) = load_logs(files["pressures"], smoothing=SAVGOL)
    assert log.force_source == "pressures" and log.angle_source == "angles"
    # noise-free pressures back to forces: the simulator's forces to rounding
    np.testing.assert_allclose(log.ram_force, result.ram_force, rtol=1e-12, atol=1e-6)
    np.testing.assert_array_equal(log.t, result.t)
    np.testing.assert_array_equal(log.q_measured, result.q)
    assert log.sample_rate == pytest.approx(1000.0, rel=1e-9)
    # the size a relative error of each pressure sensor moves the force by: both chambers
    # (the low one at the return pressure), never below the net force
    p_head, p_rod = forces_to_pressures(log.machine, result.ram_force)
    a_head, a_rod = np.asarray(log.machine.rams.head_area), np.asarray(log.machine.rams.rod_area)
    want = np.sqrt((p_head * a_head) ** 2 + (p_rod * a_rod) ** 2)
    np.testing.assert_allclose(log.force_noise_scale, want, rtol=1e-9)
    assert np.all(log.force_noise_scale >= np.abs(log.ram_force) * (1 - 1e-12))
    assert np.max(log.force_noise_scale / np.maximum(np.abs(log.ram_force), 1.0)) > 2.0  # near a force's zero crossing


@pytest.mark.parametrize("smoothing, q_tol, qd_tol", [(SAVGOL, 1e-7, 1e-4), (SPLINE, 1e-5, 5e-4)], ids=["savgol", "spline"])
def test_derivatives_match_the_simulator(dig, files, smoothing, q_tol, qd_tol):
    """qd: max error below ``qd_tol`` rad/s (peak rates 0.3-0.6 rad/s). qdd against
    forward_dynamics at the recorded states: RMS error below 1 % of the RMS
    acceleration for boom and arm, below 5 % for the bucket, whose acceleration
    has ~1 ms transients where the edge velocity passes through zero in the soil
    and the (regularised) soil force turns round: no smoother at 1 kHz follows those.
    """
    _, result, qdd_true = dig
    log = load_log(files["forces"], smoothing=smoothing)
    assert np.max(np.abs(log.qd - result.qd)) < qd_tol
    err = rel_rms(log.qdd - qdd_true, qdd_true)
    assert np.all(err < [0.01, 0.01, 0.05]), err
    # the smoothed angles stay on the (noise-free) measurement
    assert np.max(np.abs(log.q - result.q)) < q_tol
    # logged rates are kept beside the differentiated ones
    np.testing.assert_array_equal(log.qd_measured, result.qd)
    assert log.smoothing.to_dict()["method"] == smoothing.method


def test_derivatives_of_known_signals():
    """Savitzky-Golay is exact on polynomials up to its order; the spline with a
    cutoff far above the signal is accurate to (f / f_c)^4; at f = f_c it halves."""
    t = np.arange(401) / 200.0
    p = np.stack([0.3 + 0.2 * t - 0.1 * t**2 + 0.05 * t**3, -1.0 + 0.4 * t**2, 0.1 * t], axis=1)
    pd = np.stack([0.2 - 0.2 * t + 0.15 * t**2, 0.8 * t, 0.1 + 0 * t], axis=1)
    pdd = np.stack([-0.2 + 0.3 * t, 0.8 + 0 * t, 0 * t], axis=1)
    q, qd, qdd, res = smooth_and_differentiate(t, p, Smoothing("savgol", window=0.05, order=3))
    assert res.window_samples == 11 and res.rate == pytest.approx(200.0)
    np.testing.assert_allclose(q, p, atol=1e-12)
    np.testing.assert_allclose(qd, pd, atol=1e-10)
    np.testing.assert_allclose(qdd, pdd, atol=1e-8)

    w = 2 * np.pi * 0.5
    s = np.stack([np.sin(w * t), np.cos(w * t), np.sin(2 * w * t)], axis=1)
    sd = np.stack([w * np.cos(w * t), -w * np.sin(w * t), 2 * w * np.cos(2 * w * t)], axis=1)
    sdd = np.stack([-(w**2) * np.sin(w * t), -(w**2) * np.cos(w * t), -4 * w**2 * np.sin(2 * w * t)], axis=1)
    q, qd, qdd, res = smooth_and_differentiate(t, s, Smoothing("spline", cutoff_hz=20.0))
    assert res.lam == pytest.approx(200.0 / (2 * np.pi * 20.0) ** 4)
    # (1 / 20)^4 = 6e-6 relative in the interior; the padded ends a little worse
    assert np.max(np.abs(qd - sd)) < 1e-3 * w and np.max(np.abs(qdd - sdd)) < 2e-2 * 4 * w**2
    inner = slice(40, -40)
    assert np.max(np.abs(qd - sd)[inner]) < 2e-5 * 2 * w and np.max(np.abs(qdd - sdd)[inner]) < 2e-4 * 4 * w**2

    fc = 5.0
    tone = np.sin(2 * np.pi * fc * t)[:, None]
    q, *_ = smooth_and_differentiate(t, tone, Smoothing("spline", cutoff_hz=fc))
    assert np.max(np.abs(q[100:-100])) == pytest.approx(0.5, abs=0.01)
    # lam given instead: the cutoff it amounts to is reported
    res = Smoothing("spline", lam=200.0 / (2 * np.pi * fc) ** 4).resolve(200.0)
    assert res.cutoff_hz == pytest.approx(fc)


def test_smoothing_options_are_checked():
    with pytest.raises(ValueError, match="Smoothing.method"):
        Smoothing("kalman")
    with pytest.raises(ValueError, match="Smoothing.order"):
        Smoothing("savgol", order=1)
    with pytest.raises(ValueError, match="Smoothing.window"):
        Smoothing("savgol", window=-0.1)
    with pytest.raises(ValueError, match="lam or cutoff_hz"):
        Smoothing("spline", lam=1e-6, cutoff_hz=5.0)
    with pytest.raises(ValueError, match="Smoothing.cutoff_hz"):
        Smoothing("spline", cutoff_hz=0.0)
    t = np.arange(8) / 100.0
    with pytest.raises(ValueError, match="longer than the log"):
        smooth_and_differentiate(t, np.zeros((8, 3)), Smoothing("savgol", window=0.1))
    with pytest.raises(ValueError, match="uniform"):
        smooth_and_differentiate(t**2, np.zeros((8, 3)), Smoothing("savgol", window=0.02))
    # the window is an odd number of samples, longer than the order
    assert Smoothing("savgol", window=0.001, order=4).resolve(200.0).window_samples == 5
    assert Smoothing("savgol", window=0.001, order=3).resolve(200.0).window_samples == 5
    assert Smoothing("savgol", window=0.1, order=3).resolve(1000.0).window_samples == 101


# ----------------------------------------------------------------------------- strokes


@pytest.mark.slow
def test_stroke_inverse_round_trip(machine):
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    rng = np.random.default_rng(4)
    q = lo + (hi - lo) * rng.uniform(size=(500, 3))
    q[:2] = [lo, hi]  # the ends of the range too
    L = ram_lengths(machine, jnp.asarray(q))
    back = np.asarray(joint_angles_from_ram_lengths(machine, L))
    assert np.max(np.abs(back - q)) < 1e-10
    np.testing.assert_allclose(np.asarray(ram_lengths(machine, jnp.asarray(back))), np.asarray(L), rtol=0, atol=1e-12)


@pytest.mark.slow
def test_angles_from_logged_strokes(dig, files):
    _, result, _ = dig
    log = load_log(files["forces"], angle_source="strokes", smoothing=SAVGOL)
    assert log.angle_source == "strokes"
    assert np.max(np.abs(log.q_measured - result.q)) < 1e-10
    np.testing.assert_array_equal(log.ram_length, result.ram_length)


# ----------------------------------------------------------------------------- edge, cut length


def test_engagement_and_cut_length(dig, files):
    s, result, _ = dig
    ground = float(s.contact.ground_height)
    log = load_log(files["forces"], smoothing=SAVGOL)
    assert log.contact.mode == "hard" and log.contact.ground_height == ground
    np.testing.assert_allclose(log.tip, result.tip, atol=1e-6)
    np.testing.assert_array_equal(log.engaged, result.tip[:, 1] < ground)
    assert 0.3 < log.engaged.mean() < 0.9  # the slice enters the soil
    # hard contact: the horizontal path of the edge while below the ground line
    dx = np.abs(np.diff(result.tip[:, 0]))
    path = np.sum(dx[result.tip[1:, 1] < ground])
    assert log.cut_length[-1] == pytest.approx(path, abs=1e-4)
    assert np.all(np.diff(log.cut_length) >= 0) and log.cut_length[0] == 0.0
    # with the simulator's (smooth) contact: the simulator's own cut-length state,
    # recovered from its fill (far from the volume cap, V_s = b h sum(dx))
    soil = s.soil
    cut_sim = result.fill * float(soil.V_b) / float(soil.b * soil.h)
    smooth = load_log(files["forces"], smoothing=SAVGOL, contact=SoilContact(ground_height=0.0))
    assert smooth.contact.ground_height == ground  # the sidecar's ground line wins
    assert np.max(np.abs(smooth.cut_length - cut_sim)) < 1e-5


# ----------------------------------------------------------------------------- resampling


def test_resample(dig, files):
    _, result, _ = dig
    log = load_log(files["pressures"], smoothing=SAVGOL)
    down = resample(log, 200.0)
    assert len(down) == 301 and down.sample_rate == pytest.approx(200.0)
    np.testing.assert_allclose(down.t, result.t[::5], rtol=0, atol=1e-12)
    # the new samples coincide with old ones: kept
    np.testing.assert_allclose(down.q_measured, result.q[::5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(down.ram_force, result.ram_force[::5], rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(down.force_noise_scale, log.force_noise_scale[::5], rtol=1e-12)
    # same window in s, fewer samples
    # (2.8 periods would be 3 samples; order 5 needs 7)
    assert down.smoothing.window == log.smoothing.window and down.smoothing.window_samples == 7
    # an off-grid rate: cubic interpolation of smooth angles at 1 kHz is exact to ~1e-9
    odd = resample(log, 400.0)
    assert odd.t[1] - odd.t[0] == pytest.approx(0.0025)
    np.testing.assert_allclose(odd.q_measured[::2], result.q[::5], rtol=0, atol=1e-12)
    truth = np.stack([np.interp(odd.t, result.t, result.q[:, j]) for j in range(3)], axis=1)
    assert np.max(np.abs(odd.q_measured - truth)) < 2e-7  # linear interpolation's own error bounds this
    assert np.max(np.abs(odd.qd - np.stack([np.interp(odd.t, result.t, result.qd[:, j]) for j in range(3)], 1))) < 1e-4
    with pytest.raises(LogError, match="resample rate"):
        resample(log, 0.0)


def test_jittered_log_goes_on_a_uniform_grid(tmp_path, machine):
    """A log whose time stamps jitter (a real logger) is resampled at its
    sidecar's nominal rate; the values follow the signal it sampled."""
    rng = np.random.default_rng(0)
    n = 201
    t = np.arange(n) / 100.0 + rng.uniform(-1e-3, 1e-3, n) * np.r_[0, np.ones(n - 2), 0]
    q = np.stack([0.45 + 0.05 * np.sin(t), -1.07 + 0.05 * np.cos(t), -1.03 + 0.02 * t], axis=1)
    force = np.tile([2e5, -3e4, 1e4], (n, 1))
    p = write_record(tmp_path / "jitter.csv", {"t": t, "q": q, "ram_force": force}, "koivo1996", -1.5, 100.0)
    log = load_log(p, smoothing=Smoothing("savgol", window=0.1, order=3))
    np.testing.assert_allclose(np.diff(log.t), 0.01, rtol=0, atol=1e-12)
    expect = np.stack([0.45 + 0.05 * np.sin(log.t), -1.07 + 0.05 * np.cos(log.t), -1.03 + 0.02 * log.t], axis=1)
    assert np.max(np.abs(log.q_measured - expect)) < 1e-8
    assert np.max(np.abs(log.qd[:, 0] - 0.05 * np.cos(log.t))) < 1e-5


# ----------------------------------------------------------------------------- several files, windows


def test_several_files_load_together_and_split_into_windows(dig, files):
    scen, result, _ = dig
    logs = load_logs([files["pressures"], files["forces"]], smoothing=SAVGOL)
    assert [lg.source for lg in logs] == [files["pressures"], files["forces"]]
    assert [lg.force_source for lg in logs] == ["pressures", "forces"]
    assert logs[0].machine is logs[1].machine  # one machine file, loaded once
    assert all(isinstance(lg, DigLog) for lg in logs)
    info = logs[1].to_dict()
    assert info["samples"] == 1501 and info["has_tip_force"] and info["smoothing"]["window_samples"] == 15
    json.dumps(info)  # report-ready

    w = split_windows(logs, 0.25)  # 251 samples, 6 per log
    assert w.t.shape == (12, 251) and w.q.shape == (12, 251, 3) and w.f_tip is None  # one log has no tip force
    np.testing.assert_array_equal(w.log_index, [0] * 6 + [1] * 6)
    np.testing.assert_array_equal(w.start, list(range(0, 1500, 250)) * 2)
    np.testing.assert_array_equal(w.q[0, -1], w.q[1, 0])  # consecutive windows share a sample
    np.testing.assert_array_equal(w.ram_force[7], logs[1].ram_force[250:501])
    # the forces' noise size: from the pressures for the first log, the force itself for the second
    np.testing.assert_array_equal(w.force_noise_scale[0], logs[0].force_noise_scale[:251])
    assert logs[1].force_noise_scale is None
    np.testing.assert_array_equal(w.force_noise_scale[7], np.abs(logs[1].ram_force[250:501]))
    assert float(w.dt) == pytest.approx(1e-3)
    # a window drives the open-loop rollout (multiple shooting): from the window's
    # first state, its recorded forces (from the pressures) reproduce its angles
    assert not w.engaged[0].any()  # above the ground line (the smooth contact still sees the soil, faintly)
    traj = rollout(logs[0].machine, w.q_measured[0, 0], result.qd[0], w.ram_force[0, :-1], w.dt,
                   scen.soil, scen.contact)
    assert np.max(np.abs(np.asarray(traj.q) - w.q_measured[0])) < 1e-10

    down = resample(logs[1], 200.0)
    with pytest.raises(LogError, match="resample them to one rate"):
        split_windows([logs[0], down], 0.25)
    with pytest.raises(LogError, match="shorter than one window"):
        split_windows(down, 10.0)
    with pytest.raises(LogError, match="length_s"):
        split_windows(down, -1.0)


# ----------------------------------------------------------------------------- validation errors

RATE = 100.0
N = 101


def base_columns(machine):
    """Plausible SI signals at 100 Hz inside the joint limits, with forces and pressures."""
    t = np.arange(N) / RATE
    ph = np.array([0.0, 1.0, 2.0])
    q = np.array([0.45, -1.07, -1.03]) + 0.05 * np.sin(2 * np.pi * 0.5 * t[:, None] + ph)
    force = np.array([2e5, -3e4, 1e4]) * (1 + 0.2 * np.sin(2 * np.pi * 0.7 * t[:, None] + ph))
    p_head, p_rod = forces_to_pressures(machine, force)
    cols = {"t": t}
    cols.update({f"theta{j + 2}": q[:, j] for j in range(3)})
    for j, ram in enumerate(("boom", "arm", "bucket")):
        cols[f"p_head_{ram}"] = p_head[:, j]
        cols[f"p_rod_{ram}"] = p_rod[:, j]
    L = np.asarray(ram_lengths(machine, jnp.asarray(q)))
    cols.update({f"L_{ram}": L[:, j] for j, ram in enumerate(("boom", "arm", "bucket"))})
    return {k: [repr(float(v)) for v in vals] for k, vals in cols.items()}, force


def write_csv(tmp_path, cols, *, header=None, blank_before=None, machine="koivo1996", name="dig"):
    """Write ``cols`` (name -> list of cell strings) as a record; ``header`` may
    repeat names (its cells taken from ``cols``); ``blank_before`` inserts a
    blank line before that data index."""
    header = list(cols) if header is None else header
    n = len(next(iter(cols.values())))
    lines = [",".join(header)]
    for i in range(n):
        if blank_before == i:
            lines.append("")
        lines.append(",".join(cols[h][i] for h in header))
    path = tmp_path / f"{name}.csv"
    path.write_text("\n".join(lines) + "\n")
    side = {"format": "exdyn-dig-record", "version": 1, "machine": machine, "ground_height": -1.5, "sample_rate_hz": RATE}
    sidecar_path(path).write_text(json.dumps(side))
    return path


def scaled(cols, names, factor):
    return {**cols, **{n: [repr(float(c) * factor) for c in cols[n]] for n in names}}


def set_cell(cols, name, index, value):
    out = {k: list(v) for k, v in cols.items()}
    out[name][index] = value
    return out


def drop(cols, *names):
    return {k: v for k, v in cols.items() if k not in names}


PRESSURES = [f"p_{side}_{ram}" for ram in ("boom", "arm", "bucket") for side in ("head", "rod")]


def check(path, *words, **options):
    with pytest.raises(LogError) as exc:
        load_logs(path, **options)
    msg = str(exc.value)
    assert isinstance(exc.value, ValueError) and isinstance(exc.value, RecordError)
    assert path.name in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


@pytest.mark.slow
def test_base_log_is_valid(tmp_path, machine):
    cols, force = base_columns(machine)
    (log,) = load_logs(write_csv(tmp_path, cols))
    np.testing.assert_allclose(log.ram_force, force, rtol=1e-12)
    assert log.smoothing.to_dict() == {"method": "savgol", "window_s": 0.1, "order": 3, "window_samples": 11,
                                       "rate_hz": pytest.approx(100.0)}
    strokes = load_log(write_csv(tmp_path, cols, name="s"), angle_source="strokes")
    np.testing.assert_allclose(strokes.q_measured, log.q_measured, rtol=0, atol=1e-10)


def test_error_degrees(tmp_path, machine):
    cols, _ = base_columns(machine)
    deg = 180.0 / math.pi
    big = scaled(cols, ["theta3"], deg)  # -61 deg: beyond 2 pi
    k = int(np.argmax(np.abs([float(c) for c in big["theta3"]])))
    assert k > 0  # every row is beyond 2 pi: the message names the first, not the largest
    msg = check(write_csv(tmp_path, big), "row 2,", "column 'theta3'", "looks like degrees", "pi/180")
    assert f"angle {float(big['theta3'][0]):.6g} exceeds" in msg
    # small angles in degrees: within 2 pi, but all outside the bucket's range in
    # rad and all inside it read as degrees
    small = {**cols, "theta4": [repr(3.0 + math.sin(i / 10)) for i in range(N)]}
    check(write_csv(tmp_path, small), "row 2", "column 'theta4'", "looks like degrees")


@pytest.mark.parametrize("factor, unit, hint", [(1e-5, "bar", "1e5"), (1e-6, "MPa", "1e6")])
def test_error_pressure_units(tmp_path, machine, factor, unit, hint):
    cols, _ = base_columns(machine)
    # the boom's head side carries the load: the log's largest pressure, 129 bar
    k = int(np.argmax([float(c) for c in cols["p_head_boom"]]))
    check(write_csv(tmp_path, scaled(cols, PRESSURES, factor)), f"row {k + 2}", "column 'p_head_boom'", unit, hint)
    # one column in another unit among columns in Pa
    check(write_csv(tmp_path, scaled(cols, ["p_head_bucket"], 1e-6)), "column 'p_head_bucket'", "MPa", "1e6")
    # the check can be switched off (then the numbers are taken as Pa)
    load_logs(write_csv(tmp_path, scaled(cols, PRESSURES, factor)), check_units=False)
    # with force columns the pressures are not used, so not checked
    forces = {**scaled(cols, PRESSURES, factor), **{f"F_{r}": cols["t"] for r in ("boom", "arm", "bucket")}}
    assert load_logs(write_csv(tmp_path, forces))[0].force_source == "forces"


def test_error_gap(tmp_path, machine):
    cols, _ = base_columns(machine)
    gap = {k: v[:50] + v[53:] for k, v in cols.items()}  # samples 50-52 lost
    msg = check(write_csv(tmp_path, gap), "row 52", "column 't'", "gap", "0.04 s", "1.5 x the median step")
    assert f"t = {float(gap['t'][50])!r} s follows t = {float(gap['t'][49])!r} s" in msg, msg
    # a looser gap factor accepts it
    load_logs(write_csv(tmp_path, gap), gap_factor=5.0)


def test_error_joint_limits(tmp_path, machine):
    cols, _ = base_columns(machine)
    bad = set_cell(cols, "theta2", 30, "1.2")
    # a blank line before data row 10 moves the file row of sample 30 to 33
    check(write_csv(tmp_path, bad, blank_before=10), "row 33", "column 'theta2'", "1.2 rad", "upper limit 1.0000",
          "tolerance 0.01")
    near = set_cell(cols, "theta2", 30, "1.005")
    load_logs(write_csv(tmp_path, near))  # inside the default tolerance
    check(write_csv(tmp_path, near), "row 32", "column 'theta2'", "tolerance 0.001", limit_tolerance=0.001)
    low = set_cell(cols, "theta3", 5, "-2.9")
    check(write_csv(tmp_path, low), "row 7", "column 'theta3'", "lower limit -2.7000")


def test_error_strokes(tmp_path, machine):
    cols, _ = base_columns(machine)
    bad = set_cell(cols, "L_bucket", 40, "5.0")
    check(write_csv(tmp_path, bad), "row 42", "column 'L_bucket'", "does not reach", angle_source="strokes")
    long_boom = set_cell(cols, "L_boom", 12, "3.35")  # reachable, but beyond the joint range
    check(write_csv(tmp_path, long_boom), "row 14", "L_boom", "theta2", "upper limit", angle_source="strokes")
    mm = scaled(cols, ["L_arm"], 1e3)
    k = int(np.argmax([float(c) for c in mm["L_arm"]]))
    check(write_csv(tmp_path, mm), f"row {k + 2}", "column 'L_arm'", "looks like mm", "1e-3", angle_source="strokes")
    no_lengths = drop(cols, "L_boom", "L_arm", "L_bucket")
    check(write_csv(tmp_path, no_lengths), "angle_source='strokes'", "L_boom", angle_source="strokes")
    check(write_csv(tmp_path, cols), "angle_source", angle_source="encoders")


def test_error_columns(tmp_path, machine):
    cols, _ = base_columns(machine)
    check(write_csv(tmp_path, drop(cols, "theta3")), "missing column 'theta3'")
    check(write_csv(tmp_path, cols, header=[*cols, "theta2"]), "duplicate column 'theta2'")
    check(write_csv(tmp_path, drop(cols, "p_rod_arm")), "missing column 'p_rod_arm'")


@pytest.mark.parametrize("cell, words", [("abc", ("not a number", "'abc'")), ("nan", ("not finite",)), ("inf", ("not finite",))])
def test_error_values(tmp_path, machine, cell, words):
    cols, _ = base_columns(machine)
    check(write_csv(tmp_path, set_cell(cols, "p_head_arm", 5, cell)), "row 7", "column 'p_head_arm'", *words)


def test_error_time_not_increasing(tmp_path, machine):
    cols, _ = base_columns(machine)
    bad = set_cell(cols, "t", 20, cols["t"][19])
    msg = check(write_csv(tmp_path, bad), "row 22", "column 't'", "increase strictly")
    t = float(cols["t"][19])
    assert f"t = {t!r} s follows t = {t!r} s" in msg and "np." not in msg, msg


def test_error_machine_and_options(tmp_path, machine):
    cols, _ = base_columns(machine)
    check(write_csv(tmp_path, cols, machine="missing_machine.toml"), "cannot load the machine", "missing_machine.toml")
    check(write_csv(tmp_path, cols), "gap_factor", gap_factor=1.0)
    check(write_csv(tmp_path, cols), "limit_tolerance", limit_tolerance=-1.0)
    check(write_csv(tmp_path, cols), "rate", rate=-5.0)
    check(write_csv(tmp_path, cols), "longer than the log", smoothing=Smoothing("savgol", window=5.0))
    with pytest.raises(LogError, match="no log files"):
        load_logs([])
    with pytest.raises(LogError, match="no such record file"):
        load_logs(tmp_path / "nowhere.csv")


def test_in_memory_record(machine):
    """A record built in memory (no file) is checked the same way; rows count as in a file."""
    cols, force = base_columns(machine)
    t = np.asarray(cols["t"], dtype=float)
    q = np.stack([np.asarray(cols[f"theta{j}"], dtype=float) for j in (2, 3, 4)], axis=1)
    q[9, 0] = 1.5
    rec = DigRecord(t=t, q=q, ram_force=force, machine="koivo1996", ground_height=-1.5, sample_rate=RATE)
    with pytest.raises(LogError, match=r"<record>: row 11, column 'theta2'"):
        log_from_record(rec)
    q[9, 0] = 0.45
    log = log_from_record(rec, machine=machine)
    assert log.source is None and log.machine is machine
