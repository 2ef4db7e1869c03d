"""Rigid-body dynamics of the digging model: the recursive Newton-Euler against an
independent Lagrangian, the closed-form eqs. (16)-(18), the paper's printed
equations, energy conservation, forward/inverse consistency and gradients."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.test_util import check_grads

from exdyn_jax import dynamics as dyn
from exdyn_jax import rams
from exdyn_jax.closed_form import closed_form_coriolis_matrix, closed_form_gravity, closed_form_mass_matrix

# compiled once per module
_D = jax.jit(dyn.mass_matrix)
_Db = jax.jit(jax.vmap(dyn.mass_matrix, in_axes=(None, 0)))
_G = jax.jit(dyn.gravity_torques)
_h = jax.jit(dyn.coriolis_torques)
_rnea = jax.jit(dyn.rnea)
_fd = jax.jit(dyn.forward_dynamics)
_id = jax.jit(dyn.inverse_dynamics)
_cfD = jax.jit(closed_form_mass_matrix)
_cfC = jax.jit(closed_form_coriolis_matrix)
_cfG = jax.jit(closed_form_gravity)


def _relerr(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _samples(machine, n, seed=0, vel=1.0):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    q = rng.uniform(lo, hi, size=(n, 3))
    qd = rng.normal(scale=vel, size=(n, 3))
    qdd = rng.normal(scale=2.0, size=(n, 3))
    return q, qd, qdd


def _frictionless(machine):
    fr = machine.friction
    return dataclasses.replace(
        machine, friction=dataclasses.replace(fr, viscous=np.zeros(3), coulomb=np.zeros(3))
    )


# ----------------------------------------------------------------------------- D(q)


def test_mass_matrix_spd_over_working_range(machine):
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    axes = [np.linspace(lo[i], hi[i], 11) for i in range(3)]
    q = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    D = np.asarray(_Db(machine, q))
    np.testing.assert_allclose(D, np.swapaxes(D, 1, 2), rtol=0, atol=1e-10)
    ev = np.linalg.eigvalsh(D)
    assert ev.min() > 150.0  # doc: about 166 kg m^2
    assert ev.min() < 180.0
    cond = ev[:, -1] / ev[:, 0]
    assert cond.max() < 500.0  # doc: at most about 473
    assert cond.max() > 400.0


# ----------------------------------------------------------------------------- independent Lagrangian


def _u(a):
    return jnp.stack([jnp.cos(a), jnp.sin(a)])


def _points(machine, q):
    """COMs G2, G3, G4 and the tip O4 straight from the conventions (not dynamics.py)."""
    lk = machine.links
    l2, l3, a4 = lk.length[0], lk.length[1], lk.length[2]
    L1, L2, L3 = lk.com_distance[0], lk.com_distance[1], lk.com_distance[2]
    s9, s5, s4 = lk.com_angle[0], lk.com_angle[1], lk.com_angle[2]
    t2 = q[0]
    t23 = q[0] + q[1]
    t234 = t23 + q[2]
    O1 = jnp.stack([lk.a1, 0.0 * lk.a1])
    O2 = O1 + l2 * _u(t2)
    O3 = O2 + l3 * _u(t23)
    G = jnp.stack([O1 + L1 * _u(t2 + s9), O2 + L2 * _u(t23 + s5), O3 + L3 * _u(t234 + s4)])
    return G, O3 + a4 * _u(t234)


def _masses(machine, payload):
    return machine.links.mass + jnp.array([0.0, 0.0, 1.0]) * payload


def _T(machine, q, qd, payload=0.0):
    _, vG = jax.jvp(lambda qq: _points(machine, qq)[0], (q,), (qd,))
    omega = jnp.array([qd[0], qd[0] + qd[1], qd[0] + qd[1] + qd[2]])
    m = _masses(machine, payload)
    return 0.5 * jnp.sum(m * jnp.sum(vG**2, axis=1)) + 0.5 * jnp.sum(machine.links.inertia_zz * omega**2)


def _V(machine, q, payload=0.0):
    return machine.gravity * jnp.sum(_masses(machine, payload) * _points(machine, q)[0][:, 1])


@jax.jit
def _lagrange_torques(machine, q, qd, qdd, f_tip, payload):
    """tau = d/dt dT/dqd - dT/dq + dV/dq - J^T f_tip, all by autodiff."""
    p = jax.grad(_T, argnums=2)
    M = jax.jacfwd(p, argnums=2)(machine, q, qd, payload)
    Pq = jax.jacfwd(p, argnums=1)(machine, q, qd, payload)
    dTdq = jax.grad(_T, argnums=1)(machine, q, qd, payload)
    dVdq = jax.grad(_V, argnums=1)(machine, q, payload)
    J = jax.jacfwd(lambda qq: _points(machine, qq)[1])(q)
    return M @ qdd + Pq @ qd - dTdq + dVdq - J.T @ f_tip


@jax.jit
def _energies_pair(machine, q, qd, payload):
    return jnp.stack(dyn.energies(machine, q, qd, payload_mass=payload)), jnp.stack(
        [_T(machine, q, qd, payload), _V(machine, q, payload)]
    )


_rnea_full = jax.jit(lambda m, q, qd, qdd, f, p: dyn.rnea(m, q, qd, qdd, f_tip=f, payload_mass=p))


@pytest.mark.slow
def test_rnea_equals_lagrangian(machine):
    qs, qds, qdds = _samples(machine, 8, seed=1)
    rng = np.random.default_rng(11)
    worst = 0.0
    for k, (q, qd, qdd) in enumerate(zip(qs, qds, qdds)):
        f_tip = rng.normal(scale=2e4, size=2) if k % 2 else np.zeros(2)
        payload = 300.0 if k % 3 == 0 else 0.0
        tau = _rnea_full(machine, q, qd, qdd, f_tip, payload)
        ref = _lagrange_torques(machine, q, qd, qdd, f_tip, payload)
        worst = max(worst, _relerr(tau, ref))
        np.testing.assert_allclose(tau, ref, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(ref))))
        E, E_ref = _energies_pair(machine, q, qd, payload)
        np.testing.assert_allclose(E, E_ref, rtol=1e-10, atol=1e-8)
    assert worst < 1e-10


@pytest.mark.slow
def test_rnea_parts_add_up(machine):
    q, qd, qdd = (s[0] for s in _samples(machine, 1, seed=5))
    D, h, G = _D(machine, q), _h(machine, q, qd), _G(machine, q)
    np.testing.assert_allclose(_rnea(machine, q, qd, qdd), D @ qdd + h + G, rtol=1e-12)
    np.testing.assert_allclose(jax.jit(dyn.bias_forces)(machine, q, qd), h + G, rtol=1e-12)
    np.testing.assert_allclose(_h(machine, q, np.zeros(3)), 0.0, atol=1e-12)
    # Coriolis torques are quadratic in qd
    np.testing.assert_allclose(_h(machine, q, 2.0 * qd), 4.0 * np.asarray(h), rtol=1e-12)
    # G is proportional to g
    m2 = dataclasses.replace(machine, gravity=np.array(2 * 9.81))
    np.testing.assert_allclose(_G(m2, q), 2.0 * np.asarray(G), rtol=1e-12)


def test_com_positions_match_conventions(machine):
    q = np.array([0.3, -1.4, -0.6])
    np.testing.assert_allclose(jax.jit(dyn.com_positions)(machine, q), jax.jit(_points)(machine, q)[0], atol=1e-13)


# ----------------------------------------------------------------------------- closed form (16)-(18)


def test_closed_form_equals_rnea(machine):
    qs, qds, _ = _samples(machine, 20, seed=2, vel=1.5)
    errs = {"D": 0.0, "Cqd": 0.0, "G": 0.0}
    for q, qd in zip(qs, qds):
        D = _D(machine, q)
        errs["D"] = max(errs["D"], _relerr(_cfD(machine, q), D))
        np.testing.assert_allclose(_cfD(machine, q), D, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(D))))
        h = _h(machine, q, qd)
        hc = np.asarray(_cfC(machine, q, qd)) @ qd
        errs["Cqd"] = max(errs["Cqd"], _relerr(hc, h))
        np.testing.assert_allclose(hc, h, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(h))))
        G = _G(machine, q)
        errs["G"] = max(errs["G"], _relerr(_cfG(machine, q), G))
        np.testing.assert_allclose(_cfG(machine, q), G, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(G))))
        # soil in the bucket: a point mass at G4 in both
        Gp = dyn.gravity_torques(machine, q, payload_mass=150.0)
        np.testing.assert_allclose(_cfG(machine, q, 150.0), Gp, rtol=1e-10, atol=1e-10 * float(np.max(np.abs(Gp))))
        assert np.all(np.abs(np.asarray(Gp) - G) > 1.0)
    assert max(errs.values()) < 1e-10, errs


@jax.jit
def _christoffel(machine, q, qd):
    """C_ij = sum_k 1/2 (dD_ij/dq_k + dD_ik/dq_j - dD_jk/dq_i) qd_k from the RNEA's D."""
    dD = jax.jacfwd(lambda qq: dyn.mass_matrix(machine, qq))(q)  # dD[i, j, k] = dD_ij / dq_k
    gam = 0.5 * (dD + jnp.einsum("ikj->ijk", dD) - jnp.einsum("jki->ijk", dD))
    return jnp.einsum("ijk,k->ij", gam, qd)


