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

from exdyn_jax._xla.elementary import inv_sqrt, vector_sqrt
from exdyn_jax.kinematics import ChainGeometry, _unpack, chain_geometry
from exdyn_jax.machine import Machine


__all__ = [
    "RamPins",
    "four_bar_pin_xz",
    "four_bar_pin",
    "ram_pins",
    "relative_trig",
    "ram_lengths_and_levers",
    "ram_lengths",
    "ram_jacobian",
    "ram_lever_arms",
    "gamma_matrix",
    "ram_velocities",
    "ram_torques",
    "ram_forces_for_torques",
    "ram_force_limits",
    "clip_ram_forces",
    "stroke_margin",
    "link_force_PK",
]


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


def four_bar_pin_xz(l_LK, l_PK, Lx, Lz, Px, Pz):
    """Pin K of the four-bar on scalars: the intersection of circles of radius
    ``l_LK`` about L and ``l_PK`` about P, on the branch ``K = L + a e + h perp(e)``
    (outside the arm). Returns ``(Kx, Kz)``."""
    dx, dz = Px - Lx, Pz - Lz
    d2 = dx * dx + dz * dz
    inv = inv_sqrt(d2)  # one reciprocal square root instead of a root and three divisions
    ex, ez = dx * inv, dz * inv
    a = 0.5 * (d2 + l_LK * l_LK - l_PK * l_PK) * inv
    h = jnp.sqrt(l_LK * l_LK - a * a)
    return Lx + a * ex - h * ez, Lz + a * ez + h * ex


def four_bar_pin(l_LK, l_PK, L, P):
    """Pin K of the four-bar for planar points ``L``, ``P`` ``(2,)``; returns ``(2,)``."""
    return jnp.stack(four_bar_pin_xz(l_LK, l_PK, L[0], L[1], P[0], P[1]))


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


# Each ram length as a function of (cos, sin) of its own relative joint angle,
# with the pins in the frame of the body that carries the ram's base: the
# upper structure (boom ram), the boom (arm ram), the arm (bucket ram).


def _boom_ram_length(machine: Machine, c, s):
    g = machine.linkage
    cb = c * jnp.cos(g.sigma11) - s * jnp.sin(g.sigma11)
    sb = s * jnp.cos(g.sigma11) + c * jnp.sin(g.sigma11)
    dx, dz = g.d_AB * cb - g.d_EH, g.d_AB * sb + g.d_AH  # B - E
    return vector_sqrt(dx * dx + dz * dz)


def _arm_ram_length(machine: Machine, c, s):
    g, a2 = machine.linkage, machine.links.length[0]
    cf = c * jnp.cos(g.sigma8) - s * jnp.sin(g.sigma8)
    sf = s * jnp.cos(g.sigma8) + c * jnp.sin(g.sigma8)
    dx = a2 + g.d_CF * cf - g.d_AI * jnp.cos(g.sigma10)  # F - I in the boom frame
    dz = g.d_CF * sf - g.d_AI * jnp.sin(g.sigma10)
    return vector_sqrt(dx * dx + dz * dz)


def _bucket_ram_length(machine: Machine, c, s):
    g, a3 = machine.linkage, machine.links.length[1]
    cp = c * jnp.cos(g.phi_P) - s * jnp.sin(g.phi_P)
    sp = s * jnp.cos(g.phi_P) + c * jnp.sin(g.phi_P)
    Lx, Lz = g.d_CL * jnp.cos(g.sigma6), g.d_CL * jnp.sin(g.sigma6)  # arm frame, origin C
    Kx, Kz = four_bar_pin_xz(g.l_LK, g.l_PK, Lx, Lz, a3 + g.d_DP * cp, g.d_DP * sp)
    dx, dz = Kx - g.d_CJ * jnp.cos(g.sigma7), Kz - g.d_CJ * jnp.sin(g.sigma7)  # K - J
    return vector_sqrt(dx * dx + dz * dz)


_RAM_LENGTHS = (_boom_ram_length, _arm_ram_length, _bucket_ram_length)


def relative_trig(geo: ChainGeometry):
    """``((cos, sin) of theta2, theta3, theta4)`` from the absolute-angle trig of a
    :class:`~exdyn_jax.kinematics.ChainGeometry` (angle subtraction: no new
    transcendentals)."""
    c, s = geo.c, geo.s
    return (
        (c[0], s[0]),
        (c[1] * c[0] + s[1] * s[0], s[1] * c[0] - c[1] * s[0]),
        (c[2] * c[1] + s[2] * s[1], s[2] * c[1] - c[2] * s[1]),
    )


def ram_lengths_and_levers(machine: Machine, geo: ChainGeometry):
    """Ram lengths and lever arms ``dL_k/dtheta_k`` on scalars.

    Returns ``(lengths, levers)``, each a 3-tuple (m, m/rad). The lever arm is
    the forward-mode derivative along ``d(cos, sin)/dtheta = (-sin, cos)``.
    """
    lengths, levers = [], []
    for fn, (c, s) in zip(_RAM_LENGTHS, relative_trig(geo)):
        L, dL = jax.jvp(lambda cc, ss: fn(machine, cc, ss), (c, s), (-s, c))
        lengths.append(L)
        levers.append(dL)
    return tuple(lengths), tuple(levers)


def ram_lengths(machine: Machine, q):
    """Pin-to-pin lengths ``[L_BE, L_FI, L_JK]`` of boom, arm and bucket ram, ``(3,)`` m."""
    geo = chain_geometry(machine, *_unpack(q))
    return jnp.stack([fn(machine, c, s) for fn, (c, s) in zip(_RAM_LENGTHS, relative_trig(geo))], axis=-1)


def ram_jacobian(machine: Machine, q):
    """``dL/dq`` by forward-mode autodiff, ``(3, 3)`` m/rad (diagonal by construction
    of the linkage; the full matrix is returned so that callers can check it)."""
    return jax.jacfwd(lambda qq: ram_lengths(machine, qq))(jnp.asarray(q))


def ram_lever_arms(machine: Machine, q):
    """Diagonal of ``dL/dq`` (= diagonal of Gamma), ``(3,)`` m/rad."""
    geo = chain_geometry(machine, *_unpack(q))
    return jnp.stack(ram_lengths_and_levers(machine, geo)[1], axis=-1)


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
