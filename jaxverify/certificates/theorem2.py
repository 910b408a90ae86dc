"""Theorem 2 (Section 4.2): the layout of zeta-bar, the barred selectors, the constant matrices
of (ma2), Xi~ of (st3), and the LMIs (ma2).

Everything here is a constant of the problem sizes (:class:`Theorem2Structure`) or a function
of the loop matrices and network weights (the weight-dependent maps (OE10) and Sigma_1 are those
of :mod:`jaxverify.certificates.structure`, as in Theorem 1), and the LMIs (ma2), functions of
a dict ``d`` of decision variables, affine in ``d`` for fixed ``s, rho, sigma, eps1, eps2``.

zeta-bar ordering (proof of Theorem 2, below (91)); offsets from the equilibrium, which is zero
here (zero biases, ``eta* = 0``)::

    zeta_bar(k) = Col(eta_k, m_k, omega_k, x_{k_q}, x_{k_{q+1}},
                      sum_{s=k_q}^{k} x_s / (k - k_q + 1),
                      sum_{s=k}^{k_{q+1}} x_s / (k_{q+1} - k + 1))

of size ``n~ = z + a + w + 4n``; ``L-bar_1 .. L-bar_7`` select the blocks. ``m_k`` are the
hidden activations at the held state ``x(k_q)``.

Printed matrices that are wrong, and what ``profile="sound"`` (default) uses instead
(``profile="paper"`` keeps the printed ones; tests/certificates/test_self_triggered.py shows
each identity failing with the printed matrix):

* ``R-bar_12`` (Theorem 2) is printed ``Lambda_2 A L-bar_1 + Lambda_2 B Sigma_1 Lambda-bar_1``
  (= x_{k+1}); chi-bar_1(k+1) = (R-bar_1 + (k - k_q) R-bar_3) zeta-bar(k), used for Delta W-bar_1
  in (91), needs ``x_{k+1} - L-bar_4`` (Theorem 1's R_{1,3} has the ``- L_4``; the paper's
  code has the printed version).
* ``R-bar_9``, ``R-bar_10`` need ``- 2 L-bar_6``, ``- 2 L-bar_7`` (the discrete Wirtinger
  inequality behind (92), (93)); printed ``- L-bar_6``, ``- L-bar_7``, as in Theorem 1.
* the sign of ``R-bar_11^T Xi~ R-bar_11`` in G~: see :func:`theorem2_parts` and
  :mod:`jaxverify.certificates.self_triggered`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.certificates.structure import (
    LoopStructure, check_lmi_settings, check_profile, dnn_term, iqc_multiplier, sym,
)
from jaxverify.sdp.variables import take

ZETA_BAR_BLOCKS = ("eta", "m", "omega", "x_kq", "x_kq1", "mean_1", "mean_2")
"""Names of the blocks of zeta-bar, in order (L-bar_1 .. L-bar_7 select them)."""


@dataclasses.dataclass(frozen=True)
class Theorem2Structure(LoopStructure):
    """Sizes of Theorem 2 and its selectors ``L-bar_1 .. L-bar_7`` of zeta-bar
    (:data:`ZETA_BAR_BLOCKS`): ``L-bar_1 = [I_z, 0]``, ``L-bar_2 = [0_{a x z}, I_a, 0]``,
    ``L-bar_3 = [0_{w x (z+a)}, I_w, 0_{w x 4n}]``, ``L-bar_j = [0_{n x (z+a+w)}, 0_{n x
    (j-4)n}, I_n, 0_{n x (7-j)n}]`` for j in [4, 7]: x_{k_q}, x_{k_{q+1}} and the means over
    ``[k_q, k]``, ``[k, k_{q+1}]``."""

    ZETA = ZETA_BAR_BLOCKS
    SCHUR_N = 12  # the first (ma2) matrix is n~ + 12n square (eth_2: 2n + 2n + 4n + 4n)

    ntilde = property(lambda self: self.zeta_size, doc="``n~ = z + a + w + 4n``, zeta-bar's size.")

    @property
    def fallback_size(self) -> int:
        """Size of the ``ma2_fallback`` matrix (sound profile): ``n~ + 2n``."""
        return self.ntilde + 2 * self.n

    @functools.cached_property
    def Lambda1(self) -> np.ndarray:
        """``Lambda-bar_1 = Col(L-bar_4, L-bar_2, L-bar_3)``: ``Col(x_{k_q}, m_k, omega_k)`` (uu2)."""
        return np.vstack([self.L4, self.L2, self.L3])


def theorem2_blocks(struct: Theorem2Structure, loop, weights, profile: str = "sound") -> dict:
    """The decision-free matrices of Theorem 2 as maps of zeta-bar (each ``(rows, n~)``).

    Keys: ``ubar`` (= Sigma_1 Lambda-bar_1, (uu2)), ``eta_next`` (= A L-bar_1 + B Sigma_1
    Lambda-bar_1), ``x_k`` (= Lambda_2 L-bar_1), ``x_next``, ``G1``, ``G2``, ``G3``, ``R12``,
    ``R13``, ``R1`` .. ``R11``, and ``Pi_ux, Pi_um, Pi_px, Pi_pm, Sigma1``.

    With ``tau = k - k_q``, ``tau' = k_{q+1} - k`` (sound profile):
    ``chi-bar_1(k) = (R5 + tau R3) zeta``, ``chi-bar_1(k+1) = (R1 + tau R3) zeta``,
    ``chi-bar_2(k) = (R6 + tau' R4) zeta``, ``chi-bar_2(k+1) = (R2 + tau' R4) zeta``;
    ``R9 zeta``, ``R10 zeta`` are the Omegas of (92), (93); ``R11 zeta = Col(x_{k_{q+1}},
    x_{k_q})``, the vector of (st3) when ``k_{q+1} = k_q + s_k``.

    Args:
        profile: ``"sound"`` or ``"paper"`` (R-bar_12 without ``- L-bar_4`` and R-bar_9,
            R-bar_10 with ``- L-bar_6``, ``- L-bar_7``, as printed; see the module docstring).
    """
    check_profile(profile)
    s = struct
    A, B, C, D = (jnp.asarray(getattr(loop, k)) for k in "ABCD")
    Pi_ux, Pi_um, Pi_px, Pi_pm = s.Pi(weights)
    Sigma1 = s.Sigma1(weights)
    L1, L2, L4, L5, L6, L7 = s.L1, s.L2, s.L4, s.L5, s.L6, s.L7
    ubar = Sigma1 @ s.Lambda1  # (uu2): ubar(k) - ubar* = Sigma_1 Lambda-bar_1 zeta-bar(k)
    eta_next = A @ L1 + B @ ubar  # (aug): eta_{k+1} = (A L-bar_1 + B Sigma_1 Lambda-bar_1) zeta
    x_k = jnp.asarray(s.Lambda2 @ L1)  # x_k = Lambda_2 L-bar_1
    x_next = jnp.asarray(s.Lambda2) @ eta_next  # x_{k+1}
    G1 = x_next - x_k  # G-bar_1 = Lambda_2 A L-bar_1 - Lambda_2 L-bar_1 + Lambda_2 B Sigma_1 Lambda-bar_1: y(k)
    G2 = C @ L1 + D @ ubar  # G-bar_2 = C L-bar_1 + D Sigma_1 Lambda-bar_1: r(k)
    G3 = jnp.vstack([Pi_px @ L4 + Pi_pm @ L2, jnp.asarray(L2, Pi_px.dtype)])  # G-bar_3: Col(p, m)
    R12 = x_next - L4 if profile == "sound" else x_next  # R-bar_12 (printed: x_{k+1} only)
    R13 = L5 - x_next  # R-bar_13 = L-bar_5 - Lambda_2 A L-bar_1 - Lambda_2 B Sigma_1 Lambda-bar_1
    Z = jnp.zeros((s.n, s.ntilde), eta_next.dtype)
    R1 = jnp.vstack([L4, L5, R12, L6 + R12])  # R-bar_1 = Col(L4, L5, R12, L6 + R12)
    R2 = jnp.vstack([-L4, -L5, R13, L7 - L5 - x_k])  # Col(-L4, -L5, R13, L7 - L5 - Lambda_2 L1)
    R3 = jnp.vstack([L4, L5, Z, L6])  # R-bar_3 (printed Upsilon-bar_3) = Col(L4, L5, 0, L6)
    R4 = jnp.vstack([L4, L5, Z, L7])  # R-bar_4 (printed Upsilon-bar_4) = Col(L4, L5, 0, L7)
    R5 = jnp.vstack([Z, Z, x_k - L4, L6 - L4])  # R-bar_5 = Col(0, 0, Lambda_2 L1 - L4, L6 - L4)
    R6 = jnp.vstack([Z, Z, L5 - x_k, L7 - L5])  # R-bar_6 = Col(0, 0, L5 - Lambda_2 L1, L7 - L5)
    R7 = R2 - R6  # R-bar_7 = R-bar_2 - R-bar_6
    R8 = R1 - R5  # R-bar_8 = R-bar_1 - R-bar_5
    c = 2.0 if profile == "sound" else 1.0
    R9 = jnp.vstack([x_k - L4, x_k + L4 - c * L6])  # (92): Col(x_k - x_kq, x_k + x_kq - 2 mean_1)
    R10 = jnp.vstack([L5 - x_k, L5 + x_k - c * L7])  # (93): Col(x_kq1 - x_k, x_kq1 + x_k - 2 mean_2)
    R11 = jnp.asarray(np.vstack([L5, L4]))  # R-bar_11 = Col(L-bar_5, L-bar_4): (st3)'s vector
    return {
        "ubar": ubar, "eta_next": eta_next, "x_k": x_k, "x_next": x_next, "G1": G1, "G2": G2,
        "G3": G3, "R12": R12, "R13": R13, "R1": R1, "R2": R2, "R3": R3, "R4": R4, "R5": R5,
        "R6": R6, "R7": R7, "R8": R8, "R9": R9, "R10": R10, "R11": R11, "Pi_ux": Pi_ux,
        "Pi_um": Pi_um, "Pi_px": Pi_px, "Pi_pm": Pi_pm, "Sigma1": Sigma1,
    }


def xi_tilde(Xi1, Xi2, eps1, eps2):
    """``Xi~ = [X_1, X_2]``, ``X_1 = Col(eps1 Xi1 - Xi2, Xi2^T)``, ``X_2 = Col(Xi2, eps2 Xi1 -
    Xi2)`` (Theorem 2): the matrix of (st3), ``S = Col(x(k_q + s), x(k_q))^T Xi~ Col(..)``."""
    Xi1, Xi2 = jnp.asarray(Xi1), jnp.asarray(Xi2)
    X1 = jnp.vstack([eps1 * Xi1 - Xi2, Xi2.T])
    X2 = jnp.vstack([Xi2, eps2 * Xi1 - Xi2])
    return jnp.hstack([X1, X2])


def s_matrix(struct: Theorem2Structure, Xi1, Xi2, eps1, eps2):
    """``R-bar_11^T Xi~ R-bar_11`` (n~ x n~): ``zeta-bar(k)^T (.) zeta-bar(k) = S(x(k_q), s_k)``
    of (st3) for every k in ``[k_q, k_{q+1} - 1]``, ``s_k = k_{q+1} - k_q``."""
    R11 = np.vstack([struct.L5, struct.L4])
    return R11.T @ xi_tilde(Xi1, Xi2, eps1, eps2) @ R11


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
    check_lmi_settings(rho, sigma, eps1, eps2, eps_tag="(st2)")
    v = take(d, decision_shapes(struct), ("P", "T1", "T2", "R", "N1", "N2", "gamma", "Xi1", "Xi2", "lam", "lam1", "lam2"))
    P, T1, T2, R, N1, N2 = (v[k] for k in ("P", "T1", "T2", "R", "N1", "N2"))
    b = theorem2_blocks(struct, loop, net_weights, profile) if blocks is None else blocks
    L1, G1, G2, G3, E = struct.L1, b["G1"], b["G2"], b["G3"], b["eta_next"]
    M_lam = iqc_multiplier(loop.iqc.M_Theta, struct.blocks, v["lam"])  # lam * M_Theta
    S = b["R11"].T @ xi_tilde(v["Xi1"], v["Xi2"], eps1, eps2) @ b["R11"]  # (st3) on zeta-bar
    G_noS = (
        E.T @ P @ E  # (A L1 + B Sigma1 Lambda1)^T P (A L1 + B Sigma1 Lambda1): V-bar(k+1)
        + G1.T @ (T2 - T1) @ G1
        + G2.T @ M_lam @ G2  # r^T (lam M_Theta) r
        + dnn_term(G3, rho, sigma, v["gamma"], struct.a)  # G3^T M_DNN G3 (dnnqc), (95)
        + sym(b["R1"].T @ R @ b["R2"] - b["R5"].T @ R @ b["R6"] + N1 @ b["R9"] + N2 @ b["R10"])
        - L1.T @ P @ L1  # V-bar(k)
    )
    sign = 1.0 if profile == "sound" else -1.0  # printed: - R11^T Xi~ R11
    amalg1 = G1.T @ T2 @ G1 + sym(b["R3"].T @ R @ b["R7"])  # amalg-bar_1 (coefficient tau)
    amalg2 = G1.T @ T1 @ G1 + sym(b["R8"].T @ R @ b["R4"])  # amalg-bar_2 (coefficient tau')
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
    check_lmi_settings(interval=s, interval_name="s (s_bar of (ma2))")
    fallback = (profile == "sound") if fallback is None else bool(fallback)
    b = theorem2_blocks(struct, loop, net_weights, profile) if blocks is None else blocks
    parts = theorem2_parts(d, struct, loop, net_weights, rho, sigma, eps1, eps2, profile=profile,
                           blocks=b)
    v = take(d, decision_shapes(struct), ("T1", "T2", "R", "N1", "N2", "lam1", "lam2"))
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


@dataclasses.dataclass(frozen=True)
class Ma2:
    """``ma2`` or ``ma2_fallback`` as a hashable LMI function of ``(v, args)``, ``args = (loop,
    weights, rho, sigma, eps1, eps2, s, blocks)``: problems of the same sizes share one
    compiled linearisation (:class:`~jaxverify.sdp.compile.LMI`)."""

    struct: Theorem2Structure
    profile: str
    key: str

    def __call__(self, v, args):
        loop, weights, rho, sigma, eps1, eps2, s, blocks = args
        return theorem2_lmis(v, self.struct, loop, weights, rho, sigma, eps1, eps2, s,
                             self.profile, blocks=blocks)[self.key]
