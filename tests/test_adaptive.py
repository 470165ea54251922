"""Error-controlled integration (``simulation.method = "dopri5"``): the Dormand-Prince pair
against closed forms and independent references, its gradients against finite differences,
and the Monte Carlo promises kept under it."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from ftsmc_jax import build_setup, resolve_config
from ftsmc_jax.adaptive import _KINK_MARGIN, Tolerances, kink_adjacent, make_adaptive_simulator
from ftsmc_jax.closed_loop import closed_loop_rhs
from ftsmc_jax.embedded_pairs import dopri5_dense, dopri5_step
from ftsmc_jax.simulator import adaptive_pieces, simulator

DOPRI5 = ["simulation.method=dopri5"]


def test_one_step_has_order_5_and_its_estimate_order_4_on_a_closed_form():
    """y' = y + cos(t) (y = (3 e^t + sin t - cos t) / 2): the step's error falls as h^6 and
    the embedded estimate as h^5; the dense output (order 4) as h^5 at mid-step."""
    rhs = lambda t, y: (y + jnp.cos(t), None)                           # noqa: E731
    exact = lambda t: (3 * jnp.exp(t) + jnp.sin(t) - jnp.cos(t)) / 2     # noqa: E731
    errs, ests, dens = [], [], []
    for h in (0.1, 0.05, 0.025):
        y0 = exact(0.3)
        k1 = rhs(0.3, y0)[0]
        y1, est, _, _, ks = dopri5_step(rhs, 0.3, y0, h, k1)
        errs.append(abs(float(y1 - exact(0.3 + h))))
        ests.append(abs(float(est)))
        dens.append(abs(float(dopri5_dense(y0, y1, ks, h, 0.5) - exact(0.3 + h / 2))))

    def slope(e):
        return np.log2(e[0] / e[1]), np.log2(e[1] / e[2])

    assert all(5.5 < s < 6.5 for s in slope(errs)), errs
    assert all(4.5 < s < 5.5 for s in slope(ests)), ests
    assert all(4.5 < s < 5.8 for s in slope(dens)), dens


@pytest.mark.slow
def test_reaching_time_equals_the_exact_integral_of_the_reaching_law():
    """Ideal plant, |e0| from 1e-3 up to 3 rad: the first time |S_i| <= 1e-4, located between
    steps, equals the exact integral of (9) from the run's own S(0) within 1e-4 s."""
    from ftsmc_experiments.fixed_time import FixedTimeSpec, fixed_time_study

    # rtol 1e-8: on the ideal plant the loop ends on the non-Lipschitz point e = S = 0, where
    # the default 1e-10 takes ~3e5 steps per simulated second (docs/model.md §6). Horizon
    # 0.15 s: the exact reaching bound of (9) at the paper's gains is 0.136 s, so every start
    # reaches inside it (asserted: never_reached == 0), and the runs stop before e = S = 0,
    # where the steps are smallest (0.25 s cost 1.3x the time and 1 s twice that, with the
    # same errors)
    spec = FixedTimeSpec(n=8, e0_max=3.0, t_final=0.15, controllers=("ftsmc",),
                         overrides=tuple(DOPRI5 + ["simulation.rtol=1e-8"]))
    result = fixed_time_study(spec, log=lambda s: None)
    run = result["runs"]["ftsmc/ideal"]
    assert run["diverged"] == 0 and run["never_reached"] == 0
    assert run["exact_prediction_error"] <= 1e-4, run["exact_prediction_error"]


