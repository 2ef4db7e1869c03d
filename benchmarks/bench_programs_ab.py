"""Old and new compiled programs timed in one process, interleaved.

Between processes minutes apart this machine's speed drifts by tens of per
cent, more than the differences worth measuring. Here each tree exports its
program (``jax.export``: the 5 s dig's forward run, or the reverse-mode
gradient of its mse with respect to the machine and the gains with the step
checkpointed), and one process compiles all of them with the same XLA flags
and calls them in turn, so that drift hits every program alike.

    PYTHONPATH=OLD_TREE python benchmarks/bench_programs_ab.py export old grad
    PYTHONPATH=.        python benchmarks/bench_programs_ab.py export new grad
    python benchmarks/bench_programs_ab.py time old,new grad --calls 15

The exported programs go to ``--folder`` (default: the system's temporary
folder). Export needs the ``flatbuffers`` package (``pip install flatbuffers``).
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import pickle
import statistics
import tempfile
import time
from pathlib import Path


def export(name: str, what: str, folder: Path) -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax import export as jax_export

    from exdyn_jax.reference import Reference
    from exdyn_jax.scenario import paper_scenario, plan_reference
    from exdyn_jax.simulation import simulate

    scen = paper_scenario()
    ref = plan_reference(scen)
    ref = Reference(*[jnp.asarray(f[:5001]) for f in ref])
    if "options" in inspect.signature(simulate).parameters:  # the trees pass the layout differently
        from exdyn_jax.sim_options import SimOptions

        layout = dict(options=SimOptions(checkpoint=True))
    else:
        layout = dict(checkpoint=True)

    def loss(machine, gains):
        ctrl = dataclasses.replace(scen.controller, gains=gains)
        return simulate(machine, scen.soil, scen.contact, ctrl, ref, record=False, **layout).summary.mse

    inner = jax.grad(loss, argnums=(0, 1)) if what == "grad" else loss
    leaves, treedef = jax.tree_util.tree_flatten((scen.machine, scen.controller.gains))

    def flat(*xs):  # plain arrays in and out: the trees' pytree types differ
        machine, gains = jax.tree_util.tree_unflatten(treedef, list(xs))
        return jax.tree_util.tree_leaves(inner(machine, gains))

    exported = jax_export.export(jax.jit(flat))(*leaves)
    (folder / f"{name}_{what}.bin").write_bytes(exported.serialize())
    (folder / f"{name}_{what}.args").write_bytes(pickle.dumps([jax.device_get(x) for x in leaves]))
    print(f"exported {name} {what} to {folder}")


def time_programs(names: list[str], what: str, folder: Path, calls: int) -> None:
    from exdyn_jax.xla_options import use_fast_compile

    use_fast_compile()  # the exdyn tools' settings, for every program alike
    import jax

    jax.config.update("jax_enable_x64", True)
    from jax import export as jax_export

    programs = {}
    for name in names:
        exported = jax_export.deserialize((folder / f"{name}_{what}.bin").read_bytes())
        args = [jax.numpy.asarray(x) for x in pickle.loads((folder / f"{name}_{what}.args").read_bytes())]
        fn = jax.jit(exported.call)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        print(f"{name}: compile and first call {time.perf_counter() - t0:.2f} s")
        programs[name] = (fn, args)
    times = {name: [] for name in names}
    for _ in range(calls):
        for name, (fn, args) in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[name].append(time.perf_counter() - t0)
    first = names[0]
    base = statistics.median(times[first])
    dev = jax.devices()[0]
    print(f"{what}: float64, batch 1, device {dev.platform}, {calls} calls each, interleaved")
    for name in names:
        med = statistics.median(times[name])
        print(f"  {name:10s} median {med * 1e3:8.2f} ms  min {min(times[name]) * 1e3:8.2f} ms  {name}/{first} {med / base:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("action", choices=("export", "time"))
    ap.add_argument("names", help="export: this tree's name; time: names to compare, comma-separated (the first is the baseline)")
    ap.add_argument("what", choices=("fwd", "grad"))
    ap.add_argument("--folder", type=Path, default=Path(tempfile.gettempdir()) / "exdyn-programs-ab")
    ap.add_argument("--calls", type=int, default=15)
    a = ap.parse_args()
    a.folder.mkdir(parents=True, exist_ok=True)
    if a.action == "export":
        export(a.names, a.what, a.folder)
    else:
        time_programs(a.names.split(","), a.what, a.folder, a.calls)


if __name__ == "__main__":
    main()
