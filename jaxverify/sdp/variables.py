"""Decision variables of the SDPs: named specs packed into one flat vector ``d``.

:class:`VariableSpec` orders the variables; each certificate's LMIs are JAX functions of the
unpacked dict (:meth:`VariableSpec.unpack`), compiled by :mod:`jaxverify.sdp.compile`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from jaxverify.errors import SettingError, ShapeError

_KINDS = ("symmetric", "full", "diagonal", "nonneg_vector", "vector", "scalar", "nonneg_scalar")
_BOUNDS = (None, "nonstrict", "strict")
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

    def bound_selectors(self) -> list[tuple[Var, sp.csc_matrix]]:
        """Each sign- or PSD-bounded variable with the sparse ``S`` for which ``S @ d`` is its
        value: the ``n * n`` entries (column-major) of a symmetric one, the stored entries of
        the others (what the solvers constrain)."""
        out, slices = [], self.slices()
        for v in self.variables:
            if v.bound is None:
                continue
            sl = slices[v.name]
            if v.kind == "symmetric":
                cols = sl.start + v.index_map().reshape(-1, order="F")
            else:
                cols = np.arange(sl.start, sl.stop)
            out.append((v, sp.csc_matrix((np.ones(cols.size), (np.arange(cols.size), cols)),
                                         shape=(cols.size, self.size))))
        return out

    def pack(self, values: Mapping[str, Any]) -> jax.Array:
        """Dict name -> array -> ``d`` (inverse of :meth:`unpack` on symmetric values)."""
        missing = [n for n in self.names if n not in values]
        extra = [n for n in values if n not in self.names]
        if missing or extra:
            raise SettingError(f"expected values for {list(self.names)}; missing {missing}, "
                               f"unexpected {extra}")
        return jnp.concatenate([v.pack(values[v.name]) for v in self.variables])


Shapes = Mapping[str, tuple[tuple[int, ...], str]]
"""``name -> (shape, kind)``, kind ``"pd"`` (symmetric, strictly positive definite), ``"full"``,
``"nonneg"`` (vector, entries >= 0) or ``"pos"`` (scalar > 0): how the certificates state their
decision variables."""


def spec_from_shapes(shapes: Shapes) -> VariableSpec:
    """The :class:`VariableSpec` of a ``name -> (shape, kind)`` table (:data:`Shapes`)."""
    make = {"pd": lambda name, shape: symmetric(name, shape[0], psd="strict"),
            "full": lambda name, shape: full(name, *shape),
            "nonneg": lambda name, shape: nonneg_vector(name, shape[0]),
            "pos": lambda name, shape: nonneg_scalar(name, strict=True)}
    out = []
    for name, (shape, kind) in shapes.items():
        if kind not in make:
            raise SettingError(f"expected kind in {tuple(make)} for {name!r}, got {kind!r}")
        out.append(make[kind](name, shape))
    return VariableSpec(tuple(out))


def take(values: Mapping[str, Any], shapes: Shapes, names: tuple[str, ...]) -> Vars:
    """``values[name]`` as JAX arrays for each of ``names``, checked against ``shapes`` (a
    one-entry vector may come as a scalar).

    Raises:
        ShapeError: A variable missing or of another shape.
    """
    out = {}
    for name in names:
        want = shapes[name][0]
        if name not in values:
            raise ShapeError(f"expected decision variable {name!r} of shape {want}, got none")
        value = jnp.asarray(values[name])
        if want == (1,) and value.ndim == 0:
            value = jnp.atleast_1d(value)
        if tuple(value.shape) != want:
            raise ShapeError(f"expected {name} of shape {want}, got {tuple(value.shape)}")
        out[name] = value
    return out
