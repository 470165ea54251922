"""``ftsmc fixed-time``: does the settling time have a bound independent of the initial state?

Initial errors of log-spaced magnitudes |e0| (random directions in the joint-error and
error-rate space: ``(e(0), e'(0)) = |e0| u``, ``u`` a random unit vector of R^2n) are run for
each controller on the paper's uncertain plant and on the ideal plant (no model error, no
external force). Per run it measures the reaching time (first |S_i| <= the reaching band) and
the settling time (last exit of |e_i| from ``--band`` rad), and compares their suprema with
the exact bounds T1*, T1* + T2* and the paper's T0 and T3. For ``ntsmc`` (not fixed-time) it
fits the log-log slope of settling time against |e0|.

On the ideal plant the ``ftsmc`` surface obeys the reaching law (9) exactly, so each run's
reaching time must equal the exact integral from its own |S_i(0)| (reported as
``exact_prediction_error``): a check of the simulator as much as of the paper.
"""
from __future__ import annotations

import math
import sys
import time

from ftsmc_jax.config import ConfigError

CONTROLLERS = ("ftsmc-rbf", "ftsmc", "ntsmc")
PLANTS = ("uncertain", "ideal")


def add_arguments(p):
    p.add_argument("--config", metavar="FILE", help="TOML base configuration (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key (repeatable)")
    p.add_argument("--n", type=int, default=24, help="initial errors per controller and plant")
    p.add_argument("--e0-min", type=float, default=1e-3, help="smallest |e0| (rad, 1e-3)")
    p.add_argument("--e0-max", type=float, default=3.0, help="largest |e0| (rad, 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the directions (0)")
    p.add_argument("--t-final", type=float, default=5.0, help="horizon, s (5)")
    p.add_argument("--band", type=float, default=5e-3,
                   help="settling band: |e_i| below it for good, rad (5e-3: above the "
                        "1.6e-3 rad steady-state error of ftsmc on the uncertain plant)")
    p.add_argument("--reach-band", type=float, default=1e-4,
                   help="the surface counts as reached when |S_i| <= this (1e-4)")
    p.add_argument("--controllers", nargs="+", default=list(CONTROLLERS),
                   help=f"which of {', '.join(CONTROLLERS)} (all)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")


def _check(args):
    def bad(option, rule):
        raise ConfigError(f"--{option}: {rule}")

    if args.n < 2:
        bad("n", f"must be >= 2, got {args.n}")
    if not (0 < args.e0_min < float("inf")):
        bad("e0-min", f"must be a finite number > 0, got {args.e0_min}")
    if not (args.e0_min < args.e0_max < float("inf")):
        bad("e0-max", f"must be finite and > --e0-min ({args.e0_min}), got {args.e0_max}")
    if not (0 < args.t_final < float("inf")):
        bad("t-final", f"must be > 0, got {args.t_final}")
    if not (0 < args.band < float("inf")):
        bad("band", f"must be > 0, got {args.band}")
    if not (0 < args.reach_band < float("inf")):
        bad("reach-band", f"must be > 0, got {args.reach_band}")
    if args.seed < 0:
        bad("seed", f"must be >= 0, got {args.seed}")
    for c in args.controllers:
        if c not in CONTROLLERS:
            bad("controllers", f"unknown controller {c!r} (known: {', '.join(CONTROLLERS)})")


def _nanmax(x, axis):
    """max ignoring NaN (never reached); NaN where all are, without numpy's warning."""
    import numpy as np

    x = np.asarray(x, float)
    filled = np.where(np.isnan(x), -np.inf, x).max(axis=axis)
    return np.where(np.isneginf(filled), np.nan, filled)


def log_log_slope(x, y):
    """Least-squares slope of log y on log x, its standard error and a 95 % interval
    (normal approximation of the t quantile: the studies use n >= 10)."""
    import numpy as np

    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    n = lx.size
    xm = lx - lx.mean()
    slope = float(np.sum(xm * (ly - ly.mean())) / np.sum(xm**2))
    resid = ly - ly.mean() - slope * xm
    se = float(math.sqrt(np.sum(resid**2) / max(1, n - 2) / np.sum(xm**2)))
    return {"slope": slope, "stderr": se, "ci95": [slope - 1.96 * se, slope + 1.96 * se],
            "n": int(n)}


def _directions(seed, n, dim):
    import jax
    import jax.numpy as jnp

    from ftsmc_jax.forces import trajectory_key

    u = jnp.stack([jax.random.normal(trajectory_key(seed, i), (dim,), jnp.float64)
                   for i in range(n)])
    return u / jnp.linalg.norm(u, axis=1, keepdims=True)


