"""The benchmark: throughput, gradient cost, memory and baselines of the paper's loop
(``run_bench(BenchSpec())``, what ``ftsmc bench`` runs).

Every figure is measured after compilation (AOT ``lower().compile()``, timed separately) as
the median of ``--repeats`` runs ended by ``block_until_ready``. Speed is reported as
trajectory-steps per second (batch x integration steps / wall time) and as ratios against
baselines measured in the same run, since the machines are shared and noisy.
"""
from __future__ import annotations

import dataclasses
import functools
import resource
import statistics
import subprocess
import sys
import time

from ftsmc_jax import study
from ftsmc_jax.xla_options import compiler_options, jit

from .loop_hlo import loops, step_counts

DEFAULT_BATCHES = (1, 64, 1024, 4096, 16384)
QUICK_BATCHES = (1, 64, 1024)
DEFAULT_STEPS, QUICK_STEPS = 400, 100
PRECISIONS = ("float64", "float32")


@dataclasses.dataclass(frozen=True, kw_only=True)
class BenchSpec(study.Spec):
    """What ``ftsmc bench`` measures (field names = its options): ``batch`` sizes (None:
    ``DEFAULT_BATCHES``, or ``QUICK_BATCHES`` with ``quick``), uniform ``steps`` after the
    graded start (None: ``DEFAULT_STEPS``, or ``QUICK_STEPS`` with ``quick``; given, they
    are run with ``quick`` too), ``precision``s (None: both), ``repeats``."""

    batch: tuple[int, ...] | None = None
    steps: int | None = None
    precision: tuple[str, ...] | None = None
    repeats: int = 3
    quick: bool = False

    def check(self) -> None:
        if self.steps is not None:
            study.check_int(self.steps, "steps", minimum=1)
        study.check_int(self.repeats, "repeats", minimum=1)
        for b in self.batch or ():
            study.check_int(b, "batch", minimum=1)
        for p in self.precision or ():
            study.check_choice(p, "precision", PRECISIONS, "precision")

    @property
    def batches(self) -> tuple[int, ...]:
        return self.batch or (QUICK_BATCHES if self.quick else DEFAULT_BATCHES)

    @property
    def uniform_steps(self) -> int:
        if self.steps is not None:     # asked for: never cut to the quick run's silently
            return self.steps
        return QUICK_STEPS if self.quick else DEFAULT_STEPS

    @property
    def precisions(self) -> tuple[str, ...]:
        return self.precision or PRECISIONS


def _setup_config(precision, uniform_steps):
    """The bench's configuration: the default loop over ``uniform_steps`` steps of dt."""
    from ftsmc_jax import resolve_config

    dt = resolve_config()["simulation"]["dt"]
    return resolve_config(values={"simulation.precision": precision,
                                  "simulation.t_final": uniform_steps * dt,
                                  "simulation.save_every": dt})


def _setup(precision, uniform_steps, batch, seed=0):
    import numpy as np

    from ftsmc_jax import build_setup
    from ftsmc_jax.builders import build_scenarios

    cfg = _setup_config(precision, uniform_steps)
    setup = build_setup(cfg)
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(-0.5, 0.5, (batch, 2))
    dq0 = rng.uniform(-0.5, 0.5, (batch, 2))
    # One resolved config for all: only the initial state and the force index differ.
    return cfg, setup, build_scenarios(cfg, batch, q0=q0, dq0=dq0), q0, dq0


def _timed(fn, args, repeats):
    start = time.perf_counter()
    compiled = jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    wall, out = _median_time(compiled, args, repeats)
    return wall, compile_s, (out, compiled)


def _median_time(compiled, args, repeats):
    """The median wall time of ``repeats`` calls of a compiled program, and its output."""
    import jax

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def _forward_run(setup):
    import jax

    from ftsmc_jax import make_simulator

    return jax.vmap(make_simulator(setup.grid, setup.metric_config), in_axes=(None, 0))


