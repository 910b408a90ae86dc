"""The ``jaxverify`` command line.

``jaxverify simulate`` runs the paper's pendulum loop under periodic, event-triggered or
self-triggered sampling, prints the transmission counts, and writes JSON and a figure.
``jaxverify certify`` solves the certificate SDP (one point, a grid, or a search over
delta_rho), prints a table and writes the certificates as JSON and the ellipses as a figure.
Bad input gets one line naming the flag and what was expected, and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from jaxverify.errors import JaxVerifyError

EXIT_USAGE = 2


class CLIError(Exception):
    """Bad command-line input: ``flag`` and what was expected."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")


def parse_floats(text: str, flag: str) -> list[float]:
    """``"0.19,3.5"`` -> ``[0.19, 3.5]``."""
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise CLIError(flag, f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(np.isfinite(values)):
        raise CLIError(flag, f"expected finite comma-separated numbers, got {text!r}")
    return values


def parse_states(text: str, n: int, flag: str) -> np.ndarray:
    """``"0.19,3.5;0.43,3.0"`` -> array (N, n)."""
    rows = [parse_floats(row, flag) for row in text.split(";") if row.strip()]
    if not rows or any(len(r) != n for r in rows):
        raise CLIError(flag, f"expected states of {n} numbers each ('a,b' or 'a,b;c,d'), got {text!r}")
    return np.asarray(rows, dtype=np.float64)


def parse_varthetas(text: str, flag: str = "--vartheta") -> list[int]:
    values = parse_floats(text, flag)
    if any(v < 1 or v != int(v) for v in values):
        raise CLIError(flag, f"expected integers >= 1 (e.g. 4 or 1,2,3,4), got {text!r}")
    return [int(v) for v in values]


def parse_spd(text: str, n: int, flag: str) -> np.ndarray:
    """``"a,b;c,d"`` -> a symmetric positive-definite (n, n) matrix."""
    rows = [parse_floats(row, flag) for row in text.split(";") if row.strip()]
    if len(rows) != n or any(len(r) != n for r in rows):
        shape = (len(rows), len(rows[0]) if rows else 0) if len({len(r) for r in rows}) <= 1 else "ragged"
        raise CLIError(flag, f"expected a {n}x{n} matrix 'a,b;c,d', got shape {shape} from {text!r}")
    mat = np.asarray(rows, dtype=np.float64)
    if not np.allclose(mat, mat.T):
        raise CLIError(flag, f"expected a symmetric matrix, got {text!r}")
    if np.linalg.eigvalsh(mat).min() <= 0:
        raise CLIError(flag, f"expected a positive-definite matrix, got eigenvalues {np.linalg.eigvalsh(mat)}")
    return mat


def _add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the pendulum loop under periodic / event- / self-triggered sampling",
        description="Simulate the paper's pendulum loop (Section 5) and count transmissions.",
    )
    p.add_argument("--scheme", choices=("periodic", "etc", "stc"), default="etc",
                   help="periodic sampling, dynamic event trigger (ets1), or self trigger (sts1)")
    p.add_argument("--x0", default="0.19,3.5", help="initial state(s): 'x1,x2' or 'a,b;c,d'")
    p.add_argument("--steps", type=int, default=800, help="number of time steps")
    p.add_argument("--vartheta", default="4",
                   help="sampling interval(s) for periodic/etc; a list runs them batched")
    p.add_argument("--eps1", type=float, default=0.003, help="epsilon_1 of (as2) or (st2)")
    p.add_argument("--eps2", type=float, default=0.002, help="epsilon_2 of (as2) or (st2)")
    p.add_argument("--mu", type=float, default=0.05, help="mu of (as3)")
    p.add_argument("--g", type=float, default=500.0, help="g of (asl)")
    p.add_argument("--alpha0", type=float, default=0.0, help="alpha(0) >= 0 of (as3)")
    p.add_argument("--xi1", default="1,0;0,1", help="Xi_1 as 'a,b;c,d' (symmetric, positive definite)")
    p.add_argument("--xi2", default="1,0;0,1", help="Xi_2 as 'a,b;c,d' (symmetric, positive definite)")
    p.add_argument("--s-max", type=int, default=10, help="s_bar of the self trigger (s1)")
    p.add_argument("--umax", type=float, default=0.7,
                   help="input saturation |u| <= umax (0 or negative: none)")
    p.add_argument("--alpha-update", choices=("reset", "paper"), default="reset",
                   help="beta used in (as3) at a transmission: after the error reset (sound) or "
                        "before it (the paper's code)")
    p.add_argument("--profile", choices=("sound", "paper"), default="sound",
                   help="IQC filter of the plotted filter state xi (DESIGN.md item 2)")
    p.add_argument("--weights", default=None,
                   help="directory of W1.csv.. or .npz (default: shared/data/pendulum_tanh_32x32 "
                        "or $JAXVERIFY_WEIGHTS)")
    p.add_argument("--converge-tol", type=float, default=1e-3,
                   help="a run has converged if ||x(steps)|| <= this")
    p.add_argument("--certificate", default=None, metavar="CERT.json",
                   help="take the scheme, Xi1, Xi2, eps1, eps2, mu, g, s_max, umax and the IQC "
                        "filter from a `jaxverify certify` certificate (overrides those flags)")
    p.add_argument("--json", default=None, help="write the runs as JSON here")
    p.add_argument("--plot", default=None, help="write a figure of the runs here (.png)")
    p.set_defaults(handler=run_simulate)


