"""A Monte Carlo robustness study over random scenarios, streamed in chunks:
``run_montecarlo(MonteCarloSpec(n=...), out_dir)`` (what ``ftsmc montecarlo`` runs).

Scenario ``i`` draws its initial error, force and plant errors from ``fold_in(seed, i)``
(``ftsmc_jax.scenarios``); chunks of scenarios run through the metrics-only loop, sharded over
the local devices, and each finished chunk is written atomically to ``DIR/chunks/``. Killed at
any moment, a resumed run computes only the missing chunks; the merge then writes
``scenarios.csv`` and ``summary.json``, byte for byte what an uninterrupted run writes, plus
figures and ``run_info.json`` (timings and devices: the only file that differs between runs).

Several processes (``num_processes=P, process_id=I``, optionally under
``jax.distributed.initialize`` with a ``coordinator`` HOST:PORT) each take the chunks
``c % P == I`` of the same output folder; process 0 waits for all of them and merges.

Within a process, ``workers`` chunks are computed at once, one Python thread each (default:
one per core and device). XLA runs an error-controlled slice on one core (its lane queue is
a loop over 64 lanes, too small to split), so a second chunk in flight is what keeps the
second core busy: measured on this project's 2-core machine, 1.9-2.3x (BENCHMARKS.md,
optimisation log). The program of the figures' full trajectories (the first ``keep``
scenarios) depends on no chunk, so process 0 compiles it on one more thread while the slice
program compiles, instead of after the last chunk.

Results are a function of (configuration, distribution, seed, n) only, never of the chunk
size, the device count, the number of workers or the number of processes: each scenario's
randomness comes from its index, and each scenario is computed in a fixed lane of a fixed,
index-aligned slice (see :meth:`StudyRunner.evaluate`); the merge reads chunks in index order
and formats every float with ``repr``.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import study
from ._machine import format_bytes, host_cores, memory_bytes
from ._output import json_safe, write_npz_atomic, write_text_atomic
from ._process_cache import ProcessCache
from .bounds import bounds_report
from .builders import build_gains, build_setup, check_batch_fits, compiled_structure
from .config import ConfigError
from .closed_loop import Outputs
from .forces import FAMILIES
from .metrics import METRIC_NAMES
from .lane_queue import per_lane, queue_runner, rerun_where
from .simulator import adaptive_pieces, is_adaptive, simulator, stiff_fallback, stiff_remedy
from .scenarios import REGIONS, ScenarioDistribution, draw_scenario
from .schema import montecarlo_rtol, trajectory_bytes
from .stats import at_horizon, describe, describe_censored, wilson_interval
from .xla_options import jit

DRAW_FIELDS = ("e0", "de0", "force_amplitude", "mass_error", "coriolis_error",
               "gravity_error")
MANIFEST = "manifest.json"

# The widest slice of scenarios one compiled call evaluates. Up to 1024 lanes every lane's
# result was found independent of the batch size; a 4096-lane batch compiles differently.
MAX_LANES = 1024
# Under error control a slice's scenarios stream through this many lanes
# (``ftsmc_jax.lane_queue``): measured on 1024 scenarios x 0.25 s, against all 1024 lanes at
# once, 256 lanes 1.73x, 128 1.95x, 64 2.09x, 32 1.91x, 16 1.56x faster.
QUEUE_LANES = 64
# The study's own defaults under the file and the overrides: its tolerance (per precision).
MONTECARLO_BASE = {"simulation": {"rtol": montecarlo_rtol}}
# What the size check assumes: a float in scenarios.csv as ``repr`` text and a comma (about
# 25 bytes), and in memory or in a chunk file as 8 bytes.
TEXT_BYTES_PER_VALUE = 25
ARRAY_BYTES_PER_VALUE = 8


@dataclasses.dataclass(frozen=True, kw_only=True)
class MonteCarloSpec(study.ConfiguredSpec):
    """Everything a Monte Carlo study is run with (field names = the ``ftsmc montecarlo``
    options); the defaults are the command line's."""

    n: int                                   # number of scenarios
    seed: int = 0                            # study seed
    chunk: int = 1024                        # scenarios per chunk file
    resume: bool = False                     # continue a killed run in the output folder
    region: str = "ball"                     # initial error region: ball | box
    e0: float = 0.5                          # initial error radius, rad
    de0: float = 0.5                         # initial error-rate radius, rad/s
    force: str = "multisine"                 # force family (ftsmc_jax.forces.FAMILIES)
    force_amplitude: tuple[float, float] = (0.0, 1.0)   # force amplitude range, N
    plant_error: tuple[float, float] = (0.0, 0.4)       # range of each model-error fraction
    torque_limit: float | None = None        # N m; None: the configuration's (0 = none)
    t_final: float = 2.0                     # horizon, s
    keep: int = 4                            # full trajectories kept for the figures
    num_processes: int = 1
    process_id: int = 0
    workers: int | None = None               # chunks computed at once; None: one per core
    coordinator: str | None = None           # HOST:PORT for jax.distributed.initialize
    wait: float = 3600.0                     # process 0: seconds to wait for the others

    def check(self) -> None:
        """One-line :class:`ConfigError` naming the first bad option."""
        study.check_int(self.n, "n", minimum=1)
        study.check_int(self.chunk, "chunk", minimum=1)
        study.check_int(self.seed, "seed", minimum=0, maximum=study.SEED_MAX)
        study.check_choice(self.region, "region", REGIONS, "region")
        study.check_choice(self.force, "force", FAMILIES, "force family")
        study.check_number(self.e0, "e0", at_least=0)
        study.check_number(self.de0, "de0", at_least=0)
        study.check_range(self.force_amplitude, "force_amplitude", at_least=0)
        study.check_range(self.plant_error, "plant_error", above=-1,
                          what=" (the true mass must stay positive)")
        if self.torque_limit is not None:
            study.check_number(self.torque_limit, "torque_limit", at_least=0)
        study.check_number(self.t_final, "t_final", above=0)
        study.check_int(self.keep, "keep", minimum=0)
        study.check_int(self.num_processes, "num_processes", minimum=1)
        study.check_int(self.process_id, "process_id", minimum=0,
                        maximum=self.num_processes - 1)
        study.check_number(self.wait, "wait", at_least=0)
        if self.workers is not None:
            study.check_int(self.workers, "workers", minimum=1)
        if self.coordinator is not None:
            host, _, port = self.coordinator.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                study.fail("coordinator", f"must be HOST:PORT, got {self.coordinator!r}")

    def resolve(self) -> dict:
        """The study's configuration: the base with its horizon and torque limit."""
        values = {"simulation.t_final": self.t_final}
        if self.torque_limit is not None:
            values["controller.torque_limit"] = self.torque_limit
        return self.source.resolve(values=values, base=MONTECARLO_BASE)

    def distribution(self, cfg: dict) -> ScenarioDistribution:
        return ScenarioDistribution.from_config(
            cfg, region=self.region, e0=self.e0, de0=self.de0, force=self.force,
            force_amplitude=self.force_amplitude, plant_error=self.plant_error)

    def manifest(self, cfg: dict) -> dict:
        """Everything that determines the results (compared when a run is resumed)."""
        return {"n": self.n, "seed": self.seed, "chunk": self.chunk,
                "num_processes": self.num_processes, "region": self.region,
                "e0": self.e0, "de0": self.de0, "force": self.force,
                "force_amplitude": list(self.force_amplitude),
                "plant_error": list(self.plant_error), "t_final": self.t_final,
                "keep": self.keep, "config": cfg}


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """What a study wrote: ``out_dir`` with ``scenarios.csv`` and ``summary.json`` (the summary
    and failure rate are None on a process other than 0, which only computes chunks)."""

    out_dir: Path
    n: int
    chunks_computed: int
    failure_rate: float | None
    summary: dict | None


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_montecarlo(spec: MonteCarloSpec, out_dir, log=_stderr) -> MonteCarloResult:
    """Run (or resume) the study ``spec`` in ``out_dir``. Bad options, a folder that holds a
    different study, or a scenario table that cannot fit this machine raise a one-line
    :class:`ConfigError` before anything is computed or written. ``log`` gets progress lines
    (None: quiet)."""
    spec.check()
    cfg = spec.resolve()
    check_fits(spec.n, len(cfg["arm"]["masses"]), out_dir)
    check_kept_fit(min(spec.keep, spec.n), cfg)
    # the lanes in flight: a queue's per chunk under error control, a whole slice on the grid
    at_once = (lane_count(spec.n) if cfg["simulation"]["method"] == "rk4" else QUEUE_LANES)
    check_batch_fits(cfg, at_once * (spec.workers or host_cores()), "rbf.nodes")
    study.prepare_output(out_dir, spec.manifest(cfg), resume=spec.resume,
                         manifest_path=Path(out_dir) / "chunks" / MANIFEST,
                         what="Monte Carlo run", shared=spec.num_processes > 1)
    if spec.coordinator:
        jax.distributed.initialize(coordinator_address=spec.coordinator,
                                   num_processes=spec.num_processes,
                                   process_id=spec.process_id)
    study.enable_precision()
    log = log or (lambda line: None)
    runner = StudyRunner(cfg, spec, out_dir)
    # The merge's kept trajectories need no chunk: their program compiles on the core that
    # the slice program's compilation leaves idle (BENCHMARKS.md, optimisation log 51).
    side = kept_program = None
    if spec.process_id == 0 and runner.keep:
        side = concurrent.futures.ThreadPoolExecutor(1)
        kept_program = side.submit(runner.kept_program)
    start = time.perf_counter()
    try:
        computed = runner.run_my_chunks(progress=_progress_printer(runner, log))
    finally:
        if side is not None:
            side.shutdown(wait=False)
    sim_s = time.perf_counter() - start
    if spec.process_id != 0:
        log(f"ftsmc montecarlo: process {spec.process_id} wrote {computed} chunks in "
            f"{sim_s:.0f} s; process 0 merges")
        return MonteCarloResult(Path(out_dir), spec.n, computed, None, None)
    runner.wait_for_all(spec.wait)
    summary = runner.merge(sim_s, computed, kept_program.result() if kept_program else None)
    log(f"ftsmc montecarlo: wrote {out_dir}/scenarios.csv, summary.json and figures "
        f"({spec.n} scenarios)")
    remedy = summary.get("integration", {}).get("remedy")
    if remedy:
        log(f"ftsmc montecarlo: {remedy}")
    return MonteCarloResult(Path(out_dir), spec.n, computed, summary["failure"]["rate"],
                            summary)


