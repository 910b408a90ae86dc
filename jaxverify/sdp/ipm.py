"""A primal-dual interior-point method for LMI problems, on the Schur complement in ``d``.

Problem (the form every certificate compiles to, :mod:`jaxverify.sdp.solve`)::

    minimise c^T y   s.t.   S_b = F_b0 + mat(A_b y) >= 0  (PSD blocks),   s = h + G y >= 0,

with its conic dual ``max -sum <F_b0, X_b> - h^T x`` s.t. ``A^T(X) + G^T x = c``, ``X, x >= 0``.
The method is the infeasible-start path-following method of SDPT3 (Toh, Todd, Tutuncu 1999):
Mehrotra predictor-corrector, one Cholesky factorisation of the Schur complement
``M_ij = sum_b tr(A_bi U_b A_bj V_b) + (G^T diag(x/s) G)_ij`` per iteration
(:mod:`jaxverify.sdp.schur`), with the search direction of Nesterov and Todd (default,
``U = V = W`` the NT scaling point, ``W S W = X``) or of Helmberg-Kojima-Monteiro
(``direction="hkm"``: ``U = X``, ``V = S^-1``). The NT direction is computed in the scaled
("v") space, where ``G^T S G = G^-1 X G^-T = diag(lambda)`` (Todd, Toh, Tutuncu 1998): its
right-hand sides are formed there without the products ``X dS S^-1`` of the HKM direction, whose
round-off, on certificates with a thin feasible set (dual multipliers ~1e3, slacks ~1e-9),
left the Newton equation ``A^T(dX) = r_p`` with an error of 1e-4 to 1e-3 and stalled the dual
side (the sound profile's Theorem 1 at delta_rho 0.1: relative dual residual 2e-3 with HKM,
2e-5 with NT; trace P1 4.9142 against 4.9101).

Cost. Clarabel (and every solver that works in the primal cone) factorises a dense block of
size ``k(k+1)/2`` per PSD cone; here the linear algebra is ``k x k`` and ``m x m``. Forming M is
the bulk (:mod:`jaxverify.sdp.schur`); the rest of an iteration (search direction, step length)
is NumPy / LAPACK on small matrices, run with one BLAS thread (:data:`IPMOptions.blas_threads`,
:mod:`jaxverify.sdp._blas`).

The iterate ``S`` is kept strictly positive definite; once a full dual step is taken the
residual ``F_b0 + mat(A_b y) - S_b`` is zero (to round-off) and every later ``y`` is strictly
feasible, so the returned point passes the a-posteriori check with the margins built into
``F_b0`` (:mod:`jaxverify.sdp.solve` re-checks it in float64 anyway).
Infeasibility is detected from the dual ray: ``X, x >= 0`` with ``A^T(X) + G^T x`` small
against ``-sum <F_b0, X_b> - h^T x > 0`` certifies that no ``y`` satisfies the constraints.

``optimal`` needs the dual side too: ``X, x`` with ``A^T(X) + G^T x = c`` to ``tol_feas`` and
the duality gap below ``tol_gap``. Where the dual has no interior point, there is no central
path and the gap cannot close: a direction ``d`` with ``mat(A_b d) >= 0``, ``G d >= 0`` and
``c^T d = 0`` (a variable that only helps the constraints and is not in the objective, such as
Theorem 1's Xi_2 under the trace objective without ``xi_ratio``) makes every dual solution
singular and lets ``y`` drift along ``d``. The method then stops at ``feasible``: ``y``
strictly feasible and ``c^T y`` no longer moving, the duals approximate.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from jaxverify.errors import SettingError
from jaxverify.sdp._blas import blas_threads
from jaxverify.sdp.schur import factor, group_blocks, kernel_terms, lp_terms, schur_complement

RANK_RTOL = 1e-12
"""Relative tolerance (on the Gram matrix, i.e. squared) of the dependent-column test."""
REFINE_STEPS = 3
"""Iterative-refinement steps of each Schur-complement solve, at most (each must halve the
residual, else the solve stops refining)."""
DIRECTIONS = ("nt", "hkm")
"""Search directions of :func:`solve_lmi` (:class:`IPMOptions`.direction)."""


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
        direction: ``"nt"`` (Nesterov-Todd, default) or ``"hkm"`` (the module docstring).
        blas_threads: OpenBLAS threads during the solve (restored after); None leaves them.
    """

    tol_gap: float = 1e-6
    tol_feas: float = 1e-9
    tol_infeas: float = 1e-6
    tol_infeas_stalled: float = 1e-4
    tol_compl: float = 1e-8
    tol_stagnation: float = 1e-7
    tol_stagnation_compl: float = 1e-5
    max_iter: int = 100
    direction: str = "nt"
    blas_threads: int | None = 1

    def __post_init__(self) -> None:
        if self.direction not in DIRECTIONS:
            raise SettingError(f"expected IPM direction in {DIRECTIONS}, got {self.direction!r}")
        n = self.blas_threads
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
            raise SettingError(f"expected blas_threads an integer >= 1 or None, got {n!r}")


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


