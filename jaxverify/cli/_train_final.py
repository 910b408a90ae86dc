"""The final stage of ``jaxverify train`` (:mod:`jaxverify.cli.train`): the best training-time
weights certified from scratch, validated, the trigger sweep, the figures and the summary.

Only what this stage computes anew is reported: the training-time values stay in ``log.jsonl``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import shutil
import time
from pathlib import Path

import numpy as np

from jaxverify.cli._common import CLIError
from jaxverify.cli._output import save_weights_atomic, write_json_atomic

FINAL_OUTPUTS = ("certificate.json", "certificate_imitation.json", "validation.json",
                 "pareto.json", "summary.json", "ellipses.png", "pareto.png", "training.png")
"""What the final stage writes besides the weights; an earlier final stage's go when this one
writes new weights, so that no certificate of other weights is left beside them."""


def _best_network(cfg: dict, out: Path):
    from jaxverify.errors import JaxVerifyError
    from jaxverify.network import network_from_weights

    path = out / "best.npz"
    if not path.exists():
        raise CLIError("--stage", f"expected {path} from the certified stage (no training-time "
                                  f"certificate yet); run --stage certified first")
    try:
        with np.load(path) as data:
            count = 0
            while f"W{count + 1}" in data.files:
                count += 1
            weights = [np.asarray(data[f"W{i + 1}"], np.float64) for i in range(count)]
            theta = {"weights": weights, "log_eps": data["log_eps"],
                     "log_delta_rho": data["log_delta_rho"]}
            start = float(data["delta_rho_start"])
        net = network_from_weights(weights, activation=cfg["activation"], u_max=cfg["umax"])
    except (JaxVerifyError, OSError, ValueError, KeyError, TypeError) as exc:
        raise CLIError("--stage", f"expected {path} from the certified stage, got an unreadable "
                                  f"file ({exc}); run --stage certified again") from None
    if net.widths != tuple(cfg["widths"]):
        raise CLIError("--widths", f"expected the widths of {path} "
                                   f"({','.join(map(str, net.widths))}, what the certified stage "
                                   f"trained), got {','.join(map(str, cfg['widths']))}")
    return net, theta, start


def _log_records(path: Path) -> list[dict]:
    """The records of ``log.jsonl`` (none if absent); a line that is not a JSON object (cut short
    by a killed run) is skipped: the log only feeds the figure and the summary's totals."""
    if not path.is_file():
        return []
    records = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


def _summary_row(name: str, cert, mse: float, sent: dict | None, validation) -> dict:
    return {"network": name, "status": cert.status.value, "sound": cert.sound,
            "area": None if cert.ellipsoid is None else cert.ellipsoid.area,
            "trace_P1": None if cert.ellipsoid is None else float(np.trace(cert.P1)),
            "mse": mse, "transmissions_per_2000": None if sent is None else sent["mean"],
            "fraction_of_checks": None if sent is None else sent["fraction_of_checks"],
            "validation": None if validation is None else
            ("survived" if validation.survived else "FAILED: " + "; ".join(validation.failures))}


class _NoStop:
    def check(self) -> None:
        pass

    def deferred(self):
        return contextlib.nullcontext()


def final(cfg: dict, out: Path, cert_settings, settings, network_loader, stop=None,
          executor=None) -> bool:
    """Runs the final stage; True iff the final certificate is verified and its validation
    survived. In float64 throughout: the certificate's bounds (IBP, sectors) must be those
    that ``jaxverify check`` recomputes from the saved weights. ``stop``: the command's
    interrupt flag (``check()``, ``deferred()``), checked between the parts. ``executor``:
    where the validation's Monte-Carlo chunks and the trigger sweep's members run (None:
    here)."""
    import jax

    with jax.enable_x64(True):
        return _final(cfg, out, cert_settings, settings, network_loader,
                      _NoStop() if stop is None else stop, executor)


def _pareto_row(point, out: Path) -> dict:
    """A point's row of ``pareto.json``, without its certificate, which goes (once) to
    ``pareto/eps1_<eps1>_eps2_<eps2>_xi_<xi_ratio>.json``, named in the row's ``certificate``."""
    row = dataclasses.asdict(point)
    doc = row.pop("certificate")
    if doc is not None:
        name = f"pareto/eps1_{point.eps1:.6g}_eps2_{point.eps2:.6g}_xi_{point.xi_ratio}.json"
        (out / "pareto").mkdir(exist_ok=True)
        write_json_atomic(out / name, doc)
        row["certificate"] = name
    return row


