"""Cross-checks of the four-joint Newton-Euler model (:mod:`exdyn_jax.full_model`).

1. swing locked, it is the digging model (:mod:`exdyn_jax.dynamics`);
2. it satisfies the Euler-Lagrange equations of a Lagrangian built independently
   from the DH frames (:func:`exdyn_jax.kinematics.frames`) by autodiff;
3. its mass matrix and inverse dynamics equal Pinocchio's on the same chain;
4. forward dynamics inverts inverse dynamics and D is symmetric positive definite.

Errors are relative to the largest magnitude of the reference (vector or
matrix), so that near-zero entries do not make the comparison ill-posed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax import dynamics
from exdyn_jax.full_model import (
    full_bias_forces,
    full_energies,
    full_forward_dynamics,
    full_friction_torques,
    full_gravity_torques,
    full_inverse_dynamics,
    full_mass_matrix,
    full_rnea,
)
from exdyn_jax.kinematics import dh_parameters, frames

N_STATES = 64


def rel_err(a, b) -> float:
    """``max |a - b| / max |b|`` (scale-aware relative error)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def batched(f):
    """``jit(vmap(f))``: eager vmap would dispatch (and compile) op by op."""
    return jax.jit(jax.vmap(f))


def random_states(machine, n, seed, *, swing=True):
    """``n`` random ``(q, qd, qdd)`` of the full model, each ``(n, 4)``.

    Digging joints uniform in the joint limits, swing angle uniform in [-pi, pi];
    rates ~ N(0, 1) rad/s, accelerations ~ N(0, 2) rad/s^2. ``swing=False``
    zeroes qd1 and qdd1.
    """
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    q = np.concatenate([rng.uniform(-np.pi, np.pi, (n, 1)), rng.uniform(lo, hi, (n, 3))], axis=1)
    qd = rng.normal(0.0, 1.0, (n, 4))
    qdd = rng.normal(0.0, 2.0, (n, 4))
    if not swing:
        qd[:, 0] = 0.0
        qdd[:, 0] = 0.0
    return q, qd, qdd


# ----------------------------------------------------------------------------- 1. digging model


@pytest.mark.slow
@pytest.mark.parametrize("theta1", [0.0, 0.83, -2.4])
def test_swing_locked_equals_digging_model(machine, theta1):
    q, qd, qdd = random_states(machine, N_STATES, seed=1, swing=False)
    q[:, 0] = theta1
    full = batched(lambda a, b, c: full_rnea(machine, a, b, c))(q, qd, qdd)
    dig = batched(lambda a, b, c: dynamics.rnea(machine, a, b, c))(q[:, 1:], qd[:, 1:], qdd[:, 1:])
    M_full = batched(lambda a: full_mass_matrix(machine, a))(q)
    M_dig = batched(lambda a: dynamics.mass_matrix(machine, a))(q[:, 1:])
    for k in range(N_STATES):
        assert rel_err(full[k, 1:], dig[k]) < 1e-10
        assert rel_err(M_full[k, 1:, 1:], M_dig[k]) < 1e-10


@pytest.mark.parametrize("theta1", [0.0, 0.83])
def test_swing_locked_tip_force_equals_digging_model(machine, theta1):
    """A tip force in the digging plane: (fx, fz) in the digging model is the world
    force ``(fx cos theta1, fx sin theta1, fz)`` of the full model (at theta1 = 0
    simply ``(fx, 0, fz)`` in the x0-z0 plane)."""
    q, qd, qdd = random_states(machine, N_STATES, seed=2, swing=False)
    q[:, 0] = theta1
    f2 = np.random.default_rng(3).normal(0.0, 5e4, (N_STATES, 2))
    f3 = np.stack([f2[:, 0] * np.cos(theta1), f2[:, 0] * np.sin(theta1), f2[:, 1]], axis=1)
    full = batched(lambda a, b, c, f: full_rnea(machine, a, b, c, f_tip=f))(q, qd, qdd, f3)
    dig = batched(lambda a, b, c, f: dynamics.rnea(machine, a, b, c, f_tip=f))(q[:, 1:], qd[:, 1:], qdd[:, 1:], f2)
    for k in range(N_STATES):
        assert rel_err(full[k, 1:], dig[k]) < 1e-10


