"""A tuning run as a typed spec: ``run_tune(TuneSpec(...), out_dir)`` tunes k1..k5, alpha and
beta by gradient descent through the simulation (what ``ftsmc tune`` runs).

Default task: the paper's plant with its model errors (0.2), random initial errors (ball of
0.3 rad and 0.3 rad/s) and random multisine forces (0-1 N), a 50 N m torque limit, a 0.5 s
horizon, and the settling-time budget T1 + T2 <= the paper's T0 = 0.829 s (paper (14) + (19)
of the starting gains) enforced at every iterate. Then the gradient-free baselines
(tuning/blackbox.py: CMA-ES and random search), each for the gradient run's wall time; every
method's answer scored on the held-out set at a few points of its run; and a Monte Carlo
verification of the starting and the tuned gains (tuning/verify.py). Writes ``gains.toml`` (a
full configuration: ``ftsmc simulate --config DIR/gains.toml``), the baselines' gains,
``history.csv``, ``report.json``, ``report.md`` and figures; ``checkpoint.npz`` after every
step, so a resumed run continues with the identical history (the baselines, run for a wall
time, are run again).
"""
from __future__ import annotations

import copy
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
from ftsmc_jax._process_cache import ProcessCache
from ftsmc_jax.bounds import paper_total_bound
from ftsmc_jax.builders import build_gains, build_setup, check_batch_fits
from ftsmc_jax.config import ConfigError, to_toml
from ftsmc_jax.forces import FAMILIES
from ftsmc_jax.montecarlo import check_fits
from ftsmc_jax.scenarios import ScenarioDistribution

from . import blackbox
from .blackbox import SearchResult, Snapshot
from .floor import cost_floor
from .objective import CostWeights, scenario_batch
from .parametrize import EXPONENTS, K_NAMES, PARAMETRIZATION, gain_columns, gains_from_columns
from .risk import parse_risk
from .tuner import TEST_SEED_OFFSET, Tuner, TunerOptions
from .verify import report_table, verify

MANIFEST = "tune_manifest.json"
#: the gradient-free baselines (tuning/blackbox.py), each run for the gradient method's wall
#: time
BASELINES = ("cma_es", "random_search")
#: fields added after the first version: left out of the manifest at their defaults, so that
#: runs written before them still resume
LATER_FIELDS = {"risk": "mean", "baselines": BASELINES, "verify": 1024,
                "baseline_seconds": None, "tail_screen": True}
#: Adam's default learning rate, with and without a torque limit (BENCHMARKS.md, "Both tasks
#: measured again"). With the limit the gradient is the surrogate's (objective.py), whose
#: minimum is not the clipped plant's, and larger steps leave it (0.2 diverges on it); without
#: it the gradient is exact, and at 0.3 it ties with CMA-ES at equal time (at 0.1 it lost
#: 1.35-2.29x).
LR_WITH_LIMIT, LR_WITHOUT_LIMIT = 0.1, 0.3


def default_lr(torque_limit: float) -> float:
    return LR_WITH_LIMIT if torque_limit > 0 else LR_WITHOUT_LIMIT


