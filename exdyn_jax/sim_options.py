"""How the simulator lays out its computation: :class:`SimOptions`.

The options change the compiled program, not the model: every choice gives the
same results to rounding. They are static (hashable, part of the jit cache key)
and select the XLA:CPU workarounds of :mod:`exdyn_jax._xla`, each of which
pays in one setting and costs in another. Three presets cover the uses:

* :meth:`SimOptions.single` (the default of :func:`~exdyn_jax.simulation.simulate`):
  one trajectory, differentiated in reverse mode.
* :meth:`SimOptions.vmapped`: many trajectories through ``jax.vmap`` of
  ``simulate`` or ``rollout`` (the tuner's step experiments, the
  identification's windows).
* :meth:`SimOptions.batch` (the default of :func:`~exdyn_jax.simulation.simulate_batch`):
  thousands of digs at once.
"""

from __future__ import annotations

import dataclasses

__all__ = ["SimOptions"]

_STAGES = ("scan", "unrolled")
_CONSTANTS = ("packed", "plain")
_SOLVES = ("adjugate", "cholesky")
_BARRIERS = ("off", "kinematics", "full")


@dataclasses.dataclass(frozen=True)
class SimOptions:
    """Static layout of a simulation.

    Attributes:
        substeps: RK4 steps per control period (or per sample of a rollout).
        spool_crossings: on the hydraulic drive, end a step wherever a spool
            passes through zero within the period (at most three more steps a
            period, :func:`exdyn_jax.hydraulic_drive.spool_zero_crossings`):
            the valve flows' kink there otherwise costs RK4 its order
            (``docs/hydraulics.md``, "Integration"). No effect without a drive.
        stages: ``"scan"``: the four RK4 stages are a ``lax.scan`` over their
            coefficients, so the plant's right-hand side is compiled once
            (about four times less compile time, the same run time for one
            trajectory); ``"unrolled"``: written out, the first stage reusing
            the controller's kinematics and soil force (faster for batches,
            whose loop body is compiled once anyway).
        constants: ``"packed"``: the loop's constants travel as a few short
            vectors (:mod:`exdyn_jax._xla.packing`; a faster reverse mode for
            one trajectory); ``"plain"``: as they are (under ``vmap``).
        solve: the inertia-matrix solve, ``"adjugate"`` (one trajectory) or
            ``"cholesky"`` (batches; see :mod:`exdyn_jax.dynamics`).
        chunk: steps per inner scan of the closed loop
            (:mod:`exdyn_jax._xla.chunked_scan`); ``None`` picks the most that
            fit XLA:CPU's sequential executor, 1 is a plain scan.
        fusion_barriers: ``"off"``; ``"kinematics"``: the chain geometry, the
            soil terms and the divergence test pass a run-time identity
            (:mod:`exdyn_jax._xla.barriers`) so that XLA:CPU evaluates them once
            per step instead of in every kernel that reads them (large
            batches); ``"full"``: also the ram levers, the edge Jacobian and the
            inertia solve (vmapped rollouts differentiated in forward mode).
        flat_carry: carry the loop state as a few stacked arrays
            (:mod:`exdyn_jax._xla.flat_carry`; one trajectory) rather than as
            pytrees of scalars (batches).
        checkpoint: rematerialise each control period in reverse mode (less
            memory for gradients of long runs).
        unroll: ``lax.scan`` unroll factor of the time loop.
    """

    substeps: int = 1
    spool_crossings: bool = True
    stages: str = "scan"
    constants: str = "packed"
    solve: str = "adjugate"
    chunk: int | None = None
    fusion_barriers: str = "off"
    flat_carry: bool = True
    checkpoint: bool = False
    unroll: int = 1

    def __post_init__(self):
        for name, allowed in (("stages", _STAGES), ("constants", _CONSTANTS), ("solve", _SOLVES),
                              ("fusion_barriers", _BARRIERS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"SimOptions.{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        for name in ("substeps", "unroll"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"SimOptions.{name} must be a positive integer; got {value!r}")
        if not isinstance(self.spool_crossings, bool):
            raise ValueError(f"SimOptions.spool_crossings must be True or False; got {self.spool_crossings!r}")
        if self.chunk is not None and (isinstance(self.chunk, bool) or not isinstance(self.chunk, int) or self.chunk < 1):
            raise ValueError(f"SimOptions.chunk must be None or a positive integer; got {self.chunk!r}")
        if self.constants == "packed" and self.fusion_barriers != "off":
            raise ValueError("SimOptions: packed constants are the single-trajectory layout; fusion barriers need "
                             "constants='plain'")

    def replace(self, **changes) -> "SimOptions":
        """A copy with ``changes``."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def single(cls, **changes) -> "SimOptions":
        """One trajectory, forward or reverse mode (the default)."""
        return cls(**changes)

    @classmethod
    def vmapped(cls, **changes) -> "SimOptions":
        """Inside ``jax.vmap``: plain constants, the Cholesky solve, a plain scan."""
        return cls(**{**dict(constants="plain", solve="cholesky", chunk=1), **changes})

    @classmethod
    def batch(cls, **changes) -> "SimOptions":
        """Large batches of closed-loop digs (:func:`~exdyn_jax.simulation.simulate_batch`)."""
        return cls(**{**dict(stages="unrolled", constants="plain", solve="cholesky", chunk=1,
                             fusion_barriers="kinematics", flat_carry=False), **changes})
