"""The generalized sector condition of the input saturation (``saturation="generalized"``).

The local sector of ``sat`` (DESIGN item 5) needs ``|v| <= u_bar`` for the network's output
``v`` on the whole region, and gives ``sat(v) / v in [u_max / u_bar, 1]``: the larger the region,
the weaker the controller the proof must allow for. The generalized sector condition of
Gomes da Silva and Tarbouriech (IEEE TAC 50(1), 2005, "Antiwindup design with guaranteed
regions of stability: an LMI-based approach", Lemma 1; also in Tarbouriech et al., *Stability
and Stabilization of Linear Systems with Saturating Actuators*, Springer 2011) lets the
weakest controller be any linear one instead. For the dead zone ``psi(v) = v - sat(v)`` and any
``w``,

    |v - w| <= u_max   implies   psi(v) (psi(v) - w) <= 0

(``|v| <= u_max``: ``psi = 0``; ``v > u_max``: ``psi = v - u_max > 0`` and ``psi - w <= 0``;
``v < -u_max`` likewise). With ``w = (1 - alpha) v + G x(k_q)`` for each input channel, ``tau >= 0``
the multiplier of the channel's sector in (dnnqc) and the variables ``sat_a = tau alpha``,
``sat_G = tau G``, the quadratic constraint

    2 (v - u) (tau u - sat_a v + sat_G x(k_q)) >= 0                     (gs1)

holds (``u = sat(v)``, ``v - u = psi``) wherever

    |sat_a v - sat_G x(k_q)| <= tau u_max.                              (gs2)

(gs1) is affine in the variables (:func:`generalized_sector_term`, added to (ma1) with the sector
``[0, 1]`` of ``sat``, which holds globally). ``sat_a = tau u_max / u_bar``, ``sat_G = 0`` is the
local sector; ``sat_a = 0`` leaves the proof with the linear controller ``u = -G x(k_q)`` as the
weakest. (gs2) must hold at every held state, which lies in the ellipsoid ``eta^T P eta <= 1``
and in the region ``|W_1 x| <= p_bar`` (the region LMIs). On the region,
``a_lower x + b_lower <= v <= a_upper x + b_upper`` (:func:`~jaxverify.bounds.output_linear_bounds`),
so with ``sat_a >= 0`` (gs2) follows from

    |(sat_a a_upper - sat_G) x| <= tau u_max - sat_a b_upper,
    |(sat_a a_lower - sat_G) x| <= tau u_max + sat_a b_lower            (gs3)

on the ellipsoid, i.e. ``[[b^2, [c, 0]], [*, P]] >= 0`` for each (``c``, ``b``) of (gs3). Both
``c`` and ``b`` are affine in the variables, ``b^2`` is not; since ``b^2 >= 2 b0 b - b0^2`` for
any ``b0``, the LMIs ``[[2 b0 b - b0^2, [c, 0]], [*, P]] >= 0`` (:class:`GeneralizedSectorBound`)
imply (gs3) (and ``b >= b0 / 2 > 0``). The certificate records ``b0`` (``settings
["saturation_b0"]``); :func:`~jaxverify.certificates.event_triggered.certify_event_triggered`
re-solves with ``b0`` at the last solution's ``b`` until the objective settles (the
convex-concave procedure: each round's problem contains the previous round's solution).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import array_module, is_concrete
from jaxverify.bounds import output_linear_bounds_jit
from jaxverify.certificates.structure import sym
from jaxverify.errors import SettingError
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.exported import stored_call

B0_START = 0.1
"""``b0`` of a problem built without one (in the units of ``tau u_max``)."""
B0_STARTS = (B0_START, 0.01, 1.0)
"""The first round's ``b0`` values :func:`solve_rounds` tries, in order, until one is verified."""
ROUNDS = 8
"""Default most solves of :func:`solve_rounds`."""
MAX_ROUNDS = 50
ROUNDS_RTOL = 1e-3
""":func:`solve_rounds` stops once a round improves the objective by less than this."""


def check_b0(b0: Any, m: int):
    """``saturation_b0``: one positive number per input channel (a number is broadcast); a
    traced value (certified training) passes unchecked."""
    if isinstance(b0, jax.core.Tracer):
        return jnp.broadcast_to(b0, (m,))
    try:
        out = np.broadcast_to(np.asarray(b0, np.float64), (m,)).copy()
    except (TypeError, ValueError):
        raise SettingError(f"expected saturation_b0 a positive number or {m} of them, got "
                           f"{b0!r}") from None
    if not np.all(np.isfinite(out)) or np.any(out <= 0):
        raise SettingError(f"expected saturation_b0 > 0 (the linearisation point of (gs3)), "
                           f"got {out.tolist()}")
    return out


