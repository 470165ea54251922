"""The paper's Section 5 reproduced: ``run_reproduce(ReproduceSpec(), out_dir)`` (what
``ftsmc reproduce --out DIR`` runs), with the paper's setup as the defaults.

Writes ``fig2.png`` ... ``fig9.png`` (and torque-limited extras), ``table1.csv``,
``table1.md``, ``results.json`` (every number in the report), ``report.md`` and the sampled
trajectories of every run (``trajectories/<run>.npz``, from which Table 1 can be recomputed
with ``ftsmc_jax.metrics.metrics_from_samples``).
"""
from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from ftsmc_jax import study
from ftsmc_jax.simulator import describe_integration

from . import paper_report as report


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReproduceSpec(study.ConfiguredSpec):
    """What ``ftsmc reproduce`` is run with (field names = its options)."""

    workers: int = 2                    # compiled groups run concurrently (one per core)

    def check(self) -> None:
        study.check_int(self.workers, "workers", minimum=1)


@dataclasses.dataclass(frozen=True)
class ReproduceResult:
    """What the run wrote to ``out_dir`` (``report.md``, ``results.json``, ...) and how many
    of the paper's claims hold."""

    out_dir: Path
    claims_held: int
    claims: int
    figures: tuple[str, ...]


def _log(text):
    print(text, file=sys.stderr, flush=True)


def summarise(results, cfg) -> dict:
    """Every number of the report, from the runs (``name -> RunResult``)."""
    import jax.numpy as jnp
    import numpy as np

    from ftsmc_jax.bounds import bounds_report
    from ftsmc_jax.builders import build_gains

    from .paper_runs import (
        RUNS,
        estimate_quality,
        sampled_metrics,
        sign_reversals,
        step_response,
    )

    metrics, in_loop = {}, {}
    for name, r in results.items():
        metrics[name] = {k: np.asarray(v).tolist()
                         for k, v in sampled_metrics(r.setup.metric_config,
                                                     r.trajectory).items()}
        in_loop[name] = {k: np.asarray(v).tolist() for k, v in r.metrics.items()}
    step_cfg = results["step_network"].setup.config["reference"]
    p = results["proposed"].trajectory
    t_from = min(1.0, float(p["t"][-1]) / 2)
    dqd = np.diff(p["q_ref"], axis=0)
    ref_changes = [int(np.sum(np.sign(dqd[1:, i]) * np.sign(dqd[:-1, i]) < 0))
                   for i in range(dqd.shape[1])]
    s = {
        "metrics": metrics,
        "metrics_in_loop": in_loop,
        "bounds": bounds_report(build_gains(cfg, jnp.float64), cfg["bounds"]["theta"]),
        "step": {k: step_response(results[f"step_{k}"].trajectory, step_cfg["step_time"],
                                  step_cfg["step_size"]) for k in ("network", "no_network")},
        "estimate": estimate_quality(p, t_from),
        "torque_sign_reversals": sign_reversals(p["tau"], p["t"], t_from),
        "reference_sign_changes": ref_changes,
        "ablation_errors": {name: metrics[name]["steady_state_error"] for name in metrics},
        "runs": {r.name: {"label": r.label, "overrides": list(r.overrides)} for r in RUNS},
    }
    # error control: how each run was integrated, and which runs are flagged (their samples
    # after the flag are NaN, and so is every number computed from them)
    integration = {name: r.steps for name, r in results.items() if r.steps is not None}
    if integration:
        s["integration"] = {"runs": integration,
                            "inaccurate": sorted(n for n, st in integration.items()
                                                 if st["inaccurate"])}
    s["reference_step"] = {"time": step_cfg["step_time"], "size": step_cfg["step_size"]}
    s["horizon"] = cfg["simulation"]["t_final"]     # where a band-exit time is cut off
    s["table1"] = report.table1_rows(metrics)
    s["claims"] = report.evaluate_claims(s)
    s["discussions"] = report.discussions(s)
    s["paper_vs_ours"] = [dict(row, discussion=report.discussion_key(row))
                          for row in report.paper_vs_ours(s)]
    s["model_choices"] = report.model_choices(s)
    return s


