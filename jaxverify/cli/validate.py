"""``jaxverify validate``: test a certificate's claim by simulation (see :mod:`jaxverify.cli`).

Rebuilds the loop and the network from the certificate's settings, runs
:func:`jaxverify.validation.validate_certificate` (Monte-Carlo in the ellipsoid, empirical RoA on
a grid, with ``--falsify`` the gradient falsifier, and with ``--diagnose`` the proof diagnosis
of their counterexamples), prints what failed, writes JSON (atomically) and with ``--plot`` a
figure (:func:`jaxverify.plots.plot_validation`); exit code 1 when the verdict is FAILED.

Before simulating it prints the size of the run in one line (``validate: N samples x V
varthetas x S steps = T trajectory-steps, about M MiB per chunk``) and refuses (exit 2) a run
above the limits: more than ``--max-trajectory-steps`` trajectory-steps (default
:data:`MAX_TRAJECTORY_STEPS`), more than :data:`MAX_CHUNK_MIB` MiB per chunk (``--chunk-size``)
or for the full trajectories kept (``--steps``), a grid of more than :data:`MAX_GRID` points per
axis (:data:`~jaxverify.validation.empirical_roa.MAX_GRID_POINTS` in all); the estimate counts
the boundary points of every round the RoA box may grow (``--roa-rounds``). A Ctrl-C after the
first Monte-Carlo chunk writes the report of what was complete to ``--json``, marked
``"interrupted": true`` (``samples_completed``, ``interrupted_phase``), and exits 130.
"""

from __future__ import annotations

import importlib.util
import math
import time

import numpy as np

from jaxverify.cli._common import (
    CONFIG_HELP,
    EXIT_NEGATIVE,
    SYSTEM_HELP,
    TRUST_HELP,
    CLIError,
    check_record,
    exit_codes_epilog,
    read_certificate,
)
from jaxverify.cli._executor import add_executor_args, executor_from_args
from jaxverify.cli._output import (
    ProgressLine,
    interrupted,
    run_with_outputs,
    write_json_atomic,
)

MAX_TRAJECTORY_STEPS = 1e13
"""Default of ``--max-trajectory-steps``: samples x varthetas x steps, plus the grid's."""
MAX_CHUNK_MIB = 4096
"""The most memory one chunk (or the full trajectories kept) may need, estimated, in MiB."""
MAX_GRID = 2001
"""The most ``--grid`` points per axis."""
ROA_MAX_ROUNDS = 10
ROA_MAX_SCALE = 16.0
"""Defaults of :func:`jaxverify.validation.empirical_roa.empirical_roa` (the same names there),
repeated here so that ``--help`` loads no JAX (tests/cli check that they agree)."""
KERNEL_MIN_POINTS = 11
"""The fewest grid points per axis ``--kernel`` takes (the most: ``MAX_GRID``)."""
_MIB = 2 ** 20


