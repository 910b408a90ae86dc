"""Small stabilising networks for the certificate tests (fast solves: a few neurons).

``lqr_net``: a 2-4-4-1 tanh network with random hidden layers and the output layer fitted so
that its linearisation at 0 is the discrete LQR gain of the linearised pendulum
(``W3 W2 W1 = -K``, since ``tanh'(0) = 1``); near 0 the loop is then the LQR loop.
"""

import jax
import numpy as np
import pytest
import scipy.linalg

from jaxverify.network import network_from_weights
from jaxverify.systems import pendulum

LQR_Q = np.diag([1.0, 0.1])
LQR_R = np.array([[1.0]])


def lqr_gain(loop) -> np.ndarray:
    A = np.asarray(loop.plant.A_Gamma, np.float64)
    B = np.asarray(loop.plant.B_Gamma, np.float64)
    X = scipy.linalg.solve_discrete_are(A, B, LQR_Q, LQR_R)
    return np.linalg.solve(LQR_R + B.T @ X @ B, B.T @ X @ A)


def lqr_weights(seed: int = 0, widths=(4, 4), n: int = 2) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    sizes = (n, *widths)
    hidden = [rng.normal(size=(sizes[i + 1], sizes[i])) / np.sqrt(sizes[i])
              for i in range(len(widths))]
    lin = hidden[0]
    for W in hidden[1:]:
        lin = W @ lin
    K = lqr_gain(pendulum())
    W_out = -K @ np.linalg.pinv(lin)  # W_out @ lin = -K (lin has full column rank)
    assert np.allclose(W_out @ lin, -K)
    return hidden + [W_out]


@pytest.fixture
def lqr_net():
    with jax.enable_x64(True):
        yield network_from_weights(lqr_weights(), u_max=None)


@pytest.fixture
def lqr_net_sat():
    with jax.enable_x64(True):
        yield network_from_weights(lqr_weights(), u_max=0.7)
