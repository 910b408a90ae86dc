"""The viability kernel of a two-state plant (:func:`viability_kernel`): the states from which
*some* input sequence with ``|u| <= u_max`` keeps the IQC's premise ``|nu| <= nu_bound`` for
ever.

Every certificate, of any shape and for any controller whose input stays within ``u_max``,
certifies a subset of the kernel: its trajectories must keep the premise, or the IQC (and
the proof) does not hold along them. So the kernel's area, and the largest centred ellipse
inside it (:func:`~jaxverify.validation.inscribed.largest_centred_ellipse`), bound what any
training can certify on this plant, before a network exists: where a goal exceeds the
kernel's area, no controller and no Lyapunov function reaches it; where it exceeds the
ellipse, no quadratic certificate does.

Computed by value iteration on a grid (a level-set method): with the premise's margin
``g(x, u) = max_i |nu_i| - nu_bound``, ``nu = C x + D u``,

    V_0(x) = min_u g(x, u),   V_{k+1}(x) = min_u max(g(x, u), V_k(f(x, u))),

``f`` the plant's step ``A x + B u + F theta(nu)`` and ``V_k`` interpolated bilinearly
between the grid points; the kernel is ``{V <= 0}`` once that set stops changing. Inputs are
a grid of ``inputs`` levels per input in ``[-u_max, u_max]`` (the step is affine in ``u``
where ``D = 0``, so the extreme levels, which the grid holds, are the ones that matter most).
A point whose step leaves the grid's box counts as leaving the kernel (``V`` there is the
premise's margin, and positive), so a box that cuts the kernel shows as ``box_limited``.

An estimate, not a bound: the interpolation smears the set's boundary. It converges as the
grid is refined; on the pendulum at ``phi = 1`` its area is 21.36, 21.04 and 20.89 on grids
of 201 x 321 (29 input levels), 401 x 641 and 801 x 1281 points over ``|x2| <= 16``, from
above there, so a coarse grid errs on the generous side. Compare it on two grids before
leaning on a digit.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse

from jaxverify._progress import progress_line
from jaxverify.errors import SettingError, ShapeError
from jaxverify.systems import Plant
from jaxverify.validation.inscribed import InscribedEllipse, largest_centred_ellipse

SETTLED_ITERATIONS = 300
"""The kernel is taken as settled when its set of grid points has not changed for this many
iterations (or when ``V`` no longer changes at all). States near an unstable equilibrium
leave it slowly, so the set keeps shrinking long after most of ``V`` has converged."""

MARGIN_CELLS = 3
"""Coarse cells added on each side of the coarse kernel's extent for the fitted fine grid
(the fine kernel's thin tips can reach a little beyond the coarse one's)."""


@dataclasses.dataclass(frozen=True)
class ViabilityKernel:
    """Outcome of :func:`viability_kernel`.

    Attributes:
        axes: the grid's two axes.
        mask: ``(len(axes[0]), len(axes[1]))`` bool, True at the grid points in the kernel.
        area: the kernel's area (points in it times the area of a grid cell).
        ellipse: the largest centred ellipse inside it (:class:`InscribedEllipse`).
        iterations: value iterations run on the last grid.
        settled: the set stopped changing before ``max_iterations``; False: it may still
            shrink (raise ``max_iterations``), so the area is an over-estimate of this grid's.
        box_limited: the kernel reaches a face of the last box where the premise does not
            bound it (a larger box, or more ``grow_rounds``, might show a larger kernel).
    """

    axes: tuple[np.ndarray, np.ndarray]
    mask: np.ndarray
    area: float
    ellipse: InscribedEllipse
    iterations: int
    settled: bool
    box_limited: bool

    def outside(self, P1) -> int:
        """Grid points in the ellipse ``x' P1 x <= 1`` that are not in the kernel: a
        certificate claiming them would claim states from which no input keeps the premise."""
        x = np.stack(np.meshgrid(*self.axes, indexing="ij"), -1)
        inside = np.einsum("...i,ij,...j->...", x, np.asarray(P1, np.float64), x) <= 1
        return int((inside & ~self.mask).sum())

    def to_json_dict(self) -> dict:
        """The area, the ellipse, the grid and how the iteration ended (not the mask)."""
        e = self.ellipse
        return {"area": self.area,
                "ellipse": {"area": e.area, "box_limited": e.box_limited,
                            "P1": None if e.P1 is None else np.asarray(e.P1).tolist()},
                "box": [[float(a[0]), float(a[-1])] for a in self.axes],
                "grid": [len(a) for a in self.axes], "iterations": self.iterations,
                "settled": self.settled, "box_limited": self.box_limited}


def input_levels(m: int, u_max: float, inputs: int) -> np.ndarray:
    levels = np.linspace(-u_max, u_max, inputs)
    return np.array(list(itertools.product(levels, repeat=m)), np.float64).reshape(-1, m)


def _beyond_the_box(y, a0, a1, C, D, levels, phi) -> np.ndarray:
    """The least ``V`` at the steps ``y`` (``-inf`` inside the box): beyond it, the premise's
    margin at ``y`` under the best next input, and at least how far ``y`` lies outside (a
    step out of the box leaves the kernel). A continuous extension, so that the points next
    to the box's faces are not judged by an arbitrary constant."""
    out = np.max(np.stack([a0[0] - y[:, 0], y[:, 0] - a0[-1], a1[0] - y[:, 1],
                           y[:, 1] - a1[-1]]), axis=0)
    margin = np.min([np.abs(y @ C.T + u @ D.T).max(axis=1) for u in levels], axis=0) - phi
    return np.where(out > 0, np.maximum(margin, out), -np.inf)


