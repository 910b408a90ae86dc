"""Theorem 2: the LMIs (ma2) of the self-triggered neural-feedback loop, objective (roa2).

Each LMI is a JAX function of a dict ``d`` of decision variables, affine in ``d`` for fixed
``s, rho, sigma, eps1, eps2`` (DESIGN.md, "one JAX definition of each LMI"); the SDP compiler,
the a-posteriori check and a training penalty all evaluate the same functions.

Decision variables (:func:`decision_shapes`, :func:`variable_spec`): ``P`` (P-bar, z x z, > 0),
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

* ``R-bar_12`` needs ``- L-bar_4`` (Delta W-bar_1 of (91)); see :mod:`._theorem2_blocks`.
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

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import is_concrete
from jaxverify.certificates import _assemble as asm
from jaxverify.certificates import event_triggered as _et
from jaxverify.certificates._sdp import (
    LMI,
    SolverOptions,
    VariableSpec,
    full,
    nonneg_scalar,
    nonneg_vector,
    symmetric,
)
from jaxverify.certificates._theorem1_blocks import iqc_multiplier, m_dnn
from jaxverify.certificates._theorem2_blocks import (
    PROFILES,
    ZETA_BAR_BLOCKS,
    Theorem2Structure,
    check_profile,
    s_matrix,
    theorem2_blocks,
    xi_tilde,
)
from jaxverify.certificates.roa import solve_problem
from jaxverify.errors import SettingError, ShapeError

__all__ = [
    "LMI_SENSE", "PROFILES", "ZETA_BAR_BLOCKS", "Theorem2Structure", "build_self_triggered",
    "certify_self_triggered", "decision_shapes", "lmi_sense", "range_lmi", "region_lmis",
    "s_matrix", "theorem2_blocks", "theorem2_lmis", "theorem2_parts", "variable_spec", "xi_tilde",
]

LMI_SENSE = {"ma2": "< 0", "region": ">= 0", "range": ">= 0", "xi_ratio": ">= 0"}
"""The sense of each LMI, by name prefix (``ma2``, ``ma2_fallback``: strict)."""


def lmi_sense(name: str) -> str:
    """``"< 0"`` or ``">= 0"`` for an LMI name returned by this module."""
    for prefix, sense in LMI_SENSE.items():
        if name.startswith(prefix):
            return sense
    raise SettingError(f"expected an LMI name starting with one of {tuple(LMI_SENSE)}, got {name!r}")


def decision_shapes(struct: Theorem2Structure) -> dict:
    """``name -> (shape, kind)``; kind is ``"pd"`` (symmetric, > 0), ``"full"``, ``"nonneg"``
    (>= 0) or ``"pos"`` (scalar > 0)."""
    s = struct
    return {
        "P": ((s.z, s.z), "pd"), "T1": ((s.n, s.n), "pd"), "T2": ((s.n, s.n), "pd"),
        "R": ((4 * s.n, 4 * s.n), "full"), "N1": ((s.ntilde, 2 * s.n), "full"),
        "N2": ((s.ntilde, 2 * s.n), "full"), "gamma": ((s.a,), "nonneg"),
        "Xi1": ((s.n, s.n), "pd"), "Xi2": ((s.n, s.n), "pd"), "lam": ((len(s.blocks),), "nonneg"),
        "lam1": ((), "pos"), "lam2": ((), "pos"),
    }


def variable_spec(struct: Theorem2Structure) -> VariableSpec:
    """The :class:`~jaxverify.certificates._sdp.VariableSpec` of (roa2)'s decision variables."""
    out = []
    for name, (shape, kind) in decision_shapes(struct).items():
        if kind == "pd":
            out.append(symmetric(name, shape[0], psd="strict"))
        elif kind == "full":
            out.append(full(name, *shape))
        elif kind == "nonneg":
            out.append(nonneg_vector(name, shape[0]))
        else:
            out.append(nonneg_scalar(name, strict=True))
    return VariableSpec(tuple(out))


