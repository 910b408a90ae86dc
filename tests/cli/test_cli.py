import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxverify.cli import EXIT_USAGE, main
from tests.helpers import run_cli


def run(capsys, *argv):
    return run_cli(capsys, "simulate", *argv)


def test_simulate_batched_varthetas_json_and_plot(tmp_path, capsys, paper_weights_dir):
    js, png = tmp_path / "runs.json", tmp_path / "runs.png"
    code, out, _ = run(capsys, "--vartheta", "4,2", "--steps", "200", "--weights", str(paper_weights_dir),
                       "--json", str(js), "--plot", str(png))
    assert code == 0
    records = json.loads(js.read_text())
    assert [r["vartheta"] for r in records] == [4, 2]
    for r in records:
        assert set(r) >= {"scheme", "vartheta", "steps", "transmissions", "transmission_steps",
                          "savings", "x_final", "converged", "settings"}
        assert r["transmissions"] == len(r["transmission_steps"])
        assert r["transmission_steps"][0] == 0
        assert all(s % r["vartheta"] == 0 for s in r["transmission_steps"])
        assert r["savings"] == pytest.approx(1 - r["transmissions"] / 200)
        assert f"{r['transmissions']:>6} / 200" in out
    assert png.stat().st_size > 10_000


def test_simulate_stc_and_periodic(tmp_path, capsys, paper_weights_dir):
    js = tmp_path / "stc.json"
    code, _, _ = run(capsys, "--scheme", "stc", "--x0", "0.19,3.5;-0.33,-3.3", "--eps1", "0.8",
                     "--eps2", "0.6", "--steps", "100", "--weights", str(paper_weights_dir), "--json", str(js))
    assert code == 0
    records = json.loads(js.read_text())
    assert len(records) == 2 and all(r["vartheta"] is None for r in records)
    code, _, _ = run(capsys, "--scheme", "periodic", "--vartheta", "5", "--steps", "100",
                     "--weights", str(paper_weights_dir), "--json", str(js))
    assert code == 0
    assert json.loads(js.read_text())[0]["transmissions"] == 20


@pytest.mark.parametrize("argv, flag", [
    (["--xi1", "1,0,0;0,1,0"], "--xi1"),
    (["--xi2", "1,2;2,1"], "--xi2"),  # not positive definite
    (["--xi1", "1,0.5;0,1"], "--xi1"),  # not symmetric
    (["--vartheta", "0"], "--vartheta"),
    (["--vartheta", "1.5"], "--vartheta"),
    (["--x0", "0.1"], "--x0"),
    (["--x0", "a,b"], "--x0"),
    (["--steps", "0"], "--steps"),
    (["--eps1", "1.5"], "--eps1: expected a finite number in [0, 1] (epsilon_1"),
    (["--mu", "0.9", "--g", "2"], "--g: expected g > 0 with 1 - mu - 1/g >= 0 (Remark 1; used by "
                                  "--scheme etc)"),
])
def test_bad_input_is_one_line_naming_the_flag(argv, flag, capsys, paper_weights_dir):
    code, _, err = run(capsys, "--weights", str(paper_weights_dir), "--steps", "10", *argv)
    assert code == EXIT_USAGE
    lines = err.strip().splitlines()
    assert len(lines) == 1 and flag in lines[0], err


def test_missing_and_nan_weights(tmp_path, capsys):
    code, _, err = run(capsys, "--weights", str(tmp_path / "absent"))
    assert code == EXIT_USAGE and "--weights" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad"
    bad.mkdir()
    w = np.ones((4, 2))
    w[1, 1] = np.nan
    np.savetxt(bad / "W1.csv", w, delimiter=",")
    np.savetxt(bad / "W2.csv", np.ones((1, 4)), delimiter=",")
    code, _, err = run(capsys, "--weights", str(bad))
    assert code == EXIT_USAGE and "NaN" in err and "--weights" in err


def test_compilation_cache_can_be_turned_off(monkeypatch):
    import jax

    from jaxverify import cli

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.setenv(cli.CACHE_ENV, "off")
    cli._enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == before


