"""Compiled programs kept between runs of ``ftsmc`` (JAX's persistent compilation cache).

Every command compiles its programs afresh in a new process: 10-25 s each for a study's
error-controlled slice, about 100 s for ``reproduce``'s six batches. The programs depend only
on the configuration's shapes and static settings, so a second run of the same command (a
study run again with another seed, ``make demo`` again) can load them instead. A loaded
executable is the program compiled before, so results are byte-identical with or without it.
Every command but those of the command line's ``UNCACHED`` (``bench`` and ``throughput`` time
compilation) turns it on before its first compilation, and ends with one line on what it
loaded and kept. JAX keeps no program with a host callback: the fixed grid's progress
reports (``simulate`` and ``reproduce`` with ``method = "rk4"``) are compiled every time.

Where they are kept, in this order:

* ``JAX_COMPILATION_CACHE_DIR`` (JAX's own setting), or a cache directory already configured
  in this process (a test session, a notebook): left as it is;
* ``FTSMC_CACHE_DIR=off`` (or ``0``, ``none``, empty): nothing kept;
* otherwise ``$FTSMC_CACHE_DIR``, else ``$XDG_CACHE_HOME/ftsmc-jax``, else
  ``~/.cache/ftsmc-jax``; below it, one folder per host kind (``xla/<machine>-<hash>``).

The host kind is the processor (its model and instruction-set flags) and the JAX and jaxlib
versions: XLA compiles CPU code for the features of the machine it runs on, and JAX's cache
key names the platform but not those features, so a home directory shared by different
machines (a cluster's) must not hand one machine's executable to another. Each folder is
capped at :data:`MAX_BYTES`, least recently used entries removed first (JAX's eviction, which
needs the ``filelock`` package, a dependency of the project).
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import platform
import sys
from pathlib import Path

ENV = "FTSMC_CACHE_DIR"
OFF = ("off", "0", "none", "")
MAX_BYTES = 2 * 1024 ** 3


def _cpu_description() -> str:
    """The first processor's model name and flags (Linux ``/proc/cpuinfo``), or what
    ``platform`` knows elsewhere."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    wanted = ("model name", "flags", "features", "cpu part", "cpu implementer")
    lines = []
    for line in text.splitlines():
        if not line.strip():
            if lines:
                break           # the first processor's block is enough
            continue
        key = line.split(":", 1)[0].strip().lower()
        if key in wanted:
            lines.append(line.strip())
    return "\n".join(lines) or platform.processor()


def host_kind(cpu: str, machine: str, versions: str) -> str:
    """``<machine>-<12 hex digits>``: one folder per processor kind and JAX version."""
    digest = hashlib.sha256(f"{machine}\n{cpu}\n{versions}".encode()).hexdigest()[:12]
    return f"{machine or 'unknown'}-{digest}"


def cache_dir(environ) -> Path | None:
    """The folder this process would keep its programs in (None: nothing kept), by the rules
    of the module's docstring, less the check of JAX's own setting."""
    value = environ.get(ENV)
    if value is not None and value.strip().lower() in OFF:
        return None
    if value:
        base = Path(value).expanduser()
    elif environ.get("XDG_CACHE_HOME"):
        base = Path(environ["XDG_CACHE_HOME"]) / "ftsmc-jax"
    else:
        base = Path.home() / ".cache" / "ftsmc-jax"
    import jax
    import jaxlib

    versions = f"jax {jax.__version__} jaxlib {jaxlib.__version__}"
    return base / "xla" / host_kind(_cpu_description(), platform.machine(), versions)


def drop_unreadable(folder: Path) -> None:
    """Remove the entries written since the last call that do not decompress (a process
    stopped while writing one, a full disk).

    JAX writes an entry in place and never replaces one that exists, so a truncated entry
    would stay for good, with a warning and a fresh compilation on every later run. Only the
    entries newer than the folder's ``.checked`` stamp are read, so the check costs the size
    of what the last runs wrote, not of the whole folder."""
    try:
        from jax._src.compilation_cache import decompress_executable
    except ImportError:         # another JAX layout: leave the entries to JAX
        return
    stamp = folder / ".checked"
    since = stamp.stat().st_mtime_ns if stamp.exists() else 0
    stamp.touch()
    for entry in folder.glob("*-cache"):
        try:
            if entry.stat().st_mtime_ns < since:
                continue
            decompress_executable(entry.read_bytes())
        except FileNotFoundError:
            continue            # evicted meanwhile by another process
        except Exception:       # any decompression error: the entry is unusable
            entry.unlink(missing_ok=True)
            (folder / (entry.name[:-len("-cache")] + "-atime")).unlink(missing_ok=True)


class _Tally:
    """Programs loaded from the cache (with the compile time they saved) and programs
    compiled and written to it, counted from JAX's monitoring events since :func:`enable`."""
    loaded = 0
    saved_s = 0.0
    kept = 0
    listening = False           # the listeners are registered once per process


def _count(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _Tally.loaded += 1
    elif event == "/jax/compilation_cache/cache_misses":   # recorded when an entry is written
        _Tally.kept += 1


def _count_saved(event, seconds, **_):
    if event == "/jax/compilation_cache/compile_time_saved_sec":
        _Tally.saved_s += seconds


def _listen_once():
    if not _Tally.listening:
        import jax.monitoring

        jax.monitoring.register_event_listener(_count)
        jax.monitoring.register_event_duration_secs_listener(_count_saved)
        _Tally.listening = True


def summary(folder: Path | None) -> str | None:
    """One line on what the cache did in this process, or None when it did nothing."""
    if folder is None or not (_Tally.loaded or _Tally.kept):
        return None
    return (f"ftsmc: compiled programs: {_Tally.loaded} loaded ({_Tally.saved_s:.0f} s of "
            f"compilation saved), {_Tally.kept} compiled and kept, in {folder}")


def enable(environ=os.environ) -> Path | None:
    """Turn the cache on for this process (before its first compilation); returns the folder
    used, or None. A folder that cannot be made is reported on one line and the run goes on
    without it."""
    import jax

    _listen_once()
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        return Path(configured)
    folder = cache_dir(environ)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if not os.access(folder, os.W_OK):    # JAX would warn at every program it cannot write
            raise PermissionError(13, "not writable")
    except OSError as exc:
        print(f"ftsmc: note: compiled programs are not kept between runs ({exc.strerror}: "
              f"{folder}); set {ENV} to a writable folder, or to 'off'", file=sys.stderr)
        return None
    drop_unreadable(folder)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    if importlib.util.find_spec("filelock") is not None:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    return folder
