"""Small stabilising networks for the certificate tests (fast solves: a few neurons), from
:func:`tests.helpers.lqr_weights`."""

import jax
import pytest

from jaxverify import network_from_weights
from tests.helpers import lqr_weights


@pytest.fixture
def lqr_net():
    with jax.enable_x64(True):
        yield network_from_weights(lqr_weights(), u_max=None)


@pytest.fixture
def lqr_net_sat():
    with jax.enable_x64(True):
        yield network_from_weights(lqr_weights(), u_max=0.7)
