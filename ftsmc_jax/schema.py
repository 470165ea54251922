"""The configuration schema: every section and key, with its default (the paper's setup,
docs/model.md §7), type, rule, unit and help, in one table.

The resolver's defaults, the validator, the TOML writer's order and the README's
configuration table (:func:`readme_table`) are all read from ``SECTIONS``. Each registered
controller brings its own sections (``ftsmc_jax.controllers``); they follow ``[controller]``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ._fastmath import SINCOS_LIMIT
from ._machine import format_bytes, memory_bytes
from .closed_loop import Outputs
from .config_keys import (ABOVE_ONE, CHOICE, DERIVED, INTEGER, LIST, MODEL_ERROR, NONNEGATIVE,
                          PER_JOINT, POSITIVE, SEED_MAX, UNIT_INTERVAL, ConfigError, Key,
                          Section)
from .controllers import controller_sections, names
from .forces import FAMILIES


def _check_frequency_band(cfg):
    flo, fhi = cfg["disturbance"]["frequency_band"]
    if not 0 < flo < fhi:
        raise ConfigError(f"disturbance.frequency_band: must be [lo, hi] Hz with 0 < lo < hi "
                          f"(got {[flo, fhi]!r})")


def _check_dynamics(cfg):
    n = len(cfg["arm"]["masses"])
    if cfg["arm"]["dynamics"] == "closed-form" and n != 2:
        raise ConfigError(f"arm.dynamics: closed-form needs 2 links (got {n}); use autodiff")


def _check_steps(cfg):
    sim = cfg["simulation"]
    if sim["t_final"] < sim["dt"]:
        raise ConfigError(f"simulation.t_final: must be >= simulation.dt "
                          f"(got {sim['t_final']} < {sim['dt']})")
    if sim["dt_first"] > sim["dt"]:
        raise ConfigError(f"simulation.dt_first: must be <= simulation.dt "
                          f"(got {sim['dt_first']} > {sim['dt']})")


#: the tightest relative tolerance error control can meet in float32 (~10 ulp)
FLOAT32_RTOL = 1e-6


#: the default relative tolerance: float64 at the tolerance that meets 1e-5 rad on the
#: accuracy cases (BENCHMARKS.md, error control); float32 at what it resolves
DEFAULT_RTOL = {"float64": 1e-10, "float32": 1e-5}
#: a Monte Carlo study's: the loosest decade at which every accuracy case stays within 1e-5
#: rad in each of 8 rounding-level copies (a single run's error is one draw from a spread of
#: up to ~100x: at 1e-8 the sensitive case's copies reached 1.001e-5, and 8.0e-5 in twelve
#: other copies; at 1e-9 48 copies stayed within 2.1e-6). Its cost: BENCHMARKS.md, "One run's
#: error is one draw"; tests/test_reference_accuracy.py checks it. Two scenarios in 10^4 of
#: the default study are held by no tolerance a study can afford (docs/model.md,
#: "Error-controlled integration": they amplify a perturbation ~1e6-fold near e = 0).
MONTECARLO_RTOL = {"float64": 1e-9, "float32": 1e-5}


def _rtol_of(table, sim):
    return table.get(sim.get("precision"), table["float64"])


def _default_rtol(sim):
    return _rtol_of(DEFAULT_RTOL, sim)


def montecarlo_rtol(sim):
    """The Monte Carlo study's default ``simulation.rtol`` (a study default that depends on
    the precision: ``config.resolve_config`` calls it with the ``[simulation]`` table)."""
    return _rtol_of(MONTECARLO_RTOL, sim)


def _default_atol(sim):
    """rtol / 100 (of the explicit rtol where one is given), as the decimal it reads as."""
    rtol = sim.get("rtol")
    rtol = _default_rtol(sim) if rtol in (None, DERIVED) else float(rtol)
    return float(f"{rtol / 100:.12g}")


def _check_tolerance(cfg):
    sim = cfg["simulation"]
    if (sim["method"] != "rk4" and sim["precision"] == "float32"
            and sim["rtol"] < FLOAT32_RTOL):
        raise ConfigError(f"simulation.rtol: {sim['rtol']:g} is below what float32 resolves; "
                          f"use >= {FLOAT32_RTOL:g} with simulation.precision = float32")


def _check_sine_range(cfg):
    """In float64 the loop's sines of time (the multisine force's everywhere, the reference's
    in a study's lanes) come from ``_fastmath.sincos``, exact to |x| = 1e9 rad and NaN beyond:
    over the horizon their arguments must stay inside, or every trajectory would diverge."""
    sim = cfg["simulation"]
    if sim["precision"] != "float64":
        return
    limit, t = SINCOS_LIMIT[np.dtype(np.float64)], sim["t_final"]
    ref = cfg["reference"]
    reach = max(w * t + abs(p) for w, p in zip(ref["frequency"], ref["phase"]))
    if reach > limit:
        raise ConfigError(f"reference.frequency: frequency x simulation.t_final + |phase| "
                          f"reaches {reach:.3g} rad, beyond the loop's sine ({limit:g} rad)")
    force = cfg["disturbance"]
    reach = 2 * math.pi * (force["frequency_band"][1] * t + 1)
    if force["kind"] in ("multisine", "noise") and reach > limit:
        raise ConfigError(f"disturbance.frequency_band: 2 pi x its top x simulation.t_final "
                          f"reaches {reach:.3g} rad, beyond the loop's sine ({limit:g} rad)")


#: signals sampled per joint in a saved trajectory (the fields of ``closed_loop.Outputs``), and
#: the copies of them a run holds at once (the scan's output, the concatenated samples, the
#: host copy)
SAMPLED_SIGNALS, SAMPLE_COPIES = len(dataclasses.fields(Outputs)), 3


def trajectory_bytes(cfg) -> tuple[int, int]:
    """The sample count of one saved trajectory of ``cfg`` and the memory it takes while it is
    computed and written."""
    sim = cfg["simulation"]
    samples = math.floor(sim["t_final"] / sim["save_every"]) + 1
    width = 8 if sim["precision"] == "float64" else 4
    return samples, samples * SAMPLED_SIGNALS * len(cfg["arm"]["masses"]) * width * SAMPLE_COPIES


def _check_sample_size(cfg):
    """A saved trajectory must fit in memory: refuse it before any work starts."""
    sim = cfg["simulation"]
    samples, size = trajectory_bytes(cfg)
    if size > memory_bytes():
        raise ConfigError(
            f"simulation.t_final: {sim['t_final']:g} s sampled every {sim['save_every']:g} s "
            f"is {samples:.3g} samples, {format_bytes(size)} in memory, more than this machine's "
            f"{format_bytes(memory_bytes())}; shorten simulation.t_final or raise "
            "simulation.save_every")


def _check_grid(cfg):
    from .grid import time_grid

    s = cfg["simulation"]
    try:
        time_grid(s["t_final"], s["dt"], s["dt_first"], s["growth"], s["save_every"])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


ARM = Section("arm", (
    Key("masses", [2.0, 0.85], PER_JOINT, POSITIVE, unit="kg",
        help="one per link; their number is the number of joints"),
    Key("lengths", [0.35, 0.31], PER_JOINT, POSITIVE, unit="m"),
    Key("com", DERIVED, PER_JOINT, POSITIVE, unit="m", help="centre-of-mass distances",
        derive=lambda arm: [0.5 * float(v) for v in arm["lengths"]], derived_text="lengths/2"),
    Key("inertias", DERIVED, PER_JOINT, POSITIVE, unit="kg m²",
        derive=lambda arm: [0.25 * float(m) * float(v) ** 2
                            for m, v in zip(arm["masses"], arm["lengths"])],
        derived_text="m l²/4"),
    Key("gravity", 9.81, rule=POSITIVE, unit="m/s²"),
    Key("dynamics", "auto", CHOICE, choices=("auto", "closed-form", "autodiff"),
        help="auto: closed form for two links, autodiff otherwise"),
), help="the nominal arm (the controller's model)", checks=(_check_dynamics,))

PLANT = Section("plant", tuple(
    Key(name, 0.2, rule=MODEL_ERROR) for name in ("mass_error", "coriolis_error",
                                                   "gravity_error")),
    help="true term = (1 + error) x nominal")

REFERENCE = Section("reference", (
    Key("kind", "paper", CHOICE, choices=("paper", "sinusoid", "step")),
    Key("amplitude", [0.14, 0.14], PER_JOINT, NONNEGATIVE, unit="rad"),
    Key("frequency", [0.5, 0.5], PER_JOINT, POSITIVE, unit="rad/s"),
    Key("phase", [0.0, math.pi / 2], PER_JOINT, unit="rad"),
    Key("offset", [0.0, 0.0], PER_JOINT, unit="rad"),
    Key("step_time", 20.0, rule=NONNEGATIVE, unit="s", help="used by `step`"),
    Key("step_size", [0.05, 0.05], PER_JOINT, unit="rad", help="used by `step`"),
), help="the desired trajectory")

DISTURBANCE = Section("disturbance", (
    Key("kind", "paper", CHOICE, choices=FAMILIES),
    Key("amplitude", 0.5, rule=NONNEGATIVE, unit="N"),
    Key("seed", 0, INTEGER, minimum=0, maximum=SEED_MAX),
    Key("components", 8, INTEGER, minimum=1, help="of `multisine`"),
    Key("frequency_band", [0.1, 5.0], LIST, unit="Hz", help="of `multisine`"),
    Key("steps", 3, INTEGER, minimum=1, help="of `steps`"),
), help="the external force on the end effector", checks=(_check_frequency_band,))

CONTROLLER = Section("controller", (
    Key("kind", names()[0], CHOICE, choices=names()),
    *(Key(k, v, PER_JOINT, POSITIVE) for k, v in (
        ("k1", [50.0, 20.0]), ("k2", [10.0, 20.0]), ("k3", [10.0, 20.0]), ("k4", [15.0, 50.0]),
        ("k5", [15.0, 50.0]))),
    Key("alpha1", 0.8, rule=UNIT_INTERVAL),
    Key("beta1", 1.2, rule=ABOVE_ONE),
    Key("alpha2", 0.5, rule=UNIT_INTERVAL),
    Key("beta2", 5.0, rule=ABOVE_ONE),
    Key("torque_limit", 0.0, rule=NONNEGATIVE, unit="N m", help="0 = none"),
), help="which law, the fixed-time gains of (8)-(9) and the actuator limit")

SIMULATION = Section("simulation", (
    Key("t_final", 40.0, rule=POSITIVE, unit="s"),
    Key("dt", 5e-5, rule=POSITIVE, unit="s"),
    Key("dt_first", 1e-12, rule=POSITIVE, unit="s", help="first step of the graded start"),
    Key("growth", 1.02, rule=ABOVE_ONE, help="ratio of successive graded steps"),
    Key("save_every", 1e-3, rule=POSITIVE, unit="s"),
    Key("precision", "float64", CHOICE, choices=("float64", "float32")),
    Key("method", "dopri5", CHOICE, choices=("dopri5", "rodas4", "rk4"),
        help="dopri5: error-controlled Dormand-Prince 5(4), its first step dt_first, "
        "trajectories flagged where inaccurate; rodas4: error-controlled Rosenbrock RODAS "
        "4(3), L-stable, for stiff (torque-limited) loops; rk4: the graded fixed grid (no "
        "error estimate; the default of `fixed-time` and `tune`, docs/model.md §6)"),
    Key("rtol", DERIVED, rule=POSITIVE, derive=_default_rtol,
        derived_text="1e-10, `montecarlo` 1e-9; float32: 1e-5",
        help="dopri5, rodas4: relative tolerance of the error norm (docs/model.md §6)"),
    Key("atol", DERIVED, rule=POSITIVE, derive=_default_atol,
        derived_text="rtol/100",
        help="dopri5, rodas4: absolute tolerance of the error norm"),
    Key("stiff_fallback", "rodas4", CHOICE, choices=("rodas4", "none"),
        help="dopri5: a trajectory its pace check halts (stiff) is recomputed by this pair "
        "(rodas4) or left flagged (none)"),
    Key("max_steps", 10_000_000, INTEGER, minimum=1,
        help="dopri5, rodas4: step attempts per trajectory (beyond: flagged inaccurate)"),
), help="the time grid and the integrator",
    checks=(_check_steps, _check_grid, _check_sample_size, _check_tolerance,
            _check_sine_range))

INITIAL = Section("initial", (
    Key("q", [0.2, 0.2], PER_JOINT, unit="rad"),
    Key("dq", [0.0, 0.0], PER_JOINT, unit="rad/s"),
), help="the initial state")

METRICS = Section("metrics", (
    Key("rise_fraction", 0.1, rule=POSITIVE),
    Key("settle_fraction", 0.02, rule=POSITIVE),
    Key("convergence_band", 1e-3, rule=POSITIVE, unit="rad"),
    Key("reaching_band", 1e-5, rule=POSITIVE),
    Key("steady_window", 10.0, rule=POSITIVE, unit="s"),
), help="metric definitions (README, Metrics)")

BOUNDS = Section("bounds", (
    Key("theta", 0.5478, rule=UNIT_INTERVAL, help="the paper's T3 = 0.953 s implies it"),
), help="theta of the network bound (27)")

SECTIONS: dict[str, Section] = {s.name: s for s in (
    ARM, PLANT, REFERENCE, DISTURBANCE, CONTROLLER, *controller_sections(), SIMULATION,
    INITIAL, METRICS, BOUNDS)}


def defaults() -> dict[str, dict]:
    """Every section's defaults (``DERIVED`` where a key is computed from others)."""
    return {name: s.defaults() for name, s in SECTIONS.items()}


def readme_table() -> str:
    """The README's configuration table, generated from the schema."""
    lines = ["| section | keys (defaults = the paper's setup, docs/model.md §7) |", "|---|---|"]
    for s in SECTIONS.values():
        keys = ", ".join(k.describe() for k in s.keys)
        lines.append(f"| `[{s.name}]` | {s.help[0].upper() + s.help[1:]}: {keys} |")
    return "\n".join(lines)
