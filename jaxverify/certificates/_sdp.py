"""Generic SDP machinery: decision-variable specs, affine-LMI compiler, solve, float64 check.

Each certificate writes its LMIs once, as JAX functions of the unpacked decision variables,
affine in them (DESIGN.md, "one JAX definition of each LMI"). :func:`compile_problem` turns
each into ``F(d) = F0 + J d`` (``F0 = fn(0)``, ``J = jacfwd(fn)(0)``, float64, symmetrised),
after checking that ``fn`` is affine; :func:`build_cvxpy` hands cvxpy one sparse affine
expression per LMI. After the solve, :func:`check_point` calls the *original* JAX functions at
the returned point in float64 NumPy; only that check makes a result ``verified`` (DESIGN.md,
convention 7), so a solver's ``optimal_inaccurate`` whose point passes it is ``verified``.

Margins reported (see :mod:`jaxverify.certificates._result`): ``lmi_max_eig``, negative is
good (``lambda_max`` for ``F <= 0``, ``-lambda_min`` for ``F >= 0``); ``variable_margins``,
positive is good (``lambda_min`` of a PSD variable, smallest entry of a sign-bounded one).

Tolerances (fields of :class:`SolverOptions`):

* ``eps`` (1e-6): margin imposed in the solve on strict constraints, ``F <= -eps I``.
* ``nonstrict_eps`` (1e-7): margin imposed in the solve on nonstrict constraints. Solvers
  return points that violate active constraints by their residual (Clarabel: ~1e-8 to 1e-7 at
  its default tolerances, ~5e-9 at the tighter :data:`DEFAULT_SOLVER_KWARGS`); the small margin
  keeps the returned point feasible. It can only make the solve more conservative.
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
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from jaxverify.certificates._result import PointCheck, SolveResult, Status
from jaxverify.errors import SettingError, ShapeError, SolverError

if TYPE_CHECKING:  # cvxpy is imported where it is used: it takes a second to import
    import cvxpy as cp

AFFINE_RTOL = 1e-8
"""Relative tolerance of the affinity test of a compiled function at random probe points."""
AFFINE_PROBE_SEED = 0
"""Seed of the (local, deterministic) probe point of the affinity test."""
DEFAULT_SOLVER_KWARGS: Mapping[str, Mapping[str, Any]] = types.MappingProxyType({
    "CLARABEL": types.MappingProxyType({"tol_feas": 1e-10, "tol_gap_abs": 1e-10,
                                        "tol_gap_rel": 1e-10}),
})
"""Per-solver keyword defaults, overridden by ``SolverOptions.solver_kwargs``."""
_ITER_KWARG = {"CLARABEL": "max_iter", "OSQP": "max_iter", "IPM": "max_iter"}  # others: "max_iters"
_KINDS = ("symmetric", "full", "diagonal", "nonneg_vector", "vector", "scalar", "nonneg_scalar")
_BOUNDS = (None, "nonstrict", "strict")
_EPS64 = float(np.finfo(np.float64).eps)
Vars = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class Var:
    """One named decision variable (build it with :func:`symmetric`, :func:`full`, ...).

    Attributes:
        name: Key in the unpacked dict.
        kind: One of ``symmetric``, ``full``, ``diagonal``, ``nonneg_vector``, ``vector``,
            ``scalar``, ``nonneg_scalar``.
        shape: ``(n,)`` for symmetric, diagonal and vectors, ``(r, c)`` for full, ``()`` else.
        bound: ``None``, ``"nonstrict"`` or ``"strict"``: PSD / PD for a symmetric variable,
            entries ``>= 0`` / ``>= eps`` for the diagonal and nonneg kinds.
    """

    name: str
    kind: str
    shape: tuple[int, ...]
    bound: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SettingError(f"expected a non-empty variable name, got {self.name!r}")
        if self.kind not in _KINDS:
            raise SettingError(f"expected kind in {_KINDS}, got {self.kind!r}")
        ndim = {"full": 2, "scalar": 0, "nonneg_scalar": 0}.get(self.kind, 1)
        shape = tuple(int(s) for s in self.shape)
        if len(shape) != ndim or any(s < 1 for s in shape):
            raise ShapeError(f"expected {ndim} positive sizes for {self.kind} {self.name!r}, "
                             f"got {self.shape}")
        object.__setattr__(self, "shape", shape)
        allowed = {"symmetric": _BOUNDS, "diagonal": _BOUNDS, "nonneg_vector": _BOUNDS[1:],
                   "nonneg_scalar": _BOUNDS[1:]}.get(self.kind, (None,))
        if self.bound not in allowed:
            raise SettingError(f"expected bound in {allowed} for {self.kind} {self.name!r}, "
                               f"got {self.bound!r}")

    @property
    def size(self) -> int:
        """Number of entries in the flat vector (``n(n+1)/2`` for symmetric)."""
        n = self.shape[0] if self.shape else 1
        return n * (n + 1) // 2 if self.kind == "symmetric" else int(np.prod(self.shape, dtype=int))

    def index_map(self) -> np.ndarray:
        """For a symmetric variable: ``(n, n)`` positions into its upper-triangle storage."""
        n = self.shape[0]
        rows, cols = np.triu_indices(n)
        idx = np.zeros((n, n), dtype=np.int64)
        idx[rows, cols] = idx[cols, rows] = np.arange(rows.size)
        return idx

    def unpack(self, seg: jax.Array) -> jax.Array:
        """Storage segment -> value (gather/reshape only)."""
        if self.kind == "symmetric":
            return seg[self.index_map()]
        if self.kind == "diagonal":
            return jnp.diag(seg)
        return seg[0] if not self.shape else seg.reshape(self.shape)

    def pack(self, x: Any) -> jax.Array:
        """Value -> storage segment (upper triangle of symmetric; diagonal may be a vector)."""
        x = jnp.asarray(x)
        n = self.shape[0] if self.shape else 1
        want = {"symmetric": [(n, n)], "diagonal": [(n, n), (n,)]}.get(self.kind, [self.shape])
        if x.shape not in want:
            raise ShapeError(f"expected {self.name} of shape {' or '.join(map(str, want))}, "
                             f"got {x.shape}")
        if self.kind == "symmetric":
            x = x[np.triu_indices(n)]
        return (jnp.diagonal(x) if x.ndim == 2 and self.kind == "diagonal" else x).reshape(-1)


def symmetric(name: str, n: int, psd: str | None = None) -> Var:
    """Symmetric ``n x n``; ``psd``: None, ``"nonstrict"`` (PSD) or ``"strict"`` (``>= eps I``)."""
    return Var(name, "symmetric", (n,), psd)


def full(name: str, rows: int, cols: int) -> Var:
    """Unstructured ``rows x cols`` matrix (stored row-major)."""
    return Var(name, "full", (rows, cols))


def diagonal(name: str, n: int, psd: str | None = None) -> Var:
    """Diagonal ``n x n`` (stored as n entries); ``psd`` bounds its entries as for symmetric."""
    return Var(name, "diagonal", (n,), psd)


def nonneg_vector(name: str, n: int, strict: bool = False) -> Var:
    """Vector with entries ``>= 0`` (``>= eps`` if strict)."""
    return Var(name, "nonneg_vector", (n,), "strict" if strict else "nonstrict")


def vector(name: str, n: int) -> Var:
    """Unconstrained vector of length n."""
    return Var(name, "vector", (n,))


def scalar(name: str) -> Var:
    """Unconstrained scalar."""
    return Var(name, "scalar", ())


def nonneg_scalar(name: str, strict: bool = False) -> Var:
    """Scalar ``>= 0`` (``>= eps`` if strict)."""
    return Var(name, "nonneg_scalar", (), "strict" if strict else "nonstrict")


@dataclasses.dataclass(frozen=True)
class VariableSpec:
    """Ordered variables packed into one flat vector ``d`` (hashable: usable as a static arg).

    Attributes:
        variables: The variables, in storage order.
    """

    variables: tuple[Var, ...]

    def __post_init__(self) -> None:
        variables = tuple(self.variables)
        if not all(isinstance(v, Var) for v in variables):
            raise SettingError("expected a sequence of Var (use symmetric(), full(), ...)")
        names = [v.name for v in variables]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise SettingError(f"expected unique variable names, got duplicates {dupes}")
        object.__setattr__(self, "variables", variables)

    @classmethod
    def of(cls, *variables: Var) -> VariableSpec:
        """``VariableSpec.of(symmetric("P", 3, psd="strict"), nonneg_vector("lam", 2))``."""
        return cls(tuple(variables))

    @property
    def names(self) -> tuple[str, ...]:
        """Variable names in storage order."""
        return tuple(v.name for v in self.variables)

    @property
    def size(self) -> int:
        """Length of ``d``."""
        return sum(v.size for v in self.variables)

    def slices(self) -> dict[str, slice]:
        """Slice of ``d`` holding each variable."""
        out, start = {}, 0
        for v in self.variables:
            out[v.name], start = slice(start, start + v.size), start + v.size
        return out

    def unpack(self, d: Any) -> Vars:
        """``d`` of shape ``(size,)`` -> dict name -> array; jit/grad/vmap-safe jnp indexing."""
        d = jnp.asarray(d)
        if d.shape != (self.size,):
            raise ShapeError(f"expected d of shape ({self.size},), got {d.shape}")
        sl = self.slices()
        return {v.name: v.unpack(d[sl[v.name]]) for v in self.variables}

    def pack(self, values: Mapping[str, Any]) -> jax.Array:
        """Dict name -> array -> ``d`` (inverse of :meth:`unpack` on symmetric values)."""
        missing = [n for n in self.names if n not in values]
        extra = [n for n in values if n not in self.names]
        if missing or extra:
            raise SettingError(f"expected values for {list(self.names)}; missing {missing}, "
                               f"unexpected {extra}")
        return jnp.concatenate([v.pack(values[v.name]) for v in self.variables])


@dataclasses.dataclass(frozen=True)
class LMI:
    """The inequality ``sym F(vars) <= 0`` (or ``>= 0``), ``F`` affine in the variables.

    ``F(vars) = fn(vars)``, or ``fn(vars, args)`` when ``args`` is given. The second form is the
    fast one: ``fn`` must then be hashable (a module-level function or a frozen dataclass with
    ``__call__``) and ``args`` a pytree of arrays and numbers; :func:`compile_problem` compiles
    its linearisation once per ``(fn, variables)`` and reuses it for every ``args`` of the same
    shapes (the LMIs of a grid of certificates).

    Attributes:
        name: Constraint name, e.g. ``"ma1_vartheta_u"``.
        fn: JAX function to a ``(k, k)`` matrix; its symmetric part counts.
        strict: If True, ``<= -eps I`` (``>= eps I``) in the solve, with margin in the check.
        sense: ``"<=0"`` (negative semidefinite) or ``">=0"`` (positive semidefinite).
        args: None, or the second argument of ``fn``.
    """

    name: str
    fn: Callable[..., jax.Array]
    strict: bool
    sense: str = "<=0"
    args: Any = None

    def __post_init__(self) -> None:
        if self.sense not in ("<=0", ">=0"):
            raise SettingError(f"expected sense '<=0' or '>=0' for {self.name!r}, "
                               f"got {self.sense!r}")
        if not callable(self.fn):
            raise SettingError(f"expected a callable fn for LMI {self.name!r}")

    def value(self, variables: Vars) -> jax.Array:
        """``F(variables)``."""
        return self.fn(variables) if self.args is None else self.fn(variables, self.args)


@dataclasses.dataclass(frozen=True, eq=False)
class CompiledLMI:
    """``sym fn(unpack(d)) = f0 + reshape(A @ d, (k, k), order="F")``, A sparse ``(k*k, size)``."""

    lmi: LMI
    f0: np.ndarray
    A: sp.csc_matrix

    def evaluate(self, d: Any) -> np.ndarray:
        """The compiled affine map at ``d`` (NumPy float64)."""
        k = self.f0.shape[0]
        return self.f0 + (self.A @ np.asarray(d, dtype=np.float64)).reshape((k, k), order="F")


@dataclasses.dataclass(frozen=True, eq=False)
class CompiledProblem:
    """Output of :func:`compile_problem`: LMIs, objective ``c @ d + c0`` (``c`` None: none)."""

    spec: VariableSpec
    lmis: tuple[CompiledLMI, ...]
    c: np.ndarray | None
    c0: float


def _linearise(f: Callable[[jax.Array], jax.Array], m: int,
               what: str) -> tuple[np.ndarray, np.ndarray]:
    """Value at 0 and Jacobian ``(*out, m)`` of ``f`` (one jacfwd); raises if not affine."""
    zero = jnp.zeros(m, dtype=jnp.float64)
    jac, val = jax.jacfwd(lambda d: (f(d),) * 2, has_aux=True)(zero)
    f0, jac = np.asarray(val, dtype=np.float64), np.asarray(jac, dtype=np.float64)
    if not (np.all(np.isfinite(f0)) and np.all(np.isfinite(jac))):
        raise SettingError(f"{what} or its Jacobian is not finite at d = 0")
    jac2 = jac.reshape(-1, m)
    probe = np.random.default_rng(AFFINE_PROBE_SEED).standard_normal(m)
    for p in (probe, -probe):
        got = np.asarray(f(jnp.asarray(p)), dtype=np.float64).reshape(-1)
        _check_affine(what, got, f0.reshape(-1), jac2, p)
    return f0, jac


@functools.lru_cache(maxsize=256)
def _jitted_linearisation(fn: Callable[..., jax.Array], spec: VariableSpec):
    """``args -> (F(0), dF/dd, F(probe), F(-probe))`` for ``F = fn(unpack(d), args)``, jitted.

    One ``jacfwd`` per variable: a variable's tangent then flows only through the terms it
    enters (jacfwd in the flat ``d`` would push all ``m`` tangents through every term).
    """
    def linearisation(args, probe):
        zero = spec.unpack(jnp.zeros(spec.size))
        f0 = jnp.asarray(fn(zero, args))
        jacs = []
        for var in spec.variables:
            def of_var(seg, var=var):
                return jnp.asarray(fn({**zero, var.name: var.unpack(seg)}, args))
            jacs.append(jax.jacfwd(of_var)(jnp.zeros(var.size)).reshape(*f0.shape, var.size))
        return (f0, jnp.concatenate(jacs, axis=-1), jnp.asarray(fn(spec.unpack(probe), args)),
                jnp.asarray(fn(spec.unpack(-probe), args)))
    return jax.jit(linearisation)


@functools.lru_cache(maxsize=256)
def _jitted(fn: Callable[..., jax.Array]) -> Callable[..., jax.Array]:
    """``jax.jit(fn)``, one per hashable LMI function (the check of :func:`check_point`)."""
    return jax.jit(fn)


def _linearise_cached(lmi: LMI, spec: VariableSpec) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_linearise` for an LMI with ``args``, through :func:`_jitted_linearisation`."""
    m = spec.size
    probe = np.random.default_rng(AFFINE_PROBE_SEED).standard_normal(m)
    try:
        lin = _jitted_linearisation(lmi.fn, spec)
    except TypeError as exc:  # fn not hashable
        raise SettingError(f"expected a hashable fn for LMI {lmi.name!r} with args: {exc}") \
            from None
    f0, jac, f_pos, f_neg = (np.asarray(a, dtype=np.float64) for a in lin(lmi.args, probe))
    what = f"LMI {lmi.name!r}"
    if not (np.all(np.isfinite(f0)) and np.all(np.isfinite(jac))):
        raise SettingError(f"{what} or its Jacobian is not finite at d = 0")
    jac2 = jac.reshape(-1, m)
    for p, got in ((probe, f_pos), (-probe, f_neg)):
        _check_affine(what, got.reshape(-1), f0.reshape(-1), jac2, p)
    return f0, jac


