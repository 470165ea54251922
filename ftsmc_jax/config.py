"""Configuration: one TOML file whose every key has a default (the paper's setup,
docs/model.md §7), as the schema (``ftsmc_jax.schema``) defines it.

``resolve_config`` merges a file, ``--set section.key=value`` overrides and a study's typed
values over the defaults, puts every value in its explicit form and validates it; ``to_toml``
writes a resolved configuration back. Every problem raises :class:`ConfigError` with one line
naming the key and the rule. Turning a resolved configuration into parameter pytrees is
``ftsmc_jax.builders``.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from .config_keys import DERIVED, ConfigError, toml_value
from .schema import SECTIONS

__all__ = ["ConfigError", "load_toml", "parse_override", "resolve_config", "to_toml",
           "validate"]


# ----------------------------------------------------------------------------- loading
def parse_override(text: str) -> tuple[str, str, object]:
    """``section.key=value`` with a TOML value; a bare word is taken as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    name, raw = text.split("=", 1)
    name, raw = name.strip(), raw.strip()
    if name.count(".") != 1:
        raise ConfigError(f"--set {text!r}: the key must be section.key")
    section, key = name.split(".")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return section, key, value


def load_toml(path) -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: cannot read (not UTF-8 text)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML ({exc})") from None


def resolve_config(path=None, overrides=(), base: dict | None = None,
                   values: dict | None = None) -> dict:
    """Defaults <- ``base`` <- file <- overrides <- ``values``, validated. Returns a fully
    explicit nested dict (a new one; nothing passed in is changed). ``values`` maps
    ``"section.key"`` to typed values (what a study sets from its own options, never
    formatted back into strings)."""
    given: dict[str, dict] = {}

    def put(section, key, value, where):
        if section not in SECTIONS:
            raise ConfigError(f"{where}: unknown section [{section}] "
                              f"(known: {', '.join(SECTIONS)})")
        if key not in SECTIONS[section].defaults():
            raise ConfigError(f"{where}: unknown key {section}.{key} "
                              f"(known in [{section}]: {', '.join(SECTIONS[section].defaults())})")
        given.setdefault(section, {})[key] = value

    for source, data in (("base", base or {}), (str(path), load_toml(path) if path else {})):
        for section, table in data.items():
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: top-level key {section!r} must be a [section]")
            for key, value in table.items():
                put(section, key, value, source)
    for text in overrides:
        section, key, value = parse_override(text)
        put(section, key, value, f"--set {section}.{key}")
    for name, value in (values or {}).items():
        section, key = name.split(".")
        put(section, key, value, name)

    merged = {name: {k.name: given.get(name, {}).get(k.name, k.default) for k in s.keys}
              for name, s in SECTIONS.items()}
    cfg = _explicit(_with_derived(merged))
    validate(cfg)
    return cfg


def _with_derived(cfg: dict) -> dict:
    """``cfg`` with each ``DERIVED`` default computed from its section's other keys, and so
    is each callable value: a study's own default that depends on other keys (its ``base``
    may give ``simulation.rtol`` as a function of the ``[simulation]`` table, for the
    precision), taken in the schema's order as a derived default is."""
    out = {}
    for name, table in cfg.items():
        table = dict(table)
        for key in SECTIONS[name].keys:
            if callable(table[key.name]):
                table[key.name] = table[key.name](table)
            elif table[key.name] == DERIVED and key.derive is not None:
                try:
                    table[key.name] = key.derive(table)
                except (TypeError, ValueError):
                    pass   # the key it derives from is bad: normalising reports that one
        out[name] = table
    return out


def _joints(cfg) -> int:
    masses = cfg["arm"]["masses"]
    if not isinstance(masses, list) or not masses:
        raise ConfigError(f"arm.masses: must be a non-empty list of numbers (got {masses!r})")
    return len(masses)


def _explicit(cfg: dict) -> dict:
    """Every value in its explicit form (``Key.normalise``): a new dict."""
    n = _joints(cfg)
    return {name: {k.name: k.normalise(cfg[name][k.name], f"{name}.{k.name}", n)
                   for k in s.keys} for name, s in SECTIONS.items()}


# ----------------------------------------------------------------------------- validation
def validate(cfg: dict) -> None:
    """Raise a ConfigError (one line naming the key) unless every key of the explicit
    configuration ``cfg`` obeys its rule and every section its checks. Changes nothing."""
    n = _joints(cfg)
    for name, s in SECTIONS.items():
        for k in s.keys:
            where = f"{name}.{k.name}"
            k.check(k.normalise(cfg[name][k.name], where, n), where)
    for s in SECTIONS.values():
        for check in s.checks:
            check(cfg)


# ----------------------------------------------------------------------------- writing
def to_toml(cfg: dict) -> str:
    """The resolved configuration as TOML (reads back to the same values)."""
    lines = []
    for section, keys in cfg.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in keys.items()]
        lines.append("")
    return "\n".join(lines)

