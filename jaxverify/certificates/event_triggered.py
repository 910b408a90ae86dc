"""Theorem 1: the LMIs (ma1) of the event-triggered neural-feedback loop, as JAX functions.

Each function maps a dict ``d`` of decision variables (JAX arrays) to LMI matrices, affine in
``d`` for fixed ``vartheta, rho, sigma, eps1, eps2`` (DESIGN.md, "one JAX definition of each
LMI"); the SDP compiler, the a-posteriori check and the training penalty all evaluate these.

Decision variables (:func:`decision_shapes`): ``P`` (z x z), ``T1, T2`` (n x n), ``R``
(4n x 4n, full), ``N1, N2`` (nbar x 2n, full), ``gamma`` (a,) >= 0, ``Xi1, Xi2`` (n x n),
``lam`` (one per IQC block) >= 0, the IQC multiplier being ``blockdiag(lam_b M_b)``.

Senses (:data:`LMI_SENSE`): ``ma1_i1, ma1_i2, time_triggered`` must be ``< 0`` (strict: the
caller adds a margin), ``region_*, range*`` and the optional ``xi_ratio`` must be ``>= 0``.

Differences from the paper (see :func:`theorem1_blocks` and the tests):

* (82), (83), (87) print ``N_i^T T_i^{-1} N_i`` next to ``Sym(N_i R_9)``; with ``R_9`` of size
  ``2n x nbar`` this only type-checks as ``N_i T_i^{-1} N_i^T``, ``N_i`` of size ``nbar x 2n``,
  which is also what the Schur complement of (ma1) gives. Both profiles use that.
* the second rows of ``R_9``, ``R_10`` need the factor 2 (``- 2 L_6``, ``- 2 L_7``) for (82),
  (83) to hold; ``profile="paper"`` keeps the printed ``- L_6``, ``- L_7``. Consequence (test
  ``test_negative_control_zero_lower_sector_is_not_certified``): with the printed R_9, R_10,
  (ma1) is feasible for the open-loop unstable pendulum (every lower sector rho = 0, so u = 0 is
  admissible), at any vartheta; with the corrected ones it is not.

The certificate (:func:`certify_event_triggered`, assembled by :func:`build_event_triggered`
with :mod:`jaxverify.certificates._assemble`) adds the local-validity LMIs, including the
intersample range LMIs that close the gap between the proof (V bounded at sampling instants
only) and the IQC (needs ``|x1| <= phi`` at every step).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import is_concrete
from jaxverify.certificates import _assemble as asm
from jaxverify.certificates._sdp import LMI
from jaxverify.certificates._validity import EllipsoidBound
from jaxverify.certificates._theorem1_blocks import (
    PROFILES,
    ZETA_BLOCKS,
    Theorem1Structure,
    check_profile,
    iqc_multiplier,
    m_dnn,
    q_matrix,
    theorem1_blocks,
)
from jaxverify.certificates.roa import solve_problem
from jaxverify.errors import SettingError, ShapeError

__all__ = [
    "LMI_SENSE", "PROFILES", "ZETA_BLOCKS", "Theorem1Structure", "build_event_triggered",
    "certify_event_triggered", "decision_shapes", "iqc_multiplier",
    "lmi_sense", "m_dnn", "q_matrix", "range_lmi", "region_lmis", "theorem1_blocks",
    "theorem1_lmis", "theorem1_lmis_over_range", "theorem1_parts", "time_triggered_lmi",
]

LMI_SENSE = {"ma1": "< 0", "time_triggered": "< 0", "region": ">= 0", "range": ">= 0",
             "xi_ratio": ">= 0"}
"""The sense of each LMI, by name prefix."""


def lmi_sense(name: str) -> str:
    """``"< 0"`` or ``">= 0"`` for an LMI name returned by this module."""
    for prefix, sense in LMI_SENSE.items():
        if name.startswith(prefix):
            return sense
    raise SettingError(f"expected an LMI name starting with one of {tuple(LMI_SENSE)}, got {name!r}")


def decision_shapes(struct: Theorem1Structure, scheme: str = "event_triggered") -> dict:
    """``name -> (shape, kind)``; kind is ``"pd"`` (symmetric, > 0), ``"full"`` or ``"nonneg"``.

    ``scheme="event_triggered"``: Theorem 1's variables; ``"time_triggered"``: P, gamma, lam.
    """
    s = struct
    shapes = {"P": ((s.z, s.z), "pd"), "gamma": ((s.a,), "nonneg"), "lam": ((len(s.blocks),), "nonneg")}
    if scheme == "time_triggered":
        return shapes
    if scheme != "event_triggered":
        raise SettingError(f"expected scheme 'event_triggered' or 'time_triggered', got {scheme!r}")
    shapes.update(
        T1=((s.n, s.n), "pd"), T2=((s.n, s.n), "pd"), R=((4 * s.n, 4 * s.n), "full"),
        N1=((s.nbar, 2 * s.n), "full"), N2=((s.nbar, 2 * s.n), "full"),
        Xi1=((s.n, s.n), "pd"), Xi2=((s.n, s.n), "pd"),
    )
    return shapes


def _variables(d, struct, names, scheme="event_triggered") -> dict:
    shapes = decision_shapes(struct, scheme)
    out = {}
    for name in names:
        if name not in d:
            raise ShapeError(f"expected decision variable {name!r} of shape {shapes[name][0]}, got none")
        value = jnp.atleast_1d(jnp.asarray(d[name])) if name == "lam" else jnp.asarray(d[name])
        if tuple(value.shape) != shapes[name][0]:
            raise ShapeError(f"expected {name} of shape {shapes[name][0]}, got {tuple(value.shape)}")
        out[name] = value
    return out


def _check_settings(rho=None, sigma=None, eps1=None, eps2=None, vartheta=None) -> None:
    for name, eps in (("eps1", eps1), ("eps2", eps2)):
        if eps is not None and is_concrete(jnp.asarray(eps)) and not 0.0 <= float(eps) <= 1.0:
            raise SettingError(f"expected {name} in [0, 1] (as2), got {float(eps)}")
    if vartheta is not None and is_concrete(jnp.asarray(vartheta)) and not float(vartheta) >= 1.0:
        raise SettingError(f"expected vartheta >= 1, got {float(vartheta)}")
    if all(v is not None and is_concrete(jnp.asarray(v)) for v in (rho, sigma)):
        if np.any(np.asarray(rho) > np.asarray(sigma)):
            raise SettingError(f"expected rho <= sigma elementwise (Lemma 1), got rho {rho}, sigma {sigma}")


def _sym(X):
    """The paper's ``Sym(X) = X + X^T``."""
    return X + X.T


