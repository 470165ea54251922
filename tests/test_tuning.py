"""The gain tuner: feasibility by construction, the budget, gradients against central
differences, the command's files, the same run from one Python call, and an interrupted run
resumed to the identical history."""
import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_experiments.cli import main
from ftsmc_jax.builders import build_setup
from ftsmc_jax.config import resolve_config
from ftsmc_tuning.parametrize import (ALPHA_MARGIN, BETA_FLOOR, K_FLOOR, Parametrization,
                                      RawGains, enforce_budget, feasible_gains, joint_bound,
                                      perturbed_gains)
from ftsmc_tuning.study import TuneSpec, run_tune

# the baselines: a random search of 2 candidates (CMA-ES runs for a wall time, so its
# results differ from run to run: tested on its own below); a 16-scenario verification
TUNE = ["tune", "--steps", "4", "--batch", "2", "--t-final", "0.03", "--val-every", "2",
        "--held-out", "1", "--baseline", "2", "--baselines", "random_search",
        "--verify", "16"]
# the same run as a spec (what the command builds from TUNE)
TUNE_RUN = TuneSpec(steps=4, batch=2, t_final=0.03, val_every=2, held_out=1, baseline=2,
                    baselines=("random_search",), verify=16)


@pytest.fixture(scope="module")
def paper_gains():
    return build_setup(resolve_config()).system.gains


def _random_raw(key, g0, scale):
    leaves, treedef = jax.tree_util.tree_flatten(g0)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        treedef, [scale * jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)])


@pytest.mark.parametrize("kind", ["paper", "exact"])
def test_every_parameter_maps_to_feasible_gains_within_budget(paper_gains, kind):
    param = Parametrization(paper_gains)
    budget = 0.5
    for i in range(20):
        u = RawGains(**vars(_random_raw(jax.random.PRNGKey(i), paper_gains, 6.0)))
        g = feasible_gains(param, u, budget, kind)
        for k in ("k1", "k2", "k3", "k4", "k5"):
            assert np.all(np.asarray(getattr(g, k)) >= K_FLOOR)
        for a in ("alpha1", "alpha2"):
            assert ALPHA_MARGIN <= float(getattr(g, a)) <= 1 - ALPHA_MARGIN
        for b in ("beta1", "beta2"):
            assert float(getattr(g, b)) >= 1 + BETA_FLOOR
        assert np.all(np.asarray(joint_bound(g, kind)) <= budget * (1 + 1e-12))


def test_budget_scaling_is_exact_and_idle_when_met(paper_gains):
    T = np.asarray(joint_bound(paper_gains))
    g = enforce_budget(paper_gains, 0.5)
    # joint 1 (T = 0.829 s) lands on the budget, joint 2 (0.468 s) is left alone
    np.testing.assert_allclose(np.asarray(joint_bound(g)), [0.5, T[1]], rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(g.k1)[1], np.asarray(paper_gains.k1)[1])
    np.testing.assert_array_equal(np.asarray(enforce_budget(paper_gains, 10.0).k5),
                                  np.asarray(paper_gains.k5))


def test_parametrization_round_trip(paper_gains):
    param = Parametrization(paper_gains)
    g = param.gains(param.raw(paper_gains))
    for k in ("k1", "k5", "alpha1", "beta2"):
        np.testing.assert_allclose(np.asarray(getattr(g, k)), np.asarray(getattr(paper_gains, k)),
                                   rtol=1e-12)


def test_random_search_candidates_stay_inside_the_margins(paper_gains):
    for i in range(10):
        eps = RawGains(**vars(_random_raw(jax.random.PRNGKey(100 + i), paper_gains, 4.0)))
        g = perturbed_gains(paper_gains, eps)
        for k in ("k1", "k2", "k3", "k4", "k5"):
            assert np.all(np.asarray(getattr(g, k)) > 0)
        for a in ("alpha1", "alpha2"):
            assert ALPHA_MARGIN < float(getattr(g, a)) < 1 - ALPHA_MARGIN
        for b in ("beta1", "beta2"):
            assert float(getattr(g, b)) >= 1 + BETA_FLOOR
    # no perturbation: the start itself
    zero = RawGains(**vars(jax.tree_util.tree_map(jnp.zeros_like, paper_gains)))
    g = perturbed_gains(paper_gains, zero)
    for k in ("k1", "k5", "alpha1", "alpha2", "beta1", "beta2"):
        np.testing.assert_allclose(np.asarray(getattr(g, k)), np.asarray(getattr(paper_gains, k)),
                                   rtol=1e-14)


