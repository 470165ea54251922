"""Run many differently configured simulations with as few compilations as possible.

Configurations that differ only in array values (gains, initial state, reference, force
amplitude, RBF centres, ...) share one compiled ``jit(vmap(run))`` over stacked systems and
scenarios; a new compilation is needed only where the static structure differs (controller
kind, torque limit on/off, ``e''`` source, grid, precision, shapes).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
import time

import jax
import numpy as np

from ._pytree import tree_stack
from .builders import Setup, build_setup, compiled_structure
from .closed_loop import Outputs
from .simulator import simulator
from .xla_options import jit

#: the signals of a saved trajectory: every field of ``Outputs``
SIGNALS = tuple(f.name for f in dataclasses.fields(Outputs))


@dataclasses.dataclass
class RunResult:
    """One finished run: its setup, in-loop metrics (numpy, per joint), if saved the sampled
    signals ``trajectory`` (dict of numpy arrays, ``t`` (N,) and each signal (N, n)), and
    under error control how it was integrated (``steps``: accepted, rejected, stalled,
    inaccurate; None on the fixed grid)."""

    name: str
    setup: Setup
    metrics: dict
    trajectory: dict | None
    steps: dict | None = None


def group_runs(configs: dict) -> list[list[tuple[str, Setup]]]:
    """Setups of ``configs`` (name -> resolved config) grouped by compiled structure, the
    largest group first."""
    groups: dict = {}
    for name, cfg in configs.items():
        setup = build_setup(cfg)
        groups.setdefault(compiled_structure(setup), []).append((name, setup))
    return sorted(groups.values(), key=len, reverse=True)


def _run_group(members, save, on_progress):
    setups = [s for _, s in members]
    system = tree_stack([s.system for s in setups])
    scenario = tree_stack([s.scenario for s in setups])
    first = setups[0]
    sim = simulator(first, save=save, progress=on_progress, progress_updates=20)
    result = jax.block_until_ready(jit(jax.vmap(sim))(system, scenario))
    out = []
    for b, (name, setup) in enumerate(members):
        metrics = {f.name: np.asarray(getattr(result.metrics, f.name)[b])
                   for f in dataclasses.fields(result.metrics)}
        traj = None
        if save:
            traj = {"t": np.asarray(result.trajectory.t[b])}
            for key in SIGNALS:
                traj[key] = np.asarray(getattr(result.trajectory.outputs, key)[b])
        steps = None
        if result.steps is not None:
            steps = {k: np.asarray(getattr(result.steps, k)[b]).item()
                     for k in ("accepted", "rejected", "stalled", "inaccurate")}
        out.append(RunResult(name, setup, metrics, traj, steps))
    return out


def simulate_many(configs: dict, *, save: bool = True, workers: int = 2, log=None
                  ) -> dict[str, RunResult]:
    """Simulate every configuration (name -> resolved config); returns name -> RunResult.

    Groups run on ``workers`` threads (XLA releases the GIL, so two groups use two cores).
    ``log(text)`` receives one line per group started and finished, and progress lines.
    """
    groups = group_runs(configs)
    log = log or (lambda text: None)
    lock = threading.Lock()
    done_cells = [0] * len(groups)
    # Work of a group ~ cells x trajectories (what the progress lines count).
    total_cells = [g[0][1].grid.n_cells * len(g) for g in groups]
    start = time.perf_counter()

    reported = [0]

    def progress_for(i):
        def progress(cell):
            with lock:
                done_cells[i] = int(cell) * len(groups[i])
                percent = int(100 * sum(done_cells) / sum(total_cells))
                if percent >= reported[0] + 10:   # one line per 10 % of all the work
                    reported[0] = percent - percent % 10
                    log(f"  {reported[0]:3d} % simulated, "
                        f"{time.perf_counter() - start:4.0f} s elapsed")
        return progress

    def job(i, members):
        names = ", ".join(n for n, _ in members)
        kind = members[0][1].config["controller"]["kind"]
        log(f"[group {i + 1}/{len(groups)}] {kind}: {names}")
        t0 = time.perf_counter()
        res = _run_group(members, save, progress_for(i))
        with lock:
            done_cells[i] = total_cells[i]
        log(f"[group {i + 1}/{len(groups)}] done in {time.perf_counter() - t0:.0f} s")
        return res

    results: dict[str, RunResult] = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = [pool.submit(job, i, g) for i, g in enumerate(groups)]
        for fut in futures:
            for r in fut.result():
                results[r.name] = r
    return {name: results[name] for name in configs}
