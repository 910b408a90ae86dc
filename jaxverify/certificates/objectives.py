"""Objectives for the inner approximation of the RoA: trace and log det (majorization-minimization).

The ellipsoid is ``E = {x : x^T P_1 x <= 1}`` with ``P_1`` the upper-left ``n x n`` block of ``P``
(Theorem 1). Objectives (DESIGN.md, Math conventions 6):

* ``"trace"``: minimise ``trace(P_1)`` (the paper's code).
* ``"logdet"``: the paper's (roa1) minimises ``log det P_1``, which is concave, so the problem is
  not convex as stated. Majorization-minimization: ``log det P_1 <= log det P_k +
  trace(P_k^{-1} (P_1 - P_k))`` (tangent of a concave function), so each step minimises
  ``trace(P_k^{-1} P_1)`` starting from the trace solution; ``P_k`` is feasible for the step,
  hence ``log det`` never increases, i.e. the volume never shrinks. Every iterate is a full,
  a-posteriori-checked solve; only verified iterates with a larger volume replace the best.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.problem import Problem, default_options
from jaxverify.certificates.result import Certificate
from jaxverify.sdp.compile import LMI, trace_objective
from jaxverify.sdp.result import SolveResult, Status
from jaxverify.sdp.solve import SolverOptions, solve
from jaxverify.errors import SettingError

BACKOFFS = (1e-2, 5e-2)
"""Relative objective back-offs tried when the optimum fails the float64 check (see
:func:`minimise_weighted_trace`)."""
LOGDET_MAX_ITER = 8
"""Default number of majorization-minimization steps after the trace solve."""
LOGDET_RTOL = 1e-3
"""Stop when ``log det P_1`` changes by less than this, relative to ``max(1, |log det P_1|)``."""


def p1_weight(problem: Problem, W: np.ndarray | None = None) -> np.ndarray:
    """``z x z`` matrix with ``W`` (default ``I_n``) in the upper-left block: ``trace(. @ P)``
    is then ``trace(W P_1)``."""
    z = problem.spec.variables[problem.spec.names.index("P")].shape[0]
    out = np.zeros((z, z))
    out[: problem.n, : problem.n] = np.eye(problem.n) if W is None else W
    return out


def _p1(result: SolveResult, n: int) -> np.ndarray:
    return np.asarray(result.variables["P"], np.float64)[:n, :n]


def _logdet(P1: np.ndarray) -> float:
    sign, value = np.linalg.slogdet(0.5 * (P1 + P1.T))
    return float(value) if sign > 0 else math.inf


def _objective_bound(weight: np.ndarray, bound: float) -> LMI:
    weight = jnp.asarray(weight)
    return LMI("objective_bound",
               lambda v: jnp.reshape(bound - jnp.trace(weight @ v["P"]), (1, 1)), False, ">=0")


def minimise_weighted_trace(problem: Problem, options: SolverOptions,
                            W: np.ndarray | None = None,
                            backoffs: tuple[float, ...] = BACKOFFS) -> SolveResult:
    """Minimise ``trace(W P_1)`` (``W = I``: the trace objective) subject to the LMIs.

    Interior-point solvers stop at the boundary of the feasible set, where the returned point
    can violate an active constraint by the solver's residual; the a-posteriori check then
    rejects it (``check_failed`` / ``solver_inaccurate``). In that case the problem is solved
    again as a feasibility problem with ``trace(W P_1) <= (1 + b) * optimum`` for each back-off
    ``b`` in turn; without an objective the solver returns a point well inside the feasible set
    (near its analytic centre), which passes the check with margin. The result is then a
    verified point whose objective is within ``b`` of the reported optimum; ``solver["backoff"]``
    records it. Only the certificate's optimality is traded, never a constraint.
    """
    weight = p1_weight(problem, W)
    objective = trace_objective("P", weight)
    first = solve(problem.spec, problem.lmis, objective, options)
    if first.verified or first.objective is None or not math.isfinite(first.objective) \
            or first.status not in (Status.CHECK_FAILED, Status.SOLVER_INACCURATE):
        return first
    tries = [{"backoff": 0.0, "status": first.status.value, "objective": first.objective,
              "message": first.message}]
    total = dict(first.timings)
    for b in backoffs:
        bound = first.objective * (1.0 + b) if first.objective > 0 else first.objective + b
        result = solve(problem.spec, (*problem.lmis, _objective_bound(weight, bound)), None,
                       options)
        for key in total:
            total[key] += result.timings.get(key, 0.0)
        tries.append({"backoff": b, "bound": bound, "status": result.status.value})
        if result.verified:
            with jax.enable_x64(True):
                value = float(objective(problem.spec.unpack(jnp.asarray(result.d))))
            solver = {**result.solver, "backoff": tries}
            return dataclasses.replace(result, objective=value, solver=solver, timings=total)
    return dataclasses.replace(first, solver={**first.solver, "backoff": tries}, timings=total)


def _record(step: int, result: SolveResult, n: int) -> dict:
    rec = {"step": step, "status": result.status.value,
           **{k: result.timings.get(k, 0.0) for k in ("build_s", "solve_s", "check_s")},
           "iterations": result.solver.get("iterations")}
    if result.verified:
        P1 = _p1(result, n)
        rec.update(logdet_P1=_logdet(P1), trace_P1=float(np.trace(P1)))
    return rec


def logdet_mm(problem: Problem, options: SolverOptions | None = None, *,
              max_iter: int = LOGDET_MAX_ITER,
              rtol: float = LOGDET_RTOL) -> tuple[SolveResult, list[dict]]:
    """Majorization-minimization of ``log det P_1`` (module docstring).

    Returns:
        The best verified result (largest volume; the trace solution if no step improves it, or
        the failed trace solve) with ``objective = log det P_1``, and one record per solve.
    """
    best, history, _ = _logdet_mm(problem, options, max_iter, rtol, None)
    return best, history


def _logdet_mm(problem: Problem, options: SolverOptions | None, max_iter: int, rtol: float,
               next_problem: Callable[[Problem, SolveResult], Problem] | None):
    """:func:`logdet_mm`; with ``next_problem``, each step solves ``next_problem(problem of the
    best result, best result)`` instead of ``problem`` (a problem that the best result is
    feasible for, so the volume still never shrinks). Also returns the best result's problem."""
    if not (isinstance(max_iter, int) and max_iter >= 0):
        raise SettingError(f"expected logdet max_iter an integer >= 0, got {max_iter!r}")
    if not (isinstance(rtol, (int, float)) and rtol > 0):
        raise SettingError(f"expected logdet rtol > 0, got {rtol!r}")
    n = problem.n
    options = default_options(options)
    best, best_problem = minimise_weighted_trace(problem, options), problem
    history = [_record(0, best, n)]
    if not best.verified:
        return best, history, best_problem
    first_logdet = best_logdet = _logdet(_p1(best, n))
    for step in range(1, max_iter + 1):
        P1 = _p1(best, n)
        try:
            W = np.linalg.inv(P1)
        except np.linalg.LinAlgError:
            break
        step_problem = best_problem if next_problem is None else next_problem(best_problem, best)
        result = minimise_weighted_trace(step_problem, options, 0.5 * (W + W.T))
        history.append(_record(step, result, n))
        if not result.verified:
            break
        value = _logdet(_p1(result, n))
        history[-1]["accepted"] = value < best_logdet
        if not value < best_logdet:
            break  # no progress: MM cannot increase log det beyond solver tolerance
        change = (best_logdet - value) / max(1.0, abs(best_logdet))
        best, best_logdet, best_problem = result, value, step_problem
        if change < rtol:
            break
    assert best_logdet <= first_logdet, "log det P1 increased: the volume shrank"
    return dataclasses.replace(best, objective=best_logdet), history, best_problem


