"""``ftsmc bench``: throughput, gradient cost, memory and baselines of the paper's loop.

Every figure is measured after compilation (AOT ``lower().compile()``, timed separately) as
the median of ``--repeats`` runs ended by ``block_until_ready``. Speed is reported as
trajectory-steps per second (batch x integration steps / wall time) and as ratios against
baselines measured in the same run, since the machines are shared and noisy.
"""
from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import time

DEFAULT_BATCHES = (1, 64, 1024, 4096, 16384)
QUICK_BATCHES = (1, 64, 1024)


def _setup(precision, uniform_steps, batch, seed=0):
    import jax.numpy as jnp
    import numpy as np

    from ftsmc_jax import build_setup, resolve_config, stack_scenarios
    from ftsmc_jax.config import build_scenario

    overrides = [f"simulation.precision={precision}"]
    dt = resolve_config()["simulation"]["dt"]
    overrides.append(f"simulation.t_final={uniform_steps * dt!r}")
    overrides.append(f"simulation.save_every={dt!r}")
    cfg = resolve_config(overrides=overrides)
    setup = build_setup(cfg)
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(-0.5, 0.5, (batch, 2))
    dq0 = rng.uniform(-0.5, 0.5, (batch, 2))
    # One resolved config for all: only the initial state and the force index differ.
    dtype = setup.dtype
    scenarios = [build_scenario(cfg, index=i).replace(q0=jnp.asarray(a, dtype),
                                                      dq0=jnp.asarray(b, dtype))
                 for i, (a, b) in enumerate(zip(q0, dq0))]
    return cfg, setup, stack_scenarios(scenarios), q0, dq0


def _timed(fn, args, repeats):
    import jax

    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times), compile_s, out


def forward(precision, batch, steps, repeats):
    import jax

    from ftsmc_jax import make_simulator

    _, setup, scenarios, _, _ = _setup(precision, steps, batch)
    run = jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0))
    wall, compile_s, _ = _timed(run, (setup.system, scenarios), repeats)
    n = setup.grid.n_steps
    return dict(name="forward", batch=batch, steps=n, precision=precision,
                traj_steps_per_s=batch * n / wall, compile_s=compile_s, wall_s=wall)


def value_and_grad(precision, batch, steps, repeats, strategy):
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    from ftsmc_jax import make_simulator, tracking_cost

    _, setup, scenarios, _, _ = _setup(precision, steps, batch)
    run = make_simulator(setup.grid, setup.metric_config, checkpoint=(strategy == "reverse"))
    theta0, unravel = ravel_pytree(setup.system.gains)

    def cost(theta):
        system = setup.system.replace(gains=unravel(theta))
        return jnp.mean(jax.vmap(lambda s: tracking_cost(run, system, s))(scenarios))

    if strategy == "reverse":
        fn = jax.value_and_grad(cost)
    else:   # forward mode: one JVP per parameter, batched
        def fn(theta):
            basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
            values, tangents = jax.vmap(lambda v: jax.jvp(cost, (theta,), (v,)))(basis)
            return values[0], tangents
    wall, compile_s, _ = _timed(fn, (theta0,), repeats)
    n = setup.grid.n_steps
    return dict(name="value_and_grad", strategy=strategy, batch=batch, steps=n,
                precision=precision, traj_steps_per_s=batch * n / wall, compile_s=compile_s,
                wall_s=wall)


def baselines(batch, steps, repeats, one_at_a_time=4):
    """The NumPy loop, vectorised and one at a time, checked against ours (float64)."""
    import jax
    import numpy as np

    from experiments.numpy_loop import NumpyLoop
    from ftsmc_jax import make_simulator

    cfg, setup, scenarios, q0, dq0 = _setup("float64", steps, batch)
    ours = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0)))
    q_ours = np.asarray(ours(setup.system, scenarios).final_state.q)
    loop = NumpyLoop(cfg)
    one_at_a_time = min(one_at_a_time, batch)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        q_np, _ = loop.run(setup.grid, q0, dq0)
        times.append(time.perf_counter() - start)
    n = setup.grid.n_steps
    diff = float(np.abs(q_np - q_ours).max())
    start = time.perf_counter()
    singles = [loop.run(setup.grid, q0[i:i + 1], dq0[i:i + 1])[0] for i in range(one_at_a_time)]
    single_wall = time.perf_counter() - start
    diff_single = float(max(np.abs(s[0] - q_ours[i]).max() for i, s in enumerate(singles)))
    return [dict(name="numpy_vectorised", batch=batch, steps=n, precision="float64",
                 traj_steps_per_s=batch * n / statistics.median(times), compile_s=0.0,
                 max_abs_diff_rad=diff),
            dict(name="python_one_at_a_time", batch=one_at_a_time, steps=n,
                 precision="float64", traj_steps_per_s=one_at_a_time * n / single_wall,
                 compile_s=0.0, max_abs_diff_rad=diff_single)]


