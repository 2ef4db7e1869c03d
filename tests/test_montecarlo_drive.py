"""Monte-Carlo on the hydraulic drive (docs/montecarlo-spec.md, "On the hydraulic
drive"): the spec's actuator and time scale, the drive's sampled parameters, the
drive's columns against single simulations, and the shipped example end to end."""

from __future__ import annotations

import dataclasses
import json

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exdyn_jax.cli import main  # noqa: E402
from exdyn_jax.controller import Controller, second_order_gains  # noqa: E402
from exdyn_jax.machine import koivo1996  # noqa: E402
from exdyn_jax.reference import default_dig_plan, sample_reference  # noqa: E402
from exdyn_jax.scenario import Scenario  # noqa: E402
from exdyn_jax.simulation import simulate  # noqa: E402
from exdyn_jax.soil import SoilContact, silty_clay_1996  # noqa: E402
from montecarlo import storage  # noqa: E402
from montecarlo.engine import DRIVE_OUTPUTS, OUTPUTS, DigBatch, base_for_spec  # noqa: E402
from montecarlo.spec import SpecError, draw_samples, hydraulic_spec_path, load_spec, spec_from_dict, spec_to_dict  # noqa: E402

DRIVE_SPEC = {
    "actuator": "hydraulic",
    "time_scale": 4.0,
    "classes": {"silty_clay": 1.0},
    "parameters": {
        "bulk_modulus_scale": {"dist": "uniform", "low": 0.6, "high": 1.4},
        "valve_flow_scale": {"dist": "uniform", "low": 0.85, "high": 1.15},
        "dead_volume_scale": {"dist": "uniform", "low": 0.7, "high": 1.5},
        "pump_flow_scale": {"dist": "uniform", "low": 0.8, "high": 1.0},
    },
}


def test_the_spec_names_the_actuator_and_the_pace():
    spec = spec_from_dict(DRIVE_SPEC)
    assert spec.actuator == "hydraulic" and spec.time_scale == 4.0
    assert spec_from_dict(spec_to_dict(spec)) == spec
    plain = spec_from_dict({"classes": {"dry_sand": 1.0}})
    assert plain.actuator == "force" and plain.time_scale == 1.0
    assert "actuator" not in spec_to_dict(plain) and "time_scale" not in spec_to_dict(plain)  # old specs read as before
    shipped = load_spec(hydraulic_spec_path())
    assert shipped.actuator == "hydraulic" and "bulk_modulus_scale" in shipped.parameters


@pytest.mark.parametrize("change, message", [
    ({"actuator": "electric"}, "actuator"),
    ({"actuator": 1}, "actuator"),
    ({"time_scale": 0.0}, "time_scale"),
    ({"time_scale": "slow"}, "time_scale"),
    ({"actuator": "force"}, "parameters.bulk_modulus_scale: samples the hydraulic drive"),
])
def test_bad_drive_entries_are_named(change, message):
    with pytest.raises(SpecError, match=message):
        spec_from_dict({**DRIVE_SPEC, **change})


def test_drawing_the_drive_leaves_the_other_draws_alone():
    """The drive's names draw from their own streams: adding them to a spec
    does not change the soil's draws."""
    with_drive = draw_samples(spec_from_dict(DRIVE_SPEC), 6, seed=3)
    without = draw_samples(spec_from_dict({k: v for k, v in DRIVE_SPEC.items() if k != "parameters"}), 6, seed=3)
    np.testing.assert_array_equal(with_drive.values["phi"], without.values["phi"])
    assert np.ptp(with_drive.values["bulk_modulus_scale"]) > 0


@pytest.fixture(scope="module")
def drive_base():
    m, soil = koivo1996(), silty_clay_1996()
    plan = default_dig_plan(soil)
    gains = second_order_gains(0.10, 0.3)
    base = Scenario(machine=m, soil=None, plan=plan, contact=SoilContact(ground_height=plan.ground_height),
                    controller=Controller(gains=gains, mass_offset=np.float64(0.1)), controller_soil=soil,
                    rate=1000.0, duration=0.15)
    return base_for_spec(base, spec_from_dict(DRIVE_SPEC))


def test_the_base_runs_on_the_drive_at_the_spec_s_pace(drive_base):
    assert drive_base.actuator == "hydraulic" and drive_base.substeps == 16
    assert drive_base.machine.hydraulics.flow_sharing  # the shared pump, as exdyn dig --actuator hydraulic
    assert drive_base.duration == pytest.approx(0.6)
    assert drive_base.dig_duration() == pytest.approx(0.6)


