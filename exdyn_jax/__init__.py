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
from exdyn_jax.rams import gamma_matrix, ram_jacobian, ram_lengths

__all__ = [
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