def run_reproduce(spec: ReproduceSpec, out_dir, log=_log) -> ReproduceResult:
    """Run the paper's experiments and write the report to ``out_dir`` (staged: nothing there
    changes unless the whole run succeeds). A bad configuration raises a one-line
    :class:`ConfigError` before any work. ``log`` gets progress lines (None: quiet)."""
    spec.check()
    base = spec.source.resolve()   # validates --config/--set up front
    t_final, step_time = base["simulation"]["t_final"], base["reference"]["step_time"]
    if not step_time < t_final:     # Figs. 8-9 need the response after the step
        raise study.ConfigError(f"reference.step_time: must be below simulation.t_final "
                                f"({t_final:g} s) for the step runs of Figs. 8-9, got "
                                f"{step_time:g}")
    study.enable_precision()
    import numpy as np

    from ftsmc_jax._output import staged_output, write_json
    from ftsmc_jax.config import to_toml
    from ftsmc_jax.many_runs import simulate_many

    from . import paper_figures
    from .paper_runs import RUNS, run_configs

    log = log or (lambda line: None)
    configs = run_configs(lambda ovs: study.ConfigSource(spec.config, tuple(ovs)).resolve(),
                          spec.overrides)
    grid_cfg = base["simulation"]
    log(f"ftsmc reproduce: {len(RUNS)} runs of {grid_cfg['t_final']:g} s "
        f"({describe_integration(grid_cfg)}, {grid_cfg['precision']}), grouped into compiled "
        "batches")
    start = time.perf_counter()
    results = simulate_many(configs, save=True, workers=spec.workers, log=log)
    sim_s = time.perf_counter() - start
    log(f"  simulations done in {sim_s:.0f} s; writing figures and the report")
    flagged = sorted(n for n, r in results.items() if r.steps and r.steps["inaccurate"])
    if flagged:
        log(f"  flagged inaccurate (step budget, step floor or stalled): {', '.join(flagged)}")

    s = summarise(results, base)
    s["timing"] = {"simulation_s": sim_s}
    with staged_output(out_dir) as stage:
        (stage / "trajectories").mkdir()
        for name, r in results.items():
            np.savez(stage / "trajectories" / f"{name}.npz", **r.trajectory)
        figures = paper_figures.write_all(stage, {k: r.trajectory for k, r in results.items()},
                                          base["reference"]["step_time"])
        paper_figures.ablation_figure(
            stage / "fig_ablations.png",
            [(r.label, s["ablation_errors"][r.name]) for r in RUNS
             if "limited" not in r.name and not r.name.startswith("step")],
            "Steady-state error of every run\n(the choices of docs/model.md §8)",
            window=min(base["metrics"]["steady_window"], grid_cfg["t_final"] / 4))
        figures.append("fig_ablations.png")
        (stage / "table1.csv").write_text(report.table1_csv(s["table1"]))
        (stage / "table1.md").write_text(report.table1_markdown(s["table1"]))
        (stage / "config.toml").write_text(to_toml(base))
        s["timing"]["total_s"] = time.perf_counter() - start
        s["figures"] = figures
        write_json(stage / "results.json", s)
        (stage / "report.md").write_text(render(s, base))
    log(f"  wrote {out_dir} in {time.perf_counter() - start:.0f} s: report.md, table1.csv, "
        f"table1.md, results.json, {len(figures)} figures, {len(results)} trajectories")
    held = sum(c["holds"] is True for c in s["claims"])
    log(f"  paper's claims: {held} of {len(s['claims'])} hold (see report.md)")
    return ReproduceResult(Path(out_dir), held, len(s["claims"]), tuple(figures))


