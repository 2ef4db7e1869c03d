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
on the experiments of that group that miss the robust limits: the limit that was
active in most of them, in the order relief valve, pump flow, valve opening
(spool at its stop), ram force; where none was active, the dynamics themselves
(on the hydraulic drive, the loop against the drive's lightly damped
resonance; on the force model, the model error and the sensor delay). This is
a reading of what the simulation shows, not a proof that no other controller
could do better.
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
    "FRONTIER_OVERSHOOTS",
    "LIMITS",
    "DesignPoint",
    "Feasibility",
    "binding_limit",
    "design_sweep",
    "feasibility",
    "pareto_front",
]

#: Settling-time targets of the sweep, s.
DEFAULT_SETTLING_TARGETS = (0.1, 0.15, 0.2, 0.3, 0.45, 0.7, 1.0)

#: Overshoot targets of the full front (``exdyn tune --frontier``), percent.
FRONTIER_OVERSHOOTS = (2.0, 5.0, 10.0, 15.0, 25.0)

#: The limits a group can be bound by, in the order they are looked for.
LIMITS = ("relief valve", "pump flow", "valve opening", "ram force", "hydraulic resonance", "model error and delay")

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
        limit_counts: ``{group: {limit: count}}`` over the group's experiments
            that miss the spec's robust limits (``"failing"``: how many do).
        diverged: experiments whose simulation diverged.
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


def binding_limit(counts: dict[str, int], hydraulic: bool) -> str | None:
    """The limit named for a group from its ``counts`` over the failing
    experiments (``None`` when none fails): the most frequent actuator limit
    (ties in :data:`LIMITS` order), else the dynamics."""
    failing = counts.get("failing", 0)
    if failing == 0:
        return None
    actuator = [(counts.get(name, 0), -k, name) for k, name in enumerate(LIMITS[:4])]
    n, _, name = max(actuator)
    if n > 0:
        return name
    return "hydraulic resonance" if hydraulic else "model error and delay"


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
    out: dict[str, dict] = {k: {} for k in ("wo", "ws", "no", "ns", "met", "lim")}
    for g in sorted(set(groups.tolist())):
        name = GROUP_NAMES[g]
        on = np.flatnonzero(groups == g)
        bad_os = np.where(diverged[on], np.inf, os_[on])
        bad_ts = np.where(diverged[on], np.inf, ts[on])
        out["wo"][name] = float(np.max(bad_os))
        out["ws"][name] = float(np.max(bad_ts))
        nom = np.flatnonzero(nominal & (groups == g))
        out["no"][name] = float(os_[nom[0]]) if nom.size else math.nan
        out["ns"][name] = float(ts[nom[0]]) if nom.size else math.nan
        failing = on[(bad_os > spec.robust_overshoot) | (bad_ts > spec.robust_settling_time)]
        out["met"][name] = failing.size == 0
        counts = {"failing": int(failing.size)}
        for i in failing:
            for limit, flag in _limit_flags(res, g, int(i)).items():
                counts[limit] = counts.get(limit, 0) + int(flag)
        out["lim"][name] = counts
    return DesignPoint(float(overshoot_target), float(settling_target), gains, out["wo"], out["ws"], out["no"], out["ns"],
                       out["met"], out["lim"], int(diverged.sum()))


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
            "limit_counts"}}``; ``best_settling_s`` is ``None`` where no design
            of the sweep keeps the group's worst overshoot within the robust
            limit.
        points: the sweep's designs.
        feasible: every group reaches the spec's robust settling time.
    """

    rows: dict
    points: list
    feasible: bool

    def table(self) -> str:
        """The rows as a fixed-width text table."""
        head = f"{'group':<7} {'best settling':>13} {'design target':>13} {'worst OS %':>10}  binding limit at the spec's target"
        lines = [head, "-" * len(head)]
        for name, r in self.rows.items():
            best = "none" if r["best_settling_s"] is None else f"{r['best_settling_s']:.3f} s"
            tgt = "-" if r["design_settling_target_s"] is None else f"{r['design_settling_target_s']:g} s"
            wo = "-" if r["worst_overshoot_pct"] is None else f"{r['worst_overshoot_pct']:.1f}"
            lines.append(f"{name:<7} {best:>13} {tgt:>13} {wo:>10}  {r['binding_limit'] or 'none (the target is met)'}")
        return "\n".join(lines)


def feasibility(points: Sequence[DesignPoint], spec: TuningSpec, actuator: str = "force") -> Feasibility:
    """The feasibility rows of a sweep: per group, the best worst-case
    settling among the designs aimed at the spec's overshoot that keep the
    worst overshoot within the robust limit, and the limit that binds the
    design aimed at the spec's settling time (the sweep's fastest target)."""
    at_spec = [p for p in points if abs(p.overshoot_target - spec.overshoot) < 1e-9]
    if not at_spec:
        raise ValueError(f"the sweep has no design aimed at the spec's overshoot ({spec.overshoot:g} %)")
    fastest = min(at_spec, key=lambda p: abs(p.settling_target - spec.settling_time))
    rows, feasible = {}, True
    for group in at_spec[0].worst_settling:
        ok = [p for p in at_spec if p.worst_overshoot[group] <= spec.robust_overshoot and p.diverged == 0]
        best = min(ok, key=lambda p: p.worst_settling[group]) if ok else None
        reach = best is not None and best.worst_settling[group] <= spec.robust_settling_time
        feasible &= reach
        counts = fastest.limit_counts[group]
        rows[group] = {
            "best_settling_s": None if best is None else best.worst_settling[group],
            "design_settling_target_s": None if best is None else best.settling_target,
            "worst_overshoot_pct": None if best is None else best.worst_overshoot[group],
            "meets_target": bool(reach),
            "binding_limit": binding_limit(counts, actuator == "hydraulic"),
            "limit_counts": dict(counts),
            "checked_at_settling_target_s": fastest.settling_target,
        }
    return Feasibility(rows, list(points), bool(feasible))
