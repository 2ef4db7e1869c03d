"""Closed-loop and open-loop simulation and the reference, float64.

Compile time dominates this file, so the forward runs share a few compiled
variants of ``simulate`` (jit caches by shapes and static arguments): every
forward run uses the full 5 s dig reference (5001 samples, or another
reference of the same length) and passes a PRNG key (the noise is zero unless
a test sets it), with the soil or in free air. The gradients use one short
reference slice through the drag, passed as an argument (a reference closed
over as a constant makes XLA constant-fold the desired-load precomputation
and the compile takes minutes).
"""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from exdyn_jax import scenario as sc
from exdyn_jax.controller import Controller, paper_gains, second_order_gains
from exdyn_jax.kinematics import ReachError, inverse_kinematics, tip_position
from exdyn_jax.reference import (
    Reference,
    default_dig_plan,
    TrajectoryError,
    check_reference,
    evaluate_path,
    load_path_csv,
    min_jerk_path,
    sample_reference,
    spline_path,
)
from exdyn_jax.plant import Plant, PlantState, end_stop_forces, plant_derivative
from exdyn_jax.rams import ram_lengths, ram_lever_arms
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.simulation import STALL_ERROR, STALL_WINDOW, reference_columns, rollout, simulate
from exdyn_jax.soil import SoilContact
from exdyn_jax.soil_classes import soil_preset

KEY = jax.random.PRNGKey(0)
FIVE = SimOptions.vmapped(substeps=5)
N_FULL = 5001  # samples of the default 5 s dig at 1 kHz


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scen():
    return sc.paper_scenario("paper-acceleration")


@pytest.fixture(scope="module")
def ref(scen):
    """The default dig at 1 kHz, sampled under jit (faster than op by op) and checked."""
    sample = jax.jit(lambda m, p: sample_reference(m, p, scen.rate, 5.0, check=False))
    r = jax.device_get(sample(scen.machine, scen.reference_path()))
    check_reference(scen.machine, r)
    assert r.q.shape == (N_FULL, 3)
    return r


def run(scen, controller, reference, soil="default", **kw):
    """simulate with the shared settings (key given: one compiled variant per soil/free air)."""
    soil = scen.soil if soil == "default" else soil
    kw.setdefault("key", KEY)
    return jax.device_get(simulate(scen.machine, soil, scen.contact, controller, reference, **kw))


@pytest.fixture(scope="module")
def default_runs(scen, ref):
    out = {}
    for name in ("paper-acceleration", "second-order"):
        s = sc.paper_scenario(name)
        out[name] = run(s, s.controller, ref)
    return out


def exact_controller(gains=None):
    return Controller(gains=paper_gains("acceleration") if gains is None else gains, mass_offset=0.0)


# ----------------------------------------------------------------------------- default scenario

# Measured on the default scenario (machine koivo1996, silty clay, +10 % nominal masses, 1 kHz):
#   paper-acceleration: rms 1.115e-4 rad, max |x| / |z| edge error 0.23 / 1.50 mm, fill 0.999999,
#                       boom ram at its limit for 0.285 s while the full bucket rises out
#   second-order:       rms 2.618e-4 rad, max |x| / |z| edge error 2.85 / 2.44 mm, fill 0.999999,
#                       boom ram at its limit for 0.293 s
BOUNDS = {
    "paper-acceleration": dict(rms=2e-4, tip=(1e-3, 3e-3), sat=0.4),
    "second-order": dict(rms=4e-4, tip=(5e-3, 5e-3), sat=0.4),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(BOUNDS))
def test_default_scenario_tracks_and_fills(default_runs, ref, name):
    r = default_runs[name]
    s = r.summary
    b = BOUNDS[name]
    assert not s.diverged and s.divergence_time == np.inf
    assert not s.stalled and s.stall_time == np.inf and s.stall_joint == -1
    assert s.rms < b["rms"] and s.mse == pytest.approx(s.rms**2)
    assert s.max_tip_error[0] < b["tip"][0] and s.max_tip_error[1] < b["tip"][1]
    assert s.fill > 0.95 and r.fill[-1] > 0.95
    assert 2.5 < s.dig_time < 3.0
    # the summary is what the record says
    e2 = np.mean((r.q_des - r.q) ** 2, axis=0)
    np.testing.assert_allclose(s.mse_joint, e2, rtol=1e-10)
    np.testing.assert_allclose(s.max_tip_error, np.abs(r.tip - r.tip_des).max(axis=0), rtol=1e-12)
    np.testing.assert_allclose(s.saturation_time, r.saturated.sum(axis=0) * 1e-3, atol=1e-12)
    assert 0 < s.saturation_time[0] < b["sat"] and s.saturation_time[1] == s.saturation_time[2] == 0
    np.testing.assert_allclose(r.tip_des, ref.cartesian[:, :2])
    machine = sc.paper_scenario().machine
    np.testing.assert_allclose(r.tip, jax.vmap(lambda q: tip_position(machine, q))(r.q), atol=1e-12)
    assert np.all(np.isfinite(r.q)) and r.q.shape == (N_FULL, 3)


@pytest.mark.slow
def test_record_false_keeps_the_summary(scen, ref, default_runs):
    """record=False returns the same summary and no signals (an earlier SimResult(*[None] * 12)
    raised TypeError here: the record has 13 fields)."""
    r = run(scen, scen.controller, ref, record=False)
    assert all(getattr(r, f) is None for f in r._fields if f != "summary")
    for a, b in zip(r.summary, default_runs["paper-acceleration"].summary):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- exact model


@pytest.mark.slow
def test_exact_model_free_air(scen, ref):
    """No mass offset, no noise, no soil, printed gains as computed torque.

    Measured: rms 1.20e-8 rad, edge error below 0.2 um. The residual is the zero-order hold of
    the torque over the 1 ms control period (the plant sees a held torque while D(q), C and the
    reference move), not the RK4 integration: two RK4 substeps per period change the trajectory
    by 2.1e-11 rad and the tracking error by 3.3e-5 of itself, so the tracking error does not
    decrease with substeps.
    """
    r1 = run(scen, exact_controller(), ref, soil=None)
    r2 = run(scen, exact_controller(), ref, soil=None, options=SimOptions(substeps=2))
    for r in (r1, r2):
        assert not r.summary.diverged
        assert r.summary.rms < 5e-8
        assert np.all(r.summary.max_tip_error < 1e-6)
        assert r.summary.fill == 0 and np.all(r.f_tip == 0)
    integration = np.abs(r1.q - r2.q).max()
    assert integration < 1e-10
    assert integration < 1e-2 * r1.summary.rms
    assert abs(r2.summary.rms - r1.summary.rms) < 2e-4 * r1.summary.rms


