"""The vocabulary of the configuration schema: a :class:`Key` (default, type, rule, unit,
help) and a :class:`Section` (a named table of keys).

The schema itself (``ftsmc_jax.schema``) is built from these, together with the sections that
each registered controller brings. Everything about a key lives in its one ``Key``: the
default the resolver fills in, the check the validator runs, the line of the README's
configuration table. A key's check never changes the value it checks; turning a scalar into
one value per joint and integers into floats is :meth:`Key.normalise`, which returns a new
value.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Callable


class ConfigError(ValueError):
    """A bad configuration value, key or file; the message is one line."""


#: default of a key computed from other keys of its section (``Key.derive``)
DERIVED = "derived"


@dataclasses.dataclass(frozen=True)
class Rule:
    """A condition on every number of a value, with the words of its error message."""

    text: str
    holds: Callable[[float], bool]


POSITIVE = Rule("must be > 0", lambda v: v > 0)
NONNEGATIVE = Rule("must be >= 0", lambda v: v >= 0)
UNIT_INTERVAL = Rule("must lie strictly between 0 and 1", lambda v: 0 < v < 1)
ABOVE_ONE = Rule("must be > 1", lambda v: v > 1)
MODEL_ERROR = Rule("must be > -1, the true term is (1 + error) times the nominal one",
                   lambda v: v > -1)

#: the kinds of value a key holds
NUMBER, INTEGER, CHOICE, PER_JOINT, LIST = "number", "integer", "choice", "per-joint", "list"
#: the largest random seed: ``jax.random.PRNGKey`` takes a 64-bit integer
SEED_MAX = 2**63 - 1


@dataclasses.dataclass(frozen=True)
class Key:
    """One configuration key.

    kind: ``number`` (a scalar), ``integer`` (in ``[minimum, maximum]``), ``choice`` (one of
    ``choices``), ``per-joint`` (one number per joint; a scalar applies to every joint) or
    ``list`` (a fixed number of numbers: the default's length). ``rule`` applies to every
    number of the value. ``derive(section)`` computes a ``DERIVED`` default from the other
    keys of the section (``derived_text`` says how, for the README). ``unit`` and ``help`` are
    for people.
    """

    name: str
    default: object
    kind: str = NUMBER
    rule: Rule | None = None
    choices: tuple = ()
    minimum: int = 0
    # an integer reaches a jitted program as a 32-bit one (a seed as a 64-bit key): beyond it
    # the program's argument overflows
    maximum: int = 2**31 - 1
    unit: str = ""
    help: str = ""
    derive: Callable[[dict], object] | None = None
    derived_text: str = ""

    def normalise(self, value, where: str, joints: int):
        """The value in its explicit form (floats, one per joint where per-joint), or a
        ConfigError naming ``where``. Scalars of kind ``number`` keep their TOML type."""
        if self.kind == CHOICE:
            if value not in self.choices:
                raise ConfigError(f"{where}: must be one of {', '.join(self.choices)} "
                                  f"(got {value!r})")
            return value
        if self.kind == INTEGER:
            if (isinstance(value, bool) or not isinstance(value, int)
                    or not self.minimum <= value <= self.maximum):
                raise ConfigError(f"{where}: must be an integer in [{self.minimum}, "
                                  f"{self.maximum}] (got {value!r})")
            return value
        if self.kind == PER_JOINT:
            if _is_number(value):
                value = [value] * joints   # a scalar applies to every joint
            if not isinstance(value, list) or len(value) != joints:
                raise ConfigError(f"{where}: must be a list of {joints} numbers, one per joint "
                                  f"(got {value!r})")
            return [_number(v, where) for v in value]
        if self.kind == LIST:
            length = len(self.default)
            if not isinstance(value, list) or len(value) != length:
                raise ConfigError(f"{where}: must be a list of {length} numbers "
                                  f"(got {value!r})")
            return [_number(v, where) for v in value]
        _number(value, where)
        return value

    def check(self, value, where: str) -> None:
        """Raise a ConfigError naming ``where`` unless every number of ``value`` obeys the
        rule (``value`` is normalised; it is not changed)."""
        if self.rule is None or self.kind in (CHOICE, INTEGER):
            return
        values = value if isinstance(value, list) else [value]
        if not all(self.rule.holds(float(v)) for v in values):
            raise ConfigError(f"{where}: {self.rule.text} (got {value!r})")

    def describe(self) -> str:
        """The key as one entry of the README's configuration table."""
        note = f" ({self.help})" if self.help else ""
        if self.kind == CHOICE:
            text = " \\| ".join(f"`{c}`" for c in self.choices)
            if self.default != self.choices[0]:
                note = f" (default `{self.default}`{'; ' + self.help if self.help else ''})"
            return f"`{self.name}` {text}{note}"
        if self.default == DERIVED:
            return f"`{self.name}` (= {self.derived_text}){note}"
        unit = f" {self.unit}" if self.unit else ""
        return f"`{self.name}` `{toml_value(self.default)}`{unit}{note}"


@dataclasses.dataclass(frozen=True)
class Section:
    """A named table of keys, ``[name]`` in the TOML file. ``help`` heads its README row;
    ``checks`` are rules that involve several keys: ``check(cfg)`` raises a ConfigError."""

    name: str
    keys: tuple[Key, ...]
    help: str = ""
    checks: tuple[Callable[[dict], None], ...] = ()

    def key(self, name: str) -> Key:
        return next(k for k in self.keys if k.name == name)

    def defaults(self) -> dict:
        return {k.name: k.default for k in self.keys}


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(value, where):
    if not _is_number(value):
        raise ConfigError(f"{where}: must be a number (got {value!r})")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite (got {value!r})")
    return float(value)


def toml_value(v) -> str:
    """``v`` as a TOML value (reads back to the same value)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")
