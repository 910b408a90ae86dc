"""Proof trace of Theorem 1: every inequality its proof relies on, along one simulated trajectory.

A Theorem 1 certificate claims that ``V = eta^T P eta`` stays ``<= 1`` at the sampling instants
and that the state converges, for every ``x0`` in its ellipse (``alpha(0) = 0``, ``xi(0) = 0``).
When a simulation contradicts the claim, :func:`proof_trace_event_triggered` says which step of
the proof (Section 3.3, (81)-(87), (j1), Lemma 1, Remark 1) fails first on that trajectory.

The trajectory is simulated here in NumPy float64 from (sys), (fil) and (dnn) directly (not
from ``Loop.A``.. nor from the certificate modules), with the trigger rule of
:mod:`jaxverify.simulate` re-implemented step by step. A trajectory is a dict of arrays
(:func:`simulate`); a *window* ``[theta_j, theta_{j+1})`` with last transmission ``k_q`` is the
same dict with the scalars ``tj``, ``tj1``, ``kq`` added, on which :func:`zeta`,
:func:`omega_wirtinger` and :func:`wirtinger_rhs` evaluate the quantities the proof names.

Sign convention of every check: a value ``> 0`` means violated; values are ``lhs - rhs`` of
the inequality ``lhs <= rhs`` minus a tolerance :data:`RTOL` times the magnitude of the terms
(NaN where a check is not evaluated at that step).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.activations import get_activation, saturation
from jaxverify.certificates.problem import (
    check_vartheta,
    setup,
)
from jaxverify.certificates.structure import iqc_multiplier
from jaxverify.certificates.theorem1 import Theorem1Structure, theorem1_parts
from jaxverify.errors import SettingError, ShapeError

RTOL = 1e-9
"""Relative tolerance of every check (times the sum of the magnitudes of its terms)."""

CHECKS = ("lemma1_region", "input_uu", "sector_qc_85", "iqc_range", "iqc_sum", "alpha_nonneg",
          "summation_82", "summation_83", "per_step_86", "V_sampling")
"""Check names: premises first, then the proof's steps, then its conclusion; ``first_failure``
breaks ties at one step in this order."""


VARIABLES = ("P", "T1", "T2", "R", "N1", "N2", "gamma", "Xi1", "Xi2", "lam")


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def sq(v, M) -> float:
    """``||v||^2_M = v^T M v``."""
    return float(v @ M @ v)


def _absq(v, M) -> float:
    """``|v|^T |M| |v|``: the magnitude of the terms of ``v^T M v`` (for the tolerance)."""
    return float(np.abs(v) @ np.abs(M) @ np.abs(v))


def model_forward(weights, activations, x):
    """(dnn3) bias-free: ``(p, m, out)`` with ``p``, ``m`` every activation layer stacked."""
    ps, ms, h = [], [], x
    for W, act in zip(weights[:-1], activations):
        p = W @ h
        h = _np(act(p))
        ps.append(p)
        ms.append(h)
    return np.concatenate(ps), np.concatenate(ms), weights[-1] @ h


def simulate(loop, weights, activations, x0, xi0, steps: int, rule: Callable, state=None,
             u_max=None) -> dict:
    """``steps`` steps of (sys), (fil) under the held input (aaug), in NumPy float64.

    At each ``k`` the rule decides ``(transmit, state) = rule(k, x(k), x(k_q), state)``
    (``x(k_q) = x0`` before the first transmission); the network (``weights``, one activation
    per layer in ``activations``) is evaluated at the held state, ``u`` is its output clipped
    to ``u_max`` (None: no clip), ``omega = theta(nu)`` with the plant's true nonlinearity.

    Returns:
        ``x, xi, eta`` of ``steps + 1`` rows; ``omega, r, p, m, u, u_model, x_held`` (``p``,
        ``m``, ``u_model``: the modelled network at the held state, ``u`` the applied input),
        ``last_tx`` (``k_q`` at each k), ``transmitted`` and ``state`` (the rule's state after
        step k) of ``steps`` rows.
    """
    with jax.enable_x64(True):  # the plant's theta is a JAX function: keep it in float64
        pl, fl = loop.plant, loop.iqc
        AG, BG, FG, CG, DG = (_np(getattr(pl, k)) for k in ("A_Gamma", "B_Gamma", "F_Gamma",
                                                             "C_Gamma", "D_Gamma"))
        AP, BP, FP, CP, DP, GP = (_np(getattr(fl, k)) for k in ("A_Phi", "B_Phi", "F_Phi", "C_Phi",
                                                                "D_Phi", "G_Phi"))
        weights = [_np(w) for w in weights]
        x, xi = [_np(x0)], [_np(xi0)]
        rec = {k: [] for k in ("omega", "r", "p", "m", "u", "u_model", "x_held", "last_tx",
                               "transmitted", "state")}
        kq, held = 0, None
        for k in range(steps):
            transmit, state = rule(k, x[k], x[kq], state)
            transmit = bool(transmit) or k == 0  # the first transmission is at k = 0
            if transmit:
                kq = k
                p, mv, out = model_forward(weights, activations, x[k])
                held = (p, mv, out, out if u_max is None else np.clip(out, -u_max, u_max))
            p, mv, u_model, u = held
            nu = CG @ x[k] + DG @ u
            omega = _np(pl.theta(nu))  # Theta of (un)
            rec["r"].append(CP @ xi[k] + DP @ nu + GP @ omega)  # (fil)
            x.append(AG @ x[k] + BG @ u + FG @ omega)  # (sys)
            xi.append(AP @ xi[k] + BP @ nu + FP @ omega)
            for key, val in (("omega", omega), ("p", p), ("m", mv), ("u", u), ("u_model", u_model),
                             ("x_held", x[kq]), ("last_tx", kq), ("transmitted", transmit),
                             ("state", state)):
                rec[key].append(val)
        out = {k: (v if k == "state" else np.array(v)) for k, v in rec.items()}
        out["x"], out["xi"] = np.array(x), np.array(xi)
        out["eta"] = np.hstack([out["x"], out["xi"]])
        return out


def event_rule(Xi1, Xi2, eps1, eps2, mu, g, vartheta: int, alpha_update: str = "reset"):
    """The rule of :class:`~jaxverify.triggers.DynamicEventTrigger` as in :mod:`jaxverify.simulate`:
    checks at ``k = 0, vartheta, ..``; (asl), (as2), (as3), (ets1). State ``(alpha(theta_j),
    alpha(theta_{j+1}), and the magnitudes of the terms of each)``; start with ``(0, 0, 0, 0)``."""
    Xi1, Xi2 = _np(Xi1), _np(Xi2)

    def rule(k, x, x_hat, state):
        a_cur, a_next, s_cur, s_next = state
        if k % vartheta:
            return False, (a_cur, a_next, s_cur, s_next)
        beta = eps1 * sq(x, Xi1) + eps2 * sq(x_hat, Xi1) - sq(x - x_hat, Xi2)  # (as2)
        transmit = k == 0 or a_next + g * beta < 0  # (asl), (ets1)
        if transmit and (k == 0 or alpha_update == "reset"):
            beta = (eps1 + eps2) * sq(x, Xi1)  # beta after the error reset (DESIGN item 8)
        upd = (1.0 - mu) * a_next + beta  # (as3)
        return transmit, (a_next, upd, s_next, abs((1.0 - mu) * a_next) + abs(beta))

    return rule


def y(tr, s):
    """``y(s) = x(s+1) - x(s)``."""
    return tr["x"][s + 1] - tr["x"][s]


def zeta(tr, k):
    """zeta(k) from its definition (proof of Theorem 1) on the window ``tr["tj"], tr["tj1"],
    tr["kq"]``: ``Col(eta_k, m_k, omega_k, x_tj, x_tj1, mean_{tj..k} x, mean_{k..tj1} x, x_kq)``."""
    x, tj, tj1 = tr["x"], tr["tj"], tr["tj1"]
    return np.concatenate([
        tr["eta"][k], tr["m"][k], tr["omega"][k], x[tj], x[tj1],
        x[tj : k + 1].mean(axis=0), x[k : tj1 + 1].mean(axis=0), x[tr["kq"]],
    ])


def omega_wirtinger(tr, a, b, factor=2.0):
    """Col(x_b - x_a, x_b + x_a - factor * mean_{a..b} x): the Omega of (82)/(83)."""
    x = tr["x"]
    return np.concatenate([x[b] - x[a], x[b] + x[a] - factor * x[a : b + 1].mean(axis=0)])


def _TT(T):
    """``T_i = Diag(T_i, 3 T_i)`` of (82), (83)."""
    return np.block([[T, 0 * T], [0 * T, 3 * T]])


def _wirtinger_terms(tr, k, N1, N2, T1, T2, ze, factor):
    """Per (82), (83): ``(tau zeta^T N T^-1 N^T zeta, 2 zeta^T N Omega, their magnitude)``."""
    tj, tj1, out = tr["tj"], tr["tj1"], []
    for N, T, tau, om in ((N1, T1, k - tj, omega_wirtinger(tr, tj, k, factor)),
                          (N2, T2, tj1 - k, omega_wirtinger(tr, k, tj1, factor))):
        v = N.T @ ze
        quad = tau * v @ np.linalg.solve(_TT(T), v)
        out.append((quad, 2.0 * ze @ N @ om, abs(quad) + 2.0 * np.abs(ze) @ np.abs(N) @ np.abs(om)))
    return out


def wirtinger_rhs(tr, k, N1, N2, T1, T2, ze, factor=2.0):
    """Right sides of (82), (83) with Omega from the trajectory, N_i of size nbar x 2n."""
    return [q + b for q, b, _ in _wirtinger_terms(tr, k, N1, N2, T1, T2, ze, factor)]


def _excess(lhs, rhs, scale):
    """``lhs - rhs - RTOL * scale``: > 0 iff ``lhs <= rhs`` fails beyond the tolerance."""
    return lhs - rhs - RTOL * scale


@dataclasses.dataclass(frozen=True, eq=False)
class ProofTrace:
    """Outcome of :func:`proof_trace_event_triggered`.

    Attributes:
        checks: name (:data:`CHECKS`) -> ``(K,)`` values at ``k = 0 .. K-1`` (``K``: ``steps``
            rounded up to whole sampling intervals), ``> 0`` violated, NaN not evaluated.
        first_failure: ``(name, k, value)`` of the earliest violation (ties: :data:`CHECKS`
            order), or None.
        vartheta, profile: the sampling interval and the certificate's profile.
        eta, u, alpha, transmitted, V: the trajectory (``eta``, ``V = eta^T P eta``: K + 2 rows;
            ``u``, ``alpha`` in force, ``transmitted``: K + 1 rows).
    """

    checks: Mapping[str, np.ndarray]
    first_failure: tuple[str, int, float] | None
    vartheta: int
    profile: str
    eta: np.ndarray
    u: np.ndarray
    alpha: np.ndarray
    transmitted: np.ndarray
    V: np.ndarray


def first_failure(checks: Mapping[str, np.ndarray]):
    """``(name, k, value)`` of the earliest value > 0 (ties in :data:`CHECKS` order), or None."""
    best = None
    for name in CHECKS:
        bad = np.flatnonzero(checks[name] > 0)
        if bad.size and (best is None or bad[0] < best[1]):
            best = (name, int(bad[0]), float(checks[name][bad[0]]))
    return best


def _setup(cert, loop, net, sectors):
    st = cert.settings
    if cert.scheme != "event_triggered":
        raise SettingError(f"expected an event_triggered certificate, got {cert.scheme!r}")
    if st.get("saturation_mode") == "generalized":
        raise SettingError("expected a certificate with saturation 'model' or 'ignore', got "
                           "'generalized': its proof trace (the (gs1) term) is not built")
    if missing := [v for v in VARIABLES if v not in cert.variables]:
        raise SettingError(f"expected the certificate's variables, missing {missing}")
    if st.get("sectors") == "caller" and sectors is None:
        raise SettingError("the certificate was solved with caller-supplied sectors; expected "
                           "them again as sectors=(rho, sigma)")
    if list(net.widths) != list(st["widths"]) or net.u_max != st["u_max"]:
        raise SettingError(f"expected the certified network (widths {st['widths']}, u_max "
                           f"{st['u_max']}), got widths {list(net.widths)}, u_max {net.u_max}")
    su = setup(loop, net, Theorem1Structure, delta_rho=st["delta_rho"], delta_sigma=st["delta_sigma"],
                   profile=cert.profile, saturation=st.get("saturation_mode", "model"),
                   sectors=sectors)
    if su.struct.a != np.size(cert.variables["gamma"]):
        raise ShapeError(f"expected gamma of shape ({su.struct.a},), got "
                         f"{np.shape(cert.variables['gamma'])}")
    return su


def proof_trace_event_triggered(cert, loop, net, x0, vartheta: int, steps: int, *,
                                sectors=None) -> ProofTrace:
    """Simulate the certificate's loop exactly and evaluate each inequality of Theorem 1's proof.

    At each step ``k`` of the window ``[theta_j, theta_{j+1})`` (``theta_j`` the multiples of
    ``vartheta``, ``k_q`` the last transmission, ``tau = k - theta_j``, ``tau' = theta_{j+1} - k``):

    * ``lemma1_region``: ``|W_1 x(k_q)| <= p_bar`` (Lemma 1's premise, ``p_bar = delta_rho``);
    * ``input_uu``: applied input = modelled input, (uu) (fails on an unmodelled saturation);
    * ``sector_qc_85``: ``(sigma_i dp_i - dm_i)(dm_i - rho_i dp_i) >= 0`` for every neuron i,
      the terms of (85), (dnnqc), at the held state;
    * ``iqc_range``: ``|nu(k)| <= phi``; ``iqc_sum``: ``sum_{s<=k} r^T blockdiag(lam_b M_b) r
      >= 0`` (iqc); ``alpha_nonneg``: ``alpha(k) >= 0`` (Remark 1);
    * ``summation_82``, ``summation_83``: (82), (83) with the certificate's N_i, T_i and the
      profile's Omega (factor 2 "sound", 1 "paper");
    * ``per_step_86``: ``zeta^T (G + tau (amalg_1 + N_1 T_1^-1 N_1^T) + tau' (amalg_2 +
      N_2 T_2^-1 N_2^T)) zeta <= 0``, (87): the left side of (86) as the proof bounds it;
    * ``V_sampling``, at ``k = theta_{j+1} - 1`` only: ``V(theta_{j+1}) <= 1`` and (j1), the sum
      of (86) over the window without the QC term: ``V + vartheta alpha`` at ``theta_{j+1}``
      plus the window's IQC sum ``<=`` ``V + vartheta alpha`` at ``theta_j``.

    Args:
        cert: an event-triggered :class:`~jaxverify.certificates.result.Certificate`.
        loop, net: the loop and the (bias-free) network it certifies.
        x0: ``(n,)`` initial state in the ellipse; ``xi(0) = 0``, ``alpha(0) = 0``.
        vartheta: sampling interval in ``[vartheta_min, vartheta_max]``.
        steps: steps to evaluate (rounded up to a multiple of ``vartheta``).
        sectors: ``(rho, sigma)`` if the certificate was solved with caller sectors.

    Raises:
        SettingError, ShapeError: a wrong certificate, network, ``x0``, ``vartheta``, ``steps``.
    """
    with jax.enable_x64(True):
        return _trace(cert, loop, net, x0, vartheta, steps, sectors)


def _trace(cert, loop, net, x0, vartheta, steps, sectors):
    st, var = cert.settings, {k: _np(v) for k, v in cert.variables.items()}
    su = _setup(cert, loop, net, sectors)
    s, model = su.struct, su.model
    vt = check_vartheta("vartheta", vartheta)
    if not st["vartheta_min"] <= vt <= st["vartheta_max"]:
        raise SettingError(f"expected vartheta in [{st['vartheta_min']}, {st['vartheta_max']}], "
                           f"got {vt}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise SettingError(f"expected steps an int >= 1, got {steps!r}")
    x0 = _np(x0)
    if x0.shape != (s.n,):
        raise ShapeError(f"expected x0 of shape ({s.n},), got {x0.shape}")
    P = var["P"]
    if (level := sq(x0, P[:s.n, :s.n])) > 1.0 + RTOL:
        raise SettingError(f"expected x0 in the ellipse x^T P1 x <= 1, got {level:.6g}")
    acts = [get_activation(net.activation).fn] * len(net.widths)
    if model.saturation == "modelled":
        acts.append(saturation(net.u_max).fn)
    K = math.ceil(steps / vt) * vt
    rule = event_rule(var["Xi1"], var["Xi2"], st["eps1"], st["eps2"], st["mu"], st["g"], vt,
                      st.get("alpha_update", "reset"))
    tr = simulate(loop, model.weights, acts, x0, np.zeros(s.psi), K + 1, rule, (0.0,) * 4,
                  net.u_max)
    alpha, a_scale = np.array([(q[0], q[2]) for q in tr["state"]]).T
    V = np.einsum("ki,ij,kj->k", tr["eta"], P, tr["eta"])
    factor = 2.0 if cert.profile == "sound" else 1.0
    rho, sigma = _np(su.rho), _np(su.sigma)
    T1, T2, N1, N2 = var["T1"], var["T2"], var["N1"], var["N2"]
    parts = {k: _np(v) for k, v in theorem1_parts(
        {k: jnp.asarray(v) for k, v in var.items()}, s, loop, su.weights, su.rho, su.sigma,
        st["eps1"], st["eps2"], profile=cert.profile).items()}
    A1 = parts["amalg1"] + N1 @ np.linalg.solve(_TT(T1), N1.T)  # (87), i = 1
    A2 = parts["amalg2"] + N2 @ np.linalg.solve(_TT(T2), N2.T)  # (87), i = 2
    M_lam = _np(iqc_multiplier(loop.iqc.M_Theta, s.blocks, var["lam"]))
    rMr, rMr_abs = np.array([(sq(r, M_lam), _absq(r, M_lam)) for r in tr["r"][:K]]).T
    nu = tr["x"][:K] @ _np(loop.plant.C_Gamma).T + tr["u"][:K] @ _np(loop.plant.D_Gamma).T
    phi, p1, dp, dm = loop.plant.nu_bound, tr["p"][:K, :s.widths[0]], tr["p"][:K], tr["m"][:K]
    t85 = (sigma * dp - dm) * (dm - rho * dp)
    out = {
        "lemma1_region": np.max(np.abs(p1) - model.p_bar * (1 + RTOL), axis=1),
        "input_uu": np.max(np.abs(tr["u"][:K] - tr["u_model"][:K])
                           - RTOL * np.abs(tr["u_model"][:K]), axis=1),
        "sector_qc_85": np.max(_excess(-t85, 0.0, (np.abs(sigma * dp) + np.abs(dm))
                                       * (np.abs(dm) + np.abs(rho * dp))), axis=1),
        "iqc_range": (np.full(K, -np.inf) if phi is None
                      else np.max(np.abs(nu) - phi * (1 + RTOL), axis=1)),
        "iqc_sum": _excess(-np.cumsum(rMr), 0.0, np.cumsum(rMr_abs)),
        "alpha_nonneg": _excess(-alpha[:K], 0.0, a_scale[:K]),
    }
    out.update({name: np.full(K, np.nan) for name in CHECKS[CHECKS.index("summation_82"):]})
    ys = [(sq(y(tr, k), T1), sq(y(tr, k), T2)) for k in range(K)]
    for tj in range(0, K, vt):
        tj1 = tj + vt
        w = dict(tr, tj=tj, tj1=tj1, kq=int(tr["last_tx"][tj]))
        for k in range(tj, tj1):
            ze = zeta(w, k)
            l82 = -sum(ys[i][0] for i in range(tj, k))  # (82), left side
            l83 = -sum(ys[i][1] for i in range(k, tj1))  # (83), left side
            for name, lhs, (quad, bil, mag) in zip(
                    ("summation_82", "summation_83"), (l82, l83),
                    _wirtinger_terms(w, k, N1, N2, T1, T2, ze, factor)):
                out[name][k] = _excess(lhs, quad + bil, abs(lhs) + mag)
            M86 = parts["G"] + (k - tj) * A1 + (tj1 - k) * A2
            out["per_step_86"][k] = _excess(sq(ze, M86), 0.0, _absq(ze, M86))
        lhs = V[tj1] + vt * alpha[tj1] + rMr[tj:tj1].sum()  # (j1), summed (86)
        rhs = V[tj] + vt * alpha[tj]
        scale = V[tj1] + V[tj] + vt * (a_scale[tj1] + a_scale[tj]) + rMr_abs[tj:tj1].sum()
        out["V_sampling"][tj1 - 1] = max(_excess(lhs, rhs, scale),
                                         _excess(V[tj1], 1.0, max(1.0, V[tj1])))
    return ProofTrace(out, first_failure(out), vt, cert.profile, tr["eta"], tr["u"], alpha,
                      tr["transmitted"], V)
