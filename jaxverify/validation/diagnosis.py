"""The proof diagnosis of a validation's examples (:func:`diagnose_examples`): Theorem 1's
proof trace (:func:`~jaxverify.validation.proof_trace.proof_trace_event_triggered`) of each counterexample
and worst Monte-Carlo example, and the first inequality that fails along it."""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from jaxverify.certificates.result import Certificate
from jaxverify.certificates.schemes import need, scheme_of
from jaxverify.errors import CertificateFormatError, SettingError, ShapeError
from jaxverify.validation.proof_trace import CHECKS, proof_trace_event_triggered

DIAGNOSIS_SCALE_RTOL = 1e-12  # x0 just outside the ellipse (round-off) is scaled in by at most this
DIAGNOSIS_ONLY_THEOREM1 = "proof diagnosis implemented for Theorem 1 only"
MC_KINDS = ("diverged", "not_converged", "x1_range", "preactivation", "input_limit", "alpha_negative")


@dataclasses.dataclass(frozen=True)
class DiagnosedExample:
    """The proof trace of one counterexample (:func:`diagnose_examples`).

    Attributes:
        x0, vartheta: the diagnosed run (``x0`` as traced: scaled into the ellipse when
            round-off had put it outside by at most :data:`DIAGNOSIS_SCALE_RTOL`).
        source: where the run came from: ``"falsifier"`` or a Monte-Carlo check name
            (:data:`MC_KINDS`).
        first_failure: the first failing check of the proof (a name of
            :data:`~jaxverify.validation.proof_trace.CHECKS`), ``"none"``, or ``"skipped"`` (see ``reason``).
        step, value: step ``k`` and value of the first failure (None otherwise).
        reason: why the run was skipped.
    """

    x0: np.ndarray
    vartheta: int
    source: str
    first_failure: str
    step: int | None = None
    value: float | None = None
    reason: str = ""

    def to_json_dict(self) -> dict:
        finite = self.value is not None and math.isfinite(self.value)
        return {"x0": np.asarray(self.x0).tolist(), "vartheta": self.vartheta,
                "source": self.source, "first_failure": self.first_failure, "step": self.step,
                "value": self.value if finite else None, "reason": self.reason}


def diagnosis_summary(diagnosis) -> dict:
    """``{first_failure: count}`` of :class:`DiagnosedExample` records, in the proof's order
    (:data:`~jaxverify.validation.proof_trace.CHECKS`), then ``"none"``, ``"skipped"``; absent names omitted."""
    counts = collections.Counter(d.first_failure for d in diagnosis)
    return {name: counts[name] for name in (*CHECKS, "none", "skipped") if counts[name]}


def _is_theorem1(cert: Certificate) -> bool:
    """Whether the certificate's scheme (:func:`~jaxverify.certificates.schemes.scheme_of`) is
    Theorem 1's."""
    try:
        return scheme_of(cert) == "etc"
    except CertificateFormatError:
        return False


def diagnosis_note(cert: Certificate) -> str:
    """Why :func:`diagnose_examples` returns nothing for ``cert`` ("" for Theorem 1)."""
    return "" if _is_theorem1(cert) else DIAGNOSIS_ONLY_THEOREM1


def _diagnosis_candidates(report, limit: int):
    """Up to ``limit`` distinct ``(x0, vartheta, source)``: the falsifier's counterexamples,
    then the Monte-Carlo worst examples in :data:`MC_KINDS` order (divergence first)."""
    fal, mc = report.falsifier, report.monte_carlo
    runs = [] if fal is None else [(c.x0, c.vartheta, "falsifier") for c in fal.counterexamples]
    runs += [(w.x0, w.vartheta, kind) for kind in MC_KINDS for w in getattr(mc, kind).worst]
    seen, out = set(), []
    for x0, vt, source in runs:
        x0 = np.asarray(x0, np.float64)
        key = (tuple(x0.tolist()), vt)
        if key not in seen:
            seen.add(key)
            out.append((x0, vt, source))
        if len(out) == limit:
            break
    return out


def _diagnose_one(cert, loop, net, P1, x0, vartheta, source, steps) -> DiagnosedExample:
    level = float(x0 @ P1 @ x0)
    if level > (1.0 + DIAGNOSIS_SCALE_RTOL) ** 2:
        return DiagnosedExample(x0, vartheta, source, "skipped", reason=(
            f"expected x0 in the ellipse x^T P1 x <= 1 up to round-off, got {level:.17g}"))
    x0 = x0 / math.sqrt(level) if level > 1.0 else x0
    try:
        trace = proof_trace_event_triggered(cert, loop, net, x0, vartheta, steps)
    except (SettingError, ShapeError) as exc:
        return DiagnosedExample(x0, vartheta, source, "skipped", reason=str(exc))
    if trace.first_failure is None:
        return DiagnosedExample(x0, vartheta, source, "none")
    name, k, value = trace.first_failure
    return DiagnosedExample(x0, vartheta, source, name, k, value)


def diagnose_examples(report, cert: Certificate, loop, net, *, steps: int,
                      limit: int = 8) -> tuple:
    """Theorem 1's proof traced along the report's counterexamples: which inequality fails first.

    Takes up to ``limit`` distinct ``(x0, vartheta)`` runs, first the falsifier's confirmed
    counterexamples, then the Monte-Carlo worst examples (diverged, not converged, then the
    premise violations and ``alpha < 0``), and runs
    :func:`~jaxverify.validation.proof_trace.proof_trace_event_triggered` on each for ``steps`` steps (one
    NumPy simulation per run). An ``x0`` outside the ellipse by at most
    :data:`DIAGNOSIS_SCALE_RTOL` relative is scaled onto it; one further out, or a run the
    trace rejects (e.g. a certificate without Theorem 1's variables, or solved with
    caller-supplied sectors), is recorded as ``"skipped"`` with the reason.

    Returns:
        A tuple of :class:`DiagnosedExample`, in that order; empty for a certificate of
        another scheme (:func:`diagnosis_note` says so).

    Raises:
        SettingError: ``steps`` or ``limit`` not an int >= 1.
        CertificateFormatError: the certificate has no ``variables["P"]``.
    """
    for label, value in (("steps", steps), ("limit", limit)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise SettingError(f"expected {label} an int >= 1, got {value!r}")
    if not _is_theorem1(cert):
        return ()
    traced = cert if cert.scheme == "event_triggered" else dataclasses.replace(
        cert, scheme="event_triggered")  # validation reads "etc" as Theorem 1 too
    P1 = np.asarray(need(cert.variables, "P", "variables", "etc"), np.float64)[:loop.n, :loop.n]
    return tuple(_diagnose_one(traced, loop, net, P1, x0, int(vt), source, int(steps))
                 for x0, vt, source in _diagnosis_candidates(report, int(limit)))
