"""``sufleca fuse``: a predictions CSV (``sufleca predict``) and its dataset -> one row per object.

Per scene: the members (aligned rows) whose frame has a finite camera pose are fused
(``fuse.fuse_scene``); the scene's rows go to ``OUT.parts/<scene>.csv`` (``sufleca.resume``: settings
recorded in ``run.json``, parts verified, one run per ``--out``) and are merged into ``OUT`` when
every scene is done. Each CAD's symmetry about up is read from its mesh (``CadSymmetry``). The camera centres come from the dataset's ``pose/<frame>.txt`` files
(camera-to-world, the ScanNet convention).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..data.scannet25k import cad_file, read_matrix
from ..errors import InputError
from ..geometry.transforms import quat_from_matrix
from ..io import file_sha256
from ..resume import RunFolder, write_csv_atomic, write_part
from .config import FusionConfig
from .fuse import FusedObject, fuse_scene
from .members import Member, by_scene, read_members

ROW_FORMAT = 1
COLUMNS = ("id_scan", "object", "objectCategory", "alignedModelId", "tx", "ty", "tz", "qw", "qx", "qy", "qz", "sx",
           "sy", "sz", "object_score", "fit_score", "n_frames", "frames", "support", "confident", "fusion",
           "depth_scales", "status")


def camera_centre(root: Path, scene: str, frame: str) -> np.ndarray | None:
    """The camera centre (3,) of a frame (``Images/<scene>/pose/<frame>.txt``, camera-to-world 4x4), or
    None when the pose is not finite (ScanNet marks lost tracking so). InputError when the file is
    missing or not a 4x4 matrix."""
    path = root / "Images" / scene / "pose" / f"{frame}.txt"
    if not path.is_file():
        raise InputError(f"--predictions: frame {frame} of scene {scene} is not in --data {root} (no {path})")
    M = read_matrix(path, "pose")
    if M.shape != (4, 4):
        raise InputError(f"pose: {path}: expected a 4x4 camera-to-world matrix, got {M.shape}")
    return M[:3, 3].copy() if np.all(np.isfinite(M)) else None


class CadSymmetry:
    """``symmetry_of(member)`` for ``fuse_scene``: the up-axis symmetry order of the member's CAD, read
    from its mesh in the ShapeNet-layout folder ``cad_root`` (``data.scannet25k.cad_file``, the ScanNet25k layout's rule; ``geometry.symmetry``), once per CAD; 1
    when the mesh is missing or unreadable."""

    def __init__(self, cad_root: Path, up: tuple[float, float, float]) -> None:
        self.cad_root, self.up = Path(cad_root), np.asarray(up, dtype=np.float64)
        self.orders: dict[tuple[str, str], int] = {}

    def __call__(self, member: Member) -> int:
        key = (member.catid, member.model_id)
        if key not in self.orders:
            from ..geometry.symmetry import mesh_up_symmetry_order
            from ..render.mesh import load_mesh

            path = cad_file(self.cad_root, member.catid, member.model_id)
            try:
                mesh = load_mesh(path)
            except InputError:
                self.orders[key] = 1
            else:
                self.orders[key] = mesh_up_symmetry_order(mesh.vertices, mesh.faces, self.up)
        return self.orders[key]


def object_rows(objects: list[FusedObject]) -> list[list[str]]:
    """The CSV rows (``COLUMNS``) of one scene's fused objects, numbered in order."""
    rows = []
    for k, ob in enumerate(objects):
        T = ob.T_world_from_cad
        frames = ";".join(m.frame for m in ob.members)
        fit = "" if ob.fit_score is None or not math.isfinite(ob.fit_score) else repr(float(ob.fit_score))
        rows.append([ob.scene, str(k), ob.catid, ob.model_id] + [repr(float(x)) for x in (*T.t, *quat_from_matrix(T.R),
                                                                                       *T.s)]
                    + [repr(float(ob.object_score)), fit, str(len(ob.members)), frames, f"{ob.support:.4f}",
                       "1" if ob.confident else "0", ob.kind, ";".join(f"{a:.4f}" for a in ob.depth_scales), "ok"])
    return rows


def fuse_predictions(predictions: str | Path, root: str | Path, out: str | Path, *, config: FusionConfig | None = None,
                     cad_root: str | Path | None = None, restart: bool = False, progress: bool = True) -> dict[str, Any]:
    """Fuse the predictions CSV of the dataset ``root`` into the objects CSV ``out`` (module docstring);
    ``cad_root``: the ShapeNet-layout CAD folder the symmetries are read from (default ROOT/cads).
    Returns counts: scenes, objects, members fused, members skipped for a non-finite pose, rows
    without a pose."""
    from tqdm import tqdm

    c = config or FusionConfig()
    root, out, predictions = Path(root), Path(out), Path(predictions)
    if not (root / "Images").is_dir():
        raise InputError(f"--data: {root} has no Images/ folder (not a ScanNet25k-layout dataset)")
    members, no_pose = read_members(predictions)
    scenes = by_scene(members)
    cads = Path(cad_root) if cad_root is not None else root / "cads"
    settings = {"row_format": ROW_FORMAT, "columns": list(COLUMNS), "predictions_sha256": file_sha256(predictions),
                "data": str(root.resolve()), "cads": str(cads.resolve()), "config_hash": c.config_hash()}
    symmetry = CadSymmetry(cads, c.up_cad)
    n_objects = n_fused = n_bad_pose = 0
    with RunFolder(out.with_name(out.name + ".parts"), settings, restart=restart, what=f"--out {out}") as run:
        if restart:
            out.unlink(missing_ok=True)
        merged: list[list[str]] = []
        for scene, group in tqdm(scenes.items(), desc="fuse", unit="scene", disable=not progress):
            name = f"{scene}.csv"
            rows, _ = run.read_part(name, len(group), len(COLUMNS))
            if rows is None:
                centres = {f: camera_centre(root, scene, f) for f in sorted({m.frame for m in group})}
                kept: list[Member] = [m for m in group if centres[m.frame] is not None]
                skipped = len(group) - len(kept)
                if skipped:
                    print(f"fuse: scene {scene}: {skipped} detections of frames without a finite camera pose "
                          f"left out", file=sys.stderr)
                objects = fuse_scene(kept, np.array([centres[m.frame] for m in kept]).reshape(-1, 3), c, symmetry)
                rows = object_rows(objects)
                write_part(run.path / name, rows, len(group))
            n_objects += len(rows)
            n_fused += sum(int(r[COLUMNS.index("n_frames")]) for r in rows)
            n_bad_pose += len(group) - sum(int(r[COLUMNS.index("n_frames")]) for r in rows)
            merged += rows
        write_csv_atomic(out, merged, header=COLUMNS)
    return {"scenes": len(scenes), "objects": n_objects, "members": n_fused, "skipped_bad_pose": n_bad_pose,
            "rows_without_pose": no_pose, "csv": str(out)}
