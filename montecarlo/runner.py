"""A whole Monte-Carlo run: draw, simulate chunk by chunk, write, resume, summarise.

:func:`run_montecarlo` is what ``exdyn montecarlo`` calls. The run folder gets
``manifest.json`` first (what was asked), then one file per chunk as each
finishes (:mod:`montecarlo.storage`), then ``samples.csv`` (and
``samples.parquet`` with pyarrow), ``summary.json`` and the figures. Rerun with
``resume=True`` on the same folder and the finished chunks are read back, not
recomputed; the manifest must match what is asked (else an error names the
field that differs).

Several processes: when ``jax.distributed`` is initialised (``exdyn montecarlo
--coordinator ...``), process ``p`` of ``P`` runs chunks ``p, p + P, ...`` on
its own devices, the processes meet at a barrier, and process 0 gathers the
chunk files (a folder all of them see) and writes the summary.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from exdyn_jax.drive_capability import ram_force_limits
from exdyn_jax.io import atomic_write_text
from montecarlo import storage
from exdyn_jax.scenario import Scenario
from montecarlo.engine import DEFAULT_BLOCK, DigBatch, base_for_spec, batch_names, padded
from montecarlo.spec import MonteCarloSpec, Samples, draw_samples, spec_to_dict

VERSION = 4  # 2: the compiled block is part of a run's identity; 3: the stall flags, the rams' cushions; 4: the actuator column, the drive's stall test


class RunError(ValueError):
    """A run folder that does not fit the request (names the field)."""


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What a finished run reports.

    Attributes:
        out: the run folder.
        table: every sample's row ``{column: (n,)}`` (process 0; ``None`` elsewhere).
        summary: the content of ``summary.json`` (process 0).
        chunks_run, chunks_skipped: chunks simulated in this call / found done.
        compile_s: compile time of the batch function, s.
        run_s: wall time of the chunks simulated here (compile apart), s.
        classes: the table by soil class of classes.csv (process 0;
            :func:`montecarlo.summary.class_table`).
        actuators: with more than one actuator drawn, the table by actuator of
            actuators.csv (:func:`montecarlo.summary.actuator_table`), else ``None``.
    """

    out: Path
    table: dict[str, np.ndarray] | None
    summary: dict[str, Any] | None
    chunks_run: int
    chunks_skipped: int
    compile_s: float
    run_s: float
    classes: dict[str, np.ndarray] | None = None
    actuators: dict[str, np.ndarray] | None = None