def solve_problem(problem: Problem, objective: str = "trace",
                  options: SolverOptions | None = None, *,
                  logdet_max_iter: int = LOGDET_MAX_ITER,
                  logdet_rtol: float = LOGDET_RTOL,
                  next_problem: Callable[[Problem, SolveResult], Problem] | None = None,
                  ) -> Certificate:
    """Solves an assembled problem for ``objective`` and returns its :class:`Certificate`.

    ``timings`` sum over all solves (``"solves"`` counts them); for ``"logdet"``,
    ``solver["mm_history"]`` lists every step. ``options`` default:
    ``SolverOptions()``. ``next_problem`` (``"logdet"`` only): the problem of each
    majorization step from the last accepted one and its result (:func:`_logdet_mm`; the
    generalized saturation moves its ``b0`` there); the certificate carries the settings of the
    problem its point solves.
    """
    options = default_options(options)
    if objective == "trace":
        result, history = minimise_weighted_trace(problem, options), None
    elif objective == "logdet":
        result, history, problem = _logdet_mm(problem, options, logdet_max_iter, logdet_rtol,
                                              next_problem)
    else:
        raise SettingError(f"expected objective 'trace' or 'logdet', got {objective!r}")
    solver = dict(result.solver)
    timings = dict(result.timings)
    if history is not None:
        solver["mm_history"] = history
        for key in ("build_s", "solve_s", "check_s"):
            timings[key] = float(sum(h[key] for h in history))
        timings["solves"] = len(history)
    else:
        timings["solves"] = 1
    result = dataclasses.replace(result, solver=solver, timings=timings)
    return Certificate.from_solve(result, scheme=problem.scheme, profile=problem.profile,
                                  settings=problem.settings,
                                  unsound_reasons=problem.unsound_reasons, claim=problem.claim)
