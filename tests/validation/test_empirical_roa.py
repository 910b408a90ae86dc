"""The empirical region of attraction (:func:`jaxverify.validation.empirical_roa`): the growing
box, the converged and the valid set, and their JSON, on loops whose behaviour is known."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

from jaxverify.errors import SettingError, ShapeError
from jaxverify.network import network_from_weights
from jaxverify.simulate import CONVERGE_TOL, rollout, rollout_batch
from jaxverify.systems import Plant, augment, pendulum, sector_iqc
from jaxverify.triggers import Periodic
from jaxverify.validation import empirical_roa
from jaxverify.validation.empirical_roa import ROA_BOX_SCALE, ROA_MAX_SCALE, roa_max_box
from tests.helpers import lqr_gain, lqr_weights

PHI = 0.73
A_UNSTABLE = 1.1  # x+ = a x + u per axis, |u| <= U_MAX: the loop returns iff |x_i| < U_MAX/(a-1)
U_MAX = 0.1
GAIN = 0.6  # u = sat(-GAIN x): a - GAIN = 0.5 inside the linear zone
STEPS = 200  # the square loop: from |x_i| <= 0.99 to 1e-3 in ~60 steps; outside it grows 1.1^k
R_ELLIPSE = 0.1


@pytest.fixture
def square(x64):
    """Two decoupled unstable scalar loops with saturated feedback: the region of attraction
    is the open square ``|x_i| < 1`` (``U_MAX / (A_UNSTABLE - 1)``), bounded in every
    direction; the ellipse is the disc of radius ``R_ELLIPSE``."""
    plant = Plant(A_Gamma=A_UNSTABLE * jnp.eye(2), B_Gamma=jnp.eye(2),
                  F_Gamma=jnp.zeros((2, 1)), C_Gamma=jnp.asarray([[1.0, 0.0]]),
                  D_Gamma=jnp.zeros((1, 2)), G_Gamma=jnp.zeros((1, 1)))
    loop = augment(plant, sector_iqc(0.0, 1.0))
    net = network_from_weights([-GAIN * np.eye(2)], u_max=U_MAX)
    return loop, net, np.eye(2) / R_ELLIPSE**2, U_MAX / (A_UNSTABLE - 1)


def _grid_points(roa):
    return np.stack(np.meshgrid(*roa.axes, indexing="ij"), axis=-1).reshape(-1, len(roa.axes))


def _ring_mask(shape):
    ring = np.ones(shape, bool)
    ring[tuple(slice(1, -1) for _ in shape)] = False
    return ring


def test_box_grows_until_its_boundary_does_not_converge(square):
    loop, net, P1, edge = square
    roa = empirical_roa(loop, net, Periodic(1), P1, grid=12, steps=STEPS)
    assert roa.rounds >= 2 and len(roa.boxes) == roa.rounds + 1
    np.testing.assert_allclose(roa.boxes[0][:, 1], ROA_BOX_SCALE * R_ELLIPSE)
    for small, big in zip(roa.boxes, roa.boxes[1:]):  # every round moved a face out
        assert np.all(big[:, 0] <= small[:, 0]) and np.all(big[:, 1] >= small[:, 1])
        assert np.any(big != small)
    assert not roa.mask[_ring_mask(roa.mask.shape)].any()  # the final boundary: not converged
    assert roa.box_limited is False
    assert np.all(roa.box[:, 1] > edge) and np.all(roa.box[:, 1] < ROA_MAX_SCALE * R_ELLIPSE)
    # the last box before it still had converged points on its boundary (inside the square)
    assert np.all(roa.boxes[-2][:, 1] < edge)
    expected = np.abs(_grid_points(roa)).max(axis=1) < edge
    np.testing.assert_array_equal(roa.mask.ravel(), expected)
    assert roa.converged_area == pytest.approx(expected.mean() * np.prod(np.ptp(roa.box, 1)))


def test_fixed_box_without_rounds(square):
    loop, net, P1, _ = square
    roa = empirical_roa(loop, net, Periodic(1), P1, grid=9, steps=STEPS, max_rounds=0)
    assert roa.rounds == 0 and roa.max_box is None
    np.testing.assert_allclose(roa.box[:, 1], ROA_BOX_SCALE * R_ELLIPSE)
    assert roa.fraction == 1.0 and roa.box_limited is True  # the whole fixed box converges


@pytest.mark.parametrize("max_box,max_rounds", [(4.0, 10), ([[-0.2, 0.4], [-0.3, 0.5]], 10),
                                                 (None, 1)])
def test_box_limited_by_the_cap_or_the_rounds(square, max_box, max_rounds):
    loop, net, P1, edge = square
    roa = empirical_roa(loop, net, Periodic(1), P1, grid=9, steps=STEPS, max_box=max_box,
                        max_rounds=max_rounds)
    cap = roa_max_box(loop, P1, max_box)
    np.testing.assert_array_equal(roa.max_box, cap)
    assert np.all(roa.box[:, 0] >= cap[:, 0]) and np.all(roa.box[:, 1] <= cap[:, 1])
    assert roa.rounds <= max_rounds
    assert np.all(np.abs(roa.box) < edge)  # the box stopped inside the region of attraction
    assert roa.box_limited is True and roa.mask[_ring_mask(roa.mask.shape)].any()
    if max_box is not None:
        np.testing.assert_allclose(roa.box, cap)  # grown up to the cap


def test_default_cap_is_the_iqc_range_on_x1(x64):
    loop = pendulum()
    P1 = np.diag([1 / 0.5**2, 1 / 2.0**2])
    cap = roa_max_box(loop, P1)
    np.testing.assert_allclose(cap[0], [-PHI, PHI])
    np.testing.assert_allclose(cap[1], [-ROA_MAX_SCALE * 2.0, ROA_MAX_SCALE * 2.0])
    np.testing.assert_allclose(roa_max_box(loop, P1, 3.0), [[-1.5, 1.5], [-6.0, 6.0]])
    for bad, err in ((0.0, SettingError), (float("inf"), SettingError), (True, ShapeError),
                     ([[0.0, 1.0]], ShapeError), ([[1.0, 0.0], [-1.0, 1.0]], ShapeError)):
        with pytest.raises(err, match="max_box"):
            roa_max_box(loop, P1, bad)


def test_bad_rounds_and_disjoint_cap(square):
    loop, net, P1, _ = square
    with pytest.raises(SettingError, match="max_rounds"):
        empirical_roa(loop, net, Periodic(1), P1, grid=3, steps=5, max_rounds=-1)
    with pytest.raises(SettingError, match="overlap"):
        empirical_roa(loop, net, Periodic(1), P1, grid=3, steps=5,
                      max_box=[[1.0, 2.0], [-1.0, 1.0]])


@pytest.fixture
def lqr_pendulum(x64):
    """The pendulum with a linear LQR controller (no saturation) and its Lyapunov ellipse
    scaled to ``|x1| <= 0.1``."""
    loop = pendulum()
    A, B = np.asarray(loop.plant.A_Gamma), np.asarray(loop.plant.B_Gamma)
    X = sla.solve_discrete_are(A, B, np.diag([100.0, 10.0]), np.eye(1))
    K = np.linalg.solve(B.T @ X @ B + np.eye(1), B.T @ X @ A)
    P = sla.solve_discrete_lyapunov((A - B @ K).T, np.eye(2))
    return loop, network_from_weights([-K]), P * np.linalg.inv(P)[0, 0] / 0.1**2


def test_valid_set_excludes_a_state_that_leaves_the_iqc_range(lqr_pendulum):
    """From (0.5, 20) the angle overshoots |x1| = phi before the LQR loop brings it back."""
    loop, net, P1 = lqr_pendulum
    x0 = np.array([0.5, 20.0])
    tr = rollout(loop, net, Periodic(1), x0, 400)
    x = np.asarray(tr.x)
    assert np.abs(x[:, 0]).max() > PHI and np.linalg.norm(x[-1]) <= CONVERGE_TOL
    roa = empirical_roa(loop, net, Periodic(1), P1, grid=5, box=[[-0.5, 0.5], [-20.0, 20.0]],
                        steps=400, max_rounds=0, phi=PHI)
    i = np.flatnonzero(np.all(_grid_points(roa) == x0, axis=1))[0]
    assert roa.mask.ravel()[i] and not roa.valid_mask.ravel()[i]
    assert not np.any(roa.valid_mask & ~roa.mask)  # valid is a subset of converged
    assert roa.valid_area < roa.converged_area and roa.invalid_counts["x1_range"] > 0
    assert roa.valid_checks == ("x1_range", "alpha_negative")
    assert roa.certified_to_empirical == pytest.approx(roa.certified_area / roa.valid_area)
    assert roa.certified_to_converged == pytest.approx(roa.certified_area / roa.converged_area)
    assert roa.area == roa.valid_area
    assert roa.certified_to_empirical > roa.certified_to_converged


def _full_rollouts(loop, net, trigger, roa, steps):
    """Per grid point: converged, max |x1|, max_j |W1_j x_hat| over the held states, the
    largest applied |u| (NumPy, from full rollouts)."""
    tr = rollout_batch(loop, net, trigger, _grid_points(roa), steps, summary=False)
    x, sent = np.asarray(tr.x), np.asarray(tr.transmitted)
    W1 = np.asarray(net.weights[0])
    pre = np.abs(x[:, :-1] @ W1.T).max(axis=2)
    return {"converged": np.linalg.norm(x[:, -1], axis=1) <= CONVERGE_TOL,
            "x1": np.abs(x[..., 0]).max(axis=1),
            "held": np.where(sent, pre, 0).max(axis=1),
            "all_steps": np.abs(x @ W1.T).max(axis=(1, 2)),
            "u": np.where(sent, np.abs(np.asarray(tr.u)).max(axis=2), 0).max(axis=1)}


def test_valid_set_matches_full_rollouts(x64):
    """Every premise at once (x1 range, region at the held states, applied |u| <= u_bound)
    against NumPy on full rollouts; each one excludes some converged point here."""
    loop, steps, trig = pendulum(), 300, Periodic(2)
    net = network_from_weights(lqr_weights(), u_max=0.7)
    P1 = np.diag([1 / 0.1**2, 1 / 1.2**2])
    p_bar, u_bound = 1.0, 0.69
    roa = empirical_roa(loop, net, trig, P1, grid=9, steps=steps, max_box=6.0, phi=PHI,
                        p_bar=p_bar, u_bound=u_bound)
    ref = _full_rollouts(loop, net, trig, roa, steps)
    np.testing.assert_array_equal(roa.mask.ravel(), ref["converged"])
    ok = {"x1_range": ref["x1"] <= PHI, "preactivation": ref["held"] <= p_bar,
          "u_bound": ref["u"] <= u_bound}
    expected = ref["converged"] & ok["x1_range"] & ok["preactivation"] & ok["u_bound"]
    np.testing.assert_array_equal(roa.valid_mask.ravel(), expected)
    for name, good in ok.items():
        assert roa.invalid_counts[name] == int((ref["converged"] & ~good).sum()) > 0, name
    assert 0 < roa.valid_fraction < roa.fraction


def test_region_is_checked_at_the_held_states(x64):
    """A point whose trajectory leaves the region between two transmissions only is valid:
    p_bar is put between its held and its all-steps maximum. The first neuron sees x1, which
    keeps growing after x(0) when x2(0) pushes it (the second sees x2 only weakly)."""
    loop, steps, trig = pendulum(), 300, Periodic(5)
    W1 = np.diag([1.0, 0.01])
    net = network_from_weights([W1, -lqr_gain(loop) @ np.linalg.inv(W1)])  # linearisation -K
    P1 = np.diag([1 / 0.1**2, 1 / 1.0**2])
    kw = {"grid": 7, "steps": steps, "box": [[-0.3, 0.3], [-8.0, 8.0]], "max_rounds": 0}
    ref = _full_rollouts(loop, net, trig, empirical_roa(loop, net, trig, P1, **kw), steps)
    gap = np.where(ref["converged"], ref["all_steps"] - ref["held"], -np.inf)
    i = int(np.argmax(gap))
    assert gap[i] > 0
    p_bar = 0.5 * (ref["held"][i] + ref["all_steps"][i])
    roa = empirical_roa(loop, net, trig, P1, p_bar=p_bar, **kw)
    assert roa.valid_mask.ravel()[i] and roa.invalid_counts["preactivation"] > 0
    np.testing.assert_array_equal(roa.valid_mask.ravel(),
                                  ref["converged"] & (ref["held"] <= p_bar))


def test_json_round_trip(square):
    loop, net, P1, _ = square
    roa = empirical_roa(loop, net, Periodic(1), P1, grid=8, steps=STEPS, phi=0.5)
    doc = json.loads(json.dumps(roa.to_json_dict(), allow_nan=False))
    old = {"grid", "box", "fraction", "area", "certified_area", "certified_to_empirical",
           "ellipse_points", "ellipse_not_converged", "seconds"}
    new = {"valid_fraction", "valid_area", "converged_area", "certified_to_converged",
           "box_limited", "valid_box_limited", "rounds", "boxes", "max_box", "valid_checks",
           "invalid_counts", "ellipse_not_valid", "converged_fraction"}
    assert old | new <= set(doc)
    for key in (old | new) - {"box", "boxes", "max_box", "grid", "valid_checks", "seconds"}:
        assert doc[key] == getattr(roa, key.replace("converged_fraction", "fraction")), key
    np.testing.assert_array_equal(doc["box"], roa.box)
    assert len(doc["boxes"]) == roa.rounds + 1 and doc["valid_checks"] == list(roa.valid_checks)
    assert doc["grid"] == [8, 8] and doc["invalid_counts"]["x1_range"] > 0
    # the square loop converges for |x1| < 1 > phi = 0.5: the valid set stops at phi, and
    # its faces at |x1| = phi do not count as limiting
    X = _grid_points(roa)
    assert not np.any(roa.valid_mask.ravel() & (np.abs(X[:, 0]) > 0.5))
    assert doc["box_limited"] is False and doc["valid_box_limited"] is False


def test_largest_centred_ellipses(square):
    """The square loop's RoA is the square |x_i| < 1: the largest centred ellipse in it is the
    unit disc. With phi = 0.5 the valid set is the strip |x1| <= 0.5 of it, whose largest
    centred ellipse has semi-axes 0.5 and 1; the range set (converged, |x1| <= phi) is the
    same strip; the strip's faces at the IQC's range do not make it box-limited."""
    loop, net, P1, edge = square
    roa = empirical_roa(loop, net, Periodic(1), P1, grid=41, steps=STEPS)
    h = max(a[1] - a[0] for a in roa.axes)
    assert roa.range_inscribed is None  # the range is not checked
    assert np.pi * edge**2 * (1 - 1e-3) <= roa.inscribed.area <= np.pi * (edge + h) ** 2
    assert roa.certified_to_inscribed == pytest.approx(roa.certified_area / roa.inscribed.area)
    strip = empirical_roa(loop, net, Periodic(1), P1, grid=41, steps=STEPS, phi=0.5)
    h = max(a[1] - a[0] for a in strip.axes)
    for e in (strip.inscribed, strip.range_inscribed):
        assert np.pi * 0.5 * edge * (1 - 1e-3) <= e.area <= np.pi * (0.5 + h) * (edge + h)
        assert e.box_limited is False
    doc = json.loads(json.dumps(strip.to_json_dict(), allow_nan=False))
    assert doc["inscribed"]["area"] == strip.inscribed.area
    np.testing.assert_array_equal(doc["range_inscribed"]["P1"], strip.range_inscribed.P1)
