"""Theorem 1 (ma1) against the proof, evaluated on simulated trajectories.

The trajectories are simulated in NumPy by :func:`jaxverify.validation.proof_trace.simulate`, from (sys), (fil)
and (dnn) directly (not from ``Loop.A``.. nor from the module under test). zeta(k) is built from
its definition in the proof (:func:`jaxverify.validation.proof_trace.zeta`, shared with the proof trace),
and every identity of (81), (82)-(87), (as2), (dnnqc) is checked by evaluating the quantities the
proof names (V, H_1, H_2, H_3 from chi_1, chi_2, y; beta; r; p, m) along the trajectory.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxverify.certificates.theorem1 import (
    Theorem1Structure, decision_shapes, theorem1_blocks, theorem1_lmis,
)
from jaxverify.certificates.time_triggered import decision_shapes as tt_shapes
from jaxverify.certificates.time_triggered import time_triggered_lmi
from jaxverify.certificates.validity import range_lmi, region_lmis
from jaxverify.validation import proof_trace
from jaxverify.validation.proof_trace import omega_wirtinger, sq, wirtinger_rhs, y, zeta
from jaxverify.errors import SettingError, ShapeError
from jaxverify.systems import pendulum
from tests.helpers import random_instance, random_variables, small_net, spd

IDENTITY = 1e-9  # relative tolerance of an exact identity evaluated in float64
SYMMETRY = 1e-12
EPS1, EPS2 = 0.003, 0.002

# (kq, theta_j offset as j windows after kq, vartheta): kq = theta_j and kq < theta_j
CASES = [(0, 0, 1), (0, 0, 3), (0, 0, 5), (1, 2, 1), (1, 2, 4), (3, 1, 3)]


def _np(x):
    return np.asarray(x, dtype=np.float64)


def simulate(loop, weights, x0, xi0, kq, theta_j, vartheta, extra=2):
    """ZOH from k_q on: u(k) = pi(x(k_q)) for k >= k_q (pi(x(k)) before k_q); one window."""
    tr = proof_trace.simulate(loop, weights, (np.tanh,) * (len(weights) - 1), x0, xi0,
                           theta_j + vartheta + extra, lambda k, x, x_hat, st: (k <= kq, st))
    tr.update(kq=kq, tj=theta_j, tj1=theta_j + vartheta, vartheta=vartheta)
    return tr


def random_d(rng, struct, shapes=decision_shapes):
    return random_variables(rng, shapes(struct))


def chi(tr, k):
    """chi_1(k), chi_2(k) of the looped function H_1 (proof of Theorem 1)."""
    x, tj, tj1 = tr["x"], tr["tj"], tr["tj1"]
    m0 = np.concatenate([x[tj], x[tj1]])
    chi1 = np.concatenate([(k - tj) * m0, x[k] - x[tj], x[tj : k + 1].sum(axis=0) - x[tj]])
    chi2 = np.concatenate([(tj1 - k) * m0, x[tj1] - x[k], x[k : tj1 + 1].sum(axis=0) - x[tj1]])
    return chi1, chi2


def H1(tr, k, R):
    c1, c2 = chi(tr, k)
    return 2.0 * c1 @ R @ c2


def H2(tr, k, T1):
    tj, tj1 = tr["tj"], tr["tj1"]
    return (tj1 - k) * (sum(sq(y(tr, s), T1) for s in range(tj, k + 1)) - sq(y(tr, k), T1))


def H3(tr, k, T2):
    tj, tj1 = tr["tj"], tr["tj1"]
    return (k - tj) * (sq(y(tr, tj1), T2) - sum(sq(y(tr, s), T2) for s in range(k, tj1 + 1)))


def close(a, b, scale=1.0):
    assert abs(a - b) <= IDENTITY * max(1.0, abs(a), abs(b), scale), (a, b)


@pytest.fixture
def setup(request, x64):
    seed, (kq, jwin, vt), with_sector = request.param
    rng = np.random.default_rng(seed)
    loop = pendulum(with_sector=with_sector)
    weights = small_net(rng)
    tr = simulate(loop, weights, rng.uniform(-0.5, 0.5, 2), rng.normal(size=1) * 0.3, kq, kq + jwin * vt, vt)
    struct = Theorem1Structure.from_loop(loop, weights)
    return dict(rng=rng, loop=loop, weights=weights, tr=tr, struct=struct, blocks=blocks(struct, loop, weights))


_jit_blocks = jax.jit(theorem1_blocks, static_argnums=(0, 3))
_jit_lmis = jax.jit(theorem1_lmis, static_argnames=("struct", "profile"))


def blocks(struct, loop, weights, profile="sound"):
    return {k: _np(v) for k, v in _jit_blocks(struct, loop, weights, profile).items()}


SETUPS = [(seed, case, seed % 2 == 1) for seed, case in enumerate(CASES)]
window = pytest.mark.parametrize("setup", SETUPS, indirect=True, ids=[f"kq{c[0]}-j{c[1]}-vt{c[2]}" + ("-sector" if ws else "") for _, c, ws in SETUPS])


def window_ks(tr):
    return range(tr["tj"], tr["tj1"])


@window
def test_linear_maps_of_zeta(setup):
    """(uu), (aug), G_1 zeta = y(k), G_2 zeta = r(k), G_3 zeta = Col(p(k), m(k)) at x(k_q)."""
    tr, b = setup["tr"], setup["blocks"]
    for k in window_ks(tr):
        ze = zeta(tr, k)
        np.testing.assert_allclose(b["ubar"] @ ze, np.concatenate([tr["u"][k], tr["omega"][k]]), rtol=IDENTITY, atol=1e-14)
        np.testing.assert_allclose(b["eta_next"] @ ze, tr["eta"][k + 1], rtol=IDENTITY, atol=1e-14)
        np.testing.assert_allclose(b["G1"] @ ze, y(tr, k), rtol=IDENTITY, atol=1e-14)
        np.testing.assert_allclose(b["G2"] @ ze, tr["r"][k], rtol=IDENTITY, atol=1e-14)
        np.testing.assert_allclose(b["G3"] @ ze, np.concatenate([tr["p"][k], tr["m"][k]]), rtol=IDENTITY, atol=1e-14)


@window
def test_delta_V_81(setup):
    """Delta V of (81) equals V(eta(k+1)) - V(eta(k)), V = ||eta||_P^2."""
    tr, b, s = setup["tr"], setup["blocks"], setup["struct"]
    P = spd(setup["rng"], s.z)
    form = b["eta_next"].T @ P @ b["eta_next"] - s.L1.T @ P @ s.L1
    for k in window_ks(tr):
        close(sq(zeta(tr, k), form), sq(tr["eta"][k + 1], P) - sq(tr["eta"][k], P))


@window
def test_delta_H1_81_and_looped(setup):
    """H_1(k+1) - H_1(k) from chi_1, chi_2 equals the zeta-form of (81); H_1 vanishes at both ends."""
    tr, b = setup["tr"], setup["blocks"]
    R = setup["rng"].normal(size=(8, 8))
    tj, tj1 = tr["tj"], tr["tj1"]
    sym = lambda X: X + X.T
    for k in window_ks(tr):
        form = sym(b["R1"].T @ R @ b["R2"] - b["R5"].T @ R @ b["R6"]
                   + (k - tj) * b["R3"].T @ R @ b["R7"] + (tj1 - k) * b["R8"].T @ R @ b["R4"])
        close(sq(zeta(tr, k), form), H1(tr, k + 1, R) - H1(tr, k, R))
    assert abs(H1(tr, tj, R)) < 1e-14 and abs(H1(tr, tj1, R)) < 1e-14


@window
def test_delta_H2_H3_81_and_looped(setup):
    """Delta H_2, Delta H_3 from their definitions equal (81), sums included; both are looped."""
    tr, b, rng = setup["tr"], setup["blocks"], setup["rng"]
    T1, T2 = spd(rng, 2), spd(rng, 2)
    tj, tj1 = tr["tj"], tr["tj1"]
    for k in window_ks(tr):
        ze = zeta(tr, k)
        dH2 = (tj1 - k - 1) * sq(ze, b["G1"].T @ T1 @ b["G1"]) - sum(sq(y(tr, s), T1) for s in range(tj, k))
        dH3 = (k + 1 - tj) * sq(ze, b["G1"].T @ T2 @ b["G1"]) - sum(sq(y(tr, s), T2) for s in range(k, tj1))
        close(dH2, H2(tr, k + 1, T1) - H2(tr, k, T1))
        close(dH3, H3(tr, k + 1, T2) - H3(tr, k, T2))
    for H, T in ((H2, T1), (H3, T2)):
        assert abs(H(tr, tj, T)) < 1e-14 and abs(H(tr, tj1, T)) < 1e-14


@window
def test_Q_is_beta_as2(setup):
    """zeta(k)^T Q zeta(k) = beta(theta_j) of (as2), e(theta_j) = x(theta_j) - x(k_q)."""
    from jaxverify.certificates.theorem1 import q_matrix

    tr, s, rng = setup["tr"], setup["struct"], setup["rng"]
    Xi1, Xi2 = spd(rng, 2), spd(rng, 2)
    Q = _np(q_matrix(s, Xi1, Xi2, EPS1, EPS2))
    x_tj, x_kq = tr["x"][tr["tj"]], tr["x"][tr["kq"]]
    beta = EPS1 * sq(x_tj, Xi1) + EPS2 * sq(x_kq, Xi1) - sq(x_tj - x_kq, Xi2)
    for k in window_ks(tr):
        close(sq(zeta(tr, k), Q), beta)


def valid_sector(tr):
    p = tr["p"][np.abs(tr["p"]) > 1e-12]
    return float(np.min(np.tanh(p) / p)), 1.0


@window
def test_lemma1_sector_qc_85(setup):
    """(85): zeta^T G_3^T M_DNN G_3 zeta >= 0 with the visited-range sector of tanh; an invalid
    sector (rho = sigma = 1.2) gives a negative value (control)."""
    from jaxverify.certificates.structure import m_dnn

    tr, b, s, rng = setup["tr"], setup["blocks"], setup["struct"], setup["rng"]
    rho, sigma = valid_sector(tr)
    gamma = rng.uniform(0.1, 2.0, s.a)
    M = _np(m_dnn(rho, sigma, gamma, s.a))
    bad = _np(m_dnn(1.2, 1.2, np.ones(s.a), s.a))
    for k in window_ks(tr):
        ze = zeta(tr, k)
        qc = sq(b["G3"] @ ze, M)
        dp, dm = tr["p"][k], tr["m"][k]
        close(qc, 2.0 * np.sum(gamma * (sigma * dp - dm) * (dm - rho * dp)))
        assert qc >= -1e-15
        assert sq(b["G3"] @ ze, bad) < 0


@given(st.integers(0, 10_000), st.booleans())
@settings(max_examples=30, deadline=None)
def test_dnn_term_is_G3_T_M_DNN_G3(seed, per_neuron):
    """dnn_term (the form (ma1) uses) equals G3^T M_DNN G3 with M_DNN of (dnnqc) as written,
    for scalar and per-neuron sectors; a wrong sector differs."""
    from jaxverify.certificates.structure import dnn_term, m_dnn

    rng = np.random.default_rng(seed)
    a, nbar = int(rng.integers(1, 7)), int(rng.integers(2, 9))
    G3 = rng.standard_normal((2 * a, nbar))
    rho = rng.uniform(0.0, 1.0, a) if per_neuron else float(rng.uniform(0.0, 1.0))
    sigma = rng.uniform(1.0, 2.0, a) if per_neuron else float(rng.uniform(1.0, 2.0))
    gamma = rng.uniform(0.0, 3.0, a)
    with jax.enable_x64(True):
        want = _np(G3.T @ m_dnn(rho, sigma, gamma, a) @ G3)
        got = _np(dnn_term(jnp.asarray(G3), rho, sigma, gamma, a))
        other = _np(dnn_term(jnp.asarray(G3), np.asarray(rho) + 0.5, sigma, gamma, a))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * (1 + np.abs(want).max()))
    assert np.abs(other - want).max() > 1e-6 * (1 + np.abs(want).max())


@window
def test_R9_R10_encode_omega(setup):
    """R_9 zeta(k), R_10 zeta(k) are the Omegas of (82), (83) (sound profile: factor 2)."""
    tr, s = setup["tr"], setup["struct"]
    for profile, factor in (("sound", 2.0), ("paper", 1.0)):
        b = blocks(s, setup["loop"], setup["weights"], profile)
        for k in window_ks(tr):
            ze = zeta(tr, k)
            np.testing.assert_allclose(b["R9"] @ ze, omega_wirtinger(tr, tr["tj"], k, factor), atol=1e-14)
            np.testing.assert_allclose(b["R10"] @ ze, omega_wirtinger(tr, k, tr["tj1"], factor), atol=1e-14)


@window
def test_summation_inequalities_82_83(setup):
    """(82), (83) hold on the trajectory for random N_i and for the worst N_i (the discrete
    Wirtinger bound) with the sound R_9, R_10; with the paper's R_9 (82) fails at k = theta_j."""
    tr, b, s, rng = setup["tr"], setup["blocks"], setup["struct"], setup["rng"]
    T1, T2 = spd(rng, 2), spd(rng, 2)
    tj, tj1 = tr["tj"], tr["tj1"]
    for k in window_ks(tr):
        ze = zeta(tr, k)
        lhs1 = -sum(sq(y(tr, s_), T1) for s_ in range(tj, k))
        lhs2 = -sum(sq(y(tr, s_), T2) for s_ in range(k, tj1))
        for _ in range(5):
            N1, N2 = rng.normal(size=(2, s.nbar, 4)) * rng.uniform(0.01, 10)
            r1, r2 = wirtinger_rhs(tr, k, N1, N2, T1, T2, ze)
            assert lhs1 <= r1 + 1e-15 and lhs2 <= r2 + 1e-15
        for lhs, tau, om, T in ((lhs1, k - tj, b["R9"] @ ze, T1), (lhs2, tj1 - k, b["R10"] @ ze, T2)):
            TT = np.block([[T, 0 * T], [0 * T, 3 * T]])
            if tau == 0:
                assert np.allclose(om, 0, atol=1e-15)
            else:  # min over N of the right side: -(1/tau) Omega^T T Omega
                assert lhs <= -sq(om, TT) / tau + 1e-15
    paper = blocks(s, setup["loop"], setup["weights"], "paper")["R9"]
    ze = zeta(tr, tj)
    om = paper @ ze  # = Col(0, x_theta_j) != 0
    N1 = -np.outer(ze, om)  # right side of (82): 0 + 2 zeta^T N_1 Omega < 0 = left side
    assert 2.0 * ze @ N1 @ om < 0 and np.linalg.norm(om) > 0


