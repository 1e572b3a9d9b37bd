import numpy as np
import pytest
import trimesh
from matplotlib.path import Path
from scipy.spatial import ConvexHull

from sufleca.errors import InputError, RenderError
from sufleca.geometry.camera import lift_depth
from sufleca.geometry.transforms import inverse_apply, random_rotation, rotation_about_axis
from sufleca.render import renderer as renderer_mod
from sufleca.render.mesh import Mesh
from sufleca.render.renderer import Renderer, RenderOutput, projection_matrix
from sufleca.types import Camera, Transform9D

W, H = 320, 240


@pytest.fixture(scope="module")
def renderer():
    return Renderer(W, H)


@pytest.fixture(scope="module")
def camera():
    # deliberately non-square pixels and an off-centre principal point
    return Camera(fx=300.0, fy=280.0, cx=150.0, cy=130.0, width=W, height=H)


def box_mesh(extents=(1.0, 1.0, 1.0), name="box") -> Mesh:
    b = trimesh.creation.box(extents)
    return Mesh(b.vertices, b.faces, name=name)


def pose(seed: int, z: float = 3.0, s=(1.0, 1.0, 1.0)) -> Transform9D:
    rng = np.random.default_rng(seed)
    return Transform9D(random_rotation(rng), np.array([0.1, -0.05, z]), np.asarray(s, float))


def test_projection_matrix_maps_points_to_pixel_centres(camera):
    P = projection_matrix(camera, 0.1, 5.0)
    X = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 0.1], [0.0, 0.0, 5.0]])
    clip = np.c_[X, np.ones(3)] @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    u = (ndc[:, 0] + 1) / 2 * W - 0.5
    v = (ndc[:, 1] + 1) / 2 * H - 0.5
    np.testing.assert_allclose(u, camera.fx * X[:, 0] / X[:, 2] + camera.cx, atol=1e-9)
    np.testing.assert_allclose(v, camera.fy * X[:, 1] / X[:, 2] + camera.cy, atol=1e-9)
    np.testing.assert_allclose(ndc[:, 2], [-1 + 2 * (1 / 0.1 - 1 / 2.0) / (1 / 0.1 - 1 / 5.0), -1, 1], atol=1e-9)


@pytest.mark.parametrize("scale", [(1.0, 1.0, 1.0), (1.6, 0.7, 1.2)])
def test_point_map_agrees_with_depth_and_camera(renderer, camera, scale):
    mesh = box_mesh((0.8, 0.5, 0.6))
    T = pose(1, z=2.5, s=scale)
    out = renderer.render(camera, [(mesh, T)])
    assert out.mask.sum() > 5000
    X_cam, pix = lift_depth(out.depth, camera)
    assert len(X_cam) == out.mask.sum()
    p_cad = inverse_apply(T, X_cam)
    err = np.linalg.norm(p_cad - out.points_cad[pix[:, 1], pix[:, 0]], axis=1)
    assert err.max() < 1e-3
    # the point map lies on the box surface
    half = np.array([0.4, 0.25, 0.3])
    on_face = np.abs(np.abs(out.points_cad[out.mask]) - half).min(axis=1)
    assert on_face.max() < 1e-4
    assert np.all(np.isnan(out.points_cad[~out.mask])) and np.all(out.depth[~out.mask] == 0)


