"""``ftsmc fixed-time``: the empirical check of the fixed-time claim
(``ftsmc_experiments.fixed_time``: the options are the fields of ``FixedTimeSpec``)."""
from __future__ import annotations

from ftsmc_jax import controllers

from ..fixed_time import FixedTimeSpec, run_fixed_time
from . import add_config_options, defaults, spec_from_args

D = defaults(FixedTimeSpec)


def add_arguments(p):
    add_config_options(p)
    p.add_argument("--n", type=int, default=D["n"],
                   help=f"initial errors per controller and plant ({D['n']})")
    p.add_argument("--e0-min", type=float, default=D["e0_min"],
                   help=f"smallest |e0| (rad, {D['e0_min']:g})")
    p.add_argument("--e0-max", type=float, default=D["e0_max"],
                   help=f"largest |e0| (rad, {D['e0_max']:g})")
    p.add_argument("--seed", type=int, default=D["seed"],
                   help=f"seed of the directions ({D['seed']})")
    p.add_argument("--t-final", type=float, default=D["t_final"],
                   help=f"horizon, s ({D['t_final']:g})")
    p.add_argument("--band", type=float, default=D["band"],
                   help=f"settling band: |e_i| below it for good, rad ({D['band']:g}: above "
                        "the 1.6e-3 rad steady-state error of ftsmc on the uncertain plant)")
    p.add_argument("--reach-band", type=float, default=D["reach_band"],
                   help="the surface counts as reached when |S_i| <= this "
                        f"({D['reach_band']:g})")
    known = controllers.names()
    p.add_argument("--controllers", nargs="+", default=list(known),
                   help=f"which of {', '.join(known)} (all)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")


def run(args) -> int:
    run_fixed_time(spec_from_args(FixedTimeSpec, args), args.out)
    return 0
