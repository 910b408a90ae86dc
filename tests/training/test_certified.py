"""Certified training on a small network: the training-time area grows, the parameters move in
eps and delta_rho, a resumed run equals an uninterrupted one, and an SDP failure returns to the
last certified parameters and, repeated, stops with a SolverError; with patience, a step
without a new best backtracks to the best one."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify import forward, network_from_weights
from jaxverify.certificates.saturation import B0_START
from jaxverify.errors import SettingError, SolverError
from jaxverify.sdp import SolverOptions
from jaxverify.training import (
    CertificateSettings, CertifiedSettings, certified_training, certify, pareto_sweep,
    score, trained_settings,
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


def test_a_certificate_from_scratch_takes_at_most_its_saturation_rounds():
    """training.certify with the generalized saturation: the rounds' linearisation points start
    anew at B0_START (nothing from training) and number at most ``saturation_rounds``, in the
    certificate and in the trigger sweep's."""
    # a linearisation point from training (as the delta_rho search sets one): never used here
    cert = dataclasses.replace(CERT, delta_rho=1.0, saturation="generalized", saturation_b0=0.5)
    net, _ = _setup()
    area = {}
    for rounds in (1, 3):
        c = certify(net, cert, saturation_rounds=rounds)
        assert c.verified
        b0s = {tuple(np.atleast_1d(h["b0"])) for h in c.solver["saturation_rounds"]}
        assert len(b0s) <= rounds and (B0_START,) in b0s
        area[rounds] = c.ellipsoid.area
    assert len(b0s) > 1  # the rounds moved b0: the bound above is the one that binds
    assert abs(area[3] - area[1]) > 1e-7 * area[1]  # so the sweep's area below tells them apart
    with pytest.raises(SettingError, match="saturation_rounds"):
        certify(net, cert, saturation_rounds=0)
    point, = pareto_sweep(net, cert, eps_scales=(1.0,), xi_ratios=(cert.xi_ratio,),
                          key=jax.random.key(0), states=4, saturation_rounds=1)
    assert point.area == pytest.approx(area[1], rel=1e-9)  # the sweep's certificates take it


def test_projection_holds_the_mse_budget_at_every_step():
    # The start imitates exactly (MSE 0), so the budget is the floor; the dual weight lets the
    # MSE past it, the projection moves each step back within it and the area still grows.
    budget = 2e-5
    settings = CertifiedSettings(steps=6, lam=0.05, learning_rate=1e-2, mse_floor=budget)
    _, dual = _run(settings)
    assert max(r["mse"] for r in dual) > budget
    for how in ("projection", "preconditioned"):
        _, projected = _run(dataclasses.replace(settings, mse_constraint=how))
        assert all(r["mse"] <= budget for r in projected[1:]), how
        assert any(r["mse_projection"] > 0 for r in projected), how
        assert projected[-1]["area"] > 1.02 * projected[0]["area"], how
    with pytest.raises(SettingError, match="mse_constraint"):
        CertifiedSettings(mse_constraint="penalty")


def test_score_is_the_ellipsoid_within_the_budget():
    budgeted, free = CertifiedSettings(mse_floor=1e-4), CertifiedSettings(mse_budget=None)
    step = {"phase": "objective", "area": 2.0, "logdet_P1": 0.5, "mse": 1e-4, "loss": 0.3}
    larger = {**step, "area": 3.0, "logdet_P1": 0.1}
    assert score(larger, 0.0, budgeted) > score(step, 0.0, budgeted) == -0.5
    # three states: no area (NaN), the volume still orders the steps
    assert score({**larger, "area": np.nan}, 0.0, budgeted) > score(step, 0.0, budgeted)
    assert score({**step, "mse": 2e-4}, 0.0, budgeted) == -np.inf  # over the floor's budget
    assert score({**step, "mse": 2e-4}, 2e-4, budgeted) == -0.5  # within 1.5 x MSE_0
    assert score({**step, "phase": "phase1", "area": None}, 0.0, budgeted) == -np.inf
    assert score(step, 0.0, free) == -0.3


