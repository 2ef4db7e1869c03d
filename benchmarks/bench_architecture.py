"""Benchmark: the old tree against the new one, interleaved in one run on one machine.

The architecture issue's acceptance check: every figure of the new code within
10 % of the old one or better (a time at most 1.10 times the old, a rate at
least 0.9 times the old). Measured, each in a fresh Python process (so that no
compiled program, trace or XLA state of one measurement serves another), old
and new in turn (old, new, old, new, ...) for ``--repeats`` rounds:

* ``mc``: the Monte-Carlo batch engine of ``exdyn montecarlo``
  (``montecarlo.engine.DigBatch``), built as ``benchmarks/bench_montecarlo.py``
  builds it in each tree: the paper's closed loop for 1 s digs (1 ms, RK4,
  Alekseeva soil, rams, computed torque + PD), ``k_s`` varied per sample, one
  shared dig plan, batch 4096 in calls of 2048 rows sharded over 2 host
  devices (``jax_num_cpu_devices``), float64 and float32; construction and
  compilation apart from the run (median of a few calls), in controller
  steps per second;
* ``dig``: the paper's 5 s dig (``paper_scenario`` + ``plan_reference`` +
  ``simulate(..., record=False)``), float64: compile time and run time after
  compilation (median of several calls); and, in its own process, the
  reverse-mode gradient of the run's mse with respect to the machine and the
  controller gains with ``checkpoint`` on the step, compile and run;
* ``identify``: ``exdyn identify LOGS --soil dry_sand --method simulation
  --force-noise 0.005 --holdout 0 --no-figures`` on the 60 s benchmark logs
  (made once, by the new tree's ``benchmarks/bench_identify.py`` ``make_data``,
  or taken from ``--logs``): wall time of the command with an empty
  compilation cache (cold) and again with that cache filled (compiled);
* ``tune``: ``exdyn tune`` (the default job), wall time with an empty
  compilation cache;
* ``--tests`` (off by default; CI measures it): ``python -m pytest -q -n 2 -m
  "not slow"`` in each tree, wall time, when the old tree has the ``slow``
  marker.

The command-line jobs run the ``exdyn`` entry point named in each tree's
``pyproject.toml``; the library measurements call the public API. Each
process prints one JSON line of its figures, which this driver reads;
``PYTHONPATH`` picks the tree, and the driver checks that the process really
imported that tree's ``exdyn_jax``. Compilation caches: off for the library
measurements; for the commands a fresh empty folder per tree and round
(``EXDYN_COMPILE_CACHE``). Bytecode goes to one folder outside both trees
(``PYTHONPYCACHEPREFIX``), warmed by importing every module of each tree
before the first whole-process measurement (identify, tune, tests), so that
neither tree is written to and no timed command pays for byte-compiling.

Run (from the new tree's root; the old one from a git worktree)::

    git worktree add /tmp/old <commit>
    python benchmarks/bench_architecture.py --old /tmp/old --new . [--repeats 3]
        [--only mc,dig,identify,tune] [--logs /tmp/idcache2] [--tests] [--json out.json]

``--quick`` shrinks the library measurements (batch 64, 0.2 s digs, fewer
calls, one round; identify and tune skipped unless ``--only`` names them, and
then run in full) for a check that the script works on both trees. Prints the CPU model, the jax version and the device per
measurement, each process's figures as they come, then the table: old
median, new median, new/old, and whether the new figure is within 10 %.
Results: ``docs/benchmarks.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MARK = "BENCH_ARCHITECTURE_JSON "  # prefix of a worker's result line among a command's own output
THIS = Path(__file__).resolve()
GROUPS = ("mc", "dig", "identify", "tune")
TOLERANCE = 0.10

# modules that have held each helper: the new tree moves some of them, and
# the script must run on both trees as they are
FAST_COMPILE = ("exdyn_jax.xla_options:use_fast_compile", "exdyn_jax._xla.compiler:use_fast_compile")
SIMULATE = ("exdyn_jax.simulation:simulate", "exdyn_jax:simulate")
SIM_OPTIONS = ("exdyn_jax:SimOptions", "exdyn_jax.sim_options:SimOptions", "exdyn_jax.simulation:SimOptions")


# ---------------------------------------------------------------------------
# worker side: one measurement in this process, one JSON line out
# ---------------------------------------------------------------------------


def _resolve(candidates):
    """The first of ``module:attribute`` that imports, or None."""
    for spec in candidates:
        module, attr = spec.split(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError):
            continue
    return None


def _fast_compile() -> str:
    """The XLA settings the project's benchmarks and CLI use, before the backend starts."""
    use = _resolve(FAST_COMPILE)
    if use is None:  # reported, so that a tree without the helper is not compared unknowingly
        return "xla defaults (no use_fast_compile found)"
    use()
    return os.environ.get("XLA_FLAGS", "")


