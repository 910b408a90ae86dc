"""The MPC and LQR experts and their data sets (jaxverify.training.expert)."""

import json

import numpy as np
import pytest

from jaxverify import pendulum
from jaxverify.errors import SettingError, ShapeError
from jaxverify.training import (
    Dataset, MPCSettings, build_mpc, linearise, load_dataset, lqr_dataset, lqr_gain,
    lqr_saturated, mpc_dataset, sample_box, save_dataset,
)
from tests.helpers import LQR_Q, LQR_R, lqr_gain as helpers_lqr_gain

SOLVER_TOL = 1e-6  # Clarabel meets constraints and optimality to ~1e-8; margin for the first move
EXACT = 1e-12


@pytest.fixture(scope="module")
def loop():
    return pendulum()


@pytest.fixture(scope="module")
def mpc(loop):
    return build_mpc(loop, MPCSettings())


def test_the_prediction_model_is_the_linear_part_for_the_pendulum(loop):
    """omega = x1 - sin x1 has slope 0 at 0: the linearisation is (A_Gamma, B_Gamma)."""
    A, B = linearise(loop)
    np.testing.assert_allclose(A, np.asarray(loop.plant.A_Gamma, np.float64), atol=EXACT)
    np.testing.assert_allclose(B, np.asarray(loop.plant.B_Gamma, np.float64), atol=EXACT)


def test_mpc_respects_the_input_and_state_bounds_in_its_own_prediction(mpc):
    settings, phi = mpc.settings, mpc.phi
    assert phi == pytest.approx(0.73)
    states = sample_box(1, [-0.7, -2.5], [0.7, 2.5], 40)
    solved = 0
    for x0 in states:
        sol = mpc.solve(x0)
        if not sol.ok:
            continue
        solved += 1
        assert sol.u.shape == (settings.horizon, 1) and sol.x.shape == (settings.horizon + 1, 2)
        np.testing.assert_allclose(sol.x[0], x0, atol=SOLVER_TOL)
        np.testing.assert_allclose(sol.x[1:], sol.x[:-1] @ mpc.A.T + sol.u @ mpc.B.T,
                                   atol=SOLVER_TOL)
        assert np.max(np.abs(sol.u)) <= settings.u_max + SOLVER_TOL
        assert np.max(np.abs(sol.x[:, 0])) <= phi + SOLVER_TOL
    assert solved >= 30  # the test looked at feasible states
    saturated = [mpc.solve(x0).u[0, 0] for x0 in ([0.5, 2.0], [-0.5, -2.0])]
    assert np.allclose(np.abs(saturated), settings.u_max, atol=SOLVER_TOL)  # the bound is active


def _riccati_first_gain(A, B, Q, R, P_terminal, horizon):
    """The first move's gain of the unconstrained finite-horizon problem: N - 1 Riccati steps
    back from the terminal cost."""
    P = P_terminal
    for _ in range(horizon - 1):
        P = Q + A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


@pytest.mark.parametrize("terminal_cost, horizon", [("dare", 10), ("dare", 3), ("stage", 300)])
def test_mpc_is_the_lqr_where_no_constraint_is_active(loop, terminal_cost, horizon):
    """Near the origin the MPC's first move is -K x0; the gap allowed is the one the terminal
    cost leaves: zero with the DARE's P, ||K_N - K|| |x0| with P = Q (K_N the horizon-N gain)."""
    mpc = build_mpc(loop, MPCSettings(horizon=horizon, terminal_cost=terminal_cost))
    K_N = _riccati_first_gain(mpc.A, mpc.B, mpc.Q, mpc.R, mpc.P, horizon)
    gap = np.linalg.norm(K_N - mpc.K, 2)
    if terminal_cost == "dare":
        assert gap < 1e-9  # the DARE's P is a fixed point of the recursion
    for x0 in ([0.01, 0.02], [-0.02, 0.01], [0.005, -0.03]):
        x0 = np.asarray(x0)
        sol = mpc.solve(x0)
        assert sol.ok
        assert np.max(np.abs(sol.u)) < 0.5 * mpc.settings.u_max  # constraints inactive
        lqr = -mpc.K @ x0
        assert abs(sol.u[0, 0] - lqr[0]) <= gap * np.linalg.norm(x0) + SOLVER_TOL
        assert abs(lqr[0]) > 100 * (gap * np.linalg.norm(x0) + SOLVER_TOL)  # the test can fail


def test_an_infeasible_state_is_counted_not_dropped(loop):
    states = np.array([[0.1, 0.0], [0.9, 0.0], [0.0, 0.2], [-0.8, 0.1]])  # |x1| > phi = 0.73
    calls = []
    ds = mpc_dataset(loop, MPCSettings(), states, progress=lambda d, t: calls.append((d, t)))
    assert ds.infeasible.tolist() == [1, 3]
    assert ds.infeasible_count == 2 and ds.size == 2 and ds.requested == 4
    np.testing.assert_array_equal(ds.infeasible_states, states[[1, 3]])
    np.testing.assert_array_equal(ds.states, states[[0, 2]])
    assert ds.settings["status_counts"] == {"optimal": 2, "infeasible": 2}
    assert np.all(np.abs(ds.actions) <= 0.7)
    assert calls[-1] == (4, 4) and [d for d, _ in calls] == sorted(d for d, _ in calls)