def study(args, log=print) -> dict:
    """Run the study; returns the ``fixed_time.json`` object (numbers as plain floats)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ftsmc_jax.bounds import bounds_report, exact_reaching_time
    from ftsmc_jax.config import build_gains, build_scenario, build_setup, resolve_config
    from ftsmc_jax.reference import reference
    from ftsmc_jax.rollout import batch_simulator, stack_scenarios
    from ftsmc_jax.surface import sliding_surface

    base = list(args.overrides) + [f"simulation.t_final={args.t_final!r}",
                                   f"metrics.convergence_band={args.band!r}",
                                   f"metrics.reaching_band={args.reach_band!r}"]
    cfg0 = resolve_config(args.config, base)
    gains = build_gains(cfg0, jnp.float64)
    bounds = bounds_report(gains, cfg0["bounds"]["theta"])
    t1, t2 = np.array(bounds["reaching"]["exact"]), np.array(bounds["sliding"]["exact"])
    magnitudes = np.geomspace(args.e0_min, args.e0_max, args.n)
    n_j = len(cfg0["arm"]["masses"])
    u = np.asarray(_directions(args.seed, args.n, 2 * n_j))
    e0, de0 = magnitudes[:, None] * u[:, :n_j], magnitudes[:, None] * u[:, n_j:]

    result = {"magnitudes": magnitudes.tolist(), "e0": e0.tolist(), "de0": de0.tolist(),
              "band": args.band, "reach_band": args.reach_band, "t_final": args.t_final,
              "bounds": {"exact_T1": t1.tolist(), "exact_T2": t2.tolist(),
                         "exact_T1_plus_T2": (t1 + t2).tolist(),
                         "paper_T0": bounds["total"]["paper"],
                         "paper_T3": bounds["network"]["T3"]},
              "runs": {}}
    for kind in args.controllers:
        t0 = time.perf_counter()
        cfg = resolve_config(args.config, base + [f"controller.kind={kind}"])
        setup = build_setup(cfg)
        qd, dqd, _ = reference(setup.system.reference, jnp.zeros((), setup.dtype))
        scenarios = []
        for plant in PLANTS:
            for i in range(args.n):
                s = build_scenario(cfg, index=i)
                s = s.replace(q0=qd + jnp.asarray(e0[i], setup.dtype),
                              dq0=dqd + jnp.asarray(de0[i], setup.dtype))
                if plant == "ideal":
                    s = s.replace(errors=jax.tree_util.tree_map(jnp.zeros_like, s.errors),
                                  force=jax.tree_util.tree_map(jnp.zeros_like, s.force))
                scenarios.append(s)
        metrics = batch_simulator(setup.grid, setup.metric_config)(
            setup.system, stack_scenarios(scenarios)).metrics
        reach = np.asarray(metrics.reaching_time).reshape(2, args.n, n_j)
        settle = np.asarray(metrics.convergence_time).reshape(2, args.n, n_j)
        diverged = np.asarray(metrics.diverged).reshape(2, args.n)
        S0 = np.asarray(jax.vmap(lambda a, b: sliding_surface(gains, a, b))(
            jnp.asarray(e0), jnp.asarray(de0)))
        # time from |S0| down to the reaching band, by the exact integral of (9)
        band = jnp.full((n_j,), args.reach_band)
        predicted = np.asarray(jax.vmap(lambda s: jnp.maximum(
            exact_reaching_time(gains, s) - exact_reaching_time(gains, band), 0.0))(
            jnp.asarray(S0)))
        for p, plant in enumerate(PLANTS):
            result["runs"][f"{kind}/{plant}"] = _summarise(
                kind, plant, reach[p], settle[p], diverged[p], magnitudes, t1, t2,
                result["bounds"], args.t_final, predicted if kind != "ntsmc" else None)
        log(f"  {kind}: {2 * args.n} runs in {time.perf_counter() - t0:.0f} s")
    result["summary"] = [_sentence(r, result["bounds"]) for r in result["runs"].values()]
    return result


def _sentence(r, b) -> str:
    """One line per controller and plant: the supremum against the bounds."""
    text = (f"{r['controller']} on the {r['plant']} plant: the largest settling time is "
            f"{r['sup_settling_time']:.4f} s, {r['sup_settling_over_paper_T3']:.3f} x the "
            f"paper's T3 = {b['paper_T3']:.3f} s ("
            + ("within" if r["within_paper_T3"] else "NOT within")
            + f" it), {r['sup_settling_over_paper_T0']:.3f} x T0, and per joint "
            + ", ".join(f"{x:.3f}" for x in r["sup_settling_over_exact_T1_plus_T2"])
            + " x the exact T1* + T2*")
    if r["not_settled"]:
        text += f"; {r['not_settled']} runs did not settle within the horizon"
    if "settling_slope" in r and r["controller"] == "ntsmc":
        sl = r["settling_slope"]
        text += (f"; log-log slope of settling time against |e0| {sl['slope']:.3f} "
                 f"(95 % CI {sl['ci95'][0]:.3f} to {sl['ci95'][1]:.3f})")
    return text + "."


def _summarise(kind, plant, reach, settle, diverged, magnitudes, t1, t2, b, t_final,
               predicted):
    import numpy as np

    ok = ~diverged
    settled = ok & np.all(settle < t_final * (1 - 1e-9), axis=1)
    worst_settle = np.max(settle, axis=1)
    finite_reach = np.where(np.isfinite(reach), reach, np.nan)
    sup_reach = _nanmax(finite_reach[ok], axis=0) if ok.any() else np.full(t1.shape, np.nan)
    sup_settle_joint = np.max(settle[ok], axis=0) if ok.any() else np.full(t1.shape, np.nan)
    sup_settle = float(np.max(worst_settle[ok])) if ok.any() else float("nan")
    out = {
        "controller": kind, "plant": plant,
        "reaching_time": reach.tolist(), "settling_time": settle.tolist(),
        "diverged": int(diverged.sum()), "not_settled": int((ok & ~settled).sum()),
        "never_reached": int(np.sum(~np.isfinite(reach[ok]))),
        "sup_reaching_time": sup_reach.tolist(),
        "sup_reaching_over_exact_T1": (sup_reach / t1).tolist(),
        "sup_settling_time_per_joint": sup_settle_joint.tolist(),
        "sup_settling_over_exact_T1_plus_T2": (sup_settle_joint / (t1 + t2)).tolist(),
        "sup_settling_time": sup_settle,
        "sup_settling_over_paper_T0": sup_settle / b["paper_T0"],
        "sup_settling_over_paper_T3": sup_settle / b["paper_T3"],
        "within_paper_T3": bool(sup_settle <= b["paper_T3"]) and not (ok & ~settled).any(),
    }
    if predicted is not None and plant == "ideal":
        err = np.abs(finite_reach - predicted)
        out["exact_reaching_prediction"] = predicted.tolist()
        out["exact_prediction_error"] = float(np.nanmax(err[ok])) if ok.any() else None
    if settled.sum() >= 3:
        out["settling_slope"] = log_log_slope(magnitudes[settled], worst_settle[settled])
    return out


def figure(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    b = result["bounds"]
    m = np.asarray(result["magnitudes"])
    fig, axes = plt.subplots(1, len(PLANTS), figsize=(12, 4.8), sharey=True)
    colours = {"ftsmc-rbf": "tab:red", "ftsmc": "tab:blue", "ntsmc": "black"}
    for ax, plant in zip(axes, PLANTS):
        for key, r in result["runs"].items():
            if r["plant"] != plant:
                continue
            c = colours[r["controller"]]
            ax.plot(m, np.max(r["settling_time"], axis=1), "o-", color=c, ms=3.5, lw=1.0,
                    label=f"{r['controller']}: settling (worst joint)")
            reach = np.asarray(r["reaching_time"], float)
            reach[~np.isfinite(reach)] = np.nan
            ax.plot(m, _nanmax(reach, axis=1), "s", mfc="none", color=c, ms=4,
                    label=f"{r['controller']}: reaching |S| <= band")
        for value, style, label in ((b["paper_T3"], "--", "paper T3"),
                                    (b["paper_T0"], ":", "paper T0"),
                                    (max(b["exact_T1_plus_T2"]), "-.", "exact max(T1* + T2*)"),
                                    (max(b["exact_T1"]), (0, (1, 3)), "exact max T1*")):
            ax.axhline(value, ls=style, color="0.3", lw=1.0, label=f"{label} = {value:.3f} s")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("initial error magnitude |e0| (rad, rad/s)")
        ax.set_title(f"{plant} plant")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("time (s)")
    axes[-1].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Fixed-time check: settling band {result['band']:g} rad")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args) -> int:
    _check(args)
    import jax

    jax.config.update("jax_enable_x64", True)
    from ftsmc_jax._output import staged_output, write_json
    from ftsmc_jax.config import resolve_config

    resolve_config(args.config, args.overrides)   # bad keys fail here, before any work
    print(f"ftsmc fixed-time: {args.n} initial errors from {args.e0_min:g} to "
          f"{args.e0_max:g} rad, controllers {', '.join(args.controllers)}, both plants, "
          f"{args.t_final:g} s", file=sys.stderr)
    result = study(args, log=lambda s: print(s, file=sys.stderr, flush=True))
    with staged_output(args.out) as stage:
        write_json(stage / "fixed_time.json", result)
        figure(result, stage / "fixed_time.png")
    for key, r in result["runs"].items():
        print(f"  {key:18s} sup settling {r['sup_settling_time']:.4f} s "
              f"({r['sup_settling_over_paper_T3']:.2f} x T3), sup reaching / T1* "
              + ", ".join(f"{x:.3f}" for x in r["sup_reaching_over_exact_T1"]),
              file=sys.stderr)
    return 0
