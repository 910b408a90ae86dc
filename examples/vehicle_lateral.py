"""Second plant: a car's lateral dynamics with a saturating rear tyre (issue 13, item 2).

The linear single-track ("bicycle") model of R. Rajamani, *Vehicle Dynamics and Control*, 2nd
ed., Springer 2012, Chapter 3, at V_x = 30 m/s, with the rear tyre force saturating at the
friction limit (mu = 1): ``F_yr = 2 C_ar sat(alpha_r) = 2 C_ar alpha_r - 2 C_ar dz(alpha_r)``, so
the plant nonlinearity is the dead zone ``omega = dz(nu)`` of the rear slip angle ``nu =
alpha_r = (l_r r - v_y)/V_x`` (``examples/vehicle_lateral.toml`` derives every number). States
``x = (v_y [m/s], r [rad/s])``, input the front steering angle ``delta``, ``|delta| <= 0.1 rad``.

With the rear force frozen at its limit (slope 0 of ``sat``) the car is open-loop unstable (an
eigenvalue of +5.5 1/s: it spins); with the linear tyre it is stable. The certificate therefore
has to cover rear slip angles beyond the saturation, ``|alpha_r| <= 0.12 rad`` (3 alpha_s),
where the dead zone lies in the sector ``[0, 0.670]`` with slope ``[0, 1]``.

Pipeline (public API only): the system file (``jaxverify.load_system``) -> the MPC expert on the
linearisation (``jaxverify.training.build_mpc`` / ``mpc_dataset``; ``|delta| <= u_max``,
``|alpha_r| <= 0.12``) -> imitation by a bias-free tanh MLP (``jaxverify.training.imitate``)
-> certificates, sound profile: the time-triggered baseline and Theorem 1 (event-triggered,
``xi_ratio``), each with the delta_rho search (``jaxverify.largest_certified_roa``) -> the
float64 re-check (``jaxverify.check_certificate``) -> validation (Monte Carlo, empirical RoA,
falsifier: ``jaxverify.validate_certificate``) -> figures and ``summary.json`` in ``--out``.
Where no certificate verifies, it writes the measured reason instead (``no_certificate`` in
the summary: the phase-1 margin ``t*`` of each LMI, the LMIs that bind, what was tried).

Run::

    python examples/vehicle_lateral.py [--quick] [--out out/examples/vehicle_lateral]

The same certificate from the command line, from the saved network alone (``--umax`` is the
network's saturation; the system file is recorded in the certificate, so ``validate`` needs
no ``--system``)::

    jaxverify certify --system examples/vehicle_lateral.toml --weights OUT/network.npz \\
        --umax 0.1 --scheme etc --delta-rho DR --vartheta-min 1 --vartheta-max 2 \\
        --eps1 0.003 --eps2 0.002 --xi-ratio 1.0 --json OUT/cli_certificate.json
    jaxverify validate --certificate OUT/cli_certificate.json --samples 2000 --steps 1000

with ``DR`` the ``delta_rho`` in ``summary.json`` (``event_triggered.delta_rho``; 0.33484375
in the full run); the summary (``cli``) holds both commands with it filled in, and
``tests/test_vehicle_example.py`` runs them on the quick run's network.

Measured (README, "Second plant: vehicle lateral dynamics"): event-triggered (vartheta 1..2)
area 8.125 at delta_rho 0.335, time-triggered 9.210; validation 40000 runs, none diverged, no
premise violated, no counterexample; Theorem 1 with vartheta_max = 3 is infeasible (phase-1
margin 0.022).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import jax
import numpy as np

import jaxverify as jv
from jaxverify import certificates, training, validation

SYSTEM = Path(__file__).resolve().parent / "vehicle_lateral.toml"
U_MAX = 0.1  # rad: |delta| <= 5.7 deg road-wheel angle
Q = ((1.0, 0.0), (0.0, 100.0))  # (v_y [m/s], r [rad/s]): yaw rate weighted as 0.1 rad/s ~ 1 m/s
R = 10.0  # delta [rad]: 0.1 rad costs as much as r = 0.032 rad/s
BOX = ((-4.0, -1.0), (4.0, 1.0))  # the expert's states: |v_y| <= 4 m/s, |r| <= 1 rad/s
# vartheta 1..2 (checks every 10-20 ms): Theorem 1 is infeasible from vartheta_max = 3 on
# (measured: the full run's summary.json, event_triggered.vartheta_max_3); xi_ratio 1 makes the
# trigger save transmissions (Xi_1 >= Xi_2)
TRIGGER = {"vartheta_min": 1, "vartheta_max": 2, "eps1": 0.003, "eps2": 0.002, "xi_ratio": 1.0}
STATE_NAMES = ("$v_y$ (m/s)", "$r$ (rad/s)")
# the empirical RoA's grid grows up to 4 times the ellipse's bounding box: nu = alpha_r mixes
# both states, so no axis stops at |nu| = phi, and the default cap (16 times) makes the grid
# too coarse for the valid set (the strip |alpha_r| <= 0.12 inside the region)
ROA_MAX_BOX = 4.0
BINDING_SLACK = 2e-5  # an LMI within this of its phase-1 bound binds (twice the strict margin)
SETTINGS = {
    "full": {"states": 2000, "horizon": 10, "widths": (16, 16), "epochs": 200,
             "search": (0.01, 1.0, 0.01, 14), "samples": 20_000, "steps": 2000, "grid": 81,
             "falsify": (64, 100, 400), "seed": 0},
    "quick": {"states": 200, "horizon": 10, "widths": (8, 8), "epochs": 100,
              "search": (0.05, 0.15, 0.1, 2), "samples": 300, "steps": 500, "grid": 0,
              "falsify": (0, 0, 0), "seed": 0},
}


def _enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, where the command line keeps it
    (``$JAXVERIFY_CACHE_DIR``, default ``~/.cache/jaxverify/xla``; ``off`` disables it)."""
    where = os.environ.get("JAXVERIFY_CACHE_DIR", str(Path.home() / ".cache/jaxverify/xla"))
    if where.strip().lower() not in ("", "off", "none", "0"):
        jax.config.update("jax_compilation_cache_dir", where)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def _log(msg: str) -> None:
    print(msg, flush=True)


