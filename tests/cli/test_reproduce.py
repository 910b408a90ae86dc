"""`jaxverify reproduce` end to end on a tiny configuration of the paper's network: the report,
its figures and tables, the reuse of finished stages, a failed stage and a Ctrl-C."""

import contextlib
import io
import json
import re
import shutil

import pytest

from jaxverify.cli import EXIT_USAGE, main
from jaxverify.cli._common import EXIT_INTERRUPTED, EXIT_NEGATIVE
from jaxverify.network import find_pendulum_weights
from jaxverify.errors import SolverError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STAGES = "simulate_etc_paper,grid_etc_paper,validate_etc_paper"
TINY = ["--stages", STAGES, "--samples", "40", "--validation-steps", "200",
        "--delta-rho", "0.35", "--delta-sigma", "1.03", "--quick"]
"""One certificate, its simulation, a 1 x 1 grid and a 40-sample validation."""
RAN = ("cert_etc_paper", "simulate_etc_paper", "grid_etc_paper", "validate_etc_paper")


def _reproduce(out, *argv) -> tuple[int, str, str]:
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["reproduce", "--out", str(out), *argv])
    return code, stdout.getvalue(), stderr.getvalue()


def _stage(out, name) -> dict:
    return json.loads((out / "stages" / f"{name}.json").read_text())


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    if find_pendulum_weights() is None:
        pytest.skip("the paper's weights were not found: put shared/data/pendulum_tanh_32x32 "
                    "beside the repository or set JAXVERIFY_WEIGHTS to that directory")
    out = tmp_path_factory.mktemp("reproduce") / "out"
    code, stdout, stderr = _reproduce(out, *TINY)
    return out, code, stdout, stderr


def test_report_embeds_existing_pngs(first_run):
    out, code, stdout, stderr = first_run
    assert code == 0, stderr
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report)
    assert {f"figures/{n}.png" for n in RAN[1:]} <= set(links), links
    for link in links:
        data = (out / link).read_bytes()
        assert len(data) > 1000 and data.startswith(PNG_MAGIC), link
    for name in RAN:  # one progress line per stage on stderr
        assert re.search(rf"\] {name}: done in [0-9.]+ s", stderr), stderr


def test_tables_hold_the_expected_rows(first_run):
    out, code, _, _ = first_run
    report = (out / "report.md").read_text()
    sim = _stage(out, "simulate_etc_paper")["result"]
    assert [r["vartheta"] for r in sim["runs"]] == [4, 3, 2, 1]
    for run, printed in zip(sim["runs"], (179, 242, 351, 739)):
        row = f"| {run['vartheta']} | {printed} | {run['transmissions']} ("
        assert row in report, row
    grid = _stage(out, "grid_etc_paper")["result"]["rows"]
    assert [(r["point"]["delta_rho"], r["point"]["delta_sigma"]) for r in grid] == [(0.35, 1.03)]
    for r in grid:
        cell = (f"{r['trace_P1']:.4g} / {r['area']:.4g}" if r["verified"] else r["status"])
        assert f"| {r['point']['delta_rho']:g} | {r['point']['delta_sigma']:g} |  | {cell} |" \
            in report
    val = _stage(out, "validate_etc_paper")["result"]
    assert val["samples"] == 40 and val["runs"] == 40 * len(val["varthetas"])
    verdict = "survived" if val["survived"] else "FAILED"
    assert (f"| `validate_etc_paper` | False | 40 x {len(val['varthetas'])} = {val['runs']} "
            f"runs, 200 steps | {verdict} | {val['first_failure'] or '-'} |") in report
    assert val["empirical_roa"] is None  # --quick has no grid: the empirical RoA cell is "-"
    assert re.search(r"\| `validate_etc_paper` \|.* \| - \|\n", report), report
    assert "sound=False" in report and "validation: 40 samples x 200 steps" in report
    cert = _stage(out, "cert_etc_paper")["result"]
    assert cert["sound"] is False and cert["unsound_reasons"]
    for reason in cert["unsound_reasons"]:
        assert f"  - {reason}" in report


