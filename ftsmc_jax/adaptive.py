"""Error-controlled integration: an embedded pair (``ftsmc_jax.embedded_pairs``: the
Dormand–Prince 5(4) pair by default, the Rosenbrock method RODAS for stiff loops) with a PI
step-size controller, per trajectory (docs/model.md §6).

``make_adaptive_simulator`` returns the same pure ``run(system, scenario) -> Rollout`` as
``rollout.make_simulator``, but every trajectory chooses its own steps: each attempt takes one
step of the pair (Dormand–Prince: order 5, with the embedded order-4 solution for the error
estimate), measures the error norm ``RMS(err / (atol + rtol max(|y0|, |y1|)))`` over the whole
state (arm, velocity filter, network weights), accepts the step when the norm is <= 1 and
proposes the next step by the PI rule of Hairer's DOPRI5 code (``h * safety * norm^(-0.85/k) *
norm_prev^(0.2/k)``, k the pair's error order; for Dormand–Prince ``norm^(-0.17)
norm_prev^0.04``, the code's BETA = 0.04). A rejected step is
retried from the same state with a smaller step. A step across a kink of the loop (a
zero crossing of the controller's ``kinks``, for the FTSMC laws S and e, where sig(.)^a is only
Hoelder-continuous, and with a torque limit a joint's commanded torque reaching it:
``loop_kinks``), whose own error estimate is within the tolerance, is retried as a step that
ends at the kink: the error estimate is not to be trusted across it (``_KINK_MARGIN``). The
step that ends at a kink and the one that starts from it are graded (``ftsmc_jax.time_warp``):
taken in a warped time whose rate vanishes at the kink, where the pair's estimate is sound
again. Next to a kink the estimate of an ungraded step is too small, so the error norm of such
a step (ending just short of one, starting just past it, or crossing one near an end) is scaled
up (``_KINK_SAFETY``).

What the rollout of the fixed grid does stays the same in kind: the controller is evaluated
in every stage, chart controllers are stepped in the surface chart, and the metrics are
accumulated inside the loop, here over each accepted interval ``[t0, t1]``
(``metrics_update_interval``: the ISE and the error's event times on the cubic Hermite
interpolant of e, the rest by the trapezoidal rule). Samples every ``save_every`` come from the
method's own 4th-order dense output; steps are at most ``save_every`` long, so each step
holds at most one sample. With samples, the loop runs one while loop per sample interval and
emits each sample as a scan output (under ``vmap`` a buffer written at a per-lane index
inside a while loop is copied at every attempt).

Loop: a ``lax.while_loop`` over attempts that stops when every trajectory of a batch has
reached ``t_final`` or used ``max_steps`` attempts (``differentiable=False``), or a
``lax.scan`` over exactly ``max_steps`` attempts with masked updates once ``t_final`` is
reached (``differentiable=True``, for reverse-mode gradients; each attempt checkpointed, so
memory is ~ the carry times ``max_steps``). The step-size decisions are treated as constants
(``stop_gradient`` on the error norm): the gradient is that of the solution on the step
sequence taken, which is what a finite difference with the same steps measures.

The pair is used first-same-as-last: ``f(t + h, y1)``, which every pair returns (for
Dormand–Prince its seventh stage), is the next step's first, so a step costs six evaluations
of the loop (seven where the torque limit makes the chart change from step to step,
docs/model.md §6).

A trajectory whose step size collapses is halted early (the *pace check*): one that advanced
less than 5e-9 s per attempt over its last 10,000 attempts, or less than 5e-8 s per attempt
over its last 50,000, and at that pace cannot reach ``t_final`` within its remaining attempts
or within 100,000 more (whichever is fewer, so that the check does not depend on the
horizon), is flagged ``stalled`` instead of being carried to ``max_steps`` (which, in a
batch, holds every trajectory of the batch). Measured where this happens: the torque-limited
loop, where one joint's torque is clipped and the other's is not, becomes stiff (the clipped
joint's velocity drives the other joint's torque through the reaching terms of (10); Hairer's
|h lambda| estimate > 3.25 at h ~ 5e-10 s) for the explicit pair; RODAS, which is L-stable,
gets through them (docs/model.md §6); and the comparison law [15] crawls for a while each time
e' passes zero slowly (the constants below).

A trajectory is flagged ``inaccurate`` when it stalled, used up ``max_steps`` before
``t_final``, or had to accept a step at the floor (``h_min``, or 4 units in the last place of
t: ``_TIME_ULPS``) with its error norm above 1.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._pytree import pytree_dataclass, tree_select
from .closed_loop import Scenario, System, closed_loop_rhs, initial_state
from .embedded_pairs import DOPRI5, PAIRS, EmbeddedPair
from .metrics import (MetricConfig, metrics_finalize, metrics_init, metrics_update_interval)
from .rollout import Rollout, Trajectory
from .surface_chart import enter_chart, run_chart
from .time_warp import TimeWarp, hermite

@dataclasses.dataclass(frozen=True)
class Tolerances:
    """Static settings of the error control: rtol, atol (of the error norm), max_steps (step
    attempts per trajectory), h_first (the first attempt), h_min (the floor, raised to 4
    units in the last place of t where the precision needs it: a step there is accepted, and
    the trajectory flagged if its error norm is above 1), safety and the PI exponents, the
    limits of one change of step (``factor_min``, ``factor_max``); the PI exponents are
    ``pi_integral / k`` and ``pi_proportional / k`` with ``k`` the method's error order."""

    rtol: float = 1e-8
    atol: float = 1e-10
    max_steps: int = 200_000
    h_first: float = 1e-9
    h_min: float = 1e-14
    safety: float = 0.9
    # The PI rule's exponents times k (the method's error order): those of Hairer's DOPRI5 code.
    # For Dormand-Prince (k = 5) the steady state (safety norm^(-0.13) = 1) is an error norm of
    # 0.44, for RODAS (k = 4) 0.52. Gustafsson's 0.7 and 0.4 settle at 0.17 (k = 5) and took
    # 1.15x the attempts on 192 of the default study's scenarios, for trajectory errors within
    # 1.4x of these either way (docs/model.md, "Error-controlled integration").
    pi_integral: float = 0.85
    pi_proportional: float = 0.2
    factor_min: float = 0.2
    factor_max: float = 10.0