def test_friction(machine):
    qd = np.array([0.3, -0.2, 0.05, 1.1])
    B = full_friction_torques(machine, qd)
    np.testing.assert_allclose(B[0], machine.swing.viscous * qd[0], rtol=1e-14)
    np.testing.assert_allclose(B[1:], dynamics.friction_torques(machine, qd[1:]), rtol=1e-14)


# ----------------------------------------------------------------------------- 2. Lagrangian


def _lagrangian_parts(machine):
    """Independent T(q, qd) and V(q) from the DH frames (no Newton-Euler code).

    Link velocities come from ``jax.jvp`` of the world COM positions and frame
    rotations in the direction ``qd``; the world angular velocity is the axial
    vector of ``Rdot R^T``.
    """
    lk, sw = machine.links, machine.swing
    a, _ = dh_parameters(machine)
    mass = jnp.concatenate([jnp.reshape(sw.mass, (1,)), lk.mass])
    inertia = jnp.concatenate(
        [jnp.full((1, 3), sw.inertia), jnp.stack([lk.inertia_xx, lk.inertia_yy, lk.inertia_zz], axis=-1)]
    )
    # COM in DH frame i (link 1: on the swing axis)
    s = jnp.concatenate(
        [
            jnp.stack([-a[0], 0.0, 0.0])[None],
            jnp.stack(
                [
                    lk.com_distance * jnp.cos(lk.com_angle) - lk.length,
                    lk.com_distance * jnp.sin(lk.com_angle),
                    jnp.zeros(3),
                ],
                axis=-1,
            ),
        ]
    )

    def poses(q):
        T = frames(machine, q)[1:]
        R = T[:, :3, :3]
        com = jnp.einsum("ijk,ik->ij", R, s) + T[:, :3, 3]
        return R, com

    def kinetic(q, qd):
        (R, com), (Rd, v) = jax.jvp(poses, (q,), (qd,))
        W = jnp.einsum("ijk,ilk->ijl", Rd, R)  # Rdot R^T, skew
        w = jnp.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)
        w_body = jnp.einsum("ikj,ik->ij", R, w)  # R^T w
        return 0.5 * jnp.sum(mass * jnp.sum(v * v, -1)) + 0.5 * jnp.sum(inertia * w_body**2)

    def potential(q):
        return machine.gravity * jnp.sum(mass * poses(q)[1][:, 2])

    return kinetic, potential


@pytest.mark.slow
def test_rnea_equals_lagrangian(machine):
    """``d/dt dL/dqd - dL/dq - J^T f_tip`` by autodiff equals full_rnea."""
    kinetic, potential = _lagrangian_parts(machine)
    L = lambda q, qd: kinetic(q, qd) - potential(q)
    tip = lambda q: frames(machine, q)[-1, :3, 3]

    def lagrange(q, qd, qdd, f):
        p = lambda q_, qd_: jax.grad(L, argnums=1)(q_, qd_)
        # d/dt (dL/dqd) = (d p / d qd) qdd + (d p / d q) qd
        dpdt = jax.jvp(lambda qd_: p(q, qd_), (qd,), (qdd,))[1] + jax.jvp(lambda q_: p(q_, qd), (q,), (qd,))[1]
        return dpdt - jax.grad(L, argnums=0)(q, qd) - jax.jacfwd(tip)(q).T @ f

    q, qd, qdd = random_states(machine, N_STATES, seed=4)
    f = np.random.default_rng(5).normal(0.0, 5e4, (N_STATES, 3))
    ne = batched(lambda a, b, c, d: full_rnea(machine, a, b, c, f_tip=d))(q, qd, qdd, f)
    M = batched(lambda a: full_mass_matrix(machine, a))(q)
    lag = batched(lagrange)(q, qd, qdd, f)
    T, V = batched(lambda a, b: full_energies(machine, a, b))(q, qd)
    T_ref = batched(kinetic)(q, qd)
    V_ref = batched(potential)(q)
    for k in range(N_STATES):
        assert rel_err(ne[k], lag[k]) < 1e-10
        # energies: link-velocity recursion vs. the independent T, and T = qd^T D qd / 2
        assert rel_err(T[k], T_ref[k]) < 1e-12
        assert rel_err(T[k], 0.5 * qd[k] @ M[k] @ qd[k]) < 1e-12
        assert rel_err(V[k], V_ref[k]) < 1e-12
    # gravity torques are the gradient of V
    G = batched(lambda a: full_gravity_torques(machine, a))(q)
    G_ref = batched(jax.grad(potential))(q)
    for k in range(N_STATES):
        assert rel_err(G[k], G_ref[k]) < 1e-12


