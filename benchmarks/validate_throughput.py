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
    DynamicEventTrigger, find_pendulum_weights, load_weights, monte_carlo, pendulum,
)

ROOT = Path(__file__).resolve().parent.parent
P1 = np.array([[20.0, 1.5], [1.5, 0.5]])  # an ellipse with |x1| <= ~0.3, |x2| <= ~1.9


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
    weights = find_pendulum_weights()
    if weights is None:
        print("the paper's weights were not found", file=sys.stderr)
        return 2
    with jax.enable_x64(args.dtype == "float64"):
        loop, net = pendulum(), load_weights(weights, u_max=0.7)
        trig = DynamicEventTrigger(vartheta=args.vartheta, eps1=0.003, eps2=0.002, mu=0.05,
                                   g=500.0, Xi1=np.eye(2), Xi2=np.eye(2))
        kw = dict(key=jax.random.key(0), steps=args.steps, boundary_fraction=0.2, p_bar=0.35,
                  phi=0.73, u_max_assumed=0.7, chunk_size=20_000, progress=True)
        monte_carlo(loop, net, trig, P1, samples=20_000, **kw)  # compile
        t0 = time.perf_counter()
        rep = monte_carlo(loop, net, trig, P1, samples=args.samples, **kw)
        seconds = time.perf_counter() - t0
    rate = args.samples * args.steps / seconds
    result = {
        "command": f"python benchmarks/validate_throughput.py --samples {args.samples} "
                   f"--steps {args.steps} --vartheta {args.vartheta} --dtype {args.dtype}",
        "devices": [str(d) for d in jax.devices()], "samples": args.samples, "steps": args.steps,
        "seconds": seconds, "trajectory_steps_per_s": rate,
        "diverged": rep.diverged.count, "not_converged": rep.not_converged.count,
        "x1_range": rep.x1_range.count,
        "preactivation": rep.preactivation.count, "input_limit": rep.input_limit.count,
    }
    print(f"{args.samples:,} x {args.steps} ({args.dtype}): {seconds:.1f} s, {rate:,.0f} trajectory-steps/s")
    name = f"validate_throughput_{args.dtype}" + ("_quick" if args.quick else "")
    out = ROOT / "benchmarks" / "results" / f"{name}.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
