"""The on-disk frame dataset (``sufleca data make`` writes it, :class:`FrameDataset` reads it).

Layout of a dataset folder ``DIR``::

    DIR/dataset.json                 header: format, format_version, generator_version, split, seed,
                                     degrade, inexact_cad, image_size, counts, frame_ids (ordered)
    DIR/meshes/<mesh_id>.ply         a CAD model with vertex colours (``.glb`` when it is textured)
    DIR/frames/<frame_id>/rgb.png    (H,W,3) uint8 RGB image
    DIR/frames/<frame_id>/frame.npz  compressed arrays, written with fixed zip timestamps so that the
                                     same content gives the same bytes:
                                       depth_gt_mm_dx  the clean rendered depth (H,W)
                                       depth_mm_dx     the INPUT depth (H,W) (degraded when the
                                                       split is); absent when equal to depth_gt
                                       masks        (H,W) uint8 or int32 input instance map
                                                    (degraded masks when the split is), 0 = none
                                       instance_gt  (H,W) uint8 or int32 true visible instance map
                                       noc_f16_dx   (3,H,W) NOC of the GT CAD surface (docs/method.md, Feature model) as
                                                    float16, NaN where unannotated or rejected
                                     ``*_mm_dx``: depth in millimetres as uint16 (0 = invalid; like
                                     ScanNet's depth PNGs: values are multiples of 1 mm, beyond
                                     65.535 m invalid), ``*_dx``: each row stored as the differences
                                     of its uint16 values (modulo 2^16; ``noc`` by the bit patterns of
                                     its float16 values), which deflate compresses well; decoding
                                     (a cumulative sum modulo 2^16) is exact.
    DIR/frames/<frame_id>/meta.json  frame_id, scene_id, camera (fx, fy, cx, cy, width, height),
                                     T_world_from_cam ({R, t, s}), objects: one entry per annotated
                                     instance with the fields of :class:`ObjectAnnotation`

Frames: camera frame OpenCV (x right, y down, z forward); world frame +Y up with the floor at
``y = 0`` for the synthetic scenes; CAD frame as in the mesh file (+Y up for procedural furniture and
glTF assets). ``T_cam_from_cad`` maps CAD points to the camera: ``X_cam = R diag(s) X_cad + t``.
Instance ids are the values of the instance maps (0 = no instance); they are stable across the
frames of one scene. ``mesh_file`` is the CAD handed to an aligner; ``gt_mesh_file`` is the mesh that
was rendered. They differ only for instances given an inexact CAD (``--inexact-cad``); the pose
``T_cam_from_cad`` is always that of the GT mesh.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import threading
import zipfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from ..errors import InputError
from ..io import read_json, write_bytes_atomic
from ..render.mesh import Mesh
from ..types import Camera, Observation, Transform9D

FORMAT = "sufleca-frames"
FORMAT_VERSION = 1

CATEGORIES = ("bathtub", "bed", "bin", "bookshelf", "cabinet", "chair", "display", "sofa", "table")
SYMMETRIES = ("__SYM_NONE", "__SYM_ROTATE_UP_2", "__SYM_ROTATE_UP_4", "__SYM_ROTATE_UP_INF")
# ShapeNet synset ids of the nine Scan2CAD benchmark classes
CATID_TO_CLASS = {"02808440": "bathtub", "02818832": "bed", "02747177": "bin", "02871439": "bookshelf",
                  "02933112": "cabinet", "03001627": "chair", "03211117": "display", "04256520": "sofa",
                  "04379243": "table"}
CLASS_TO_CATID = {v: k for k, v in CATID_TO_CLASS.items()}

_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def _transform_from_dict(d: Mapping[str, Any], where: str) -> Transform9D:
    try:
        return Transform9D(np.asarray(d["R"], float), np.asarray(d["t"], float), np.asarray(d["s"], float))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"{where}: invalid transform ({exc})") from None


@dataclasses.dataclass(frozen=True)
class ObjectAnnotation:
    """One annotated instance of a frame.

    instance_id: its value in ``Frame.instance_gt`` / ``Frame.masks``; category: one of
    ``CATEGORIES``; symmetry: one of ``SYMMETRIES`` (of the GT CAD, about its up axis);
    T_cam_from_cad: GT 9D pose of the GT mesh; mesh_file: the CAD to give the aligner, relative to
    the dataset root; gt_mesh_file: the mesh rendered into the frame; mesh_id: id of the GT mesh;
    visible_fraction: visible pixels / pixels of the object rendered alone in the same image (1 =
    unoccluded; truncation at the image border is not counted as occlusion).
    """

    instance_id: int
    category: str
    symmetry: str
    T_cam_from_cad: Transform9D
    mesh_file: str
    gt_mesh_file: str
    mesh_id: str
    visible_fraction: float

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise InputError(f"object {self.instance_id}: category {self.category!r} not in {CATEGORIES}")
        if self.symmetry not in SYMMETRIES:
            raise InputError(f"object {self.instance_id}: symmetry {self.symmetry!r} not in {SYMMETRIES}")
        if int(self.instance_id) < 1:
            raise InputError(f"object: instance_id must be >= 1, got {self.instance_id}")
        object.__setattr__(self, "instance_id", int(self.instance_id))
        object.__setattr__(self, "visible_fraction", float(self.visible_fraction))

    @property
    def inexact_cad(self) -> bool:
        """True when the aligner's CAD is not the rendered one."""
        return self.mesh_file != self.gt_mesh_file

    def to_dict(self) -> dict[str, Any]:
        return {
            "instance_id": self.instance_id,
            "category": self.category,
            "symmetry": self.symmetry,
            "T_cam_from_cad": self.T_cam_from_cad.to_dict(),
            "mesh_file": self.mesh_file,
            "gt_mesh_file": self.gt_mesh_file,
            "mesh_id": self.mesh_id,
            "visible_fraction": self.visible_fraction,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "object") -> ObjectAnnotation:
        try:
            return cls(
                instance_id=int(d["instance_id"]),
                category=str(d["category"]),
                symmetry=str(d["symmetry"]),
                T_cam_from_cad=_transform_from_dict(d["T_cam_from_cad"], f"{where}: T_cam_from_cad"),
                mesh_file=str(d["mesh_file"]),
                gt_mesh_file=str(d["gt_mesh_file"]),
                mesh_id=str(d["mesh_id"]),
                visible_fraction=float(d["visible_fraction"]),
            )
        except KeyError as exc:
            raise InputError(f"{where}: missing field {exc.args[0]!r}") from None


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame with its annotations.

    rgb (H,W,3) uint8; depth (H,W) float32 metres: the INPUT depth (degraded when the split is
    degraded), 0 = invalid; depth_gt (H,W) float32 clean depth; masks (H,W) int32 input instance map
    (degraded when the split is), 0 = none; instance_gt (H,W) int32 true visible instance map;
    noc (H,W,3) float32 NOC of the GT object surface (docs/method.md, Feature model), NaN where unannotated/rejected;
    camera: intrinsics; objects: annotated instances; T_world_from_cam: camera pose in the scene
    (rigid) for scene-level evaluation; scene_id: frames of one scene share it and its instance ids.
    """

    frame_id: str
    rgb: np.ndarray
    depth: np.ndarray
    depth_gt: np.ndarray
    masks: np.ndarray
    instance_gt: np.ndarray
    noc: np.ndarray
    camera: Camera
    objects: list[ObjectAnnotation]
    T_world_from_cam: Transform9D
    scene_id: str

    def __post_init__(self) -> None:
        H, W = self.camera.height, self.camera.width
        rgb = np.asarray(self.rgb)
        if rgb.shape != (H, W, 3) or rgb.dtype != np.uint8:
            raise InputError(f"frame {self.frame_id}: rgb must be ({H},{W},3) uint8, got {rgb.shape} {rgb.dtype}")
        checks = {"depth": ((H, W), np.float32), "depth_gt": ((H, W), np.float32), "masks": ((H, W), np.int32),
                  "instance_gt": ((H, W), np.int32), "noc": ((H, W, 3), np.float32)}
        for name, (shape, dtype) in checks.items():
            arr = np.asarray(getattr(self, name))
            if arr.shape != shape:
                raise InputError(f"frame {self.frame_id}: {name} shape {arr.shape} != {shape}")
            object.__setattr__(self, name, np.ascontiguousarray(arr, dtype=dtype))
        object.__setattr__(self, "objects", list(self.objects))

    @property
    def instance_ids(self) -> list[int]:
        return [o.instance_id for o in self.objects]

    def annotation(self, instance_id: int) -> ObjectAnnotation:
        for o in self.objects:
            if o.instance_id == instance_id:
                return o
        raise InputError(f"frame {self.frame_id}: no object with instance_id {instance_id}")

    def observation(self, instance_id: int) -> Observation:
        """The aligner's input for one instance: rgb, input depth, input mask, camera."""
        self.annotation(instance_id)
        return Observation(self.rgb, self.depth, self.masks == instance_id, self.camera)

    def meta(self) -> dict[str, Any]:
        """meta.json's content."""
        return {
            "frame_id": self.frame_id,
            "scene_id": self.scene_id,
            "camera": self.camera.to_dict(),
            "T_world_from_cam": self.T_world_from_cam.to_dict(),
            "objects": [o.to_dict() for o in self.objects],
        }


