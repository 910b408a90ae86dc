"""Results of a certificate search: the certified ellipsoid and the certificate.

A :class:`Certificate` is what every scheme (time-, event-, self-triggered) returns. It is plain
data (NumPy arrays, floats, strings) and round-trips through JSON with
:meth:`Certificate.to_json_dict` / :meth:`Certificate.from_json_dict`. Its status and margins
follow :mod:`jaxverify.sdp.result` (``lmi_max_eig`` negative is good, ``variable_margins``
positive is good).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from jaxverify.errors import CertificateFormatError, JaxVerifyError, SettingError, ShapeError
from jaxverify.sdp.result import Status

FORMAT_VERSION = 1
"""Version of the JSON layout written by :meth:`Certificate.to_json_dict`."""

SYMMETRY_RTOL = 1e-8
"""Relative asymmetry ``max|P1 - P1^T| / max|P1|`` above which an ellipsoid matrix is rejected."""


def _as_float_array(value: Any, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CertificateFormatError(f"expected {what} to be numeric, got {value!r}") from exc
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Ellipsoid:
    """The ellipsoid ``{x : x^T P1 x <= 1}`` (an inner approximation of the RoA).

    Attributes:
        P1: Symmetric positive-definite ``(n, n)`` matrix (stored symmetrised, float64).
    """

    P1: np.ndarray

    def __post_init__(self) -> None:
        p1 = np.asarray(self.P1, dtype=np.float64)
        if p1.ndim != 2 or p1.shape[0] != p1.shape[1] or p1.shape[0] == 0:
            raise ShapeError(f"expected P1 of shape (n, n) with n >= 1, got {p1.shape}")
        if not np.all(np.isfinite(p1)):
            raise SettingError("expected a finite P1, got non-finite entries")
        scale = max(float(np.max(np.abs(p1))), 1e-300)
        asym = float(np.max(np.abs(p1 - p1.T)))
        if asym > SYMMETRY_RTOL * scale:
            raise SettingError(f"expected a symmetric P1, got max|P1 - P1^T| = {asym:.3g}")
        p1 = 0.5 * (p1 + p1.T)
        min_eig = float(np.linalg.eigvalsh(p1)[0])
        if min_eig <= 0.0:
            raise SettingError(
                f"expected a positive-definite P1, got smallest eigenvalue {min_eig:.3g}"
            )
        p1.setflags(write=False)
        object.__setattr__(self, "P1", p1)

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.P1.shape[0])

    @property
    def volume(self) -> float:
        """Volume ``V_n / sqrt(det P1)`` with ``V_n = pi^(n/2) / Gamma(n/2 + 1)``."""
        _, logdet = np.linalg.slogdet(self.P1)
        log_unit_ball = 0.5 * self.n * math.log(math.pi) - math.lgamma(0.5 * self.n + 1.0)
        return math.exp(log_unit_ball - 0.5 * float(logdet))

    @property
    def area(self) -> float:
        """Area ``pi / sqrt(det P1)``, for ``n = 2`` only.

        Raises:
            ShapeError: If ``n != 2`` (use :attr:`volume`).
        """
        if self.n != 2:
            raise ShapeError(f"area is defined for n = 2, got n = {self.n}; use volume")
        return self.volume

    def contains(self, x: Any, tol: float = 0.0) -> np.ndarray:
        """Whether points lie in the ellipsoid, ``x^T P1 x <= 1 + tol``.

        Args:
            x: Points of shape ``(..., n)``.
            tol: Non-negative slack on the level 1.

        Returns:
            Boolean array of shape ``x.shape[:-1]``.
        """
        pts = np.asarray(x, dtype=np.float64)
        if pts.ndim == 0 or pts.shape[-1] != self.n:
            raise ShapeError(f"expected x of shape (..., {self.n}), got {pts.shape}")
        level = np.einsum("...i,ij,...j->...", pts, self.P1, pts)
        return level <= 1.0 + tol

    @classmethod
    def from_P(cls, P: Any, n: int) -> Ellipsoid:
        """Ellipsoid from the upper-left ``n x n`` block ``P1`` of a Lyapunov matrix ``P``."""
        mat = np.asarray(P, dtype=np.float64)
        if mat.ndim != 2 or mat.shape[0] < n or mat.shape[1] < n:
            raise ShapeError(f"expected P of shape (N, N) with N >= {n}, got {mat.shape}")
        return cls(mat[:n, :n])


def _jsonable(value: Any, where: str) -> Any:
    """Converts NumPy / JAX / tuple / enum values to JSON types, recursively."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, enum.Enum):
        return _jsonable(value.value, where)
    if isinstance(value, (int, float)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "shape") and hasattr(value, "dtype"):
        return np.asarray(value).tolist()
    raise SettingError(f"expected a JSON-able value at {where}, got {type(value).__name__}")


