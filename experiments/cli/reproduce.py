"""``ftsmc reproduce``: the paper's Section 5 (``ftsmc_experiments.reproduce``: the options are
the fields of ``ReproduceSpec``)."""
from __future__ import annotations

from ..reproduce import ReproduceSpec, run_reproduce
from . import defaults, spec_from_args

D = defaults(ReproduceSpec)


def add_arguments(p):
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--config", metavar="FILE", help="TOML base configuration for every run "
                   "(default: the paper's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one key in every run (repeatable); e.g. a shorter "
                        "simulation.t_final for a quick look")
    p.add_argument("--workers", type=int, default=D["workers"],
                   help=f"compiled groups run concurrently (default {D['workers']}, one per "
                        "core)")


def run(args) -> int:
    run_reproduce(spec_from_args(ReproduceSpec, args), args.out)
    return 0
