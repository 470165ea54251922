"""Compiled programs kept between runs of ``ftsmc``: where they are kept, that a second run
loads them and writes the same bytes, and that a folder that cannot be made stops nothing."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from ftsmc_experiments.cli.compile_cache import ENV, cache_dir, host_kind

# the plainest law (the quickest to compile) on the error-controlled default: the fixed grid
# reports progress through a host callback, and JAX keeps no program that has one
SIMULATE = ["simulate", "--set", "controller.kind=smc", "--set", "simulation.t_final=0.05",
            "--set", "simulation.save_every=0.005", "--no-plots"]


def _process_env(**extra):
    """The test session's environment without its own cache settings (tests/conftest.py), so
    that the command's defaults decide."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", ENV))}
    env.update(extra)
    return env


def _ftsmc(args, env):
    return subprocess.run([sys.executable, "-m", "ftsmc_experiments", *args],
                          capture_output=True, text=True, timeout=300, env=env)


def test_the_folder_follows_the_settings_and_the_processor(tmp_path):
    for off in ("off", "OFF ", "0", "none", ""):
        assert cache_dir({ENV: off}) is None
    mine = cache_dir({ENV: str(tmp_path)})
    assert mine.parent == tmp_path / "xla"
    assert cache_dir({"XDG_CACHE_HOME": str(tmp_path)}).parent == tmp_path / "ftsmc-jax" / "xla"
    assert cache_dir({}).parent == Path.home() / ".cache" / "ftsmc-jax" / "xla"
    assert cache_dir({ENV: str(tmp_path), "XDG_CACHE_HOME": "/elsewhere"}) == mine
    # one folder per processor kind: another instruction set, another folder
    avx2 = host_kind("flags : fpu sse2 avx2 fma", "x86_64", "jax 1 jaxlib 1")
    assert avx2 == host_kind("flags : fpu sse2 avx2 fma", "x86_64", "jax 1 jaxlib 1")
    assert avx2 != host_kind("flags : fpu sse2 avx2 fma avx512f", "x86_64", "jax 1 jaxlib 1")
    assert avx2 != host_kind("flags : fpu sse2 avx2 fma", "x86_64", "jax 2 jaxlib 2")
    assert avx2.startswith("x86_64-")


def test_a_second_run_loads_its_program_and_writes_the_same_bytes(tmp_path):
    # JAX logs every persistent-cache miss and hit at WARNING under these two settings
    env = _process_env(**{ENV: str(tmp_path / "cache"), "JAX_LOG_COMPILES": "1",
                          "JAX_EXPLAIN_CACHE_MISSES": "1"})
    runs = []
    for name in ("first", "second"):
        proc = _ftsmc([*SIMULATE, "--out", str(tmp_path / name)], env)
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs.append(proc.stderr)
    assert "CACHE MISS for 'jit_run'" in runs[0] and "cache hit for 'jit_run'" not in runs[0]
    assert "cache hit for 'jit_run'" in runs[1] and "CACHE MISS for 'jit_run'" not in runs[1]
    assert re.search(r"compiled programs: 0 loaded .*, [1-9]\d* compiled and kept", runs[0])
    assert re.search(r"compiled programs: [1-9]\d* loaded", runs[1])
    kept = list((tmp_path / "cache" / "xla").glob("*/jit_run-*-cache"))
    assert len(kept) == 1
    first, second = (tmp_path / n for n in ("first", "second"))
    assert (first / "trajectory.npz").read_bytes() == (second / "trajectory.npz").read_bytes()
    a, b = (json.loads((d / "metrics.json").read_text()) for d in (first, second))
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b
    # an entry cut short (a process stopped while writing it) is dropped and written again,
    # not read and warned about on every run
    whole = kept[0].read_bytes()
    kept[0].write_bytes(whole[:1000])
    proc = _ftsmc([*SIMULATE, "--out", str(tmp_path / "third")], env)
    assert proc.returncode == 0 and "Error reading" not in proc.stderr
    assert "CACHE MISS for 'jit_run'" in proc.stderr
    assert len(kept[0].read_bytes()) > 1000      # written again, whole (its size varies)


def test_a_folder_that_cannot_be_made_is_reported_and_the_run_goes_on(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    proc = _ftsmc(["bounds", "--json"], _process_env(**{ENV: str(blocker / "cache")}))
    assert proc.returncode == 0
    note = proc.stderr.strip()
    assert note.count("\n") == 0 and ENV in note and str(blocker) in note
    assert np.all(np.isfinite(json.loads(proc.stdout)["reaching"]["paper"]))
