"""Theorem 2 (ma2) against its proof, evaluated on simulated self-triggered trajectories.

The loop is simulated here, in NumPy, from (sys), (fil), (dnn) and the rule (s1), (st3), (sts1)
directly (not with ``Loop.A``.. nor the module under test). zeta-bar(k) is built from its
definition (proof of Theorem 2, below (91)) and every identity of (91)-(99), (st3), (dnnqc) is
checked by evaluating the quantities the proof names (V-bar, W-bar_1..3 from chi-bar_1,
chi-bar_2, y; S; r; p, m) along the trajectory. Where a printed matrix is wrong, the test shows
the identity failing with it (``profile="paper"``).
"""

import functools
import itertools

import jax
import numpy as np
import pytest
import scipy.linalg as sla

from jaxverify.certificates.structure import m_dnn
from jaxverify.sdp import SolverOptions
from jaxverify.certificates import build_self_triggered, certify_self_triggered
from jaxverify.certificates.theorem2 import (
    Theorem2Structure,
    decision_shapes,
    s_matrix,
    theorem2_blocks,
    theorem2_lmis,
    theorem2_parts,
    xi_tilde,
)
from jaxverify.certificates.validity import range_lmi, region_lmis
from jaxverify.sdp import spec_from_shapes
from jaxverify.errors import SettingError, ShapeError, UnsoundSettingError
from jaxverify.network import network_from_weights
from jaxverify.systems import pendulum
from jaxverify.triggers import SelfTrigger
from tests.helpers import random_instance, random_variables, small_net, spd

IDENTITY = 1e-9  # relative tolerance of an exact identity evaluated in float64
SYMMETRY = 1e-12
PSD_TOL = 1e-9  # relative: smallest eigenvalue of a matrix that must be PSD
EPS1, EPS2, S_BAR = 0.8, 0.6, 10

# inter-transmission intervals s_k of the simulated windows (k_0 = 0)
SCHEDULES = [(1, 3, 5, 2), (4, 1, 6), (10, 2), (2, 7, 1)]


def _np(x):
    return np.asarray(x, dtype=np.float64)


def net_forward(weights, x, u_max=None):
    """(dnn) bias-free with tanh; with ``u_max`` the saturation is one more layer (DESIGN item
    5): returns the model's pre-activations p, activations m (hidden + sat), and u."""
    ps, ms, h = [], [], x
    for W in weights[:-1]:
        p = W @ h
        h = np.tanh(p)
        ps.append(p)
        ms.append(h)
    u = weights[-1] @ h
    if u_max is not None:
        ps.append(u)
        u = np.clip(u, -u_max, u_max)
        ms.append(u)
    return np.concatenate(ps), np.concatenate(ms), u


def model_weights(weights, u_max):
    return list(weights) + ([np.eye(weights[-1].shape[0])] if u_max is not None else [])


_MATS = {}


def _plant_mats(loop):
    key = id(loop)
    if key not in _MATS:
        pl, fl = loop.plant, loop.iqc
        _MATS[key] = (loop, tuple(_np(getattr(pl, k)) for k in ("A_Gamma", "B_Gamma", "F_Gamma", "C_Gamma", "D_Gamma"))
                      + tuple(_np(getattr(fl, k)) for k in ("A_Phi", "B_Phi", "F_Phi", "C_Phi", "D_Phi", "G_Phi")))
    return _MATS[key][1]


def plant_step(loop, x, xi, u):
    """(sys), (fil) with omega = nu - sin(nu); returns x(k+1), xi(k+1), omega(k), r(k)."""
    AG, BG, FG, CG, DG, AP, BP, FP, CP, DP, GP = _plant_mats(loop)
    nu = CG @ x + DG @ u
    omega = nu - np.sin(nu)  # Theta of Section 5
    r = CP @ xi + DP @ nu + GP @ omega
    return AG @ x + BG @ u + FG @ omega, AP @ xi + BP @ nu + FP @ omega, omega, r


def S_of(x_pred, x_hat, Xi1, Xi2, eps1=EPS1, eps2=EPS2):
    """(st2): eps1 ||x(k_q+s)||^2_Xi1 + eps2 ||x(k_q)||^2_Xi1 - ||e(s)||^2_Xi2 (x* = 0)."""
    e = x_pred - x_hat
    return eps1 * x_pred @ Xi1 @ x_pred + eps2 * x_hat @ Xi1 @ x_hat - e @ Xi2 @ e


