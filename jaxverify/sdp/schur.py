"""The Schur complement of the interior-point method (:mod:`jaxverify.sdp.ipm`) and its factor.

For PSD blocks ``S_b = F_b0 + mat(A_b y)`` and a pair of symmetric positive definite matrices
``(X_b, Z_b)`` per block (HKM: the dual iterate and ``S_b^-1``; Nesterov-Todd: the scaling
point ``W_b`` twice), ``M_ij = sum_b tr(A_bi X_b A_bj Z_b) + (G^T diag(w) G)_ij``
(:func:`lp_terms`: rows of G with a single entry add to the diagonal).

Forming M is the bulk of an iteration. A variable whose coefficient matrix is
``e_p y^T + y e_p^T`` (a *pivot* form) costs ``O(k)``: the free matrices ``N_1, N_2`` of
Theorem 1, most of the variables, are of this form, and their part of M is a few ``K x K``
gathers and products (:func:`_block_parts`). The other variables of a large block enter
through their eigen-decomposition, those of the small blocks (region, range) densely, stacked
by size. Large blocks over nearly the same variables (the vartheta blocks, which share N_1 and
N_2) are put on one layout, so that their parts are summed before they are added into M
(:func:`share_layout`). M and its Cholesky factor are one jit-compiled XLA computation per
problem layout (float64), in which XLA fuses the gathers and products.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from jaxverify.sdp.exported import stored_call

EIG_RTOL = 1e-13
"""Eigenvalues below this (relative) are dropped from a variable's eigen-decomposition."""
SMALL_BLOCK = 16
"""Blocks up to this size are stacked by size and handled densely, in batch."""


@dataclasses.dataclass(frozen=True, eq=False)
class Group:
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
    shared: bool = False  # on the layout of :func:`share_layout`


def pivot_forms(A: sp.csc_matrix, k: int):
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


def make_group(f0s, As) -> Group:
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
        pivot, p_all, Y_all = pivot_forms(A, k)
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
    return Group(np.stack(f0s), sp.csr_matrix(A), dense, A_dense, piv, Y.T, y_index.reshape(-1),
                 own, V, np.asarray(lams), eig_vars, eig_seg.reshape(-1))


def group_blocks(blocks) -> tuple[list[Group], list[list[int]]]:
    """The :class:`Group` s of ``blocks`` (``(f0, A)`` pairs): blocks larger than SMALL_BLOCK
    one by one (pivot forms), smaller ones stacked by size; the large ones then on one shared
    layout where that pays (:func:`share_layout`). Also returns, per group, the indices of its
    blocks in ``blocks``."""
    by_size: dict[int, list] = {}
    out, index = [], []
    for b, (f0, A) in enumerate(blocks):
        if f0.shape[0] > SMALL_BLOCK:
            out.append(make_group([f0], [A]))
            index.append([b])
        else:
            by_size.setdefault(f0.shape[0], []).append((b, f0, A))
    for items in by_size.values():
        out.append(make_group([f for _, f, _ in items], [a for _, _, a in items]))
        index.append([b for b, _, _ in items])
    return share_layout(out), index


def _large(gr: Group) -> bool:
    return gr.f0.shape[0] == 1 and gr.f0.shape[1] > SMALL_BLOCK


def share_layout(groups: list[Group]) -> list[Group]:
    """The large blocks padded to one layout: every one gets the union of their pivot
    variables (a pivot term with ``y = 0`` for a variable it lacks) and of their eigen-form
    variables, so that :func:`schur_complement` sums their parts and adds the sum to M once.

    Theorem 1's vartheta blocks share the free matrices N_1, N_2 (about 680 pivot variables
    each, 687 in all): four scatter-adds of 680^2 entries into M, most of the Schur
    complement's time, become one. Done only where the padded work is at most 1.5x the
    blocks' own (blocks over disjoint variables keep their layouts).
    """
    big = [gr for gr in groups if _large(gr)]
    if len(big) < 2:
        return groups
    pu = np.unique(np.concatenate([gr.piv_vars for gr in big]))
    eu = np.unique(np.concatenate([gr.eig_vars for gr in big]))
    own = sum(gr.piv_vars.size ** 2 + gr.eig_vars.size ** 2 for gr in big)
    if len(big) * (pu.size ** 2 + eu.size ** 2) > 1.5 * own:
        return groups
    return [_padded(gr, pu, eu) if _large(gr) else gr for gr in groups]


