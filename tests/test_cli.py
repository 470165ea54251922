"""Command line: the simulate contract (files, shapes, resolved configuration) and bad input
(status 2, one line naming the key, no traceback, nothing written)."""
import json
import os
import re
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from ftsmc_experiments.cli import main
from ftsmc_jax.config import resolve_config

SHORT = ["--set", "simulation.t_final=0.05", "--set", "simulation.save_every=0.005"]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "run"
    assert main(["simulate", *SHORT, "--set", "controller.k1=[40, 20]", "--out", str(out)]) == 0
    return out


def test_simulate_writes_the_contract(simulated):
    names = sorted(os.listdir(simulated))
    for required in ("trajectory.npz", "metrics.json", "config.toml", "tracking.png",
                     "torque.png", "disturbance.png"):
        assert required in names
    assert not any(n.startswith(".") for n in os.listdir(simulated.parent))  # no staging left
    data = np.load(simulated / "trajectory.npz")
    t = data["t"]
    np.testing.assert_allclose(t, np.arange(11) * 0.005, atol=1e-12)
    for key in ("q", "dq", "q_ref", "tau", "tau_command", "S", "disturbance",
                "disturbance_estimate"):
        assert data[key].shape == (11, 2), key
        assert np.all(np.isfinite(data[key]))
    # without a torque limit the torque applied is the torque commanded
    np.testing.assert_array_equal(data["tau_command"], data["tau"])
    np.testing.assert_allclose(data["q"][0], [0.2, 0.2])
    np.testing.assert_allclose(data["q_ref"][:, 0], 0.14 * np.sin(0.5 * t), atol=1e-14)
    metrics = json.loads((simulated / "metrics.json").read_text())
    assert metrics["diverged"] is False
    assert len(metrics["metrics"]["steady_state_error"]) == 2


def test_written_config_reproduces_the_run_settings(simulated):
    written = tomllib.loads((simulated / "config.toml").read_text())
    assert written["controller"]["k1"] == [40.0, 20.0]
    assert written["simulation"]["t_final"] == 0.05
    assert resolve_config(simulated / "config.toml") == written


def test_no_plots(tmp_path):
    assert main(["simulate", *SHORT, "--no-plots", "--out", str(tmp_path / "r")]) == 0
    assert not list((tmp_path / "r").glob("*.png"))


BAD = [
    (["--set", "controller.k1=[0, 20]"], "controller.k1"),
    (["--set", "controller.k4=-1"], "controller.k4"),
    (["--set", "controller.alpha1=1.0"], "controller.alpha1"),
    (["--set", "controller.alpha2=0"], "controller.alpha2"),
    (["--set", "controller.beta1=1"], "controller.beta1"),
    (["--set", "controller.beta2=0.5"], "controller.beta2"),
    (["--set", "controller.k2=nan"], "controller.k2"),
    (["--set", "rbf.gamma=inf"], "rbf.gamma"),
    (["--set", "controller.k3=[1, 2, 3]"], "controller.k3"),
    (["--set", "initial.q=[0.1]"], "initial.q"),
    (["--set", "simulation.dt=0"], "simulation.dt"),
    (["--set", "simulation.dt=-1e-4"], "simulation.dt"),
    (["--set", "simulation.t_final=1e-5"], "simulation.t_final"),
    (["--set", "rbf.nodes=0"], "rbf.nodes"),
    (["--set", "rbf.width=0"], "rbf.width"),
    (["--set", "controller.k6=1"], "controller.k6"),
    (["--set", "solver.order=4"], "solver"),
    (["--set", "controller.kind=pid"], "controller.kind"),
    (["--set", "simulation.save_every=0.00007"], "simulation.save_every"),
    # a grid's cells and samples must tile the horizon: the values named
    (["--set", "simulation.t_final=0.0105"],
     "simulation.t_final: must be a whole number of simulation.save_every (got 0.0105 s"),
    (["--set", "simulation.dt=3e-5"],
     "simulation.t_final: must be a whole number of simulation.dt (got 40 s and 3e-05 s)"),
    (["--set", "nodot=3"], "nodot"),
    # samples that cannot fit in memory (1e12 of them): refused before any work
    (["--set", "simulation.t_final=1e9"], "simulation.t_final"),
    (["--set", "simulation.method=euler"], "simulation.method"),
    # float32 gets its own default tolerance (1e-5), but not an rtol it cannot resolve
    (["--set", "simulation.precision=float32", "--set", "simulation.rtol=1e-10"],
     "simulation.rtol"),
    (["--set", "simulation.max_steps=0"], "simulation.max_steps"),
    # integers beyond what a jitted program's argument holds (it overflowed there)
    (["--set", "simulation.max_steps=100000000000000000000000"], "simulation.max_steps"),
    (["--set", "disturbance.seed=100000000000000000000"], "disturbance.seed"),
    # a graded start of ~8e10 steps (it hung building the grid)
    (["--set", "simulation.growth=1.0000000001"], "simulation.growth"),
    # sines of time beyond the vectorised sine's exact range (NaN there): every trajectory
    # would diverge
    (["--set", "reference.frequency=[3e7, 0.5]"], "reference.frequency"),
    (["--set", "disturbance.kind=multisine", "--set", "disturbance.frequency_band=[1, 5e6]"],
     "disturbance.frequency_band"),
]


