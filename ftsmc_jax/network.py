"""Adaptive RBF network (paper Section 4, SPEC 4).

``psi_j(Z) = exp(-||Z - c_j||^2 / (2 b^2))``; the estimate of the composite disturbance is
``W^T psi(Z)``; the weights follow the sigma-modified law (22),
``W' = Gamma (psi (M0^-1 S)^T - sigma W)``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from .plant import solve_small


@pytree_dataclass
class RBFNetwork:
    """centers: (nodes,) the value c_j that every input component of centre j takes (the
    convention of Liu's RBF-control book; the paper gives no centres, SPEC 8.5);
    width, gamma, sigma: () scalars."""

    centers: jax.Array
    width: jax.Array
    gamma: jax.Array
    sigma: jax.Array


def even_centers(lo, hi, nodes, dtype=jnp.float64):
    return jnp.linspace(lo, hi, nodes, dtype=dtype)


def network_input(q, e, de, dde):
    """Paper (20): ``Z = [q, e, e', e'']`` (length 4n)."""
    return jnp.concatenate([q, e, de, dde])


def rbf_basis(net: RBFNetwork, Z):
    """(nodes,) activations. Every centre has all components equal to ``c_j``, so
    ``||Z - c_j 1||^2 = |Z|^2 - 2 c_j sum(Z) + dim c_j^2``: O(dim + nodes) instead of
    O(dim * nodes)."""
    dim = Z.shape[0]
    dist2 = Z @ Z - 2 * net.centers * jnp.sum(Z) + dim * net.centers**2
    return jnp.exp(-jnp.maximum(dist2, 0.0) / (2 * net.width**2))


def disturbance_estimate(W, psi):
    """``W^T psi``: (n,)."""
    return psi @ W


def adaptive_law(net: RBFNetwork, W, psi, S, M0):
    """Paper (22) with sigma-modification (minus sign, SPEC 8.7): (nodes, n)."""
    return net.gamma * (psi[:, None] * solve_small(M0, S)[None, :] - net.sigma * W)
