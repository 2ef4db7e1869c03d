"""Hydraulic rams: pin positions, bucket four-bar, ram lengths and Gamma(q).

Each ram k has two pins; its length is ``L_k(q) = |p_b - p_a|``. Virtual work,
``dW = F_ram . dL``, gives the joint torques of the ram forces as
``tau = (dL/dq)^T F_ram``, so ``Gamma(q) = (dL/dq)^T``. In the relative DH angles
each ram spans exactly one joint (boom ram: theta2, arm ram: theta3, bucket ram:
theta4 through the four-bar O3-L-K-P), so ``dL/dq`` is diagonal.

Positive ram force extends the ram. Points are in the x0-z0 plane (m), with the
boom foot A = O1 at ``(a1, 0)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from exdyn_jax.machine import Machine


class RamPins(NamedTuple):
    """All pin positions of the ram linkage, each ``(2,)`` in the x0-z0 plane, m.

    E, B: boom ram (E on the upper structure, B on the boom). I, F: arm ram (I on
    the boom, F on the arm tail). J, K: bucket ram (J on the arm, K the pin of the
    massless links L-K and P-K). L: four-bar pivot on the arm; P: four-bar pin on
    the bucket. A, C, D: joints O1, O2, O3.
    """

    A: jax.Array
    E: jax.Array
    B: jax.Array
    I: jax.Array
    C: jax.Array
    F: jax.Array
    J: jax.Array
    L: jax.Array
    D: jax.Array
    P: jax.Array
    K: jax.Array


def _pol(r, angle):
    return r * jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def _perp(v):
    return jnp.stack([-v[1], v[0]])


def four_bar_pin(l_LK, l_PK, L, P):
    """Pin K of the four-bar: the intersection of circles of radius ``l_LK`` about L
    and ``l_PK`` about P, on the branch ``K = L + a e + h perp(e)`` (outside the arm)."""
    diff = P - L
    dist = jnp.sqrt(jnp.sum(diff**2))
    e = diff / dist
    a = (dist**2 + l_LK**2 - l_PK**2) / (2 * dist)
    h = jnp.sqrt(l_LK**2 - a**2)
    return L + a * e + h * _perp(e)


def ram_pins(machine: Machine, q) -> RamPins:
    """Every pin of the ram linkage for ``q = [theta2, theta3, theta4]``."""
    g, lk = machine.linkage, machine.links
    q = jnp.asarray(q)
    t2 = q[0]
    t23 = t2 + q[1]
    t234 = t23 + q[2]
    A = jnp.stack([lk.a1 * jnp.ones_like(t2), jnp.zeros_like(t2)])
    E = A + jnp.stack([g.d_EH * jnp.ones_like(t2), -g.d_AH * jnp.ones_like(t2)])
    B = A + _pol(g.d_AB, t2 + g.sigma11)
    I = A + _pol(g.d_AI, t2 + g.sigma10)
    C = A + _pol(lk.length[0], t2)
    F = C + _pol(g.d_CF, t23 + g.sigma8)
    J = C + _pol(g.d_CJ, t23 + g.sigma7)
    L = C + _pol(g.d_CL, t23 + g.sigma6)
    D = C + _pol(lk.length[1], t23)
    P = D + _pol(g.d_DP, t234 + g.phi_P)
    K = four_bar_pin(g.l_LK, g.l_PK, L, P)
    return RamPins(A, E, B, I, C, F, J, L, D, P, K)


def ram_lengths(machine: Machine, q):
    """Pin-to-pin lengths ``[L_BE, L_FI, L_JK]`` of boom, arm and bucket ram, ``(3,)`` m."""
    p = ram_pins(machine, q)

    def dist(u, v):
        return jnp.sqrt(jnp.sum((u - v) ** 2))

    return jnp.stack([dist(p.B, p.E), dist(p.F, p.I), dist(p.K, p.J)])


def ram_jacobian(machine: Machine, q):
    """``dL/dq`` by forward-mode autodiff, ``(3, 3)`` m/rad (diagonal by construction
    of the linkage; the full matrix is returned so that callers can check it)."""
    return jax.jacfwd(lambda qq: ram_lengths(machine, qq))(jnp.asarray(q))


def ram_lever_arms(machine: Machine, q):
    """Diagonal of ``dL/dq`` (= diagonal of Gamma), ``(3,)`` m/rad.

    One forward-mode pass with tangent ``[1, 1, 1]``: because each ram length
    depends on one joint only, the directional derivative is the diagonal.
    """
    q = jnp.asarray(q)
    return jax.jvp(lambda qq: ram_lengths(machine, qq), (q,), (jnp.ones_like(q),))[1]


def gamma_matrix(machine: Machine, q):
    """``Gamma(q) = (dL/dq)^T``, ``(3, 3)``: joint torques per unit ram force (N m/N)."""
    return ram_jacobian(machine, q).T


def ram_velocities(machine: Machine, q, qd):
    """Ram extension rates ``dL/dt = (dL/dq) qd``, ``(3,)`` m/s."""
    q = jnp.asarray(q)
    return jax.jvp(lambda qq: ram_lengths(machine, qq), (q,), (jnp.asarray(qd, q.dtype),))[1]


def ram_torques(machine: Machine, q, ram_forces):
    """Joint torques ``Gamma(q) F_ram`` of ram forces ``(3,)`` N; returns ``(3,)`` N m."""
    return ram_lever_arms(machine, q) * jnp.asarray(ram_forces)


def ram_forces_for_torques(machine: Machine, q, tau):
    """Ram forces that produce joint torques ``tau``: ``Gamma(q)^-1 tau``, ``(3,)`` N."""
    return jnp.asarray(tau) / ram_lever_arms(machine, q)


def ram_force_limits(machine: Machine):
    """``(lower, upper)`` ram force limits, each ``(3,)`` N: ``-pull`` and ``push``."""
    return -machine.rams.force_pull, machine.rams.force_push


def clip_ram_forces(machine: Machine, ram_forces):
    """Ram forces clipped to the push/pull limits; returns ``(clipped, saturated)``
    where ``saturated`` is a ``(3,)`` bool array."""
    lo, hi = ram_force_limits(machine)
    f = jnp.asarray(ram_forces)
    clipped = jnp.clip(f, lo, hi)
    return clipped, (f < lo) | (f > hi)


def stroke_margin(machine: Machine, q):
    """Distance of each ram length from its nearer end stop, ``(3,)`` m (negative
    when a stroke limit is exceeded)."""
    L = ram_lengths(machine, q)
    return jnp.minimum(L - machine.rams.length_min, machine.rams.length_max - L)


def link_force_PK(machine: Machine, q):
    """Force in the massless link P-K per unit bucket-ram force (statics at pin K).

    Solves the force balance at K (the corrected eqs. 71-74): the bucket ram J->K,
    the link L-K and the link P-K meet at K. Returns ``(2,)``: the force the link
    P-K exerts on the bucket at P, per newton of (extending) ram force.
    """
    p = ram_pins(machine, q)
    u_ram = (p.K - p.J) / jnp.linalg.norm(p.K - p.J)  # ram pushes K away from J
    u_L = (p.K - p.L) / jnp.linalg.norm(p.K - p.L)
    u_P = (p.K - p.P) / jnp.linalg.norm(p.K - p.P)
    # links carry axial forces t_L, t_P (positive = compression, pushing K away
    # from the far pin): u_ram + t_L u_L + t_P u_P = 0
    A = jnp.stack([u_L, u_P], axis=1)
    t = jnp.linalg.solve(A, -u_ram)
    return -t[1] * u_P  # the link pushes P along -(u_P) when compressed
