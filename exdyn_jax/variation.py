"""Batches of scenarios by tree path: :func:`vary`.

``vary(scenario, {"soil.phi": phis, "controller.gains.kp": vary.scale(f)})``
gives the scenario with those leaves batched (a leading axis of ``B``
samples) and an ``axes`` tree of the same structure: ``0`` at the varied
leaves, ``None`` everywhere else. :func:`batch_arguments` turns the pair into
the five arguments of :func:`exdyn_jax.simulation.simulate_batch` and their
``in_axes``, and :func:`simulate_varied` runs them.

Paths are dotted field names from the :class:`~exdyn_jax.scenario.Scenario`
down to one leaf: ``"soil.phi"``, ``"machine.links.mass"``,
``"contact.ground_height"``, ``"controller.mass_offset"``,
``"plan.cut_depth"``, ``"soil.fee.phi"`` (a member of a mixed soil). Values
for a leaf of shape ``S``:

* ``(B, *S)``: each sample's value;
* ``(B,)`` for a non-scalar leaf: each sample's value for every entry;
* :func:`scale` of either form: each sample's factor on the scenario's value
  (``vary.scale`` is the same function).

Values are cast to the dtype of a floating leaf. Only the named leaves carry the
batch axis: every other leaf stays as it is, shared by the batch, because a
batched constant costs per-sample work in every step of the batch simulator.
A varied dig plan gives each sample its own path, evaluated inside the time
loop (a :class:`~exdyn_jax.reference.PathReference`); the samples share the
plan's durations, so one time grid serves them all.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from exdyn_jax.reference import PathReference, PiecewisePath, dig_path, path_reference
from exdyn_jax.scenario import Scenario, plan_reference
from exdyn_jax.sim_options import SimOptions
from exdyn_jax.simulation import default_options, simulate_batch

__all__ = ["Scale", "VaryError", "batch_arguments", "batch_size", "leaf_paths", "scale", "simulate_varied", "vary"]


class VaryError(ValueError):
    """A path or its values cannot be varied; the message names the path."""


@dataclasses.dataclass(frozen=True)
class Scale:
    """Per-sample factors on a leaf (see :func:`scale`)."""

    values: Any


def scale(values) -> Scale:
    """Mark ``values`` as factors: the varied leaf is the scenario's value times
    each sample's factor (``(B,)`` or ``(B, *S)``), e.g. gains or masses scaled."""
    return Scale(values)


def _is_none(x) -> bool:
    return x is None


def _data_fields(node) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(node) if not f.metadata.get("static", False)}


