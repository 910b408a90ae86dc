"""Validation of a certificate by simulation: Monte-Carlo in the ellipsoid, the empirical RoA,
the gradient falsifier, Theorem 1's proof trace along counterexamples, and the report that
combines them (:func:`validate_certificate`); for a two-state plant, the viability kernel that
bounds what any certificate of any controller could cover (:func:`viability_kernel`,
:func:`fit_viability_kernel`)."""

from jaxverify.validation.diagnosis import DiagnosedExample, diagnose_examples
from jaxverify.validation.empirical_roa import EmpiricalRoA, empirical_roa
from jaxverify.validation.falsify import Counterexample, FalsifierReport, falsify
from jaxverify.validation.monte_carlo import MonteCarloInterrupted, MonteCarloReport, monte_carlo
from jaxverify.validation.proof_trace import CHECKS, ProofTrace, proof_trace_event_triggered
from jaxverify.validation.report import (
    ValidationInterrupted,
    ValidationReport,
    figure_data,
    validate_certificate,
)
from jaxverify.validation.sampling import sample_ellipsoid
from jaxverify.validation.viability import (
    ViabilityKernel,
    fit_viability_kernel,
    viability_kernel,
)

__all__ = [
    "DiagnosedExample", "diagnose_examples", "EmpiricalRoA", "empirical_roa", "Counterexample",
    "FalsifierReport", "falsify", "MonteCarloInterrupted", "MonteCarloReport", "monte_carlo",
    "CHECKS", "ProofTrace", "proof_trace_event_triggered", "ValidationInterrupted",
    "ValidationReport", "figure_data", "validate_certificate",
    "sample_ellipsoid", "ViabilityKernel", "fit_viability_kernel", "viability_kernel",
]
