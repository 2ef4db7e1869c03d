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
from exdyn_jax.controller import Controller, Gains, nominal_machine
from exdyn_jax.closed_form import closed_form_gravity, closed_form_mass_matrix
from exdyn_jax.kinematics import inverse_kinematics, tip_position
from exdyn_jax.machine import Machine
from exdyn_jax.names import GROUP_NAMES, JOINT_NAMES
from exdyn_jax.reference import DigPlan, Reference
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.scenario import Scenario
from exdyn_jax.simulation import simulate
from exdyn_jax.soil import AlekseevaSoil, SoilContact, payload_mass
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
    """

    name: str
    mass_offset: float
    inertia_offset: float
    friction_scale: float
    payload_fraction: float
    depth: float | None


#: The realistic set's conditions. The first is the nominal one: the paper's
#: +10 % model with its inertias scaled alike and a friction estimate 20 % low,
#: empty bucket, free air. The others bracket it: a model heavier and more
#: viscous than the plant; a light model lifting a full bucket it does not know
#: of (the bucket leaving the cut); a model without friction with the edge 5 cm
#: in the soil (the bucket starts at rest there; the soil reacts as it moves).
REALISTIC_CONDITIONS = (
    Condition("nominal model", 0.10, 0.10, 0.8, 0.0, None),
    Condition("heavy model", 0.15, 0.25, 1.3, 0.0, None),
    Condition("light model, full bucket", -0.05, -0.10, 0.5, 1.0, None),
    Condition("frictionless model, in soil", 0.10, 0.0, 0.0, 0.0, 0.05),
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
    if not (noise_q >= 0 and noise_qd >= 0):
        raise ExperimentError(f"noise_q, noise_qd: must be non-negative, got {noise_q}, {noise_qd}")
    poses = dig_poses(machine, plan) if poses is None else poses
    if not poses:
        raise ExperimentError("poses: at least one operating pose is needed")
    bucket = full_bucket(soil, plan)
    lo, hi = np.asarray(machine.joints.lower, float), np.asarray(machine.joints.upper, float)
    cols: dict[str, list] = {k: [] for k in ("q", "step", "edge", "m", "i", "f", "p", "d", "j", "nom", "label")}

    def add(group, pname, q, step, edge, c, nominal, what):
        for qq, which in ((q, "pose"), (q + step, "stepped reference")):
            if np.any(qq < lo) or np.any(qq > hi) or not np.all(np.isfinite(qq)):
                raise ExperimentError(f"{what} at {pname}: the {which} {np.round(qq, 4).tolist()} leaves the joint limits or the reach")
        env = "free air" if c.depth is None else f"soil {c.depth:g} m"
        cols["q"].append(q)
        cols["step"].append(step)
        cols["edge"].append(edge)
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


def _or(value, default, dtype):
    return jnp.asarray(default, dtype) if value is None else value


def one_step(machine, soil, contact, gains, ex: StepExperiments, joint_onehot, *, rate, n, substeps,
             actuator: str = "force", inner=None) -> StepResponses:
    """One experiment (``ex``: a single row of a :class:`StepExperiments`, its
    leaves without the leading axis; ``joint_onehot`` ``(3,)``, zeros for an
    edge step) for ``n`` samples at ``rate`` Hz on ``actuator`` (``inner``: the
    drive's :class:`~exdyn_jax.inner_loop.InnerLoop`, ``None`` for its default).
    Returns its :class:`StepResponses` without the leading axis and with
    ``t = None``."""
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
    tip = tip_position(machine, q_d)
    cart = jnp.stack([tip[0], tip[1], jnp.sum(q_d)])
    t = jnp.arange(n, dtype=dtype) / rate
    zeros = jnp.zeros((n, 3), dtype)
    ref = Reference(t=t, cartesian=jnp.broadcast_to(cart, (n, 3)), cartesian_rate=zeros, q=jnp.broadcast_to(q_d, (n, 3)), qd=zeros, qdd=zeros)
    noisy = ex.noise_q is not None
    ctrl = Controller(gains=gains, mass_offset=ex.mass_offset, inertia_offset=inertia, friction_scale=friction,
                      noise_q=jnp.broadcast_to(_or(ex.noise_q, 0.0, dtype), (3,)),
                      noise_qd=jnp.broadcast_to(_or(ex.noise_qd, 0.0, dtype), (3,)), inner=inner, delay=ex.delay)
    key = jax.random.PRNGKey(_or(ex.seed, 0, jnp.uint32)) if noisy else None
    hydraulic = actuator == "hydraulic"
    # vmapped over the experiments; the drive's stages scanned (as its batches)
    options = SimOptions.vmapped(substeps=substeps, **({"stages": "scan"} if hydraulic else {}))
    res = simulate(
        machine, soil, con, ctrl, ref, q0=q_start, qd0=jnp.zeros(3, dtype), cut0=cut0, key=key,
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
    sm = res.summary
    d = sm.drive if hydraulic else None
    return StepResponses(None, y, target, res.q, res.ram_force_cmd, sm.peak_force_ratio, sm.saturation_time, sm.diverged,
                         relief_time=None if d is None else d.relief_time,
                         spool_saturation_time=None if d is None else d.spool_saturation_time,
                         pump_limit_time=None if d is None else d.pump_limit_time,
                         min_pressure=None if d is None else d.min_pressure)


def group_onehot(experiments: StepExperiments, dtype):
    """``(E, 3)`` the stepped joint of each experiment, one-hot (zeros for edge steps)."""
    return jax.nn.one_hot(jnp.asarray(experiments.joint), 3, dtype=dtype)


@functools.partial(jax.jit, static_argnames=("duration", "rate", "substeps", "actuator"))
def _simulate_steps(machine, soil, contact, gains, experiments: StepExperiments, duration: float, rate: float, substeps: int,
                    actuator: str = "force", inner=None):
    """The step responses of every experiment of ``experiments`` with ``gains``,
    ``duration`` s at ``rate`` Hz (``substeps`` RK4 steps per period): the
    primal simulation that the derivative-free tuner runs."""
    n = int(round(duration * rate)) + 1
    onehot = group_onehot(experiments, jnp.result_type(experiments.q_operating))
    run = functools.partial(one_step, machine, soil, contact, gains, rate=rate, n=n, substeps=substeps, actuator=actuator,
                            inner=inner)
    out = jax.vmap(run)(experiments, onehot)
    return out._replace(t=jnp.arange(n, dtype=out.y.dtype) / rate)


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
    return _simulate_steps(machine, soil, step_contact(contact), gains, experiments, float(duration), float(rate), substeps,
                           actuator, inner)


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