def schur(M, nbar):
    return M[:nbar, :nbar] - M[:nbar, nbar:] @ np.linalg.solve(M[nbar:, nbar:], M[nbar:, :nbar])


@window
@pytest.mark.parametrize("profile", ["sound", "paper"])
def test_ma1_reassembles_86_87(setup, profile):
    """End to end: with S_i the Schur complement of ma1_i (= G + vt amalg_i + vt N_i T_i^-1 N_i^T),
    zeta(k)^T ((k - theta_j)/vt S_1 + (theta_{j+1} - k)/vt S_2) zeta(k) equals, from the trajectory,
    Delta V + Delta H_1 + [Delta H_2, Delta H_3 with their sums replaced by the right sides of (82),
    (83)] + beta(theta_j) + r^T (lam M_Theta) r + QC_DNN: the left side of (86) bounded as in (87).
    The paper profile reassembles the same with the paper's Omega (factor 1)."""
    tr, s, rng, loop = setup["tr"], setup["struct"], setup["rng"], setup["loop"]
    d = random_d(rng, s)
    rho, sigma = valid_sector(tr)
    vt = tr["vartheta"]
    lmis = _jit_lmis(d, s, loop, setup["weights"], rho, sigma, EPS1, EPS2, vt, profile=profile)
    lmis = {k: _np(v) for k, v in lmis.items()}
    S1, S2 = schur(lmis["ma1_i1"], s.nbar), schur(lmis["ma1_i2"], s.nbar)
    P, R, T1, T2, Xi1, Xi2 = (d[k] for k in ("P", "R", "T1", "T2", "Xi1", "Xi2"))
    M_lam = np.zeros((s.kappa, s.kappa))
    start = 0
    for lam_b, size in zip(d["lam"], s.blocks):
        sl = slice(start, start + size)
        M_lam[sl, sl] = lam_b * _np(loop.iqc.M_Theta)[sl, sl]
        start += size
    tj, tj1, kq = tr["tj"], tr["tj1"], tr["kq"]
    x = tr["x"]
    beta = EPS1 * sq(x[tj], Xi1) + EPS2 * sq(x[kq], Xi1) - sq(x[tj] - x[kq], Xi2)
    factor = 2.0 if profile == "sound" else 1.0
    for k in window_ks(tr):
        ze = zeta(tr, k)
        tau, taup = k - tj, tj1 - k
        lhs = (tau * sq(ze, S1) + taup * sq(ze, S2)) / vt
        dV = sq(tr["eta"][k + 1], P) - sq(tr["eta"][k], P)
        dH1 = H1(tr, k + 1, R) - H1(tr, k, R)
        r82, r83 = wirtinger_rhs(tr, k, d["N1"], d["N2"], T1, T2, ze, factor)
        dH2 = H2(tr, k + 1, T1) - H2(tr, k, T1) + sum(sq(y(tr, s_), T1) for s_ in range(tj, k)) + r82
        dH3 = H3(tr, k + 1, T2) - H3(tr, k, T2) + sum(sq(y(tr, s_), T2) for s_ in range(k, tj1)) + r83
        dp, dm = tr["p"][k], tr["m"][k]
        qc = 2.0 * np.sum(d["gamma"] * (sigma * dp - dm) * (dm - rho * dp))
        rhs = dV + dH1 + dH2 + dH3 + beta + sq(tr["r"][k], M_lam) + qc
        close(lhs, rhs, scale=np.abs(lmis["ma1_i1"]).max() * ze @ ze * 1e-3)


