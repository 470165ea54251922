"""``ftsmc montecarlo``: a robustness study over random scenarios, streamed in chunks.

Scenario ``i`` draws its initial error, force and plant errors from ``fold_in(seed, i)``
(``ftsmc_jax.scenarios``); chunks of scenarios run through the metrics-only loop, sharded over
the local devices, and each finished chunk is written atomically to ``DIR/chunks/``. Killed at
any moment, ``--resume`` computes only the missing chunks; the merge then writes
``scenarios.csv`` and ``summary.json``, byte for byte what an uninterrupted run writes, plus
figures and ``run_info.json`` (timings and devices: the only file that differs between runs).

Several processes (``--num-processes P --process-id I``, optionally under
``jax.distributed.initialize`` with ``--coordinator HOST:PORT``) each take the chunks
``c % P == I`` of the same ``--out`` folder; process 0 waits for all of them and merges.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from ftsmc_jax._output import first_difference, write_text_atomic
from ftsmc_jax.config import ConfigError

MANIFEST = "manifest.json"


def add_arguments(p):
    p.add_argument("--config", metavar="FILE", help="TOML base configuration (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key (repeatable)")
    p.add_argument("--n", type=int, required=True, help="number of scenarios")
    p.add_argument("--seed", type=int, default=0, help="study seed (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--chunk", type=int, default=1024, help="scenarios per chunk (default 1024)")
    p.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    g = p.add_argument_group("scenario distribution")
    g.add_argument("--region", default="ball", help="initial error region: ball | box")
    g.add_argument("--e0", type=float, default=0.5, help="initial error radius, rad (0.5)")
    g.add_argument("--de0", type=float, default=0.5,
                   help="initial error-rate radius, rad/s (0.5)")
    g.add_argument("--force", default="multisine",
                   help="force family: paper | none | multisine | steps | noise (multisine)")
    g.add_argument("--force-amplitude", type=float, nargs=2, default=(0.0, 1.0),
                   metavar=("LO", "HI"), help="force amplitude range, N (0 1)")
    g.add_argument("--plant-error", type=float, nargs=2, default=(0.0, 0.4),
                   metavar=("LO", "HI"), help="range of each model-error fraction (0 0.4)")
    g.add_argument("--torque-limit", type=float, default=None,
                   help="actuator limit, N m (default: the configuration's, 0 = none)")
    g.add_argument("--t-final", type=float, default=2.0, help="horizon, s (2)")
    g = p.add_argument_group("output and execution")
    g.add_argument("--keep", type=int, default=4,
                   help="full trajectories kept for the figures (first K scenarios, 4)")
    g.add_argument("--num-processes", type=int, default=1)
    g.add_argument("--process-id", type=int, default=0)
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="run under jax.distributed.initialize with this coordinator")
    g.add_argument("--wait", type=float, default=3600.0,
                   help="process 0: seconds to wait for the other processes' chunks")


# ----------------------------------------------------------------------------- validation
def _check(args):
    from ftsmc_jax.forces import FAMILIES
    from ftsmc_jax.scenarios import REGIONS

    def bad(option, rule):
        raise ConfigError(f"--{option}: {rule}")

    if args.n < 1:
        bad("n", f"must be >= 1, got {args.n}")
    if args.chunk < 1:
        bad("chunk", f"must be >= 1, got {args.chunk}")
    if args.seed < 0:
        bad("seed", f"must be >= 0, got {args.seed}")
    if args.region not in REGIONS:
        bad("region", f"unknown region {args.region!r} (known: {', '.join(REGIONS)})")
    if args.force not in FAMILIES:
        bad("force", f"unknown force family {args.force!r} (known: {', '.join(FAMILIES)})")
    for name in ("e0", "de0"):
        v = getattr(args, name)
        if not (v >= 0 and v < float("inf")):
            bad(name, f"must be a finite number >= 0, got {v}")
    lo, hi = args.force_amplitude
    if not (0 <= lo <= hi < float("inf")):
        bad("force-amplitude", f"need 0 <= LO <= HI, finite; got {lo} {hi}")
    lo, hi = args.plant_error
    if not (-1 < lo <= hi < float("inf")):
        bad("plant-error", f"need -1 < LO <= HI, finite (the true mass must stay positive); "
                           f"got {lo} {hi}")
    if args.torque_limit is not None and not (0 <= args.torque_limit < float("inf")):
        bad("torque-limit", f"must be a finite number >= 0, got {args.torque_limit}")
    if not (args.t_final > 0 and args.t_final < float("inf")):
        bad("t-final", f"must be > 0, got {args.t_final}")
    if args.keep < 0:
        bad("keep", f"must be >= 0, got {args.keep}")
    if args.num_processes < 1:
        bad("num-processes", f"must be >= 1, got {args.num_processes}")
    if not 0 <= args.process_id < args.num_processes:
        bad("process-id", f"must be in [0, {args.num_processes}), got {args.process_id}")


def _resolve(args):
    from ftsmc_jax.config import resolve_config

    overrides = list(args.overrides) + [f"simulation.t_final={args.t_final!r}"]
    if args.torque_limit is not None:
        overrides.append(f"controller.torque_limit={args.torque_limit!r}")
    return resolve_config(args.config, overrides)


def _manifest(args, cfg) -> dict:
    """Everything that determines the results (compared on --resume)."""
    return {"n": args.n, "seed": args.seed, "chunk": args.chunk,
            "num_processes": args.num_processes, "region": args.region,
            "e0": args.e0, "de0": args.de0, "force": args.force,
            "force_amplitude": list(args.force_amplitude),
            "plant_error": list(args.plant_error), "t_final": args.t_final,
            "keep": args.keep, "config": cfg}


def _prepare_folder(args, manifest):
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a directory")
    path = out / "chunks" / MANIFEST
    if path.exists():
        old = json.loads(path.read_text())
        changed = first_difference(old, manifest)
        shared = args.num_processes > 1 and changed is None   # a sibling process made it
        if not args.resume and not shared:
            raise ConfigError(f"--out {args.out}: holds a Monte Carlo run already; add "
                              "--resume to continue it, or choose another folder")
        if changed is not None:
            raise ConfigError(f"--resume: option {changed!r} differs from the run in "
                              f"{args.out} ({old.get(changed)!r} there)")
        return
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


# ----------------------------------------------------------------------------- the run
def run(args) -> int:
    _check(args)
    cfg = _resolve(args)
    manifest = _manifest(args, cfg)
    _prepare_folder(args, manifest)

    import jax

    if args.coordinator:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes,
                                   process_id=args.process_id)
    jax.config.update("jax_enable_x64", True)
    from ftsmc_jax.montecarlo import StudyRunner

    runner = StudyRunner(cfg, args)
    start = time.perf_counter()
    computed = runner.run_my_chunks(log=_progress_printer(runner))
    sim_s = time.perf_counter() - start
    if args.process_id != 0:
        print(f"ftsmc montecarlo: process {args.process_id} wrote {computed} chunks in "
              f"{sim_s:.0f} s; process 0 merges", file=sys.stderr)
        return 0
    runner.wait_for_all(args.wait)
    runner.merge(sim_s, computed)
    print(f"ftsmc montecarlo: wrote {args.out}/scenarios.csv, summary.json and figures "
          f"({args.n} scenarios)", file=sys.stderr)
    return 0


def _progress_printer(runner):
    tty = sys.stderr.isatty()
    t0 = time.perf_counter()
    print(f"ftsmc montecarlo: {runner.n} scenarios x {runner.t_final:g} s in "
          f"{runner.n_chunks} chunks of {runner.chunk} on {runner.n_devices} device(s); "
          f"{runner.already_done} chunks already done", file=sys.stderr)

    def log(done_scenarios, todo_scenarios, chunk_index):
        elapsed = time.perf_counter() - t0
        rate = done_scenarios / elapsed if elapsed > 0 else 0.0
        left = (todo_scenarios - done_scenarios) / rate if rate > 0 else float("nan")
        width = 30
        filled = int(width * done_scenarios / max(1, todo_scenarios))
        line = (f"  [{'#' * filled}{'.' * (width - filled)}] {done_scenarios}/{todo_scenarios}"
                f" scenarios, {rate:.1f}/s, {left:.0f} s left (chunk {chunk_index})")
        print(("\r" + line) if tty else line, end="" if tty else "\n", file=sys.stderr,
              flush=True)
        if tty and done_scenarios >= todo_scenarios:
            print(file=sys.stderr)
    return log