def _check_affine(what: str, got: np.ndarray, f0: np.ndarray, jac2: np.ndarray,
                  p: np.ndarray) -> None:
    scale = 1.0 + np.max(np.abs(f0)) + np.max(np.abs(jac2) @ np.abs(p))
    err = float(np.max(np.abs(got - f0 - jac2 @ p)))
    if not err <= AFFINE_RTOL * scale:
        raise SettingError(
            f"{what} is not affine in the decision variables: at a random point it differs "
            f"from its linearisation at 0 by {err:.3g} (relative {err / scale:.3g}, "
            f"expected <= {AFFINE_RTOL:g})")


def _out_shape(f: Callable[[jax.Array], jax.Array], m: int) -> tuple[int, ...]:
    return jax.eval_shape(f, jax.ShapeDtypeStruct((m,), jnp.float64)).shape


def compile_problem(spec: VariableSpec, lmis: Sequence[LMI],
                    objective: Callable[[Vars], jax.Array] | None = None) -> CompiledProblem:
    """Compiles LMIs and an affine objective (minimised) to sparse affine maps of ``d``.

    Raises:
        SettingError: Duplicate LMI names, no variables, a function not affine or not finite.
        ShapeError: An LMI not returning a square matrix, or the objective not a scalar.
    """
    names = [lmi.name for lmi in lmis]
    if len(set(names)) != len(names):
        raise SettingError(f"expected unique LMI names, got {names}")
    m = spec.size
    if m == 0:
        raise SettingError("expected at least one decision variable")
    compiled = []
    with jax.enable_x64(True):
        for lmi in lmis:
            fn = lambda d, lmi=lmi: jnp.asarray(lmi.value(spec.unpack(d)))  # noqa: E731
            shape = _out_shape(fn, m) if lmi.args is None else None
            if shape is None:
                f0, jac = _linearise_cached(lmi, spec)
                shape = f0.shape
            if len(shape) != 2 or shape[0] != shape[1]:
                raise ShapeError(f"expected LMI {lmi.name!r} to return a square matrix, "
                                 f"got shape {shape}")
            if lmi.args is None:
                f0, jac = _linearise(fn, m, f"LMI {lmi.name!r}")
            k = shape[0]
            jac = 0.5 * (jac + jac.transpose(1, 0, 2))
            a = sp.csc_matrix(jac.transpose(1, 0, 2).reshape(k * k, m))  # row i + k j: order F
            compiled.append(CompiledLMI(lmi, 0.5 * (f0 + f0.T), a))
        c, c0 = None, 0.0
        if objective is not None:
            obj = lambda d: jnp.asarray(objective(spec.unpack(d)))  # noqa: E731
            if _out_shape(obj, m) != ():
                raise ShapeError(f"expected the objective to return a scalar, "
                                 f"got shape {_out_shape(obj, m)}")
            v0, c = _linearise(obj, m, "the objective")
            c0 = float(v0)
    return CompiledProblem(spec, tuple(compiled), c, c0)