def _history(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def tuned_call(tmp_path_factory):
    """The whole tuning run, from one Python call (``run_tune``); the command line builds the
    same spec and calls it (tested below, and the command's own run, interrupted and resumed,
    writes the same files)."""
    out = tmp_path_factory.mktemp("tune") / "run"
    lines = []
    result = run_tune(TUNE_RUN, out, log=lines.append)
    return out, result, lines


@pytest.fixture(scope="module")
def tuned(tuned_call):
    return tuned_call[0]


@pytest.mark.slow
def test_history_iterates_are_feasible_and_within_budget(tuned):
    rows = _history(tuned / "history.csv")
    assert len(rows) == 4
    report = json.loads((tuned / "report.json").read_text())
    budget = report["budget"]
    assert budget == pytest.approx(0.829176, abs=1e-6)     # the paper's T0 by default
    for r in rows:
        for j in (1, 2):
            for k in ("k1", "k2", "k3", "k4", "k5"):
                assert float(r[f"{k}_{j}"]) > 0
        assert 0 < float(r["alpha1"]) < 1 and 0 < float(r["alpha2"]) < 1
        assert float(r["beta1"]) > 1 and float(r["beta2"]) > 1
        assert float(r["bound"]) <= budget * (1 + 1e-12)
    header = list(rows[0])
    assert header[:11] == ["step", "k1_1", "k1_2", "k2_1", "k2_2", "k3_1", "k3_2", "k4_1",
                           "k4_2", "k5_1", "k5_2"]
    for key in ("initial", "tuned", "random_search"):
        assert np.isfinite(report["held_out_cost"][key])
        # no gains beat the floor of any controller under the torque limit
        assert 0 < report["held_out_floor"] <= report["held_out_cost"][key]
    for name in ("loss.png", "gains.png", "tracking.png"):
        assert (tuned / name).stat().st_size > 1000


@pytest.mark.slow
def test_gains_toml_is_a_usable_configuration(tuned):
    cfg = resolve_config(tuned / "gains.toml")
    rows = _history(tuned / "history.csv")
    report = json.loads((tuned / "report.json").read_text())
    assert cfg["controller"]["k1"][0] == pytest.approx(report["gains"]["tuned"]["k1_1"])
    assert cfg["controller"]["torque_limit"] == 50.0
    assert len(rows) == report["steps_run"]


@pytest.mark.slow
def test_one_python_call_runs_the_same_tuning_as_the_command(tuned_call):
    """``ftsmc tune`` parses its options into the spec and calls ``run_tune`` with it: the
    options of TUNE give TUNE_RUN, and the call's result is the report it wrote. (That the
    command's own run writes the same files is checked by the resumed run below.)"""
    from ftsmc_experiments.cli import build_parser, spec_from_args

    out, result, lines = tuned_call
    args = build_parser().parse_args([*TUNE, "--out", str(out)])
    assert spec_from_args(TuneSpec, args) == TUNE_RUN and args.out == str(out)
    assert result.out_dir == out and lines
    report = json.loads((out / "report.json").read_text())
    for name, m in report["methods"].items():
        assert m["curve"][-1]["held_out_cost"] == report["held_out_cost"][
            "tuned" if name == "gradient" else name]
    assert result.held_out_cost == report["held_out_cost"]
    assert float(np.asarray(result.gains.k1)[0]) == report["gains"]["tuned"]["k1_1"]


@pytest.mark.slow
def test_tuners_of_equal_settings_share_their_programs_and_nothing_else(tuned):
    """``build_tuner`` hands out copies that share the jitted programs of equal settings (so
    the fixture's run, the command's resumed run below and these tests trace them once);
    replacing an attribute of one copy leaves the others alone, and other settings get
    their own programs."""
    import dataclasses

    from ftsmc_tuning.study import LR_WITH_LIMIT, LR_WITHOUT_LIMIT, build_tuner, resolved_config

    a, b = (build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))[0] for _ in range(2))
    assert a is not b and a.value_and_grad is b.value_and_grad
    assert a.scenario_costs is b.scenario_costs and a.limit_weight == b.limit_weight
    b.value_and_grad = None
    assert a.value_and_grad is not None
    assert build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))[0].value_and_grad is a.value_and_grad
    other = dataclasses.replace(TUNE_RUN, torque_limit=0.0)
    c, _ = build_tuner(other, resolved_config(other))
    assert c.value_and_grad is not a.value_and_grad and c.limit_weight == 0.0
    # Adam's step by task unless --lr is given (tuning.study.default_lr)
    assert (a.opts.lr, c.opts.lr) == (LR_WITH_LIMIT, LR_WITHOUT_LIMIT)
    given = dataclasses.replace(other, lr=0.05)
    assert build_tuner(given, resolved_config(given))[0].opts.lr == 0.05


