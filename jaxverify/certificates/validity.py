"""Local validity of the certificates: region, range and intersample LMIs, and the IQC check.

Local validity (the premises of the sector and IQC arguments, DESIGN item 4):

* ``region_j``: ``|W_{1,j} x| <= p_bar_j`` on the ellipsoid ``eta^T P eta <= 1`` (ma1, second
  LMI), so that the IBP box ``p_1 in [-p_bar, p_bar]`` and the local sectors hold at every state
  that is inside the ellipsoid when it is sent to the network.
* ``range``: ``|nu| <= nu_bound`` (``|x1| <= phi`` for the pendulum), where the plant IQC holds.
* ``range[step=i]``, ``i = 1 .. vartheta_u - 1`` (event-triggered, sound profile): the proof of
  Theorem 1 (looped functions, Lemma 2) bounds ``V(eta)`` at the sampling instants
  ``theta_j`` only, while the off-by-one IQC needs ``|nu(k)| <= nu_bound`` at *every* step it
  sums over. Between two sampling instants the input is held, so
  ``nu(theta_j + i) = C A^i x(theta_j) + sum_s C A^(i-1-s) (B u + F omega(theta_j + s))`` with
  ``|u| <= u_bound`` (IBP of the output over the region, and the saturation) and
  ``|omega| <= omega_bound`` (the nonlinearity on ``|nu| <= nu_bound``, by induction over
  ``s < i``). Requiring ``|C A^i x| <= nu_bound - r_i`` on the ellipsoid, with ``r_i`` the sum of
  those bounds, keeps ``|nu| <= nu_bound`` at every intermediate step. When no ``omega_bound``
  is known for the plant's nonlinearity, the gap is listed in ``unsound_reasons`` instead.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import array_module, is_concrete
from jaxverify.errors import SettingError, ShapeError
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.variables import take
from jaxverify.nonlinearities import nonlinearity_facts

_FLOAT32_HINT = ("; the filter was built in float32, which rounds its bounds: build the loop "
                 "inside jax.enable_x64(True)")
IQC_TOL = 1e-12
"""Relative slack when comparing a filter's l_s, m_s with the nonlinearity's true bounds."""
GAP_INTERSAMPLE = "state constraint |x1|<=phi only proven at sampling instants"
"""The reason listed when the intersample range LMIs are not imposed."""


def omega_bound(plant: Any) -> float | None:
    """``max |theta(nu)|`` over ``|nu| <= nu_bound`` when known
    (:func:`~jaxverify.systems.nonlinearity_facts`)."""
    facts = nonlinearity_facts(plant.theta)
    if facts is None or plant.nu_bound is None:
        return None
    return float(facts.bound(float(plant.nu_bound)))


def intersample_bounds(plant: Any, steps: int, u_bound: Any,
                       w_bound: float) -> tuple[np.ndarray, jax.Array]:
    """Rows ``C A^i`` and bounds ``nu_bound - r_i`` for ``i = 0 .. steps-1`` (module docstring).

    Returns:
        ``rows`` of shape ``(steps, v, n)`` (NumPy: plant constants) and ``bounds`` of shape
        ``(steps, v)`` (NumPy, or jnp while ``u_bound`` is traced: differentiable in it).
    """
    A, B, F, C, D = (np.asarray(getattr(plant, k), np.float64)
                     for k in ("A_Gamma", "B_Gamma", "F_Gamma", "C_Gamma", "D_Gamma"))
    xp = array_module(u_bound)
    u_b = xp.broadcast_to(xp.asarray(u_bound, np.float64), (B.shape[1],))
    w_b = np.full(F.shape[1], float(w_bound))
    powers = [np.eye(A.shape[0])]
    for _ in range(1, steps):
        powers.append(A @ powers[-1])
    rows, bounds = [], []
    for i in range(steps):
        r = np.abs(D) @ u_b
        for s in range(i):
            CA = C @ powers[i - 1 - s]
            r = r + np.abs(CA @ B) @ u_b + np.abs(CA @ F) @ w_b
        rows.append(C @ powers[i])
        bounds.append(float(plant.nu_bound) - r)
    return np.asarray(rows), xp.stack(bounds)


@dataclasses.dataclass(frozen=True)
class EllipsoidBound:
    """``[[b^2, [c, 0_{1 x psi}]], [*, P]] >= 0``: ``|c x| <= b`` on ``eta^T P eta <= 1``, as
    an LMI function of ``(v, (c, b))`` (``c`` of shape ``(1, n)``); ``region_j`` and ``range``
    LMIs share it, hence one compiled linearisation (:class:`~jaxverify.sdp.solve.LMI`)."""

    psi: int

    def __call__(self, v, args):
        row, bound = args
        row = jnp.hstack([row, jnp.zeros((1, self.psi), row.dtype)])
        P = v["P"]
        corner = jnp.reshape(bound ** 2, (1, 1)).astype(P.dtype)
        return jnp.block([[corner, row], [row.T, P]])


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
    P = take(d, {"P": ((struct.z, struct.z), "pd")}, ("P",))["P"]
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
    P = take(d, {"P": ((struct.z, struct.z), "pd")}, ("P",))["P"]
    C_Gamma = jnp.atleast_2d(jnp.asarray(C_Gamma))
    if C_Gamma.shape[1] != struct.n:
        raise ShapeError(f"expected C_Gamma with {struct.n} columns, got shape {tuple(C_Gamma.shape)}")
    v = C_Gamma.shape[0]
    bounds = _bound_vector(nu_bound, v, "nu_bound")
    names = range_names(v)
    return _ellipsoid_lmis(P, C_Gamma, bounds, struct.psi, names)


def validity_lmis(struct: Any, loop: Any, model: Any, *,
                  steps: int) -> tuple[list[LMI], tuple[str, ...], dict]:
    """``region_j``, ``range`` and (``steps > 1``) ``range[step=i]``, all ``>= 0`` nonstrict.

    Args:
        steps: how many steps after a sampling instant must keep ``|nu| <= nu_bound``
            (``vartheta_u``; 1: at the sampling instants only, as the paper's code).

    Returns:
        The LMIs, the reasons (the intersample gap when it cannot be closed), and info.
    """
    W1 = array_module(model.W1).asarray(model.W1, np.float64)
    if is_concrete(model.p_bar):
        p_bar = np.broadcast_to(np.asarray(model.p_bar, np.float64), (W1.shape[0],))
        if W1.shape != (struct.widths[0], struct.n) or not np.all(p_bar > 0):
            region_lmis({"P": jnp.eye(struct.z)}, struct, W1, p_bar)  # raises the specific error
    else:  # traced (certified training): a traced problem is never a certificate's
        p_bar = jnp.broadcast_to(model.p_bar, (W1.shape[0],))
    bound = EllipsoidBound(struct.psi)
    lmis = [LMI(f"region_{j + 1}", bound, False, ">=0", (W1[j:j + 1], p_bar[j]))
            for j in range(struct.widths[0])]
    plant = loop.plant
    if plant.nu_bound is None:
        reason = ("plant.nu_bound is None: the plant IQC is assumed to hold globally "
                  "(not checked)")
        return lmis, (reason,), {"intersample_steps": 0}
    w_b = omega_bound(plant)
    reasons: tuple[str, ...] = ()
    if steps > 1 and w_b is None:
        reasons, steps = (GAP_INTERSAMPLE + " (no bound on |omega| known for plant.theta)",), 1
    rows, bounds = intersample_bounds(plant, steps, model.u_bound, w_b or 0.0)
    if is_concrete(bounds) and np.any(np.asarray(bounds) <= 0):
        i = int(np.argwhere(np.asarray(bounds) <= 0)[0, 0])
        raise SettingError(
            f"expected vartheta_max <= {i}: after {i} held steps the input and the plant "
            f"nonlinearity alone may move nu by {float(plant.nu_bound) - bounds[i].min():.3g} "
            f">= nu_bound = {plant.nu_bound:g}")
    for i in range(steps):
        for r, key in enumerate(range_names(rows[i].shape[0])):
            name = key if i == 0 else f"{key}[step={i}]"
            lmis.append(LMI(name, bound, False, ">=0", (rows[i][r:r + 1], bounds[i][r])))
    info = {"intersample_steps": steps, "omega_bound": w_b,
            "range_bounds": np.asarray(bounds).tolist() if is_concrete(bounds) else None}
    return lmis, reasons, info


def range_names(v: int) -> list[str]:
    """Names of the range LMIs of ``v`` rows of ``C_Gamma``: ``range`` or ``range_1 .. range_v``."""
    return ["range"] if v == 1 else [f"range_{i + 1}" for i in range(v)]


def precision_check(loop: Any) -> tuple[str, ...]:
    """A reason when the plant's matrices are float32: a plant built outside
    ``jax.enable_x64`` (``jaxverify.load_system`` or ``Plant`` there) holds rounded values, and
    a certificate computed for them is not one for the system it records, whose re-check
    rebuilds the float64 plant (DESIGN: float64 for everything that feeds a certificate)."""
    plant = loop.plant
    names = ("A_Gamma", "B_Gamma", "F_Gamma", "C_Gamma", "D_Gamma")
    rounded = [k for k in names if is_concrete(getattr(plant, k))
               and np.asarray(getattr(plant, k)).dtype == np.float32]
    if not rounded:
        return ()
    return (f"the plant's {', '.join(rounded)} are float32, rounded from the system's values "
            f"(the plant, or the system file, was built outside jax.enable_x64): the "
            f"certificate would hold for the rounded plant only; build it inside "
            f"jax.enable_x64(True)",)


def iqc_check(loop: Any) -> tuple[dict, tuple[str, ...]]:
    """The IQC blocks' parameters and whether they are valid for the plant's nonlinearity.

    With the nonlinearity's facts (:mod:`jaxverify.nonlinearities`) on ``|nu| <= nu_bound``: an
    off-by-one block needs ``[m_s, l_s]`` to contain the slope range (for ``x - sin x``,
    ``[0, 1 - cos phi]``), a sector block its sector to contain the nonlinearity's sector (DESIGN
    item 2); any other block, or the off-by-one IQC of a nonlinearity known only by its sector,
    is a reason.
    """
    iqc, plant = loop.iqc, loop.plant
    D, M = np.asarray(iqc.D_Phi, np.float64), np.asarray(iqc.M_Theta, np.float64)
    names = iqc.names or ("iqc",) * len(iqc.blocks or (iqc.kappa,))
    facts = nonlinearity_facts(plant.theta)
    known = facts is not None and plant.nu_bound is not None
    phi = float(plant.nu_bound) if plant.nu_bound is not None else None
    slope = facts.slope(phi) if known else None
    sector = facts.sector(phi) if known else None
    blocks, reasons, row = [], [], 0
    for name, size in zip(names, iqc.blocks or (iqc.kappa,)):
        entry: dict[str, Any] = {"name": name, "rows": size}
        if name == "off_by_one" and size == 2 and D.shape[1] == 1:
            l_s, m_s = float(D[row, 0]), float(-D[row + 1, 0])
            entry.update(l_s=l_s, m_s=m_s)
            if known and slope is None:
                reasons.append(f"off-by-one IQC for {facts.name}, which is known only by its "
                               f"sector: Lemma 8 needs slope bounds")
            elif known:
                entry["filter"] = ("slope" if math.isclose(l_s, slope[1], rel_tol=1e-9) else
                                   "sector" if math.isclose(l_s, sector[1], rel_tol=1e-9) else
                                   "custom")
                if l_s < slope[1] * (1 - IQC_TOL) or m_s > slope[0] + IQC_TOL:
                    reasons.append(
                        f"off-by-one IQC filter with [m_s, l_s] = [{m_s:g}, {l_s:g}], which does "
                        f"not contain the slope range [{slope[0]:g}, {slope[1]:g}] of {facts.name} "
                        f"on |x| <= {phi:g} (Lemma 8 needs the slope; DESIGN item 2)"
                        + _FLOAT32_HINT * (np.asarray(iqc.D_Phi).dtype == np.float32))
        elif name == "sector" and size == 2:
            s, p = float(M[row, row + 1]), float(-M[row, row] / 2)  # lower + upper, lower*upper
            disc = math.sqrt(max(s * s - 4 * p, 0.0))
            lower, upper = (s - disc) / 2, (s + disc) / 2
            entry.update(lower=lower, upper=upper)
            if known and (lower > sector[0] + IQC_TOL or upper < sector[1] * (1 - IQC_TOL)):
                reasons.append(f"sector IQC [{lower:g}, {upper:g}] does not contain the sector "
                               f"[{sector[0]:g}, {sector[1]:g}] of {facts.name} on |x| <= {phi:g}"
                               + _FLOAT32_HINT * (np.asarray(iqc.M_Theta).dtype == np.float32))
        elif known:
            reasons.append(f"IQC block {name!r} ({size} rows) is not checked against the facts "
                           f"of {facts.name}: the proof relies on it holding")
        blocks.append(entry)
        row += size
    if not known:
        reasons.append("IQC validity for this plant's nonlinearity is not checked (only "
                       "those of jaxverify.systems.NONLINEARITIES with a nu_bound are)")
    return {"iqc": blocks}, tuple(reasons)
