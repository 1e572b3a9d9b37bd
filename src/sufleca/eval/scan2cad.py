"""Readers for Scan2CAD annotations and for predictions to evaluate (docs/conventions.md, Error metrics).

**Annotations** (``full_annotations.json``): a list of scans, each
``{"id_scan", "trs": {"translation": [3], "rotation": [qw,qx,qy,qz], "scale": [3]},
"aligned_models": [{"catid_cad", "id_cad", "trs": {...}, "sym", "center": [3], "bbox": [3]}, ...]}``.
The GT pose of a model in the scan frame is ``T_scan_from_cad = inv(M_scan) · M_cad`` with
``M = T(t)·R(q)·S(s)``, under one of two centre conventions:

- ``"none"`` (ROCA, Vid2CAD, ScanNet25k): as above;
- ``"scan2cad"`` (Scan2CAD's ``EvaluateBenchmark.py``): ``inv(M_scan) · M_cad · T(−center)``, i.e.
  the CAD frame is shifted by its ``center`` offset first.

The 4x4 product is decomposed as Scan2CAD's ``decompose_mat4`` does (per-axis scales = column norms),
then the rotation part is projected on SO(3) (it is exactly a rotation whenever ``M_scan``'s scale is
isotropic). ShapeNet synset ids map to the nine Scan2CAD classes; other ids keep their id as class.

**Benchmark CSV of predictions** (one row per alignment in the scan frame, a header row first):
``scanId`` (or ``id_scan``), ``objectCategory`` (a ShapeNet synset id, leading zeros optional, or a
class name), ``alignedModelId``, ``tx, ty, tz, qw, qx, qy, qz, sx, sy, sz``; optional
``detectionScore`` (or ``object_score``, ROCA's name, or ``score``), ``fitScore`` (or ``fit_score``;
empty = undefined), ``sym`` (the predicted CAD's symmetry tag, default ``__SYM_NONE``) and ``status``
(``sufleca predict``'s: rows whose status is not ``ok`` carry no pose and are skipped).

**Per-frame predictions** (JSON lines, one object per line, for the scene-level protocol)::

    {"scene_id": "scene0011_00", "frame_id": "000120", "category": "chair",
     "T_cam_from_cad": {"t": [x, y, z], "q": [qw, qx, qy, qz], "s": [sx, sy, sz]},
     "T_world_from_cam": {"t": [...], "q": [...]},
     "detection_score": 0.93, "fit_score": 41.2, "symmetry": "__SYM_NONE", "cad_id": "..."}

A pose is ``{"t", "q", "s"}`` (``s`` optional, default ones), or ``{"t", "R": 3x3, "s"}``, or
``{"matrix": 4x4}``; ``T_world_from_cam`` must be rigid (unit scale). ``detection_score`` defaults
to 1, ``fit_score`` to null, ``symmetry`` to ``__SYM_NONE``, ``cad_id`` to "". ``category`` takes
the same forms as the CSV's ``objectCategory``.

Every malformed record raises ``InputError`` naming the file and the line (CSV) or the JSON path.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..data.dataset import CATID_TO_CLASS, CLASS_TO_CATID
from ..errors import InputError
from ..geometry.transforms import matrix_from_quat, quat_from_matrix
from ..types import Transform9D
from .errors import SYM_NONE, SYMMETRIES
from .protocol import FramePrediction, GTInstance, Prediction

#: ShapeNet synset id -> Scan2CAD benchmark class.
CLASS_ALIASES = {"trashbin": "bin", "trash bin": "bin", "trash_bin": "bin", "bookcase": "bookshelf"}
CENTER_CONVENTIONS = ("none", "scan2cad")


def category_name(value: str) -> str:
    """A ShapeNet synset id (leading zeros optional) or a class name -> the class name.

    Ids of the nine Scan2CAD classes and known aliases ("trashbin") map to the class; any other id
    becomes its 8-digit form, any other name its lower-case form.
    """
    v = str(value).strip()
    if v.isdigit():
        v = v.zfill(8)
        return CATID_TO_CLASS.get(v, v)
    v = v.lower()
    return CLASS_ALIASES.get(v, v)


# ---------------------------------------------------------------------------------------------- helpers
def _numbers(value: Any, n: int, where: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise InputError(f"{where}: expected a list of {n} numbers, got {_short(value)}")
    out = []
    for x in value:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise InputError(f"{where}: expected {n} finite numbers, got {_short(value)}")
        out.append(float(x))
    return np.asarray(out, dtype=np.float64)


def _short(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _rotation(q: np.ndarray, where: str) -> np.ndarray:
    if np.linalg.norm(q) < 1e-8:
        raise InputError(f"{where}: quaternion has zero norm")
    return matrix_from_quat(q)


def _scale(s: np.ndarray, where: str) -> np.ndarray:
    if np.any(s <= 0):
        raise InputError(f"{where}: scales must be > 0, got {s.tolist()}")
    return s


def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """4x4 ``M = T(t)·R(q)·S(s)`` for a quaternion q = (w, x, y, z)."""
    M = np.eye(4)
    M[:3, :3] = matrix_from_quat(q) * np.asarray(s, dtype=np.float64)[None, :]
    M[:3, 3] = t
    return M


def decompose_trs(M: np.ndarray) -> Transform9D:
    """4x4 ``[A | t]`` -> ``Transform9D`` with ``s_k = ‖A[:, k]‖`` and R the rotation nearest to
    ``A diag(1/s)`` (SVD projection on SO(3); exact when A is a rotation times a diagonal)."""
    M = np.asarray(M, dtype=np.float64)
    A = M[:3, :3]
    s = np.linalg.norm(A, axis=0)
    U, _, Vt = np.linalg.svd(A / s)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return Transform9D(U @ D @ Vt, M[:3, 3].copy(), s)


# ---------------------------------------------------------------------------------------------- annotations
def _trs(obj: Any, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected an object with translation, rotation, scale")
    for key in ("translation", "rotation", "scale"):
        if key not in obj:
            raise InputError(f"{where}.{key}: missing")
    t = _numbers(obj["translation"], 3, f"{where}.translation")
    q = _numbers(obj["rotation"], 4, f"{where}.rotation")
    s = _numbers(obj["scale"], 3, f"{where}.scale")
    _rotation(q, f"{where}.rotation")
    _scale(s, f"{where}.scale")
    return t, q, s


def parse_annotations(data: Any, center: str = "none", source: str = "annotations") -> list[GTInstance]:
    """GT instances (scan frame) of parsed ``full_annotations.json`` content; see the module doc.

    ``instance_id`` is ``"<id_scan>/<index in aligned_models>"``, ``cad_id`` the ``id_cad``.
    """
    if center not in CENTER_CONVENTIONS:
        raise InputError(f"center: {center!r} is not one of {CENTER_CONVENTIONS}")
    if not isinstance(data, list):
        raise InputError(f"{source}: $: expected a list of scans")
    out: list[GTInstance] = []
    seen: set[str] = set()
    for i, scan in enumerate(data):
        w = f"{source}: $[{i}]"
        if not isinstance(scan, dict):
            raise InputError(f"{w}: expected an object")
        scan_id = scan.get("id_scan")
        if not isinstance(scan_id, str) or not scan_id:
            raise InputError(f"{w}.id_scan: expected a non-empty string, got {_short(scan_id)}")
        if scan_id in seen:
            raise InputError(f"{w}.id_scan: scan {scan_id!r} appears twice")
        seen.add(scan_id)
        if "trs" not in scan:
            raise InputError(f"{w}.trs: missing")
        M_scan = trs_matrix(*_trs(scan["trs"], f"{w}.trs"))
        scan_from_world = np.linalg.inv(M_scan)
        models = scan.get("aligned_models")
        if not isinstance(models, list):
            raise InputError(f"{w}.aligned_models: expected a list")
        for j, m in enumerate(models):
            wm = f"{w}.aligned_models[{j}]"
            if not isinstance(m, dict):
                raise InputError(f"{wm}: expected an object")
            for key in ("catid_cad", "id_cad", "trs", "sym"):
                if key not in m:
                    raise InputError(f"{wm}.{key}: missing")
            if not isinstance(m["catid_cad"], str) or not m["catid_cad"].strip():
                raise InputError(f"{wm}.catid_cad: expected a string, got {_short(m['catid_cad'])}")
            if not isinstance(m["id_cad"], str):
                raise InputError(f"{wm}.id_cad: expected a string, got {_short(m['id_cad'])}")
            if m["sym"] not in SYMMETRIES:
                raise InputError(f"{wm}.sym: {_short(m['sym'])} is not one of {sorted(SYMMETRIES)}")
            M_cad = trs_matrix(*_trs(m["trs"], f"{wm}.trs"))
            if "center" in m or center == "scan2cad":
                if "center" not in m:
                    raise InputError(f"{wm}.center: missing (needed by the 'scan2cad' centre convention)")
                c = _numbers(m["center"], 3, f"{wm}.center")
                if center == "scan2cad":
                    C = np.eye(4)
                    C[:3, 3] = -c
                    M_cad = M_cad @ C
            if "bbox" in m:
                _numbers(m["bbox"], 3, f"{wm}.bbox")
            T = decompose_trs(scan_from_world @ M_cad)
            out.append(GTInstance(scan_id, category_name(m["catid_cad"]), T, m["sym"],
                                  instance_id=f"{scan_id}/{j}", cad_id=m["id_cad"]))
    return out


def read_annotations(path: str | Path, center: str = "none") -> list[GTInstance]:
    """GT instances of a Scan2CAD ``full_annotations.json`` (see the module doc)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    return parse_annotations(data, center, source=str(p))


