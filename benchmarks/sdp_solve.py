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

Two more measurements (``rows``, the table of benchmarks/run.py, runs them; ``--sound`` here):
the sound profile's certificate as ``jaxverify certify --scheme etc --profile sound
--with-sector --delta-rho 0.1`` solves it (IBP, build, solve, check; warm, in this process)
with the IPM's Nesterov-Todd direction against its previous HKM direction, alternating; and
``jaxverify certify`` as a fresh process (wall clock), first with an empty compilation cache,
then with the cache that run filled.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from jaxverify import find_pendulum_weights, load_weights, network_from_weights, pendulum
from jaxverify.certificates import build_event_triggered, certify_event_triggered
from jaxverify.certificates.objectives import p1_weight
from jaxverify.sdp import CLARABEL_TOLERANCES, SolverOptions, solve, trace_objective

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from _rows import row, seconds  # noqa: E402
SETTINGS = dict(delta_rho=0.35, delta_sigma=1.0, vartheta_min=1, vartheta_max=5, eps1=0.003,
                eps2=0.002, profile="paper")
"""The paper's example (Section 5): the paper profile, as the paper's own code solves it."""
IPM = SolverOptions(solver="IPM", fallback=None, eps=1e-5, nonstrict_eps=1e-6)
CLARABEL = SolverOptions(solver="CLARABEL", fallback=None, eps=1e-5, nonstrict_eps=1e-6,
                         solver_kwargs=CLARABEL_TOLERANCES)  # Clarabel's own defaults
HKM = SolverOptions(solver="IPM", fallback=None, eps=1e-5, nonstrict_eps=1e-6,
                    solver_kwargs={"direction": "hkm"})
"""The IPM's direction before the Nesterov-Todd one (same BLAS threads: one)."""
HKM_THREADS = SolverOptions(solver="IPM", fallback=None, eps=1e-5, nonstrict_eps=1e-6,
                            solver_kwargs={"direction": "hkm", "blas_threads": None})
"""The IPM as it was before: HKM, and NumPy / SciPy's BLAS threads left as they are."""
SOUND = dict(delta_rho=0.1, vartheta_min=1, vartheta_max=5, eps1=0.003, eps2=0.002,
             profile="sound")
"""``jaxverify certify --scheme etc --profile sound --with-sector --delta-rho 0.1``."""
SOUND_ARGS = ("--scheme", "etc", "--profile", "sound", "--with-sector", "--delta-rho", "0.1")
PAPER_ARGS = ("--scheme", "etc", "--profile", "paper", "--delta-rho", "0.35", "--delta-sigma",
              "1.0", "--vartheta-min", "1", "--vartheta-max", "5")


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


def _certify(loop, net, options) -> dict:
    t0 = time.perf_counter()
    cert = certify_event_triggered(loop, net, **SOUND, options=options)
    wall = time.perf_counter() - t0
    t = cert.timings
    return {"status": cert.status.value, "ipm_status": cert.solver.get("ipm_status"),
            "iterations": cert.solver.get("iterations"), "objective": cert.objective,
            "build_s": t["build_s"], "solve_s": t["solve_s"], "check_s": t["check_s"],
            "total_s": t["build_s"] + t["solve_s"] + t["check_s"], "wall_s": wall}


def sound_profile(net, repeats: int, old_threads: bool = False) -> dict:
    """The sound profile's certificate (:data:`SOUND`, with the sector IQC) in this process:
    one cold run (compiles), then ``repeats`` warm runs of each IPM setting, alternating. The
    previous IPM (HKM) and, with ``old_threads``, the previous IPM with the BLAS threads as
    they are (minutes on a loaded 2-core machine)."""
    configs = {"NT": IPM, "HKM": HKM, **({"HKM, BLAS threads": HKM_THREADS} if old_threads
                                         else {})}
    with jax.enable_x64(True):
        loop = pendulum(profile="sound", with_sector=True)
        cold = _certify(loop, net, IPM)
        runs = {name: [] for name in configs}
        for _ in range(repeats):
            for name, options in configs.items():
                runs[name].append(_certify(loop, net, options))
    med = {name: {k: statistics.median(r[k] for r in rs) for k in
                  ("build_s", "solve_s", "check_s", "total_s", "wall_s")}
           for name, rs in runs.items()}
    return {"settings": SOUND, "with_sector": True, "cold": cold, "runs": runs,
            "warm_median": med}


