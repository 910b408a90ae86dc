"""Local vs Ray executor on this machine, measured side by side in one run, and a projection to
N machines from the measured inputs (README, "Beyond one machine (Ray)").

    .venv/bin/python benchmarks/distributed.py [--quick] [--samples 100000] [--steps 2000]

1. The paper's 9-point grid (``certify --profile paper --grid delta_rho=0.25,0.35,0.45 --grid
   delta_sigma=0.97,1,1.03``, the paper's network), ``--executor local`` then ``--executor
   ray`` (a Ray started here with every CPU; its workers load what the local run compiled,
   from the persistent compilation cache): wall time of each, the JSON lines compared.
2. A Monte-Carlo validation of ``--samples`` states (event-triggered, vartheta 4, float64 as
   ``jaxverify validate`` runs it) in 8 chunks: local, then every chunk a Ray task; the counts
   compared.
3. The per-task overhead of Ray: round trips of a task that does nothing (submit, run, fetch),
   one at a time, on warm workers; and the bytes each task sends and gets back.

Not in benchmarks/run.py: starting Ray alone takes 10-20 s here, more than a quick form may.
Writes benchmarks/results/distributed[_quick].json and prints the table and the model.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

os.environ.setdefault("RAY_worker_niceness", "0")  # Ray's workers run at nice 15 by default:
# on a machine others share, they would get a fraction of the CPU the local run gets

from jaxverify import DynamicEventTrigger, find_pendulum_weights, load_weights, pendulum  # noqa: E402
from jaxverify.cli import main as cli_main  # noqa: E402
from jaxverify.executor import RayExecutor  # noqa: E402
from jaxverify.validation import monte_carlo  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from _rows import row, seconds  # noqa: E402

ROWS = ("executor: paper grid, local / Ray", "executor: Monte-Carlo, local / Ray")
"""The rows of :func:`rows`."""
P1 = np.array([[20.0, 1.5], [1.5, 0.5]])  # an ellipse with |x1| <= ~0.3, |x2| <= ~1.9
GRID = ["--grid", "delta_rho=0.25,0.35,0.45", "--grid", "delta_sigma=0.97,1,1.03"]
QUICK_GRID = ["--grid", "delta_rho=0.25,0.35", "--grid", "delta_sigma=1"]
TIMING_KEYS = ("timings", "seconds", "solve_time")


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items()
                if k not in TIMING_KEYS and not k.endswith("_s")}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _grid(grid: list[str], weights: Path, tmp: Path, executor: str) -> dict:
    out = tmp / f"grid_{executor}.jsonl"
    argv = ["certify", "--profile", "paper", "--weights", str(weights), *grid,
            "--executor", executor, "--json", str(out)]
    t0 = time.perf_counter()
    code = cli_main(argv)
    wall = time.perf_counter() - t0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    per_point = [sum(line["certificate"]["timings"].get(k, 0.0) or 0.0
                     for k in ("build_s", "solve_s", "check_s")) for line in lines]
    return {"exit": code, "wall_s": wall, "points": len(lines), "per_point_s": per_point,
            "lines": lines, "command": "jaxverify " + " ".join(argv[:-2])}  # less --json


def _mc(executor, samples: int, steps: int, weights: Path) -> dict:
    chunk = math.ceil(samples / 8)
    with jax.enable_x64(True):
        loop, net = pendulum(), load_weights(weights, u_max=0.7)
        trig = DynamicEventTrigger(vartheta=4, eps1=0.003, eps2=0.002, mu=0.05, g=500.0,
                                   Xi1=np.eye(2), Xi2=np.eye(2), alpha0=0.0)
        t0 = time.perf_counter()
        rep = monte_carlo(loop, net, trig, P1, key=jax.random.key(0), samples=samples,
                          steps=steps, p_bar=0.35, phi=0.73, u_max_assumed=0.7,
                          chunk_size=chunk, executor=executor)
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "chunk": chunk, "counts": {
        name: getattr(rep, name).count for name in
        ("diverged", "not_converged", "x1_range", "preactivation", "input_limit",
         "alpha_negative")}, "converged_fraction": rep.converged_fraction,
        "transmissions_mean": rep.transmissions_mean}


def _overhead(executor: RayExecutor, n: int = 20) -> dict:
    """Round trips of an empty task, one at a time (warm workers: one round first)."""
    list(executor.map(int, range(2 * executor.width)))
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        list(executor.map(int, [i]))
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "n": n}


def measure(quick: bool, samples: int, steps: int) -> dict:
    import ray

    weights = find_pendulum_weights()
    if weights is None:
        raise SystemExit("the paper's weights were not found")
    grid = QUICK_GRID if quick else GRID
    out = {"cpus": os.cpu_count(), "quick": quick}
    with tempfile.TemporaryDirectory() as tmp:
        out["grid_local"] = _grid(grid, weights, Path(tmp), "local")
        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False,
                 log_to_driver=False)
        out["ray_init_s"] = time.perf_counter() - t0
        try:
            out["grid_ray"] = _grid(grid, weights, Path(tmp), "ray")
            executor = RayExecutor()
            out["mc_local"] = _mc(None, samples, steps, weights)
            out["mc_ray"] = _mc(executor, samples, steps, weights)
            out["mc_stats"] = executor.stats[-1]
            with jax.enable_x64(True):
                net = load_weights(weights, u_max=0.7)
            out["overhead"] = _overhead(executor)
            import cloudpickle

            with jax.enable_x64(True):
                out["network_bytes"] = len(cloudpickle.dumps(net))
        finally:
            ray.shutdown()
    g_l, g_r = out["grid_local"], out["grid_ray"]
    out["grid_bytes"] = out["network_bytes"] + statistics.mean(
        len(json.dumps(line)) for line in g_r["lines"])  # sent: the network; back: a line
    out["grid_equal"] = _strip(g_l.pop("lines")) == _strip(g_r.pop("lines"))
    out["mc_equal"] = out["mc_local"]["counts"] == out["mc_ray"]["counts"]
    out["model"] = model(out)
    return out


def model(m: dict) -> dict:
    """The projection to N machines of c CPUs each, P independent tasks:

        T_local = P t_1,
        T_ray(N) = T_start + T_cold + ceil(P / (N c)) (t_c + o) + P (s_in + s_out) / B

    t_1: a task's time alone on this machine (the local run; XLA uses every core for it), t_c:
    its time when c tasks share a machine (the Ray run here, c = this machine's CPUs; the
    median point), T_cold: a fresh worker's first task over t_c (imports, tracing; once per
    worker, the workers in parallel; the Monte-Carlo figure includes it in t_c), o: the
    per-task round trip of Ray, T_start: starting Ray (a cluster already up: 0), s_in, s_out:
    the bytes a task sends and gets back, B: the network's bandwidth (1 Gbit/s assumed). The
    inputs are those measured here."""
    c = m["cpus"]
    o, start, bw = m["overhead"]["median_s"], m["ray_init_s"], 1e9 / 8
    g_l, g_r = m["grid_local"], m["grid_ray"]
    t_c = statistics.median(g_r["per_point_s"])
    tasks = {"grid": (statistics.mean(g_l["per_point_s"]), t_c,
                      max(g_r["per_point_s"]) - t_c, m.get("grid_bytes", 0)),
             "mc": (m["mc_local"]["wall_s"] / 8, m["mc_ray"]["wall_s"] * c / 8, 0.0,
                    (m["mc_stats"]["item_bytes"] + m["mc_stats"]["result_bytes"]) / 8)}
    out = {"cpus_per_machine": c, "overhead_s": o, "start_s": start, "bandwidth_B_per_s": bw}
    for name, (t1, tc, cold, size) in tasks.items():
        P = 100 if name == "grid" else 80  # a 100-point study; 1e6 samples in 80 chunks
        out[name] = {"t_1_s": t1, "t_c_s": tc, "cold_s": cold, "bytes_per_task": size, "P": P,
                     "local_s": P * t1, **{
                         f"ray_{n}_machines_s": start + cold + math.ceil(P / (n * c)) * (tc + o)
                         + P * size / bw for n in (1, 4, 16, 64)}}
    return out


def _command(quick: bool, samples: int, steps: int) -> str:
    return ("python benchmarks/distributed.py" + (" --quick" if quick else "")
            + ("" if quick else f" --samples {samples} --steps {steps}"))


def rows(quick: bool, samples: int | None = None, steps: int | None = None) -> list[dict]:
    samples = samples or (20_000 if quick else 100_000)
    steps = steps or (200 if quick else 2000)
    m = measure(quick, samples, steps)
    g_l, g_r, mc_l, mc_r = m["grid_local"], m["grid_ray"], m["mc_local"], m["mc_ray"]
    cmd = _command(quick, samples, steps)
    return [
        row(ROWS[0], g_l["wall_s"] / g_r["wall_s"],
            f"{g_l['points']} points: local {seconds(g_l['wall_s'])}, Ray "
            f"{seconds(g_r['wall_s'])} ({m['cpus']} CPUs; Ray start {seconds(m['ray_init_s'])} "
            f"not counted; lines equal: {m['grid_equal']})", cmd, m),
        row(ROWS[1], mc_l["wall_s"] / mc_r["wall_s"],
            f"{samples:,} x {steps} steps, 8 chunks: local {seconds(mc_l['wall_s'])}, Ray "
            f"{seconds(mc_r['wall_s'])} (counts equal: {m['mc_equal']}); Ray task round trip "
            f"{seconds(m['overhead']['median_s'])}", cmd, {}),
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="2 grid points, 2e4 samples x 200 steps")
    parser.add_argument("--samples", type=int, default=None)
    parser.add_argument("--steps", type=int, default=None)
    args = parser.parse_args()
    got = rows(args.quick, args.samples, args.steps)
    m = got[0]["data"]
    for r in got:
        print(f"| {r['name']} | {r['ratio']:.3g}x | {r['detail']} | `{r['command']}` |")
    print(json.dumps(m["model"], indent=1))
    out = ROOT / "benchmarks" / "results" / ("distributed_quick.json" if args.quick
                                             else "distributed.json")
    out.write_text(json.dumps({"rows": got}, indent=1, default=float) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
