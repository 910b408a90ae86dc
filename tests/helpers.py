"""Helpers shared by the tests (imported as ``tests.helpers``; fixtures stay in conftest.py).

``small_net``, ``spd``, ``random_variables``: random bias-free weights and decision variables
for the LMI identity tests. ``run_cli``: one ``jaxverify`` command in-process. ``script_env``:
the environment of an example run as a subprocess.

``lqr_weights``: a 2-4-4-1 tanh network with random hidden layers and the output layer fitted so
that its linearisation at 0 is the discrete LQR gain of the linearised pendulum
(``W3 W2 W1 = -K``, since ``tanh'(0) = 1``); near 0 the loop is then the LQR loop.
"""

import os
from pathlib import Path

import numpy as np
import scipy.linalg

from jaxverify import pendulum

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


def small_net(rng, widths=(4, 3), n=2, m=1, scale=1.2) -> list[np.ndarray]:
    """Random weights ``n -> widths -> m``, scaled by ``scale / sqrt(fan-in)``."""
    sizes = (n, *widths, m)
    return [rng.normal(size=(sizes[i + 1], sizes[i])) * scale / np.sqrt(sizes[i])
            for i in range(len(sizes) - 1)]


def spd(rng, k, scale=1.0) -> np.ndarray:
    """A random symmetric positive-definite ``k x k`` matrix (eigenvalues >= 0.1 scale)."""
    A = rng.normal(size=(k, k))
    return scale * (A @ A.T / k + 0.1 * np.eye(k))


def random_variables(rng, shapes) -> dict[str, np.ndarray]:
    """A random value of each decision variable of a ``name -> (shape, kind)`` table: positive
    definite, positive, or normal entries."""
    d = {}
    for name, (shape, kind) in shapes.items():
        if kind == "pd":
            d[name] = spd(rng, shape[0])
        elif kind in ("nonneg", "pos"):
            d[name] = rng.uniform(0.1, 2.0, size=shape)
        else:
            d[name] = rng.normal(size=shape)
    return d


def random_instance(structure, shapes, seed: int = 0):
    """The pendulum loop, a random small network, its ``structure`` and random decision
    variables of ``shapes(struct)``: ``(loop, weights, struct, d)``."""
    rng = np.random.default_rng(seed)
    loop = pendulum()
    weights = small_net(rng)
    struct = structure.from_loop(loop, weights)
    return loop, weights, struct, random_variables(rng, shapes(struct))


def run_cli(capsys, command, *argv) -> tuple[int, str, str]:
    """``jaxverify COMMAND ARGV..`` in-process: ``(exit code, stdout, stderr)``."""
    from jaxverify.cli import main

    code = main([command, *argv])
    out = capsys.readouterr()
    return code, out.out, out.err


def script_env() -> dict:
    """The environment for a script of this repository run as a subprocess (an example): this
    checkout first on ``PYTHONPATH``, and JAX's persistent compilation cache in the tests'
    directory (conftest's ``JAXVERIFY_CACHE_DIR``), so that what one example or CLI test
    compiled the next loads instead of compiling it again (the scripts' results do not
    change: the cache holds XLA's executables of the same programs)."""
    from jaxverify.cli import CACHE_ENV

    root = str(Path(__file__).resolve().parent.parent)
    path = [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
    if os.environ.get(CACHE_ENV):
        env.update(JAX_COMPILATION_CACHE_DIR=os.environ[CACHE_ENV],
                   JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    return env