# ----------------------------------------------------------------------------- size check
#: columns of an error-controlled study (``simulation.method`` other than rk4)
#: (column, StepStatistics field); every column is an integer count or flag but the norm
STEP_FIELDS = (("accepted_steps", "accepted"), ("rejected_steps", "rejected"),
               ("max_error_norm", "max_error_norm"), ("stalled", "stalled"),
               ("inaccurate", "inaccurate"), ("stiff_rerun", "stiff_rerun"))


def csv_columns(n_joints: int, adaptive: bool = False) -> list[str]:
    """The columns of ``scenarios.csv`` (with the step statistics of error control)."""
    cols = ["index"]
    cols += [f"e0_{j + 1}" for j in range(n_joints)]
    cols += [f"de0_{j + 1}" for j in range(n_joints)]
    cols += ["e0_norm", "force_amplitude", "mass_error", "coriolis_error", "gravity_error"]
    cols += [f"{m}_{j + 1}" for m in METRIC_NAMES for j in range(n_joints)]
    cols += [column for column, _ in STEP_FIELDS] if adaptive else []
    cols += ["diverged", "failed"]
    return cols


def check_fits(n: int, n_joints: int, out_dir, option: str = "--n") -> None:
    """Refuse (one-line :class:`ConfigError` naming ``option``) a study whose scenario table
    cannot fit this machine: the merge holds every chunk's arrays and the text of
    ``scenarios.csv`` (twice: its lines and the joined file) in memory, and the disk keeps
    the chunk files and the table."""
    values = n * len(csv_columns(n_joints))
    text = values * TEXT_BYTES_PER_VALUE
    arrays = values * ARRAY_BYTES_PER_VALUE
    memory_needed, disk_needed = arrays + 2 * text, arrays + text
    memory = memory_bytes()
    parent = Path(out_dir).absolute()
    while not parent.exists():
        parent = parent.parent
    disk = shutil.disk_usage(parent).free
    if memory_needed > memory or disk_needed > disk:
        raise ConfigError(
            f"{option} {n}: the scenario table ({format_bytes(text)} of scenarios.csv, "
            f"{format_bytes(arrays)} of arrays) cannot fit this machine: the merge needs about "
            f"{format_bytes(memory_needed)} of memory ({format_bytes(memory)} here) and "
            f"{format_bytes(disk_needed)} of disk ({format_bytes(disk)} free at {parent})")


