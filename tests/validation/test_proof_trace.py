"""The proof trace of Theorem 1 (jaxverify.validation.proof_trace) on a sound certificate, on the same
certificate applied to another network, and on the paper-profile negative control.

The negative control: every lower sector rho = 0 admits m = 0, hence u = 0, for which the
pendulum is open-loop unstable; the paper profile (printed R_9, R_10) still certifies it (see
tests/certificates/test_certify.py). Here the network *is* u = 0 (the LQR-like hidden layers,
output layer zero), so that a trajectory from the certified ellipse really diverges (falls to
the downward equilibrium x1 = pi), and the trace must name the summation inequality (82).
"""

import dataclasses

import jax
import numpy as np
import pytest

from jaxverify.sdp import SolverOptions
from jaxverify.certificates import certify_event_triggered
from jaxverify.validation.proof_trace import CHECKS, first_failure, omega_wirtinger, proof_trace_event_triggered
from jaxverify.errors import SettingError
from jaxverify.network import network_from_weights, preactivations
from jaxverify.simulate import rollout
from jaxverify.systems import pendulum
from jaxverify.certificates import trigger_from_certificate
from tests.helpers import lqr_weights

ETC = dict(eps1=0.003, eps2=0.002, vartheta_min=1, vartheta_max=5)
FAST = SolverOptions(fallback=None)
DELTA_RHO = 0.3
STEPS = 400
LEVEL = 0.999  # x0 on the ellipse x^T P1 x = LEVEL
PREMISES = CHECKS[:CHECKS.index("summation_82")]
ANGLES = (0.0, 1.0, 2.5)


def on_ellipse(P1, angle, level=LEVEL):
    L = np.linalg.cholesky(np.linalg.inv(P1))
    return np.sqrt(level) * L @ np.array([np.cos(angle), np.sin(angle)])


@pytest.fixture(scope="module")
def sound():
    with jax.enable_x64(True):
        loop = pendulum(with_sector=True)
        net = network_from_weights(lqr_weights(), u_max=0.7)
        cert = certify_event_triggered(loop, net, delta_rho=DELTA_RHO, options=FAST, **ETC)
    assert cert.verified and cert.sound, cert.message
    return cert, loop, net


@pytest.fixture(scope="module")
def paper_zero_input():
    with jax.enable_x64(True):
        weights = lqr_weights()
        weights[-1] = np.zeros_like(weights[-1])  # u = 0
        loop = pendulum(profile="paper", with_sector=True)
        net = network_from_weights(weights, u_max=None)
        a = sum(net.widths)
        sectors = (np.zeros(a), np.ones(a))
        cert = certify_event_triggered(loop, net, delta_rho=DELTA_RHO, profile="paper",
                                       sectors=sectors, options=FAST, **ETC)
    assert cert.verified, "the paper profile no longer certifies u = 0: see test_certify.py"
    return cert, loop, net, sectors