def _variables(d, struct, names) -> dict:
    shapes = decision_shapes(struct)
    out = {}
    for name in names:
        if name not in d:
            raise ShapeError(f"expected decision variable {name!r} of shape {shapes[name][0]}, got none")
        value = jnp.asarray(d[name])
        if name == "lam":
            value = jnp.atleast_1d(value)
        if tuple(value.shape) != shapes[name][0]:
            raise ShapeError(f"expected {name} of shape {shapes[name][0]}, got {tuple(value.shape)}")
        out[name] = value
    return out


def _check_settings(rho=None, sigma=None, eps1=None, eps2=None, s=None) -> None:
    for name, eps in (("eps1", eps1), ("eps2", eps2)):
        if eps is not None and is_concrete(jnp.asarray(eps)) and not 0.0 <= float(eps) <= 1.0:
            raise SettingError(f"expected {name} in [0, 1] (st2), got {float(eps)}")
    if s is not None and is_concrete(jnp.asarray(s)) and not float(s) >= 1.0:
        raise SettingError(f"expected s (s_bar of (ma2)) >= 1, got {float(s)}")
    concrete = all(v is not None and is_concrete(jnp.asarray(v)) for v in (rho, sigma))
    if concrete and np.any(np.asarray(rho) > np.asarray(sigma)):
        raise SettingError(f"expected rho <= sigma elementwise (Lemma 1), got rho {rho}, "
                           f"sigma {sigma}")


def _sym(X):
    """The paper's ``Sym(X) = X + X^T``."""
    return X + X.T


def _diag_T(T):
    """``T-bar-calligraphic = Diag(T, 3T)``."""
    zero = jnp.zeros_like(T)
    return jnp.block([[T, zero], [zero, 3.0 * T]])


def theorem2_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, *, profile="sound",
                   blocks=None) -> dict:
    """The s-free parts of (ma2), each n~ x n~ and affine in ``d``.

    Keys: ``G`` (G-bar of (97), with ``+S`` in the sound profile, ``-S`` as printed in the
    paper profile), ``G_noS`` (G-bar without the S term), ``S`` (``R-bar_11^T Xi~ R-bar_11``),
    ``amalg1``, ``amalg2`` (amalg-bar_i of (97)), ``X`` (``G-bar_1^T (T1 + T2) G-bar_1 + lam1
    R-bar_7^T R-bar_7 + lam2 R-bar_4^T R-bar_4``, so that ``G~ = G + s_bar X``).

    (97) reads ``zeta^T (G + tau (amalg1 + N1 T1~^-1 N1^T) + tau' (amalg2 + N2 T2~^-1 N2^T))
    zeta < 0`` with ``T_i~ = Diag(T_i, 3 T_i)``.

    ``blocks``: ``theorem2_blocks(struct, loop, net_weights, profile)`` if already computed
    (e.g. as constants, which makes the jitted LMI much cheaper to compile).
    """
    check_profile(profile)
    _check_settings(rho, sigma, eps1, eps2)
    v = _variables(d, struct, ("P", "T1", "T2", "R", "N1", "N2", "gamma", "Xi1", "Xi2", "lam", "lam1", "lam2"))
    P, T1, T2, R, N1, N2 = (v[k] for k in ("P", "T1", "T2", "R", "N1", "N2"))
    b = theorem2_blocks(struct, loop, net_weights, profile) if blocks is None else blocks
    L1, G1, G2, G3, E = struct.L1, b["G1"], b["G2"], b["G3"], b["eta_next"]
    M_lam = iqc_multiplier(loop.iqc.M_Theta, struct.blocks, v["lam"])  # lam * M_Theta
    M_dnn = m_dnn(rho, sigma, v["gamma"], struct.a)  # (dnnqc)
    S = b["R11"].T @ xi_tilde(v["Xi1"], v["Xi2"], eps1, eps2) @ b["R11"]  # (st3) on zeta-bar
    G_noS = (
        E.T @ P @ E  # (A L1 + B Sigma1 Lambda1)^T P (A L1 + B Sigma1 Lambda1): V-bar(k+1)
        + G1.T @ (T2 - T1) @ G1
        + G2.T @ M_lam @ G2  # r^T (lam M_Theta) r
        + G3.T @ M_dnn @ G3  # (95)
        + _sym(b["R1"].T @ R @ b["R2"] - b["R5"].T @ R @ b["R6"] + N1 @ b["R9"] + N2 @ b["R10"])
        - L1.T @ P @ L1  # V-bar(k)
    )
    sign = 1.0 if profile == "sound" else -1.0  # printed: - R11^T Xi~ R11
    amalg1 = G1.T @ T2 @ G1 + _sym(b["R3"].T @ R @ b["R7"])  # amalg-bar_1 (coefficient tau)
    amalg2 = G1.T @ T1 @ G1 + _sym(b["R8"].T @ R @ b["R4"])  # amalg-bar_2 (coefficient tau')
    X = G1.T @ (T1 + T2) @ G1 + v["lam1"] * b["R7"].T @ b["R7"] + v["lam2"] * b["R4"].T @ b["R4"]
    return {"G": G_noS + sign * S, "G_noS": G_noS, "S": S, "amalg1": amalg1, "amalg2": amalg2, "X": X}


