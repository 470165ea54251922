"""Frozen dataclasses that are JAX pytrees.

Array fields are leaves; fields listed in ``static`` are metadata (part of the tree
structure), so changing them recompiles instead of being traced.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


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
    """Stack a list of pytrees of one structure into one (a new leading axis on every leaf).

    Concrete leaves are stacked by numpy: ``jnp.stack`` of N arrays compiles a concatenation
    of N operands for each N and leaf shape (measured: 11.5 s for 2,000 scenarios, against
    0.73 ms each to build them). Traced leaves (inside ``jit``) go to ``jnp.stack``."""
    def stack(*leaves):
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return jnp.stack(leaves)
        return jnp.asarray(np.stack([np.asarray(x) for x in leaves]))

    return jax.tree_util.tree_map(stack, *trees)


def tree_select(flag, new, old):
    """``new`` where ``flag`` else ``old``, leaf by leaf (a masked update inside a loop)."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(flag, a, b), new, old)
