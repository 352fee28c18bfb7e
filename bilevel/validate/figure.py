"""The paper's experiment figure: desired against executed yaw, mean and band over trials.

One panel per goal: executed yaw over time, mean over trials with a one-standard-deviation
band, for every series (model, pad, controller), with the plan's yaw dotted and the goal
dashed. Last panel: final executed yaw against desired yaw, mean and band, with the
identity line. Drawn with matplotlib's Agg canvas (no display, no global ``pyplot``
state) and saved atomically as PNG.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bilevel.executors import atomic_write_bytes, require

__all__ = ["experiment_figure", "planar_figure"]

_COLORS = ("tab:red", "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown",
           "tab:pink", "tab:olive", "tab:cyan", "tab:gray")


def _label(row: dict[str, Any]) -> str:
    model = "point" if row["model"] == "point" else f"{row['model']} N={row['n_points']}"
    return f"{model}, {row['pad']} pad, {row['controller']}"


def experiment_figure(series: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Draw the experiment figure and write it to ``path`` (PNG).

    One panel per goal with the executed yaw over time (mean and one-standard-deviation
    band over trials, the plan's yaw dotted, the goal dashed), and a last panel with the
    final executed yaw against the desired yaw (mean and band, identity dashed).

    Parameters
    ----------
    series : sequence of dict
        One entry per plan, controller and pad with ``row`` (a ``validation.json`` row),
        ``time`` (K,), ``yaw_deg`` (trials, K), ``plan_time`` and ``plan_yaw_deg``.
    path : path-like
        Output file.
    """
    require("matplotlib", "mujoco", "the validation figure")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    labels: list[str] = []
    for s in series:
        lab = _label(s["row"])
        if lab not in labels:
            labels.append(lab)
    color = {lab: _COLORS[i % len(_COLORS)] for i, lab in enumerate(labels)}
    goals = sorted({float(s["row"]["goal_deg"]) for s in series})
    ncol = len(goals) + 1
    fig = Figure(figsize=(3.4 * ncol, 3.9), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncol, squeeze=False)[0]
    for ax, g in zip(axes[:-1], goals):
        for s in series:
            if float(s["row"]["goal_deg"]) != g:
                continue
            lab = _label(s["row"])
            t, y = np.asarray(s["time"]), np.asarray(s["yaw_deg"])
            mean = np.nanmean(y, axis=0)
            std = np.nanstd(y, axis=0, ddof=1) if y.shape[0] > 1 else np.zeros(y.shape[1])
            ax.plot(t, mean, color=color[lab], lw=1.4)
            ax.fill_between(t, mean - std, mean + std, color=color[lab], alpha=0.2, lw=0)
            ax.plot(s["plan_time"], s["plan_yaw_deg"], color=color[lab], lw=0.9, ls=":")
        ax.axhline(g, color="k", ls="--", lw=0.7)
        ax.set_title(f"goal {g:g} deg", fontsize=9)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("box yaw [deg] (dotted: plan)")

    ax_g = axes[-1]
    for lab in labels:
        rows = sorted((s["row"] for s in series if _label(s["row"]) == lab),
                      key=lambda r: r["goal_deg"])
        g = np.array([r["goal_deg"] for r in rows])
        m = np.array([r["mean_final_deg"] for r in rows])
        sd = np.array([r["std_final_deg"] for r in rows])
        ax_g.plot(g, m, "o-", color=color[lab], label=lab, ms=4)
        ax_g.fill_between(g, m - sd, m + sd, color=color[lab], alpha=0.2, lw=0)
        ax_g.errorbar(g, m, yerr=sd, fmt="none", ecolor=color[lab], capsize=3, lw=0.8)
    lo, hi = min(0.0, min(goals)), max(goals) * 1.1 + 1
    ax_g.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="executed = desired")
    ax_g.set_xlabel(r"desired yaw $\theta_d$ [deg]")
    ax_g.set_ylabel("executed final yaw [deg]")
    ax_g.set_title("desired vs executed, mean ± std", fontsize=9)
    ax_g.legend(fontsize=6, loc="upper left")
    ax_g.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())


def _goal_key(row: dict[str, Any]) -> tuple[float, float, float]:
    return (float(row.get("goal_x_mm", 0.0)), float(row.get("goal_y_mm", 0.0)),
            float(row["goal_deg"]))


def planar_figure(series: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """The validation figure of plans whose box translates (planar pushing).

    One column per goal pose: (a) the box centre's path seen from above, every trial thin,
    the plan dotted, the goal a cross and the final positions dots; (b) the box yaw over
    time, mean and one-standard-deviation band over trials, the plan dotted, the goal
    dashed.

    Parameters
    ----------
    series : sequence of dict
        As for :func:`experiment_figure`, plus ``position`` (trials, K, 2),
        ``final_position`` (trials, 2), ``plan_position`` (T+1, 2) and ``goal_position``.
    path : path-like
        Output file.
    """
    require("matplotlib", "mujoco", "the validation figure")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    labels: list[str] = []
    for s in series:
        lab = _label(s["row"])
        if lab not in labels:
            labels.append(lab)
    color = {lab: _COLORS[i % len(_COLORS)] for i, lab in enumerate(labels)}
    goals = sorted({_goal_key(s["row"]) for s in series}, key=lambda g: (g[2], g[0], g[1]))
    ncol = len(goals)
    fig = Figure(figsize=(3.6 * ncol, 7.0), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, ncol, squeeze=False)
    for j, g in enumerate(goals):
        ax_p, ax_y = axes[0, j], axes[1, j]
        for s in series:
            if _goal_key(s["row"]) != g:
                continue
            lab = _label(s["row"])
            c = color[lab]
            pos = np.asarray(s["position"]) * 1e3
            for k in range(pos.shape[0]):
                ax_p.plot(pos[k, :, 0], pos[k, :, 1], color=c, lw=0.4, alpha=0.25)
            fin = np.asarray(s["final_position"]) * 1e3
            ax_p.plot(fin[:, 0], fin[:, 1], ".", color=c, ms=3, label=lab)
            plan = np.asarray(s["plan_position"]) * 1e3
            ax_p.plot(plan[:, 0], plan[:, 1], color=c, lw=1.2, ls=":")
            t, y = np.asarray(s["time"]), np.asarray(s["yaw_deg"])
            mean = np.nanmean(y, axis=0)
            std = np.nanstd(y, axis=0, ddof=1) if y.shape[0] > 1 else np.zeros(y.shape[1])
            ax_y.plot(t, mean, color=c, lw=1.4)
            ax_y.fill_between(t, mean - std, mean + std, color=c, alpha=0.2, lw=0)
            ax_y.plot(s["plan_time"], s["plan_yaw_deg"], color=c, lw=0.9, ls=":")
        ax_p.plot(g[0], g[1], "kx", ms=9, mew=1.5)
        ax_p.set_aspect("equal", adjustable="datalim")
        ax_p.set_title(f"goal ({g[0]:g}, {g[1]:g}) mm, {g[2]:g} deg", fontsize=9)
        ax_p.set_xlabel("box x [mm]")
        ax_p.grid(alpha=0.3)
        ax_y.axhline(g[2], color="k", ls="--", lw=0.7)
        ax_y.set_xlabel("time [s]")
        ax_y.grid(alpha=0.3)
    axes[0, 0].set_ylabel("(a) box y [mm] (dotted: plan, x: goal)")
    axes[1, 0].set_ylabel("(b) box yaw [deg] (dotted: plan)")
    axes[0, 0].legend(fontsize=6, loc="best", markerscale=3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return atomic_write_bytes(path, buf.getvalue())
