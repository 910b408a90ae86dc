"""Theorem 1 (Section 3.3): the layout of zeta, its blocks (OE10), G_i, R_i, and the LMIs (ma1).

The blocks are constants of the problem sizes (:class:`Theorem1Structure`) or functions of the
loop matrices and network weights. The LMIs map a dict ``d`` of decision variables (JAX
arrays) to matrices, affine in ``d`` for fixed ``vartheta, rho, sigma, eps1, eps2`` (DESIGN.md,
"one JAX definition of each LMI"); the SDP compiler, the a-posteriori check and the training
gradient all evaluate these. The certificate (``event_triggered``) adds the local-validity
LMIs (:mod:`jaxverify.certificates.validity`).

zeta ordering (proof of Theorem 1, below (81)); all quantities are offsets from the equilibrium
(zero here: zero biases, ``eta* = 0``)::

    zeta(k) = Col(eta_k, m_k, omega_k, x_{theta_j}, x_{theta_{j+1}},
                  sum_{s=theta_j}^{k} x_s / (k - theta_j + 1),
                  sum_{s=k}^{theta_{j+1}} x_s / (theta_{j+1} - k + 1), x_{k_q})

of size ``nbar = z + a + w + 5n``. ``m_k`` are the hidden activations of the network at the
held state ``x(k_q)``.

Decision variables (:func:`decision_shapes`): ``P`` (z x z), ``T1, T2`` (n x n), ``R``
(4n x 4n, full), ``N1, N2`` (nbar x 2n, full), ``gamma`` (a,) >= 0, ``Xi1, Xi2`` (n x n),
``lam`` (one per IQC block) >= 0, the IQC multiplier being ``blockdiag(lam_b M_b)``; with
``saturation="generalized"`` also ``sat_a`` (m,) >= 0 and ``sat_G`` (m x n) of (gs1)
(:mod:`jaxverify.certificates.saturation`).

Differences from the paper (see :func:`theorem1_blocks` and the tests):

* (82), (83), (87) print ``N_i^T T_i^{-1} N_i`` next to ``Sym(N_i R_9)``; with ``R_9`` of size
  ``2n x nbar`` this only type-checks as ``N_i T_i^{-1} N_i^T``, ``N_i`` of size ``nbar x 2n``,
  which is also what the Schur complement of (ma1) gives. Both profiles use that.
* the second rows of ``R_9``, ``R_10`` need the factor 2 (``- 2 L_6``, ``- 2 L_7``) for (82),
  (83) to hold; ``profile="paper"`` keeps the printed ``- L_6``, ``- L_7``. Consequence (test
  ``test_negative_control_zero_lower_sector_is_not_certified``): with the printed R_9, R_10,
  (ma1) is feasible for the open-loop unstable pendulum (every lower sector rho = 0, so u = 0 is
  admissible), at any vartheta; with the corrected ones it is not.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.saturation import generalized_sector_term
from jaxverify.certificates.structure import (
    LoopStructure, check_lmi_settings, check_profile, dnn_term, iqc_multiplier, sym,
)
from jaxverify.sdp.variables import take

ZETA_BLOCKS = ("eta", "m", "omega", "x_theta_j", "x_theta_j1", "mean_j", "mean_j1", "x_kq")
"""Names of the blocks of zeta, in order (L_1 .. L_8 select them)."""


@dataclasses.dataclass(frozen=True)
class Theorem1Structure(LoopStructure):
    """Sizes of Theorem 1 and its selectors ``L_1 .. L_8`` of zeta (:data:`ZETA_BLOCKS`):
    ``L_1 = [I_z, 0]`` (eta_k), ``L_2`` (m_k), ``L_3`` (omega_k), ``L_4`` (x_{theta_j}), ``L_5``
    (x_{theta_{j+1}}), ``L_6``, ``L_7`` (the means over ``[theta_j, k]``, ``[k, theta_{j+1}]``),
    ``L_8`` (x_{k_q})."""

    ZETA = ZETA_BLOCKS
    SCHUR_N = 2  # each (ma1) matrix is nbar + 2n square

    generalized_saturation: bool = False
    """The saturation (the last ``m`` modelled neurons) also has the generalized sector
    condition (gs1) (:mod:`jaxverify.certificates.saturation`), with variables ``sat_a``,
    ``sat_G``."""

    nbar = property(lambda self: self.zeta_size, doc="``nbar = z + a + w + 5n``, zeta's size.")

    L8 = functools.cached_property(lambda self: self.L(8))  # x_{k_q}

    @functools.cached_property
    def Lambda1(self) -> np.ndarray:
        """``Lambda_1 = Col(L_8, L_2, L_3)``: ``Col(x_{k_q}, m_k, omega_k)``, see (uu)."""
        return np.vstack([self.L8, self.L2, self.L3])


def theorem1_blocks(struct: Theorem1Structure, loop, weights, profile: str = "sound") -> dict:
    """The decision-free matrices of Theorem 1 as maps of zeta (each ``(rows, nbar)``).

    Keys: ``ubar`` (= Sigma_1 Lambda_1, (uu)), ``eta_next`` (= A L_1 + B Sigma_1 Lambda_1),
    ``x_k`` (= Lambda_2 L_1), ``x_next`` (= Lambda_2 eta_next), ``G1``, ``G2``, ``G3``,
    ``R13``, ``R23``, ``R1`` .. ``R10``, and ``Pi_ux, Pi_um, Pi_px, Pi_pm, Sigma1``.

    Args:
        profile: ``"sound"`` (default) writes the second rows of R_9 and R_10 with the factor 2
            of the discrete Wirtinger inequality, ``x_k + x_{theta_j} - 2 * mean``; the paper
            prints ``- mean`` (``Lambda_2 L_1 + L_4 - L_6``), with which (82), (83) are false
            (e.g. at ``k = theta_j`` the left side of (82) is 0 and the right side is
            ``2 zeta^T N_1 Col(0, x_{theta_j})``, negative for suitable N_1). ``"paper"``
            reproduces the printed R_9, R_10.
    """
    check_profile(profile)
    s = struct
    A, B, C, D = (jnp.asarray(getattr(loop, k)) for k in "ABCD")
    Pi_ux, Pi_um, Pi_px, Pi_pm = s.Pi(weights)
    Sigma1 = s.Sigma1(weights)
    L1, L2, L4, L5, L6, L7, L8 = s.L1, s.L2, s.L4, s.L5, s.L6, s.L7, s.L8
    ubar = Sigma1 @ s.Lambda1  # (uu): ubar(k) - ubar* = Sigma_1 Lambda_1 zeta(k)
    eta_next = A @ L1 + B @ ubar  # (aug): eta_{k+1}
    x_k = jnp.asarray(s.Lambda2 @ L1)  # x_k
    x_next = jnp.asarray(s.Lambda2) @ eta_next  # x_{k+1} = Lambda_2 A L_1 + Lambda_2 B Sigma_1 Lambda_1
    G1 = x_next - x_k  # G_1: y(k) = x_{k+1} - x_k
    G2 = C @ L1 + D @ ubar  # G_2: r(k)
    G3 = jnp.vstack([Pi_px @ L8 + Pi_pm @ L2, jnp.asarray(L2, Pi_px.dtype)])  # G_3: Col(p, m)
    R13 = x_next - L4  # R_{1,3}
    R23 = L5 - x_next  # R_{2,3}
    Z = jnp.zeros((s.n, s.nbar), eta_next.dtype)
    R1 = jnp.vstack([L4, L5, R13, L6 + R13])  # chi_1(k+1) = (R_1 + (k - theta_j) R_3) zeta(k)
    R2 = jnp.vstack([-L4, -L5, R23, L7 - L5 - x_k])  # chi_2(k+1) = (R_2 + (theta_{j+1} - k) R_4) zeta
    R3 = jnp.vstack([L4, L5, Z, L6])
    R4 = jnp.vstack([L4, L5, Z, L7])
    R5 = jnp.vstack([Z, Z, x_k - L4, L6 - L4])  # chi_1(k) = (R_5 + (k - theta_j) R_3) zeta(k)
    R6 = jnp.vstack([Z, Z, L5 - x_k, L7 - L5])  # chi_2(k) = (R_6 + (theta_{j+1} - k) R_4) zeta(k)
    R7 = R2 - R6  # R_7
    R8 = R1 - R5  # R_8
    c = 2.0 if profile == "sound" else 1.0
    R9 = jnp.vstack([x_k - L4, x_k + L4 - c * L6])  # (82): Col(x_k - x_tj, x_k + x_tj - 2 mean_j)
    R10 = jnp.vstack([L5 - x_k, L5 + x_k - c * L7])  # (83): Col(x_tj1 - x_k, x_tj1 + x_k - 2 mean_j1)
    return dict(
        ubar=ubar, eta_next=eta_next, x_k=x_k, x_next=x_next, G1=G1, G2=G2, G3=G3,
        R13=R13, R23=R23, R1=R1, R2=R2, R3=R3, R4=R4, R5=R5, R6=R6, R7=R7, R8=R8, R9=R9,
        R10=R10, Pi_ux=Pi_ux, Pi_um=Pi_um, Pi_px=Pi_px, Pi_pm=Pi_pm, Sigma1=Sigma1,
    )


def q_matrix(struct: Theorem1Structure, Xi1, Xi2, eps1, eps2):
    """``Q = eps1 L4^T Xi1 L4 + eps2 L8^T Xi1 L8 - (L4 - L8)^T Xi2 (L4 - L8)``: ``zeta^T Q zeta
    = beta(theta_j)`` of (as2), with ``e(theta_j) = x(theta_j) - x(k_q)``."""
    L4, L8 = struct.L4, struct.L8
    E = L4 - L8
    return eps1 * (L4.T @ Xi1 @ L4) + eps2 * (L8.T @ Xi1 @ L8) - E.T @ Xi2 @ E


def decision_shapes(struct: Theorem1Structure) -> dict:
    """Theorem 1's decision variables, ``name -> (shape, kind)`` (:data:`~jaxverify.sdp.variables.Shapes`)."""
    s = struct
    shapes = {
        "P": ((s.z, s.z), "pd"), "gamma": ((s.a,), "nonneg"), "lam": ((len(s.blocks),), "nonneg"),
        "T1": ((s.n, s.n), "pd"), "T2": ((s.n, s.n), "pd"), "R": ((4 * s.n, 4 * s.n), "full"),
        "N1": ((s.nbar, 2 * s.n), "full"), "N2": ((s.nbar, 2 * s.n), "full"),
        "Xi1": ((s.n, s.n), "pd"), "Xi2": ((s.n, s.n), "pd"),
    }
    if s.generalized_saturation:
        shapes.update(sat_a=((s.m,), "nonneg"), sat_G=((s.m, s.n), "full"))
    return shapes


