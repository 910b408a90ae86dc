"""Monte-Carlo validation, empirical RoA, falsifier and certificate validation
(:mod:`jaxverify.validation`), on pendulum loops with linear controllers whose behaviour is
known."""

import dataclasses
import json

import jax
import numpy as np
import pytest
import scipy.linalg as sla

from jaxverify.validation import (
    diagnose_examples, empirical_roa, figure_data, monte_carlo, sample_ellipsoid,
    validate_certificate,
)
from jaxverify.validation.diagnosis import MC_KINDS, diagnosis_summary
from jaxverify.validation.monte_carlo import Example
from jaxverify.certificates import trigger_from_certificate
from jaxverify.validation.falsify import SCORES, falsify
from jaxverify.certificates import Certificate
from jaxverify.sdp import SolverOptions
from jaxverify.certificates import certify_event_triggered
from jaxverify.validation import CHECKS, proof_trace_event_triggered
from jaxverify.errors import CertificateFormatError, SettingError
from jaxverify.network import forward, network_from_weights, preactivations
from jaxverify.simulate import CONVERGE_TOL, rollout
from jaxverify.systems import pendulum
from jaxverify.triggers import DynamicEventTrigger, Periodic, SelfTrigger
from tests.helpers import lqr_weights

BOUNDARY_TOL = 1e-12  # float64: x^T P1 x = 1 on the boundary samples
PHI = 0.73
STEPS = 400  # Monte-Carlo rollouts: the LQR loop below converges to 1e-3 in ~250 steps
FALSIFY_STEPS = 150
SMALL_X1 = 0.1  # |x1| extent of the benign ellipse: the nonlinearity is ~x1^3/6 there
ETC = {"eps1": 0.003, "eps2": 0.002, "mu": 0.05, "g": 500.0, "Xi1": np.eye(2), "Xi2": np.eye(2)}
DIAGNOSE_STEPS = 300  # Monte-Carlo and proof-trace steps of the Theorem 1 diagnosis tests