@pytest.mark.slow
def test_the_drive_columns_are_each_sample_s_simulation(drive_base):
    """Two samples of the drive's parameters through the batch engine against
    simulate on the same machine, scenario and reference."""
    spec = spec_from_dict(DRIVE_SPEC)
    samples = draw_samples(spec, 2, seed=1)
    names = tuple(samples.values)
    batch = DigBatch(drive_base, names, ("alekseeva",), block=2, devices=jax.local_devices()[:1])
    assert batch.outputs == (*OUTPUTS, *DRIVE_OUTPUTS)
    got = batch({k: np.asarray(v) for k, v in samples.values.items()}, np.asarray(samples.model))
    b = batch.base
    ref = sample_reference(b.machine, b.reference_path(), b.rate, b.duration, check=False)
    for i in range(2):
        v = {k: float(np.asarray(samples.values[k])[i]) for k in names}
        h = b.machine.hydraulics
        h = dataclasses.replace(h, bulk_modulus=h.bulk_modulus * v["bulk_modulus_scale"],
                                valve_rated_flow=np.asarray(h.valve_rated_flow) * v["valve_flow_scale"],
                                dead_volume_head=np.asarray(h.dead_volume_head) * v["dead_volume_scale"],
                                dead_volume_rod=np.asarray(h.dead_volume_rod) * v["dead_volume_scale"],
                                pump_flow=h.pump_flow * v["pump_flow_scale"])
        m = dataclasses.replace(b.machine, hydraulics=h)
        soil = batch._template_soil(drive_base, {})
        soil = dataclasses.replace(soil, **{k: np.float64(v[k]) for k in ("density", "phi", "cohesion", "delta", "adhesion",
                                                                           "k_s", "eps") if hasattr(soil, k)})
        one = simulate(m, soil, b.contact, b.controller, ref, nominal_soil=b.controller_soil, actuator="hydraulic",
                       record=False).summary
        d = one.drive
        np.testing.assert_allclose(got["mse"][i], one.mse, rtol=1e-7)
        np.testing.assert_allclose(got["pump_energy"][i], d.pump_energy, rtol=1e-7)
        np.testing.assert_allclose(got["peak_pressure_boom"][i], max(d.peak_p_head[0], d.peak_p_rod[0]), rtol=1e-7)
        np.testing.assert_allclose(got["min_pressure"][i], np.min(d.min_pressure), rtol=1e-7)
    assert got["pump_energy"][0] != got["pump_energy"][1]


