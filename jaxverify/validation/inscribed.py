"""The largest centred ellipse inside a set of grid points (:func:`largest_centred_ellipse`),
which :func:`~jaxverify.validation.empirical_roa.empirical_roa` reports for its valid set and
for the converged states that keep the IQC's range.

A quadratic certificate's region is a centred ellipse ``x' P1 x <= 1``, and every state in it
must be valid. So the largest centred ellipse that holds no grid point outside the set is an
estimate of the largest area *any* quadratic certificate could have with those premises,
whatever its bounds, multipliers or solver: the fair yardstick of a certificate's conservatism
(the set itself is not an ellipse, so ``certified / set area`` can never reach 1). Two limits
of the estimate: the set's boundary lies between a grid point inside and one outside it, so
the estimate can exceed the truth by about one grid spacing; and the search runs over a grid
of shapes, so it can fall short of the best one by a little (finer searches follow the best
shapes).

Two dimensions only (``n = 2``, e.g. the pendulum): the search is over the ellipse's angle and
aspect ratio, its size then follows in closed form. The area of ``{x : x' M x <= s^2}`` with
``det M = 1`` is ``pi s^2``; the largest ``s^2`` is the least ``x' M x`` over the grid points
outside the set, and over the box: ``s^2 (M^-1)_ii <= c_i^2`` for a face at ``x_i = c_i``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.ndimage

from jaxverify.errors import ShapeError

ANGLES = 180
"""Ellipse angles in ``[0, pi)`` of the first search."""
LOG_ASPECTS = 121
"""Values of ``log(a / b)`` (semi-axes ``a``, ``b``) in ``[-LOG_ASPECT_MAX, LOG_ASPECT_MAX]``
of the first search."""
LOG_ASPECT_MAX = 9.0
"""The widest aspect ratio searched is ``exp(9)``, about 8100."""
REFINE_STARTS = 8
"""The best shapes of the first search that a finer search starts from (thin ellipses are
sensitive to their shape: the best coarse one need not lead to the best)."""
MAX_SEARCHES = 50
"""The most searches: each adds the points outside the set that the last one's ellipse held
(in practice two or three suffice)."""
REFINE_ROUNDS = 3
"""Rounds of each finer search: 21 x 21 shapes around the best so far, each round's spacing a
tenth of the last's."""


@dataclasses.dataclass(frozen=True)
class InscribedEllipse:
    """Outcome of :func:`largest_centred_ellipse`.

    ``area`` of the ellipse ``x' P1 x <= 1`` (``P1`` None when the area is 0: a grid point
    outside the set at the origin). ``box_limited``: a face of the grid's box that is not in
    ``limit_faces`` bounds it, so a larger box might show a larger ellipse (the area is then
    a lower estimate of the largest one).
    """

    area: float
    P1: np.ndarray | None
    box_limited: bool

    def to_json_dict(self) -> dict:
        return {"area": self.area, "P1": None if self.P1 is None else self.P1.tolist(),
                "box_limited": self.box_limited}


def _shapes(theta, log_aspect):
    """``M`` with ``det M = 1`` for each ``(theta, log_aspect)`` pair: ``(..., 2, 2)``."""
    c, s = np.cos(theta), np.sin(theta)
    ia2, ib2 = np.exp(-log_aspect), np.exp(log_aspect)  # 1/a^2, 1/b^2 with a/b = e^r, ab = 1
    m00 = c * c * ia2 + s * s * ib2
    m11 = s * s * ia2 + c * c * ib2
    m01 = c * s * (ia2 - ib2)
    return m00, m01, m11


def _q(theta, log_aspect, pts):
    """``x' M x`` of every point ``pts`` ``(p, 2)`` for each shape: ``(..., p)``."""
    m00, m01, m11 = (a[..., None] for a in _shapes(theta, log_aspect))
    return m00 * pts[:, 0] ** 2 + 2 * m01 * pts[:, 0] * pts[:, 1] + m11 * pts[:, 1] ** 2


def _box_sizes(theta, log_aspect, faces):
    """The largest ``s^2`` per shape that the box faces ``faces`` (``(2, 2)``: ``|c|`` per
    axis and side) allow; ``(M^-1)_00 = m11`` and ``(M^-1)_11 = m00`` since ``det M = 1``."""
    m00, _, m11 = _shapes(theta, log_aspect)
    return np.minimum(faces[0].min() ** 2 / m11, faces[1].min() ** 2 / m00)


def _sizes(theta, log_aspect, pts, faces):
    """The largest ``s^2`` per shape over the blocking points ``pts`` and the box."""
    s2 = _box_sizes(theta, log_aspect, faces)
    return np.minimum(s2, _q(theta, log_aspect, pts).min(axis=-1)) if len(pts) else s2


