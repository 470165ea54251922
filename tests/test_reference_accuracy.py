"""The simulator against scipy on the 26 accuracy cases (tests/accuracy_cases.py), and the
torque limit of the independent reference loop against the JAX simulator.

The 26-case checks are marked ``reference`` and left out of ``make test`` (their scipy
references take ~15 min on 2 cores): ``make test-reference`` runs them.

The scipy references are cached in ``$FTSMC_REFERENCE_CACHE`` (default: a temporary directory
per session; computing all 26 cases with both methods takes ~15 min on 2 cores, so point it
at a directory that persists, e.g. ``FTSMC_REFERENCE_CACHE=/tmp/ftsmc-refs``).
"""
import functools

import jax
import numpy as np
import pytest

from accuracy_cases import (PRIMARY, TORQUE_LIMIT, Case, all_cases, reference_pair,
                            reference_solution, references_with_fallback)
from ftsmc_jax import build_setup, make_simulator, resolve_config, stack_scenarios
from ftsmc_jax.schema import SECTIONS

try:    # the simulator the configuration asks for (fixed grid or error control)
    from ftsmc_jax.simulator import simulator as configured_simulator
except ImportError:           # before the adaptive stepper lands: the fixed grid only
    configured_simulator = None

#: the accuracy target at the adaptive stepper's default tolerance (rad, max over 2 s)
TARGET = 1e-5
#: the two scipy methods must agree >= 10x below the target
REFERENCE_AGREEMENT = 1e-7


def has_adaptive_stepper() -> bool:
    return "method" in SECTIONS["simulation"].defaults()


def make_run(setup):
    """``run(system, scenario)`` for ``setup`` (its ``simulation.method``), saving samples."""
    if configured_simulator is not None:
        return configured_simulator(setup, save=True)
    return make_simulator(setup.grid, setup.metric_config, save=True)


def inaccurate_flags(result, count):
    """The per-trajectory ``inaccurate`` flags of a batched result (all False where the run
    reports none, as the fixed grid does)."""
    for source in (getattr(result, "steps", None), result.metrics):
        flag = getattr(source, "inaccurate", None)
        if flag is not None:
            return np.broadcast_to(np.asarray(flag, bool), (count,))
    return np.zeros(count, bool)


def simulate(cases, extra=()):
    """q (N, 2) at the 1 ms samples and the ``inaccurate`` flag of every case, run as one
    vmapped batch per structure (same controller, torque limit on/off and horizon: the cases
    of a batch differ only in array values, the gains included, so systems are stacked)."""
    groups = {}
    for i, c in enumerate(cases):
        groups.setdefault(c.structure, []).append(i)
    q, flags = [None] * len(cases), [False] * len(cases)
    for idx in groups.values():
        setups = [build_setup(resolve_config(overrides=[*cases[i].overrides(), *extra]))
                  for i in idx]
        s0 = setups[0]
        run = jax.jit(jax.vmap(make_run(s0), in_axes=(0, 0)))
        systems = jax.tree_util.tree_map(lambda *a: np.stack(a), *[s.system for s in setups])
        result = run(systems, stack_scenarios([s.scenario for s in setups]))
        qs = np.asarray(result.trajectory.outputs.q)
        fl = inaccurate_flags(result, len(idx))
        for j, i in enumerate(idx):
            q[i], flags[i] = qs[j], bool(fl[j])
    return q, flags


@functools.lru_cache(maxsize=None)
def _references():
    """{case name: (method_a, q_a, method_b, q_b) or None}: the first two of DOP853 (rtol
    1e-12), Radau (1e-11), LSODA (1e-12) that solve the case (cache, or 2 processes)."""
    res = references_with_fallback(all_cases(), processes=2)
    return {c.name: reference_pair(c, res) for c in all_cases()}


