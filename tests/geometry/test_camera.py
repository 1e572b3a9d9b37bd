import numpy as np

from sufleca.geometry.camera import lift_depth, project
from sufleca.types import Camera


def test_lift_then_project_is_identity():
    cam = Camera(300, 310, 31.5, 23.5, 64, 48)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4, (48, 64)).astype(np.float32)
    depth[::7, ::5] = 0
    X, pix = lift_depth(depth, cam)
    assert len(X) == np.count_nonzero(depth)
    uv, z = project(X, cam)
    np.testing.assert_allclose(uv, pix, atol=1e-9)
    np.testing.assert_allclose(z, depth[pix[:, 1], pix[:, 0]], rtol=1e-6)


def test_plane_lifts_onto_plane():
    cam = Camera(200, 200, 39.5, 29.5, 80, 60)
    n, d = np.array([0.1, -0.3, 1.0]), 2.0  # plane n.X = d
    v, u = np.mgrid[0:60, 0:80]
    rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, float)], -1)
    depth = (d / (rays @ n)).astype(np.float32)
    X, _ = lift_depth(depth, cam, max_depth=5.0)
    np.testing.assert_allclose(X @ n, d, rtol=1e-5)


def test_mask_and_max_depth():
    cam = Camera(100, 100, 4.5, 4.5, 10, 10)
    depth = np.full((10, 10), 3.0, np.float32)
    depth[0, 0] = 6.0
    mask = np.zeros((10, 10), bool)
    mask[:2, :2] = True
    X, pix = lift_depth(depth, cam, mask, max_depth=5.0)
    assert len(X) == 3 and not any((pix == [0, 0]).all(1))
