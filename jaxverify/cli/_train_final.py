"""The final stage of ``jaxverify train`` (:mod:`jaxverify.cli.train`): the best training-time
weights certified from scratch, validated, the trigger sweep, the figures and the summary.

Only what this stage computes anew is reported: the training-time values stay in ``log.jsonl``.
With ``--resume`` an interrupted final stage continues: what it finished for the same inputs
(:func:`inputs_key`: the settings, ``best.npz``, the dataset and the imitation weights) is
kept, each kept certificate only after it passes ``jaxverify check`` again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import shutil
import time
from pathlib import Path

import numpy as np

from jaxverify.cli._common import CLIError
from jaxverify.cli._output import save_weights_atomic, write_json_atomic

STATE = "final_state.json"
"""The key of the inputs the final stage in ``--out`` started from (:func:`inputs_key`)."""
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


def inputs_key(cfg: dict, out: Path) -> str:
    """sha256 of what the final stage's results depend on: the settings and the bytes of
    ``best.npz``, the dataset and the imitation weights in ``out``."""
    digest = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode())
    for path in [out / "best.npz", out / "dataset.npz",
                 *sorted(p for p in (out / "imitation").rglob("*") if p.is_file())]:
        digest.update(str(path.relative_to(out)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def resumable(out: Path) -> bool:
    """Whether ``out`` holds a final stage that ``--resume`` can continue."""
    return (out / STATE).is_file()


def _kept_state(out: Path, key: str) -> bool:
    """Whether the final stage in ``out`` started from the inputs of ``key``."""
    try:
        return json.loads((out / STATE).read_text()).get("key") == key
    except (OSError, ValueError, AttributeError):
        return False


def _kept_certificate(path: Path, net):
    """The certificate in ``path`` if it is readable and passes ``jaxverify check`` against
    ``net`` (or is a failed status, which claims nothing), else None."""
    from jaxverify.certificates import Certificate, check_certificate
    from jaxverify.errors import JaxVerifyError

    try:
        doc = json.loads(path.read_text())
        cert = Certificate.from_json_dict(doc)
    except (OSError, ValueError, TypeError, KeyError, JaxVerifyError):
        return None
    if not cert.verified:
        return cert
    return cert if check_certificate(cert, net, doc=doc).ok else None


def _kept_validation(out: Path, cert) -> dict | None:
    """The document of a finished validation in ``out`` (with its figure), else None."""
    if not cert.verified or not (out / "ellipses.png").is_file():
        return None
    try:
        doc = json.loads((out / "validation.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("interrupted") is not False:
        return None
    return doc


def _kept_points(out: Path, net) -> list[tuple]:
    """``(point, row)`` of an interrupted sweep's points in ``pareto.json`` (the row as
    written there): those without a certificate, and those whose certificate passes
    ``jaxverify check`` again (:func:`_kept_certificate`)."""
    from jaxverify.training import ParetoPoint

    fields = {f.name for f in dataclasses.fields(ParetoPoint)}
    try:
        rows = json.loads((out / "pareto.json").read_text())["points"]
    except (OSError, ValueError, TypeError, KeyError):
        return []
    points = []
    for row in rows if isinstance(rows, list) else []:
        try:
            point = ParetoPoint(**{k: v for k, v in row.items() if k in fields and
                                   k != "certificate"})
        except (TypeError, AttributeError):
            continue
        if row.get("certificate") is not None:
            cert = _kept_certificate(out / row["certificate"], net)
            if cert is None or not cert.verified:
                continue
            point = dataclasses.replace(point, certificate=cert.to_json_dict())
        points.append((point, row))
    return points


def _print_roa(roa: dict | None) -> None:
    """The final certificate's empirical RoA line, as ``validate`` prints it: its valid and
    converged areas and the largest centred ellipses (how far training is from the most a
    quadratic certificate could have)."""
    if roa is not None:
        from jaxverify.cli.validate import roa_line

        print(f"  {roa_line(roa)}")


def _outcome(survived: bool, failures) -> str:
    return "survived" if survived else "FAILED: " + "; ".join(failures)


def _summary_row(name: str, cert, mse: float, sent: dict | None, validation: str | None,
                 kernel: dict | None) -> dict:
    area = None if cert.ellipsoid is None else cert.ellipsoid.area
    return {"network": name, "status": cert.status.value, "sound": cert.sound, "area": area,
            "area_to_kernel": None if area is None or not kernel or not kernel["area"]
            else area / kernel["area"],
            "trace_P1": None if cert.ellipsoid is None else float(np.trace(cert.P1)),
            "mse": mse, "transmissions_per_2000": None if sent is None else sent["mean"],
            "fraction_of_checks": None if sent is None else sent["fraction_of_checks"],
            "validation": validation}


def _viability_kernel(points: int, cert, loop, net) -> dict | None:
    """The plant's viability kernel around the final certificate (``--kernel``, as ``validate
    --kernel`` computes it), printed; None where it is off, there is no certificate, or the
    plant is not one it applies to (two states, an IQC range, a saturated network)."""
    from jaxverify.cli.validate import kernel_line, kernel_report, kernel_unavailable

    if not points or not cert.verified:
        return None
    why = kernel_unavailable(loop, net)
    if why is not None:
        print(f"viability kernel: not estimated ({why}); --kernel 0 leaves it out")
        return None
    kernel = kernel_report(points, cert, loop, net)
    print(kernel_line(kernel))
    return kernel


class _NoStop:
    def check(self) -> None:
        pass

    def deferred(self):
        return contextlib.nullcontext()


def final(cfg: dict, out: Path, cert_settings, settings, network_loader, stop=None,
          executor=None, resume: bool = False) -> bool:
    """Runs the final stage; True iff the final certificate is verified and its validation
    survived. In float64 throughout: the certificate's bounds (IBP, sectors) must be those
    that ``jaxverify check`` recomputes from the saved weights. ``stop``: the command's
    interrupt flag (``check()``, ``deferred()``), checked between the parts. ``executor``:
    where the validation's Monte-Carlo chunks and the trigger sweep's members run (None:
    here). ``resume``: keep what an earlier final stage in ``out`` finished from the same
    inputs (module docstring); otherwise, or if the inputs changed, start anew."""
    import jax

    with jax.enable_x64(True):
        return _final(cfg, out, cert_settings, settings, network_loader,
                      _NoStop() if stop is None else stop, executor, resume)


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
           executor=None, resume: bool = False) -> bool:
    import jax
    import jax.numpy as jnp

    from jaxverify.certificates import binding_text, weakest_controller_text
    from jaxverify.cli.validate import kernel_failures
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
    inputs = inputs_key(cfg, out)
    kept = resume and _kept_state(out, inputs) and (out / "weights.npz").is_file()
    if resume and not kept:
        print("final stage: its inputs changed since it was interrupted (or it never "
              "started); starting it anew")
    if not kept:
        with stop.deferred():
            for name in (*FINAL_OUTPUTS, STATE):
                (out / name).unlink(missing_ok=True)
            shutil.rmtree(out / "pareto", ignore_errors=True)  # the sweep's certificates
            save_weights_atomic(net, out / "weights")
            save_weights_atomic(net, out / "weights.npz")
            write_json_atomic(out / STATE, {"key": inputs})
    cert_settings = dataclasses.replace(cert_settings, delta_rho=start)  # searched, if it was
    trained = trained_settings(theta, cert_settings, settings)

    def certificate(name: str, network, setting, path: Path, what: str):
        got = _kept_certificate(out / name, network) if kept else None
        again = got is not None
        if not again:
            got = certify(network, setting, weights_path=path,
                          saturation_rounds=cfg["saturation_rounds"])
            write_json_atomic(out / name, got.to_json_dict())
        binding, weakest = binding_text(got), weakest_controller_text(got)
        print(f"{what}: {got.status.value}, area "
              f"{None if got.ellipsoid is None else round(got.ellipsoid.area, 4)}"
              + ("" if binding is None else f"; binding: {binding}")
              + ("" if weakest is None else f"; weakest controller (gs1): {weakest}")
              + (" (kept from the interrupted run, checked again)" if again else ""))
        stop.check()
        return got, again

    cert, cert_kept = certificate("certificate.json", net, trained, out / "weights",
                                  "final certificate (from scratch)")
    cert0, _ = certificate("certificate_imitation.json", imitation, cert_settings,
                           out / "imitation", "imitation-only certificate")
    key = jax.random.key(cfg["seed"])
    sent, sent0 = None, None
    # a validation is kept with the certificate it validated, never for one computed anew
    kept = _kept_validation(out, cert) if cert_kept else None
    outcome = None
    if kept is not None:
        outcome = _outcome(bool(kept.get("survived")), kept.get("failures") or [])
        print(f"validation (kept from the interrupted run): {outcome}")
        _print_roa(kept.get("empirical_roa"))
    elif cert.verified:
        (out / "ellipses.png").unlink(missing_ok=True)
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
        outcome = _outcome(report.survived, report.failures)
        print(f"validation: {outcome}")
        _print_roa(None if report.empirical_roa is None else report.empirical_roa.to_json_dict())
        fig = plot_validation(**figure_data(report, cert, net))
        if cert0.verified:
            from jaxverify.plots import add_ellipse

            add_ellipse(fig.axes[0], cert0.P1, label="imitation only")
        save_figure(fig, out / "ellipses.png")  # with validation.json: what a resume keeps
        stop.check()
    if cert.verified:
        sent = transmissions(cert, net, key=key)
    if cert0.verified:
        sent0 = transmissions(cert0, imitation, key=key)
    stop.check()
    kernel = _viability_kernel(cfg["kernel"], cert, trained.loop(), net)
    failed = [] if kernel is None else kernel_failures(kernel)  # as validate --kernel
    if failed:
        why = "; ".join(failed)
        outcome = "FAILED: " + why if outcome == "survived" else f"{outcome}; {why}"
        print(f"validation: {outcome}")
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

    finished = _kept_points(out, net) if kept else []
    for point, row in finished:  # their certificates are in pareto/ already
        rows_of[id(point)] = row
    if finished:
        print(f"trigger sweep: {len(finished)} points kept from the interrupted run")
    points = pareto_sweep(net, trained, eps_scales=cfg["pareto_eps_scales"],
                          xi_ratios=cfg["pareto_xi_ratios"], key=key,
                          saturation_rounds=cfg["saturation_rounds"],
                          weights_path=out / "weights", on_point=keep,
                          progress=lambda done, total: stop.check(), executor=executor,
                          kept=[point for point, _ in finished])
    rows_of = {id(p): rows_of[id(p)] for p in points}  # the sweep's order
    front = pareto_front(points)
    write_pareto(front, True)
    save_figure(plot_pareto(points, front), out / "pareto.png")
    if records:
        save_figure(plot_training(records), out / "training.png")
    rows = [_summary_row("imitation only", cert0, mse(imitation), sent0, None, kernel),
            _summary_row("certified training", cert, mse(net), sent, outcome, kernel)]
    if cert0.verified:  # how much the training changed the controller where it was certified
        from jaxverify.network import forward
        from jaxverify.validation.sampling import chol_factor, unit_ball

        x = unit_ball(key, net.n, 10_000, 0.2) @ chol_factor(cert0.P1).T
        with jax.enable_x64(True):
            du = np.asarray(forward(net, jnp.asarray(x))) - np.asarray(
                forward(imitation, jnp.asarray(x)))
        rows[1]["rms_u_change_on_imitation_ellipse"] = float(np.sqrt(np.mean(du ** 2)))
    solves = max((r.get("solves", 0) for r in records), default=0)
    summary = {"rows": rows, "viability_kernel": kernel, "training_sdp_solves": solves,
               "training_backtracks": sum(bool(r.get("backtrack")) for r in records),
               "training_seconds": sum(r.get("step_s", 0.0) for r in records),
               "final_stage_seconds": time.perf_counter() - t0,
               "trained": {"eps1": trained.eps1, "eps2": trained.eps2,
                           "delta_rho": trained.delta_rho}, "settings": cfg}
    write_json_atomic(out / "summary.json", summary, indent=2)
    for row in rows:
        print("  " + ", ".join(f"{k} {f'{v:.6g}' if isinstance(v, float) else v}"
                               for k, v in row.items()))  # 6 digits: an MSE of 2e-7 is not 0
    return bool(cert.verified and outcome == "survived")
