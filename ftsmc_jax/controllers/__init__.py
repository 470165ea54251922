"""The control laws and their registry.

``REGISTRY`` maps each configuration name (``controller.kind``) to an :class:`Entry`: the
controller's class, how to build it from a resolved configuration, and the configuration
sections it brings (their keys join the schema, the TOML writer and the README table). The
rest of the program asks the entry or the controller object, never compares names. Adding a
controller is one module plus one entry here (docs/extending.md).
"""
from __future__ import annotations

import dataclasses
from typing import Callable

from ..config_keys import Section
from .base import Command, Controller, Measurement
from .ftsmc import (FTSMC, FTSMCRBF, RBF_SECTION, RBFState, build_ftsmc, build_ftsmc_rbf,
                    fixed_time_torque, gains_from_config)
from .ntsmc import NTSMC, NTSMC_SECTION, build_ntsmc
from .smc import SMC_SECTION, BoundaryLayerSMC, build_smc


@dataclasses.dataclass(frozen=True)
class Entry:
    """One registered controller: ``cls`` (a :class:`Controller` pytree dataclass),
    ``build(cfg, dtype)`` (the controller of a resolved configuration), ``sections`` (the
    configuration sections it owns) and ``summary`` (one line for people)."""

    cls: type
    build: Callable
    sections: tuple[Section, ...] = ()
    summary: str = ""

    @property
    def name(self) -> str:
        return self.cls.name

    @property
    def obeys_reaching_law(self) -> bool:
        return self.cls.obeys_reaching_law

    @property
    def has_fixed_time_gains(self) -> bool:
        return self.cls.has_fixed_time_gains


REGISTRY: dict[str, Entry] = {e.name: e for e in (
    Entry(FTSMCRBF, build_ftsmc_rbf, (RBF_SECTION,),
          "the proposed law: fixed-time SMC with adaptive RBF compensation, (8)-(11), (20), (22)"),
    Entry(FTSMC, build_ftsmc, (), "the fixed-time SMC (8)-(11) without the network"),
    Entry(NTSMC, build_ntsmc, (NTSMC_SECTION,),
          "the comparison [15]: nonsingular terminal SMC with a boundary layer"),
    Entry(BoundaryLayerSMC, build_smc, (SMC_SECTION,),
          "conventional linear-surface SMC with a boundary layer (Slotine and Li 1991)"),
)}


def names() -> tuple[str, ...]:
    """The registered controllers' configuration names (``controller.kind``)."""
    return tuple(REGISTRY)


def lookup(name: str) -> Entry:
    """The registry entry of controller ``name`` (a KeyError for an unknown name)."""
    return REGISTRY[name]


def controller_sections() -> tuple[Section, ...]:
    """Every registered controller's own configuration sections, in registry order."""
    return tuple(s for e in REGISTRY.values() for s in e.sections)


__all__ = ["Command", "Controller", "Entry", "FTSMC", "FTSMCRBF", "Measurement", "NTSMC",
           "REGISTRY", "RBFState", "controller_sections", "fixed_time_torque",
           "gains_from_config", "lookup", "names"]
