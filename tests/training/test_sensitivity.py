"""The certificate's optimal value differentiated through the duals (envelope theorem) agrees
with central finite differences of the re-solved optimal value, in the network weights and the
trigger's eps1, eps2; for the problem's objective and for phase 1 (DESIGN.md, issue 12)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify import network_from_weights, pendulum
from jaxverify.certificates import build_event_triggered
from jaxverify.certificates.objectives import minimise_weighted_trace
from jaxverify.sdp import SolverOptions
from jaxverify.training import gradient_function, lagrangian_term, phase1, sensitivity
from tests.helpers import lqr_weights

FD_STEP = 3e-3
GRAD_RTOL = 0.05  # the bound; measured about 1 % (objective) and 0.5 % (phase 1)
U_MAX = 0.7
LOOP = pendulum(with_sector=True)
OPTIONS = SolverOptions()


def _builder(delta_rho):
    def build(theta):
        net = network_from_weights(theta["weights"], u_max=U_MAX)
        return build_event_triggered(LOOP, net, eps1=theta["eps1"], eps2=theta["eps2"],
                                     delta_rho=delta_rho, vartheta_min=1, vartheta_max=3)
    return build


def _theta():
    weights = [jnp.asarray(w, jnp.float64) for w in lqr_weights(widths=(4, 4))]
    return {"weights": weights, "eps1": jnp.asarray(0.003), "eps2": jnp.asarray(0.002)}


def _directional(theta, grad, direction):
    return sum(float(np.sum(np.asarray(g) * np.asarray(d))) for g, d in
               zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(direction)))


@pytest.mark.parametrize("phase, delta_rho", [("objective", 0.3), ("phase1", 2.0)])
def test_dual_gradient_matches_finite_differences(x64, phase, delta_rho):
    build = _builder(delta_rho)
    theta = _theta()

    def solve(th):
        problem = build(th)
        return (minimise_weighted_trace(problem, OPTIONS) if phase == "objective"
                else phase1(problem, OPTIONS))

    result = solve(theta)
    assert result.verified, result.message
    if phase == "phase1":  # delta_rho = 2 has no certificate: phase 1 measures by how much
        assert not minimise_weighted_trace(build(theta), OPTIONS).verified
        assert result.objective > 0
    sens = sensitivity(result, gradient_function(build, phase=phase), theta, phase)
    assert sens.phase == phase and sens.value == pytest.approx(result.objective)
    rng = np.random.default_rng(0)
    direction = jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=np.shape(x))),
                                       theta)
    analytic = _directional(theta, sens.grad, direction)
    plus, minus = (jax.tree_util.tree_map(lambda x, d, s=s: x + s * FD_STEP * d, theta, direction)
                   for s in (1.0, -1.0))
    fd = (solve(plus).objective - solve(minus).objective) / (2 * FD_STEP)
    assert abs(analytic) > 0
    assert abs(analytic - fd) <= GRAD_RTOL * abs(fd), (analytic, fd)


def test_duals_satisfy_the_dual_equation(x64):
    """``sum <Lambda_i, dF_i/dd>`` (signed) is the objective's gradient ``c`` at the solution,
    for the variables no bound touches (the free matrices N_i): the duals are the problem's."""
    build = _builder(0.3)
    problem = build(_theta())
    result = minimise_weighted_trace(problem, OPTIONS)
    assert result.verified and set(result.duals) == set(problem.lmi_names())
    for dual in result.duals.values():
        assert np.linalg.eigvalsh(dual)[0] >= -1e-8 * max(1.0, np.abs(dual).max())
    grad_d = np.asarray(jax.grad(lambda d: lagrangian_term(problem, result.duals, d))(
        jnp.asarray(result.d)))
    slices = problem.spec.slices()
    free = [v.name for v in problem.spec.variables if v.bound is None and v.name != "P"]
    assert free
    for name in free:  # c = 0 there: the Lagrangian is stationary in the free variables
        g = grad_d[slices[name]]
        assert np.abs(g).max() <= 1e-3 * np.abs(grad_d).max(), name
