"""What Theorems 1 and 2 and the time-triggered baseline share: the loop's sizes, the
selectors of the vector zeta, the network's maps (OE10) and Sigma_1, and the quadratic
constraints of the network (dnnqc) and of the stacked IQCs.

Each theorem orders its vector zeta differently (:data:`ZETA` of its structure class); the
selectors ``L_j`` pick zeta's blocks. Everything here is a constant of the problem sizes or a
function of the weights that stays jnp-traceable (the gradients of the LMIs w.r.t. the
weights go through it).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import is_concrete
from jaxverify.errors import SettingError, ShapeError

PROFILES = ("sound", "paper")


def sym(X):
    """The paper's ``Sym(X) = X + X^T``."""
    return X + X.T


@dataclasses.dataclass(frozen=True)
class LoopStructure:
    """Sizes of the loop and the network, and the matrices that depend only on them.

    Hashable (fields are ints and tuples), so it can be a static argument of ``jax.jit``.
    Subclasses name the blocks of their zeta in :data:`ZETA` (``"eta"``: z, ``"m"``: a,
    ``"omega"``: w, anything else: n) and the size of the Schur-complement part of their first
    LMI in :data:`SCHUR_N` (in multiples of n).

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

    ZETA: ClassVar[tuple[str, ...]] = ()
    SCHUR_N: ClassVar[int] = 0

    def __post_init__(self):
        if not self.widths:
            raise ShapeError("expected a network with at least one hidden layer, got none")
        if sum(self.blocks) != self.kappa:
            raise ShapeError(f"expected IQC blocks summing to kappa = {self.kappa}, got {self.blocks}")

    @classmethod
    def from_loop(cls, loop, weights):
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
    def zeta_size(self) -> int:
        """Size of zeta: the sum of the sizes of the blocks in :data:`ZETA`."""
        return sum(self._block_size(name) for name in self.ZETA)

    @property
    def size(self) -> int:
        """Size of the theorem's first LMI: zeta plus its Schur-complement blocks,
        ``zeta_size + SCHUR_N * n``."""
        return self.zeta_size + self.SCHUR_N * self.n

    def _block_size(self, name: str) -> int:
        return {"eta": self.z, "m": self.a, "omega": self.w}.get(name, self.n)

    @property
    def offsets(self) -> dict[str, slice]:
        """Where each block of :data:`ZETA` sits in zeta."""
        sizes = [self._block_size(name) for name in self.ZETA]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        return {nm: slice(int(s), int(s + k)) for nm, s, k in zip(self.ZETA, starts, sizes)}

    def select(self, name: str) -> np.ndarray:
        """The selector of block ``name`` of zeta: ``[0, I, 0]``."""
        sl = self.offsets[name]
        out = np.zeros((sl.stop - sl.start, self.zeta_size))
        out[:, sl] = np.eye(sl.stop - sl.start)
        return out

    def L(self, j: int) -> np.ndarray:
        """``L_j``, the selector of the j-th block of zeta (1-based)."""
        if not 1 <= j <= len(self.ZETA):
            raise SettingError(f"expected a selector index j in [1, {len(self.ZETA)}], got {j}")
        return self.select(self.ZETA[j - 1])

    L1 = functools.cached_property(lambda self: self.L(1))
    L2 = functools.cached_property(lambda self: self.L(2))
    L3 = functools.cached_property(lambda self: self.L(3))
    L4 = functools.cached_property(lambda self: self.L(4))
    L5 = functools.cached_property(lambda self: self.L(5))
    L6 = functools.cached_property(lambda self: self.L(6))
    L7 = functools.cached_property(lambda self: self.L(7))

    @functools.cached_property
    def Lambda2(self) -> np.ndarray:
        """``Lambda_2 = [I_n, 0_{n x psi}]``: x from eta."""
        return np.eye(self.n, self.z)

    # ---- weight-dependent matrices (JAX, differentiable in the weights) -------------------------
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
        """``Sigma_1 = Col([Pi_ux, Pi_um, 0_{m x w}], [0_{w x n}, 0_{w x a}, I_w])`` (Theorems 1 and 2)."""
        Pi_ux, Pi_um, _, _ = self.Pi(weights)
        top = jnp.hstack([Pi_ux, Pi_um, jnp.zeros((self.m, self.w), Pi_um.dtype)])
        bottom = jnp.hstack([jnp.zeros((self.w, self.n + self.a)), jnp.eye(self.w)])
        return jnp.vstack([top, bottom.astype(top.dtype)])


def _weights(weights) -> tuple:
    if hasattr(weights, "weights"):  # a Network
        if getattr(weights, "has_bias", False):
            raise SettingError("The LMIs need a bias-free network (Section 3.2), got non-zero biases")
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


def check_lmi_settings(rho=None, sigma=None, eps1=None, eps2=None, *, eps_tag: str = "",
                       interval=None, interval_name: str = "vartheta") -> None:
    """Checks the concrete ones of the LMIs' settings (traced values pass unchecked).

    Raises:
        SettingError: ``eps1``, ``eps2`` outside [0, 1] (``eps_tag`` names the trigger's
            equation), ``interval < 1``, or ``rho > sigma`` somewhere (Lemma 1).
    """
    for name, eps in (("eps1", eps1), ("eps2", eps2)):
        if eps is not None and is_concrete(jnp.asarray(eps)) and not 0.0 <= float(eps) <= 1.0:
            raise SettingError(f"expected {name} in [0, 1] {eps_tag}, got {float(eps)}")
    if interval is not None and is_concrete(jnp.asarray(interval)) \
            and not float(interval) >= 1.0:
        raise SettingError(f"expected {interval_name} >= 1, got {float(interval)}")
    concrete = all(v is not None and is_concrete(jnp.asarray(v)) for v in (rho, sigma))
    if concrete and np.any(np.asarray(rho) > np.asarray(sigma)):
        raise SettingError(f"expected rho <= sigma elementwise (Lemma 1), got rho {rho}, "
                           f"sigma {sigma}")


def check_profile(profile: str) -> None:
    if profile not in PROFILES:
        raise SettingError(f"expected profile in {PROFILES}, got {profile!r}")


def _dnn_sector(rho, sigma, gamma, a: int):
    """``rho``, ``sigma`` (scalars or ``(a,)``) and ``gamma`` as ``(a,)`` arrays."""
    rho = jnp.broadcast_to(jnp.asarray(rho), (a,))
    sigma = jnp.broadcast_to(jnp.asarray(sigma), (a,))
    gamma = jnp.asarray(gamma)
    if gamma.shape != (a,):
        raise ShapeError(f"expected gamma of shape {(a,)}, got {tuple(gamma.shape)}")
    return rho, sigma, gamma


def m_dnn(rho, sigma, gamma, a: int):
    """M_DNN of Lemma 1 (dnnqc): ``[M_s, -I; -M_r, I]^T [0, M_g; M_g, 0] [M_s, -I; -M_r, I]``.

    ``rho``, ``sigma``: scalars or ``(a,)``; ``gamma``: ``(a,)`` (a decision variable). The
    LMIs use :func:`dnn_term`, the same ``G3^T M_DNN G3`` without forming this matrix; the
    tests check one against the other and (85) with this one.
    """
    rho, sigma, gamma = _dnn_sector(rho, sigma, gamma, a)
    eye = jnp.eye(a)
    U = jnp.block([[jnp.diag(sigma), -eye], [-jnp.diag(rho), eye]])
    Mg = jnp.diag(gamma)
    mid = jnp.block([[jnp.zeros((a, a)), Mg], [Mg, jnp.zeros((a, a))]])
    return U.T @ mid @ U


def dnn_term(G3, rho, sigma, gamma, a: int):
    """``G3^T M_DNN G3`` with ``M_DNN`` of :func:`m_dnn`, as ``C^T Mg D + D^T Mg C`` (``C =
    [M_s, -I] G3``, ``D = [-M_r, I] G3``, ``Mg = diag(gamma)``): the same matrix, without the
    ``2a x 2a`` products, whose tangents dominated the linearisation of (ma1)."""
    rho, sigma, gamma = _dnn_sector(rho, sigma, gamma, a)
    top, bottom = G3[:a], G3[a:]  # v-rows and w-rows of the stacked (v, w) selector
    C = sigma[:, None] * top - bottom  # [M_s, -I] G3
    D = bottom - rho[:, None] * top  # [-M_r, I] G3
    CgD = (C.T * gamma) @ D
    return CgD + CgD.T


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
