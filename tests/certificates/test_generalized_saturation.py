"""The generalized sector condition of the saturation (``saturation="generalized"``): the
lemma by sampling (hypothesis), the quadratic form (gs1), the premise (gs2) at sampled held
states of a verified certificate, a certificate where the local sector has none, its re-check
from the file, and the refusals. Small network (tests.helpers.lqr_weights, 2-4-4-1)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxverify import Certificate, check_certificate, network_from_weights, pendulum, save_weights
from jaxverify.activations import saturation
from jaxverify.certificates import (
    build_event_triggered, certify_event_triggered, certify_self_triggered, certify_time_triggered,
    weakest_controller, weakest_controller_text,
)
from jaxverify.certificates.saturation import (
    check_b0, generalized_sector_term, solve_rounds,
)
from jaxverify.certificates.theorem1 import Theorem1Structure
from jaxverify.errors import SettingError
from jaxverify.network import preactivations
from jaxverify.validation import proof_trace_event_triggered
from tests.helpers import lqr_weights, run_cli

U_MAX = 0.7
ETC = dict(eps1=0.003, eps2=0.002, vartheta_min=1, vartheta_max=2)
WIDE = 1.0
"""A region radius where the local sector of sat leaves (ma1) infeasible for this network."""


@pytest.fixture(autouse=True, scope="module")
def float64_module():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module")
def net():
    with jax.enable_x64(True):
        yield network_from_weights(lqr_weights(), u_max=U_MAX)


@pytest.fixture(scope="module")
def certs(net):
    """The local sector and the generalized sector condition at delta_rho = WIDE."""
    with jax.enable_x64(True):
        loop = pendulum(profile="sound", with_sector=True)
        return {sat: certify_event_triggered(loop, net, delta_rho=WIDE, saturation=sat, **ETC)
                for sat in ("model", "generalized")}


@settings(max_examples=300, deadline=None)
@given(v=st.floats(-50, 50), d=st.floats(-1, 1), u_max=st.floats(0.01, 10))
def test_the_lemma_psi_times_psi_minus_w_is_nonpositive(v, d, u_max):
    """|v - w| <= u_max implies psi(v) (psi(v) - w) <= 0, psi(v) = v - sat(v)."""
    w = v - d * u_max
    with jax.enable_x64(True):
        psi = v - float(saturation(u_max).fn(jnp.asarray(v, jnp.float64)))
    assert psi * (psi - w) <= 1e-12 * (1.0 + abs(v) * (abs(v) + abs(w)))


def test_the_quadratic_form_is_gs1():
    """zeta^T term zeta = 2 (v - u) (-sat_a v + sat_G x(k_q)) for random zeta."""
    rng = np.random.default_rng(0)
    s = Theorem1Structure(n=2, psi=1, m=1, w=1, kappa=2, widths=(3, 1), blocks=(2,),
                          generalized_saturation=True)
    G3 = rng.normal(size=(2 * s.a, s.nbar))
    sat_a, sat_G = np.array([0.3]), rng.normal(size=(1, 2))
    T = np.asarray(generalized_sector_term(s, jnp.asarray(G3), sat_a, sat_G, s.L8))
    for _ in range(5):
        zeta = rng.normal(size=s.nbar)
        v, u, x_held = G3[s.a - 1] @ zeta, G3[2 * s.a - 1] @ zeta, s.L8 @ zeta
        want = 2 * (v - u) * (-sat_a[0] * v + sat_G[0] @ x_held)
        assert zeta @ T @ zeta == pytest.approx(want, rel=1e-10, abs=1e-12)


def test_generalized_certifies_where_the_local_sector_cannot(certs):
    assert not certs["model"].verified
    cert = certs["generalized"]
    assert cert.verified and cert.sound, cert.message
    assert cert.ellipsoid.area > 1.0  # the local sector's best here is 0.99 (delta_rho 0.5)
    st_ = cert.settings
    assert st_["saturation_mode"] == "generalized" and len(st_["saturation_b0"]) == 1
    relies = cert.claim["relies_on"]
    assert relies["saturation_b0"] == st_["saturation_b0"] and relies["output_lines"]
    rounds = cert.solver["saturation_rounds"]
    assert len(rounds) == cert.timings["solves"] >= 1
    assert min(r["objective"] for r in rounds if r["status"] == "verified") == cert.objective


def test_logdet_moves_b0_and_the_ellipse_together(net):
    """"logdet": one majorization over log det and b0 at once; every solve listed with its b0,
    the volume never shrinks, the certificate records the b0 of its own step, re-checks, and is
    no smaller than the trace-objective rounds' ellipse at the same settings. At delta_rho 2
    (b0 binds there; at WIDE the first step is already the optimum)."""
    with jax.enable_x64(True):
        loop = pendulum(profile="sound", with_sector=True)
        cert, trace = (certify_event_triggered(loop, net, delta_rho=2.0, saturation="generalized",
                                               objective=objective, **ETC)
                       for objective in ("logdet", "trace"))
    assert cert.verified and cert.sound, cert.message
    rounds, steps = cert.solver["saturation_rounds"], cert.solver["mm_history"]
    assert len(rounds) == len(steps) == cert.timings["solves"] >= 3
    assert len({tuple(np.ravel(r["b0"])) for r in rounds}) >= 3  # b0 moved at each step
    accepted = [steps[0]["logdet_P1"]] + [h["logdet_P1"] for h in steps[1:] if h["accepted"]]
    assert all(b < a for a, b in zip(accepted, accepted[1:]))
    assert cert.objective == pytest.approx(accepted[-1], abs=0.0)
    best = next(r for r in rounds if r["objective"] == cert.objective)
    assert np.ravel(cert.settings["saturation_b0"]).tolist() == np.ravel(best["b0"]).tolist()
    doc = cert.to_json_dict()
    assert check_certificate(Certificate.from_json_dict(doc), net, doc=doc).ok
    assert cert.ellipsoid.area >= trace.ellipsoid.area


def test_the_premise_gs2_holds_at_sampled_held_states(certs, net):
    """At states of the ellipse inside the region: |sat_a v - sat_G x| <= tau u_max, and with
    it (gs1): 2 (v - sat v)(tau sat v - sat_a v + sat_G x) >= 0."""
    cert = certs["generalized"]
    P1 = np.asarray(cert.P1)
    rng = np.random.default_rng(1)
    L = np.linalg.cholesky(np.linalg.inv(P1))
    d = rng.normal(size=(20000, 2))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x = (rng.uniform(size=(20000, 1)) ** 0.5 * d) @ L.T  # in x^T P1 x <= 1, boundary included
    x = np.vstack([x, d @ L.T])
    W1 = np.asarray(net.weights[0])
    x = x[np.all(np.abs(x @ W1.T) <= WIDE, axis=1)]
    assert len(x) > 1000
    with jax.enable_x64(True):
        v = np.asarray(preactivations(net, jnp.asarray(x))[-1])[:, 0]
    var = cert.variables
    tau, sat_a, sat_G = float(np.asarray(var["gamma"])[-1]), float(var["sat_a"][0]), np.asarray(var["sat_G"])[0]
    lhs = np.abs(sat_a * v - x @ sat_G)
    assert np.all(lhs <= tau * U_MAX * (1 + 1e-9))
    assert np.max(np.abs(v)) > U_MAX  # the saturation is active on the ellipse
    u = np.clip(v, -U_MAX, U_MAX)
    assert np.all(2 * (v - u) * (tau * u - sat_a * v + x @ sat_G) >= -1e-12)


def test_the_weakest_controller_bounds_what_the_premise_allows(certs, net):
    """weakest_controller: alpha and G are sat_a / tau and sat_G / tau, and its premise (a
    fraction of u_max, at most 1) bounds |alpha v - G x| at sampled states of the ellipse in the
    region, within 20 % of the largest sampled value (the lines are CROWN's, not exact); the
    phrase says the same, and a certificate with the local sector has none."""
    cert = certs["generalized"]
    (w,) = weakest_controller(cert)
    var = cert.variables
    tau = float(np.asarray(var["gamma"])[-1])
    assert w["alpha"] == pytest.approx(float(var["sat_a"][0]) / tau, rel=1e-12)
    assert w["G"] == pytest.approx((np.asarray(var["sat_G"])[0] / tau).tolist(), rel=1e-12)
    assert 0.0 < w["premise"] <= 1.0 + 1e-9
    P1 = np.asarray(cert.P1)
    rng = np.random.default_rng(2)
    d = rng.normal(size=(20000, 2))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    x = (rng.uniform(size=(20000, 1)) ** 0.5 * d) @ np.linalg.cholesky(np.linalg.inv(P1)).T
    x = x[np.all(np.abs(x @ np.asarray(net.weights[0]).T) <= WIDE, axis=1)]
    v = np.asarray(preactivations(net, jnp.asarray(x))[-1])[:, 0]
    sampled = np.max(np.abs(w["alpha"] * v - x @ np.asarray(w["G"]))) / U_MAX
    assert sampled <= w["premise"] * (1 + 1e-9) and sampled >= 0.8 * w["premise"]
    text = weakest_controller_text(cert)
    assert text.startswith(f"u = {w['alpha']:.2g} v - [") and f"{100 * w['premise']:.1f} %" in text
    assert weakest_controller(certs["model"]) is None and weakest_controller_text(
        certs["model"]) is None
    doc = cert.to_json_dict()
    del doc["settings"]["output_lines"]  # a hand-edited file: no phrase, no error
    assert weakest_controller(Certificate.from_json_dict(doc)) is None


def test_certify_prints_the_weakest_controller(net, tmp_path, capsys):
    """certify's line is the file's weakest_controller_text with the generalized saturation;
    with the local sector there is no line."""
    save_weights(net, tmp_path / "w.npz")
    for sat in ("generalized", "model"):
        code, out, err = run_cli(capsys, "certify", "--scheme", "etc", "--with-sector",
                                 "--saturation", sat,
                                 "--weights", str(tmp_path / "w.npz"), "--delta-rho",
                                 str(WIDE if sat == "generalized" else 0.3),
                                 "--vartheta-max", "2", "--saturation-rounds", "2",
                                 "--json", str(tmp_path / "c.json"))
        assert code == 0, out + err
        lines = [t for t in out.splitlines() if t.startswith("weakest controller (gs1): ")]
        doc = json.loads((tmp_path / "c.json").read_text())
        if sat == "model":
            assert lines == []
        else:
            text = weakest_controller_text(Certificate.from_json_dict(doc))
            assert lines == [f"weakest controller (gs1): {text}"]


def test_the_file_is_rechecked_and_b0_is_needed(certs, net, tmp_path, capsys):
    doc = certs["generalized"].to_json_dict()
    report = check_certificate(Certificate.from_json_dict(doc), net, doc=doc)
    assert report.ok, report.failures
    assert "gs_upper" in report.lmi_max_eig and "gs_lower" in report.lmi_max_eig
    edited = json.loads(json.dumps(doc))
    del edited["settings"]["saturation_b0"]
    report = check_certificate(Certificate.from_json_dict(edited), net, doc=edited)
    assert not report.ok and "saturation_b0" in " ".join(report.failures)
    edited = json.loads(json.dumps(doc))
    edited["variables"]["sat_G"] = (10 * np.asarray(doc["variables"]["sat_G"])).tolist()
    report = check_certificate(Certificate.from_json_dict(edited), net, doc=edited)
    assert not report.ok
    # and by the CLI
    save_weights(net, tmp_path / "w.npz")
    (tmp_path / "c.json").write_text(json.dumps(doc))
    code, out, err = run_cli(capsys, "check", str(tmp_path / "c.json"), "--weights",
                             str(tmp_path / "w.npz"))
    assert code == 0, out + err


def test_one_round_at_a_given_b0_is_one_solve(net):
    with jax.enable_x64(True):
        loop = pendulum(profile="sound", with_sector=True)
        cert = certify_event_triggered(loop, net, delta_rho=WIDE, saturation="generalized",
                                       saturation_b0=0.05, saturation_rounds=1, **ETC)
    assert cert.timings["solves"] == 1
    assert cert.settings["saturation_b0"] == [0.05]
    assert cert.solver["saturation_rounds"][0]["b0"] == 0.05


def test_refusals(net):
    with jax.enable_x64(True):
        loop = pendulum(profile="sound", with_sector=True)
        with pytest.raises(SettingError, match="generalized"):
            certify_time_triggered(loop, net, delta_rho=0.3, saturation="generalized")
        with pytest.raises(SettingError, match="generalized"):
            certify_self_triggered(loop, net, delta_rho=0.3, s_max=2, saturation="generalized")
        with pytest.raises(SettingError, match="profile='sound'"):
            build_event_triggered(pendulum(profile="paper"), net, delta_rho=0.3,
                                  profile="paper", saturation="generalized", **ETC)
        with pytest.raises(SettingError, match="saturation_b0 > 0"):
            build_event_triggered(loop, net, delta_rho=0.3, saturation="generalized",
                                  saturation_b0=-1.0, **ETC)
    with pytest.raises(SettingError, match="saturation_rounds"):
        solve_rounds(lambda b0: None, U_MAX, rounds=0)
    with pytest.raises(SettingError, match="saturation_b0"):
        check_b0([1.0, 2.0], 1)


def test_the_proof_trace_says_it_is_not_built(certs, net):
    with jax.enable_x64(True), pytest.raises(SettingError, match="generalized"):
        proof_trace_event_triggered(certs["generalized"], pendulum(profile="sound", with_sector=True),
                                    net, np.array([0.01, 0.0]), 1, 4)


@pytest.mark.parametrize("argv, fragment", [
    (("--scheme", "stc", "--saturation", "generalized"), "--saturation"),
    (("--scheme", "etc", "--profile", "paper", "--saturation", "generalized"), "--saturation"),
    (("--scheme", "etc", "--saturation", "generalized", "--saturation-rounds", "0"),
     "--saturation-rounds"),
])
def test_cli_refusals(argv, fragment, tmp_path, net, capsys):
    save_weights(net, tmp_path / "w.npz")
    code, out, err = run_cli(capsys, "certify", *argv, "--weights", str(tmp_path / "w.npz"),
                             "--delta-rho", "0.3")
    assert code == 2
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1 and fragment in lines[0], err
