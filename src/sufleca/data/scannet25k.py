"""The ScanNet25k frame layout (ROCA's frame selection, as the SUFLECA evaluation reads it).

Read and written here (``docs/datasets.md`` says it field by field)::

    ROOT/full_annotations.json            Scan2CAD annotations (eval.scan2cad reads them)
    ROOT/Dataset/roca_per_frame.json      {"<scene>/color/<frame>.jpg": [detection, ...]}
    ROOT/Dataset/scan2cad_val_scenes.json {"<scene>": [...]} (only the keys are read)
    ROOT/Images/<scene>/intrinsics_color.txt     3x3 or 4x4, its top-left 3x3 K (no skew; Camera.from_K)
    ROOT/Images/<scene>/color/<frame>.jpg
    ROOT/Images/<scene>/{true_depth,finetuned_depth}/<frame>.png   16-bit, millimetres, 0 = invalid
    ROOT/Images/<scene>/pose/<frame>.txt         4x4 camera-to-world
    ROOT/Images/<scene>/roca_sam_masks/<frame>.png  label image: 1-based detection index, 0 = none
    CADS/<catid>/<model_id>/models/model_normalized.obj  (ShapeNet layout; ROOT/cads by default)

A detection is ``{"scene_cad_id": [catid, model_id], "score": float, "det_score": float, ...}``
(``det_score`` defaults to 1, ``score`` to 0; a detection without ``scene_cad_id`` is skipped).
As the authors' evaluation does: only the scenes listed in ``scan2cad_val_scenes.json`` are read
when that file exists (``val_scenes=False`` reads all); a frame without a mask file or with a
non-finite pose is not aligned (``SkippedFrame``: its detections get that status). Facts from the
public repositories snt-arg/SUFLECA (evaluation/eval_sv.py) and cangumeli/ROCA.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ..errors import InputError
from ..io import read_json
from ..types import Camera, Transform9D
from .dataset import CATID_TO_CLASS, CLASS_TO_CATID

DEPTH_FOLDERS = {"true": "true_depth", "finetuned": "finetuned_depth"}


class SkippedFrame(Exception):
    """A frame the authors' evaluation skips (no mask file, a non-finite pose): ``status`` is what
    its detections' rows say (``no_mask_file``, ``bad_pose``), ``message`` names the file."""

    def __init__(self, status: str, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclasses.dataclass(frozen=True)
class Detection:
    """One detection of a frame: its 1-based ``index`` (the value of its pixels in the frame's mask
    image), the retrieved CAD (ShapeNet ``catid``, ``model_id``) and its scores."""

    index: int
    catid: str
    model_id: str
    score: float = 0.0
    det_score: float = 1.0

    @property
    def category(self) -> str:
        return CATID_TO_CLASS.get(self.catid, self.catid)

    @property
    def object_score(self) -> float:
        """The ranking score the authors use: ``det_score * score``."""
        return float(self.det_score) * float(self.score)


@dataclasses.dataclass(frozen=True)
class FrameRef:
    """Where one frame's files are; ``load`` reads them."""

    scene: str
    frame: str
    detections: tuple[Detection, ...]


@dataclasses.dataclass(frozen=True)
class LoadedFrame:
    """A frame's arrays: image (H,W,3) uint8, depth (H,W) float32 metres, labels (H,W) int32 (the mask
    image), camera, and the rigid camera pose ``T_world_from_cam``."""

    image: np.ndarray
    depth: np.ndarray
    labels: np.ndarray
    camera: Camera
    T_world_from_cam: Transform9D


def cad_file(cad_root: Path, catid: str, model_id: str) -> Path:
    """The mesh of a CAD in a ShapeNet-layout folder: ``<cad_root>/<catid>/<model_id>/models/model_normalized.obj``."""
    return Path(cad_root) / catid / model_id / "models" / "model_normalized.obj"


def read_matrix(path: Path, what: str) -> np.ndarray:
    """A whitespace-separated matrix file (``np.loadtxt``) as float64, or InputError naming it."""
    if not path.is_file():
        raise InputError(f"{what}: file not found: {path}")
    try:
        return np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{what}: {path}: not a matrix of numbers ({str(exc).splitlines()[0]})") from None


class ScanNet25k:
    """A ScanNet25k-layout dataset at ``root``; ``depth`` picks ``true_depth`` or ``finetuned_depth``.

    ``frames`` lists every frame of ``Dataset/roca_per_frame.json`` in sorted order (scene, frame),
    with its detections; ``load`` reads one frame; ``cad_path`` gives a detection's mesh.
    """

    def __init__(self, root: str | Path, depth: str = "finetuned", cad_root: str | Path | None = None,
                 val_scenes: bool = True) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"--data: {self.root} is not a folder")
        if depth not in DEPTH_FOLDERS:
            raise InputError(f"--depth: {depth!r} is not one of {sorted(DEPTH_FOLDERS)}")
        self.depth_folder = DEPTH_FOLDERS[depth]
        self.cad_root = Path(cad_root) if cad_root is not None else self.root / "cads"
        per_frame_path = self.root / "Dataset" / "roca_per_frame.json"
        data = read_json(per_frame_path)
        if not isinstance(data, dict):
            raise InputError(f"{per_frame_path}: expected an object keyed by '<scene>/color/<frame>.jpg'")
        frames = []
        for key, dets in data.items():
            parts = str(key).split("/")
            if len(parts) != 3 or parts[1] != "color" or not parts[2].endswith(".jpg"):
                raise InputError(f"{per_frame_path}: key {key!r} is not '<scene>/color/<frame>.jpg'")
            if not isinstance(dets, list):
                raise InputError(f"{per_frame_path}: {key}: detections must be a list")
            frames.append(FrameRef(parts[0], parts[2][:-4], tuple(_detections(dets, f"{per_frame_path}: {key}"))))
        self.scene_list: Path | None = None
        listed = self.root / "Dataset" / "scan2cad_val_scenes.json"
        if val_scenes and listed.is_file():  # the authors keep only the frames of these scenes
            keep = read_json(listed)
            if not isinstance(keep, dict):
                raise InputError(f"{listed}: expected an object keyed by scene")
            frames = [f for f in frames if f.scene in keep]
            self.scene_list = listed
        self.frames: list[FrameRef] = sorted(frames, key=lambda f: (f.scene, f.frame))

    def scene_dir(self, scene: str) -> Path:
        return self.root / "Images" / scene

    def load(self, ref: FrameRef) -> LoadedFrame:
        """Read a frame's colour image, depth (millimetres -> metres), mask image, intrinsics and pose.
        Raises InputError naming the file on a missing or malformed one, ``SkippedFrame`` for a
        frame the authors skip (no mask file, a non-finite pose)."""
        d = self.scene_dir(ref.scene)
        image = _image(d / "color" / f"{ref.frame}.jpg", "RGB")
        H, W = image.shape[:2]
        depth_img = _open(d / self.depth_folder / f"{ref.frame}.png")
        if depth_img.mode in ("L", "P", "RGB", "RGBA", "1"):
            raise InputError(f"{d / self.depth_folder / f'{ref.frame}.png'}: 8-bit image, expected 16-bit millimetres")
        depth = np.asarray(depth_img, dtype=np.float32) / 1000.0
        mask_path = d / "roca_sam_masks" / f"{ref.frame}.png"
        if not mask_path.is_file():
            raise SkippedFrame("no_mask_file", f"{mask_path}: file not found (the frame is skipped)")
        labels = np.asarray(_open(mask_path), dtype=np.int32)
        for name, arr in (("depth", depth), ("mask", labels)):
            if arr.shape[:2] != (H, W):
                raise InputError(f"{d}: {name} of frame {ref.frame} is {arr.shape[1]}x{arr.shape[0]}, the image {W}x{H}")
        K = read_matrix(d / "intrinsics_color.txt", "intrinsics")
        if K.shape not in ((3, 3), (4, 4)):
            raise InputError(f"intrinsics: {d / 'intrinsics_color.txt'}: expected 3x3 or 4x4, got {K.shape}")
        camera = Camera.from_K(K[:3, :3], W, H, source=str(d / "intrinsics_color.txt"))
        pose_path = d / "pose" / f"{ref.frame}.txt"
        M = read_matrix(pose_path, "pose")
        if M.shape != (4, 4):
            raise InputError(f"pose: {pose_path}: expected a 4x4 camera-to-world matrix, got {M.shape}")
        if not np.all(np.isfinite(M)):  # ScanNet marks lost tracking so: the authors skip the frame
            raise SkippedFrame("bad_pose", f"pose: {pose_path}: not finite (the frame is skipped)")
        R = M[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise InputError(f"pose: {pose_path}: the rotation part is not a rotation")
        return LoadedFrame(image, np.where(np.isfinite(depth), depth, 0.0), labels, camera,
                           Transform9D(R, M[:3, 3], np.ones(3)))

    def cad_path(self, det: Detection) -> Path:
        return cad_file(self.cad_root, det.catid, det.model_id)


def _detections(dets: list, where: str) -> list[Detection]:
    out = []
    for i, d in enumerate(dets):
        if not isinstance(d, dict):
            raise InputError(f"{where}[{i}]: a detection must be an object")
        cad = d.get("scene_cad_id")
        if not cad:
            continue  # the authors skip detections without a retrieved CAD
        if not (isinstance(cad, list) and len(cad) == 2):
            raise InputError(f"{where}[{i}].scene_cad_id: expected [catid, model_id], got {cad!r}")
        try:
            score, det_score = float(d.get("score", 0.0)), float(d.get("det_score", 1.0))
        except (TypeError, ValueError):
            raise InputError(f"{where}[{i}]: score and det_score must be numbers") from None
        if not (math.isfinite(score) and math.isfinite(det_score)):
            raise InputError(f"{where}[{i}]: score and det_score must be finite")
        out.append(Detection(i + 1, str(cad[0]).zfill(8), str(cad[1]), score, det_score))
    return out


def _open(path: Path) -> Image.Image:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    try:
        img = Image.open(path)
        img.load()
    except OSError as exc:
        raise InputError(f"{path}: cannot read image ({exc})") from None
    return img


def _image(path: Path, mode: str) -> np.ndarray:
    return np.asarray(_open(path).convert(mode), dtype=np.uint8)


# ---------------------------------------------------------------------------------------------- writer
def scene_name(scene_id: str) -> str:
    """Our scene id -> a ScanNet-style scene name (``scene0012_00``)."""
    digits = "".join(c for c in str(scene_id) if c.isdigit()) or "0"
    return f"scene{int(digits):04d}_00"


def export_scannet25k(dataset: Any, out: str | Path, progress: bool = True) -> dict[str, Any]:
    """Write a ``data.dataset.FrameDataset`` (our synthetic frames) in the ScanNet25k layout.

    Per frame: the colour image (JPEG, quality 95), the clean depth as ``true_depth`` and the input
    (degraded) depth as ``finetuned_depth`` (16-bit millimetres), the camera pose, and the input
    instance map relabelled to the 1-based detection index; one detection per annotated object with
    ``scene_cad_id = [catid, mesh id]``, ``score`` = its visible fraction, ``det_score`` 1. Per scene:
    Scan2CAD annotations (identity scan transform; each object's world pose as t, q, s and its
    symmetry tag), and every CAD once in the ShapeNet layout under ``out/cads``. Returns counts.
    """
    from tqdm import tqdm

    from ..geometry.transforms import compose, quat_from_matrix
    from ..render.mesh import save_mesh

    root = Path(out)
    if root.exists() and any(root.iterdir()):
        raise InputError(f"--out: {root} exists and is not empty")
    per_frame: dict[str, list[dict[str, Any]]] = {}
    scenes: dict[str, dict[str, Any]] = {}
    written_cads: set[tuple[str, str]] = set()
    view_of_scene: dict[str, int] = {}
    for frame in tqdm(dataset, total=len(dataset), desc="export scannet25k", unit="frame", disable=not progress):
        scene = scene_name(frame.scene_id)
        k = view_of_scene.get(scene, 0)
        view_of_scene[scene] = k + 1
        name = f"{100 * k:06d}"
        d = root / "Images" / scene
        for sub in ("color", "true_depth", "finetuned_depth", "pose", "roca_sam_masks"):
            (d / sub).mkdir(parents=True, exist_ok=True)
        c = frame.camera
        if not (d / "intrinsics_color.txt").exists():
            np.savetxt(d / "intrinsics_color.txt", np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]]), fmt="%.10g")
        Image.fromarray(frame.rgb).save(d / "color" / f"{name}.jpg", quality=95)
        for sub, depth in (("true_depth", frame.depth_gt), ("finetuned_depth", frame.depth)):
            mm = np.clip(np.round(np.asarray(depth, dtype=np.float64) * 1000.0), 0, 65535).astype(np.uint16)
            Image.fromarray(mm).save(d / sub / f"{name}.png")
        np.savetxt(d / "pose" / f"{name}.txt", frame.T_world_from_cam.matrix(), fmt="%.10g")
        labels = np.zeros(frame.masks.shape, np.uint8)
        dets = []
        entry = scenes.setdefault(scene, {"id_scan": scene, "trs": {"translation": [0.0, 0.0, 0.0],
                                                                    "rotation": [1.0, 0.0, 0.0, 0.0],
                                                                    "scale": [1.0, 1.0, 1.0]},
                                          "aligned_models": [], "_seen": set()})
        for o in frame.objects:
            catid = CLASS_TO_CATID[o.category]
            labels[frame.masks == o.instance_id] = len(dets) + 1
            dets.append({"scene_cad_id": [catid, o.mesh_id], "score": round(float(o.visible_fraction), 6),
                         "det_score": 1.0, "category": o.category})
            if (catid, o.mesh_id) not in written_cads:
                cad_dir = root / "cads" / catid / o.mesh_id / "models"
                cad_dir.mkdir(parents=True, exist_ok=True)
                save_mesh(dataset.load_mesh(o.mesh_file), cad_dir / "model_normalized.obj")
                written_cads.add((catid, o.mesh_id))
            if o.instance_id not in entry["_seen"]:
                entry["_seen"].add(o.instance_id)
                T = compose(frame.T_world_from_cam, o.T_cam_from_cad)
                entry["aligned_models"].append({
                    "catid_cad": catid, "id_cad": o.mesh_id, "sym": o.symmetry,
                    "trs": {"translation": T.t.tolist(), "rotation": quat_from_matrix(T.R).tolist(),
                            "scale": T.s.tolist()}})
        Image.fromarray(labels).save(d / "roca_sam_masks" / f"{name}.png")
        per_frame[f"{scene}/color/{name}.jpg"] = dets
    (root / "Dataset").mkdir(parents=True, exist_ok=True)
    (root / "Dataset" / "roca_per_frame.json").write_text(json.dumps(per_frame, indent=1))
    (root / "Dataset" / "scan2cad_val_scenes.json").write_text(json.dumps({s: [] for s in sorted(scenes)}))
    annotations = [{k: v for k, v in e.items() if k != "_seen"} for e in scenes.values()]
    (root / "full_annotations.json").write_text(json.dumps(annotations, indent=1))
    return {"frames": len(per_frame), "scenes": len(scenes), "detections": sum(map(len, per_frame.values())),
            "cads": len(written_cads)}
