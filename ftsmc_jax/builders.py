"""From a resolved configuration (``ftsmc_jax.config``) to the parameter pytrees of a run:
the shared :class:`~ftsmc_jax.closed_loop.System`, one trajectory's
:class:`~ftsmc_jax.closed_loop.Scenario`, the time grid and the metric definitions."""
from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp

from ._machine import FORWARD_STATE_COPIES, check_lanes_fit, memory_bytes
from .arm import Arm
from .closed_loop import Scenario, System
from .controllers import gains_from_config, lookup
from .forces import sample_force, trajectory_key
from .grid import TimeGrid, time_grid
from .metrics import MetricConfig
from .plant import PlantErrors
from .reference import Reference
from .surface import Gains


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """What a resolved configuration turns into."""

    config: dict
    system: System
    scenario: Scenario
    grid: TimeGrid
    metric_config: MetricConfig
    dtype: object
    theta: float


def compiled_structure(setup: Setup) -> tuple:
    """What a program built from ``setup`` depends on besides the arrays it takes as arguments
    (the system and scenario): their tree structure (controller kind, torque limit on/off,
    the e'' source, ...), shapes and dtypes, the whole ``[simulation]`` table (the grid or
    the error control: method, tolerances and step budget included) and the metrics'
    settings. Setups with equal keys compile to the same program; a hashable key."""
    leaves, treedef = jax.tree_util.tree_flatten((setup.system, setup.scenario))
    # the grid or the error control by the table it is built from (TimeGrid has no ==)
    sim = setup.config["simulation"]
    integration = tuple((k, sim[k]) for k in sorted(sim))
    return (treedef, tuple((x.shape, str(x.dtype)) for x in leaves), integration,
            setup.metric_config)


def dtype_of(cfg) -> object:
    return jnp.float64 if cfg["simulation"]["precision"] == "float64" else jnp.float32


def build_grid(cfg) -> TimeGrid:
    s = cfg["simulation"]
    return time_grid(s["t_final"], s["dt"], s["dt_first"], s["growth"], s["save_every"])


def build_gains(cfg, dtype) -> Gains:
    """The fixed-time gains of ``[controller]`` (whatever law is in use: the bounds of (14),
    (19) and (27) are about them)."""
    return gains_from_config(cfg, dtype)


def build_system(cfg, dtype=None) -> System:
    dtype = dtype or dtype_of(cfg)
    a = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    arm, ref, c = (cfg[s] for s in ("arm", "reference", "controller"))
    n = len(arm["masses"])
    dynamics = arm["dynamics"]
    if dynamics == "auto":
        dynamics = "closed-form" if n == 2 else "autodiff"
    step = ref["kind"] == "step"
    return System(
        arm=Arm(masses=a(arm["masses"]), lengths=a(arm["lengths"]), com=a(arm["com"]),
                inertias=a(arm["inertias"]), gravity=a(arm["gravity"])),
        reference=Reference(amplitude=a(ref["amplitude"]), frequency=a(ref["frequency"]),
                            phase=a(ref["phase"]), offset=a(ref["offset"]),
                            step_time=a(ref["step_time"] if step else 0.0),
                            step_size=a(ref["step_size"] if step else [0.0] * n)),
        controller=lookup(c["kind"]).build(cfg, dtype),
        torque_limit=a(c["torque_limit"]),
        dynamics=dynamics, torque_limited=c["torque_limit"] > 0)


def build_force(cfg, index, dtype):
    d = cfg["disturbance"]
    return sample_force(d["kind"], trajectory_key(d["seed"], index), amplitude=d["amplitude"],
                        t_final=cfg["simulation"]["t_final"], components=d["components"],
                        frequency_band=tuple(d["frequency_band"]), steps=d["steps"],
                        dtype=dtype)


def build_scenario(cfg, dtype=None, index=0) -> Scenario:
    dtype = dtype or dtype_of(cfg)
    p = cfg["plant"]
    return Scenario(q0=jnp.asarray(cfg["initial"]["q"], dtype),
                    dq0=jnp.asarray(cfg["initial"]["dq"], dtype),
                    errors=PlantErrors(mass=jnp.asarray(p["mass_error"], dtype),
                                       coriolis=jnp.asarray(p["coriolis_error"], dtype),
                                       gravity=jnp.asarray(p["gravity_error"], dtype)),
                    force=build_force(cfg, index, dtype))