def theorem2_lmis(d, struct, loop, net_weights, rho, sigma, eps1, eps2, s, profile="sound",
                  fallback=None, blocks=None) -> dict:
    """The first LMI of (ma2), ``[[G~, eth_1], [*, -eth_2]] < 0``, and (sound) ``ma2_fallback``.

    ``G~ = G-bar + s X`` (:func:`theorem2_parts`; expanded, ``(s - 1) G1^T T1 G1 + (s + 1)
    G1^T T2 G1 + s lam1 R7^T R7 + s lam2 R4^T R4 + ...``), ``eth_1 = [s N1, s N2, s R3^T R,
    s R8^T R]``, ``eth_2 = Diag(s T1~, s T2~, s lam1 I_4n, s lam2 I_4n)``. By the Schur
    complement ``ma2 < 0`` is (99). ``ma2`` is ``(n~ + 12n)`` square.

    ``ma2_fallback = [[G_noS + amalg2, N2], [*, -T2~]] < 0`` ((97) at ``tau = 0``, ``tau' = 1``
    without S; ``n~ + 2n`` square) covers the intervals where the trigger transmits at the
    next step because no s has ``S >= 0``.

    Args:
        d: decision variables (see :func:`decision_shapes`).
        struct: :class:`Theorem2Structure` of ``loop`` and the network.
        loop: the augmented loop (aug); its ``iqc.M_Theta`` and ``iqc.blocks`` give the IQC.
        net_weights: ``(W_1, ..., W_{l+1})`` or a bias-free Network (an output saturation is
            passed as one more layer: ``(..., W_{l+1}, I_m)``, DESIGN.md item 5).
        rho, sigma: local sector ``Sec[rho, sigma]`` of the activations (scalar or (a,)).
        eps1, eps2: eps-check_1, eps-check_2 of (st2), in [0, 1].
        s: s_bar, the largest inter-transmission interval (>= 1); see the module docstring:
            (ma2) at ``s_bar`` covers every ``s_k`` in ``[1, s_bar]``.
        profile: ``"sound"`` or ``"paper"`` (see the module docstring).
        fallback: add ``ma2_fallback``; default True in the sound profile, False in the paper's.
        blocks: precomputed :func:`theorem2_blocks` of the same profile (optional).
    """
    _check_settings(s=s)
    fallback = (profile == "sound") if fallback is None else bool(fallback)
    b = theorem2_blocks(struct, loop, net_weights, profile) if blocks is None else blocks
    parts = theorem2_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, profile=profile,
                           blocks=b)
    v = _variables(d, struct, ("T1", "T2", "R", "N1", "N2", "lam1", "lam2"))
    n4 = jnp.eye(4 * struct.n)
    R = v["R"]
    G_tilde = parts["G"] + s * parts["X"]  # G~
    eth1 = jnp.hstack([s * v["N1"], s * v["N2"], s * b["R3"].T @ R, s * b["R8"].T @ R])  # eth_1
    diag = [s * _diag_T(v["T1"]), s * _diag_T(v["T2"]), s * v["lam1"] * n4, s * v["lam2"] * n4]
    eth2 = jax.scipy.linalg.block_diag(*diag)  # eth_2
    out = {"ma2": jnp.block([[G_tilde, eth1], [eth1.T, -eth2]])}
    if fallback:
        N2, TT2 = v["N2"], _diag_T(v["T2"])
        out["ma2_fallback"] = jnp.block([[parts["G_noS"] + parts["amalg2"], N2], [N2.T, -TT2]])
    return out


