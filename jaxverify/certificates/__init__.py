"""LMI certificates: the time-triggered baseline, Theorem 1 (event-triggered), objectives.

``certify_*`` functions return a :class:`Certificate`; ``build_*`` return the assembled
:class:`Problem` (variables and LMIs as JAX functions) for :func:`solve_problem`.
The self-triggered certificate (Theorem 2) lives in :mod:`jaxverify.certificates.self_triggered`.
"""

from jaxverify.certificates._assemble import Problem
from jaxverify.certificates._result import Certificate, Ellipsoid, SolveResult, Status
from jaxverify.certificates._sdp import LMI, SolverOptions, VariableSpec, solve
from jaxverify.certificates.event_triggered import build_event_triggered, certify_event_triggered
from jaxverify.certificates.roa import (
    RoASearch, largest_certified_roa, logdet_mm, minimise_weighted_trace, solve_problem,
)
from jaxverify.certificates.time_triggered import build_time_triggered, certify_time_triggered

__all__ = [
    "Problem", "Certificate", "Ellipsoid", "SolveResult", "Status", "LMI", "SolverOptions",
    "VariableSpec", "solve", "build_event_triggered", "certify_event_triggered", "RoASearch",
    "largest_certified_roa", "logdet_mm", "minimise_weighted_trace", "solve_problem",
    "build_time_triggered", "certify_time_triggered",
]