def simulate(loop, weights, x0, xi0, *, schedule=None, trigger=None, steps=None, u_max=None,
             policy=None):
    """ZOH self-triggered loop: u(k) = pi(x(k_q)) on [k_q, k_{q+1} - 1].

    The intervals come from ``schedule`` (s_0, s_1, ..) or from the rule (sts1) with
    ``trigger = (Xi1, Xi2, eps1, eps2, s_max)``: the largest s in [1, s_max] with S >= 0, else 1
    (predicting x(k_q + s) with the model, as :mod:`jaxverify.simulate`). ``policy(x) -> (p, m,
    u)`` replaces the network (negative control).
    """
    policy = policy or (lambda x: net_forward(weights, x, u_max))
    x, xi = [np.asarray(x0, float)], [np.asarray(xi0, float)]
    rec = {k: [] for k in ("omega", "r", "p", "m", "u")}
    kqs, k, q = [0], 0, 0
    while True:
        if schedule is not None:
            if q > len(schedule):
                break
            s = schedule[q] if q < len(schedule) else 2  # 2 more steps: y(k_{q+1}) of W-bar_3
        else:
            if k >= steps:
                break
            p, mv, u = policy(x[k])
            Xi1, Xi2, e1, e2, s_max = trigger
            xp, xip, s = x[k], xi[k], 1
            for cand in range(1, s_max + 1):
                xp, xip, _, _ = plant_step(loop, xp, xip, u)
                if S_of(xp, x[k], Xi1, Xi2, e1, e2) >= 0:
                    s = cand
        p, mv, u = policy(x[k])  # held on [k_q, k_q + s - 1]
        for _ in range(s):
            xn, xin, omega, r = plant_step(loop, x[k], xi[k], u)
            for key, val in (("omega", omega), ("r", r), ("p", p), ("m", mv), ("u", u)):
                rec[key].append(val)
            x.append(xn)
            xi.append(xin)
            k += 1
        if schedule is None or q < len(schedule):
            kqs.append(k)
        q += 1
    out = {key: np.array(v) for key, v in rec.items()}
    out["x"], out["xi"] = np.array(x), np.array(xi)
    out["eta"] = np.hstack([out["x"], out["xi"]])
    out["kqs"] = kqs
    return out


def windows(tr):
    return list(zip(tr["kqs"][:-1], tr["kqs"][1:]))


def zeta_bar(tr, kq, kq1, k):
    """zeta-bar(k) from its definition (proof of Theorem 2)."""
    x = tr["x"]
    return np.concatenate([
        tr["eta"][k], tr["m"][k], tr["omega"][k], x[kq], x[kq1],
        x[kq : k + 1].mean(axis=0), x[k : kq1 + 1].mean(axis=0),
    ])


def y(tr, s):
    return tr["x"][s + 1] - tr["x"][s]


def sq(v, M):
    return float(v @ M @ v)


def random_d(rng, struct):
    return random_variables(rng, decision_shapes(struct))


def chi(tr, kq, kq1, k):
    """chi-bar_1(k), chi-bar_2(k) of the looped function W-bar_1 (m-bar_0 read as m_0)."""
    x = tr["x"]
    m0 = np.concatenate([x[kq], x[kq1]])
    chi1 = np.concatenate([(k - kq) * m0, x[k] - x[kq], x[kq : k + 1].sum(axis=0) - x[kq]])
    chi2 = np.concatenate([(kq1 - k) * m0, x[kq1] - x[k], x[k : kq1 + 1].sum(axis=0) - x[kq1]])
    return chi1, chi2


def W1f(tr, kq, kq1, k, R):
    c1, c2 = chi(tr, kq, kq1, k)
    return 2.0 * c1 @ R @ c2


def W2f(tr, kq, kq1, k, T1):
    return (kq1 - k) * (sum(sq(y(tr, s), T1) for s in range(kq, k + 1)) - sq(y(tr, k), T1))


def W3f(tr, kq, kq1, k, T2):
    return (k - kq) * (sq(y(tr, kq1), T2) - sum(sq(y(tr, s), T2) for s in range(k, kq1 + 1)))


def omega_wirtinger(tr, a, b, factor=2.0):
    """Col(x_b - x_a, x_b + x_a - factor * mean_{a..b} x): the Omega of (92)/(93)."""
    x = tr["x"]
    return np.concatenate([x[b] - x[a], x[b] + x[a] - factor * x[a : b + 1].mean(axis=0)])


def close(a, b, scale=1.0):
    assert abs(a - b) <= IDENTITY * max(1.0, abs(a), abs(b), scale), (a, b)


def DT(T):
    return np.block([[T, 0 * T], [0 * T, 3 * T]])


def m_lam(loop, struct, lam):
    M = _np(loop.iqc.M_Theta).copy()
    owner = np.repeat(np.arange(len(struct.blocks)), struct.blocks)
    return M * (owner[:, None] == owner[None, :]) * np.asarray(lam)[owner][:, None]


_jit_blocks = jax.jit(theorem2_blocks, static_argnums=(0, 3))


def _both_impl(d, struct, loop, weights, rho, sigma, sbar, profile):
    parts = theorem2_parts(d, struct, loop, weights, rho, sigma, EPS1, EPS2, profile=profile)
    return parts, theorem2_lmis(d, struct, loop, weights, rho, sigma, EPS1, EPS2, sbar, profile)


_both = jax.jit(_both_impl, static_argnames=("struct", "profile"))


def parts_and_lmis(d, struct, loop, weights, rho, sigma, sbar=S_BAR, profile="sound"):
    """theorem2_parts and theorem2_lmis (one jitted call; s_bar traced, as a float)."""
    parts, lmis = _both(d, struct, loop, weights, float(rho), float(sigma), float(sbar), profile=profile)
    return {k: _np(v) for k, v in parts.items()}, {k: _np(v) for k, v in lmis.items()}


def blocks(struct, loop, weights, profile="sound"):
    return {k: _np(v) for k, v in _jit_blocks(struct, loop, weights, profile).items()}


SETUPS = [(seed, sched, seed % 2 == 1, 0.3 if seed == 2 else None) for seed, sched in enumerate(SCHEDULES)]


