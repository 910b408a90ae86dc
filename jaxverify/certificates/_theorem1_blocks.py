"""Building blocks of Theorem 1 (Section 3.3): the layout of zeta, selectors, (OE10), G_i, R_i.

Everything here is a constant of the problem sizes (:class:`Theorem1Structure`) or a function
of the loop matrices and network weights; nothing depends on decision variables. The LMIs that
combine these blocks with the decision variables live in
:mod:`jaxverify.certificates.event_triggered`.

zeta ordering (proof of Theorem 1, below (81)); all quantities are offsets from the equilibrium
(zero here: zero biases, ``eta* = 0``)::

    zeta(k) = Col(eta_k, m_k, omega_k, x_{theta_j}, x_{theta_{j+1}},
                  sum_{s=theta_j}^{k} x_s / (k - theta_j + 1),
                  sum_{s=k}^{theta_{j+1}} x_s / (theta_{j+1} - k + 1), x_{k_q})

of size ``nbar = z + a + w + 5n``. ``m_k`` are the hidden activations of the network at the
held state ``x(k_q)``.
"""

from __future__ import annotations

import dataclasses
import functools

import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import is_concrete
from jaxverify.errors import SettingError, ShapeError

PROFILES = ("sound", "paper")

ZETA_BLOCKS = ("eta", "m", "omega", "x_theta_j", "x_theta_j1", "mean_j", "mean_j1", "x_kq")
"""Names of the blocks of zeta, in order (L_1 .. L_8 select them)."""