def _jax_setup(devices: int = 1):
    import jax

    if devices > 1:  # as bench_montecarlo does: host devices to shard the batch over
        jax.config.update("jax_num_cpu_devices", devices)
    jax.config.update("jax_enable_x64", True)
    return jax


def _describe(jax) -> dict:
    import exdyn_jax

    devs = jax.local_devices()
    return {
        "exdyn_jax": exdyn_jax.__file__,
        "jax": jax.__version__,
        "device": f"{devs[0].platform}:{devs[0].device_kind} x {len(devs)}",
    }


def _median_time(fn, calls: int) -> float:
    """Median wall time of ``calls`` calls of ``fn``, which blocks on its result."""
    runs = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def _mc_inputs(scen, batch: int):
    """The sampled soils of bench_montecarlo: paper density and eps, k_s scaled by U(0.5, 4)."""
    import numpy as np

    from exdyn_jax.soil_classes import SOIL_PROPERTIES

    rng = np.random.default_rng(batch)
    values = {k: np.full(batch, 0.5) for k in SOIL_PROPERTIES}
    values.update(density=np.full(batch, float(scen.soil.density)), eps=np.full(batch, float(scen.soil.eps)),
                  k_s=float(scen.soil.k_s) * rng.uniform(0.5, 4.0, batch))
    return {k: values[k] for k in SOIL_PROPERTIES}, np.full(batch, "alekseeva")


def _mc_runner_blocked(engine, base, names, dtype, devices, batch, chunk, **extra):
    """The engine that compiles one block of rows per device (the new tree):
    ``DigBatch(..., block=)``, ``compile()``, then ``__call__`` splits and pads."""
    block = int(math.ceil(min(chunk, batch) / len(devices)))
    fn = engine.DigBatch(base, names, ("alekseeva",), dtype, devices, block=block, **extra)
    fn.compile()
    return fn


def _mc_runner_sharded(engine, base, names, dtype, devices, batch, chunk, **extra):
    """The engine compiled per chunk size, sharded with shard_map (the old tree):
    ``lower(size).compile()``, then the chunks padded and fed as its bench does."""
    import jax

    size = int(math.ceil(min(chunk, batch) / len(devices)) * len(devices))
    batch_fn = engine.DigBatch(base, names, ("alekseeva",), dtype, devices)
    compiled = batch_fn.lower(size).compile()

    def run(values, models):
        outs = []
        for start in range(0, len(models), size):
            stop = min(len(models), start + size)
            part = {k: a[start:stop] for k, a in values.items()}
            v, w = batch_fn.inputs(*engine.padded(part, models[start:stop], size))
            out = jax.device_get(compiled(v, w))
            outs.append(out["mse"][: stop - start])
        import numpy as np

        return {"mse": np.concatenate(outs)}

    return run


