"""The examples in ``examples/``: each runs as a subprocess in its ``--quick`` form into a
temporary directory and must exit 0, write non-empty PNG figures and a JSON whose certificate
passed its float64 re-check and whose validation survived, with consistent counts. The last
test reads every example's source: it may import the public API only."""

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxverify as jv
from tests.helpers import script_env

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
PUBLIC = ("jaxverify", "jaxverify.sdp", "jaxverify.certificates", "jaxverify.validation",
          "jaxverify.training")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TIMEOUT_S = 600
FIGURES = {
    "pendulum_etc": ("certificate.png", "simulation.png", "validation.png"),
    "pendulum_stc": ("simulation_paper.png", "certificate.png", "simulation.png",
                     "validation.png"),
    "own_network": ("certificate.png", "validation.png"),
    "codesign": ("training.png", "certificates.png", "validation.png", "pareto.png"),
}


def _example(name: str, out: Path, scheme: str = "event_triggered") -> dict:
    """``examples/NAME.py --quick --out OUT`` with the repository's package first on the path
    and the tests' compilation cache (``script_env``):
    its ``result.json``. It must exit 0, write its figures, and hold a ``scheme`` certificate
    that passed its re-check and a validation that survived."""
    proc = subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py"), "--quick", "--out",
                           str(out)], capture_output=True, text=True, timeout=TIMEOUT_S,
                          cwd=ROOT, env=script_env())
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    for fig in FIGURES[name]:
        data = (out / fig).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 10_000, fig
    doc = json.loads((out / "result.json").read_text())
    assert doc["certificate"]["scheme"] == scheme
    assert json.loads((out / "certificate.json").read_text()) == doc["certificate"]
    _check_certificate(doc, proc.stdout)
    _check_validation(doc, proc.stdout)
    return doc


def _check_certificate(doc: dict, stdout: str) -> None:
    cert = doc["certificate"]
    assert cert["status"] == "verified" and cert["verified"] and cert["sound"], cert["message"]
    assert cert["unsound_reasons"] == []
    assert doc["check"]["ok"] and doc["check"]["failures"] == []
    assert max(doc["check"]["lmi_max_eig"].values()) < 0  # every LMI strictly negative
    assert "check: passed" in stdout
    # the certificate re-reads from its JSON and its ellipse is a real one
    ell = jv.Certificate.from_json_dict(cert).ellipsoid
    assert ell is not None and ell.area == pytest.approx(cert["area"]) and cert["area"] > 0


def _check_validation(doc: dict, stdout: str) -> None:
    val = doc["validation"]
    assert val["survived"] and val["failures"] == [] and not val["interrupted"], val["failures"]
    assert val["samples_completed"] == val["samples"] > 0
    varthetas = val["varthetas"] or [None]
    assert val["runs"] == val["samples"] * len(varthetas)
    assert val["diverged"] == 0 and val["not_converged"] == 0 and val["alpha_negative"] == 0
    assert val["converged_fraction"] == 1.0
    for item in val["premise_violations"].values():
        assert item["count"] in (0, None)
    assert val["empirical_roa"] is not None and val["empirical_roa"]["valid_area"] > 0
    assert "validation: survived" in stdout


def _check_runs(runs: list[dict], period=None) -> None:
    """Transmissions are where the records say, the first at k = 0; ``period(run)``: the gap
    between two transmissions is a multiple of the check interval (event-triggered) or at
    most s_max (self-triggered)."""
    assert runs
    for r in runs:
        k = np.asarray(r["transmission_steps"])
        assert r["transmissions"] == k.size >= 1 and k[0] == 0 and k[-1] < r["steps"]
        assert np.all(np.diff(k) >= 1)
        if period is not None:
            period(r, np.diff(k))


@pytest.mark.slow
def test_pendulum_etc(paper_weights_dir, tmp_path):
    doc = _example("pendulum_etc", tmp_path)
    st = doc["certificate"]["settings"]
    varthetas = list(range(st["vartheta_min"], st["vartheta_max"] + 1))
    assert sorted({r["vartheta"] for r in doc["simulation"]}) == varthetas
    _check_runs(doc["simulation"], lambda r, gaps: np.testing.assert_array_equal(
        gaps % r["vartheta"], 0))  # the state is checked (and sent) at k = j * vartheta only
    assert all(r["converged"] for r in doc["simulation"])


