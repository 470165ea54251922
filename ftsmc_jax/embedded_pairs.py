"""The error-controlled methods: embedded pairs under one contract (docs/model.md §6).

A method is an :class:`EmbeddedPair`::

    step(rhs, t, y, h, k1) -> PairStep(y1, error, k_end, out_end, dense)
    step(rhs, t, y, h, k1, warp)     (``warpable`` pairs: a graded step, ftsmc_jax.time_warp)
    dense(y0, y1, dense, h, theta) -> y at t0 + theta h

* ``rhs(t, y) -> (dy, aux)``: the loop (in whatever coordinates the adaptive loop steps in),
  ``k1 = rhs(t, y)[0]``: the first stage, which the loop carries from the previous step
  where it can (first-same-as-last);
* ``y1``: the solution at ``t + h``; ``error``: the embedded error estimate (pytrees like
  ``y``); ``k_end, out_end = rhs(t + h, y1)``, which every method returns so that the loop can
  reuse it as the next step's first stage and the metrics have the signals at the step's end;
* ``dense``: whatever the method's interpolant needs;
* ``error_order``: the order of the error estimate plus one, the ``k`` of the PI step-size
  rule ``h * 0.9 * norm^(-0.85/k) * norm_prev^(0.2/k)`` (``adaptive.Tolerances``).

An explicit pair forms its stages' states with :func:`_stage_state` (stored once in a
study's queue). ``ftsmc_jax.adaptive`` does the rest (error norm, acceptance, step sizes,
samples, metrics, flags). Two methods:

* ``dopri5``: Dormand and Prince (1980), RK5(4)7M, explicit, with Hairer's 4th-order
  continuous extension; six evaluations of the loop per step.
* ``rodas4``: the Rosenbrock method RODAS of Hairer and Wanner (Solving ODEs II, §VI.4),
  order 4 with an embedded order 3, L-stable and stiffly accurate, with its 3rd-order dense
  output; per step, six evaluations of the loop, its Jacobian (forward mode, one pass per
  state component) and its time derivative, one LU factorisation and six solves. It needs
  the exact Jacobian: that is what forward mode gives. It is for the stiff trajectories: the
  torque-limited loop where a joint's torque is inside the limit while the other's is clipped
  has eigenvalues near -1e9 s^-1 (docs/model.md §6), where an explicit method crawls.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._fusion import materialize


class PairStep(NamedTuple):
    y1: object
    error: object
    k_end: object
    out_end: object
    dense: object


class EmbeddedPair(NamedTuple):
    name: str
    error_order: int
    step: Callable
    dense: Callable
    #: whether ``step`` takes a ``warp`` (``ftsmc_jax.time_warp``): graded steps at kinks,
    #: for the explicit pairs (a Rosenbrock method's linear solve needs the Jacobian in the
    #: step's own time, whose rate the warp sends to zero at a kink)
    warpable: bool = False


def _axpy(base, terms):
    """``base + sum_i a_i k_i`` over pytrees (terms: pairs (a_i, k_i) with a_i traced)."""
    def one(b, *ks):
        out = b
        for (a, _), k in zip(terms, ks):
            out = out + a * k
        return out
    return jax.tree_util.tree_map(one, base, *[k for _, k in terms])


def _stage_state(base, terms):
    """An explicit stage's state ``base + sum_i a_i k_i`` (:func:`_axpy`), stored once
    (``_fusion.materialize``) for the kernels that read it; the values are the same.

    A stage's state is a chain of cheap multiply-adds over the stages before it, so XLA's
    fusion copies it into each kernel of the right-hand side that reads it, and the last
    stage's (the step's solution) into the error norm, the metrics and the carry as well.
    Stored, a study's queue of dopri5 lanes (which traces with values stored) runs ~1.08x
    faster per attempt (BENCHMARKS.md, optimisation log 42); elsewhere this is the sum."""
    return jax.tree_util.tree_map(materialize, _axpy(base, terms))


def _zeros_like(tree):
    return jax.tree_util.tree_map(jnp.zeros_like, tree)


# ------------------------------------------------------------------ Dormand-Prince 5(4)
# Dormand and Prince (1980), RK5(4)7M; b of order 5 (FSAL: the 7th stage is f(t + h, y1)).
_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = ((),
      (1 / 5,),
      (3 / 40, 9 / 40),
      (44 / 45, -56 / 15, 32 / 9),
      (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
      (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
      (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84))
# b (order 5) minus b* (order 4): the error estimate's weights
_E = (71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40)
# Hairer's continuous extension of order 4 (dopri5.f, CONTD5)
_D = (-12715105075 / 11282082432, 0.0, 87487479700 / 32700410799,
      -10690763975 / 1880347072, 701980252875 / 199316789632, -1453857185 / 822651844,
      69997945 / 29380423)


def dopri5_step(rhs, t, y, h, k1, warp=None) -> PairStep:
    """One Dormand–Prince step from ``(t, y)`` with first stage ``k1 = rhs(t, y)[0]``; its
    ``dense`` is the seven stages. With a ``warp`` (``ftsmc_jax.time_warp.TimeWarp``) the step
    is taken in ``u`` in [0, 1], at the time ``t + h P(u)``: stage ``i`` at ``t + h P(c_i)``, its
    derivative weighted by ``P'(c_i)`` (``dense`` then holds the weighted stages, in ``u``);
    ``k_end`` stays ``rhs(t + h, y1)[0]``, the next step's first stage."""
    def weigh(u, k):
        if warp is None:
            return k
        rate = warp.rate(u)
        return jax.tree_util.tree_map(lambda v: rate * v, k)

    def place(u):
        return u if warp is None else warp.at(u)

    ks = [weigh(0.0, k1)]
    y1 = out1 = k_end = None
    for i in range(1, 7):
        yi = _stage_state(y, [(h * a, ks[j]) for j, a in enumerate(_A[i]) if a != 0.0])
        ki, out = rhs(t + place(_C[i]) * h, yi)
        ks.append(weigh(_C[i], ki))
        if i == 6:
            y1, out1, k_end = yi, out, ki
    error = _axpy(_zeros_like(y), [(h * e, ks[j]) for j, e in enumerate(_E) if e != 0.0])
    return PairStep(y1, error, k_end, out1, ks)


