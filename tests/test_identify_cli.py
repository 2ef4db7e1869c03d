"""``exdyn identify``: the shipped example end to end, the outputs, and every input error."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from exdyn_jax import cli
from exdyn_jax.config_io import load_soil
from exdyn_jax.machine import load_machine
from identification.examples import EXAMPLE_DIR, example_logs

FILES = {"fitted_machine.toml", "fitted_soil.toml", "report.json", "predictions.csv", "forces.png", "residuals.png",
         "angles.png", "soil.png"}


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def finite_or_none(tree, where="report"):
    """Every number of a JSON tree is finite (undetermined values are null)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            finite_or_none(v, f"{where}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            finite_or_none(v, f"{where}[{i}]")
    elif isinstance(tree, float):
        assert math.isfinite(tree), where


@pytest.fixture(scope="module")
def ls_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("id") / "ls"
    code, stdout, stderr = run_main(["identify", "--soil", "dry_sand", "--out", out])
    assert code == 0, stderr
    return out, stdout, stderr


def test_shipped_example_is_installed():
    paths = example_logs()
    assert len(paths) == 4  # the free-air excitation, then three digs
    assert json.loads(paths[0].with_suffix(".json").read_text())["free_air"] is True
    for p in paths:
        assert p.is_file() and p.with_suffix(".json").is_file()
        assert (p.parent / "true_machine.toml").is_file()
    for p in paths[1:]:
        assert (p.parent / "true_soil.toml").is_file()
        assert json.loads(p.with_suffix(".json").read_text())["cut_depth_m"] in (0.3, 0.4, 0.5)
    assert EXAMPLE_DIR.is_dir()


@pytest.mark.slow
def test_example_fit_writes_every_output(ls_run):
    out, stdout, stderr = ls_run
    assert FILES <= {p.name for p in out.iterdir()}
    assert "shipped example" in stderr and "least squares" in stderr  # progress lines
    # the slow compiles of the outputs are announced too
    for words in ("compiling the prediction program on the first run", "simulating the joint angles open loop",
                  f"writing {out}"):
        assert words in stderr, (words, stderr)
    report = json.loads((out / "report.json").read_text())
    finite_or_none(report)
    assert report["method"] == "ls"
    assert [log["role"] for log in report["logs"]] == ["fit", "fit", "fit", "held-out"]
    # the sidecars give each dig's slice depth; the excitation has no soil
    geometry = report["cut_geometry"]
    assert geometry[0]["h"]["source"] == "free air (no soil)"
    assert [g["h"]["value"] for g in geometry[1:]] == [0.3, 0.4]
    assert all(g["h"]["source"] == "sidecar" for g in geometry[1:])
    base = report["base_parameters"]
    assert len(base) == 18  # 15 machine + 3 soil: two slices separate k_p k_s from k_p mu N
    assert any(b["name"] == "k_p mu N" for b in base)
    assert all(b["std_error"] is not None and b["std_error"] > 0 for b in base)
    assert any("m2" in s for s in report["least_squares"]["undetermined"])  # the boom's mass is not identifiable
    held = report["held_out"]
    assert held["n_logs"] == 1 and len(held["torque"]["relative_rms"]) == 3
    # the default integral form: its held-out error too, over 0.1 s intervals
    assert report["options"]["form"] == "integral" and report["options"]["interval_samples"] == 20
    assert report["least_squares"]["form"] == "integral"
    integral = held["integral"]
    assert integral["interval_samples"] == 20 and integral["n_intervals"] > 30  # 5 s, less the stall and switching samples
    assert max(integral["relative_rms"]) < 0.1  # of the integrated torque over each interval (0.04 measured)
    # the simulated windows as the simulation-error fit's rollouts: the sidecar's hold, 1 ms sub-steps
    simulated = held["simulation"]
    assert simulated["hold"] == ["linear-held"] and simulated["substeps"] == 5
    assert report["files"] == sorted(FILES | {"report.json"})
    assert "held-out torque error" in stdout and "held-out integral-form error" in stdout


@pytest.mark.slow
def test_fitted_files_are_usable(ls_run, tmp_path):
    out, _, _ = ls_run
    machine = load_machine(out / "fitted_machine.toml")
    assert np.all(np.asarray(machine.links.mass) > 0)
    soil = load_soil(out / "fitted_soil.toml")
    assert float(soil.soil.k_s) > 0
    # the ground line of the digs it was fitted on (the sidecars'), not the free-air log's
    assert soil.contact["ground_height"] == json.loads(example_logs()[1].with_suffix(".json").read_text())["ground_height"]
    code, _, stderr = run_main(["dig", "--machine", out / "fitted_machine.toml", "--soil", out / "fitted_soil.toml",
                                "--duration", "2.0", "--out", tmp_path / "dig"])
    assert code == 0, stderr
    summary = json.loads((tmp_path / "dig" / "summary.json").read_text())
    assert summary["dig_time_s"] > 0 and summary["bucket_fill"] > 0 and summary["warnings"] == []


def test_fitted_contact_leaves_out_free_air_and_differing_ground_lines():
    import dataclasses

    from exdyn_jax.cli.identify import fitted_contact
    from identification.data import load_logs
    from exdyn_jax.machine import koivo1996

    logs = load_logs(example_logs(), machine=koivo1996())
    assert logs[0].meta["free_air"] is True
    assert fitted_contact(logs)["ground_height"] == logs[1].ground_height
    assert fitted_contact(logs[:1]) == {}
    lower = dataclasses.replace(logs[2], ground_height=logs[1].ground_height - 0.5)
    c = fitted_contact([logs[0], logs[1], lower])
    assert "ground_height" not in c and c["mode"] == logs[1].contact.mode


@pytest.mark.slow
def test_predictions_csv_has_every_sample(ls_run):
    out, _, _ = ls_run
    with open(out / "predictions.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    n = 0
    for p in example_logs():
        with open(p) as fh:
            n += sum(1 for _ in fh) - 1
    assert len(rows) == n
    assert {r["kind"] for r in rows} == {"fit", "held-out"}
    assert all(math.isfinite(float(r["F_arm_predicted"])) for r in rows)
    # the fitted machine at the logs' motion: most samples' forces to a few
    # per cent of their RMS (the rest are the rams switching between limits)
    fit = [r for r in rows if r["kind"] == "fit"]
    for ram in ("boom", "arm", "bucket"):
        measured = np.array([float(r[f"F_{ram}_measured"]) for r in fit])
        predicted = np.array([float(r[f"F_{ram}_predicted"]) for r in fit])
        assert np.median(np.abs(predicted - measured)) < 0.05 * np.sqrt(np.mean(measured**2)), ram


def _copy_example(tmp_path: Path) -> list[Path]:
    out = []
    for p in example_logs():
        d = tmp_path / p.parent.name
        shutil.copytree(p.parent, d)
        out.append(d / p.name)
    return out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--fit", "inertial,mass"], "--fit: unknown entry 'mass'"),
        (["--sensors", "delay"], "--sensors: sensor terms are fitted by --method simulation only"),
        (["--method", "simulation", "--sensors", "gyro"], "--sensors: unknown entry 'gyro'"),
        (["--soil", "none", "--soil-per-dig"], "--soil-per-dig needs a prior soil"),
        (["--soil", "none", "--fit", "soil"], "--fit soil needs a prior soil"),
        (["--cut-depth", "0.3,0.4"], "--cut-depth: give one depth or one per log (4), got 2"),
        (["--cut-depth", "-0.3"], "--cut-depth -0.3: depths must be positive"),
        (["--cut-depth", "deep"], "--cut-depth 'deep': expected numbers"),
        (["--holdout", "4"], "--holdout 4: must leave at least one"),
        (["--soil", "loam"], "--soil loam: no such file"),
        (["--smoothing-order", "1"], "--smoothing-order 1: must be >= 2"),
        (["--machine", "nosuch.toml"], "--machine"),
        (["--method", "equation", "--optimizer", "adam"], "optimizer: 'adam' works on the acceleration form only"),
        (["--optimizer", "newton"], "--optimizer: invalid choice: 'newton'"),
        (["--force-noise", "0.005"], "--force-noise: only --method simulation models the forces' noise"),
        (["--cut-depth", "inf"], "--cut-depth inf: depths must be positive finite numbers"),
        (["--window", "0.001"], "--window 0.001: shorter than one sample period of "),
        (["--window", "100"], "--window 100: longer than every log (the longest lasts 10 s)"),
        (["--prior", "nan"], "argument --prior: must be a relative width of at least 1e-06, got nan"),
        (["--prior", "1e-300"], "argument --prior: must be a relative width of at least 1e-06, got 1e-300"),
        (["--smoothing", "spline", "--cutoff", "1e-9"], "argument --cutoff: must be a frequency of at least 0.01 Hz"),
        (["--reject", "1e-9"], "0 torque equations for 21 parameters: need more samples (a larger --reject)"),
        # too few samples left to fit: found by the fit, reported as a bad input
        (["--rate", "1", "--window", "2"], "need more samples (longer logs, or a higher --rate)"),
    ],
)
def test_bad_options_write_nothing(tmp_path, extra, message):
    out = tmp_path / "out"
    code, stdout, stderr = run_main(["identify", *extra, "--out", out])
    assert code == 2
    assert message in stderr, stderr
    assert stderr.strip().splitlines()[-1].startswith("exdyn identify: error: "), stderr
    assert stdout == ""
    assert not out.exists()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda o: o.Selection(stall_speed=-0.1), "Selection.stall_speed: must be >= 0 m/s"),
        (lambda o: o.Selection(switch_fraction=float("nan")), "Selection.switch_fraction: must be >= 0"),
        (lambda o: o.Selection(exclude_stall="yes"), "Selection.exclude_stall: must be True or False"),
        (lambda o: o.Selection(reject=0.0), "Selection.reject: must be a positive finite number"),
        (lambda o: o.Equations(form="momentum"), "Equations.form: expected one of integral, acceleration"),
        (lambda o: o.Equations(interval_s=0), "Equations.interval_s: must be a positive finite number"),
        (lambda o: o.Prior(width=True), "Prior.width: must be a positive finite number"),
        (lambda o: o.Prior({1: 0.5}), "Prior.width: parameter names must be strings"),
        (lambda o: o.Shooting(force_hold=()), "Shooting.force_hold: expected one of"),
        (lambda o: o.Shooting(substeps=2.0), "Shooting.substeps: must be an integer >= 1"),
        (lambda o: o.Solver(state_steps=True), "Solver.state_steps: must be an integer >= 1"),
        (lambda o: o.Solver(svd_rtol=float("inf")), "Solver.svd_rtol: must be a positive finite number"),
    ],
)
def test_fit_options_name_the_bad_field(make, message):
    from identification import options

    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        make(options)


