"""`jaxverify validate` end to end on a hand-built certificate of a small stable loop."""

import importlib.util
import json

import numpy as np
import pytest
import scipy.linalg as sla

from jaxverify.certificates import Certificate
from jaxverify.cli import EXIT_USAGE, main
from jaxverify.network import network_from_weights, save_weights
from jaxverify.systems import pendulum


def _lqr(A, B, iters=20000):
    P, Q, R = np.eye(2), np.diag([100.0, 10.0]), np.eye(1)
    for _ in range(iters):
        K = np.linalg.solve(B.T @ P @ B + R, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


def _stable_certificate(tmp_path, flipped=False, u_max=None, x1_reach=0.1, name="cert.json"):
    """A certificate file for the LQR-controlled pendulum: its Lyapunov ellipse, |x1| <=
    ``x1_reach`` (``flipped``: the same file for the destabilising network u = +K x;
    ``u_max``: the network saturated there)."""
    loop = pendulum()
    A, B = np.asarray(loop.plant.A_Gamma), np.asarray(loop.plant.B_Gamma)
    K = _lqr(A, B)
    P_lyap = sla.solve_discrete_lyapunov((A - B @ K).T, np.eye(2))
    P1 = P_lyap * np.linalg.inv(P_lyap)[0, 0] / x1_reach**2  # ellipse with |x1| <= x1_reach
    P = np.zeros((3, 3))
    P[:2, :2], P[2, 2] = P1, 1e-6
    weights = tmp_path / "net"
    save_weights(network_from_weights([K if flipped else -K]), weights)
    settings = {"n": 2, "eps1": 0.003, "eps2": 0.002, "mu": 0.05, "g": 500.0, "vartheta_min": 1,
                "vartheta_max": 2, "delta_rho": 50.0, "saturation": "none", "phi": 0.73,
                "weights": str(weights), "u_max": u_max,
                "iqc": [{"name": "off_by_one", "filter": "slope"}]}
    cert = Certificate(scheme="etc", profile="sound", status="verified",
                       variables={"P": P, "Xi1": np.eye(2), "Xi2": np.eye(2)}, settings=settings)
    cert_path = tmp_path / name
    cert_path.write_text(json.dumps(cert.to_json_dict()))
    return cert_path


def test_validate_cli_on_a_stable_loop(tmp_path, capsys, x64):
    cert_path, out_path = _stable_certificate(tmp_path), tmp_path / "report.json"
    code = main(["validate", "--certificate", str(cert_path), "--trust-certificate", "--samples", "200", "--steps", "300",
                 "--grid", "9", "--chunk-size", "100", "--json", str(out_path)])
    out = capsys.readouterr().out
    assert code == 0, out
    first = out.splitlines()[0]  # the size of the run, before it starts
    assert first.startswith("validate: 200 samples x 2 varthetas x 300 steps = 1.2e+05 "
                            "trajectory-steps (+ 81 grid points and up to 10 x 32 boundary "
                            "points growing the box: 2.41e+05), about "), first
    assert first.endswith(" MiB per chunk of 100"), first
    report = json.loads(out_path.read_text())
    assert report["samples"] == 200 and report["diverged"] == 0
    assert report["not_converged"] == 0 and report["interrupted"] is False
    assert report["samples_completed"] == 200
    assert report["premise_violations"]["x1_range"]["count"] == 0
    assert out.splitlines()[-2] == "survived", out  # the verdict, then "wrote ..."
    assert "FAILED" not in out
    assert report["diagnosis"] is None and report["diagnosis_summary"] is None  # no --diagnose
    assert report["certificate_check"] == {"trusted_without_check": True}
    assert "proof diagnosis" not in out


@pytest.mark.parametrize("flipped", [False, True])
def test_validate_cli_diagnose(tmp_path, capsys, x64, flipped):
    """--diagnose adds the proof diagnosis: the stable loop has no counterexample to trace; the
    flipped one has, each skipped (this hand-built certificate lacks Theorem 1's T_i, N_i, ..)."""
    cert_path, out_path = _stable_certificate(tmp_path, flipped), tmp_path / "report.json"
    code = main(["validate", "--certificate", str(cert_path), "--trust-certificate", "--samples", "200", "--steps", "300",
                 "--grid", "0", "--chunk-size", "100", "--diagnose", "--json", str(out_path)])
    out = capsys.readouterr().out
    assert code == (1 if flipped else 0), out  # FAILED exits 1
    report = json.loads(out_path.read_text())
    assert report["diagnosis_note"] == "" and report["empirical_roa"] is None
    verdicts = [line for line in out.splitlines() if line == "survived" or line.startswith("FAILED: ")]
    assert verdicts == (["FAILED: 400 of 400 runs: diverged; 400 of 400 runs: x1_range"] if flipped
                        else ["survived"])
    diagnosis, summary = report["diagnosis"], report["diagnosis_summary"]
    if not flipped:
        assert diagnosis == [] and summary == {}
        assert "proof diagnosis of 0 examples: no examples" in out.splitlines()
        return
    assert 0 < len(diagnosis) <= 8 and summary == {"skipped": len(diagnosis)}
    assert diagnosis[0]["source"] == "diverged" and "missing" in diagnosis[0]["reason"]
    assert f"proof diagnosis of {len(diagnosis)} examples: skipped {len(diagnosis)}" \
        in out.splitlines()


def test_validate_cli_plot(tmp_path, capsys, x64):
    png = tmp_path / "figs" / "validation.png"
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path)), "--trust-certificate",
                 "--samples",
                 "200", "--steps", "300", "--grid", "21", "--chunk-size", "100", "--plot",
                 str(png)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"wrote {png}" in out.splitlines()
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_validate_cli_plot_without_matplotlib(tmp_path, capsys, monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "matplotlib" else find_spec(name, *a))
    png = tmp_path / "validation.png"
    code = main(["validate", "--certificate", str(tmp_path / "absent.json"), "--plot", str(png)])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "error: --plot:" in err and "matplotlib" in err
    assert not png.exists()


