"""A plain NumPy step-by-step reference of the loop and its triggers, written from the paper
and independent of jaxverify's code. Used by tests/test_simulate.py and by
benchmarks/rollout_throughput.py (the per-trajectory baseline).
"""

import numpy as np


def np_policy(weights, u_max, x):
    """(dnn) with tanh, bias-free; returns (raw output, applied input)."""
    m = x
    for W in weights[:-1]:
        m = np.tanh(W @ m)
    raw = weights[-1] @ m
    return raw, (raw if u_max is None else np.clip(raw, -u_max, u_max))


def np_step(mats, eta, u):
    """(aug) with omega = nu - sin(nu), nu = C_Gamma x + D_Gamma u."""
    A, B, C_G, D_G, n = mats
    nu = C_G @ eta[:n] + D_G @ u
    omega = nu - np.sin(nu)
    return A @ eta + B @ np.concatenate([u, omega]), omega


def quad(v, M):
    return float(v @ M @ v)


def reference(mats, weights, u_max, kind, p, x0, steps):
    n = mats[-1]
    z = mats[0].shape[0]
    eta = np.concatenate([x0, np.zeros(z - n)])
    out = {key: [] for key in ("eta", "u", "u_raw", "transmitted", "alpha", "omega")}
    out["eta"].append(eta)
    x_hat = x0
    next_check, next_tx = 0, 0
    alpha_now = alpha_after = p.get("alpha0", 0.0)
    for k in range(steps):
        x = eta[:n]
        alpha = 0.0
        if kind == "periodic":
            send = k % p["vartheta"] == 0
        elif kind.startswith("etc"):
            send = False
            if k == 0:  # first transmission, e = 0
                beta_upd = (p["eps1"] + p["eps2"]) * quad(x, p["Xi1"])
                alpha_after = (1 - p["mu"]) * alpha_now + beta_upd
                send, next_check = True, p["vartheta"]
            elif k == next_check:  # theta_{j,q} = k_q + j vartheta
                alpha_now = alpha_after
                e = x - x_hat
                beta = p["eps1"] * quad(x, p["Xi1"]) + p["eps2"] * quad(x_hat, p["Xi1"]) \
                    - quad(e, p["Xi2"])
                send = alpha_now + p["g"] * beta < 0
                if send and kind == "etc_reset":
                    beta = (p["eps1"] + p["eps2"]) * quad(x, p["Xi1"])
                alpha_after = (1 - p["mu"]) * alpha_now + beta
                next_check = k + p["vartheta"]
            alpha = alpha_now
        else:
            send = k == next_tx
        if send:
            x_hat = x.copy()
        raw, u = np_policy(weights, u_max, x_hat)
        if send and kind == "stc":
            pred, best = eta.copy(), 1
            for s in range(1, p["s_max"] + 1):
                pred, _ = np_step(mats, pred, u)
                xs = pred[:n]
                S = p["eps1"] * quad(xs, p["Xi1"]) + p["eps2"] * quad(x_hat, p["Xi1"]) \
                    - quad(xs - x_hat, p["Xi2"])
                if S >= 0:
                    best = s  # the largest qualifying s (sts1)
            next_tx = k + best
        eta, omega = np_step(mats, eta, u)
        for key, val in (("eta", eta), ("u", u), ("u_raw", raw), ("transmitted", send),
                         ("alpha", alpha), ("omega", omega)):
            out[key].append(val)
    return {key: np.array(val) for key, val in out.items()}