def test_fit_options_are_frozen_and_exported():
    import dataclasses

    import identification
    from identification import options

    assert set(identification.__all__) == {"Equations", "Prior", "Selection", "Shooting", "Solver"}
    assert identification.Solver is options.Solver
    solver = options.Solver(max_steps=np.int64(30), rtol=1)
    assert type(solver.max_steps) is int and type(solver.rtol) is float  # jit-stable types
    with pytest.raises(dataclasses.FrozenInstanceError):
        solver.max_steps = 3
    widths = {"mass2": 0.5}
    prior = options.Prior(widths)
    widths["mass2"] = 5.0  # the object keeps its own copy, read-only
    assert prior.width["mass2"] == 0.5 and prior.as_dict() == {"width": {"mass2": 0.5}, "weight": 1.0}
    with pytest.raises(TypeError):
        prior.width["mass2"] = 1.0
    assert options.Shooting(force_hold=["linear", "zero-order"]).force_hold == ("linear", "zero-order")


@pytest.mark.parametrize("verb", ["identify", "excite"])
def test_non_empty_out_is_refused_without_overwrite(tmp_path, verb):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text("{}")
    code, stdout, stderr = run_main([verb, "--out", out])
    assert code == 2 and stdout == ""
    assert stderr.strip() == (f"exdyn {verb}: error: --out {out}: holds an earlier run or other files (report.json); "
                              f"give --overwrite to replace them, or another --out")
    assert (out / "report.json").read_text() == "{}"


