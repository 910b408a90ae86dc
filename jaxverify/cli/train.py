"""``jaxverify train``: expert -> imitation -> certified training -> a final certificate from
scratch, validated (see :mod:`jaxverify.training`).

Stages (``--stage``, default ``all``), each reading what the earlier ones wrote to ``--out``:

* ``expert``: the MPC (or saturated LQR) over a seeded box of states -> ``dataset.npz/.json``;
* ``imitate``: a bias-free MLP fitted with Adam -> ``imitation/`` (CSV weights), ``imitation.json``;
* ``certified``: SDP solve + dual gradient per step -> ``log.jsonl`` (one line per step),
  ``checkpoint.msgpack`` + ``checkpoint.json`` after every step (``--resume`` continues),
  ``best.npz`` (the parameters of the best certified step, :func:`jaxverify.training.score`);
* ``final``: the best weights certified anew -> ``weights/``, ``weights.npz``,
  ``certificate.json``, ``certificate_imitation.json`` (the imitation-only network, for the
  comparison), ``validation.json``, ``pareto.json``, ``summary.json`` and the figures
  ``training.png``, ``ellipses.png``, ``pareto.png``; ``final_state.json`` keys its inputs, so
  that ``--resume`` continues an interrupted final stage, keeping the certificates (checked
  again), a finished validation and the trigger sweep's finished points.

Settings come from the defaults, then ``--quick``'s, then ``--config FILE.toml`` (keys named as
the flags, ``-`` or ``_``), then the flags. A training-time value is never reported as a
certificate: ``summary.json`` reports the final certificate and its validation only.
"""

from __future__ import annotations

import _thread
import contextlib
import dataclasses
import json
import math
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from jaxverify.cli._common import (
    EXIT_NEGATIVE,
    MAX_INTERVAL,
    CLIError,
    check_g,
    check_number,
    check_phi,
    exit_codes_epilog,
    read_config,
)
from jaxverify.cli._executor import add_executor_args, executor_from_args
from jaxverify.cli._output import interrupted, save_weights_atomic, write_json_atomic
from jaxverify.cli.validate import KERNEL_MIN_POINTS, MAX_GRID

STAGES = ("expert", "imitate", "certified", "final")
MAX_SEED = 2**32 - 1
"""The largest ``--seed`` (JAX's keys take 32-bit seeds)."""


def _items(text) -> list[str]:
    """The comma-separated items of ``text`` (a trailing comma allowed); ValueError on an empty
    item (``8,,8``) or none at all."""
    items = [v.strip() for v in str(text).split(",")]
    if len(items) > 1 and items[-1] == "":
        items.pop()
    if any(v == "" for v in items):
        raise ValueError(text)
    return items


def _ints(text) -> tuple[int, ...]:
    return tuple(int(v) for v in _items(text))


def _floats(text) -> tuple[float, ...]:
    return tuple(float(v) for v in _items(text))


def _ratios(text) -> tuple[float | None, ...]:
    return tuple(None if v.lower() == "none" else float(v) for v in _items(text))


def _ratio(text) -> float | None:
    return None if str(text).strip().lower() == "none" else float(text)


def _flag(text) -> bool:
    if isinstance(text, bool):
        return text
    value = str(text).strip().lower()
    if value not in ("true", "false", "1", "0", "yes", "no"):
        raise ValueError(text)
    return value in ("true", "1", "yes")


SATURATION_MAX_ROUNDS = 50
"""The library's ``saturation.MAX_ROUNDS`` (the most ``--saturation-rounds``), repeated as
``CHOICES`` are, and checked by the same test."""

