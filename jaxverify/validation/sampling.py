"""Sampling of initial states: the unit ball, and the ellipsoid ``{x : x^T P1 x <= 1}`` through
the Cholesky factor of ``P1`` (Monte-Carlo samples and falsifier starts)."""

from __future__ import annotations

import jax
import numpy as np

from jaxverify.certificates.result import Ellipsoid
from jaxverify.errors import SettingError, ShapeError


def unit_ball(key, n: int, count: int, boundary_fraction: float) -> np.ndarray:
    """``(count, n)`` float64 points: uniform in the unit ball, the last
    ``round(boundary_fraction * count)`` exactly on the unit sphere."""
    if not 0.0 <= boundary_fraction <= 1.0:
        raise SettingError(f"expected boundary_fraction in [0, 1], got {boundary_fraction}")
    k1, k2 = jax.random.split(key)
    g = np.asarray(jax.random.normal(k1, (count, n)), np.float64)
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    g = np.where(norm > 0, g / np.where(norm > 0, norm, 1.0), np.eye(n, 1).T)
    r = np.asarray(jax.random.uniform(k2, (count,)), np.float64) ** (1.0 / n)
    r[count - round(boundary_fraction * count):] = 1.0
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


def sample_ellipsoid(key, P1, n_samples: int, boundary_fraction: float = 0.0) -> np.ndarray:
    """``(n_samples, n)`` float64 points of ``{x : x^T P1 x <= 1}``.

    The first ``n_samples - round(boundary_fraction * n_samples)`` are uniform in the
    ellipsoid (``x = L^{-T} y``, ``P1 = L L^T``, ``y`` uniform in the unit ball), the rest lie
    on its boundary, ``x^T P1 x = 1`` up to float64 rounding.
    """
    Ellipsoid(P1)  # checks shape, symmetry and definiteness
    P1 = np.asarray(P1, np.float64)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) \
            or n_samples < 1:
        raise SettingError(f"expected n_samples an int >= 1, got {n_samples!r}")
    y = unit_ball(key, P1.shape[0], int(n_samples), boundary_fraction)
    x = y @ chol_factor(P1).T
    n_b = round(boundary_fraction * n_samples)
    if n_b:
        edge = x[n_samples - n_b:]
        x[n_samples - n_b:] = edge / np.sqrt(np.einsum("ki,ij,kj->k", edge, P1, edge))[:, None]
    return x