def lqr(A, B, Q, R, iters=20000):
    P = np.eye(A.shape[0])
    for _ in range(iters):
        K = np.linalg.solve(B.T @ P @ B + R, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


@pytest.fixture
def setup(x64):
    """Pendulum, LQR gain ``u = -K x`` (closed-loop eigenvalues 0.97, 0.44), and the
    closed loop's Lyapunov ellipse scaled to ``|x1| <= x1_extent``."""
    loop = pendulum()
    A, B = np.asarray(loop.plant.A_Gamma), np.asarray(loop.plant.B_Gamma)
    K = lqr(A, B, np.diag([100.0, 10.0]), np.eye(1))
    P_lyap = sla.solve_discrete_lyapunov((A - B @ K).T, np.eye(2))

    def ellipse(x1_extent):
        return P_lyap * np.linalg.inv(P_lyap)[0, 0] / x1_extent**2

    return loop, K, ellipse


def lyapunov_P(P1, xi_weight=1e-6):
    P = np.zeros((3, 3))
    P[:2, :2], P[2, 2] = P1, xi_weight
    return P


def small_tanh_net(K, width=6, seed=0):
    """Bias-free tanh 2-w-w-1 net whose linearisation at 0 is ``-K``."""
    rng = np.random.default_rng(seed)
    W1 = rng.normal(size=(width, 2)) / np.sqrt(2)
    W2 = rng.normal(size=(width, width)) / np.sqrt(width)
    return network_from_weights([W1, W2, -K @ np.linalg.pinv(W2 @ W1)])


# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.0, 0.3, 1.0])
def test_sample_ellipsoid_inside_and_on_boundary(x64, fraction):
    rng = np.random.default_rng(1)
    Q, _ = np.linalg.qr(rng.normal(size=(2, 2)))
    P1 = Q @ np.diag([4.0, 0.25]) @ Q.T
    N = 1000
    x = sample_ellipsoid(jax.random.key(0), P1, N, boundary_fraction=fraction)
    level = np.einsum("ki,ij,kj->k", x, P1, x)
    n_b = round(fraction * N)
    assert x.shape == (N, 2) and x.dtype == np.float64
    assert np.all(level <= 1 + BOUNDARY_TOL)
    np.testing.assert_allclose(level[N - n_b:], 1.0, rtol=0, atol=BOUNDARY_TOL)
    if N - n_b > 100:  # uniform in area: P(level <= 1/4) = 1/4
        assert abs(np.mean(level[: N - n_b] <= 0.25) - 0.25) < 0.06
        assert np.all(level[: N - n_b] < 1 - 1e-9)


def test_sample_ellipsoid_rejects_bad_input(x64):
    with pytest.raises(SettingError, match="boundary_fraction"):
        sample_ellipsoid(jax.random.key(0), np.eye(2), 10, boundary_fraction=1.5)
    with pytest.raises(SettingError, match="positive-definite"):
        sample_ellipsoid(jax.random.key(0), -np.eye(2), 10)


def test_linear_network_is_u_equals_Kx(x64, setup):
    _, K, _ = setup
    net = network_from_weights([-K])
    x = np.array([[0.1, -0.2], [0.3, 0.05]])
    np.testing.assert_allclose(forward(net, x), x @ -K.T, rtol=1e-14)
    (p,) = preactivations(net, x)
    np.testing.assert_allclose(p, x @ -K.T, rtol=1e-14)
    assert net.widths == ()


def test_monte_carlo_stable_loop_converges(setup):
    """The LQR loop from its (small) Lyapunov ellipse, event-triggered with vartheta = 1
    (the settings of test_validate_certificate_json, sharing its compilations)."""
    loop, K, ellipse = setup
    rep = monte_carlo(loop, network_from_weights([-K]), DynamicEventTrigger(1, **ETC),
                               ellipse(SMALL_X1), key=jax.random.key(0), samples=100,
                               steps=STEPS, phi=PHI)
    assert rep.diverged.count == 0 and rep.converged_fraction == 1.0
    assert rep.x1_range.count == 0 and rep.alpha_negative.count == 0
    assert not rep.preactivation.checked and not rep.input_limit.checked
    assert rep.runs == 100 and rep.trajectories.x.shape == (8, STEPS + 1, 2)
    assert 1 < rep.transmissions_mean < STEPS


def test_monte_carlo_flipped_controller_diverges(setup):
    loop, K, ellipse = setup
    net = network_from_weights([K])  # u = +K x: destabilising
    trig = DynamicEventTrigger(1, **ETC)
    rep = monte_carlo(loop, net, trig, ellipse(SMALL_X1), key=jax.random.key(0),
                               samples=100, steps=STEPS, phi=PHI)
    assert rep.diverged.count > 0
    worst = rep.diverged.worst[0]
    x_end = np.asarray(rollout(loop, net, trig, worst.x0, STEPS).x[-1])
    assert not (np.all(np.isfinite(x_end)) and np.linalg.norm(x_end) <= CONVERGE_TOL)
    assert worst.x0 @ ellipse(SMALL_X1) @ worst.x0 <= 1 + BOUNDARY_TOL


def test_premise_counts_match_numpy_on_trajectories(setup):
    """A big ellipse (|x1| up to 1.2 > phi), a tanh net, ETC over two varthetas: the flags
    equal direct NumPy checks of the returned full trajectories. The paper's alpha update
    drives alpha negative (DESIGN item 8), so that every check has failing runs."""
    loop, K, ellipse = setup
    net = small_tanh_net(K)
    p_bar, u_lim = 0.5, 2.0
    trigger = DynamicEventTrigger(1, **ETC, alpha_update="paper")
    rep = monte_carlo(
        loop, net, trigger, ellipse(1.2), key=jax.random.key(3),
        samples=64, steps=STEPS, varthetas=[1, 2], p_bar=p_bar, phi=PHI, u_max_assumed=u_lim,
        n_trajectories=16)
    assert rep.x1_range.count > 0 and rep.runs == 128
    assert rep.preactivation.count > 0 and rep.input_limit.count > 0
    assert rep.alpha_negative.count > 0 and rep.diverged.count == 0
    assert rep.flags["x1_range"].shape == (2, 64)
    assert rep.x1_range.per_vartheta[1] + rep.x1_range.per_vartheta[2] == rep.x1_range.count
    tr = rep.trajectories
    W1 = np.asarray(net.weights[0])
    for k, (vi, i) in enumerate(zip(tr.vartheta_index, tr.index)):
        x = tr.x[k]
        np.testing.assert_array_equal(x[0], rep.x0s[i])
        assert rep.flags["x1_range"][vi, i] == np.any(np.abs(x[:, 0]) > PHI)
        assert rep.flags["preactivation"][vi, i] == np.any(np.abs(x @ W1.T) > p_bar)
        sent = np.abs(tr.u_raw[k][tr.transmitted[k]])
        assert rep.flags["input_limit"][vi, i] == np.any(sent > u_lim)
        assert rep.flags["alpha_negative"][vi, i] == np.any(tr.alpha[k] < 0)
    for w in rep.x1_range.worst:  # the step is the first violation, found by re-simulation
        v = rep.x1_range.bound
        trig = dataclasses.replace(trigger, vartheta=w.vartheta)
        x1 = np.asarray(rollout(loop, net, trig, w.x0, STEPS).x[:, 0])
        assert w.step == int(np.flatnonzero(np.abs(x1) > v)[0])
        assert w.value == pytest.approx(np.max(np.abs(x1)) - v, abs=1e-12)


def test_monte_carlo_self_triggered(setup):
    loop, K, ellipse = setup
    trig = SelfTrigger(0.2, 0.1, 5, np.eye(2), np.eye(2))
    rep = monte_carlo(loop, network_from_weights([-K]), trig, ellipse(SMALL_X1),
                               key=jax.random.key(0), samples=50, steps=STEPS, phi=PHI)
    assert rep.varthetas is None and rep.flags["diverged"].shape == (50,)
    assert rep.diverged.count == 0 and 1 < rep.transmissions_mean < STEPS


def test_monte_carlo_float32_samples_stay_inside():
    """float32 rollouts: the reported (= simulated) initial states are inside the ellipsoid,
    boundary samples within a few float32 ulps of it."""
    loop = pendulum()
    A, B = np.asarray(loop.plant.A_Gamma), np.asarray(loop.plant.B_Gamma)
    K = lqr(A, B, np.diag([100.0, 10.0]), np.eye(1))
    P1 = np.diag([1 / 0.1**2, 1 / 0.5**2])
    rep = monte_carlo(loop, network_from_weights([-K.astype(np.float32)]),
                               Periodic(1), P1, key=jax.random.key(0), samples=64, steps=50,
                               boundary_fraction=0.5, n_trajectories=0)
    level = np.einsum("ki,ij,kj->k", rep.x0s, P1, rep.x0s)
    assert np.all(level <= 1.0) and np.all(level[32:] > 1 - 1e-5)
    assert np.all(rep.x0s == rep.x0s.astype(np.float32))


def test_validation_needs_alpha0_zero(setup):
    loop, K, ellipse = setup
    trig = DynamicEventTrigger(1, **ETC, alpha0=5e6)
    with pytest.raises(SettingError, match="alpha0"):
        monte_carlo(loop, network_from_weights([-K]), trig, ellipse(SMALL_X1),
                             key=jax.random.key(0), samples=4, steps=5)
    with pytest.raises(SettingError, match="alpha0"):
        falsify(loop, network_from_weights([-K]), trig, lyapunov_P(ellipse(SMALL_X1)),
                ellipse(SMALL_X1), key=jax.random.key(0), steps=5)


def test_empirical_roa(setup):
    loop, K, ellipse = setup
    P1 = ellipse(SMALL_X1)
    roa = empirical_roa(loop, network_from_weights([-K]), DynamicEventTrigger(1, **ETC),
                                 P1, grid=9, steps=STEPS, varthetas=[1, 2], max_rounds=0)
    assert roa.mask.shape == (9, 9) and roa.fraction == 1.0
    assert roa.area == pytest.approx(np.prod(roa.box[:, 1] - roa.box[:, 0]))
    assert roa.certified_to_empirical == pytest.approx(roa.certified_area / roa.area)
    half = np.sqrt(np.diag(np.linalg.inv(P1)))
    np.testing.assert_allclose(roa.box[:, 1], 1.5 * half)
    assert roa.ellipse_points > 0 and roa.ellipse_not_converged == 0


def _check_reproduces(loop, net, trigger, P, P1, ce):
    """An independent re-simulation + NumPy scoring of a reported counterexample."""
    assert ce.x0 @ P1 @ ce.x0 <= 1.0
    trig = trigger if ce.vartheta is None else dataclasses.replace(trigger, vartheta=ce.vartheta)
    tr = rollout(loop, net, trig, ce.x0, FALSIFY_STEPS)
    x, eta = np.asarray(tr.x), np.asarray(tr.eta)
    if ce.score == "x1_range":
        assert not np.all(np.abs(x[:, 0]) <= PHI)
    else:  # sampling instants k = j vartheta, j >= 1
        V = np.einsum("ki,ij,kj->k", eta, P, eta)
        ref = V[0] if ce.score == "lyapunov_growth" else 1.0
        assert not np.all(V[ce.vartheta::ce.vartheta] <= ref)


def test_falsifier_finds_and_confirms_counterexamples(setup):
    loop, K, ellipse = setup
    P1 = ellipse(SMALL_X1)
    P = lyapunov_P(P1)
    kw = {"key": jax.random.key(0), "starts": 16, "iterations": 15, "phi": PHI,
          "steps": FALSIFY_STEPS}
    benign = falsify(loop, network_from_weights([-K]), Periodic(1), P, P1, **kw)
    assert not benign.found and benign.counterexamples == ()
    assert set(benign.best_violation) == {"x1_range", "lyapunov_growth", "lyapunov_level"}
    assert all(v < 0 for v in benign.best_violation.values())

    flipped = network_from_weights([K])
    bad = falsify(loop, flipped, Periodic(1), P, P1, **kw)
    assert bad.found and {c.score for c in bad.counterexamples} == set(bad.best_violation)
    for ce in bad.counterexamples:
        _check_reproduces(loop, flipped, Periodic(1), P, P1, ce)

    # a stable loop, but the ellipse crosses |x1| = phi: the premise fails (event-triggered,
    # two varthetas: the settings of test_validate_certificate_json, sharing its compilation)
    P1_big = ellipse(1.0)
    etc = DynamicEventTrigger(1, **ETC)
    wide = falsify(loop, network_from_weights([-K]), etc, lyapunov_P(P1_big), P1_big,
                   varthetas=[1, 2], **kw)
    assert wide.varthetas == (1, 2)
    assert wide.best_violation["x1_range"] > 0.2  # the boundary reaches |x1| = 1.0
    assert any(c.score == "x1_range" for c in wide.counterexamples)
    assert {c.vartheta for c in wide.counterexamples} <= {1, 2}
    for ce in wide.counterexamples:
        _check_reproduces(loop, network_from_weights([-K]), etc, lyapunov_P(P1_big), P1_big, ce)


def test_falsifier_rejects_bad_scores(setup):
    loop, K, ellipse = setup
    P1 = ellipse(SMALL_X1)
    with pytest.raises(SettingError, match="scores"):
        falsify(loop, network_from_weights([-K]), Periodic(1), lyapunov_P(P1), P1,
                key=jax.random.key(0), scores=["nope"], steps=10)
    assert SCORES[0] == "x1_range"


def _certificate(P1, scheme="etc", **settings):
    base = {"n": 2, "eps1": 0.003, "eps2": 0.002, "mu": 0.05, "g": 500.0, "vartheta_min": 1,
            "vartheta_max": 2, "delta_rho": 0.5, "s_max": 5, "saturation": "none"}
    base.update(settings)
    return Certificate(scheme=scheme, profile="sound", status="verified",
                       variables={"P": lyapunov_P(P1), "Xi1": np.eye(2), "Xi2": np.eye(2)},
                       settings=base)


def test_validate_certificate_json(setup):
    loop, K, ellipse = setup
    cert = Certificate.from_json_dict(_certificate(ellipse(SMALL_X1)).to_json_dict())
    rep = validate_certificate(
        cert, loop, network_from_weights([-K]), key=jax.random.key(0), samples=100,
        steps=STEPS, grid=9, falsify_starts=16, falsify_iterations=5,
        falsify_steps=FALSIFY_STEPS)
    doc = json.loads(json.dumps(rep.to_json_dict(), allow_nan=False))
    for k in ("samples", "steps", "converged_fraction", "diverged", "premise_violations",
              "alpha_negative", "empirical_roa", "falsifier", "timings", "survived"):
        assert k in doc
    for k in ("x1_range", "preactivation", "input_limit"):
        assert {"count", "fraction", "worst"} <= set(doc["premise_violations"][k])
    assert {"area", "certified_to_empirical", "valid_area", "converged_area", "box_limited",
            "rounds"} <= set(doc["empirical_roa"])
    assert doc["empirical_roa"]["valid_checks"] == ["x1_range", "alpha_negative"]  # phi: 0.73
    assert {"best_violation", "counterexamples"} <= set(doc["falsifier"])
    assert doc["samples"] == 100 and doc["varthetas"] == [1, 2] and doc["runs"] == 200
    assert doc["diverged"] == 0 and doc["premise_violations"]["x1_range"]["count"] == 0
    assert rep.survived == (doc["failures"] == [])
    assert rep.grid_mask.shape == (9, 9) and rep.trajectories.x.shape[1] == STEPS + 1
    assert rep.diagnosis is None and doc["diagnosis"] is None  # only when asked for
    assert doc["diagnosis_summary"] is None and doc["timings"]["diagnosis_s"] == 0.0


def test_validate_certificate_builds_triggers(setup):
    loop, _, ellipse = setup
    P1 = ellipse(SMALL_X1)
    scheme, trig, vts = trigger_from_certificate(_certificate(P1), loop)
    assert scheme == "etc" and isinstance(trig, DynamicEventTrigger)
    assert float(trig.alpha0) == 0.0 and list(vts) == [1, 2]
    scheme, trig, vts = trigger_from_certificate(_certificate(P1, "self_triggered"), loop)
    assert scheme == "stc" and isinstance(trig, SelfTrigger) and trig.s_max == 5 and vts is None
    scheme, trig, _ = trigger_from_certificate(_certificate(P1, "periodic"), loop)
    assert isinstance(trig, Periodic) and int(trig.vartheta) == 1


@pytest.mark.parametrize("where,name", [("settings", "delta_rho"), ("settings", "vartheta_max"),
                                        ("settings", "mu"), ("variables", "Xi1"),
                                        ("variables", "P")])
def test_validate_certificate_missing_field(setup, where, name):
    loop, K, ellipse = setup
    cert = _certificate(ellipse(SMALL_X1))
    fields = {"settings": dict(cert.settings), "variables": dict(cert.variables)}
    del fields[where][name]
    cert = dataclasses.replace(cert, **fields)
    with pytest.raises(CertificateFormatError, match=name):
        validate_certificate(cert, loop, network_from_weights([-K]),
                                      key=jax.random.key(0), samples=4, steps=5, grid=0,
                                      falsify=False)


def test_validate_certificate_rejects_unknown_scheme(setup):
    loop, K, ellipse = setup
    cert = dataclasses.replace(_certificate(ellipse(SMALL_X1)), scheme="nope",
                               settings={"delta_rho": 0.5})
    with pytest.raises(CertificateFormatError, match="scheme"):
        validate_certificate(cert, loop, network_from_weights([-K]),
                                      key=jax.random.key(0), samples=4, steps=5, grid=0,
                                      falsify=False)


def test_plot_validation_draws_each_part(tmp_path):
    """Synthetic figure data: the grid as a mesh of the mask, the ellipse on x^T P1 x = 1, each
    trajectory with its transmission markers, the region and range lines, and red
    counterexample markers only when counterexamples are given; the file is a PNG."""
    from matplotlib.collections import QuadMesh

    from jaxverify.errors import ShapeError
    from jaxverify.plots import plot_validation

    P1 = np.array([[4.0, 0.5], [0.5, 1.0]])
    axes = (np.linspace(-1.0, 1.0, 21), np.linspace(-2.0, 2.0, 21))
    X1, X2 = np.meshgrid(*axes, indexing="ij")
    mask = X1**2 + 0.5 * X2**2 <= 0.8
    t = np.linspace(0.0, 1.0, 31)
    x0 = np.array([[0.5, 0.0], [0.0, 1.0]])
    x = x0[:, None, :] * np.exp(-5 * t)[None, :, None]
    sent = np.zeros((2, 30), bool)
    sent[:, ::5] = True
    W1 = np.array([[1.0, 0.2], [-0.3, 1.0]])
    kw = {"roa_axes": axes, "roa_mask": mask, "x": x, "transmitted": sent,
          "W1": W1, "p_bar": 0.8, "phi": 0.73, "title": "etc, sound"}
    ces = np.array([[0.3, 0.4], [-0.2, -0.6]])
    with_ce = plot_validation(P1, tmp_path / "a" / "with.png", counterexamples=ces, **kw)
    without = plot_validation(P1, **kw)
    assert (tmp_path / "a" / "with.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax, = with_ce.axes
    assert ax.get_title() == "etc, sound"
    mesh, = [c for c in ax.collections if isinstance(c, QuadMesh)]
    np.testing.assert_array_equal(np.asarray(mesh.get_array()).reshape(mask.T.shape), mask.T)
    by_label = {str(ln.get_label()): ln for ln in ax.get_lines()}
    ell = np.asarray(by_label["certified $x^T P_1 x = 1$"].get_xydata())
    np.testing.assert_allclose(np.einsum("ki,ij,kj->k", ell, P1, ell), 1.0, rtol=1e-9)
    np.testing.assert_allclose(by_label["sample trajectories"].get_xydata(), x[0])
    hits = np.asarray(by_label["transmissions"].get_xydata())
    np.testing.assert_allclose(hits, x[0, :30][sent[0]])
    region = np.asarray(by_label["$|W_{1,j} x| = 0.8$"].get_xydata())
    assert np.isclose(np.abs(region @ W1.T), 0.8).all(axis=0).any()
    assert sum(np.allclose(np.abs(ln.get_xdata()), 0.73) for ln in ax.get_lines()) == 2
    np.testing.assert_allclose(by_label["counterexample $x_0$ (2)"].get_xydata(), ces)
    assert by_label["counterexample $x_0$ (2)"].get_color() == "red"
    assert not [ln for ln in without.axes[0].get_lines() if "counterexample" in str(ln.get_label())]
    bare = plot_validation(P1)
    assert not [c for c in bare.axes[0].collections if isinstance(c, QuadMesh)]

    with pytest.raises(ShapeError, match="mask"):
        plot_validation(P1, roa_axes=axes, roa_mask=mask[:-1])

    # both sets: valid (a subset of converged) darker, drawn as a third level; the grid box
    valid = mask & (np.abs(X1) <= 0.5)
    box = np.array([[-1.0, 1.0], [-2.0, 2.0]])
    both = plot_validation(P1, roa_valid_mask=valid, roa_box=box, **kw)
    ax, = both.axes
    mesh, = [c for c in ax.collections if isinstance(c, QuadMesh)]
    level = np.asarray(mesh.get_array()).reshape(mask.T.shape)
    np.testing.assert_array_equal(level, (mask.astype(float) + valid).T)
    colours = mesh.cmap(mesh.norm(np.array([0.0, 1.0, 2.0])))
    assert len({tuple(c) for c in colours}) == 3 and colours[2][1] < colours[1][1]  # darker
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any(t.startswith("grid: valid") and f"{valid.mean():.1%}" in t for t in labels)
    assert any(t.startswith("grid: converged") for t in labels) and "grid box" in labels
    rect, = [p for p in ax.patches if p.get_label() == "grid box"]
    np.testing.assert_allclose([rect.get_x(), rect.get_y(), rect.get_width(), rect.get_height()],
                               [-1.0, -2.0, 2.0, 4.0])
    assert ax.get_xlim()[0] < -1.0 and ax.get_xlim()[1] > 1.0  # the box's outline is inside
    with pytest.raises(ShapeError, match="valid mask"):
        plot_validation(P1, roa_valid_mask=valid[:-1], **kw)
    with pytest.raises(ShapeError, match="roa_box"):
        plot_validation(P1, roa_box=box[:1], **kw)
    with pytest.raises(ShapeError, match="P1"):
        plot_validation(np.eye(3))


def test_figure_data_of_a_validation(setup):
    """figure_data collects the validated P1, the grid, the trajectories and every failing
    initial state; a flipped (diverging) controller gives counterexamples inside the ellipse."""
    loop, K, ellipse = setup
    P1 = ellipse(SMALL_X1)
    for gain, failing in ((-K, False), (K, True)):
        rep = validate_certificate(
            _certificate(P1), loop, network_from_weights([gain]), key=jax.random.key(0),
            samples=100, steps=STEPS, grid=9, falsify=False)
        data = figure_data(rep, _certificate(P1), network_from_weights([gain]))
        np.testing.assert_array_equal(data["P1"], P1)
        assert data["roa_mask"].shape == (9, 9) and len(data["roa_axes"]) == 2
        assert data["roa_valid_mask"].shape == (9, 9)
        assert not np.any(data["roa_valid_mask"] & ~data["roa_mask"])
        np.testing.assert_array_equal(data["roa_box"], rep.empirical_roa.box)
        assert data["x"].shape == (8, STEPS + 1, 2) and data["transmitted"].shape == (8, STEPS)
        assert data["W1"] is None and data["p_bar"] is None and data["phi"] == PHI
        assert data["title"].startswith("etc, sound: converged fraction")
        ces = data["counterexamples"]
        assert (len(ces) > 0) == failing
        assert np.all(np.einsum("ki,ij,kj->k", ces, P1, ces) <= 1 + BOUNDARY_TOL)


# ------------------------------------------------------------ proof diagnosis (Theorem 1)


@pytest.fixture(scope="module")
def theorem1():
    """A sound, verified Theorem 1 certificate of a small tanh network (as in test_diagnose)."""
    with jax.enable_x64(True):
        loop = pendulum(with_sector=True)
        net = network_from_weights(lqr_weights(), u_max=0.7)
        cert = certify_event_triggered(loop, net, delta_rho=0.3, eps1=0.003, eps2=0.002,
                                       vartheta_min=1, vartheta_max=5,
                                       options=SolverOptions(fallback=None))
    assert cert.verified and cert.sound, cert.message
    return cert, loop, net


def _diagnosed_validation(cert, loop, net):
    return validate_certificate(cert, loop, net, key=jax.random.key(0), samples=20,
                                         steps=DIAGNOSE_STEPS, grid=0, falsify=False,
                                         diagnose=True)


def test_diagnosis_of_another_network_fails_at_86(theorem1, x64):
    """The certificate applied to its network with the output layer negated: no run
    converges (the saturated input keeps them bounded: not converged, not diverged), and the
    proof trace of the worst ones names (86), as in test_diagnose."""
    cert, loop, net = theorem1
    other = network_from_weights([*net.weights[:-1], -net.weights[-1]], u_max=net.u_max)
    rep = _diagnosed_validation(cert, loop, other)
    assert rep.monte_carlo.not_converged.count == rep.monte_carlo.runs and not rep.survived
    assert rep.monte_carlo.diverged.count == 0
    diag = rep.diagnosis
    assert 0 < len(diag) <= 8 and rep.diagnosis_note == ""
    sources = [d.source for d in diag]
    assert sources[0] == "not_converged"
    assert sources == sorted(sources, key=MC_KINDS.index)  # not converged first
    assert len({(tuple(d.x0), d.vartheta) for d in diag}) == len(diag)  # distinct runs
    hits = [d for d in diag if d.first_failure == "per_step_86"]
    assert hits
    d = hits[0]
    trace = proof_trace_event_triggered(cert, loop, other, d.x0, d.vartheta, DIAGNOSE_STEPS)
    assert trace.first_failure == ("per_step_86", d.step, d.value) and d.value > 0
    doc = json.loads(json.dumps(rep.to_json_dict(), allow_nan=False))
    assert len(doc["diagnosis"]) == len(diag)
    assert doc["diagnosis"][0]["source"] == "not_converged"
    assert doc["diagnosis_summary"]["per_step_86"] == len(hits)
    assert sum(doc["diagnosis_summary"].values()) == len(diag)
    assert list(doc["diagnosis_summary"]) == sorted(
        doc["diagnosis_summary"], key=[*CHECKS, "none", "skipped"].index)
    assert doc["timings"]["diagnosis_s"] > 0
    two = diagnose_examples(rep, cert, loop, other, steps=DIAGNOSE_STEPS, limit=2)
    assert [(x.source, x.vartheta, x.first_failure, x.step) for x in two] == \
        [(x.source, x.vartheta, x.first_failure, x.step) for x in diag[:2]]


def test_diagnosis_of_a_sound_certificate(theorem1, x64):
    """The certificate with its own network: the examples found (none expected) trace with no
    failure; states on the ellipse injected as examples do too, one outside by round-off is
    scaled onto the ellipse, one clearly outside is skipped with the reason."""
    cert, loop, net = theorem1
    rep = _diagnosed_validation(cert, loop, net)
    assert all(d.first_failure == "none" for d in rep.diagnosis), rep.diagnosis
    doc = json.loads(json.dumps(rep.to_json_dict(), allow_nan=False))
    assert {"diagnosis", "diagnosis_summary", "diagnosis_note"} <= set(doc)
    assert doc["diagnosis_summary"] == ({"none": len(rep.diagnosis)} if rep.diagnosis else {})

    P1 = np.asarray(cert.variables["P"])[:2, :2]
    edge = np.linalg.cholesky(np.linalg.inv(P1)) @ np.array([1.0, 0.0])  # x^T P1 x = 1
    examples = (Example(edge * (1 + 1e-13), 3, 1.0, None),
                Example(-0.5 * edge, 5, 0.5, None),
                Example(edge * 1.01, 1, 0.0, None),
                Example(edge * (1 + 1e-13), 3, 0.0, None))  # a repeat: dropped
    mc = rep.monte_carlo
    injected = dataclasses.replace(rep, monte_carlo=dataclasses.replace(
        mc, diverged=dataclasses.replace(mc.diverged, worst=examples)))
    scaled, inner, outside = diagnose_examples(injected, cert, loop, net,
                                                        steps=DIAGNOSE_STEPS)
    assert (scaled.first_failure, scaled.source, scaled.vartheta) == ("none", "diverged", 3)
    assert scaled.x0 @ P1 @ scaled.x0 <= 1.0 + 1e-15
    np.testing.assert_allclose(scaled.x0, edge, rtol=2e-13)
    assert inner.first_failure == "none" and inner.step is None and inner.value is None
    assert outside.first_failure == "skipped" and "ellipse" in outside.reason
    assert diagnosis_summary((scaled, inner, outside)) == {"none": 2, "skipped": 1}


@pytest.mark.parametrize("scheme", ["self_triggered", "time_triggered"])
def test_diagnosis_of_other_schemes_is_empty_with_a_note(setup, scheme):
    loop, K, ellipse = setup
    cert = _certificate(ellipse(SMALL_X1), scheme)
    rep = validate_certificate(cert, loop, network_from_weights([K]),
                                        key=jax.random.key(0), samples=8, steps=50, grid=0,
                                        falsify=False, diagnose=True)
    assert rep.monte_carlo.diverged.count > 0  # there were examples to diagnose
    assert rep.diagnosis == () and rep.diagnosis_note == "proof diagnosis implemented for " \
        "Theorem 1 only"
    doc = rep.to_json_dict()
    assert doc["diagnosis"] == [] and doc["diagnosis_summary"] == {}
    assert doc["diagnosis_note"] == rep.diagnosis_note


def test_diagnosis_of_a_certificate_without_theorem1_variables(setup):
    """A hand-built "etc" certificate (P, Xi only) of a diverging loop: each example is
    recorded as skipped, with the trace's reason."""
    loop, K, ellipse = setup
    rep = validate_certificate(
        _certificate(ellipse(SMALL_X1)), loop, network_from_weights([K]), key=jax.random.key(0),
        samples=100, steps=STEPS, grid=0, falsify=False, diagnose=True)
    assert rep.diagnosis and rep.diagnosis_note == ""
    assert {d.first_failure for d in rep.diagnosis} == {"skipped"}
    assert all("missing" in d.reason and "T1" in d.reason for d in rep.diagnosis)
    with pytest.raises(SettingError, match="limit"):
        diagnose_examples(rep, _certificate(ellipse(SMALL_X1)), loop,
                                   network_from_weights([K]), steps=10, limit=0)


# ------------------------------------------------------------ chunked Monte-Carlo, interrupts


CHUNK_STEPS = 20  # too few for the LQR loop to reach 1e-3: most runs are "not converged"


def _mc_module():
    """The module jaxverify.validation.monte_carlo (the package's attribute of that name is
    the function)."""
    import importlib

    return importlib.import_module("jaxverify.validation.monte_carlo")


def test_sample_ellipsoid_rows_are_the_rows_of_sample_ellipsoid(x64):
    """Any split of 0..N into ranges gives the rows of sample_ellipsoid, across the blocks of
    SAMPLE_BLOCK draws; the boundary rows are the last round(fraction * N) of the whole set."""
    from jaxverify.validation.sampling import SAMPLE_BLOCK, sample_ellipsoid_rows

    P1 = np.array([[4.0, 0.5], [0.5, 1.0]])
    N = 2 * SAMPLE_BLOCK + 100
    whole = sample_ellipsoid(jax.random.key(5), P1, N, boundary_fraction=0.3)
    for step in (999, SAMPLE_BLOCK, 3000):
        parts = [sample_ellipsoid_rows(jax.random.key(5), P1, s, min(s + step, N), N, 0.3)
                 for s in range(0, N, step)]
        np.testing.assert_array_equal(np.concatenate(parts), whole)
    level = np.einsum("ki,ij,kj->k", whole, P1, whole)
    n_b = round(0.3 * N)
    np.testing.assert_allclose(level[N - n_b:], 1.0, rtol=0, atol=BOUNDARY_TOL)
    assert np.all(level[:N - n_b] < 1 - 1e-9)


def test_sample_rows_of_a_huge_set_need_memory_of_the_rows_only(x64):
    """The last 1000 rows of 10^9 samples: NumPy's peak allocation is that of a few blocks,
    not of 10^9 rows (16 GB)."""
    import tracemalloc

    from jaxverify.validation.sampling import sample_ellipsoid_rows

    P1 = np.array([[4.0, 0.5], [0.5, 1.0]])
    sample_ellipsoid_rows(jax.random.key(0), P1, 0, 10, 10)  # compile outside the measure
    tracemalloc.start()
    try:
        x = sample_ellipsoid_rows(jax.random.key(0), P1, 10**9 - 1000, 10**9, 10**9, 0.2)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert x.shape == (1000, 2) and peak < 2_000_000, peak
    np.testing.assert_allclose(np.einsum("ki,ij,kj->k", x, P1, x), 1.0, atol=BOUNDARY_TOL)


def _chunked(setup, chunk_size, monkeypatch=None, sizes=None, **kw):
    loop, K, ellipse = setup
    if sizes is not None:  # record the rows of every call of the sampler
        mc_mod = _mc_module()
        rows = mc_mod.sample_ellipsoid_rows

        def recording(key, P1, start, stop, *args):
            sizes.append(stop - start)
            return rows(key, P1, start, stop, *args)

        monkeypatch.setattr(mc_mod, "sample_ellipsoid_rows", recording)
    kw = {"samples": 1000, "keep_runs": True, **kw}
    return monte_carlo(loop, network_from_weights([-K]), Periodic(1), ellipse(SMALL_X1),
                       key=jax.random.key(7), steps=CHUNK_STEPS, varthetas=[1, 2], phi=PHI,
                       chunk_size=chunk_size, **kw)


def test_monte_carlo_samples_and_counts_do_not_depend_on_the_chunk_size(setup, monkeypatch):
    """Chunks of 100, 250 and 1000 samples: the same states in the same order (those of
    sample_ellipsoid, boundary ones pulled inside by an ulp where rounding left the ellipse),
    the same counts and worst examples; the sampler is called once per
    chunk with at most chunk_size states."""
    reps = {}
    for chunk in (100, 250, 1000):
        sizes = []
        reps[chunk] = _chunked(setup, chunk, monkeypatch, sizes)
        assert sizes == [chunk] * (1000 // chunk), (chunk, sizes)
        monkeypatch.undo()
    ref = reps[1000]
    P1 = setup[2](SMALL_X1)
    drawn = sample_ellipsoid(jax.random.key(7), P1, 1000, 0.2)  # as simulated: pulled inside
    np.testing.assert_array_equal(ref.x0s, _mc_module()._round_into(drawn, P1, np.float64))
    assert ref.not_converged.count > 0 and ref.diverged.count == 0
    for rep in (reps[100], reps[250]):
        np.testing.assert_array_equal(rep.x0s, ref.x0s)
        for name in ("diverged", "not_converged", "x1_range", "alpha_negative"):
            a, b = getattr(rep, name), getattr(ref, name)
            assert (a.count, a.states, a.per_vartheta) == (b.count, b.states, b.per_vartheta)
            assert [(w.vartheta, w.value, w.step, tuple(w.x0)) for w in a.worst] == \
                [(w.vartheta, w.value, w.step, tuple(w.x0)) for w in b.worst]
        for k in ref.flags:
            np.testing.assert_array_equal(rep.flags[k], ref.flags[k])
        np.testing.assert_array_equal(rep.trajectories.x, ref.trajectories.x)
        assert rep.converged_fraction == ref.converged_fraction
        assert rep.transmissions_mean == ref.transmissions_mean


def test_monte_carlo_of_many_samples_keeps_no_per_run_arrays(setup, monkeypatch):
    """Above KEEP_RUNS_MAX samples (by default) the report keeps counts, not per-run arrays;
    interrupted after its first chunk, a run of 10^9 samples has drawn that chunk only."""
    mc_mod = _mc_module()
    sizes, summaries = [], mc_mod._summaries

    def first_chunk_only(*args, **kwargs):
        if len(sizes) > 1:
            raise KeyboardInterrupt
        return summaries(*args, **kwargs)

    monkeypatch.setattr(mc_mod, "_summaries", first_chunk_only)
    with pytest.raises(mc_mod.MonteCarloInterrupted) as info:
        _chunked(setup, 100, monkeypatch, sizes, samples=10**9, keep_runs=None)
    rep = info.value.report
    assert sizes == [100, 100]  # the second chunk was drawn, then interrupted
    assert rep.interrupted and rep.samples == 10**9 and rep.samples_completed == 100
    assert rep.runs == 200 and rep.x0s is None and rep.flags is None and rep.summary is None
    assert rep.trajectories is None and rep.not_converged.count > 150
    assert rep.diverged.count == 0
    assert all(w.step is None for w in rep.not_converged.worst)


def test_monte_carlo_interrupted_counts_the_completed_chunks(setup, monkeypatch):
    """A Ctrl-C in the third chunk: the report counts exactly the first two chunks' runs."""
    mc_mod = _mc_module()
    full = _chunked(setup, 100, samples=400)
    calls, summaries = [], mc_mod._summaries

    def interrupt_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return summaries(*args, **kwargs)

    monkeypatch.setattr(mc_mod, "_summaries", interrupt_third)
    with pytest.raises(mc_mod.MonteCarloInterrupted) as info:
        _chunked(setup, 100, samples=400)
    rep = info.value.report
    assert rep.samples_completed == 200 and rep.runs == 400 and rep.interrupted
    np.testing.assert_array_equal(rep.x0s, full.x0s[:200])
    for name in ("not_converged", "x1_range", "alpha_negative"):
        assert getattr(rep, name).count == int(full.flags[name][:, :200].sum())
    assert isinstance(info.value, KeyboardInterrupt)  # callers catching Ctrl-C still do


def test_monte_carlo_interrupted_in_its_first_chunk_keeps_nothing(setup, monkeypatch):
    mc_mod = _mc_module()
    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mc_mod, "_summaries", interrupt)
    with pytest.raises(KeyboardInterrupt) as info:
        _chunked(setup, 100, samples=400)
    assert type(info.value) is KeyboardInterrupt


def test_short_steps_are_not_converged_not_diverged(setup):
    """The stable loop with too few steps: most runs are not converged, none diverged, and
    the failure says so; the flipped controller diverges (beyond DIVERGE_BOUND)."""
    loop, K, ellipse = setup
    rep = validate_certificate(_certificate(ellipse(SMALL_X1)), loop,
                               network_from_weights([-K]), key=jax.random.key(0), samples=100,
                               steps=CHUNK_STEPS, grid=0, falsify=False)
    mc = rep.monte_carlo
    nc = mc.not_converged.count
    assert nc > 150 and mc.runs == 200 and mc.diverged.count == 0 and not rep.survived
    assert mc.converged_fraction == (200 - nc) / 200
    assert rep.failures == (f"{nc} of 200 runs: not converged within {CHUNK_STEPS} steps",)
    doc = rep.to_json_dict()
    assert doc["not_converged"] == nc and doc["diverged"] == 0 and doc["interrupted"] is False
    assert doc["not_converged_detail"]["bound"] == CONVERGE_TOL
    w = mc.not_converged.worst[0]
    assert w.value == pytest.approx(np.linalg.norm(np.asarray(
        rollout(loop, network_from_weights([-K]), dataclasses.replace(
            DynamicEventTrigger(1, **ETC), vartheta=w.vartheta), w.x0, CHUNK_STEPS).x[-1])))

    flipped = validate_certificate(_certificate(ellipse(SMALL_X1)), loop,
                                   network_from_weights([K]), key=jax.random.key(0),
                                   samples=100, steps=STEPS, grid=0, falsify=False)
    fm = flipped.monte_carlo
    assert fm.diverged.count == fm.runs and fm.not_converged.count == 0
    assert flipped.failures[0] == f"{fm.runs} of {fm.runs} runs: diverged"
    worst = fm.diverged.worst[0]
    x = np.asarray(rollout(loop, network_from_weights([K]), DynamicEventTrigger(
        worst.vartheta, **ETC), worst.x0, STEPS).x)
    bad = ~np.all(np.isfinite(x), axis=1) | ~(np.max(np.abs(x), axis=1) <= fm.diverge_bound)
    assert worst.step == int(np.flatnonzero(bad)[0])


def test_empirical_roa_does_not_depend_on_the_chunk_size(setup):
    loop, K, ellipse = setup
    P1 = ellipse(SMALL_X1)
    kw = {"grid": 9, "steps": CHUNK_STEPS * 10, "varthetas": [1, 2]}
    whole = empirical_roa(loop, network_from_weights([-K]), Periodic(1), P1, **kw)
    parts = empirical_roa(loop, network_from_weights([-K]), Periodic(1), P1, chunk_size=10,
                          **kw)
    np.testing.assert_array_equal(parts.mask, whole.mask)
    assert 0 < whole.fraction < 1  # 200 steps: the outer points have not converged yet
    assert (parts.ellipse_points, parts.ellipse_not_converged) == \
        (whole.ellipse_points, whole.ellipse_not_converged)
    with pytest.raises(SettingError, match="grid points"):
        empirical_roa(loop, network_from_weights([-K]), Periodic(1), P1, grid=2002, steps=5)
