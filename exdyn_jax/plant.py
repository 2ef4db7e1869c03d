"""The plant: the digging machine, the soil it digs and their right-hand side.

    D qdd + C qd + G + B = Gamma(q) F_ram + J_tip^T F_tip(q, qd, s)
    ds/dt = engagement(z_tip) |xd_tip|          (s = cut length sum(dx))

:class:`Plant` is the model data (parameters as pytree leaves), :class:`PlantState`
the integrated state, :func:`plant_derivative` its time derivative for held
inputs. The paper's plant takes the ram forces as its inputs; with a hydraulic
drive (a :class:`~exdyn_jax.hydraulic_drive.DriveState` in ``PlantState.drive``)
the inputs are the spool commands and the ram forces come from the chamber
pressures (``docs/hydraulics.md``). Inside the simulator every state entry is a scalar (a 3-tuple of
scalars for the joints), so that under ``vmap`` each is one ``(B,)`` array and
XLA vectorises across the batch. A new state of the plant is a new field of
:class:`PlantState` and its rate in :func:`plant_derivative`: the integrator,
the step and the loops carry the state as a pytree and need no change.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from exdyn_jax import soil as soil_lib
from exdyn_jax._xla.barriers import primal_identity
from exdyn_jax.dynamics import adjugate_solve_scalar, cholesky_solve_scalar, forward_dynamics_scalar
from exdyn_jax.hydraulic_drive import drive_derivative
from exdyn_jax.kinematics import ChainGeometry, chain_geometry, chain_tip_jacobian
from exdyn_jax.machine import Machine
from exdyn_jax.rams import ram_lengths_and_levers

__all__ = ["Configuration", "Plant", "PlantState", "SoilTerms", "configuration", "plant_derivative", "soil_terms"]


class Plant(NamedTuple):
    """What is simulated: the machine and what its bucket digs.

    Attributes:
        machine: the true machine.
        soil: a soil model (:mod:`exdyn_jax.soil`), or ``None`` for free air.
        contact: its :class:`~exdyn_jax.soil.SoilContact` (ignored in free air).
    """

    machine: Machine
    soil: Any = None
    contact: Any = None

    @property
    def in_soil(self) -> bool:
        return self.soil is not None


class PlantState(NamedTuple):
    """State of the plant: joint angles ``q`` rad, rates ``qd`` rad/s (3-tuples of
    scalars inside the simulator, ``(3,)`` or ``(N, 3)`` arrays outside it), the
    soil state ``cut`` (the cut length sum(dx), m) and the hydraulic drive's state
    ``drive`` (a :class:`~exdyn_jax.hydraulic_drive.DriveState`), or ``None`` for
    the paper's force-driven plant (an empty subtree: nothing to integrate)."""

    q: Any
    qd: Any
    cut: Any
    drive: Any = None


class Configuration(NamedTuple):
    """Everything the plant and the controller need at one configuration."""

    geo: ChainGeometry
    levers: tuple  # dL_k/dtheta_k, m/rad
    lengths: tuple  # ram lengths, m
    jx: tuple  # edge Jacobian rows
    jz: tuple

    @property
    def tip(self) -> tuple:
        """The edge's height above the boom foot and its x relative to O1 (add ``a1`` for x0)."""
        return self.geo.joints[3]


class SoilTerms(NamedTuple):
    """The soil's effect at one state: force ``(fx, fz)`` on the edge (N), the
    cut-length rate (m/s) and the payload mass in the bucket (kg)."""

    force: tuple
    cut_rate: Any
    payload: Any


