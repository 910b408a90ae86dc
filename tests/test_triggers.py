"""Checks of the trigger settings and their behaviour as pytrees."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify.errors import SettingError, ShapeError
from jaxverify.triggers import DynamicEventTrigger, Periodic, SelfTrigger, with_vartheta

EYE = np.eye(2)


def etc(**overrides):
    kwargs = dict(vartheta=2, eps1=0.003, eps2=0.002, mu=0.05, g=500.0, Xi1=EYE, Xi2=EYE)
    kwargs.update(overrides)
    return DynamicEventTrigger(**kwargs)


def stc(**overrides):
    kwargs = dict(eps1=0.8, eps2=0.6, s_max=10, Xi1=EYE, Xi2=EYE)
    kwargs.update(overrides)
    return SelfTrigger(**kwargs)


def test_valid_settings_build():
    trig = etc()
    assert isinstance(trig.eps1, np.ndarray) and trig.alpha_update == "reset"
    assert etc(g=0.0, alpha_update="paper").alpha_update == "paper"
    assert Periodic(1).vartheta == 1
    assert stc().s_max == 10
    # g exactly at the bound 1/(1 - mu) is admissible (1 - mu - 1/g = 0).
    etc(mu=0.5, g=2.0)


@pytest.mark.parametrize(
    "build, field",
    [
        (lambda: Periodic(0), "vartheta"),
        (lambda: Periodic(1.5), "vartheta"),
        (lambda: etc(vartheta=0), "vartheta"),
        (lambda: etc(vartheta=np.array([1, 0, 2])), "vartheta"),
        (lambda: etc(eps1=1.5), "eps1"),
        (lambda: etc(eps2=-0.1), "eps2"),
        (lambda: etc(mu=1.0), "mu"),
        (lambda: etc(mu=-0.01), "mu"),
        (lambda: etc(g=-1.0), "g"),
        (lambda: etc(mu=0.5, g=1.5), "1 - mu - 1/g"),
        (lambda: etc(alpha0=-1.0), "alpha0"),
        (lambda: etc(Xi1=np.diag([1.0, -1.0])), "Xi1"),
        (lambda: etc(Xi2=np.zeros((2, 2))), "Xi2"),
        (lambda: etc(Xi1=np.array([[1.0, 0.5], [0.0, 1.0]])), "Xi1"),
        (lambda: etc(alpha_update="lazy"), "alpha_update"),
        (lambda: stc(eps1=2.0), "eps1"),
        (lambda: stc(s_max=0), "s_max"),
        (lambda: stc(s_max=2.5), "s_max"),
        (lambda: stc(Xi2=-np.eye(2)), "Xi2"),
    ],
)
def test_bad_settings_name_the_field(build, field):
    with pytest.raises(SettingError, match=field.replace("(", r"\(").replace(")", r"\)")):
        build()


@pytest.mark.parametrize(
    "build, field",
    [
        (lambda: etc(Xi1=np.eye(3)[:2]), "Xi1"),
        (lambda: etc(Xi2=np.ones(2)), "Xi2"),
        (lambda: etc(Xi2=np.eye(3)), "Xi2"),
        (lambda: stc(Xi1=np.eye(2)[:1]), "Xi1"),
    ],
)
def test_wrong_xi_shape_is_a_shape_error(build, field):
    with pytest.raises(ShapeError, match=field):
        build()


def test_construction_inside_jit_and_vmap():
    @jax.jit
    def margin(vartheta, eps1, xi):
        trig = DynamicEventTrigger(vartheta, eps1, 0.002, 0.05, 500.0, xi, xi)
        return trig.beta(jnp.ones(2), jnp.zeros(2)) + trig.vartheta

    assert np.isfinite(margin(3, 0.1, jnp.eye(2)))
    varthetas = jax.vmap(lambda v: Periodic(v).vartheta * 2)(jnp.arange(1, 4))
    assert list(np.asarray(varthetas)) == [2, 4, 6]
    eps = jax.vmap(lambda e: stc(eps1=e).margin(jnp.ones(2), jnp.ones(2)))(jnp.linspace(0, 1, 3))
    assert eps.shape == (3,)


def test_pytree_roundtrip_with_placeholders_and_batches():
    trig = etc(alpha0=5e6, alpha_update="paper")
    leaves, treedef = jax.tree.flatten(trig)
    assert len(leaves) == 8  # static alpha_update is not a leaf
    jax.tree.unflatten(treedef, [object()] * len(leaves))  # placeholders are skipped
    again = jax.tree.unflatten(treedef, leaves)
    assert again.alpha_update == "paper" and float(again.alpha0) == 5e6
    shapes = jax.tree.map(lambda x: x.shape, trig)  # tuples are not checked either
    assert shapes.Xi1 == (2, 2)
    # a batch of triggers is a trigger with a leading axis, and is vmappable
    batch = jax.tree.map(lambda *xs: np.stack(xs), etc(eps1=0.1), etc(eps1=0.2))
    betas = jax.vmap(lambda t: t.beta(jnp.ones(2), jnp.zeros(2)))(batch)
    np.testing.assert_allclose(betas, [0.1 * 2 + 0.002 * 0 - 2, 0.2 * 2 - 2])
    jitted = jax.jit(lambda t: t)(stc())
    assert jitted.s_max == 10


def test_replace_and_with_vartheta():
    trig = etc()
    assert int(with_vartheta(trig, 4).vartheta) == 4
    assert int(with_vartheta(Periodic(2), 3).vartheta) == 3
    with pytest.raises(SettingError, match="vartheta"):
        dataclasses.replace(trig, vartheta=0)
    with pytest.raises(SettingError, match="SelfTrigger"):
        with_vartheta(stc(), 2)


def test_beta_and_margin_formulas():
    rng = np.random.default_rng(0)
    x, x_hat = rng.normal(size=2), rng.normal(size=2)
    A = rng.normal(size=(2, 2))
    xi1, xi2 = A @ A.T + np.eye(2), np.diag([2.0, 0.5])
    trig = etc(eps1=0.3, eps2=0.2, Xi1=xi1, Xi2=xi2)
    e = x - x_hat
    expected = 0.3 * x @ xi1 @ x + 0.2 * x_hat @ xi1 @ x_hat - e @ xi2 @ e  # (as2)
    with jax.enable_x64(True):
        np.testing.assert_allclose(trig.beta(x, x_hat), expected, rtol=1e-12)
        np.testing.assert_allclose(trig.beta_reset(x), 0.5 * x @ xi1 @ x, rtol=1e-12)
        # (st3) in block form equals (st2)
        s = SelfTrigger(0.3, 0.2, 3, xi1, xi2)
        block = np.block([[0.3 * xi1 - xi2, xi2], [xi2, 0.2 * xi1 - xi2]])
        v = np.concatenate([x, x_hat])
        np.testing.assert_allclose(s.margin(x, x_hat), v @ block @ v, rtol=1e-12)
