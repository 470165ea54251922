"""The simulator against scipy on the 26 accuracy cases (tests/accuracy_cases.py), the
torque limit and the study outliers' drawn forces of the independent reference loop against
the JAX simulator, and the study outliers' rounding copies (an expected failure).

The 26-case checks are marked ``reference`` and left out of ``make test`` (their scipy
references take ~25 min on 2 cores, and the two tolerance tests' rounding copies of every
case at three tolerances ~50 min): ``make test-reference`` runs them.

The scipy references are cached in ``$FTSMC_REFERENCE_CACHE`` (default: a temporary directory
per session; computing every method all 26 cases need takes ~25 min on 2 cores, so point it
at a directory that persists, e.g. ``FTSMC_REFERENCE_CACHE=/tmp/ftsmc-refs``).
"""
import dataclasses
import functools

import jax
import numpy as np
import pytest

from accuracy_cases import (METHOD_ORDER, PRIMARY, STUDY_OUTLIERS, TORQUE_LIMIT, Case,
                            all_cases, judged_samples, reference_pair, reference_solution,
                            references_with_fallback)
from ftsmc_jax import build_setup, make_simulator, resolve_config, stack_scenarios

from ftsmc_jax.simulator import simulator as configured_simulator, stiff_fallback

#: the accuracy target at the adaptive stepper's default tolerance (rad, max over 2 s)
TARGET = 1e-5
#: the two scipy methods must agree >= 10x below the target
REFERENCE_AGREEMENT = 1e-7


def make_run(setup):
    """``run(system, scenario)`` for ``setup`` (its ``simulation.method``), saving samples."""
    return configured_simulator(setup, save=True)


def lane_flags(result, name, count):
    """The per-trajectory flag ``name`` (``inaccurate``, ``stalled``) of a batched result,
    from its step statistics or its metrics; all False where the run reports none, as the
    fixed grid does."""
    for source in (getattr(result, "steps", None), result.metrics):
        flag = getattr(source, name, None)
        if flag is not None:
            return np.broadcast_to(np.asarray(flag, bool), (count,))
    return np.zeros(count, bool)


def with_drawn_force(scenario, case):
    """``scenario`` with the case's drawn multisine terms (``Case.force_terms``), which no
    configuration names, in place of the configured force's."""
    arrays = case.force_arrays()
    if arrays is None:
        return scenario
    force = scenario.force
    return scenario.replace(force=force.replace(
        **{k: np.asarray(v, np.asarray(force.amplitude).dtype) for k, v in arrays.items()}))


def simulate(cases, extra=()):
    """q (N, 2) at the 1 ms samples and the ``inaccurate`` flag of every case, run as one
    vmapped batch per structure (same controller, torque limit on/off and horizon: the cases
    of a batch differ only in array values, the gains included, so systems are stacked).
    As a user's run integrates them: a trajectory the explicit pair's pace check halts is
    recomputed by the configured stiff fallback, as ``ftsmc simulate`` and Monte Carlo
    studies do (``simulation.stiff_fallback``)."""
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
        scenarios = stack_scenarios([with_drawn_force(s.scenario, cases[i])
                                     for s, i in zip(setups, idx)])
        result = run(systems, scenarios)
        qs = np.array(result.trajectory.outputs.q)
        fl = np.array(lane_flags(result, "inaccurate", len(idx)))
        stalled = np.flatnonzero(lane_flags(result, "stalled", len(idx)))
        fallback = stiff_fallback(s0)
        if fallback is not None and stalled.size:
            pick = functools.partial(jax.tree_util.tree_map, lambda a: np.asarray(a)[stalled])
            rerun = jax.jit(jax.vmap(make_run(fallback), in_axes=(0, 0)))(
                pick(systems), pick(scenarios))
            qs[stalled] = np.asarray(rerun.trajectory.outputs.q)
            fl[stalled] = lane_flags(rerun, "inaccurate", stalled.size)
            print(f"\n  recomputed by {fallback.config['simulation']['method']} (stalled): "
                  + ", ".join(dict.fromkeys(cases[idx[j]].name for j in stalled)))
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
    """{case name: (method_a, method_b, max |q_a - q_b| over the judged samples) or None}."""
    n = {c.name: judged_samples(c) for c in all_cases()}
    return {name: (None if p is None else
                   (p[0], p[2], float(np.abs(p[1] - p[3])[:n[name]].max())))
            for name, p in _references().items()}