def render(s: dict, cfg: dict) -> str:
    """report.md: figures with a paragraph each, the claims, paper vs ours, the choices
    the paper left open (docs/model.md §8)."""
    g = report._g
    m = s["metrics"]
    T = s["bounds"]
    t_final = cfg["simulation"]["t_final"]
    verdict = {True: "**holds**", False: "**does not hold**",
               None: "undetermined (a run it needs was flagged)"}
    lines = [
        "# Reproducing Ma et al. (2026), Section 5",
        "",
        f"Generated by `ftsmc reproduce` (horizon {t_final:g} s, "
        f"{describe_integration(cfg['simulation'])}, {cfg['simulation']['precision']}; the "
        "paper's setup "
        "unless overridden). "
        "Every number below is in `results.json`; the trajectories behind them are in "
        "`trajectories/`. Metrics are computed from the trajectories sampled every "
        f"{cfg['simulation']['save_every']:g} s with the definitions of `ftsmc_jax.metrics`: "
        "rise time t_r = first time |e| <= 10 % of |e(0)|; settling time t_s = last exit from "
        "2 % of |e(0)|; steady-state error e_ss = mean |e| over the last "
        f"{min(cfg['metrics']['steady_window'], t_final / 4):g} s; convergence time = last "
        f"exit from |e| < {cfg['metrics']['convergence_band']:g} rad.",
        "",
    ]
    flagged = s.get("integration", {}).get("inaccurate", [])
    if flagged:
        lines += [f"**Flagged inaccurate by the error control** (step budget used up, a step "
                  f"at the floor, or stalled; their samples after the flag are NaN, and so is "
                  f"every number computed from them): {', '.join(flagged)}.", ""]
    lines += [
        "## The paper's claims",
        "",
        "| claim | verdict | measured |",
        "|---|---|---|",
    ]
    for c in s["claims"]:
        lines.append(f"| {c['statement']} | {verdict[c['holds']]} | {c['detail']} |")
    lines += ["", "## Table 1", "", report.table1_markdown(s["table1"]),
              "With the 50 N m torque limit (peak torques: proposed "
              + ", ".join(g(x) for x in m["proposed_limited"]["peak_torque"])
              + " N m, [15] " + ", ".join(g(x) for x in m["ntsmc_limited"]["peak_torque"])
              + " N m; unlimited: proposed "
              + ", ".join(g(x) for x in m["proposed"]["peak_torque"]) + " N m, [15] "
              + ", ".join(g(x) for x in m["ntsmc"]["peak_torque"]) + " N m):", "",
              "| link | controller | t_r (s) | t_s (s) | e_ss (rad) | peak torque (N m) |",
              "|---|---|---|---|---|---|"]
    for i in range(len(m["proposed"]["rise_time"])):
        for run, label in (("proposed_limited", "proposed, limited"),
                           ("ntsmc_limited", "[15], limited")):
            r = m[run]
            lines.append(f"| {i + 1} | {label} | {g(r['rise_time'][i], 4)} | "
                         f"{g(r['settling_time'][i], 4)} | {g(r['steady_state_error'][i])} | "
                         f"{g(r['peak_torque'][i])} |")
    lines += ["", "## Paper versus ours (every number the paper reports)", "",
              "| quantity | paper | ours | ours / paper | discussion |",
              "|---|---|---|---|---|"]
    for row in s["paper_vs_ours"]:
        lines.append(f"| {row['quantity']} | {g(row['paper'])} | {g(row['ours'], 4)} | "
                     f"{g(row['ratio'])} | {row['discussion']} |")
    lines.append("")
    for key, text in s["discussions"].items():
        lines += [f"- **{key}.** {text}"]
    lines += ["", "## Fixed-time bounds (paper (14), (19); docs/model.md §5)", "",
              "| | joint 1 | joint 2 |", "|---|---|---|",
              "| T1 reaching, paper (14) | " + " | ".join(f"{x:.6f}" for x in
                                                     T["reaching"]["paper"]) + " |",
              "| T1* reaching, exact | " + " | ".join(f"{x:.6f}" for x in
                                                   T["reaching"]["exact"]) + " |",
              "| T2 sliding, paper (19) | " + " | ".join(f"{x:.6f}" for x in
                                                    T["sliding"]["paper"]) + " |",
              "| T2* sliding, exact | " + " | ".join(f"{x:.6f}" for x in
                                                 T["sliding"]["exact"]) + " |",
              "",
              f"T0 = {T['total']['paper']:.6f} s (exact max(T1* + T2*) = "
              f"{T['total']['exact']:.6f} s); T3(theta = {T['network']['theta']}) = "
              f"{T['network']['T3']:.6f} s.", ""]
    lines += _figure_section(s, cfg)
    lines += ["## Choices the paper left open (docs/model.md §8) and their measured effect", "",
              "| item | our choice | effect |", "|---|---|---|"]
    for it in s["model_choices"]:
        lines.append(f"| {it['item']} | {it['choice']} | {it['effect']} |")
    lines += ["", f"Simulation wall time {s['timing']['simulation_s']:.0f} s on "
              "this machine.", ""]
    return "\n".join(lines)