def generalized_sector_term(struct: Any, G3, sat_a, sat_G, L_held):
    """(gs1)'s part beyond the sector ``[0, 1]`` of ``sat``, as a quadratic form of zeta:
    ``Sym((v - u)^T (-Diag(sat_a) v + sat_G x(k_q)))``.

    ``G3 = Col(p, m)`` maps zeta to the pre-activations and activations of (dnnqc), the
    saturation being the last ``m`` of each; ``L_held`` selects ``x(k_q)``.
    """
    a, m = struct.a, struct.m
    v, u = G3[a - m:a], G3[2 * a - m:2 * a]
    return sym((v - u).T @ (-jnp.diag(sat_a) @ v + sat_G @ L_held))


@dataclasses.dataclass(frozen=True)
class GeneralizedSectorBound:
    """One LMI of (gs3) for input channel ``channel``: ``[[2 b0 b - b0^2, [c, 0_psi]], [*, P]]
    >= 0`` with ``c = sat_a a - sat_G``, ``b = tau u_max - sign sat_a off`` (``sign`` +1 for the
    upper line, -1 for the lower), ``tau`` the saturation's entry of ``gamma``.
    ``args = (a, off, sign, u_max, b0)``."""

    psi: int
    a: int
    m: int
    channel: int

    def __call__(self, v, args):
        a_row, off, sign, u_max, b0 = args
        c = self.channel
        tau = v["gamma"][self.a - self.m + c]
        row = v["sat_a"][c] * a_row - v["sat_G"][c]
        b = tau * u_max - sign * v["sat_a"][c] * off
        row = jnp.hstack([row, jnp.zeros((self.psi,), row.dtype)])[None, :]
        corner = jnp.reshape(2.0 * b0 * b - b0 ** 2, (1, 1))
        return jnp.block([[corner, row], [row.T, v["P"]]])


def generalized_sector_lmis(struct: Any, net: Any, model: Any, b0: Any) -> tuple[list[LMI], dict]:
    """The LMIs of (gs3) (``gs_upper``, ``gs_lower``; ``[c]`` per channel when ``m > 1``) and
    the facts behind them (the output lines on the region and ``b0``, JSON-able when concrete,
    for ``settings``). jnp in the
    weights and the radii: certified training differentiates through the lines."""
    b0 = check_b0(b0, struct.m)
    if array_module(net, model.p_bar) is jnp:
        lines = output_linear_bounds_jit(net, jnp.asarray(model.p_bar, jnp.float64))
        a_lo, b_lo, a_hi, b_hi = (jnp.asarray(t, jnp.float64) for t in lines)
    else:  # a stored export where the CLI keeps them (sdp.exported), then NumPy
        lines = stored_call(output_linear_bounds_jit, (net, np.asarray(model.p_bar, np.float64)),
                            "jaxverify.bounds.output_linear_bounds")
        a_lo, b_lo, a_hi, b_hi = (np.asarray(t, np.float64) for t in lines)
    lmis, u_max = [], float(net.u_max)
    for c in range(struct.m):
        tag = "" if struct.m == 1 else f"[{c}]"
        fn = GeneralizedSectorBound(struct.psi, struct.a, struct.m, c)
        lmis.append(LMI(f"gs_upper{tag}", fn, False, ">=0", (a_hi[c], b_hi[c], 1.0, u_max,
                                                               b0[c])))
        lmis.append(LMI(f"gs_lower{tag}", fn, False, ">=0", (a_lo[c], b_lo[c], -1.0, u_max,
                                                               b0[c])))
    concrete = all(is_concrete(t) for t in (a_lo, b_lo, a_hi, b_hi))
    info = {"output_lines": {name: np.asarray(t).tolist() for name, t in
                             (("a_lower", a_lo), ("b_lower", b_lo), ("a_upper", a_hi),
                              ("b_upper", b_hi))} if concrete else None,
            "saturation_b0": np.asarray(b0).tolist() if is_concrete(b0) else None}
    return lmis, info


def next_b0(variables: Any, settings: Any, u_max: float) -> np.ndarray:
    """The next round's ``b0``: the smaller ``b`` of (gs3)'s two lines at the solution, per
    channel (``settings["output_lines"]`` as :func:`generalized_sector_lmis` records them)."""
    lines = settings["output_lines"]
    sat_a = np.atleast_1d(np.asarray(variables["sat_a"], np.float64))
    tau = np.asarray(variables["gamma"], np.float64)[-sat_a.size:]  # the saturation's entries
    b = np.minimum(tau * u_max - sat_a * np.asarray(lines["b_upper"]),
                   tau * u_max + sat_a * np.asarray(lines["b_lower"]))
    return np.maximum(b, 1e-12)


def check_rounds(rounds: Any) -> int:
    """``saturation_rounds`` as an integer in ``[1, MAX_ROUNDS]``, else :class:`SettingError`."""
    rounds = int(rounds)
    if not 1 <= rounds <= MAX_ROUNDS:
        raise SettingError(f"expected saturation_rounds in [1, {MAX_ROUNDS}], got {rounds}")
    return rounds


