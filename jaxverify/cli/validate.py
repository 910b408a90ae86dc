"""``jaxverify validate``: test a certificate's claim by simulation (see :mod:`jaxverify.cli`).

Rebuilds the loop and the network from the certificate's settings, runs
:func:`jaxverify.validation.validate_certificate` (Monte-Carlo in the ellipsoid, empirical RoA on
a grid, with ``--falsify`` the gradient falsifier, and with ``--diagnose`` the proof diagnosis
of their counterexamples), prints what failed, writes JSON and with ``--plot`` a figure
(:func:`jaxverify.plots.plot_validation`).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from jaxverify.cli._common import CLIError, load_network, read_certificate


def add_parser(sub) -> None:
    p = sub.add_parser(
        "validate", help="test a certificate by Monte-Carlo simulation and a falsifier",
        description="Sample the certified ellipsoid, simulate the certified scheme, report "
                    "divergence and premise violations, the empirical RoA, and counterexamples.")
    p.add_argument("--certificate", required=True, help="certificate JSON from jaxverify certify")
    p.add_argument("--samples", type=int, default=1_000_000, help="initial states sampled")
    p.add_argument("--steps", type=int, default=2000, help="steps per rollout")
    p.add_argument("--boundary-fraction", type=float, default=0.2,
                   help="fraction of the samples on the ellipsoid's boundary")
    p.add_argument("--grid", type=int, default=201, help="grid points per axis (0: no RoA grid)")
    p.add_argument("--falsify", action="store_true", help="also run the gradient falsifier")
    p.add_argument("--diagnose", action="store_true",
                   help="event-triggered (Theorem 1) certificates: trace the proof along up to 8 "
                        "counterexamples (the falsifier's, then the Monte-Carlo worst) and report "
                        "the first failing inequality of each (JSON keys diagnosis, "
                        "diagnosis_summary); one NumPy simulation of --steps steps per example")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--chunk-size", type=int, default=20_000, help="initial states per batch")
    p.add_argument("--weights", default=None, help="network weights (default: from the certificate)")
    p.add_argument("--json", default=None, help="write the report here")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="write a figure here: the certified ellipse, the empirical RoA grid, "
                        "sample trajectories from the boundary with their transmissions, the "
                        "region and range lines, and counterexample initial states")
    p.set_defaults(handler=run)


def run(args) -> int:
    import jax

    from jaxverify.certificates import loop_from_settings
    from jaxverify.validation import figure_data, validate_certificate

    for flag, value, lo in (("--samples", args.samples, 1), ("--steps", args.steps, 1),
                            ("--chunk-size", args.chunk_size, 1), ("--grid", args.grid, 0)):
        if value < lo:
            raise CLIError(flag, f"expected an integer >= {lo}, got {value}")
    if not 0.0 <= args.boundary_fraction <= 1.0:
        raise CLIError("--boundary-fraction", f"expected a value in [0, 1], got {args.boundary_fraction}")
    if args.plot and importlib.util.find_spec("matplotlib") is None:
        raise CLIError("--plot", "the figure needs matplotlib, which is not installed "
                                 "(pip install matplotlib)")
    with jax.enable_x64(True):
        cert = read_certificate(args.certificate)
        net, _ = load_network(args.weights or cert.settings.get("weights"), cert.settings.get("u_max"))
        loop = loop_from_settings(cert.settings)
        report = validate_certificate(
            cert, loop, net, key=jax.random.key(args.seed), samples=args.samples, steps=args.steps,
            boundary_fraction=args.boundary_fraction, grid=args.grid, falsify=args.falsify,
            chunk_size=args.chunk_size, progress=True, diagnose=args.diagnose)
    out = report.to_json_dict()
    print(f"certificate: {cert.scheme}, profile {cert.profile}, status {cert.status.value}, "
          f"sound {cert.sound}")
    print(f"samples {out['samples']} x steps {out['steps']}: converged fraction "
          f"{out['converged_fraction']:.6f}, diverged {out['diverged']}")
    for name, item in out["premise_violations"].items():
        print(f"  premise {name}: {item['count']} ({item['fraction']})")
    print(f"  alpha < 0: {out['alpha_negative']}")
    if out.get("empirical_roa"):
        print(f"empirical RoA area {out['empirical_roa']['area']:.4g}, certified/empirical "
              f"{out['empirical_roa']['certified_to_empirical']:.4g}")
    if out["diagnosis"] is not None:
        counts = ", ".join(f"{k} {v}" for k, v in out["diagnosis_summary"].items())
        print(f"proof diagnosis of {len(out['diagnosis'])} examples: "
              f"{out['diagnosis_note'] or counts or 'no examples'}")
    print("survived" if report.survived else "FAILED: " + "; ".join(report.failures))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2))
        print(f"wrote {path}")
    if args.plot:
        from jaxverify.plots import plot_validation, save_figure

        fig = plot_validation(**figure_data(report, cert, net))
        print(f"wrote {save_figure(fig, args.plot)}")
    return 0
