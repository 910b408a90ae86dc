"""Tests of the generic SDP machinery (specs, affine compiler, solve, a-posteriori check, JSON)."""

import dataclasses
import json
import sys

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxverify.certificates import Certificate, Ellipsoid
from jaxverify.certificates.result import FORMAT_VERSION
from jaxverify.sdp import (
    LMI,
    Status,
    SolverOptions,
    VariableSpec,
    check_point,
    compile_problem,
    diagonal,
    full,
    nonneg_scalar,
    nonneg_vector,
    scalar,
    solve,
    symmetric,
    trace_objective,
    vector,
)
from jaxverify.errors import (
    CertificateFormatError, JaxVerifyError, SettingError, ShapeError, SolverError,
)

ROUND_TRIP_ATOL = 0.0  # pack/unpack only move numbers: exact
COMPILE_RTOL = 1e-12  # compiled affine map vs direct evaluation, relative to the entries' scale
OBJECTIVE_RTOL = 1e-6  # solver optimum vs the analytic optimum
SPECTRAL_RADIUS_STABLE = 0.9
SPECTRAL_RADIUS_UNSTABLE = 1.1


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


def _all_kinds_spec() -> VariableSpec:
    return VariableSpec.of(
        symmetric("P", 3, psd="strict"), full("N", 3, 2), diagonal("T", 2, psd="nonstrict"),
        nonneg_vector("gam", 2), vector("v", 3), scalar("s"), nonneg_scalar("lam"),
    )


_MAKERS = {
    "symmetric": lambda i, n: symmetric(f"x{i}", n),
    "full": lambda i, n: full(f"x{i}", n, n + 1),
    "diagonal": lambda i, n: diagonal(f"x{i}", n, psd="strict"),
    "nonneg_vector": lambda i, n: nonneg_vector(f"x{i}", n),
    "vector": lambda i, n: vector(f"x{i}", n),
    "scalar": lambda i, n: scalar(f"x{i}"),
    "nonneg_scalar": lambda i, n: nonneg_scalar(f"x{i}", strict=True),
}


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted(_MAKERS)), st.integers(1, 4)), min_size=1,
                max_size=4), st.integers(0, 2**31 - 1))
def test_pack_unpack_round_trip_every_kind(kinds, seed):
    with jax.enable_x64(True):
        spec = VariableSpec(tuple(_MAKERS[k](i, n) for i, (k, n) in enumerate(kinds)))
        d = np.random.default_rng(seed).standard_normal(spec.size)
        values = spec.unpack(d)
        for v in spec.variables:
            assert values[v.name].shape == (v.shape[:1] * 2 if v.kind in ("symmetric", "diagonal")
                                            else v.shape)
            if v.kind == "symmetric":
                np.testing.assert_array_equal(values[v.name], values[v.name].T)
        np.testing.assert_allclose(spec.pack(values), d, rtol=0, atol=ROUND_TRIP_ATOL)


def test_unpack_and_pack_work_under_jit_and_vmap():
    spec = _all_kinds_spec()
    d = np.random.default_rng(0).standard_normal((4, spec.size))
    eager = [spec.unpack(row) for row in d]
    batched = jax.jit(jax.vmap(spec.unpack))(d)
    for i, values in enumerate(eager):
        for name in spec.names:
            np.testing.assert_array_equal(batched[name][i], values[name])
    np.testing.assert_array_equal(jax.jit(jax.vmap(spec.pack))(batched), d)


def test_unpack_is_differentiable_and_counts_symmetric_entries_twice():
    spec = VariableSpec.of(symmetric("P", 2), diagonal("T", 2))
    grad = jax.grad(lambda d: sum(jnp.sum(x) for x in spec.unpack(d).values()))(jnp.zeros(5))
    # P stored as (P00, P01, P11): P01 appears twice in the matrix; T's entries once.
    np.testing.assert_array_equal(grad, [1.0, 2.0, 1.0, 1.0, 1.0])


def test_spec_rejects_malformed_input():
    with pytest.raises(SettingError, match="duplicates"):
        VariableSpec.of(scalar("a"), vector("a", 2))
    with pytest.raises(SettingError, match="bound"):
        symmetric("P", 2, psd="yes")
    spec = VariableSpec.of(symmetric("P", 2))
    with pytest.raises(ShapeError, match=r"expected d of shape \(3,\), got \(4,\)"):
        spec.unpack(jnp.zeros(4))
    with pytest.raises(ShapeError, match="expected P of shape"):
        spec.pack({"P": jnp.zeros((3, 3))})
    with pytest.raises(SettingError, match="missing"):
        spec.pack({})


