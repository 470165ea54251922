"""Configuration: one TOML file whose every key has a default (the paper's setup, SPEC 7).

``resolve_config`` merges a file and ``--set section.key=value`` overrides over the defaults
and validates every value; ``build_setup`` turns the result into the parameter pytrees.
Every problem raises :class:`ConfigError` with one line naming the key and the rule.
"""
from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import jax.numpy as jnp

from .arm import Arm
from .closed_loop import Scenario, System
from .controllers import KINDS, NTSMCGains
from .forces import FAMILIES, sample_force, trajectory_key
from .integrate import TimeGrid, time_grid
from .metrics import MetricConfig
from .network import RBFNetwork, even_centers
from .plant import PlantErrors
from .reference import Reference
from .surface import Gains


class ConfigError(ValueError):
    """A bad configuration value, key or file; the message is one line."""


DERIVED = "derived"   # marker for defaults computed from other keys (arm.com, arm.inertias)

DEFAULTS: dict[str, dict] = {
    "arm": {"masses": [2.0, 0.85], "lengths": [0.35, 0.31], "com": DERIVED,
            "inertias": DERIVED, "gravity": 9.81, "dynamics": "auto"},
    "plant": {"mass_error": 0.2, "coriolis_error": 0.2, "gravity_error": 0.2},
    "reference": {"kind": "paper", "amplitude": [0.14, 0.14], "frequency": [0.5, 0.5],
                  "phase": [0.0, math.pi / 2], "offset": [0.0, 0.0], "step_time": 20.0,
                  "step_size": [0.05, 0.05]},
    "disturbance": {"kind": "paper", "amplitude": 0.5, "seed": 0, "components": 8,
                    "frequency_band": [0.1, 5.0], "steps": 3},
    "controller": {"kind": "ftsmc-rbf", "k1": [50.0, 20.0], "k2": [10.0, 20.0],
                   "k3": [10.0, 20.0], "k4": [15.0, 50.0], "k5": [15.0, 50.0],
                   "alpha1": 0.8, "beta1": 1.2, "alpha2": 0.5, "beta2": 5.0,
                   "torque_limit": 0.0},
    "rbf": {"nodes": 16, "width": 1.5, "centers": [-1.5, 1.5], "gamma": 10.0, "sigma": 0.05,
            "acceleration": "filtered", "filter_time_constant": 1e-3},
    # Comparison controller [15]: the paper gives no gains (SPEC 8.10). These track the paper's
    # scenario with e_ss ~ 2e-4 rad, settling ~1 s and a peak torque of ~15 N m: the size of the
    # proposed law's torque after its first 10 ms, and under the 50 N m limit of issue 4's runs.
    "ntsmc": {"beta": 1.0, "p": 5, "q": 3, "K": [50.0, 50.0], "boundary_layer": 0.002},
    "simulation": {"t_final": 40.0, "dt": 5e-5, "dt_first": 1e-12, "growth": 1.02,
                   "save_every": 1e-3, "precision": "float64"},
    "initial": {"q": [0.2, 0.2], "dq": [0.0, 0.0]},
    "metrics": {"rise_fraction": 0.1, "settle_fraction": 0.02, "convergence_band": 1e-3,
                "reaching_band": 1e-5, "steady_window": 10.0},
    "bounds": {"theta": 0.5478},
}

PER_JOINT = {("arm", "masses"), ("arm", "lengths"), ("arm", "com"), ("arm", "inertias"),
             ("reference", "amplitude"), ("reference", "frequency"), ("reference", "phase"),
             ("reference", "offset"), ("reference", "step_size"), ("controller", "k1"),
             ("controller", "k2"), ("controller", "k3"), ("controller", "k4"),
             ("controller", "k5"), ("ntsmc", "K"), ("initial", "q"), ("initial", "dq")}

CHOICES = {("arm", "dynamics"): ("auto", "closed-form", "autodiff"),
           ("reference", "kind"): ("paper", "sinusoid", "step"),
           ("disturbance", "kind"): FAMILIES,
           ("controller", "kind"): KINDS,
           ("rbf", "acceleration"): ("filtered", "commanded"),
           ("simulation", "precision"): ("float64", "float32")}

