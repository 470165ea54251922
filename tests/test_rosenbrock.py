"""The Rosenbrock pair RODAS (``simulation.method = "rodas4"``, and the explicit pair's stiff
fallback): its orders on a closed form, its L-stability on a stiff closed form where the
explicit pair cannot step, and the stiff torque-limited loop against scipy's implicit Radau
where the explicit pair stalls."""
import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from accuracy_cases import all_cases, integrate
from ftsmc_jax.embedded_pairs import DOPRI5, RODAS4


def _slopes(e):
    return np.log2(np.asarray(e[:-1]) / np.asarray(e[1:]))


def test_rodas4_has_order_4_its_estimate_order_3_on_a_closed_form():
    """y' = y + cos(t) (y = (3 e^t + sin t - cos t) / 2): one step's error falls as h^5, the
    embedded estimate as h^4 and the dense output (order 3) as h^4 at mid-step."""
    rhs = lambda t, y: (y + jnp.cos(t), None)                           # noqa: E731
    exact = lambda t: (3 * jnp.exp(t) + jnp.sin(t) - jnp.cos(t)) / 2     # noqa: E731
    errs, ests, dens = [], [], []
    t0 = jnp.asarray(0.3)
    for h in (0.1, 0.05, 0.025):
        y0 = exact(t0)
        r = RODAS4.step(rhs, t0, y0, h, rhs(t0, y0)[0])
        errs.append(abs(float(r.y1 - exact(t0 + h))))
        ests.append(abs(float(r.error)))
        dens.append(abs(float(RODAS4.dense(y0, r.y1, r.dense, h, 0.5) - exact(t0 + h / 2))))
    assert all(4.6 < s < 5.5 for s in _slopes(errs)), errs
    assert all(3.6 < s < 4.5 for s in _slopes(ests)), ests
    assert all(3.6 < s < 4.6 for s in _slopes(dens)), dens


def test_rodas4_steps_a_stiff_closed_form_that_the_explicit_pair_cannot():
    """Prothero-Robinson, y' = lambda (y - sin t) + cos t with lambda = -1e9 (y = sin t):
    one RODAS step of 0.1 s lands on the solution with a small error estimate (L-stable and
    stiffly accurate); the Dormand-Prince step of the same size blows up."""
    lam = -1e9
    rhs = lambda t, y: (lam * (y - jnp.sin(t)) + jnp.cos(t), None)      # noqa: E731
    t0, h = jnp.asarray(0.5), 0.1
    y0 = jnp.sin(t0)
    r = RODAS4.step(rhs, t0, y0, h, rhs(t0, y0)[0])
    assert abs(float(r.y1 - jnp.sin(t0 + h))) < 1e-9
    assert abs(float(r.error)) < 1e-9
    explicit = DOPRI5.step(rhs, t0, y0, h, rhs(t0, y0)[0])
    assert not abs(float(explicit.y1 - jnp.sin(t0 + h))) < 1.0


#: accuracy case 16 over its first 0.1 s: the commanded torque starts far above the 50 N m
#: limit and the loop turns stiff within 25 ms (one joint clipped, the other not): scipy's
#: DOP853 and LSODA reach t = 0.024 s in 120 s; Radau solves it (STIFF_REFERENCE)
STIFF_LIMITED = dataclasses.replace(
    next(c for c in all_cases() if c.name.startswith("16-")), name="stiff-limited",
    t_final=0.1)
STIFF_TOLERANCE = 1e-6
#: Radau's tolerances for that reference: at rtol 1e-9 it is within 1.2e-10 rad of Radau at the
#: reference cases' rtol 1e-11, four decades inside STIFF_TOLERANCE, in 7 s instead of 46 s
#: (271,342 evaluations of the NumPy loop against 35,539; measured)
STIFF_REFERENCE = dict(rtol=1e-9, atol=1e-11)


@pytest.mark.slow
def test_a_stiff_run_is_recomputed_by_rodas4_and_matches_radau(tmp_path):
    """``ftsmc simulate`` on the stiff torque-limited start with the explicit pair (the
    default with a limit is RODAS itself): alone (``stiff_fallback = "none"``) it is halted
    by its pace check, flagged, and names the remedy; with its default fallback the run is
    recomputed by RODAS, unflagged, ``stiff_rerun``, and agrees with scipy's Radau (rtol
    1e-9, ``STIFF_REFERENCE``) to 1e-6 rad."""
    from ftsmc_experiments.cli import main

    ref = integrate(STIFF_LIMITED, "Radau", **STIFF_REFERENCE)
    assert ref["ok"], ref["message"]
    runs = {}
    explicit_pair = ["simulation.method='dopri5'"]
    for name, extra in (("none", [*explicit_pair, "simulation.stiff_fallback='none'"]),
                        ("fallback", explicit_pair)):
        sets = [a for o in [*STIFF_LIMITED.overrides(), *extra] for a in ("--set", o)]
        assert main(["simulate", *sets, "--no-plots", "--out", str(tmp_path / name)]) == 0
        runs[name] = (json.loads((tmp_path / name / "metrics.json").read_text())["integration"],
                      np.load(tmp_path / name / "trajectory.npz")["q"])
    explicit, _ = runs["none"]
    assert explicit["stalled"] and explicit["inaccurate"] and "rodas4" in explicit["remedy"]
    implicit, q = runs["fallback"]
    assert implicit["method"] == "rodas4" and implicit["stiff_rerun"]
    assert not implicit["inaccurate"] and "remedy" not in implicit
    err = float(np.abs(q - ref["q"]).max())
    print(f"\nstiff torque-limited 0.1 s: rodas4 {implicit['accepted_steps']} steps "
          f"({implicit['rejected_steps']} rejected) after {implicit['explicit_attempts']} "
          f"explicit attempts, max |q - q_Radau| = {err:.2e}")
    assert err <= STIFF_TOLERANCE


def test_a_stalled_run_names_the_stiff_pair_only_where_nothing_recomputed_it():
    from ftsmc_jax.simulator import stiff_remedy

    none = {"method": "dopri5", "stiff_fallback": "none"}
    assert stiff_remedy(none, 0) is None
    assert "simulation.method=rodas4" in stiff_remedy(none, 3)
    assert stiff_remedy({**none, "stiff_fallback": "rodas4"}, 3) is None   # recomputed
    assert stiff_remedy({**none, "method": "rodas4"}, 3) is None     # nothing more to name


@pytest.mark.slow
def test_rodas4_runs_in_float32():
    """The torque-limited start over 0.05 s in float32 (rtol 1e-5) stays within 1e-5 rad of
    float64 (measured 6.7e-7), unflagged."""
    import jax

    from ftsmc_jax import build_setup, resolve_config
    from ftsmc_jax.simulator import simulator

    qs = {}
    for precision in ("float64", "float32"):
        setup = build_setup(resolve_config(overrides=[
            "simulation.method=rodas4", f"simulation.precision={precision}",
            "simulation.t_final=0.05", "controller.torque_limit=50.0"]))
        r = jax.jit(simulator(setup, save=True))(setup.system, setup.scenario)
        assert not bool(r.steps.inaccurate), precision
        qs[precision] = np.asarray(r.trajectory.outputs.q, np.float64)
    assert np.all(np.isfinite(qs["float32"]))
    assert np.abs(qs["float32"] - qs["float64"]).max() <= 1e-5
