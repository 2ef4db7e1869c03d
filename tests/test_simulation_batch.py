"""simulate_batch against jax.vmap(simulate), float64 (enabled in conftest.py).

Every comparison runs the same closed loop twice, once through the batch layout
(tuple carry, written-out RK4 stages, fusion barriers) and once as a vmap of the
single-trajectory simulator, and asks for agreement to rounding. The figures of
merit are compared at a relative 1e-12, except the tracking errors: e = q_d - q
is a difference of two numbers of order 1 rad that agree to 1e-7, so a change of
q in its last bit moves e by 1e-9 of itself; those are compared at 1e-12 rad
(m for the edge) absolute, i.e. to 1e-12 in the state they come from. The ram
forces likewise at 1e-12 of the force limits, since a small force (the bucket
ram's, 5 % of its limit) is what is left of torques of the size of the limits.

Runs with rams at their force limits for long stretches are chaotic under the
clip: there even ``simulate`` alone and ``jax.vmap(simulate)`` (same code, other
fusions) part after a few hundred steps (measured: 30 % in the hydraulic energy
for k_s x 1000 over the drag), so the batches here keep the rams below their
limits, apart from the one sample that is meant to stall: its flags and the
stall's time and joint agree exactly, its figures of merit to a looser tolerance.
"""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax.sim_options import SimOptions
from exdyn_jax import scenario as sc
from exdyn_jax.controller import Controller, second_order_gains
from exdyn_jax.reference import Reference, sample_reference
from exdyn_jax.simulation import SimSummary, simulate, simulate_batch

ANGLE_FIELDS = ("mse_joint", "mse", "rms")  # compared through sqrt, in rad
FORCE_LIMIT = 1e6  # N: an upper bound of the default machine's ram force limits
KEY = jax.random.PRNGKey(3)


@pytest.fixture(scope="module")
def scen():
    return sc.paper_scenario("paper-acceleration")


@pytest.fixture(scope="module")
def ref5(scen):
    sample = jax.jit(lambda m, p: sample_reference(m, p, scen.rate, 5.0, check=False))
    return jax.device_get(sample(scen.machine, scen.reference_path()))


def window(ref, start, length):
    return Reference(*(jnp.asarray(a[start : start + length]) for a in ref))


def none_like(tree):
    return jax.tree_util.tree_map(lambda _: None, tree)


EXACT_FIELDS = ("diverged", "divergence_time", "stalled", "stall_time", "stall_joint")
#: relative tolerance of the figures of merit of a sample that ran at its force limits after a
#: stall (chaotic under the clip; measured 5e-12 relative over 0.95 s of it)
CHAOTIC_RTOL = 1e-9


def assert_summaries_match(batch: SimSummary, vmapped: SimSummary, chaotic=()):
    """``chaotic``: indices of samples whose figures of merit are compared at :data:`CHAOTIC_RTOL`."""
    assert batch._fields == vmapped._fields
    b, v = jax.device_get(batch), jax.device_get(vmapped)
    for name in EXACT_FIELDS:  # inf where none, else the same step and joint
        np.testing.assert_array_equal(getattr(b, name), getattr(v, name), err_msg=name)
    tame = np.ones(np.shape(b.mse), bool)
    tame[list(chaotic)] = False
    for name in SimSummary._fields:
        x, y = np.asarray(getattr(b, name)), np.asarray(getattr(v, name))
        assert x.shape == y.shape, name
        if name in EXACT_FIELDS:
            continue
        if name in ("reference_outside", "drive"):  # a PathReference's only; the hydraulic drive's only
            assert getattr(b, name) is None and getattr(v, name) is None
            continue
        assert np.all(np.isfinite(x)), name
        if not tame.all():
            np.testing.assert_allclose(x[~tame], y[~tame], rtol=CHAOTIC_RTOL, atol=1e-300, err_msg=name)
            x, y = x[tame], y[tame]
        if name in ANGLE_FIELDS:
            np.testing.assert_allclose(np.sqrt(x), np.sqrt(y), rtol=1e-12, atol=1e-12, err_msg=name)
        elif name == "max_tip_error":
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12, err_msg=name)
        elif name in ("peak_ram_force", "peak_force_ratio"):
            # a ram force is a difference of torques of the size of the limits (1e5 N): a
            # small force (the bucket ram's) carries their rounding, 1e-12 of the limit
            scale = FORCE_LIMIT if name == "peak_ram_force" else 1.0
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12 * scale, err_msg=name)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-300, err_msg=name)


