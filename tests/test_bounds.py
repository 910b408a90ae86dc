"""Tests of jaxverify.bounds: IBP soundness, local sectors (Lemma 1), radius rule, transforms."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxverify.activations import ACTIVATIONS, get_activation, saturation
from jaxverify.bounds import Interval, NetworkSectors, ibp, local_sector, network_sectors
from jaxverify.errors import SettingError, ShapeError
from jaxverify.network import load_weights, network_from_weights, preactivations

SOUND_TOL = 1e-9  # relative slack for float64 soundness checks
TIGHT_TOL = 1e-3  # how close a sampled secant must come to rho
EXACT_TOL = 1e-12
N_SAMPLES = 512
PROFILE = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NET_PROFILE = settings(PROFILE, max_examples=15)  # each new network shape costs XLA compiles
ACTIVATION_NAMES = sorted(ACTIVATIONS)
WIDTHS = (1, 3, 8)


@pytest.fixture(autouse=True, scope="module")
def float64_module():
    """Float64 for the whole module (module scope, so that hypothesis tests can use it)."""
    with jax.enable_x64(True):
        yield


def random_net(seed, activation, use_bias, u_max=None):
    """1-3 hidden layers, widths from WIDTHS (1 to 8; few sizes keep XLA compiles down)."""
    rng = np.random.default_rng(seed)
    depth = int(rng.integers(1, 4))
    sizes = [int(rng.integers(1, 4))] + [int(rng.choice(WIDTHS)) for _ in range(depth)]
    sizes.append(int(rng.integers(1, 3)))
    weights = [rng.normal(size=(o, i)) * 1.5 / np.sqrt(i) for i, o in zip(sizes, sizes[1:])]
    biases = [rng.normal(size=o) * 0.5 for o in sizes[1:]] if use_bias else None
    return network_from_weights(weights, biases, activation, u_max), rng


def random_box(rng, dim):
    centre = rng.uniform(-2, 2, size=dim)
    radius = rng.uniform(0, 2, size=dim) * (rng.uniform() > 0.1)  # sometimes degenerate
    return Interval.from_centre_radius(jnp.asarray(centre), jnp.asarray(radius))


def box_points(rng, box, n=N_SAMPLES):
    """The box's corners and centre, then uniform samples: ``n`` points in all."""
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    corners = np.array(np.meshgrid(*zip(lo, hi), indexing="ij")).reshape(lo.size, -1).T
    inner = rng.uniform(lo, hi, size=(n - len(corners) - 1, lo.size))
    return jnp.asarray(np.concatenate([corners, [(lo + hi) / 2], inner]))


def assert_inside(intervals, points):
    for i, (box, p) in enumerate(zip(intervals, points)):
        lo, hi, p = np.asarray(box.lower), np.asarray(box.upper), np.asarray(p)
        tol = SOUND_TOL * (1 + max(np.max(np.abs(lo)), np.max(np.abs(hi))))
        assert np.all((p >= lo - tol) & (p <= hi + tol)), f"layer {i + 1}: a sample escapes"


NUMPY_ACTIVATIONS = {  # an independent reference for the manual propagation
    "tanh": np.tanh,
    "relu": lambda p: np.maximum(p, 0.0),
    "leaky_relu": lambda p: np.where(p > 0, p, 0.01 * p),
}


net_cases = dict(seed=st.integers(0, 2**32 - 1), use_bias=st.booleans())


@NET_PROFILE
@given(**net_cases)
def test_ibp_state_box_is_sound(seed, use_bias):
    base, rng = random_net(seed, "tanh", use_bias)
    box = random_box(rng, base.n)
    points = box_points(rng, box)
    for activation in ACTIVATION_NAMES:  # same shapes: cheap to repeat per activation
        net = dataclasses.replace(base, activation=activation)
        intervals = ibp(net, box)
        assert len(intervals) == len(net.weights)
        assert_inside(intervals, preactivations(net, points))
        for sound, paper in zip(intervals, ibp(net, box, radius_rule="paper")):  # |W r| <= |W| r
            assert_inside([sound], [np.stack([paper.lower, paper.upper])])


@NET_PROFILE
@given(**net_cases)
def test_ibp_preactivation_box_is_sound(seed, use_bias):
    base, rng = random_net(seed, "tanh", use_bias)
    box = random_box(rng, base.weights[0].shape[0])
    samples = np.asarray(box_points(rng, box))
    for activation in ACTIVATION_NAMES:
        net = dataclasses.replace(base, activation=activation)
        intervals = ibp(net, box, start="preactivation")
        assert intervals[0] is box
        act, p = NUMPY_ACTIVATIONS[activation], samples
        points = [p]
        for w, b in zip(net.weights[1:], net.biases[1:]):
            p = act(p) @ np.asarray(w).T + np.asarray(b)
            points.append(p)
        assert_inside(intervals, points)


def sector_residual(act, p, c, rho, sigma):
    dp, dm = p - c, act.fn(p) - act.fn(c)
    return (dm - rho * dp) * (sigma * dp - dm), dp