_REQUIRED_KEYS = (
    "format_version", "scheme", "profile", "status", "verified", "sound", "unsound_reasons",
    "trace_P1", "area", "volume", "P", "P1", "Xi1", "Xi2", "variables", "lmi_max_eig",
    "variable_margins", "ellipsoid", "objective", "solver", "timings", "settings", "message",
)


@dataclasses.dataclass(frozen=True, eq=False)
class Certificate:
    """The outcome of one certificate search.

    ``verified`` and ``sound`` may be omitted: ``verified`` is derived from ``status`` and
    ``sound`` from ``unsound_reasons`` (sound iff there is no reason); if given, they must agree.

    In :meth:`to_json_dict`, ``P`` is ``variables["P"]`` and ``P1`` its upper-left ``n x n``
    block with ``n = settings["n"]``; when either is absent, ``P1`` is the ellipsoid's matrix
    (or ``None``).

    Attributes:
        scheme: Certificate kind, e.g. ``"event_triggered"``.
        profile: ``"sound"`` or ``"paper"``.
        status: Outcome, a :class:`Status`.
        unsound_reasons: Why the result does not constitute a proof (empty when sound).
        variables: Decision variables by name (NumPy float64).
        lmi_max_eig: Signed LMI margins, negative is good (see the module docstring).
        variable_margins: Variable-constraint margins, positive is good.
        ellipsoid: The certified ellipsoid, or ``None``.
        solver: ``{"name", "status", "iterations", ...}``.
        timings: ``{"build_s", "solve_s", "check_s"}`` in seconds.
        settings: JSON-able settings used (should contain ``"n"``, the state dimension).
        objective: Objective value at the returned point, or ``None``.
        message: Human-readable explanation of a non-verified status (may be empty).
        verified: True iff ``status`` is :attr:`Status.VERIFIED`.
        sound: True iff ``unsound_reasons`` is empty.
        claim: What the certificate claims, in words, and every bound its proof relies on
            (:func:`~jaxverify.certificates.problem.claim_of`); empty without a verified
            certificate and in files written before the field existed.
    """

    scheme: str
    profile: str
    status: Status
    unsound_reasons: tuple[str, ...] = ()
    variables: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)
    lmi_max_eig: Mapping[str, float] = dataclasses.field(default_factory=dict)
    variable_margins: Mapping[str, float] = dataclasses.field(default_factory=dict)
    ellipsoid: Ellipsoid | None = None
    solver: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    timings: Mapping[str, float] = dataclasses.field(default_factory=dict)
    settings: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    objective: float | None = None
    message: str = ""
    verified: bool | None = None
    sound: bool | None = None
    claim: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            status = Status(self.status)
        except ValueError as exc:
            allowed = ", ".join(s.value for s in Status)
            raise SettingError(f"expected status in ({allowed}), got {self.status!r}") from exc
        reasons = tuple(str(r) for r in self.unsound_reasons)
        verified = status is Status.VERIFIED
        sound = not reasons
        if self.verified is not None and bool(self.verified) != verified:
            raise SettingError(f"verified={self.verified} contradicts status {status.value!r}")
        if self.sound is not None and bool(self.sound) != sound:
            raise SettingError(f"sound={self.sound} contradicts unsound_reasons {reasons!r}")
        variables = {k: np.asarray(v, dtype=np.float64) for k, v in self.variables.items()}
        fields = {
            "status": status, "unsound_reasons": reasons, "verified": verified, "sound": sound,
            "variables": variables,
            "lmi_max_eig": {k: float(v) for k, v in self.lmi_max_eig.items()},
            "variable_margins": {k: float(v) for k, v in self.variable_margins.items()},
            "solver": dict(self.solver), "timings": dict(self.timings),
            "settings": dict(self.settings), "claim": dict(self.claim),
            "objective": None if self.objective is None else float(self.objective),
        }
        for name, value in fields.items():
            object.__setattr__(self, name, value)

    @classmethod
    def from_solve(
        cls,
        result: Any,
        *,
        scheme: str,
        profile: str,
        settings: Mapping[str, Any],
        unsound_reasons: tuple[str, ...] = (),
        ellipsoid: Ellipsoid | None = None,
        claim: Mapping[str, Any] | None = None,
    ) -> Certificate:
        """Builds a certificate from a :class:`~jaxverify.sdp.solve.SolveResult`.

        When ``ellipsoid`` is None, the result is verified, and ``P`` and ``settings["n"]``
        exist, the ellipsoid is ``{x : x^T P1 x <= 1}`` with ``P1`` the upper-left block of P.
        With the solver's duals (and not a back-off's feasibility point),
        ``solver["dual_trace"]`` holds ``trace`` of each LMI's multiplier: how fast the
        objective would fall were that LMI relaxed by ``t I`` (:func:`binding_constraints`).
        """
        if ellipsoid is None and result.status is Status.VERIFIED:
            if "P" in result.variables and "n" in settings:
                ellipsoid = Ellipsoid.from_P(result.variables["P"], int(settings["n"]))
        message = result.message if not result.hint else f"{result.message} Hint: {result.hint}"
        solver = dict(result.solver)
        if result.duals and "backoff" not in solver:  # a back-off's duals are a feasibility's
            solver["dual_trace"] = {name: float(np.trace(X)) for name, X in result.duals.items()}
        return cls(
            scheme=scheme, profile=profile, status=result.status,
            unsound_reasons=tuple(unsound_reasons), variables=result.variables,
            lmi_max_eig=result.lmi_max_eig, variable_margins=result.variable_margins,
            ellipsoid=ellipsoid, solver=solver, timings=result.timings,
            settings=settings, objective=result.objective, message=message,
            claim={} if claim is None or result.status is not Status.VERIFIED else claim,
        )

    @property
    def P1(self) -> np.ndarray | None:
        """Upper-left ``n x n`` block of ``P`` (``n = settings["n"]``), else the ellipsoid's."""
        if "P" in self.variables and "n" in self.settings:
            n = int(self.settings["n"])
            return self.variables["P"][:n, :n]
        return None if self.ellipsoid is None else self.ellipsoid.P1

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-able dict; every array becomes nested lists, absent items become ``None``."""
        p1 = self.P1
        ell = self.ellipsoid
        area = ell.area if ell is not None and ell.n == 2 else None

        def get(name: str) -> Any:
            value = self.variables.get(name)
            return None if value is None else value.tolist()

        doc = {
            "format_version": FORMAT_VERSION,
            "scheme": self.scheme,
            "profile": self.profile,
            "status": self.status.value,
            "verified": self.verified,
            "sound": self.sound,
            "unsound_reasons": list(self.unsound_reasons),
            "trace_P1": None if p1 is None else float(np.trace(p1)),
            "area": area,
            "volume": None if ell is None else ell.volume,
            "P": get("P"),
            "P1": None if p1 is None else p1.tolist(),
            "Xi1": get("Xi1"),
            "Xi2": get("Xi2"),
            "variables": {k: v.tolist() for k, v in self.variables.items()},
            "lmi_max_eig": dict(self.lmi_max_eig),
            "variable_margins": dict(self.variable_margins),
            "ellipsoid": None if ell is None else {"P1": ell.P1.tolist()},
            "objective": self.objective,
            "solver": self.solver,
            "timings": self.timings,
            "settings": self.settings,
            "claim": self.claim,
            "message": self.message,
        }
        return _jsonable(doc, "certificate")

    @classmethod
    def from_json_dict(cls, doc: Mapping[str, Any]) -> Certificate:
        """Rebuilds a certificate written by :meth:`to_json_dict`.

        Raises:
            CertificateFormatError: On another ``format_version``, a missing key, or
                inconsistent fields (e.g. ``verified`` contradicting ``status``).
        """
        if not isinstance(doc, Mapping):
            raise CertificateFormatError(f"expected a JSON object, got {type(doc).__name__}")
        version = doc.get("format_version")
        if version != FORMAT_VERSION:
            raise CertificateFormatError(
                f"expected certificate format_version {FORMAT_VERSION}, got {version!r}"
            )
        missing = [k for k in _REQUIRED_KEYS if k not in doc]
        if missing:
            raise CertificateFormatError(f"certificate JSON lacks required keys {missing}")
        ell_doc = doc["ellipsoid"]
        try:
            ellipsoid = None
            if ell_doc is not None:
                ellipsoid = Ellipsoid(_as_float_array(ell_doc["P1"], "ellipsoid.P1"))
            variables = {
                str(k): _as_float_array(v, f"variables.{k}") for k, v in doc["variables"].items()
            }
            return cls(
                scheme=str(doc["scheme"]), profile=str(doc["profile"]), status=doc["status"],
                unsound_reasons=tuple(doc["unsound_reasons"]), variables=variables,
                lmi_max_eig=doc["lmi_max_eig"], variable_margins=doc["variable_margins"],
                ellipsoid=ellipsoid, solver=doc["solver"], timings=doc["timings"],
                settings=doc["settings"], objective=doc["objective"], message=doc["message"],
                verified=doc["verified"], sound=doc["sound"], claim=doc.get("claim") or {},
            )
        except CertificateFormatError:
            raise
        except (JaxVerifyError, KeyError, TypeError, AttributeError, ValueError) as exc:
            raise CertificateFormatError(f"malformed certificate JSON: {exc}") from exc


def certificate_summary(cert: Certificate) -> dict[str, Any]:
    """The row printed by the CLI: status, verified, sound, trace P1, area, timings."""
    p1 = cert.P1
    ell = cert.ellipsoid
    return {
        "status": cert.status.value, "verified": cert.verified, "sound": cert.sound,
        "trace_P1": None if p1 is None or not cert.verified else float(np.trace(p1)),
        "area": None if ell is None else ell.volume,
        "build_s": cert.timings.get("build_s"), "solve_s": cert.timings.get("solve_s"),
        "check_s": cert.timings.get("check_s"), "iterations": cert.solver.get("iterations"),
    }


BINDING_SHARE = 0.01
""":func:`binding_constraints` names the families of LMIs with at least this share."""


def lmi_group(name: str) -> str:
    """The family of an LMI's name: ``region_12`` -> ``region``, ``ma1_i2[vartheta=5]`` ->
    ``ma1[vartheta=5]``, ``range_2[step=3]`` -> ``range``, ``gs_upper[0]`` (input channel 0)
    -> ``gs_upper``."""
    name = re.sub(r"\[(step=)?\d+\]", "", name)
    return re.sub(r"_i?\d+(?=\[|$)", "", name)


def binding_constraints(cert: Certificate, min_share: float = BINDING_SHARE
                        ) -> list[tuple[str, float]]:
    """The LMI families that limit ``cert``'s objective, largest first, each with its share of
    ``sum_i trace(Lambda_i)`` (``solver["dual_trace"]``). By complementary slackness a family
    with a share holds with equality at the solution. ``trace(Lambda_i)`` is the objective's
    rate of decrease were LMI ``i`` relaxed by ``t I`` (with ``logdet``, at the last tangent
    ``trace(P_1^-1 P_1)``, that of ``log det P_1``), in that LMI's own scaling: the shares say
    which constraints bind, and only roughly by how much. Families under ``min_share`` are left
    out. Empty for a certificate that is not verified, and without duals (a solver that gave
    none, a back-off's point, a file written before the field existed, or a ``dual_trace``
    that is not a mapping of names to finite numbers)."""
    traces = cert.solver.get("dual_trace")
    if not cert.verified or not isinstance(traces, Mapping):
        return []
    try:
        values = {str(name): float(value) for name, value in traces.items()}
    except (TypeError, ValueError):
        return []
    if not all(math.isfinite(v) for v in values.values()):
        return []
    groups: dict[str, float] = {}
    for name, value in values.items():
        group = lmi_group(name)
        groups[group] = groups.get(group, 0.0) + max(0.0, value)
    total = sum(groups.values())
    if not total > 0:
        return []
    return sorted(((g, v / total) for g, v in groups.items() if v / total >= min_share),
                  key=lambda item: -item[1])


def binding_text(cert: Certificate) -> str | None:
    """:func:`binding_constraints` as a phrase (``ma1[vartheta=5] 35 %, region 26 %``), or
    None without duals."""
    rows = binding_constraints(cert)
    return ", ".join(f"{g} {100 * share:.0f} %" for g, share in rows) if rows else None
