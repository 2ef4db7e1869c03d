"""Rigid-body dynamics of the digging model (swing locked, three joints).

Equation of motion (``docs/model-conventions.md``)::

    D(q) qdd + C(q, qd) qd + G(q) + B(qd) = Gamma(q) F_ram + J_tip(q)^T F_tip

Everything here is computed by a recursive Newton-Euler pass (eqs. 4-14, as
corrected) specialised to the plane of the digging motion: forward recursion of
link angular rates and accelerations and of joint and centre-of-mass linear
accelerations, backward recursion of joint forces and moments. Gravity enters as
an upward acceleration of the base, so ``G(q) = dV/dq`` with ``g`` a magnitude.
The full 3-D, four-joint recursion is in :mod:`exdyn_jax.full_model`; this
module is its theta1-locked special case (the tests check they agree).

Shapes: ``q``, ``qd``, ``qdd``, ``tau``: ``(3,)`` (rad, rad/s, rad/s^2, N m);
``f_tip``: ``(2,)`` force on the bucket edge in (x0, z0), N. Functions are pure
and work under ``jit``, ``vmap`` and ``grad``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from exdyn_jax.machine import Machine


def _cross(a, b):
    """z-component of the cross product of two planar vectors (last axis 2)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _perp(v):
    """Rotate a planar vector by +90 deg (= e_z x v)."""
    return jnp.stack([-v[..., 1], v[..., 0]], axis=-1)


def payload_links(machine: Machine, payload_mass=0.0):
    """Link masses and inertias with an optional payload point mass at G4.

    Returns ``(mass (3,), inertia_zz (3,))``. The paper keeps the bucket mass
    constant; with the payload option the soil in the bucket is a point mass at
    the bucket's centre of mass, which adds mass but no centroidal inertia.
    """
    lk = machine.links
    mass = lk.mass + jnp.stack([0.0 * payload_mass, 0.0 * payload_mass, payload_mass])
    return mass, lk.inertia_zz


def rnea(machine: Machine, q, qd, qdd, *, gravity=True, f_tip=None, payload_mass=0.0):
    """Planar recursive Newton-Euler: joint torques for a motion, ``(3,)`` N m.

    Returns ``D qdd + C qd + G - J_tip^T f_tip`` (``G`` only if ``gravity``;
    friction is not included: see :func:`friction_torques`).
    """
    lk = machine.links
    q, qd, qdd = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)
    mass, inertia = payload_links(machine, payload_mass)
    phi = jnp.cumsum(q)
    omega = jnp.cumsum(qd)
    alpha = jnp.cumsum(qdd)
    e = jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)  # (3, 2) link directions
    com_dir = jnp.stack([jnp.cos(phi + lk.com_angle), jnp.sin(phi + lk.com_angle)], axis=-1)
    r_link = lk.length[:, None] * e  # O_{i-1} -> O_i
    r_com = lk.com_distance[:, None] * com_dir  # O_{i-1} -> G_i

    g = machine.gravity if gravity else 0.0 * machine.gravity
    a_joint = jnp.stack([0.0 * g, g])  # base accelerates upward: gravity
    a_com = []
    for i in range(3):  # forward recursion
        w2 = omega[i] ** 2
        a_com.append(a_joint + alpha[i] * _perp(r_com[i]) - w2 * r_com[i])
        a_joint = a_joint + alpha[i] * _perp(r_link[i]) - w2 * r_link[i]

    # backward recursion: f, n = force and moment on link i from link i-1 at O_{i-1}
    f_next = jnp.zeros(2, dtype=phi.dtype) if f_tip is None else -jnp.asarray(f_tip, phi.dtype)
    n_next = jnp.zeros((), dtype=phi.dtype)
    tau = [None, None, None]
    for i in (2, 1, 0):
        f = mass[i] * a_com[i] + f_next
        n = inertia[i] * alpha[i] + n_next + _cross(r_com[i], f) + _cross(r_link[i] - r_com[i], f_next)
        tau[i] = n
        f_next, n_next = f, n
    return jnp.stack(tau)


def mass_matrix(machine: Machine, q, *, payload_mass=0.0):
    """Inertia matrix ``D(q)``, ``(3, 3)`` kg m^2, symmetric positive definite."""
    q = jnp.asarray(q)
    eye = jnp.eye(3, dtype=q.dtype)
    zero = jnp.zeros_like(q)
    cols = jax.vmap(lambda ej: rnea(machine, q, zero, ej, gravity=False, payload_mass=payload_mass))(eye)
    return cols.T


