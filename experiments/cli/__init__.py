"""The command line ``ftsmc``: ``simulate``, ``bounds``, and one module per study command
(``reproduce``, ``montecarlo``, ``fixed-time``, ``tune``, ``bench``, ``throughput``).

The top layer: nothing imports it. It is the only place where argparse is used; each study
command's module has ``add_arguments(parser)`` and ``run(args) -> int``, which turns the parsed
arguments into the study's spec (:func:`spec_from_args`) and calls the study's function.

Bad input ends with exit status 2 and one line on stderr naming the key, option or file and
the rule it broke; nothing is written to ``--out`` unless the whole run succeeded.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
import tempfile
import time
from pathlib import Path

EXIT_BAD_INPUT = 2
#: what a run stopped part way leaves (outputs are staged, chunks and steps kept atomically)
NOTHING_HALF_WRITTEN = ("no partial results written (montecarlo and tune keep their finished "
                        "chunks or steps: add --resume to continue)")

#: Commands that run without the kept compiled programs (compile_cache.py): ``config``
#: compiles nothing; ``bench`` and ``throughput`` report compile times, which a program loaded
#: from the cache would not measure.
UNCACHED = ("config", "bench", "throughput")


#: what sets how much a command holds at once, named when XLA runs out of memory part way
#: (the size checks before any work are lower bounds: what passes them may still not fit)
SIZE_OPTIONS = {"fixed-time": "--n", "tune": "--batch", "bench": "--batch",
                "throughput": "--batch", "montecarlo": "--workers or rbf.nodes"}
SIZE_DEFAULT = "rbf.nodes or simulation.t_final"


def out_of_memory(exc: Exception, command: str | None) -> str | None:
    """The one-line message of an XLA allocation that failed (None: not one)."""
    import re

    from ftsmc_jax._machine import format_bytes, memory_bytes

    text = str(exc)
    if "RESOURCE_EXHAUSTED" not in text and "Out of memory" not in text:
        return None
    asked = re.search(r"allocating (\d+) bytes", text)
    what = f"could not allocate {format_bytes(int(asked[1]))}" if asked else "ran out of memory"
    option = SIZE_OPTIONS.get(command, SIZE_DEFAULT)
    return (f"{option}: too large for this machine's memory part way through (XLA {what}; "
            f"the machine has {format_bytes(memory_bytes())}); {NOTHING_HALF_WRITTEN}")


class UsageError(Exception):
    """Bad command-line usage (one line)."""


def check_out(out) -> None:
    """``--out`` before any work: a folder (or a path to one) that can be written, so that a
    run is not lost at its end to a path that was wrong from the start."""
    if out is None:
        return
    if str(out) == "":
        raise UsageError("--out: must not be empty")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    nearest = path
    while not nearest.exists():
        nearest = nearest.parent
    if not nearest.is_dir():
        raise UsageError(f"--out {out}: {nearest} is a file, not a directory")
    try:
        tempfile.TemporaryFile(dir=nearest).close()
    except OSError as exc:
        raise UsageError(f"--out {out}: cannot write in {nearest} ({exc.strerror})") from None


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2 (argparse would print the usage too)
        raise UsageError(f"{self.prog}: {message}")


def add_config_options(p):
    """``--config FILE`` and repeatable ``--set KEY=VALUE`` (the spec fields ``config`` and
    ``overrides``)."""
    p.add_argument("--config", metavar="FILE", help="TOML base configuration (default: the "
                   "paper's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key, e.g. --set controller.k1=[40,20] (repeatable)")


def spec_from_args(spec_type, args):
    """The spec of parsed arguments: a spec's field names are the options' ``dest`` names
    (lists become tuples: specs are frozen)."""
    values = {}
    for f in dataclasses.fields(spec_type):
        value = getattr(args, f.name)
        values[f.name] = tuple(value) if isinstance(value, list) else value
    return spec_type(**values)


def defaults(spec_type) -> dict:
    """A spec's default values by field name (what the options default to)."""
    return {f.name: f.default for f in dataclasses.fields(spec_type)
            if f.default is not dataclasses.MISSING}


