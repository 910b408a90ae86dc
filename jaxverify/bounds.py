"""Interval bounds on the pre-activations and local sector bounds of the activations.

Section 3.2 of the paper: the quadratic constraint (dnnqc) of Lemma 1 needs, per neuron, an
interval ``[p_lower, p_upper]`` containing its pre-activation over the region and a local
sector ``Sec[rho, sigma]`` of the activation around the equilibrium ``p*`` on it. Intervals
come from interval bound propagation (IBP, Gowal et al. 2018, Sec. 3; Remark 3), sectors from
the activation's shape (:mod:`jaxverify.activations`). DESIGN.md, Math conventions 1 and 5.
Pure ``jnp`` functions: they work under ``jit``, ``vmap`` and ``grad``.
"""

from __future__ import annotations

from itertools import combinations
from math import comb
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import has_shape, is_concrete, pytree_dataclass
from jaxverify.activations import Activation, get_activation, saturation
from jaxverify.errors import SettingError, ShapeError
from jaxverify.network import Network, preactivations

STARTS = ("state", "preactivation")
RADIUS_RULES = ("sound", "paper")
SHAPES = ("bell", "convex")
# A centre outside the interval by this many eps (relative), i.e. by rounding, is accepted
# and the interval widened to contain it, which keeps the sector sound.
CENTRE_SLACK_EPS = 64.0


@pytree_dataclass
class Interval:
    """An elementwise box ``lower <= p <= upper``.

    Attributes:
        lower: lower bounds, any shape (a trailing axis per neuron; leading axes batch).
        upper: upper bounds, the same shape as ``lower``.
    """

    lower: jax.Array
    upper: jax.Array

    def __post_init__(self):
        if not (has_shape(self.lower) and has_shape(self.upper)):
            return  # placeholders while JAX rebuilds the pytree
        if tuple(self.lower.shape) != tuple(self.upper.shape):
            raise ShapeError(
                f"expected upper of shape {tuple(self.lower.shape)} (the shape of lower), "
                f"got {tuple(self.upper.shape)}"
            )
        if is_concrete(self.lower) and is_concrete(self.upper):
            lo, hi = np.asarray(self.lower), np.asarray(self.upper)
            bad = ~(lo <= hi)  # also catches NaN
            if np.any(bad):
                raise SettingError(
                    f"expected lower <= upper elementwise, got lower {lo[bad][0]!r} > upper "
                    f"{hi[bad][0]!r} at index {np.argwhere(bad)[0].tolist()} ({bad.sum()} entries)"
                )

    @classmethod
    def from_centre_radius(cls, centre, radius) -> "Interval":
        """The box ``[centre - radius, centre + radius]`` (``radius >= 0``, broadcast)."""
        centre, radius = jnp.broadcast_arrays(jnp.asarray(centre), jnp.asarray(radius))
        return cls(centre - radius, centre + radius)

    @property
    def centre(self) -> jax.Array:
        return (self.lower + self.upper) / 2

    @property
    def radius(self) -> jax.Array:
        return (self.upper - self.lower) / 2

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.lower.shape)

    def contains(self, x, tol: float = 0.0) -> jax.Array:
        """Whether ``lower - tol <= x <= upper + tol`` for points ``x`` of shape
        ``(..., *self.shape)``; booleans of shape ``(...)`` (all over the interval's axes)."""
        ok = (x >= self.lower - tol) & (x <= self.upper + tol)
        ndim = len(self.shape)
        return jnp.all(ok, axis=tuple(range(ok.ndim - ndim, ok.ndim)))


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise SettingError(f"expected {name} in {choices}, got {value!r}")


def _matvec(w, v):
    """``W v`` over the last axis of ``v`` (leading axes batch), as one ``dot_general``."""
    dtype = jnp.result_type(v, w)
    v, w = jnp.asarray(v, dtype), jnp.asarray(w, dtype)
    return jax.lax.dot_general(v, w, (((v.ndim - 1,), (1,)), ((), ())))


