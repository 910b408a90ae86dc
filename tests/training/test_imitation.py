"""Imitation of an expert (jaxverify.training.imitation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify import pendulum
from jaxverify.errors import SettingError, ShapeError
from jaxverify.network import forward, network_from_weights
from jaxverify.training import Dataset, lqr_dataset, lqr_saturated, sample_box
from jaxverify.training import ImitationSettings, imitate, imitation_mse
from tests.helpers import small_net

U_MAX = 0.7
FD_STEP = 1e-6
FD_TOL = 1e-6  # relative, central differences in float64
SMALL = {"widths": (8, 8), "epochs": 40, "batch_size": 32, "learning_rate": 1e-2, "seed": 0}


@pytest.fixture(scope="module")
def tiny():
    """200 saturated-LQR pairs: about a third of them saturated."""
    loop = pendulum()
    states = sample_box(0, [-0.5, -2.0], [0.5, 2.0], 200)
    return lqr_dataset(loop, lqr_saturated(loop, u_max=U_MAX), states)


def test_imitation_reduces_the_mse(tiny):
    calls = []
    result = imitate(tiny, ImitationSettings(**SMALL), progress=lambda e, t: calls.append(e))
    assert result.train_mse < 0.5 * result.initial_mse
    assert result.validation_mse < 0.5 * result.initial_mse
    assert len(result.history) == 40 and calls == list(range(1, 41))
    assert (result.train_size, result.validation_size) == (180, 20)
    net = result.network
    assert net.widths == (8, 8) and net.u_max == U_MAX and not net.has_bias
    assert net.weights[0].dtype == jnp.float32


def test_the_same_settings_give_bit_identical_weights(tiny):
    settings = ImitationSettings(**{**SMALL, "epochs": 5})
    a, b = imitate(tiny, settings), imitate(tiny, settings)
    for wa, wb in zip(a.network.weights, b.network.weights):
        np.testing.assert_array_equal(np.asarray(wa), np.asarray(wb))
    assert a.history == b.history
    c = imitate(tiny, ImitationSettings(**{**SMALL, "epochs": 5, "seed": 1}))
    assert not np.array_equal(np.asarray(a.network.weights[0]), np.asarray(c.network.weights[0]))


def test_init_network_is_the_starting_point(tiny):
    init = network_from_weights(small_net(np.random.default_rng(0), widths=(8, 8)))
    result = imitate(tiny, ImitationSettings(**{**SMALL, "epochs": 0}), init=init)
    for w, w0 in zip(result.network.weights, init.weights):
        np.testing.assert_array_equal(np.asarray(w), np.asarray(w0, np.float32))
    trained = imitate(tiny, ImitationSettings(**SMALL), init=init)
    assert trained.initial_mse == result.initial_mse
    assert trained.train_mse < 0.5 * trained.initial_mse


def test_init_with_other_widths_raises_naming_both(tiny):
    init = network_from_weights(small_net(np.random.default_rng(0), widths=(4, 3)))
    with pytest.raises(ShapeError, match=r"widths \(8, 8\).*got \(4, 3\)"):
        imitate(tiny, ImitationSettings(**SMALL), init=init)
    with pytest.raises(SettingError, match="activation 'tanh', got 'relu'"):
        imitate(tiny, ImitationSettings(**SMALL),
                init=network_from_weights(small_net(np.random.default_rng(0), widths=(8, 8)),
                                          activation="relu"))


def test_actions_beyond_u_max_are_refused(tiny):
    bad = Dataset(states=tiny.states, actions=2 * tiny.actions, infeasible=tiny.infeasible,
                  infeasible_states=tiny.infeasible_states)
    with pytest.raises(SettingError, match=r"within \[-0.7, 0.7\].*got max \|u\| = 1.4"):
        imitate(bad, ImitationSettings(**SMALL))


@pytest.mark.parametrize("kwargs, match", [
    ({"activation": "gelu"}, "activation in"), ({"widths": (8, 0)}, "positive integers"),
    ({"learning_rate": 0.0}, "learning_rate"), ({"validation_fraction": 1.0}, r"\[0, 1\)"),
    ({"u_max": -1.0}, "u_max > 0"),
])
def test_bad_settings_raise(kwargs, match):
    with pytest.raises(SettingError, match=match):
        ImitationSettings(**kwargs)


def _pairs(seed, count=64):
    """States, and actions of which a third sit at +u_max, a third at -u_max."""
    rng = np.random.default_rng(seed)
    states = rng.uniform(-1.0, 1.0, size=(count, 2))
    actions = rng.uniform(-U_MAX, U_MAX, size=(count, 1))
    actions[: count // 3] = U_MAX
    actions[count // 3 : 2 * count // 3] = -U_MAX
    return states, actions


def test_imitation_mse_is_the_saturated_mse_unless_saturated_on_the_wrong_side(x64):
    states, actions = _pairs(0)
    net = network_from_weights(small_net(np.random.default_rng(1), scale=3.0), u_max=U_MAX)
    p = np.asarray(forward(net, states, saturate=False))
    u_loop = np.clip(p, -U_MAX, U_MAX)
    per_pair = np.asarray(jax.vmap(lambda x, u: imitation_mse(
        net.weights, x[None], u[None], u_max=U_MAX))(jnp.asarray(states), jnp.asarray(actions)))
    saturated = (u_loop[:, 0] - actions[:, 0]) ** 2
    wrong = ((p[:, 0] > U_MAX) & (actions[:, 0] < U_MAX)) | ((p[:, 0] < -U_MAX)
                                                             & (actions[:, 0] > -U_MAX))
    assert wrong.any() and (~wrong).any()
    np.testing.assert_allclose(per_pair[~wrong], saturated[~wrong], atol=1e-12)
    assert np.all(per_pair[wrong] >= saturated[wrong])
    plain = float(imitation_mse(net.weights, states, actions, u_max=None))
    assert plain == pytest.approx(np.mean((p - actions) ** 2), rel=1e-12)


@pytest.mark.parametrize("u_max", [U_MAX, None])
def test_imitation_mse_gradient_matches_central_differences(x64, u_max):
    states, actions = _pairs(2)
    weights = [jnp.asarray(w) for w in small_net(np.random.default_rng(3), scale=2.0)]
    mse = jax.jit(imitation_mse, static_argnums=(3, 4))
    grad = jax.grad(imitation_mse)(weights, states, actions, "tanh", u_max)
    rng = np.random.default_rng(4)
    for _ in range(5):
        direction = [rng.normal(size=w.shape) for w in weights]

        def f(t, direction=direction):
            return float(mse([w + t * d for w, d in zip(weights, direction)],
                             states, actions, "tanh", u_max))

        fd = (f(FD_STEP) - f(-FD_STEP)) / (2 * FD_STEP)
        exact = sum(float(jnp.vdot(g, d)) for g, d in zip(grad, direction))
        assert exact == pytest.approx(fd, rel=FD_TOL, abs=FD_TOL)
    assert float(imitation_mse(weights, states, actions, "tanh", u_max)) == pytest.approx(f(0.0))