def region_lmis(d, struct: Theorem2Structure, W1, p_bar) -> dict:
    """Second LMI of (ma2) with ``p* = 0``: ``[[p_bar_j^2, [W_{1,j}, 0_{1 x psi}]], [*, P-bar]]
    >= 0`` for each first-layer neuron j (``region_1`` ..). The same as Theorem 1's, with P-bar."""
    return _et.region_lmis(d, struct.theorem1, W1, p_bar)


def range_lmi(d, struct: Theorem2Structure, C_Gamma, nu_bound) -> dict:
    """``|nu| <= nu_bound`` on the ellipsoid of P-bar (``|x_1| <= phi`` for the pendulum), as
    :func:`jaxverify.certificates.event_triggered.range_lmi`."""
    return _et.range_lmi(d, struct.theorem1, C_Gamma, nu_bound)



# ---- the certificate: assemble Theorem 2's SDP and solve it --------------------------------


@dataclasses.dataclass(frozen=True)
class _Ma2:
    """``ma2`` or ``ma2_fallback`` as a hashable LMI function of ``(v, args)``, ``args = (loop,
    weights, rho, sigma, eps1, eps2, s, blocks)``: problems of the same sizes share one
    compiled linearisation (:class:`~jaxverify.certificates._sdp.LMI`)."""

    struct: Theorem2Structure
    profile: str
    key: str

    def __call__(self, v, args):
        loop, weights, rho, sigma, eps1, eps2, s, blocks = args
        return theorem2_lmis(v, self.struct, loop, weights, rho, sigma, eps1, eps2, s,
                             self.profile, blocks=blocks)[self.key]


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
    xi_ratio=None,
):
    """Assembles Theorem 2's SDP as a :class:`~jaxverify.certificates._assemble.Problem`.

    Constraints: ``ma2`` at ``s = s_max`` (strict ``< 0``; it covers every ``s_k`` in
    ``[1, s_max]``, see the module docstring), ``ma2_fallback`` (sound profile, strict),
    ``region_j`` with ``p_bar_j = delta_rho``, ``range`` and (sound profile) ``range[step=i]``,
    ``i < s_max``: the input is held up to ``s_max`` steps and V-bar is bounded at the
    transmission instants only (:mod:`jaxverify.certificates._assemble`). Arguments: see
    :func:`certify_self_triggered`.
    """
    options = SolverOptions() if options is None else options
    dr, ds = asm.check_common(delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                              objective=objective, saturation=saturation, options=options)
    s_bar = asm.check_vartheta("s_max", s_max)
    e1 = asm.check_real("eps1", eps1, lo=0.0, hi=1.0)
    e2 = asm.check_real("eps2", eps2, lo=0.0, hi=1.0)
    su = asm.setup(loop, net, delta_rho=dr, delta_sigma=ds, profile=profile,
                   saturation=saturation, sectors=sectors)
    model, weights, rho, sigma, iqc_info = su.model, su.weights, su.rho, su.sigma, su.iqc_info
    struct = Theorem2Structure.from_loop(loop, weights)
    _check_settings(rho, sigma, e1, e2, s_bar)
    reasons = list(su.reasons)
    keys = ("ma2", "ma2_fallback") if profile == "sound" else ("ma2",)
    consts = {k: np.asarray(v, np.float64)  # decision-free: constants of the compiled LMIs
              for k, v in theorem2_blocks(struct, loop, weights, profile).items()}
    args = (loop, weights, jnp.asarray(rho), jnp.asarray(sigma), e1, e2, float(s_bar), consts)
    lmis = [LMI(f"{key}[s={s_bar}]", _Ma2(struct, profile, key), True, "<=0", args)
            for key in keys]
    lmis += asm.xi_ratio_lmis(xi_ratio)
    if profile == "paper":
        reasons.extend(_PAPER_REASONS)
    steps = s_bar if profile == "sound" else 1
    try:
        valid, valid_reasons, valid_info = asm.validity_lmis(struct.theorem1, loop, model,
                                                             steps=steps)
    except SettingError as exc:
        raise SettingError(f"s_max = {s_bar} too large for the intersample range LMIs: "
                           f"{exc}".replace("vartheta_max", "s_max")) from None
    if profile == "paper" and s_bar > 1:
        reasons.append(asm.GAP_INTERSAMPLE)
    reasons.extend(valid_reasons)
    settings = asm.base_settings(loop, net, model, scheme="self_triggered", profile=profile,
                                 delta_rho=dr, delta_sigma=ds, objective=objective,
                                 options=options, weights_path=weights_path, iqc_info=iqc_info)
    settings.update(
        s_max=s_bar, s_imposed=[s_bar], eps1=e1, eps2=e2, saturation_mode=saturation,
        r12="corrected" if profile == "sound" else "printed",
        r9_r10="corrected" if profile == "sound" else "printed",
        s_term_sign="+" if profile == "sound" else "-", fallback_lmi=profile == "sound",
        ntilde=struct.ntilde, ma2_size=struct.size, xi_ratio=xi_ratio, **valid_info)
    return asm.Problem("self_triggered", profile, variable_spec(struct), tuple(lmis + valid),
                       int(loop.n), settings, tuple(reasons))