def test_exact_model_with_soil(scen, ref):
    """Exact model in the soil. With the paper's eps the full bucket drives the boom ram to its
    limit (tracking then departs by 5e-4 rad), so eps is halved here: no ram saturates.

    Measured: rms 6.1e-6 rad, edge error 0.09 / 0.13 mm. The largest errors (4e-6 rad) are at
    t = 3.2 s, where the bucket stops at the end of the drag: the regularised soil force turns by
    90 deg within a few mm/s of edge speed, faster than the held feed-forward of the desired
    load can follow at 1 kHz.
    """
    soil = dataclasses.replace(scen.soil, eps=0.5 * scen.soil.eps)
    r = run(scen, exact_controller(), ref, soil=soil)
    s = r.summary
    assert not s.diverged and np.all(s.saturation_time == 0) and np.all(s.peak_force_ratio < 0.8)
    assert s.rms < 1.5e-5
    assert np.all(s.max_tip_error < 3e-4)
    assert s.fill > 0.95
    # away from the stop at the end of the drag the error stays at the free-air level
    e = np.abs(r.q_des - r.q).max(axis=1)
    assert e[:3100].max() < 5e-7  # measured 2.1e-7
    assert 3150 < np.argmax(e) < 3350


# ----------------------------------------------------------------------------- saturation


def test_saturation_reported(scen, ref):
    """Ten times the cutting resistance k_s: every ram hits its limit (measured 1.33 / 0.94 /
    0.98 s at the limit), tracking degrades (rms 0.021 rad) and the bucket joint stalls at the
    end of the drag (measured from 3.04 s), but the run does not diverge."""
    soil = dataclasses.replace(scen.soil, k_s=10 * scen.soil.k_s)
    r = run(scen, scen.controller, ref, soil=soil)
    s = r.summary
    assert not s.diverged
    assert s.stalled and s.stall_joint == 2 and 2.8 < s.stall_time < 3.3
    _check_stall(r, scen.machine)
    assert np.all(s.saturation_time > 0.5)
    np.testing.assert_array_equal(s.peak_force_ratio, np.ones(3))
    np.testing.assert_allclose(s.saturation_time, r.saturated.sum(axis=0) * 1e-3, atol=1e-12)
    m = scen.machine
    push, pull = np.asarray(m.rams.force_push), np.asarray(m.rams.force_pull)
    cmd, F = r.ram_force_cmd, r.ram_force
    over = (cmd > push) | (cmd < -pull)
    np.testing.assert_array_equal(r.saturated, over)
    np.testing.assert_allclose(F[r.saturated], np.where(cmd > 0, push, -pull)[r.saturated], rtol=1e-15)
    np.testing.assert_array_equal(F[~r.saturated], cmd[~r.saturated])
    assert s.rms > 10 * BOUNDS["paper-acceleration"]["rms"]


# ----------------------------------------------------------------------------- stalls


def _stall_by_definition(r, machine, error=STALL_ERROR, window_s=STALL_WINDOW):
    """``(first period of the first stall window, joint)`` from the recorded signals, by the
    definition: ``|q_d - q| > error`` while the ram is at its force limit or within the
    cushions' smoothing of a stroke end, for ``window_s`` of consecutive periods; ``None``
    if no joint stalls."""
    period = float(r.t[1] - r.t[0])
    window = int(round(window_s / period))
    d = float(machine.hydraulics.end_stop_smoothing)
    lo, hi = np.asarray(machine.rams.length_min), np.asarray(machine.rams.length_max)
    at_limit = r.saturated | (r.ram_length <= lo + d) | (r.ram_length >= hi - d)
    meets = (np.abs(r.q_des - r.q) > error) & at_limit
    first = []
    for j in range(3):
        run_ = np.zeros(len(r.t) + 1, int)
        for k, m in enumerate(meets[:, j]):
            run_[k + 1] = run_[k] + 1 if m else 0
        full = np.flatnonzero(run_[1:] >= window)
        first.append((full[0] - window + 1, full[0]) if full.size else None)
    found = [(end, j, start) for j, f in enumerate(first) if f is not None for start, end in [f]]
    if not found:
        return None
    end, j, start = min(found)  # the first window to fill; the lowest joint on a tie
    return start, j


def _check_stall(r, machine):
    """The summary's stall is the definition's, applied to the record."""
    s = r.summary
    start, joint = _stall_by_definition(r, machine)
    assert s.stalled and s.stall_joint == joint
    assert s.stall_time == pytest.approx(r.t[start], abs=1e-12)


def _past_the_end(joint, target, n=N_FULL, q0=(0.3, -1.6, -1.0)):
    """A reference that holds two joints and takes ``joint`` from ``q0`` to ``target``
    (beyond its limit) in 1 s (minimum jerk), then holds it there: ``n`` samples at 1 kHz."""
    t = np.arange(n) * 1e-3
    s = np.clip(t, 0.0, 1.0)
    q, qd, qdd = np.tile(np.asarray(q0), (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))
    span = target - q0[joint]
    q[:, joint] += span * (10 * s**3 - 15 * s**4 + 6 * s**5)
    qd[:, joint] = span * (30 * s**2 - 60 * s**3 + 30 * s**4)
    qdd[:, joint] = span * (60 * s - 180 * s**2 + 120 * s**3) * (t < 1.0)
    return Reference(t, np.zeros((n, 3)), np.zeros((n, 3)), q, qd, qdd)


def _beyond_stroke(machine, lengths):
    """How far each ram is past its nearer stroke end, m (negative inside the stroke)."""
    lo, hi = np.asarray(machine.rams.length_min), np.asarray(machine.rams.length_max)
    return np.maximum(lengths - hi, lo - lengths)


@pytest.mark.parametrize("joint, target", [(1, -2.85), (1, -0.35), (2, -2.15), (2, 0.65)],
                         ids=["arm-out", "arm-in", "bucket-out", "bucket-in"])