@pytest.fixture
def setup(request, x64):
    seed, schedule, with_sector, u_max = request.param
    rng = np.random.default_rng(seed)
    loop = pendulum(with_sector=with_sector)
    weights = small_net(rng)
    mweights = model_weights(weights, u_max)
    tr = simulate(loop, weights, rng.uniform(-0.5, 0.5, 2), rng.normal(size=1) * 0.3,
                  schedule=schedule, u_max=u_max)
    struct = Theorem2Structure.from_loop(loop, mweights)
    return {"rng": rng, "loop": loop, "weights": mweights, "tr": tr, "struct": struct,
            "schedule": schedule, "blocks": blocks(struct, loop, mweights)}


window = pytest.mark.parametrize(
    "setup", SETUPS, indirect=True,
    ids=["s" + "-".join(map(str, c[1])) + ("-sector" if c[2] else "") + ("-sat" if c[3] else "") for c in SETUPS])


def steps(tr):
    for kq, kq1 in windows(tr):
        for k in range(kq, kq1):
            yield kq, kq1, k


@window
def test_linear_maps_of_zeta_bar(setup):
    """(uu2), (aug), G-bar_1 zeta = y(k), G-bar_2 zeta = r(k), G-bar_3 zeta = Col(p, m) at x(k_q),
    R-bar_11 zeta = Col(x_{k_{q+1}}, x_{k_q})."""
    tr, b = setup["tr"], setup["blocks"]
    tol = {"rtol": IDENTITY, "atol": 1e-14}
    for kq, kq1, k in steps(tr):
        ze = zeta_bar(tr, kq, kq1, k)
        np.testing.assert_allclose(b["ubar"] @ ze, np.concatenate([tr["u"][k], tr["omega"][k]]), **tol)
        np.testing.assert_allclose(b["eta_next"] @ ze, tr["eta"][k + 1], **tol)
        np.testing.assert_allclose(b["G1"] @ ze, y(tr, k), **tol)
        np.testing.assert_allclose(b["G2"] @ ze, tr["r"][k], **tol)
        np.testing.assert_allclose(b["G3"] @ ze, np.concatenate([tr["p"][k], tr["m"][k]]), **tol)
        np.testing.assert_allclose(b["R11"] @ ze, np.concatenate([tr["x"][kq1], tr["x"][kq]]), **tol)


@window
def test_delta_V_91(setup):
    """Delta V-bar of (91) equals V-bar(eta(k+1)) - V-bar(eta(k)), V-bar = ||eta||^2_P-bar."""
    tr, b, s = setup["tr"], setup["blocks"], setup["struct"]
    P = spd(setup["rng"], s.z)
    form = b["eta_next"].T @ P @ b["eta_next"] - s.L1.T @ P @ s.L1
    for kq, kq1, k in steps(tr):
        close(sq(zeta_bar(tr, kq, kq1, k), form), sq(tr["eta"][k + 1], P) - sq(tr["eta"][k], P))


def _dW1_form(b, R, tau, taup, first="R5"):
    sym = lambda X: X + X.T
    return sym(b["R1"].T @ R @ b["R2"] - b[first].T @ R @ b["R6"]
               + tau * b["R3"].T @ R @ b["R7"] + taup * b["R8"].T @ R @ b["R4"])


@window
def test_chi_and_delta_W1_91(setup):
    """chi-bar_1(k) = (R5 + tau R3) zeta, chi-bar_1(k+1) = (R1 + tau R3) zeta, chi-bar_2(k) =
    (R6 + tau' R4) zeta, chi-bar_2(k+1) = (R2 + tau' R4) zeta; Delta W-bar_1 equals the zeta-form
    of (91) with R-bar_5 in the second product (as in G~; (91) prints R-bar_1 there); W-bar_1
    vanishes at both ends. The printed R-bar_12 (without - L-bar_4) breaks chi-bar_1(k+1)."""
    tr, b = setup["tr"], setup["blocks"]
    paper = blocks(setup["struct"], setup["loop"], setup["weights"], "paper")
    R = setup["rng"].normal(size=(8, 8))
    paper_err = printed_91_err = 0.0
    for kq, kq1, k in steps(tr):
        ze = zeta_bar(tr, kq, kq1, k)
        tau, taup = k - kq, kq1 - k
        c1, c2 = chi(tr, kq, kq1, k)
        c1n, c2n = chi(tr, kq, kq1, k + 1)
        np.testing.assert_allclose((b["R5"] + tau * b["R3"]) @ ze, c1, atol=1e-13)
        np.testing.assert_allclose((b["R1"] + tau * b["R3"]) @ ze, c1n, atol=1e-13)
        np.testing.assert_allclose((b["R6"] + taup * b["R4"]) @ ze, c2, atol=1e-13)
        np.testing.assert_allclose((b["R2"] + taup * b["R4"]) @ ze, c2n, atol=1e-13)
        dW1 = W1f(tr, kq, kq1, k + 1, R) - W1f(tr, kq, kq1, k, R)
        close(sq(ze, _dW1_form(b, R, tau, taup)), dW1)
        paper_err = max(paper_err, abs(sq(ze, _dW1_form(paper, R, tau, taup)) - dW1))
        printed_91_err = max(printed_91_err, abs(sq(ze, _dW1_form(b, R, tau, taup, first="R1")) - dW1))
        np.testing.assert_allclose(paper["R12"] @ ze - b["R12"] @ ze, tr["x"][kq], atol=1e-14)
    assert paper_err > 1e-6 and printed_91_err > 1e-6
    for kq, kq1 in windows(tr):
        assert abs(W1f(tr, kq, kq1, kq, R)) < 1e-14 and abs(W1f(tr, kq, kq1, kq1, R)) < 1e-14


