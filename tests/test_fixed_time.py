"""``ftsmc fixed-time``: on the ideal plant the fixed-time law's measured times respect the
exact bounds (and the reaching time equals the exact integral of (9) from each run's own
S(0)); ntsmc's settling time grows with |e0|; the summary states the comparison with T3."""
import json

import numpy as np
import pytest

from ftsmc_experiments.cli import main
from ftsmc_experiments.fixed_time import FixedTimeSpec, log_log_slope, run_fixed_time
from ftsmc_jax import controllers

pytestmark = pytest.mark.slow   # a whole study per module: the CI's slow step

ARGS = ["fixed-time", "--n", "10", "--e0-min", "0.01", "--e0-max", "3", "--t-final", "1.5",
        "--controllers", "ftsmc", "ntsmc"]


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("ft") / "study"
    assert main([*ARGS, "--out", str(out)]) == 0
    assert (out / "fixed_time.png").stat().st_size > 1000
    return json.loads((out / "fixed_time.json").read_text())


def test_ideal_plant_respects_the_exact_bounds(result):
    r = result["runs"]["ftsmc/ideal"]
    t1 = np.array(result["bounds"]["exact_T1"])
    t12 = np.array(result["bounds"]["exact_T1_plus_T2"])
    reach = np.array(r["reaching_time"], float)
    settle = np.array(r["settling_time"], float)
    assert r["diverged"] == 0 and r["never_reached"] == 0
    assert np.all(reach <= t1)                      # no reaching time exceeds T1*
    assert np.all(reach.max(axis=0) >= 0.9 * t1)    # the largest starts come close to it
    assert np.all(settle <= t12)                    # nor a settling time T1* + T2*
    # |e0| reaches 3 rad in the study
    assert max(result["magnitudes"]) == pytest.approx(3.0)


def test_reaching_time_equals_the_exact_integral(result):
    r = result["runs"]["ftsmc/ideal"]
    # the grid resolves the event to one step (dt = 5e-5 s)
    assert r["exact_prediction_error"] < 1.5e-4
    pred = np.array(r["exact_reaching_prediction"])
    assert np.all(pred > 0)


def test_ntsmc_settling_time_grows_with_the_initial_error(result):
    sl = result["runs"]["ntsmc/ideal"]["settling_slope"]
    assert sl["slope"] > 0 and sl["ci95"][0] > 0


def test_summary_states_the_comparison_with_T3(result):
    T3 = result["bounds"]["paper_T3"]
    for key, line in zip(result["runs"], result["summary"]):
        r = result["runs"][key]
        assert f"{T3:.3f}" in line
        within = r["sup_settling_time"] <= T3 and r["not_settled"] == 0
        assert ("NOT within" not in line) is (within or r["within_paper_T3"] is None)


def test_the_settling_slope_leaves_out_starts_inside_the_band():
    """Starts below the band settle at t = 0 (the default e0_min, 1e-3 rad, is below the
    5e-3 rad band): the slope is that of the others, not NaN."""
    from ftsmc_experiments.fixed_time import _summarise

    m = np.geomspace(1e-3, 3.0, 12)
    inside = m < 5e-3
    settle = np.where(inside, 0.0, 0.2 * m**0.5)[:, None] * np.ones(2)
    t1, t2 = np.full(2, 0.1), np.full(2, 0.2)
    r = _summarise("ntsmc", "ideal", np.full((12, 2), 0.05), settle, np.zeros(12, bool), m,
                   t1, t2, {"paper_T0": 1.0, "paper_T3": 1.0}, 5.0, None)
    assert r["settling_slope"]["n"] == int((~inside).sum()) == 9
    assert r["settling_slope"]["slope"] == pytest.approx(0.5, rel=1e-12)