def ibp(
    net: Network, interval: Interval, start: str = "state", radius_rule: str = "sound"
) -> tuple[Interval, ...]:
    """Interval bound propagation through the network (Remark 3; Gowal et al. 2018, Sec. 3).

    In centre/radius form the affine layer ``p = W m + b`` maps centre ``c``, radius ``r`` to
    ``W c + b``, ``|W| r``; the monotone activation maps ``[l, u]`` to ``[phi(l), phi(u)]``.

    Args:
        net: the network of (dnn).
        interval: ``start="state"``: a box on the state ``x``, shape ``(..., n)``;
            ``start="preactivation"``: a box on the first layer's pre-activation ``p_1``,
            shape ``(..., a_1)``, e.g. ``[p_1* - delta_rho, p_1* + delta_rho]`` (Remark 3).
            Leading axes are batch axes.
        start: ``"state"`` or ``"preactivation"``.
        radius_rule: ``"sound"`` (``|W_i| r``) or ``"paper"``. ``"paper"`` reproduces an
            error of the paper's public code: for layers ``i >= 2`` the radius is
            ``|W_i r|``, which is smaller than ``|W_i| r`` when ``W_i`` has mixed signs, so
            the interval may NOT contain the pre-activations (unsound). Only for the
            certificate's paper profile.

    Returns:
        ``len(net.weights)`` intervals: ``p_1, ..., p_l`` and the output ``p_{l+1}`` before
        saturation. With ``start="preactivation"`` the first one is ``interval`` itself.

    Raises:
        SettingError: unknown ``start`` or ``radius_rule``. ShapeError: wrong interval shape.
    """
    _check_choice("start", start, STARTS)
    _check_choice("radius_rule", radius_rule, RADIUS_RULES)
    first = 0 if start == "state" else 1  # index of the first affine layer to apply
    dim = net.weights[0].shape[1 - first]
    what = "state interval" if first == 0 else "first-layer pre-activation interval p1"
    if len(interval.shape) < 1 or interval.shape[-1] != dim:
        raise ShapeError(f"expected the {what} of shape {(dim,)}, got {interval.shape}")
    act = get_activation(net.activation).fn
    out = [] if start == "state" else [interval]
    lower, upper = interval.lower, interval.upper
    for i in range(first, len(net.weights)):
        w, b = net.weights[i], net.biases[i]
        if i > 0:  # through the monotone activation: [l, u] -> [phi(l), phi(u)]
            lower, upper = act(lower), act(upper)
        c, r = (lower + upper) / 2, (upper - lower) / 2
        centre = _matvec(w, c) + b
        paper = radius_rule == "paper" and i > 0
        radius = jnp.abs(_matvec(w, r)) if paper else _matvec(jnp.abs(w), r)  # paper: unsound
        lower, upper = centre - radius, centre + radius
        out.append(Interval(lower, upper))
    return tuple(out)


def _as_activation(activation) -> Activation:
    act = get_activation(activation) if isinstance(activation, str) else activation
    if not isinstance(act, Activation):
        raise SettingError(f"expected an activation name or Activation, got {activation!r}")
    _check_choice("activation shape", act.shape, SHAPES)
    return act


def _secant(act: Activation, p, c, lower_bound: bool):
    """The secant slope ``(phi(p) - phi(c)) / (p - c)``, NaN-free under ``grad``.

    Where ``|p - c|`` is too small for an accurate quotient (``p == c`` included), a bound
    from derivatives replaces it: the secant is the mean of ``phi'`` over the segment, so for
    bell and convex shapes it lies in ``[min, max]`` of ``phi'(p), phi'(c)``;
    ``lower_bound`` picks the side that keeps the sector sound.
    """
    dp = p - c
    eps = jnp.finfo(jnp.result_type(dp)).eps
    small = jnp.abs(dp) <= jnp.sqrt(eps) * (1 + jnp.abs(c))
    safe_dp = jnp.where(small, 1.0, dp)  # double-where: no 0/0 in either branch's gradient
    quotient = (act.fn(p) - act.fn(c)) / safe_dp
    dp_deriv, dc_deriv = act.derivative(p), act.derivative(c)
    near = jnp.minimum(dp_deriv, dc_deriv) if lower_bound else jnp.maximum(dp_deriv, dc_deriv)
    return jnp.where(small, near, quotient)


