"""Building blocks of Theorem 2 (Section 4.2): the layout of zeta-bar, the barred selectors and
the constant matrices of (ma2), and Xi~ of (st3).

Everything here is a constant of the problem sizes (:class:`Theorem2Structure`) or a function
of the loop matrices and network weights (the weight-dependent maps (OE10) and Sigma_1 are the
same as in Theorem 1 and are reused from :mod:`._theorem1_blocks`). The LMIs that combine the
blocks with the decision variables live in :mod:`jaxverify.certificates.self_triggered`.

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
* the sign of ``R-bar_11^T Xi~ R-bar_11`` in G~ is handled in ``self_triggered`` (it is not a
  constant block).
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from jaxverify.certificates._theorem1_blocks import (
    PROFILES,
    Theorem1Structure,
    _weights,
    check_profile,
    check_weights,
)
from jaxverify.errors import SettingError

__all__ = [
    "PROFILES", "ZETA_BAR_BLOCKS", "Theorem2Structure", "check_profile", "s_matrix",
    "theorem2_blocks", "xi_tilde",
]

ZETA_BAR_BLOCKS = ("eta", "m", "omega", "x_kq", "x_kq1", "mean_1", "mean_2")
"""Names of the blocks of zeta-bar, in order (L-bar_1 .. L-bar_7 select them)."""


@dataclasses.dataclass(frozen=True)
class Theorem2Structure:
    """Sizes of Theorem 2 and its constant selector matrices (NumPy float64, computed once).

    Hashable (ints and tuples), so it can be a static argument of ``jax.jit``. The fields are
    those of :class:`Theorem1Structure`; :attr:`theorem1` is that structure (the maps (OE10),
    Sigma_1 and the region LMIs of Theorem 1 are reused through it).

    Attributes:
        n: plant state size; psi: filter state size; m: input size; w: size of omega;
        kappa: size of r; widths: hidden widths ``(a_1, ..., a_l)`` (with an output
        saturation modelled as one more layer, its width m is the last); blocks: sizes of the
        stacked IQC blocks of r (one multiplier ``lam_b`` each).
    """

    n: int
    psi: int
    m: int
    w: int
    kappa: int
    widths: tuple[int, ...]
    blocks: tuple[int, ...]

    def __post_init__(self):
        self.theorem1  # noqa: B018 - validates the sizes (ShapeError)

    @classmethod
    def from_loop(cls, loop, weights) -> Theorem2Structure:
        """Sizes from a :class:`~jaxverify.systems.Loop` and ``(W_1, ..., W_{l+1})``."""
        s = Theorem1Structure.from_loop(loop, weights)
        return cls(n=s.n, psi=s.psi, m=s.m, w=s.w, kappa=s.kappa, widths=s.widths, blocks=s.blocks)

    @functools.cached_property
    def theorem1(self) -> Theorem1Structure:
        """The :class:`Theorem1Structure` of the same sizes."""
        return Theorem1Structure(self.n, self.psi, self.m, self.w, self.kappa, self.widths, self.blocks)

    # ---- sizes -------------------------------------------------------------------------------
    @property
    def z(self) -> int:
        """``z = n + psi`` (aug)."""
        return self.n + self.psi

    @property
    def a(self) -> int:
        """``a = sum_i a_i`` (Section 3.2)."""
        return sum(self.widths)

    @property
    def ntilde(self) -> int:
        """``n~ = z + a + w + 4n``, the size of zeta-bar (Theorem 2)."""
        return self.z + self.a + self.w + 4 * self.n

    @property
    def size(self) -> int:
        """Size of the first (ma2) matrix: ``n~ + 12n`` (eth_2 is ``2n + 2n + 4n + 4n``)."""
        return self.ntilde + 12 * self.n

    @property
    def fallback_size(self) -> int:
        """Size of the ``ma2_fallback`` matrix (sound profile): ``n~ + 2n``."""
        return self.ntilde + 2 * self.n

    @property
    def offsets(self) -> dict[str, slice]:
        """Where each block of :data:`ZETA_BAR_BLOCKS` sits in zeta-bar."""
        sizes = (self.z, self.a, self.w) + (self.n,) * 4
        starts = np.concatenate([[0], np.cumsum(sizes)])
        return {nm: slice(int(s), int(s + k)) for nm, s, k in zip(ZETA_BAR_BLOCKS, starts, sizes)}

    def _select(self, name: str) -> np.ndarray:
        sl = self.offsets[name]
        out = np.zeros((sl.stop - sl.start, self.ntilde))
        out[:, sl] = np.eye(sl.stop - sl.start)
        return out

    # ---- selectors (Theorem 2) -----------------------------------------------------------------
    def L(self, j: int) -> np.ndarray:
        """``L-bar_j``: ``L-bar_1 = [I_z, 0]``, ``L-bar_2 = [0_{a x z}, I_a, 0]``, ``L-bar_3 =
        [0_{w x (z+a)}, I_w, 0_{w x 4n}]``, ``L-bar_j = [0_{n x (z+a+w)}, 0_{n x (j-4)n}, I_n,
        0_{n x (7-j)n}]`` for j in [4, 7]."""
        if not 1 <= j <= 7:
            raise SettingError(f"expected a selector index j in [1, 7], got {j}")
        return self._select(ZETA_BAR_BLOCKS[j - 1])

    L1 = functools.cached_property(lambda self: self.L(1))  # eta_k
    L2 = functools.cached_property(lambda self: self.L(2))  # m_k
    L3 = functools.cached_property(lambda self: self.L(3))  # omega_k
    L4 = functools.cached_property(lambda self: self.L(4))  # x_{k_q}
    L5 = functools.cached_property(lambda self: self.L(5))  # x_{k_{q+1}}
    L6 = functools.cached_property(lambda self: self.L(6))  # mean of x_s over [k_q, k]
    L7 = functools.cached_property(lambda self: self.L(7))  # mean of x_s over [k, k_{q+1}]

    @functools.cached_property
    def Lambda2(self) -> np.ndarray:
        """``Lambda_2 = [I_n, 0_{n x psi}]``: x from eta (as in Theorem 1)."""
        return np.eye(self.n, self.z)

    @functools.cached_property
    def Lambda1(self) -> np.ndarray:
        """``Lambda-bar_1 = Col(L-bar_4, L-bar_2, L-bar_3)``: ``Col(x_{k_q}, m_k, omega_k)`` (uu2)."""
        return np.vstack([self.L4, self.L2, self.L3])

    # ---- weight-dependent matrices (JAX; (OE10) and Sigma_1 are those of Theorem 1) -----------
    def Pi(self, weights) -> tuple:
        """(OE10) with zero biases: ``(Pi_ux, Pi_um, Pi_px, Pi_pm)``."""
        return self.theorem1.Pi(weights)

    def Sigma1(self, weights):
        """``Sigma_1`` of Theorem 1 (Theorem 2 uses the same)."""
        return self.theorem1.Sigma1(weights)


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
    weights = _weights(weights)
    check_weights(weights, s.n, s.m, s.widths)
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