def test_an_expert_infeasible_everywhere_raises_one_line(loop):
    with pytest.raises(SettingError, match="infeasible at all 2 states") as info:
        mpc_dataset(loop, MPCSettings(), [[1.0, 0.0], [-1.0, 0.0]])
    assert "\n" not in str(info.value)


def test_lqr_expert_is_the_clipped_discrete_lqr(loop):
    expert = lqr_saturated(loop, Q=LQR_Q, R=LQR_R, u_max=0.7)
    np.testing.assert_allclose(expert.K, helpers_lqr_gain(loop), rtol=1e-6)
    states = sample_box(0, [-0.5, -3.0], [0.5, 3.0], 50)
    ds = lqr_dataset(loop, expert, states)
    np.testing.assert_allclose(ds.actions, np.clip(-states @ expert.K.T, -0.7, 0.7), atol=EXACT)
    assert ds.infeasible_count == 0 and ds.size == 50


def test_default_mpc_first_move_equals_the_default_lqr_near_the_origin(loop, mpc):
    states = sample_box(2, [-0.01, -0.01], [0.01, 0.01], 5)
    ds = mpc_dataset(loop, MPCSettings(), states)
    lqr = lqr_dataset(loop, lqr_saturated(loop), states)
    np.testing.assert_allclose(ds.actions, lqr.actions, atol=SOLVER_TOL)
    np.testing.assert_allclose(mpc.K, lqr_gain(mpc.A, mpc.B, 2 * np.eye(2), np.eye(1))[0])


def test_sample_box_is_seeded_and_inside_the_box():
    import jax

    a = sample_box(3, [-1.0, 0.0], [1.0, 2.0], 100)
    np.testing.assert_array_equal(a, sample_box(jax.random.PRNGKey(3), [-1, 0], [1, 2], 100))
    assert a.shape == (100, 2) and not np.array_equal(a, sample_box(4, [-1, 0], [1, 2], 100))
    assert np.all(a >= [-1, 0]) and np.all(a <= [1, 2])
    with pytest.raises(SettingError, match="lower <= upper"):
        sample_box(0, [1.0, 0.0], [0.0, 1.0], 3)
    with pytest.raises(ShapeError, match="box corners"):
        sample_box(0, [0.0, 0.0], [1.0], 3)


def test_dataset_save_load_round_trip(loop, tmp_path):
    ds = mpc_dataset(loop, MPCSettings(), [[0.1, 0.3], [0.9, 0.0], [-0.2, -1.0]])
    npz, js = save_dataset(ds, tmp_path / "sub" / "demo.npz")
    assert (npz.name, js.name) == ("demo.npz", "demo.json")
    assert sorted(p.name for p in npz.parent.iterdir()) == ["demo.json", "demo.npz"]  # no temps
    meta = json.loads(js.read_text())
    assert (meta["size"], meta["infeasible_count"], meta["requested"]) == (2, 1, 3)
    for path in (npz, tmp_path / "sub" / "demo"):
        back = load_dataset(path)
        for field in ("states", "actions", "infeasible", "infeasible_states"):
            np.testing.assert_array_equal(getattr(back, field), getattr(ds, field))
        assert back.settings == json.loads(json.dumps(ds.settings))
        assert back.settings["mpc"]["horizon"] == 10


def test_load_dataset_errors_say_what_was_expected(loop, tmp_path):
    with pytest.raises(SettingError, match="expected a data set file .*missing.npz"):
        load_dataset(tmp_path / "missing")
    ds = Dataset(states=np.zeros((3, 2)), actions=np.zeros((3, 1)),
                 infeasible=np.zeros(0, int), infeasible_states=np.zeros((0, 2)))
    npz, js = save_dataset(ds, tmp_path / "d")
    np.savez(npz, states=np.zeros((3, 2)), actions=np.zeros((2, 1)),
             infeasible=np.zeros(0, int), infeasible_states=np.zeros((0, 2)))
    with pytest.raises(ShapeError, match=r"expected actions of shape \(3, 1\).*got \(2, 1\)"):
        load_dataset(npz)
    js.write_text(json.dumps({"format": "something else"}))
    with pytest.raises(SettingError, match="expected .* of format 'jaxverify-dataset'"):
        load_dataset(npz)
    js.write_text("{not json")
    with pytest.raises(SettingError, match="to be a JSON document"):
        load_dataset(npz)


def test_bad_mpc_settings_raise(loop):
    with pytest.raises(SettingError, match="horizon >= 1"):
        MPCSettings(horizon=0)
    with pytest.raises(SettingError, match="terminal_cost"):
        MPCSettings(terminal_cost="zero")
    with pytest.raises(ShapeError, match=r"expected Q of shape \(2, 2\)"):
        build_mpc(loop, MPCSettings(Q=((1.0, 0.0, 0.0),)))
    with pytest.raises(SettingError, match="R positive definite"):
        build_mpc(loop, MPCSettings(R=0.0))
    with pytest.raises(SettingError, match="installed cvxpy solver"):
        build_mpc(loop, MPCSettings(solver="NOPE"))
