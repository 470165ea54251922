"""A tuning run as a typed spec: ``run_tune(TuneSpec(...), out_dir)`` tunes k1..k5, alpha and
beta by gradient descent through the simulation (what ``ftsmc tune`` runs).

Default task: the paper's plant with its model errors (0.2), random initial errors (ball of
0.3 rad and 0.3 rad/s) and random multisine forces (0-1 N), a 50 N m torque limit, a 0.5 s
horizon, and the settling-time budget T1 + T2 <= the paper's T0 = 0.829 s (paper (14) + (19)
of the starting gains) enforced at every iterate. Writes ``gains.toml`` (a full configuration:
``ftsmc simulate --config DIR/gains.toml``), ``history.csv``, ``report.json`` and figures;
``checkpoint.npz`` after every step, so a resumed run continues with the identical history.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import sys
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ftsmc_jax import controllers, study
from ftsmc_jax._output import write_json, write_text_atomic
from ftsmc_jax.bounds import paper_total_bound
from ftsmc_jax.builders import build_gains, build_setup
from ftsmc_jax.config import ConfigError, to_toml
from ftsmc_jax.forces import FAMILIES
from ftsmc_jax.simulator import simulator
from ftsmc_jax.scenarios import ScenarioDistribution

from .floor import cost_floor
from .objective import CostWeights, scenario_batch
from .parametrize import EXPONENTS, K_NAMES, gain_columns
from .tuner import TEST_SEED_OFFSET, Tuner, TunerOptions

MANIFEST = "tune_manifest.json"
# value_and_grad costs at most ~4 forward runs per step (``ftsmc bench``): the random-search
# baseline gets 4 candidate evaluations per gradient step, i.e. at least the same compute.
BASELINE_EVALS_PER_STEP = 4


@dataclasses.dataclass(frozen=True)
class TuneSpec(study.ConfiguredSpec):
    """Everything that determines a tuning run (field names = the ``ftsmc tune`` options)."""

    steps: int = 30                         # optimiser steps
    batch: int = 8                          # scenarios per step
    seed: int = 0
    budget: float | None = None             # s; None: the paper's T0 of the starting gains
    no_budget: bool = False                 # tune without a settling-time budget
    bound: str = "paper"                    # the budget's bound: "paper" | "exact"
    torque_limit: float = 50.0              # N m; 0: none
    lr: float = 0.1                         # Adam learning rate
    t_final: float = 0.5                    # horizon, s
    e0: float = 0.3                         # initial error ball radius, rad
    de0: float = 0.3                        # initial error-rate radius, rad/s
    force: str = "multisine"                # force family
    force_amplitude: tuple[float, float] = (0.0, 1.0)   # N
    plant_error: tuple[float, float] = (0.2, 0.2)       # model-error fractions (the paper's)
    fixed_batch: bool = False               # the same training batch every step
    val_every: int = 5
    patience: int = 4
    effort_weight: float = 0.0              # per (N m)^2 s
    variation_weight: float = 0.0           # per N m
    limit_weight: float | None = None       # per (N m)^2 s; None: balanced (objective.py)
    held_out: int = 4                       # held-out batches
    baseline: int | None = None             # random-search candidates; None: 4 per step
    resume: bool = False                    # continue the run in the output folder

    def check(self) -> None:
        """Raise ConfigError (one line naming the option) for the first invalid field."""
        for name in ("steps", "batch", "val_every", "patience", "held_out"):
            study.check_int(getattr(self, name), name, minimum=1)
        study.check_int(self.seed, "seed", minimum=0)
        if self.budget is not None:
            study.check_number(self.budget, "budget", above=0)
        study.check_choice(self.bound, "bound", ("paper", "exact"), "bound")
        for name in ("torque_limit", "e0", "de0", "effort_weight", "variation_weight"):
            study.check_number(getattr(self, name), name, at_least=0)
        study.check_number(self.lr, "lr", above=0)
        study.check_number(self.t_final, "t_final", above=0)
        if self.limit_weight is not None:
            study.check_number(self.limit_weight, "limit_weight", at_least=0)
        study.check_choice(self.force, "force", FAMILIES, "force family")
        study.check_range(self.force_amplitude, "force_amplitude", at_least=0)
        study.check_range(self.plant_error, "plant_error", above=-1)
        if self.baseline is not None:
            study.check_int(self.baseline, "baseline", minimum=0)


@dataclasses.dataclass(frozen=True)
class TuneResult:
    out_dir: Path
    report: dict            # what report.json holds
    gains: object           # the tuned ``Gains``
    held_out_cost: dict     # {"initial": ..., "tuned": ..., "random_search": ...}


#: the tuner's own default: the fixed grid. Reverse mode through the error-controlled loop is
#: a scan over ``max_steps`` checkpointed attempts, each one costing a step whether or not
#: the trajectory still needs it (docs/model.md §6; BENCHMARKS.md, error control)
TUNE_BASE = {"simulation": {"method": "rk4"}}


def resolved_config(spec: TuneSpec) -> dict:
    """The configuration of a tuning run: the base plus the run's horizon and torque limit,
    on the fixed grid unless the configuration chooses the method."""
    return spec.source.resolve(values={"simulation.t_final": spec.t_final,
                                       "controller.torque_limit": spec.torque_limit},
                               base=TUNE_BASE)


def manifest(spec: TuneSpec, cfg: dict) -> dict:
    """What a resumed run must share with the run in its folder. The keys are those of the
    first version (the parsed arguments with the command's name, the resolved configuration
    in place of its path), so that runs written by it still resume. The configuration comes
    last: a resume that changed ``--t-final`` is refused naming ``t_final``, not the
    configuration it also changed."""
    plain = {k: v for k, v in study.as_plain(spec).items() if k not in ("resume", "config")}
    return study.as_plain({**plain, "command": "tune", "config": cfg})


def build_tuner(spec: TuneSpec, cfg: dict):
    """The Tuner of ``spec`` on the resolved configuration, and the budget in force (None
    without one)."""
    setup = build_setup(cfg)
    budget = None if spec.no_budget else (
        spec.budget if spec.budget is not None
        else float(paper_total_bound(build_gains(cfg, jnp.float64))))
    # the horizon is the configuration's, which resolved_config set to spec.t_final
    dist = ScenarioDistribution.from_config(cfg, region="ball", e0=spec.e0, de0=spec.de0,
                                            force=spec.force,
                                            force_amplitude=spec.force_amplitude,
                                            plant_error=spec.plant_error)
    opts = TunerOptions(steps=spec.steps, batch=spec.batch, seed=spec.seed, lr=spec.lr,
                        budget=budget, bound_kind=spec.bound,
                        fresh_batches=not spec.fixed_batch, val_every=spec.val_every,
                        patience=spec.patience, limit_weight=spec.limit_weight,
                        weights=CostWeights(spec.effort_weight, spec.variation_weight))
    return Tuner(setup, dist, opts), budget


def history_csv(history) -> str:
    buf = io.StringIO()
    fields = list(history[0].keys())
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                    for k, v in row.items()})
    return buf.getvalue()


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_tune(spec: TuneSpec, out_dir, log: Callable[[str], None] = _stderr) -> TuneResult:
    """Tune the gains of ``spec`` into ``out_dir`` (resumed when ``spec.resume`` and the
    folder holds the same run); progress lines go to ``log``."""
    spec.check()
    cfg = resolved_config(spec)
    kind = cfg["controller"]["kind"]
    if not controllers.lookup(kind).has_fixed_time_gains:
        raise ConfigError(f"controller.kind: the tuner tunes the FTSMC gains; {kind} has none")
    out = Path(out_dir)
    study.prepare_output(out, manifest(spec, cfg), resume=spec.resume,
                         manifest_path=out / MANIFEST, what="tuning run")
    study.enable_precision()

    tuner, budget = build_tuner(spec, cfg)
    setup = tuner.setup
    ckpt = out / "checkpoint.npz"
    state = tuner.load(ckpt) if (spec.resume and ckpt.exists()) else tuner.initial_state()
    log(f"ftsmc tune: {spec.steps} steps x {spec.batch} scenarios x {spec.t_final:g} s, "
        f"torque limit {spec.torque_limit:g} N m, budget "
        + ("none" if budget is None else f"{budget:.4f} s ({spec.bound} bound)")
        + (f", penalty weight {tuner.limit_weight:.3g}" if tuner.limit_weight else "")
        + (f"; resuming at step {state['step']}" if state["step"] else ""))
    t0 = time.perf_counter()

    def progress(row, st):
        val = "" if row["val_loss"] is None else f", val {row['val_loss']:.4g}"
        log(f"  step {row['step'] + 1:3d}/{spec.steps}: loss {row['loss']:.4g}, "
            f"|grad| {row['grad_norm']:.3g}, bound {row['bound']:.4f} s{val} "
            f"({time.perf_counter() - t0:.0f} s)")
        write_text_atomic(out / "history.csv", history_csv(st["history"]))

    state = tuner.run(state, ckpt, progress)
    tune_s = time.perf_counter() - t0
    if state["stopped_early"]:
        log(f"  stopped early after step {state['step']}: no validation improvement")

    n_base = spec.baseline if spec.baseline is not None else \
        BASELINE_EVALS_PER_STEP * len(state["history"])
    log(f"  random-search baseline: {n_base} candidates")
    t1 = time.perf_counter()
    base_score, base_gains = tuner.random_search(n_base, spec.seed + 7) if n_base else (None,
                                                                                        None)
    base_s = time.perf_counter() - t1

    g_start = setup.system.gains
    g_tuned = tuner.gains(state["best_u"])
    test = {name: tuner.mean_cost(g, TEST_SEED_OFFSET, spec.held_out)
            for name, g in (("initial", g_start), ("tuned", g_tuned))
            + ((("random_search", base_gains),) if base_gains is not None else ())}
    train = {name: tuner.mean_cost(g, 0, 1) for name, g in
             (("initial", g_start), ("tuned", g_tuned))}
    peaks = _peaks_and_traces(tuner, g_start, g_tuned)
    floor = _held_out_floor(tuner, spec) if setup.system.torque_limited else None
    report = {
        "budget": budget, "bound_kind": spec.bound,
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
        "gains": {"initial": gain_columns(g_start), "tuned": gain_columns(g_tuned),
                  **({"random_search": gain_columns(base_gains)} if base_gains is not None
                     else {})},
        "steps_run": len(state["history"]), "stopped_early": state["stopped_early"],
        "best_validation_cost": state["best_val"],
        "random_search": {"candidates": n_base, "best_train_batch_score": base_score},
        "timing_s": {"tuning": tune_s, "random_search": base_s},
    }
    tuned_cfg = json.loads(json.dumps(cfg))
    for k, v in _nested_gains(g_tuned).items():
        tuned_cfg["controller"][k] = v

    write_text_atomic(out / "gains.toml", to_toml(tuned_cfg))
    write_text_atomic(out / "history.csv", history_csv(state["history"]))
    write_json(out / "report.json", report)
    from .figures import write_figures     # matplotlib, only once there is something to draw

    write_figures(out, state["history"], peaks, g_start, g_tuned)
    log(f"  held-out cost: initial {test['initial']:.4g}, tuned {test['tuned']:.4g} "
        f"({report['held_out_improvement']:.2f}x better)"
        + (f", random search {test['random_search']:.4g}" if "random_search" in test else "")
        + (f"; floor for any controller {floor:.4g} ({test['initial'] / floor:.2f}x at most)"
           if floor else ""))
    log(f"  wrote {out_dir}: gains.toml, history.csv, report.json, figures")
    return TuneResult(out_dir=out, report=report, gains=g_tuned, held_out_cost=test)


def _nested_gains(g) -> dict:
    """The gains as the configuration's ``[controller]`` keys (k per joint as lists)."""
    return {k: np.asarray(getattr(g, k)).tolist() for k in K_NAMES + EXPONENTS}