def expert_data(loop, s: dict):
    """The MPC's first actions on states drawn from :data:`BOX`."""
    mpc = training.MPCSettings(horizon=s["horizon"], Q=Q, R=R, u_max=U_MAX)
    states = training.sample_box(s["seed"], *BOX, s["states"])
    return training.mpc_dataset(loop, mpc, states), mpc


def search(certify_fn, s: dict, what: str):
    """The delta_rho search of ``certify_fn`` (``delta_rho -> Certificate``), logged."""
    lo, hi, tol, evals = s["search"]

    def fn(dr):
        t = time.perf_counter()
        cert = certify_fn(dr)
        area = cert.ellipsoid.volume if cert.verified else None
        _log(f"  {what} delta_rho {dr:.4f}: {cert.status.value}"
             + (f", area {area:.4f}" if area else "") + f" ({time.perf_counter() - t:.1f} s)")
        return cert

    return jv.largest_certified_roa(fn, lo, hi, tol=tol, max_evals=evals)


def _cert_record(cert, loop, check=None) -> dict:
    C = np.asarray(loop.plant.C_Gamma, np.float64)
    P1 = cert.P1
    rec = {"status": cert.status.value, "verified": cert.verified, "sound": cert.sound,
           "unsound_reasons": list(cert.unsound_reasons),
           "delta_rho": cert.settings.get("delta_rho"),
           "area": None if cert.ellipsoid is None else cert.ellipsoid.volume,
           "trace_P1": None if P1 is None else float(np.trace(P1)),
           "timings": dict(cert.timings), "iterations": cert.solver.get("iterations")}
    if P1 is not None:
        inv = np.linalg.inv(P1)
        rec["half_widths"] = np.sqrt(np.diag(inv)).tolist()  # max |v_y|, max |r| on the ellipse
        rec["max_abs_nu"] = float(np.sqrt(C @ inv @ C.T)[0, 0])  # max |alpha_r| on the ellipse
    if check is not None:
        rec["check_passed"] = check.ok
        rec["check_failures"] = list(check.failures)
    return rec


