"""Baseline (b) of the Monte-Carlo benchmark: the digging arm in MuJoCo.

An MJCF of the same three-link planar arm (boom, arm, bucket) built from a
:class:`~exdyn_jax.machine.Machine`, stepped by ``mujoco.rollout`` (multi-threaded
C) with precomputed joint torques: the raw engine speed of a C simulator, with
no controller, soil or rams.

The model:

* bodies ``boom``, ``arm``, ``bucket`` in a chain; the boom foot O1 at
  ``(a1, 0, 0)``, each next joint at ``(a_i, 0, 0)`` in its parent's frame, a
  site ``tip`` at the bucket edge O4 = ``(a4, 0, 0)`` in the bucket frame;
* hinge joints ``theta2``, ``theta3``, ``theta4`` about ``-y`` (the DH joint
  axes z1..z3 point along -y0: frame 1 is turned by alpha1 = 90 deg about x0).
  With that axis a positive hinge angle turns x0 toward z0, which is the
  project's positive sense, and every body frame coincides with its DH link
  direction at zero angle, so **the MuJoCo hinge angles are the DH angles:
  ``qpos = [theta2, theta3, theta4]``, ``qvel = qd``, and the actuator forces
  are the joint torques ``tau``** (no offsets or sign flips);
* centres of mass at ``L (cos sigma, 0, sin sigma)`` from the proximal joint;
  principal moments (``diaginertia``, body x, y, z) = ``(inertia_xx,
  inertia_zz, inertia_yy)``: DH x_i runs along the link (body x), z_i along the
  joint axis (body -y), y_i = z_i x x_i is body z;
* gravity ``(0, 0, -g)``, timestep 1 ms, integrator ``RK4`` (or ``Euler``), no
  contacts (the contact flag off; the optional viewing capsules also have
  ``contype = conaffinity = 0``), no joint
  limits, motor actuators of gear 1 with no control range;
* joint friction: ``damping`` = the machine's viscous friction (MuJoCo's joint
  damping is the same ``-b qd`` force). The smoothed Coulomb term
  ``coulomb tanh(qd / qd_eps)`` has no MuJoCo counterpart (``frictionloss``
  is a constraint-based dry friction, not a tanh), so it is left out: compare
  against our dynamics with ``friction.coulomb = 0``. With ``Euler`` MuJoCo
  integrates the damping implicitly (its default), with ``RK4`` explicitly, as
  our RK4 does.

States follow MuJoCo's ``mjSTATE_FULLPHYSICS`` layout (time, qpos, qvel, ...);
:func:`split_state` extracts ``(q, qd)``. ``rollout`` records the state after
each step, so ``states[:, t]`` is the state at time ``(t + 1) dt``.
"""

from __future__ import annotations

import statistics
import time

import mujoco
import mujoco.rollout
import numpy as np

from exdyn_jax.machine import Machine

__all__ = ["INTEGRATORS", "arm_mjcf", "initial_states", "make_model", "rollout_torques", "split_state", "time_mujoco"]

INTEGRATORS = ("RK4", "Euler")
_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
_JOINTS = ("theta2", "theta3", "theta4")
_BODIES = ("boom", "arm", "bucket")


def _num(x) -> str:
    return repr(float(x))  # shortest exact decimal of the double


def _vec(*xs) -> str:
    return " ".join(_num(x) for x in xs)


