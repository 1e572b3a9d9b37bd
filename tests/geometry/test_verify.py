import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.geometry.verify import (
    agreement_threshold,
    free_space_violation,
    refine_translation,
    surface_agreement,
    turned_pose,
)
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


def _box_surface(rng, lo, hi, n=3000):
    """Samples (n,3) on the faces of the box [lo, hi]."""
    P = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    P[np.arange(n), axis] = np.where(side == 1, np.asarray(hi)[axis], np.asarray(lo)[axis])
    return P


def test_turned_pose_keeps_the_posed_box_and_turns_about_up():
    lo, hi = np.array([-0.4, 0.0, -0.2]), np.array([0.4, 0.9, 0.2])
    T = Transform9D(_rot_y(0.3), np.array([0.2, 0.1, 3.0]), np.array([1.2, 1.0, 0.8]))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    box = T.apply(corners)
    for k in range(4):
        Tk = turned_pose(T, k, lo_cad=lo, hi_cad=hi)
        # the same region of the camera frame: the posed corners are the same set
        d = np.linalg.norm(Tk.apply(corners)[:, None] - box[None], axis=2)
        assert d.min(axis=1).max() < 1e-9
        # the CAD's up axis stays the camera-frame up of the pose; the front turns by 90 k degrees
        assert np.allclose(Tk.R[:, 1], T.R[:, 1])
        c = np.clip(Tk.R[:, 2] @ T.R[:, 2], -1, 1)
        assert np.degrees(np.arccos(c)) == pytest.approx([0, 90, 180, 90][k], abs=1e-6)
    assert turned_pose(T, 4, lo_cad=lo, hi_cad=hi) is T
    with pytest.raises(InputError, match="lo_cad"):
        turned_pose(T, 1, lo_cad=hi, hi_cad=lo)


def test_free_space_violation_separates_the_true_pose_from_a_pose_in_front():
    from sufleca.types import Camera

    rng = np.random.default_rng(1)
    cam = Camera(fx=300.0, fy=300.0, cx=80.0, cy=60.0, width=160, height=120)
    lo, hi = np.array([-0.3, -0.3, -0.3]), np.array([0.3, 0.3, 0.3])
    P = _box_surface(rng, lo, hi, 4000)
    T = Transform9D.rigid(np.eye(3), np.array([0.0, 0.0, 3.0]))
    # the depth map of the scene: the box's front face at z = 2.7 in front of a wall at z = 5
    v, u = np.mgrid[0:120, 0:160]
    x, y = (u + 0.5 - cam.cx) / cam.fx, (v + 0.5 - cam.cy) / cam.fy
    on_box = (np.abs(x * 2.7) <= 0.3) & (np.abs(y * 2.7) <= 0.3)
    depth = np.where(on_box, 2.7, 5.0).astype(np.float32)
    # (silhouette-edge samples can fall on background pixels: a few percent)
    assert free_space_violation(depth, cam, P, T_cam_from_cad=T, tau=0.05) < 0.06
    # the same box 0.5 m nearer the camera and 0.4 m to the side floats in seen-through space
    moved = Transform9D.rigid(np.eye(3), np.array([0.4, 0.0, 2.5]))
    assert free_space_violation(depth, cam, P, T_cam_from_cad=moved, tau=0.05) > 0.3
    # invalid depth is not counted; bad input fails with the field's name
    assert free_space_violation(np.zeros_like(depth), cam, P, T_cam_from_cad=moved, tau=0.05) == 0.0
    with pytest.raises(InputError, match="depth"):
        free_space_violation(depth[:10], cam, P, T_cam_from_cad=T, tau=0.05)
    with pytest.raises(InputError, match="tau"):
        free_space_violation(depth, cam, P, T_cam_from_cad=T, tau=0.0)


def test_refine_translation_recovers_a_shift_and_keeps_rotation_and_scale():
    rng = np.random.default_rng(2)
    lo, hi = np.array([-0.4, 0.0, -0.25]), np.array([0.4, 0.8, 0.25])
    P = _box_surface(rng, lo, hi, 6000)
    T = Transform9D(_rot_y(0.5), np.array([0.1, -0.3, 2.8]), np.array([1.1, 0.9, 1.0]))
    # a partial view: only the samples on the faces towards the camera (-z of the camera frame)
    Q = T.apply(P)
    normals_cam = Q - T.apply(((lo + hi) / 2)[None])
    X = Q[(normals_cam[:, 2] < 0)] + rng.normal(0, 0.003, (int((normals_cam[:, 2] < 0).sum()), 3))
    off = Transform9D(T.R, T.t + np.array([0.04, -0.03, 0.05]), T.s)
    tau = agreement_threshold(X, 0.1, 0.02)
    ref = refine_translation(X, P, off, tau=tau, iters=20)
    assert np.linalg.norm(ref.t - T.t) < 0.012 < np.linalg.norm(off.t - T.t)
    assert np.array_equal(ref.R, off.R) and np.array_equal(ref.s, off.s)
    assert surface_agreement(X, P, ref, tau) > surface_agreement(X, P, off, tau)
    with pytest.raises(InputError, match="tau"):
        refine_translation(X, P, off, tau=0.0)


def test_turned_pose_turns_about_the_given_up_axis():
    """A +Z-up CAD turns about +Z (x and y extents swap roles), not about +Y."""
    rng = np.random.default_rng(3)
    from sufleca.geometry.transforms import random_rotation

    T = Transform9D(random_rotation(rng), rng.normal(size=3), np.array([1.1, 0.8, 1.3]))
    lo, hi = np.array([-0.2, -0.5, 0.0]), np.array([0.4, 0.3, 1.0])
    Tk = turned_pose(T, 1, lo_cad=lo, hi_cad=hi, up_cad=np.array([0.0, 0.0, 1.0]))
    # the CAD's up axis maps to the same camera direction: the turn is about it
    np.testing.assert_allclose(Tk.R @ [0, 0, 1], T.R @ [0, 0, 1], atol=1e-12)
    ext = hi - lo
    np.testing.assert_allclose(Tk.s, [T.s[1] * ext[1] / ext[0], T.s[0] * ext[0] / ext[1], T.s[2]])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    a, b = T.apply(corners), Tk.apply(corners)
    np.testing.assert_allclose(np.sort(a, axis=0), np.sort(b, axis=0), atol=1e-9)  # the same posed box
    with pytest.raises(InputError, match="up_cad"):
        turned_pose(T, 1, lo_cad=lo, hi_cad=hi, up_cad=np.array([0.0, 0.7, 0.7]))
