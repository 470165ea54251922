"""``ftsmc montecarlo``: a robustness study over random scenarios, streamed in chunks
(``ftsmc_jax.montecarlo``: the options are the fields of ``MonteCarloSpec``)."""
from __future__ import annotations

from ftsmc_jax.montecarlo import MonteCarloSpec, run_montecarlo

from . import add_config_options, defaults, spec_from_args

D = defaults(MonteCarloSpec)


def add_arguments(p):
    add_config_options(p)
    p.add_argument("--n", type=int, required=True, help="number of scenarios")
    p.add_argument("--seed", type=int, default=D["seed"], help=f"study seed ({D['seed']})")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--chunk", type=int, default=D["chunk"],
                   help=f"scenarios per chunk ({D['chunk']}; results do not depend on it)")
    p.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    g = p.add_argument_group("scenario distribution")
    g.add_argument("--region", default=D["region"],
                   help=f"initial error region: ball | box ({D['region']})")
    g.add_argument("--e0", type=float, default=D["e0"],
                   help=f"initial error radius, rad ({D['e0']:g})")
    g.add_argument("--de0", type=float, default=D["de0"],
                   help=f"initial error-rate radius, rad/s ({D['de0']:g})")
    g.add_argument("--force", default=D["force"],
                   help=f"force family: paper | none | multisine | steps | noise ({D['force']})")
    g.add_argument("--force-amplitude", type=float, nargs=2, default=D["force_amplitude"],
                   metavar=("LO", "HI"),
                   help="force amplitude range, N (%g %g)" % D["force_amplitude"])
    g.add_argument("--plant-error", type=float, nargs=2, default=D["plant_error"],
                   metavar=("LO", "HI"),
                   help="range of each model-error fraction (%g %g)" % D["plant_error"])
    g.add_argument("--torque-limit", type=float, default=D["torque_limit"],
                   help="actuator limit, N m (default: the configuration's, 0 = none)")
    g.add_argument("--t-final", type=float, default=D["t_final"],
                   help=f"horizon, s ({D['t_final']:g})")
    g = p.add_argument_group("output and execution")
    g.add_argument("--keep", type=int, default=D["keep"],
                   help=f"full trajectories kept for the figures (first K scenarios, "
                        f"{D['keep']})")
    g.add_argument("--num-processes", type=int, default=D["num_processes"])
    g.add_argument("--process-id", type=int, default=D["process_id"])
    g.add_argument("--workers", type=int, default=D["workers"],
                   help="chunks computed at once in this process (default: one per core "
                        "and device; results do not depend on it)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="run under jax.distributed.initialize with this coordinator")
    g.add_argument("--wait", type=float, default=D["wait"],
                   help="process 0: seconds to wait for the other processes' chunks")


def run(args) -> int:
    run_montecarlo(spec_from_args(MonteCarloSpec, args), args.out)
    return 0
