"""Identification of the hydraulic drive (``identification.drive``, ``exdyn identify --fit hydraulic``).

Recovery through the whole pipeline: a machine whose drive differs from the
``koivo1996`` one in every fitted constant digs on the hydraulic drive
(``exdyn dig --actuator hydraulic --record``, the default sensor noise:
1e-4 rad on the angles, 0.5 % on each pressure), and ``exdyn identify --fit
hydraulic`` starts from the ``koivo1996`` drive.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import exdyn_jax as ex
from exdyn_jax import cli
from exdyn_jax.machine import load_machine, save_machine
from identification.drive import DRIVE_PARAMETERS, drive_parameter_values

# the true drive: every fitted constant away from the prior's (koivo1996: 1e9 Pa,
# 1.5/1.25/0.85e-3 m^3/s, no leakage, 10 ms)
TRUE_DRIVE = dict(bulk_modulus=np.float64(1.3e9), valve_rated_flow=np.array([1.35e-3, 1.1e-3, 0.8e-3]),
                  leakage=np.array([2e-12, 1e-12, 1e-12]), spool_time_constant=np.array([0.012, 0.008, 0.015]))
# what the recovery must reach besides |error| < 4 standard errors (measured on this
# 2 s dig: 0.12 % on beta, at most 0.25 % on a rated flow, 9.5 % on a leakage and
# 1.2 % on a spool time constant, every error within 1.9 standard errors)
RELATIVE_BOUND = {"bulk_modulus": 0.01, "valve_rated_flow": 0.01, "leakage": 0.3, "spool_time_constant": 0.05}


def run_main(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _machines(folder: Path) -> tuple[Path, Path]:
    """The true machine (drive changed) and the prior (koivo1996's drive), both
    with the flow-sharing pump that ``exdyn dig --actuator hydraulic`` runs."""
    m = ex.koivo1996()
    prior = dataclasses.replace(m, hydraulics=dataclasses.replace(m.hydraulics, flow_sharing=True))
    truth = dataclasses.replace(prior, hydraulics=dataclasses.replace(prior.hydraulics, **TRUE_DRIVE))
    save_machine(truth, folder / "truth.toml")
    save_machine(prior, folder / "prior.toml")
    return folder / "truth.toml", folder / "prior.toml"


@pytest.fixture(scope="module")
def drive_dig(tmp_path_factory):
    folder = tmp_path_factory.mktemp("drive")
    truth, prior = _machines(folder)
    code, _, stderr = run_main(["dig", "--actuator", "hydraulic", "--machine", truth, "--record", "--record-rate", "1000",
                                "--duration", "2", "--seed", "3", "--out", folder / "dig", "--no-progress"])
    assert code == 0, stderr
    return folder, folder / "dig" / "record.csv", prior


@pytest.fixture(scope="module")
def drive_fit(drive_dig):
    folder, record, prior = drive_dig
    out = folder / "id"
    code, stdout, stderr = run_main(["identify", record, "--machine", prior, "--fit", "hydraulic", "--no-figures",
                                     "--no-progress", "--out", out])
    assert code == 0, stderr
    return out, json.loads((out / "report.json").read_text()), stdout


def test_the_record_logs_what_a_machine_logs(drive_dig):
    _, record, _ = drive_dig
    header = record.read_text().splitlines()[0].split(",")
    for name in ("p_head_boom", "p_rod_bucket", "u_cmd_boom", "u_cmd_arm", "u_cmd_bucket"):
        assert name in header
    sidecar = json.loads(record.with_suffix(".json").read_text())
    assert "u_cmd_boom, u_cmd_arm, u_cmd_bucket" in sidecar["extra_columns"]


def test_drive_recovered_within_its_standard_errors(drive_fit):
    out, report, stdout = drive_fit
    params = {p["name"]: p for p in report["hydraulic"]["parameters"]}
    assert list(params) == list(DRIVE_PARAMETERS)
    assert report["hydraulic"]["truth"] is not None  # the record's sidecar machine
    for name, p in params.items():
        assert p["fitted"] and p["std_error"] is not None and p["std_error"] > 0, name
        assert abs(p["error"]) < 4 * p["std_error"], (name, p["error"] / p["std_error"])
        group = name.split("[")[0]
        if group in RELATIVE_BOUND:
            assert abs(p["error"]) < RELATIVE_BOUND[group] * abs(p["true"]), (name, p["error"] / p["true"])
            # and the prior was far: the fit moved it
            assert abs(p["prior"] - p["true"]) > 2 * abs(p["error"]), name
    assert abs(params["command_delay"]["estimate"]) < 1e-3  # no delay in the simulated log
    # the check on the pressures themselves: the fitted drive simulates them far better than the prior
    sim = report["hydraulic"]["simulated_pressures"]["rms_pa"]
    for ram in ("boom", "arm", "bucket"):
        for chamber in ("head", "rod"):
            assert sim["fitted"][ram][chamber] < 0.25 * sim["prior"][ram][chamber], (ram, chamber)
    # the machine file carries the fitted drive
    h = load_machine(out / "fitted_machine.toml").hydraulics
    assert float(h.bulk_modulus) == pytest.approx(params["bulk_modulus"]["estimate"], rel=1e-12)
    assert np.allclose(np.asarray(h.spool_time_constant),
                       [params[f"spool_time_constant[{n}]"]["estimate"] for n in ("boom", "arm", "bucket")], rtol=1e-12)
    assert bool(h.flow_sharing)  # the prior's configuration kept
    assert "valve_rated_flow[bucket]" in stdout


def test_drive_beside_the_links(drive_dig, tmp_path):
    _, record, prior = drive_dig
    out = tmp_path / "both"
    code, stdout, stderr = run_main(["identify", record, "--machine", prior, "--fit", "inertial,friction,hydraulic",
                                     "--drive-delay", "zero", "--no-figures", "--no-progress", "--out", out])
    assert code == 0, stderr
    report = json.loads((out / "report.json").read_text())
    assert report["options"]["fit"] == ["inertial", "friction", "hydraulic"]
    assert report["options"]["drive_delay"] == "zero"
    delay = report["hydraulic"]["parameters"][-1]
    assert delay["name"] == "command_delay" and not delay["fitted"] and delay["estimate"] == 0.0
    assert "held" in stdout
    assert report["base_parameters"] and report["hydraulic"]["parameters"]
    fitted = load_machine(out / "fitted_machine.toml")
    beta = next(p for p in report["hydraulic"]["parameters"] if p["name"] == "bulk_modulus")["estimate"]
    assert float(fitted.hydraulics.bulk_modulus) == pytest.approx(beta, rel=1e-12)
    # the links' fit is in the same file: its masses are not the prior's any more
    assert not np.allclose(np.asarray(fitted.links.mass), np.asarray(ex.koivo1996().links.mass))


def _rewrite(record: Path, dest: Path, drop: tuple[str, ...]) -> Path:
    """A copy of ``record`` (CSV and sidecar) without the columns ``drop``."""
    dest.mkdir(parents=True, exist_ok=True)
    rows = list(csv.reader(record.open()))
    keep = [i for i, n in enumerate(rows[0]) if n not in drop]
    with (dest / "record.csv").open("w", newline="") as f:
        csv.writer(f).writerows([[r[i] for i in keep] for r in rows])
    sidecar = json.loads(record.with_suffix(".json").read_text())
    sidecar["machine"] = str(record.parent / sidecar["machine"])
    (dest / "record.json").write_text(json.dumps(sidecar))
    return dest / "record.csv"


def test_a_log_without_commands_or_pressures_is_named(drive_dig, tmp_path):
    _, record, prior = drive_dig
    no_cmd = _rewrite(record, tmp_path / "no_cmd", ("u_cmd_arm",))
    code, stdout, stderr = run_main(["identify", no_cmd, "--machine", prior, "--fit", "hydraulic", "--out", tmp_path / "o1"])
    assert code == 2 and str(no_cmd) in stderr and "'u_cmd_arm'" in stderr
    assert not (tmp_path / "o1").exists()
    # forces instead of pressures: the links could use it, the drive cannot
    rows = list(csv.reader(record.open()))
    machine = load_machine(prior)
    from exdyn_jax.records import pressures_to_forces

    col = {n: i for i, n in enumerate(rows[0])}
    ph = np.array([[float(r[col[f"p_head_{n}"]]) for n in ("boom", "arm", "bucket")] for r in rows[1:]])
    pr = np.array([[float(r[col[f"p_rod_{n}"]]) for n in ("boom", "arm", "bucket")] for r in rows[1:]])
    forces = pressures_to_forces(machine, ph, pr)
    dest = tmp_path / "forces"
    path = _rewrite(record, dest, tuple(f"p_{s}_{n}" for s in ("head", "rod") for n in ("boom", "arm", "bucket")))
    rows2 = list(csv.reader(path.open()))
    rows2[0] += ["F_boom", "F_arm", "F_bucket"]
    for r, f in zip(rows2[1:], forces):
        r += [repr(float(x)) for x in f]
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows2)
    code, _, stderr = run_main(["identify", path, "--machine", prior, "--fit", "inertial,hydraulic", "--out", tmp_path / "o2"])
    assert code == 2 and str(path) in stderr and "'p_head_boom'" in stderr
    code, _, stderr = run_main(["identify", record, "--machine", prior, "--fit", "hydraulic", "--rate", "500", "--out", tmp_path / "o3"])
    assert code == 2 and "--rate" in stderr


def test_an_unopened_valve_is_reported_undetermined(tmp_path):
    """Free air, the bucket's valve never commanded: its rated flow and spool
    time constant have no effect on any equation, and the report says so."""
    from exdyn_jax.hydraulics import hydraulic_rollout, ram_parameters, rest_state
    from exdyn_jax.records import write_record

    truth_path, prior_path = _machines(tmp_path)
    truth = load_machine(truth_path)
    dt, n = 1e-3, 1200
    t = np.arange(n) * dt
    u_cmd = np.stack([0.3 * np.sin(2 * np.pi * 1.3 * t), 0.4 * np.sin(2 * np.pi * 2.1 * t + 0.5), 0 * t], axis=1)
    q0 = jnp.asarray([0.0053, -1.4700, -0.2265])
    s0 = rest_state(truth, q0)
    # the bucket's chambers 2 MPa above the rest state's (its force unchanged), so
    # that the arm's motion never pulls one below tank pressure: the make-up
    # valve, whose gain the rated flow also sets, stays shut
    p = ram_parameters(truth)
    d_rod = 2e6
    d_head = d_rod * float(p.area_rod[2] / p.area_head[2])
    s0 = s0._replace(drive=s0.drive._replace(p_head=s0.drive.p_head.at[2].add(d_head), p_rod=s0.drive.p_rod.at[2].add(d_rod)))
    traj = jax.tree_util.tree_map(np.asarray, hydraulic_rollout(truth, s0, jnp.asarray(u_cmd), dt))
    assert traj.p_head[:, 2].min() > 1.2 * float(truth.hydraulics.tank_pressure)
    rng = np.random.default_rng(0)
    rows = slice(0, n)  # row k: the state at t_k and the command held over [t_k, t_k+1]
    data = {"t": traj.t[rows], "q": traj.q[rows] + 1e-4 * rng.standard_normal((n, 3)),
            "pressure_head": traj.p_head[rows] * (1 + 0.005 * rng.standard_normal((n, 3))),
            "pressure_rod": traj.p_rod[rows] * (1 + 0.005 * rng.standard_normal((n, 3)))}
    for j, name in enumerate(("boom", "arm", "bucket")):
        data[f"u_cmd_{name}"] = u_cmd[:, j]
    path = write_record(tmp_path / "air" / "record.csv", data, str(truth_path), -1.5, 1000.0,
                        meta={"source": "simulation", "free_air": True, "force_hold": "zero-order"})
    out = tmp_path / "id"
    code, stdout, stderr = run_main(["identify", path, "--machine", prior_path, "--fit", "hydraulic", "--no-figures",
                                     "--no-progress", "--out", out])
    assert code == 0, stderr
    report = json.loads((out / "report.json").read_text())["hydraulic"]
    params = {p["name"]: p for p in report["parameters"]}
    for name in ("valve_rated_flow[bucket]", "spool_time_constant[bucket]"):
        assert params[name]["std_error"] is None, name  # infinite: undetermined
        assert any(name in s and "never opened" in s for s in report["identifiability"]["undetermined"]), name
        assert "undetermined" in stdout
    # the boom's and arm's valves and the bulk modulus are still found
    for name in ("bulk_modulus", "valve_rated_flow[boom]", "valve_rated_flow[arm]", "spool_time_constant[arm]"):
        p = params[name]
        assert p["std_error"] is not None and abs(p["error"]) < 4 * p["std_error"], name
    assert np.all(np.isfinite(drive_parameter_values(load_machine(out / "fitted_machine.toml"))))


@pytest.mark.parametrize("delay", [0.0, 0.4e-3, 0.5e-3, 2.7e-3, -1.3e-3])
def test_spool_lag_of_the_delayed_commands_is_exact(delay):
    """The spool at the control periods' midpoints against a reference: the lag
    solved exactly over 1 us pieces of the delayed staircase."""
    from identification.drive import spool_midpoints

    rng = np.random.default_rng(1)
    h, H = 1e-3, 40
    cmd = np.clip(np.cumsum(0.3 * rng.standard_normal((H, 3)), axis=0), -1, 1)
    tau = np.array([0.01, 0.004, 0.02])
    u = np.asarray(spool_midpoints(jnp.asarray(cmd), jnp.asarray(cmd[0]), jnp.asarray(tau), delay, h))
    # reference: 1 us pieces, each with the command the valve sees then (logged at t - delay)
    fine = 1000
    dt = h / fine
    state = cmd[0].copy()
    expected = np.empty_like(cmd)
    for j in range(H):
        for i in range(fine):
            t = (j + (i + 0.5) / fine) * h - delay  # the piece's middle, in the log's time
            c = cmd[int(np.clip(np.floor(t / h), 0, H - 1))]
            state = c + (state - c) * np.exp(-dt / tau)
            if i == fine // 2 - 1:
                expected[j] = state
    # the delays are whole microseconds, so the pieces resolve the switches exactly (measured: 3.6e-13)
    assert np.max(np.abs(u - expected)) < 1e-9


def test_a_command_delay_is_recovered(drive_dig, tmp_path):
    """The spool commands logged 3 ms before they reach the valve (the rows
    shifted): the fitted delay is 3 ms."""
    _, record, prior = drive_dig
    rows = list(csv.reader(record.open()))
    cols = [i for i, n in enumerate(rows[0]) if n.startswith("u_cmd_")]
    shift = 3
    body = rows[1:]
    shifted = [[(body[k + shift][i] if i in cols else v) for i, v in enumerate(r)] for k, r in enumerate(body[:-shift])]
    path = _rewrite(record, tmp_path / "early", ())
    with path.open("w", newline="") as f:
        csv.writer(f).writerows([rows[0], *shifted])
    out = tmp_path / "id"
    code, _, stderr = run_main(["identify", path, "--machine", prior, "--fit", "hydraulic", "--no-figures", "--no-progress",
                                "--out", out])
    assert code == 0, stderr
    delay = json.loads((out / "report.json").read_text())["hydraulic"]["parameters"][-1]
    assert delay["name"] == "command_delay"
    assert abs(delay["estimate"] - shift * 1e-3) < max(4 * delay["std_error"], 0.2e-3), delay


def test_simulated_pressures_follow_a_noise_free_log(drive_dig):
    """The true drive, simulated in windows from the noise-free run log's own
    pressures, motion and commands, reproduces the logged pressures (the check
    is about the drive alone: the links' motion is the log's)."""
    from exdyn_jax.records import read_record
    from identification.data import load_logs
    from identification.drive import drive_data, pressure_errors

    folder, record, prior = drive_dig
    run_log = record.parent / "dig.csv"
    machine = load_machine(prior)
    data = [drive_data(read_record(run_log), load_logs([run_log], machine=machine)[0], machine)]
    truth = drive_parameter_values(load_machine(record.parent / "true_machine.toml"))
    err = pressure_errors(machine, truth, data)
    scale = np.sqrt(np.mean(data[0].p_head ** 2, axis=0))
    assert np.all(err < 50e3), err  # measured: 1 to 29 kPa, against pressures of 10 to 20 MPa RMS
    assert np.all(err < 0.005 * scale[:, None]), err
    assert np.all(pressure_errors(machine, drive_parameter_values(machine), data) > 10 * err)  # the prior's drive does not


def test_the_last_log_is_held_out_and_its_pressures_predicted(drive_dig, tmp_path):
    """Two logs (the dig's two seconds apart): the drive is fitted on the first
    and predicts the second's pressures as well as it fits its own."""
    _, record, prior = drive_dig
    rows = list(csv.reader(record.open()))
    paths = []
    for k, part in enumerate((rows[1:1001], rows[1001:])):
        path = _rewrite(record, tmp_path / f"part{k}", ())
        with path.open("w", newline="") as f:
            csv.writer(f).writerows([rows[0], *part])
        paths.append(path)
    out = tmp_path / "id"
    code, stdout, stderr = run_main(["identify", *paths, "--machine", prior, "--fit", "hydraulic", "--no-figures", "--no-progress",
                                     "--out", out])
    assert code == 0, stderr
    report = json.loads((out / "report.json").read_text())["hydraulic"]
    assert report["logs"] == [str(paths[0])] and report["held_out"]["logs"] == [str(paths[1])]
    fitted, held = report["simulated_pressures"]["rms_pa"], report["held_out"]["simulated_pressures"]["rms_pa"]
    for ram in ("boom", "arm", "bucket"):
        for chamber in ("head", "rod"):
            assert held["fitted"][ram][chamber] < 0.25 * held["prior"][ram][chamber], (ram, chamber)
            assert held["fitted"][ram][chamber] < 2 * fitted["fitted"][ram][chamber], (ram, chamber)
    assert "held-out logs" in stdout


# ----------------------------------------------------------------------------- the simulation-error fit

# what the simulation-error fit must reach besides |error| < 4 standard errors (measured
# on the 2 s dig: 0.004 % on beta, at most 0.01 % on a rated flow, 0.7 % on a leakage
# and 0.02 % on a time constant, every error within 2.3 standard errors)
SIMULATION_BOUND = {"bulk_modulus": 1e-3, "valve_rated_flow": 1e-3, "leakage": 0.05, "spool_time_constant": 5e-3}


@pytest.fixture(scope="module")
def drive_simulation_fit(drive_dig):
    folder, record, prior = drive_dig
    out = folder / "id-sim"
    code, stdout, stderr = run_main(["identify", record, "--machine", prior, "--soil", record.parent / "true_soil.toml",
                                     "--fit", "hydraulic", "--drive-method", "simulation", "--no-progress", "--out", out])
    assert code == 0, stderr
    return out, json.loads((out / "report.json").read_text()), stdout


@pytest.mark.slow  # 30 to 40 s: a 2 s log, 20 windows of the whole hydraulic plant
def test_simulation_error_refines_the_drive(drive_simulation_fit):
    """``--drive-method simulation`` from the equation-error fit: every constant
    within 4 of its standard errors of the truth, those errors smaller than the
    equation error's, and the fit's residuals at the sensors' noise."""
    out, report, stdout = drive_simulation_fit
    hyd = report["hydraulic"]
    assert hyd["drive_method"] == "simulation" and hyd["method"] == "simulation"
    assert report["options"]["drive_method"] == "simulation" and report["options"]["drive_window_s"] == 0.1
    params = {p["name"]: p for p in hyd["parameters"]}
    start = {p["name"]: p for p in hyd["equation_error"]["parameters"]}
    assert list(params) == list(DRIVE_PARAMETERS) == list(start)
    for name, p in params.items():
        assert p["fitted"] and p["std_error"] is not None and p["std_error"] > 0, name
        assert abs(p["error"]) < 4 * p["std_error"], (name, p["error"] / p["std_error"])
        assert p["start"] == pytest.approx(start[name]["estimate"], rel=1e-12), name
        # pressures compared where they are, not inside the valve functions: far more precise
        assert p["std_error"] < 0.5 * start[name]["std_error"], name
        group = name.split("[")[0]
        if group in SIMULATION_BOUND:
            assert abs(p["error"]) < SIMULATION_BOUND[group] * abs(p["true"]), (name, p["error"] / p["true"])
    assert abs(params["command_delay"]["estimate"]) < 1e-4
    # the rows' noise model holds: residual variance about 1, the RMS at the sensors' noise
    assert 0.8 < hyd["residual_variance"] < 1.25 and hyd["misfit"] is None
    for ram in ("boom", "arm", "bucket"):
        assert hyd["fit_rms"]["angle_rad"][ram] < 1.2e-4
        for chamber in ("head", "rod"):
            assert hyd["fit_rms"]["pressure_pa"][ram][chamber] < 150e3
    assert hyd["converged"]
    h = load_machine(out / "fitted_machine.toml").hydraulics
    assert float(h.bulk_modulus) == pytest.approx(params["bulk_modulus"]["estimate"], rel=1e-12)
    assert "simulation error of the pressures and angles" in stdout
    assert {"drive.png", "pressures.png", "drive_simulation.png"} <= set(report["files"])


def test_simulation_error_of_the_true_drive_is_the_integrators(drive_dig):
    """The noise-free run log, each window started from its exact state with the
    true drive: the rollouts reproduce the logged pressures and angles to the
    integrator's accuracy (the simulator's own 16 steps per ms: to rounding;
    the fit's default 4: within 2 kPa and 1e-6 rad), and the prior drive does not."""
    from exdyn_jax.config_io import load_soil
    from exdyn_jax.records import read_record
    from identification.data import load_logs
    from identification.drive import drive_data
    from identification.drive_simulation import PRESSURE_UNIT, drive_shooting_problem, simulate_drive_windows
    from identification.identify import log_soil

    folder, record, prior = drive_dig
    run_log = record.parent / "dig.csv"
    machine = load_machine(prior)
    cfg = load_soil(record.parent / "true_soil.toml")
    logs = load_logs([run_log], machine=machine, contact=cfg.make_contact(0.0))
    data = [drive_data(read_record(run_log), logs[0], machine)]
    truth = drive_parameter_values(load_machine(record.parent / "true_machine.toml"))
    rows = list(csv.reader(run_log.open()))
    col = {n: i for i, n in enumerate(rows[0])}
    table = np.array(rows[1:], float)
    pick = lambda *names: table[:, [col[n] for n in names]]
    rams = ("boom", "arm", "bucket")
    exact = np.concatenate([pick("theta2", "theta3", "theta4"), pick("theta2_dot", "theta3_dot", "theta4_dot"),
                            pick(*(f"p_head_{r}" for r in rams)) / PRESSURE_UNIT, pick(*(f"p_rod_{r}" for r in rams)) / PRESSURE_UNIT,
                            pick(*(f"u_{r}" for r in rams)), pick("cut_length")], axis=1)
    soil = log_soil(logs[0], cfg.soil)[0]

    def worst(p, substeps, data=data):
        problem = drive_shooting_problem(logs, data, machine, start=p, soil=cfg.soil, log_soils=[soil], substeps=substeps)
        problem = dataclasses.replace(problem, states0=jnp.asarray(exact[np.asarray(problem.start)]))
        sim = simulate_drive_windows(problem)
        # the first and last windows left out: with the commands shifted below, the log lacks what the valves saw there
        err = np.abs(sim["predicted"] - sim["measured"])[1:-1]
        return err[..., :3].max(), err[..., 3:].max()

    angle, pressure = worst(truth, 16)
    assert angle < 1e-9 and pressure < 1.0, (angle, pressure)  # measured: 2e-16 rad, 2e-8 Pa
    angle, pressure = worst(truth, None)
    assert angle < 1e-6 and pressure < 2e3, (angle, pressure)  # measured: 2.5e-7 rad, 0.8 kPa
    angle, pressure = worst(drive_parameter_values(machine), None)
    assert pressure > 1e6, pressure  # the prior's drive: MPa off
    # the commands logged 3 ms before the valves see them (the last rows repeated)
    cmd = data[0].command
    early = [dataclasses.replace(data[0], command=np.concatenate([cmd[3:], np.repeat(cmd[-1:], 3, axis=0)]))]
    delayed = truth.copy()
    delayed[10] = 3e-3
    assert worst(delayed, 16, early)[1] < 1.0  # the delay puts them back where they were
    assert worst(truth, 16, early)[1] > 1e5


def test_bad_drive_method_options_are_refused(drive_dig, tmp_path):
    _, record, prior = drive_dig
    for argv, option in ((["--fit", "inertial", "--drive-method", "simulation"], "--drive-method"),
                         (["--fit", "hydraulic", "--drive-window", "0.2"], "--drive-window"),
                         (["--fit", "hydraulic", "--drive-method", "simulation", "--drive-window", "0.0005"], "--drive-window")):
        out = tmp_path / "o"
        code, _, stderr = run_main(["identify", record, "--machine", prior, *argv, "--out", out])
        assert code == 2 and stderr.count("\n") == 1 and f"error: {option}" in stderr, stderr
        assert not out.exists()
