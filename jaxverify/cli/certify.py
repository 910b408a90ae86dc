"""``jaxverify certify``: the certificate SDP from the command line (see :mod:`jaxverify.cli`).

Single run: prints one table row and the reasons why the result is not sound, writes the
certificate JSON (atomically); exit code 1 when it is not verified. ``--grid NAME=V1,V2``
(repeatable): the product of the values, one progress line and one JSON line per point as it
finishes, appended to the ``--json`` file under a lock (a crash or Ctrl-C keeps what finished);
a setting error at one point is recorded for that point and the exit code is 2, else 1 when no
point verified. ``--search-delta-rho LO,HI``:
:func:`~jaxverify.certificates.largest_certified_roa`, one JSON line per evaluation and a
final ``{"kind": "search", ...}`` line.
"""

from __future__ import annotations

import contextlib

import numpy as np

from jaxverify.cli._common import (
    CONFIG_HELP,
    EXIT_NEGATIVE,
    EXIT_USAGE,
    MAX_INTERVAL,
    SYSTEM_HELP,
    UMAX_HELP,
    WEIGHTS_HELP,
    CLIError,
    check_g,
    check_network,
    check_number,
    check_phi,
    check_trigger_flags,
    exit_codes_epilog,
    load_network,
    load_system_arg,
    parse_floats,
    parse_umax,
)
from jaxverify.cli._executor import add_executor_args, executor_from_args
from jaxverify.cli._output import (
    PLOT_SUFFIXES,
    JsonLinesSink,
    check_output_path,
    interrupted,
    write_json_atomic,
)
from jaxverify.certificates.saturation import MAX_ROUNDS as SAT_MAX_ROUNDS, ROUNDS as SAT_ROUNDS
from jaxverify.errors import JaxVerifyError

GRID_NAMES = ("delta_rho", "delta_sigma", "vartheta_min", "vartheta_max", "eps1", "eps2",
              "s_max", "xi_ratio")
MAX_RADII_ROUNDS = 10
"""The most ``--radii-rounds`` (each a full solve)."""
INTERVAL_NAMES = ("vartheta_min", "vartheta_max", "s_max")
"""Settings bounded by :data:`~jaxverify.cli._common.MAX_INTERVAL` (one LMI or prediction per
step: the problem grows with them)."""


