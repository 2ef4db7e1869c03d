"""One closed-loop dig as ``exdyn dig`` runs it, and the files it writes.

The ``dig`` verb (:mod:`exdyn_jax.cli.dig`) checks its options and builds a
:class:`DigRun` from them; :func:`identification.examples.record_digs` builds
one from a machine and a soil given as objects (:func:`default_dig`). Both
simulate it with :func:`exdyn_jax.scenario.run_scenario` and write its outputs
with :func:`write_dig`: the figures, the run log ``dig.csv`` in the
recorded-dig format, ``gains.toml``, ``summary.json`` and, with a
:class:`SensorLog`, the noisy sensor log ``record.csv`` with the true machine
and soil beside it. A log written either way is the same file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path
from typing import Any

__all__ = [
    "DigRun",
    "SensorLog",
    "PAPER_EXPERIMENT_DOC",
    "RUN_LOG_EXTRAS",
    "RUN_LOG_DRIVE_EXTRAS",
    "float64",
    "cast_scenario",
    "default_dig",
    "gains_reading",
    "dig_summary",
    "summary_document",
    "cut_geometry",
    "run_log_columns",
    "write_dig",
]

PAPER_EXPERIMENT_DOC = "docs/paper-experiment.md"

#: the run log's columns beyond the recorded-dig format's own (its sidecar's ``extra_columns``)
RUN_LOG_EXTRAS = {
    "theta2_ref, theta3_ref, theta4_ref": "desired joint angles, rad",
    "x_edge, z_edge": "bucket-edge position, m",
    "x_edge_ref, z_edge_ref": "desired bucket-edge position, m",
    "F_boom_cmd, F_arm_cmd, F_bucket_cmd": "commanded ram forces before clipping, N",
    "fill": "bucket fill V_s / V_b",
    "cut_length": "cut length sum(dx) of eq. (86), the soil state, m",
}

#: the run log's further columns on the hydraulic drive (the pressures are the format's own)
RUN_LOG_DRIVE_EXTRAS = {
    "u_cmd_boom, u_cmd_arm, u_cmd_bucket": "spool commands after the valve's clip, dimensionless",
    "u_boom, u_arm, u_bucket": "spool positions, dimensionless (positive extends)",
}


@dataclasses.dataclass
class DigRun:
    """A dig ready to simulate, with what its outputs say about it.

    Attributes:
        scenario: the :class:`~exdyn_jax.scenario.Scenario`.
        reference: its joint-space reference (checked against the limits).
        machine_np: the machine as loaded (float64 NumPy), for saving.
        machine_is_preset: the machine is a preset, named in the logs as such
            (else the logs refer to the ``true_machine.toml`` written beside them).
        soil_label, gains_label: how the soil and the gains were given.
        substeps, dt: RK4 steps per control period and the step, s.
        options: the run's settings, as ``summary.json`` records them.
        warnings: notices to print and record.
    """

    scenario: Any
    reference: Any
    machine_np: Any
    machine_is_preset: bool
    soil_label: str
    gains_label: str
    substeps: int
    dt: float
    options: dict[str, Any]
    warnings: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass(frozen=True)
class SensorLog:
    """The noisy sensor log of a dig (``exdyn dig --record``).

    Attributes:
        rate: sample rate, Hz; must divide the controller rate.
        encoder_noise: standard deviation of the joint-angle noise, rad.
        encoder_resolution: quantisation step of the angles, rad (0: none).
        pressure_noise: relative standard deviation of the chamber pressures.
        seed: seed of the noise.
    """

    rate: float = 200.0
    encoder_noise: float = 1e-4
    encoder_resolution: float = 0.0
    pressure_noise: float = 0.005
    seed: int = 0


@contextlib.contextmanager
def float64(enabled: bool = True):
    """JAX's float64 switched to ``enabled`` for a run, and back after: a dig in
    float64 leaves the caller's setting (a notebook's, a test's) as it was."""
    import jax

    prev = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", enabled)
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", prev)