@functools.lru_cache(maxsize=None)
def forward_program(precision, batch, steps):
    """The forward pass's compiled program, its arguments, its step count and its compile
    time, ``(program, args, n_steps, compile_s)``, compiled once per bench (``forward``
    times it; ``interleaved_ratios`` times it in turn with another program)."""
    _, setup, scenarios, _, _ = _setup(precision, steps, batch)
    args = (setup.system, scenarios)
    start = time.perf_counter()
    program = jit(_forward_run(setup)).lower(*args).compile()
    return program, args, setup.grid.n_steps, time.perf_counter() - start


def forward(precision, batch, steps, repeats):
    compiled, args, n, compile_s = forward_program(precision, batch, steps)
    wall, _ = _median_time(compiled, args, repeats)
    hlo = compiled.as_text()
    return dict(name="forward", batch=batch, steps=n, precision=precision,
                traj_steps_per_s=batch * n / wall, compile_s=compile_s, wall_s=wall,
                per_step=step_counts(hlo, batch),
                loop_iterations=[trips for _, trips in loops(hlo)])


def forward_on_cores(precision, batch, steps, repeats, workers):
    """The forward figure with the batch split into ``workers`` shares, each run on its own
    thread (XLA releases the GIL, so each share gets a core): what a Monte Carlo study does
    with its chunks (``ftsmc_jax.montecarlo``, ``workers``). XLA spreads one batch's loop
    over the cores for only part of each step, so this is the machine's rate, where
    ``forward`` is one program's. Each share runs its own size's program, whose results may
    differ from one batch's in the last bits (XLA compiles each batch size differently)."""
    import concurrent.futures

    import jax
    import numpy as np

    _, setup, scenarios, _, _ = _setup(precision, steps, batch)
    run = jit(_forward_run(setup))
    edges = np.linspace(0, batch, min(workers, batch) + 1).astype(int)
    shares = [jax.tree_util.tree_map(lambda a, lo=lo, hi=hi: a[lo:hi], scenarios)
              for lo, hi in zip(edges[:-1], edges[1:])]
    start = time.perf_counter()
    programs = {}   # one per share size (the shares differ by one where batch is uneven)
    for share, size in zip(shares, np.diff(edges)):
        if size not in programs:
            programs[size] = run.lower(setup.system, share).compile()
    compile_s = time.perf_counter() - start
    calls = [(programs[size], share) for share, size in zip(shares, np.diff(edges))]

    times = []
    with concurrent.futures.ThreadPoolExecutor(len(calls)) as pool:
        for _ in range(repeats):
            start = time.perf_counter()
            list(pool.map(lambda c: jax.block_until_ready(c[0](setup.system, c[1])), calls))
            times.append(time.perf_counter() - start)
    wall = statistics.median(times)
    n = setup.grid.n_steps
    return dict(name="forward_on_cores", batch=batch, steps=n, precision=precision,
                workers=len(calls), traj_steps_per_s=batch * n / wall, compile_s=compile_s,
                wall_s=wall)


def value_and_grad(precision, batch, steps, repeats, strategy):
    import jax
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    from ftsmc_jax import make_simulator, tracking_cost

    _, setup, scenarios, _, _ = _setup(precision, steps, batch)
    run = make_simulator(setup.grid, setup.metric_config, checkpoint=(strategy == "reverse"))
    theta0, unravel = ravel_pytree(setup.system.gains)

    def cost(theta):
        system = setup.system.with_gains(unravel(theta))
        return jnp.mean(jax.vmap(lambda s: tracking_cost(run, system, s))(scenarios))

    if strategy == "reverse":
        fn = jax.value_and_grad(cost)
    else:   # forward mode: one JVP per parameter, batched
        def fn(theta):
            basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
            values, tangents = jax.vmap(lambda v: jax.jvp(cost, (theta,), (v,)))(basis)
            return values[0], tangents
    wall, compile_s, (_, compiled) = _timed(fn, (theta0,), repeats)
    n = setup.grid.n_steps
    hlo = compiled.as_text()
    # per step of each loop of the program (reverse mode: the forward one, then the backward)
    per_step = [dict(step_counts(hlo, batch, body), iterations=trips)
                for body, trips in loops(hlo)]
    # the ratio to the forward pass on the same scenarios, the two programs run in turn
    ratios = interleaved_ratios([(compiled, (theta0,)),
                                 forward_program(precision, batch, steps)[:2]], repeats)
    return dict(name="value_and_grad", strategy=strategy, batch=batch, steps=n,
                precision=precision, traj_steps_per_s=batch * n / wall, compile_s=compile_s,
                wall_s=wall, per_step_of_loops=per_step, time_vs_forward=ratios)


