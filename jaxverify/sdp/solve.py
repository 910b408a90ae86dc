"""SDP machinery: solver options, solve (built-in IPM or cvxpy), float64 check.

The decision variables are specified in :mod:`jaxverify.sdp.variables`, the LMIs
compiled to ``F(d) = F0 + J d`` in :mod:`jaxverify.sdp.compile`. :func:`build_cvxpy` hands cvxpy one
sparse affine expression per LMI; the IPM (:mod:`jaxverify.sdp.ipm`) takes the
compiled form directly. After the solve, :func:`check_point` calls the *original* JAX
functions at the returned point in float64 NumPy; only that check makes a result ``verified``
(DESIGN.md, convention 7), so a solver's ``optimal_inaccurate`` whose point passes it is
``verified``.

Margins reported (see :mod:`jaxverify.sdp.result`): ``lmi_max_eig``, negative is
good (``lambda_max`` for ``F <= 0``, ``-lambda_min`` for ``F >= 0``); ``variable_margins``,
positive is good (``lambda_min`` of a PSD variable, smallest entry of a sign-bounded one).

Defaults (``SolverOptions()``, the same for every certificate scheme): the built-in IPM alone.
When it stops without a feasible point and without an infeasibility certificate (problems at
the edge of feasibility), the result is ``solver_error`` with a hint; Clarabel as fallback
(``SolverOptions(fallback="CLARABEL")``, CLI ``--fallback CLARABEL``) then takes minutes on the
paper's network, so it is not the default.

Tolerances (fields of :class:`SolverOptions`):

* ``eps`` (1e-5): margin imposed in the solve on strict constraints, ``F <= -eps I``.
* ``nonstrict_eps`` (1e-6): margin imposed in the solve on nonstrict constraints. Solvers
  return points that violate active constraints by their residual (Clarabel: ~1e-8 to 1e-7 at
  its default tolerances, ~5e-9 at the tighter :data:`DEFAULT_SOLVER_KWARGS`); the margin
  keeps the returned point feasible. It can only make the solve more conservative. Both
  margins are larger than the solver's residuals, so that the returned point passes the
  float64 check, which still only asks ``check_margin`` of strict and 0 of nonstrict
  constraints (on the paper's network, Theorem 1, paper profile, this took 31 instead of 44
  Clarabel iterations and gave a verified point where tight margins gave
  ``solver_inaccurate``).
* ``check_margin`` (1e-9): a strict constraint passes iff its signed margin plus the
  eigenvalue round-off bound ``k * eps_mach * ||F||_2`` is ``<= -check_margin``.
* ``nonstrict_tol`` (0.0): a nonstrict constraint passes iff its computed signed margin is
  ``<= nonstrict_tol``. 0 means *exactly*: ``-1e-12`` passes, ``+1e-12`` fails, because at that
  point the proof's premise is false. Round-off is not added here, so that structurally
  singular nonstrict LMIs (exact zero eigenvalues) pass. Raise it only knowingly.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import types
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import jax
import numpy as np

from jaxverify.errors import SettingError, SolverError
from jaxverify.sdp.ipm import IPMOptions, from_compiled, lmi_duals, solve_lmi
from jaxverify.sdp.compile import LMI, CompiledProblem, compile_problem, jitted
from jaxverify.sdp.result import PointCheck, SolveResult, Status
from jaxverify.sdp.variables import Vars, VariableSpec

if TYPE_CHECKING:  # cvxpy is imported where it is used: it takes a second to import
    import cvxpy as cp

DEFAULT_SOLVER_KWARGS: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "CLARABEL": types.MappingProxyType({"tol_feas": 1e-10, "tol_gap_abs": 1e-10,
                                        "tol_gap_rel": 1e-10}),
})
"""Per-solver keyword defaults, overridden by ``SolverOptions.solver_kwargs``."""
CLARABEL_TOLERANCES = (("tol_feas", 1e-8), ("tol_gap_abs", 1e-8), ("tol_gap_rel", 1e-8))
"""Clarabel's own default tolerances, which the CLI passes for ``--solver CLARABEL``: the tighter
:data:`DEFAULT_SOLVER_KWARGS` cost iterations at the paper's size and end "inaccurate"."""
_ITER_KWARG = {"CLARABEL": "max_iter", "OSQP": "max_iter", "IPM": "max_iter"}  # others: "max_iters"
_EPS64 = float(np.finfo(np.float64).eps)


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Solver choice and tolerances (their meaning: see the module docstring).

    Attributes:
        solver: ``"IPM"`` (built in, :mod:`jaxverify.sdp.ipm`) or a cvxpy solver
            name (upper-cased).
        fallback: Solver tried only if ``solver`` raises a solver failure; None for none.
        eps: Margin on strict constraints in the solve.
        nonstrict_eps: Margin on nonstrict constraints in the solve.
        check_margin: Margin a strict constraint must show in the check (``<= eps``).
        nonstrict_tol: Slack a nonstrict constraint may use in the check.
        verbose: Solver output.
        max_iters: Iteration limit, passed under the solver's own keyword (None: default).
        solver_kwargs: ``(key, value)`` pairs for ``solver`` (over :data:`DEFAULT_SOLVER_KWARGS`).
        fallback_kwargs: ``(key, value)`` pairs for ``fallback``.
    """

    solver: str = "IPM"
    fallback: str | None = None
    eps: float = 1e-5
    nonstrict_eps: float = 1e-6
    check_margin: float = 1e-9
    nonstrict_tol: float = 0.0
    verbose: bool = False
    max_iters: int | None = None
    solver_kwargs: tuple[tuple[str, Any], ...] = ()
    fallback_kwargs: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        for name in ("eps", "nonstrict_eps", "check_margin", "nonstrict_tol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not 0 <= value < np.inf:
                raise SettingError(f"expected {name} finite and >= 0, got {value!r}")
        if self.check_margin > self.eps:
            raise SettingError(f"expected check_margin <= eps = {self.eps:g}, "
                               f"got {self.check_margin:g}")
        iters = self.max_iters
        if iters is not None and (isinstance(iters, bool) or not isinstance(iters, int)
                                  or iters < 1):
            raise SettingError(f"expected max_iters a positive int or None, got {self.max_iters!r}")
        object.__setattr__(self, "solver", str(self.solver).upper())
        if self.fallback is not None:
            object.__setattr__(self, "fallback", str(self.fallback).upper())
        for name in ("solver_kwargs", "fallback_kwargs"):
            raw = getattr(self, name)
            pairs = tuple(raw.items()) if isinstance(raw, Mapping) else tuple(tuple(p) for p in raw)
            if not all(len(p) == 2 and isinstance(p[0], str) for p in pairs):
                raise SettingError(f"expected {name} as (str, value) pairs, got {raw!r}")
            object.__setattr__(self, name, pairs)

    def kwargs_for(self, solver: str) -> dict[str, Any]:
        """Keyword arguments of ``cp.Problem.solve`` for ``solver`` (primary or fallback)."""
        kw: dict[str, Any] = {"verbose": self.verbose, **DEFAULT_SOLVER_KWARGS.get(solver, {})}
        if self.max_iters is not None:
            kw[_ITER_KWARG.get(solver, "max_iters")] = self.max_iters
        kw.update(self.solver_kwargs if solver == self.solver else self.fallback_kwargs)
        return kw


def build_cvxpy(compiled: CompiledProblem,
                options: SolverOptions) -> tuple[cp.Problem, cp.Variable]:
    """cvxpy problem in the flat variable ``d``: one sparse affine PSD constraint per LMI."""
    import cvxpy as cp

    spec = compiled.spec
    d = cp.Variable(spec.size, name="d")
    cons = []
    for c in compiled.lmis:
        k = c.f0.shape[0]
        mat = cp.reshape(c.A @ d + c.f0.reshape(-1, order="F"), (k, k), order="F")
        shift = (options.eps if c.lmi.strict else options.nonstrict_eps) * np.eye(k)
        cons.append(mat << -shift if c.lmi.sense == "<=0" else mat >> shift)
    for v, sel in spec.bound_selectors():
        margin = options.eps if v.bound == "strict" else options.nonstrict_eps
        if v.kind == "symmetric":
            n = v.shape[0]
            cons.append(cp.reshape(sel @ d, (n, n), order="F") >> margin * np.eye(n))
        else:
            cons.append(sel @ d >= margin)
    obj = cp.Minimize(0.0) if compiled.c is None else cp.Minimize(compiled.c @ d + compiled.c0)
    return cp.Problem(obj, cons), d


def _spectrum(mat: np.ndarray) -> tuple[np.ndarray, float]:
    """Eigenvalues of the symmetric part and the round-off bound ``k eps_mach ||M||_2``."""
    if not np.all(np.isfinite(mat)):
        return np.array([np.nan]), np.inf
    eig = np.linalg.eigvalsh(0.5 * (mat + mat.T))
    return eig, mat.shape[0] * _EPS64 * float(np.max(np.abs(eig)))


@functools.partial(jax.jit, static_argnums=0)
def _unpacked(spec: VariableSpec, d) -> Vars:
    """``spec.unpack(d)`` as one compiled program per layout, not an eager gather per variable
    (each compiled on first use in a new process)."""
    return spec.unpack(d)


def check_point(spec: VariableSpec, lmis: Sequence[LMI], d: Any,
                options: SolverOptions = SolverOptions()) -> PointCheck:
    """Evaluates every LMI (direct JAX call) and variable bound at ``d`` in float64 NumPy."""
    margins, var_margins, failed = {}, {}, []
    with jax.enable_x64(True):
        values = _unpacked(spec, np.asarray(d, dtype=np.float64))
        for lmi in lmis:
            value = lmi.value(values) if lmi.args is None else jitted(lmi.fn)(values, lmi.args)
            eig, roundoff = _spectrum(np.asarray(value, dtype=np.float64))
            signed = margins[lmi.name] = float(eig[-1] if lmi.sense == "<=0" else -eig[0])
            ok = (signed + roundoff <= -options.check_margin if lmi.strict
                  else signed <= options.nonstrict_tol)
            if not ok:
                failed.append(f"LMI {lmi.name!r} ({'strict' if lmi.strict else 'nonstrict'}): "
                              f"signed max eig {signed:.3g}")
        for v in (v for v in spec.variables if v.bound is not None):
            x = np.asarray(values[v.name], dtype=np.float64)
            if v.kind == "symmetric":
                eig, roundoff = _spectrum(x)
                value = float(eig[0])
            else:
                value, roundoff = float(np.min(np.diagonal(x) if x.ndim == 2 else x)), 0.0
            var_margins[v.name] = value
            ok = (value - roundoff >= options.check_margin if v.bound == "strict"
                  else value >= -options.nonstrict_tol)
            if not ok:
                failed.append(f"variable {v.name!r} ({v.bound}): margin {value:.3g}")
    return PointCheck(margins, var_margins, tuple(failed))


_HINT_ERROR = ("try another solver (SolverOptions(solver=...)), rescale the problem, or look "
               "for huge or tiny coefficients in the LMIs")
_HINT_CHECK = ("the returned point violates a constraint: tighten the solver tolerances, raise "
               "eps / nonstrict_eps, or try another solver")


BUILTIN_SOLVERS = ("IPM",)
"""Solvers of jaxverify itself (:mod:`jaxverify.sdp.ipm`), besides cvxpy's."""


