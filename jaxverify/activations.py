"""One table of facts about each scalar activation function.

Every activation here satisfies ``s(0) = 0`` (the paper's (ela)) and belongs to one of two
shapes, which decide how its local sector is computed in :mod:`jaxverify.bounds`:

* ``"bell"``: the derivative is even and non-increasing in ``|p|`` (tanh, sigmoid shifted to
  pass through 0, saturation). The secant slope through a centre ``c`` is unimodal on each
  side of ``c``, so its minimum over ``[l, u]`` is at ``l``, ``u`` or ``c`` itself, and its
  maximum is at most the largest derivative on ``[l, u]``, attained at the point of
  ``[l, u]`` nearest to 0.
* ``"convex"``: convex and piecewise linear (relu, leaky relu). The secant slope through
  ``c`` is non-decreasing in ``p``, so it is smallest at ``l`` and largest at ``u``.

All activations are monotone non-decreasing, so interval propagation maps endpoints to
endpoints.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax.numpy as jnp

from jaxverify.errors import SettingError

LEAKY_RELU_SLOPE = 0.01


@dataclasses.dataclass(frozen=True)
class Activation:
    """Facts about one activation.

    Attributes:
        name: the name used in configurations and files.
        fn: the function, elementwise on arrays.
        derivative: its derivative (a one-sided value at kinks).
        shape: ``"bell"`` or ``"convex"`` (see the module docstring).
    """

    name: str
    fn: Callable
    derivative: Callable
    shape: str


def _tanh_derivative(p):
    return 1.0 - jnp.tanh(p) ** 2


def _relu_derivative(p):
    return jnp.where(p > 0, 1.0, 0.0)


def _leaky_relu(p):
    return jnp.where(p > 0, p, LEAKY_RELU_SLOPE * p)


def _leaky_relu_derivative(p):
    return jnp.where(p > 0, 1.0, LEAKY_RELU_SLOPE)


ACTIVATIONS: dict[str, Activation] = {
    "tanh": Activation("tanh", jnp.tanh, _tanh_derivative, "bell"),
    "relu": Activation("relu", lambda p: jnp.maximum(p, 0.0), _relu_derivative, "convex"),
    "leaky_relu": Activation("leaky_relu", _leaky_relu, _leaky_relu_derivative, "convex"),
}


def saturation(u_max: float) -> Activation:
    """The input saturation ``sat(p) = clip(p, -u_max, u_max)`` as a bell-shaped activation."""
    return Activation(
        f"sat({u_max:g})",
        lambda p: jnp.clip(p, -u_max, u_max),
        lambda p: jnp.where(jnp.abs(p) <= u_max, 1.0, 0.0),
        "bell",
    )


def get_activation(name: str) -> Activation:
    """Look an activation up by name; raise a :class:`SettingError` listing the known ones."""
    try:
        return ACTIVATIONS[name]
    except KeyError:
        known = ", ".join(sorted(ACTIVATIONS))
        raise SettingError(f"unknown activation {name!r}; expected one of: {known}") from None