def local_sector(activation, interval: Interval, centre) -> tuple[jax.Array, jax.Array]:
    """Per-neuron local sector ``Sec[rho, sigma]`` of the activation around ``centre``.

    ``rho`` is the smallest and ``sigma`` (a sound upper bound on) the largest secant slope
    ``(phi(p) - phi(c)) / (p - c)`` over ``p`` in the interval, so that
    ``(dm - rho dp)(sigma dp - dm) >= 0`` with ``dp = p - c``, ``dm = phi(p) - phi(c)``, the
    per-neuron condition behind (dnnqc) of Lemma 1. By the activation's shape:

    * bell: ``rho = min(secant(l), secant(u), phi'(c))``; ``sigma = phi'(q)`` with ``q`` the
      point of ``[l, u]`` nearest 0 (the largest derivative; exact when ``c = 0``, e.g.
      ``sigma = 1`` for tanh, never below it: DESIGN.md, Math conventions 1).
    * convex: ``rho = secant(l)``, ``sigma = secant(u)``.

    At ``p == c`` (a degenerate end ``l == c`` or ``u == c``) derivative values replace the
    secant; for a convex kink at ``c`` this is sound but may be loose (e.g. relu on
    ``[0, d]`` around 0 gives ``[0, 1]``).

    Args:
        activation: an activation name (see :data:`jaxverify.activations.ACTIVATIONS`) or an
            :class:`~jaxverify.activations.Activation`, e.g. ``saturation(u_max)``.
        interval: the pre-activation interval.
        centre: the equilibrium pre-activation ``p*``, broadcastable to the interval's
            shape; it must lie in the interval.

    Returns:
        ``(rho, sigma)``, each of the broadcast shape of interval and centre.

    Raises:
        SettingError: the centre is outside the interval (checked for concrete arrays).
        ShapeError: the centre does not broadcast to the interval.
    """
    act = _as_activation(activation)
    lower, upper = interval.lower, interval.upper
    c = jnp.asarray(centre, dtype=jnp.result_type(lower))
    try:
        shape = np.broadcast_shapes(tuple(c.shape), interval.shape)
    except ValueError:
        raise ShapeError(f"expected centre of shape {interval.shape}, got {c.shape}") from None
    if is_concrete(c) and is_concrete(lower) and is_concrete(upper):
        lo, hi, cc = (np.broadcast_to(np.asarray(v), shape) for v in (lower, upper, c))
        slack = CENTRE_SLACK_EPS * np.finfo(cc.dtype).eps * (1 + np.abs(cc))
        bad = ~((cc >= lo - slack) & (cc <= hi + slack))
        if np.any(bad):
            raise SettingError(
                f"expected the centre inside the interval, got {bad.sum()} entries outside "
                f"(first: {cc[bad][0]!r} not in [{lo[bad][0]!r}, {hi[bad][0]!r}])"
            )
    # Widen (by rounding only) to contain c: a sector valid on the wider interval is valid.
    lower, upper = jnp.minimum(lower, c), jnp.maximum(upper, c)
    if act.shape == "bell":
        secants = jnp.minimum(_secant(act, lower, c, True), _secant(act, upper, c, True))
        rho = jnp.minimum(secants, act.derivative(c))
        sigma = act.derivative(jnp.clip(jnp.zeros_like(lower), lower, upper))
    else:
        rho = _secant(act, lower, c, True)
        sigma = _secant(act, upper, c, False)
    return rho, sigma


@pytree_dataclass
class NetworkSectors:
    """IBP intervals and local sectors of a network, as :func:`network_sectors` returns.

    Attributes:
        intervals: ``p_1, ..., p_l, p_{l+1}`` (the output before saturation).
        rho, sigma: hidden-neuron sectors, concatenated in layer order (length ``a``).
        output_rho, output_sigma: the output saturation's sector (length ``m``; DESIGN.md,
            Math conventions 5), or None when the network has no ``u_max``.
        centres: the equilibrium pre-activations ``p_1*, ..., p_{l+1}*`` used.
    """

    intervals: tuple
    rho: jax.Array
    sigma: jax.Array
    output_rho: jax.Array | None = None
    output_sigma: jax.Array | None = None
    centres: tuple = ()

    @property
    def rho_all(self) -> jax.Array:
        """``rho`` with the output saturation's sector appended (``a`` + m), if any."""
        extra = () if self.output_rho is None else (self.output_rho,)
        return jnp.concatenate((self.rho, *extra), axis=-1)

    @property
    def sigma_all(self) -> jax.Array:
        """``sigma`` with the output saturation's sector appended, if any."""
        extra = () if self.output_sigma is None else (self.output_sigma,)
        return jnp.concatenate((self.sigma, *extra), axis=-1)


