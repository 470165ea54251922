"""Test configuration: float64 and strict dtype promotion, chosen here (the library never flips
global flags at import)."""
import os

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

SEED = int(os.environ.get("FTSMC_TEST_SEED", "20260113"))
