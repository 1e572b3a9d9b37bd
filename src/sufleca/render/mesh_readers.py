"""Native readers for the common CAD files, so that reading one does not import trimesh (issue #28).

``read_ply`` and ``read_obj`` return the arrays trimesh's loaders give ``load_mesh`` for the files
they handle, vertex for vertex, face for face, in the same order (so ``mesh_hash`` and the render
pools it keys do not change), or ``None`` for a file they leave to trimesh:

- .ply (ascii, binary little or big endian): a ``vertex`` element of scalar properties with x, y, z
  and optionally uchar red, green, blue (and alpha, dropped), and a ``face`` element whose only
  property is a ``vertex_indices`` / ``vertex_index`` list of 3 or more indices. Left to trimesh:
  texture coordinates, face colours, other elements, unknown types, no vertices or no faces.
- .obj without materials: ``v`` (x y z, or x y z r g b with colours in [0, 1]) and ``f`` lines of
  ``v`` or ``v//vn`` references; ``vt``, ``vn``, ``o``, ``g``, ``s`` and comment lines. Left to
  trimesh: ``mtllib`` / ``usemtl``, faces with texture references (``v/vt``, ``v/vt/vn``), lines
  of any other kind, mixed forms. Relative indices are made absolute before (``load_mesh``).

Polygons are triangulated as trimesh does (``_triangulate_blocks``, ``_triangulate_lines``). One
deliberate difference: trimesh (5.2) misreads binary PLY faces of mixed sizes (it takes every face
to have the first one's size, joining wrong vertices); they are read as their ascii twin is.
Clearly broken files (a header without ``end_header``, truncated data, an index outside the
vertices) raise the one-line ``InputError`` that names the file.
"""

from __future__ import annotations

import re
import warnings
from typing import NamedTuple

import numpy as np

from ..errors import InputError

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_PLY_COLORS = ("red", "green", "blue")
_PLY_UV_NAMES = {"texture_u", "texture_v", "u", "v", "s", "t", "texcoord"}
_PLY_FACE_LISTS = ("vertex_indices", "vertex_index")
# In "\n" + text: a line that is no v, vt, vn, f, o, g, s line, comment or blank; the v, vn and f
# lines' text. The literal "\n" first lets the regex engine jump from line to line.
_OBJ_OTHER_LINE = re.compile(r"\n(?!(?:v|vt|vn|f|o|g|s) |#| *(?:\n|$))")
_OBJ_LINES = {key: re.compile(rf"\n{key} ([^\n]*)") for key in ("v", "vn", "f")}


class MeshArrays(NamedTuple):
    """vertices (V,3) float64; faces (F,3) int64 indices into vertices; colors (V,3) uint8 | None."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None


class _PlyHeader(NamedTuple):
    """byte_order "<" / ">" (None: ascii); vertex (name, numpy type) pairs; counts; face list types;
    body_start: the offset of the first byte after ``end_header``'s line."""

    byte_order: str | None
    vertex_props: list[tuple[str, str]]
    n_vertices: int
    n_faces: int
    face_types: tuple[str, str]
    body_start: int


def _fail(source: str, kind: str, reason: str) -> InputError:
    """The one-line error ``load_mesh`` raises for a file it cannot read (as ``kind``)."""
    return InputError(f"mesh file {source!r}: cannot be read as {kind} ({reason})")


# --------------------------------------------------------------------------------------------
# Triangulation, as trimesh does it
# --------------------------------------------------------------------------------------------
def _fans(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(T,3) positions, in a flat list of polygon corners, of each polygon's fan triangles
    (s, s+k, s+k+1) for k = 1..n-2, polygon after polygon (polygon i: ``counts[i]`` >= 3 corners
    from ``starts[i]``)."""
    n_tri = counts - 2
    first = np.repeat(starts, n_tri)
    k = np.arange(int(n_tri.sum())) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri) + 1
    return np.stack([first, first + k, first + k + 1], axis=1)


def _starts(counts: np.ndarray) -> np.ndarray:
    """(P,) offset of each polygon's first corner in the flat corner list."""
    return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)


