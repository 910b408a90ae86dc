"""Plant (sys), IQC filter (fil), and the augmented loop (aug); the pendulum of Section 5.

Shapes follow the paper: state ``x`` in R^n, input ``u`` in R^m, uncertainty input ``nu`` in
R^v and output ``omega`` in R^w, filter state ``xi`` in R^psi, filter output ``r`` in
R^kappa, augmented state ``eta = Col(x, xi)`` in R^z with ``z = n + psi``.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import (
    array_module,
    as_array,
    has_shape,
    is_concrete,
    pytree_dataclass,
    static_field,
)
from jaxverify.errors import SettingError, ShapeError
from jaxverify.nonlinearities import X_MINUS_SIN_X, nonlinearity_facts

SCHUR_TOL = 1e-12  # spectral radius of A_Phi must be below 1 - SCHUR_TOL


def _check_shape(name: str, value, shape: tuple[int, ...]) -> None:
    if has_shape(value) and tuple(value.shape) != tuple(shape):
        raise ShapeError(f"expected {name} of shape {tuple(shape)}, got {tuple(value.shape)}")


def _check_state_space(obj, names: tuple[str, ...]) -> tuple[int, int, int, int] | None:
    """Checks ``x+ = A x + B v + F w``, ``y = C x + D v + G w`` for the fields ``names = (A, B,
    F, C, D, G)`` of ``obj``; returns the sizes ``(x, v, w, y)``, or None while the leaves are
    placeholders (JAX rebuilding the pytree)."""
    A, B, F, C, _, _ = (getattr(obj, name) for name in names)
    if not all(has_shape(m) for m in (A, B, F, C)):
        return None
    x, v, w, y = A.shape[0], B.shape[-1], F.shape[-1], C.shape[0]
    for name, shape in zip(names, ((x, x), (x, v), (x, w), (y, x), (y, v), (y, w))):
        _check_shape(name, getattr(obj, name), shape)
    return x, v, w, y


@pytree_dataclass
class Plant:
    """The nominal plant Gamma of (sys) and its uncertainty Theta of (un).

    Attributes:
        A_Gamma, B_Gamma, F_Gamma: ``x(k+1) = A x + B u + F omega``.
        C_Gamma, D_Gamma, G_Gamma: ``nu(k) = C x + D u + G omega``.
        theta: the true nonlinearity ``omega = theta(nu)`` used in simulation; a
            :class:`~jaxverify.nonlinearities.Nonlinearity` carries the facts the IQC checks
            use (a plain function is simulated, but its IQCs are not checked).
        nu_bound: ``|nu| <= nu_bound`` is the range where the IQC holds (None: everywhere).
    """

    A_Gamma: jnp.ndarray
    B_Gamma: jnp.ndarray
    F_Gamma: jnp.ndarray
    C_Gamma: jnp.ndarray
    D_Gamma: jnp.ndarray
    G_Gamma: jnp.ndarray
    theta: Callable = static_field(default=X_MINUS_SIN_X)
    nu_bound: float | None = static_field(default=None)

    def __post_init__(self):
        names = ("A_Gamma", "B_Gamma", "F_Gamma", "C_Gamma", "D_Gamma", "G_Gamma")
        if _check_state_space(self, names) is None:
            return
        if is_concrete(self.G_Gamma) and np.any(np.asarray(self.G_Gamma) != 0):
            raise SettingError(
                "G_Gamma must be zero: with omega feeding nu directly the loop has an algebraic "
                "loop, which the paper excludes (Section 2)"
            )

    @property
    def n(self) -> int:
        return self.A_Gamma.shape[0]

    @property
    def m(self) -> int:
        return self.B_Gamma.shape[1]

    @property
    def w(self) -> int:
        return self.F_Gamma.shape[1]

    @property
    def v(self) -> int:
        return self.C_Gamma.shape[0]


@pytree_dataclass
class IQCFilter:
    """The virtual filter Phi_Theta of (fil) with its multiplier M_Theta of (iqc).

    ``xi(k+1) = A_Phi xi + B_Phi nu + F_Phi omega``, ``r = C_Phi xi + D_Phi nu + G_Phi omega``,
    and the IQC ``sum_k r^T M_Theta r >= 0``. ``blocks`` lists the sizes of ``r`` of the
    IQCs stacked here; in a certificate each block's multiplier is scaled by its own
    ``lambda >= 0``.
    """

    A_Phi: jnp.ndarray
    B_Phi: jnp.ndarray
    F_Phi: jnp.ndarray
    C_Phi: jnp.ndarray
    D_Phi: jnp.ndarray
    G_Phi: jnp.ndarray
    M_Theta: jnp.ndarray
    blocks: tuple[int, ...] = static_field(default=())
    names: tuple[str, ...] = static_field(default=())

    def __post_init__(self):
        sizes = _check_state_space(self, ("A_Phi", "B_Phi", "F_Phi", "C_Phi", "D_Phi", "G_Phi"))
        if sizes is None:
            return
        psi, _, _, kappa = sizes
        _check_shape("M_Theta", self.M_Theta, (kappa, kappa))
        if self.blocks and sum(self.blocks) != kappa:
            raise ShapeError(f"expected IQC blocks summing to kappa = {kappa}, got {self.blocks}")
        if is_concrete(self.A_Phi) and psi > 0:
            radius = float(np.max(np.abs(np.linalg.eigvals(np.asarray(self.A_Phi)))))
            if radius >= 1.0 - SCHUR_TOL:
                raise SettingError(
                    f"A_Phi must be Schur (spectral radius < 1), got spectral radius {radius:.6g}"
                )

    @property
    def psi(self) -> int:
        return self.A_Phi.shape[0]

    @property
    def kappa(self) -> int:
        return self.C_Phi.shape[0]


def sector_iqc(lower: float, upper: float, v: int = 1) -> IQCFilter:
    """Pointwise sector IQC for ``omega = theta(nu)`` in ``Sec[lower, upper]``, elementwise.

    ``r = Col(nu, omega)`` (no filter state) and ``r^T M r = 2 (omega - lower nu)^T
    (upper nu - omega) >= 0`` at every step.
    """
    if lower > upper:
        raise SettingError(f"expected sector lower <= upper, got [{lower}, {upper}]")
    eye = np.eye(v)
    M = np.block(
        [[-2.0 * lower * upper * eye, (lower + upper) * eye], [(lower + upper) * eye, -2.0 * eye]]
    )
    return IQCFilter(
        A_Phi=as_array(np.zeros((0, 0))),
        B_Phi=as_array(np.zeros((0, v))),
        F_Phi=as_array(np.zeros((0, v))),
        C_Phi=as_array(np.zeros((2 * v, 0))),
        D_Phi=as_array(np.vstack([eye, np.zeros((v, v))])),
        G_Phi=as_array(np.vstack([np.zeros((v, v)), eye])),
        M_Theta=as_array(M),
        blocks=(2 * v,),
        names=("sector",),
    )


def off_by_one_iqc(l_s: float, m_s: float = 0.0) -> IQCFilter:
    """Off-by-one IQC (Lessard et al. 2016, Lemma 8) for a scalar nonlinearity.

    Section 5's filter: ``A_Phi = 0, B_Phi = -l_s, F_Phi = 1, C_Phi = Col(1, 0),
    D_Phi = Col(l_s, -m_s), G_Phi = Col(-1, 1)``, ``M_Theta = [[0, 1], [1, 0]]``. Lemma 8 needs
    ``theta`` slope-restricted in ``[m_s, l_s]``: pass the slope bounds, not the sector.
    """
    if m_s > l_s:
        raise SettingError(f"expected slope bounds m_s <= l_s, got m_s = {m_s}, l_s = {l_s}")
    return IQCFilter(
        A_Phi=as_array(np.zeros((1, 1))),
        B_Phi=as_array([[-l_s]]),
        F_Phi=as_array([[1.0]]),
        C_Phi=as_array([[1.0], [0.0]]),
        D_Phi=as_array([[l_s], [-m_s]]),
        G_Phi=as_array([[-1.0], [1.0]]),
        M_Theta=as_array([[0.0, 1.0], [1.0, 0.0]]),
        blocks=(2,),
        names=("off_by_one",),
    )


def combine_iqcs(*filters: IQCFilter) -> IQCFilter:
    """Stack several IQCs of the same uncertainty into one filter (block-diagonal)."""
    if not filters:
        raise SettingError("expected at least one IQC filter to combine")

    def blockdiag(mats):
        rows = sum(m.shape[0] for m in mats)
        cols = sum(m.shape[1] for m in mats)
        out = np.zeros((rows, cols))
        i = j = 0
        for mat in mats:
            out[i : i + mat.shape[0], j : j + mat.shape[1]] = np.asarray(mat)
            i, j = i + mat.shape[0], j + mat.shape[1]
        return as_array(out)

    def stack(mats):
        return as_array(np.vstack([np.asarray(m) for m in mats]))

    return IQCFilter(
        A_Phi=blockdiag([f.A_Phi for f in filters]),
        B_Phi=stack([f.B_Phi for f in filters]),
        F_Phi=stack([f.F_Phi for f in filters]),
        C_Phi=blockdiag([f.C_Phi for f in filters]),
        D_Phi=stack([f.D_Phi for f in filters]),
        G_Phi=stack([f.G_Phi for f in filters]),
        M_Theta=blockdiag([f.M_Theta for f in filters]),
        blocks=tuple(b for f in filters for b in (f.blocks or (f.kappa,))),
        names=tuple(nm for f in filters for nm in (f.names or ("iqc",))),
    )


@dataclasses.dataclass(frozen=True)
class SystemRecord:
    """Where a loop came from, recorded in its certificates so that ``check``, ``validate``
    and ``simulate`` rebuild it from the file alone: a system file's TOML text (``kind =
    "file"``), or a ``module:function`` with its keyword arguments (``kind = "function"``).
    The profile and the stacked IQCs are not part of it (the certificate's ``iqc`` records them).
    """

    kind: str
    name: str
    text: str | None = None
    ref: str | None = None
    kwargs: tuple[tuple[str, Any], ...] = ()

    def to_dict(self) -> dict:
        doc = {"kind": self.kind, "name": self.name}
        if self.kind == "file":
            doc.update(sha256=hashlib.sha256(self.text.encode()).hexdigest(), toml=self.text)
        else:
            doc.update(ref=self.ref, kwargs=dict(self.kwargs))
        return doc


@pytree_dataclass
class Loop:
    """The augmented system (aug): ``eta(k+1) = A eta + B u_bar``, ``r = C eta + D u_bar``.

    ``u_bar = Col(u, omega)``. Keeps the plant and filter it was built from, and where it came
    from (``system``; None for a loop built by hand).
    """

    A: jnp.ndarray
    B: jnp.ndarray
    C: jnp.ndarray
    D: jnp.ndarray
    plant: Plant
    iqc: IQCFilter
    system: SystemRecord | None = static_field(default=None)

    @property
    def n(self) -> int:
        return self.plant.n

    @property
    def z(self) -> int:
        return self.plant.n + self.iqc.psi


def _augmented(xp, plant: Plant, iqc: IQCFilter):
    """The matrices of (aug) in the array module ``xp``: NumPy for concrete data (no XLA
    program at all, where each eager jnp operation compiles one in a new process), jnp under a
    trace."""
    A_G, B_G, F_G, C_G, D_G, G_G = (xp.asarray(getattr(plant, k + "_Gamma")) for k in "ABFCDG")
    A_P, B_P, F_P, C_P, D_P, G_P = (xp.asarray(getattr(iqc, k + "_Phi")) for k in "ABFCDG")
    A = xp.block([[A_G, xp.zeros((plant.n, iqc.psi), A_G.dtype)], [B_P @ C_G, A_P]])  # (aug)
    B = xp.block([[B_G, F_G], [B_P @ D_G, B_P @ G_G + F_P]])
    C = xp.hstack([D_P @ C_G, C_P])
    D = xp.hstack([D_P @ D_G, D_P @ G_G + G_P])
    return A, B, C, D


def augment(plant: Plant, iqc: IQCFilter, system: SystemRecord | None = None) -> Loop:
    """Build the augmented system (aug) from the plant (sys) and the filter (fil); ``system``
    records where they came from (see :class:`SystemRecord`)."""
    if iqc.B_Phi.shape[1] != plant.v or iqc.F_Phi.shape[1] != plant.w:
        raise ShapeError(
            f"expected an IQC filter for nu in R^{plant.v}, omega in R^{plant.w}; got B_Phi "
            f"{tuple(iqc.B_Phi.shape)}, F_Phi {tuple(iqc.F_Phi.shape)}"
        )
    A, B, C, D = (as_array(m) for m in _augmented(array_module(plant, iqc), plant, iqc))
    return Loop(A=A, B=B, C=C, D=D, plant=plant, iqc=iqc, system=system)


def step(loop: Loop, eta, u):
    """One step of the loop with the true nonlinearity: returns ``(eta(k+1), omega(k))``.

    ``nu = C_Gamma x + D_Gamma u`` (G_Gamma = 0), ``omega = theta(nu)``, then (aug).
    """
    plant = loop.plant
    x = eta[: plant.n]
    nu = plant.C_Gamma @ x + plant.D_Gamma @ u
    omega = plant.theta(nu)
    return loop.A @ eta + loop.B @ jnp.concatenate([u, omega]), omega


def pendulum_sector(phi: float) -> tuple[float, float]:
    """Sector ``[0, (phi - sin phi)/phi]`` of ``x1 - sin x1`` on ``|x1| <= phi``."""
    return X_MINUS_SIN_X.sector(phi)


def pendulum_slope(phi: float) -> tuple[float, float]:
    """Slope bounds ``[0, 1 - cos phi]`` of ``x1 - sin x1`` on ``|x1| <= phi``."""
    return X_MINUS_SIN_X.slope(phi)


PROFILES = ("sound", "paper")
IQC_NAMES = ("off_by_one", "sector")
"""The IQCs that :func:`iqc_for` builds from a plant nonlinearity's facts."""


def iqc_for(plant: Plant, names: tuple[str, ...], profile: str = "sound") -> IQCFilter:
    """The IQC filters ``names`` (from :data:`IQC_NAMES`) for the plant's scalar nonlinearity
    on ``|nu| <= nu_bound``, stacked, their parameters from its facts (DESIGN item 2).

    ``"off_by_one"``: Lemma 8 with the slope bounds ``[m_s, l_s]`` (``profile="paper"`` puts
    the sector there instead, as the paper does, which is unsound); ``"sector"``: the pointwise
    sector IQC.

    Raises:
        SettingError: An unknown IQC or profile, a plant without known facts or range, a
            nonlinearity that is not scalar, or the off-by-one IQC for a nonlinearity known only
            by its sector.
    """
    if profile not in PROFILES:
        raise SettingError(f"expected profile in {PROFILES}, got {profile!r}")
    unknown = [name for name in names if name not in IQC_NAMES]
    if not names or unknown or len(set(names)) != len(names):
        raise SettingError(f"expected distinct IQCs from {IQC_NAMES}, got {list(names)}")
    facts = nonlinearity_facts(plant.theta)
    if facts is None or plant.nu_bound is None:
        raise SettingError(
            f"expected a plant whose theta is a jaxverify.Nonlinearity and whose nu_bound is set "
            f"(their facts give the IQC parameters), got theta = {plant.theta!r}, nu_bound = "
            f"{plant.nu_bound}; or build the filters with off_by_one_iqc / sector_iqc")
    if plant.v != 1 or plant.w != 1:
        raise SettingError(f"expected a scalar nonlinearity (nu and omega in R^1), got nu in "
                           f"R^{plant.v}, omega in R^{plant.w}")
    phi, filters = float(plant.nu_bound), []
    for name in names:
        if name == "sector":
            filters.append(sector_iqc(*facts.sector(phi)))
            continue
        slope = facts.slope(phi)
        if slope is None:
            raise SettingError(f"the off-by-one IQC needs slope bounds (Lemma 8), and {facts.name} "
                               f"is known only by its sector: use the sector IQC alone")
        m_s, l_s = slope if profile == "sound" else facts.sector(phi)
        filters.append(off_by_one_iqc(l_s=l_s, m_s=m_s))
    return filters[0] if len(filters) == 1 else combine_iqcs(*filters)


def pendulum_plant(
    Ts: float = 0.01, g: float = 9.8, l: float = 0.5, mu: float = 0.05, m: float = 0.15,
    phi: float = 0.73,
) -> Plant:
    """The Euler-discretised inverted pendulum of Section 5 as (sys)."""
    for name, value in (("Ts", Ts), ("g", g), ("l", l), ("m", m), ("phi", phi)):
        if not value > 0:
            raise SettingError(f"expected pendulum {name} > 0, got {value}")
    c = Ts / (m * l**2)
    return Plant(
        A_Gamma=as_array([[1.0, Ts], [Ts * g / l, 1.0 - mu * c]]),
        B_Gamma=as_array([[0.0], [c]]),
        F_Gamma=as_array([[0.0], [-Ts * g / l]]),
        C_Gamma=as_array([[1.0, 0.0]]),
        D_Gamma=as_array(np.zeros((1, 1))),
        G_Gamma=as_array(np.zeros((1, 1))),
        theta=X_MINUS_SIN_X,
        nu_bound=float(phi),
    )


def pendulum(
    Ts: float = 0.01, g: float = 9.8, l: float = 0.5, mu: float = 0.05, m: float = 0.15,
    phi: float = 0.73, profile: str = "sound", with_sector: bool = False,
) -> Loop:
    """The pendulum loop of Section 5 with its off-by-one IQC filter.

    Args:
        profile: ``"sound"`` puts the slope bound ``1 - cos phi`` into the off-by-one filter
            (Lemma 8 needs the slope); ``"paper"`` puts the sector value ``(phi - sin phi)/phi``
            there, as the paper does (DESIGN.md item 2).
        with_sector: also stack the pointwise sector IQC (sound in both profiles).
    """
    plant = pendulum_plant(Ts=Ts, g=g, l=l, mu=mu, m=m, phi=phi)
    iqc = iqc_for(plant, ("off_by_one", "sector") if with_sector else ("off_by_one",), profile)
    kwargs = (("Ts", Ts), ("g", g), ("l", l), ("mu", mu), ("m", m), ("phi", phi))
    record = SystemRecord("function", "pendulum", ref="jaxverify.systems:pendulum",
                          kwargs=tuple((k, float(v)) for k, v in kwargs))
    return augment(plant, iqc, record)
