"""A primal-dual interior-point method for LMI problems, on the Schur complement in ``d``.

Problem (the form every certificate compiles to, :mod:`jaxverify.sdp.solve`)::

    minimise c^T y   s.t.   S_b = F_b0 + mat(A_b y) >= 0  (PSD blocks),   s = h + G y >= 0,

with its conic dual ``max -sum <F_b0, X_b> - h^T x`` s.t. ``A^T(X) + G^T x = c``, ``X, x >= 0``.
The method is the infeasible-start path-following method of SDPT3 (Toh, Todd, Tutuncu 1999):
HKM search direction, Mehrotra predictor-corrector, one Cholesky factorisation of the Schur
complement ``M_ij = sum_b tr(A_bi X_b A_bj S_b^-1) + (G^T diag(x/s) G)_ij`` per iteration.

Cost. Clarabel (and every solver that works in the primal cone) factorises a dense block of
size ``k(k+1)/2`` per PSD cone; here the linear algebra is ``k x k`` and ``m x m``. Forming M is
the bulk. A variable whose coefficient matrix is ``e_p y^T + y e_p^T`` (a *pivot* form) costs
``O(k)``: the free matrices ``N_1, N_2`` of Theorem 1, most of the variables, are of this form,
and their part of M is a few ``K x K`` gathers and products (:func:`_single_schur`). The
other variables of a large block enter through their eigen-decomposition, those of the small
blocks (region, range) densely, stacked by size. M and its Cholesky factor are one
jit-compiled XLA computation per problem layout (float64), in which XLA fuses the gathers and
products; the rest of an iteration (search direction, step length) is NumPy / LAPACK.

The iterate ``S`` is kept strictly positive definite; once a full dual step is taken the
residual ``F_b0 + mat(A_b y) - S_b`` is zero (to round-off) and every later ``y`` is strictly
feasible, so the returned point passes the a-posteriori check with the margins built into
``F_b0`` (:mod:`jaxverify.sdp.solve` re-checks it in float64 anyway).
Infeasibility is detected from the dual ray: ``X, x >= 0`` with ``A^T(X) + G^T x`` small
against ``-sum <F_b0, X_b> - h^T x > 0`` certifies that no ``y`` satisfies the constraints.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

RANK_RTOL = 1e-12
"""Relative tolerance (on the Gram matrix, i.e. squared) of the dependent-column test."""
REFINE_STEPS = 3
"""Iterative-refinement steps of each Schur-complement solve."""
EIG_RTOL = 1e-13
"""Eigenvalues below this (relative) are dropped from a variable's eigen-decomposition."""
SMALL_BLOCK = 16
"""Blocks up to this size are stacked by size and handled densely, in batch."""


@dataclasses.dataclass(frozen=True)
class IPMOptions:
    """Tolerances and limits of :func:`solve_lmi` (all relative to the data's scale).

    Attributes:
        tol_gap: stop when the relative duality gap is below this (and residuals below tol_feas).
        tol_feas: relative primal / dual residual for optimality.
        tol_infeas: relative size of the dual ray residual that certifies infeasibility.
        tol_infeas_stalled: the same test, applied when the steps stall without a feasible point.
        tol_compl: stop with status ``feasible`` once ``y`` is feasible and the complementarity
            ``<X, S> / (1 + |c^T y|)`` is below this (the conic dual's residual may stall).
        tol_stagnation: ... or once ``c^T y`` changed by less than this (relative) three
            times in a row while the complementarity is below ``tol_stagnation_compl``.
        max_iter: iteration limit.
    """

    tol_gap: float = 1e-6
    tol_feas: float = 1e-9
    tol_infeas: float = 1e-6
    tol_infeas_stalled: float = 1e-4
    tol_compl: float = 1e-8
    tol_stagnation: float = 1e-7
    tol_stagnation_compl: float = 1e-5
    max_iter: int = 100


