"""Benchmarks run in CI in their quick form: they must run and write their JSON."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_quick(script: str, result_name: str) -> dict:
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads((ROOT / "benchmarks" / "results" / result_name).read_text())


@pytest.mark.slow
def test_rollout_throughput_quick(paper_weights_dir):
    result = run_quick("rollout_throughput.py", "rollout_throughput_float32_quick.json")
    assert result["jax"]["trajectory_steps_per_s"] > result["numpy"]["trajectory_steps_per_s"]
    assert result["summary_mode"]["trajectories"] == 20_000
    assert 0 < result["summary_mode"]["transmissions_mean"] <= 800


@pytest.mark.slow
def test_validate_throughput_quick(paper_weights_dir):
    result = run_quick("validate_throughput.py", "validate_throughput_float32_quick.json")
    assert result["samples"] == 10_000 and result["steps"] == 200
    assert result["trajectory_steps_per_s"] > 0
    # the ellipse lies in |x1| <= 0.3 < phi and the loop is stable: no premise violation and
    # no divergence ...
    assert result["x1_range"] == 0 and result["preactivation"] == 0 and result["diverged"] == 0
    # ... but 200 steps (2 s) are too few to reach ||x|| <= 1e-3 from most of it: counted
    assert 0 < result["not_converged"] <= result["samples"]


@pytest.mark.slow
def test_sdp_solve_quick(paper_weights_dir):
    result = run_quick("sdp_solve.py", "sdp_solve_quick.json")
    rows = {(r["network"], r["solver"]): r["result"] for r in result["rows"]}
    paper = rows[("paper 32x32", "IPM")]
    assert paper["cold"]["status"] == "verified" and paper["variables"] == 771
    assert paper["cold"]["objective"] == pytest.approx(1.9648, rel=1e-3)  # Clarabel: 1.9648
    ours, theirs = rows[("random 8x8", "IPM")], rows[("random 8x8", "CLARABEL")]
    assert ours["cold"]["status"] == theirs["cold"]["status"]
    if ours["cold"]["status"] == "verified":
        assert ours["cold"]["objective"] == pytest.approx(theirs["cold"]["objective"], rel=1e-3)


@pytest.mark.slow
def test_training_quick(paper_weights_dir):
    result = run_quick("training.py", "training_quick.json")
    stages = result["pipeline"]["stages"]
    assert set(stages) == {"expert_s", "imitate_s", "certified_s", "final_s"}
    assert all(t > 0 for t in stages.values())
    imitation, trained = result["pipeline"]["rows"]
    assert trained["status"] == "verified" and trained["area"] > imitation["area"]
    paper = result["paper_outer_steps"]
    assert paper["warm_step_s_median"] > 0 and len(paper["areas"]) == 3