def test_cushions_hold_a_ram_past_its_stroke_end(scen, joint, target):
    """A reference 0.15 rad past a joint limit (the default machine's joint limits are its
    rams' stroke ends): the controller pushes the ram into its cushion at its force limit, and
    the cushion holds it a few millimetres past the end (measured 1.7-3.3 mm, 9 mm at most on
    impact), still, to the end of the run. The joint stalls once its error passes 0.05 rad
    (its ram is at its force limit by then), the others do not; the run does not diverge."""
    ref = _past_the_end(joint, target)
    r = run(scen, scen.controller, ref, soil=None)
    m = scen.machine
    beyond = _beyond_stroke(m, r.ram_length)[:, joint]
    assert 0 < beyond[-1] < 4e-3 and beyond.max() < 1e-2
    assert np.ptp(beyond[-500:]) < 1e-4
    np.testing.assert_allclose(r.ram_length, np.asarray(jax.vmap(lambda q: ram_lengths(m, q))(r.q)), rtol=1e-14)
    s = r.summary
    assert not s.diverged and s.stalled and s.stall_joint == joint
    e = np.abs(ref.q[:, joint] - r.q[:, joint])
    assert s.stall_time == pytest.approx(ref.t[np.argmax(e > STALL_ERROR)], abs=1e-12)
    assert r.saturated[int(round(s.stall_time * 1e3)), joint]
    _check_stall(r, m)
    # the recorded force is what the ram carries: the clipped command plus the cushion's force
    rates = np.asarray(jax.vmap(lambda q, qd: ram_lever_arms(m, q) * qd)(r.q, r.qd))
    stop = np.stack([np.asarray(x) for x in jax.vmap(lambda L, v: jnp.stack(end_stop_forces(m, L, v)))(
        jnp.asarray(r.ram_length), jnp.asarray(rates)).T])
    clipped = np.clip(r.ram_force_cmd, -np.asarray(m.rams.force_pull), np.asarray(m.rams.force_push))
    np.testing.assert_allclose(r.ram_force, clipped + stop.T, rtol=1e-12, atol=1e-6)
    assert np.abs(stop[joint, -1]) > 1e3  # the cushion carries load at the end of the run


def test_stiff_clay_stalls_the_arm(scen):
    """The default dig in stiff clay (``exdyn dig --soil stiff_clay``): the full bucket holds so
    hard that the rams cannot lift it out. The arm ram reaches its force limit at 1.153 s with the
    arm already 0.05 rad behind, and the arm stalls there; the run goes on to its end (the rams
    flail at their limits once the bucket is out) without diverging."""
    soil = soil_preset("stiff_clay")
    plan = default_dig_plan(soil)
    stiff = dataclasses.replace(scen, soil=soil, plan=plan, contact=SoilContact(ground_height=plan.ground_height))
    ref = jax.device_get(jax.jit(lambda m, p: sample_reference(m, p, stiff.rate, 5.0, check=False))(
        stiff.machine, stiff.reference_path()))
    r = run(stiff, stiff.controller, ref)
    s = r.summary
    assert not s.diverged and np.all(np.isfinite(r.q))
    assert s.stalled and s.stall_joint == 1
    t_sat = ref.t[np.argmax(r.saturated[:, 1])]  # the arm ram's first period at its force limit
    assert 1.1 < s.stall_time < 1.2 and t_sat <= s.stall_time < t_sat + 0.05
    _check_stall(r, stiff.machine)
    assert np.any(r.q[-2] != r.q[-1])  # not frozen: the run went on


def test_end_stop_forces_of_the_force_model(scen):
    """The cushions the force model adds: exactly zero inside the strokes (their ends
    included), ``-k_e (x - d_e / 2)`` at rest ``x`` past the upper
    end (beyond the ramp), damping only where engaged; a machine without a drive
    (``hydraulics=None``) takes the koivo1996 cushions, zero stiffness and damping none."""
    m = scen.machine
    h = m.hydraulics
    lo, hi = np.asarray(m.rams.length_min), np.asarray(m.rams.length_max)
    three = lambda v: tuple(jnp.asarray(x) for x in v)  # noqa: E731
    for lengths in (lo, hi, ram_lengths(m, np.array([0.3, -1.6, -1.0]))):
        f = end_stop_forces(m, three(lengths), three([0.7, -0.7, 0.7]))
        assert all(float(x) == 0.0 for x in f)
    x, d = 4e-3, float(h.end_stop_smoothing)
    f = np.asarray(end_stop_forces(m, three(hi + x), three(np.zeros(3))))
    np.testing.assert_allclose(f, -np.asarray(h.end_stop_stiffness) * (x - d / 2), rtol=1e-12)
    f_moving = np.asarray(end_stop_forces(m, three(lo - x), three([-0.1, -0.1, -0.1])))
    np.testing.assert_allclose(f_moving, np.asarray(h.end_stop_stiffness) * (x - d / 2)
                               + 0.1 * np.asarray(h.end_stop_damping) * (x - d / 2) / (x - d / 2 + d), rtol=1e-12)
    bare = dataclasses.replace(m, hydraulics=None)
    np.testing.assert_array_equal(np.asarray(end_stop_forces(bare, three(hi + x), three(np.zeros(3)))), f)
    off = dataclasses.replace(m, hydraulics=dataclasses.replace(h, end_stop_stiffness=np.zeros(3), end_stop_damping=np.zeros(3)))
    assert np.all(np.asarray(end_stop_forces(off, three(hi + x), three(np.ones(3)))) == 0)


def test_rollout_rests_on_the_cushions(scen):
    """Open loop, the push limit on every ram from rest (no controller): each ram runs into its
    upper stroke end at speed (the force model has no flow limit), overshoots it by a few
    centimetres and comes to rest against it, the boom last. A machine without a drive runs the
    same, bit for bit; without cushions (zero stiffness and damping) the arm runs far past its limit."""
    m = scen.machine
    forces = np.broadcast_to(np.asarray(m.rams.force_push), (1500, 3))
    q0 = np.array([0.3, -1.6, -1.0])
    lengths = lambda tr: np.asarray(jax.vmap(lambda q: ram_lengths(m, q))(tr.q))  # noqa: E731
    traj = jax.device_get(rollout(m, q0, np.zeros(3), forces, 1e-3))
    beyond = _beyond_stroke(m, lengths(traj))
    assert np.all(np.isfinite(traj.q)) and np.all(beyond[-1] > -0.03)  # at the end, or bouncing off it
    assert np.all(beyond.max(axis=0) < 0.06)  # measured 32, 46 and 14 mm on impact
    bare = jax.device_get(rollout(dataclasses.replace(m, hydraulics=None), q0, np.zeros(3), forces, 1e-3))
    np.testing.assert_array_equal(bare.q, traj.q)
    h = m.hydraulics
    off = dataclasses.replace(m, hydraulics=dataclasses.replace(h, end_stop_stiffness=np.zeros(3), end_stop_damping=np.zeros(3)))
    free = jax.device_get(rollout(off, q0, np.zeros(3), forces[:600], 1e-3))
    assert (np.asarray(m.joints.lower)[1] - free.q[:, 1]).max() > 0.1  # the ram's length peaks there: the joint angle says