def work_mc(p: dict) -> dict:
    xla = _fast_compile()
    jax = _jax_setup(p["devices"])
    import numpy as np

    from exdyn_jax.scenario import paper_scenario
    from exdyn_jax.soil_classes import SOIL_PROPERTIES
    from montecarlo import engine

    scen = paper_scenario("paper-acceleration")
    devices = jax.local_devices()
    steps = int(round(p["duration"] * scen.rate)) + 1
    soil_defaults = dict(k_p=1.0005, mu=0.1, N=1.0)
    if hasattr(engine, "DigBase"):  # the base of the older engines
        base = engine.DigBase(scen.machine, scen.plan, scen.contact, scen.controller, controller_soil=scen.soil,
                              rate=scen.rate, duration=p["duration"], soil_defaults=soil_defaults)
        extra = {}
    else:  # a Scenario, the soil defaults given to the engine
        base = dataclasses.replace(scen, controller_soil=scen.soil, duration=p["duration"])
        extra = {"soil_defaults": soil_defaults}
    values, models = _mc_inputs(scen, p["batch"])
    # the engine's API changed between the trees: a `block` argument marks the new one
    blocked = "block" in inspect.signature(engine.DigBatch.__init__).parameters
    build = _mc_runner_blocked if blocked else _mc_runner_sharded
    t0 = time.perf_counter()
    fn = build(engine, base, tuple(SOIL_PROPERTIES), np.dtype(p["dtype"]), devices, p["batch"], p["chunk"], **extra)
    compile_s = time.perf_counter() - t0
    out = fn(values, models)  # one untimed call: first-call dispatch and allocation
    assert np.all(np.isfinite(out["mse"])), "non-finite mse in the batch"
    run_s = _median_time(lambda: fn(values, models), p["calls"])
    return {**_describe(jax), "xla_flags": xla, "engine": "block per device" if blocked else "shard_map per chunk",
            "batch": p["batch"], "dtype": p["dtype"], "steps": steps, "compile_s": compile_s, "run_s": run_s,
            "msteps_per_s": p["batch"] * steps / run_s / 1e6}


def _sim_kwargs(simulate, **wanted) -> dict:
    """``simulate``'s keywords for ``wanted`` (``record=False``, ``checkpoint=True``):
    as keywords where its signature has them, else as fields of a ``SimOptions``
    passed as ``options=`` (the new tree may move the switches into one object)."""
    params = inspect.signature(simulate).parameters
    kwargs = {k: v for k, v in wanted.items() if k in params}
    rest = {k: v for k, v in wanted.items() if k not in params}
    if not rest:
        return kwargs
    options = _resolve(SIM_OPTIONS)
    if "options" not in params or options is None:
        raise TypeError(f"simulate takes neither {sorted(rest)} nor options=SimOptions(...)")
    fields = set(inspect.signature(options).parameters)
    missing = sorted(set(rest) - fields)
    if missing:
        raise TypeError(f"SimOptions has no field(s) {missing}")
    kwargs["options"] = options(**rest)
    return kwargs


def _dig_problem(duration: float):
    """The paper's dig, float64, its reference cut to ``duration``."""
    from exdyn_jax.reference import Reference
    from exdyn_jax.scenario import paper_scenario, plan_reference

    scen = paper_scenario("paper-acceleration")
    ref = plan_reference(scen)
    n = int(round(duration * scen.rate))
    ref = Reference(*(a[: n + 1] for a in ref))
    return scen, ref, ref.q.shape[0]


def work_dig(p: dict) -> dict:
    xla = _fast_compile()
    jax = _jax_setup()
    simulate = _resolve(SIMULATE)
    scen, ref, steps = _dig_problem(p["duration"])
    fargs = (scen.machine, scen.soil, scen.contact, scen.controller, ref)
    kw = _sim_kwargs(simulate, record=False)
    t0 = time.perf_counter()
    compiled = simulate.lower(*fargs, **kw).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*fargs))  # first call apart, as bench_dig does
    run_s = _median_time(lambda: jax.block_until_ready(compiled(*fargs)), p["calls"])
    mse = float(compiled(*fargs).summary.mse)
    return {**_describe(jax), "xla_flags": xla, "dtype": "float64", "batch": 1, "steps": steps,
            "compile_s": compile_s, "run_s": run_s, "msteps_per_s": steps / run_s / 1e6, "mse": mse}


