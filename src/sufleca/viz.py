"""Pictures and 3D files people look at: overlays of aligned CADs, glTF scenes.

``overlay`` draws each aligned CAD over the photo as a filled translucent silhouette with an
outline (rendered with the project renderer at the photo's intrinsics). ``export_scene`` writes
the lifted target points and the aligned CADs into one .glb, natively (no trimesh import); the
OpenCV camera frame (y down, z forward) is turned into glTF's (y up, z backward) by a 180° rotation
about x, so the scene opens upright in any glTF viewer.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw
from scipy import ndimage

from .render.mesh import Mesh
from .types import Camera, Transform9D

# Distinct colours for up to 10 objects, then they repeat.
PALETTE = np.array([
    (230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128)], dtype=np.uint8)

_CV_TO_GL = np.diag([1.0, -1.0, -1.0])


def label_anchor(silhouette: np.ndarray) -> tuple[int, int] | None:
    """The pixel ``(u, v)`` of a (H,W) bool silhouette farthest from its border (the centre of its
    widest part), where a label sits on the object whatever its shape; None when it is empty.
    Ties go to the first pixel in row-major order.

    The distance transform runs on the silhouette's bounding box with a one-pixel empty border:
    the same distances as over the whole image (every pixel outside the box is empty, and the
    border is at most as far as any of them), at a fraction of the cost for a small object."""
    rows, cols = np.flatnonzero(silhouette.any(axis=1)), np.flatnonzero(silhouette.any(axis=0))
    if not len(rows):
        return None
    v0, u0 = rows[0], cols[0]
    box = silhouette[v0:rows[-1] + 1, u0:cols[-1] + 1]
    dist = ndimage.distance_transform_edt(np.pad(box, 1))[1:-1, 1:-1]
    v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(u0 + u), int(v0 + v)


def overlay(image: np.ndarray, camera: Camera, objects: Sequence[tuple[Mesh, Transform9D]], *,
            labels: Sequence[str] | None = None, alpha: float = 0.45, renderer=None) -> np.ndarray:
    """The photo (H,W,3) uint8 with each (mesh, T_cam_from_cad) drawn as a translucent fill and outline.

    Objects occlude each other by depth. ``labels`` (one per object) are written on each visible
    silhouette, centred at ``label_anchor``. Returns a new (H,W,3) uint8 image.
    """
    out = np.asarray(image, dtype=np.uint8).copy()
    if not objects:
        return out
    if renderer is None:
        from .render.renderer import Renderer

        renderer = Renderer(camera.width, camera.height)
    ren = renderer.render(camera, list(objects), background=(0, 0, 0))
    inst = ren.instance
    blend = out.astype(np.float32)
    for i in range(len(objects)):
        sil = inst == i + 1
        if not sil.any():
            continue
        col = PALETTE[i % len(PALETTE)].astype(np.float32)
        blend[sil] = (1 - alpha) * blend[sil] + alpha * col
        edge = sil & ~ndimage.binary_erosion(sil, iterations=2)
        blend[edge] = col
    out = np.clip(blend, 0, 255).astype(np.uint8)
    if labels:
        pil = Image.fromarray(out)
        draw = ImageDraw.Draw(pil)
        H, W = inst.shape
        for i, text in enumerate(labels[: len(objects)]):
            anchor = label_anchor(inst == i + 1)
            if anchor is None:
                continue
            w, h = 7 * len(text) + 4, 12
            # the label box centred on the anchor, kept inside the image
            x0 = int(np.clip(anchor[0] - w // 2, 0, max(W - w, 0)))
            y0 = int(np.clip(anchor[1] - h // 2, 0, max(H - h, 0)))
            draw.rectangle([x0, y0, x0 + w, y0 + h], fill=tuple(int(c) for c in PALETTE[i % len(PALETTE)]))
            draw.text((x0 + 2, y0), text, fill=(255, 255, 255))
        out = np.asarray(pil)
    return out


def save_png(path: str | Path, image: np.ndarray) -> None:
    """Write an (H,W,3) uint8 image as PNG, with zlib's fastest level (a 640 x 480 photo: 14 ms and
    146 KiB against 42 ms and 107 KiB at PIL's default level 6; a one-shot align writes two)."""
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(str(path), compress_level=1)


# glTF 2.0 constants: accessor component types, primitive modes, buffer-view targets.
_GL_UNSIGNED_BYTE, _GL_UNSIGNED_INT, _GL_FLOAT = 5121, 5125, 5126
_GL_POINTS, _GL_TRIANGLES = 0, 4
_GL_ARRAY_BUFFER, _GL_ELEMENT_ARRAY_BUFFER = 34962, 34963
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942  # "glTF", "JSON", "BIN\0"


