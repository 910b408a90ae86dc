"""The built-in interior-point method: against Clarabel, its Schur complement, infeasibility."""

import cvxpy as cp
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from jaxverify.sdp import ipm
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
    group = ipm._make_group([np.eye(k)], [A])
    assert group.pivots.size >= 4 and group.V.shape[1] >= 1  # both fast paths are exercised
    m = len(cols)
    no_lp = (np.zeros((0, m)), np.zeros(0))
    M, L = ipm._schur([ipm._terms(group)], [X[None]], [Z[None]], *no_lp, m)
    ref = np.array([[np.trace(ai @ X @ aj @ Z) for aj in cols] for ai in cols])
    np.testing.assert_allclose(M, _sym(ref), atol=1e-12 * np.max(np.abs(ref)))
    assert not np.isfinite(L).all()  # the zero column makes M singular: JAX gives NaN ...
    Lr, _ = ipm._factor(M, L)  # ... and _factor regularises the diagonal
    Lr = np.tril(Lr)  # (cho_factor leaves the other triangle unset)
    np.testing.assert_allclose(Lr @ Lr.T, M, atol=1e-10 * np.max(np.abs(ref)))
    stacked = ipm._make_group([np.eye(k), 2 * np.eye(k)], [A, 3.0 * A])  # small blocks, batched
    M2, _ = ipm._schur([ipm._terms(stacked)], [np.stack([X, X])], [np.stack([Z, Z])], *no_lp, m)
    np.testing.assert_allclose(M2, 10.0 * _sym(ref), atol=1e-11 * np.max(np.abs(ref)))
    G, w = np.random.default_rng(2).standard_normal((3, m)), np.array([1.0, 2.0, 0.5])
    M3, L3 = ipm._schur([ipm._terms(group)], [X[None]], [Z[None]], G, w, m)
    np.testing.assert_allclose(M3 - M, G.T @ np.diag(w) @ G, atol=1e-12 * np.max(np.abs(ref)))
    np.testing.assert_allclose(L3 @ L3.T, M3, atol=1e-12 * np.max(np.abs(ref)))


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
