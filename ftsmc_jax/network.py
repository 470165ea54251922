"""Adaptive RBF network (paper Section 4; docs/model.md §4).

``psi_j(Z) = exp(-||Z - c_j||^2 / (2 b^2))``; the estimate of the composite disturbance is
``W^T psi(Z)``; the weights follow the sigma-modified law (22),
``W' = Gamma (psi (M0^-1 S)^T - sigma W)``.

The weights are stored transposed, as ``Wt = W^T`` of shape (n, nodes): under ``vmap`` the
batch comes first, and keeping the 16 nodes (not the 2 joints) innermost lets XLA vectorise
the weight arithmetic (measured in BENCHMARKS.md).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from .plant import solve_small


@pytree_dataclass
class RBFNetwork:
    """centers: (nodes,) the value c_j that every input component of centre j takes (the
    convention of Liu's RBF-control book; the paper gives no centres, docs/model.md §8.5);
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


def disturbance_estimate(Wt, psi):
    """``W^T psi`` from the transposed weights ``Wt`` (n, nodes): (n,)."""
    return Wt @ psi


def adaptive_law(net: RBFNetwork, Wt, psi, S, M0):
    """Paper (22) with sigma-modification (minus sign, docs/model.md §8.7), for the transposed
    weights: ``Wt' = Gamma ((M0^-1 S) psi^T - sigma Wt)``, (n, nodes)."""
    return net.gamma * (solve_small(M0, S)[:, None] * psi[None, :] - net.sigma * Wt)