def _resolve(scenario, path: str):
    """The leaf at ``path``; raises :class:`VaryError` naming what is wrong."""
    if not isinstance(path, str) or not path:
        raise VaryError(f"vary: a path is a dotted string of field names, got {path!r}")
    node, seen = scenario, type(scenario).__name__
    for part in path.split("."):
        if node is None:
            raise VaryError(f"vary: {path!r}: {seen} is None (nothing to vary under it)")
        if not dataclasses.is_dataclass(node):
            raise VaryError(f"vary: {path!r}: {seen} is a leaf; it has no field {part!r}")
        fields = {f.name: f for f in dataclasses.fields(node)}
        if part not in fields:
            data = sorted(_data_fields(node))
            close = difflib.get_close_matches(part, data, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise VaryError(f"vary: {path!r}: {seen} ({type(node).__name__}) has no field {part!r}{hint} "
                            f"(its leaves and subtrees: {', '.join(data)})")
        if fields[part].metadata.get("static", False):
            raise VaryError(f"vary: {path!r}: {seen}.{part} is a static field (it fixes the shape of the computation "
                            f"and cannot carry a batch axis)")
        node, seen = getattr(node, part), f"{seen}.{part}"
    if node is None:
        raise VaryError(f"vary: {path!r}: {seen} is None (nothing to vary)")
    if dataclasses.is_dataclass(node):
        raise VaryError(f"vary: {path!r} names a subtree ({type(node).__name__}); name one of its leaves: "
                        f"{', '.join(sorted(_data_fields(node)))}")
    return node


def _check_rules(scenario: Scenario, path: str) -> None:
    """What the batch simulator shares between samples cannot be varied."""
    head, _, rest = path.partition(".")
    if head == "controller_soil":
        raise VaryError(f"vary: {path!r}: the controller's soil model is shared by every sample of a batch "
                        f"(simulate_batch's nominal_soil)")
    if head == "path":
        raise VaryError(f"vary: {path!r}: an explicit path is shared by every sample; vary the plan instead "
                        f"(a scenario without a path)")
    if head == "plan":
        if getattr(scenario, "path", None) is not None:
            raise VaryError(f"vary: {path!r}: the scenario follows its explicit path, so its plan is unused")
        if rest == "durations":
            raise VaryError(f"vary: {path!r}: the samples of a batch share the plan's durations (one time grid)")


def _with(node, parts, value):
    if not parts:
        return value
    return dataclasses.replace(node, **{parts[0]: _with(getattr(node, parts[0]), parts[1:], value)})


def _batched_leaf(path: str, leaf, values):
    """``(B, *S)`` values for a leaf of shape ``S``."""
    factor = isinstance(values, Scale)
    v = jnp.asarray(values.values if factor else values)
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and jnp.issubdtype(dtype, jnp.floating):
        v = jnp.asarray(v, dtype)
    shape = tuple(np.shape(leaf))
    what = "factors" if factor else "values"
    if v.ndim == 0:
        raise VaryError(f"vary: {path!r}: {what} need a leading batch axis, got a scalar")
    n = v.shape[0]
    if v.shape[1:] != shape:
        if v.ndim != 1 or not shape:
            want = f"({n},)" + (f" or {(n, *shape)}" if shape else "")
            raise VaryError(f"vary: {path!r}: {what} of shape {tuple(v.shape)} do not fit the leaf of shape {shape}: "
                            f"give {want}")
        v = v.reshape((n,) + (1,) * len(shape))  # one value per sample, for every entry
        if not factor:
            v = jnp.broadcast_to(v, (n, *shape))
    return jnp.multiply(leaf, v) if factor else v


def vary(scenario: Scenario, changes: Mapping[str, Any]) -> tuple[Scenario, Scenario]:
    """A batch of ``B`` scenarios that differ at the leaves named by ``changes``.

    Args:
        scenario: the :class:`~exdyn_jax.scenario.Scenario` every sample starts from.
        changes: ``{path: values}``; see the module's description for the
            paths and the forms of the values. Traceable (the values may be
            traced arrays inside ``jit``).

    Returns:
        ``(batched, axes)``: the scenario with each named leaf replaced by its
        ``(B, *S)`` values, and a tree of the same structure with ``0`` at those
        leaves and ``None`` elsewhere (its fields are the ``in_axes`` of
        :func:`~exdyn_jax.simulation.simulate_batch`; :func:`batch_arguments`
        lays them out).

    Raises:
        VaryError: naming the path: an unknown field (with the fields there), a
            static field, a subtree or ``None`` instead of a leaf, values that
            do not fit the leaf, batch sizes that disagree between paths, or a
            part the batch simulator shares (the controller's soil, an explicit
            path, the plan's durations).
    """
    if not isinstance(changes, Mapping):
        raise VaryError(f"vary: changes must be a mapping {{path: values}}, got {type(changes).__name__}")
    batched = scenario
    axes = jax.tree_util.tree_map(lambda _: None, scenario)
    sizes: dict[str, int] = {}
    for path, values in changes.items():
        leaf = _resolve(scenario, path)
        _check_rules(scenario, path)
        new = _batched_leaf(path, leaf, values)
        sizes[path] = int(new.shape[0])
        parts = path.split(".")
        batched = _with(batched, parts, new)
        axes = _with(axes, parts, 0)
    if len(set(sizes.values())) > 1:
        detail = ", ".join(f"{p!r} has {n}" for p, n in sizes.items())
        raise VaryError(f"vary: the batch sizes disagree: {detail} samples")
    return batched, axes


# the function carries the factor marker too: vary(s, {"controller.gains.kp": vary.scale(f)})
vary.scale = scale


def leaf_paths(tree, name: str, prefix: str) -> list[str]:
    """The dotted paths (starting with ``prefix``) of every leaf field called
    ``name`` in ``tree``: ``["soil.h"]`` for a plain soil,
    ``["soil.alekseeva.h", "soil.fee.h", "soil.zelenin.h"]`` for a mixed one,
    ``[]`` for a soil without that property."""
    if tree is None or not dataclasses.is_dataclass(tree):
        return []
    out = []
    for field in _data_fields(tree):
        child = getattr(tree, field)
        if dataclasses.is_dataclass(child):
            out += leaf_paths(child, name, f"{prefix}.{field}")
        elif field == name:
            out.append(f"{prefix}.{field}")
    return out


def batch_size(batched: Scenario, axes: Scenario) -> int | None:
    """``B``, the samples of a varied scenario (``None`` if nothing is varied)."""
    sizes = set()
    jax.tree_util.tree_map(lambda a, x: sizes.add(int(np.shape(x)[0])) if a == 0 else None, axes, batched, is_leaf=_is_none)
    return sizes.pop() if sizes else None


def _plan_reference(scenario: Scenario, axes: Scenario) -> PathReference:
    """Each sample's plan as its path's coefficients (a few numbers per sample,
    evaluated inside the time loop) on the time grid that every sample shares."""
    plan, plan_axes = scenario.plan, axes.plan
    # the breaks and the grid follow the durations, which are not varied: take them
    # from the first sample, unbatched
    first = jax.tree_util.tree_map(lambda a, x: x if a is None else x[0], plan_axes, plan, is_leaf=_is_none)
    duration = scenario.duration
    if duration is None:
        try:
            duration = float(np.sum(np.asarray(plan.durations)))
        except (TypeError, jax.errors.ConcretizationTypeError):
            raise VaryError("vary: a varied plan inside a traced scenario needs the scenario's duration") from None
    shared = path_reference(dig_path(first), scenario.rate, duration)
    coeffs = jax.vmap(lambda p: dig_path(p).coeffs, in_axes=(plan_axes,))(plan)
    return PathReference(t=jnp.asarray(shared.t, coeffs.dtype), path=PiecewisePath(breaks=shared.path.breaks, coeffs=coeffs))


def batch_arguments(batched: Scenario, axes: Scenario, *, reference=None):
    """The arguments of :func:`~exdyn_jax.simulation.simulate_batch` for a varied scenario.

    Args:
        batched, axes: what :func:`vary` returned.
        reference: the shared reference to use (default:
            :func:`~exdyn_jax.scenario.plan_reference` of the scenario, checked
            against reach and limits). Not allowed when the plan is varied: then
            each sample gets its own :class:`~exdyn_jax.reference.PathReference`,
            and the summary's ``reference_outside`` says where one leaves the
            reach, a joint limit or a stroke.

    Returns:
        ``((machine, soil, contact, controller, reference), in_axes)``.
    """
    plan_varied = any(a == 0 for a in jax.tree_util.tree_leaves(axes.plan, is_leaf=_is_none))
    if plan_varied:
        if reference is not None:
            raise VaryError("vary: the plan is varied, so each sample plans its own reference; give no reference")
        reference = _plan_reference(batched, axes)
        ref_axes = PathReference(t=None, path=PiecewisePath(breaks=None, coeffs=0))
    else:
        reference = plan_reference(batched) if reference is None else reference
        ref_axes = None
    args = (batched.machine, batched.soil, batched.contact, batched.controller, reference)
    return args, (axes.machine, axes.soil, axes.contact, axes.controller, ref_axes)


def simulate_varied(batched: Scenario, axes: Scenario, *, reference=None, key=None, options: SimOptions | None = None,
                    **keywords):
    """:func:`~exdyn_jax.simulation.simulate_batch` of a varied scenario: its
    controller soil as the shared ``nominal_soil``; ``options`` (default
    :func:`~exdyn_jax.simulation.default_options` of its actuator for batches, with
    the scenario's ``substeps``) and the other
    ``keywords`` (``q0``, ``stall_error`` ...; ``actuator`` defaults to the
    scenario's) go to ``simulate_batch``.
    Returns the :class:`~exdyn_jax.simulation.SimSummary` with a leading batch axis."""
    args, in_axes = batch_arguments(batched, axes, reference=reference)
    if options is None:
        options = default_options(batched.actuator, batch=True).replace(substeps=batched.substeps)
    keywords.setdefault("actuator", batched.actuator)
    return simulate_batch(*args, in_axes=in_axes, nominal_soil=batched.controller_soil, key=key, options=options,
                          **keywords)
