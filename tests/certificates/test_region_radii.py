"""Per-neuron region radii: ``delta_rho`` as one radius ``p_bar_j`` per first-layer neuron
(issue 11, item 2). Equal radii give the shared-radius certificate; a per-neuron certificate
is recorded, re-checked and validated as any other; bad radii are refused."""

import json

import jax
import numpy as np
import pytest

from jaxverify import Certificate, check_certificate, network_from_weights, pendulum
from jaxverify.certificates import certify_event_triggered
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