def test_validate_cli_bad_certificate(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"scheme": "etc"}))
    assert main(["validate", "--certificate", str(bad)]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "--certificate" in err and len(err.strip().splitlines()) == 1
    assert main(["validate", "--certificate", str(tmp_path / "absent.json")]) == EXIT_USAGE


def test_validate_refuses_a_certificate_that_fails_its_check(tmp_path, capsys, x64):
    """The hand-made certificate has no Theorem 1 variables (T_i, N_i, ..) and no network hash:
    without --trust-certificate it is refused before any simulation, exit 3, one line."""
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path)), "--samples",
                 "10", "--steps", "10", "--grid", "0"])
    err = capsys.readouterr().err
    assert code == 3 and "refused" in err and "--trust-certificate" in err
    assert len(err.strip().splitlines()) == 1



@pytest.mark.parametrize("argv,flag", [
    (("--samples", "10000000000"), "--samples"),  # 1e10 x 2000 steps > 1e13, before reading
    (("--samples", "200", "--steps", "300", "--grid", "0", "--max-trajectory-steps", "1e5"),
     "--samples"),
    (("--samples", "200", "--steps", "300", "--max-trajectory-steps", "1e6"), "--grid"),
    (("--grid", "100000"), "--grid"),
    (("--samples", "1000000000", "--chunk-size", "1000000000", "--steps", "10"),
     "--chunk-size"),
    (("--samples", "10", "--steps", "100000000", "--grid", "0"), "--steps"),
    (("--max-trajectory-steps", "0"), "--max-trajectory-steps"),
])
def test_validate_cli_refuses_oversize_runs(tmp_path, capsys, x64, argv, flag):
    """A run above the limits is refused before any simulation: exit 2, one line naming the
    flag to change, nothing written."""
    out_path = tmp_path / "report.json"
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path)),
                 "--trust-certificate", *argv, "--json", str(out_path)])
    captured = capsys.readouterr()
    assert code == EXIT_USAGE, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and f"error: {flag}:" in lines[0], captured.err
    assert "monte_carlo" not in captured.err and not out_path.exists()


def test_validate_cli_help_states_the_limits(capsys):
    with pytest.raises(SystemExit):
        main(["validate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--max-trajectory-steps" in text and "1e+13" in text
    assert "at most 2001" in text and "4096 MiB" in text


def _mc_module():
    import importlib

    return importlib.import_module("jaxverify.validation.monte_carlo")


def test_validate_cli_interrupted_writes_the_completed_chunks(tmp_path, capsys, x64,
                                                              monkeypatch):
    """Ctrl-C after the first Monte-Carlo chunk (a KeyboardInterrupt in the second): exit 130,
    the JSON holds the first chunk's counts, marked interrupted; one line says so."""
    mc_mod, calls = _mc_module(), []
    summaries = mc_mod._summaries

    def first_chunk_only(*args, **kwargs):
        calls.append(len(args[3]))  # the chunk's initial states
        if len(calls) > 1:
            raise KeyboardInterrupt
        return summaries(*args, **kwargs)

    monkeypatch.setattr(mc_mod, "_summaries", first_chunk_only)
    out_path = tmp_path / "report.json"
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path)),
                 "--trust-certificate", "--samples", "200", "--steps", "300", "--grid", "9",
                 "--chunk-size", "100", "--json", str(out_path)])
    captured = capsys.readouterr()
    assert code == 130, captured
    assert calls == [100, 100]
    doc = json.loads(out_path.read_text())
    assert doc["interrupted"] is True and doc["interrupted_phase"] == "monte_carlo"
    assert doc["samples"] == 200 and doc["samples_completed"] == 100 and doc["runs"] == 200
    assert doc["survived"] is False and doc["empirical_roa"] is None
    assert doc["diverged"] == 0 and doc["not_converged"] == 0
    assert doc["premise_violations"]["x1_range"]["count"] == 0
    assert doc["certificate_check"] == {"trusted_without_check": True}
    assert captured.err.strip().splitlines()[-1] == (
        f"interrupted: kept the partial report (100 of 200 samples, interrupted during monte "
        f"carlo) in {out_path}")
    assert "survived" not in captured.out.splitlines()