def _padded(gr: Group, pu: np.ndarray, eu: np.ndarray) -> Group:
    pos = np.searchsorted(pu, gr.piv_vars)
    pivots = np.zeros(pu.size, dtype=np.int64)
    pivots[pos] = gr.pivots
    y_index = np.full(pu.size, gr.Y.shape[1], dtype=np.int64)  # the zero column appended
    y_index[pos] = gr.y_index
    return dataclasses.replace(
        gr, pivots=pivots, y_index=y_index, piv_vars=pu, eig_vars=eu, shared=True,
        Y=np.concatenate([gr.Y, np.zeros((gr.Y.shape[0], 1))], axis=1),
        eig_seg=np.searchsorted(eu, gr.eig_vars)[gr.eig_seg])


def _eig_sum(T: jax.Array, seg: jax.Array, n: int) -> jax.Array:
    """Sums the columns of T over eigen terms of the same variable (terms -> variables)."""
    return jax.ops.segment_sum(T.T, seg, n).T


def _block_parts(t: dict, X: jax.Array, Z: jax.Array | None, pv_n: int, ev_n: int):
    """One large block's part of M, up to symmetrisation (the caller takes ``(M + M^T) / 2``),
    as ``(T, E, C)``, to be added at ``(pv, pv)``, ``(ev, ev)`` and ``(pv, ev)``: from its pivot
    terms ``e_p y^T + y e_p^T`` (at most one per variable) and eigen terms ``lam v v^T``, using
    ``tr(a b^T X c d^T Z) = (b^T X c)(d^T Z a)``; ``Z`` None means ``Z = X`` (the
    Nesterov-Todd direction: half the products). None for a part the block lacks."""
    P, j, Y, V, lam, es = (t[k] for k in ("pivots", "y_index", "Y", "V", "eig_lam", "eig_seg"))
    T = E = C = None
    XV = X @ V
    ZV = XV if Z is None else Z @ V
    if ev_n:
        E = (V.T @ XV) * (V.T @ ZV) * lam[:, None] * lam[None, :]  # (v_t^T X v_u)(v_u^T Z v_t)
        E = _eig_sum(_eig_sum(E, es, ev_n).T, es, ev_n)
    if not pv_n:
        return T, E, C
    XY = X @ Y  # (k, U): Y[:, j] is the y of each pivot term
    # The four terms are W^T + YXY Z_PP + X_PP YZY^T + W with W = XYp * ZYp^T; the caller
    # symmetrises M, so W^T + W may be written 2 W. XLA fuses the gathers and products.
    if Z is None:  # YXY Z_PP + X_PP YZY^T = 2 YXY X_PP, up to the symmetrisation
        XYp = XY[P][:, j]
        T = 2.0 * (XYp * XYp.T + (Y.T @ XY)[j][:, j] * X[P][:, P])
    else:
        ZY = Z @ Y
        T = (2.0 * XY[P][:, j] * ZY[P][:, j].T + (Y.T @ XY)[j][:, j] * Z[P][:, P]
             + X[P][:, P] * (Y.T @ ZY)[j][:, j].T)
    if ev_n:
        if Z is None:
            C = 2.0 * (Y.T @ XV)[j] * XV[P] * lam[None, :]
        else:
            C = ((Y.T @ XV)[j] * ZV[P] + XV[P] * (Y.T @ ZV)[j]) * lam[None, :]  # pivot x eigen
        C = 2.0 * _eig_sum(C, es, ev_n)
    return T, E, C


def _add_parts(M: jax.Array, parts, pv: jax.Array, ev: jax.Array) -> jax.Array:
    T, E, C = parts
    if T is not None:
        M = M.at[pv[:, None], pv[None, :]].add(T)
    if E is not None:
        M = M.at[ev[:, None], ev[None, :]].add(E)
    if C is not None:
        M = M.at[pv[:, None], ev[None, :]].add(C)
    return M


def _summed(a, b):
    return b if a is None else a + b


@functools.partial(jax.jit, static_argnames=("m",))
def _schur_jit(terms, Xs, Zs, lp, lp_w, m: int) -> tuple[jax.Array, jax.Array]:
    M = jnp.zeros((m, m), dtype=lp_w.dtype)
    shared = terms["shared"]
    total = (None, None, None)  # the shared layout's parts, summed over its blocks
    for t, X, Z in zip(terms["groups"], Xs, Xs if Zs is None else Zs):
        D, A = t["dense"], t["A_dense"]
        if D.size:
            XAZ = X[None] @ A @ Z[None]  # (|D|, g, k, k)
            M = M.at[D[:, None], D[None, :]].add(A.reshape(D.size, -1)
                                                 @ XAZ.reshape(D.size, -1).T)
        own = "piv_vars" in t  # else on the shared layout
        pv, ev = (t["piv_vars"], t["eig_vars"]) if own else (shared["piv_vars"],
                                                             shared["eig_vars"])
        if pv.size or ev.size:
            parts = _block_parts(t, X[0], None if Zs is None else Z[0], pv.size, ev.size)
            if own:
                M = _add_parts(M, parts, pv, ev)
            else:
                total = tuple(_summed(a, b) for a, b in zip(total, parts))
    if shared is not None:
        M = _add_parts(M, total, shared["piv_vars"], shared["eig_vars"])
    M = 0.5 * (M + M.T)
    if lp["rows"].size:  # rows with one entry: G^T diag(w) G is diagonal there
        M = M.at[lp["cols"], lp["cols"]].add(lp_w[lp["rows"]] * lp["vals"] ** 2)
    if lp["G"].shape[0]:
        w = lp_w[lp["other"]]
        M = M + lp["G"].T @ (w[:, None] * lp["G"])
    return M, jnp.linalg.cholesky(M)