def dopri5_dense(y0, y1, ks, h, theta):
    """The 4th-order interpolant of a Dormand–Prince step at ``t0 + theta h`` (of a warped
    step: at ``u = theta``, with ``dense`` its weighted stages)."""
    d = _axpy(_zeros_like(y0), [(h * c, ks[j]) for j, c in enumerate(_D) if c != 0.0])

    def one(a, b, k1, k7, dd):
        r2 = b - a
        r3 = h * k1 - r2
        r4 = r2 - h * k7 - r3
        return a + theta * (r2 + (1 - theta) * (r3 + theta * (r4 + (1 - theta) * dd)))
    return jax.tree_util.tree_map(one, y0, y1, ks[0], ks[6], d)


DOPRI5 = EmbeddedPair("dopri5", 5, dopri5_step, dopri5_dense, warpable=True)


# ------------------------------------------------------------------------------ RODAS
# Hairer and Wanner, Solving ODEs II (1996), §VI.4, RODAS (coefficient set 1), in the form
#     (I / (gamma h) - J) k_i = f(t + c_i h, y + sum_j a_ij k_j) + sum_j (C_ij / h) k_j
#                               + d_i h f_t(t, y),
# stage 5's argument is the embedded (order 3) solution, y1 = it + k_6, and k_6 is the error
# estimate (stiffly accurate: the last two stages are evaluated at t + h).
_R_GAMMA = 0.25
_R_C = (0.0, 0.386, 0.21, 0.63, 1.0, 1.0)
_R_D = (0.25, -0.1043, 0.1035, -0.0362, 0.0, 0.0)
_R_A = ((),
        (1.544,),
        (0.9466785280815826, 0.2557011698983284),
        (3.314825187068521, 2.896124015972201, 0.9986419139977817),
        (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950))