@pytest.mark.slow
def test_interrupted_run_resumes_to_the_identical_history(tuned, tmp_path, monkeypatch):
    import ftsmc_tuning.tuner as tuner_module

    # the command itself (the fixture's run is the Python call)
    out = tmp_path / "interrupted"
    real_save = tuner_module.Tuner.save

    def save_then_stop(self, state, path):
        real_save(self, state, path)
        if state["step"] == 2:
            raise KeyboardInterrupt     # what Ctrl-C does between two steps

    monkeypatch.setattr(tuner_module.Tuner, "save", save_then_stop)
    assert main([*TUNE, "--out", str(out)]) == 130
    monkeypatch.setattr(tuner_module.Tuner, "save", real_save)
    assert len(_history(out / "history.csv")) == 2
    assert main([*TUNE, "--out", str(out)]) == 2          # refused without --resume
    assert main([*TUNE, "--out", str(out), "--resume"]) == 0
    for name in ("history.csv", "gains.toml"):
        assert (out / name).read_text() == (tuned / name).read_text()
    # the whole report too (baselines and verification run after the resumed steps), less
    # the wall times
    report, python_report = (json.loads((d / "report.json").read_text()) for d in (out, tuned))
    timed = ("timing_s", "methods")
    assert {k: v for k, v in report.items() if k not in timed} == \
        {k: v for k, v in python_report.items() if k not in timed}
    for name, m in report["methods"].items():
        assert m["curve"][-1]["held_out_cost"] == python_report["methods"][name]["curve"][-1][
            "held_out_cost"]


@pytest.mark.parametrize("bad, where", [(["--steps", "0"], "--steps"),
                                        (["--budget", "-1"], "--budget"),
                                        (["--budget", "1e-300"], "--budget"),
                                        (["--bound", "loose"], "--bound"),
                                        (["--lr", "nan"], "--lr"),
                                        (["--risk", "cvar:1"], "--risk"),
                                        (["--risk", "worst"], "--risk"),
                                        (["--baselines", "nelder_mead"], "--baselines"),
                                        (["--verify", "-1"], "--verify"),
                                        (["--baseline-seconds", "0"], "--baseline-seconds"),
                                        (["--limit-weight", "-1"], "--limit-weight"),
                                        # the gradient keeps a state per step and trajectory
                                        (["--batch", "1000000000"], "--batch"),
                                        # a draw of 8 / 1e-15 scenarios ranked per step
                                        (["--risk", "cvar:0.999999999999999"], "--risk"),
                                        # options that would have no effect
                                        (["--budget", "1", "--no-budget"], "--no-budget"),
                                        (["--baseline", "5", "--baselines", "cma_es"],
                                         "--baseline"),
                                        (["--baseline-seconds", "5", "--baselines", "none"],
                                         "--baseline-seconds"),
                                        (["--no-tail-screen"], "--no-tail-screen")])
