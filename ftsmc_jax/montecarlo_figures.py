"""Figures of a Monte Carlo study: distributions (histogram and empirical CDF) of settling
time, steady-state error and peak torque; settling time against the initial error; a few
kept trajectories."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .plots import FIGURES_LOCK  # noqa: E402

PANELS = (("settling_time", "settling time (s)", False),
          ("steady_state_error", "steady-state error (rad)", True),
          ("peak_torque", "peak |torque| (N m)", True))


def _finite(x):
    return x[np.isfinite(x)]


def distributions_figure(path, data, ok):
    n_joints = data["e0"].shape[1]
    fig, axes = plt.subplots(len(PANELS), 2, figsize=(11, 3.2 * len(PANELS)))
    for row, (key, label, log) in enumerate(PANELS):
        for j in range(n_joints):
            x = _finite(data[key][ok, j])
            if x.size == 0:
                continue
            if log:
                x = np.maximum(x, 1e-300)
                bins = np.logspace(np.log10(x.min()), np.log10(max(x.max(), x.min() * 1.01)),
                                   40)
            else:
                bins = 40
            axes[row, 0].hist(x, bins=bins, alpha=0.55, label=f"joint {j + 1}")
            xs = np.sort(x)
            axes[row, 1].step(xs, np.arange(1, xs.size + 1) / xs.size, where="post",
                              label=f"joint {j + 1}")
        for ax in axes[row]:
            ax.set_xlabel(label)
            if log:
                ax.set_xscale("log")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[row, 0].set_ylabel("scenarios")
        axes[row, 1].set_ylabel("empirical CDF")
    fig.suptitle(f"Distributions over {int(ok.sum())} scenarios (diverged excluded)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def settling_figure(path, data, summary, ok, failed):
    e0 = np.sqrt(np.sum(data["e0"] ** 2, axis=1))
    worst = np.max(data["settling_time"], axis=1)
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ax.scatter(e0[ok & ~failed], worst[ok & ~failed], s=6, alpha=0.5, label="settled")
    if np.any(ok & failed):
        ax.scatter(e0[ok & failed], worst[ok & failed], s=10, marker="x", color="tab:red",
                   label="not settled by the horizon")
    b = summary["settling_time_vs_bounds"]
    for value, style, label in ((b["paper_T3"], "--", "paper T3"),
                                (b["paper_T0"], ":", "paper T0"),
                                (b["exact_T1_plus_T2"], "-.", "exact max(T1* + T2*)")):
        ax.axhline(value, ls=style, color="k", lw=1.0, label=f"{label} = {value:.3f} s")
    ax.set_xlabel("initial error norm |e(0)| (rad)")
    ax.set_ylabel("settling time, worst joint (s)")
    ax.set_title("Settling time against the initial error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def trajectories_figure(path, kept):
    n_joints = kept["e"].shape[2]
    fig, axes = plt.subplots(1, n_joints, figsize=(5.5 * n_joints, 3.8), squeeze=False)
    for j in range(n_joints):
        ax = axes[0, j]
        for k in range(kept["e"].shape[0]):
            ax.plot(kept["t"], kept["e"][k, :, j], lw=1.0, label=f"scenario {k}")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"tracking error $e_{j + 1}$ (rad)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("First scenarios of the study")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(out: Path, data, summary, kept, failed) -> list[str]:
    ok = ~data["diverged"].astype(bool)
    names = ["distributions.png", "settling_vs_e0.png"]
    with FIGURES_LOCK:   # studies may run at once on threads (tuning/verify.py)
        distributions_figure(out / names[0], data, ok)
        settling_figure(out / names[1], data, summary, ok, failed)
        if kept is not None:
            trajectories_figure(out / "trajectories.png", kept)
            names.append("trajectories.png")
    return names
