"""Monte-Carlo with a mixture of actuators (docs/montecarlo-spec.md, "A mixture of
actuators"): the spec's form and its errors, the actuator's own random stream, a
mixture run against the two single-actuator runs sample by sample, resuming a
mixture run, and the summary by actuator."""

from __future__ import annotations

import json
import textwrap

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from exdyn_jax.cli import main  # noqa: E402
from montecarlo import storage  # noqa: E402
from montecarlo.engine import DRIVE_OUTPUTS, OUTPUTS  # noqa: E402
from montecarlo.spec import (  # noqa: E402
    SpecError,
    STREAMS,
    draw_samples,
    load_spec,
    spec_from_dict,
    spec_to_dict,
)
from montecarlo.summary import FLAGS, actuator_table, plot_summary, summarize  # noqa: E402

DRIVE = {
    "bulk_modulus_scale": {"dist": "uniform", "low": 0.6, "high": 1.4},
    "pump_flow_scale": {"dist": "uniform", "low": 0.8, "high": 1.0},
}
MIXED = {
    "actuator": {"force": 1.0, "hydraulic": 1.0},
    "classes": {"dry_sand": 0.5, "silty_clay": 0.5},
    "parameters": {**DRIVE, "mass_offset": {"dist": "uniform", "low": 0.0, "high": 0.2}},
}


def _without(d, *keys):
    return {k: v for k, v in d.items() if k not in keys}


# ----------------------------------------------------------------------------- the spec


def test_a_mixture_of_actuators_reads_and_writes_back():
    spec = spec_from_dict({**MIXED, "actuator": {"force": 1.0, "hydraulic": 3.0}})
    assert spec.actuator_probabilities() == {"force": 0.25, "hydraulic": 0.75}
    assert spec.actuators() == ("force", "hydraulic")
    assert spec_to_dict(spec)["actuator"] == {"force": 1.0, "hydraulic": 3.0}
    assert spec_from_dict(spec_to_dict(spec)) == spec
    one = spec_from_dict({**MIXED, "actuator": {"force": 0.0, "hydraulic": 1.0}})
    assert one.actuators() == ("hydraulic",)  # a zero weight is allowed, never drawn
    plain = spec_from_dict({"classes": {"dry_sand": 1.0}, "actuator": "hydraulic"})
    assert plain.actuator_probabilities() == {"hydraulic": 1.0} and spec_to_dict(plain)["actuator"] == "hydraulic"


@pytest.mark.parametrize("actuator, message", [
    ({"forc": 1.0}, r"mix.toml: actuator.forc: unknown actuator \(did you mean force\?\); known: force, hydraulic"),
    ({"force": -0.5, "hydraulic": 1.0}, r"mix.toml: actuator.force: weight must be >= 0, got -0.5"),
    ({"force": 0.0, "hydraulic": 0.0}, r"mix.toml: actuator: the weights are all zero"),
    ({"force": "half", "hydraulic": 1.0}, r"mix.toml: actuator.force: weight must be a finite number, got 'half'"),
    ({"force": float("nan"), "hydraulic": 1.0}, r"mix.toml: actuator.force: weight must be a finite number"),
    ({}, r"mix.toml: actuator: must name at least one entry"),
    ([0.5, 0.5], r"mix.toml: actuator: must be one of force, hydraulic \(a string\) or a table of their weights"),
    ({"force": 1.0, "hydraulic": 0.0},
     r"mix.toml: parameters.bulk_modulus_scale: samples the hydraulic drive, but the spec's actuator mixture gives "
     r"hydraulic no weight"),
])
def test_a_bad_mixture_is_named_with_the_file_and_key(tmp_path, actuator, message):
    with pytest.raises(SpecError, match=message):
        spec_from_dict({**MIXED, "actuator": actuator}, source="mix.toml")


def test_a_bad_mixture_in_a_file_names_the_file(tmp_path):
    p = tmp_path / "mix.toml"
    p.write_text('actuator = { force = 0.5, hydralic = 0.5 }\n[classes]\ndry_sand = 1\n')
    with pytest.raises(SpecError, match=rf"^{p}: actuator.hydralic: unknown actuator \(did you mean hydraulic\?\)"):
        load_spec(p)


# ----------------------------------------------------------------------------- the draws