def test_closed_form_coriolis_is_christoffel(machine):
    qs, qds, _ = _samples(machine, 6, seed=3)
    for q, qd in zip(qs, qds):
        C = np.asarray(_cfC(machine, q, qd))
        Cref = np.asarray(_christoffel(machine, q, qd))
        np.testing.assert_allclose(C, Cref, rtol=1e-10, atol=1e-10 * np.abs(Cref).max())


@jax.jit
def _ddot_minus_2c(machine, q, qd):
    Ddot = jax.jvp(lambda qq: dyn.mass_matrix(machine, qq), (q,), (qd,))[1]
    Ddot_cf = jax.jvp(lambda qq: closed_form_mass_matrix(machine, qq), (q,), (qd,))[1]
    C = closed_form_coriolis_matrix(machine, q, qd)
    return Ddot - 2 * C, Ddot_cf - 2 * C, Ddot


def test_ddot_minus_2c_is_skew(machine):
    qs, qds, _ = _samples(machine, 10, seed=4, vel=2.0)
    for q, qd in zip(qs, qds):
        N, N_cf, Ddot = (np.asarray(a) for a in _ddot_minus_2c(machine, q, qd))
        scale = np.abs(Ddot).max()
        assert scale > 1.0  # not trivially zero
        np.testing.assert_allclose(N + N.T, 0.0, atol=1e-10 * scale)
        np.testing.assert_allclose(N_cf + N_cf.T, 0.0, atol=1e-10 * scale)
        x = np.random.default_rng(0).normal(size=3)
        assert abs(x @ N @ x) < 1e-10 * scale * (x @ x)