# name, parser, default, --quick default, help
SETTINGS = (
    ("system", str, "pendulum", None, "the plant: pendulum, a TOML system file or "
                                      "module:function (README, 'Your own system')"),
    ("expert", str, "mpc", None, "expert: mpc (cvxpy, parametrised) or lqr (saturated LQR)"),
    ("samples", int, 2000, 300, "expert: states sampled uniformly in the box"),
    ("box", _floats, None, None, "expert: half-widths of the state box, one per state (the "
                                  "pendulum's X1,X2; default: phi,6)"),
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
    ("phi", float, None, None, "the pendulum's IQC range |x1| <= phi (expert, certificate; "
                               "default 0.73; a system file gives its own nu_range)"),
    ("umax", float, 0.7, None, "input saturation |u| <= umax (expert, network, certificate)"),
    ("steps", int, 40, 6, "certified: outer steps (one SDP solve each)"),
    ("lam", float, 0.05, 0.05, "certified: weight of log det P1 (or trace P1) in the loss"),
    ("mse_budget", _ratio, 1.5, None, "certified: hold MSE <= this x the imitation MSE by "
                                      "dual ascent (none: the loss MSE + lam * term)"),
    ("mse_floor", float, 1e-4, None, "certified: the smallest MSE budget (RMS 0.01 in u)"),
    ("mse_constraint", str, "dual", None, "certified: how the MSE budget is held: dual "
                                          "(ascent on the MSE's weight in the loss), "
                                          "projection (that, and each step projected onto "
                                          "the budget: the MSE never exceeds it) or "
                                          "preconditioned (projected in Adam's metric: the "
                                          "step vanishes where the area's gradient is the "
                                          "budget's)"),
    ("lam_infeasible", float, 10.0, None, "certified: weight of phase 1's t* when no "
                                          "certificate exists"),
    ("learning_rate", float, 3e-3, 1e-3, "certified: Adam step size on the weights"),
    ("settings_learning_rate", float, 0.03, None, "certified: Adam step size on log eps1, "
                                                  "log eps2 and log delta_rho"),
    ("patience", int, 0, None, "certified: after this many steps without a new best "
                               "(the largest ellipse within the MSE budget; without a budget, "
                               "the least loss), go back to the best step's parameters, "
                               "restart Adam and halve the step sizes (0: never)"),
    ("search_delta_rho", _flag, True, None, "certified: start from the delta_rho of the "
                                            "largest certificate in [0.01, 2] (true/false)"),
    ("term", str, "logdet", None, "certified: logdet (area) or trace"),
    ("train_eps", _flag, True, None, "certified: also train eps1, eps2 (true/false)"),
    ("train_delta_rho", _flag, True, None, "certified: also train delta_rho (true/false)"),
    ("region_radii", str, "shared", None, "certified: shared (one delta_rho) or per-neuron "
                                          "(one radius p_bar_j per first-layer neuron)"),
    ("delta_rho", float, 0.1, None, "certificate: first-layer pre-activation radius"),
    ("bounds", str, "crown", None, "certificate: pre-activation intervals by crown (over the "
                                   "region polytope) or ibp"),
    ("saturation", str, "model", None, "certificate: the saturation by its local sector "
                                       "(model) or by the generalized sector condition "
                                       "(generalized: larger regions, solved in rounds)"),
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
    ("saturation_rounds", int, 8, None, "final: --saturation generalized: the most "
                                        "linearisation points b0 of (gs3) in each "
                                        "certificate from scratch (rounds of the "
                                        "convex-concave procedure, started anew; an integer "
                                        f"in [1, {SATURATION_MAX_ROUNDS}]; log det's steps "
                                        "stop once one gains less than 1e-3 of it)"),
    ("kernel", int, 201, 101, "final: grid points per axis of the plant's viability kernel, "
                              "the most any certificate can cover (0: none; two states)"),
    ("pareto_eps_scales", _floats, (1.0, 10.0, 30.0), (1.0, 30.0),
     "final: eps1, eps2 multipliers of the trigger sweep"),
    ("pareto_xi_ratios", _ratios, (0.1, 1.0), (0.1,),
     "final: xi_ratio values of the trigger sweep (none: free)"),
)
_NAMES = {name for name, *_ in SETTINGS}
_LISTS = (_ints, _floats, _ratios)


def _text(value) -> str:
    """A setting's value as it is typed after its flag (``32,32``, ``none``, ``true``)."""
    if isinstance(value, tuple):
        return ",".join(_text(v) for v in value)
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def _expected(parse, default) -> str:
    """What a setting's flag takes, for the error of a value that does not parse."""
    like = "" if default is None else f" like {_text(default)}"
    listed = "" if default is None else f",{like}"  # after "or none"
    return {int: f"an integer{like}", float: f"a number{like}",
            _flag: "true or false", _ratio: f"a number or none{listed}",
            _ints: f"comma-separated integers{like}",
            _floats: f"comma-separated numbers{like}",
            _ratios: f"comma-separated numbers or none{listed}",
            str: f"a string{like}"}.get(parse, f"a value{like}")


def _from_toml(parse, value) -> str:
    """A TOML value as its flag's text; ValueError when its TOML type is not the setting's (a
    list where one value is expected, a float or a boolean for an integer, a table)."""
    def number(v, integer: bool) -> bool:
        return not isinstance(v, bool) and isinstance(v, int if integer else (int, float))

    if parse in _LISTS:
        items = value if isinstance(value, list) else [value]
        if not items or not all(
                number(v, parse is _ints) or (parse is _ratios and isinstance(v, str)
                                              and v.strip().lower() == "none")
                or (not isinstance(value, list) and isinstance(v, str)) for v in items):
            raise ValueError(value)
        return ",".join(str(v) for v in items)
    ok = {int: lambda v: number(v, True) or isinstance(v, str),
          float: lambda v: number(v, False) or isinstance(v, str),
          _ratio: lambda v: number(v, False) or isinstance(v, str),
          _flag: lambda v: isinstance(v, (bool, str)),
          str: lambda v: isinstance(v, str)}.get(parse, lambda v: isinstance(v, (str, int, float)))
    if not ok(value):
        raise ValueError(value)
    return _text(value)


