"""Render-and-compare verification on rendered scenes with a known answer."""

import numpy as np
import pytest
import trimesh

from sufleca.config import RenderCompareConfig
from sufleca.data.procedural import make_object
from sufleca.geometry.camera import lift_depth
from sufleca.geometry.transforms import compose, rotation_about_axis, rotation_angle_deg
from sufleca.geometry.verify import turned_pose
from sufleca.render.mesh import Mesh
from sufleca.render.renderer import Renderer
from sufleca.render.views import look_at
from sufleca.types import Camera, Transform9D
from sufleca.verification import FAILED_SCORE, crop_view, refine_pose, score_pose, verify_render

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)
CFG = RenderCompareConfig()
WEIGHTS = (CFG.depth_weight, CFG.silhouette_weight, CFG.free_space_weight)
BOUNDS = (0.05, 5.0, 2.0)


def _wall(T_cam_from_world: Transform9D, centre: np.ndarray) -> tuple[Mesh, Transform9D]:
    """A large plane behind the object (world frame), so that depth outside the mask is valid and farther."""
    box = trimesh.creation.box((8.0, 8.0, 0.02))
    return Mesh(box.vertices, box.faces, name="wall"), compose(
        T_cam_from_world, Transform9D(np.eye(3), centre + np.array([0.0, 0.0, -1.5]), np.ones(3)))


def _scene(mesh: Mesh, s=(1.1, 0.9, 1.0), occluder: bool = False, azimuth: float = 0.7):
    """Render ``mesh`` at a known 9D pose in front of a wall; returns (T_true, mask, depth, X_cam)."""
    c = mesh.center
    eye = c + 2.2 * np.array([np.sin(azimuth), 0.5, np.cos(azimuth)])
    up = mesh.up if mesh.up_axis in ("+y", "+z") else np.array([0.0, 1.0, 0.0])
    T_cw = look_at(eye, c, up)
    T_true = compose(T_cw, Transform9D(np.eye(3), np.zeros(3), np.asarray(s, float)))
    objs = [(mesh, T_true), _wall(T_cw, c)]
    if occluder:  # a board in front of the object's right third (camera frame), 30 cm nearer
        X = T_true.apply(mesh.vertices)
        z = X[:, 2].min() - 0.3
        x_lo, x_hi = np.min(X[:, 0] / X[:, 2]) * z, np.max(X[:, 0] / X[:, 2]) * z  # at the board's depth
        w = (x_hi - x_lo) / 3
        box = trimesh.creation.box((w, 4.0, 0.02))
        T_box = Transform9D(np.eye(3), np.array([x_hi - w / 2, np.median(X[:, 1]), z]), np.ones(3))
        objs.append((Mesh(box.vertices, box.faces, name="occluder"), T_box))
    out = Renderer(CAM.width, CAM.height).render(CAM, objs, near=0.05, far=20.0)
    mask = out.instance == 1
    depth = out.depth.copy()
    X = lift_depth(depth, CAM, mask)
    return T_true, mask, depth, X[0]


def _errors(T, T_ref):
    return (np.linalg.norm(T.t - T_ref.t), rotation_angle_deg(T.R, T_ref.R),
            100 * np.max(np.abs(T.s / T_ref.s - 1)))


@pytest.fixture(scope="module")
def chair_scene():
    mesh = make_object("chair", 3).mesh
    return (mesh, *_scene(mesh))


@pytest.mark.parametrize("k", [1, 2])
def test_turned_hypothesis_is_turned_back(chair_scene, k):
    """A fit turned by 90 or 180 degrees about up: the stage picks the true pose."""
    mesh, T_true, mask, depth, X = chair_scene
    lo, hi = mesh.bounds
    T_wrong = turned_pose(T_true, k, lo_cad=lo, hi_cad=hi, up_cad=mesh.up)
    view = crop_view(mask, depth, CAM, size=CFG.size, margin=CFG.crop_margin)
    out = verify_render(mesh, [(0, T_wrong)], view, X_obs_cam=X, cfg=CFG, scale_bounds=BOUNDS)
    assert out.chosen.turn_deg == (360 - 90 * k) % 360
    t_err, r_err, s_err = _errors(out.T_cam_from_cad, T_true)
    assert r_err < 2.0 and t_err < 0.02 and s_err < 3.0
    assert out.confident


def test_turns_follow_the_mesh_up_axis():
    """A +Z-up CAD (the chair rotated so its up is +Z): the stage turns it about +Z."""
    base = make_object("chair", 3).mesh
    R = rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.pi / 2)  # +Y -> +Z
    mesh = Mesh(base.vertices @ R.T, base.faces, vertex_colors=base.vertex_colors, up_axis="+z", name="chair_z")
    T_true, mask, depth, X = _scene(mesh)
    lo, hi = mesh.bounds
    T_wrong = turned_pose(T_true, 1, lo_cad=lo, hi_cad=hi, up_cad=mesh.up)
    np.testing.assert_allclose(T_wrong.R.T @ T_true.R @ np.array([0.0, 0.0, 1.0]), [0, 0, 1], atol=1e-9)
    view = crop_view(mask, depth, CAM, size=CFG.size, margin=CFG.crop_margin)
    out = verify_render(mesh, [(0, T_wrong)], view, X_obs_cam=X, cfg=CFG, scale_bounds=BOUNDS)
    assert out.chosen.turn_deg == 270
    assert rotation_angle_deg(out.T_cam_from_cad.R, T_true.R) < 2.0


