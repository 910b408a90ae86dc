"""Every benchmark in one table of measured ratios, each with the command that reproduces it.

    .venv/bin/python benchmarks/run.py [--quick] [--only NAME,...]

``--quick`` runs each benchmark in its quick form (small problems, seconds each; ``make test``
runs this through tests/test_benchmarks.py); without it, the full forms (minutes to an hour).
The benchmarks run one after the other in this process, so a later one may find JAX
computations an earlier one compiled: each ratio compares two measurements taken side by side
within one benchmark. Ratios are reported, never asserted. Writes
benchmarks/results/run[_quick].json (every row, with its raw results) and prints the table.

Adding a benchmark: give the module ``ROWS`` (its row names, a literal tuple) and ``rows(quick: bool) -> list[dict]`` (rows made
with ``benchmarks/_rows.row``; see that module), and add its name to :data:`BENCHMARKS`. The
test then expects its rows in the table; its ratio need not be a time (a width ratio is fine).
"""

from __future__ import annotations

import argparse
import ast
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BENCHMARKS = ("sdp_solve", "rollout_throughput", "validate_throughput", "training",
              "bounds_widths", "viability_kernel")
"""Benchmark modules of this directory, in table order (each: ``ROWS`` and ``rows(quick)``).
Add new ones here."""


def result_path(quick: bool) -> Path:
    return HERE / "results" / ("run_quick.json" if quick else "run.json")


def registered_rows(names=BENCHMARKS) -> dict[str, tuple[str, ...]]:
    """``{benchmark: its ROWS}``, read from each module's source (a literal tuple) without
    importing it: the throughput benchmarks set ``XLA_FLAGS`` when imported."""
    out = {}
    for name in names:
        tree = ast.parse((HERE / f"{name}.py").read_text())
        values = [node.value for node in tree.body if isinstance(node, ast.Assign)
                  and any(isinstance(t, ast.Name) and t.id == "ROWS" for t in node.targets)]
        if len(values) != 1:
            raise SystemExit(f"expected one literal ROWS = (...) in benchmarks/{name}.py")
        out[name] = tuple(ast.literal_eval(values[0]))
    return out


def _module(name: str):
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    return importlib.import_module(name)


def table(rows: list[dict]) -> str:
    """The rows as a Markdown table: name, ratio, detail, command."""
    out = ["| benchmark | ratio | measured | command |", "|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['name']} | {r['ratio']:.3g}x | {r['detail']} | `{r['command']}` |")
    return "\n".join(out)


def _write(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    tmp.replace(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the quick form of each benchmark")
    parser.add_argument("--only", default=None,
                        help=f"comma-separated subset of {', '.join(BENCHMARKS)}")
    args = parser.parse_args(argv)
    names = BENCHMARKS if args.only is None else tuple(n.strip() for n in args.only.split(","))
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"expected benchmarks in {', '.join(BENCHMARKS)}, got {', '.join(unknown)}")
    # the throughput benchmarks use every core as a JAX device; set before JAX starts
    os.environ.setdefault("XLA_FLAGS",
                          f"--xla_force_host_platform_device_count={os.cpu_count()}")
    expected = registered_rows(names)
    path = result_path(args.quick)
    doc = {"command": "python benchmarks/run.py" + (" --quick" if args.quick else ""),
           "machine": platform.machine(), "cpu_count": os.cpu_count(), "rows": [],
           "seconds": {}, "complete": False}
    t_all = time.perf_counter()
    for name in names:
        t0 = time.perf_counter()
        print(f"== {name} ==", flush=True)
        got = _module(name).rows(quick=args.quick)
        if [r["name"] for r in got] != list(expected[name]):
            raise SystemExit(f"{name}.rows returned {[r['name'] for r in got]}, "
                             f"expected its ROWS {list(expected[name])}")
        doc["rows"] += [{**r, "benchmark": name} for r in got]
        doc["seconds"][name] = time.perf_counter() - t0
        _write(path, doc)  # after every benchmark: an interrupted run keeps what finished
    doc["seconds"]["total"] = time.perf_counter() - t_all
    doc["table"] = table(doc["rows"])
    doc["complete"] = True
    _write(path, doc)
    print(doc["table"])
    print(f"({doc['seconds']['total']:.0f} s; wrote {path.relative_to(ROOT)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