def build_scenarios(cfg, count: int, dtype=None, q0=None, dq0=None) -> Scenario:
    """Scenarios ``0 .. count - 1`` of ``cfg`` stacked on a leading axis: each index's
    :func:`build_scenario`, built by one ``vmap`` over the indices (built one by one, each
    costs ~0.7 ms of dispatch: 12 min for a million). The same draws, bit for bit, except
    that a multisine's amplitudes, normalised by their sum, may differ in the last bits:
    XLA orders a large array's sum differently. ``q0`` and ``dq0`` (``(count, joints)``), where
    given, replace the configured initial state."""
    dtype = dtype or dtype_of(cfg)
    batch = jax.vmap(lambda index: build_scenario(cfg, dtype, index))(jnp.arange(count))
    if q0 is not None:
        batch = batch.replace(q0=jnp.asarray(q0, dtype))
    if dq0 is not None:
        batch = batch.replace(dq0=jnp.asarray(dq0, dtype))
    return batch


def build_metric_config(cfg) -> MetricConfig:
    return MetricConfig(**cfg["metrics"])


def build_setup(cfg) -> Setup:
    dtype = dtype_of(cfg)
    return Setup(config=cfg, system=build_system(cfg, dtype), scenario=build_scenario(cfg, dtype),
                 grid=build_grid(cfg), metric_config=build_metric_config(cfg), dtype=dtype,
                 theta=cfg["bounds"]["theta"])


def lane_state_bytes(cfg) -> tuple[int, int]:
    """The bytes of one trajectory's loop state (q, q' and the controller's own state, e.g.
    the network's weights) and of the stiff pair's Jacobian and LU factors, should that pair
    run (two square matrices of the state's size). From the shapes alone: nothing is
    allocated, so it can size a network too large to build."""
    from .closed_loop import initial_state

    dtype = dtype_of(cfg)
    with warnings.catch_warnings():
        # before a study enables float64, JAX warns of every float64 array it would truncate;
        # only the shapes count here (the width is the configuration's)
        warnings.simplefilter("ignore", UserWarning)
        shapes = jax.eval_shape(lambda: initial_state(build_system(cfg, dtype),
                                                      build_scenario(cfg, dtype)))
    leaves = jax.tree_util.tree_leaves(shapes)
    values = sum(math.prod(x.shape) for x in leaves)
    width = jnp.dtype(dtype).itemsize
    return values * width, 2 * values * values * width


def check_batch_fits(cfg, lanes: int, option: str, method: str | None = None,
                     gradient: bool = False) -> None:
    """Refuse (one-line ConfigError naming ``option``) ``lanes`` trajectories of ``cfg`` run
    at once by ``method`` (default: the configured one) whose loop states cannot fit this
    machine's memory (``_machine.check_lanes_fit``). For a ``gradient`` (reverse mode) each
    trajectory keeps a state per step: per step of the fixed grid, or per attempt of the
    ``max_steps`` that an error-controlled pair's differentiable loop scans over."""
    state, jacobian = lane_state_bytes(cfg)
    method = method or cfg["simulation"]["method"]
    # the stiff pair runs forward as the method or as Dormand-Prince's fallback
    fallback = method == "dopri5" and cfg["simulation"]["stiff_fallback"] == "rodas4"
    if gradient or not (method == "rodas4" or fallback):
        jacobian = 0
    if (fallback and jacobian
            and lanes * state * FORWARD_STATE_COPIES[method] <= memory_bytes()):
        # only the stiff fallback's Jacobian does not fit: say how to go without it
        option = f"{option} (or simulation.stiff_fallback = \"none\")"
    stored = 0
    if gradient:
        stored = (build_grid(cfg).n_steps if method == "rk4"
                  else cfg["simulation"]["max_steps"])
    check_lanes_fit(lanes, state, method, option, stored_steps=stored,
                    jacobian_bytes=jacobian)
