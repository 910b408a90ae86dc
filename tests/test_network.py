import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify.errors import SettingError, ShapeError, WeightsError
from jaxverify.network import (
    MLP, forward, load_weights, network_from_flax, network_from_weights, network_to_flax,
    preactivations, save_weights,
)

EXACT = 1e-12


def random_net(seed, widths=(5, 4), n=2, m=1, activation="tanh", bias=False, u_max=None):
    rng = np.random.default_rng(seed)
    sizes = (n, *widths, m)
    weights = [rng.normal(size=(sizes[i + 1], sizes[i])) for i in range(len(sizes) - 1)]
    biases = [rng.normal(size=s) for s in sizes[1:]] if bias else None
    return network_from_weights(weights, biases, activation, u_max)


def numpy_forward(net, x):
    act = {"tanh": np.tanh, "relu": lambda p: np.maximum(p, 0), "leaky_relu": lambda p: np.where(p > 0, p, 0.01 * p)}[net.activation]
    m = np.asarray(x)
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        p = np.asarray(w) @ m + np.asarray(b)
        m = act(p) if i < len(net.weights) - 1 else p
    return m if net.u_max is None else np.clip(m, -net.u_max, net.u_max)


@pytest.mark.parametrize("activation", ["tanh", "relu", "leaky_relu"])
@pytest.mark.parametrize("bias", [False, True])
@pytest.mark.parametrize("widths", [(3,), (5, 4), (4, 3, 6)])
def test_forward_matches_numpy_and_flax(activation, bias, widths, x64):
    net = random_net(0, widths, activation=activation, bias=bias, u_max=0.5)
    x = np.random.default_rng(1).normal(size=2)
    np.testing.assert_allclose(forward(net, jnp.asarray(x)), numpy_forward(net, x), atol=EXACT)
    module, params = network_to_flax(net)
    np.testing.assert_allclose(module.apply(params, jnp.asarray(x)), numpy_forward(net, x), atol=EXACT)
    back = network_from_flax(module, params)
    for a, b in zip(back.weights, net.weights):
        np.testing.assert_array_equal(a, b)


def test_flax_init_is_bias_free_by_default(x64):
    module = MLP(features=(8, 8, 1))
    params = module.init(jax.random.PRNGKey(0), jnp.zeros(2))
    assert "bias" not in params["params"]["layer_1"]
    net = network_from_flax(module, params)
    assert net.widths == (8, 8) and not net.has_bias
    assert float(jnp.abs(forward(net, jnp.zeros(2))).max()) == 0.0


def test_preactivations_and_saturation(x64):
    net = random_net(3, (4, 4), u_max=0.1)
    x = jnp.asarray([0.5, -1.0])
    ps = preactivations(net, x)
    assert [p.shape for p in ps] == [(4,), (4,), (1,)]
    raw = float(ps[-1][0])
    assert float(forward(net, x)[0]) == pytest.approx(np.clip(raw, -0.1, 0.1))
    assert float(forward(net, x, saturate=False)[0]) == pytest.approx(raw)


@pytest.mark.parametrize("fmt", ["csv", "npz"])
@pytest.mark.parametrize("bias", [False, True])
def test_save_load_round_trip(tmp_path, fmt, bias, x64):
    net = random_net(4, (6, 5), bias=bias)
    target = tmp_path / ("net.npz" if fmt == "npz" else "net")
    save_weights(net, target)
    back = load_weights(target)
    for a, b in zip(back.weights + back.biases, net.weights + net.biases):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_paper_weights_load(paper_weights_dir, x64):
    net = load_weights(paper_weights_dir)
    assert net.widths == (32, 32) and net.n == 2 and net.m == 1 and not net.has_bias
    assert net.weights[0].dtype == jnp.float64


def test_shape_mismatch_is_named(tmp_path):
    np.savetxt(tmp_path / "W1.csv", np.ones((4, 2)), delimiter=",")
    np.savetxt(tmp_path / "W2.csv", np.ones((3, 5)), delimiter=",")
    with pytest.raises(ShapeError, match=r"expected W2 of shape \(3, 4\), got \(3, 5\)"):
        load_weights(tmp_path)


def test_nan_weights_and_missing_files(tmp_path):
    w = np.ones((2, 2))
    w[0, 1] = np.nan
    np.savetxt(tmp_path / "W1.csv", w, delimiter=",")
    with pytest.raises(WeightsError, match="W1.csv contains NaN"):
        load_weights(tmp_path)
    with pytest.raises(WeightsError, match="--weights"):
        load_weights(tmp_path / "absent")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(WeightsError, match="no weight matrices"):
        load_weights(empty)
    with pytest.raises(WeightsError, match="NaN"):
        network_from_weights([np.array([[np.inf, 1.0]])])


def test_bad_settings():
    with pytest.raises(SettingError, match="unknown activation"):
        network_from_weights([np.ones((1, 2))], activation="swish")
    with pytest.raises(SettingError, match="u_max"):
        network_from_weights([np.ones((1, 2))], u_max=-1.0)


def test_network_is_a_pytree_for_grad(x64):
    net = random_net(5, (3,))
    x = jnp.asarray([0.2, 0.1])
    grads = jax.grad(lambda nt: forward(nt, x)[0])(net)
    assert grads.weights[0].shape == (3, 2)
    assert np.all(np.isfinite(np.asarray(grads.weights[0])))


def test_flax_and_optax_are_imported_only_when_used():
    """``import jaxverify.cli`` (every command's start) loads neither: flax is 0.16-0.22 s and
    optax 0.07-0.09 s of it, and only the Flax model, the training and the falsifier need
    them. ``jaxverify.MLP`` is still the Flax model, made on first use."""
    import os
    import pickle
    import subprocess
    import sys
    from pathlib import Path

    import jaxverify
    import jaxverify.network

    root = Path(__file__).resolve().parent.parent
    code = ("import sys, jaxverify.cli; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'flax', 'optax'}))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env, cwd=root)
    assert out.stdout.strip() == "[]"
    assert jaxverify.MLP is jaxverify.network.MLP and jaxverify.MLP.__qualname__ == "MLP"
    assert pickle.loads(pickle.dumps(jaxverify.MLP)) is jaxverify.MLP
    with pytest.raises(AttributeError, match="no attribute 'MLPP'"):
        jaxverify.MLPP
