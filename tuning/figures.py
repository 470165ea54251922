"""Figures of a tuning run: loss curve, gains over the iterations, tracking before and after
on a held-out scenario."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def write_figures(out: Path, history, traces, g_start, g_tuned) -> list[str]:
    steps = np.array([r["step"] for r in history])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(steps, [r["loss"] for r in history], "o-", ms=3, label="training batch")
    val = [(r["step"], r["val_loss"]) for r in history if r["val_loss"] is not None]
    if val:
        ax.semilogy(*zip(*val), "s--", ms=5, label="validation set")
    ax.set_xlabel("step")
    ax.set_ylabel("cost (sum of ISE, rad^2 s, + weighted terms)")
    ax.set_title("Tuning loss")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=110)
    plt.close(fig)

    names = [k for k in history[0] if k not in ("step", "loss", "grad_norm", "bound",
                                                 "val_loss")]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4))
    for k in names:
        v = np.array([r[k] for r in history])
        (a1 if k.startswith("k") else a2).plot(steps, v / v[0], label=k)
    a1.set_ylabel("gain / initial gain")
    a1.set_yscale("log")
    a2.set_ylabel("exponent / initial exponent")
    a2.plot(steps, np.array([r["bound"] for r in history]) / history[0]["bound"], "k--",
            label="bound / initial bound")
    for a in (a1, a2):
        a.set_xlabel("step")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7, ncol=2)
    fig.suptitle("Gains over the iterations (every iterate feasible)")
    fig.tight_layout()
    fig.savefig(out / "gains.png", dpi=110)
    plt.close(fig)

    n = traces["initial"]["e"].shape[1]
    fig, axes = plt.subplots(2, n, figsize=(5.5 * n, 6), squeeze=False, sharex=True)
    for name, style in (("initial", dict(color="black", ls="-.")),
                        ("tuned", dict(color="tab:red"))):
        tr = traces[name]
        for j in range(n):
            axes[0, j].plot(tr["t"], tr["e"][:, j], lw=1.0, label=f"{name} gains", **style)
            axes[1, j].plot(tr["t"], tr["tau"][:, j], lw=1.0, label=f"{name} gains", **style)
    for j in range(n):
        axes[0, j].set_ylabel(f"tracking error $e_{j + 1}$ (rad)")
        axes[1, j].set_ylabel(rf"torque $\tau_{j + 1}$ (N m)")
        axes[1, j].set_xlabel("time (s)")
        for a in axes[:, j]:
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
    fig.suptitle("Held-out scenario: before and after tuning")
    fig.tight_layout()
    fig.savefig(out / "tracking.png", dpi=110)
    plt.close(fig)
    return ["loss.png", "gains.png", "tracking.png"]


def write_comparison_figure(out: Path, curves: dict, initial: float, risk: str) -> str:
    """``cost_vs_time.png``: every method's held-out cost against wall time and against
    simulated trajectory-seconds (one curve per method, the starting gains' cost dotted)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, key, label in ((axes[0], "wall_time_s", "wall time (s, compilation included)"),
                           (axes[1], "trajectory_seconds", "simulated trajectory-seconds")):
        for name, points in curves.items():
            ax.plot([p[key] for p in points], [p["held_out_cost"] for p in points], "o-",
                    ms=4, label=name.replace("_", " "))
        ax.axhline(initial, color="0.5", ls=":", label="initial gains")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_yscale("log")
    axes[0].set_ylabel(f"held-out cost ({risk})")
    axes[0].legend()
    fig.suptitle("Held-out cost of each method's answer so far")
    fig.tight_layout()
    fig.savefig(out / "cost_vs_time.png", dpi=110)
    plt.close(fig)
    return "cost_vs_time.png"
