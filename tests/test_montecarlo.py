"""``ftsmc montecarlo``: results independent of chunking, devices and processes (byte for
byte), a real kill followed by ``--resume``, the statistics, the scenario distribution and
bad options."""
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftsmc_experiments.cli import main
from ftsmc_jax.builders import build_setup
from ftsmc_jax.config import ConfigError, resolve_config
from ftsmc_jax.montecarlo import (MonteCarloSpec, StudyRunner, check_fits, run_montecarlo,
                                  slice_indices, scenarios_in_slice)
from ftsmc_jax.scenarios import ScenarioDistribution, draw_scenario
from ftsmc_jax.stats import describe, quantile_interval, wilson_interval

N = 24
STUDY = ["montecarlo", "--n", str(N), "--seed", "3", "--t-final", "0.05"]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _files(folder):
    return {name: (folder / name).read_bytes() for name in ("scenarios.csv", "summary.json")}


def _subprocess(args, devices=1, **kw):
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    return subprocess.Popen([sys.executable, "-m", "ftsmc_experiments", *args], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kw)


#: what the reference study's kept trajectories saw: the thread that compiled their program, the
#: chunk files written by then, and whether the merge was given the program
KEPT_SEEN = {}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("mc") / "one_chunk"
    program, kept = StudyRunner.kept_program, StudyRunner.kept_trajectories

    def recorded_program(runner):
        KEPT_SEEN.setdefault("threads", []).append(threading.current_thread())
        KEPT_SEEN["chunks_at_start"] = len(list(runner.chunk_dir.glob("chunk_*.npz")))
        return program(runner)

    def recorded_kept(runner, redo=None, compiled=None):
        KEPT_SEEN["given"] = compiled is not None
        return kept(runner, redo, compiled)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(StudyRunner, "kept_program", recorded_program)
        mp.setattr(StudyRunner, "kept_trajectories", recorded_kept)
        assert main([*STUDY, "--chunk", str(N), "--keep", "2", "--workers", "1",
                     "--out", str(out)]) == 0
    return out


def test_writes_results_and_figures(reference):
    lines = (reference / "scenarios.csv").read_text().splitlines()
    assert len(lines) == N + 1
    header = lines[0].split(",")
    for col in ("index", "e0_1", "de0_2", "force_amplitude", "mass_error", "settling_time_1",
                "steady_state_error_2", "peak_torque_1", "diverged", "failed"):
        assert col in header
    assert [int(ln.split(",")[0]) for ln in lines[1:]] == list(range(N))
    summary = json.loads((reference / "summary.json").read_text())
    assert summary["n"] == N
    st = summary["metrics"]["settling_time"]["joint_1"]
    for key in ("mean", "mean_ci", "std", "q0.5", "q0.9", "q0.99", "q0.999", "max", "q0.9_ci"):
        assert key in st
    assert 0 <= summary["failure"]["rate"] <= 1
    for name in ("distributions.png", "settling_vs_e0.png", "trajectories.png"):
        assert (reference / name).stat().st_size > 1000


def test_the_kept_trajectories_program_compiles_beside_the_slice_program(reference):
    """The figures' full trajectories need no chunk: their program compiles once, on a thread
    of its own that starts before any chunk is written, and the merge runs it instead of
    compiling it after the last chunk."""
    threads = KEPT_SEEN["threads"]
    assert len(threads) == 1 and threads[0] is not threading.main_thread()
    assert KEPT_SEEN["chunks_at_start"] == 0
    assert KEPT_SEEN["given"]


def test_chunk_size_and_workers_do_not_change_the_results(reference, tmp_path):
    """Chunks of 5 (five chunks over the one 32-lane slice), three of them computed at once
    in threads that share one compiled program, against one chunk computed alone."""
    out = tmp_path / "chunks_of_5"
    assert main([*STUDY, "--chunk", "5", "--workers", "3", "--keep", "0",
                 "--out", str(out)]) == 0
    assert len(list((out / "chunks").glob("chunk_*.npz"))) == 5
    assert json.loads((out / "run_info.json").read_text())["workers"] == 3
    assert _files(out) == _files(reference)


