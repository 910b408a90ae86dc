"""Certificates end to end on small networks: status, soundness flags, settings, bad input,
objectives, and the negative control (u = 0 admissible must not certify the unstable pendulum).

The small network (conftest ``lqr_net``) is 2-4-4-1 tanh, locally the LQR loop. The loops stack
the pointwise sector IQC on the off-by-one IQC (``with_sector=True``): with the off-by-one IQC
alone the SDPs are infeasible even for these networks (see test_off_by_one_alone_infeasible).
"""

import itertools
import math

import jax
import numpy as np
import pytest

from tests.helpers import lqr_weights
from jaxverify.certificates import validity
from jaxverify.certificates import Certificate, Status
from jaxverify.sdp import SolverOptions
from jaxverify.certificates import build_event_triggered, certify_event_triggered
from jaxverify.certificates import solve_problem
from jaxverify.certificates import build_time_triggered, certify_time_triggered
from jaxverify.errors import SettingError, SolverError, UnsoundSettingError
from jaxverify.systems import pendulum

ETC = dict(eps1=0.003, eps2=0.002, vartheta_min=1, vartheta_max=5)
FAST = SolverOptions(fallback=None)  # no SCS fallback: a failure is a status, quickly
DELTA_RHO = 0.3


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def _assert_verified(cert: Certificate) -> None:
    assert cert.status is Status.VERIFIED, cert.message
    assert cert.verified
    assert np.linalg.eigvalsh(cert.P1).min() > 0
    strict = [k for k in cert.lmi_max_eig if k.startswith(("ma1", "time_triggered"))]
    assert strict, cert.lmi_max_eig
    assert all(cert.lmi_max_eig[k] < 0 for k in strict), cert.lmi_max_eig
    assert all(v <= 0 for v in cert.lmi_max_eig.values()), cert.lmi_max_eig
    assert all(v > 0 for k, v in cert.variable_margins.items()
               if k in ("P", "T1", "T2", "Xi1", "Xi2")), cert.variable_margins


@pytest.fixture(scope="module")
def etc_sound():

    from jaxverify.network import network_from_weights

    with jax.enable_x64(True):
        net = network_from_weights(lqr_weights(), u_max=0.7)
        return certify_event_triggered(pendulum(with_sector=True), net, delta_rho=DELTA_RHO,
                                       options=FAST, **ETC)


def test_etc_sound_is_verified_and_sound(etc_sound):
    cert = etc_sound
    _assert_verified(cert)
    assert cert.sound, cert.unsound_reasons
    assert cert.scheme == "event_triggered" and cert.profile == "sound"
    s = cert.settings
    for key in ("scheme", "profile", "delta_rho", "delta_sigma", "vartheta_min", "vartheta_max",
                "eps1", "eps2", "mu", "g", "n", "objective", "u_max", "saturation", "iqc",
                "solver", "weights", "intersample_steps", "alpha_update"):
        assert key in s, key
    assert s["alpha_update"] == "reset"  # Remark 1's alpha >= 0 needs the post-reset beta
    assert s["saturation"] == "modelled" and s["a"] == 9  # 4 + 4 hidden + 1 saturation
    assert s["iqc"][0]["filter"] == "slope"
    assert cert.ellipsoid is not None and cert.ellipsoid.area > 0


def test_xi_ratio_saves_transmissions_and_stays_verified(etc_sound):
    """Theorem 1 with Xi_1 >= Xi_2 (``xi_ratio=1``): verified and sound. From the boundary of
    each certified ellipse, at vartheta = 1, the trigger of the certificate without the
    constraint fires at almost every check (the trace objective makes Xi_2 >> Xi_1), the one
    with it at fewer than half as many; every trajectory converges."""

    from jaxverify.network import network_from_weights
    from jaxverify.simulate import rollout_batch
    from jaxverify.triggers import DynamicEventTrigger

    net = network_from_weights(lqr_weights(), u_max=0.7)
    loop = pendulum(with_sector=True)
    cert = certify_event_triggered(loop, net, delta_rho=DELTA_RHO, options=FAST, xi_ratio=1.0,
                                   **ETC)
    _assert_verified(cert)
    assert cert.sound and cert.settings["xi_ratio"] == 1.0 and "xi_ratio" in cert.lmi_max_eig
    steps, mean = 400, {}
    for name, c in (("free", etc_sound), ("ratio", cert)):
        lam, vec = np.linalg.eigh(c.P1)
        ang = np.linspace(0.0, 2.0 * np.pi, 16, endpoint=False)
        x0 = 0.999 * (vec @ (np.stack([np.cos(ang), np.sin(ang)]) / np.sqrt(lam)[:, None])).T
        trig = DynamicEventTrigger(1, ETC["eps1"], ETC["eps2"], 0.05, 500.0, c.variables["Xi1"],
                                   c.variables["Xi2"])
        s = rollout_batch(loop, net, trig, x0, steps, summary=True)
        assert np.all(np.asarray(s.converged)), name
        mean[name] = float(np.mean(np.asarray(s.transmissions)))
    assert mean["free"] > 0.9 * steps and mean["ratio"] < 0.5 * mean["free"], mean


