"""Pre-activation interval widths, CROWN over the region polytope against IBP over the box
``[-p_bar, p_bar]`` (jaxverify.bounds.crown, ibp), per layer, on the paper's network and on a
random 2-16-16-1 tanh network (seeded), and the certified area each gives on the paper's
network (event-triggered, sound profile, ``delta_rho`` 0.1).

    .venv/bin/python benchmarks/bounds_widths.py [--quick]

``--quick`` skips the two certificates. The paper's first layer has singular values 0.888 and
0.00095: its 32 rows all point the same way, ``p_1 = W_1 x`` is one number scaled 32 times,
and IBP's box is then already the exact range; a first layer with rows in all directions is
where the polytope pays. Writes benchmarks/results/bounds_widths[_quick].json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify import find_pendulum_weights, load_weights, network_from_weights, pendulum
from jaxverify.bounds import Interval, crown_jit, ibp
from jaxverify.certificates import certify_event_triggered

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _rows import row  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
COMMAND = ".venv/bin/python benchmarks/bounds_widths.py"


def _networks():
    nets = {}
    path = find_pendulum_weights()
    if path is not None:
        nets["paper 2-32-32-1, delta_rho 0.1"] = (load_weights(path, u_max=0.7), 0.1)
    rng = np.random.default_rng(0)
    sizes = [2, 16, 16, 1]
    weights = [rng.normal(size=(o, i)) * 1.5 / np.sqrt(i) for i, o in zip(sizes, sizes[1:])]
    nets["random 2-16-16-1, p_bar 1"] = (network_from_weights(weights, u_max=0.7), 1.0)
    return nets


def widths_table() -> list[dict]:
    """One record per network and layer: mean interval width by IBP and by CROWN."""
    rows = []
    with jax.enable_x64(True):
        for name, (net, radius) in _networks().items():
            p_bar = jnp.full(net.widths[0], radius)
            t0 = time.perf_counter()
            tight = crown_jit(net, p_bar)
            jax.block_until_ready(tight[-1].upper)
            seconds = time.perf_counter() - t0
            box = ibp(net, Interval(-p_bar, p_bar), start="preactivation")
            for k, (c, b) in enumerate(zip(tight, box), start=1):
                wc = float(jnp.mean(c.upper - c.lower))
                wb = float(jnp.mean(b.upper - b.lower))
                rows.append({"network": name, "layer": k, "ibp_width": wb, "crown_width": wc,
                             "ratio": wc / wb, "crown_s_first_call": seconds})
    return rows


def areas() -> list[dict]:
    """Certified area of the paper's network with each bounds method (one solve each)."""
    path = find_pendulum_weights()
    if path is None:
        return []
    net = load_weights(path, u_max=0.7)
    out = []
    for bounds in ("ibp", "crown"):
        cert = certify_event_triggered(pendulum(with_sector=True), net, delta_rho=0.1, eps1=0.003,
                                       eps2=0.002, bounds=bounds)
        out.append({"bounds": bounds, "status": cert.status.value,
                    "area": cert.ellipsoid.area if cert.verified else None,
                    "u_bound": cert.settings.get("u_bound"), **cert.timings})
    return out


ROWS = ("CROWN / IBP output width: paper 2-32-32-1", "CROWN / IBP output width: random 2-16-16-1")
"""The rows of benchmarks/run.py's table (one per network, the output layer's width)."""


def rows(quick: bool) -> list[dict]:
    """benchmarks/run.py's rows (widths only in either form: they take a second)."""
    table = widths_table()
    last = {r["network"]: r for r in table}  # each network's last row is its output layer
    out = []
    for name, (title, r) in zip(ROWS, last.items()):
        out.append(row(name, r["ratio"], f"{r['crown_width']:.4g} vs {r['ibp_width']:.4g} "
                                         f"({title})", f"{COMMAND} --quick", r))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="widths only, no certificates")
    args = parser.parse_args(argv)
    table = widths_table()
    print(f"{'network':<34} {'layer':>5} {'IBP width':>10} {'CROWN width':>12} {'ratio':>7}")
    for r in table:
        print(f"{r['network']:<34} {r['layer']:>5} {r['ibp_width']:>10.4g} "
              f"{r['crown_width']:>12.4g} {r['ratio']:>7.3f}")
    result = {"widths": table}
    if not args.quick:
        result["areas"] = areas()
        for a in result["areas"]:
            print(f"paper network, delta_rho 0.1, bounds {a['bounds']}: {a['status']}, area "
                  f"{a['area']}, u_bound {a['u_bound']}")
    out = ROOT / "benchmarks" / "results" / f"bounds_widths{'_quick' if args.quick else ''}.json"
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
