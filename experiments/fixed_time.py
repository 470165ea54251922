"""The fixed-time study: does the settling time have a bound independent of the initial
state? ``run_fixed_time(FixedTimeSpec(), out_dir)`` (what ``ftsmc fixed-time`` runs).

Initial errors of log-spaced magnitudes |e0| (random directions in the joint-error and
error-rate space: ``(e(0), e'(0)) = |e0| u``, ``u`` a random unit vector of R^2n) are run for
each controller on the paper's uncertain plant and on the ideal plant (no model error, no
external force). Per run it measures the reaching time (first |S_i| <= the reaching band) and
the settling time (last exit of |e_i| from ``--band`` rad), and compares their suprema with
the exact bounds T1*, T1* + T2* and the paper's T0 and T3 (docs/model.md §5). It fits the
log-log slope of settling time against |e0| over the starts outside the band (one inside it
settles at t = 0): for a law without a fixed-time bound (``ntsmc``) it is positive.

On the ideal plant a surface that obeys the reaching law (9) (``ftsmc``, ``ftsmc-rbf``; the
registry entry's ``obeys_reaching_law``) does so exactly, so each run's
reaching time must equal the exact integral from its own |S_i(0)| (reported as
``exact_prediction_error``): a check of the simulator as much as of the paper.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Callable

from ftsmc_jax import controllers, study
from ftsmc_jax.stats import at_horizon
from ftsmc_jax.xla_options import jit

PLANTS = ("uncertain", "ideal")
#: the runs whose exact reaching times are computed at once
_BLOCK = 1024


@dataclasses.dataclass(frozen=True, kw_only=True)
class FixedTimeSpec(study.ConfiguredSpec):
    """Everything the fixed-time study is run with (field names = the ``ftsmc fixed-time``
    options); the defaults are the command line's."""

    n: int = 24                             # initial errors per controller and plant
    e0_min: float = 1e-3                    # smallest |e0|, rad
    e0_max: float = 3.0                     # largest |e0|, rad
    seed: int = 0                           # seed of the directions
    t_final: float = 5.0                    # horizon, s
    # settling band, rad: above the 1.6e-3 rad steady-state error of ftsmc on the uncertain
    # plant
    band: float = 5e-3
    reach_band: float = 1e-4                # the surface counts as reached when |S_i| <= it
    controllers: tuple[str, ...] = dataclasses.field(default_factory=controllers.names)

    def check(self) -> None:
        """One-line :class:`ConfigError` naming the first bad option."""
        study.check_int(self.n, "n", minimum=2)
        study.check_number(self.e0_min, "e0_min", above=0)
        study.check_number(self.e0_max, "e0_max", above=self.e0_min)
        study.check_number(self.t_final, "t_final", above=0)
        study.check_number(self.band, "band", above=0)
        study.check_number(self.reach_band, "reach_band", above=0)
        study.check_int(self.seed, "seed", minimum=0, maximum=study.SEED_MAX)
        if not self.controllers:
            study.fail("controllers", "name at least one controller")
        for kind in self.controllers:
            study.check_choice(kind, "controllers", controllers.names(), "controller")

    def resolve(self, kind: str | None = None) -> dict:
        """The configuration of the study (of controller ``kind``, if given)."""
        values = {"simulation.t_final": self.t_final, "metrics.convergence_band": self.band,
                  "metrics.reaching_band": self.reach_band}
        if kind is not None:
            values["controller.kind"] = kind
        return self.source.resolve(values=values, base=FIXED_TIME_BASE)


#: the study's own default: the fixed grid. Its ideal-plant runs converge exactly in finite
#: time and then sit on the non-Lipschitz point e = S = 0 of (8)-(9), where error control at
#: the default tolerance resolves the chatter of any discretisation: ~3e5 steps per simulated
#: second (measured, docs/model.md §6). A configuration that sets the method is obeyed.
FIXED_TIME_BASE = {"simulation": {"method": "rk4"}}


@dataclasses.dataclass(frozen=True)
class FixedTimeResult:
    """What the study wrote (``fixed_time.json`` and ``fixed_time.png`` in ``out_dir``) and
    its key numbers per ``controller/plant``: the largest settling time and whether it is
    within the paper's T3 (None: undetermined, a run not settled by a horizon shorter than
    T3); ``data`` is the ``fixed_time.json`` object."""

    out_dir: Path
    sup_settling_time: dict
    within_paper_T3: dict
    data: dict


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

    u = jax.vmap(lambda i: jax.random.normal(trajectory_key(seed, i), (dim,), jnp.float64))(
        jnp.arange(n))
    return u / jnp.linalg.norm(u, axis=1, keepdims=True)