def theorem1_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, *, profile="sound") -> dict:
    """``G``, ``amalg1``, ``amalg2`` of Theorem 1 (each nbar x nbar, affine in ``d``)."""
    check_profile(profile)
    _check_settings(rho, sigma, eps1, eps2)
    v = _variables(d, struct, ("P", "T1", "T2", "R", "N1", "N2", "gamma", "Xi1", "Xi2", "lam"))
    P, T1, T2, R, N1, N2 = (v[k] for k in ("P", "T1", "T2", "R", "N1", "N2"))
    b = theorem1_blocks(struct, loop, net_weights, profile)
    L1, G1, G2, G3, E = struct.L1, b["G1"], b["G2"], b["G3"], b["eta_next"]
    M_lam = iqc_multiplier(loop.iqc.M_Theta, struct.blocks, v["lam"])  # lam * M_Theta
    M_dnn = m_dnn(rho, sigma, v["gamma"], struct.a)  # (dnnqc)
    Q = q_matrix(struct, v["Xi1"], v["Xi2"], eps1, eps2)  # beta(theta_j) of (as2), (84)
    G = (
        E.T @ P @ E  # (A L1 + B Sigma1 Lambda1)^T P (A L1 + B Sigma1 Lambda1)
        + G1.T @ (T2 - T1) @ G1
        + G2.T @ M_lam @ G2
        + G3.T @ M_dnn @ G3
        + _sym(b["R1"].T @ R @ b["R2"] - b["R5"].T @ R @ b["R6"] + N1 @ b["R9"] + N2 @ b["R10"])
        - L1.T @ P @ L1
        + Q
    )
    amalg1 = G1.T @ T2 @ G1 + _sym(b["R3"].T @ R @ b["R7"])  # amalg_1
    amalg2 = G1.T @ T1 @ G1 + _sym(b["R8"].T @ R @ b["R4"])  # amalg_2
    return {"G": G, "amalg1": amalg1, "amalg2": amalg2}