def check_kept_fit(keep: int, cfg: dict) -> None:
    """Refuse (one-line :class:`ConfigError` naming ``--keep``) kept trajectories that cannot
    fit in memory together: the merge simulates and holds them at once, after every chunk is
    computed (measured: 20,000 of them killed the process there, the study's outputs
    half-written)."""
    _, one = trajectory_bytes(cfg)
    if keep * one > memory_bytes():
        raise ConfigError(
            f"--keep {keep}: the kept trajectories need about {format_bytes(keep * one)} of "
            f"memory ({format_bytes(one)} each), more than this machine's "
            f"{format_bytes(memory_bytes())}; keep fewer or sample them less often "
            "(simulation.save_every)")


# ----------------------------------------------------------------------------- the engine
def lane_count(n: int, max_lanes: int = MAX_LANES) -> int:
    """The width of a slice: the next power of two >= n, at most ``max_lanes`` (a function
    of n only, so every chunking compiles the same program)."""
    return min(max_lanes, 1 << max(0, (n - 1).bit_length()))


def slice_indices(w: int, lanes: int, n: int) -> np.ndarray:
    """The scenario indices evaluated by slice ``w``: ``w * lanes ...`` in lane order, the
    lanes past the last scenario filled with ``n - 1`` (their results are discarded; under
    error control they are not computed at all: :func:`scenarios_in_slice`)."""
    return np.minimum(np.arange(w * lanes, (w + 1) * lanes), n - 1).astype(np.int32)