def fixed_time_study(spec: FixedTimeSpec, log: Callable[[str], None] = print) -> dict:
    """Run the study (float64 must be enabled); returns the ``fixed_time.json`` object
    (numbers as plain floats)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from ftsmc_jax.bounds import bounds_report, exact_reaching_time
    from ftsmc_jax.builders import build_gains, build_scenarios, build_setup
    from ftsmc_jax.reference import reference
    from ftsmc_jax.simulator import simulator
    from ftsmc_jax.surface import sliding_surface

    cfg0 = spec.resolve()
    gains = build_gains(cfg0, jnp.float64)
    bounds = bounds_report(gains, cfg0["bounds"]["theta"])
    t1, t2 = np.array(bounds["reaching"]["exact"]), np.array(bounds["sliding"]["exact"])
    magnitudes = np.geomspace(spec.e0_min, spec.e0_max, spec.n)
    n_j = len(cfg0["arm"]["masses"])
    u = np.asarray(_directions(spec.seed, spec.n, 2 * n_j))
    e0, de0 = magnitudes[:, None] * u[:, :n_j], magnitudes[:, None] * u[:, n_j:]

    result = {"magnitudes": magnitudes.tolist(), "e0": e0.tolist(), "de0": de0.tolist(),
              "band": spec.band, "reach_band": spec.reach_band, "t_final": spec.t_final,
              "bounds": {"exact_T1": t1.tolist(), "exact_T2": t2.tolist(),
                         "exact_T1_plus_T2": (t1 + t2).tolist(),
                         "paper_T0": bounds["total"]["paper"],
                         "paper_T3": bounds["network"]["T3"]},
              "runs": {}}
    for kind in spec.controllers:
        t0 = time.perf_counter()
        cfg = spec.resolve(kind)
        setup = build_setup(cfg)
        qd, dqd, _ = reference(setup.system.reference, jnp.zeros((), setup.dtype))
        uncertain = build_scenarios(cfg, spec.n, q0=qd + jnp.asarray(e0, setup.dtype),
                                    dq0=dqd + jnp.asarray(de0, setup.dtype))
        ideal = uncertain.replace(
            errors=jax.tree_util.tree_map(jnp.zeros_like, uncertain.errors),
            force=jax.tree_util.tree_map(jnp.zeros_like, uncertain.force))
        # in PLANTS' order, as the metrics are split below
        scenarios = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), uncertain, ideal)
        metrics = jit(jax.vmap(simulator(setup), in_axes=(None, 0)))(
            setup.system, scenarios).metrics
        reach = np.asarray(metrics.reaching_time).reshape(2, spec.n, n_j)
        settle = np.asarray(metrics.convergence_time).reshape(2, spec.n, n_j)
        diverged = np.asarray(metrics.diverged).reshape(2, spec.n)
        S0 = np.asarray(jax.vmap(lambda a, b: sliding_surface(gains, a, b))(
            jnp.asarray(e0), jnp.asarray(de0)))
        # time from |S0| down to the reaching band, by the exact integral of (9)
        band = jnp.full((n_j,), spec.reach_band)
        predict = jax.vmap(lambda s: jnp.maximum(
            exact_reaching_time(gains, s) - exact_reaching_time(gains, band), 0.0))
        # in blocks: the integral's quadrature holds 8,000 points per joint and run (a
        # study of 2e5 runs needed 25.6 GB at once)
        predicted = np.concatenate([np.asarray(predict(jnp.asarray(S0[i:i + _BLOCK])))
                                    for i in range(0, spec.n, _BLOCK)])
        # the exact prediction holds only for a surface that obeys the reaching law (9)
        obeys = controllers.lookup(kind).obeys_reaching_law
        for p, plant in enumerate(PLANTS):
            result["runs"][f"{kind}/{plant}"] = _summarise(
                kind, plant, reach[p], settle[p], diverged[p], magnitudes, t1, t2,
                result["bounds"], spec.t_final, predicted if obeys else None)
        log(f"  {kind}: {2 * spec.n} runs in {time.perf_counter() - t0:.0f} s")
    result["summary"] = [_sentence(r, result["bounds"]) for r in result["runs"].values()]
    return result


def _sentence(r, b) -> str:
    """One line per controller and plant: the supremum against the bounds. A run that did not
    settle counts at the horizon, so the supremum is then only a lower bound, and says so."""
    # "at least": the supremum and its ratios, where a run was cut off by the horizon
    bound = "at least " if r["sup_settling_time_is_lower_bound"] else ""
    text = (f"{r['controller']} on the {r['plant']} plant: the largest settling time is "
            f"{bound}{r['sup_settling_time']:.4f} s, {bound}"
            f"{r['sup_settling_over_paper_T3']:.3f} x the paper's T3 = {b['paper_T3']:.3f} s ("
            + {True: "within it", False: "NOT within it",
               None: "undetermined: a run did not settle within a shorter horizon"}[
                   r["within_paper_T3"]]
            + f"), {bound}{r['sup_settling_over_paper_T0']:.3f} x T0, and per joint "
            + ", ".join(f"{x:.3f}" for x in r["sup_settling_over_exact_T1_plus_T2"])
            + f" x the exact T1* + T2*{' (lower bounds)' if bound else ''}")
    if r["not_settled"]:
        text += (f"; {r['not_settled']} run{'s' * (r['not_settled'] != 1)} did not settle "
                 "within the horizon")
    # the slope matters for a law without a fixed-time bound (it grows with |e0|)
    if "settling_slope" in r and not controllers.lookup(r["controller"]).has_fixed_time_gains:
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
    # a run still outside the band at the horizon counts at the horizon: a censored time
    cut_off = bool((ok & ~settled).any())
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
        "sup_settling_time_is_lower_bound": cut_off,
        # None (undetermined) where a run was cut off by a horizon shorter than T3
        "within_paper_T3": (None if cut_off and sup_settle <= b["paper_T3"]
                            else bool(sup_settle <= b["paper_T3"]) and not cut_off),
    }
    if predicted is not None and plant == "ideal":
        err = np.abs(finite_reach - predicted)
        out["exact_reaching_prediction"] = predicted.tolist()
        out["exact_prediction_error"] = float(np.nanmax(err[ok])) if ok.any() else None
    # a start already inside the band settles at t = 0 (log 0 = -inf, which made the slope
    # NaN whenever e0_min was below the band, as by default); it says nothing about how the
    # settling time grows with |e0|
    grows = settled & (worst_settle > 0)
    if grows.sum() >= 3:
        out["settling_slope"] = log_log_slope(magnitudes[grows], worst_settle[grows])
    return out


def figure(result, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    b = result["bounds"]
    m = np.asarray(result["magnitudes"])
    fig, axes = plt.subplots(1, len(PLANTS), figsize=(12, 4.8), sharey=True)
    # one colour per controller, in the order they ran (any number of controllers)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    kinds = list(dict.fromkeys(r["controller"] for r in result["runs"].values()))
    colours = {kind: cycle[i % len(cycle)] for i, kind in enumerate(kinds)}
    for ax, plant in zip(axes, PLANTS):
        for key, r in result["runs"].items():
            if r["plant"] != plant:
                continue
            c = colours[r["controller"]]
            worst = np.max(r["settling_time"], axis=1)
            # a start inside the band settles at t = 0, off a log axis: left out, not drawn
            # as a line down to the axis; a line joins the runs only while they are few
            # enough to follow
            ax.plot(m, np.where(worst > 0, worst, np.nan), "o-" if len(m) <= 100 else "o",
                    color=c, ms=3.5 if len(m) <= 100 else 1.5, lw=1.0,
                    label=f"{r['controller']}: settling (worst joint)")
            # a run still outside the band at the horizon: its settling time is at least that
            cut = at_horizon(worst, result["t_final"])
            if cut.any():
                ax.plot(m[cut], worst[cut], "^", color=c, ms=7, mec="k", mew=0.6,
                        label=f"{r['controller']}: not settled by the horizon (lower bound)")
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


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run_fixed_time(spec: FixedTimeSpec, out_dir,
                   log: Callable[[str], None] = _stderr) -> FixedTimeResult:
    """Run the study ``spec`` and write ``fixed_time.json`` and ``fixed_time.png`` to
    ``out_dir`` (staged: nothing there changes unless the whole run succeeds). Bad options
    raise a one-line :class:`ConfigError` before any work. ``log`` gets progress lines (None:
    quiet)."""
    from ftsmc_jax._output import staged_output, write_json

    from ftsmc_jax.builders import check_batch_fits

    spec.check()
    for kind in spec.controllers:   # bad keys and sizes fail here, before any work
        check_batch_fits(spec.resolve(kind), 2 * spec.n, "--n")   # both plants' runs at once
    study.enable_precision()
    log = log or (lambda line: None)
    log(f"ftsmc fixed-time: {spec.n} initial errors from {spec.e0_min:g} to "
        f"{spec.e0_max:g} rad, controllers {', '.join(spec.controllers)}, both plants, "
        f"{spec.t_final:g} s")
    result = fixed_time_study(spec, log=log)
    with staged_output(out_dir) as stage:
        write_json(stage / "fixed_time.json", result)
        figure(result, stage / "fixed_time.png")
    for key, r in result["runs"].items():
        at_least = ">= " if r["sup_settling_time_is_lower_bound"] else ""
        log(f"  {key:18s} sup settling {at_least}{r['sup_settling_time']:.4f} s "
            f"({r['sup_settling_over_paper_T3']:.2f} x T3), sup reaching / T1* "
            + ", ".join(f"{x:.3f}" for x in r["sup_reaching_over_exact_T1"]))
    return FixedTimeResult(
        out_dir=Path(out_dir),
        sup_settling_time={k: r["sup_settling_time"] for k, r in result["runs"].items()},
        within_paper_T3={k: r["within_paper_T3"] for k, r in result["runs"].items()},
        data=result)