def available_solvers() -> list[str]:
    """Solver names accepted by :class:`SolverOptions`: ``IPM`` and cvxpy's installed ones."""
    import cvxpy as cp

    return [*BUILTIN_SOLVERS, *cp.installed_solvers()]


def require_solvers(options: SolverOptions) -> None:
    """Raises SolverError unless ``options.solver`` and ``options.fallback`` are available
    (cvxpy is imported only for a solver that is not built in)."""
    for name in (options.solver, options.fallback):
        if name is not None and name not in BUILTIN_SOLVERS and name not in available_solvers():
            raise SolverError(f"expected a solver in {available_solvers()}, got {name!r}")


class _SolverFailed(Exception):
    """A solver stopped without an answer (cvxpy's ``SolverError``, or the IPM's stall)."""


def _run_ipm(compiled: CompiledProblem, options: SolverOptions):
    """``(cvxpy-style status, point or None, solver info)`` from the built-in IPM."""
    kw = dict(options.kwargs_for("IPM"))
    kw.pop("verbose", None)
    try:
        ipm_options = IPMOptions(**kw)
    except TypeError as exc:
        raise SettingError(f"unknown IPM option in {sorted(kw)}: {exc}") from None
    res = solve_lmi(*from_compiled(compiled, options.eps, options.nonstrict_eps),
                         options=ipm_options)
    info = {"iterations": res.iterations, "solve_time": res.solve_s, "ipm_status": res.status,
            "relative_gap": res.gap, "complementarity": res.complementarity,
            "residuals": list(res.residuals)}
    duals = (dict(zip((c.lmi.name for c in compiled.lmis), lmi_duals(compiled, res.X, res.x)))
             if res.status in ("optimal", "feasible") else {})
    status = {"optimal": "optimal", "feasible": "optimal_inaccurate",
              "infeasible": "infeasible"}.get(res.status)  # cvxpy's status names
    if status is None:
        raise _SolverFailed(
            f"IPM stopped ({res.status}) after {res.iterations} iterations without a feasible "
            f"point (relative LMI residual {res.residuals[1]:.2g}): the problem is probably "
            f"infeasible at these margins, or at the edge of feasibility; a second opinion: "
            f"SolverOptions(solver='CLARABEL') / --solver CLARABEL (minutes at the paper's size)")
    return status, (None if status == "infeasible" else res.y), info, duals


