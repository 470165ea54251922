"""What every study shares: where its configuration comes from, option checks with one-line
errors, the manifest that ``--resume`` compares, staged output and the precision switch.

A study is a frozen dataclass (a *spec*) and one function ``run_x(spec, out_dir) -> result``.
The command line only turns parsed arguments into specs; everything below works from Python
with no argparse. Every check raises :class:`~ftsmc_jax.config.ConfigError` with one line that
names the option (``--force-amplitude: ...``), which the command line turns into exit status 2.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from ._output import first_difference, value_at, write_text_atomic
from .config import ConfigError, resolve_config
from .config_keys import SEED_MAX  # noqa: F401 - the specs' seed limit, with the configuration's


@dataclasses.dataclass(frozen=True)
class ConfigSource:
    """The base configuration of a study: an optional TOML file and ``section.key=value``
    overrides (TOML values), applied in that order over the defaults."""

    config: str | None = None
    overrides: tuple[str, ...] = ()

    def resolve(self, values: dict | None = None, base: dict | None = None) -> dict:
        """The resolved configuration with the study's own typed ``values``
        (``{"simulation.t_final": 2.0}``) applied last, and the study's own defaults
        ``base`` (``{"simulation": {"method": "rk4"}}``) under the file and overrides."""
        return resolve_config(self.config, self.overrides, base=base, values=values)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Spec:
    """Base of every study spec: a frozen, keyword-only dataclass whose field names are the
    command's options. A list given for a field (as the command line and many Python callers
    hand them) is kept as a tuple, so that a spec stays hashable and immutable."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, list):
                object.__setattr__(self, f.name, tuple(value))


@dataclasses.dataclass(frozen=True, kw_only=True)
class ConfiguredSpec(Spec):
    """A spec of a study that runs on a configuration: ``config`` (a TOML file; None: the
    paper's setup) and ``overrides`` (``section.key=value``, the command line's ``--set``)."""

    config: str | None = None
    overrides: tuple[str, ...] = ()

    @property
    def source(self) -> ConfigSource:
        return ConfigSource(self.config, tuple(self.overrides))


def option_name(field: str) -> str:
    """How the command line spells a spec field: ``force_amplitude`` -> ``--force-amplitude``."""
    return "--" + field.replace("_", "-")


def fail(field: str, rule: str):
    raise ConfigError(f"{option_name(field)}: {rule}")


def check_int(value, field: str, minimum: int | None = None, maximum: int | None = None):
    """An integer (not a bool) in ``[minimum, maximum]``."""
    if isinstance(value, bool) or not isinstance(value, int):
        fail(field, f"must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        fail(field, f"must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        fail(field, f"must be <= {maximum}, got {value}")


def check_number(value, field: str, *, above=None, at_least=None, below=None):
    """A finite number with optional strict (``above``, ``below``) or inclusive (``at_least``)
    limits."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        fail(field, f"must be a finite number, got {value!r}")
    if above is not None and not value > above:
        fail(field, f"must be > {above:g}, got {value}")
    if at_least is not None and not value >= at_least:
        fail(field, f"must be >= {at_least:g}, got {value}")
    if below is not None and not value < below:
        fail(field, f"must be < {below:g}, got {value}")


def check_range(pair, field: str, *, above=None, at_least=None, what: str = ""):
    """A finite ``(lo, hi)`` with ``lo <= hi`` and ``lo`` above (or at least) a limit."""
    if len(pair) != 2:
        fail(field, f"must be two numbers LO HI, got {pair!r}")
    lo, hi = pair
    ok = all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
             for v in pair) and lo <= hi
    if ok and above is not None:
        ok = lo > above
    if ok and at_least is not None:
        ok = lo >= at_least
    if not ok:
        limit = (f"{above:g} < LO" if above is not None else
                 f"{at_least:g} <= LO" if at_least is not None else "LO")
        fail(field, f"need {limit} <= HI, finite{what}; got {lo} {hi}")


def check_choice(value, field: str, choices, what: str = "value"):
    if value not in choices:
        fail(field, f"unknown {what} {value!r} (known: {', '.join(choices)})")


def as_plain(obj):
    """A spec (or anything JSON-like with tuples) as plain JSON values, for manifests."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    return json.loads(json.dumps(obj, default=list))


def prepare_output(out_dir, manifest: dict, *, resume: bool, manifest_path: Path,
                   what: str, shared: bool = False) -> bool:
    """Claim ``out_dir`` for a resumable study; returns True when it continues a run there.

    A new folder gets ``manifest`` (everything that determines the results) at
    ``manifest_path``. A folder that has one is refused unless ``resume`` is set (or
    ``shared``: another process of the same study made it), and refused with the first option
    that differs if the run there was different. A folder that holds files but no such
    manifest (another command's results) is refused: the two runs' files would mix."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out_dir}: exists and is not a directory")
    path = Path(manifest_path)
    # (``shared``: the other processes may see the folder before process 0's manifest)
    if not shared and not path.exists() and out.is_dir() and any(out.iterdir()):
        raise ConfigError(f"--out {out_dir}: is not empty and holds no {what} (no "
                          f"{path.relative_to(out)}); choose a new or an empty folder")
    if path.exists():
        old = json.loads(path.read_text())
        changed = first_difference(old, manifest)
        if not resume and not (shared and changed is None):
            raise ConfigError(f"--out {out_dir}: holds a {what} already; add --resume to "
                              "continue it, or choose another folder")
        if changed is not None:
            raise ConfigError(f"--resume: option {changed!r} differs from the run in "
                              f"{out_dir} ({value_at(old, changed)!r} there)")
        return True
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return False


def enable_precision() -> None:
    """Make float64 available (the configuration's ``simulation.precision`` then picks the
    dtype of every array). Study entry points call this when they start, never at import:
    the library does not flip global JAX flags behind an importer's back."""
    import jax

    jax.config.update("jax_enable_x64", True)
