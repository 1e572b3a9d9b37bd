"""Pictures of results: label placement, scenes with nothing to show."""

import numpy as np
from scipy import ndimage

from sufleca.viz import export_scene, label_anchor


def test_label_anchor_lies_inside_an_l_shaped_silhouette():
    """An L-shaped object (a chair's seat and back): its bounding box's corner is off the object, the
    label anchor is on it, in its widest part."""
    sil = np.zeros((100, 120), bool)
    sil[10:90, 10:30] = True  # the tall bar
    sil[60:90, 10:110] = True  # the foot, wider
    u, v = label_anchor(sil)
    assert sil[v, u]
    assert not sil[10, 109]  # the top-right bbox corner: where a corner label would float
    assert 60 <= v < 90  # the centre of the widest part, the foot
    assert label_anchor(np.zeros((5, 5), bool)) is None


def test_label_anchor_on_the_bounding_box_is_the_whole_image_anchor():
    """Random blobs, some touching the image border: the anchor found on the silhouette's bounding
    box is the pixel the whole image's distance transform picks (ties to the first in row-major order)."""
    rng = np.random.default_rng(3)
    for trial in range(40):
        sil = ndimage.binary_dilation(rng.random((60, 80)) < 0.002, iterations=int(rng.integers(1, 9)))
        sil[rng.integers(0, 60), :] |= trial % 4 == 0  # a full-width stripe now and then: ties, borders
        if not sil.any():
            continue
        dist = ndimage.distance_transform_edt(np.pad(sil, 1))[1:-1, 1:-1]
        v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
        assert label_anchor(sil) == (int(u), int(v))


def test_export_scene_with_nothing_writes_nothing(tmp_path):
    path = tmp_path / "scene.glb"
    assert export_scene(path, None, []) is False and not path.exists()
    assert export_scene(path, np.zeros((0, 3)), []) is False and not path.exists()
    assert export_scene(path, np.array([[0.0, 0.0, 1.0]]), []) is True
    assert path.read_bytes()[:4] == b"glTF"


def trimesh_scene_glb(path, points_cam, objects, point_colors=None):
    """The scene as ``export_scene`` wrote it through trimesh before the native writer: the reference."""
    import trimesh

    from sufleca.viz import _CV_TO_GL, PALETTE

    scene = trimesh.Scene()
    if points_cam is not None and len(points_cam):
        pts = np.asarray(points_cam, dtype=np.float64) @ _CV_TO_GL.T
        cols = (np.asarray(point_colors, dtype=np.uint8) if point_colors is not None
                else np.tile(np.array([[200, 200, 200]], np.uint8), (len(pts), 1)))
        cols = np.concatenate([cols, np.full((len(cols), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(trimesh.PointCloud(pts, colors=cols), geom_name="target_points")
    for i, (mesh, T) in enumerate(objects):
        col = np.append(PALETTE[i % len(PALETTE)], 255).astype(np.uint8)
        scene.add_geometry(trimesh.Trimesh(T.apply(mesh.vertices) @ _CV_TO_GL.T, mesh.faces, process=False,
                                           vertex_colors=np.tile(col, (len(mesh.vertices), 1))),
                           geom_name=f"cad_{i}_{mesh.name}")
    scene.export(str(path))


def glb_chunks(blob: bytes) -> tuple[dict, bytes]:
    """(the JSON, the BIN chunk) of a .glb, checking its header and the 4-byte padding of each chunk."""
    import json
    import struct

    magic, version, length = struct.unpack("<III", blob[:12])
    assert (magic, version, length) == (0x46546C67, 2, len(blob))
    n_json, kind = struct.unpack("<II", blob[12:20])
    assert kind == 0x4E4F534A and n_json % 4 == 0
    text = blob[20:20 + n_json]
    assert text.rstrip(b" ").endswith(b"}")  # padded with spaces
    n_bin, kind = struct.unpack("<II", blob[20 + n_json:28 + n_json])
    assert kind == 0x004E4942 and n_bin % 4 == 0 and 28 + n_json + n_bin == len(blob)
    return json.loads(text), blob[28 + n_json:]


def test_native_glb_loads_back_as_the_trimesh_export(tmp_path):
    import trimesh

    from sufleca.data.procedural import make_object
    from sufleca.geometry.transforms import matrix_from_quat
    from sufleca.types import Transform9D

    rng = np.random.default_rng(4)
    objects = [(make_object(c, k).mesh, Transform9D(matrix_from_quat(rng.normal(size=4)), rng.normal(size=3),
                                                    rng.uniform(0.5, 2, 3))) for k, c in enumerate(("chair", "table"))]
    points = rng.normal(size=(50, 3))
    for pts, cols, objs in ((points, rng.integers(0, 256, (50, 3)), objects), (points, None, []), (None, None, objects)):
        assert export_scene(tmp_path / "ours.glb", pts, objs, point_colors=cols)
        trimesh_scene_glb(tmp_path / "ref.glb", pts, objs, point_colors=cols)
        gltf, body = glb_chunks((tmp_path / "ours.glb").read_bytes())
        assert len(body) == gltf["buffers"][0]["byteLength"]
        for prim in (p for m in gltf["meshes"] for p in m["primitives"]):
            pos = gltf["accessors"][prim["attributes"]["POSITION"]]
            assert len(pos["min"]) == len(pos["max"]) == 3
        ours, ref = (trimesh.load(tmp_path / f, process=False) for f in ("ours.glb", "ref.glb"))
        assert sorted(ours.geometry) == sorted(ref.geometry) == sorted(n["name"] for n in gltf["nodes"])
        assert sorted(ours.graph.nodes_geometry) == sorted(ref.graph.nodes_geometry)
        for name, geom in ref.geometry.items():
            mine = ours.geometry[name]
            assert type(mine) is type(geom)
            np.testing.assert_array_equal(np.asarray(mine.vertices, np.float32), np.asarray(geom.vertices, np.float32))
            np.testing.assert_array_equal(mine.visual.vertex_colors if hasattr(mine, "faces") else mine.colors,
                                          geom.visual.vertex_colors if hasattr(geom, "faces") else geom.colors)
            if hasattr(geom, "faces"):
                np.testing.assert_array_equal(mine.faces, geom.faces)
