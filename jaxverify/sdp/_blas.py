"""The thread count of the OpenBLAS libraries loaded in this process, set for a block of code.

The interior-point method's NumPy / SciPy / LAPACK work is on small matrices (``k x k`` blocks,
the ``m x m`` Schur factor, which XLA's Cholesky also hands to SciPy's LAPACK), where BLAS
threads only synchronise; while other processes keep the cores busy, they wait for each other.
Measured on this project's 2-core machine with two other processes running: the paper's SDP in
2.3 s with one BLAS thread, 28 s with two; and the iteration count depended on the thread count
(round-off). :func:`blas_threads` sets the count of every loaded OpenBLAS (NumPy's and SciPy's
wheels each bring one) and restores it on exit. Other BLAS libraries are left alone. The count
is process-wide: another thread's BLAS calls during the block run with it too.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
from collections.abc import Iterator

_SYMBOLS = (
    ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
    ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
    ("openblas_get_num_threads64_", "openblas_set_num_threads64_"),
    ("openblas_get_num_threads", "openblas_set_num_threads"),
)
"""``(get, set)`` symbol pairs of OpenBLAS builds (SciPy's wheels prefix and suffix them)."""


def _loaded_openblas() -> tuple[str, ...]:
    """Paths of the OpenBLAS shared libraries mapped into this process (Linux; else none)."""
    try:
        with open("/proc/self/maps") as f:
            paths = {line.split()[-1] for line in f if "/" in line}
    except OSError:
        return ()
    return tuple(sorted(p for p in paths if "openblas" in p.rsplit("/", 1)[-1].lower()))


@functools.lru_cache(maxsize=None)
def _controls(path: str):
    """``(get, set)`` of the library at ``path``, or None."""
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    for get, put in _SYMBOLS:
        if hasattr(lib, get) and hasattr(lib, put):
            getter, setter = getattr(lib, get), getattr(lib, put)
            getter.restype, setter.restype, setter.argtypes = ctypes.c_int, None, [ctypes.c_int]
            return getter, setter
    return None


@contextlib.contextmanager
def blas_threads(count: int | None) -> Iterator[None]:
    """Runs the block with ``count`` OpenBLAS threads (None: as they are), then restores them."""
    if count is None:
        yield
        return
    saved = []
    for path in _loaded_openblas():
        controls = _controls(path)
        if controls is not None:
            saved.append((controls[1], controls[0]()))
            controls[1](count)
    try:
        yield
    finally:
        for setter, old in saved:
            setter(old)


def current_blas_threads() -> dict[str, int]:
    """``{library file name: thread count}`` of the loaded OpenBLAS libraries (for tests)."""
    out = {}
    for path in _loaded_openblas():
        controls = _controls(path)
        if controls is not None:
            out[path.rsplit("/", 1)[-1]] = int(controls[0]())
    return out