def test_dimensions_paper_net(x64):
    """Pendulum + 2-32-32-1: nbar = 3 + 64 + 1 + 10 = 78, (ma1) of size 82; all symmetric."""
    rng = np.random.default_rng(7)
    loop = pendulum()
    weights = small_net(rng, widths=(32, 32))
    s = Theorem1Structure.from_loop(loop, weights)
    assert (s.z, s.a, s.w, s.nbar, s.size) == (3, 64, 1, 78, 82)
    d = random_d(rng, s)
    d.update(random_d(rng, s, tt_shapes))
    lmis = jax.jit(lambda dd: _all_lmis(dd, s, loop, weights))(d)
    shapes = {"ma1_i1": 82, "ma1_i2": 82, "region_1": 4, "region_32": 4, "range": 4, "time_triggered": 68}
    assert len(lmis) == 2 + 32 + 1 + 1
    for name, F in lmis.items():
        F = _np(F)
        if name in shapes:
            assert F.shape == (shapes[name],) * 2, name
        assert np.max(np.abs(F - F.T)) <= SYMMETRY * max(1.0, np.max(np.abs(F))), name


def _all_lmis(d, s, loop, weights, profile="sound"):
    out = dict(theorem1_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 3.0, profile=profile))
    out.update(region_lmis(d, s, weights[0], 1.2))
    out.update(range_lmi(d, s, loop.plant.C_Gamma, 0.73))
    out.update(time_triggered_lmi(d, s, loop, weights, 0.4, 1.0))
    return out


