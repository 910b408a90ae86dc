"""Jitted functions kept as serialized exports (:mod:`jax.export`) beside JAX's persistent
compilation cache, so that a new process neither traces nor lowers them again.

JAX's persistent cache (``jax_compilation_cache_dir``, which the command line sets) skips XLA's
compilation only; tracing the per-variable linearisations of Theorem 1's LMIs
(:mod:`jaxverify.sdp.compile`) was still most of a one-shot ``jaxverify certify``. When that
cache is set, :func:`stored_call` keeps the export of each function it is given in
``<cache dir>/jaxverify-exported/``, one file per key, and later processes call the stored
export. The key is a hash of: this format, JAX's and jaxlib's versions, jaxverify's source,
the backend, the x64 flag, the function's identity (the objects it closes over: their
repr) and the tree structure, shapes and dtypes of its arguments. Only identities whose whole
behaviour that key covers are stored: objects defined in jaxverify whose repr holds no object
address and no numpy elision; anything else is simply jitted. A file that cannot be read is
traced again and replaced; one that cannot be written leaves the call jitted.

What is stored: the LMIs' linearisations, and the network's bounds that give the LMIs their
constants (the pre-activation intervals and sectors of
:func:`~jaxverify.certificates.problem.network_model`, the generalized saturation's output
lines). No entry is stale: the key covers jaxverify's source and JAX's versions. A wrong
linearisation could only cost a certificate, since the float64 check of a returned point
(:func:`~jaxverify.sdp.solve.check_point`) calls the LMI functions themselves. The bounds are
trusted as JAX's persistent cache is, which holds their compiled code beside them: only a file
altered by hand could change them, and ``JAXVERIFY_CACHE_DIR=off`` runs without either cache
(e.g. ``JAXVERIFY_CACHE_DIR=off jaxverify check CERT.json`` for a check that reads no cache).
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax import export as jax_export

SUBDIR = "jaxverify-exported"
"""Folder of the exports inside JAX's compilation cache folder."""
FORMAT = 1
"""Version of the key's layout; a change makes every stored export a miss."""
_PACKAGE = Path(__file__).resolve().parent.parent


def store() -> Path | None:
    """Where exports are kept: beside JAX's persistent compilation cache, or None (it is off)."""
    where = jax.config.jax_compilation_cache_dir
    return Path(where) / SUBDIR if where else None


@functools.cache
def fingerprint() -> str:
    """sha256 of JAX's and jaxlib's versions and jaxverify's Python source (every ``.py`` file,
    path and bytes)."""
    digest = hashlib.sha256(f"{jax.__version__} {jax.lib.__version__}".encode())
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(_PACKAGE)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _covered(obj: Any) -> bool:
    """Whether the key covers ``obj``'s behaviour: jaxverify's objects, plain data in tuples."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return True
    if isinstance(obj, tuple):
        return all(_covered(o) for o in obj)
    return type(obj).__module__.split(".")[0] == "jaxverify"


def key(identity: Any, args: tuple) -> str | None:
    """The store's key of ``identity`` called on ``args``, or None where it is not stable."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    return _key(identity, _arrays(leaves), tree)


def _arrays(leaves: list) -> list:
    """Leaves as arrays: JAX arrays as they are, numbers and NumPy data as NumPy arrays."""
    return [x if isinstance(x, jax.Array) else np.asarray(x) for x in leaves]


def _key(identity: Any, leaves: list, tree: Any) -> str | None:
    if not _covered(identity):
        return None
    avals = [(x.shape, x.dtype.name) for x in leaves]
    text = repr((FORMAT, fingerprint(), jax.default_backend(), bool(jax.config.jax_enable_x64),
                 identity, str(tree), avals))
    if " at 0x" in text or "..." in text:  # an object's address, numpy's elision
        return None
    return hashlib.sha256(text.encode()).hexdigest()[:40]


@functools.lru_cache(maxsize=256)
def _read(path: Path) -> Callable:
    """The stored export at ``path``, jitted; raises where it is missing or unreadable (not
    cached then, so that a rewritten file is read)."""
    return jax.jit(jax_export.deserialize(bytearray(path.read_bytes())).call)


def _write(path: Path, blob: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        os.fchmod(fd, 0o644)  # as JAX's cache files, not mkstemp's 0600
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)  # atomic: concurrent writers leave one whole file
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def stored_call(jitted: Callable, args: tuple, identity: Any) -> Any:
    """``jitted(*args)``, through the stored export of ``jitted`` where :func:`store` is set and
    ``identity`` (what ``jitted`` closes over, e.g. an LMI function and its variables) has a
    stable :func:`key`; the export is made and stored on the first call.

    ``args`` is a tuple of pytrees of arrays and numbers; numbers are passed as arrays of their
    own dtypes (Python floats as float64 under x64).
    """
    where = store()
    if where is None:
        return jitted(*args)
    leaves, tree = jax.tree_util.tree_flatten(args)
    leaves = _arrays(leaves)
    name = _key(identity, leaves, tree)
    if name is None:
        return jitted(*args)
    path = where / f"{name}.bin"
    try:
        fn = _read(path)
    except Exception:  # missing, truncated, or from another version: export it (again)
        try:
            flat = jax.jit(lambda *xs: jitted(*jax.tree_util.tree_unflatten(tree, xs)))
            _write(path, bytes(jax_export.export(flat)(*leaves).serialize()))
            fn = _read(path)
        except Exception:  # not exportable or not writable: as if the cache were off
            return jitted(*args)
    return fn(*leaves)