def test_patience_backtracks_to_the_best_step():
    """A large step leaves the MSE budget (the floor: the start imitates exactly), so step 2 is
    no new best; with patience 1 the run returns to step 1's parameters with a restarted Adam
    and half the step, and step 3, solved there with step 1's P_1 feasible, certifies at least
    step 1's area. Without patience the run goes on from step 2."""
    settings = CertifiedSettings(steps=3, lam=0.05, learning_rate=0.3, patience=1)
    net, mse = _setup()
    seen = []
    certified_training(net, mse, CERT, settings, on_step=lambda s, r: seen.append((s, r)))
    (s1, r1), (s2, r2), (s3, r3) = seen
    assert r1["best"] and not r2["best"] and r2["backtrack"] and "backtrack" not in r1
    assert r2["mse"] > settings.mse_floor and r2["area"] is not None
    assert s2.lr_scale == 0.5 and r2["next_lr_scale"] == 0.5 and s2.since_best == 0
    assert int(s2.opt_state.count) == 0 and int(s1.opt_state.count) == 1
    for a, b in zip(jax.tree_util.tree_leaves(s2.theta), jax.tree_util.tree_leaves(s1.best)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(s2.p1_weight, s1.best_p1_weight)
    assert r3["phase"] == "objective" and r3["area"] >= r1["area"] * (1 - 1e-4)  # IPM accuracy
    assert r3["lr_scale"] == 0.5
    _, plain = _run(dataclasses.replace(settings, patience=0))
    assert not any(r.get("backtrack") for r in plain) and plain[2]["lr_scale"] == 1.0
    with pytest.raises(SettingError, match="patience"):
        CertifiedSettings(patience=-1)


def test_the_preconditioned_projection_stops_where_the_step_is_the_budgets_normal():
    """At the budget, a step along Adam's metric times grad MSE (Adam's step where the loss's
    gradient is a multiple of -grad MSE: a constrained optimum) is removed whole in that
    metric, while the Euclidean projection leaves a drift along the budget."""
    from jaxverify.training.certified import _project_onto_budget

    with jax.enable_x64(True):
        old = {"weights": [jnp.asarray([[0.3, -0.2], [0.1, 0.4]])]}
        mse_grad = jax.jit(jax.value_and_grad(lambda th: jnp.sum(th["weights"][0] ** 2)))
        value, grads = mse_grad(old)
        metric = [jnp.asarray([[1.0, 4.0], [0.5, 2.0]])]
        new = {"weights": [old["weights"][0] + 0.05 * metric[0] * grads["weights"][0]]}
        stays, how = _project_onto_budget(old, new, float(value), grads["weights"],
                                          float(value), mse_grad, metric)
        np.testing.assert_allclose(np.asarray(stays["weights"][0]),
                                   np.asarray(old["weights"][0]), atol=1e-12)
        assert how["mse_projection"] == pytest.approx(0.05) and how["mse_restorations"] == 0
        drifts, _ = _project_onto_budget(old, new, float(value), grads["weights"],
                                         float(value), mse_grad)
        moved = float(jnp.abs(drifts["weights"][0] - old["weights"][0]).max())
        assert moved > 1e-3 and float(mse_grad(drifts)[0]) <= float(value)


def test_patience_waits_for_a_first_best_step():
    """Where no step certifies (delta_rho 1: the local sectors have no certificate, every
    step is phase 1's), there is no best step to return to: patience 1 does not backtrack, the
    count of steps without a best goes on and the step size stays."""
    cert = dataclasses.replace(CERT, delta_rho=1.0)
    settings = CertifiedSettings(steps=2, lam=0.05, learning_rate=1e-2, train_delta_rho=False,
                                 patience=1)
    net, mse = _setup()
    seen = []
    certified_training(net, mse, cert, settings, on_step=lambda s, r: seen.append((s, r)))
    assert [r["phase"] for _, r in seen] == ["phase1", "phase1"]
    assert not any(r["best"] or r.get("backtrack") for _, r in seen)
    assert [s.since_best for s, _ in seen] == [1, 2]
    assert all(s.lr_scale == 1.0 and s.best_score == -np.inf for s, _ in seen)