@pytest.mark.slow
def test_two_devices_give_the_same_bytes(reference, tmp_path):
    """One device per core, as on this machine: the one slice and its padding copy run at
    once, one per device, and the assembled results are those of one device. (Each device
    compiles its own copy of the program; with two, not four, the test costs half.)"""
    out = tmp_path / "two_devices"
    p = _subprocess([*STUDY, "--chunk", "8", "--keep", "0", "--out", str(out)], devices=2)
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err.decode()
    assert "on 2 device(s)" in err.decode()
    assert _files(out) == _files(reference)


@pytest.mark.slow
def test_kill_then_resume_gives_the_same_bytes(reference, tmp_path):
    out = tmp_path / "killed"
    args = [*STUDY, "--chunk", "3", "--keep", "0", "--out", str(out)]
    p = _subprocess(args)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and p.poll() is None:
        if len(list((out / "chunks").glob("chunk_*.npz"))) >= 2:
            break
        time.sleep(0.05)
    assert p.poll() is None, "the run ended before it could be killed"
    p.send_signal(signal.SIGKILL)
    p.wait()
    done = len(list((out / "chunks").glob("chunk_*.npz")))
    assert 2 <= done < 8 and not (out / "scenarios.csv").exists()
    # without --resume the folder is refused, untouched
    assert main(args) == 2
    assert main([*args, "--resume"]) == 0
    assert _files(out) == _files(reference)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_share_one_study(reference, tmp_path):
    out = tmp_path / "two_processes"
    common = [*STUDY, "--chunk", "4", "--keep", "0", "--out", str(out), "--num-processes",
              "2", "--coordinator", f"127.0.0.1:{_free_port()}"]
    procs = [_subprocess([*common, "--process-id", str(i)]) for i in (0, 1)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err.decode()
    assert _files(out) == _files(reference)


@pytest.mark.parametrize("bad, where", [
    (["--n", "-3"], "--n"),
    (["--force", "gusts"], "--force"),
    (["--plant-error", "0.5", "0.1"], "--plant-error"),
    (["--e0", "nan"], "--e0"),
    (["--chunk", "0"], "--chunk"),
    (["--workers", "0"], "--workers"),
    (["--process-id", "2", "--num-processes", "2"], "--process-id"),
    # sizes: one trajectory's network; a queue's lanes of it (1.6 GB each); a queue's lanes
    # of the stiff fallback's Jacobian (two ~40,000^2 matrices each, 26 GB)
    (["--set", "rbf.nodes=100000000000"], "rbf.nodes"),
    (["--set", "rbf.nodes=100000000", "--set", "simulation.stiff_fallback=none"], "rbf.nodes"),
    (["--set", "rbf.nodes=20000"], "simulation.stiff_fallback"),
])
def test_bad_options_end_with_status_2(bad, where, tmp_path, capsys):
    out = tmp_path / "never"
    args = ["montecarlo", "--n", "4", "--out", str(out)]
    # later options win in argparse, so the bad value replaces the good one
    assert main([*args, *bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and where in err[0]
    assert not out.exists()


def test_one_python_call_on_a_spec_gives_the_same_bytes(reference, tmp_path):
    """No argparse: the spec and one function call run the same study as the command."""
    out = tmp_path / "from_python"
    result = run_montecarlo(MonteCarloSpec(n=N, seed=3, t_final=0.05, chunk=7, keep=0), out,
                            log=None)
    assert _files(out) == _files(reference)
    summary = json.loads((reference / "summary.json").read_text())
    assert result.n == N and result.summary == summary
    assert result.failure_rate == summary["failure"]["rate"]


# ----------------------------------------------------------------------------- chunking
def _evaluate_in_chunks(runner, chunk):
    parts = [runner.evaluate(start, min(runner.n, start + chunk))
             for start in range(0, runner.n, chunk)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@pytest.fixture(scope="module")
def narrow_runner(tmp_path_factory):
    """40 scenarios in 16-lane slices: three slices, the last one padded, each streamed
    through 5 lanes (so that lanes take new scenarios as others finish)."""
    spec = MonteCarloSpec(n=40, seed=9, t_final=0.01, keep=0)
    cfg = spec.resolve()

    def make(chunk):   # one compiled program for every chunking (the runners share it)
        return StudyRunner(cfg, dataclasses.replace(spec, chunk=chunk),
                           tmp_path_factory.mktemp("narrow"), max_lanes=16, queue_lanes=5)
    return make


def test_each_slice_holds_the_same_indices_for_any_chunking(narrow_runner, monkeypatch):
    """What the compiled program sees: for every chunking, only whole index-aligned slices
    (scenario i in lane i % 16 of slice i // 16), the last one padded with n - 1."""
    canonical = [slice_indices(w, 16, 40) for w in range(3)]
    assert canonical[2].tolist() == list(range(32, 40)) + [39] * 8
    for chunk in (40, 16, 7, 13, 20, 3):
        runner = narrow_runner(chunk)
        seen = []
        monkeypatch.setattr(runner, "_sharded_call",
                            lambda fn, indices, r=runner: seen.append(indices.copy())
                            or StudyRunner._sharded_call(r, fn, indices))
        data = _evaluate_in_chunks(runner, chunk)
        assert data["index"].tolist() == list(range(40))
        for indices in seen:
            assert any(np.array_equal(indices, c) for c in canonical), (chunk, indices)
        # each chunk evaluates exactly the slices it overlaps
        overlapped = sum(len(range(start // 16, (min(40, start + chunk) - 1) // 16 + 1))
                         for start in range(0, 40, chunk))
        assert len(seen) == overlapped, chunk


def test_a_slice_s_padding_costs_no_attempt(narrow_runner):
    """The last slice's 8 lanes past the study's end hold copies of scenario 39 (the
    compiled shape is fixed); the queue leaves them out, so they take no attempt, while each
    of the study's 8 scenarios in that slice is integrated."""
    runner = narrow_runner(40)
    assert scenarios_in_slice(jnp.asarray(slice_indices(2, 16, 40))) == 8
    assert scenarios_in_slice(jnp.asarray(slice_indices(1, 16, 40))) == 16
    assert scenarios_in_slice(jnp.asarray(slice_indices(0, 16, 1))) == 1
    _, (_, steps) = runner._slice_program()(runner.setup.system,
                                            jnp.asarray(slice_indices(2, 16, 40)))
    accepted = np.asarray(steps.accepted)
    assert np.all(accepted[:8] > 0) and np.all(accepted[8:] == 0), accepted


def test_chunks_straddling_slices_give_the_same_bits(narrow_runner):
    whole = narrow_runner(40)
    expected = whole.csv_text(_evaluate_in_chunks(whole, 40))
    for chunk in (7, 13, 20, 3):
        runner = narrow_runner(chunk)
        data = _evaluate_in_chunks(runner, chunk)
        assert runner.csv_text(data) == expected, chunk


@pytest.mark.slow
def test_chunking_at_the_real_slice_width(tmp_path):
    """1030 scenarios: two 1024-lane slices; chunks of 500 straddle the boundary."""
    spec = MonteCarloSpec(n=1030, seed=11, t_final=0.002, keep=0)
    cfg = spec.resolve()
    texts = []
    for chunk in (1030, 500):
        runner = StudyRunner(cfg, dataclasses.replace(spec, chunk=chunk), tmp_path / str(chunk))
        assert runner.lanes == 1024
        texts.append(runner.csv_text(_evaluate_in_chunks(runner, chunk)))
    assert texts[0] == texts[1]


def test_the_process_cache_makes_each_value_once_and_keeps_the_most_recent():
    import threading

    from ftsmc_jax._process_cache import ProcessCache

    cache, made = ProcessCache(kept=2), []

    def make(key):
        def build():
            made.append(key)
            time.sleep(0.01)        # threads asking at once still get one value
            return object()
        return build

    threads = [threading.Thread(target=cache.get, args=("a", make("a"))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    a = cache.get("a", make("a"))
    cache.get("b", make("b"))
    assert cache.get("a", make("a")) is a        # used last: "b" is now the oldest
    cache.get("c", make("c"))
    assert cache.get("a", make("a")) is a and made == ["a", "b", "c"]
    cache.get("b", make("b"))                   # "b" was dropped, so it is made again
    assert made == ["a", "b", "c", "b"]


def test_runners_share_a_program_only_where_it_is_the_same(tmp_path):
    """Studies in one process share their slice program where it is the same program: a
    resumed study, a notebook's second run, and studies that differ only in gains (a tuning
    run's two verification studies: the system is the program's argument). Another
    controller, seed, horizon or queue width gets its own. A study of other gains run through
    the shared program gives the bytes of one run through its own program."""
    spec = MonteCarloSpec(n=8, seed=5, t_final=0.01, keep=0)

    def config(s=spec, **cfg_changes):
        cfg = s.resolve()
        for section, values in cfg_changes.items():
            cfg[section] = {**cfg[section], **values}
        return cfg

    def program(s=spec, queue_lanes=3, **cfg_changes):
        return StudyRunner(config(s, **cfg_changes), s, tmp_path,
                           queue_lanes=queue_lanes)._slice_program()

    first = program()
    assert program() is first and program(dataclasses.replace(spec, chunk=3)) is first
    assert program(controller={"k1": [2.0, 2.0]}) is first
    others = [program(controller={"kind": "ftsmc"}), program(dataclasses.replace(spec, seed=6)),
              program(dataclasses.replace(spec, t_final=0.02)), program(queue_lanes=4)]
    assert all(p is not first for p in others)
    assert len({id(p) for p in others}) == len(others)

    other_gains = config(controller={"k1": [2.0, 2.0]})
    shared = StudyRunner(other_gains, spec, tmp_path / "shared", queue_lanes=3)
    own = StudyRunner(other_gains, spec, tmp_path / "own", queue_lanes=3)
    own._slice_program = own._study_fn          # a program of its own, not the shared one
    a, b = shared.evaluate(0, spec.n), own.evaluate(0, spec.n)
    assert all(a[k].tobytes() == b[k].tobytes() for k in a)
    paper = StudyRunner(config(), spec, tmp_path / "paper", queue_lanes=3).evaluate(0, spec.n)
    assert paper["ise"].tobytes() != a["ise"].tobytes()     # the gains matter here


# ----------------------------------------------------------------------------- size check
def test_a_table_that_cannot_fit_is_refused_at_once(tmp_path, capsys):
    out = tmp_path / "never"
    start = time.monotonic()
    assert main(["montecarlo", "--n", "1000000000000", "--out", str(out)]) == 2
    assert time.monotonic() - start < 30
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ftsmc: error: --n 1000000000000")
    assert "TiB" in err[0]
    assert not out.exists() and os.listdir(tmp_path) == []


def test_the_size_check_passes_a_table_that_fits(tmp_path):
    check_fits(100_000, 2, tmp_path / "a" / "b")   # ~80 MB: fits any machine that runs this
    with pytest.raises(ConfigError, match="--n"):
        check_fits(10**15, 2, tmp_path)


def test_resume_refuses_a_changed_study(reference, capsys):
    assert main([*STUDY, "--chunk", str(N), "--keep", "2", "--out", str(reference),
                 "--resume", "--set", "controller.k1=[40, 20]"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # the key that changed and its value there, not the whole configuration
    assert len(err) == 1 and "'config.controller.k1'" in err[0] and "([50.0, 20.0] there)" in err[0]


# ----------------------------------------------------------------------------- pieces
def test_wilson_interval_closed_forms():
    z = 1.959963984540054
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(z * z / (10 + z * z), rel=1e-12)
    lo, hi = wilson_interval(5, 10)
    assert lo + hi == pytest.approx(1.0, rel=1e-12)     # symmetric about 1/2


def test_describe_matches_numpy_and_brackets_quantiles():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(20000)
    d = describe(np.concatenate([x, [np.inf]]))
    assert d["n"] == 20000 and d["n_infinite"] == 1
    assert d["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert d["std"] == pytest.approx(x.std(ddof=1), rel=1e-12)
    # the standard normal's 0.9 quantile (1.2816) lies in the interval of the 0.9 quantile
    lo, hi = d["q0.9_ci"]
    assert lo <= 1.2815515655446004 <= hi and hi - lo < 0.1
    assert quantile_interval(np.sort(x[:10]), 0.999)[1] == np.sort(x[:10])[-1]


def test_a_diverged_trajectory_is_a_failure_even_when_flagged():
    """Flagged trajectories are not judged on their settling, but a non-finite state is a
    failure whatever the integrator did (``--e0 1e300``: every one diverged and flagged, and
    the failure rate was 0)."""
    from types import SimpleNamespace

    runner = SimpleNamespace(t_final=1.0, inaccurate=StudyRunner.inaccurate)
    data = {"index": np.arange(5), "diverged": np.array([0, 0, 1, 1, 0]),
            "inaccurate": np.array([0, 1, 1, 0, 0]),
            "settling_time": np.array([[0.5, 0.5], [1.0, 0.2], [0.5, 0.5], [0.5, 0.5],
                                       [0.3, 1.0]])}
    np.testing.assert_array_equal(StudyRunner.failed(runner, data),
                                  [False, False, True, True, True])


def test_times_cut_off_by_the_horizon_mark_their_statistics_as_lower_bounds():
    """Exponential times cut at the horizon 2: a quantile below it equals the uncut sample's
    (every cut value lies above it); the mean, the max and the quantiles at it are marked."""
    from ftsmc_jax.stats import describe_censored

    x = np.random.default_rng(1).exponential(1.0, 4000)
    cut = np.minimum(x, 2.0)
    d, full = describe_censored(cut, 2.0), describe(x)
    assert d["censored"]["count"] == int(np.sum(x >= 2.0)) > 400   # ~13.5 %
    assert d["q0.5"] == full["q0.5"] and d["q0.5_ci"] == full["q0.5_ci"]
    assert d["mean"] < full["mean"]
    assert set(d["censored"]["lower_bounds"]) == {"mean", "mean_ci", "max", "q0.9", "q0.9_ci",
                                                  "q0.99", "q0.99_ci", "q0.999", "q0.999_ci"}
    whole = describe_censored(cut[cut < 1.5], 2.0)
    assert whole["censored"] == {"at": 2.0, "count": 0, "lower_bounds": []}


@pytest.fixture(scope="module")
def system():
    return build_setup(resolve_config()).system


@pytest.mark.parametrize("region", ["ball", "box"])
def test_draws_fill_the_region(system, region):
    dist = ScenarioDistribution(region=region, e0=0.3, de0=2.0, force_amplitude=(0.1, 0.2),
                                plant_error=(-0.1, 0.3))
    _, d = jax.vmap(lambda i: draw_scenario(dist, system, 7, i))(jnp.arange(4000))
    e0, de0 = np.asarray(d.e0), np.asarray(d.de0)
    if region == "ball":
        r = np.linalg.norm(e0, axis=1)
        assert r.max() <= 0.3 + 1e-12 and np.linalg.norm(de0, axis=1).max() <= 2.0 + 1e-12
        # uniform in the disc: P(r < R/2) = 1/4 (4000 draws: 3 sigma = 0.02)
        assert abs(np.mean(r < 0.15) - 0.25) < 0.025
    else:
        assert np.abs(e0).max() <= 0.3 and np.abs(e0).max() > 0.29
    fa = np.asarray(d.force_amplitude)
    assert fa.min() >= 0.1 and fa.max() <= 0.2
    assert np.asarray(d.mass_error).min() >= -0.1 and np.asarray(d.gravity_error).max() <= 0.3


def test_a_draw_depends_only_on_seed_and_index(system):
    dist = ScenarioDistribution()
    batch, _ = jax.vmap(lambda i: draw_scenario(dist, system, 5, i))(jnp.arange(10))
    alone, _ = draw_scenario(dist, system, 5, 7)
    for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(batch)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[7])
    other, _ = draw_scenario(dist, system, 6, 7)
    assert not math.isclose(float(other.q0[0]), float(alone.q0[0]))


@pytest.mark.slow
def test_stalled_scenarios_are_recomputed_by_the_stiff_pair_for_any_chunking(tmp_path):
    """Torque-limited scenarios whose start is stiff, run by the explicit pair (the stiff
    pair is the default with a limit): those its pace check halts come back recomputed by
    the stiff pair, marked ``stiff_rerun`` and not flagged; chunks that straddle the 4-lane
    slices give the same bytes."""
    spec = MonteCarloSpec(n=5, seed=3, t_final=0.03, keep=0, torque_limit=50.0,
                          overrides=("simulation.method='dopri5'",))
    cfg, texts = spec.resolve(), []
    for chunk in (5, 3):
        runner = StudyRunner(cfg, dataclasses.replace(spec, chunk=chunk), tmp_path / str(chunk),
                             max_lanes=4, queue_lanes=3)
        data = _evaluate_in_chunks(runner, chunk)
        texts.append(runner.csv_text(data))
    redone = data["stiff_rerun"].astype(bool)
    assert 0 < redone.sum() < spec.n, data["accepted_steps"]
    assert not data["inaccurate"].any() and not data["stalled"].any()
    assert np.all(np.isfinite(data["ise"]))
    assert texts[0] == texts[1]


def test_studies_on_threads_write_their_figures_safely(reference, tmp_path):
    """Matplotlib is not thread-safe, and the tuner's verification studies run at once:
    figures drawn on two threads at the same time come out whole (without the figure lock
    this failed in matplotlib's mathtext parser)."""
    import concurrent.futures

    from ftsmc_jax.montecarlo_figures import write_figures
    chunk = np.load(next((reference / "chunks").glob("chunk_*.npz")))
    # the study's scenarios 40 times over, the log-scaled panels spread over six decades (so
    # that every axis draws its tick labels through mathtext)
    data = {k: np.concatenate([chunk[k]] * 40) for k in chunk}
    spread = 10.0 ** np.random.default_rng(0).uniform(-3, 3, data["peak_torque"].shape)
    for key in ("steady_state_error", "peak_torque"):
        data[key] = data[key] * spread
    summary = json.loads((reference / "summary.json").read_text())
    failed = np.zeros(len(data["index"]), bool)

    def draw(k):
        out = tmp_path / str(k)
        out.mkdir()
        for _ in range(6):
            names = write_figures(out, data, summary, None, failed)
        return [(out / name).stat().st_size for name in names]

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        sizes = list(pool.map(draw, range(2)))
    assert all(s > 1000 for sizes_k in sizes for s in sizes_k)


def test_the_time_left_is_paced_after_the_first_round(monkeypatch):
    """The first round of chunks (one per worker) carries the compilation: the time left is
    the pace of the chunks after it, not of all since the start (which made a short study's
    first estimate 40x too long)."""
    import types

    from ftsmc_jax import montecarlo

    runner = types.SimpleNamespace(n=5000, t_final=2.0, n_chunks=5, chunk=1000, n_devices=1,
                                   workers=2, already_done=0)
    clock = iter([0.0, 30.0, 31.0, 40.0, 41.0, 50.0])   # the start, then each chunk done
    monkeypatch.setattr(montecarlo.time, "perf_counter", lambda: next(clock))
    lines = []
    progress = montecarlo._progress_printer(runner, lines.append)
    for i in range(5):
        progress(1000 * (i + 1), 5000, i)
    assert all("estimated once the first round" in line for line in lines[1:3])
    # 1,000 scenarios in the 9 s after the round's last chunk: 2,000 left at 111/s
    assert "111.1/s, 18 s left" in lines[3]
    assert "200.0/s, 5 s left" in lines[4]
    assert "100.0/s in all, done" in lines[5]
