"""Baseline (a) of the Monte-Carlo benchmark: the closed-loop dig written plainly in NumPy.

This is the loop that :func:`exdyn_jax.simulation.simulate` runs (with
``record=False``, no sensor noise, no measurement delay, one RK4 step per
control period), re-written as a Python loop over the control periods whose
every operation is a NumPy operation on ``(B,)`` arrays, one sample of the
batch per element. The batch is a set of soils differing in ``k_s`` (the
Monte-Carlo shape of the work in ``bench_montecarlo.py``).

Per control period ``k`` (``dt`` = the reference's sample period):

* controller, at the state at ``t_k``: the soil force the edge feels is read as
  the load ``F_load = -J^T F_tip``; acceleration-space computed torque
  ``tau = D_hat (qdd_d + Kd edot + Kp e) + C_hat qd + G_hat + B(qd) + ff
  + Kf (F_load - F_load_d)`` with the nominal model (link masses times
  ``1 + mass_offset``), or in torque space ``tau = ff + Kf (...) + Kp e + Kd
  edot``; ram forces ``Gamma^-1 tau`` clipped at ``[-pull, push]`` and held over
  the period;
* plant, one classical RK4 step of length ``dt`` of
  ``D qdd + C qd + G + B = Gamma(q) (F_ram + F_stop) + J^T F_tip`` and
  ``d(cut)/dt = engagement(z_tip) |xd_tip|``, with ``Gamma(q)`` re-evaluated at
  every stage (the ram forces are held, not the torques) and ``F_stop`` the
  stroke-end cushions (exactly zero inside the strokes);
* divergence: a non-finite state freezes that sample and stops its figures of
  merit. The stall test and the other figures of merit of ``simulate`` are
  not computed (the loop returns the MSE and the peak ram forces).

The dynamics are the closed-form ``D``, ``C``, ``G`` of
:mod:`exdyn_jax.closed_form` (equal to the recursive Newton-Euler the JAX
simulator uses) plus the smoothed joint friction ``B(qd)``; the lever arms
``dL_k/dtheta_k`` are differentiated by hand from the pin geometry of
:mod:`exdyn_jax.rams`; the soil force is eq. (86) with the contact of
:mod:`exdyn_jax.soil` (smooth or hard mode). The optional payload mass
(``SoilContact.payload``) is not implemented here.

What is not timed: :func:`numpy_inputs` converts the pytrees to Python floats
and NumPy arrays and precomputes, with the JAX helpers exactly as ``simulate``
does outside its scan, the feed-forward torque ``ff`` and the desired load
``F_load_d`` along the reference. Both are affine in the controller soil's
``k_s`` (eq. 86 is), so for a batch of soils they are stored as
``base + k_s * slope`` rows of shape ``(N, 3)`` instead of ``(B, N, 3)`` arrays.

Public API: :func:`numpy_inputs`, :func:`run_closed_loop`, :func:`simulate_numpy`
and :func:`time_numpy`. float32 and float64 are supported (``dtype``); the
precomputation runs in float64 (it needs ``jax_enable_x64``) and is rounded to
``dtype`` once.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time
from typing import Any

import jax
import numpy as np

from exdyn_jax.controller import Controller, feedforward_torque, nominal_machine
from exdyn_jax.machine import Machine
from exdyn_jax.plant import end_stops
from exdyn_jax.reference import Reference
from exdyn_jax.simulation import desired_load
from exdyn_jax.soil import AlekseevaSoil, SoilContact

__all__ = ["NumpyLoopInputs", "numpy_inputs", "run_closed_loop", "simulate_numpy", "time_numpy"]

_DTYPES = (np.float32, np.float64)


# ----------------------------------------------------------------------------- inputs


@dataclasses.dataclass(frozen=True)
class NumpyLoopInputs:
    """Everything the NumPy loop reads, as plain Python floats and NumPy arrays.

    Attributes:
        dtype: ``np.float32`` or ``np.float64``; every array below has it.
        plant, nominal: dicts of Python floats: the true machine and the
            controller's mass-offset model (closed-form coefficients, friction,
            gravity).
        geometry: dict of Python floats: link lengths, centre-of-mass offsets,
            ram pins, ram force limits, the rams' strokes and their cushions.
        soil: dict of Python floats of the true soil except ``k_s``.
        contact: dict: ``ground_height``, ``sharpness``, ``velocity_scale``
            (floats) and ``smooth`` (bool).
        k_s: ``(B,)`` true soil cutting resistance per sample, N/m^2.
        gains: dict: ``kp``, ``kd``, ``kf`` (3-tuples of floats) and ``space``.
        q_d, qd_d, qdd_d: ``(N, 3)`` reference, rad, rad/s, rad/s^2.
        ff_base, load_d_base: ``(N, 3)`` feed-forward torque and desired load
            ``-J^T F_tip_d`` at ``k_s = 0`` of the controller's soil, N m.
        load_d_slope: ``(N, 3)`` their derivative with respect to that
            ``k_s``, N m per N/m^2, or ``None`` when the controller's soil is one
            fixed soil (then ``ff_base`` and ``load_d_base`` are the full values).
        q0, qd0: ``(B, 3)`` initial state; ``cut0`` ``(B,)`` initial cut length, m.
        period: control period = RK4 step, s (``t[1] - t[0]`` of the reference).
        t0: time of the first reference sample, s.
    """

    dtype: Any
    plant: dict
    nominal: dict
    geometry: dict
    soil: dict
    contact: dict
    k_s: np.ndarray
    gains: dict
    q_d: np.ndarray
    qd_d: np.ndarray
    qdd_d: np.ndarray
    ff_base: np.ndarray
    load_d_base: np.ndarray
    load_d_slope: np.ndarray | None
    q0: np.ndarray
    qd0: np.ndarray
    cut0: np.ndarray
    period: float
    t0: float

    @property
    def batch(self) -> int:
        return int(self.k_s.shape[0])

    @property
    def steps(self) -> int:
        return int(self.q_d.shape[0])


def _floats(x) -> tuple:
    return tuple(float(v) for v in np.asarray(x, dtype=np.float64).reshape(-1))


def _dynamics_constants(machine: Machine) -> dict:
    """Closed-form coefficients of eqs. (16)-(18) (``exdyn_jax.closed_form``) and friction."""
    lk, fr = machine.links, machine.friction
    m2, m3, m4 = _floats(lk.mass)
    l2, l3, _ = _floats(lk.length)
    L1, L2, L3 = _floats(lk.com_distance)
    I2, I3, I4 = _floats(lk.inertia_zz)
    g = float(np.asarray(machine.gravity))
    return dict(
        a=m2 * L1**2 + I2 + (m3 + m4) * l2**2,
        b=m3 * L2**2 + I3 + m4 * l3**2,
        c=m4 * L3**2 + I4,
        d5=m3 * l2 * L2,  # d = d5 cos(th3 + s5) + d3 cos th3
        d3=m4 * l2 * l3,
        k=m4 * l2 * L3,
        n=m4 * l3 * L3,
        # gravity G = g [m4 (...) + m3 (...) + m2 (...)], grouped by the cosine it multiplies
        g2=g * (m3 + m4) * l2,  # cos th2
        g23=g * m4 * l3,  # cos th23
        g23s=g * m3 * L2,  # cos(th23 + s5)
        g234s=g * m4 * L3,  # cos(th234 + s4)
        g2s=g * m2 * L1,  # cos(th2 + s9)
        viscous=_floats(fr.viscous),
        coulomb=_floats(fr.coulomb),
        friction_scale=float(np.asarray(fr.velocity_scale)),
    )


def _geometry_constants(machine: Machine) -> dict:
    lk, g, rams = machine.links, machine.linkage, machine.rams
    stops = end_stops(machine)
    f = lambda x: float(np.asarray(x))  # noqa: E731
    s9, s5, s4 = _floats(lk.com_angle)
    return dict(
        length=_floats(lk.length),
        a1=f(lk.a1),
        cos_s=(math.cos(s9), math.cos(s5), math.cos(s4)),
        sin_s=(math.sin(s9), math.sin(s5), math.sin(s4)),
        d_AB=f(g.d_AB), c11=math.cos(f(g.sigma11)), s11=math.sin(f(g.sigma11)), d_AH=f(g.d_AH), d_EH=f(g.d_EH),
        d_CF=f(g.d_CF), c8=math.cos(f(g.sigma8)), s8=math.sin(f(g.sigma8)),
        Ix=f(g.d_AI) * math.cos(f(g.sigma10)), Iz=f(g.d_AI) * math.sin(f(g.sigma10)),
        d_DP=f(g.d_DP), cP=math.cos(f(g.phi_P)), sP=math.sin(f(g.phi_P)),
        Lx=f(g.d_CL) * math.cos(f(g.sigma6)), Lz=f(g.d_CL) * math.sin(f(g.sigma6)),
        Jx=f(g.d_CJ) * math.cos(f(g.sigma7)), Jz=f(g.d_CJ) * math.sin(f(g.sigma7)),
        l_LK=f(g.l_LK), l_PK=f(g.l_PK),
        push=_floats(rams.force_push),
        pull=_floats(rams.force_pull),
        length_min=_floats(rams.length_min),
        length_max=_floats(rams.length_max),
        stop_k=_floats(stops.end_stop_stiffness),
        stop_c=_floats(stops.end_stop_damping),
        stop_d=f(stops.end_stop_smoothing),
    )


def _soil_constants(soil: AlekseevaSoil) -> dict:
    f = lambda x: float(np.asarray(x))  # noqa: E731
    return dict(
        k_p=f(soil.k_p), bh=f(soil.b) * f(soil.h), muN=f(soil.mu) * f(soil.N), eps=f(soil.eps), V_b=f(soil.V_b),
        cos_off=math.cos(f(soil.direction_offset)), sin_off=math.sin(f(soil.direction_offset)),
    )


def _as_batch(x, batch: int, shape: tuple, name: str, dtype) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    try:
        return np.ascontiguousarray(np.broadcast_to(a, (batch, *shape)), dtype=dtype)
    except ValueError:
        raise ValueError(f"{name}: expected shape {shape} or {(batch, *shape)}, got {a.shape}") from None


@jax.jit
def _desired_load_and_feedforward(nominal: Machine, gains, ctrl_soil, contact, ref):
    """``(F_load_d, ff)``, each ``(N, 3)`` N m, as ``simulate`` computes them before its
    scan (jitted: op by op it takes seconds; everything is an argument, so XLA
    does not constant-fold the reference)."""
    _, load = desired_load(ctrl_soil, contact, nominal, ref)
    return load, feedforward_torque(nominal, gains, ref.q, ref.qd, ref.qdd, load)


def numpy_inputs(
    machine: Machine,
    soil: AlekseevaSoil,
    contact: SoilContact,
    controller: Controller,
    reference: Reference,
    *,
    batch_k_s,
    nominal_soil: AlekseevaSoil | None = None,
    q0=None,
    qd0=None,
    cut0=0.0,
    dtype=np.float64,
) -> NumpyLoopInputs:
    """Convert a closed-loop problem to :class:`NumpyLoopInputs` (not timed).

    Args:
        machine: the true plant (the controller uses it with the masses offset).
        soil: the true soil; its ``k_s`` is replaced per sample by ``batch_k_s``.
        contact: contact settings (smooth or hard; ``payload`` must be off).
        controller: gains and ``mass_offset``. Its sensor noise is not applied
            (as in ``simulate`` without a key); its delay must be off.
        reference: joint-space reference at the controller rate, ``N`` samples.
        batch_k_s: ``(B,)`` specific cutting resistance of each sample, N/m^2.
        nominal_soil: the controller's soil model. ``None`` (the default of
            ``simulate``): each sample's own true soil, so the desired load
            varies with ``k_s``; a soil: the same model for every sample.
        q0, qd0: initial state ``(3,)`` or ``(B, 3)`` (default: the reference's
            first sample). cut0: initial cut length, m, scalar or ``(B,)``.
        dtype: ``np.float32`` or ``np.float64``.

    Returns:
        :class:`NumpyLoopInputs`.
    """
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be np.float32 or np.float64, got {dtype!r}")
    if not jax.config.jax_enable_x64:
        raise ValueError("numpy_inputs precomputes the feed-forward in float64: enable jax_enable_x64 first")
    if contact.payload:
        raise ValueError("contact.payload: the payload mass is not implemented in the NumPy loop")
    if contact.mode not in ("smooth", "hard"):
        raise ValueError(f"contact.mode must be 'smooth' or 'hard', got {contact.mode!r}")
    if controller.delay:
        raise ValueError("controller.delay: the one-sample measurement delay is not implemented in the NumPy loop")
    if soil is None:
        raise ValueError("soil: the NumPy loop needs a soil (free air is not a batch over soils)")
    k_s = np.asarray(batch_k_s, dtype=np.float64)
    if k_s.ndim != 1 or k_s.size == 0:
        raise ValueError(f"batch_k_s: expected a non-empty (B,) array, got shape {k_s.shape}")
    if not np.all(np.isfinite(k_s)):
        raise ValueError("batch_k_s: every value must be finite")
    B = k_s.shape[0]
    ref = Reference(*(np.asarray(a, dtype=np.float64) for a in reference))
    if ref.q.ndim != 2 or ref.q.shape[1] != 3 or ref.q.shape[0] < 2:
        raise ValueError(f"reference.q: expected shape (N, 3) with N >= 2, got {ref.q.shape}")

    nominal = nominal_machine(machine, controller.mass_offset)
    gains = controller.gains

    def load_and_ff(ctrl_soil):
        load, ff = _desired_load_and_feedforward(nominal, gains, ctrl_soil, contact, ref)
        return np.asarray(load, np.float64), np.asarray(ff, np.float64)

    if nominal_soil is None:
        # F_r is affine in k_s (eq. 86), so is the desired load and (by its
        # definition) the feed-forward: store base + k_s * slope, not (B, N, 3)
        zero_ks = dataclasses.replace(soil, k_s=np.zeros(()))
        load_base, ff_base = load_and_ff(zero_ks)
        unit_cut = dataclasses.replace(soil, k_s=np.ones(()), mu=np.zeros(()), eps=np.zeros(()))
        load_slope, _ = load_and_ff(unit_cut)
    else:
        load_base, ff_base = load_and_ff(nominal_soil)
        load_slope = None

    cast = lambda a: np.ascontiguousarray(a, dtype=dtype)  # noqa: E731
    t = ref.t
    return NumpyLoopInputs(
        dtype=dtype,
        plant=_dynamics_constants(machine),
        nominal=_dynamics_constants(nominal),
        geometry=_geometry_constants(machine),
        soil=_soil_constants(soil),
        contact=dict(
            ground_height=float(np.asarray(contact.ground_height)),
            sharpness=float(np.asarray(contact.sharpness)),
            velocity_scale=float(np.asarray(contact.velocity_scale)),
            smooth=contact.mode == "smooth",
        ),
        k_s=cast(k_s),
        gains=dict(kp=_floats(gains.kp), kd=_floats(gains.kd), kf=_floats(gains.kf), space=gains.space),
        q_d=cast(ref.q),
        qd_d=cast(ref.qd),
        qdd_d=cast(ref.qdd),
        ff_base=cast(ff_base),
        load_d_base=cast(load_base),
        load_d_slope=None if load_slope is None else cast(load_slope),
        q0=_as_batch(ref.q[0] if q0 is None else q0, B, (3,), "q0", dtype),
        qd0=_as_batch(ref.qd[0] if qd0 is None else qd0, B, (3,), "qd0", dtype),
        cut0=_as_batch(cut0, B, (), "cut0", dtype),
        # the same rounding as simulate: the period is a difference of reference times
        period=float(np.asarray(t[1], dtype) - np.asarray(t[0], dtype)),
        t0=float(t[0]),
    )


# ----------------------------------------------------------------------------- kernels on (B,) arrays


def _sigmoid(x):
    # 1 / (1 + exp(-x)) without overflowing exp for large |x| (float32 overflows at 88)
    e = np.exp(-np.abs(x))
    r = 1.0 / (1.0 + e)
    return np.where(x >= 0, r, e * r)


def _trig(q2, q3, q4):
    """Cosines and sines of the absolute link angles (three sin/cos pairs) and of
    the relative angles theta3, theta4, theta3 + theta4 by angle subtraction."""
    p23 = q2 + q3
    p234 = p23 + q4
    c2, s2 = np.cos(q2), np.sin(q2)
    c23, s23 = np.cos(p23), np.sin(p23)
    c234, s234 = np.cos(p234), np.sin(p234)
    c3, s3 = c23 * c2 + s23 * s2, s23 * c2 - c23 * s2
    c4, s4 = c234 * c23 + s234 * s23, s234 * c23 - c234 * s23
    c34, s34 = c234 * c2 + s234 * s2, s234 * c2 - c234 * s2
    return c2, s2, c23, s23, c234, s234, c3, s3, c4, s4, c34, s34


def _tip(geo, tr):
    """Bucket edge relative to the boom foot ``(xt, zt)`` and the tip Jacobian
    rows ``(jx, jz)``: column j is ``e_y x (O4 - O_j)`` in the plane."""
    c2, s2, c23, s23, c234, s234 = tr[:6]
    l2, l3, l4 = geo["length"]
    x2, z2 = l2 * c2, l2 * s2
    x3, z3 = x2 + l3 * c23, z2 + l3 * s23
    xt, zt = x3 + l4 * c234, z3 + l4 * s234
    jx = (-zt, -(zt - z2), -(zt - z3))
    jz = (xt, xt - x2, xt - x3)
    return zt, jx, jz


def _levers(geo, tr):
    """Lever arms ``dL_k/dtheta_k`` of the three rams (the diagonal of Gamma), m/rad,
    by differentiating the ram lengths of :mod:`exdyn_jax.rams` by hand along
    ``d(cos, sin)/dtheta = (-sin, cos)``, and the lengths ``L_k``, m."""
    c2, s2 = tr[0], tr[1]
    c3, s3, c4, s4 = tr[6], tr[7], tr[8], tr[9]
    g = geo
    # boom ram: B - E in the upper-structure frame
    cb, sb = c2 * g["c11"] - s2 * g["s11"], s2 * g["c11"] + c2 * g["s11"]
    dx, dz = g["d_AB"] * cb - g["d_EH"], g["d_AB"] * sb + g["d_AH"]
    length_boom = np.sqrt(dx * dx + dz * dz)
    lever_boom = g["d_AB"] * (dz * cb - dx * sb) / length_boom
    # arm ram: F - I in the boom frame
    cf, sf = c3 * g["c8"] - s3 * g["s8"], s3 * g["c8"] + c3 * g["s8"]
    dx, dz = g["length"][0] + g["d_CF"] * cf - g["Ix"], g["d_CF"] * sf - g["Iz"]
    length_arm = np.sqrt(dx * dx + dz * dz)
    lever_arm = g["d_CF"] * (dz * cf - dx * sf) / length_arm
    # bucket ram: K - J in the arm frame, K from the four-bar (forward-mode by hand)
    cp, sp = c4 * g["cP"] - s4 * g["sP"], s4 * g["cP"] + c4 * g["sP"]
    px, pz = g["length"][1] + g["d_DP"] * cp - g["Lx"], g["d_DP"] * sp - g["Lz"]  # P - L
    dpx, dpz = -g["d_DP"] * sp, g["d_DP"] * cp
    dist = np.sqrt(px * px + pz * pz)
    ddist = (px * dpx + pz * dpz) / dist
    ex, ez = px / dist, pz / dist
    dex, dez = (dpx - ex * ddist) / dist, (dpz - ez * ddist) / dist
    lk2, pk2 = g["l_LK"] ** 2, g["l_PK"] ** 2
    a = (dist * dist + lk2 - pk2) / (2.0 * dist)
    da = ddist * (0.5 - (lk2 - pk2) / (2.0 * dist * dist))
    h = np.sqrt(lk2 - a * a)
    dh = -a * da / h
    kx = g["Lx"] + a * ex - h * ez - g["Jx"]
    kz = g["Lz"] + a * ez + h * ex - g["Jz"]
    dkx = da * ex + a * dex - dh * ez - h * dez
    dkz = da * ez + a * dez + dh * ex + h * dex
    length_bucket = np.sqrt(kx * kx + kz * kz)
    lever_bucket = (kx * dkx + kz * dkz) / length_bucket
    return (lever_boom, lever_arm, lever_bucket), (length_boom, length_arm, length_bucket)


def _ramp(x, width):
    c = np.clip(x, 0.0, width)
    return c * c / (2.0 * width) + np.maximum(x - width, 0.0)


def _end_stops(geo, lengths, rates):
    """The cushions' forces ``F_stop`` (3-tuple of ``(B,)``, N), as
    :func:`exdyn_jax.hydraulic_drive.end_stop_force`."""
    d = geo["stop_d"]
    out = []
    for i in range(3):
        e_lo, e_hi = _ramp(geo["length_min"][i] - lengths[i], d), _ramp(lengths[i] - geo["length_max"][i], d)
        e = e_lo + e_hi
        out.append(geo["stop_k"][i] * (e_lo - e_hi) - geo["stop_c"][i] * rates[i] * e / (e + d))
    return tuple(out)


def _mass_matrix(P, geo, tr):
    """Unique entries ``(D00, D01, D02, D11, D12, D22)`` of eq. (18), kg m^2."""
    c3, s3, c4, s4, c34, s34 = tr[6:]
    cs, ss = geo["cos_s"], geo["sin_s"]
    d = P["d5"] * (c3 * cs[1] - s3 * ss[1]) + P["d3"] * c3
    kc = P["k"] * (c34 * cs[2] - s34 * ss[2])
    nc = P["n"] * (c4 * cs[2] - s4 * ss[2])
    b_c = P["b"] + P["c"]
    D11 = b_c + 2.0 * nc
    D12 = P["c"] + nc
    return (P["a"] + b_c + 2.0 * (d + nc + kc), b_c + d + 2.0 * nc + kc, D12 + kc, D11, D12, P["c"])


def _bias(P, geo, tr, w):
    """``C(q, qd) qd + G(q)`` of eqs. (16)-(17), Christoffel form, N m."""
    c2, s2, c23, s23, c234, s234, c3, s3, c4, s4, c34, s34 = tr
    cs, ss = geo["cos_s"], geo["sin_s"]
    w2, w3, w4 = w
    dp = P["d5"] * (s3 * cs[1] + c3 * ss[1]) + P["d3"] * s3
    K = P["k"] * (s34 * cs[2] + c34 * ss[2])
    N = P["n"] * (s4 * cs[2] + c4 * ss[2])
    dK, KN = dp + K, K + N
    w23 = w2 + w3
    w234 = w23 + w4
    cor2 = (-dK * w3 - KN * w4) * w2 + (-dK * w23 - KN * w4) * w3 - KN * w234 * w4
    cor3 = (dK * w2 - N * w4) * w2 - N * w4 * w3 - N * w234 * w4
    cor4 = (KN * w2 + N * w3) * w2 + N * w23 * w3
    g234 = P["g234s"] * (c234 * cs[2] - s234 * ss[2])
    g23 = P["g23"] * c23 + P["g23s"] * (c23 * cs[1] - s23 * ss[1])
    G2 = P["g2"] * c2 + g23 + g234 + P["g2s"] * (c2 * cs[0] - s2 * ss[0])
    return cor2 + G2, cor3 + g23 + g234, cor4 + g234


def _friction(P, w):
    v, c, scale = P["viscous"], P["coulomb"], P["friction_scale"]
    return tuple(v[i] * w[i] + c[i] * np.tanh(w[i] / scale) for i in range(3))


def _cholesky_solve(D, b):
    """``D^-1 b`` for the SPD 3x3 ``D`` given by its unique entries (unrolled Cholesky)."""
    d00, d01, d02, d11, d12, d22 = D
    l00 = np.sqrt(d00)
    l10 = d01 / l00
    l20 = d02 / l00
    l11 = np.sqrt(d11 - l10 * l10)
    l21 = (d12 - l20 * l10) / l11
    l22 = np.sqrt(d22 - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    x0 = (y0 - l10 * x1 - l20 * x2) / l00
    return x0, x1, x2


def _soil(S, C, k_s, zt, vx, vz, cut):
    """Soil force ``(fx, fz)`` on the edge (eq. 86 with the contact of
    :mod:`exdyn_jax.soil`) and the cut-length rate, on ``(B,)`` arrays."""
    depth = C["ground_height"] - zt
    vs = C["velocity_scale"]
    if C["smooth"]:
        engaged = _sigmoid(C["sharpness"] * depth)
        speed = np.sqrt(vx * vx + vs * vs) - vs
        k = C["sharpness"]
        volume = S["bh"] * (-np.logaddexp(-k * cut, -k * (S["V_b"] / S["bh"])) / k)
    else:
        engaged = (depth > 0).astype(zt.dtype)
        speed = np.abs(vx)
        volume = np.minimum(S["bh"] * cut, S["V_b"])
    F_r = S["k_p"] * (k_s * S["bh"] + S["muN"] + S["eps"] * (1.0 + volume / S["V_b"]) * S["bh"] * cut)
    inv = 1.0 / np.sqrt(vx * vx + vz * vz + vs * vs)
    ux, uz = -vx * inv, -vz * inv
    scale = engaged * F_r
    co, so = S["cos_off"], S["sin_off"]
    return (scale * (co * ux + so * uz), scale * (-so * ux + co * uz)), engaged * speed


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _point(inp: NumpyLoopInputs, state):
    """What the plant and the controller share at one state: the trigonometry,
    the tip Jacobian, the soil force ``(fx, fz)``, the cut-length rate and the
    ram lever arms and lengths."""
    q2, q3, q4, w2, w3, w4, cut = state
    w = (w2, w3, w4)
    tr = _trig(q2, q3, q4)
    zt, jx, jz = _tip(inp.geometry, tr)
    f_tip, cut_rate = _soil(inp.soil, inp.contact, inp.k_s, zt, _dot3(jx, w), _dot3(jz, w), cut)
    return tr, jx, jz, f_tip, cut_rate, _levers(inp.geometry, tr)


def _plant_derivative(inp: NumpyLoopInputs, state, forces, point=None):
    """``(qd, qdd, d cut/dt)`` of the plant for held ram forces (3-tuples of
    ``(B,)`` arrays); ``point``: :func:`_point` at ``state`` if already known."""
    w = state[3:6]
    tr, jx, jz, (fx, fz), cut_rate, (levers, lengths) = _point(inp, state) if point is None else point
    geo, P = inp.geometry, inp.plant
    h = _bias(P, geo, tr, w)
    fr = _friction(P, w)
    stop = _end_stops(geo, lengths, tuple(levers[i] * w[i] for i in range(3)))
    rhs = tuple(levers[i] * (forces[i] + stop[i]) + (jx[i] * fx + jz[i] * fz) - h[i] - fr[i] for i in range(3))
    qdd = _cholesky_solve(_mass_matrix(P, geo, tr), rhs)
    return (*w, *qdd, cut_rate)


def _control(inp: NumpyLoopInputs, state, k: int, rows):
    """Clipped ram forces ``(3 x (B,))`` of the controller at period ``k``, the
    tracking error ``q_d - q`` and the :func:`_point` at ``state``."""
    q, w = state[:3], state[3:6]
    geo, gains = inp.geometry, inp.gains
    q_d, qd_d, qdd_d, ff_b, load_b, slope = (r[k] for r in rows)
    if slope is None:
        ff, load_d = ff_b, load_b
    else:
        ff = tuple(ff_b[i] + inp.k_s * slope[i] for i in range(3))
        load_d = tuple(load_b[i] + inp.k_s * slope[i] for i in range(3))
    point = _point(inp, state)
    tr, jx, jz, (fx, fz), _, (levers, _) = point
    load = tuple(-(jx[i] * fx + jz[i] * fz) for i in range(3))  # what a force sensor at the edge reads
    e = tuple(q_d[i] - q[i] for i in range(3))
    ed = tuple(qd_d[i] - w[i] for i in range(3))
    kp, kd, kf = gains["kp"], gains["kd"], gains["kf"]
    force = tuple(ff[i] + kf[i] * (load[i] - load_d[i]) for i in range(3))
    if gains["space"] == "torque":
        tau = tuple(force[i] + kp[i] * e[i] + kd[i] * ed[i] for i in range(3))
    else:
        N = inp.nominal
        v = tuple(qdd_d[i] + kd[i] * ed[i] + kp[i] * e[i] for i in range(3))
        D = _mass_matrix(N, geo, tr)
        h = _bias(N, geo, tr, w)
        fr = _friction(N, w)
        Dv = (
            D[0] * v[0] + D[1] * v[1] + D[2] * v[2],
            D[1] * v[0] + D[3] * v[1] + D[4] * v[2],
            D[2] * v[0] + D[4] * v[1] + D[5] * v[2],
        )
        tau = tuple(Dv[i] + h[i] + fr[i] + force[i] for i in range(3))
    push, pull = geo["push"], geo["pull"]
    forces = tuple(np.clip(tau[i] / levers[i], -pull[i], push[i]) for i in range(3))  # Gamma is diagonal
    return forces, e, point


def _rk4(inp: NumpyLoopInputs, state, forces, h: float, point=None):
    """One classical RK4 step of length ``h`` (s), stages in the order of
    ``exdyn_jax.simulation.rk4_step``; ``point``: :func:`_point` at ``state``."""
    total = state
    trial = state
    for offset, weight in ((0.5, 1.0), (0.5, 2.0), (1.0, 2.0), (0.0, 1.0)):
        k = _plant_derivative(inp, trial, forces, point)
        point = None
        if offset:
            trial = tuple(x + (offset * h) * d for x, d in zip(state, k))
        total = tuple(t + (weight * (h / 6.0)) * d for t, d in zip(total, k))
    return total


def run_closed_loop(inp: NumpyLoopInputs) -> dict:
    """Run the closed loop over the whole reference (this is what is timed).

    Returns a dict of NumPy arrays (dtype ``inp.dtype`` unless stated):
        q_final, qd_final: ``(B, 3)`` state after the last period, rad, rad/s.
        cut_final: ``(B,)`` cut length, m.
        mse_joint: ``(B, 3)`` mean squared tracking error per joint, rad^2
            (over the periods before divergence); mse: ``(B,)`` its mean.
        peak_ram_force: ``(B, 3)`` largest |F| applied per ram, N.
        diverged: ``(B,)`` bool; divergence_time: ``(B,)`` s (``inf`` if none).
    """
    dt = inp.dtype
    B, n = inp.batch, inp.steps
    h = inp.period
    # python floats per row: indexing them is cheaper than NumPy scalars, and as
    # "weak" scalars they keep the (B,) arrays in their dtype
    rows = (
        inp.q_d.tolist(), inp.qd_d.tolist(), inp.qdd_d.tolist(), inp.ff_base.tolist(), inp.load_d_base.tolist(),
        [None] * n if inp.load_d_slope is None else inp.load_d_slope.tolist(),
    )
    state = (*(inp.q0[:, i].copy() for i in range(3)), *(inp.qd0[:, i].copy() for i in range(3)), inp.cut0.copy())
    sum_e2 = [np.zeros(B, dt) for _ in range(3)]
    peak = [np.zeros(B, dt) for _ in range(3)]
    diverged_at = np.full(B, n, dtype=np.int64)
    alive = np.ones(B, dtype=bool)
    any_dead = False
    for k in range(n):
        forces, e, point = _control(inp, state, k, rows)
        new = _rk4(inp, state, forces, h, point)
        ok = alive.copy()
        for i in range(3):
            ok &= np.isfinite(new[i]) & np.isfinite(new[3 + i])
        if not any_dead and ok.all():  # the usual case: nothing to freeze
            state = new
            for i in range(3):
                sum_e2[i] += e[i] * e[i]
                np.maximum(peak[i], np.abs(forces[i]), out=peak[i])
            continue
        state = tuple(np.where(ok, a, b) for a, b in zip(new, state))
        for i in range(3):
            sum_e2[i] = np.where(ok, sum_e2[i] + e[i] * e[i], sum_e2[i])
            peak[i] = np.where(ok, np.maximum(peak[i], np.abs(forces[i])), peak[i])
        diverged_at = np.where(alive & ~ok, k, diverged_at)
        alive = alive & ok
        any_dead = True
    steps_done = np.maximum(np.minimum(diverged_at, n), 1).astype(dt)
    mse_joint = np.stack(sum_e2, axis=1) / steps_done[:, None]
    diverged = diverged_at < n
    return dict(
        q_final=np.stack(state[:3], axis=1),
        qd_final=np.stack(state[3:6], axis=1),
        cut_final=state[6],
        mse_joint=mse_joint,
        mse=mse_joint.mean(axis=1),
        peak_ram_force=np.stack(peak, axis=1),
        diverged=diverged,
        divergence_time=np.where(diverged, inp.t0 + (diverged_at + 1) * h, np.inf),
    )


def simulate_numpy(
    machine: Machine,
    soil: AlekseevaSoil,
    contact: SoilContact,
    controller: Controller,
    reference: Reference,
    *,
    batch_k_s,
    dtype=np.float64,
    **options,
) -> dict:
    """:func:`numpy_inputs` then :func:`run_closed_loop`: the NumPy counterpart of
    ``vmap(simulate, k_s)(...).summary`` (``options``: ``nominal_soil``, ``q0``,
    ``qd0``, ``cut0``). Returns the dict of
    :func:`run_closed_loop`."""
    inp = numpy_inputs(machine, soil, contact, controller, reference, batch_k_s=batch_k_s, dtype=dtype, **options)
    return run_closed_loop(inp)


def time_numpy(
    machine: Machine,
    soil: AlekseevaSoil,
    contact: SoilContact,
    controller: Controller,
    reference: Reference,
    *,
    batch_k_s,
    dtype=np.float64,
    repeats: int = 3,
    **options,
) -> dict:
    """Time :func:`run_closed_loop` (the preparation is timed apart).

    Args: as :func:`simulate_numpy`; ``repeats`` timed runs (>= 1).

    Returns:
        dict: ``batch``, ``steps`` (controller periods per dig), ``dtype`` (name),
        ``prepare_s`` (the untimed conversion and precomputation), ``run_s``
        (list of the runs), ``median_s``, ``best_s``, ``steps_per_s`` (controller
        steps of the whole batch per second, median), ``digs_per_s`` (median),
        ``mse`` (``(B,)`` of the last run, to check the work was done).
    """
    if int(repeats) < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    t0 = time.perf_counter()
    inp = numpy_inputs(machine, soil, contact, controller, reference, batch_k_s=batch_k_s, dtype=dtype, **options)
    prepare_s = time.perf_counter() - t0
    runs, out = [], None
    for _ in range(int(repeats)):
        t0 = time.perf_counter()
        out = run_closed_loop(inp)
        runs.append(time.perf_counter() - t0)
    med = statistics.median(runs)
    return dict(
        batch=inp.batch,
        steps=inp.steps,
        dtype=np.dtype(dtype).name,
        prepare_s=prepare_s,
        run_s=runs,
        median_s=med,
        best_s=min(runs),
        steps_per_s=inp.batch * inp.steps / med,
        digs_per_s=inp.batch / med,
        mse=out["mse"],
    )