@pytest.mark.parametrize("profile, with_sector", [("sound", True), ("paper", False)])
def test_affine_in_decision_variables(x64, profile, with_sector):
    """F(a d1 + (1-a) d2) = a F(d1) + (1-a) F(d2), and F(d) = F(0) + jacfwd(F)(0) d."""
    rng = np.random.default_rng(3)
    loop = pendulum(with_sector=with_sector)
    weights = small_net(rng)
    s = Theorem1Structure.from_loop(loop, weights)
    d1, d2 = random_d(rng, s), {k: rng.normal(size=np.shape(v)) for k, v in random_d(rng, s).items()}
    a = 0.37
    mix = {k: a * d1[k] + (1 - a) * d2[k] for k in d1}
    fun = jax.jit(lambda dd: _all_lmis(dd, s, loop, weights, profile))
    F1, F2, Fm = (fun(dd) for dd in (d1, d2, mix))
    zero = {k: jnp.zeros(np.shape(v)) for k, v in d1.items()}
    F0, J = fun(zero), jax.jit(jax.jacfwd(fun))(zero)
    for name in F1:
        np.testing.assert_allclose(_np(Fm[name]), a * _np(F1[name]) + (1 - a) * _np(F2[name]), atol=1e-10)
        lin = _np(F0[name]) + sum(np.tensordot(_np(J[name][k]), d1[k], axes=np.ndim(d1[k])) for k in d1)
        np.testing.assert_allclose(lin, _np(F1[name]), atol=1e-10)