def theorem1_lmis(
    d, struct, loop, net_weights, rho, sigma, eps1, eps2, vartheta, *, profile="sound"
) -> dict:
    """The first LMI of (ma1) for ``i = 1, 2``: ``[[G + vt amalg_i, vt N_i], [*, -vt T_i]] < 0``.

    ``T_i = Diag(T_i, 3 T_i)``; by the Schur complement this is ``G + vt amalg_i +
    vt N_i T_i^{-1} N_i^T < 0`` (87). Both matrices are ``(nbar + 2n) x (nbar + 2n)``.

    Args:
        d: decision variables (see :func:`decision_shapes`).
        struct: :class:`Theorem1Structure` of ``loop`` and the network.
        loop: the augmented loop (aug); its ``iqc.M_Theta`` and ``iqc.blocks`` give the IQC.
        net_weights: ``(W_1, ..., W_{l+1})`` or a bias-free :class:`~jaxverify.network.Network`
            (an output saturation ``u_max`` is not modelled here: pass it as one more layer,
            DESIGN.md item 5).
        rho, sigma: local sector ``Sec[rho, sigma]`` of the activations (scalar or (a,)).
        eps1, eps2: triggering parameters of (as2), in [0, 1].
        vartheta: the sampling interval (>= 1); (ma1) is affine in it, so impose it at both
            ends of ``[vartheta_l, vartheta_u]`` (:func:`theorem1_lmis_over_range`).
        profile: ``"sound"`` or ``"paper"`` (R_9, R_10 as printed; see the module docstring).
    """
    _check_settings(vartheta=vartheta)
    parts = theorem1_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, profile=profile)
    v = _variables(d, struct, ("T1", "T2", "N1", "N2"))
    out = {}
    for i, (amalg, N, T) in enumerate(
        ((parts["amalg1"], v["N1"], v["T1"]), (parts["amalg2"], v["N2"], v["T2"])), start=1
    ):
        zero = jnp.zeros_like(T)
        TT = jnp.block([[T, zero], [zero, 3.0 * T]])  # T_i = Diag(T_i, 3 T_i)
        out[f"ma1_i{i}"] = jnp.block(
            [[parts["G"] + vartheta * amalg, vartheta * N], [vartheta * N.T, -vartheta * TT]]
        )
    return out


def theorem1_lmis_over_range(
    d, struct, loop, net_weights, rho, sigma, eps1, eps2, varthetas, *, profile="sound"
) -> dict:
    """(ma1) at each ``vartheta`` in ``varthetas`` (e.g. ``(vartheta_l, vartheta_u)``, DESIGN item
    3), named ``"ma1_i1[vartheta=4]"`` etc."""
    out = {}
    for vt in varthetas:
        lmis = theorem1_lmis(d, struct, loop, net_weights, rho, sigma, eps1, eps2, vt, profile=profile)
        out.update({f"{name}[vartheta={float(vt):g}]": mat for name, mat in lmis.items()})
    return out


def _bound_vector(value, size: int, name: str):
    value = jnp.broadcast_to(jnp.asarray(value), (size,))
    if is_concrete(value) and not np.all(np.asarray(value) > 0):
        raise SettingError(f"expected {name} > 0, got {np.asarray(value)}")
    return value


def _ellipsoid_lmis(P, rows, bounds, psi: int, names) -> dict:
    """``[[b_j^2, [row_j, 0_{1 x psi}]], [*, P]] >= 0``: ``|row_j x| <= b_j`` on ``eta^T P eta <= 1``."""
    bound = EllipsoidBound(psi)
    return {name: bound({"P": P}, (rows[j:j + 1], bounds[j])) for j, name in enumerate(names)}


def region_lmis(d, struct, W1, p_bar) -> dict:
    """Second LMI of (ma1) with ``p* = 0``, one per first-layer neuron j (``region_1`` ..).

    ``[[p_bar_j^2, [W_{1,j}, 0_{1 x psi}]], [*, P]] >= 0`` keeps ``|W_{1,j} x| <= p_bar_j`` on the
    ellipsoid ``eta^T P eta <= 1`` (hence on E_{P_1} x {xi = 0}).
    """
    P = _variables(d, struct, ("P",))["P"]
    W1 = jnp.asarray(W1)
    a1 = struct.widths[0]
    if tuple(W1.shape) != (a1, struct.n):
        raise ShapeError(f"expected W1 of shape {(a1, struct.n)}, got {tuple(W1.shape)}")
    p_bar = _bound_vector(p_bar, a1, "p_bar")
    return _ellipsoid_lmis(P, W1, p_bar, struct.psi, [f"region_{j + 1}" for j in range(a1)])


