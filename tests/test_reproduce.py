"""``ftsmc reproduce``: the files it promises, Table 1 recomputed from the saved trajectories,
and every comparison the report states checked against metrics computed here.

The run is shortened (1 s horizon, step at 0.5 s) so that it fits the test budget; the
consistency between trajectories, table, results and report does not depend on the horizon.
"""
import csv
import json
import os
import re

import numpy as np
import pytest

from ftsmc_experiments.cli import main
from ftsmc_experiments.paper_runs import estimate_quality, sign_reversals, step_response
from ftsmc_jax.closed_loop import Outputs
from ftsmc_jax.builders import build_metric_config
from ftsmc_jax.config import resolve_config
from ftsmc_jax.many_runs import SIGNALS
from ftsmc_jax.metrics import metrics_from_samples

pytestmark = pytest.mark.slow   # a whole study per module: the CI's slow step

QUICK = ["--set", "simulation.t_final=1.0", "--set", "reference.step_time=0.5",
         "--set", "simulation.save_every=0.002"]


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    folder = tmp_path_factory.mktemp("reproduce") / "paper"
    assert main(["reproduce", *QUICK, "--out", str(folder)]) == 0
    return folder


@pytest.fixture(scope="module")
def results(out):
    return json.loads((out / "results.json").read_text())


@pytest.fixture(scope="module")
def recomputed(out):
    """Metrics of every run, recomputed here from trajectories/<run>.npz alone."""
    cfg = resolve_config(out / "config.toml")
    mc = build_metric_config(cfg)
    import jax.numpy as jnp

    metrics = {}
    for name in os.listdir(out / "trajectories"):
        data = np.load(out / "trajectories" / name)
        outputs = Outputs(**{k: jnp.asarray(data[k]) for k in SIGNALS})
        m = metrics_from_samples(mc, jnp.asarray(data["t"]), outputs)
        metrics[name[:-4]] = {k: np.asarray(getattr(m, k)) for k in
                              ("rise_time", "settling_time", "steady_state_error",
                               "convergence_time", "peak_torque")}
    return metrics