def interleaved_ratios(calls, repeats) -> dict:
    """The time of ``calls[0]`` against ``calls[1]`` (compiled programs and their arguments),
    timed in turn: in each of ``max(3, 2 repeats)`` rounds each runs once,
    the order alternating; the ratio of each round, then the median and the range. Why: on
    this machine the same program's time moves by up to 2x between minutes (measured: the
    forward pass 1.03e6 then 4.5e5 traj-steps/s in one process, BENCHMARKS.md, optimisation
    log 31), so two figures timed minutes apart give a ratio that is mostly the machine's; a
    slow spell moves both calls of a round alike."""
    import jax

    rounds = max(3, 2 * repeats)
    values = []
    for r in range(rounds):
        times = [0.0, 0.0]
        for i in ((0, 1) if r % 2 == 0 else (1, 0)):
            fn, args = calls[i]
            start = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[i] = time.perf_counter() - start
        values.append(times[0] / times[1])
    return dict(median=statistics.median(values), low=min(values), high=max(values),
                rounds=rounds)


def baselines(batch, steps, repeats, one_at_a_time=4):
    """The NumPy loop, vectorised and one at a time, checked against ours (float64)."""
    import numpy as np

    from .numpy_loop import NumpyLoop

    cfg, setup, scenarios, q0, dq0 = _setup("float64", steps, batch)
    ours = jit(_forward_run(setup))
    q_ours = np.asarray(ours(setup.system, scenarios).final_state.q)
    loop = NumpyLoop(cfg)
    one_at_a_time = min(one_at_a_time, batch)
    def timed_run(numpy_loop):
        # median wall time of `repeats` runs, and the last run's final q
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            q_final, _ = numpy_loop.run(setup.grid, q0, dq0)
            times.append(time.perf_counter() - start)
        return statistics.median(times), q_final

    wall_np, q_np = timed_run(loop)
    n = setup.grid.n_steps
    diff = float(np.abs(q_np - q_ours).max())
    start = time.perf_counter()
    singles = [loop.run(setup.grid, q0[i:i + 1], dq0[i:i + 1])[0] for i in range(one_at_a_time)]
    single_wall = time.perf_counter() - start
    diff_single = float(max(np.abs(s[0] - q_ours[i]).max() for i, s in enumerate(singles)))
    wall_plain, q_plain = timed_run(NumpyLoop(cfg, chart=False))
    return [dict(name="numpy_vectorised", batch=batch, steps=n, precision="float64",
                 traj_steps_per_s=batch * n / wall_np, compile_s=0.0,
                 max_abs_diff_rad=diff),
            dict(name="python_one_at_a_time", batch=one_at_a_time, steps=n,
                 precision="float64", traj_steps_per_s=one_at_a_time * n / single_wall,
                 compile_s=0.0, max_abs_diff_rad=diff_single),
            # another integration (no chart): its difference is a figure, not a check
            dict(name="numpy_vectorised_no_chart", batch=batch, steps=n, precision="float64",
                 traj_steps_per_s=batch * n / wall_plain, compile_s=0.0,
                 diff_from_ours_rad=float(np.abs(q_plain - q_ours).max()))]