def certify_self_triggered(
    loop, net, *, delta_rho, delta_sigma=None, eps1=0.8, eps2=0.6, s_max=10, profile="sound",
    objective="trace", options=None, saturation="model", sectors=None, weights_path=None,
    xi_ratio=None,
):
    """Theorem 2: an ellipsoidal inner approximation of the RoA and the trigger matrices
    Xi-check_1, Xi-check_2 of the self-triggered scheme (s1), (st3), (sts1).

    Solves (ma2) with the objective (roa2) (``"trace"``: min trace P-bar_1, as the paper's
    code; ``"logdet"``: majorization-minimization, :mod:`jaxverify.certificates.roa`), in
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
        options: :class:`~jaxverify.certificates._sdp.SolverOptions`.
        saturation: ``"model"`` (sound profile: ``sat`` as one more sector-bounded layer) or
            ``"ignore"`` (listed as a reason).
        sectors: ``(rho, sigma)`` overriding the computed sectors (tests, negative controls).
        weights_path: recorded in ``settings["weights"]``.
        xi_ratio: if set, also impose ``Xi-check_1 >= xi_ratio Xi-check_2``
            (:func:`~jaxverify.certificates._assemble.xi_ratio_lmis`). Without it the sound
            (ma2) gains from a large Xi-check_2 and a small Xi-check_1 (``+ S``), and the
            solver returns a trigger for which ``S(x(k_q), s) < 0`` for every s: transmission
            at every step (the fallback). ``xi_ratio = 1`` restores long intervals.

    Returns:
        A :class:`~jaxverify.certificates._result.Certificate` with ``scheme="self_triggered"``;
        infeasibility and solver failures are statuses.

    Raises:
        SettingError, UnsoundSettingError, SolverError, ShapeError: on bad settings.
    """
    options = SolverOptions() if options is None else options
    with jax.enable_x64(True):
        problem = build_self_triggered(
            loop, net, delta_rho=delta_rho, delta_sigma=delta_sigma, eps1=eps1, eps2=eps2,
            s_max=s_max, profile=profile, objective=objective, options=options,
            saturation=saturation, sectors=sectors, weights_path=weights_path, xi_ratio=xi_ratio)
        return solve_problem(problem, objective, options)
