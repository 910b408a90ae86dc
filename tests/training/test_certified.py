"""Certified training on a small network: the training-time area grows, the parameters move in
eps and delta_rho, a resumed run equals an uninterrupted one, and an SDP failure returns to the
last certified parameters and, repeated, stops with a SolverError."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify import forward, network_from_weights
from jaxverify.errors import SettingError, SolverError
from jaxverify.sdp import SolverOptions
from jaxverify.training import (
    CertificateSettings, CertifiedSettings, certified_training, trained_settings,
)
from tests.helpers import lqr_weights

CERT = CertificateSettings(delta_rho=0.3, vartheta_max=3)


def _setup():
    net = network_from_weights([np.asarray(w, np.float64) for w in lqr_weights(widths=(4, 4))],
                               u_max=0.7)
    states = np.random.default_rng(0).uniform([-0.5, -1.0], [0.5, 1.0], size=(200, 2))
    with jax.enable_x64(True):
        x = jnp.asarray(states)
        target = forward(net, x)

        def mse(weights):
            trial = network_from_weights(weights, u_max=0.7)
            return jnp.mean((forward(trial, x) - target) ** 2)
    return net, mse


def _run(settings, state=None, options=None):
    net, mse = _setup()
    records = []
    final = certified_training(net, mse, CERT, settings, state=state, options=options,
                               on_step=lambda s, r: records.append(r))
    return final, records


def test_the_area_grows_and_the_trigger_settings_move():
    settings = CertifiedSettings(steps=5, lam=0.05, learning_rate=1e-2)
    state, records = _run(settings)
    assert int(state.step) == 5 and len(records) == 5
    areas = [r["area"] for r in records]
    assert all(r["phase"] == "objective" and r["status"] == "verified" for r in records)
    assert areas[-1] > 1.05 * areas[0]
    assert records[0]["mse"] == pytest.approx(0.0, abs=1e-12) and records[-1]["mse"] > 0
    moved = trained_settings(state.theta, CERT, settings)
    assert moved.delta_rho != CERT.delta_rho and moved.eps1 != CERT.eps1
    fixed = trained_settings(state.theta, CERT, dataclasses.replace(
        settings, train_eps=False, train_delta_rho=False))
    assert fixed == CERT


def test_a_resumed_run_equals_one_run():
    settings = CertifiedSettings(steps=3, lam=0.05, learning_rate=1e-2)
    whole, rec_whole = _run(settings)
    half, _ = _run(dataclasses.replace(settings, steps=1))
    resumed, rec_rest = _run(settings, state=half)
    assert [r["step"] for r in rec_rest] == [2, 3]
    for a, b in zip(jax.tree_util.tree_leaves(whole.theta), jax.tree_util.tree_leaves(resumed.theta)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-9, atol=1e-12)
    assert rec_rest[-1]["area"] == pytest.approx(rec_whole[-1]["area"], rel=1e-6)


def test_sdp_failures_retreat_then_stop():
    """One IPM iteration finds no point: each failure goes back to the last certified
    parameters with a halved step; after max_retries failures in a row, SolverError."""
    settings = CertifiedSettings(steps=3, max_retries=2)
    records = []
    net, mse = _setup()
    with pytest.raises(SolverError, match="3 times in a row"):
        certified_training(net, mse, CERT, settings, options=SolverOptions(max_iters=1),
                           on_step=lambda s, r: records.append((s, r)))
    assert [r["phase"] for _, r in records] == ["failed", "failed"]
    assert [s.lr_scale for s, _ in records] == [0.5, 0.25]
    for s, _ in records:
        for a, b in zip(jax.tree_util.tree_leaves(s.theta),
                        jax.tree_util.tree_leaves(s.certified)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_per_neuron_radii_are_trained_each():
    settings = CertifiedSettings(steps=2, lam=0.05, learning_rate=1e-2, region_radii="per-neuron")
    state, records = _run(settings)
    assert np.shape(state.theta["log_delta_rho"]) == (4,)
    radii = trained_settings(state.theta, CERT, settings).delta_rho
    assert isinstance(radii, tuple) and len(radii) == 4 and len(set(radii)) > 1
    assert all(r["status"] == "verified" for r in records)
    with pytest.raises(SettingError, match="region_radii"):
        CertifiedSettings(region_radii="each")


def test_generalized_saturation_carries_its_linearisation_point():
    """saturation='generalized' where the local sector has no certificate (delta_rho 1): every
    step verifies, b0 moves to each solution's b (never by the gradient), and the area grows."""
    cert = dataclasses.replace(CERT, delta_rho=1.0, saturation="generalized")
    net, mse = _setup()
    records = []
    settings = CertifiedSettings(steps=4, lam=0.05, learning_rate=1e-2, train_delta_rho=False)
    state = certified_training(net, mse, cert, settings, on_step=lambda s, r: records.append(r))
    assert all(r["status"] == "verified" and r["phase"] == "objective" for r in records)
    b0s = [r["sat_b0"][0] for r in records]
    assert float(state.theta["sat_b0"][0]) == pytest.approx(b0s[-1], rel=1e-12)
    assert len(set(b0s)) == len(b0s)  # a new point after every step
    assert records[-1]["area"] > records[0]["area"]
    with pytest.raises(SettingError, match="saturation"):
        CertificateSettings(saturation="loose")


def test_projection_holds_the_mse_budget_at_every_step():
    # The start imitates exactly (MSE 0), so the budget is the floor; the dual weight lets the
    # MSE past it, the projection moves each step back within it and the area still grows.
    budget = 2e-5
    settings = CertifiedSettings(steps=6, lam=0.05, learning_rate=1e-2, mse_floor=budget)
    _, dual = _run(settings)
    _, projected = _run(dataclasses.replace(settings, mse_constraint="projection"))
    assert max(r["mse"] for r in dual) > budget
    assert all(r["mse"] <= budget for r in projected[1:])
    assert any(r["mse_projection"] > 0 for r in projected)
    assert projected[-1]["area"] > 1.02 * projected[0]["area"]
    with pytest.raises(SettingError, match="mse_constraint"):
        CertifiedSettings(mse_constraint="penalty")