def _random_lmis(rng):
    a = rng.standard_normal((3, 3))
    b = rng.standard_normal((3, 2))
    c = rng.standard_normal((2, 3))

    def lyap_like(v):  # A^T P A - P + S, with an off-diagonal block built from N and gamma
        top = a.T @ v["P"] @ a - v["P"] + v["s"] * jnp.eye(3) + jnp.diag(v["v"])
        off = v["N"] + v["P"] @ b
        bottom = -jnp.diag(v["gam"]) - v["T"] + v["lam"] * (c @ c.T)
        return jnp.block([[top, off], [off.T, bottom]])

    def nonsymmetric(v):  # only the symmetric part is constrained
        return v["N"] @ c + v["P"] + 2.0 + jnp.outer(v["v"], jnp.ones(3))

    def region(v):
        w = c[:1].T
        return jnp.block([[jnp.ones((1, 1)) * (1.0 + v["lam"]), w.T], [w, v["P"]]])

    return [LMI("lyap_like", lyap_like, True), LMI("nonsymmetric", nonsymmetric, False),
            LMI("region", region, False, ">=0")]


@dataclasses.dataclass(frozen=True)
class _WithArgs:
    """An LMI function of ``(v, args)``: ``scale * fn(v)``, compiled through the jitted path."""

    fn: object

    def __call__(self, v, scale):
        return scale * self.fn(v)


def _with_args(lmi: LMI, scale=1.0) -> LMI:
    return LMI(lmi.name, _WithArgs(lmi.fn), lmi.strict, lmi.sense, args=scale)


@pytest.mark.parametrize("seed, args", [(0, False), (1, False), (2, False), (0, True),
                                        (1, True)])
def test_compiled_affine_map_equals_direct_evaluation(seed, args):
    rng = np.random.default_rng(seed)
    spec = _all_kinds_spec()
    lmis = _random_lmis(rng)
    if args:  # the jitted, per-variable linearisation (with its sparse symmetric part)
        lmis = [_with_args(lmi) for lmi in lmis]
    weight = rng.standard_normal((3, 3))

    def objective(v):
        return jnp.trace(weight @ v["P"]) + 3.0 * v["s"] - jnp.sum(v["gam"]) + 0.5

    compiled = compile_problem(spec, lmis, objective)
    for _ in range(5):
        d = rng.standard_normal(spec.size) * 10.0
        values = spec.unpack(d)
        for lmi, comp in zip(lmis, compiled.lmis):
            direct = np.asarray(lmi.value(values))
            direct = 0.5 * (direct + direct.T)
            scale = 1.0 + np.max(np.abs(direct))
            np.testing.assert_allclose(comp.evaluate(d), direct, rtol=0, atol=COMPILE_RTOL * scale)
            assert comp.A.nnz < comp.A.shape[0] * comp.A.shape[1]  # zeros were dropped
        direct_obj = float(objective(values))
        got = float(compiled.c @ d + compiled.c0)
        assert abs(got - direct_obj) <= COMPILE_RTOL * (1.0 + abs(direct_obj)) * 10


@pytest.mark.parametrize("fn, fragment", [
    (lambda v: v["P"] @ v["P"], "quadratic"),
    (lambda v: jnp.abs(v["P"]) - jnp.eye(2), "piecewise linear"),
    (lambda v: jnp.sin(v["P"]), "smooth nonlinear"),
])
@pytest.mark.parametrize("args", [False, True])
def test_non_affine_lmi_is_rejected_naming_the_constraint(fn, fragment, args):
    spec = VariableSpec.of(symmetric("P", 2))
    lmis = [LMI("good", lambda v: v["P"], True), LMI("bad", fn, True)]
    with pytest.raises(SettingError, match=r"LMI 'bad' is not affine"):
        compile_problem(spec, [_with_args(lmi) for lmi in lmis] if args else lmis)


@pytest.mark.parametrize("args", [False, True])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_lmi_is_rejected_naming_the_constraint(bad, args):
    spec = VariableSpec.of(symmetric("P", 2))
    for fn in (lambda v: v["P"] + bad, lambda v: v["P"] * jnp.array([[1.0, bad], [bad, 1.0]])):
        lmi = LMI("bad", fn, True)
        with pytest.raises(SettingError, match=r"LMI 'bad' or its Jacobian is not finite"):
            compile_problem(spec, [_with_args(lmi) if args else lmi])


