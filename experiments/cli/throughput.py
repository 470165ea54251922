"""``ftsmc throughput``: forward throughput of the default loop
(``ftsmc_experiments.throughput``: the options are the fields of ``ThroughputSpec``)."""
from __future__ import annotations

from ..throughput import PRECISIONS, ThroughputSpec, measure_throughput
from . import defaults, spec_from_args

D = defaults(ThroughputSpec)


def add_arguments(p):
    p.add_argument("--batch", type=int, default=D["batch"], help=f"({D['batch']})")
    p.add_argument("--t-final", type=float, default=D["t_final"],
                   help=f"horizon, s ({D['t_final']:g})")
    p.add_argument("--repeats", type=int, default=D["repeats"], help=f"({D['repeats']})")
    p.add_argument("--precision", choices=PRECISIONS, default=D["precision"])


def run(args) -> int:
    r = measure_throughput(spec_from_args(ThroughputSpec, args))
    print(f"device {r['device']}, jax {r['jax_version']}, {r['precision']}, "
          f"batch {r['batch']}, {r['steps']} steps: compile {r['compile_s']:.1f} s, "
          f"median run {r['wall_s']:.2f} s, {r['traj_steps_per_s']:.3g} trajectory-steps/s")
    return 0