def _axes(axes) -> tuple[np.ndarray, np.ndarray]:
    a0, a1 = (np.asarray(a, np.float64) for a in axes)
    if a0.ndim != 1 or a1.ndim != 1 or min(len(a0), len(a1)) < 2 or np.any(np.diff(a0) <= 0) \
            or np.any(np.diff(a1) <= 0):
        raise ShapeError("expected two increasing axes of at least 2 points each")
    if not (a0[0] < 0 < a0[-1] and a1[0] < 0 < a1[-1]):
        raise ShapeError(f"expected axes whose box holds the origin inside, got [{a0[0]}, "
                         f"{a0[-1]}] x [{a1[0]}, {a1[-1]}]")
    return a0, a1


def interpolation(coords, shape) -> scipy.sparse.csr_array:
    """The bilinear interpolation at every level's steps as one sparse matrix: row
    ``l * N + k`` holds the four weights of the grid values around the step of point ``k``
    under level ``l`` (``coords``: per level, the steps' fractional grid indices, within the
    grid, one step per grid point as :func:`grid_steps` gives them), so that one product
    interpolates ``V`` at all of them (as ``scipy.ndimage.map_coordinates(V, c, order=1)``
    does level by level, 3-4x slower)."""
    size = shape[0] * shape[1]
    columns, weights = [], []
    for c0, c1 in coords:
        i = np.minimum(np.floor(c0).astype(np.int64), shape[0] - 2)
        j = np.minimum(np.floor(c1).astype(np.int64), shape[1] - 2)
        t0, t1 = c0 - i, c1 - j
        k = i * shape[1] + j
        columns.append(np.stack([k, k + 1, k + shape[1], k + shape[1] + 1], -1))
        weights.append(np.stack([(1 - t0) * (1 - t1), (1 - t0) * t1, t0 * (1 - t1), t0 * t1],
                                -1))
    rows = len(coords) * size
    return scipy.sparse.csr_array(
        (np.concatenate(weights).ravel(), np.concatenate(columns).ravel().astype(np.int32),
         np.arange(0, 4 * rows + 1, 4, dtype=np.int64)), shape=(rows, size))


def grid_steps(plant, levels, a0, a1):
    """Per input level, at every point of the grid ``a0 x a1`` (flattened, ``a1`` fastest):
    the premise's margin ``g``, the step's fractional grid indices (clamped to the grid) and
    the floor of ``V`` there (``g``, or beyond the box :func:`_beyond_the_box`)."""
    A, B, F, C, D = (np.asarray(getattr(plant, k), np.float64)
                     for k in ("A_Gamma", "B_Gamma", "F_Gamma", "C_Gamma", "D_Gamma"))
    phi = float(plant.nu_bound)
    x = np.stack(np.meshgrid(a0, a1, indexing="ij"), -1).reshape(-1, 2)
    margins, coords, floors = [], [], []
    with jax.enable_x64(True):
        for u in levels:
            nu = x @ C.T + u @ D.T
            omega = np.asarray(plant.theta(jnp.asarray(nu)), np.float64)
            y = x @ A.T + u @ B.T + omega @ F.T  # (sys)
            margins.append(np.abs(nu).max(axis=1) - phi)
            coords.append(np.stack([np.interp(y[:, 0], a0, np.arange(len(a0))),
                                    np.interp(y[:, 1], a1, np.arange(len(a1)))]))
            floors.append(np.maximum(margins[-1], _beyond_the_box(y, a0, a1, C, D, levels,
                                                                  phi)))
    return margins, coords, floors


