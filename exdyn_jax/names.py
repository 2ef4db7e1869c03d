"""Names and reference figures shared by the library and the command line.

Kept free of JAX imports so that ``exdyn --help`` starts instantly.
"""

__all__ = [
    "GAIN_CHOICES",
    "PAPER_MSE",
    "JOINT_NAMES",
    "GROUP_NAMES",
    "RAMS",
]


#: Named controller-gain designs accepted by ``exdyn dig --gains`` and
#: :func:`exdyn_jax.scenario.named_gains`.
GAIN_CHOICES = ("paper-acceleration", "paper-torque", "second-order", "second-order-torque")

#: The paper's figure of merit: "the mean squared tracking error of the three
#: joints is 8.095e-4 rad" (the unit is ambiguous: we report rad^2 and its root).
PAPER_MSE = 8.095e-4

#: The digging model's joints, in order (theta2, theta3, theta4).
JOINT_NAMES = ("boom", "arm", "bucket")

#: Groups of the tuner's step experiments: a step of each joint, and steps of the edge.
GROUP_NAMES = (*JOINT_NAMES, "edge")

#: The hydraulic rams, in the order of the joints they drive (boom, arm and
#: bucket cylinders): the names of every per-ram output and figure.
RAMS = ("boom", "arm", "bucket")
