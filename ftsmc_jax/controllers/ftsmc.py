"""The paper's fixed-time sliding-mode controller, alone (``ftsmc``) and with the adaptive
RBF compensation of Section 4 (``ftsmc-rbf``): surface (8), reaching law (9), commanded error
acceleration (10), torque (11)/(20), adaptive law (22) (docs/model.md §4).
"""
from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp

from .._machine import check_lanes_fit
from .._powers import sig_pow
from .._pytree import pytree_dataclass
from ..arm import ArmTerms
from ..config_keys import CHOICE, INTEGER, LIST, NONNEGATIVE, POSITIVE, ConfigError, Key, Section
from ..network import (RBFNetwork, adaptive_law, disturbance_estimate, even_centers,
                       network_input, rbf_basis)
from ..surface import (Gains, regular_error_acceleration, singular_error_acceleration,
                       sliding_surface)
from .base import Command, Controller, Measurement

GAIN_NAMES = ("k1", "k2", "k3", "k4", "k5", "alpha1", "beta1", "alpha2", "beta2")


def fixed_time_torque(nominal: ArmTerms, dq, ddq_ref, v, disturbance_compensation):
    """Paper (11) / (20): ``tau = M0 (v + q_d'') + C0 q' + G0 - w_hat``.

    (11) prints ``k3, k4`` in the reaching terms; they are ``k4, k5`` (docs/model.md §8.6),
    which is what ``v`` (from :func:`ftsmc_jax.surface.commanded_error_acceleration`)
    contains.
    """
    return nominal.M @ (v + ddq_ref) + nominal.C @ dq + nominal.G - disturbance_compensation


def _fixed_time_parts(g: Gains, m: Measurement):
    """S (8) and the commanded error acceleration (10) split into its regular part and its
    singular part ``-k2 a1 |e|^(a1-1) e'``. The two stay separate all the way to q'' so that
    the surface chart cancels the singular one exactly (in value and in derivatives: never as
    a difference of two huge numbers)."""
    S = sliding_surface(g, m.e, m.de)
    return S, regular_error_acceleration(g, m.e, m.de, S), singular_error_acceleration(g, m.e,
                                                                                     m.de)


@pytree_dataclass
class FTSMC(Controller):
    """The fixed-time sliding-mode law (8)-(11) without compensation. gains: :class:`Gains`."""

    name: ClassVar[str] = "ftsmc"
    uses_surface_chart: ClassVar[bool] = True
    obeys_reaching_law: ClassVar[bool] = True
    has_fixed_time_gains: ClassVar[bool] = True
    # graded steps at S = 0 and e = 0 make the error there follow the tolerance
    # (docs/model.md §6, "Graded steps at kinks")
    grades_kinks: ClassVar[bool] = True

    gains: Gains

    def command(self, m: Measurement, state) -> Command:
        S, v_regular, v_singular = _fixed_time_parts(self.gains, m)
        zero = jnp.zeros_like(m.e)
        return Command(torque=fixed_time_torque(m.nominal, m.dq, m.ddq_ref, v_regular, zero),
                       singular_torque=m.nominal.M @ v_singular, S=S,
                       disturbance_estimate=zero, state_rate=())

    def kinks(self, signals):
        """S and e: sig(S)^a2 of (9) and sig(e)^a1 of (8) are only Hoelder-continuous where
        a component crosses zero."""
        return jnp.concatenate([signals.S, signals.e])

    def chart_potential(self, e):
        """``k2 sig(e)^a1``: its time derivative is minus the singular part of (10)."""
        return self.gains.k2 * sig_pow(e, self.gains.alpha1)


@pytree_dataclass
class RBFState:
    """z: (n,) velocity-filter state (its rate is the filtered estimate of q''); W: (n, nodes)
    network weights, stored transposed (the paper's W is nodes x n; see ``network``)."""

    z: jax.Array
    W: jax.Array