_CERT_SCHEMES = {"event_triggered": "etc", "self_triggered": "stc", "time_triggered": "periodic",
                 "etc": "etc", "stc": "stc", "periodic": "periodic"}


def _matrix_arg(value) -> str:
    return ";".join(",".join(repr(float(v)) for v in row) for row in np.asarray(value, float))


def filter_profile(settings: dict) -> str:
    """``"paper"`` if a certificate's settings record the sector-valued off-by-one filter."""
    return "paper" if any(b.get("filter") == "sector" and b.get("name") == "off_by_one"
                          for b in settings.get("iqc") or []) else "sound"


def apply_certificate(args) -> None:
    """Overrides ``args`` of ``simulate`` with the trigger settings of ``args.certificate``."""
    from jaxverify.certificates import Certificate

    try:
        cert = Certificate.from_json_dict(json.loads(Path(args.certificate).read_text()))
    except (OSError, ValueError) as exc:
        raise CLIError("--certificate", f"cannot read {args.certificate} as JSON: {exc}") from None
    except JaxVerifyError as exc:
        raise CLIError("--certificate", str(exc)) from None
    st = cert.settings
    scheme = _CERT_SCHEMES.get(cert.scheme)
    if scheme is None:
        raise CLIError("--certificate", f"expected a certificate of scheme {sorted(_CERT_SCHEMES)}, "
                                        f"got {cert.scheme!r}")
    args.scheme = scheme
    if scheme != "periodic":
        xi1, xi2 = cert.variables.get("Xi1"), cert.variables.get("Xi2")
        if xi1 is None or xi2 is None:
            raise CLIError("--certificate", f"{args.certificate} has no Xi1, Xi2 (status "
                                            f"{cert.status.value})")
        args.xi1, args.xi2 = _matrix_arg(xi1), _matrix_arg(xi2)
        args.eps1, args.eps2 = float(st["eps1"]), float(st["eps2"])
    if scheme == "etc":
        args.mu, args.g = float(st.get("mu", args.mu)), float(st.get("g", args.g))
    if scheme == "stc":
        args.s_max = int(st.get("s_max", args.s_max))
    args.umax = float(st["u_max"]) if st.get("u_max") else 0.0
    args.profile = filter_profile(st)
    if args.weights is None and st.get("weights"):
        args.weights = st["weights"]


def _load_network(weights: str | None, u_max: float | None):
    from jaxverify.network import WEIGHTS_ENV, find_pendulum_weights, load_weights

    path = Path(weights) if weights else find_pendulum_weights()
    if path is None:
        raise CLIError(
            "--weights",
            "the paper's weights were not found; pass --weights DIR (W1.csv, W2.csv, ...), set "
            f"{WEIGHTS_ENV}, or place shared/data/pendulum_tanh_32x32 beside the repository",
        )
    try:
        return load_weights(path, u_max=u_max), path
    except JaxVerifyError as exc:
        raise CLIError("--weights", str(exc)) from None