def _inner(As, Bs) -> float:
    return sum(float(np.sum(a * b)) for a, b in zip(As, Bs))


def _sym(W: np.ndarray) -> np.ndarray:
    return 0.5 * (W + W.swapaxes(-1, -2))


def _t(W: np.ndarray) -> np.ndarray:
    return W.swapaxes(-1, -2)


class _HKM:
    """The HKM direction at ``(X, S)``, per group of stacked blocks: ``dX = R - sym(X dS Z)``,
    ``Z = S^-1``; the corrector and the step lengths work on ``(dX, dS)``."""

    def __init__(self, Xs, Ss):
        self.Xs, self.Ss = Xs, Ss
        self.Zs = [np.linalg.inv(S) for S in Ss]
        self.schur_args = (Xs, self.Zs)  # (U, V) of the Schur complement

    def target(self, sigma: float, mu: float, corr):
        Rs = [sigma * mu * Z - X for X, Z in zip(self.Xs, self.Zs)]
        if corr is not None:
            Rs = [R - _sym(dX @ dS @ Z) for R, dX, dS, Z in zip(Rs, corr[0], corr[1], self.Zs)]
        return Rs

    def rhs(self, Rs, rds):
        """The matrices whose ``A^T`` is the block part of the Schur right-hand side."""
        return [R - _sym(X @ r @ Z) for R, X, r, Z in zip(Rs, self.Xs, rds, self.Zs)]

    def dual_step(self, Rs, dSs):
        dXs = [R - _sym(X @ dS @ Z) for X, Z, R, dS in zip(self.Xs, self.Zs, Rs, dSs)]
        return dXs, (dXs, dSs)

    def max_steps(self, pair) -> tuple[float, float]:
        return (min(_max_step(X, dX) for X, dX in zip(self.Xs, pair[0])),
                min(_max_step(S, dS) for S, dS in zip(self.Ss, pair[1])))


class _NT:
    """The Nesterov-Todd direction at ``(X, S)`` in the scaled space: ``G`` with
    ``G^T S G = G^-1 X G^-T = diag(lam)`` (Cholesky factors and one SVD per block),
    ``W = G G^T``; the corrector and the step lengths work on the scaled ``(dX~, dS~)``."""

    def __init__(self, Xs, Ss):
        self.G, self.lam = [], []
        for X, S in zip(Xs, Ss):
            Lx, Ls = np.linalg.cholesky(X), np.linalg.cholesky(S)
            _, d, Vt = np.linalg.svd(_t(Ls) @ Lx)
            self.G.append(Lx @ _t(Vt) / np.sqrt(d)[:, None, :])
            self.lam.append(d)
        self.W = [g @ _t(g) for g in self.G]
        self.schur_args = (self.W, None)  # the Schur complement's U = V = W

    def target(self, sigma: float, mu: float, corr):
        """``R~`` with ``dX~ + dS~ = R~``: the linearised ``lam o (dX~ + dS~) = sigma mu I -
        lam^2 - corr`` (``o`` the symmetrised product), solved entrywise (lam diagonal)."""
        out = []
        for t, lam in enumerate(self.lam):
            num = np.zeros(lam.shape + lam.shape[-1:])
            if corr is not None:
                num -= _sym(corr[0][t] @ corr[1][t])
            diag = np.arange(lam.shape[-1])
            num[:, diag, diag] += sigma * mu - lam ** 2
            out.append(2.0 * num / (lam[:, :, None] + lam[:, None, :]))
        return out

    def rhs(self, Rs, rds):
        return [_sym(g @ R @ _t(g) - W @ r @ W) for g, R, W, r in zip(self.G, Rs, self.W, rds)]

    def dual_step(self, Rs, dSs):
        dSt = [_sym(_t(g) @ dS @ g) for g, dS in zip(self.G, dSs)]
        dXt = [R - d for R, d in zip(Rs, dSt)]
        return [_sym(g @ d @ _t(g)) for g, d in zip(self.G, dXt)], (dXt, dSt)

    def max_steps(self, pair) -> tuple[float, float]:
        def step(lam, d):  # largest a with diag(lam) + a d >= 0
            r = 1.0 / np.sqrt(lam)
            e = float(np.min(np.linalg.eigvalsh(_sym(r[:, :, None] * d * r[:, None, :]))))
            return np.inf if e >= 0 else -1.0 / e
        return (min(step(lam, d) for lam, d in zip(self.lam, pair[0])),
                min(step(lam, d) for lam, d in zip(self.lam, pair[1])))