@pytest.mark.parametrize("seed", range(3))
def test_time_triggered_identity(x64, seed):
    """zeta_tt^T F zeta_tt = V(eta+) - V(eta) + r^T (lam M) r + QC_DNN on an every-step trajectory."""
    rng = np.random.default_rng(seed)
    loop = pendulum(with_sector=bool(seed % 2))
    weights = small_net(rng)
    s = Theorem1Structure.from_loop(loop, weights)
    tr = simulate(loop, weights, rng.uniform(-0.5, 0.5, 2), rng.normal(size=1), kq=10**6, theta_j=0, vartheta=6)
    d = random_d(rng, s, tt_shapes)
    rho, sigma = valid_sector(tr)
    F = _np(time_triggered_lmi(d, s, loop, weights, rho, sigma)["time_triggered"])
    lam_full = np.repeat(d["lam"], s.blocks)
    M_lam = _np(loop.iqc.M_Theta) * lam_full[:, None]
    for k in range(6):
        zt = np.concatenate([tr["eta"][k], tr["m"][k], tr["omega"][k]])
        dp, dm = tr["p"][k], tr["m"][k]
        qc = 2.0 * np.sum(d["gamma"] * (sigma * dp - dm) * (dm - rho * dp))
        rhs = sq(tr["eta"][k + 1], d["P"]) - sq(tr["eta"][k], d["P"]) + sq(tr["r"][k], M_lam) + qc
        close(sq(zt, F), rhs)


