"""The plant: the digging machine, the soil it digs and their right-hand side.

    D qdd + C qd + G + B = Gamma(q) F_ram + J_tip^T F_tip(q, qd, s)
    ds/dt = engagement(z_tip) |xd_tip|          (s = cut length sum(dx))

:class:`Plant` is the model data (parameters as pytree leaves), :class:`PlantState`
the integrated state, :func:`plant_derivative` its time derivative for held
inputs. The paper's plant takes the ram forces as its inputs; with a hydraulic
drive (a :class:`~exdyn_jax.hydraulic_drive.DriveState` in ``PlantState.drive``)
the inputs are the spool commands and the ram forces come from the chamber
pressures (``docs/hydraulics.md``). Both plants have the rams' stroke-end
cushions (:func:`exdyn_jax.hydraulic_drive.end_stop_force`, exactly zero inside
the strokes): the force-driven plant adds them to the applied ram forces, with
the parameters of :class:`EndStops`. Inside the simulator every state entry is a scalar (a 3-tuple of
scalars for the joints), so that under ``vmap`` each is one ``(B,)`` array and
XLA vectorises across the batch. A new state of the plant is a new field of
:class:`PlantState` and its rate in :func:`plant_derivative`: the integrator,
the step and the loops carry the state as a pytree and need no change.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax.numpy as jnp

from exdyn_jax import soil as soil_lib
from exdyn_jax._xla.barriers import primal_identity
from exdyn_jax.dynamics import adjugate_solve_scalar, cholesky_solve_scalar, forward_dynamics_scalar
from exdyn_jax.hydraulic_drive import drive_derivative, end_stop_force
from exdyn_jax.kinematics import ChainGeometry, chain_geometry, chain_tip_jacobian
from exdyn_jax.machine import Machine, koivo1996_hydraulics
from exdyn_jax.rams import ram_lengths_and_levers

__all__ = [
    "Configuration",
    "EndStops",
    "Plant",
    "PlantState",
    "SoilTerms",
    "configuration",
    "end_stop_forces",
    "end_stops",
    "force_model_machine",
    "plant_derivative",
    "soil_terms",
    "stroke_end_engaged",
]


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


class EndStops(NamedTuple):
    """The rams' stroke-end cushions, all the force-driven plant reads of the
    hydraulic drive's parameters (the fields of
    :class:`~exdyn_jax.machine.Hydraulics` of the same names).

    Attributes:
        end_stop_stiffness: ``(3,)`` ``k_e``, N/m.
        end_stop_damping: ``(3,)`` ``c_e``, N s/m.
        end_stop_smoothing: ``d_e``, the width of the cushions' ramp, m.
    """

    end_stop_stiffness: Any
    end_stop_damping: Any
    end_stop_smoothing: Any


def end_stops(machine: Machine) -> EndStops:
    """The cushions of ``machine``: those of ``machine.hydraulics`` (a
    :class:`~exdyn_jax.machine.Hydraulics` or an :class:`EndStops`), or, for a
    machine without a drive (``hydraulics=None``), the ``koivo1996`` drive's,
    in the dtype of the ram strokes. Zero stiffness and damping turn them off."""
    h = machine.hydraulics
    if h is None:
        dtype = jnp.result_type(machine.rams.length_min)
        d = koivo1996_hydraulics()
        return EndStops(*(jnp.asarray(v, dtype) for v in (d.end_stop_stiffness, d.end_stop_damping, d.end_stop_smoothing)))
    return EndStops(h.end_stop_stiffness, h.end_stop_damping, h.end_stop_smoothing)


def force_model_machine(machine: Machine) -> Machine:
    """``machine`` as the force-driven plant reads it: ``hydraulics`` replaced by
    its :class:`EndStops`, so that a loop's constants carry the cushions and none
    of the drive's other parameters."""
    return dataclasses.replace(machine, hydraulics=end_stops(machine))


class _RamStop(NamedTuple):
    """One ram's cushion, as :func:`~exdyn_jax.hydraulic_drive.end_stop_force` reads it."""

    length_min: Any
    length_max: Any
    end_stop_stiffness: Any
    end_stop_damping: Any
    end_stop_smoothing: Any


def _ram_stop(machine: Machine, stops: EndStops, i: int) -> _RamStop:
    r = machine.rams
    return _RamStop(jnp.asarray(r.length_min)[..., i], jnp.asarray(r.length_max)[..., i],
                    jnp.asarray(stops.end_stop_stiffness)[..., i], jnp.asarray(stops.end_stop_damping)[..., i],
                    stops.end_stop_smoothing)


def end_stop_forces(machine: Machine, lengths, rates) -> tuple:
    """The cushions' forces on the three rams (3-tuple, N, positive extends) at
    ram lengths ``L`` (m) and rates ``Ldot`` (m/s), 3-tuples: exactly zero
    inside the strokes ``machine.rams.length_min .. length_max``."""
    stops = end_stops(machine)
    return tuple(end_stop_force(lengths[i], rates[i], _ram_stop(machine, stops, i)) for i in range(3))


def stroke_end_engaged(machine: Machine, lengths) -> tuple:
    """Whether each ram's cushion is engaged (3-tuple of bools): its length
    ``L`` within the cushions' ``end_stop_smoothing`` of a stroke end, or beyond it."""
    stops = end_stops(machine)
    out = []
    for i in range(3):
        p = _ram_stop(machine, stops, i)
        d = p.end_stop_smoothing
        out.append((lengths[i] <= p.length_min + d) | (lengths[i] >= p.length_max - d))
    return tuple(out)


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
        ram_forces: the applied ram forces, N, to which the end stops'
            ``F_stop`` is added (:func:`end_stop_forces`); with a ``drive`` (a
            static choice: the state's structure), the spool commands
            (dimensionless), the ram forces then being ``p_h A_h - p_r A_r + F_stop``.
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
    ram_rates = tuple(here.levers[i] * qd[i] for i in range(3))
    if state.drive is not None:  # the inputs are spool commands: the forces come from the drive
        ram_forces, drive_rates = drive_derivative(plant.machine, here.lengths, ram_rates, state.drive, ram_forces)
    else:  # the applied forces, and the cushions where a ram is at a stroke end
        stop = end_stop_forces(plant.machine, here.lengths, ram_rates)
        ram_forces = tuple(ram_forces[i] + stop[i] for i in range(3))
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


