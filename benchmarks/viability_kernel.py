"""The viability kernel's value iteration (jaxverify.validation.viability): one iteration's
interpolation of ``V`` at every input level's steps, as one sparse product (what the library
does) against ``scipy.ndimage.map_coordinates(order=1)`` level by level (what it did before),
side by side on the same grid; then the whole kernel, timed.

    .venv/bin/python benchmarks/viability_kernel.py [--quick]

The pendulum at phi 1, 15 input levels in [-0.7, 0.7], the grid ``|x1| <= 1``, ``|x2| <= 16``:
401 x 641 points (``--quick``: 101 x 161). Writes
benchmarks/results/viability_kernel[_quick].json.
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
import scipy.ndimage

from jaxverify import pendulum
from jaxverify.validation import viability_kernel
from jaxverify.validation.viability import grid_steps, input_levels, interpolation

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from _rows import row, seconds  # noqa: E402

COMMAND = ".venv/bin/python benchmarks/viability_kernel.py"
REPEATS = 7


def _median_seconds(fn) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(quick: bool) -> dict:
    with jax.enable_x64(True):
        plant = pendulum(phi=1.0, profile="sound").plant
    n1, n2 = (101, 161) if quick else (401, 641)
    a0, a1 = np.linspace(-1.0, 1.0, n1), np.linspace(-16.0, 16.0, n2)
    levels = input_levels(1, 0.7, 15)
    _, coords, _ = grid_steps(plant, levels, a0, a1)
    t0 = time.perf_counter()
    operator = interpolation(coords, (n1, n2))
    build_s = time.perf_counter() - t0
    V = np.random.default_rng(0).normal(size=(n1, n2))
    flat = V.ravel()
    sparse_s = _median_seconds(lambda: operator @ flat)
    per_level_s = _median_seconds(lambda: [scipy.ndimage.map_coordinates(V, c, order=1,
                                                                         mode="nearest")
                                           for c in coords])
    reference = np.stack([scipy.ndimage.map_coordinates(V, c, order=1, mode="nearest")
                          for c in coords])
    difference = float(np.abs((operator @ flat).reshape(reference.shape) - reference).max())
    t0 = time.perf_counter()
    kernel = viability_kernel(plant, 0.7, (a0, a1))
    kernel_s = time.perf_counter() - t0
    return {"grid": [n1, n2], "levels": len(levels), "operator_build_s": build_s,
            "sparse_product_s": sparse_s, "map_coordinates_s": per_level_s,
            "max_difference": difference, "kernel_s": kernel_s, "kernel_area": kernel.area,
            "kernel_iterations": kernel.iterations, "kernel_settled": kernel.settled}


ROWS = ("viability kernel, interpolation per iteration: map_coordinates per level / one sparse "
        "product",)
"""The row of benchmarks/run.py's table."""


def rows(quick: bool) -> list[dict]:
    r = measure(quick)
    return [row(ROWS[0], r["map_coordinates_s"] / r["sparse_product_s"],
                f"{seconds(r['map_coordinates_s'])} vs {seconds(r['sparse_product_s'])} per "
                f"iteration ({r['grid'][0]} x {r['grid'][1]}, {r['levels']} levels; the kernel "
                f"{r['kernel_s']:.1f} s, {r['kernel_iterations']} iterations)",
                COMMAND + (" --quick" if quick else ""), r)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a 101 x 161 grid")
    args = parser.parse_args(argv)
    r = measure(args.quick)
    for key, value in r.items():
        print(f"{key}: {value}")
    print(f"ratio map_coordinates / sparse product: "
          f"{r['map_coordinates_s'] / r['sparse_product_s']:.2f}")
    out = ROOT / "benchmarks" / "results" / \
        f"viability_kernel{'_quick' if args.quick else ''}.json"
    out.write_text(json.dumps(r, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
