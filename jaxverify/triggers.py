"""Sampling schemes: periodic, dynamic event-triggered (Section 3.1), self-triggered (Section 4.1).

Each scheme is a frozen dataclass registered as a pytree. Its numbers are array leaves (Python
scalars and lists are stored as NumPy arrays), so a trigger passes through ``jit`` and a batch
of triggers can be ``vmap``-ed; sizes and flags are static fields. Values are checked in
``__post_init__`` only when they are concrete numbers: tracers, and the placeholders JAX
puts into pytrees it rebuilds, are skipped (so a trigger can be built inside ``jit``/``vmap``).
One consequence: a tree of axis numbers built *through the constructor*, e.g.
``jax.tree.map(lambda _: 0, trigger)``, is checked like a trigger and fails (``vartheta = 0``);
pass a prefix such as ``in_axes=0`` instead.

Common conventions (Section 2): the first transmission is at ``k_0 = 0``; between
transmissions the controller holds ``u(k) = pi(x(k_q))`` (zero-order hold, (aaug)). The
equilibrium is ``x* = 0``: the paper's network is bias-free, so ``pi(0) = 0`` and, with
``theta(0) = 0``, the origin is an equilibrium of (aug). Every ``||x - x*||`` below is
therefore ``||x||``.

How each scheme decides (simulated by :func:`jaxverify.simulate.rollout`):

* :class:`Periodic`: transmit at ``k = 0, vartheta, 2 vartheta, ...``.
* :class:`DynamicEventTrigger`, (asl)-(ets1): the state is checked only at
  ``theta_{j,q} = k_q + j vartheta``, ``j >= 1``. Since transmissions happen only at check
  instants, the checks fall on ``k = 0, vartheta, 2 vartheta, ...``. At a check,
  ``beta`` of (as2) is evaluated with the error ``e = x(theta) - x(k_q)``, and the state is
  transmitted when ``alpha(theta) + g beta(theta) < 0`` (asl), which is (ets1).
  ``alpha`` is constant between checks (``alpha(k) = alpha(theta_{j,q})``) and is updated at
  each check instant by (as3), ``alpha(theta_{j+1,q}) = (1 - mu) alpha(theta_{j,q}) +
  beta(theta_{j,q})``; the new value is in force from the next check on. At a transmission
  the error resets to zero, and the instant is also ``theta_{0,q+1}``. With
  ``alpha_update="reset"`` (default, DESIGN.md item 8) the ``beta`` entering (as3) at that
  instant is the post-reset one, ``(eps1 + eps2) ||x||^2_Xi1 >= 0``; with ``g > 0`` and
  ``1 - mu - 1/g >= 0`` this keeps ``alpha >= 0`` at all times (Remark 1). With
  ``alpha_update="paper"`` it is the pre-reset ``beta`` that fired the trigger (negative), as
  in the paper's code, and ``alpha`` can go negative. At ``k = 0`` (a transmission with
  ``e = 0``) both modes use ``beta = (eps1 + eps2) ||x(0)||^2_Xi1``. With ``g = 0`` Remark 1
  only gives ``alpha >= 0`` at the instants where no event fires; ``alpha`` can then become
  negative in either mode.
* :class:`SelfTrigger`, (s1)-(sts1): at a transmission instant ``k_q`` the future states
  ``x(k_q + s)``, ``s = 1..s_max``, are predicted with the model under the held input
  ``u = pi(x(k_q))`` (:func:`jaxverify.systems.step` from the current augmented state, true
  nonlinearity included, so the prediction is exact in the absence of disturbances), ``S(s)``
  of (st3) is evaluated, and the next transmission is at ``k_q + s*`` with ``s*`` the
  *largest* ``s`` in ``[1, s_max]`` with ``S(s) >= 0`` (sts1, taken literally: not the step
  before the first failure; later ``s`` may qualify after an earlier one fails). If no ``s``
  qualifies, ``s* = 1`` (transmit at the next step).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import pytree_dataclass, static_field
from jaxverify.errors import SettingError, ShapeError

SYMMETRY_TOL = 1e-9  # |Xi - Xi^T| <= SYMMETRY_TOL * max(1, |Xi|) counts as symmetric
ALPHA_UPDATES = ("reset", "paper")


def _to_leaf(value):
    """Store Python numbers and (nested) lists as NumPy arrays; leave everything else alone."""
    if isinstance(value, bool):
        return value
    if isinstance(value, (int, float, list)):
        return np.asarray(value)
    return value


def _concrete(value) -> np.ndarray | None:
    """The value as a NumPy array if it is a concrete number, else None (tracer/placeholder)."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, (np.ndarray, np.generic, jax.Array)):
        arr = np.asarray(value)
        if arr.dtype.kind in "biuf":
            return arr
    return None