def test_validate_cli_interrupted_in_a_later_phase(tmp_path, capsys, x64, monkeypatch):
    """Ctrl-C in the empirical RoA: the JSON has the whole Monte-Carlo; without --json the
    line says nothing was kept."""
    import importlib

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module("jaxverify.validation.report"), "empirical_roa",
                        interrupt)
    argv = ["validate", "--certificate", str(_stable_certificate(tmp_path)),
            "--trust-certificate", "--samples", "200", "--steps", "300", "--grid", "9",
            "--chunk-size", "100"]
    out_path = tmp_path / "report.json"
    assert main([*argv, "--json", str(out_path)]) == 130
    doc = json.loads(out_path.read_text())
    assert doc["interrupted"] is True and doc["interrupted_phase"] == "empirical_roa"
    assert doc["samples_completed"] == 200 and doc["runs"] == 400 and doc["survived"] is False
    capsys.readouterr()
    assert main(argv) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        "interrupted: validate stopped (200 of 200 samples, interrupted during empirical roa); "
        "no --json, nothing kept")


def test_validate_cli_short_steps_are_not_converged(tmp_path, capsys, x64):
    """A stable loop with too few steps: not converged, not diverged, in the JSON, the summary
    line and the verdict."""
    out_path = tmp_path / "report.json"
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path)),
                 "--trust-certificate", "--samples", "200", "--steps", "30", "--grid", "0",
                 "--chunk-size", "100", "--json", str(out_path)])
    out = capsys.readouterr().out
    assert code == 1, out
    doc = json.loads(out_path.read_text())
    nc = doc["not_converged"]
    assert nc > 0 and doc["diverged"] == 0
    assert doc["not_converged_detail"]["count"] == nc
    assert f"not converged {nc} (finite, above 0.001 after 30 steps), diverged 0" in out
    assert f"FAILED: {nc} of 400 runs: not converged within 30 steps" in out.splitlines()


@pytest.mark.parametrize("argv,flag,expected", [
    (("--roa-max-box", "abc"), "--roa-max-box", "LO:HI"),
    (("--roa-max-box", "0"), "--roa-max-box", "number > 0"),
    (("--roa-max-box=-1:1",), "--roa-max-box", "2 LO:HI pairs"),
    (("--roa-max-box=1:0,-1:1",), "--roa-max-box", "LO < HI"),
    (("--roa-max-box=-1:1,-1:1:2",), "--roa-max-box", "LO:HI"),
    (("--roa-rounds", "-1"), "--roa-rounds", "integer >= 0"),
    (("--roa-rounds", "0", "--roa-max-box", "3"), "--roa-max-box", "--roa-rounds >= 1"),
])
def test_validate_cli_rejects_bad_roa_flags(tmp_path, capsys, x64, argv, flag, expected):
    """One line naming the flag and what was expected; exit 2, nothing simulated or written."""
    out_path = tmp_path / "report.json"
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path)),
                 "--trust-certificate", "--samples", "10", "--steps", "10", "--grid", "5",
                 *argv, "--json", str(out_path)])
    captured = capsys.readouterr()
    assert code == EXIT_USAGE, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and f"error: {flag}:" in lines[0] and expected in lines[0], lines
    assert "monte_carlo" not in captured.err and not out_path.exists()


