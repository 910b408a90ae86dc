"""System files: a user's own plant as TOML, or a ``module:function`` returning the loop.

A system file gives the plant of (sys) with its scalar nonlinearity from the table of
:mod:`jaxverify.nonlinearities`, the range where the nonlinearity's facts (and so the IQCs)
hold, the IQCs to use and the sampling period::

    name = "pendulum"
    Ts = 0.01                      # sampling period [s]
    [plant]
    time = "discrete"              # or "continuous", with discretisation = "euler" | "zoh"
    A = [[1.0, 0.01], [0.196, 0.9866666666666667]]   # x(k+1) = A x + B u + F omega
    B = [[0.0], [0.26666666666666666]]
    F = [[0.0], [-0.196]]
    C = [[1.0, 0.0]]               # nu = C x (D, the feedthrough of u into nu, must be zero)
    [nonlinearity]
    kind = "x_minus_sin_x"         # a row of NONLINEARITIES, with its parameters beside it
    [region]
    nu_range = [-0.73, 0.73]       # where the facts hold; must contain 0 inside
    [iqc]
    use = ["off_by_one"]           # from systems.IQC_NAMES, their parameters from the facts
    [[iqc.filter]]                 # optional: a filter of your own (A, B, F, C, D, G of (fil)
    name = "my_iqc"                # and its multiplier M); the certificate then says that it
    A = [[0.5]]                    # relies on it unchecked (sound = False)
    ...

The certificates record where their loop came from (:class:`~jaxverify.systems.SystemRecord`:
the file's text and its SHA-256, or the function's reference), and :func:`loop_from_record`
rebuilds it from that record alone. A Python function is imported on rebuild only when the user
names it again (``allow``), or when it is one of :data:`TRUSTED_FUNCTIONS`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import math
import tomllib
from pathlib import Path

import jax
import numpy as np

from jaxverify._pytree import as_array
from jaxverify.errors import CertificateFormatError, JaxVerifyError, SettingError
from jaxverify.nonlinearities import NONLINEARITIES, Nonlinearity
from jaxverify.systems import (
    IQC_NAMES, IQCFilter, Loop, Plant, SystemRecord, augment, combine_iqcs, iqc_for,
)

SYSTEMS_DIR = Path(__file__).parent / "data"
"""Where the system files shipped with the package live (``<name>.toml``)."""
BUILTIN_SYSTEMS = ("pendulum",)
"""The system files shipped with the package, by name (``--system pendulum``)."""
TRUSTED_FUNCTIONS = ("jaxverify.systems:pendulum",)
"""Functions that a certificate's record may name and that are imported without asking."""
_KEYS = {"": {"name", "description", "source", "Ts", "plant", "nonlinearity", "region", "iqc"},
         "plant": {"time", "discretisation", "A", "B", "F", "C", "D"},
         "region": {"nu_range"}, "iqc": {"use", "filter"},
         "iqc.filter": {"name", "A", "B", "F", "C", "D", "G", "M"}}


@dataclasses.dataclass(frozen=True)
class SystemFile:
    """A parsed system file: its plant (discrete time), IQCs and sampling period.

    ``loop(profile, with_sector)`` builds the augmented loop, recording the file's text, at the
    precision of the call: a file loaded outside ``jax.enable_x64`` holds float32 matrices,
    and its loop built inside gets the file's float64 values, parsed again from the text.
    """

    name: str
    text: str
    plant: Plant
    iqcs: tuple[str, ...]
    Ts: float
    filters: tuple[IQCFilter, ...] = ()
    description: str = ""
    source: str = ""

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()

    def loop(self, profile: str = "sound", with_sector: bool = False) -> Loop:
        if np.asarray(self.plant.A_Gamma).dtype != jax.dtypes.canonicalize_dtype(np.float64):
            return parse_system(self.text, f"system file {self.name}").loop(profile, with_sector)
        names = self.iqcs + (("sector",) if with_sector and "sector" not in self.iqcs else ())
        filters = ((iqc_for(self.plant, names, profile),) if names else ()) + self.filters
        if not filters:
            raise SettingError("expected at least one IQC: [iqc] use or [[iqc.filter]]")
        record = SystemRecord("file", self.name, text=self.text)
        return augment(self.plant, filters[0] if len(filters) == 1 else combine_iqcs(*filters),
                       record)