def _fields_to_leaves(obj, names) -> None:
    for name in names:
        object.__setattr__(obj, name, _to_leaf(getattr(obj, name)))


def _fmt(arr: np.ndarray) -> str:
    return f"{arr.item():g}" if arr.size == 1 else np.array2string(arr, precision=6)


def _check_vartheta(value) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    if arr.dtype.kind == "b" or not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
        raise SettingError(f"expected vartheta an integer >= 1, got {_fmt(arr)}")
    if np.any(arr < 1):
        raise SettingError(f"expected vartheta an integer >= 1, got {_fmt(arr)}")


def _check_range(name: str, value, lo: float, hi: float, hi_open: bool = False) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    bad_hi = arr >= hi if hi_open else arr > hi
    if not np.all(np.isfinite(arr)) or np.any(arr < lo) or np.any(bad_hi):
        bracket = ")" if hi_open else "]"
        raise SettingError(f"expected {name} in [{lo:g}, {hi:g}{bracket}, got {_fmt(arr)}")


def _check_nonneg(name: str, value) -> None:
    arr = _concrete(value)
    if arr is None:
        return
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise SettingError(f"expected {name} >= 0 (finite), got {_fmt(arr)}")


def _check_spd(name: str, value) -> None:
    """Xi of shape (..., k, k), symmetric positive definite."""
    if not (hasattr(value, "shape") and hasattr(value, "dtype")):
        return
    shape = tuple(value.shape)
    if len(shape) < 2 or shape[-1] != shape[-2]:
        raise ShapeError(f"expected {name} a square matrix of shape (n, n), got {shape}")
    arr = _concrete(value)
    if arr is None:
        return
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise SettingError(f"expected {name} symmetric positive definite, got NaN or inf entries")
    asym = np.max(np.abs(arr - np.swapaxes(arr, -1, -2)), initial=0.0)
    if asym > SYMMETRY_TOL * max(1.0, float(np.max(np.abs(arr), initial=0.0))):
        raise SettingError(
            f"expected {name} symmetric positive definite, got a non-symmetric matrix "
            f"(max |{name} - {name}^T| = {asym:.3g})"
        )
    if arr.shape[-1] == 0:
        return
    lam = float(np.min(np.linalg.eigvalsh(arr)))
    if not lam > 0:
        raise SettingError(
            f"expected {name} symmetric positive definite, got smallest eigenvalue {lam:.6g}"
        )


def _check_same_shape(a_name: str, a, b_name: str, b) -> None:
    if hasattr(a, "shape") and hasattr(b, "shape") and tuple(a.shape) != tuple(b.shape):
        raise ShapeError(
            f"expected {b_name} of the same shape as {a_name}, {tuple(a.shape)}, got "
            f"{tuple(b.shape)}"
        )


def sq_norm(v, M):
    """``||v||^2_M = v^T M v`` over the last axis of ``v``."""
    return jnp.einsum("...i,...ij,...j->...", v, M, v)


def discounted_margin(trigger, x, x_hat):
    """``eps1 ||x||^2_Xi1 + eps2 ||x_hat||^2_Xi1 - ||x - x_hat||^2_Xi2``: ``beta`` of (as2) and
    ``S`` of (st3) share this form (``x* = 0``)."""
    return (trigger.eps1 * sq_norm(x, trigger.Xi1) + trigger.eps2 * sq_norm(x_hat, trigger.Xi1)
            - sq_norm(x - x_hat, trigger.Xi2))


def _check_weights_xi(trigger) -> None:
    """``eps1, eps2`` in [0, 1] and ``Xi1, Xi2`` symmetric positive definite of one shape."""
    _check_range("eps1", trigger.eps1, 0.0, 1.0)
    _check_range("eps2", trigger.eps2, 0.0, 1.0)
    _check_spd("Xi1", trigger.Xi1)
    _check_spd("Xi2", trigger.Xi2)
    _check_same_shape("Xi1", trigger.Xi1, "Xi2", trigger.Xi2)


@pytree_dataclass
class Periodic:
    """Time-triggered sampling: transmit at ``k = 0, vartheta, 2 vartheta, ...``.

    Attributes:
        vartheta: the sampling interval, an integer >= 1 (``1``: every step).
    """

    vartheta: jnp.ndarray

    def __post_init__(self):
        _fields_to_leaves(self, ("vartheta",))
        _check_vartheta(self.vartheta)