def test_bad_options(bad, where, tmp_path, capsys):
    assert main(["tune", "--out", str(tmp_path / "x"), *bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and where in err[0]
    assert not (tmp_path / "x").exists()


def test_controller_without_fixed_time_gains_is_refused(tmp_path, capsys):
    from ftsmc_jax import controllers

    others = [n for n in controllers.names() if not controllers.lookup(n).has_fixed_time_gains]
    for name in others:
        assert main(["tune", "--out", str(tmp_path / "x"), "--set",
                     f"controller.kind={name!r}"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "controller.kind" in err[0]
        assert not (tmp_path / "x").exists()


# the keys of a manifest written by the first version of ``ftsmc tune``
FIRST_MANIFEST_KEYS = {
    "baseline", "batch", "bound", "budget", "command", "config", "de0", "e0", "effort_weight",
    "fixed_batch", "force", "force_amplitude", "held_out", "limit_weight", "lr", "no_budget",
    "overrides", "patience", "plant_error", "seed", "steps", "t_final", "torque_limit",
    "val_every", "variation_weight"}


def test_manifest_keeps_the_keys_runs_were_resumed_with(tmp_path, capsys):
    """The manifest holds the first version's keys (the parsed arguments less --out and
    --resume, with the resolved configuration in place of --config), with the values the
    command line parsed whether the spec comes from the command line or from Python, and the
    name of the gains' map: a run whose manifest lacks it (written with the first version's
    map, under which its checkpoint means other gains) is refused, naming it, untouched."""
    import dataclasses

    from ftsmc_experiments.cli import build_parser
    from ftsmc_tuning.parametrize import PARAMETRIZATION
    from ftsmc_tuning.study import LR_WITH_LIMIT, MANIFEST, manifest, resolved_config

    first_options = TUNE[:TUNE.index("--baselines")]     # the options the first version had
    args = build_parser().parse_args([*first_options, "--out", "unused", "--set",
                                      "controller.k1=[40,20]"])
    spec = dataclasses.replace(TUNE_RUN, overrides=("controller.k1=[40,20]",),
                               baselines=TuneSpec().baselines, verify=TuneSpec().verify)
    cfg = resolved_config(spec)
    got = manifest(spec, cfg)
    assert set(got) == FIRST_MANIFEST_KEYS | {"parametrization"}
    # options added later are in the manifest where they differ from their defaults
    assert set(manifest(TUNE_RUN, cfg)) == FIRST_MANIFEST_KEYS | {"baselines", "verify",
                                                                  "parametrization"}
    parsed = json.loads(json.dumps({k: getattr(args, k) for k in FIRST_MANIFEST_KEYS - {"config"}},
                                   default=list))
    # --lr now defaults to the task's rate; the manifest holds the rate used (the first
    # version's parsed default, 0.1, with the torque limit), so those runs still resume
    assert parsed["lr"] is None
    parsed["lr"] = LR_WITH_LIMIT
    assert got == {**parsed, "parametrization": PARAMETRIZATION, "config": cfg}
    assert cfg["controller"]["k1"] == [40.0, 20.0] and cfg["simulation"]["t_final"] == 0.03

    old_run = tmp_path / "first-map"
    old_run.mkdir()
    first = {k: v for k, v in manifest(TUNE_RUN, resolved_config(TUNE_RUN)).items()
             if k != "parametrization"}
    (old_run / MANIFEST).write_text(json.dumps(first))
    (old_run / "checkpoint.npz").write_bytes(b"first version")
    assert main([*TUNE, "--out", str(old_run), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'parametrization'" in err[0]
    assert sorted(p.name for p in old_run.iterdir()) == ["checkpoint.npz", MANIFEST]
    assert json.loads((old_run / MANIFEST).read_text()) == first

    # a tail-risk run written before tail screening (which it did not use) is refused too
    cvar = dataclasses.replace(TUNE_RUN, risk="cvar:0.9")
    now = manifest(cvar, resolved_config(cvar))
    assert now["tail_screen"] is True
    before = {k: v for k, v in now.items() if k != "tail_screen"}
    (old_run / MANIFEST).write_text(json.dumps(before))
    assert main([*TUNE, "--risk", "cvar:0.9", "--out", str(old_run), "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'tail_screen'" in err[0]


@pytest.mark.slow
def test_tuner_gradient_matches_central_differences(tuned):
    """The tuner's own value_and_grad (the program ``ftsmc tune`` runs: parametrization,
    budget scaling, the surrogate loop with the torque penalty, the batch mean) against
    central differences along random directions, float64. Built from the same arguments as
    the ``tuned`` run, so its compiled program comes from the session's cache."""
    from ftsmc_tuning.study import build_tuner, resolved_config

    tuner, budget = build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))
    batch = tuner.train_batch(0)
    u0 = jax.tree_util.tree_map(lambda a: a + 0.1, tuner.param.raw(tuner.setup.system.gains))
    value, grad = tuner.value_and_grad(u0, batch)
    assert np.isfinite(float(value)) and budget is not None
    for i in range(3):
        d = _random_raw(jax.random.PRNGKey(10 + i), u0, 1.0)
        eps = 1e-6
        plus = tuner.value_and_grad(jax.tree_util.tree_map(lambda a, b: a + eps * b, u0, d),
                                    batch)[0]
        minus = tuner.value_and_grad(jax.tree_util.tree_map(lambda a, b: a - eps * b, u0, d),
                                     batch)[0]
        fd = float(plus - minus) / (2 * eps)
        ad = sum(float(jnp.sum(a * b)) for a, b in zip(jax.tree_util.tree_leaves(grad),
                                                        jax.tree_util.tree_leaves(d)))
        assert ad == pytest.approx(fd, rel=2e-5), (i, ad, fd)


@pytest.mark.slow
def test_verification_runs_the_held_out_monte_carlo_on_the_tuned_plant(tuned):
    """The verification studies: the Monte Carlo engine on held-out scenarios of the tuning
    distribution (their mean ISE equals the tuner's own cost of the same scenarios, which
    fails if the engine drew other scenarios, ran another plant or other gains), side by side
    in report.md with intervals."""
    from ftsmc_tuning.parametrize import gains_from_columns
    from ftsmc_tuning.study import build_tuner, resolved_config
    from ftsmc_tuning.verify import VERIFY_SEED_OFFSET

    report = json.loads((tuned / "report.json").read_text())
    v = report["verification"]
    tuner, _ = build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))
    for name in ("initial", "tuned"):
        assert v[name]["n"] == 16 and v[name]["inaccurate"] == 0
        g = gains_from_columns(report["gains"][name], tuner.setup.system.gains)
        own = tuner.set_cost(g, VERIFY_SEED_OFFSET, 16 // TUNE_RUN.batch)
        # the clipped loop amplifies the last-bit differences between batch widths (16 lanes
        # here, 2 in the tuner) to ~1e-5 relative (measured); a wrong draw, plant or gain
        # set is off by far more
        assert v[name]["ise"]["mean"]["value"] == pytest.approx(own, rel=1e-4)
        lo, hi = v[name]["ise"]["mean"]["ci95"]
        assert lo < v[name]["ise"]["mean"]["value"] < hi
        assert 0 <= v[name]["failure_rate"]["value"] <= 1
    md = (tuned / "report.md").read_text()
    assert "| ISE, sum over joints (rad^2 s), p99 |" in md and "| random search |" in md
    assert (tuned / "cost_vs_time.png").stat().st_size > 1000


@pytest.mark.slow
def test_cma_es_keeps_every_candidate_feasible_and_improves_its_batch_cost(tuned):
    """CMA-ES in the tuner's parametrization for 4 generations: every generation's mean meets
    the budget and the fixed-time conditions, evaluations come in whole generations, and the
    answer's training cost on the batches it saw is below the start's (CMA-ES that does
    nothing, or searches the wrong space, fails)."""
    from ftsmc_tuning import blackbox
    from ftsmc_tuning.study import build_tuner, resolved_config

    tuner, budget = build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))
    r = blackbox.cma_es(tuner, seconds=None, seed=3, generations=4)
    assert r.evaluations == 4 * blackbox.CMA_POPULATION and len(r.snapshots) == 4
    for snap in r.snapshots:
        g = snap.gains
        assert tuner.bound(g) <= budget * (1 + 1e-12)
        assert float(jnp.min(g.k1)) > 0 and 0 < float(g.alpha1) < 1 and float(g.beta2) > 1
    seen = r.evaluations // blackbox.CMA_POPULATION
    start = np.mean([float(tuner.cost_of_gains(tuner.setup.system.gains, tuner.train_batch(k)))
                     for k in range(seen)])
    answer = np.mean([float(tuner.cost_of_gains(r.gains, tuner.train_batch(k)))
                      for k in range(seen)])
    assert answer < start


@pytest.mark.slow
def test_a_diverged_training_step_returns_to_the_best_gains_with_half_the_step(tuned):
    """A step whose training cost is not finite must not leave the iterate where a scenario
    diverged (skipping it would, for good): the iterate returns to the best validated gains
    and the next steps are half as long (Adam's step is linear in its learning rate)."""
    from ftsmc_tuning.study import build_tuner, resolved_config

    tuner, _ = build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))
    ones = jax.tree_util.tree_map(jnp.ones_like, tuner.param.raw(tuner.setup.system.gains))
    calls = []

    def fake_value_and_grad(u, batch):      # a constant gradient; step 2's cost diverges
        calls.append(u)
        return (jnp.nan if len(calls) == 3 else 1.0), ones

    tuner.value_and_grad = fake_value_and_grad
    leaves = lambda u: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(u)])  # noqa: E731
    state = tuner.run(tuner.initial_state())
    assert state["step_scale"] == 0.5 and len(calls) == TUNE_RUN.steps
    np.testing.assert_array_equal(leaves(calls[3]), leaves(state["best_u"]))
    full = leaves(calls[1]) - leaves(calls[0])         # Adam's first steps: -lr sign(g)
    half = leaves(state["u"]) - leaves(calls[3])
    np.testing.assert_allclose(full, -tuner.opts.lr, rtol=1e-6)
    np.testing.assert_allclose(half, -tuner.opts.lr / 2, rtol=1e-3)


