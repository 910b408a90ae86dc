"""Per-neuron region radii: ``delta_rho`` as one radius ``p_bar_j`` per first-layer neuron
(issue 11, item 2). Equal radii give the shared-radius certificate; a per-neuron certificate
is recorded, re-checked and validated as any other; bad radii are refused."""

import json

import jax
import numpy as np
import pytest

from jaxverify import Certificate, check_certificate, network_from_weights, pendulum
from jaxverify.certificates import certify_event_triggered, region_radii_from_ellipsoid
from jaxverify.errors import SettingError, ShapeError
from jaxverify.validation import validate_certificate
from tests.helpers import lqr_weights

ETC = dict(vartheta_min=1, vartheta_max=3, eps1=0.003, eps2=0.002, xi_ratio=0.1)


def _net():
    return network_from_weights([np.asarray(w, np.float64) for w in lqr_weights(widths=(4, 4))],
                                u_max=0.7)


def test_equal_radii_are_the_shared_radius(x64):
    loop, net = pendulum(with_sector=True), _net()
    shared = certify_event_triggered(loop, net, delta_rho=0.3, **ETC)
    vector = certify_event_triggered(loop, net, delta_rho=[0.3] * 4, **ETC)
    assert shared.verified and vector.verified
    assert vector.settings["delta_rho"] == [0.3] * 4
    np.testing.assert_allclose(vector.variables["P"], shared.variables["P"], rtol=1e-9)


def test_a_per_neuron_certificate_is_checked_and_validated(x64):
    loop, net = pendulum(with_sector=True), _net()
    radii = [0.2, 0.3, 0.4, 0.25]
    cert = certify_event_triggered(loop, net, delta_rho=radii, **ETC)
    assert cert.verified and cert.sound
    assert cert.claim["relies_on"]["delta_rho"] == radii
    again = Certificate.from_json_dict(json.loads(json.dumps(cert.to_json_dict())))
    assert check_certificate(again, net).ok
    report = validate_certificate(again, loop, net, key=jax.random.key(0), samples=500,
                                  steps=300, grid=0, falsify=False)
    assert report.monte_carlo.samples == 500
    assert "preactivation" not in " ".join(report.failures)


@pytest.mark.parametrize("radii, error, fragment", [
    ([0.3, 0.3, 0.3], ShapeError, "expected delta_rho a number or 4 radii"),
    ([0.3, -0.1, 0.3, 0.3], SettingError, "finite radii > 0"),
    ([0.3, float("nan"), 0.3, 0.3], SettingError, "finite radii > 0"),
    ([], SettingError, "finite radii > 0"),
])
def test_bad_radii_are_refused(x64, radii, error, fragment):
    with pytest.raises(error, match=fragment.replace("(", r"\(")):
        certify_event_triggered(pendulum(with_sector=True), _net(), delta_rho=radii, **ETC)


def test_radii_from_ellipsoid_follow_its_extent():
    W1 = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    P1 = np.diag([4.0, 1.0])  # semi-axes 0.5 along x1 and 1 along x2
    radii = region_radii_from_ellipsoid(W1, P1, top=0.3)
    extent = np.array([0.5, 1.0, np.sqrt(1.25)])
    np.testing.assert_allclose(radii, extent * 0.3 / extent.max(), rtol=1e-12)


def test_refine_region_radii_re_solves_and_keeps_the_best():
    """A fake certify function: the area grows with the smallest radius until it fails."""
    from jaxverify.certificates import Ellipsoid, refine_region_radii
    from jaxverify.sdp import Status

    W1 = np.array([[1.0, 0.0], [0.0, 1.0]])
    calls = []

    def certify(radii):
        calls.append(np.broadcast_to(np.asarray(radii, float), (2,)).copy())
        k = len(calls)
        P1 = np.diag([1.0 / k, 4.0])  # wider along x1 each round
        status = Status.VERIFIED if k < 3 else Status.INFEASIBLE
        return Certificate("event_triggered", "sound", status,
                           ellipsoid=Ellipsoid(P1) if status is Status.VERIFIED else None)

    result = refine_region_radii(certify, W1, 0.2, rounds=4)
    assert len(calls) == 3  # stops at the first failure
    assert [t["verified"] for t in result.trace] == [True, True, False]
    np.testing.assert_allclose(calls[1], [0.2, 0.1])  # extents (1, 0.5), largest kept at 0.2
    assert result.best is result.certificates[1]
    with pytest.raises(SettingError, match="rounds"):
        refine_region_radii(certify, W1, 0.2, rounds=-1)
