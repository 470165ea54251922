"""Figures 2-9 of the paper, redrawn from our runs (paper layout: one figure per joint for the
comparisons, red for the proposed controller, black for the one it is compared with).

Every axis carries its unit; where the action is in the first second an inset zooms on it.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

PROPOSED = dict(color="tab:red", lw=1.1)
OTHER = dict(color="black", lw=1.0, ls="-.")
REFERENCE = dict(color="tab:blue", lw=1.0, ls="--")


def _save(fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _window(ax, t, window):
    """Zoom an axis on ``window`` (s), y limits fitted to the curves inside it."""
    ax.set_xlim(*window)
    lo, hi = np.inf, -np.inf
    for line in ax.get_lines():
        x, y = np.asarray(line.get_xdata()), np.asarray(line.get_ydata())
        y = y[(x >= window[0]) & (x <= window[1])]
        if y.size:
            lo, hi = min(lo, np.nanmin(y)), max(hi, np.nanmax(y))
    if np.isfinite(lo) and np.isfinite(hi):
        pad = 0.06 * max(hi - lo, 1e-12)
        ax.set_ylim(lo - pad, hi + pad)
    ax.set_title(f"zoom: {window[0]:g} to {window[1]:g} s", fontsize=9)


def _log_error(ax, t, curves, joint):
    for y, style in curves:
        ax.semilogy(t, np.abs(y) + 1e-300, **style)
    ax.set_ylim(bottom=1e-8)
    ax.set_ylabel(f"$|e_{joint + 1}|$ (rad, log)")
    ax.grid(alpha=0.3, which="both")


def comparison_figure(path, joint, a, b, label_a, label_b, title, window=(0.0, 1.0)):
    """One joint, two runs (Figs. 2-3, 8-9): angle over the horizon and zoomed (top), error
    zoomed and |error| on a log axis over the horizon (bottom)."""
    i = joint
    t = a["t"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5))
    for ax in axes[0]:
        ax.plot(t, a["q_ref"][:, i], label=r"reference $q_d$", **REFERENCE)
        ax.plot(t, a["q"][:, i], label=label_a, **PROPOSED)
        ax.plot(b["t"], b["q"][:, i], label=label_b, **OTHER)
        ax.set_ylabel(f"joint {i + 1} angle $q_{i + 1}$ (rad)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="lower left", fontsize=8)
    _window(axes[0, 1], t, window)
    ax = axes[1, 0]
    ax.plot(t, a["e"][:, i], label=label_a, **PROPOSED)
    ax.plot(b["t"], b["e"][:, i], label=label_b, **OTHER)
    ax.set_ylabel(f"tracking error $e_{i + 1}$ (rad)")
    ax.grid(alpha=0.3)
    _window(ax, t, window)
    _log_error(axes[1, 1], t, [(a["e"][:, i], PROPOSED), (b["e"][:, i], OTHER)], i)
    axes[1, 1].set_title("whole horizon, log scale", fontsize=9)
    for ax in axes[1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].set_xlabel("time (s)")
    fig.suptitle(title)
    _save(fig, path)


def torque_figure(path, a, b, label_a, label_b, title):
    """Control torques of both joints, both controllers (Fig. 4). Symmetric-log axes: the
    unlimited law starts near 3e6 N m and settles at a few N m."""
    t = a["t"]
    n = a["tau"].shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 3.2 * n), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        ax.plot(t, a["tau"][:, i], label=label_a, **PROPOSED)
        ax.plot(b["t"], b["tau"][:, i], label=label_b, **OTHER)
        ax.set_yscale("symlog", linthresh=10.0)
        ax.set_xscale("symlog", linthresh=1e-2)
        ax.set_ylabel(rf"torque $\tau_{i + 1}$ (N m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(f"Joint {i + 1}: peak {np.nanmax(np.abs(a['tau'][:, i])):.3g} N m "
                     f"(proposed), {np.nanmax(np.abs(b['tau'][:, i])):.3g} N m (comparison)",
                     fontsize=9)
    axes[-1, 0].set_xlabel("time (s, linear below 0.01 s, logarithmic above)")
    fig.suptitle(title)
    _save(fig, path)


def disturbance_figure(path, a, title, t_from=0.5):
    """True composite disturbance and the network's estimate, per joint (Fig. 5)."""
    t = a["t"]
    n = a["disturbance"].shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7.5, 3.2 * n), sharex=True, squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        ax.plot(t, a["disturbance"][:, i], color="black", lw=1.0,
                label=r"true composite disturbance $\varpi$")
        ax.plot(t, a["disturbance_estimate"][:, i], color="tab:red", lw=1.0, ls="--",
                label=r"network estimate $\hat\varpi = \hat W^T \psi$")
        # The first instants carry the model-error part of the 3e6 N m start; scale to the rest
        # (the finite part: a run halted and flagged has NaN samples after the halt)
        tail = np.abs(a["disturbance"][t >= t_from, i])
        tail = tail[np.isfinite(tail)]
        span = max(float(tail.max()) if tail.size else 1.0, 1e-9)
        ax.set_ylim(-1.8 * span, 1.8 * span)
        ax.set_ylabel(f"joint {i + 1} (N m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title)
    _save(fig, path)


def start_figure(path, a, title, window=(0.0, 1.0)):
    """Both joints from one initial state (Figs. 6-7): angle over the horizon, error in the
    first second, |error| on a log axis over the horizon."""
    t = a["t"]
    n = a["q"].shape[1]
    fig, axes = plt.subplots(n, 3, figsize=(13, 3.2 * n), squeeze=False)
    for i in range(n):
        ax = axes[i, 0]
        ax.plot(t, a["q_ref"][:, i], label=r"reference $q_d$", **REFERENCE)
        ax.plot(t, a["q"][:, i], label="proposed", **PROPOSED)
        ax.set_ylabel(f"joint {i + 1} angle (rad)")
        ax.legend(loc="lower left", fontsize=8)
        ax.grid(alpha=0.3)
        ax = axes[i, 1]
        ax.plot(t, a["e"][:, i], **PROPOSED)
        ax.set_ylabel(f"tracking error $e_{i + 1}$ (rad)")
        ax.grid(alpha=0.3)
        _window(ax, t, window)
        _log_error(axes[i, 2], t, [(a["e"][:, i], PROPOSED)], i)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title)
    _save(fig, path)