def add_parser(sub) -> None:
    p = sub.add_parser(
        "certify",
        help="compute an LMI certificate (ellipsoidal RoA) for periodic / event- / self-triggered",
        description="Solve the certificate SDP for a loop (default the paper's pendulum; --system "
                    "for your own plant) (Theorem 1 for etc, Theorem 2 "
                    "for stc, Yin et al. 2022 for periodic) and report the certified ellipsoid.",
        epilog=exit_codes_epilog("no verified certificate (single run), no point verified "
                                 "(--grid, --search-delta-rho)"),
    )
    p.add_argument("--scheme", choices=("periodic", "etc", "stc"), default="etc",
                   help="periodic: sampling at every step (baseline); etc: Theorem 1; stc: Theorem 2")
    p.add_argument("--profile", choices=("sound", "paper"), default="sound",
                   help="sound (DESIGN.md conventions) or the paper's choices (sound=False)")
    p.add_argument("--delta-rho", type=float, default=0.35,
                   help="first-layer pre-activation box |p1| <= delta_rho")
    p.add_argument("--delta-sigma", type=float, default=None,
                   help="upper sector bound (sound: >= the activation's, default computed; "
                        "paper: used as given, default 1)")
    p.add_argument("--vartheta-min", type=int, default=1,
                   help=f"smallest sampling interval (etc), 1 to {MAX_INTERVAL}")
    p.add_argument("--vartheta-max", type=int, default=5,
                   help=f"largest sampling interval (etc), --vartheta-min to {MAX_INTERVAL}")
    p.add_argument("--eps1", type=float, default=None,
                   help="epsilon_1 (default 0.003 for etc, 0.8 for stc)")
    p.add_argument("--eps2", type=float, default=None,
                   help="epsilon_2 (default 0.002 for etc, 0.6 for stc)")
    p.add_argument("--mu", type=float, default=0.05, help="mu of (as3) (etc), in [0, 1)")
    p.add_argument("--g", type=float, default=500.0,
                   help="g of (asl) (etc): g > 0 with 1 - mu - 1/g >= 0 (Theorem 1)")
    p.add_argument("--s-max", type=int, default=10,
                   help=f"s_bar of the self trigger (stc), 1 to {MAX_INTERVAL}")
    p.add_argument("--xi-ratio", type=float, default=None,
                   help="etc, stc: impose Xi1 >= C Xi2 (without it the trace objective makes "
                        "the trigger fire at every check)")
    p.add_argument("--objective", choices=("trace", "logdet"), default="trace",
                   help="min trace(P1), or max volume by majorization-minimization")
    p.add_argument("--with-sector", action="store_true",
                   help="stack the pointwise sector IQC on the system's IQCs (the pendulum's: "
                        "off-by-one)")
    p.add_argument("--system", default="pendulum", help=SYSTEM_HELP + " (default: pendulum)")
    p.add_argument("--phi", type=float, default=None,
                   help="the pendulum's IQC range |x1| <= phi in rad, in (0, pi] (default 0.73, "
                        "its system file's; with --system pendulum only: a file gives its own "
                        "nu_range)")
    p.add_argument("--weights", default=None,
                   help=WEIGHTS_HELP)
    p.add_argument("--umax", type=float, default=0.7, help=UMAX_HELP)
    p.add_argument("--bounds", choices=("ibp", "crown"), default=None,
                   help="pre-activation intervals behind the local sectors: interval bound "
                        "propagation, or CROWN over the region polytope (never wider); default "
                        "crown for the sound profile, ibp (the paper's) for the paper profile")
    p.add_argument("--region-radii", choices=("shared", "per-neuron"), default="shared",
                   help="shared: |W1_j x| <= delta_rho for every first-layer neuron; per-neuron: "
                        "solve, set each radius from the ellipse's extent along W1_j (the "
                        "largest kept at delta_rho), re-solve (--radii-rounds times); the "
                        "largest verified ellipse is reported")
    p.add_argument("--radii-rounds", type=int, default=2,
                   help=f"re-solves of --region-radii per-neuron (an integer in [1, {MAX_RADII_ROUNDS}])")
    p.add_argument("--saturation", choices=("model", "generalized", "ignore"), default="model",
                   help="sound profile: model the saturation as one more sector-bounded layer "
                        "(its local sector on the region), by the generalized sector condition "
                        "(--scheme etc only: the weakest controller the proof allows for is a "
                        "linear one it chooses, solved in rounds; larger ellipses at larger "
                        "--delta-rho), or ignore it (recorded as unsound)")
    p.add_argument("--saturation-rounds", type=int, default=SAT_ROUNDS,
                   help=f"--saturation generalized: the most rounds of the convex-concave "
                        f"procedure (an integer in [1, {SAT_MAX_ROUNDS}]): solves with "
                        f"--objective trace, linearisation points b0 of (gs3) among log det's "
                        f"steps with logdet; it stops earlier once a round gains less than "
                        f"0.1 %% of the objective")
    p.add_argument("--solver", default="IPM",
                   help="IPM (built in, default) or a cvxpy solver name (CLARABEL, SCS, ...)")
    p.add_argument("--fallback", default="none",
                   help="solver tried if the first fails, e.g. CLARABEL (minutes at the paper's "
                        "size; default none)")
    p.add_argument("--solver-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="solver keyword (repeatable), e.g. tol_feas=1e-8 or "
                        "chordal_decomposition_enable=false; checked before the build: the "
                        "IPM's against its options, a cvxpy solver's (CLARABEL, SCS, ...) by a "
                        "trial solve of a 2 x 2 SDP with them, which also refuses a solver "
                        "that cannot solve SDPs")
    p.add_argument("--eps-margin", type=float, default=None,
                   help="margin imposed on strict LMIs in the solve (default 1e-5, at least "
                        "1e-9); the float64 check still only needs 1e-9")
    p.add_argument("--nonstrict-margin", type=float, default=None,
                   help="margin imposed on nonstrict LMIs in the solve (default 1e-6, >= 0)")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2,..",
                   help=f"sweep a setting (repeatable; the product is run): {', '.join(GRID_NAMES)}")
    p.add_argument("--search-delta-rho", default=None, metavar="LO,HI",
                   help="search delta_rho in [LO, HI] for the largest certified ellipsoid")
    p.add_argument("--search-tol", type=float, default=0.01,
                   help="bracket width of the search (a finite number > 0)")
    add_executor_args(p, "the points of --grid / --search-delta-rho (a search evaluates "
                         "the first points of both of its branches at once, then one "
                         "point after the other: each depends on the last)")
    p.add_argument("--json", default=None,
                   help="single run: the certificate as JSON (replaced atomically); --grid / "
                        "--search: JSON lines, one per finished point, appended as each "
                        "finishes (existing rows are kept; one writer at a time, by file lock)")
    p.add_argument("--plot", default=None,
                   help="ellipses and region lines (.png, .pdf or .svg)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help=CONFIG_HELP)
    p.set_defaults(handler=run, config_parser=p)


def _parse_grid(items: list[str]) -> list[tuple[str, list[float]]]:
    out = []
    for item in items:
        name, sep, values = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in GRID_NAMES:
            raise CLIError("--grid", f"expected NAME=V1,V2 with NAME in {', '.join(GRID_NAMES)}, "
                                     f"got {item!r}")
        if any(name == n for n, _ in out):
            raise CLIError("--grid", f"expected each name once, got {name!r} twice")
        numbers = parse_floats(values, "--grid")
        if name in INTERVAL_NAMES and max(numbers) > MAX_INTERVAL:
            raise CLIError("--grid", f"expected {name} values <= {MAX_INTERVAL}, got "
                                     f"{max(numbers):g} in {item!r}")
        out.append((name, numbers))
    return out


def _check_settings(args) -> None:
    """The numeric flags, each named in its error (the library's own checks name the setting
    only): finite, in range, the interval settings at most :data:`MAX_INTERVAL`."""
    check_number("--s-max", args.s_max, lo=1, hi=MAX_INTERVAL, integer=True)
    check_number("--vartheta-min", args.vartheta_min, lo=1, hi=MAX_INTERVAL, integer=True)
    check_number("--vartheta-max", args.vartheta_max, lo=1, hi=MAX_INTERVAL, integer=True)
    check_number("--delta-rho", args.delta_rho, lo=0, lo_open=True)
    check_phi(args.phi, args.system)
    check_number("--radii-rounds", args.radii_rounds, lo=1, hi=MAX_RADII_ROUNDS, integer=True)
    check_number("--saturation-rounds", args.saturation_rounds, lo=1, hi=SAT_MAX_ROUNDS,
                 integer=True)
    if args.saturation == "generalized" and (args.scheme != "etc" or args.profile != "sound"):
        raise CLIError("--saturation", f"expected generalized with --scheme etc --profile sound "
                                       f"(Theorem 1), got --scheme {args.scheme} --profile "
                                       f"{args.profile}")
    if args.bounds == "crown" and args.profile == "paper":
        raise CLIError("--bounds", "expected ibp with --profile paper (the paper's IBP), got crown")
    for flag, value in (("--delta-sigma", args.delta_sigma), ("--xi-ratio", args.xi_ratio)):
        if value is not None:
            check_number(flag, value, lo=0, lo_open=True)
    check_trigger_flags(args, ("--eps1", "--eps2"))  # when given (None: the scheme's default)
    if args.scheme == "etc":
        check_trigger_flags(args, ("--mu",))
        check_g(args.mu, args.g, where="Remark 1, Theorem 1; used by --scheme etc")
    if args.eps_margin is not None:
        from jaxverify.sdp import SolverOptions

        check_number("--eps-margin", args.eps_margin, lo=SolverOptions.check_margin,
                     note=" (the margin the float64 check needs)")
    if args.nonstrict_margin is not None:
        check_number("--nonstrict-margin", args.nonstrict_margin, lo=0)


def _check_solvers(options, user_keys=()) -> None:
    """``--solver`` and ``--fallback`` name available solvers; a cvxpy solver must solve SDPs
    and take its options (``user_keys``: those of ``--solver-opt``), tried before the build
    (:func:`_check_cvxpy_solver`; cvxpy is imported only for a name that is not built in)."""
    from jaxverify.sdp.solve import BUILTIN_SOLVERS, available_solvers

    for flag, name in (("--solver", options.solver), ("--fallback", options.fallback)):
        if name is None or name in BUILTIN_SOLVERS:
            continue
        names = available_solvers()
        if name not in names:
            extra = " or none" if flag == "--fallback" else ""
            raise CLIError(flag, f"expected a solver in {', '.join(names)}{extra}, got {name!r}")
        _check_cvxpy_solver(flag, name, options.kwargs_for(name),
                            user_keys if flag == "--solver" else ())


def _check_ipm_opts(opts: dict) -> None:
    """``--solver-opt`` of the built-in IPM: known keys; tolerances finite >= 0, ``max_iter``
    an integer >= 1."""
    import dataclasses

    from jaxverify.sdp.ipm import IPMOptions

    fields = {f.name: f for f in dataclasses.fields(IPMOptions)}
    for key, value in opts.items():
        if key not in fields:
            raise CLIError("--solver-opt", f"expected an IPM option in {', '.join(fields)}, "
                                           f"got {key!r}")
        integer = key == "max_iter"
        number = not isinstance(value, bool) and isinstance(value, int if integer else (int, float))
        if not (number and np.isfinite(value) and value >= (1 if integer else 0)):
            what = "an integer >= 1" if integer else "a finite number >= 0"
            raise CLIError("--solver-opt", f"expected {key} {what}, got {key}={value!r}")


_PROBE_ITER_KEYS = {"SCS": "max_iters", "CLARABEL": "max_iter"}
"""The iteration limit of the cvxpy solvers whose trial solve :func:`_check_cvxpy_solver`
caps at one iteration (so that no option, such as a zero tolerance, can make it run long)."""


def _trial_solve(name: str, kwargs: dict) -> Exception | None:
    """Solves ``min trace X s.t. X >= 0, X_11 = 1`` (a 2 x 2 SDP) with the cvxpy solver ``name``
    and ``kwargs`` as :func:`jaxverify.sdp.solve` would pass them: the error it raises (an
    unknown keyword, a value of the wrong type, a solver that cannot solve SDPs), or None."""
    import warnings

    import cvxpy as cp

    X = cp.Variable((2, 2), symmetric=True)
    problem = cp.Problem(cp.Minimize(cp.trace(X)), [X >> 0, X[0, 0] == 1])
    try:
        with warnings.catch_warnings():  # "inaccurate" after one iteration: not the user's
            warnings.simplefilter("ignore")
            problem.solve(solver=name, **kwargs)
    except (TypeError, ValueError, cp.error.SolverError) as exc:
        return exc
    return None


def _check_cvxpy_solver(flag: str, name: str, kwargs: dict, user_keys=()) -> None:
    """A cvxpy solver and its options, before the build: trial solves of a 2 x 2 SDP
    (:func:`_trial_solve`) with every option, the iteration limit capped at 1 where its key is
    known (:data:`_PROBE_ITER_KEYS`; so that no option, such as a zero tolerance, makes the
    trial long), and with the limit given, alone. A solver that cannot solve SDPs is a
    :class:`CLIError` naming ``flag`` (``--solver``, ``--fallback``); an option it refuses, one
    naming ``--solver-opt`` and the first key of ``user_keys`` that it refuses alone."""
    import cvxpy as cp

    iter_key = _PROBE_ITER_KEYS.get(name)

    def trial(opts: dict, cap: bool = True) -> Exception | None:
        opts = {k: v for k, v in opts.items() if k != "verbose"}  # cvxpy's own; no output
        if cap and iter_key is not None:
            opts[iter_key] = 1
        return _trial_solve(name, opts)

    trials = [(kwargs, True)] + ([({iter_key: kwargs[iter_key]}, False)]
                                 if iter_key in kwargs else [])
    for opts, cap in trials:
        exc = trial(opts, cap)
        if exc is None:
            continue
        if isinstance(exc, cp.error.SolverError):
            if "cannot solve this problem" in str(exc):
                raise CLIError(flag, f"expected a solver of semidefinite programs, got {name!r} "
                               f"(cvxpy: {' '.join(str(exc).split())})")
            continue  # the options were taken; the 1-iteration trial itself failed
        key = next((k for k in user_keys if k in opts
                    and trial({k: opts[k]}, cap=k != iter_key) is not None), None)
        got = f"{key}={opts[key]!r}" if key else "these settings together"
        raise CLIError("--solver-opt", f"expected settings that the solver {name} accepts, got "
                                       f"{got} ({type(exc).__name__}: "
                                       f"{' '.join(str(exc).split())})")


def _parse_solver_opts(items: list[str], solver: str = "IPM") -> dict:
    """``["tol_feas=1e-8", "presolve_enable=false"]`` -> ``{"tol_feas": 1e-8, ...}``; for the
    built-in IPM the keys and values are checked."""
    out = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise CLIError("--solver-opt", f"expected KEY=VALUE, got {item!r}")
        low = text.strip().lower()
        if low in ("true", "false"):
            value = low == "true"
        else:
            try:
                value = int(text) if low.lstrip("-").isdigit() else float(text)
            except ValueError:
                value = text.strip()
        out[key.strip()] = value
    if solver.upper() == "IPM":
        _check_ipm_opts(out)
    return out


def run(args) -> int:
    """``jaxverify certify``: one point, a grid, or a search over delta_rho.

    The output paths are checked first; the ``--json`` file of a grid or a search is appended
    to under a lock (:class:`~jaxverify.cli._output.JsonLinesSink`). Ctrl-C keeps the rows
    written so far and exits 130.
    """
    many = bool(args.grid or args.search_delta_rho)
    json_path = check_output_path("--json", args.json, what="JSON-lines file" if many else "file")
    check_output_path("--plot", args.plot, PLOT_SUFFIXES)
    sink = JsonLinesSink(json_path) if many and json_path is not None else None
    try:
        return _run(args, sink)
    except KeyboardInterrupt:
        if sink is not None:
            return interrupted(f"kept {sink.written} completed points in {sink.path}")
        return interrupted("certify stopped before it finished")


def _run(args, sink: JsonLinesSink | None) -> int:
    import inspect

    import jax

    from jaxverify.certificates import (
        CERTIFY, binding_text, certificate_summary, weakest_controller_text,
    )
    from jaxverify.certificates.schemes import DEFAULT_EPS
    from jaxverify.sdp import SolverOptions
    from jaxverify.sdp.solve import CLARABEL_TOLERANCES
    from jaxverify.systems import pendulum
    _check_settings(args)
    grid = _parse_grid(args.grid)
    search = parse_floats(args.search_delta_rho, "--search-delta-rho") \
        if args.search_delta_rho else None
    if search is not None and (len(search) != 2 or not 0 < search[0] < search[1]):
        raise CLIError("--search-delta-rho", f"expected LO,HI with 0 < LO < HI, got "
                                             f"{args.search_delta_rho!r}")
    if args.region_radii == "per-neuron" and grid:
        raise CLIError("--region-radii", "per-neuron radii refine one point or the best point "
                                         "of --search-delta-rho, not a --grid")
    if search is not None and grid:
        raise CLIError("--search-delta-rho", "expected either --grid or --search-delta-rho, "
                                             "not both")
    if search is not None:
        check_number("--search-tol", args.search_tol, lo=0, lo_open=True)
    if args.executor != "local" and not grid and search is None:
        raise CLIError("--executor", f"expected --grid or --search-delta-rho with --executor "
                                     f"{args.executor} (their points are its tasks), got a "
                                     f"single point")
    executor = executor_from_args(args)  # Ray missing: one line, before any work
    fn = CERTIFY[args.scheme]
    accepted = set(inspect.signature(fn).parameters)
    for name, _ in grid:
        if name not in accepted:
            raise CLIError("--grid", f"{name} is not a setting of --scheme {args.scheme}")
    if args.xi_ratio is not None and "xi_ratio" not in accepted:
        raise CLIError("--xi-ratio", f"only for --scheme etc and stc (Theorems 1, 2), got "
                                     f"--scheme {args.scheme}")
    if "vartheta_min" in accepted and args.vartheta_min > args.vartheta_max and not any(
            name in ("vartheta_min", "vartheta_max") for name, _ in grid):
        raise CLIError("--vartheta-max", f"expected --vartheta-max >= --vartheta-min = "
                                         f"{args.vartheta_min}, got {args.vartheta_max}")
    eps1 = args.eps1 if args.eps1 is not None else DEFAULT_EPS[args.scheme][0]
    eps2 = args.eps2 if args.eps2 is not None else DEFAULT_EPS[args.scheme][1]
    fallback = None if args.fallback.lower() == "none" else args.fallback
    margins = {k: v for k, v in (("eps", args.eps_margin), ("nonstrict_eps", args.nonstrict_margin))
               if v is not None}
    clarabel = dict(CLARABEL_TOLERANCES)
    solver_kwargs = clarabel if args.solver.upper() == "CLARABEL" else {}
    user_opts = _parse_solver_opts(args.solver_opt, args.solver)
    solver_kwargs.update(user_opts)
    fallback_kwargs = clarabel if fallback is not None and fallback.upper() == "CLARABEL" else {}
    try:
        options = SolverOptions(solver=args.solver, fallback=fallback, solver_kwargs=solver_kwargs,
                                fallback_kwargs=fallback_kwargs, **margins)
    except JaxVerifyError as exc:
        raise CLIError("--solver", str(exc)) from None
    _check_solvers(options, tuple(user_opts))
    u_max = parse_umax(args.umax)
    base = {"delta_rho": args.delta_rho, "delta_sigma": args.delta_sigma,
            "vartheta_min": args.vartheta_min, "vartheta_max": args.vartheta_max,
            "eps1": eps1, "eps2": eps2, "mu": args.mu, "g": args.g, "s_max": args.s_max,
            "profile": args.profile, "objective": args.objective, "options": options,
            "saturation": args.saturation, "xi_ratio": args.xi_ratio, "bounds": args.bounds,
            "saturation_rounds": args.saturation_rounds}  # each scheme takes what it accepts
    with jax.enable_x64(True):
        net, weights_path = load_network(args.weights, u_max)
        try:
            loop = (load_system_arg(args.system).loop(args.profile, args.with_sector)
                    if args.phi is None else
                    pendulum(phi=args.phi, profile=args.profile, with_sector=args.with_sector))
        except JaxVerifyError as exc:
            raise CLIError("--system", str(exc)) from None
        check_network(net, loop, certificate=True)
        base["weights_path"] = weights_path

        def certify(overrides):
            kwargs = {k: v for k, v in {**base, **overrides}.items() if k in accepted}
            for name in ("vartheta_min", "vartheta_max", "s_max"):
                if name in kwargs and float(kwargs[name]).is_integer():
                    kwargs[name] = int(kwargs[name])
            return fn(loop, net, **kwargs)

        if grid or search is not None:
            with sink if sink is not None else contextlib.nullcontext(), executor:
                return _run_many(args, certify, grid, search, net, loop, sink, executor)
        if args.region_radii == "per-neuron":
            cert, rows = _per_neuron(args, certify, net, args.delta_rho)
        else:
            cert = certify({})
            rows = [("", certificate_summary(cert))]
    _print_table(rows)
    binding = binding_text(cert)
    if binding is not None:
        print(f"binding: {binding} (each LMI family's share of the duals)")
    weakest = weakest_controller_text(cert)
    if weakest is not None:
        print(f"weakest controller (gs1): {weakest}")
    if cert.message:
        print(f"message: {cert.message}")
    for reason in cert.unsound_reasons:
        print(f"unsound: {reason}")
    if args.json:
        print(f"wrote {write_json_atomic(args.json, cert.to_json_dict(), indent=1)}")
    _maybe_plot(args, [cert], net, loop)
    return 0 if cert.verified else EXIT_NEGATIVE


def _point_task(certify, overrides: dict):
    """One point of a grid or a search, where the executor runs it: ``(JSON record, summary,
    certificate)``; a setting error is recorded (summary and certificate None)."""
    from jaxverify.certificates import certificate_summary

    record = {"kind": "point", "point": overrides}
    try:
        cert = certify(overrides)
    except JaxVerifyError as exc:
        record["error"] = str(exc)
        return record, None, None
    record["certificate"] = cert.to_json_dict()
    return record, certificate_summary(cert), cert


def _label(overrides: dict) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in overrides.items())