def network_sectors(
    net: Network, interval: Interval, start: str = "state", radius_rule: str = "sound",
    centre: Sequence | None = None, bounds: str = "ibp",
) -> NetworkSectors:
    """IBP (:func:`ibp`) or :func:`crown`, then :func:`local_sector` for every hidden layer
    (and saturation).

    Args:
        net: the network of (dnn).
        interval: the box on ``x`` or on ``p_1``, as for :func:`ibp`.
        start: ``"state"`` or ``"preactivation"``.
        radius_rule: ``"sound"`` or ``"paper"`` (unsound; see :func:`ibp`).
        centre: the equilibrium pre-activations ``(p_1*, ..., p_{l+1}*)``; default
            ``preactivations(net, 0)``, the values at ``x* = 0`` (all 0 for bias-free nets).
        bounds: ``"ibp"`` or ``"crown"`` (:data:`BOUNDS_METHODS`); ``"crown"`` needs
            ``start="preactivation"``, a box ``[-p_bar, p_bar]`` (the region
            ``|W_1 x| <= p_bar``), the sound radius rule and a bias-free network.

    Returns:
        A :class:`NetworkSectors`; ``output_rho, output_sigma`` are set when ``net.u_max``
        is, from the output interval with ``saturation(u_max)`` (e.g. ``[u_max/u_bar, 1]``
        around 0 on ``|p| <= u_bar``, ``u_bar > u_max``).
    """
    _check_choice("bounds", bounds, BOUNDS_METHODS)
    if bounds == "crown":
        if start != "preactivation" or radius_rule != "sound":
            raise SettingError(f"expected start='preactivation' and radius_rule='sound' for "
                               f"bounds='crown', got {start!r}, {radius_rule!r}")
        if is_concrete(interval.lower) and not np.array_equal(np.asarray(interval.lower),
                                                              -np.asarray(interval.upper)):
            raise SettingError("expected a box [-p_bar, p_bar] for bounds='crown' (the region "
                               "|W1 x| <= p_bar), got an asymmetric interval")
        intervals = crown_jit(net, interval.upper)
    else:
        intervals = ibp(net, interval, start=start, radius_rule=radius_rule)
    if centre is None:
        centre = preactivations(net, jnp.zeros(net.n, net.weights[0].dtype))  # x* = 0
    centre = tuple(centre)
    if len(centre) != len(intervals):
        raise ShapeError(f"expected {len(intervals)} centre vectors, got {len(centre)}")
    hidden = [local_sector(net.activation, box, c) for box, c in zip(intervals[:-1], centre)]
    empty = jnp.zeros(intervals[-1].shape[:-1] + (0,), intervals[-1].lower.dtype)
    rho = jnp.concatenate([empty] + [r for r, _ in hidden], axis=-1)
    sigma = jnp.concatenate([empty] + [s for _, s in hidden], axis=-1)
    out_rho = out_sigma = None
    if net.u_max is not None:
        out_rho, out_sigma = local_sector(saturation(net.u_max), intervals[-1], centre[-1])
    return NetworkSectors(intervals, rho, sigma, out_rho, out_sigma, centre)


network_sectors_jit = jax.jit(network_sectors, static_argnames=("start", "radius_rule", "bounds"))
""":func:`network_sectors`, compiled once per network shape: one trace and one (persistently
cached) compilation instead of dispatching each small operation, which in a fresh process
compiles it (the paper's network with IBP: 0.11-0.15 s instead of 0.64-0.84 s). Its checks that
need concrete values are skipped under it, as under ``jax.grad``."""