def _held_out_floor(tuner, spec: TuneSpec):
    """Mean over the held-out scenarios of the floor under the ISE that no controller beats
    with this torque limit (also a floor of the cost with effort or variation weights: those
    terms are >= 0). None for arms other than two links (the bound is closed-form)."""
    if tuner.setup.system.arm.masses.shape != (2,):
        return None
    floors = [cost_floor(tuner.setup.system, batch, spec.t_final)
              for batch in tuner.batches(TEST_SEED_OFFSET, spec.held_out)]
    return float(np.mean(np.concatenate(floors)))


def _peaks_and_traces(tuner, g_start, g_tuned):
    """Held-out scenario 0 simulated with both gain sets (figure and peak torques)."""
    sim = jax.jit(simulator(tuner.setup, save=True))
    scen = scenario_batch(tuner.dist, tuner.setup.system, tuner.opts.seed + TEST_SEED_OFFSET,
                          0, 1)
    one = jax.tree_util.tree_map(lambda a: a[0], scen)
    out = {}
    for name, g in (("initial", g_start), ("tuned", g_tuned)):
        r = sim(tuner.setup.system.with_gains(g), one)
        tr = r.trajectory
        out[name] = {"t": np.asarray(tr.t), "e": np.asarray(tr.outputs.e),
                     "tau": np.asarray(tr.outputs.tau),
                     "peak": np.asarray(r.metrics.peak_torque).tolist()}
    return out
