"""A floor under the tracking cost that no controller can beat under a torque limit.

With ``|tau_j| <= tau_max`` the true two-link arm's joint accelerations are bounded, and so
is how fast *any* controller can shrink the tracking error. The bound holds for every
admissible torque and every arm configuration:
``q'' = M0(q)^-1 (tau - J^T f - (1 + dC) C0 q' - (1 + dG) G0) / (1 + dM)`` (docs/model.md
§2), so

    |q_i''| <= sum_j P_ij (tau_max + |J^T f|_j + (1 + dC) |C0 q'|_j + (1 + dG) |G0|_j) / (1 + dM)

with ``P_ij = max_q |M0(q)^-1|_ij``. The Coriolis term needs a bound on the joint rates,
``V_i(t) = |q_i'(0)| + int_0^t A_i``, which grows with the acceleration bound itself (the
pair blows up in finite time, after which the bound says nothing): they are integrated
together on the safe side (right-end rule for bounds that grow). The error obeys
``|e_i''| <= A_i(t) + max |q_d''|``, so ``e_i(t)`` lies within ``D_i(t) = int_0^t (t - s)
A_i(s) ds`` of its drift ``e_i(0) + e_i'(0) t``, and

    ISE_i >= int_0^T max(0, |e_i(0) + e_i'(0) t| - D_i(t))^2 dt.

This is rigorous (up to quadrature error of order dt^2) but loose: it lets the error arrive
at zero at full speed, as if it did not have to stop there, and it bounds the joints
separately. ``ftsmc tune`` reports it beside the held-out cost: no gains, of this or any
controller, can cut the cost below it.
"""
from __future__ import annotations

import numpy as np

#: safety margin on the grid maximum of |M0^-1| over the configuration
_MARGIN = 1.001


def _inverse_mass_bounds(masses, lengths, com, inertias):
    """``P_ij = max over q2 of |M0(q2)^-1|_ij`` (2 x 2) for the two-link arm (docs/model.md
    §1)."""
    m1, m2 = masses
    l1, _ = lengths
    lc1, lc2 = com
    i1, i2 = inertias
    c2 = np.cos(np.linspace(0.0, np.pi, 20001))
    m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
    m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
    m22 = np.full_like(c2, m2 * lc2**2 + i2)
    det = m11 * m22 - m12**2
    inv = np.stack([np.stack([m22, -m12]), np.stack([-m12, m11])]) / det
    return _MARGIN * np.abs(inv).max(axis=-1)


def error_acceleration_bound(arm, dq0, errors, force_bound, ddqd_max, torque_limit,
                             t_final, dt=1e-5):
    """``(t, A)``: a grid over ``[0, t_final]`` and the bound ``A (len(t), B, 2)`` on
    ``|e''|`` for any controller (``inf`` once the rate bound has blown up).

    arm: dict with masses, lengths, com, inertias (each (2,)) and gravity; dq0: (B, 2)
    initial joint rates; errors: (B, 3) fractional model errors (mass, Coriolis, gravity);
    force_bound: (B,) bound on ``||f(t)||`` (N); ddqd_max: (2,) bound on ``|q_d''|``."""
    errors = np.asarray(errors, float)
    m1, m2 = arm["masses"]
    l1, l2 = arm["lengths"]
    lc1, lc2 = arm["com"]
    g = arm["gravity"]
    P = _inverse_mass_bounds(arm["masses"], arm["lengths"], arm["com"], arm["inertias"])
    h = m2 * l1 * lc2                                 # max |h(q2)|, h = m2 l1 lc2 sin q2
    gravity = np.array([(m1 * lc1 + m2 * l1) * g + m2 * lc2 * g, m2 * lc2 * g])
    jtf = np.asarray(force_bound, float)[:, None] * np.array([l1 + l2, l2])  # row norms of J^T
    dM, dC, dG = errors[:, 0:1], errors[:, 1:2], errors[:, 2:3]
    fixed = torque_limit + jtf + (1 + dG) * gravity    # (B, 2): all but the Coriolis term

    def accel_bound(V):                               # (B, 2) bound on |q''| at rates <= V
        coriolis = h * np.stack([2 * V[:, 0] * V[:, 1] + V[:, 1]**2, V[:, 0]**2], axis=1)
        return ((fixed + (1 + dC) * coriolis) @ P.T) / (1 + dM)

    n = int(np.ceil(t_final / dt))
    V = np.abs(np.asarray(dq0, float))
    bounds = np.full((n + 1,) + V.shape, np.inf)
    bounds[0] = accel_bound(V)
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, n + 1):
            V_next = V + dt * accel_bound(V)
            for _ in range(3):                        # right end: V' = A(V) grows
                V_next = V + dt * accel_bound(V_next)
            V = V_next
            bounds[k] = accel_bound(V)
            if not np.all(np.isfinite(bounds[k])) or np.all(bounds[k] > 1e12):
                break                                 # blown up: the rest stays inf
    bounds[~np.isfinite(bounds)] = np.inf
    return t_final / n * np.arange(n + 1), bounds + np.asarray(ddqd_max, float)


