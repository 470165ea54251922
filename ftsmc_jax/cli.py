"""Command line: ``ftsmc simulate``, ``bounds``, ``bench`` and the studies (``reproduce``,
``montecarlo``, ``fixed-time``, ``tune``) (SPEC 7).

Bad input ends with exit status 2 and one line on stderr naming the key or file and the rule
it broke; nothing is written to ``--out`` unless the whole run succeeded.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

EXIT_BAD_INPUT = 2


class UsageError(Exception):
    """Bad command-line usage (one line)."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2 (argparse would print the usage too)
        raise UsageError(f"{self.prog}: {message}")


def _add_config_options(p):
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: the paper's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key, e.g. --set controller.k1=[40,20] (repeatable)")


STUDY_COMMANDS = (
    ("reproduce", "experiments.reproduce", "reproduce the paper's Section 5: figures 2-9, "
     "Table 1 and a report comparing them with the paper"),
    ("montecarlo", "experiments.montecarlo", "robustness study over random scenarios: "
     "distributions, tail quantiles, failure rate (chunked, resumable)"),
    ("fixed-time", "experiments.fixed_time", "empirical check of the fixed-time claim: "
     "settling and reaching times against |e0| and the bounds"),
    ("tune", "tuning.cli", "tune the FTSMC gains by gradient descent through the simulation "
     "(feasible at every iterate; resumable)"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="ftsmc", description="Fixed-time sliding-mode control with an "
                     "adaptive RBF network (Ma et al., Processes 2026): simulation in JAX.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("simulate", help="simulate one trajectory; write results and figures")
    _add_config_options(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.set_defaults(func=cmd_simulate)

    sub.add_parser("bench", help="benchmark throughput, gradients, memory and baselines "
                   "(see ftsmc bench --help)", add_help=False)

    # The studies live in their own modules, each with add_arguments(parser) and run(args).
    for name, module, help_text in STUDY_COMMANDS:
        study = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text)
        study.add_arguments(p)
        p.set_defaults(func=study.run)

    p = sub.add_parser("bounds", help="print the fixed-time bounds of SPEC 5")
    _add_config_options(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_bounds)
    return parser


def _setup_jax():
    import jax

    # The command line chooses precision per run, so float64 must be available; the config's
    # precision then decides the dtype of every array.
    jax.config.update("jax_enable_x64", True)


def _resolve(args):
    from .config import resolve_config

    return resolve_config(args.config, args.overrides)


def cmd_bounds(args) -> int:
    from .bounds import bounds_report
    from .config import build_gains

    cfg = _resolve(args)
    _setup_jax()
    import jax.numpy as jnp

    report = bounds_report(build_gains(cfg, jnp.float64), cfg["bounds"]["theta"])
    if args.json:
        print(json.dumps(report))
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
    cfg = _resolve(args)
    _setup_jax()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ._output import staged_output, write_json
    from .bounds import bounds_report
    from .config import build_gains, build_setup, to_toml
    from .metrics import METRIC_NAMES
    from .rollout import make_simulator

    setup = build_setup(cfg)
    grid = setup.grid
    print(f"ftsmc simulate: {cfg['controller']['kind']}, {grid.t_final:g} s, "
          f"{grid.n_steps:,} steps ({len(grid.graded_h):,} graded), "
          f"{cfg['simulation']['precision']}", file=sys.stderr)
    def progress(cell):
        if sys.stderr.isatty():
            print(f"\r  simulating: {100 * int(cell) / grid.n_cells:5.1f} % "
                  f"(t = {int(cell) * grid.dt:.2f} s)", end="", file=sys.stderr, flush=True)

    run = jax.jit(make_simulator(grid, setup.metric_config, save=True, progress=progress))
    start = time.perf_counter()
    result = jax.block_until_ready(run(setup.system, setup.scenario))
    wall = time.perf_counter() - start
    if sys.stderr.isatty():
        print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
    print(f"  done in {wall:.1f} s (compile included)", file=sys.stderr)

    outputs = result.trajectory.outputs
    traj = {"t": np.asarray(result.trajectory.t)}
    for name in ("q", "dq", "q_ref", "tau", "S", "disturbance", "disturbance_estimate"):
        traj[name] = np.asarray(getattr(outputs, name))
    m = result.metrics
    metrics = {name: np.asarray(getattr(m, name)).tolist() for name in METRIC_NAMES}
    summary = {"controller": cfg["controller"]["kind"], "t_final": grid.t_final,
               "steps": grid.n_steps, "precision": cfg["simulation"]["precision"],
               "wall_time_s": wall, "diverged": bool(m.diverged), "metrics": metrics,
               "metric_definitions": setup.metric_config.__dict__,
               "bounds": bounds_report(build_gains(cfg, jnp.float64), cfg["bounds"]["theta"])}

    with staged_output(args.out) as stage:
        np.savez(stage / "trajectory.npz", **traj)
        write_json(stage / "metrics.json", summary)
        (stage / "config.toml").write_text(to_toml(cfg))
        if not args.no_plots:
            from .plots import simulation_figures

            simulation_figures(traj, stage, title=f"{cfg['controller']['kind']} "
                               f"(Ma et al. 2026, paper setup unless overridden)")
    ss = ", ".join(f"{v:.3g}" for v in metrics["steady_state_error"])
    print(f"  steady-state error (rad): {ss}; diverged: {bool(m.diverged)}; wrote {args.out}",
          file=sys.stderr)
    return 0


def main(argv=None) -> int:
    from .config import ConfigError

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:   # its own option parser lives beside the experiments
        from experiments.bench import main as bench_main

        return bench_main(argv[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return args.func(args)
    except (UsageError, ConfigError, NotADirectoryError, TimeoutError) as exc:
        print(f"ftsmc: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("ftsmc: interrupted; no partial results written (montecarlo and tune keep "
              "their finished chunks or steps: add --resume to continue)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
