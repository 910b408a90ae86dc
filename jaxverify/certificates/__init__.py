"""LMI certificates: the time-triggered baseline, Theorem 1 (event-triggered), Theorem 2
(self-triggered), their objectives and the search over delta_rho.

``certify_*`` functions return a :class:`Certificate`; ``build_*`` return the assembled
:class:`Problem` (variables and LMIs as JAX functions) for :func:`solve_problem`.
"""

from jaxverify.certificates.check import CheckReport, check_certificate, rebuild_problem
from jaxverify.certificates.event_triggered import build_event_triggered, certify_event_triggered
from jaxverify.certificates.objectives import logdet_mm, minimise_weighted_trace, solve_problem
from jaxverify.certificates.problem import Problem
from jaxverify.certificates.result import (
    Certificate, Ellipsoid, binding_constraints, binding_text, certificate_summary, lmi_group,
)
from jaxverify.certificates.saturation import weakest_controller, weakest_controller_text
from jaxverify.certificates.schemes import (
    CERTIFY, SCHEMES, filter_profile, loop_from_settings, scheme_of, trigger_from_certificate,
)
from jaxverify.certificates.search import (
    RadiiRefinement, RoASearch, largest_certified_roa, refine_region_radii,
    region_radii_from_ellipsoid,
)
from jaxverify.certificates.self_triggered import build_self_triggered, certify_self_triggered
from jaxverify.certificates.time_triggered import build_time_triggered, certify_time_triggered
from jaxverify.sdp import LMI, SolveResult, SolverOptions, Status, VariableSpec, solve

__all__ = [
    "CheckReport", "check_certificate", "rebuild_problem",
    "build_event_triggered", "certify_event_triggered", "logdet_mm", "minimise_weighted_trace",
    "solve_problem", "Problem", "Certificate", "Ellipsoid", "binding_constraints", "binding_text",
    "certificate_summary", "lmi_group", "weakest_controller", "weakest_controller_text", "CERTIFY",
    "SCHEMES", "filter_profile", "loop_from_settings", "scheme_of", "trigger_from_certificate",
    "RadiiRefinement", "RoASearch", "largest_certified_roa", "refine_region_radii",
    "region_radii_from_ellipsoid", "build_self_triggered", "certify_self_triggered",
    "build_time_triggered", "certify_time_triggered", "LMI", "SolveResult", "SolverOptions",
    "Status", "VariableSpec", "solve",
]
