"""Imitation: fit the bias-free network pi_DNN of (dnn) to an expert's state-action pairs with
optax Adam on minibatches (the paper's Section 5 fits a 2-32-32-1 tanh network to MPC data).

The loss is the loop's error: the loop applies ``u = sat(p)``, ``p = W_{l+1} m_l`` the
network's unsaturated output, and the expert's actions lie in ``[-u_max, u_max]``. The error at
a state is the distance from ``p`` to the set of outputs that ``sat`` maps onto the expert's
action ``u``: ``p - u`` if ``|u| < u_max``, ``min(p - u_max, 0)`` if ``u = u_max`` and
``max(p + u_max, 0)`` if ``u = -u_max``. It is zero exactly where ``sat(p) = u``, equals
``sat(p) - u`` wherever the network does not saturate on the wrong side, and bounds
``|sat(p) - u|`` from above everywhere (sat is 1-Lipschitz). Unlike ``(sat(p) - u)^2`` it has a
gradient where the network saturates wrongly, and unlike ``(p - u)^2`` it does not ask the
network to flatten out at ``u_max`` where the expert saturates (which the saturation does).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxverify.activations import ACTIVATIONS
from jaxverify.errors import SettingError, ShapeError
from jaxverify.network import MLP, Network, network_from_flax, network_from_weights, preactivations
from jaxverify.training.dataset import Dataset

SATURATION_TOL = 1e-6  # relative: an expert action beyond ±u_max (1 - SATURATION_TOL) is saturated
ACTION_TOL = 1e-6  # expert actions may exceed u_max by u_max * ACTION_TOL (solver tolerance)
Progress = Callable[[int, int], None]


@dataclasses.dataclass(frozen=True)
class ImitationSettings:
    """Settings of :func:`imitate` (defaults: the paper's 2-32-32-1 tanh network).

    Attributes:
        widths: hidden widths ``(a_1, ..., a_l)``.
        activation: the hidden activation's name (a key of ``ACTIVATIONS``).
        learning_rate: Adam's step size.
        batch_size: minibatch size (the last, incomplete minibatch of an epoch is dropped).
        epochs: passes over the training split.
        seed: seeds the split, the initial weights and the shuffling.
        u_max: the loop's input saturation (None: none); the loss is the module docstring's.
        validation_fraction: share of the data set held out for the validation MSE.
        first_layer_scale: Flax's initial ``W_1`` times this (not with ``init``). A small
            ``W_1`` keeps the first layer in tanh's near-linear range, and the certificate's
            region ``|W_1j x| <= delta_rho`` large: on the pendulum's MPC data (2-16-16-1,
            delta_rho 0.1) the sound certified area is 0.40 at 0.1 and 0.66 at 0.02, at the
            same MSE, against 0.004 at 1 for 2-32-32-1.
    """

    widths: tuple[int, ...] = (32, 32)
    activation: str = "tanh"
    learning_rate: float = 3e-3
    batch_size: int = 64
    epochs: int = 200
    seed: int = 0
    u_max: float | None = 0.7
    validation_fraction: float = 0.1
    first_layer_scale: float = 0.02

    def __post_init__(self):
        widths = tuple(self.widths)
        if not widths or not all(isinstance(w, (int, np.integer)) and w >= 1 for w in widths):
            raise SettingError(f"expected hidden widths of positive integers, got {self.widths!r}")
        object.__setattr__(self, "widths", tuple(int(w) for w in widths))
        if self.activation not in ACTIVATIONS:
            raise SettingError(
                f"expected an activation in {sorted(ACTIVATIONS)}, got {self.activation!r}")
        if not self.learning_rate > 0:
            raise SettingError(f"expected learning_rate > 0, got {self.learning_rate!r}")
        for name, least in (("batch_size", 1), ("epochs", 0)):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= least):
                raise SettingError(f"expected an integer {name} >= {least}, got {value!r}")
        if not isinstance(self.seed, (int, np.integer)):
            raise SettingError(f"expected an integer seed, got {self.seed!r}")
        if self.u_max is not None and not self.u_max > 0:
            raise SettingError(f"expected u_max > 0 or None, got {self.u_max}")
        if not self.first_layer_scale > 0:
            raise SettingError(f"expected first_layer_scale > 0, got {self.first_layer_scale}")
        if not 0 <= self.validation_fraction < 1:
            raise SettingError(
                f"expected validation_fraction in [0, 1), got {self.validation_fraction}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True, eq=False)
class ImitationResult:
    """What :func:`imitate` returns.

    Attributes:
        network: the trained bias-free network, with ``u_max`` from the settings.
        train_mse: :func:`imitation_mse` on the training split after training.
        validation_mse: the same on the held-out split (None if it is empty).
        initial_mse: on the training split before training.
        history: the training-split MSE after each epoch.
        train_size, validation_size: the split's sizes.
        settings: the settings used.
    """

    network: Network
    train_mse: float
    validation_mse: float | None
    initial_mse: float
    history: tuple[float, ...]
    train_size: int
    validation_size: int
    settings: ImitationSettings


def _saturation_error(p, u, u_max):
    """Distance from the unsaturated output ``p`` to ``sat^{-1}(u)`` (module docstring)."""
    if u_max is None:
        return p - u
    edge = u_max * (1.0 - SATURATION_TOL)
    return jnp.where(u >= edge, jnp.minimum(p - u_max, 0.0),
                     jnp.where(u <= -edge, jnp.maximum(p + u_max, 0.0), p - u))


def imitation_mse(weights: Sequence, states, actions, activation: str = "tanh",
                  u_max: float | None = None):
    """Mean squared saturation-aware error of the bias-free network ``weights`` on the pairs.

    Pure and differentiable in ``weights`` (``jax.grad``, ``jit``); the certified training
    loop adds it to its loss.

    Args:
        weights: ``(W_1, ..., W_{l+1})``, ``W_i`` of shape ``(a_i, a_{i-1})`` (``Network.weights``).
        states: shape ``(N, n)``.
        actions: the expert's actions, shape ``(N, m)``, within ``[-u_max, u_max]``.
        activation: the hidden activation's name.
        u_max: the loop's saturation; None compares the unsaturated output.
    """
    net = network_from_weights(weights, activation=activation)
    p = preactivations(net, jnp.asarray(states))[-1]
    return jnp.mean(_saturation_error(p, jnp.asarray(actions), u_max) ** 2)


_jit_mse = jax.jit(imitation_mse, static_argnums=(3, 4))


@functools.partial(jax.jit, static_argnames=("features", "activation", "n"))
def _flax_weights(key, *, features, activation, n):
    """Flax's default initialisation of the bias-free :class:`MLP` (one compiled program)."""
    module = MLP(features=features, activation=activation, use_bias=False)
    params = module.init(key, jnp.zeros((1, n), jnp.float32))
    return network_from_flax(module, params).weights


