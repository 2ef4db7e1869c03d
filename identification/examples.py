"""Synthetic recorded digs with a known truth: for tests, the benchmark, the
notebook and the example logs shipped with the package.

A *truth* is a machine perturbed from a nominal one (every inertial and friction
constant scaled by its own factor) and an Alekseeva soil; :func:`record_digs`
digs with it as ``exdyn dig --record`` does (the same code,
:mod:`exdyn_jax.dig_run`), once per cut depth, so that each log is a plain
recorded-dig folder:
``record.csv`` + ``record.json`` (the noisy sensor log), ``true_machine.toml``
and ``true_soil.toml`` (the truth the fit should find).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from exdyn_jax.machine import Machine, machine_from_dict, machine_to_dict
from exdyn_jax.soil import AlekseevaSoil

__all__ = [
    "PERTURBED_FIELDS",
    "EXAMPLE_DIR",
    "EXAMPLE_DEPTHS",
    "EXCITATION_PATH",
    "perturbed_machine",
    "example_soil",
    "record_digs",
    "excitation_waypoints",
    "make_example",
    "EXAMPLE_NAMES",
    "example_logs",
]


# what a perturbation scales: (section, field) of the machine's TOML layout
PERTURBED_FIELDS = (
    ("links", "mass"),
    ("links", "com_distance"),
    ("links", "com_angle"),
    ("links", "inertia_zz"),
    ("friction", "viscous"),
    ("friction", "coulomb"),
)

EXAMPLE_DIR = Path(__file__).parent / "data" / "example"
"""The shipped example: one perturbed machine following a designed exciting
trajectory in free air (10 s), then digging three times in one sandy loam at
cut depths 0.3, 0.4 and 0.5 m; controller at 1 kHz, logs at 200 Hz,
0.1 mrad encoder noise, 0.5 % pressure noise (made by
``python -m identification.examples``)."""

EXAMPLE_DEPTHS = (0.3, 0.4, 0.5)

EXCITATION_PATH = Path(__file__).parent / "data" / "koivo1996_excitation_path.csv"
"""A designed exciting trajectory of koivo1996 as an edge path (``t, x, z,
phi``, 10 s at 100 Hz) for ``exdyn dig --soil none --waypoints``: what
``excitation_waypoints(path, koivo1996())`` writes (the design's defaults),
kept so that tests and users can record an excitation without designing one."""


def perturbed_machine(machine: Machine, *, seed: int = 1, low: float = 0.8, high: float = 1.25) -> Machine:
    """``machine`` with every entry of :data:`PERTURBED_FIELDS` multiplied by
    its own factor drawn uniformly from ``[low, high]`` (NumPy generator
    ``seed``). The out-of-plane inertias follow ``inertia_zz`` (they do not
    reach the planar dynamics). Raises ``ValueError`` on a bad range."""
    if not (0 < low <= high):
        raise ValueError(f"perturbed_machine: need 0 < low <= high, got low={low}, high={high}")
    rng = np.random.default_rng(seed)
    data = machine_to_dict(machine)
    for section, field in PERTURBED_FIELDS:
        data[section][field] = [float(v) * float(rng.uniform(low, high)) for v in data[section][field]]
    old_zz = np.asarray(machine_to_dict(machine)["links"]["inertia_zz"])
    new_zz = np.asarray(data["links"]["inertia_zz"])
    for field in ("inertia_xx", "inertia_yy"):
        data["links"][field] = (np.asarray(data["links"][field]) * new_zz / old_zz).tolist()
    data["name"] = f"{machine.name}-perturbed-{seed}"
    return machine_from_dict(data, source="(perturbed machine)")


def example_soil(*, preset: str = "sandy_loam", depth: float = 0.5, normal_load: float = 8000.0) -> AlekseevaSoil:
    """An Alekseeva soil of class ``preset`` with slice depth ``h = depth`` (m).

    ``N`` (N) is set to ``normal_load`` so that the friction term ``k_p mu N``
    of eq. (86) is large enough to be measured (the classes' ``N = 1 N`` makes
    it negligible: about 0.1 N against tens of kN).
    """
    from exdyn_jax.soil_classes import soil_preset

    soil = soil_preset(preset, "alekseeva")
    return dataclasses.replace(soil, h=np.float64(depth), N=np.float64(normal_load))


def record_digs(
    out_dir: str | os.PathLike,
    machine: Machine,
    soils: Sequence[AlekseevaSoil | None],
    *,
    waypoints: Sequence[str | os.PathLike | None] | None = None,
    record_rate: float = 200.0,
    encoder_noise: float = 1e-4,
    pressure_noise: float = 0.005,
    rate: float = 1000.0,
    substeps: int = 1,
    duration: float | None = None,
    seed: int = 0,
    names: Sequence[str] | None = None,
    keep_figures: bool = False,
) -> list[Path]:
    """Dig once per soil with ``machine`` as ``exdyn dig --record`` does
    (:mod:`exdyn_jax.dig_run`: the same run and the same files).

    Args:
        out_dir: folder; dig ``i`` goes to ``out_dir/names[i]`` (default
            ``dig{i}``).
        machine: the true machine (written as ``true_machine.toml``).
        soils: one Alekseeva soil per dig (its ``h`` sets the cut depth of the
            built-in plan), or None for a run in free air.
        waypoints: per dig, an edge-path CSV (as ``exdyn dig --waypoints``
            reads) to follow instead of the plan, or None.
        record_rate: sensor-log rate, Hz (must divide ``rate``).
        encoder_noise: joint-angle noise, rad. pressure_noise: relative.
        rate: controller rate, Hz; the ram forces are held over each control
            period, so only a log at this rate holds every force the plant saw.
        substeps: RK4 steps per control period.
        duration: simulated time per dig, s (default: the plan's).
        seed: noise seed of dig 0; dig ``i`` uses ``seed + i``.
        keep_figures: keep the dig's PNG figures and run log.

    The logs are the bytes that ``exdyn dig --record`` with the same settings
    writes in a process with the same XLA settings (XLA reads them once, when
    JAX starts its backend: the command calls
    :func:`exdyn_jax.xla_options.use_fast_compile` first, and
    :func:`make_example` designs the excitation before any dig, so the shipped
    example was made with XLA's defaults). Unlike the command, it passes the
    numbers on unrounded and prints nothing.

    Returns:
        The paths of the ``record.csv`` files, in order.

    Raises:
        RuntimeError: a dig diverged.
        ReachError, TrajectoryError: a planned path the machine cannot follow.
    """
    from exdyn_jax.dig_run import SensorLog, default_dig, dig_summary, float64, summary_document, write_dig
    from exdyn_jax.io import write_folder
    from exdyn_jax.reference import load_path_csv
    from exdyn_jax.scenario import run_scenario

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [f"dig{i}" for i in range(len(soils))] if names is None else list(names)
    if len(names) != len(soils):
        raise ValueError(f"record_digs: {len(names)} names for {len(soils)} soils")
    paths = []
    waypoints = [None] * len(soils) if waypoints is None else list(waypoints)
    for i, (name, soil) in enumerate(zip(names, soils)):
        record = SensorLog(rate=record_rate, encoder_noise=encoder_noise, pressure_noise=pressure_noise, seed=seed + i)
        d = out / name
        with float64():  # as exdyn dig: planning, the run and the sensor log's arithmetic in float64
            path = load_path_csv(waypoints[i]) if waypoints[i] is not None else None
            run = default_dig(machine, soil, path=path, rate=rate, substeps=substeps, duration=duration,
                              machine_label=machine.name, soil_label=f"{name} soil", record=record)
            run.options["out"] = str(d)
            ref, result, timing = run_scenario(run.scenario, reference=run.reference)
            summary = dig_summary(run, result)
            if summary["diverged"]:
                raise RuntimeError(f"record_digs: dig {name} diverged at t = {summary['divergence_time_s']:.4f} s")
            doc = summary_document(run, summary, timing)
            # each dig's own folder, replaced when this is run again (regenerating the example)
            write_folder(d, lambda tmp: write_dig(tmp, run, ref, result, doc, record=record))
        if not keep_figures:
            for p in d.iterdir():
                if p.suffix == ".png" or p.name in ("dig.csv", "dig.json", "gains.toml", "summary.json"):
                    p.unlink()
        paths.append(d / "record.csv")
    return paths


def excitation_waypoints(path: str | os.PathLike, machine: Machine, *, duration: float = 10.0, seed: int = 0, **options) -> Path:
    """Design an exciting trajectory for ``machine``
    (:func:`identification.design.design_excitation`) and write its edge path
    (``t, x, z, phi``) to ``path`` for ``exdyn dig --waypoints``."""
    from exdyn_jax.io import atomic_write_text
    from identification.design import design_excitation, edge_path

    design = design_excitation(machine, duration=duration, seed=seed, **options)
    rows = "\n".join(",".join(repr(float(v)) for v in row) for row in edge_path(design))
    atomic_write_text(path, "t,x,z,phi\n" + rows + "\n")
    return Path(path)


def make_example(out_dir: str | os.PathLike = EXAMPLE_DIR) -> list[Path]:
    """Write the shipped example logs (see :data:`EXAMPLE_DIR`): the designed
    excitation of the nominal machine followed in free air, then the digs."""
    from exdyn_jax.machine import koivo1996

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth = perturbed_machine(koivo1996(), seed=1)
    path = excitation_waypoints(out / ".excitation_path.csv", koivo1996())
    soils = [None] + [example_soil(depth=h) for h in EXAMPLE_DEPTHS]
    try:
        return record_digs(out, truth, soils, names=EXAMPLE_NAMES, seed=11, waypoints=[path] + [None] * len(EXAMPLE_DEPTHS))
    finally:
        path.unlink(missing_ok=True)


EXAMPLE_NAMES = ("excitation",) + tuple(f"dig_h{round(100 * h)}" for h in EXAMPLE_DEPTHS)


def example_logs() -> list[Path]:
    """The ``record.csv`` paths of the shipped example: the free-air excitation,
    then the digs in depth order."""
    return [EXAMPLE_DIR / name / "record.csv" for name in EXAMPLE_NAMES]


if __name__ == "__main__":
    for p in make_example():
        print(p)
