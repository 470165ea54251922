"""``ftsmc bench``: throughput, gradient cost, memory and baselines
(``ftsmc_experiments.bench``: the options are the fields of ``BenchSpec``, plus ``--json``)."""
from __future__ import annotations

import json
import sys

from ..bench import DEFAULT_STEPS, PRECISIONS, QUICK_STEPS, BenchSpec, run_bench
from . import defaults, spec_from_args

D = defaults(BenchSpec)


def add_arguments(p):
    p.add_argument("--batch", type=int, action="append", help="batch size (repeatable)")
    p.add_argument("--steps", type=int, default=D["steps"],
                   help=f"uniform steps after the graded start (default {DEFAULT_STEPS}, "
                        f"{QUICK_STEPS} with --quick)")
    p.add_argument("--precision", choices=PRECISIONS, action="append")
    p.add_argument("--repeats", type=int, default=D["repeats"])
    p.add_argument("--quick", action="store_true",
                   help=f"batches 1, 64, 1024; {QUICK_STEPS} steps unless --steps is given")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    report = run_bench(spec_from_args(BenchSpec, args), log=log)
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report["ratios"].items():
            if isinstance(v, list):
                v = " - ".join(f"{x:.3g}" for x in v)
            if not isinstance(v, (str, int)):   # a batch size stays an integer
                v = f"{v:.3g}"
            print(f"{k}: {v}")
    return 0