# ----------------------------------------------------------------------------- a batch of soils


@pytest.fixture(scope="module")
def soil_batch(scen, ref5):
    """1 s from t = 1.0 s (the edge enters the soil at 1.05 s and cuts), 8 values of k_s: seven
    from half to three times the paper's, which change the peak ram forces by tens of per cent
    and the tracking error by 1e-10 rad, and 1e5 times, which stalls the arm as the
    edge reaches the ground line (the smooth engagement bites a few cm above it)."""
    ref = window(ref5, 1000, 1001)
    factors = np.array([0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0, 1e5])
    k_s = jnp.asarray(factors * float(scen.soil.k_s))
    soil_axes = dataclasses.replace(none_like(scen.soil), k_s=0)
    m, contact, ctrl = scen.machine, scen.contact, scen.controller

    def old(k):
        one = lambda kk: simulate(m, dataclasses.replace(scen.soil, k_s=kk), contact, ctrl, ref, record=False).summary
        return jax.vmap(one)(k)

    def new(k, barrier):
        soils = dataclasses.replace(scen.soil, k_s=k)
        return simulate_batch(m, soils, contact, ctrl, ref, in_axes=(None, soil_axes, None, None, None),
                              options=SimOptions.batch(fusion_barriers="kinematics" if barrier else "off"))

    compiled = {b: jax.jit(lambda k, b=b: new(k, b)).lower(k_s).compile() for b in (True, False)}
    return dict(
        ref=ref, k_s=k_s, vmapped=jax.jit(old)(k_s), batch={b: c(k_s) for b, c in compiled.items()}, compiled=compiled,
    )


@pytest.mark.slow
@pytest.mark.parametrize("barrier", [True, False], ids=["barrier", "no-barrier"])
def test_soil_batch_matches_vmap_of_simulate(soil_batch, barrier):
    """Measured: the figures of merit agree to 2e-13 relative, the tracking errors to 3e-14 rad
    (both at most, over the seven samples that do not stall)."""
    out, ref = soil_batch["batch"][barrier], soil_batch["vmapped"]
    assert_summaries_match(out, ref, chaotic=[7])
    s = jax.device_get(out)
    assert s.mse.shape == (8,) and s.mse_joint.shape == (8, 3) and s.max_tip_error.shape == (8, 2)
    # the batch is not trivially uniform: the soils change what the rams do
    assert np.all(np.diff(s.peak_ram_force[:7, 0]) < 0)  # boom ram: a stiffer soil holds the bucket up
    assert np.all(s.peak_force_ratio[:7] < 1) and np.all(s.saturation_time[:7] == 0)
    # and the absurd soil stalls the arm as soon as the edge bites, in both layouts from the same step
    assert not np.any(s.diverged) and np.all(np.isinf(s.divergence_time))
    assert not np.any(s.stalled[:7]) and np.all(np.isinf(s.stall_time[:7])) and np.all(s.stall_joint[:7] == -1)
    assert s.stalled[7] and 1.0 < s.stall_time[7] < 1.1 and s.stall_joint[7] == 1  # measured 1.035 s


@pytest.mark.slow
def test_fusion_barrier_survives_compilation(soil_batch):
    """The barrier is an identity lax.cond on a run-time predicate; if JAX or XLA ever saw
    through it the batch would silently lose its speed. Nine per step: the geometry and the soil
    terms at the measured state (shared by the controller and the first RK4 stage) and at the
    three other stages, and the divergence test."""
    assert soil_batch["compiled"][True].as_text().count(" conditional(") == 9
    assert soil_batch["compiled"][False].as_text().count(" conditional(") == 0


