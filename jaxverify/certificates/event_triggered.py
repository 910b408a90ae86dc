"""The event-triggered certificate: Theorem 1's SDP, (ma1) with the objective (roa1).

:func:`build_event_triggered` assembles the :class:`~jaxverify.certificates.problem.Problem`:
(ma1) (:mod:`jaxverify.certificates.theorem1`) at both ends of the sampling-interval range, the
local-validity LMIs (:mod:`jaxverify.certificates.validity`), including the intersample range
LMIs that close the gap between the proof (V bounded at sampling instants only) and the IQC
(needs ``|x1| <= phi`` at every step), and optionally ``xi_ratio``;
:func:`certify_event_triggered` solves it (:mod:`jaxverify.certificates.objectives`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.problem import (
    Problem, base_settings, check_common, check_real, check_vartheta, claim_of, default_options,
    setup, xi_ratio_lmis,
)
from jaxverify.certificates.objectives import LOGDET_MAX_ITER, solve_problem
from jaxverify.certificates.saturation import (
    B0_START, B0_STARTS, ROUNDS as SAT_ROUNDS, check_rounds, generalized_sector_lmis, next_b0,
    solve_rounds, summed_timings,
)
from jaxverify.certificates.theorem1 import Ma1, Theorem1Structure, decision_shapes
from jaxverify.certificates.validity import GAP_INTERSAMPLE, validity_lmis
from jaxverify.errors import SettingError
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.variables import spec_from_shapes

__all__ = ["build_event_triggered", "certify_event_triggered"]


def build_event_triggered(
    loop, net, *, delta_rho, delta_sigma=None, vartheta_min=1, vartheta_max=5, eps1, eps2,
    mu=0.05, g=500.0, profile="sound", objective="trace", options=None, saturation="model",
    sectors=None, weights_path=None,
    bounds=None, xi_ratio=None, saturation_b0=None,
):
    """Assembles Theorem 1's SDP as a :class:`~jaxverify.certificates.problem.Problem`.

    Constraints: (ma1) for ``i = 1, 2`` (strict ``< 0``) at ``vartheta_min`` and ``vartheta_max``
    (sound; (ma1) is affine in vartheta, so both ends give the whole range, DESIGN item 3) or
    at ``vartheta_max`` only (paper); ``region_j`` with ``p_bar_j = delta_rho``; ``range`` (and,
    sound profile, ``range[step=i]`` for the held steps between sampling instants, see
    :mod:`jaxverify.certificates.problem`); with ``saturation="generalized"``, (gs3) linearised
    at ``saturation_b0`` (default :data:`~jaxverify.certificates.saturation.B0_START`).
    Arguments: see :func:`certify_event_triggered`.
    """
    options = default_options(options)
    dr, ds = check_common(delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                              objective=objective, saturation=saturation, options=options)
    vt_l = check_vartheta("vartheta_min", vartheta_min)
    vt_u = check_vartheta("vartheta_max", vartheta_max)
    if vt_l > vt_u:
        raise SettingError(f"expected vartheta_min <= vartheta_max, got {vt_l} > {vt_u}")
    e1 = check_real("eps1", eps1, lo=0.0, hi=1.0)
    e2 = check_real("eps2", eps2, lo=0.0, hi=1.0)
    mu_ = check_real("mu", mu, lo=0.0)
    g_ = check_real("g", g, lo=0.0, strict_lo=True)
    if 1.0 - mu_ - 1.0 / g_ < 0:
        raise SettingError(f"expected 1 - mu - 1/g >= 0 (Theorem 1), got mu = {mu_:g}, g = {g_:g}"
                           f" (1 - mu - 1/g = {1.0 - mu_ - 1.0 / g_:.3g})")
    su = setup(loop, net, Theorem1Structure, delta_rho=dr, delta_sigma=ds, profile=profile,
                   saturation=saturation, sectors=sectors, bounds=bounds)
    struct, model, weights, rho, sigma = su.struct, su.model, su.weights, su.rho, su.sigma
    generalized = saturation == "generalized" and model.saturation == "modelled"
    struct = dataclasses.replace(struct, generalized_saturation=generalized)
    reasons = list(su.reasons)
    varthetas = (vt_l, vt_u) if profile == "sound" else (vt_u,)
    varthetas = tuple(dict.fromkeys(varthetas))
    if profile == "paper":
        if vt_l < vt_u:
            reasons.append(f"paper profile: (ma1) imposed at vartheta_max = {vt_u} only, not over "
                           f"[{vt_l}, {vt_u}] (DESIGN item 3)")
        reasons.append("paper profile: R_9, R_10 as printed (the summation inequalities (82), "
                       "(83) need the factor 2)")
    lmis = [LMI(f"ma1_i{i}[vartheta={vt:g}]", Ma1(struct, profile, i), True, "<=0",
                (loop, weights, jnp.asarray(rho), jnp.asarray(sigma), e1, e2, float(vt)))
            for vt in varthetas for i in (1, 2)]
    lmis += xi_ratio_lmis(xi_ratio)
    gs_info = {}
    if generalized:
        gs, gs_info = generalized_sector_lmis(
            struct, net, model, B0_START if saturation_b0 is None else saturation_b0)
        lmis += gs
    steps = vt_u if profile == "sound" else 1
    valid, valid_reasons, valid_info = validity_lmis(struct, loop, model, steps=steps)
    if profile == "paper" and vt_u > 1:
        reasons.append(GAP_INTERSAMPLE)
    reasons.extend(valid_reasons)
    settings = base_settings(loop, net, model, scheme="event_triggered", profile=profile,
                                 delta_rho=dr, delta_sigma=ds, objective=objective,
                                 options=options, weights_path=weights_path, iqc_info=su.iqc_info)
    # alpha_update: the trigger rule the proof covers; alpha >= 0 (Remark 1) needs the
    # post-reset beta in (as3) (DESIGN item 8)
    settings.update(vartheta_min=vt_l, vartheta_max=vt_u, varthetas_imposed=list(varthetas),
                    eps1=e1, eps2=e2, mu=mu_, g=g_,
                    saturation_mode="model" if saturation == "generalized" and not generalized
                    else saturation,  # generalized without a u_max: nothing to saturate
                    r9_r10="corrected" if profile == "sound" else "printed", xi_ratio=xi_ratio,
                    alpha_update="reset", **valid_info, **gs_info)
    spec = spec_from_shapes(decision_shapes(struct))
    return Problem("event_triggered", profile, spec, tuple(lmis + valid), int(loop.n), settings,
                   tuple(reasons), claim_of("event_triggered", settings, tuple(reasons)))


def certify_event_triggered(
    loop, net, *, delta_rho, delta_sigma=None, vartheta_min=1, vartheta_max=5, eps1, eps2,
    mu=0.05, g=500.0, profile="sound", objective="trace", options=None, saturation="model",
    sectors=None, weights_path=None,
    bounds=None, xi_ratio=None, saturation_b0=None, saturation_rounds=SAT_ROUNDS,
):
    """Theorem 1: an ellipsoidal inner approximation of the RoA and the trigger matrices Xi_1, Xi_2.

    Solves (ma1) with the objective (roa1) (``"trace"``: min trace P_1; ``"logdet"``:
    majorization-minimization, :mod:`jaxverify.certificates.objectives`), in float64.

    Args:
        loop: the augmented loop (aug); for the sound profile use ``pendulum(profile="sound")``
            (off-by-one filter with the slope bound), for the paper's ``pendulum(profile="paper")``.
            The filter's validity is checked and recorded either way.
        net: bias-free network; ``net.u_max`` is the applied input saturation.
        delta_rho: first-layer pre-activation box ``p_1 in [-delta_rho, delta_rho]`` (Section 5).
        delta_sigma: upper sector; sound: None (computed) or at least the computed bound;
            paper: used as given for every neuron (default 1).
        vartheta_min, vartheta_max: integer sampling-interval range ``1 <= min <= max``.
        eps1, eps2: (as2) parameters in [0, 1]; mu, g: (as3)/(asl), ``1 - mu - 1/g >= 0``.
        profile: ``"sound"`` (DESIGN.md conventions 1-7) or ``"paper"`` (the paper's choices,
            each listed in ``unsound_reasons``).
        objective: ``"trace"`` or ``"logdet"``.
        options: :class:`~jaxverify.sdp.solve.SolverOptions` (default
            ``SolverOptions()``).
        saturation: ``"model"`` (sound profile: ``sat`` as one more sector-bounded layer),
            ``"generalized"`` (sound profile: the generalized sector condition,
            :mod:`jaxverify.certificates.saturation`, solved in rounds) or ``"ignore"``
            (listed as a reason).
        saturation_b0, saturation_rounds: ``"generalized"`` only: the first round's
            linearisation point (default: :data:`~jaxverify.certificates.saturation.B0_STARTS`
            in turn) and the most rounds (:func:`~jaxverify.certificates.saturation.solve_rounds`
            for ``"trace"``; for ``"logdet"`` the most values of ``b0`` that
            :func:`_generalized_logdet` visits).
        sectors: ``(rho, sigma)`` overriding the computed sectors (e.g. negative controls).
        bounds: ``"ibp"``, ``"crown"`` (sound profile) or None (``"crown"`` for the sound
            profile, ``"ibp"`` for the paper's): how the pre-activation intervals behind the
            local sectors and the output bound are computed
            (:func:`~jaxverify.certificates.problem.network_model`).
        weights_path: recorded in ``settings["weights"]``.
        xi_ratio: if set, also impose ``Xi_1 >= xi_ratio Xi_2``
            (:func:`~jaxverify.certificates.problem.xi_ratio_lmis`): without it the trace
            objective returns Xi_2 >> Xi_1 and the trigger fires at every check.

    Returns:
        A :class:`~jaxverify.certificates.result.Certificate`; infeasibility and solver failures
        are statuses. ``sound`` is True only if nothing in ``unsound_reasons`` applies.

    Raises:
        SettingError, UnsoundSettingError, SolverError, ShapeError: on bad settings.
    """
    options = default_options(options)

    def build_at(b0):
        return build_event_triggered(
            loop, net, delta_rho=delta_rho, delta_sigma=delta_sigma, vartheta_min=vartheta_min,
            vartheta_max=vartheta_max, eps1=eps1, eps2=eps2, mu=mu, g=g, profile=profile,
            objective=objective, options=options, saturation=saturation, sectors=sectors,
            bounds=bounds, weights_path=weights_path, xi_ratio=xi_ratio, saturation_b0=b0)

    def solve_at(b0):
        return solve_problem(build_at(b0), objective, options)

    with jax.enable_x64(True):
        if saturation != "generalized" or net.u_max is None:
            return solve_at(saturation_b0)
        if objective == "logdet":
            return _generalized_logdet(build_at, options, float(net.u_max), saturation_b0,
                                       saturation_rounds)
        return solve_rounds(solve_at, float(net.u_max), saturation_b0,
                            rounds=saturation_rounds)


def _generalized_logdet(build_at, options, u_max: float, b0, rounds: int):
    """``"logdet"`` with the generalized saturation: one majorization-minimization over both
    non-convex parts at once. Each step minimises ``trace(P_k^-1 P_1)`` (the tangent of ``log det``)
    subject to (gs3) linearised at the last accepted solution's ``b``
    (:func:`~jaxverify.certificates.saturation.next_b0`), for the first ``rounds - 1`` steps; the
    last solution is feasible for both tangents, so the volume never shrinks. Nesting the two
    (log det's steps inside every round) reached the same area with 24 solves where this takes 7
    (the fine-tuned paper network: 8.1136 against 8.1139). The first step (the trace) tries
    :data:`~jaxverify.certificates.saturation.B0_STARTS` in turn without ``b0``.
    ``solver["saturation_rounds"]`` lists each solve's ``b0``, status and ``log det P_1``."""
    rounds = check_rounds(rounds)
    history, certs = [], []
    for start in (B0_STARTS if b0 is None else (b0,)):
        points = [start]

        def next_problem(problem, result):
            if len(points) >= rounds:
                return problem
            points.append(next_b0(result.variables, problem.settings, u_max))
            return build_at(points[-1])

        cert = solve_problem(build_at(start), "logdet", options,
                             logdet_max_iter=max(LOGDET_MAX_ITER, rounds - 1),
                             next_problem=next_problem)
        certs.append(cert)
        steps = cert.solver["mm_history"]
        history += [{"b0": np.asarray(points[min(i, len(points) - 1)], np.float64).tolist(),
                     "status": h["status"], "objective": h.get("logdet_P1")}
                    for i, h in enumerate(steps)]
        if cert.verified:
            break
    return dataclasses.replace(cert, solver={**cert.solver, "saturation_rounds": history},
                               timings=summed_timings(certs))
