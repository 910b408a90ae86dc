"""Interval bounds on the pre-activations and local sector bounds of the activations.

Section 3.2 of the paper: the quadratic constraint (dnnqc) of Lemma 1 needs, per neuron, an
interval ``[p_lower, p_upper]`` containing its pre-activation over the region and a local
sector ``Sec[rho, sigma]`` of the activation around the equilibrium ``p*`` on it. Intervals
come from interval bound propagation (IBP, Gowal et al. 2018, Sec. 3; Remark 3), sectors from
the activation's shape (:mod:`jaxverify.activations`). DESIGN.md, Math conventions 1 and 5.
Pure ``jnp`` functions: they work under ``jit``, ``vmap`` and ``grad``.
"""

from __future__ import annotations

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
    centre: Sequence | None = None,
) -> NetworkSectors:
    """IBP (:func:`ibp`) then :func:`local_sector` for every hidden layer (and saturation).

    Args:
        net: the network of (dnn).
        interval: the box on ``x`` or on ``p_1``, as for :func:`ibp`.
        start: ``"state"`` or ``"preactivation"``.
        radius_rule: ``"sound"`` or ``"paper"`` (unsound; see :func:`ibp`).
        centre: the equilibrium pre-activations ``(p_1*, ..., p_{l+1}*)``; default
            ``preactivations(net, 0)``, the values at ``x* = 0`` (all 0 for bias-free nets).

    Returns:
        A :class:`NetworkSectors`; ``output_rho, output_sigma`` are set when ``net.u_max``
        is, from the output interval with ``saturation(u_max)`` (e.g. ``[u_max/u_bar, 1]``
        around 0 on ``|p| <= u_bar``, ``u_bar > u_max``).
    """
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
