"""Kinematics: DH transforms, joint and tip positions, tip Jacobian, inverse kinematics.

Frames follow the paper's Table 1 with the corrected eq. (1) (row 3 is
``[0, sin alpha_i, cos alpha_i, d_i]``): ``d = 0``, ``a = [a1, a2, a3, a4]``,
``alpha = [90 deg, 0, 0, 0]``. With the swing angle theta1 locked at zero the
digging motion is planar in x0 (forward) - z0 (up); the origin is on the swing
axis at the height of the boom foot.

The digging model uses ``q = [theta2, theta3, theta4]`` (``(3,)``, rad); the
full model prepends theta1. Positions are in metres.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax._xla.barriers import runtime_identity
from exdyn_jax._xla.elementary import sincos
from exdyn_jax.machine import Machine


__all__ = [
    "ReachError",
    "dh_transform",
    "dh_parameters",
    "frames",
    "tip_position_3d",
    "PlanarChain",
    "ChainGeometry",
    "chain_geometry",
    "chain_tip_jacobian",
    "bucket_angle",
    "joint_positions",
    "tip_position",
    "tip_jacobian",
    "tip_velocity",
    "inverse_kinematics_unchecked",
    "inverse_kinematics",
    "check_joint_targets",
    "inverse_kinematics_3d",
]


class ReachError(ValueError):
    """An inverse-kinematics target is out of reach or outside the joint limits."""


# ----------------------------------------------------------------------------- DH (3-D)


def dh_transform(theta, a, alpha, d=0.0):
    """Homogeneous transform ``A_{i-1}^i`` of eq. (1), corrected. Returns ``(4, 4)``."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -ca * st, sa * st, a * ct]),
            jnp.stack([st, ca * ct, -sa * ct, a * st]),
            jnp.stack([zero, sa * one, ca * one, d * one]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def dh_parameters(machine: Machine):
    """DH ``(a, alpha)`` of the four joints, each ``(4,)`` (d_i = 0)."""
    lk = machine.links
    a = jnp.concatenate([jnp.reshape(lk.a1, (1,)), jnp.asarray(lk.length)])
    alpha = jnp.asarray([np.pi / 2, 0.0, 0.0, 0.0], dtype=a.dtype)
    return a, alpha


def frames(machine: Machine, q_full):
    """World poses of DH frames 0..4 for the full joint vector ``q_full`` ``(4,)``.

    Returns ``(5, 4, 4)``: ``A_0^0 = I``, ``A_0^1``, ... ``A_0^4`` (frame 4 sits at
    the bucket edge O4).
    """
    a, alpha = dh_parameters(machine)
    q_full = jnp.asarray(q_full, a.dtype)
    T = jnp.eye(4, dtype=a.dtype)
    out = [T]
    for i in range(4):
        T = T @ dh_transform(q_full[i], a[i], alpha[i])
        out.append(T)
    return jnp.stack(out)


def tip_position_3d(machine: Machine, q_full):
    """Bucket edge O4 = A_0^4 [0 0 0 1]^T in the world frame, ``(3,)`` m."""
    return frames(machine, q_full)[-1, :3, 3]


# ----------------------------------------------------------------------------- planar (digging model)


class PlanarChain(NamedTuple):
    """Planar positions of the joints in the x0-z0 plane, each ``(2,)`` m."""

    O1: jax.Array
    O2: jax.Array
    O3: jax.Array
    O4: jax.Array


class ChainGeometry(NamedTuple):
    """The digging chain at one configuration, on scalars.

    Every entry is a scalar array (or a tuple of them), so that under ``vmap``
    each becomes one ``(B,)`` array: XLA then vectorises across the batch
    instead of across 2- and 3-vectors. Positions are relative to the boom foot
    O1 (add ``a1`` to x for x0).

    Attributes:
        c, s: cosines and sines of the absolute link angles
            ``(theta2, theta23, theta234)``.
        joints: ``((x, z) of O1, O2, O3, O4)``, m.
        coms: ``((x, z) of G2, G3, G4)``, m.
    """

    c: tuple
    s: tuple
    joints: tuple
    coms: tuple


def chain_geometry(machine: Machine, q2, q3, q4, *, barrier=None) -> ChainGeometry:
    """Link directions, joint and centre-of-mass positions for scalar joint angles.

    Only three sine/cosine pairs are evaluated (of the absolute link angles, by
    :func:`exdyn_jax._xla.elementary.sincos`); the centre-of-mass directions follow by
    angle addition with the constant offsets ``sigma_i``, which keeps the
    transcendental count low in the simulator's inner loop. ``barrier``, a
    run-time boolean ``True``, materialises the trigonometry once for large
    batches (see :func:`exdyn_jax._xla.barriers.runtime_identity`).
    """
    lk = machine.links
    phi = (q2, q2 + q3, q2 + q3 + q4)
    pairs = runtime_identity(barrier, tuple(sincos(p) for p in phi))
    s = tuple(p[0] for p in pairs)
    c = tuple(p[1] for p in pairs)
    cs, ss = jnp.cos(lk.com_angle), jnp.sin(lk.com_angle)
    zero = jnp.zeros_like(q2)
    joints = [(zero, zero)]
    coms = []
    for i in range(3):
        x0, z0 = joints[-1]
        r = lk.com_distance[i]
        coms.append((x0 + r * (c[i] * cs[i] - s[i] * ss[i]), z0 + r * (s[i] * cs[i] + c[i] * ss[i])))
        joints.append((x0 + lk.length[i] * c[i], z0 + lk.length[i] * s[i]))
    return ChainGeometry(c, s, tuple(joints), tuple(coms))


def chain_tip_jacobian(geo: ChainGeometry):
    """Tip Jacobian entries from a :class:`ChainGeometry`: ``((dx/dq2, dx/dq3,
    dx/dq4), (dz/dq2, dz/dq3, dz/dq4))``. Column j is ``e_z x (O4 - O_j)``."""
    xt, zt = geo.joints[3]
    dx = tuple(-(zt - geo.joints[j][1]) for j in range(3))
    dz = tuple(xt - geo.joints[j][0] for j in range(3))
    return dx, dz


def _unpack(q):
    q = jnp.asarray(q)
    return q[..., 0], q[..., 1], q[..., 2]


def bucket_angle(q):
    """Bucket orientation ``phi = theta2 + theta3 + theta4`` (rad)."""
    return jnp.sum(jnp.asarray(q), axis=-1)


def joint_positions(machine: Machine, q) -> PlanarChain:
    """Positions O1..O4 in the x0-z0 plane for the digging model ``q`` ``(3,)``."""
    geo = chain_geometry(machine, *_unpack(q))
    a1 = machine.links.a1
    return PlanarChain(*(jnp.stack([x + a1, z]) for x, z in geo.joints))


def tip_position(machine: Machine, q):
    """Bucket edge ``(x0, z0)`` in m for ``q = [theta2, theta3, theta4]``. Returns ``(2,)``."""
    x, z = chain_geometry(machine, *_unpack(q)).joints[3]
    return jnp.stack([x + machine.links.a1, z])


def tip_jacobian(machine: Machine, q):
    """Jacobian ``d(x0, z0)/dq`` of the bucket edge, ``(2, 3)`` m/rad."""
    dx, dz = chain_tip_jacobian(chain_geometry(machine, *_unpack(q)))
    return jnp.stack([jnp.stack(dx), jnp.stack(dz)])


def tip_velocity(machine: Machine, q, qd):
    """Bucket-edge velocity ``(xd0, zd0)``, ``(2,)`` m/s."""
    return tip_jacobian(machine, q) @ jnp.asarray(qd)


# ----------------------------------------------------------------------------- inverse kinematics


def _ik_raw(machine: Machine, x, z, phi):
    """Closed-form IK (arm-folded branch, theta3 < 0). Shapes broadcast; NaN when
    the wrist point O3 is out of reach."""
    lk = machine.links
    a2, a3, a4 = lk.length[0], lk.length[1], lk.length[2]
    xw = x - lk.a1 - a4 * jnp.cos(phi)
    zw = z - a4 * jnp.sin(phi)
    c3 = (xw**2 + zw**2 - a2**2 - a3**2) / (2 * a2 * a3)
    theta3 = -jnp.arccos(c3)
    theta2 = jnp.arctan2(zw, xw) - jnp.arctan2(a3 * jnp.sin(theta3), a2 + a3 * jnp.cos(theta3))
    theta4 = phi - theta2 - theta3
    return jnp.stack([theta2, theta3, theta4], axis=-1), c3


def inverse_kinematics_unchecked(machine: Machine, x, z, phi):
    """Traceable closed-form IK: edge ``(x, z)`` (m) and bucket angle ``phi`` (rad)
    to ``q`` ``(..., 3)``. Unreachable targets give NaN; use inside ``jit``."""
    return _ik_raw(machine, x, z, phi)[0]


def _is_traced(*xs) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(xs))


