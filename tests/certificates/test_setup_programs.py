"""Building a certificate problem for concrete weights runs the network's bounds as one jitted
program and the rest in NumPy: an eager jnp operation compiles a program of its own in a new
process (10-15 ms each; 30 of them were a tenth of a one-shot ``jaxverify certify``)."""

import logging

import jax
import numpy as np
import pytest

from jaxverify import network_from_weights, pendulum
from jaxverify.certificates import build_event_triggered
from jaxverify.sdp import exported

ETC = dict(delta_rho=0.3, vartheta_min=1, vartheta_max=3, eps1=0.003, eps2=0.002)


@pytest.mark.parametrize("saturation, programs", [("model", 1), ("generalized", 2)])
def test_a_new_networks_problem_compiles_only_its_bound_programs(caplog, monkeypatch,
                                                                saturation, programs):
    monkeypatch.setattr(exported, "store", lambda: None)  # as the library runs (no CLI cache)
    rng = np.random.default_rng(11)
    widths = (7, 5) if saturation == "model" else (6, 9)  # shapes no other test compiles
    shapes = [(widths[0], 2), (widths[1], widths[0]), (1, widths[1])]
    net = network_from_weights([0.3 * rng.standard_normal(s) for s in shapes], u_max=0.7)
    with jax.enable_x64(True):
        loop = pendulum(with_sector=True, phi=0.7 + 0.01 * programs)  # a loop of its own too
        with caplog.at_level(logging.WARNING), jax.log_compiles(True):
            problem = build_event_triggered(loop, net, saturation=saturation, **ETC)
    compiled = [r.getMessage().split()[1] for r in caplog.records
                if r.getMessage().startswith("Compiling ")]
    assert len(compiled) == programs, compiled
    assert problem.settings["rho"] is not None  # concrete: the facts are recorded