# ----------------------------------------------------------------------------- other batched arguments


@pytest.mark.slow
def test_batched_reference_controller_and_noise(scen, ref5):
    """Per-sample dig plans (three 0.2 s windows of the dig: in free air, entering the soil,
    in the drag, and the last again with a reference that turns to NaN after 0.1 s),
    per-sample gains in torque space with a one-sample delay, sensor noise from one key,
    and the controller's soil model fixed."""
    m = scen.machine
    refs = [window(ref5, start, 201) for start in (500, 1000, 2000, 2000)]
    refs[3] = refs[3]._replace(q=refs[3].q.at[100:].set(jnp.nan))
    ref = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *refs)
    base = second_order_gains(0.10, 0.1, space="torque", machine=m, q_operating=ref5.q[2000])
    scale = jnp.asarray([0.8, 1.0, 1.2, 1.0])
    gains = dataclasses.replace(base, kp=scale[:, None] * base.kp, kd=scale[:, None] * base.kd, kf=jnp.zeros((4, 3)))
    ctrl = Controller(gains=gains, mass_offset=0.1, noise_q=np.full(3, 1e-5), noise_qd=np.full(3, 1e-4), delay=True)
    ctrl_axes = dataclasses.replace(none_like(ctrl), gains=dataclasses.replace(none_like(gains), kp=0, kd=0, kf=0))
    soil, contact = scen.soil, scen.contact
    keys = jax.random.split(KEY, 4)

    def one(c, r, k):
        return simulate(m, soil, contact, c, r, nominal_soil=soil, key=k, record=False).summary

    vmapped = jax.jit(jax.vmap(one, in_axes=(ctrl_axes, 0, 0)))(ctrl, ref, keys)
    batch = jax.jit(
        lambda c, r: simulate_batch(m, soil, contact, c, r, in_axes=(None, None, None, ctrl_axes, 0), nominal_soil=soil, key=KEY)
    )(ctrl, ref)
    assert_summaries_match(batch, vmapped)
    s = jax.device_get(batch)
    # the NaN reference diverges in the period that reads its first NaN, in both layouts
    np.testing.assert_array_equal(s.diverged, [False, False, False, True])
    assert s.divergence_time[3] == pytest.approx(2.101, abs=1e-12) and np.all(np.isinf(s.divergence_time[:3]))
    assert not np.any(s.stalled)
    assert s.dig_time[0] == 0 and s.dig_time[2] > 0.19  # the first window is in the air, the last in the soil
    assert len(set(np.asarray(s.rms[:3]).tolist())) == 3


