"""One triangle-mesh type for every CAD source (files, procedural furniture).

Coordinates are in the CAD frame (the file's own frame), metres, with a declared up axis
(``"+y"`` for glTF/ShapeNet/procedural furniture). Colour comes from a texture (``uv`` +
``texture``) or from ``vertex_colors``; when neither is present the mesh renders light grey.

Texture coordinates follow the OBJ convention: ``v`` points up and ``(0, 0)`` is the bottom-left
corner of the image, so texel row ``(1 - v) * h`` of ``texture`` (row 0 = the image's top row)
is sampled. glTF stores ``v`` downwards; trimesh flips it on load (and back on export), so a
``Mesh`` from any format uses the same convention and the renderer samples ``(u, 1 - v)``.

``load_mesh`` reads .obj (+ .mtl and textures), .ply, .off, .stl, .glb and .gltf through trimesh;
common .ply and .obj files (no texture, no material) are read by ``mesh_readers`` into the same
arrays without importing trimesh (0.5-1.4 s of a one-shot command's start-up).
A scene (glTF nodes, multi-object OBJ) is flattened: each part's node transform is applied and the
parts are concatenated. Colour sources are merged into one:

- parts sharing one texture keep it;
- parts with different textures are baked into one texture atlas (shelf-packed tiles padded by
  wrapping, so bilinear lookups near a tile border match repeat-wrap sampling of the original;
  uniformly coloured or uncoloured parts get a small solid tile) with remapped uvs, when all uvs lie
  in [0, 1] and the atlas fits ``MAX_ATLAS_SIZE``;
- otherwise (repeating uvs, per-vertex colours beside textures, an oversized atlas) every part gets
  per-vertex colours, textured parts sampled bilinearly from their texture at the vertex uvs (this
  loses texture detail between vertices);
- face colours become per-vertex colours on unshared vertices (three per face).

glTF's ``baseColorFactor`` multiplies the texture; without a texture it is a linear colour and is
converted to sRGB. Alpha is dropped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

MESH_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
SAVE_FORMATS = (".obj", ".ply", ".off", ".stl", ".glb")
DEFAULT_COLOR = (199, 199, 199)  # uint8 RGB of meshes (or parts) without any colour
MAX_ATLAS_SIZE = 8192  # pixels per side of a baked texture atlas
ATLAS_PADDING = 8  # wrap-around pixels around each atlas tile (keeps mip levels <= 3 clean)

UP_AXES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1),
           "-z": (0, 0, -1)}


@dataclasses.dataclass(frozen=True, eq=False)
class Mesh:
    """vertices (V,3) float32; faces (F,3) int32; uv (V,2) float32 | None, v up (glTF flips on load);
    texture (h,w,3) uint8 | None; vertex_colors (V,3) uint8 | None; up_axis one of ``UP_AXES``."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    up_axis: str = "+y"
    name: str = "mesh"

    def __post_init__(self) -> None:
        V = np.ascontiguousarray(self.vertices, dtype=np.float32)
        F = np.ascontiguousarray(self.faces, dtype=np.int32)
        if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
            raise InputError(f"mesh {self.name!r}: expected (V,3) vertices with V > 0, got {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0:
            raise InputError(f"mesh {self.name!r}: expected (F,3) faces with F > 0, got {F.shape}")
        if not np.all(np.isfinite(V)):
            raise InputError(f"mesh {self.name!r}: vertices contain NaN or inf")
        if F.min() < 0 or F.max() >= V.shape[0]:
            raise InputError(f"mesh {self.name!r}: face indices outside [0, {V.shape[0]})")
        if self.up_axis not in UP_AXES:
            raise InputError(f"mesh {self.name!r}: up_axis {self.up_axis!r} not in {sorted(UP_AXES)}")
        object.__setattr__(self, "vertices", V)
        object.__setattr__(self, "faces", F)
        if self.uv is not None:
            uv = np.ascontiguousarray(self.uv, dtype=np.float32)
            if uv.shape != (V.shape[0], 2):
                raise InputError(f"mesh {self.name!r}: uv shape {uv.shape} != ({V.shape[0]}, 2)")
            object.__setattr__(self, "uv", uv)
        if self.texture is not None:
            tex = np.ascontiguousarray(self.texture, dtype=np.uint8)
            if tex.ndim != 3 or tex.shape[2] != 3:
                raise InputError(f"mesh {self.name!r}: texture must be (h,w,3) uint8, got {tex.shape}")
            object.__setattr__(self, "texture", tex)
        if self.vertex_colors is not None:
            vc = np.ascontiguousarray(self.vertex_colors, dtype=np.uint8)
            if vc.shape != (V.shape[0], 3):
                raise InputError(f"mesh {self.name!r}: vertex_colors shape {vc.shape} != ({V.shape[0]}, 3)")
            object.__setattr__(self, "vertex_colors", vc)

    @property
    def bounds(self) -> np.ndarray:
        """(2,3): axis-aligned min and max corner in the CAD frame."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)]).astype(np.float64)

    @property
    def center(self) -> np.ndarray:
        """(3,): centre of the bounding box."""
        b = self.bounds
        return (b[0] + b[1]) / 2

    @property
    def extents(self) -> np.ndarray:
        """(3,): bounding-box side lengths."""
        b = self.bounds
        return b[1] - b[0]

    @property
    def largest_extent(self) -> float:
        return float(self.extents.max())

    def scaled(self, factor: float) -> Mesh:
        """This mesh with its vertices multiplied by ``factor`` (e.g. 0.001 for a CAD in mm)."""
        if not (np.isfinite(factor) and factor > 0):
            raise InputError(f"mesh {self.name!r}: scale factor must be a positive number, got {factor}")
        return dataclasses.replace(self, vertices=self.vertices * float(factor))

    @property
    def up(self) -> np.ndarray:
        """(3,) unit up direction in the CAD frame."""
        return np.asarray(UP_AXES[self.up_axis], dtype=np.float64)

    @property
    def has_texture(self) -> bool:
        return self.uv is not None and self.texture is not None


# --------------------------------------------------------------------------------------------
# Hashing
# --------------------------------------------------------------------------------------------
# Plausible largest extent of a CAD in its own units, taken as metres (or a unit-size normalised
# CAD): a chair in millimetres (500-1000) or a building-sized extent means the units are wrong.
PLAUSIBLE_CAD_EXTENT = (0.01, 20.0)


def check_cad_units(mesh: Mesh, source: str) -> float:
    """Refuse a mesh whose largest extent is outside ``PLAUSIBLE_CAD_EXTENT``; return the extent.

    The ``InputError`` names ``source`` (the file), the extent and the ``--cad-scale`` that
    converts the likely unit (millimetres, centimetres) to metres.
    """
    ext = mesh.largest_extent
    lo, hi = PLAUSIBLE_CAD_EXTENT
    if lo <= ext <= hi:
        return ext
    hint = "check its units"
    for factor, unit in ((0.01, "centimetres"), (0.001, "millimetres")):
        if lo <= ext * factor <= 5.0:
            hint = f"if it is in {unit}, pass --cad-scale {factor:g}"
            break
    raise InputError(f"CAD {source}: largest extent {ext:.4g} units, outside the plausible {lo:g}-{hi:g} "
                     f"for metres; {hint} (--no-unit-check to accept it)")


def mesh_hash(mesh: Mesh) -> str:
    """16 hex digits of the sha256 of the mesh's geometry, colour data and up axis.

    Covers vertices, faces, uv, texture (with its shape) and vertex colours byte for byte, plus
    ``up_axis`` (it changes the render views); not ``name``. Keys render-pool caches.
    """
    h = hashlib.sha256()
    for label, arr in (("v", mesh.vertices), ("f", mesh.faces), ("uv", mesh.uv), ("tex", mesh.texture),
                       ("vc", mesh.vertex_colors)):
        h.update(label.encode())
        if arr is None:
            h.update(b"none")
        else:
            h.update(str(arr.shape).encode())
            h.update(np.ascontiguousarray(arr).tobytes())
    h.update(mesh.up_axis.encode())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------
@dataclasses.dataclass
class _Part:
    """One scene part in the CAD frame: exactly one of (uv + texture), colors, or neither."""

    vertices: np.ndarray  # (n,3) float64
    faces: np.ndarray  # (m,3) int64
    uv: np.ndarray | None = None  # (n,2), OBJ convention
    texture: np.ndarray | None = None  # (h,w,3) uint8
    colors: np.ndarray | None = None  # (n,3) uint8

    @property
    def uniform_color(self) -> np.ndarray | None:
        """(3,) uint8 when the part has one colour everywhere (or none: the default)."""
        if self.texture is not None:
            return None
        if self.colors is None:
            return np.asarray(DEFAULT_COLOR, dtype=np.uint8)
        if np.all(self.colors == self.colors[0]):
            return self.colors[0]
        return None


def _image_array(image: Any) -> np.ndarray | None:
    """PIL image (any mode) or array -> (h,w,3) uint8, or None."""
    if image is None:
        return None
    if hasattr(image, "convert"):
        arr = np.asarray(image.convert("RGB"))
    else:
        arr = np.asarray(image)
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=2)
        arr = arr[..., :3]
        if arr.dtype != np.uint8:
            arr = np.clip(np.round(arr * (255.0 if arr.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
    if arr.ndim != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        return None
    return np.ascontiguousarray(arr, dtype=np.uint8)


def _linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear colour in [0, 1] -> sRGB in [0, 1] (the standard piecewise curve)."""
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def _material_texture_and_color(material: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(texture (h,w,3) uint8 | None, colour (3,) uint8 | None) of a trimesh material."""
    from trimesh.visual.material import PBRMaterial, SimpleMaterial

    if isinstance(material, PBRMaterial):
        factor = None if material.baseColorFactor is None else \
            np.asarray(material.baseColorFactor, dtype=np.float64)[:3] / 255.0
        tex = _image_array(material.baseColorTexture)
        if tex is not None:
            if factor is not None and not np.allclose(factor, 1.0):
                tex = np.clip(np.round(tex * factor), 0, 255).astype(np.uint8)
            return tex, None
        if factor is not None:
            return None, np.round(_linear_to_srgb(factor) * 255).astype(np.uint8)
        return None, None
    if isinstance(material, SimpleMaterial):
        tex = _image_array(material.image)
        if tex is not None:
            return tex, None
        diffuse = getattr(material, "diffuse", None)
        if diffuse is not None:
            return None, np.asarray(diffuse, dtype=np.uint8)[:3]
    return None, None


def _part_from_trimesh(geom: Any, transform: np.ndarray) -> _Part | None:
    """A trimesh.Trimesh (with its visual) placed by a 4x4 node transform -> _Part."""
    V = np.asarray(geom.vertices, dtype=np.float64)
    F = np.asarray(geom.faces, dtype=np.int64)
    if V.shape[0] == 0 or F.ndim != 2 or F.shape[0] == 0:
        return None
    V = V @ transform[:3, :3].T + transform[:3, 3]
    visual = geom.visual
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        uv = getattr(visual, "uv", None)
        tex, color = _material_texture_and_color(visual.material)
        if tex is not None and uv is not None and len(uv) == len(V) and np.all(np.isfinite(uv)):
            return _Part(V, F, uv=np.asarray(uv, dtype=np.float64), texture=tex)
        if color is not None:
            return _Part(V, F, colors=np.tile(color, (len(V), 1)))
        return _Part(V, F)
    if kind == "vertex":
        return _Part(V, F, colors=np.asarray(visual.vertex_colors, dtype=np.uint8)[:, :3])
    if kind == "face":
        fc = np.asarray(visual.face_colors, dtype=np.uint8)[:, :3]
        return _Part(V[F].reshape(-1, 3), np.arange(3 * len(F), dtype=np.int64).reshape(-1, 3),
                     colors=np.repeat(fc, 3, axis=0))
    return _Part(V, F)


def _sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup (repeat wrap) at uv (n,2), OBJ convention -> (n,3) uint8."""
    h, w = texture.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * w - 0.5
    y = np.mod(1.0 - uv[:, 1], 1.0) * h - 0.5
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    tex = texture.astype(np.float64)

    def at(xi: np.ndarray, yi: np.ndarray) -> np.ndarray:
        return tex[np.mod(yi, h), np.mod(xi, w)]

    out = (at(x0, y0) * (1 - fx) * (1 - fy) + at(x0 + 1, y0) * fx * (1 - fy)
           + at(x0, y0 + 1) * (1 - fx) * fy + at(x0 + 1, y0 + 1) * fx * fy)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def _pack_atlas(tiles: list[np.ndarray]) -> tuple[np.ndarray, list[tuple[int, int]]] | None:
    """Shelf-pack padded tiles; returns (atlas, content origin (x, y) per tile) or None if too big."""
    pad = ATLAS_PADDING
    sizes = [(t.shape[1] + 2 * pad, t.shape[0] + 2 * pad) for t in tiles]
    area = sum(w * h for w, h in sizes)
    row_limit = max(max(w for w, _ in sizes), int(np.ceil(np.sqrt(area))))
    order = sorted(range(len(tiles)), key=lambda i: -sizes[i][1])
    origins: list[tuple[int, int]] = [(0, 0)] * len(tiles)
    x = y = row_h = width = 0
    for i in order:
        w, h = sizes[i]
        if x > 0 and x + w > row_limit:
            y += row_h
            x = row_h = 0
        origins[i] = (x, y)
        x += w
        row_h = max(row_h, h)
        width = max(width, x)
    height = y + row_h
    if width > MAX_ATLAS_SIZE or height > MAX_ATLAS_SIZE:
        return None
    atlas = np.zeros((height, width, 3), dtype=np.uint8)
    content = []
    for i, tile in enumerate(tiles):
        x0, y0 = origins[i]
        padded = np.pad(tile, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")  # as GL_REPEAT sampling
        atlas[y0:y0 + padded.shape[0], x0:x0 + padded.shape[1]] = padded
        content.append((x0 + pad, y0 + pad))
    return atlas, content


def _same_texture(a: np.ndarray, b: np.ndarray) -> bool:
    return a is b or (a.shape == b.shape and np.array_equal(a, b))


def _merge_parts(parts: list[_Part], up_axis: str, name: str) -> Mesh:
    """Concatenate parts into one Mesh with one colour source (see the module docstring)."""
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    V = np.concatenate([p.vertices for p in parts])
    F = np.concatenate([p.faces + o for p, o in zip(parts, offsets[:-1])])
    textured = [p for p in parts if p.texture is not None]
    if not textured:
        if all(p.colors is None for p in parts):
            return Mesh(V, F, up_axis=up_axis, name=name)
        colors = np.concatenate([p.colors if p.colors is not None else
                                 np.tile(np.asarray(DEFAULT_COLOR, np.uint8), (len(p.vertices), 1))
                                 for p in parts])
        return Mesh(V, F, vertex_colors=colors, up_axis=up_axis, name=name)
    if len(textured) == len(parts) and all(_same_texture(p.texture, textured[0].texture) for p in textured):
        uv = np.concatenate([p.uv for p in parts])
        return Mesh(V, F, uv=uv, texture=textured[0].texture, up_axis=up_axis, name=name)
    atlas = None
    tol = 1e-4
    if all(p.uniform_color is not None or (p.uv.min() >= -tol and p.uv.max() <= 1 + tol) for p in parts):
        tiles: list[np.ndarray] = []
        tile_of_part: list[int] = []
        for p in parts:
            img = p.texture if p.texture is not None else np.tile(p.uniform_color, (4, 4, 1))
            j = next((k for k, t in enumerate(tiles) if _same_texture(t, img)), None)
            if j is None:
                tiles.append(img)
                j = len(tiles) - 1
            tile_of_part.append(j)
        atlas = _pack_atlas(tiles)
    if atlas is not None:
        image, origins = atlas
        Ha, Wa = image.shape[:2]
        uvs = []
        for p, j in zip(parts, tile_of_part):
            h, w = tiles[j].shape[:2]
            x0, y0 = origins[j]
            uv = np.clip(p.uv, 0.0, 1.0) if p.texture is not None else np.full((len(p.vertices), 2), 0.5)
            u = (x0 + uv[:, 0] * w) / Wa
            v = 1.0 - (y0 + (1.0 - uv[:, 1]) * h) / Ha
            uvs.append(np.stack([u, v], axis=1))
        return Mesh(V, F, uv=np.concatenate(uvs), texture=image, up_axis=up_axis, name=name)
    colors = []
    for p in parts:
        if p.texture is not None:
            colors.append(_sample_texture(p.texture, p.uv))
        elif p.colors is not None:
            colors.append(p.colors)
        else:
            colors.append(np.tile(np.asarray(DEFAULT_COLOR, np.uint8), (len(p.vertices), 1)))
    return Mesh(V, F, vertex_colors=np.concatenate(colors), up_axis=up_axis, name=name)


def _check_file(path: Path, what: str = "mesh file") -> None:
    if not path.exists():
        raise InputError(f"{what} {str(path)!r}: not found")
    if not path.is_file():
        raise InputError(f"{what} {str(path)!r}: not a regular file")
    if path.stat().st_size == 0:
        raise InputError(f"{what} {str(path)!r}: empty file")


# An OBJ f/l/p line holding a "-": a relative (negative) index, as no other "-" can stand there
# but in a comment (then the rewrite changes nothing). Searched in "\n" + data: a literal first
# character lets the regex engine jump from line to line (0.14 s for 22 MB, trimesh takes 1.2 s).
_OBJ_RELATIVE_INDEX = re.compile(rb"\n[ \t]*[flp][ \t][^\n-]*-")
_OBJ_INDEX_KINDS = (b"v", b"vt", b"vn")  # what the 1st, 2nd, 3rd number of an f-line "v/vt/vn" counts


def _obj_absolute_indices(data: bytes, source: str) -> bytes:
    """OBJ text ``data`` with every relative index of its f, l and p lines made absolute.

    Per the OBJ specification index -k refers to the k-th last ``v`` (or ``vt``, ``vn``: each counted
    in its own list) read *before that line*; -1 is the latest. trimesh counts it from the end of
    the whole file instead, which joins the wrong vertices silently when vertices follow the faces
    that use them. Lines are joined at backslash continuations as trimesh does; a face line's
    trailing comment is dropped. Raises ``InputError`` naming ``source`` for a relative index that
    reaches before the first element of its list (or is -0).
    """
    counts = dict.fromkeys(_OBJ_INDEX_KINDS, 0)
    lines = data.replace(b"\r\n", b"\n").replace(b"\\\n", b"").split(b"\n")
    for lineno, line in enumerate(lines, start=1):
        words = line.split()
        if not words:
            continue
        key = words[0]
        if key in counts:
            counts[key] += 1
        elif key in (b"f", b"l", b"p") and b"-" in line:
            out = [key]
            for word in words[1:]:
                if word.startswith(b"#"):
                    break
                refs = word.split(b"/")
                for k, ref in enumerate(refs[:3]):
                    if ref.startswith(b"-"):
                        kind = _OBJ_INDEX_KINDS[k]
                        try:
                            back = int(ref)
                        except ValueError:
                            raise InputError(f"mesh file {source!r}: line {lineno}: index {ref.decode(errors='replace')!r} "
                                             "is not an integer") from None
                        if not -counts[kind] <= back <= -1:
                            raise InputError(f"mesh file {source!r}: line {lineno}: relative index {back} is not one "
                                             f"of the {counts[kind]} {kind.decode()} lines above it")
                        refs[k] = b"%d" % (counts[kind] + back + 1)
                out.append(b"/".join(refs))
            lines[lineno - 1] = b" ".join(out)
    return b"\n".join(lines)


def _degenerate(mesh: Mesh) -> bool:
    """True when no face of ``mesh`` has positive area: twice its area is at most 1e-12 times the
    squared largest extent (repeated or collinear vertices, up to rounding)."""
    V = mesh.vertices.astype(np.float64)
    tri = V[mesh.faces]
    twice_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return not bool(np.any(twice_area > 1e-12 * float(np.ptp(V, axis=0).max()) ** 2))


def _read_bytes(path: Path) -> bytes:
    """The bytes of the mesh file ``path``; a one-line ``InputError`` when it cannot be read."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(f"mesh file {str(path)!r}: cannot be read ({type(exc).__name__}: {exc.strerror})") from None


def _trimesh_parts(path: Path, ext: str, obj_data: bytes | None) -> list[_Part]:
    """The parts of the mesh file ``path`` read by trimesh; ``obj_data``: an OBJ's text with its
    relative indices made absolute (read instead of the file, its .mtl and textures beside it)."""
    from io import BytesIO

    import trimesh

    source: Any = str(path)
    options: dict[str, Any] = {}
    if obj_data is not None:
        source = BytesIO(obj_data)
        options = {"file_type": "obj", "resolver": trimesh.resolvers.FilePathResolver(str(path))}
    try:
        loaded = trimesh.load(source, process=False, **options)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many unrelated types for malformed files
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise InputError(f"mesh file {str(path)!r}: cannot be read as {ext[1:]} ({type(exc).__name__}: {first})") \
            from None
    placed: list[tuple[Any, np.ndarray]] = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            placed.append((loaded.geometry.get(geom_name), np.asarray(transform, dtype=np.float64)))
    elif isinstance(loaded, trimesh.Trimesh):
        placed.append((loaded, np.eye(4)))
    parts = [_part_from_trimesh(geom, T) for geom, T in placed if isinstance(geom, trimesh.Trimesh)]
    return [part for part in parts if part is not None]


def _native_parts(path: Path, ext: str, data: bytes) -> list[_Part] | None:
    """The one part of a .ply or .obj file (``data``, an OBJ's relative indices made absolute) read
    without trimesh (``mesh_readers``); None for a file the native readers leave to trimesh."""
    from .mesh_readers import read_obj, read_ply

    arrays = (read_ply if ext == ".ply" else read_obj)(data, str(path))
    if arrays is None:
        return None
    # + 0.0 turns -0.0 into 0.0, as the node transform does on the trimesh path (same mesh_hash)
    return [_Part(arrays.vertices + 0.0, arrays.faces, colors=arrays.colors)]


def load_mesh(path: str | os.PathLike, up_axis: str = "+y", name: str | None = None, *,
              native: bool = True) -> Mesh:
    """Read a triangle mesh (.obj, .ply, .off, .stl, .glb, .gltf) into a ``Mesh`` in its own frame.

    Scene node transforms are applied and parts concatenated; textures and colours are kept as the
    module docstring describes. ``up_axis`` declares the file's up direction (it is not stored in
    mesh files; glTF and ShapeNet use "+y"); ``name`` defaults to the file stem. Raises a one-line
    ``InputError`` naming the file when it is missing, empty, unreadable, holds no triangles or only
    degenerate (zero-area) ones. An OBJ's relative (negative) indices count back from their own line,
    as the OBJ specification says (``_obj_absolute_indices``). Common .ply and .obj files are read
    without importing trimesh, into the same arrays (``mesh_readers``); ``native=False`` reads every
    file through trimesh (the reference those readers are tested against).
    """
    p = Path(path)
    if up_axis not in UP_AXES:
        raise InputError(f"up_axis {up_axis!r} not in {sorted(UP_AXES)}")
    ext = p.suffix.lower()
    if ext not in MESH_FORMATS:
        raise InputError(f"mesh file {str(p)!r}: unsupported extension {ext!r}; use one of {MESH_FORMATS}")
    _check_file(p)
    data = _read_bytes(p) if ext in (".obj", ".ply") else None
    rewritten = None
    if ext == ".obj" and _OBJ_RELATIVE_INDEX.search(b"\n" + data) is not None:
        rewritten = _obj_absolute_indices(data, str(p))
    parts = None
    if native and data is not None:
        parts = _native_parts(p, ext, data if rewritten is None else rewritten)
    if parts is None:
        parts = _trimesh_parts(p, ext, rewritten)
    if not parts:
        raise InputError(f"mesh file {str(p)!r}: contains no triangles")
    V = np.concatenate([q.vertices for q in parts])
    if not np.all(np.isfinite(V)):
        raise InputError(f"mesh file {str(p)!r}: vertices contain NaN or inf")
    mesh = _merge_parts(parts, up_axis, name if name is not None else p.stem)
    if _degenerate(mesh):
        raise InputError(f"mesh file {str(p)!r}: all {len(mesh.faces)} faces are degenerate (zero area: repeated "
                         "or collinear vertices); nothing to render")
    return mesh


# --------------------------------------------------------------------------------------------
# Saving
# --------------------------------------------------------------------------------------------
def _to_trimesh(mesh: Mesh, bake_texture: bool) -> Any:
    """Mesh -> trimesh.Trimesh with its texture (or, with ``bake_texture``, vertex colours)."""
    import trimesh
    from PIL import Image

    if mesh.has_texture and not bake_texture:
        visual = trimesh.visual.TextureVisuals(
            uv=mesh.uv.astype(np.float64),
            material=trimesh.visual.material.SimpleMaterial(image=Image.fromarray(mesh.texture),
                                                             diffuse=(255, 255, 255, 255)))
    elif mesh.has_texture:
        visual = trimesh.visual.ColorVisuals(vertex_colors=_sample_texture(mesh.texture, mesh.uv.astype(np.float64)))
    elif mesh.vertex_colors is not None:
        visual = trimesh.visual.ColorVisuals(vertex_colors=mesh.vertex_colors)
    else:
        visual = None
    return trimesh.Trimesh(mesh.vertices.astype(np.float64), mesh.faces, visual=visual, process=False)


def _atomic_write(path: Path, data: bytes) -> None:
    """``data`` into ``path`` atomically, with a plain ``open()``'s mode (``io.atomic_write``)."""
    from ..io import atomic_write

    with atomic_write(path) as f:
        f.write(data)


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> list[Path]:
    """Write ``mesh`` to .glb, .obj, .ply, .off or .stl (each file atomically); returns the files.

    Colour kept: .glb embeds the texture or vertex colours; .obj writes ``<stem>.mtl`` and
    ``<stem>.png`` beside it for a texture (vertex colours go into the ``v`` lines); .ply stores
    vertex colours (a texture is baked to vertex colours); .off and .stl store geometry only. The
    up axis is not stored: pass it again to ``load_mesh``.
    """
    import trimesh.exchange.obj

    p = Path(path)
    ext = p.suffix.lower()
    if ext not in SAVE_FORMATS:
        raise InputError(f"mesh file {str(p)!r}: cannot save {ext!r}; use one of {SAVE_FORMATS}")
    if not p.parent.is_dir():
        raise InputError(f"mesh file {str(p)!r}: folder {str(p.parent)!r} does not exist")
    written: list[Path] = []
    if ext == ".obj":
        tm = _to_trimesh(mesh, bake_texture=False)
        text, extra = trimesh.exchange.obj.export_obj(tm, include_texture=True, return_texture=True,
                                                      mtl_name=f"{p.stem}.mtl", include_normals=False)
        for fname, blob in extra.items():
            target = p.parent / fname
            _atomic_write(target, blob)
            written.append(target)
        _atomic_write(p, text.encode())
    else:
        tm = _to_trimesh(mesh, bake_texture=ext == ".ply")
        blob = tm.export(file_type=ext[1:])
        _atomic_write(p, blob if isinstance(blob, bytes) else blob.encode())
    written.append(p)
    return written