@pytree_dataclass
class StepStatistics:
    """Per trajectory: accepted, rejected: () step counts; max_error_norm: () the largest
    error norm of an accepted step; min_step: () the smallest accepted step (s); stalled: ()
    bool, halted by the pace check; inaccurate: () bool, stalled, max_steps used up, or a step
    forced at h_min; stiff_rerun: () bool, the explicit pair stalled and the trajectory was
    recomputed by the stiff pair (``simulator.stiff_fallback``; the counts are then the stiff
    pair's); decisions: ``(h, accept)`` of every attempt, (max_steps,) each, from the
    differentiable loop only (None otherwise)."""

    accepted: jax.Array
    rejected: jax.Array
    max_error_norm: jax.Array
    min_step: jax.Array
    stalled: jax.Array
    inaccurate: jax.Array
    stiff_rerun: jax.Array
    decisions: tuple | None = None


class _Carry(NamedTuple):
    """The loop's state between attempts: time, state (in the chart under FSAL), the first
    stage and signals at it (FSAL), the proposed step, the last accepted error norm (PI),
    metric accumulator, statistics, the sample slot or buffer, the index of the next sample,
    attempts so far, the pace check's marks (t and attempts at the end of the last window, and
    of the last ``_STALL_WINDOWS`` windows), halted; whether the next attempt
    starts from a kink (the last accepted step ended at one) and whether it is a step sent
    back to end at one (``ftsmc_jax.time_warp``)."""

    t: jax.Array
    y: object
    k1: object
    out: object
    h_prop: jax.Array
    norm_prev: jax.Array
    acc: object
    stats: StepStatistics
    samples: object
    k_next: jax.Array
    tries: jax.Array
    mark: tuple
    halted: jax.Array
    from_kink: jax.Array
    to_kink: jax.Array


def error_norm(error, y0, y1, tol: Tolerances):
    """RMS over every state component of ``error / (atol + rtol max(|y0|, |y1|))``."""
    parts = jax.tree_util.tree_leaves(jax.tree_util.tree_map(
        lambda e, a, b: (e / (tol.atol + tol.rtol * jnp.maximum(jnp.abs(a), jnp.abs(b))))**2,
        error, y0, y1))
    total = sum(jnp.sum(p) for p in parts)
    count = sum(p.size for p in parts)
    return jnp.sqrt(total / count)


