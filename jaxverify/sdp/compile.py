"""Affine-LMI compiler: each LMI, a JAX function of the decision variables, as ``F0 + J d``.

Each certificate writes its LMIs once, as JAX functions of the unpacked decision variables,
affine in them (DESIGN.md, "one JAX definition of each LMI"). :func:`compile_problem` turns
each into ``F(d) = F0 + J d`` (``F0 = fn(0)``, ``J = jacfwd(fn)(0)``, float64, symmetrised,
sparse), after checking that ``fn`` is affine at a random probe point. The solvers
(:mod:`jaxverify.sdp.solve`) work on this compiled form; the float64 check calls the
original functions again. Where JAX's persistent compilation cache is set (the command line),
the linearisations of the LMIs with ``args`` are kept as stored exports
(:mod:`jaxverify.sdp.exported`), so that a new process does not trace them again.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from jaxverify._pytree import array_module
from jaxverify.sdp.exported import stored_call
from jaxverify.sdp.variables import Vars, VariableSpec
from jaxverify.errors import SettingError, ShapeError

AFFINE_RTOL = 1e-8
"""Relative tolerance of the affinity test of a compiled function at random probe points."""
AFFINE_PROBE_SEED = 0
"""Seed of the (local, deterministic) probe point of the affinity test."""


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
    probe = np.random.default_rng(AFFINE_PROBE_SEED).standard_normal(m)

    @jax.jit  # one trace and one (cached) compilation instead of op-by-op dispatch
    def linearisation(probe):
        jac, val = jax.jacfwd(lambda d: (f(d),) * 2, has_aux=True)(jnp.zeros(m))
        return val, jac, f(probe), f(-probe)

    val, jac, *probed = linearisation(probe)
    f0, jac = np.asarray(val, dtype=np.float64), np.asarray(jac, dtype=np.float64)
    if not (np.all(np.isfinite(f0)) and np.all(np.isfinite(jac))):
        raise SettingError(f"{what} or its Jacobian is not finite at d = 0")
    jac2 = jac.reshape(-1, m)
    for p, got in zip((probe, -probe), probed):
        _check_affine(what, np.asarray(got, dtype=np.float64).reshape(-1), f0.reshape(-1), jac2, p)
    return f0, jac


@functools.lru_cache(maxsize=256)
def _jitted_linearisation(fn: Callable[..., jax.Array], spec: VariableSpec):
    """``(args, probe) -> (F(0), columns, F(probe), F(-probe))`` for ``F = fn(unpack(d), args)``,
    jitted; ``columns`` holds one ``(var.size, *F.shape)`` array per variable, its rows the
    derivatives of F in that variable's entries (:func:`_sparse_jacobian` reads them).

    One batch of JVPs per variable: a variable's tangent then flows only through the terms it
    enters (jacfwd in the flat ``d`` would push all ``m`` tangents through every term). Each
    array is left in the layout the batch produces, so no transpose or concatenation of the
    (mostly zero) dense Jacobian is made; symmetrising and the affinity test happen on its
    sparse form.
    """
    def linearisation(args, probe):
        zero = spec.unpack(jnp.zeros(spec.size))
        f0 = jnp.asarray(fn(zero, args))
        columns = []
        for var in spec.variables:
            def of_var(seg, var=var):
                return jnp.asarray(fn({**zero, var.name: var.unpack(seg)}, args))
            tangent = lambda t, var=var: jax.jvp(of_var, (jnp.zeros(var.size),), (t,))[1]  # noqa: E731
            columns.append(jax.vmap(tangent)(jnp.eye(var.size)))
        probed = tuple(jnp.asarray(fn(spec.unpack(p), args)) for p in (probe, -probe))
        return f0, tuple(columns), *probed
    return jax.jit(linearisation)


def _sparse_jacobian(columns: Sequence[Any], rows: int) -> sp.csc_matrix:
    """The Jacobian ``(rows, m)`` from the per-variable arrays of :func:`_jitted_linearisation`
    (row ``r`` of a variable's array is the column of its ``r``-th entry, in C order)."""
    row, col, data, start = [], [], [], 0
    for block in columns:
        block = np.asarray(block, dtype=np.float64).reshape(-1, rows)
        flat = np.flatnonzero(block)
        c, r = np.divmod(flat, rows)
        row.append(r), col.append(c + start), data.append(block.reshape(-1)[flat])
        start += block.shape[0]
    col = np.concatenate(col)  # compile_problem refuses a problem without variables
    indptr = np.searchsorted(col, np.arange(start + 1))  # col is sorted: flatnonzero's order
    return sp.csc_matrix((np.concatenate(data), np.concatenate(row), indptr),
                         shape=(rows, start))


def _symmetric_part(J: sp.csc_matrix, k: int) -> sp.csc_matrix:
    """``(J + T J) / 2`` where ``T`` swaps rows ``i k + j`` and ``j k + i``: the coefficients of
    ``sym F``; exact cancellations are dropped."""
    coo = J.tocoo()
    i, j = np.divmod(coo.row, k)
    rows = np.concatenate([coo.row, j * k + i])
    cols = np.concatenate([coo.col, coo.col])
    half = 0.5 * np.concatenate([coo.data, coo.data])  # 0.5 a + 0.5 b == 0.5 (a + b) exactly
    S = sp.csc_matrix((half, (rows, cols)), shape=J.shape)
    S.eliminate_zeros()
    S.sort_indices()
    return S


@functools.lru_cache(maxsize=256)
def jitted(fn: Callable[..., jax.Array]) -> Callable[..., jax.Array]:
    """``jax.jit(fn)``, one per hashable LMI function (the float64 check,
    :func:`~jaxverify.sdp.solve.check_point`)."""
    return jax.jit(fn)


def _linearise_cached(lmi: LMI, spec: VariableSpec) -> tuple[np.ndarray, sp.csc_matrix]:
    """The symmetric parts of F(0) and of the Jacobian (sparse, ``(k*k, m)``) of an LMI with
    ``args``, through :func:`_jitted_linearisation`; raises as :func:`_linearise` does, and
    :class:`ShapeError` where F is not square."""
    probe = np.random.default_rng(AFFINE_PROBE_SEED).standard_normal(spec.size)
    try:
        lin = _jitted_linearisation(lmi.fn, spec)
    except TypeError as exc:  # fn not hashable
        raise SettingError(f"expected a hashable fn for LMI {lmi.name!r} with args: {exc}") \
            from None
    f0, columns, *probed = stored_call(lin, (lmi.args, probe), (lmi.fn, spec))
    f0 = np.asarray(f0, dtype=np.float64)
    k = _check_square(lmi.name, f0.shape)
    J = _sparse_jacobian(columns, k * k)  # rows in C order: i k + j
    what = f"LMI {lmi.name!r}"
    if not (np.all(np.isfinite(f0)) and np.all(np.isfinite(J.data))):
        raise SettingError(f"{what} or its Jacobian is not finite at d = 0")
    for got, p in zip(probed, (probe, -probe)):
        _check_affine(what, np.asarray(got, dtype=np.float64).reshape(-1), f0.reshape(-1), J, p)
    return 0.5 * (f0 + f0.T), _symmetric_part(J, k)


def _check_square(name: str, shape: tuple[int, ...]) -> int:
    """``k`` of a ``(k, k)`` shape; raises :class:`ShapeError` for any other."""
    if len(shape) != 2 or shape[0] != shape[1]:
        raise ShapeError(f"expected LMI {name!r} to return a square matrix, got shape {shape}")
    return shape[0]


def _not_affine(what: str, err: float, scale: float) -> str:
    return (f"{what} is not affine in the decision variables: at a random point it differs "
            f"from its linearisation at 0 by {err:.3g} (relative {err / scale:.3g}, "
            f"expected <= {AFFINE_RTOL:g})")


def _check_affine(what: str, got: np.ndarray, f0: np.ndarray, jac2, p: np.ndarray) -> None:
    """Raises unless ``got = f0 + jac2 @ p`` to :data:`AFFINE_RTOL` (``jac2`` dense or sparse)."""
    scale = 1.0 + np.max(np.abs(f0)) + np.max(abs(jac2) @ np.abs(p))
    err = float(np.max(np.abs(got - f0 - jac2 @ p)))
    if not err <= AFFINE_RTOL * scale:
        raise SettingError(_not_affine(what, err, scale))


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
            if lmi.args is not None:
                f0, A = _linearise_cached(lmi, spec)
            else:
                fn = lambda d, lmi=lmi: jnp.asarray(lmi.value(spec.unpack(d)))  # noqa: E731
                k = _check_square(lmi.name, _out_shape(fn, m))
                f0, jac = _linearise(fn, m, f"LMI {lmi.name!r}")
                f0, jac = 0.5 * (f0 + f0.T), 0.5 * (jac + jac.transpose(1, 0, 2))
                # jac is symmetric in its first two axes: row i k + j is row i + k j (order F)
                A = sp.csc_matrix(jac.reshape(k * k, m))
            compiled.append(CompiledLMI(lmi, f0, A))
        c, c0 = None, 0.0
        if isinstance(objective, TraceObjective):  # one compiled linearisation for every weight
            f0, A = _linearise_cached(objective.as_lmi(spec), spec)
            c, c0 = A.toarray()[0], float(f0[0, 0])
        elif objective is not None:
            obj = lambda d: jnp.asarray(objective(spec.unpack(d)))  # noqa: E731
            if _out_shape(obj, m) != ():
                raise ShapeError(f"expected the objective to return a scalar, "
                                 f"got shape {_out_shape(obj, m)}")
            v0, c = _linearise(obj, m, "the objective")
            c0 = float(v0)
    return CompiledProblem(spec, tuple(compiled), c, c0)


@dataclasses.dataclass(frozen=True)
class _WeightedTrace:
    """``trace(weight @ vars[name])`` as a 1 x 1 matrix, the weight its ``args``."""

    name: str

    def __call__(self, v: Vars, weight: jax.Array) -> jax.Array:
        return jnp.reshape(jnp.trace(weight @ v[self.name]), (1, 1))


@dataclasses.dataclass(frozen=True, eq=False)
class TraceObjective:
    """The objective ``trace(weight @ vars[name])`` (``trace(vars[name])`` if weight is None);
    :func:`compile_problem` linearises it once per variable layout for every ``weight`` (the
    steps of a log det majorization each have their own)."""

    name: str
    weight: Any | None = None

    def __call__(self, v: Vars) -> jax.Array:
        xp = array_module(v[self.name], self.weight)
        x = xp.asarray(v[self.name])
        return xp.trace(x if self.weight is None else xp.asarray(self.weight, x.dtype) @ x)

    def as_lmi(self, spec: VariableSpec) -> LMI:
        """The objective as a 1 x 1 :class:`LMI` with ``args`` (the weight)."""
        if self.name not in spec.names:
            raise SettingError(f"expected the objective's variable {self.name!r} in "
                               f"{list(spec.names)}")
        shape = jax.eval_shape(lambda d: spec.unpack(d)[self.name],
                               jax.ShapeDtypeStruct((spec.size,), jnp.float64)).shape
        if len(shape) != 2 or (self.weight is None and shape[0] != shape[1]):
            raise ShapeError(f"expected the objective's variable {self.name!r} a square matrix, "
                             f"got shape {shape}")
        weight = np.eye(shape[0]) if self.weight is None else np.asarray(self.weight, np.float64)
        if weight.shape != (shape[1], shape[0]):
            raise ShapeError(f"expected the objective's weight of shape {(shape[1], shape[0])}, "
                             f"got {weight.shape}")
        return LMI("the objective", _WeightedTrace(self.name), False, args=weight)


def trace_objective(name: str, weight: Any | None = None) -> TraceObjective:
    """Objective ``trace(weight @ vars[name])``, or ``trace(vars[name])`` if weight is None."""
    return TraceObjective(name, weight)