def theorem1_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, *, profile="sound") -> dict:
    """``G``, ``amalg1``, ``amalg2`` of Theorem 1 (each nbar x nbar, affine in ``d``)."""
    check_profile(profile)
    check_lmi_settings(rho, sigma, eps1, eps2, eps_tag="(as2)")
    v = take(d, decision_shapes(struct), ("P", "T1", "T2", "R", "N1", "N2", "gamma", "Xi1", "Xi2", "lam"))
    P, T1, T2, R, N1, N2 = (v[k] for k in ("P", "T1", "T2", "R", "N1", "N2"))
    b = theorem1_blocks(struct, loop, net_weights, profile)
    L1, G1, G2, G3, E = struct.L1, b["G1"], b["G2"], b["G3"], b["eta_next"]
    M_lam = iqc_multiplier(loop.iqc.M_Theta, struct.blocks, v["lam"])  # lam * M_Theta
    Q = q_matrix(struct, v["Xi1"], v["Xi2"], eps1, eps2)  # beta(theta_j) of (as2), (84)
    G = (
        E.T @ P @ E  # (A L1 + B Sigma1 Lambda1)^T P (A L1 + B Sigma1 Lambda1)
        + G1.T @ (T2 - T1) @ G1
        + G2.T @ M_lam @ G2
        + dnn_term(G3, rho, sigma, v["gamma"], struct.a)  # G3^T M_DNN G3, (dnnqc)
        + sym(b["R1"].T @ R @ b["R2"] - b["R5"].T @ R @ b["R6"] + N1 @ b["R9"] + N2 @ b["R10"])
        - L1.T @ P @ L1
        + Q
    )
    if struct.generalized_saturation:  # (gs1)
        g = take(d, decision_shapes(struct), ("sat_a", "sat_G"))
        G = G + generalized_sector_term(struct, G3, g["sat_a"], g["sat_G"], struct.L8)
    amalg1 = G1.T @ T2 @ G1 + sym(b["R3"].T @ R @ b["R7"])  # amalg_1
    amalg2 = G1.T @ T1 @ G1 + sym(b["R8"].T @ R @ b["R4"])  # amalg_2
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
            ends of ``[vartheta_l, vartheta_u]`` (DESIGN item 3).
        profile: ``"sound"`` or ``"paper"`` (R_9, R_10 as printed; see the module docstring).
    """
    check_lmi_settings(interval=vartheta, interval_name="vartheta")
    parts = theorem1_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, profile=profile)
    v = take(d, decision_shapes(struct), ("T1", "T2", "N1", "N2"))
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


@dataclasses.dataclass(frozen=True)
class Ma1:
    """(ma1) for one ``i`` as an LMI function of ``(v, args)``: hashable, so that problems of
    the same sizes share one compiled linearisation (:class:`~jaxverify.sdp.compile.LMI`).
    ``args = (loop, weights, rho, sigma, eps1, eps2, vartheta)``."""

    struct: Theorem1Structure
    profile: str
    i: int

    def __call__(self, v, args):
        loop, weights, rho, sigma, eps1, eps2, vartheta = args
        return theorem1_lmis(v, self.struct, loop, weights, rho, sigma, eps1, eps2, vartheta,
                             profile=self.profile)[f"ma1_i{self.i}"]
