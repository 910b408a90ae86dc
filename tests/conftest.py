"""Shared fixtures. Float64 is enabled per test through ``jax.enable_x64``, never globally."""

import jax
import pytest

from jaxverify.network import find_pendulum_weights, load_weights

MISSING_WEIGHTS = (
    "the paper's weights were not found: put shared/data/pendulum_tanh_32x32 beside the "
    "repository or set JAXVERIFY_WEIGHTS to that directory"
)


@pytest.fixture(autouse=True, scope="session")
def _compilation_cache_in_tmp(tmp_path_factory):
    """CLI runs in the tests keep JAX's compilation cache in a temporary directory, not $HOME."""
    import os

    from jaxverify.cli import CACHE_ENV

    old = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(tmp_path_factory.mktemp("xla_cache"))
    yield
    if old is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = old


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture
def paper_weights_dir():
    path = find_pendulum_weights()
    if path is None:
        pytest.skip(MISSING_WEIGHTS)
    return path


@pytest.fixture
def paper_net(paper_weights_dir, x64):
    return load_weights(paper_weights_dir, u_max=0.7)