@pytree_dataclass
class DynamicEventTrigger:
    """The dynamic event-triggered scheme (asl), (as2), (as3), (ets1) of Section 3.1.

    See the module docstring for the exact timing. ``x* = 0``.

    Attributes:
        vartheta: the checking period, an integer >= 1 (``theta_{j,q} = k_q + j vartheta``).
        eps1, eps2: discount parameters of (as2), in ``[0, 1]``.
        mu: the decay of (as3), in ``[0, 1)``.
        g: the weight of ``beta`` in (asl), ``g >= 0``; for ``g > 0`` Remark 1 needs
            ``1 - mu - 1/g >= 0``.
        Xi1, Xi2: the weight matrices of (as2), symmetric positive definite, ``(n, n)``.
        alpha0: ``alpha(0) >= 0``. Theorem 1's claim is for ``alpha(0) = 0``; the paper
            simulates with ``5e6`` (DESIGN.md item 8).
        alpha_update: ``"reset"`` (default) or ``"paper"``: which ``beta`` (as3) uses at a
            transmission (post- or pre-reset of the error), see the module docstring.
    """

    vartheta: jnp.ndarray
    eps1: jnp.ndarray
    eps2: jnp.ndarray
    mu: jnp.ndarray
    g: jnp.ndarray
    Xi1: jnp.ndarray
    Xi2: jnp.ndarray
    alpha0: jnp.ndarray = 0.0
    alpha_update: str = static_field(default="reset")

    def __post_init__(self):
        if self.alpha_update not in ALPHA_UPDATES:
            raise SettingError(
                f"expected alpha_update in {ALPHA_UPDATES}, got {self.alpha_update!r}"
            )
        _fields_to_leaves(self, ("vartheta", "eps1", "eps2", "mu", "g", "Xi1", "Xi2", "alpha0"))
        _check_vartheta(self.vartheta)
        _check_weights_xi(self)
        _check_range("mu", self.mu, 0.0, 1.0, hi_open=True)
        _check_nonneg("g", self.g)
        _check_nonneg("alpha0", self.alpha0)
        mu, g = _concrete(self.mu), _concrete(self.g)
        if mu is not None and g is not None:
            with np.errstate(divide="ignore"):
                slack = 1.0 - mu - 1.0 / np.where(g > 0, g, np.inf)
            if np.any((g > 0) & (slack < 0)):
                raise SettingError(
                    f"expected g with 1 - mu - 1/g >= 0 (Remark 1), i.e. g >= 1/(1 - mu) = "
                    f"{_fmt(1.0 / (1.0 - mu))} for mu = {_fmt(mu)}; got g = {_fmt(g)}"
                )

    @property
    def n(self) -> int:
        return self.Xi1.shape[-1]

    def beta(self, x, x_hat):
        """``beta`` of (as2) at state ``x`` with last transmitted state ``x_hat`` (``x* = 0``)."""
        return discounted_margin(self, x, x_hat)

    def beta_reset(self, x):
        """``beta`` of (as2) right after a transmission (``e = 0``): ``(eps1 + eps2)||x||^2_Xi1``."""
        return (self.eps1 + self.eps2) * sq_norm(x, self.Xi1)


@pytree_dataclass
class SelfTrigger:
    """The self-triggered scheme (s1), (st2), (st3), (sts1) of Section 4.1.

    See the module docstring for the exact rule. ``x* = 0``.

    Attributes:
        eps1, eps2: discount parameters of (st2), in ``[0, 1]``.
        s_max: the largest inter-transmission interval ``s_bar`` (static int >= 1).
        Xi1, Xi2: the weight matrices of (st2), symmetric positive definite, ``(n, n)``.
    """

    eps1: jnp.ndarray
    eps2: jnp.ndarray
    s_max: int = static_field()
    Xi1: jnp.ndarray
    Xi2: jnp.ndarray

    def __post_init__(self):
        if isinstance(self.s_max, bool) or not isinstance(self.s_max, (int, np.integer)):
            raise SettingError(f"expected s_max a Python int >= 1, got {self.s_max!r}")
        if self.s_max < 1:
            raise SettingError(f"expected s_max an integer >= 1, got {self.s_max}")
        object.__setattr__(self, "s_max", int(self.s_max))
        _fields_to_leaves(self, ("eps1", "eps2", "Xi1", "Xi2"))
        _check_weights_xi(self)

    @property
    def n(self) -> int:
        return self.Xi1.shape[-1]

    def margin(self, x_pred, x_hat):
        """``S(x(k_q), s)`` of (st3) for predicted ``x(k_q + s)`` and transmitted ``x(k_q)``.

        Equal to ``eps1||x_pred||^2_Xi1 + eps2||x_hat||^2_Xi1 - ||x_pred - x_hat||^2_Xi2``.
        """
        return discounted_margin(self, x_pred, x_hat)


def with_vartheta(trigger, vartheta):
    """A copy of a :class:`Periodic` or :class:`DynamicEventTrigger` with another vartheta."""
    if not isinstance(trigger, (Periodic, DynamicEventTrigger)):
        raise SettingError(
            f"expected a Periodic or DynamicEventTrigger to set vartheta on, got "
            f"{type(trigger).__name__}"
        )
    return dataclasses.replace(trigger, vartheta=vartheta)