def add_parser(sub) -> None:
    p = sub.add_parser(
        "validate", help="test a certificate by Monte-Carlo simulation and a falsifier",
        description="Sample the certified ellipsoid, simulate the certified scheme, report "
                    "divergence and premise violations, the empirical RoA, and counterexamples.",
        epilog=exit_codes_epilog("the verdict is FAILED"))
    p.add_argument("--certificate", required=True, help="certificate JSON from jaxverify certify")
    p.add_argument("--samples", type=int, default=1_000_000,
                   help="initial states sampled, generated and simulated chunk by chunk (the "
                        "samples depend on --seed and --samples only); refused when samples x "
                        "varthetas x steps, plus the grid's, exceed --max-trajectory-steps")
    p.add_argument("--steps", type=int, default=2000,
                   help="steps per rollout (runs not within the convergence tolerance after "
                        "them are reported as not converged; refused when the full sample "
                        f"trajectories kept would need more than about {MAX_CHUNK_MIB} MiB)")
    p.add_argument("--max-trajectory-steps", type=float, default=MAX_TRAJECTORY_STEPS,
                   help="refuse a run of more trajectory-steps than this (samples x varthetas x "
                        "steps, plus grid points x varthetas x steps, counting the boundary points "
                        "of every --roa-rounds round; default %(default).0e)")
    p.add_argument("--boundary-fraction", type=float, default=0.2,
                   help="fraction of the samples on the ellipsoid's boundary")
    p.add_argument("--grid", type=int, default=201,
                   help=f"grid points per axis, at most {MAX_GRID} (and {MAX_GRID}^2 in all), "
                        "simulated in chunks of --chunk-size (0: no RoA grid)")
    p.add_argument("--roa-max-box", default=None, metavar="S|LO:HI,LO:HI",
                   help="cap of the empirical RoA's growing box: a number S > 0 (S times the "
                        "certified ellipse's bounding box on every axis) or one LO:HI per state "
                        "axis, e.g. --roa-max-box=-0.73:0.73,-20:20 (write it with '=' when it "
                        "starts with '-'); default: the range of the plant IQC on its axes (|x1| <= "
                        f"phi for the pendulum) and {ROA_MAX_SCALE:g} times the bounding box on "
                        "the others")
    p.add_argument("--roa-rounds", type=int, default=ROA_MAX_ROUNDS,
                   help="the most rounds the RoA box grows: from 1.5 times the ellipse's "
                        "bounding box, every face of the grid whose boundary points converge "
                        "moves out (the axis' extent doubles), up to --roa-max-box "
                        "(default %(default)s; 0: the fixed 1.5x box)")
    p.add_argument("--kernel", type=int, default=0, metavar="N",
                   help="two-state plants: also estimate the plant's viability kernel on an N x N "
                        "grid fitted to it, the states from which some input within the "
                        "network's u_max keeps the IQC's range for ever. No certificate of any "
                        "controller covers more; a certified state outside it fails the "
                        "validation (0: off, the default; 201 took 5-6 s on the pendulum at phi 2; "
                        "its interpolation operator holds 48 bytes per grid point and input "
                        "level: 2.9 GB at 2001 with the 15 levels)")
    p.add_argument("--falsify", action="store_true", help="also run the gradient falsifier")
    p.add_argument("--diagnose", action="store_true",
                   help="event-triggered (Theorem 1) certificates: trace the proof along up to 8 "
                        "counterexamples (the falsifier's, then the Monte-Carlo worst) and report "
                        "the first failing inequality of each (JSON keys diagnosis, "
                        "diagnosis_summary); one NumPy simulation of --steps steps per example")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed")
    p.add_argument("--chunk-size", type=int, default=20_000,
                   help="initial states (and grid points) per batch; refused when one chunk "
                        f"would need more than about {MAX_CHUNK_MIB} MiB")
    p.add_argument("--weights", default=None, help="network weights (default: from the certificate)")
    p.add_argument("--system", default=None,
                   help=SYSTEM_HELP + " (default: the one the certificate records; needed for "
                                      "module:function)")
    p.add_argument("--trust-certificate", action="store_true", help=TRUST_HELP)
    p.add_argument("--json", default=None,
                   help="write the report here (replaced atomically); after a Ctrl-C, the report "
                        "of what was complete, with \"interrupted\": true")
    p.add_argument("--plot", default=None, metavar="OUT.png",
                   help="write a figure here (.png, .pdf or .svg): the certified ellipse, the "
                        "empirical RoA grid (valid, converged, not converged) and its box, "
                        "sample trajectories from the boundary with their "
                        "transmissions, the region and range lines, and counterexample initial "
                        "states")
    add_executor_args(p, "the Monte-Carlo and empirical-RoA chunks (--chunk-size samples or "
                         "grid points each; samples drawn by sample index) and the falsifier's "
                         "search, one task per vartheta: the report does not depend on where "
                         "they run")
    p.add_argument("--config", default=None, metavar="FILE.toml", help=CONFIG_HELP)
    p.set_defaults(handler=run, config_parser=p)


def run(args) -> int:
    """``jaxverify validate``; the output paths are checked first, Ctrl-C exits 130."""
    return run_with_outputs("validate", args, _run)


