"""The comparison controller [15] of the paper: nonsingular terminal sliding mode control
(Feng, Yu, Man 2002), with a boundary layer instead of ``sign(s)`` (docs/model.md §4, §8.10).
"""
from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from .._powers import sig_pow
from .._pytree import pytree_dataclass
from ..config_keys import INTEGER, PER_JOINT, POSITIVE, ConfigError, Key, Section
from .base import Command, Controller, Measurement


@pytree_dataclass
class NTSMC(Controller):
    """Gains of the nonsingular terminal sliding mode controller.

    beta: () surface gain; p, q: () odd integers with 1 < p/q < 2 (stored as floats);
    K: (n,) switching gain, rad/s^2; boundary_layer: () width phi of ``sat(s/phi)``, which
    replaces ``sign(s)`` to avoid chattering."""

    name: ClassVar[str] = "ntsmc"

    beta: jax.Array
    p: jax.Array
    q: jax.Array
    K: jax.Array
    boundary_layer: jax.Array

    def surface(self, e, de):
        """``s = e + (1/beta) sig(e')^(p/q)``."""
        return e + sig_pow(de, self.p / self.q) / self.beta

    def kinks(self, signals):
        """The edges of the boundary layer, s = +-phi (corners of sat(s/phi)), and e' = 0, where
        sig(e')^(2 - p/q) is only Hoelder-continuous."""
        return jnp.concatenate([signals.S - self.boundary_layer,
                                signals.S + self.boundary_layer, signals.de])

    def command(self, m: Measurement, state) -> Command:
        """``tau = M0 (q_d'' - beta (q/p) sig(e')^(2 - p/q) - K sat(s/phi)) + C0 q' + G0``."""
        s = self.surface(m.e, m.de)
        sat = jnp.clip(s / self.boundary_layer, -1.0, 1.0)
        acc = m.ddq_ref - self.beta * (self.q / self.p) * sig_pow(m.de, 2 - self.p / self.q) \
            - self.K * sat
        zero = jnp.zeros_like(m.e)
        return Command(torque=m.nominal.M @ acc + m.nominal.C @ m.dq + m.nominal.G,
                       singular_torque=zero, S=s, disturbance_estimate=zero, state_rate=())


def build_ntsmc(cfg: dict, dtype) -> NTSMC:
    nt = cfg["ntsmc"]
    return NTSMC(**{k: jnp.asarray(nt[k], dtype) for k in ("beta", "p", "q", "K",
                                                           "boundary_layer")})


def _check_exponents(cfg):
    p, q = cfg["ntsmc"]["p"], cfg["ntsmc"]["q"]
    if p % 2 == 0 or q % 2 == 0 or not 1 < p / q < 2:
        raise ConfigError(f"ntsmc.p, ntsmc.q: must be odd integers with 1 < p/q < 2 "
                          f"(got p={p}, q={q})")


# The paper gives no gains (docs/model.md §8.10). These track the paper's scenario with
# e_ss ~ 2e-4 rad, settling ~1 s and a peak torque of ~15 N m: the size of the proposed law's
# torque after its first 10 ms, and under the 50 N m limit of the torque-limited runs.
NTSMC_SECTION = Section("ntsmc", (
    Key("beta", 1.0, rule=POSITIVE, help="surface gain"),
    Key("p", 5, INTEGER, minimum=1, help="odd; 1 < p/q < 2"),
    Key("q", 3, INTEGER, minimum=1, help="odd"),
    Key("K", [50.0, 50.0], PER_JOINT, rule=POSITIVE, unit="rad/s²", help="switching gain"),
    Key("boundary_layer", 0.002, rule=POSITIVE, help="width of sat(s/phi)"),
), help="the comparison controller [15] (`ntsmc`)", checks=(_check_exponents,))