@pytest.mark.slow
def test_tail_screening_gives_the_gradient_of_the_risk_of_the_whole_draw(tuned):
    """With ``--risk cvar:A`` a step draws ``batch / (1 - A)`` scenarios, ranks them by a
    forward pass and differentiates through the ``batch`` worst only. Its value and gradient
    must be those of the CVaR of the whole draw, which fails if the ranking picked other
    scenarios, weighted them otherwise, or lost the parametrization. At level 0.75 the tail
    of a draw of 8 is exactly its 2 worst, each of weight 1/2 (tuning/risk.py): the CVaR and
    its gradient are the mean of theirs. Each scenario's own cost and gradient come from the
    mean objective's program (the same surrogate and penalty weight) on a batch of that
    scenario twice, ranked here with numpy."""
    import dataclasses

    from ftsmc_tuning.study import build_tuner, resolved_config

    spec = dataclasses.replace(TUNE_RUN, risk="cvar:0.75")     # draw 8, tail mass 2
    tuner, _ = build_tuner(spec, resolved_config(spec))
    mean_tuner, _ = build_tuner(TUNE_RUN, resolved_config(TUNE_RUN))
    assert tuner.screen == 8 and tuner.validation_batches == 2 * 4
    assert tuner.limit_weight == mean_tuner.limit_weight > 0
    u0 = jax.tree_util.tree_map(lambda a: a + 0.1, tuner.param.raw(tuner.setup.system.gains))
    draw = tuner.train_batch(0)
    flat = lambda t: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(t)])  # noqa: E731
    own = [mean_tuner.value_and_grad(u0, jax.tree_util.tree_map(lambda a: a[np.array([i, i])], draw))
           for i in range(8)]
    costs = np.array([float(v) for v, _ in own])
    np.testing.assert_allclose(np.asarray(tuner.screen_costs(u0, draw)), costs, rtol=1e-12)
    worst = np.argsort(-costs)[:2]
    assert set(worst) != {0, 1}      # the tail is not the draw's first batch
    ref_value = costs[worst].mean()
    ref = (flat(own[worst[0]][1]) + flat(own[worst[1]][1])) / 2
    value, grad = tuner.step_value_and_grad(u0, 0)
    assert float(value) == pytest.approx(ref_value, rel=1e-12)
    np.testing.assert_allclose(flat(grad), ref, rtol=1e-10, atol=1e-12 * np.max(np.abs(ref)))