@dataclasses.dataclass(frozen=True)
class SystemFunction:
    """``module:function`` returning a :class:`~jaxverify.systems.Loop`; called with the
    keywords it accepts among ``profile``, ``with_sector`` and the record's ``kwargs``."""

    ref: str

    def loop(self, profile: str = "sound", with_sector: bool = False, **kwargs) -> Loop:
        module, _, attr = self.ref.partition(":")
        try:
            fn = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise SettingError(f"expected module:function naming a function, got {self.ref!r}: "
                               f"{exc}") from None
        given = {"profile": profile, "with_sector": with_sector, **kwargs}
        try:
            params = inspect.signature(fn).parameters
            loop = fn(**{k: v for k, v in given.items() if k in params})
        except (TypeError, ValueError) as exc:
            raise SettingError(f"expected {self.ref} to return a jaxverify Loop when called with "
                               f"keywords among {sorted(given)}, got {type(exc).__name__}: "
                               f"{exc}") from None
        if not isinstance(loop, Loop):
            raise SettingError(f"expected {self.ref} to return a jaxverify Loop, got "
                               f"{type(loop).__name__}")
        if loop.system is None:
            loop = dataclasses.replace(loop, system=SystemRecord("function", self.ref,
                                                                 ref=self.ref))
        return loop


def _matrix(doc: dict, key: str, where: str, rows: int | None, cols: int | None,
            required: bool = True, table: str = "[plant]") -> np.ndarray | None:
    if key not in doc:
        if required:
            raise SettingError(f"{where}: expected {table} {key}, a matrix (list of rows)")
        return None
    value = doc[key]
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [[value]]
    ok = isinstance(value, list) and value and all(isinstance(r, list) and r for r in value)
    ok = ok and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                    for r in value for x in r)
    if not ok or len({len(r) for r in value}) != 1:
        raise SettingError(f"{where}: expected {table} {key} a matrix of numbers written as a list "
                           f"of equal-length rows, e.g. [[0.0], [1.0]] for a column, got "
                           f"{value!r}")
    mat = np.asarray(value, np.float64)
    if not np.all(np.isfinite(mat)):
        raise SettingError(f"{where}: expected finite entries in {table} {key}, got {value!r}")
    want = (rows if rows is not None else mat.shape[0], cols if cols is not None else mat.shape[1])
    if mat.shape != want:
        raise SettingError(f"{where}: expected {table} {key} of shape {want[0]} x {want[1]}, got "
                           f"{mat.shape[0]} x {mat.shape[1]}")
    return mat


def _discretise(A, B, F, Ts: float, method: str, where: str):
    if method == "euler":  # x(k+1) = x + Ts (A x + B u + F omega)
        return np.eye(A.shape[0]) + Ts * A, Ts * B, Ts * F
    if method == "zoh":  # u and omega held over the period
        import scipy.linalg

        n, k = A.shape[0], B.shape[1] + F.shape[1]
        big = np.zeros((n + k, n + k))
        big[:n, :n], big[:n, n:] = A, np.hstack([B, F])
        E = scipy.linalg.expm(Ts * big)
        return E[:n, :n], E[:n, n:n + B.shape[1]], E[:n, n + B.shape[1]:]
    raise SettingError(f"{where}: expected [plant] discretisation \"euler\" or \"zoh\", got "
                       f"{method!r}")


def _check_keys(doc: dict, table: str, where: str) -> None:
    unknown = sorted(set(doc) - _KEYS[table])
    if unknown:
        name = f"[{table}]" if table else "the top level"
        raise SettingError(f"{where}: unknown keys {unknown} in {name}; expected keys among "
                           f"{sorted(_KEYS[table])}")