def work_dig_gradient(p: dict) -> dict:
    xla = _fast_compile()
    jax = _jax_setup()
    simulate = _resolve(SIMULATE)
    scen, ref, steps = _dig_problem(p["duration"])
    soil, contact, ctrl = scen.soil, scen.contact, scen.controller
    kw = _sim_kwargs(simulate, record=False, checkpoint=True)

    def loss(machine, gains):
        c = dataclasses.replace(ctrl, gains=gains)
        return simulate(machine, soil, contact, c, ref, **kw).summary.mse

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    t0 = time.perf_counter()
    compiled = grad.lower(scen.machine, ctrl.gains).compile()
    compile_s = time.perf_counter() - t0
    gargs = (scen.machine, ctrl.gains)
    jax.block_until_ready(compiled(*gargs))
    run_s = _median_time(lambda: jax.block_until_ready(compiled(*gargs)), p["calls"])
    leaves = len(jax.tree_util.tree_leaves(gargs))
    return {**_describe(jax), "xla_flags": xla, "dtype": "float64", "batch": 1, "steps": steps, "leaves": leaves,
            "simulate_kwargs": sorted(kw), "compile_s": compile_s, "run_s": run_s}


def work_make_logs(p: dict) -> dict:
    """The 60 s identification logs, made by the tree's own bench_identify."""
    _fast_compile()
    jax = _jax_setup()
    sys.path.insert(0, str(Path(p["tree"]) / "benchmarks"))
    from bench_identify import make_data

    paths = make_data(Path(p["cache"]))
    return {**_describe(jax), "paths": [str(x) for x in paths]}


def _entry_point(tree: Path, script: str = "exdyn"):
    """The callable behind ``[project.scripts] <script>`` of ``tree``'s pyproject."""
    import tomllib

    with open(tree / "pyproject.toml", "rb") as fh:
        target = tomllib.load(fh)["project"]["scripts"][script]
    module, attr = target.split(":")
    return getattr(importlib.import_module(module), attr)


def work_cli(p: dict) -> dict:
    """One ``exdyn`` command as the console script runs it: import, then main(argv)."""
    t0 = time.perf_counter()
    main = _entry_point(Path(p["tree"]))
    try:
        rc = main(p["argv"])
    except SystemExit as exc:  # argparse and some commands exit rather than return
        rc = exc.code
    wall = time.perf_counter() - t0
    import exdyn_jax
    import jax

    return {"exdyn_jax": exdyn_jax.__file__, "jax": jax.__version__, "rc": rc if isinstance(rc, int) else 0 if rc is None else 1,
            "in_process_s": wall}


def work_import(p: dict) -> dict:
    """Imports every module of the four packages (and so their dependencies) once,
    so that their bytecode is cached before any timed process starts."""
    import pkgutil

    failed = []
    for name in ("exdyn_jax", "montecarlo", "identification", "tuning"):
        package = importlib.import_module(name)
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{name}."):
            try:
                importlib.import_module(info.name)
            except Exception:  # an optional dependency missing: that module is not timed either
                failed.append(info.name)
    _entry_point(Path(p["tree"]))
    import exdyn_jax

    return {"exdyn_jax": exdyn_jax.__file__, "not_imported": failed}


WORKERS = {"mc": work_mc, "dig": work_dig, "dig-gradient": work_dig_gradient, "make-logs": work_make_logs,
           "cli": work_cli, "import": work_import}


def worker_main(kind: str, params: str) -> None:
    result = WORKERS[kind](json.loads(params))
    sys.stdout.flush()
    print(MARK + json.dumps(result), flush=True)


# ---------------------------------------------------------------------------
# driver side: subprocesses, alternation, table
# ---------------------------------------------------------------------------


@dataclasses.dataclass
class Run:
    """One subprocess's outcome."""

    ok: bool
    wall_s: float
    result: dict
    tail: str = ""


@dataclasses.dataclass(frozen=True)
class Figure:
    """One row of the table: a key of a measurement's result and which way is better."""

    measurement: str
    key: str
    label: str
    unit: str
    higher_is_better: bool = False
    scale: float = 1.0


