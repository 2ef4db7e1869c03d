"""Closed-form planar D, C and G of the digging model (eqs. 16-18, corrected).

These are the paper's Lagrangian expressions (Koivo et al. 1996, eqs. 16-18) in
the corrected form of ``docs/paper-errata.md``, written out element by element.
They are used as an independent cross-check of the recursive Newton-Euler of
:mod:`exdyn_jax.dynamics` (the tests require agreement to rounding error); the
simulator itself does not use them. :func:`tuning.experiments.closed_loop_equilibrium`
does: a static pose needs only ``D`` and ``G``, and these few cosines trace and
compile in a fraction of the time of the recursion.

Parameters (from ``machine.links``)::

    com_distance = [L_O1G2, L_O2G3, L_O3G4]
    com_angle    = [sigma9, sigma5, sigma4]
    inertia_zz   = [I02, I03, I04]          (centroidal, as eq. 18 uses them)
    length       = [a2 = l2, a3 = l3, a4]
    mass         = [m2, m3, m4]

Conventions (``docs/model-conventions.md``):

* ``q = [theta2, theta3, theta4]``, relative DH angles; ``qd`` their rates.
* ``C`` is the Christoffel form (so ``Ddot - 2 C`` is skew-symmetric), not the
  paper's printed hybrid factorisation; only ``C qd`` is unique.
* ``G = dV/dq`` with ``g = machine.gravity`` a positive magnitude acting along
  -z0. (The printed eq. 16 has the same form with a leading minus sign because
  the paper uses ``g = -9.81``.)

Shapes: ``q``, ``qd``: ``(3,)``; ``D``, ``C``: ``(3, 3)``; ``G``: ``(3,)``.
"""

from __future__ import annotations

import jax.numpy as jnp

from exdyn_jax.machine import Machine

__all__ = ["closed_form_mass_matrix", "closed_form_coriolis_matrix", "closed_form_gravity"]


def _params(machine: Machine):
    lk = machine.links
    m2, m3, m4 = lk.mass[0], lk.mass[1], lk.mass[2]
    l2, l3 = lk.length[0], lk.length[1]
    L1, L2, L3 = lk.com_distance[0], lk.com_distance[1], lk.com_distance[2]
    s9, s5, s4 = lk.com_angle[0], lk.com_angle[1], lk.com_angle[2]
    I2, I3, I4 = lk.inertia_zz[0], lk.inertia_zz[1], lk.inertia_zz[2]
    return m2, m3, m4, l2, l3, L1, L2, L3, s9, s5, s4, I2, I3, I4


def closed_form_mass_matrix(machine: Machine, q):
    """Inertia matrix ``D(q)`` of eq. (18), ``(3, 3)`` kg m^2.

    ``D22 = a+b+c + 2d + 2n cos(th4+s4) + 2k cos(th34+s4)``,
    ``D23 = b+c + d + 2n cos(th4+s4) + k cos(th34+s4)``,
    ``D24 = c + n cos(th4+s4) + k cos(th34+s4)``, ``D33 = b+c + 2n cos(th4+s4)``,
    ``D34 = c + n cos(th4+s4)``, ``D44 = c``, with
    ``a = m2 L_O1G2^2 + I02 + (m3+m4) l2^2``, ``b = m3 L_O2G3^2 + I03 + m4 l3^2``,
    ``c = m4 L_O3G4^2 + I04``, ``d = m3 l2 L_O2G3 cos(th3+s5) + m4 l2 l3 cos th3``,
    ``k = m4 l2 L_O3G4``, ``n = m4 l3 L_O3G4``.
    """
    m2, m3, m4, l2, l3, L1, L2, L3, s9, s5, s4, I2, I3, I4 = _params(machine)
    q = jnp.asarray(q)
    th3, th4 = q[1], q[2]
    a = m2 * L1**2 + I2 + (m3 + m4) * l2**2
    b = m3 * L2**2 + I3 + m4 * l3**2
    c = m4 * L3**2 + I4
    d = m3 * l2 * L2 * jnp.cos(th3 + s5) + m4 * l2 * l3 * jnp.cos(th3)
    k = m4 * l2 * L3
    n = m4 * l3 * L3
    kc = k * jnp.cos(th3 + th4 + s4)
    nc = n * jnp.cos(th4 + s4)
    D22 = a + b + c + 2 * d + 2 * nc + 2 * kc
    D23 = b + c + d + 2 * nc + kc
    D24 = c + nc + kc
    D33 = b + c + 2 * nc
    D34 = c + nc
    D44 = c * jnp.ones_like(D22)
    return jnp.stack(
        [
            jnp.stack([D22, D23, D24]),
            jnp.stack([D23, D33, D34]),
            jnp.stack([D24, D34, D44]),
        ]
    )


