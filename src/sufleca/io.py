"""Reading a user's inputs from files: images, depth maps, masks, intrinsics.

Every reader raises ``InputError`` with one line naming the file (or the value) on bad input.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from .errors import InputError
from .types import Camera


def _open_image(path: str | Path, what: str) -> Image.Image:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: file not found: {p}")
    try:
        img = Image.open(p)
        img.load()
    except (UnidentifiedImageError, OSError) as exc:
        raise InputError(f"{what}: cannot read image {p}: {exc}") from None
    return img


def read_image(path: str | Path) -> np.ndarray:
    """An image file -> (H,W,3) uint8 RGB."""
    return np.asarray(_open_image(path, "image").convert("RGB"), dtype=np.uint8)


def read_depth(path: str | Path, depth_scale: float = 1000.0) -> np.ndarray:
    """A depth map -> (H,W) float32 metres, 0 = invalid.

    ``.npy``: metres as stored. Image files (16-bit PNG): values divided by ``depth_scale``
    (1000 for millimetres). NaN, inf and negative values become 0.
    """
    p = Path(path)
    if not (depth_scale > 0 and np.isfinite(depth_scale)):
        raise InputError(f"--depth-scale: must be a positive number, got {depth_scale}")
    if p.suffix.lower() == ".npy":
        if not p.is_file():
            raise InputError(f"depth: file not found: {p}")
        try:
            d = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise InputError(f"depth: cannot read {p}: {exc}") from None
        d = np.asarray(d, dtype=np.float32)
    else:
        img = _open_image(p, "depth")
        d = np.asarray(img, dtype=np.float32) / float(depth_scale)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise InputError(f"depth: {p} must hold one channel, got shape {d.shape}")
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def read_mask(path: str | Path, instance: int | None = None) -> np.ndarray:
    """A mask image -> (H,W) bool: nonzero pixels, or pixels equal to ``instance`` when given."""
    img = _open_image(path, "mask")
    m = np.asarray(img)
    if m.ndim == 3:
        m = m[..., 0] if instance is not None else m.max(axis=2)
    return (m == instance) if instance is not None else (m != 0)


def parse_intrinsics(spec: str, width: int, height: int) -> Camera:
    """``fx,fy,cx,cy`` or a JSON file with fx, fy, cx, cy (or a 3x3 "K"), for a width x height image.

    A JSON file may also give "width"/"height"; they must match the image.
    """
    p = Path(spec)
    if p.suffix.lower() == ".json" or p.is_file():
        if not p.is_file():
            raise InputError(f"intrinsics: file not found: {p}")
        try:
            data = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"intrinsics: {p} is not valid JSON: {exc}") from None
        if not isinstance(data, dict):
            raise InputError(f"intrinsics: {p} must hold a JSON object")
        for key, size in (("width", width), ("height", height)):
            if key in data and int(data[key]) != size:
                raise InputError(f"intrinsics: {p} says {key}={data[key]} but the image has {size}")
        if "K" in data:
            K = np.asarray(data["K"], dtype=np.float64)
            if K.shape != (3, 3):
                raise InputError(f"intrinsics: {p} field K must be 3x3, got shape {K.shape}")
            return Camera.from_K(K, width, height)
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in data]
        if missing:
            raise InputError(f"intrinsics: {p} lacks field(s) {', '.join(missing)}")
        try:
            vals = [float(data[k]) for k in ("fx", "fy", "cx", "cy")]
        except (TypeError, ValueError):
            raise InputError(f"intrinsics: {p} fields fx, fy, cx, cy must be numbers") from None
        return Camera(*vals, width, height)
    parts = spec.split(",")
    if len(parts) != 4:
        raise InputError(f"intrinsics: expected 'fx,fy,cx,cy' or a JSON file, got {spec!r}")
    try:
        vals = [float(x) for x in parts]
    except ValueError:
        raise InputError(f"intrinsics: {spec!r} holds a value that is not a number") from None
    return Camera(*vals, width, height)


def read_mapping_file(path: str | Path, what: str) -> dict:
    """The mapping in a YAML or JSON file; ``InputError`` naming ``what`` (e.g. "--config") and the
    file when it is missing, unparsable or not a mapping. An empty file is an empty mapping."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what}: file not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise InputError(f"{what}: {p} is not valid YAML/JSON: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise InputError(f"{what}: {p} must hold a mapping")
    return data


def save_torch_atomic(obj, path: str | Path) -> Path:
    """``torch.save(obj)`` to ``path`` through a temporary sibling renamed into place (a reader never
    sees a half-written file); creates the parent folder. Returns the path."""
    import torch

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    torch.save(obj, tmp)
    tmp.replace(p)
    return p


def load_torch_file(path: str | Path, what: str) -> object:
    """``torch.load(path, weights_only=True)`` on the CPU, with one-line ``InputError``s naming
    ``what`` (e.g. "model file") and the file when it is missing, refused or corrupt."""
    import torch

    from .models.encoders import TORCH_LOAD_ERRORS

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} not found: {p}")
    try:
        return torch.load(p, map_location="cpu", weights_only=True)
    except TORCH_LOAD_ERRORS as exc:  # refused pickle or corrupt file
        raise InputError(f"{what} {p}: cannot read ({type(exc).__name__}: {exc})") from None