# ----------------------------------------------------------------------------- divergence


def _check_frozen(r, ref, k_div):
    """State frozen (finite) from the last good sample on; divergence time = time of the first
    bad state (one period after the last good one)."""
    s = r.summary
    assert s.diverged and np.isfinite(s.divergence_time)
    assert s.divergence_time == pytest.approx(ref.t[k_div + 1], abs=1e-12)
    assert np.all(np.isfinite(r.q)) and np.all(np.isfinite(r.qd))
    np.testing.assert_array_equal(r.q[k_div:], np.broadcast_to(r.q[k_div], r.q[k_div:].shape))
    np.testing.assert_array_equal(r.qd[k_div:], np.broadcast_to(r.qd[k_div], r.qd[k_div:].shape))
    assert np.any(r.q[k_div - 1] != r.q[k_div])


def _last_good(r):
    moved = np.flatnonzero(np.any(r.q[1:] != r.q[:-1], axis=1))
    return int(moved[-1]) + 1


def test_positive_feedback_stalls_at_the_stroke_ends(scen, ref):
    """Negated gains drive every joint into a stroke end at its force limit: the cushions hold
    the rams there (the boom bounces on its cushion, the negated damping feeding it; measured
    37 mm past the end at most) and the bucket stalls first (measured from 0.047 s); the state
    stays finite, so the run does not diverge."""
    g = paper_gains("acceleration")
    ctrl = Controller(gains=dataclasses.replace(g, kp=-g.kp, kd=-g.kd))
    r = run(scen, ctrl, ref, soil=None)
    s = r.summary
    assert not s.diverged and np.all(np.isfinite(r.q))
    assert s.stalled and s.stall_joint == 2 and s.stall_time < 0.1
    _check_stall(r, scen.machine)
    beyond = _beyond_stroke(scen.machine, r.ram_length)
    assert np.all(beyond[-1] > 0) and np.all(beyond.max(axis=0) < 0.05)
    assert np.isfinite(s.mse)


def test_divergence_non_finite(scen, ref):
    """A reference that turns to NaN at t = 2.5 s makes the state non-finite: caught at once."""
    q = np.array(ref.q)
    q[2500:] = np.nan
    r = run(scen, scen.controller, ref._replace(q=q), soil=None)
    _check_frozen(r, ref, 2500)
    assert r.summary.divergence_time == pytest.approx(2.501)
    assert not r.summary.stalled and r.summary.stall_joint == -1  # numerics, not the machine
    # the figures of merit stop at the freeze and stay finite
    s = r.summary
    for value in (s.mse, s.max_tip_error, s.peak_ram_force, s.peak_force_ratio, s.saturation_time, s.energy):
        assert np.all(np.isfinite(np.asarray(value)))


def test_divergence_absurd_time_step(scen):
    """The printed computed-torque gains at a 20 Hz control rate (Kp T^2 = 1600): the rams
    slam into their cushions, which one RK4 step of 50 ms cannot integrate, and the state turns
    non-finite within the first second (measured 0.8 s; the bucket stalls before, from 0.1 s).
    5001 samples at 20 Hz, so the compiled free-air variant is reused."""
    ref20 = jax.device_get(sample_reference(scen.machine, scen.reference_path(), 20.0, 250.0))
    assert ref20.q.shape == (N_FULL, 3)
    r = run(scen, scen.controller, ref20, soil=None)
    k = _last_good(r)
    _check_frozen(r, ref20, k)
    assert 0.1 < r.summary.divergence_time < 2.0


# ----------------------------------------------------------------------------- noise and delay


def test_noise_changes_result_and_is_reproducible(scen, ref, default_runs):
    base = default_runs["paper-acceleration"]
    noisy = dataclasses.replace(scen.controller, noise_q=np.full(3, 1e-4), noise_qd=np.full(3, 1e-3))
    r1 = run(scen, noisy, ref)
    r2 = run(scen, noisy, ref)
    r3 = run(scen, noisy, ref, key=jax.random.PRNGKey(1))
    np.testing.assert_array_equal(r1.q, r2.q)
    assert r1.summary.mse == r2.summary.mse
    assert not np.array_equal(r1.q, r3.q)
    assert not r1.summary.diverged
    # 1e-4 rad of angle noise through Kp = 6.4e5: the tracking error grows 13-fold (measured
    # rms 1.47e-3 rad against 1.11e-4)
    assert r1.summary.rms > 3 * base.summary.rms
    # with zero noise the key changes nothing
    r0 = run(scen, scen.controller, ref, key=jax.random.PRNGKey(7))
    np.testing.assert_array_equal(r0.q, base.q)


@pytest.mark.slow
def test_delay_changes_result(scen, ref):
    """One sample of measurement delay with the second-order gains: stable, worse (measured rms
    4.9e-4 rad against 2.6e-4)."""
    s = sc.paper_scenario("second-order")
    base = run(s, s.controller, ref)
    delayed = run(s, dataclasses.replace(s.controller, delay=True), ref)
    assert not delayed.summary.diverged
    assert not np.array_equal(base.q, delayed.q)
    assert delayed.summary.rms > base.summary.rms
    assert delayed.summary.rms < 10 * base.summary.rms


# ----------------------------------------------------------------------------- rollout vs scipy


