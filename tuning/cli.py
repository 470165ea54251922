"""``ftsmc tune``: tune k1..k5, alpha and beta by gradient descent through the simulation.

Default task: the paper's plant with its model errors (0.2), random initial errors (ball of
0.3 rad and 0.3 rad/s) and random multisine forces (0-1 N), a 50 N m torque limit, a 0.5 s
horizon, and the settling-time budget T1 + T2 <= the paper's T0 = 0.829 s (paper formulas)
enforced at every iterate. Writes ``gains.toml`` (a full configuration: ``ftsmc simulate
--config DIR/gains.toml``), ``history.csv``, ``report.json`` and figures; ``checkpoint.npz``
after every step, so ``--resume`` continues with the identical history.
"""
from __future__ import annotations

import csv
import io
import json
import sys
import time
from pathlib import Path

from ftsmc_jax._output import first_difference, write_text_atomic
from ftsmc_jax.config import ConfigError

MANIFEST = "tune_manifest.json"
# value_and_grad costs at most ~4 forward runs per step (``ftsmc bench``): the random-search
# baseline gets 4 candidate evaluations per gradient step, i.e. at least the same compute.
BASELINE_EVALS_PER_STEP = 4


def add_arguments(p):
    p.add_argument("--config", metavar="FILE", help="TOML base configuration (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--steps", type=int, default=30, help="optimiser steps (30)")
    p.add_argument("--batch", type=int, default=8, help="scenarios per step (8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--budget", type=float, default=None,
                   help="settling-time budget max_i(T1_i + T2_i) <= T, s (default: the paper's "
                        "T0 of the starting gains)")
    p.add_argument("--no-budget", action="store_true", help="tune without a budget")
    p.add_argument("--bound", default="paper", help="budget on the paper's bound or the "
                   "exact one: paper | exact (paper)")
    p.add_argument("--torque-limit", type=float, default=50.0, help="N m (50; 0 = none)")
    p.add_argument("--lr", type=float, default=0.1, help="Adam learning rate (0.1)")
    p.add_argument("--t-final", type=float, default=0.5, help="horizon, s (0.5)")
    p.add_argument("--e0", type=float, default=0.3, help="initial error ball radius, rad")
    p.add_argument("--de0", type=float, default=0.3, help="initial error-rate radius, rad/s")
    p.add_argument("--force", default="multisine", help="force family (multisine)")
    p.add_argument("--force-amplitude", type=float, nargs=2, default=(0.0, 1.0))
    p.add_argument("--plant-error", type=float, nargs=2, default=(0.2, 0.2),
                   help="range of the model-error fractions (0.2 0.2: the paper's)")
    p.add_argument("--fixed-batch", action="store_true",
                   help="the same training batch every step (default: a fresh one)")
    p.add_argument("--val-every", type=int, default=5)
    p.add_argument("--patience", type=int, default=4)
    p.add_argument("--effort-weight", type=float, default=0.0, help="per (N m)^2 s")
    p.add_argument("--variation-weight", type=float, default=0.0, help="per N m")
    p.add_argument("--limit-weight", type=float, default=None,
                   help="weight of the torque-above-limit penalty in the gradient's surrogate, "
                        "per (N m)^2 s (default: balanced, the penalty starts at 10x the ISE)")
    p.add_argument("--held-out", type=int, default=4, help="held-out batches (4)")
    p.add_argument("--baseline", type=int, default=None,
                   help="random-search candidates (default: 4 per gradient step)")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")


