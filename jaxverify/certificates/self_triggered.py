"""The self-triggered certificate: Theorem 2's SDP, (ma2) with the objective (roa2).

The LMIs are those of :mod:`jaxverify.certificates.theorem2`; this module assembles them with
the local-validity LMIs (:mod:`jaxverify.certificates.validity`) and solves.

Decision variables (:func:`~jaxverify.certificates.theorem2.decision_shapes`): ``P`` (P-bar, z x z, > 0),
``T1, T2`` (T-bar_i, n x n, > 0), ``R`` (R-bar, 4n x 4n), ``N1, N2`` (N-bar_i, n~ x 2n),
``gamma`` (a,) >= 0, ``Xi1, Xi2`` (Xi-check_i, n x n, > 0), ``lam`` (one per IQC block) >= 0,
the IQC multiplier being ``blockdiag(lam_b M_b)``, and ``lam1, lam2`` (lambda-bar_i) > 0.

Which s. The proof needs (97) for every ``k`` of every interval, i.e. for ``tau = k - k_q`` in
``[0, s_k - 1]`` and ``tau' = k_{q+1} - k = s_k - tau``, ``s_k`` in ``[1, s_bar]``. (99) bounds
``tau, tau' <= s_bar`` (Young's inequality with lambda-bar_i for the Sym(R-bar) terms), so
(ma2) is imposed once, at ``s = s_bar``. (ma2) is affine in s, and by the Schur complement it
is ``G0 + s K`` with ``K >= 0`` whenever ``T-bar_i, lambda-bar_i > 0``; so (ma2) at ``s_bar``
implies (ma2) at every ``s`` in ``(0, s_bar]``: imposing it also at ``s = 1`` adds nothing.
Both profiles impose it at ``s_bar`` only.

Differences from the paper, sound profile (the default; ``profile="paper"`` reproduces the
printed Theorem 2, which is also what the paper's code does, except that its code has
``+eth_2`` in the block matrix, which cannot hold with T-bar_i > 0; the printed ``-eth_2`` is
used in both profiles). The tests check each point on simulated trajectories:

* ``R-bar_12`` needs ``- L-bar_4`` (Delta W-bar_1 of (91)); see :mod:`jaxverify.certificates.theorem2`.
* ``R-bar_9``, ``R-bar_10`` need the factor 2 of the discrete Wirtinger inequality ((92), (93)).
* the sign of ``R-bar_11^T Xi~ R-bar_11`` (= S(x(k_q), s_k) on zeta-bar, (st3)) in G~ and in
  G-bar of (97): printed ``-``; (sts1) makes ``S >= 0``, and from ``Delta V-bar + ... - S < 0``
  (96) nothing follows about ``Delta V-bar + ...``, the proof's "then S < 0 holds" contradicts
  the trigger. With ``+ S`` (as Theorem 1 adds ``+ Q``, its beta) ``S >= 0`` gives
  ``Delta V-bar + Delta W-bar + r^T M r < -QC - S <= 0``, which is what (j2) needs. With the
  printed sign a large Xi-check_1 makes (ma2) hold for any loop: the paper profile certifies
  the open-loop (unstable) pendulum when every rho is 0 (negative control in the tests).
* the fallback of the trigger: when no ``s`` in ``[1, s_bar]`` has ``S >= 0`` (the max in
  (sts1) is over an empty set), :func:`jaxverify.simulate.rollout` transmits at the next step,
  where S may be negative. The sound profile adds ``ma2_fallback``, (97) at ``s_k = 1``
  (``tau = 0, tau' = 1``) without the S term, so that those intervals are covered too.
* (92), (93), (99) print ``N-bar_i^T T-bar_i^{-1} N-bar_i``; with N-bar_i of size n~ x 2n this
  type-checks only as ``N-bar_i T-bar_i^{-1} N-bar_i^T``, which is also what eth_1 eth_2^-1
  eth_1^T gives. ``G-bar_1^T T-bar_i G-bar_1`` is printed with the calligraphic
  ``Diag(T, 3T)`` in amalg-bar and (99); only ``T-bar_i`` fits. Both profiles.

The trigger the SDP returns. Nothing in (roa2) rewards long intervals, and the sound (ma2)
gains from ``S`` being negative, so the trace objective drives Xi-check_1 to its lower bound and
Xi-check_2 up: ``S < 0`` for every s, i.e. transmission at every step (through the fallback).
``xi_ratio`` (:func:`certify_self_triggered`) adds ``Xi-check_1 >= xi_ratio Xi-check_2``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxverify.certificates.problem import (
    Problem, base_settings, check_common, check_real, check_vartheta, claim_of, default_options,
    setup, xi_ratio_lmis,
)
from jaxverify.certificates.objectives import solve_problem
from jaxverify.certificates.theorem2 import (
    Ma2,
    Theorem2Structure,
    check_lmi_settings,
    decision_shapes,
    theorem2_blocks,
)
from jaxverify.certificates.validity import GAP_INTERSAMPLE, validity_lmis
from jaxverify.errors import SettingError
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.variables import spec_from_shapes

__all__ = ["build_self_triggered", "certify_self_triggered"]


_PAPER_REASONS = (
    ("paper profile: R-bar_12 as printed (without - L-bar_4), so Delta W-bar_1 in (91) is not "
     "the increment of the looped function W-bar_1"),
    ("paper profile: R-bar_9, R-bar_10 as printed (the summation inequalities (92), (93) need "
     "the factor 2)"),
    ("paper profile: S(x(k_q), s_k) enters G~ with the printed sign (- R-bar_11^T Xi~ R-bar_11); "
     "since the trigger (sts1) makes S >= 0, (96) then does not give the decrease (j2)"),
    ("paper profile: no LMI covers the trigger's fallback (no s in [1, s_max] with S >= 0, "
     "transmission at the next step)"),
)


def build_self_triggered(
    loop, net, *, delta_rho, delta_sigma=None, eps1=0.8, eps2=0.6, s_max=10, profile="sound",
    objective="trace", options=None, saturation="model", sectors=None, weights_path=None,
    bounds=None,
    xi_ratio=None,
):
    """Assembles Theorem 2's SDP as a :class:`~jaxverify.certificates.problem.Problem`.

    Constraints: ``ma2`` at ``s = s_max`` (strict ``< 0``; it covers every ``s_k`` in
    ``[1, s_max]``, see the module docstring), ``ma2_fallback`` (sound profile, strict),
    ``region_j`` with ``p_bar_j = delta_rho``, ``range`` and (sound profile) ``range[step=i]``,
    ``i < s_max``: the input is held up to ``s_max`` steps and V-bar is bounded at the
    transmission instants only (:mod:`jaxverify.certificates.problem`). Arguments: see
    :func:`certify_self_triggered`.
    """
    options = default_options(options)
    dr, ds = check_common(delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                              objective=objective, saturation=saturation, options=options,
                              scheme="self_triggered")
    s_bar = check_vartheta("s_max", s_max)
    e1 = check_real("eps1", eps1, lo=0.0, hi=1.0)
    e2 = check_real("eps2", eps2, lo=0.0, hi=1.0)
    su = setup(loop, net, Theorem2Structure, delta_rho=dr, delta_sigma=ds, profile=profile,
                   saturation=saturation, sectors=sectors, bounds=bounds)
    model, weights, rho, sigma, iqc_info = su.model, su.weights, su.rho, su.sigma, su.iqc_info
    struct = su.struct
    check_lmi_settings(rho, sigma, e1, e2, eps_tag="(st2)", interval=s_bar,
                       interval_name="s (s_bar of (ma2))")
    reasons = list(su.reasons)
    keys = ("ma2", "ma2_fallback") if profile == "sound" else ("ma2",)
    consts = {k: jnp.asarray(v, jnp.float64)  # decision-free: computed once, not per LMI call
              for k, v in theorem2_blocks(struct, loop, weights, profile).items()}
    args = (loop, weights, jnp.asarray(rho), jnp.asarray(sigma), e1, e2, float(s_bar), consts)
    lmis = [LMI(f"{key}[s={s_bar}]", Ma2(struct, profile, key), True, "<=0", args)
            for key in keys]
    lmis += xi_ratio_lmis(xi_ratio)
    if profile == "paper":
        reasons.extend(_PAPER_REASONS)
    steps = s_bar if profile == "sound" else 1
    try:
        valid, valid_reasons, valid_info = validity_lmis(struct, loop, model, steps=steps)
    except SettingError as exc:
        raise SettingError(f"s_max = {s_bar} too large for the intersample range LMIs: "
                           f"{exc}".replace("vartheta_max", "s_max")) from None
    if profile == "paper" and s_bar > 1:
        reasons.append(GAP_INTERSAMPLE)
    reasons.extend(valid_reasons)
    settings = base_settings(loop, net, model, scheme="self_triggered", profile=profile,
                                 delta_rho=dr, delta_sigma=ds, objective=objective,
                                 options=options, weights_path=weights_path, iqc_info=iqc_info)
    settings.update(
        s_max=s_bar, s_imposed=[s_bar], eps1=e1, eps2=e2, saturation_mode=saturation,
        r12="corrected" if profile == "sound" else "printed",
        r9_r10="corrected" if profile == "sound" else "printed",
        s_term_sign="+" if profile == "sound" else "-", fallback_lmi=profile == "sound",
        ntilde=struct.ntilde, ma2_size=struct.size, xi_ratio=xi_ratio, **valid_info)
    spec = spec_from_shapes(decision_shapes(struct))
    return Problem("self_triggered", profile, spec, tuple(lmis + valid), int(loop.n), settings,
                   tuple(reasons), claim_of("self_triggered", settings, tuple(reasons)))


def certify_self_triggered(
    loop, net, *, delta_rho, delta_sigma=None, eps1=0.8, eps2=0.6, s_max=10, profile="sound",
    objective="trace", options=None, saturation="model", sectors=None, weights_path=None,
    bounds=None,
    xi_ratio=None,
):
    """Theorem 2: an ellipsoidal inner approximation of the RoA and the trigger matrices
    Xi-check_1, Xi-check_2 of the self-triggered scheme (s1), (st3), (sts1).

    Solves (ma2) with the objective (roa2) (``"trace"``: min trace P-bar_1, as the paper's
    code; ``"logdet"``: majorization-minimization, :mod:`jaxverify.certificates.objectives`), in
    float64. The certified set is ``{x : x^T P-bar_1 x <= 1}`` (with ``xi(0) = 0``); the
    trigger to run with it is ``SelfTrigger(eps1, eps2, s_max, Xi1, Xi2)`` with the returned
    ``variables["Xi1"], variables["Xi2"]``.

    Args:
        loop: the augmented loop (aug); sound: ``pendulum(profile="sound")`` (the off-by-one
            filter with the slope bound), paper: ``pendulum(profile="paper")``. The filter's
            validity is checked and recorded either way.
        net: bias-free network; ``net.u_max`` is the applied input saturation.
        delta_rho: first-layer pre-activation box ``p_1 in [-delta_rho, delta_rho]``.
        delta_sigma: upper sector; sound: None (computed) or at least the computed bound (else
            :class:`~jaxverify.errors.UnsoundSettingError`); paper: used as given (default 1).
        eps1, eps2: eps-check_1, eps-check_2 of (st2), in [0, 1].
        s_max: s_bar, the largest inter-transmission interval (integer >= 1).
        profile: ``"sound"`` (default) or ``"paper"`` (the printed Theorem 2; every departure
            from a proof is listed in ``unsound_reasons``).
        objective: ``"trace"`` or ``"logdet"``.
        options: :class:`~jaxverify.sdp.solve.SolverOptions`.
        saturation: ``"model"`` (sound profile: ``sat`` as one more sector-bounded layer) or
            ``"ignore"`` (listed as a reason).
        sectors: ``(rho, sigma)`` overriding the computed sectors (tests, negative controls).
        bounds: ``"ibp"``, ``"crown"`` or None, as for
            :func:`~jaxverify.certificates.event_triggered.certify_event_triggered`.
        weights_path: recorded in ``settings["weights"]``.
        xi_ratio: if set, also impose ``Xi-check_1 >= xi_ratio Xi-check_2``
            (:func:`~jaxverify.certificates.problem.xi_ratio_lmis`). Without it the sound
            (ma2) gains from a large Xi-check_2 and a small Xi-check_1 (``+ S``), and the
            solver returns a trigger for which ``S(x(k_q), s) < 0`` for every s: transmission
            at every step (the fallback). ``xi_ratio = 1`` restores long intervals.

    Returns:
        A :class:`~jaxverify.certificates.result.Certificate` with ``scheme="self_triggered"``;
        infeasibility and solver failures are statuses.

    Raises:
        SettingError, UnsoundSettingError, SolverError, ShapeError: on bad settings.
    """
    options = default_options(options)
    with jax.enable_x64(True):
        problem = build_self_triggered(
            loop, net, delta_rho=delta_rho, delta_sigma=delta_sigma, eps1=eps1, eps2=eps2,
            s_max=s_max, profile=profile, objective=objective, options=options,
            saturation=saturation, sectors=sectors,
            bounds=bounds, weights_path=weights_path, xi_ratio=xi_ratio)
        return solve_problem(problem, objective, options)
