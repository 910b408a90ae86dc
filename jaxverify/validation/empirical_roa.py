"""Empirical region of attraction on a grid (:func:`empirical_roa`), re-exported by
:mod:`jaxverify.validation.report`: the converged fraction of a grid over a box around the certified
ellipsoid, its area, and the certificate's conservatism ``area(E) / empirical area``.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from jaxverify.validation.monte_carlo import MC_CHUNK_DEFAULT, _check_int, _summaries, check_alpha0
from jaxverify._progress import progress_line
from jaxverify.certificates.result import Ellipsoid
from jaxverify.errors import SettingError, ShapeError
from jaxverify.simulate import CONVERGE_TOL

ROA_BOX_SCALE = 1.5  # default grid box: this times the ellipsoid's bounding box
MAX_GRID_POINTS = 2001 ** 2
"""The most grid points :func:`empirical_roa` accepts (``grid ** n``): its mask and the
summaries of one chunk are in memory, the points are simulated chunk by chunk."""


@dataclasses.dataclass(frozen=True)
class EmpiricalRoA:
    """Outcome of :func:`empirical_roa`.

    ``mask[i, j, ...]`` is True where the grid point ``(axes[0][i], axes[1][j], ...)``
    converged for every ``vartheta``; ``area`` is ``fraction * box volume`` (``n = 2``: an
    area), ``certified_to_empirical = certified_area / area``; ``ellipse_not_converged``
    counts grid points inside the ellipsoid that did not converge (each contradicts it).
    """

    axes: tuple = dataclasses.field(repr=False)
    box: np.ndarray
    mask: np.ndarray = dataclasses.field(repr=False)
    fraction: float
    area: float
    certified_area: float
    certified_to_empirical: float | None
    ellipse_points: int
    ellipse_not_converged: int
    seconds: float = 0.0

    def to_json_dict(self) -> dict:
        return {"grid": [len(a) for a in self.axes], "box": self.box.tolist(),
                "fraction": self.fraction, "area": self.area,
                "certified_area": self.certified_area,
                "certified_to_empirical": self.certified_to_empirical,
                "ellipse_points": self.ellipse_points,
                "ellipse_not_converged": self.ellipse_not_converged, "seconds": self.seconds}


def empirical_roa(loop, net, trigger, P1, *, grid: int = 201, box=None, steps: int,
                  varthetas=None, converge_tol: float = CONVERGE_TOL,
                  chunk_size: int | None = None, progress=False) -> EmpiricalRoA:
    """Converged fraction on a ``grid^n`` grid over ``box`` (``(n, 2)`` lower/upper bounds;
    default: ``ROA_BOX_SCALE`` times the ellipsoid's bounding box ``|x_i| <= sqrt((P1^-1)_ii)``).

    The empirical RoA is limited to the box and to ``steps``: a slowly converging state counts
    as not converged. The grid points are built and simulated ``chunk_size`` at a time (None:
    ``MC_CHUNK_DEFAULT``), in the order of the flattened ``mask``; at most
    :data:`MAX_GRID_POINTS` points.

    Raises:
        SettingError: ``grid`` not an int >= 1, or ``grid ** n > MAX_GRID_POINTS``.
    """
    t0 = time.perf_counter()
    check_alpha0(trigger)
    ell = Ellipsoid(P1)
    n = ell.n
    grid = _check_int("grid", grid)
    total = grid ** n
    if total > MAX_GRID_POINTS:
        raise SettingError(f"expected at most {MAX_GRID_POINTS} grid points, got grid^n = "
                           f"{grid}^{n} = {total}")
    if box is None:
        half = ROA_BOX_SCALE * np.sqrt(np.diag(np.linalg.inv(ell.P1)))
        box = np.stack([-half, half], axis=1)
    box = np.asarray(box, np.float64)
    if box.shape != (n, 2) or np.any(box[:, 1] <= box[:, 0]):
        raise ShapeError(f"expected box of shape ({n}, 2) with lower < upper, got {box.tolist()}")
    axes = tuple(np.linspace(lo, hi, grid) for lo, hi in box)
    vts = None if varthetas is None else tuple(int(v) for v in np.asarray(varthetas))
    chunk = min(total, MC_CHUNK_DEFAULT if chunk_size is None
                else _check_int("chunk_size", chunk_size))
    conv = np.zeros(total, bool)
    inside = np.zeros(total, bool)
    n_chunks = math.ceil(total / chunk)
    line = progress_line(progress, "empirical_roa")
    try:
        for c in range(n_chunks):
            start, stop = c * chunk, min(total, (c + 1) * chunk)
            sub = np.unravel_index(np.arange(start, stop), (grid,) * n)
            pts = np.stack([axes[i][sub[i]] for i in range(n)], axis=-1)
            summ = _summaries(loop, net, trigger, pts, steps, vts, chunk_size=chunk,
                              progress=False, converge_tol=converge_tol)
            ok = np.asarray(summ.converged)
            conv[start:stop] = ok if vts is None else ok.all(axis=0)
            inside[start:stop] = ell.contains(pts)
            line.update(f"chunk {c + 1}/{n_chunks}, {stop}/{total} grid points")
    finally:
        line.close()
    box_vol = float(np.prod(box[:, 1] - box[:, 0]))
    area = float(conv.mean()) * box_vol
    return EmpiricalRoA(
        axes=axes, box=box, mask=conv.reshape((grid,) * n), fraction=float(conv.mean()),
        area=area, certified_area=ell.volume,
        certified_to_empirical=ell.volume / area if area > 0 else None,
        ellipse_points=int(inside.sum()), ellipse_not_converged=int((inside & ~conv).sum()),
        seconds=time.perf_counter() - t0)
