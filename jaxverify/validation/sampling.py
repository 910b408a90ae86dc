"""Sampling of initial states: the unit ball, and the ellipsoid ``{x : x^T P1 x <= 1}`` through
the Cholesky factor of ``P1`` (Monte-Carlo samples and falsifier starts).

Monte-Carlo samples are drawn in fixed blocks of :data:`SAMPLE_BLOCK` samples, block ``b``
from ``jax.random.fold_in(key, b)``: sample ``i`` depends only on the key, ``i`` (and, for
whether it lies on the boundary, on ``i >= n_samples - round(boundary_fraction *
n_samples)``), so that any range of rows (:func:`sample_ellipsoid_rows`) is the same whatever
the chunks, devices or workers it is generated in, and memory is bounded by the range.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.result import Ellipsoid
from jaxverify.errors import SettingError, ShapeError

SAMPLE_BLOCK = 4096
"""Samples per block of random draws; block ``b`` is drawn from ``fold_in(key, b)``."""


def _check_fraction(boundary_fraction) -> None:
    if not 0.0 <= boundary_fraction <= 1.0:
        raise SettingError(f"expected boundary_fraction in [0, 1], got {boundary_fraction}")


def unit_ball(key, n: int, count: int, boundary_fraction: float) -> np.ndarray:
    """``(count, n)`` float64 points: uniform in the unit ball, the last
    ``round(boundary_fraction * count)`` exactly on the unit sphere (one draw of all
    ``count``: for the falsifier's few starts; Monte-Carlo samples use
    :func:`unit_ball_rows`)."""
    _check_fraction(boundary_fraction)
    k1, k2 = jax.random.split(key)
    g = np.asarray(jax.random.normal(k1, (count, n)), np.float64)
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    g = np.where(norm > 0, g / np.where(norm > 0, norm, 1.0), np.eye(n, 1).T)
    r = np.asarray(jax.random.uniform(k2, (count,)), np.float64) ** (1.0 / n)
    r[count - round(boundary_fraction * count):] = 1.0
    return g * r[:, None]


@functools.partial(jax.jit, static_argnames=("n", "dtype"))
def _block_draws(key, block, n, dtype):
    """Normal directions ``(SAMPLE_BLOCK, n)`` and uniforms ``(SAMPLE_BLOCK,)`` of one block."""
    k1, k2 = jax.random.split(jax.random.fold_in(key, block))
    return (jax.random.normal(k1, (SAMPLE_BLOCK, n), dtype),
            jax.random.uniform(k2, (SAMPLE_BLOCK,), dtype))


def unit_ball_rows(key, n: int, start: int, stop: int, count: int,
                   boundary_fraction: float) -> np.ndarray:
    """Rows ``start .. stop-1`` ``(stop - start, n)`` float64 of a set of ``count`` points in
    the unit ball: uniform, the last ``round(boundary_fraction * count)`` exactly on the unit
    sphere. Drawn block by block (:data:`SAMPLE_BLOCK`): the rows do not depend on how
    ``0 .. count-1`` is split into ranges; memory is that of the range (plus one block)."""
    _check_fraction(boundary_fraction)
    if not 0 <= start < stop <= count:
        raise SettingError(f"expected 0 <= start < stop <= count, got {start}, {stop}, {count}")
    dtype = jnp.result_type(float)  # float64 under jax.enable_x64, else float32
    gs, rs = [], []
    for b in range(start // SAMPLE_BLOCK, (stop - 1) // SAMPLE_BLOCK + 1):
        lo = max(start - b * SAMPLE_BLOCK, 0)
        hi = min(stop - b * SAMPLE_BLOCK, SAMPLE_BLOCK)
        g, r = jax.device_get(_block_draws(key, b, n=int(n), dtype=dtype))
        gs.append(np.asarray(g, np.float64)[lo:hi])
        rs.append(np.asarray(r, np.float64)[lo:hi])
    g, r = np.concatenate(gs), np.concatenate(rs)
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    g = np.where(norm > 0, g / np.where(norm > 0, norm, 1.0), np.eye(n, 1).T)
    r = r ** (1.0 / n)
    first_edge = count - round(boundary_fraction * count)
    r[np.arange(start, stop) >= first_edge] = 1.0
    return g * r[:, None]


def chol_factor(P1) -> np.ndarray:
    """``L^{-T}`` with ``P1 = L L^T``; ``x = L^{-T} y`` maps the unit ball onto the ellipsoid."""
    P1 = np.asarray(P1, np.float64)
    if P1.ndim != 2 or P1.shape[0] != P1.shape[1]:
        raise ShapeError(f"expected P1 of shape (n, n), got {P1.shape}")
    try:
        L = np.linalg.cholesky(0.5 * (P1 + P1.T))
    except np.linalg.LinAlgError:
        raise SettingError("expected P1 symmetric positive definite") from None
    return np.linalg.inv(L.T)


def _check_count(n_samples) -> int:
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) \
            or n_samples < 1:
        raise SettingError(f"expected n_samples an int >= 1, got {n_samples!r}")
    return int(n_samples)


def sample_ellipsoid_rows(key, P1, start: int, stop: int, n_samples: int,
                          boundary_fraction: float = 0.0) -> np.ndarray:
    """Rows ``start .. stop-1`` of :func:`sample_ellipsoid` ``(key, P1, n_samples,
    boundary_fraction)``, computed without the others (memory: ``stop - start`` rows).

    Row ``i`` depends on ``key``, ``i`` and whether ``i`` is among the boundary rows, not on
    the range asked for: the chunks of a Monte-Carlo run give the same samples whatever
    their size."""
    Ellipsoid(P1)  # checks shape, symmetry and definiteness
    P1 = np.asarray(P1, np.float64)
    n_samples = _check_count(n_samples)
    y = unit_ball_rows(key, P1.shape[0], int(start), int(stop), n_samples, boundary_fraction)
    x = y @ chol_factor(P1).T
    edge = np.arange(start, stop) >= n_samples - round(boundary_fraction * n_samples)
    if np.any(edge):
        e = x[edge]
        x[edge] = e / np.sqrt(np.einsum("ki,ij,kj->k", e, P1, e))[:, None]
    return x


def sample_ellipsoid(key, P1, n_samples: int, boundary_fraction: float = 0.0) -> np.ndarray:
    """``(n_samples, n)`` float64 points of ``{x : x^T P1 x <= 1}``.

    The first ``n_samples - round(boundary_fraction * n_samples)`` are uniform in the
    ellipsoid (``x = L^{-T} y``, ``P1 = L L^T``, ``y`` uniform in the unit ball), the rest lie
    on its boundary, ``x^T P1 x = 1`` up to float64 rounding. Drawn in blocks of
    :data:`SAMPLE_BLOCK` (see :func:`sample_ellipsoid_rows`, which gives any range of these
    rows without the others: use it for large ``n_samples``).
    """
    return sample_ellipsoid_rows(key, P1, 0, _check_count(n_samples), n_samples,
                                 boundary_fraction)