def assert_bad(capsys, argv, needle, out):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert needle in err, err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("args,key", BAD)
def test_bad_values_exit_2_with_one_line(capsys, tmp_path, args, key):
    out = tmp_path / "never"
    assert_bad(capsys, ["simulate", *args, "--out", str(out)], key, out)


def test_bad_files(capsys, tmp_path):
    out = tmp_path / "never"
    missing = tmp_path / "missing.toml"
    assert_bad(capsys, ["simulate", "--config", str(missing), "--out", str(out)],
               "missing.toml", out)
    broken = tmp_path / "broken.toml"
    broken.write_text("[controller\nk1 = [1, 2]\n")
    assert_bad(capsys, ["simulate", "--config", str(broken), "--out", str(out)],
               "broken.toml", out)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[controller]\ngain = 3\n")
    assert_bad(capsys, ["simulate", "--config", str(unknown), "--out", str(out)],
               "controller.gain", out)
    section = tmp_path / "section.toml"
    section.write_text("[solver]\norder = 4\n")
    assert_bad(capsys, ["simulate", "--config", str(section), "--out", str(out)], "solver", out)
    assert_bad(capsys, ["bounds", "--config", str(missing)], "missing.toml", out)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00\x01binary\n")
    assert_bad(capsys, ["simulate", "--config", str(binary), "--out", str(out)],
               "binary.toml", out)


def test_an_out_that_cannot_be_written_is_refused_before_any_work(capsys, tmp_path):
    """Checked before the run (it used to fail after it): a file, a path under a file, an
    empty path. Refused before the folder is claimed as well: a seed beyond 64 bits, kept
    trajectories or verification studies that cannot fit in memory, a malformed coordinator
    address."""
    afile = tmp_path / "afile"
    afile.write_text("keep me")
    for cmd in (["simulate", "--no-plots"], ["fixed-time"], ["montecarlo", "--n", "4"]):
        for out, needle in ((afile, "--out"), (afile / "sub", "is a file"), ("", "--out")):
            assert main([*cmd, "--out", str(out)]) == 2, (cmd, out)
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and needle in err, err
    assert afile.read_text() == "keep me" and sorted(tmp_path.iterdir()) == [afile]
    out = tmp_path / "never"
    assert_bad(capsys, ["montecarlo", "--n", "4", "--seed", str(2**64), "--out", str(out)],
               "--seed", out)
    # kept trajectories that cannot fit in memory at once (the merge was killed after every
    # chunk was computed): ~430 MB each, 20,000 of them (8.6 TB)
    assert_bad(capsys, ["montecarlo", "--n", "20000", "--keep", "20000", "--t-final", "10",
                        "--set", "simulation.dt=1e-5", "--set", "simulation.save_every=1e-5",
                        "--out", str(out)], "--keep", out)
    # the tuner's verification studies, refused before the tuning (it was after it)
    assert_bad(capsys, ["tune", "--verify", str(10**12), "--out", str(out)], "--verify", out)
    # checked before the folder is claimed (jax.distributed raised an IndexError after it)
    assert_bad(capsys, ["montecarlo", "--n", "4", "--coordinator", "garbage", "--out",
                        str(out)], "--coordinator", out)


def test_a_write_that_fails_at_run_time_is_one_line_and_leaves_the_output_untouched(
        capsys, simulated, monkeypatch):
    """The machine, not the input (a full disk at the end of the run): status 1, one line
    naming the file, no traceback, and the output folder as it was (its files are staged)."""
    import errno

    from ftsmc_jax import _output

    def full(path, obj):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    before = {p.name: p.stat().st_mtime_ns for p in simulated.iterdir()}
    monkeypatch.setattr(_output, "write_json", full)
    assert main(["simulate", *SHORT, "--no-plots", "--out", str(simulated)]) == 1
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("ftsmc: error")]
    assert errors == [err.splitlines()[-1]]     # after the run's progress lines
    assert "No space left on device" in errors[0] and "metrics.json" in errors[0]
    assert {p.name: p.stat().st_mtime_ns for p in simulated.iterdir()} == before