def _run_many(args, certify, grid, search, net, loop, sink: JsonLinesSink | None,
              executor) -> int:
    """A grid or a search; every point a task of ``executor``, its record written to ``sink``
    as it comes, in the order of the points (the grid's product, the search's evaluations)."""
    import functools
    import itertools

    from jaxverify.certificates import largest_certified_roa
    from jaxverify.certificates.search import first_points
    from jaxverify.executor import TaskFailure

    rows, certs, errors = [], [], 0
    task = functools.partial(_point_task, certify)

    def finished(overrides, result, index, total):
        """A point's result, in order: the table row, the progress line, the JSON line."""
        nonlocal errors
        label = _label(overrides)
        if isinstance(result, TaskFailure):
            result = ({"kind": "point", "point": overrides,
                       "error": f"lost its worker {result.attempts} times ({result.error})"},
                      None, None)
        record, summary, cert = result
        if cert is None:
            errors += 1
            rows.append((label, {"status": f"error: {record['error']}"}))
        else:
            rows.append((label, summary))
            certs.append(cert)
            print(f"[{index}/{total}] {label}: {summary['status']}", flush=True)
        if sink is not None:
            sink.write(record)
        return cert

    def started(overrides, index, total):
        print(f"[{index}/{total}] {_label(overrides)} ...", flush=True)

    if grid:
        names = [n for n, _ in grid]
        points = [dict(zip(names, values)) for values in itertools.product(*[v for _, v in grid])]
        total = len(points)
        results = executor.map(task, points, failures="return",
                               on_start=lambda i: started(points[i], i + 1, total))
        for i, (overrides, result) in enumerate(zip(points, results), start=1):
            finished(overrides, result, i, total)
    else:
        counter = itertools.count(1)
        done = {}
        if executor.width > 1:  # the first points of the search, as many as run at once
            first = [{"delta_rho": r}
                     for r in first_points(search[0], search[1])[:executor.width]]
            done = dict(zip([p["delta_rho"] for p in first],
                            executor.map(task, first, failures="return")))

        def evaluate(r):
            index, overrides = next(counter), {"delta_rho": r}
            if float(r) in done:
                result = done.pop(float(r))
            else:
                started(overrides, index, "?")
                result = next(iter(executor.map(task, [overrides], failures="return")))
            return finished(overrides, result, index, "?")

        result = largest_certified_roa(evaluate, search[0], search[1], tol=args.search_tol)
        best = result.best
        summary = {"kind": "search", "lo": search[0], "hi": search[1],
                   "tol_achieved": result.tol_achieved, "feasible_max": result.feasible_max,
                   "best_delta_rho": None if best is None else best.settings["delta_rho"],
                   "best_area": None if best is None else best.ellipsoid.volume,
                   "evaluations": len(result.trace)}
        if sink is not None:
            sink.write(summary)
        print(f"search: best delta_rho = {summary['best_delta_rho']}, area = "
              f"{summary['best_area']}, tolerance achieved {result.tol_achieved:.3g}")
        if best is not None and args.region_radii == "per-neuron":
            best, refined = _per_neuron(args, certify, net, best.settings["delta_rho"],
                                        sink=sink, skip_first=best)
            rows.extend(refined)
        certs = [best] if best is not None else []
    _print_table(rows)
    if sink is not None:
        print(f"wrote {sink.path}")
    _maybe_plot(args, certs, net, loop)
    if errors:
        return EXIT_USAGE
    return 0 if any(c.verified for c in certs) else EXIT_NEGATIVE


