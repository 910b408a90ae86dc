"""CROWN-style bounds over the region polytope: sound by sampling (hypothesis), exact LPs,
never wider than IBP, and tighter where the first layer is not degenerate."""

from __future__ import annotations

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxverify.activations import ACTIVATIONS, get_activation
from jaxverify.bounds import (
    MAX_SUBSETS, Interval, crown, crown_jit, ibp, linear_relaxation, network_sectors,
    output_linear_bounds, output_linear_bounds_jit, polytope_max,
)
from jaxverify.certificates.problem import network_model, resolve_bounds
from jaxverify.errors import SettingError
from jaxverify.network import network_from_weights, preactivations

SOUND_TOL = 1e-9
PROFILE = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
NET_PROFILE = settings(PROFILE, max_examples=12)  # each network shape costs XLA compiles
ACTIVATION_NAMES = sorted(ACTIVATIONS)
relax = jax.jit(linear_relaxation, static_argnums=0)  # one compile per activation


@pytest.fixture(autouse=True, scope="module")
def float64_module():
    with jax.enable_x64(True):
        yield


def random_net(seed, activation, n=2, widths=(6, 6)):
    rng = np.random.default_rng(seed)
    sizes = [n, *widths, 1]
    weights = [rng.normal(size=(o, i)) * 1.5 / np.sqrt(i) for i, o in zip(sizes, sizes[1:])]
    return network_from_weights(weights, activation=activation), rng


def polytope_points(rng, W1, p_bar, count=4000):
    """Points of ``|W1 x| <= p_bar``: uniform in its bounding box (from polytope_max), kept
    if inside, plus the vertices of 2-D polytopes (where linear functions peak)."""
    n = W1.shape[1]
    eye = np.eye(n)
    hi = np.asarray(polytope_max(eye, W1, p_bar))
    lo = -np.asarray(polytope_max(-eye, W1, p_bar))
    x = rng.uniform(lo, hi, size=(count, n))
    pts = [x[np.all(np.abs(x @ W1.T) <= p_bar, axis=1)]]
    if n == 2:  # vertices: intersections of two constraint lines that satisfy all others
        rows = np.vstack([W1, -W1])
        b = np.concatenate([p_bar, p_bar])
        for i in range(len(rows)):
            for j in range(i + 1, len(rows)):
                A = rows[[i, j]]
                if abs(np.linalg.det(A)) < 1e-9:
                    continue
                v = np.linalg.solve(A, b[[i, j]])
                if np.all(rows @ v <= b + 1e-9):
                    pts.append(v[None])
    return np.concatenate(pts)


@PROFILE
@given(name=st.sampled_from(ACTIVATION_NAMES), lower=st.floats(-6, 6),
       width=st.floats(0, 8), seed=st.integers(0, 2**32 - 1))
def test_linear_relaxation_is_sound_and_tight(name, lower, width, seed):
    act = get_activation(name)
    box = Interval(jnp.array([lower]), jnp.array([lower + width]))
    s, b_lo, b_hi = (np.asarray(v)[0] for v in relax(act, box))
    rng = np.random.default_rng(seed)
    p = np.concatenate([[lower, lower + width, np.clip(0.0, lower, lower + width)],
                        rng.uniform(lower, lower + width, 2000)])
    g = np.asarray(act.fn(jnp.asarray(p))) - s * p
    assert np.all(g >= b_lo - SOUND_TOL) and np.all(g <= b_hi + SOUND_TOL)
    # the offsets are attained (exact min / max of phi - s p), up to the sampling's resolution
    dense = np.linspace(lower, lower + width, 20001)
    gd = np.asarray(act.fn(jnp.asarray(dense))) - s * dense
    resolution = 2.0 * width / 20000 + 1e-12
    assert b_hi - gd.max() <= resolution and gd.min() - b_lo <= resolution


