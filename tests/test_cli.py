"""The ``exdyn`` command line: a short dig end to end, reruns, a stall, divergence, every input error.

All runs use a 1 s horizon at 1 kHz in float64 with the same array shapes and
static settings, so the simulation compiles once for the whole module.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from exdyn_jax import cli, dig_run
from exdyn_jax.cli import common
from exdyn_jax.cli import dig as dig_verb
from exdyn_jax.config_io import load_gains, load_soil, save_gains
from exdyn_jax.machine import koivo1996, load_machine, save_machine
from exdyn_jax.records import read_record
from exdyn_jax.reference import default_dig_plan, dig_path, evaluate_path
from exdyn_jax.names import GAIN_CHOICES, PAPER_MSE
from exdyn_jax.soil import silty_clay_1996

SHORT = ["--duration", "1.0"]
FILES = {"fig5.png", "joints.png", "rams.png", "soil.png", "dig.csv", "dig.json", "summary.json", "gains.toml"}
RECORD_FILES = {"record.csv", "record.json", "true_machine.toml", "true_soil.toml"}


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def finite_numbers(tree, where="summary"):
    """Every number in a JSON tree is finite (None allowed only for the failures' keys and unset options)."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            if v is None and k in ("divergence_time_s", "stall_time_s", "stall_joint", "stall_limit", "kf", "plan",
                                    "waypoints", "time_scale", "inner_loop", "inner_bandwidth_rad_s", "pump"):
                continue
            finite_numbers(v, f"{where}.{k}")
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            finite_numbers(v, f"{where}[{i}]")
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        assert math.isfinite(tree), where
    else:
        assert isinstance(tree, (str, bool)), f"{where}: {tree!r}"


@pytest.fixture(scope="module")
def dig(tmp_path_factory):
    """One short dig with a sensor log, shared by the tests below."""
    out = tmp_path_factory.mktemp("cli") / "run"
    code, stdout, stderr = run_main(["dig", *SHORT, "--out", out, "--record"])
    return out, code, stdout, stderr


def test_gain_choices_match_scenario():
    assert dig_verb.GAIN_CHOICES == GAIN_CHOICES and dig_verb.PAPER_MSE == PAPER_MSE