def test_path_references_match_the_sampled_ones(scen):
    """Per-sample dig plans given as paths (each instant of the reference and the
    controller's desired load evaluated inside the time loop) against the same
    plans sampled beforehand: cut depths from 0.35 to 0.6 m, one soil per sample,
    torque-space gains (the feed-forward follows the reference), 1.3 s (the edge
    enters the soil at 1.05 s). The reference's trigonometry differs in the last
    bit (polynomials that vectorise), which the loop carries to about 1e-10; and
    ``reference_outside`` is the planner's test, at every instant."""
    from exdyn_jax.pytree import replace
    from exdyn_jax.reference import PathReference, PiecewisePath, check_reference, dig_path, path_reference
    from exdyn_jax.kinematics import ReachError

    m, plan = scen.machine, scen.plan
    depths = np.array([0.35, 0.5, 0.6, 4.0])  # the last leaves the reach
    paths = [dig_path(replace(plan, cut_depth=np.float64(d))) for d in depths]
    sampled = [sample_reference(m, p, scen.rate, 1.3, check=False) for p in paths]
    ref = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sampled)
    grid = path_reference(paths[0], scen.rate, 1.3)
    pref = PathReference(t=grid.t, path=PiecewisePath(breaks=paths[0].breaks, coeffs=jnp.stack([p.coeffs for p in paths])))
    gains = second_order_gains(0.10, 0.1, space="torque", machine=m, q_operating=sampled[1].q[1000])
    ctrl = Controller(gains=gains, mass_offset=0.1)
    soils = dataclasses.replace(scen.soil, h=jnp.asarray(depths), k_s=float(scen.soil.k_s) * jnp.asarray([0.8, 1.0, 1.2, 1.0]))
    soil_axes = dataclasses.replace(none_like(scen.soil), h=0, k_s=0)
    nominal = scen.soil
    run = jax.jit(lambda r, axes: simulate_batch(m, soils, scen.contact, ctrl, r, in_axes=(None, soil_axes, None, None, axes),
                                                 nominal_soil=nominal), static_argnums=1)
    want = jax.device_get(run(ref, 0))
    got = jax.device_get(run(pref, PathReference(t=None, path=PiecewisePath(breaks=None, coeffs=0))))
    assert want.reference_outside is None
    outside = []
    for r in sampled:
        try:
            check_reference(m, r)
            outside.append(False)
        except ReachError:
            outside.append(True)
    np.testing.assert_array_equal(got.reference_outside, outside)
    assert outside == [False, False, False, True]
    ok = slice(0, 3)  # the unreachable plan's reference is NaN past its reach: compared by its flag only
    np.testing.assert_array_equal(got.diverged[ok], want.diverged[ok])
    assert not np.any(got.diverged[ok]) and np.all(got.dig_time[ok] > 0.2)
    for name in ("mse", "energy", "fill", "dig_time", "peak_ram_force", "peak_force_ratio", "max_tip_error"):
        np.testing.assert_allclose(np.asarray(getattr(got, name))[ok], np.asarray(getattr(want, name))[ok],
                                   rtol=1e-9, atol=1e-300, err_msg=name)


@pytest.mark.slow
def test_batched_machine_free_air_two_substeps(scen, ref5):
    """A batch of machines (link masses +-5 %) in free air, two RK4 substeps per period; the
    controller's nominal model is the true machine plus its mass offset, per sample."""
    m = scen.machine
    scale = jnp.asarray([0.95, 1.0, 1.05, 1.1])
    links = dataclasses.replace(m.links, mass=scale[:, None] * m.links.mass)
    machines = dataclasses.replace(m, links=links)
    m_axes = dataclasses.replace(none_like(m), links=dataclasses.replace(none_like(m.links), mass=0))
    ref = window(ref5, 0, 301)
    ctrl = scen.controller

    vmapped = jax.jit(
        jax.vmap(lambda mm: simulate(mm, None, None, ctrl, ref, options=SimOptions.vmapped(substeps=2), record=False).summary, in_axes=(m_axes,))
    )(machines)
    batch = jax.jit(lambda mm: simulate_batch(mm, None, None, ctrl, ref, in_axes=(m_axes, None, None, None, None),
                                                 options=SimOptions.batch(substeps=2)))(
        machines
    )
    assert_summaries_match(batch, vmapped)
    s = jax.device_get(batch)
    assert np.all(s.fill == 0) and np.all(s.dig_time == 0) and not np.any(s.diverged)
    assert np.all(np.diff(s.peak_ram_force[:, 0]) > 0)  # heavier booms need more force


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "in_axes, message",
    [
        ((None, 0, None, None), "tuple of 5 entries"),
        ((None, 1, None, None, None), "entry for soil may hold only None or 0"),
        ((None, None, None, None, None), "marks no leaf"),
        ((0, None, None, None, None), "is a scalar"),
        ((None, "k_s", None, None, None), "entry for soil may hold only None or 0"),
    ],
)
def test_bad_in_axes_are_named(scen, ref5, in_axes, message):
    ref = window(ref5, 0, 11)
    with pytest.raises(ValueError, match=message):
        simulate_batch(scen.machine, scen.soil, scen.contact, scen.controller, ref, in_axes=in_axes)


