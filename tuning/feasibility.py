"""What a spec can ask of the machine: the achievable front of the second-order designs.

The tuner answers "do these gains meet the spec?"; this module answers the
question before it: "what is the fastest settling any gains of the family reach
at this overshoot, on this set, on this drive, and what stops them going faster?"

It sweeps the second-order design (:func:`exdyn_jax.controller.second_order_gains`:
``zeta`` from an overshoot target, ``omega_n`` from a settling target) over a
grid of targets, simulates the whole experiment set with each design (one
compiled program, the gains are leaves) and reads, per experiment group (boom,
arm, bucket, edge), the worst overshoot and settling time over the set. The
*front* of a group is the set of designs that no other design beats in both.
The *best settling at the spec's overshoot* is the lowest worst-case settling
time among the designs aimed at that overshoot whose worst overshoot stays within
the robust limit.

The *binding limit* of a group is read from the design aimed at the spec itself,
on the experiments of that group that miss the robust limits. Each of them is
given one cause: the first actuator limit that was active in it, in the order
relief valve, pump flow, valve opening (spool at its stop), ram force; where
none was, the shape of the miss: an overshoot beyond the limit is the loop's
own dynamics (on the hydraulic drive, against its lightly damped resonance; on
the force model, the model error and the sensor delay), a response that is
still short of its band at the end is a creep (on the drive, named after the
inner force loop, through which the spool's opening follows the force error;
on the force model, the soil, a stiff damper at rest, or friction; see
``docs/tuning.md`` for what was measured of each). The group's binding limit is the most
frequent cause. This is a reading of what the simulation shows, not a proof
that no other controller could do better.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from exdyn_jax.controller import Gains, second_order_gains
from exdyn_jax.machine import Machine
from exdyn_jax.names import GROUP_NAMES
from exdyn_jax.soil import AlekseevaSoil, SoilContact
from tuning.experiments import StepExperiments, simulate_steps
from tuning.metrics import exact_metrics
from tuning.spec import TuningSpec

__all__ = [
    "DEFAULT_SETTLING_TARGETS",
    "FEASIBILITY_OVERSHOOTS",
    "FRONTIER_OVERSHOOTS",
    "LIMITS",
    "DesignPoint",
    "Feasibility",
    "ACTUATOR_LIMITS",
    "best_start",
    "spec_excess",
    "binding_limit",
    "miss_cause",
    "design_sweep",
    "feasibility",
    "pareto_front",
]

#: Settling-time targets of the sweep, s.
DEFAULT_SETTLING_TARGETS = (0.1, 0.15, 0.2, 0.3, 0.45, 0.7, 1.0)

#: Overshoot targets of the full front (``exdyn tune --frontier``), percent.
FRONTIER_OVERSHOOTS = (2.0, 5.0, 10.0, 15.0, 25.0)

#: Overshoot targets of the feasibility sweep (with the spec's own), percent:
#: the designs aimed at the spec's overshoot or below.
FEASIBILITY_OVERSHOOTS = (2.0, 5.0)

#: The actuator limits, in the order they are looked for.
ACTUATOR_LIMITS = ("relief valve", "pump flow", "valve opening", "ram force")

#: Every cause a group can be bound by: the actuator limits, then the
#: dynamics (overshoot: drive, force model; creep: drive, force model).
LIMITS = (*ACTUATOR_LIMITS, "hydraulic resonance", "model error and delay", "inner force loop", "soil or friction creep")

#: Time above which a limit counts as active in an experiment, s.
ACTIVE_TIME = 1e-3


@dataclasses.dataclass(frozen=True)
class DesignPoint:
    """One design of the sweep and what it gives per group.

    Attributes:
        overshoot_target: percent; settling_target: s (the design's targets).
        gains: the design.
        worst_overshoot, worst_settling: ``{group: value}`` over the set
            (unsettled responses count as settling at the horizon).
        nominal_overshoot, nominal_settling: ``{group: value}`` of the nominal
            experiment (NaN where the group has none).
        met_robust: ``{group: bool}``, every experiment of the group within the
            robust limits.
        limit_counts: ``{group: {cause: count}}`` over the group's experiments
            that miss the spec's robust limits (``"failing"``: how many do;
            the causes: :data:`LIMITS`, one per experiment).
        diverged: experiments whose simulation diverged.
        worst_overshoot_label: ``{group: label}`` of the experiment with the
            worst overshoot.
        free_air_overshoot, free_air_settling: ``{group: value}``, the worst
            over the group's free-air experiments (NaN where it has none): in
            soil the regularised soil force is a stiff damper at rest, and
            responses there creep to their final value on its time scale.
    """

    overshoot_target: float
    settling_target: float
    gains: Gains
    worst_overshoot: dict
    worst_settling: dict
    nominal_overshoot: dict
    nominal_settling: dict
    met_robust: dict
    limit_counts: dict
    diverged: int
    free_air_overshoot: dict = dataclasses.field(default_factory=dict)
    free_air_settling: dict = dataclasses.field(default_factory=dict)
    worst_overshoot_label: dict = dataclasses.field(default_factory=dict)


def _limit_flags(responses, group: int, i: int) -> dict[str, bool]:
    """Which limits were active in experiment ``i`` (on the stepped joint's ram,
    or on any ram for an edge step)."""
    rams = [group] if group < 3 else [0, 1, 2]

    def active(times):
        return times is not None and bool(np.any(np.asarray(times)[i, rams] > ACTIVE_TIME))

    pump = responses.pump_limit_time
    return {
        "relief valve": active(responses.relief_time),
        "pump flow": pump is not None and bool(np.asarray(pump)[i] > ACTIVE_TIME),
        "valve opening": active(responses.spool_saturation_time),
        "ram force": active(responses.saturation_time),
    }


def miss_cause(flags: dict[str, bool], overshoot: float, spec: TuningSpec, hydraulic: bool) -> str:
    """The one cause of a miss (see the module docstring): the first active
    actuator limit of ``flags``, else overshoot or creep."""
    for name in ACTUATOR_LIMITS:
        if flags.get(name):
            return name
    if overshoot > spec.robust_overshoot:
        return "hydraulic resonance" if hydraulic else "model error and delay"
    return "inner force loop" if hydraulic else "soil or friction creep"


def binding_limit(counts: dict[str, int]) -> str | None:
    """The cause named for a group from its ``counts`` of causes over the
    failing experiments (``None`` when none fails): the most frequent, ties
    in :data:`LIMITS` order."""
    if counts.get("failing", 0) == 0:
        return None
    return max((counts.get(name, 0), -k, name) for k, name in enumerate(LIMITS))[2]


def evaluate_design(machine, soil, experiments: StepExperiments, spec: TuningSpec, gains: Gains, *, contact, duration, rate,
                    actuator, inner, overshoot_target, settling_target) -> DesignPoint:
    """Simulate the set with ``gains`` and summarise it per group."""
    res = jax.device_get(simulate_steps(machine, soil, gains, experiments, contact=contact, duration=duration, rate=rate,
                                        actuator=actuator, inner=inner))
    metrics = exact_metrics(res.t, res.y, res.target, band=spec.band)
    os_ = np.asarray(metrics.overshoot)
    ts = np.asarray(metrics.settling_or_horizon(duration))
    diverged = np.asarray(res.diverged, bool)
    groups = np.asarray(experiments.joint, int)
    nominal = np.asarray(experiments.nominal, bool)
    out: dict[str, dict] = {k: {} for k in ("wo", "ws", "no", "ns", "met", "lim", "fo", "fs", "wl")}
    free = ~np.asarray(experiments.engaged, bool)
    for g in sorted(set(groups.tolist())):
        name = GROUP_NAMES[g]
        on = np.flatnonzero(groups == g)
        bad_os = np.where(diverged[on], np.inf, os_[on])
        bad_ts = np.where(diverged[on], np.inf, ts[on])
        out["wo"][name] = float(np.max(bad_os))
        out["wl"][name] = experiments.labels[int(on[int(np.argmax(bad_os))])]
        out["ws"][name] = float(np.max(bad_ts))
        air = free[on]
        out["fo"][name] = float(np.max(bad_os[air])) if np.any(air) else math.nan
        out["fs"][name] = float(np.max(bad_ts[air])) if np.any(air) else math.nan
        nom = np.flatnonzero(nominal & (groups == g))
        out["no"][name] = float(os_[nom[0]]) if nom.size else math.nan
        out["ns"][name] = float(ts[nom[0]]) if nom.size else math.nan
        missed = np.flatnonzero((bad_os > spec.robust_overshoot) | (bad_ts > spec.robust_settling_time))
        out["met"][name] = missed.size == 0
        counts = {"failing": int(missed.size)}
        for k in missed:  # positions within the group
            cause = miss_cause(_limit_flags(res, g, int(on[k])), float(bad_os[k]), spec, actuator == "hydraulic")
            counts[cause] = counts.get(cause, 0) + 1
        out["lim"][name] = counts
    return DesignPoint(float(overshoot_target), float(settling_target), gains, out["wo"], out["ws"], out["no"], out["ns"],
                       out["met"], out["lim"], int(diverged.sum()), out["fo"], out["fs"], out["wl"])


def design_sweep(
    machine: Machine,
    soil: AlekseevaSoil,
    experiments: StepExperiments,
    spec: TuningSpec,
    *,
    overshoots: Sequence[float] | None = None,
    settling_targets: Sequence[float] = DEFAULT_SETTLING_TARGETS,
    kf: float = 0.9,
    contact: SoilContact | None = None,
    duration: float = 2.0,
    rate: float = 1000.0,
    actuator: str = "force",
    inner=None,
    progress: Callable[[int, int], None] | None = None,
) -> list[DesignPoint]:
    """The second-order designs for every pair of ``overshoots`` (percent;
    default: the spec's) and ``settling_targets`` (s), each simulated on the
    whole set for ``duration`` s (acceleration space, force gain ``kf``).
    ``progress(done, total)`` is called after each design."""
    overshoots = [spec.overshoot] if overshoots is None else [float(v) for v in overshoots]
    targets = sorted(float(v) for v in settling_targets)
    if not targets or any(not (v > 0) for v in targets):
        raise ValueError(f"settling_targets: positive times in s are needed, got {list(settling_targets)}")
    if any(not (0 < v < 100) for v in overshoots):
        raise ValueError(f"overshoots: percentages in (0, 100) are needed, got {overshoots}")
    if duration < 1.5 * max(targets):
        raise ValueError(f"duration {duration} s: at least 1.5 x the largest settling target ({1.5 * max(targets):g} s) is needed")
    points, total = [], len(overshoots) * len(targets)
    for os_target in overshoots:
        for ts_target in targets:
            gains = second_order_gains(os_target / 100.0, ts_target, kf=kf, band=spec.band)
            points.append(evaluate_design(machine, soil, experiments, spec, gains, contact=contact, duration=duration, rate=rate,
                                          actuator=actuator, inner=inner, overshoot_target=os_target,
                                          settling_target=ts_target))
            if progress is not None:
                progress(len(points), total)
    return points


def pareto_front(points: Sequence[DesignPoint], group: str) -> list[DesignPoint]:
    """The designs of ``points`` that no other beats in both the worst
    settling time and the worst overshoot of ``group``, by settling time."""
    finite = [p for p in points if math.isfinite(p.worst_settling[group]) and math.isfinite(p.worst_overshoot[group])]
    front = []
    for p in finite:
        a = (p.worst_settling[group], p.worst_overshoot[group])
        dominated = any((q.worst_settling[group], q.worst_overshoot[group]) != a and q.worst_settling[group] <= a[0]
                        and q.worst_overshoot[group] <= a[1] for q in finite)
        if not dominated:
            front.append(p)
    return sorted(front, key=lambda p: (p.worst_settling[group], p.worst_overshoot[group]))


@dataclasses.dataclass(frozen=True)
class Feasibility:
    """Per group, what the spec's overshoot allows (see the module docstring).

    Attributes:
        rows: ``{group: {"best_settling_s", "design_settling_target_s",
            "worst_overshoot_pct", "meets_target", "binding_limit",
            "limit_counts", "free_air_best_settling_s",
            "free_air_design_settling_target_s"}}``; ``best_settling_s`` is
            ``None`` where no design of the sweep keeps the group's worst
            overshoot within the robust limit (the ``free_air_`` entries: the
            same over the group's free-air experiments).
        points: the sweep's designs.
        feasible: every group reaches the spec's robust settling time.
    """

    rows: dict
    points: list
    feasible: bool

    def table(self) -> str:
        """The rows as a fixed-width text table."""
        head = (f"{'group':<7} {'best settling':>13} {'(design)':>12} {'worst OS %':>10} {'free air':>9} {'(design)':>12}"
                f"  binding limit at the spec's design")
        lines = [head, "-" * len(head)]

        def cell(value, fmt):
            return "none" if value is None else fmt.format(value)

        for name, r in self.rows.items():
            design = "none" if r["design_settling_target_s"] is None else \
                f"{r['design_overshoot_target_pct']:g}%/{r['design_settling_target_s']:g}s"
            air = "none" if r["free_air_design_settling_target_s"] is None else \
                f"{r['free_air_design_overshoot_target_pct']:g}%/{r['free_air_design_settling_target_s']:g}s"
            lines.append(f"{name:<7} {cell(r['best_settling_s'], '{:.3f} s'):>13} {design:>12} "
                         f"{cell(r['worst_overshoot_pct'], '{:.1f}'):>10} {cell(r['free_air_best_settling_s'], '{:.3f} s'):>9} "
                         f"{air:>12}  {r['binding_limit'] or 'none (the target is met)'}")
        for name, r in self.rows.items():
            if r["best_settling_s"] is None:
                lines.append(f"{name}: no design keeps the worst overshoot within the limit; the least is "
                             f"{r['lowest_worst_overshoot_pct']:.1f} %, on {r['lowest_worst_overshoot_on']}")
        return "\n".join(lines)


def feasibility(points: Sequence[DesignPoint], spec: TuningSpec, actuator: str = "force") -> Feasibility:
    """The feasibility rows of a sweep: per group, the best worst-case
    settling among the designs that keep the worst overshoot within the
    robust limit (any overshoot target), and the limit that binds the design
    aimed at the spec itself (its overshoot, and the target nearest its
    settling time)."""
    at_spec = [p for p in points if abs(p.overshoot_target - spec.overshoot) < 1e-9]
    if not at_spec:
        raise ValueError(f"the sweep has no design aimed at the spec's overshoot ({spec.overshoot:g} %)")
    fastest = min(at_spec, key=lambda p: abs(p.settling_target - spec.settling_time))
    rows, feasible = {}, True
    for group in at_spec[0].worst_settling:
        ok = [p for p in points if p.worst_overshoot[group] <= spec.robust_overshoot and p.diverged == 0]
        best = min(ok, key=lambda p: p.worst_settling[group]) if ok else None
        reach = best is not None and best.worst_settling[group] <= spec.robust_settling_time
        feasible &= reach
        counts = fastest.limit_counts[group]
        air = [p for p in points if p.free_air_overshoot.get(group, math.nan) <= spec.robust_overshoot and p.diverged == 0]
        best_air = min(air, key=lambda p: p.free_air_settling[group]) if air else None
        floor = min(points, key=lambda p: p.worst_overshoot[group])
        rows[group] = {
            "best_settling_s": None if best is None else best.worst_settling[group],
            "design_settling_target_s": None if best is None else best.settling_target,
            "design_overshoot_target_pct": None if best is None else best.overshoot_target,
            "worst_overshoot_pct": None if best is None else best.worst_overshoot[group],
            "meets_target": bool(reach),
            "binding_limit": binding_limit(counts),
            "limit_counts": dict(counts),
            "checked_at_settling_target_s": fastest.settling_target,
            "free_air_best_settling_s": None if best_air is None else best_air.free_air_settling[group],
            "free_air_design_settling_target_s": None if best_air is None else best_air.settling_target,
            "free_air_design_overshoot_target_pct": None if best_air is None else best_air.overshoot_target,
            # the least worst overshoot any design reaches, and on which experiment
            "lowest_worst_overshoot_pct": floor.worst_overshoot[group],
            "lowest_worst_overshoot_on": floor.worst_overshoot_label.get(group),
        }
    return Feasibility(rows, list(points), bool(feasible))


def spec_excess(point: DesignPoint, spec: TuningSpec) -> float:
    """How far a design's worst cases lie outside the robust limits, summed over
    the joint groups: overshoot in tolerances, settling in 5 % of the spec's
    settling time (the tuner's residual scales)."""
    total = 0.0
    for group, os_ in point.worst_overshoot.items():
        if group == "edge":  # the tuner does not tune on edge steps
            continue
        total += max(os_ - spec.robust_overshoot, 0.0) / spec.overshoot_tolerance
        total += max(point.worst_settling[group] - spec.robust_settling_time, 0.0) / (0.05 * spec.settling_time)
    return total + (math.inf if point.diverged else 0.0)


def best_start(points: Sequence[DesignPoint], spec: TuningSpec) -> DesignPoint:
    """The design of the sweep nearest the spec's robust limits
    (:func:`spec_excess`): where the tuner starts on a set whose spec the
    second-order design for it misses by far."""
    return min(points, key=lambda p: (spec_excess(p, spec), p.settling_target))