def test_out_is_a_file(tmp_path):
    taken = tmp_path / "taken"
    taken.write_text("x")
    code, _, stderr = run_main(["identify", "--out", taken])
    assert code == 2 and stderr.strip() == f"exdyn identify: error: --out {taken}: exists and is not a folder"


def test_bad_logs_are_named(tmp_path):
    out = tmp_path / "out"
    code, _, stderr = run_main(["identify", tmp_path / "missing.csv", "--out", out])
    assert code == 2 and "missing.csv: no such file" in stderr
    logs = _copy_example(tmp_path)
    lines = logs[1].read_text().splitlines()
    cells = lines[5].split(",")
    cells[2] = "nan"
    lines[5] = ",".join(cells)
    logs[1].write_text("\n".join(lines) + "\n")
    code, _, stderr = run_main(["identify", *logs, "--out", out])
    assert code == 2
    assert "dig_h30" in stderr and "theta3" in stderr, stderr
    assert not out.exists()


def test_non_alekseeva_prior_soil_is_refused(tmp_path):
    from exdyn_jax.config_io import save_soil
    from exdyn_jax.soil_classes import soil_preset

    path = tmp_path / "fee.toml"
    save_soil(path, soil_preset("dry_sand", "fee"))
    code, _, stderr = run_main(["identify", "--soil", path, "--out", tmp_path / "out"])
    assert code == 2 and "alekseeva" in stderr


