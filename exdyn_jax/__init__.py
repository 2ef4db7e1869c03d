"""exdyn-jax: a differentiable JAX simulator of a hydraulic excavator digging soil.

Built on Koivo, Thoma, Kocaoglan and Andrade-Cetto (1996). The public API works
on the digging model (swing locked), ``q = [theta2, theta3, theta4]``, SI units.
Enable float64 yourself where you need it::

    import jax
    jax.config.update("jax_enable_x64", True)
"""


# Names are imported on first use (PEP 562): ``import exdyn_jax`` and the
# ``exdyn`` command start without loading JAX, so ``exdyn --help`` answers at
# once and a Ctrl-C while JAX loads reaches the command's own handler.

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

__version__ = "0.1.0"

#: where each public name lives
_SOURCES = {
    "AlekseevaSoil": "exdyn_jax.soil",
    "Controller": "exdyn_jax.controller",
    "FEESoil": "exdyn_jax.soil",
    "MixedSoil": "exdyn_jax.soil",
    "PRESET_NAMES": "exdyn_jax.soil_classes",
    "SOIL_CLASSES": "exdyn_jax.soil_classes",
    "SOIL_MODELS": "exdyn_jax.soil",
    "SoilClass": "exdyn_jax.soil_classes",
    "ZeleninSoil": "exdyn_jax.soil",
    "make_soil": "exdyn_jax.soil_classes",
    "soil_model_name": "exdyn_jax.soil",
    "soil_preset": "exdyn_jax.soil_classes",
    "DigPlan": "exdyn_jax.reference",
    "Gains": "exdyn_jax.controller",
    "SoilContact": "exdyn_jax.soil",
    "default_dig_plan": "exdyn_jax.reference",
    "dig_path": "exdyn_jax.reference",
    "paper_gains": "exdyn_jax.controller",
    "ram_forces_for_torques": "exdyn_jax.rams",
    "replace": "exdyn_jax._pytree",
    "rollout": "exdyn_jax.simulation",
    "sample_reference": "exdyn_jax.reference",
    "second_order_gains": "exdyn_jax.controller",
    "silty_clay_1996": "exdyn_jax.soil",
    "simulate": "exdyn_jax.simulation",
    "simulate_batch": "exdyn_jax.simulation",
    "SimResult": "exdyn_jax.simulation",
    "SimSummary": "exdyn_jax.simulation",
    "SimOptions": "exdyn_jax.sim_options",
    "Plant": "exdyn_jax.plant",
    "PlantState": "exdyn_jax.plant",
    "plant_derivative": "exdyn_jax.plant",
    "rk4": "exdyn_jax.integrator",
    "State": "exdyn_jax.closed_loop",
    "StepInputs": "exdyn_jax.closed_loop",
    "Signals": "exdyn_jax.closed_loop",
    "step": "exdyn_jax.closed_loop",
    "Scenario": "exdyn_jax.scenario",
    "paper_scenario": "exdyn_jax.scenario",
    "run_scenario": "exdyn_jax.scenario",
    "vary": "exdyn_jax.variation",
    "simulate_varied": "exdyn_jax.variation",
    "soil_force": "exdyn_jax.soil",
    "tip_force": "exdyn_jax.soil",
    "Machine": "exdyn_jax.machine",
    "MachineError": "exdyn_jax.machine",
    "ReachError": "exdyn_jax.kinematics",
    "bias_forces": "exdyn_jax.dynamics",
    "coriolis_torques": "exdyn_jax.dynamics",
    "energies": "exdyn_jax.dynamics",
    "forward_dynamics": "exdyn_jax.dynamics",
    "friction_torques": "exdyn_jax.dynamics",
    "gamma_matrix": "exdyn_jax.rams",
    "gravity_torques": "exdyn_jax.dynamics",
    "inverse_dynamics": "exdyn_jax.dynamics",
    "inverse_kinematics": "exdyn_jax.kinematics",
    "koivo1996": "exdyn_jax.machine",
    "koivo1996_centroidal": "exdyn_jax.machine",
    "load_machine": "exdyn_jax.machine",
    "mass_matrix": "exdyn_jax.dynamics",
    "ram_jacobian": "exdyn_jax.rams",
    "ram_lengths": "exdyn_jax.rams",
    "save_machine": "exdyn_jax.machine",
    "tip_jacobian": "exdyn_jax.kinematics",
    "tip_position": "exdyn_jax.kinematics",
    "validate_machine": "exdyn_jax.machine",
}

__all__ = list(_SOURCES)


def __getattr__(name: str):
    module = _SOURCES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_SOURCES})


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from exdyn_jax.soil import AlekseevaSoil, FEESoil, MixedSoil, SOIL_MODELS, SoilContact, ZeleninSoil, silty_clay_1996, soil_force, soil_model_name, tip_force  # noqa: F401
    from exdyn_jax.controller import Controller, Gains, paper_gains, second_order_gains  # noqa: F401
    from exdyn_jax.soil_classes import PRESET_NAMES, SOIL_CLASSES, SoilClass, make_soil, soil_preset  # noqa: F401
    from exdyn_jax.reference import DigPlan, default_dig_plan, dig_path, sample_reference  # noqa: F401
    from exdyn_jax.rams import gamma_matrix, ram_forces_for_torques, ram_jacobian, ram_lengths  # noqa: F401
    from exdyn_jax._pytree import replace  # noqa: F401
    from exdyn_jax.simulation import SimResult, SimSummary, rollout, simulate, simulate_batch  # noqa: F401
    from exdyn_jax.scenario import Scenario, paper_scenario, run_scenario  # noqa: F401
    from exdyn_jax.sim_options import SimOptions  # noqa: F401
    from exdyn_jax.plant import Plant, PlantState, plant_derivative  # noqa: F401
    from exdyn_jax.integrator import rk4  # noqa: F401
    from exdyn_jax.closed_loop import Signals, State, StepInputs, step  # noqa: F401
    from exdyn_jax.variation import simulate_varied, vary  # noqa: F401
    from exdyn_jax.machine import Machine, MachineError, koivo1996, koivo1996_centroidal, load_machine, save_machine, validate_machine  # noqa: F401
    from exdyn_jax.kinematics import ReachError, inverse_kinematics, tip_jacobian, tip_position  # noqa: F401
    from exdyn_jax.dynamics import bias_forces, coriolis_torques, energies, forward_dynamics, friction_torques, gravity_torques, inverse_dynamics, mass_matrix  # noqa: F401
