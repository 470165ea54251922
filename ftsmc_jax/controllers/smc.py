"""Conventional sliding-mode control with a linear surface and a boundary layer (Slotine and
Li, *Applied Nonlinear Control*, 1991, Ch. 7): the textbook baseline that the fixed-time law
improves on. Its surface is linear, so it reaches in finite time but converges only
exponentially on it (no fixed-time bound), and it has no singular term (no surface chart).

    s   = e' + c e
    tau = M0 (q_d'' - c e' - K sat(s / phi)) + C0 q' + G0

Written only through the controller seam (``ftsmc_jax.controllers.base``); see
docs/extending.md, which walks through this module.
"""
from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..config_keys import PER_JOINT, POSITIVE, Key, Section
from .base import Command, Controller, Measurement


@pytree_dataclass
class BoundaryLayerSMC(Controller):
    """c: (n,) slope of the surface, 1/s; K: (n,) switching gain, rad/s^2; boundary_layer: ()
    width phi of ``sat(s/phi)``, rad/s (``sign(s)`` inside it would chatter)."""

    name: ClassVar[str] = "smc"

    c: jax.Array
    K: jax.Array
    boundary_layer: jax.Array

    def surface(self, e, de):
        """``s = e' + c e``."""
        return de + self.c * e

    def kinks(self, signals):
        """The edges of the boundary layer, s = +-phi, where sat(s/phi) has a corner."""
        return jnp.concatenate([signals.S - self.boundary_layer, signals.S + self.boundary_layer])

    def command(self, m: Measurement, state) -> Command:
        """``tau = M0 (q_d'' - c e' - K sat(s/phi)) + C0 q' + G0``: on the nominal plant
        ``s' = -K sat(s/phi)``, so ``s`` reaches the layer in at most ``|s(0)| / K``."""
        s = self.surface(m.e, m.de)
        sat = jnp.clip(s / self.boundary_layer, -1.0, 1.0)
        acc = m.ddq_ref - self.c * m.de - self.K * sat
        zero = jnp.zeros_like(m.e)
        return Command(torque=m.nominal.M @ acc + m.nominal.C @ m.dq + m.nominal.G,
                       singular_torque=zero, S=s, disturbance_estimate=zero, state_rate=())


def build_smc(cfg: dict, dtype) -> BoundaryLayerSMC:
    c = cfg["smc"]
    return BoundaryLayerSMC(c=jnp.asarray(c["c"], dtype), K=jnp.asarray(c["K"], dtype),
                            boundary_layer=jnp.asarray(c["boundary_layer"], dtype))


SMC_SECTION = Section("smc", (
    Key("c", 10.0, PER_JOINT, POSITIVE, unit="1/s", help="surface slope"),
    Key("K", 50.0, PER_JOINT, POSITIVE, unit="rad/s²", help="switching gain"),
    Key("boundary_layer", 0.01, rule=POSITIVE, unit="rad/s", help="width of sat(s/phi)"),
), help="conventional sliding-mode control with a boundary layer (`smc`)")
