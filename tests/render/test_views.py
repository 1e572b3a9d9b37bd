from pathlib import Path

import numpy as np
import pytest
import trimesh

from sufleca.config import ViewsConfig
from sufleca.errors import InputError
from sufleca.geometry.camera import lift_depth, project
from sufleca.geometry.transforms import inverse_apply
from sufleca.render.mesh import Mesh, load_mesh
from sufleca.render.renderer import Renderer
from sufleca.render.views import UP_FRAMES, look_at, up_frame, view_cameras, view_direction

POLYHAVEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "polyhaven-furniture"
THETA = (18, 82, 146, 211, 287, 332)
PHI = (58, 63, 56, 61, 54, 60)


def off_centre_box(up_axis="+y") -> Mesh:
    b = trimesh.creation.box((0.6, 1.2, 0.4))
    return Mesh(b.vertices + [0.3, -0.2, 1.0], b.faces, up_axis=up_axis)


def test_six_views_follow_method_section_4():
    mesh = off_centre_box()
    views = view_cameras(mesh, ViewsConfig())
    assert len(views) == 6
    o = np.array([0.3, -0.2, 1.0])
    r = 1.75 * 1.2 + 0.04
    for v, th, ph in zip(views, np.radians(THETA), np.radians(PHI)):
        # +y up: (e1, e2, e3) = (+z, +x, +y)
        d = np.sin(ph) * np.cos(th) * np.array([0, 0, 1]) + np.sin(ph) * np.sin(th) * np.array([1, 0, 0]) \
            + np.cos(ph) * np.array([0, 1, 0])
        eye = o + r * d
        T = v.T_cam_from_cad
        np.testing.assert_allclose(T.s, 1.0)
        np.testing.assert_allclose(-T.R.T @ T.t, eye, atol=1e-9)  # camera centre
        np.testing.assert_allclose(v.eye_cad, eye, atol=1e-9)
        np.testing.assert_allclose(T.R[2], -d, atol=1e-9)  # optical axis looks at o
        # image up (-y_cam) is the up axis projected on the image plane; x_cam is horizontal
        assert abs(T.R[0] @ [0, 1, 0]) < 1e-9 and -T.R[1] @ [0, 1, 0] > 0
        uv, z = project(T.apply(o[None]), v.camera)
        np.testing.assert_allclose(uv[0], [v.camera.cx, v.camera.cy], atol=1e-9)
        np.testing.assert_allclose(z, r, atol=1e-9)
    cam = views[0].camera
    assert (cam.width, cam.height) == (448, 448)
    np.testing.assert_allclose(2 * np.degrees(np.arctan(224 / cam.fy)), 42.5)


@pytest.mark.parametrize("up_axis", sorted(UP_FRAMES))
def test_up_frames_are_right_handed_with_up_third(up_axis):
    E = up_frame(up_axis)
    assert np.isclose(np.linalg.det(E), 1.0)
    np.testing.assert_allclose(E[:, 2], Mesh(np.eye(3), [[0, 1, 2]], up_axis=up_axis).up)
    np.testing.assert_allclose(view_direction(0, 0, up_axis), E[:, 2], atol=1e-12)
    np.testing.assert_allclose(view_direction(90, 90, up_axis), E[:, 1], atol=1e-12)
    views = view_cameras(off_centre_box(up_axis))
    for v in views:
        up = E[:, 2]
        assert -v.T_cam_from_cad.R[1] @ up > 0  # up points up in every image
        # polar angle between the viewing ray (centre -> eye) and up
        d = (v.eye_cad - off_centre_box().center) / np.linalg.norm(v.eye_cad - off_centre_box().center)
        np.testing.assert_allclose(np.degrees(np.arccos(d @ up)), v.polar_deg, atol=1e-9)


def test_look_at_known_pose_and_errors():
    T = look_at([0, 0, 5], [0, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(T.R, np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(T.t, [0, 0, 5], atol=1e-12)
    np.testing.assert_allclose(T.apply(np.array([[1.0, 2.0, 0.0]])), [[1, -2, 5]], atol=1e-12)
    with pytest.raises(InputError, match="parallel"):
        look_at([0, 3, 0], [0, 0, 0], [0, 1, 0])
    with pytest.raises(InputError, match="coincide"):
        look_at([1, 1, 1], [1, 1, 1], [0, 1, 0])


def test_views_frame_the_whole_object():
    mesh = off_centre_box("+z")
    renderer = Renderer(448, 448)
    for v in view_cameras(mesh):
        out = renderer.render(v.camera, [(mesh, v.T_cam_from_cad)])
        ys, xs = np.nonzero(out.mask)
        assert xs.min() > 0 and ys.min() > 0 and xs.max() < 447 and ys.max() < 447
        assert out.mask.mean() > 0.05


def polyhaven_files():
    if not POLYHAVEN.is_dir() or not list(POLYHAVEN.glob("*.gltf")):
        pytest.skip(f"reference data {POLYHAVEN} absent")
    return sorted(POLYHAVEN.glob("*.gltf"))


def test_polyhaven_views_are_textured_and_point_maps_agree_with_depth():
    renderer = Renderer(448, 448)
    for f in polyhaven_files():
        mesh = load_mesh(f)
        for v in view_cameras(mesh)[:2]:
            out = renderer.render(v.camera, [(mesh, v.T_cam_from_cad)], background=(0, 0, 0))
            assert out.mask.sum() > 2000, f.name
            assert out.rgb[out.mask].astype(float).std(axis=0).min() > 3, f.name  # textured, not flat
            X_cam, pix = lift_depth(out.depth, v.camera)
            err = np.linalg.norm(inverse_apply(v.T_cam_from_cad, X_cam) - out.points_cad[pix[:, 1], pix[:, 0]],
                                 axis=1)
            assert err.max() < 1e-3, f.name
            lo, hi = mesh.bounds
            pts = out.points_cad[out.mask]
            assert np.all(pts >= lo - 1e-4) and np.all(pts <= hi + 1e-4)