def test_rerun_reuses_finished_stages(first_run, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(first_run[0], out)
    before = {n: _stage(out, n)["finished"] for n in RAN}
    code, _, stderr = _reproduce(out, *TINY)
    assert code == 0, stderr
    for name in RAN:
        assert re.search(rf"\] {name}: reused", stderr), stderr
        assert _stage(out, name)["finished"] == before[name]
    changed = [a if a != "40" else "30" for a in TINY]  # new samples: the validation only
    code, _, stderr = _reproduce(out, *changed)
    assert code == 0, stderr
    assert re.search(r"\] validate_etc_paper: done in", stderr), stderr
    assert re.search(r"\] cert_etc_paper: reused", stderr), stderr
    assert _stage(out, "validate_etc_paper")["result"]["samples"] == 30


def test_the_empirical_roa_of_a_validation_enters_its_row(first_run, tmp_path):
    """The report's row shows the valid area and the certified / valid ratio that the stage
    recorded (the full run's grid; --quick has none, so the stage file is given them here)."""
    out = tmp_path / "out"
    shutil.copytree(first_run[0], out)
    path = out / "stages" / "validate_etc_paper.json"
    doc = json.loads(path.read_text())
    doc["result"]["empirical_roa"] = {"valid_area": 2.862644, "certified_to_empirical": 0.50278}
    path.write_text(json.dumps(doc))
    code, _, stderr = _reproduce(out, *TINY)
    assert code == 0 and re.search(r"\] validate_etc_paper: reused", stderr), stderr
    row = next(line for line in (out / "report.md").read_text().splitlines()
               if line.startswith("| `validate_etc_paper` | False |"))  # the validation table
    assert row.endswith("| 2.863 (0.503) |"), row


def test_a_failed_stage_is_reported_and_the_others_run(first_run, tmp_path, monkeypatch):
    from jaxverify.cli import _reproduce_stages

    out = tmp_path / "out"
    shutil.copytree(first_run[0], out)
    (out / "stages" / "simulate_etc_paper.json").unlink()

    def fail(ctx, settings):
        raise SolverError("IPM stopped: the test's solver failure")

    monkeypatch.setattr(_reproduce_stages, "_run_simulation", fail)
    changed = [a if a != "40" else "20" for a in TINY]  # the validation after it reruns
    code, stdout, stderr = _reproduce(out, *changed)
    assert code == EXIT_NEGATIVE, stderr
    doc = _stage(out, "simulate_etc_paper")
    assert doc["status"] == "failed" and "the test's solver failure" in doc["error"]
    assert _stage(out, "validate_etc_paper")["result"]["samples"] == 20
    report = (out / "report.md").read_text()
    error = "SolverError: IPM stopped: the test's solver failure"
    assert "| `simulate_etc_paper` | etc simulation, paper-profile Xi | failed | failed |" \
        in report
    assert f"**stage `simulate_etc_paper` failed**: `{error}`" in report
    assert "failed stages: simulate_etc_paper" in stdout
    monkeypatch.undo()  # a rerun retries the failed stage only
    code, _, stderr = _reproduce(out, *changed)
    assert code == 0 and _stage(out, "simulate_etc_paper")["status"] == "done", stderr
    assert re.search(r"\] validate_etc_paper: reused", stderr), stderr


def test_ctrl_c_keeps_finished_stages_and_writes_the_report(first_run, tmp_path, monkeypatch):
    from jaxverify.cli import _reproduce_stages

    out = tmp_path / "out"
    shutil.copytree(first_run[0], out)

    def interrupt(ctx, settings):
        raise KeyboardInterrupt

    grid_file = out / "stages" / "grid_etc_paper.json"
    grid_file.unlink()
    monkeypatch.setattr(_reproduce_stages, "_run_roa", interrupt)
    code, _, stderr = _reproduce(out, *TINY)
    assert code == EXIT_INTERRUPTED, stderr
    assert "interrupted: kept 2 finished stages" in stderr  # cert and simulation, reused
    report = (out / "report.md").read_text()
    assert "**interrupted**" in report and "| `cert_etc_paper` | certificate etc, paper | done" \
        in report
    assert not grid_file.exists()  # the interrupted stage leaves no file
    assert _stage(out, "simulate_etc_paper")["status"] == "done"


@pytest.mark.parametrize("argv, message", [
    (["--stages", "cert_etc_paper,nonsense"], "--stages: expected 'all' or stage names"),
    (["--samples", "0"], "--samples: expected an integer >= 1, got 0"),
    (["--delta-rho", "0.3,-1"], "--delta-rho: expected numbers > 0"),
])
def test_bad_flags_are_refused(tmp_path, argv, message):
    code, _, stderr = _reproduce(tmp_path / "out", *argv)
    assert code == EXIT_USAGE and message in stderr, stderr
    assert not (tmp_path / "out" / "report.md").exists()


def test_out_must_be_a_directory(tmp_path):
    path = tmp_path / "a_file"
    path.write_text("x")
    code, _, stderr = _reproduce(path)
    assert code == EXIT_USAGE and f"--out: expected a directory, got the file {path}" in stderr


def test_a_failed_certificate_fails_the_stages_that_need_it(first_run, tmp_path, monkeypatch):
    from jaxverify.cli import _reproduce_stages

    out = tmp_path / "out"
    shutil.copytree(first_run[0], out)

    def fail(ctx, settings):
        raise SolverError("IPM stopped: no certificate")

    monkeypatch.setattr(_reproduce_stages, "_run_certificate", fail)
    code, _, stderr = _reproduce(out, "--stages", "simulate_etc_paper,validate_etc_paper",
                                 "--force", *TINY[2:])
    assert code == EXIT_NEGATIVE, stderr
    assert _stage(out, "cert_etc_paper")["error"] == "SolverError: IPM stopped: no certificate"
    for name in ("simulate_etc_paper", "validate_etc_paper"):
        assert _stage(out, name)["error"] == (
            "StageDependencyError: expected the result of stage cert_etc_paper, got its "
            "failure: SolverError: IPM stopped: no certificate")
    report = (out / "report.md").read_text()
    assert "- **stage `cert_etc_paper` failed**: `SolverError: IPM stopped: no certificate`" \
        in report
    assert "| `grid_etc_paper` | RoA grid, paper profile | done | reused from an earlier run" \
        in report  # not selected: its finished file is still reported


def test_equal_ellipses_are_drawn_once_with_joined_labels():
    """The paper profile's delta_sigma leaves the ellipse unchanged: the grid figure draws
    each ellipse once, labelled with every setting that gave it."""
    from types import SimpleNamespace

    import numpy as np

    from jaxverify.cli._reproduce_stages import ELLIPSE_RTOL, _equal_ellipses_once

    def cert(P1):
        return SimpleNamespace(ellipsoid=SimpleNamespace(P1=np.asarray(P1, float)))

    a, b = np.diag([2.0, 0.5]), np.diag([1.0, 0.25])
    near = a * (1 + ELLIPSE_RTOL / 10)
    certs = [cert(a), cert(near), cert(b), cert(a * (1 + 10 * ELLIPSE_RTOL))]
    points = [{"delta_rho": 0.25, "delta_sigma": 0.97}, {"delta_rho": 0.25, "delta_sigma": 1.0},
              {"delta_rho": 0.35, "delta_sigma": 0.97}, {"delta_rho": 0.25, "delta_sigma": 1.03}]
    kept, labels = _equal_ellipses_once(certs, points)
    assert [c is certs[i] for i, c in zip((0, 2, 3), kept)] == [True] * 3 and len(kept) == 3
    assert labels == ["delta_rho=0.25, delta_sigma=0.97/1", "delta_rho=0.35, delta_sigma=0.97",
                      "delta_rho=0.25, delta_sigma=1.03"]
