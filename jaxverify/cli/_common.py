"""What the ``jaxverify`` commands share: exit codes, the usage error, parsers of numbers,
states and matrices, and loading the network and a certificate."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from jaxverify.errors import JaxVerifyError

EXIT_NEGATIVE = 1
"""A negative verdict: no verified certificate, validation FAILED."""
EXIT_USAGE = 2
"""Bad command-line input or settings."""
EXIT_REFUSED = 3
"""A certificate file failed :func:`~jaxverify.certificates.check_certificate`."""
EXIT_INTERRUPTED = 130
"""Ctrl-C: what was complete is kept."""
WEIGHTS_HELP = ("directory of W1.csv.. or .npz (default: shared/data/pendulum_tanh_32x32 or "
                "$JAXVERIFY_WEIGHTS)")
MAX_STEPS = 10_000_000
"""The largest ``simulate --steps``."""
MAX_TRAJECTORY_BYTES = 2 * 2**30
"""The largest trajectory ``simulate`` keeps in memory (every step of every run), in bytes."""
MAX_INTERVAL = 1000
"""The largest sampling interval or horizon: ``--vartheta``, ``--vartheta-min/max``,
``--s-max`` (the LMIs and predictions grow with it)."""
UMAX_HELP = "input saturation |u| <= umax: a finite number > 0, or 0 for none"
SYSTEM_HELP = ("the plant: a system shipped with jaxverify (pendulum), a TOML system file (see "
               "README, 'Your own system'), or module:function returning the loop")


def load_system_arg(value: str | None, flag: str = "--system"):
    """The :func:`~jaxverify.load_system` of a ``--system`` value (None stays None)."""
    from jaxverify.system_file import load_system

    if value is None:
        return None
    try:
        return load_system(value)
    except JaxVerifyError as exc:
        raise CLIError(flag, str(exc)) from None


def exit_codes_epilog(negative: str) -> str:
    """The exit codes of a subcommand for its ``--help``; ``negative`` says when it exits 1."""
    return (f"exit codes: 0 success; 1 {negative}; 2 usage error; 3 a certificate file failed "
            f"its re-check and was refused (validate, simulate --certificate); 130 interrupted "
            f"(Ctrl-C; what was complete is kept)")


class CLIError(Exception):
    """Bad command-line input: ``flag`` and what was expected."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")


def _num(x) -> str:
    """``1000`` for integral values (not ``1e+03``), else ``%g``."""
    x = float(x)
    return str(int(x)) if np.isfinite(x) and x.is_integer() and abs(x) < 1e16 else f"{x:g}"


def check_phi(phi: float | None, system: str) -> None:
    """``--phi``, the pendulum's IQC range: None, or in ``(0, pi]`` (where the facts of
    ``x1 - sin x1`` are derived) with ``--system pendulum``; else :class:`CLIError`."""
    if phi is None:
        return
    check_number("--phi", phi, lo=0, lo_open=True, hi=math.pi)
    if system != "pendulum":
        raise CLIError("--phi", f"expected --system pendulum with --phi (a system file gives its "
                                f"own [region] nu_range), got --system {system}")


def check_number(flag: str, value, *, lo: float | None = None, hi: float | None = None,
                 lo_open: bool = False, hi_open: bool = False, integer: bool = False,
                 note: str = ""):
    """``value`` if it is finite (an integer with ``integer``) and within ``lo``, ``hi`` (open
    ends with ``lo_open``, ``hi_open``); else :class:`CLIError` naming ``flag``, e.g.
    ``--converge-tol: expected a finite number > 0, got -1``. ``note`` follows the expectation
    (e.g. the reason for a limit)."""
    kind = "an integer" if integer else "a finite number"
    if lo is not None and hi is not None:
        what = f"{kind} in {'(' if lo_open else '['}{_num(lo)}, {_num(hi)}{')' if hi_open else ']'}"
    elif lo is not None:
        what = f"{kind} {'>' if lo_open else '>='} {_num(lo)}"
    elif hi is not None:
        what = f"{kind} {'<' if hi_open else '<='} {_num(hi)}"
    else:
        what = kind
    try:
        v = float(value)
    except OverflowError:  # a Python int beyond float range
        v = float("inf")
    ok = (np.isfinite(v) and (not integer or v == int(v))
          and (lo is None or (v > lo if lo_open else v >= lo))
          and (hi is None or (v < hi if hi_open else v <= hi)))
    if not ok:
        got = _num(v) if np.isfinite(v) else ("a number beyond float range"
                                               if isinstance(value, int) else f"{v:g}")
        raise CLIError(flag, f"expected {what}{note}, got {got}")
    return value


def parse_umax(value: float, flag: str = "--umax") -> float | None:
    """The saturation of ``--umax``: a finite number > 0, or 0 for none (None); NaN, inf and
    negative values are refused."""
    if not (np.isfinite(value) and value >= 0):
        raise CLIError(flag, f"expected a finite number > 0 (the saturation |u| <= umax), or 0 "
                             f"for none, got {value:g}")
    return float(value) if value > 0 else None