class Driver:
    def __init__(self, args, trees: dict[str, Path], scratch: Path):
        self.args = args
        self.trees = trees
        self.scratch = scratch
        self.pycache = scratch / "pycache"
        self.results: dict[str, dict[str, list[dict]]] = {}
        self.flags_shown: dict[str, str] = {}
        self.logs: list[str] = []

    def env(self, tree: Path, cache: Path | None) -> dict:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(tree)  # the tree's packages before the editable install
        # bytecode is cached, as an installed exdyn has it, but outside both trees
        env["PYTHONPYCACHEPREFIX"] = str(self.pycache)
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        # JAX's own cache folder would take precedence over EXDYN_COMPILE_CACHE
        for k in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
            env.pop(k, None)
        if cache is None:
            env["EXDYN_COMPILE_CACHE"] = "off"
            env["JAX_ENABLE_COMPILATION_CACHE"] = "false"
        else:
            env["EXDYN_COMPILE_CACHE"] = str(cache)
            env.pop("JAX_ENABLE_COMPILATION_CACHE", None)
        return env

    def spawn(self, cmd: list[str], tree: Path, cache: Path | None = None, cwd: Path | None = None):
        """Runs ``cmd`` for ``tree``: (exit status or None on timeout, wall s, stdout, stdout + stderr tail)."""
        workdir = cwd or Path(tempfile.mkdtemp(prefix="run-", dir=self.scratch))  # a command's stray outputs land here
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=workdir, env=self.env(tree, cache), capture_output=True, text=True,
                                  timeout=self.args.timeout)
        except subprocess.TimeoutExpired:
            return None, time.perf_counter() - t0, "", f"timed out after {self.args.timeout:g} s"
        wall = time.perf_counter() - t0
        return proc.returncode, wall, proc.stdout, (proc.stdout + proc.stderr)[-3000:]

    def worker(self, kind: str, side: str, params: dict, cache: Path | None = None) -> Run:
        """One measurement in a fresh process of ``side``'s tree; its JSON line parsed."""
        tree = self.trees[side]
        cmd = [sys.executable, str(THIS), "--worker", kind, "--params", json.dumps({**params, "tree": str(tree)})]
        rc, wall, stdout, tail = self.spawn(cmd, tree, cache)
        lines = [ln for ln in stdout.splitlines() if ln.startswith(MARK)]
        if rc != 0 or not lines:
            return Run(False, wall, {}, f"exit status {rc}\n{tail}")
        run = Run(True, wall, json.loads(lines[-1][len(MARK):]), tail)
        self.check_tree(run, tree)
        return run

    @staticmethod
    def check_tree(run: Run, tree: Path) -> None:
        """A result from another tree than asked (an install shadowing PYTHONPATH) is no result."""
        where = Path(run.result.get("exdyn_jax", "/")).resolve()
        if tree.resolve() not in where.parents:
            run.ok = False
            run.tail = f"imported exdyn_jax from {where}, not from {tree}"

    def record(self, name: str, side: str, run: Run, show) -> None:
        self.results.setdefault(name, {}).setdefault(side, [])  # a failed one still gets its row
        if not run.ok:
            print(f"  {side:3s} {name}: FAILED\n" + "\n".join("      " + ln for ln in run.tail.splitlines()[-25:]), flush=True)
            return
        run.result["process_wall_s"] = run.wall_s
        self.results[name][side].append(run.result)
        flags = run.result.get("xla_flags")
        if flags is not None and self.flags_shown.get(side) != flags:  # as the project's benchmarks print them
            self.flags_shown[side] = flags
            print(f"  {side:3s} xla_flags={flags!r}")
        print(f"  {side:3s} {name}: {show(run.result)}", flush=True)

    # -- the measurements ------------------------------------------------------

    def warm_imports(self) -> None:
        for side in self.trees:
            run = self.worker("import", side, {})
            state = f"ok, not importable: {run.result['not_imported'] or 'none'}" if run.ok else "FAILED " + run.tail[-500:]
            print(f"bytecode warm-up {side}: {state} ({run.wall_s:.1f} s)", flush=True)

    def mc(self, side: str) -> None:
        a = self.args
        for dtype in ("float64", "float32"):
            params = dict(batch=a.batch, duration=a.mc_duration, dtype=dtype, devices=a.devices, chunk=a.chunk,
                          calls=a.mc_calls)
            run = self.worker("mc", side, params)
            self.record(f"mc-{dtype}", side, run, lambda r: (
                f"batch={r['batch']} dtype={r['dtype']} device={r['device']} steps/dig={r['steps']} ({r['engine']})  "
                f"compile={r['compile_s']:.2f} s  run={r['run_s']:.3f} s  {r['msteps_per_s']:.3f} M steps/s"))

    def dig(self, side: str) -> None:
        a = self.args
        run = self.worker("dig", side, dict(duration=a.dig_duration, calls=a.dig_calls))
        self.record("dig", side, run, lambda r: (
            f"forward dtype={r['dtype']} batch=1 device={r['device']} steps={r['steps']}  compile={r['compile_s']:.2f} s  "
            f"run={r['run_s'] * 1e3:.2f} ms  {r['msteps_per_s']:.3f} M steps/s  mse={r['mse']:.4e}"))
        run = self.worker("dig-gradient", side, dict(duration=a.dig_duration, calls=a.grad_calls))
        self.record("dig-gradient", side, run, lambda r: (
            f"gradient checkpoint=True dtype={r['dtype']} device={r['device']} steps={r['steps']} leaves={r['leaves']} "
            f"(simulate {', '.join(r['simulate_kwargs'])})  compile={r['compile_s']:.2f} s  run={r['run_s'] * 1e3:.2f} ms"))

    def cli(self, name: str, side: str, argv: list[str], cache: Path) -> None:
        run = self.worker("cli", side, dict(argv=argv), cache=cache)
        if run.ok and run.result["rc"] not in self.args.accept_rc.get(name, (0,)):
            run.ok, run.tail = False, f"exdyn exit status {run.result['rc']}\n{run.tail}"
        self.record(name, side, run, lambda r: f"wall={r['process_wall_s']:.2f} s (import + main {r['in_process_s']:.2f} s), exit {r['rc']}")

    def identify(self, side: str) -> None:
        cache = Path(tempfile.mkdtemp(prefix=f"cc-identify-{side}-", dir=self.scratch))  # empty: cold
        for name in ("identify-cold", "identify-compiled"):  # the second finds the first's cache filled
            out = Path(tempfile.mkdtemp(prefix=f"out-{side}-", dir=self.scratch)) / "id"
            argv = ["identify", *self.logs, "--soil", "dry_sand", "--method", "simulation", "--force-noise", "0.005",
                    "--holdout", "0", "--no-figures", "--no-progress", "--out", str(out)]
            self.cli(name, side, argv, cache)

    def tune(self, side: str) -> None:
        cache = Path(tempfile.mkdtemp(prefix=f"cc-tune-{side}-", dir=self.scratch))
        out = Path(tempfile.mkdtemp(prefix=f"out-{side}-", dir=self.scratch)) / "tune"
        self.cli("tune", side, ["tune", "--no-progress", "--out", str(out)], cache)

    def make_logs(self) -> None:
        """The identification logs: --logs if it holds them, else made once by the new tree."""
        folder = Path(self.args.logs) if self.args.logs else self.scratch / "idlogs"
        t0 = time.perf_counter()
        run = self.worker("make-logs", "new", dict(cache=str(folder)))
        if not run.ok:
            raise SystemExit(f"could not make the identification logs:\n{run.tail}")
        self.logs = run.result["paths"]
        print(f"identification logs: {len(self.logs)} in {folder} ({time.perf_counter() - t0:.1f} s to make or find)", flush=True)

    def tests(self, side: str) -> None:
        tree = self.trees[side]
        cmd = [sys.executable, "-m", "pytest", "-q", "-n", "2", "-m", "not slow", "-p", "no:cacheprovider"]
        cache = Path(tempfile.mkdtemp(prefix=f"cc-tests-{side}-", dir=self.scratch))
        rc, wall, _, tail = self.spawn(cmd, tree, cache, cwd=tree)  # pytest needs the tree's rootdir and tests/
        lines = tail.strip().splitlines()
        # a failing test still gives a whole run's wall time; its summary line says so
        run = Run(rc in (0, 1), wall, {"summary": lines[-1] if lines else "", "rc": rc}, tail)
        self.record("tests", side, run, lambda r: f"wall={r['process_wall_s']:.1f} s  exit {r['rc']}  {r['summary']}")