# ----------------------------------------------------------------------------- the paper's printed equations


def _paper_symbols(machine, q):
    lk = machine.links
    m2, m3, m4 = (float(v) for v in lk.mass)
    l2, l3 = float(lk.length[0]), float(lk.length[1])
    L01G2, L02G3, L03G4 = (float(v) for v in lk.com_distance)
    s9, s5, s4 = (float(v) for v in lk.com_angle)
    I02, I03, I04 = (float(v) for v in lk.inertia_zz)
    th2, th3, th4 = q
    return locals()


def _printed_G(machine, q, g=-9.81):
    """Eq. (16) as printed (g = -9.81 m/s^2 in the paper)."""
    S = _paper_symbols(machine, q)
    m2, m3, m4, l2, l3 = S["m2"], S["m3"], S["m4"], S["l2"], S["l3"]
    L01G2, L02G3, L03G4, s9, s5, s4 = S["L01G2"], S["L02G3"], S["L03G4"], S["s9"], S["s5"], S["s4"]
    th2, th3, th4 = q
    c2, c23 = np.cos(th2), np.cos(th2 + th3)
    th23, th234 = th2 + th3, th2 + th3 + th4
    G2 = (
        -m4 * g * (l2 * c2 + l3 * c23 + L03G4 * np.cos(th234 + s4))
        - m3 * g * (l2 * c2 + L02G3 * np.cos(th23 + s5))
        - m2 * g * L01G2 * np.cos(th2 + s9)
    )
    G3 = -m4 * g * (l3 * c23 + L03G4 * np.cos(th234 + s4)) - m3 * g * L02G3 * np.cos(th23 + s5)
    G4 = -m4 * g * L03G4 * np.cos(th234 + s4)
    return np.array([G2, G3, G4])