def ablation_figure(path, rows, title, window):
    """Bar chart of the steady-state error per joint for each ablation run (log scale);
    ``window``: the length (s) of the run's end that the error is averaged over."""
    labels = [r[0] for r in rows]
    values = np.array([r[1] for r in rows])
    n = values.shape[1]
    fig, ax = plt.subplots(figsize=(8.5, 0.45 * len(rows) + 1.8))
    y = np.arange(len(rows))
    for i in range(n):
        ax.barh(y + (i - (n - 1) / 2) * 0.38, values[:, i], height=0.36,
                label=f"joint {i + 1}")
    ax.set_yticks(y, labels, fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel(f"steady-state error, mean |e| over the last {window:g} s (rad)")
    ax.invert_yaxis()
    ax.grid(alpha=0.3, axis="x", which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    _save(fig, path)


def write_all(out: Path, runs: dict, step_time: float) -> list[str]:
    """Write fig2.png ... fig9.png and the extra figures; returns the file names."""
    p, c = runs["proposed"], runs["ntsmc"]
    lp, lc = "proposed (FTSMC + RBF)", "comparison [15] (NTSMC)"
    names = []
    for j, fig in ((0, "fig2.png"), (1, "fig3.png")):
        comparison_figure(out / fig, j, p, c, lp, lc,
                          f"Fig. {2 + j}: joint {j + 1} tracking, q(0) = [0.2, 0.2]")
        names.append(fig)
    torque_figure(out / "fig4.png", p, c, lp, lc, "Fig. 4: control torques")
    disturbance_figure(out / "fig5.png", p, "Fig. 5: composite disturbance and its estimate")
    start_figure(out / "fig6.png", runs["start_0.1_0.1"], "Fig. 6: proposed, q(0) = [0.1, 0.1]")
    start_figure(out / "fig7.png", runs["start_0.1_0"], "Fig. 7: proposed, q(0) = [0.1, 0]")
    names += ["fig4.png", "fig5.png", "fig6.png", "fig7.png"]
    window = (step_time - 0.2, step_time + 1.0)
    for j, fig in ((0, "fig8.png"), (1, "fig9.png")):
        comparison_figure(out / fig, j, runs["step_network"], runs["step_no_network"],
                          "with the network (ftsmc-rbf)", "without the network (ftsmc)",
                          f"Fig. {8 + j}: joint {j + 1}, reference step at t = {step_time:g} s",
                          window=window)
        names.append(fig)
    torque_figure(out / "fig_torque_limited.png", runs["proposed_limited"],
                  runs["ntsmc_limited"], lp, lc, "Torques with |tau| <= 50 N m")
    for j, fig in ((0, "fig_limited_joint1.png"), (1, "fig_limited_joint2.png")):
        comparison_figure(out / fig, j, runs["proposed_limited"], runs["ntsmc_limited"], lp, lc,
                          f"Joint {j + 1} tracking with |tau| <= 50 N m")
    names += ["fig_torque_limited.png", "fig_limited_joint1.png", "fig_limited_joint2.png"]
    return names