@pytest.mark.slow
def test_gradients_through_the_adaptive_loop_match_central_differences():
    """d ISE / d (k1..k5, alpha, beta) over 0.5 s from the paper's start, through the
    checkpointed scan over step attempts at the default tolerance: finite, and equal to
    central differences to 1e-4 relative (in the gradient's norm).

    The step-size decisions are held constant (stop_gradient on the error norm: the gradient
    of the solution on the step sequence taken). The finite differences are therefore taken
    on the same function: the loop replaying the recorded decisions. (Against the forward
    loop, whose steps move with the gains, they differ by ~1e-4: the gradient on one step
    sequence differs from that on another by that much at rtol 1e-10; measured.)"""
    from ftsmc_jax.adaptive import make_adaptive_simulator, tolerances_from_config

    base = build_setup(resolve_config(overrides=["simulation.t_final=0.5"]))
    attempts = jax.jit(simulator(base))(base.system, base.scenario).steps
    budget = int(attempts.accepted + attempts.rejected) + 50     # the scan's length
    setup = build_setup(resolve_config(overrides=[
        "simulation.t_final=0.5", f"simulation.max_steps={budget}"]))
    theta0, unravel = ravel_pytree(setup.system.gains)
    sim = setup.config["simulation"]
    args = (0.5, sim["save_every"], setup.metric_config, tolerances_from_config(setup.config))
    recording = make_adaptive_simulator(*args, differentiable=True)
    replaying = make_adaptive_simulator(*args, replay=True)

    def ise(theta):
        r = recording(setup.system.with_gains(unravel(theta)), setup.scenario)
        return jnp.sum(r.metrics.ise), r.steps.decisions

    (value, decisions), grad = jax.jit(jax.value_and_grad(ise, has_aux=True))(theta0)
    grad = np.asarray(grad)
    assert grad.shape == (14,) and np.all(np.isfinite(grad))
    replayed = jax.jit(lambda th: jnp.sum(replaying(
        setup.system.with_gains(unravel(th)), setup.scenario, decisions).metrics.ise))
    assert float(replayed(theta0)) == pytest.approx(float(value), rel=1e-14)
    # a 1e-6 relative step: on a fixed step sequence the ISE is only piecewise smooth in the
    # gains (a stage's error component that crosses zero as a gain moves puts the kink of
    # |e|^a1 into it); 1e-3..1e-5 steps straddle such kinks (measured: 2e-4 off at 0.1 s)
    eps = 1e-6 * np.maximum(1.0, np.abs(np.asarray(theta0)))
    fd = np.array([(float(replayed(theta0.at[i].add(eps[i])))
                    - float(replayed(theta0.at[i].add(-eps[i])))) / (2 * eps[i])
                   for i in range(14)])
    rel = np.linalg.norm(grad - fd) / np.linalg.norm(fd)
    print(f"\n0.5 s, {budget} attempts: |grad - fd| / |fd| = {rel:.1e}")
    assert rel <= 1e-4, (grad, fd)


def test_tightening_the_tolerance_converges_to_the_same_solution():
    """Paper start, 0.3 s: the distance to a solution at rtol 1e-11 falls with the tolerance
    (work-precision), and the step counts rise."""
    s = build_setup(resolve_config(overrides=DOPRI5 + ["simulation.t_final=0.3"]))

    def final(rtol):
        run = make_adaptive_simulator(0.3, 1e-3, s.metric_config,
                                      Tolerances(rtol=rtol, atol=rtol * 1e-2))
        r = jax.jit(run)(s.system, s.scenario)
        return np.asarray(r.final_state.q), int(r.steps.accepted)

    q_ref, _ = final(1e-11)
    (q6, n6), (q8, n8) = final(1e-6), final(1e-8)
    e6, e8 = np.max(np.abs(q6 - q_ref)), np.max(np.abs(q8 - q_ref))
    assert e8 < e6 / 5 and n8 > n6, (e6, e8, n6, n8)


@pytest.fixture(scope="module")
def narrow_runner(tmp_path_factory):
    from ftsmc_jax.montecarlo import MonteCarloSpec, StudyRunner

    spec = MonteCarloSpec(n=40, seed=9, t_final=0.02, keep=0, overrides=tuple(DOPRI5))
    cfg = spec.resolve()

    def make(chunk):   # one compiled program for every chunking (the runners share it)
        return StudyRunner(cfg, dataclasses.replace(spec, chunk=chunk),
                           tmp_path_factory.mktemp("narrow"), max_lanes=16)
    return make


