"""The IQC validity check of the loop a certificate is computed for."""

import jax

from jaxverify.certificates.validity import iqc_check
from jaxverify.systems import pendulum


def test_float64_sound_filters_are_valid():
    with jax.enable_x64(True):
        info, reasons = iqc_check(pendulum(profile="sound", with_sector=True))
    assert reasons == ()
    assert [b["name"] for b in info["iqc"]] == ["off_by_one", "sector"]
    assert info["iqc"][0]["filter"] == "slope"


def test_paper_filter_is_flagged_as_sector_valued():
    with jax.enable_x64(True):
        info, reasons = iqc_check(pendulum(profile="paper"))
    assert info["iqc"][0]["filter"] == "sector"
    assert any("does not contain the slope range" in r for r in reasons)


def test_float32_rounding_is_flagged_with_the_fix():
    """float32 rounds l_s = 1 - cos(0.73) below the true slope bound: flagged, with the fix."""
    _, reasons = iqc_check(pendulum(profile="sound"))
    assert len(reasons) == 1 and "enable_x64" in reasons[0]
