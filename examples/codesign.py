"""Certified training and trigger co-design with :mod:`jaxverify.training`: imitate an expert,
grow the certified ellipse by gradient steps through the SDP's duals (the network's weights,
the trigger's eps1, eps2 and the region's delta_rho together), certify the result from scratch,
validate it, and sweep the trigger's settings for the area / transmissions trade-off.

The pipeline is ``jaxverify train``'s (README, "Train"), driven from the library: a saturated
LQR expert on the pendulum (:func:`~jaxverify.training.lqr_dataset`), imitation
(:func:`~jaxverify.training.imitate`), the start ``delta_rho``
(:func:`~jaxverify.training.search_delta_rho`), certified training
(:func:`~jaxverify.training.certified_training`), then a final certificate computed from
scratch (:func:`~jaxverify.training.certify`: no training-time value is a certificate), its
validation (with the mean transmissions of its trigger) and a small Pareto sweep. ``--quick``:
a 2-8-8-1 network, check intervals 1..2, 3 outer steps, a coarse search, a two-point sweep and
a short validation.

Run::

    python examples/codesign.py [--quick] [--out out/examples/codesign]

Writes ``weights/`` (the trained network), ``training.png`` (loss, training-time area, MSE per
step), ``certificates.png`` (the imitation-only and the trained certificate), ``validation.png``,
``pareto.png``, ``certificate.json`` and ``result.json``. Exit code 0 when the final certificate is verified, its
re-check passes and the validation survives; 1 otherwise.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxverify as jv
from jaxverify import training as tr
from jaxverify.validation import figure_data
from common import Clock, certified, parser, validate, write_json

U_MAX = 0.7
BOX = (0.73, 6.0)


def main(argv=None) -> int:
    p = parser("codesign", __doc__)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    q = args.quick
    clock = Clock()
    loop = jv.pendulum()
    box = np.asarray(BOX)
    data = tr.lqr_dataset(loop, tr.lqr_saturated(loop, u_max=U_MAX),
                          tr.sample_box(args.seed, -box, box, 300 if q else 2000))
    imitation = tr.imitate(data, tr.ImitationSettings(
        widths=(8, 8) if q else (16, 16), epochs=60 if q else 200,
        learning_rate=1e-2 if q else 3e-3, seed=args.seed, u_max=U_MAX))
    print(f"imitation: {data.size} LQR pairs, MSE {imitation.initial_mse:.3g} -> "
          f"{imitation.train_mse:.3g}")
    clock.lap("imitate_s")
    start = tr.CertificateSettings(vartheta_max=2 if q else 5)
    settings = tr.CertifiedSettings(steps=3 if q else 20)
    with jax.enable_x64(True):
        net0 = jv.network_from_weights([np.asarray(w, np.float64)
                                        for w in imitation.network.weights], u_max=U_MAX)
        start, search = tr.search_delta_rho(net0, start, lo=0.05 if q else 0.01,
                                            hi=0.6 if q else 2.0, tol=0.1 if q else 0.01,
                                            max_evals=4 if q else 12)
        print(f"start: delta_rho {start.delta_rho:.4g} ({len(search.trace)} certificates)")
        clock.lap("search_s")
        states, actions = jnp.asarray(data.states), jnp.asarray(data.actions)
        log = []

        def on_step(state, record):
            log.append(record)
            area = "-" if record.get("area") is None else f"{record['area']:.4f}"
            print(f"  step {record['step']}: {record['status']}, training-time area {area}, "
                  f"MSE {record['mse']:.3g}")

        state = tr.certified_training(
            net0, lambda w: tr.imitation_mse(w, states, actions, "tanh", U_MAX), start,
            settings, on_step=on_step)
        clock.lap("train_s")
        net = tr.network_of(state.certified, net0)
        trained = tr.trained_settings(state.certified, start, settings)
        jv.save_weights(net, args.out / "weights")
        cert0 = tr.certify(net0, start)  # both from scratch, max log det P1 (the training's)
        cert = tr.certify(net, trained, weights_path=str(args.out / "weights"))
        print("from scratch: imitation only area "
              + (f"{cert0.ellipsoid.area:.4f}" if cert0.verified else cert0.status.value)
              + "; trained:")
        result = certified(cert, net, trained.loop(), args.out)
        clock.lap("certify_s")
        jv.plot_training(log, args.out / "training.png")
        if not (cert.verified and result["check"]["ok"]):
            write_json(args.out, "result.json", {"certificate": cert.to_json_dict(), **result,
                                                 "training_log": log})
            return 1
        shown = [(c, name) for c, name in ((cert0, "imitation only"),
                                           (cert, "certified training")) if c.verified]
        jv.plot_roa([c for c, _ in shown], args.out / "certificates.png",
                    W1=np.asarray(net.weights[0]), phi=start.phi,
                    labels=[name for _, name in shown])
        report = validate(cert, trained.loop(), net, quick=q, seed=args.seed)
        jv.plot_validation(**figure_data(report, cert, net), path=args.out / "validation.png")
        clock.lap("validate_s")
        points = tr.pareto_sweep(net, trained, eps_scales=(1.0, 30.0) if q else (1.0, 10.0, 30.0),
                                 xi_ratios=(0.1,) if q else (0.1, 1.0),
                                 key=jax.random.key(args.seed), states=16 if q else 64)
        front = tr.pareto_front(points)
        jv.plot_pareto(points, front, args.out / "pareto.png")
        for pt in points:
            print(f"  sweep: eps1 {pt.eps1:.3g}, eps2 {pt.eps2:.3g}, xi_ratio {pt.xi_ratio}: "
                  f"{pt.status}" + ("" if pt.area is None else f", area {pt.area:.4f}, "
                                    f"{pt.transmissions:.1f} transmissions per 2000 steps"))
        clock.lap("pareto_s")
    print("seconds: " + ", ".join(f"{k} {v:.1f}" for k, v in clock.seconds.items()))
    write_json(args.out, "result.json", {
        "imitation": {"mse": imitation.train_mse, "samples": data.size},
        "start": dataclasses.asdict(start), "trained": dataclasses.asdict(trained),
        "training_log": log, "certificate_imitation": cert0.to_json_dict(),
        "certificate": cert.to_json_dict(), **result, "validation": report.to_json_dict(),
        "pareto": [_row(pt) for pt in points],
        "pareto_front": [_row(pt) for pt in front], "seconds": clock.seconds,
        "quick": q})
    return 0 if report.survived else 1


def _row(point) -> dict:
    """A Pareto point without its certificate (result.json holds the final one)."""
    return {k: v for k, v in dataclasses.asdict(point).items() if k != "certificate"}


if __name__ == "__main__":
    sys.exit(main())