def _perturbed(T, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    axis = rng.normal(size=3)
    dR = rotation_about_axis(axis / np.linalg.norm(axis), np.deg2rad(8.0))
    dt = rng.normal(size=3)
    dt = 0.05 * dt / np.linalg.norm(dt)
    return Transform9D(dR @ T.R, T.t + dt, T.s * np.array([1.1, 0.9, 1.1]))


@pytest.mark.parametrize("category", ["cabinet", "chair", "sofa"])
@pytest.mark.parametrize("occluded", [False, True])
def test_refinement_recovers_a_perturbed_pose(category, occluded):
    """5 cm, 8 degrees, 10 % per axis: recovered within 1 cm, 1 degree, 2 % on an unoccluded view.
    With about a third of the mask cut by an occluder it still converges: within 1 degree, and the
    translation and scale errors shrink (how far the object reaches behind the occluder is not seen,
    so its extent there stays open)."""
    mesh = make_object(category, 2).mesh
    T_true, mask, depth, X = _scene(mesh, occluder=occluded)
    if occluded:
        full = _scene(mesh)[1]
        assert 0.2 < 1 - mask.sum() / full.sum() < 0.45  # the occluder hides about a third
    view = crop_view(mask, depth, CAM, size=CFG.size, margin=CFG.crop_margin)
    T0 = _perturbed(T_true)
    tau = 0.02
    s0, out0 = score_pose(mesh, T0, view, tau=tau, weights=WEIGHTS)
    X = X[np.linspace(0, len(X) - 1, CFG.max_observed_points).astype(int)]
    ref = refine_pose(mesh, T0, s0, start_render=out0, view=view, X_obs_cam=X, tau=tau, weights=WEIGHTS,
                      rounds=12, icp_steps=3, scale_bounds=BOUNDS)
    t_err, r_err, s_err = _errors(ref.T_cam_from_cad, T_true)
    if occluded:  # every error shrinks from the start's 5 cm, 8 degrees, 10 %; the rotation is exact
        assert t_err < 0.04 and r_err < 1.0 and s_err < 9.0, (t_err, r_err, s_err)
    else:
        assert t_err < 0.01 and r_err < 1.0 and s_err < 2.0, (t_err, r_err, s_err)
    assert ref.score.score > s0.score and ref.steps >= 1


def test_free_space_and_occluders():
    """A pose rendered in front of the observed wall outside the mask scores worse than the truth; an
    occluder in front of the object does not lower the true pose's free-space term."""
    mesh = make_object("cabinet", 2).mesh
    T_true, mask, depth, _ = _scene(mesh)
    view = crop_view(mask, depth, CAM, size=CFG.size, margin=CFG.crop_margin)
    true_score, _ = score_pose(mesh, T_true, view, tau=0.02, weights=WEIGHTS)
    shifted = Transform9D(T_true.R, T_true.t + np.array([0.25, 0.0, -0.3]), T_true.s)  # sideways, nearer
    bad, _ = score_pose(mesh, shifted, view, tau=0.02, weights=WEIGHTS)
    assert bad.free_space > 0.2 and bad.score < true_score.score - 0.3
    assert true_score.free_space < 0.02 and true_score.depth_agreement > 0.9
    T_occ, mask_o, depth_o, _ = _scene(mesh, occluder=True)
    view_o = crop_view(mask_o, depth_o, CAM, size=CFG.size, margin=CFG.crop_margin)
    occ_score, _ = score_pose(mesh, T_occ, view_o, tau=0.02, weights=WEIGHTS)
    assert occ_score.free_space < 0.02  # rendered pixels behind the occluder are not violations
    assert occ_score.depth_agreement > 0.9 and occ_score.silhouette > 0.9


def test_a_pose_that_renders_nothing_fails_quietly_and_results_repeat(chair_scene):
    mesh, T_true, mask, depth, X = chair_scene
    view = crop_view(mask, depth, CAM, size=CFG.size, margin=CFG.crop_margin)
    behind = Transform9D(T_true.R, T_true.t * np.array([1, 1, -1]), T_true.s)
    sc, out = score_pose(mesh, behind, view, tau=0.02, weights=WEIGHTS)
    assert sc.score == FAILED_SCORE and sc.failed and out is None
    aside = Transform9D(T_true.R, T_true.t + np.array([5.0, 0.0, 0.0]), T_true.s)  # outside the crop
    assert score_pose(mesh, aside, view, tau=0.02, weights=WEIGHTS)[0].failed
    a = verify_render(mesh, [(0, behind), (1, T_true)], view, X_obs_cam=X, cfg=CFG, scale_bounds=BOUNDS)
    b = verify_render(mesh, [(0, behind), (1, T_true)], view, X_obs_cam=X, cfg=CFG, scale_bounds=BOUNDS)
    assert a.chosen.view == 1 and a.to_dict() == b.to_dict()
    np.testing.assert_array_equal(a.T_cam_from_cad.matrix(), b.T_cam_from_cad.matrix())