@dataclasses.dataclass(frozen=True)
class IPMResult:
    """Outcome: ``status`` in ``optimal``, ``feasible`` (see :class:`IPMOptions`),
    ``infeasible``, ``max_iter``, ``stalled``; ``y`` the last (feasible, if any) iterate.

    ``X`` (one ``(k, k)`` matrix per block of ``blocks_data``, in its order) and ``x`` (one
    entry per row of ``h + G y >= 0``) are the dual iterate at the end, in the unscaled
    problem's units: ``A^T(X) + G^T x ~ c`` and, at ``optimal``, ``<S, X> + s^T x ~ 0``. They
    are the multipliers of the sensitivity ``dv/dtheta = -sum <X_b, dS_b/dtheta>`` of the
    optimal value; at ``feasible`` the dual side had not converged and they are approximate
    (``residuals[0]`` says how far ``A^T(X) + G^T x`` is from ``c``)."""

    status: str
    y: np.ndarray
    iterations: int
    primal_objective: float
    gap: float
    complementarity: float
    residuals: tuple[float, float]
    solve_s: float
    X: tuple[np.ndarray, ...] = ()
    x: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))


@dataclasses.dataclass(frozen=True, eq=False)
class _Group:
    """``g`` PSD blocks of one size ``k``: ``S_t = f0[t] + mat(A y)[t]``, with the layout of
    their Schur-complement contribution precomputed (pivot terms only for a single block)."""

    f0: np.ndarray  # (g, k, k)
    A: sp.csr_matrix  # (g*k*k, m); rows t*k*k + i*k + j (symmetric, so either order)
    dense: np.ndarray  # variable indices used densely
    A_dense: np.ndarray  # (len(dense), g, k, k)
    pivots: np.ndarray  # (K,) pivot row of each pivot term (g == 1 only)
    Y: np.ndarray  # (k, U) the distinct vectors y (N_i's entries in one row share theirs)
    y_index: np.ndarray  # (K,) which of them each pivot term has
    piv_vars: np.ndarray  # the variable of each pivot term (one pivot per variable)
    V: np.ndarray  # (k, R) eigenvectors of the other variables' matrices (g == 1 only)
    eig_lam: np.ndarray  # (R,) their eigenvalues
    eig_vars: np.ndarray  # variables in eigen form, increasing
    eig_seg: np.ndarray  # (R,) which of them each eigen term belongs to


def _pivot_forms(A: sp.csc_matrix, k: int):
    """Which columns of A (``k*k`` rows) are ``mat(A_j) = e_p y^T + y e_p^T``: a mask, and
    each column's pivot ``p`` (the most frequent row index, the lowest on ties) and ``y``."""
    coo = A.tocoo()
    j, r, c = coo.col, coo.row // k, coo.row % k
    counts = np.zeros((A.shape[1], k))
    np.add.at(counts, (j, r), 1.0)
    p = np.argmax(counts, axis=1)
    off = (r != p[j]) & (c != p[j])  # an entry the pivot does not cover
    ok = np.bincount(j[off], minlength=A.shape[1]) == 0
    Y = np.zeros((A.shape[1], k))
    row = r == p[j]  # the entries (p, q) give y_q (the diagonal one counts twice)
    Y[j[row], c[row]] = np.where(c[row] == p[j[row]], 0.5, 1.0) * coo.data[row]
    return ok, p, Y


def _independent_columns(mats, c: np.ndarray, dscale: np.ndarray) -> np.ndarray:
    """Indices of a maximal set of linearly independent columns of ``[A_1; ...; c^T]``.

    A variable that moves no constraint and not the objective independently of the others
    (e.g. the antisymmetric part of a full R that enters only as ``Sym(R_a^T R R_b)``) would
    make the Schur complement singular; it is fixed at 0, which changes no constraint value.
    Pivoted Cholesky of the Gram matrix of the scaled columns.
    """
    D = sp.diags(dscale)
    gram = np.outer(c * dscale, c * dscale) / max(1.0, float(np.max(np.abs(c * dscale))) ** 2)
    for A in mats:
        As = sp.csr_matrix(A) @ D
        gram += (As.T @ As).toarray()
    tol = RANK_RTOL * max(1.0, float(np.max(np.diag(gram))))
    _, piv, rank, _ = sla.lapack.dpstrf(gram, tol=tol, lower=1)
    return np.sort(piv[:rank] - 1)