def closed_form_coriolis_matrix(machine: Machine, q, qd):
    """Coriolis/centrifugal matrix ``C(q, qd)`` in Christoffel form, ``(3, 3)``.

    With ``d' = m3 l2 L_O2G3 sin(th3+s5) + m4 l2 l3 sin th3`` (= -dd/dth3),
    ``K = k sin(th34+s4)`` and ``N = n sin(th4+s4)`` (errata, eq. 17)::

        C22 = -(d'+K) thd3 - (K+N) thd4
        C23 = -(d'+K)(thd2+thd3) - (K+N) thd4
        C24 = -(K+N)(thd2+thd3+thd4)
        C32 = (d'+K) thd2 - N thd4
        C33 = -N thd4
        C34 = -N (thd2+thd3+thd4)
        C42 = (K+N) thd2 + N thd3
        C43 = N (thd2+thd3)
        C44 = 0

    ``C(q, qd) @ qd`` is the vector of Coriolis and centrifugal torques.
    """
    m2, m3, m4, l2, l3, L1, L2, L3, s9, s5, s4, I2, I3, I4 = _params(machine)
    q, qd = jnp.asarray(q), jnp.asarray(qd)
    th3, th4 = q[1], q[2]
    w2, w3, w4 = qd[0], qd[1], qd[2]
    dp = m3 * l2 * L2 * jnp.sin(th3 + s5) + m4 * l2 * l3 * jnp.sin(th3)
    K = m4 * l2 * L3 * jnp.sin(th3 + th4 + s4)
    N = m4 * l3 * L3 * jnp.sin(th4 + s4)
    C22 = -(dp + K) * w3 - (K + N) * w4
    C23 = -(dp + K) * (w2 + w3) - (K + N) * w4
    C24 = -(K + N) * (w2 + w3 + w4)
    C32 = (dp + K) * w2 - N * w4
    C33 = -N * w4
    C34 = -N * (w2 + w3 + w4)
    C42 = (K + N) * w2 + N * w3
    C43 = N * (w2 + w3)
    C44 = jnp.zeros_like(C43)
    return jnp.stack(
        [
            jnp.stack([C22, C23, C24]),
            jnp.stack([C32, C33, C34]),
            jnp.stack([C42, C43, C44]),
        ]
    )


def closed_form_gravity(machine: Machine, q, payload_mass=0.0):
    """Gravity torques ``G(q) = dV/dq`` of eq. (16), convention-free, ``(3,)`` N m.

    ``payload_mass`` (kg) is soil in the bucket, a point mass at G4 (as in
    :func:`exdyn_jax.dynamics.gravity_torques`): it adds to ``m4``.

    ``V = g sum_i m_i z_Gi`` with ``g = machine.gravity > 0``::

        G2 = g [m4 (l2 c2 + l3 c23 + L_O3G4 cos(th234+s4)) + m3 (l2 c2 + L_O2G3 cos(th23+s5))
                + m2 L_O1G2 cos(th2+s9)]
        G3 = g [m4 (l3 c23 + L_O3G4 cos(th234+s4)) + m3 L_O2G3 cos(th23+s5)]
        G4 = g m4 L_O3G4 cos(th234+s4)
    """
    m2, m3, m4, l2, l3, L1, L2, L3, s9, s5, s4, I2, I3, I4 = _params(machine)
    m4 = m4 + payload_mass
    q = jnp.asarray(q)
    g = machine.gravity
    t2 = q[0]
    t23 = t2 + q[1]
    t234 = t23 + q[2]
    x4 = L3 * jnp.cos(t234 + s4)
    G4 = g * m4 * x4
    G3 = g * (m4 * (l3 * jnp.cos(t23) + x4) + m3 * L2 * jnp.cos(t23 + s5))
    G2 = g * (
        m4 * (l2 * jnp.cos(t2) + l3 * jnp.cos(t23) + x4)
        + m3 * (l2 * jnp.cos(t2) + L2 * jnp.cos(t23 + s5))
        + m2 * L1 * jnp.cos(t2 + s9)
    )
    return jnp.stack([G2, G3, G4])