def _ivp_rollout(plant, q0, qd0, forces, dt, cut0=0.0):
    """Integrate the plant ODE by DOP853 (rtol 1e-10, atol 1e-12), one hold interval at a time."""

    @jax.jit
    def f(y, F):
        st = PlantState(y[:3], y[3:6], y[6])
        d = plant_derivative(plant, st, F)
        return jnp.concatenate([jnp.ravel(jnp.asarray(x)) for x in jax.tree_util.tree_leaves(d)])

    y = np.concatenate([q0, qd0, [cut0]]).astype(float)
    out = [y]
    for F in np.asarray(forces):
        Fj = jnp.asarray(F)
        sol = solve_ivp(lambda t, yy: np.asarray(f(jnp.asarray(yy), Fj)), (0.0, dt), y, method="DOP853", rtol=1e-10, atol=1e-12)
        assert sol.success
        y = sol.y[:, -1]
        out.append(y)
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize(
    "with_soil, a", [(False, 1000), (True, 1000), (True, 2000)], ids=["free-air", "soil-entry", "soil-drag"]
)
def test_rollout_matches_solve_ivp(scen, default_runs, with_soil, a):
    """Open loop for 0.3 s with the ram forces of the closed-loop dig, from t = 1.0 s (the edge
    enters the soil at t = 1.05 s and goes 0.4 m deep) or from t = 2.0 s (the drag: the cut
    grows by 0.5 m). Measured difference to DOP853: at most 2.3e-11 rad and 4.1e-10 rad/s; in the
    soil the rollout also reproduces the closed loop's recorded states exactly."""
    r = default_runs["paper-acceleration"]
    b = a + 300
    forces = r.ram_force[a:b]
    q0, qd0 = r.q[a], r.qd[a]
    soil, contact = (scen.soil, scen.contact) if with_soil else (None, None)
    plant = Plant(scen.machine, soil, contact)
    # the closed loop's cut length at t = 1.0 s, from its fill (V_s = b h cut far below a full bucket)
    cut0 = float(r.fill[a] * scen.soil.V_b / (scen.soil.b * scen.soil.h)) if with_soil else 0.0
    traj = jax.device_get(rollout(scen.machine, q0, qd0, forces, 1e-3, soil, contact, cut0))
    assert traj.q.shape == (b - a + 1, 3) and traj.cut.shape == (b - a + 1,)
    ivp = _ivp_rollout(plant, q0, qd0, forces, 1e-3, cut0)
    np.testing.assert_allclose(traj.q, ivp[:, :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.qd, ivp[:, 3:6], rtol=0, atol=1e-6)
    np.testing.assert_allclose(traj.cut, ivp[:, 6], rtol=0, atol=1e-6)
    if with_soil:
        z_end = float(tip_position(scen.machine, traj.q[-1])[1])
        assert z_end < float(scen.contact.ground_height) - 0.35  # the edge is in the soil
        if a == 2000:
            assert traj.cut[-1] - traj.cut[0] > 0.4  # and cutting (measured 0.52 m)
        # same integrator as the closed loop: rollout reproduces the recorded states
        np.testing.assert_allclose(traj.q[1:], r.q[a + 1 : b + 1], rtol=0, atol=1e-6)
    else:
        assert np.all(traj.cut == 0)


@pytest.mark.slow
def test_chunked_scan_is_the_plain_scan(scen, ref):
    """The chunks of steps the simulator scans by default (for XLA:CPU's
    sequential executor) give the plain scan's results bit for bit, with a
    padded last chunk (1001 steps in chunks of 4), recorded or not, with
    sensor noise and delay (more input columns, smaller chunks). Two pairs of
    programs (recorded without noise, summary only with it), not more: each
    pair is two full compilations of the dig."""
    from exdyn_jax.xla_options import chunk_rows

    short = Reference(*[jnp.asarray(f[1000:2001]) for f in ref])
    assert chunk_rows(reference_columns(short)) >= 2
    noisy = dataclasses.replace(scen.controller, noise_q=jnp.float64(1e-4), noise_qd=jnp.float64(1e-3), delay=1)
    for ctrl, key, record in ((scen.controller, None, True), (noisy, jax.random.PRNGKey(3), False)):
        a = simulate(scen.machine, scen.soil, scen.contact, ctrl, short, key=key, record=record, options=SimOptions(chunk=1))
        b = simulate(scen.machine, scen.soil, scen.contact, ctrl, short, key=key, record=record)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        if record:
            assert b.q.shape == (1001, 3)
        else:
            assert b.q is None


@pytest.mark.slow
def test_packed_constants_change_nothing(scen, ref):
    """The single-trajectory program (packed constants, the default: the loops'
    constants packed into short vectors, the inertia matrix solved by its
    adjugate) gives the plain program's results to rounding, the same flags
    and step counts exactly, and the same derivative of the loss along a
    random direction in every machine leaf and the gains (forward mode: one
    random direction tells two gradients apart with probability one, and
    compiles in half the time of a reverse-mode gradient; the reverse-mode
    gradient of the packed program is checked against finite differences in
    ``test_gradients_match_finite_differences``)."""
    short = Reference(*[jnp.asarray(f[1000:1201]) for f in ref])
    args = (scen.machine, scen.soil, scen.contact, scen.controller, short)
    a, b = simulate(*args, options=SimOptions(constants="plain", solve="cholesky")), simulate(*args)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(y, x, rtol=1e-11, atol=1e-14)
        else:
            np.testing.assert_array_equal(y, x)

    def loss(machine, gains, pack):
        ctrl = dataclasses.replace(scen.controller, gains=gains)
        return simulate(machine, scen.soil, scen.contact, ctrl, short, record=False,
                        options=SimOptions(checkpoint=True, **({} if pack else dict(constants="plain", solve="cholesky")))).summary.mse

    primals = (scen.machine, scen.controller.gains)
    leaves, tree = jax.tree_util.tree_flatten(primals)
    assert all(jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating) for x in leaves)
    rng = np.random.default_rng(0)  # each leaf moved by a random fraction of itself
    direction = jax.tree_util.tree_unflatten(tree, [jnp.asarray(rng.normal(size=np.shape(x)) * np.abs(x)) for x in leaves])
    derivs = [jax.jit(lambda p, d, pack=pack: jax.jvp(lambda m, g: loss(m, g, pack), p, d))(primals, direction) for pack in (False, True)]
    (v0, d0), (v1, d1) = [(float(v), float(d)) for v, d in derivs]
    assert np.isfinite(d0) and abs(d0) > 1e-3 * v0  # the direction moves the loss
    np.testing.assert_allclose(v1, v0, rtol=1e-10)
    np.testing.assert_allclose(d1, d0, rtol=1e-8)  # solve and summation order