def _per_neuron(args, certify, net, delta_rho, sink=None, skip_first=None):
    """``--region-radii per-neuron``: :func:`~jaxverify.certificates.refine_region_radii` from
    ``delta_rho`` (``skip_first``: its certificate, already solved); ``(best, table rows)``."""
    from jaxverify.certificates import certificate_summary, refine_region_radii

    rows = []

    def solve(radii):
        shared = np.ndim(radii) == 0
        if shared and skip_first is not None:
            cert = skip_first
        else:
            value = float(radii) if shared else [float(r) for r in radii]
            cert = certify({"delta_rho": value})
        label = (f"delta_rho={float(radii):g}" if shared else
                 f"per-neuron radii {np.min(radii):.4g}..{np.max(radii):.4g}")
        summary = certificate_summary(cert)
        print(f"[radii {len(rows) + 1}/{args.radii_rounds + 1}] {label}: {summary['status']}",
              flush=True)
        rows.append((label, summary))
        if sink is not None and not (shared and skip_first is not None):
            sink.write({"kind": "point", "point": {"delta_rho": cert.settings["delta_rho"]},
                        "certificate": cert.to_json_dict()})
        return cert

    result = refine_region_radii(solve, np.asarray(net.weights[0]), delta_rho,
                                 rounds=args.radii_rounds)
    best = result.best if result.best is not None else result.certificates[-1]
    return best, rows


def _fmt(value, spec):
    width = spec.split(".")[0]
    return format("-", f">{width}") if value is None else format(value, spec)


def _print_table(rows) -> None:
    print(f"{'point':<34} {'status':<18} {'verified':>8} {'sound':>6} {'trace P1':>10} {'area':>9} "
          f"{'build s':>8} {'solve s':>8} {'check s':>8}")
    for label, s in rows:
        if "verified" not in s:
            print(f"{label or '-':<34} {s['status']}")
            continue
        print(f"{label or '-':<34} {s['status']:<18} {s['verified']!s:>8} {s['sound']!s:>6} "
              f"{_fmt(s['trace_P1'], '10.4g')} {_fmt(s['area'], '9.4g')} "
              f"{_fmt(s['build_s'], '8.2f')} {_fmt(s['solve_s'], '8.2f')} {_fmt(s['check_s'], '8.2f')}")


def _maybe_plot(args, certs, net, loop) -> None:
    if not args.plot:
        return
    from jaxverify.plots import plot_roa, save_figure

    fig = plot_roa([c for c in certs if c is not None], None, np.asarray(net.weights[0]),
                   phi=loop.plant.nu_bound)
    print(f"wrote {save_figure(fig, args.plot)}")

