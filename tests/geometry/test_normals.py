"""geometry.normals: analytic plane / sphere, a rendered box against the renderer's own normals,
holes, degraded depth, and the model-input grid."""

import numpy as np
import pytest
import trimesh

from sufleca.data.degrade import MonoDepthConfig, degrade_depth
from sufleca.errors import InputError
from sufleca.geometry.normals import model_input_normals, normals_from_depth
from sufleca.geometry.transforms import random_rotation
from sufleca.render.mesh import Mesh
from sufleca.render.renderer import Renderer
from sufleca.types import Camera, Transform9D

CAM = Camera(fx=420.0, fy=400.0, cx=150.0, cy=110.0, width=320, height=240)


def _rays(cam=CAM):
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    return np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1, 1)))


def _plane_depth(n, d, cam=CAM):
    """Depth of the plane n.X = d (n unit, facing the camera: n_z < 0)."""
    return (d / (_rays(cam) @ n)).astype(np.float32)


def _sphere(centre, radius, cam=CAM):
    r = _rays(cam)
    dirs = r / np.linalg.norm(r, axis=-1, keepdims=True)
    b = dirs @ centre
    disc = b ** 2 - (centre @ centre - radius ** 2)
    hit = disc > 0
    X = dirs * (b - np.sqrt(np.maximum(disc, 0)))[..., None]
    normal = (X - centre) / radius
    return np.where(hit, X[..., 2], 0).astype(np.float32), normal, hit


def test_plane_normals_match_analytic():
    n = np.array([0.3, -0.25, -1.0])
    n /= np.linalg.norm(n)
    depth = _plane_depth(n, n @ np.array([0.1, 0.0, 2.5]))
    for est in (normals_from_depth(depth, CAM), model_input_normals(depth, CAM, 64)):
        assert np.isfinite(est).all()
        assert np.median(_angle_deg(est, n)) < 0.5
        np.testing.assert_allclose(np.linalg.norm(est, axis=-1), 1, atol=1e-4)


def test_sphere_normals_match_analytic_and_face_the_camera():
    depth, normal, hit = _sphere(np.array([0.1, -0.05, 3.0]), 0.9)
    est = normals_from_depth(depth, CAM)
    assert np.isnan(est[~hit]).all()  # zero depth: no normal
    assert np.nanmedian(_angle_deg(est[hit], normal[hit])) < 2.0
    r = _rays()
    fin = np.isfinite(est).all(-1) & hit
    assert fin.mean() > 0.95 * hit.mean()
    assert (np.sum(est[fin] * r[fin], axis=-1) < 0).all()  # n . X < 0
    coarse = model_input_normals(depth, CAM, 128)  # (128,128,3) over the whole (resized) image
    iu = np.round((np.arange(128) + 0.5) * CAM.width / 128 - 0.5).astype(int)
    iv = np.round((np.arange(128) + 0.5) * CAM.height / 128 - 0.5).astype(int)
    ref, inside = normal[iv][:, iu], hit[iv][:, iu]
    ok = inside & np.isfinite(coarse).all(-1)
    assert ok.sum() > 0.8 * inside.sum()
    assert np.median(_angle_deg(coarse[ok], ref[ok])) < 4.0  # a 32-cell grid smooths the curvature


def test_rendered_box_matches_the_renderers_normals():
    renderer = Renderer(CAM.width, CAM.height)
    try:
        box = trimesh.creation.box((0.8, 0.6, 0.7))
        T = Transform9D(random_rotation(np.random.default_rng(3)), np.array([0.05, 0.0, 2.4]), np.ones(3))
        out = renderer.render(CAM, [(Mesh(box.vertices, box.faces, name="box"), T)])
    finally:
        renderer.release()
    est = normals_from_depth(out.depth, CAM)
    m = out.mask & np.isfinite(est).all(-1)
    assert m.sum() > 0.9 * out.mask.sum()
    assert np.median(_angle_deg(est[m], out.normals_cam[m])) < 2.0


def test_holes_zero_and_nonfinite_depth_give_nan_never_a_crash():
    n = np.array([0.0, 0.0, -1.0])
    depth = _plane_depth(n, -2.0)
    depth[50:90, 60:140] = 0
    depth[10, :] = np.nan
    depth[20, 5] = np.inf
    depth[30, 30] = -1
    est = normals_from_depth(depth, CAM)
    assert np.isnan(est[60:80, 80:120]).all()
    assert np.isnan(est[10]).all() and np.isnan(est[20, 5]).all() and np.isnan(est[30, 30]).all()
    ok = np.isfinite(est).all(-1)
    assert ok.mean() > 0.8 and np.median(_angle_deg(est[ok], n)) < 0.5
    assert np.isnan(normals_from_depth(np.zeros((240, 320), np.float32), CAM)).all()
    assert np.isnan(model_input_normals(np.zeros((240, 320), np.float32), CAM, 64)).all()
    tiny = Camera(2.0, 2.0, 0.5, 0.5, 2, 2)
    assert model_input_normals(np.ones((2, 2), np.float32), tiny, 32).shape == (32, 32, 3)


def test_degraded_depth_gives_bounded_errors():
    depth, normal, hit = _sphere(np.array([0.0, 0.0, 2.6]), 1.0)
    wall = _plane_depth(np.array([0.0, 0.0, -1.0]), -4.0)
    depth = np.where(hit, depth, wall).astype(np.float32)
    normal = np.where(hit[..., None], normal, np.array([0.0, 0.0, -1.0]))
    clean = model_input_normals(depth, CAM, 64)
    errs = []
    for seed in range(3):
        noisy = degrade_depth(depth, MonoDepthConfig(), seed)
        est = model_input_normals(noisy, CAM, 64)
        ok = np.isfinite(est).all(-1) & np.isfinite(clean).all(-1)
        assert ok.mean() > 0.9
        errs.append(np.median(_angle_deg(est[ok], clean[ok])))
    assert max(errs) < 12.0, errs
    # the full-resolution normals of the same noisy depth are far worse: the grid's averaging matters
    full = normals_from_depth(degrade_depth(depth, MonoDepthConfig(), 0), CAM)
    okf = np.isfinite(full).all(-1)
    assert np.median(_angle_deg(full[okf], normal[okf])) > 2 * max(errs)


def test_bad_shapes_are_one_line_errors():
    with pytest.raises(InputError, match="does not match the camera"):
        normals_from_depth(np.ones((10, 10), np.float32), CAM)
    with pytest.raises(InputError, match="expected"):
        model_input_normals(np.ones((240, 320, 1), np.float32), CAM, 64)