def _filter(doc, where: str) -> IQCFilter:
    """One ``[[iqc.filter]]``: (fil) for scalar ``nu``, ``omega`` and its multiplier ``M``."""
    if not isinstance(doc, dict):
        raise SettingError(f"{where}: expected [[iqc.filter]] tables, got {doc!r}")
    _check_keys(doc, "iqc.filter", where)
    name = doc.get("name")
    if not isinstance(name, str) or name in IQC_NAMES:
        raise SettingError(f"{where}: expected [[iqc.filter]] name, a string other than "
                           f"{list(IQC_NAMES)} (those are built from the facts: list them in "
                           f"[iqc] use), got {name!r}")
    table = f"[[iqc.filter]] {name!r}"
    A = _matrix(doc, "A", where, None, None, table=table)
    psi = A.shape[0]
    C = _matrix(doc, "C", where, None, psi, table=table)
    kappa = C.shape[0]
    mats = {"A": A, "C": C, "M": _matrix(doc, "M", where, kappa, kappa, table=table)}
    for key, shape in (("B", (psi, 1)), ("F", (psi, 1)), ("D", (kappa, 1)), ("G", (kappa, 1))):
        mats[key] = _matrix(doc, key, where, *shape, table=table)
    try:
        return IQCFilter(**{f"{k}_Phi": as_array(mats[k]) for k in "ABFCDG"},
                         M_Theta=as_array(mats["M"]), blocks=(kappa,), names=(name,))
    except JaxVerifyError as exc:
        raise SettingError(f"{where}: {table}: {exc}") from None


def _nonlinearity(doc: dict, where: str) -> Nonlinearity:
    kind = doc.get("kind")
    if kind not in NONLINEARITIES:
        raise SettingError(f"{where}: expected [nonlinearity] kind among {sorted(NONLINEARITIES)} "
                           f"(the table of jaxverify.nonlinearities), got {kind!r}")
    params = {k: v for k, v in doc.items() if k != "kind"}
    bad = [k for k, v in params.items()
           if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v)]
    if bad:
        raise SettingError(f"{where}: expected numbers for the parameters {bad} of {kind}")
    try:
        return Nonlinearity(kind, tuple(params.items()))
    except SettingError as exc:
        raise SettingError(f"{where}: [nonlinearity] {exc}") from None