def cast_scenario(scenario, dtype):
    """Every floating leaf of the scenario cast to ``dtype`` (the scenario is one
    pytree: integer and bool leaves and the static run options are kept)."""
    import jax
    import numpy as np

    def cast(x):
        return np.asarray(x, dtype) if np.issubdtype(np.asarray(x).dtype, np.floating) else x

    return jax.tree_util.tree_map(cast, scenario)


def default_dig(machine, soil, *, path=None, rate: float = 1000.0, substeps: int = 1, duration: float | None = None,
                machine_label: str = "(machine)", soil_label: str = "(soil)", record: SensorLog | None = None) -> DigRun:
    """The dig ``exdyn dig`` runs for a machine and a soil given as files,
    from the objects themselves: the built-in plan for ``soil`` (``None``:
    free air) or the edge path ``path`` (:func:`exdyn_jax.reference.load_path_csv`),
    the paper's gains read as computed-torque gains, +10 % mass offset, float64.

    The machine and soil take the same float64 values as when read back from
    the files ``exdyn dig`` would be given (the files' layout holds every
    float exactly). ``machine_label`` and ``soil_label`` name them in the
    logs' notes and ``options``. Raises the planner's errors
    (:class:`~exdyn_jax.kinematics.ReachError`,
    :class:`~exdyn_jax.reference.TrajectoryError`)."""
    import numpy as np

    from exdyn_jax.config_io import soil_from_dict, soil_to_dict
    from exdyn_jax.controller import Controller
    from exdyn_jax.machine import machine_from_dict, machine_to_dict
    from exdyn_jax.reference import default_dig_plan
    from exdyn_jax.scenario import Scenario, named_gains, plan_reference
    from exdyn_jax.soil import SoilContact

    machine = machine_from_dict(machine_to_dict(machine), source=machine_label)
    if soil is not None:
        cfg = soil_from_dict(soil_to_dict(soil), source=soil_label)
        soil = cfg.soil
    plan = default_dig_plan(soil)
    contact = cfg.make_contact(plan.ground_height) if soil is not None else SoilContact(ground_height=plan.ground_height)
    gains_label, mass_offset = "paper-acceleration", 0.1
    scenario = Scenario(
        machine=machine, soil=soil, contact=contact, plan=plan,
        controller=Controller(gains=named_gains(gains_label, machine), mass_offset=mass_offset),
        path=path, rate=float(rate), substeps=int(substeps), duration=duration,
    )
    reference = plan_reference(scenario)
    dt = 1.0 / rate / substeps
    record = SensorLog() if record is None else record
    options = {
        "machine": machine_label, "soil": soil_label if soil is not None else "none", "gains": gains_label, "kf": None,
        "mass_offset": mass_offset, "plan": None, "waypoints": None,
        "duration_s": float(np.asarray(reference.t[-1] - reference.t[0])), "rate_hz": float(rate), "dt_s": dt,
        "substeps": int(substeps), "float32": False, "out": None, "record": True,
        "record_rate_hz": float(record.rate), "encoder_noise_rad": float(record.encoder_noise),
        "encoder_resolution_rad": float(record.encoder_resolution), "pressure_noise_rel": float(record.pressure_noise),
        "seed": int(record.seed),
    }
    return DigRun(scenario, reference, machine, False, soil_label if soil is not None else "none (free air)", gains_label,
                  int(substeps), dt, options)


