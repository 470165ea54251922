"""The simulator a configuration asks for: the fixed graded grid (``simulation.method =
"rk4"``, ``ftsmc_jax.rollout``) or error control (``"dopri5"``, ``"rodas4"``,
``ftsmc_jax.adaptive``).

Both return a pure ``run(system, scenario) -> Rollout``; studies call :func:`simulator`
instead of choosing themselves.
"""
from __future__ import annotations

import dataclasses

from .adaptive import (AdaptiveLoop, adaptive_loop, make_adaptive_simulator, method_from_config,
                       tolerances_from_config)
from .builders import Setup
from .rollout import make_simulator


def is_adaptive(setup: Setup) -> bool:
    return setup.config["simulation"]["method"] != "rk4"


def describe_integration(sim: dict) -> str:
    """The ``[simulation]`` table's integration in a few words, for logs and reports."""
    if sim["method"] == "rk4":
        return f"rk4, dt = {sim['dt']:g} s"
    return f"{sim['method']}, rtol = {sim['rtol']:g}, atol = {sim['atol']:g}"


def fallback_method(sim: dict) -> str | None:
    """The pair that recomputes the trajectories the explicit pair's pace check halts
    (``simulation.stiff_fallback``, the stiff pair RODAS by default; docs/model.md §6), or
    None where there is none: another method, or ``stiff_fallback = "none"``."""
    if sim["method"] != "dopri5" or sim["stiff_fallback"] == "none":
        return None
    return sim["stiff_fallback"]


def stiff_fallback(setup: Setup) -> Setup | None:
    """The setup of ``setup``'s :func:`fallback_method` (None where there is none)."""
    sim = setup.config["simulation"]
    method = fallback_method(sim)
    if method is None:
        return None
    cfg = {**setup.config, "simulation": {**sim, "method": method}}
    return dataclasses.replace(setup, config=cfg)


def stiff_remedy(sim: dict, stalled: int) -> str | None:
    """What to do about trajectories the explicit pair's pace check halted and nothing
    recomputed (None if there are none)."""
    if not stalled or sim["method"] != "dopri5" or fallback_method(sim) is not None:
        return None
    return (f"{stalled} trajectory(ies) stalled: the loop turned stiff (typically one joint's "
            "torque clipped, the other's not); rerun with --set simulation.method=rodas4, the "
            "L-stable Rosenbrock pair (docs/model.md §6)")


def simulator(setup: Setup, *, save: bool = False, checkpoint: bool = False, progress=None,
              progress_updates: int = 50, metric_config=None):
    """``run(system, scenario) -> Rollout`` for ``setup``'s grid or tolerances.
    ``checkpoint``: for reverse-mode gradients (the fixed grid rematerialises each step; the
    error-controlled loop becomes a scan over ``max_steps`` checkpointed attempts).
    ``progress`` is honoured on the fixed grid only. ``metric_config`` replaces the setup's."""
    if is_adaptive(setup):
        return make_adaptive_simulator(*_adaptive_settings(setup, metric_config), save=save,
                                       differentiable=checkpoint)
    metrics = metric_config or setup.metric_config
    return make_simulator(setup.grid, metrics, save=save, checkpoint=checkpoint,
                          progress=progress, progress_updates=progress_updates)


def adaptive_pieces(setup: Setup, metric_config=None) -> AdaptiveLoop:
    """The metrics-only error-controlled loop of ``setup`` in pieces (for
    ``ftsmc_jax.lane_queue``); ``setup`` must ask for error control."""
    if not is_adaptive(setup):
        raise ValueError("the fixed grid has no per-trajectory loop to stream")
    return adaptive_loop(*_adaptive_settings(setup, metric_config))


def _adaptive_settings(setup: Setup, metric_config=None) -> tuple:
    """``(t_final, save_every, metric_config, tolerances, method)`` of ``setup``'s error
    control."""
    return (setup.grid.t_final, setup.config["simulation"]["save_every"],
            metric_config or setup.metric_config, tolerances_from_config(setup.config),
            method_from_config(setup.config))