def _make_group(f0s, As) -> _Group:
    """Small blocks (g > 1): every variable dense. One block: pivot forms where they exist,
    the other variables by their eigen-decomposition ``A_j = sum_t lam_t v_t v_t^T``."""
    g, k = len(f0s), f0s[0].shape[0]
    A = sp.vstack([sp.csc_matrix(a) for a in As]).tocsc()
    A.eliminate_zeros()
    used = np.diff(A.indptr) > 0
    none = np.zeros(0, dtype=np.int64)
    if g > 1:
        dense, own, eig_cols, piv, ys = np.flatnonzero(used), none, none, none, None
    else:
        pivot, p_all, Y_all = _pivot_forms(A, k)
        own, eig_cols, dense = np.flatnonzero(pivot & used), np.flatnonzero(used & ~pivot), none
        piv, ys = p_all[own], Y_all[own]
    vs, lams, lam_own = [], [], []
    for j in eig_cols:
        lo, hi = A.indptr[j], A.indptr[j + 1]
        idx, vals = A.indices[lo:hi], A.data[lo:hi]
        sup = np.unique(idx // k)
        sub = np.zeros((k, k))
        sub[idx // k, idx % k] = vals
        sub = sub[np.ix_(sup, sup)]
        lam, vec = np.linalg.eigh(0.5 * (sub + sub.T))
        big = np.abs(lam) > EIG_RTOL * np.max(np.abs(lam))
        for t in np.flatnonzero(big):
            v = np.zeros(k)
            v[sup] = vec[:, t]
            vs.append(v), lams.append(lam[t]), lam_own.append(j)
    A_dense = A[:, dense].toarray().T.reshape(len(dense), g, k, k)
    K, R = own.size, len(vs)
    eig_vars, eig_seg = np.unique(np.asarray(lam_own, dtype=np.int64), return_inverse=True)
    Y, y_index = (np.unique(ys, axis=0, return_inverse=True) if K
                  else (np.zeros((0, k)), np.zeros(0, dtype=np.int64)))
    V = np.array(vs).T if R else np.zeros((k, 0))
    return _Group(np.stack(f0s), sp.csr_matrix(A), dense, A_dense,
                  piv, Y.T, y_index.reshape(-1), own, V,
                  np.asarray(lams), eig_vars, eig_seg.reshape(-1))


def _groups(blocks) -> tuple[list[_Group], list[list[int]]]:
    """Blocks larger than SMALL_BLOCK one by one (pivot forms); smaller ones stacked by size.
    Also returns, per group, the indices of its blocks in ``blocks``."""
    by_size: dict[int, list] = {}
    out, index = [], []
    for b, (f0, A) in enumerate(blocks):
        if f0.shape[0] > SMALL_BLOCK:
            out.append(_make_group([f0], [A]))
            index.append([b])
        else:
            by_size.setdefault(f0.shape[0], []).append((b, f0, A))
    for items in by_size.values():
        out.append(_make_group([f for _, f, _ in items], [a for _, _, a in items]))
        index.append([b for b, _, _ in items])
    return out, index


def _eig_sum(T: jax.Array, seg: jax.Array, n: int) -> jax.Array:
    """Sums the columns of T over eigen terms of the same variable (terms -> variables)."""
    return T if n == T.shape[1] else jax.ops.segment_sum(T.T, seg, n).T


def _single_schur(t: dict, X: jax.Array, Z: jax.Array, M: jax.Array) -> jax.Array:
    """M plus (up to symmetrisation: the caller takes ``(M + M^T) / 2``) the part of one large
    block, from its pivot terms ``e_p y^T + y e_p^T`` (at most one per variable) and eigen
    terms ``lam v v^T``, using ``tr(a b^T X c d^T Z) = (b^T X c)(d^T Z a)``."""
    P, j, Y, V, lam = t["pivots"], t["y_index"], t["Y"], t["V"], t["eig_lam"]
    pv, ev, es = t["piv_vars"], t["eig_vars"], t["eig_seg"]
    XV, ZV = X @ V, Z @ V
    if ev.size:
        E = (V.T @ XV) * (V.T @ ZV) * lam[:, None] * lam[None, :]  # (v_t^T X v_u)(v_u^T Z v_t)
        M = M.at[ev[:, None], ev[None, :]].add(_eig_sum(_eig_sum(E, es, ev.size).T, es, ev.size))
    if not P.size:
        return M
    XY, ZY = X @ Y, Z @ Y  # (k, U): Y[:, j] is the y of each pivot term
    # The four terms are W^T + YXY Z_PP + X_PP YZY^T + W with W = XYp * ZYp^T; the caller
    # symmetrises M, so W^T + W may be written 2 W. XLA fuses the gathers and products.
    T = (2.0 * XY[P][:, j] * ZY[P][:, j].T + (Y.T @ XY)[j][:, j] * Z[P][:, P]
         + X[P][:, P] * (Y.T @ ZY)[j][:, j].T)
    M = M.at[pv[:, None], pv[None, :]].add(T)
    if ev.size:
        C = ((Y.T @ XV)[j] * ZV[P] + XV[P] * (Y.T @ ZV)[j]) * lam[None, :]  # pivot x eigen
        M = M.at[pv[:, None], ev[None, :]].add(2.0 * _eig_sum(C, es, ev.size))
    return M


@functools.partial(jax.jit, static_argnames=("m",))
def _schur_jit(terms, Xs, Zs, G, lp_w, m: int) -> tuple[jax.Array, jax.Array]:
    M = jnp.zeros((m, m), dtype=G.dtype)
    for t, X, Z in zip(terms, Xs, Zs):
        D, A = t["dense"], t["A_dense"]
        if D.size:
            XAZ = X[None] @ A @ Z[None]  # (|D|, g, k, k)
            M = M.at[D[:, None], D[None, :]].add(A.reshape(D.size, -1)
                                                 @ XAZ.reshape(D.size, -1).T)
        if t["pivots"].size or t["V"].shape[1]:
            M = _single_schur(t, X[0], Z[0], M)
    M = M + G.T @ (lp_w[:, None] * G)
    M = 0.5 * (M + M.T)
    return M, jnp.linalg.cholesky(M)


def _schur(terms, Xs, Zs, G: np.ndarray, lp_w: np.ndarray, m: int):
    """The Schur complement M (m x m) of the HKM direction and its Cholesky factor;
    ``terms`` from :func:`_terms`, G dense ``(n_lp, m)``. One jit-compiled XLA computation per
    problem layout, in float64."""
    with jax.enable_x64(True):
        M, L = _schur_jit(terms, Xs, Zs, G, lp_w, m)
        return np.array(M), np.array(L)


def _terms(gr: _Group) -> dict:
    """The arrays of a group that :func:`_schur` uses, as JAX arrays."""
    with jax.enable_x64(True):
        return {k: jnp.asarray(v) for k, v in dict(
            dense=gr.dense, A_dense=gr.A_dense, pivots=gr.pivots, y_index=gr.y_index, Y=gr.Y,
            piv_vars=gr.piv_vars, V=gr.V, eig_lam=gr.eig_lam, eig_vars=gr.eig_vars,
            eig_seg=gr.eig_seg).items()}


def _max_step(X: np.ndarray, dX: np.ndarray) -> float:
    """Largest ``a`` with ``X + a dX >= 0`` for stacked positive definite ``X`` (inf if none)."""
    L = np.linalg.cholesky(X)
    W = np.linalg.solve(L, dX)
    W = np.linalg.solve(L, W.transpose(0, 2, 1))
    lam = float(np.min(np.linalg.eigvalsh(0.5 * (W + W.transpose(0, 2, 1)))))
    return np.inf if lam >= 0 else -1.0 / lam


def _pd_step(Xs, dXs, a: float, tries: int = 8):
    """``(a', X + a' dX)`` with ``a' <= a`` halved until every block is positive definite
    (Cholesky succeeds): round-off can break the bound of :func:`_max_step` near the boundary."""
    for _ in range(tries):
        Xn = [X + a * dX for X, dX in zip(Xs, dXs)]
        try:
            for X in Xn:
                np.linalg.cholesky(X)
            return a, Xn
        except np.linalg.LinAlgError:
            a *= 0.5
    raise np.linalg.LinAlgError("no positive definite step")


def _max_step_lp(x: np.ndarray, dx: np.ndarray) -> float:
    neg = dx < 0
    return float(np.min(-x[neg] / dx[neg])) if np.any(neg) else np.inf


def _factor(M: np.ndarray, L: np.ndarray):
    """``cho_factor``-style ``(L, lower)``: L if it is finite (the Cholesky factorisation
    succeeded), else the factor of ``M`` with the smallest diagonal regularisation that works."""
    if np.all(np.isfinite(L)):
        return L, True
    scale = max(float(np.max(np.abs(np.diag(M)))), 1e-300)
    for reg in (1e-14, 1e-12, 1e-10, 1e-8):
        try:
            return sla.cho_factor(M + reg * scale * np.eye(M.shape[0]), lower=True,
                                  check_finite=False)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("the Schur complement is not positive definite")


def _inner(As, Bs) -> float:
    return sum(float(np.sum(a * b)) for a, b in zip(As, Bs))


def _sym(W: np.ndarray) -> np.ndarray:
    return 0.5 * (W + W.swapaxes(-1, -2))


def solve_lmi(c: np.ndarray, blocks_data, G: sp.spmatrix | None, h: np.ndarray | None,
              options: IPMOptions = IPMOptions()) -> IPMResult:
    """Solves the problem of the module docstring.

    Args:
        c: objective ``(m,)``.
        blocks_data: sequence of ``(f0, A)``: ``f0`` ``(k, k)`` symmetric, ``A`` sparse
            ``(k*k, m)`` with symmetric columns (``mat(A[:, i])`` symmetric).
        G, h: linear constraints ``h + G y >= 0`` (None for none).
    """
    t0 = time.perf_counter()
    c = np.asarray(c, dtype=np.float64)
    # Scale: each block by its largest coefficient, each variable by its column norm.
    col = np.zeros(c.size)
    raw, block_scale = [], []
    for f0, A in blocks_data:
        A = sp.csc_matrix(A, dtype=np.float64)
        s = 1.0 / max(1.0, np.max(np.abs(f0)), abs(A).max() if A.nnz else 0.0)
        raw.append((s * np.asarray(f0, np.float64), s * A))
        block_scale.append(s)
        col += np.asarray(raw[-1][1].multiply(raw[-1][1]).sum(axis=0)).ravel()
    if G is not None and G.shape[0]:
        G = sp.csr_matrix(G, dtype=np.float64)
        row = np.maximum(np.maximum(1.0, np.asarray(abs(G).max(axis=1).toarray()).ravel()),
                         np.abs(h))
        G, h = sp.diags(1.0 / row) @ G, np.asarray(h, np.float64) / row
        col += np.asarray(G.multiply(G).sum(axis=0)).ravel()
    else:
        G, h, row = None, np.zeros(0), np.zeros(0)
    dscale = 1.0 / np.sqrt(np.where(col > 0, col, 1.0))
    keep = _independent_columns([A for _, A in raw] + ([G] if G is not None else []), c, dscale)
    Dm = sp.diags(dscale).tocsc()[:, keep]
    groups, group_index = _groups([(f0, A @ Dm) for f0, A in raw])
    G = None if G is None else sp.csr_matrix(G @ Dm)
    cs = (c * dscale)[keep]
    m = keep.size
    c_scale = max(1.0, float(np.max(np.abs(cs)))) if m else 1.0
    cs = cs / c_scale
    n_lp = 0 if G is None else G.shape[0]
    terms = [_terms(gr) for gr in groups]
    G_dense = np.zeros((0, m)) if G is None else G.toarray()
    nu = sum(gr.f0.shape[0] * gr.f0.shape[1] for gr in groups) + n_lp
    norm_c = 1.0 + np.linalg.norm(cs)
    norm_f = 1.0 + np.sqrt(sum(np.sum(gr.f0 ** 2) for gr in groups) + np.sum(h ** 2))

    def Fop(gr, y):
        return (gr.A @ y).reshape(gr.f0.shape)

    def Fadj(Ws, w):
        out = sum((gr.A.T @ W.reshape(-1) for gr, W in zip(groups, Ws)), np.zeros(m))
        return out + G.T @ w if n_lp else out

    # Initial point of SDPT3, X0 = xi I, S0 = eta I, for scaled data (|A_i| <= 1, |c| <= 1).
    y = np.zeros(m)
    Xs = [np.broadcast_to(np.eye(k), gr.f0.shape) * max(10.0, np.sqrt(k), float(k))
          for gr, k in ((gr, gr.f0.shape[1]) for gr in groups)]
    Ss = [np.broadcast_to(np.eye(k), gr.f0.shape) * max(10.0, np.sqrt(k))
          for gr, k in ((gr, gr.f0.shape[1]) for gr in groups)]
    x, s = np.full(n_lp, 10.0), np.full(n_lp, 10.0)
    status, it, rel_p, rel_d, rel_gap, compl, prev = "max_iter", 0, np.inf, np.inf, np.inf, np.inf, []
    y_feas = None
    for it in range(1, options.max_iter + 1):
        rp = cs - Fadj(Xs, x)
        rds = [gr.f0 + Fop(gr, y) - S for gr, S in zip(groups, Ss)]
        rdl = h + G @ y - s if n_lp else np.zeros(0)
        mu = (_inner(Xs, Ss) + float(x @ s)) / nu
        pobj = float(cs @ y)
        dobj = -_inner([gr.f0 for gr in groups], Xs) - float(h @ x)
        rel_p = np.linalg.norm(rp) / norm_c
        rel_d = np.sqrt(sum(np.sum(r ** 2) for r in rds) + np.sum(rdl ** 2)) / norm_f
        rel_gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        compl = nu * mu / (1.0 + abs(pobj))
        if rel_d <= options.tol_feas:
            y_feas = y.copy()
            prev.append(pobj)
        if rel_p <= options.tol_feas and rel_d <= options.tol_feas and rel_gap <= options.tol_gap:
            status = "optimal"
            break
        if rel_d <= options.tol_feas and (compl <= options.tol_compl or (
                len(prev) >= 4 and compl <= options.tol_stagnation_compl
                and max(abs(a - b) for a, b in zip(prev[-4:-1], prev[-3:]))
                <= options.tol_stagnation * (1.0 + abs(pobj)))):
            status = "feasible"  # the X side stalls (no interior); y is feasible, objective stable
            break
        # dual ray: sum <f0, X> + h^T x = -dobj < 0 with A^T(X) + G^T x ~ 0 (module docstring)
        if dobj > 0 and np.linalg.norm(cs - rp) <= options.tol_infeas * dobj \
                and rel_d > options.tol_feas:
            status = "infeasible"
            break
        try:
            Zs = [np.linalg.inv(S) for S in Ss]
            lp_w = x / s if n_lp else np.zeros(0)
            M, L = _schur(terms, Xs, Zs, G_dense, lp_w, m)
            factor = _factor(M, L)

            def direction(sigma, corr):
                Rts = [sigma * mu * Z - X for X, Z in zip(Xs, Zs)]
                if corr is not None:
                    Rts = [Rt - _sym(dX @ dS @ Z) for Rt, dX, dS, Z in zip(Rts, corr[0], corr[1], Zs)]
                rt_lp = (sigma * mu - x * s - (0.0 if corr is None else corr[2] * corr[3])) / s \
                    if n_lp else np.zeros(0)
                rhs = Fadj([Rt - _sym(X @ r @ Z) for Rt, X, r, Z in zip(Rts, Xs, rds, Zs)],
                           rt_lp - lp_w * rdl if n_lp else np.zeros(0)) - rp
                dy = sla.cho_solve(factor, rhs, check_finite=False)
                for _ in range(REFINE_STEPS):  # iterative refinement against a regularised factor
                    dy += sla.cho_solve(factor, rhs - M @ dy, check_finite=False)
                dSs = [Fop(gr, dy) + r for gr, r in zip(groups, rds)]
                dXs = [Rt - _sym(X @ dS @ Z) for X, Z, Rt, dS in zip(Xs, Zs, Rts, dSs)]
                ds = G @ dy + rdl if n_lp else np.zeros(0)
                dx = rt_lp - lp_w * ds if n_lp else np.zeros(0)
                ap = min([_max_step(X, dX) for X, dX in zip(Xs, dXs)] + [_max_step_lp(x, dx)])
                ad = min([_max_step(S, dS) for S, dS in zip(Ss, dSs)] + [_max_step_lp(s, ds)])
                return dy, dXs, dSs, dx, ds, ap, ad

            dy, dXs, dSs, dx, ds, ap, ad = direction(0.0, None)
            ap1, ad1 = min(1.0, ap), min(1.0, ad)
            mu_aff = (sum(float(np.sum((X + ap1 * dX) * (S + ad1 * dS)))
                          for X, dX, S, dS in zip(Xs, dXs, Ss, dSs))
                      + float((x + ap1 * dx) @ (s + ad1 * ds))) / nu
            sigma = min(1.0, max(0.0, mu_aff / mu)) ** 3
            dy, dXs, dSs, dx, ds, ap, ad = direction(sigma, (dXs, dSs, dx, ds))
            step = 0.9 + 0.09 * min(1.0, ap, ad)
            ap, ad = min(1.0, step * ap), min(1.0, step * ad)
            ap, Xn = _pd_step(Xs, dXs, ap)
            ad, Sn = _pd_step(Ss, dSs, ad)
        except np.linalg.LinAlgError:
            status = "stalled"
            break
        Xs, Ss = Xn, Sn
        x, y, s = x + ap * dx, y + ad * dy, s + ad * ds
        if max(ap, ad) < 1e-8:
            status = "stalled"
            break
    if status in ("stalled", "max_iter") and y_feas is not None:
        y, status = y_feas, "feasible"
    elif status in ("stalled", "max_iter") and dobj > 0 \
            and np.linalg.norm(cs - Fadj(Xs, x)) <= options.tol_infeas_stalled * dobj:
        status = "infeasible"  # the ray was growing when the steps stalled
    y_out = np.zeros(c.size)
    y_out[keep] = y * dscale[keep]
    # the scaled dual equation cs = sum_b (s_b A_b Dm)^T X_b + (G Dm / row)^T x, with
    # cs = Dm^T c / c_scale, gives the unscaled multipliers c_scale s_b X_b and c_scale x / row
    X_out: list = [None] * len(raw)
    for idx, X in zip(group_index, Xs):
        for t, b in enumerate(idx):
            X_out[b] = c_scale * block_scale[b] * np.array(X[t])
    return IPMResult(status, y_out, it, float(c @ y_out), float(rel_gap), float(compl),
                     (float(rel_p), float(rel_d)), time.perf_counter() - t0, tuple(X_out),
                     c_scale * x / row if n_lp else np.zeros(0))


def from_compiled(compiled, eps: float, nonstrict_eps: float):
    """``(c, blocks_data, G, h)`` of a :class:`~jaxverify.sdp.compile.CompiledProblem`.

    An LMI ``F <= 0`` becomes the block ``-F - margin I >= 0`` (``F >= 0``: ``F - margin I``),
    the margin being ``eps`` for strict and ``nonstrict_eps`` for nonstrict constraints, as in
    :func:`~jaxverify.sdp.solve.build_cvxpy`; 1 x 1 LMIs and sign-bounded variables
    become rows of ``h + G y >= 0``, PSD variables blocks of their own.
    """
    spec = compiled.spec
    m = spec.size
    blocks, g_rows, h_rows = [], [], []
    for lmi in compiled.lmis:
        k = lmi.f0.shape[0]
        sign = -1.0 if lmi.lmi.sense == "<=0" else 1.0
        margin = eps if lmi.lmi.strict else nonstrict_eps
        if k == 1:
            g_rows.append(sign * sp.csr_matrix(lmi.A))
            h_rows.append([sign * lmi.f0[0, 0] - margin])
        else:
            blocks.append((sign * lmi.f0 - margin * np.eye(k), sign * lmi.A))
    for v, sel in spec.bound_selectors():
        margin = eps if v.bound == "strict" else nonstrict_eps
        if v.kind == "symmetric":
            blocks.append((-margin * np.eye(v.shape[0]), sel))
        else:
            g_rows.append(sel.tocsr())
            h_rows.append(np.full(sel.shape[0], -margin))
    c = np.zeros(m) if compiled.c is None else np.asarray(compiled.c, np.float64).reshape(m)
    if not g_rows:
        return c, blocks, None, None
    return c, blocks, sp.vstack(g_rows).tocsr(), np.concatenate([np.ravel(r) for r in h_rows])


def lmi_duals(compiled, X: tuple[np.ndarray, ...], x: np.ndarray) -> list[np.ndarray]:
    """The multiplier (``k x k``, positive semidefinite) of each LMI of ``compiled``, from the
    dual blocks ``X`` and rows ``x`` of the problem :func:`from_compiled` built, in its order
    (LMIs of size > 1 are its first blocks, 1 x 1 LMIs its first rows). With ``S`` the block of
    an LMI (``-F - margin I`` for ``F <= 0``, ``F - margin I`` for ``F >= 0``) and ``Lambda`` its
    multiplier, the Lagrangian is ``c^T y - sum <Lambda, S>``."""
    out, b, r = [], 0, 0
    for lmi in compiled.lmis:
        if lmi.f0.shape[0] == 1:
            out.append(np.array([[x[r]]]))
            r += 1
        else:
            out.append(0.5 * (X[b] + X[b].T))
            b += 1
    return out

