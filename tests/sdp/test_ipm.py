"""The built-in interior-point method: against Clarabel, its Schur complement, infeasibility."""

import cvxpy as cp
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from jaxverify.sdp import ipm, schur
from jaxverify.certificates import Status
from jaxverify.sdp import (
    LMI,
    SolverOptions,
    VariableSpec,
    full,
    solve,
    symmetric,
    trace_objective,
)


def _sym(a):
    return 0.5 * (a + a.T)


def _random_problem(seed, m=25, sizes=(10, 6, 3), n_lp=4):
    """Strictly feasible on both sides: F(y0) = I, c = A^T(X0) + G^T x0 with X0, x0 > 0."""
    rng = np.random.default_rng(seed)
    y0 = rng.standard_normal(m)
    c = np.zeros(m)
    blocks = []
    for k in sizes:
        mats = [_sym(rng.standard_normal((k, k))) for _ in range(m)]
        A = sp.csc_matrix(np.stack([a.reshape(-1) for a in mats], axis=1))
        f0 = np.eye(k) - sum(y * a for y, a in zip(y0, mats))
        X0 = np.eye(k) + 0.1 * _sym(rng.standard_normal((k, k)))
        c += np.array([np.sum(a * X0) for a in mats])
        blocks.append((f0, A))
    G = sp.csr_matrix(rng.standard_normal((n_lp, m)))
    h = 1.0 - G @ y0
    c += G.T @ np.ones(n_lp)
    return c, blocks, G, h


def _clarabel(c, blocks, G, h):
    y = cp.Variable(c.size)
    cons = [cp.reshape(A @ y, f0.shape, order="F") + f0 >> 0 for f0, A in blocks]
    cons.append(h + G @ y >= 0)
    problem = cp.Problem(cp.Minimize(c @ y), cons)
    problem.solve(solver="CLARABEL")
    return problem.value


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_sdp_matches_clarabel(seed):
    c, blocks, G, h = _random_problem(seed)
    res = ipm.solve_lmi(c, blocks, G, h)
    assert res.status in ("optimal", "feasible")
    assert res.primal_objective == pytest.approx(_clarabel(c, blocks, G, h), rel=1e-5)
    for f0, A in blocks:  # the returned point is strictly feasible
        S = f0 + (A @ res.y).reshape(f0.shape)
        assert np.min(np.linalg.eigvalsh(_sym(S))) > 0
    assert np.min(h + G @ res.y) > 0


def _mixed_block(k=12, seed=0):
    """Columns of every kind: pivot form (e_p y^T + y e_p^T), dense, and a zero column."""
    rng = np.random.default_rng(seed)
    cols = []
    for p in range(4):  # pivot form with a sparse y
        y = np.zeros(k)
        y[rng.choice(k, 3, replace=False)] = rng.standard_normal(3)
        e = np.eye(k)[p]
        cols.append(np.outer(e, y) + np.outer(y, e))
    for _ in range(3):  # dense
        cols.append(_sym(rng.standard_normal((k, k))))
    u = rng.standard_normal(k)
    cols.append(np.outer(u, u))  # rank one, not pivot form
    cols.append(np.zeros((k, k)))
    return sp.csc_matrix(np.stack([a.reshape(-1) for a in cols], axis=1)), cols


def test_schur_complement_equals_its_definition():
    k = 12
    A, cols = _mixed_block(k)
    rng = np.random.default_rng(1)
    B1, B2 = rng.standard_normal((2, k, k))
    X, Z = B1 @ B1.T / k + np.eye(k), B2 @ B2.T / k + np.eye(k)
    group = schur.make_group([np.eye(k)], [A])
    assert group.pivots.size >= 4 and group.V.shape[1] >= 1  # both fast paths are exercised
    m = len(cols)
    no_lp = (schur.lp_terms(np.zeros((0, m))), np.zeros(0))
    M, L = schur.schur_complement(schur.kernel_terms([group]), [X[None]], [Z[None]], *no_lp, m)
    ref = np.array([[np.trace(ai @ X @ aj @ Z) for aj in cols] for ai in cols])
    np.testing.assert_allclose(M, _sym(ref), atol=1e-12 * np.max(np.abs(ref)))
    assert not np.isfinite(L).all()  # the zero column makes M singular: JAX gives NaN ...
    Lr, _ = schur.factor(M, L)  # ... and factor regularises the diagonal
    Lr = np.tril(Lr)  # (cho_factor leaves the other triangle unset)
    np.testing.assert_allclose(Lr @ Lr.T, M, atol=1e-10 * np.max(np.abs(ref)))
    stacked = schur.make_group([np.eye(k), 2 * np.eye(k)], [A, 3.0 * A])  # small blocks, batched
    M2, _ = schur.schur_complement(schur.kernel_terms([stacked]), [np.stack([X, X])], [np.stack([Z, Z])], *no_lp, m)
    np.testing.assert_allclose(M2, 10.0 * _sym(ref), atol=1e-11 * np.max(np.abs(ref)))
    G, w = np.random.default_rng(2).standard_normal((3, m)), np.array([1.0, 2.0, 0.5])
    G[1, 1:] = 0.0  # rows of one entry (two on one column) go to the diagonal, the rest dense
    G = np.vstack([G, 3.0 * np.eye(m)[[2]], -0.5 * np.eye(m)[[0]]])
    w = np.concatenate([w, [0.7, 1.3]])
    M3, L3 = schur.schur_complement(schur.kernel_terms([group]), [X[None]], [Z[None]],
                                    schur.lp_terms(G), w, m)
    np.testing.assert_allclose(M3 - M, G.T @ np.diag(w) @ G, atol=1e-12 * np.max(np.abs(ref)))
    np.testing.assert_allclose(L3 @ L3.T, M3, atol=1e-12 * np.max(np.abs(ref)))