class _GlbBuffer:
    """The binary chunk of a .glb being built: buffer views (each 4-byte aligned) and accessors."""

    def __init__(self) -> None:
        self.blobs: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, target: int, *, normalized: bool = False) -> int:
        """Append ``array`` ((N,) or (N,k); float32, uint8 or uint32) as an accessor of glTF ``kind``
        ("SCALAR", "VEC3", "VEC4"); returns its index. Every accessor carries its min and max."""
        component = {np.float32: _GL_FLOAT, np.uint8: _GL_UNSIGNED_BYTE, np.uint32: _GL_UNSIGNED_INT}[array.dtype.type]
        blob = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False).tobytes()
        self.views.append({"buffer": 0, "byteOffset": self.size, "byteLength": len(blob), "target": target})
        padded = blob + b"\0" * (-len(blob) % 4)
        self.blobs.append(padded)
        self.size += len(padded)
        rows = array.reshape(len(array), -1)
        accessor = {"bufferView": len(self.views) - 1, "componentType": component, "count": len(array), "type": kind,
                    "min": rows.min(0).tolist(), "max": rows.max(0).tolist()}
        if normalized:
            accessor["normalized"] = True
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def _glb_bytes(primitives: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]]) -> bytes:
    """A glTF 2.0 binary of one node and mesh per (name, positions (N,3) float, colours (N,4) uint8
    RGBA, faces (F,3) int | None: a POINTS primitive) in the glTF frame; the points get an unlit-looking
    white material, as trimesh wrote them."""
    buf = _GlbBuffer()
    meshes = []
    for name, positions, colors, faces in primitives:
        attributes = {"POSITION": buf.add(np.asarray(positions, np.float32), "VEC3", _GL_ARRAY_BUFFER),
                      "COLOR_0": buf.add(np.asarray(colors, np.uint8), "VEC4", _GL_ARRAY_BUFFER, normalized=True)}
        primitive: dict = {"attributes": attributes, "mode": _GL_POINTS if faces is None else _GL_TRIANGLES}
        if faces is None:
            primitive["material"] = 0
        else:
            primitive["indices"] = buf.add(np.asarray(faces, np.uint32).reshape(-1), "SCALAR", _GL_ELEMENT_ARRAY_BUFFER)
        meshes.append({"name": name, "primitives": [primitive]})
    gltf = {"asset": {"version": "2.0", "generator": "sufleca"}, "scene": 0,
            "scenes": [{"nodes": list(range(len(meshes)))}],
            "nodes": [{"name": m["name"], "mesh": i} for i, m in enumerate(meshes)], "meshes": meshes,
            "materials": [{"pbrMetallicRoughness": {"baseColorFactor": [1, 1, 1, 1], "metallicFactor": 0,
                                                    "roughnessFactor": 0}}],
            "accessors": buf.accessors, "bufferViews": buf.views, "buffers": [{"byteLength": buf.size}]}
    text = json.dumps(gltf, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    body = b"".join(buf.blobs)
    chunks = struct.pack("<II", len(text), _GLB_JSON) + text + struct.pack("<II", len(body), _GLB_BIN) + body
    return struct.pack("<III", _GLB_MAGIC, 2, 12 + len(chunks)) + chunks


def export_scene(path: str | Path, points_cam: np.ndarray | None, objects: Sequence[tuple[Mesh, Transform9D]],
                 point_colors: np.ndarray | None = None) -> bool:
    """Write a .glb with the target points (N,3) camera frame (``point_colors`` (N,3) uint8, grey
    without) and each mesh posed by T_cam_from_cad in its palette colour; nodes ``target_points``
    and ``cad_{i}_{mesh.name}``, in the glTF frame (``_CV_TO_GL``). Written natively (no trimesh).

    Returns False, writing nothing, when there are neither points nor objects (glTF cannot hold an
    empty scene)."""
    primitives = []
    if points_cam is not None and len(points_cam):
        pts = np.asarray(points_cam, dtype=np.float64) @ _CV_TO_GL.T
        cols = (np.asarray(point_colors, dtype=np.uint8) if point_colors is not None
                else np.tile(np.array([[200, 200, 200]], np.uint8), (len(pts), 1)))
        cols = np.concatenate([cols, np.full((len(cols), 1), 255, np.uint8)], axis=1)
        primitives.append(("target_points", pts, cols, None))
    for i, (mesh, T) in enumerate(objects):
        verts = T.apply(mesh.vertices) @ _CV_TO_GL.T
        col = np.append(PALETTE[i % len(PALETTE)], 255).astype(np.uint8)
        primitives.append((f"cad_{i}_{mesh.name}", verts, np.tile(col, (len(verts), 1)), mesh.faces))
    if not primitives:
        return False
    Path(path).write_bytes(_glb_bytes(primitives))
    return True