def test_unit_cube_silhouette_and_depth_are_analytic(renderer, camera):
    mesh = box_mesh()
    T = Transform9D.rigid(rotation_about_axis(np.array([1.0, 2.0, 0.5]), 0.7), [0.15, 0.1, 3.2])
    out = renderer.render(camera, [(mesh, T)])
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    Xc = T.apply(corners)
    uv = np.c_[camera.fx * Xc[:, 0] / Xc[:, 2] + camera.cx, camera.fy * Xc[:, 1] / Xc[:, 2] + camera.cy]
    hull = Path(uv[ConvexHull(uv).vertices])
    vv, uu = np.mgrid[0:H, 0:W]
    analytic = hull.contains_points(np.c_[uu.ravel(), vv.ravel()]).reshape(H, W)
    iou = (analytic & out.mask).sum() / (analytic | out.mask).sum()
    assert iou >= 0.99
    # depth at the pixel nearest the centre of the face most squarely facing the camera
    normals_cad = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    centres_cam = T.apply(0.5 * normals_cad)
    n_cam = normals_cad @ T.R.T
    facing = -(n_cam * centres_cam).sum(1) / np.linalg.norm(centres_cam, axis=1)
    k = int(np.argmax(facing))
    c, n = centres_cam[k], n_cam[k]
    u, v = np.rint(camera.fx * c[0] / c[2] + camera.cx), np.rint(camera.fy * c[1] / c[2] + camera.cy)
    ray = np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
    z_true = (n @ c) / (n @ ray)
    assert abs(out.depth[int(v), int(u)] - z_true) < 1e-3
    # the normal map shows that face's normal, facing the camera
    np.testing.assert_allclose(out.normals_cam[int(v), int(u)], n, atol=1e-3)


def test_nearer_object_wins_where_objects_overlap(renderer, camera):
    a, b = box_mesh((0.6, 0.6, 0.6), "a"), box_mesh((0.4, 0.4, 0.4), "b")
    far_pose = Transform9D.rigid(np.eye(3), [0.0, 0.0, 3.0])
    near_pose = Transform9D.rigid(np.eye(3), [0.2, 0.1, 2.0])
    for objects, near_id, far_id in (([(a, far_pose), (b, near_pose)], 2, 1),
                                     ([(b, near_pose), (a, far_pose)], 1, 2)):
        out = renderer.render(camera, objects)
        u, v = int(camera.fx * 0.2 / 1.8 + camera.cx), int(camera.fy * 0.1 / 1.8 + camera.cy)
        assert out.instance[v, u] == near_id
        assert abs(out.depth[v, u] - 1.8) < 1e-3
        assert out.instance[int(camera.cy - 25), int(camera.cx - 25)] == far_id
        assert set(np.unique(out.instance)) == {0, 1, 2}
        # each pixel's points are in its own object's CAD frame
        X_cam, pix = lift_depth(out.depth, camera)
        ids = out.instance[pix[:, 1], pix[:, 0]]
        for idx, (_, T) in enumerate(objects):
            sel = ids == idx + 1
            err = np.linalg.norm(inverse_apply(T, X_cam[sel]) - out.points_cad[pix[sel, 1], pix[sel, 0]], axis=1)
            assert err.max() < 1e-3


def test_background_colour_and_image(renderer, camera):
    mesh = box_mesh((0.5, 0.5, 0.5))
    T = Transform9D.rigid(np.eye(3), [0, 0, 2.0])
    out = renderer.render(camera, [(mesh, T)], background=(10, 200, 30))
    assert np.all(out.rgb[~out.mask] == [10, 200, 30])
    img = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    out = renderer.render(camera, [(mesh, T)], background=img)
    np.testing.assert_array_equal(out.rgb[~out.mask], img[~out.mask])
    assert not np.array_equal(out.rgb[out.mask], img[out.mask])
    empty = renderer.render(camera, [], background=img)
    np.testing.assert_array_equal(empty.rgb, img)
    assert not empty.mask.any() and np.isnan(empty.points_cad).all()


