"""Rigid-body dynamics of the full four-joint machine (swing, boom, arm, bucket).

Joint vector ``q = [theta1, theta2, theta3, theta4]`` (``(4,)``, rad): theta1 is
the swing angle about the vertical axis z0, the others are the digging joints of
:mod:`exdyn_jax.dynamics`. The equation of motion is::

    D(q) qdd + C(q, qd) qd + G(q) + B(qd) = tau + J_tip(q)^T f_tip

with ``J_tip = dO4/dq`` the ``(3, 4)`` Jacobian of the bucket edge in the world
frame. Everything is computed by the recursive Newton-Euler algorithm in 3-D over
the DH chain (eqs. 4-14 of Koivo et al. 1996, as corrected): standard DH, frame i
at the distal end of link i, joint i rotating about z_{i-1}; every link quantity
is expressed in its own DH frame i. Gravity enters as an upward acceleration
``g`` of the base, so ``G(q) = dV/dq`` with ``machine.gravity`` a magnitude.

Links (``docs/machine-koivo1996.md`` section 5):

* link 1, the upper structure: mass ``machine.swing.mass`` with its centre of
  mass on the swing axis, i.e. at ``(-a1, 0, 0)`` in frame 1, and an isotropic
  centroidal inertia ``machine.swing.inertia`` (link 1 only ever turns about the
  swing axis, so only that moment enters the joint torques; the other two only
  change the constraint moments at the swing bearing);
* links 2-4, boom, arm, bucket: centroidal inertia
  ``diag(inertia_xx, inertia_yy, inertia_zz)`` in DH frame i, centre of mass at
  ``L_i (cos sigma_i, sin sigma_i, 0) - (a_i, 0, 0)`` in frame i.

With theta1 fixed and ``qd1 = qdd1 = 0`` rows 2-4 reduce exactly to
:func:`exdyn_jax.dynamics.rnea` (the digging model); the tests check this, the
Euler-Lagrange equations by autodiff, and Pinocchio.

Shapes and units: ``q``, ``qd``, ``qdd``, ``tau``: ``(4,)`` (rad, rad/s,
rad/s^2, N m); ``f_tip``: ``(3,)`` world-frame force on the bucket edge O4, N.
All functions are pure and work under ``jit``, ``vmap`` and ``grad``; the
recursion is unrolled over the four links with static Python loops.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Union

import jax
import jax.numpy as jnp

from exdyn_jax.dynamics import friction_torques
from exdyn_jax.kinematics import dh_parameters, frames
from exdyn_jax.machine import Machine

__all__ = [
    "DH_ALPHA",
    "full_rnea",
    "full_mass_matrix",
    "full_gravity_torques",
    "full_coriolis_torques",
    "full_bias_forces",
    "full_friction_torques",
    "full_inverse_dynamics",
    "cholesky_solve",
    "full_forward_dynamics",
    "full_com_positions",
    "full_kinetic_energy",
    "full_potential_energy",
    "full_energies",
]


Array = jax.Array

_N = 4  # number of joints (and moving links) of the full model

#: DH twists alpha_i of Table 1, rad. They are structure, not machine parameters
#: (:func:`exdyn_jax.kinematics.dh_parameters` returns the same values); being
#: Python numbers, they let the recursion drop the terms they zero at trace time.
DH_ALPHA = (math.pi / 2, 0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- scalar algebra
# The recursion works on 3-vectors stored as tuples of three per-state scalars.
# A component is either a traced array or a Python float known at trace time
# (0.0 and 1.0 from the DH twists, zero velocities, unit accelerations of a
# mass-matrix column). Products and sums with such literals are simplified while
# tracing: XLA cannot drop ``x * 0.0`` for floats (NaN semantics), so without
# this every mass-matrix column would pay for the full velocity and gravity
# terms, and the graph would be several times larger (slower to compile and to
# run). Tuples rather than (3,) arrays avoid the stack/slice ops that XLA:CPU
# handles poorly in tiny vectors under vmap.

Scalar = Union[Array, float]
Vec = tuple[Scalar, Scalar, Scalar]

_ZERO3: Vec = (0.0, 0.0, 0.0)


def _is(x: Scalar, value: float) -> bool:
    return isinstance(x, (int, float)) and x == value


def _mul(a: Scalar, b: Scalar) -> Scalar:
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    return a * b


def _add(*xs: Scalar) -> Scalar:
    terms = [x for x in xs if not _is(x, 0.0)]
    if not terms:
        return 0.0
    out = terms[0]
    for x in terms[1:]:
        out = out + x
    return out


def _neg(a: Scalar) -> Scalar:
    return 0.0 if _is(a, 0.0) else -a


def _vadd(*vs: Vec) -> Vec:
    return tuple(_add(*(v[k] for v in vs)) for k in range(3))  # type: ignore[return-value]


def _vscale(c: Scalar, v: Vec) -> Vec:
    return (_mul(c, v[0]), _mul(c, v[1]), _mul(c, v[2]))


def _vmul(a: Vec, b: Vec) -> Vec:
    """Element-wise product (a diagonal inertia times a vector)."""
    return (_mul(a[0], b[0]), _mul(a[1], b[1]), _mul(a[2], b[2]))


def _dot(a: Vec, b: Vec) -> Scalar:
    return _add(_mul(a[0], b[0]), _mul(a[1], b[1]), _mul(a[2], b[2]))


def _cross(a: Vec, b: Vec) -> Vec:
    return (
        _add(_mul(a[1], b[2]), _neg(_mul(a[2], b[1]))),
        _add(_mul(a[2], b[0]), _neg(_mul(a[0], b[2]))),
        _add(_mul(a[0], b[1]), _neg(_mul(a[1], b[0]))),
    )


def _as_array(x: Scalar, dtype) -> Array:
    return jnp.asarray(x, dtype)


class _Joint(NamedTuple):
    """One DH joint, ``R_{i-1}^i = Rz(theta_i) Rx(alpha_i)``: cos/sin of theta (arrays)
    and of alpha (Python floats)."""

    ct: Scalar
    st: Scalar
    ca: float
    sa: float


def _to_child(j: _Joint, v: Vec) -> Vec:
    """``(R_{i-1}^i)^T v``: a vector from frame i-1 coordinates into frame i."""
    w0 = _add(_mul(j.ct, v[0]), _mul(j.st, v[1]))
    w1 = _add(_neg(_mul(j.st, v[0])), _mul(j.ct, v[1]))
    return (w0, _add(_mul(j.ca, w1), _mul(j.sa, v[2])), _add(_neg(_mul(j.sa, w1)), _mul(j.ca, v[2])))


def _to_parent(j: _Joint, v: Vec) -> Vec:
    """``R_{i-1}^i v``: a vector from frame i coordinates into frame i-1."""
    w1 = _add(_mul(j.ca, v[1]), _neg(_mul(j.sa, v[2])))
    w2 = _add(_mul(j.sa, v[1]), _mul(j.ca, v[2]))
    return (_add(_mul(j.ct, v[0]), _neg(_mul(j.st, w1))), _add(_mul(j.st, v[0]), _mul(j.ct, w1)), w2)


def _snap(x: float) -> float:
    """Round cos/sin of the DH twists to exact 0, +-1 (cos(pi/2) = 6e-17 otherwise)."""
    for v in (0.0, 1.0, -1.0):
        if abs(x - v) < 1e-12:
            return v
    return x


# ----------------------------------------------------------------------------- link data


class _Links(NamedTuple):
    """Link data of the four-link chain, each vector in its own DH frame i.

    Attributes:
        mass: 4 masses, kg.
        inertia: 4 principal centroidal moments ``(xx, yy, zz)``, kg m^2.
        p: 4 vectors O_{i-1} -> O_i, ``(a_i, d_i sin alpha_i, d_i cos alpha_i)``, m.
        s: 4 vectors O_i -> G_i (centre of mass), m.
        z: 4 joint axes z_{i-1} in frame i, ``(0, sin alpha_i, cos alpha_i)``.
        ca, sa: cos and sin of the twists (Python floats).
    """

    mass: list[Scalar]
    inertia: list[Vec]
    p: list[Vec]
    s: list[Vec]
    z: list[Vec]
    ca: list[float]
    sa: list[float]


def _link_data(machine: Machine, payload_mass=0.0) -> _Links:
    """Mass properties and DH geometry of links 1-4 (upper structure, boom, arm, bucket)."""
    lk, sw = machine.links, machine.swing
    a = dh_parameters(machine)[0]
    dtype = a.dtype
    cast = lambda x: jnp.asarray(x, dtype)
    ca = [_snap(math.cos(t)) for t in DH_ALPHA]
    sa = [_snap(math.sin(t)) for t in DH_ALPHA]
    length, com_d, com_a = cast(lk.length), cast(lk.com_distance), cast(lk.com_angle)
    ixx, iyy, izz, m = cast(lk.inertia_xx), cast(lk.inertia_yy), cast(lk.inertia_zz), cast(lk.mass)
    i_sw = cast(sw.inertia)
    # the payload (soil in the bucket) is a point mass at G4, as in the digging model
    mass: list[Scalar] = [cast(sw.mass), m[0], m[1], m[2] + cast(payload_mass)]
    inertia: list[Vec] = [(i_sw, i_sw, i_sw)] + [(ixx[k], iyy[k], izz[k]) for k in range(3)]
    p: list[Vec] = [(a[i], 0.0, 0.0) for i in range(_N)]  # d_i = 0
    # COM in frame i: on the swing axis for link 1; L_i at sigma_i from the link line for 2-4
    s: list[Vec] = [(-a[0], 0.0, 0.0)] + [
        (com_d[k] * jnp.cos(com_a[k]) - length[k], com_d[k] * jnp.sin(com_a[k]), 0.0) for k in range(3)
    ]
    z: list[Vec] = [(0.0, sa[i], ca[i]) for i in range(_N)]
    return _Links(mass, inertia, p, s, z, ca, sa)


def _joints(links: _Links, q: Array) -> list[_Joint]:
    """The four joint rotations: one cos and one sin per joint angle, nothing else."""
    return [_Joint(jnp.cos(q[i]), jnp.sin(q[i]), links.ca[i], links.sa[i]) for i in range(_N)]


# ----------------------------------------------------------------------------- Newton-Euler


def _rnea(
    links: _Links,
    joints: list[_Joint],
    qd: list[Scalar] | None,
    qdd: list[Scalar],
    g: Scalar,
    f_tip: Vec | None,
) -> list[Scalar]:
    """One Newton-Euler pass over precomputed joint rotations; 4 joint torques, N m.

    ``qd = None`` means zero velocity (known at trace time); ``g`` is the base's
    upward acceleration (m/s^2, ``0.0`` for no gravity); ``f_tip`` is ``None`` or
    the world-frame force on O4. Eqs. 4-14 with every vector in its link's frame.
    """
    qd = [0.0] * _N if qd is None else qd
    omega: Vec = _ZERO3  # angular velocity of link i-1, in frame i-1
    alpha: Vec = _ZERO3  # angular acceleration of link i-1, in frame i-1
    acc: Vec = (0.0, 0.0, g)  # linear acceleration of O_{i-1}, in frame i-1 (gravity trick)

    F_l, N_l = [], []
    for i in range(_N):  # forward recursion: base -> bucket
        j, z, p, s = joints[i], links.z[i], links.p[i], links.s[i]
        w_in = _to_child(j, omega)
        zqd = _vscale(qd[i], z)
        omega = _vadd(w_in, zqd)
        alpha = _vadd(_to_child(j, alpha), _vscale(qdd[i], z), _cross(w_in, zqd))
        acc = _vadd(_to_child(j, acc), _cross(alpha, p), _cross(omega, _cross(omega, p)))
        a_com = _vadd(acc, _cross(alpha, s), _cross(omega, _cross(omega, s)))
        inertia = links.inertia[i]
        F_l.append(_vscale(links.mass[i], a_com))
        N_l.append(_vadd(_vmul(inertia, alpha), _cross(omega, _vmul(inertia, omega))))  # Euler, about G_i

    # backward recursion: f, n = force on link i from link i-1 and its moment about O_{i-1}
    f: Vec = _ZERO3
    if f_tip is not None:
        # the soil pushes the bucket with f_tip at O4: as if a "link 5" pulled with
        # f_5 = -f_tip; rotate the world vector into frame 4
        f = f_tip
        for i in range(_N):
            f = _to_child(joints[i], f)
        f = _vscale(-1.0, f)
    n: Vec = _ZERO3
    tau: list[Scalar] = [0.0] * _N
    for i in reversed(range(_N)):
        p, s = links.p[i], links.s[i]
        r = _vadd(p, s)  # O_{i-1} -> G_i
        if i + 1 < _N:
            f, n = _to_parent(joints[i + 1], f), _to_parent(joints[i + 1], n)
        n = _vadd(N_l[i], n, _cross(r, F_l[i]), _cross(p, f))
        f = _vadd(F_l[i], f)
        tau[i] = _dot(n, links.z[i])
    return tau


def _columns(links: _Links, joints: list[_Joint]) -> list[list[Scalar]]:
    """``D[i][j]``: column j is the torque for ``qdd = e_j``, ``qd = 0``, no gravity.

    The unit accelerations are trace-time literals, so each column only computes
    the links outboard of joint j: the cost of a composite-rigid-body pass.
    """
    cols = [_rnea(links, joints, None, [1.0 if k == j else 0.0 for k in range(_N)], 0.0, None) for j in range(_N)]
    return [[cols[j][i] for j in range(_N)] for i in range(_N)]


def _state(machine: Machine, x) -> Array:
    return jnp.asarray(x, dh_parameters(machine)[0].dtype)


def _vec(f_tip, dtype) -> Vec | None:
    if f_tip is None:
        return None
    f = jnp.asarray(f_tip, dtype)
    return (f[0], f[1], f[2])


def _stack(xs: list[Scalar], dtype) -> Array:
    return jnp.stack([_as_array(x, dtype) for x in xs])


def full_rnea(machine: Machine, q, qd, qdd, *, gravity: bool = True, f_tip=None, payload_mass=0.0) -> Array:
    """Recursive Newton-Euler inverse dynamics of the four-joint chain.

    Args:
        machine: the machine.
        q, qd, qdd: ``(4,)`` joint angles (rad), rates (rad/s), accelerations (rad/s^2).
        gravity: include ``G(q)`` (static flag).
        f_tip: optional ``(3,)`` world-frame force on the bucket edge O4, N.
        payload_mass: optional point mass at the bucket's centre of mass, kg.

    Returns:
        ``(4,)`` N m: ``D qdd + C qd + G - J_tip^T f_tip`` (no friction; see
        :func:`full_inverse_dynamics`).
    """
    q, qd, qdd = _state(machine, q), _state(machine, qd), _state(machine, qdd)
    links = _link_data(machine, payload_mass)
    g = _state(machine, machine.gravity) if gravity else 0.0
    tau = _rnea(links, _joints(links, q), list(qd), list(qdd), g, _vec(f_tip, q.dtype))
    return _stack(tau, q.dtype)


def full_mass_matrix(machine: Machine, q, *, payload_mass=0.0) -> Array:
    """Inertia matrix ``D(q)``, ``(4, 4)`` kg m^2, symmetric positive definite.

    Column j is the Newton-Euler torque for ``qdd = e_j`` with ``qd = 0`` and no
    gravity; the joint rotations are computed once and shared by the columns.
    """
    q = _state(machine, q)
    links = _link_data(machine, payload_mass)
    D = _columns(links, _joints(links, q))
    return jnp.stack([_stack(row, q.dtype) for row in D])


def full_gravity_torques(machine: Machine, q, *, payload_mass=0.0) -> Array:
    """Gravity torques ``G(q) = dV/dq``, ``(4,)`` N m (row 1 is identically zero)."""
    q = _state(machine, q)
    links = _link_data(machine, payload_mass)
    tau = _rnea(links, _joints(links, q), None, [0.0] * _N, _state(machine, machine.gravity), None)
    return _stack(tau, q.dtype)


def full_coriolis_torques(machine: Machine, q, qd, *, payload_mass=0.0) -> Array:
    """Coriolis and centrifugal torques ``C(q, qd) qd``, ``(4,)`` N m."""
    q, qd = _state(machine, q), _state(machine, qd)
    links = _link_data(machine, payload_mass)
    return _stack(_rnea(links, _joints(links, q), list(qd), [0.0] * _N, 0.0, None), q.dtype)


def full_bias_forces(machine: Machine, q, qd, *, f_tip=None, payload_mass=0.0) -> Array:
    """``C(q, qd) qd + G(q) - J_tip^T f_tip``, ``(4,)`` N m (no friction)."""
    q, qd = _state(machine, q), _state(machine, qd)
    links = _link_data(machine, payload_mass)
    g = _state(machine, machine.gravity)
    return _stack(_rnea(links, _joints(links, q), list(qd), [0.0] * _N, g, _vec(f_tip, q.dtype)), q.dtype)


def full_friction_torques(machine: Machine, qd) -> Array:
    """Joint friction ``B(qd)``, ``(4,)`` N m.

    Swing: viscous ``machine.swing.viscous * qd1``; joints 2-4: the digging
    model's viscous plus smoothed Coulomb friction
    (:func:`exdyn_jax.dynamics.friction_torques`).
    """
    qd = _state(machine, qd)
    swing = _state(machine, machine.swing.viscous) * qd[0]
    return jnp.concatenate([swing[None], friction_torques(machine, qd[1:]).astype(qd.dtype)])


def full_inverse_dynamics(machine: Machine, q, qd, qdd, *, f_tip=None, payload_mass=0.0) -> Array:
    """Total joint torque for a motion, ``D qdd + C qd + G + B(qd) - J^T f_tip``, ``(4,)`` N m.

    The torque the swing motor (joint 1) and the rams (joints 2-4) must supply.
    """
    return full_rnea(machine, q, qd, qdd, f_tip=f_tip, payload_mass=payload_mass) + full_friction_torques(
        machine, qd
    )


def _cholesky_solve(D, b) -> list:
    """Unrolled Cholesky solve on nested sequences: ``D[i][j]`` (only ``i >= j`` read), ``b[i]``."""
    n = len(b)
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        acc = D[j][j]
        for k in range(j):
            acc = acc - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(acc)
        for i in range(j + 1, n):
            acc = D[i][j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]
            L[i][j] = acc / L[j][j]
    y: list = []
    for i in range(n):  # L y = b
        acc = b[i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]
        y.append(acc / L[i][i])
    x: list = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - L[k][i] * x[k]
        x[i] = acc / L[i][i]
    return x


def cholesky_solve(D: Array, b: Array) -> Array:
    """Solve ``D x = b`` for a symmetric positive definite ``(n, n)`` D, ``b`` ``(n,)``.

    The factorisation ``D = L L^T`` and both triangular solves are unrolled (n is
    static and small): under ``vmap`` this is a few dozen fused multiply-adds per
    state instead of a batched LAPACK call. Only the lower triangle of D is read.
    """
    n = D.shape[-1]
    return jnp.stack(_cholesky_solve([[D[i, j] for j in range(n)] for i in range(n)], [b[i] for i in range(n)]))


def full_forward_dynamics(machine: Machine, q, qd, tau, f_tip=None, *, payload_mass=0.0) -> Array:
    """Joint accelerations for applied joint torques ``tau`` ``(4,)`` N m.

    ``qdd = D^-1 (tau + J^T f_tip - C qd - G - B(qd))`` by an unrolled Cholesky
    solve; friction is included. The joint rotations (4 cos, 4 sin) are shared
    between the mass matrix and the bias pass. Returns ``(4,)`` rad/s^2.
    """
    q, qd, tau = _state(machine, q), _state(machine, qd), _state(machine, tau)
    links = _link_data(machine, payload_mass)
    joints = _joints(links, q)
    D = _columns(links, joints)
    g = _state(machine, machine.gravity)
    bias = _rnea(links, joints, list(qd), [0.0] * _N, g, _vec(f_tip, q.dtype))
    fric = full_friction_torques(machine, qd)
    rhs = [tau[i] - bias[i] - fric[i] for i in range(_N)]
    D = [[_as_array(x, q.dtype) for x in row] for row in D]
    return jnp.stack(_cholesky_solve(D, rhs))


# ----------------------------------------------------------------------------- energies


def full_com_positions(machine: Machine, q) -> Array:
    """World positions of the centres of mass G1..G4, ``(4, 3)`` m (from the DH frames)."""
    q = _state(machine, q)
    links = _link_data(machine)
    T = frames(machine, q)[1:]  # A_0^i, i = 1..4
    s = jnp.stack([_stack(list(v), q.dtype) for v in links.s])
    return jnp.einsum("ijk,ik->ij", T[:, :3, :3], s) + T[:, :3, 3]


def full_kinetic_energy(machine: Machine, q, qd, *, payload_mass=0.0) -> Array:
    """Kinetic energy ``T = sum_i (m_i |v_Gi|^2 + w_i . I_i w_i) / 2``, J.

    Computed from the link velocities of a Newton-Euler velocity recursion
    rather than from ``D(q)`` (it equals ``qd^T D(q) qd / 2``; the tests check).
    """
    q, qd = _state(machine, q), _state(machine, qd)
    links = _link_data(machine, payload_mass)
    joints = _joints(links, q)
    omega: Vec = _ZERO3
    vel: Vec = _ZERO3  # velocity of O_{i-1}
    T: Scalar = 0.0
    for i in range(_N):
        omega = _vadd(_to_child(joints[i], omega), _vscale(qd[i], links.z[i]))
        vel = _vadd(_to_child(joints[i], vel), _cross(omega, links.p[i]))
        v_com = _vadd(vel, _cross(omega, links.s[i]))
        rot = _dot(omega, _vmul(links.inertia[i], omega))
        T = _add(T, 0.5 * _add(_mul(links.mass[i], _dot(v_com, v_com)), rot))
    return _as_array(T, q.dtype)


def full_potential_energy(machine: Machine, q, *, payload_mass=0.0) -> Array:
    """``V = g sum_i m_i z_Gi``, J (zero at the height of the boom foot)."""
    q = _state(machine, q)
    mass = _stack(_link_data(machine, payload_mass).mass, q.dtype)
    return _state(machine, machine.gravity) * jnp.sum(mass * full_com_positions(machine, q)[:, 2])


def full_energies(machine: Machine, q, qd, *, payload_mass=0.0) -> tuple[Array, Array]:
    """``(T, V)``: kinetic and potential energy of the four-link chain, J."""
    return (
        full_kinetic_energy(machine, q, qd, payload_mass=payload_mass),
        full_potential_energy(machine, q, payload_mass=payload_mass),
    )