@PROFILE
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([2, 3]), rows=st.sampled_from([4, 7]))
def test_polytope_max_is_the_lp_value(seed, n, rows):
    rng = np.random.default_rng(seed)
    W1 = rng.normal(size=(rows, n))
    p_bar = rng.uniform(0.1, 2.0, rows)
    C = rng.normal(size=(3, n))
    got = np.asarray(polytope_max(C, W1, p_bar))
    x = cp.Variable(n)
    for r in range(3):
        lp = cp.Problem(cp.Maximize(C[r] @ x), [cp.abs(W1 @ x) <= p_bar])
        lp.solve(solver=cp.CLARABEL)
        assert got[r] >= lp.value - 1e-7 * (1 + abs(lp.value))  # an upper bound ...
        assert got[r] <= lp.value + 1e-6 * (1 + abs(lp.value))  # ... and the optimum


def test_a_first_layer_narrower_than_the_state_bounds_over_the_strip():
    """One first-layer neuron for two states: the region is the strip ``|w x| <= p_bar``, no
    direction but ``w``'s is bounded (polytope_max: inf), and crown falls back to the box
    bound, which contains sampled pre-activations (it raised on an empty min before)."""
    W1 = np.array([[-0.08, -0.015]])
    assert np.all(np.isinf(np.asarray(polytope_max(np.eye(2), W1, np.array([0.3])))))
    net = network_from_weights([W1, np.array([[2.0], [-1.0]]), np.array([[1.5, 0.5]])])
    boxes = crown(net, np.array([0.3]))
    rng = np.random.default_rng(0)
    x = rng.uniform(-40.0, 40.0, size=(20000, 2))
    x = x[np.abs(x @ W1.T)[:, 0] <= 0.3]
    for box, p in zip(boxes, preactivations(net, jnp.asarray(x))):
        p = np.asarray(p)
        assert np.all(p >= np.asarray(box.lower) - SOUND_TOL)
        assert np.all(p <= np.asarray(box.upper) + SOUND_TOL)
    assert float(boxes[0].upper[0]) == pytest.approx(0.3)


@NET_PROFILE
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(ACTIVATION_NAMES),
       n=st.sampled_from([2, 3]), shared=st.booleans())
def test_crown_contains_sampled_preactivations_and_is_inside_ibp(seed, name, n, shared):
    net, rng = random_net(seed, name, n=n)
    a1 = net.widths[0]
    p_bar = np.full(a1, rng.uniform(0.2, 2.0)) if shared else rng.uniform(0.2, 2.0, a1)
    W1 = np.asarray(net.weights[0])
    for domain in ("polytope", "box"):
        boxes = crown_jit(net, p_bar, domain=domain)
        x = polytope_points(rng, W1, p_bar)
        for k, (box, p) in enumerate(zip(boxes, preactivations(net, jnp.asarray(x)))):
            lo, hi, p = np.asarray(box.lower), np.asarray(box.upper), np.asarray(p)
            tol = SOUND_TOL * (1 + np.max(np.abs(np.concatenate([lo, hi]))))
            assert np.all(p >= lo - tol) and np.all(p <= hi + tol), f"{domain} layer {k + 1}"
        ref = ibp(net, Interval(-jnp.asarray(p_bar), jnp.asarray(p_bar)), start="preactivation")
        for box, r in zip(boxes, ref):
            assert np.all(np.asarray(box.lower) >= np.asarray(r.lower) - 1e-12)
            assert np.all(np.asarray(box.upper) <= np.asarray(r.upper) + 1e-12)


def test_crown_is_tighter_than_ibp_on_a_generic_first_layer():
    """A 2-16-16-1 tanh net with random W1 (rank 2, rows in all directions): the polytope
    keeps what IBP's 16-dimensional box loses."""
    net, _ = random_net(0, "tanh", widths=(16, 16))
    p_bar = np.ones(16)
    boxes = crown(net, p_bar)
    ref = ibp(net, Interval(-jnp.ones(16), jnp.ones(16)), start="preactivation")
    ratios = [float(np.mean(np.asarray(b.upper - b.lower) / np.asarray(r.upper - r.lower)))
              for b, r in zip(boxes, ref)]
    assert ratios[-1] < 0.5 and ratios[1] < 0.5, ratios