def test_region_and_range_lmis_are_tight(x64):
    """With p_bar_j^2 = [W1_j 0] P^-1 [W1_j 0]^T the region LMI is singular PSD and every point
    of eta^T P eta = 1 has |W1_j x| <= p_bar_j; 1% less makes it indefinite. Same for the range."""
    rng = np.random.default_rng(11)
    loop = pendulum()
    weights = small_net(rng)
    s = Theorem1Structure.from_loop(loop, weights)
    P = spd(rng, s.z)
    Pinv = np.linalg.inv(P)
    rows = np.hstack([weights[0], np.zeros((s.widths[0], s.psi))])
    p_bar = np.sqrt(np.einsum("ij,jk,ik->i", rows, Pinv, rows))
    lmis = {k: _np(v) for k, v in region_lmis({"P": P}, s, weights[0], p_bar).items()}
    tight = {k: _np(v) for k, v in region_lmis({"P": P}, s, weights[0], 0.99 * p_bar).items()}
    v = rng.normal(size=(2000, s.z))
    eta = v / np.sqrt(np.einsum("ij,jk,ik->i", v, P, v))[:, None]
    for j in range(s.widths[0]):
        assert np.linalg.eigvalsh(lmis[f"region_{j + 1}"]).min() >= -1e-10
        assert np.linalg.eigvalsh(tight[f"region_{j + 1}"]).min() < 0
        assert np.max(np.abs(eta @ rows[j])) <= p_bar[j] * (1 + 1e-12)
    c_row = np.hstack([_np(loop.plant.C_Gamma), np.zeros((1, s.psi))])
    nu_bar = float(np.sqrt(c_row @ Pinv @ c_row.T)[0, 0])
    assert np.linalg.eigvalsh(_np(range_lmi({"P": P}, s, loop.plant.C_Gamma, nu_bar)["range"])).min() >= -1e-10
    assert np.linalg.eigvalsh(_np(range_lmi({"P": P}, s, loop.plant.C_Gamma, 0.99 * nu_bar)["range"])).min() < 0