def _value_iteration(plant, levels, a0, a1, max_iterations, line):
    """``(V <= 0, min_u g, iterations, settled)`` on the grid ``a0 x a1``."""
    margins, coords, floors = grid_steps(plant, levels, a0, a1)
    shape = (len(a0), len(a1))
    g_min = np.min(margins, axis=0).reshape(shape)
    step = interpolation(coords, shape)
    floors = np.stack(floors)
    V = g_min.ravel()
    same = 0
    for it in range(1, max_iterations + 1):
        before = V <= 0
        V_next = np.maximum(floors, (step @ V).reshape(floors.shape)).min(axis=0)
        unchanged = np.array_equal(V_next, V)
        V = V_next
        same = same + 1 if np.array_equal(before, V <= 0) else 0
        line.update(f"{len(a0)} x {len(a1)} grid over [{a0[0]:.3g}, {a0[-1]:.3g}] x "
                    f"[{a1[0]:.3g}, {a1[-1]:.3g}], iteration {it}, {int((V <= 0).sum())} "
                    f"points in the kernel")
        if unchanged or same >= SETTLED_ITERATIONS:
            return (V <= 0).reshape(shape), g_min, it, True
    return (V <= 0).reshape(shape), g_min, max_iterations, False


def viability_kernel(plant: Plant, u_max: float, axes, *, grow_rounds: int = 0,
                     inputs: int = 15, max_iterations: int = 20_000,
                     progress=False) -> ViabilityKernel:
    """The viability kernel of ``plant`` under ``|u| <= u_max`` inside its premise
    ``|nu| <= plant.nu_bound``, on the grid ``axes`` (module docstring).

    Args:
        plant: a two-state :class:`~jaxverify.Plant` with ``nu_bound`` set.
        u_max: the input bound (each input), > 0.
        axes: the grid's two axes, increasing, their box holding the origin inside; for the
            pendulum e.g. ``(linspace(-phi, phi, 401), linspace(-16, 16, 641))``.
        grow_rounds: while the kernel reaches a face of the box that the premise does not
            bound, that face moves out to twice its distance from the origin (the grid keeps
            its number of points), at most this many times.
        inputs: levels per input in ``[-u_max, u_max]`` (at least 2: both extremes). The
            interpolation operator holds four weights (float64) and columns (int32) per grid
            point and level: 48 bytes each, 2.9 GB at 2001 x 2001 with 15 levels.
        max_iterations: the most value iterations on each grid.
        progress: a progress line per iteration (:mod:`jaxverify._progress`).

    Raises:
        ShapeError: a plant that does not have two states, or axes that do not make a grid
            around the origin.
        SettingError: no ``nu_bound``, ``u_max <= 0``, fewer than 2 input levels, fewer
            than 1 iteration or a negative ``grow_rounds``.
    """
    n, m = np.shape(plant.B_Gamma)
    if n != 2:
        raise ShapeError(f"expected a plant with two states (the grid is two-dimensional), "
                         f"got {n}")
    if plant.nu_bound is None:
        raise SettingError("expected a plant whose nu_bound is set (the premise the kernel "
                           "keeps), got None")
    if not u_max > 0:
        raise SettingError(f"expected u_max > 0, got {u_max}")
    if int(inputs) < 2 or int(max_iterations) < 1 or int(grow_rounds) < 0:
        raise SettingError(f"expected inputs >= 2, max_iterations >= 1 and grow_rounds >= 0, "
                           f"got {inputs}, {max_iterations} and {grow_rounds}")
    a0, a1 = _axes(axes)
    levels = input_levels(m, float(u_max), int(inputs))
    line = progress_line(progress, "viability_kernel")
    try:
        for round_ in range(int(grow_rounds) + 1):
            mask, g_min, iterations, settled = _value_iteration(plant, levels, a0, a1,
                                                                int(max_iterations), line)
            # a face is the premise's own limit where no input keeps the premise slack on it
            limits = np.array([[(g_min[0] >= 0).all(), (g_min[-1] >= 0).all()],
                               [(g_min[:, 0] >= 0).all(), (g_min[:, -1] >= 0).all()]])
            reached = np.array([[mask[0].any(), mask[-1].any()],
                                [mask[:, 0].any(), mask[:, -1].any()]])
            grow = reached & ~limits
            if not grow.any() or round_ == int(grow_rounds):
                break
            bounds = [[a[0] * (2 if g[0] else 1), a[-1] * (2 if g[1] else 1)]
                      for a, g in zip((a0, a1), grow)]
            a0, a1 = (np.linspace(lo, hi, len(a)) for (lo, hi), a in zip(bounds, (a0, a1)))
    finally:
        line.close()
    cell = (a0[-1] - a0[0]) * (a1[-1] - a1[0]) / mask.size
    ellipse = largest_centred_ellipse((a0, a1), mask, limit_faces=limits)
    return ViabilityKernel(axes=(a0, a1), mask=mask, area=float(mask.sum() * cell),
                           ellipse=ellipse, iterations=iterations, settled=settled,
                           box_limited=bool(grow.any()))


