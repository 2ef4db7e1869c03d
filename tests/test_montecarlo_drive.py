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
