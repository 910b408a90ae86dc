"""``as_array``: the same array as ``jnp.asarray`` (values, dtype, x64 or not), concrete data by
``device_put``, JAX arrays and tracers passed through."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from jaxverify._pytree import as_array

_DATA = st.one_of(
    st.floats(-1e6, 1e6), st.integers(-1000, 1000),
    st.lists(st.floats(-1e6, 1e6), min_size=0, max_size=5),
    st.lists(st.lists(st.integers(-9, 9), min_size=2, max_size=2), min_size=1, max_size=3),
)


@settings(max_examples=40, deadline=None)
@given(data=_DATA, x64=st.booleans(), numpy=st.booleans())
def test_as_array_is_jnp_asarray(data, x64, numpy):
    x = np.asarray(data) if numpy else data
    with jax.enable_x64(x64):
        got, want = as_array(x), jnp.asarray(x)
        assert isinstance(got, jax.Array)
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.mark.parametrize("x64", [False, True])
def test_as_array_passes_arrays_and_tracers(x64):
    with jax.enable_x64(x64):
        a = jnp.arange(3.0)
        assert as_array(a) is a or np.array_equal(as_array(a), a)

        @jax.jit
        def f(t):
            return as_array(t) * 2.0 + as_array([t[1], 1.0])[0]  # a list holding a tracer

        np.testing.assert_allclose(np.asarray(f(a)), 2.0 * np.arange(3.0) + 1.0)
        with pytest.raises(TypeError):
            as_array(object())  # not numeric data: jnp.asarray's own error