def why_not(loop, net, delta_rho: float, **trigger) -> dict:
    """The measured reason that Theorem 1 does not verify at ``delta_rho`` (with
    :data:`TRIGGER` updated by ``trigger``): the phase-1 margin ``t* = min t`` with every LMI
    relaxed by ``t I`` (``t* > 0``: infeasible by that margin), each relaxed LMI's slack at
    that point (its signed margin, negative is slack) and the binding LMIs (slack within 1 % of
    ``t*``)."""
    settings = {**TRIGGER, **trigger}
    with jax.enable_x64(True):
        problem = certificates.build_event_triggered(loop, net, delta_rho=delta_rho, **settings)
        res = training.phase1(problem, jv.SolverOptions())
    t = None if res.objective is None else float(res.objective)
    slack = {k: float(v) for k, v in res.lmi_max_eig.items() if k != "phase1_floor"}
    # binding: no more slack than 1 % of t* or the solve's margins (eps = 1e-5 on strict LMIs)
    binding = sorted(k for k, v in slack.items()
                     if t is not None and v >= -max(0.01 * abs(t), BINDING_SLACK))
    return {"delta_rho": float(delta_rho), **settings, "phase1_status": res.status.value,
            "phase1_margin": t, "slack": slack, "binding": binding}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a small run (well under a minute warm)")
    p.add_argument("--out", default="out/examples/vehicle_lateral", help="output directory")
    args = p.parse_args(argv)
    s = SETTINGS["quick" if args.quick else "full"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _enable_compilation_cache()
    t_all = time.perf_counter()
    times: dict[str, float] = {}
    summary: dict = {"system": str(SYSTEM), "source": None, "quick": args.quick,
                     "settings": {**s, "u_max": U_MAX, "Q": Q, "R": R, "box": BOX, **TRIGGER}}

    with jax.enable_x64(True):  # float64 plant and filter: the certificate is the file's
        system = jv.load_system(str(SYSTEM))
        loop = system.loop(profile="sound")
    summary["source"] = system.source
    phi = loop.plant.nu_bound
    summary["phi"] = phi
    summary["nonlinearity"] = {"name": loop.plant.theta.name,
                               "sector": loop.plant.theta.sector(phi),
                               "slope": loop.plant.theta.slope(phi)}
    _log(f"{system.name}: {system.description}; |alpha_r| <= {phi:g}: "
         f"{summary['nonlinearity']['name']} in the sector {summary['nonlinearity']['sector']}")

    t = time.perf_counter()
    data, mpc = expert_data(loop, s)
    times["expert_s"] = time.perf_counter() - t
    failed = {k: v for k, v in data.settings.get("status_counts", {}).items() if k != "optimal"}
    summary["expert"] = {"kind": "mpc", "states": s["states"], "with_action": data.size,
                         "without_action": data.infeasible_count, "statuses": failed,
                         "lqr_gain": training.build_mpc(loop, mpc).K.tolist()}
    why = "".join(f", {v} {k}" for k, v in sorted(failed.items()))
    _log(f"expert (MPC, N = {s['horizon']}): {data.size} states with an action, "
         f"{data.infeasible_count} without one{why} ({times['expert_s']:.1f} s)")

    t = time.perf_counter()
    imit = training.imitate(data, training.ImitationSettings(
        widths=s["widths"], epochs=s["epochs"], u_max=U_MAX, seed=s["seed"]))
    times["imitation_s"] = time.perf_counter() - t
    net = imit.network
    jv.save_weights(net, out / "network.npz")
    # scale: the MSE against u_max^2 says whether the units (m/s, rad/s, rad) hurt the fit
    summary["imitation"] = {"widths": list(s["widths"]), "train_mse": imit.train_mse,
                            "validation_mse": imit.validation_mse,
                            "relative_rms": float(np.sqrt(imit.train_mse) / U_MAX),
                            "W1_row_norm_max": float(np.max(np.linalg.norm(
                                np.asarray(net.weights[0]), axis=1))),
                            "weights": str(out / "network.npz")}
    _log(f"imitation 2-{'-'.join(map(str, s['widths']))}-1: train MSE {imit.train_mse:.3g} "
         f"(RMS {summary['imitation']['relative_rms']:.2g} of u_max; {times['imitation_s']:.1f} s)")

    with jax.enable_x64(True):
        t = time.perf_counter()
        _log("time-triggered baseline (sound):")
        tt = search(lambda dr: jv.certify_time_triggered(loop, net, delta_rho=dr), s, "periodic")
        times["time_triggered_s"] = time.perf_counter() - t
        summary["time_triggered"] = (None if tt.best is None else _cert_record(tt.best, loop))
        summary["time_triggered_search"] = list(tt.trace)

        t = time.perf_counter()
        _log(f"event-triggered, Theorem 1 (sound, xi_ratio {TRIGGER['xi_ratio']}):")
        etc = search(lambda dr: jv.certify_event_triggered(
            loop, net, delta_rho=dr, weights_path=str(out / "network.npz"), **TRIGGER),
            s, "etc")
        times["event_triggered_s"] = time.perf_counter() - t
        summary["event_triggered_search"] = list(etc.trace)
        cert = etc.best

        if cert is None:
            tried = [r["delta_rho"] for r in etc.trace]
            summary["no_certificate"] = {
                "tried": {"delta_rho": tried, "search": s["search"], **TRIGGER},
                "time_triggered_verified": tt.best is not None,
                "at_lowest": why_not(loop, net, min(tried))}
            summary["event_triggered"] = None
        else:
            t = time.perf_counter()
            check = jv.check_certificate(cert, net, loop=loop)
            times["check_s"] = time.perf_counter() - t
            summary["event_triggered"] = _cert_record(cert, loop, check)
            cert_path = out / "certificate.json"
            cert_path.write_text(json.dumps(cert.to_json_dict(), indent=1))
            summary["event_triggered"]["file"] = str(cert_path)
            # what stops a larger delta_rho: the phase-1 margin just above the boundary
            top = etc.feasible_max
            above = [r["delta_rho"] for r in etc.trace if not r["verified"] and r["delta_rho"] > top]
            if above:
                summary["event_triggered"]["limit"] = why_not(loop, net, min(above))
            if not args.quick:  # and what stops a longer check interval
                summary["event_triggered"]["vartheta_max_3"] = why_not(
                    loop, net, cert.settings["delta_rho"], vartheta_max=3)

    if cert is not None:
        with jax.enable_x64(True):
            t = time.perf_counter()
            starts, iters, fsteps = s["falsify"]
            rep = jv.validate_certificate(cert, loop, net, key=jax.random.PRNGKey(s["seed"]),
                                          samples=s["samples"], steps=s["steps"],
                                          grid=s["grid"], roa_max_box=ROA_MAX_BOX,
                                          falsify=starts > 0, falsify_starts=max(starts, 1),
                                          falsify_iterations=max(iters, 1),
                                          falsify_steps=max(fsteps, 1))
            times["validation_s"] = time.perf_counter() - t
            doc = rep.to_json_dict()
            (out / "validation.json").write_text(json.dumps(doc, indent=1, default=float))
            roa = doc["empirical_roa"]
            summary["validation"] = {
                "survived": rep.survived, "failures": list(rep.failures), "runs": doc["runs"],
                "samples": doc["samples"], "steps": doc["steps"], "diverged": doc["diverged"],
                "not_converged": doc["not_converged"], "alpha_negative": doc["alpha_negative"],
                "premise_violations": {k: v["count"] for k, v in doc["premise_violations"].items()},
                "transmissions_mean": doc["transmissions_mean"],
                "falsifier_counterexamples": len(doc["falsifier"]["counterexamples"]),
                "empirical_roa": None if roa is None else {
                    k: roa[k] for k in ("valid_area", "converged_area", "certified_to_empirical",
                                        "certified_to_converged", "box", "box_limited")}}
            C = np.asarray(loop.plant.C_Gamma)
            fd = validation.figure_data(rep, cert, net, loop)
            jv.plot_validation(**{**fd, "state_names": STATE_NAMES}, path=out / "validation.png")
            certs = [c for c in (tt.best, cert) if c is not None]
            jv.plot_roa(certs, out / "roa.png", W1=np.asarray(net.weights[0]), phi=phi, nu_row=C,
                        state_names=STATE_NAMES,
                        labels=[f"{c.scheme}, delta_rho {c.settings['delta_rho']:.3f}" for c in certs])
            _, trigger, _ = jv.trigger_from_certificate(cert, loop)
            x0 = np.linalg.cholesky(np.linalg.inv(cert.P1)) @ np.array([0.7, 0.7])  # on the ellipse
            runs = []
            for vt in (TRIGGER["vartheta_min"], TRIGGER["vartheta_max"]):  # the certified range
                tr = jv.rollout(loop, net, jv.with_vartheta(trigger, vt), x0, 300)
                sent = np.flatnonzero(np.asarray(tr.transmitted))
                runs.append({"label": f"vartheta = {vt}", "eta": np.asarray(tr.eta),
                             "transmission_steps": sent})
            jv.plot_simulation(runs, out / "simulation.png", Ts=system.Ts, state_names=STATE_NAMES)
            summary["simulation"] = {"x0": x0.tolist(), "steps": 300,
                                     "transmissions": {r["label"]: int(len(r["transmission_steps"]))
                                                       for r in runs}}
            dr = cert.settings["delta_rho"]
            summary["cli"] = [
                f"jaxverify certify --system {SYSTEM} --weights {out / 'network.npz'} --umax {U_MAX}"
                f" --scheme etc --delta-rho {dr!r} --vartheta-min {TRIGGER['vartheta_min']}"
                f" --vartheta-max {TRIGGER['vartheta_max']} --eps1 {TRIGGER['eps1']}"
                f" --eps2 {TRIGGER['eps2']} --xi-ratio {TRIGGER['xi_ratio']}"
                f" --json {out / 'cli_certificate.json'}",
                f"jaxverify validate --certificate {out / 'cli_certificate.json'} --samples 2000"
                f" --steps 1000"]
    times["total_s"] = time.perf_counter() - t_all
    summary["times"] = times
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))

    if cert is None:
        why = summary["no_certificate"]["at_lowest"]
        _log(f"no certificate: Theorem 1 infeasible at every delta_rho tried; at "
             f"{why['delta_rho']:.4g} the phase-1 margin is t* = {why['phase1_margin']:.3g} "
             f"(binding: {', '.join(why['binding'])})")
        _log(f"wrote {out / 'summary.json'} ({times['total_s']:.1f} s)")
        return 1
    e, v = summary["event_triggered"], summary["validation"]
    _log(f"certificate: {e['status']}, sound {e['sound']}, check passed {e['check_passed']}, "
         f"delta_rho {e['delta_rho']:.4f}, area {e['area']:.4f} (|v_y| <= {e['half_widths'][0]:.3g}"
         f" m/s, |r| <= {e['half_widths'][1]:.3g} rad/s, |alpha_r| <= {e['max_abs_nu']:.4f})")
    _log(f"validation: {'survived' if v['survived'] else 'FAILED'}, {v['runs']} runs, diverged "
         f"{v['diverged']}, premise violations {v['premise_violations']}, falsifier "
         f"counterexamples {v['falsifier_counterexamples']}, transmissions "
         f"{v['transmissions_mean']:.1f} per {v['steps']} steps")
    _log("the same from the command line:\n  " + "\n  ".join(summary["cli"]))
    _log(f"wrote {out} ({times['total_s']:.1f} s)")
    return 0 if (e["verified"] and e["sound"] and e["check_passed"] and v["survived"]) else 1


if __name__ == "__main__":
    sys.exit(main())
