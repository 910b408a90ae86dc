"""The time-triggered baseline (Yin, Seiler and Arcak 2022): the state is sent at every step.

With ``u(k) = pi(x(k))`` at every ``k``, ``V(eta) = eta^T P eta`` must decrease along the loop
with the IQC and the network's quadratic constraint (dnnqc) as multipliers:
:func:`~jaxverify.certificates.event_triggered.time_triggered_lmi` ``< 0``, plus the
local-validity LMIs (``region_j``, ``range``). Since every step is a sampling instant, ``V``
is bounded at every step and the range LMI covers every step (no intersample gap).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxverify.certificates import _assemble as asm
from jaxverify.certificates._result import Certificate
from jaxverify.certificates._sdp import LMI, SolverOptions
from jaxverify.certificates.event_triggered import Theorem1Structure, time_triggered_lmi
from jaxverify.certificates.roa import solve_problem

__all__ = ["build_time_triggered", "certify_time_triggered"]


@dataclasses.dataclass(frozen=True)
class _TimeTriggered:
    """The baseline LMI as a hashable function of ``(v, (loop, weights, rho, sigma))``."""

    struct: Theorem1Structure

    def __call__(self, v, args):
        loop, weights, rho, sigma = args
        return time_triggered_lmi(v, self.struct, loop, weights, rho, sigma)["time_triggered"]


def build_time_triggered(
    loop, net, *, delta_rho, delta_sigma=None, profile="sound", objective="trace",
    options: SolverOptions | None = None, saturation="model", sectors=None, weights_path=None,
) -> asm.Problem:
    """Assembles the baseline SDP (arguments: :func:`certify_time_triggered`)."""
    options = asm.default_options(options)
    dr, ds = asm.check_common(delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                              objective=objective, saturation=saturation, options=options)
    su = asm.setup(loop, net, delta_rho=dr, delta_sigma=ds, profile=profile,
                   saturation=saturation, sectors=sectors)
    struct = su.struct

    valid, valid_reasons, valid_info = asm.validity_lmis(struct, loop, su.model, steps=1)
    reasons = su.reasons + valid_reasons
    settings = asm.base_settings(loop, net, su.model, scheme="time_triggered", profile=profile,
                                 delta_rho=dr, delta_sigma=ds, objective=objective,
                                 options=options, weights_path=weights_path,
                                 iqc_info=su.iqc_info)
    settings.update(vartheta_min=1, vartheta_max=1, saturation_mode=saturation, **valid_info)
    lmis = (LMI("time_triggered", _TimeTriggered(struct), True, "<=0",
                (loop, su.weights, jnp.asarray(su.rho), jnp.asarray(su.sigma))), *valid)
    return asm.Problem("time_triggered", profile, asm.variable_spec(struct, "time_triggered"),
                       lmis, int(loop.n), settings, tuple(reasons))


def certify_time_triggered(
    loop, net, *, delta_rho, delta_sigma=None, profile="sound", objective="trace",
    options: SolverOptions | None = None, saturation="model", sectors=None, weights_path=None,
) -> Certificate:
    """Baseline certificate: periodic sampling at every step (``vartheta = 1``, no trigger).

    Args:
        loop, net, delta_rho, delta_sigma, profile, objective, options, saturation, sectors,
            weights_path: as for
            :func:`~jaxverify.certificates.event_triggered.certify_event_triggered`. In the
            paper profile the sectors and IBP follow the paper (listed in ``unsound_reasons``).

    Returns:
        A :class:`~jaxverify.certificates._result.Certificate` with ``scheme="time_triggered"``
        and variables ``P, gamma, lam``.
    """
    options = asm.default_options(options)
    with jax.enable_x64(True):
        problem = build_time_triggered(
            loop, net, delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
            objective=objective, options=options, saturation=saturation, sectors=sectors,
            weights_path=weights_path)
        return solve_problem(problem, objective, options)
