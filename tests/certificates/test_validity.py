"""The IQC validity check of the loop a certificate is computed for."""

import jax
import numpy as np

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


def test_a_float32_plant_under_a_float64_filter_is_flagged():
    """A plant built outside enable_x64 keeps float32 matrices; a loop built from it inside
    gets a float64 filter, so only the plant check can tell (the re-check would rebuild the
    float64 plant and refuse the certificate)."""
    from jaxverify.certificates.validity import precision_check
    from jaxverify.system_file import load_system
    from jaxverify.systems import augment, iqc_for

    plant = load_system("pendulum").plant  # outside enable_x64: float32
    with jax.enable_x64(True):
        rounded = augment(plant, iqc_for(plant, ("off_by_one",), "sound"))
        _, iqc_reasons = iqc_check(rounded)
    assert iqc_reasons == ()  # the filter is float64: the IQC check passes
    (reason,) = precision_check(rounded)
    assert "A_Gamma" in reason and "float32" in reason and "enable_x64" in reason


def test_a_system_file_loaded_outside_x64_loops_in_float64_inside():
    """load_system outside enable_x64, .loop() inside: the file's float64 values, parsed again,
    equal to loading it inside, and no precision reason."""
    from jaxverify.certificates.validity import precision_check
    from jaxverify.system_file import load_system

    system = load_system("pendulum")
    assert np.asarray(system.plant.A_Gamma).dtype == np.float32
    with jax.enable_x64(True):
        late = system.loop("sound")
        exact = load_system("pendulum").loop("sound")
    assert np.asarray(late.plant.A_Gamma).dtype == np.float64
    for k in ("A_Gamma", "B_Gamma", "F_Gamma", "C_Gamma"):
        assert np.array_equal(getattr(late.plant, k), getattr(exact.plant, k)), k
    assert np.array_equal(late.A, exact.A)
    assert precision_check(late) == () and precision_check(exact) == ()
