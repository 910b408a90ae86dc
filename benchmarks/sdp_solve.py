"""SDP solve time of the event-triggered certificate (Theorem 1): jaxverify's IPM against
Clarabel with its default settings on the same compiled problem, and the IPM versus network
width and depth.

    .venv/bin/python benchmarks/sdp_solve.py [--quick] [--repeats 5] [--clarabel-max-width 16]

Each row is one ``solve()`` of :mod:`jaxverify.sdp.solve`: compile (build), solve and
the float64 check, as ``jaxverify certify`` runs them. "cold" is the first solve of a problem
size in the process (it includes JAX's compilation of the LMI linearisations), "warm" the
median of the next ``--repeats`` (at most 2 beyond the paper's size). The paper's 3 x 3 grid of the issue (delta_rho 0.25, 0.35, 0.45 x delta_sigma 0.97, 1, 1.03,
IBP and build included) is timed in the same process after the paper's row (skip it with
``--no-grid``). Networks other than the paper's are random bias-free tanh
networks (seeded), so their SDPs may be infeasible: the time to decide that is measured too.
Writes benchmarks/results/sdp_solve[_quick].json and .png.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import numpy as np

from jaxverify import find_pendulum_weights, load_weights, network_from_weights, pendulum
from jaxverify.certificates import build_event_triggered
from jaxverify.certificates.objectives import p1_weight
from jaxverify.sdp import CLARABEL_TOLERANCES, SolverOptions, solve, trace_objective

ROOT = Path(__file__).resolve().parent.parent
SETTINGS = dict(delta_rho=0.35, delta_sigma=1.0, vartheta_min=1, vartheta_max=5, eps1=0.003,
                eps2=0.002, profile="paper")
"""The paper's example (Section 5): the paper profile, as the paper's own code solves it."""
IPM = SolverOptions(solver="IPM", fallback=None, eps=1e-5, nonstrict_eps=1e-6)
CLARABEL = SolverOptions(solver="CLARABEL", fallback=None, eps=1e-5, nonstrict_eps=1e-6,
                         solver_kwargs=CLARABEL_TOLERANCES)  # Clarabel's own defaults


def random_network(width: int, depth: int, seed: int = 0):
    """Bias-free tanh network 2 -> width^depth -> 1, weights N(0, 1/fan_in) (last layer / 4)."""
    rng = np.random.default_rng(seed)
    sizes = [2, *([width] * depth), 1]
    weights = [rng.standard_normal((o, i)) / np.sqrt(i) for i, o in zip(sizes[:-1], sizes[1:])]
    weights[-1] = weights[-1] / 4.0
    return network_from_weights(weights, u_max=0.7)


def one_solve(problem, options) -> dict:
    result = solve(problem.spec, problem.lmis, trace_objective("P", p1_weight(problem)), options)
    total = sum(result.timings.values())
    return {"status": result.status.value, "objective": result.objective,
            "iterations": result.solver.get("iterations"), **result.timings, "total_s": total}


def measure(net, options, repeats: int) -> dict:
    """A first ("cold") solve and ``repeats`` more. Clarabel runs after the IPM on the same
    network, so its first solve already finds the compiled linearisations: compare the warm
    columns, which time the same work for both."""
    with jax.enable_x64(True):
        loop = pendulum(profile="paper")
        problem = build_event_triggered(loop, net, **SETTINGS)
        cold = one_solve(problem, options)
        warm = [one_solve(problem, options) for _ in range(repeats)]
    with jax.enable_x64(True):  # (ma1) comes first and is the largest LMI
        ma1 = problem.lmis[0].value(problem.spec.unpack(np.zeros(problem.spec.size)))
    sizes = {"variables": problem.spec.size, "largest_lmi": int(np.shape(ma1)[0])}
    med = {k: statistics.median(w[k] for w in warm) for k in ("build_s", "solve_s", "check_s",
                                                                "total_s")} if warm else {}
    return {"cold": cold, "warm_median": med, "warm": warm, **sizes}


GRID = [(dr, ds) for dr in (0.25, 0.35, 0.45) for ds in (0.97, 1.0, 1.03)]


def grid_row(net) -> dict:
    """The 9-point paper grid, one certificate per point as ``jaxverify certify --grid`` runs
    it (IBP, build, solve, check), in this process (the LMI linearisations already compiled)."""
    points = []
    t0 = time.perf_counter()
    with jax.enable_x64(True):
        loop = pendulum(profile="paper")
        for dr, ds in GRID:
            t = time.perf_counter()
            problem = build_event_triggered(loop, net, **{**SETTINGS, "delta_rho": dr,
                                                          "delta_sigma": ds})
            r = one_solve(problem, IPM)
            points.append({"delta_rho": dr, "delta_sigma": ds, **r,
                           "wall_s": time.perf_counter() - t})
    return {"points": points, "wall_s": time.perf_counter() - t0,
            "verified": sum(p["status"] == "verified" for p in points)}


def table(rows: list[dict]) -> str:
    head = ("| network | solver | variables | LMI size | status | trace P1 | iterations | "
            "cold total s | warm build s | warm solve s | warm check s | warm total s |")
    out = [head, "|" + "---|" * 12]
    for r in rows:
        m, c = r["result"]["warm_median"], r["result"]["cold"]
        fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
        obj = c["objective"]
        out.append(f"| {r['network']} | {r['solver']} | {r['result']['variables']} | "
                   f"{r['result']['largest_lmi']} | {c['status']} | "
                   f"{'n/a' if obj is None else f'{obj:.5f}'} | {c['iterations']} | "
                   f"{c['total_s']:.2f} | {fmt(m.get('build_s'))} | {fmt(m.get('solve_s'))} | "
                   f"{fmt(m.get('check_s'))} | {fmt(m.get('total_s'))} |")
    return "\n".join(out)


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key, label in ((axes[0], "width", "width (depth 2)"), (axes[1], "depth",
                                                                      "depth (width 32)")):
        for solver, style in (("IPM", "o-"), ("CLARABEL", "s--")):
            pts = sorted((r[key], r["result"]["warm_median"]["solve_s"]) for r in rows
                         if r.get("sweep") == key and r["solver"] == solver)
            if pts:
                ax.plot(*zip(*pts), style, label=f"{solver} solve")
            pts = sorted((r[key], r["result"]["warm_median"].get("total_s", np.nan)) for r in rows
                         if r.get("sweep") == key and r["solver"] == solver)
            if pts and solver == "IPM":
                ax.plot(*zip(*pts), "o:", label="IPM build+solve+check (warm)")
        ax.set_xlabel(label)
        ax.set_ylabel("seconds")
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.suptitle("Theorem 1 SDP (paper profile, delta_rho 0.35, vartheta 1..5), random tanh nets",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="CI smoke run: paper network with the IPM, width 8 with both")
    parser.add_argument("--repeats", type=int, default=5, help="warm solves per problem")
    parser.add_argument("--clarabel-max-width", type=int, default=16,
                        help="run Clarabel on random networks up to this width (it is slow)")
    parser.add_argument("--no-clarabel-paper", action="store_true",
                        help="skip Clarabel on the paper's network (minutes)")
    parser.add_argument("--no-grid", action="store_true", help="skip the 9-point paper grid")
    args = parser.parse_args()
    weights = find_pendulum_weights()
    if weights is None:
        print("the paper's weights were not found", file=sys.stderr)
        return 2
    widths, depths = ((8,), ()) if args.quick else ((16, 32, 64, 128), (3, 4))
    repeats = 1 if args.quick else args.repeats
    rows = []
    out = ROOT / "benchmarks" / "results"
    out.mkdir(parents=True, exist_ok=True)
    stem = "sdp_solve_quick" if args.quick else "sdp_solve"
    command = "python benchmarks/sdp_solve.py" + (" --quick" if args.quick else "")
    partial = out / f"{stem}.json"  # rewritten after every row: an interrupted run keeps them

    def run(name, net, solver, **extra):
        t0 = time.perf_counter()
        big = extra.get("width", 0) * extra.get("depth", 0) > 64  # beyond the paper's size
        result = measure(net, IPM if solver == "IPM" else CLARABEL,
                         (min(repeats, 2) if big else repeats) if solver == "IPM" else 1)
        rows.append({"network": name, "solver": solver, "result": result, **extra})
        partial.write_text(json.dumps({"command": command, "settings": SETTINGS, "rows": rows,
                                       "complete": False}, indent=1, default=float))
        print(f"{name} {solver}: {result['cold']['status']} cold {result['cold']['total_s']:.2f} s"
              f" warm {result['warm_median'].get('total_s', float('nan')):.2f} s"
              f" ({time.perf_counter() - t0:.0f} s)", flush=True)

    paper = load_weights(weights, u_max=0.7)
    run("paper 32x32", paper, "IPM", width=32, depth=2)
    grid = None
    if not (args.quick or args.no_grid):
        grid = grid_row(paper)
        print(f"paper grid: {grid['verified']}/9 verified, {grid['wall_s']:.1f} s", flush=True)
    if not (args.quick or args.no_clarabel_paper):
        run("paper 32x32", paper, "CLARABEL", width=32, depth=2)
    for w in widths:
        net = random_network(w, 2)
        run(f"random {w}x{w}", net, "IPM", sweep="width", width=w, depth=2)
        if w <= args.clarabel_max_width:
            run(f"random {w}x{w}", net, "CLARABEL", sweep="width", width=w, depth=2)
    for d in depths:
        net = random_network(32, d)
        run(f"random 32^{d}", net, "IPM", sweep="depth", width=32, depth=d)
    if not args.quick:  # depth 2 at width 32 closes the depth sweep
        rows += [{**r, "sweep": "depth"} for r in rows
                 if r.get("sweep") == "width" and r["width"] == 32 and r["solver"] == "IPM"]
    text = table([r for r in rows if not (r.get("sweep") == "depth" and r["depth"] == 2)])
    print(text)
    partial.write_text(json.dumps({"command": command, "settings": SETTINGS, "rows": rows,
                                   "paper_grid": grid, "table": text, "complete": True},
                                  indent=1, default=float))
    plot(rows, out / f"{stem}.png")
    print(f"wrote {out / f'{stem}.json'} and {out / f'{stem}.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
