"""Generic LMI machinery, no control theory: decision variables, the affine-LMI compiler, the
built-in interior-point solver, cvxpy solvers, and the float64 check of a returned point.

Each LMI is a JAX function of the unpacked decision variables, affine in them
(:class:`LMI`); :func:`solve` compiles it to ``F0 + J d``, solves, and checks the point with the
original functions (:mod:`jaxverify.sdp.solve`).
"""

from jaxverify.sdp.compile import LMI, CompiledProblem, compile_problem, trace_objective
from jaxverify.sdp.ipm import IPMOptions
from jaxverify.sdp.result import PointCheck, SolveResult, Status
from jaxverify.sdp.solve import (
    CLARABEL_TOLERANCES, SolverOptions, available_solvers, check_point, solve,
)
from jaxverify.sdp.variables import (
    Var, VariableSpec, Vars, diagonal, full, nonneg_scalar, nonneg_vector, scalar,
    spec_from_shapes, symmetric, take, vector,
)

__all__ = [
    "LMI", "CompiledProblem", "compile_problem", "trace_objective", "IPMOptions", "PointCheck",
    "SolveResult", "Status", "CLARABEL_TOLERANCES", "SolverOptions", "available_solvers", "check_point", "solve", "Var",
    "VariableSpec", "Vars", "diagonal", "full", "nonneg_scalar", "nonneg_vector", "scalar",
    "spec_from_shapes", "symmetric", "take", "vector",
]
