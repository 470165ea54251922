"""The engine of a Monte Carlo study: compiled chunk evaluation sharded over local devices,
atomic chunk files, and the merge into ``scenarios.csv`` / ``summary.json``.

Results are a function of (configuration, distribution, seed, n) only: each scenario's
randomness comes from its index, each lane of the vmapped loop computes independently of the
others (verified bit for bit across batch sizes and positions), and the merge reads chunks
in index order and formats every float with ``repr``.
"""
from __future__ import annotations

import concurrent.futures
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._output import json_safe, write_npz_atomic, write_text_atomic
from .bounds import bounds_report
from .config import build_gains, build_setup
from .metrics import METRIC_NAMES
from .rollout import make_simulator
from .scenarios import ScenarioDistribution, draw_scenario
from .stats import describe, wilson_interval

DRAW_FIELDS = ("e0", "de0", "force_amplitude", "mass_error", "coriolis_error",
               "gravity_error")


MAX_LANES = 1024


def _round_up(x, m):
    return -(-x // m) * m


class StudyRunner:
    """One study in one output folder (``args`` as parsed by ``ftsmc montecarlo``)."""

    def __init__(self, cfg: dict, args):
        self.cfg = cfg
        self.setup = build_setup(cfg)
        self.n, self.seed, self.chunk = args.n, args.seed, args.chunk
        self.t_final = args.t_final
        self.keep = min(args.keep, args.n)
        self.out = Path(args.out)
        self.chunk_dir = self.out / "chunks"
        self.process_id, self.num_processes = args.process_id, args.num_processes
        d = cfg["disturbance"]
        self.dist = ScenarioDistribution(
            region=args.region, e0=args.e0, de0=args.de0, force=args.force,
            force_amplitude=tuple(args.force_amplitude), plant_error=tuple(args.plant_error),
            components=d["components"], frequency_band=tuple(d["frequency_band"]),
            steps=d["steps"], t_final=args.t_final)
        self.n_chunks = -(-self.n // self.chunk)
        self.devices = jax.local_devices()
        self.n_devices = len(self.devices)
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        # the compiled batch: a function of n only (see evaluate)
        self.lanes = min(MAX_LANES, 1 << max(0, (self.n - 1).bit_length()))
        self.already_done = sum(self._chunk_path(c).exists() for c in range(self.n_chunks))
        self._compiled = {}

    # ------------------------------------------------------------------ evaluation
    def _study_fn(self, save=False):
        sim = make_simulator(self.setup.grid, self.setup.metric_config, save=save)
        dist, seed = self.dist, self.seed

        def one(system, index):
            scenario, draw = draw_scenario(dist, system, seed, index)
            rollout = sim(system, scenario)
            return draw, (rollout.trajectory if save else rollout.metrics)

        return jax.jit(jax.vmap(one, in_axes=(None, 0)))

    def evaluate(self, indices: np.ndarray):
        """Draws and metrics (dicts of numpy arrays) of the scenarios ``indices``.

        They are computed in slices of a fixed ``lanes`` trajectories (the last one padded),
        ``n_devices`` slices at a time, one per device. The compiled shape depends on ``n``
        only, never on the chunk size or the device count: XLA CPU compiles a 4096-lane
        batch differently from a 1000- or 1024-lane one, and the results (even the random
        draws) then differ in the last bits (measured); up to 1024 lanes every lane's result
        was found independent of the batch size and of its position in the batch."""
        count = len(indices)
        group = self.lanes * self.n_devices
        size = _round_up(count, group)
        padded = np.concatenate([indices, np.full(size - count, indices[-1])]).astype(np.int32)
        fn = self._compiled.setdefault("metrics", self._study_fn())
        parts = [self._sharded_call(fn, padded[k:k + group]) for k in range(0, size, group)]
        draw, metrics = jax.tree_util.tree_map(
            lambda *a: np.concatenate([np.asarray(x) for x in a]), *parts)
        out = {"index": np.asarray(indices, np.int64)}
        for f in DRAW_FIELDS:
            out[f] = np.asarray(getattr(draw, f))[:count]
        for name in METRIC_NAMES + ("diverged",):
            out[name] = np.asarray(getattr(metrics, name))[:count]
        return out

    def _sharded_call(self, fn, indices):
        """``fn(system, indices)`` with the batch split over the local devices, one share
        per device, the outputs assembled into arrays sharded over the mesh's batch axis.

        Each device runs the single-device program on its share (dispatched from one thread
        per device, so the devices run and compile concurrently). A GSPMD- or
        shard_map-partitioned program would be shorter to write but XLA compiles it
        differently, and its results differ from one device's in the last bits; this way
        results are bit-identical for any number of devices."""
        if self.n_devices == 1:
            return fn(self.setup.system, jnp.asarray(indices))
        if "systems" not in self._compiled:
            self._compiled["systems"] = [jax.device_put(self.setup.system, d)
                                         for d in self.devices]
        systems = self._compiled["systems"]
        per = len(indices) // self.n_devices
        shares = [jax.device_put(indices[k * per:(k + 1) * per], d)
                  for k, d in enumerate(self.devices)]
        with concurrent.futures.ThreadPoolExecutor(self.n_devices) as pool:
            parts = list(pool.map(lambda k: fn(systems[k], shares[k]), range(self.n_devices)))
        sharding = NamedSharding(self.mesh, PartitionSpec("batch"))

        def assemble(*leaves):
            shape = (len(indices),) + leaves[0].shape[1:]
            return jax.make_array_from_single_device_arrays(shape, sharding, list(leaves))

        return jax.tree_util.tree_map(assemble, *parts)

    # ------------------------------------------------------------------ chunks
    def _chunk_path(self, c):
        return self.chunk_dir / f"chunk_{c:06d}.npz"

    def my_chunks(self):
        return [c for c in range(self.n_chunks) if c % self.num_processes == self.process_id]

    def run_my_chunks(self, log=None) -> int:
        for stale in self.chunk_dir.glob(".*.tmp*"):   # a write cut short by a kill
            stale.unlink(missing_ok=True)
        todo = [c for c in self.my_chunks() if not self._chunk_path(c).exists()]
        total = sum(min(self.chunk, self.n - c * self.chunk) for c in todo)
        done = 0
        for c in todo:
            indices = np.arange(c * self.chunk, min(self.n, (c + 1) * self.chunk))
            result = self.evaluate(indices)
            # atomic: a chunk file is either whole or absent
            write_npz_atomic(self._chunk_path(c), **result)
            done += len(indices)
            if log:
                log(done, total, c)
        return len(todo)

    def wait_for_all(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while True:
            missing = [c for c in range(self.n_chunks) if not self._chunk_path(c).exists()]
            if not missing:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"chunks {missing[:5]}... are missing after {timeout_s} s; "
                                   "run again with --resume to compute them here")
            time.sleep(1.0)

    def load_all(self) -> dict:
        parts = [dict(np.load(self._chunk_path(c))) for c in range(self.n_chunks)]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    # ------------------------------------------------------------------ merge
    def failed(self, data) -> np.ndarray:
        """Diverged, or not settled by the horizon (outside the settling band at the end)."""
        not_settled = np.any(data["settling_time"] >= self.t_final * (1 - 1e-9), axis=1)
        return data["diverged"].astype(bool) | not_settled

    def csv_text(self, data) -> str:
        n_joints = data["e0"].shape[1]
        cols = ["index"]
        cols += [f"e0_{j + 1}" for j in range(n_joints)]
        cols += [f"de0_{j + 1}" for j in range(n_joints)]
        cols += ["e0_norm", "force_amplitude", "mass_error", "coriolis_error", "gravity_error"]
        cols += [f"{m}_{j + 1}" for m in METRIC_NAMES for j in range(n_joints)]
        cols += ["diverged", "failed"]
        failed = self.failed(data)
        e0_norm = np.sqrt(np.sum(data["e0"] ** 2, axis=1))
        lines = [",".join(cols)]
        for i in range(data["index"].shape[0]):
            row = [str(int(data["index"][i]))]
            row += [repr(float(x)) for x in data["e0"][i]]
            row += [repr(float(x)) for x in data["de0"][i]]
            row += [repr(float(e0_norm[i]))]
            row += [repr(float(data[f][i])) for f in DRAW_FIELDS[2:]]
            row += [repr(float(x)) for m in METRIC_NAMES for x in data[m][i]]
            row += [str(int(data["diverged"][i])), str(int(failed[i]))]
            lines.append(",".join(row))
        return "\n".join(lines) + "\n"

    def summary(self, data) -> dict:
        n_joints = data["e0"].shape[1]
        failed = self.failed(data)
        ok = ~data["diverged"].astype(bool)
        k = int(failed.sum())
        kd = int((~ok).sum())
        metrics = {name: {f"joint_{j + 1}": describe(data[name][ok, j])
                          for j in range(n_joints)} for name in METRIC_NAMES}
        bounds = bounds_report(build_gains(self.cfg, jnp.float64), self.cfg["bounds"]["theta"])
        worst_settle = describe(np.max(data["settling_time"][ok], axis=1))
        return json_safe({
            "n": self.n, "seed": self.seed, "t_final": self.t_final,
            "controller": self.cfg["controller"]["kind"],
            "torque_limit": self.cfg["controller"]["torque_limit"],
            "distribution": {"region": self.dist.region, "e0": self.dist.e0,
                             "de0": self.dist.de0, "force": self.dist.force,
                             "force_amplitude": list(self.dist.force_amplitude),
                             "plant_error": list(self.dist.plant_error)},
            "failure": {"definition": "diverged, or outside the settling band at the horizon",
                        "count": k, "rate": k / self.n, "ci95": list(wilson_interval(k,
                                                                                     self.n))},
            "diverged": {"count": kd, "rate": kd / self.n,
                         "ci95": list(wilson_interval(kd, self.n))},
            "settling_time_worst_joint": worst_settle,
            "settling_time_vs_bounds": {
                "paper_T0": bounds["total"]["paper"], "paper_T3": bounds["network"]["T3"],
                "exact_T1_plus_T2": bounds["total"]["exact"],
                "measured_max": worst_settle.get("max"),
                "fraction_above_T3": float(np.mean(np.max(data["settling_time"][ok], axis=1)
                                                   > bounds["network"]["T3"]))
                if ok.any() else None},
            "metrics": metrics,
            "metric_definitions": self.setup.metric_config.__dict__,
        })

    def kept_trajectories(self) -> dict | None:
        if self.keep == 0:
            return None
        fn = self._study_fn(save=True)
        draw, traj = fn(self.setup.system, jnp.arange(self.keep, dtype=jnp.int32))
        out = {"t": np.asarray(traj.t[0])}
        for key in ("q", "q_ref", "e", "tau", "S"):
            out[key] = np.asarray(getattr(traj.outputs, key))
        return out

    def merge(self, simulation_s: float, computed_chunks: int):
        from ._output import write_json
        from .montecarlo_figures import write_figures

        data = self.load_all()
        summary = self.summary(data)
        write_text_atomic(self.out / "scenarios.csv", self.csv_text(data))
        write_text_atomic(self.out / "summary.json",
                          json.dumps(summary, indent=2, allow_nan=False) + "\n")
        kept = self.kept_trajectories()
        figures = write_figures(self.out, data, summary, kept, self.failed(data))
        steps = self.setup.grid.n_steps
        write_json(self.out / "run_info.json", {
            "devices": [str(d) for d in self.devices], "processes": self.num_processes,
            "simulation_s_this_process": simulation_s,
            "chunks_computed_this_process": computed_chunks,
            "steps_per_scenario": steps,
            "traj_steps_per_s": (computed_chunks and
                                 min(self.n, computed_chunks * self.chunk) * steps
                                 / max(simulation_s, 1e-9)),
            "figures": figures, "jax_version": jax.__version__})