def _final(cfg: dict, out: Path, cert_settings, settings, network_loader, stop,
           executor=None) -> bool:
    import jax
    import jax.numpy as jnp

    from jaxverify.plots import plot_pareto, plot_training, plot_validation, save_figure
    from jaxverify.training import (
        certify,
        imitation_mse,
        load_dataset,
        pareto_front,
        pareto_sweep,
        trained_settings,
        transmissions,
    )
    from jaxverify.validation import (
        ValidationInterrupted,
        figure_data,
        validate_certificate,
    )

    t0 = time.perf_counter()
    for name, stage in (("dataset.npz", "expert"), ("imitation", "imitate"),
                        ("best.npz", "certified")):
        if not (out / name).exists():
            raise CLIError("--stage", f"expected {out / name} from the {stage} stage; run "
                                      f"--stage {stage} (or all) first")
    ds = load_dataset(out / "dataset")
    states, actions = jnp.asarray(ds.states), jnp.asarray(ds.actions)

    def mse(net):
        with jax.enable_x64(True):
            return float(imitation_mse(net.weights, states, actions, cfg["activation"],
                                       cfg["umax"]))

    net, theta, start = _best_network(cfg, out)
    imitation = network_loader(cfg, out / "imitation")
    records = _log_records(out / "log.jsonl")
    with stop.deferred():
        for name in FINAL_OUTPUTS:
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "pareto", ignore_errors=True)  # the sweep's certificates
        save_weights_atomic(net, out / "weights")
        save_weights_atomic(net, out / "weights.npz")
    cert_settings = dataclasses.replace(cert_settings, delta_rho=start)  # searched, if it was
    trained = trained_settings(theta, cert_settings, settings)
    cert = certify(net, trained, weights_path=out / "weights")
    write_json_atomic(out / "certificate.json", cert.to_json_dict())
    print(f"final certificate (from scratch): {cert.status.value}, area "
          f"{None if cert.ellipsoid is None else round(cert.ellipsoid.area, 4)}")
    stop.check()
    cert0 = certify(imitation, cert_settings, weights_path=out / "imitation")
    write_json_atomic(out / "certificate_imitation.json", cert0.to_json_dict())
    print(f"imitation-only certificate: {cert0.status.value}, area "
          f"{None if cert0.ellipsoid is None else round(cert0.ellipsoid.area, 4)}")
    stop.check()
    key = jax.random.key(cfg["seed"])
    report, sent, sent0 = None, None, None
    if cert.verified:
        try:
            with jax.enable_x64(True):
                report = validate_certificate(cert, trained.loop(), net, key=key,
                                              samples=cfg["validate_samples"],
                                              steps=cfg["validate_steps"], grid=cfg["grid"],
                                              falsify_starts=cfg["falsify_starts"],
                                              falsify_iterations=cfg["falsify_iterations"],
                                              progress=True, executor=executor)
        except ValidationInterrupted as exc:  # Ctrl-C: the partial report is kept
            with stop.deferred():
                write_json_atomic(out / "validation.json", exc.report.to_json_dict())
            raise KeyboardInterrupt from None
        write_json_atomic(out / "validation.json", report.to_json_dict())
        print("validation: " + ("survived" if report.survived
                                else "FAILED: " + "; ".join(report.failures)))
        stop.check()
        sent = transmissions(cert, net, key=key)
        fig = plot_validation(**figure_data(report, cert, net))
        if cert0.verified:
            from jaxverify.plots import add_ellipse

            add_ellipse(fig.axes[0], cert0.P1, label="imitation only")
        save_figure(fig, out / "ellipses.png")
    if cert0.verified:
        sent0 = transmissions(cert0, imitation, key=key)
    stop.check()
    rows_of = {}  # id(point) -> its row: the front's rows are the points' rows

    def write_pareto(front, complete: bool) -> None:
        write_json_atomic(out / "pareto.json", {"points": list(rows_of.values()),
                                                "front": [rows_of[id(p)] for p in front],
                                                "complete": complete})

    def keep(point) -> None:  # as each point comes: an interrupted sweep keeps the finished ones
        with stop.deferred():
            rows_of[id(point)] = _pareto_row(point, out)
            write_pareto([], False)

    points = pareto_sweep(net, trained, eps_scales=cfg["pareto_eps_scales"],
                          xi_ratios=cfg["pareto_xi_ratios"], key=key,
                          weights_path=out / "weights", on_point=keep,
                          progress=lambda done, total: stop.check(), executor=executor)
    front = pareto_front(points)
    write_pareto(front, True)
    save_figure(plot_pareto(points, front), out / "pareto.png")
    if records:
        save_figure(plot_training(records), out / "training.png")
    rows = [_summary_row("imitation only", cert0, mse(imitation), sent0, None),
            _summary_row("certified training", cert, mse(net), sent, report)]
    if cert0.verified:  # how much the training changed the controller where it was certified
        from jaxverify.network import forward
        from jaxverify.validation.sampling import chol_factor, unit_ball

        x = unit_ball(key, net.n, 10_000, 0.2) @ chol_factor(cert0.P1).T
        with jax.enable_x64(True):
            du = np.asarray(forward(net, jnp.asarray(x))) - np.asarray(
                forward(imitation, jnp.asarray(x)))
        rows[1]["rms_u_change_on_imitation_ellipse"] = float(np.sqrt(np.mean(du ** 2)))
    solves = max((r.get("solves", 0) for r in records), default=0)
    summary = {"rows": rows, "training_sdp_solves": solves,
               "training_seconds": sum(r.get("step_s", 0.0) for r in records),
               "final_stage_seconds": time.perf_counter() - t0,
               "trained": {"eps1": trained.eps1, "eps2": trained.eps2,
                           "delta_rho": trained.delta_rho}, "settings": cfg}
    write_json_atomic(out / "summary.json", summary, indent=2)
    for row in rows:
        print("  " + ", ".join(f"{k} {f'{v:.6g}' if isinstance(v, float) else v}"
                               for k, v in row.items()))  # 6 digits: an MSE of 2e-7 is not 0
    return bool(cert.verified and report is not None and report.survived)