def _printed_D(machine, q):
    """Eq. (18) as printed, with the OCR fixes of the errata ((m3+m4) l2^2, m4 l3^2,
    m3 l2 L_O2G3 cos(th3+s5), m4 l2 l3 cos th3)."""
    S = _paper_symbols(machine, q)
    m2, m3, m4, l2, l3 = S["m2"], S["m3"], S["m4"], S["l2"], S["l3"]
    L01G2, L02G3, L03G4, s5, s4 = S["L01G2"], S["L02G3"], S["L03G4"], S["s5"], S["s4"]
    I02, I03, I04 = S["I02"], S["I03"], S["I04"]
    th2, th3, th4 = q
    a = m2 * L01G2**2 + I02 + (m3 + m4) * l2**2
    b = m3 * L02G3**2 + I03 + m4 * l3**2
    c = m4 * L03G4**2 + I04
    d = m3 * l2 * L02G3 * np.cos(th3 + s5) + m4 * l2 * l3 * np.cos(th3)
    k = m4 * l2 * L03G4
    n = m4 * l3 * L03G4
    abar1, abar2 = a + b + c, b + c
    D22 = abar1 + 2 * d + 2 * n * np.cos(th4 + s4) + 2 * k * np.cos(th3 + th4 + s4)
    D23 = abar2 + d + 2 * n * np.cos(th4 + s4) + k * np.cos(th3 + th4 + s4)
    D24 = c + n * np.cos(th4 + s4) + k * np.cos(th3 + th4 + s4)
    D33 = abar2 + 2 * n * np.cos(th4 + s4)
    D34 = c + n * np.cos(th4 + s4)
    return np.array([[D22, D23, D24], [D23, D33, D34], [D24, D34, c]])


def _printed_C(machine, q, qd, *, corrected=False):
    """Eq. (17) as printed (C43's lost brackets restored: N (thd2 + thd3); the
    duplicate 'C35' is C42). ``corrected`` applies the errata's C34 and C42."""
    S = _paper_symbols(machine, q)
    m3, m4, l2, l3 = S["m3"], S["m4"], S["l2"], S["l3"]
    L02G3, L03G4, s5, s4 = S["L02G3"], S["L03G4"], S["s5"], S["s4"]
    th2, th3, th4 = q
    w2, w3, w4 = qd
    dp = m3 * l2 * L02G3 * np.sin(th3 + s5) + m4 * l2 * l3 * np.sin(th3)
    k = m4 * l2 * L03G4
    n = m4 * l3 * L03G4
    K = k * np.sin(th3 + th4 + s4)
    N = n * np.sin(th4 + s4)
    C22 = -2 * (dp + K) * w3 - 2 * (K + N) * w4
    C23 = -(dp + K) * w3 - 2 * (K + N) * w4
    C24 = -(K + N) * w4
    C32 = (dp + K) * w2 - N * w4
    C33 = -N * w4
    C34 = -N * (w2 + w3 + w4) if corrected else -N * w4
    C42 = (K + N) * w2 + N * w3 if corrected else (K + N) * w2 - N * w3
    C43 = N * (w2 + w3)
    C44 = 0.0
    return np.array([[C22, C23, C24], [C32, C33, C34], [C42, C43, C44]]), N