@PROFILE
@given(
    name=st.sampled_from(ACTIVATION_NAMES + ["sat"]),
    seed=st.integers(0, 2**32 - 1),
    u_max=st.floats(0.1, 2.0),
)
def test_local_sector_satisfies_lemma1(name, seed, u_max):
    rng = np.random.default_rng(seed)
    act = saturation(u_max) if name == "sat" else get_activation(name)
    box = random_box(rng, 6)
    lo, hi = np.asarray(box.lower), np.asarray(box.upper)
    centre = jnp.asarray(lo + rng.uniform(size=6) * (hi - lo))
    at_end = rng.uniform(size=6)  # sometimes the centre is an end of the interval
    centre = jnp.where(at_end < 0.1, box.lower, jnp.where(at_end > 0.9, box.upper, centre))
    rho, sigma = local_sector(act, box, centre)
    assert bool(jnp.all(rho <= sigma + EXACT_TOL))
    p = jnp.concatenate([box_points(rng, box)[:N_SAMPLES], box.lower[None], box.upper[None]])
    residual, dp = sector_residual(act, p, centre, rho, sigma)
    assert bool(jnp.all(residual >= -SOUND_TOL * (1 + dp**2)))


@pytest.mark.parametrize("d", [1e-3, 0.35, 1.0, 3.0])
def test_tanh_at_zero_is_exact(d):
    rho, sigma = local_sector("tanh", Interval.from_centre_radius(0.0, d), 0.0)
    assert abs(float(rho) - np.tanh(d) / d) < EXACT_TOL
    assert float(sigma) == 1.0


@pytest.mark.parametrize(
    "name, lower, upper, centre, expected",
    [
        ("relu", -2.0, 2.0, 0.0, (0.0, 1.0)),
        ("relu", 1.0, 3.0, 2.0, (1.0, 1.0)),
        ("relu", -3.0, -1.0, -2.0, (0.0, 0.0)),
        ("relu", -1.0, 3.0, 1.0, (0.5, 1.0)),
        ("leaky_relu", -2.0, 2.0, 0.0, (0.01, 1.0)),
    ],
)
def test_relu_cases(name, lower, upper, centre, expected):
    rho, sigma = local_sector(name, Interval(jnp.array(lower), jnp.array(upper)), centre)
    np.testing.assert_allclose([float(rho), float(sigma)], expected, atol=EXACT_TOL)


@pytest.mark.parametrize("u_max, u_bar", [(0.7, 1.4), (0.7, 10.0), (1.0, 1.0), (1.0, 0.5)])
def test_saturation_sector(u_max, u_bar):
    rho, sigma = local_sector(saturation(u_max), Interval.from_centre_radius(0.0, u_bar), 0.0)
    assert abs(float(rho) - min(1.0, u_max / u_bar)) < EXACT_TOL
    assert float(sigma) == 1.0


@PROFILE
@given(
    name=st.sampled_from(ACTIVATION_NAMES + ["sat"]),
    lower=st.floats(-4, 3),
    width=st.floats(0.1, 4),
    t=st.floats(0.05, 0.95),
)
def test_rho_is_attained(name, lower, width, t):
    act = saturation(0.8) if name == "sat" else get_activation(name)
    upper, centre = lower + width, lower + t * width
    rho, _ = local_sector(act, Interval(jnp.array(lower), jnp.array(upper)), centre)
    grid = np.linspace(lower, upper, 20001)
    values, at_centre = np.asarray(act.fn(jnp.asarray(grid))), float(act.fn(centre))
    off = np.abs(grid - centre) > 1e-9
    smallest = np.min((values[off] - at_centre) / (grid[off] - centre))
    assert smallest >= float(rho) - SOUND_TOL
    assert smallest - float(rho) < TIGHT_TOL


def mixed_sign_net():
    return network_from_weights([np.eye(2), np.array([[1.0, -1.0]])], activation="tanh")


def test_radius_rule_paper_is_unsound():
    rng = np.random.default_rng(0)
    w, r = rng.normal(size=(5, 4)), rng.uniform(0, 1, size=4)
    assert np.all(np.abs(w) @ r >= np.abs(w @ r) - EXACT_TOL)
    net, d = mixed_sign_net(), 0.5
    box = Interval.from_centre_radius(jnp.zeros(2), d)
    sound = ibp(net, box, start="preactivation")
    paper = ibp(net, box, start="preactivation", radius_rule="paper")
    assert float(paper[-1].upper[0]) < float(sound[-1].upper[0])
    escapee = preactivations(net, jnp.array([d, -d]))[-1]  # p1 = (d, -d) is in the box
    assert bool(sound[-1].contains(escapee, EXACT_TOL))
    assert not bool(paper[-1].contains(escapee, EXACT_TOL))