# ---------------------------------------------------------------------------------------------- CSV
_CSV_ALIASES = {
    "scanId": ("scanId", "id_scan"),
    "objectCategory": ("objectCategory",),
    "alignedModelId": ("alignedModelId",),
    "detectionScore": ("detectionScore", "object_score", "score"),
    "fitScore": ("fitScore", "fit_score"),
    "sym": ("sym",),
}
POSE_COLUMNS = ("tx", "ty", "tz", "qw", "qx", "qy", "qz", "sx", "sy", "sz")
CSV_COLUMNS = ("scanId", "objectCategory", "alignedModelId") + POSE_COLUMNS + ("detectionScore", "fitScore", "sym")


def _csv_float(row: dict[str, str], col: str, where: str, allow_empty: bool = False) -> float | None:
    raw = (row.get(col) or "").strip()
    if raw == "" and allow_empty:
        return None
    try:
        v = float(raw)
    except ValueError:
        raise InputError(f"{where}: {col}={raw!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{where}: {col}={raw!r} is not finite")
    return v


def read_predictions_csv(path: str | Path) -> list[Prediction]:
    """Predictions (scan frame) of a benchmark CSV (see the module doc), in file order."""
    p = Path(path)
    try:
        fh = p.open(newline="")
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    with fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames
        if not header:
            raise InputError(f"{p}: empty file (expected a header row)")
        header = [h.strip() for h in header]
        reader.fieldnames = header
        cols: dict[str, str | None] = {}
        for key, names in _CSV_ALIASES.items():
            cols[key] = next((n for n in names if n in header), None)
        missing = [k for k in ("scanId", "objectCategory", "alignedModelId") if cols[k] is None]
        missing += [c for c in POSE_COLUMNS if c not in header]
        if missing:
            raise InputError(f"{p} line 1: missing column(s) {', '.join(missing)} in the header")
        out: list[Prediction] = []
        for row in reader:
            where = f"{p} line {reader.line_num}"
            if None in row:
                raise InputError(f"{where}: more fields than header columns")
            if any(v is None for v in row.values()):
                raise InputError(f"{where}: fewer fields than header columns")
            scan = (row[cols["scanId"]] or "").strip()
            cat = (row[cols["objectCategory"]] or "").strip()
            if not scan:
                raise InputError(f"{where}: {cols['scanId']} is empty")
            if not cat:
                raise InputError(f"{where}: {cols['objectCategory']} is empty")
            if (row.get("status") or "ok").strip() != "ok":
                continue  # a detection `sufleca predict` could not align: no pose to score
            vals = np.array([_csv_float(row, c, where) for c in POSE_COLUMNS])
            t, q, s = vals[0:3], vals[3:7], vals[7:10]
            R = _rotation(q, f"{where}: (qw, qx, qy, qz)")
            _scale(s, f"{where}: (sx, sy, sz)")
            det = 1.0 if cols["detectionScore"] is None else _csv_float(row, cols["detectionScore"], where)
            fit = None if cols["fitScore"] is None else _csv_float(row, cols["fitScore"], where, allow_empty=True)
            sym = SYM_NONE
            if cols["sym"] is not None and (row[cols["sym"]] or "").strip():
                sym = row[cols["sym"]].strip()
                if sym not in SYMMETRIES:
                    raise InputError(f"{where}: sym={sym!r} is not one of {sorted(SYMMETRIES)}")
            out.append(Prediction(scan, category_name(cat), Transform9D(R, t, s), float(det), fit, sym,
                                  cad_id=(row[cols["alignedModelId"]] or "").strip(), source=where))
    return out