def test_the_actuator_draw_has_its_own_stream():
    """Sample i's soil, model and other draws do not depend on the mixture, and
    a hydraulic sample's drive factors are those of a hydraulic-only spec."""
    assert len(set(STREAMS.values())) == len(STREAMS)  # every quantity its own stream
    n, seed = 4000, 5
    mixed = draw_samples(spec_from_dict({**MIXED, "actuator": {"force": 1.0, "hydraulic": 3.0}}), n, seed)
    drive = draw_samples(spec_from_dict({**MIXED, "actuator": "hydraulic"}), n, seed)
    force = draw_samples(spec_from_dict({**MIXED, "actuator": "force", "parameters": {"mass_offset": MIXED["parameters"]["mass_offset"]}}),
                         n, seed)
    hyd = mixed.actuator == "hydraulic"
    assert abs(hyd.mean() - 0.75) < 0.03  # the weights, normalised
    np.testing.assert_array_equal(mixed.soil_class, force.soil_class)
    np.testing.assert_array_equal(mixed.model, force.model)
    for k in force.values:
        np.testing.assert_array_equal(mixed.values[k], force.values[k])
    for k in DRIVE:
        np.testing.assert_array_equal(mixed.values[k][hyd], drive.values[k][hyd])
        assert np.all(np.isnan(mixed.values[k][~hyd]))  # no drive, no drive factor
    assert set(force.actuator) == {"force"} and set(drive.actuator) == {"hydraulic"}
    # the same samples, whatever the slice
    part = draw_samples(spec_from_dict({**MIXED, "actuator": {"force": 1.0, "hydraulic": 3.0}}), 10, seed, start=100)
    np.testing.assert_array_equal(part.actuator, mixed.actuator[100:110])
    assert mixed.slice(100, 110) == part


# ----------------------------------------------------------------------------- runs

DURATION = "0.05"  # s: the start of the approach, enough to run both programs
N = 6


def _spec_file(tmp_path, name, data):
    import tomli_w

    p = tmp_path / f"{name}.toml"
    p.write_bytes(tomli_w.dumps(data).encode())
    return p


def _run(spec, out, *extra):
    rc = main(["montecarlo", "--spec", str(spec), "--n", str(N), "--duration", DURATION, "--out", str(out), "--no-progress",
               "--no-figures", "--devices", "1", "--block", "2", "--gains", "second-order", "--seed", "2", *extra])
    assert rc == 0
    return storage.read_table(out / "samples.csv")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The mixture, and the same spec on each actuator alone, with one seed and block."""
    tmp = tmp_path_factory.mktemp("mix")
    mixed = _run(_spec_file(tmp, "mixed", MIXED), tmp / "mixed", "--chunk", "4")
    force = _run(_spec_file(tmp, "force", {**MIXED, "actuator": "force",
                                           "parameters": _without(MIXED["parameters"], *DRIVE)}), tmp / "force")
    drive = _run(_spec_file(tmp, "drive", {**MIXED, "actuator": "hydraulic"}), tmp / "drive")
    return tmp, mixed, force, drive


@pytest.mark.slow
def test_a_mixture_run_is_the_two_single_actuator_runs_sample_by_sample(runs):
    tmp, mixed, force, drive = runs
    hyd = mixed["actuator"] == "hydraulic"
    assert hyd.any() and not hyd.all(), mixed["actuator"]  # the seed draws both
    assert list(mixed["sample"]) == list(range(N))
    np.testing.assert_array_equal(force["actuator"], np.full(N, "force"))
    for k in ("soil_class", "model", "phi", "cohesion", "mass_offset", *OUTPUTS):
        for rows, single in ((~hyd, force), (hyd, drive)):
            np.testing.assert_array_equal(mixed[k][rows], single[k][rows], err_msg=k)  # bit for bit: the same program
    for k in (*DRIVE_OUTPUTS, *DRIVE):
        np.testing.assert_array_equal(mixed[k][hyd], drive[k][hyd], err_msg=k)
        assert np.all(np.isnan(mixed[k][~hyd])), k  # the force model has no drive
    assert not any(k in force for k in (*DRIVE_OUTPUTS, *DRIVE))  # a force-only run's table is as before
    s = json.loads((tmp / "mixed" / "summary.json").read_text())
    assert s["actuators"] == ["force", "hydraulic"]
    assert s["failures"]["by_actuator"]["hydraulic"]["n"] == int(hyd.sum())
    assert s["drive"]["n"] == int(np.sum(hyd & ~mixed["diverged"] & ~mixed["unreachable"]))  # the drive's rows only
    assert s["outputs"]["mse"]["by_actuator"]["force"]["count"] == int(np.sum(~hyd & ~mixed["failed"]))
    lim = s["rams"]["boom"]["by_actuator"]
    assert lim["force"]["limit_push"] != lim["hydraulic"]["limit_push"]  # each actuator against its own limits
    t = storage.read_table(tmp / "mixed" / "actuators.csv", kinds={"actuator": "str"})
    assert list(t["actuator"]) == ["force", "hydraulic", "all"]
    assert list(t["count"]) == [int((~hyd).sum()), int(hyd.sum()), N]
    assert not (tmp / "force" / "actuators.csv").exists()


@pytest.mark.slow
def test_an_interrupted_mixture_run_resumes_to_the_same_table(runs, tmp_path, monkeypatch):
    import montecarlo.runner as runner_module

    _, mixed, _, _ = runs
    spec = _spec_file(tmp_path, "mixed", MIXED)
    out = tmp_path / "stopped"
    real = runner_module.run_montecarlo

    def stop_after_chunk_0(c):
        if c == 0:
            raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(runner_module, "run_montecarlo", lambda *a, **kw: real(*a, **kw, on_chunk=stop_after_chunk_0))
        assert main(["montecarlo", "--spec", str(spec), "--n", str(N), "--duration", DURATION, "--out", str(out),
                     "--no-progress", "--no-figures", "--devices", "1", "--block", "2", "--gains", "second-order",
                     "--seed", "2", "--chunk", "4"]) == 130
    assert [p.name.split(".")[0] for p in (out / "chunks").iterdir()] == ["chunk-000000"]
    resumed = _run(spec, out, "--chunk", "4", "--resume")
    assert json.loads((out / "summary.json").read_text())["run"]["chunks_resumed"] == 1
    assert resumed.keys() == mixed.keys()
    for k in mixed:
        np.testing.assert_array_equal(resumed[k], mixed[k], err_msg=k)


# ----------------------------------------------------------------------------- the summary


def _table(n=200, seed=0):
    """A results table of both actuators: the drive's digs have twice the MSE
    and stall in every fourth row; the force model's have no drive columns."""
    rng = np.random.default_rng(seed)
    act = np.where(np.arange(n) % 2 == 0, "force", "hydraulic")
    hyd = act == "hydraulic"
    t = {"sample": np.arange(n), "soil_class": rng.choice(["dry_sand", "silty_clay"], n),
         "model": np.full(n, "alekseeva"), "actuator": act, "phi": rng.uniform(0.2, 0.6, n),
         "bulk_modulus_scale": np.where(hyd, rng.uniform(0.6, 1.4, n), np.nan)}
    for o in OUTPUTS:
        t[o] = rng.uniform(0.5, 1.0, n)
    t["mse"] = np.where(hyd, 2e-3, 1e-3)
    t["divergence_time"] = np.full(n, np.inf)
    for f in FLAGS:
        t[f] = np.zeros(n, bool)
    stalls = hyd & (np.arange(n) % 4 == 1)
    t["stalled"] = t["failed"] = stalls
    t["stall_time"] = np.where(stalls, 1.0, np.inf)
    t["stall_joint"] = np.where(stalls, 2, -1)
    for o in DRIVE_OUTPUTS:
        t[o] = np.where(hyd, rng.uniform(1e6, 3e7, n), np.nan)
    return t


