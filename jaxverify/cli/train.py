"""``jaxverify train``: expert -> imitation -> certified training -> a final certificate from
scratch, validated (see :mod:`jaxverify.training`).

Stages (``--stage``, default ``all``), each reading what the earlier ones wrote to ``--out``:

* ``expert``: the MPC (or saturated LQR) over a seeded box of states -> ``dataset.npz/.json``;
* ``imitate``: a bias-free MLP fitted with Adam -> ``imitation/`` (CSV weights), ``imitation.json``;
* ``certified``: SDP solve + dual gradient per step -> ``log.jsonl`` (one line per step),
  ``checkpoint.msgpack`` + ``checkpoint.json`` after every step (``--resume`` continues),
  ``best.npz`` (the certified parameters with the lowest loss);
* ``final``: the best weights certified anew -> ``weights/``, ``weights.npz``,
  ``certificate.json``, ``certificate_imitation.json`` (the imitation-only network, for the
  comparison), ``validation.json``, ``pareto.json``, ``summary.json`` and the figures
  ``training.png``, ``ellipses.png``, ``pareto.png``.

Settings come from the defaults, then ``--quick``'s, then ``--config FILE.toml`` (keys named as
the flags, ``-`` or ``_``), then the flags. A training-time value is never reported as a
certificate: ``summary.json`` reports the final certificate and its validation only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import tomllib
from pathlib import Path

import numpy as np

from jaxverify.cli._common import EXIT_NEGATIVE, CLIError, check_number, exit_codes_epilog
from jaxverify.cli._output import interrupted, write_json_atomic

STAGES = ("expert", "imitate", "certified", "final")


def _ints(text) -> tuple[int, ...]:
    return tuple(int(v) for v in str(text).split(",") if v.strip())


def _floats(text) -> tuple[float, ...]:
    return tuple(float(v) for v in str(text).split(",") if v.strip())


def _ratios(text) -> tuple[float | None, ...]:
    return tuple(None if v.strip().lower() == "none" else float(v)
                 for v in str(text).split(",") if v.strip())


def _ratio(text) -> float | None:
    return None if str(text).strip().lower() == "none" else float(text)


def _flag(text) -> bool:
    if isinstance(text, bool):
        return text
    value = str(text).strip().lower()
    if value not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(text)
    return value in ("true", "1", "yes")


# name, parser, default, --quick default, help
SETTINGS = (
    ("expert", str, "mpc", None, "expert: mpc (cvxpy, parametrised) or lqr (saturated LQR)"),
    ("samples", int, 2000, 300, "expert: states sampled uniformly in the box"),
    ("box", _floats, (0.73, 6.0), None, "expert: half-widths of the state box, X1,X2"),
    ("horizon", int, 10, 10, "expert: MPC horizon N (Q = 2I, R = 1)"),
    ("seed", int, 0, None, "seed of every random choice (same config: same weights)"),
    ("widths", _ints, (32, 32), (8, 8), "imitation: hidden widths, e.g. 32,32"),
    ("activation", str, "tanh", None, "imitation: hidden activation"),
    ("epochs", int, 200, 60, "imitation: epochs (0 with --init-weights: those weights as "
                             "they are)"),
    ("batch_size", int, 64, None, "imitation: minibatch size"),
    ("imitation_lr", float, 3e-3, 1e-2, "imitation: Adam step size"),
    ("first_layer_scale", float, 0.02, None, "imitation: the initial W1 times this (a small "
                                             "W1 keeps the certified region large)"),
    ("init_weights", str, None, None, "imitation: start from these weights (a W1.csv.. "
                                      "directory or .npz, e.g. the paper's)"),
    ("umax", float, 0.7, None, "input saturation |u| <= umax (expert, network, certificate)"),
    ("steps", int, 40, 6, "certified: outer steps (one SDP solve each)"),
    ("lam", float, 0.05, 0.05, "certified: weight of log det P1 (or trace P1) in the loss"),
    ("mse_budget", _ratio, 1.5, None, "certified: hold MSE <= this x the imitation MSE by "
                                      "dual ascent (none: the loss MSE + lam * term)"),
    ("mse_floor", float, 1e-4, None, "certified: the smallest MSE budget (RMS 0.01 in u)"),
    ("lam_infeasible", float, 10.0, None, "certified: weight of phase 1's t* when no "
                                          "certificate exists"),
    ("learning_rate", float, 3e-3, 1e-2, "certified: Adam step size on the weights"),
    ("settings_learning_rate", float, 0.03, None, "certified: Adam step size on log eps1, "
                                                  "log eps2 and log delta_rho"),
    ("search_delta_rho", _flag, True, None, "certified: start from the delta_rho of the "
                                            "largest certificate in [0.01, 2] (true/false)"),
    ("term", str, "logdet", None, "certified: logdet (area) or trace"),
    ("train_eps", _flag, True, None, "certified: also train eps1, eps2 (true/false)"),
    ("train_delta_rho", _flag, True, None, "certified: also train delta_rho (true/false)"),
    ("delta_rho", float, 0.1, None, "certificate: first-layer pre-activation radius"),
    ("vartheta_min", int, 1, None, "certificate: smallest check interval"),
    ("vartheta_max", int, 5, None, "certificate: largest check interval"),
    ("eps1", float, 0.003, None, "certificate: trigger eps1 (initial value when trained)"),
    ("eps2", float, 0.002, None, "certificate: trigger eps2 (initial value when trained)"),
    ("mu", float, 0.05, None, "certificate: trigger mu"),
    ("g", float, 500.0, None, "certificate: trigger g"),
    ("xi_ratio", _ratio, 0.1, None, "certificate: Xi1 >= xi_ratio Xi2 (none: free)"),
    ("validate_samples", int, 100_000, 5000, "final: Monte-Carlo samples (1e6: about 35 min "
                                             "on 2 cores; or jaxverify validate afterwards)"),
    ("validate_steps", int, 2000, 1000, "final: steps per validation rollout"),
    ("grid", int, 101, 31, "final: empirical RoA grid per axis (0: none)"),
    ("falsify_starts", int, 256, 32, "final: the falsifier's gradient starts"),
    ("falsify_iterations", int, 200, 20, "final: the falsifier's iterations"),
    ("pareto_eps_scales", _floats, (1.0, 10.0, 30.0), (1.0, 30.0),
     "final: eps1, eps2 multipliers of the trigger sweep"),
    ("pareto_xi_ratios", _ratios, (0.1, 1.0), (0.1,),
     "final: xi_ratio values of the trigger sweep (none: free)"),
)
_NAMES = {name for name, *_ in SETTINGS}


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train", help="imitate an expert, then train with the certificate in the loss",
        description="Expert (MPC) -> imitation (optax) -> certified training (SDP + dual "
                    "gradient) -> the final weights certified from scratch and validated. "
                    "Settings: defaults < --quick < --config TOML (keys as the flags) < flags.",
        epilog=exit_codes_epilog("the final certificate is not verified or its validation "
                                 "FAILED"))
    p.add_argument("--out", required=True, help="directory for every output (created)")
    p.add_argument("--config", help="TOML file of settings (keys named as the flags)")
    p.add_argument("--stage", choices=(*STAGES, "all"), default="all",
                   help="run one stage (reading the earlier ones' outputs) or all")
    p.add_argument("--quick", action="store_true",
                   help="small network, few steps, small validation (about 2 min)")
    p.add_argument("--resume", action="store_true",
                   help="continue certified training from --out's checkpoint")
    for name, parse, default, quick, text in SETTINGS:
        hint = f" (default {default!r}" + ("" if quick is None else f", --quick {quick!r}") + ")"
        p.add_argument("--" + name.replace("_", "-"), dest=name, type=str, default=None,
                       help=text + hint)
    p.set_defaults(handler=run)


def resolve(args) -> dict:
    """The settings of this run (module docstring); unknown TOML keys and unparsable values
    are a :class:`CLIError` naming them."""
    config = {}
    if args.config:
        try:
            with open(args.config, "rb") as f:
                raw = tomllib.load(f)
        except OSError as exc:
            raise CLIError("--config", f"cannot read {args.config}: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise CLIError("--config", f"expected a TOML file, got {args.config}: {exc}") from None
        config = {k.replace("-", "_"): v for k, v in raw.items()}
        unknown = sorted(set(config) - _NAMES)
        if unknown:
            raise CLIError("--config", f"unknown keys {unknown} in {args.config}; expected keys "
                                       f"named as the flags, e.g. {sorted(_NAMES)[:4]}")
    out = {}
    for name, parse, default, quick, _ in SETTINGS:
        flag = "--" + name.replace("_", "-")
        value = getattr(args, name)
        source = flag
        if value is None and name in config:
            value, source = config[name], f"{flag} (in {args.config})"
            if isinstance(value, list):
                value = ",".join("none" if v is None else str(v) for v in value)
        if value is None:
            out[name] = quick if args.quick and quick is not None else default
            continue
        try:
            out[name] = parse(value)
        except (TypeError, ValueError):
            raise CLIError(source, f"expected a value like {default!r}, got {value!r}") from None
    _check(out)
    return out


def _check(cfg: dict) -> None:
    if cfg["expert"] not in ("mpc", "lqr"):
        raise CLIError("--expert", f"expected mpc or lqr, got {cfg['expert']!r}")
    if cfg["term"] not in ("logdet", "trace"):
        raise CLIError("--term", f"expected logdet or trace, got {cfg['term']!r}")
    for flag, lo in (("samples", 1), ("horizon", 1), ("epochs", 0), ("batch_size", 1),
                     ("falsify_starts", 1), ("falsify_iterations", 0),
                     ("steps", 0), ("validate_samples", 1), ("validate_steps", 1), ("grid", 0),
                     ("vartheta_min", 1), ("vartheta_max", 1)):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=lo, integer=True)
    for flag in ("lam", "lam_infeasible", "mse_floor"):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=0)
    for flag in ("imitation_lr", "learning_rate", "delta_rho", "umax", "g", "first_layer_scale"):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=0, lo_open=True)
    for flag in ("eps1", "eps2"):
        check_number("--" + flag, cfg[flag], lo=0, hi=1, lo_open=True)
    if len(cfg["box"]) != 2 or min(cfg["box"]) <= 0:
        raise CLIError("--box", f"expected two half-widths > 0, got {cfg['box']}")
    if not cfg["widths"] or min(cfg["widths"]) < 1:
        raise CLIError("--widths", f"expected hidden widths >= 1, got {cfg['widths']}")
    if cfg["vartheta_min"] > cfg["vartheta_max"]:
        raise CLIError("--vartheta-min", f"expected <= --vartheta-max {cfg['vartheta_max']}, "
                                         f"got {cfg['vartheta_min']}")


def _cert_settings(cfg: dict):
    from jaxverify.training import CertificateSettings

    return CertificateSettings(delta_rho=cfg["delta_rho"], vartheta_min=cfg["vartheta_min"],
                               vartheta_max=cfg["vartheta_max"], eps1=cfg["eps1"],
                               eps2=cfg["eps2"], mu=cfg["mu"], g=cfg["g"],
                               xi_ratio=cfg["xi_ratio"])


def _progress(label: str):
    """A rich progress bar as a ``(done, total)`` callback, closed by ``.stop()``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, \
        TimeRemainingColumn

    bar = Progress(f"[bold]{label}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TimeRemainingColumn(), transient=False)
    task = bar.add_task(label, total=None)
    bar.start()

    def update(done, total):
        bar.update(task, completed=done, total=total)

    update.stop = bar.stop
    return update


def _expert(cfg: dict, out: Path) -> None:
    from jaxverify.systems import pendulum
    from jaxverify.training import (MPCSettings, lqr_dataset, lqr_saturated, mpc_dataset,
                                    sample_box, save_dataset)

    loop = pendulum()
    box = np.asarray(cfg["box"], np.float64)
    states = sample_box(cfg["seed"], -box, box, cfg["samples"])
    t0 = time.perf_counter()
    if cfg["expert"] == "mpc":
        bar = _progress("expert (MPC)")
        try:
            ds = mpc_dataset(loop, MPCSettings(horizon=cfg["horizon"], u_max=cfg["umax"]),
                             states, progress=bar)
        finally:
            bar.stop()
    else:
        ds = lqr_dataset(loop, lqr_saturated(loop, u_max=cfg["umax"]), states)
    save_dataset(ds, out / "dataset")
    print(f"expert: {ds.size} states with an action, {ds.infeasible_count} infeasible of "
          f"{ds.requested} ({time.perf_counter() - t0:.1f} s) -> {out / 'dataset.npz'}")


def _load_dataset(out: Path):
    from jaxverify.training import load_dataset

    if not (out / "dataset.npz").exists():
        raise CLIError("--stage", f"expected {out / 'dataset.npz'} from the expert stage; run "
                                  f"--stage expert (or all) first")
    return load_dataset(out / "dataset")


def _imitate(cfg: dict, out: Path) -> None:
    from jaxverify.network import load_weights, save_weights
    from jaxverify.training import ImitationSettings, imitate

    ds = _load_dataset(out)
    init = None if cfg["init_weights"] is None else load_weights(
        cfg["init_weights"], activation=cfg["activation"])
    settings = ImitationSettings(widths=cfg["widths"], activation=cfg["activation"],
                                 learning_rate=cfg["imitation_lr"], batch_size=cfg["batch_size"],
                                 epochs=cfg["epochs"], seed=cfg["seed"], u_max=cfg["umax"],
                                 first_layer_scale=cfg["first_layer_scale"])
    bar = _progress("imitation")
    t0 = time.perf_counter()
    try:
        res = imitate(ds, settings, init=init, progress=bar)
    finally:
        bar.stop()
    save_weights(res.network, out / "imitation")
    write_json_atomic(out / "imitation.json", {
        "train_mse": res.train_mse, "validation_mse": res.validation_mse,
        "initial_mse": res.initial_mse, "history": list(res.history),
        "seconds": time.perf_counter() - t0, "settings": dataclasses.asdict(settings)})
    print(f"imitation: MSE {res.initial_mse:.4g} -> {res.train_mse:.4g} (validation "
          f"{res.validation_mse}) -> {out / 'imitation'}")


def _network(cfg: dict, path: Path):
    """The network saved at ``path``, in float64 (what its certificates are computed with)."""
    import jax

    from jaxverify.network import load_weights

    if not path.exists():
        raise CLIError("--stage", f"expected {path} from an earlier stage; run it first")
    with jax.enable_x64(True):
        return load_weights(path, activation=cfg["activation"], u_max=cfg["umax"])


def _mse_function(cfg: dict, ds):
    import jax.numpy as jnp

    from jaxverify.training import imitation_mse

    states, actions = jnp.asarray(ds.states), jnp.asarray(ds.actions)
    return lambda weights: imitation_mse(weights, states, actions, cfg["activation"], cfg["umax"])


_FINAL_KEYS = ("validate_samples", "validate_steps", "grid", "falsify_starts",
               "falsify_iterations", "pareto_eps_scales", "pareto_xi_ratios")
_TRAINING_KEYS = tuple(n for n in _NAMES if n not in _FINAL_KEYS)


def certified_settings(cfg: dict):
    """The :class:`~jaxverify.training.CertifiedSettings` of a resolved configuration."""
    from jaxverify.training import CertifiedSettings

    return CertifiedSettings(steps=cfg["steps"], lam=cfg["lam"],
                             lam_infeasible=cfg["lam_infeasible"],
                             mse_budget=cfg["mse_budget"], mse_floor=cfg["mse_floor"],
                             learning_rate=cfg["learning_rate"],
                             settings_learning_rate=cfg["settings_learning_rate"],
                             term=cfg["term"],
                             train_eps=cfg["train_eps"], train_delta_rho=cfg["train_delta_rho"])


def _better(record: dict, best: dict, settings) -> bool:
    """Whether a certified step beats the best so far: with an MSE budget, the largest area
    among the steps within it (:func:`~jaxverify.training.mse_budget` of the first step's MSE);
    without one, the lowest loss."""
    from jaxverify.training import mse_budget

    if settings.mse_budget is None:
        return record["loss"] < best["loss"]
    best.setdefault("mse_reference", record["mse"])
    within = record["mse"] <= mse_budget(best["mse_reference"], settings)
    return within and (best["step"] is None or record["area"] > best["area"])


def _certified(cfg: dict, out: Path, resume: bool) -> None:
    import jax
    from flax import serialization

    from jaxverify.training import certified_training, initial_state, search_delta_rho

    ckpt, meta_path, log_path = out / "checkpoint.msgpack", out / "checkpoint.json", out / "log.jsonl"
    if resume and not (ckpt.exists() and meta_path.exists()):
        raise CLIError("--resume", f"expected a checkpoint in {out} (checkpoint.msgpack and "
                                   f"checkpoint.json), got none")
    ds = _load_dataset(out)
    net = _network(cfg, out / "imitation")
    cert = _cert_settings(cfg)
    settings = certified_settings(cfg)
    mse = _mse_function(cfg, ds)
    config = {k: cfg[k] for k in sorted(_TRAINING_KEYS)}
    state, best = None, {"loss": math.inf, "step": None}
    with jax.enable_x64(True):
        template = initial_state(net, cert, settings)
    if resume:
        meta = json.loads(meta_path.read_text())
        changed = sorted(k for k in config if json.dumps(meta["config"].get(k)) !=
                         json.dumps(config[k], default=list))
        changed = [k for k in changed if k != "steps"]
        if changed:
            raise CLIError("--resume", f"expected the settings of the checkpoint, got other "
                                       f"values of {changed}; drop --resume to start anew")
        state = serialization.from_bytes(template, ckpt.read_bytes())
        best = meta["best"]
        cert = dataclasses.replace(cert, delta_rho=meta["delta_rho_start"])
        print(f"certified: resuming at step {int(state.step)} of {settings.steps}")
    else:
        if log_path.exists():
            log_path.unlink()  # a fresh run: the log restarts with it
        if cfg["search_delta_rho"]:
            t0 = time.perf_counter()
            with jax.enable_x64(True):
                cert, search = search_delta_rho(net, cert)
            write_json_atomic(out / "delta_rho_search.json", {"trace": list(search.trace)})
            print(f"certified: start at delta_rho {cert.delta_rho:.4g} (the largest of "
                  f"{len(search.trace)} trace certificates in [0.01, 2], "
                  f"{time.perf_counter() - t0:.0f} s)")
    bar = _progress("certified training")
    bar(0 if state is None else int(state.step), settings.steps)

    def on_step(new, record):
        with log_path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if record.get("phase") == "objective" and _better(record, best, settings):
            best.update(loss=record["loss"], step=record["step"], area=record["area"],
                        mse=record["mse"])
            np.savez(out / "best.npz.tmp.npz", **{f"W{i + 1}": np.asarray(w) for i, w in
                                                  enumerate(new.certified["weights"])},
                     log_eps=np.asarray(new.certified["log_eps"]),
                     log_delta_rho=np.asarray(new.certified["log_delta_rho"]),
                     delta_rho_start=cert.delta_rho)
            (out / "best.npz.tmp.npz").replace(out / "best.npz")
        tmp = ckpt.with_suffix(".tmp")
        tmp.write_bytes(serialization.to_bytes(new))
        tmp.replace(ckpt)
        write_json_atomic(meta_path, {"step": int(new.step), "config": config, "best": best,
                                      "delta_rho_start": cert.delta_rho}, indent=None)
        bar(int(new.step), settings.steps)

    try:
        state = certified_training(net, mse, cert, settings, state=state, on_step=on_step)
    finally:
        bar.stop()
    print(f"certified: {int(state.step)} steps, {int(state.solves)} SDP solves; best "
          f"training-time step {best['step']} (area {best.get('area')}) -> {out / 'best.npz'}")


def run(args) -> int:
    from jaxverify.cli._output import check_output_path

    cfg = resolve(args)
    out = Path(args.out)
    check_output_path("--out", out / "summary.json")
    out.mkdir(parents=True, exist_ok=True)
    if args.resume and args.stage not in ("certified", "all"):
        raise CLIError("--resume", f"applies to the certified stage, got --stage {args.stage}")
    stages = STAGES if args.stage == "all" else (args.stage,)
    if args.resume and args.stage == "all":
        stages = ("certified", "final")
    t0 = time.perf_counter()
    try:
        for stage in stages:
            if stage == "expert":
                _expert(cfg, out)
            elif stage == "imitate":
                _imitate(cfg, out)
            elif stage == "certified":
                _certified(cfg, out, args.resume)
            else:
                from jaxverify.cli._train_final import final

                ok = final(cfg, out, _cert_settings(cfg), certified_settings(cfg), _network)
                print(f"train: done in {time.perf_counter() - t0:.0f} s -> {out}")
                return 0 if ok else EXIT_NEGATIVE
    except KeyboardInterrupt:
        where = (f"the checkpoint in {out} keeps every finished step; --resume continues"
                 if (out / "checkpoint.msgpack").exists() else f"finished stages are in {out}")
        return interrupted(f"train stopped; {where}")
    print(f"train: done in {time.perf_counter() - t0:.0f} s -> {out}")
    return 0