def solve_lmi(c: np.ndarray, blocks_data, G: sp.spmatrix | None, h: np.ndarray | None,
              options: IPMOptions = IPMOptions()) -> IPMResult:
    """Solves the problem of the module docstring.

    Args:
        c: objective ``(m,)``.
        blocks_data: sequence of ``(f0, A)``: ``f0`` ``(k, k)`` symmetric, ``A`` sparse
            ``(k*k, m)`` with symmetric columns (``mat(A[:, i])`` symmetric).
        G, h: linear constraints ``h + G y >= 0`` (None for none).
        options: tolerances, limits, the search direction, BLAS threads.
    """
    with blas_threads(options.blas_threads):
        return _solve(c, blocks_data, G, h, options)


def _solve(c, blocks_data, G, h, options: IPMOptions) -> IPMResult:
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
    groups, group_index = group_blocks([(f0, A @ Dm) for f0, A in raw])
    G = None if G is None else sp.csr_matrix(G @ Dm)
    cs = (c * dscale)[keep]
    m = keep.size
    c_scale = max(1.0, float(np.max(np.abs(cs)))) if m else 1.0
    cs = cs / c_scale
    n_lp = 0 if G is None else G.shape[0]
    terms = kernel_terms(groups)
    lp = lp_terms(np.zeros((0, m)) if G is None else G)
    nu = sum(gr.f0.shape[0] * gr.f0.shape[1] for gr in groups) + n_lp
    norm_c = 1.0 + np.linalg.norm(cs)
    norm_f = 1.0 + np.sqrt(sum(np.sum(gr.f0 ** 2) for gr in groups) + np.sum(h ** 2))
    scaling = _NT if options.direction == "nt" else _HKM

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
            scal = scaling(Xs, Ss)
            lp_w = x / s if n_lp else np.zeros(0)
            M, L = schur_complement(terms, *scal.schur_args, lp, lp_w, m)
            chol = factor(M, L)

            def direction(sigma, corr):
                Rs = scal.target(sigma, mu, corr)
                rt_lp = (sigma * mu - x * s - (0.0 if corr is None else corr[2] * corr[3])) / s \
                    if n_lp else np.zeros(0)
                rhs = Fadj(scal.rhs(Rs, rds), rt_lp - lp_w * rdl if n_lp else np.zeros(0)) - rp
                dy = sla.cho_solve(chol, rhs, check_finite=False)
                res = rhs - M @ dy
                for _ in range(REFINE_STEPS):  # iterative refinement against a regularised factor
                    step_y = sla.cho_solve(chol, res, check_finite=False)
                    new_res = rhs - M @ (dy + step_y)
                    if not np.linalg.norm(new_res) < 0.5 * np.linalg.norm(res):
                        break  # at the round-off floor: more steps only cost time
                    dy, res = dy + step_y, new_res
                dSs = [Fop(gr, dy) + r for gr, r in zip(groups, rds)]
                dXs, pair = scal.dual_step(Rs, dSs)
                ds = G @ dy + rdl if n_lp else np.zeros(0)
                dx = rt_lp - lp_w * ds if n_lp else np.zeros(0)
                ap, ad = scal.max_steps(pair)
                ap, ad = min(ap, _max_step_lp(x, dx)), min(ad, _max_step_lp(s, ds))
                return dy, dXs, dSs, dx, ds, ap, ad, pair

            dy, dXs, dSs, dx, ds, ap, ad, pair = direction(0.0, None)
            ap1, ad1 = min(1.0, ap), min(1.0, ad)
            mu_aff = (sum(float(np.sum((X + ap1 * dX) * (S + ad1 * dS)))
                          for X, dX, S, dS in zip(Xs, dXs, Ss, dSs))
                      + float((x + ap1 * dx) @ (s + ad1 * ds))) / nu
            sigma = min(1.0, max(0.0, mu_aff / mu)) ** 3
            dy, dXs, dSs, dx, ds, ap, ad, _ = direction(sigma, (*pair, dx, ds))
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