def _index_dtype(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.int32)
    if a.size and 0 <= a.min() and a.max() < 256:
        return a.astype(np.uint8)
    return a


def _row_delta(x: np.ndarray) -> np.ndarray:
    """uint16 array (..., W) -> its row differences modulo 2^16 (uint16)."""
    x = x.astype(np.int32)
    return (np.diff(x, axis=-1, prepend=0) & 0xFFFF).astype(np.uint16)


def _row_undelta(d: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_row_delta` (exact)."""
    return (np.cumsum(d.astype(np.uint32), axis=-1) & 0xFFFF).astype(np.uint16)


def encode_depth(depth: np.ndarray) -> np.ndarray:
    """(H,W) float metres -> the on-disk ``*_mm_dx`` array (uint16 millimetres, row differences)."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    mm = np.round(d * 1000.0)
    mm[(mm < 0) | (mm > 65535)] = 0
    return _row_delta(mm.astype(np.uint16))


def decode_depth(data: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_depth` -> (H,W) float32 metres (0 = invalid)."""
    return (_row_undelta(data).astype(np.float32) / np.float32(1000.0)).astype(np.float32)


def encode_noc(noc: np.ndarray) -> np.ndarray:
    """(H,W,3) float -> the on-disk ``noc_f16_dx`` array (3,H,W) of float16 bit patterns, row differences."""
    bits = np.ascontiguousarray(np.moveaxis(np.asarray(noc, dtype=np.float16), -1, 0)).view(np.uint16)
    return _row_delta(bits)


def decode_noc(data: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_noc` -> (H,W,3) float32 (NaN kept)."""
    return np.moveaxis(_row_undelta(data).view(np.float16), 0, -1).astype(np.float32)


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """A deflate-compressed ``.npz`` with fixed entry timestamps (same arrays -> same bytes)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            arr_buf = io.BytesIO()
            np.lib.format.write_array(arr_buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            zf.writestr(info, arr_buf.getvalue(), compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)
    return buf.getvalue()


def json_bytes(obj: Any) -> bytes:
    """Deterministic JSON (sorted keys, indent 1, trailing newline)."""
    return (json.dumps(obj, sort_keys=True, indent=1, allow_nan=False) + "\n").encode()


def write_frame(root: str | os.PathLike, frame: Frame) -> Path:
    """Write ``frame`` under ``root/frames/<frame_id>/`` (rgb.png, frame.npz, meta.json); returns the folder."""
    folder = Path(root) / "frames" / frame.frame_id
    folder.mkdir(parents=True, exist_ok=True)
    png = io.BytesIO()
    Image.fromarray(frame.rgb, "RGB").save(png, format="PNG", compress_level=1)
    write_bytes_atomic(folder / "rgb.png", png.getvalue())
    arrays = {
        "depth_gt_mm_dx": encode_depth(frame.depth_gt),
        "masks": _index_dtype(frame.masks),
        "instance_gt": _index_dtype(frame.instance_gt),
        "noc_f16_dx": encode_noc(frame.noc),
    }
    depth_mm = encode_depth(frame.depth)
    if not np.array_equal(depth_mm, arrays["depth_gt_mm_dx"]):
        arrays["depth_mm_dx"] = depth_mm
    write_bytes_atomic(folder / "frame.npz", _npz_bytes(arrays))
    write_bytes_atomic(folder / "meta.json", json_bytes(frame.meta()))
    return folder


def write_info(root: str | os.PathLike, info: Mapping[str, Any]) -> Path:
    """Write the header ``root/dataset.json``; it must hold ``frame_ids`` (the frame order)."""
    if "frame_ids" not in info:
        raise InputError("dataset.json: the header needs 'frame_ids'")
    out = dict(info)
    out.setdefault("format", FORMAT)
    out.setdefault("format_version", FORMAT_VERSION)
    path = Path(root) / "dataset.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, json_bytes(out))
    return path


def read_frame(folder: str | os.PathLike) -> Frame:
    """Read one frame folder written by :func:`write_frame`; InputError naming the file if broken."""
    folder = Path(folder)
    meta_path = folder / "meta.json"
    meta = read_json(meta_path)
    try:
        camera = Camera(**meta["camera"])
        T_world_from_cam = _transform_from_dict(meta["T_world_from_cam"], f"{meta_path}: T_world_from_cam")
        objects = [ObjectAnnotation.from_dict(o, f"{meta_path}: object") for o in meta["objects"]]
        frame_id, scene_id = str(meta["frame_id"]), str(meta["scene_id"])
    except KeyError as exc:
        raise InputError(f"{meta_path}: missing field {exc.args[0]!r}") from None
    except TypeError as exc:
        raise InputError(f"{meta_path}: invalid camera ({exc})") from None
    rgb_path = folder / "rgb.png"
    try:
        with Image.open(rgb_path) as im:
            rgb = np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise InputError(f"{rgb_path}: file not found") from None
    except OSError as exc:
        raise InputError(f"{rgb_path}: unreadable image ({exc})") from None
    npz_path = folder / "frame.npz"
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            depth_gt = decode_depth(z["depth_gt_mm_dx"])
            depth = decode_depth(z["depth_mm_dx"]) if "depth_mm_dx" in z.files else depth_gt.copy()
            arrays = {"depth": depth, "depth_gt": depth_gt, "masks": z["masks"], "instance_gt": z["instance_gt"],
                      "noc": decode_noc(z["noc_f16_dx"])}
    except FileNotFoundError:
        raise InputError(f"{npz_path}: file not found") from None
    except KeyError as exc:
        raise InputError(f"{npz_path}: missing array {exc.args[0]!r}") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InputError(f"{npz_path}: unreadable ({type(exc).__name__})") from None
    try:
        return Frame(frame_id=frame_id, rgb=rgb, camera=camera, objects=objects,
                     T_world_from_cam=T_world_from_cam, scene_id=scene_id,
                     depth=arrays["depth"], depth_gt=arrays["depth_gt"], masks=arrays["masks"],
                     instance_gt=arrays["instance_gt"], noc=arrays["noc"])
    except InputError as exc:
        raise InputError(f"{folder}: {exc}") from None


class FrameDataset(Sequence[Frame]):
    """Read-only access to a dataset folder written by ``sufleca data make``.

    ``len(ds)``, ``ds[i] -> Frame`` (in ``frame_ids`` order), ``ds.frame_ids``, ``ds.info`` (the
    dataset.json header), ``ds.load_mesh(mesh_file) -> Mesh`` (cached). A missing or corrupt root,
    frame or mesh raises ``InputError`` naming the path.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"dataset: {self.root} is not a folder")
        info = read_json(self.root / "dataset.json")
        if not isinstance(info, dict) or info.get("format") != FORMAT:
            raise InputError(f"{self.root / 'dataset.json'}: not a {FORMAT} header")
        if int(info.get("format_version", -1)) > FORMAT_VERSION:
            raise InputError(f"{self.root / 'dataset.json'}: format_version {info.get('format_version')} is "
                             f"newer than this reader ({FORMAT_VERSION})")
        ids = info.get("frame_ids")
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise InputError(f"{self.root / 'dataset.json'}: 'frame_ids' must be a list of strings")
        self.info: dict[str, Any] = info
        self._frame_ids: tuple[str, ...] = tuple(ids)
        self._meshes: dict[str, Mesh] = {}
        self._lock = threading.Lock()

    @property
    def frame_ids(self) -> tuple[str, ...]:
        return self._frame_ids

    def make_command(self) -> str:
        """The ``sufleca data make`` command that writes this dataset (its split, size, seed and
        degradation as recorded in ``dataset.json``; ``--out`` left as ``DIR``, the real-assets
        split's ``--assets`` as ``ASSETS``): results record it instead of this machine's paths."""
        info = self.info
        counts = info.get("counts", {})
        parts = [f"sufleca data make --split {info.get('split')} --n {len(self)} --seed {info.get('seed')}",
                 f"--degrade {info.get('degrade', 'none')}"]
        if info.get("inexact_cad"):
            parts.append(f"--inexact-cad {info['inexact_cad']:g}")
        if info.get("split") == "real-assets":
            parts.append("--assets ASSETS")
        if info.get("counterpart_probability"):
            parts.append(f"--counterparts {info['counterpart_probability']:g}")
        scenes = counts.get("scenes")
        if scenes and len(self) != 3 * scenes and len(self) % scenes == 0:
            parts.append(f"--views-per-scene {len(self) // scenes}")
        return " ".join(parts + ["--out DIR"])

    def __len__(self) -> int:
        return len(self._frame_ids)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        n = len(self)
        if not -n <= int(i) < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return read_frame(self.root / "frames" / self._frame_ids[int(i)])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def frame(self, frame_id: str) -> Frame:
        """The frame with this id."""
        if frame_id not in self._frame_ids:
            raise InputError(f"dataset {self.root}: no frame {frame_id!r}")
        return read_frame(self.root / "frames" / frame_id)

    def mesh_path(self, mesh_file: str) -> Path:
        """Absolute path of a ``mesh_file`` (relative to the root)."""
        return self.root / mesh_file

    def load_mesh(self, mesh_file: str) -> Mesh:
        """The mesh at ``root/mesh_file``, loaded once and cached."""
        with self._lock:
            mesh = self._meshes.get(mesh_file)
        if mesh is None:
            path = self.mesh_path(mesh_file)
            if not path.is_file():
                raise InputError(f"{path}: mesh file not found")
            from ..render.mesh import load_mesh

            mesh = load_mesh(path)
            with self._lock:
                self._meshes[mesh_file] = mesh
        return mesh