def test_certificate_json_round_trip(etc_sound):
    doc = etc_sound.to_json_dict()
    back = Certificate.from_json_dict(doc)
    assert back.status is etc_sound.status and back.settings == doc["settings"]
    np.testing.assert_array_equal(back.P1, etc_sound.P1)
    assert doc["trace_P1"] == pytest.approx(float(np.trace(etc_sound.P1)))


def test_sound_imposes_both_vartheta_ends_and_intersample_range(lqr_net):
    prob = build_event_triggered(pendulum(with_sector=True), lqr_net, delta_rho=DELTA_RHO, **ETC)
    names = prob.lmi_names()
    for vt in (1, 5):
        for i in (1, 2):
            assert f"ma1_i{i}[vartheta={vt}]" in names
    assert [n for n in names if n.startswith("range")] == \
        ["range"] + [f"range[step={i}]" for i in range(1, 5)]
    assert sum(n.startswith("region_") for n in names) == 4
    assert prob.settings["varthetas_imposed"] == [1, 5]
    paper = build_event_triggered(pendulum(profile="paper"), lqr_net, delta_rho=DELTA_RHO,
                                  profile="paper", **ETC)
    assert [n for n in paper.lmi_names() if n.startswith("ma1")] == \
        ["ma1_i1[vartheta=5]", "ma1_i2[vartheta=5]"]
    assert [n for n in paper.lmi_names() if n.startswith("range")] == ["range"]


def test_paper_profile_lists_every_choice(lqr_net_sat):
    prob = build_event_triggered(pendulum(profile="paper"), lqr_net_sat, delta_rho=DELTA_RHO,
                                 delta_sigma=0.97, profile="paper", **ETC)
    text = "\n".join(prob.unsound_reasons)
    for fragment in ("delta_sigma = 0.97", "radius rule", "vartheta_max = 5 only",
                     "saturation u_max=0.7 not modelled", "R_9, R_10 as printed",
                     validity.GAP_INTERSAMPLE, "off-by-one IQC filter"):
        assert fragment in text, (fragment, text)
    assert prob.settings["saturation"] == "ignored" and prob.settings["a"] == 8
    assert prob.settings["iqc"][0]["filter"] == "sector"


def test_paper_profile_certificate_is_not_sound(lqr_net):
    cert = certify_event_triggered(pendulum(profile="paper", with_sector=True), lqr_net,
                                   delta_rho=DELTA_RHO, delta_sigma=1.0, profile="paper",
                                   options=FAST, **ETC)
    assert not cert.sound and cert.unsound_reasons
    assert cert.to_json_dict()["sound"] is False


def test_sound_profile_rejects_sigma_below_the_activation(lqr_net):
    with pytest.raises(UnsoundSettingError, match=r"delta_sigma = 0.97 .* bound 1"):
        build_event_triggered(pendulum(), lqr_net, delta_rho=DELTA_RHO, delta_sigma=0.97, **ETC)
    with pytest.raises(UnsoundSettingError, match="delta_sigma"):
        build_time_triggered(pendulum(), lqr_net, delta_rho=DELTA_RHO, delta_sigma=0.99)
    wider = build_event_triggered(pendulum(), lqr_net, delta_rho=DELTA_RHO, delta_sigma=1.03,
                                  **ETC)
    assert wider.settings["sigma_used_max"] == pytest.approx(1.03) and not wider.unsound_reasons


def test_sound_profile_flags_a_sector_valued_filter_and_ignored_saturation(lqr_net_sat):
    prob = build_event_triggered(pendulum(profile="paper"), lqr_net_sat, delta_rho=DELTA_RHO,
                                 saturation="ignore", **ETC)
    text = "\n".join(prob.unsound_reasons)
    assert "slope range" in text and "saturation u_max=0.7 not modelled" in text