@pytest.mark.slow
@pytest.mark.reference
def test_scipy_references_agree_across_methods():
    """Where two independent scipy methods solve a case they agree to 1e-7 rad (>= 10x below
    the 1e-5 target), so the references can judge the simulator; at least 2/3 of the cases
    have such a pair."""
    gaps = _gaps()
    print("\nmax |q_a - q_b| over 2 s (JUDGED_UNTIL: less): " + ", ".join(
        f"{k} " + ("no pair" if v is None else f"{v[0]}/{v[1]} {v[2]:.1e}")
        for k, v in gaps.items()))
    missing = [k for k, v in gaps.items() if v is None]
    bad = {k: v for k, v in gaps.items() if v is not None and not v[2] <= REFERENCE_AGREEMENT}
    assert len(missing) <= len(gaps) * (1 - JUDGED_SHARE), f"too few references: {missing}"
    assert not bad, f"scipy references disagree by more than {REFERENCE_AGREEMENT}: {bad}"


@pytest.mark.slow
@pytest.mark.reference
def test_every_case_has_a_two_method_reference():
    """Every case is judged: two different scipy methods solve it (in plain coordinates, in
    the surface chart's, or with the rates' looser absolute tolerance; accuracy_cases.py)
    and agree to 1e-7 rad over its judged samples (2 s; 17-limit to 1.3 s, JUDGED_UNTIL)."""
    gaps = _gaps()
    missing = [k for k, v in gaps.items() if v is None]
    assert not missing, missing
    assert all(v[2] <= REFERENCE_AGREEMENT for v in gaps.values()), gaps


def _judged(cases):
    """The reference of each case whose two scipy methods agree (None: the case is unjudged;
    test_scipy_references_agree_across_methods names it)."""
    refs, gaps = _references(), _gaps()
    return {c.name: (refs[c.name][1][:judged_samples(c)] if gaps[c.name] is not None
                     and gaps[c.name][2] <= REFERENCE_AGREEMENT else None) for c in cases}


def _errors(cases, extra=()):
    """{case name: (max |q - q_ref| over 2 s (less where JUDGED_UNTIL says) or None without
    a reference, inaccurate)}."""
    refs = _judged(cases)
    q, flags = simulate(cases, extra=extra)
    return {c.name: (None if refs[c.name] is None else
                     float(np.abs(qc[:len(refs[c.name])] - refs[c.name]).max()), flagged)
            for c, qc, flagged in zip(cases, q, flags)}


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
    _show("default: max |q - q_ref| over 2 s (JUDGED_UNTIL: less)", errors)
    unjudged = [k for k, (e, _) in errors.items() if e is None]
    bad = {k: e for k, (e, f) in errors.items() if e is not None and not (e <= TARGET or f)}
    assert len(unjudged) <= len(errors) * (1 - JUDGED_SHARE), f"too few judged: {unjudged}"
    assert not bad, f"off by more than {TARGET} rad and not flagged inaccurate: {bad}"


#: below this the error is at the rounding level of 2 s of float64 steps (measured: 1e-12 to
#: 3e-12 on the smooth cases at any rtol <= 1e-10), where no tolerance can cut it further
ROUNDING_FLOOR = 1e-11

#: how many rounding-level copies of each case the tolerance tests run (q1(0) moved by 0,
#: -1, +1, -2, ... units in the last place). Where the surface chatters about S = 0 the error
#: at one tolerance is one draw from a wide spread: a copy's step sequence differs from the
#: case's after a few kinks, and where the steps happen to fall about the crossings decides
#: the error (07-paper at rtol 1e-9, twelve copies: 5.3e-11 to 7.4e-9 rad; one run's error
#: also changes with its position in a batch). So a per-decade cut is judged on the copies'
#: mean error and the bound on the worst copy (BENCHMARKS.md, "One run's error is one
#: draw"). A few ulp of q1(0) move the solution itself far less than the references'
#: disagreement (at rtol 1e-11 the copies of 07 spread over 2.6e-11 to 7.2e-11 rad, its gap
#: 4.3e-11; of 15 over 5.4e-12 to 5.9e-12, its gap 6.5e-12).
ROUNDING_COPIES = 8