def write_predictions_csv(path: str | Path, predictions: Iterable[Prediction]) -> Path:
    """Write predictions (scan frame) as a benchmark CSV that :func:`read_predictions_csv` reads.

    ``objectCategory`` is the ShapeNet synset id for the nine classes, else the class name.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for pr in predictions:
            T = pr.T_world_from_cad
            q = quat_from_matrix(T.R)
            w.writerow([pr.scene_id, CLASS_TO_CATID.get(pr.category, pr.category), pr.cad_id,
                        *map(repr, T.t.tolist()), *map(repr, q.tolist()), *map(repr, T.s.tolist()),
                        repr(float(pr.detection_score)), "" if pr.fit_score is None else repr(float(pr.fit_score)),
                        pr.symmetry])
    return p


# ---------------------------------------------------------------------------------------------- JSON lines
def pose_from_json(obj: Any, where: str, rigid: bool = False) -> Transform9D:
    """A pose object ``{"t","q"[,"s"]}``, ``{"t","R"[,"s"]}`` or ``{"matrix"}`` -> Transform9D."""
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected a pose object with t and q (or R, or matrix)")
    if "matrix" in obj:
        M = obj["matrix"]
        if not isinstance(M, list) or len(M) != 4:
            raise InputError(f"{where}.matrix: expected 4 rows of 4 numbers")
        M = np.stack([_numbers(r, 4, f"{where}.matrix[{i}]") for i, r in enumerate(M)])
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-9):
            raise InputError(f"{where}.matrix: last row must be [0, 0, 0, 1]")
        A = M[:3, :3]
        s = np.linalg.norm(A, axis=0)
        R = A / np.where(s > 0, s, 1.0)
        if np.any(s <= 1e-12) or not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise InputError(f"{where}.matrix: linear part is not a rotation times a positive diagonal scale")
        T = Transform9D(R, M[:3, 3], s)
    else:
        if "t" not in obj:
            raise InputError(f"{where}.t: missing")
        t = _numbers(obj["t"], 3, f"{where}.t")
        if "q" in obj:
            R = _rotation(_numbers(obj["q"], 4, f"{where}.q"), f"{where}.q")
        elif "R" in obj:
            rows = obj["R"]
            if not isinstance(rows, list) or len(rows) != 3:
                raise InputError(f"{where}.R: expected 3 rows of 3 numbers")
            R = np.stack([_numbers(r, 3, f"{where}.R[{i}]") for i, r in enumerate(rows)])
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
                raise InputError(f"{where}.R: not a rotation matrix")
        else:
            raise InputError(f"{where}: expected a rotation as q (qw, qx, qy, qz) or R (3x3)")
        s = _scale(_numbers(obj["s"], 3, f"{where}.s"), f"{where}.s") if "s" in obj else np.ones(3)
        T = Transform9D(R, t, s)
    if rigid and not np.allclose(T.s, 1.0, atol=1e-5):
        raise InputError(f"{where}: a camera pose must be rigid (unit scale), got s={T.s.tolist()}")
    return T


def pose_to_json(T: Transform9D) -> dict[str, list[float]]:
    """``{"t", "q" (w,x,y,z), "s"}`` of a pose."""
    return {"t": T.t.tolist(), "q": quat_from_matrix(T.R).tolist(), "s": T.s.tolist()}


def frame_prediction_from_json(obj: Any, where: str) -> FramePrediction:
    """One per-frame prediction object (see the module doc) -> FramePrediction."""
    if not isinstance(obj, dict):
        raise InputError(f"{where}: expected an object")
    for key in ("scene_id", "frame_id", "category", "T_cam_from_cad", "T_world_from_cam"):
        if key not in obj:
            raise InputError(f"{where}.{key}: missing")
    for key in ("scene_id", "frame_id", "category"):
        v = obj[key]
        if isinstance(v, bool) or not isinstance(v, (str, int)) or str(v) == "":
            raise InputError(f"{where}.{key}: expected a non-empty string, got {_short(v)}")
    det = obj.get("detection_score", 1.0)
    if isinstance(det, bool) or not isinstance(det, (int, float)) or not math.isfinite(det):
        raise InputError(f"{where}.detection_score: expected a finite number, got {_short(det)}")
    fit = obj.get("fit_score")
    if fit is not None and (isinstance(fit, bool) or not isinstance(fit, (int, float)) or math.isnan(fit)):
        raise InputError(f"{where}.fit_score: expected a number or null, got {_short(fit)}")
    sym = obj.get("symmetry", SYM_NONE)
    if sym not in SYMMETRIES:
        raise InputError(f"{where}.symmetry: {_short(sym)} is not one of {sorted(SYMMETRIES)}")
    cad_id = obj.get("cad_id", "")
    if not isinstance(cad_id, str):
        raise InputError(f"{where}.cad_id: expected a string, got {_short(cad_id)}")
    return FramePrediction(
        str(obj["scene_id"]), str(obj["frame_id"]), category_name(str(obj["category"])),
        pose_from_json(obj["T_cam_from_cad"], f"{where}.T_cam_from_cad"),
        pose_from_json(obj["T_world_from_cam"], f"{where}.T_world_from_cam", rigid=True),
        float(det), None if fit is None else float(fit), sym, cad_id)


def frame_prediction_to_json(fp: FramePrediction) -> dict[str, Any]:
    return {"scene_id": fp.scene_id, "frame_id": fp.frame_id, "category": fp.category,
            "T_cam_from_cad": pose_to_json(fp.T_cam_from_cad),
            "T_world_from_cam": pose_to_json(fp.T_world_from_cam),
            "detection_score": float(fp.detection_score),
            "fit_score": None if fp.fit_score is None else float(fp.fit_score),
            "symmetry": fp.symmetry, "cad_id": fp.cad_id}


def read_frame_predictions(path: str | Path) -> list[FramePrediction]:
    """Per-frame predictions of a JSON-lines file (blank lines skipped)."""
    p = Path(path)
    try:
        lines = p.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    out = []
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(f"{p} line {n}: not valid JSON ({exc.msg})") from None
        out.append(frame_prediction_from_json(obj, f"{p} line {n}: $"))
    return out


def write_frame_predictions(path: str | Path, predictions: Sequence[FramePrediction]) -> Path:
    """Write per-frame predictions as JSON lines that :func:`read_frame_predictions` reads."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open("w") as fh:
        for fp in predictions:
            fh.write(json.dumps(frame_prediction_to_json(fp)) + "\n")
    return p