# name, module (relative to this package), help
STUDY_COMMANDS = (
    ("reproduce", ".reproduce", "reproduce the paper's Section 5: figures 2-9, Table 1 and a "
     "report comparing them with the paper"),
    ("montecarlo", ".montecarlo", "robustness study over random scenarios: distributions, "
     "tail quantiles, failure rate (chunked, resumable)"),
    ("fixed-time", ".fixed_time", "empirical check of the fixed-time claim: settling and "
     "reaching times against |e0| and the bounds"),
    ("tune", ".tune", "tune the FTSMC gains by gradient descent through the simulation "
     "(feasible at every iterate; resumable)"),
    ("bench", ".bench", "benchmark throughput, gradients, memory and baselines"),
    ("throughput", ".throughput", "forward throughput of the default loop "
     "(trajectory-steps per second)"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="ftsmc", description="Fixed-time sliding-mode control with an "
                    "adaptive RBF network (Ma et al., Processes 2026): simulation in JAX.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("simulate", help="simulate one trajectory; write results and figures")
    add_config_options(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.set_defaults(func=cmd_simulate)

    for name, module, help_text in STUDY_COMMANDS:
        command = importlib.import_module(module, __name__)
        p = sub.add_parser(name, help=help_text)
        command.add_arguments(p)
        p.set_defaults(func=command.run)

    p = sub.add_parser("config", help="print the resolved configuration as TOML (a file to "
                       "start from), or the README's table of every key")
    add_config_options(p)
    p.add_argument("--table", action="store_true",
                   help="print the configuration table of the README (from the schema)")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("bounds", help="print the fixed-time bounds (paper (14), (19) and "
                       "the exact integrals)")
    add_config_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bounds)
    return parser


def _resolve(args):
    from ftsmc_jax.study import ConfigSource

    return ConfigSource(args.config, tuple(args.overrides)).resolve()


def cmd_config(args) -> int:
    from ftsmc_jax.config import to_toml
    from ftsmc_jax.schema import readme_table

    cfg = _resolve(args)            # bad keys fail here, even with --table
    print(readme_table() if args.table else to_toml(cfg), end="\n")
    return 0


def cmd_bounds(args) -> int:
    from ftsmc_jax.study import enable_precision

    cfg = _resolve(args)
    enable_precision()
    import jax.numpy as jnp

    from ftsmc_jax.bounds import bounds_report
    from ftsmc_jax.builders import build_gains

    report = bounds_report(build_gains(cfg, jnp.float64), cfg["bounds"]["theta"])
    if args.json:       # strict JSON: a bound that is not finite prints as null
        from ftsmc_jax._output import json_safe

        print(json.dumps(json_safe(report), allow_nan=False))
        return 0
    n = len(report["reaching"]["paper"])
    print("Fixed-time bounds (s)            " + "".join(f"joint {i + 1:<8}" for i in range(n)))
    for label, key, which in (("reaching T1   (paper (14))", "reaching", "paper"),
                              ("reaching T1*  (exact)     ", "reaching", "exact"),
                              ("sliding  T2   (paper (19))", "sliding", "paper"),
                              ("sliding  T2*  (exact)     ", "sliding", "exact")):
        print(f"  {label}      " + "".join(f"{v:<14.6f}" for v in report[key][which]))
    print(f"  total T0 = max(T1 + T2)          {report['total']['paper']:.6f}")
    print(f"  total exact max(T1* + T2*)       {report['total']['exact']:.6f}")
    net = report["network"]
    print(f"  with network T3 = T2 + T1/theta  {net['T3']:.6f}   (theta = {net['theta']})")
    return 0


def cmd_simulate(args) -> int:
    from ftsmc_jax.study import enable_precision

    cfg = _resolve(args)
    enable_precision()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ftsmc_jax._output import staged_output, write_json
    from ftsmc_jax.bounds import bounds_report
    from ftsmc_jax.closed_loop import Outputs
    from ftsmc_jax.builders import build_gains, build_setup
    from ftsmc_jax.config import to_toml
    from ftsmc_jax.metrics import METRIC_NAMES
    from ftsmc_jax.simulator import describe_integration, simulator, stiff_fallback, stiff_remedy
    from ftsmc_jax.xla_options import jit

    setup = build_setup(cfg)
    grid = setup.grid
    sim = cfg["simulation"]
    steps = (describe_integration(sim) if sim["method"] != "rk4" else
             f"{grid.n_steps:,} steps ({len(grid.graded_h):,} graded)")
    print(f"ftsmc simulate: {cfg['controller']['kind']}, {grid.t_final:g} s, {steps}, "
          f"{sim['precision']}", file=sys.stderr)

    def progress(cell):
        if sys.stderr.isatty():
            print(f"\r  simulating: {100 * int(cell) / grid.n_cells:5.1f} % "
                  f"(t = {int(cell) * grid.dt:.2f} s)", end="", file=sys.stderr, flush=True)

    run = jit(simulator(setup, save=True, progress=progress))
    start = time.perf_counter()
    result = jax.block_until_ready(run(setup.system, setup.scenario))
    fallback = stiff_fallback(setup)
    explicit, method = result.steps, sim["method"]
    if fallback is not None and bool(explicit.stalled):
        method = fallback.config["simulation"]["method"]
        print(f"  the explicit pair stalled at the stiff loop after "
              f"{int(explicit.accepted + explicit.rejected):,} attempts: recomputing with "
              f"{method}", file=sys.stderr)
        result = jax.block_until_ready(
            jit(simulator(fallback, save=True))(setup.system, setup.scenario))
        result = result.replace(steps=result.steps.replace(stiff_rerun=True))
    wall = time.perf_counter() - start
    if sys.stderr.isatty():
        print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    print(f"  done in {wall:.1f} s (compile included)", file=sys.stderr)

    outputs = result.trajectory.outputs
    traj = {"t": np.asarray(result.trajectory.t)}
    # every signal but the tracking errors (e = q - q_ref): the file's contract
    for f in dataclasses.fields(Outputs):
        if f.name not in ("e", "de"):
            traj[f.name] = np.asarray(getattr(outputs, f.name))
    m = result.metrics
    metrics = {name: np.asarray(getattr(m, name)).tolist() for name in METRIC_NAMES}
    # the steps taken: the grid's, or under error control the accepted ones
    taken = grid.n_steps if result.steps is None else int(result.steps.accepted)
    summary = {"controller": cfg["controller"]["kind"], "t_final": grid.t_final,
               "steps": taken, "precision": cfg["simulation"]["precision"],
               "wall_time_s": wall, "diverged": bool(m.diverged), "metrics": metrics,
               "metric_definitions": setup.metric_config.__dict__,
               "bounds": bounds_report(build_gains(cfg, jnp.float64), cfg["bounds"]["theta"])}
    if result.steps is not None:   # error control: how the trajectory was integrated
        s = result.steps
        summary["integration"] = {
            "method": method, "stiff_rerun": bool(s.stiff_rerun),
            **({"explicit_attempts": int(explicit.accepted + explicit.rejected)}
               if bool(s.stiff_rerun) else {}),
            "rtol": sim["rtol"], "atol": sim["atol"],
            "max_steps": sim["max_steps"], "accepted_steps": int(s.accepted),
            "rejected_steps": int(s.rejected), "max_error_norm": float(s.max_error_norm),
            "min_step": float(s.min_step), "stalled": bool(s.stalled),
            "inaccurate": bool(s.inaccurate)}
        remedy = stiff_remedy(sim, int(s.stalled))
        if remedy:
            summary["integration"]["remedy"] = remedy
            print(f"  flagged inaccurate: {remedy}", file=sys.stderr)
        elif bool(s.inaccurate):
            # nothing left to try (the stiff pair stalled as well, or the budget or the step
            # floor): the flag must not be silent, the metrics cover the run up to its halt
            why = (f"{method} stalled as well" if bool(s.stiff_rerun) else
                   "stalled" if bool(s.stalled) else
                   "max_steps used up, or a step forced at the floor above the tolerance")
            print(f"  flagged inaccurate ({why}): the metrics cover the run up to where it "
                  f"stopped, the samples after it are NaN (docs/model.md §6)", file=sys.stderr)

    with staged_output(args.out) as stage:
        np.savez(stage / "trajectory.npz", **traj)
        write_json(stage / "metrics.json", summary)
        (stage / "config.toml").write_text(to_toml(cfg))
        if not args.no_plots:
            from ftsmc_jax.plots import simulation_figures

            simulation_figures(traj, stage, title=f"{cfg['controller']['kind']} "
                               f"(Ma et al. 2026, paper setup unless overridden)")
    ss = ", ".join(f"{v:.3g}" for v in metrics["steady_state_error"])
    print(f"  steady-state error (rad): {ss}; diverged: {bool(m.diverged)}; wrote {args.out}",
          file=sys.stderr)
    return 0


def main(argv=None) -> int:
    from ftsmc_jax.config import ConfigError

    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        check_out(getattr(args, "out", None))
        if args.command in UNCACHED:
            return args.func(args)
        from . import compile_cache

        folder = compile_cache.enable()
        status = args.func(args)
        if status == 0 and (line := compile_cache.summary(folder)):
            print(line, file=sys.stderr)
        return status
    except (UsageError, ConfigError, NotADirectoryError, TimeoutError) as exc:
        print(f"ftsmc: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:     # the machine, not the input: a full disk, a folder removed
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"ftsmc: error: {exc.strerror or exc}{where}; {NOTHING_HALF_WRITTEN}",
              file=sys.stderr)
        return 1
    except RuntimeError as exc:    # XLA's JaxRuntimeError is one
        line = out_of_memory(exc, getattr(args, "command", None))
        if line is None:
            raise
        print(f"ftsmc: error: {line}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"ftsmc: interrupted; {NOTHING_HALF_WRITTEN}", file=sys.stderr)
        return 130