# ---- linear relaxation (CROWN-style) over the region polytope ------------------------------------

BOUNDS_METHODS = ("ibp", "crown")
"""How :func:`network_sectors` bounds the pre-activations: interval bound propagation, or the
backward linear relaxation :func:`crown` over the region polytope (intersected with IBP)."""
MAX_SUBSETS = 200_000
"""The most ``n``-row subsets of ``W_1`` :func:`polytope_max` enumerates; beyond this
:func:`crown` bounds over the pre-activation box instead of the polytope."""
# Offsets and polytope maxima are widened by this many eps (relative to the magnitudes
# involved): it covers the rounding of the closed forms and of the bisection's last bracket.
ROUNDING_SLACK_EPS = 64.0
_BISECTION_STEPS = 64


def _subsets(rows: int, n: int) -> np.ndarray:
    return np.array(list(combinations(range(rows), n)), dtype=np.int32).reshape(-1, n)


def polytope_max(C, W1, p_bar):
    """Upper bounds on ``max C_r x`` over the polytope ``|W_1 x| <= p_bar`` (one per row of ``C``).

    LP duality: for ``n`` rows ``S`` of ``W_1`` with ``W_S`` invertible, ``C_r x = y^T W_S x``
    with ``y = W_S^{-T} C_r``, so ``C_r x <= |y|^T p_bar_S`` on the polytope; the minimum over
    all ``S`` is the LP's optimal value (a basic optimal dual solution has ``n`` non-zeros).
    Nearly singular subsets are skipped (they give no finite bound); the result is widened by
    a few eps for rounding. ``inf`` where no subset is invertible, or ``W_1`` has fewer
    than ``n`` rows (the polytope is unbounded).

    Args:
        C: ``(r, n)`` directions. W1: ``(a_1, n)``. p_bar: ``(a_1,)`` positive radii.

    Raises:
        SettingError: more than :data:`MAX_SUBSETS` subsets.
    """
    W1 = jnp.asarray(W1)
    a1, n = W1.shape
    if comb(a1, n) > MAX_SUBSETS:
        raise SettingError(f"expected at most {MAX_SUBSETS} subsets of {n} rows of W1, got "
                           f"C({a1}, {n}) = {comb(a1, n)}; bound over the box instead")
    dtype = jnp.result_type(C, W1, p_bar)
    C, W1 = jnp.asarray(C, dtype), W1.astype(dtype)
    if a1 < n:  # fewer rows than states: no subset, the polytope is unbounded
        return jnp.full(C.shape[:1], jnp.inf, dtype)
    p_bar = jnp.broadcast_to(jnp.asarray(p_bar, dtype), (a1,))
    S = _subsets(a1, n)
    WS = W1[S]  # (K, n, n)
    scale = jnp.prod(jnp.linalg.norm(WS, axis=-1), axis=-1)
    det = jnp.linalg.det(WS)
    ok = jnp.abs(det) > 1e-10 * scale
    WS_safe = jnp.where(ok[:, None, None], WS, jnp.eye(n, dtype=dtype))
    Y = jnp.einsum("rn,knm->krm", C, jnp.linalg.inv(WS_safe))  # C W_S^{-1}
    vals = jnp.einsum("krm,km->kr", jnp.abs(Y), p_bar[S])
    vals = jnp.where(ok[:, None], vals, jnp.inf)
    best = jnp.min(vals, axis=0)
    eps = jnp.finfo(dtype).eps
    return best + ROUNDING_SLACK_EPS * eps * (1.0 + jnp.abs(best))


def _bisect_root(f, a, b):
    """A point of ``[a, b]`` where the non-increasing ``f`` changes sign (an end if it does not)."""
    def step(_, ab):
        lo, hi = ab
        mid = (lo + hi) / 2
        pos = f(mid) > 0
        return jnp.where(pos, mid, lo), jnp.where(pos, hi, mid)
    lo, hi = jax.lax.fori_loop(0, _BISECTION_STEPS, step, (a, b))
    return jnp.where(f(a) <= 0, a, jnp.where(f(b) > 0, b, (lo + hi) / 2))


