"""Test configuration: float64 and strict dtype promotion, chosen here (the library never flips
global flags at import), and one persistent compilation cache for the whole session.

JIT compilation dominates the suite on two cores, and many tests (and the subprocesses that
the Monte Carlo and command-line tests start) compile the same programs: the cache lives in a
fresh temporary folder per session (set ``FTSMC_TEST_CACHE`` to keep one), inherited by
subprocesses through the environment. Results do not depend on it: a cached executable is
the same program.
"""
import os
import tempfile

import jax
import pytest

_cache = os.environ.get("FTSMC_TEST_CACHE") or tempfile.mkdtemp(prefix="ftsmc-jit-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

SEED = int(os.environ.get("FTSMC_TEST_SEED", "20260113"))


def pytest_collection_modifyitems(config, items):
    """Tests of one module that share a module-scoped fixture (directly or through another
    one) run on one pytest-xdist worker (``--dist loadgroup`` in the Makefile), so that the
    fixture is computed once per session rather than once per worker: those fixtures are the
    suite's expensive runs (a whole ``ftsmc tune``, ``reproduce`` or Monte Carlo study), and
    under the default scheduling both workers computed several of them."""
    parent = {}

    def find(x):
        while parent.setdefault(x, x) != x:
            x = parent[x]
        return x

    shared = {}
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        module = item.module.__name__
        names = [(module, n) for n in item.fixturenames
                 if (defs := info.name2fixturedefs.get(n)) and defs[-1].scope == "module"]
        if names:
            shared[item] = names[0]
            for n in names[1:]:
                parent[find(n)] = find(names[0])
    for item, key in shared.items():
        module, name = find(key)
        item.add_marker(pytest.mark.xdist_group(f"{module}::{name}"))