def run_simulate(args) -> int:
    import jax
    import jax.numpy as jnp

    from jaxverify import simulate, systems, triggers

    if args.certificate:
        apply_certificate(args)
    if args.steps < 1:
        raise CLIError("--steps", f"expected an integer >= 1, got {args.steps}")
    if args.s_max < 1:
        raise CLIError("--s-max", f"expected an integer >= 1, got {args.s_max}")
    varthetas = parse_varthetas(args.vartheta) if args.scheme != "stc" else []
    u_max = args.umax if args.umax > 0 else None
    with jax.enable_x64(True):
        net, weights_path = _load_network(args.weights, u_max)
        n = net.n
        x0s = parse_states(args.x0, n, "--x0")
        xi1 = parse_spd(args.xi1, n, "--xi1")
        xi2 = parse_spd(args.xi2, n, "--xi2")
        loop = systems.pendulum(profile=args.profile)
        try:
            if args.scheme == "periodic":
                trigger = triggers.Periodic(vartheta=jnp.asarray(varthetas[0]))
            elif args.scheme == "etc":
                trigger = triggers.DynamicEventTrigger(
                    vartheta=jnp.asarray(varthetas[0]), eps1=jnp.asarray(args.eps1),
                    eps2=jnp.asarray(args.eps2), mu=jnp.asarray(args.mu), g=jnp.asarray(args.g),
                    Xi1=jnp.asarray(xi1), Xi2=jnp.asarray(xi2), alpha0=jnp.asarray(args.alpha0),
                    alpha_update=args.alpha_update,
                )
            else:
                trigger = triggers.SelfTrigger(
                    eps1=jnp.asarray(args.eps1), eps2=jnp.asarray(args.eps2), s_max=args.s_max,
                    Xi1=jnp.asarray(xi1), Xi2=jnp.asarray(xi2),
                )
        except JaxVerifyError as exc:
            raise CLIError(f"--{args.scheme} settings", str(exc)) from None
        batch_varthetas = jnp.asarray(varthetas) if varthetas else None
        traj = simulate.rollout_batch(
            loop, net, trigger, jnp.asarray(x0s), args.steps, varthetas=batch_varthetas,
            summary=False,
        )
        runs = _runs_from_trajectory(traj, args, varthetas, x0s, weights_path)
    _print_runs(runs)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps([r["record"] for r in runs], indent=2))
        print(f"wrote {out}")
    if args.plot:
        from jaxverify.plots import plot_simulation

        path = plot_simulation(
            [{"label": r["label"], "eta": r["eta"], "transmission_steps": r["record"]["transmission_steps"]}
             for r in runs],
            args.plot, Ts=0.01,
        )
        print(f"wrote {path}")
    return 0


def _runs_from_trajectory(traj, args, varthetas, x0s, weights_path) -> list[dict]:
    eta = np.asarray(traj.eta)
    sent = np.asarray(traj.transmitted)
    if not varthetas:  # (N, ...) -> (1, N, ...)
        eta, sent = eta[None], sent[None]
    settings = {
        "eps1": args.eps1, "eps2": args.eps2, "mu": args.mu, "g": args.g, "alpha0": args.alpha0,
        "Xi1": parse_spd(args.xi1, x0s.shape[1], "--xi1").tolist(),
        "Xi2": parse_spd(args.xi2, x0s.shape[1], "--xi2").tolist(),
        "s_max": args.s_max, "umax": args.umax if args.umax > 0 else None,
        "alpha_update": args.alpha_update, "profile": args.profile, "weights": str(weights_path),
        "converge_tol": args.converge_tol,
    }
    runs = []
    for iv in range(eta.shape[0]):
        for ix in range(eta.shape[1]):
            steps_sent = np.flatnonzero(sent[iv, ix]).tolist()
            x_final = eta[iv, ix, -1, : x0s.shape[1]]
            vartheta = varthetas[iv] if varthetas else None
            record = {
                "scheme": args.scheme, "vartheta": vartheta, "steps": args.steps,
                "x0": x0s[ix].tolist(), "transmissions": len(steps_sent),
                "transmission_steps": steps_sent,
                "savings": 1.0 - len(steps_sent) / args.steps,
                "x_final": x_final.tolist(),
                "converged": bool(np.all(np.isfinite(x_final))
                                  and np.linalg.norm(x_final) <= args.converge_tol),
                "settings": settings,
            }
            x0_text = "(" + ", ".join(f"{float(v):g}" for v in x0s[ix]) + ")"
            label = f"vartheta={vartheta}" if vartheta else f"x0={x0_text}"
            if varthetas and len(x0s) > 1:
                label += f", x0={x0_text}"
            runs.append({"record": record, "label": label, "eta": eta[iv, ix]})
    return runs


def _print_runs(runs) -> None:
    print(f"{'run':<28} {'transmissions':>13} {'savings':>8}  {'x_final':<26} converged")
    for r in runs:
        rec = r["record"]
        xf = ", ".join(f"{v:+.2e}" for v in rec["x_final"])
        print(f"{r['label']:<28} {rec['transmissions']:>6} / {rec['steps']:<5} {rec['savings']:>7.2%}  "
              f"({xf})  {rec['converged']}")


# ---- jaxverify certify ----------------------------------------------------------------------

GRID_NAMES = ("delta_rho", "delta_sigma", "vartheta_min", "vartheta_max", "eps1", "eps2",
              "s_max", "xi_ratio")
DEFAULT_EPS = {"etc": (0.003, 0.002), "stc": (0.8, 0.6), "periodic": (None, None)}