def scenarios_in_slice(indices):
    """How many entries of a slice's :func:`slice_indices` are the study's scenarios: those
    up to the first ``n - 1`` (traced, read from the slice itself, so that one program
    serves studies of every ``n``). The lanes after it are padding: under error control the
    queue leaves them out, so a study of 10,000 scenarios does not integrate the last
    1,024-lane slice's 240 copies of its last scenario."""
    return jnp.argmax(indices).astype(jnp.int32) + 1


#: Slice programs built in this process, by everything they are made of: the setup's compiled
#: structure (``builders.compiled_structure``), the scenario distribution, the seed and the
#: queue's width (the gains and the plant enter as the ``System`` argument)
_PROGRAMS = ProcessCache()


class StudyRunner:
    """The engine of one study in one output folder: compiled slice evaluation sharded over
    local devices, atomic chunk files, and the merge into ``scenarios.csv`` /
    ``summary.json``. ``max_lanes`` is the widest slice, ``queue_lanes`` the lanes its
    scenarios stream through under error control (tests use narrow ones)."""

    def __init__(self, cfg: dict, spec: MonteCarloSpec, out_dir, max_lanes: int = MAX_LANES,
                 queue_lanes: int = QUEUE_LANES):
        self.cfg = cfg
        self.setup = build_setup(cfg)
        self.n, self.seed, self.chunk = spec.n, spec.seed, spec.chunk
        self.t_final = spec.t_final
        self.keep = min(spec.keep, spec.n)
        self.out = Path(out_dir)
        self.chunk_dir = self.out / "chunks"
        self.process_id, self.num_processes = spec.process_id, spec.num_processes
        self.dist = spec.distribution(cfg)
        self.n_chunks = -(-self.n // self.chunk)
        self.devices = jax.local_devices()
        self.n_devices = len(self.devices)
        self.mesh = Mesh(np.array(self.devices), ("batch",))
        self.lanes = lane_count(self.n, max_lanes)
        self.queue_lanes = queue_lanes
        self.workers = (spec.workers if spec.workers is not None
                        else max(1, host_cores() // self.n_devices))
        self.already_done = sum(self._chunk_path(c).exists() for c in range(self.n_chunks))
        # the system on every device, once (worker threads share it; the slice program is in
        # _PROGRAMS)
        self._systems = ([jax.device_put(self.setup.system, d) for d in self.devices]
                         if self.n_devices > 1 else None)

    # ------------------------------------------------------------------ evaluation
    def _slice_program(self):
        """The metrics program of a slice (``_study_fn``), shared by the runners of this
        process whose programs are the same (``_PROGRAMS``). The key is the program's
        structure, not the configuration's values: the system is an argument, so studies
        that differ only in gains (a tuning run's two verification studies, on two threads)
        share one program and compile it once."""
        key = (compiled_structure(self.setup), repr((self.dist, self.seed, self.queue_lanes)))
        return _PROGRAMS.get(key, self._study_fn)

    def _study_fn(self, save=False, setup=None):
        dist, seed = self.dist, self.seed
        setup = setup or self.setup
        if not save and is_adaptive(setup):
            run = queue_runner(adaptive_pieces(setup), self.queue_lanes)
            fallback = stiff_fallback(setup)
            rerun = (queue_runner(adaptive_pieces(fallback), self.queue_lanes) if fallback
                     else None)

            def draw(system, indices):
                return jax.vmap(lambda i: draw_scenario(dist, system, seed, i))(indices)

            @jit
            def streamed(system, indices):
                scenarios, draws = draw(system, indices)
                return scenarios, draws, run(system, scenarios, scenarios_in_slice(indices))

            @jit
            def recomputed(system, scenarios, metrics, steps):
                # the ones the explicit pair stalled on, again with the stiff pair, from the
                # very scenarios the first program drew (not drawn again in another program,
                # whose last bits could differ)
                stalled = steps.stalled
                metrics, steps = rerun_where(rerun, system, scenarios, stalled,
                                             (metrics, steps))
                return metrics, steps.replace(stiff_rerun=stalled)

            def evaluate_slice(system, indices):
                # Two programs, the second compiled only when a scenario stalls: the stiff
                # pair's (its forward-mode Jacobian and LU) took ~10 s of a small study's
                # ~40 s when it was compiled into every slice's program.
                scenarios, draws, (metrics, steps) = streamed(system, indices)
                if rerun is not None and bool(jnp.any(steps.stalled)):
                    metrics, steps = recomputed(system, scenarios, metrics, steps)
                return draws, (metrics, steps)

            return evaluate_slice
        sim = simulator(setup, save=save)

        def one(system, index):
            scenario, draw = draw_scenario(dist, system, seed, index)
            rollout = sim(system, scenario)
            if save:
                return draw, rollout.trajectory
            return draw, (rollout.metrics, rollout.steps)

        return jit(jax.vmap(one, in_axes=(None, 0)))

    def evaluate(self, start: int, stop: int) -> dict:
        """Draws and metrics (dicts of numpy arrays) of the scenarios ``start .. stop - 1``.

        Scenario ``i`` is always computed in slice ``i // lanes`` (on the fixed grid in its
        lane ``i % lanes``; under error control in the lane of the slice's queue that takes
        it), and a slice always holds the same indices (:func:`slice_indices`), whatever the
        chunk:
        XLA CPU's results depend in the last bits on a lane's position, so a chunk that is
        not made of whole slices evaluates every slice it overlaps and keeps its own lanes.
        The compiled shape (``lanes``) depends on ``n`` only, never on the chunk size or the
        device count (a 4096-lane batch compiles differently from a 1024-lane one, and even
        the random draws then differ in the last bits); ``n_devices`` slices run at a time,
        one per device."""
        first, last = start // self.lanes, (stop - 1) // self.lanes
        slices = list(range(first, last + 1))
        # whole groups of one slice per device (the last group padded with its last slice)
        slices += [last] * (-len(slices) % self.n_devices)
        fn = self._slice_program()
        group = self.lanes * self.n_devices
        indices = np.concatenate([slice_indices(w, self.lanes, self.n) for w in slices])
        parts = [self._sharded_call(fn, indices[k:k + group])
                 for k in range(0, len(indices), group)]
        draw, (metrics, steps) = jax.tree_util.tree_map(
            lambda *a: np.concatenate([np.asarray(x) for x in a]), *parts)
        lo, hi = start - first * self.lanes, stop - first * self.lanes
        out = {"index": np.arange(start, stop, dtype=np.int64)}
        for f in DRAW_FIELDS:
            out[f] = np.asarray(getattr(draw, f))[lo:hi]
        for name in METRIC_NAMES + ("diverged",):
            out[name] = np.asarray(getattr(metrics, name))[lo:hi]
        if steps is not None:   # error control: how each trajectory was integrated
            for column, field in STEP_FIELDS:
                out[column] = np.asarray(getattr(steps, field))[lo:hi]
        return out

    def _sharded_call(self, fn, indices):
        """``fn(system, indices)`` with the batch split over the local devices, one slice
        per device, the outputs assembled into arrays sharded over the mesh's batch axis.

        Each device runs the single-device program on its share (dispatched from one thread
        per device, so the devices run and compile concurrently). A GSPMD- or
        shard_map-partitioned program would be shorter to write but XLA compiles it
        differently, and its results differ from one device's in the last bits; this way
        results are bit-identical for any number of devices."""
        if self.n_devices == 1:
            return fn(self.setup.system, jnp.asarray(indices))
        systems = self._systems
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

    def run_my_chunks(self, progress=None) -> int:
        """Compute and write this process's missing chunks; ``progress(done, total, chunk)``
        after each. Returns how many were computed."""
        for stale in self.chunk_dir.glob(".*.tmp*"):   # a write cut short by a kill
            stale.unlink(missing_ok=True)
        todo = [c for c in self.my_chunks() if not self._chunk_path(c).exists()]
        total = sum(min(self.chunk, self.n - c * self.chunk) for c in todo)

        def compute(c):
            start, stop = c * self.chunk, min(self.n, (c + 1) * self.chunk)
            # atomic: a chunk file is either whole or absent
            write_npz_atomic(self._chunk_path(c), **self.evaluate(start, stop))
            return stop - start

        # Chunks are independent (each a function of its own indices), so several can be in
        # flight; results and files are the same for any number of workers.
        done = 0
        pool = concurrent.futures.ThreadPoolExecutor(max(1, min(self.workers, len(todo))))
        try:
            futures = {pool.submit(compute, c): c for c in todo}
            for future in concurrent.futures.as_completed(futures):
                done += future.result()
                if progress:
                    progress(done, total, futures[future])
        finally:
            # on an error, the chunks not yet started are dropped (those written stay)
            pool.shutdown(wait=True, cancel_futures=True)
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
    @staticmethod
    def inaccurate(data) -> np.ndarray:
        """Flagged by error control (none on the fixed grid): neither settled nor failed,
        unless it diverged."""
        if "inaccurate" not in data:
            return np.zeros(data["index"].shape, bool)
        return data["inaccurate"].astype(bool)

    def failed(self, data) -> np.ndarray:
        """Diverged, or not settled by the horizon (outside the settling band at the end). A
        trajectory flagged inaccurate is not judged on its settling, but a non-finite state or
        signal is a failure whatever the integrator did (an initial error of 1e300 rad: the
        torque overflows at t = 0, and every step is forced at the floor)."""
        not_settled = np.any(at_horizon(data["settling_time"], self.t_final), axis=1)
        return data["diverged"].astype(bool) | (not_settled & ~self.inaccurate(data))

    def csv_text(self, data) -> str:
        adaptive = "inaccurate" in data
        cols = csv_columns(data["e0"].shape[1], adaptive)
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
            if adaptive:
                row += [repr(float(data[c][i])) if c == "max_error_norm" else str(int(data[c][i]))
                        for c, _ in STEP_FIELDS]
            row += [str(int(data["diverged"][i])), str(int(failed[i]))]
            lines.append(",".join(row))
        return "\n".join(lines) + "\n"

    def summary(self, data) -> dict:
        n_joints = data["e0"].shape[1]
        failed = self.failed(data)
        inaccurate = self.inaccurate(data)
        diverged = data["diverged"].astype(bool)
        ok = ~diverged & ~inaccurate     # the distributions: trajectories to be trusted
        k = int(failed.sum())
        kd = int(diverged.sum())
        # the band-exit times stop at the horizon for a run still outside its band there
        timed = {"settling_time", "convergence_time"}
        metrics = {name: {f"joint_{j + 1}": describe_censored(data[name][ok, j], self.t_final)
                          if name in timed else describe(data[name][ok, j])
                          for j in range(n_joints)} for name in METRIC_NAMES}
        bounds = bounds_report(build_gains(self.cfg, jnp.float64), self.cfg["bounds"]["theta"])
        worst_settle = describe_censored(np.max(data["settling_time"][ok], axis=1),
                                         self.t_final)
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
                "measured_max_is_lower_bound": "max" in worst_settle["censored"]["lower_bounds"],
                "fraction_above_T3": float(np.mean(np.max(data["settling_time"][ok], axis=1)
                                                   > bounds["network"]["T3"]))
                if ok.any() else None},
            "metrics": metrics,
            "metric_definitions": self.setup.metric_config.__dict__,
            **({"integration": self._integration(data, inaccurate)} if "inaccurate" in data
               else {}),
        })

    def _integration(self, data, inaccurate) -> dict:
        """The error control's report: tolerances, step counts, flagged trajectories."""
        ki = int(inaccurate.sum())
        sim = self.cfg["simulation"]
        stalled = int(data["stalled"].sum())
        remedy = stiff_remedy(sim, stalled)
        return {**({"remedy": remedy} if remedy else {}), "method": sim["method"],
                "rtol": sim["rtol"], "atol": sim["atol"], "max_steps": sim["max_steps"],
                "accepted_steps": describe(data["accepted_steps"].astype(float)),
                "rejected_steps": describe(data["rejected_steps"].astype(float)),
                "max_error_norm": float(np.max(data["max_error_norm"])),
                "stalled": stalled,
                "stiff_fallback": sim["stiff_fallback"] if sim["method"] == "dopri5" else None,
                "stiff_reruns": int(data["stiff_rerun"].sum()),
                "inaccurate": {"definition": "the step size collapsed (stalled: halted by the "
                               "pace check), max_steps used up, or a step forced at the "
                               "smallest step size; counted neither as settled nor as failed "
                               "unless it diverged",
                               "count": ki, "rate": ki / self.n,
                               "ci95": list(wilson_interval(ki, self.n))}}

    def kept_program(self):
        """The compiled program of the first ``keep`` scenarios' full trajectories by the
        configured method (a function of the configuration alone, so compiled while the
        slice program compiles)."""
        indices = jnp.arange(self.keep, dtype=jnp.int32)
        return self._study_fn(save=True).lower(self.setup.system, indices).compile()

    def kept_trajectories(self, redo=None, program=None) -> dict | None:
        """Every signal of the first ``keep`` scenarios (for the figures); those where
        ``redo`` (the ``stiff_rerun`` column) from the stiff fallback, as in the study;
        ``program``: :meth:`kept_program`, if already compiled."""
        if self.keep == 0:
            return None
        indices = jnp.arange(self.keep, dtype=jnp.int32)
        run = program if program is not None else self._study_fn(save=True)
        _, traj = run(self.setup.system, indices)
        fallback = stiff_fallback(self.setup)
        if fallback is not None and redo is not None and np.any(redo[:self.keep]):
            _, again = self._study_fn(save=True, setup=fallback)(self.setup.system, indices)
            mask = jnp.asarray(np.asarray(redo[:self.keep], bool))
            traj = traj.replace(outputs=per_lane(mask, again.outputs, traj.outputs))
        out = {"t": np.asarray(traj.t[0])}
        for f in dataclasses.fields(Outputs):
            out[f.name] = np.asarray(getattr(traj.outputs, f.name))
        return out

    def merge(self, simulation_s: float, computed_chunks: int, kept_program=None) -> dict:
        """Write ``scenarios.csv``, ``summary.json``, the figures and ``run_info.json``;
        returns the summary (``kept_program``: :meth:`kept_program`, if already compiled)."""
        from ._output import write_json
        from .montecarlo_figures import write_figures

        data = self.load_all()
        summary = self.summary(data)
        write_text_atomic(self.out / "scenarios.csv", self.csv_text(data))
        write_text_atomic(self.out / "summary.json",
                          json.dumps(summary, indent=2, allow_nan=False) + "\n")
        kept = self.kept_trajectories(data.get("stiff_rerun"), kept_program)
        figures = write_figures(self.out, data, summary, kept, self.failed(data))
        steps = (float(np.mean(data["accepted_steps"] + data["rejected_steps"]))
                 if "inaccurate" in data else self.setup.grid.n_steps)
        write_json(self.out / "run_info.json", {
            "devices": [str(d) for d in self.devices], "processes": self.num_processes,
            "workers": self.workers,
            "simulation_s_this_process": simulation_s,
            "chunks_computed_this_process": computed_chunks,
            "steps_per_scenario": steps,
            "traj_steps_per_s": (computed_chunks and
                                 min(self.n, computed_chunks * self.chunk) * steps
                                 / max(simulation_s, 1e-9)),
            "figures": figures, "jax_version": jax.__version__})
        return summary