#: the pace check: at the end of every ``_PACE_WINDOW`` attempts, a trajectory that advanced
#: less than ``_DEEP_STALL_PACE`` seconds per attempt over that window, or less than
#: ``_STALL_PACE`` over the last ``_STALL_WINDOWS`` windows, and at that pace cannot reach
#: t_final within its remaining attempts, halts, flagged ``stalled``. At 5e-8 s per attempt
#: one second of simulated time takes twice the default budget. Transient stiffness passes:
#: two torque-limited accuracy cases crawl for ~40,000 attempts at ~2.3e-7 s each (with
#: shorter dips below 1e-7) and then finish (116,000 and 136,000 attempts in all); the stalled
#: cases run at 5e-10 to 2.3e-8 s per attempt (tests/accuracy_cases.py, measured). Why two
#: paces: the comparison law [15] on the paper's 40 s crawls for 20,000-40,000 attempts each
#: time e' passes zero slowly, where its sig(e')^(2 - p/q) has an unbounded rate (every ~2.5 s;
#: measured with the step-size rule of Tolerances, with the check off: 10,000-attempt windows
#: down to 1.6e-8 s per attempt, 50,000-attempt windows no lower than 1.2e-7; 0.95 to 1.09
#: million attempts for the 40 s). One window at 5e-8 halted it, so a window alone must be
#: 10x slower to halt, and the 5e-8 pace must hold for 50,000 attempts. A heuristic, set on
#: those cases: a window of 2000 attempts and 1e-7 s halted one that would finish.
_PACE_WINDOW, _DEEP_STALL_PACE = 10_000, 5e-9
_STALL_PACE, _STALL_WINDOWS = 5e-8, 5
#: ... and the projection looks at most this many windows ahead, so that the check does not
#: depend on the horizon: on a 0.05 s run, "cannot reach t_final within max_steps" is false at
#: 1e-8 s per attempt, and a torque-limited batch crawled on for millions of attempts (measured:
#: 40 scenarios x 0.05 s, 50 N m, unfinished after 10 min). A crawling trajectory is now halted
#: within 10 windows of crawling (1 at the deep pace) unless it is at most 10 windows (< 5 ms
#: at the stall pace) from the end.
_PACE_GRACE = 10


#: a kink of the loop (a zero crossing of ``loop_kinks``) inside a step whose estimate passes,
#: more than this fraction of the step from either end, sends the step back to end at the kink.
#: Why: across a point where the right-hand side is only Hoelder-continuous (sig(S)^a2 of (9)
#: at S = 0) the pair's error estimate misses much of the error, by a factor that depends on
#: where the kink falls among the stages (measured, case 15 of the accuracy cases at rtol
#: 1e-11: one step straddling the S2 crossing made a velocity error of 3.3e-8 rad/s with an
#: error norm <= 1, 100 times the tolerance); with the kink at a step's end the estimate
#: misses far less (7x smaller errors on the accuracy cases at the default; BENCHMARKS.md,
#: error control). A kink within the margin moves the error by
#: about margin^(1 + a) of a straddling step's (the margin is a choice, not tuned).
_KINK_MARGIN = 0.05
#: ... and the error norm of an ungraded step next to a kink (one that crosses it inside the
#: margin, or ends or starts within the margin of it) is taken this many times larger. (The
#: steps measured below, which end at and start from a kink, are graded now.) Why: on either
#: side of a kink the solution's rate behaves like |t - t_k|^a (a = a2 for S, a1 for e), and
#: the pair's two solutions, built from the same stages, miss it alike, so their difference
#: underestimates the error. Measured (case 03 of the accuracy cases at rtol 1e-10, the S2
#: crossing at 4.58 ms, local errors against 2000 sub-steps): the step that ends exactly at
#: the crossing 6.1e-8 against an estimate of 1.2e-8 (5x), the steps from it 2.4e-8 against
#: 6.6e-10 (h = 2e-6 s) and 3.0e-9 against 8.2e-11 (h = 5e-7 s), 37x, both scaling like
#: h^1.5 (a2 = 0.5). So the error made at a kink was 5-40x the tolerance, by a factor that
#: depended on where the steps fell, and tightening the tolerance 10x cut a run's error by as
#: little as 1.8x; with the factor, 10x to 23x on the cases where the kinks dominated
#: (BENCHMARKS.md, "Error estimates next to the law's kinks").
#: The factor does not apply to a step at the floor: such a step is taken whatever its norm
#: and flags the trajectory when the norm is above 1, so the factor, a margin for choosing
#: steps, would flag steps whose estimate is within the tolerance. That is sound there:
#: across a kink the error a step can miss is bounded by the variation of the Hoelder term
#: over the step, which at h ~ 1e-14 s is of the order of atol. Measured (accuracy case 18
#: under RODAS, a corner of the clip 2e-15 s after an e2 crossing, which no step can land
#: on): floor steps with estimates of 0.4 and 0.8 flagged the run (scaled, 12 and 24), which
#: is within 3.7e-11 rad of DOP853 and Radau over 2 s (BENCHMARKS.md, "Steps forced at the
#: floor").
_KINK_SAFETY = 30.0
#: ... on a graded step (one that starts from or ends at a landed kink, ftsmc_jax.time_warp)
#: the estimate is sound (closed forms in time_warp's docstring) and the factor is this
#: instead; and such a step is sent back to land on a kink it crosses unless the kink is
#: within this fraction of either end, since a kink that the landing's linear interpolation
#: just missed would otherwise sit inside the warped step, where the warp does not help.
_GRADED_KINK_SAFETY = 1.0
_GRADED_KINK_MARGIN = 1e-3