def _check(args):
    from ftsmc_jax.forces import FAMILIES

    def bad(option, rule):
        raise ConfigError(f"--{option}: {rule}")

    for name in ("steps", "batch", "val_every", "patience", "held_out"):
        if getattr(args, name) < 1:
            bad(name.replace("_", "-"), f"must be >= 1, got {getattr(args, name)}")
    if args.seed < 0:
        bad("seed", f"must be >= 0, got {args.seed}")
    finite = lambda x: x == x and abs(x) != float("inf")  # noqa: E731
    if args.budget is not None and not (finite(args.budget) and args.budget > 0):
        bad("budget", f"must be a finite number > 0, got {args.budget}")
    if args.bound not in ("paper", "exact"):
        bad("bound", f"must be paper or exact, got {args.bound!r}")
    if not (finite(args.torque_limit) and args.torque_limit >= 0):
        bad("torque-limit", f"must be a finite number >= 0, got {args.torque_limit}")
    if not (finite(args.lr) and args.lr > 0):
        bad("lr", f"must be a finite number > 0, got {args.lr}")
    if not (finite(args.t_final) and args.t_final > 0):
        bad("t-final", f"must be > 0, got {args.t_final}")
    if args.limit_weight is not None and not (finite(args.limit_weight)
                                              and args.limit_weight >= 0):
        bad("limit-weight", f"must be a finite number >= 0, got {args.limit_weight}")
    for name in ("e0", "de0", "effort_weight", "variation_weight"):
        v = getattr(args, name)
        if not (finite(v) and v >= 0):
            bad(name.replace("_", "-"), f"must be a finite number >= 0, got {v}")
    if args.force not in FAMILIES:
        bad("force", f"unknown force family {args.force!r} (known: {', '.join(FAMILIES)})")
    lo, hi = args.force_amplitude
    if not (finite(lo) and finite(hi) and 0 <= lo <= hi):
        bad("force-amplitude", f"need 0 <= LO <= HI, got {lo} {hi}")
    lo, hi = args.plant_error
    if not (finite(lo) and finite(hi) and -1 < lo <= hi):
        bad("plant-error", f"need -1 < LO <= HI, got {lo} {hi}")
    if args.baseline is not None and args.baseline < 0:
        bad("baseline", f"must be >= 0, got {args.baseline}")


def _manifest(args, cfg):
    keep = {k: v for k, v in vars(args).items() if k not in ("out", "resume", "func")}
    return json.loads(json.dumps({**keep, "config": cfg}, default=list))


def _prepare(args, manifest):
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {args.out}: exists and is not a directory")
    path = out / MANIFEST
    if path.exists():
        if not args.resume:
            raise ConfigError(f"--out {args.out}: holds a tuning run; add --resume or choose "
                              "another folder")
        old = json.loads(path.read_text())
        changed = first_difference(old, manifest)
        if changed is not None:
            raise ConfigError(f"--resume: option {changed!r} differs from the run in "
                              f"{args.out} ({old.get(changed)!r} there)")
        return
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def history_csv(history) -> str:
    buf = io.StringIO()
    fields = list(history[0].keys())
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                    for k, v in row.items()})
    return buf.getvalue()


