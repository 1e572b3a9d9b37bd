import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from sufleca.errors import InputError
from sufleca.geometry.transforms import matrix_from_quat
from sufleca.render.mesh import DEFAULT_COLOR, Mesh, _sample_texture, load_mesh, mesh_hash, save_mesh

POLYHAVEN = Path(__file__).resolve().parents[3] / "shared" / "data" / "polyhaven-furniture"
# The data README's table (m, approx.). Its cabinet row (1.19 x 1.56 x 0.64) disagrees with the
# file itself: the glTF accessors and node translations give 1.195 x 1.182 x 0.617 (checked below
# against the JSON directly), so the README row is only used for the two extents it gets right.
README_EXTENTS = {
    "painted_wooden_cabinet_1k": (1.19, None, 0.64),
    "painted_wooden_stool_1k": (0.38, 0.58, 0.41),
    "wooden_table_02_1k": (1.13, 0.80, 0.71),
}


def polyhaven_files():
    if not POLYHAVEN.is_dir():
        pytest.skip(f"reference data {POLYHAVEN} absent")
    files = sorted(POLYHAVEN.glob("*.gltf"))
    if not files:
        pytest.skip(f"no .gltf files in {POLYHAVEN}")
    return files


def gltf_bounds_from_json(path: Path) -> np.ndarray:
    """(2,3) box over the nodes' accessor boxes placed by their TRS (independent of trimesh)."""
    d = json.loads(path.read_text())
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for node in d["nodes"]:
        if "mesh" not in node:
            continue
        q = node.get("rotation", [0, 0, 0, 1])
        R = matrix_from_quat(np.array([q[3], q[0], q[1], q[2]]))
        t = np.array(node.get("translation", [0, 0, 0]))
        for prim in d["meshes"][node["mesh"]]["primitives"]:
            acc = d["accessors"][prim["attributes"]["POSITION"]]
            a, b = np.array(acc["min"]), np.array(acc["max"])
            corners = np.array([[x[0], y[1], z[2]] for x in (a, b) for y in (a, b) for z in (a, b)])
            placed = corners @ R.T + t
            lo, hi = np.minimum(lo, placed.min(0)), np.maximum(hi, placed.max(0))
    return np.stack([lo, hi])


def test_polyhaven_meshes_load_with_texture_and_extents():
    for f in polyhaven_files():
        m = load_mesh(f)
        assert m.name == f.stem and m.up_axis == "+y"
        assert m.has_texture and m.texture.shape[0] >= 512 and m.texture.std() > 5
        assert np.all(m.uv >= 0) and np.all(m.uv <= 1)
        ref = gltf_bounds_from_json(f)
        # rotated door boxes overestimate the reference box slightly; translations must be applied
        assert np.all(m.bounds[0] >= ref[0] - 1e-4) and np.all(m.bounds[1] <= ref[1] + 1e-4)
        np.testing.assert_allclose(m.extents, ref[1] - ref[0], atol=0.02)
        for got, want in zip(m.extents, README_EXTENTS[f.stem]):
            if want is not None:
                assert abs(got - want) < 0.03, (f.name, m.extents)


def test_scene_node_transforms_are_applied(tmp_path):
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    scene = trimesh.Scene()
    scene.add_geometry(box.copy(), node_name="a", transform=trimesh.transformations.translation_matrix([1, 0, 0]))
    rot = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])
    rot[:3, 3] = [0, 2, 0]
    tall = trimesh.creation.box((0.2, 0.6, 0.2))
    scene.add_geometry(tall, node_name="b", transform=rot)
    path = tmp_path / "scene.glb"
    path.write_bytes(scene.export(file_type="glb"))
    m = load_mesh(path)
    assert len(m.vertices) == 16
    # the rotated tall box lies along x at y = 2, the small one at x = 1
    np.testing.assert_allclose(m.bounds, [[-0.3, -0.1, -0.1], [1.1, 2.1, 0.1]], atol=1e-6)


def textured_box(tex: np.ndarray) -> Mesh:
    b = trimesh.creation.box((0.3, 0.5, 0.7))
    V = b.vertices[b.faces].reshape(-1, 3)
    F = np.arange(len(V)).reshape(-1, 3)
    uv = np.tile([[0.1, 0.1], [0.9, 0.2], [0.5, 0.9]], (len(F), 1))
    return Mesh(V, F, uv=uv, texture=tex, name="tbox")