#: the step floor is at least this many units in the last place of t: a shorter step does not
#: move t (t + h == t in the precision). Why: in float32 (eps 1.2e-7) the floor h_min = 1e-14
#: is far below what t resolves (9e-10 s at t = 9.5 ms), and a step landing on a kink less
#: than one unit ahead never reached it (measured: the torque-limited paper start under
#: RODAS in float32, its joint-2 command 1.5 N m from the limit and moving ~1e9 N m/s, stuck
#: at t = 9.533 ms for 20,000 attempts and halted by the pace check). In float64 the floor is
#: h_min up to t = 11 s.
_TIME_ULPS = 4


def kink_fraction(k0, k1):
    """The first zero crossing of the kink values ``k0 -> k1`` (at a step's start and end) as a
    fraction of the step, by linear interpolation; 1 where none changes sign (a value that
    starts at zero, as after a landed step, is no crossing)."""
    cross = (k0 * k1 < 0)
    theta = jnp.where(cross, k0 / jnp.where(cross, k0 - k1, 1.0), 1.0)
    return jnp.min(theta, initial=1.0)


def kink_adjacent(k0, k1, near):
    """Whether some kink value ``k0 -> k1`` (at a step's start and end) is zero inside the
    step or within ``near`` of its length before its start or after its end, by linear
    extrapolation, or is exactly zero at the start (as after a step landed on the kink): the
    step crosses a kink, ends at one or starts from one."""
    d = k0 - k1
    theta = k0 / jnp.where(d != 0, d, 1.0)
    return jnp.any((d != 0) & (theta >= -near) & (theta <= 1 + near)) | jnp.any(k0 == 0)


def loop_kinks(system: System, signals):
    """The values, from the signals at one instant, whose zero crossings are the loop's kinks:
    the law's (``Controller.kinks``) and, with a torque limit, ``|tau_command| - limit`` per
    joint, the clip's corners. Why the corners: there the loop's rate has a corner too, and
    on the torque-limited accuracy cases the error made at them did not follow the tolerance
    (BENCHMARKS.md, "Steps landed on the torque limit's corners")."""
    law = system.controller.kinks(signals)
    if not system.torque_limited:
        return law
    return jnp.concatenate([law, jnp.abs(signals.tau_command) - system.torque_limit])


def sample_count(t_final: float, save_every: float) -> int:
    """Samples of a run, t = 0 and t_final included."""
    return int(round(t_final / save_every)) + 1


class AdaptiveLoop(NamedTuple):
    """The error-controlled loop of one trajectory in pieces, each a pure function:
    ``start(system, scenario) -> carry``; ``attempt(system, scenario, carry, decision=None)
    -> (carry, (h, accept))``, one step attempt; ``going(carry)``, whether the trajectory
    needs more attempts; ``finish(system, scenario, carry, samples=None) -> Rollout``.
    ``make_adaptive_simulator`` runs them in a loop per trajectory; a study can also stream
    several scenarios through one lane (``ftsmc_jax.lane_queue``)."""

    start: object
    attempt: object
    going: object
    finish: object


