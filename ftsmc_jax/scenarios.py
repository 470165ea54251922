"""Random scenario distributions for Monte Carlo studies.

Scenario ``index`` draws everything from ``fold_in(PRNGKey(seed), index)``, so a study's
results do not depend on how it is chunked, ordered or spread over devices and processes.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from .closed_loop import Scenario, System
from .forces import FAMILIES, sample_force, trajectory_key
from .plant import PlantErrors
from .reference import reference

REGIONS = ("ball", "box")
# the fields of ScenarioDistribution that ``from_config`` reads from the configuration
CONFIG_FIELDS = ("components", "frequency_band", "steps", "t_final")


@dataclasses.dataclass(frozen=True)
class ScenarioDistribution:
    """What varies between scenarios (static, hashable).

    region: "ball" (uniform in a ball) or "box" (uniform per component) for the initial
    tracking error e(0) (radius ``e0`` rad) and its rate e'(0) (radius ``de0`` rad/s), each
    around the reference's own start; force: family of ``forces.sample_force`` with its
    amplitude uniform in ``force_amplitude`` (N); plant errors (mass, Coriolis, gravity)
    each uniform in ``plant_error``.
    """

    region: str = "ball"
    e0: float = 0.5
    de0: float = 0.5
    force: str = "multisine"
    force_amplitude: tuple[float, float] = (0.0, 1.0)
    plant_error: tuple[float, float] = (0.0, 0.4)
    components: int = 8
    frequency_band: tuple[float, float] = (0.1, 5.0)
    steps: int = 3
    t_final: float = 2.0

    @classmethod
    def from_config(cls, cfg: dict, **options) -> "ScenarioDistribution":
        """The distribution of a study on the resolved configuration ``cfg``: the force
        generator's settings (``components``, ``frequency_band``, ``steps`` of
        ``[disturbance]``) and the horizon (``simulation.t_final``) come from ``cfg``;
        ``options`` sets the study's own fields (``region``, ``e0``, ``de0``, ``force``,
        ``force_amplitude``, ``plant_error``; the others keep their defaults)."""
        taken = sorted(set(options) & set(CONFIG_FIELDS))
        if taken:
            raise TypeError(f"{', '.join(taken)}: taken from the configuration, not options")
        d = cfg["disturbance"]
        ranges = {k: tuple(v) for k, v in options.items()
                  if k in ("force_amplitude", "plant_error")}
        return cls(**{**options, **ranges}, components=d["components"],
                   frequency_band=tuple(d["frequency_band"]), steps=d["steps"],
                   t_final=cfg["simulation"]["t_final"])

    def __post_init__(self):
        if self.region not in REGIONS:
            raise ValueError(f"region {self.region!r}: expected one of {REGIONS}")
        if self.force not in FAMILIES:
            raise ValueError(f"force {self.force!r}: expected one of {FAMILIES}")


@pytree_dataclass
class Draw:
    """The sampled values of one scenario (what ``scenarios.csv`` lists): e0, de0: (n,);
    force_amplitude, mass_error, coriolis_error, gravity_error: ()."""

    e0: jax.Array
    de0: jax.Array
    force_amplitude: jax.Array
    mass_error: jax.Array
    coriolis_error: jax.Array
    gravity_error: jax.Array


def _in_region(key, region, radius, n, dtype):
    if region == "box":
        return jax.random.uniform(key, (n,), dtype, -radius, radius)
    k_dir, k_r = jax.random.split(key)
    direction = jax.random.normal(k_dir, (n,), dtype)
    direction = direction / jnp.linalg.norm(direction)
    # uniform in the n-ball: radius ~ U^(1/n)
    return radius * jax.random.uniform(k_r, (), dtype) ** (1.0 / n) * direction


def draw_scenario(dist: ScenarioDistribution, system: System, seed: int, index
                  ) -> tuple[Scenario, Draw]:
    """Scenario ``index`` of the study with ``seed`` (pure; vmap it over indices)."""
    dtype = system.arm.masses.dtype
    n = system.arm.masses.shape[0]
    keys = jax.random.split(trajectory_key(seed, index), 5)
    e0 = _in_region(keys[0], dist.region, dist.e0, n, dtype)
    de0 = _in_region(keys[1], dist.region, dist.de0, n, dtype)
    lo, hi = dist.force_amplitude
    amplitude = jax.random.uniform(keys[2], (), dtype, lo, hi)
    lo, hi = dist.plant_error
    errs = jax.random.uniform(keys[3], (3,), dtype, lo, hi)
    force = sample_force(dist.force, keys[4], amplitude=amplitude, t_final=dist.t_final,
                         components=dist.components, frequency_band=dist.frequency_band,
                         steps=dist.steps, dtype=dtype)
    qd, dqd, _ = reference(system.reference, jnp.zeros((), dtype))
    scenario = Scenario(q0=qd + e0, dq0=dqd + de0,
                        errors=PlantErrors(mass=errs[0], coriolis=errs[1], gravity=errs[2]),
                        force=force)
    return scenario, Draw(e0=e0, de0=de0, force_amplitude=amplitude, mass_error=errs[0],
                          coriolis_error=errs[1], gravity_error=errs[2])
