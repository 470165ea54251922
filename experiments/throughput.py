"""Forward throughput of the default loop (trajectory-steps per second), metrics-only output.

    python -m experiments.throughput [--batch 1024] [--t-final 0.1] [--repeats 3]

Compilation is excluded (AOT ``lower().compile()``); the figure is the median of the timed
runs, each ended by ``block_until_ready``. The full benchmark harness comes with ``ftsmc bench``.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--t-final", type=float, default=0.1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--precision", choices=("float64", "float32"), default="float64")
    args = parser.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from ftsmc_jax import batch_simulator, build_setup, resolve_config, stack_scenarios
    from ftsmc_jax.config import build_scenario

    cfg = resolve_config(overrides=[f"simulation.t_final={args.t_final}",
                                    f"simulation.precision={args.precision}",
                                    ])
    setup = build_setup(cfg)
    rng = np.random.default_rng(0)
    scenarios = []
    for i in range(args.batch):
        q0 = jnp.asarray(rng.uniform(-0.5, 0.5, 2), setup.dtype)
        scenarios.append(build_scenario(cfg, index=i).replace(q0=q0))
    batch = stack_scenarios(scenarios)
    run = batch_simulator(setup.grid, setup.metric_config)
    start = time.perf_counter()
    compiled = run.lower(setup.system, batch).compile()
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(setup.system, batch))
        times.append(time.perf_counter() - start)
    wall = statistics.median(times)
    rate = args.batch * setup.grid.n_steps / wall
    print(f"device {jax.devices()[0].device_kind}, jax {jax.__version__}, {args.precision}, "
          f"batch {args.batch}, {setup.grid.n_steps} steps: compile {compile_s:.1f} s, "
          f"median run {wall:.2f} s, {rate:.3g} trajectory-steps/s")


if __name__ == "__main__":
    main()