def triangle_set(m: Mesh) -> np.ndarray:
    tri = np.round(m.vertices[m.faces].astype(np.float64), 6)
    tri = np.sort(tri.view([("", tri.dtype)] * 3).reshape(tri.shape[:2]), axis=1)  # sort corners
    return np.sort(tri.ravel().view(np.float64).reshape(len(tri), 9), axis=0)


@pytest.mark.parametrize("ext", [".obj", ".ply", ".off", ".stl", ".glb"])
def test_formats_round_trip(tmp_path, ext):
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, (16, 24, 3), dtype=np.uint8)
    b = trimesh.creation.box((0.3, 0.5, 0.7))
    colours = rng.integers(0, 256, (len(b.vertices), 3), dtype=np.uint8)
    plain = Mesh(b.vertices, b.faces)
    coloured = Mesh(b.vertices, b.faces, vertex_colors=colours)
    tb = textured_box(tex)
    for mesh in (plain, coloured, tb):
        path = tmp_path / f"m{ext}"
        written = save_mesh(mesh, path)
        assert path in written and all(p.exists() for p in written)
        back = load_mesh(path)
        np.testing.assert_allclose(triangle_set(back), triangle_set(mesh), atol=1e-5)
        if mesh is tb and ext in (".obj", ".glb"):
            assert back.has_texture
            np.testing.assert_array_equal(back.texture, tex)
            np.testing.assert_allclose(back.uv, tb.uv, atol=1e-6)
        if mesh is tb and ext == ".ply":  # texture baked to vertex colours
            np.testing.assert_array_equal(back.vertex_colors, _sample_texture(tex, tb.uv.astype(float)))
        if mesh is coloured and ext in (".ply", ".glb", ".obj"):
            order = [np.flatnonzero(np.all(np.abs(mesh.vertices - v) < 1e-6, axis=1))[0] for v in back.vertices]
            np.testing.assert_array_equal(back.vertex_colors, colours[order])
    assert list(tmp_path.glob(".*.tmp")) == []


def test_face_colours_become_unshared_vertices(tmp_path):
    b = trimesh.creation.box((1, 1, 1))
    fc = np.random.default_rng(1).integers(0, 256, (len(b.faces), 4), dtype=np.uint8)
    fc[:, 3] = 255
    b.visual.face_colors = fc
    path = tmp_path / "fc.ply"
    path.write_bytes(b.export(file_type="ply"))
    m = load_mesh(path)
    assert m.vertices.shape == (3 * len(b.faces), 3)
    np.testing.assert_array_equal(m.vertex_colors[m.faces[:, 0]], fc[:, :3])
    np.testing.assert_array_equal(m.vertex_colors[m.faces[:, 2]], fc[:, :3])


def scene_with_textures(textures, uv_scale=1.0, untextured=False) -> trimesh.Scene:
    scene = trimesh.Scene()
    for k, tex in enumerate(textures):
        box = trimesh.creation.box((0.2, 0.2, 0.2))
        uv = np.random.default_rng(k).uniform(0, 1, (len(box.vertices), 2)) * uv_scale
        material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(tex), diffuse=(255, 255, 255, 255))
        box.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
        scene.add_geometry(box, node_name=f"p{k}", transform=trimesh.transformations.translation_matrix([k, 0, 0]))
    if untextured:
        scene.add_geometry(trimesh.creation.box((0.1, 0.1, 0.1)), node_name="plain",
                           transform=trimesh.transformations.translation_matrix([-1, 0, 0]))
    return scene


def test_different_textures_are_baked_into_an_atlas(tmp_path):
    rng = np.random.default_rng(2)
    texs = [rng.integers(0, 256, (32, 48, 3), dtype=np.uint8), rng.integers(0, 256, (20, 20, 3), dtype=np.uint8)]
    scene = scene_with_textures(texs, untextured=True)
    path = tmp_path / "two.glb"
    path.write_bytes(scene.export(file_type="glb"))
    m = load_mesh(path)
    assert m.has_texture and m.vertex_colors is None
    assert np.all(m.uv >= 0) and np.all(m.uv <= 1)
    # every part's vertices sample the same colours from the atlas as from their own texture
    ref = load_scene_parts(path)
    for verts_idx, tex, uv in ref:
        got = _sample_texture(m.texture, m.uv[verts_idx].astype(float)).astype(int)
        want = _sample_texture(tex, uv).astype(int) if tex is not None else np.tile(DEFAULT_COLOR, (len(uv), 1))
        assert np.abs(got - want).max() <= 1