def rounding_copies(case, count=ROUNDING_COPIES):
    """``count`` copies of ``case`` whose q1(0) differ by 0, -1, +1, -2, ... ulp."""
    q1 = np.float64(case.q0[0])
    copies = []
    for k in range(count):
        moved = q1
        for _ in range((k + 1) // 2):
            moved = np.nextafter(moved, -np.inf if k % 2 else np.inf)
        copies.append(dataclasses.replace(case, q0=(float(moved), *case.q0[1:])))
    return copies


def _copy_errors(cases, extra=()):
    """{case name: (max |q - q_ref| of each of its rounding copies that is not flagged, as
    an array, or None without a reference; whether any copy is flagged ``inaccurate``)}: the
    copies of every case run in the same batches (``simulate``)."""
    copies = [c for case in cases for c in rounding_copies(case)]
    refs = _judged(cases)
    q, flags = simulate(copies, extra=extra)
    out = {}
    for i, case in enumerate(cases):
        ref = refs[case.name]
        block = range(i * ROUNDING_COPIES, (i + 1) * ROUNDING_COPIES)
        errors = (None if ref is None else
                  np.array([np.abs(q[j][:len(ref)] - ref).max() for j in block
                            if not flags[j]]))
        out[case.name] = (errors, any(flags[j] for j in block))
    return out


def _copies_at(rtol):
    """``_copy_errors`` of every case at ``rtol`` (atol rtol / 100, as by default), run once
    per decimal (10 x 10 x 1e-10 is not 1e-8, but reads as it)."""
    return _copies_at_decimal(f"{rtol:g}")


@functools.lru_cache(maxsize=None)
def _copies_at_decimal(rtol):
    errors = _copy_errors(all_cases(), extra=[f"simulation.rtol={rtol}"])
    print(f"\nrtol {rtol}, the mean / worst of {ROUNDING_COPIES} rounding copies: " + ", ".join(
        f"{k} " + ("no reference" if e is None else
                   f"{e.mean():.1e} / {e.max():.1e}" if e.size else "all flagged")
        + (" (inaccurate)" if f else "") for k, (e, f) in errors.items()))
    return errors


@pytest.mark.slow
@pytest.mark.reference
def test_study_tolerance_within_target_or_flagged():
    """A Monte Carlo study's tolerance (``schema.MONTECARLO_RTOL``, looser than a single
    run's): on every judged case each of its rounding copies is within 1e-5 rad of the
    reference over 2 s, or that copy's run is flagged ``inaccurate``."""
    from ftsmc_jax.schema import MONTECARLO_RTOL

    errors = _copies_at(MONTECARLO_RTOL["float64"])
    unjudged = [k for k, (e, _) in errors.items() if e is None]
    bad = {k: e.max() for k, (e, _) in errors.items()
           if e is not None and e.size and not e.max() <= TARGET}
    assert len(unjudged) <= len(errors) * (1 - JUDGED_SHARE), f"too few judged: {unjudged}"
    assert not bad, f"off by more than {TARGET} rad and not flagged inaccurate: {bad}"


#: two trajectories whose starts differ by a few ulp and whose solutions differ by at most
#: ~2e-6 rad (study-8410's copies at rtol 1e-12, the worst measured), integrated further apart
#: than twice the target plus that: one of them is off by more than the target
COPY_SPREAD_LIMIT = 2 * TARGET + 2e-6


@pytest.mark.slow
@pytest.mark.reference
@pytest.mark.xfail(strict=True, reason="a study's tolerance does not hold the study outliers "
                   "(accuracy_cases.STUDY_OUTLIERS) and nothing flags them yet")
def test_study_outliers_copies_agree_at_the_study_tolerance():
    """Judged without a reference: at a Monte Carlo study's tolerance the rounding copies of
    each study outlier end within ``COPY_SPREAD_LIMIT`` of each other (else one copy is off
    by more than 1e-5 rad), or a copy is flagged ``inaccurate``. Fails today: at rtol 1e-9
    the copies of study-9829 spread over ~1e-4 rad and those of study-8410 over ~2e-4, none
    flagged; strict, so that a fix (flagging, or a tolerance that holds them) must say so."""
    from ftsmc_jax.schema import MONTECARLO_RTOL

    copies = [c for case in STUDY_OUTLIERS for c in rounding_copies(case)]
    q, flags = simulate(copies, extra=[f"simulation.rtol={MONTECARLO_RTOL['float64']:g}"])
    spread = {}
    for i, case in enumerate(STUDY_OUTLIERS):
        block = range(i * ROUNDING_COPIES, (i + 1) * ROUNDING_COPIES)
        qs = np.stack([q[j] for j in block])
        spread[case.name] = (float(np.abs(qs[:, None] - qs[None]).max()),
                             any(flags[j] for j in block))
    print("\nstudy outliers, the largest distance between two rounding copies (rad): "
          + ", ".join(f"{k} {d:.1e}" + (" (flagged)" if f else "")
                      for k, (d, f) in spread.items()))
    bad = {k: d for k, (d, f) in spread.items() if not (d <= COPY_SPREAD_LIMIT or f)}
    assert not bad, f"copies further apart than {COPY_SPREAD_LIMIT} rad, none flagged: {bad}"


@pytest.mark.slow
@pytest.mark.reference
def test_tightening_the_tolerance_tenfold_cuts_the_error_fivefold():
    """Work-precision: from 10x the default rtol to the default, the error falls >= 5x on
    every judged case that is not flagged and not already at the rounding floor (so that the
    default sits where the error still follows the tolerance). The errors are measured
    against a reference that is itself uncertain by about its two methods' disagreement
    (``gap``): a case where a 5x cut would be below the gap cannot show one there, and the
    default's error may exceed a fifth of the looser one by the gap. Such a case is judged
    one decade looser instead (100x to 10x the default), where its errors are larger; only
    a case that cannot show a 5x cut there either is left unjudged (a third of them may be).
    A case's error at each tolerance is the mean over its rounding copies (``ROUNDING_COPIES``):
    one run's error is one draw from a spread that reaches ~100x on the chattering cases.
    Below the default the sensitive case's error is ~1e-8 and no longer falls steadily: the
    rounding of 2 s of steps, amplified ~1e4 as the loop's own truncation error is (its value
    changes with a lane's position in a batch)."""
    from ftsmc_jax.schema import DEFAULT_RTOL

    cases = all_cases()
    rtol = DEFAULT_RTOL["float64"]
    runs = {}
    gaps = _gaps()

    def errors_at(r):
        """{case name: (the mean error of its unflagged copies or None, any flagged)}."""
        if r not in runs:
            runs[r] = {k: (None if e is None or not e.size else float(e.mean()), f)
                       for k, (e, f) in _copies_at(r).items()}
        return runs[r]

    def verdict(name, tight):
        """From rtol ``10 tight`` to ``tight``: True or False; None where a 5x cut would be
        below the gap; "skip" where a run is flagged, or at the rounding floor."""
        e, flagged = errors_at(tight)[name]
        e_loose, flagged_loose = errors_at(10 * tight)[name]
        if e is None or flagged or flagged_loose or e_loose <= ROUNDING_FLOOR:
            return "skip"
        gap = gaps[name][2]
        if e_loose / 5 <= gap:
            return None
        return e <= e_loose / 5 + gap

    slow, unseen, looser = {}, [], []
    for case in cases:
        name = case.name
        v = verdict(name, rtol)
        if v is None:
            looser.append(name)
            v = verdict(name, 10 * rtol)
            if v is None or v == "skip":
                unseen.append(name)
        if v is False:
            slow[name] = [runs[r][name][0] for r in sorted(runs, reverse=True)]
    print(f"\njudged from {100 * rtol:g} to {10 * rtol:g} (a 5x cut below the references' "
          f"disagreement at the default): {looser}; not judged: {unseen}")
    assert len(unseen) <= len(cases) * (1 - JUDGED_SHARE), f"too few judged: {unseen}"
    assert not slow, f"10x tighter rtol cut the error less than 5x (errors, loosest first): {slow}"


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
        n = judged_samples(c)
        errs = {m: float(np.abs(qc - r["q"])[:n].max()) for m in METHOD_ORDER
                if (r := load(c, m)) is not None and r["ok"]}
        shown.append(f"{c.name} " + (", ".join(f"{m} {e:.1e}" for m, e in errs.items())
                                    or "no scipy solution") + (" (inaccurate)" if flagged else ""))
        if flagged or any(not e <= TARGET for e in errs.values()):
            off[c.name] = (flagged, errs)
    print("\nrodas4, torque-limited cases, max |q - q_scipy| over 2 s (JUDGED_UNTIL: less): "
          + "; ".join(shown))
    assert not off, off


# ------------------------------------------------------------ the reference's surface chart
@pytest.mark.parametrize("controller", ["ftsmc-rbf", "ftsmc"])
def test_reference_chart_is_the_same_ode_in_other_coordinates(controller):
    """The chart's right-hand side (``reference_loop.make_rhs(chart=True)``) is the plain one
    in the coordinates ``p = q' + chart_offset``: the same q', filter and weight rates, and
    ``p' = q'' + d/dt chart_offset`` (central differences along the flow), at random states
    with every error component away from zero (where the offset is smooth)."""
    from reference_loop import chart_offset, make_rhs, velocity

    kw = dict(err=(0.25, -0.1, 0.15), A=2.0, k2=(7.0, 30.0), a1=0.7)
    plain, _ = make_rhs(controller, **kw)
    chart, _ = make_rhs(controller, chart=True, **kw)
    rng = np.random.default_rng(7)
    for _ in range(20):
        t = float(rng.uniform(0.0, 2.0))
        y = rng.normal(size=38) * 0.3
        y[:2] = np.array([0.14 * np.sin(t / 2), 0.14 * np.cos(t / 2)]) + rng.choice(
            [-1, 1], 2) * rng.uniform(0.05, 0.5, 2)
        y[4:6] = y[2:4] + rng.normal(size=2) * 1e-4    # filter near q': moderate q''
        yc = y.copy()
        yc[2:4] = y[2:4] + chart_offset(t, y[:2], **kw)
        np.testing.assert_allclose(velocity(t, yc, chart=True, **kw), y[2:4], rtol=0,
                                   atol=1e-14)
        f, fc = plain(t, y), chart(t, yc)
        h = 1e-6
        doff = (chart_offset(t + h, y[:2] + h * f[:2], **kw)
                - chart_offset(t - h, y[:2] - h * f[:2], **kw)) / (2 * h)
        np.testing.assert_allclose(fc[:2], f[:2], rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(fc[2:4], f[2:4] + doff, rtol=0,
                                   atol=1e-12 * (1 + np.abs(f[2:4]).max()))
        np.testing.assert_allclose(fc[4:], f[4:], rtol=1e-9, atol=1e-9 * np.abs(f[4:]).max())


def test_reference_chart_refuses_a_torque_limit():
    from reference_loop import make_rhs

    with pytest.raises(ValueError, match="torque limit"):
        make_rhs("ftsmc-rbf", chart=True, torque_limit=50.0)


def test_a_reference_pair_is_two_different_scipy_methods():
    """The pair that judges a case comes from two different scipy methods: the same method in
    other coordinates or with other tolerances is not a second opinion (Radau runs damp the
    same modes alike, BENCHMARKS.md)."""
    case = all_cases()[0]
    q = {m: np.full((3, 2), float(i)) for i, m in enumerate(METHOD_ORDER)}

    def results(ok):
        return {(case.name, m): {"ok": m in ok, "q": q[m]} for m in METHOD_ORDER}

    a, qa, b, qb = reference_pair(case, results({"Radau", "Radau+vatol", "BDF+vatol"}))
    assert (a, b) == ("Radau", "BDF+vatol") and qa is q["Radau"] and qb is q["BDF+vatol"]
    assert reference_pair(case, results({"Radau", "Radau+chart", "Radau+vatol"})) is None
    assert reference_pair(case, results({"DOP853", "Radau+chart"}))[::2] == ("DOP853",
                                                                          "Radau+chart")


# ------------------------------------------------------------ kinks of the law (S = 0)
def test_a_step_across_a_reaching_instant_ends_at_it():
    """Case 15's first 5 ms: S2 reaches zero at t = 3.951 ms, where sig(S)^a2 of (9) is only
    Hoelder-continuous. At rtol 1e-10 the error-controlled loop lands a step on the crossing
    instead of accepting one across it, whose error estimate misses most of its error
    (measured: velocity error at 5 ms 1.9e-7 rad/s with a step across it, 7.1e-9 landed;
    adaptive.py, _KINK_MARGIN). Against DOP853 on the reference loop's chart (``integrate``,
    METHODS["DOP853+chart"])."""
    import dataclasses

    from accuracy_cases import integrate
    from ftsmc_jax.adaptive import Tolerances, kink_fraction, make_adaptive_simulator

    np.testing.assert_allclose(kink_fraction(np.array([2.0, -1.0, 0.0]),
                                             np.array([-2.0, 3.0, 1.0])), 0.25)
    assert float(kink_fraction(np.array([1.0, 0.0]), np.array([2.0, -1.0]))) == 1.0

    t_final = 0.005
    case = dataclasses.replace(next(c for c in all_cases() if c.name == "15-gains"),
                               t_final=t_final)
    ref = integrate(case, "DOP853+chart")
    assert ref["ok"] and ref["t"][-1] == t_final, ref
    s = build_setup(resolve_config(overrides=case.overrides()))
    run = make_adaptive_simulator(t_final, t_final, s.metric_config,
                                  Tolerances(rtol=1e-10, atol=1e-12), save=True)
    result = jax.jit(run)(s.system, s.scenario)
    S = np.asarray(result.trajectory.outputs.S)
    assert S[0, 1] * S[-1, 1] < 0, "S2 does not cross zero: the case tests nothing"
    err = float(np.abs(np.asarray(result.final_state.dq) - ref["dq"][-1]).max())
    print(f"\nvelocity error at 5 ms across the S2 crossing, rtol 1e-10: {err:.1e} rad/s")
    assert err <= 2e-8


# ------------------------------------------------------------------ the study's outliers
def test_study_outliers_are_the_study_scenarios_and_their_forces_match_the_reference():
    """Each of ``STUDY_OUTLIERS`` is the default study's scenario of its number (seed 0, as
    drawn now), and the reference loop's drawn multisine (``force_terms``) is the simulator's:
    over 0.3 s, before either trajectory's sensitive moment, the simulator at its default
    tolerance is within 1e-8 rad of scipy (measured: 1.8e-12 and 1.9e-13; with the
    configuration's own multisine draw in place of the case's, 1.7e-4 and 4.7e-5)."""
    from ftsmc_jax.scenarios import ScenarioDistribution, draw_scenario

    cfg = resolve_config(overrides=["simulation.t_final=2.0"])
    setup = build_setup(cfg)
    dist = ScenarioDistribution.from_config(cfg)
    for case in STUDY_OUTLIERS:
        drawn, draw = draw_scenario(dist, setup.system, 0, int(case.name.split("-")[1]))
        np.testing.assert_array_equal(np.asarray(drawn.q0), case.q0)
        np.testing.assert_array_equal(np.asarray(drawn.dq0), case.dq0)
        errors = drawn.errors
        assert (float(errors.mass), float(errors.coriolis), float(errors.gravity)) == case.errors
        assert float(draw.force_amplitude) == case.force
        for name, value in case.force_arrays().items():
            np.testing.assert_array_equal(np.asarray(getattr(drawn.force, name)), value)
    short = [dataclasses.replace(c, t_final=0.3) for c in STUDY_OUTLIERS]
    q, flags = simulate(short)
    errs = {c.name: float(np.abs(qc - reference_solution(c, PRIMARY)).max())
            for c, qc in zip(short, q)}
    print(f"\nstudy outliers over 0.3 s, default tolerance vs scipy: {errs}")
    assert not any(flags) and all(e <= 1e-8 for e in errs.values()), errs