def arm_mjcf(
    machine: Machine, integrator: str = "RK4", *, timestep: float = 1e-3, damping: bool = True, geoms: bool = False
) -> str:
    """The MJCF text of the digging arm of ``machine`` (see the module docstring).

    Args:
        machine: the machine (leaves must be scalars / ``(3,)``, not a batch).
        integrator: ``"RK4"`` or ``"Euler"``.
        timestep: s.
        damping: joint damping = ``machine.friction.viscous`` (otherwise none).
        geoms: add a capsule along each link for viewing (off by default: even
            without contacts MuJoCo updates geom poses every stage, about 10 %
            of an RK4 step of this small model).

    Returns:
        the XML string.
    """
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    if not timestep > 0:
        raise ValueError(f"timestep must be positive, got {timestep}")
    lk = machine.links
    length = np.asarray(lk.length, np.float64)
    mass = np.asarray(lk.mass, np.float64)
    ixx, iyy, izz = (np.asarray(v, np.float64) for v in (lk.inertia_xx, lk.inertia_yy, lk.inertia_zz))
    com_d, com_a = np.asarray(lk.com_distance, np.float64), np.asarray(lk.com_angle, np.float64)
    visc = np.asarray(machine.friction.viscous, np.float64) if damping else np.zeros(3)
    for name, v in (("links.length", length), ("links.mass", mass), ("links.com_distance", com_d), ("friction.viscous", visc)):
        if v.shape != (3,):
            raise ValueError(f"{name}: expected shape (3,), got {v.shape} (one machine, not a batch)")

    def body(i: int, pos, inner: str) -> str:
        com = (com_d[i] * np.cos(com_a[i]), 0.0, com_d[i] * np.sin(com_a[i]))
        lines = [
            f'<body name="{_BODIES[i]}" pos="{_vec(*pos)}">',
            f'  <joint name="{_JOINTS[i]}" type="hinge" axis="0 -1 0" damping="{_num(visc[i])}"/>',
            f'  <inertial pos="{_vec(*com)}" mass="{_num(mass[i])}" diaginertia="{_vec(ixx[i], izz[i], iyy[i])}"/>',
        ]
        if geoms:
            lines.append(f'  <geom type="capsule" fromto="0 0 0 {_num(length[i])} 0 0" size="0.08" contype="0" conaffinity="0"/>')
        return "\n".join(lines) + "\n" + inner + "</body>\n"

    tip = f'<site name="tip" pos="{_vec(length[2], 0.0, 0.0)}" size="0.03"/>\n'
    chain = body(0, (float(np.asarray(lk.a1)), 0.0, 0.0), body(1, (length[0], 0.0, 0.0), body(2, (length[1], 0.0, 0.0), tip)))
    motors = "".join(f'  <motor name="tau{i + 2}" joint="{j}" gear="1" ctrllimited="false"/>\n' for i, j in enumerate(_JOINTS))
    g = float(np.asarray(machine.gravity))
    return (
        f'<mujoco model="{machine.name}-digging-arm">\n'
        # inertias come from <inertial> only; the optional capsules are for viewing
        '<compiler angle="radian" inertiafromgeom="false" autolimits="true"/>\n'
        f'<option timestep="{_num(timestep)}" integrator="{integrator}" gravity="0 0 {_num(-g)}">\n'
        '  <flag contact="disable"/>\n'
        "</option>\n"
        f"<worldbody>\n{chain}</worldbody>\n"
        f"<actuator>\n{motors}</actuator>\n"
        "</mujoco>\n"
    )


def make_model(
    machine: Machine, integrator: str = "RK4", *, timestep: float = 1e-3, damping: bool = True, geoms: bool = False
) -> mujoco.MjModel:
    """Compile :func:`arm_mjcf` (same arguments) into an ``MjModel``."""
    return mujoco.MjModel.from_xml_string(arm_mjcf(machine, integrator, timestep=timestep, damping=damping, geoms=geoms))


def initial_states(model: mujoco.MjModel, q0, qd0) -> np.ndarray:
    """Full-physics initial states ``(B, nstate)`` from joint angles and rates ``(B, 3)``."""
    q0, qd0 = np.atleast_2d(np.asarray(q0, np.float64)), np.atleast_2d(np.asarray(qd0, np.float64))
    if q0.shape[1:] != (model.nq,) or qd0.shape != q0.shape:
        raise ValueError(f"q0, qd0: expected matching (B, {model.nq}) arrays, got {q0.shape} and {qd0.shape}")
    data = mujoco.MjData(model)
    out = np.empty((q0.shape[0], mujoco.mj_stateSize(model, _STATE)))
    for b in range(q0.shape[0]):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = q0[b]
        data.qvel[:] = qd0[b]
        mujoco.mj_getState(model, data, out[b], _STATE)
    return out


def split_state(model: mujoco.MjModel, states):
    """``(q, qd)``, each ``(..., nq)``, from full-physics states ``(..., nstate)``.

    The layout is the order of the ``mjtState`` bits: time (1), qpos (nq), qvel (nv), ...
    """
    states = np.asarray(states)
    t = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME)
    return states[..., t : t + model.nq], states[..., t + model.nq : t + model.nq + model.nv]