def _rectangular(v, args):
    return v["P"][:1] * args


def test_non_affine_objective_and_bad_shapes_are_rejected():
    spec = VariableSpec.of(symmetric("P", 2))
    ok = [LMI("ok", lambda v: v["P"], True, ">=0")]
    with pytest.raises(SettingError, match="objective is not affine"):
        compile_problem(spec, ok, lambda v: jnp.sum(v["P"] ** 2))
    with pytest.raises(ShapeError, match="scalar"):
        compile_problem(spec, ok, lambda v: v["P"])
    with pytest.raises(ShapeError, match="square matrix"):
        compile_problem(spec, [LMI("rect", lambda v: v["P"][:1], True)])
    with pytest.raises(ShapeError, match="square matrix"):  # the jitted path (args) too
        compile_problem(spec, [LMI("rect", _rectangular, True, args=2.0)])
    with pytest.raises(SettingError, match="unique LMI names"):
        compile_problem(spec, ok + ok)


def _lyapunov_problem(radius, seed, n=3):
    a = np.random.default_rng(seed).standard_normal((n, n))
    a *= radius / np.max(np.abs(np.linalg.eigvals(a)))
    spec = VariableSpec.of(symmetric("P", n, psd="strict"))
    lmis = [LMI("lyap", lambda v: a.T @ v["P"] @ a - v["P"], True),
            LMI("P_above_I", lambda v: v["P"] - jnp.eye(n), True, ">=0")]
    return a, spec, lmis


@pytest.mark.parametrize("seed", [0, 3])
def test_lyapunov_stable_is_verified_with_margin(seed):
    a, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, seed)
    options = SolverOptions()
    result = solve(spec, lmis, trace_objective("P"), options)
    assert result.status is Status.VERIFIED and result.verified, result.message
    assert result.lmi_max_eig["lyap"] <= -options.check_margin
    assert result.lmi_max_eig["P_above_I"] <= -options.check_margin
    p = result.variables["P"]
    assert np.max(np.linalg.eigvalsh(a.T @ p @ a - p)) < 0.0  # independent recomputation
    assert np.min(np.linalg.eigvalsh(p)) > 1.0
    assert result.variable_margins["P"] == pytest.approx(np.min(np.linalg.eigvalsh(p)))
    assert result.objective == pytest.approx(np.trace(p), rel=1e-12)
    assert set(result.timings) == {"build_s", "solve_s", "check_s"}
    assert result.solver["name"] == "IPM" and result.solver["iterations"] > 0


@pytest.mark.parametrize("seed", [0, 3])
def test_lyapunov_unstable_is_infeasible(seed):
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_UNSTABLE, seed)
    result = solve(spec, lmis)
    assert result.status is Status.INFEASIBLE
    assert result.d is None and not result.verified


def test_trace_objective_reaches_the_analytic_optimum():
    # min trace(Y P) s.t. P >= I with Y > 0: optimum P = I, value trace(Y); the solve imposes
    # the nonstrict margin, P - I >= nonstrict_eps I, so its optimum is (1 + nonstrict_eps) trace(Y).
    rng = np.random.default_rng(5)
    g = rng.standard_normal((3, 3))
    y = g @ g.T + np.eye(3)
    spec = VariableSpec.of(symmetric("P", 3))
    lmis = [LMI("P_above_I", lambda v: v["P"] - jnp.eye(3), False, ">=0")]
    options = SolverOptions()
    result = solve(spec, lmis, trace_objective("P", y), options)
    assert result.verified, result.message
    expected = (1.0 + options.nonstrict_eps) * np.trace(y)
    assert result.objective == pytest.approx(expected, rel=OBJECTIVE_RTOL)


CVXPY = SolverOptions(solver="CLARABEL", fallback="SCS")
"""The cvxpy path (the tests below patch ``cp.Problem.solve``)."""


