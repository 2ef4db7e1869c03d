"""Rigid-body dynamics of the digging model (swing locked, three joints).

Equation of motion (``docs/model-conventions.md``)::

    D(q) qdd + C(q, qd) qd + G(q) + B(qd) = Gamma(q) F_ram + J_tip(q)^T F_tip

Torques come from a recursive Newton-Euler pass (eqs. 4-14, as corrected)
specialised to the plane of the digging motion: forward recursion of link
angular rates and accelerations and of joint and centre-of-mass linear
accelerations, backward recursion of joint forces and moments. The inertia
matrix is the composite sum ``sum_i m_i Jv_i^T Jv_i + I_i Jw_i^T Jw_i``.

The kernels (``*_scalar``) work on tuples of scalars (see
:class:`~exdyn_jax.kinematics.ChainGeometry`) because that is what XLA
vectorises best across a batch; the array functions below wrap them. Gravity enters as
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

from exdyn_jax._xla.elementary import inv_sqrt
from exdyn_jax.kinematics import ChainGeometry, chain_geometry
from exdyn_jax.machine import Machine


__all__ = [
    "rnea_scalar",
    "mass_matrix_scalar",
    "cholesky_solve_scalar",
    "adjugate_solve_scalar",
    "friction_scalar",
    "forward_dynamics_scalar",
    "rnea",
    "mass_matrix",
    "gravity_torques",
    "coriolis_torques",
    "bias_forces",
    "friction_torques",
    "inverse_dynamics",
    "forward_dynamics",
    "forward_dynamics_joint_major",
    "com_positions",
    "kinetic_energy",
    "potential_energy",
    "energies",
]


def _masses(machine: Machine, payload_mass):
    """Link masses (3-tuple, kg) with the optional payload point mass at G4.

    The paper keeps the bucket mass constant; with the payload option the soil
    in the bucket is a point mass at the bucket's centre of mass, which adds
    mass but no centroidal inertia.
    """
    m = machine.links.mass
    return (m[0], m[1], m[2] + payload_mass)


def rnea_scalar(machine: Machine, geo: ChainGeometry, qd, qdd, *, gravity=True, f_tip=None, payload_mass=0.0):
    """Planar recursive Newton-Euler on scalars (see :class:`ChainGeometry`).

    Args:
        geo: the chain at the configuration.
        qd, qdd: tuples of three scalars (rad/s, rad/s^2).
        f_tip: ``(fx, fz)`` force on the edge, N, or ``None``.

    Returns:
        tuple of three joint torques, N m: ``D qdd + C qd + G - J^T f_tip``
        (``G`` only if ``gravity``).
    """
    mass = _masses(machine, payload_mass)
    inertia = machine.links.inertia_zz
    g = machine.gravity if gravity else 0.0 * machine.gravity
    omega = (qd[0], qd[0] + qd[1], qd[0] + qd[1] + qd[2])
    alpha = (qdd[0], qdd[0] + qdd[1], qdd[0] + qdd[1] + qdd[2])
    ax, az = 0.0 * g, g  # the base accelerates upward: gravity
    a_com, r_link, r_com = [], [], []
    for i in range(3):  # forward recursion
        (x0, z0), (x1, z1) = geo.joints[i], geo.joints[i + 1]
        gx, gz = geo.coms[i]
        rl, rc = (x1 - x0, z1 - z0), (gx - x0, gz - z0)
        w2 = omega[i] * omega[i]
        a_com.append((ax - alpha[i] * rc[1] - w2 * rc[0], az + alpha[i] * rc[0] - w2 * rc[1]))
        ax, az = ax - alpha[i] * rl[1] - w2 * rl[0], az + alpha[i] * rl[0] - w2 * rl[1]
        r_link.append(rl)
        r_com.append(rc)
    # backward recursion: (fx, fz), n = force and moment on link i from link i-1
    if f_tip is None:
        fx = fz = 0.0 * g
    else:
        fx, fz = -f_tip[0], -f_tip[1]
    n = 0.0 * g
    tau = [None, None, None]
    for i in (2, 1, 0):
        rl, rc = r_link[i], r_com[i]
        nfx, nfz = mass[i] * a_com[i][0] + fx, mass[i] * a_com[i][1] + fz
        n = (
            inertia[i] * alpha[i]
            + n
            + (rc[0] * nfz - rc[1] * nfx)
            + ((rl[0] - rc[0]) * fz - (rl[1] - rc[1]) * fx)
        )
        tau[i] = n
        fx, fz = nfx, nfz
    return tuple(tau)


def mass_matrix_scalar(machine: Machine, geo: ChainGeometry, payload_mass=0.0):
    """Unique entries ``(D00, D01, D02, D11, D12, D22)`` of the inertia matrix, kg m^2.

    Composite form ``D_jk = sum_{i >= max(j, k)} m_i (G_i - O_j).(G_i - O_k) + I_i``
    (planar: the COM Jacobian columns are ``e_z x (G_i - O_j)``).
    """
    mass = _masses(machine, payload_mass)
    inertia = machine.links.inertia_zz
    D = {}
    for j in range(3):
        for k in range(j, 3):
            total = 0.0
            for i in range(k, 3):
                gx, gz = geo.coms[i]
                (xj, zj), (xk, zk) = geo.joints[j], geo.joints[k]
                total = total + mass[i] * ((gx - xj) * (gx - xk) + (gz - zj) * (gz - zk)) + inertia[i]
            D[j, k] = total
    return D[0, 0], D[0, 1], D[0, 2], D[1, 1], D[1, 2], D[2, 2]


@jax.custom_jvp
def cholesky_solve_scalar(D, b):
    """Solve ``D x = b`` for symmetric positive definite ``D`` given as its unique
    entries ``(D00, D01, D02, D11, D12, D22)`` and ``b`` a 3-tuple, by an
    unrolled Cholesky factorisation (cheap under ``vmap``; no LAPACK call).

    Differentiated as a linear solve, ``dx = D^-1 (db - dD x)`` with the same
    factor, rather than through the factorisation's square roots and
    divisions: fewer operations in forward and reverse mode, and the same
    derivative to rounding.
    """
    return _cholesky_substitute(_cholesky_factor(D), b)


@cholesky_solve_scalar.defjvp
def _cholesky_solve_jvp(primals, tangents):
    return _linear_solve_jvp(_cholesky_factor, _cholesky_substitute, primals, tangents)


def _linear_solve_jvp(factor_of, substitute, primals, tangents):
    """JVP of ``x = D^-1 b`` for either solve: ``dx = D^-1 (db - dD x)``, by
    ``substitute`` with the factor of ``D`` the primal solve used."""
    D, b = primals
    dD, db = tangents
    factor = factor_of(D)
    x = substitute(factor, b)
    d00, d01, d02, d11, d12, d22 = dD
    r = (
        db[0] - (d00 * x[0] + d01 * x[1] + d02 * x[2]),
        db[1] - (d01 * x[0] + d11 * x[1] + d12 * x[2]),
        db[2] - (d02 * x[0] + d12 * x[1] + d22 * x[2]),
    )
    return x, substitute(factor, r)


def _root_divisor(x):
    # sqrt(x) to divide by. XLA rewrites a division by a square root into a
    # product with an rsqrt, which XLA:CPU does not vectorise in float64 without
    # AVX-512 (see _xla.elementary.inv_sqrt); a root written as x * (sqrt(x) / x) is not
    # rewritten. The divisions stay divisions: XLA copies products with
    # reciprocals into every consumer, which makes the batched step much slower
    # (docs/benchmarks.md, "float64 on AVX2").
    x = jnp.asarray(x)
    return x * inv_sqrt(x) if x.dtype == jnp.float64 else jnp.sqrt(x)


def _cholesky_factor(D):
    d00, d01, d02, d11, d12, d22 = D
    l00 = _root_divisor(d00)
    l10 = d01 / l00
    l20 = d02 / l00
    l11 = _root_divisor(d11 - l10 * l10)
    l21 = (d12 - l20 * l10) / l11
    l22 = _root_divisor(d22 - l20 * l20 - l21 * l21)
    return l00, l10, l20, l11, l21, l22


def _cholesky_substitute(factor, b):
    l00, l10, l20, l11, l21, l22 = factor
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return x0, x1, x2


@jax.custom_jvp
def adjugate_solve_scalar(D, b):
    """Solve ``D x = b`` for symmetric positive definite 3x3 ``D`` given as its
    unique entries ``(D00, D01, D02, D11, D12, D22)`` and ``b`` a 3-tuple.

    By the adjugate, ``x = adj(D) b / det(D)``: one division and no square
    root. For one trajectory (unbatched) it is the faster solve: XLA:CPU ends
    a fused kernel at every division or root that has several readers and
    recomputes the kernel's inputs in each, so :func:`cholesky_solve_scalar`
    (three roots, nine divisions) split each RK4 stage of the dig into 18
    kernels and about 2 970 scalar operations, the adjugate into 5 kernels
    and about 930. Batched it is much the slower one (figures in
    ``docs/benchmarks.md``, "Batched digs and Monte-Carlo throughput"):
    without those kernel boundaries XLA recomputes the
    inertia matrix and the bias torques for every entry of the solution, and
    for a batch each recomputation costs a whole vector of work. The default
    machine's inertia matrix is well conditioned (condition number about
    200-350 along the paper's dig), and both solves agree with LAPACK's to
    1e-12 on it (``tests/test_dynamics.py``).

    Differentiated as a linear solve, ``dx = D^-1 (db - dD x)`` with the same
    adjugate and determinant, rather than through the arithmetic of the
    solve.
    """
    return _apply_inverse(_adjugate(D), b)


@adjugate_solve_scalar.defjvp
def _adjugate_solve_jvp(primals, tangents):
    return _linear_solve_jvp(_adjugate, _apply_inverse, primals, tangents)


def _adjugate(D):
    """Unique entries of ``adj(D)`` (symmetric) and ``1 / det(D)``."""
    d00, d01, d02, d11, d12, d22 = D
    a00 = d11 * d22 - d12 * d12
    a01 = d02 * d12 - d01 * d22
    a02 = d01 * d12 - d02 * d11
    a11 = d00 * d22 - d02 * d02
    a12 = d01 * d02 - d00 * d12
    a22 = d00 * d11 - d01 * d01
    det = d00 * a00 + d01 * a01 + d02 * a02
    return (a00, a01, a02, a11, a12, a22), 1.0 / det


def _apply_inverse(factor, b):
    (a00, a01, a02, a11, a12, a22), inv_det = factor
    return (
        (a00 * b[0] + a01 * b[1] + a02 * b[2]) * inv_det,
        (a01 * b[0] + a11 * b[1] + a12 * b[2]) * inv_det,
        (a02 * b[0] + a12 * b[1] + a22 * b[2]) * inv_det,
    )


def friction_scalar(machine: Machine, qd):
    """Joint friction on a 3-tuple of rates, N m."""
    fr = machine.friction
    return tuple(fr.viscous[i] * qd[i] + fr.coulomb[i] * jnp.tanh(qd[i] / fr.velocity_scale) for i in range(3))


def forward_dynamics_scalar(machine: Machine, geo: ChainGeometry, qd, tau, *, f_tip=None, payload_mass=0.0,
                            solve=None):
    """Joint accelerations (3-tuple, rad/s^2) on scalars; friction included.

    ``solve(D, b)``: the inertia-matrix solve, :func:`cholesky_solve_scalar`
    (the default, for batches) or :func:`adjugate_solve_scalar` (for one
    trajectory).
    """
    solve = cholesky_solve_scalar if solve is None else solve
    zero = (0.0 * qd[0],) * 3
    h = rnea_scalar(machine, geo, qd, zero, f_tip=f_tip, payload_mass=payload_mass)
    b = friction_scalar(machine, qd)
    D = mass_matrix_scalar(machine, geo, payload_mass)
    return solve(D, tuple(tau[i] - h[i] - b[i] for i in range(3)))


# ----------------------------------------------------------------------------- array API


def _tuple(x):
    x = jnp.asarray(x)
    return x[..., 0], x[..., 1], x[..., 2]


def _geometry(machine: Machine, q):
    return chain_geometry(machine, *_tuple(q))


def rnea(machine: Machine, q, qd, qdd, *, gravity=True, f_tip=None, payload_mass=0.0):
    """Planar recursive Newton-Euler: joint torques for a motion, ``(3,)`` N m.

    Returns ``D qdd + C qd + G - J_tip^T f_tip`` (``G`` only if ``gravity``;
    friction is not included: see :func:`friction_torques`).
    """
    f = None if f_tip is None else _pair(f_tip)
    tau = rnea_scalar(
        machine, _geometry(machine, q), _tuple(qd), _tuple(qdd), gravity=gravity, f_tip=f, payload_mass=payload_mass
    )
    return jnp.stack(tau, axis=-1)


def _pair(v):
    v = jnp.asarray(v)
    return v[..., 0], v[..., 1]


def mass_matrix(machine: Machine, q, *, payload_mass=0.0):
    """Inertia matrix ``D(q)``, ``(3, 3)`` kg m^2, symmetric positive definite."""
    d00, d01, d02, d11, d12, d22 = mass_matrix_scalar(machine, _geometry(machine, q), payload_mass)
    return jnp.stack([jnp.stack([d00, d01, d02]), jnp.stack([d01, d11, d12]), jnp.stack([d02, d12, d22])])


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


def forward_dynamics(machine: Machine, q, qd, tau, *, f_tip=None, payload_mass=0.0):
    """Joint accelerations for a total applied joint torque ``tau`` ``(3,)`` N m.

    ``qdd = D^-1 (tau + J^T f_tip - C qd - G - B(qd))`` by a Cholesky solve;
    friction is included. Returns ``(3,)`` rad/s^2.
    """
    f = None if f_tip is None else _pair(f_tip)
    qdd = forward_dynamics_scalar(
        machine, _geometry(machine, q), _tuple(qd), _tuple(tau), f_tip=f, payload_mass=payload_mass
    )
    return jnp.stack(qdd, axis=-1)


def forward_dynamics_joint_major(machine: Machine, q, qd, tau, *, f_tip=None, payload_mass=0.0, barrier=None):
    """:func:`forward_dynamics` for a batch laid out joint-major, without ``vmap``.

    Args:
        q, qd, tau: ``(3, ...)`` arrays: joint i is ``q[i]``, any batch shape after.
        f_tip: ``(2, ...)`` or ``None``.
        barrier: ``None``, or a run-time boolean ``True`` (pass it as an argument
            of the jitted caller): a fusion barrier after the trigonometry, which
            stops XLA:CPU from recomputing it in every consumer; pays for batches
            of thousands, costs microseconds for a single state.

    Returns:
        ``(3, ...)`` rad/s^2. Every operation is elementwise over the batch, which
        is the layout XLA:CPU vectorises best (about 1.4x faster than
        ``vmap(forward_dynamics)`` over ``(B, 3)`` rows).
    """
    q, qd, tau = jnp.asarray(q), jnp.asarray(qd), jnp.asarray(tau)
    geo = chain_geometry(machine, q[0], q[1], q[2], barrier=barrier)
    f = None if f_tip is None else (jnp.asarray(f_tip)[0], jnp.asarray(f_tip)[1])
    qdd = forward_dynamics_scalar(machine, geo, (qd[0], qd[1], qd[2]), (tau[0], tau[1], tau[2]), f_tip=f, payload_mass=payload_mass)
    return jnp.stack(qdd)


def com_positions(machine: Machine, q):
    """Centres of mass G2, G3, G4 in the x0-z0 plane, ``(3, 2)`` m."""
    geo = _geometry(machine, q)
    return jnp.stack([jnp.stack([x + machine.links.a1, z]) for x, z in geo.coms])


def kinetic_energy(machine: Machine, q, qd, *, payload_mass=0.0):
    """``T = qd^T D(q) qd / 2``, J."""
    qd = jnp.asarray(qd)
    return 0.5 * qd @ mass_matrix(machine, q, payload_mass=payload_mass) @ qd


def potential_energy(machine: Machine, q, *, payload_mass=0.0):
    """``V = g sum_i m_i z_Gi``, J (zero at the height of the boom foot)."""
    z = com_positions(machine, q)[:, 1]
    return machine.gravity * sum(m * z[i] for i, m in enumerate(_masses(machine, payload_mass)))


def energies(machine: Machine, q, qd, *, payload_mass=0.0):
    """``(T, V)``: kinetic and potential energy, J."""
    return (
        kinetic_energy(machine, q, qd, payload_mass=payload_mass),
        potential_energy(machine, q, payload_mass=payload_mass),
    )
