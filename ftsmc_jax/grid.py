"""The graded time grid that tames the loop's stiff start.

The paper's loop starts with ``S1(0) = 14.1``, so ``k5 |S|^5 ~ 8e6`` and its local stiffness
``5 k5 |S|^4`` is ~3e6 s^-1: any fixed step that is practical later is unstable at t = 0 (docs/model.md §6).
Under the reaching law the stiffness decays like ``1/t``, so a step that grows geometrically
from ``dt_first`` (``h_k = dt_first * growth^k``, i.e. ``h(t) = dt_first + (growth - 1) t``)
keeps ``stiffness * h`` nearly constant until it reaches ``dt``; after that the grid is uniform.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class TimeGrid:
    """Steps of one simulation.

    The graded phase (numpy arrays, start times ``graded_t`` and steps ``graded_h``) covers
    ``[0, graded_cells * dt]`` and lands exactly on every multiple of ``dt``; the uniform phase
    takes ``n_cells - graded_cells`` steps of ``dt``. ``graded_cells`` is a multiple of
    ``save_stride`` so samples (every ``save_stride`` cells) fall on a uniform grid.
    ``graded_sample_index``: indices of graded steps that start at a sample time.
    """

    dt: float
    n_cells: int
    save_stride: int
    graded_t: np.ndarray
    graded_h: np.ndarray
    graded_cells: int
    graded_sample_index: np.ndarray

    @property
    def t_final(self) -> float:
        return self.n_cells * self.dt

    @property
    def n_steps(self) -> int:
        return len(self.graded_h) + self.n_cells - self.graded_cells

    @property
    def sample_times(self) -> np.ndarray:
        return np.arange(self.n_cells // self.save_stride + 1) * self.save_stride * self.dt


def _whole_ratio(a, b, what):
    k = round(a / b)
    if k < 1 or abs(k * b - a) > 1e-9 * max(abs(a), abs(b)):
        raise ValueError(what)
    return k


#: the most graded steps a grid may take (the default start takes 934)
MAX_GRADED_STEPS = 10_000_000


def time_grid(t_final: float, dt: float, dt_first: float | None = None, growth: float = 1.02,
              save_every: float | None = None) -> TimeGrid:
    """Build the graded grid. ``dt_first=None`` (or ``>= dt``) gives a uniform grid."""
    n_cells = _whole_ratio(t_final, dt, f"simulation.t_final: must be a whole number of "
                           f"simulation.dt (got {t_final:g} s and {dt:g} s)")
    stride = 1 if save_every is None else _whole_ratio(
        save_every, dt, f"simulation.save_every: must be a whole number of simulation.dt "
                        f"(got {save_every:g} s and {dt:g} s)")
    if n_cells % stride:
        raise ValueError(f"simulation.t_final: must be a whole number of simulation.save_every "
                         f"(got {t_final:g} s and {save_every:g} s)")

    ts, hs, cells = [], [], []
    t, cell = 0.0, 0          # t is exactly cell * dt whenever a step lands on a boundary
    graded = dt_first is not None and dt_first < dt and growth > 1.0
    if graded:
        # t_k = dt_first (growth^k - 1) / (growth - 1) until h reaches dt or t reaches t_final:
        # the count in closed form, so that a growth just above 1 is refused, not looped over
        t_end = min(t_final, (dt - dt_first) / (growth - 1.0))
        count = math.log1p(t_end * (growth - 1.0) / dt_first) / math.log(growth)
        if count > MAX_GRADED_STEPS:
            raise ValueError(f"simulation.growth: {growth!r} grades the start in ~{count:.3g} "
                             f"steps (at most {MAX_GRADED_STEPS:.0e}); use a larger growth "
                             "or dt_first")
        while cell < n_cells:
            h = dt_first + (growth - 1.0) * t
            if h >= dt and t == cell * dt:
                break
            boundary = (cell + 1) * dt
            ts.append(t)
            cells.append(cell if t == cell * dt else -1)
            if t + h >= boundary * (1 - 1e-12):
                hs.append(boundary - t)
                cell += 1
                t = cell * dt
            else:
                hs.append(h)
                t = t + h
    # Fill uniform steps so that the graded phase ends on a sample boundary.
    end = min(n_cells, -(-cell // stride) * stride) if graded else 0
    while cell < end:
        ts.append(cell * dt)
        cells.append(cell)
        hs.append(dt)
        cell += 1
    cells = np.asarray(cells, dtype=np.int64)
    sample_index = np.nonzero((cells >= 0) & (cells % stride == 0))[0]
    return TimeGrid(dt=dt, n_cells=n_cells, save_stride=stride, graded_t=np.asarray(ts),
                    graded_h=np.asarray(hs), graded_cells=cell,
                    graded_sample_index=sample_index)

