"""``jaxverify validate``: test a certificate's claim by simulation (see :mod:`jaxverify.cli`).

Rebuilds the loop and the network from the certificate's settings, runs
:func:`jaxverify.validation.validate_certificate` (Monte-Carlo in the ellipsoid, empirical RoA on
a grid, with ``--falsify`` the gradient falsifier, and with ``--diagnose`` the proof diagnosis
of their counterexamples), prints what failed, writes JSON (atomically) and with ``--plot`` a
figure (:func:`jaxverify.plots.plot_validation`); exit code 1 when the verdict is FAILED.
"""

from __future__ import annotations

import importlib.util

from jaxverify.cli._common import (
    EXIT_NEGATIVE,
    CLIError,
    exit_codes_epilog,
    TRUST_HELP,
    check_record,
    read_certificate,
)
from jaxverify.cli._output import (
    PLOT_SUFFIXES,
    check_output_path,
    interrupted,
    write_json_atomic,
)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "validate", help="test a certificate by Monte-Carlo simulation and a falsifier",
        description="Sample the certified ellipsoid, simulate the certified scheme, report "
                    "divergence and premise violations, the empirical RoA, and counterexamples.",
        epilog=exit_codes_epilog("the verdict is FAILED"))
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
    p.add_argument("--trust-certificate", action="store_true", help=TRUST_HELP)
    p.add_argument("--json", default=None, help="write the report here (replaced atomically)")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="write a figure here (.png, .pdf or .svg): the certified ellipse, the "
                        "empirical RoA grid, sample trajectories from the boundary with their "
                        "transmissions, the region and range lines, and counterexample initial "
                        "states")
    p.set_defaults(handler=run)


def run(args) -> int:
    """``jaxverify validate``; the output paths are checked first, Ctrl-C exits 130."""
    check_output_path("--json", args.json)
    check_output_path("--plot", args.plot, PLOT_SUFFIXES)
    try:
        return _run(args)
    except KeyboardInterrupt:
        return interrupted("validate stopped before it finished")


def _run(args) -> int:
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
        cert, net, check = read_certificate(args.certificate, args.weights,
                                            trust=args.trust_certificate)
        loop = loop_from_settings(cert.settings)
        report = validate_certificate(
            cert, loop, net, key=jax.random.key(args.seed), samples=args.samples, steps=args.steps,
            boundary_fraction=args.boundary_fraction, grid=args.grid, falsify=args.falsify,
            chunk_size=args.chunk_size, progress=True, diagnose=args.diagnose)
    out = {**report.to_json_dict(), "certificate_check": check_record(check)}
    print(f"certificate: {cert.scheme}, profile {cert.profile}, status {cert.status.value}, "
          f"sound {cert.sound}, " + ("NOT re-checked (--trust-certificate)" if check is None
                                     else f"re-checked in {check.seconds:.1f} s"))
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
        print(f"wrote {write_json_atomic(args.json, out)}")
    if args.plot:
        from jaxverify.plots import plot_validation, save_figure

        fig = plot_validation(**figure_data(report, cert, net))
        print(f"wrote {save_figure(fig, args.plot)}")
    return 0 if report.survived else EXIT_NEGATIVE