TRIGGER_FLAGS = {
    "--eps1": ("eps1", {"lo": 0, "hi": 1},
               "epsilon_1 of (as2), (st2); used by --scheme etc and stc"),
    "--eps2": ("eps2", {"lo": 0, "hi": 1},
               "epsilon_2 of (as2), (st2); used by --scheme etc and stc"),
    "--mu": ("mu", {"lo": 0, "hi": 1, "hi_open": True}, "mu of (as3); used by --scheme etc"),
    "--alpha0": ("alpha0", {"lo": 0}, "alpha(0) of (as3); used by --scheme etc"),
}
"""The trigger's numeric flags: ``flag -> (attribute, bounds, what it is)``; the bounds are
those of :mod:`jaxverify.triggers`, checked here so that the error names the flag."""
SCHEME_FLAGS = {"etc": ("--eps1", "--eps2", "--mu", "--alpha0"), "stc": ("--eps1", "--eps2"),
                "periodic": ()}
"""The flags of :data:`TRIGGER_FLAGS` each scheme uses."""


def check_trigger_flags(args, flags) -> None:
    """Each of ``flags`` (keys of :data:`TRIGGER_FLAGS`) that ``args`` sets (not None) is in
    its range, else :class:`CLIError` naming it, e.g. ``--mu: expected a finite number in
    [0, 1) (mu of (as3); used by --scheme etc), got 1``."""
    for flag in flags:
        attr, bounds, what = TRIGGER_FLAGS[flag]
        value = getattr(args, attr, None)
        if value is not None:
            check_number(flag, value, **bounds, note=f" ({what})")


def check_g(mu: float, g: float, flag: str = "--g",
            where: str = "Remark 1; used by --scheme etc") -> None:
    """``g > 0`` with ``1 - mu - 1/g >= 0`` (Remark 1; README: refused with exit 2). The library
    admits ``g = 0`` (no ``beta`` term in (asl)); on the command line it is a typo. A ``mu``
    outside ``[0, 1)`` is left to :func:`check_trigger_flags` (``--mu``)."""
    if not (np.isfinite(mu) and 0 <= mu < 1):
        return
    g_min = 1.0 / (1.0 - mu)
    if not (np.isfinite(g) and g > 0 and 1.0 - mu - 1.0 / g >= 0):
        raise CLIError(flag, f"expected g > 0 with 1 - mu - 1/g >= 0 ({where}), i.e. "
                             f"g >= 1/(1 - mu) = {g_min:g} for mu = {mu:g}; got {g:g}")


def check_network(net, loop, *, flag: str = "--weights", certificate: bool = False) -> None:
    """The network fits the loop (``loop.n`` inputs, ``loop.plant.m`` outputs); with
    ``certificate`` also what the certificates need: a hidden layer
    (:func:`~jaxverify.certificates.problem.check_sizes`) and no biases. The library's
    :class:`~jaxverify.errors.ShapeError` becomes a :class:`CLIError` naming ``flag``."""
    from jaxverify.errors import ShapeError

    if certificate:
        from jaxverify.certificates.problem import check_sizes as check
    else:
        from jaxverify.simulate import check_network_fits as check
    try:
        check(loop, net)
    except ShapeError as exc:
        raise CLIError(flag, str(exc)) from None
    if certificate and net.has_bias:
        which = [f"b{i + 1}" for i, b in enumerate(net.biases) if np.any(np.asarray(b) != 0)]
        raise CLIError(flag, f"expected a bias-free network (Section 3.2: the equilibrium is "
                             f"x* = 0), got non-zero {', '.join(which)}")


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


def parse_varthetas(text: str, flag: str = "--vartheta",
                    limit: int = MAX_INTERVAL) -> list[int]:
    """``"1,2,3,4"`` -> ``[1, 2, 3, 4]``: integers in ``[1, limit]``."""
    values = parse_floats(text, flag)
    if any(v < 1 or v > limit or v != int(v) for v in values):
        raise CLIError(flag, f"expected integers in [1, {limit}] (e.g. 4 or 1,2,3,4), got "
                             f"{text!r}")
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


def load_network(weights: str | None, u_max: float | None):
    from jaxverify.network import WEIGHTS_ENV, find_pendulum_weights, load_weights

    if weights is not None and not str(weights).strip():
        raise CLIError("--weights", "expected a directory of W1.csv, W2.csv, ... or a .npz "
                                    "file, got an empty path")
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


def read_document(path: str, flag: str) -> dict:
    """The JSON object in the file ``path``."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CLIError(flag, f"cannot read {path} as JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise CLIError(flag, f"expected a JSON object in {path}, got {type(doc).__name__}")
    return doc


class CertificateRefused(Exception):
    """A certificate that failed :func:`~jaxverify.certificates.check_certificate` (exit 3)."""


TRUST_HELP = ("use the certificate without re-checking it first (by default every LMI is "
              "re-evaluated and a certificate that fails is refused with exit code 3); the "
              "output records that it was not checked")


class LoadedCertificate(NamedTuple):
    """A certificate file as :func:`read_certificate` reads it."""

    cert: Any
    """The :class:`~jaxverify.certificates.Certificate`."""
    net: Any
    """The network, loaded once (with the recorded ``u_max``)."""
    check: Any
    """The :class:`~jaxverify.certificates.CheckReport` (None: trusted without a check)."""
    weights_path: Path
    """Where the network was loaded from."""
    loop: Any
    """The loop rebuilt from the certificate's system record."""