def test_pack_round_trip():
    """``packed.pack``/``unpack``: leaves across chunk boundaries, two float
    dtypes kept apart, integer and boolean leaves passed through."""
    from exdyn_jax import packed

    tree = {"a": jnp.arange(5.0), "b": (jnp.float32(2.5), jnp.arange(6, dtype=jnp.int32)), "c": jnp.ones((3, 2)), "d": jnp.bool_(True),
            "e": jnp.float64(-1.0)}
    vectors, others, layout = packed.pack(tree, chunk=4)
    assert set(vectors) == {"float64", "float32"} and all(v.shape[0] <= 4 for vs in vectors.values() for v in vs)
    assert sum(v.shape[0] for v in vectors["float64"]) == 5 + 6 + 1
    back = packed.unpack(vectors, others, layout)
    for x, y in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back)):
        assert np.asarray(x).dtype == np.asarray(y).dtype and np.shape(x) == np.shape(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_rollout_takes_one_force_per_substep(scen, default_runs):
    """``(N, substeps, 3)`` forces: the same force in every sub-step is the held
    force exactly; a force that changes between sub-steps acts where it is
    given (the 5 ms periods of a 200 Hz log, replayed with the closed loop's
    1 ms forces, reproduce the closed loop's states)."""
    r = default_runs["paper-acceleration"]
    a, n = 2000, 60  # 60 ms of the drag, in 5 ms periods of 5 sub-steps
    forces = np.asarray(r.ram_force[a:a + 5 * n]).reshape(n, 5, 3)
    q0, qd0 = r.q[a], r.qd[a]
    cut0 = float(r.fill[a] * scen.soil.V_b / (scen.soil.b * scen.soil.h))
    args = (scen.machine, q0, qd0)
    env = (5e-3, scen.soil, scen.contact, cut0)
    held = jax.device_get(rollout(*args, forces[:, 0], *env, options=FIVE))
    same = jax.device_get(rollout(*args, np.repeat(forces[:, :1], 5, axis=1), *env, options=FIVE))
    np.testing.assert_array_equal(same.q, held.q)
    np.testing.assert_array_equal(same.cut, held.cut)
    per_step = jax.device_get(rollout(*args, forces, *env, options=FIVE))
    np.testing.assert_allclose(per_step.q[1:], np.asarray(r.q)[a + 5:a + 5 * n + 1:5], rtol=0, atol=1e-6)
    assert np.max(np.abs(held.q[1:] - np.asarray(r.q)[a + 5:a + 5 * n + 1:5])) > 1e-5  # holding is an error here
    with pytest.raises(ValueError, match="ram_forces: .* needs 5 forces per period"):
        rollout(*args, forces[:, :4], *env, options=FIVE)


@pytest.mark.slow
def test_rollout_fusion_barrier_changes_values_by_rounding_only(scen, default_runs):
    """``rollout`` with ``fusion_barriers="full"`` vmapped over windows (as the
    identification runs it): the angles and their forward-mode tangents along
    a mass and a window's start angle are the plain rollout's to rounding;
    the barriers (geometry, ram levers and tip Jacobian, soil terms, the
    solve's inputs and solution) stay
    in the compiled program, on the values only (the tangents' program has
    no more conditionals than the values')."""
    r = default_runs["paper-acceleration"]
    starts = np.array([1800, 1900, 2000, 2100])
    forces = jnp.asarray(np.stack([np.asarray(r.ram_force)[a:a + 50:5] for a in starts]))  # (4, 10, 3): 5 ms periods
    q0, qd0 = jnp.asarray(np.asarray(r.q)[starts]), jnp.asarray(np.asarray(r.qd)[starts])
    cut0 = jnp.asarray(np.asarray(r.fill)[starts] * float(scen.soil.V_b / (scen.soil.b * scen.soil.h)))
    m = scen.machine

    def angles(mass_scale, dq, barrier):
        machine = dataclasses.replace(m, links=dataclasses.replace(m.links, mass=m.links.mass * mass_scale))
        one = lambda a, b, f, c: rollout(machine, a.at[1].add(dq), b, f, 5e-3, scen.soil, scen.contact, c,  # noqa: E731
                                         options=SimOptions.vmapped(substeps=5, fusion_barriers="full" if barrier else "off")).q
        return jax.vmap(one)(q0, qd0, forces, cut0)

    def tangents(barrier):
        return jax.jvp(lambda s, d: angles(s, d, barrier), (jnp.ones(3), 0.0), (jnp.asarray([0.0, 0.0, 1.0]), 1.0))

    plain, with_barrier = jax.jit(lambda: tangents(False))(), jax.jit(lambda: tangents(True))()
    for a, b in zip(plain, with_barrier):
        scale = np.max(np.abs(np.asarray(a)))
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12 * scale)
    assert np.max(np.abs(np.asarray(plain[1]))) > 0  # the tangents are not trivially zero
    conds = lambda f: jax.jit(f).lower(jnp.ones(3), 0.0).compile().as_text().count(" conditional(")  # noqa: E731
    values = conds(lambda s, d: angles(s, d, True))
    assert values == 5 and conds(lambda s, d: angles(s, d, False)) == 0  # one per site, in the one RK4 stage body
    assert conds(lambda s, d: jax.jvp(lambda s2, d2: angles(s2, d2, True), (s, d), (jnp.ones(3), 1.0))[1]) == values


# ----------------------------------------------------------------------------- gradients

GRAD_SLICE = slice(1800, 2201)  # 0.4 s of the drag, edge 0.5 m deep, the cut grows from 0 to ~0.4 m


@pytest.fixture(scope="module")
def grad_setup(scen, ref):
    short = Reference(*[jnp.asarray(f[GRAD_SLICE]) for f in ref])
    gains = second_order_gains(0.10, 0.1, space="acceleration")
    nominal_soil = scen.soil  # the controller's soil model stays fixed: the true soil varies

    def loss(mass, soil_ks_eps, kp_kd, reference, ck):
        machine = dataclasses.replace(scen.machine, links=dataclasses.replace(scen.machine.links, mass=mass))
        soil = dataclasses.replace(scen.soil, k_s=soil_ks_eps[0], eps=soil_ks_eps[1])
        g = dataclasses.replace(gains, kp=kp_kd[0], kd=kp_kd[1])
        ctrl = Controller(gains=g, mass_offset=0.1)
        res = simulate(machine, soil, scen.contact, ctrl, reference, nominal_soil=nominal_soil, options=SimOptions(checkpoint=ck))
        return res.summary.mse, res.summary.peak_force_ratio

    p0 = (
        jnp.asarray(scen.machine.links.mass),
        jnp.asarray([scen.soil.k_s, scen.soil.eps]),
        jnp.asarray(np.stack([gains.kp, gains.kd])),
    )
    # Reverse mode through the scan compiles slowly on CPU; skipping LLVM's expensive
    # passes shortens that and changes no digit of the result (docs/benchmarks.md,
    # "XLA:CPU options").
    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True), static_argnums=4)
    vg = {
        ck: grad.lower(*p0, short, ck).compile(compiler_options={"xla_llvm_disable_expensive_passes": True})
        for ck in (False, True)
    }
    value = jax.jit(lambda *a: loss(*a, False)[0])  # forward only, for the differences
    return vg, value, p0, short


