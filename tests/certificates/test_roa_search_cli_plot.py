"""The delta_rho search (on a synthetic volume curve), the ``certify`` command line, plot_roa."""

import json

import jax
import numpy as np
import pytest

from tests.helpers import lqr_weights, run_cli
from jaxverify.certificates import Certificate, Ellipsoid, Status
from jaxverify.certificates import largest_certified_roa
from jaxverify.cli import EXIT_USAGE
from jaxverify.errors import SettingError
from jaxverify.plots import plot_roa

BOUNDARY, PEAK = 0.5, 0.3


def fake_certificate(delta_rho: float) -> Certificate:
    """Verified for delta_rho < BOUNDARY with area ~ delta_rho (0.6 - delta_rho), peak at 0.3."""
    if delta_rho >= BOUNDARY:
        return Certificate("fake", "sound", Status.INFEASIBLE, settings={"delta_rho": delta_rho})
    area = delta_rho * (0.6 - delta_rho)
    r = np.sqrt(area / np.pi)
    return Certificate("fake", "sound", Status.VERIFIED, ellipsoid=Ellipsoid(np.eye(2) / r**2),
                       settings={"delta_rho": delta_rho, "n": 2})


@pytest.mark.parametrize("lo, hi", [(0.05, 0.9), (0.05, 0.45)])
def test_search_finds_the_peak_within_tolerance(lo, hi):
    calls = []
    result = largest_certified_roa(lambda r: calls.append(r) or fake_certificate(r), lo, hi,
                                   tol=0.005)
    assert result.best is not None and result.best.verified
    assert abs(result.best.settings["delta_rho"] - PEAK) <= 0.01
    assert result.tol_achieved <= 0.005 + 1e-12
    assert len(result.trace) == len(set(calls)) and len(calls) <= 40
    if hi > BOUNDARY:
        assert BOUNDARY - 0.005 <= result.feasible_max < BOUNDARY


def test_search_without_any_certificate_and_bad_interval():
    result = largest_certified_roa(lambda r: fake_certificate(1.0), 0.1, 0.4, tol=0.01)
    assert result.best is None and result.feasible_max is None
    with pytest.raises(SettingError, match="0 < lo < hi"):
        largest_certified_roa(fake_certificate, 0.4, 0.1)


def _lines(ax, label_part):
    return [ln for ln in ax.get_lines() if label_part in str(ln.get_label())]


def test_plot_roa_draws_ellipses_region_and_range_lines(tmp_path):
    """One ellipse per verified certificate (JSON dicts too), on x^T P1 x = 1; one set of
    region lines per distinct delta_rho, on |W1_j x| = delta_rho; the range lines at +-phi;
    the axes hold the largest ellipse; the file is a PNG."""
    W1 = np.random.default_rng(0).normal(size=(6, 2))
    certs = [fake_certificate(0.2), fake_certificate(0.3), fake_certificate(0.9)]  # 0.9: none
    fig = plot_roa(certs + [certs[0].to_json_dict()], tmp_path / "roa.png", W1, phi=0.73)
    ax, = fig.axes
    ellipses = _lines(ax, "fake, sound")
    assert len(ellipses) == 3
    for line, cert in zip(ellipses, [certs[0], certs[1], certs[0]]):
        xy = np.asarray(line.get_xydata())
        P1 = cert.ellipsoid.P1
        np.testing.assert_allclose(np.einsum("ki,ij,kj->k", xy, P1, xy), 1.0, rtol=1e-9)
        assert ax.get_xlim()[1] >= np.abs(xy[:, 0]).max() and ax.get_ylim()[1] >= np.abs(xy[:, 1]).max()
    for delta_rho in (0.2, 0.3):
        region = _lines(ax, f"= {delta_rho:g}$")
        assert region, f"no region lines for delta_rho {delta_rho}"
        xy = np.asarray(region[0].get_xydata())
        assert np.any(np.isclose(np.abs(xy @ W1.T), delta_rho, rtol=1e-9).all(axis=0))
    assert not _lines(ax, "= 0.9$")
    range_lines = [ln for ln in ax.get_lines() if np.allclose(np.abs(ln.get_xdata()), 0.73)]
    assert len(range_lines) == 2
    assert (tmp_path / "roa.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def small_weights(tmp_path):

    from jaxverify.network import network_from_weights, save_weights

    with jax.enable_x64(True):
        save_weights(network_from_weights(lqr_weights()), tmp_path / "net")
    return tmp_path / "net"


def certify(capsys, *argv):
    return run_cli(capsys, "certify", *argv)


def test_cli_single_periodic_json_and_plot(tmp_path, capsys, small_weights):
    js, png = tmp_path / "c.json", tmp_path / "c.png"
    code, out, err = certify(capsys, "--scheme", "periodic", "--weights", str(small_weights),
                             "--with-sector", "--delta-rho", "0.3", "--fallback", "none",
                             "--json", str(js), "--plot", str(png))
    assert code == 0, err
    doc = json.loads(js.read_text())
    assert doc["scheme"] == "time_triggered" and doc["verified"] is True and doc["sound"] is True
    assert doc["settings"]["weights"] == str(small_weights)
    assert "verified" in out and "trace P1" in out
    assert png.stat().st_size > 10_000


def test_cli_grid_writes_json_lines_and_records_bad_points(tmp_path, capsys, small_weights):
    js = tmp_path / "grid.jsonl"
    code, out, _ = certify(capsys, "--scheme", "periodic", "--weights", str(small_weights),
                           "--with-sector", "--grid", "delta_rho=0.2,0.3",
                           "--grid", "delta_sigma=0.97,1.0", "--fallback", "none",
                           "--json", str(js))
    lines = [json.loads(line) for line in js.read_text().splitlines()]
    assert [ln["point"] for ln in lines] == [
        {"delta_rho": 0.2, "delta_sigma": 0.97}, {"delta_rho": 0.2, "delta_sigma": 1.0},
        {"delta_rho": 0.3, "delta_sigma": 0.97}, {"delta_rho": 0.3, "delta_sigma": 1.0}]
    assert "delta_sigma" in lines[0]["error"]  # sound profile rejects sigma < 1 for tanh
    assert lines[1]["certificate"]["verified"] is True
    assert "[4/4]" in out
    assert code == EXIT_USAGE  # some points had bad settings


@pytest.mark.parametrize("argv, flag", [
    (["--grid", "bogus=1,2"], "--grid"),
    (["--grid", "delta_rho"], "--grid"),
    (["--grid", "s_max=2,3"], "s_max"),  # default --scheme etc: s_max is not its setting
    (["--search-delta-rho", "0.5,0.1"], "--search-delta-rho"),
    (["--delta-rho", "-1"], "--delta-rho"),
    (["--vartheta-min", "6"], "--vartheta-min = 6"),
    (["--solver", "NOSUCH"], "NOSUCH"),
    (["--solver-opt", "novalue"], "--solver-opt"),
    (["--eps-margin", "-1"], "eps"),
])
def test_cli_bad_input_exit_2(capsys, small_weights, argv, flag):
    code, _, err = certify(capsys, "--weights", str(small_weights), *argv)
    assert code == EXIT_USAGE
    assert flag in err and "Traceback" not in err
