"""Monte-Carlo validation throughput: event-triggered summary-mode rollouts of the paper's
network from states sampled in an ellipse, as `jaxverify validate` runs them.

    .venv/bin/python benchmarks/validate_throughput.py [--samples 1000000] [--steps 2000] [--quick]

Writes benchmarks/results/validate_throughput_<dtype>.json. Uses every CPU core as a JAX
device (set before JAX starts, in this script only).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxverify import (  # noqa: E402
    DynamicEventTrigger, find_pendulum_weights, load_weights, monte_carlo, pendulum, rollout_batch,
)

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from _rows import rate, row, seconds  # noqa: E402
P1 = np.array([[20.0, 1.5], [1.5, 0.5]])  # an ellipse with |x1| <= ~0.3, |x2| <= ~1.9


ROWS = ("validation time: Monte-Carlo / bare rollouts",)
"""The rows of :func:`rows` (benchmarks/run.py)."""


def measure(samples: int, steps: int, vartheta: int = 4, dtype: str = "float32") -> dict:
    """Monte-Carlo validation of ``samples`` states x ``steps`` steps, then the same states as
    bare summary-mode rollouts (``rollout_batch``, same chunk): validation's own cost is the
    difference (sampling, the premise and input checks, the counts)."""
    weights = find_pendulum_weights()
    if weights is None:
        raise SystemExit("the paper's weights were not found")
    chunk = min(samples, 20_000)
    with jax.enable_x64(dtype == "float64"):
        loop, net = pendulum(), load_weights(weights, u_max=0.7)
        trig = DynamicEventTrigger(vartheta=vartheta, eps1=0.003, eps2=0.002, mu=0.05,
                                   g=500.0, Xi1=np.eye(2), Xi2=np.eye(2))
        kw = dict(key=jax.random.key(0), steps=steps, boundary_fraction=0.2, p_bar=0.35,
                  phi=0.73, u_max_assumed=0.7, chunk_size=20_000, progress=True)
        monte_carlo(loop, net, trig, P1, samples=20_000, **kw)  # compile
        t0 = time.perf_counter()
        rep = monte_carlo(loop, net, trig, P1, samples=samples, keep_runs=True, **kw)
        seconds = time.perf_counter() - t0
        x0s = np.asarray(rep.x0s).astype(np.asarray(loop.A).dtype)  # as monte_carlo runs them
        jax.block_until_ready(rollout_batch(loop, net, trig, x0s[:chunk], steps,
                                            chunk_size=chunk))  # compile
        t0 = time.perf_counter()
        jax.block_until_ready(rollout_batch(loop, net, trig, x0s, steps, chunk_size=chunk))
        bare_s = time.perf_counter() - t0
    rate_mc = samples * steps / seconds
    return {
        "command": f"python benchmarks/validate_throughput.py --samples {samples} "
                   f"--steps {steps} --vartheta {vartheta} --dtype {dtype}",
        "devices": [str(d) for d in jax.devices()], "samples": samples, "steps": steps,
        "seconds": seconds, "trajectory_steps_per_s": rate_mc,
        "bare_rollout_seconds": bare_s, "bare_trajectory_steps_per_s": samples * steps / bare_s,
        "diverged": rep.diverged.count, "not_converged": rep.not_converged.count,
        "x1_range": rep.x1_range.count,
        "preactivation": rep.preactivation.count, "input_limit": rep.input_limit.count,
    }


def rows(quick: bool) -> list[dict]:
    """The table row of benchmarks/run.py: validation's time over bare rollouts' (>= 1)."""
    samples, steps = (10_000, 200) if quick else (1_000_000, 2000)
    r = measure(samples, steps)
    return [row(ROWS[0], r["seconds"] / r["bare_rollout_seconds"],
                f"{samples:,} x {steps} steps: validation {seconds(r['seconds'])} "
                f"({rate(r['trajectory_steps_per_s'])}), bare rollouts "
                f"{seconds(r['bare_rollout_seconds'])}",
                r["command"] + (" --quick" if quick else ""), r)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--vartheta", type=int, default=4)
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--quick", action="store_true", help="1e4 samples x 200 steps")
    args = parser.parse_args()
    if args.quick:
        args.samples, args.steps = 10_000, 200
    result = measure(args.samples, args.steps, args.vartheta, args.dtype)
    print(f"{args.samples:,} x {args.steps} ({args.dtype}): {result['seconds']:.1f} s, "
          f"{result['trajectory_steps_per_s']:,.0f} trajectory-steps/s (bare rollouts "
          f"{result['bare_rollout_seconds']:.1f} s)")
    name = f"validate_throughput_{args.dtype}" + ("_quick" if args.quick else "")
    out = ROOT / "benchmarks" / "results" / f"{name}.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