def adaptive_loop(t_final: float, save_every: float,
                  metric_config: MetricConfig = MetricConfig(),
                  tolerances: Tolerances = Tolerances(), method: EmbeddedPair = DOPRI5, *,
                  save: bool = False, buffered: bool = False,
                  land_on_kinks: bool = True) -> AdaptiveLoop:
    """The pieces of the loop (:class:`AdaptiveLoop`) with the embedded pair ``method``
    (``ftsmc_jax.embedded_pairs``); ``buffered``: samples in a buffer carried by the loop (the
    scan of the differentiable loop) rather than one slot; ``land_on_kinks``: steps end at the
    loop's kinks (``loop_kinks``, ``_KINK_MARGIN``)."""
    steady_start = metric_config.steady_start(t_final)
    n_samples = sample_count(t_final, save_every)
    tol = tolerances
    k_err = method.error_order

    def frame(system: System, scenario: Scenario):
        """The plain loop ``f``, whether it runs first-same-as-last, and the coordinates the
        run carries: ``(rhs, enter, leave)``."""
        f = lambda t, x: closed_loop_rhs(system, scenario, t, x)  # noqa: E731
        chart = system.controller.uses_surface_chart
        # FSAL: the last stage of an accepted step is the first of the next, which holds when
        # the next step is taken in the same coordinates. Without a torque limit the chart is
        # the same for the whole run (gamma = 1/(1 + dM)), so the loop carries the chart state
        # and leaves the chart only for the samples and the end. With a limit the chart
        # follows the clipping at each step's start and the first stage is recomputed.
        fsal = not (chart and system.torque_limited)
        if chart and fsal:
            return f, fsal, run_chart(system, scenario)
        same = lambda t, x: x  # noqa: E731
        return f, fsal, (f, same, same)

    def start(system: System, scenario: Scenario) -> _Carry:
        x0 = initial_state(system, scenario)
        dtype = scenario.q0.dtype
        zero_t = jnp.zeros((), dtype)
        _, _, (rhs_run, enter_run, _) = frame(system, scenario)
        y_start = enter_run(zero_t, x0)
        k_start, out0 = rhs_run(zero_t, y_start)
        zero_i = jnp.zeros((), jnp.int32)
        stats0 = StepStatistics(accepted=zero_i, rejected=zero_i,
                                max_error_norm=jnp.zeros((), dtype),
                                min_step=jnp.asarray(jnp.inf, dtype),
                                stalled=jnp.asarray(False), inaccurate=jnp.asarray(False),
                                stiff_rerun=jnp.asarray(False))
        samples0 = None
        if save and buffered:
            # NaN where no step reached a sample (a halted or budget-exhausted trajectory)
            samples0 = jax.tree_util.tree_map(
                lambda a: jnp.full((n_samples,) + a.shape, jnp.nan, a.dtype).at[0].set(a), out0)
        elif save:
            samples0 = out0            # the slot of the sample being waited for
        # without FSAL the carried first stage is unused (recomputed in each attempt's chart)
        no = jnp.asarray(False)
        return _Carry(zero_t, y_start, k_start, out0, jnp.asarray(tol.h_first, dtype),
                      jnp.ones((), dtype), metrics_init(out0), stats0, samples0,
                      jnp.asarray(1, jnp.int32), zero_i, (zero_t, zero_i, zero_t, zero_i),
                      no, no, no)

    def attempt(system: System, scenario: Scenario, carry: _Carry, decision=None):
        (t, y_c, k1_c, out_c, h_prop, norm_prev, acc, stats, samples, k_next, tries,
         mark, halted, from_kink, to_kink) = carry
        dtype = t.dtype
        t_end = jnp.asarray(t_final, dtype)
        h = jnp.minimum(jnp.minimum(h_prop, jnp.asarray(save_every, dtype)), t_end - t)
        if save:
            # A step writes at most one sample, so none may pass two sample times. Within
            # save_every it can: the times k * save_every in the precision are not evenly
            # spaced, and t, a sum of steps, runs ahead of them (in float32 from t = 8 s by
            # 4e-7 s a step of 1e-3 s). The cap binds only there; in float64 it did not bind
            # on the paper's runs (the same bytes).
            h = jnp.minimum(h, (k_next + 1).astype(dtype) * save_every - t)
        if decision is not None:
            h = decision[0]
        _, fsal, (rhs_run, _, leave_run) = frame(system, scenario)
        if fsal:
            rhs, y, leave, k1, out_start = rhs_run, y_c, leave_run, k1_c, out_c
        else:
            rhs, y, leave = enter_chart(system, scenario, t, y_c)
            k1, out_start = rhs(t, y)
        # graded steps at the kinks the loop lands on (time_warp), for the laws that ask for
        # them (Controller.grades_kinks): with them, the pace check halted the comparison law
        # [15] with K = 100 on the paper's 40 s (`reproduce`; not analysed further)
        graded = land_on_kinks and method.warpable and system.controller.grades_kinks
        warp = None
        if graded:
            warp = TimeWarp.of(from_kink, to_kink, dtype)
            step = method.step(rhs, t, y, h, k1, warp)
        else:
            step = method.step(rhs, t, y, h, k1)
        y1, err, out_end = step.y1, step.error, step.out_end
        norm = jax.lax.stop_gradient(error_norm(err, y, y1, tol))
        finite = jnp.isfinite(norm)       # the kink's factor below is finite: it stays so
        estimate_ok = finite & (norm <= 1.0)     # before any kink's factor
        kinks0 = loop_kinks(system, out_start)
        kinks1 = loop_kinks(system, out_end)
        # the floor: h_min, or where the precision cannot tell t + h from t (_TIME_ULPS)
        floor = jnp.maximum(jnp.asarray(tol.h_min, dtype),
                            _TIME_ULPS * jnp.finfo(dtype).eps * jnp.abs(t))
        at_floor = h <= floor
        if land_on_kinks:
            # the estimate next to a kink is too small (_KINK_SAFETY); a step at the floor,
            # which is taken whatever its norm, is judged by the estimate alone
            near = jax.lax.stop_gradient(kink_adjacent(kinks0, kinks1, _KINK_MARGIN))
            safety = _KINK_SAFETY
            if graded:
                safety = jnp.where(warp.graded, _GRADED_KINK_SAFETY, _KINK_SAFETY)
            norm = norm * jnp.where(near & ~at_floor, safety, 1.0)
        accept = (finite & (norm <= 1.0)) | at_floor
        # a kink of the loop inside the step (_KINK_MARGIN): retry with the step ending at it;
        # a decision like the step size, so held constant under differentiation
        theta = jax.lax.stop_gradient(kink_fraction(kinks0, kinks1))
        margin = _KINK_MARGIN
        if graded:
            margin = jnp.where(warp.graded, _GRADED_KINK_MARGIN, _KINK_MARGIN)
        # Landing is judged by the pair's own estimate, not by the scaled norm: the step
        # is not taken, the step that ends at the kink is, and it is judged when tried.
        # Judged by the scaled norm, a step with the kink inside was shrunk again and
        # again with the kink still inside, and landed on it at last from the same start
        # (measured: ~4 % of a study's attempts; BENCHMARKS.md, optimisation log 26).
        land = (estimate_ok & (theta > margin) & (theta < 1 - margin) & ~at_floor
                & land_on_kinks)
        accept = accept & ~land
        if decision is not None:
            accept = decision[1]
        # PI proposal after an accepted step; a plain shrink after a rejected one
        safe_norm = jnp.where(finite, jnp.maximum(norm, 1e-10), 1e10)
        grow = (tol.safety * safe_norm ** (-(tol.pi_integral / k_err))
                * norm_prev ** (tol.pi_proportional / k_err))
        shrink = tol.safety * safe_norm ** (-1 / k_err)
        factor = jnp.clip(jnp.where(accept, grow, jnp.minimum(shrink, 1.0)),
                          tol.factor_min, tol.factor_max)
        h_next = jnp.maximum(jnp.where(land, theta * h, h * factor), floor)
        t1 = t + h
        new_acc = metrics_update_interval(metric_config, steady_start, acc, t, t1,
                                          out_start, out_end, y1)
        new_stats = StepStatistics(
            accepted=stats.accepted + 1, rejected=stats.rejected,
            max_error_norm=jnp.maximum(stats.max_error_norm, jnp.where(finite, norm,
                                                                       jnp.inf)),
            min_step=jnp.minimum(stats.min_step, h),
            stalled=stats.stalled, stiff_rerun=stats.stiff_rerun,
            inaccurate=stats.inaccurate | (at_floor & ~(finite & (norm <= 1.0))))
        active = (t < t_end) & ~halted
        take = active & accept
        new_samples, new_k = samples, k_next
        if save:
            # one sample per accepted step that passes its time, from its dense output; one
            # at the step's very start as well (theta 0): the cap above lets a step end on
            # the next sample's time, which the step after it writes (asking for ts > t left
            # that sample unwritten, and every later one NaN)
            ts = k_next.astype(dtype) * save_every
            # a sample time rounded past the step's end counts as reached: 1e-12 relative,
            # or 4 ulps in float32, where 12,000 x 1e-3 rounds to 1 ulp past 12 s and the
            # last sample of a 12 s run was never written
            slack = max(1e-12, 4 * float(jnp.finfo(dtype).eps))
            write = take & (ts <= t1 * (1 + slack)) & (k_next < n_samples)
            theta_s = jnp.clip((ts - t) / h, 0.0, 1.0)
            y_s = method.dense(y, y1, step.dense, h, theta_s)
            if warp is not None:
                # a graded step's sample from the Hermite interpolant in t (time_warp)
                y_s = tree_select(warp.graded,
                                  hermite(y, y1, k1, step.k_end, h, theta_s), y_s)
            out_s = rhs(ts, y_s)[1]
            if buffered:
                # one entry of the buffer is written (not a select over all of it)
                idx = jnp.minimum(k_next, n_samples - 1)
                new_samples = jax.tree_util.tree_map(
                    lambda buf, v: buf.at[idx].set(jnp.where(write, v, buf[idx])),
                    samples, out_s)
            else:
                new_samples = tree_select(write, out_s, samples)
            new_k = k_next + write.astype(k_next.dtype)
        t_out = jnp.where(take, jnp.where(t_end - t1 <= 1e-12 * t_final, t_end, t1), t)
        y_next = y1 if fsal else leave(t1, y1)
        # the pace check (module docstring): at the end of each window of attempts
        t_mark, tries_mark, t_long, tries_long = mark
        tries1 = tries + active.astype(tries.dtype)
        window_done = active & (tries1 - tries_mark >= _PACE_WINDOW)
        long_done = window_done & (tries1 - tries_long >= _STALL_WINDOWS * _PACE_WINDOW)
        budget = jnp.minimum(tol.max_steps - tries1, _PACE_GRACE * _PACE_WINDOW).astype(dtype)

        def too_slow(t_from, tries_from, limit):
            pace = (t_out - t_from) / jnp.maximum(tries1 - tries_from, 1).astype(dtype)
            return (pace < limit) & ((t_end - t_out) > pace * budget)
        stall = ((window_done & too_slow(t_mark, tries_mark, _DEEP_STALL_PACE))
                 | (long_done & too_slow(t_long, tries_long, _STALL_PACE)))
        mark = (jnp.where(window_done, t_out, t_mark),
                jnp.where(window_done, tries1, tries_mark),
                jnp.where(long_done, t_out, t_long),
                jnp.where(long_done, tries1, tries_long))
        stats_out = tree_select(take, new_stats, stats.replace(
            rejected=stats.rejected + (active & ~accept).astype(stats.rejected.dtype)))
        stats_out = stats_out.replace(stalled=stats_out.stalled | stall,
                                      inaccurate=stats_out.inaccurate | stall)
        carry_out = _Carry(t_out, tree_select(take, y_next, y_c),
                           tree_select(take, step.k_end, k1_c) if fsal else k1_c,
                           tree_select(take, out_end, out_c) if fsal else out_c,
                           jnp.where(active, h_next, h_prop),
                           jnp.where(take, jnp.maximum(safe_norm, 1e-4), norm_prev),
                           tree_select(take, new_acc, acc), stats_out, new_samples, new_k,
                           tries1, mark, halted | stall,
                           # the next attempt: from a kink after an accepted landing (and
                           # still from it after a rejection), to a kink after a landing
                           jnp.where(take, to_kink, from_kink) if graded else from_kink,
                           (active & land) if graded else to_kink)
        return carry_out, (h, accept)

    def going(c: _Carry):
        return (c.t < jnp.asarray(t_final, c.t.dtype)) & ~c.halted & (c.tries < tol.max_steps)

    def finish(system: System, scenario: Scenario, carry: _Carry, samples=None) -> Rollout:
        f, fsal, (_, _, leave_run) = frame(system, scenario)
        t, y, acc, stats = carry.t, carry.y, carry.acc, carry.stats
        x = leave_run(t, y) if fsal else y
        stats = stats.replace(inaccurate=stats.inaccurate | (t < jnp.asarray(t_final, t.dtype)))
        _, out_final = f(t, x)
        acc = acc.replace(finite=acc.finite & jnp.all(jnp.isfinite(out_final.q))
                          & jnp.all(jnp.isfinite(out_final.tau)))
        metrics = metrics_finalize(acc, steady_start, t_final)
        trajectory = None
        if save:
            # the last sample, when the step that ended on t_final wrote the one before it
            # (a step ended on that one's time: the sample cap in ``attempt``), is the end's
            pending = (carry.k_next == n_samples - 1) & (t >= jnp.asarray(t_final, t.dtype))
            samples = jax.tree_util.tree_map(
                lambda buf, v: buf.at[-1].set(jnp.where(pending, v, buf[-1])),
                samples, out_final)
            times = jnp.arange(n_samples, dtype=t.dtype) * save_every
            trajectory = Trajectory(t=times, outputs=samples)
        return Rollout(metrics=metrics, final_state=x, trajectory=trajectory, steps=stats)

    return AdaptiveLoop(start, attempt, going, finish)