def _premise_reach(plant: Plant) -> list[float | None]:
    """Per state, the bound ``|x_k| <= b`` that the premise alone sets (a row of ``nu`` that is
    ``c x_k`` with no input in it: ``b = nu_bound / |c|``), or None."""
    C, D = np.asarray(plant.C_Gamma, np.float64), np.asarray(plant.D_Gamma, np.float64)
    reach = [None, None]
    for c, d in zip(C, D):
        k = np.flatnonzero(c)
        if len(k) == 1 and not d.any():
            b = float(plant.nu_bound) / abs(c[k[0]])
            reach[k[0]] = b if reach[k[0]] is None else min(b, reach[k[0]])
    return reach


def fit_viability_kernel(plant: Plant, u_max: float, start_box, points=201, *,
                         coarse_points: int = 41, grow_rounds: int = 6, inputs: int = 15,
                         max_iterations: int = 20_000, progress=False) -> ViabilityKernel:
    """The viability kernel on a grid fitted to it: its extent from a coarse grid that grows
    from ``start_box`` (``grow_rounds``), then the kernel on a ``points`` grid over that
    extent (:data:`MARGIN_CELLS` coarse cells wider on each side, and grown again if it still
    reaches a face).
    Where the premise alone bounds a state (the pendulum's ``|x1| <= phi``), the fine grid's
    faces lie on that bound, so that the grid holds the premise's edge.

    Args:
        start_box: ``[[lo, hi], [lo, hi]]`` holding the origin inside, e.g. twice the box
            around a certified ellipse.
        points: points per axis of the fine grid (an int, or one per axis).
        coarse_points: points per axis of the coarse grid.
        The rest: as :func:`viability_kernel`.
    """
    box = np.asarray(start_box, np.float64)
    if box.shape != (2, 2):
        raise ShapeError(f"expected a start_box [[lo, hi], [lo, hi]], got shape {box.shape}")
    fine = np.broadcast_to(np.asarray(points, int), (2,))
    if int(coarse_points) < 3 or np.any(fine < 3):
        raise SettingError(f"expected at least 3 points per axis, got coarse_points "
                           f"{coarse_points} and points {points}")
    kw = {"inputs": inputs, "max_iterations": max_iterations, "progress": progress}
    coarse = viability_kernel(plant, u_max, [np.linspace(lo, hi, int(coarse_points))
                                             for lo, hi in box], grow_rounds=grow_rounds, **kw)
    reach = _premise_reach(plant)
    axes = []
    for k, a in enumerate(coarse.axes):
        held = np.flatnonzero(coarse.mask.any(axis=1 - k))
        if held.size == 0:  # no state viable on the coarse grid: keep its box
            lo, hi = 0, len(a) - 1
        else:
            lo, hi = max(held[0] - MARGIN_CELLS, 0), min(held[-1] + MARGIN_CELLS, len(a) - 1)
        # the fitted box must still hold the origin inside
        lo = min(lo, int(np.searchsorted(a, 0.0, side="left")) - 1)
        hi = max(hi, int(np.searchsorted(a, 0.0, side="right")))
        lo, hi = a[lo], a[hi]
        if reach[k] is not None:  # the premise bounds this state: put faces on it
            lo, hi = max(lo, -reach[k]), min(hi, reach[k])
        axes.append(np.linspace(lo, hi, int(fine[k])))
    return viability_kernel(plant, u_max, axes, grow_rounds=3, **kw)
