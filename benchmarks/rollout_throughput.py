"""Event-triggered rollouts of the paper's network: batched JAX versus a per-trajectory
NumPy loop, measured side by side in one run.

    .venv/bin/python benchmarks/rollout_throughput.py [--quick]

Prints trajectory-steps per second for both and their ratio, the time of 1e6 x 800 in
summary mode, and the largest batch that runs within the time budget; writes JSON to
benchmarks/results/rollout_throughput.json. Uses every CPU core as a JAX device (set before
JAX starts, in this script only).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxverify import (  # noqa: E402
    DynamicEventTrigger, find_pendulum_weights, load_weights, pendulum, rollout_batch,
)

ROOT = Path(__file__).resolve().parent.parent
sys.path.append(str(ROOT / "tests"))
from numpy_reference import reference  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from _rows import rate, row  # noqa: E402

STEPS = 800
U_MAX = 0.7
SETTING = dict(vartheta=4, eps1=0.003, eps2=0.002, mu=0.05, g=500.0, alpha0=0.0)


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    return out, time.perf_counter() - t0


def jax_run(loop, net, trigger, x0s, chunk, repeats=1):
    """Compile once, then the median time of ``repeats`` runs."""
    jax.block_until_ready(rollout_batch(loop, net, trigger, x0s[:chunk], STEPS, chunk_size=chunk))
    runs = [timed(lambda: rollout_batch(loop, net, trigger, x0s, STEPS, chunk_size=chunk))
            for _ in range(repeats)]
    return runs[-1][0], float(np.median([t for _, t in runs]))


ROWS = ("rollout rate: JAX batched / NumPy per trajectory",)
"""The rows of :func:`rows` (benchmarks/run.py)."""


def measure(quick: bool, dtype: str = "float32", budget: float = 60.0) -> dict:
    """The benchmark of the module docstring; the paper's weights must be there."""
    weights = find_pendulum_weights()
    if weights is None:
        raise SystemExit("the paper's weights were not found (shared/data/pendulum_tanh_32x32 "
                         "or $JAXVERIFY_WEIGHTS)")
    n_jax = 2_000 if quick else 10_000
    n_numpy = 5 if quick else 20
    n_big = 20_000 if quick else 1_000_000
    chunk = 20_000
    rng = np.random.default_rng(0)

    with jax.enable_x64(dtype == "float64"):
        loop, net = pendulum(), load_weights(weights, u_max=U_MAX)
        trigger = DynamicEventTrigger(Xi1=np.eye(2), Xi2=np.eye(2), **SETTING)
        x0s = rng.uniform([-0.4, -3.0], [0.4, 3.0], size=(n_big, 2)).astype(dtype)

        _, t_jax = jax_run(loop, net, trigger, x0s[:n_jax], min(chunk, n_jax), repeats=5)
        jax_rate = n_jax * STEPS / t_jax

        mats = (np.asarray(loop.A), np.asarray(loop.B), np.asarray(loop.plant.C_Gamma),
                np.asarray(loop.plant.D_Gamma), loop.n)
        np_weights = [np.asarray(w, np.float64) for w in net.weights]
        p = dict(SETTING, Xi1=np.eye(2), Xi2=np.eye(2))
        t0 = time.perf_counter()
        for x0 in x0s[:n_numpy]:
            reference(mats, np_weights, U_MAX, "etc_reset", p, np.asarray(x0, np.float64), STEPS)
        t_numpy = time.perf_counter() - t0
        numpy_rate = n_numpy * STEPS / t_numpy

        summary, t_big = jax_run(loop, net, trigger, x0s, chunk)
        big_rate = n_big * STEPS / t_big
        largest = int(big_rate * budget / STEPS)

    return {
        "command": "python benchmarks/rollout_throughput.py --dtype " + dtype
                   + (" --quick" if quick else ""),
        "dtype": dtype, "devices": [str(d) for d in jax.devices()],
        "machine": platform.machine(), "cpu_count": os.cpu_count(), "steps": STEPS,
        "setting": SETTING, "u_max": U_MAX,
        "jax": {"trajectories": n_jax, "seconds_median_of_5": t_jax, "trajectory_steps_per_s": jax_rate},
        "numpy": {"trajectories": n_numpy, "seconds": t_numpy, "trajectory_steps_per_s": numpy_rate,
                  "note": "per-trajectory NumPy loop on a subset, rate scaled"},
        "ratio": jax_rate / numpy_rate,
        "summary_mode": {"trajectories": n_big, "seconds": t_big, "trajectory_steps_per_s": big_rate,
                         "transmissions_mean": float(np.mean(np.asarray(summary.transmissions))),
                         "converged_fraction": float(np.mean(np.asarray(summary.converged)))},
        "largest_batch_within_budget": {"budget_s": budget, "trajectories": largest,
                                        "note": "extrapolated from the summary-mode rate"},
    }


def rows(quick: bool) -> list[dict]:
    """The table row of benchmarks/run.py: JAX's batched rate over NumPy's, float32."""
    r = measure(quick)
    return [row(ROWS[0], r["ratio"],
                f"{r['jax']['trajectories']:,} x {STEPS} steps: JAX "
                f"{rate(r['jax']['trajectory_steps_per_s'])}, NumPy "
                f"{rate(r['numpy']['trajectory_steps_per_s'])} (trajectory-steps)",
                r["command"], r)]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes (CI smoke run)")
    parser.add_argument("--budget", type=float, default=60.0, help="seconds for the largest batch")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    args = parser.parse_args()
    result = measure(args.quick, args.dtype, args.budget)
    n_jax, n_numpy = result["jax"]["trajectories"], result["numpy"]["trajectories"]
    n_big, t_big = result["summary_mode"]["trajectories"], result["summary_mode"]["seconds"]
    largest = result["largest_batch_within_budget"]["trajectories"]
    print(f"JAX batched ({n_jax} x {STEPS}, {args.dtype}): "
          f"{result['jax']['trajectory_steps_per_s']:,.0f} trajectory-steps/s")
    print(f"NumPy per trajectory ({n_numpy} x {STEPS}): "
          f"{result['numpy']['trajectory_steps_per_s']:,.0f} trajectory-steps/s")
    print(f"ratio: {result['ratio']:,.0f}x")
    print(f"summary mode {n_big:,} x {STEPS}: {t_big:.1f} s "
          f"({result['summary_mode']['trajectory_steps_per_s']:,.0f} trajectory-steps/s); "
          f"about {largest:,} trajectories fit in {args.budget:.0f} s")
    name = f"rollout_throughput_{args.dtype}" + ("_quick" if args.quick else "")
    out = ROOT / "benchmarks" / "results" / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