def _check_size(args, n_varthetas: int, n: int | None = None, loop=None, net=None) -> str:
    """Refuses a run above the limits (CLIError naming the flag); returns the estimate line.

    Without ``loop`` (before the certificate is read) only what needs no loop is checked:
    ``--grid`` per axis and ``samples x steps`` (a lower bound of the trajectory-steps)."""
    from jaxverify.validation.empirical_roa import MAX_GRID_POINTS
    from jaxverify.validation.monte_carlo import chunk_bytes, trajectory_bytes

    if args.grid > MAX_GRID:
        raise CLIError("--grid", f"expected at most {MAX_GRID} grid points per axis, got "
                                 f"{args.grid}")
    points = 0 if not args.grid or n is None else args.grid ** n
    if points > MAX_GRID_POINTS:
        raise CLIError("--grid", f"expected at most {MAX_GRID_POINTS} grid points in all, got "
                                 f"{args.grid}^{n} = {points}")
    ring = points - max(args.grid - 2, 0) ** n if points else 0  # the boundary of a round
    grown = args.roa_rounds * ring
    mc_steps = args.samples * n_varthetas * args.steps
    grid_steps = (points + grown) * n_varthetas * args.steps
    total = mc_steps + grid_steps
    if total > args.max_trajectory_steps:
        flag = "--grid" if grid_steps > mc_steps else "--samples"
        size = (f"{args.samples} samples" + (f" + {points} grid points" if points else "")
                + ("" if n is None else f" x {n_varthetas} varthetas")
                + f" x {args.steps} steps = {total:.3g}"
                + (" (times the certificate's varthetas)" if n is None else ""))
        raise CLIError(flag, f"expected at most {args.max_trajectory_steps:.3g} trajectory-steps "
                             f"(--max-trajectory-steps), got {size}; lower {flag} or "
                             f"--steps, or raise --max-trajectory-steps")
    if loop is None:
        return ""
    chunk = min(args.chunk_size, max(args.samples, points))
    per_chunk = chunk_bytes(loop, net, chunk, n_varthetas) / _MIB
    if per_chunk > MAX_CHUNK_MIB:
        raise CLIError("--chunk-size", f"expected a chunk of at most about {MAX_CHUNK_MIB} MiB, "
                                       f"got about {per_chunk:.0f} MiB for {chunk} states x "
                                       f"{n_varthetas} varthetas; lower --chunk-size")
    full = trajectory_bytes(loop, net, args.steps) / _MIB
    if full > MAX_CHUNK_MIB:
        raise CLIError("--steps", f"expected the full trajectories kept to need at most about "
                                  f"{MAX_CHUNK_MIB} MiB, got about {full:.0f} MiB for "
                                  f"{args.steps} steps; lower --steps")
    rounds = (f" and up to {args.roa_rounds} x {ring} boundary points growing the box"
              if grown else "")
    grid = f" (+ {points} grid points{rounds}: {grid_steps:.3g})" if points else ""
    return (f"validate: {args.samples} samples x {n_varthetas} varthetas x {args.steps} steps = "
            f"{mc_steps:.3g} trajectory-steps{grid}, about {_mib(per_chunk)} MiB per chunk of "
            f"{chunk}")


def _mib(x: float) -> str:
    return f"{x:.1f}" if x < 10 else f"{x:.0f}"


def _parse_max_box(text: str | None):
    """``--roa-max-box``: None, a number > 0, or a list of ``[lo, hi]`` (CLIError if bad)."""
    if text is None:
        return None
    expected = ("expected a number > 0 (times the ellipse's bounding box) or LO:HI,LO:HI "
                "(one pair per state axis, LO < HI)")
    try:
        scale = float(text)
    except ValueError:
        scale = None
    if scale is not None:
        if not (math.isfinite(scale) and scale > 0):
            raise CLIError("--roa-max-box", f"{expected}, got {text!r}")
        return scale
    try:
        pairs = [[float(v) for v in part.split(":")] for part in text.split(",")]
    except ValueError:
        raise CLIError("--roa-max-box", f"{expected}, got {text!r}") from None
    if any(len(p) != 2 or not all(map(math.isfinite, p)) or p[0] >= p[1] for p in pairs):
        raise CLIError("--roa-max-box", f"{expected}, got {text!r}")
    return pairs


def roa_line(roa: dict) -> str:
    """The summary line of the empirical RoA (its JSON dict); ``train``'s final stage prints
    it too."""
    def num(x):
        return "n/a" if x is None else f"{x:.4g}"

    def ellipse(e, what):
        return (f"; largest centred ellipse in {what} {num(e['area'])}"
                f"{' (box_limited)' if e['box_limited'] else ''}")

    box = ", ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in roa["box"])
    line = (f"empirical RoA: valid area {num(roa['valid_area'])} (converged area "
            f"{num(roa['converged_area'])}), certified/valid {num(roa['certified_to_empirical'])}"
            f", certified/converged {num(roa['certified_to_converged'])}")
    if roa.get("inscribed") is not None:
        line += (ellipse(roa["inscribed"], "the valid set") + ", certified/that "
                 + num(roa["certified_to_inscribed"]))
    if roa.get("range_inscribed") is not None:
        line += ellipse(roa["range_inscribed"], "the converged set within the IQC range")
    return (f"{line}; box {box} after {roa['rounds']} rounds, box_limited {roa['box_limited']}"
            f", valid_box_limited {roa['valid_box_limited']}")