def test_the_command_exits_fast_with_its_code_and_all_its_output(tmp_path, paper_weights_dir):
    """``python -m jaxverify`` (the console script's entry: main, then os._exit): piped stdout
    complete, the JSON written, exit code 0; a usage error's line on stderr and code 2."""
    from tests.helpers import script_env

    js = tmp_path / "runs.json"
    argv = [sys.executable, "-m", "jaxverify", "simulate", "--vartheta", "4,2", "--steps",
            "50", "--weights", str(paper_weights_dir), "--json", str(js)]
    done = subprocess.run(argv, capture_output=True, text=True, env=script_env(), timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.rstrip().endswith(f"wrote {js}"), done.stdout
    assert [r["vartheta"] for r in json.loads(js.read_text())] == [4, 2]
    bad = subprocess.run(argv[:4] + ["--steps", "-3"], capture_output=True, text=True,
                         env=script_env(), timeout=300)
    assert bad.returncode == EXIT_USAGE and "--steps" in bad.stderr, bad.stderr


def test_compilation_cache_goes_where_the_environment_says(monkeypatch, tmp_path):
    import jax

    from jaxverify import cli

    monkeypatch.setenv(cli.CACHE_ENV, str(tmp_path))
    cli._enable_compilation_cache()
    assert jax.config.jax_compilation_cache_dir == str(tmp_path)


def test_compilation_cache_defaults_to_the_home_directory(monkeypatch, tmp_path):
    import jax

    from jaxverify import cli

    before = jax.config.jax_compilation_cache_dir
    monkeypatch.delenv(cli.CACHE_ENV, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    try:
        cli._enable_compilation_cache()
        assert jax.config.jax_compilation_cache_dir == str(tmp_path / ".cache" / "jaxverify" / "xla")
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_importing_the_library_or_the_cli_leaves_the_compilation_cache_alone(tmp_path):
    """Only ``main()`` turns the cache on: a library user's process keeps JAX's settings."""
    import os
    import subprocess
    import sys

    code = ("import jax, jaxverify, jaxverify.cli, jaxverify.cli.certify; "
            "print(jax.config.jax_compilation_cache_dir)")
    env = {**os.environ, "JAXVERIFY_CACHE_DIR": str(tmp_path / "xla")}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "None" and not (tmp_path / "xla").exists()


def test_simulate_takes_the_trigger_from_a_certificate(tmp_path, paper_weights_dir, capsys):
    import numpy as np

    from jaxverify.certificates import Certificate

    xi1, xi2 = np.array([[2.0, 0.1], [0.1, 1.0]]), np.array([[3.0, 0.0], [0.0, 0.5]])
    settings = {"eps1": 0.01, "eps2": 0.02, "mu": 0.1, "g": 100.0, "u_max": 0.7, "vartheta_min": 1,
                "vartheta_max": 5,
                "weights": str(paper_weights_dir), "iqc": [{"name": "off_by_one", "filter": "sector"}]}
    cert = Certificate(scheme="event_triggered", profile="paper", status="verified",
                       variables={"P": np.eye(3), "Xi1": xi1, "Xi2": xi2}, settings=settings)
    path = tmp_path / "cert.json"
    path.write_text(json.dumps(cert.to_json_dict()))
    from_cert, by_hand = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["simulate", "--certificate", str(path), "--vartheta", "3", "--steps", "200",
                 "--json", str(from_cert)]) == 3  # hand-made: no LMI holds, refused
    assert "refused" in capsys.readouterr().err
    assert main(["simulate", "--certificate", str(path), "--trust-certificate", "--vartheta", "3",
                 "--steps", "200", "--json", str(from_cert)]) == 0
    assert main(["simulate", "--scheme", "etc", "--vartheta", "3", "--steps", "200", "--eps1", "0.01",
                 "--eps2", "0.02", "--mu", "0.1", "--g", "100", "--xi1", "2,0.1;0.1,1",
                 "--xi2", "3,0;0,0.5", "--umax", "0.7", "--profile", "paper",
                 "--json", str(by_hand)]) == 0
    a, b = json.loads(from_cert.read_text())[0], json.loads(by_hand.read_text())[0]
    assert a["settings"]["Xi1"] == xi1.tolist() and a["settings"]["eps2"] == 0.02
    assert a["settings"]["profile"] == "paper" and a["settings"]["umax"] == 0.7
    assert a["settings"]["certificate_check"] == {"trusted_without_check": True}
    assert a["transmission_steps"] == b["transmission_steps"] and a["x_final"] == b["x_final"]
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["simulate", "--certificate", str(bad)]) == 2
    assert "--certificate" in capsys.readouterr().err


def test_certify_xi_ratio_is_for_the_triggered_schemes_only(capsys):
    assert main(["certify", "--scheme", "periodic", "--xi-ratio", "1"]) == EXIT_USAGE
    assert "--xi-ratio" in capsys.readouterr().err


def test_version(capsys):
    from importlib.metadata import version

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"jaxverify {version('jaxverify')}"


def test_python_m_jaxverify_is_the_command():
    from importlib.metadata import version

    proc = subprocess.run([sys.executable, "-m", "jaxverify", "--version"], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"jaxverify {version('jaxverify')}"


def test_certify_phi_is_the_pendulums_iqc_range_and_the_certificate_keeps_it(tmp_path, capsys):
    """``--phi 1`` certifies the pendulum with the IQC on |x1| <= 1 (its wider slope bound
    1 - cos 1), records it, and ``check`` rebuilds that loop: the certificate re-checks."""
    import jax

    from jaxverify.network import network_from_weights, save_weights
    from tests.helpers import lqr_weights

    with jax.enable_x64(True):
        save_weights(network_from_weights(lqr_weights()), tmp_path / "net")
    certs = {}
    for phi in ("0.73", "1.0"):
        out = tmp_path / f"phi{phi}.json"
        code, text, _ = run_cli(capsys, "certify", "--weights", str(tmp_path / "net"), "--phi",
                                phi, "--with-sector", "--delta-rho", "0.3", "--json", str(out))
        assert code == 0, text
        certs[phi] = json.loads(out.read_text())
        assert certs[phi]["status"] == "verified" and certs[phi]["settings"]["phi"] == float(phi)
        code, text, _ = run_cli(capsys, "check", str(out))
        assert code == 0, text
    iqc = [c["settings"]["iqc"] for c in certs.values()]
    assert iqc[0] != iqc[1]  # another slope bound in the off-by-one IQC, not only a label


@pytest.mark.parametrize("command", ["simulate", "certify", "validate", "check", "train",
                                     "reproduce"])
def test_every_commands_help_renders(command, capsys):
    """argparse formats each help string with ``%``: a bare ``%`` in one breaks ``--help``
    (train's --saturation-rounds once did)."""
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: jaxverify {command}")