@pytest.mark.parametrize("vartheta", [1, 3, 5])
@pytest.mark.parametrize("angle", ANGLES)
def test_sound_certificate_trace_has_no_failure(sound, vartheta, angle):
    """Every inequality of the proof holds along trajectories from the ellipse's boundary; the
    simulation is the library's rollout (same states, same transmissions)."""
    cert, loop, net = sound
    x0 = on_ellipse(cert.ellipsoid.P1, angle)
    trace = proof_trace_event_triggered(cert, loop, net, x0, vartheta, STEPS)
    assert trace.first_failure is None, trace.first_failure
    K = -(-STEPS // vartheta) * vartheta
    for name in CHECKS:
        values = trace.checks[name]
        assert values.shape == (K,)
        if name == "V_sampling":  # evaluated at theta_{j+1} - 1 only
            assert np.array_equal(np.flatnonzero(~np.isnan(values)),
                                  np.arange(vartheta - 1, K, vartheta))
        else:
            assert not np.isnan(values).any(), name
    assert trace.V[0] == pytest.approx(LEVEL, rel=1e-12)
    assert np.all(trace.V[::vartheta] <= 1.0) and np.abs(trace.eta[-1]).max() < 1e-2
    with jax.enable_x64(True):
        _, trig, _ = trigger_from_certificate(cert, loop)
        ref = rollout(loop, net, dataclasses.replace(trig, vartheta=vartheta), x0, K)
    np.testing.assert_allclose(trace.eta[:K + 1], np.asarray(ref.eta), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(trace.transmitted[:K], np.asarray(ref.transmitted))
    np.testing.assert_allclose(trace.alpha[:K], np.asarray(ref.alpha), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("vartheta", [1, 5])
def test_certificate_of_another_network_fails_at_86(sound, vartheta):
    """The same certificate for the network with its output layer negated (unstable loop):
    the LMI no longer holds for that network's G, and the trace says so at k = 0."""
    cert, loop, net = sound
    with jax.enable_x64(True):
        other = network_from_weights([*net.weights[:-1], -net.weights[-1]], u_max=net.u_max)
    trace = proof_trace_event_triggered(cert, loop, other, on_ellipse(cert.ellipsoid.P1, 0.0),
                                        vartheta, STEPS)
    assert trace.first_failure is not None
    name, k, value = trace.first_failure
    assert (name, k) == ("per_step_86", 0) and value > 0
    assert np.abs(trace.eta[-1, 0]) > 1.0  # diverged


@pytest.mark.parametrize("angle", ANGLES)
def test_paper_negative_control_fails_at_summation_82(paper_zero_input, angle):
    """The diverging trajectory's first failure is (82) at k = theta_0 = 0: its left side is 0
    (empty sum), its right side 2 zeta^T N_1 Omega with the printed Omega = Col(0, x(0))
    (the factor-2 Omega is 0 there), negative for the certificate's N_1. The premises hold at
    k = 0, and (87) holds at every step (vartheta = vartheta_max, where (ma1) is imposed)."""
    cert, loop, net, sectors = paper_zero_input
    vt = ETC["vartheta_max"]
    x0 = on_ellipse(cert.ellipsoid.P1, angle)
    trace = proof_trace_event_triggered(cert, loop, net, x0, vt, STEPS, sectors=sectors)
    assert abs(trace.eta[-1, 0]) > 2.0  # fell over
    assert trace.V[::vt].max() > 1.0
    name, k, value = trace.first_failure
    assert (name, k) == ("summation_82", 0)
    # by hand, from the library's rollout and network: zeta(0) and the right side of (82)
    n = loop.n
    with jax.enable_x64(True):
        _, trig, _ = trigger_from_certificate(cert, loop)
        ref = rollout(loop, net, dataclasses.replace(trig, vartheta=vt), x0, vt)
        ps = preactivations(net, x0)[:-1]
    eta, x = np.asarray(ref.eta), np.asarray(ref.eta)[:, :n]
    m0 = np.concatenate([np.tanh(np.asarray(p)) for p in ps])
    omega0 = np.asarray(ref.omega)[0]
    ze = np.concatenate([eta[0], m0, omega0, x[0], x[vt], x[0], x.mean(axis=0), x[0]])
    om_paper = np.concatenate([np.zeros(n), x[0]])
    window = {"x": x}
    np.testing.assert_allclose(omega_wirtinger(window, 0, 0, 1.0), om_paper, atol=1e-15)
    np.testing.assert_array_equal(omega_wirtinger(window, 0, 0, 2.0), np.zeros(2 * n))
    rhs = 2.0 * ze @ np.asarray(cert.variables["N1"]) @ om_paper
    assert rhs < -1.0
    assert value == pytest.approx(-rhs, rel=1e-6)
    for premise in PREMISES:
        assert trace.checks[premise][0] <= 0, premise
    assert np.nanmax(trace.checks["per_step_86"]) <= 0
    assert np.nanmax(trace.checks["iqc_range"]) > 0  # later the IQC's range is left too


def test_paper_negative_control_needs_its_sectors(paper_zero_input):
    cert, loop, net, _ = paper_zero_input
    with pytest.raises(SettingError, match="caller-supplied sectors"):
        proof_trace_event_triggered(cert, loop, net, on_ellipse(cert.ellipsoid.P1, 0.0), 5, 10)


def test_bad_input_raises(sound):
    cert, loop, net = sound
    P1 = cert.ellipsoid.P1
    inside = on_ellipse(P1, 0.0)
    with pytest.raises(SettingError, match="ellipse"):
        proof_trace_event_triggered(cert, loop, net, on_ellipse(P1, 0.0, level=1.01), 1, 10)
    with pytest.raises(SettingError, match=r"vartheta in \[1, 5\]"):
        proof_trace_event_triggered(cert, loop, net, inside, 6, 10)
    with pytest.raises(SettingError, match="steps"):
        proof_trace_event_triggered(cert, loop, net, inside, 1, 0)
    with jax.enable_x64(True):
        small = network_from_weights(lqr_weights(widths=(3, 4)), u_max=0.7)
    with pytest.raises(SettingError, match="certified network"):
        proof_trace_event_triggered(cert, loop, small, inside, 1, 10)


def test_first_failure_is_earliest_then_in_proof_order():
    checks = {name: np.full(4, -1.0) for name in CHECKS}
    assert first_failure(checks) is None
    checks["V_sampling"] = np.array([np.nan, 0.5, np.nan, 2.0])
    checks["summation_83"][2] = 3.0
    assert first_failure(checks) == ("V_sampling", 1, 0.5)
    checks["per_step_86"][1] = 1e-3
    checks["iqc_sum"][1] = 0.0  # 0 is not a violation
    assert first_failure(checks) == ("per_step_86", 1, 1e-3)
    checks["lemma1_region"][1] = 7.0
    assert first_failure(checks) == ("lemma1_region", 1, 7.0)
