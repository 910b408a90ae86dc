"""The gradient of a certificate's optimal value in the network weights and trigger parameters,
from the SDP's duals (DESIGN.md, "one JAX definition of each LMI").

Each LMI ``F_i(d, theta)`` (``<= 0`` or ``>= 0``) is a JAX function of the decision vector ``d``
and, through the network model (IBP, local sectors, the saturation's sector) and the trigger's
``eps1, eps2``, of the parameters ``theta``. With ``S_i`` the constraint's block and ``Lambda_i``
its multiplier (:attr:`jaxverify.sdp.SolveResult.duals`), the Lagrangian of ``min c^T d`` is
``c^T d - sum_i <Lambda_i, S_i(d, theta)>``, and at a solution with unique duals the envelope
theorem gives::

    dv/dtheta = sum_{F_i <= 0} <Lambda_i, dF_i/dtheta> - sum_{F_i >= 0} <Lambda_i, dF_i/dtheta>

at the fixed primal ``d*`` (``c`` does not depend on ``theta``). :func:`lagrangian_term` is that
sum as a JAX function of ``theta``; ``jax.grad`` of it is the gradient, by ``jax.vjp`` of the very
functions the solver compiled. No differentiation through the solver's iterations.

When no certificate exists, :func:`phase1` solves ``min t`` s.t. ``F_i <= t I`` (``F_i >= -t I``),
``t >= -1``: ``t* > 0`` measures the infeasibility, and the same formula gives ``dt*/dtheta``.

Where the IPM stops at ``feasible`` (no dual interior) the duals are approximate: the result
says so (``exact=False``) and the dual residual, and the gradient is trusted only as far as the
finite-difference test (tests/training/test_sensitivity.py) does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.problem import Problem
from jaxverify.errors import SettingError
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.result import SolveResult
from jaxverify.sdp.solve import SolverOptions, solve
from jaxverify.sdp.variables import VariableSpec, scalar

PHASE1_VARIABLE = "t_phase1"
"""Name of the phase-1 variable ``t``."""
PHASE1_FLOOR = 1.0
"""Phase 1 bounds ``t >= -PHASE1_FLOOR``: a feasible problem then has ``t* = -PHASE1_FLOOR``."""

Builder = Callable[[Any], Problem]
"""``theta -> Problem``, traceable in ``theta`` (the same settings at every call)."""


@dataclasses.dataclass(frozen=True)
class _Shifted:
    """``F(v) - t I`` for an LMI ``F <= 0`` (``F(v) + t I`` for ``F >= 0``): the phase-1 form.
    Hashable, so that the compiler caches its linearisation."""

    fn: Callable
    sense: str
    with_args: bool

    def __call__(self, v, args):
        F = self.fn(v, args) if self.with_args else self.fn(v)
        t = v[PHASE1_VARIABLE] * jnp.eye(F.shape[0], dtype=F.dtype)
        return F - t if self.sense == "<=0" else F + t


def _floor(v):
    return jnp.reshape(v[PHASE1_VARIABLE] + PHASE1_FLOOR, (1, 1))


def phase1_lmis(lmis: tuple[LMI, ...]) -> tuple[LMI, ...]:
    """Each LMI relaxed by ``t`` (module docstring) plus ``t >= -PHASE1_FLOOR``."""
    shifted = tuple(LMI(lmi.name, _Shifted(lmi.fn, lmi.sense, lmi.args is not None), lmi.strict,
                        lmi.sense, () if lmi.args is None else lmi.args) for lmi in lmis)
    return shifted + (LMI("phase1_floor", _floor, False, ">=0"),)


def phase1_spec(spec: VariableSpec) -> VariableSpec:
    """``spec`` with the free scalar ``t`` appended."""
    return VariableSpec((*spec.variables, scalar(PHASE1_VARIABLE)))


def phase1(problem: Problem, options: SolverOptions = SolverOptions()) -> SolveResult:
    """Solves ``min t`` s.t. every LMI of ``problem`` relaxed by ``t`` (module docstring)."""
    spec = phase1_spec(problem.spec)
    return solve(spec, phase1_lmis(problem.lmis), lambda v: v[PHASE1_VARIABLE], options)


def lagrangian_term(problem: Problem, duals: Mapping[str, Any], d: Any) -> jax.Array:
    """``sum_{F<=0} <Lambda, F(d)> - sum_{F>=0} <Lambda, F(d)>`` over the LMIs with a dual
    (module docstring); a JAX function of whatever ``problem`` was built from."""
    values = problem.spec.unpack(d)
    total = jnp.zeros((), dtype=jnp.asarray(d).dtype)
    for lmi in problem.lmis:
        if lmi.name not in duals:
            continue
        F = lmi.value(values)
        F = 0.5 * (F + F.T)
        inner = jnp.sum(jnp.asarray(duals[lmi.name]) * F)
        total = total + (inner if lmi.sense == "<=0" else -inner)
    return total


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    """An optimal value and its gradient in ``theta``.

    Attributes:
        value: the optimal value of the solve (its objective at ``d*``).
        grad: ``dv/dtheta``, a pytree like ``theta``.
        phase: ``"objective"`` (a verified point of the problem) or ``"phase1"``.
        exact: True when the solver reached ``optimal`` (duals converged); False at
            ``feasible`` (approximate duals, DESIGN.md).
        dual_residual: the solver's relative dual residual (None for cvxpy solvers).
        result: the solve.
    """

    value: float
    grad: Any
    phase: str
    exact: bool
    dual_residual: float | None
    result: SolveResult


def gradient_function(build: Builder, *, phase: str = "objective") -> Callable:
    """``(theta, duals, d) -> dv/dtheta``, jit-compiled once for the shapes of its arguments.

    ``build(theta)`` must give the same LMIs (names and shapes) at every ``theta``; for
    ``phase="phase1"`` the LMIs are relaxed by ``t`` as in :func:`phase1` (``d`` then ends with
    ``t``)."""

    def term(theta, duals, d):
        problem = build(theta)
        if phase == "phase1":
            problem = dataclasses.replace(problem, spec=phase1_spec(problem.spec),
                                          lmis=phase1_lmis(problem.lmis))
        return lagrangian_term(problem, duals, d)

    return jax.jit(jax.grad(term))


def sensitivity(result: SolveResult, grad_fn: Callable, theta: Any, phase: str) -> Sensitivity:
    """The :class:`Sensitivity` of a verified ``result`` (of the problem ``build(theta)``, or of
    its phase 1) through ``grad_fn`` from :func:`gradient_function` of the same phase."""
    if result.d is None or not result.duals:
        raise SettingError(f"expected a solve result with a point and duals, got status "
                           f"{result.status.value} with {len(result.duals)} duals")
    with jax.enable_x64(True):
        duals = {k: jnp.asarray(v) for k, v in result.duals.items()}
        grad = grad_fn(theta, duals, jnp.asarray(result.d))
        grad = jax.tree_util.tree_map(lambda g: np.asarray(g, np.float64), grad)
    residuals = result.solver.get("residuals")
    return Sensitivity(float(result.objective), grad, phase,
                       result.solver.get("ipm_status", result.solver.get("status")) == "optimal",
                       None if residuals is None else float(residuals[0]), result)