def memory_probe(steps, batch):
    """Peak RSS (MiB) of a metrics-only run, in this (fresh) process."""
    import jax

    study.enable_precision()
    _, setup, scenarios, _, _ = _setup("float64", steps, batch)
    run = jit(_forward_run(setup))
    jax.block_until_ready(run(setup.system, scenarios))
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory(steps, batch):
    out = {}
    for factor in (1, 4):
        probe = (f"from {__name__} import memory_probe; "
                 f"print(memory_probe({steps * factor}, {batch}))")
        proc = subprocess.run([sys.executable, "-c", probe],
                              capture_output=True, text=True, check=True)
        out[f"rss_mib_{factor}x"] = float(proc.stdout.strip().splitlines()[-1])
    out["ratio_4x_to_1x"] = out["rss_mib_4x"] / out["rss_mib_1x"]
    out.update(batch=batch, steps_1x=steps)
    return out


def check_fits(spec: BenchSpec) -> None:
    """Refuse (one-line ConfigError naming ``--batch``) a batch whose loop states cannot fit
    in memory at once: forward on the fixed grid, and the gradient's (one state per step) at
    the gradient's batch (naming ``--steps``, which its stored states grow with); and a
    horizon the configuration refuses."""
    from ftsmc_jax.builders import check_batch_fits
    from ftsmc_jax.config import ConfigError

    for precision in spec.precisions:
        try:
            cfg = _setup_config(precision, spec.uniform_steps)
        except ConfigError as exc:      # the horizon it makes, named by the bench's option
            size = str(exc).split(": ", 1)[-1].split(";")[0]    # without the key's advice
            raise ConfigError(f"--steps: {spec.uniform_steps} steps of the default dt cannot "
                              f"be held ({size})") from None
        check_batch_fits(cfg, max(spec.batches), "--batch", method="rk4")
        # the gradient's batch is at most 64: its stored states grow with the steps
        check_batch_fits(cfg, min(64, max(spec.batches)), "--steps", method="rk4",
                         gradient=True)