def test_printed_eq16_eq18_equal_ours(machine):
    qs, qds, _ = _samples(machine, 12, seed=6)
    worst = 0.0
    for q in qs:
        G = np.asarray(_G(machine, q))
        Gp = _printed_G(machine, q)  # with the paper's g = -9.81
        worst = max(worst, _relerr(Gp, G))
        np.testing.assert_allclose(Gp, G, rtol=1e-12, atol=1e-12 * np.abs(G).max())
        # the trap: +9.81 in the printed formulas flips gravity
        np.testing.assert_allclose(_printed_G(machine, q, g=+9.81), -G, rtol=1e-12, atol=1e-12 * np.abs(G).max())
        D = np.asarray(_D(machine, q))
        worst = max(worst, _relerr(_printed_D(machine, q), D))
        np.testing.assert_allclose(_printed_D(machine, q), D, rtol=1e-12, atol=1e-12 * np.abs(D).max())
    assert worst < 1e-12


def test_printed_eq17_row2_exact_rows34_documented_discrepancy(machine):
    qs, qds, _ = _samples(machine, 12, seed=7, vel=1.5)
    for q, qd in zip(qs, qds):
        h = np.asarray(_h(machine, q, qd))
        scale = np.abs(h).max()
        Cp, N = _printed_C(machine, q, qd)
        hp = Cp @ qd
        w2, w3, w4 = qd
        # row 2 (joint theta2): a valid, non-Christoffel factorisation; product exact
        np.testing.assert_allclose(hp[0], h[0], rtol=1e-10, atol=1e-10 * scale)
        # row 3 is off by +N (thd2 + thd3) thd4 (C34 lacks -N (thd2 + thd3))
        np.testing.assert_allclose(hp[1] - h[1], N * (w2 + w3) * w4, rtol=1e-9, atol=1e-10 * scale)
        # row 4 is off by -2 N thd2 thd3 (wrong sign in C42)
        np.testing.assert_allclose(hp[2] - h[2], -2 * N * w2 * w3, rtol=1e-9, atol=1e-10 * scale)
        assert abs(N * (w2 + w3) * w4) > 1e-6 * scale or abs(N * w2 * w3) > 1e-6 * scale
        # with the errata's C34 and C42 every row product is right ...
        Cc, _ = _printed_C(machine, q, qd, corrected=True)
        np.testing.assert_allclose(Cc @ qd, h, rtol=1e-10, atol=1e-10 * scale)
        # ... rows 3 and 4 are then the Christoffel elements; row 2 is not
        Cch = np.asarray(_cfC(machine, q, qd))
        np.testing.assert_allclose(Cc[1:], Cch[1:], rtol=1e-10, atol=1e-10 * np.abs(Cch).max())
        assert np.abs(Cc[0] - Cch[0]).max() > 1e-6 * np.abs(Cch).max()


# ----------------------------------------------------------------------------- energy


@jax.jit
def _simulate(machine, q0, qd0, F):
    """RK4, dt = 1e-4 s, 1 s, with constant ram forces F; returns E - F.L(q) per step."""
    dt = 1e-4

    def f(x):
        q, qd = x[:3], x[3:]
        tau = rams.ram_torques(machine, q, F)
        return jnp.concatenate([qd, dyn.forward_dynamics(machine, q, qd, tau)])

    def energy(x):
        T, V = dyn.energies(machine, x[:3], x[3:])
        return jnp.stack([T, V, F @ rams.ram_lengths(machine, x[:3])])

    # classical RK4; the four stages run as an inner scan so f is compiled once
    c = jnp.array([0.0, 0.5, 0.5, 1.0])
    w = jnp.array([1.0, 2.0, 2.0, 1.0]) / 6.0

    def step(x, _):
        def stage(carry, cw):
            k_prev, acc = carry
            k = f(x + cw[0] * dt * k_prev)
            return (k, acc + cw[1] * k), None

        (_, incr), _ = lax.scan(stage, (jnp.zeros_like(x), jnp.zeros_like(x)), jnp.stack([c, w], axis=1))
        x = x + dt * incr
        return x, energy(x)

    x0 = jnp.concatenate([q0, qd0])
    xT, E = lax.scan(step, x0, None, length=10000)
    return xT, jnp.concatenate([energy(x0)[None], E])


