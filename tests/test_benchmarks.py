"""Benchmarks run in CI in their quick form: they must run and write their JSON."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_rollout_throughput_quick(paper_weights_dir):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "rollout_throughput.py"), "--quick"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads((ROOT / "benchmarks" / "results" / "rollout_throughput_float32_quick.json").read_text())
    assert result["jax"]["trajectory_steps_per_s"] > result["numpy"]["trajectory_steps_per_s"]
    assert result["summary_mode"]["trajectories"] == 20_000
    assert 0 < result["summary_mode"]["transmissions_mean"] <= 800


@pytest.mark.slow
def test_validate_throughput_quick(paper_weights_dir):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "validate_throughput.py"), "--quick"],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads((ROOT / "benchmarks" / "results" / "validate_throughput_float32_quick.json").read_text())
    assert result["samples"] == 10_000 and result["steps"] == 200
    assert result["trajectory_steps_per_s"] > 0 and result["diverged"] >= 0