def _triangulate_blocks(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Polygons (``counts[i]`` >= 3 corners each, concatenated in ``flat`` (C,) or (C,c)) -> (F,3)
    or (F,3,c), in trimesh's ``triangulate_quads`` order: the triangles, then every quad's (0,1,2),
    then every quad's (2,3,0), then each larger polygon as a fan (0,k,k+1)."""
    starts = _starts(counts)
    quads = starts[counts == 4][:, None]
    blocks = [starts[counts == 3][:, None] + np.arange(3), quads + [0, 1, 2], quads + [2, 3, 0],
              _fans(starts[counts > 4], counts[counts > 4])]
    return flat[np.concatenate(blocks).astype(np.int64)]


def _triangulate_lines(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """As ``_triangulate_blocks``, polygon by polygon as trimesh's OBJ loader does for faces of
    mixed sizes: a quad as (0,1,2), (2,3,0), a larger polygon as a fan (0,k,k+1)."""
    corners = _fans(_starts(counts), counts)
    second = np.repeat(counts == 4, counts - 2) & (corners[:, 1] - corners[:, 0] == 2)
    corners[second] = corners[second][:, [1, 2, 0]]
    return flat[corners]


def _row_hashes(rows: np.ndarray) -> np.ndarray:
    """(n,c) int64 rows -> (n,) keys that ``np.unique`` orders exactly as trimesh's ``hashable_rows``
    does (rows packed into one uint64 when they fit, else the raw bytes)."""
    precision = 64 // rows.shape[1]
    threshold = 2 ** (precision - 1) - 1
    if rows.shape[1] <= 4 and rows.max() < threshold and rows.min() > -threshold:
        packed = np.zeros(len(rows), dtype=np.uint64)
        for offset, column in enumerate((rows.T + (threshold + 1)).astype(np.uint64)):
            np.bitwise_xor(packed, column << np.uint64(offset * precision), out=packed)
        return packed
    return np.ascontiguousarray(rows).view(np.dtype((np.void, rows.itemsize * rows.shape[1]))).reshape(-1)


def _unmerge(faces: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """trimesh's ``unmerge_faces``: (n,k) vertex and normal indices -> (new faces (n,k), vertex index
    (p,) per new vertex), one new vertex per distinct (vertex, normal) pair, ordered by vertex."""
    stack = np.column_stack([faces.reshape(-1), normals.reshape(-1)]).astype(np.int64)
    _, unique, inverse = np.unique(_row_hashes(stack), return_index=True, return_inverse=True)
    pairs = stack[unique]
    order = pairs[:, 0].argsort()
    remap = np.zeros(len(order), dtype=np.int64)
    remap[order] = np.arange(len(order))
    return remap[inverse.reshape(-1)].reshape(faces.shape), pairs[order, 0]


def _referenced(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(faces renumbered over the referenced vertices, (p,) referenced vertex indices in file order):
    what trimesh's OBJ loader keeps of a face list without normals."""
    mask = np.zeros(n_vertices, dtype=bool)
    mask[faces] = True
    inverse = np.zeros(n_vertices, dtype=np.int64)
    inverse[mask] = np.arange(int(mask.sum()))
    return inverse[faces], np.flatnonzero(mask)


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------
def _ply_header(data: bytes, source: str) -> _PlyHeader | None:
    """The header of PLY ``data`` when ``read_ply`` handles it, else None; raises for a header
    without ``end_header``."""
    if not data.startswith(b"ply"):
        return None
    end = data.find(b"end_header")
    if end < 0:
        raise _fail(source, "ply", "header without end_header")
    newline = data.find(b"\n", end)
    body_start = len(data) if newline < 0 else newline + 1
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    if not lines or lines[0].strip() != "ply":
        return None
    byte_order, element, ok = "?", None, True
    props: dict[str, list[tuple[str, ...]]] = {}
    counts: dict[str, int] = {}
    for words in (line.split() for line in lines[1:]):
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) == 3 and words[1] in _PLY_FORMATS:
            byte_order = _PLY_FORMATS[words[1]]
        elif words[0] == "element" and len(words) == 3 and words[2].isdigit() and words[1] not in counts:
            element = words[1]
            counts[element], props[element] = int(words[2]), []
        elif words[0] == "property" and element is not None and len(words) in (3, 5):
            props[element].append(tuple(words[1:]))
        else:
            ok = False
    if not ok or byte_order == "?" or list(counts) != ["vertex", "face"]:
        return None
    vertex = _ply_vertex_props(props["vertex"])
    face = props["face"]
    if vertex is None or len(face) != 1 or len(face[0]) != 4 or face[0][0] != "list" \
            or face[0][3] not in _PLY_FACE_LISTS:
        return None
    count_type, index_type = _PLY_TYPES.get(face[0][1], "f"), _PLY_TYPES.get(face[0][2], "f")
    if count_type[0] == "f" or index_type[0] == "f" or counts["vertex"] == 0 or counts["face"] == 0:
        return None
    return _PlyHeader(byte_order, vertex, counts["vertex"], counts["face"], (count_type, index_type), body_start)


def _ply_vertex_props(props: list[tuple[str, ...]]) -> list[tuple[str, str]] | None:
    """[(name, numpy type)] of the vertex properties when ``read_ply`` handles them, else None."""
    out = []
    for prop in props:
        if len(prop) != 2 or prop[0] not in _PLY_TYPES or prop[1] in _PLY_UV_NAMES:
            return None
        out.append((prop[1], _PLY_TYPES[prop[0]]))
    types = dict(out)
    colors = [n for n in (*_PLY_COLORS, "alpha") if n in types]
    if not {"x", "y", "z"} <= set(types) or len(types) != len(out):
        return None
    if colors and (colors[:3] != list(_PLY_COLORS) or any(types[n] != "u1" for n in colors)):
        return None
    return out


def _ply_binary(data: bytes, header: _PlyHeader, source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertex records (V,) structured, flat face indices, (F,) counts) of a binary PLY body."""
    vdtype = np.dtype([(name, header.byte_order + t) for name, t in header.vertex_props])
    offset = header.body_start
    if len(data) < offset + vdtype.itemsize * header.n_vertices:
        raise _fail(source, "ply", f"truncated: {header.n_vertices} vertices announced")
    verts = np.frombuffer(data, vdtype, count=header.n_vertices, offset=offset)
    return (verts, *_ply_binary_faces(data, offset + vdtype.itemsize * header.n_vertices, header, source))


def _ply_binary_faces(data: bytes, offset: int, header: _PlyHeader, source: str) -> tuple[np.ndarray, np.ndarray]:
    """(flat face indices int64, (F,) counts) of the binary face element starting at ``offset``: one
    read when every face has as many indices as the first, else face by face."""
    ct, it = (np.dtype(header.byte_order + t) for t in header.face_types)
    truncated = _fail(source, "ply", f"truncated: {header.n_faces} faces announced")
    if len(data) < offset + ct.itemsize:
        raise truncated
    k = int(np.frombuffer(data, ct, count=1, offset=offset)[0])
    fdtype = np.dtype([("n", ct), ("i", it, (max(k, 1),))])
    if len(data) >= offset + fdtype.itemsize * header.n_faces:
        faces = np.frombuffer(data, fdtype, count=header.n_faces, offset=offset)
        if np.all(faces["n"] == k):
            return faces["i"].reshape(-1).astype(np.int64), np.full(header.n_faces, k, dtype=np.int64)
    flat, counts = [], np.zeros(header.n_faces, dtype=np.int64)
    for f in range(header.n_faces):
        if len(data) < offset + ct.itemsize:
            raise truncated
        counts[f] = int(np.frombuffer(data, ct, count=1, offset=offset)[0])
        offset += ct.itemsize
        if len(data) < offset + it.itemsize * counts[f]:
            raise truncated
        flat.append(np.frombuffer(data, it, count=counts[f], offset=offset))
        offset += it.itemsize * counts[f]
    return np.concatenate(flat).astype(np.int64), counts


def _ply_ascii(data: bytes, header: _PlyHeader, source: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(vertex values (V,P) float64, flat face indices, (F,) counts) of an ascii PLY body; None when
    it holds a word that is not a number, or a fractional face index."""
    n_props = len(header.vertex_props)
    try:
        values = np.array(data[header.body_start:].split(), dtype=np.float64)
    except ValueError:
        return None
    if len(values) < header.n_vertices * n_props:
        raise _fail(source, "ply", f"truncated: {header.n_vertices} vertices announced")
    verts = values[:header.n_vertices * n_props].reshape(header.n_vertices, n_props)
    rest = values[header.n_vertices * n_props:]
    if np.any(rest != np.round(rest)):
        return None
    rest = rest.astype(np.int64)
    counts, flat, pos = np.zeros(header.n_faces, dtype=np.int64), [], 0
    k = int(rest[0]) if len(rest) else 0
    uniform = rest[:(k + 1) * header.n_faces]
    if k >= 3 and len(uniform) == (k + 1) * header.n_faces and np.all(uniform[::k + 1] == k):
        return verts, uniform.reshape(-1, k + 1)[:, 1:].reshape(-1), np.full(header.n_faces, k, dtype=np.int64)
    for f in range(header.n_faces):
        if pos >= len(rest) or pos + 1 + rest[pos] > len(rest):
            raise _fail(source, "ply", f"truncated: {header.n_faces} faces announced")
        counts[f] = rest[pos]
        flat.append(rest[pos + 1:pos + 1 + counts[f]])
        pos += 1 + counts[f]
    return verts, np.concatenate(flat), counts


def read_ply(data: bytes, source: str) -> MeshArrays | None:
    """The vertices, triangles and vertex colours of PLY ``data`` (the file ``source``), as trimesh
    reads them; None for a file left to trimesh (see the module docstring)."""
    header = _ply_header(data, source)
    if header is None:
        return None
    reader = _ply_ascii if header.byte_order is None else _ply_binary
    body = reader(data, header, source)
    if body is None or body[2].min() < 3:
        return None
    verts, flat, counts = body
    if flat.min() < 0 or flat.max() >= header.n_vertices:
        bad = int(flat.min() if flat.min() < 0 else flat.max())
        raise _fail(source, "ply", f"face index {bad} outside the {header.n_vertices} vertices")
    names = [name for name, _ in header.vertex_props]

    def column(name: str) -> np.ndarray:
        return verts[name] if verts.dtype.names else verts[:, names.index(name)]

    vertices = np.stack([column(n) for n in "xyz"], axis=1).astype(np.float64)
    colors = None
    if "red" in names:
        colors = np.stack([column(n) for n in _PLY_COLORS], axis=1)
        if colors.dtype.kind == "f" and (np.any(colors != np.round(colors)) or colors.min() < 0 or colors.max() > 255):
            return None
        colors = colors.astype(np.uint8)
    return MeshArrays(vertices, _triangulate_blocks(flat, counts), colors)


# --------------------------------------------------------------------------------------------
# OBJ
# --------------------------------------------------------------------------------------------
def _obj_lines(data: bytes) -> dict[str, list[str]] | None:
    """The text after the keyword of each v, vn and f line of OBJ ``data``, by keyword; None when
    the file holds anything ``read_obj`` leaves to trimesh (materials, tabs, other kinds of line)."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    if "mtllib" in text or "usemtl" in text or "\t" in text:
        return None
    text = "\n" + text.strip().replace("\r\n", "\n").replace("\\\n", "")
    if _OBJ_OTHER_LINE.search(text) is not None:
        return None
    return {key: pattern.findall(text) for key, pattern in _OBJ_LINES.items()}


def _numbers(lines: list[str], dtype: type) -> np.ndarray | None:
    """All numbers of ``lines`` (N,) as ``dtype``; None for a word that is not a number of that type."""
    joined = " ".join(lines)
    with warnings.catch_warnings():  # numpy warns where it stops at a word that is not a number
        warnings.simplefilter("ignore", DeprecationWarning)
        values = np.fromstring(joined, dtype=dtype, sep=" ")
    return values if len(values) == len(joined.split()) else None


def _obj_faces(lines: list[str], n_vertices: int, source: str) -> tuple[np.ndarray, np.ndarray | None] | None:
    """(faces (F,k) or (F,3) int64, normal indices alike | None) of OBJ f lines (0-based; polygons of
    one size kept whole, mixed sizes triangulated, as trimesh does), None for forms left to trimesh;
    raises for an index outside the vertices."""
    joined = " ".join(lines)
    normals = "/" in joined
    if normals:  # only "v//vn" everywhere: as many "//" as references, no other "/"
        n_refs = len(joined.split())
        if joined.count("//") != n_refs or joined.count("/") != 2 * n_refs:
            return None  # "v/vt", "v/vt/vn" and mixes go to trimesh
        lines = [line.replace("//", " ") for line in lines]
    values = _numbers(lines, np.int64) if lines else None
    if values is None:
        return None
    flat = values.reshape(-1, 1 + normals) - 1
    counts = np.fromiter(map(len, map(str.split, lines)), dtype=np.int64, count=len(lines)) // (1 + normals)
    if counts.min() < 3:
        return None
    if flat[:, 0].min() == -1:
        return None  # an index 0, which trimesh reads as the first vertex
    if flat[:, 0].min() < 0 or flat[:, 0].max() >= n_vertices:
        bad = int(flat[:, 0].max() + 1 if flat[:, 0].max() >= n_vertices else flat[:, 0].min() + 1)
        raise _fail(source, "obj", f"face index {bad} outside the {n_vertices} vertices")
    if np.all(counts == counts[0]):  # trimesh's vectorised path: polygons split after unmerging
        polys = flat.reshape(len(counts), counts[0], -1)
    else:
        polys = _triangulate_lines(flat, counts)
    return polys[..., 0], (polys[..., 1] if normals else None)


def _obj_vertices(lines: list[str]) -> tuple[np.ndarray, np.ndarray | None] | None:
    """(positions (V,3) float64, colours (V,3) uint8 | None) of OBJ v lines; None unless every line
    has 3 values or every line 6 (x y z r g b, colours in [0, 1] scaled as trimesh does)."""
    values = _numbers(lines, np.float64) if lines else None
    width = len(lines[0].split()) if lines else 0  # trimesh reads the width off the first line
    if values is None or width not in (3, 6) or len(values) != width * len(lines):
        return None
    values = values.reshape(len(lines), width)
    if values.shape[1] == 3:
        return values, None
    rgb = values[:, 3:6]
    rgb[~np.isfinite(rgb)] = 0.0
    return values[:, :3], np.clip(rgb * 255, 0, 255).round().astype(np.uint8)


def read_obj(data: bytes, source: str) -> MeshArrays | None:
    """The vertices, triangles and vertex colours of OBJ ``data`` (the file ``source``, relative
    indices already absolute), as trimesh reads them: only the vertices the faces use, in file
    order (one per distinct vertex/normal pair with ``v//vn`` faces, ordered by vertex); None for a
    file left to trimesh (see the module docstring)."""
    lines = _obj_lines(data)
    verts = None if lines is None else _obj_vertices(lines["v"])
    if verts is None:
        return None
    positions, colors = verts
    faces = _obj_faces(lines["f"], len(positions), source)
    if faces is None:
        return None
    tris, normals = faces
    if normals is not None and lines["vn"]:
        new_faces, keep = _unmerge(tris, normals)
    else:
        new_faces, keep = _referenced(tris, len(positions))
    if new_faces.shape[1] != 3:
        new_faces = _triangulate_blocks(new_faces.reshape(-1), np.full(len(new_faces), new_faces.shape[1]))
    new_faces = new_faces.astype(np.int64)
    return MeshArrays(positions[keep], new_faces, None if colors is None else colors[keep])