def _run(args) -> int:
    import jax

    from jaxverify.certificates import trigger_from_certificate
    from jaxverify.validation import (
        ValidationInterrupted,
        figure_data,
        validate_certificate,
    )

    for flag, value, lo in (("--samples", args.samples, 1), ("--steps", args.steps, 1),
                            ("--chunk-size", args.chunk_size, 1), ("--grid", args.grid, 0),
                            ("--roa-rounds", args.roa_rounds, 0), ("--kernel", args.kernel, 0)):
        if value < lo:
            raise CLIError(flag, f"expected an integer >= {lo}, got {value}")
    if args.kernel and not KERNEL_MIN_POINTS <= args.kernel <= MAX_GRID:
        raise CLIError("--kernel", f"expected 0 (off) or {KERNEL_MIN_POINTS} to {MAX_GRID} points "
                                   f"per axis, got {args.kernel}")
    if not 0.0 <= args.boundary_fraction <= 1.0:
        raise CLIError("--boundary-fraction", f"expected a value in [0, 1], got {args.boundary_fraction}")
    if not (math.isfinite(args.max_trajectory_steps) and args.max_trajectory_steps > 0):
        raise CLIError("--max-trajectory-steps", f"expected a finite number > 0, got "
                                                 f"{args.max_trajectory_steps}")
    max_box = _parse_max_box(args.roa_max_box)
    if max_box is not None and args.roa_rounds == 0:
        raise CLIError("--roa-max-box", "expected --roa-rounds >= 1 with it (--roa-rounds 0 "
                                        "keeps the fixed box, which has no cap)")
    _check_size(args, 1)  # before reading (and re-checking) the certificate
    executor = executor_from_args(args)  # Ray missing: one line, before any work
    if args.plot and importlib.util.find_spec("matplotlib") is None:
        raise CLIError("--plot", "the figure needs matplotlib, which is not installed "
                                 "(pip install matplotlib)")
    with jax.enable_x64(True), executor:
        cert, net, check, _, loop = read_certificate(args.certificate, args.weights,
                                                     trust=args.trust_certificate,
                                                     system=args.system)
        _, _, varthetas = trigger_from_certificate(cert, loop)
        V = 1 if varthetas is None else len(varthetas)
        if isinstance(max_box, list) and len(max_box) != loop.n:
            raise CLIError("--roa-max-box", f"expected {loop.n} LO:HI pairs (one per state "
                                            f"axis), got {len(max_box)}: {args.roa_max_box!r}")
        why = kernel_unavailable(loop, net) if args.kernel else None
        if why is not None:
            raise CLIError("--kernel", f"{why}; leave --kernel out")
        print(_check_size(args, V, loop.n, loop, net), flush=True)
        try:
            report = validate_certificate(
                cert, loop, net, key=jax.random.key(args.seed), samples=args.samples,
                steps=args.steps, boundary_fraction=args.boundary_fraction, grid=args.grid,
                falsify=args.falsify, chunk_size=args.chunk_size, progress=ProgressLine,
                diagnose=args.diagnose, roa_max_box=max_box, roa_rounds=args.roa_rounds,
                executor=executor)
        except ValidationInterrupted as exc:
            return _keep_interrupted(args, exc.report, check)
    out = {**report.to_json_dict(), "certificate_check": check_record(check)}
    failures = list(report.failures)
    if args.kernel:
        out["viability_kernel"] = kernel_report(args.kernel, cert, loop, net)
        failures += kernel_failures(out["viability_kernel"])
    print(f"certificate: {cert.scheme}, profile {cert.profile}, status {cert.status.value}, "
          f"sound {cert.sound}, " + ("NOT re-checked (--trust-certificate)" if check is None
                                     else f"re-checked in {check.seconds:.1f} s"))
    print(f"samples {out['samples']} x steps {out['steps']}: converged fraction "
          f"{out['converged_fraction']:.6f}, not converged {out['not_converged']} (finite, "
          f"above {out['converge_tol']:g} after {out['steps']} steps), diverged "
          f"{out['diverged']} (non-finite or |x_i| > {out['diverge_bound']:g})")
    for name, item in out["premise_violations"].items():
        print(f"  premise {name}: {item['count']} ({item['fraction']})")
    print(f"  alpha < 0: {out['alpha_negative']}")
    if out.get("empirical_roa"):
        print(roa_line(out["empirical_roa"]))
    if out["diagnosis"] is not None:
        counts = ", ".join(f"{k} {v}" for k, v in out["diagnosis_summary"].items())
        print(f"proof diagnosis of {len(out['diagnosis'])} examples: "
              f"{out['diagnosis_note'] or counts or 'no examples'}")
    if args.kernel:
        print(kernel_line(out["viability_kernel"]))
    print("FAILED: " + "; ".join(failures) if failures else "survived")
    if args.json:
        print(f"wrote {write_json_atomic(args.json, out)}")
    if args.plot:
        from jaxverify.plots import plot_validation, save_figure

        fig = plot_validation(**figure_data(report, cert, net, loop))
        print(f"wrote {save_figure(fig, args.plot)}")
    return EXIT_NEGATIVE if failures else 0


