"""What ``ftsmc reproduce`` concludes: Table 1, the paper's claims checked against our metrics,
the paper-versus-ours table (docs/model.md §9) and the list of filled-in choices
(docs/model.md §8), rendered as ``table1.csv``, ``table1.md`` and ``report.md``.

Every verdict is computed here from the measured metrics; nothing in the report is typed in by
hand except the paper's own numbers (``PAPER``) and the prose around the figures.
"""
from __future__ import annotations

import csv
import io
import math

from ftsmc_jax.stats import at_horizon

# The paper's reported numbers (Table 1 and the text of Section 5; docs/model.md §9).
PAPER = {
    "table1": {("proposed", 0): (0.32, 0.38, 7.85e-6), ("ntsmc", 0): (1.96, 2.05, 1.57e-3),
               ("proposed", 1): (0.28, 0.24, 1.20e-4), ("ntsmc", 1): (1.16, 1.27, 1.69e-3)},
    "near_zero_within": 0.15,
    "T3": 0.953,
    "other_starts_convergence": 0.6,
}
CONTROLLER_LABEL = {"proposed": "proposed (FTSMC + RBF)", "ntsmc": "compared [15] (NTSMC)"}
TABLE_KEYS = (("rise_time", "t_r (s)"), ("settling_time", "t_s (s)"),
              ("steady_state_error", "e_ss (rad)"))


def table1_rows(metrics: dict) -> list[dict]:
    """Table 1 from the sampled metrics of the ``proposed`` and ``ntsmc`` runs."""
    rows = []
    n = len(metrics["proposed"]["rise_time"])
    for joint in range(n):
        for ctrl in ("proposed", "ntsmc"):
            m = metrics[ctrl]
            row = {"link": joint + 1, "controller": ctrl}
            for key, _ in TABLE_KEYS:
                row[key] = float(m[key][joint])
            paper = PAPER["table1"].get((ctrl, joint))
            if paper:
                row.update({f"paper_{k}": v for (k, _), v in zip(TABLE_KEYS, paper)})
            rows.append(row)
    return rows


def table1_csv(rows) -> str:
    buf = io.StringIO()
    fields = ["link", "controller"] + [k for k, _ in TABLE_KEYS] + \
        [f"paper_{k}" for k, _ in TABLE_KEYS]
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(r[k]) if isinstance(r.get(k), float) else r.get(k, ""))
                    for k in fields})
    return buf.getvalue()


def _g(x, digits=3):
    return "inf" if x is None or x == float("inf") else f"{x:.{digits}g}"