def _option_helps(text: str) -> dict[str, str]:
    """Each option's help text of an argparse --help, whitespace collapsed."""
    import re

    blocks = re.split(r"\n  (?=-)", text.split("options:", 1)[1])
    return {b.split()[0].rstrip(","): " ".join(b.split()) for b in blocks if b.strip().startswith("-")}


@pytest.mark.parametrize("verb", ["identify", "excite", "dig"])
def test_help_shows_each_default_once(verb):
    code, stdout, _ = run_main([verb, "--help"])
    assert code == 0
    helps = _option_helps(stdout)
    assert len(helps) > 5
    for option, text in helps.items():
        assert text.count("(default") <= 1, text
        assert "(default: )" not in text, text
    if verb == "identify":
        assert "(default: lm)" in helps["--optimizer"] and "(default: none)" in helps["--sensors"]


def test_help_names_the_methods():
    code, stdout, _ = run_main(["identify", "--help"])
    assert code == 0
    for word in ("ls", "equation", "simulation", "fitted_machine.toml", "report.json", "--soil-per-dig", "--holdout"):
        assert word in stdout


def _crop(log, n):
    """The first ``n`` samples of a log."""
    import dataclasses

    fields = {f.name: getattr(log, f.name) for f in dataclasses.fields(log)}
    out = {}
    for k, v in fields.items():
        out[k] = v[:n] if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == len(log) else v
    return dataclasses.replace(log, **out)