def range_lmi(d, struct, C_Gamma, nu_bound) -> dict:
    """``[[nu_bound^2, [C_Gamma, 0]], [*, P]] >= 0``: ``|nu| <= nu_bound`` where the plant IQC
    holds (DESIGN item 4; ``|x_1| <= phi`` for the pendulum). Assumes ``D_Gamma = 0``, so that
    ``nu = C_Gamma x``. One LMI per row of ``C_Gamma``: ``range`` (or ``range_1`` ..)."""
    P = _variables(d, struct, ("P",))["P"]
    C_Gamma = jnp.atleast_2d(jnp.asarray(C_Gamma))
    if C_Gamma.shape[1] != struct.n:
        raise ShapeError(f"expected C_Gamma with {struct.n} columns, got shape {tuple(C_Gamma.shape)}")
    v = C_Gamma.shape[0]
    bounds = _bound_vector(nu_bound, v, "nu_bound")
    names = ["range"] if v == 1 else [f"range_{i + 1}" for i in range(v)]
    return _ellipsoid_lmis(P, C_Gamma, bounds, struct.psi, names)


def time_triggered_lmi(d, struct, loop, net_weights, rho, sigma) -> dict:
    """Baseline of Yin, Seiler and Arcak (2022): sampling at every step, ``u(k) = pi(x(k))``.

    With ``zeta_tt = Col(eta, m, omega)`` (size ``z + a + w``), ``eta+ = A eta + B Col(W_{l+1}
    m_l, omega)``, ``r = C eta + D Col(u, omega)``, ``p = Pi_px x + Pi_pm m``, the matrix
    ``F`` with ``zeta_tt^T F zeta_tt = V(eta+) - V(eta) + r^T (lam M_Theta) r + QC_DNN`` must be
    ``< 0``. Returns ``{"time_triggered": F}``; ``d`` holds ``P, gamma, lam``.
    """
    _check_settings(rho, sigma)
    v = _variables(d, struct, ("P", "gamma", "lam"), scheme="time_triggered")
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
    M_dnn = m_dnn(rho, sigma, v["gamma"], s.a)
    P = v["P"]
    F = eta_next.T @ P @ eta_next - E_eta.T @ P @ E_eta + r.T @ M_lam @ r + G3.T @ M_dnn @ G3
    return {"time_triggered": F}


# ---- the certificate: assemble Theorem 1's SDP and solve it --------------------------------


@dataclasses.dataclass(frozen=True)
class _Ma1:
    """(ma1) for one ``i`` as an LMI function of ``(v, args)``: hashable, so that problems of
    the same sizes share one compiled linearisation (:class:`~jaxverify.certificates._sdp.LMI`).
    ``args = (loop, weights, rho, sigma, eps1, eps2, vartheta)``."""

    struct: Theorem1Structure
    profile: str
    i: int

    def __call__(self, v, args):
        loop, weights, rho, sigma, eps1, eps2, vartheta = args
        return theorem1_lmis(v, self.struct, loop, weights, rho, sigma, eps1, eps2, vartheta,
                             profile=self.profile)[f"ma1_i{self.i}"]


