"""The ``exdyn`` command: its top-level parser, the choice of verb, and Ctrl-C.

Each verb is a module of this package (``dig``, ``tune``, ``montecarlo``,
``identify``, ``excite``, ``import_logs``) with ``add_parser(verbs, ...)``,
which adds its sub-parser, and ``run(args)``, which runs it and returns the
exit status. Ctrl-C ends every verb with one line saying what was kept and how
to go on, and exit status 130.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from exdyn_jax.cli import dig, excite, identify, import_logs, montecarlo, tune
from exdyn_jax.cli.common import Formatter, Parser, non_negative, positive, positive_int

__all__ = ["VERBS", "build_parser", "main"]

#: each verb's module, in the order ``exdyn --help`` lists them
VERBS = {"dig": dig, "tune": tune, "montecarlo": montecarlo, "identify": identify, "excite": excite, "import": import_logs}


def build_parser() -> argparse.ArgumentParser:
    """The ``exdyn`` argument parser."""
    parser = Parser(
        prog="exdyn",
        description="Differentiable simulator of a hydraulic excavator digging soil (Koivo et al. 1996).",
        epilog="Run 'exdyn dig' for the paper's experiment, 'exdyn tune' to tune the gains, 'exdyn montecarlo' for many digs over sampled soils; 'exdyn VERB --help' lists the options. Compiled programs are cached in ~/.cache/exdyn-jax/xla (EXDYN_COMPILE_CACHE=DIR moves it, =off turns it off). XLA:CPU starts with settings that compile faster (EXDYN_FAST_COMPILE=off keeps its defaults).",
        formatter_class=Formatter,
    )
    from exdyn_jax import __version__

    parser.add_argument("--version", action="version", version=f"exdyn-jax {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", title="verbs", parser_class=Parser)
    for module in VERBS.values():
        module.add_parser(verbs, Formatter, positive, non_negative, positive_int)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``exdyn`` console script; returns the exit status.

    Called without ``argv`` (the console script, ``python -m exdyn_jax.cli``),
    it owns the process: after Ctrl-C it ends it at once with status 130."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    if args.verb is None:
        parser.print_help(sys.stderr)
        print("\nexdyn: error: choose a verb (dig, tune, montecarlo, identify, excite, import)", file=sys.stderr)
        return 2
    unraisable_hook = sys.unraisablehook
    sys.unraisablehook = _keep_ctrl_c
    try:
        return _run_verb(args)
    except KeyboardInterrupt:  # Ctrl-C: one line on what was kept and how to go on, not JAX's traceback
        if args.verb == "montecarlo":
            message = montecarlo.interrupted(args, sys.argv[1:] if argv is None else list(argv))
        else:  # these verbs write their outputs all at once at the end (common.write_outputs)
            message = f"interrupted; nothing was written to {args.out}"
        print(f"exdyn {args.verb}: {message}", file=sys.stderr)
        if argv is None:
            # a compilation that Ctrl-C cut short goes on in XLA's threads and
            # crashes the interpreter's shutdown; every output is already whole
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130  # the shell's status for a command ended by SIGINT
    finally:
        sys.unraisablehook = unraisable_hook


def _keep_ctrl_c(unraisable) -> None:
    """A Ctrl-C that lands in a callback whose exceptions Python ignores (JAX's
    garbage-collection callback) would be printed and lost, and the run go on:
    deliver it again, to be raised where the run is."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt):
        import signal
        import threading

        # from another thread and a moment later: a signal raised here would be
        # handled inside this hook, whose exceptions are ignored too
        threading.Timer(0.01, os.kill, (os.getpid(), signal.SIGINT)).start()
    else:
        sys.__unraisablehook__(unraisable)


def _run_verb(args) -> int:
    # XLA:CPU's older kernel emitters compile our many small kernels faster at
    # the same run time, and a command's user waits on the compile
    # (EXDYN_FAST_COMPILE=off; docs/benchmarks.md, "XLA:CPU options"); read
    # when the backend starts
    from exdyn_jax.xla_options import use_fast_compile

    use_fast_compile()
    # compiled programs are kept on disk, so that a second run with the same
    # shapes starts in a fraction of the compile time (EXDYN_COMPILE_CACHE=off)
    from exdyn_jax.compile_cache import enable_compile_cache

    enable_compile_cache()
    return VERBS[args.verb].run(args)