@window
def test_delta_W2_W3_91_and_looped(setup):
    """Delta W-bar_2, Delta W-bar_3 from their definitions equal (91), sums included; both are
    looped (zero at k_q and k_{q+1})."""
    tr, b, rng = setup["tr"], setup["blocks"], setup["rng"]
    T1, T2 = spd(rng, 2), spd(rng, 2)
    for kq, kq1, k in steps(tr):
        ze = zeta_bar(tr, kq, kq1, k)
        dW2 = (kq1 - k - 1) * sq(ze, b["G1"].T @ T1 @ b["G1"]) - sum(sq(y(tr, s), T1) for s in range(kq, k))
        dW3 = (k + 1 - kq) * sq(ze, b["G1"].T @ T2 @ b["G1"]) - sum(sq(y(tr, s), T2) for s in range(k, kq1))
        close(dW2, W2f(tr, kq, kq1, k + 1, T1) - W2f(tr, kq, kq1, k, T1))
        close(dW3, W3f(tr, kq, kq1, k + 1, T2) - W3f(tr, kq, kq1, k, T2))
    for kq, kq1 in windows(tr):
        for W, T in ((W2f, T1), (W3f, T2)):
            assert abs(W(tr, kq, kq1, kq, T)) < 1e-14 and abs(W(tr, kq, kq1, kq1, T)) < 1e-14


@window
def test_st3_form_is_S(setup):
    """zeta-bar(k)^T R-bar_11^T Xi~ R-bar_11 zeta-bar(k) = S(x(k_q), s_k) of (st3) = (st2) =
    SelfTrigger.margin, for every k of the interval; Xi~ is the matrix of (st3)."""
    tr, s, rng = setup["tr"], setup["struct"], setup["rng"]
    Xi1, Xi2 = spd(rng, 2), spd(rng, 2)
    St = _np(s_matrix(s, Xi1, Xi2, EPS1, EPS2))
    Xt = _np(xi_tilde(Xi1, Xi2, EPS1, EPS2))
    np.testing.assert_array_equal(Xt, np.block([[EPS1 * Xi1 - Xi2, Xi2], [Xi2.T, EPS2 * Xi1 - Xi2]]))
    trig = SelfTrigger(EPS1, EPS2, S_BAR, Xi1, Xi2)
    for kq, kq1, k in steps(tr):
        x_pred, x_hat = tr["x"][kq1], tr["x"][kq]
        S = S_of(x_pred, x_hat, Xi1, Xi2)
        close(sq(zeta_bar(tr, kq, kq1, k), St), S)
        close(float(trig.margin(x_pred, x_hat)), S)


def valid_sector(tr):
    """The sector of each activation over the visited pre-activations (tanh and sat are odd)."""
    p, m = tr["p"], tr["m"]
    ok = np.abs(p) > 1e-12
    return float(np.min(m[ok] / p[ok])), 1.0


@window
def test_sector_qc_95(setup):
    """(95): zeta^T G-bar_3^T M_DNN G-bar_3 zeta >= 0 with a valid sector; an invalid one
    (rho = sigma = 1.2) gives a negative value (control)."""
    tr, b, s, rng = setup["tr"], setup["blocks"], setup["struct"], setup["rng"]
    rho, sigma = valid_sector(tr)
    gamma = rng.uniform(0.1, 2.0, s.a)
    M = _np(m_dnn(rho, sigma, gamma, s.a))
    bad = _np(m_dnn(1.2, 1.2, np.ones(s.a), s.a))
    for kq, kq1, k in steps(tr):
        g3 = b["G3"] @ zeta_bar(tr, kq, kq1, k)
        dp, dm = tr["p"][k], tr["m"][k]
        close(sq(g3, M), 2.0 * np.sum(gamma * (sigma * dp - dm) * (dm - rho * dp)))
        assert sq(g3, M) >= -1e-15 and sq(g3, bad) < 0


def wirtinger_rhs(tr, kq, kq1, k, N1, N2, T1, T2, ze, factor=2.0):
    """Right sides of (92), (93) with Omega from the trajectory, N-bar_i of size n~ x 2n."""
    out = []
    for N, T, tau, om in ((N1, T1, k - kq, omega_wirtinger(tr, kq, k, factor)),
                          (N2, T2, kq1 - k, omega_wirtinger(tr, k, kq1, factor))):
        v = N.T @ ze
        out.append(tau * v @ np.linalg.solve(DT(T), v) + 2.0 * ze @ N @ om)
    return out


