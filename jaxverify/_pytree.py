"""Frozen dataclasses registered as JAX pytrees.

Array fields are pytree leaves; fields made with :func:`static_field` (sizes, names, flags)
are static metadata, part of the jit cache key.
"""

from __future__ import annotations

import dataclasses

import jax


def static_field(**kwargs):
    """A dataclass field that is static pytree metadata (hashable, not traced)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass and register it as a pytree."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


def has_shape(value) -> bool:
    """True for arrays and tracers; False for the placeholders JAX puts in rebuilt pytrees."""
    return hasattr(value, "shape") and hasattr(value, "dtype")


def is_concrete(value) -> bool:
    """True for arrays whose values can be inspected (not tracers, not placeholders)."""
    return has_shape(value) and not isinstance(value, jax.core.Tracer)
