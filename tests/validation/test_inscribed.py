"""The largest centred ellipse inside a grid set (:mod:`jaxverify.validation.inscribed`):
known sets, and no point outside the set inside the ellipse whatever the set."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from jaxverify.errors import ShapeError
from jaxverify.validation.inscribed import largest_centred_ellipse

G = np.linspace(-3.0, 3.0, 121)  # spacing 0.05
H = G[1] - G[0]
X, Y = np.meshgrid(G, G, indexing="ij")


def _area(P1):
    return np.pi / np.sqrt(np.linalg.det(P1))


def test_disc_inside_a_disc():
    e = largest_centred_ellipse((G, G), X**2 + Y**2 <= 2.0**2)
    # the boundary lies between grid points: within one spacing of the radius
    assert np.pi * 2.0**2 <= e.area <= np.pi * (2.0 + H) ** 2
    assert e.area == pytest.approx(_area(e.P1)) and e.box_limited is False


@pytest.mark.parametrize("theta, a, b", [(0.5, 2.5, 0.4), (2.0, 0.3, 2.8), (0.0, 1.0, 0.05)])
def test_rotated_ellipse_is_found(theta, a, b):
    c, s = np.cos(theta), np.sin(theta)
    u, v = c * X + s * Y, -s * X + c * Y
    e = largest_centred_ellipse((G, G), (u / a) ** 2 + (v / b) ** 2 <= 1.0)
    true = np.pi * a * b
    assert true * (1 - 1e-3) <= e.area <= np.pi * (a + H) * (b + H)
    R = np.array([[c, s], [-s, c]])
    P_true = R.T @ np.diag([1 / a**2, 1 / b**2]) @ R
    # the same ellipse: its matrix scaled to the true one's determinant matches it
    P = e.P1 * np.sqrt(np.linalg.det(P_true) / np.linalg.det(e.P1))
    np.testing.assert_allclose(P, P_true, rtol=0.05, atol=0.05 * np.abs(P_true).max())


def test_the_box_bounds_a_full_set():
    g1 = np.linspace(-1.0, 2.0, 31)
    full = np.ones((31, len(G)), bool)
    e = largest_centred_ellipse((g1, G), full)
    assert e.area == pytest.approx(np.pi * 1.0 * 3.0, rel=1e-3)  # semi-axes 1 (lower face), 3
    assert e.box_limited is True
    limits = np.ones((2, 2), bool)  # every face a limit of the set itself: not box-limited
    assert largest_centred_ellipse((g1, G), full, limit_faces=limits).box_limited is False


def test_origin_outside_the_set_gives_area_zero():
    mask = np.ones_like(X, bool)
    mask[60, 60] = False  # G[60] = 0
    e = largest_centred_ellipse((G, G), mask)
    assert e.area == 0.0 and e.P1 is None


def test_bad_shapes():
    assert largest_centred_ellipse((G, G, G), np.ones((3, 3, 3), bool)) is None
    with pytest.raises(ShapeError, match="mask of shape"):
        largest_centred_ellipse((G, G), np.ones((5, 5), bool))
    with pytest.raises(ShapeError, match="holds the origin"):
        largest_centred_ellipse((G + 4.0, G), np.ones_like(X, bool))


@settings(max_examples=40, deadline=None)
@given(mask=arrays(bool, (13, 17), elements=st.booleans()),
       lo=st.tuples(st.floats(-3.0, -0.1), st.floats(-3.0, -0.1)),
       hi=st.tuples(st.floats(0.1, 3.0), st.floats(0.1, 3.0)))
def test_no_point_outside_the_set_lies_inside(mask, lo, hi):
    axes = (np.linspace(lo[0], hi[0], 13), np.linspace(lo[1], hi[1], 17))
    e = largest_centred_ellipse(axes, mask)
    if e.P1 is None:
        return
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1)[~mask]
    assert np.all(np.einsum("pi,ij,pj->p", pts, e.P1, pts) >= 1 - 1e-9)
    half = np.sqrt(np.diag(np.linalg.inv(e.P1)))  # the ellipse's bounding box, inside the box
    assert np.all(half <= np.minimum(-np.array(lo), np.array(hi)) * (1 + 1e-9))
