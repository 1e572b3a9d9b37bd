"""Pictures and 3D files people look at: overlays of aligned CADs, glTF scenes.

``overlay`` draws each aligned CAD over the photo as a filled translucent silhouette with an
outline (rendered with the project renderer at the photo's intrinsics). ``export_scene`` writes
the lifted target points and the aligned CADs into one .glb; the OpenCV camera frame (y down,
z forward) is turned into glTF's (y up, z backward) by a 180° rotation about x, so the scene opens
upright in any glTF viewer.
"""

from __future__ import annotations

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
    Ties go to the first pixel in row-major order."""
    if not silhouette.any():
        return None
    dist = ndimage.distance_transform_edt(np.pad(silhouette, 1))[1:-1, 1:-1]
    v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return int(u), int(v)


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
    """Write an (H,W,3) uint8 image as PNG."""
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(str(path))


def export_scene(path: str | Path, points_cam: np.ndarray | None, objects: Sequence[tuple[Mesh, Transform9D]],
                 point_colors: np.ndarray | None = None) -> bool:
    """Write a .glb with the target points (N,3) camera frame and each mesh posed by T_cam_from_cad.

    Returns False, writing nothing, when there are neither points nor objects (glTF cannot hold an
    empty scene)."""
    import trimesh

    scene = trimesh.Scene()
    if points_cam is not None and len(points_cam):
        pts = np.asarray(points_cam, dtype=np.float64) @ _CV_TO_GL.T
        cols = (np.asarray(point_colors, dtype=np.uint8) if point_colors is not None
                else np.tile(np.array([[200, 200, 200]], np.uint8), (len(pts), 1)))
        cols = np.concatenate([cols, np.full((len(cols), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(trimesh.PointCloud(pts, colors=cols), geom_name="target_points")
    for i, (mesh, T) in enumerate(objects):
        verts = T.apply(mesh.vertices) @ _CV_TO_GL.T
        col = np.append(PALETTE[i % len(PALETTE)], 255).astype(np.uint8)
        tm = trimesh.Trimesh(verts, mesh.faces, process=False,
                             vertex_colors=np.tile(col, (len(verts), 1)))
        scene.add_geometry(tm, geom_name=f"cad_{i}_{mesh.name}")
    if not scene.geometry:
        return False
    scene.export(str(path))
    return True
