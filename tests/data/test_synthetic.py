import numpy as np
import pytest

from sufleca.data.dataset import CATEGORIES, FrameDataset
from sufleca.data.make import make_dataset
from sufleca.data.noc import noc_from_points
from sufleca.data.synthetic import (
    SPLITS,
    SceneConfig,
    make_counterpart,
    make_scene,
    rectangles_overlap,
    render_frame,
)
from sufleca.errors import InputError


def _render_alone(renderer, frame, mesh, T):
    return renderer.render(frame.camera, [(mesh, T)], near=0.05, far=20.0)


@pytest.fixture(scope="module")
def clean_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    make_dataset(root, "val", 3, seed=4, degrade="none", progress=False)
    return FrameDataset(root)


@pytest.fixture(scope="module")
def renderer():
    from sufleca.render.renderer import Renderer

    return Renderer(640, 480)


def test_gt_masks_depth_and_nocs_are_reproduced_by_rendering_each_cad_alone(clean_dataset, renderer):
    n_checked = 0
    for frame in clean_dataset:
        assert frame.camera.width == 640 and frame.camera.height == 480
        assert abs(frame.camera.fx - 577.87) < 1e-6 and frame.camera.cx == 319.5
        # no degradation: the input masks are the GT instance map (of the annotated instances)
        annotated = np.isin(frame.instance_gt, [o.instance_id for o in frame.objects])
        np.testing.assert_array_equal(frame.masks, np.where(annotated, frame.instance_gt, 0))
        np.testing.assert_array_equal(frame.depth, frame.depth_gt)
        for obj in frame.objects:
            mesh = clean_dataset.load_mesh(obj.gt_mesh_file)
            alone = _render_alone(renderer, frame, mesh, obj.T_cam_from_cad)
            m_alone = alone.instance > 0
            seen = frame.instance_gt == obj.instance_id
            # pixels of the lone render hidden by something nearer in the scene
            occluded = m_alone & ~seen & (frame.depth_gt > 0) & (frame.depth_gt < alone.depth - 0.002)
            expected = m_alone & ~occluded
            iou = (expected & seen).sum() / (expected | seen).sum()
            assert iou >= 0.98, (frame.frame_id, obj.category, iou)
            both = seen & m_alone
            assert np.abs(frame.depth_gt[both] - alone.depth[both]).max() <= 0.0006  # mm on disk
            # NOCs of the annotated pixels are those of the CAD surface rendered at the GT pose
            ann = both & np.all(np.isfinite(frame.noc), -1)
            assert ann.sum() >= 0.95 * both.sum()
            ref = noc_from_points(alone.points_cad[ann], mesh)
            assert np.linalg.norm(frame.noc[ann] - ref, axis=1).mean() < 0.01
            assert -1e-3 <= np.nanmin(frame.noc) and np.nanmax(frame.noc) <= 1 + 1e-3
            # visible fraction (measured on 4x smaller renders) against the full-size ratio
            assert abs(obj.visible_fraction - min(1.0, seen.sum() / m_alone.sum())) < 0.1
            n_checked += 1
    assert n_checked >= 3


def test_world_poses_are_consistent_across_views(clean_dataset):
    from sufleca.geometry.transforms import compose

    frames = list(clean_dataset)
    assert len({f.scene_id for f in frames}) == 1
    by_id = {}
    for f in frames:
        for o in f.objects:
            T_w = compose(f.T_world_from_cam, o.T_cam_from_cad)
            by_id.setdefault(o.instance_id, []).append(T_w.matrix())
    for mats in by_id.values():
        for M in mats[1:]:
            np.testing.assert_allclose(M, mats[0], atol=1e-6)


@pytest.mark.slow
def test_objects_stand_on_the_floor_without_interpenetrating_and_every_category_appears():
    from scipy.spatial import ConvexHull

    cfg = SceneConfig(n_views=1, seed_range=SPLITS["train"])
    seen = set()
    n_objects = 0
    for seed in range(200):
        scene = make_scene(seed, cfg)
        hulls = []
        for o in scene.objects:
            seen.add(o.category)
            X = o.T_world_from_cad.apply(o.mesh.vertices)
            assert abs(X[:, 1].min() - cfg.floor_height) < 1e-3
            hx, hz = scene.room_xz[0] / 2, scene.room_xz[1] / 2
            assert np.abs(X[:, 0]).max() < hx and np.abs(X[:, 2]).max() < hz
            xz = X[:, [0, 2]]
            hulls.append(xz[ConvexHull(xz).vertices])
        n_objects += len(hulls)
        # independent check on the posed vertices: the x/z convex hulls of two objects standing on
        # the same floor are disjoint (a separating axis exists among the hull edge normals)
        for i in range(len(hulls)):
            for j in range(i + 1, len(hulls)):
                assert _hulls_disjoint(hulls[i], hulls[j]), (seed, i, j)
    assert seen == set(CATEGORIES)
    assert n_objects >= 200 * 2.5