def configuration(machine: Machine, q, barrier=None, *, levers_too: bool = False) -> Configuration:
    """Kinematics and ram levers at joint angles ``q`` (3-tuple of scalars).

    ``barrier`` (an unbatched run-time ``True``, or ``None``) materialises the
    chain geometry once (:mod:`exdyn_jax._xla.barriers`), and with
    ``levers_too`` the ram lengths, levers and edge Jacobian as well. Their
    tangents pass unmaterialised, so that a vmap over tangent directions reads
    the values once per trajectory and fuses the tangents freely.
    """
    geo = chain_geometry(machine, *q)
    if barrier is not None:
        # joint O1 is the constant origin: kept out, so that XLA still sees the zeros
        c, s, joints, coms = primal_identity(barrier, (geo.c, geo.s, geo.joints[1:], geo.coms))
        geo = ChainGeometry(c, s, (geo.joints[0], *joints), coms)
    lengths, levers = ram_lengths_and_levers(machine, geo)
    jx, jz = chain_tip_jacobian(geo)
    if barrier is not None and levers_too:
        lengths, levers, jx, jz = primal_identity(barrier, (lengths, levers, jx, jz))
    return Configuration(geo, levers, lengths, jx, jz)


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def soil_terms(plant: Plant, at: Configuration, qd, cut, barrier=None) -> SoilTerms:
    """The soil's force, cut-length rate and payload at a state (zeros in free air);
    ``barrier`` materialises them (see :func:`configuration`)."""
    vx, vz = _dot3(at.jx, qd), _dot3(at.jz, qd)
    z = at.tip[1]
    if plant.soil is None:
        zero = 0.0 * z
        return SoilTerms((zero, zero), zero, 0.0)
    f = soil_lib.tip_force_xz(plant.soil, plant.contact, z, vx, vz, cut)
    rate = soil_lib.cut_length_rate(plant.contact, z, vx)
    payload = soil_lib.payload_mass(plant.soil, plant.contact, cut)
    if barrier is None:
        return SoilTerms(f, rate, payload)
    if isinstance(payload, (int, float)):  # a Python zero: XLA should keep seeing it
        f, rate = primal_identity(barrier, (f, rate))
        return SoilTerms(f, rate, payload)
    return SoilTerms(*primal_identity(barrier, (f, rate, payload)))


_SOLVES = {"adjugate": adjugate_solve_scalar, "cholesky": cholesky_solve_scalar}


def plant_derivative(plant: Plant, state: PlantState, ram_forces, *, solve: str = "cholesky", barrier=None,
                     barrier_solve: bool = False, at=None) -> PlantState:
    """Time derivative of the plant state for held inputs (3-tuple or ``(3,)``).

    Args:
        plant: the machine and the soil.
        state: ``q`` and ``qd`` as 3-tuples of scalars or ``(3,)`` arrays; with
            a ``drive``, its entries as 3-tuples too.
        ram_forces: the ram forces, N; with a ``drive`` (a static choice: the
            state's structure), the spool commands (dimensionless), the ram
            forces then being ``p_h A_h - p_r A_r + F_stop``.
        solve: ``"cholesky"`` or ``"adjugate"`` (see :mod:`exdyn_jax.dynamics`).
        barrier: see :func:`configuration`; with ``barrier_solve`` the ram
            levers, the edge Jacobian and the inertia solve's inputs and
            solution are materialised too.
        at: ``(Configuration, SoilTerms)`` at ``state`` when the caller has them.

    Returns:
        :class:`PlantState` of 3-tuples: ``(qd, qdd, cut rate)``, and with a
        drive its rates (a :class:`~exdyn_jax.hydraulic_drive.DriveState`).
    """
    q, qd = tuple(state.q[i] for i in range(3)), tuple(state.qd[i] for i in range(3))
    if at is None:
        here = configuration(plant.machine, q, barrier, levers_too=barrier_solve)
        soil = soil_terms(plant, here, qd, state.cut, barrier)
    else:
        here, soil = at
    drive_rates = None
    if state.drive is not None:  # the inputs are spool commands: the forces come from the drive
        ram_rates = tuple(here.levers[i] * qd[i] for i in range(3))
        ram_forces, drive_rates = drive_derivative(plant.machine, here.lengths, ram_rates, state.drive, ram_forces)
    tau = tuple(here.levers[i] * ram_forces[i] for i in range(3))
    solver = _SOLVES[solve]
    if barrier is not None and barrier_solve:
        solver = _behind_barrier(barrier, solver)
    qdd = forward_dynamics_scalar(plant.machine, here.geo, qd, tau, f_tip=soil.force, payload_mass=soil.payload,
                                  solve=solver)
    return PlantState(qd, qdd, soil.cut_rate, drive_rates)


def _behind_barrier(barrier, solve):
    """``solve`` with its inputs (the inertia matrix, the torques) and its
    solution materialised."""
    def solve_once(D, b):
        return primal_identity(barrier, solve(*primal_identity(barrier, (D, b))))

    return solve_once