def one_shot(args, repeats: int) -> dict:
    """``jaxverify certify ARGS --json`` as fresh processes (``python -m jaxverify.cli``,
    wall clock): the first with an empty compilation cache (``JAXVERIFY_CACHE_DIR``), then
    ``repeats`` with the cache it filled, each followed by one with the stored exports
    (:mod:`jaxverify.sdp.exported`) removed first (so it traces the LMI linearisations again and
    stores them; XLA's compilation still comes from the cache). Also the time of ``import
    jaxverify.cli`` alone."""
    from jaxverify.sdp.exported import SUBDIR

    runs, unexported = [], []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "JAXVERIFY_CACHE_DIR": str(Path(tmp) / "xla"),
               "PYTHONPATH": os.pathsep.join([str(ROOT), *filter(None, [
                   os.environ.get("PYTHONPATH")])])}
        env.pop("XLA_FLAGS", None)  # as a user runs it (run.py sets it for the rollouts)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import jaxverify.cli"], env=env, check=True)
        import_s = time.perf_counter() - t0
        for i in range(1 + 2 * repeats):
            out = Path(tmp) / f"cert{i}.json"
            if i and i % 2 == 0:
                shutil.rmtree(Path(tmp) / "xla" / SUBDIR)
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "jaxverify.cli", "certify", *args,
                                   "--json", str(out)], env=env, capture_output=True,
                                  text=True, cwd=ROOT)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise SystemExit(f"jaxverify certify exited {proc.returncode}: {proc.stderr}")
            cert = json.loads(out.read_text())
            cached = sum(1 for f in (Path(tmp) / "xla").rglob("*") if f.is_file())
            (unexported if i and i % 2 == 0 else runs).append({
                "wall_s": wall, "status": cert["status"], "cache_files": cached,
                "ipm_status": cert["solver"].get("ipm_status"),
                "iterations": cert["solver"].get("iterations"), "objective": cert["objective"],
                **{k: cert["timings"][k] for k in ("build_s", "solve_s", "check_s")}})
    warm = statistics.median(r["wall_s"] for r in runs[1:])
    return {"cli": "jaxverify certify " + " ".join(args), "import_s": import_s,
            "cold": runs[0], "warm": runs[1:], "warm_wall_s_median": warm,
            "warm_unexported": unexported,
            "warm_unexported_wall_s_median": statistics.median(r["wall_s"] for r in unexported)}


ROWS = ("SDP solve time: Clarabel / IPM",
        "sound-profile certify, warm build+solve+check: HKM / NT",
        "jaxverify certify one-shot wall: cold / warm compilation cache",
        "jaxverify certify one-shot wall, warm cache: exports removed / stored")
"""The rows of :func:`rows` (benchmarks/run.py)."""


def _breakdown(r: dict) -> str:
    rest = r["wall_s"] - r["build_s"] - r["solve_s"] - r["check_s"]
    return (f"{seconds(r['wall_s'])} = build {r['build_s']:.2f} + solve {r['solve_s']:.2f} + "
            f"check {r['check_s']:.2f} + import, IBP, tracing {rest:.2f} s")


def _paper_net():
    weights = find_pendulum_weights()
    if weights is None:
        raise SystemExit("the paper's weights were not found")
    return load_weights(weights, u_max=0.7)


def _base(quick: bool) -> str:
    return "python benchmarks/sdp_solve.py" + (" --quick" if quick else "")


def clarabel_row(quick: bool) -> dict:
    """Quick: a random 8 x 8 network; full: the paper's (Clarabel takes minutes)."""
    net, label = (random_network(8, 2), "random 8x8") if quick else (_paper_net(), "paper 32x32")
    ipm = measure(net, IPM, 1 if quick else 3)
    clarabel = measure(net, CLARABEL, 0 if quick else 1)  # its first solve compiles nothing
    w_ipm, w_cl = ipm["warm_median"], clarabel["warm_median"] or clarabel["cold"]
    return row(ROWS[0], w_cl["solve_s"] / w_ipm["solve_s"],
               f"{label}, Theorem 1 (paper profile): IPM {seconds(w_ipm['solve_s'])} "
               f"({ipm['cold']['status']}, {ipm['cold']['iterations']} it), Clarabel "
               f"{seconds(w_cl['solve_s'])} ({clarabel['cold']['status']}, "
               f"{clarabel['cold']['iterations']} it), warm solves", _base(quick),
               {"network": label, "ipm": ipm, "clarabel": clarabel})