@pytree_dataclass(static=("acceleration",))
class FTSMCRBF(FTSMC):
    """The proposed law: (11)/(20) with the network's estimate ``W^T psi`` of the composite
    disturbance, adapted by (22). gains: :class:`Gains`; network: RBF settings;
    filter_time_constant: () s, of the first-order filter whose rate estimates q'' (the
    network input needs e'', which is not measured: docs/model.md §8.8). Static:
    acceleration: ``"filtered"`` (default) or ``"commanded"`` (feed the network v of (10))."""

    name: ClassVar[str] = "ftsmc-rbf"

    network: RBFNetwork
    filter_time_constant: jax.Array
    acceleration: str = "filtered"

    def init_state(self, q0, dq0):
        """W(0) = 0, and the filter starts at the measured velocity (z(0) = q'(0))."""
        nodes = self.network.centers.shape[0]
        return RBFState(z=dq0, W=jnp.zeros((q0.shape[0], nodes), q0.dtype))

    def command(self, m: Measurement, state: RBFState) -> Command:
        S, v_regular, v_singular = _fixed_time_parts(self.gains, m)
        filtered_acc = (m.dq - state.z) / self.filter_time_constant
        v = v_regular + v_singular
        dde = filtered_acc - m.ddq_ref if self.acceleration == "filtered" else v
        psi = rbf_basis(self.network, network_input(m.q, m.e, m.de, dde))
        w_hat = disturbance_estimate(state.W, psi)
        dW = adaptive_law(self.network, state.W, psi, S, m.nominal.M)
        return Command(torque=fixed_time_torque(m.nominal, m.dq, m.ddq_ref, v_regular, w_hat),
                       singular_torque=m.nominal.M @ v_singular, S=S,
                       disturbance_estimate=w_hat, state_rate=RBFState(z=filtered_acc, W=dW))


# ----------------------------------------------------------------------------- configuration
def gains_from_config(cfg: dict, dtype) -> Gains:
    """The :class:`Gains` of ``[controller]`` (the paper's gains unless overridden)."""
    c = cfg["controller"]
    return Gains(**{k: jnp.asarray(c[k], dtype) for k in GAIN_NAMES})


def build_ftsmc(cfg: dict, dtype) -> FTSMC:
    return FTSMC(gains=gains_from_config(cfg, dtype))


def build_ftsmc_rbf(cfg: dict, dtype) -> FTSMCRBF:
    rbf = cfg["rbf"]
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return FTSMCRBF(gains=gains_from_config(cfg, dtype),
                    network=RBFNetwork(centers=even_centers(*rbf["centers"], rbf["nodes"], dtype),
                                       width=a(rbf["width"]), gamma=a(rbf["gamma"]),
                                       sigma=a(rbf["sigma"])),
                    filter_time_constant=a(rbf["filter_time_constant"]),
                    acceleration=rbf["acceleration"])


def _check_centers(cfg):
    lo, hi = cfg["rbf"]["centers"]
    if not lo < hi:
        raise ConfigError(f"rbf.centers: must be [lo, hi] with lo < hi (got {[lo, hi]!r})")


def _check_nodes(cfg):
    """One trajectory's weights ``Wt`` (n x nodes), times the copies its loop holds, must fit
    in memory (checked only for the law that has the network)."""
    if cfg["controller"]["kind"] != FTSMCRBF.name:
        return
    width = jnp.dtype(cfg["simulation"]["precision"]).itemsize
    weights = len(cfg["arm"]["masses"]) * cfg["rbf"]["nodes"] * width
    check_lanes_fit(1, weights, cfg["simulation"]["method"], "rbf.nodes")


RBF_SECTION = Section("rbf", (
    Key("nodes", 16, INTEGER, minimum=1, help="number of RBF nodes"),
    Key("width", 1.5, rule=POSITIVE, help="basis width b"),
    Key("centers", [-1.5, 1.5], LIST, help="centres evenly spaced on [lo, hi] in every input "
        "(docs/model.md §8.5)"),
    Key("gamma", 10.0, rule=POSITIVE, help="adaptation gain of (22)"),
    Key("sigma", 0.05, rule=NONNEGATIVE, help="leakage of (22) (docs/model.md §8.7)"),
    Key("acceleration", "filtered", CHOICE, choices=("filtered", "commanded"),
        help="the e'' fed to the network"),
    Key("filter_time_constant", 1e-3, rule=POSITIVE, unit="s",
        help="velocity filter that estimates q''"),
), help="the network of the proposed law (`ftsmc-rbf`)",
    checks=(_check_centers, _check_nodes))