@window
def test_summation_inequalities_92_93(setup):
    """R-bar_9 zeta, R-bar_10 zeta are the Omegas of (92), (93) (sound: factor 2); (92), (93) hold
    for random N-bar_i and for the worst N-bar_i (the discrete Wirtinger bound); with the printed
    R-bar_9, (92) fails at k = k_q."""
    tr, b, s, rng = setup["tr"], setup["blocks"], setup["struct"], setup["rng"]
    paper = blocks(s, setup["loop"], setup["weights"], "paper")
    T1, T2 = spd(rng, 2), spd(rng, 2)
    for kq, kq1, k in steps(tr):
        ze = zeta_bar(tr, kq, kq1, k)
        for bb, f in ((b, 2.0), (paper, 1.0)):
            np.testing.assert_allclose(bb["R9"] @ ze, omega_wirtinger(tr, kq, k, f), atol=1e-14)
            np.testing.assert_allclose(bb["R10"] @ ze, omega_wirtinger(tr, k, kq1, f), atol=1e-14)
        lhs1 = -sum(sq(y(tr, s_), T1) for s_ in range(kq, k))
        lhs2 = -sum(sq(y(tr, s_), T2) for s_ in range(k, kq1))
        for _ in range(5):
            N1, N2 = rng.normal(size=(2, s.ntilde, 4)) * rng.uniform(0.01, 10)
            r1, r2 = wirtinger_rhs(tr, kq, kq1, k, N1, N2, T1, T2, ze)
            assert lhs1 <= r1 + 1e-15 and lhs2 <= r2 + 1e-15
        for lhs, tau, om, T in ((lhs1, k - kq, b["R9"] @ ze, T1), (lhs2, kq1 - k, b["R10"] @ ze, T2)):
            if tau == 0:
                assert np.allclose(om, 0, atol=1e-15)
            else:  # min over N of the right side: -(1/tau) Omega^T Diag(T, 3T) Omega
                assert lhs <= -sq(om, DT(T)) / tau + 1e-15
        if k == kq:
            om = paper["R9"] @ ze  # = Col(0, x_kq) != 0
            N1 = -np.outer(ze, om)  # right side of (92): 0 + 2 zeta^T N1 Omega < 0 = left side
            assert 2.0 * ze @ N1 @ om < 0 and np.linalg.norm(om) > 0


def schur(M, k):
    return M[:k, :k] - M[:k, k:] @ np.linalg.solve(M[k:, k:], M[k:, :k])


def _F_tau(parts, d, tau, taup):
    """(97): G-bar + tau (amalg1 + N1 T1~^-1 N1^T) + tau' (amalg2 + N2 T2~^-1 N2^T)."""
    N1, N2 = d["N1"], d["N2"]
    return (parts["G"] + tau * (parts["amalg1"] + N1 @ np.linalg.solve(DT(d["T1"]), N1.T))
            + taup * (parts["amalg2"] + N2 @ np.linalg.solve(DT(d["T2"]), N2.T)))


def trajectory_rhs(tr, loop, s, d, kq, kq1, k, rho, sigma, with_S=True):
    """From the trajectory: Delta V-bar + Delta W-bar_1 + [Delta W-bar_2, Delta W-bar_3 with their
    sums replaced by the right sides of (92), (93)] + r^T (lam M) r + QC_DNN (+ S): the left side
    of (96) with + S (sound sign), bounded as in (97)."""
    ze = zeta_bar(tr, kq, kq1, k)
    P, R, T1, T2 = (d[key] for key in ("P", "R", "T1", "T2"))
    dV = sq(tr["eta"][k + 1], P) - sq(tr["eta"][k], P)
    dW1 = W1f(tr, kq, kq1, k + 1, R) - W1f(tr, kq, kq1, k, R)
    r92, r93 = wirtinger_rhs(tr, kq, kq1, k, d["N1"], d["N2"], T1, T2, ze)
    dW2 = W2f(tr, kq, kq1, k + 1, T1) - W2f(tr, kq, kq1, k, T1) + sum(sq(y(tr, s_), T1) for s_ in range(kq, k)) + r92
    dW3 = W3f(tr, kq, kq1, k + 1, T2) - W3f(tr, kq, kq1, k, T2) + sum(sq(y(tr, s_), T2) for s_ in range(k, kq1)) + r93
    dp, dm = tr["p"][k], tr["m"][k]
    qc = 2.0 * np.sum(d["gamma"] * (sigma * dp - dm) * (dm - rho * dp))
    S = S_of(tr["x"][kq1], tr["x"][kq], d["Xi1"], d["Xi2"]) if with_S else 0.0
    return dV + dW1 + dW2 + dW3 + sq(tr["r"][k], m_lam(loop, s, d["lam"])) + qc + S, ze


@window
def test_97_reassembles_96_and_ma2_bounds_it(setup):
    """End to end, sound profile: zeta-bar(k)^T F(tau, tau') zeta-bar(k), F of (97), equals the
    trajectory's left side of (96) with + S; the Schur complement of (ma2) at s_bar equals (99)
    and dominates F(tau, tau') (matrix inequality) for every tau >= 0, tau' >= 1, tau + tau' <=
    s_bar (Young's inequality with lambda-bar_i, and tau, tau' <= s_bar)."""
    tr, s, rng, loop = setup["tr"], setup["struct"], setup["rng"], setup["loop"]
    d = random_d(rng, s)
    rho, sigma = valid_sector(tr)
    parts, lmis = parts_and_lmis(d, s, loop, setup["weights"], rho, sigma)
    b = setup["blocks"]
    for kq, kq1, k in steps(tr):
        rhs, ze = trajectory_rhs(tr, loop, s, d, kq, kq1, k, rho, sigma)
        F = _F_tau(parts, d, k - kq, kq1 - k)
        close(sq(ze, F), rhs, scale=np.abs(F).max() * ze @ ze * 1e-3)
    S99 = schur(lmis["ma2"], s.ntilde)
    N1, N2, R, l1, l2 = d["N1"], d["N2"], d["R"], float(d["lam1"]), float(d["lam2"])
    RRt = R @ R.T
    expected = (parts["G"] + S_BAR * (b["G1"].T @ (d["T1"] + d["T2"]) @ b["G1"] + l1 * b["R7"].T @ b["R7"]
                + l2 * b["R4"].T @ b["R4"] + N1 @ np.linalg.solve(DT(d["T1"]), N1.T)
                + N2 @ np.linalg.solve(DT(d["T2"]), N2.T) + b["R3"].T @ RRt @ b["R3"] / l1
                + b["R8"].T @ RRt @ b["R8"] / l2))
    np.testing.assert_allclose(S99, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())
    for tau in range(S_BAR):
        for taup in range(1, S_BAR - tau + 1):
            gap = np.linalg.eigvalsh(S99 - _F_tau(parts, d, tau, taup))
            assert gap.min() >= -PSD_TOL * np.abs(gap).max(), (tau, taup, gap.min())