def make_adaptive_simulator(t_final: float, save_every: float,
                            metric_config: MetricConfig = MetricConfig(),
                            tolerances: Tolerances = Tolerances(),
                            method: EmbeddedPair = DOPRI5, *, save: bool = False,
                            differentiable: bool = False, replay: bool = False):
    """A pure ``run(system, scenario) -> Rollout`` integrated with error control (module
    docstring). The Rollout's ``steps`` holds the :class:`StepStatistics`.

    ``differentiable``: the scan over ``max_steps`` attempts; its StepStatistics also hold the
    ``decisions`` taken, ``(h, accept)`` per attempt. ``replay``: ``run(system, scenario,
    decisions)`` takes exactly those steps instead of choosing them: the function whose
    derivative the differentiable loop computes (the decisions held constant), so that a
    finite difference can check it."""
    n_samples = sample_count(t_final, save_every)
    buffered = differentiable or replay     # samples in a buffer carried by the scan
    # The differentiable loop does not land on kinks: a stage on one (S ~ 0) puts the
    # unbounded rate of sig(S)^a2 into the pathwise derivative of the step, which central
    # differences then cannot follow (measured: 2.9e-2 relative against 1e-4 without landing,
    # tests/test_adaptive.py); it keeps the error estimate's blind spot there instead.
    loop = adaptive_loop(t_final, save_every, metric_config, tolerances, method, save=save,
                         buffered=buffered, land_on_kinks=not buffered)
    tol = tolerances

    def run(system: System, scenario: Scenario, replayed=None) -> Rollout:
        if replay and replayed is None:
            raise TypeError("a replaying simulator needs the decisions to replay")
        carry = loop.start(system, scenario)
        out0 = carry.out
        step = lambda c: loop.attempt(system, scenario, c)[0]  # noqa: E731
        decisions, samples = None, None
        if differentiable or replay:
            # prevent_cse=False: inside a scan the remat needs no CSE barrier (jax.checkpoint)
            body = jax.checkpoint(lambda c, d: loop.attempt(system, scenario, c, d),
                                  prevent_cse=False)
            carry, decisions = jax.lax.scan(body, carry, replayed, length=tol.max_steps)
        elif save and n_samples > 1:
            # one while loop per sample interval, the sample a scan output: under vmap a
            # buffer written at a per-lane index inside one while loop is copied at every
            # attempt (measured: 25x slower over 8 s, growing with t_final). The last
            # interval's loop runs on to the end of the trajectory: one loop in the program,
            # so the attempt is compiled once (a second loop for the rest compiled it twice).
            last = n_samples - 1

            def interval(c, k):
                c = jax.lax.while_loop(
                    lambda c: loop.going(c) & ((c.k_next <= k) | (k == last)), step, c)
                sample = jax.tree_util.tree_map(
                    lambda v: jnp.where(c.k_next > k, v, jnp.nan).astype(v.dtype), c.samples)
                return c, sample
            carry, later = jax.lax.scan(interval, carry,
                                        jnp.arange(1, n_samples, dtype=jnp.int32))
            samples = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]),
                                             out0, later)
        else:
            carry = jax.lax.while_loop(loop.going, step, carry)
            if save:                        # a single sample, at t = 0
                samples = jax.tree_util.tree_map(lambda a: a[None], out0)
        if save and buffered:
            samples = carry.samples
        rollout = loop.finish(system, scenario, carry, samples)
        if differentiable and not replay:
            rollout = rollout.replace(steps=rollout.steps.replace(decisions=decisions))
        return rollout

    return run


def method_from_config(cfg: dict) -> EmbeddedPair:
    """The embedded pair of ``simulation.method``."""
    return PAIRS[cfg["simulation"]["method"]]


def tolerances_from_config(cfg: dict) -> Tolerances:
    s = cfg["simulation"]
    return Tolerances(rtol=s["rtol"], atol=s["atol"], max_steps=s["max_steps"],
                      h_first=s["dt_first"])