def _hulls_disjoint(a, b):
    """a, b: (n,2) convex polygons (hull vertices in order)."""
    for h in (a, b):
        e = np.roll(h, -1, 0) - h
        n = np.stack([-e[:, 1], e[:, 0]], 1)
        pa, pb = a @ n.T, b @ n.T
        if np.any((pa.max(0) <= pb.min(0)) | (pb.max(0) <= pa.min(0))):
            return True
    return False


def test_cameras_are_scannet_like():
    cfg = SceneConfig()
    for seed in range(20):
        scene = make_scene(seed, cfg)
        for view in scene.views:
            eye = view.T_world_from_cam.t
            assert 1.2 - 1e-9 <= eye[1] <= 1.7 + 1e-9
            forward = view.T_world_from_cam.R[:, 2]  # camera z in the world
            assert forward[1] < 0  # looking down
            for o in scene.objects:
                d = np.linalg.norm(o.T_world_from_cad.apply(o.mesh.center[None])[0] - eye)
                assert 1.0 <= d <= 5.0


def test_rectangles_overlap():
    sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert rectangles_overlap(sq, sq + 0.5)
    assert not rectangles_overlap(sq, sq + [1.2, 0])
    assert rectangles_overlap(sq, sq + [1.02, 0], margin=0.05)
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    diamond = (sq - 0.5) @ np.array([[c, -s], [s, c]]).T + [1.5, 1.5]  # its lower-left edge misses (1, 1)
    assert not rectangles_overlap(sq, diamond)  # the bounding boxes overlap, the shapes do not
    assert rectangles_overlap(sq, diamond - 0.2)


def test_counterpart_keeps_poses_and_changes_appearance(renderer):
    scene = make_scene(11)
    cp = make_counterpart(scene, 5, swap_probability=1.0)
    assert cp.room == [] and len(cp.backgrounds) == len(scene.views)
    for a, b in zip(scene.objects, cp.objects):
        assert a.instance_id == b.instance_id and a.category == b.category and a.mesh_id != b.mesh_id
        # the swapped object fills the same world box
        Xa = a.T_world_from_cad.apply(a.mesh.bounds)
        Xb = b.T_world_from_cad.apply(b.mesh.bounds)
        np.testing.assert_allclose(np.sort(Xa, 0), np.sort(Xb, 0), atol=1e-6)
    same = make_counterpart(scene, 5, swap_probability=0.0)
    for a, b in zip(scene.objects, same.objects):
        np.testing.assert_array_equal(a.mesh.vertices[a.mesh.faces], b.mesh.vertices[b.mesh.faces])
        np.testing.assert_allclose(a.T_world_from_cad.matrix(), b.T_world_from_cad.matrix())
    f0 = render_frame(scene, renderer, 0)
    f1 = render_frame(same, renderer, 0)
    np.testing.assert_array_equal(f0.instance_gt, f1.instance_gt)
    assert np.abs(f0.rgb.astype(int) - f1.rgb.astype(int)).mean() > 10


def test_scene_is_deterministic_and_seeds_differ():
    a, b, c = make_scene(3), make_scene(3), make_scene(4)
    assert [o.mesh_id for o in a.objects] == [o.mesh_id for o in b.objects]
    for x, y in zip(a.objects, b.objects):
        np.testing.assert_array_equal(x.T_world_from_cad.matrix(), y.T_world_from_cad.matrix())
    assert [o.mesh_id for o in a.objects] != [o.mesh_id for o in c.objects]


def test_make_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(InputError, match="split"):
        make_dataset(tmp_path / "a", "nope", 1, progress=False)
    with pytest.raises(InputError, match="n must"):
        make_dataset(tmp_path / "a", "train", 0, progress=False)
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x").write_text("x")
    with pytest.raises(InputError, match="not empty"):
        make_dataset(tmp_path / "b", "train", 1, progress=False)
    with pytest.raises(InputError, match="not found"):
        make_dataset(tmp_path / "c", "real-assets", 1, assets_dir=tmp_path / "none", progress=False)
