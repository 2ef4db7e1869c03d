"""Figures of a dig: the paper's Fig. 5, joint tracking, ram forces, soil force.

Every function builds a :class:`matplotlib.figure.Figure` directly on the Agg
canvas (no :mod:`matplotlib.pyplot`, so no global figure state is created or
leaked), returns it, and when given ``path`` also writes it as PNG atomically
(rendered in memory, written to a temporary file in the target folder, then
``os.replace``). Inputs are a :class:`~exdyn_jax.reference.Reference` and a
recorded :class:`~exdyn_jax.simulation.SimResult`; JAX arrays are fine.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from exdyn_jax._io import atomic_write_bytes
from exdyn_jax.names import RAMS

__all__ = ["DPI", "figure_png", "new_figure", "plot_drive", "plot_fig5", "plot_joint_tracking", "plot_ram_forces", "plot_soil_force", "save_figure"]

DPI = 120
JOINTS = (r"$\theta_2$ (boom)", r"$\theta_3$ (arm)", r"$\theta_4$ (bucket)")


def _new_figure(figsize) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def new_figure(figsize) -> Figure:
    """A constrained-layout Figure on its own Agg canvas (no pyplot state), for
    the other packages' figures."""
    return _new_figure(figsize)


def figure_png(fig: Figure, dpi: int = DPI) -> bytes:
    """The figure rendered as PNG bytes (e.g. for ``IPython.display.Image``)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def save_figure(fig: Figure, path: str | os.PathLike, dpi: int = DPI) -> Path:
    """Write ``fig`` as PNG to ``path`` atomically (temporary file + ``os.replace``)."""
    return atomic_write_bytes(path, figure_png(fig, dpi))


def _finish(fig: Figure, path, dpi: int) -> Figure:
    if path is not None:
        save_figure(fig, path, dpi)
    return fig


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _check_recorded(result) -> None:
    if getattr(result, "t", None) is None:
        raise ValueError("the simulation result has no recorded signals (simulate with record=True)")


def _divergence_marker(ax, result) -> None:
    """Lines at the start of the first stall and at the divergence, where the run had them."""
    s = getattr(result, "summary", None)
    if s is not None and bool(np.asarray(getattr(s, "stalled", False))):
        t_stall = float(np.asarray(s.stall_time))
        ax.axvline(t_stall, color="darkorange", lw=1.0, ls="--", label=f"stalled, t = {t_stall:.3f} s")
    if s is not None and bool(np.asarray(s.diverged)):
        t_div = float(np.asarray(s.divergence_time))
        ax.axvline(t_div, color="red", lw=1.0, ls=":", label=f"diverged, t = {t_div:.3f} s")


def plot_fig5(ref, result, ground_height: float, path=None, *, machine=None, dpi: int = DPI) -> Figure:
    """The paper's Fig. 5: (a) the desired bucket-edge path in the x0-z0 plane
    with the ground line (and the actual path), (b) the x error and (c) the z
    error of the edge vs time (desired minus actual, mm).

    ``machine`` (optional) draws the boom, arm and bucket at the start, in the
    middle and at the end of the dig.
    """
    _check_recorded(result)
    t = _np(result.t)
    des = _np(ref.cartesian)[:, :2]
    act = _np(result.tip)
    err = (des - act) * 1e3
    fig = _new_figure((11.0, 6.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.25, 1.0))
    ax_a = fig.add_subplot(gs[:, 0])
    ax_b = fig.add_subplot(gs[0, 1])
    ax_c = fig.add_subplot(gs[1, 1], sharex=ax_b)

    if machine is not None:
        from exdyn_jax.kinematics import joint_positions

        q = _np(result.q)
        for k, alpha in ((0, 0.25), (len(q) // 2, 0.18), (len(q) - 1, 0.25)):
            ch = joint_positions(machine, q[k])
            pts = np.stack([_np(p) for p in ch])
            ax_a.plot(pts[:, 0], pts[:, 1], "-o", color="0.3", alpha=alpha, lw=3, ms=4, zorder=1)
    both = np.concatenate([des, act])
    both = both[np.isfinite(both).all(axis=1)]
    (x_lo, z_lo), (x_hi, z_hi) = both.min(axis=0), both.max(axis=0)
    z_lo = min(z_lo, ground_height - 0.3)
    pad = 0.1 * max(x_hi - x_lo, z_hi - z_lo) + 0.2
    ax_a.axhline(ground_height, color="saddlebrown", lw=1.5, label="ground line")
    ax_a.fill_between([x_lo - 2 * pad, x_hi + 2 * pad], ground_height, z_lo - 2 * pad, color="burlywood", alpha=0.35, lw=0)
    ax_a.plot(des[:, 0], des[:, 1], "k--", lw=1.5, label="desired edge path")
    ax_a.plot(act[:, 0], act[:, 1], color="tab:blue", lw=1.2, label="actual edge path")
    ax_a.plot(des[0, 0], des[0, 1], "ko", ms=5)
    ax_a.annotate("start", (des[0, 0], des[0, 1]), textcoords="offset points", xytext=(6, 4), fontsize=8)
    ax_a.set_xlim(x_lo - pad, x_hi + pad)
    ax_a.set_ylim(z_lo - pad, z_hi + pad)
    ax_a.set_aspect("equal", adjustable="box")
    ax_a.set_xlabel(r"$x_0$ (m)")
    ax_a.set_ylabel(r"$z_0$ (m)")
    ax_a.set_title("(a) bucket-edge path")
    ax_a.legend(loc="best", fontsize=8)
    ax_a.grid(alpha=0.3)

    for ax, j, name in ((ax_b, 0, "x"), (ax_c, 1, "z")):
        ax.plot(t, err[:, j], color="tab:blue", lw=1.0)
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.set_ylabel(f"{name} error (mm)")
        ax.grid(alpha=0.3)
        _divergence_marker(ax, result)
    ax_b.set_title("(b) x error of the edge (desired - actual)")
    ax_c.set_title("(c) z error of the edge (desired - actual)")
    ax_c.set_xlabel("t (s)")
    return _finish(fig, path, dpi)


def plot_joint_tracking(result, path=None, *, dpi: int = DPI) -> Figure:
    """Desired and actual joint angles (deg, left) and the tracking error (mrad, right)."""
    _check_recorded(result)
    t = _np(result.t)
    q, qdes = _np(result.q), _np(result.q_des)
    fig = _new_figure((10.0, 7.0))
    axes = fig.subplots(3, 2, sharex=True)
    for j in range(3):
        ax, ax_e = axes[j]
        ax.plot(t, np.degrees(qdes[:, j]), "k--", lw=1.2, label="desired")
        ax.plot(t, np.degrees(q[:, j]), color="tab:blue", lw=1.0, label="actual")
        ax.set_ylabel(f"{JOINTS[j]} (deg)")
        ax.grid(alpha=0.3)
        ax_e.plot(t, 1e3 * (qdes[:, j] - q[:, j]), color="tab:red", lw=1.0)
        ax_e.axhline(0.0, color="0.5", lw=0.6)
        ax_e.set_ylabel("error (mrad)")
        ax_e.grid(alpha=0.3)
        _divergence_marker(ax_e, result)
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title("joint angles")
    axes[0, 1].set_title("tracking error (desired - actual)")
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    return _finish(fig, path, dpi)


def plot_ram_forces(machine, result, path=None, *, dpi: int = DPI, limits=None) -> Figure:
    """Applied (and commanded) ram forces with the push/pull limits dashed;
    intervals at a limit are shaded. ``limits`` ``(push, pull)`` (N) replaces the
    machine's ram limits (the hydraulic drive's are those of its pressures).

    Each axis spans both limits and the applied force. The command runs past
    the limits exactly when the ram is held at one, sometimes by orders of
    magnitude; the axis follows it up to half the larger limit beyond them, and
    a command beyond that is drawn clipped at the axis with its extreme written
    on the figure, so that it neither leaves the axis unseen nor flattens the
    applied force."""
    _check_recorded(result)
    t = _np(result.t)
    F = _np(result.ram_force) / 1e3
    cmd = None if result.ram_force_cmd is None else _np(result.ram_force_cmd) / 1e3
    sat = None if result.saturated is None else np.asarray(result.saturated, dtype=bool)
    push, pull = (machine.rams.force_push, machine.rams.force_pull) if limits is None else limits
    push, pull = _np(push) / 1e3, _np(pull) / 1e3
    fig = _new_figure((9.0, 7.0))
    axes = fig.subplots(3, 1, sharex=True)
    for j, ax in enumerate(axes):
        span = max(push[j], pull[j])
        applied = F[:, j][np.isfinite(F[:, j])]
        lo = min(-pull[j], float(applied.min()) if applied.size else 0.0)
        hi = max(push[j], float(applied.max()) if applied.size else 0.0)
        if cmd is not None:
            c = cmd[:, j][np.isfinite(cmd[:, j])]
            if c.size:
                lo = min(lo, max(float(c.min()), lo - 0.5 * span))
                hi = max(hi, min(float(c.max()), hi + 0.5 * span))
        pad = 0.1 * (hi - lo)
        y_lo, y_hi = lo - pad, hi + pad
        if cmd is not None:
            c = cmd[:, j]
            over, under = np.nanmax(c, initial=-np.inf) > y_hi, np.nanmin(c, initial=np.inf) < y_lo
            label = "commanded" + (" (clipped at the axis)" if over or under else "")
            ax.plot(t, np.clip(c, y_lo, y_hi), color="0.6", lw=0.8, label=label)
            for beyond, k, va in ((over, int(np.nanargmax(c)), "top"), (under, int(np.nanargmin(c)), "bottom")):
                if beyond:
                    ax.annotate(f"commanded {c[k]:.4g} kN at t = {t[k]:.3f} s", (t[k], y_hi if va == "top" else y_lo),
                                xytext=(6, -4 if va == "top" else 4), textcoords="offset points", va=va, fontsize=7,
                                color="0.35")
        ax.plot(t, F[:, j], color="tab:blue", lw=1.1, label="applied")
        ax.axhline(push[j], color="tab:red", ls="--", lw=1.0, label=f"push limit {push[j]:.0f} kN")
        ax.axhline(-pull[j], color="tab:purple", ls="--", lw=1.0, label=f"pull limit {-pull[j]:.0f} kN")
        if sat is not None and sat[:, j].any():
            ax.fill_between(t, 0, 1, where=sat[:, j], transform=ax.get_xaxis_transform(), color="tab:red", alpha=0.12, lw=0,
                            label="at a limit")
        ax.set_ylim(y_lo, y_hi)
        ax.set_ylabel(f"{RAMS[j]} ram (kN)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=7, ncol=2)
        _divergence_marker(ax, result)
    axes[0].set_title("ram forces (positive extends)")
    axes[-1].set_xlabel("t (s)")
    return _finish(fig, path, dpi)


def plot_drive(machine, result, path=None, *, dpi: int = DPI) -> Figure:
    """The hydraulic drive of a closed-loop run: each ram's chamber pressures
    (MPa) against the supply and relief settings, and its spool command and
    position on a twin axis, intervals with a relief open shaded; below, the
    pump's delivered flow (L/min) against its limit when the valves share it."""
    _check_recorded(result)
    if getattr(result, "p_head", None) is None:
        raise ValueError("plot_drive: the result has no drive signals (simulate with actuator='hydraulic')")
    t = _np(result.t)
    ph, pr = _np(result.p_head) / 1e6, _np(result.p_rod) / 1e6
    u, u_cmd = _np(result.spool), _np(result.spool_cmd)
    supply = float(_np(machine.hydraulics.supply_pressure)) / 1e6
    relief = float(_np(machine.rams.relief_pressure)) / 1e6
    fig = _new_figure((9.0, 10.0))
    axes = fig.subplots(4, 1, sharex=True, height_ratios=(1, 1, 1, 0.7))
    for j, ax in enumerate(axes[:3]):
        ax.plot(t, ph[:, j], color="tab:blue", lw=1.0, label="head")
        ax.plot(t, pr[:, j], color="tab:green", lw=1.0, label="rod")
        ax.axhline(supply, color="0.4", ls=":", lw=0.9, label=f"supply {supply:g} MPa")
        ax.axhline(relief, color="tab:red", ls="--", lw=0.9, label=f"relief {relief:g} MPa")
        open_ = (ph[:, j] > relief) | (pr[:, j] > relief)
        if open_.any():
            ax.fill_between(t, 0, 1, where=open_, transform=ax.get_xaxis_transform(), color="tab:red", alpha=0.12, lw=0,
                            label="relief open")
        ax.set_ylabel(f"{RAMS[j]} (MPa)")
        ax.grid(alpha=0.3)
        ax2 = ax.twinx()
        ax2.plot(t, u_cmd[:, j], color="0.6", lw=0.7, label="spool command")
        ax2.plot(t, u[:, j], color="tab:orange", lw=1.0, label="spool")
        ax2.set_ylim(-1.1, 1.1)
        ax2.set_ylabel("spool (-1 .. 1)", color="tab:orange")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=7, ncol=3)
        _divergence_marker(ax, result)
    ax = axes[3]
    if getattr(result, "pump_flow", None) is not None:
        ax.plot(t, 6e4 * _np(result.pump_flow), color="k", lw=1.0, label="pump flow")
    h = machine.hydraulics
    if bool(h.flow_sharing):
        limit = 6e4 * float(_np(h.pump_flow))
        ax.axhline(limit, color="tab:red", ls="--", lw=0.9, label=f"pump limit {limit:.0f} L/min (shared)")
    ax.set_ylabel("pump (L/min)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=7)
    axes[0].set_title("hydraulic drive: chamber pressures and spools (positive opens to extend)")
    axes[-1].set_xlabel("t (s)")
    return _finish(fig, path, dpi)


def plot_soil_force(result, path=None, *, dpi: int = DPI) -> Figure:
    """Soil force on the bucket edge: x0 and z0 components and magnitude (kN),
    with the bucket fill ``V_s / V_b`` on a twin axis."""
    _check_recorded(result)
    t = _np(result.t)
    f = _np(result.f_tip) / 1e3
    fig = _new_figure((9.0, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(t, f[:, 0], color="tab:blue", lw=1.0, label=r"$F_x$")
    ax.plot(t, f[:, 1], color="tab:green", lw=1.0, label=r"$F_z$")
    ax.plot(t, np.hypot(f[:, 0], f[:, 1]), color="k", lw=1.4, label=r"$|F|$")
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("soil force on the edge (kN)")
    ax.grid(alpha=0.3)
    _divergence_marker(ax, result)
    ax2 = ax.twinx()
    if result.fill is not None:
        ax2.plot(t, _np(result.fill), color="tab:orange", lw=1.4, ls="-.", label="bucket fill")
    ax2.set_ylim(0.0, 1.1)
    ax2.set_ylabel(r"bucket fill $V_s / V_b$", color="tab:orange")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper left", fontsize=8)
    ax.set_title("soil force (eq. 86) and bucket fill")
    return _finish(fig, path, dpi)
