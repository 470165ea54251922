"""The XLA options every program of the project is compiled with, and :func:`jit`, which
applies them.

XLA:CPU (jaxlib 0.10) hands some fusions of a reduction and elementwise work to YNNPACK
(``kind: "__ynn_fusion"`` in the optimised HLO). In the loop that is the network's
activations ``psi_j(Z) = exp(-||Z - c_j||^2 / (2 b^2))`` (paper Section 4,
``network.rbf_basis``), 16 nodes per lane and stage: a batch's squared norms and an
exponential, one kernel per stage. At 4096 lanes on the fixed grid those four kernels were a
third of a step's time, and XLA's own loop fusion of the same work runs the whole step 1.3x
faster (1.29x at 4096 lanes, 1.38x at 1024, 1.33x in float32; no change at 64
lanes nor in a study's 64-lane queue, where the kernels are small: BENCHMARKS.md,
optimisation log 38). So the option list is empty, which turns YNNPACK's fusions off.

It changes results by rounding only (the squared norm is summed in another order). A
program compiled with plain ``jax.jit`` is the same computation and may differ in the last
bits; compare results of one kind of program with each other.
"""
from __future__ import annotations

import functools

import jax

_CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def compiler_options() -> dict:
    """The options for this process's default backend: on CPU the list above if this jaxlib
    knows it (an older or newer one may not: then none), elsewhere none."""
    if jax.default_backend() != "cpu":
        return {}
    try:
        jax.jit(lambda x: x + 1, compiler_options=_CPU_OPTIONS).lower(1.0).compile()
    except Exception:   # noqa: BLE001 -- XLA rejects an option it does not know
        return {}
    return dict(_CPU_OPTIONS)


def jit(fn, **kw):
    """``jax.jit(fn, **kw)`` compiled with :func:`compiler_options`."""
    return jax.jit(fn, compiler_options=compiler_options(), **kw)
