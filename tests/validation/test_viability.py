"""The viability kernel: a double integrator whose kernel is known in closed form, the
pendulum's kernel against the states a saturated LQR keeps in the IQC's range, and bad
input."""

import numpy as np
import pytest

import jaxverify as jv
from jaxverify.errors import SettingError, ShapeError
from jaxverify.training import lqr_saturated
from jaxverify.validation import viability_kernel

H, A_MAX = 0.01, 1.0  # Euler step, input bound


def _double_integrator(nu_bound=1.0):
    """``x1+ = x1 + H x2``, ``x2+ = x2 + H u``, ``nu = x1``: no nonlinearity (F = 0)."""
    return jv.Plant(A_Gamma=np.array([[1.0, H], [0.0, 1.0]]), B_Gamma=np.array([[0.0], [H]]),
                    F_Gamma=np.zeros((2, 1)), C_Gamma=np.array([[1.0, 0.0]]),
                    D_Gamma=np.zeros((1, 1)), G_Gamma=np.zeros((1, 1)), nu_bound=nu_bound)


def _braking_margin(x1, x2):
    """How far full braking stops short of ``|x1| = 1`` (continuous time): the kernel is
    where this is >= 0, i.e. ``|x1| <= 1`` and ``|x1 + x2 |x2| / (2 a)| <= 1``."""
    stop = x1 + x2 * np.abs(x2) / (2 * A_MAX)
    return np.minimum(1 - np.abs(x1), 1 - np.abs(stop))


def test_the_double_integrators_kernel_is_the_braking_parabolas():
    # for x2 >= 0: -1 <= x1 <= 1 - x2^2 / (2 a), up to x2 = 2 sqrt(a); the same mirrored
    exact = 16 / 3 * np.sqrt(A_MAX)
    areas = []
    for n1, n2 in ((81, 101), (161, 201)):
        axes = (np.linspace(-1, 1, n1), np.linspace(-2.5, 2.5, n2))
        k = viability_kernel(_double_integrator(), A_MAX, axes, inputs=5)
        assert k.settled and not k.box_limited and k.iterations > 1
        x1, x2 = np.meshgrid(*axes, indexing="ij")
        margin = _braking_margin(x1, x2)
        # the estimate is generous (module docstring): it keeps every state of the closed
        # form, and the states it adds lie near the boundary, within a band that narrows with
        # the grid (the margin, in x1's units, moves by x2 / a per unit of x2: up to 2 at the
        # thin tips, where the most states are added)
        assert k.mask[margin >= 0].all()
        cell = axes[0][1] - axes[0][0]
        assert not k.mask[margin < -25 * cell].any()
        areas.append(k.area)
    # and it shrinks towards the closed form as the grid is refined
    assert exact < areas[1] < areas[0] and areas[1] == pytest.approx(exact, rel=0.1)
    # the premise |x1| <= 1 is the box's x1 faces: the ellipse touching them is not box-limited
    assert k.ellipse.area > 0 and not k.ellipse.box_limited
    pts = np.stack([x1[~k.mask], x2[~k.mask]], -1)
    assert np.einsum("pi,ij,pj->p", pts, k.ellipse.P1, pts).min() >= 1 - 1e-9


def test_a_box_that_cuts_the_kernel_is_reported_or_grown():
    axes = (np.linspace(-1, 1, 81), np.linspace(-0.8, 0.8, 81))  # the kernel reaches |x2| = 2
    cut = viability_kernel(_double_integrator(), A_MAX, axes, inputs=5)
    assert cut.box_limited and cut.settled and cut.area < 0.8 * 16 / 3
    grown = viability_kernel(_double_integrator(), A_MAX, axes, inputs=5, grow_rounds=3)
    # the x2 faces move out to 1.6, then 3.2; the x1 faces are the premise's and stay
    assert not grown.box_limited
    assert grown.axes[1][-1] == pytest.approx(3.2) and grown.axes[0][-1] == 1.0
    assert len(grown.axes[1]) == 81 and grown.area == pytest.approx(16 / 3, rel=0.2)