# ----------------------------------------------------------------------------- 3. Pinocchio


def _pinocchio_chain(pin, machine):
    """The four-joint chain as a ``pin.Model`` (revolute-Z joints in DH order).

    Joint i's frame is DH frame i-1 rotated by theta_i about z_{i-1}, so its
    placement relative to joint i-1 is ``Tx(a_{i-1}) Rx(alpha_{i-1})`` (identity
    for joint 1); body i is DH frame i = joint frame i * ``Tx(a_i) Rx(alpha_i)``.
    """
    a, alpha = (np.asarray(x) for x in dh_parameters(machine))
    lk, sw = machine.links, machine.swing

    def dh_link(i):
        ca, sa = np.cos(alpha[i]), np.sin(alpha[i])
        R = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
        return pin.SE3(R, np.array([a[i], 0.0, 0.0]))

    masses = [float(sw.mass)] + [float(m) for m in np.asarray(lk.mass)]
    coms = [np.array([-a[0], 0.0, 0.0])] + [
        np.array([L * np.cos(s) - ai, L * np.sin(s), 0.0])
        for L, s, ai in zip(np.asarray(lk.com_distance), np.asarray(lk.com_angle), a[1:])
    ]
    inertias = [np.eye(3) * float(sw.inertia)] + [
        np.diag([xx, yy, zz])
        for xx, yy, zz in zip(np.asarray(lk.inertia_xx), np.asarray(lk.inertia_yy), np.asarray(lk.inertia_zz))
    ]
    model = pin.Model()
    parent = 0
    for i in range(4):
        placement = pin.SE3.Identity() if i == 0 else dh_link(i - 1)
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"theta{i + 1}")
        body = dh_link(i).act(pin.Inertia(masses[i], coms[i], inertias[i]))  # DH frame i -> joint i
        model.appendBodyToJoint(parent, body, pin.SE3.Identity())
    model.gravity.linear = np.array([0.0, 0.0, -float(machine.gravity)])
    return model


@pytest.mark.slow
def test_matches_pinocchio(machine):
    pin = pytest.importorskip("pinocchio")
    model = _pinocchio_chain(pin, machine)
    data = model.createData()
    q, qd, qdd = random_states(machine, 200, seed=6)
    f = np.random.default_rng(7).normal(0.0, 5e4, (200, 3))
    M = np.asarray(batched(lambda a: full_mass_matrix(machine, a))(q))
    tau = np.asarray(batched(lambda a, b, c: full_rnea(machine, a, b, c))(q, qd, qdd))
    tau_f = np.asarray(batched(lambda a, b, c, d: full_rnea(machine, a, b, c, f_tip=d))(q, qd, qdd, f))
    B = batched(lambda b: full_friction_torques(machine, b))(qd)
    qdd_fd = np.asarray(batched(lambda a, b, c: full_forward_dynamics(machine, a, b, c))(q, qd, tau + B))
    a4 = float(np.asarray(dh_parameters(machine)[0])[3])
    for k in range(200):
        Mp = pin.crba(model, data, q[k]).copy()
        Mp = np.triu(Mp) + np.triu(Mp, 1).T  # crba fills the upper triangle
        assert rel_err(M[k], Mp) < 1e-9
        assert rel_err(tau[k], pin.rnea(model, data, q[k], qd[k], qdd[k])) < 1e-9
        # tip force: a spatial force on joint 4's body, in joint-4 coordinates, about its origin
        pin.forwardKinematics(model, data, q[k])
        R4 = data.oMi[4].rotation
        f_local = R4.T @ f[k]
        fext = [pin.Force.Zero() for _ in range(model.njoints)]
        fext[4] = pin.Force(f_local, np.cross(np.array([a4, 0.0, 0.0]), f_local))
        tau_p = pin.rnea(model, data, q[k], qd[k], qdd[k], fext)
        assert rel_err(tau_f[k], tau_p) < 1e-9
        # forward dynamics: Pinocchio's ABA has no friction, so add B(qd) to its torque
        assert rel_err(qdd_fd[k], pin.aba(model, data, q[k], qd[k], tau[k])) < 1e-9