@window
def test_fallback_is_97_at_one_step_without_S(setup):
    """ma2_fallback's Schur complement is F(0, 1) without S: on a one-step interval it equals
    the trajectory's left side of (96) without S (the premise S >= 0 is not needed)."""
    tr, s, rng, loop = setup["tr"], setup["struct"], setup["rng"], setup["loop"]
    d = random_d(rng, s)
    rho, sigma = valid_sector(tr)
    fb = schur(parts_and_lmis(d, s, loop, setup["weights"], rho, sigma)[1]["ma2_fallback"], s.ntilde)
    found = False
    for kq, kq1 in windows(tr):
        if kq1 - kq == 1:
            found = True
            rhs, ze = trajectory_rhs(tr, loop, s, d, kq, kq1, kq, rho, sigma, with_S=False)
            close(sq(ze, fb), rhs, scale=np.abs(fb).max() * ze @ ze * 1e-3)
    assert found == (1 in setup["schedule"])


@window
def test_ma2_monotone_in_s(setup):
    """(ma2) is affine in s and its Schur complement is G0 + s K, K >= 0: ma2 at s_bar implies
    ma2 at every s <= s_bar (why it is imposed at s_bar only)."""
    s, rng, loop = setup["struct"], setup["rng"], setup["loop"]
    d = random_d(rng, s)
    M = [parts_and_lmis(d, s, loop, setup["weights"], 0.5, 1.0, sb)[1]["ma2"] for sb in (1.0, 4.0, 5.5, 10.0)]
    sch = [schur(m, s.ntilde) for m in M]
    for lo, hi in itertools.pairwise(sch):
        gap = np.linalg.eigvalsh(hi - lo)
        assert gap.min() >= -PSD_TOL * np.abs(gap).max()
    np.testing.assert_allclose(M[2], 0.5 * (M[0] + M[3]), atol=1e-10 * np.abs(M[3]).max())


def test_S_sign_printed_vs_sound(x64):
    """G-bar = G_noS + S (sound) and G_noS - S (paper, as printed)."""
    rng = np.random.default_rng(1)
    loop, weights = pendulum(), small_net(rng)
    s = Theorem2Structure.from_loop(loop, weights)
    d = random_d(rng, s)
    for profile, sign in (("sound", 1.0), ("paper", -1.0)):
        parts = parts_and_lmis(d, s, loop, weights, 0.4, 1.0, profile=profile)[0]
        np.testing.assert_allclose(parts["G"], parts["G_noS"] + sign * parts["S"], atol=1e-12)
        np.testing.assert_allclose(parts["S"], _np(s_matrix(s, d["Xi1"], d["Xi2"], EPS1, EPS2)), atol=1e-12)


def _all_lmis(d, s, loop, weights, profile="sound"):
    out = dict(theorem2_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, S_BAR, profile=profile))
    out.update(region_lmis(d, s, weights[0], 1.2))
    out.update(range_lmi(d, s, loop.plant.C_Gamma, 0.73))
    return out


@pytest.mark.parametrize("profile, with_sector", [("sound", True), ("paper", False)])
def test_affine_in_decision_variables(x64, profile, with_sector):
    """F(a d1 + (1-a) d2) = a F(d1) + (1-a) F(d2) and F(d1 + d2) = F(d1) + F(d2) - F(0) at random
    points (the compiler's jacfwd linearisation is checked against direct evaluation in tests/sdp)."""
    rng = np.random.default_rng(3)
    loop = pendulum(with_sector=with_sector)
    weights = small_net(rng)
    s = Theorem2Structure.from_loop(loop, weights)
    d1 = random_d(rng, s)
    d2 = {k: rng.normal(size=np.shape(v)) for k, v in random_d(rng, s).items()}
    a = 0.37
    mix = {k: a * d1[k] + (1 - a) * d2[k] for k in d1}
    add = {k: d1[k] + d2[k] for k in d1}
    zero = {k: np.zeros(np.shape(v)) for k, v in d1.items()}
    F1, F2, Fm, Fa, F0 = (parts_and_lmis(dd, s, loop, weights, 0.4, 1.0, profile=profile)[1]
                          for dd in (d1, d2, mix, add, zero))
    assert ("ma2_fallback" in F1) == (profile == "sound")
    for name in F1:
        scale = max(1.0, np.abs(F1[name]).max(), np.abs(F2[name]).max())
        np.testing.assert_allclose(Fm[name], a * F1[name] + (1 - a) * F2[name], atol=1e-10 * scale)
        np.testing.assert_allclose(Fa[name], F1[name] + F2[name] - F0[name], atol=1e-10 * scale)
        assert np.max(np.abs(F0[name])) == 0.0  # linear: no constant term