def linear_relaxation(activation, interval: Interval):
    """Parallel linear bounds ``s p + b_lower <= phi(p) <= s p + b_upper`` on the interval.

    ``s`` is the chord slope (``phi'(l)`` on a degenerate interval); the offsets are the exact
    minimum and maximum of ``g(p) = phi(p) - s p`` on ``[l, u]``: at the ends, at 0 (a kink of
    the convex shapes) or where ``phi'(p) = s``, which a bisection finds on each side of 0
    (``phi'`` is monotone there for both shapes; by the envelope theorem the gradient treats
    that point as fixed). Widened by a few eps for rounding.

    Returns:
        ``(s, b_lower, b_upper)``, each of the interval's shape.
    """
    act = _as_activation(activation)
    lo, hi = interval.lower, interval.upper
    width = hi - lo
    eps = jnp.finfo(jnp.result_type(lo)).eps
    flat = width <= jnp.sqrt(eps) * (1 + jnp.abs(lo) + jnp.abs(hi))
    s = jnp.where(flat, act.derivative(lo),
                  (act.fn(hi) - act.fn(lo)) / jnp.where(flat, 1.0, width))
    zero = jnp.zeros_like(lo)
    s_fixed = jax.lax.stop_gradient(s)
    lo_c, hi_c = jax.lax.stop_gradient(lo), jax.lax.stop_gradient(hi)
    # phi' - s: non-decreasing on p <= 0 (bell and convex), non-increasing on p >= 0 (bell)
    neg = _bisect_root(lambda p: s_fixed - act.derivative(p), jnp.minimum(lo_c, zero),
                       jnp.minimum(hi_c, zero))
    pos = _bisect_root(lambda p: act.derivative(p) - s_fixed, jnp.maximum(lo_c, zero),
                       jnp.maximum(hi_c, zero))
    points = [lo, hi, jnp.clip(zero, lo, hi), jnp.clip(neg, lo, hi), jnp.clip(pos, lo, hi)]
    g = jnp.stack([act.fn(p) - s * p for p in points])
    slack = ROUNDING_SLACK_EPS * eps * (1 + jnp.abs(lo) + jnp.abs(hi))
    return s, jnp.min(g, axis=0) - slack, jnp.max(g, axis=0) + slack


def crown(net: Network, p_bar, domain: str = "polytope") -> tuple[Interval, ...]:
    """Pre-activation intervals over the region ``|W_1 x| <= p_bar`` by a backward linear
    relaxation (CROWN, Zhang et al. 2018, "Efficient neural network robustness certification
    with general activation functions", Sec. 3), intersected layer by layer with IBP.

    Each hidden activation is replaced by :func:`linear_relaxation` on its interval; the bound
    of ``p_k`` is then linear in ``x`` (``domain="polytope"``, minimised over the region
    polytope exactly by :func:`polytope_max`) or in ``p_1`` (``domain="box"``, over the box
    ``[-p_bar, p_bar]``, used when ``W_1`` has too many row subsets). Never wider than
    :func:`ibp` from the same box; the polytope also keeps the correlation between neurons
    that IBP's box loses (``p_1 = W_1 x`` spans only ``n`` dimensions).

    Args:
        net: a bias-free network (centres ``p* = 0``).
        p_bar: ``(a_1,)`` or scalar positive radii.
        domain: ``"polytope"`` or ``"box"``.

    Returns:
        ``len(net.weights)`` intervals ``p_1, ..., p_{l+1}``, as :func:`ibp` with
        ``start="preactivation"``.
    """
    _check_choice("domain", domain, ("polytope", "box"))
    if net.has_bias:
        raise SettingError("expected a bias-free network for crown, got non-zero biases")
    W = net.weights
    a1, n = W[0].shape
    dtype = jnp.result_type(W[0], p_bar)
    p_bar = jnp.broadcast_to(jnp.asarray(p_bar, dtype), (a1,))
    if domain == "polytope" and comb(a1, n) > MAX_SUBSETS:
        domain = "box"
    W1 = jnp.asarray(W[0], dtype)

    def maximise(coef_p1):  # max of coef_p1 @ p1 over the region, per row
        if domain == "box":
            return jnp.abs(coef_p1) @ p_bar
        return jnp.minimum(polytope_max(coef_p1 @ W1, W1, p_bar), jnp.abs(coef_p1) @ p_bar)

    eye = jnp.eye(a1, dtype=dtype)
    first = Interval(jnp.maximum(-maximise(-eye), -p_bar), jnp.minimum(maximise(eye), p_bar))
    out = [first]
    act = get_activation(net.activation)
    relax = [linear_relaxation(act, first)]
    for k in range(1, len(W)):
        Wk = jnp.asarray(W[k], dtype)
        prev = out[-1]
        c, r = (act.fn(prev.lower) + act.fn(prev.upper)) / 2, (act.fn(prev.upper)
                                                                - act.fn(prev.lower)) / 2
        ibp_lo, ibp_hi = Wk @ c - jnp.abs(Wk) @ r, Wk @ c + jnp.abs(Wk) @ r
        bounds = []
        for sign in (1.0, -1.0):  # lower bound of sign * p_k
            lam, off = _backward(W, relax, sign * Wk, dtype)
            bounds.append(off - maximise(-lam))
        lower = jnp.maximum(bounds[0], ibp_lo)
        upper = jnp.minimum(-bounds[1], ibp_hi)
        out.append(Interval(lower, jnp.maximum(upper, lower)))
        if k < len(W) - 1:
            relax.append(linear_relaxation(act, out[-1]))
    return tuple(out)


