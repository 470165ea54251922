"""Control laws (SPEC 4): the paper's FTSMC with RBF compensation, FTSMC alone, and the
comparison nonsingular terminal sliding mode controller (Feng, Yu, Man 2002)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._powers import sig_pow
from ._pytree import pytree_dataclass
from .arm import ArmTerms

KINDS = ("ftsmc-rbf", "ftsmc", "ntsmc")


@pytree_dataclass
class NTSMCGains:
    """Gains of the nonsingular terminal sliding mode controller.

    beta: () surface gain; p, q: () odd integers with 1 < p/q < 2 (stored as floats);
    K: (n,) switching gain, rad/s^2; boundary_layer: () width phi of ``sat(s/phi)``, which
    replaces ``sign(s)`` to avoid chattering."""

    beta: jax.Array
    p: jax.Array
    q: jax.Array
    K: jax.Array
    boundary_layer: jax.Array


def fixed_time_torque(nominal: ArmTerms, dq, ddq_ref, v, disturbance_compensation):
    """Paper (11) / (20): ``tau = M0 (v + q_d'') + C0 q' + G0 - w_hat``.

    (11) prints ``k3, k4`` in the reaching terms; they are ``k4, k5`` (SPEC 8.6), which is what
    ``v`` (from :func:`ftsmc_jax.surface.commanded_error_acceleration`) contains.
    """
    return nominal.M @ (v + ddq_ref) + nominal.C @ dq + nominal.G - disturbance_compensation


def ntsmc_surface(g: NTSMCGains, e, de):
    """``s = e + (1/beta) sig(e')^(p/q)``."""
    return e + sig_pow(de, g.p / g.q) / g.beta


def ntsmc_torque(g: NTSMCGains, nominal: ArmTerms, e, de, dq, ddq_ref):
    """``tau = M0 (q_d'' - beta (q/p) sig(e')^(2 - p/q) - K sat(s/phi)) + C0 q' + G0``."""
    s = ntsmc_surface(g, e, de)
    sat = jnp.clip(s / g.boundary_layer, -1.0, 1.0)
    acc = ddq_ref - g.beta * (g.q / g.p) * sig_pow(de, 2 - g.p / g.q) - g.K * sat
    return nominal.M @ acc + nominal.C @ dq + nominal.G, s