def _paper_size_net(request):
    try:
        net = request.getfixturevalue("paper_net")
        return [np.asarray(w) for w in net.weights], net
    except pytest.skip.Exception:
        return small_net(np.random.default_rng(7), widths=(32, 32)), None


def test_dimensions_paper_net(x64, request):
    """Pendulum + 2-32-32-1: n~ = 3 + 64 + 1 + 8 = 76, ma2 of size 76 + 24 = 100, ma2_fallback
    80; with the saturation as a layer a = 65, ma2 101. All symmetric; senses by name."""
    weights, _ = _paper_size_net(request)
    loop = pendulum()
    for ws, a, ntilde in ((weights, 64, 76), (weights + [np.eye(1)], 65, 77)):
        s = Theorem2Structure.from_loop(loop, ws)
        assert (s.z, s.a, s.w, s.ntilde, s.size, s.fallback_size) == (3, a, 1, ntilde, ntilde + 24, ntilde + 4)
        d = random_d(np.random.default_rng(1), s)
        lmis = jax.jit(functools.partial(_all_lmis, s=s, loop=loop, weights=ws))(d)
        shapes = {"ma2": ntilde + 24, "ma2_fallback": ntilde + 4, "region_1": 4, "region_32": 4, "range": 4}
        assert len(lmis) == 2 + 32 + 1
        for name, F in lmis.items():
            F = _np(F)
            if name in shapes:
                assert F.shape == (shapes[name],) * 2, name
            assert np.max(np.abs(F - F.T)) <= SYMMETRY * max(1.0, np.max(np.abs(F))), name
    assert spec_from_shapes(decision_shapes(s)).names == tuple(decision_shapes(s))


def test_errors(x64):
    loop, weights, s, d = random_instance(Theorem2Structure, decision_shapes)
    with pytest.raises(ShapeError, match=r"expected N1 of shape \(19, 4\), got \(4, 19\)"):
        theorem2_lmis(dict(d, N1=np.zeros((4, 19))), s, loop, weights, 0.4, 1.0, EPS1, EPS2, 3)
    with pytest.raises(ShapeError, match="lam1"):
        theorem2_lmis(dict(d, lam1=np.ones(2)), s, loop, weights, 0.4, 1.0, EPS1, EPS2, 3)
    with pytest.raises(SettingError, match="s_bar"):
        theorem2_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 0.5)
    with pytest.raises(SettingError, match="eps2 in"):
        theorem2_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, 1.5, 3)
    with pytest.raises(SettingError, match="rho <= sigma"):
        theorem2_lmis(d, s, loop, weights, 1.1, 1.0, EPS1, EPS2, 3)
    with pytest.raises(SettingError, match="profile"):
        theorem2_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 3, profile="matlab")
    with pytest.raises(ShapeError, match="expected W2 of shape"):
        Theorem2Structure.from_loop(loop, [weights[0], weights[1][:, :2], weights[2]])


# ---- the certificate ------------------------------------------------------------------------


def lqr_network(loop):
    """2-4-4-1 bias-free tanh net whose linearisation is an LQR gain: W1, W2 fixed, the output
    layer W3 fitted so that W3 W2 W1 = -K (each path carries one state)."""
    A, B = _np(loop.plant.A_Gamma), _np(loop.plant.B_Gamma)
    Q, Rc = np.diag([1.0, 0.1]), 10.0 * np.eye(1)
    X = sla.solve_discrete_are(A, B, Q, Rc)
    K = np.linalg.solve(B.T @ X @ B + Rc, B.T @ X @ A)
    W1 = 0.5 * np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    W2 = np.eye(4)
    W3 = -K @ np.linalg.pinv(W2 @ W1)
    np.testing.assert_allclose(W3 @ W2 @ W1, -K, atol=1e-12)
    return network_from_weights([W1, W2, W3])


DELTA_RHO = 0.5
OPTS = SolverOptions(fallback=None)


@pytest.fixture
def lqr(x64):
    loop = pendulum(with_sector=True)
    return loop, lqr_network(loop)


