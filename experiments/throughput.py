"""Forward throughput of the default loop (trajectory-steps per second), metrics-only output:
``measure_throughput(ThroughputSpec())``, what ``ftsmc throughput`` prints.

Compilation is excluded (AOT ``lower().compile()``); the figure is the median of the timed
runs, each ended by ``block_until_ready``. The full benchmark harness is ``ftsmc bench``.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

from ftsmc_jax import study

PRECISIONS = ("float64", "float32")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ThroughputSpec:
    """Field names = the ``ftsmc throughput`` options."""

    batch: int = 1024
    t_final: float = 0.1        # s, the paper's graded start included
    repeats: int = 3
    precision: str = "float64"

    def check(self) -> None:
        study.check_int(self.batch, "batch", minimum=1)
        study.check_number(self.t_final, "t_final", above=0)
        study.check_int(self.repeats, "repeats", minimum=1)
        study.check_choice(self.precision, "precision", PRECISIONS, "precision")


def measure_throughput(spec: ThroughputSpec) -> dict:
    """Compile and time the batched loop; returns the device, the step count, the compile
    time, the median wall time and the trajectory-steps per second."""
    spec.check()
    study.enable_precision()
    import jax
    import numpy as np

    from ftsmc_jax import batch_simulator, build_setup, resolve_config
    from ftsmc_jax.builders import build_scenarios, check_batch_fits

    cfg = resolve_config(values={"simulation.t_final": spec.t_final,
                                 "simulation.precision": spec.precision})
    check_batch_fits(cfg, spec.batch, "--batch", method="rk4")     # the fixed grid's loop
    setup = build_setup(cfg)
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-0.5, 0.5, (spec.batch, 2))
    batch = build_scenarios(cfg, spec.batch, q0=q0)
    run = batch_simulator(setup.grid, setup.metric_config)
    start = time.perf_counter()
    compiled = run.lower(setup.system, batch).compile()
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(spec.repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(setup.system, batch))
        times.append(time.perf_counter() - start)
    wall = statistics.median(times)
    return {"device": jax.devices()[0].device_kind, "jax_version": jax.__version__,
            "precision": spec.precision, "batch": spec.batch, "steps": setup.grid.n_steps,
            "compile_s": compile_s, "wall_s": wall,
            "traj_steps_per_s": spec.batch * setup.grid.n_steps / wall}
