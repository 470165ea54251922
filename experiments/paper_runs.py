"""The simulations behind ``ftsmc reproduce``: Section 5 of the paper plus the ablations of the
choices we had to make (docs/model.md §8), each a named list of configuration overrides on the
defaults.

Runs that differ only in array values share one compiled batch (see ``ftsmc_jax.many_runs``).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from ftsmc_jax.closed_loop import Outputs
from ftsmc_jax.many_runs import SIGNALS
from ftsmc_jax.metrics import MetricConfig, metrics_from_samples


@dataclasses.dataclass(frozen=True)
class PaperRun:
    name: str
    label: str
    overrides: tuple[str, ...] = ()


STEP = ("reference.kind=step",)
LIMIT = ("controller.torque_limit=50.0",)

RUNS = (
    PaperRun("proposed", "proposed (ftsmc-rbf), q(0) = [0.2, 0.2]"),
    PaperRun("ntsmc", "comparison [15] (ntsmc), q(0) = [0.2, 0.2]", ("controller.kind=ntsmc",)),
    PaperRun("start_0.1_0.1", "proposed, q(0) = [0.1, 0.1]", ("initial.q=[0.1, 0.1]",)),
    PaperRun("start_0.1_0", "proposed, q(0) = [0.1, 0]", ("initial.q=[0.1, 0.0]",)),
    PaperRun("step_network", "step experiment, with the network (ftsmc-rbf)", STEP),
    PaperRun("step_no_network", "step experiment, without the network (ftsmc)",
             STEP + ("controller.kind=ftsmc",)),
    PaperRun("no_network", "the proposed law without the network (ftsmc)",
             ("controller.kind=ftsmc",)),
    PaperRun("proposed_limited", "proposed, |tau| <= 50 N m", LIMIT),
    PaperRun("ntsmc_limited", "comparison [15], |tau| <= 50 N m",
             LIMIT + ("controller.kind=ntsmc",)),
    # Ablations of the choices the paper leaves open (docs/model.md §8).
    PaperRun("force_0", "external force off (A = 0)", ("disturbance.amplitude=0.0",)),
    PaperRun("force_1", "external force doubled (A = 1 N)", ("disturbance.amplitude=1.0",)),
    PaperRun("centres_narrow", "RBF centres on [-0.5, 0.5]", ("rbf.centers=[-0.5, 0.5]",)),
    PaperRun("centres_wide", "RBF centres on [-3, 3]", ("rbf.centers=[-3.0, 3.0]",)),
    PaperRun("no_leakage", "adaptive law without leakage (sigma = 0)", ("rbf.sigma=0.0",)),
    PaperRun("commanded_acc", "network fed the commanded e'' (v) instead of the filtered one",
             ("rbf.acceleration=commanded",)),
    PaperRun("ntsmc_K100", "comparison [15] with K = 100 (twice the default)",
             ("controller.kind=ntsmc", "ntsmc.K=[100.0, 100.0]")),
)


def run_configs(resolve, extra_overrides=()) -> dict:
    """name -> resolved configuration; ``resolve(overrides)`` resolves one override list, and
    ``extra_overrides`` (from the command line) apply to every run, before each run's own."""
    return {r.name: resolve(list(extra_overrides) + list(r.overrides)) for r in RUNS}


# ----------------------------------------------------------------------------- metrics
def sampled_metrics(metric_config: MetricConfig, traj: dict) -> dict:
    """The metric definitions of ``ftsmc_jax.metrics`` applied to a saved trajectory
    (``trajectory.npz`` arrays): what Table 1 reports, so that it can be recomputed from the
    files alone."""
    outputs = Outputs(**{k: jnp.asarray(traj[k]) for k in SIGNALS})
    m = metrics_from_samples(metric_config, jnp.asarray(traj["t"]), outputs)
    return {f.name: np.asarray(getattr(m, f.name)) for f in dataclasses.fields(m)}


def step_response(traj: dict, step_time: float, step_size, band_fraction=0.02) -> dict:
    """After a reference step at ``step_time``: the peak |e| per joint, and the recovery time
    (from the step to the last sample with |e| above ``band_fraction`` of the step size)."""
    t, e = traj["t"], traj["e"]
    after = t >= step_time
    abs_e = np.abs(e[after])
    band = band_fraction * np.abs(np.asarray(step_size, float))
    peak = abs_e.max(axis=0)
    recovery = []
    for i in range(e.shape[1]):
        outside = np.nonzero(abs_e[:, i] > band[i])[0]
        recovery.append(float(t[after][outside[-1] + 1] - step_time
                              if outside.size and outside[-1] + 1 < abs_e.shape[0]
                              else (0.0 if not outside.size else np.inf)))
    return {"peak_error": peak.tolist(), "recovery_time": recovery,
            "band": band.tolist()}


def estimate_quality(traj: dict, t_from: float) -> dict:
    """How well the network output tracks the true composite disturbance after ``t_from``:
    RMS of the estimation error and of the disturbance itself, per joint."""
    sel = traj["t"] >= t_from
    w, w_hat = traj["disturbance"][sel], traj["disturbance_estimate"][sel]
    rms_err = np.sqrt(np.mean((w - w_hat) ** 2, axis=0))
    rms_w = np.sqrt(np.mean(w**2, axis=0))
    return {"rms_error": rms_err.tolist(), "rms_disturbance": rms_w.tolist(),
            "relative_error": (rms_err / rms_w).tolist()}


def sign_reversals(tau: np.ndarray, t: np.ndarray, t_from: float) -> list[int]:
    """Number of sign changes of each torque after ``t_from`` (the paper's "no back-and-forth
    crossing")."""
    x = tau[t >= t_from]
    s = np.sign(x)
    return [int(np.sum(s[1:, i] * s[:-1, i] < 0)) for i in range(x.shape[1])]