def sound_row(quick: bool) -> dict:
    """Quick: 1 warm run of each direction; full: 3, and the previous IPM with its BLAS
    threads."""
    sound = sound_profile(_paper_net(), 1 if quick else 3, old_threads=not quick)
    med = sound["warm_median"]
    last = {name: rs[-1] for name, rs in sound["runs"].items()}
    extra = ""
    if "HKM, BLAS threads" in med:
        extra = (f"; HKM with the BLAS threads as they were (the previous IPM): "
                 f"{seconds(med['HKM, BLAS threads']['total_s'])}")
    return row(ROWS[1], med["HKM"]["total_s"] / med["NT"]["total_s"],
               f"build + solve + check: NT {seconds(med['NT']['total_s'])} "
               f"({last['NT']['ipm_status']}, {last['NT']['iterations']} it, trace P1 "
               f"{last['NT']['objective']:.4f}), HKM {seconds(med['HKM']['total_s'])} "
               f"({last['HKM']['ipm_status']}, {last['HKM']['iterations']} it, trace P1 "
               f"{last['HKM']['objective']:.4f}){extra}", _base(quick), sound)


def cli_row(quick: bool) -> list[dict]:
    """Quick: the paper profile's command (the shorter solve), 1 warm run; full: the sound
    profile's, 2 warm runs."""
    cli = one_shot(PAPER_ARGS if quick else SOUND_ARGS, 1 if quick else 2)
    return [row(ROWS[2], cli["cold"]["wall_s"] / cli["warm_wall_s_median"],
                f"{' '.join(cli['cli'].split()[2:])}: cold {_breakdown(cli['cold'])}; warm "
                f"{_breakdown(cli['warm'][-1])}; import jaxverify.cli alone "
                f"{seconds(cli['import_s'])}", cli["cli"], cli),
            row(ROWS[3], cli["warm_unexported_wall_s_median"] / cli["warm_wall_s_median"],
                f"exports removed {_breakdown(cli['warm_unexported'][-1])}; stored "
                f"{_breakdown(cli['warm'][-1])} (alternating, {len(cli['warm'])} each)",
                cli["cli"], {"see": ROWS[2]})]


def rows(quick: bool) -> list[dict]:
    """The table rows of benchmarks/run.py (:data:`ROWS`)."""
    return [clarabel_row(quick), sound_row(quick), *cli_row(quick)]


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
    parser.add_argument("--sound", action="store_true",
                        help="only the sound profile (NT vs HKM) and the one-shot CLI timings")
    args = parser.parse_args()
    if args.sound:
        for r in (sound_row(args.quick), *cli_row(args.quick)):
            print(f"{r['name']}: {r['ratio']:.3g}x  {r['detail']}")
        return 0
    weights = find_pendulum_weights()
    if weights is None:
        print("the paper's weights were not found", file=sys.stderr)
        return 2
    widths, depths = ((8,), ()) if args.quick else ((16, 32, 64, 128), (3, 4))
    repeats = 1 if args.quick else args.repeats
    done = []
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
        done.append({"network": name, "solver": solver, "result": result, **extra})
        partial.write_text(json.dumps({"command": command, "settings": SETTINGS, "rows": done,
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
        done += [{**r, "sweep": "depth"} for r in done
                 if r.get("sweep") == "width" and r["width"] == 32 and r["solver"] == "IPM"]
    text = table([r for r in done if not (r.get("sweep") == "depth" and r["depth"] == 2)])
    print(text)
    partial.write_text(json.dumps({"command": command, "settings": SETTINGS, "rows": done,
                                   "paper_grid": grid, "table": text, "complete": True},
                                  indent=1, default=float))
    plot(done, out / f"{stem}.png")
    print(f"wrote {out / f'{stem}.json'} and {out / f'{stem}.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
