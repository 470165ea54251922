"""True plant with fractional model errors and the composite disturbance (paper (2)-(3);
docs/model.md §2).

The true arm is ``M = (1 + dM) M0``, ``C = (1 + dC) C0``, ``G = (1 + dG) G0``. Written in
nominal terms, ``M0 q'' + C0 q' + G0 = tau + w``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass
from .arm import ArmTerms


@pytree_dataclass
class PlantErrors:
    """Fractional model errors of the true plant; all () scalars (paper: 0.2 each)."""

    mass: jax.Array
    coriolis: jax.Array
    gravity: jax.Array


def true_acceleration(nominal: ArmTerms, errors: PlantErrors, dq, tau, force):
    """q'' of the true arm, paper (1): ``M q'' = tau - J^T f - C q' - G``."""
    rhs = (tau - nominal.J.T @ force - (1 + errors.coriolis) * (nominal.C @ dq)
           - (1 + errors.gravity) * nominal.G)
    return solve_small(nominal.M, rhs) / (1 + errors.mass)


def composite_disturbance(nominal: ArmTerms, errors: PlantErrors, dq, ddq, force):
    """The composite disturbance ``w = -J^T f - dM M0 q'' - dC C0 q' - dG G0``, paper (3)."""
    return (-nominal.J.T @ force - errors.mass * (nominal.M @ ddq)
            - errors.coriolis * (nominal.C @ dq) - errors.gravity * nominal.G)


def solve_small(M, b):
    """Solve ``M x = b`` for a symmetric positive definite M, ``b`` a vector or a matrix (one
    column per right-hand side); closed form for 2 x 2. Under ``vmap`` a generic
    ``jnp.linalg.solve`` of a 2 x 2 is a batched LU factorisation, one small matrix at a time:
    in the torque-limited surface chart it made the whole loop ~3x slower."""
    if M.shape == (2, 2):
        det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
        return jnp.stack([M[1, 1] * b[0] - M[0, 1] * b[1],
                          M[0, 0] * b[1] - M[1, 0] * b[0]]) / det
    return jnp.linalg.solve(M, b)