def test_large_blocks_on_one_layout_sum_to_the_definition():
    """Large blocks over (nearly) the same variables (Theorem 1's vartheta blocks share N_1,
    N_2) are padded to one layout and their parts added to M once; blocks over disjoint
    variables keep their own."""
    k = 20  # > SMALL_BLOCK: pivot and eigen forms
    (A1, cols1), (A2, cols2) = _mixed_block(k, seed=0), _mixed_block(k, seed=5)
    m = len(cols1)
    A2 = A2.tolil()
    A2[:, 0] = 0.0  # the second block lacks a pivot variable of the first ...
    A2 = A2.tocsc()
    cols2[0] = np.zeros((k, k))
    keep = sp.identity(m, format="csc")[:, [1, 2, 3, 4, 5, 6, 7, 8]]
    A3 = sp.hstack([sp.csc_matrix((k * k, m)), A1 @ keep]).tocsc()  # ... the third is disjoint
    cols3 = [np.zeros((k, k))] * m + [cols1[i] for i in range(1, 9)]
    rng = np.random.default_rng(4)
    Ws = []
    for _ in range(4):
        B = rng.standard_normal((k, k))
        Ws.append(B @ B.T / k + np.eye(k))

    def reference(blocks):
        return sum(np.array([[np.trace(ai @ X @ aj @ Z) for aj in cols] for ai in cols])
                   for X, Z, cols in blocks)

    groups, _ = schur.group_blocks([(np.eye(k), A1), (np.eye(k), A2)])
    assert all(gr.shared for gr in groups)
    assert groups[0].piv_vars.tolist() == groups[1].piv_vars.tolist()
    no_lp = (schur.lp_terms(np.zeros((0, m))), np.zeros(0))
    M, _ = schur.schur_complement(schur.kernel_terms(groups), [Ws[0][None], Ws[1][None]], None,
                                  *no_lp, m)
    ref = reference([(Ws[0], Ws[0], cols1), (Ws[1], Ws[1], cols2)])
    np.testing.assert_allclose(M, _sym(ref), atol=1e-12 * np.max(np.abs(ref)))
    Mz, _ = schur.schur_complement(schur.kernel_terms(groups), [Ws[0][None], Ws[1][None]],
                                   [Ws[2][None], Ws[3][None]], *no_lp, m)  # HKM: X != Z
    ref_z = reference([(Ws[0], Ws[2], cols1), (Ws[1], Ws[3], cols2)])
    np.testing.assert_allclose(Mz, _sym(ref_z), atol=1e-12 * np.max(np.abs(ref_z)))
    apart, _ = schur.group_blocks([(np.eye(k), sp.hstack([A1, sp.csc_matrix((k * k, 8))])),
                                   (np.eye(k), A3)])
    assert not any(gr.shared for gr in apart)  # padding would double the work
    m3 = m + 8
    no_lp3 = (schur.lp_terms(np.zeros((0, m3))), np.zeros(0))
    M3, _ = schur.schur_complement(schur.kernel_terms(apart), [Ws[0][None], Ws[2][None]], None,
                                   *no_lp3, m3)
    ref3 = reference([(Ws[0], Ws[0], cols1 + [np.zeros((k, k))] * 8), (Ws[2], Ws[2], cols3)])
    np.testing.assert_allclose(M3, _sym(ref3), atol=1e-12 * np.max(np.abs(ref3)))