# ----------------------------------------------------------------------------- 4. forward dynamics


@pytest.mark.slow
def test_forward_inverts_inverse(machine):
    q, qd, qdd = random_states(machine, N_STATES, seed=8)
    f = np.random.default_rng(9).normal(0.0, 5e4, (N_STATES, 3))
    tau = batched(lambda a, b, c, d: full_inverse_dynamics(machine, a, b, c, f_tip=d))(q, qd, qdd, f)
    qdd_back = batched(lambda a, b, c, d: full_forward_dynamics(machine, a, b, c, d))(q, qd, tau, f)
    # without a tip force, also against a dense solve of D qdd = tau - (C qd + G) - B
    tau0 = batched(lambda a, b, c: full_inverse_dynamics(machine, a, b, c))(q, qd, qdd)
    qdd_back0 = batched(lambda a, b, c: full_forward_dynamics(machine, a, b, c))(q, qd, tau0)
    M = np.asarray(batched(lambda a: full_mass_matrix(machine, a))(q))
    h = batched(lambda a, b: full_bias_forces(machine, a, b))(q, qd)
    B = batched(lambda b: full_friction_torques(machine, b))(qd)
    dense = np.linalg.solve(M, np.asarray(tau0 - h - B)[..., None])[..., 0]
    for k in range(N_STATES):
        assert rel_err(qdd_back[k], qdd[k]) < 1e-10
        assert rel_err(qdd_back0[k], qdd[k]) < 1e-10
        assert rel_err(dense[k], qdd[k]) < 1e-10


def test_mass_matrix_spd(machine):
    q, _, _ = random_states(machine, 256, seed=10)
    M = np.asarray(batched(lambda a: full_mass_matrix(machine, a))(q))
    np.testing.assert_allclose(M, np.swapaxes(M, 1, 2), rtol=0, atol=1e-10 * np.abs(M).max())
    eig = np.linalg.eigvalsh(M)
    assert eig.min() > 0.0
    # the digging block's smallest eigenvalue is about 166 kg m^2 (machine-koivo1996.md)
    assert np.linalg.eigvalsh(M[:, 1:, 1:]).min() > 100.0


@pytest.mark.slow
def test_jit_vmap_grad(machine):
    q, qd, qdd = random_states(machine, 8, seed=11)
    fd = batched(lambda a, b, c: full_forward_dynamics(machine, a, b, c))
    assert fd(q, qd, qdd).shape == (8, 4)
    # gradient with respect to a machine parameter and the state is finite
    loss = lambda m, a: jnp.sum(full_rnea(m, a, qd[0], qdd[0]) ** 2)
    g = jax.jit(jax.grad(loss, argnums=(0, 1)))(machine, q[0])
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(g))
    # d qdd / d tau = D^-1 (forward mode through the Cholesky solve)
    J = jax.jit(jax.jacfwd(lambda t: full_forward_dynamics(machine, q[0], qd[0], t), argnums=0))(qdd[0])
    Minv = np.linalg.inv(np.asarray(full_mass_matrix(machine, q[0])))
    assert rel_err(J, Minv) < 1e-10


def test_dh_twists_match_kinematics(machine):
    from exdyn_jax.full_model import DH_ALPHA

    np.testing.assert_allclose(np.asarray(dh_parameters(machine)[1]), DH_ALPHA, rtol=0, atol=1e-15)