def table1_markdown(rows) -> str:
    head = "| link | controller | " + " | ".join(
        f"{label} ours | {label} paper" for _, label in TABLE_KEYS) + " |"
    lines = [head, "|" + "---|" * (2 + 2 * len(TABLE_KEYS))]
    for r in rows:
        cells = [str(r["link"]), CONTROLLER_LABEL[r["controller"]]]
        for key, _ in TABLE_KEYS:
            cells += [_g(r[key], 4), _g(r.get(f"paper_{key}"))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _ratio(ours, paper):
    if ours is None or paper in (None, 0) or ours == float("inf"):
        return None
    return ours / paper


# ----------------------------------------------------------------------------- claims
def evaluate_claims(s: dict) -> list[dict]:
    """The paper's qualitative claims, each with the numbers that decide it and a verdict.
    ``s`` holds the sampled metrics per run (``s["metrics"][run][key]`` per joint), the bounds,
    the step responses, the estimate quality and the torque sign reversals."""
    m = s["metrics"]
    n = len(m["proposed"]["rise_time"])
    claims = []

    def add(cid, statement, holds, detail):
        claims.append({"id": cid, "statement": statement,
                       "holds": None if holds is None else bool(holds), "detail": detail})

    # a band-exit time at the horizon is censored: the run was still outside its band at the
    # end, so its time is only a lower bound ("horizon" absent: nothing is taken as censored)
    horizon = s.get("horizon", math.inf)

    def cut(v) -> bool:
        return bool(at_horizon(v, horizon))

    def all_of(verdicts):
        """Every verdict holds: False if one fails, else None if one is undetermined."""
        verdicts = list(verdicts)
        return False if False in verdicts else None if None in verdicts else True

    def smaller(p, c, timed=False):
        """Whether ``p < c`` on every link; None (undetermined) where a number is missing
        (NaN: a run flagged and halted before its steady-state window) or, for a band-exit
        time (``timed``), where both are cut off by the horizon."""
        if any(v is None or math.isnan(v) for v in (*p, *c)):
            return None
        return all_of(None if timed and cut(p[i]) and cut(c[i]) else p[i] < c[i]
                      for i in range(n))

    def at_most(v, limit):
        """``v <= limit``; None where ``v`` is cut off by a horizon no later than ``limit``."""
        return None if cut(v) and horizon <= limit else v <= limit

    for key, word in (("settling_time", "settles faster"), ("rise_time", "rises faster"),
                      ("steady_state_error", "has a smaller steady-state error")):
        p, c = m["proposed"][key], m["ntsmc"][key]
        add(f"proposed_vs_ntsmc_{key}",
            f"The proposed controller {word} than the comparison [15] on every link.",
            smaller(p, c, key == "settling_time"),
            "; ".join(f"link {i + 1}: {_g(p[i], 4)} vs {_g(c[i], 4)}" for i in range(n)))
        p, c = m["proposed_limited"][key], m["ntsmc_limited"][key]
        add(f"limited_proposed_vs_ntsmc_{key}",
            f"With |tau| <= 50 N m, the proposed controller still {word} than [15] on every "
            "link.", smaller(p, c, key == "settling_time"),
            "; ".join(f"link {i + 1}: {_g(p[i], 4)} vs {_g(c[i], 4)}" for i in range(n)))

    conv = max(m["proposed"]["convergence_time"])
    add("near_zero_within_0.15", "The tracking error converges to near zero (|e| < 1e-3 rad "
        "for good) within about 0.15 s.", at_most(conv, PAPER["near_zero_within"]),
        f"last exit from the 1e-3 rad band: {_g(conv, 4)} s")
    T3, T0 = s["bounds"]["network"]["T3"], s["bounds"]["total"]["paper"]
    starts = ("proposed", "start_0.1_0.1", "start_0.1_0")
    convs = {r: max(m[r]["convergence_time"]) for r in starts}
    add("within_T3", "From all three initial states the convergence time is within the "
        f"bound T3 = {T3:.3f} s.", all_of(at_most(v, T3) for v in convs.values()),
        ", ".join(f"{r}: {_g(v, 4)} s" for r, v in convs.items()) + f" (T0 = {T0:.3f} s)")
    other = [convs["start_0.1_0.1"], convs["start_0.1_0"]]
    target = PAPER["other_starts_convergence"]
    add("other_starts_0.6", "From q(0) = [0.1, 0.1] and [0.1, 0] the error converges in about "
        "0.6 s.", all_of(v >= target - 0.2 and at_most(v, target + 0.2) for v in other),
        "convergence times " + ", ".join(f"{_g(v, 4)} s" for v in other)
        + " (counted as holding within +-0.2 s of 0.6 s)")
    spread = max(convs.values()) - min(convs.values())
    add("start_independent", "The convergence time does not depend on the initial state "
        "(the three starts converge within 0.1 s of each other).",
        None if any(cut(v) for v in convs.values()) and spread <= 0.1 else spread <= 0.1,
        f"spread over the three starts: {_g(spread, 3)} s")

    p, f = m["proposed"]["steady_state_error"], m["no_network"]["steady_state_error"]
    add("network_reduces_error", "The network compensation reduces the steady-state error "
        "on every link.", all(p[i] < f[i] for i in range(n)),
        "; ".join(f"link {i + 1}: {_g(p[i])} with, {_g(f[i])} without "
                  f"({_g(f[i] / p[i] if p[i] else None)}x)" for i in range(n)))
    q = s["estimate"]
    add("estimate_converges", "The network's estimate follows the true composite disturbance "
        "(RMS estimation error below half the disturbance's RMS after 1 s).",
        all(r < 0.5 for r in q["relative_error"]),
        "relative RMS error per joint: " + ", ".join(_g(r) for r in q["relative_error"]))
    rev = s["torque_sign_reversals"]
    add("no_chattering", "The torques are smooth, without back-and-forth crossing (no more "
        "sign reversals after 1 s than the reference itself needs: 2 per joint per 2 pi / "
        "0.5 s).", all(rev[i] <= s["reference_sign_changes"][i] + 2 for i in range(n)),
        "sign reversals after 1 s per joint: " + ", ".join(map(str, rev))
        + "; reference velocity sign changes: "
        + ", ".join(map(str, s["reference_sign_changes"])))
    a, b = s["step"]["network"], s["step"]["no_network"]
    add("step_network_recovers_faster", "At the reference step the error with the network "
        "recovers faster and fluctuates less than without it, on every link.",
        all(a["recovery_time"][i] < b["recovery_time"][i]
            and a["peak_error"][i] <= b["peak_error"][i] for i in range(n)),
        "; ".join(f"link {i + 1}: recovery {_g(a['recovery_time'][i], 3)} vs "
                  f"{_g(b['recovery_time'][i], 3)} s, peak |e| {_g(a['peak_error'][i])} vs "
                  f"{_g(b['peak_error'][i])} rad" for i in range(n)))
    return claims


def paper_vs_ours(s: dict) -> list[dict]:
    """One row per number the paper reports (docs/model.md §9): the paper's value, ours, their
    ratio."""
    rows = []
    m = s["metrics"]
    for (ctrl, joint), values in PAPER["table1"].items():
        for (key, label), paper in zip(TABLE_KEYS, values):
            ours = float(m[ctrl][key][joint])
            rows.append({"quantity": f"Table 1, link {joint + 1}, {ctrl}, {label}",
                         "key": key, "paper": paper, "ours": ours,
                         "ratio": _ratio(ours, paper)})
    conv = max(m["proposed"]["convergence_time"])
    rows.append({"quantity": "error near zero within (s), q(0) = [0.2, 0.2]",
                 "key": "convergence_time", "paper": PAPER["near_zero_within"], "ours": conv,
                 "ratio": _ratio(conv, PAPER["near_zero_within"])})
    T3 = s["bounds"]["network"]["T3"]
    rows.append({"quantity": "bound T3 (s)", "key": "T3", "paper": PAPER["T3"], "ours": T3,
                 "ratio": _ratio(T3, PAPER["T3"])})
    for run, label in (("start_0.1_0.1", "[0.1, 0.1]"), ("start_0.1_0", "[0.1, 0]")):
        v = max(m[run]["convergence_time"])
        rows.append({"quantity": f"convergence time (s), q(0) = {label}",
                     "key": "convergence_time", "paper": PAPER["other_starts_convergence"],
                     "ours": v, "ratio": _ratio(v, PAPER["other_starts_convergence"])})
    return rows


def discussions(s: dict) -> dict:
    """The paragraphs the paper-versus-ours table points to: which unspecified choice
    (docs/model.md §8) each kind of difference could come from, with the effects we measured."""
    m = s["metrics"]

    def per_link(run, key="steady_state_error", digits=3):
        return ", ".join(_g(x, digits) for x in m[run][key])

    parts = [f"{label}: {per_link(name)}"
             for name, label in (("force_0", "A = 0"), ("force_1", "A = 1 N"),
                                 ("centres_narrow", "centres on [-0.5, 0.5]"),
                                 ("centres_wide", "centres on [-3, 3]"),
                                 ("no_leakage", "sigma = 0"),
                                 ("commanded_acc", "commanded e'' fed to the network"))]
    return {
        "D1": "Rise and settling time: the paper does not define them for a tracking error "
              "(its link-2 t_s < t_r suggests different bands per quantity). Ours are the first "
              "time |e| <= 10 % of |e(0)| and the last exit from 2 % of |e(0)|; other bands "
              "move both. The fixed-time law converges in ~0.2 s here whatever the band "
              "(Figs. 2-3), so a paper t_r of 0.3 s points to a different definition or a "
              "softer start (e.g. a torque limit: with 50 N m ours become "
              f"t_r = {per_link('proposed_limited', 'rise_time')} s, "
              f"t_s = {per_link('proposed_limited', 'settling_time')} s).",
        "D2": "Comparison controller [15]: its gains are not given (docs/model.md §8.10); "
              "they set its speed and error. With K = 100 instead of 50: t_s = "
              f"{per_link('ntsmc_K100', 'settling_time')} s (default "
              f"{per_link('ntsmc', 'settling_time')} s), e_ss = {per_link('ntsmc_K100')} rad "
              f"(default {per_link('ntsmc')} rad).",
        "D3": "Steady-state error of the proposed law: it is set by what the network has to "
              "learn and how well its basis covers the inputs, three things the paper leaves "
              "open: the external force (docs/model.md §8.4), the RBF centres (§8.5) and the "
              f"e'' source (§8.8). Measured e_ss per link, default {per_link('proposed')} rad; "
              + "; ".join(parts) + " rad.",
        "D4": "Convergence time: our 'near zero' is the last exit from |e| < 1e-3 rad (a "
              "looser band gives earlier times). The paper's ~0.6 s from the closer starts is "
              "longer than ours, and longer than its own ~0.15 s from the farther start, which "
              "the bound T3 does not explain; a different band or plotting scale would.",
        "D5": "T3 = T2 + T1/theta; theta is not given (docs/model.md §8.11) and was "
              "chosen to match the paper's T3, so this ratio is 1 by construction.",
    }


def discussion_key(row: dict) -> str:
    key = row["key"]
    if key in ("rise_time", "settling_time"):
        return "D1, D2" if "ntsmc" in row["quantity"] else "D1"
    if key == "steady_state_error":
        return "D2" if "ntsmc" in row["quantity"] else "D3"
    return "D5" if key == "T3" else "D4"


def _t3(bounds, theta):
    return max(a + b / theta for a, b in zip(bounds["sliding"]["paper"],
                                             bounds["reaching"]["paper"]))


def _step_choice(step: dict) -> str:
    """The reference step of Figs. 8-9 as configured (``reference.step_size``, ``step_time``)."""
    sizes = [float(x) for x in step["size"]]
    every = "both joints'" if len(sizes) == 2 else "every joint's"
    size = (f"{sizes[0]:+g} rad in {every}" if len(set(sizes)) == 1 else
            f"({', '.join(f'{x:+g}' for x in sizes)}) rad in the joints'")
    return f"{size} reference at t = {float(step['time']):g} s"


def model_choices(s: dict) -> list[dict]:
    """Every filled-in choice (docs/model.md §8): what we chose and its measured effect."""
    ab = s["ablation_errors"]
    base = ab["proposed"]

    def eff(name):
        return (f"e_ss per link {', '.join(_g(x) for x in ab[name])} rad vs "
                f"{', '.join(_g(x) for x in base)} rad by default")

    T = s["bounds"]
    return [
        {"item": "8.1 G1 term", "choice": "m1 lc1 (the printed m1 lc2 is a typo)",
         "effect": "not ablated: the printed form is not a consistent Lagrangian model (our "
                   "closed form agrees with the autodiff Lagrangian to 1e-12)"},
        {"item": "8.2 centre-of-mass distances", "choice": "lc = l/2",
         "effect": "not ablated (the paper names r1, r2 without values)"},
        {"item": "8.3 sign convention", "choice": "M q'' + C q' + G = tau - J^T f",
         "effect": "equivalent to flipping the force; see 8.4 for the force's size effect"},
        {"item": "8.4 external force", "choice": "f = A [sin t, cos t] N, A = 0.5",
         "effect": f"A = 0: {eff('force_0')}; A = 1 N: {eff('force_1')}"},
        {"item": "8.5 RBF centres", "choice": "16 values evenly on [-1.5, 1.5] per input",
         "effect": f"[-0.5, 0.5]: {eff('centres_narrow')}; [-3, 3]: {eff('centres_wide')}"},
        {"item": "8.6 reaching terms in (11)", "choice": "k4, k5 (printed k3, k4)",
         "effect": "not ablated (the printed form would reuse k3 of the surface)"},
        {"item": "8.7 leakage sign in (22)", "choice": "minus (sigma-modification)",
         "effect": f"sigma = 0 (no leakage): {eff('no_leakage')}"},
        {"item": "8.8 e'' source", "choice": "first-order filter of q', tf = 1 ms",
         "effect": f"commanded v instead: {eff('commanded_acc')}"},
        {"item": "8.9 what steps in Figs. 8-9",
         "choice": _step_choice(s["reference_step"]),
         "effect": "Figs. 8-9; step-response figures in the claims table"},
        {"item": "8.10 gains of [15]",
         "choice": "beta = 1, p/q = 5/3, K = 50, boundary layer 0.002",
         "effect": "K = 100: t_s per link "
                   f"{', '.join(_g(x, 3) for x in s['metrics']['ntsmc_K100']['settling_time'])}"
                   " s vs "
                   f"{', '.join(_g(x, 3) for x in s['metrics']['ntsmc']['settling_time'])} s, "
                   f"e_ss {', '.join(_g(x) for x in ab['ntsmc_K100'])} rad vs "
                   f"{', '.join(_g(x) for x in ab['ntsmc'])} rad"},
        {"item": "8.11 theta in T4", "choice": f"theta = {T['network']['theta']}",
         "effect": f"T3 = {T['network']['T3']:.4f} s (theta = 0.9 would give "
                   f"{_t3(T, 0.9):.4f} s)"},
    ]