def _V(P, eta):
    return float(eta @ P @ eta)


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")  # the float64 check decides
def test_certify_lqr_net_verified_and_holds_on_trajectories(lqr):
    """Sound profile, s_max = 10, with Xi-check_1 >= Xi-check_2 (``xi_ratio=1``, else the trace
    objective returns a trigger that fires at every step): verified and sound. On
    self-triggered trajectories from the boundary of the certified ellipse (with the certified
    Xi's), every interval, most of them longer than one step, satisfies V-bar(k_{q+1}) -
    V-bar(k_q) + sum_k r^T (lam M) r < 0 ((j2) before the IQC is used), the sampled states stay
    in the region, |x_1| <= phi at every step, and V-bar(k_q) stays <= 1."""
    loop, net = lqr
    cert = certify_self_triggered(loop, net, delta_rho=DELTA_RHO, eps1=EPS1, eps2=EPS2, s_max=S_BAR,
                                  options=OPTS, xi_ratio=1.0)
    assert cert.verified and cert.sound, cert.message
    assert "xi_ratio" in cert.lmi_max_eig and cert.settings["xi_ratio"] == 1.0
    assert cert.scheme == "self_triggered" and cert.settings["s_max"] == S_BAR
    assert cert.settings["s_term_sign"] == "+" and cert.settings["fallback_lmi"]
    assert any(k.startswith("ma2_fallback") for k in cert.lmi_max_eig)
    assert max(v for k, v in cert.lmi_max_eig.items() if k.startswith("ma2")) < 0
    v = cert.variables
    P, lamM = v["P"], m_lam(loop, Theorem2Structure.from_loop(loop, [_np(w) for w in net.weights]), v["lam"])
    W = [_np(w) for w in net.weights]
    P1 = P[:2, :2]
    evals, evecs = np.linalg.eigh(P1)
    intervals = []
    for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        x0 = 0.999 * evecs @ (np.array([np.cos(ang), np.sin(ang)]) / np.sqrt(evals))
        tr = simulate(loop, W, x0, np.zeros(1), trigger=(v["Xi1"], v["Xi2"], EPS1, EPS2, S_BAR), steps=300)
        assert np.max(np.abs(tr["x"][:, 0])) <= loop.plant.nu_bound
        for kq, kq1 in windows(tr):
            intervals.append(kq1 - kq)
            assert np.max(np.abs(W[0] @ tr["x"][kq])) <= DELTA_RHO
            D = _V(P, tr["eta"][kq1]) - _V(P, tr["eta"][kq]) + sum(sq(tr["r"][k], lamM) for k in range(kq, kq1))
            assert D < 0, (kq, kq1, D)
            assert _V(P, tr["eta"][kq]) <= 1.0 + 1e-12
        assert np.linalg.norm(tr["x"][-1]) < np.linalg.norm(x0)
    assert max(intervals) <= S_BAR and np.mean(np.asarray(intervals) > 1) > 0.5


def test_negative_control_sound_not_verified(lqr):
    """rho = 0 for every neuron admits m = 0, i.e. u = 0: the open-loop pendulum, which is
    unstable. No certificate may exist, so the sound SDP must not verify."""
    loop, net = lqr
    cert = certify_self_triggered(loop, net, delta_rho=DELTA_RHO, s_max=S_BAR, sectors=(0.0, 1.0), options=OPTS)
    assert not cert.verified, "NEGATIVE CONTROL VERIFIED: u = 0 certified for an unstable plant"


def test_negative_control_paper_profile_is_verified_and_false(lqr):
    """The printed Theorem 2 (paper profile) verifies the negative control: with the printed
    - R-bar_11^T Xi~ R-bar_11 a large Xi-check_1 makes (ma2) hold whatever the loop. The
    certificate is false: u = 0 is admissible for rho = 0 (m = 0 meets every sector [0, sigma]),
    and the open-loop pendulum leaves the certified ellipse (V-bar(k_q) > 1) from inside it."""
    loop, net = lqr
    cert = certify_self_triggered(loop, net, delta_rho=DELTA_RHO, s_max=S_BAR, sectors=(0.0, 1.0),
                                  profile="paper", options=OPTS)
    assert cert.verified and not cert.sound
    assert any("printed sign" in r for r in cert.unsound_reasons)
    v = cert.variables
    P = v["P"]
    evals, evecs = np.linalg.eigh(P[:2, :2])
    x0 = 0.9 * evecs[:, 0] / np.sqrt(evals[0])
    zero = lambda x: (np.zeros(8), np.zeros(8), np.zeros(1))
    tr = simulate(loop, None, x0, np.zeros(1), trigger=(v["Xi1"], v["Xi2"], EPS1, EPS2, S_BAR),
                  steps=400, policy=zero)
    assert _V(P, tr["eta"][0]) < 1.0
    assert max(_V(P, tr["eta"][kq]) for kq in tr["kqs"]) > 1.0


def test_certificate_settings_and_reasons(lqr):
    """Settings and unsound_reasons follow the event-triggered conventions; a delta_sigma below
    the true bound raises in the sound profile and is a reason in the paper's."""
    loop, net = lqr
    pb = build_self_triggered(loop, net, delta_rho=DELTA_RHO, s_max=4, options=OPTS)
    assert pb.scheme == "self_triggered" and not pb.unsound_reasons
    names = pb.lmi_names()
    assert names[:2] == ["ma2[s=4]", "ma2_fallback[s=4]"] and "range[step=3]" in names
    assert pb.settings["ntilde"] == 3 + 8 + 1 + 8 and pb.settings["ma2_size"] == 20 + 24
    with pytest.raises(UnsoundSettingError):
        build_self_triggered(loop, net, delta_rho=DELTA_RHO, delta_sigma=0.97, options=OPTS)
    pp = build_self_triggered(pendulum(profile="paper"), net, delta_rho=DELTA_RHO, delta_sigma=0.97,
                              s_max=4, profile="paper", options=OPTS)
    assert pp.lmi_names()[0] == "ma2[s=4]" and not any("fallback" in n for n in pp.lmi_names())
    text = " ".join(pp.unsound_reasons)
    for word in ("R-bar_12", "R-bar_9", "printed sign", "fallback", "delta_sigma", "off-by-one"):
        assert word in text, word
    with pytest.raises(SettingError, match="s_max"):
        build_self_triggered(loop, net, delta_rho=DELTA_RHO, s_max=0, options=OPTS)
