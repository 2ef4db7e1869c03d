"""The Monte-Carlo batch engine and `exdyn montecarlo`: determinism across chunk
sizes, devices and processes, resume after an interrupted run, failure flags,
and the run-folder errors."""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_XLA_FLAGS

from exdyn_jax.cli import main
from montecarlo import storage
from montecarlo.engine import OUTPUTS

REPO = Path(__file__).resolve().parents[1]
DURATION = "0.4"  # s of the dig: the approach and the start of the penetration

# A small spec: two classes, two model forms, the cut depth and the mass offset sampled.
SPEC = textwrap.dedent(
    """
    [classes]
    dry_sand = 0.5
    soft_clay = 0.5

    [models]
    alekseeva = 0.5
    fee = 0.5

    [parameters.cut_depth]
    dist = "uniform"
    low = 0.3
    high = 0.6

    [parameters.mass_offset]
    dist = "uniform"
    low = 0.0
    high = 0.2
    """
)


def _env():
    # the tests' compile setting alone (no device count or other flag of the worker); the CLI adds its own
    return {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": " ".join(TEST_XLA_FLAGS)}


def _cli(args, env=None, ctrl_c=False, **kw):
    cmd = [sys.executable, *(CLI_WITH_CTRL_C if ctrl_c else ["-m", "exdyn_jax.cli"]), "montecarlo", *args]
    return subprocess.Popen(cmd, cwd=REPO, env=_env() if env is None else env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def _run_cli(args, timeout=300):
    p = _cli(args)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def _table(out: Path):
    return storage.read_table(out / "samples.csv")


def _assert_same(a, b, exact=True):
    assert list(a) == list(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.dtype.kind == "f" and not exact:
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=0, err_msg=k)
        else:
            np.testing.assert_array_equal(x, y, err_msg=k)


@pytest.fixture(scope="module")
def spec_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("mcspec") / "spec.toml"
    p.write_text(SPEC)
    return p


@pytest.fixture(scope="module")
def reference_run(spec_file, tmp_path_factory):
    """8 samples in chunks of 4 on one device, in this process."""
    out = tmp_path_factory.mktemp("mc") / "ref"
    rc = main(["montecarlo", "--spec", str(spec_file), "--n", "8", "--chunk", "4", "--duration", DURATION,
               "--out", str(out), "--no-progress", "--no-figures", "--devices", "1"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_run_folder_has_every_output(reference_run):
    out = reference_run
    man = json.loads((out / "manifest.json").read_text())
    assert man["identity"]["n"] == 8 and man["n_chunks"] == 2
    fmt = man["identity"]["format"]
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [f"chunk-00000{i}.{fmt}" for i in range(2)]
    t = _table(out)
    assert len(t["sample"]) == 8 and list(t["sample"]) == list(range(8))
    for k in OUTPUTS:
        assert k in t, k
    for k in ("cut_depth", "mass_offset", "phi", "cohesion"):
        assert k in t, k
    assert set(t["model"]) <= {"alekseeva", "fee"} and set(t["soil_class"]) <= {"dry_sand", "soft_clay"}
    ok = ~t["failed"].astype(bool)
    assert ok.any()
    for k in ("mse", "peak_force_boom", "energy"):
        assert np.all(np.isfinite(t[k][ok])), k
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["n"] == 8 and s["run"]["steps_per_dig"] == 401


@pytest.mark.slow
def test_same_results_whatever_the_chunk_size_and_device_count(reference_run, spec_file, tmp_path):
    out = tmp_path / "two-devices"
    rc, _, err = _run_cli(["--spec", str(spec_file), "--n", "8", "--chunk", "6", "--duration", DURATION,
                           "--out", str(out), "--no-progress", "--no-figures", "--devices", "2"])
    assert rc == 0, err
    man = json.loads((out / "manifest.json").read_text())
    assert man["identity"]["chunk"] == 6 and man["n_chunks"] == 2
    assert json.loads((out / "summary.json").read_text())["run"]["devices"] == 2
    _assert_same(_table(reference_run), _table(out))


@pytest.mark.slow
def test_resume_after_an_interrupted_run(reference_run, spec_file, tmp_path, capsys, monkeypatch):
    import montecarlo.runner as runner_module

    out = tmp_path / "interrupted"
    args = ["--spec", str(spec_file), "--n", "8", "--chunk", "2", "--duration", DURATION, "--out", str(out),
            "--no-progress", "--no-figures", "--devices", "1"]

    # interrupt the run (as Ctrl-C would) once its second chunk is on disk
    real = runner_module.run_montecarlo

    def stop_after_chunk_1(c):
        if c == 1:
            raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(runner_module, "run_montecarlo", lambda *a, **kw: real(*a, **kw, on_chunk=stop_after_chunk_1))
        capsys.readouterr()
        assert main(["montecarlo", *args]) == 130
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == (f"exdyn montecarlo: interrupted; 2 of 4 chunk(s) are done and kept in {out}; "
                                    f"go on with: exdyn montecarlo {shlex.join(args)} --resume")
    done = sorted((out / "chunks").iterdir())
    assert [f.name.split(".")[0] for f in done] == ["chunk-000000", "chunk-000001"]
    stamps = {f.name: f.stat().st_mtime_ns for f in done}
    assert not (out / "summary.json").exists()

    capsys.readouterr()
    assert main(["montecarlo", *args]) == 2  # without --resume: refused, nothing touched
    assert "--resume" in capsys.readouterr().err
    assert main(["montecarlo", *args, "--resume"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["chunks_resumed"] == 2 and s["run"]["chunks_run"] == 2
    for f in done:
        assert f.stat().st_mtime_ns == stamps[f.name], "a finished chunk was recomputed"
    _assert_same(_table(reference_run), _table(out))

    capsys.readouterr()
    assert main(["montecarlo", *args, "--seed", "3", "--resume"]) == 2
    assert "seed" in capsys.readouterr().err


@pytest.mark.slow
def test_ctrl_c_while_a_chunk_is_written_leaves_no_part_of_it(reference_run, spec_file, tmp_path, capsys, monkeypatch):
    """A KeyboardInterrupt inside the write of the first chunk (after its bytes,
    before the rename): no chunk file, no temporary file; --resume runs it."""
    out = tmp_path / "cut"
    args = ["--spec", str(spec_file), "--n", "8", "--chunk", "4", "--duration", DURATION, "--out", str(out),
            "--no-progress", "--no-figures", "--devices", "1"]
    real_fsync, calls = os.fsync, []

    def fsync(fd):
        calls.append(fd)
        real_fsync(fd)
        if len(calls) == 2:  # the manifest's write, then the first chunk's
            raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(os, "fsync", fsync)  # the one that exdyn_jax.io's atomic writes call
        capsys.readouterr()
        assert main(["montecarlo", *args]) == 130
    assert "0 of 2 chunk(s) are done" in capsys.readouterr().err
    assert (out / "manifest.json").exists() and list((out / "chunks").iterdir()) == []
    assert main(["montecarlo", *args, "--resume"]) == 0
    _assert_same(_table(reference_run), _table(out))


@pytest.mark.slow
def test_resume_keeps_the_runs_format_once_pyarrow_is_there(reference_run, spec_file, tmp_path, capsys, monkeypatch):
    """A run started without pyarrow and resumed after it was installed goes on in
    CSV; an explicit other --format is an error naming both."""
    if not storage.have_parquet():
        pytest.skip("pyarrow not installed")
    out = tmp_path / "csv-run"
    args = ["montecarlo", "--spec", str(spec_file), "--n", "8", "--chunk", "4", "--duration", DURATION, "--out", str(out),
            "--no-progress", "--no-figures", "--devices", "1"]
    with monkeypatch.context() as m:
        m.setattr(storage, "have_parquet", lambda: False)
        assert main(args) == 0
    (out / "chunks" / "chunk-000001.csv").unlink()  # as if the run had stopped after its first chunk
    (out / "summary.json").unlink()

    capsys.readouterr()
    assert main([*args, "--resume", "--format", "parquet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--format parquet" in err and "--format csv" in err, err
    assert main([*args, "--resume", "--format", "auto"]) == 2  # auto means parquet now
    assert "--format csv" in capsys.readouterr().err
    assert not (out / "summary.json").exists()

    assert main([*args, "--resume"]) == 0
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk-000000.csv", "chunk-000001.csv"]
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["format"] == "csv" and s["run"]["chunks_resumed"] == 1
    _assert_same(_table(reference_run), _table(out))


#: `python -m exdyn_jax.cli` with Python's Ctrl-C handler in place even where SIGINT is
#: inherited ignored (a child of a background job), in which case Python leaves it so
CLI_WITH_CTRL_C = ["-c", "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                         "runpy.run_module('exdyn_jax.cli', run_name='__main__', alter_sys=True)"]


def _interrupt(p, ready, timeout=300):
    """SIGINT to ``p`` once ``ready()``; ``(returncode, stdout, stderr)``."""
    deadline = time.time() + timeout
    while not ready():
        assert p.poll() is None, p.communicate()
        assert time.time() < deadline
        time.sleep(0.002)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


@pytest.mark.slow
def test_ctrl_c_keeps_the_finished_chunks_and_names_the_command_that_goes_on(spec_file, tmp_path):
    def options(out):
        return ["--spec", str(spec_file), "--n", "200", "--chunk", "2", "--duration", DURATION, "--out", str(out),
                "--no-progress", "--no-figures", "--devices", "1"]

    out = tmp_path / "ctrl-c"
    args = options(out)
    rc, _, err = _interrupt(_cli(args, ctrl_c=True), lambda: any((out / "chunks").glob("chunk-000000.*")))
    assert rc == 130, err
    assert "Traceback" not in err
    kept = sorted(p for p in (out / "chunks").iterdir())
    assert all(not p.name.startswith(".") for p in kept), "a temporary file is left"
    assert 1 <= len(kept) < 100
    for p in kept:
        assert len(storage.read_table(p)["sample"]) == 2
    assert not (out / "samples.csv").exists() and not (out / "summary.json").exists()
    last = err.splitlines()[-1]
    assert last == (f"exdyn montecarlo: interrupted; {len(kept)} of 100 chunk(s) are done and kept in {out}; "
                    f"go on with: exdyn montecarlo {shlex.join(args)} --resume")
    stamps = {p.name: p.stat().st_mtime_ns for p in kept}

    command = shlex.split(last.split("go on with: ", 1)[1])
    assert command[:2] == ["exdyn", "montecarlo"]
    rc, _, err = _run_cli(command[2:])
    assert rc == 0, err
    assert all(p.stat().st_mtime_ns == stamps[p.name] for p in kept), "a finished chunk was recomputed"
    whole = tmp_path / "whole"
    rc, _, err = _run_cli(options(whole))
    assert rc == 0, err
    _assert_same(_table(whole), _table(out))


@pytest.mark.slow
def test_ctrl_c_while_compiling_writes_nothing(spec_file, tmp_path):
    out = tmp_path / "compiling"
    args = ["--spec", str(spec_file), "--n", "8", "--chunk", "2", "--duration", DURATION, "--out", str(out),
            "--no-progress", "--no-figures", "--devices", "1"]
    # no compilation cache, so that the compile takes long enough to be interrupted
    env = {k: v for k, v in _env().items() if k != "JAX_COMPILATION_CACHE_DIR"}
    p = _cli(args, env={**env, "EXDYN_COMPILE_CACHE": "off"}, ctrl_c=True)
    seen = []
    rc, _, err = _interrupt(p, lambda: seen.append(p.stderr.readline()) or "compiling the batch program" in seen[-1])
    err = "".join(seen) + err
    assert rc == 130, err
    assert "Traceback" not in err
    assert err.splitlines()[-1] == (f"exdyn montecarlo: interrupted before the first chunk; nothing was written to {out}; "
                                    f"run again with: exdyn montecarlo {shlex.join(args)}")
    assert not out.exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_give_the_same_results(reference_run, spec_file, tmp_path):
    out = tmp_path / "two-processes"
    port = _free_port()
    common = ["--spec", str(spec_file), "--n", "8", "--chunk", "2", "--duration", DURATION, "--out", str(out),
              "--no-progress", "--no-figures", "--devices", "1", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2"]
    procs = [_cli([*common, "--process-id", str(i)]) for i in range(2)]
    results = [p.communicate(timeout=300) for p in procs]
    for p, (o, e) in zip(procs, results):
        assert p.returncode == 0, e
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["processes"] == 2
    assert s["run"]["chunks_run"] == 2  # process 0 ran chunks 0 and 2 of 4; process 1 the others
    _assert_same(_table(reference_run), _table(out))


@pytest.mark.slow
def test_a_killed_process_leaves_only_whole_chunks(spec_file, tmp_path):
    """SIGKILL at any moment: every chunk file there is complete (atomic writes), and
    --resume finishes the run."""
    out = tmp_path / "killed"
    args = ["--spec", str(spec_file), "--n", "8", "--chunk", "2", "--duration", DURATION, "--out", str(out),
            "--no-progress", "--no-figures", "--devices", "1"]
    p = _cli(args)
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "manifest.json").exists() and p.poll() is None:
        time.sleep(0.01)
    time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.communicate()
    chunks = out / "chunks"
    files = sorted(chunks.iterdir()) if chunks.exists() else []
    for f in files:
        if not f.name.startswith("."):  # a temporary file of a write in flight is hidden
            assert len(storage.read_table(f)["sample"]) == 2
    rc, _, err = _run_cli([*args, "--resume"])
    assert rc == 0, err
    assert len(_table(out)["sample"]) == 8
    assert not [f for f in chunks.iterdir() if f.name.startswith(".")], "stale temporary files are left"


@pytest.mark.slow
def test_failure_flags_mark_samples_without_stopping_the_batch(tmp_path):
    from exdyn_jax import koivo1996, replace
    from exdyn_jax.kinematics import ReachError
    from exdyn_jax.reference import default_dig_plan, dig_path, sample_reference

    # cut depths from 0.3 to 6 m: the deep ones leave the reach or the strokes
    spec = tmp_path / "deep.toml"
    spec.write_text(textwrap.dedent(
        """
        [classes]
        stiff_clay = 1.0
        [parameters.cut_depth]
        dist = "uniform"
        low = 0.3
        high = 6.0
        """
    ))
    out = tmp_path / "flags"
    rc = main(["montecarlo", "--spec", str(spec), "--n", "6", "--chunk", "6", "--duration", "1.6", "--out", str(out),
               "--no-progress", "--no-figures", "--devices", "1", "--format", "csv", "--block", "8"])
    assert rc == 0
    assert (out / "chunks" / "chunk-000000.csv").exists()
    t = _table(out)
    unreachable = t["unreachable"].astype(bool)
    # the flag agrees with the checked planner, sample by sample
    machine, plan = koivo1996(), default_dig_plan()
    expected = []
    for depth in t["cut_depth"]:
        try:
            sample_reference(machine, dig_path(replace(plan, cut_depth=np.float64(depth))), 1000.0, 1.6)
            expected.append(False)
        except ReachError:
            expected.append(True)
    assert list(unreachable) == expected
    assert 0 < unreachable.sum() < 6, t["cut_depth"]
    failed = t["failed"].astype(bool)
    assert (failed == (unreachable | t["diverged"].astype(bool) | t["stalled"].astype(bool))).all()
    assert t["saturated"].astype(bool).any()  # stiff clay at depth: the rams reach their limits
    s = json.loads((out / "summary.json").read_text())
    assert s["failures"]["unreachable"] == unreachable.sum()


@pytest.mark.slow
def test_stalling_digs_are_flagged_with_their_time_and_joint(tmp_path, capsys):
    # stiff clay under eq. (86) holds the full bucket so hard that the rams cannot lift
    # it out: a joint stalls at its ram's force limit (about 1.1-1.3 s) and the dig runs on
    # to its end; dry sand digs normally
    spec = tmp_path / "mixed.toml"
    spec.write_text(textwrap.dedent(
        """
        [classes]
        dry_sand = 0.5
        stiff_clay = 0.5
        [models]
        alekseeva = 1.0
        """
    ))
    out = tmp_path / "div"
    capsys.readouterr()
    rc = main(["montecarlo", "--spec", str(spec), "--n", "6", "--chunk", "6", "--out", str(out),
               "--no-progress", "--no-figures", "--devices", "1", "--block", "8"])
    assert rc == 0
    t = _table(out)
    stalled = t["stalled"].astype(bool)
    assert stalled.any() and not stalled.all(), t["soil_class"]
    assert not t["diverged"].astype(bool).any() and np.all(np.isinf(t["divergence_time"]))
    assert (t["failed"].astype(bool) == stalled).all()
    # the counts are said at the end, not only in the files
    lines = capsys.readouterr().out.splitlines()
    k = int(stalled.sum())
    at = lines.index(f"  failed: {k} of 6 digs ({k} stalled, 0 diverged, 0 unreachable), "
                     "flagged in samples.csv and left out of the statistics above")
    joints = ", ".join(f"{j} {n}" for i, j in enumerate(("boom", "arm", "bucket")) if (n := int(np.sum(t["stall_joint"] == i))))
    assert lines[at + 1] == (f"  stalled: {k} of 6 digs, the machine could not do them (physics; the joint that "
                             f"stalled first: {joints})")
    assert lines[at + 2] == f"  saturated: {t['saturated'].sum()} of 6 digs held a ram at its force limit for a while"
    assert set(t["soil_class"][stalled]) == {"stiff_clay"}
    assert np.all((t["stall_time"][stalled] > 1.0) & (t["stall_time"][stalled] < 1.5))
    assert np.all(np.isin(t["stall_joint"][stalled], (0, 1, 2))) and np.all(t["stall_joint"][~stalled] == -1)
    assert np.all(np.isinf(t["stall_time"][~stalled]))
    assert np.all(t["fill"][~stalled] > 0.99)  # the others fill the bucket
    assert np.all(np.isfinite(t["mse"]))
    s = json.loads((out / "summary.json").read_text())["failures"]
    assert s["stalled"] == k and s["diverged"] == 0 and sum(s["stall_joint"].values()) == k
    assert s["stall_time"]["count"] == k


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--devices", "64"], "--devices 64"),
        (["--spec", "/nonexistent.toml"], "--spec"),
        (["--chunk", "0"], "--chunk"),
        (["--controller-soil", "mud"], "--controller-soil"),
        (["--coordinator", "127.0.0.1:1"], "go together"),
    ],
)
def test_bad_options_exit_2_and_write_nothing(tmp_path, capsys, extra, message):
    out = tmp_path / "bad"
    rc = main(["montecarlo", "--n", "4", "--out", str(out), "--no-progress", *extra])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_tables_round_trip_exactly_and_atomically(tmp_path, suffix):
    if suffix == ".parquet" and not storage.have_parquet():
        pytest.skip("pyarrow not installed")
    rng = np.random.default_rng(1)
    table = {
        "sample": np.arange(5, dtype=np.int64),
        "soil_class": np.asarray(["dry_sand", "soft_clay", "gravel", "dry_sand", "stiff_clay"]),
        "model": np.asarray(["fee"] * 5),
        "phi": rng.uniform(0, 1, 5),
        "mse": np.asarray([1e-300, np.pi, np.inf, 0.1 + 0.2, -0.0]),
        "diverged": np.asarray([True, False, False, True, False]),
    }
    p = storage.write_table(tmp_path / f"t{suffix}", table)
    back = storage.read_table(p)
    _assert_same(table, back)
    assert [f.name for f in tmp_path.iterdir()] == [p.name]  # no temporary file left


def test_csv_is_chosen_without_pyarrow(monkeypatch):
    monkeypatch.setattr(storage, "have_parquet", lambda: False)
    assert storage.resolve_format("auto") == "csv"
    with pytest.raises(ValueError, match="pyarrow"):
        storage.resolve_format("parquet")


@pytest.mark.slow
def test_a_block_that_does_not_fit_memory_is_halved_and_recorded(spec_file, tmp_path, monkeypatch):
    """The memory guard shrinks the compiled block, not the chunk (a chunk holds no
    device memory); the run records its block, and a run asked for that block
    gives the same bits."""
    from montecarlo import runner
    from montecarlo.spec import load_spec

    spec = load_spec(spec_file)
    row = (len(spec.sampled_names()) + 3) * 8  # bytes of one row's arguments: the sampled values and the model weights

    # count only the arguments, and leave room for 4 rows but not 8
    monkeypatch.setattr(runner, "program_bytes", lambda c: int(c.memory_analysis().argument_size_in_bytes))
    monkeypatch.setattr(runner, "available_memory", lambda device: int(4.5 * row / runner.MEMORY_SHARE))
    common = ["--spec", str(spec_file), "--n", "8", "--duration", DURATION, "--no-progress", "--no-figures", "--devices", "1"]
    assert main(["montecarlo", *common, "--out", str(tmp_path / "auto")]) == 0
    ident = json.loads((tmp_path / "auto" / "manifest.json").read_text())["identity"]
    assert ident["block"] == 4 and ident["chunk"] == 4
    assert json.loads((tmp_path / "auto" / "summary.json").read_text())["run"]["block"] == 4
    monkeypatch.undo()
    assert main(["montecarlo", *common, "--block", "4", "--chunk", "3", "--out", str(tmp_path / "asked")]) == 0
    _assert_same(_table(tmp_path / "auto"), _table(tmp_path / "asked"))


def test_every_row_of_a_call_computes_the_same_bits():
    """Within the one compiled shape (the default block) a sample's results do not
    depend on its row: the same call with its rows rolled gives the same
    results, rolled, bit for bit, and one sample copied into every row gives
    one answer. This is what lets any chunking, resumption or process split
    put a sample anywhere in a call."""
    from exdyn_jax import koivo1996
    from exdyn_jax.controller import Controller
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.scenario import named_gains
    from exdyn_jax.soil import SoilContact, silty_clay_1996
    from exdyn_jax.scenario import Scenario
    from montecarlo.engine import DEFAULT_BLOCK, DigBatch
    from montecarlo.spec import default_spec_path, draw_samples, load_spec

    import jax

    machine, plan = koivo1996(), default_dig_plan()
    base = Scenario(machine=machine, soil=None, contact=SoilContact(ground_height=plan.ground_height), plan=plan,
                    controller=Controller(gains=named_gains("paper-acceleration", machine), mass_offset=0.1),
                    controller_soil=silty_clay_1996(), duration=0.2)
    samples = draw_samples(load_spec(default_spec_path()), DEFAULT_BLOCK, seed=11)  # the shipped spec: plans per sample
    batch = DigBatch(base, tuple(samples.values), sorted(set(samples.model)), np.float64, devices=jax.local_devices()[:1])
    assert batch.rows == DEFAULT_BLOCK
    models = np.asarray(samples.model)
    first = batch.run_call(samples.values, models)
    roll = np.roll(np.arange(DEFAULT_BLOCK), 37)
    rolled = batch.run_call({k: np.asarray(v)[roll] for k, v in samples.values.items()}, models[roll])
    same = batch.run_call({k: np.full(DEFAULT_BLOCK, np.asarray(v)[5]) for k, v in samples.values.items()},
                          np.full(DEFAULT_BLOCK, models[5]))
    for k in OUTPUTS:
        np.testing.assert_array_equal(rolled[k], first[k][roll], err_msg=k)
        np.testing.assert_array_equal(same[k], np.full(DEFAULT_BLOCK, first[k][5]), err_msg=k)


@pytest.mark.slow
def test_same_bits_for_any_chunking_devices_processes_and_resume(spec_file, tmp_path, monkeypatch):
    """40 samples in calls of 8 rows per device: the chunk sizes a user would pick,
    1 and 2 devices, 2 processes and an interrupted, resumed run put the samples
    in different rows of different calls; every column agrees bit for bit."""
    import montecarlo.runner as runner_module

    common = ["--spec", str(spec_file), "--n", "40", "--block", "8", "--duration", DURATION, "--no-progress",
              "--no-figures", "--format", "csv"]
    runs = {}
    for chunk in (7, 16, 48, 100):
        out = tmp_path / f"chunk{chunk}"
        assert main(["montecarlo", *common, "--chunk", str(chunk), "--devices", "1", "--out", str(out)]) == 0
        runs[f"1 device, chunks of {chunk}"] = out

    out = tmp_path / "two-devices"
    rc, _, err = _run_cli([*common, "--chunk", "16", "--devices", "2", "--out", str(out)])
    assert rc == 0, err
    assert json.loads((out / "summary.json").read_text())["run"]["devices"] == 2
    runs["2 devices, chunks of 16"] = out

    out = tmp_path / "two-processes"
    port = _free_port()
    dist = [*common, "--chunk", "7", "--devices", "1", "--out", str(out), "--coordinator", f"127.0.0.1:{port}",
            "--num-processes", "2"]
    procs = [_cli([*dist, "--process-id", str(i)]) for i in range(2)]
    for p in procs:
        _, e = p.communicate(timeout=300)
        assert p.returncode == 0, e
    assert json.loads((out / "summary.json").read_text())["run"]["processes"] == 2
    runs["2 processes, chunks of 7"] = out

    out = tmp_path / "resumed"
    args = ["montecarlo", *common, "--chunk", "7", "--devices", "1", "--out", str(out)]
    real = runner_module.run_montecarlo

    def stop_after_chunk_1(c):
        if c == 1:
            raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(runner_module, "run_montecarlo", lambda *a, **kw: real(*a, **kw, on_chunk=stop_after_chunk_1))
        assert main(args) == 130  # Ctrl-C: one line, the finished chunks kept
    assert main([*args, "--resume"]) == 0
    assert json.loads((out / "summary.json").read_text())["run"]["chunks_resumed"] == 2
    runs["resumed after 2 of 6 chunks"] = out

    first, *rest = runs
    want = _table(runs[first])
    assert len(want["sample"]) == 40
    for name in rest:
        got = _table(runs[name])
        assert list(got) == list(want), name
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{name}: {k}")


@pytest.mark.slow
def test_one_and_two_devices_give_the_same_bits_at_the_default_block(tmp_path):
    """The shipped spec's five-second digs at the default block: one device, and
    two devices each running its half of a call, give the same bits (a program
    partitioned over two devices by shard_map differed here in 10 of 48 rows,
    by up to 1e-12)."""
    common = ["--n", "48", "--seed", "5", "--chunk", "16", "--no-progress", "--no-figures", "--format", "csv"]
    assert main(["montecarlo", *common, "--devices", "1", "--out", str(tmp_path / "one")]) == 0
    rc, _, err = _run_cli([*common, "--devices", "2", "--out", str(tmp_path / "two")])
    assert rc == 0, err
    assert json.loads((tmp_path / "two" / "summary.json").read_text())["run"]["devices"] == 2
    _assert_same(_table(tmp_path / "one"), _table(tmp_path / "two"))


@pytest.mark.slow
def test_a_chunk_larger_than_the_run_is_the_run(reference_run, spec_file, tmp_path):
    out = tmp_path / "big-chunk"
    rc = main(["montecarlo", "--spec", str(spec_file), "--n", "4", "--chunk", "100000000", "--duration", DURATION,
               "--out", str(out), "--no-progress", "--no-figures", "--devices", "1"])
    assert rc == 0
    assert json.loads((out / "manifest.json").read_text())["identity"]["chunk"] == 4
    _assert_same({k: v[:4] for k, v in _table(reference_run).items()}, _table(out))


def test_a_block_that_does_not_fit_memory_is_an_error_before_anything_is_written(spec_file, tmp_path, capsys, monkeypatch):
    from montecarlo import runner

    monkeypatch.setattr(runner, "available_memory", lambda device: 1000)
    common = ["--spec", str(spec_file), "--n", "8", "--chunk", "4", "--duration", DURATION, "--no-progress",
              "--no-figures", "--devices", "1"]
    out = tmp_path / "too-big"
    assert main(["montecarlo", *common, "--block", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("exdyn montecarlo: error: --block 4: needs ")
    assert "use a smaller --block, a shorter --duration or a lower --rate" in err
    assert not out.exists()
    # an automatic block halves down to one row and still does not fit: the same error, without the advice
    assert main(["montecarlo", *common, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("exdyn montecarlo: error: a block of 1: needs ")
    assert not out.exists()


@pytest.mark.slow
def test_each_sample_is_the_dig_that_simulate_runs(spec_file):
    """The engine's batch (simulate_batch, sharded) against plain simulate, sample by
    sample, built independently from the sampled values."""
    import dataclasses

    import jax

    from exdyn_jax import koivo1996, replace
    from exdyn_jax.controller import Controller
    from exdyn_jax.reference import default_dig_plan, dig_path, sample_reference
    from exdyn_jax.scenario import named_gains
    from exdyn_jax.simulation import simulate
    from exdyn_jax.soil import SoilContact, silty_clay_1996
    from exdyn_jax.soil_classes import SOIL_PROPERTIES, make_soil
    from exdyn_jax.scenario import Scenario
    from montecarlo.engine import DigBatch
    from montecarlo.spec import draw_samples, load_spec

    machine, plan = koivo1996(), default_dig_plan()
    gains = named_gains("paper-acceleration", machine)
    base = Scenario(machine=machine, soil=None, contact=SoilContact(ground_height=plan.ground_height), plan=plan,
                    controller=Controller(gains=gains, mass_offset=0.1), controller_soil=silty_clay_1996(), duration=1.6)
    samples = draw_samples(load_spec(spec_file), 4, seed=5)
    batch = DigBatch(base, tuple(samples.values), sorted(set(samples.model)), np.float64, block=8)
    got = batch(samples.values, samples.model)
    for i in range(4):
        v = {k: float(a[i]) for k, a in samples.values.items()}
        depth = v["cut_depth"]
        soil = make_soil(str(samples.model[i]), {k: v[k] for k in SOIL_PROPERTIES}, b=0.61, h=depth, V_b=0.58)
        ref = sample_reference(machine, dig_path(replace(plan, cut_depth=np.float64(depth))), 1000.0, 1.6)
        ctrl = dataclasses.replace(base.controller, mass_offset=np.float64(v["mass_offset"]))
        want = jax.jit(simulate, static_argnames=("record",))(machine, soil, base.contact, ctrl, ref,
                                                               nominal_soil=silty_clay_1996(), record=False).summary
        assert got["mse"][i] == pytest.approx(float(want.mse), rel=1e-9)
        assert got["energy"][i] == pytest.approx(float(want.energy), rel=1e-9)
        assert got["peak_force_boom"][i] == pytest.approx(float(want.peak_ram_force[0]), rel=1e-9)
        assert got["fill"][i] == pytest.approx(float(want.fill), rel=1e-9, abs=1e-12)
        assert bool(got["diverged"][i]) == bool(want.diverged)
        assert bool(got["stalled"][i]) == bool(want.stalled) and got["stall_joint"][i] == int(want.stall_joint)
        assert got["stall_time"][i] == float(want.stall_time)


@pytest.mark.slow
def test_float32_runs_match_float64(spec_file, tmp_path):
    """float32 is for throughput: on whole digs its figures of merit stay close to
    float64's (the printed gains amplify rounding: Kp = 638 863 s^-2)."""
    tables = {}
    for dtype in ("float64", "float32"):
        out = tmp_path / dtype
        rc = main(["montecarlo", "--spec", str(spec_file), "--n", "4", "--chunk", "4", "--out", str(out),
                   "--no-progress", "--no-figures", "--devices", "1", "--dtype", dtype, "--block", "8"])
        assert rc == 0
        tables[dtype] = _table(out)
    a, b = tables["float64"], tables["float32"]
    np.testing.assert_array_equal(a["diverged"], b["diverged"])
    ok = ~a["failed"]
    assert ok.any()
    # measured: mse 1e-3, edge errors 4e-3, energy 3e-4, fill 1e-7, peak forces 4e-2 (rounding
    # times the printed gains while a ram chatters at its limit)
    tolerance = {"mse": 1e-2, "max_edge_error_x": 2e-2, "max_edge_error_z": 2e-2, "energy": 3e-3, "fill": 1e-5,
                 "peak_force_boom": 0.1, "peak_force_arm": 0.1, "peak_force_bucket": 0.1}
    for k, rtol in tolerance.items():
        np.testing.assert_allclose(b[k][ok], a[k][ok], rtol=rtol, err_msg=k)


def test_end_of_run_prints_the_wait_and_the_class_table(spec_file, tmp_path, capsys):
    """The user sees when the first chunk was on disk, the whole run's time and
    rate, and per soil class the count, MSE median and 90th percentile and the
    flag counts; the same table is written to classes.csv."""
    out = tmp_path / "printed"
    assert main(["montecarlo", "--spec", str(spec_file), "--n", "8", "--chunk", "3", "--block", "8", "--duration", DURATION,
                 "--out", str(out), "--no-progress", "--no-figures", "--devices", "1"]) == 0
    printed = capsys.readouterr().out
    run = json.loads((out / "summary.json").read_text())["run"]
    assert 0 < run["first_chunk_s"] <= run["total_s"]
    assert f"first chunk written after {run['first_chunk_s']:.1f} s; all done in {run['total_s']:.1f} s" in printed
    assert run["cpu"]["model"] and isinstance(run["cpu"]["vector_extensions"], list)
    t, classes = _table(out), storage.read_table(out / "classes.csv", kinds={"soil_class": "str", "count": "int"})
    assert list(classes["soil_class"]) == [*sorted(set(t["soil_class"]), key=["dry_sand", "soft_clay"].index), "all"]
    for i, name in enumerate(classes["soil_class"]):
        rows = (t["soil_class"] == name) if name != "all" else np.ones(8, bool)
        assert classes["count"][i] == rows.sum()
        assert classes["failed"][i] == t["failed"][rows].sum() and classes["saturated"][i] == t["saturated"][rows].sum()
        good = t["mse"][rows & ~t["failed"]]
        assert classes["mse_p90"][i] == pytest.approx(np.percentile(good, 90), rel=1e-15)
        line = next(line for line in printed.splitlines() if line.split()[:1] == [name])
        assert line.split()[1] == str(rows.sum()) and line.split()[3] == format(np.percentile(good, 90), ".3g")


@pytest.mark.slow
def test_another_block_agrees_to_the_stated_tolerance(reference_run, spec_file, tmp_path):
    """Another block compiles other vector loops: the digs that never reach a ram's
    force limit agree to the tolerance summary.json states, not to the bit (the
    ones at a limit spread further, which these short digs do not reach)."""
    out = tmp_path / "block16"
    assert main(["montecarlo", "--spec", str(spec_file), "--n", "8", "--chunk", "4", "--block", "16", "--duration",
                 DURATION, "--out", str(out), "--no-progress", "--no-figures", "--devices", "1"]) == 0
    stated = json.loads((out / "summary.json").read_text())["run"]["reproducibility"]
    assert "block" in stated["given_the_same"] and "chunk" in stated["bit_identical_for_any"]
    a, b = _table(reference_run), _table(out)
    assert not a["saturated"].any() and not b["saturated"].any()
    _assert_same(a, b, exact=False)  # rtol 1e-12
    rtol = stated["otherwise_rtol_without_saturation"]
    for k in OUTPUTS:
        if a[k].dtype.kind == "f":
            np.testing.assert_allclose(b[k], a[k], rtol=rtol, atol=0, err_msg=k)


@pytest.mark.parametrize("models", [("alekseeva",), ("alekseeva", "fee", "zelenin")])
def test_every_sampled_name_lands_on_its_tree_paths(models):
    """The engine's mapping from sampled names to tree paths: every non-soil
    parameter has one, every soil property goes to each soil field of its name
    (each member's, in a mixed soil), and only those leaves carry the batch axis."""
    import jax

    from exdyn_jax import koivo1996
    from exdyn_jax.controller import Controller
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.scenario import Scenario, named_gains
    from exdyn_jax.soil import SoilContact
    from exdyn_jax.soil_classes import SOIL_PROPERTIES
    from exdyn_jax.variation import vary
    from montecarlo.engine import PARAMETER_PATHS, DigBatch
    from montecarlo.spec import NON_SOIL_PARAMETERS, SOIL_QUANTITIES

    assert set(PARAMETER_PATHS) == set(NON_SOIL_PARAMETERS)
    machine, plan = koivo1996(), default_dig_plan()
    base = Scenario(machine=machine, soil=None, contact=SoilContact(ground_height=plan.ground_height), plan=plan,
                    controller=Controller(gains=named_gains("paper-acceleration", machine), mass_offset=0.1), duration=0.2)
    names = (*SOIL_QUANTITIES, *NON_SOIL_PARAMETERS)
    batch = DigBatch(base, names, models, np.float64, devices=jax.local_devices()[:1], block=2)
    n = 2
    v = {k: np.full(n, 0.5) for k in names}
    weights = np.tile(np.eye(3)[0], (n, 1))
    changes = batch.changes(v, weights)
    batched, axes = vary(batch.base, changes)
    members = ("alekseeva", "fee", "zelenin") if len(models) > 1 else None
    if members:
        assert changes["soil.weights"] is weights
        assert {"soil.alekseeva.h", "soil.fee.h", "soil.zelenin.h", "soil.fee.phi", "soil.zelenin.blow_count"} <= set(changes)
    else:
        assert {"soil.h", "soil.k_s", "soil.density", "soil.eps"} <= set(changes) and "soil.phi" not in changes
    assert {"plan.cut_depth", "plan.ground_height", "contact.ground_height", "controller.gains.kf",
            "machine.links.inertia_yy"} <= set(changes)
    varied = {path for path, a in _axes_paths(axes) if a == 0}
    assert varied == set(changes)
    # the geometry and everything not sampled stays one shared number
    assert ("soil.fee.V_b" if members else "soil.b") not in varied
    assert "machine.links.length" not in varied and "controller.gains.kd" in varied
    assert all(p.startswith("soil.") for p in changes if p.rpartition(".")[2] in SOIL_PROPERTIES)


def _axes_paths(tree, prefix=""):
    import dataclasses

    if dataclasses.is_dataclass(tree):
        for f in dataclasses.fields(tree):
            if not f.metadata.get("static", False):
                yield from _axes_paths(getattr(tree, f.name), f"{prefix}.{f.name}" if prefix else f.name)
    else:
        yield prefix, tree