def test_network_sectors_with_saturation():
    net = network_from_weights(
        [np.array([[1.0, 0.5], [-0.3, 2.0]]), np.array([[2.0, 1.0]])], u_max=0.7
    )
    box = Interval.from_centre_radius(jnp.zeros(2), 0.4)
    result = network_sectors(net, box)
    assert isinstance(result, NetworkSectors)
    u_bar = float(result.intervals[-1].upper[0])
    assert u_bar > 0.7
    np.testing.assert_allclose(result.output_rho, [0.7 / u_bar], atol=EXACT_TOL)
    np.testing.assert_allclose(result.output_sigma, [1.0])
    assert result.rho.shape == (2,) and result.rho_all.shape == (3,)
    np.testing.assert_array_equal(result.sigma, [1.0, 1.0])  # tanh around 0
    no_sat = network_sectors(network_from_weights(net.weights), box)
    assert no_sat.output_rho is None and no_sat.rho_all.shape == (2,)


def test_jit_vmap_grad():
    net, rng = random_net(3, "tanh", True, u_max=0.5)
    boxes = [random_box(rng, net.n) for _ in range(4)]
    lo = jnp.minimum(jnp.stack([b.lower for b in boxes]), 0.0)  # contain the equilibrium
    hi = jnp.maximum(jnp.stack([b.upper for b in boxes]), 0.0)  # x* = 0

    def rho_of(lower, upper):
        return network_sectors(net, Interval(lower, upper)).rho_all

    eager = jnp.stack([rho_of(a, b) for a, b in zip(lo, hi)])
    np.testing.assert_allclose(jax.jit(jax.vmap(rho_of))(lo, hi), eager, rtol=1e-12)
    as_pytree = jax.jit(lambda box: network_sectors(net, box))(Interval(lo[1], hi[1]))
    assert isinstance(as_pytree, NetworkSectors)  # Interval in, NetworkSectors out of jit
    np.testing.assert_allclose(as_pytree.rho_all, eager[1], rtol=1e-12)
    batched = ibp(net, Interval(lo, hi))  # leading axes are batch axes too
    np.testing.assert_allclose(batched[-1].upper[2], ibp(net, Interval(lo[2], hi[2]))[-1].upper)

    a1 = net.weights[0].shape[0]
    zeros = [jnp.zeros(w.shape[0]) for w in net.weights]

    def total_rho(delta):
        box = Interval.from_centre_radius(jnp.zeros(a1), delta * jnp.ones(a1))
        return jnp.sum(network_sectors(net, box, start="preactivation", centre=zeros).rho)

    grad = jax.jit(jax.grad(total_rho))
    for delta in (0.0, 0.35, 2.0):  # 0.0: every p equals its centre (the double-where case)
        assert np.isfinite(float(grad(delta))), delta
    assert float(grad(0.35)) < 0  # a larger box gives a smaller sector lower bound


def test_validation_errors():
    net = mixed_sign_net()
    state_shape = r"expected the state interval of shape \(2,\), got \(3,\)"
    with pytest.raises(ShapeError, match=state_shape):
        ibp(net, Interval(jnp.zeros(3), jnp.ones(3)))
    with pytest.raises(ShapeError, match=r"pre-activation interval p1 of shape \(2,\)"):
        ibp(net, Interval(jnp.zeros(1), jnp.ones(1)), start="preactivation")
    with pytest.raises(SettingError, match="start"):
        ibp(net, Interval(jnp.zeros(2), jnp.ones(2)), start="input")
    with pytest.raises(SettingError, match="radius_rule"):
        ibp(net, Interval(jnp.zeros(2), jnp.ones(2)), radius_rule="loose")
    with pytest.raises(SettingError, match="lower <= upper"):
        Interval(jnp.ones(2), jnp.zeros(2))
    with pytest.raises(ShapeError, match="expected upper of shape"):
        Interval(jnp.zeros(2), jnp.zeros(3))
    with pytest.raises(SettingError, match="centre inside the interval"):
        local_sector("tanh", Interval(jnp.ones(2), 2 * jnp.ones(2)), 0.0)
    with pytest.raises(SettingError, match="unknown activation"):
        local_sector("swish", Interval(jnp.zeros(2), jnp.ones(2)), 0.0)


def test_interval_basics():
    box = Interval.from_centre_radius(jnp.array([1.0, -1.0]), jnp.array([0.5, 2.0]))
    np.testing.assert_allclose(box.centre, [1.0, -1.0])
    np.testing.assert_allclose(box.radius, [0.5, 2.0])
    points = jnp.array([[1.2, 0.0], [1.6, 0.0], [1.5, -3.0]])
    np.testing.assert_array_equal(box.contains(points), [True, False, True])
    assert bool(box.contains(jnp.array([1.5 + 1e-3, 0.0]), tol=1e-2))


def test_paper_network_preactivation_box(paper_weights_dir):
    net = load_weights(paper_weights_dir)  # conftest skips, with the reason, when absent
    a1 = net.weights[0].shape[0]
    box = Interval.from_centre_radius(jnp.zeros(a1), 0.35 * jnp.ones(a1))
    result = network_sectors(net, box, start="preactivation")
    assert len(result.intervals) == len(net.weights)
    for interval in result.intervals:
        assert bool(jnp.all(jnp.isfinite(interval.lower) & jnp.isfinite(interval.upper)))
    assert bool(jnp.all((result.rho > 0) & (result.rho <= result.sigma)))
    np.testing.assert_array_equal(result.sigma, np.ones(result.sigma.shape))