POSITIVE = {("arm", "masses"), ("arm", "lengths"), ("arm", "com"), ("arm", "inertias"),
            ("arm", "gravity"), *[("controller", f"k{i}") for i in range(1, 6)],
            ("rbf", "width"), ("rbf", "gamma"), ("rbf", "filter_time_constant"),
            ("ntsmc", "beta"), ("ntsmc", "K"), ("ntsmc", "boundary_layer"),
            ("simulation", "t_final"), ("simulation", "dt"), ("simulation", "dt_first"),
            ("simulation", "save_every"), ("metrics", "rise_fraction"),
            ("metrics", "settle_fraction"), ("metrics", "convergence_band"),
            ("metrics", "reaching_band"), ("metrics", "steady_window"),
            ("reference", "frequency")}
NONNEGATIVE = {("controller", "torque_limit"), ("rbf", "sigma"), ("disturbance", "amplitude"),
               ("reference", "step_time"), ("reference", "amplitude")}
INTEGERS = {("disturbance", "seed"): 0, ("disturbance", "components"): 1,
            ("disturbance", "steps"): 1, ("rbf", "nodes"): 1, ("ntsmc", "p"): 1,
            ("ntsmc", "q"): 1}
UNIT_INTERVAL = {("controller", "alpha1"), ("controller", "alpha2"), ("bounds", "theta")}
ABOVE_ONE = {("controller", "beta1"), ("controller", "beta2"), ("simulation", "growth")}
PLANT_ERRORS = {("plant", "mass_error"), ("plant", "coriolis_error"), ("plant", "gravity_error")}