def run(args) -> int:
    _check(args)
    cfg = resolved_config(args)
    if cfg["controller"]["kind"] == "ntsmc":
        raise ConfigError("controller.kind: the tuner tunes the FTSMC gains; ntsmc has none")
    manifest = _manifest(args, cfg)
    _prepare(args, manifest)

    import jax

    jax.config.update("jax_enable_x64", True)
    from ftsmc_jax.config import to_toml
    from .tuner import TEST_SEED_OFFSET

    tuner, budget = build_tuner(args, cfg)
    setup = tuner.setup
    out = Path(args.out)
    ckpt = out / "checkpoint.npz"
    state = tuner.load(ckpt) if (args.resume and ckpt.exists()) else tuner.initial_state()
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    say(f"ftsmc tune: {args.steps} steps x {args.batch} scenarios x {args.t_final:g} s, "
        f"torque limit {args.torque_limit:g} N m, budget "
        + ("none" if budget is None else f"{budget:.4f} s ({args.bound} bound)")
        + (f", penalty weight {tuner.limit_weight:.3g}" if tuner.limit_weight else "")
        + (f"; resuming at step {state['step']}" if state["step"] else ""))
    t0 = time.perf_counter()

    def progress(row, st):
        val = "" if row["val_loss"] is None else f", val {row['val_loss']:.4g}"
        say(f"  step {row['step'] + 1:3d}/{args.steps}: loss {row['loss']:.4g}, "
            f"|grad| {row['grad_norm']:.3g}, bound {row['bound']:.4f} s{val} "
            f"({time.perf_counter() - t0:.0f} s)")
        write_text_atomic(out / "history.csv", history_csv(st["history"]))

    state = tuner.run(state, ckpt, progress)
    tune_s = time.perf_counter() - t0
    if state["stopped_early"]:
        say(f"  stopped early after step {state['step']}: no validation improvement")

    n_base = args.baseline if args.baseline is not None else \
        BASELINE_EVALS_PER_STEP * len(state["history"])
    say(f"  random-search baseline: {n_base} candidates")
    t1 = time.perf_counter()
    base_score, base_gains = tuner.random_search(n_base, args.seed + 7) if n_base else (None,
                                                                                        None)
    base_s = time.perf_counter() - t1

    g_start = setup.system.gains
    g_tuned = tuner.gains(state["best_u"])
    test = {name: tuner.mean_cost(g, TEST_SEED_OFFSET, args.held_out)
            for name, g in (("initial", g_start), ("tuned", g_tuned))
            + ((("random_search", base_gains),) if base_gains is not None else ())}
    train = {name: tuner.mean_cost(g, 0, 1) for name, g in
             (("initial", g_start), ("tuned", g_tuned))}
    peaks = _peaks_and_traces(tuner, g_start, g_tuned)
    floor = _held_out_floor(tuner, args) if setup.system.torque_limited else None
    report = {
        "budget": budget, "bound_kind": args.bound,
        "limit_weight": tuner.limit_weight,
        "held_out_cost": test, "train_cost_first_batch": train,
        "held_out_improvement": test["initial"] / test["tuned"],
        "tuned_vs_random_search": (test["random_search"] / test["tuned"]
                                   if "random_search" in test else None),
        # what no controller can beat under the torque limit (tuning/floor.py)
        "held_out_floor": floor,
        "largest_possible_improvement": (test["initial"] / floor if floor else None),
        "bounds": {"initial": tuner.bound(g_start), "tuned": tuner.bound(g_tuned),
                   **({"random_search": tuner.bound(base_gains)} if base_gains is not None
                      else {})},
        "peak_torque_held_out_scenario": {k: v["peak"] for k, v in peaks.items()},
        "gains": {"initial": _cols(g_start), "tuned": _cols(g_tuned),
                  **({"random_search": _cols(base_gains)} if base_gains is not None else {})},
        "steps_run": len(state["history"]), "stopped_early": state["stopped_early"],
        "best_validation_cost": state["best_val"],
        "random_search": {"candidates": n_base, "best_train_batch_score": base_score},
        "timing_s": {"tuning": tune_s, "random_search": base_s},
    }
    tuned_cfg = json.loads(json.dumps(cfg))
    for k, v in _cols_nested(g_tuned).items():
        tuned_cfg["controller"][k] = v
    from ftsmc_jax._output import write_json

    write_text_atomic(out / "gains.toml", to_toml(tuned_cfg))
    write_text_atomic(out / "history.csv", history_csv(state["history"]))
    write_json(out / "report.json", report)
    from .figures import write_figures

    write_figures(out, state["history"], peaks, g_start, g_tuned)
    say(f"  held-out cost: initial {test['initial']:.4g}, tuned {test['tuned']:.4g} "
        f"({report['held_out_improvement']:.2f}x better)"
        + (f", random search {test['random_search']:.4g}" if "random_search" in test else "")
        + (f"; floor for any controller {floor:.4g} ({test['initial'] / floor:.2f}x at most)"
           if floor else ""))
    say(f"  wrote {args.out}: gains.toml, history.csv, report.json, figures")
    return 0


