"""Rigid planar serial arm: M(q) q'' + C(q, q') q' + G(q) = tau - J(q)^T f  (paper (1);
docs/model.md §1).

Two implementations of the same model:

* :func:`two_link_terms` — the paper's closed form for two links (Section 5), with the
  repaired ``G1 = (m1 lc1 + m2 l1) g cos q1 + ...`` (the paper prints ``m1 lc2``);
* :func:`chain_terms` — any number of links, with ``M`` from the kinetic energy, ``C`` from
  the Christoffel symbols of ``M`` and ``G`` from the potential energy, all by JAX autodiff.

Angles are measured from the horizontal (link ``i``'s absolute angle is ``q_1 + ... + q_i``)
and gravity acts along ``-y``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ._fastmath import sincos
from ._fusion import materialize, storing
from ._pytree import pytree_dataclass


@pytree_dataclass
class Arm:
    """Physical parameters of a planar chain of ``n`` links.

    masses: (n,) kg; lengths: (n,) m; com: (n,) m, joint-to-centre-of-mass distances;
    inertias: (n,) kg m^2 about each centre of mass; gravity: () m/s^2.
    """

    masses: jax.Array
    lengths: jax.Array
    com: jax.Array
    inertias: jax.Array
    gravity: jax.Array


@pytree_dataclass
class ArmTerms:
    """The matrices of the equation of motion at one state.

    M: (n, n) inertia; C: (n, n) Coriolis/centripetal matrix (C q' is the force);
    G: (n,) gravity torque; J: (2, n) end-effector position Jacobian.
    """

    M: jax.Array
    C: jax.Array
    G: jax.Array
    J: jax.Array


def paper_arm(dtype=jnp.float64) -> Arm:
    """The paper's two-link arm: m = (2, 0.85) kg, l = (0.35, 0.31) m, lc = l/2, I = m l^2/4."""
    m = jnp.asarray([2.0, 0.85], dtype)
    l = jnp.asarray([0.35, 0.31], dtype)
    return Arm(masses=m, lengths=l, com=l / 2, inertias=0.25 * m * l**2,
               gravity=jnp.asarray(9.81, dtype))


# --------------------------------------------------------------------------- closed form
def two_link_terms(arm: Arm, q, dq) -> ArmTerms:
    """Closed-form M, C, G, J of the two-link arm (paper Section 5; docs/model.md §1)."""
    m1, m2 = arm.masses[0], arm.masses[1]
    l1, l2 = arm.lengths[0], arm.lengths[1]
    lc1, lc2 = arm.com[0], arm.com[1]
    i1, i2 = arm.inertias[0], arm.inertias[1]
    g = arm.gravity
    if storing():
        # The batched loops (the fixed grid, a study's lane queue): the vectorised polynomial
        # sincos (XLA's own sine is a scalar libm call per lane), both angles in one pass,
        # q1 + q2 by angle addition, each value stored once (``_fusion``): M, C, G and J
        # read them from several fusions, which would otherwise each recompute the
        # polynomial (BENCHMARKS.md, optimisation log entries 21 and 31).
        sc = materialize(jnp.stack(sincos(q)))
        s1, s2, c1, c2 = sc[0, 0], sc[0, 1], sc[1, 0], sc[1, 1]
        s12 = materialize(s1 * c2 + c1 * s2)
        c12 = materialize(c1 * c2 - s1 * s2)
    else:
        c1, s1 = jnp.cos(q[0]), jnp.sin(q[0])
        c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
        c12, s12 = jnp.cos(q[0] + q[1]), jnp.sin(q[0] + q[1])

    m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    m22 = m2 * lc2**2 + i2
    M = jnp.stack([jnp.stack([m11, m12]), jnp.stack([m12, m22])])

    h = m2 * l1 * lc2 * s2
    C = jnp.stack([jnp.stack([-h * dq[1], -h * (dq[0] + dq[1])]),
                   jnp.stack([h * dq[0], jnp.zeros_like(h)])])

    G = jnp.stack([(m1 * lc1 + m2 * l1) * g * c1 + m2 * lc2 * g * c12, m2 * lc2 * g * c12])

    J = jnp.stack([jnp.stack([-l1 * s1 - l2 * s12, -l2 * s12]),
                   jnp.stack([l1 * c1 + l2 * c12, l2 * c12])])
    return ArmTerms(M=materialize(M), C=materialize(C), G=materialize(G), J=materialize(J))


# --------------------------------------------------------------------------- autodiff chain
def _absolute_angles(q):
    return jnp.cumsum(q)


def _joint_positions(arm: Arm, q):
    """(n, 2) positions of the far end of each link."""
    phi = _absolute_angles(q)
    steps = arm.lengths[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)
    return jnp.cumsum(steps, axis=0)


def _com_positions(arm: Arm, q):
    """(n, 2) positions of each link's centre of mass."""
    phi = _absolute_angles(q)
    ends = _joint_positions(arm, q)
    starts = jnp.concatenate([jnp.zeros_like(ends[:1]), ends[:-1]], axis=0)
    return starts + arm.com[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], axis=-1)


def tip_position(arm: Arm, q):
    """(2,) end-effector position."""
    return _joint_positions(arm, q)[-1]


def chain_mass_matrix(arm: Arm, q):
    """M(q) from the kinetic energy T = sum_i m_i |v_ci|^2 / 2 + I_i phi_i'^2 / 2."""
    jc = jax.jacfwd(lambda x: _com_positions(arm, x))(q)  # (n, 2, n)
    jphi = jnp.tril(jnp.ones((q.shape[0], q.shape[0]), q.dtype))  # d phi_i / d q_j
    translational = jnp.einsum("i,iaj,iak->jk", arm.masses, jc, jc)
    rotational = jnp.einsum("i,ij,ik->jk", arm.inertias, jphi, jphi)
    return translational + rotational


def potential_energy(arm: Arm, q):
    """Gravitational potential sum_i m_i g y_ci."""
    return jnp.sum(arm.masses * arm.gravity * _com_positions(arm, q)[:, 1])


def chain_terms(arm: Arm, q, dq) -> ArmTerms:
    """M, C, G, J of an n-link chain by autodiff of its Lagrangian.

    C uses the Christoffel symbols of the first kind,
    ``C_kj = sum_i (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) q'_i / 2``, the choice that makes
    ``M' - 2C`` skew-symmetric.
    """
    M = chain_mass_matrix(arm, q)
    dM = jax.jacfwd(lambda x: chain_mass_matrix(arm, x))(q)  # dM[k, j, i] = dM_kj / dq_i
    christoffel = 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 1, 0)))
    C = jnp.einsum("kji,i->kj", christoffel, dq)
    G = jax.grad(lambda x: potential_energy(arm, x))(q)
    J = jax.jacfwd(lambda x: tip_position(arm, x))(q)
    return ArmTerms(M=M, C=C, G=G, J=J)


def arm_terms(arm: Arm, q, dq, dynamics: str) -> ArmTerms:
    """Dispatch on the static choice ``dynamics`` ("closed-form" or "autodiff")."""
    if dynamics == "closed-form":
        return two_link_terms(arm, q, dq)
    return chain_terms(arm, q, dq)


def total_energy(arm: Arm, q, dq):
    """Kinetic plus potential energy, for conservation checks."""
    return 0.5 * dq @ chain_mass_matrix(arm, q) @ dq + potential_energy(arm, q)