def gains_reading(gains: str, space: str) -> dict[str, str]:
    """Which reading of the paper's printed gains a run used, and what the other
    gives: the paper does not say in which space Kp = 638 863, Kv = 800 act, and
    the two readings differ by orders of magnitude in tracking error, so a
    summary that compares with the paper must say which one ran."""
    doc = PAPER_EXPERIMENT_DOC
    if gains == "paper-acceleration":
        return {"gains": gains, "reading": "the paper's printed gains read as computed-torque (acceleration-space) gains",
                "other": f"read as torque gains (eq. 21 as printed, --gains paper-torque) they track far worse, near the "
                         f"paper's figure: that reading reproduces the paper ({doc})"}
    if gains == "paper-torque":
        return {"gains": gains, "reading": "the paper's printed gains read as torque gains (eq. 21 as printed), the reading "
                                           "that reproduces the paper's figure",
                "other": f"read as computed-torque gains (--gains paper-acceleration) they track orders of magnitude "
                         f"better ({doc})"}
    if gains in ("second-order", "second-order-torque"):
        return {"gains": gains, "reading": f"not the paper's gains: a 10 % overshoot / 0.1 s settling design ({space} space)",
                "other": f"the paper's printed gains: --gains paper-torque reproduces its figure, --gains paper-acceleration "
                         f"reads them as computed-torque gains ({doc})"}
    return {"gains": gains, "reading": f"gains from the file {gains} ({space} space), not the paper's",
            "other": f"the paper's printed gains: --gains paper-torque reproduces its figure ({doc})"}


def dig_summary(run: DigRun, result) -> dict[str, Any]:
    """:func:`exdyn_jax.scenario.summarize` of the run, with the reading of its gains."""
    from exdyn_jax.scenario import summarize

    summary = summarize(run.scenario, result)
    summary["gains_reading"] = gains_reading(run.gains_label, summary["controller"]["space"])
    return summary


def summary_document(run: DigRun, summary: dict[str, Any], timing: dict[str, float]) -> dict[str, Any]:
    """What ``summary.json`` holds (:func:`write_dig` adds the files written)."""
    from exdyn_jax import __version__

    return {
        "exdyn_version": __version__,
        "verb": "dig",
        **summary,
        "timing": timing,
        "options": run.options,
        "warnings": list(run.warnings),
    }


def cut_geometry(soil) -> dict[str, float]:
    """The sidecar keys of the cut's geometry (recorded-dig format, optional)."""
    return {"cut_depth_m": float(soil.h), "cut_width_m": float(soil.b), "bucket_volume_m3": float(soil.V_b)}


def run_log_columns(result):
    """The run log: recorded-dig columns plus reference, edge, fill and command extras."""
    import numpy as np

    a = lambda x: np.asarray(x, dtype=np.float64)
    cols = {
        "t": a(result.t), "q": a(result.q), "qd": a(result.qd), "ram_force": a(result.ram_force),
        "ram_length": a(result.ram_length), "f_tip": a(result.f_tip),
    }
    extras = {}
    for j, n in enumerate(("theta2", "theta3", "theta4")):
        extras[f"{n}_ref"] = a(result.q_des)[:, j]
    extras["x_edge"], extras["z_edge"] = a(result.tip)[:, 0], a(result.tip)[:, 1]
    extras["x_edge_ref"], extras["z_edge_ref"] = a(result.tip_des)[:, 0], a(result.tip_des)[:, 1]
    for j, n in enumerate(("boom", "arm", "bucket")):
        extras[f"F_{n}_cmd"] = a(result.ram_force_cmd)[:, j]
    extras["fill"] = a(result.fill)
    extras["cut_length"] = a(result.cut)
    if getattr(result, "p_head", None) is not None:  # the hydraulic drive: its pressures and spools
        cols["pressure_head"], cols["pressure_rod"] = a(result.p_head), a(result.p_rod)
        for j, n in enumerate(("boom", "arm", "bucket")):
            extras[f"u_cmd_{n}"] = a(result.spool_cmd)[:, j]
        for j, n in enumerate(("boom", "arm", "bucket")):
            extras[f"u_{n}"] = a(result.spool)[:, j]
    cols.update(extras)
    # keep the rows up to the first non-finite value (only possible after a divergence)
    n = cols["t"].shape[0]
    finite = np.ones(n, bool)
    for v in cols.values():
        finite &= np.isfinite(v).reshape(n, -1).all(axis=1)
    stop = n if finite.all() else int(np.argmin(finite))
    return {k: v[:stop] for k, v in cols.items()}