def has_slow_marker(tree: Path) -> bool:
    import tomllib

    with open(tree / "pyproject.toml", "rb") as fh:
        markers = tomllib.load(fh).get("tool", {}).get("pytest", {}).get("ini_options", {}).get("markers", [])
    return any(m.split(":")[0].strip() == "slow" for m in markers)


FIGURES = (
    Figure("mc-float64", "compile_s", "Monte-Carlo float64: compile", "s"),
    Figure("mc-float64", "run_s", "Monte-Carlo float64: run", "s"),
    Figure("mc-float64", "msteps_per_s", "Monte-Carlo float64: rate", "M steps/s", True),
    Figure("mc-float32", "compile_s", "Monte-Carlo float32: compile", "s"),
    Figure("mc-float32", "run_s", "Monte-Carlo float32: run", "s"),
    Figure("mc-float32", "msteps_per_s", "Monte-Carlo float32: rate", "M steps/s", True),
    Figure("dig", "compile_s", "dig float64: compile", "s"),
    Figure("dig", "run_s", "dig float64: run", "ms", scale=1e3),
    Figure("dig", "msteps_per_s", "dig float64: rate", "M steps/s", True),
    Figure("dig-gradient", "compile_s", "gradient, checkpoint: compile", "s"),
    Figure("dig-gradient", "run_s", "gradient, checkpoint: run", "ms", scale=1e3),
    Figure("identify-cold", "process_wall_s", "identify simulation: cold", "s"),
    Figure("identify-compiled", "process_wall_s", "identify simulation: compiled", "s"),
    Figure("tune", "process_wall_s", "tune: cold", "s"),
    Figure("tests", "process_wall_s", "tests -n 2 'not slow'", "s"),
)