def _toml_text(value) -> str:
    """A TOML value as written in the file (``[8, 8]``, ``"abc"``, ``true``, ``inf``)."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml_text(v) for v in value) + "]"
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return json.dumps(value, default=str)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "train", help="imitate an expert, then train with the certificate in the loss",
        description="Expert (MPC) -> imitation (optax) -> certified training (SDP + dual "
                    "gradient) -> the final weights certified from scratch and validated. "
                    "Settings: defaults < --quick < --config TOML (keys as the flags) < flags.",
        epilog=exit_codes_epilog("the final certificate is not verified or its validation "
                                 "FAILED"))
    p.add_argument("--out", required=True, help="directory for every output (created)")
    add_executor_args(p, "the final stage's trigger sweep members and its validation's tasks "
                         "(Monte-Carlo and empirical-RoA chunks, falsifier groups)")
    p.add_argument("--config", help="TOML file of settings (keys named as the flags)")
    p.add_argument("--stage", choices=(*STAGES, "all"), default="all",
                   help="run one stage (reading the earlier ones' outputs) or all")
    p.add_argument("--quick", action="store_true",
                   help="small network, few steps, small validation (about 2 min)")
    p.add_argument("--resume", action="store_true",
                   help="continue certified training from --out's checkpoint, and an "
                        "interrupted final stage from what it finished (the same inputs "
                        "only; its certificates are checked again)")
    for name, parse, default, quick, text in SETTINGS:
        hint = f" (default {default!r}" + ("" if quick is None else f", --quick {quick!r}") + ")"
        p.add_argument("--" + name.replace("_", "-"), dest=name, type=str, default=None,
                       help=text + hint)
    p.set_defaults(handler=run)


def resolve(args) -> dict:
    """The settings of this run (module docstring); unknown TOML keys and unparsable values
    are a :class:`CLIError` naming them."""
    config = read_config(args.config) if args.config else {}
    if config:
        unknown = sorted(set(config) - _NAMES)
        if unknown:
            extra = [k for k in unknown if k in ("out", "config", "stage", "quick", "resume")]
            raise CLIError("--config", f"unknown keys {unknown} in {args.config}; expected keys "
                                       f"named as the settings' flags, e.g. {sorted(_NAMES)[:4]}"
                                       + (f" ({', '.join('--' + k for k in extra)}: on the "
                                          f"command line only)" if extra else ""))
    out, from_config = {}, {}
    for name, parse, default, quick, _ in SETTINGS:
        flag = "--" + name.replace("_", "-")
        value = getattr(args, name)
        source, shown = flag, repr(value)
        if value is None and name in config:
            value, source = config[name], f"{flag} (in {args.config})"
            from_config[flag] = source
            shown = _toml_text(value)
            try:
                value = _from_toml(parse, value)
            except ValueError:
                raise CLIError(source, f"expected {_expected(parse, default)}, got {shown}"
                               ) from None
        if value is None:
            out[name] = quick if args.quick and quick is not None else default
            continue
        try:
            out[name] = parse(value)
        except (TypeError, ValueError, OverflowError):
            raise CLIError(source, f"expected {_expected(parse, default)}, got {shown}"
                           ) from None
    if out["box"] is None:
        out["box"] = (0.73 if out["phi"] is None else out["phi"], 6.0)
    try:
        _check(out)
    except CLIError as exc:  # a value out of range from the TOML file: named as in the file
        flag, _, message = str(exc).partition(": ")
        if flag in from_config:
            raise CLIError(from_config[flag], message) from None
        raise
    return out


CHOICES = {"expert": ("mpc", "lqr"), "region_radii": ("shared", "per-neuron"),
           "bounds": ("crown", "ibp"), "saturation": ("model", "generalized"),
           "mse_constraint": ("dual", "projection", "preconditioned"), "term": ("logdet", "trace")}
"""The values each of these settings takes: the library's (``REGION_RADII``, ``BOUNDS_METHODS``,
``SATURATIONS``, ``MSE_CONSTRAINTS``, ``TERMS``), repeated so that ``--help`` and the checks
load no JAX (tests/training check that they agree)."""


def _check(cfg: dict) -> None:
    from jaxverify.activations import ACTIVATIONS

    for key, choices in CHOICES.items():
        if cfg[key] not in choices:
            raise CLIError("--" + key.replace("_", "-"), f"expected {' or '.join(choices)}, got "
                                                         f"{cfg[key]!r}")
    if cfg["activation"] not in ACTIVATIONS:
        raise CLIError("--activation", f"expected one of {', '.join(sorted(ACTIVATIONS))}, got "
                                       f"{cfg['activation']!r}")
    for flag, lo in (("samples", 1), ("epochs", 0), ("batch_size", 1),
                     ("falsify_starts", 1), ("falsify_iterations", 0),
                     ("steps", 1), ("patience", 0), ("validate_samples", 1),
                     ("validate_steps", 1), ("grid", 0)):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=lo, integer=True)
    for flag in ("horizon", "vartheta_min", "vartheta_max"):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=1, hi=MAX_INTERVAL,
                     integer=True)
    check_number("--seed", cfg["seed"], lo=0, hi=MAX_SEED, integer=True)
    check_number("--saturation-rounds", cfg["saturation_rounds"], lo=1,
                 hi=SATURATION_MAX_ROUNDS, integer=True)
    if cfg["kernel"]:
        check_number("--kernel", cfg["kernel"], lo=KERNEL_MIN_POINTS, hi=MAX_GRID, integer=True,
                     note=" (or 0: no kernel)")
    for flag in ("lam", "lam_infeasible", "mse_floor", "settings_learning_rate"):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=0)
    for flag in ("imitation_lr", "learning_rate", "delta_rho", "umax", "g", "first_layer_scale"):
        check_number("--" + flag.replace("_", "-"), cfg[flag], lo=0, lo_open=True)
    for flag in ("eps1", "eps2"):
        check_number("--" + flag, cfg[flag], lo=0, hi=1, lo_open=True)
    check_number("--mu", cfg["mu"], lo=0, hi=1, hi_open=True)
    check_g(cfg["mu"], cfg["g"], where="Theorem 1")
    if cfg["mse_budget"] is not None:
        check_number("--mse-budget", cfg["mse_budget"], lo=1,
                     note=" (a factor of the imitation MSE; none: no budget)")
    if cfg["xi_ratio"] is not None:
        check_number("--xi-ratio", cfg["xi_ratio"], lo=0, lo_open=True,
                     note=" (Xi1 >= xi_ratio Xi2; none: free)")
    check_phi(cfg["phi"], cfg["system"])
    n = _loop(cfg).n
    if len(cfg["box"]) != n or not all(math.isfinite(b) and b > 0 for b in cfg["box"]):
        raise CLIError("--box", f"expected {n} finite half-widths > 0 (one per state of "
                                f"--system {cfg['system']}), got {_text(cfg['box'])}")
    if not cfg["widths"] or min(cfg["widths"]) < 1:
        raise CLIError("--widths", f"expected hidden widths >= 1, got {_text(cfg['widths'])}")
    for scale in cfg["pareto_eps_scales"]:
        check_number("--pareto-eps-scales", scale, lo=0, lo_open=True,
                     note=" each (multipliers of eps1, eps2)")
    for ratio in cfg["pareto_xi_ratios"]:
        if ratio is not None:
            check_number("--pareto-xi-ratios", ratio, lo=0, lo_open=True,
                         note=" each, or none")
    if cfg["vartheta_min"] > cfg["vartheta_max"]:
        raise CLIError("--vartheta-min", f"expected <= --vartheta-max {cfg['vartheta_max']}, "
                                         f"got {cfg['vartheta_min']}")


def _cert_settings(cfg: dict):
    from jaxverify.training import CertificateSettings

    return CertificateSettings(delta_rho=cfg["delta_rho"], vartheta_min=cfg["vartheta_min"],
                               vartheta_max=cfg["vartheta_max"], eps1=cfg["eps1"],
                               eps2=cfg["eps2"], mu=cfg["mu"], g=cfg["g"],
                               xi_ratio=cfg["xi_ratio"], bounds=cfg["bounds"],
                               system=cfg["system"], saturation=cfg["saturation"],
                               **({} if cfg["phi"] is None else {"phi": cfg["phi"]}))


def _loop(cfg: dict, x64: bool = True):
    """The loop of ``--system`` (its sound IQCs), a :class:`CLIError` naming it when bad;
    ``x64=False``: in JAX's default dtype, as the expert stage always built it (its dataset,
    and so the trained weights, depend on it)."""
    import jax

    from jaxverify.errors import JaxVerifyError

    with jax.enable_x64(x64):
        try:
            return _cert_settings(cfg).loop()
        except JaxVerifyError as exc:
            raise CLIError("--system", str(exc)) from None


class _Interrupts:
    """Ctrl-C during ``train``: a :class:`KeyboardInterrupt`, and a flag checked again at every
    progress update, step and stage.

    A KeyboardInterrupt raised while JAX's garbage-collection callback runs is swallowed there
    ("Exception ignored in: <function _xla_gc_callback ...>", a traceback, and the run went on
    to the end with exit 0): the unraisable hook then keeps it quiet and raises it again, from
    the main thread, a moment later. Within :meth:`deferred` (the writes of a stage's results)
    an interrupt takes effect once the writes are complete."""

    def __init__(self):
        self.flag = False
        self.checkpoint_steps = 0  # steps this run wrote to the checkpoint
        self.finished: list[str] = []  # stages this run finished
        self._defer = 0
        self._saved = None

    def __enter__(self):
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is not signal.SIG_IGN):  # (nohup, cmd &)
            self._saved = (signal.getsignal(signal.SIGINT), sys.unraisablehook)
            signal.signal(signal.SIGINT, self._handler)
            sys.unraisablehook = self._unraisable
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Restores Python's handlers; later interrupts are Python's again."""
        saved, self._saved = self._saved, None
        if saved is not None:
            signal.signal(signal.SIGINT, saved[0])
            sys.unraisablehook = saved[1]

    def _handler(self, signum, frame) -> None:
        self.flag = True
        if self._defer == 0 and self._saved is not None:
            raise KeyboardInterrupt

    def _unraisable(self, unraisable) -> None:
        if issubclass(unraisable.exc_type, KeyboardInterrupt) and self._saved is not None:
            timer = threading.Timer(0.05, self._again)
            timer.daemon = True
            timer.start()
        elif self._saved is not None:
            self._saved[1](unraisable)
        else:
            sys.__unraisablehook__(unraisable)

    def _again(self) -> None:
        if self._saved is not None and self.flag:
            _thread.interrupt_main(signal.SIGINT)

    def check(self) -> None:
        """Raises KeyboardInterrupt if Ctrl-C was pressed (and not within :meth:`deferred`)."""
        if self.flag and self._defer == 0 and self._saved is not None:
            raise KeyboardInterrupt

    @contextlib.contextmanager
    def deferred(self):
        """Writes that an interrupt does not cut short: it takes effect after them."""
        self._defer += 1
        try:
            yield
        finally:
            self._defer -= 1
        self.check()


def _progress(label: str, stop: _Interrupts):
    """A rich progress bar as a ``(done, total)`` callback, closed by ``.stop()``; each update
    checks ``stop``."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    bar = Progress(f"[bold]{label}", BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TimeRemainingColumn(), transient=False)
    task = bar.add_task(label, total=None)
    bar.start()

    def update(done, total):
        bar.update(task, completed=done, total=total)
        stop.check()

    update.stop = bar.stop
    return update


def _expert(cfg: dict, out: Path, stop: _Interrupts) -> None:
    from jaxverify.errors import JaxVerifyError
    from jaxverify.training import (
        MPCSettings,
        lqr_dataset,
        lqr_saturated,
        mpc_dataset,
        sample_box,
        save_dataset,
    )

    loop = _loop(cfg, x64=False)
    box = np.asarray(cfg["box"], np.float64)
    states = sample_box(cfg["seed"], -box, box, cfg["samples"])
    t0 = time.perf_counter()
    try:
        if cfg["expert"] == "mpc":
            bar = _progress("expert (MPC)", stop)
            try:
                ds = mpc_dataset(loop, MPCSettings(horizon=cfg["horizon"], u_max=cfg["umax"]),
                                 states, progress=bar)
            finally:
                bar.stop()
        else:
            ds = lqr_dataset(loop, lqr_saturated(loop, u_max=cfg["umax"]), states)
    except JaxVerifyError as exc:  # e.g. the MPC infeasible at every state of the box
        raise CLIError("--box", f"{exc} (--box {_text(cfg['box'])}, --samples "
                                f"{cfg['samples']}, --expert {cfg['expert']})") from None
    with stop.deferred():
        save_dataset(ds, out / "dataset")
    failed = {k: v for k, v in ds.settings.get("status_counts", {}).items() if k != "optimal"}
    why = "".join(f", {v} {k}" for k, v in sorted(failed.items()))
    print(f"expert: {ds.size} states with an action, {ds.infeasible_count} without one{why}, "
          f"of {ds.requested} ({time.perf_counter() - t0:.1f} s) -> {out / 'dataset.npz'}")


def _load_dataset(out: Path):
    from jaxverify.errors import JaxVerifyError
    from jaxverify.training import load_dataset

    if not (out / "dataset.npz").exists():
        raise CLIError("--stage", f"expected {out / 'dataset.npz'} from the expert stage; run "
                                  f"--stage expert (or all) first")
    try:
        return load_dataset(out / "dataset")
    except (JaxVerifyError, OSError, ValueError, KeyError) as exc:
        raise CLIError("--stage", f"expected a readable data set in {out} from the expert stage "
                                  f"({exc}); run --stage expert (or all) again") from None


def _init_network(cfg: dict):
    """``--init-weights`` loaded and checked against the settings (before any work), or None."""
    from jaxverify.errors import JaxVerifyError
    from jaxverify.network import load_weights

    path = cfg["init_weights"]
    if path is None:
        return None
    if not Path(path).exists():
        raise CLIError("--init-weights", f"expected a directory of W1.csv, W2.csv, ... or a .npz "
                                         f"file, got {path}, which does not exist")
    try:
        net = load_weights(path, activation=cfg["activation"])
    except (JaxVerifyError, OSError, ValueError) as exc:
        raise CLIError("--init-weights", str(exc)) from None
    if net.widths != tuple(cfg["widths"]):
        raise CLIError("--init-weights", f"expected hidden widths {_text(cfg['widths'])} (--widths), "
                                         f"got {_text(net.widths)} in {path}")
    loop = _loop(cfg)
    if (net.n, net.m) != (loop.n, loop.plant.m):
        raise CLIError("--init-weights", f"expected a network with {loop.n} inputs and "
                                         f"{loop.plant.m} output(s) (--system {cfg['system']}), "
                                         f"got {net.n} input(s) and {net.m} output(s) in {path}")
    if net.has_bias and any(np.any(np.asarray(b) != 0) for b in net.biases):
        raise CLIError("--init-weights", f"expected a bias-free network, got biases in {path}")
    return net


def _imitate(cfg: dict, out: Path, stop: _Interrupts) -> None:
    from jaxverify.training import ImitationSettings, imitate

    ds = _load_dataset(out)
    init = _init_network(cfg)
    settings = ImitationSettings(widths=cfg["widths"], activation=cfg["activation"],
                                 learning_rate=cfg["imitation_lr"], batch_size=cfg["batch_size"],
                                 epochs=cfg["epochs"], seed=cfg["seed"], u_max=cfg["umax"],
                                 first_layer_scale=cfg["first_layer_scale"])
    bar = _progress("imitation", stop)
    t0 = time.perf_counter()
    try:
        res = imitate(ds, settings, init=init, progress=bar)
    finally:
        bar.stop()
    with stop.deferred():
        save_weights_atomic(res.network, out / "imitation")
        write_json_atomic(out / "imitation.json", {
            "train_mse": res.train_mse, "validation_mse": res.validation_mse,
            "initial_mse": res.initial_mse, "history": list(res.history),
            "seconds": time.perf_counter() - t0, "settings": dataclasses.asdict(settings)})
    print(f"imitation: MSE {res.initial_mse:.4g} -> {res.train_mse:.4g} (validation "
          f"{res.validation_mse}) -> {out / 'imitation'}")


def _network(cfg: dict, path: Path):
    """The network saved at ``path``, in float64 (what its certificates are computed with); its
    widths must be ``--widths``."""
    import jax

    from jaxverify.errors import JaxVerifyError
    from jaxverify.network import load_weights

    if not path.exists():
        raise CLIError("--stage", f"expected {path} from the imitate stage; run --stage imitate "
                                  f"(or all) first")
    try:
        with jax.enable_x64(True):
            net = load_weights(path, activation=cfg["activation"], u_max=cfg["umax"])
    except (JaxVerifyError, OSError, ValueError) as exc:
        raise CLIError("--stage", f"expected a readable network in {path} from the imitate stage "
                                  f"({exc}); run --stage imitate (or all) again") from None
    if net.widths != tuple(cfg["widths"]):
        raise CLIError("--widths", f"expected the widths of {path} ({_text(net.widths)}, what "
                                   f"the imitate stage trained), got {_text(cfg['widths'])}; "
                                   f"pass --widths {_text(net.widths)} or run --stage imitate "
                                   f"again")
    try:  # what the CSV files do not say: the activation and the saturation it was trained with
        trained = json.loads((path.parent / "imitation.json").read_text())["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        trained = {}
    for name, key, text in (("activation", "activation", str), ("umax", "u_max", _text)):
        if key in trained and trained[key] != cfg[name]:
            raise CLIError("--" + name, f"expected {text(trained[key])}, what the imitate stage "
                                        f"trained {path} with ({path.parent / 'imitation.json'}), "
                                        f"got {text(cfg[name])}; run --stage imitate again")
    return net


def _mse_function(cfg: dict, ds):
    import jax.numpy as jnp

    from jaxverify.training import imitation_mse

    states, actions = jnp.asarray(ds.states), jnp.asarray(ds.actions)
    return lambda weights: imitation_mse(weights, states, actions, cfg["activation"], cfg["umax"])


_FINAL_KEYS = ("validate_samples", "validate_steps", "grid", "falsify_starts",
               "falsify_iterations", "saturation_rounds", "kernel", "pareto_eps_scales",
               "pareto_xi_ratios")
_TRAINING_KEYS = tuple(n for n in _NAMES if n not in _FINAL_KEYS)
_BEFORE_THE_SETTING = {"mse_constraint": "dual", "patience": 0}
"""What a checkpoint written before a setting existed did, for ``--resume`` to compare with:
``--mse-constraint`` came with ``projection``; before it, the budget was always held by the
dual weight. Before ``--patience``, runs never backtracked."""
CERTIFIED_OUTPUTS = ("log.jsonl", "checkpoint.msgpack", "checkpoint.json", "best.npz",
                     "delta_rho_search.json")
"""What the certified stage writes; a fresh (not ``--resume``) certified stage removes an earlier
run's first, so that no checkpoint or best weights of another run are taken for this one's."""


def certified_settings(cfg: dict):
    """The :class:`~jaxverify.training.CertifiedSettings` of a resolved configuration."""
    from jaxverify.training import CertifiedSettings

    return CertifiedSettings(steps=cfg["steps"], lam=cfg["lam"],
                             lam_infeasible=cfg["lam_infeasible"],
                             mse_budget=cfg["mse_budget"], mse_floor=cfg["mse_floor"],
                             mse_constraint=cfg["mse_constraint"],
                             learning_rate=cfg["learning_rate"],
                             settings_learning_rate=cfg["settings_learning_rate"],
                             term=cfg["term"],
                             train_eps=cfg["train_eps"], train_delta_rho=cfg["train_delta_rho"],
                             region_radii=cfg["region_radii"], patience=cfg["patience"])


def _setting_text(value) -> str:
    return _text(tuple(value)) if isinstance(value, list) else _text(value)


def _read_checkpoint(out: Path, template):
    """``(state, meta)`` of the checkpoint in ``out``; a :class:`CLIError` naming ``--resume``
    when it is missing or unreadable."""
    from flax import serialization

    ckpt, meta_path = out / "checkpoint.msgpack", out / "checkpoint.json"
    if not (ckpt.is_file() and meta_path.is_file()):
        raise CLIError("--resume", f"expected a checkpoint in {out} (checkpoint.msgpack and "
                                   f"checkpoint.json), got none")
    try:
        meta = json.loads(meta_path.read_text())
        missing = [k for k in ("step", "config", "best", "delta_rho_start")
                   if not isinstance(meta, dict) or k not in meta]
        if missing:
            raise ValueError(f"{meta_path.name} without {', '.join(missing)}")
        saved = serialization.msgpack_restore(ckpt.read_bytes())
        absent = [k for k in template._fields if isinstance(saved, dict) and k not in saved]
        if absent:
            raise ValueError(f"{ckpt.name} of an older jaxverify, without {', '.join(absent)}")
        state = serialization.from_state_dict(template, saved)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CLIError("--resume", f"expected a readable checkpoint in {out}, got "
                                   f"{type(exc).__name__}: {exc}; drop --resume to start anew"
                       ) from None
    return state, meta


def _certified(cfg: dict, out: Path, resume: bool, stop: _Interrupts) -> None:
    import jax
    from flax import serialization

    from jaxverify.training import certified_training, initial_state, search_delta_rho

    ckpt, meta_path, log_path = out / "checkpoint.msgpack", out / "checkpoint.json", out / "log.jsonl"
    if resume and not (ckpt.is_file() and meta_path.is_file()):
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
        state, meta = _read_checkpoint(out, template)
        saved = {**_BEFORE_THE_SETTING, **meta["config"]}
        changed = sorted(k for k in config if json.dumps(saved.get(k)) !=
                         json.dumps(config[k], default=list))
        changed = [k for k in changed if k != "steps"]
        if changed:
            what = "; ".join(f"--{k.replace('_', '-')} {_setting_text(config[k])} (checkpoint: "
                             f"{_setting_text(saved.get(k))})" for k in changed)
            raise CLIError("--resume", f"expected the settings of the checkpoint, got {what}; "
                                       f"drop --resume to start anew")
        if settings.steps < int(state.step):
            raise CLIError("--steps", f"expected at least the checkpoint's {int(state.step)} "
                                      f"steps with --resume, got {settings.steps}")
        best = meta["best"]
        cert = dataclasses.replace(cert, delta_rho=meta["delta_rho_start"])
        print(f"certified: resuming at step {int(state.step)} of {settings.steps}")
    else:
        with stop.deferred():  # a fresh run: an earlier run's log, checkpoint and best go
            for name in CERTIFIED_OUTPUTS:
                (out / name).unlink(missing_ok=True)
        if cfg["search_delta_rho"]:
            t0 = time.perf_counter()
            with jax.enable_x64(True):
                cert, search = search_delta_rho(net, cert)
            write_json_atomic(out / "delta_rho_search.json", {"trace": list(search.trace)})
            print(f"certified: start at delta_rho {cert.delta_rho:.4g} (the largest of "
                  f"{len(search.trace)} trace certificates in [0.01, 2], "
                  f"{time.perf_counter() - t0:.0f} s)")
    stop.check()
    bar = _progress("certified training", stop)
    bar(0 if state is None else int(state.step), settings.steps)
    backtracks = []  # the steps of this run that went back to the best (--patience)

    def on_step(new, record):
        with stop.deferred():  # the log line, best.npz and the checkpoint: all or none
            with log_path.open("a") as f:
                f.write(json.dumps(record) + "\n")
            if record.get("best"):  # a new best by jaxverify.training.score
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
            stop.checkpoint_steps += 1
            if record.get("backtrack"):
                backtracks.append(record["step"])
        bar(int(new.step), settings.steps)

    try:
        state = certified_training(net, mse, cert, settings, state=state, on_step=on_step)
    finally:
        bar.stop()
    went_back = f", backtracked after steps {_text(tuple(backtracks)) or 'none'}" \
        if settings.patience else ""
    print(f"certified: {int(state.step)} steps, {int(state.solves)} SDP solves{went_back}; "
          f"best training-time step {best['step']} (area {best.get('area')}) -> "
          f"{out / 'best.npz'}")


def _writable(directory: Path) -> bool:
    try:
        with tempfile.TemporaryFile(dir=directory):
            return True
    except OSError:
        return False


def _out_dir(text: str) -> Path:
    """``--out`` checked before any work: a directory, or one that can be made (not made yet)."""
    if not str(text).strip():
        raise CLIError("--out", "expected a directory, got an empty path")
    out = Path(text)
    probe = out
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise CLIError("--out", f"expected a directory, got {out}" +
                       (", not a directory" if probe == out else f" ({probe} is not a directory)"))
    if not _writable(probe):
        raise CLIError("--out", f"expected a writable directory, got {out} ({probe} is not "
                                f"writable)")
    for name in ("summary.json", "certificate.json", "checkpoint.msgpack", "dataset.npz"):
        if (out / name).is_dir():
            raise CLIError("--out", f"expected {out / name} to be a file (an output), got a "
                                    f"directory")
    return out


_INPUTS = {"imitate": (("dataset.npz", "expert"),),
           "certified": (("dataset.npz", "expert"), ("imitation", "imitate")),
           "final": (("dataset.npz", "expert"), ("imitation", "imitate"),
                     ("best.npz", "certified"))}
"""What each stage reads from ``--out``, and the stage that writes it."""


def _check_inputs(out: Path, first: str, resume: bool) -> None:
    """The first stage's inputs are in ``out`` (checked before ``out`` is made); else a
    :class:`CLIError` saying which stage to run."""
    if resume and first == "final":
        from jaxverify.cli._train_final import STATE, resumable

        if not resumable(out):
            raise CLIError("--resume", f"expected a final stage to continue in {out} ({STATE}), "
                                       f"got none; drop --resume to run it")
    elif resume and not ((out / "checkpoint.msgpack").is_file()
                         and (out / "checkpoint.json").is_file()):
        raise CLIError("--resume", f"expected a checkpoint in {out} (checkpoint.msgpack and "
                                   f"checkpoint.json), got none")
    for name, stage in _INPUTS.get(first, ()):
        if not (out / name).exists():
            raise CLIError("--stage", f"expected {out / name} from the {stage} stage; run "
                                      f"--stage {stage} (or all) first")


def _stopped(out: Path, stop: _Interrupts, stage: str | None) -> str:
    """The interrupt's line: what this run finished and how to go on."""
    done = (f"finished: {', '.join(stop.finished)} (in {out})" if stop.finished else
            "no stage finished in this run")
    if stop.checkpoint_steps:
        done += (f"; the checkpoint keeps every finished certified step (this run: "
                 f"{stop.checkpoint_steps}); --resume continues")
    elif stage == "final":
        done += ("; --stage final --resume continues the final stage, keeping its certificates, "
                 "a finished validation and the trigger sweep's finished points")
    return f"train stopped{'' if stage is None else ' in the ' + stage + ' stage'}; {done}"


def run(args) -> int:
    with _Interrupts() as stop:
        stage = None
        try:
            cfg = resolve(args)
            executor = executor_from_args(args)  # Ray missing: one line, before any work
            if args.resume and args.stage not in ("certified", "final", "all"):
                raise CLIError("--resume", f"expected --stage certified, final or all (--resume "
                                           f"continues the certified stage, then the final "
                                           f"one), got --stage {args.stage}")
            out = _out_dir(args.out)
            stages = STAGES if args.stage == "all" else (args.stage,)
            if args.resume and args.stage == "all":
                stages = ("certified", "final")
            _check_inputs(out, stages[0], args.resume)
            if "imitate" in stages:
                _init_network(cfg)  # refused before the expert's work, not after it
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CLIError("--out", f"expected a directory that can be created, got {out} "
                                        f"({exc.strerror or exc})") from None
            t0 = time.perf_counter()
            for name in stages:
                stop.check()
                stage = name
                if stage == "expert":
                    _expert(cfg, out, stop)
                elif stage == "imitate":
                    _imitate(cfg, out, stop)
                elif stage == "certified":
                    _certified(cfg, out, args.resume, stop)
                else:
                    from jaxverify.cli._train_final import final

                    with executor:
                        ok = final(cfg, out, _cert_settings(cfg), certified_settings(cfg),
                                   _network, stop=stop, executor=executor, resume=args.resume)
                    stop.finished.append(stage)
                    print(f"train: done in {time.perf_counter() - t0:.0f} s -> {out}")
                    return 0 if ok else EXIT_NEGATIVE
                stop.finished.append(stage)
                stage = None
            stop.check()
        except KeyboardInterrupt:
            stop.close()
            return interrupted(_stopped(Path(args.out), stop, stage))
    print(f"train: done in {time.perf_counter() - t0:.0f} s -> {out}")
    return 0