def parse_system(text: str, where: str = "system file") -> SystemFile:
    """A :class:`SystemFile` from its TOML text (module docstring); ``where`` names it in
    messages.

    Raises:
        SettingError: Not TOML, an unknown key, a missing or malformed matrix, wrong matrix
            sizes, a nonlinearity not in the table, a region without the origin inside, an IQC
            that is unknown or does not fit the nonlinearity.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingError(f"{where}: expected TOML, got a syntax error: {exc}") from None
    _check_keys(doc, "", where)
    tables = {t: doc.get(t, {}) for t in ("plant", "nonlinearity", "region", "iqc")}
    for t, value in tables.items():
        if not isinstance(value, dict):
            raise SettingError(f"{where}: expected a table [{t}], got {value!r}")
        if t != "nonlinearity":
            _check_keys(value, t, where)
    Ts = doc.get("Ts")
    if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not 0 < Ts < math.inf:
        raise SettingError(f"{where}: expected Ts, the sampling period, a number > 0, got {Ts!r}")
    p = tables["plant"]
    A = _matrix(p, "A", where, None, None)
    n = A.shape[0]
    if A.shape[1] != n:
        raise SettingError(f"{where}: expected [plant] A square, got {A.shape[0]} x {A.shape[1]}")
    B = _matrix(p, "B", where, n, None)
    F = _matrix(p, "F", where, n, 1)
    C = _matrix(p, "C", where, 1, n)
    D = _matrix(p, "D", where, 1, B.shape[1], required=False)
    if D is not None and np.any(D != 0):
        raise SettingError(f"{where}: expected [plant] D = 0: the range LMIs bound nu = C x on the "
                           f"ellipsoid, so u may not feed nu directly; got D = {D.tolist()}")
    time = p.get("time", "discrete")
    if time == "continuous":
        A, B, F = _discretise(A, B, F, float(Ts), p.get("discretisation", "euler"), where)
    elif time != "discrete" or "discretisation" in p:
        raise SettingError(f"{where}: expected [plant] time \"discrete\" or \"continuous\" (with "
                           f"discretisation), got time = {time!r}")
    nu_range = tables["region"].get("nu_range")
    if (not isinstance(nu_range, list) or len(nu_range) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in nu_range)):
        raise SettingError(f"{where}: expected [region] nu_range = [LO, HI], the range of nu = C x "
                           f"where the nonlinearity's facts are used, got {nu_range!r}")
    lo, hi = (float(v) for v in nu_range)
    if not lo < 0 < hi:
        raise SettingError(f"{where}: expected [region] nu_range to contain the origin inside "
                           f"(LO < 0 < HI), got [{lo:g}, {hi:g}]")
    theta = _nonlinearity(tables["nonlinearity"], where)
    iqcs = tables["iqc"].get("use", ["off_by_one"])
    if not isinstance(iqcs, list) or not all(isinstance(v, str) for v in iqcs):
        raise SettingError(f"{where}: expected [iqc] use a list of names from {IQC_NAMES}, got "
                           f"{iqcs!r}")
    filters = tables["iqc"].get("filter", [])
    filters = tuple(_filter(f, where) for f in (filters if isinstance(filters, list) else [filters]))
    zero = as_array(np.zeros((1, 1)))
    try:
        # |nu| <= min(-LO, HI): the symmetric range inside the given one, which the LMIs need
        plant = Plant(A_Gamma=as_array(A), B_Gamma=as_array(B), F_Gamma=as_array(F),
                      C_Gamma=as_array(C), D_Gamma=as_array(np.zeros((1, B.shape[1]))),
                      G_Gamma=zero,
                      theta=theta, nu_bound=min(-lo, hi))
        spec = SystemFile(str(doc.get("name", "system")), text, plant, tuple(iqcs), float(Ts),
                          filters, str(doc.get("description", "")), str(doc.get("source", "")))
        spec.loop()  # the IQCs fit the nonlinearity and the range
    except JaxVerifyError as exc:
        raise SettingError(f"{where}: {exc}") from None
    return spec


def load_system(spec: str) -> SystemFile | SystemFunction:
    """A system by name (:data:`BUILTIN_SYSTEMS`), by path to a TOML file, or as
    ``module:function``.

    Raises:
        SettingError: The file cannot be read or parsed; the name is none of these.
    """
    if spec in BUILTIN_SYSTEMS:
        path = SYSTEMS_DIR / f"{spec}.toml"
    elif ":" in spec and not Path(spec).exists():
        return SystemFunction(spec)
    else:
        path = Path(spec)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SettingError(f"expected a system: one of {list(BUILTIN_SYSTEMS)}, a TOML file or "
                           f"module:function, got {spec!r} ({exc})") from None
    return parse_system(text, where=f"system file {path}")


def loop_from_record(record: dict, profile: str = "sound", with_sector: bool = False,
                     allow: SystemFile | SystemFunction | None = None) -> Loop:
    """Rebuild the loop a certificate recorded (:meth:`SystemRecord.to_dict`).

    ``allow``: the system the user named; it must be the recorded one, and it is what allows a
    function outside :data:`TRUSTED_FUNCTIONS` to be imported.

    Raises:
        CertificateFormatError: A malformed record, a text that does not match its SHA-256, a
            function not allowed, or ``allow`` naming another system.
    """
    kind = record.get("kind") if isinstance(record, dict) else None
    if kind == "file":
        text = record.get("toml")
        if not isinstance(text, str) or hashlib.sha256(text.encode()).hexdigest() != \
                record.get("sha256"):
            raise CertificateFormatError("expected the certificate's settings['system']['toml'] "
                                         "to match its sha256; the system record was altered")
        if isinstance(allow, SystemFunction) or (allow is not None and allow.text != text):
            raise CertificateFormatError(
                f"the certificate was computed for the system file {record.get('name')!r} (sha256 "
                f"{record['sha256'][:12]}), not for the --system given")
        try:
            return parse_system(text, "the certificate's system").loop(profile, with_sector)
        except SettingError as exc:
            raise CertificateFormatError(str(exc)) from None
    if kind == "function":
        ref, kwargs = record.get("ref"), record.get("kwargs") or {}
        if not isinstance(ref, str) or not isinstance(kwargs, dict):
            raise CertificateFormatError(f"expected settings['system'] with a ref and kwargs, got "
                                         f"{record!r}")
        if isinstance(allow, SystemFile) or (allow is not None and allow.ref != ref):
            raise CertificateFormatError(f"the certificate was computed for the function {ref}, "
                                         f"not for the --system given")
        if ref not in TRUSTED_FUNCTIONS and allow is None:
            raise CertificateFormatError(
                f"the certificate's loop comes from the Python function {ref}; name it to allow "
                f"importing it: --system {ref} (loop_from_settings(..., system=load_system(ref)))")
        try:
            return SystemFunction(ref).loop(profile, with_sector, **kwargs)
        except (SettingError, TypeError) as exc:
            raise CertificateFormatError(f"cannot rebuild the loop from {ref}: {exc}") from None
    raise CertificateFormatError(f"expected settings['system'] of kind 'file' or 'function', got "
                                 f"{record!r}")