def _run_cvxpy(compiled: CompiledProblem, name: str, options: SolverOptions):
    import cvxpy as cp

    problem, d = build_cvxpy(compiled, options)
    try:
        problem.solve(solver=name, **options.kwargs_for(name))
    except cp.error.SolverError as exc:
        raise _SolverFailed(str(exc)) from exc
    stats = problem.solver_stats
    info = {"iterations": getattr(stats, "num_iters", None),
            "solve_time": getattr(stats, "solve_time", None)}
    duals = {}  # build_cvxpy puts one constraint per LMI first, in order
    for c, con in zip(compiled.lmis, problem.constraints):
        value = con.dual_value
        if value is not None:
            value = np.asarray(value, np.float64).reshape(c.f0.shape)
            duals[c.lmi.name] = 0.5 * (value + value.T)
    return problem.status, d.value, info, duals


def solve(spec: VariableSpec, lmis: Sequence[LMI],
          objective: Callable[[Vars], jax.Array] | None = None,
          options: SolverOptions = SolverOptions()) -> SolveResult:
    """Compiles, solves (fallback on a solver failure), checks the point in float64.

    Args:
        spec: Decision variables.
        lmis: Constraints.
        objective: Affine ``vars -> scalar`` to minimise (e.g. :func:`trace_objective`);
            None for a feasibility problem.
        options: Solver and tolerances.

    Returns:
        A :class:`SolveResult`; infeasibility and solver failures are statuses.

    Raises:
        SolverError: If ``options.solver`` or ``options.fallback`` is not available.
        SettingError, ShapeError: On malformed constraints (see :func:`compile_problem`).
    """
    require_solvers(options)
    t0 = time.perf_counter()
    compiled = compile_problem(spec, lmis, objective)
    t1 = time.perf_counter()
    errors, used, cvx, point, info, duals = [], None, None, None, {}, {}
    for name in (n for n in (options.solver, options.fallback) if n is not None):
        try:
            cvx, point, info, duals = (_run_ipm(compiled, options) if name == "IPM"
                                       else _run_cvxpy(compiled, name, options))
            used = name
            break
        except _SolverFailed as exc:
            errors.append(f"{name}: {str(exc).strip() or type(exc).__name__}")
    t2 = time.perf_counter()
    timings = {"build_s": t1 - t0, "solve_s": t2 - t1, "check_s": 0.0}
    info = {"name": used or options.solver, "status": cvx if used else "solver_error", **info}
    if errors:
        info["errors"] = "; ".join(errors)

    def no_point(status: Status, message: str, hint: str) -> SolveResult:
        return SolveResult(status, None, {}, {}, {}, None, info, timings, message, hint)

    if used is None:
        return no_point(Status.SOLVER_ERROR, "solver failed: " + info["errors"], _HINT_ERROR)
    if cvx in ("infeasible", "infeasible_inaccurate", "infeasible_or_unbounded"):
        return no_point(Status.INFEASIBLE, f"{used} reports {cvx}",
                        "relax the settings (larger margins, smaller region)")
    if cvx in ("unbounded", "unbounded_inaccurate"):
        return no_point(Status.SOLVER_ERROR, f"{used} reports {cvx}", "bound the objective")
    if point is None:
        return no_point(Status.SOLVER_INACCURATE, f"{used} returned no point ({cvx})", _HINT_ERROR)
    x = np.asarray(point, dtype=np.float64)
    check = check_point(spec, lmis, x, options)
    with jax.enable_x64(True):
        variables = {k: np.asarray(v, dtype=np.float64) for k, v in _unpacked(spec, x).items()}
        obj = None if objective is None else float(objective(variables))
    timings["check_s"] = time.perf_counter() - t2
    status, message, hint = Status.VERIFIED, "", ""
    if not check.ok:
        status = Status.CHECK_FAILED if cvx == "optimal" else Status.SOLVER_INACCURATE
        message = f"{used} reports {cvx}, but the float64 check fails: " + "; ".join(check.failed)
        hint = _HINT_CHECK
    return SolveResult(status, x, variables, check.lmi_max_eig, check.variable_margins, obj,
                       info, timings, message, hint, check.failed, duals)