def memory_probe(steps, batch):
    """Peak RSS (MiB) of a metrics-only run, in this (fresh) process."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from ftsmc_jax import make_simulator

    _, setup, scenarios, _, _ = _setup("float64", steps, batch)
    run = jax.jit(jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0)))
    jax.block_until_ready(run(setup.system, scenarios))
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory(steps, batch):
    out = {}
    for factor in (1, 4):
        proc = subprocess.run([sys.executable, "-m", "experiments.bench", "--memory-probe",
                               str(steps * factor), "--batch", str(batch)],
                              capture_output=True, text=True, check=True)
        out[f"rss_mib_{factor}x"] = float(proc.stdout.strip().splitlines()[-1])
    out["ratio_4x_to_1x"] = out["rss_mib_4x"] / out["rss_mib_1x"]
    out.update(batch=batch, steps_1x=steps)
    return out


def run_bench(batches, steps, precisions, repeats, grad_batch, log):
    import jax

    results = []
    for precision in precisions:
        for b in batches:
            r = forward(precision, b, steps, repeats)
            log(f"forward {precision:7s} batch {b:6d}: {r['traj_steps_per_s']:.3g} traj-steps/s "
                f"(compile {r['compile_s']:.1f} s)")
            results.append(r)
    grads = []
    for strategy in ("reverse", "forward"):
        r = value_and_grad("float64", grad_batch, steps, repeats, strategy)
        log(f"value_and_grad {strategy:7s} batch {grad_batch}: {r['traj_steps_per_s']:.3g} "
            f"traj-steps/s")
        grads.append(r)
    results += grads
    base_batch = min(1024, max(batches))
    base = baselines(base_batch, min(steps, 100), repeats)
    for r in base:
        log(f"{r['name']} batch {r['batch']}: {r['traj_steps_per_s']:.3g} traj-steps/s "
            f"(max diff vs ours {r['max_abs_diff_rad']:.1e} rad)")
    results += base
    from .ceiling import transcendental_ceiling

    ceiling_batch = 4096 if 4096 in batches else max(batches)
    ceiling = transcendental_ceiling("float64", ceiling_batch, steps, repeats)
    log(f"transcendental ceiling float64 batch {ceiling_batch}: "
        f"{ceiling['traj_steps_per_s']:.3g} traj-steps/s (the loop's unavoidable exp/log/trig "
        "alone, one fused pass)")
    results.append(ceiling)
    mem = memory(steps, min(1024, max(batches)))
    log(f"memory: {mem['rss_mib_1x']:.0f} MiB at 1x, {mem['rss_mib_4x']:.0f} MiB at 4x")

    def rate(name, batch=None, precision="float64", strategy=None):
        for r in results:
            if (r["name"] == name and r["precision"] == precision
                    and (batch is None or r["batch"] == batch)
                    and (strategy is None or r.get("strategy") == strategy)):
                return r["traj_steps_per_s"]
        return None

    ref_batch = 4096 if 4096 in batches else max(batches)
    fwd = rate("forward", ref_batch)
    best = max(grads, key=lambda r: r["traj_steps_per_s"])
    fwd_grad_batch = rate("forward", grad_batch) or fwd
    ratios = {
        "reference_batch": ref_batch,
        "forward_vs_numpy_vectorised": fwd / rate("numpy_vectorised"),
        "forward_vs_python_one_at_a_time": fwd / rate("python_one_at_a_time"),
        "value_and_grad_time_per_step_vs_forward": fwd_grad_batch / best["traj_steps_per_s"],
        "default_gradient": best["strategy"],
        "memory_4x_vs_1x": mem["ratio_4x_to_1x"],
        # how close the loop runs to the fastest possible program (1.0 = at the ceiling)
        "forward_vs_transcendental_ceiling": (
            (rate("forward", ceiling_batch) or fwd) / ceiling["traj_steps_per_s"]),
    }
    return {"device": jax.devices()[0].device_kind, "jax_version": jax.__version__,
            "results": results, "ratios": ratios, "memory": mem}


def main(argv=None) -> int:
    from ftsmc_jax.cli import UsageError, _Parser

    parser = _Parser(prog="ftsmc bench", description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, action="append", help="batch size (repeatable)")
    parser.add_argument("--steps", type=int, default=400,
                        help="uniform steps after the graded start (default 400)")
    parser.add_argument("--precision", choices=("float64", "float32"), action="append")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="batches 1, 64, 1024; 100 steps")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--memory-probe", type=int, help="==SUPPRESS==")
    try:
        args = parser.parse_args(argv)
    except UsageError as exc:
        print(f"ftsmc: error: {exc}", file=sys.stderr)
        return 2
    import jax

    jax.config.update("jax_enable_x64", True)
    if args.memory_probe:
        print(memory_probe(args.memory_probe, (args.batch or [1024])[0]))
        return 0
    for name, value in (("--steps", args.steps), ("--repeats", args.repeats)):
        if value < 1:
            print(f"ftsmc bench: error: {name} must be >= 1 (got {value})", file=sys.stderr)
            return 2
    if args.batch and min(args.batch) < 1:
        print(f"ftsmc bench: error: --batch must be >= 1 (got {min(args.batch)})",
              file=sys.stderr)
        return 2
    batches = tuple(args.batch) if args.batch else (QUICK_BATCHES if args.quick
                                                    else DEFAULT_BATCHES)
    steps = min(args.steps, 100) if args.quick else args.steps
    precisions = tuple(args.precision) if args.precision else ("float64", "float32")
    log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    report = run_bench(batches, steps, precisions, args.repeats,
                       grad_batch=min(64, max(batches)), log=log)
    if args.json:
        print(json.dumps(report))
    else:
        for k, v in report["ratios"].items():
            print(f"{k}: {v if isinstance(v, str) else f'{v:.3g}'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
