"""What a user meets on the command line of `exdyn montecarlo` and `exdyn tune`:
one-line errors with exit status 2 before any work, Ctrl-C ending every verb with
one line and exit status 130, progress while programs compile, and the help texts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TEST_XLA_FLAGS

from exdyn_jax.cli import main

VERBS = ("dig", "tune", "montecarlo", "identify", "excite")


@pytest.mark.parametrize("verb", ["", *VERBS])
def test_help_shows_no_doubled_percent(verb, capsys):
    # argparse formats help strings with %, but not descriptions: a "%%" there is shown as it is
    assert main([*filter(None, [verb]), "--help"]) == 0
    text = capsys.readouterr().out
    assert "usage:" in text and "%%" not in text


@pytest.mark.parametrize(
    "argv, message",
    [
        (["montecarlo", "--n", "2.5"], "argument --n: must be an integer, got '2.5'"),
        (["montecarlo", "--chunk", "1e3"], "argument --chunk: must be an integer, got '1e3'"),
        (["montecarlo", "--seed", "1.5"], "argument --seed: must be an integer, got '1.5'"),
        (["montecarlo", "--seed", "-1"], "argument --seed: must be an integer in [0, 2^64), got -1"),
        (["montecarlo", "--seed", str(2**64)], "argument --seed: must be an integer in [0, 2^64)"),
        (["montecarlo", "--process-id", "-1"], "argument --process-id: must be a non-negative integer, got -1"),
        (["montecarlo", "--n", "x"], "argument --n: must be an integer, got 'x'"),
        (["montecarlo", "--duration", "x"], "argument --duration: not a number: 'x'"),
        (["tune", "--iterations", "2.5"], "argument --iterations: must be an integer, got '2.5'"),
        (["dig", "--substeps", "0.5"], "argument --substeps: must be an integer, got '0.5'"),
    ],
)
def test_option_types_say_what_they_want(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "files, message",
    [
        ({"manifest.json": "{"}, "manifest.json: not a Monte-Carlo run manifest (Expecting property name"),
        ({"manifest.json": '{"n_chunks": 2}'}, "manifest.json: not a Monte-Carlo run manifest (it needs identity.n"),
        ({"notes.txt": "mine"}, "not a Monte-Carlo run (no manifest.json)"),
    ],
)
def test_resume_of_a_folder_that_is_not_a_run(tmp_path, capsys, files, message):
    out = tmp_path / "run"
    out.mkdir()
    for name, text in files.items():
        (out / name).write_text(text)
    assert main(["montecarlo", "--n", "2", "--duration", "0.1", "--no-progress", "--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("exdyn montecarlo: error: ") and err.count("\n") == 1 and message in err, err
    assert sorted(p.name for p in out.iterdir()) == sorted(files)


# a small tuning run: the nominal steps of one pose in free air, one iteration
SMALL_TUNE = ["tune", "--set", "small-signal", "--no-progress", "--settling", "0.01", "--robust-settling", "0.012", "--horizon", "0.05",
              "--mass-offsets", "0.1", "--payload", "0", "--soil-depth", "0", "--iterations", "1", "--compare", "none",
              "--no-dig-check"]


@pytest.mark.slow
@pytest.mark.parametrize("existing", [False, True])
def test_ctrl_c_while_tune_writes_leaves_the_folder_as_it_was(tmp_path, capsys, monkeypatch, existing):
    import tuning.plotting

    out = tmp_path / "tune"
    if existing:
        out.mkdir()
        (out / "gains.toml").write_text("old")

    def interrupted_plot(*args, **kwargs):
        path = args[-1]
        path.write_bytes(b"half a PNG")  # the figure half written when Ctrl-C comes
        raise KeyboardInterrupt

    monkeypatch.setattr(tuning.plotting, "plot_step_responses", interrupted_plot)
    assert main([*SMALL_TUNE, "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == f"exdyn tune: interrupted; nothing was written to {out}"
    assert sorted(p.name for p in tmp_path.iterdir()) == (["tune"] if existing else [])  # no temporary folder left
    if existing:
        assert [p.name for p in out.iterdir()] == ["gains.toml"] and (out / "gains.toml").read_text() == "old"


#: `python -m exdyn_jax.cli` with Python's Ctrl-C handler in place even where SIGINT is
#: inherited ignored (a child of a background job), in which case Python leaves it so
CLI_WITH_CTRL_C = ["-c", "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                         "runpy.run_module('exdyn_jax.cli', run_name='__main__', alter_sys=True)"]


@pytest.mark.slow
def test_ctrl_c_while_tune_compiles_ends_with_one_line(tmp_path):
    """SIGINT to `exdyn tune` while XLA compiles: the one line and status 130, not a
    crash of the interpreter's shutdown under the compilation that goes on."""
    out = tmp_path / "tune"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(TEST_XLA_FLAGS), EXDYN_COMPILE_CACHE="off")
    p = subprocess.Popen([sys.executable, *CLI_WITH_CTRL_C, *SMALL_TUNE, "--out", str(out)], cwd=Path(__file__).parents[1],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = p.stderr.readline()
    assert first.startswith("exdyn tune: compiling the simulation of the 9 step experiments"), first + p.communicate()[1]
    time.sleep(1.0)  # into the compilation
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 130, first + err
    assert err.splitlines() == [f"exdyn tune: interrupted; nothing was written to {out}"]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, message",
    [
        (["montecarlo", "--mass-offset", "inf"], "--mass-offset inf: must be a finite number greater than -1"),
        (["montecarlo", "--mass-offset", "nan"], "--mass-offset nan: must be a finite number greater than -1"),
        (["montecarlo", "--duration", "1e-6"], "--duration 1e-06: the dig of 1e-06 s is shorter than one control period (0.001 s"),
        (["montecarlo", "--rate", "1e-3"], "--rate 0.001: the dig of 5 s is shorter than one control period (1000 s at 0.001 Hz)"),
        (["tune", "--rate", "50"], "--rate 50: the settling time --settling 0.1 s spans 5 control periods; the metrics need at least 10"),
    ],
)
def test_boundary_values_are_one_line_errors_before_any_work(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([*argv, "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"exdyn {argv[0]}: error: ") and err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_tune_start_with_a_zero_gain_is_one_line(tmp_path, capsys):
    start = tmp_path / "start.toml"
    start.write_text('[gains]\nspace = "acceleration"\nkp = [0, 2, 3]\nkd = [1, 2, 3]\nkf = [0, 0, 0]\n')
    out = tmp_path / "tune"
    assert main([*SMALL_TUNE, "--start", str(start), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == f"exdyn tune: error: --start {start}: kp[0] = 0; the tuner starts from positive Kp and Kd\n"
    assert not out.exists()


def test_tune_out_of_memory_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import jax

    import tuning.tuner

    def out_of_memory(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 108876120864 bytes.")

    monkeypatch.setattr(tuning.tuner, "tune", out_of_memory)
    out = tmp_path / "tune"
    assert main([*SMALL_TUNE, "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[-1] == ("exdyn tune: error: out of memory simulating 9 experiments of 51 steps (--horizon x --rate) with "
                       "their derivatives; lower --rate or --horizon, or use fewer experiments")
    assert not out.exists()


@pytest.mark.slow
def test_ctrl_c_inside_a_garbage_collection_callback_is_not_lost(tmp_path, capsys, monkeypatch):
    """Python ignores (prints) an exception raised in a gc callback, where JAX has one:
    a Ctrl-C landing there must still end the run."""
    import gc

    from exdyn_jax.cli import montecarlo as montecarlo_verb

    def callback(phase, info):
        if phase == "start":
            gc.callbacks.remove(callback)
            raise KeyboardInterrupt

    finished = []

    def run(args):
        gc.callbacks.append(callback)
        gc.collect()
        time.sleep(60)  # the run going on, long enough that only a delivered Ctrl-C ends it early
        finished.append(True)
        return 0

    monkeypatch.setattr(montecarlo_verb, "run", run)
    # Python's Ctrl-C handler, as in a terminal, even where the test process
    # inherited SIGINT ignored (started from a background job)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    out = tmp_path / "mc"
    try:
        status = main(["montecarlo", "--out", str(out)])
    finally:
        signal.signal(signal.SIGINT, previous)
    assert status == 130
    assert not finished
    err = capsys.readouterr().err
    assert err.splitlines() == [f"exdyn montecarlo: interrupted before the first chunk; nothing was written to {out}; "
                                f"run again with: exdyn montecarlo --out {out}"]


def test_montecarlo_out_of_memory_is_one_line(tmp_path, capsys, monkeypatch):
    import jax

    import exdyn_jax.reference

    def out_of_memory(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 124000000904 bytes.")

    monkeypatch.setattr(exdyn_jax.reference, "sample_reference", out_of_memory)  # the base plan's check
    out = tmp_path / "mc"
    assert main(["montecarlo", "--n", "2", "--rate", "1e8", "--no-progress", "--out", str(out)]) == 2
    assert capsys.readouterr().err == ("exdyn montecarlo: error: out of memory with digs of the plan's duration at --rate "
                                       "1e+08 Hz; lower --rate, --duration or --block\n")
    assert not out.exists()