def _drift(E):
    T, V, W = E[:, 0], E[:, 1], E[:, 2]
    H = T + V - W
    return float(np.max(np.abs(H - H[0])) / np.max(T)), float(np.max(T))


@pytest.mark.slow
def test_energy_conserved_in_free_frictionless_motion(machine):
    m = _frictionless(machine)
    q0 = np.array([0.3, -1.2, -0.8])
    qd0 = np.array([0.2, -0.4, 0.6])
    xT, E = (np.asarray(a) for a in _simulate(m, q0, qd0, np.zeros(3)))
    assert np.all(np.isfinite(xT))
    drift, Tmax = _drift(E)
    assert Tmax > 1e4  # a real motion: the unsupported boom falls
    assert drift < 1e-6, drift
    # gravity did work: potential energy went into kinetic energy
    assert E[-1, 1] < E[0, 1] - 1e4


def test_energy_with_constant_ram_forces(machine):
    """E - F . L(q) is conserved with constant ram forces (frictionless)."""
    m = _frictionless(machine)
    q0 = np.array([0.1, -1.5, -1.0])
    G = np.asarray(_G(m, q0))
    F = np.asarray(jax.jit(rams.ram_forces_for_torques)(m, q0, G)) * np.array([1.05, 0.8, 1.3])
    qd0 = np.array([0.1, -0.2, 0.3])
    xT, E = (np.asarray(a) for a in _simulate(m, q0, qd0, F))
    assert np.all(np.isfinite(xT))
    drift, Tmax = _drift(E)
    assert drift < 1e-6, drift
    # the rams did substantial work (more than the peak kinetic energy) ...
    assert abs(E[-1, 2] - E[0, 2]) > np.max(E[:, 0])
    # ... so T + V alone is not conserved: the F . L term is what balances it
    H = E[:, 0] + E[:, 1]
    assert np.max(np.abs(H - H[0])) / np.max(E[:, 0]) > 1.0


# ----------------------------------------------------------------------------- forward / inverse, friction


@pytest.mark.slow
def test_forward_dynamics_inverts_inverse_dynamics(machine):
    qs, qds, qdds = _samples(machine, 6, seed=8)
    fid = jax.jit(lambda m, q, qd, qdd, f, p: dyn.inverse_dynamics(m, q, qd, qdd, f_tip=f, payload_mass=p))
    ffd = jax.jit(lambda m, q, qd, tau, f, p: dyn.forward_dynamics(m, q, qd, tau, f_tip=f, payload_mass=p))
    rng = np.random.default_rng(9)
    for k, (q, qd, qdd) in enumerate(zip(qs, qds, qdds)):
        f_tip = rng.normal(scale=3e4, size=2)
        p = 250.0 * (k % 2)
        tau = fid(machine, q, qd, qdd, f_tip, p)
        np.testing.assert_allclose(ffd(machine, q, qd, tau, f_tip, p), qdd, rtol=1e-10, atol=1e-10)
        # and the inverse dynamics is rnea + friction
        np.testing.assert_allclose(
            tau,
            np.asarray(_rnea_full(machine, q, qd, qdd, f_tip, p)) + np.asarray(dyn.friction_torques(machine, qd)),
            rtol=1e-12,
        )
    # the tip force enters as J^T f: a downward push on the edge needs more torque to hold
    q = np.array([0.0, -1.5, -1.0])
    z = np.zeros(3)
    t0 = np.asarray(fid(machine, q, z, z, np.zeros(2), 0.0))
    t1 = np.asarray(fid(machine, q, z, z, np.array([0.0, -1e4]), 0.0))
    J = np.asarray(jax.jit(jax.jacfwd(lambda qq: _points(machine, qq)[1]))(q))
    np.testing.assert_allclose(t1 - t0, -J.T @ np.array([0.0, -1e4]), rtol=1e-10)


