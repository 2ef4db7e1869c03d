"""Rams: stroke limits, Gamma = (dL/dq)^T (diagonal, signs), Gamma against the
statics of the pins, force conversions and limits, holding forces."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from exdyn_jax import dynamics as dyn
from exdyn_jax import rams

_lengths = jax.jit(rams.ram_lengths)
_lengths_b = jax.jit(jax.vmap(rams.ram_lengths, in_axes=(None, 0)))
_jac_b = jax.jit(jax.vmap(rams.ram_jacobian, in_axes=(None, 0)))
_lever_b = jax.jit(jax.vmap(rams.ram_lever_arms, in_axes=(None, 0)))
_gamma_b = jax.jit(jax.vmap(rams.gamma_matrix, in_axes=(None, 0)))
_pins_b = jax.jit(jax.vmap(rams.ram_pins, in_axes=(None, 0)))
_fpk_b = jax.jit(jax.vmap(rams.link_force_PK, in_axes=(None, 0)))
_lever = jax.jit(rams.ram_lever_arms)
_jac = jax.jit(rams.ram_jacobian)
_gamma = jax.jit(rams.gamma_matrix)
_pins = jax.jit(rams.ram_pins)
_vel = jax.jit(rams.ram_velocities)
_torques = jax.jit(rams.ram_torques)
_forces = jax.jit(rams.ram_forces_for_torques)
_clip = jax.jit(rams.clip_ram_forces)
_margin = jax.jit(rams.stroke_margin)
_margin_b = jax.jit(jax.vmap(rams.stroke_margin, in_axes=(None, 0)))
_G = jax.jit(dyn.gravity_torques)

N_GRID = 7  # every batched call uses N_GRID**3 points, so each compiles once


def _grid(machine, n=N_GRID):
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    axes = [np.linspace(lo[i], hi[i], n) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def test_ram_lengths_at_joint_limits_are_stroke_limits(machine):
    """End stops coincide with the joint limits (doc: boom 2.132-3.270, arm
    2.461-3.812, bucket 1.913-2.843 m)."""
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    L_lo = np.asarray(_lengths(machine, lo))
    L_hi = np.asarray(_lengths(machine, hi))
    # boom ram extends with theta2; arm and bucket rams shorten with theta3, theta4
    np.testing.assert_allclose([L_lo[0], L_hi[0]], [2.132, 3.270], atol=1e-3)
    np.testing.assert_allclose([L_hi[1], L_lo[1]], [2.461, 3.812], atol=1e-3)
    np.testing.assert_allclose([L_hi[2], L_lo[2]], [1.913, 2.843], atol=1e-3)
    np.testing.assert_allclose(machine.rams.length_min, [L_lo[0], L_hi[1], L_hi[2]], atol=1e-3)
    np.testing.assert_allclose(machine.rams.length_max, [L_hi[0], L_lo[1], L_lo[2]], atol=1e-3)


def test_stroke_margin_over_the_joint_range(machine):
    q = _grid(machine)
    margin = np.asarray(_margin_b(machine, q))
    assert margin.min() > -1e-3  # inside the end stops (to the 1 mm rounding of the limits)
    # beyond a joint limit the stroke limit is exceeded
    out = np.asarray(_margin(machine, np.asarray(machine.joints.upper) + np.array([0.1, 0.1, 0.1])))
    assert np.all(out < -1e-3)


@pytest.mark.slow
def test_ram_jacobian_is_diagonal_with_documented_signs(machine):
    q = _grid(machine)
    J = np.asarray(_jac_b(machine, q))
    off = J.copy()
    off[:, [0, 1, 2], [0, 1, 2]] = 0.0
    assert np.abs(off).max() < 1e-12
    diag = J[:, [0, 1, 2], [0, 1, 2]]
    assert np.all(diag[:, 0] > 0)  # dL_BE/dth2 > 0
    assert np.all(diag[:, 1] < 0)  # dL_FI/dth3 < 0
    assert np.all(diag[:, 2] < 0)  # dL_JK/dth4 < 0
    # Gamma = J^T, and the lever arms are the diagonal
    np.testing.assert_allclose(_gamma_b(machine, q), np.swapaxes(J, 1, 2), atol=1e-14)
    np.testing.assert_allclose(_lever_b(machine, q), diag, atol=1e-14)
    # each length depends on its own joint only
    n = N_GRID
    L = np.asarray(_lengths_b(machine, q)).reshape(n, n, n, 3)
    np.testing.assert_allclose(L[..., 0], L[:, :1, :1, 0] * np.ones((1, n, n)), atol=1e-13)
    np.testing.assert_allclose(L[..., 1], L[:1, :, :1, 1] * np.ones((n, 1, n)), atol=1e-13)
    np.testing.assert_allclose(L[..., 2], L[:1, :1, :, 2] * np.ones((n, n, 1)), atol=1e-13)


def test_ram_jacobian_equals_finite_differences(machine):
    q = np.array([0.3, -1.4, -0.6])
    J = np.asarray(_jac(machine, q))
    h = 1e-6
    fd = np.stack(
        [(np.asarray(_lengths(machine, q + h * e)) - np.asarray(_lengths(machine, q - h * e))) / (2 * h) for e in np.eye(3)],
        axis=1,
    )
    np.testing.assert_allclose(J, fd, atol=1e-8)


@pytest.mark.slow
def test_gamma_44_equals_statics_at_bucket_pin(machine):
    """Gamma_44 = moment about O3 (= D) of the link force P-K on the bucket at P,
    per unit bucket-ram force (force balance at the massless pin K, eqs. 71-74)."""
    th4 = np.linspace(float(machine.joints.lower[2]), float(machine.joints.upper[2]), N_GRID**3)
    q = np.stack([np.full_like(th4, 0.2), np.full_like(th4, -1.4), th4], axis=1)
    p = _pins_b(machine, q)
    F_pk = np.asarray(_fpk_b(machine, q))
    moment = _cross(np.asarray(p.P) - np.asarray(p.D), F_pk)
    gamma44 = np.asarray(_lever_b(machine, q))[:, 2]
    np.testing.assert_allclose(moment, gamma44, rtol=1e-10, atol=1e-12)
    # doc: the bucket-ram lever is monotone, 0.054 - 0.75 m in magnitude
    step = np.diff(np.abs(gamma44))
    assert np.all(step > 0) or np.all(step < 0)
    assert 0.04 < np.abs(gamma44).min() < 0.07 and 0.7 < np.abs(gamma44).max() < 0.8
    # the pin K is a valid four-bar pin: link lengths are kept
    K, L, P = np.asarray(p.K), np.asarray(p.L), np.asarray(p.P)
    np.testing.assert_allclose(np.linalg.norm(K - L, axis=1), 0.70, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(K - P, axis=1), 0.80, atol=1e-12)


def test_gamma_22_33_are_moment_arms(machine):
    """Gamma_22: signed perpendicular distance from A to the line E->B of the boom
    ram; Gamma_33: that of the arm ram (I->F) about C."""
    q = _grid(machine)
    p = jax.tree_util.tree_map(np.asarray, _pins_b(machine, q))
    lever = np.asarray(_lever_b(machine, q))
    u_b = (p.B - p.E) / np.linalg.norm(p.B - p.E, axis=1, keepdims=True)
    arm_b = _cross(p.B - p.A, u_b)
    np.testing.assert_allclose(lever[:, 0], arm_b, rtol=1e-10)
    # the unsigned distance from A to the line through E and B
    dist = np.abs(_cross(p.B - p.E, p.A - p.E)) / np.linalg.norm(p.B - p.E, axis=1)
    np.testing.assert_allclose(np.abs(lever[:, 0]), dist, rtol=1e-10)
    u_a = (p.F - p.I) / np.linalg.norm(p.F - p.I, axis=1, keepdims=True)
    arm_a = _cross(p.F - p.C, u_a)
    np.testing.assert_allclose(lever[:, 1], arm_a, rtol=1e-10)
    dist = np.abs(_cross(p.F - p.I, p.C - p.I)) / np.linalg.norm(p.F - p.I, axis=1)
    np.testing.assert_allclose(np.abs(lever[:, 1]), dist, rtol=1e-10)
    # App. IV's Gamma_22 = L_O1B sin(rho - theta2 - sigma11), rho = direction of E->B
    rho = np.arctan2(p.B[:, 1] - p.E[:, 1], p.B[:, 0] - p.E[:, 0])
    g22 = 2.71 * np.sin(rho - q[:, 0] - 0.4957)
    np.testing.assert_allclose(lever[:, 0], g22, rtol=1e-10)


def test_pins_follow_the_documented_geometry(machine):
    q = np.array([0.3, -1.2, -0.4])
    p = jax.tree_util.tree_map(np.asarray, _pins(machine, q))
    A = np.array([0.05, 0.0])
    np.testing.assert_allclose(p.A, A, atol=1e-15)
    np.testing.assert_allclose(p.E, A + [0.42, -0.56], atol=1e-15)
    np.testing.assert_allclose(p.B, A + 2.71 * np.array([np.cos(0.3 + 0.4957), np.sin(0.3 + 0.4957)]), atol=1e-14)
    t23 = 0.3 - 1.2
    np.testing.assert_allclose(p.F, p.C + 0.77 * np.array([np.cos(t23 + 2.7105), np.sin(t23 + 2.7105)]), atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(p.D - p.C), 2.59, atol=1e-14)
    # K on the ram side: the four-bar branch K = L + a e + h perp(e), h > 0
    e = (p.P - p.L) / np.linalg.norm(p.P - p.L)
    assert _cross(e, p.K - p.L) > 0


def test_ram_velocities_equal_finite_difference(machine):
    q = np.array([0.1, -1.7, -0.8])
    qd = np.array([0.4, -0.3, 0.6])
    v = np.asarray(_vel(machine, q, qd))
    h = 1e-6
    fd = (np.asarray(_lengths(machine, q + h * qd)) - np.asarray(_lengths(machine, q - h * qd))) / (2 * h)
    np.testing.assert_allclose(v, fd, rtol=1e-7, atol=1e-10)
    assert np.all(np.abs(v) > 1e-3)


def test_ram_forces_for_torques_inverts_ram_torques(machine):
    q = np.array([-0.2, -2.0, -1.5])
    F = np.array([150e3, -40e3, 20e3])
    tau = np.asarray(_torques(machine, q, F))
    np.testing.assert_allclose(tau, np.asarray(_gamma(machine, q)) @ F, rtol=1e-12)
    np.testing.assert_allclose(_forces(machine, q, tau), F, rtol=1e-12)


def test_ram_force_limits_and_clipping(machine):
    lo, hi = rams.ram_force_limits(machine)
    np.testing.assert_allclose(-np.asarray(lo) / 1e3, [325.5, 171.5, 128.2], atol=0.05)
    np.testing.assert_allclose(np.asarray(hi) / 1e3, [608.2, 332.4, 251.3], atol=0.05)
    F = np.array([700e3, -200e3, 100e3])
    clipped, sat = _clip(machine, F)
    np.testing.assert_allclose(clipped, [float(hi[0]), float(lo[1]), 100e3], rtol=1e-15)
    np.testing.assert_array_equal(sat, [True, True, False])
    clipped, sat = _clip(machine, np.array([-400e3, 300e3, -128e3]))
    np.testing.assert_allclose(clipped, [float(lo[0]), 300e3, -128e3], rtol=1e-15)
    np.testing.assert_array_equal(sat, [True, False, False])
    # exactly at the limit is not saturated
    _, sat = _clip(machine, hi)
    assert not np.any(np.asarray(sat))


@pytest.mark.parametrize("q", [[0.0, -1.5, -1.0], [0.2, -1.6, -1.0], [0.0, -1.4, -1.2], [0.2, -1.5, -0.8]])
def test_static_holding_forces(machine, q):
    """Doc reference: about 140 kN (boom) and under 10 kN (arm, bucket) at typical poses."""
    q = np.array(q)
    G = np.asarray(_G(machine, q))
    F = np.asarray(_forces(machine, q, G))
    assert 120e3 < F[0] < 160e3  # the boom ram pushes
    assert abs(F[1]) < 10e3 and abs(F[2]) < 10e3
    # the forces are within the ram limits
    lo, hi = rams.ram_force_limits(machine)
    assert np.all(F > np.asarray(lo)) and np.all(F < np.asarray(hi))


def test_virtual_work_energy_identity(machine):
    """With constant ram forces F: d/dt (F . L(q(t))) = tau . qd, tau = Gamma F."""
    F = np.array([140e3, -20e3, 8e3])
    q0 = np.array([0.1, -1.5, -0.9])
    qd0 = np.array([0.3, -0.4, 0.5])
    qdd0 = np.array([-1.0, 0.5, 2.0])

    def q_of(t):
        return q0 + qd0 * t + 0.5 * qdd0 * t**2

    def work(t):
        return F @ np.asarray(_lengths(machine, q_of(t)))

    h = 1e-5
    for t in (0.0, 0.1, 0.2):
        dW = (work(t + h) - work(t - h)) / (2 * h)
        qd = qd0 + qdd0 * t
        tau = np.asarray(_torques(machine, q_of(t), F))
        np.testing.assert_allclose(dW, tau @ qd, rtol=1e-7)
