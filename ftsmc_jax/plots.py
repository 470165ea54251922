"""Figures in the paper's style: tracking and error per joint, torques, disturbance vs estimate.

Matplotlib with the Agg backend (no display needed); every axis is labelled with its unit.
"""
from __future__ import annotations

import threading
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: held while a figure is drawn and written by code that may run on several threads (the
#: tuner's verification studies run at once): matplotlib's state (pyplot, the mathtext
#: parser) is not thread-safe (measured: two studies writing their figures at once failed in
#: the mathtext parser, now and then)
FIGURES_LOCK = threading.Lock()


def _zoom_inset(ax, t, ys, styles, t_zoom):
    """An inset on the first ``t_zoom`` seconds, where the fixed-time transient happens."""
    sel = t <= t_zoom
    ins = ax.inset_axes([0.55, 0.45, 0.42, 0.5])
    for y, st in zip(ys, styles):
        ins.plot(t[sel], y[sel], **st)
    ins.set_xlim(0, t_zoom)
    ins.tick_params(labelsize=7)
    ins.grid(alpha=0.3)
    return ins


def tracking_figure(t, q, q_ref, path, title="", t_zoom=1.0):
    n = q.shape[1]
    fig, axes = plt.subplots(2, n, figsize=(5.5 * n, 6.5), squeeze=False, sharex=True)
    for i in range(n):
        ax = axes[0, i]
        ax.plot(t, q_ref[:, i], "k--", lw=1.2, label=r"reference $q_d$")
        ax.plot(t, q[:, i], "r", lw=1.0, label=r"joint angle $q$")
        ax.set_ylabel(f"joint {i + 1} angle (rad)")
        ax.set_title(f"Joint {i + 1}: trajectory tracking")
        ax.legend(loc="lower left", fontsize=8)
        ax.grid(alpha=0.3)
        e = q[:, i] - q_ref[:, i]
        ax = axes[1, i]
        ax.plot(t, e, "b", lw=1.0)
        ax.set_ylabel(f"tracking error $e_{i + 1}$ (rad)")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        if t[-1] > 2 * t_zoom:
            _zoom_inset(ax, t, [e], [dict(color="b", lw=1.0)], t_zoom)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def torque_figure(t, tau, path, title=""):
    n = tau.shape[1]
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 3.8), squeeze=False)
    for i in range(n):
        ax = axes[0, i]
        ax.plot(t, tau[:, i], "r", lw=1.0)
        peak = np.nanmax(np.abs(tau[:, i]))
        # The unlimited law peaks near 3e6 N m at t = 0: a symmetric log axis keeps both that
        # spike and the N m-scale steady torque readable.
        if peak > 1e3:
            ax.set_yscale("symlog", linthresh=10.0)
        ax.set_xscale("symlog", linthresh=1e-2) if t[-1] > 1 else None
        ax.set_xlabel("time (s)")
        ax.set_ylabel(rf"control torque $\tau_{i + 1}$ (N m)")
        ax.set_title(f"Joint {i + 1}: control input (peak {peak:.3g} N m)")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def disturbance_figure(t, w, w_hat, path, title=""):
    n = w.shape[1]
    fig, axes = plt.subplots(1, n, figsize=(5.5 * n, 3.8), squeeze=False)
    for i in range(n):
        ax = axes[0, i]
        ax.plot(t, w[:, i], "k", lw=1.0, label=r"true composite disturbance $\varpi$")
        ax.plot(t, w_hat[:, i], "r--", lw=1.0, label=r"network estimate $\hat W^T \psi$")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"joint {i + 1} disturbance (N m)")
        ax.set_title(f"Joint {i + 1}: composite disturbance and estimate")
        # Clip the first instants (huge model-error term from the 3e6 N m torque spike).
        tail = w[t >= min(0.5, t[-1] / 2), i]
        if tail.size and np.all(np.isfinite(tail)):
            span = max(np.max(np.abs(tail)), 1e-9)
            ax.set_ylim(-2.0 * span, 2.0 * span)
        ax.legend(loc="lower left", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def surface_figure(t, S, path, title=""):
    n = S.shape[1]
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for i in range(n):
        ax.semilogy(t, np.abs(S[:, i]) + 1e-300, lw=1.0, label=f"joint {i + 1}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"sliding variable $|S|$ (rad/s)")
    ax.set_title("Sliding variable")
    ax.set_ylim(bottom=max(1e-12, np.nanmin(np.abs(S[S != 0])) if np.any(S != 0) else 1e-12))
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def simulation_figures(traj: dict, out_dir, title="") -> list[str]:
    """Write the standard figures of one run; returns the file names."""
    out = Path(out_dir)
    t = traj["t"]
    tracking_figure(t, traj["q"], traj["q_ref"], out / "tracking.png", title)
    torque_figure(t, traj["tau"], out / "torque.png", title)
    disturbance_figure(t, traj["disturbance"], traj["disturbance_estimate"],
                       out / "disturbance.png", title)
    surface_figure(t, traj["S"], out / "surface.png", title)
    return ["tracking.png", "torque.png", "disturbance.png", "surface.png"]