def _figure_section(s, cfg):
    g = report._g
    m = s["metrics"]
    st, q = s["step"], s["estimate"]
    step_time = cfg["reference"]["step_time"]
    text = {
        "fig2.png": "Joint 1 from q(0) = [0.2, 0.2]: the proposed law (red) against [15] "
                    f"(black). t_s = {g(m['proposed']['settling_time'][0], 3)} s vs "
                    f"{g(m['ntsmc']['settling_time'][0], 3)} s; the inset shows the first "
                    "second.",
        "fig3.png": "Joint 2, same runs: t_s = "
                    f"{g(m['proposed']['settling_time'][1], 3)} s vs "
                    f"{g(m['ntsmc']['settling_time'][1], 3)} s.",
        "fig4.png": "Control torques (symmetric-log axes). The unlimited proposed law starts at "
                    f"{g(max(m['proposed']['peak_torque']))} N m (k5 |S|^5 with S(0) = 14) and "
                    "is at the N m scale after ~10 ms; [15] peaks at "
                    f"{g(max(m['ntsmc']['peak_torque']))} N m.",
        "fig5.png": "True composite disturbance and the network estimate; after the first "
                    "second the RMS estimation error is "
                    + ", ".join(g(x) for x in q["relative_error"])
                    + " of the disturbance's RMS per joint.",
        "fig6.png": "Proposed law from q(0) = [0.1, 0.1]: convergence time "
                    f"{g(max(m['start_0.1_0.1']['convergence_time']), 3)} s.",
        "fig7.png": "Proposed law from q(0) = [0.1, 0]: convergence time "
                    f"{g(max(m['start_0.1_0']['convergence_time']), 3)} s.",
        "fig8.png": f"Joint 1, reference step of +0.05 rad at t = {step_time:g} s, with the "
                    "network (red) and without (black): recovery "
                    f"{g(st['network']['recovery_time'][0], 3)} s vs "
                    f"{g(st['no_network']['recovery_time'][0], 3)} s.",
        "fig9.png": "Joint 2, same step: recovery "
                    f"{g(st['network']['recovery_time'][1], 3)} s vs "
                    f"{g(st['no_network']['recovery_time'][1], 3)} s.",
        "fig_torque_limited.png": "Torques with the 50 N m limit, both controllers.",
        "fig_limited_joint1.png": "Joint 1 tracking with the 50 N m limit.",
        "fig_limited_joint2.png": "Joint 2 tracking with the 50 N m limit.",
        "fig_ablations.png": "Steady-state error of every unlimited, step-free run: what each "
                             "choice of docs/model.md §8 does to it.",
    }
    lines = ["## Figures", ""]
    for name in s["figures"]:
        lines += [f"### {name}", "", f"![{name}]({name})", "", text.get(name, ""), ""]
    return lines