def run_bench(spec: BenchSpec, log=print) -> dict:
    """Every measurement of ``spec``; returns the report (what ``ftsmc bench --json``
    prints). Bad options raise a one-line :class:`ConfigError` before any work."""
    spec.check()
    study.enable_precision()
    import jax

    batches, steps, repeats = spec.batches, spec.uniform_steps, spec.repeats
    precisions, grad_batch = spec.precisions, min(64, max(spec.batches))
    check_fits(spec)
    results = []
    for precision in precisions:
        for b in batches:
            r = forward(precision, b, steps, repeats)
            c = r["per_step"]
            log(f"forward {precision:7s} batch {b:6d}: {r['traj_steps_per_s']:.3g} traj-steps/s "
                f"(compile {r['compile_s']:.1f} s; per step {c['fusions']} fusions, "
                f"{c['dots']} dots, {c['lane_trig']} per-lane libm sin/cos)")
            results.append(r)
    from ftsmc_jax._machine import host_cores

    ref_batch = 4096 if 4096 in batches else max(batches)
    precision_ratio = None
    if len(precisions) == 2:
        # float32 against float64, the two programs timed in turn (``interleaved_ratios``)
        precision_ratio = interleaved_ratios(
            [forward_program("float64", ref_batch, steps)[:2],
             forward_program("float32", ref_batch, steps)[:2]], repeats)
        log(f"forward batch {ref_batch}: float32 {precision_ratio['median']:.2f}x as fast "
            f"as float64 (timed in turn, {precision_ratio['rounds']} rounds: "
            f"{precision_ratio['low']:.2f}-{precision_ratio['high']:.2f})")
    if "float64" in precisions:
        r = forward_on_cores("float64", ref_batch, steps, repeats, host_cores())
        log(f"forward float64 batch {ref_batch} on {r['workers']} cores (a share per core): "
            f"{r['traj_steps_per_s']:.3g} traj-steps/s")
        results.append(r)
    grads = []
    for strategy in ("reverse", "forward"):
        r = value_and_grad("float64", grad_batch, steps, repeats, strategy)
        v = r["time_vs_forward"]
        log(f"value_and_grad {strategy:7s} batch {grad_batch}: {r['traj_steps_per_s']:.3g} "
            f"traj-steps/s; time per step {v['median']:.2f}x the forward pass's "
            f"(timed in turn, {v['rounds']} rounds: {v['low']:.2f}-{v['high']:.2f})")
        grads.append(r)
    results += grads
    base_batch = min(1024, max(batches))
    base = baselines(base_batch, min(steps, 100), repeats)
    for r in base:
        diff = r.get("max_abs_diff_rad", r.get("diff_from_ours_rad"))
        log(f"{r['name']} batch {r['batch']}: {r['traj_steps_per_s']:.3g} traj-steps/s "
            f"(max diff vs ours {diff:.1e} rad)")
    results += base
    from .ceiling import transcendental_ceiling

    ceiling_batch = 4096 if 4096 in batches else max(batches)
    ceilings = {}
    for functions in ("xla", "vectorised"):
        ceiling = transcendental_ceiling("float64", ceiling_batch, steps, repeats, functions)
        log(f"transcendental ceiling ({functions} functions) float64 batch {ceiling_batch}: "
            f"{ceiling['traj_steps_per_s']:.3g} traj-steps/s (the loop's unavoidable "
            "exp/log/trig alone, one fused pass)")
        results.append(ceiling)
        ceilings[functions] = ceiling
    ceiling = ceilings["xla"]
    mem = memory(steps, min(1024, max(batches)))
    log(f"memory: {mem['rss_mib_1x']:.0f} MiB at 1x, {mem['rss_mib_4x']:.0f} MiB at 4x")

    def rate(name, batch=None, precision="float64", strategy=None):
        for r in results:
            if (r["name"] == name and r["precision"] == precision
                    and (batch is None or r["batch"] == batch)
                    and (strategy is None or r.get("strategy") == strategy)):
                return r["traj_steps_per_s"]
        return None

    fwd = rate("forward", ref_batch)
    on_cores = rate("forward_on_cores", ref_batch)
    best = max(grads, key=lambda r: r["traj_steps_per_s"])
    fwd_grad_batch = rate("forward", grad_batch) or fwd
    ratios = {
        "reference_batch": ref_batch,
        "forward_vs_numpy_vectorised": fwd / rate("numpy_vectorised"),
        "forward_vs_numpy_no_chart": fwd / rate("numpy_vectorised_no_chart"),
        "forward_vs_python_one_at_a_time": fwd / rate("python_one_at_a_time"),
        # timed in turn with the forward pass (``interleaved_ratios``); the separate
        # figures' ratio is kept beside it
        "value_and_grad_time_per_step_vs_forward": best["time_vs_forward"]["median"],
        "value_and_grad_time_per_step_vs_forward_range": [best["time_vs_forward"]["low"],
                                                          best["time_vs_forward"]["high"]],
        "value_and_grad_vs_forward_separate_runs": fwd_grad_batch / best["traj_steps_per_s"],
        "default_gradient": best["strategy"],
        "memory_4x_vs_1x": mem["ratio_4x_to_1x"],
        # how close the loop runs to the fastest possible program (1.0 = at the ceiling)
        "forward_vs_transcendental_ceiling": (
            (rate("forward", ceiling_batch) or fwd) / ceiling["traj_steps_per_s"]),
        # ... and of a program with the vectorised functions the loop itself uses
        "forward_vs_vectorised_ceiling": (
            (rate("forward", ceiling_batch) or fwd)
            / ceilings["vectorised"]["traj_steps_per_s"]),
    }
    if precision_ratio is not None:
        ratios["float32_vs_float64"] = precision_ratio["median"]
        ratios["float32_vs_float64_range"] = [precision_ratio["low"], precision_ratio["high"]]
    if on_cores is not None:
        # the batch split over the cores (one share per core), against the same baselines
        ratios["forward_on_cores_vs_forward"] = on_cores / fwd
        ratios["forward_on_cores_vs_numpy_no_chart"] = (
            on_cores / rate("numpy_vectorised_no_chart"))
        ratios["forward_on_cores_vs_vectorised_ceiling"] = (
            on_cores / ceilings["vectorised"]["traj_steps_per_s"])
    return {"device": jax.devices()[0].device_kind, "jax_version": jax.__version__,
            "compiler_options": compiler_options(), "results": results, "ratios": ratios,
            "memory": mem}