@pytest.mark.parametrize("kwargs, exc, pattern", [
    (dict(vartheta_min=4, vartheta_max=2), SettingError, "vartheta_min <= vartheta_max"),
    (dict(vartheta_min=0), SettingError, "vartheta_min"),
    (dict(vartheta_max=2.5), SettingError, "vartheta_max an integer"),
    (dict(delta_rho=0.0), SettingError, "delta_rho"),
    (dict(delta_rho=-0.1), SettingError, "delta_rho"),
    (dict(delta_rho=float("nan")), SettingError, "delta_rho"),
    (dict(eps1=1.5), SettingError, "eps1"),
    (dict(eps2=-0.1), SettingError, "eps2"),
    (dict(mu=0.9, g=2.0), SettingError, "1 - mu - 1/g"),
    (dict(g=0.0), SettingError, "g finite"),
    (dict(profile="fast"), SettingError, "profile"),
    (dict(objective="volume"), SettingError, "objective"),
    (dict(saturation="clip"), SettingError, "saturation"),
    (dict(options=SolverOptions(solver="NOSUCH")), SolverError, "NOSUCH"),
])
def test_bad_settings_raise_naming_the_setting(lqr_net, kwargs, exc, pattern):
    args = dict(delta_rho=DELTA_RHO, **ETC)
    args.update(kwargs)
    with pytest.raises(exc, match=pattern):
        certify_event_triggered(pendulum(), lqr_net, **args)


def test_time_triggered_baseline_verified(lqr_net_sat):
    cert = certify_time_triggered(pendulum(with_sector=True), lqr_net_sat, delta_rho=DELTA_RHO,
                                  options=FAST)
    _assert_verified(cert)
    assert cert.sound and set(cert.variables) == {"P", "gamma", "lam"}
    assert cert.settings["vartheta_max"] == 1


def test_logdet_never_shrinks_the_volume(lqr_net):
    prob = build_time_triggered(pendulum(with_sector=True), lqr_net, delta_rho=0.5,
                                objective="logdet")
    trace_cert = solve_problem(prob, "trace", FAST)
    cert = solve_problem(prob, "logdet", FAST, logdet_max_iter=4)
    _assert_verified(cert)
    history = cert.solver["mm_history"]
    assert history[0]["step"] == 0 and len(history) >= 2
    accepted = [h["logdet_P1"] for h in history if h["step"] == 0 or h.get("accepted")]
    assert all(b <= a for a, b in itertools.pairwise(accepted))  # log det P1 never increases
    assert cert.ellipsoid.volume >= trace_cert.ellipsoid.volume * (1 - 1e-9)
    assert cert.objective == pytest.approx(math.log(np.linalg.det(cert.P1)))


def test_off_by_one_alone_infeasible(lqr_net):
    """Recorded finding: with only the off-by-one IQC (no pointwise sector) the baseline is
    infeasible even for the LQR-like network; stacking the sector IQC makes it feasible."""
    cert = certify_time_triggered(pendulum(), lqr_net, delta_rho=DELTA_RHO, options=FAST)
    assert not cert.verified
    assert certify_time_triggered(pendulum(with_sector=True), lqr_net, delta_rho=DELTA_RHO,
                                  options=FAST).verified


PAPER_THEOREM1_UNSOUND = (
    "FINDING: Theorem 1 with the printed R_9, R_10 (profile='paper') certifies the open-loop "
    "unstable pendulum (rho = 0 admits u = 0), at every vartheta and with either IQC filter; "
    "with the corrected R_9, R_10 (profile='sound') it does not")


@pytest.mark.parametrize("kind, profile", [
    ("time_triggered", "sound"), ("time_triggered", "paper"), ("event_triggered", "sound"),
    pytest.param("event_triggered", "paper",
                 marks=pytest.mark.xfail(strict=True, reason=PAPER_THEOREM1_UNSOUND)),
])
def test_negative_control_zero_lower_sector_is_not_certified(lqr_net, kind, profile):
    """rho = 0 for every neuron admits m = 0, hence u = 0: the open-loop pendulum is unstable,
    so no certificate may verify (DESIGN item 10: a kind that certifies this is broken).

    The paper profile of Theorem 1 does certify it (strict xfail: the day it stops, look why).
    """
    loop = pendulum(profile=profile, with_sector=True)
    base = build_time_triggered if kind == "time_triggered" else build_event_triggered
    kwargs = {} if kind == "time_triggered" else ETC
    probe = base(loop, lqr_net, delta_rho=DELTA_RHO, profile=profile, **kwargs)
    a = probe.settings["a"]
    sigma = np.full(a, 1.0)
    fn = certify_time_triggered if kind == "time_triggered" else certify_event_triggered
    cert = fn(loop, lqr_net, delta_rho=DELTA_RHO, profile=profile, sectors=(np.zeros(a), sigma),
              options=FAST, **kwargs)
    assert not cert.verified, f"NEGATIVE CONTROL CERTIFIED by {kind}/{profile}: {cert.settings}"