@pytest.mark.slow
def test_dig_writes_every_file_and_a_finite_summary(dig):
    out, code, stdout, stderr = dig
    assert code == 0, stderr
    assert {p.name for p in out.iterdir()} == FILES | RECORD_FILES
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")], "temporary folder left behind"
    summary = json.loads((out / "summary.json").read_text())
    finite_numbers(summary)
    assert summary["diverged"] is False and summary["divergence_time_s"] is None
    assert summary["stalled"] is False and summary["stall_time_s"] is None and summary["stall_joint"] is None
    assert summary["options"]["duration_s"] == pytest.approx(1.0)
    assert summary["options"]["gains"] == "paper-acceleration" and summary["options"]["mass_offset"] == 0.1
    assert summary["tracking"]["paper_mse"] == PAPER_MSE
    assert summary["timing"]["first_call_s"] > 0 and summary["timing"]["run_s"] > 0
    assert set(summary["files"]) == FILES | RECORD_FILES
    assert 0 < summary["tracking"]["mse_rad2"] < 1e-3
    # which reading of the printed gains ran, and where the other is
    reading = summary["gains_reading"]
    assert reading["gains"] == "paper-acceleration" and "computed-torque" in reading["reading"]
    assert "--gains paper-torque" in reading["other"] and "docs/paper-experiment.md" in reading["other"]
    assert f"gains: {reading['reading']};" in stdout and reading["other"] in stdout
    # the 1 s run ends before the default plan's edge reaches the ground line: said, not silent
    assert len(summary["warnings"]) == 1 and "enters the soil at t = " in summary["warnings"][0]
    assert f"exdyn dig: warning: {summary['warnings'][0]}" in stderr
    # what it does while it compiles, on stderr, before the table
    progress = [line for line in stderr.splitlines() if "warning" not in line]
    assert progress[0].startswith("exdyn dig: compiling the simulation program for 1001 control steps"), stderr
    assert "cached afterwards" in progress[0] and "writing figures and logs" in progress[1], stderr
    for name in ("fig5.png", "joints.png", "rams.png", "soil.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the printed table
    for words in ("tracking MSE (rad^2)", "paper 8.0950e-04", "tracking RMS (rad)", "largest x edge error",
                  "largest z edge error", "boom ram peak |F| (kN)", "% of limit", "at its limit (s)",
                  "bucket fill", "dig time", "wall time compile+run (s)", "wall time run (s)"):
        assert words in stdout, words


@pytest.mark.slow
def test_run_log_and_sensor_log(dig):
    out = dig[0]
    log = read_record(out / "dig.csv")
    assert len(log) == 1001 and log.sample_rate == 1000.0 and log.machine == "koivo1996"
    assert log.ground_height == -1.5
    assert log.qd is not None and log.ram_length is not None and log.f_tip is not None
    assert {"theta2_ref", "x_edge", "z_edge_ref", "F_boom_cmd", "fill"} <= set(log.extra)
    rec = read_record(out / "record.csv")
    assert len(rec) == 201 and rec.sample_rate == 200.0 and rec.has_pressures and rec.ram_force is None
    # below the controller's rate: its held outputs between the samples, and its rate
    assert rec.meta["force_hold"] == "linear-held" and rec.meta["controller_rate_hz"] == 1000.0
    assert log.meta["force_hold"] == "zero-order" and "controller_rate_hz" not in log.meta
    np.testing.assert_allclose(rec.t, log.t[::5])
    assert np.abs(rec.q - log.q[::5]).max() < 1e-3  # 1e-4 rad encoder noise
    m = rec.load_machine()  # true_machine.toml beside the record
    F = rec.forces()
    tol = 5 * 0.005 * (rec.pressure_head * np.asarray(m.rams.head_area) + rec.pressure_rod * np.asarray(m.rams.rod_area))
    assert np.all(np.abs(F - log.ram_force[::5]) <= tol + 1.0)
    soil = load_soil(out / "true_soil.toml")
    assert float(soil.soil.eps) == float(silty_clay_1996().eps)
    assert float(soil.make_contact().ground_height) == -1.5
    assert load_machine(out / "true_machine.toml").name == "koivo1996"
    g = load_gains(out / "gains.toml")
    assert g.gains.space == "acceleration" and g.mass_offset == 0.1


def waypoint_csv(path: Path, rows):
    path.write_text("t,x,z,phi\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows))
    return path


@pytest.mark.slow
def test_soil_class_presets_and_model_forms(tmp_path):
    from exdyn_jax.config_io import load_soil
    from exdyn_jax.soil import ZeleninSoil
    from exdyn_jax.soil_classes import soil_preset

    out = tmp_path / "zelenin"
    code, stdout, stderr = run_main(["dig", "--duration", "2.0", "--soil", "stiff_clay:zelenin", "--out", out, "--record"])
    assert code == 0, stderr
    assert "soil stiff_clay:zelenin" in stdout
    saved = load_soil(out / "true_soil.toml").soil
    assert isinstance(saved, ZeleninSoil)
    want = soil_preset("stiff_clay", "zelenin")
    for f in ("blow_count", "cutting_angle", "b", "h", "V_b"):
        assert float(getattr(saved, f)) == float(getattr(want, f)), f
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rams"]["boom"]["peak_force_N"] > 0
    code, _, stderr = run_main(["dig", "--soil", "dry_sand:clay", "--out", tmp_path / "bad"])
    assert code == 2 and "--soil dry_sand:clay" in stderr and not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_rerun_into_existing_folder_with_gains_file_and_waypoints(dig, tmp_path):
    out = dig[0]
    before = (out / "summary.json").stat().st_mtime_ns
    gains = tmp_path / "my_gains.toml"
    cfg = load_gains(out / "gains.toml")
    save_gains(gains, dataclasses.replace(cfg.gains, kd=np.full(3, 700.0)), mass_offset=0.05)
    plan_path = dig_path(default_dig_plan())
    # on into the soil (a path that never reaches it is refused), cut by --duration before it
    pts = [[t, *np.asarray(evaluate_path(plan_path, t)).tolist()] for t in np.linspace(0.0, 1.5, 16)]
    csv = waypoint_csv(tmp_path / "wp.csv", pts)
    code, stdout, stderr = run_main(["dig", *SHORT, "--out", out, "--gains", gains, "--waypoints", csv, "--kf", "0.5",
                                     "--no-progress", "--overwrite"])
    assert code == 0, stderr
    assert "compiling" not in stderr and "writing figures" not in stderr, stderr
    # said: what was replaced, and the earlier run's files this one does not write
    assert f"exdyn dig: replaced {len(FILES)} files of an earlier run in {out}" in stderr, stderr
    assert f"left as they were in {out} (not written by this run): {' '.join(sorted(RECORD_FILES))}" in stderr, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "summary.json").stat().st_mtime_ns != before
    assert summary["options"]["waypoints"] == str(csv) and summary["options"]["mass_offset"] == 0.05
    assert summary["controller"]["kd"] == [700.0] * 3 and summary["controller"]["kf"] == [0.5] * 3
    finite_numbers(summary)
    # files of the first run that this one does not write are left as they were
    assert {p.name for p in out.iterdir()} == FILES | RECORD_FILES
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_a_soil_above_the_whole_path_is_said(tmp_path):
    soil = tmp_path / "high.toml"
    soil.write_text('[soil]\npreset = "silty_clay_1996"\n\n[contact]\nground_height = 5.0\n')
    code, _, stderr = run_main(["dig", *SHORT, "--soil", soil, "--out", tmp_path / "out", "--no-progress"])
    assert code == 0, stderr
    assert "exdyn dig: warning: the edge path starts below the ground line z0 = 5 m (edge at z = -0.600 m): the bucket " \
           "starts in the soil and never leaves it" in stderr, stderr
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert len(summary["warnings"]) == 2 and "differs from the plan's" in summary["warnings"][0]
    assert "never leaves it" in summary["warnings"][1]


def test_a_soil_ground_line_other_than_the_plans_is_said(tmp_path):
    soil = tmp_path / "lower.toml"
    soil.write_text('[soil]\npreset = "silty_clay_1996"\n\n[contact]\nground_height = -1.7\n')
    code, _, stderr = run_main(["dig", *SHORT, "--soil", soil, "--out", tmp_path / "out", "--no-progress"])
    assert code == 0, stderr
    assert f"exdyn dig: warning: --soil {soil}: its ground line z0 = -1.7 m differs from the plan's (-1.5 m)" in stderr, stderr


def test_rerun_without_overwrite_is_refused(dig):
    out = dig[0]
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    code, stdout, stderr = run_main(["dig", *SHORT, "--out", out])
    assert code == 2 and stdout == ""
    msg = stderr.strip()
    assert len(msg.splitlines()) == 1 and msg.startswith(f"exdyn dig: error: --out {out}: holds an earlier run"), msg
    assert "give --overwrite to replace them, or another --out" in msg and "and 8 more" in msg, msg
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    # an empty folder is not an earlier run
    empty = out.parent / "empty"
    empty.mkdir()
    assert common.check_out(empty, overwrite=False) is None


@pytest.mark.slow
def test_stall_exits_0_and_says_when_which_joint_and_which_limit(tmp_path):
    """Stiff clay holds the full bucket so hard that the rams cannot lift it out: the arm
    stalls where its ram reaches its force limit (1.153 s), and the run goes on to its end."""
    out = tmp_path / "stiff"
    code, stdout, stderr = run_main(["dig", "--soil", "stiff_clay", "--duration", "1.5", "--out", out, "--no-progress"])
    assert code == 0, stderr
    summary = json.loads((out / "summary.json").read_text())
    finite_numbers(summary)
    assert summary["stalled"] is True and summary["diverged"] is False and summary["divergence_time_s"] is None
    assert summary["stall_time_s"] == pytest.approx(1.153, abs=0.01)
    assert summary["stall_joint"] == "arm" and summary["stall_limit"] == "force limit"
    row = next(line for line in stdout.splitlines() if "STALLED at t (s)" in line)
    assert f"{summary['stall_time_s']:.3f}" in row and "arm joint, its ram at its force limit; the run went on" in row
    assert f"exdyn dig: the arm joint stalled at t = {summary['stall_time_s']:.4f} s (its ram at its force limit)" in stderr
    assert "DIVERGED" not in stdout and "diverged" not in stderr
    assert {p.name for p in out.iterdir()} == FILES
    assert json.loads((out / "dig.json").read_text())["stalled"] is True
    assert summary["rams"]["arm"]["saturation_time_s"] > 0.3  # the ram sat at its limit from the stall to the end


@pytest.mark.slow
def test_divergence_exits_1_and_still_writes(tmp_path):
    """The printed computed-torque gains at a 20 Hz control rate slam the rams into their
    cushions, which RK4 steps of 50 ms cannot integrate: the state turns non-finite."""
    out = tmp_path / "div"
    code, stdout, stderr = run_main(["dig", *SHORT, "--rate", "20", "--out", out])
    assert code == 1
    assert "diverged at t = " in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["diverged"] is True and 0 < summary["divergence_time_s"] <= 1.0
    assert {p.name for p in out.iterdir()} == FILES
    assert json.loads((out / "dig.json").read_text())["diverged"] is True
    assert "DIVERGED" in stdout


# ----------------------------------------------------------------------------- input errors


def _bad_gains(d: Path):
    p = d / "bad_gains.toml"
    p.write_text('[gains]\nspace = "torque"\nkp = [1, -2, 3]\nkd = [1, 1, 1]\n')
    return ["--gains", p], [str(p), "gains.kp[1]", "non-negative"]


def _bad_soil(d: Path):
    p = d / "soil.toml"
    p.write_text('[soil]\nmodel = "alekseeva"\n')
    return ["--soil", p], [str(p), "soil.k_p", "missing key"]


def _bad_plan(d: Path):
    p = d / "plan.toml"
    p.write_text("[plan]\nground_height = 'low'\n")
    return ["--plan", p], ["--plan", str(p), "plan."]


def _bad_waypoint_row(d: Path):
    p = d / "wp.csv"
    p.write_text("t,x,z,phi\n0.0,6.7,-0.6,-1.65\n0.5,abc,-0.6,-1.65\n1.0,6.3,-1.25,-1.9\n")
    return ["--waypoints", p], ["--waypoints", str(p), "row 3", "column 'x'", "not a number"]


def _unreachable_waypoint(d: Path):
    # starts out of reach, so the earliest bad sample is an unreachable one
    p = waypoint_csv(d / "far.csv", [[0.0, 20.0, -0.6, -1.65], [0.5, 6.7, -0.6, -1.65], [1.0, 6.7, -0.6, -1.65]])
    return ["--waypoints", p], ["--waypoints", str(p), "t = ", "s (x = ", "m, z = ", "out of reach"]


def _soil_out_of_reach(d: Path):
    # what identify wrote for free-air logs before it kept the digs' ground line
    p = d / "fitted_soil.toml"
    p.write_text('[soil]\npreset = "silty_clay_1996"\n\n[contact]\nground_height = -1000000.0\n')
    return ["--soil", p], ["--soil", str(p), "ground line z0 = -1e+06 m", "[contact] ground_height", "z = -2.000 m",
                           "never touch the soil", "--soil none"]


def _out_is_a_file(d: Path):
    p = d / "taken"
    p.write_text("x")
    return ["--out", p], ["--out", "not a folder"]


ERRORS = {
    "missing machine file": lambda d: (["--machine", d / "nope.toml"], ["--machine", "nope.toml", "no such file"]),
    "bad machine file": lambda d: ((d / "m.toml").write_text("gravity = 9.81\n") and ["--machine", d / "m.toml"], ["--machine", "m.toml", "missing key"]),
    "bad gains name": lambda d: (["--gains", "fast"], ["--gains 'fast'", "paper-acceleration"]),
    "missing gains file": lambda d: (["--gains", d / "g.toml"], ["--gains", "no such file"]),
    "negative gains": _bad_gains,
    "missing soil file": lambda d: (["--soil", d / "s.toml"], ["--soil", "no such file"]),
    "bad soil": _bad_soil,
    "bad plan": _bad_plan,
    "negative duration": lambda d: (["--duration", "-1"], ["--duration", "must be positive", "-1"]),
    "zero rate": lambda d: (["--rate", "0"], ["--rate", "must be positive"]),
    "non-numeric dt": lambda d: (["--dt", "fast"], ["--dt", "not a number"]),
    "dt not dividing": lambda d: (["--dt", "0.0003"], ["--dt", "must divide the control period"]),
    "zero substeps": lambda d: (["--substeps", "0"], ["--substeps", "positive integer"]),
    "dt and substeps": lambda d: (["--dt", "0.001", "--substeps", "2"], ["not allowed with argument"]),
    "plan and waypoints": lambda d: (["--plan", "a.toml", "--waypoints", "b.csv"], ["not allowed with argument"]),
    "bad mass offset": lambda d: (["--mass-offset", "-1.5"], ["--mass-offset", "greater than -1"]),
    "negative kf": lambda d: (["--kf", "-1"], ["--kf", "non-negative"]),
    "record rate not dividing": lambda d: (["--record", "--record-rate", "300"], ["--record-rate", "must divide"]),
    "negative encoder noise": lambda d: (["--encoder-noise=-1e-4"], ["--encoder-noise", "non-negative"]),
    "bad waypoint row": _bad_waypoint_row,
    "unreachable waypoint": _unreachable_waypoint,
    "out is a file": _out_is_a_file,
    "duration under a period": lambda d: (["--duration", "1e-6"], ["--duration 1e-06", "shorter than one control period",
                                                                   "at least two samples"]),
    "rate too low for the path": lambda d: (["--duration", "5", "--rate", "0.01"], ["--duration 5", "one control period (100 s"]),
    "rate far too high": lambda d: (["--rate", "1e9"], ["--duration 1 at --rate 1e+09: 1e+09 control periods", "more than 1e+07"]),
    "substeps far too many": lambda d: (["--substeps", "10000000"], ["--substeps 1e+07", "1e+10 RK4 steps over 1 s",
                                                                      "more than 1e+09"]),
    "record rate too low": lambda d: (["--record", "--record-rate", "0.5"], ["--duration 1", "sample period of the sensor log (2 s"]),
    "soil out of reach": _soil_out_of_reach,
    "waypoints above the ground": lambda d: (
        ["--waypoints", waypoint_csv(d / "air.csv", [[0.0, 6.7, -0.6, -1.65], [0.5, 6.5, -0.8, -1.65], [1.0, 6.3, -1.0, -1.9]])],
        ["--waypoints", "air.csv", "ground line z0 = -1.5 m", "z = -1.000 m", "never touch the soil"]),
    "unknown option": lambda d: (["--speed", "2"], ["unrecognized arguments: --speed"]),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_input_errors_exit_2_and_write_nothing(tmp_path, case):
    inputs = tmp_path / "in"
    inputs.mkdir()
    extra, words = ERRORS[case](inputs)
    before = sorted(p.name for p in inputs.iterdir())
    out = tmp_path / "out"
    argv = ["dig", *SHORT, *extra]
    if "--out" not in [str(a) for a in extra]:
        argv += ["--out", out]
    code, stdout, stderr = run_main(argv)
    assert code == 2, (stdout, stderr)
    msg = stderr.strip()
    assert len(msg.splitlines()) == 1, msg
    assert msg.startswith("exdyn dig: error: " if case != "unknown option" else "exdyn: error: "), msg
    for w in words:
        assert w in msg, (w, msg)
    assert stdout == ""
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]
    assert sorted(p.name for p in inputs.iterdir()) == before


def test_gains_reading_names_the_other_reading_and_its_doc():
    root = Path(__file__).resolve().parents[1]
    readings = {name: dig_run.gains_reading(name, "torque") for name in GAIN_CHOICES}
    for name, r in readings.items():
        assert (root / dig_run.PAPER_EXPERIMENT_DOC).is_file()
        assert dig_run.PAPER_EXPERIMENT_DOC in r["other"]
        # the option that gives the other reading of the printed gains
        other = "paper-acceleration" if name == "paper-torque" else "paper-torque"
        assert f"--gains {other}" in r["other"], (name, r)
    assert "reproduces the paper" in readings["paper-torque"]["reading"].replace("paper's figure", "paper")
    assert "not the paper's" in dig_run.gains_reading("mine.toml", "acceleration")["reading"]


def test_no_verb_exits_2():
    code, _, stderr = run_main([])
    assert code == 2 and "choose a verb" in stderr


def test_dig_help_shows_defaults():
    code, stdout, _ = run_main(["dig", "--help"])
    assert code == 0
    for words in ("--machine", "(default: koivo1996)", "(default: runs/dig)", "--record-rate", "(default: 200.0)",
                  "--encoder-noise", "--pressure-noise", "--float32", "--waypoints", "second-order-torque"):
        assert words in stdout, words


def test_console_script_help():
    exe = Path(sys.executable).with_name("exdyn")
    cmd = [str(exe), "--help"] if exe.exists() else [sys.executable, "-m", "exdyn_jax.cli", "--help"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr
    assert "dig" in proc.stdout and "usage: exdyn" in proc.stdout


def test_figures_return_figures_and_leave_no_pyplot_state(tmp_path):
    from matplotlib.figure import Figure

    from exdyn_jax import plotting
    from exdyn_jax.reference import Reference
    from exdyn_jax.simulation import SimResult

    n = 50
    t = np.linspace(0.0, 0.49, n)
    q = np.array([0.45, -1.07, -1.03]) + 0.01 * np.sin(t)[:, None]
    tip = np.stack([6.5 - t, -1.5 - 0.2 * np.sin(3 * t)], axis=1)
    F = np.full((n, 3), 1e5)
    res = SimResult(t, q, 0 * q, q + 1e-3, 0 * q, tip, tip + 1e-3, 0 * q + 2.5, F, F * 1.1, 0 * tip, t / t[-1],
                    np.zeros((n, 3), bool), summary=None)
    ref = Reference(t, np.concatenate([tip + 1e-3, 0 * t[:, None]], axis=1), 0 * q, q, 0 * q, 0 * q)
    figs = [
        plotting.plot_fig5(ref, res, -1.5, tmp_path / "a.png", machine=koivo1996()),
        plotting.plot_joint_tracking(res, tmp_path / "b.png"),
        plotting.plot_ram_forces(koivo1996(), res, tmp_path / "c.png"),
        plotting.plot_soil_force(res),
    ]
    assert all(isinstance(f, Figure) for f in figs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png", "c.png"]  # no temporary files left
    assert plotting.figure_png(figs[3])[:4] == b"\x89PNG"
    if "matplotlib.pyplot" in sys.modules:  # never imported by exdyn_jax; if a test did, no figure is registered
        assert sys.modules["matplotlib.pyplot"].get_fignums() == []
    with pytest.raises(ValueError, match="no recorded signals"):
        plotting.plot_soil_force(res._replace(t=None))


@pytest.mark.parametrize("command_over", [1.2, 50.0])
def test_ram_figure_keeps_the_command_on_the_axis_and_names_the_limit_band(command_over):
    from exdyn_jax import plotting
    from exdyn_jax.simulation import SimResult

    n = 40
    t = np.linspace(0.0, 0.39, n)
    q = np.zeros((n, 3)) + np.array([0.45, -1.07, -1.03])
    m = koivo1996()
    push = np.asarray(m.rams.force_push)
    F = np.tile(0.5 * push, (n, 1))
    cmd = F.copy()
    sat = np.zeros((n, 3), bool)
    cmd[10:15, 0] = command_over * push[0]  # the command runs past the boom's push limit while it is held at it
    F[10:15, 0] = push[0]
    sat[10:15, 0] = True
    res = SimResult(t, q, 0 * q, q, 0 * q, q[:, :2], q[:, :2], 0 * q + 2.5, F, cmd, 0 * q[:, :2], t, sat, summary=None)
    fig = plotting.plot_ram_forces(m, res)
    for j, ax in enumerate(fig.axes):
        lo, hi = ax.get_ylim()
        assert lo <= F[:, j].min() / 1e3 and hi >= F[:, j].max() / 1e3
        assert lo <= -float(m.rams.force_pull[j]) / 1e3 and hi >= float(push[j]) / 1e3
        texts = [tx.get_text() for tx in ax.get_legend().get_texts()]
        assert ("at a limit" in texts) == (j == 0), texts
        commanded = next(line for line in ax.get_lines() if line.get_label().startswith("commanded"))
        drawn = np.asarray(commanded.get_ydata())
        assert lo <= drawn.min() and drawn.max() <= hi  # on the axis
        clipped = j == 0 and command_over > 2
        if clipped:
            # far beyond: clipped at the axis, said in the legend, its peak written on the axis
            assert "commanded (clipped at the axis)" in texts
            assert any(f"commanded {command_over * push[0] / 1e3:.4g} kN" in a.get_text() for a in ax.texts)
            assert hi < 2 * push[0] / 1e3  # the applied force is not flattened by the command's scale
        else:
            np.testing.assert_allclose(drawn, cmd[:, j] / 1e3)  # the whole command, unclipped
            assert "commanded" in texts and not ax.texts


def test_record_digs_writes_the_files_of_dig_record(tmp_path):
    """``identification.examples.record_digs`` runs its digs through the library
    (exdyn_jax.dig_run), not the command: its sensor log, sidecar and truth files
    are byte for byte those of ``exdyn dig --record`` with the same machine,
    soil and settings, run in the same process."""
    from exdyn_jax.config_io import save_soil
    from identification.examples import example_soil, perturbed_machine, record_digs

    machine, soil = perturbed_machine(koivo1996(), seed=2), example_soil(depth=0.4)
    save_machine(machine, tmp_path / "machine.toml")
    save_soil(tmp_path / "soil.toml", soil)
    code, _, err = run_main(["dig", *SHORT, "--machine", tmp_path / "machine.toml", "--soil", tmp_path / "soil.toml",
                             "--record", "--seed", "5", "--no-progress", "--out", tmp_path / "cli"])
    assert code == 0, err
    (record_csv,) = record_digs(tmp_path / "lib", machine, [soil], duration=1.0, seed=5)
    names = ["record.csv", "record.json", "true_machine.toml", "true_soil.toml"]
    assert sorted(p.name for p in record_csv.parent.iterdir()) == names
    for name in names:
        assert (record_csv.parent / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name
