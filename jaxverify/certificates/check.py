"""The checker: a certificate is believed only after it is rebuilt and re-checked (DESIGN item
14). :func:`check_certificate` rebuilds the problem from the certificate's recorded settings
and the network it is given, evaluates every LMI and sign constraint at the recorded
variables in float64 (the same check as after a solve), recomputes the derived fields (P1,
ellipsoid, area, trace, the LMI margins, sound and the reasons, the claim with the bounds it
relies on) and compares the network with the recorded content hash. It is a library function, fast next to a solve, so that ``validate``,
``simulate --certificate``, ``jaxverify check`` and a training loop all use the same one.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from jaxverify.certificates.result import Certificate, Ellipsoid
from jaxverify.certificates.schemes import BUILD, loop_from_settings, scheme_of
from jaxverify.errors import JaxVerifyError
from jaxverify.network import network_sha256
from jaxverify.sdp.solve import SolverOptions, check_point

DERIVED_RTOL = 1e-12
"""Relative difference allowed between a recorded derived matrix or number (P1, the ellipsoid,
trace, area) and its recomputation from the variables (JSON round-trips floats exactly)."""
MARGIN_ATOL = 1e-9
"""Absolute difference allowed between a recorded LMI margin and its recomputation, on top of
:data:`MARGIN_RTOL` times its size (eigenvalue round-off)."""
MARGIN_RTOL = 1e-9
SYMMETRY_RTOL = 1e-12
"""A symmetric variable as recorded must be symmetric to this relative accuracy (the solver
writes exactly symmetric matrices; an edited entry is not)."""
_SETTINGS = {
    "periodic": ("delta_rho", "delta_sigma"),
    "etc": ("delta_rho", "delta_sigma", "vartheta_min", "vartheta_max", "eps1", "eps2", "mu", "g",
            "xi_ratio"),
    "stc": ("delta_rho", "delta_sigma", "eps1", "eps2", "s_max", "xi_ratio"),
}
"""The recorded settings each scheme's problem is rebuilt from (besides profile, objective and
saturation mode)."""


@dataclasses.dataclass(frozen=True)
class CheckReport:
    """Outcome of :func:`check_certificate`.

    Attributes:
        ok: True iff nothing failed: the certificate may be believed.
        failures: One line per failed item, the most basic first (status, network, settings,
            variables, LMIs, derived fields).
        lmi_max_eig: The recomputed signed LMI margins (negative is good), when the problem
            could be rebuilt.
        seconds: Time the check took.
    """

    ok: bool
    failures: tuple[str, ...]
    lmi_max_eig: dict[str, float]
    seconds: float

    @property
    def first_failure(self) -> str:
        """The first failed item, or "" when the check passed."""
        return self.failures[0] if self.failures else ""

    def to_json_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "failures": list(self.failures),
                "lmi_max_eig": dict(self.lmi_max_eig), "seconds": self.seconds}


def _jsonable(value):
    """``value`` as it reads back from JSON (tuples become lists, floats stay exact)."""
    return json.loads(json.dumps(value))


def _close(a, b, rtol: float = DERIVED_RTOL) -> bool:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= rtol * max(1.0, np.abs(b).max(
        initial=0.0))))


def _network_failures(cert: Certificate, net) -> list[str]:
    st, out = cert.settings, []
    recorded = st.get("network_sha256")
    if recorded is None:
        out.append("the certificate records no network_sha256 (written before the hash was "
                   "recorded): certify again to get a certificate that can be checked")
    elif recorded != network_sha256(net):
        out.append(f"network differs from the certified one: SHA-256 {network_sha256(net)[:12]}.. "
                   f"expected {recorded[:12]}.. (other weights, u_max or activation)")
    for key, value in (("widths", list(net.widths)), ("u_max", net.u_max),
                       ("activation", net.activation)):
        if key in st and st[key] != value:
            out.append(f"network {key} {value!r} differs from the certificate's {st[key]!r}")
    return out


def _derived_failures(cert: Certificate, doc: Mapping[str, Any] | None, n: int) -> list[str]:
    """The fields computed from the variables: the ellipsoid, and in the file P1, P, Xi1, Xi2,
    trace_P1, area, volume, verified and sound."""
    out = []
    P = cert.variables["P"]
    expected = Ellipsoid.from_P(P, n)
    if cert.ellipsoid is None or not _close(cert.ellipsoid.P1, expected.P1):
        out.append("ellipsoid.P1 is not the upper-left block of variables.P")
    if doc is not None:
        rebuilt = dataclasses.replace(cert, ellipsoid=expected).to_json_dict()
        for key in ("P1", "P", "Xi1", "Xi2", "trace_P1", "area", "volume"):
            mine, theirs = rebuilt.get(key), doc.get(key)
            if (mine is None) != (theirs is None) or (mine is not None and not _close(theirs,
                                                                                        mine)):
                out.append(f"{key} in the file differs from its value recomputed from variables")
        for key in ("verified", "sound"):
            if key in doc and doc[key] != rebuilt[key]:
                out.append(f"{key} in the file ({doc[key]}) contradicts the certificate "
                           f"({rebuilt[key]})")
    return out


def _variable_failures(cert: Certificate, spec) -> list[str]:
    names, given = set(spec.names), set(cert.variables)
    out = []
    if names - given or given - names:
        out.append(f"variables: expected {sorted(names)}, missing {sorted(names - given)}, "
                   f"unexpected {sorted(given - names)}")
        return out
    for v in spec.variables:
        x = cert.variables[v.name]
        want = (v.shape[0], v.shape[0]) if v.kind in ("symmetric", "diagonal") else v.shape
        if x.shape != want and not (v.kind == "diagonal" and x.shape == v.shape):
            out.append(f"variables.{v.name}: expected shape {want}, got {x.shape}")
        elif v.kind == "symmetric" and not np.all(
                np.abs(x - x.T) <= SYMMETRY_RTOL * max(1.0, np.abs(x).max())):
            out.append(f"variables.{v.name} is not symmetric")
        elif not np.all(np.isfinite(x)):
            out.append(f"variables.{v.name} is not finite")
    return out


def rebuild_problem(cert: Certificate, net, loop=None):
    """The certificate's problem rebuilt from its recorded settings (``loop`` default:
    :func:`~jaxverify.certificates.schemes.loop_from_settings`), without a solve.

    Raises:
        JaxVerifyError: A recorded setting is missing or invalid, or the network does not fit.
    """
    scheme, st = scheme_of(cert), cert.settings
    if st.get("sectors") == "caller":
        raise JaxVerifyError("the certificate was solved with caller-supplied sectors; it "
                             "cannot be rebuilt from the file")
    missing = [k for k in _SETTINGS[scheme] if k not in st]
    if missing:
        raise JaxVerifyError(f"the certificate lacks settings {missing}, needed to rebuild "
                             f"its {scheme!r} problem")
    kwargs = {k: st[k] for k in _SETTINGS[scheme]}
    for key in ("vartheta_min", "vartheta_max", "s_max"):
        if key in kwargs and isinstance(kwargs[key], float) and kwargs[key].is_integer():
            kwargs[key] = int(kwargs[key])
    if st.get("saturation_mode") == "generalized":
        if "saturation_b0" not in st:
            raise JaxVerifyError("the certificate's saturation is 'generalized' but it lacks "
                                 "settings['saturation_b0'], needed to rebuild its LMIs")
        kwargs["saturation_b0"] = st["saturation_b0"]
    loop = loop_from_settings(st) if loop is None else loop
    # files written before bounds were a setting used IBP
    return BUILD[scheme](loop, net, profile=cert.profile, objective=st.get("objective", "trace"),
                         saturation=st.get("saturation_mode", "model"),
                         bounds=st.get("bounds", "ibp"), options=SolverOptions(), **kwargs)


def check_certificate(cert: Certificate, net, *, loop=None,
                      doc: Mapping[str, Any] | None = None) -> CheckReport:
    """Re-checks ``cert`` against ``net`` (module docstring); never raises on a bad
    certificate, reports it.

    Args:
        cert: The certificate (e.g. ``Certificate.from_json_dict(doc)``).
        net: The network it is claimed for.
        loop: The loop; default rebuilt from the settings.
        doc: The JSON document ``cert`` was read from: its derived fields (``P1``, ``area``,
            ..) are then compared too.

    Returns:
        A :class:`CheckReport`; ``ok`` only if every item passed.
    """
    t0 = time.perf_counter()
    failures: list[str] = []
    margins: dict[str, float] = {}
    st = cert.settings

    def done() -> CheckReport:
        return CheckReport(not failures, tuple(failures), margins, time.perf_counter() - t0)

    if not cert.verified:
        failures.append(f"status is {cert.status.value!r}: there is no certificate to check")
        return done()
    failures += _network_failures(cert, net)
    with jax.enable_x64(True):
        try:
            problem = rebuild_problem(cert, net, loop)
        except JaxVerifyError as exc:
            failures.append(f"cannot rebuild the problem from the recorded settings: {exc}")
            return done()
        if "system" in st and _jsonable(st["system"]) != _jsonable(problem.settings["system"]):
            failures.append("the loop checked is not the system the certificate records "
                            "(settings['system'])")
        bad_variables = _variable_failures(cert, problem.spec)
        if bad_variables:
            failures += bad_variables
            return done()
        d = problem.spec.pack(cert.variables)
        check = check_point(problem.spec, problem.lmis, d, SolverOptions())
    margins = dict(check.lmi_max_eig)
    failures += [f"float64 check: {item}" for item in check.failed]
    recorded = cert.lmi_max_eig
    if set(recorded) != set(margins):
        failures.append(f"lmi_max_eig names differ from the rebuilt problem's LMIs "
                        f"({len(recorded)} recorded, {len(margins)} rebuilt)")
    else:
        off = [k for k in margins if not abs(recorded[k] - margins[k])
               <= MARGIN_ATOL + MARGIN_RTOL * abs(margins[k])]
        if off:
            failures.append(f"lmi_max_eig[{off[0]!r}] recorded {recorded[off[0]]:.6g}, "
                            f"recomputed {margins[off[0]]:.6g} ({len(off)} differ)")
    if tuple(cert.unsound_reasons) != tuple(problem.unsound_reasons):
        if problem.unsound_reasons and not cert.unsound_reasons:
            failures.append(f"recorded as sound, but the rebuilt problem is not: "
                            f"{problem.unsound_reasons[0]}")
        else:
            failures.append("unsound_reasons differ from those of the rebuilt problem")
    if _jsonable(cert.claim) != _jsonable(problem.claim):
        differ = sorted(k for k in set(cert.claim) | set(problem.claim)
                        if _jsonable(cert.claim.get(k)) != _jsonable(problem.claim.get(k)))
        failures.append(f"claim differs from the rebuilt problem's (in {differ})")
    failures += _derived_failures(cert, doc, int(problem.n))
    return done()
