"""What the alignment commands write: result.json, overlay.png and scene.glb."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..render.mesh import Mesh
from ..types import AlignmentResult, Camera
from ..viz import export_scene, overlay, save_png


def write_alignment_outputs(out_dir: Path, image: np.ndarray, camera: Camera, results: Sequence[AlignmentResult],
                            meshes: Sequence[Mesh], labels: Sequence[str], payload: dict[str, Any],
                            renderer=None) -> list[Path]:
    """Write ``result.json`` (``payload``), ``overlay.png`` and ``scene.glb`` into ``out_dir``.

    Only results with status "ok" are drawn. The scene holds every instance's lifted points
    (coloured from the image) and the aligned CADs. Returns the written paths.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    ok = [(m, r.T_cam_from_cad) for m, r in zip(meshes, results) if r.ok and r.T_cam_from_cad is not None]
    ok_labels = [lab for lab, r in zip(labels, results) if r.ok and r.T_cam_from_cad is not None]
    paths = [out_dir / "result.json", out_dir / "overlay.png", out_dir / "scene.glb"]
    paths[0].write_text(json.dumps(payload, indent=2))
    save_png(paths[1], overlay(image, camera, ok, labels=ok_labels, renderer=renderer))
    pts, cols = [], []
    for r in results:
        X = r.diagnostics.get("X_cam")
        if X is not None and len(X):
            pts.append(X)
            uv = np.round(X[:, :2] / X[:, 2:3] * [camera.fx, camera.fy] + [camera.cx, camera.cy]).astype(int)
            uv[:, 0] = np.clip(uv[:, 0], 0, camera.width - 1)
            uv[:, 1] = np.clip(uv[:, 1], 0, camera.height - 1)
            cols.append(image[uv[:, 1], uv[:, 0]])
    export_scene(paths[2], np.concatenate(pts) if pts else None, ok,
                 point_colors=np.concatenate(cols) if cols else None)
    return paths