def test_dependent_variables_are_dropped_not_fatal():
    """P enters only through P + P^T: its antisymmetric part is a null direction of the LMIs
    (as parts of Theorem 1's full R are)."""
    a = np.array([[0.5, 0.2], [-0.1, 0.3]])
    spec = VariableSpec.of(full("P", 2, 2))
    lmis = [LMI("lyap", lambda v: a.T @ (v["P"] + v["P"].T) @ a - (v["P"] + v["P"].T), True),
            LMI("pos", lambda v: v["P"] + v["P"].T - jnp.eye(2), True, ">=0")]
    result = solve(spec, lmis, lambda v: jnp.trace(v["P"]), SolverOptions(fallback=None))
    assert result.verified and result.solver["name"] == "IPM"
    assert result.variables["P"][0, 1] == 0.0 or result.variables["P"][1, 0] == 0.0


@pytest.mark.parametrize("radius", [1.05, 1.5])
def test_unstable_lyapunov_is_reported_infeasible_by_the_ipm(radius):
    a = np.random.default_rng(0).standard_normal((3, 3))
    a *= radius / np.max(np.abs(np.linalg.eigvals(a)))
    spec = VariableSpec.of(symmetric("P", 3, psd="strict"))
    lmis = [LMI("lyap", lambda v: a.T @ v["P"] @ a - v["P"], True),
            LMI("P_above_I", lambda v: v["P"] - jnp.eye(3), True, ">=0")]
    result = solve(spec, lmis, trace_objective("P"), SolverOptions(fallback=None))
    assert result.status is Status.INFEASIBLE and result.solver["name"] == "IPM"


def test_ipm_options_reach_the_solver_and_unknown_ones_are_named():
    spec = VariableSpec.of(symmetric("P", 2, psd="strict"))
    lmis = [LMI("lyap", lambda v: 0.25 * v["P"] - v["P"], True)]
    capped = solve(spec, lmis, trace_objective("P"),
                   SolverOptions(fallback=None, max_iters=2))
    assert capped.solver["iterations"] <= 2
    with pytest.raises(Exception, match="tol_nonsense"):
        solve(spec, lmis, None, SolverOptions(solver_kwargs={"tol_nonsense": 1.0}))


@pytest.mark.parametrize("direction", ["nt", "hkm"])
@pytest.mark.parametrize("seed", [0, 3])
def test_both_directions_match_clarabel(seed, direction):
    c, blocks, G, h = _random_problem(seed)
    res = ipm.solve_lmi(c, blocks, G, h, ipm.IPMOptions(direction=direction))
    assert res.status == "optimal"
    assert res.primal_objective == pytest.approx(_clarabel(c, blocks, G, h), rel=1e-5)
    # the duals: A^T(X) + G^T x = c, in the unscaled problem's units
    lhs = sum(A.T @ X.reshape(-1) for (_, A), X in zip(blocks, res.X)) + G.T @ res.x
    np.testing.assert_allclose(lhs, c, atol=1e-6 * (1 + np.max(np.abs(c))))


def test_schur_complement_with_one_matrix_is_the_symmetric_case():
    k = 12
    A, cols = _mixed_block(k)
    B = np.random.default_rng(3).standard_normal((k, k))
    W = B @ B.T / k + np.eye(k)
    terms = schur.kernel_terms([schur.make_group([np.eye(k)], [A])])
    no_lp = (schur.lp_terms(np.zeros((0, len(cols)))), np.zeros(0))
    both, _ = schur.schur_complement(terms, [W[None]], [W[None]], *no_lp, len(cols))
    one, _ = schur.schur_complement(terms, [W[None]], None, *no_lp, len(cols))
    np.testing.assert_allclose(one, both, atol=1e-12 * np.max(np.abs(both)))


@pytest.mark.parametrize("bad", [{"direction": "xy"}, {"blas_threads": 0},
                                 {"blas_threads": 1.5}, {"blas_threads": True}])
def test_ipm_options_are_checked(bad):
    from jaxverify.errors import SettingError

    with pytest.raises(SettingError, match=next(iter(bad))):
        ipm.IPMOptions(**bad)


def test_blas_threads_are_set_for_the_solve_and_restored(monkeypatch):
    from jaxverify.sdp import _blas

    before = _blas.current_blas_threads()
    if not before:
        pytest.skip("no OpenBLAS loaded (another BLAS: blas_threads changes nothing)")
    seen = []
    solve_inner = ipm._solve

    def spy(*args, **kwargs):
        seen.append(_blas.current_blas_threads())
        return solve_inner(*args, **kwargs)

    monkeypatch.setattr(ipm, "_solve", spy)
    c, blocks, G, h = _random_problem(0)
    ipm.solve_lmi(c, blocks, G, h)
    assert seen == [{name: 1 for name in before}]
    assert _blas.current_blas_threads() == before
    ipm.solve_lmi(c, blocks, G, h, ipm.IPMOptions(blas_threads=None))
    assert seen[-1] == before
