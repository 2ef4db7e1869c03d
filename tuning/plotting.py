"""Figure of a tuning run: step responses before and after, with the spec drawn."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from exdyn_jax.plotting import DPI, new_figure, save_figure
from tuning.experiments import GROUP_NAMES, StepExperiments
from tuning.spec import TuningSpec

__all__ = ["plot_frontier", "plot_step_responses"]


def plot_step_responses(t, experiments: StepExperiments, y_before, y_after, target, spec: TuningSpec, path=None, *, dpi: int = DPI) -> Figure:
    """One panel per stepped joint: the responses normalised by their final value,
    the nominal experiment before (dashed) and after (solid) tuning, every other
    experiment after tuning (thin grey), the settling band ``1 +- band``, the
    overshoot target and the robust overshoot limit, and the settling-time targets.

    Args:
        t: ``(N,)`` s from the step.
        y_before, y_after: ``(E, N)`` responses, rad.
        target: ``(E,)`` final values, rad (those of the tuned gains).
    """
    t = np.asarray(t, float) * 1e3
    yb = np.asarray(y_before, float) / np.asarray(target, float)[:, None]
    ya = np.asarray(y_after, float) / np.asarray(target, float)[:, None]
    joints = sorted(set(experiments.joint))
    fig = new_figure((4.2 * len(joints), 3.6))
    axes = fig.subplots(1, len(joints), squeeze=False)[0]
    nominal = np.asarray(experiments.nominal, bool)
    for ax, j in zip(axes, joints):
        on = np.asarray(experiments.joint) == j
        for i in np.flatnonzero(on & ~nominal):
            ax.plot(t, ya[i], color="0.75", lw=0.6)
        for i in np.flatnonzero(on & nominal):
            ax.plot(t, yb[i], "--", color="tab:red", lw=1.2, label="nominal, before")
            ax.plot(t, ya[i], color="tab:blue", lw=1.6, label="nominal, after")
        ax.plot([], [], color="0.75", lw=0.6, label="robust set, after")
        ax.axhspan(1 - spec.band, 1 + spec.band, color="tab:green", alpha=0.15, label=f"{spec.band:.0%} band")
        ax.axhline(1 + spec.overshoot / 100, color="k", lw=0.8, ls=":", label=f"overshoot target {spec.overshoot:g} %")
        ax.axhline(1 + spec.robust_overshoot / 100, color="tab:orange", lw=0.8, ls=":", label=f"robust limit {spec.robust_overshoot:g} %")
        ax.axvline(spec.settling_time * 1e3, color="k", lw=0.8, ls="-.", label=f"settling target {spec.settling_time:g} s")
        ax.axvline(spec.robust_settling_time * 1e3, color="tab:orange", lw=0.8, ls="-.")
        ax.set_title(f"{GROUP_NAMES[j]} step")
        ax.set_xlabel("time after the step, ms")
        ax.set_ylim(0.0, max(1.3, float(np.nanmax(ya[on])) + 0.05))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("response / final value")
    axes[-1].legend(fontsize=7, loc="lower right")
    if path is not None:
        save_figure(fig, path, dpi)
    return fig


def plot_frontier(points, spec: TuningSpec, path=None, *, title: str = "", dpi: int = DPI) -> Figure:
    """One panel per experiment group: each design of the sweep as its worst
    settling time against its worst overshoot over the set (colour: the
    design's overshoot target), the front of the designs no other beats in
    both, and the region the spec's robust limits allow (shaded).

    Args:
        points: :class:`tuning.feasibility.DesignPoint` s of the sweep.
    """
    from tuning.feasibility import pareto_front

    groups = list(points[0].worst_settling)
    targets = sorted({p.overshoot_target for p in points})
    colours = {t: f"C{k}" for k, t in enumerate(targets)}
    fig = new_figure((3.6 * len(groups), 3.4))
    axes = fig.subplots(1, len(groups), squeeze=False)[0]
    for ax, g in zip(axes, groups):
        ax.fill_between([0, spec.robust_settling_time], 0, spec.robust_overshoot, color="tab:green", alpha=0.15,
                        label=f"robust limits ({spec.robust_overshoot:g} %, {spec.robust_settling_time:g} s)")
        for t in targets:
            pts = [p for p in points if p.overshoot_target == t]
            ax.plot([p.worst_settling[g] for p in pts], [p.worst_overshoot[g] for p in pts], "o", ms=4, color=colours[t],
                    label=f"designs for {t:g} %")
        front = pareto_front(points, g)
        ax.plot([p.worst_settling[g] for p in front], [p.worst_overshoot[g] for p in front], "-", color="k", lw=1.0,
                label="achievable front")
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=10.0)
        ax.set_xlabel("worst settling time, s")
        ax.set_title(g)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("worst overshoot, %")
    axes[-1].legend(fontsize=6, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=9)
    if path is not None:
        save_figure(fig, path, dpi)
    return fig