def test_writes_every_promised_file(out):
    names = set(os.listdir(out))
    for i in range(2, 10):
        assert f"fig{i}.png" in names
        with open(out / f"fig{i}.png", "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    for name in ("table1.csv", "table1.md", "results.json", "report.md", "config.toml"):
        assert name in names
    assert not any(n.startswith(".") for n in os.listdir(out.parent))   # no staging left
    report = (out / "report.md").read_text()
    for i in range(2, 10):
        assert f"![fig{i}.png](fig{i}.png)" in report


def test_table1_is_recomputed_from_the_trajectories(out, recomputed):
    with open(out / "table1.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    md = (out / "table1.md").read_text()
    for row in rows:
        m = recomputed[row["controller"]]
        link = int(row["link"]) - 1
        for key in ("rise_time", "settling_time", "steady_state_error"):
            assert float(row[key]) == pytest.approx(float(m[key][link]), rel=1e-12, abs=1e-15)
            # the markdown table shows 4 significant digits of the same number
            assert f"{float(m[key][link]):.4g}" in md
        assert row["paper_rise_time"]   # the paper's value stands beside ours


def _verdict(report, statement):
    line = next(ln for ln in report.splitlines() if ln.startswith(f"| {statement} |"))
    return "**holds**" in line and "**does not hold**" not in line


def test_stated_comparisons_follow_from_the_metrics(out, results, recomputed):
    claims = {c["id"]: c for c in results["claims"]}
    report = (out / "report.md").read_text()
    m = recomputed
    expected = {
        "proposed_vs_ntsmc_settling_time":
            bool(np.all(m["proposed"]["settling_time"] < m["ntsmc"]["settling_time"])),
        "proposed_vs_ntsmc_rise_time":
            bool(np.all(m["proposed"]["rise_time"] < m["ntsmc"]["rise_time"])),
        "proposed_vs_ntsmc_steady_state_error":
            bool(np.all(m["proposed"]["steady_state_error"] < m["ntsmc"]["steady_state_error"])),
        "limited_proposed_vs_ntsmc_settling_time":
            bool(np.all(m["proposed_limited"]["settling_time"]
                        < m["ntsmc_limited"]["settling_time"])),
        "network_reduces_error":
            bool(np.all(m["proposed"]["steady_state_error"]
                        < m["no_network"]["steady_state_error"])),
        "near_zero_within_0.15": bool(np.max(m["proposed"]["convergence_time"]) <= 0.15),
        "within_T3": all(np.max(m[r]["convergence_time"]) <= results["bounds"]["network"]["T3"]
                         for r in ("proposed", "start_0.1_0.1", "start_0.1_0")),
    }
    for cid, holds in expected.items():
        assert claims[cid]["holds"] is holds, cid
        assert _verdict(report, claims[cid]["statement"]) is holds, cid
    # the torque limit is active in the limited runs and not in the others
    assert np.max(m["proposed_limited"]["peak_torque"]) <= 50.0 + 1e-9
    assert np.max(m["proposed"]["peak_torque"]) > 1e3


def test_paper_numbers_and_ratios(results, recomputed):
    rows = results["paper_vs_ours"]
    table = [r for r in rows if r["quantity"].startswith("Table 1")]
    assert len(table) == 12
    for r in table:
        ctrl = "proposed" if "proposed" in r["quantity"] else "ntsmc"
        link = int(re.search(r"link (\d)", r["quantity"]).group(1)) - 1
        ours = float(recomputed[ctrl][r["key"]][link])
        assert r["ours"] == pytest.approx(ours, rel=1e-12, abs=1e-15)
        assert r["ratio"] == pytest.approx(ours / r["paper"], rel=1e-12)
    cited = {key.strip() for r in rows for key in r["discussion"].split(",")}
    assert cited <= set(results["discussions"])


def test_report_lists_every_model_choice_with_measured_effects(out, results, recomputed):
    report = (out / "report.md").read_text()
    items = [it["item"] for it in results["model_choices"]]
    assert [i.split()[0] for i in items] == [f"8.{k}" for k in range(1, 12)]
    for it in results["model_choices"]:
        assert f"| {it['item']} | {it['choice']} |" in report
    # the step as configured (+0.05 rad at reference.step_time, here 0.5 s)
    assert results["model_choices"][8]["choice"] == (
        "+0.05 rad in both joints' reference at t = 0.5 s")
    effects = {it["item"].split()[0]: it["effect"] for it in results["model_choices"]}
    # force amplitude, RBF centres and e'' source: the measured e_ss of the ablation runs
    for item, run in (("8.4", "force_0"), ("8.4", "force_1"), ("8.5", "centres_narrow"),
                      ("8.5", "centres_wide"), ("8.8", "commanded_acc")):
        for x in recomputed[run]["steady_state_error"]:
            assert f"{float(x):.3g}" in effects[item], (item, run)


@pytest.mark.parametrize("bad, where", [(["controller.alpha1=1.5"], "controller.alpha1"),
                                        # the step of Figs. 8-9 after the horizon (20 s > 1 s)
                                        (["simulation.t_final=1"], "reference.step_time")])
def test_bad_input_writes_nothing(bad, where, tmp_path, capsys):
    target = tmp_path / "never"
    sets = [x for key in bad for x in ("--set", key)]
    assert main(["reproduce", *sets, "--out", str(target)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and where in err[0]
    assert not target.exists() and os.listdir(tmp_path) == []


# ----------------------------------------------------------------------------- the helpers
def test_step_response_of_an_exponential_recovery():
    t = np.arange(0, 3, 1e-3)
    tau = 0.1
    e = np.where(t >= 1.0, 0.05 * np.exp(-(t - 1.0) / tau), 0.0)[:, None] * [1.0, -2.0]
    r = step_response({"t": t, "e": e}, 1.0, [0.05, 0.05])
    # |e| drops below 2 % of the step at tau ln(50) (the second joint, twice as large, at
    # tau ln(100)); the sample grid resolves it to 1 ms
    assert r["recovery_time"][0] == pytest.approx(tau * np.log(50), abs=1.1e-3)
    assert r["recovery_time"][1] == pytest.approx(tau * np.log(100), abs=1.1e-3)
    assert r["peak_error"] == pytest.approx([0.05, 0.1])


def test_sign_reversals_and_estimate_quality():
    t = np.linspace(0, 10, 100001)
    tau = np.stack([np.sin(2 * np.pi * t), np.cos(0.3 * t) + 2.0], axis=1)
    assert sign_reversals(tau, t, 0.0) == [19, 0]     # sin(2 pi t) on (0, 10]: zeros at 0.5 k
    w = np.stack([np.sin(t), np.cos(t)], axis=1)
    q = estimate_quality({"t": t, "disturbance": w, "disturbance_estimate": 0.5 * w}, 0.0)
    assert q["relative_error"] == pytest.approx([0.5, 0.5], rel=1e-9)


def test_a_time_cut_off_by_the_horizon_leaves_its_claims_undetermined():
    """A band-exit time at the horizon is only a lower bound: a claim it decides is
    undetermined where the horizon comes before the claim's limit, and decided where the
    other side is known (a time that settled before the one cut off is smaller)."""
    from ftsmc_experiments.paper_report import evaluate_claims

    def run(settle, conv):
        return {"settling_time": settle, "rise_time": [0.1, 0.1],
                "steady_state_error": [1e-4, 1e-4], "convergence_time": conv}

    def claims(horizon, ntsmc_settle):
        m = {"proposed": run([0.2, 0.2], [0.5, 0.1]),
             "ntsmc": run(ntsmc_settle, [0.5, 0.5]),
             "proposed_limited": run([0.3, 0.3], [0.1, 0.1]),
             "ntsmc_limited": run([0.5, 0.5], [0.5, 0.5]),
             "start_0.1_0.1": run([0.2, 0.2], [0.5, 0.5]),
             "start_0.1_0": run([0.2, 0.2], [0.45, 0.45]), "no_network": run([0.2] * 2, [0.1] * 2)}
        m["no_network"]["steady_state_error"] = [1e-3, 1e-3]
        s = {"metrics": m, "bounds": {"network": {"T3": 0.953}, "total": {"paper": 0.83}},
             "estimate": {"relative_error": [0.1, 0.1]}, "torque_sign_reversals": [0, 0],
             "reference_sign_changes": [0, 0],
             "step": {k: {"recovery_time": [0.1, 0.1], "peak_error": [0.01, 0.01]}
                      for k in ("network", "no_network")}}
        if horizon is not None:
            s["horizon"] = horizon
        return {c["id"]: c["holds"] for c in evaluate_claims(s)}

    uncut = claims(None, [0.5, 0.5])        # no horizon given: every time taken as measured
    assert uncut["within_T3"] is True and uncut["start_independent"] is True
    assert uncut["near_zero_within_0.15"] is False and uncut["other_starts_0.6"] is True
    cut = claims(0.5, [0.5, 0.5])           # the 0.5 s times are cut off by a 0.5 s horizon
    assert cut["within_T3"] is None          # T3 = 0.953 s lies beyond the horizon
    assert cut["start_independent"] is None and cut["other_starts_0.6"] is None
    assert cut["near_zero_within_0.15"] is False    # at least 0.5 s: more than 0.15 s
    assert cut["proposed_vs_ntsmc_settling_time"] is True   # 0.2 s against at least 0.5 s
    assert claims(0.2, [0.2, 0.1])["proposed_vs_ntsmc_settling_time"] is False
    both = claims(0.2, [0.2, 0.2])          # both cut off at 0.2 s: unknown which is smaller
    assert both["proposed_vs_ntsmc_settling_time"] is None


def test_the_figures_of_a_halted_run_are_drawn_from_its_finite_samples(tmp_path):
    """A run halted and flagged has NaN samples after the halt (float32's [8]-[9] runs at the
    reference step): Fig. 5 scales its axis to the finite ones (it raised "Axis limits cannot
    be NaN or Inf")."""
    from ftsmc_experiments import paper_figures

    t = np.linspace(0.0, 2.0, 201)
    wave = np.stack([np.sin(t), 2 * np.cos(t)], axis=1)
    halted = np.where(t[:, None] < 1.2, wave, np.nan)
    run = {"t": t, "disturbance": halted, "disturbance_estimate": 0.9 * halted}
    paper_figures.disturbance_figure(tmp_path / "fig5.png", run, "halted")
    assert (tmp_path / "fig5.png").stat().st_size > 1000