def build_event_triggered(
    loop, net, *, delta_rho, delta_sigma=None, vartheta_min=1, vartheta_max=5, eps1, eps2,
    mu=0.05, g=500.0, profile="sound", objective="trace", options=None, saturation="model",
    sectors=None, weights_path=None, xi_ratio=None,
):
    """Assembles Theorem 1's SDP as a :class:`~jaxverify.certificates._assemble.Problem`.

    Constraints: (ma1) for ``i = 1, 2`` (strict ``< 0``) at ``vartheta_min`` and ``vartheta_max``
    (sound; (ma1) is affine in vartheta, so both ends give the whole range, DESIGN item 3) or
    at ``vartheta_max`` only (paper); ``region_j`` with ``p_bar_j = delta_rho``; ``range`` (and,
    sound profile, ``range[step=i]`` for the held steps between sampling instants, see
    :mod:`jaxverify.certificates._assemble`). Arguments: see :func:`certify_event_triggered`.
    """
    options = asm.default_options(options)
    dr, ds = asm.check_common(delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                              objective=objective, saturation=saturation, options=options)
    vt_l = asm.check_vartheta("vartheta_min", vartheta_min)
    vt_u = asm.check_vartheta("vartheta_max", vartheta_max)
    if vt_l > vt_u:
        raise SettingError(f"expected vartheta_min <= vartheta_max, got {vt_l} > {vt_u}")
    e1 = asm.check_real("eps1", eps1, lo=0.0, hi=1.0)
    e2 = asm.check_real("eps2", eps2, lo=0.0, hi=1.0)
    mu_ = asm.check_real("mu", mu, lo=0.0)
    g_ = asm.check_real("g", g, lo=0.0, strict_lo=True)
    if 1.0 - mu_ - 1.0 / g_ < 0:
        raise SettingError(f"expected 1 - mu - 1/g >= 0 (Theorem 1), got mu = {mu_:g}, g = {g_:g}"
                           f" (1 - mu - 1/g = {1.0 - mu_ - 1.0 / g_:.3g})")
    su = asm.setup(loop, net, delta_rho=dr, delta_sigma=ds, profile=profile,
                   saturation=saturation, sectors=sectors)
    struct, model, weights, rho, sigma = su.struct, su.model, su.weights, su.rho, su.sigma
    reasons = list(su.reasons)
    varthetas = (vt_l, vt_u) if profile == "sound" else (vt_u,)
    varthetas = tuple(dict.fromkeys(varthetas))
    if profile == "paper":
        if vt_l < vt_u:
            reasons.append(f"paper profile: (ma1) imposed at vartheta_max = {vt_u} only, not over "
                           f"[{vt_l}, {vt_u}] (DESIGN item 3)")
        reasons.append("paper profile: R_9, R_10 as printed (the summation inequalities (82), "
                       "(83) need the factor 2)")
    lmis = [LMI(f"ma1_i{i}[vartheta={vt:g}]", _Ma1(struct, profile, i), True, "<=0",
                (loop, weights, jnp.asarray(rho), jnp.asarray(sigma), e1, e2, float(vt)))
            for vt in varthetas for i in (1, 2)]
    lmis += asm.xi_ratio_lmis(xi_ratio)
    steps = vt_u if profile == "sound" else 1
    valid, valid_reasons, valid_info = asm.validity_lmis(struct, loop, model, steps=steps)
    if profile == "paper" and vt_u > 1:
        reasons.append(asm.GAP_INTERSAMPLE)
    reasons.extend(valid_reasons)
    settings = asm.base_settings(loop, net, model, scheme="event_triggered", profile=profile,
                                 delta_rho=dr, delta_sigma=ds, objective=objective,
                                 options=options, weights_path=weights_path, iqc_info=su.iqc_info)
    # alpha_update: the trigger rule the proof covers; alpha >= 0 (Remark 1) needs the
    # post-reset beta in (as3) (DESIGN item 8)
    settings.update(vartheta_min=vt_l, vartheta_max=vt_u, varthetas_imposed=list(varthetas),
                    eps1=e1, eps2=e2, mu=mu_, g=g_, saturation_mode=saturation,
                    r9_r10="corrected" if profile == "sound" else "printed", xi_ratio=xi_ratio,
                    alpha_update="reset", **valid_info)
    return asm.Problem("event_triggered", profile, asm.variable_spec(struct, "event_triggered"),
                       tuple(lmis + valid), int(loop.n), settings, tuple(reasons))


def certify_event_triggered(
    loop, net, *, delta_rho, delta_sigma=None, vartheta_min=1, vartheta_max=5, eps1, eps2,
    mu=0.05, g=500.0, profile="sound", objective="trace", options=None, saturation="model",
    sectors=None, weights_path=None, xi_ratio=None,
):
    """Theorem 1: an ellipsoidal inner approximation of the RoA and the trigger matrices Xi_1, Xi_2.

    Solves (ma1) with the objective (roa1) (``"trace"``: min trace P_1; ``"logdet"``:
    majorization-minimization, :mod:`jaxverify.certificates.roa`), in float64.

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
        options: :class:`~jaxverify.certificates._sdp.SolverOptions` (default
            :data:`~jaxverify.certificates._assemble.DEFAULT_OPTIONS`).
        saturation: ``"model"`` (sound profile: ``sat`` as one more sector-bounded layer) or
            ``"ignore"`` (listed as a reason).
        sectors: ``(rho, sigma)`` overriding the computed sectors (e.g. negative controls).
        weights_path: recorded in ``settings["weights"]``.
        xi_ratio: if set, also impose ``Xi_1 >= xi_ratio Xi_2``
            (:func:`~jaxverify.certificates._assemble.xi_ratio_lmis`): without it the trace
            objective returns Xi_2 >> Xi_1 and the trigger fires at every check.

    Returns:
        A :class:`~jaxverify.certificates._result.Certificate`; infeasibility and solver failures
        are statuses. ``sound`` is True only if nothing in ``unsound_reasons`` applies.

    Raises:
        SettingError, UnsoundSettingError, SolverError, ShapeError: on bad settings.
    """
    options = asm.default_options(options)
    with jax.enable_x64(True):
        problem = build_event_triggered(
            loop, net, delta_rho=delta_rho, delta_sigma=delta_sigma, vartheta_min=vartheta_min,
            vartheta_max=vartheta_max, eps1=eps1, eps2=eps2, mu=mu, g=g, profile=profile,
            objective=objective, options=options, saturation=saturation, sectors=sectors,
            weights_path=weights_path, xi_ratio=xi_ratio)
        return solve_problem(problem, objective, options)
