"""The batch engine: many closed-loop digs over sampled conditions.

One dig of the batch is :func:`exdyn_jax.simulation.simulate` (summary only) on
a scenario built from a base scenario (:class:`DigBase`) and one row of sampled
parameters (:class:`montecarlo.spec.Samples`). The batch function maps that over
the rows with ``vmap`` and is compiled for one shape only: ``block`` rows; a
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
the reach, the joint limits or the ram strokes somewhere), ``diverged`` (the
simulator's divergence test: non-finite state or a joint beyond its limits by
0.1 rad; ``divergence_time`` says when), ``saturated`` (a ram sat at its force
limit for some time) and ``failed = unreachable or diverged``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.pytree import replace
from exdyn_jax.controller import Controller
from exdyn_jax.machine import Machine
from exdyn_jax.reference import (
    DigPlan,
    PathReference,
    PiecewisePath,
    Reference,
    dig_path,
    path_reference,
    reference_outside,
    sample_reference,
)
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.simulation import simulate_batch
from exdyn_jax.soil import SOIL_MODELS, MixedSoil, SoilContact
from exdyn_jax.soil_classes import SOIL_PROPERTIES, make_soil
from exdyn_jax.xla_options import BATCH_COMPILER_OPTIONS
from montecarlo.spec import NON_SOIL_PARAMETERS, SOIL_QUANTITIES

RAMS = ("boom", "arm", "bucket")
# columns of the per-sample results, after the sample index, class, model and the sampled values
OUTPUTS = (
    "mse", "rms", "max_edge_error_x", "max_edge_error_z",
    *(f"peak_force_{r}" for r in RAMS),
    *(f"peak_ratio_{r}" for r in RAMS),
    *(f"saturation_time_{r}" for r in RAMS),
    "fill", "dig_time", "energy", "divergence_time",
    "diverged", "saturated", "unreachable", "failed",
)
FLAGS = ("diverged", "saturated", "unreachable", "failed")
# sampled names that change the dig plan (and so need a reference per sample)
PLAN_PARAMETERS = ("cut_depth", "ground_height")
#: rows per device of every compiled call: a multiple of the widest vector loop
#: (so no row falls in a remainder loop), large enough that the batched step's
#: fixed cost per control period is spread over many samples, and small enough
#: that the default run (1000 digs) on a two-core host fills one call
DEFAULT_BLOCK = 512


@dataclasses.dataclass(frozen=True)
class DigBase:
    """The base scenario every sample varies.

    Attributes:
        machine: the true plant (its masses scaled per sample by ``mass_scale``).
        plan: the dig plan; ``cut_depth`` and ``ground_height`` are replaced per
            sample when sampled. Its ``cut_width`` and ``fill_volume`` are the
            soil's ``b`` and ``V_b``.
        contact: contact settings (smooth mode); ``ground_height`` follows the plan.
        controller: gains and mass offset (``kp_scale``, ``kd_scale``, ``kf``,
            ``mass_offset`` replace them per sample when sampled).
        controller_soil: the soil model the controller plans its desired load
            with (a fixed soil: the controller does not know the sampled soil),
            or ``None`` to give it the true soil of each sample.
        rate: controller rate, Hz (the control period is the step of RK4 times
            ``substeps``).
        duration: simulated time, s.
        substeps: RK4 steps per control period.
        soil_defaults: keyword arguments of :func:`exdyn_jax.soil_classes.make_soil`
            other than the geometry (``k_p``, ``mu``, ``rake`` ...).
    """

    machine: Machine
    plan: DigPlan
    contact: SoilContact
    controller: Controller
    controller_soil: Any = None
    rate: float = 1000.0
    duration: float = 5.0
    substeps: int = 1
    soil_defaults: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Controller steps of one dig."""
        return int(round(self.duration * self.rate)) + 1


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
        base: :class:`DigBase`.
        names: the sampled names (``montecarlo.spec``'s soil quantities and any of
            its ``NON_SOIL_PARAMETERS``).
        models: model forms present (subset of ``SOIL_MODELS``); one form is
            simulated as that model, several as a ``MixedSoil`` whose one-hot
            weights pick each sample's form.
        dtype: ``float64`` or ``float32``.
        devices: the local devices to split the batch over (default: all).
        block: rows per device of the one compiled shape; a call takes
            ``block * len(devices)`` rows (:attr:`rows`), and :meth:`__call__`
            splits and pads any number of rows into such calls.
    """

    def __init__(self, base: DigBase, names, models, dtype=np.float64, devices=None, block: int = DEFAULT_BLOCK):
        unknown = [n for n in names if n not in SOIL_QUANTITIES and n not in NON_SOIL_PARAMETERS]
        if unknown:
            raise ValueError(f"unknown sampled parameter(s): {', '.join(unknown)}")
        bad = [m for m in models if m not in SOIL_MODELS]
        if bad or not models:
            raise ValueError(f"model forms must be among {SOIL_MODELS}, got {list(models)}")
        self.dtype = np.dtype(dtype)
        self.base = dataclasses.replace(
            base,
            **{f: cast_tree(getattr(base, f), self.dtype) for f in ("machine", "plan", "contact", "controller", "controller_soil")},
        )
        self.names = tuple(names)
        self.models = tuple(m for m in SOIL_MODELS if m in models)
        self.devices = list(jax.local_devices() if devices is None else devices)
        if int(block) < 1:
            raise ValueError(f"block must be at least 1, got {block}")
        self.block = int(block)
        self.rows = self.block * len(self.devices)
        self._compiled = None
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

    def _reference(self, plan: DigPlan) -> Reference:
        b = self.base
        ref = sample_reference(b.machine, dig_path(plan), b.rate, b.duration, check=False)
        return cast_tree(ref, self.dtype)

    def _soil(self, v: Mapping[str, Any], weights):
        """The batch's soils and their ``in_axes``: only the sampled leaves carry the
        batch axis (a batched constant would cost per-sample work in every step)."""
        b = self.base
        h = v["cut_depth"] if "cut_depth" in v else b.plan.cut_depth
        model = self.models[0] if len(self.models) == 1 else "mixed"
        kw = dict(b.soil_defaults)
        if model == "mixed":
            kw["weights"] = weights
        soil = make_soil(model, {k: v[k] for k in SOIL_PROPERTIES},
                         b=b.plan.cut_width, h=h, V_b=b.plan.fill_volume, **kw)
        varying = set(SOIL_PROPERTIES) | {"weights"} | ({"h"} if "cut_depth" in v else set())

        def split(node):
            if isinstance(node, MixedSoil):
                parts = {f.name: split(getattr(node, f.name)) for f in dataclasses.fields(node) if f.name != "weights"}
                vals = {k: p[0] for k, p in parts.items()}
                axes = {k: p[1] for k, p in parts.items()}
                return (dataclasses.replace(node, weights=node.weights, **vals),
                        dataclasses.replace(node, weights=0, **axes))
            vals, axes = {}, {}
            for f in dataclasses.fields(node):
                if f.metadata.get("static", False):
                    continue
                leaf = jnp.asarray(getattr(node, f.name), self.dtype)
                if f.name in varying:
                    vals[f.name], axes[f.name] = leaf, 0
                else:  # constant over the batch: one scalar
                    vals[f.name], axes[f.name] = leaf.reshape(-1)[0], None
            return dataclasses.replace(node, **vals), dataclasses.replace(node, **axes)

        return split(soil)

    def _batch(self, v: Mapping[str, Any], weights):
        b = self.base
        dt = self.dtype
        none = lambda tree: jax.tree_util.tree_map(lambda _: None, tree)
        n = weights.shape[0]
        plan = b.plan
        if self.per_plan:
            # each sample's plan as its path's coefficients, evaluated inside the time
            # loop: a few numbers per sample instead of an (N, 17) table read every step;
            # the breaks follow the durations, which every sample shares
            depth = v.get("cut_depth", jnp.broadcast_to(jnp.asarray(plan.cut_depth, dt), (n,)))
            ground = v.get("ground_height", jnp.broadcast_to(jnp.asarray(plan.ground_height, dt), (n,)))
            coeffs = jax.vmap(lambda d, g: dig_path(replace(plan, cut_depth=d, ground_height=g)).coeffs)(depth, ground)
            shared = path_reference(dig_path(plan), b.rate, b.duration)
            ref = PathReference(t=jnp.asarray(shared.t, dt), path=PiecewisePath(breaks=shared.path.breaks, coeffs=coeffs))
            ref_axes = PathReference(t=None, path=PiecewisePath(breaks=None, coeffs=0))
            unreachable = None
        else:
            ref, ref_axes = self.shared_reference, None
            unreachable = jnp.zeros((n,), bool)
        soil, soil_axes = self._soil(v, weights)
        contact, contact_axes = b.contact, None
        if "ground_height" in v:
            contact = replace(b.contact, ground_height=v["ground_height"])
            contact_axes = replace(none(b.contact), ground_height=0)
        machine, machine_axes = b.machine, None
        if "mass_scale" in v:
            s = v["mass_scale"][:, None]
            lk = machine.links
            links = replace(lk, mass=lk.mass * s, inertia_zz=lk.inertia_zz * s, inertia_xx=lk.inertia_xx * s,
                            inertia_yy=lk.inertia_yy * s)
            machine = replace(machine, links=links)
            m_axes = none(b.machine)
            machine_axes = replace(m_axes, links=replace(m_axes.links, mass=0, inertia_zz=0, inertia_xx=0, inertia_yy=0))
        ctrl = b.controller
        g = ctrl.gains
        c_axes = none(ctrl)
        g_axes = c_axes.gains
        gains = g
        if "kp_scale" in v:
            gains, g_axes = replace(gains, kp=g.kp * v["kp_scale"][:, None]), replace(g_axes, kp=0)
        if "kd_scale" in v:
            gains, g_axes = replace(gains, kd=g.kd * v["kd_scale"][:, None]), replace(g_axes, kd=0)
        if "kf" in v:
            gains, g_axes = replace(gains, kf=jnp.broadcast_to(v["kf"][:, None], (n, 3)).astype(dt)), replace(g_axes, kf=0)
        ctrl, c_axes = replace(ctrl, gains=gains), replace(c_axes, gains=g_axes)
        if "mass_offset" in v:
            ctrl, c_axes = replace(ctrl, mass_offset=v["mass_offset"]), replace(c_axes, mass_offset=0)
        s = simulate_batch(
            machine, soil, contact, ctrl, ref,
            in_axes=(machine_axes, soil_axes, contact_axes, c_axes, ref_axes),
            nominal_soil=b.controller_soil, options=SimOptions.batch(substeps=b.substeps),
        )
        out = {
            "mse": s.mse, "rms": s.rms,
            "max_edge_error_x": s.max_tip_error[:, 0], "max_edge_error_z": s.max_tip_error[:, 1],
            "fill": s.fill, "dig_time": s.dig_time, "energy": s.energy,
            "divergence_time": s.divergence_time,
        }
        for i, r in enumerate(RAMS):
            out[f"peak_force_{r}"] = s.peak_ram_force[:, i]
            out[f"peak_ratio_{r}"] = s.peak_force_ratio[:, i]
            out[f"saturation_time_{r}"] = s.saturation_time[:, i]
        out["diverged"] = s.diverged
        out["saturated"] = jnp.any(s.saturation_time > 0, axis=-1)
        if unreachable is None:
            unreachable = s.reference_outside
        out["unreachable"] = unreachable
        out["failed"] = s.diverged | unreachable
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
        return {key: np.concatenate([np.asarray(p[key]) for p in parts]) for key in OUTPUTS}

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
        return {k: np.concatenate([p[k] for p in parts]) for k in OUTPUTS}


def padded(values: Mapping[str, np.ndarray], models: np.ndarray, size: int):
    """Rows repeated from the last one up to ``size`` (so every chunk has the
    compiled shape); the caller drops the padding."""
    n = len(models)
    if n == size:
        return dict(values), models
    idx = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
    return {k: np.asarray(v)[idx] for k, v in values.items()}, np.asarray(models)[idx]


__all__ = ["DEFAULT_BLOCK", "FLAGS", "OUTPUTS", "PLAN_PARAMETERS", "RAMS", "DigBase", "DigBatch", "cast_tree", "padded", "reference_flags"]
