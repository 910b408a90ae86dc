"""Tests of the stored exports of jitted functions (jaxverify.sdp.exported): what is stored,
that a stored export is used without tracing the function again and gives the same affine maps,
and that unreadable, unwritable and unkeyable cases fall back to plain jit."""

from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxverify import network_from_weights, pendulum
from jaxverify.certificates import build_event_triggered
from jaxverify.sdp import compile_problem
from jaxverify.sdp import exported

from tests.helpers import lqr_weights

ETC = dict(delta_rho=0.5, vartheta_min=1, vartheta_max=3, eps1=0.003, eps2=0.002)


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield


@pytest.fixture
def store(tmp_path, monkeypatch):
    """The store in a temporary folder (as if JAX's compilation cache were there)."""
    where = tmp_path / exported.SUBDIR
    monkeypatch.setattr(exported, "store", lambda: where)
    return where


def _problem():
    """The problem, built without the store: the network's bounds are stored exports too, and
    the files these tests count are the LMIs' only."""
    net = network_from_weights([np.asarray(w) for w in lqr_weights()], u_max=0.7)
    with mock.patch.object(exported, "store", lambda: None):
        return build_event_triggered(pendulum(with_sector=True), net, **ETC)


def _boom(*args):
    raise AssertionError("traced although a stored export exists")


def test_compiled_problem_is_the_same_through_the_store(store, monkeypatch):
    """The first compile writes one export per LMI function; a second, with the in-process
    jitted linearisations made unusable, reads them and gives the same F0 and Jacobians."""
    problem = _problem()
    monkeypatch.setattr(exported, "store", lambda: None)
    plain = compile_problem(problem.spec, problem.lmis)
    assert not store.exists()
    monkeypatch.setattr(exported, "store", lambda: store)
    first = compile_problem(problem.spec, problem.lmis)
    files = sorted(store.glob("*.bin"))
    kinds = {(type(lmi.fn).__name__, getattr(lmi.fn, "i", None)) for lmi in problem.lmis
             if lmi.args is not None}
    assert len(files) == len(kinds) >= 3  # Ma1 i = 1, 2 and the ellipsoid bounds
    exported._read.cache_clear()
    from jaxverify.sdp import compile as compile_module
    monkeypatch.setattr(compile_module, "_jitted_linearisation", lambda fn, spec: _boom)
    second = compile_problem(problem.spec, problem.lmis)
    for a, b, c in zip(plain.lmis, first.lmis, second.lmis):
        scale = 1.0 + np.abs(a.f0).max() + abs(a.A).max()
        for x in (b, c):
            np.testing.assert_allclose(x.f0, a.f0, rtol=0, atol=1e-12 * scale)
            np.testing.assert_allclose(x.A.toarray(), a.A.toarray(), rtol=0, atol=1e-12 * scale)


def test_plain_compile_without_a_store(monkeypatch):
    monkeypatch.setattr(exported, "store", lambda: None)
    calls = []
    jitted = jax.jit(lambda x: 2.0 * x)
    out = exported.stored_call(lambda *a: calls.append(1) or jitted(*a), (jnp.ones(3),),
                        _problem().lmis[0].fn)
    assert calls == [1] and np.allclose(out, 2.0)


def test_a_corrupt_file_is_exported_again(store):
    fn = _problem().lmis[0].fn
    args = (np.arange(3.0),)
    jitted = jax.jit(lambda x: x + 1.0)
    np.testing.assert_allclose(exported.stored_call(jitted, args, fn), [1.0, 2.0, 3.0])
    (path,) = store.glob("*.bin")
    path.write_bytes(b"not an export")
    exported._read.cache_clear()
    np.testing.assert_allclose(exported.stored_call(jitted, args, fn), [1.0, 2.0, 3.0])
    assert path.stat().st_size > 100  # replaced by a whole export
    exported._read.cache_clear()
    np.testing.assert_allclose(exported.stored_call(_boom, args, fn), [1.0, 2.0, 3.0])


def test_unkeyable_identities_are_not_stored(store):
    """A closure (its repr holds an address), an object from outside jaxverify and an array
    that numpy elides in its repr are jitted, not stored."""
    jitted = jax.jit(lambda x: x * 3.0)
    args = (np.ones(2),)
    for identity in (lambda: None, object(), np.zeros(2000), (_problem().lmis[0].fn, object())):
        assert exported.key(identity, args) is None
        np.testing.assert_allclose(exported.stored_call(jitted, args, identity), 3.0)
    assert not store.exists()


def test_key_depends_on_identity_and_argument_shapes():
    problem = _problem()
    a, b = problem.lmis[0].fn, problem.lmis[1].fn
    x2, x3 = (np.ones(2),), (np.ones(3),)
    keys = {exported.key(a, x2), exported.key(b, x2), exported.key(a, x3),
            exported.key(a, (np.ones(2, np.int64),))}
    assert None not in keys and len(keys) == 4
    assert exported.key(a, x2) == exported.key(a, (np.full(2, 5.0),))  # values are not keyed


def test_an_unwritable_store_leaves_the_call_jitted(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the store's folder would be")
    monkeypatch.setattr(exported, "store", lambda: blocker / exported.SUBDIR)
    jitted = jax.jit(lambda x: x - 1.0)
    np.testing.assert_allclose(exported.stored_call(jitted, (np.ones(2),), _problem().lmis[0].fn), 0.0)
    assert blocker.read_text().startswith("a file")


def test_the_networks_bounds_are_the_same_through_the_store(store, monkeypatch):
    """The pre-activation bounds, sectors and (generalized saturation) output lines behind the
    LMIs are stored exports too; read back without tracing, they give the same settings."""
    import jaxverify.certificates.problem as problem_module
    import jaxverify.certificates.saturation as saturation_module

    net = network_from_weights([np.asarray(w) for w in lqr_weights()], u_max=0.7)
    facts = ("rho", "sigma", "u_bound", "output_bound", "preactivation_intervals", "output_lines")

    def settings():
        built = build_event_triggered(pendulum(with_sector=True), net, saturation="generalized",
                                      **ETC)
        return {k: built.settings[k] for k in facts}

    with mock.patch.object(exported, "store", lambda: None):
        plain = settings()
    assert not store.exists()
    first = settings()
    assert len(sorted(store.glob("*.bin"))) == 2  # the sectors and the output lines
    exported._read.cache_clear()
    problem_module._jitted.cache_clear()
    monkeypatch.setattr(problem_module, "network_sectors", _boom)
    monkeypatch.setattr(saturation_module, "output_linear_bounds_jit", _boom)
    second = settings()
    expected = jax.tree.leaves(plain)
    assert len(expected) > 40  # every number of every layer
    for got in (first, second):
        assert jax.tree.structure(got) == jax.tree.structure(plain)
        np.testing.assert_allclose(jax.tree.leaves(got), expected, rtol=1e-14, atol=0)