def _barrier(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def sample_table(samples: Samples, start: int, stop: int) -> dict[str, np.ndarray]:
    """The leading columns of rows ``start:stop``: index, class, model, actuator, sampled values."""
    s = samples.slice(start, stop)
    table: dict[str, np.ndarray] = {
        "sample": np.arange(start, stop, dtype=np.int64),
        "soil_class": np.asarray(s.soil_class, dtype=str),
        "model": np.asarray(s.model, dtype=str),
        "actuator": np.asarray(s.actuator, dtype=str),
    }
    for k, v in s.values.items():
        table[k] = np.asarray(v, dtype=np.float64)
    return table


#: share of the free memory one call of the compiled block may use
MEMORY_SHARE = 0.5
#: what summary.json says about reproducing a run (docs/montecarlo.md; the
#: tolerances are the tested bound and the measured spread, docs/benchmarks.md)
REPRODUCIBILITY = {
    "bit_identical_for_any": ["chunk", "devices", "processes", "resume"],
    "given_the_same": ["seed", "spec", "n", "dtype", "block", "jax version", "cpu vector extensions"],
    "otherwise_rtol_without_saturation": 1e-12,
    "otherwise_with_saturation": "a ram at its force limit makes the dig chaotic under the clip: "
                                 "its figures spread by up to a few per cent",
}


def available_memory(device) -> int | None:
    """Bytes a chunk may use on ``device``'s memory: its limit on an accelerator,
    ``MemAvailable`` of ``/proc/meminfo`` on the host (``None`` if unknown)."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def program_bytes(compiled) -> int:
    """Memory one call of a compiled chunk needs (arguments, outputs, temporaries), bytes."""
    m = compiled.memory_analysis()
    if m is None:
        return 0
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def actuator_limits(base: Scenario) -> dict[str, tuple[float, float]]:
    """``{ram: (push, pull)}``, N: the force limits of the base's actuator (on the
    drive what its pressures give, ``drive_capability.ram_force_limits``, else the
    rams' ``force_push`` / ``force_pull``)."""
    if base.actuator == "hydraulic":
        push, pull = (np.asarray(x) for x in ram_force_limits(base.machine))
    else:
        push, pull = np.asarray(base.machine.rams.force_push), np.asarray(base.machine.rams.force_pull)
    return {r: (float(push[i]), float(pull[i])) for i, r in enumerate(("boom", "arm", "bucket"))}


def _check_manifest(old: Mapping[str, Any], new: Mapping[str, Any], out: Path) -> None:
    for key in sorted(set(old["identity"]) | set(new["identity"])):
        a, b = old["identity"].get(key), new["identity"].get(key)
        if json.dumps(a, sort_keys=True) != json.dumps(b, sort_keys=True):
            raise RunError(
                f"--resume {out}: the run there was made with a different {key} "
                f"({json.dumps(a, sort_keys=True)[:200]} there, {json.dumps(b, sort_keys=True)[:200]} now); "
                f"use another --out or the same options"
            )


def _resumed_format(there: str, requested: str | None, resolved: str, out: Path) -> str:
    """The chunk format of a resumed run: its own unless another is asked for."""
    if requested is None:
        if there == "parquet" and not storage.have_parquet():
            raise RunError(f"--resume {out}: the run there writes Parquet chunks, which need pyarrow (pip install pyarrow)")
        return there
    if resolved != there:
        raise RunError(f"--format {requested}: the run in {out} was made with --format {there} ({resolved} now); "
                       f"resume it with --format {there}, or without --format")
    return resolved


def run_montecarlo(
    base: Scenario,
    spec: MonteCarloSpec,
    n: int,
    out: str | Path,
    *,
    seed: int = 0,
    chunk: int | None = None,
    block: int | None = None,
    dtype=np.float64,
    devices=None,
    resume: bool = False,
    fmt: str | None = None,
    progress: bool = True,
    description: Mapping[str, Any] | None = None,
    figures: bool = True,
    on_chunk: Callable[[int], None] | None = None,
    status: Callable[[str], None] | None = None,
) -> RunResult:
    """Run ``n`` sampled digs, write them to ``out`` chunk by chunk, and summarise them.

    Args:
        base: the base scenario (:class:`exdyn_jax.scenario.Scenario`; see
            :class:`montecarlo.engine.DigBatch` for what each part means there).
        spec: what to sample (:class:`montecarlo.spec.MonteCarloSpec`).
        n: number of samples.
        out: run folder (created).
        seed: sample ``i`` is drawn from ``(seed, i)`` only.
        chunk: samples per chunk file (the unit of resuming and of the
            processes' shares, at most ``n``); it does not change what is
            computed. ``None``: one call, ``block`` times the device count (at
            most ``n``). A resumed run keeps its chunk size.
        block: rows per device of the one compiled call shape. Every sample
            is computed in a call of ``block`` rows per device, wherever its
            chunk starts, so its results are the same to the bit for any
            chunk size, device count, process count or resumption. ``None``:
            ``DEFAULT_BLOCK``, halved while XLA's memory analysis of the
            compiled call does not fit in ``MEMORY_SHARE`` of the free memory
            (a smaller block rounds differently; ``summary.json`` records the
            block). A resumed run keeps its block. A block whose program needs
            more than the free memory is a :class:`RunError` before anything
            is written.
        dtype: ``float64`` or ``float32`` for the simulation.
        devices: local devices to split each call over (default: all).
        resume: continue the run in ``out`` (skipping finished chunks); without
            it an existing run there is an error.
        fmt: chunk files ``"auto"`` (Parquet if pyarrow), ``"parquet"`` or ``"csv"``;
            ``None``: ``"auto"`` for a new run, the run's own format on resume
            (a run started without pyarrow stays CSV once it is installed). A
            given format that differs from the resumed run's is an error.
        progress: show a progress bar (chunks, samples/s, time left).
        description: JSON-able description of the base (machine, gains, plan
            ...), stored in the manifest and compared on resume.
        figures: write the summary figures.
        on_chunk: called with each chunk index once its file is written.
        status: called with a line saying what the run is doing where it waits
            without a progress bar (compiling, writing the summary).
    """
    from montecarlo.host import cpu_info
    from montecarlo.summary import actuator_table, class_table, plot_summary, summarize

    t_start = time.perf_counter()  # the user's clock: compile, runs, files, figures
    first_chunk_s = None
    bases = {a: base_for_spec(base, spec, a) for a in spec.actuators()}  # one program per actuator
    base = next(iter(bases.values()))  # what every actuator shares: the plan's pace and the simulated time
    out = Path(out)
    dtype = np.dtype(dtype)
    if dtype not in (np.float64, np.float32):
        raise ValueError(f"dtype must be float64 or float32, got {dtype}")
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    if chunk is not None and chunk < 1:
        raise ValueError(f"chunk must be at least 1, got {chunk}")
    if block is not None and block < 1:
        raise ValueError(f"block must be at least 1, got {block}")
    devices = list(jax.local_devices() if devices is None else devices)
    ndev = len(devices)
    requested = fmt
    fmt = storage.resolve_format("auto" if fmt is None else fmt)
    pid, pcount = jax.process_index(), jax.process_count()

    def identity(size: int, block: int) -> dict[str, Any]:
        return {
            "version": VERSION,
            "spec": spec_to_dict(spec),
            "n": int(n),
            "seed": int(seed),
            "chunk": int(size),
            "block": int(block),
            "dtype": dtype.name,
            "format": fmt,
            "base": dict(description or {}),
        }

    auto_chunk = auto_block = False
    size = 0
    if pid == 0:  # process 0 owns the folder: it checks it, sizes the chunks and writes the manifest
        try:
            old = storage.read_manifest(out)
        except ValueError as exc:
            raise RunError(f"--out {out}: {exc}; choose another folder") from None
        if old is not None and not resume:
            raise RunError(f"--out {out}: holds a Monte-Carlo run already; pass --resume to continue it or choose another folder")
        if old is None and resume and out.is_dir() and any(out.iterdir()):
            # a run interrupted before its manifest wrote nothing, so a folder with files is another thing
            raise RunError(f"--resume {out}: not a Monte-Carlo run (no {storage.MANIFEST}); check --out")
        if old is not None:  # a resumed run keeps its chunks and its block
            chunk = int(old["identity"]["chunk"]) if chunk is None else chunk
            block = int(old["identity"].get("block", DEFAULT_BLOCK)) if block is None else block
        auto_chunk, auto_block = chunk is None, block is None
        block = DEFAULT_BLOCK if auto_block else int(block)
        size = min(block * ndev if auto_chunk else int(chunk), n)  # a chunk larger than the run is the run
        if old is not None:
            fmt = _resumed_format(old["identity"]["format"], requested, fmt, out)
            _check_manifest(old, {"identity": identity(size, block)}, out)  # before any work
            for stale in (out / "chunks").glob(".chunk-*.tmp"):  # writes cut short by a killed run
                stale.unlink(missing_ok=True)

    samples = draw_samples(spec, n, seed)
    names = tuple(samples.values)
    models = sorted(set(np.asarray(samples.model).tolist()))
    actuator_col = np.asarray(samples.actuator)
    present = [a for a in spec.actuators() if np.any(actuator_col == a)]  # a small run may draw one actuator only

    def compiled_batches(block: int):
        """A batch per actuator drawn, each compiled for ``block`` rows; and the
        most memory any of their programs needs."""
        if status is not None:
            status(f"compiling the batch program{'s' * (len(present) > 1)} ({' and '.join(present)}) for calls of "
                   f"{block} rows per device (slow on a first run, cached afterwards)")
        out_ = {}
        for a in present:
            # the model forms of the whole run, not of this actuator's rows: the program (a single
            # form or the mixed soil) is then the one a run of this actuator alone compiles
            batch = DigBatch(bases[a], batch_names(names, a), models, dtype, devices, block=block)
            out_[a] = batch, batch.compile()
        return out_, max(program_bytes(c) for _, c in out_.values())

    compile_s = 0.0
    if pid == 0:
        t0 = time.perf_counter()
        batches, need = compiled_batches(block)
        budget = available_memory(devices[0])
        while auto_block and budget is not None and block > 1 and need * ndev > MEMORY_SHARE * budget:
            # memory grows with the block: halve it as often as the estimate says, then compile to check
            halvings = max(1, math.ceil(math.log2(need * ndev / (MEMORY_SHARE * budget))))
            block = max(1, block >> halvings)
            batches, need = compiled_batches(block)
        if budget is not None and need * ndev > budget:  # before anything is written
            raise RunError(f"{'--block' if not auto_block else 'a block of'} {block}: needs {need * ndev / 2**30:.3g} GiB on the "
                           f"{ndev} device(s), {budget / 2**30:.3g} GiB are free; "
                           f"{'use a smaller --block, ' if not auto_block else ''}a shorter --duration or a lower --rate")
        if auto_chunk:
            size = min(block * ndev, n)
        compile_s = time.perf_counter() - t0
        storage.write_manifest(out, {"identity": identity(size, block), "n_chunks": int(math.ceil(n / size))})
    _barrier("exdyn-montecarlo-manifest")
    if pid != 0:  # the others take the chunk size, block and format process 0 chose
        taken = storage.read_manifest(out)["identity"]
        size, block, fmt = int(taken["chunk"]), int(taken["block"]), taken["format"]
        t0 = time.perf_counter()
        batches, _ = compiled_batches(block)
        compile_s = time.perf_counter() - t0
    n_chunks = int(math.ceil(n / size))
    # the result columns: every batch's, in order (the drive's after the force model's); a
    # force-model row has none of the drive's and gets NaN there
    outputs = list(dict.fromkeys(k for b, _ in batches.values() for k in b.outputs))

    mine = [c for c in range(n_chunks) if c % pcount == pid]
    done = [c for c in mine if storage.chunk_path(out, c, fmt).exists()]
    todo = [c for c in mine if c not in done]

    run_s = 0.0
    bar = None
    if todo and progress:
        from tqdm.auto import tqdm

        total = sum(min(size, n - c * size) for c in todo)
        bar = tqdm(total=total, unit="dig", desc=f"montecarlo ({len(done)} of {len(mine)} chunks done before)" if done else "montecarlo",
                   dynamic_ncols=True)
    try:
        if todo:
            # the rows of the chunks to run, in order, go through calls of one compiled
            # shape wherever the chunks begin and end; each actuator's rows through its
            # own program, in sample order
            bounds = [(c, c * size, min(n, (c + 1) * size)) for c in todo]
            order = np.concatenate([np.arange(a, b) for _, a, b in bounds])
            offsets = np.cumsum([0] + [b - a for _, a, b in bounds])  # chunk k's rows are order[offsets[k]:offsets[k + 1]]
            queues = {a: np.flatnonzero(actuator_col[order] == a) for a in batches}  # positions in order
            taken = dict.fromkeys(batches, 0)
            results: dict[int, dict[str, np.ndarray]] = {}
            filled = np.zeros(len(bounds), np.int64)  # rows of each chunk computed so far
            k = 0  # the first chunk not written yet
            while k < len(bounds):
                # the next call: of the actuator whose next row comes first, so that the chunks
                # fill, and are written, in order
                a = min((g for g in queues if taken[g] < len(queues[g])), key=lambda g: queues[g][taken[g]])
                batch, _ = batches[a]
                pos = queues[a][taken[a]: taken[a] + batch.rows]
                taken[a] += len(pos)
                idx = order[pos]
                pv, pm = padded({name: np.asarray(samples.values[name])[idx] for name in batch.names},
                                np.asarray(samples.model)[idx], batch.rows)
                t1 = time.perf_counter()
                res = batch.run_call(pv, pm)
                run_s += time.perf_counter() - t1
                chunk_of = np.searchsorted(offsets, pos, side="right") - 1
                for j in np.unique(chunk_of):
                    sel = chunk_of == j
                    c = bounds[j][0]
                    rows_j = offsets[j + 1] - offsets[j]
                    if c not in results:  # NaN where no batch writes: the drive's columns of force-model rows
                        kinds = {key: res[key].dtype if key in res else dtype for key in outputs}
                        results[c] = {key: np.full(rows_j, np.nan, kd) if np.issubdtype(kd, np.floating)
                                      else np.empty(rows_j, kd) for key, kd in kinds.items()}
                    dest = results[c]
                    at = pos[sel] - offsets[j]
                    for key in batch.outputs:
                        dest[key][at] = res[key][: len(pos)][sel]
                    filled[j] += int(sel.sum())
                while k < len(bounds) and filled[k] == offsets[k + 1] - offsets[k]:  # chunks complete after this call
                    c, lo, hi = bounds[k]
                    rows = sample_table(samples, lo, hi)
                    rows.update(results.pop(c))
                    storage.write_table(storage.chunk_path(out, c, fmt), rows)
                    if first_chunk_s is None:
                        first_chunk_s = time.perf_counter() - t_start
                    k += 1
                    if on_chunk is not None:
                        on_chunk(c)
                    if bar is not None:
                        bar.set_postfix_str(f"chunk {k}/{len(todo)}")
                if bar is not None:
                    bar.update(len(idx))
    finally:  # also on Ctrl-C: the bar's line ends before the message that follows
        if bar is not None:
            bar.close()
    _barrier("exdyn-montecarlo-chunks")
    if pid != 0:
        return RunResult(out, None, None, len(todo), len(done), compile_s, run_s)

    if status is not None:
        status("writing the samples, the summary" + (" and the figures" if figures else ""))
    tables = []
    for c in range(n_chunks):
        p = storage.chunk_path(out, c, fmt)
        if not p.exists():
            raise RunError(f"{p}: missing after the run (a process did not finish its chunks)")
        tables.append(storage.read_table(p))
    table = storage.concat_tables(tables)
    storage.write_table(out / "samples.csv", table)
    if storage.have_parquet():
        storage.write_table(out / "samples.parquet", table)

    limits = {a: actuator_limits(b) for a, b in bases.items()}
    stats = summarize(table, sampled=list(names), limits=limits[base.actuator] if len(limits) == 1 else None,
                      limits_by_actuator=limits)
    classes = class_table(table)
    storage.write_table(out / "classes.csv", classes)
    by_actuator = None
    if len(present) > 1:
        by_actuator = actuator_table(table)
        storage.write_table(out / "actuators.csv", by_actuator)
    simulated = sum(min(size, n - c * size) for c in todo)
    run_info = {
        "n": int(n),
        "seed": int(seed),
        "dtype": dtype.name,
        "chunk": int(size),
        "block": int(block),
        "chunks": n_chunks,
        "chunks_run": len(todo),
        "chunks_resumed": len(done),
        "devices": ndev,
        "device_kind": devices[0].device_kind if devices else "",
        "platform": devices[0].platform if devices else "",
        "processes": pcount,
        "format": fmt,
        "steps_per_dig": base.steps,
        "compile_s": compile_s,
        "run_s": run_s,
        "digs_per_s": simulated / run_s if run_s > 0 else None,
        "steps_per_s": simulated * base.steps / run_s if run_s > 0 else None,
        "first_chunk_s": first_chunk_s,
        "cpu": cpu_info(),
        "reproducibility": REPRODUCIBILITY,
        "base": dict(description or {}),
    }
    summary = {"run": run_info, **stats}
    if figures:
        summary["figures"] = [p.name for p in plot_summary(table, out, sampled=list(names))]
    run_info["total_s"] = time.perf_counter() - t_start
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2, allow_nan=False) + "\n")
    return RunResult(out, table, summary, len(todo), len(done), compile_s, run_s, classes, by_actuator)


__all__ = ["RunError", "RunResult", "run_montecarlo", "sample_table"]