def rollout_torques(model: mujoco.MjModel, q0, qd0, torques, nthread: int, *, runner=None, datas=None) -> np.ndarray:
    """Roll out ``B`` trajectories under held joint torques.

    Args:
        model: from :func:`make_model`.
        q0, qd0: ``(B, 3)`` initial joint angles (rad) and rates (rad/s).
        torques: ``(B, T, 3)`` joint torques (N m), step ``t`` holds ``torques[:, t]``.
        nthread: worker threads of the pool (0: the calling thread).
        runner, datas: a persistent ``mujoco.rollout.Rollout`` and its ``MjData``
            list (one per thread) to reuse (what :func:`time_mujoco` does);
            when omitted a pool is made for this call and closed after it.

    Returns:
        ``(B, T, nstate)`` full-physics states after each step (:func:`split_state`).
    """
    torques = np.asarray(torques, np.float64)
    if torques.ndim != 3 or torques.shape[2] != model.nu:
        raise ValueError(f"torques: expected shape (B, T, {model.nu}), got {torques.shape}")
    init = initial_states(model, q0, qd0)
    if init.shape[0] != torques.shape[0]:
        raise ValueError(f"torques: batch {torques.shape[0]} does not match q0's {init.shape[0]}")
    if int(nthread) < 0:
        raise ValueError(f"nthread must be >= 0, got {nthread}")
    if datas is None:
        datas = [mujoco.MjData(model) for _ in range(max(1, int(nthread)))]
    if runner is not None:
        state, _ = runner.rollout(model, datas, init, torques)
        return state
    with mujoco.rollout.Rollout(nthread=int(nthread)) as pool:
        state, _ = pool.rollout(model, datas, init, torques)
    return state


def _gravity_torques(model: mujoco.MjModel, q) -> np.ndarray:
    """MuJoCo's gravity torques at rest, ``qfrc_bias`` with ``qvel = 0``, ``(B, 3)``."""
    data = mujoco.MjData(model)
    out = np.empty_like(q)
    for b in range(q.shape[0]):
        data.qpos[:] = q[b]
        data.qvel[:] = 0.0
        mujoco.mj_forward(model, data)
        out[b] = data.qfrc_bias
    return out


def time_mujoco(
    model: mujoco.MjModel, batch: int, steps: int, nthread: int, repeats: int = 3, *, seed: int = 0, chunk: int = 250
) -> dict:
    """Time ``mujoco.rollout`` of ``batch`` trajectories of ``steps`` steps.

    Initial angles are uniform in the middle of the working range (``theta2`` in
    [-0.4, 0.4], ``theta3`` in [-2.0, -1.0], ``theta4`` in [-1.5, 0]) at rest; the
    torques hold each arm's initial gravity load plus N(0, 1 kN m) (no contacts,
    so the content of the torques does not change the cost). A persistent pool
    of ``nthread`` threads and the MjData are made once, outside the timing; one
    untimed rollout of a chunk warms it up.

    ``rollout`` returns every state, ``(batch, steps, nstate)`` doubles (4.6 GB
    for 16384 x 5000), so a run is made of rollouts of ``chunk`` steps, each
    starting from where the previous one ended; the same ``(batch, chunk, 3)``
    torques are reused for every chunk.

    Returns:
        dict: ``batch``, ``steps``, ``nthread``, ``integrator``, ``run_s`` (list),
        ``median_s``, ``best_s``, ``steps_per_s`` (median), ``best_steps_per_s``.
    """
    batch, steps, nthread, repeats, chunk = (int(v) for v in (batch, steps, nthread, repeats, chunk))
    if min(batch, steps, repeats, chunk) < 1 or nthread < 0:
        raise ValueError(
            f"batch, steps, repeats and chunk must be >= 1 and nthread >= 0, got {batch}, {steps}, {repeats}, {chunk}, {nthread}"
        )
    rng = np.random.default_rng(seed)
    q0 = rng.uniform([-0.4, -2.0, -1.5], [0.4, -1.0, 0.0], (batch, 3))
    init = initial_states(model, q0, np.zeros_like(q0))
    chunk = min(chunk, steps)
    torques = _gravity_torques(model, q0)[:, None, :] + rng.normal(0.0, 1e3, (batch, chunk, 3))
    datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
    state = np.empty((batch, chunk, init.shape[1]))
    runs = []
    with mujoco.rollout.Rollout(nthread=nthread) as pool:
        pool.rollout(model, datas, init, torques, state=state)  # warm-up: thread start, first touches
        for _ in range(repeats):
            start = init
            t0 = time.perf_counter()
            for done in range(0, steps, chunk):
                n = min(chunk, steps - done)
                out = state if n == chunk else np.empty((batch, n, init.shape[1]))
                pool.rollout(model, datas, start, torques[:, :n], state=out)
                start = out[:, -1]
            runs.append(time.perf_counter() - t0)
            if not np.all(np.isfinite(start)):
                raise RuntimeError("MuJoCo rollout produced non-finite states")
    med = statistics.median(runs)
    integrator = "RK4" if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 else "Euler"
    return dict(
        batch=batch,
        steps=steps,
        nthread=nthread,
        integrator=integrator,
        run_s=runs,
        median_s=med,
        best_s=min(runs),
        steps_per_s=batch * steps / med,
        best_steps_per_s=batch * steps / min(runs),
    )