# ----------------------------------------------------------------------------- loading
def parse_override(text: str) -> tuple[str, str, object]:
    """``section.key=value`` with a TOML value; a bare word is taken as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    name, raw = text.split("=", 1)
    name, raw = name.strip(), raw.strip()
    if name.count(".") != 1:
        raise ConfigError(f"--set {text!r}: the key must be section.key")
    section, key = name.split(".")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return section, key, value


def load_toml(path) -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML ({exc})") from None


def resolve_config(path=None, overrides=(), base: dict | None = None) -> dict:
    """Defaults <- file <- overrides, validated. Returns a fully explicit nested dict."""
    given: dict[str, dict] = {}

    def put(section, key, value, where):
        if section not in DEFAULTS:
            raise ConfigError(f"{where}: unknown section [{section}] "
                              f"(known: {', '.join(DEFAULTS)})")
        if key not in DEFAULTS[section]:
            raise ConfigError(f"{where}: unknown key {section}.{key} "
                              f"(known in [{section}]: {', '.join(DEFAULTS[section])})")
        given.setdefault(section, {})[key] = value

    for source, data in (("base", base or {}), (str(path), load_toml(path) if path else {})):
        for section, table in data.items():
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: top-level key {section!r} must be a [section]")
            for key, value in table.items():
                put(section, key, value, source)
    for text in overrides:
        section, key, value = parse_override(text)
        put(section, key, value, f"--set {section}.{key}")

    cfg = {s: {k: given.get(s, {}).get(k, v) for k, v in keys.items()}
           for s, keys in DEFAULTS.items()}
    _fill_derived(cfg)
    validate(cfg)
    return cfg


def _fill_derived(cfg):
    arm = cfg["arm"]
    try:
        if arm["com"] == DERIVED:
            arm["com"] = [0.5 * float(l) for l in arm["lengths"]]
        if arm["inertias"] == DERIVED:
            arm["inertias"] = [0.25 * float(m) * float(l) ** 2
                               for m, l in zip(arm["masses"], arm["lengths"])]
    except (TypeError, ValueError):
        pass  # validate() reports the offending key


# ----------------------------------------------------------------------------- validation
def _number(value, name):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name}: must be a number (got {value!r})")
    if not math.isfinite(value):
        raise ConfigError(f"{name}: must be finite (got {value!r})")
    return float(value)


def validate(cfg: dict) -> None:
    n = len(cfg["arm"]["masses"]) if isinstance(cfg["arm"]["masses"], list) else None
    if n is None or n < 1:
        raise ConfigError(f"arm.masses: must be a non-empty list of numbers "
                          f"(got {cfg['arm']['masses']!r})")
    for section, keys in cfg.items():
        for key, value in keys.items():
            sk, name = (section, key), f"{section}.{key}"
            if sk in CHOICES:
                if value not in CHOICES[sk]:
                    raise ConfigError(f"{name}: must be one of {', '.join(CHOICES[sk])} "
                                      f"(got {value!r})")
                continue
            if sk in INTEGERS:
                if isinstance(value, bool) or not isinstance(value, int) or value < INTEGERS[sk]:
                    raise ConfigError(f"{name}: must be an integer >= {INTEGERS[sk]} "
                                      f"(got {value!r})")
                continue
            if sk in PER_JOINT:
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    value = keys[key] = [value] * n   # a scalar applies to every joint
                if not isinstance(value, list) or len(value) != n:
                    raise ConfigError(f"{name}: must be a list of {n} numbers, one per joint "
                                      f"(got {value!r})")
                values = [_number(v, name) for v in value]
                keys[key] = values
            elif isinstance(DEFAULTS[section][key], list):
                if not isinstance(value, list) or len(value) != len(DEFAULTS[section][key]):
                    raise ConfigError(f"{name}: must be a list of "
                                      f"{len(DEFAULTS[section][key])} numbers (got {value!r})")
                values = [_number(v, name) for v in value]
                keys[key] = values
            else:
                values = [_number(value, name)]
            if sk in POSITIVE and min(values) <= 0:
                raise ConfigError(f"{name}: must be > 0 (got {value!r})")
            if sk in NONNEGATIVE and min(values) < 0:
                raise ConfigError(f"{name}: must be >= 0 (got {value!r})")
            if sk in UNIT_INTERVAL and not all(0 < v < 1 for v in values):
                raise ConfigError(f"{name}: must lie strictly between 0 and 1 (got {value!r})")
            if sk in ABOVE_ONE and not all(v > 1 for v in values):
                raise ConfigError(f"{name}: must be > 1 (got {value!r})")
            if sk in PLANT_ERRORS and not values[0] > -1:
                raise ConfigError(f"{name}: must be > -1, the true term is (1 + error) times "
                                  f"the nominal one (got {value!r})")

    lo, hi = cfg["rbf"]["centers"]
    if not lo < hi:
        raise ConfigError(f"rbf.centers: must be [lo, hi] with lo < hi (got {[lo, hi]!r})")
    flo, fhi = cfg["disturbance"]["frequency_band"]
    if not 0 < flo < fhi:
        raise ConfigError(f"disturbance.frequency_band: must be [lo, hi] Hz with 0 < lo < hi "
                          f"(got {[flo, fhi]!r})")
    p, q = cfg["ntsmc"]["p"], cfg["ntsmc"]["q"]
    if p % 2 == 0 or q % 2 == 0 or not 1 < p / q < 2:
        raise ConfigError(f"ntsmc.p, ntsmc.q: must be odd integers with 1 < p/q < 2 "
                          f"(got p={p}, q={q})")
    sim = cfg["simulation"]
    if sim["t_final"] < sim["dt"]:
        raise ConfigError(f"simulation.t_final: must be >= simulation.dt "
                          f"(got {sim['t_final']} < {sim['dt']})")
    if sim["dt_first"] > sim["dt"]:
        raise ConfigError(f"simulation.dt_first: must be <= simulation.dt "
                          f"(got {sim['dt_first']} > {sim['dt']})")
    if cfg["arm"]["dynamics"] == "closed-form" and n != 2:
        raise ConfigError(f"arm.dynamics: closed-form needs 2 links (got {n}); use autodiff")
    try:
        _grid(cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


# ----------------------------------------------------------------------------- building
@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """What a resolved configuration turns into."""

    config: dict
    system: System
    scenario: Scenario
    grid: TimeGrid
    metric_config: MetricConfig
    dtype: object
    theta: float


def dtype_of(cfg) -> object:
    return jnp.float64 if cfg["simulation"]["precision"] == "float64" else jnp.float32


def _grid(cfg) -> TimeGrid:
    s = cfg["simulation"]
    return time_grid(s["t_final"], s["dt"], s["dt_first"], s["growth"], s["save_every"])


def build_gains(cfg, dtype) -> Gains:
    c = cfg["controller"]
    return Gains(**{k: jnp.asarray(c[k], dtype) for k in
                    ("k1", "k2", "k3", "k4", "k5", "alpha1", "beta1", "alpha2", "beta2")})


def build_system(cfg, dtype=None) -> System:
    dtype = dtype or dtype_of(cfg)
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    arm, ref, c, rbf, nt = (cfg[s] for s in ("arm", "reference", "controller", "rbf", "ntsmc"))
    n = len(arm["masses"])
    dynamics = arm["dynamics"]
    if dynamics == "auto":
        dynamics = "closed-form" if n == 2 else "autodiff"
    step = ref["kind"] == "step"
    return System(
        arm=Arm(masses=a(arm["masses"]), lengths=a(arm["lengths"]), com=a(arm["com"]),
                inertias=a(arm["inertias"]), gravity=a(arm["gravity"])),
        reference=Reference(amplitude=a(ref["amplitude"]), frequency=a(ref["frequency"]),
                            phase=a(ref["phase"]), offset=a(ref["offset"]),
                            step_time=a(ref["step_time"] if step else 0.0),
                            step_size=a(ref["step_size"] if step else [0.0] * n)),
        gains=build_gains(cfg, dtype),
        ntsmc=NTSMCGains(beta=a(nt["beta"]), p=a(nt["p"]), q=a(nt["q"]), K=a(nt["K"]),
                         boundary_layer=a(nt["boundary_layer"])),
        network=RBFNetwork(centers=even_centers(*rbf["centers"], rbf["nodes"], dtype),
                           width=a(rbf["width"]), gamma=a(rbf["gamma"]), sigma=a(rbf["sigma"])),
        filter_time_constant=a(rbf["filter_time_constant"]),
        torque_limit=a(c["torque_limit"]),
        controller=c["kind"], acceleration=rbf["acceleration"], dynamics=dynamics,
        torque_limited=c["torque_limit"] > 0)


def build_force(cfg, index, dtype):
    d = cfg["disturbance"]
    return sample_force(d["kind"], trajectory_key(d["seed"], index), amplitude=d["amplitude"],
                        t_final=cfg["simulation"]["t_final"], components=d["components"],
                        frequency_band=tuple(d["frequency_band"]), steps=d["steps"],
                        dtype=dtype)


def build_scenario(cfg, dtype=None, index=0) -> Scenario:
    dtype = dtype or dtype_of(cfg)
    p = cfg["plant"]
    return Scenario(q0=jnp.asarray(cfg["initial"]["q"], dtype),
                    dq0=jnp.asarray(cfg["initial"]["dq"], dtype),
                    errors=PlantErrors(mass=jnp.asarray(p["mass_error"], dtype),
                                       coriolis=jnp.asarray(p["coriolis_error"], dtype),
                                       gravity=jnp.asarray(p["gravity_error"], dtype)),
                    force=build_force(cfg, index, dtype))


def build_metric_config(cfg) -> MetricConfig:
    return MetricConfig(**cfg["metrics"])


def build_setup(cfg) -> Setup:
    dtype = dtype_of(cfg)
    return Setup(config=cfg, system=build_system(cfg, dtype), scenario=build_scenario(cfg, dtype),
                 grid=_grid(cfg), metric_config=build_metric_config(cfg), dtype=dtype,
                 theta=cfg["bounds"]["theta"])


# ----------------------------------------------------------------------------- writing
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def to_toml(cfg: dict) -> str:
    """The resolved configuration as TOML (reads back to the same values)."""
    lines = []
    for section, keys in cfg.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in keys.items()]
        lines.append("")
    return "\n".join(lines)
