import numpy as np
import pytest

from sufleca.data.appearance import pattern
from sufleca.data.procedural import CATEGORIES, SYMMETRY, make_object, mesh_id
from sufleca.errors import InputError
from sufleca.geometry.transforms import rotation_about_axis

# Plausible real-world bounding boxes (metres): (min, max) of the largest extent
LARGEST = {"bathtub": (1.3, 1.9), "bed": (1.8, 2.4), "bin": (0.2, 0.9), "bookshelf": (0.5, 2.2),
           "cabinet": (0.4, 2.0), "chair": (0.6, 1.2), "display": (0.35, 1.3), "sofa": (1.2, 3.0),
           "table": (0.4, 1.9)}


def _shape_descriptor(mesh, n=4000, bins=4):
    """Area-weighted surface histogram on a bins^3 grid over the box normalised per axis: invariant
    to anisotropic scaling, so two instances that differ only in size have the same descriptor."""
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    pts, _ = trimesh.sample.sample_surface(tm, n, seed=0)
    u = (pts - mesh.bounds[0]) / mesh.extents
    idx = np.clip((u * bins).astype(int), 0, bins - 1)
    h = np.bincount(idx[:, 0] * bins * bins + idx[:, 1] * bins + idx[:, 2], minlength=bins ** 3)
    return h / h.sum()


@pytest.mark.parametrize("category", CATEGORIES)
def test_canonical_frame_sizes_params_and_determinism(category):
    a = make_object(category, 3)
    b = make_object(category, 3)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    np.testing.assert_array_equal(a.mesh.vertex_colors, b.mesh.vertex_colors)
    assert a.params == b.params and a.symmetry == b.symmetry
    structural = {k for k in a.params if k != "seed"}
    assert len(structural) >= 5, structural
    n_colours = []
    for seed in range(6):
        o = make_object(category, seed)
        lo, hi = o.mesh.bounds
        assert abs(lo[1]) < 1e-6 and abs(lo[0] + hi[0]) < 1e-6 and abs(lo[2] + hi[2]) < 1e-6
        assert LARGEST[category][0] <= o.mesh.largest_extent <= LARGEST[category][1], (seed, o.mesh.extents)
        assert o.mesh.up_axis == "+y" and o.category == category and o.symmetry in SYMMETRY[category]
        n_colours.append(len(np.unique(o.mesh.vertex_colors, axis=0)))
    assert max(n_colours) >= 2  # parts coloured from a palette (one-part instances have one colour)


@pytest.mark.parametrize("category", CATEGORIES)
def test_instances_differ_in_shape_not_only_size(category):
    objs = [make_object(category, s) for s in range(8)]
    desc = np.array([_shape_descriptor(o.mesh) for o in objs])
    dist = np.abs(desc[:, None] - desc[None]).sum(-1)
    off = dist[~np.eye(len(objs), dtype=bool)]
    assert np.median(off) > 0.1, np.round(off, 3)
    # and structural (discrete or continuous) parameters change across seeds
    keys = [k for k in objs[0].params if k != "seed"]
    varying = [k for k in keys if len({str(o.params.get(k)) for o in objs}) > 1]
    assert len(varying) >= 5


def test_appearance_seed_and_texture_change_colour_not_shape():
    a = make_object("chair", 5)
    b = make_object("chair", 5, appearance_seed=77)
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    assert not np.array_equal(a.mesh.vertex_colors, b.mesh.vertex_colors)
    t = make_object("chair", 5, textured=True)
    assert t.mesh.has_texture and t.mesh.uv.min() >= 0 and t.mesh.uv.max() <= 1
    np.testing.assert_allclose(t.mesh.bounds, a.mesh.bounds, atol=1e-6)
    assert mesh_id("chair", 5) != mesh_id("chair", 5, 77) != mesh_id("chair", 5, textured=True)


def _hausdorff_after_rotation(mesh, angle, n=3000):
    """Max distance from the rotated surface samples to the mesh (exact point-to-triangle)."""
    o3d = pytest.importorskip("open3d")
    import trimesh

    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(mesh.vertices, mesh.faces, process=False), n, seed=0)
    R = rotation_about_axis([0, 1, 0], angle)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return float(scene.compute_distance(o3d.core.Tensor((pts @ R.T).astype(np.float32))).numpy().max())


@pytest.mark.slow
@pytest.mark.parametrize("category", ["bin", "table", "bathtub", "bookshelf", "chair", "cabinet"])
def test_symmetry_labels_match_the_geometry(category):
    seen = set()
    for seed in range(16):
        o = make_object(category, seed)
        seen.add(o.symmetry)
        d180 = _hausdorff_after_rotation(o.mesh, np.pi)
        if o.symmetry == "__SYM_NONE":
            assert d180 > 0.005, (seed, d180)
            continue
        assert d180 < 0.003, (seed, o.symmetry, d180)
        d90 = _hausdorff_after_rotation(o.mesh, np.pi / 2)
        assert (d90 < 0.003) == (o.symmetry in ("__SYM_ROTATE_UP_4", "__SYM_ROTATE_UP_INF")), (seed, d90)
        d37 = _hausdorff_after_rotation(o.mesh, np.radians(37))
        assert (d37 < 0.005) == (o.symmetry == "__SYM_ROTATE_UP_INF"), (seed, d37)
    if category in ("bin", "table"):
        assert len(seen) >= 2


def test_round_pedestal_table_is_inf_and_rect_table_is_2():
    labels = {}
    for seed in range(200):
        o = make_object("table", seed)
        key = (o.params["top_shape"], o.params["leg_style"], o.params["pedestal_base"], o.params["stretchers"])
        labels.setdefault(key, set()).add(o.symmetry)
    assert labels[("round", "pedestal", "disc", False)] == {"__SYM_ROTATE_UP_INF"}
    assert labels[("round", "pedestal", "cross", False)] == {"__SYM_ROTATE_UP_4"}
    assert labels[("square", "four", "disc", False)] == {"__SYM_ROTATE_UP_4"}
    assert labels[("rect", "four", "disc", False)] == {"__SYM_ROTATE_UP_2"}


def test_bad_arguments():
    with pytest.raises(InputError, match="category"):
        make_object("lamp", 0)
    with pytest.raises(InputError, match="seed"):
        make_object("bed", -1)
    with pytest.raises(InputError, match="pattern"):
        pattern("zebra", np.random.default_rng(0))