def read_certificate(path: str, weights: str | None = None, *, trust: bool = False,
                     refuse: bool = True, flag: str = "--certificate",
                     system: str | None = None) -> LoadedCertificate:
    """The certificate file ``path``, its network from ``weights`` (default the recorded path)
    with the recorded ``u_max``, its loop (:func:`~jaxverify.certificates.loop_from_settings`;
    ``system`` the ``--system`` the user named, needed for a ``module:function``), and the
    report of :func:`~jaxverify.certificates.check_certificate` (None with ``trust``).

    Raises:
        CLIError: The file is not a certificate, its loop cannot be rebuilt, or the network
            cannot be loaded.
        CertificateRefused: The check failed and ``refuse`` is True.
    """
    import jax

    from jaxverify.certificates import Certificate, check_certificate, loop_from_settings

    doc = read_document(path, flag)
    with jax.enable_x64(True):
        try:
            cert = Certificate.from_json_dict(doc)
        except JaxVerifyError as exc:
            raise CLIError(flag, str(exc)) from None
        chosen = load_system_arg(system)
        try:
            loop = loop_from_settings(cert.settings, chosen)
        except JaxVerifyError as exc:
            raise CLIError("--system" if system is not None else flag, str(exc)) from None
        net, weights_path = load_network(weights or cert.settings.get("weights"),
                                         cert.settings.get("u_max"))
        report = None if trust else check_certificate(cert, net, loop=loop, doc=doc)
    if refuse and report is not None and not report.ok:
        raise CertificateRefused(f"{path} failed the check: {report.first_failure} (see "
                                 f"`jaxverify check {path}`; --trust-certificate uses it anyway)")
    return LoadedCertificate(cert, net, report, weights_path, loop)


def check_record(report) -> dict:
    """What a command's output records about the certificate check (None: trusted)."""
    return {"trusted_without_check": True} if report is None else {
        "trusted_without_check": False, **report.to_json_dict()}


CONFIG_HELP = "TOML file of settings, keys named as the flags (delta_rho = 0.1); flags override"


def read_config(path: str) -> dict:
    """The TOML file of ``--config`` as ``{flag name with _: value}`` (``-`` and ``_`` spell the
    same key)."""
    import tomllib

    try:
        with open(path, "rb") as f:
            raw = tomllib.load(f)
    except OSError as exc:
        raise CLIError("--config", f"cannot read {path}: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CLIError("--config", f"expected a TOML file, got {path}: {exc}") from None
    config = {}
    for key, value in raw.items():
        name = key.replace("-", "_")
        if name in config:
            raise CLIError("--config", f"expected each key once in {path}, got {name} twice "
                                       f"(- and _ spell the same key)")
        config[name] = value
    return config


def _config_scalar(action, value, where: str):
    if isinstance(value, (list, dict, bool)):
        raise CLIError(where, f"expected one value, got {value!r}")
    number = isinstance(value, (int, float))
    if action.type in (int, float) and number and not (action.type is int
                                                       and isinstance(value, float)):
        value = action.type(value)
    elif action.type is not None:
        try:
            value = action.type(str(value))
        except (TypeError, ValueError):
            raise CLIError(where, f"expected a value of type {action.type.__name__}, got "
                                  f"{value!r}") from None
    elif number:
        value = str(value)
    if action.choices is not None and value not in action.choices:
        raise CLIError(where, f"expected one of {list(action.choices)}, got {value!r}")
    return value


def apply_config(parser, path: str) -> None:
    """Make the settings of the TOML file ``path`` the defaults of ``parser`` (a subcommand's),
    so that flags given on the command line override them; every key must name one of its
    flags, and each value is parsed as that flag's (type, choices, true/false for switches,
    a list for repeatable flags, which the command line's then extend)."""
    actions = {a.dest: a for a in parser._actions if a.option_strings and a.dest != "help"}
    config = read_config(path)
    unknown = sorted(set(config) - set(actions) | ({"config"} & set(config)))
    if unknown:
        raise CLIError("--config", f"unknown keys {unknown} in {path}; expected keys named as "
                                   f"the flags of this command, e.g. {sorted(actions)[:4]}")
    defaults = {}
    for name, value in config.items():
        action, where = actions[name], f"--config {path}: {name}"
        if action.nargs == 0:  # a switch (store_true)
            if not isinstance(value, bool):
                raise CLIError(where, f"expected true or false, got {value!r}")
            defaults[name] = value if action.const is True else not value
        elif isinstance(action, argparse._AppendAction):
            defaults[name] = [_config_scalar(action, v, where)
                              for v in (value if isinstance(value, list) else [value])]
        else:
            defaults[name] = _config_scalar(action, value, where)
    for name in defaults:
        actions[name].required = False  # given by the file
    parser.set_defaults(**defaults)