@pytest.mark.slow  # two reverse-mode compiles of simulate
def test_gradients_match_finite_differences(grad_setup, scen):
    """d mse / d (link masses, k_s, eps, Kp, Kd) over 0.4 s of the drag (second-order gains,
    +10 % nominal masses, the controller's soil model fixed), against central differences
    with a relative step of 1e-4. Measured: mse 7.25e-10 rad^2; agreement 4e-7 relative or
    better, except Kd of the bucket (1.5e-5; the loss is 400 times less sensitive to it than
    to eps). Checkpointing gives the same gradient to rounding."""
    vg, value, p0, short = grad_setup
    (v0, ratio), g0 = jax.device_get(vg[False](*p0, short))
    (v1, _), g1 = jax.device_get(vg[True](*p0, short))
    assert np.isfinite(v0) and v0 > 0 and v1 == pytest.approx(v0, rel=1e-13, abs=0)  # measured 8e-15 apart: other fusions
    for a, b in zip(g0, g1):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=0)
    assert np.all(ratio < 1)  # no ram saturates in the slice (the clip would kink the loss)

    rel = 1e-4
    for arg in range(3):
        base = np.asarray(p0[arg])
        for idx in np.ndindex(base.shape):
            h = rel * abs(base[idx])
            up, dn = base.copy(), base.copy()
            up[idx] += h
            dn[idx] -= h
            args_up = list(p0)
            args_dn = list(p0)
            args_up[arg], args_dn[arg] = jnp.asarray(up), jnp.asarray(dn)
            fd = (float(value(*args_up, short)) - float(value(*args_dn, short))) / (2 * h)
            ad = float(g0[arg][idx])
            assert ad == pytest.approx(fd, rel=1e-4, abs=1e-6 * abs(v0) / abs(base[idx])), (arg, idx, ad, fd)


# ----------------------------------------------------------------------------- reference


def test_reference_rates_are_derivatives_of_q(scen, ref):
    """qd_d and qdd_d (exact, by forward-mode autodiff through the path and the IK) against
    central differences of q_d at 1 kHz. The differences' own truncation errors, dt^2/6 q^(3)
    and dt^2/12 q^(4) (estimated from qdd_d), bound the mismatch, except for the second
    difference within a sample of a waypoint, where the jerk jumps and it is only O(dt).
    Measured: 2.9e-5 rad/s (peak qd 2.6 rad/s); 1.2e-4 rad/s^2 away from the waypoints and
    0.032 rad/s^2 at them (peak qdd 11.9 rad/s^2, jerk 172 rad/s^3)."""
    dt = 1e-3
    q, qd, qdd = np.asarray(ref.q), np.asarray(ref.qd), np.asarray(ref.qdd)
    d1 = (q[2:] - q[:-2]) / (2 * dt)
    d2 = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    jerk = (qdd[2:] - qdd[:-2]) / (2 * dt)
    snap = (qdd[2:] - 2 * qdd[1:-1] + qdd[:-2]) / dt**2
    breaks = np.asarray(scen.reference_path().breaks)
    t = np.asarray(ref.t[1:-1])
    near = np.min(np.abs(t[:, None] - breaks[None, :]), axis=1) < 1.5 * dt
    err1 = np.abs(d1 - qd[1:-1]).max(axis=1)
    err2 = np.abs(d2 - qdd[1:-1]).max(axis=1)
    assert err1.max() < 1.01 * dt**2 / 6 * np.abs(jerk).max() + 1e-12
    assert err1.max() < 4e-5
    assert err2[~near].max() < 1.01 * dt**2 / 12 * np.abs(snap[~near]).max() + 1e-9
    assert err2[~near].max() < 2e-4
    assert err2[near].max() < dt * np.abs(jerk).max() and err2[near].max() < 0.05
    np.testing.assert_array_equal(ref.qd[0], 0.0)
    np.testing.assert_allclose(ref.qd[-1], 0.0, atol=1e-12)


def test_min_jerk_path_is_c2_at_waypoints():
    times = [0.0, 0.8, 1.5, 2.7]
    pts = [[6.7, -0.6, -1.65], [6.3, -1.25, -1.9], [6.3, -2.0, -1.9], [4.4, -2.0, -2.3]]
    path = min_jerk_path(times, pts)

    def derivs(t):
        f = lambda tt: evaluate_path(path, tt)  # noqa: E731
        v = lambda tt: jax.jvp(f, (tt,), (jnp.ones_like(tt),))[1]  # noqa: E731
        a = lambda tt: jax.jvp(v, (tt,), (jnp.ones_like(tt),))[1]  # noqa: E731
        t = jnp.asarray(t)
        return np.asarray(f(t)), np.asarray(v(t)), np.asarray(a(t))

    for k, tb in enumerate(times):
        p, v, a = derivs(tb)
        np.testing.assert_allclose(p, pts[k], atol=1e-12)
        np.testing.assert_allclose(v, 0.0, atol=1e-12)  # at rest at every waypoint
        np.testing.assert_allclose(a, 0.0, atol=1e-9)
        if 0 < k < len(times) - 1:
            eps = 1e-7
            lo, hi = derivs(tb - eps), derivs(tb + eps)
            for left, right, tol in zip(lo, hi, (1e-9, 1e-6, 1e-4)):
                np.testing.assert_allclose(left, right, atol=tol)
    # inside a segment the jerk is not zero (it is a quintic, not a hold)
    _, v, _ = derivs(0.4)
    assert np.abs(v).max() > 0.1


_NAMED = r"t = ([-\d.]+) s \(x = ([-\d.]+) m, z = ([-\d.]+) m, phi = ([-\d.]+) rad\)"


