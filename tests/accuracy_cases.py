"""The accuracy cases of the error-control work and their scipy references.

26 cases of the proposed law (``ftsmc-rbf``) over 2 s: 24 seeded random ones (cases 0-7 paper
gains, 8-15 other gains, 16-23 the 50 N m torque limit with the paper's gains) and two named
sensitive ones; and, apart from them, two scenarios of the default Monte Carlo study with
their drawn multisine forces (``STUDY_OUTLIERS``). Each case gives the ftsmc_jax
configuration overrides (:meth:`Case.overrides`) and the keyword arguments of the
independent NumPy loop (:meth:`Case.reference_kwargs`, for ``reference_loop.make_rhs``).

:func:`reference_solution` integrates a case with scipy on the NumPy loop and returns q at
t = 0, 1 ms, ..., t_final. Results are cached as .npz files in ``$FTSMC_REFERENCE_CACHE``
(default: one temporary directory per process), keyed by a hash of the case, the method and
its settings, and the source of ``reference_loop.py`` (so an edit of the loop never reuses a
stale result). :func:`reference_solutions` computes many at once on at most 2 processes.

A solve that fails or runs past ``$FTSMC_REFERENCE_MAX_SECONDS`` (300) is cached as failed
(``ok`` False, with the message and the time reached; delete its file to retry). Where one of
the two methods fails, :func:`references_with_fallback` adds LSODA, then, on a case without a
torque limit, Radau and DOP853 in the surface chart's coordinates (``reference_loop.py``,
``chart=True``: the |e|^(a1-1) term that stops them in plain coordinates cancelled), and on a
torque-limited case the implicit methods with a looser absolute tolerance on the rates than
on q (``METHODS``); :func:`reference_pair` takes the first two that succeed with different
scipy methods. Run as a script to fill the cache and print timings::

    FTSMC_REFERENCE_CACHE=/tmp/ftsmc-refs python tests/accuracy_cases.py [--processes 2]

This module does not import ftsmc_jax.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import pathlib
import tempfile
import time

import numpy as np

try:
    from reference_loop import PAPER, initial_vector, make_rhs, velocity
except ImportError:    # imported as tests.accuracy_cases
    from .reference_loop import PAPER, initial_vector, make_rhs, velocity

#: the seed of the random cases (fixed: the cached references are keyed by the cases' values)
CASE_SEED = 20260112
HORIZON = 2.0
SAMPLE = 1e-3                       # s between reference samples
TORQUE_LIMIT = 50.0                 # N m, cases 16-23 and "torque-limited"
PLANT_ERROR = 0.3                   # plant errors uniform in [-0.3, 0.3]
FORCE_MAX = 5.0                     # N, force amplitude uniform in [0, 5]
E0_MAX, DE0_MAX = 1.0, 1.0          # rad, rad/s: per component, around the reference's start
#: the paper's reference at t = 0: q_d = (0.14 sin(t/2), 0.14 cos(t/2))
Q_REF0 = (0.0, 0.14)
DQ_REF0 = (0.07, 0.0)

GAIN_KEYS = ("k1", "k2", "k3", "k4", "k5")
EXPONENT_KEYS = (("alpha1", "a1"), ("beta1", "b1"), ("alpha2", "a2"), ("beta2", "b2"))

#: scipy settings per method: the primary reference and two independent second opinions
METHODS = {
    "DOP853": dict(rtol=1e-12, atol=1e-14, first_step=1e-12),
    "Radau": dict(rtol=1e-11, atol=1e-13, first_step=1e-12),
    "LSODA": dict(rtol=1e-12, atol=1e-14, first_step=1e-12),
    # the same two methods on the surface chart's coordinates (reference_loop.py): for the
    # cases without a torque limit whose |e|^(a1-1) term stops them in plain coordinates
    "Radau+chart": dict(rtol=1e-11, atol=1e-13, first_step=1e-12),
    "DOP853+chart": dict(rtol=1e-12, atol=1e-14, first_step=1e-12),
    # the implicit methods with a looser absolute tolerance on the rates, filter and weights
    # than on q (atol = (q, the rest)), for the torque-limited cases: with one joint clipped
    # the free joint's torque is the difference of two ~1e9 N m terms (k5 S^b2), its rate is
    # fixed by the rounding only to ~1e-14 rad/s, and the Newton iteration's test (a fraction
    # of atol + rtol |y|) then fails on every other step at h ~ 1e-10 s with atol 1e-13
    # (measured on cases 16, 17, 19 and 21: Radau, LSODA and BDF crawl or run past their
    # time; with these settings each solves the 2 s in 2-40 s)
    "Radau+vatol": dict(rtol=1e-11, atol=(1e-13, 1e-10), first_step=1e-12),
    "LSODA+vatol": dict(rtol=1e-13, atol=(1e-15, 1e-11), first_step=1e-12),
    "BDF+vatol": dict(rtol=1e-13, atol=(1e-15, 1e-11), first_step=1e-12),
}
CHART = "+chart"
VATOL = "+vatol"


def base_method(method: str) -> str:
    """The scipy method of a ``METHODS`` entry (its name before any ``+`` variant)."""
    return method.split("+")[0]
PRIMARY = "DOP853"
#: measured on "sensitive": Radau 7.8e-11 from DOP853 (LSODA 1.9e-8); Radau costs ~2-4x DOP853
SECONDARY = "Radau"


def _fmt(x: float) -> str:
    """A float in TOML syntax that reads back to the same double."""
    return repr(float(x))


def _vec(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


@dataclasses.dataclass(frozen=True)
class Case:
    """One accuracy case: initial state, plant errors (dM, dC, dG), paper-shape force amplitude
    ``A`` (N), optional gains (``None``: the paper's; else a tuple of (name, value) pairs with
    the config's names k1..k5 (per joint), alpha1, beta1, alpha2, beta2), torque limit (N m,
    0 = none), horizon. ``force_terms`` (None: the paper's shape): a study's multisine, per
    axis a tuple of ``(a, w, p)`` sine terms (N, rad/s, rad; ``force`` is then their
    amplitude ``A`` as the study drew it), set on the simulator's scenario by the tests
    (:meth:`force_arrays`); a configuration cannot name a drawn force."""

    name: str
    q0: tuple
    dq0: tuple
    force: float
    errors: tuple = (0.2, 0.2, 0.2)
    gains: tuple | None = None
    torque_limit: float = 0.0
    t_final: float = HORIZON
    controller: str = "ftsmc-rbf"
    force_terms: tuple | None = None

    @property
    def gain_dict(self) -> dict:
        return dict(self.gains) if self.gains else {}

    @property
    def structure(self) -> tuple:
        """What fixes the simulator's compiled program: cases with equal structure batch
        together (they differ only in array values)."""
        return (self.controller, self.torque_limit > 0, self.t_final,
                None if self.force_terms is None else len(self.force_terms[0]))

    def force_arrays(self) -> dict | None:
        """``amplitude``, ``frequency``, ``phase``: (2, K) arrays of ``force_terms`` (the
        fields of the simulator's ``ForceParams``), None for the paper's shape."""
        if self.force_terms is None:
            return None
        return {name: np.array([[term[j] for term in axis] for axis in self.force_terms])
                for j, name in enumerate(("amplitude", "frequency", "phase"))}

    def overrides(self) -> list[str]:
        """``--set`` style overrides of the ftsmc_jax configuration."""
        dM, dC, dG = self.errors
        out = [f'controller.kind="{self.controller}"',
               f"simulation.t_final={_fmt(self.t_final)}",
               f"initial.q={_vec(self.q0)}", f"initial.dq={_vec(self.dq0)}",
               f"plant.mass_error={_fmt(dM)}", f"plant.coriolis_error={_fmt(dC)}",
               f"plant.gravity_error={_fmt(dG)}",
               f"disturbance.amplitude={_fmt(self.force)}",
               f"controller.torque_limit={_fmt(self.torque_limit)}"]
        if self.force_terms is None:
            out.append('disturbance.kind="paper"')
        else:    # the drawn terms replace the configured multisine's (force_arrays)
            out += ['disturbance.kind="multisine"',
                    f"disturbance.components={len(self.force_terms[0])}"]
        for k, v in self.gain_dict.items():
            out.append(f"controller.{k}=" + (_vec(v) if k in GAIN_KEYS else _fmt(v)))
        return out

    def reference_kwargs(self) -> dict:
        """Keyword arguments of ``reference_loop.make_rhs``."""
        kw = dict(controller=self.controller, err=tuple(float(x) for x in self.errors),
                  A=float(self.force), torque_limit=float(self.torque_limit),
                  force_terms=self.force_terms)
        g = self.gain_dict
        for k in GAIN_KEYS:
            if k in g:
                kw[k] = tuple(float(x) for x in g[k])
        for cfg_name, ref_name in EXPONENT_KEYS:
            if cfg_name in g:
                kw[ref_name] = float(g[cfg_name])
        return kw

    @property
    def chart_allowed(self) -> bool:
        """Whether the chart's methods apply (an FTSMC law, no torque limit)."""
        return self.controller != "ntsmc" and self.torque_limit == 0

    def allows(self, method: str) -> bool:
        """Whether ``method`` applies: the chart's without a torque limit, the vector
        tolerances with one, the plain methods everywhere."""
        if method.endswith(CHART):
            return self.chart_allowed
        if method.endswith(VATOL):
            return self.torque_limit > 0
        return True

    def initial_vector(self, chart: bool = False):
        kw = self.reference_kwargs() if chart else {}
        return initial_vector(self.q0, self.dq0, PAPER["nodes"], chart=chart, **kw)

    def times(self) -> np.ndarray:
        return np.linspace(0.0, self.t_final, int(round(self.t_final / SAMPLE)) + 1)

    def key(self, method: str) -> str:
        """Cache key: the case's values, the method and its settings, the loop's source."""
        case = dataclasses.asdict(self)
        if case["force_terms"] is None:     # the keys cached before the field existed
            del case["force_terms"]
        blob = json.dumps({"case": case, "method": method,
                           "settings": METHODS[method], "loop": _loop_source_hash()},
                          sort_keys=True, default=list)
        return hashlib.sha256(blob.encode()).hexdigest()[:20]


def _loop_source_hash() -> str:
    src = pathlib.Path(__file__).with_name("reference_loop.py").read_bytes()
    return hashlib.sha256(src).hexdigest()


def random_cases(seed: int = CASE_SEED) -> list[Case]:
    """The 24 seeded random cases (0-7 paper gains, 8-15 other gains, 16-23 torque limit)."""
    rng = np.random.default_rng(seed)
    cases = []
    for i in range(24):
        e0 = rng.uniform(-E0_MAX, E0_MAX, 2)
        de0 = rng.uniform(-DE0_MAX, DE0_MAX, 2)
        force = rng.uniform(0.0, FORCE_MAX)
        errors = rng.uniform(-PLANT_ERROR, PLANT_ERROR, 3)
        gains = None
        limit = 0.0
        if 8 <= i < 16:
            g = [(k, tuple(float(x) for x in np.asarray(PAPER[k]) * rng.uniform(0.5, 2.0, 2)))
                 for k in GAIN_KEYS]
            # alpha1 >= 0.75: below ~0.65 the |e|^(alpha1 - 1) of (10) stalls every scipy
            # method on the plain reference loop (measured: DOP853, Radau, LSODA), and in the
            # chart's coordinates at rtol 1e-11 they still crawl (alpha1 = 0.6: t = 1.05 of
            # 2 s in 300 s), so no reference could judge the case; the simulator itself runs
            # them (its surface chart)
            g += [("alpha1", float(rng.uniform(0.75, 0.9))),
                  ("beta1", float(rng.uniform(1.1, 1.5))),
                  ("alpha2", float(rng.uniform(0.55, 0.9))),
                  ("beta2", float(rng.uniform(3.0, 6.0)))]
            gains = tuple(g)
        elif i >= 16:
            limit = TORQUE_LIMIT
        kind = "paper" if i < 8 else "gains" if i < 16 else "limit"
        cases.append(Case(name=f"{i:02d}-{kind}",
                          q0=tuple(float(r + e) for r, e in zip(Q_REF0, e0)),
                          dq0=tuple(float(r + e) for r, e in zip(DQ_REF0, de0)),
                          force=float(force), errors=tuple(float(x) for x in errors),
                          gains=gains, torque_limit=limit))
    return cases


#: two sensitive cases: the fixed grid is off by more than 1e-4 rad on both
SENSITIVE = Case(name="sensitive", q0=(-0.5, 0.8), dq0=(1.0, -0.5), force=5.0)
TORQUE_LIMITED = Case(name="torque-limited", q0=(0.2, 0.2), dq0=(0.1, -0.1), force=0.5,
                      torque_limit=TORQUE_LIMIT)
EXTRA_CASES = [SENSITIVE, TORQUE_LIMITED]
#: the two scenarios of the default Monte Carlo study (seed 0, 10^4 scenarios over 2 s, each
#: with its drawn multisine force) whose metrics moved by more than 1e-5 rad between the
#: study at rtol 1e-9 and at 1e-10. In both, joint 2's error hovers within ~1e-5 rad of zero,
#: where sig(e)^a1 of (8) is not Lipschitz, and at one near-graze of zero (9829: t ~ 0.68 s;
#: 8410: t ~ 1.33 s) the loop amplifies a perturbation 1e3- to 1e6-fold within a few ms. So
#: their rounding-level copies end far apart: 9829 at rtol 1e-9 1.5e-5 to 1.0e-4 rad from the
#: simulator at rtol 1e-12 (1e-10: 1.1e-6 to 4.2e-6); 8410 at 1e-9 3.7e-5 to 2.5e-4, at 1e-10
#: still 7.1e-6 to 2.6e-4 (four copies of eight on another branch), at 1e-11 its eight
#: copies 1.9e-5 apart, at 1e-12 1.9e-6 (BENCHMARKS.md, optimisation log 32). Not in
#: ``all_cases``: no tolerance a study can afford holds them, and nothing flags them yet
#: (tests/test_reference_accuracy.py holds them to that, as an expected failure).
STUDY_OUTLIERS = [
    Case(name="study-9829", q0=(-0.23194400801893933, 0.11509669706120727),
         dq0=(0.2395448680827666, -0.19805531744369814), force=0.6190229840367782,
         errors=(0.14073188909624018, 0.17824908102471992, 0.18968268576978603),
         force_terms=(
             ((0.11445257314158219, 2.2292241390730836, 1.991062896299611),
              (0.0829732169392663, 1.1089419382658057, 5.178894360095232),
              (0.06932162902011041, 15.956205451018832, 5.813806970505603),
              (0.06673080546059448, 21.535225916010823, 1.4240629223185464),
              (0.12393061816425685, 15.290520057780986, 2.6243905047406644),
              (0.005918980094095138, 0.8669582981436351, 0.721742768201209),
              (0.011680312795864503, 22.84671583757702, 1.053483067191712),
              (0.1440148484210084, 1.0102385509737293, 2.4222818519278952)),
             ((0.11988259448747958, 2.6201808838071896, 0.7808339020003456),
              (0.08363205533974312, 1.2187316996934927, 4.619607380558153),
              (0.10432567372670903, 13.452997511342627, 2.3473057784199307),
              (0.10950255977984762, 5.865465282689097, 5.975521791703806),
              (0.10318067002734349, 5.332315009541713, 0.5619828241118715),
              (0.04403547394956444, 0.926578424878354, 5.328511325843178),
              (0.02437712843016473, 1.6526899804803277, 3.8144085992759345),
              (0.030086828295926318, 10.178328624614615, 3.0294088815370146)))),
    Case(name="study-8410", q0=(-0.04160264495975516, 0.2525502240341422),
         dq0=(0.07639384865983342, 0.13620842734682115), force=0.11435518941672673,
         errors=(0.08581572694578439, 0.1611720530815256, 0.3106163543176865),
         force_terms=(
             ((0.019883934328453885, 11.582129191936803, 1.50863874379117),
              (0.01612488475309207, 11.604313139388863, 2.3875965422865506),
              (0.014776562507513642, 1.5606785787775848, 2.085360579566627),
              (0.013807302729288918, 7.100270545517628, 4.520055659991203),
              (0.010555949150707417, 12.628516602861884, 3.0785082137341253),
              (0.003159088592939235, 1.5480919999458347, 3.8092391461662967),
              (0.019046831961130186, 1.1691751174173803, 2.6602636243486364),
              (0.017000635393601377, 2.0929007556432904, 0.9088364607263053)),
             ((0.015110572737064181, 12.634542335518933, 1.9481810035727487),
              (0.023967736149881038, 1.0676208887450183, 0.8903948518515425),
              (0.008917894678547467, 4.132313221792176, 1.0387533886111588),
              (0.019906354262498826, 6.4228003404786, 3.284880792670031),
              (0.015622441256161069, 10.49752215064377, 0.78023174224013),
              (0.005929816728877545, 6.300649746678981, 5.7119388838469565),
              (0.018855629672974134, 1.1304369318288805, 0.486889631049068),
              (0.006044743930722464, 1.887648153818405, 2.661422853618863)))),
]


def all_cases() -> list[Case]:
    return random_cases() + EXTRA_CASES


#: cases whose solution no double-precision integration determines to their end, judged up to
#: this time (s). 17-limit: from ~1.2 s an unstable oscillatory mode of the loop (eigenvalues
#: 6.5 +- 1530i 1/s at 1.2 s, 138 +- 1250i at 1.35 s) amplifies the rounding: from the same
#: state at 1.05 s DOP853 at rtol 1e-13 and 1e-14 ends 2.1e-7 rad apart, and a 1e-14 rad
#: nudge of q1 grows to 1.2e-6; nine scipy runs (Radau, LSODA and BDF at three settings each)
#: agree pairwise within 7e-9 rad up to 1.30 s and are 4e-6 to 7e-6 apart at 2 s.
JUDGED_UNTIL = {"17-limit": 1.3}


def judged_samples(case: Case) -> int:
    """How many of the case's samples (from t = 0) a reference can judge."""
    times = case.times()
    until = JUDGED_UNTIL.get(case.name)
    return len(times) if until is None else int(np.sum(times <= until + 1e-12))


# ------------------------------------------------------------------------ scipy references
def cache_dir() -> pathlib.Path:
    global _DEFAULT_CACHE
    path = os.environ.get("FTSMC_REFERENCE_CACHE")
    if not path:
        if _DEFAULT_CACHE is None:
            _DEFAULT_CACHE = tempfile.mkdtemp(prefix="ftsmc-refs-")
            os.environ["FTSMC_REFERENCE_CACHE"] = _DEFAULT_CACHE   # for worker processes
        path = _DEFAULT_CACHE
    p = pathlib.Path(path)
    p.mkdir(parents=True, exist_ok=True)
    return p


_DEFAULT_CACHE = None


def cache_path(case: Case, method: str) -> pathlib.Path:
    return cache_dir() / f"{case.name}-{method}-{case.key(method)}.npz"


#: wall-clock cap of one scipy solve (s); a solve that runs past it is recorded as failed
MAX_SECONDS = float(os.environ.get("FTSMC_REFERENCE_MAX_SECONDS", "300"))


class _OutOfTime(Exception):
    pass


def integrate(case: Case, method: str, max_seconds: float = MAX_SECONDS, **tolerances) -> dict:
    """One scipy solve (no cache): t, q, dq at the samples, the run time and solver counts;
    or, where scipy fails or the solve runs past ``max_seconds``, ``ok = False`` with the
    message and the time reached. ``tolerances`` (``rtol``, ``atol``) replace the method's."""
    from scipy.integrate import solve_ivp

    chart = method.endswith(CHART)
    rhs, _ = make_rhs(**case.reference_kwargs(), chart=chart)
    start = time.perf_counter()
    calls = [0, 0.0]

    def timed_rhs(t, y):
        calls[0] += 1
        calls[1] = max(calls[1], t)
        if calls[0] % 2000 == 0 and time.perf_counter() - start > max_seconds:
            raise _OutOfTime
        return rhs(t, y)

    settings = {**METHODS[method], **tolerances}
    y0 = case.initial_vector(chart)
    if isinstance(settings["atol"], tuple):     # (q, the rest of the state)
        atol_q, atol_rest = settings["atol"]
        settings["atol"] = np.r_[[atol_q] * 2, [atol_rest] * (len(y0) - 2)]
    try:
        sol = solve_ivp(timed_rhs, (0.0, case.t_final), y0, method=base_method(method),
                        t_eval=case.times(), **settings)
        message = "" if sol.status == 0 else str(sol.message)
    except _OutOfTime:
        sol, message = None, f"ran past {max_seconds:g} s"
    elapsed = time.perf_counter() - start
    if message:
        return dict(ok=False, message=message, seconds=elapsed, nfev=calls[0],
                    t_reached=calls[1], max_seconds=max_seconds)
    dq = sol.y[2:4].T.copy()
    if chart:   # the state holds p: q' = p - chart_offset, sample by sample
        kw = case.reference_kwargs()
        dq = np.array([velocity(t, y, chart, **kw) for t, y in zip(sol.t, sol.y.T)])
    return dict(ok=True, t=sol.t, q=sol.y[:2].T.copy(), dq=dq,
                seconds=elapsed, nfev=sol.nfev, njev=sol.njev, nlu=sol.nlu)


def load(case: Case, method: str) -> dict | None:
    """The cached result (a failed solve included: ``ok`` False), or None."""
    path = cache_path(case, method)
    if not path.exists():
        return None
    with np.load(path) as f:
        out = {k: f[k] for k in f.files}
    out["ok"] = bool(out.get("ok", True))
    return out


def solve_and_store(case: Case, method: str) -> dict:
    cached = load(case, method)
    if cached is not None:
        return cached
    out = integrate(case, method)
    path = cache_path(case, method)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **out)
    os.replace(tmp, path)             # atomic: concurrent readers see all or nothing
    out["ok"] = bool(out["ok"])
    return out


def _nice_worker(level: int = 10):
    """Pool initializer: worker processes run at nice ``level`` (the main one is left as is)."""
    try:
        os.nice(max(0, level - os.nice(0)))
    except (AttributeError, OSError):
        pass


def reference_solution(case: Case, method: str = PRIMARY) -> np.ndarray:
    """q (N, 2) at t = 0, 1 ms, ..., t_final from scipy's ``method`` on the NumPy loop,
    from the cache or computed (and cached)."""
    out = solve_and_store(case, method)
    if not out["ok"]:
        raise RuntimeError(f"{case.name} {method}: no reference ({out['message']}, reached "
                           f"t = {float(out['t_reached']):.6g} s in {float(out['seconds']):.0f} s)")
    return out["q"]


def reference_solutions(cases, methods=(PRIMARY, SECONDARY), processes: int = 2) -> dict:
    """{(case name, method): result dict} for every pair, the missing ones computed on at most
    ``processes`` processes (at nice 10), longest-expected first."""
    pairs = [(c, m) for c in cases for m in methods]
    out, todo = {}, []
    for c, m in pairs:
        r = load(c, m)
        if r is None:
            todo.append((c, m))
        else:
            out[(c.name, m)] = r
    if todo:
        cache_dir()            # fix the directory before the workers start
        if processes <= 1 or len(todo) == 1:
            for c, m in todo:
                out[(c.name, m)] = solve_and_store(c, m)
        else:
            # spawned, not forked: the caller may be running JAX's threads (a fork copies
            # whatever lock one of them holds)
            with cf.ProcessPoolExecutor(max_workers=processes, initializer=_nice_worker,
                                        mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = {pool.submit(solve_and_store, c, m): (c, m) for c, m in todo}
                for f in cf.as_completed(futures):
                    c, m = futures[f]
                    out[(c.name, m)] = f.result()
    return out


#: the methods in order of preference; a case's reference pair is the first two that succeed
#: with different scipy methods
METHOD_ORDER = (PRIMARY, SECONDARY, "LSODA", "Radau+chart", "DOP853+chart", "Radau+vatol",
                "LSODA+vatol", "BDF+vatol")


def _solutions(res, case) -> list[tuple[str, np.ndarray]]:
    """``(method, q)`` of the first success of each distinct scipy method (``base_method``)
    on ``case``, in ``METHOD_ORDER``."""
    out, bases = [], set()
    for m in METHOD_ORDER:
        r = res.get((case.name, m))
        if r is not None and r["ok"] and base_method(m) not in bases:
            out.append((m, r["q"]))
            bases.add(base_method(m))
    return out


def _solved_by(res, case) -> list[str]:
    """The distinct scipy methods that solved ``case``, in order."""
    return [base_method(m) for m, _ in _solutions(res, case)]


def references_with_fallback(cases, processes: int = 2) -> dict:
    """{(case name, method): result} for the primary and secondary method on every case, then
    for each further method of ``METHOD_ORDER`` on the cases that still lack two different
    scipy methods' solutions and that the method applies to (``Case.allows``): LSODA where
    exactly one of the first two failed (with none it could not make a pair), the chart's
    methods, the vector tolerances."""
    res = reference_solutions(cases, (PRIMARY, SECONDARY), processes=processes)
    for m in METHOD_ORDER[2:]:
        def wanted(c):
            got = _solved_by(res, c)
            if len(got) >= 2 or base_method(m) in got or not c.allows(m):
                return False
            return len(got) == 1 if m == "LSODA" else True
        short = [c for c in cases if wanted(c)]
        if short:
            res.update(reference_solutions(short, (m,), processes=processes))
    return res


def reference_pair(case: Case, results: dict):
    """``(method_a, q_a, method_b, q_b)`` from the first two methods of ``METHOD_ORDER`` that
    solved ``case`` with different scipy methods, or None where fewer than two did."""
    good = _solutions(results, case)
    if len(good) < 2:
        return None
    return (*good[0], *good[1])


def _main():
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--methods", default="fallback",
                    help="comma-separated scipy methods, or 'fallback' (primary and secondary, "
                         "LSODA where either fails)")
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    args = ap.parse_args()
    methods = args.methods.split(",")
    cases = all_cases()
    if args.cases:
        wanted = set(args.cases.split(","))
        cases = [c for c in cases if c.name in wanted]
    if args.methods == "fallback":
        methods = list(METHOD_ORDER)
        res = references_with_fallback(cases, processes=min(2, args.processes))
    else:
        res = reference_solutions(cases, methods, processes=min(2, args.processes))
    print(f"cache: {cache_dir()}")
    for c in cases:
        row = [f"{c.name:16s}"]
        for m in methods:
            if (c.name, m) not in res:
                continue
            r = res[(c.name, m)]
            row.append(f"{m} {float(r['seconds']):7.1f} s nfev {int(r['nfev']):8d}"
                       + ("" if r["ok"] else f" FAILED at t = {float(r['t_reached']):.4g} "
                          f"({r['message']})"))
        pair = reference_pair(c, res)
        if pair:
            row.append(f"{pair[0]}/{pair[2]} agree {np.abs(pair[1] - pair[3]).max():.2e}")
        else:
            row.append("NO REFERENCE PAIR")
        print("  ".join(row), flush=True)


if __name__ == "__main__":
    _main()