def test_ma1_is_affine_in_vartheta_jitted(x64):
    """(ma1) at the midpoint of [1, 5] is the mean of its ends (why imposing it at both ends
    covers the range, DESIGN item 3); the jitted function agrees with the direct call."""
    rng = np.random.default_rng(5)
    loop = pendulum()
    weights = small_net(rng)
    s = Theorem1Structure.from_loop(loop, weights)
    d = random_d(rng, s)
    at = {vt: _jit_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, vt, profile="sound")
          for vt in (1.0, 3.0, 5.0)}
    for name in ("ma1_i1", "ma1_i2"):
        ends = 0.5 * (_np(at[1.0][name]) + _np(at[5.0][name]))
        scale = max(1.0, np.abs(ends).max())
        np.testing.assert_allclose(_np(at[3.0][name]), ends, atol=1e-12 * scale)
    direct = theorem1_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 5.0, profile="sound")
    np.testing.assert_allclose(_np(at[5.0]["ma1_i1"]), _np(direct["ma1_i1"]), atol=1e-12)


def test_errors(x64):
    loop, weights, s, d = random_instance(Theorem1Structure, decision_shapes)
    bad = dict(d, N1=np.zeros((2 * s.n, s.nbar)))
    with pytest.raises(ShapeError, match=r"expected N1 of shape \(21, 4\), got \(4, 21\)"):
        theorem1_lmis(bad, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 3.0)
    with pytest.raises(SettingError, match="vartheta >= 1"):
        theorem1_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 0.5)
    with pytest.raises(SettingError, match="eps1 in"):
        theorem1_lmis(d, s, loop, weights, 0.4, 1.0, 1.5, EPS2, 3.0)
    with pytest.raises(SettingError, match="profile"):
        theorem1_lmis(d, s, loop, weights, 0.4, 1.0, EPS1, EPS2, 3.0, profile="matlab")
    with pytest.raises(ShapeError, match="expected W2 of shape"):
        Theorem1Structure.from_loop(loop, [weights[0], weights[1][:, :2], weights[2]])


def test_structure_of_the_paper_network(paper_net):
    """The shared 2-32-32-1 weights (a Network) give the sizes of Section 5."""
    s = Theorem1Structure.from_loop(pendulum(), paper_net)
    assert (s.widths, s.nbar, s.size, s.blocks) == ((32, 32), 78, 82, (2,))
    Pi_ux, Pi_um, Pi_px, Pi_pm = (_np(m) for m in s.Pi(paper_net))
    W1, W2, W3 = (_np(w) for w in paper_net.weights)
    np.testing.assert_array_equal(Pi_px[:32], W1)
    np.testing.assert_array_equal(Pi_pm[32:, :32], W2)
    np.testing.assert_array_equal(Pi_um[:, 32:], W3)
    assert not Pi_ux.any() and not Pi_px[32:].any() and not Pi_pm[:32].any() and not Pi_um[:, :32].any()
