"""The second plant's example (issue 13, item 2): the system file against its source's
parameters, ``examples/vehicle_lateral.py --quick`` end to end, and the command-line path from
the saved network alone."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

import jaxverify as jv
from jaxverify.cli import main
from tests.helpers import script_env

ROOT = Path(__file__).resolve().parents[1]
SYSTEM = ROOT / "examples" / "vehicle_lateral.toml"
EXAMPLE = ROOT / "examples" / "vehicle_lateral.py"
MATRIX_RTOL = 1e-14  # the file holds the float64 values of the formulas (repr)

# R. Rajamani, Vehicle Dynamics and Control, 2nd ed., Springer 2012, Chapter 3
M, I_Z, L_F, L_R, C_AF, C_AR, V_X = 1573.0, 2873.0, 1.1, 1.58, 80000.0, 80000.0, 30.0
G, MU = 9.81, 1.0


def _from_parameters():
    cf, cr = 2 * C_AF, 2 * C_AR  # per axle
    A = np.array([[-(cf + cr) / (M * V_X), -V_X - (cf * L_F - cr * L_R) / (M * V_X)],
                  [-(cf * L_F - cr * L_R) / (I_Z * V_X), -(cf * L_F**2 + cr * L_R**2) / (I_Z * V_X)]])
    B = np.array([[cf / M], [cf * L_F / I_Z]])
    F = np.array([[-cr / M], [cr * L_R / I_Z]])  # omega = dz(alpha_r) removes rear force
    C = np.array([[-1.0 / V_X, L_R / V_X]])  # alpha_r = (l_r r - v_y) / V_x
    alpha_s = MU * M * G * L_F / (L_F + L_R) / cr
    return A, B, F, C, alpha_s


def test_system_file_matrices_are_the_sources_parameters():
    A, B, F, C, alpha_s = _from_parameters()
    doc = tomllib.loads(SYSTEM.read_text())
    for key, want in zip("ABFC", (A, B, F, C)):
        np.testing.assert_allclose(np.asarray(doc["plant"][key]), want, rtol=MATRIX_RTOL,
                                   atol=0, err_msg=key)
    assert doc["nonlinearity"] == {"kind": "dead_zone",
                                   "width": pytest.approx(alpha_s, rel=MATRIX_RTOL)}
    lo, hi = doc["region"]["nu_range"]
    assert lo == -hi and 2.5 * alpha_s < hi < 3.5 * alpha_s  # "about 3 alpha_s"
    # the loaded plant: the ZOH of (A, [B F]) over Ts, the dead zone of width alpha_s
    system = jv.load_system(str(SYSTEM))
    Ts = doc["Ts"]
    big = np.zeros((4, 4))
    big[:2, :2], big[:2, 2:3], big[:2, 3:] = A, B, F
    E = scipy.linalg.expm(Ts * big)
    plant = system.plant
    for got, want in ((plant.A_Gamma, E[:2, :2]), (plant.B_Gamma, E[:2, 2:3]),
                      (plant.F_Gamma, E[:2, 3:]), (plant.C_Gamma, C)):
        np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=1e-6)
    assert plant.nu_bound == hi
    sector = plant.theta.sector(hi)
    assert sector == pytest.approx((0.0, 1.0 - alpha_s / hi))
    nu = np.linspace(-hi, hi, 101)  # dz(nu) = nu - sat(nu): the rear force 2 C_ar sat(alpha_r)
    np.testing.assert_allclose(np.asarray(plant.theta(nu)), nu - np.clip(nu, -alpha_s, alpha_s),
                               atol=1e-7)
    # rear force frozen at the limit (slope 0): the open loop spins; linear tyre: stable
    assert np.max(np.linalg.eigvals(A + F @ C).real) > 0 > np.max(np.linalg.eigvals(A).real)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("vehicle")
    proc = subprocess.run([sys.executable, str(EXAMPLE), "--quick", "--out", str(out)],
                          capture_output=True, text=True, env=script_env(), timeout=600,
                          cwd=ROOT)
    return out, proc


def test_quick_example_ends_in_a_validated_certificate_or_a_reason(quick_run):
    out, proc = quick_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["quick"] is True and summary["source"].startswith("R. Rajamani")
    expert = summary["expert"]
    assert expert["with_action"] > 0
    assert expert["with_action"] + expert["without_action"] == expert["states"]
    assert sum(expert["statuses"].values()) == expert["without_action"]
    if summary["event_triggered"] is None:  # the measured statement of why none exists
        assert proc.returncode == 1, proc.stdout + proc.stderr
        why = summary["no_certificate"]["at_lowest"]
        assert why["phase1_margin"] > 0 and why["binding"]
        assert summary["no_certificate"]["tried"]["delta_rho"]
        return
    assert proc.returncode == 0, proc.stdout + proc.stderr
    e, v = summary["event_triggered"], summary["validation"]
    assert e["verified"] and e["sound"] and e["check_passed"] and not e["unsound_reasons"]
    assert e["area"] > 0 and e["max_abs_nu"] <= summary["phi"] * (1 + 1e-6)
    assert v["survived"] and v["diverged"] == 0 and v["not_converged"] == 0
    assert v["premise_violations"]["x1_range"] == 0 and v["premise_violations"]["preactivation"] == 0
    assert v["runs"] == summary["settings"]["samples"] * 2  # vartheta 1 and 2
    cert = jv.Certificate.from_json_dict(json.loads((out / "certificate.json").read_text()))
    assert cert.ellipsoid.volume == pytest.approx(e["area"], rel=1e-12)
    # the file passes the re-check that validate and check run (it rebuilds the float64
    # plant from the system file: a plant loaded outside enable_x64 failed it)
    assert main(["check", str(out / "certificate.json")]) == 0
    assert cert.settings["system"]["sha256"] and cert.settings["vartheta_max"] == 2
    for name in ("roa.png", "validation.png", "simulation.png", "network.npz"):
        assert (out / name).stat().st_size > 0, name


@pytest.mark.slow  # one more cold certify (about 30 s): the CLI path, once
def test_cli_certifies_and_validates_from_the_saved_network(quick_run, capsys):
    """``jaxverify certify --system vehicle_lateral.toml --weights network.npz`` gives the
    example's certificate; ``jaxverify validate`` takes it with no --system."""
    out, _ = quick_run
    summary = json.loads((out / "summary.json").read_text())
    if summary["event_triggered"] is None:
        pytest.skip("the quick run found no certificate (its reason is tested above)")
    cmd = summary["cli"][0].split()
    assert cmd[:2] == ["jaxverify", "certify"] and "--system" in cmd
    assert main(cmd[1:]) == 0
    doc = json.loads((out / "cli_certificate.json").read_text())
    assert doc["verified"] and doc["sound"]
    assert doc["settings"]["system"]["name"] == "vehicle_lateral"
    assert doc["area"] == pytest.approx(summary["event_triggered"]["area"], rel=1e-3)
    capsys.readouterr()
    code = main(["validate", "--certificate", str(out / "cli_certificate.json"), "--samples",
                 "100", "--steps", "300", "--grid", "0", "--json", str(out / "cli_val.json"),
                 "--plot", str(out / "cli_val.png")])
    assert code == 0, capsys.readouterr().out
    val = json.loads((out / "cli_val.json").read_text())
    assert val["survived"] and val["premise_violations"]["x1_range"]["count"] == 0
    assert (out / "cli_val.png").stat().st_size > 0
    assert math.isfinite(val["transmissions_mean"])
