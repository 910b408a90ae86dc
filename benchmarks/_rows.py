"""One row of ``benchmarks/run.py``'s table: a measured ratio, what it compares, and the command
that reproduces it. Every benchmark module that run.py lists exposes

    ROWS: tuple[str, ...]                      # the names of the rows it produces
    def rows(quick: bool) -> list[dict]         # made with :func:`row`, one per name in ROWS

Ratios are reported, never asserted (the machine is shared and noisy): each compares two
timings (or rates) measured side by side in one run, so that the machine's speed cancels.
"""

from __future__ import annotations

import math
from typing import Any


def row(name: str, ratio: float, detail: str, command: str, data: Any = None) -> dict:
    """A table row: ``ratio`` (finite, > 0), ``detail`` (the two numbers behind it, in words),
    ``command`` (what reproduces it, from the repository root), ``data`` (the raw results,
    kept in the JSON)."""
    ratio = float(ratio)
    if not (math.isfinite(ratio) and ratio > 0):
        raise ValueError(f"expected a finite ratio > 0 for {name!r}, got {ratio!r}")
    return {"name": name, "ratio": ratio, "detail": detail, "command": command,
            "data": {} if data is None else data}


def seconds(value: float) -> str:
    """``1.234 -> '1.23 s'``, ``0.0123 -> '12.3 ms'``."""
    return f"{value * 1e3:.1f} ms" if value < 0.1 else f"{value:.2f} s"


def rate(value: float) -> str:
    """Trajectory-steps per second: ``1.5e7 -> '15.0 M/s'``."""
    for unit, scale in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if value >= scale:
            return f"{value / scale:.1f} {unit}/s"
    return f"{value:.0f} /s"