def _add_certify(sub) -> None:
    p = sub.add_parser(
        "certify",
        help="compute an LMI certificate (ellipsoidal RoA) for periodic / event- / self-triggered",
        description="Solve the certificate SDP for the pendulum loop (Theorem 1 for etc, Theorem 2 "
                    "for stc, Yin et al. 2022 for periodic) and report the certified ellipsoid.",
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
    p.add_argument("--vartheta-min", type=int, default=1, help="smallest sampling interval (etc)")
    p.add_argument("--vartheta-max", type=int, default=5, help="largest sampling interval (etc)")
    p.add_argument("--eps1", type=float, default=None,
                   help="epsilon_1 (default 0.003 for etc, 0.8 for stc)")
    p.add_argument("--eps2", type=float, default=None,
                   help="epsilon_2 (default 0.002 for etc, 0.6 for stc)")
    p.add_argument("--mu", type=float, default=0.05, help="mu of (as3) (etc)")
    p.add_argument("--g", type=float, default=500.0, help="g of (asl) (etc)")
    p.add_argument("--s-max", type=int, default=10, help="s_bar of the self trigger (stc)")
    p.add_argument("--xi-ratio", type=float, default=None,
                   help="etc, stc: impose Xi1 >= C Xi2 (without it the trace objective makes "
                        "the trigger fire at every check)")
    p.add_argument("--objective", choices=("trace", "logdet"), default="trace",
                   help="min trace(P1), or max volume by majorization-minimization")
    p.add_argument("--with-sector", action="store_true",
                   help="stack the pointwise sector IQC on the off-by-one IQC of the plant")
    p.add_argument("--weights", default=None,
                   help="directory of W1.csv.. or .npz (default: shared/data/pendulum_tanh_32x32 "
                        "or $JAXVERIFY_WEIGHTS)")
    p.add_argument("--umax", type=float, default=0.7,
                   help="input saturation |u| <= umax (0 or negative: none)")
    p.add_argument("--saturation", choices=("model", "ignore"), default="model",
                   help="sound profile: model the saturation as one more sector-bounded layer, or "
                        "ignore it (recorded as unsound)")
    p.add_argument("--solver", default="IPM",
                   help="IPM (built in, default) or a cvxpy solver name (CLARABEL, SCS, ...)")
    p.add_argument("--fallback", default="none",
                   help="solver tried if the first fails, e.g. CLARABEL (minutes at the paper's "
                        "size; default none)")
    p.add_argument("--solver-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="solver keyword (repeatable), e.g. tol_feas=1e-8 or "
                        "chordal_decomposition_enable=false")
    p.add_argument("--eps-margin", type=float, default=None,
                   help="margin imposed on strict LMIs in the solve (default 1e-5); the float64 "
                        "check still only needs 1e-9")
    p.add_argument("--nonstrict-margin", type=float, default=None,
                   help="margin imposed on nonstrict LMIs in the solve (default 1e-6)")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2,..",
                   help=f"sweep a setting (repeatable; the product is run): {', '.join(GRID_NAMES)}")
    p.add_argument("--search-delta-rho", default=None, metavar="LO,HI",
                   help="search delta_rho in [LO, HI] for the largest certified ellipsoid")
    p.add_argument("--search-tol", type=float, default=0.01, help="bracket width of the search")
    p.add_argument("--json", default=None,
                   help="single run: the certificate as JSON; --grid / --search: JSON lines, one "
                        "per finished point (written as each finishes)")
    p.add_argument("--plot", default=None, help="ellipses and region lines (.png)")
    p.set_defaults(handler=run_certify)


def run_certify(args) -> int:
    """Handler of ``jaxverify certify`` (in :mod:`jaxverify._cli_certify`)."""
    from jaxverify._cli_certify import run

    return run(args)

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxverify",
        description="Verify neural-network feedback controllers with aperiodic sampling.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_simulate(sub)
    _add_certify(sub)
    from jaxverify import _cli_validate

    _cli_validate.add_parser(sub)
    return parser


CACHE_ENV = "JAXVERIFY_CACHE_DIR"
"""Where the CLI keeps JAX's persistent compilation cache ("off" disables it)."""


def _enable_compilation_cache() -> None:
    """JAX's persistent compilation cache for the CLI process (not the library): the compiled
    LMI linearisations then survive between runs (a certify run's build drops from about 6 s
    to about 2.6 s on the paper's network)."""
    where = os.environ.get(CACHE_ENV, str(Path.home() / ".cache" / "jaxverify" / "xla"))
    if where.strip().lower() in ("", "off", "none", "0"):
        return
    import jax

    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _enable_compilation_cache()
    try:
        return args.handler(args)
    except CLIError as exc:
        print(f"jaxverify {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except JaxVerifyError as exc:
        print(f"jaxverify {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