def _refine(best, d_theta, d_r, blockers, faces):
    """``(s^2, theta, log_aspect)``: the best shape of :data:`REFINE_ROUNDS` ever finer
    searches around ``best``."""
    for _ in range(REFINE_ROUNDS):
        d_theta, d_r = d_theta / 10, d_r / 10
        T, R = np.meshgrid(best[1] + d_theta * np.arange(-10, 11),
                           best[2] + d_r * np.arange(-10, 11), indexing="ij")
        s2 = _sizes(T.ravel(), R.ravel(), blockers, faces)
        k = int(np.argmax(s2))
        if s2[k] > best[0]:
            best = (float(s2[k]), float(T.ravel()[k]), float(R.ravel()[k]))
    return best


def _search(blockers, faces):
    """``(s^2, theta, log_aspect)``: the best shape over the blocking points and the box, from
    the grid of shapes and the finer searches around its best ones."""
    theta = np.linspace(0.0, np.pi, ANGLES, endpoint=False)
    log_aspect = np.linspace(-LOG_ASPECT_MAX, LOG_ASPECT_MAX, LOG_ASPECTS)
    coarse = np.stack([_sizes(np.full_like(log_aspect, th), log_aspect, blockers, faces)
                       for th in theta])  # one angle at a time: (aspects, blockers) in memory
    best = (-1.0, 0.0, 0.0)
    for k in np.argsort(coarse, axis=None)[::-1][:REFINE_STARTS]:
        i, j = np.unravel_index(k, coarse.shape)
        start = (float(coarse[i, j]), float(theta[i]), float(log_aspect[j]))
        best = max(best, _refine(start, theta[1] - theta[0], log_aspect[1] - log_aspect[0],
                                 blockers, faces))
    return best


def largest_centred_ellipse(axes, mask, limit_faces=None) -> InscribedEllipse | None:
    """The largest ellipse ``x' P1 x <= 1`` centred at the origin that holds no grid point
    outside the set ``mask`` and stays in the grid's box (module docstring).

    Args:
        axes: the grid's two axes, each an increasing array (``mask[i, j]`` is the point
            ``(axes[0][i], axes[1][j])``); the box ``[axes[k][0], axes[k][-1]]`` must hold the
            origin.
        mask: ``(len(axes[0]), len(axes[1]))`` bool, True inside the set.
        limit_faces: ``(2, 2)`` bool, True for the box's faces (axis, lower/upper) that are
            limits of the set itself (e.g. the IQC's range ``|x1| = phi``): one of them
            bounding the ellipse does not make it ``box_limited``. None: no face is.

    Returns:
        The :class:`InscribedEllipse`, or None when the grid is not two-dimensional.

    Raises:
        ShapeError: a mask that does not match the axes, or a box without the origin.
    """
    if len(axes) != 2:
        return None
    a0, a1 = (np.asarray(a, np.float64) for a in axes)
    mask = np.asarray(mask, bool)
    if mask.shape != (len(a0), len(a1)):
        raise ShapeError(f"expected a mask of shape {(len(a0), len(a1))} for the axes, got "
                         f"{mask.shape}")
    if not (a0[0] <= 0 <= a0[-1] and a1[0] <= 0 <= a1[-1]):
        raise ShapeError(f"expected a box that holds the origin, got [{a0[0]}, {a0[-1]}] x "
                         f"[{a1[0]}, {a1[-1]}]")
    limit = np.zeros((2, 2), bool) if limit_faces is None else np.asarray(limit_faces, bool)
    faces = np.abs(np.array([[a0[0], a0[-1]], [a1[0], a1[-1]]]))
    # blockers: first the points outside the set next to one inside
    grid = np.stack(np.meshgrid(a0, a1, indexing="ij"), -1)
    near = scipy.ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool))
    blockers, outside = grid[~mask & near], grid[~mask]

    # the points beyond the boundary can block a thin ellipse too: any that lies inside the
    # best shape joins the blockers and the search runs again
    for _ in range(MAX_SEARCHES):
        found, th, r = _search(blockers, faces)
        q = _q(np.array(th), np.array(r), outside)
        inside = q < found
        if not inside.any():
            break
        blockers = np.concatenate([blockers, outside[inside]])
    s2_box = float(_box_sizes(th, r, faces))
    s2_pts = float(q.min()) if len(q) else np.inf
    s2 = min(s2_box, s2_pts)
    if s2 <= 0:
        return InscribedEllipse(area=0.0, P1=None, box_limited=False)
    m00, m01, m11 = _shapes(th, r)
    P1 = np.array([[m00, m01], [m01, m11]]) / s2
    box_limited = False
    if s2_box < s2_pts:  # the box binds: the face with the least c^2 / (M^-1)_ii
        per_face = faces ** 2 / np.array([[m11], [m00]])
        box_limited = not bool(limit[np.unravel_index(int(np.argmin(per_face)), (2, 2))])
    return InscribedEllipse(area=float(np.pi * s2), P1=P1, box_limited=box_limited)