@pytest.mark.slow  # a whole simulation-error fit of 25 s of logs
def test_simulation_fit_of_the_noisy_example_within_its_error_bars():
    """The shipped example (25 s at 200 Hz from a 1 kHz controller, 0.1 mrad
    encoder and 0.5 % pressure noise) by the simulation-error fit with the
    pressure noise modelled: every base parameter and soil product inside
    its 3-sigma interval, the well-determined base parameters (relative
    standard error below 0.5 %) within 2 %, the soil products within 5 %, and
    the residual variance near 1 (measured: largest |z| 2.0, largest error
    2.0 % on the boom's Coulomb friction, standard error 1.1 %; 1.9 % on
    k_p mu N; variance 1.27)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.soil import SoilContact
    from exdyn_jax.soil_classes import soil_preset
    from identification.data import load_logs
    from identification.identify import identify
    from identification.regressor import SOIL_NAMES, parameter_vector

    truth = load_machine(EXAMPLE_DIR / "excitation" / "true_machine.toml")
    true_soil = load_soil(EXAMPLE_DIR / "dig_h30" / "true_soil.toml")
    contact = SoilContact(**{**true_soil.contact, "ground_height": 0.0})
    logs = load_logs(example_logs(), machine=koivo1996(), contact=contact)
    ident = identify(logs, koivo1996(), soil_preset("dry_sand", "alekseeva"), method="simulation", holdout=0, force_noise=0.005)
    assert ident.result.converged
    assert np.all(np.asarray(ident.result.problem.force_slope) == [1.0, 0.0])  # the sidecars' linear-held
    windows = ident.options["simulation_windows"]
    assert windows["switching"] > 0 and windows["stall"] > 0 and windows["used"] < windows["of"]
    assert 0.8 < ident.result.residual_variance < 1.6
    beta_true = ident.ls.base.project(parameter_vector(truth, true_soil.soil))
    z = (ident.base_estimate - beta_true) / ident.base_std_error
    rel = np.abs(ident.base_estimate / beta_true - 1.0)
    assert np.all(np.abs(z) < 3.0), dict(zip(ident.base_names, np.round(z, 2)))
    soil = np.isin(ident.base_names, SOIL_NAMES)
    good = ~soil & (ident.base_std_error / np.abs(beta_true) < 5e-3)
    assert good.sum() >= 12
    assert np.all(rel[good] < 0.02) and np.all(rel[soil] < 0.05), dict(zip(ident.base_names, np.round(rel, 4)))


@pytest.mark.slow
def test_simulation_method_through_the_pipeline():
    """identify(method="simulation") on 2 s of the free-air excitation: the
    base parameters come with finite errors and gravity's moment of the
    whole arm is found from the nominal start (30 steps only: the test is of
    the wiring, the fit's accuracy is tested in test_identification_simulation)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from exdyn_jax.machine import koivo1996
    from identification.data import load_logs
    from identification.identify import identify
    from identification.options import Shooting, Solver
    from identification.regressor import parameter_vector

    log = load_logs([example_logs()[0]], machine=koivo1996())[0]
    assert log.meta.get("free_air") is True
    short = _crop(log, 401)
    from identification import background_compile

    pending = background_compile.pending()
    ident = identify([short], koivo1996(), None, method="simulation", fit=("inertial", "friction"), holdout=0,
                     shooting=Shooting(window_s=0.5), solver=Solver(max_steps=30), start="prior")
    # what identify and the fit compiled ahead (the loop, the statistics) was what the fit ran
    assert background_compile.pending() == pending
    assert ident.method == "simulation" and ident.options["substeps"] == 5  # 200 Hz log, RK4 at 1 ms
    assert ident.options["start"] == "prior" and "start_s" not in ident.timing
    truth = load_machine(EXAMPLE_DIR / "excitation" / "true_machine.toml")
    rel = ident.base_relative_error(parameter_vector(truth))
    i = ident.base_names.index("m2 x2 + 5.16 m3 + 5.16 m4")
    # from 13.5 % off at the nominal machine; 2 s of noisy data leave it a few per cent off
    # (2.3 % measured with the sidecar's linear-held force hold, 2.6 % with linear, 1.1-1.9 % holding each sample)
    assert rel[i] < 3e-2
    assert np.all(np.asarray(ident.result.problem.force_slope) == [1.0, 0.0])  # the sidecar's hold: linear-held
    assert np.all(np.isfinite(ident.base_estimate))
    assert ident.result.residual_rms.shape == (3,) and np.all(ident.result.residual_rms < 1e-3)
    # the default start: the lower-cost of the prior and least squares' nearest physical machine
    # (here least squares', cost 3.5e6 against 2.9e7 at the start values)
    lines: list[str] = []
    # (3 steps: only the choice of start is checked here)
    auto = identify([short], koivo1996(), None, method="simulation", fit=("inertial", "friction"), holdout=0,
                    shooting=Shooting(window_s=0.5), solver=Solver(max_steps=3), progress=lines.append)
    first_stage = next(i for i, line in enumerate(lines) if line.startswith("  window states:"))
    assert [line.split(":")[0] for line in lines[:first_stage] if "start candidate" in line] == ["  start candidate 1 of 2", "  start candidate 2 of 2"]
    costs = auto.options["start_costs"]
    assert auto.options["start"] == "auto" and auto.timing["start_s"] > 0 and np.isfinite([costs["prior"], costs["ls"]]).all()
    assert auto.options["start_chosen"] == min(costs, key=costs.get)
    assert auto.result.start_costs == (costs["prior"], costs["ls"])
    np.testing.assert_array_equal(np.asarray(auto.result.problem.z0), np.asarray(ident.result.problem.z0))  # prior unchanged
    assert auto.options["start_chosen"] == "ls"
    free = list(auto.result.problem.free)
    assert not np.allclose(np.asarray(auto.result.problem.z_start)[free], np.asarray(auto.result.problem.z0)[free])
    from identification.identify import IdentifyError

    with pytest.raises(IdentifyError, match="start: expected one of"):
        identify([short], koivo1996(), None, method="simulation", start="zero")
    with pytest.raises(IdentifyError, match="force_noise: only method 'simulation'"):
        identify([short], koivo1996(), None, method="ls", force_noise=0.005)
    with pytest.raises(IdentifyError, match="force_noise: must be a positive relative noise"):
        identify([short], koivo1996(), None, method="simulation", force_noise=-1.0)
    with pytest.raises(IdentifyError, match="optimizer: expected one of"):
        identify([short], koivo1996(), None, method="equation", optimizer="newton")
    with pytest.raises(IdentifyError, match="steps: the simulation-error fit's step limits are solver's"):
        identify([short], koivo1996(), None, method="simulation", steps=30)
    with pytest.raises(IdentifyError, match="shooting.force_hold: identify takes the force hold from hold="):
        identify([short], koivo1996(), None, method="simulation", shooting=Shooting(force_hold="linear"))
    with pytest.raises(IdentifyError, match="solver: expected an identification.options.Solver"):
        identify([short], koivo1996(), None, method="simulation", solver="block")


@pytest.mark.slow
def test_equation_fit_shows_its_steps(tmp_path):
    """The equation-error fit's optimiser reports its steps and cost: Levenberg-
    Marquardt (the default) before and after its one compiled call, L-BFGS
    while it iterates (at most once a second) and its last report. Both
    reach the same base parameters; report.json names the optimiser."""
    code, _, stderr = run_main(["identify", "--soil", "dry_sand", "--method", "equation", "--no-figures", "--out", tmp_path / "lm"])
    assert code == 0, stderr
    lines = [line for line in stderr.splitlines() if "Levenberg-Marquardt: step" in line]
    assert len(lines) == 2 and lines[0].endswith("(running)") and " step 0 of at most 200, " in lines[0], stderr
    assert lines[-1].endswith("(done)") and int(lines[-1].split("step ")[1].split(" ")[0]) < 200, stderr
    lm = json.loads((tmp_path / "lm" / "report.json").read_text())
    assert lm["options"]["optimizer"] == "lm" and lm["options"]["converged"] is True

    code, _, stderr = run_main(["identify", "--soil", "dry_sand", "--method", "equation", "--optimizer", "lbfgs", "--no-figures",
                                "--out", tmp_path / "eq"])
    assert code == 0, stderr
    lines = [line for line in stderr.splitlines() if "L-BFGS: step" in line]
    assert lines and lines[-1].endswith("(done)") and "of at most 1000, cost " in lines[-1], stderr
    steps = [int(line.split("step ")[1].split(" ")[0]) for line in lines]
    assert steps == sorted(steps)
    lbfgs = json.loads((tmp_path / "eq" / "report.json").read_text())
    assert lbfgs["options"]["optimizer"] == "lbfgs"
    np.testing.assert_allclose([b["estimate"] for b in lm["base_parameters"]], [b["estimate"] for b in lbfgs["base_parameters"]],
                               rtol=1e-6)


@pytest.mark.slow
def test_acceleration_form_equation_fit_on_the_compressed_regressor():
    """identify(method="equation", form="acceleration") fits the stacked
    regressor compressed by QR. The fit of the per-sample residual
    (fit_equation_error on the same samples and weights) and least squares
    reach the same base parameters; Adam still runs on the per-sample one."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from exdyn_jax.machine import koivo1996
    from exdyn_jax.soil_classes import soil_preset
    from identification.data import load_logs
    from identification.equation_error import fit_equation_error
    from identification.identify import identify
    from identification.options import Equations

    machine, soil = koivo1996(), soil_preset("dry_sand", "alekseeva")
    logs = load_logs(example_logs(), machine=machine)
    acceleration = Equations(form="acceleration")
    ls = identify(logs, machine, soil, method="ls", holdout=0, equations=acceleration)
    eq = identify(logs, machine, soil, method="equation", holdout=0, equations=acceleration)
    assert eq.options["optimizer"] == "lm" and eq.options["converged"] is True
    d = eq.data
    assert eq.result.residual.shape == (d.t.shape[0], 3) and np.all(np.isfinite(eq.base_std_error))
    direct = fit_equation_error(machine, d.t, d.q, d.qd, d.qdd, d.ram_force, soil=d.soil, contact=d.contact, cut_length=d.cut_length,
                                weights=eq.weights)
    assert direct.method == "lm" and direct.converged
    np.testing.assert_allclose(eq.ls.base.project(direct.theta()), eq.base_estimate, rtol=1e-6)
    np.testing.assert_allclose(eq.base_estimate, ls.base_estimate, rtol=1e-5)
    np.testing.assert_allclose(eq.result.residual_variance, direct.residual_variance, rtol=1e-6)
    adam = identify(logs, machine, soil, method="equation", holdout=0, equations=acceleration, optimizer="adam", steps=20)
    assert adam.result.method == "adam" and adam.result.iterations == 20


def test_simulation_windows_leave_out_stalls_and_switches():
    """The shipped digs: windows with the edge stalled in the soil (within half
    a smoothing window) or with a ram force jumping by more than the switch
    fraction of its push limit between two of their samples are left out, the
    others kept, and a kept window after a left-out one is not linked to its
    predecessor."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from exdyn_jax.machine import koivo1996
    from identification import simulation_error as S
    from identification.data import load_logs, select_windows, split_windows
    from exdyn_jax.rams import ram_force_limits
    from identification.identify import DEFAULT_STALL_SPEED, DEFAULT_SWITCH_FRACTION, edge_speed, simulation_window_mask
    from identification.options import Selection

    machine = koivo1996()
    logs = load_logs(example_logs(), machine=machine)
    win = split_windows(logs, 0.1)
    keep = simulation_window_mask(machine, logs, win)
    stall_only = simulation_window_mask(machine, logs, win, Selection(switch_fraction=None))
    switch_only = simulation_window_mask(machine, logs, win, Selection(exclude_stall=False))
    assert np.all(simulation_window_mask(machine, logs, win, Selection(exclude_stall=False, switch_fraction=None)))
    np.testing.assert_array_equal(keep, stall_only & switch_only)
    push = np.asarray(ram_force_limits(machine)[1])
    m = win.t.shape[1]
    for w in range(keep.size):
        log = logs[int(win.log_index[w])]
        half = max((log.smoothing.window_samples or 1) // 2, 1)
        a, b = int(win.start[w]) - half, int(win.start[w]) + m + half
        speed = np.asarray(edge_speed(machine, log.q, log.qd))[max(a, 0):b]
        stalled = bool(np.any(np.asarray(log.engaged)[max(a, 0):b] & (speed < DEFAULT_STALL_SPEED)))
        assert stall_only[w] == (not stalled), w
        force = np.asarray(log.ram_force)[int(win.start[w]):int(win.start[w]) + m]
        assert switch_only[w] == (not np.any(np.abs(np.diff(force, axis=0)) > DEFAULT_SWITCH_FRACTION * push)), w
    assert 0 < (~stall_only).sum() < keep.size  # the digs stall somewhere, the free-air excitation never
    assert 0 < (~switch_only).sum() < keep.size  # the rams bang between their limits somewhere in the digs
    assert np.all(stall_only[np.asarray(win.log_index) == 0])
    link, _ = S._links(select_windows(win, keep))
    kept = np.flatnonzero(keep)
    gap = np.diff(kept) > 1
    assert np.all(link[:-1][gap] == 0)


@pytest.mark.parametrize(
    ("extra", "words"),
    [
        (["--margin", "0.5"], ["argument --margin", "a fraction in [0, 0.5)", "0.5"]),
        (["--margin", "0.7"], ["argument --margin", "a fraction in [0, 0.5)"]),
        (["--margin=-0.1"], ["argument --margin", "a fraction in [0, 0.5)"]),
        (["--harmonics", "1"], ["argument --harmonics", "an integer >= 2"]),
        (["--seed=-1"], ["argument --seed", "non-negative integer"]),
        (["--duration", "0.01"], ["--duration 0.01 at --sample-rate 100", "2 samples are too few", "at least 8"]),
        (["--duration", "nan"], ["argument --duration", "must be positive, got nan"]),
        (["--steps", "0"], ["argument --steps", "positive integer"]),
        (["--sample-rate", "1e9"], ["--duration 10 at --sample-rate 1e+09", "1e+10 samples, more than 1e+06"]),
    ],
)
def test_excite_bad_options_are_one_line_errors(tmp_path, extra, words):
    out = tmp_path / "out"
    code, stdout, stderr = run_main(["excite", *extra, "--out", out])
    assert code == 2 and stdout == ""
    msg = stderr.strip()
    assert len(msg.splitlines()) == 1 and msg.startswith("exdyn excite: error: "), msg
    for w in words:
        assert w in msg, (w, msg)
    assert not out.exists()


def test_excite_out_is_a_file(tmp_path):
    taken = tmp_path / "taken"
    taken.write_text("x")
    code, _, stderr = run_main(["excite", "--out", taken])
    assert code == 2 and stderr.strip() == f"exdyn excite: error: --out {taken}: exists and is not a folder"


@pytest.mark.slow
def test_excite_writes_a_recordable_design(tmp_path):
    out = tmp_path / "excite"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    code, stdout, stderr = run_main(["excite", "--duration", "2", "--sample-rate", "50", "--harmonics", "2", "--steps", "20", "--out", out,
                                     "--overwrite"])
    assert code == 0, stderr
    assert f"left as they were in {out} (not written by this run): notes.txt" in stderr
    lines = stderr.splitlines()
    assert "start 1 of 1: 20 Adam steps (compiling the design program first" in lines[1], stderr
    assert "condition number" in lines[2] and "checking the design" in lines[3], stderr
    assert {"excitation.csv", "excitation.json", "excitation.png", "excitation_path.csv"} <= {p.name for p in out.iterdir()}
    info = json.loads((out / "excitation.json").read_text())
    assert info["condition_number"] <= info["condition_number_start"]
    assert "condition number" in stdout
    code, _, stderr = run_main(["excite", "--machine", "nosuch", "--out", tmp_path / "bad"])
    assert code == 2 and "--machine" in stderr and not (tmp_path / "bad").exists()


def _legend_texts(ax):
    legend = ax.get_legend()
    assert legend is not None
    return [t.get_text() for t in legend.get_texts()]


def test_angles_figure_shows_measured_on_top_and_names_the_held_out_log():
    from types import SimpleNamespace

    from exdyn_jax.cli.identify import plot_angles

    t = np.linspace(0.0, 1.0, 21)
    q = np.stack([np.sin(t), np.cos(t), t], axis=1)
    sim = [(SimpleNamespace(t=t, q_measured=q), q + 1e-3, "fit"), (SimpleNamespace(t=t, q_measured=q), q - 1e-3, "held-out")]
    fig = plot_angles(sim, 0.1, "ls")
    ax = fig.axes[0]
    assert _legend_texts(ax) == ["simulated, fitted log", "measured", "simulated, held-out log"]
    measured = [line for line in ax.get_lines() if line.get_color() == "k"]
    simulated = [line for line in ax.get_lines() if line.get_color() in ("C0", "C1")]
    assert len(measured) == 2 and len(simulated) == 2
    assert min(m.get_zorder() for m in measured) > max(s.get_zorder() for s in simulated)


@pytest.mark.parametrize("per_dig", [False, True])
def test_soil_figure_has_units_the_held_out_dig_and_an_honest_title(per_dig):
    from exdyn_jax.cli.identify import plot_soil

    products = {"k_p k_s": 6.8e4, "k_p mu N": 6.8e2, "k_p eps": 4.5e4}
    entries = [{"label": f"dig_h{h}", "kind": "fit", "products": products,
                "least_squares": {n: (v * 1.01, v * 0.01) for n, v in products.items()}} for h in (30, 40)]
    entries.append({"label": "dig_h50", "kind": "held-out", "products": products, "least_squares": {}})
    fig = plot_soil(entries, per_dig=per_dig, method="ls")
    title = fig._suptitle.get_text()
    assert ("per dig" in title) == per_dig and ("shared by the 2 fitted digs" in title) == (not per_dig), title
    axes = fig.axes
    assert [ax.get_ylabel() for ax in axes] == ["k_p k_s (N/m^2)", "k_p mu N (N)", "k_p eps (N/m^3)"]
    for ax in axes:
        assert [t.get_text() for t in ax.get_xticklabels()] == ["dig_h30", "dig_h40", "dig_h50"]
        assert len(ax.patches) == 3  # a bar for the held-out dig too
    (legend,) = fig.legends
    texts = [t.get_text() for t in legend.get_texts()]
    assert "fitted (ls)" in texts and "least squares, 2 standard errors" in texts
    assert any(t.startswith("held out") for t in texts)


def test_a_log_given_twice_is_refused(tmp_path):
    log = example_logs()[0]
    code, _, stderr = run_main(["identify", log, str(log.parent / ".." / log.parent.name / log.name), "--out", tmp_path / "out"])
    assert code == 2 and f"LOG {log.parent / '..' / log.parent.name / log.name}: given twice (also as {log})" in stderr, stderr
    assert not (tmp_path / "out").exists()


def test_free_air_logs_only_say_the_soil_is_not_fitted(tmp_path):
    out = tmp_path / "out"
    code, stdout, stderr = run_main(["identify", example_logs()[0], "--no-figures", "--out", out])
    assert code == 0, stderr
    assert "exdyn identify: note: every log is in free air (sidecar free_air): the soil is not fitted" in stderr, stderr
    assert "1 log fitted" in stdout
    assert json.loads((out / "report.json").read_text())["options"]["fit"] == ["inertial", "friction"]
    assert not (out / "fitted_soil.toml").exists()
    code, _, stderr = run_main(["identify", example_logs()[0], "--fit", "soil", "--out", tmp_path / "soil"])
    assert code == 2 and "--fit soil: every log is in free air" in stderr, stderr


def test_a_fit_that_fails_numerically_is_one_line_and_exit_1(tmp_path, monkeypatch):
    # a non-finite cost inside a fit (the fits raise FloatingPointError) is not a traceback
    import identification.identify as identify_module

    def failing(*args, **kwargs):
        raise FloatingPointError("fit_equation_error_rows: the loss is nan after 1 iterations")

    monkeypatch.setattr(identify_module, "identify", failing)
    out = tmp_path / "out"
    code, stdout, stderr = run_main(["identify", "--method", "equation", "--out", out])
    assert code == 1 and stdout == "" and not out.exists()
    assert stderr.strip().splitlines()[-1] == ("exdyn identify: the fit failed: fit_equation_error_rows: the loss is nan after 1 "
                                               "iterations (nothing written; try --method ls, or a wider --prior)")
