"""Empirical region of attraction on a grid (:func:`empirical_roa`), re-exported by
:mod:`jaxverify.validation.report`: two sets of a grid over a box around the certified
ellipsoid, their areas, and the certificate's conservatism ``area(E) / empirical area``.

* **converged**: the grid points whose rollouts converge for every ``vartheta``;
* **valid**: the converged points whose trajectories also keep every premise of the
  certificate's proof at every step (DESIGN items 4, 5, 8, 9, 11): ``|nu| <= nu_bound``
  (``|x1| <= phi``), the held states (the network's inputs) in the region ``|W1_j x_hat| <=
  p_bar_j`` of the local sectors, the applied ``|u|`` within the certificate's ``u_bound``, the
  raw ``|u|`` below the limit a certificate that ignored the saturation assumed, and ``alpha >=
  0``. The premises are those :mod:`jaxverify.validation.monte_carlo` counts, from the same
  summaries (its ``_chunk_flags``), except that the region is checked at the held states.

The valid set is the empirical counterpart of what the certificate claims (convergence *in
the region its bounds assume*); ``certified_to_empirical`` compares the ellipsoid with it,
``certified_to_converged`` with the converged set.

**Largest centred ellipses** (two states only, :mod:`jaxverify.validation.inscribed`): the
largest ellipse centred at the origin inside the valid set (``inscribed``; the most a
quadratic certificate with these bounds' premises could certify, ``certified_to_inscribed``
the certificate's share of it) and inside the converged points that keep the IQC's range
(``range_inscribed``: the most any quadratic certificate with this IQC could certify, whatever
its bounds of the network).

**Growing box.** A fixed box around the ellipsoid may lie inside the region of attraction:
every point converges and the ratio measures the box. Starting from ``ROA_BOX_SCALE`` times the
ellipsoid's bounding box, each round simulates the grid's boundary (its outer ring of points,
same resolution) and moves every face that holds a converged point outwards by half the
axis' extent (the extent doubles when both faces move), up to the cap ``max_box``, until no
face that can still move holds a converged point, or for ``max_rounds`` rounds. The result is
one ``grid^n`` grid over the final box. ``box_limited``: its boundary still holds converged
points (the cap, the rounds or the fixed box cut the converged set).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import numpy as np

from jaxverify._progress import progress_line
from jaxverify.certificates.result import Ellipsoid
from jaxverify.errors import SettingError, ShapeError
from jaxverify.executor import LocalExecutor
from jaxverify.simulate import CONVERGE_TOL
from jaxverify.validation.inscribed import InscribedEllipse, largest_centred_ellipse
from jaxverify.validation.monte_carlo import (
    DIVERGE_BOUND,
    MC_CHUNK_DEFAULT,
    _check_int,
    _chunk_flags,
    _nu_axes,
    _nu_matrix,
    _summaries,
    check_alpha0,
)

ROA_BOX_SCALE = 1.5  # default start box: this times the ellipsoid's bounding box
ROA_MAX_SCALE = 16.0
"""Default cap of the growing box on the axes no IQC range bounds: this times the ellipsoid's
bounding box (the axes of ``nu``, e.g. the pendulum's ``x1``, stop at ``|nu| <= nu_bound``)."""
ROA_MAX_ROUNDS = 10
"""Default of ``max_rounds``: the most times the box grows (0: the start box only)."""
MAX_GRID_POINTS = 2001 ** 2
"""The most grid points :func:`empirical_roa` accepts (``grid ** n``): its mask and the
summaries of one chunk are in memory, the points are simulated chunk by chunk."""
VALID_CHECKS = ("x1_range", "preactivation", "input_limit", "u_bound", "alpha_negative")
"""The premises a valid point keeps, in the order reported (those :func:`empirical_roa` is
given; ``alpha_negative`` always)."""


@dataclasses.dataclass(frozen=True)
class EmpiricalRoA:
    """Outcome of :func:`empirical_roa`.

    ``mask[i, j, ...]`` is True where the grid point ``(axes[0][i], axes[1][j], ...)``
    converged for every ``vartheta`` (``fraction`` of the grid, ``converged_area``);
    ``valid_mask`` where it is also valid (``valid_fraction``, ``valid_area``; module
    docstring). ``area`` is the empirical RoA's area, that of the valid set (volume when ``n >
    2``), ``certified_to_empirical = certified_area / valid_area`` and
    ``certified_to_converged = certified_area / converged_area`` (None when the area is 0).
    ``ellipse_not_converged`` counts grid points inside the ellipsoid that did not converge
    (each contradicts it), ``ellipse_not_valid`` those that converged but broke a premise.
    ``valid_checks`` names the premises checked, ``invalid_counts`` the converged points that
    broke each. ``box`` is the final box, ``boxes`` the box of every round (the start box
    first), ``rounds`` how often it grew, ``max_box`` its cap; ``box_limited``: converged points
    on the final box's boundary, ``valid_box_limited``: valid points on a face of it that is
    not the IQC's range ``|nu| = nu_bound`` (the valid set cannot extend past those).
    ``inscribed`` and ``range_inscribed``: the largest centred ellipses (module docstring;
    None when ``n != 2``, when the box does not hold the origin, and ``range_inscribed`` when
    the range is not checked), ``certified_to_inscribed`` the certified area over the first's.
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
    valid_mask: np.ndarray = dataclasses.field(repr=False)
    valid_fraction: float
    valid_area: float
    converged_area: float
    certified_to_converged: float | None
    ellipse_not_valid: int
    valid_checks: tuple
    invalid_counts: dict
    box_limited: bool
    valid_box_limited: bool
    rounds: int
    boxes: tuple = dataclasses.field(repr=False)
    max_box: np.ndarray | None = dataclasses.field(repr=False)
    inscribed: InscribedEllipse | None = None
    range_inscribed: InscribedEllipse | None = None
    certified_to_inscribed: float | None = None
    seconds: float = 0.0

    def to_json_dict(self) -> dict:
        return {"grid": [len(a) for a in self.axes], "box": self.box.tolist(),
                "fraction": self.fraction, "area": self.area,
                "certified_area": self.certified_area,
                "certified_to_empirical": self.certified_to_empirical,
                "ellipse_points": self.ellipse_points,
                "ellipse_not_converged": self.ellipse_not_converged,
                "converged_fraction": self.fraction, "converged_area": self.converged_area,
                "valid_fraction": self.valid_fraction, "valid_area": self.valid_area,
                "certified_to_converged": self.certified_to_converged,
                "ellipse_not_valid": self.ellipse_not_valid,
                "valid_checks": list(self.valid_checks),
                "invalid_counts": dict(self.invalid_counts),
                "box_limited": self.box_limited, "valid_box_limited": self.valid_box_limited,
                "rounds": self.rounds, "boxes": [b.tolist() for b in self.boxes],
                "max_box": None if self.max_box is None else self.max_box.tolist(),
                "inscribed": None if self.inscribed is None else self.inscribed.to_json_dict(),
                "range_inscribed": (None if self.range_inscribed is None
                                    else self.range_inscribed.to_json_dict()),
                "certified_to_inscribed": self.certified_to_inscribed,
                "seconds": self.seconds}


def _check_box(name, box, n) -> np.ndarray:
    b = np.asarray(box, np.float64)
    if b.shape != (n, 2) or not np.all(np.isfinite(b)) or np.any(b[:, 1] <= b[:, 0]):
        raise ShapeError(f"expected {name} of shape ({n}, 2) with finite lower < upper, got "
                         f"{np.asarray(box).tolist()}")
    return b


def _nu_limits(loop, n, bound) -> np.ndarray:
    """``|x_i| <= bound / c`` on the axes of ``nu = c x_i`` (inf elsewhere, and where
    ``bound`` is None or ``nu`` is not one state coordinate per row)."""
    lim = np.full(n, np.inf)
    if bound is None:
        return lim
    try:
        idx, scale = _nu_axes(loop)
    except SettingError:
        return lim
    for i, c in zip(idx, scale):
        lim[i] = min(lim[i], float(bound) / c)
    return lim


def roa_max_box(loop, P1, max_box=None) -> np.ndarray:
    """The cap of :func:`empirical_roa`'s growing box, ``(n, 2)``.

    ``max_box`` None: ``|x_i| <= nu_bound / c`` on the axes of ``nu = c x_i`` (the range where
    the loop's IQC holds, ``|x1| <= phi`` for the pendulum), ``ROA_MAX_SCALE`` times the
    ellipsoid's bounding box on the others; a number ``s > 0``: ``s`` times the bounding box on
    every axis; an ``(n, 2)`` box: itself.

    Raises:
        SettingError: a number that is not finite and > 0. ShapeError: a malformed box.
    """
    P1 = np.asarray(P1, np.float64)
    n = P1.shape[0]
    half = np.sqrt(np.diag(np.linalg.inv(P1)))
    if max_box is None:
        h = np.minimum(ROA_MAX_SCALE * half, _nu_limits(loop, n, loop.plant.nu_bound))
        return np.stack([-h, h], axis=1)
    if isinstance(max_box, (int, float, np.integer, np.floating)) and not isinstance(max_box, bool):
        s = float(max_box)
        if not (math.isfinite(s) and s > 0):
            raise SettingError(f"expected max_box a number > 0 (times the ellipsoid's bounding "
                               f"box) or an ({n}, 2) box, got {max_box!r}")
        return np.stack([-s * half, s * half], axis=1)
    return _check_box("max_box", max_box, n)


def _ring(grid: int, n: int) -> np.ndarray:
    """Flat indices (into the ``(grid,) * n`` mask) of the grid's boundary points."""
    ring = np.zeros((grid,) * n, bool)
    for i in range(n):
        idx = [slice(None)] * n
        for end in (0, grid - 1):
            idx[i] = end
            ring[tuple(idx)] = True
    return np.flatnonzero(ring)


def _faces(hit, flat, grid, n) -> np.ndarray:
    """``(n, 2)``: whether the points ``flat`` with ``hit`` lie on each face (lower, upper)."""
    sub = np.unravel_index(flat[hit], (grid,) * n)
    return np.array([[np.any(s == 0), np.any(s == grid - 1)] for s in sub], bool)


def _grow(box, faces, cap) -> np.ndarray:
    """Each face in ``faces`` moved out by half the axis' extent, clipped to ``cap``."""
    step = 0.5 * (box[:, 1] - box[:, 0])
    lo = np.where(faces[:, 0], np.maximum(box[:, 0] - step, cap[:, 0]), box[:, 0])
    hi = np.where(faces[:, 1], np.minimum(box[:, 1] + step, cap[:, 1]), box[:, 1])
    return np.stack([lo, hi], axis=1)


class _GridSpec(NamedTuple):
    """What every chunk of grid points needs (sent once per :meth:`map`)."""

    ell: Ellipsoid
    loop: object
    net: object
    trigger: object
    steps: int
    vts: tuple | None
    converge_tol: float
    flag_kw: dict
    checks: tuple


def _grid_chunk(spec: _GridSpec, pts: np.ndarray):
    """One chunk of grid points ``(c, n)``: converged for every vartheta ``(c,)``, inside the
    ellipsoid ``(c,)`` and, per check, failed for some vartheta ``{name: (c,)}``. One task of
    the executor."""
    summ = jax.tree.map(lambda a: np.asarray(a)[None] if spec.vts is None else np.asarray(a),
                        _summaries(spec.loop, spec.net, spec.trigger, pts, spec.steps, spec.vts,
                                   chunk_size=len(pts), progress=False,
                                   converge_tol=spec.converge_tol))
    flags = _chunk_flags(summ, **spec.flag_kw)
    return (summ.converged.all(axis=0), spec.ell.contains(pts),
            {k: flags[k][0].any(axis=0) for k in spec.checks})


def empirical_roa(loop, net, trigger, P1, *, grid: int = 201, box=None, steps: int,
                  varthetas=None, converge_tol: float = CONVERGE_TOL,
                  chunk_size: int | None = None, progress=False, max_box=None,
                  max_rounds: int = ROA_MAX_ROUNDS, p_bar=None, phi=None, u_max_assumed=None,
                  u_bound=None, executor=None) -> EmpiricalRoA:
    """The converged and the valid set (module docstring) on a ``grid^n`` grid over a box
    grown from ``box`` (``(n, 2)`` lower/upper bounds; default: ``ROA_BOX_SCALE`` times the
    ellipsoid's bounding box ``|x_i| <= sqrt((P1^-1)_ii)``).

    The empirical RoA is limited to the box and to ``steps``: a slowly converging state counts
    as not converged. The grid points (and each round's boundary points) are built and
    simulated ``chunk_size`` at a time (None: ``MC_CHUNK_DEFAULT``), in the order of the
    flattened ``mask``; at most :data:`MAX_GRID_POINTS` points.

    Args:
        loop, net, trigger, P1, steps, varthetas, converge_tol: as in
            :func:`~jaxverify.validation.monte_carlo.monte_carlo`.
        max_box: the cap of the growing box (:func:`roa_max_box`: None, a scale of the
            ellipsoid's bounding box, or an ``(n, 2)`` box); the start box is clipped to it.
        max_rounds: the most rounds of growth; 0: the start box as given, ``max_box`` unused.
        p_bar, phi, u_max_assumed: the premises of
            :func:`~jaxverify.validation.monte_carlo.monte_carlo` (None: not checked), the
            region ``p_bar`` at the held states.
        u_bound: ``(m,)`` or scalar bound on the applied ``|u|`` the certificate relies on
            (its ``settings["u_bound"]``); None: not checked.
        progress: a progress line after each chunk (:mod:`jaxverify._progress`).
        executor: where the chunks run (:mod:`jaxverify.executor`; None: here, one after the
            other); the result is the same whatever the executor.

    Raises:
        SettingError: ``grid`` not an int >= 1, ``grid ** n > MAX_GRID_POINTS``,
            ``max_rounds`` not an int >= 0, a bad ``max_box`` number, a start box outside
            the cap. ShapeError: a malformed ``box`` or ``max_box``.
    """
    t0 = time.perf_counter()
    check_alpha0(trigger)
    if p_bar is not None and net.has_bias:
        raise SettingError("the preactivation check assumes a bias-free network (p* = 0)")
    ell = Ellipsoid(P1)
    n = ell.n
    grid = _check_int("grid", grid)
    rounds_max = _check_int("max_rounds", max_rounds, lo=0)
    total = grid ** n
    if total > MAX_GRID_POINTS:
        raise SettingError(f"expected at most {MAX_GRID_POINTS} grid points, got grid^n = "
                           f"{grid}^{n} = {total}")
    if box is None:
        half = ROA_BOX_SCALE * np.sqrt(np.diag(np.linalg.inv(ell.P1)))
        box = np.stack([-half, half], axis=1)
    box = _check_box("box", box, n)
    cap = None
    if rounds_max:
        cap = roa_max_box(loop, ell.P1, max_box)
        box = np.stack([np.maximum(box[:, 0], cap[:, 0]), np.minimum(box[:, 1], cap[:, 1])], 1)
        if np.any(box[:, 1] <= box[:, 0]):
            raise SettingError(f"expected max_box to overlap the start box, got max_box "
                               f"{cap.tolist()}")
    vts = None if varthetas is None else tuple(int(v) for v in np.asarray(varthetas))
    chunk = MC_CHUNK_DEFAULT if chunk_size is None else _check_int("chunk_size", chunk_size)
    nu = None if phi is None else _nu_matrix(loop)
    pb = None
    if p_bar is not None and len(net.weights) >= 2:
        pb = np.broadcast_to(np.asarray(p_bar, np.float64), (net.weights[0].shape[0],))
    ub = None if u_bound is None else np.broadcast_to(np.asarray(u_bound, np.float64), (net.m,))
    flag_kw = {"diverge_bound": DIVERGE_BOUND, "nu": nu, "pb": pb, "phi": phi,
               "u_max": None if u_max_assumed is None else float(u_max_assumed),
               "held": True, "u_bound": ub, "u_sat": net.u_max}
    checks = tuple(k for k, on in zip(VALID_CHECKS, (
        phi is not None, pb is not None, u_max_assumed is not None, ub is not None, True)) if on)

    ex = LocalExecutor() if executor is None else executor
    spec = _GridSpec(ell, loop, net, trigger, steps, vts, converge_tol, flag_kw, checks)

    def simulate(bx, flat, what, line):
        """Converged and per-check failure flags of the grid points ``flat`` over ``bx``."""
        axes = tuple(np.linspace(lo, hi, grid) for lo, hi in bx)
        size = total if flat is None else len(flat)
        c_len = min(size, chunk)
        kind = "grid" if flat is None else "boundary"
        n_chunks = math.ceil(size / c_len)

        def points(c):
            start, stop = c * c_len, min(size, (c + 1) * c_len)
            ids = np.arange(start, stop) if flat is None else flat[start:stop]
            sub = np.unravel_index(ids, (grid,) * n)
            return np.stack([axes[i][sub[i]] for i in range(n)], axis=-1)

        conv, inside, bad = [], [], {k: [] for k in checks}
        results = ex.map(functools.partial(_grid_chunk, spec), map(points, range(n_chunks)))
        try:
            for c, (conv_c, inside_c, bad_c) in enumerate(results):
                conv.append(conv_c)
                inside.append(inside_c)
                for k in checks:
                    bad[k].append(bad_c[k])
                line.update(f"{what}chunk {c + 1}/{n_chunks}, {min(size, (c + 1) * c_len)}/"
                            f"{size} {kind} points")
        finally:
            results.close()  # stopped early (Ctrl-C): the chunks running elsewhere are cancelled
        return (axes, np.concatenate(conv), np.concatenate(inside),
                {k: np.concatenate(v) for k, v in bad.items()})

    boxes = [box]
    line = progress_line(progress, "empirical_roa")
    try:
        ring = _ring(grid, n) if rounds_max else None
        for r in range(rounds_max):
            _, conv_r, _, _ = simulate(box, ring, f"round {r + 1}, ", line)
            at_cap = np.stack([box[:, 0] <= cap[:, 0], box[:, 1] >= cap[:, 1]], axis=1)
            grow = _faces(conv_r, ring, grid, n) & ~at_cap
            if not grow.any():
                break
            box = _grow(box, grow, cap)
            boxes.append(box)
        axes, conv, inside, bad = simulate(box, None, "", line)
    finally:
        line.close()
    return _result(ell, axes, box, conv, inside, bad, checks, grid, n, boxes, cap, phi, loop,
                   t0)


def _result(ell, axes, box, conv, inside, bad, checks, grid, n, boxes, cap, phi, loop,
            t0) -> EmpiricalRoA:
    """The :class:`EmpiricalRoA` of the final grid's flags."""
    invalid = np.zeros_like(conv)
    for k in checks:
        invalid |= bad[k]
    valid = conv & ~invalid
    box_vol = float(np.prod(box[:, 1] - box[:, 0]))
    c_area, v_area = float(conv.mean()) * box_vol, float(valid.mean()) * box_vol
    ring = _ring(grid, n)
    limited = _faces(conv[ring], ring, grid, n)
    # faces at (or past) the IQC's range |nu| = nu_bound: no valid state lies beyond them
    lim = _nu_limits(loop, n, phi)
    past = np.stack([box[:, 0] <= -lim, box[:, 1] >= lim], axis=1)
    valid_limited = _faces(valid[ring], ring, grid, n) & ~past

    def ratio(a):
        return ell.volume / a if a > 0 else None

    def inscribed(member):
        if n != 2 or not np.all((box[:, 0] <= 0) & (box[:, 1] >= 0)):
            return None
        return largest_centred_ellipse(axes, member.reshape((grid,) * n), limit_faces=past)

    inside_valid = inscribed(valid)
    inside_range = None if "x1_range" not in checks else inscribed(conv & ~bad["x1_range"])

    return EmpiricalRoA(
        axes=axes, box=box, mask=conv.reshape((grid,) * n), fraction=float(conv.mean()),
        area=v_area, certified_area=ell.volume, certified_to_empirical=ratio(v_area),
        ellipse_points=int(inside.sum()), ellipse_not_converged=int((inside & ~conv).sum()),
        valid_mask=valid.reshape((grid,) * n), valid_fraction=float(valid.mean()),
        valid_area=v_area, converged_area=c_area, certified_to_converged=ratio(c_area),
        ellipse_not_valid=int((inside & conv & ~valid).sum()), valid_checks=checks,
        invalid_counts={k: int((conv & bad[k]).sum()) for k in checks},
        box_limited=bool(limited.any()), valid_box_limited=bool(valid_limited.any()),
        rounds=len(boxes) - 1, boxes=tuple(boxes), max_box=cap, inscribed=inside_valid,
        range_inscribed=inside_range,
        certified_to_inscribed=None if inside_valid is None else ratio(inside_valid.area),
        seconds=time.perf_counter() - t0)