def test_negative_control_self_triggered_if_available(lqr_net):
    st = pytest.importorskip("jaxverify.certificates.self_triggered")
    fn = getattr(st, "certify_self_triggered", None)
    if fn is None:
        pytest.skip("certify_self_triggered not written yet")
    import inspect

    if "sectors" not in inspect.signature(fn).parameters:
        pytest.skip("certify_self_triggered takes no sector override")
    probe = build_time_triggered(pendulum(with_sector=True), lqr_net, delta_rho=DELTA_RHO)
    a = probe.settings["a"]
    cert = fn(pendulum(with_sector=True), lqr_net, delta_rho=DELTA_RHO, eps1=0.8, eps2=0.6,
              s_max=10, sectors=(np.zeros(a), np.ones(a)), options=FAST)
    assert not cert.verified, "NEGATIVE CONTROL CERTIFIED by self_triggered"


def test_intersample_bounds_are_sound():
    """|nu(theta + i)| <= |C A^i x| + r_i for every held input and omega within their bounds."""
    loop = pendulum()
    plant = loop.plant
    u_b, w_b = 0.7, validity.omega_bound(plant)
    assert w_b == pytest.approx(0.73 - math.sin(0.73))
    steps = 5
    rows, bounds = validity.intersample_bounds(plant, steps, u_b, w_b)
    r = plant.nu_bound - bounds[:, 0]
    assert r[0] == 0.0 and r[1] == 0.0 and np.all(np.diff(r[1:]) > 0)
    A, B, F, C = (np.asarray(getattr(plant, k)) for k in ("A_Gamma", "B_Gamma", "F_Gamma",
                                                           "C_Gamma"))
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.normal(size=2) * [0.5, 3.0]
        u = rng.uniform(-u_b, u_b, size=1)
        xs = x.copy()
        for i in range(steps):
            nu = float((C @ xs)[0])
            assert abs(nu) <= abs(float(rows[i, 0] @ x)) + r[i] + 1e-12
            xs = A @ xs + B @ u + F @ rng.uniform(-w_b, w_b, size=1)


def test_omega_bound_unknown_nonlinearity_is_a_reason(lqr_net):
    import dataclasses

    loop = pendulum(with_sector=True)
    plant = dataclasses.replace(loop.plant, theta=lambda nu: nu - np.sin(nu))
    loop = dataclasses.replace(loop, plant=plant)
    prob = build_event_triggered(loop, lqr_net, delta_rho=DELTA_RHO, **ETC)
    text = "\n".join(prob.unsound_reasons)
    assert validity.GAP_INTERSAMPLE in text and "not checked" in text


def _variant(net, output_scale):
    """``net`` with its output layer scaled: -1 flips the sign (u = +K x destabilises), 0 gives
    the zero controller (the open-loop pendulum, unstable)."""
    from jaxverify.network import network_from_weights

    weights = [np.asarray(w) for w in net.weights]
    weights[-1] = output_scale * weights[-1]
    return network_from_weights(weights, u_max=net.u_max)


def _certify_kind(kind, loop, net):
    from jaxverify.certificates.self_triggered import certify_self_triggered

    if kind == "time_triggered":
        return certify_time_triggered(loop, net, delta_rho=DELTA_RHO, options=FAST)
    if kind == "event_triggered":
        return certify_event_triggered(loop, net, delta_rho=DELTA_RHO, options=FAST, **ETC)
    return certify_self_triggered(loop, net, delta_rho=DELTA_RHO, eps1=0.8, eps2=0.6, s_max=3,
                                  options=FAST)


@pytest.mark.parametrize("kind", ["time_triggered", "event_triggered", "self_triggered"])
@pytest.mark.parametrize("output_scale", [-1.0, 0.0], ids=["sign_flipped", "zero_controller"])
def test_negative_control_destabilising_networks_are_not_certified(lqr_net, kind, output_scale):
    """Issue 4's negative controls for every sound certificate kind: the network with its
    output sign flipped, and the zero controller on the open-loop unstable pendulum. The same
    call on the unmodified network verifies (so the control tests the loop, not the set-up)."""
    with jax.enable_x64(True):
        loop = pendulum(profile="sound", with_sector=True)
        assert _certify_kind(kind, loop, lqr_net).verified
        cert = _certify_kind(kind, loop, _variant(lqr_net, output_scale))
    assert not cert.verified, f"NEGATIVE CONTROL CERTIFIED by {kind}: {cert.status}"