def kernel_unavailable(loop, net) -> str | None:
    """Why the viability kernel does not apply to this loop and network (it needs a two-state
    plant with an IQC range and a network with an input bound), or None."""
    if loop.n != 2:
        return (f"expected a two-state plant (the kernel is estimated on a grid), got {loop.n} "
                f"states")
    if loop.plant.nu_bound is None:
        return ("expected a plant with an IQC range |nu| <= nu_bound (the premise the kernel "
                "keeps), got none")
    if net.u_max is None:
        return ("expected a network with an input bound u_max (the inputs the kernel allows), "
                "got an unsaturated one")
    return None


def kernel_failures(k: dict) -> list[str]:
    """The validation failure of a :func:`kernel_report` whose certified ellipse holds grid
    states outside the kernel (none otherwise)."""
    if not k["certified_states_outside"]:
        return []
    return [f"the certified ellipse holds {k['certified_states_outside']} grid states outside "
            f"the viability kernel: from those no input within u_max keeps the IQC's range, so "
            f"no sound certificate can claim them (re-check the certificate, or refine --kernel)"]


def kernel_report(points: int, cert, loop, net) -> dict:
    """The viability kernel fitted around the certified ellipse, and how the certificate
    compares with it (the JSON of ``--kernel``; train's final stage reports it too)."""
    from jaxverify.certificates.result import Ellipsoid
    from jaxverify.validation import fit_viability_kernel

    t0 = time.perf_counter()
    P1 = np.asarray(cert.variables["P"], np.float64)[:loop.n, :loop.n]  # as validated
    half = 2 * np.sqrt(np.diag(np.linalg.inv(P1)))  # twice the ellipse's bounding box
    k = fit_viability_kernel(loop.plant, float(net.u_max), np.stack([-half, half], 1),
                             points=points, progress=ProgressLine)
    area = Ellipsoid(P1).volume  # the ellipse x' P1 x <= 1
    e = k.ellipse.area
    return {**k.to_json_dict(), "u_max": float(net.u_max), "nu_bound": loop.plant.nu_bound,
            "certified_to_kernel": area / k.area if k.area > 0 else None,
            "certified_to_kernel_ellipse": area / e if e > 0 else None,
            "certified_states_outside": k.outside(P1),
            "seconds": round(time.perf_counter() - t0, 3)}


def kernel_line(k: dict) -> str:
    """The summary line of ``--kernel`` (its JSON dict)."""
    def num(x):
        return "n/a" if x is None else f"{x:.4g}"

    box = " x ".join(f"[{lo:.3g}, {hi:.3g}]" for lo, hi in k["box"])
    grid = " x ".join(str(g) for g in k["grid"])
    notes = [w for w, on in (("box_limited", k["box_limited"]),
                             ("not settled: raise the iterations", not k["settled"])) if on]
    return (f"viability kernel (some input |u| <= {k['u_max']:g} keeps |nu| <= "
            f"{k['nu_bound']:g}): area {num(k['area'])}, largest centred ellipse in it "
            f"{num(k['ellipse']['area'])}; certified/kernel {num(k['certified_to_kernel'])}, "
            f"certified/its ellipse {num(k['certified_to_kernel_ellipse'])}; "
            f"{k['certified_states_outside']} certified grid states outside it; {grid} grid over "
            f"{box}, {k['iterations']} iterations, {k['seconds']:.1f} s"
            + "".join(f", {w}" for w in notes))


def _keep_interrupted(args, report, check) -> int:
    """A Ctrl-C after the first Monte-Carlo chunk: the partial report to ``--json``; 130."""
    mc = report.monte_carlo
    what = (f"{mc.samples_completed} of {mc.samples} samples, interrupted during "
            f"{report.interrupted.replace('_', ' ')}")
    if not args.json:
        return interrupted(f"validate stopped ({what}); no --json, nothing kept")
    out = {**report.to_json_dict(), "certificate_check": check_record(check)}
    return interrupted(f"kept the partial report ({what}) in {write_json_atomic(args.json, out)}")