def trace_objective(name: str, weight: Any | None = None) -> Callable[[Vars], jax.Array]:
    """Objective ``trace(weight @ vars[name])``, or ``trace(vars[name])`` if weight is None."""
    def objective(v: Vars) -> jax.Array:
        return jnp.trace(v[name] if weight is None else jnp.asarray(weight) @ v[name])
    return objective


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """Solver choice and tolerances (their meaning: see the module docstring).

    Attributes:
        solver: ``"IPM"`` (built in, :mod:`jaxverify.certificates._ipm`) or a cvxpy solver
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
    fallback: str | None = "CLARABEL"
    eps: float = 1e-6
    nonstrict_eps: float = 1e-7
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
    slices = spec.slices()
    for v in spec.variables:
        if v.bound is None:
            continue
        margin = options.eps if v.bound == "strict" else options.nonstrict_eps
        sl = slices[v.name]
        if v.kind == "symmetric":
            n = v.shape[0]
            cols = sl.start + v.index_map().reshape(-1, order="F")
            sel = sp.csc_matrix((np.ones(n * n), (np.arange(n * n), cols)),
                                shape=(n * n, spec.size))
            cons.append(cp.reshape(sel @ d, (n, n), order="F") >> margin * np.eye(n))
        else:
            cons.append(d[sl] >= margin)
    obj = cp.Minimize(0.0) if compiled.c is None else cp.Minimize(compiled.c @ d + compiled.c0)
    return cp.Problem(obj, cons), d


def _spectrum(mat: np.ndarray) -> tuple[np.ndarray, float]:
    """Eigenvalues of the symmetric part and the round-off bound ``k eps_mach ||M||_2``."""
    if not np.all(np.isfinite(mat)):
        return np.array([np.nan]), np.inf
    eig = np.linalg.eigvalsh(0.5 * (mat + mat.T))
    return eig, mat.shape[0] * _EPS64 * float(np.max(np.abs(eig)))


def check_point(spec: VariableSpec, lmis: Sequence[LMI], d: Any,
                options: SolverOptions = SolverOptions()) -> PointCheck:
    """Evaluates every LMI (direct JAX call) and variable bound at ``d`` in float64 NumPy."""
    margins, var_margins, failed = {}, {}, []
    with jax.enable_x64(True):
        values = spec.unpack(jnp.asarray(np.asarray(d, dtype=np.float64)))
        for lmi in lmis:
            value = lmi.value(values) if lmi.args is None else _jitted(lmi.fn)(values, lmi.args)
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
"""Solvers of jaxverify itself (:mod:`jaxverify.certificates._ipm`), besides cvxpy's."""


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
    from jaxverify.certificates import _ipm

    kw = dict(options.kwargs_for("IPM"))
    kw.pop("verbose", None)
    try:
        ipm_options = _ipm.IPMOptions(**kw)
    except TypeError as exc:
        raise SettingError(f"unknown IPM option in {sorted(kw)}: {exc}") from None
    res = _ipm.solve_lmi(*_ipm.from_compiled(compiled, options.eps, options.nonstrict_eps),
                         options=ipm_options)
    info = {"iterations": res.iterations, "solve_time": res.solve_s, "ipm_status": res.status,
            "relative_gap": res.gap, "complementarity": res.complementarity,
            "residuals": list(res.residuals)}
    status = {"optimal": "optimal", "feasible": "optimal_inaccurate",
              "infeasible": "infeasible"}.get(res.status)  # cvxpy's status names
    if status is None:
        raise _SolverFailed(
            f"IPM stopped ({res.status}) after {res.iterations} iterations without a feasible "
            f"point (relative LMI residual {res.residuals[1]:.2g}): the problem is probably "
            f"infeasible at these margins, or at the edge of feasibility; a second opinion: "
            f"SolverOptions(solver='CLARABEL') / --solver CLARABEL (minutes at the paper's size)")
    return status, (None if status == "infeasible" else res.y), info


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
    return problem.status, d.value, info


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
    errors, used, cvx, point, info = [], None, None, None, {}
    for name in (n for n in (options.solver, options.fallback) if n is not None):
        try:
            cvx, point, info = (_run_ipm(compiled, options) if name == "IPM"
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
        values = spec.unpack(jnp.asarray(x))
        obj = None if objective is None else float(objective(values))
    variables = {k: np.asarray(v, dtype=np.float64) for k, v in values.items()}
    timings["check_s"] = time.perf_counter() - t2
    status, message, hint = Status.VERIFIED, "", ""
    if not check.ok:
        status = Status.CHECK_FAILED if cvx == "optimal" else Status.SOLVER_INACCURATE
        message = f"{used} reports {cvx}, but the float64 check fails: " + "; ".join(check.failed)
        hint = _HINT_CHECK
    return SolveResult(status, x, variables, check.lmi_max_eig, check.variable_margins, obj,
                       info, timings, message, hint, check.failed)
