"""Scenarios: a machine, a soil, a dig plan and a controller, run as one.

A :class:`Scenario` is the one description of a dig that ``exdyn dig``,
``exdyn montecarlo`` (its base scenario) and the tuner's step experiments
share. It is a pytree: :func:`exdyn_jax.vary.vary` turns it into a batch by
tree paths (``"soil.phi"``, ``"controller.gains.kp"``) for
:func:`exdyn_jax.simulation.simulate_batch`.

:func:`paper_scenario` is the paper's experiment: machine ``koivo1996``, soil
``silty_clay_1996``, +10 % mass offset in the primary controller, the planned
dig of :func:`exdyn_jax.reference.default_dig_plan`, control at 1 kHz with RK4
at 1 ms. :func:`run_scenario` plans the reference, simulates and returns both;
:func:`summarize` turns a run into plain numbers next to the paper's figure.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import numpy as np

from exdyn_jax._pytree import pytree_dataclass, static_field
from exdyn_jax.controller import Controller, Gains, paper_gains, second_order_gains
from exdyn_jax.machine import Machine, koivo1996
from exdyn_jax.drive_capability import Feasibility, plan_feasibility, ram_force_limits
from exdyn_jax.names import GAIN_CHOICES, JOINT_NAMES, PAPER_MSE, RAMS
from exdyn_jax.reference import DigPlan, PiecewisePath, Reference, default_dig_plan, dig_path, sample_reference, validate_plan
from exdyn_jax.plant import end_stops
from exdyn_jax.simulation import STALL_WINDOW, SimResult, default_options, simulate
from exdyn_jax.soil import SoilContact, silty_clay_1996

__all__ = [
    "Scenario",
    "drag_pose",
    "drive_feasibility",
    "drive_summary",
    "named_gains",
    "paper_scenario",
    "plan_reference",
    "run_scenario",
    "stall_limit",
    "summarize",
]


@pytree_dataclass
class Scenario:
    """Everything one closed-loop dig needs, as one pytree.

    Its numbers are leaves (``jit``, ``vmap`` and ``grad`` see through it, and
    :func:`exdyn_jax.vary.vary` batches any of them by its tree path); the run
    options that fix the shape of the computation are static.

    Attributes:
        machine: the true plant.
        soil: the soil pytree (Alekseeva, FEE, Zelenin or mixed), or ``None``
            for free air.
        contact: ground line and contact settings.
        plan: the dig plan (used unless ``path`` is given).
        controller: gains, mass offset, sensor noise, delay.
        path: an explicit Cartesian path (waypoints or CSV) replacing the plan.
        controller_soil: the soil model the controller plans its desired load
            with, or ``None`` to give it the true soil.
        rate: static; controller rate, Hz.
        substeps: static; RK4 steps per control period.
        duration: static; simulated time, s (default: the path's duration).
        actuator: static; ``"force"`` (the paper's rams as ideal force
            sources) or ``"hydraulic"`` (the drive of ``machine.hydraulics``
            with the controller's inner loop; ``substeps`` then at least
            :data:`exdyn_jax.hydraulics.SUBSTEPS` per millisecond).
    """

    machine: Machine
    soil: Any
    contact: SoilContact
    plan: DigPlan
    controller: Controller
    path: PiecewisePath | None = None
    controller_soil: Any = None
    rate: float = static_field(default=1000.0)
    substeps: int = static_field(default=1)
    duration: float | None = static_field(default=None)
    actuator: str = static_field(default="force")

    def reference_path(self) -> PiecewisePath:
        """The Cartesian path the dig follows: ``path``, or the plan's."""
        return self.path if self.path is not None else dig_path(validate_plan(self.plan))

    def dig_duration(self) -> float:
        """Simulated time, s: ``duration``, or the reference path's."""
        if self.duration is not None:
            return float(self.duration)
        breaks = np.asarray(self.reference_path().breaks)
        return float(breaks[-1] - breaks[0])

    @property
    def steps(self) -> int:
        """Controller steps of one dig."""
        return int(round(self.dig_duration() * self.rate)) + 1


def named_gains(name: str, machine: Machine, q_operating=None) -> Gains:
    """Gains by name: ``paper-acceleration`` / ``paper-torque`` (the printed
    Kp = 638 863, Kv = 800 read as computed-torque or as torque gains) or
    ``second-order`` / ``second-order-torque`` (10 % overshoot, 0.1 s settling)."""
    if name == "paper-acceleration":
        return paper_gains("acceleration")
    if name == "paper-torque":
        return paper_gains("torque")
    if name == "second-order":
        return second_order_gains(0.10, 0.1, space="acceleration")
    if name == "second-order-torque":
        return second_order_gains(0.10, 0.1, space="torque", machine=machine, q_operating=q_operating)
    raise ValueError(f"unknown gains {name!r}; choose one of {', '.join(GAIN_CHOICES)} or give a gains file")


def paper_scenario(gains: str | Gains = "paper-acceleration", *, mass_offset: float = 0.1) -> Scenario:
    """The paper's experiment with the chosen gains (default: the printed gains
    read as computed-torque gains)."""
    machine = koivo1996()
    soil = silty_clay_1996()
    plan = default_dig_plan(soil)
    contact = SoilContact(ground_height=plan.ground_height)
    if isinstance(gains, str):
        q_op = drag_pose(machine, plan)
        gains = named_gains(gains, machine, q_op)
    return Scenario(machine=machine, soil=soil, contact=contact, plan=plan,
                    controller=Controller(gains=gains, mass_offset=mass_offset))


def drag_pose(machine: Machine, plan: DigPlan):
    """Joint angles ``(3,)`` in the middle of the drag of ``plan`` (the operating
    pose of torque-space gain designs and step experiments)."""
    from exdyn_jax.kinematics import inverse_kinematics

    x = float(plan.entry_x) - 0.5 * float(plan.drag_length)
    z = float(plan.ground_height) - float(plan.cut_depth)
    phi = 0.5 * (float(plan.phi_entry) + float(plan.phi_drag_end))
    return np.asarray(inverse_kinematics(machine, x, z, phi))


def plan_reference(scenario: Scenario) -> Reference:
    """The joint-space reference of a scenario, checked against reach, joint and
    stroke limits (errors name the time and coordinates)."""
    return sample_reference(scenario.machine, scenario.reference_path(), scenario.rate, scenario.duration)


def run_scenario(scenario: Scenario, *, reference: Reference | None = None, key=None, record: bool = True):
    """Plan (unless ``reference`` is given) and simulate a scenario.

    Returns ``(reference, result, timing)`` where ``timing`` has the wall times
    of the first call (compile + run) and of a second, compiled run, in s.
    """
    ref = plan_reference(scenario) if reference is None else reference
    s = scenario

    def go():
        out = simulate(s.machine, s.soil, s.contact, s.controller, ref, nominal_soil=s.controller_soil, key=key,
                       options=default_options(s.actuator).replace(substeps=s.substeps), record=record,
                       actuator=s.actuator)
        return jax.block_until_ready(out)

    t0 = time.perf_counter()
    result = go()
    t1 = time.perf_counter()
    result = go()
    t2 = time.perf_counter()
    return ref, result, {"first_call_s": t1 - t0, "run_s": t2 - t1}


def drive_feasibility(scenario: Scenario, reference: Reference) -> Feasibility:
    """The planned dig against the hydraulic drive's speed and force capability
    (:func:`exdyn_jax.drive_capability.plan_feasibility`).

    The planned ram speeds are ``dL/dq qd_d``; the planned forces
    ``Gamma^-1 (ID(q_d, qd_d, qdd_d) - J^T F_tip_d)`` with the true machine's
    inverse dynamics (friction included) and the soil force the controller's
    soil model predicts along the path (the payload's weight left out)."""
    import jax
    import jax.numpy as jnp

    from exdyn_jax.dynamics import inverse_dynamics
    from exdyn_jax.rams import ram_lever_arms
    from exdyn_jax.simulation import desired_load

    m = scenario.machine
    ref = jax.tree_util.tree_map(jnp.asarray, reference)
    soil = scenario.controller_soil if scenario.controller_soil is not None else scenario.soil
    f_tip, _ = desired_load(soil, scenario.contact, m, ref)
    tau = jax.vmap(lambda q, qd, qdd, f: inverse_dynamics(m, q, qd, qdd, f_tip=f))(ref.q, ref.qd, ref.qdd, f_tip)
    levers = jax.vmap(lambda q: ram_lever_arms(m, q))(ref.q)
    return plan_feasibility(m, ref.t, levers * ref.qd, tau / levers)


def stall_limit(scenario: Scenario, result: SimResult, stall_window: float = STALL_WINDOW) -> str | None:
    """Which limits held the stalled joint's ram through the first stall's window
    (``stall_window`` s from ``summary.stall_time``, as the run was simulated
    with), joined by ``" and "``: what the stall test reads
    (:func:`exdyn_jax.simulation.stall_held`): ``"force limit"`` (the
    commanded force clipped, force model), ``"spool at its stop"`` (the spool
    command saturated, hydraulic drive) and ``"stroke end"`` (its cushion
    engaged: the ram within ``end_stop_smoothing`` of a stroke end or beyond
    it); ``None`` without a stall or without recorded signals."""
    s = result.summary
    if not bool(s.stalled) or result.saturated is None:
        return None
    t = np.asarray(result.t, dtype=float)
    period = float(t[1] - t[0])
    k0 = int(round((float(s.stall_time) - float(t[0])) / period))
    rows = slice(k0, k0 + max(1, int(round(stall_window / period))))
    j = int(s.stall_joint)
    rams = scenario.machine.rams
    d = float(np.asarray(end_stops(scenario.machine).end_stop_smoothing))
    length = np.asarray(result.ram_length, dtype=float)[rows, j]
    at_end = (length <= float(np.asarray(rams.length_min)[j]) + d) | (length >= float(np.asarray(rams.length_max)[j]) - d)
    if result.p_head is None:
        limits = {"force limit": np.asarray(result.saturated)[rows, j]}
    else:
        limits = {"spool at its stop": np.abs(np.asarray(result.spool_cmd)[rows, j]) >= 1.0}
    limits["stroke end"] = at_end
    held = [name for name, flags in limits.items() if flags.any()]
    return " and ".join(held) if held else None


def summarize(scenario: Scenario, result: SimResult) -> dict[str, Any]:
    """Plain-number summary of a run (JSON-ready), with the paper's figure beside ours."""
    s = result.summary
    m = scenario.machine
    f = lambda x: np.asarray(x, dtype=float).tolist()  # noqa: E731
    peak = np.asarray(s.peak_ram_force)
    if s.drive is None:
        push, pull = np.asarray(m.rams.force_push), np.asarray(m.rams.force_pull)
    else:
        push, pull = (np.asarray(x) for x in ram_force_limits(m))
    out = {
        "tracking": {
            "mse_rad2": float(s.mse),
            "rms_rad": float(s.rms),
            "mse_per_joint_rad2": f(s.mse_joint),
            "paper_mse": PAPER_MSE,
            "ratio_to_paper_mse": float(s.mse) / PAPER_MSE,
            "max_tip_error_x_m": float(s.max_tip_error[0]),
            "max_tip_error_z_m": float(s.max_tip_error[1]),
        },
        "rams": {
            r: {
                "peak_force_N": float(peak[i]),
                "peak_over_limit": float(np.asarray(s.peak_force_ratio)[i]),
                "push_limit_N": float(push[i]),
                "pull_limit_N": float(pull[i]),
                "saturation_time_s": float(np.asarray(s.saturation_time)[i]),
            }
            for i, r in enumerate(RAMS)
        },
        "bucket_fill": float(s.fill),
        "dig_time_s": float(s.dig_time),
        "hydraulic_energy_J": float(s.energy),
        "diverged": bool(s.diverged),
        "divergence_time_s": None if not bool(s.diverged) else float(s.divergence_time),
        "stalled": bool(s.stalled),
        "stall_time_s": None if not bool(s.stalled) else float(s.stall_time),
        "stall_joint": None if not bool(s.stalled) else JOINT_NAMES[int(s.stall_joint)],
        "stall_limit": stall_limit(scenario, result),
        "controller": {
            "space": scenario.controller.gains.space,
            "kp": f(scenario.controller.gains.kp),
            "kd": f(scenario.controller.gains.kd),
            "kf": f(scenario.controller.gains.kf),
            "mass_offset": float(scenario.controller.mass_offset),
            "rate_hz": scenario.rate,
            "substeps": scenario.substeps,
        },
        "actuator": scenario.actuator,
    }
    if s.drive is not None:
        out["drive"] = drive_summary(scenario, s.drive)
    return out


def drive_summary(scenario: Scenario, d) -> dict[str, Any]:
    """The hydraulic drive's part of :func:`summarize`, per ram (JSON-ready)."""
    relief = float(np.asarray(d.relief_pressure))
    h = scenario.machine.hydraulics
    return {
        "relief_pressure_Pa": relief,
        "pump": {
            "flow_sharing": bool(h.flow_sharing),
            "pump_flow_limit_m3_s": float(np.asarray(h.pump_flow)) if h.flow_sharing else None,
            "energy_J": float(np.asarray(d.pump_energy)),
            "peak_flow_m3_s": float(np.asarray(d.peak_pump_flow)),
            "mean_flow_m3_s": float(np.asarray(d.mean_pump_flow)),
            "time_at_limit_s": float(np.asarray(d.pump_limit_time)),
        },
        "rams": {
            r: {
                "peak_p_head_Pa": float(np.asarray(d.peak_p_head)[i]),
                "peak_p_rod_Pa": float(np.asarray(d.peak_p_rod)[i]),
                "peak_over_relief": float(max(np.asarray(d.peak_p_head)[i], np.asarray(d.peak_p_rod)[i]) / relief),
                "min_pressure_Pa": float(np.asarray(d.min_pressure)[i]),
                "relief_time_s": float(np.asarray(d.relief_time)[i]),
                "spool_saturation_time_s": float(np.asarray(d.spool_saturation_time)[i]),
            }
            for i, r in enumerate(RAMS)
        },
    }
