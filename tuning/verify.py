"""Verification of tuned gains by Monte Carlo: the study engine (``ftsmc_jax.montecarlo``) runs
the same held-out scenarios, drawn from the tuning distribution with a seed no tuning stream
uses, once with the starting gains and once with the tuned ones, on the plant as tuned (the
configuration of ``gains.toml``: its integration, its torque limit).

The figures compared, each with its 95 % interval (``ftsmc_jax.stats``): failure rate (Wilson),
the worst joint's settling time at p50 and p99 (order-statistic intervals), the ISE summed over
the joints (the tuning cost's main term) as mean and p99, and the peak torque over the joints
as mean and p99. Trajectories the error control flags ``inaccurate`` are left out of the
distributions, as in every study (docs/model.md §6).
"""
from __future__ import annotations

import concurrent.futures
import csv
import os
from pathlib import Path

import numpy as np

from ftsmc_jax._machine import host_cores
from ftsmc_jax._output import write_text_atomic
from ftsmc_jax.config import to_toml
from ftsmc_jax.montecarlo import MonteCarloSpec, run_montecarlo
from ftsmc_jax.stats import describe, wilson_interval

#: the verification's scenario stream: seed + this offset (training, validation and the
#: held-out batches use offsets 0, 1_000_003 and 2_000_003)
VERIFY_SEED_OFFSET = 3_000_017

#: (report label, scenarios.csv columns, reduction over joints, statistics)
FIGURES = (("settling time, worst joint (s)", "settling_time", np.max, ("q0.5", "q0.99")),
           ("ISE, sum over joints (rad^2 s)", "ise", np.sum, ("mean", "q0.99")),
           ("peak torque, largest joint (N m)", "peak_torque", np.max, ("mean", "q0.99")))

STAT_LABELS = {"mean": "mean", "q0.5": "p50", "q0.99": "p99"}


def verification_spec(spec, config_path: Path, n: int, workers: int | None = None
                      ) -> MonteCarloSpec:
    """The Monte Carlo study of ``n`` held-out scenarios of the tuning run ``spec`` for the
    configuration at ``config_path`` (``workers``: its chunks computed at once)."""
    return MonteCarloSpec(n=n, seed=spec.seed + VERIFY_SEED_OFFSET, config=str(config_path),
                          region="ball", e0=spec.e0, de0=spec.de0, force=spec.force,
                          force_amplitude=spec.force_amplitude, plant_error=spec.plant_error,
                          torque_limit=spec.torque_limit, t_final=spec.t_final, keep=0,
                          workers=workers)


def verify(spec, configs: dict, out: Path, n: int, log=None) -> dict:
    """Run the verification study of every ``{name: configuration dict}`` in
    ``out/verify/NAME`` (resumed where a folder holds the same study); returns
    ``{name: figures}`` (``summarise``).

    The studies run at once, on threads that share the cores: each is independent of the
    others, and a study of one chunk (the default 1024 scenarios) keeps one core busy
    (ftsmc_jax.montecarlo). They differ only in gains, so they share one compiled program,
    compiled once. Results do not depend on it."""
    workers = max(1, host_cores() // max(1, len(configs)))

    def one(name, cfg):
        folder = out / "verify" / name
        # the configuration goes in beside the study once the study has claimed its folder
        # (a study refuses a folder that holds files but no study of its own)
        path = out / "verify" / f".{name}.config.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, to_toml(cfg))
        run_montecarlo(verification_spec(spec, path, n, workers), folder, log=None)
        os.replace(path, folder / "config.toml")
        return summarise(folder / "scenarios.csv")

    if log:
        log(f"  verification: {n} held-out scenarios each, {', '.join(configs)} gains")
    with concurrent.futures.ThreadPoolExecutor(max(1, min(len(configs), host_cores()))) as pool:
        futures = {name: pool.submit(one, name, cfg) for name, cfg in configs.items()}
        return {name: future.result() for name, future in futures.items()}


def _columns(path: Path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def summarise(scenarios_csv: Path) -> dict:
    """The verification figures of one study (see the module docstring)."""
    col = _columns(scenarios_csv)
    n = col["index"].size
    flagged = col["inaccurate"].astype(bool) if "inaccurate" in col else np.zeros(n, bool)
    trusted = ~flagged & ~col["diverged"].astype(bool)
    k = int(col["failed"].sum())
    out = {"n": n, "inaccurate": int(flagged.sum()),
           "failure_rate": {"value": k / n, "ci95": list(wilson_interval(k, n))}}
    for label, name, reduce, stats in FIGURES:
        joints = sorted(c for c in col if c.rsplit("_", 1)[0] == name)
        per_scenario = reduce(np.stack([col[c] for c in joints], axis=1), axis=1)[trusted]
        d = describe(per_scenario)
        out[name] = {"label": label, **{s: {"value": d.get(s), "ci95": d.get(f"{s}_ci")}
                                        for s in stats}}
    return out


def report_table(results: dict) -> str:
    """A Markdown table, one column per gain set, each figure with its 95 % interval."""
    names = list(results)
    fmt = lambda v: "-" if v is None else f"{v:.4g}"   # noqa: E731

    def cell(entry):
        lo, hi = entry["ci95"] if entry["ci95"] else (None, None)
        return f"{fmt(entry['value'])} [{fmt(lo)}, {fmt(hi)}]"

    first = results[names[0]]
    lines = ["| figure (95 % interval) | " + " | ".join(f"{n} gains" for n in names) + " |",
             "|---" * (len(names) + 1) + "|",
             "| failure rate | " + " | ".join(cell(results[n]["failure_rate"]) for n in names)
             + " |"]
    for _, name, _, stats in FIGURES:
        for s in stats:
            lines.append(f"| {first[name]['label']}, {STAT_LABELS[s]} | " + " | ".join(cell(results[n][name][s]) for n in names)
                         + " |")
    lines.append("| scenarios (flagged inaccurate) | " + " | ".join(
        f"{results[n]['n']} ({results[n]['inaccurate']})" for n in names) + " |")
    return "\n".join(lines) + "\n"
