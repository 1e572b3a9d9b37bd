"""Extent refit (``geometry.extent.cover_observed_extent``): known answers."""

import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.geometry.extent import cover_observed_extent
from sufleca.geometry.transforms import random_rotation
from sufleca.types import Transform9D

BOUNDS = np.array([[-0.5, 0.0, -0.25], [0.5, 1.0, 0.25]])


def _box_points(bounds, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(bounds[0], bounds[1], size=(n, 3))


def _pose(seed=1):
    rng = np.random.default_rng(seed)
    return Transform9D(random_rotation(rng), np.array([0.3, -0.2, 3.0]), np.array([1.2, 0.9, 1.1]))


def test_points_inside_the_fitted_box_leave_the_pose_unchanged():
    T = _pose()
    X = T.apply(_box_points(BOUNDS))
    out = cover_observed_extent(T, X, BOUNDS, percentile=1.0, max_change=1.5)
    np.testing.assert_allclose(out.s, T.s, atol=1e-12)
    np.testing.assert_allclose(out.t, T.t, atol=1e-12)
    np.testing.assert_array_equal(out.R, T.R)


def test_a_box_too_small_and_off_centre_grows_to_cover_the_object():
    truth = _pose()
    X = truth.apply(_box_points(BOUNDS, n=20000))
    # the fit: right rotation, 20 % too small along x, shifted by 10 cm along the CAD's z axis
    small = Transform9D(truth.R, truth.t + truth.R @ np.array([0.0, 0.0, 0.1]), truth.s * np.array([0.8, 1.0, 1.0]))
    out = cover_observed_extent(small, X, BOUNDS, percentile=0.0, max_change=1.5)
    # x grows back to the truth; z grows to cover both the shifted box and the object
    assert out.s[0] == pytest.approx(truth.s[0], rel=2e-3)
    assert out.s[1] == pytest.approx(truth.s[1], rel=2e-3)
    zlen = truth.s[2] * 0.5 + 0.1  # the union of [-0.275, 0.275] and [-0.175, 0.375] in metres along z
    assert out.s[2] == pytest.approx(zlen / 0.5, rel=2e-3)
    # every observed point is now inside the box
    Y = ((X - out.t) @ out.R) / out.s
    assert np.all(Y >= BOUNDS[0] - 1e-9) and np.all(Y <= BOUNDS[1] + 1e-9)


def test_growth_is_capped_and_few_points_change_nothing():
    T = _pose()
    X = T.apply(_box_points(BOUNDS) * 3.0)  # an observation three times the box
    out = cover_observed_extent(T, X, BOUNDS, percentile=1.0, max_change=1.5)
    np.testing.assert_allclose(out.s, 1.5 * T.s)
    same = cover_observed_extent(T, X[:1], BOUNDS, percentile=1.0, max_change=1.5)
    assert same is T


def test_invalid_arguments_are_refused():
    T = _pose()
    X = T.apply(_box_points(BOUNDS, n=10))
    with pytest.raises(InputError, match="percentile"):
        cover_observed_extent(T, X, BOUNDS, percentile=50, max_change=1.5)
    with pytest.raises(InputError, match="max_change"):
        cover_observed_extent(T, X, BOUNDS, percentile=1, max_change=0.9)
    with pytest.raises(InputError, match="bounds"):
        cover_observed_extent(T, X, BOUNDS[::-1], percentile=1, max_change=1.5)
    with pytest.raises(InputError, match="X_cam"):
        cover_observed_extent(T, X[:, :2], BOUNDS, percentile=1, max_change=1.5)