_R_CC = ((),
         (-5.6688,),
         (-2.430093356833875, -0.2063599157091915),
         (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
         (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160),
         (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
          -6.058818238834054))
# the dense output's two combinations of k_1..k_5
_R_H = ((10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
         1.025137723295662),
        (-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
         -6.594389125716872))


def _lower_rows(rows, width):
    """A ragged lower-triangular tableau as a ``(len(rows), width)`` table, zeros above."""
    table = np.zeros((len(rows), width))
    for i, row in enumerate(rows):
        table[i, :len(row)] = row
    return table


_R_A_TABLE = _lower_rows(_R_A + ((),), 6)     # row 5 unused: stage 5 adds k_5 to stage 4's
_R_CC_TABLE = _lower_rows(_R_CC, 6)


def rodas4_step(rhs, t, y, h, k1) -> PairStep:
    """One RODAS step from ``(t, y)`` with ``k1 = rhs(t, y)[0]``, on the flattened state;
    its ``dense`` is the interpolant's two combinations of the stages.

    Stages 2-6 are one loop over the tableau's rows, so the loop is traced and compiled once
    for them rather than five times: the pair's program compiles in 15-35 % less time and
    runs 14-16 % faster at 4 and 64 lanes (BENCHMARKS.md, optimisation log 29). A row's sums
    run over every earlier stage slot; the slots not yet computed hold zeros, and their
    coefficients are zero."""
    flat, unravel = ravel_pytree(y)

    def f(s, v):
        return ravel_pytree(rhs(s, unravel(v))[0])[0]

    jac = jax.jacfwd(lambda v: f(t, v))(flat)
    f_t = jax.jvp(lambda s: f(s, flat), (t,), (jnp.ones_like(t),))[1]
    eye = jnp.eye(flat.size, dtype=flat.dtype)
    lu = jax.scipy.linalg.lu_factor(eye / (_R_GAMMA * h) - jac)
    dtype = flat.dtype
    a_table, cc_table = jnp.asarray(_R_A_TABLE, dtype), jnp.asarray(_R_CC_TABLE, dtype)
    c_row, d_row = jnp.asarray(_R_C, dtype), jnp.asarray(_R_D, dtype)
    k_first = jax.scipy.linalg.lu_solve(lu, ravel_pytree(k1)[0] + (_R_D[0] * h) * f_t)
    ks = jnp.zeros((6, flat.size), dtype).at[0].set(k_first)

    def stage(i, carry):
        ks, u = carry
        # stages 1-4 from y; stage 5's argument is the embedded solution, y + ... + k_5
        combined = sum(a_table[i, j] * ks[j] for j in range(5))
        u = jnp.where(i < 5, flat + combined, u + ks[4])
        b = f(t + c_row[i] * h, u) + sum((cc_table[i, j] / h) * ks[j] for j in range(5))
        b = jnp.where(d_row[i] != 0, b + (d_row[i] * h) * f_t, b)
        return ks.at[i].set(jax.scipy.linalg.lu_solve(lu, b)), u

    ks, u = jax.lax.fori_loop(1, 6, stage, (ks, flat))
    y1 = unravel(u + ks[5])
    k_end, out_end = rhs(t + h, y1)
    dense = tuple(unravel(sum(c * ks[j] for j, c in enumerate(row))) for row in _R_H)
    return PairStep(y1, unravel(ks[5]), k_end, out_end, dense)


def rodas4_dense(y0, y1, dense, h, theta):
    """RODAS's 3rd-order interpolant at ``t0 + theta h``."""
    def one(a, b, d1, d2):
        return (1 - theta) * a + theta * (b + (1 - theta) * (d1 + theta * d2))
    return jax.tree_util.tree_map(one, y0, y1, *dense)


RODAS4 = EmbeddedPair("rodas4", 4, rodas4_step, rodas4_dense)

#: the methods by their configuration name (``simulation.method``)
PAIRS = {p.name: p for p in (DOPRI5, RODAS4)}