crown_jit = jax.jit(crown, static_argnames="domain")
""":func:`crown`, compiled once per network shape (it runs a bisection per neuron)."""


def _backward(W, relax, lam, dtype):
    """``lam @ m_k >= coef @ p_1 + off`` for the activations ``m_k`` feeding ``lam`` (the
    rows of ``sign * W_{k+1}``), back through the layers' :func:`linear_relaxation`
    ``relax``: each ``m_j`` is replaced by its lower (``lam > 0``) or upper (``lam < 0``)
    line. Returns ``(coef, off)``."""
    off = jnp.zeros(lam.shape[0], dtype)
    for j in range(len(relax) - 1, -1, -1):
        s, b_lo, b_hi = relax[j]
        off = off + jnp.maximum(lam, 0) @ b_lo + jnp.minimum(lam, 0) @ b_hi
        lam = lam * s  # coefficients on p_{j+1}
        if j > 0:
            lam = lam @ jnp.asarray(W[j], dtype)
    return lam, off


def output_linear_bounds(net: Network, p_bar) -> tuple[jax.Array, ...]:
    """Lines that bound the network's output (before any saturation) on the region
    ``|W_1 x| <= p_bar``: ``a_lower x + b_lower <= f(x) <= a_upper x + b_upper``.

    The backward pass of :func:`crown` through the hidden layers' relaxations on the CROWN
    intervals, kept as a function of ``x`` (``p_1 = W_1 x``) instead of maximised over the
    region. Sound wherever ``|W_1 x| <= p_bar``.

    Returns:
        ``(a_lower, b_lower, a_upper, b_upper)``: ``(m, n)``, ``(m,)``, ``(m, n)``, ``(m,)``.
    """
    if net.has_bias:
        raise SettingError("expected a bias-free network for output_linear_bounds, got "
                           "non-zero biases")
    W = net.weights
    dtype = jnp.result_type(W[0], p_bar)
    intervals = crown(net, p_bar)
    act = get_activation(net.activation)
    relax = [linear_relaxation(act, box) for box in intervals[:-1]]
    W1, Wout = jnp.asarray(W[0], dtype), jnp.asarray(W[-1], dtype)
    lam_lo, off_lo = _backward(W, relax, Wout, dtype)  # f >= lam_lo p_1 + off_lo
    lam_hi, off_hi = _backward(W, relax, -Wout, dtype)  # -f >= lam_hi p_1 + off_hi
    return lam_lo @ W1, off_lo, -(lam_hi @ W1), -off_hi


output_linear_bounds_jit = jax.jit(output_linear_bounds)
""":func:`output_linear_bounds`, compiled once per network shape."""
