"""Outcome of an SDP solve: the status enum, the float64 point check, the solve result.

Sign conventions (also those of :class:`~jaxverify.certificates.result.Certificate`):

* ``lmi_max_eig[name]`` is the signed margin of an LMI, *negative is good*: for an LMI
  ``F <= 0`` it is ``lambda_max(F)``, for ``F >= 0`` it is ``-lambda_min(F)``.
* ``variable_margins[name]`` is the value that a variable constraint keeps non-negative,
  *positive is good*: ``lambda_min(S)`` for a PSD symmetric variable, the smallest entry for a
  sign-constrained diagonal, vector or scalar.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

import numpy as np


class Status(str, enum.Enum):
    """Outcome of a certificate search.

    ``VERIFIED`` means that the a-posteriori float64 check passed, whatever the solver said;
    every other value means that no certificate was obtained.
    """

    VERIFIED = "verified"
    INFEASIBLE = "infeasible"
    SOLVER_INACCURATE = "solver_inaccurate"
    CHECK_FAILED = "check_failed"
    SOLVER_ERROR = "solver_error"


@dataclasses.dataclass(frozen=True)
class PointCheck:
    """The a-posteriori float64 check at one point: signed margins and what failed.

    Attributes:
        lmi_max_eig: Signed LMI margins, negative is good.
        variable_margins: Variable-bound margins, positive is good.
        failed: One description per constraint that does not hold with the required margin.
    """

    lmi_max_eig: dict[str, float]
    variable_margins: dict[str, float]
    failed: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True iff every constraint holds."""
        return not self.failed


@dataclasses.dataclass(frozen=True, eq=False)
class SolveResult:
    """Outcome of :func:`jaxverify.sdp.solve.solve`.

    Attributes:
        status: Outcome.
        d: Flat solution (float64), or None when the solver returned none.
        variables: Unpacked solution by name (NumPy float64; empty without a point).
        lmi_max_eig: Signed LMI margins at ``d``, negative is good.
        variable_margins: Variable-bound margins at ``d``, positive is good.
        objective: Objective at ``d`` by direct JAX evaluation, or None.
        solver: ``{"name", "status", "iterations", "solve_time"}`` (cvxpy's status and stats),
            plus ``"errors"`` when a solver raised.
        timings: ``{"build_s", "solve_s", "check_s"}``; ``solve_s`` includes cvxpy's
            canonicalisation, ``build_s`` the JAX compilation.
        message: Why the status is not verified (empty when verified).
        hint: What to try next (empty when verified).
        failed: The constraints that failed the check.
        duals: The multiplier of each LMI by name (``k x k``, positive semidefinite), when the
            solver returned them: with ``S`` the constraint's block (``-F - margin I`` for
            ``F <= 0``, ``F - margin I`` for ``F >= 0``) the Lagrangian is
            ``c^T d - sum <duals[name], S>``, so the optimal value moves with a parameter
            theta of the LMIs as ``sum_F<=0 <Lambda, dF/dtheta> - sum_F>=0 <Lambda, dF/dtheta>``
            (envelope theorem; :mod:`jaxverify.training.sensitivity`). Empty when none.
    """

    status: Status
    d: np.ndarray | None
    variables: dict[str, np.ndarray]
    lmi_max_eig: dict[str, float]
    variable_margins: dict[str, float]
    objective: float | None
    solver: dict[str, Any]
    timings: dict[str, float]
    message: str = ""
    hint: str = ""
    failed: tuple[str, ...] = ()
    duals: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def verified(self) -> bool:
        """True iff the a-posteriori check passed."""
        return self.status is Status.VERIFIED
