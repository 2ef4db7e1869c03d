"""What a user meets on the command line of `exdyn montecarlo` and `exdyn tune`:
one-line errors with exit status 2 before any work, Ctrl-C ending every verb with
one line and exit status 130, progress while programs compile, and the help texts."""

from __future__ import annotations

import pytest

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