def load_scene_parts(path):
    """(vertex indices in load_mesh's order, texture or None, uv) per scene node, via trimesh."""
    s = trimesh.load(str(path), process=False)
    out, offset = [], 0
    for node in s.graph.nodes_geometry:
        g = s.geometry[s.graph[node][1]]
        n = len(g.vertices)
        if g.visual.kind == "texture":
            tex = np.asarray(g.visual.material.baseColorTexture.convert("RGB"))
            out.append((np.arange(offset, offset + n), tex, np.asarray(g.visual.uv, float)))
        else:
            out.append((np.arange(offset, offset + n), None, np.zeros((n, 2))))
        offset += n
    return out


def test_repeating_uvs_fall_back_to_vertex_colours(tmp_path):
    rng = np.random.default_rng(3)
    texs = [rng.integers(0, 256, (8, 8, 3), dtype=np.uint8), rng.integers(0, 256, (8, 8, 3), dtype=np.uint8)]
    path = tmp_path / "tiled.glb"
    path.write_bytes(scene_with_textures(texs, uv_scale=3.0).export(file_type="glb"))
    m = load_mesh(path)
    assert not m.has_texture and m.vertex_colors is not None
    for verts_idx, tex, uv in load_scene_parts(path):
        np.testing.assert_array_equal(m.vertex_colors[verts_idx], _sample_texture(tex, uv))


def test_bad_files_raise_one_line_input_errors(tmp_path):
    (tmp_path / "empty.obj").write_bytes(b"")
    (tmp_path / "garbage.glb").write_bytes(b"\x00\x01not a gltf at all" * 10)
    (tmp_path / "garbage.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\nend_header\n\x01")
    (tmp_path / "points.ply").write_bytes(trimesh.PointCloud(np.random.default_rng(0).normal(size=(10, 3)))
                                          .export(file_type="ply"))
    (tmp_path / "dir.stl").mkdir()
    (tmp_path / "mesh.xyz").write_text("1 2 3\n")
    cases = {"missing.obj": "not found", "empty.obj": "empty", "garbage.glb": "cannot be read",
             "garbage.ply": "cannot be read|no triangles", "points.ply": "no triangles",
             "dir.stl": "not a regular file", "mesh.xyz": "unsupported extension"}
    for name, what in cases.items():
        with pytest.raises(InputError, match=what) as info:
            load_mesh(tmp_path / name)
        msg = str(info.value)
        assert name in msg and "\n" not in msg
    with pytest.raises(InputError, match="up_axis"):
        load_mesh(tmp_path / "empty.obj", up_axis="up")
    with pytest.raises(InputError, match="cannot save"):
        save_mesh(Mesh(np.eye(3), [[0, 1, 2]]), tmp_path / "m.gltf")


def test_mesh_hash_tracks_geometry_colour_and_up_axis():
    b = trimesh.creation.box((1, 1, 1))
    m = Mesh(b.vertices, b.faces, name="a")
    h = mesh_hash(m)
    assert len(h) == 16 and h == mesh_hash(Mesh(b.vertices.copy(), b.faces.copy(), name="other"))
    moved = b.vertices.copy()
    moved[0, 0] += 1e-6
    assert mesh_hash(Mesh(moved, b.faces)) != h
    assert mesh_hash(Mesh(b.vertices, b.faces, vertex_colors=np.full((8, 3), 7, np.uint8))) != h
    assert mesh_hash(Mesh(b.vertices, b.faces, up_axis="+z")) != h


def test_cad_units_check_names_the_scale():
    import trimesh

    from sufleca.render.mesh import check_cad_units

    b = trimesh.creation.box((0.5, 0.8, 0.3))
    mesh = Mesh(b.vertices, b.faces, name="box")
    assert check_cad_units(mesh, "box.ply") == pytest.approx(0.8)
    with pytest.raises(InputError, match=r"box\.ply.*800 units.*millimetres, pass --cad-scale 0\.001"):
        check_cad_units(mesh.scaled(1000.0), "box.ply")
    with pytest.raises(InputError, match="centimetres, pass --cad-scale 0.01"):
        check_cad_units(mesh.scaled(100.0), "box.ply")
    with pytest.raises(InputError, match="scale factor"):
        mesh.scaled(-1.0)
    np.testing.assert_allclose(mesh.scaled(2.0).extents, [1.0, 1.6, 0.6])