def _initial_weights(settings: ImitationSettings, init: Network | None, n: int, m: int, key):
    if init is None:
        weights = _flax_weights(key, features=(*settings.widths, m),
                                activation=settings.activation, n=n)
        return (weights[0] * settings.first_layer_scale, *weights[1:])
    if not isinstance(init, Network):
        raise SettingError(f"expected init to be a Network or None, got {type(init).__name__}")
    if init.widths != settings.widths:
        raise ShapeError(f"expected init network of hidden widths {settings.widths} (the "
                         f"settings' widths), got {init.widths}")
    if (init.n, init.m) != (n, m):
        raise ShapeError(f"expected init network with n = {n} inputs and m = {m} outputs (the "
                         f"data set's), got n = {init.n}, m = {init.m}")
    if init.activation != settings.activation:
        raise SettingError(f"expected init network with activation {settings.activation!r}, got "
                           f"{init.activation!r}")
    if init.has_bias:
        raise SettingError("expected a bias-free init network, got nonzero biases")
    return init.weights


def _split(size: int, fraction: float, key) -> tuple[np.ndarray, np.ndarray]:
    if size < 1:
        raise SettingError("expected a data set with at least one state-action pair, got 0")
    n_val = min(round(fraction * size), size - 1)
    order = np.asarray(jax.random.permutation(key, size))
    return np.sort(order[n_val:]), np.sort(order[:n_val])