def _median(results: list[dict], key: str):
    vals = [r[key] for r in results if key in r]
    return statistics.median(vals) if vals else None


def verdict(old: float, new: float, higher_is_better: bool) -> str:
    if higher_is_better:
        return "yes" if new >= (1 - TOLERANCE) * old else "NO"
    return "yes" if new <= (1 + TOLERANCE) * old else "NO"


def print_table(results: dict, batch: int, dig_duration: float) -> None:
    print(f"\nmedians over the rounds; Monte-Carlo batch {batch}, digs of {dig_duration:g} s; "
          f"within 10 %: time <= 1.10 x old, rate >= 0.90 x old")
    head = f"{'measurement':34s} {'unit':10s} {'old':>10s} {'new':>10s} {'new/old':>8s} {'n':>5s} {'within 10 %':>11s}"
    print(head)
    print("-" * len(head))
    for f in FIGURES:
        sides = results.get(f.measurement, {})
        old, new = _median(sides.get("old", []), f.key), _median(sides.get("new", []), f.key)
        if f.measurement not in results:
            continue
        fmt = lambda v: "failed" if v is None else f"{v * f.scale:10.3f}"  # noqa: E731
        ratio = f"{new / old:8.3f}" if old and new is not None else f"{'-':>8s}"
        ok = verdict(old, new, f.higher_is_better) if old and new is not None else "-"
        n = f"{len(sides.get('old', []))}/{len(sides.get('new', []))}"
        print(f"{f.label:34s} {f.unit:10s} {fmt(old):>10s} {fmt(new):>10s} {ratio} {n:>5s} {ok:>11s}")


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def tree_label(tree: Path) -> str:
    """The tree's commit, and whether its tracked files differ from it (read-only git)."""
    def git(*a):
        return subprocess.run(["git", "--no-optional-locks", "-C", str(tree), *a], capture_output=True, text=True).stdout.strip()

    head = git("rev-parse", "--short", "HEAD") or "no git"
    dirty = git("status", "--porcelain", "--untracked-files=no")
    return f"{tree} ({head}{', uncommitted changes' if dirty else ''})"


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", help="root of the old tree (a git worktree)")
    ap.add_argument("--new", help="root of the new tree")
    ap.add_argument("--repeats", type=int, default=None, help="rounds of old, new (default 3; 1 with --quick)")
    ap.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(GROUPS)}")
    ap.add_argument("--quick", action="store_true", help="batch 64, 0.2 s digs, one round, identify and tune only if named")
    ap.add_argument("--tests", action="store_true", help="also time the fast test tier in each tree (CI measures it)")
    ap.add_argument("--logs", default=None, help="folder of the 60 s identification logs (made there if missing; default: a temporary folder)")
    ap.add_argument("--devices", type=int, default=2, help="host devices of the Monte-Carlo batch")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds one process may take")
    ap.add_argument("--json", default=None, help="write every process's figures here")
    ap.add_argument("--keep", action="store_true", help="keep the scratch folder (outputs, caches)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--params", default="{}", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return args
    if not args.old or not args.new:
        ap.error("--old and --new are required")
    if args.quick:
        args.batch, args.mc_duration, args.dig_duration = 64, 0.2, 0.2
        args.mc_calls, args.dig_calls, args.grad_calls = 2, 2, 1
        args.repeats = args.repeats or 1
        default_groups = ("mc", "dig")
    else:
        args.batch, args.mc_duration, args.dig_duration = 4096, 1.0, 5.0
        args.mc_calls, args.dig_calls, args.grad_calls = 3, 5, 3
        args.repeats = args.repeats or 3
        default_groups = GROUPS
    args.chunk = 2048  # bench_montecarlo's default: calls of 2048 rows, 1024 per device
    groups = tuple(g for g in (args.only.split(",") if args.only else default_groups) if g)
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        ap.error(f"unknown measurement(s) {unknown}; choose from {', '.join(GROUPS)}")
    args.groups = groups
    args.accept_rc = {"tune": (0, 1)}  # 1: spec not met, still a complete tuning run
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.worker:
        worker_main(args.worker, args.params)
        return
    from importlib.metadata import version

    trees = {"old": Path(args.old).resolve(), "new": Path(args.new).resolve()}
    scratch = Path(tempfile.mkdtemp(prefix="bench-architecture-"))
    driver = Driver(args, trees, scratch)
    print(f"cpu: {cpu_model()} ({os.cpu_count()} cores)  jax {version('jax')} jaxlib {version('jaxlib')}  "
          f"python {sys.version.split()[0]}")
    print(f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}")
    for side, tree in trees.items():
        print(f"{side}: {tree_label(tree)}")
    print(f"measurements: {', '.join(args.groups)}{' + tests' if args.tests else ''}; rounds: {args.repeats}; scratch: {scratch}")
    tests = args.tests and has_slow_marker(trees["old"])
    if args.tests and not tests:
        print("--tests: the old tree has no 'slow' marker, so no comparable fast tier: skipped")
    try:
        if {"identify", "tune"} & set(args.groups) or tests:  # only whole-process wall times include imports
            driver.warm_imports()
        if "identify" in args.groups:
            driver.make_logs()
        for rnd in range(args.repeats):
            print(f"round {rnd + 1}/{args.repeats}", flush=True)
            for group in args.groups:
                for side in ("old", "new"):  # in turn, so that a busy minute on the shared machine hits both
                    getattr(driver, group)(side)
            if tests:
                for side in ("old", "new"):
                    driver.tests(side)
        print_table(driver.results, args.batch, args.dig_duration)
        if args.json:
            Path(args.json).write_text(json.dumps(driver.results, indent=1))
    finally:
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