def pointwise_floor(e0, de0, t, A):
    """Rigorous floor of each lane's ISE over the grid ``t``: ``int max(0, |e0 + de0 t| -
    D(t))^2 dt`` with ``D = int_0^t (t - s) A(s) ds`` (right-end rule: an over-estimate of D
    for a growing A). e0, de0: (B, 2); A: (len(t), B, 2). Returns (B, 2)."""
    dt = t[1] - t[0]
    with np.errstate(over="ignore", invalid="ignore"):
        W = np.cumsum(A[1:] * dt, axis=0)             # bound on the change of e'
        D = np.concatenate([np.zeros_like(A[:1]), np.cumsum(W * dt, axis=0)])
        drift = np.abs(e0[None] + de0[None] * t[:, None, None])
        gap = np.maximum(0.0, drift - D)              # 0 where D = inf
    return np.trapezoid(gap**2, t, axis=0)


def scenario_bounds(system, scenarios, t_final):
    """Everything the floor needs from a stacked batch of ``Scenario`` on ``system`` (two
    links, the paper-style reference): ``(e0, de0, t, A)``."""
    import jax.numpy as jnp

    from ftsmc_jax.reference import reference

    a = system.arm
    if a.masses.shape != (2,):
        raise ValueError("the cost floor's acceleration bound is for the two-link arm")
    arm = {k: np.asarray(getattr(a, k), float) for k in ("masses", "lengths", "com",
                                                         "inertias")}
    arm["gravity"] = float(a.gravity)
    ref = system.reference
    qd, dqd, _ = (np.asarray(x, float) for x in reference(ref, jnp.zeros((), a.masses.dtype)))
    ddqd_max = np.abs(np.asarray(ref.amplitude, float)) * np.asarray(ref.frequency, float)**2
    q0, dq0 = np.asarray(scenarios.q0, float), np.asarray(scenarios.dq0, float)
    f = scenarios.force
    per_axis = (np.abs(np.asarray(f.amplitude, float)).sum(axis=-1)           # (B, 2)
                + np.abs(np.asarray(f.step_size, float)).sum(axis=-2))
    e = scenarios.errors
    errors = np.stack([np.asarray(e.mass, float), np.asarray(e.coriolis, float),
                       np.asarray(e.gravity, float)], axis=-1)
    limit = float(system.torque_limit) if system.torque_limited else np.inf
    t, A = error_acceleration_bound(arm, dq0, errors, np.linalg.norm(per_axis, axis=-1),
                                    ddqd_max, limit, t_final)
    return q0 - qd, dq0 - dqd, t, A


def cost_floor(system, scenarios, t_final):
    """(B,) floor of each scenario's ISE summed over the joints (the tuner's default cost)."""
    return pointwise_floor(*scenario_bounds(system, scenarios, t_final)).sum(axis=-1)
