"""Which constraints bind (``solver["dual_trace"]``, :func:`binding_constraints`): the families'
names, and the meaning of a share: relaxing the most binding LMI by ``t I`` lowers the optimal
``trace P1`` by ``t trace(Lambda)``, relaxing one with no dual does not move it. Small network
(tests.helpers.lqr_weights, 2-4-4-1)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import pytest

from jaxverify import network_from_weights, pendulum, save_weights
from jaxverify.certificates import (
    LMI, Certificate, SolveResult, SolverOptions, Status, binding_constraints, binding_text,
    build_event_triggered, lmi_group, solve_problem,
)
from jaxverify.certificates.result import BINDING_SHARE
from tests.helpers import lqr_weights, run_cli

RELAX = 1e-3
"""``t`` of the relaxation: small against the LMIs' scale, large against the solver's accuracy
(the optimum moves by 0.55 of trace P1 = 5.5 here; at 1e-4 the solver's tolerance is 6 % of the
change)."""
RATE_RTOL = 0.05
"""First-order prediction against the re-solved change (measured 1.2 %: the duals are the
IPM's, to its tolerance, and the optimal value is curved in ``t``)."""


@pytest.fixture(scope="module")
def problem():
    with jax.enable_x64(True):
        net = network_from_weights(lqr_weights(), u_max=0.7)
        return build_event_triggered(pendulum(profile="sound", with_sector=True), net,
                                     delta_rho=0.3, eps1=0.003, eps2=0.002, vartheta_max=3,
                                     xi_ratio=0.1)


@pytest.fixture(scope="module")
def cert(problem):
    with jax.enable_x64(True):
        return solve_problem(problem, "trace", SolverOptions())


def _relaxed(problem, name: str, t: float):
    """``problem`` with the LMI ``name`` relaxed by ``t I``."""

    def relax(lmi):
        def fn(v):
            F = lmi.fn(v) if lmi.args is None else lmi.fn(v, lmi.args)
            shift = t * jnp.eye(F.shape[0], dtype=F.dtype)
            return F - shift if lmi.sense == "<=0" else F + shift

        return LMI(lmi.name, fn, lmi.strict, lmi.sense) if lmi.name == name else lmi

    return dataclasses.replace(problem, lmis=tuple(relax(lmi) for lmi in problem.lmis))


@pytest.mark.parametrize("name, group", [
    ("region_12", "region"), ("ma1_i2[vartheta=5]", "ma1[vartheta=5]"), ("range", "range"),
    ("range[step=3]", "range"), ("range_2[step=3]", "range"), ("gs_upper[0]", "gs_upper"),
    ("gs_lower", "gs_lower"), ("xi_ratio", "xi_ratio"),
])
def test_lmi_families(name, group):
    assert lmi_group(name) == group


def test_every_lmi_has_a_dual_trace_and_the_shares_add_up(problem, cert):
    assert cert.verified
    traces = cert.solver["dual_trace"]
    assert set(traces) == {lmi.name for lmi in problem.lmis}
    assert min(traces.values()) > -1e-9  # traces of PSD multipliers
    every = binding_constraints(cert, min_share=0.0)
    assert {g for g, _ in every} == {lmi_group(lmi.name) for lmi in problem.lmis}
    assert sum(s for _, s in every) == pytest.approx(1.0, rel=1e-12)
    shares = binding_constraints(cert)
    assert shares == [(g, s) for g, s in every if s >= BINDING_SHARE]
    assert all(a[1] >= b[1] for a, b in zip(shares, shares[1:]))
    assert binding_text(cert).startswith(f"{shares[0][0]} ")


@pytest.mark.parametrize("solver", [
    {}, {"dual_trace": None}, {"dual_trace": [1.0, 2.0]}, {"dual_trace": {"ma1": "x"}},
    {"dual_trace": {"ma1": float("inf")}},
])
def test_no_or_malformed_duals_give_no_binding_line(cert, solver):
    """A file written before the field, or edited by hand: no line, no traceback."""
    other = dataclasses.replace(cert, solver=solver)
    assert binding_constraints(other) == [] and binding_text(other) is None
    doc = cert.to_json_dict()
    del doc["solver"]["dual_trace"]
    assert binding_text(Certificate.from_json_dict(doc)) is None


def test_a_back_off_or_an_unverified_result_records_no_shares(problem, cert):
    """A back-off's point is a feasibility solve's, whose duals say nothing of the objective."""
    result = SolveResult(Status.VERIFIED, None, {}, {}, {}, 1.0, {"backoff": [{}]}, {},
                         duals={"ma1": jnp.eye(2)})
    assert "dual_trace" not in Certificate.from_solve(
        result, scheme="event_triggered", profile="sound", settings={}).solver
    failed = dataclasses.replace(cert, status=Status.CHECK_FAILED, verified=None)
    assert "dual_trace" in failed.solver and binding_constraints(failed) == []


def test_a_share_is_the_rate_at_which_relaxing_moves_the_optimum(problem, cert):
    traces = cert.solver["dual_trace"]
    top = max(traces, key=traces.get)
    slack = min(traces, key=traces.get)
    assert traces[slack] < 1e-6 * traces[top]
    with jax.enable_x64(True):
        moved = solve_problem(_relaxed(problem, top, RELAX), "trace", SolverOptions())
        still = solve_problem(_relaxed(problem, slack, RELAX), "trace", SolverOptions())
    assert moved.verified and still.verified
    predicted = RELAX * traces[top]
    assert cert.objective - moved.objective == pytest.approx(predicted, rel=RATE_RTOL)
    assert abs(cert.objective - still.objective) < RATE_RTOL * predicted


def test_certify_prints_what_binds_and_records_it(tmp_path, capsys):
    with jax.enable_x64(True):
        save_weights(network_from_weights(lqr_weights(), u_max=0.7), tmp_path / "w.npz")
    code, text, _ = run_cli(capsys, "certify", "--weights", str(tmp_path / "w.npz"), "--scheme",
                            "etc", "--profile", "sound", "--with-sector", "--xi-ratio", "0.1",
                            "--delta-rho", "0.3", "--vartheta-max", "3", "--json",
                            str(tmp_path / "c.json"))
    assert code == 0, text
    doc = json.loads((tmp_path / "c.json").read_text())
    assert set(doc["solver"]["dual_trace"]) == set(doc["lmi_max_eig"])
    line, = [t for t in text.splitlines() if t.startswith("binding: ")]
    assert line.startswith(f"binding: {binding_text(Certificate.from_json_dict(doc))} (")