# --------------------------------------------------------------------------------------------
# OBJ relative (negative) indices, degenerate meshes, file modes
# --------------------------------------------------------------------------------------------
CUBE_V = np.array([[x, y, z] for x in (0.0, 0.4) for y in (0.0, 0.6) for z in (0.0, 0.2)])
CUBE_QUADS = np.array([[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]])
CUBE_TRIS = np.concatenate([CUBE_QUADS[:, [0, 1, 2]], CUBE_QUADS[:, [0, 2, 3]]])
CORNER_UV = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.8], [0.1, 0.8]])


def cube_obj(faces: np.ndarray, form: str, relative: bool, header: str = "") -> str:
    """OBJ text of the cube: ``form`` "v", "v/vt", "v//vn" or "v/vt/vn"; ``relative`` writes each
    face's corners (v, vt, vn lines) just before it and indexes them -n..-1, else one list of 8
    vertices (and one vt / vn per corner slot) with positive indices."""
    has_vt, has_vn = "vt" in form, "vn" in form
    normal = "vn 0 0 1\n"
    lines = [header]
    if not relative:
        lines += [f"v {x:g} {y:g} {z:g}\n" for x, y, z in CUBE_V]
        lines += [f"vt {u:g} {v:g}\n" for u, v in CORNER_UV] if has_vt else []
        lines += [normal] if has_vn else []
    for face in faces:
        n = len(face)
        if relative:
            lines += [f"v {x:g} {y:g} {z:g}\n" for x, y, z in CUBE_V[face]]
            lines += [f"vt {u:g} {v:g}\n" for u, v in CORNER_UV[:n]] if has_vt else []
            lines += [normal] * n if has_vn else []
        refs = []
        for k, vi in enumerate(face):
            v = str(k - n) if relative else str(vi + 1)
            vt = (str(k - n) if relative else str(k + 1)) if has_vt else ""
            vn = (str(k - n) if relative else "1") if has_vn else ""
            refs.append(v + (f"/{vt}" if has_vt or has_vn else "") + (f"/{vn}" if has_vn else ""))
        lines.append("f " + " ".join(refs) + "\n")
    return "".join(lines)


def corner_uv_set(m: Mesh) -> np.ndarray:
    """Sorted unique (x, y, z, u, v) rows of every face corner."""
    return np.unique(np.round(np.c_[m.vertices[m.faces].reshape(-1, 3), m.uv[m.faces].reshape(-1, 2)], 6), axis=0)


@pytest.mark.parametrize("form", ["v", "v/vt", "v//vn", "v/vt/vn"])
@pytest.mark.parametrize("shape", ["triangles", "quads"])
def test_obj_relative_indices_count_back_from_their_line(tmp_path, form, shape):
    faces = CUBE_TRIS if shape == "triangles" else CUBE_QUADS
    (tmp_path / "pos.obj").write_text(cube_obj(faces, form, relative=False))
    (tmp_path / "rel.obj").write_text(cube_obj(faces, form, relative=True))
    pos, rel = load_mesh(tmp_path / "pos.obj"), load_mesh(tmp_path / "rel.obj")
    assert len(pos.faces) == len(rel.faces) == 12
    np.testing.assert_allclose(triangle_set(rel), triangle_set(pos), atol=1e-9)
    np.testing.assert_allclose(rel.bounds, [[0, 0, 0], [0.4, 0.6, 0.2]], atol=1e-9)
    assert rel.name == "rel"