def inverse_kinematics(machine: Machine, x, z, phi, *, check: bool = True, tolerance: float = 1e-9):
    """Closed-form inverse kinematics of the digging model.

    Args:
        machine: the machine.
        x, z: bucket-edge target in the x0-z0 plane, m (scalars or arrays of one shape).
        phi: bucket angle ``theta2 + theta3 + theta4`` at the target, rad.
        check: when the inputs are concrete, raise :class:`ReachError` naming the
            first target that is out of reach or whose solution leaves the joint
            limits (by more than ``tolerance`` rad). Under ``jit`` no check is made
            and unreachable targets give NaN.

    Returns:
        ``q`` of shape ``broadcast(x, z, phi).shape + (3,)``, on the branch with the
        arm folded under the boom (theta3 < 0).
    """
    q, c3 = _ik_raw(machine, x, z, phi)
    if check and not _is_traced(machine, x, z, phi, q):
        check_joint_targets(machine, np.asarray(q), np.asarray(c3), x, z, phi, tolerance=tolerance)
    return q


def check_joint_targets(
    machine: Machine, q, c3, x, z, phi, *, tolerance: float = 1e-9, times=None, ram_lengths=None
):
    """Raise :class:`ReachError` for the earliest bad target, saying why.

    A target is bad if it is out of reach (``|cos theta3| > 1``), needs a joint
    outside its limits (by more than ``tolerance`` rad), or, when
    ``ram_lengths`` ``(K, 3)`` are given, a ram outside its stroke limits. The
    earliest bad target is reported, with the first of those reasons that
    applies to it. ``times`` (same shape as ``x``) names targets by time.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float).reshape(-1, 3))
    c3 = np.asarray(c3, dtype=float).reshape(-1)
    shape = np.broadcast_shapes(np.shape(x), np.shape(z), np.shape(phi))
    xs, zs, ps = (np.broadcast_to(np.asarray(v, dtype=float), shape).reshape(-1) for v in (x, z, phi))
    ts = None if times is None else np.broadcast_to(np.asarray(times, dtype=float), shape).reshape(-1)

    def name(k: int) -> str:
        lead = f"t = {ts[k]:.4f} s" if ts is not None else (f"target {k}" if xs.size > 1 else "target")
        return f"{lead} (x = {xs[k]:.4f} m, z = {zs[k]:.4f} m, phi = {ps[k]:.4f} rad)"

    lo = np.asarray(machine.joints.lower, dtype=float)
    hi = np.asarray(machine.joints.upper, dtype=float)
    unreachable = ~(np.abs(c3) <= 1.0)
    joint_out = ((q < lo - tolerance) | (q > hi + tolerance)) & ~unreachable[:, None]
    bad = unreachable | joint_out.any(axis=1)
    if ram_lengths is not None:
        L = np.asarray(ram_lengths, dtype=float).reshape(-1, 3)
        Lmin, Lmax = np.asarray(machine.rams.length_min), np.asarray(machine.rams.length_max)
        stroke_out = ((L < Lmin - 1e-6) | (L > Lmax + 1e-6)) & ~unreachable[:, None]
        bad |= stroke_out.any(axis=1)
    rows = np.flatnonzero(bad)
    if not rows.size:
        return
    k = rows[0]
    if unreachable[k]:
        a2, a3 = float(np.asarray(machine.links.length)[0]), float(np.asarray(machine.links.length)[1])
        raise ReachError(
            f"{name(k)} is out of reach: the bucket pin O3 would need to be outside the "
            f"annulus {abs(a2 - a3):.3f}-{a2 + a3:.3f} m around the boom foot"
        )
    if joint_out[k].any():
        j = int(np.flatnonzero(joint_out[k])[0])
        raise ReachError(
            f"{name(k)} needs theta{j + 2} = {q[k, j]:.4f} rad, outside the joint limits "
            f"[{lo[j]:.4f}, {hi[j]:.4f}]"
        )
    j = int(np.flatnonzero(stroke_out[k])[0])
    raise ReachError(
        f"{name(k)} needs {('boom', 'arm', 'bucket')[j]} ram length {L[k, j]:.4f} m, outside the stroke "
        f"limits [{Lmin[j]:.4f}, {Lmax[j]:.4f}] m"
    )


def inverse_kinematics_3d(machine: Machine, target, phi, *, check: bool = True):
    """IK of the full model for a 3-D edge target ``(x0, y0, z0)`` (m) and bucket angle.

    The swing angle is ``theta1 = atan2(y0, x0)``; the remaining joints solve the
    planar problem at radius ``hypot(x0, y0)``. Returns ``(..., 4)``.
    """
    target = jnp.asarray(target)
    theta1 = jnp.arctan2(target[..., 1], target[..., 0])
    r = jnp.hypot(target[..., 0], target[..., 1])
    q = inverse_kinematics(machine, r, target[..., 2], phi, check=check)
    return jnp.concatenate([theta1[..., None], q], axis=-1)
