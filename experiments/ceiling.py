"""The transcendental ceiling: the fastest any XLA program of the paper's loop can run here.

One RK4 step of the two-link ``ftsmc-rbf`` loop cannot avoid, per trajectory and per stage
(4 stages):

* ``cos, sin`` of q1 and q2 (M0, C0, G0, J; q1 + q2 by angle addition): 4 trig;
* ``log|e_i|`` and ``log|S_i|`` for the fractional powers, one log per base shared by its
  exponents (``|e|^(a-1) = |e|^a / |e|``): 2 joints x 2 = 4 log;
* ``exp`` of ``a1 log|e|``, ``b1 log|e|``, ``a2 log|S|``, ``b2 log|S|``: 2 x 4 = 8 exp;
* the 16 RBF activations: with every centre on the diagonal and evenly spaced they are a
  geometric sequence times one Gaussian, so 2 exp at the very least.

That is 16 trig + 16 log + 40 exp per trajectory-step (the multisine force adds more; not
counted). :func:`transcendental_ceiling` times exactly that work in one fused elementwise
pass per step, scanned over steps like the real loop, and with *no* other arithmetic, with
either set of functions: XLA's own (``functions="xla"``; its sine and cosine are scalar libm
calls), or the vectorised ones the loop itself uses (``"vectorised"``:
``ftsmc_jax._fastmath``, sin and cos of an angle from one ``sincos``). No program that
computes this loop in this precision with those functions can beat that rate on this
machine. ``ftsmc bench`` reports both beside the loop's rate.
"""
from __future__ import annotations

#: per trajectory-step: (trig, log, exp), derived in the module docstring
MINIMAL_WORK = {"trig": 16, "log": 16, "exp": 40}


FUNCTIONS = ("xla", "vectorised")


def transcendental_step(x, functions="xla"):
    """One step's unavoidable transcendental work on lanes ``x`` (B,), batch innermost (the
    best layout), with ``functions`` (one of ``FUNCTIONS``). Every result feeds the returned
    value, so nothing can be eliminated."""
    import jax.numpy as jnp

    from ftsmc_jax import _fastmath as fm

    acc = jnp.zeros_like(x)
    for k in range(MINIMAL_WORK["trig"] // 2):
        if functions == "xla":
            acc = acc + jnp.sin(x + 0.1 * k) + jnp.cos(x - 0.1 * k)
        else:
            s, c = fm.sincos(x + 0.1 * k)
            acc = acc + s + c
    log, exp = (jnp.log, jnp.exp) if functions == "xla" else (fm.log, fm.exp)
    for k in range(MINIMAL_WORK["log"]):
        acc = acc + log(x + 0.01 * k)
    for k in range(MINIMAL_WORK["exp"]):
        acc = acc + exp(-x * (0.1 + 0.01 * k))
    # a tiny increment keeps x in (0.1, 1.1), where every function is on its common path
    return x + 1e-12 * acc


def transcendental_ceiling(precision: str, batch: int, steps: int, repeats: int,
                           functions: str = "xla") -> dict:
    """Median rate of ``steps`` scanned :func:`transcendental_step` passes over ``batch``
    lanes, as a bench result (name ``transcendental_ceiling``, or
    ``vectorised_transcendental_ceiling`` with the project's own functions)."""
    import jax
    import jax.numpy as jnp

    from .bench import _timed

    dtype = jnp.float64 if precision == "float64" else jnp.float32

    def run(x):
        return jax.lax.scan(lambda c, _: (transcendental_step(c, functions), None), x, None,
                            length=steps)[0]

    x = jnp.linspace(0.1, 1.0, batch, dtype=dtype)
    wall, compile_s, _ = _timed(run, (x,), repeats)
    name = ("" if functions == "xla" else f"{functions}_") + "transcendental_ceiling"
    return dict(name=name, batch=batch, steps=steps, precision=precision,
                traj_steps_per_s=batch * steps / wall, compile_s=compile_s, wall_s=wall,
                work_per_traj_step=dict(MINIMAL_WORK))