@pytest.mark.slow
def test_exdyn_montecarlo_on_the_shipped_drive_example(tmp_path, capsys):
    out = tmp_path / "mc"
    rc = main(["montecarlo", "--spec", "hydraulic", "--n", "4", "--block", "2", "--duration", "0.1", "--out", str(out),
               "--no-progress", "--gains", "second-order"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "peak pressure MPa" in text and "pump energy kJ" in text
    t = storage.read_table(out / "samples.csv")
    for k in DRIVE_OUTPUTS + ("bulk_modulus_scale", "pump_flow_scale"):
        assert k in t and np.all(np.isfinite(t[k])), k
    s = json.loads((out / "summary.json").read_text())
    assert s["drive"]["n"] == 4 and set(s["drive"]["rams"]) == {"boom", "arm", "bucket"}
    assert s["run"]["steps_per_dig"] == 401  # 0.1 s at a quarter of the pace
    assert "drive.png" in s["figures"] and (out / "drive.png").stat().st_size > 10_000


def _held(machine, spool_cmd=0.5, cmd=1e5, relief=False, length=None):
    """The stall test's "held at a limit" for one drive state, equal on every ram."""
    from exdyn_jax.closed_loop import DriveSignals, Signals
    from exdyn_jax.simulation import stall_held

    mid = tuple(0.5 * (float(np.asarray(machine.rams.length_min)[i]) + float(np.asarray(machine.rams.length_max)[i]))
                for i in range(3))
    three = lambda v: (v,) * 3  # noqa: E731
    drive = DriveSignals(p_head=three(3.2e7 if relief else 2e7), p_rod=three(1.8e7), spool=three(spool_cmd),
                         spool_cmd=three(spool_cmd), relief=three(relief), pump_flow=0.0)
    sig = Signals(q=three(0.0), qd=three(0.0), tip=(0.0, 0.0), ram_length=mid if length is None else three(length),
                  ram_force=three(cmd), ram_force_cmd=three(cmd), ram_power=three(0.0), f_tip=(0.0, 0.0),
                  saturated=three(relief or abs(spool_cmd) >= 1), cut=0.0, drive=drive)
    return [bool(h) for h in stall_held(machine, sig)]


def test_a_port_relief_alone_does_not_hold_a_ram_for_the_stall_test():
    """On the drive a ram is at a limit for the stall test when its spool is at
    its stop (or it is at a stroke end): not for a chamber at the relief setting
    while the other is pressurised (the ram still delivers the command), nor for
    a force command beyond the drive's limit while the spool has travel left."""
    from exdyn_jax.drive_capability import ram_force_limits

    m = koivo1996()
    push, pull = (np.asarray(x) for x in ram_force_limits(m))
    assert _held(m) == [False] * 3
    assert _held(m, relief=True) == [False] * 3
    assert _held(m, cmd=float(push.max()) * 2.0) == [False] * 3
    assert _held(m, spool_cmd=-1.0) == [True] * 3
    assert _held(m, spool_cmd=1.0, cmd=-float(pull.max()) * 2.0, relief=True) == [True] * 3
    assert _held(m, length=float(np.asarray(m.rams.length_max).max()) + 0.1) == [True] * 3  # beyond a stroke end


@pytest.mark.slow
def test_the_drive_is_not_stalled_while_a_relief_opens_below_the_force_limit():
    """Sample 3 of the shipped drive example (silty clay, 0.3 s gains): from 9.2 s
    the soil holds the bucket ram's head chamber at its relief while the ram
    delivers the commanded force, below the drive's limit, and the bucket runs
    0.05-0.15 rad ahead. That is not a stall (the force model, with the same
    command, would not flag it: its bucket stalls at 11.23 s, and the drive's
    arm at 11.07 s, each at its limit)."""
    from exdyn_jax.drive_capability import ram_force_limits
    from exdyn_jax.simulation import default_options
    from exdyn_jax.variation import vary

    spec = load_spec(hydraulic_spec_path())
    m, plan = koivo1996(), default_dig_plan()
    base = Scenario(machine=m, soil=None, plan=plan, contact=SoilContact(ground_height=plan.ground_height),
                    controller=Controller(gains=second_order_gains(0.10, 0.3), mass_offset=np.float64(0.1)),
                    controller_soil=silty_clay_1996(), rate=1000.0, duration=10.4 / spec.time_scale)
    base = base_for_spec(base, spec)
    samples = draw_samples(spec, 4, seed=0)
    assert samples.soil_class[3] == "silty_clay"
    batch = DigBatch(base, tuple(samples.values), ("alekseeva",), block=1, devices=jax.local_devices()[:1])
    b = batch.base
    batched, axes = vary(b, batch.changes({k: np.asarray(v)[3:4] for k, v in samples.values.items()}, np.eye(3)[[0]]))
    one = jax.tree_util.tree_map(lambda a, x: x if a is None else x[0], axes, batched, is_leaf=lambda x: x is None)
    ref = sample_reference(b.machine, b.reference_path(), b.rate, b.duration, check=False)
    r = simulate(one.machine, one.soil, one.contact, one.controller, ref, nominal_soil=one.controller_soil,
                 actuator="hydraulic", options=default_options("hydraulic").replace(substeps=b.substeps))
    assert not bool(r.summary.stalled)  # up to 10.4 s
    j = 2  # the bucket
    relief = float(np.asarray(m.rams.relief_pressure))
    error = np.abs(np.asarray(r.q_des)[:, j] - np.asarray(r.q)[:, j])
    open_ = (np.asarray(r.p_head)[:, j] > relief) | (np.asarray(r.p_rod)[:, j] > relief)
    push, _ = ram_force_limits(one.machine)
    cmd = np.asarray(r.ram_force_cmd)[:, j]
    # the old rule (a relief open counted as a limit) held for 0.2 s from about 9.2 s
    old = (error > 0.05) & open_
    runs = np.convolve(old.astype(int), np.ones(200, int), "valid") == 200
    first = int(np.argmax(runs))
    assert runs.any() and 9.0 < float(np.asarray(r.t)[first]) < 9.4
    window = slice(first, first + 200)
    assert np.all(cmd[window] < 0.9 * float(push[j]))  # the command inside what the drive holds
    np.testing.assert_allclose(np.asarray(r.ram_force)[window, j], cmd[window], rtol=0.06)  # and delivered
    assert np.all(np.abs(np.asarray(r.spool_cmd)[window, j]) < 1.0)