def test_the_summary_breaks_the_statistics_down_by_actuator(tmp_path):
    t = _table()
    hyd = t["actuator"] == "hydraulic"
    lim = {"force": {r: (1e5, 8e4) for r in ("boom", "arm", "bucket")},
           "hydraulic": {r: (7e4, 5e4) for r in ("boom", "arm", "bucket")}}
    s = summarize(t, sampled=["phi", "bulk_modulus_scale"], limits_by_actuator=lim)
    assert s["actuators"] == ["force", "hydraulic"]
    f = s["failures"]["by_actuator"]
    assert f["force"] == {"n": 100, **{k: 0 for k in FLAGS}}
    assert f["hydraulic"]["stalled"] == f["hydraulic"]["failed"] == 50 and f["hydraulic"]["n"] == 100
    mse = s["outputs"]["mse"]["by_actuator"]
    assert mse["force"]["p50"] == 1e-3 and mse["hydraulic"]["p50"] == 2e-3 and mse["hydraulic"]["count"] == 50
    assert s["drive"]["n"] == 100  # over the drive's digs only: the force model's NaNs stay out
    assert s["drive"]["rams"]["boom"]["peak_pressure"]["count"] == 100
    assert s["drive"]["rams"]["bucket"]["stalled"] == 50
    ram = s["rams"]["boom"]
    assert ram["limit_push"] is None  # the limits differ between the actuators
    assert ram["by_actuator"]["hydraulic"]["limit_push"] == 7e4 and ram["by_actuator"]["force"]["limit_pull"] == 8e4
    assert s["parameters"]["bulk_modulus_scale"]["count"] == 100  # drawn for the drive's samples only
    json.dumps(s, allow_nan=False)
    a = actuator_table(t)
    assert list(a["actuator"]) == ["force", "hydraulic", "all"] and list(a["stalled"]) == [0, 50, 50]
    names = [p.name for p in plot_summary(t, tmp_path, sampled=["phi", "bulk_modulus_scale"])]
    assert {"outputs_by_actuator.png", "flags_by_actuator.png", "drive.png"} <= set(names)


def test_a_table_without_an_actuator_column_is_summarised_as_before():
    t = _without(_table(), "actuator", *DRIVE_OUTPUTS, "bulk_modulus_scale")
    s = summarize(t, sampled=["phi"])
    assert "actuators" not in s and "by_actuator" not in s["failures"] and "by_actuator" not in s["rams"]["boom"]
    bad = {**_table(), "actuator": np.full(200, "electric")}
    with pytest.raises(ValueError, match="table column 'actuator': unknown actuator 'electric'"):
        summarize(bad, sampled=["phi"])