def test_obj_relative_indices_keep_the_texture_beside_the_file(tmp_path):
    tex = np.random.default_rng(3).integers(0, 256, (8, 12, 3), dtype=np.uint8)
    sub = tmp_path / "cad"
    sub.mkdir()
    Image.fromarray(tex).save(sub / "wood.png")
    (sub / "cube.mtl").write_text("newmtl wood\nKd 1 1 1\nmap_Kd wood.png\n")
    header = "mtllib cube.mtl\nusemtl wood\n"
    (sub / "pos.obj").write_text(cube_obj(CUBE_QUADS, "v/vt/vn", relative=False, header=header))
    (sub / "rel.obj").write_text(cube_obj(CUBE_QUADS, "v/vt/vn", relative=True, header=header))
    pos, rel = load_mesh(sub / "pos.obj"), load_mesh(sub / "rel.obj")
    assert pos.has_texture and rel.has_texture
    np.testing.assert_array_equal(rel.texture, tex)
    np.testing.assert_allclose(corner_uv_set(rel), corner_uv_set(pos), atol=1e-9)
    np.testing.assert_allclose(triangle_set(rel), triangle_set(pos), atol=1e-9)


def test_obj_absolute_indices_rewrite():
    from sufleca.render.mesh import _obj_absolute_indices

    text = (b"v 0 0 0\nv 1 0 0\nvt 0 0\nv 0 1 0\nvn 0 0 1\nf -3/-1/-1 -2/-1/-1 -1/-1/-1 # tri\r\n"
            b"l -3 -1\nv 0 0 -1\nvt 1 1\np -1\nf 1 -3 \\\n-1\n")
    want = (b"v 0 0 0\nv 1 0 0\nvt 0 0\nv 0 1 0\nvn 0 0 1\nf 1/1/1 2/1/1 3/1/1\n"
            b"l 1 3\nv 0 0 -1\nvt 1 1\np 4\nf 1 2 4\n")
    assert _obj_absolute_indices(text, "x.obj") == want
    for bad in (b"v 0 0 0\nf -2 -1 -1\n", b"v 0 0 0\nf -0 1 1\n", b"v 0 0 0\nvt 0 0\nf 1/-2 1/-1 1/-1\n"):
        with pytest.raises(InputError, match=r"x\.obj.*line [23]: relative index") as info:
            _obj_absolute_indices(bad, "x.obj")
        assert "\n" not in str(info.value)


def test_obj_without_relative_indices_is_read_by_trimesh_directly(tmp_path, monkeypatch):
    import sufleca.render.mesh as mesh_module

    def fail(*_args, **_kwargs):
        raise AssertionError("pre-pass ran on a file without relative indices")

    monkeypatch.setattr(mesh_module, "_obj_absolute_indices", fail)
    # minus signs in coordinates and in a comment line do not trigger the rewrite
    (tmp_path / "pos.obj").write_text("# f -1\n" + cube_obj(CUBE_TRIS, "v", relative=False).replace("v 0 ", "v -0 "))
    assert len(load_mesh(tmp_path / "pos.obj").faces) == 12


def test_all_degenerate_faces_raise_one_line_input_error(tmp_path):
    # collinear (1 2 3) and repeated-vertex (1 1 2, 4 4 4) faces: nothing to render
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 1 1\nv 2 2 2\nv 0 1 0\nf 1 2 3\nf 1 1 2\nf 4 4 4\n")
    V = np.array([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [0, 1, 0]])
    flat = trimesh.Trimesh(V, [[0, 1, 2], [3, 3, 0], [1, 1, 1]], process=False)
    (tmp_path / "flat.ply").write_bytes(flat.export(file_type="ply"))
    for name in ("flat.obj", "flat.ply"):
        with pytest.raises(InputError, match="all 3 faces are degenerate") as info:
            load_mesh(tmp_path / name)
        assert name in str(info.value) and "\n" not in str(info.value)
    # one face with area among degenerate ones is a mesh
    (tmp_path / "one.obj").write_text("v 0 0 0\nv 1 1 1\nv 2 2 2\nv 0 1 0\nf 1 2 3\nf 1 2 4\n")
    assert len(load_mesh(tmp_path / "one.obj").faces) == 2


def test_saved_mesh_files_get_the_mode_open_gives(tmp_path):
    tex = np.random.default_rng(0).integers(0, 256, (4, 4, 3), dtype=np.uint8)
    old = os.umask(0o022)
    try:
        written = save_mesh(textured_box(tex), tmp_path / "m.obj") + save_mesh(textured_box(tex), tmp_path / "m.ply")
    finally:
        os.umask(old)
    assert {p.suffix for p in written} == {".obj", ".mtl", ".png", ".ply"}
    for p in written:
        assert stat.S_IMODE(p.stat().st_mode) == 0o644, p.name