def lp_terms(G) -> dict:
    """The rows of ``h + G y >= 0`` (``(n_lp, m)``, sparse or dense) as :func:`schur_complement`
    takes them: those with one nonzero entry (sign-bounded variables, 1 x 1 LMIs of one
    variable) as ``rows``, ``cols``, ``vals``, which add ``w_r G_rj^2`` to ``M_jj`` instead of a
    dense ``G^T diag(w) G`` product (80 MFlop per iteration at the paper's size); the ``other``
    rows dense (``G``)."""
    G = sp.csr_matrix(G, dtype=np.float64)
    G.eliminate_zeros()
    single = np.diff(G.indptr) == 1
    rows, other = np.flatnonzero(single), np.flatnonzero(~single)
    with jax.enable_x64(True):  # device_put: no per-shape compilation, as jnp.asarray has
        return {k: jax.device_put(v) for k, v in dict(
            rows=rows, cols=G.indices[G.indptr[rows]], vals=G.data[G.indptr[rows]],
            other=other, G=G[other].toarray()).items()}


def schur_complement(terms, Xs, Zs, lp: dict, lp_w: np.ndarray, m: int):
    """The Schur complement M (m x m) of the module docstring and its Cholesky factor (NaN
    where the factorisation fails); ``terms`` from :func:`kernel_terms`, ``Xs``, ``Zs`` one
    stacked ``(g, k, k)`` array per group (``Zs`` None: ``Zs = Xs``, fewer products), ``lp``
    the rows of G (:func:`lp_terms`), ``lp_w`` their weights. One jit-compiled XLA computation
    per problem layout, in float64 (kept as a stored export, :mod:`jaxverify.sdp.exported`).
    M and L are read-only views of XLA's buffers."""
    with jax.enable_x64(True):
        M, L = stored_call(functools.partial(_schur_jit, m=m), (terms, Xs, Zs, lp, lp_w),
                           ("jaxverify.sdp.schur._schur_jit", m))
        return np.asarray(M), np.asarray(L)


def kernel_terms(groups: list[Group]) -> dict:
    """The arrays of ``groups`` that :func:`schur_complement` uses, as JAX arrays: one dict per
    group (without the variable lists of the groups on the shared layout,
    :func:`share_layout`) and that layout's lists (None if no group is on it)."""
    def arrays(gr: Group) -> dict:
        fields = dict(dense=gr.dense, A_dense=gr.A_dense, pivots=gr.pivots, y_index=gr.y_index,
                      Y=gr.Y, V=gr.V, eig_lam=gr.eig_lam, eig_seg=gr.eig_seg)
        if not gr.shared:
            fields.update(piv_vars=gr.piv_vars, eig_vars=gr.eig_vars)
        return {k: jax.device_put(v) for k, v in fields.items()}

    on = [gr for gr in groups if gr.shared]
    with jax.enable_x64(True):  # device_put: no per-shape compilation, as jnp.asarray has
        return {"groups": [arrays(gr) for gr in groups],
                "shared": {"piv_vars": jax.device_put(on[0].piv_vars),
                           "eig_vars": jax.device_put(on[0].eig_vars)} if on else None}


def factor(M: np.ndarray, L: np.ndarray):
    """``cho_factor``-style ``(c, lower)``: ``(L^T, False)`` if L (C-ordered, lower) is finite
    (the factorisation succeeded; L^T is the upper factor in Fortran order, which LAPACK takes
    without a copy), else the factor of ``M`` with the smallest diagonal regularisation that
    works."""
    if np.all(np.isfinite(L)):
        return L.T, False
    scale = max(float(np.max(np.abs(np.diag(M)))), 1e-300)
    for reg in (1e-14, 1e-12, 1e-10, 1e-8):
        try:
            return sla.cho_factor(M + reg * scale * np.eye(M.shape[0]), lower=True,
                                  check_finite=False)
        except np.linalg.LinAlgError:
            continue
    raise np.linalg.LinAlgError("the Schur complement is not positive definite")