def test_batch_sizes_must_agree(scen, ref5):
    ref = window(ref5, 0, 11)
    soils = dataclasses.replace(scen.soil, k_s=jnp.ones(4), eps=jnp.ones(3))
    axes = dataclasses.replace(none_like(scen.soil), k_s=0, eps=0)
    with pytest.raises(ValueError, match="disagree on the batch size"):
        simulate_batch(scen.machine, soils, scen.contact, scen.controller, ref, in_axes=(None, axes, None, None, None))
    soils = dataclasses.replace(scen.soil, k_s=jnp.ones(4))
    with pytest.raises(ValueError, match=r"reference.q has shape \(11, 3\)"):
        simulate_batch(scen.machine, soils, scen.contact, scen.controller, ref, in_axes=(None, 0, None, None, 0))


# ----------------------------------------------------------------------------- two devices

_SHARDED = textwrap.dedent(
    """
    import dataclasses, json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec as P
    from exdyn_jax import scenario as sc
    from exdyn_jax.reference import Reference, sample_reference
    from exdyn_jax.simulation import simulate_batch

    scen = sc.paper_scenario("paper-acceleration")
    ref = jax.jit(lambda m, p: sample_reference(m, p, scen.rate, 1.2, check=False))(scen.machine, scen.reference_path())
    ref = Reference(*(a[1000:1101] for a in ref))
    axes = dataclasses.replace(jax.tree_util.tree_map(lambda _: None, scen.soil), k_s=0)
    k_s = jnp.asarray([0.5, 1.0, 2.0, 1e5]) * scen.soil.k_s

    def run(k):  # a stall window of 20 ms: the absurd soil stalls within the 0.1 s
        soils = dataclasses.replace(scen.soil, k_s=k)
        return simulate_batch(scen.machine, soils, scen.contact, scen.controller, ref, in_axes=(None, axes, None, None, None),
                              stall_window=0.02)

    mesh = Mesh(np.array(jax.devices()), ("batch",))
    sharded = jax.jit(jax.shard_map(run, mesh=mesh, in_specs=P("batch"), out_specs=P("batch")))(k_s)
    single = jax.jit(run)(k_s)
    worst = 0.0
    for name, a, b in zip(single._fields, sharded, single):
        if b is None:  # reference_outside: a PathReference's only
            assert a is None, name
            continue
        a, b = np.asarray(a, float), np.asarray(b, float)
        if name in ("mse_joint", "mse", "rms"):
            a, b = np.sqrt(a), np.sqrt(b)
        finite = np.isfinite(b)
        assert np.array_equal(finite, np.isfinite(a)) and np.array_equal(a[~finite], b[~finite]), name
        if finite.any():
            worst = max(worst, float(np.max(np.abs(a[finite] - b[finite]) / np.maximum(np.abs(b[finite]), 1.0))))
    print(json.dumps(dict(devices=len(jax.devices()), worst=worst, diverged=np.asarray(sharded.diverged).tolist(),
                          stalled=np.asarray(sharded.stalled).tolist())))
    """
)


@pytest.mark.slow
def test_shard_map_over_two_host_devices(tmp_path):
    """The batch engine splits batches over host devices with shard_map: simulate_batch must
    trace inside it (its carry is made to vary over the mesh axis) and give, per sample, what
    one device gives."""
    script = tmp_path / "sharded.py"
    script.write_text(_SHARDED)
    # two host devices on top of the tests' XLA flags (conftest's fast-compile flags: the script
    # calls simulate_batch directly, and with XLA's defaults its two programs compile slower)
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    assert out["worst"] < 1e-12  # relative, or absolute below 1 (rad, m, N, s)
    assert out["diverged"] == [False] * 4 and out["stalled"] == [False, False, False, True]