def _corrupting_solve(monkeypatch, status=None, corrupt=True):
    original = cp.Problem.solve

    def fake(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        if corrupt:
            for var in self.variables():
                var.value = np.zeros(var.shape)  # P = 0: violates the strict LMIs
        if status is not None:
            self._status = status
        return out

    monkeypatch.setattr(cp.Problem, "solve", fake)


def test_optimal_but_bad_point_is_check_failed(monkeypatch):
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    _corrupting_solve(monkeypatch)
    result = solve(spec, lmis, options=CVXPY)
    assert result.status is Status.CHECK_FAILED and not result.verified
    assert {"lyap", "P_above_I"} <= {f.split("'")[1] for f in result.failed}
    assert "check fails" in result.message and result.hint


def test_inaccurate_bad_point_is_solver_inaccurate(monkeypatch):
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    _corrupting_solve(monkeypatch, status=cp.OPTIMAL_INACCURATE)
    assert solve(spec, lmis, options=CVXPY).status is Status.SOLVER_INACCURATE


def test_inaccurate_but_good_point_is_verified(monkeypatch):
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    _corrupting_solve(monkeypatch, status=cp.OPTIMAL_INACCURATE, corrupt=False)
    result = solve(spec, lmis, options=CVXPY)
    assert result.status is Status.VERIFIED
    assert result.solver["status"] == cp.OPTIMAL_INACCURATE


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_scs_stopped_early_on_a_tight_problem_is_not_verified():
    _, spec, lmis = _lyapunov_problem(0.999, 0)  # nearly unstable: a thin feasible set
    options = SolverOptions(solver="SCS", fallback=None, max_iters=5)
    result = solve(spec, lmis, trace_objective("P"), options)
    assert result.status in (Status.CHECK_FAILED, Status.SOLVER_INACCURATE), result.status


def test_check_point_tolerances():
    spec = VariableSpec.of(scalar("x"))
    d = np.zeros(1)

    def const(value, strict, sense="<=0"):
        return LMI("c", lambda v: value * jnp.eye(2) + 0.0 * v["x"], strict, sense)

    exact = SolverOptions()
    assert check_point(spec, [const(-1e-12, False)], d, exact).ok
    assert not check_point(spec, [const(1e-12, False)], d, exact).ok
    assert check_point(spec, [const(1e-12, False)], d, SolverOptions(nonstrict_tol=1e-11)).ok
    assert not check_point(spec, [const(-1e-10, True)], d, exact).ok  # below check_margin
    assert check_point(spec, [const(-1e-8, True)], d, exact).ok
    flipped = check_point(spec, [const(1e-3, True, ">=0")], d, exact)
    assert flipped.ok and flipped.lmi_max_eig["c"] == pytest.approx(-1e-3)
    signs = VariableSpec.of(nonneg_vector("g", 2), diagonal("T", 2, psd="strict"))
    bad = check_point(signs, [], np.array([1.0, -1e-12, 1.0, 1e-12]), exact)
    assert bad.variable_margins == {"g": -1e-12, "T": 1e-12}
    assert len(bad.failed) == 2


def test_unknown_solver_raises_naming_installed_ones():
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    with pytest.raises(SolverError, match="CLARABEL") as info:
        solve(spec, lmis, options=SolverOptions(solver="NOT_A_SOLVER"))
    assert "NOT_A_SOLVER" in str(info.value)


def test_solver_exception_becomes_solver_error_status(monkeypatch):
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    calls = []

    def boom(self, *args, solver=None, **kwargs):
        calls.append(solver)
        raise cp.error.SolverError(f"{solver} exploded")

    monkeypatch.setattr(cp.Problem, "solve", boom)
    result = solve(spec, lmis, options=CVXPY)
    assert result.status is Status.SOLVER_ERROR and result.d is None
    assert calls == ["CLARABEL", "SCS"]
    assert "CLARABEL exploded" in result.message and "SCS exploded" in result.message
    assert result.hint


def test_fallback_is_used_only_when_the_first_solver_raises(monkeypatch):
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    original = cp.Problem.solve

    def flaky(self, *args, solver=None, **kwargs):
        if solver == "CLARABEL":
            raise cp.error.SolverError("clarabel down")
        return original(self, *args, solver=solver, **kwargs)

    monkeypatch.setattr(cp.Problem, "solve", flaky)
    result = solve(spec, lmis, options=CVXPY)
    assert result.solver["name"] == "SCS" and "clarabel down" in result.solver["errors"]
    assert result.status is not Status.SOLVER_ERROR


def test_solver_options_validation_and_kwargs():
    with pytest.raises(SettingError, match="check_margin"):
        SolverOptions(eps=1e-9, check_margin=1e-6)
    with pytest.raises(SettingError, match="eps"):
        SolverOptions(eps=-1.0)
    opts = SolverOptions(solver="clarabel", max_iters=7, solver_kwargs={"tol_feas": 1e-9})
    assert opts.solver == "CLARABEL"
    kw = opts.kwargs_for("CLARABEL")
    assert kw["max_iter"] == 7 and kw["tol_feas"] == 1e-9
    assert opts.kwargs_for("SCS")["max_iters"] == 7 and "tol_feas" not in opts.kwargs_for("SCS")


def _certificate() -> Certificate:
    _, spec, lmis = _lyapunov_problem(SPECTRAL_RADIUS_STABLE, 0)
    result = solve(spec, lmis, trace_objective("P"))
    return Certificate.from_solve(result, scheme="test", profile="sound",
                                  settings={"n": 2, "eps": np.float64(1e-6), "cases": (1, 2)})


def test_certificate_json_round_trip():
    cert = _certificate()
    assert cert.verified and cert.sound and cert.ellipsoid is not None
    doc = json.loads(json.dumps(cert.to_json_dict()))
    assert doc["format_version"] == FORMAT_VERSION
    assert doc["Xi1"] is None and doc["Xi2"] is None
    p = cert.variables["P"]
    np.testing.assert_array_equal(doc["P1"], p[:2, :2])
    assert doc["trace_P1"] == pytest.approx(np.trace(p[:2, :2]))
    assert doc["area"] == pytest.approx(np.pi / np.sqrt(np.linalg.det(p[:2, :2])))
    back = Certificate.from_json_dict(doc)
    assert back.status is cert.status and back.verified and back.sound
    np.testing.assert_array_equal(back.variables["P"], p)
    np.testing.assert_array_equal(back.ellipsoid.P1, cert.ellipsoid.P1)
    assert back.lmi_max_eig == cert.lmi_max_eig and back.settings == doc["settings"]
    assert back.to_json_dict() == doc


@pytest.mark.parametrize("key", ["status", "P1", "variables", "format_version"])
def test_certificate_json_missing_field_raises(key):
    doc = _certificate().to_json_dict()
    del doc[key]
    with pytest.raises(CertificateFormatError, match=key if key != "format_version" else "version"):
        Certificate.from_json_dict(doc)


def test_certificate_json_wrong_version_and_inconsistency_raise():
    doc = _certificate().to_json_dict()
    with pytest.raises(CertificateFormatError, match="format_version 1, got 99"):
        Certificate.from_json_dict({**doc, "format_version": 99})
    with pytest.raises(JaxVerifyError, match="contradicts"):
        Certificate.from_json_dict({**doc, "status": "infeasible"})
    with pytest.raises(SettingError, match="contradicts"):
        Certificate(scheme="s", profile="paper", status=Status.VERIFIED, sound=True,
                    unsound_reasons=("sector below tanh'(0)",))
    unsound = Certificate(scheme="s", profile="paper", status="infeasible",
                          unsound_reasons=("x",))
    assert not unsound.sound and not unsound.verified


def test_ellipsoid_area_volume_contains():
    ell = Ellipsoid(np.diag([1 / 4.0, 1 / 9.0]))  # semi-axes 2 and 3
    assert ell.area == pytest.approx(6.0 * np.pi)
    assert ell.contains(np.array([[1.9, 0.0], [0.0, 3.1]])).tolist() == [True, False]
    ball = Ellipsoid(np.eye(3) / 4.0)  # radius 2
    assert ball.volume == pytest.approx(4.0 / 3.0 * np.pi * 8.0)
    with pytest.raises(ShapeError, match="n = 2"):
        _ = ball.area
    with pytest.raises(SettingError, match="positive-definite"):
        Ellipsoid(np.diag([1.0, -1.0]))


def test_the_check_compiles_its_unpacking_once_per_layout():
    """Equal variable layouts built anew (every certificate builds its own) share one compiled
    unpacking: a bound method ``spec.unpack`` as the cache key missed every time (methods
    compare their ``self`` by identity), and the check recompiled on every solve."""
    unpacked = sys.modules["jaxverify.sdp.solve"]._unpacked  # jaxverify.sdp.solve: the function
    with jax.enable_x64(True):
        specs = [VariableSpec.of(symmetric("P", 3), full("N", 2, 4)) for _ in range(3)]
        before = unpacked._cache_size()
        for spec in specs:
            check = check_point(spec, [], np.arange(spec.size, dtype=float))
            assert check.ok
        assert unpacked._cache_size() == before + 1
