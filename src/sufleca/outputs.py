"""What the alignment commands write: result.json, overlay.png, image.png and scene.glb."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .io import check_writable_dir, write_json_atomic
from .render.mesh import Mesh
from .types import AlignmentResult, Camera
from .viz import export_scene, overlay, save_png


def prepare_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """Create the output folder ``path`` before any work and prove it writable, or raise
    ``InputError`` in one line when it names an existing file or cannot be written (read-only
    place, a file on the way): ``io.check_writable_dir``."""
    return check_writable_dir(path, flag)


write_json = write_json_atomic  # result.json / retrieval.json: strict JSON, NaN/inf as null


def write_alignment_outputs(out_dir: Path, image: np.ndarray, camera: Camera, *, results: Sequence[AlignmentResult],
                            meshes: Sequence[Mesh], labels: Sequence[str], payload: dict[str, Any],
                            renderer=None) -> list[Path]:
    """Write ``result.json`` (``payload``), ``overlay.png``, ``image.png`` and ``scene.glb`` into ``out_dir``.

    results, meshes, labels: one per instance. Only results with status "ok" are drawn.
    ``image.png`` is the input image (H,W,3) as given, and ``result.json`` gets the intrinsics as
    ``camera`` when ``payload`` has none: ``sufleca view`` puts both on the camera frustum. The scene
    holds the lifted points (``AlignmentResult.artifacts.X_cam``, camera frame, coloured from the
    image) of every instance that aligned ("ok": a failed result carries no artifacts) and the
    aligned CADs; when there is nothing to show (no instance aligned) no ``scene.glb`` is written
    and an older one in ``out_dir`` is removed. Returns the written paths.
    """
    prepare_out_dir(out_dir)
    ok = [(m, r.T_cam_from_cad) for m, r in zip(meshes, results) if r.ok and r.T_cam_from_cad is not None]
    ok_labels = [lab for lab, r in zip(labels, results) if r.ok and r.T_cam_from_cad is not None]
    paths = [out_dir / "result.json", out_dir / "overlay.png", out_dir / "image.png", out_dir / "scene.glb"]
    write_json(paths[0], payload if "camera" in payload else {**payload, "camera": camera.to_dict()})
    save_png(paths[1], overlay(image, camera, ok, labels=ok_labels, renderer=renderer))
    save_png(paths[2], image)
    pts, cols = [], []
    for r in results:
        X = None if r.artifacts is None else r.artifacts.X_cam
        if X is not None and len(X):
            pts.append(X)
            uv = np.round(X[:, :2] / X[:, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]).astype(int)
            uv[:, 0] = np.clip(uv[:, 0], 0, camera.width - 1)
            uv[:, 1] = np.clip(uv[:, 1], 0, camera.height - 1)
            cols.append(image[uv[:, 1], uv[:, 0]])
    if not export_scene(paths[3], np.concatenate(pts) if pts else None, ok,
                        point_colors=np.concatenate(cols) if cols else None):
        paths[3].unlink(missing_ok=True)
        paths.pop()
    return paths
