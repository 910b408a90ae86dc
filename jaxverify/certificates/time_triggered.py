"""The time-triggered baseline (Yin, Seiler and Arcak 2022): the state is sent at every step.

With ``u(k) = pi(x(k))`` at every ``k``, ``V(eta) = eta^T P eta`` must decrease along the loop
with the IQC and the network's quadratic constraint (dnnqc) as multipliers:
:func:`time_triggered_lmi` ``< 0``, plus the
local-validity LMIs (``region_j``, ``range``). Since every step is a sampling instant, ``V``
is bounded at every step and the range LMI covers every step (no intersample gap).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.problem import (
    Problem, base_settings, check_common, claim_of, default_options, setup,
)
from jaxverify.certificates.validity import validity_lmis
from jaxverify.certificates.objectives import solve_problem
from jaxverify.certificates.result import Certificate
from jaxverify.certificates.structure import (
    LoopStructure,
    check_lmi_settings,
    dnn_term,
    iqc_multiplier,
)
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.solve import SolverOptions
from jaxverify.sdp.variables import spec_from_shapes, take

__all__ = ["build_time_triggered", "certify_time_triggered", "decision_shapes",
           "time_triggered_lmi"]


def decision_shapes(struct: LoopStructure) -> dict:
    """The baseline's decision variables ``P``, ``gamma``, ``lam`` (``name -> (shape, kind)``)."""
    s = struct
    return {"P": ((s.z, s.z), "pd"), "gamma": ((s.a,), "nonneg"),
            "lam": ((len(s.blocks),), "nonneg")}


def time_triggered_lmi(d, struct, loop, net_weights, rho, sigma) -> dict:
    """Baseline of Yin, Seiler and Arcak (2022): sampling at every step, ``u(k) = pi(x(k))``.

    With ``zeta_tt = Col(eta, m, omega)`` (size ``z + a + w``), ``eta+ = A eta + B Col(W_{l+1}
    m_l, omega)``, ``r = C eta + D Col(u, omega)``, ``p = Pi_px x + Pi_pm m``, the matrix
    ``F`` with ``zeta_tt^T F zeta_tt = V(eta+) - V(eta) + r^T (lam M_Theta) r + QC_DNN`` must be
    ``< 0``. Returns ``{"time_triggered": F}``; ``d`` holds ``P, gamma, lam``.
    """
    check_lmi_settings(rho, sigma)
    v = take(d, decision_shapes(struct), ("P", "gamma", "lam"))
    s = struct
    size = s.z + s.a + s.w
    E_eta, E_m, E_w = np.eye(s.z, size), np.eye(s.a, size, k=s.z), np.eye(s.w, size, k=s.z + s.a)
    _, Pi_um, Pi_px, Pi_pm = s.Pi(net_weights)
    A, B, C, D = (jnp.asarray(getattr(loop, k)) for k in "ABCD")
    ubar = jnp.vstack([Pi_um @ E_m, jnp.asarray(E_w, Pi_um.dtype)])  # Col(u, omega)
    eta_next = A @ E_eta + B @ ubar
    r = C @ E_eta + D @ ubar
    G3 = jnp.vstack([Pi_px @ (s.Lambda2 @ E_eta) + Pi_pm @ E_m, jnp.asarray(E_m, Pi_px.dtype)])
    M_lam = iqc_multiplier(loop.iqc.M_Theta, s.blocks, v["lam"])
    P = v["P"]
    F = (eta_next.T @ P @ eta_next - E_eta.T @ P @ E_eta + r.T @ M_lam @ r
         + dnn_term(G3, rho, sigma, v["gamma"], s.a))  # G3^T M_DNN G3
    return {"time_triggered": F}



@dataclasses.dataclass(frozen=True)
class _TimeTriggered:
    """The baseline LMI as a hashable function of ``(v, (loop, weights, rho, sigma))``."""

    struct: LoopStructure

    def __call__(self, v, args):
        loop, weights, rho, sigma = args
        return time_triggered_lmi(v, self.struct, loop, weights, rho, sigma)["time_triggered"]


def build_time_triggered(
    loop, net, *, delta_rho, delta_sigma=None, profile="sound", objective="trace",
    options: SolverOptions | None = None, saturation="model", sectors=None, weights_path=None,
    bounds=None,
) -> Problem:
    """Assembles the baseline SDP (arguments: :func:`certify_time_triggered`)."""
    options = default_options(options)
    dr, ds = check_common(delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                              objective=objective, saturation=saturation, options=options,
                              scheme="time_triggered")
    su = setup(loop, net, LoopStructure, delta_rho=dr, delta_sigma=ds, profile=profile,
                   saturation=saturation, sectors=sectors, bounds=bounds)
    struct = su.struct

    valid, valid_reasons, valid_info = validity_lmis(struct, loop, su.model, steps=1)
    reasons = su.reasons + valid_reasons
    settings = base_settings(loop, net, su.model, scheme="time_triggered", profile=profile,
                                 delta_rho=dr, delta_sigma=ds, objective=objective,
                                 options=options, weights_path=weights_path,
                                 iqc_info=su.iqc_info)
    settings.update(vartheta_min=1, vartheta_max=1, saturation_mode=saturation, **valid_info)
    lmis = (LMI("time_triggered", _TimeTriggered(struct), True, "<=0",
                (loop, su.weights, jnp.asarray(su.rho), jnp.asarray(su.sigma))), *valid)
    spec = spec_from_shapes(decision_shapes(struct))
    return Problem("time_triggered", profile, spec, lmis, int(loop.n), settings,
                   tuple(reasons), claim_of("time_triggered", settings, tuple(reasons)))


def certify_time_triggered(
    loop, net, *, delta_rho, delta_sigma=None, profile="sound", objective="trace",
    options: SolverOptions | None = None, saturation="model", sectors=None, weights_path=None,
    bounds=None,
) -> Certificate:
    """Baseline certificate: periodic sampling at every step (``vartheta = 1``, no trigger).

    Args:
        loop, net, delta_rho, delta_sigma, profile, objective, options, saturation, sectors, bounds,
            weights_path: as for
            :func:`~jaxverify.certificates.event_triggered.certify_event_triggered`. In the
            paper profile the sectors and IBP follow the paper (listed in ``unsound_reasons``).

    Returns:
        A :class:`~jaxverify.certificates.result.Certificate` with ``scheme="time_triggered"``
        and variables ``P, gamma, lam``.
    """
    options = default_options(options)
    with jax.enable_x64(True):
        problem = build_time_triggered(
            loop, net, delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
            objective=objective, options=options, saturation=saturation, sectors=sectors,
            bounds=bounds, weights_path=weights_path)
        return solve_problem(problem, objective, options)