@functools.partial(jax.jit, static_argnames=("activation", "u_max", "batch", "learning_rate"))
def _epoch(weights, opt_state, key, x, u, *, activation, u_max, batch, learning_rate):
    """One pass of Adam over shuffled minibatches of ``(x, u)`` (the last, incomplete one is
    dropped); returns the weights, the optimiser state and the MSE on all of ``(x, u)``.
    Module-level, so that imitating again with the same shapes and settings does not
    recompile."""
    optimiser = optax.adam(learning_rate)
    steps = x.shape[0] // batch
    order = jax.random.permutation(key, x.shape[0])[: steps * batch].reshape(steps, batch)

    def minibatch(carry, idx):
        w, state = carry
        grads = jax.grad(imitation_mse)(w, x[idx], u[idx], activation, u_max)
        updates, state = optimiser.update(grads, state, w)
        return (optax.apply_updates(w, updates), state), None

    (weights, opt_state), _ = jax.lax.scan(minibatch, (weights, opt_state), order)
    return weights, opt_state, imitation_mse(weights, x, u, activation, u_max)


def imitate(dataset: Dataset, settings: ImitationSettings = ImitationSettings(),
            init: Network | None = None, progress: Progress | None = None) -> ImitationResult:
    """Fit the network to the data set's pairs with Adam on shuffled minibatches, in float32.

    Deterministic: the split, the initial weights (Flax's default initialiser of
    :class:`~jaxverify.network.MLP`) and the shuffling come from ``jax.random`` keys split from
    ``settings.seed``; the same settings and data give bit-identical weights.

    Args:
        dataset: the expert's pairs (:func:`~jaxverify.training.expert.mpc_dataset`).
        settings: architecture and optimiser settings.
        init: start from this bias-free network (e.g. the paper's weights) instead of a random
            one; its widths and activation must match the settings. Its ``u_max`` is ignored.
        progress: called as ``progress(epoch, epochs)`` after each epoch.

    Raises:
        ShapeError: ``init``'s widths or sizes differ from the settings' or the data set's.
        SettingError: expert actions outside ``[-u_max, u_max]``, an empty data set, or an
            ``init`` with another activation or with biases.
    """
    states = np.asarray(dataset.states, np.float32)
    actions = np.asarray(dataset.actions, np.float32)
    (size, n), m = states.shape, actions.shape[1]
    u_max, activation = settings.u_max, settings.activation
    if u_max is not None and size and np.max(np.abs(dataset.actions)) > u_max * (1 + ACTION_TOL):
        raise SettingError(f"expected expert actions within [-{u_max}, {u_max}] (u_max), got "
                           f"max |u| = {np.max(np.abs(dataset.actions)):.6g}")
    k_split, k_init, k_shuffle = jax.random.split(jax.random.PRNGKey(settings.seed), 3)
    train_idx, val_idx = _split(size, settings.validation_fraction, k_split)
    weights = tuple(jnp.asarray(w, jnp.float32)
                    for w in _initial_weights(settings, init, n, m, k_init))
    xs, us = jnp.asarray(states[train_idx]), jnp.asarray(actions[train_idx])
    batch = min(settings.batch_size, len(train_idx))
    static = {"activation": activation, "u_max": u_max, "batch": batch,
              "learning_rate": settings.learning_rate}
    opt_state = optax.adam(settings.learning_rate).init(weights)
    initial = float(_jit_mse(weights, xs, us, activation, u_max))
    history = []
    for e in range(settings.epochs):
        weights, opt_state, value = _epoch(weights, opt_state, jax.random.fold_in(k_shuffle, e),
                                           xs, us, **static)
        history.append(float(value))
        if progress is not None:
            progress(e + 1, settings.epochs)
    validation = (float(_jit_mse(weights, jnp.asarray(states[val_idx]),
                                 jnp.asarray(actions[val_idx]), activation, u_max))
                  if len(val_idx) else None)
    return ImitationResult(
        network=network_from_weights(weights, activation=activation, u_max=u_max),
        train_mse=history[-1] if history else initial, validation_mse=validation,
        initial_mse=initial, history=tuple(history), train_size=len(train_idx),
        validation_size=len(val_idx), settings=settings,
    )
