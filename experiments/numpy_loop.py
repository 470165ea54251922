"""The paper's closed loop in plain NumPy: the baselines of ``ftsmc bench``.

Same model, controller, graded grid, RK4 and surface chart as ``ftsmc_jax`` (two-link closed
form, ``ftsmc-rbf``, filtered ``e''``, the paper's force), written directly with arrays of
shape (batch, 2). Used two ways:

* vectorised: the whole batch at once, a Python loop over time;
* one at a time: batch 1, a Python loop over trajectories and time (what single-trajectory
  toolboxes do).

``NumpyLoop(cfg, chart=False)`` is the same loop integrated in plain coordinates (no surface
chart): the NumPy program a user writes first, against which ``ftsmc bench`` also reports
the loop's speed (its trajectories differ from ours by the chart's accuracy gain).
"""
from __future__ import annotations

import numpy as np


class NumpyLoop:
    def __init__(self, cfg: dict, chart: bool = True):
        self.chart = chart
        arm, c, rbf, plant = cfg["arm"], cfg["controller"], cfg["rbf"], cfg["plant"]
        self.m1, self.m2 = arm["masses"]
        self.l1, self.l2 = arm["lengths"]
        self.lc1, self.lc2 = arm["com"]
        self.i1, self.i2 = arm["inertias"]
        self.g = arm["gravity"]
        self.k = {k: np.asarray(c[k]) for k in ("k1", "k2", "k3", "k4", "k5")}
        self.a1, self.b1, self.a2, self.b2 = c["alpha1"], c["beta1"], c["alpha2"], c["beta2"]
        self.centres = np.linspace(*rbf["centers"], rbf["nodes"])
        self.width, self.gamma_w, self.sigma = rbf["width"], rbf["gamma"], rbf["sigma"]
        self.tf = rbf["filter_time_constant"]
        self.dM, self.dC, self.dG = (plant["mass_error"], plant["coriolis_error"],
                                     plant["gravity_error"])
        ref = cfg["reference"]
        self.amp, self.freq = np.asarray(ref["amplitude"]), np.asarray(ref["frequency"])
        self.phase, self.offset = np.asarray(ref["phase"]), np.asarray(ref["offset"])
        self.force_amp = cfg["disturbance"]["amplitude"]
        self.chart_gamma = 1.0 / (1.0 + self.dM)

    def reference(self, t):
        arg = self.freq * t + self.phase
        s, c = np.sin(arg), np.cos(arg)
        return (self.offset + self.amp * s, self.amp * self.freq * c,
                -self.amp * self.freq**2 * s)

    @staticmethod
    def _abs_pow(x, a):
        ax = np.abs(x)
        with np.errstate(divide="ignore"):
            return np.where(ax == 0, 0.0, np.exp(a * np.log(np.where(ax == 0, 1.0, ax))))

    def _sig(self, x, a):
        return np.sign(x) * self._abs_pow(x, a)

    def rhs(self, t, q, dq, z, W):
        """Derivatives of (q, dq, z, W) for a batch: q, dq, z (B, 2); W (B, nodes, 2)."""
        qd, dqd, ddqd = self.reference(t)
        e, de = q - qd, dq - dqd
        m1, m2, l1, l2, lc1, lc2, i1, i2, g = (self.m1, self.m2, self.l1, self.l2, self.lc1,
                                               self.lc2, self.i1, self.i2, self.g)
        c2, s2 = np.cos(q[:, 1]), np.sin(q[:, 1])
        c1, s1 = np.cos(q[:, 0]), np.sin(q[:, 0])
        c12, s12 = np.cos(q[:, 0] + q[:, 1]), np.sin(q[:, 0] + q[:, 1])
        m11 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * c2) + i1 + i2
        m12 = m2 * (lc2**2 + l1 * lc2 * c2) + i2
        m22 = np.full_like(m11, m2 * lc2**2 + i2)
        h = m2 * l1 * lc2 * s2
        cq = np.stack([-h * dq[:, 1] * dq[:, 0] - h * (dq[:, 0] + dq[:, 1]) * dq[:, 1],
                       h * dq[:, 0] * dq[:, 0]], axis=1)
        G = np.stack([(m1 * lc1 + m2 * l1) * g * c1 + m2 * lc2 * g * c12, m2 * lc2 * g * c12],
                     axis=1)
        fx, fy = self.force_amp * np.sin(t), self.force_amp * np.cos(t)
        jtf = np.stack([(-l1 * s1 - l2 * s12) * fx + (l1 * c1 + l2 * c12) * fy,
                        -l2 * s12 * fx + l2 * c12 * fy], axis=1)
        k = self.k
        S = (de + k["k1"] * e + k["k2"] * self._sig(e, self.a1) + k["k3"] * self._sig(e, self.b1))
        v = (-k["k4"] * self._sig(S, self.a2) - k["k5"] * self._sig(S, self.b2) - k["k1"] * de
             - k["k2"] * self.a1 * self._abs_pow(e, self.a1 - 1) * de
             - k["k3"] * self.b1 * self._abs_pow(e, self.b1 - 1) * de)
        acc = (dq - z) / self.tf
        Z = np.concatenate([q, e, de, acc - ddqd], axis=1)
        psi = np.exp(-np.maximum(((Z[:, None, :] - self.centres[None, :, None]) ** 2).sum(2), 0)
                     / (2 * self.width**2))
        w_hat = np.einsum("bj,bjn->bn", psi, W)
        det = m11 * m22 - m12 * m12
        minv_s = np.stack([(m22 * S[:, 0] - m12 * S[:, 1]) / det,
                           (m11 * S[:, 1] - m12 * S[:, 0]) / det], axis=1)
        dW = self.gamma_w * (psi[:, :, None] * minv_s[:, None, :] - self.sigma * W)
        a = v + ddqd
        tau = np.stack([m11 * a[:, 0] + m12 * a[:, 1], m12 * a[:, 0] + m22 * a[:, 1]], axis=1)
        tau = tau + cq + G - w_hat
        r = tau - jtf - (1 + self.dC) * cq - (1 + self.dG) * G
        ddq = np.stack([(m22 * r[:, 0] - m12 * r[:, 1]) / det,
                        (m11 * r[:, 1] - m12 * r[:, 0]) / det], axis=1) / (1 + self.dM)
        return ddq, acc, dW, e, de

    def chart_offset(self, t, q):
        qd, _, _ = self.reference(t)
        return self.chart_gamma * self.k["k2"] * self._sig(q - qd, self.a1)

    def chart_rhs(self, t, q, p, z, W):
        dq = p - self.chart_offset(t, q)
        ddq, dz, dW, e, de = self.rhs(t, q, dq, z, W)
        dp = ddq + self.chart_gamma * self.k["k2"] * self.a1 * self._abs_pow(e, self.a1 - 1) * de
        return dq, dp, dz, dW

    def plain_rhs(self, t, q, dq, z, W):
        ddq, dz, dW, _, _ = self.rhs(t, q, dq, z, W)
        return dq, ddq, dz, dW

    @staticmethod
    def _rk4(rhs, t, h, y):
        k1 = rhs(t, *y)
        k2 = rhs(t + h / 2, *(a + h / 2 * b for a, b in zip(y, k1)))
        k3 = rhs(t + h / 2, *(a + h / 2 * b for a, b in zip(y, k2)))
        k4 = rhs(t + h, *(a + h * b for a, b in zip(y, k3)))
        return tuple(a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
                     for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4))

    def step(self, t, h, q, dq, z, W):
        """One RK4 step in the surface chart (as ftsmc_jax.rollout does), or in plain
        coordinates without it."""
        if not self.chart:
            return self._rk4(self.plain_rhs, t, h, (q, dq, z, W))
        q1, p1, z1, W1 = self._rk4(self.chart_rhs, t, h, (q, dq + self.chart_offset(t, q), z, W))
        return q1, p1 - self.chart_offset(t + h, q1), z1, W1

    def run(self, grid, q0, dq0):
        """Final (q, dq) of a batch after the whole grid; q0, dq0 (B, 2)."""
        q, dq = np.array(q0, float), np.array(dq0, float)
        z, W = dq.copy(), np.zeros((len(q), len(self.centres), 2))
        for t, h in zip(grid.graded_t, grid.graded_h):
            q, dq, z, W = self.step(float(t), float(h), q, dq, z, W)
        for n in range(grid.graded_cells, grid.n_cells):
            q, dq, z, W = self.step(n * grid.dt, grid.dt, q, dq, z, W)
        return q, dq