@pytest.mark.slow
@pytest.mark.reference
def test_scipy_references_agree_across_methods():
    """Two independent scipy methods solve every case and agree to 1e-7 rad (>= 10x below the
    1e-5 target), so the references can judge the simulator."""
    refs = _references()
    gaps = {name: (None if p is None else (p[0], p[2], float(np.abs(p[1] - p[3]).max())))
            for name, p in refs.items()}
    print("\nmax |q_a - q_b| over 2 s: " + ", ".join(
        f"{k} " + ("no pair" if v is None else f"{v[0]}/{v[1]} {v[2]:.1e}")
        for k, v in gaps.items()))
    missing = [k for k, v in gaps.items() if v is None]
    bad = {k: v for k, v in gaps.items() if v is not None and not v[2] <= REFERENCE_AGREEMENT}
    assert not missing, f"fewer than two scipy methods solve: {missing}"
    assert not bad, f"scipy references disagree by more than {REFERENCE_AGREEMENT}: {bad}"


@pytest.mark.slow
@pytest.mark.reference
@pytest.mark.xfail(strict=True, reason="not met yet: the sensitive case is off by 1.4e-4 rad "
                   "at the default rtol 1e-8 and not flagged (BENCHMARKS.md, error control)")
def test_adaptive_default_tolerance_within_target_or_flagged():
    """``simulation.method = "dopri5"`` at its default tolerance: on every case max |q - q_ref|
    over 2 s <= 1e-5 rad, or the run is flagged ``inaccurate`` (never silently off)."""
    if not has_adaptive_stepper():
        pytest.skip("simulation.method does not exist")
    cases = all_cases()
    refs = _references()
    q, flags = simulate(cases, extra=['simulation.method="dopri5"'])
    rows, bad = [], []
    unjudged = []
    for c, qc, flagged in zip(cases, q, flags):
        pair = refs[c.name]
        if pair is None or not np.abs(pair[1] - pair[3]).max() <= REFERENCE_AGREEMENT:
            unjudged.append(c.name)       # test_scipy_references_agree_across_methods fails
            rows.append(f"{c.name} (no reference){' (inaccurate)' if flagged else ''}")
            continue
        ref = pair[1]
        err = float(np.abs(qc - ref).max())
        rows.append(f"{c.name} {err:.1e}{' (inaccurate)' if flagged else ''}")
        if not (err <= TARGET or flagged):
            bad.append((c.name, err))
    print("\ndopri5 default: max |q - q_ref| over 2 s: " + ", ".join(rows))
    assert len(unjudged) < len(cases) // 2, f"too few cases with a reference: {unjudged}"
    assert not bad, f"off by more than {TARGET} rad and not flagged inaccurate: {bad}"


# ------------------------------------------------------------ torque limit, fixed-step RK4
#: a gentle start near the reference: e(0) = (0.05, 0.06) rad, S1(0) = 3.7, so the commanded
#: torque starts far above the limit, is clipped, and comes off the limit within the run
LIMITED_SHORT = Case(name="limited-short", q0=(0.05, 0.2), dq0=(0.07, 0.0), force=0.5,
                     torque_limit=TORQUE_LIMIT, t_final=0.3)
LIMITED_TOLERANCE = 1e-5


def test_reference_torque_limit_matches_simulator():
    """The reference loop's clipping against the simulator's (the chart's per-joint clipped
    path) on a short run in which the limit is hit and left again."""
    case = LIMITED_SHORT
    setup = build_setup(resolve_config(overrides=case.overrides()))
    result = jax.jit(make_simulator(setup.grid, setup.metric_config, save=True))(
        setup.system, setup.scenario)
    tau = np.abs(np.asarray(result.trajectory.outputs.tau))
    at_limit = tau >= TORQUE_LIMIT * (1 - 1e-12)
    assert at_limit.any(), "the limit is never hit: the case tests nothing"
    assert (~at_limit[-1]).all(), "the run ends on the limit"
    q = np.asarray(result.trajectory.outputs.q)
    err = float(np.abs(q - reference_solution(case, PRIMARY)).max())
    print(f"\ntorque-limited 0.3 s, RK4 defaults vs scipy: max |q - q_ref| = {err:.2e}")
    assert err <= LIMITED_TOLERANCE
