"""The LMIs are differentiable in the network weights at a fixed decision vector: through the
network model (IBP, the local sectors, the saturation's sector and the input bound) into
(ma1), the region LMIs and the intersample range LMIs (DESIGN.md, "one JAX definition of each
LMI"; the certified-training gradient needs this)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify import network_from_weights, pendulum
from jaxverify.certificates import build_event_triggered, build_self_triggered
from tests.helpers import lqr_weights, random_variables

ETC = dict(delta_rho=0.3, vartheta_min=1, vartheta_max=3, eps1=0.003, eps2=0.002)
FD_STEP = 1e-6
U_MAX = 5.0  # above the IBP output bound: |u| <= u_bar, so the range bounds move with W1
GRAD_RTOL = 1e-4  # central differences of a smooth function, float64, step 1e-6


def _lmi_value(build, loop, W, weights, layer, name, d, **kw):
    """``lambda_max`` of the LMI ``name`` (``-lambda_min`` for a ``>= 0`` one) at fixed ``d``,
    as a function of the weights ``W`` of layer ``layer`` (the others as in ``weights``)."""
    net = network_from_weights([W if i == layer else w for i, w in enumerate(weights)],
                               u_max=U_MAX)
    problem = build(loop, net, **kw)
    lmi = next(lmi for lmi in problem.lmis if lmi.name == name)
    F = lmi.value(problem.spec.unpack(d))
    eig = jnp.linalg.eigvalsh(0.5 * (F + F.T))
    return eig[-1] if lmi.sense == "<=0" else -eig[0]


def _fixed_point(build, weights, **kw):
    with jax.enable_x64(True):
        problem = build(pendulum(with_sector=True), network_from_weights(weights, u_max=U_MAX), **kw)
        shapes = {v.name: ((v.shape[0], v.shape[0]) if v.kind == "symmetric" else v.shape,
                           {"symmetric": "pd", "full": "full"}.get(v.kind, "nonneg"))
                  for v in problem.spec.variables}
        values = random_variables(np.random.default_rng(3), shapes)
        return problem, problem.spec.pack({k: np.asarray(v) for k, v in values.items()})


@pytest.mark.parametrize("build, kw, layer, names", [
    # W1 enters (ma1) through Pi (OE10) and the region LMIs directly (the IBP starts at p_1)
    (build_event_triggered, ETC, 0, ("ma1_i1[vartheta=3]", "ma1_i2[vartheta=1]", "region_2")),
    # W3 enters (ma1) through Pi and the saturation's sector, the range LMIs through |u| <= u_bar
    (build_event_triggered, ETC, 2, ("ma1_i1[vartheta=3]", "range[step=2]")),
    # W2 enters (ma2) through Pi and the second layer's local sectors
    (build_self_triggered, dict(delta_rho=0.3, s_max=3), 1, ("ma2[s=3]", "ma2_fallback[s=3]")),
])
def test_lmi_gradient_matches_central_differences(build, kw, layer, names):
    weights = [np.asarray(w, np.float64) for w in lqr_weights()]
    problem, d = _fixed_point(build, weights, **kw)
    assert {lmi.name for lmi in problem.lmis} >= set(names)
    W0 = weights[layer]
    with jax.enable_x64(True):
        loop = pendulum(with_sector=True)
        for name in names:
            f = jax.jit(lambda W, name=name: _lmi_value(build, loop, W, weights, layer, name, d,
                                                         **kw))
            grad = np.asarray(jax.grad(f)(jnp.asarray(W0)))
            assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0, name
            fd = np.zeros_like(W0)
            for idx in np.ndindex(W0.shape):
                step = np.zeros_like(W0)
                step[idx] = FD_STEP
                fd[idx] = (float(f(W0 + step)) - float(f(W0 - step))) / (2 * FD_STEP)
            scale = np.abs(fd).max()
            np.testing.assert_allclose(grad, fd, atol=GRAD_RTOL * scale, err_msg=name)


def test_the_sectors_carry_the_gradient(x64):
    """The (ma1) value moves with W2 only through Pi (OE10) and the local sectors; with the
    sectors frozen (caller-supplied) the gradient w.r.t. W2 differs: the sectors' part is
    non-zero."""
    weights = [np.asarray(w, np.float64) for w in lqr_weights()]
    problem, d = _fixed_point(build_event_triggered, weights, **ETC)
    name = "ma1_i1[vartheta=3]"
    lmi = next(lmi for lmi in problem.lmis if lmi.name == name)
    rho, sigma = lmi.args[2], lmi.args[3]

    loop = pendulum(with_sector=True)

    def value(W2, sectors):
        net = network_from_weights([weights[0], W2, weights[2]], u_max=U_MAX)
        prob = build_event_triggered(loop, net, sectors=sectors, **ETC)
        F = next(lm for lm in prob.lmis if lm.name == name).value(prob.spec.unpack(d))
        return jnp.linalg.eigvalsh(0.5 * (F + F.T))[-1]

    free = np.asarray(jax.grad(lambda W: value(W, None))(jnp.asarray(weights[1])))
    frozen = np.asarray(jax.grad(lambda W: value(W, (rho, sigma)))(jnp.asarray(weights[1])))
    assert np.abs(free - frozen).max() > 1e-6 * np.abs(free).max()
