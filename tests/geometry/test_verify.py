import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.geometry.verify import agreement_threshold, surface_agreement
from sufleca.types import Transform9D


def _rot_y(a):
    return rotation_about_axis(np.array([0.0, 1.0, 0.0]), a)


def test_agreement_is_one_at_the_true_pose_and_falls_for_a_half_turn():
    rng = np.random.default_rng(0)
    # an L-shaped object (a chair-like profile): a seat slab and a back slab on one side only
    seat = np.c_[rng.uniform(-0.25, 0.25, 800), np.full(800, 0.45), rng.uniform(-0.25, 0.25, 800)]
    back = np.c_[rng.uniform(-0.25, 0.25, 800), rng.uniform(0.45, 0.9, 800), np.full(800, -0.25)]
    P_cad = np.vstack([seat, back])
    T = Transform9D(_rot_y(0.4), np.array([0.1, -0.2, 2.5]), np.array([1.1, 1.0, 0.9]))
    X_cam = T.apply(P_cad[::3]) + rng.normal(0, 0.003, (len(P_cad[::3]), 3))
    tau = agreement_threshold(X_cam, 0.1, 0.02)
    assert 0.02 <= tau < 0.1
    assert surface_agreement(X_cam, P_cad, T, tau) == 1.0
    turned = Transform9D(T.R @ _rot_y(np.pi), T.t, T.s)
    assert surface_agreement(X_cam, P_cad, turned, tau) < 0.7
    # brute force on the same inputs
    Q = T.apply(P_cad)
    shifted = Transform9D(T.R, T.t + np.array([0.05, 0, 0]), T.s)
    Qs = shifted.apply(P_cad)
    brute = np.mean(np.min(np.linalg.norm(X_cam[:, None] - Qs[None], axis=2), axis=1) <= tau)
    assert surface_agreement(X_cam, P_cad, shifted, tau) == pytest.approx(brute)
    assert np.min(np.linalg.norm(X_cam[:5, None] - Q[None], axis=2), axis=1).max() < tau


def test_nan_samples_are_ignored_and_bad_input_fails():
    X = np.zeros((3, 3))
    P = np.array([[0.0, 0, 0], [np.nan, 0, 0]])
    assert surface_agreement(X, P, Transform9D.identity(), 0.01) == 1.0
    assert surface_agreement(X, P[1:], Transform9D.identity(), 0.01) == 0.0
    with pytest.raises(InputError, match="tau"):
        surface_agreement(X, P, Transform9D.identity(), 0.0)
    with pytest.raises(InputError, match="X_cam"):
        agreement_threshold(np.zeros((0, 3)), 0.1, 0.02)