def _progress_printer(runner: StudyRunner, log):
    tty = log is _stderr and sys.stderr.isatty()
    t0 = time.perf_counter()
    log(f"ftsmc montecarlo: {runner.n} scenarios x {runner.t_final:g} s in "
        f"{runner.n_chunks} chunks of {runner.chunk} on {runner.n_devices} device(s), "
        f"up to {runner.workers} at a time; "
        f"{runner.already_done} chunks already done")

    # The first round of chunks (one per worker) carries the compilation, ~25 s of a default
    # study and most of a short one's: the pace is measured after it (counted from the start,
    # a 100,000-scenario study of 0.01 s said 2,421 s left after its first chunk, and took 60)
    first_round = max(1, min(runner.workers, runner.n_chunks - runner.already_done))
    completions = []

    def progress(done_scenarios, todo_scenarios, chunk_index):
        now = time.perf_counter()
        completions.append((now, done_scenarios))
        if done_scenarios >= todo_scenarios:
            pace = f"{done_scenarios / max(now - t0, 1e-9):.1f}/s in all, done"
        elif len(completions) > first_round:
            since, done_then = completions[first_round - 1]
            rate = (done_scenarios - done_then) / max(now - since, 1e-9)
            pace = f"{rate:.1f}/s, {(todo_scenarios - done_scenarios) / rate:.0f} s left"
        else:
            pace = "time left estimated once the first round (with compiling) is done"
        width = 30
        filled = int(width * done_scenarios / max(1, todo_scenarios))
        line = (f"  [{'#' * filled}{'.' * (width - filled)}] {done_scenarios}/{todo_scenarios}"
                f" scenarios, {pace} (chunk {chunk_index})")
        if tty:
            print("\r" + line, end="\n" if done_scenarios >= todo_scenarios else "",
                  file=sys.stderr, flush=True)
        else:
            log(line)
    return progress
