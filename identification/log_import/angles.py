"""Joint angles from other sensors: ram lengths and absolute link inclinations.

The digging model's angles are the relative DH angles ``q = [theta2, theta3,
theta4]`` (``docs/model.md``): theta2 is the boom's angle from x0 (swing
locked, level base), theta3 the arm's from the boom, theta4 the bucket's from
the arm. An IMU on a link measures its absolute inclination ``phi_k = theta2 +
... + theta_k`` (from x0, counter-clockwise), so ``theta_k = phi_k -
phi_(k-1)``, wrapped to ``[-pi, pi)``; :func:`relative_from_inclination` does
that against whatever gave the previous joints.

Each ram spans one joint, so its pin-to-pin length ``L_k(theta_k)``
(:func:`exdyn_jax.rams.ram_lengths`) is a function of its own angle; over the
machine's joint range it is monotonic, and :func:`joint_angle_from_ram_length`
inverts it: a dense table, then Newton steps on the lever arm ``dL/dtheta``
(:func:`exdyn_jax.rams.ram_lever_arms`) to rounding.
"""

from __future__ import annotations

import numpy as np

__all__ = ["AngleError", "joint_angle_from_ram_length", "relative_from_inclination", "wrap_angle"]

_TABLE_POINTS = 4001
_NEWTON_STEPS = 3


class AngleError(ValueError):
    """A conversion to joint angles is impossible (length outside the ram's range...)."""


def wrap_angle(a) -> np.ndarray:
    """Angles wrapped to ``[-pi, pi)``, rad, same shape."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def relative_from_inclination(inclination, previous_absolute) -> np.ndarray:
    """``theta_k = wrap(phi_k - phi_(k-1))`` ``(N,)`` rad from the link's absolute
    inclination ``phi_k`` ``(N,)`` rad and the previous link's absolute angle
    ``phi_(k-1) = theta2 + ... + theta_(k-1)`` ``(N,)`` rad (0 for the boom)."""
    return wrap_angle(np.asarray(inclination, dtype=np.float64) - np.asarray(previous_absolute, dtype=np.float64))


def _lengths_and_levers_one(machine, q):
    from exdyn_jax.rams import ram_lengths, ram_lever_arms

    return ram_lengths(machine, q), ram_lever_arms(machine, q)


_lengths_and_levers_jit = None


def _lengths_and_levers(machine, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ram lengths and lever arms ``(N, 3)`` at ``q`` ``(N, 3)``: one program per
    number of rows, the machine an argument (not a constant of the program)."""
    global _lengths_and_levers_jit
    import jax
    import jax.numpy as jnp

    if _lengths_and_levers_jit is None:
        _lengths_and_levers_jit = jax.jit(jax.vmap(_lengths_and_levers_one, in_axes=(None, 0)))
    L, dL = _lengths_and_levers_jit(machine, jnp.asarray(q, dtype=jnp.float64))
    return np.asarray(L, dtype=np.float64), np.asarray(dL, dtype=np.float64)


def joint_angle_from_ram_length(machine, joint: int, length, *, tolerance_m: float = 1e-3) -> np.ndarray:
    """The joint angle ``theta_(joint+2)`` ``(N,)`` rad at which ram ``joint``
    (0 boom, 1 arm, 2 bucket) has pin-to-pin length ``length`` ``(N,)`` m.

    The inverse is taken over the machine's joint range
    (``machine.joints.lower/upper``), where the length is monotonic. Lengths
    outside the range the ram covers there (beyond ``tolerance_m``) raise
    :class:`AngleError`; within the tolerance they are clipped to the range.
    """
    # float64 throughout: the caller enables jax_enable_x64 (the import verb does)
    length = np.asarray(length, dtype=np.float64)
    lo = float(np.asarray(machine.joints.lower)[joint])
    hi = float(np.asarray(machine.joints.upper)[joint])
    grid = np.linspace(lo, hi, _TABLE_POINTS)
    # each ram depends only on its own joint, so one table row varies all three
    q_table = np.stack([np.linspace(float(np.asarray(machine.joints.lower)[k]), float(np.asarray(machine.joints.upper)[k]),
                                    _TABLE_POINTS) for k in range(3)], axis=1)
    L_table = _lengths_and_levers(machine, q_table)[0][:, joint]
    steps = np.diff(L_table)
    if not (np.all(steps > 0) or np.all(steps < 0)):
        raise AngleError(f"the ram length of joint theta{joint + 2} is not monotonic over the joint range "
                         f"[{lo:.4g}, {hi:.4g}] rad; it cannot be inverted")
    increasing = steps[0] > 0
    Lmin, Lmax = float(L_table.min()), float(L_table.max())
    bad = np.flatnonzero((length < Lmin - tolerance_m) | (length > Lmax + tolerance_m))
    if bad.size:
        raise AngleError(f"ram length {length[bad[0]]:.6g} m (sample {bad[0]}) is outside the range "
                         f"[{Lmin:.6g}, {Lmax:.6g}] m that the ram of theta{joint + 2} covers over its joint range "
                         f"(wrong unit or offset?)")
    Lc = np.clip(length, Lmin, Lmax)
    xp, fp = (L_table, grid) if increasing else (L_table[::-1], grid[::-1])
    theta = np.interp(Lc, xp, fp)
    q = np.zeros((theta.shape[0], 3))
    for k in range(3):
        q[:, k] = 0.5 * (float(np.asarray(machine.joints.lower)[k]) + float(np.asarray(machine.joints.upper)[k]))
    for _ in range(_NEWTON_STEPS):
        q[:, joint] = theta
        L, dL = _lengths_and_levers(machine, q)
        theta = np.clip(theta - (L[:, joint] - Lc) / dL[:, joint], lo, hi)
    return theta
