"""The batch engine: many closed-loop digs over sampled conditions.

One dig of the batch is :func:`exdyn_jax.simulation.simulate` (summary only) on
a base :class:`~exdyn_jax.scenario.Scenario` with one row of sampled parameters
(:class:`montecarlo.spec.Samples`) put in by :func:`exdyn_jax.variation.vary`:
each sampled name goes to the tree paths of :data:`PARAMETER_PATHS` (the soil
properties to the soil's fields of that name), so only the sampled leaves carry
the batch axis. The batch function runs the rows together
(:func:`~exdyn_jax.simulation.simulate_batch`) and is compiled for one shape only: ``block`` rows; a
call gives each local device its ``block`` rows and runs the same program on
all of them at once. :func:`montecarlo.runner.run_montecarlo` runs a whole Monte-Carlo in
calls of that shape and writes each finished chunk at once
(:mod:`montecarlo.storage`), so an interrupted run resumes where it stopped.

Determinism: every sample is drawn from ``(seed, index)`` only and simulated
independently of the others. The rounding of a sample's arithmetic still
depends on the shape XLA compiled it for (its vector loops and their remainders
differ from one batch size to the next), so the batch shape per device is fixed
by ``block``, whatever the chunk size, the device count or the process count;
within that shape every row goes through the same code, so a sample's results
do not depend on where in a call it lands (tested). Another ``block``, dtype or
CPU instruction set compiles other code and rounds differently.

Failure flags never stop the batch: ``unreachable`` (the sample's dig plan leaves
the reach, the joint limits or the ram strokes somewhere), ``stalled`` (physics:
the machine could not do the dig, a joint's tracking error staying above 0.05
rad for 0.2 s while its ram was at its force limit or a stroke end;
``stall_time`` says when the first stall began, ``stall_joint`` which joint, 0
boom, 1 arm, 2 bucket, -1 none), ``diverged`` (numerics: the state turned
non-finite; ``divergence_time`` says when), ``saturated`` (a ram sat at its
force limit for some time) and ``failed = unreachable or stalled or diverged``:
the dig was not done.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.hydraulics import drive_substeps
from exdyn_jax.machine import Machine
from exdyn_jax.names import RAMS
from exdyn_jax.reference import Reference, dig_path, reference_outside, sample_reference, scale_plan
from exdyn_jax.scenario import Scenario
from exdyn_jax.soil import SOIL_MODELS
from exdyn_jax.soil_classes import SOIL_CLASSES, SOIL_PROPERTIES, make_soil
from exdyn_jax.variation import leaf_paths, scale, simulate_varied, vary
from exdyn_jax.xla_options import BATCH_COMPILER_OPTIONS
from montecarlo.spec import DRIVE_PARAMETERS, NON_SOIL_PARAMETERS, SOIL_QUANTITIES

# columns of the per-sample results, after the sample index, class, model and the sampled values
OUTPUTS = (
    "mse", "rms", "max_edge_error_x", "max_edge_error_z",
    *(f"peak_force_{r}" for r in RAMS),
    *(f"peak_ratio_{r}" for r in RAMS),
    *(f"saturation_time_{r}" for r in RAMS),
    "fill", "dig_time", "energy", "divergence_time", "stall_time", "stall_joint",
    "diverged", "stalled", "saturated", "unreachable", "failed",
)
FLAGS = ("diverged", "stalled", "saturated", "unreachable", "failed")
#: the hydraulic drive's columns, after :data:`OUTPUTS`, in a run on the drive:
#: the highest chamber pressure of each ram (Pa), the time a port relief of it
#: was open and its spool at a stop (s), the lowest pressure of any chamber (Pa),
#: the pump's energy (J) and its time at the flow limit (s)
DRIVE_OUTPUTS = (
    *(f"peak_pressure_{r}" for r in RAMS),
    *(f"relief_time_{r}" for r in RAMS),
    *(f"spool_saturation_time_{r}" for r in RAMS),
    "min_pressure", "pump_energy", "pump_limit_time",
)
# sampled names that change the dig plan (and so need a reference per sample)
PLAN_PARAMETERS = ("cut_depth", "ground_height")
#: where each sampled non-soil parameter goes in the scenario: ``(form, tree
#: paths)``, the form ``"set"`` (the sample is the value) or ``"scale"`` (the
#: sample multiplies the base value). A derived quantity goes to every leaf it
#: sets: the cut depth is the plan's and the soil slice's thickness ``h``, the
#: ground height the plan's and the contact's, the mass scale scales the link
#: masses and their inertias alike. ``soil.NAME`` stands for every field
#: ``NAME`` of the soil (each member's, for a mixed soil); the soil properties
#: themselves go to ``soil.PROPERTY``.
PARAMETER_PATHS = {
    "cut_depth": ("set", ("plan.cut_depth", "soil.h")),
    "ground_height": ("set", ("plan.ground_height", "contact.ground_height")),
    "mass_offset": ("set", ("controller.mass_offset",)),
    "kp_scale": ("scale", ("controller.gains.kp",)),
    "kd_scale": ("scale", ("controller.gains.kd",)),
    "kf": ("set", ("controller.gains.kf",)),
    "mass_scale": ("scale", tuple(f"machine.links.{f}" for f in ("mass", "inertia_xx", "inertia_yy", "inertia_zz"))),
    "bulk_modulus_scale": ("scale", ("machine.hydraulics.bulk_modulus",)),
    "valve_flow_scale": ("scale", ("machine.hydraulics.valve_rated_flow",)),
    "dead_volume_scale": ("scale", ("machine.hydraulics.dead_volume_head", "machine.hydraulics.dead_volume_rod")),
    "pump_flow_scale": ("scale", ("machine.hydraulics.pump_flow",)),
}
#: rows per device of every compiled call: a multiple of the widest vector loop
#: (so no row falls in a remainder loop), large enough that the batched step's
#: fixed cost per control period is spread over many samples, and small enough
#: that the default run (1000 digs) on a two-core host fills one call
DEFAULT_BLOCK = 512


def base_for_spec(base: Scenario, spec, actuator: str | None = None) -> Scenario:
    """The base scenario as a spec runs it: the plan (and the simulated time) slowed by ``spec.time_scale``,
    and on the hydraulic drive: the machine's ``hydraulics`` with the shared pump
    (``flow_sharing``, as ``exdyn dig --actuator hydraulic``), steps of at most
    ``1 ms / hydraulics.SUBSTEPS``.

    Args:
        actuator: which of the spec's actuators (``"force"`` or ``"hydraulic"``);
            ``None``: the spec's only one (a mixture must name it).
    """
    if actuator is None:
        if len(spec.actuators()) != 1:
            raise ValueError(f"the spec mixes actuators {spec.actuators()}: name the one to run")
        actuator = spec.actuators()[0]
    if actuator not in spec.actuators():
        raise ValueError(f"actuator {actuator!r}: not one of the spec's ({', '.join(spec.actuators())})")
    s = base
    if spec.time_scale != 1.0:  # the simulated time with the plan
        duration = None if s.duration is None else float(s.duration) * spec.time_scale
        s = dataclasses.replace(s, plan=scale_plan(s.plan, spec.time_scale), duration=duration)
    if actuator == "hydraulic":
        m = s.machine
        if m.hydraulics is None:
            raise ValueError("actuator = 'hydraulic': the machine has no hydraulic drive ([hydraulics] table)")
        m = dataclasses.replace(m, hydraulics=dataclasses.replace(m.hydraulics, flow_sharing=True))
        substeps = max(int(s.substeps), drive_substeps(1.0 / float(s.rate)))
        s = dataclasses.replace(s, machine=m, actuator="hydraulic", substeps=substeps)
    return s


def cast_tree(tree, dtype):
    """Every floating leaf of ``tree`` as ``dtype`` (integer and bool leaves kept)."""

    def cast(x):
        a = np.asarray(x) if not isinstance(x, jax.Array) else x
        return a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a

    return jax.tree_util.tree_map(cast, tree)


def reference_flags(machine: Machine, ref: Reference):
    """``True`` where a reference leaves the reach, the joint limits or the
    strokes at any sample (traceable; the CLI raises for the base plan instead)."""
    return jnp.any(reference_outside(machine, ref.cartesian, ref.q))


class DigBatch:
    """A compiled batch function for one base, sampled-name set, model set, dtype and block.

    ``DigBatch(base, names, models, dtype)(values, models)`` takes ``values``
    ``{name: (B,)}`` (the sampled names, any ``B``) and each row's model form
    and returns ``{output: (B,)}``, computed in calls of one compiled shape
    (:attr:`rows` rows; the forms become one-hot weights over ``SOIL_MODELS``,
    only used when more than one model form is sampled).

    Args:
        base: the :class:`~exdyn_jax.scenario.Scenario` every sample varies: its
            machine, plan (``cut_width`` and ``fill_volume`` are the soil's ``b``
            and ``V_b``), contact (smooth mode), controller, ``controller_soil``
            (the soil model the controller plans its desired load with: a fixed
            soil, as the controller does not know the sampled one; ``None``
            gives it each sample's true soil), rate, substeps and duration
            (default: the plan's). Its ``soil`` is not used: each sample's soil
            is built from its sampled properties.
        names: the sampled names (``montecarlo.spec``'s soil quantities and any of
            its ``NON_SOIL_PARAMETERS``; where each goes: :data:`PARAMETER_PATHS`).
        models: model forms present (subset of ``SOIL_MODELS``); one form is
            simulated as that model, several as a ``MixedSoil`` whose one-hot
            weights pick each sample's form.
        dtype: ``float64`` or ``float32``.
        devices: the local devices to split the batch over (default: all).
        block: rows per device of the one compiled shape; a call takes
            ``block * len(devices)`` rows (:attr:`rows`), and :meth:`__call__`
            splits and pads any number of rows into such calls.
        soil_defaults: keyword arguments of :func:`exdyn_jax.soil_classes.make_soil`
            other than the geometry (``k_p``, ``mu``, ``rake`` ...), the same
            for every sample.
    """

    def __init__(self, base: Scenario, names, models, dtype=np.float64, devices=None, block: int = DEFAULT_BLOCK,
                 soil_defaults: Mapping[str, Any] | None = None):
        unknown = [n for n in names if n not in SOIL_QUANTITIES and n not in NON_SOIL_PARAMETERS]
        if unknown:
            raise ValueError(f"unknown sampled parameter(s): {', '.join(unknown)}")
        bad = [m for m in models if m not in SOIL_MODELS]
        if bad or not models:
            raise ValueError(f"model forms must be among {SOIL_MODELS}, got {list(models)}")
        self.dtype = np.dtype(dtype)
        self.names = tuple(names)
        self.models = tuple(m for m in SOIL_MODELS if m in models)
        soil = self._template_soil(base, dict(soil_defaults or {}))
        self.base = cast_tree(dataclasses.replace(base, soil=soil, duration=base.dig_duration()), self.dtype)
        self.devices = list(jax.local_devices() if devices is None else devices)
        if int(block) < 1:
            raise ValueError(f"block must be at least 1, got {block}")
        self.block = int(block)
        self.rows = self.block * len(self.devices)
        self._compiled = None
        self.hydraulic = self.base.actuator == "hydraulic"
        #: the result columns of this batch: :data:`OUTPUTS`, on the drive also :data:`DRIVE_OUTPUTS`
        self.outputs = (*OUTPUTS, *DRIVE_OUTPUTS) if self.hydraulic else OUTPUTS
        self.per_plan = any(n in self.names for n in PLAN_PARAMETERS)
        b = self.base
        self.shared_reference = None
        if not self.per_plan:
            self.shared_reference = self._reference(b.plan)
        # one program of ``block`` rows, compiled for each device alike: a program
        # partitioned over several devices (shard_map) rounds in other last bits
        # than the one-device program, so the device count would change the
        # results. Throughput first: XLA's fusion emitters even where the CLI
        # compiles for speed of compilation.
        self._fn = jax.jit(self._batch, compiler_options=BATCH_COMPILER_OPTIONS)

    # -- one chunk (or one device's share of it) --------------------------------------

    def _template_soil(self, base: Scenario, defaults):
        """The soil every sample varies: the model form (``"mixed"`` for several)
        with the base geometry and ``defaults``; its properties are placeholders
        (a class's central values) that every sample replaces."""
        plan = base.plan
        model = self.models[0] if len(self.models) == 1 else "mixed"
        if model == "mixed":
            defaults["weights"] = np.eye(len(SOIL_MODELS))[0]
        props = next(iter(SOIL_CLASSES.values())).central()
        return make_soil(model, props, b=plan.cut_width, h=plan.cut_depth, V_b=plan.fill_volume, **defaults)

    def _reference(self, plan) -> Reference:
        b = self.base
        ref = sample_reference(b.machine, dig_path(plan), b.rate, b.duration, check=False)
        return cast_tree(ref, self.dtype)

    def changes(self, v: Mapping[str, Any], weights) -> dict[str, Any]:
        """The :func:`~exdyn_jax.variation.vary` changes of a chunk: ``{tree path:
        values}`` for the sampled values ``v`` and the one-hot model ``weights``.
        Only the sampled leaves are named: every other leaf stays one unbatched
        number (a batched constant would cost per-sample work in every step)."""
        soil = self.base.soil
        out: dict[str, Any] = {}
        for name in SOIL_PROPERTIES:
            for path in leaf_paths(soil, name, "soil"):
                out[path] = v[name]
        if len(self.models) > 1:
            out["soil.weights"] = weights
        for name in self.names:
            if name not in PARAMETER_PATHS:
                continue
            form, paths = PARAMETER_PATHS[name]
            value = scale(v[name]) if form == "scale" else v[name]
            for path in paths:
                head, _, field = path.partition(".")
                for p in (leaf_paths(soil, field, "soil") if head == "soil" else [path]):
                    out[p] = value
        return out

    def _batch(self, v: Mapping[str, Any], weights):
        n = weights.shape[0]
        batched, axes = vary(self.base, self.changes(v, weights))
        s = simulate_varied(batched, axes, reference=self.shared_reference)
        unreachable = s.reference_outside if self.per_plan else jnp.zeros((n,), bool)
        out = {
            "mse": s.mse, "rms": s.rms,
            "max_edge_error_x": s.max_tip_error[:, 0], "max_edge_error_z": s.max_tip_error[:, 1],
            "fill": s.fill, "dig_time": s.dig_time, "energy": s.energy,
            "divergence_time": s.divergence_time,
            "stall_time": s.stall_time, "stall_joint": s.stall_joint,
        }
        for i, r in enumerate(RAMS):
            out[f"peak_force_{r}"] = s.peak_ram_force[:, i]
            out[f"peak_ratio_{r}"] = s.peak_force_ratio[:, i]
            out[f"saturation_time_{r}"] = s.saturation_time[:, i]
        out["diverged"] = s.diverged
        out["stalled"] = s.stalled
        out["saturated"] = jnp.any(s.saturation_time > 0, axis=-1)
        out["unreachable"] = unreachable
        out["failed"] = s.diverged | s.stalled | unreachable
        if self.hydraulic:
            d = s.drive
            for i, r in enumerate(RAMS):
                out[f"peak_pressure_{r}"] = jnp.maximum(d.peak_p_head[:, i], d.peak_p_rod[:, i])
                out[f"relief_time_{r}"] = d.relief_time[:, i]
                out[f"spool_saturation_time_{r}"] = d.spool_saturation_time[:, i]
            out["min_pressure"] = jnp.min(d.min_pressure, axis=-1)
            out["pump_energy"] = d.pump_energy
            out["pump_limit_time"] = d.pump_limit_time
        return out

    # -- calling ---------------------------------------------------------------------

    def inputs(self, values: Mapping[str, np.ndarray], models: np.ndarray):
        """The device arrays of one chunk: ``({name: (B,)}, weights (B, 3))``."""
        v = {k: np.asarray(values[k], dtype=self.dtype) for k in self.names}
        onehot = np.stack([(np.asarray(models) == m) for m in SOIL_MODELS], axis=-1).astype(self.dtype)
        return v, onehot

    def lower(self, device=None):
        """The lowered batch function of :attr:`block` rows on ``device`` (default:
        the first device)."""
        from jax.sharding import SingleDeviceSharding

        sharding = SingleDeviceSharding(self.devices[0] if device is None else device)
        v = {k: jax.ShapeDtypeStruct((self.block,), self.dtype, sharding=sharding) for k in self.names}
        w = jax.ShapeDtypeStruct((self.block, len(SOIL_MODELS)), self.dtype, sharding=sharding)
        return self._fn.lower(v, w)

    def compile(self):
        """The compiled program of :attr:`block` rows for each device (compiled
        once, then kept); returns the first device's."""
        if self._compiled is None:
            from concurrent.futures import ThreadPoolExecutor

            lowered = [self.lower(device=d) for d in self.devices]
            with ThreadPoolExecutor(len(lowered)) as pool:  # XLA compiles without the GIL: side by side
                self._compiled = list(pool.map(lambda low: low.compile(), lowered))
        return self._compiled[0]

    def run_call(self, values: Mapping[str, np.ndarray], models: np.ndarray) -> dict[str, np.ndarray]:
        """One call of exactly :attr:`rows` rows: ``{output: (rows,)}``; device
        ``k`` runs rows ``k * block`` to ``(k + 1) * block``, all devices at once."""
        if len(models) != self.rows:
            raise ValueError(f"a call takes {self.rows} rows ({self.block} per device), got {len(models)}")
        self.compile()
        v, w = self.inputs(values, models)
        pending = []
        for k, (device, program) in enumerate(zip(self.devices, self._compiled)):
            rows = slice(k * self.block, (k + 1) * self.block)
            args = jax.device_put(({n: a[rows] for n, a in v.items()}, w[rows]), device)
            pending.append(program(*args))  # dispatched asynchronously: the devices run together
        parts = jax.device_get(pending)
        return {key: np.concatenate([np.asarray(p[key]) for p in parts]) for key in self.outputs}

    def __call__(self, values: Mapping[str, np.ndarray], models: np.ndarray) -> dict[str, np.ndarray]:
        """Any number of rows, in calls of :attr:`rows` (the last one padded)."""
        models = np.asarray(models)
        n = len(models)
        parts = []
        for start in range(0, n, self.rows):
            stop = min(n, start + self.rows)
            pv, pm = padded({k: np.asarray(values[k])[start:stop] for k in self.names}, models[start:stop], self.rows)
            res = self.run_call(pv, pm)
            parts.append({k: a[: stop - start] for k, a in res.items()})
        return {k: np.concatenate([p[k] for p in parts]) for k in self.outputs}


def batch_names(names, actuator: str) -> tuple[str, ...]:
    """The sampled names a batch of ``actuator`` takes: all of ``names``, less
    the drive's parameters for the force model (they are NaN in its rows)."""
    return tuple(n for n in names if actuator == "hydraulic" or n not in DRIVE_PARAMETERS)


def padded(values: Mapping[str, np.ndarray], models: np.ndarray, size: int):
    """Rows repeated from the last one up to ``size`` (so every chunk has the
    compiled shape); the caller drops the padding."""
    n = len(models)
    if n == size:
        return dict(values), models
    idx = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
    return {k: np.asarray(v)[idx] for k, v in values.items()}, np.asarray(models)[idx]


__all__ = ["DEFAULT_BLOCK", "DRIVE_OUTPUTS", "base_for_spec", "batch_names", "FLAGS", "OUTPUTS", "PLAN_PARAMETERS", "PARAMETER_PATHS", "RAMS", "DigBatch", "cast_tree", "padded", "reference_flags"]
