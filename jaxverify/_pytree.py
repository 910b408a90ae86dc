"""Frozen dataclasses registered as JAX pytrees, and arrays for their fields.

Array fields are pytree leaves; fields made with :func:`static_field` (sizes, names, flags)
are static metadata, part of the jit cache key.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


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


def array_module(*trees):
    """``jax.numpy`` if a leaf of ``trees`` is a tracer (a gradient or a jit reaches it), else
    ``numpy``: concrete data is then computed without an XLA program, where each eager jnp
    operation compiles one in a new process (10-15 ms each)."""
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))
    return jnp if traced else np


def as_array(x, dtype=None):
    """``jnp.asarray(x, dtype)``, except that concrete data (NumPy arrays, numbers, nested
    lists of them) goes to the device by ``jax.device_put``: in a new process ``jnp.asarray``
    compiles a small XLA program for every shape it meets (10-20 ms each, most of the setup of
    a one-shot command such as ``jaxverify certify``). JAX arrays and tracers pass through
    ``jnp.asarray``. The dtype is canonicalised as ``jnp.asarray`` does (float32 unless x64)."""
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype)
    try:
        data = np.asarray(x, dtype)
    except jax.errors.TracerArrayConversionError:  # a list holding a tracer
        return jnp.asarray(x, dtype)
    if data.dtype == object:
        return jnp.asarray(x, dtype)
    return jax.device_put(data)
