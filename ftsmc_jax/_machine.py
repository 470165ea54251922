"""What this machine holds: the size checks that refuse a run before any work starts, and the
CPU features that pick compiler options."""
from __future__ import annotations

import os


def memory_bytes() -> int:
    """Physical memory of this machine (bytes)."""
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:   # not on Linux
        return os.cpu_count() or 1


def has_avx512() -> bool:
    """Whether this CPU has AVX-512's foundation (``avx512f`` among /proc/cpuinfo's flags;
    False where there is no such file: not Linux, or not x86)."""
    try:
        with open("/proc/cpuinfo") as f:
            return any(line.startswith("flags") and " avx512f" in line for line in f)
    except OSError:
        return False


def format_bytes(size: float) -> str:
    """``size`` bytes in binary units, three significant digits (``"393 TiB"``)."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if size < 1024 or unit == "PiB":
            return f"{size:.3g} {unit}"
        size /= 1024


#: copies of one trajectory's loop state that a batch's loop holds at once, at the least: the
#: largest single buffer XLA allocated for one trajectory of a 1e8-node network held 10
#: copies of its weights under the error-controlled pairs and 5.5 on the fixed grid (measured
#: from the RESOURCE_EXHAUSTED messages under a memory limit); the whole program holds more
FORWARD_STATE_COPIES = {"dopri5": 10, "rodas4": 10, "rk4": 5}


def check_lanes_fit(lanes: int, state_bytes: int, method: str, option: str,
                    stored_steps: int = 0, jacobian_bytes: int = 0) -> None:
    """Refuse (one-line ConfigError naming ``option``) a batch of ``lanes`` trajectories
    whose loop states cannot fit this machine's memory at once: ``state_bytes`` each, times
    :data:`FORWARD_STATE_COPIES` of ``method``, plus ``jacobian_bytes`` each (the stiff pair's
    Jacobian and its factors), or, in reverse mode, one state per step for ``stored_steps``
    steps. A lower bound: what it refuses cannot run here, and not all it accepts can."""
    from .config_keys import ConfigError

    copies = stored_steps or FORWARD_STATE_COPIES.get(method, 1)
    one = state_bytes * copies + (0 if stored_steps else jacobian_bytes)
    need, memory = lanes * one, memory_bytes()
    if need > memory:
        held = (f"one state per step for {stored_steps:.3g} steps, for the gradient"
                if stored_steps else f"{copies} copies of its loop state"
                + (f" and {format_bytes(jacobian_bytes)} for the stiff pair's Jacobian and "
                   "its factors" if jacobian_bytes else ""))
        what = ("one trajectory needs" if lanes == 1 else
                f"{lanes:,} trajectories at once need")
        each = f"{held}" if lanes == 1 else f"{format_bytes(one)} each: {held}"
        raise ConfigError(
            f"{option}: {what} at least {format_bytes(need)} of memory ({each}), more than "
            f"this machine's {format_bytes(memory)}")
