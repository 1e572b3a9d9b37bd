"""The native .ply / .obj readers (issue #28): the same Mesh as the trimesh path, or trimesh itself.

Every file is read twice, natively and with ``load_mesh(..., native=False)`` (trimesh), and the two
meshes must agree byte for byte (vertices, faces, colours, uv, texture: ``mesh_hash`` included, so
cached render pools stay valid).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from sufleca.data.procedural import make_object
from sufleca.errors import InputError
from sufleca.render.mesh import Mesh, _obj_absolute_indices, load_mesh, mesh_hash, save_mesh
from sufleca.render.mesh_readers import read_obj, read_ply

CATEGORIES = ("chair", "table", "sofa", "cabinet")
SQUARE = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 1.5 0\nv -0.5 0.5 0\n"


def assert_same_as_trimesh(path, native_expected: bool = True) -> Mesh:
    """The native Mesh of ``path`` equals the trimesh one; the native reader did (or did not) read it."""
    if path.suffix == ".ply":
        handled = read_ply(path.read_bytes(), str(path)) is not None
    else:
        handled = read_obj(_obj_absolute_indices(path.read_bytes(), str(path)), str(path)) is not None
    assert handled == native_expected, path.name
    ours, ref = load_mesh(path), load_mesh(path, native=False)
    for field in ("vertices", "faces", "vertex_colors", "uv", "texture"):
        a, b = getattr(ours, field), getattr(ref, field)
        assert (a is None) == (b is None), (path.name, field)
        if a is not None:
            assert a.dtype == b.dtype and np.array_equal(a, b), (path.name, field)
    assert mesh_hash(ours) == mesh_hash(ref)
    return ours


def ply_text(body: str, vertex_props: str = "property float x\nproperty float y\nproperty float z\n",
             n_v: int = 6, n_f: int = 3, fmt: str = "ascii") -> bytes:
    return (f"ply\nformat {fmt} 1.0\ncomment hand-written\nelement vertex {n_v}\n{vertex_props}"
            f"element face {n_f}\nproperty list uchar int vertex_indices\nend_header\n{body}").encode()


@pytest.mark.parametrize("category", CATEGORIES)
def test_saved_procedural_meshes_read_natively_as_trimesh_reads_them(tmp_path, category):
    mesh = make_object(category, 4).mesh
    rng = np.random.default_rng(1)
    colored = Mesh(mesh.vertices, mesh.faces, vertex_colors=rng.integers(0, 256, (len(mesh.vertices), 3)))
    plain = Mesh(mesh.vertices, mesh.faces)
    for label, m in (("orig", mesh), ("colored", colored), ("plain", plain)):
        for ext in (".ply", ".obj"):
            save_mesh(m, tmp_path / f"{label}{ext}")
            assert_same_as_trimesh(tmp_path / f"{label}{ext}")
        tm = trimesh.Trimesh(m.vertices, m.faces, process=False,
                             vertex_colors=None if m.vertex_colors is None else m.vertex_colors)
        for encoding in ("ascii", "binary"):
            (tmp_path / f"{label}_{encoding}.ply").write_bytes(tm.export(file_type="ply", encoding=encoding))
            assert_same_as_trimesh(tmp_path / f"{label}_{encoding}.ply")
        (tmp_path / f"{label}_n.obj").write_text(trimesh.exchange.obj.export_obj(tm, include_normals=True))
        assert_same_as_trimesh(tmp_path / f"{label}_n.obj")


def binary_ply(order: str, polys: list[list[int]]) -> bytes:
    """A binary PLY (``order`` "<" or ">") of 6 vertices with RGBA colours and the faces ``polys``."""
    names = ("x", "y", "z", "red", "green", "blue", "alpha")
    vertex = np.zeros(6, dtype=[(n, order + ("f4" if n in "xyz" else "u1")) for n in names])
    for i, n in enumerate("xyz"):
        vertex[n] = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 1.5, 0], [-0.5, 0.5, 0]])[:, i]
    for i, n in enumerate(names[3:]):
        vertex[n] = np.arange(6) * 40 + 10 * i
    props = "".join(f"property {'float' if n in 'xyz' else 'uchar'} {n}\n" for n in names)
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    faces = b"".join(np.array([len(p)], "u1").tobytes() + np.array(p, order + "i4").tobytes() for p in polys)
    return ply_text("", props, 6, len(polys), fmt) + vertex.tobytes() + faces


def test_binary_plys_of_either_byte_order_and_any_polygons(tmp_path):
    for polys in ([[0, 1, 2], [2, 4, 3]], [[0, 1, 2, 3], [3, 5, 0, 1]],
                  [[0, 1, 2, 3], [2, 4, 3], [0, 3, 4, 2, 1], [3, 5, 0, 1]]):
        for order in "<>":
            (tmp_path / f"{order == '>'}.ply").write_bytes(binary_ply(order, polys))
        uniform = len({len(p) for p in polys}) == 1
        if uniform:  # trimesh misreads binary faces of mixed sizes: compare with its ascii reading
            ref = assert_same_as_trimesh(tmp_path / "False.ply")
        else:
            tm = trimesh.load(tmp_path / "False.ply", process=False)
            ascii_blob = ply_text("".join(f"{' '.join(map(str, v))} {' '.join(map(str, c))}\n"
                                          for v, c in zip(tm.vertices, tm.visual.vertex_colors))
                                  + "".join(f"{len(p)} {' '.join(map(str, p))}\n" for p in polys),
                                  "".join(f"property {t} {n}\n" for t, n in zip(["float"] * 3 + ["uchar"] * 4,
                                          ("x", "y", "z", "red", "green", "blue", "alpha"))), 6, len(polys))
            (tmp_path / "ascii.ply").write_bytes(ascii_blob)
            ref = assert_same_as_trimesh(tmp_path / "ascii.ply")
        for order in (False, True):
            assert mesh_hash(load_mesh(tmp_path / f"{order}.ply")) == mesh_hash(ref)
    np.testing.assert_array_equal(ref.vertex_colors, np.arange(6)[:, None] * 40 + [0, 10, 20])
    assert len(ref.faces) == 2 + 1 + 3 + 2  # quads split in two, the pentagon in three
    verts = "0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 1.5 0\n-0.5 0.5 0\n"
    for name, body in (("quads", "4 0 1 2 3\n4 1 2 4 3\n4 3 5 0 2\n"), ("mixed", "3 0 1 2\n4 0 2 3 5\n5 0 1 2 4 3\n"),
                       ("fans", "5 0 1 2 4 3\n6 0 1 2 4 3 5\n5 5 0 1 2 3\n")):
        (tmp_path / f"{name}.ply").write_bytes(ply_text(verts + body))
        assert_same_as_trimesh(tmp_path / f"{name}.ply")


def test_hand_written_objs(tmp_path):
    cases = {
        "quads": SQUARE + "f 1 2 3 4\nf 2 3 5 4\n",
        "mixed": SQUARE + "o part\ng g1\ns off\nf 1 2 3\nf 1 3 4 6\nf 1 2 3 5 4\n",
        "pentagons": SQUARE + "f 1 2 3 5 4\nf 6 1 2 3 4\n",
        "unused": "v 9 9 9\n" + SQUARE + "# comment\nf 2 3 4\nf 4 5 7\n",
        "negative": "v 0 0 0\nv 1 0 0\nv 1 1 0\nf -3 -2 -1\nv 0 1 0\nf -4 -2 -1\nv 5 5 5\n",
        "colours": SQUARE.replace("0\n", "0 0.2 0.4 1.0\n") + "f 1 2 3\nf 1 3 4\nf 4 5 6\n",
        "normals": SQUARE + "vn 0 0 1\nvn 0 0 -1\nvn 1 0 0\n" + "f 1//1 2//1 3//2\nf 1//3 3//2 4//1 6//1\nf 4//1 5//2 6//3\n",
        "normals_quads": SQUARE + "vn 0 0 1\nvn 0 0 -1\n" + "f 1//1 2//1 3//2 4//1\nf 3//2 5//1 4//2 6//2\n",
        "crlf": (SQUARE + "f 1 2 3 \\\n4\n").replace("\n", "\r\n"),
        "unused_vt_vn": SQUARE + "vt 0 0\nvt 1 1 0\nvn 0 0 1\n# a comment\n\nf 3 2 1\nf 1 3 4\n",
    }
    for name, text in cases.items():
        (tmp_path / f"{name}.obj").write_text(text)
        assert_same_as_trimesh(tmp_path / f"{name}.obj")
    assert len(load_mesh(tmp_path / "negative.obj").vertices) == 4  # the last vertex is unused


def test_files_left_to_trimesh_still_load_as_before(tmp_path):
    obj = {"textured": SQUARE + "vt 0 0\nvt 1 0\nvt 1 1\nf 1/1 2/2 3/3\nf 1/1 3/3 4/2\n",
           "material": "mtllib none.mtl\nusemtl red\n" + SQUARE + "f 1 2 3\n",
           "lines": SQUARE + "l 1 2\nf 1 2 3\n", "weights": SQUARE.replace(" 0\n", " 0 1\n") + "f 1 2 3\n", "zero": SQUARE + "f 0 2 3\nf 1 3 4\n"}
    for name, text in obj.items():
        (tmp_path / f"{name}.obj").write_text(text)
        assert_same_as_trimesh(tmp_path / f"{name}.obj", native_expected=False)
    verts = "0 0 0 0.5 0.5\n1 0 0 1 0\n1 1 0 1 1\n"
    uv_props = "property float x\nproperty float y\nproperty float z\nproperty float s\nproperty float t\n"
    float_rgb = "property float x\nproperty float y\nproperty float z\nproperty float red\nproperty float green\n" \
                "property float blue\n"
    ply = {"uv": ply_text(verts + "3 0 1 2\n", uv_props, 3, 1),
           "float_colours": ply_text("0 0 0 .1 .2 .3\n1 0 0 .1 .2 .3\n1 1 0 .1 .2 .3\n3 0 1 2\n", float_rgb, 3, 1),
           "face_colours": ply_text("0 0 0\n1 0 0\n1 1 0\n3 0 1 2 9 9 9\n", n_v=3, n_f=1).replace(
               b"vertex_indices\n", b"vertex_indices\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n")}
    for name, blob in ply.items():
        (tmp_path / f"{name}.ply").write_bytes(blob)
        assert_same_as_trimesh(tmp_path / f"{name}.ply", native_expected=False)


def test_malformed_files_raise_one_line_input_errors(tmp_path):
    mesh = make_object("chair", 1).mesh
    save_mesh(mesh, tmp_path / "full.ply")
    blob = (tmp_path / "full.ply").read_bytes()
    cases = {"truncated_faces.ply": (blob[:-7], "truncated"),
             "truncated_vertices.ply": (blob[:blob.index(b"end_header") + 40], "truncated"),
             "no_end.ply": (blob[:blob.index(b"end_header")], "without end_header"),
             "out_of_range.ply": (ply_text("0 0 0\n1 0 0\n1 1 0\n3 0 1 3\n", n_v=3, n_f=1), "face index 3 outside"),
             "short_ascii.ply": (ply_text("0 0 0\n1 0 0\n1 1 0\n3 0 1\n", n_v=3, n_f=1), "truncated"),
             "out_of_range.obj": ((SQUARE + "f 1 2 7\n").encode(), "face index 7 outside")}
    for name, (data, what) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=what) as info:
            load_mesh(tmp_path / name)
        msg = str(info.value)
        assert str(tmp_path / name) in msg and "\n" not in msg and "cannot be read as" in msg