#: points of each method's held-out cost-against-time curve (each costs one held-out
#: evaluation, outside the methods' budgets)
CURVE_POINTS = 5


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
    lr: float | None = None                 # Adam learning rate; None: default_lr(...)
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
    baseline: int | None = None             # random-search candidates; None: equal wall time
    resume: bool = False                    # continue the run in the output folder
    risk: str = "mean"                      # "mean" | "cvar:A" (tuning/risk.py)
    baselines: tuple[str, ...] = BASELINES  # gradient-free methods run at equal wall time
    verify: int = 1024                      # held-out Monte Carlo scenarios; 0: none
    baseline_seconds: float | None = None   # s per baseline; None: the gradient run's time
    tail_screen: bool = True                # with a tail risk, rank a larger draw (risk.py)

    def check(self) -> None:
        """Raise ConfigError (one line naming the option) for the first invalid field."""
        for name in ("steps", "batch", "val_every", "patience", "held_out"):
            study.check_int(getattr(self, name), name, minimum=1)
        study.check_int(self.seed, "seed", minimum=0, maximum=study.SEED_MAX)
        if self.budget is not None:
            study.check_number(self.budget, "budget", above=0)
        study.check_choice(self.bound, "bound", ("paper", "exact"), "bound")
        for name in ("torque_limit", "e0", "de0", "effort_weight", "variation_weight"):
            study.check_number(getattr(self, name), name, at_least=0)
        if self.lr is not None:
            study.check_number(self.lr, "lr", above=0)
        study.check_number(self.t_final, "t_final", above=0)
        if self.limit_weight is not None:
            study.check_number(self.limit_weight, "limit_weight", at_least=0)
        study.check_choice(self.force, "force", FAMILIES, "force family")
        study.check_range(self.force_amplitude, "force_amplitude", at_least=0)
        study.check_range(self.plant_error, "plant_error", above=-1)
        if self.baseline is not None:
            study.check_int(self.baseline, "baseline", minimum=0)
        try:
            parse_risk(self.risk)
        except ValueError as e:
            study.fail("risk", str(e))
        for name in self.baselines:
            study.check_choice(name, "baselines", BASELINES, "baseline")
        study.check_int(self.verify, "verify", minimum=0)
        if not isinstance(self.tail_screen, bool):
            study.fail("tail_screen", f"expected true or false, got {self.tail_screen!r}")
        if self.baseline_seconds is not None:
            study.check_number(self.baseline_seconds, "baseline_seconds", above=0)
        # options that would be ignored: refused rather than silently without effect
        if self.budget is not None and self.no_budget:
            study.fail("no_budget", f"tunes without a budget, but --budget {self.budget:g} "
                       "sets one; give one of the two")
        if self.baseline is not None and "random_search" not in self.baselines:
            study.fail("baseline", "sets random search's candidates, but --baselines leaves "
                       "random search out")
        if self.baseline_seconds is not None and not self.baselines:
            study.fail("baseline_seconds", "times the baselines, but --baselines names none")
        if not self.tail_screen and parse_risk(self.risk).level is None:
            raise ConfigError(f"--no-tail-screen: turns off the tail screening of a tail risk; "
                              f"--risk {self.risk} has none")

    def resolved(self) -> "TuneSpec":
        """This spec with the task's default learning rate filled in (:func:`default_lr`),
        as the run's manifest and its tuner take it."""
        if self.lr is not None:
            return self
        return dataclasses.replace(self, lr=default_lr(self.torque_limit))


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
    in place of its path) and the name of the gains' map (tuning/parametrize.py): a run
    written with the first version's map is refused, naming ``parametrization``, since its
    checkpointed parameters mean other gains under this one. The configuration comes
    last: a resume that changed ``--t-final`` is refused naming ``t_final``, not the
    configuration it also changed."""
    spec = spec.resolved()      # the learning rate used, as the first version wrote it
    plain = {k: v for k, v in study.as_plain(spec).items() if k not in ("resume", "config")
             and not (k in LATER_FIELDS and v == study.as_plain(LATER_FIELDS[k])
                      # a tail-risk run written before tail screening did not screen:
                      # refused, naming tail_screen, rather than resumed with other steps
                      and not (k == "tail_screen" and spec.risk != "mean"))}
    return study.as_plain({**plain, "command": "tune", "parametrization": PARAMETRIZATION,
                           "config": cfg})


#: Tuners built in this process, by everything that determines their programs (the resolved
#: configuration, the scenario distribution and the options): ``build_tuner`` hands out copies
#: of them, so that a second run on the same settings (a resumed run, a notebook that tunes
#: again, the baselines' and tests' own tuners) reuses the traced and compiled programs
#: instead of tracing them again (~30 s of a small run's 40 s, measured).
_TUNERS = ProcessCache()


def build_tuner(spec: TuneSpec, cfg: dict):
    """The Tuner of ``spec`` on the resolved configuration, and the budget in force (None
    without one). Tuners of equal settings share their jitted programs (``_TUNERS``); each
    call returns its own copy, whose attributes can be replaced without touching the
    others."""
    budget = None if spec.no_budget else (
        spec.budget if spec.budget is not None
        else float(paper_total_bound(build_gains(cfg, jnp.float64))))
    # the horizon is the configuration's, which resolved_config set to spec.t_final
    dist = ScenarioDistribution.from_config(cfg, region="ball", e0=spec.e0, de0=spec.de0,
                                            force=spec.force,
                                            force_amplitude=spec.force_amplitude,
                                            plant_error=spec.plant_error)
    spec = spec.resolved()
    opts = TunerOptions(steps=spec.steps, batch=spec.batch, seed=spec.seed, lr=spec.lr,
                        budget=budget, bound_kind=spec.bound,
                        fresh_batches=not spec.fixed_batch, val_every=spec.val_every,
                        patience=spec.patience, limit_weight=spec.limit_weight,
                        weights=CostWeights(spec.effort_weight, spec.variation_weight),
                        risk=parse_risk(spec.risk), tail_screen=spec.tail_screen)
    # the frozen dataclasses' reprs hold every field (floats and tuples, no arrays)
    key = json.dumps(cfg, sort_keys=True) + repr((dist, opts))
    return copy.copy(_TUNERS.get(key, lambda: Tuner(build_setup(cfg), dist, opts))), budget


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
    dt = cfg["simulation"]["dt"]
    if spec.budget is not None and spec.budget < dt:
        # scaling the gains to a budget below one step overflows them (1e-300 s: NaN)
        study.fail("budget", f"must be at least simulation.dt ({dt:g} s): a settling time "
                   f"shorter than one step cannot be resolved, got {spec.budget:g}")
    out = Path(out_dir)
    # the gradient's stored states, and the verification studies that come last: their
    # sizes are refused before any tuning
    check_batch_fits(cfg, spec.batch, "--batch", gradient=True)
    if spec.tail_screen:    # the draw ranked per step runs forward at once
        check_batch_fits(cfg, parse_risk(spec.risk).screen_size(spec.batch), "--risk")
    check_fits(spec.verify, len(cfg["arm"]["masses"]), out, option="--verify")
    study.prepare_output(out, manifest(spec, cfg), resume=spec.resume,
                         manifest_path=out / MANIFEST, what="tuning run")
    study.enable_precision()
    t_start = time.perf_counter()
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
    tune_s = state["elapsed"][-1] if state["elapsed"] else 0.0
    if state["stopped_early"]:
        log(f"  stopped early after step {state['step']}: no validation improvement")
    g_start = setup.system.gains
    g_tuned = tuner.gains(state["best_u"])
    searches = {"gradient": gradient_search(tuner, state, g_tuned)}
    searches.update(run_baselines(tuner, spec, spec.baseline_seconds or tune_s, log))

    log(f"  held-out cost against time: {CURVE_POINTS} points per method")
    t_curves = time.perf_counter()
    initial = tuner.set_cost(g_start, TEST_SEED_OFFSET, spec.held_out)
    curves = {name: held_out_curve(tuner, r, spec.held_out, initial)
              for name, r in searches.items()}
    test = {"initial": initial,
            "tuned": curves["gradient"][-1]["held_out_cost"],
            **{name: curves[name][-1]["held_out_cost"] for name in searches
               if name != "gradient"}}
    train = {name: tuner.set_cost(g, 0, 1) for name, g in
             (("initial", g_start), ("tuned", g_tuned))}
    peaks = _peaks_and_traces(tuner, g_start, g_tuned)
    floor = _held_out_floor(tuner, spec) if setup.system.torque_limited else None
    tuned_cfg = with_gains(cfg, g_tuned)
    write_text_atomic(out / "gains.toml", to_toml(tuned_cfg))
    for name, r in searches.items():       # each baseline's answer, to be used or compared
        if name != "gradient":
            write_text_atomic(out / f"gains_{name}.toml", to_toml(with_gains(cfg, r.gains)))
    t_verify = time.perf_counter()
    verification = (verify(spec, {"initial": cfg, "tuned": tuned_cfg}, out, spec.verify, log)
                    if spec.verify else None)
    t_done = time.perf_counter()
    others = {name: searches[name].gains for name in searches if name != "gradient"}
    report = {
        "budget": budget, "bound_kind": spec.bound, "risk": tuner.opts.risk.name,
        # a training draw: the batch, or with tail screening the scenarios ranked per step
        "scenarios_per_evaluation": tuner.screen,
        "limit_weight": tuner.limit_weight,
        "held_out_cost": test, "train_cost_first_batch": train,
        "held_out_improvement": test["initial"] / test["tuned"],
        **{f"tuned_vs_{name}": test[name] / test["tuned"] for name in others},
        # what no controller can beat under the torque limit (tuning/floor.py)
        "held_out_floor": floor,
        "largest_possible_improvement": (test["initial"] / floor if floor else None),
        "bounds": {"initial": tuner.bound(g_start), "tuned": tuner.bound(g_tuned),
                   **{name: tuner.bound(g) for name, g in others.items()}},
        "peak_torque_held_out_scenario": {k: v["peak"] for k, v in peaks.items()},
        "gains": {"initial": gain_columns(g_start), "tuned": gain_columns(g_tuned),
                  **{name: gain_columns(g) for name, g in others.items()}},
        "steps_run": len(state["history"]), "stopped_early": state["stopped_early"],
        "best_validation_cost": state["best_val"],
        "methods": {name: {"evaluations": r.evaluations, "wall_time_s": r.elapsed_s,
                           "trajectory_seconds": (r.snapshots[-1].trajectory_seconds
                                                  if r.snapshots else 0.0),
                           "held_out_cost": curves[name][-1]["held_out_cost"],
                           "curve": curves[name]} for name, r in searches.items()},
        "timing_s": {"tuning": tune_s, **{name: searches[name].elapsed_s for name in others},
                     "held_out_curves_and_floor": t_verify - t_curves,
                     "verification": t_done - t_verify, "total": t_done - t_start},
        "verification": verification,
    }
    write_text_atomic(out / "history.csv", history_csv(state["history"]))
    write_json(out / "report.json", report)
    write_text_atomic(out / "report.md", report_markdown(spec, report))
    from .figures import write_comparison_figure, write_figures  # matplotlib, only now

    write_figures(out, state["history"], peaks, g_start, g_tuned)
    write_comparison_figure(out, curves, test["initial"], tuner.opts.risk.name)
    log(f"  held-out cost: initial {test['initial']:.4g}, tuned {test['tuned']:.4g} "
        f"({report['held_out_improvement']:.2f}x better)"
        + "".join(f", {name.replace('_', ' ')} {test[name]:.4g}" for name in others)
        + (f"; floor for any controller {floor:.4g} ({test['initial'] / floor:.2f}x at most)"
           if floor else ""))
    log(f"  wrote {out_dir}: gains.toml, history.csv, report.json, report.md, figures "
        f"({time.perf_counter() - t_start:.0f} s in all)")
    return TuneResult(out_dir=out, report=report, gains=g_tuned, held_out_cost=test)


def gradient_search(tuner, state, g_tuned) -> SearchResult:
    """The gradient run as a search: a snapshot at every validation, holding the gains
    validated best so far (what the run would answer if stopped there)."""
    per_eval = tuner.trajectory_seconds_per_evaluation
    like, snaps, best = tuner.setup.system.gains, [], None
    for row, elapsed in zip(state["history"], state["elapsed"]):
        if row["val_loss"] is not None and (best is None or row["val_loss"] < best["val_loss"]):
            best = row
        if row["val_loss"] is not None:
            snaps.append(Snapshot(elapsed, row["step"] + 1, (row["step"] + 1) * per_eval,
                                  gains_from_columns(best, like)))
    if snaps:   # the answer itself (best_u), exactly
        snaps[-1] = dataclasses.replace(snaps[-1], gains=g_tuned)
    return SearchResult("gradient", g_tuned, len(state["history"]),
                        state["elapsed"][-1] if state["elapsed"] else 0.0, tuple(snaps))


def run_baselines(tuner, spec: TuneSpec, seconds: float, log) -> dict:
    """Each baseline of ``spec`` for ``seconds`` of wall time (the gradient run's), or the
    random search for ``spec.baseline`` candidates when that is given."""
    out = {}
    for name in spec.baselines:
        if name == "random_search" and spec.baseline == 0:
            continue
        log(f"  baseline {name.replace('_', ' ')}: "
            + (f"{spec.baseline} candidates" if name == "random_search" and spec.baseline
               else f"{seconds:.0f} s of wall time"))
        if name == "cma_es":
            out[name] = blackbox.cma_es(tuner, seconds, spec.seed)
        else:
            out[name] = (blackbox.random_search(tuner, spec.seed + 7, candidates=spec.baseline)
                         if spec.baseline else
                         blackbox.random_search(tuner, spec.seed + 7, seconds=seconds))
        log(f"    {out[name].evaluations} evaluations in {out[name].elapsed_s:.0f} s")
    return out


def held_out_curve(tuner, result: SearchResult, held_out: int, initial: float) -> list[dict]:
    """The held-out cost at ``CURVE_POINTS`` of the search's snapshots (the last one is the
    answer), after the start (time 0: the starting gains, whose cost is ``initial``)."""
    # every search's last snapshot holds its answer; one without any holds only the answer
    points = list(blackbox.thin(result.snapshots, CURVE_POINTS)) or [
        Snapshot(0.0, 0, 0.0, result.gains)]
    return [{"wall_time_s": 0.0, "evaluations": 0, "trajectory_seconds": 0.0,
             "held_out_cost": initial}] + [
        {"wall_time_s": p.elapsed_s, "evaluations": p.evaluations,
         "trajectory_seconds": p.trajectory_seconds,
         "held_out_cost": tuner.set_cost(p.gains, TEST_SEED_OFFSET, held_out)}
        for p in points]


#: the methods as report.md names them
METHOD_NAMES = {"gradient": "gradient (Adam)", "cma_es": "CMA-ES (`cma`)",
                "random_search": "random search"}


def report_markdown(spec: TuneSpec, report: dict) -> str:
    """``report.md``: the methods side by side, then the Monte Carlo verification."""
    test, methods = report["held_out_cost"], report["methods"]
    given = ":"   # the gradient method alone
    if len(methods) > 1:
        budget = (f"{spec.baseline_seconds:g} s" if spec.baseline_seconds
                  else "the gradient method's wall time")
        given = (f", each baseline given {budget} (a baseline finishes the evaluation it is "
                 "on, so its time below can be longer):")
    lines = [f"# Tuning report (risk: {report['risk']})", "",
             f"Held-out cost ({spec.held_out} x {spec.batch} scenarios, {spec.t_final:g} s, "
             f"torque limit {spec.torque_limit:g} N m; the plant as configured) of each "
             f"method's answer{given}", "",
             "| method | held-out cost | vs initial | evaluations | wall time (s) | "
             "trajectory-seconds |", "|---|---|---|---|---|---|",
             f"| initial gains | {test['initial']:.4g} | 1.00x | - | - | - |"]
    for name, m in methods.items():
        lines.append(f"| {METHOD_NAMES.get(name, name)} | {m['held_out_cost']:.4g} | "
                     f"{test['initial'] / m['held_out_cost']:.2f}x | {m['evaluations']} | "
                     f"{m['wall_time_s']:.0f} | {m['trajectory_seconds']:.3g} |")
    drawn = report["scenarios_per_evaluation"]
    lines += ["", ("An evaluation is one batch of scenarios (a gradient step evaluates its batch"
                   " and differentiates through it)." if drawn == spec.batch else
                   f"An evaluation is one draw of {drawn} scenarios (tail screening: a gradient"
                   f" step ranks them by a forward pass and differentiates through the "
                   f"{spec.batch} worst).") + " Figures: cost_vs_time.png (held-out cost "
              "against wall time and trajectory-seconds), loss.png, gains.png, tracking.png.",
              ""]
    if report["verification"]:
        v = report["verification"]
        lines += [f"## Monte Carlo verification ({v['initial']['n']} held-out scenarios)", "",
                  report_table(v)]
    return "\n".join(lines) + "\n"


def with_gains(cfg: dict, g) -> dict:
    """A copy of the configuration ``cfg`` with the gains ``g``."""
    new = json.loads(json.dumps(cfg))
    new["controller"].update(_nested_gains(g))
    return new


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
    sim = tuner.trajectory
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
