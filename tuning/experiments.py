"""Sets of joint-step experiments through the closed-loop simulator.

An experiment steps one joint's reference by a small angle from an operating
pose (the other joints held) and records the closed loop for a short horizon.
The primary controller is the inverse dynamics of the mass-offset nominal model,
so each experiment carries the model's mass offset; it may also carry soil in
the bucket that the controller does not know about (a payload at G4) and an
engaged bucket (the ground line above the edge), where the force term ``Kf``
acts.

Every experiment starts at rest in the *closed-loop equilibrium* of its held
reference (:func:`closed_loop_equilibrium`): with a mismatched model the loop
holds the pose with a small static offset, and starting there makes the record a
pure step response, so no "hold" run has to be subtracted. The response is
measured against the final value: the equilibrium of the stepped reference.

A :class:`StepExperiments` holds ``E`` experiments as arrays with a leading axis
``E`` (a pytree: vmap and differentiate through it); :func:`simulate_steps`
runs them all at once for one set of gains. What the experiments share is a
dig's :class:`~exdyn_jax.scenario.Scenario`: :func:`scenario_experiments`
places the set along the drag of a scenario's plan, and
:func:`scenario_steps` runs it on the scenario's machine, soil, contact,
controller gains, rate and substeps.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.pytree import pytree_dataclass, static_field
from exdyn_jax.controller import Controller, Gains, controller_model, nominal_machine
from exdyn_jax.dynamics import friction_torques, inverse_dynamics
from exdyn_jax.hydraulic_drive import DriveState
from exdyn_jax.hydraulics import flowing_state, rest_state
from exdyn_jax.rams import ram_lever_arms
from exdyn_jax.closed_form import closed_form_coriolis_matrix, closed_form_gravity, closed_form_mass_matrix
from exdyn_jax.kinematics import inverse_kinematics, tip_jacobian, tip_position
from exdyn_jax.machine import Machine
from exdyn_jax.names import GROUP_NAMES, JOINT_NAMES
from exdyn_jax.reference import DigPlan, Reference
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.scenario import Scenario
from exdyn_jax.simulation import desired_load, simulate
from exdyn_jax.soil import AlekseevaSoil, SoilContact, payload_mass, tip_force
from exdyn_jax.hydraulics import drive_substeps
from exdyn_jax.step_response import joint_index

#: The actuators the experiments run on.
ACTUATORS = ("force", "hydraulic")


#: Default step sizes per joint, rad: about a quarter of the largest step the
#: second-order design (10 %, 0.1 s) takes at the drag pose without a ram
#: reaching its force limit (0.99, 4.9 and 21 mrad), so that the steps measure
#: the loop and not the force limits.
DEFAULT_STEP_SIZES = (2.5e-4, 1.2e-3, 5.0e-3)

#: Free-air experiments put the ground line this far below the edge, m.
FREE_AIR_CLEARANCE = 50.0

#: The group index of edge steps (after the three joints).
EDGE = 3



class ExperimentError(ValueError):
    """An experiment set is malformed; the message names the option."""


@pytree_dataclass
class StepExperiments:
    """``E`` step experiments (every numeric leaf has a leading axis ``E``).

    An experiment steps either one joint's reference (a *joint step*, measured
    on that joint's angle, rad) or the edge's reference along a direction at a
    fixed bucket angle (an *edge step*, all three joints move, measured on the
    edge's displacement along the direction, m).

    Attributes:
        q_operating: ``(E, 3)`` held reference before the step, rad.
        step: ``(E, 3)`` reference step, rad (a joint step: one non-zero entry;
            an edge step: the inverse kinematics of the edge's step).
        mass_offset: ``(E,)`` offset of the controller model's link masses (0.1: +10 %).
        payload: ``(E,)`` soil in the bucket that the controller does not model, kg.
        depth: ``(E,)`` ground line above the edge, m (engaged bucket); negative
            means free air.
        inertia_offset: ``(E,)`` offset of the controller model's centroidal
            inertias (``None``: 0, the plant's).
        friction_scale: ``(E,)`` the controller model's joint friction over the
            plant's (``None``: 1, the plant's exact friction).
        edge_step: ``(E, 2)`` the edge's step ``(dx, dz)``, m, for edge steps
            (zeros for joint steps; ``None``: joint steps only).
        noise_q, noise_qd: ``(E,)`` standard deviation of the joint-angle (rad)
            and joint-rate (rad/s) sensor noise (``None``: noise-free sensors).
        seed: ``(E,)`` int, the noise's seed per experiment (``None``: 0, ...).
        drag_speed: ``(E,)`` m/s; where positive the bucket drags through the
            soil along the dig at this speed when the step is applied (a
            *moving* experiment, :func:`one_step`), else it starts at rest
            (``None``: every experiment at rest).
        joint: ``E`` static group indices: 0 boom, 1 arm, 2 bucket (joint
            steps), 3 edge (:data:`GROUP_NAMES`).
        nominal: ``E`` static flags, true for the nominal experiments.
        labels: ``E`` static descriptions.
        delay: static; the controller acts on the previous sample's
            measurement (one-sample delay) in every experiment of the set.
    """

    q_operating: Any
    step: Any
    mass_offset: Any
    payload: Any
    depth: Any
    inertia_offset: Any = None
    friction_scale: Any = None
    edge_step: Any = None
    noise_q: Any = None
    noise_qd: Any = None
    seed: Any = None
    drag_speed: Any = None
    joint: tuple = static_field(default=())
    nominal: tuple = static_field(default=())
    labels: tuple = static_field(default=())
    delay: bool = static_field(default=False)

    def __len__(self) -> int:
        return len(self.joint)

    @property
    def is_edge(self) -> np.ndarray:
        """``(E,)`` bool, true for the edge steps."""
        return np.asarray(self.joint, int) == EDGE

    @property
    def size(self) -> np.ndarray:
        """``(E,)`` the step in its measured unit: the stepped joint's signed
        step, rad, or the edge step's length, m."""
        step = np.asarray(self.step)
        joint = np.asarray(self.joint, int)
        out = step[np.arange(len(self)), np.minimum(joint, 2)]
        if self.edge_step is not None:
            out = np.where(joint == EDGE, np.linalg.norm(np.asarray(self.edge_step), axis=-1), out)
        return out

    @property
    def units(self) -> tuple:
        """``E`` units of :attr:`size` and of the responses: ``"rad"`` or ``"m"``."""
        return tuple("m" if j == EDGE else "rad" for j in self.joint)

    @property
    def engaged(self) -> np.ndarray:
        return np.asarray(self.depth) > 0

    @property
    def moving(self) -> np.ndarray:
        """``(E,)`` bool, true for the experiments stepped during a drag."""
        return self._column("drag_speed", 0.0) > 0

    def _column(self, name, default):
        value = getattr(self, name)
        return np.full(len(self), default, float) if value is None else np.asarray(value, float)

    def rows(self) -> list[dict[str, Any]]:
        """One plain dict per experiment (for reports)."""
        out = []
        inertia, friction = self._column("inertia_offset", 0.0), self._column("friction_scale", 1.0)
        noise_q = self._column("noise_q", 0.0)
        for i in range(len(self)):
            edge = self.joint[i] == EDGE
            out.append(
                {
                    "label": self.labels[i],
                    "joint": GROUP_NAMES[self.joint[i]],
                    "step_rad": None if edge else float(self.size[i]),
                    "edge_step_m": np.asarray(self.edge_step)[i].tolist() if edge else None,
                    "q_operating_rad": np.asarray(self.q_operating)[i].tolist(),
                    "mass_offset": float(np.asarray(self.mass_offset)[i]),
                    "inertia_offset": float(inertia[i]),
                    "friction_scale": float(friction[i]),
                    "payload_kg": float(np.asarray(self.payload)[i]),
                    "soil_depth_m": float(max(np.asarray(self.depth)[i], 0.0)),
                    "engaged": bool(self.engaged[i]),
                    "drag_speed_m_s": float(self._column("drag_speed", 0.0)[i]),
                    "encoder_noise_rad": float(noise_q[i]),
                    "delay": bool(self.delay),
                    "nominal": bool(self.nominal[i]),
                }
            )
        return out


def dig_poses(machine: Machine, plan: DigPlan) -> dict[str, np.ndarray]:
    """Operating poses along the drag of ``plan``: its start, middle and end at the
    cut depth, with the bucket angle interpolated (``{name: (3,) rad}``)."""
    z = float(plan.ground_height) - float(plan.cut_depth)
    x0, length = float(plan.entry_x), float(plan.drag_length)
    p0, p1 = float(plan.phi_entry), float(plan.phi_drag_end)
    out = {}
    for name, s in (("drag-start", 0.05), ("drag-middle", 0.5), ("drag-end", 0.95)):
        out[name] = np.asarray(inverse_kinematics(machine, x0 - s * length, z, p0 + s * (p1 - p0)), float)
    return out


def make_experiments(
    machine: Machine,
    poses: dict[str, Any],
    *,
    joints: Sequence = (0, 1, 2),
    sizes: Sequence[float] = DEFAULT_STEP_SIZES,
    mass_offsets: Sequence[float] = (0.1,),
    payloads: Sequence[float] = (0.0,),
    depths: Sequence[float | None] = (None,),
    nominal_pose: str | None = None,
    nominal_mass_offset: float = 0.1,
) -> StepExperiments:
    """The full factorial set: every joint x pose x mass offset x payload x depth.

    Args:
        machine: the machine (joint limits are checked).
        poses: ``{name: (3,) rad}`` operating poses.
        joints: stepped joints (indices or names).
        sizes: step size per joint (all three), rad; non-zero.
        mass_offsets: offsets of the controller model's link masses.
        payloads: unmodelled soil in the bucket, kg (non-negative).
        depths: ground line above the edge, m (positive), or ``None`` for free air.
        nominal_pose: the pose of the nominal experiments (default: the first).
        nominal_mass_offset: the mass offset of the nominal experiments.

    Raises:
        ExperimentError: naming the option that is empty or out of range.
    """
    if not poses:
        raise ExperimentError("poses: at least one operating pose is needed")
    for name, values in (("joints", joints), ("mass_offsets", mass_offsets), ("payloads", payloads), ("depths", depths)):
        if len(values) == 0:
            raise ExperimentError(f"{name}: at least one value is needed")
    sizes = [float(s) for s in sizes]
    if len(sizes) != 3 or not all(np.isfinite(sizes)) or any(s == 0.0 for s in sizes):
        raise ExperimentError(f"sizes: three finite non-zero step sizes (boom, arm, bucket) are needed, got {sizes}")
    if any(not (m > -1.0) for m in mass_offsets):
        raise ExperimentError(f"mass_offsets: each must be greater than -1, got {list(mass_offsets)}")
    if any(not (p >= 0.0) for p in payloads):
        raise ExperimentError(f"payloads: each must be a non-negative mass in kg, got {list(payloads)}")
    if any(d is not None and not (d > 0.0) for d in depths):
        raise ExperimentError(f"depths: each must be a positive depth in m or None (free air), got {list(depths)}")
    try:
        joints = [joint_index(j) for j in joints]
    except ValueError as exc:
        raise ExperimentError(f"joints: {exc}") from None
    nominal_pose = next(iter(poses)) if nominal_pose is None else nominal_pose
    if nominal_pose not in poses:
        raise ExperimentError(f"nominal_pose: {nominal_pose!r} is not one of the poses {list(poses)}")
    lo, hi = np.asarray(machine.joints.lower, float), np.asarray(machine.joints.upper, float)

    cols: dict[str, list] = {k: [] for k in ("q", "step", "m", "p", "d", "j", "nom", "label")}
    for j, (pname, q), m, p, d in itertools.product(joints, poses.items(), mass_offsets, payloads, depths):
        q = np.asarray(q, float).reshape(3)
        step = np.zeros(3)
        step[j] = sizes[j]
        for qq, what in ((q, "pose"), (q + step, "stepped reference")):
            if np.any(qq < lo) or np.any(qq > hi):
                raise ExperimentError(f"poses[{pname!r}]: the {what} {qq.round(4).tolist()} leaves the joint limits")
        env = "free air" if d is None else f"soil {d:g} m"
        cols["q"].append(q)
        cols["step"].append(step)
        cols["m"].append(float(m))
        cols["p"].append(float(p))
        cols["d"].append(-1.0 if d is None else float(d))
        cols["j"].append(j)
        cols["nom"].append(pname == nominal_pose and m == nominal_mass_offset and p == 0.0 and d is None)
        cols["label"].append(f"{JOINT_NAMES[j]} @ {pname}, masses {m:+.0%}, payload {p:g} kg, {env}")
    return StepExperiments(
        q_operating=np.stack(cols["q"]),
        step=np.stack(cols["step"]),
        mass_offset=np.asarray(cols["m"]),
        payload=np.asarray(cols["p"]),
        depth=np.asarray(cols["d"]),
        joint=tuple(cols["j"]),
        nominal=tuple(bool(v) for v in cols["nom"]),
        labels=tuple(cols["label"]),
    )


def robust_experiments(
    machine: Machine,
    plan: DigPlan,
    *,
    sizes: Sequence[float] = DEFAULT_STEP_SIZES,
    mass_offsets: Sequence[float] = (0.05, 0.10, 0.15),
    payloads: Sequence[float] = (0.0, 20.0),
    depths: Sequence[float | None] = (None, 0.1),
) -> StepExperiments:
    """The default robust set: the three joints stepped at the start, middle and
    end of the drag of ``plan``, with the controller model's masses +5, +10 and
    +15 % (the paper's +10 % give or take 5 points), without and with 20 kg of
    unmodelled soil in the bucket, in free air and with the edge 0.1 m deep in
    soil: 3 x 3 x 3 x 2 x 2 = 108 experiments. The nominal ones (drag middle,
    +10 %, no payload, free air) are flagged."""
    poses = dig_poses(machine, plan)
    return make_experiments(
        machine, poses, sizes=sizes, mass_offsets=mass_offsets, payloads=payloads, depths=depths, nominal_pose="drag-middle"
    )


def nominal_experiments(machine: Machine, plan: DigPlan, *, sizes: Sequence[float] = DEFAULT_STEP_SIZES) -> StepExperiments:
    """The three nominal experiments: each joint stepped at the middle of the
    drag, model masses +10 %, no payload, free air."""
    return make_experiments(machine, {"drag-middle": dig_poses(machine, plan)["drag-middle"]}, sizes=sizes)


@dataclasses.dataclass(frozen=True)
class Condition:
    """How an experiment's plant and controller model differ.

    Attributes:
        name: short description (in the labels).
        mass_offset, inertia_offset: the controller model's link masses and
            centroidal inertias over the plant's, minus one.
        friction_scale: the controller model's joint friction over the plant's.
        payload_fraction: unmodelled soil in the bucket, a fraction of a full
            bucket (``soil.density * plan.fill_volume``).
        depth: edge depth in soil, m, or ``None`` for free air.
        drag_speed: m/s; positive: the bucket drags through the soil along the
            dig at this speed (toward the machine) and the step is applied on
            top of the drag, with the soil's reaction already acting; 0: the
            bucket starts at rest.
    """

    name: str
    mass_offset: float
    inertia_offset: float
    friction_scale: float
    payload_fraction: float
    depth: float | None
    drag_speed: float = 0.0


#: The realistic set's conditions. The first is the nominal one: the paper's
#: +10 % model with its inertias scaled alike and a friction estimate 20 % low,
#: empty bucket, free air. The others bracket it: a model heavier and more
#: viscous than the plant; a light model lifting a full bucket it does not know
#: of (the bucket leaving the cut); a model without friction with the edge 5 cm
#: in the soil (the bucket starts at rest there; the soil reacts as it moves);
#: the nominal model stepped while the bucket, a quarter full, drags through
#: the soil 0.1 m deep at 0.3 m/s (the soil's reaction acts from the start).
REALISTIC_CONDITIONS = (
    Condition("nominal model", 0.10, 0.10, 0.8, 0.0, None),
    Condition("heavy model", 0.15, 0.25, 1.3, 0.0, None),
    Condition("light model, full bucket", -0.05, -0.10, 0.5, 1.0, None),
    Condition("frictionless model, in soil", 0.10, 0.0, 0.0, 0.0, 0.05),
    Condition("nominal model, quarter bucket", 0.10, 0.10, 0.8, 0.25, 0.10, drag_speed=0.3),
)

#: Joint steps of the realistic set, deg (signed: both directions of travel).
REALISTIC_JOINT_STEPS_DEG = (1.0, -2.0, 5.0)

#: Edge steps of the realistic set along the dig, m (positive: toward the
#: machine, the drag's direction), at the pose's bucket angle.
REALISTIC_EDGE_STEPS = (0.05, -0.10, 0.20)

#: Sensor noise of the realistic set: the encoder's 1e-4 rad (that of
#: ``exdyn dig --record``) and a rate estimate good to 5e-3 rad/s.
REALISTIC_NOISE_Q = 1e-4
REALISTIC_NOISE_QD = 5e-3

#: The set names of :func:`experiment_set`.
EXPERIMENT_SETS = ("realistic", "small-signal")


def full_bucket(soil: AlekseevaSoil, plan: DigPlan) -> float:
    """The soil a full bucket holds, kg: ``density * V_b``."""
    return float(soil.density) * float(plan.fill_volume)


def realistic_experiments(
    machine: Machine,
    plan: DigPlan,
    soil: AlekseevaSoil,
    *,
    joint_steps_deg: Sequence[float] = REALISTIC_JOINT_STEPS_DEG,
    edge_steps: Sequence[float] = REALISTIC_EDGE_STEPS,
    conditions: Sequence[Condition] = REALISTIC_CONDITIONS,
    noise_q: float = REALISTIC_NOISE_Q,
    noise_qd: float = REALISTIC_NOISE_QD,
    delay: bool = True,
    poses: dict[str, Any] | None = None,
) -> StepExperiments:
    """Steps a control engineer would accept: every joint stepped by each of
    ``joint_steps_deg`` and the edge along the dig by each of ``edge_steps``
    (m), at the start, middle and end of the drag of ``plan`` (or at
    ``poses``, ``{name: (3,) rad}``, a subset of :func:`dig_poses`), under each of
    ``conditions`` (the first is nominal); the rams' force limits act, the
    sensors are noisy (``noise_q`` rad, ``noise_qd`` rad/s, a seed per
    experiment) and the controller reads them one sample late (``delay``).

    The nominal experiments are the first joint step of each joint and the
    first edge step, at the drag's middle, under the first condition.

    Raises:
        ExperimentError: a step leaves the joint limits or the reach, or an
            option is empty or out of range (named).
    """
    if not conditions:
        raise ExperimentError("conditions: at least one is needed")
    if not joint_steps_deg and not edge_steps:
        raise ExperimentError("joint_steps_deg, edge_steps: at least one step is needed")
    for name, values in (("joint_steps_deg", joint_steps_deg), ("edge_steps", edge_steps)):
        if any(not (math.isfinite(v) and v != 0.0) for v in values):
            raise ExperimentError(f"{name}: each step must be finite and non-zero, got {list(values)}")
    for c in conditions:
        if not (c.mass_offset > -1 and c.inertia_offset > -1 and c.friction_scale >= 0 and c.payload_fraction >= 0):
            raise ExperimentError(f"conditions[{c.name!r}]: offsets must exceed -1, friction scale and payload be non-negative")
        if c.depth is not None and not c.depth > 0:
            raise ExperimentError(f"conditions[{c.name!r}]: depth must be positive (m) or None (free air), got {c.depth}")
        if not (math.isfinite(c.drag_speed) and c.drag_speed >= 0):
            raise ExperimentError(f"conditions[{c.name!r}]: drag_speed must be a non-negative speed in m/s, got {c.drag_speed}")
        if c.drag_speed > 0 and c.depth is None:
            raise ExperimentError(f"conditions[{c.name!r}]: a drag (drag_speed > 0) needs the edge in soil (a depth)")
    if not (noise_q >= 0 and noise_qd >= 0):
        raise ExperimentError(f"noise_q, noise_qd: must be non-negative, got {noise_q}, {noise_qd}")
    poses = dig_poses(machine, plan) if poses is None else poses
    if not poses:
        raise ExperimentError("poses: at least one operating pose is needed")
    bucket = full_bucket(soil, plan)
    lo, hi = np.asarray(machine.joints.lower, float), np.asarray(machine.joints.upper, float)
    cols: dict[str, list] = {k: [] for k in ("q", "step", "edge", "m", "i", "f", "p", "d", "v", "j", "nom", "label")}

    def add(group, pname, q, step, edge, c, nominal, what):
        for qq, which in ((q, "pose"), (q + step, "stepped reference")):
            if np.any(qq < lo) or np.any(qq > hi) or not np.all(np.isfinite(qq)):
                raise ExperimentError(f"{what} at {pname}: the {which} {np.round(qq, 4).tolist()} leaves the joint limits or the reach")
        env = "free air" if c.depth is None else f"soil {c.depth:g} m"
        if c.drag_speed > 0:
            env += f", dragging at {c.drag_speed:g} m/s"
        cols["q"].append(q)
        cols["step"].append(step)
        cols["edge"].append(edge)
        cols["v"].append(float(c.drag_speed))
        cols["m"].append(c.mass_offset)
        cols["i"].append(c.inertia_offset)
        cols["f"].append(c.friction_scale)
        cols["p"].append(c.payload_fraction * bucket)
        cols["d"].append(-1.0 if c.depth is None else float(c.depth))
        cols["j"].append(group)
        cols["nom"].append(nominal)
        cols["label"].append(f"{what} @ {pname}, {c.name}, payload {c.payload_fraction * bucket:.0f} kg, {env}")

    for ci, c in enumerate(conditions):
        for pname, q in poses.items():
            q = np.asarray(q, float)
            for j in range(3):
                for k, deg in enumerate(joint_steps_deg):
                    step = np.zeros(3)
                    step[j] = math.radians(deg)
                    add(j, pname, q, step, np.zeros(2), c, ci == 0 and k == 0 and pname == "drag-middle",
                        f"{JOINT_NAMES[j]} {deg:+g} deg")
            tip = np.asarray(tip_position(machine, q), float)
            for k, dx in enumerate(edge_steps):
                # along the dig: the drag runs toward the machine, -x
                edge = np.array([-dx, 0.0])
                target = inverse_kinematics(machine, tip[0] + edge[0], tip[1] + edge[1], float(np.sum(q)), check=False)
                step = np.asarray(target, float) - q
                add(EDGE, pname, q, step, edge, c, ci == 0 and k == 0 and pname == "drag-middle", f"edge {dx * 100:+g} cm")
    e = len(cols["j"])
    return StepExperiments(
        q_operating=np.stack(cols["q"]),
        step=np.stack(cols["step"]),
        mass_offset=np.asarray(cols["m"]),
        payload=np.asarray(cols["p"]),
        depth=np.asarray(cols["d"]),
        inertia_offset=np.asarray(cols["i"]),
        friction_scale=np.asarray(cols["f"]),
        edge_step=np.stack(cols["edge"]),
        noise_q=np.full(e, float(noise_q)),
        noise_qd=np.full(e, float(noise_qd)),
        seed=np.arange(e, dtype=np.uint32),
        drag_speed=np.asarray(cols["v"]),
        joint=tuple(cols["j"]),
        nominal=tuple(bool(v) for v in cols["nom"]),
        labels=tuple(cols["label"]),
        delay=bool(delay),
    )


def set_summary(experiments: StepExperiments) -> str:
    """What the set steps and how it senses, in words (for reports): the
    joint and edge step sizes, sensor noise and delay."""
    size = np.abs(np.asarray(experiments.size, float))
    edge = experiments.is_edge
    parts = []
    if np.any(~edge):
        deg = np.degrees(size[~edge])
        parts.append(f"joint steps of {deg.min():.3g}-{deg.max():.3g} deg" if deg.min() >= 0.5
                     else f"joint steps of {1e3 * size[~edge].min():.3g}-{1e3 * size[~edge].max():.3g} mrad")
    if np.any(edge):
        parts.append(f"edge steps of {100 * size[edge].min():.3g}-{100 * size[edge].max():.3g} cm")
    noisy = experiments.noise_q is not None and np.any(np.asarray(experiments.noise_q) > 0)
    parts.append("noisy sensors" if noisy else "exact sensors")
    parts.append("one-sample delay" if experiments.delay else "no delay")
    return ", ".join(parts)


def experiment_set(name: str, machine: Machine, plan: DigPlan, soil: AlekseevaSoil, **options) -> StepExperiments:
    """The named set: ``"realistic"`` (:func:`realistic_experiments`, the
    default of ``exdyn tune``) or ``"small-signal"`` (:func:`robust_experiments`:
    steps small enough that no ram reaches its force limit, exact sensors, no
    delay); ``options`` go to that function."""
    if name == "realistic":
        return realistic_experiments(machine, plan, soil, **options)
    if name == "small-signal":
        return robust_experiments(machine, plan, **options)
    raise ExperimentError(f"set: must be one of {EXPERIMENT_SETS}, got {name!r}")


# ----------------------------------------------------------------------------- equilibrium


def _payload_cut(soil: AlekseevaSoil, payload):
    """Cut length whose swept volume ``b h sum(dx)`` weighs ``payload`` kg."""
    return payload / (soil.density * soil.b * soil.h)


def _solve3(a, b):
    """``a^-1 b`` for one ``(3, 3)`` matrix by its adjugate (Cramer's rule).

    The Newton matrices here are dominated by ``D_hat Kp`` (well conditioned),
    and a dozen multiplies trace and compile in a fraction of the time of
    ``jnp.linalg.solve`` (an LU custom call with pivoting and a custom linear
    solve for its derivatives)."""
    c0 = jnp.cross(a[1], a[2])
    c1 = jnp.cross(a[2], a[0])
    c2 = jnp.cross(a[0], a[1])
    det = a[0] @ c0
    return (c0 * b[0] + c1 * b[1] + c2 * b[2]) / det


def closed_loop_equilibrium(machine: Machine, gains: Gains, mass_offset, q_d, payload=0.0, iterations: int = 3, inertia_offset=0.0):
    """Rest pose ``(..., 3)`` of the closed loop holding the reference ``q_d`` ``(..., 3)``.

    At rest the soil exerts no force (its direction is regularised to zero) and
    friction vanishes, so the pose solves ``tau_cmd(q) = G(q)`` with the plant's
    gravity (payload included) and the command of the mismatched controller:
    ``D_hat(q) Kp (q_d - q) + G_hat(q)`` (acceleration space; ``D_hat`` with
    the model's inertia offset, ``inertia_offset``) or
    ``Kp (q_d - q) + G_hat(q_d)`` (torque space). Newton's method from ``q_d``
    (the offset is micro- to milliradians, so a few iterations reach machine
    precision). Differentiable: the derivative is the implicit one (one Newton
    step with live parameters after the frozen solve).

    ``D`` and ``G`` come from the closed forms of :mod:`exdyn_jax.closed_form`
    (equal to the simulator's recursion to rounding): the tuner's set solves two
    of these per experiment, and the recursion made them cost more tracing and
    compilation than the simulation itself. Leading axes of ``q_d`` are
    vectorised over (one trace for a step's start and end).
    """
    accel = gains.space == "acceleration"

    def equations(params):
        """The residual ``R(q)`` ``(3,)`` N m and its Jacobian for one set of parameters."""
        machine_, kp, offset, q_ref, load, inertia = params
        nominal = nominal_machine(machine_, offset, inertia)
        if accel:
            # G is linear in the masses, so G_hat(q) - G(q) is the gravity of the
            # mass differences: offset * m, and the payload taken away at G4
            diff = dataclasses.replace(machine_, links=dataclasses.replace(machine_.links, mass=machine_.links.mass * offset))
            mismatch = lambda qq: closed_form_gravity(diff, qq, -load)
        else:  # torque space: the model's gravity is taken at the reference
            g_hat = closed_form_gravity(nominal, q_ref)
            mismatch = lambda qq: g_hat - closed_form_gravity(machine_, qq, load)

        def d_hat(q):
            return closed_form_mass_matrix(nominal, q) if accel else jnp.eye(3, dtype=q.dtype)

        def residual(q):
            return d_hat(q) @ (kp * (q_ref - q)) + mismatch(q)

        return residual, jax.jacfwd(residual)

    def solve(machine_, kp, offset, q_ref, load, inertia):
        params = (machine_, kp, offset, q_ref, load, inertia)
        residual, jacobian = equations(jax.lax.stop_gradient(params))
        # Newton with the parameters frozen (unrolled: a few closed-form steps,
        # and no derivative is carried through them) ...
        q = jax.lax.stop_gradient(q_ref)
        for _ in range(iterations):
            jac = jacobian(q)
            q = q - _solve3(jac, residual(q))
        # ... then one more Newton step with the last frozen Jacobian and the live
        # residual: the same value (the residual is zero there) and, by the
        # implicit function theorem, the derivative -J^-1 dR/dparams of the rest pose.
        live_residual, _ = equations(params)
        return q - _solve3(jac, live_residual(q))

    q_d = jnp.asarray(q_d)
    fn = solve
    for _ in range(q_d.ndim - 1):
        fn = jax.vmap(fn, in_axes=(None, None, None, 0, None, None))
    return fn(machine, jnp.asarray(gains.kp), mass_offset, q_d, payload, jnp.asarray(inertia_offset, q_d.dtype))


# ----------------------------------------------------------------------------- simulation


class StepResponses(NamedTuple):
    """Responses of an experiment set (``E`` experiments, ``N`` samples).

    Attributes:
        t: ``(N,)`` s from the step.
        y: ``(E, N)`` the measured quantity minus its starting value: the
            stepped joint's angle (rad) or the edge's displacement along its
            step (m).
        target: ``(E,)`` the final value: the same quantity at the rest pose of
            the stepped reference minus the starting one.
        q: ``(E, N, 3)`` joint angles, rad.
        ram_force_cmd: ``(E, N, 3)`` commanded ram forces, N.
        peak_force_ratio: ``(E, 3)`` largest applied force over its limit.
        saturation_time: ``(E, 3)`` time at a force limit, s.
        diverged: ``(E,)`` bool.
        relief_time, spool_saturation_time: ``(E, 3)`` s, on the hydraulic
            drive: time with a port relief open, time with the spool command
            at its stop (``None`` on the force model).
        pump_limit_time: ``(E,)`` s, time the pump delivered its whole flow
            (hydraulic drive with flow sharing; ``None`` otherwise).
        min_pressure: ``(E, 3)`` lowest chamber pressure per ram, Pa (drive only).
        error_end: ``(E, 3)`` rad, the quasi-static tracking error at the end
            (:func:`quasi_static_error`; ``None`` for a set without moving
            experiments).
    """

    t: Any
    y: Any
    target: Any
    q: Any
    ram_force_cmd: Any
    peak_force_ratio: Any
    saturation_time: Any
    diverged: Any
    relief_time: Any = None
    spool_saturation_time: Any = None
    pump_limit_time: Any = None
    min_pressure: Any = None
    error_end: Any = None


class DragBaseline(NamedTuple):
    """The run of a moving experiment without its step (the response of a step
    during a drag is measured against it).

    Attributes:
        q: ``(N, 3)`` its joint angles, rad.
        error_end: ``(3,)`` its quasi-static tracking error at the end, rad.
    """

    q: Any
    error_end: Any


def drag_reference(machine: Machine, q_operating, step, drag_speed, t) -> Reference:
    """The reference of a step during a drag, sampled at ``t`` ``(N,)`` s.

    The edge of the pose ``q_operating`` ``(3,)`` rad moves along the dig (toward
    the machine, ``-x``) at ``drag_speed`` m/s at the pose's height and bucket
    angle; the joints follow by inverse kinematics, with exact rates and
    accelerations by forward-mode differentiation, and the step ``(3,)`` rad is
    added from ``t = 0``. With ``drag_speed = 0`` this is the held reference
    ``q_operating + step`` exactly (rates and accelerations zero).
    """
    tip0 = tip_position(machine, q_operating)
    phi0 = jnp.sum(q_operating)
    ik0 = inverse_kinematics(machine, tip0[0], tip0[1], phi0, check=False)

    def q_of(tt):  # the path, exactly the pose at t = 0
        return inverse_kinematics(machine, tip0[0] - drag_speed * tt, tip0[1], phi0, check=False) - ik0 + q_operating + step

    def rate(tt):
        return jax.jvp(q_of, (tt,), (jnp.ones_like(tt),))

    def sample(tt):
        (q, qd), (_, qdd) = jax.jvp(rate, (tt,), (jnp.ones_like(tt),))
        return q, qd, qdd

    q, qd, qdd = jax.vmap(sample)(t)
    tip = jax.vmap(lambda qq: tip_position(machine, qq))(q)
    tip_rate = jax.vmap(lambda qq, vv: tip_jacobian(machine, qq) @ vv)(q, qd)
    cart = jnp.concatenate([tip, jnp.sum(q, axis=-1, keepdims=True)], axis=-1)
    cart_rate = jnp.concatenate([tip_rate, jnp.sum(qd, axis=-1, keepdims=True)], axis=-1)
    return Reference(t=t, cartesian=cart, cartesian_rate=cart_rate, q=q, qd=qd, qdd=qdd)


def quasi_static_error(machine: Machine, soil, contact: SoilContact, gains: Gains, nominal: Machine, q_d, qd_d, qdd_d, load_d, cut,
                       delay_s=0.0, iterations: int = 2):
    """The tracking error ``e = q_d - q`` ``(3,)`` rad at which the closed loop
    follows a slowly varying reference: the plant at ``q = q_d - e`` moving with
    the reference's rate ``qd_d`` and acceleration ``qdd_d`` (rad/s, rad/s^2)
    needs exactly the torque that the controller (model ``nominal``, the
    desired load ``load_d`` ``(3,)`` N m) commands there, the soil (cut length
    ``cut`` m, its payload's weight at G4) acting on both.

    What a moving experiment's response settles to: the difference of this
    error between the run with the step and the run without it. ``delay_s``
    is the measurement's delay (the controller sees ``q - qd_d delay_s``).
    The rams' force limits are not applied, nor the payload's inertia (its
    torque ``m r^2 qdd_d`` is tens of N m on a drag, the same in both runs).
    The dynamics are the closed forms of :mod:`exdyn_jax.closed_form` (cheap to
    compile, equal to the recursion to rounding). Fixed-point steps from zero
    with the loop's stiffness ``D_hat(q_d) Kp`` (acceleration space) or ``Kp``
    (torque space) as the Jacobian: the other terms' dependence on ``e`` is of
    the order of gravity's stiffness, a hundredth of the loop's, so each step
    gains about two digits.
    """
    kp, kd, kf = jnp.asarray(gains.kp), jnp.asarray(gains.kd), jnp.asarray(gains.kf)
    accel = gains.space == "acceleration"
    stiffness = closed_form_mass_matrix(nominal, q_d) * kp[None, :] if accel else jnp.diag(kp)
    held = payload_mass(soil, contact, cut)

    def inverse(m, q, qd, qdd, load=0.0):  # D qdd + C qd + G + B (- J^T f as the load)
        return (closed_form_mass_matrix(m, q) @ qdd + closed_form_coriolis_matrix(m, q, qd) @ qd + closed_form_gravity(m, q, load)
                + friction_torques(m, qd))

    def residual(e):
        q = q_d - e
        jac = tip_jacobian(machine, q)
        f = tip_force(soil, contact, tip_position(machine, q), jac @ qd_d, cut)
        load = -(jac.T @ f)
        need = inverse(machine, q, qd_d, qdd_d, held) + load
        q_m, qd_m = q - qd_d * delay_s, qd_d - qdd_d * delay_s
        e_m, ed_m = q_d - q_m, qd_d - qd_m
        force = load_d + kf * (load - load_d)
        if accel:
            v = qdd_d + kd * ed_m + kp * e_m
            command = (closed_form_mass_matrix(nominal, q_m) @ v + closed_form_coriolis_matrix(nominal, q_m, qd_m) @ qd_m
                       + closed_form_gravity(nominal, q_m) + friction_torques(nominal, qd_m) + force)
        else:
            command = inverse(nominal, q_d, qd_d, qdd_d) + force + kp * e_m + kd * ed_m
        return command - need

    e = jnp.zeros_like(q_d)
    for _ in range(iterations):
        e = e - _solve3(stiffness, residual(e))
    return e


def drag_ground(machine: Machine, ex: StepExperiments):
    """The ground line of a moving experiment (one row ``ex``), m: ``ex.depth``
    above the edge of its pose, along which it drags."""
    return tip_position(machine, ex.q_operating)[1] + ex.depth


class DragInputs(NamedTuple):
    """What a moving experiment needs besides the gains (:func:`drag_inputs`;
    without a leading axis inside :func:`one_step`).

    Attributes:
        ref: its :class:`~exdyn_jax.reference.Reference` ``(N, ...)``, the step included.
        free: the same drag without the step at the start and the end
            (:class:`~exdyn_jax.reference.Reference` of 2 samples).
        load_d_end: the desired load at the end with the step, ``(3,)`` N m.
        load_free: the desired load without it at the start, ``(3,)`` N m.
    """

    ref: Any
    free: Any
    load_d_end: Any
    load_free: Any


@functools.partial(jax.jit, static_argnames=("n",))
def _drag_inputs(machine, soil, contact, experiments: StepExperiments, n: int, rate):
    dtype = jnp.result_type(experiments.q_operating)
    t = jnp.arange(n, dtype=dtype) / rate

    def one(ex):
        speed = ex.drag_speed
        con = dataclasses.replace(contact, ground_height=drag_ground(machine, ex))
        nominal = nominal_machine(machine, ex.mass_offset, _or(ex.inertia_offset, 0.0, dtype), _or(ex.friction_scale, 1.0, dtype))
        ref = drag_reference(machine, ex.q_operating, ex.step, speed, t)
        ends = jnp.asarray([0, n - 1])
        free = drag_reference(machine, ex.q_operating, jnp.zeros_like(ex.step), speed, t[ends])
        _, load_d = desired_load(soil, con, nominal, ref)
        # the desired cut starts at zero: the load at the start is the cutting term's alone
        _, load_free = desired_load(soil, con, nominal, free)
        return DragInputs(ref, free, load_d[-1], load_free[0])

    return jax.vmap(one)(experiments)


def drag_inputs(machine: Machine, soil, contact: SoilContact, experiments: StepExperiments, duration: float, rate: float) -> DragInputs | None:
    """The references and desired loads of ``experiments`` for ``duration`` s at
    ``rate`` Hz (:class:`DragInputs` with a leading axis ``E``), or ``None``
    for a set without a ``drag_speed``. They do not depend on the gains, so
    the tuner makes them once (and they stay out of its program)."""
    if experiments.drag_speed is None:
        return None
    return _drag_inputs(machine, soil, contact, experiments, int(round(duration * rate)) + 1, float(rate))


def drag_baselines(experiments: StepExperiments):
    """The step-free runs that the moving experiments of ``experiments`` are
    measured against: one per distinct pose and condition, noise-free.

    Returns:
        ``(baselines, index)``: a :class:`StepExperiments` of the baselines (or
        ``None`` when no experiment is moving) and ``(E,)`` int, each
        experiment's baseline (0 for the experiments at rest: unused).
    """
    e = len(experiments)
    index = np.zeros(e, int)
    if experiments.drag_speed is None or not np.any(experiments.moving):
        return None, index
    # what makes two step-free runs the same: the pose and the condition
    condition = np.column_stack([np.asarray(experiments.q_operating, float)] + [
        experiments._column(c, 0.0)[:, None] for c in ("mass_offset", "payload", "depth", "inertia_offset", "friction_scale", "drag_speed")])
    moving = np.flatnonzero(experiments.moving)
    _, first, which = np.unique(condition[moving], axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # the baselines in the order of their first experiment
    rows = moving[first[order]]
    index[moving] = np.argsort(order)[which.reshape(-1)]
    take = lambda x: None if x is None else np.asarray(x)[rows]  # noqa: E731
    b = len(rows)
    baselines = StepExperiments(
        q_operating=take(experiments.q_operating), step=np.zeros((b, 3)), mass_offset=take(experiments.mass_offset),
        payload=take(experiments.payload), depth=take(experiments.depth), inertia_offset=take(experiments.inertia_offset),
        friction_scale=take(experiments.friction_scale),
        edge_step=None if experiments.edge_step is None else np.zeros((b, 2)),
        noise_q=None if experiments.noise_q is None else np.zeros(b), noise_qd=None if experiments.noise_qd is None else np.zeros(b),
        seed=None if experiments.seed is None else take(experiments.seed), drag_speed=take(experiments.drag_speed),
        joint=tuple(0 for _ in rows), nominal=tuple(False for _ in rows),
        labels=tuple(f"baseline of {experiments.labels[i]}" for i in rows), delay=experiments.delay)
    return baselines, index


def _or(value, default, dtype):
    return jnp.asarray(default, dtype) if value is None else value


def one_step(machine, soil, contact, gains, ex: StepExperiments, joint_onehot, *, rate, n, substeps,
             actuator: str = "force", inner=None, drag: DragInputs | None = None,
             baseline: DragBaseline | None = None) -> StepResponses:
    """One experiment (``ex``: a single row of a :class:`StepExperiments`, its
    leaves without the leading axis; ``joint_onehot`` ``(3,)``, zeros for an
    edge step) for ``n`` samples at ``rate`` Hz on ``actuator`` (``inner``: the
    drive's :class:`~exdyn_jax.inner_loop.InnerLoop`, ``None`` for its default).
    Returns its :class:`StepResponses` without the leading axis and with
    ``t = None``.

    A moving experiment (``ex.drag_speed > 0``; ``drag``, its row of
    :func:`drag_inputs`, is then needed) starts on its drag
    (:func:`drag_reference`) at the quasi-static tracking error of the
    step-free reference (:func:`quasi_static_error`), moving, with the cut
    length of its payload and, on the drive, the valves in steady flow
    (:func:`exdyn_jax.hydraulics.flowing_state`); its response is measured
    against ``baseline`` (the same run without the step, :func:`drag_baselines`)
    and its final value is the difference of the two runs' quasi-static
    errors at the end."""
    dtype = jnp.result_type(ex.q_operating)
    q_op, payload, depth = ex.q_operating, ex.payload, ex.depth
    q_d = q_op + ex.step
    inertia = _or(ex.inertia_offset, 0.0, dtype)
    friction = _or(ex.friction_scale, 1.0, dtype)
    cut0 = _payload_cut(soil, payload)
    # what the plant carries: a full bucket's volume is capped by a smooth min
    # (soil_volume), a little below density * b h cut0
    held = payload_mass(soil, contact, cut0)
    # friction vanishes at rest; the model's inertias weigh the PD term (D_hat Kp e)
    q_start, q_end = closed_loop_equilibrium(machine, gains, ex.mass_offset, jnp.stack([q_op, q_d]), held,
                                             inertia_offset=inertia)
    # the ground line is placed once, relative to the edge at rest: geometry, not a
    # function of the gains (its tangent would reach every soil-force evaluation)
    z_edge = jax.lax.stop_gradient(tip_position(machine, q_start)[1])
    ground = jnp.where(depth > 0, z_edge + depth, z_edge - FREE_AIR_CLEARANCE)
    con = dataclasses.replace(contact, ground_height=ground)
    t = jnp.arange(n, dtype=dtype) / rate
    noisy = ex.noise_q is not None
    ctrl = Controller(gains=gains, mass_offset=ex.mass_offset, inertia_offset=inertia, friction_scale=friction,
                      noise_q=jnp.broadcast_to(_or(ex.noise_q, 0.0, dtype), (3,)),
                      noise_qd=jnp.broadcast_to(_or(ex.noise_qd, 0.0, dtype), (3,)), inner=inner, delay=ex.delay)
    key = jax.random.PRNGKey(_or(ex.seed, 0, jnp.uint32)) if noisy else None
    hydraulic = actuator == "hydraulic"
    q0, qd0, drive0 = q_start, jnp.zeros(3, dtype), None
    moving = drag is not None
    if not moving:  # at rest: the held reference
        tip = tip_position(machine, q_d)
        cart = jnp.stack([tip[0], tip[1], jnp.sum(q_d)])
        zeros = jnp.zeros((n, 3), dtype)
        ref = Reference(t=t, cartesian=jnp.broadcast_to(cart, (n, 3)), cartesian_rate=zeros, q=jnp.broadcast_to(q_d, (n, 3)),
                        qd=zeros, qdd=zeros)
    else:
        is_moving = ex.drag_speed > 0
        ref, free = drag.ref, drag.free  # the held reference where at rest
        con = dataclasses.replace(con, ground_height=jnp.where(is_moving, drag_ground(machine, ex), con.ground_height))
        nominal = controller_model(machine, ctrl)
        delay_s = 1.0 / rate if ex.delay else 0.0
        # start moving, at the step-free drag's quasi-static error
        e0 = quasi_static_error(machine, soil, con, gains, nominal, free.q[0], free.qd[0], free.qdd[0], drag.load_free, cut0, delay_s,
                                iterations=1)
        q0 = jnp.where(is_moving, free.q[0] - e0, q_start)
        qd0 = jnp.where(is_moving, free.qd[0], qd0)
        if hydraulic:  # the valves in the steady flow of the drag
            f_tip = tip_force(soil, con, tip_position(machine, q0), tip_jacobian(machine, q0) @ qd0, cut0)
            need = inverse_dynamics(machine, q0, qd0, free.qdd[0], f_tip=f_tip, payload_mass=held) / ram_lever_arms(machine, q0)
            flowing = flowing_state(machine, q0, qd0, need)
            rest = rest_state(machine, q_start, held).drive
            drive0 = DriveState(*(jnp.where(is_moving, a, b) for a, b in zip(flowing, rest)))
    # vmapped over the experiments; the drive's stages scanned (as its batches)
    options = SimOptions.vmapped(substeps=substeps, **({"stages": "scan"} if hydraulic else {}))
    res = simulate(
        machine, soil, con, ctrl, ref, q0=q0, qd0=qd0, cut0=cut0, drive0=drive0, key=key,
        actuator=actuator, options=options,
    )
    y = res.q @ joint_onehot - q_start @ joint_onehot
    target = (q_end - q_start) @ joint_onehot
    if ex.edge_step is not None:  # edge steps: the displacement along the step's direction
        length = jnp.linalg.norm(ex.edge_step)
        is_edge = length > 0
        unit = ex.edge_step / jnp.where(is_edge, length, 1.0)
        tip0 = tip_position(machine, q_start)
        y = jnp.where(is_edge, (res.tip - tip0) @ unit, y)
        target = jnp.where(is_edge, (tip_position(machine, q_end) - tip0) @ unit, target)
    e_end = None
    if moving:
        e_end = quasi_static_error(machine, soil, con, gains, nominal, ref.q[-1], ref.qd[-1], ref.qdd[-1], drag.load_d_end,
                                   res.cut[-1], delay_s)
    if moving and baseline is not None:
        y, target = against_baseline(machine, ex, joint_onehot, drag, res.q, e_end, baseline, y, target)
    sm = res.summary
    d = sm.drive if hydraulic else None
    return StepResponses(None, y, target, res.q, res.ram_force_cmd, sm.peak_force_ratio, sm.saturation_time, sm.diverged,
                         relief_time=None if d is None else d.relief_time,
                         spool_saturation_time=None if d is None else d.spool_saturation_time,
                         pump_limit_time=None if d is None else d.pump_limit_time,
                         min_pressure=None if d is None else d.min_pressure,
                         error_end=e_end)


def against_baseline(machine: Machine, ex: StepExperiments, joint_onehot, drag: DragInputs, q, error_end, baseline: DragBaseline, y,
                     target):
    """A moving experiment's response and final value (one row ``ex``; ``y``
    ``(N,)`` and ``target`` are returned unchanged where it is at rest).

    The response is the measured quantity of the run (joint angles ``q``
    ``(N, 3)``) minus that of its step-free run ``baseline``: the stepped
    joint's angle, or the edge's displacement along the edge step. The final
    value is the same difference between the two runs' quasi-static poses at
    the end, ``q_d - e`` (``error_end`` and the baseline's).
    """
    is_moving = ex.drag_speed > 0
    end_step = drag.ref.q[-1] - error_end
    end_free = drag.free.q[-1] - baseline.error_end
    y_move = (q - baseline.q) @ joint_onehot
    target_move = (end_step - end_free) @ joint_onehot
    if ex.edge_step is not None:
        length = jnp.linalg.norm(ex.edge_step)
        is_edge = length > 0
        unit = ex.edge_step / jnp.where(is_edge, length, 1.0)
        tips = jax.vmap(lambda a, b: tip_position(machine, a) - tip_position(machine, b))(q, baseline.q)
        y_move = jnp.where(is_edge, tips @ unit, y_move)
        target_move = jnp.where(is_edge, (tip_position(machine, end_step) - tip_position(machine, end_free)) @ unit, target_move)
    return jnp.where(is_moving, y_move, y), jnp.where(is_moving, target_move, target)


def group_onehot(experiments: StepExperiments, dtype):
    """``(E, 3)`` the stepped joint of each experiment, one-hot (zeros for edge steps)."""
    return jax.nn.one_hot(jnp.asarray(experiments.joint), 3, dtype=dtype)


@functools.partial(jax.jit, static_argnames=("duration", "rate", "substeps", "actuator"))
def _simulate_steps(machine, soil, contact, gains, experiments: StepExperiments, duration: float, rate: float, substeps: int,
                    actuator: str = "force", inner=None, drag=None):
    """The step responses of every experiment of ``experiments`` with ``gains``,
    ``duration`` s at ``rate`` Hz (``substeps`` RK4 steps per period): the
    primal simulation that the derivative-free tuner runs. ``drag`` (leading
    axis ``E``): the moving experiments' inputs; their responses are still
    the raw ones here (:func:`with_baselines` measures them)."""
    n = int(round(duration * rate)) + 1
    onehot = group_onehot(experiments, jnp.result_type(experiments.q_operating))
    run = functools.partial(one_step, machine, soil, contact, gains, rate=rate, n=n, substeps=substeps, actuator=actuator,
                            inner=inner)
    out = jax.vmap(lambda ex, oh, d: run(ex, oh, drag=d))(experiments, onehot, drag)
    return out._replace(t=jnp.arange(n, dtype=out.y.dtype) / rate)


class DragSetup(NamedTuple):
    """What the moving experiments of a set need for one horizon
    (:func:`drag_setup`).

    Attributes:
        runs: the set with its step-free runs (:func:`drag_baselines`)
            appended: what is simulated.
        drag: the :class:`DragInputs` of ``runs``.
        index: ``(E,)`` the row of ``runs`` each experiment is measured
            against (its own where it is at rest: unused).
    """

    runs: Any
    drag: Any
    index: Any

    def experiment_inputs(self) -> DragInputs:
        """The :class:`DragInputs` of the experiments alone (the first ``E`` rows of ``drag``)."""
        return jax.tree_util.tree_map(lambda x: x[:len(self.index)], self.drag)


def drag_setup(machine: Machine, soil, contact: SoilContact, experiments: StepExperiments, duration: float, rate: float) -> DragSetup | None:
    """The :class:`DragSetup` of ``experiments`` (``contact`` as the
    experiments use it, :func:`step_contact`), or ``None`` when none of
    them moves."""
    if experiments.drag_speed is None or not np.any(experiments.moving):
        return None
    baselines, index = drag_baselines(experiments)
    e = len(experiments)
    numeric = {f.name: np.concatenate([np.asarray(getattr(experiments, f.name)), np.asarray(getattr(baselines, f.name))])
               for f in dataclasses.fields(StepExperiments)
               if not f.metadata.get("static") and getattr(experiments, f.name) is not None}
    runs = dataclasses.replace(experiments, **numeric, joint=experiments.joint + baselines.joint,
                               nominal=experiments.nominal + baselines.nominal, labels=experiments.labels + baselines.labels)
    index = np.where(experiments.moving, e + index, np.arange(e))
    return DragSetup(runs, drag_inputs(machine, soil, contact, runs, duration, rate), jnp.asarray(index))


def simulate_runs(machine, soil, contact, gains, setup: DragSetup, duration: float, rate: float, substeps: int, actuator: str = "force",
                  inner=None) -> StepResponses:
    """The raw responses of ``setup.runs`` with ``gains`` (the program that
    :func:`simulate_steps` runs for this set, so the two share its compilation);
    ``contact`` as the experiments use it (:func:`step_contact`)."""
    return _simulate_steps(machine, soil, contact, gains, setup.runs, float(duration), float(rate), int(substeps), actuator, inner,
                           setup.drag)


def baseline_of(setup: DragSetup, runs: StepResponses) -> DragBaseline:
    """Each experiment's :class:`DragBaseline` ``(E, ...)`` from the responses
    of ``setup.runs``."""
    return DragBaseline(q=runs.q[setup.index], error_end=runs.error_end[setup.index])


@jax.jit
def with_baselines(machine, experiments: StepExperiments, setup: DragSetup, runs: StepResponses) -> StepResponses:
    """The responses of ``experiments`` from those of ``setup.runs``: the
    first ``E`` rows, with the moving experiments measured against their
    step-free runs (:func:`against_baseline`)."""
    e = len(experiments)
    own = jax.tree_util.tree_map(lambda x: x[:e], runs._replace(t=None))  # every other field is per run
    onehot = group_onehot(experiments, own.y.dtype)
    y, target = jax.vmap(functools.partial(against_baseline, machine))(experiments, onehot, setup.experiment_inputs(), own.q, own.error_end,
                                                                       baseline_of(setup, runs), own.y, own.target)
    return own._replace(t=runs.t, y=y, target=target)


def step_contact(contact: SoilContact | None = None) -> SoilContact:
    """The contact used by the experiments: ``contact`` (default settings if
    ``None``) with the payload switched on, so that soil in the bucket weighs."""
    contact = SoilContact() if contact is None else contact
    return dataclasses.replace(contact, payload=True)


def simulate_steps(
    machine: Machine,
    soil: AlekseevaSoil,
    gains: Gains,
    experiments: StepExperiments,
    *,
    contact: SoilContact | None = None,
    duration: float = 0.3,
    rate: float = 1000.0,
    substeps: int | None = None,
    actuator: str = "force",
    inner=None,
) -> StepResponses:
    """Run every experiment of the set for one set of gains (jit, vmapped over
    the experiments; differentiable with respect to the gains and every numeric
    leaf). ``duration`` s at the controller ``rate`` Hz, ``substeps`` RK4 steps
    per control period (default: 1 on the force model, the drive's step
    :func:`exdyn_jax.hydraulics.drive_substeps` on the hydraulic drive).
    ``soil`` is what an engaged bucket digs and what weighs in it. ``actuator``
    is ``"force"`` (the paper's ideal rams) or ``"hydraulic"`` (the drive of
    ``machine.hydraulics``, started at the rest pressures that hold the pose and
    the payload, with the inner loop ``inner``, default
    :func:`~exdyn_jax.inner_loop.default_inner_loop`)."""
    if not (duration > 0 and rate > 0):
        raise ExperimentError(f"duration and rate must be positive, got {duration} s and {rate} Hz")
    if len(experiments) == 0:
        raise ExperimentError("experiments: the set is empty")
    substeps = experiment_substeps(actuator, rate) if substeps is None else int(substeps)
    contact, duration, rate = step_contact(contact), float(duration), float(rate)
    setup = drag_setup(machine, soil, contact, experiments, duration, rate)
    if setup is None:
        return _simulate_steps(machine, soil, contact, gains, experiments, duration, rate, substeps, actuator, inner)
    runs = _simulate_steps(machine, soil, contact, gains, setup.runs, duration, rate, substeps, actuator, inner, setup.drag)
    return with_baselines(machine, experiments, setup, runs)


def experiment_substeps(actuator: str, rate: float) -> int:
    """RK4 steps per control period of the experiments: one on the force model
    (its 1 ms step), the drive's own step on the hydraulic drive."""
    if actuator not in ACTUATORS:
        raise ExperimentError(f"actuator: must be one of {ACTUATORS}, got {actuator!r}")
    return drive_substeps(1.0 / rate) if actuator == "hydraulic" else 1


def scenario_steps(scenario: Scenario, experiments: StepExperiments, *, duration: float = 0.3) -> StepResponses:
    """:func:`simulate_steps` on a scenario: its machine, soil, contact (with the
    payload switched on, :func:`step_contact`), controller gains, rate and
    substeps, ``duration`` s per step. Each experiment's own mass offset
    replaces the controller's; the scenario's plan only places the poses
    (:func:`scenario_experiments`)."""
    if scenario.soil is None:
        raise ExperimentError("scenario: the step experiments need a soil (the engaged bucket and the payload); got None")
    return simulate_steps(scenario.machine, scenario.soil, scenario.controller.gains, experiments, contact=scenario.contact,
                          duration=duration, rate=scenario.rate, substeps=scenario.substeps)


def scenario_experiments(scenario: Scenario, *, robust: bool = True, **options) -> StepExperiments:
    """The step experiments of a scenario: :func:`robust_experiments` (or, with
    ``robust=False``, :func:`nominal_experiments`) of its machine along the drag
    of its plan; ``options`` go to that function."""
    make = robust_experiments if robust else nominal_experiments
    return make(scenario.machine, scenario.plan, **options)


__all__ = [
    "ACTUATORS",
    "Condition",
    "DragBaseline",
    "DragInputs",
    "DragSetup",
    "drag_ground",
    "drag_inputs",
    "drag_setup",
    "drag_baselines",
    "against_baseline",
    "baseline_of",
    "with_baselines",
    "simulate_runs",
    "drag_reference",
    "quasi_static_error",
    "DEFAULT_STEP_SIZES",
    "EXPERIMENT_SETS",
    "REALISTIC_CONDITIONS",
    "REALISTIC_EDGE_STEPS",
    "REALISTIC_JOINT_STEPS_DEG",
    "REALISTIC_NOISE_Q",
    "REALISTIC_NOISE_QD",
    "experiment_set",
    "set_summary",
    "full_bucket",
    "realistic_experiments",
    "EDGE",
    "GROUP_NAMES",
    "JOINT_NAMES",
    "ExperimentError",
    "StepExperiments",
    "StepResponses",
    "experiment_substeps",
    "group_onehot",
    "one_step",
    "closed_loop_equilibrium",
    "dig_poses",
    "make_experiments",
    "nominal_experiments",
    "robust_experiments",
    "scenario_experiments",
    "scenario_steps",
    "simulate_steps",
    "step_contact",
]
