"""An independent NumPy implementation of the paper's closed loop, written from docs/model.md
§1-4 without importing ftsmc_jax, for checking the JAX simulator against scipy's integrators.

State vector: [q (2), dq (2), z (2), W (nodes x 2, row-major)].

Parameters (``make_rhs`` keyword overrides of ``PAPER``): arm ``m``, ``l``, ``g``; plant errors
``err = (dM, dC, dG)``; force amplitude ``A`` (paper shape ``A [sin t, cos t]`` N), or
``force_terms``: per axis (x, y) a tuple of sine terms ``(a, w, p)``, ``f = sum a sin(w t +
p)`` (N, rad/s, rad; a study's multisine, docs/model.md §3); per-joint
gains ``k1..k5`` and exponents ``a1, b1, a2, b2``; network and filter; the comparison law's
``nt_*``; and the actuator limit ``torque_limit`` (N m, 0 = none): each joint's commanded
torque is clipped to [-L, L] before the plant, in plain joint coordinates. The singular term
``|e|^(a1-1) e'`` is integrated as it is by default (no surface chart): scipy's error control
handles it where alpha1 is not small.

``chart=True`` (the FTSMC laws, no torque limit) integrates the same ODE in other coordinates,
derived here from docs/model.md §6 rather than taken from the simulator: the state holds
``p = q' + gamma k2 sig(e)^a1`` (``gamma = 1/(1 + dM)``) in place of q'. The true arm is
``(1 + dM) M0``, so the singular term ``-k2 a1 |e|^(a1-1) e'`` of the commanded acceleration
reaches q'' as exactly ``gamma`` times itself, and ``p' = q''`` with that term left out: a
bounded right-hand side where scipy's methods stall on the plain one at an error crossing
(measured: Radau on case 01, DOP853 and Radau on 13 and 15). ``velocity`` and
``initial_vector(..., chart=...)`` convert between the two.
"""
from __future__ import annotations

import math

import numpy as np

PAPER = dict(m=(2.0, 0.85), l=(0.35, 0.31), g=9.81, err=(0.2, 0.2, 0.2), A=0.5,
             k1=(50.0, 20.0), k2=(10.0, 20.0), k3=(10.0, 20.0), k4=(15.0, 50.0),
             k5=(15.0, 50.0), a1=0.8, b1=1.2, a2=0.5, b2=5.0, nodes=16, width=1.5,
             c=(-1.5, 1.5), gamma=10.0, sigma=0.05, tf=1e-3, torque_limit=0.0, force_terms=None,
             nt_beta=1.0, nt_p=5.0, nt_q=3.0, nt_K=(50.0, 50.0), nt_phi=0.002)


def _check_chart(controller, p):
    if controller == "ntsmc" or float(p["torque_limit"]) > 0:
        raise ValueError("chart=True needs an FTSMC law without a torque limit (with a limit "
                         "the singular term reaches q'' only through unclipped joints)")


def _reference(t):
    """q_d, q_d', q_d'' of the paper's reference (docs/model.md §1)."""
    st, ct = math.sin(0.5 * t), math.cos(0.5 * t)
    return (0.14 * st, 0.14 * ct), (0.07 * ct, -0.07 * st), (-0.035 * st, -0.035 * ct)


def _sig(x, a):
    return math.copysign(abs(x) ** a, x) if x != 0 else 0.0


def chart_offset(t, q, **over):
    """``gamma k2 sig(e)^a1`` per joint: ``p = q' + chart_offset`` (``chart=True``)."""
    p = dict(PAPER, **over)
    gamma = 1.0 / (1.0 + p["err"][0])
    qd, _, _ = _reference(t)
    return np.array([gamma * p["k2"][i] * _sig(float(q[i]) - qd[i], p["a1"]) for i in (0, 1)])


def velocity(t, y, chart=False, **over):
    """q' from a state vector (``y[2:4]`` itself, or ``p - chart_offset`` in the chart)."""
    v = np.asarray(y[2:4], float)
    return v - chart_offset(t, y[:2], **over) if chart else v