def test_memory_that_runs_out_part_way_is_one_line_naming_the_size_option(
        capsys, tmp_path, monkeypatch):
    """The size checks before any work are lower bounds. Where XLA itself then fails to
    allocate (here a real 4 TiB request), the command says so in one line naming its size
    option, with status 2 and nothing written; another runtime error still raises."""
    import jax
    import jax.numpy as jnp

    import ftsmc_experiments.fixed_time as fixed_time

    def too_large(spec, log):
        jax.jit(lambda a: jnp.broadcast_to(a, (2**40,)) + 1)(jnp.float32(1)).block_until_ready()

    monkeypatch.setattr(fixed_time, "fixed_time_study", too_large)
    out = tmp_path / "ft"
    assert main(["fixed-time", "--n", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("ftsmc: error: --n: too large for this machine's memory")
    assert "4 TiB" in err[-1] and "Traceback" not in "".join(err)
    assert not out.exists()

    def broken(spec, log):
        raise RuntimeError("not memory")

    monkeypatch.setattr(fixed_time, "fixed_time_study", broken)
    with pytest.raises(RuntimeError, match="not memory"):
        main(["fixed-time", "--n", "4", "--out", str(out)])


def test_a_study_in_another_commands_folder_is_refused(capsys, simulated):
    """A Monte Carlo study or a tuning run (new or resumed) in the folder of a simulation:
    their files would mix with its files. Refused, and the folder left as it was."""
    before = {p.name: p.stat().st_mtime_ns for p in simulated.iterdir()}
    for cmd in (["montecarlo", "--n", "4", "--resume"], ["montecarlo", "--n", "4"],
                ["tune", "--resume"]):
        assert main([*cmd, "--out", str(simulated)]) == 2, cmd
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "is not empty and holds no" in err[0], err
    assert {p.name: p.stat().st_mtime_ns for p in simulated.iterdir()} == before


def test_failed_run_leaves_an_existing_output_untouched(capsys, simulated):
    before = {p.name: p.stat().st_mtime_ns for p in simulated.iterdir()}
    assert main(["simulate", "--set", "rbf.width=-1", "--out", str(simulated)]) == 2
    assert {p.name: p.stat().st_mtime_ns for p in simulated.iterdir()} == before


def test_real_process_exit_status_and_no_traceback(tmp_path):
    out = tmp_path / "never"
    proc = subprocess.run([sys.executable, "-m", "ftsmc_experiments", "simulate", "--set",
                           "controller.beta2=1", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "controller.beta2" in proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()
    proc = subprocess.run([sys.executable, "-m", "ftsmc_experiments", "simulate"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--out" in proc.stderr
    assert proc.stderr.strip().count("\n") == 0


def test_three_link_chain_from_a_config_file(tmp_path):
    """n != 2 takes the autodiff Lagrangian; every per-joint key must have n entries."""
    cfg = tmp_path / "three.toml"
    cfg.write_text("""
[arm]
masses = [1.5, 1.0, 0.6]
lengths = [0.4, 0.3, 0.25]
[reference]
amplitude = 0.1
frequency = 0.5
phase = [0.0, 1.0, 2.0]
offset = 0.0
step_size = 0.0
[controller]
k1 = 20.0
k2 = 10.0
k3 = 10.0
k4 = 15.0
k5 = 15.0
[ntsmc]
K = 50.0
[initial]
q = [0.1, 0.2, -0.1]
dq = [0.0, 0.0, 0.0]
[simulation]
t_final = 0.02
save_every = 0.005
""")
    out = tmp_path / "r3"
    assert main(["simulate", "--config", str(cfg), "--no-plots", "--out", str(out)]) == 0
    data = np.load(out / "trajectory.npz")
    assert data["q"].shape == (5, 3) and np.all(np.isfinite(data["tau"]))
    written = tomllib.loads((out / "config.toml").read_text())
    assert written["arm"]["com"] == [0.2, 0.15, 0.125]


# ----------------------------------------------------------------------------- layout
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTALLED_AS = {"ftsmc_jax": "ftsmc_jax", "tuning": "ftsmc_tuning",
                "experiments": "ftsmc_experiments"}


def _sources(folder):
    for dirpath, _, files in os.walk(os.path.join(ROOT, folder)):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(dirpath, name)
                with open(path) as f:
                    yield os.path.relpath(path, ROOT), f.read()


def test_pyproject_installs_every_package_under_its_prefixed_name():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        setup = tomllib.load(f)["tool"]["setuptools"]
    assert setup["package-dir"] == {new: old for old, new in INSTALLED_AS.items()}
    found = set()
    for folder, name in INSTALLED_AS.items():
        for dirpath, _, files in os.walk(os.path.join(ROOT, folder)):
            if "__init__.py" in files:
                rel = os.path.relpath(dirpath, os.path.join(ROOT, folder))
                found.add(name if rel == "." else f"{name}." + rel.replace(os.sep, "."))
    assert set(setup["packages"]) == found
    assert tomllib.loads(open(os.path.join(ROOT, "pyproject.toml")).read())[
        "project"]["scripts"]["ftsmc"] == "ftsmc_experiments.cli:main"


def test_layers_import_only_downward_and_argparse_lives_in_the_command_line():
    upward = ("ftsmc_experiments", "ftsmc_tuning", "import experiments", "import tuning",
              "from experiments", "from tuning")
    for path, text in _sources("ftsmc_jax"):
        assert not any(word in text for word in upward), path
    for path, text in _sources("tuning"):
        assert "ftsmc_experiments" not in text and "from experiments" not in text, path
    for folder in ("ftsmc_jax", "tuning", "experiments"):
        for path, text in _sources(folder):
            if not path.startswith(os.path.join("experiments", "cli")):
                assert not re.search(r"^\s*(import|from) argparse\b", text, re.M), path
                # nothing imports the command line: it is the top layer
                assert "from .cli" not in text or path.endswith("__main__.py"), path
                assert "ftsmc_experiments.cli" not in text, path
