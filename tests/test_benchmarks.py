"""The benchmarks in CI: ``benchmarks/run.py --quick`` runs once (every registered benchmark in
its quick form) and must print one table with every registered row, finite positive ratios,
and write its JSON. Timings are reported, never asserted; what the quick runs establish
besides (the paper's certificate, the IPM agreeing with Clarabel, the validation counts) is."""

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from jaxverify.network import find_pendulum_weights

ROOT = Path(__file__).resolve().parent.parent
OBJECTIVE_RTOL = 1e-3
"""Objectives of one SDP from two solvers (or two search directions) agree to this."""


def _run_module():
    spec = importlib.util.spec_from_file_location("benchmarks_run", ROOT / "benchmarks" / "run.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_registered_row_names_are_unique():
    names = [n for rows in _run_module().registered_rows().values() for n in rows]
    assert names and len(names) == len(set(names))


@pytest.fixture(scope="module")
def quick():
    """``(stdout, JSON document, registered rows)`` of one ``run.py --quick``."""
    if find_pendulum_weights() is None:
        pytest.skip("the paper's weights were not found")
    run = _run_module()
    path = run.result_path(quick=True)
    path.unlink(missing_ok=True)
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick"],
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return proc.stdout, json.loads(path.read_text()), run.registered_rows()


def _data(doc, name):
    return next(r["data"] for r in doc["rows"] if r["name"] == name)


@pytest.mark.slow
def test_one_table_with_every_registered_row(quick):
    out, doc, registered = quick
    assert doc["complete"] and doc["table"] in out
    expected = [(bench, name) for bench, names in registered.items() for name in names]
    assert [(r["benchmark"], r["name"]) for r in doc["rows"]] == expected
    for r in doc["rows"]:
        assert f"| {r['name']} |" in out and r["command"] and r["detail"]
        assert math.isfinite(r["ratio"]) and r["ratio"] > 0, r


@pytest.mark.slow
def test_sdp_rows_agree_and_certify(quick):
    _, doc, _ = quick
    solvers = _data(doc, "SDP solve time: Clarabel / IPM")
    ours, theirs = solvers["ipm"]["cold"], solvers["clarabel"]["cold"]
    assert ours["status"] == theirs["status"]
    if ours["status"] == "verified":
        assert ours["objective"] == pytest.approx(theirs["objective"], rel=OBJECTIVE_RTOL)
    sound = _data(doc, "sound-profile certify, warm build+solve+check: HKM / NT")
    nt, hkm = sound["runs"]["NT"][-1], sound["runs"]["HKM"][-1]
    assert sound["cold"]["status"] == nt["status"] == hkm["status"] == "verified"
    assert nt["objective"] == pytest.approx(hkm["objective"], rel=10 * OBJECTIVE_RTOL)
    cli = _data(doc, "jaxverify certify one-shot wall: cold / warm compilation cache")
    assert cli["cold"]["cache_files"] > 0  # the first process filled JAXVERIFY_CACHE_DIR
    for run in (cli["cold"], *cli["warm"]):  # the paper's profile and network (make demo)
        assert run["status"] == "verified" and run["ipm_status"] == "optimal"
        assert run["objective"] == pytest.approx(1.9648, rel=OBJECTIVE_RTOL)  # Clarabel: 1.9648


@pytest.mark.slow
def test_rollout_validate_training_rows(quick):
    _, doc, _ = quick
    rollout = _data(doc, "rollout rate: JAX batched / NumPy per trajectory")
    assert rollout["summary_mode"]["trajectories"] == 20_000
    assert 0 < rollout["summary_mode"]["transmissions_mean"] <= 800
    validate = _data(doc, "validation time: Monte-Carlo / bare rollouts")
    assert validate["samples"] == 10_000 and validate["steps"] == 200
    # the ellipse lies in |x1| <= 0.3 < phi and the loop is stable: no premise violation and
    # no divergence ...
    assert validate["x1_range"] == 0 and validate["preactivation"] == 0
    assert validate["diverged"] == 0
    # ... but 200 steps (2 s) are too few to reach ||x|| <= 1e-3 from most of it: counted
    assert 0 < validate["not_converged"] <= validate["samples"]
    training = _data(doc, "certified-training outer step: first / warm")["paper_outer_steps"]
    assert len(training["areas"]) == 3 and all(a > 0 for a in training["areas"])