def test_texture_orientation_and_colour_sources(renderer, camera):
    # a quad facing the camera; texture top half red, bottom half blue; uv with v up (OBJ convention)
    V = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], float)  # CAD y up
    F = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)  # CAD y up <-> v up
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[:32] = (255, 0, 0)
    tex[32:] = (0, 0, 255)
    quad = Mesh(V, F, uv=uv, texture=tex)
    # camera y is down: flip CAD y (and z, to keep a rotation) so CAD +y appears up in the image
    T = Transform9D.rigid(np.diag([1.0, -1.0, -1.0]), [0, 0, 2.0])
    out = renderer.render(camera, [(quad, T)], ambient=1.0)
    cx, cy = int(camera.cx), int(camera.cy)
    top, bottom = out.rgb[cy - 30, cx], out.rgb[cy + 30, cx]
    assert top[0] > 200 and top[2] < 50 and bottom[2] > 200 and bottom[0] < 50
    colored = Mesh(V, F, vertex_colors=np.tile([[0, 255, 0]], (4, 1)))
    out = renderer.render(camera, [(colored, T)], ambient=1.0)
    np.testing.assert_array_equal(out.rgb[cy, cx], [0, 255, 0])
    out = renderer.render(camera, [(quad, T), (colored, Transform9D.rigid(T.R, [1.2, 0, 2.0]))],
                          flat_color=0.5, ambient=1.0)
    assert np.all(np.abs(out.rgb[out.mask].astype(int) - 128) <= 1)
    # headlight Lambert: a face tilted by 60 degrees gets ambient + (1 - ambient) cos 60
    tilted = Transform9D.rigid(rotation_about_axis(np.array([0.0, 1.0, 0.0]), np.pi / 3) @ T.R, [0, 0, 2.0])
    out = renderer.render(camera, [(colored, tilted)], ambient=0.2)
    assert abs(int(out.rgb[cy, cx, 1]) - round(255 * (0.2 + 0.8 * 0.5))) <= 2


def test_mesh_cache_is_reused_and_bounded(camera):
    r = Renderer(W, H, max_cached_meshes=2)
    meshes = [box_mesh(name=f"m{i}") for i in range(3)]
    T = Transform9D.rigid(np.eye(3), [0, 0, 3.0])
    for _ in range(3):
        r.render(camera, [(meshes[0], T)])
    assert r.n_cached_meshes == 1
    for m in meshes:
        out = r.render(camera, [(m, T)])
        assert out.mask.any()
    assert r.n_cached_meshes == 2
    r.release()


def test_invalid_inputs_raise_input_error(renderer, camera):
    mesh = box_mesh()
    T = Transform9D.rigid(np.eye(3), [0, 0, 3.0])
    with pytest.raises(InputError, match="does not match"):
        renderer.render(Camera(100, 100, 50, 50, 101, 101), [(mesh, T)])
    with pytest.raises(InputError, match="background"):
        renderer.render(camera, [(mesh, T)], background=np.zeros((5, 5, 3), np.uint8))
    with pytest.raises(InputError, match="objects\\[0\\]"):
        renderer.render(camera, [(mesh, T.matrix())])
    with pytest.raises(InputError, match="near/far"):
        renderer.render(camera, [(mesh, T)], near=2.0, far=1.0)


def test_missing_backend_raises_render_error_with_install_hint(monkeypatch):
    import moderngl

    def broken(*args, **kwargs):
        raise RuntimeError("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", broken)
    with pytest.raises(RenderError, match="apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"):
        renderer_mod.gl_context.__wrapped__()


def test_render_output_is_frozen(renderer, camera):
    out = renderer.render(camera, [])
    assert isinstance(out, RenderOutput)
    with pytest.raises(AttributeError):
        out.rgb = None
    assert out.rgb.dtype == np.uint8 and out.depth.dtype == np.float32 and out.instance.dtype == np.int32
    assert out.points_cad.shape == (H, W, 3) and out.normals_cam.shape == (H, W, 3)


def test_point_map_agrees_with_depth_on_reference_mesh_with_anisotropic_pose(renderer, camera):
    from pathlib import Path

    from sufleca.render.mesh import load_mesh

    path = Path(__file__).resolve().parents[3] / "shared" / "data" / "polyhaven-furniture" / \
        "painted_wooden_cabinet_1k.gltf"
    if not path.exists():
        pytest.skip(f"reference mesh {path} absent")
    mesh = load_mesh(path)
    T = Transform9D(random_rotation(np.random.default_rng(4)), np.array([0.0, 0.0, 0.0]),
                    np.array([1.3, 0.8, 1.1]))
    T = Transform9D(T.R, -T.apply(mesh.center[None])[0] + [0.05, 0.0, 3.0], T.s)  # centre at z = 3
    out = renderer.render(camera, [(mesh, T)])
    assert out.mask.sum() > 3000
    X_cam, pix = lift_depth(out.depth, camera)
    err = np.linalg.norm(inverse_apply(T, X_cam) - out.points_cad[pix[:, 1], pix[:, 0]], axis=1)
    assert err.max() < 1e-3
