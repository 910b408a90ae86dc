"""Per-stage times of ``jaxverify train`` and of one certified-training outer step at the
paper's size (2-32-32-1: SDP solve + dual gradient), in one process.

    .venv/bin/python benchmarks/training.py [--quick]

Runs ``jaxverify train`` (``--quick``: its quick form) into a temporary directory and reads the
stage times from its outputs; then times ``--outer-steps`` outer steps of certified training
from the paper's network (the first compiles; the median of the others is the warm figure).
Writes benchmarks/results/training[_quick].json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxverify import find_pendulum_weights, forward, load_weights, network_from_weights
from jaxverify.cli import main as cli_main
from jaxverify.training import CertificateSettings, CertifiedSettings, certified_training

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from _rows import row, seconds  # noqa: E402


def _pipeline(quick: bool) -> dict:
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "train"
        # --quick: the pipeline's timings, not its validation (tests/training runs that)
        base = ["train", "--out", str(out)] + (
            ["--quick", "--validate-samples", "1000", "--grid", "0", "--falsify-iterations", "2",
             "--pareto-eps-scales", "1", "--pareto-xi-ratios", "0.1"] if quick else [])
        for stage in ("expert", "imitate", "certified", "final"):
            t0 = time.perf_counter()
            code = cli_main([*base, "--stage", stage])
            times[f"{stage}_s"] = time.perf_counter() - t0
            if code not in (0, 1):
                raise SystemExit(f"jaxverify train --stage {stage} exited {code}")
        log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
        summary = json.loads((out / "summary.json").read_text())
    steps = [r["step_s"] for r in log]
    return {"stages": times, "outer_steps": len(log),
            "outer_step_s": {"first": steps[0], "median_after_first": statistics.median(
                steps[1:]) if len(steps) > 1 else None},
            "sdp_solves": max(r.get("solves", 0) for r in log), "rows": summary["rows"]}


def _paper_outer_steps(count: int) -> dict | None:
    path = find_pendulum_weights()
    if path is None:
        return None
    net = load_weights(path, u_max=0.7)
    states = jax.random.uniform(jax.random.key(0), (2000, 2), minval=jnp.array([-0.73, -6.0]),
                                maxval=jnp.array([0.73, 6.0]))
    with jax.enable_x64(True):
        x = jnp.asarray(states, jnp.float64)
        target = forward(net, x)

        def mse(weights):
            trial = network_from_weights(weights, u_max=0.7)
            return jnp.mean((forward(trial, x) - target) ** 2)

    records = []
    certified_training(net, mse, CertificateSettings(), CertifiedSettings(steps=count),
                       on_step=lambda s, r: records.append(r))
    steps = [r["step_s"] for r in records]
    return {"network": "paper 32x32 (fine-tuning, sound profile, vartheta 1..5)",
            "first_step_s": steps[0],
            "warm_step_s_median": statistics.median(steps[1:]),
            "warm_solve_s_median": statistics.median(r["solve_s"] for r in records[1:]),
            "warm_sensitivity_s_median": statistics.median(r["sensitivity_s"]
                                                           for r in records[1:]),
            "areas": [r["area"] for r in records]}


ROWS = ("certified-training outer step: first / warm",)
"""The rows of :func:`rows` (benchmarks/run.py)."""


def rows(quick: bool) -> list[dict]:
    """The table row of benchmarks/run.py: the first outer step of certified training on the
    paper's network (it compiles) over the median of the warm ones. Quick: 3 outer steps and
    no ``jaxverify train`` pipeline (tests/training/test_train_cli.py runs ``train --quick``
    already); full: the full pipeline's stage times too."""
    steps = _paper_outer_steps(3 if quick else 6)
    if steps is None:
        raise SystemExit("the paper's weights were not found")
    data = {"paper_outer_steps": steps}
    if not quick:
        data["pipeline"] = _pipeline(False)
    warm = steps["warm_step_s_median"]
    return [row(ROWS[0], steps["first_step_s"] / warm,
                f"first {seconds(steps['first_step_s'])}, warm {seconds(warm)} (SDP "
                f"{seconds(steps['warm_solve_s_median'])} + dual gradient "
                f"{seconds(steps['warm_sensitivity_s_median'])}); areas "
                + ", ".join(f"{a:.3f}" for a in steps["areas"]),
                "python benchmarks/training.py" + (" --quick" if quick else ""), data)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick pipeline, 3 outer steps")
    parser.add_argument("--outer-steps", type=int, default=None)
    args = parser.parse_args()
    count = args.outer_steps or (3 if args.quick else 6)
    result = {"pipeline": _pipeline(args.quick), "paper_outer_steps": _paper_outer_steps(count),
              "command": " ".join(["benchmarks/training.py", *sys.argv[1:]])}
    name = "training_quick.json" if args.quick else "training.json"
    target = ROOT / "benchmarks" / "results" / name
    target.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