def test_the_pendulums_kernel_holds_what_a_saturated_lqr_keeps_in_the_range(x64):
    phi, u_max = 0.73, 0.7
    loop = jv.pendulum(phi=phi)
    axes = (np.linspace(-phi, phi, 61), np.linspace(-12, 12, 97))
    k = viability_kernel(loop.plant, u_max, axes)
    assert k.settled and not k.box_limited
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    lqr = lqr_saturated(loop, u_max=u_max)
    kept = np.ones(len(x), bool)
    A, B, F, C = (np.asarray(getattr(loop.plant, f)) for f in ("A_Gamma", "B_Gamma", "F_Gamma",
                                                                "C_Gamma"))
    for _ in range(600):  # 6 s of the loop, sampled at every step
        u = np.asarray(lqr(x)).reshape(len(x), 1)
        x = x @ A.T + u @ B.T + np.asarray(loop.plant.theta(x @ C.T)) @ F.T  # (sys)
        kept &= np.abs(x[:, 0]) <= phi
    kept = (kept & (np.abs(x).max(axis=1) < 1e-2)).reshape(k.mask.shape)  # and converged
    assert kept.sum() > 0.3 * kept.size  # a real test: the LQR keeps a good part of the box
    assert k.mask[kept].all()  # some input keeps those states: the LQR's
    assert k.area >= kept.sum() * (2 * phi) * 24 / kept.size


@pytest.mark.parametrize("bad, error, words", [
    ({"u_max": 0.0}, SettingError, "u_max > 0"),
    ({"inputs": 1}, SettingError, "inputs >= 2"),
    ({"axes": (np.linspace(1, -1, 5), np.linspace(-1, 1, 5))}, ShapeError, "increasing"),
    ({"axes": (np.linspace(0, 1, 5), np.linspace(-1, 1, 5))}, ShapeError, "origin inside"),
    ({"grow_rounds": -1}, SettingError, "grow_rounds >= 0"),
    ({"plant": _double_integrator(nu_bound=None)}, SettingError, "nu_bound"),
])
def test_bad_input_is_refused(bad, error, words):
    args = {"plant": _double_integrator(), "u_max": 1.0,
            "axes": (np.linspace(-1, 1, 5), np.linspace(-1, 1, 5))} | bad
    with pytest.raises(error, match=words):
        viability_kernel(args.pop("plant"), args.pop("u_max"), args.pop("axes"), **args)


def test_one_sparse_product_interpolates_as_map_coordinates():
    """The value iteration's operator (all input levels' bilinear interpolations in one sparse
    matrix) gives what scipy.ndimage.map_coordinates(order=1) gives level by level, at the
    pendulum's steps, including those clamped to the grid's faces."""
    import scipy.ndimage

    from jaxverify.validation.viability import grid_steps, input_levels, interpolation

    plant = jv.pendulum(phi=1.0, profile="sound").plant
    a0, a1 = np.linspace(-1, 1, 23), np.linspace(-3, 3, 31)  # steps leave this box in x2
    levels = input_levels(1, 0.7, 5)
    _, coords, _ = grid_steps(plant, levels, a0, a1)
    assert any(c[1].max() == len(a1) - 1 for c in coords)  # some steps clamped to a face
    V = np.random.default_rng(0).normal(size=(len(a0), len(a1)))
    got = (interpolation(coords, V.shape) @ V.ravel()).reshape(len(levels), -1)
    for level, c in zip(got, coords):
        np.testing.assert_allclose(level, scipy.ndimage.map_coordinates(V, c, order=1,
                                                                        mode="nearest"),
                                   rtol=0, atol=1e-12)


def test_sparse_interpolation_on_the_grid_faces_and_corners():
    """Steps on the last index of either axis, and on the four corners, take the face's
    values as map_coordinates does (the cell index is clamped to the last cell, weight 1 on
    its far side)."""
    import scipy.ndimage

    from jaxverify.validation.viability import interpolation

    n0, n1 = 6, 9  # one step per grid point: the faces' and corners' first, then random ones
    rng = np.random.default_rng(1)
    c0 = np.concatenate([[0.0, n0 - 1, 0.0, n0 - 1, n0 - 1, 2.5, n0 - 1.5, 3.0],
                         rng.uniform(0, n0 - 1, n0 * n1 - 8)])
    c1 = np.concatenate([[0.0, n1 - 1, n1 - 1, 0.0, 4.25, n1 - 1, n1 - 1.0, 7.75],
                         rng.uniform(0, n1 - 1, n0 * n1 - 8)])
    V = rng.normal(size=(n0, n1))
    got = interpolation([(c0, c1)], V.shape) @ V.ravel()
    np.testing.assert_allclose(got, scipy.ndimage.map_coordinates(V, np.stack([c0, c1]),
                                                                  order=1, mode="nearest"),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[:4], [V[0, 0], V[-1, -1], V[0, -1], V[-1, 0]], rtol=0,
                               atol=1e-12)