def test_unreachable_waypoint_names_time_and_coordinates(machine):
    path = min_jerk_path([0.0, 1.0], [[12.0, -1.5, -2.0], [6.0, -1.5, -2.0]])
    with pytest.raises(ReachError) as exc:
        sample_reference(machine, path, 100.0)
    msg = str(exc.value)
    assert "out of reach" in msg and "annulus 2.570-7.750 m" in msg
    m = re.search(_NAMED, msg)
    assert m, msg
    assert tuple(map(float, m.groups())) == (0.0, 12.0, -1.5, -2.0)
    # a path that runs out of reach leaves the joint limits first: the message names that
    # earliest bad sample, with its time and coordinates (those of the path at that time)
    path = min_jerk_path([0.0, 1.0], [[6.0, -1.5, -2.0], [12.0, -1.5, -2.0]])
    with pytest.raises(ReachError, match="outside the joint limits") as exc:
        sample_reference(machine, path, 100.0)
    t, x, z, phi = map(float, re.search(_NAMED, str(exc.value)).groups())
    np.testing.assert_allclose(np.asarray(evaluate_path(path, t)), [x, z, phi], atol=1e-4)
    with pytest.raises(ReachError, match="outside the joint limits"):
        inverse_kinematics(machine, x, z, phi)
    inverse_kinematics(machine, *np.asarray(evaluate_path(path, t - 0.01)), check=False)


def test_reach_error_names_first_bad_sample(machine):
    path = min_jerk_path([0.0, 1.0], [[6.0, -1.5, -2.0], [12.0, -1.5, -2.0]])
    with pytest.raises(ReachError, match=r"t = 0\.3100 s .* needs theta3"):
        sample_reference(machine, path, 100.0)


def test_joint_limit_violation_names_joint(machine):
    # reachable edge positions but a bucket angle that needs theta4 beyond its upper limit 0.5
    path = min_jerk_path([0.0, 1.0], [[6.0, -1.5, -2.0], [6.0, -1.5, 0.0]])
    with pytest.raises(ReachError, match=r"t = [\d.]+ s \(x = 6.0000 m, z = -1.5000 m, phi = [-\d.]+ rad\) needs theta4 = [-\d.]+ rad, outside the joint limits"):
        sample_reference(machine, path, 100.0)


def test_stroke_limit_violation(machine):
    q = np.asarray(inverse_kinematics(machine, 6.0, -1.5, -2.0))
    from exdyn_jax.rams import ram_lengths

    L = np.asarray(ram_lengths(machine, q))
    tight = dataclasses.replace(machine, rams=dataclasses.replace(machine.rams, length_min=L - 0.02, length_max=L + 0.02))
    # moving the edge 0.5 m down changes every ram length by more than 2 cm
    path = min_jerk_path([0.0, 1.0], [[6.0, -1.5, -2.0], [6.0, -2.0, -2.0]])
    with pytest.raises(ReachError, match=r"t = [\d.]+ s \(x = .* needs (boom|arm|bucket) ram length [\d.]+ m, outside the stroke limits"):
        sample_reference(tight, path, 100.0)
    # the same path is fine on the real machine, and a path that stays put is fine on the tight one
    sample_reference(machine, path, 100.0)
    sample_reference(tight, min_jerk_path([0.0, 1.0], [[6.0, -1.5, -2.0], [6.0, -1.5, -2.0]]), 100.0)


@pytest.mark.parametrize(
    "times, points, match",
    [
        ([0.0, 1.0, 1.0], [[6, -1, -2]] * 3, r"waypoint 2 at t = 1.0 s follows t = 1.0 s"),
        ([0.0, 2.0, 1.0], [[6, -1, -2]] * 3, r"waypoint 2 at t = 1.0 s follows t = 2.0 s"),
        ([0.0, 1.0], [[6, -1, -2]] * 3, r"one time per waypoint"),
        ([0.0], [[6, -1, -2]], r"at least two"),
        ([0.0, 1.0], [[6, -1], [6, -1]], r"shape \(K, 3\)"),
        ([0.0, np.nan], [[6, -1, -2]] * 2, r"waypoint 1 is not finite"),
    ],
)
def test_bad_waypoints(times, points, match):
    with pytest.raises(TrajectoryError, match=match):
        min_jerk_path(times, points)


def test_bad_sampling(machine):
    path = min_jerk_path([0.0, 1.0], [[6.0, -1.5, -2.0], [6.0, -1.6, -2.0]])
    with pytest.raises(TrajectoryError, match="rate and duration must be positive"):
        sample_reference(machine, path, 0.0)


def _csv(tmp_path, text, name="path.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_round_trip(tmp_path, machine):
    t = np.linspace(0.0, 1.0, 11)
    pts = np.stack([6.0 - 0.5 * t, -1.5 - 0.3 * t, -2.0 - 0.2 * t], axis=1)
    body = "t,x,z,phi\n" + "\n".join(",".join(f"{v:.12g}" for v in (tt, *p)) for tt, p in zip(t, pts)) + "\n"
    path = load_path_csv(_csv(tmp_path, body))
    for k in range(len(t)):
        np.testing.assert_allclose(np.asarray(evaluate_path(path, t[k])), pts[k], atol=1e-12)
    direct = spline_path(t, pts)
    np.testing.assert_allclose(np.asarray(path.coeffs), np.asarray(direct.coeffs), rtol=1e-12, atol=1e-12)
    r = sample_reference(machine, path, 200.0)
    assert r.q.shape == (201, 3)


@pytest.mark.parametrize(
    "text, match",
    [
        ("t,x,z\n0,6,-1\n1,6,-1.1\n", r"missing column 'phi' \(header: t, x, z\)"),
        ("t,x,z,phi\n0,6,-1,-2\n1,6,abc,-2\n", r"row 3, column 'z': not a number: 'abc'"),
        ("t,x,z,phi\n0,6,-1,-2\n\n1,6,-1.1\n", r"row 4, column 'phi': not a number: ''"),
        ("t,x,z,phi\n0,6,-1,-2\n1,6,-1.1,inf\n", r"row 3, column 'phi': not finite"),
        ("t,x,z,phi\n0,6,-1,-2\n1,6,-1.1,-2\n1,6,-1.2,-2\n", r"must increase strictly: .*t = 1.0 s follows t = 1.0 s"),
        ("", r"empty file"),
    ],
)
def test_csv_errors(tmp_path, text, match):
    p = _csv(tmp_path, text)
    with pytest.raises(TrajectoryError, match=match) as exc:
        load_path_csv(p)
    assert str(p) in str(exc.value)


def test_csv_missing_file(tmp_path):
    with pytest.raises(TrajectoryError, match="no such file"):
        load_path_csv(tmp_path / "nope.csv")


def test_csv_time_order_error_names_file_row(tmp_path):
    # header on row 1, samples on rows 2-4: the offending sample is on row 4 of the file
    p = _csv(tmp_path, "t,x,z,phi\n0,6,-1,-2\n1,6,-1.1,-2\n1,6,-1.2,-2\n")
    with pytest.raises(TrajectoryError, match=r"row 4\b"):
        load_path_csv(p)