def test_friction_torques_formula(machine):
    qd = np.array([0.5, -0.003, 0.02])
    B = np.asarray(dyn.friction_torques(machine, qd))
    want = np.array([2000.0, 1200.0, 300.0]) * qd + np.array([1200.0, 800.0, 200.0]) * np.tanh(qd / 0.01)
    np.testing.assert_allclose(B, want, rtol=1e-14)
    np.testing.assert_allclose(dyn.friction_torques(machine, np.zeros(3)), 0.0, atol=0)
    # odd in qd, and it dissipates
    np.testing.assert_allclose(dyn.friction_torques(machine, -qd), -B, rtol=1e-14)
    assert B @ qd > 0
    # the inverse dynamics of a frictionless copy differs by exactly B
    q = np.array([0.2, -1.4, -0.7])
    qdd = np.array([0.1, 0.2, -0.3])
    diff = np.asarray(_id(machine, q, qd, qdd)) - np.asarray(_id(_frictionless(machine), q, qd, qdd))
    np.testing.assert_allclose(diff, B, rtol=1e-9)


# ----------------------------------------------------------------------------- gradients


@pytest.mark.slow
def test_check_grads_forward_dynamics(machine):
    """Gradients of forward_dynamics w.r.t. the state, the torques and the machine
    parameters (masses, inertias, COM distances, friction) against finite differences."""
    q = jnp.array([0.2, -1.4, -0.7])
    qd = jnp.array([0.3, -0.25, 0.04])  # theta4 rate inside the Coulomb smoothing band
    tau = jnp.array([1.5e5, -2.0e4, 8.0e3])
    lk, fr = machine.links, machine.friction

    @jax.jit
    def f(q, qd, tau, mass, inertia, com, viscous, coulomb):
        m = dataclasses.replace(
            machine,
            links=dataclasses.replace(lk, mass=mass, inertia_zz=inertia, com_distance=com),
            friction=dataclasses.replace(fr, viscous=viscous, coulomb=coulomb),
        )
        return dyn.forward_dynamics(m, q, qd, tau)

    params = tuple(jnp.asarray(a) for a in (lk.mass, lk.inertia_zz, lk.com_distance, fr.viscous, fr.coulomb))
    args = (q, qd, tau) + params
    np.testing.assert_allclose(f(*args), _fd(machine, q, qd, tau), rtol=1e-14)
    # eps well below the 0.01 rad/s Coulomb smoothing scale
    check_grads(f, args, order=1, modes=("fwd", "rev"), eps=1e-6)
    # the result depends on every argument (so the check above is not vacuous)
    base = np.asarray(f(*args))
    for i in range(len(args)):
        bumped = list(args)
        bumped[i] = args[i] * 1.01 + 1e-3
        assert np.abs(np.asarray(f(*bumped)) - base).max() > 1e-9, i
    # second order in the velocity (Coriolis terms are quadratic, friction is tanh)
    fv = jax.jit(lambda qd: dyn.forward_dynamics(machine, q, qd, tau))
    check_grads(fv, (qd,), order=2, modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("solve", [dyn.cholesky_solve_scalar, dyn.adjugate_solve_scalar], ids=["cholesky", "adjugate"])
def test_inertia_solves_and_their_derivative_rules(machine, solve):
    """Both 3x3 solves of the forward dynamics (Cholesky for batches, adjugate
    for one trajectory) equal LAPACK's on the machine's inertia matrix over its
    workspace, with and without payload, and their custom derivative rules
    (``dx = D^-1 (db - dD x)``) equal finite differences in both modes, to
    second order."""
    q = _samples(machine, 40, seed=3)[0]
    for i, qi in enumerate(q):
        D = np.asarray(dyn.mass_matrix(machine, qi, payload_mass=800.0 * (i % 2)))
        b = np.array([1.2e5, -3.0e4, 7.0e3]) * (1 + 0.1 * i)
        x = np.asarray(solve(tuple(D[j, k] for j, k in _UPPER), tuple(b)))
        np.testing.assert_allclose(x, np.linalg.solve(D, b), rtol=1e-12, atol=0)
    D = np.asarray(dyn.mass_matrix(machine, q[0]))
    entries = tuple(jnp.asarray(D[j, k]) for j, k in _UPPER)
    rhs = (jnp.asarray(1.5e5), jnp.asarray(-2.0e4), jnp.asarray(8.0e3))
    f = jax.jit(lambda d, b: jnp.stack(solve(d, b)))
    check_grads(f, (entries, rhs), order=2, modes=("fwd", "rev"), eps=1e-3)


_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


# ----------------------------------------------------------------------------- payload


def test_payload_adds_point_mass_gravity(machine):
    q = np.array([0.25, -1.3, -0.9])
    mp = 420.0
    Gp = jax.jit(lambda m, q, p: dyn.gravity_torques(m, q, payload_mass=p))
    dG = np.asarray(Gp(machine, q, mp)) - np.asarray(Gp(machine, q, 0.0))
    # point mass at G4: dV = mp g z_G4, lever arms are x_G4 - x_O(j-1)
    lk = machine.links
    t = np.cumsum(q)
    O1 = np.array([0.05, 0.0])
    O2 = O1 + 5.16 * np.array([np.cos(t[0]), np.sin(t[0])])
    O3 = O2 + 2.59 * np.array([np.cos(t[1]), np.sin(t[1])])
    G4 = O3 + float(lk.com_distance[2]) * np.array([np.cos(t[2] + float(lk.com_angle[2])), np.sin(t[2] + float(lk.com_angle[2]))])
    want = mp * 9.81 * np.array([G4[0] - O1[0], G4[0] - O2[0], G4[0] - O3[0]])
    np.testing.assert_allclose(dG, want, rtol=1e-12)
    # equivalent to a heavier bucket
    heavy = dataclasses.replace(machine, links=dataclasses.replace(lk, mass=lk.mass + np.array([0.0, 0.0, mp])))
    np.testing.assert_allclose(Gp(machine, q, mp), _G(heavy, q), rtol=1e-12)
    # and the payload adds no centroidal inertia: D equals the heavier bucket's
    Dp = jax.jit(lambda m, q, p: dyn.mass_matrix(m, q, payload_mass=p))
    np.testing.assert_allclose(Dp(machine, q, mp), _D(heavy, q), rtol=1e-12)


@pytest.mark.slow
def test_forward_dynamics_joint_major_equals_vmapped_rows(machine):
    import numpy as np

    from exdyn_jax.dynamics import forward_dynamics, forward_dynamics_joint_major

    rng = np.random.default_rng(7)
    lo, hi = np.asarray(machine.joints.lower), np.asarray(machine.joints.upper)
    q = rng.uniform(lo, hi, size=(64, 3))
    qd = rng.normal(size=(64, 3))
    tau = rng.normal(scale=1e4, size=(64, 3))
    f = rng.normal(scale=1e4, size=(64, 2))
    rows = jax.vmap(lambda a, b, c, d: forward_dynamics(machine, a, b, c, f_tip=d))(q, qd, tau, f)
    cols = forward_dynamics_joint_major(machine, q.T, qd.T, tau.T, f_tip=f.T)
    np.testing.assert_allclose(np.asarray(cols).T, np.asarray(rows), rtol=1e-12, atol=1e-12)
