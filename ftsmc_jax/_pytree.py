"""Frozen dataclasses that are JAX pytrees.

Array fields are leaves; fields listed in ``static`` are metadata (part of the tree
structure), so changing them recompiles instead of being traced.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


def pytree_dataclass(cls=None, *, static: tuple[str, ...] = ()):
    """Decorator: ``@pytree_dataclass`` or ``@pytree_dataclass(static=("kind",))``."""

    def wrap(c):
        c = dataclasses.dataclass(frozen=True)(c)
        names = [f.name for f in dataclasses.fields(c)]
        data = [n for n in names if n not in static]
        jax.tree_util.register_dataclass(c, data_fields=data, meta_fields=list(static))
        c.replace = lambda self, **kw: dataclasses.replace(self, **kw)
        return c

    return wrap if cls is None else wrap(cls)


def tree_stack(trees):
    """Stack a list of pytrees of one structure into one (a new leading axis on every leaf)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


def tree_select(flag, new, old):
    """``new`` where ``flag`` else ``old``, leaf by leaf (a masked update inside a loop)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(flag, a, b), new, old)
