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
from exdyn_jax.names import JOINT_NAMES
from exdyn_jax.reference import DigPlan, Reference
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.scenario import Scenario
from exdyn_jax.simulation import simulate
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from exdyn_jax.step_response import joint_index


#: Default step sizes per joint, rad: about a quarter of the largest step the
#: second-order design (10 %, 0.1 s) takes at the drag pose without a ram
#: reaching its force limit (0.99, 4.9 and 21 mrad), so that the steps measure
#: the loop and not the force limits.
DEFAULT_STEP_SIZES = (2.5e-4, 1.2e-3, 5.0e-3)

#: Free-air experiments put the ground line this far below the edge, m.
FREE_AIR_CLEARANCE = 50.0


class ExperimentError(ValueError):
    """An experiment set is malformed; the message names the option."""


@pytree_dataclass
class StepExperiments:
    """``E`` joint-step experiments (every numeric leaf has a leading axis ``E``).

    Attributes:
        q_operating: ``(E, 3)`` held reference before the step, rad.
        step: ``(E, 3)`` reference step, rad (one non-zero entry: the stepped joint).
        mass_offset: ``(E,)`` offset of the controller model's link masses (0.1: +10 %).
        payload: ``(E,)`` soil in the bucket that the controller does not model, kg.
        depth: ``(E,)`` ground line above the edge, m (engaged bucket); negative
            means free air.
        joint: ``E`` static stepped-joint indices (0 boom, 1 arm, 2 bucket).
        nominal: ``E`` static flags, true for the nominal experiments (the
            paper's +10 % model, free air, no payload, the drag pose).
        labels: ``E`` static descriptions.
    """

    q_operating: Any
    step: Any
    mass_offset: Any
    payload: Any
    depth: Any
    joint: tuple = static_field(default=())
    nominal: tuple = static_field(default=())
    labels: tuple = static_field(default=())

    def __len__(self) -> int:
        return len(self.joint)

    @property
    def size(self) -> np.ndarray:
        """``(E,)`` signed step of the stepped joint, rad."""
        step = np.asarray(self.step)
        return step[np.arange(len(self)), np.asarray(self.joint, int)]

    @property
    def engaged(self) -> np.ndarray:
        return np.asarray(self.depth) > 0

    def rows(self) -> list[dict[str, Any]]:
        """One plain dict per experiment (for reports)."""
        out = []
        for i in range(len(self)):
            out.append(
                {
                    "label": self.labels[i],
                    "joint": JOINT_NAMES[self.joint[i]],
                    "step_rad": float(self.size[i]),
                    "q_operating_rad": np.asarray(self.q_operating)[i].tolist(),
                    "mass_offset": float(np.asarray(self.mass_offset)[i]),
                    "payload_kg": float(np.asarray(self.payload)[i]),
                    "soil_depth_m": float(max(np.asarray(self.depth)[i], 0.0)),
                    "engaged": bool(self.engaged[i]),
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


def closed_loop_equilibrium(machine: Machine, gains: Gains, mass_offset, q_d, payload=0.0, iterations: int = 3):
    """Rest pose ``(..., 3)`` of the closed loop holding the reference ``q_d`` ``(..., 3)``.

    At rest the soil exerts no force (its direction is regularised to zero) and
    friction vanishes, so the pose solves ``tau_cmd(q) = G(q)`` with the plant's
    gravity (payload included) and the command of the mismatched controller:
    ``D_hat(q) Kp (q_d - q) + G_hat(q)`` (acceleration space) or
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
        machine_, kp, offset, q_ref, load = params
        nominal = nominal_machine(machine_, offset)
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

    def solve(machine_, kp, offset, q_ref, load):
        params = (machine_, kp, offset, q_ref, load)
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
        fn = jax.vmap(fn, in_axes=(None, None, None, 0, None))
    return fn(machine, jnp.asarray(gains.kp), mass_offset, q_d, payload)


# ----------------------------------------------------------------------------- simulation


class StepResponses(NamedTuple):
    """Responses of an experiment set (``E`` experiments, ``N`` samples).

    Attributes:
        t: ``(N,)`` s from the step.
        y: ``(E, N)`` the stepped joint's angle minus its starting value, rad.
        target: ``(E,)`` the final value: rest pose of the stepped reference
            minus the starting one, for the stepped joint, rad.
        q: ``(E, N, 3)`` joint angles, rad.
        ram_force_cmd: ``(E, N, 3)`` commanded ram forces, N.
        peak_force_ratio: ``(E, 3)`` largest applied force over its limit.
        saturation_time: ``(E, 3)`` time at a force limit, s.
        diverged: ``(E,)`` bool.
    """

    t: Any
    y: Any
    target: Any
    q: Any
    ram_force_cmd: Any
    peak_force_ratio: Any
    saturation_time: Any
    diverged: Any


def _one_step(machine, soil, contact, gains, q_op, step, mass_offset, payload, depth, joint_onehot, rate, n, substeps):
    dtype = jnp.result_type(q_op)
    q_d = q_op + step
    q_start, q_end = closed_loop_equilibrium(machine, gains, mass_offset, jnp.stack([q_op, q_d]), payload)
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
    ctrl = Controller(gains=gains, mass_offset=mass_offset)
    res = simulate(
        machine, soil, con, ctrl, ref, q0=q_start, qd0=jnp.zeros(3, dtype), cut0=_payload_cut(soil, payload),
        options=SimOptions.vmapped(substeps=substeps),  # vmapped over the experiments
    )
    y = res.q @ joint_onehot - q_start @ joint_onehot
    target = (q_end - q_start) @ joint_onehot
    s = res.summary
    return y, target, res.q, res.ram_force_cmd, s.peak_force_ratio, s.saturation_time, s.diverged


@functools.partial(jax.jit, static_argnames=("duration", "rate", "substeps"))
def _simulate_steps(machine, soil, contact, gains, experiments: StepExperiments, duration: float, rate: float, substeps: int):
    """The step responses of every experiment of ``experiments`` with ``gains``,
    ``duration`` s at ``rate`` Hz (``substeps`` RK4 steps per period): the
    primal simulation that the derivative-free tuner runs."""
    n = int(round(duration * rate)) + 1
    onehot = jax.nn.one_hot(jnp.asarray(experiments.joint), 3, dtype=jnp.result_type(experiments.q_operating))
    run = functools.partial(_one_step, machine, soil, contact, gains, rate=rate, n=n, substeps=substeps)
    out = jax.vmap(run)(
        experiments.q_operating, experiments.step, experiments.mass_offset, experiments.payload, experiments.depth, onehot
    )
    y, target, q, cmd, ratio, sat, diverged = out
    t = jnp.arange(n, dtype=y.dtype) / rate
    return StepResponses(t, y, target, q, cmd, ratio, sat, diverged)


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
    substeps: int = 1,
) -> StepResponses:
    """Run every experiment of the set for one set of gains (jit, vmapped over
    the experiments; differentiable with respect to the gains and every numeric
    leaf). ``duration`` s at the controller ``rate`` Hz, ``substeps`` RK4 steps
    per control period. ``soil`` is what an engaged bucket digs and what weighs
    in it."""
    if not (duration > 0 and rate > 0):
        raise ExperimentError(f"duration and rate must be positive, got {duration} s and {rate} Hz")
    if len(experiments) == 0:
        raise ExperimentError("experiments: the set is empty")
    return _simulate_steps(machine, soil, step_contact(contact), gains, experiments, float(duration), float(rate), int(substeps))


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
    "DEFAULT_STEP_SIZES",
    "JOINT_NAMES",
    "ExperimentError",
    "StepExperiments",
    "StepResponses",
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