@dataclasses.dataclass(frozen=True)
class Theorem1Structure:
    """Sizes of Theorem 1 and its constant selector matrices (NumPy float64, computed once).

    Hashable (fields are ints and tuples), so it can be a static argument of ``jax.jit``.

    Attributes:
        n: plant state size; psi: filter state size; m: input size; w: size of omega;
        kappa: size of r; widths: hidden widths ``(a_1, ..., a_l)``; blocks: sizes of the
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
        if not self.widths:
            raise ShapeError("expected a network with at least one hidden layer, got none")
        if sum(self.blocks) != self.kappa:
            raise ShapeError(f"expected IQC blocks summing to kappa = {self.kappa}, got {self.blocks}")

    @classmethod
    def from_loop(cls, loop, weights) -> "Theorem1Structure":
        """Sizes from a :class:`~jaxverify.systems.Loop` and ``(W_1, ..., W_{l+1})``."""
        weights = _weights(weights)
        check_weights(weights, loop.n, loop.plant.m)
        kappa = loop.iqc.kappa
        return cls(
            n=loop.n, psi=loop.iqc.psi, m=loop.plant.m, w=loop.plant.w, kappa=kappa,
            widths=tuple(int(w.shape[0]) for w in weights[:-1]),
            blocks=tuple(loop.iqc.blocks) or (kappa,),
        )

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
    def nbar(self) -> int:
        """``nbar = z + a + w + 5n``, the size of zeta (Theorem 1)."""
        return self.z + self.a + self.w + 5 * self.n

    @property
    def size(self) -> int:
        """Size of each (ma1) matrix: ``nbar + 2n``."""
        return self.nbar + 2 * self.n

    @property
    def offsets(self) -> dict[str, slice]:
        """Where each block of :data:`ZETA_BLOCKS` sits in zeta."""
        sizes = (self.z, self.a, self.w) + (self.n,) * 5
        starts = np.concatenate([[0], np.cumsum(sizes)])
        return {nm: slice(int(s), int(s + k)) for nm, s, k in zip(ZETA_BLOCKS, starts, sizes)}

    def _select(self, name: str) -> np.ndarray:
        sl = self.offsets[name]
        out = np.zeros((sl.stop - sl.start, self.nbar))
        out[:, sl] = np.eye(sl.stop - sl.start)
        return out

    # ---- selectors (Theorem 1) -----------------------------------------------------------------
    @functools.cached_property
    def L1(self) -> np.ndarray:
        """``L_1 = [I_z, 0]``: eta_k."""
        return self._select("eta")

    @functools.cached_property
    def L2(self) -> np.ndarray:
        """``L_2 = [0_{a x z}, I_a, 0]``: m_k."""
        return self._select("m")

    @functools.cached_property
    def L3(self) -> np.ndarray:
        """``L_3 = [0_{w x (z+a)}, I_w, 0_{w x 5n}]``: omega_k."""
        return self._select("omega")

    def L(self, j: int) -> np.ndarray:
        """``L_j = [0_{n x (z+a+w)}, 0_{n x (j-4)n}, I_n, 0_{n x (8-j)n}]``, j in [1, 8]."""
        if j in (1, 2, 3):
            return (self.L1, self.L2, self.L3)[j - 1]
        if not 4 <= j <= 8:
            raise SettingError(f"expected a selector index j in [1, 8], got {j}")
        return self._select(ZETA_BLOCKS[j - 1])

    L4 = functools.cached_property(lambda self: self.L(4))  # x_{theta_j}
    L5 = functools.cached_property(lambda self: self.L(5))  # x_{theta_{j+1}}
    L6 = functools.cached_property(lambda self: self.L(6))  # mean of x_s over [theta_j, k]
    L7 = functools.cached_property(lambda self: self.L(7))  # mean of x_s over [k, theta_{j+1}]
    L8 = functools.cached_property(lambda self: self.L(8))  # x_{k_q}

    @functools.cached_property
    def Lambda2(self) -> np.ndarray:
        """``Lambda_2 = [I_n, 0_{n x psi}]``: x from eta."""
        return np.eye(self.n, self.z)

    @functools.cached_property
    def Lambda1(self) -> np.ndarray:
        """``Lambda_1 = Col(L_8, L_2, L_3)``: ``Col(x_{k_q}, m_k, omega_k)``, see (uu)."""
        return np.vstack([self.L8, self.L2, self.L3])

    # ---- weight-dependent matrices (JAX, differentiable in the weights) -------------------------
    def Pi(self, weights) -> tuple:
        """(OE10) with zero biases: ``(Pi_ux, Pi_um, Pi_px, Pi_pm)``.

        ``u = Pi_ux x(k_q) + Pi_um m``, ``p = Pi_px x(k_q) + Pi_pm m`` (dnn3).
        """
        weights = _weights(weights)
        check_weights(weights, self.n, self.m, self.widths)
        starts = np.concatenate([[0], np.cumsum(self.widths)]).astype(int)
        dtype = jnp.result_type(*weights)
        Pi_ux = jnp.zeros((self.m, self.n), dtype)  # 0_{m x n}
        Pi_um = jnp.zeros((self.m, self.a), dtype).at[:, starts[-2]:].set(weights[-1])  # [0, W_{l+1}]
        Pi_px = jnp.zeros((self.a, self.n), dtype).at[: starts[1]].set(weights[0])  # Col(W_1, 0)
        Pi_pm = jnp.zeros((self.a, self.a), dtype)  # Col(0_{a_1 x a}, [Diag(W_2..W_l), 0])
        for i in range(1, len(self.widths)):
            Pi_pm = Pi_pm.at[starts[i]:starts[i + 1], starts[i - 1]:starts[i]].set(weights[i])
        return Pi_ux, Pi_um, Pi_px, Pi_pm

    def Sigma1(self, weights):
        """``Sigma_1 = Col([Pi_ux, Pi_um, 0_{m x w}], [0_{w x n}, 0_{w x a}, I_w])`` (Theorem 1)."""
        Pi_ux, Pi_um, _, _ = self.Pi(weights)
        top = jnp.hstack([Pi_ux, Pi_um, jnp.zeros((self.m, self.w), Pi_um.dtype)])
        bottom = jnp.hstack([jnp.zeros((self.w, self.n + self.a)), jnp.eye(self.w)])
        return jnp.vstack([top, bottom.astype(top.dtype)])


def _weights(weights) -> tuple:
    if hasattr(weights, "weights"):  # a Network
        if getattr(weights, "has_bias", False):
            raise SettingError("Theorem 1 needs a bias-free network (Section 3.2), got non-zero biases")
        weights = weights.weights
    return tuple(jnp.asarray(w) for w in weights)


def check_weights(weights, n: int, m: int, widths: tuple[int, ...] | None = None) -> None:
    """Raise :class:`ShapeError` unless ``weights`` chain ``n -> a_1 -> ... -> a_l -> m``."""
    if len(weights) < 2:
        raise ShapeError(f"expected weights W1..W_(l+1) with l >= 1 hidden layers, got {len(weights)} matrices")
    if widths is not None and len(widths) != len(weights) - 1:
        raise ShapeError(f"expected {len(widths) + 1} weight matrices, got {len(weights)}")
    hidden = widths if widths is not None else [int(w.shape[0]) for w in weights[:-1]]
    sizes = [n, *hidden, m]
    for i, w in enumerate(weights):
        if tuple(w.shape) != (sizes[i + 1], sizes[i]):
            raise ShapeError(f"expected W{i + 1} of shape {(sizes[i + 1], sizes[i])}, got {tuple(w.shape)}")


def check_profile(profile: str) -> None:
    if profile not in PROFILES:
        raise SettingError(f"expected profile in {PROFILES}, got {profile!r}")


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


def m_dnn(rho, sigma, gamma, a: int):
    """M_DNN of Lemma 1 (dnnqc): ``[M_s, -I; -M_r, I]^T [0, M_g; M_g, 0] [M_s, -I; -M_r, I]``.

    ``rho``, ``sigma``: scalars or ``(a,)``; ``gamma``: ``(a,)`` (a decision variable).
    """
    rho = jnp.broadcast_to(jnp.asarray(rho), (a,))
    sigma = jnp.broadcast_to(jnp.asarray(sigma), (a,))
    gamma = jnp.asarray(gamma)
    if gamma.shape != (a,):
        raise ShapeError(f"expected gamma of shape {(a,)}, got {tuple(gamma.shape)}")
    eye = jnp.eye(a)
    U = jnp.block([[jnp.diag(sigma), -eye], [-jnp.diag(rho), eye]])
    Mg = jnp.diag(gamma)
    mid = jnp.block([[jnp.zeros((a, a)), Mg], [Mg, jnp.zeros((a, a))]])
    return U.T @ mid @ U


def iqc_multiplier(M_Theta, blocks: tuple[int, ...], lam):
    """``blockdiag(lam_1 M_1, ..., lam_b M_b)`` for the stacked IQCs (DESIGN.md item 2)."""
    M = jnp.asarray(M_Theta)
    lam = jnp.atleast_1d(jnp.asarray(lam))
    if lam.shape != (len(blocks),):
        raise ShapeError(f"expected lam of shape {(len(blocks),)} (one per IQC block), got {tuple(lam.shape)}")
    owner = np.repeat(np.arange(len(blocks)), blocks)
    mask = owner[:, None] == owner[None, :]
    if is_concrete(M) and np.any(np.asarray(M)[~mask] != 0):
        raise ShapeError(f"expected M_Theta block-diagonal with blocks {blocks}")
    return M * jnp.asarray(mask, M.dtype) * lam[owner][:, None]


def q_matrix(struct: Theorem1Structure, Xi1, Xi2, eps1, eps2):
    """``Q = eps1 L4^T Xi1 L4 + eps2 L8^T Xi1 L8 - (L4 - L8)^T Xi2 (L4 - L8)``: ``zeta^T Q zeta
    = beta(theta_j)`` of (as2), with ``e(theta_j) = x(theta_j) - x(k_q)``."""
    L4, L8 = struct.L4, struct.L8
    E = L4 - L8
    return eps1 * (L4.T @ Xi1 @ L4) + eps2 * (L8.T @ Xi1 @ L8) - E.T @ Xi2 @ E