def gravity_torques(machine: Machine, q, *, payload_mass=0.0):
    """Gravity torques ``G(q) = dV/dq``, ``(3,)`` N m."""
    q = jnp.asarray(q)
    zero = jnp.zeros_like(q)
    return rnea(machine, q, zero, zero, payload_mass=payload_mass)


def coriolis_torques(machine: Machine, q, qd, *, payload_mass=0.0):
    """Coriolis and centrifugal torques ``C(q, qd) qd``, ``(3,)`` N m."""
    q = jnp.asarray(q)
    return rnea(machine, q, qd, jnp.zeros_like(q), gravity=False, payload_mass=payload_mass)


def bias_forces(machine: Machine, q, qd, *, payload_mass=0.0):
    """``C(q, qd) qd + G(q)``, ``(3,)`` N m."""
    q = jnp.asarray(q)
    return rnea(machine, q, qd, jnp.zeros_like(q), payload_mass=payload_mass)


def friction_torques(machine: Machine, qd):
    """Joint friction ``B(qd) = B_visc qd + B_coul tanh(qd / qd_eps)``, ``(3,)`` N m."""
    fr = machine.friction
    qd = jnp.asarray(qd)
    return fr.viscous * qd + fr.coulomb * jnp.tanh(qd / fr.velocity_scale)


def inverse_dynamics(machine: Machine, q, qd, qdd, *, f_tip=None, payload_mass=0.0):
    """Total joint torque needed for a motion: ``D qdd + C qd + G + B - J^T f_tip``.

    Returns ``(3,)`` N m: the torque the rams must supply.
    """
    return rnea(machine, q, qd, qdd, f_tip=f_tip, payload_mass=payload_mass) + friction_torques(machine, qd)


def cholesky_solve_3x3(D, b):
    """Solve ``D x = b`` for a symmetric positive definite ``(3, 3)`` D by an
    unrolled Cholesky factorisation (cheap under ``vmap``; no LAPACK call)."""
    l00 = jnp.sqrt(D[0, 0])
    l10 = D[1, 0] / l00
    l20 = D[2, 0] / l00
    l11 = jnp.sqrt(D[1, 1] - l10 * l10)
    l21 = (D[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(D[2, 2] - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return jnp.stack([x0, x1, x2])


def forward_dynamics(machine: Machine, q, qd, tau, *, f_tip=None, payload_mass=0.0):
    """Joint accelerations for a total applied joint torque ``tau`` ``(3,)`` N m.

    ``qdd = D^-1 (tau + J^T f_tip - C qd - G - B(qd))`` by a Cholesky solve;
    friction is included. Returns ``(3,)`` rad/s^2.
    """
    q = jnp.asarray(q)
    D = mass_matrix(machine, q, payload_mass=payload_mass)
    rhs = jnp.asarray(tau) - inverse_dynamics(machine, q, qd, jnp.zeros_like(q), f_tip=f_tip, payload_mass=payload_mass)
    return cholesky_solve_3x3(D, rhs)


def com_positions(machine: Machine, q):
    """Centres of mass G2, G3, G4 in the x0-z0 plane, ``(3, 2)`` m."""
    lk = machine.links
    q = jnp.asarray(q)
    phi = jnp.cumsum(q)
    r_link = lk.length[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    joints = jnp.concatenate([jnp.zeros((1, 2), q.dtype), jnp.cumsum(r_link, axis=0)[:-1]])
    r_com = lk.com_distance[:, None] * jnp.stack(
        [jnp.cos(phi + lk.com_angle), jnp.sin(phi + lk.com_angle)], axis=-1
    )
    return joints + r_com + jnp.stack([lk.a1, 0.0 * lk.a1])


def kinetic_energy(machine: Machine, q, qd, *, payload_mass=0.0):
    """``T = qd^T D(q) qd / 2``, J."""
    qd = jnp.asarray(qd)
    return 0.5 * qd @ mass_matrix(machine, q, payload_mass=payload_mass) @ qd


def potential_energy(machine: Machine, q, *, payload_mass=0.0):
    """``V = g sum_i m_i z_Gi``, J (zero at the height of the boom foot)."""
    mass, _ = payload_links(machine, payload_mass)
    return machine.gravity * jnp.sum(mass * com_positions(machine, q)[:, 1])


def energies(machine: Machine, q, qd, *, payload_mass=0.0):
    """``(T, V)``: kinetic and potential energy, J."""
    return (
        kinetic_energy(machine, q, qd, payload_mass=payload_mass),
        potential_energy(machine, q, payload_mass=payload_mass),
    )
