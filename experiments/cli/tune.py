"""``ftsmc tune``: tune k1..k5, alpha and beta by gradient descent through the simulation
(``ftsmc_tuning.study``: the options are the fields of ``TuneSpec``)."""
from __future__ import annotations

from ftsmc_tuning.study import LR_WITH_LIMIT, LR_WITHOUT_LIMIT, TuneSpec, run_tune

from . import add_config_options, spec_from_args

D = TuneSpec()   # the defaults


def add_arguments(p):
    add_config_options(p)
    p.add_argument("--steps", type=int, default=D.steps, help=f"optimiser steps ({D.steps})")
    p.add_argument("--batch", type=int, default=D.batch,
                   help=f"scenarios per step ({D.batch})")
    p.add_argument("--seed", type=int, default=D.seed)
    p.add_argument("--budget", type=float, default=D.budget,
                   help="settling-time budget max_i(T1_i + T2_i) <= T, s (default: the paper's "
                        "T0 of the starting gains)")
    p.add_argument("--no-budget", action="store_true", help="tune without a budget")
    p.add_argument("--bound", default=D.bound, help="budget on the paper's bound or the "
                   f"exact one: paper | exact ({D.bound})")
    p.add_argument("--torque-limit", type=float, default=D.torque_limit,
                   help=f"N m ({D.torque_limit:g}; 0 = none)")
    p.add_argument("--lr", type=float, default=D.lr,
                   help=f"Adam learning rate ({LR_WITH_LIMIT:g} with a torque limit, "
                   f"{LR_WITHOUT_LIMIT:g} without)")
    p.add_argument("--t-final", type=float, default=D.t_final,
                   help=f"horizon, s ({D.t_final:g})")
    p.add_argument("--e0", type=float, default=D.e0, help="initial error ball radius, rad")
    p.add_argument("--de0", type=float, default=D.de0, help="initial error-rate radius, rad/s")
    p.add_argument("--force", default=D.force, help=f"force family ({D.force})")
    p.add_argument("--force-amplitude", type=float, nargs=2, default=D.force_amplitude)
    p.add_argument("--plant-error", type=float, nargs=2, default=D.plant_error,
                   help="range of the model-error fractions (%g %g: the paper's)"
                        % D.plant_error)
    p.add_argument("--fixed-batch", action="store_true",
                   help="the same training batch every step (default: a fresh one)")
    p.add_argument("--val-every", type=int, default=D.val_every)
    p.add_argument("--patience", type=int, default=D.patience)
    p.add_argument("--effort-weight", type=float, default=D.effort_weight,
                   help="per (N m)^2 s")
    p.add_argument("--variation-weight", type=float, default=D.variation_weight,
                   help="per N m")
    p.add_argument("--limit-weight", type=float, default=D.limit_weight,
                   help="weight of the torque-above-limit penalty in the gradient's surrogate, "
                        "per (N m)^2 s (default: balanced, the penalty starts at 10x the ISE)")
    p.add_argument("--held-out", type=int, default=D.held_out,
                   help=f"held-out batches ({D.held_out})")
    p.add_argument("--baseline", type=int, default=D.baseline,
                   help="random-search candidates (default: as many as the gradient run's "
                        "wall time allows; 0: no random search)")
    p.add_argument("--baselines", type=_names, default=D.baselines,
                   help="gradient-free methods run for the gradient run's wall time, comma-"
                        f"separated, or none ({','.join(D.baselines)})")
    p.add_argument("--baseline-seconds", type=float, default=D.baseline_seconds,
                   help="wall time of each baseline, s (default: the gradient run's, "
                        "compilation included)")
    p.add_argument("--risk", default=D.risk,
                   help="the objective over scenarios: mean, or cvar:A, the mean of the "
                        f"worst 1 - A of them ({D.risk})")
    p.add_argument("--no-tail-screen", dest="tail_screen", action="store_false",
                   help="with --risk cvar:A, differentiate through the batch itself (default: "
                        "rank batch / (1 - A) scenarios by a forward pass and differentiate "
                        "through the batch worst)")
    p.add_argument("--verify", type=int, default=D.verify,
                   help="held-out Monte Carlo scenarios run with the starting and the tuned "
                        f"gains ({D.verify}; 0: none)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")


def _names(text: str) -> tuple[str, ...]:
    return () if text == "none" else tuple(n for n in text.split(",") if n)


def run(args) -> int:
    run_tune(spec_from_args(TuneSpec, args), args.out)
    return 0
