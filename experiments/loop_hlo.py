"""What one uniform step of the compiled loop costs in kernels: counts read from XLA's
optimised HLO (``compiled.as_text()``), reported by ``ftsmc bench --json`` and checked by the
test suite.

Per step (one iteration of the step loop, the while loop with the most iterations: the
fixed grid steps its graded start and its uniform phase in one loop), for a batch of
``batch`` lanes:

* ``fusions``, ``dots``: kernels XLA launches (a batched 2 x 2 ``dot`` is its own kernel,
  looping over the lanes);
* ``lane_trig``: sine/cosine instructions inside fusions whose result has the batch axis:
  XLA's scalar libm call, once per lane and output element (the loop's own angles use the
  vectorised ``ftsmc_jax._fastmath.sincos`` instead, so this should be 0);
* ``shared_trig``: sine/cosine computed in fusions without the batch axis (the reference at
  the batch's shared time: once per step, whatever the batch);
* ``sincos_passes``: batched fusions that run the polynomial sincos (they hold its range
  reduction constant 2/pi): one per distinct angle argument and stage;
* ``exp``, ``log``: instructions in batched fusions;
* ``fused_ops``: the operations inside all the step's fusions (parameters, constants and
  bitcasts aside): what its kernels compute per element. A value that XLA copies into
  several consumer fusions is counted once in each, so this is what grows when a chain of
  producers is recomputed inside many kernels;
* ``library_fusions``: fusions handed to a kernel library (YNNPACK, XNNPACK, oneDNN:
  ``"kind":"__ynn_fusion"`` and the like) instead of XLA's own code; the project's programs
  turn them off (``ftsmc_jax.xla_options``), so this should be 0.
"""
from __future__ import annotations

import re

# the polynomial's range reduction constant, as float64 or float32 prints it
_TWO_OVER_PI = re.compile(r"constant\(0\.636619[78]\d*\)")


# an instruction that computes something (not a parameter, constant, bitcast or tuple access)
_OPERATION = re.compile(
    r"= \S+ (?!parameter\(|constant\(|bitcast\(|get-tuple-element\(|tuple\()[\w\-]+\(")


# a fusion that XLA:CPU hands to a kernel library (its backend config names the library)
_LIBRARY_FUSION = re.compile(r'"kind":"__(?:ynn|xnn|onednn)_fusion"')


def _computations(hlo: str) -> dict[str, list[str]]:
    comps, current = {}, None
    for line in hlo.split("\n"):
        if line and not line.startswith(" ") and line.rstrip().endswith("{"):
            m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) ", line)
            current = m.group(1) if m else None
            if current:
                comps[current] = []
        elif line.startswith("}"):
            current = None
        elif current:
            comps[current].append(line)
    return comps


def loops(hlo: str) -> list[tuple[str, int]]:
    """``(body, trip count)`` of every while loop with a known trip count, in program order
    (a reverse-mode gradient has the forward loop and the backward one)."""
    return [(m.group(1), int(m.group(2))) for m in re.finditer(
        r"body=%([\w.\-]+)[^\n]*?\"known_trip_count\":\{\"n\":\"(\d+)\"", hlo)]


def _step_body(hlo: str) -> str:
    found = loops(hlo)
    if not found:
        raise ValueError("no while loop with a known trip count in the HLO")
    return max(found, key=lambda bt: bt[1])[0]


def _batched(shape: str, batch: int) -> bool:
    dims = re.match(r"\w+\[([\d,]*)\]", shape)
    return dims is not None and str(batch) in dims.group(1).split(",")


def step_counts(hlo: str, batch: int, body: str | None = None) -> dict[str, int]:
    """The counts above, from the optimised HLO of a loop compiled for ``batch`` lanes (pick
    a batch that no other axis of the loop has, e.g. 5 or 4096); ``body``: another loop's
    body (from :func:`loops`) than the longest one's."""
    comps = _computations(hlo)
    body = comps[body or _step_body(hlo)]

    def called(name, seen):
        # a fusion's computation and the computations it calls (nested fusions, reductions)
        if name in seen or name not in comps:
            return []
        seen.add(name)
        lines = list(comps[name])
        for line in comps[name]:
            for sub in re.findall(r"(?:calls|to_apply)=%([\w.\-]+)", line):
                lines += called(sub, seen)
        return lines

    counts = dict(fusions=0, dots=0, lane_trig=0, shared_trig=0, sincos_passes=0, exp=0,
                  log=0, fused_ops=0, library_fusions=0)
    for line in body:
        m = re.search(r"= (\S+) (fusion|dot)\(", line)
        if not m:
            continue
        if m.group(2) == "dot":
            counts["dots"] += 1
            continue
        counts["fusions"] += 1
        counts["library_fusions"] += bool(_LIBRARY_FUSION.search(line))
        sub = re.search(r"calls=%([\w.\-]+)", line)
        inner = "\n".join(called(sub.group(1), set())) if sub else ""
        counts["fused_ops"] += len(_OPERATION.findall(inner))
        trig = len(re.findall(r" (?:sine|cosine)\(", inner))
        batched = _batched(m.group(1).lstrip("("), batch)
        counts["lane_trig" if batched else "shared_trig"] += trig
        if batched:
            counts["sincos_passes"] += bool(_TWO_OVER_PI.search(inner))
            counts["exp"] += len(re.findall(r" exponential\(", inner))
            counts["log"] += len(re.findall(r" log\(", inner))
        counts["dots"] += len(re.findall(r" dot\(", inner))
    return counts
