"""Kinematics: DH frames vs the planar chain, tip Jacobian, inverse kinematics,
reach errors and the workspace of the default machine."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from exdyn_jax import kinematics as kin
from exdyn_jax.kinematics import ReachError

# compiled once per module (eager dispatch compiles every primitive separately)
_tip = jax.jit(kin.tip_position)
_tips = jax.jit(jax.vmap(kin.tip_position, in_axes=(None, 0)))
_frames = jax.jit(kin.frames)
_frames_b = jax.jit(jax.vmap(kin.frames, in_axes=(None, 0)))


def _grid(machine, n=7, margin=0.0):
    lo = np.asarray(machine.joints.lower) + margin
    hi = np.asarray(machine.joints.upper) - margin
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _rot_z(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_dh_transform_matches_corrected_eq1():
    """Row 3 is [0, sin alpha, cos alpha, d] (the printed (3,2) 'sin theta' is a typo)."""
    th, a, al, d = 0.7, 1.3, 0.4, 0.2
    A = np.asarray(kin.dh_transform(th, a, al, d))
    ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
    want = np.array(
        [[ct, -ca * st, sa * st, a * ct], [st, ca * ct, -sa * ct, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
    )
    np.testing.assert_allclose(A, want, atol=1e-15)
    # a proper rigid transform
    np.testing.assert_allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-15)


def test_dh_frames_tip_equals_planar_tip(machine):
    chain = jax.jit(jax.vmap(lambda q: jnp.stack(kin.joint_positions(machine, q))))
    q = _grid(machine, 5)
    qf = np.concatenate([np.zeros((len(q), 1)), q], axis=1)
    F = np.asarray(_frames_b(machine, qf))
    assert F.shape == (len(q), 5, 4, 4)
    np.testing.assert_allclose(F[:, 0], np.broadcast_to(np.eye(4), (len(q), 4, 4)), atol=0)
    xz = np.asarray(_tips(machine, q))
    np.testing.assert_allclose(F[:, -1, 0, 3], xz[:, 0], atol=1e-12)
    np.testing.assert_allclose(F[:, -1, 2, 3], xz[:, 1], atol=1e-12)
    np.testing.assert_allclose(F[:, :, 1, 3], 0.0, atol=1e-12)  # the digging plane is y0 = 0
    # every joint origin O1..O4 agrees with the planar chain
    O = np.asarray(chain(q))  # (n, 4, 2)
    np.testing.assert_allclose(F[:, 1:, 0, 3], O[:, :, 0], atol=1e-12)
    np.testing.assert_allclose(F[:, 1:, 2, 3], O[:, :, 1], atol=1e-12)
    # the boom foot is at (a1, 0)
    np.testing.assert_allclose(O[:, 0], np.broadcast_to([0.05, 0.0], (len(q), 2)), atol=1e-15)
    # tip_position_3d is the last frame origin
    p3 = np.asarray(jax.jit(kin.tip_position_3d)(machine, qf[3]))
    np.testing.assert_allclose(p3, F[3, -1, :3, 3], atol=1e-15)


def test_dh_positive_angle_raises_tip(machine):
    """Positive angles are counter-clockwise with x0 to the right: raising the boom lifts the tip."""
    q = np.array([0.0, -1.0, -1.0])
    z0 = _tip(machine, q)[1]
    z1 = _tip(machine, q + np.array([0.1, 0.0, 0.0]))[1]
    assert z1 > z0
    # a straight chain along x0
    np.testing.assert_allclose(_tip(machine, np.zeros(3)), [0.05 + 5.16 + 2.59 + 1.33, 0.0], atol=1e-14)


@pytest.mark.parametrize("theta1", [0.3, -1.2, 2.5])
def test_swing_rotates_about_z0(machine, theta1):
    q = np.array([0.4, -1.3, -0.7])
    F0 = np.asarray(_frames(machine, np.concatenate([[0.0], q])))
    F1 = np.asarray(_frames(machine, np.concatenate([[theta1], q])))
    R = _rot_z(theta1)
    for i in range(1, 5):  # frame 0 is the fixed base
        np.testing.assert_allclose(F1[i, :3, 3], R @ F0[i, :3, 3], atol=1e-12)
        np.testing.assert_allclose(F1[i, :3, :3], R @ F0[i, :3, :3], atol=1e-12)
    tip = F1[-1, :3, 3]
    # height unchanged, radius from the swing axis unchanged, azimuth = theta1
    assert abs(tip[2] - F0[-1, 2, 3]) < 1e-12
    assert abs(np.hypot(tip[0], tip[1]) - F0[-1, 0, 3]) < 1e-12
    assert abs(np.arctan2(tip[1], tip[0]) - theta1) < 1e-12


def test_tip_jacobian_equals_autodiff(machine):
    q = _grid(machine, 5)
    J = jax.jit(jax.vmap(lambda qq: kin.tip_jacobian(machine, qq)))(q)
    Jad = jax.jit(jax.vmap(jax.jacfwd(lambda qq: kin.tip_position(machine, qq))))(q)
    assert J.shape == (len(q), 2, 3)
    np.testing.assert_allclose(J, Jad, atol=1e-12)
    # tip velocity is J qd
    qd = np.array([0.3, -0.2, 0.5])
    v = kin.tip_velocity(machine, q[7], qd)
    np.testing.assert_allclose(v, np.asarray(J[7]) @ qd, atol=1e-13)


def test_fk_ik_round_trip_over_joint_range(machine):
    q = _grid(machine, 9)
    tip = np.asarray(_tips(machine, q))
    phi = q.sum(axis=1)
    np.testing.assert_allclose(kin.bucket_angle(q), phi, atol=1e-15)
    q_back = np.asarray(kin.inverse_kinematics(machine, tip[:, 0], tip[:, 1], phi))
    assert q_back.shape == q.shape
    np.testing.assert_allclose(q_back, q, atol=1e-10, rtol=0)
    # unchecked version is the same
    q_un = np.asarray(kin.inverse_kinematics_unchecked(machine, tip[:, 0], tip[:, 1], phi))
    np.testing.assert_allclose(q_un, q, atol=1e-10, rtol=0)


def test_ik_scalar_target(machine):
    q = np.array([0.35, -1.4, -0.9])
    x, z = np.asarray(_tip(machine, q))
    q_back = np.asarray(kin.inverse_kinematics(machine, x, z, q.sum()))
    assert q_back.shape == (3,)
    np.testing.assert_allclose(q_back, q, atol=1e-12)


def test_ik_3d_round_trip(machine):
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    q = rng.uniform(lo, hi, size=(40, 3))
    theta1 = rng.uniform(-3.0, 3.0, size=(40, 1))
    qf = np.concatenate([theta1, q], axis=1)
    tip = np.asarray(jax.jit(jax.vmap(lambda v: kin.tip_position_3d(machine, v)))(qf))
    qf_back = np.asarray(kin.inverse_kinematics_3d(machine, tip, q.sum(axis=1)))
    assert qf_back.shape == (40, 4)
    np.testing.assert_allclose(qf_back, qf, atol=1e-10, rtol=0)


def test_reach_error_unreachable_target(machine):
    with pytest.raises(ReachError) as exc:
        kin.inverse_kinematics(machine, 20.0, 1.5, -1.0)
    msg = str(exc.value)
    assert "out of reach" in msg
    assert "target" in msg and "x = 20.0000 m" in msg and "z = 1.5000 m" in msg and "phi = -1.0000 rad" in msg
    # the annulus is named with the machine's numbers
    assert "2.570" in msg and "7.750" in msg
    assert issubclass(ReachError, ValueError)


def test_reach_error_names_first_bad_target_in_batch(machine):
    q = np.array([[0.2, -1.5, -1.0], [0.1, -1.2, -0.5]])
    tip = np.asarray(_tips(machine, q))
    x = np.array([tip[0, 0], 30.0])
    z = np.array([tip[0, 1], -2.0])
    with pytest.raises(ReachError, match=r"target 1 \(x = 30\.0000 m, z = -2\.0000 m"):
        kin.inverse_kinematics(machine, x, z, q.sum(axis=1))


@pytest.mark.parametrize(
    "q,joint",
    [([0.3, -1.5, 1.0], "theta4"), ([1.2, -1.5, -0.5], "theta2"), ([0.0, -0.2, -1.0], "theta3")],
)
def test_reach_error_outside_joint_limits(machine, q, joint):
    q = np.array(q)
    x, z = np.asarray(_tip(machine, q))
    with pytest.raises(ReachError) as exc:
        kin.inverse_kinematics(machine, x, z, q.sum())
    msg = str(exc.value)
    assert joint in msg and "outside the joint limits" in msg, msg
    j = int(joint[-1]) - 2
    assert f"{q[j]:.4f}" in msg
    lo, hi = float(machine.joints.lower[j]), float(machine.joints.upper[j])
    assert f"[{lo:.4f}, {hi:.4f}]" in msg
    # without the check the (valid) solution is returned
    np.testing.assert_allclose(kin.inverse_kinematics(machine, x, z, q.sum(), check=False), q, atol=1e-10)


def test_ik_under_jit_gives_nan_for_unreachable(machine):
    f = jax.jit(lambda x, z, phi: kin.inverse_kinematics(machine, x, z, phi))
    q = np.asarray(f(20.0, 0.0, 0.0))
    assert q.shape == (3,) and np.all(np.isnan(q[:2]))
    # reachable targets under jit are fine
    q0 = np.array([0.2, -1.5, -1.0])
    x, z = np.asarray(_tip(machine, q0))
    np.testing.assert_allclose(f(x, z, q0.sum()), q0, atol=1e-10)


def test_workspace_extents(machine):
    """Doc: tip x about -0.66..8.91 m, z about -7.96..6.70 m over the joint limits.

    Note: the x numbers of the doc are in x0 (from the swing axis); from the boom
    foot they are a1 = 0.05 m smaller. Checked loosely, in x0.
    """
    q = _grid(machine, 41)
    tip = np.asarray(_tips(machine, q))
    x, z = tip[:, 0], tip[:, 1]
    assert abs(x.min() - (-0.66)) < 0.02 and abs(x.max() - 8.91) < 0.02
    assert abs(z.min() - (-7.96)) < 0.03 and abs(z.max() - 6.70) < 0.03
    # the O3 pin always stays in the annulus used by the reach check
    O3 = np.asarray(jax.jit(jax.vmap(lambda qq: kin.joint_positions(machine, qq).O3))(q)) - np.array([0.05, 0.0])
    r = np.hypot(O3[:, 0], O3[:, 1])
    assert r.min() >= 5.16 - 2.59 and r.max() <= 5.16 + 2.59 + 1e-12