def test_crown_gradient_is_finite():
    net, _ = random_net(1, "tanh")

    def width(weights):
        boxes = crown(network_from_weights(weights, activation="tanh"), 0.7)
        return sum(jnp.sum(b.upper - b.lower) for b in boxes)

    grads = jax.jit(jax.grad(width))(tuple(net.weights))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    assert any(np.any(np.asarray(g) != 0) for g in grads)


def test_polytope_max_refuses_too_many_subsets():
    W1 = np.ones((60, 4))  # C(60, 4) = 487635 subsets
    assert 487635 > MAX_SUBSETS
    with pytest.raises(SettingError, match="subsets"):
        polytope_max(np.eye(4), W1, np.ones(60))


def test_network_sectors_crown_needs_a_symmetric_preactivation_box():
    net, _ = random_net(2, "tanh")
    with pytest.raises(SettingError, match="asymmetric"):
        network_sectors(net, Interval(-jnp.ones(6), 2 * jnp.ones(6)), start="preactivation",
                        bounds="crown")
    with pytest.raises(SettingError, match="start='preactivation'"):
        network_sectors(net, Interval(-jnp.ones(2), jnp.ones(2)), bounds="crown")
    with pytest.raises(SettingError, match="bounds"):
        network_sectors(net, Interval(-jnp.ones(2), jnp.ones(2)), bounds="alpha")


def test_bounds_default_and_paper_profile():
    assert resolve_bounds(None, "sound") == "crown"
    assert resolve_bounds(None, "paper") == "ibp"
    with pytest.raises(SettingError, match="paper"):
        resolve_bounds("crown", "paper")
    net, _ = random_net(3, "tanh")
    net = network_from_weights(net.weights, activation="tanh", u_max=0.5)
    sound = network_model(net, delta_rho=0.8, delta_sigma=None, profile="sound")
    plain = network_model(net, delta_rho=0.8, delta_sigma=None, profile="sound", bounds="ibp")
    assert sound.info["bounds"] == "crown" and plain.info["bounds"] == "ibp"
    assert np.all(np.asarray(sound.rho) >= np.asarray(plain.rho) - 1e-12)  # tighter sectors


@NET_PROFILE
@given(seed=st.integers(0, 2**32 - 1), name=st.sampled_from(ACTIVATION_NAMES),
       shared=st.booleans())
def test_output_lines_contain_sampled_outputs(seed, name, shared):
    """a_lower x + b_lower <= f(x) <= a_upper x + b_upper at sampled points of the region
    polytope (vertices included)."""
    net, rng = random_net(seed, name)
    W1 = np.asarray(net.weights[0])
    p_bar = np.full(W1.shape[0], rng.uniform(0.2, 2.0)) if shared else rng.uniform(0.2, 2.0, W1.shape[0])
    a_lo, b_lo, a_hi, b_hi = (np.asarray(t) for t in output_linear_bounds_jit(net, jnp.asarray(p_bar)))
    x = polytope_points(rng, W1, p_bar)
    f = np.asarray(preactivations(net, jnp.asarray(x))[-1])
    assert np.all(f >= x @ a_lo.T + b_lo - SOUND_TOL)
    assert np.all(f <= x @ a_hi.T + b_hi + SOUND_TOL)


def test_output_lines_of_a_linear_first_layer_are_exact():
    """One hidden layer of a network that acts linearly (tiny region): the lines are the
    network's linearisation, offsets ~ 0."""
    net, _ = random_net(4, "tanh", widths=(5,))
    a_lo, b_lo, a_hi, b_hi = (np.asarray(t) for t in output_linear_bounds(net, 1e-6))
    W = [np.asarray(w) for w in net.weights]
    lin = W[1] @ W[0]
    np.testing.assert_allclose(a_lo, lin, rtol=1e-6)
    np.testing.assert_allclose(a_hi, lin, rtol=1e-6)
    assert np.all(np.abs(b_lo) < 1e-9) and np.all(np.abs(b_hi) < 1e-9)