@pytest.mark.parametrize("argv", [(), ("--roa-rounds", "0"), ("--roa-max-box", "3")])
def test_validate_cli_roa_box(tmp_path, capsys, x64, argv):
    """The summary line gives both areas, the box and box_limited; --roa-rounds 0 keeps the
    fixed 1.5x box, --roa-max-box 3 stops the growth at 3 times the ellipse's bounding box;
    the stable LQR loop converges on all of it, so the box limits the converged set."""
    cert_path, out_path = _stable_certificate(tmp_path), tmp_path / "report.json"
    code = main(["validate", "--certificate", str(cert_path), "--trust-certificate",
                 "--samples", "50", "--steps", "300", "--grid", "7", "--chunk-size", "100",
                 *argv, "--json", str(out_path)])
    out = capsys.readouterr().out
    assert code == 0, out
    roa = json.loads(out_path.read_text())["empirical_roa"]
    P1 = np.asarray(json.loads(cert_path.read_text())["variables"]["P"])[:2, :2]
    half = np.sqrt(np.diag(np.linalg.inv(P1)))
    if argv == ("--roa-rounds", "0"):
        assert roa["rounds"] == 0 and roa["max_box"] is None
        np.testing.assert_allclose(np.asarray(roa["box"])[:, 1], 1.5 * half)
    elif argv:
        np.testing.assert_allclose(np.asarray(roa["max_box"])[:, 1], 3 * half)
        np.testing.assert_allclose(np.asarray(roa["box"])[:, 1], 3 * half)
    else:
        assert roa["rounds"] >= 1
        np.testing.assert_allclose(roa["max_box"][0], [-0.73, 0.73])  # phi of the certificate
    assert roa["box_limited"] is True
    line, = [ln for ln in out.splitlines() if ln.startswith("empirical RoA: ")]
    assert f"valid area {roa['valid_area']:.4g} (converged area {roa['converged_area']:.4g})" \
        in line
    assert f"after {roa['rounds']} rounds, box_limited True" in line


def test_validate_cli_roa_defaults_match_the_library():
    cli_validate = importlib.import_module("jaxverify.cli.validate")
    lib = importlib.import_module("jaxverify.validation.empirical_roa")

    assert cli_validate.ROA_MAX_ROUNDS == lib.ROA_MAX_ROUNDS
    assert cli_validate.ROA_MAX_SCALE == lib.ROA_MAX_SCALE


def test_validate_cli_kernel_holds_a_small_ellipse_and_refuses_a_too_large_one(tmp_path, capsys,
                                                                              x64):
    """``--kernel``: the certificate against the plant's viability kernel; an ellipse that
    reaches past it (only a made-up file can) fails the validation."""
    run = ["--trust-certificate", "--samples", "50", "--steps", "300", "--grid", "0",
           "--kernel", "41"]
    small = _stable_certificate(tmp_path, u_max=0.7, x1_reach=0.02)  # |K x| <= 0.7 in it
    code = main(["validate", "--certificate", str(small), *run, "--json",
                 str(tmp_path / "small.json")])
    out = capsys.readouterr().out
    assert code == 0, out
    k = json.loads((tmp_path / "small.json").read_text())["viability_kernel"]
    assert k["certified_states_outside"] == 0 and k["settled"] and not k["box_limited"]
    assert k["u_max"] == 0.7 and k["nu_bound"] == 0.73 and k["grid"] == [41, 41]
    assert k["box"][0] == [-0.73, 0.73]  # the premise's faces, |x1| <= phi
    assert 0 < k["certified_to_kernel"] < k["certified_to_kernel_ellipse"] < 1
    assert 0 < k["ellipse"]["area"] < k["area"]
    line = next(x for x in out.splitlines() if x.startswith("viability kernel"))
    assert "some input |u| <= 0.7 keeps |nu| <= 0.73" in line, line
    assert "0 certified grid states outside it" in line, line
    assert out.splitlines()[-2] == "survived", out

    # |x1| <= 0.73 with the LQR's ellipse shape: it reaches speeds no input can stop in time
    large = _stable_certificate(tmp_path, u_max=0.7, x1_reach=0.73, name="large.json")
    code = main(["validate", "--certificate", str(large), *run, "--json",
                 str(tmp_path / "large.json")])
    out = capsys.readouterr().out
    k = json.loads((tmp_path / "large.json").read_text())["viability_kernel"]
    assert code == 1 and k["certified_states_outside"] > 0, out
    assert k["certified_to_kernel_ellipse"] > 1
    verdict = out.splitlines()[-2]
    assert verdict.startswith("FAILED") and "outside the viability kernel" in verdict, out


@pytest.mark.parametrize("u_max, kernel, expected", [
    (None, "41", "an unsaturated one"),
    (0.7, "5", "11 to 2001 points"),
    (0.7, "-1", "integer >= 0"),
])
def test_validate_cli_kernel_bad_input(tmp_path, capsys, x64, u_max, kernel, expected):
    code = main(["validate", "--certificate", str(_stable_certificate(tmp_path, u_max=u_max)),
                 "--trust-certificate", "--samples", "10", "--steps", "10", "--grid", "0",
                 "--kernel", kernel])
    captured = capsys.readouterr()
    assert code == EXIT_USAGE, captured
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "error: --kernel:" in lines[0] and expected in lines[0], lines
    assert "monte_carlo" not in captured.err