def write_dig(d: Path, run: DigRun, ref, result, summary_doc: dict[str, Any], *, record: SensorLog | None = None) -> None:
    """Write a simulated dig's outputs into the folder ``d``: fig5.png,
    joints.png, rams.png, soil.png, the run log dig.csv + dig.json, gains.toml,
    true_machine.toml (unless the machine is a preset and there is no sensor
    log) and, with ``record``, record.csv + record.json and true_soil.toml;
    last summary.json (``summary_doc`` with the names written)."""
    from exdyn_jax.config_io import save_gains, save_soil
    from exdyn_jax.io import atomic_write_text, json_safe
    from exdyn_jax.machine import save_machine
    from exdyn_jax.drive_capability import ram_force_limits
    from exdyn_jax.plotting import plot_drive, plot_fig5, plot_joint_tracking, plot_ram_forces, plot_soil_force
    from exdyn_jax.records import record_from_simulation, write_record
    import numpy as np

    from exdyn_jax.soil import AlekseevaSoil

    s = run.scenario
    ground = float(np.asarray(s.contact.ground_height))
    machine_ref = run.options["machine"] if run.machine_is_preset else "true_machine.toml"
    plot_fig5(ref, result, ground, d / "fig5.png", machine=s.machine)
    plot_joint_tracking(result, d / "joints.png")
    hydraulic = getattr(result, "p_head", None) is not None
    plot_ram_forces(s.machine, result, d / "rams.png", limits=ram_force_limits(s.machine) if hydraulic else None)
    plot_soil_force(result, d / "soil.png")
    if hydraulic:
        plot_drive(s.machine, result, d / "hydraulics.png")
    # what identification takes as known of the cut, or that there is no soil
    # (the edge may pass the ground line in free air)
    cut_meta = cut_geometry(s.soil) if isinstance(s.soil, AlekseevaSoil) else {"free_air": True} if s.soil is None else {}
    write_record(
        d / "dig.csv", run_log_columns(result), machine_ref, ground, s.rate,
        notes=f"exdyn dig run log (noise-free, controller rate); gains {run.gains_label}, soil {run.soil_label}",
        meta={"source": "simulation", "run_log": True, "diverged": summary_doc["diverged"], "stalled": summary_doc["stalled"],
              "extra_columns": {**RUN_LOG_EXTRAS, **(RUN_LOG_DRIVE_EXTRAS if hydraulic else {})},
              "force_hold": "zero-order", "actuator": s.actuator, **cut_meta},
    )
    save_gains(d / "gains.toml", s.controller.gains, mass_offset=float(s.controller.mass_offset),
               meta={"source": "exdyn dig", "gains": run.gains_label})
    if not run.machine_is_preset or record is not None:
        save_machine(run.machine_np, d / "true_machine.toml")
    if record is not None:
        if s.soil is not None:
            save_soil(d / "true_soil.toml", s.soil, s.contact)
        rec = record_from_simulation(
            run.machine_np, result, record.rate, record.encoder_noise, record.pressure_noise,
            record.encoder_resolution or None, seed=record.seed, use_pressures=True,
            machine_ref="true_machine.toml", ground_height=ground,
            notes=f"synthetic sensor log of an exdyn dig; true soil in {'true_soil.toml' if s.soil is not None else '(free air)'}",
        )
        rec = dataclasses.replace(rec, meta={**rec.meta, **cut_meta, **({"extra_columns": RUN_LOG_DRIVE_EXTRAS} if hydraulic else {})})
        if abs(record.rate - s.rate) <= 1e-9 * s.rate:  # each logged force held until the next sample
            rec = dataclasses.replace(rec, meta={**rec.meta, "force_hold": "zero-order"})
        else:  # between samples the controller's held outputs: a staircase
            rec = dataclasses.replace(rec, meta={**rec.meta, "force_hold": "linear-held", "controller_rate_hz": float(s.rate)})
        write_record(d / "record.csv", rec)
    names = sorted(p.name for p in d.iterdir())
    summary_doc["files"] = sorted([*names, "summary.json"])
    atomic_write_text(d / "summary.json", json.dumps(json_safe(summary_doc), indent=2, allow_nan=False) + "\n")