def solve_rounds(solve_at: Callable[[Any], Any], u_max: float, b0: Any = None, *,
                 rounds: int = ROUNDS, rtol: float = ROUNDS_RTOL):
    """The convex-concave procedure of (gs3): ``solve_at(b0)`` (a certificate), then again at
    the solution's ``b`` (:func:`next_b0`) until the objective improves by less than ``rtol``
    (relative) or after ``rounds`` solves. Without ``b0``, the first round tries
    :data:`B0_STARTS` until one is verified.

    Returns:
        The verified certificate with the smallest objective (else the first round's), its
        ``solver["saturation_rounds"]`` listing every round (``b0``, status, objective) and its
        ``timings`` summed over all of them.
    """
    rounds = check_rounds(rounds)
    history, certs = [], []

    def run(point):
        cert = solve_at(point)
        history.append({"b0": np.asarray(point, np.float64).tolist(),
                        "status": cert.status.value, "objective": cert.objective})
        certs.append(cert)
        return cert

    starts = B0_STARTS if b0 is None else (b0,)
    for point in starts:
        best = run(point)
        if best.verified or len(certs) >= rounds:
            break
    while best.verified and len(certs) < rounds:
        cert = run(next_b0(best.variables, best.settings, u_max))
        if not cert.verified:
            break
        improved = cert.objective < best.objective - rtol * abs(best.objective)
        if cert.objective < best.objective:
            best = cert
        if not improved:
            break
    solver = {**best.solver, "saturation_rounds": history}
    return dataclasses.replace(best, solver=solver, timings=summed_timings(certs))


def weakest_controller(cert: Any) -> list[dict] | None:
    """What a verified certificate with the generalized saturation allows the applied input to
    be, per input channel: ``u = alpha v - G x(k_q)`` with ``alpha = sat_a / tau`` and
    ``G = sat_G / tau`` of (gs1), and ``premise``, the largest ``|alpha v - G x|`` that (gs3)
    bounds on the ellipse (CROWN's lines plus ``max c x`` over ``eta^T P eta <= 1``), as a
    fraction of ``u_max``: at most 1, and near 1 where the premise binds. ``alpha`` near 0 says
    that the lines do not enter (gs3), the weakest controller being the linear ``-G x``.
    None for other certificates, or where the file lacks what this needs.

    Returns:
        One ``{"alpha", "G", "premise"}`` per channel.
    """
    st, v = cert.settings, cert.variables
    if not cert.verified or st.get("saturation_mode") != "generalized":
        return None
    try:
        lines = st["output_lines"]
        sat_a = np.atleast_1d(np.asarray(v["sat_a"], np.float64))
        sat_G = np.asarray(v["sat_G"], np.float64).reshape(sat_a.size, -1)
        tau = np.asarray(v["gamma"], np.float64)[-sat_a.size:]
        n = sat_G.shape[1]
        P_inv = np.linalg.inv(np.asarray(v["P"], np.float64))[:n, :n]
        u_max = float(st["u_max"])
        out = []
        for c in range(sat_a.size):
            reach = []
            for key, sign in (("upper", 1.0), ("lower", -1.0)):
                row = sat_a[c] * np.asarray(lines[f"a_{key}"], np.float64)[c] - sat_G[c]
                off = float(np.asarray(lines[f"b_{key}"], np.float64)[c])
                reach.append(np.sqrt(max(float(row @ P_inv @ row), 0.0)) + sign * sat_a[c] * off)
            out.append({"alpha": float(sat_a[c] / tau[c]), "G": (sat_G[c] / tau[c]).tolist(),
                        "premise": float(max(reach) / (tau[c] * u_max))})
    except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError,
            np.linalg.LinAlgError):
        return None
    return out if all(np.isfinite(w["premise"]) for w in out) else None


def weakest_controller_text(cert: Any) -> str | None:
    """:func:`weakest_controller` as a phrase (``u = 2.6e-05 v - [0.771, 0.143] x(k_q), its
    premise at 99.9 % of u_max on the ellipse``; channels joined by ``; ``), or None."""
    rows = weakest_controller(cert)
    if rows is None:
        return None
    return "; ".join(f"u = {w['alpha']:.2g} v - [{', '.join(f'{g:.3g}' for g in w['G'])}] "
                     f"x(k_q), its premise at {100 * w['premise']:.1f} % of u_max on the ellipse"
                     for w in rows)


def summed_timings(certs) -> dict:
    """Build, solve and check seconds and the number of solves, summed over ``certs``."""
    timings = {key: float(sum(c.timings.get(key, 0.0) for c in certs))
               for key in ("build_s", "solve_s", "check_s")}
    timings["solves"] = int(sum(c.timings.get("solves", 1) for c in certs))
    return timings
