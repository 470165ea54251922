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

from accuracy_cases import (METHOD_ORDER, PRIMARY, TORQUE_LIMIT, Case, all_cases,
                            reference_pair, reference_solution, references_with_fallback)
from ftsmc_jax import build_setup, make_simulator, resolve_config, stack_scenarios

from ftsmc_jax.simulator import simulator as configured_simulator

#: the accuracy target at the adaptive stepper's default tolerance (rad, max over 2 s)
TARGET = 1e-5
#: the two scipy methods must agree >= 10x below the target
REFERENCE_AGREEMENT = 1e-7


def make_run(setup):
    """``run(system, scenario)`` for ``setup`` (its ``simulation.method``), saving samples."""
    return configured_simulator(setup, save=True)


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


#: the share of cases that must have a two-method reference for the checks to mean anything
JUDGED_SHARE = 2 / 3


def _gaps():
    return {name: (None if p is None else (p[0], p[2], float(np.abs(p[1] - p[3]).max())))
            for name, p in _references().items()}


@pytest.mark.slow
@pytest.mark.reference
def test_scipy_references_agree_across_methods():
    """Where two independent scipy methods solve a case they agree to 1e-7 rad (>= 10x below
    the 1e-5 target), so the references can judge the simulator; at least 2/3 of the cases
    have such a pair."""
    gaps = _gaps()
    print("\nmax |q_a - q_b| over 2 s: " + ", ".join(
        f"{k} " + ("no pair" if v is None else f"{v[0]}/{v[1]} {v[2]:.1e}")
        for k, v in gaps.items()))
    missing = [k for k, v in gaps.items() if v is None]
    bad = {k: v for k, v in gaps.items() if v is not None and not v[2] <= REFERENCE_AGREEMENT}
    assert len(missing) <= len(gaps) * (1 - JUDGED_SHARE), f"too few references: {missing}"
    assert not bad, f"scipy references disagree by more than {REFERENCE_AGREEMENT}: {bad}"


@pytest.mark.slow
@pytest.mark.reference
@pytest.mark.xfail(strict=True, reason="not met: 7 of 26 cases have no two-method scipy "
                   "reference (01: Radau and LSODA fail; 13, 15: the |e|^(a1-1) term stops "
                   "DOP853 and Radau; 16, 17, 19, 21: the torque-limited loop turns stiff, "
                   "DOP853 crawls and Radau runs past its time; BENCHMARKS.md, error control)")
def test_every_case_has_a_two_method_reference():
    missing = [k for k, v in _gaps().items() if v is None]
    assert not missing, missing


def _judged(cases):
    """The reference of each case whose two scipy methods agree (None: the case is unjudged;
    test_scipy_references_agree_across_methods names it)."""
    refs = _references()
    out = {}
    for c in cases:
        pair = refs[c.name]
        ok = pair is not None and np.abs(pair[1] - pair[3]).max() <= REFERENCE_AGREEMENT
        out[c.name] = pair[1] if ok else None
    return out


def _errors(cases, extra=()):
    """{case name: (max |q - q_ref| over 2 s or None without a reference, inaccurate)}."""
    refs = _judged(cases)
    q, flags = simulate(cases, extra=extra)
    return {c.name: (None if refs[c.name] is None else float(np.abs(qc - refs[c.name]).max()),
                     flagged) for c, qc, flagged in zip(cases, q, flags)}


@functools.lru_cache(maxsize=None)
def _default_errors():
    return _errors(all_cases())


def _show(title, errors):
    print(f"\n{title}: " + ", ".join(
        f"{k} " + ("no reference" if e is None else f"{e:.1e}") + (" (inaccurate)" if f else "")
        for k, (e, f) in errors.items()))


@pytest.mark.slow
@pytest.mark.reference
def test_default_tolerance_within_target_or_flagged():
    """The default integration (dopri5 at its default tolerance): on every judged case
    max |q - q_ref| over 2 s <= 1e-5 rad, or the run is flagged ``inaccurate`` (never
    silently off); at least 2/3 of the cases are judged."""
    errors = _default_errors()
    _show("default: max |q - q_ref| over 2 s", errors)
    unjudged = [k for k, (e, _) in errors.items() if e is None]
    bad = {k: e for k, (e, f) in errors.items() if e is not None and not (e <= TARGET or f)}
    assert len(unjudged) <= len(errors) * (1 - JUDGED_SHARE), f"too few judged: {unjudged}"
    assert not bad, f"off by more than {TARGET} rad and not flagged inaccurate: {bad}"


#: below this the error is at the rounding level of 2 s of float64 steps (measured: 1e-12 to
#: 3e-12 on the smooth cases at any rtol <= 1e-10), where no tolerance can cut it further
ROUNDING_FLOOR = 1e-11


@pytest.mark.slow
@pytest.mark.reference
@pytest.mark.xfail(strict=True, reason="not met decade by decade: from rtol 1e-9 to the "
                   "default the error falls less than 5x on cases 05, 07, 10 and 18 (it falls "
                   "34x-730x over two decades on all but 18, which stays at ~1e-8 rad where a "
                   "clipped torque switches from -50 to +50 N m; BENCHMARKS.md, error control)")
def test_tightening_the_tolerance_tenfold_cuts_the_error_fivefold():
    """Work-precision: from 10x the default rtol to the default, the error falls >= 5x on
    every judged case that is not flagged and not already at the rounding floor (so that the
    default sits where the error still follows the tolerance). Below the default the
    sensitive case's error is ~1e-7 and no longer falls steadily: the rounding of 2 s of
    steps, amplified ~1e4 as the loop's own truncation error is (its value changes with a
    lane's position in a batch)."""
    from ftsmc_jax.schema import DEFAULT_RTOL

    cases = all_cases()
    rtol = DEFAULT_RTOL["float64"] * 10
    loose = _errors(cases, extra=[f"simulation.rtol={rtol:g}"])
    default = _default_errors()
    _show(f"rtol {rtol:g}", loose)
    slow = {}
    for name, (e, flagged) in default.items():
        e_loose, flagged_loose = loose[name]
        if e is None or flagged or flagged_loose or e_loose <= ROUNDING_FLOOR:
            continue
        if not e <= e_loose / 5:
            slow[name] = (e_loose, e)
    assert not slow, f"10x tighter rtol cut the error less than 5x: {slow}"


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


@pytest.mark.slow
@pytest.mark.reference
def test_rodas4_gets_through_every_torque_limited_case():
    """The stiff pair on the torque-limited cases (five of which the explicit pair flags):
    none flagged, and within 1e-5 rad of every scipy method that solves the case (cases 16
    and 17 have only Radau, 19 and 21 none: every scipy method stalls; measured ~12 min)."""
    from accuracy_cases import load

    cases = [c for c in all_cases() if c.torque_limit > 0]
    references_with_fallback(cases, processes=2)        # computed and cached if missing
    q, flags = simulate(cases, extra=["simulation.method=rodas4"])
    shown, off = [], {}
    for c, qc, flagged in zip(cases, q, flags):
        errs = {m: float(np.abs(qc - r["q"]).max()) for m in METHOD_ORDER
                if (r := load(c, m)) is not None and r["ok"]}
        shown.append(f"{c.name} " + (", ".join(f"{m} {e:.1e}" for m, e in errs.items())
                                    or "no scipy solution") + (" (inaccurate)" if flagged else ""))
        if flagged or any(not e <= TARGET for e in errs.values()):
            off[c.name] = (flagged, errs)
    print("\nrodas4, torque-limited cases, max |q - q_scipy| over 2 s: " + "; ".join(shown))
    assert not off, off
