"""Empirical region of attraction on a grid (:func:`empirical_roa`), re-exported by
:mod:`jaxverify.validation.report`: the converged fraction of a grid over a box around the certified
ellipsoid, its area, and the certificate's conservatism ``area(E) / empirical area``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from jaxverify.validation.monte_carlo import _summaries, check_alpha0
from jaxverify.certificates.result import Ellipsoid
from jaxverify.errors import ShapeError
from jaxverify.simulate import CONVERGE_TOL

ROA_BOX_SCALE = 1.5  # default grid box: this times the ellipsoid's bounding box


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
                  chunk_size: int | None = None, progress: bool = False) -> EmpiricalRoA:
    """Converged fraction on a ``grid^n`` grid over ``box`` (``(n, 2)`` lower/upper bounds;
    default: ``ROA_BOX_SCALE`` times the ellipsoid's bounding box ``|x_i| <= sqrt((P1^-1)_ii)``).

    The empirical RoA is limited to the box and to ``steps``: a slowly converging state counts
    as not converged.
    """
    t0 = time.perf_counter()
    check_alpha0(trigger)
    ell = Ellipsoid(P1)
    n = ell.n
    if box is None:
        half = ROA_BOX_SCALE * np.sqrt(np.diag(np.linalg.inv(ell.P1)))
        box = np.stack([-half, half], axis=1)
    box = np.asarray(box, np.float64)
    if box.shape != (n, 2) or np.any(box[:, 1] <= box[:, 0]):
        raise ShapeError(f"expected box of shape ({n}, 2) with lower < upper, got {box.tolist()}")
    axes = tuple(np.linspace(lo, hi, int(grid)) for lo, hi in box)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    vts = None if varthetas is None else tuple(int(v) for v in np.asarray(varthetas))
    summ = _summaries(loop, net, trigger, pts, steps, vts, chunk_size=chunk_size,
                      progress=progress, converge_tol=converge_tol)
    conv = np.asarray(summ.converged)
    conv = conv if varthetas is None else conv.all(axis=0)
    box_vol = float(np.prod(box[:, 1] - box[:, 0]))
    area = float(conv.mean()) * box_vol
    inside = ell.contains(pts)
    return EmpiricalRoA(
        axes=axes, box=box, mask=conv.reshape((int(grid),) * n), fraction=float(conv.mean()),
        area=area, certified_area=ell.volume,
        certified_to_empirical=ell.volume / area if area > 0 else None,
        ellipse_points=int(inside.sum()), ellipse_not_converged=int((inside & ~conv).sum()),
        seconds=time.perf_counter() - t0)
