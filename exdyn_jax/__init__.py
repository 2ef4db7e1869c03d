"""exdyn-jax: a differentiable JAX simulator of a hydraulic excavator digging soil.

Built on Koivo, Thoma, Kocaoglan and Andrade-Cetto (1996). The public API works
on the digging model (swing locked), ``q = [theta2, theta3, theta4]``, SI units.
Enable float64 yourself where you need it::

    import jax
    jax.config.update("jax_enable_x64", True)
"""

from exdyn_jax.dynamics import (
    bias_forces,
    coriolis_torques,
    energies,
    forward_dynamics,
    friction_torques,
    gravity_torques,
    inverse_dynamics,
    mass_matrix,
)
from exdyn_jax.kinematics import ReachError, inverse_kinematics, tip_jacobian, tip_position
from exdyn_jax.machine import (
    Machine,
    MachineError,
    koivo1996,
    koivo1996_centroidal,
    load_machine,
    save_machine,
    validate_machine,
)
from exdyn_jax._pytree import replace
from exdyn_jax.controller import Controller, Gains, paper_gains, second_order_gains
from exdyn_jax.rams import gamma_matrix, ram_forces_for_torques, ram_jacobian, ram_lengths
from exdyn_jax.reference import DigPlan, default_dig_plan, dig_path, sample_reference
from exdyn_jax.simulation import SimResult, SimSummary, rollout, simulate, simulate_batch
from exdyn_jax.scenario import Scenario, paper_scenario, run_scenario
from exdyn_jax.soil import (
    SOIL_MODELS,
    AlekseevaSoil,
    FEESoil,
    MixedSoil,
    SoilContact,
    ZeleninSoil,
    silty_clay_1996,
    soil_force,
    soil_model_name,
    tip_force,
)
from exdyn_jax.soil_classes import PRESET_NAMES, SOIL_CLASSES, SoilClass, make_soil, soil_preset

__all__ = [
    "AlekseevaSoil",
    "Controller",
    "FEESoil",
    "MixedSoil",
    "PRESET_NAMES",
    "SOIL_CLASSES",
    "SOIL_MODELS",
    "SoilClass",
    "ZeleninSoil",
    "make_soil",
    "soil_model_name",
    "soil_preset",
    "DigPlan",
    "Gains",
    "SoilContact",
    "default_dig_plan",
    "dig_path",
    "paper_gains",
    "ram_forces_for_torques",
    "replace",
    "rollout",
    "sample_reference",
    "second_order_gains",
    "silty_clay_1996",
    "simulate",
    "simulate_batch",
    "SimResult",
    "SimSummary",
    "Scenario",
    "paper_scenario",
    "run_scenario",
    "soil_force",
    "tip_force",
    "Machine",
    "MachineError",
    "ReachError",
    "bias_forces",
    "coriolis_torques",
    "energies",
    "forward_dynamics",
    "friction_torques",
    "gamma_matrix",
    "gravity_torques",
    "inverse_dynamics",
    "inverse_kinematics",
    "koivo1996",
    "koivo1996_centroidal",
    "load_machine",
    "mass_matrix",
    "ram_jacobian",
    "ram_lengths",
    "save_machine",
    "tip_jacobian",
    "tip_position",
    "validate_machine",
]
__version__ = "0.1.0"