def make_rhs(controller="ftsmc-rbf", chart=False, **over):
    p = dict(PAPER, **over)
    if chart:
        _check_chart(controller, p)
    m1, m2 = p["m"]
    l1, l2 = p["l"]
    lc1, lc2 = l1 / 2, l2 / 2
    i1, i2 = 0.25 * m1 * l1**2, 0.25 * m2 * l2**2
    g = p["g"]
    dM, dC, dG = p["err"]
    k1, k2, k3, k4, k5 = (np.array(p[k]) for k in ("k1", "k2", "k3", "k4", "k5"))
    a1, b1, a2, b2 = p["a1"], p["b1"], p["a2"], p["b2"]
    centres = np.linspace(p["c"][0], p["c"][1], p["nodes"])
    nodes = p["nodes"]

    K = p["nt_K"]
    r_nt = p["nt_p"] / p["nt_q"]
    inv2w2 = 1.0 / (2 * p["width"] ** 2)
    limit = float(p["torque_limit"])
    if limit < 0:
        raise ValueError(f"torque_limit must be >= 0 (got {limit})")

    sig = _sig
    gamma = 1.0 / (1.0 + dM)
    terms = p["force_terms"]

    def force(t):
        if terms is None:
            return p["A"] * math.sin(t), p["A"] * math.cos(t)
        return tuple(sum(a * math.sin(w * t + ph) for a, w, ph in axis) for axis in terms)

    def abspow(x, a):
        return abs(x) ** a if x != 0 else 0.0

    def rhs(t, y):
        # Scalar Python arithmetic: on 2-vectors it is several times faster than numpy.
        q1, q2, dq1, dq2, z1, z2 = (float(v) for v in y[:6])
        (qd1, qd2), (dqd1, dqd2), (dd1, dd2) = _reference(t)
        e1, e2 = q1 - qd1, q2 - qd2
        if chart:   # y[2:4] is p: q' = p - gamma k2 sig(e)^a1
            dq1 -= gamma * k2[0] * sig(e1, a1)
            dq2 -= gamma * k2[1] * sig(e2, a1)
        de1, de2 = dq1 - dqd1, dq2 - dqd2
        # the singular term of the commanded acceleration; left out in the chart, where p'
        # is q'' without it (module docstring)
        sing1 = 0.0 if chart else k2[0] * a1 * abspow(e1, a1 - 1) * de1
        sing2 = 0.0 if chart else k2[1] * a1 * abspow(e2, a1 - 1) * de2
        c2, s2 = math.cos(q2), math.sin(q2)
        m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
        m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
        m22 = m2 * lc2**2 + i2
        det = m11 * m22 - m12 * m12
        h = m2 * l1 * lc2 * s2
        cq1 = -h * dq2 * dq1 - h * (dq1 + dq2) * dq2
        cq2 = h * dq1 * dq1
        c1, c12 = math.cos(q1), math.cos(q1 + q2)
        s1, s12 = math.sin(q1), math.sin(q1 + q2)
        g1 = (m1 * lc1 + m2 * l1) * g * c1 + m2 * lc2 * g * c12
        g2 = m2 * lc2 * g * c12
        fx, fy = force(t)
        jtf1 = (-l1 * s1 - l2 * s12) * fx + (l1 * c1 + l2 * c12) * fy
        jtf2 = -l2 * s12 * fx + l2 * c12 * fy
        acc1, acc2 = (dq1 - z1) / p["tf"], (dq2 - z2) / p["tf"]
        dW = np.zeros((nodes, 2))
        w1 = w2 = 0.0
        if controller == "ntsmc":
            s_1 = e1 + sig(de1, r_nt) / p["nt_beta"]
            s_2 = e2 + sig(de2, r_nt) / p["nt_beta"]
            v1 = -p["nt_beta"] / r_nt * sig(de1, 2 - r_nt) - K[0] * min(1.0, max(-1.0, s_1 / p["nt_phi"]))
            v2 = -p["nt_beta"] / r_nt * sig(de2, 2 - r_nt) - K[1] * min(1.0, max(-1.0, s_2 / p["nt_phi"]))
        else:
            S1 = de1 + k1[0] * e1 + k2[0] * sig(e1, a1) + k3[0] * sig(e1, b1)
            S2 = de2 + k1[1] * e2 + k2[1] * sig(e2, a1) + k3[1] * sig(e2, b1)
            v1 = (-k4[0] * sig(S1, a2) - k5[0] * sig(S1, b2) - k1[0] * de1
                  - sing1 - k3[0] * b1 * abspow(e1, b1 - 1) * de1)
            v2 = (-k4[1] * sig(S2, a2) - k5[1] * sig(S2, b2) - k1[1] * de2
                  - sing2 - k3[1] * b1 * abspow(e2, b1 - 1) * de2)
            if controller == "ftsmc-rbf":
                W = y[6:].reshape(nodes, 2)
                Z = np.array([q1, q2, e1, e2, de1, de2, acc1 - dd1, acc2 - dd2])
                psi = np.exp(-((Z[None, :] - centres[:, None]) ** 2).sum(1) * inv2w2)
                w1, w2 = W.T @ psi
                y1 = (m22 * S1 - m12 * S2) / det   # M0^-1 S
                y2 = (m11 * S2 - m12 * S1) / det
                dW = p["gamma"] * (np.outer(psi, [y1, y2]) - p["sigma"] * W)
        a_1, a_2 = v1 + dd1, v2 + dd2
        tau1 = m11 * a_1 + m12 * a_2 + cq1 + g1 - w1
        tau2 = m12 * a_1 + m22 * a_2 + cq2 + g2 - w2
        if limit > 0:   # actuator limit: each joint's torque clipped to [-L, L]
            tau1 = min(limit, max(-limit, tau1))
            tau2 = min(limit, max(-limit, tau2))
        r1 = tau1 - jtf1 - (1 + dC) * cq1 - (1 + dG) * g1
        r2 = tau2 - jtf2 - (1 + dC) * cq2 - (1 + dG) * g2
        ddq1 = (m22 * r1 - m12 * r2) / det / (1 + dM)
        ddq2 = (m11 * r2 - m12 * r1) / det / (1 + dM)
        head = np.array([dq1, dq2, ddq1, ddq2, acc1, acc2])
        return np.concatenate([head, dW.ravel()])

    return rhs, nodes


def initial_vector(q0, dq0, nodes=16, chart=False, **over):
    """The state at t = 0: filter state z = q'(0), weights 0; in the chart (``chart=True``,
    the case's ``make_rhs`` keywords in ``over``) p(0) in place of q'(0)."""
    q0, dq0 = np.asarray(q0, float), np.asarray(dq0, float)
    v0 = dq0 + chart_offset(0.0, q0, **over) if chart else dq0
    return np.concatenate([q0, v0, dq0, np.zeros(2 * nodes)])