def _cols(g):
    from .parametrize import gain_columns

    return gain_columns(g)


def _cols_nested(g):
    import numpy as np

    from .parametrize import EXPONENTS, K_NAMES

    return {k: np.asarray(getattr(g, k)).tolist() for k in K_NAMES + EXPONENTS}


def _held_out_floor(tuner, args):
    """Mean over the held-out scenarios of the floor under the ISE that no controller beats
    with this torque limit (also a floor of the cost with effort or variation weights: those
    terms are >= 0). None for arms other than two links (the bound is closed-form)."""
    import numpy as np

    from .floor import cost_floor
    from .tuner import TEST_SEED_OFFSET

    if tuner.setup.system.arm.masses.shape != (2,):
        return None
    floors = [cost_floor(tuner.setup.system, batch, args.t_final)
              for batch in tuner.batches(TEST_SEED_OFFSET, args.held_out)]
    return float(np.mean(np.concatenate(floors)))


def _peaks_and_traces(tuner, g_start, g_tuned):
    """Held-out scenario 0 simulated with both gain sets (figure and peak torques)."""
    import jax
    import numpy as np

    from ftsmc_jax.rollout import make_simulator
    from .objective import scenario_batch
    from .tuner import TEST_SEED_OFFSET

    sim = jax.jit(make_simulator(tuner.setup.grid, tuner.setup.metric_config, save=True))
    scen = scenario_batch(tuner.dist, tuner.setup.system, tuner.opts.seed + TEST_SEED_OFFSET,
                          0, 1)
    one = jax.tree_util.tree_map(lambda a: a[0], scen)
    out = {}
    for name, g in (("initial", g_start), ("tuned", g_tuned)):
        r = sim(tuner.setup.system.replace(gains=g), one)
        tr = r.trajectory
        out[name] = {"t": np.asarray(tr.t), "e": np.asarray(tr.outputs.e),
                     "tau": np.asarray(tr.outputs.tau),
                     "peak": np.asarray(r.metrics.peak_torque).tolist()}
    return out


def build_tuner(args, cfg):
    """The Tuner of parsed ``ftsmc tune`` arguments on the resolved configuration, and the
    budget in force (None without one)."""
    import jax.numpy as jnp

    from ftsmc_jax.bounds import paper_total_bound
    from ftsmc_jax.config import build_gains, build_setup
    from ftsmc_jax.scenarios import ScenarioDistribution
    from .objective import CostWeights
    from .tuner import Tuner, TunerOptions

    setup = build_setup(cfg)
    budget = None if args.no_budget else (
        args.budget if args.budget is not None
        else float(paper_total_bound(build_gains(cfg, jnp.float64))))
    d = cfg["disturbance"]
    dist = ScenarioDistribution(region="ball", e0=args.e0, de0=args.de0, force=args.force,
                                force_amplitude=tuple(args.force_amplitude),
                                plant_error=tuple(args.plant_error),
                                components=d["components"],
                                frequency_band=tuple(d["frequency_band"]), steps=d["steps"],
                                t_final=args.t_final)
    opts = TunerOptions(steps=args.steps, batch=args.batch, seed=args.seed, lr=args.lr,
                        budget=budget, bound_kind=args.bound,
                        fresh_batches=not args.fixed_batch, val_every=args.val_every,
                        patience=args.patience, limit_weight=args.limit_weight,
                        weights=CostWeights(args.effort_weight, args.variation_weight))
    return Tuner(setup, dist, opts), budget


def resolved_config(args):
    """The configuration of a tuning run: the base plus the run's horizon and torque limit."""
    from ftsmc_jax.config import resolve_config

    overrides = list(args.overrides) + [f"simulation.t_final={args.t_final!r}",
                                        f"controller.torque_limit={args.torque_limit!r}"]
    return resolve_config(args.config, overrides)