def test_a_run_cut_off_by_the_horizon_makes_the_supremum_a_lower_bound():
    """A run still outside the band at the horizon counts at the horizon: the sentence says
    "at least" and "NOT within", and the slope leaves that run out."""
    from ftsmc_experiments.fixed_time import _sentence, _summarise

    m = np.geomspace(0.01, 3.0, 6)
    settle = (0.2 * m**0.5)[:, None] * np.ones(2)
    t1, t2, b = np.full(2, 0.1), np.full(2, 0.2), {"paper_T0": 1.0, "paper_T3": 10.0}
    args = (np.full((6, 2), 0.05), None, np.zeros(6, bool), m, t1, t2, b, 5.0, None)
    whole = _summarise("ntsmc", "ideal", *args[:1], settle, *args[2:])
    assert not whole["sup_settling_time_is_lower_bound"] and whole["within_paper_T3"]
    assert "at least" not in _sentence(whole, b) and "NOT" not in _sentence(whole, b)
    settle[-1, 1] = 5.0             # the largest start: joint 2 outside the band at t = 5 s
    cut = _summarise("ntsmc", "ideal", *args[:1], settle, *args[2:])
    line = _sentence(cut, b)
    # T3 = 10 s lies beyond the horizon: whether that run settles within it is unknown
    assert cut["sup_settling_time_is_lower_bound"] and cut["within_paper_T3"] is None
    assert cut["not_settled"] == 1 and "at least 5.0000 s" in line and "undetermined" in line
    assert "1 run did not settle" in line and "NOT" not in line
    b_short = {"paper_T0": 1.0, "paper_T3": 4.0}    # T3 inside the horizon: it did not
    assert _summarise("ntsmc", "ideal", *args[:1], settle, *args[2:6], b_short, *args[7:])[
        "within_paper_T3"] is False
    assert cut["settling_slope"]["n"] == 5 and cut["settling_slope"]["slope"] == pytest.approx(
        0.5, rel=1e-12)


def test_log_log_slope_of_a_power_law():
    x = np.geomspace(0.01, 3, 12)
    s = log_log_slope(x, 2.0 * x**0.7)
    assert s["slope"] == pytest.approx(0.7, rel=1e-12) and s["stderr"] < 1e-12


@pytest.mark.parametrize("bad, where", [(["--e0-min", "1", "--e0-max", "0.5"], "--e0-max"),
                                        (["--controllers", "pid"], "--controllers"),
                                        (["--n", "1"], "--n"),
                                        # 2 x 10^12 runs at once cannot fit in memory
                                        (["--n", "1000000000000"], "--n")])
def test_bad_options(bad, where, tmp_path, capsys):
    assert main(["fixed-time", "--out", str(tmp_path / "x"), *bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and where in err[0]
    assert not (tmp_path / "x").exists()


def test_one_python_call_on_a_spec_matches_the_command(tmp_path, monkeypatch):
    """No argparse: a spec and one function call give the command's bytes. The call's exact
    reaching times are computed in blocks of 2 runs (a block and a part), the command's in
    one: the same bytes."""
    import ftsmc_experiments.fixed_time as fixed_time

    spec = FixedTimeSpec(n=3, e0_min=0.01, e0_max=1.0, t_final=0.05, controllers=("ftsmc",))
    with monkeypatch.context() as patched:
        patched.setattr(fixed_time, "_BLOCK", 2)
        result = run_fixed_time(spec, tmp_path / "python", log=None)
    assert main(["fixed-time", "--n", "3", "--e0-min", "0.01", "--e0-max", "1", "--t-final",
                 "0.05", "--controllers", "ftsmc", "--out", str(tmp_path / "cli")]) == 0
    data = (tmp_path / "python" / "fixed_time.json").read_bytes()
    assert data == (tmp_path / "cli" / "fixed_time.json").read_bytes()
    assert set(result.sup_settling_time) == {"ftsmc/uncertain", "ftsmc/ideal"}
    assert result.sup_settling_time["ftsmc/ideal"] == json.loads(data)["runs"]["ftsmc/ideal"][
        "sup_settling_time"]


def test_default_controllers_are_every_registered_one():
    assert FixedTimeSpec().controllers == controllers.names()