def _in_chunks(runner, chunk):
    parts = [runner.evaluate(start, min(runner.n, start + chunk))
             for start in range(0, runner.n, chunk)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_monte_carlo_bytes_do_not_depend_on_the_chunks_under_error_control(narrow_runner):
    """Each trajectory has its own steps; chunks that straddle 16-lane slices still give the
    same scenarios.csv, which reports every trajectory's steps and flag."""
    whole = narrow_runner(40)
    expected = whole.csv_text(_in_chunks(whole, 40))
    assert "accepted_steps" in expected.splitlines()[0]
    for chunk in (7, 13):
        runner = narrow_runner(chunk)
        assert runner.csv_text(_in_chunks(runner, chunk)) == expected, chunk


def test_float32_runs_at_a_tolerance_it_can_resolve():
    """float32 stays float32 and follows float64 (rtol 1e-5: float32 cannot meet 1e-8)."""
    over = DOPRI5 + ["simulation.t_final=0.1", "simulation.rtol=1e-5", "simulation.atol=1e-7"]
    q = {}
    for precision in ("float32", "float64"):
        s = build_setup(resolve_config(overrides=over + [f"simulation.precision={precision}"]))
        r = jax.jit(simulator(s))(s.system, s.scenario)
        assert r.final_state.q.dtype == jnp.dtype(precision)
        assert not bool(r.steps.inaccurate) and not bool(r.metrics.diverged)
        q[precision] = np.asarray(r.final_state.q, float)
    np.testing.assert_allclose(q["float32"], q["float64"], atol=1e-3)


def test_event_times_between_steps_have_the_order_of_the_hermite_interpolant():
    """|e| = cos(t) leaves the band 0.3 inside one step [t0, t0 + h]: the located time's error
    falls as h^4 (the cubic Hermite interpolant of e), where the linear one's falls as h^2."""
    from types import SimpleNamespace

    from ftsmc_jax.metrics import _crossing, _hermite_crossing

    exact = float(np.arccos(0.3))
    herm, lin = [], []
    for h in (0.4, 0.2, 0.1):
        t0 = exact - 0.37 * h
        at = lambda t: SimpleNamespace(e=jnp.cos(t), de=-jnp.sin(t))   # noqa: E731
        herm.append(abs(float(_hermite_crossing(t0, t0 + h, at(t0), at(t0 + h), 0.3)) - exact))
        lin.append(abs(float(_crossing(t0, t0 + h, np.cos(t0), np.cos(t0 + h), 0.3)) - exact))
    assert all(3.5 < np.log2(a / b) < 4.8 for a, b in zip(herm, herm[1:])), herm
    assert all(1.5 < np.log2(a / b) < 2.5 for a, b in zip(lin, lin[1:])), lin
    assert herm[-1] < lin[-1] / 100


def test_a_step_is_next_to_a_kink_when_it_crosses_ends_at_or_starts_from_one():
    """``kink_adjacent``, whose steps get the scaled error norm (adaptive._KINK_SAFETY): the
    kink values' zero, by linear extrapolation, inside the step or within the margin of
    either end; not a value that moves away from zero or stays clear of it."""
    near = lambda k0, k1: bool(kink_adjacent(jnp.asarray(k0), jnp.asarray(k1), 0.05))  # noqa
    assert near([1.0], [-1.0])                 # crosses at the middle
    assert near([1.0], [0.03])                 # zero 3 % of the step after its end
    assert near([0.02], [1.0])                 # zero 2 % of the step before its start
    assert near([0.0, 5.0], [1.0, 4.0])        # starts on one (a landed step's end)
    assert not near([1.0], [0.1])              # zero 11 % after the end
    assert not near([0.1], [1.0])              # zero 11 % before the start
    assert not near([1.0, -2.0], [2.0, -3.0])  # moving away from zero
    assert not near([1.0], [1.0])              # constant, nonzero


def test_steps_end_at_the_torque_limits_corners():
    """Where a joint's commanded torque reaches the 50 N m limit the clip has a corner: every
    accepted step that passes one passes it within the landing margin of one of its ends
    (adaptive.loop_kinks). Unlanded, this start's steps pass two of its three corners at
    34-40 % of a step (measured)."""
    limit = 50.0
    s = build_setup(resolve_config(overrides=DOPRI5 + [
        "simulation.t_final=0.05", f"controller.torque_limit={limit}",
        "disturbance.amplitude=4.14", "plant.mass_error=-0.28", "plant.coriolis_error=0.023",
        "plant.gravity_error=-0.29", "initial.q=[0.3, -0.4]", "initial.dq=[0.07, 0.0]"]))
    loop = adaptive_pieces(s)

    def attempts(system, scenario):
        def body(c, _):
            c = loop.attempt(system, scenario, c)[0]
            return c, (c.t, c.y)
        return jax.lax.scan(body, loop.start(system, scenario), None, length=4000)[1]

    t, y = jax.jit(attempts)(s.system, s.scenario)
    signals = jax.jit(jax.vmap(lambda t, x: closed_loop_rhs(s.system, s.scenario, t, x)[1]))(t, y)
    command, t = np.asarray(signals.tau_command), np.asarray(t)
    # the signal is the torque before the limit: the applied one is its clip
    np.testing.assert_array_equal(np.asarray(signals.tau), np.clip(command, -limit, limit))
    ends = np.concatenate([[True], np.diff(t) > 0])          # the accepted steps' ends
    k = np.abs(command)[ends] - limit
    a, b = k[:-1], k[1:]
    crossing = a * b < 0
    theta = a[crossing] / (a[crossing] - b[crossing])
    assert crossing.sum() >= 3 and t[-1] > 5e-3, (crossing.sum(), t[-1])
    assert np.all((theta <= _KINK_MARGIN) | (theta >= 1 - _KINK_MARGIN)), theta


def test_a_step_forced_at_the_floor_is_judged_by_the_estimate():
    """Joint 2 starts exactly on its reference and moving (e2 = 0, e2' = 1 rad/s) under the
    50 N m limit. There the singular part of (10) is taken as zero, so the first stage sees
    an unclipped torque that a moment later is past the limit: both pairs fall to the step
    floor, next to the e2 kink. Their estimates there are within the tolerance, so neither
    run is flagged, and the two pairs agree. With the 30x factor next to a kink applied to
    the floor step as well, RODAS's run was flagged (estimate 0.33, judged as 10)."""
    from ftsmc_jax.reference import reference

    limit = 50.0
    plain = build_setup(resolve_config(overrides=[f"controller.torque_limit={limit}"]))
    qd, dqd, _ = map(np.asarray, reference(plain.system.reference, jnp.asarray(0.0)))
    start = [f"initial.q=[{float(qd[0] + 0.01)!r}, {float(qd[1])!r}]",
             f"initial.dq=[{float(dqd[0])!r}, {float(dqd[1] + 1.0)!r}]"]
    finals = []
    for method in ("dopri5", "rodas4"):
        s = build_setup(resolve_config(overrides=start + [
            f"controller.torque_limit={limit}", "simulation.t_final=0.001",
            f"simulation.method={method}"]))
        r = jax.jit(simulator(s))(s.system, s.scenario)
        assert float(r.steps.min_step) <= Tolerances().h_min, (method, r.steps.min_step)
        assert not bool(r.steps.inaccurate), (method, r.steps.max_error_norm)
        assert float(r.steps.max_error_norm) <= 1.0, method
        finals.append(np.concatenate([np.asarray(r.final_state.q),
                                      np.asarray(r.final_state.dq)]))
    np.testing.assert_allclose(finals[0], finals[1], rtol=0, atol=1e-9)


def test_a_trajectory_whose_steps_collapse_is_halted_and_flagged():
    """A torque-limited start whose loop turns stiff (one joint clipped, the other not: the
    step size falls to ~5e-10 s): the pace check halts it within a few windows of attempts,
    flagged stalled and inaccurate, its samples after the halt NaN; a gentle start of the
    same structure is not flagged. The budget is 1e9 attempts, so that the check must not
    depend on it: at ~5e-10 s per attempt the remaining 0.05 s "fits" in 1e9 attempts."""
    over = DOPRI5 + ["simulation.t_final=0.05", "controller.torque_limit=50.0",
                     "simulation.max_steps=1000000000",
                     "disturbance.amplitude=4.14", "plant.mass_error=-0.28",
                     "plant.coriolis_error=0.023", "plant.gravity_error=-0.29"]
    stiff = build_setup(resolve_config(overrides=over + [
        "initial.q=[0.895, -0.626]", "initial.dq=[-0.924, 0.131]"]))
    gentle = build_setup(resolve_config(overrides=over + [
        "initial.q=[0.05, 0.2]", "initial.dq=[0.07, 0.0]"]))
    run = jax.jit(simulator(stiff, save=True))
    r = run(stiff.system, stiff.scenario)
    # two loops in the program: the scan over the sample intervals and, in it, the attempts
    # (the last interval's runs on to the end: the attempt is compiled once)
    assert run.lower(stiff.system, stiff.scenario).compile().as_text().count(" while(") == 2
    attempts = int(r.steps.accepted + r.steps.rejected)
    assert bool(r.steps.stalled) and bool(r.steps.inaccurate), attempts
    assert attempts <= 30_000        # halted, not carried to max_steps
    q = np.asarray(r.trajectory.outputs.q)
    assert np.isnan(q[-1]).all() and np.isfinite(q[0]).all()
    g = run(gentle.system, gentle.scenario)
    assert not bool(g.steps.stalled) and not bool(g.steps.inaccurate)
    assert np.isfinite(np.asarray(g.trajectory.outputs.q)).all()


@pytest.mark.slow
def test_a_transient_crawl_is_not_halted():
    """The comparison law [15] on the paper's scenario crawls where e' passes zero slowly (its
    sig(e')^(2 - p/q) has an unbounded rate there): its first crawl, at t = 3.409 s, takes
    ~20,000 attempts at down to ~2e-8 s each over a window of 10,000, and then the steps grow
    again. The pace check lets it through (halted there, the paper's 40 s run lost [15]'s
    steady state); the collapse of the test above is still halted."""
    setup = build_setup(resolve_config(overrides=DOPRI5 + [
        "controller.kind=ntsmc", "simulation.t_final=3.45", "simulation.stiff_fallback='none'"]))
    r = jax.jit(simulator(setup))(setup.system, setup.scenario)
    attempts = int(r.steps.accepted + r.steps.rejected)
    assert not bool(r.steps.stalled) and not bool(r.steps.inaccurate), attempts
    assert attempts > 50_000     # the crawl was there: more than the halted run's attempts


def test_each_command_gets_the_integration_its_measurements_chose():
    """simulate, reproduce and montecarlo: error control at rtol 1e-10 (float32 1e-5);
    fixed-time and tune: the fixed grid, unless the configuration names the method."""
    from ftsmc_experiments.fixed_time import FixedTimeSpec
    from ftsmc_jax.montecarlo import MonteCarloSpec
    from ftsmc_tuning.study import TuneSpec, resolved_config

    sim = resolve_config()["simulation"]
    assert (sim["method"], sim["rtol"], sim["atol"]) == ("dopri5", 1e-10, 1e-12)
    assert resolve_config(overrides=["simulation.precision=float32"])["simulation"]["rtol"] == 1e-5
    assert MonteCarloSpec(n=4).resolve()["simulation"]["method"] == "dopri5"
    assert FixedTimeSpec().resolve()["simulation"]["method"] == "rk4"
    assert resolved_config(TuneSpec())["simulation"]["method"] == "rk4"
    chosen = ("simulation.method=dopri5",)
    assert FixedTimeSpec(overrides=chosen).resolve()["simulation"]["method"] == "dopri5"
    assert resolved_config(TuneSpec(overrides=chosen))["simulation"]["method"] == "dopri5"


def test_float32_samples_lie_at_their_times_over_a_long_horizon():
    """Past t = 8 s a float32 clock, a sum of steps, runs ahead of the sample times k *
    save_every (4e-7 s a step of 1e-3 s), so a step could pass two of them: one sample was
    then never written, and every later one was NaN (from t = 10.3 s on the paper's run).
    Each sample's reference angle must be the reference at its own time."""
    from ftsmc_jax.reference import reference

    s = build_setup(resolve_config(overrides=DOPRI5 + [
        "simulation.precision=float32", "simulation.t_final=12", "controller.kind=ftsmc"]))
    r = jax.jit(simulator(s, save=True))(s.system, s.scenario)
    q_ref = np.asarray(r.trajectory.outputs.q_ref)
    assert np.all(np.isfinite(q_ref)) and np.all(np.isfinite(np.asarray(r.trajectory.outputs.q)))
    times = np.arange(q_ref.shape[0]) * s.config["simulation"]["save_every"]
    want = np.stack([np.asarray(reference(s.system.reference, jnp.float32(t))[0]) for t in
                     times[::97]])
    # float32 rounding of the time (1e-6 s at 12 s) and of the sine, not a step's 1e-3 s
    np.testing.assert_allclose(q_ref[::97], want, atol=1e-6)