@pytest.mark.slow
def test_pendulum_stc(paper_weights_dir, tmp_path):
    doc = _example("pendulum_stc", tmp_path, "self_triggered")
    s_max = doc["certificate"]["settings"]["s_max"]

    def at_most(s):
        return lambda r, gaps: np.testing.assert_array_less(gaps, s + 1)

    _check_runs(doc["paper_simulation"], at_most(10))
    _check_runs(doc["simulation"], at_most(s_max))
    assert [r["x0"] for r in doc["simulation"]] == [r["x0"] for r in doc["paper_simulation"]]
    assert len(doc["x0_inside_ellipse"]) == len(doc["simulation"])


def test_own_network(tmp_path, x64):
    doc = _example("own_network", tmp_path)
    assert doc["training"]["loss_last"] < doc["training"]["loss_first"]
    net = jv.load_weights(tmp_path / "weights", u_max=0.7)
    assert net.widths == tuple(doc["training"]["widths"])
    # the weights saved are those certified
    assert jv.network_sha256(net) == doc["certificate"]["settings"]["network_sha256"]
    best = max((t for t in doc["search"] if t["verified"]), key=lambda t: t["volume"])
    assert doc["certificate"]["settings"]["delta_rho"] == pytest.approx(best["delta_rho"])


@pytest.mark.slow
def test_codesign(tmp_path, x64):
    doc = _example("codesign", tmp_path)
    log = doc["training_log"]
    assert log and [r["step"] for r in log] == list(range(1, len(log) + 1))
    # the final certificate is computed from scratch for the trained settings and weights
    st = doc["certificate"]["settings"]
    assert st["eps1"] == pytest.approx(doc["trained"]["eps1"])
    assert st["delta_rho"] == pytest.approx(doc["trained"]["delta_rho"])
    net = jv.load_weights(tmp_path / "weights", u_max=0.7)
    assert jv.network_sha256(net) == st["network_sha256"]
    assert doc["certificate_imitation"]["settings"]["network_sha256"] != st["network_sha256"]
    assert 0 < doc["validation"]["transmissions_mean"] <= doc["validation"]["steps"]
    assert doc["pareto"] and {tuple(sorted(p)) for p in doc["pareto_front"]} <= {
        tuple(sorted(p)) for p in doc["pareto"]}


def _public_names(module: str) -> set[str]:
    return set(importlib.import_module(module).__all__)


def _api_violations(path: Path) -> list[str]:
    """Imports of a non-public jaxverify module, names a public module does not export, and
    attributes of a jaxverify module alias that it does not export."""
    tree = ast.parse(path.read_text())
    bad, aliases = [], {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "jaxverify":
                    if a.name not in PUBLIC:
                        bad.append(f"import {a.name}")
                    aliases[a.asname or a.name] = a.name
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "jaxverify":
            if node.module not in PUBLIC:
                bad.append(f"from {node.module} import ...")
                continue
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in PUBLIC:
                    aliases[a.asname or a.name] = sub
                elif a.name not in _public_names(node.module):
                    bad.append(f"from {node.module} import {a.name}")
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in aliases):
            module = aliases[node.value.id]
            sub = f"{module}.{node.attr}"
            if sub not in PUBLIC and node.attr not in _public_names(module):
                bad.append(f"{node.value.id}.{node.attr} ({module})")
    return bad


def test_examples_import_the_public_api_only():
    sources = sorted(EXAMPLES.glob("*.py"))
    assert {p.stem for p in sources} >= set(FIGURES)
    for path in sources:
        text = path.read_text()
        assert "jaxverify._" not in text and "jaxverify.cli" not in text, path.name
        assert _api_violations(path) == [], path.name


def test_the_api_check_catches_private_imports(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import jaxverify as jv\nfrom jaxverify.plots import save_figure\n"
                   "from jaxverify.training import codesign\nfrom jaxverify import sdp\n"
                   "jv.save_figure\nsdp.IPMOptions\nsdp.ipm\n")
    assert _api_violations(bad) == ["from jaxverify.plots import ...",
                                    "from jaxverify.training import codesign",
                                    "jv.save_figure (jaxverify)", "sdp.ipm (jaxverify.sdp)"]
