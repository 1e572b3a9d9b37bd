"""The observation seen through a small square camera over the instance's crop."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..models.base import square_crop_box
from ..types import Camera


@dataclasses.dataclass(frozen=True)
class CropView:
    """The observed mask and depth resampled to a ``size`` x ``size`` crop, and its camera.

    camera: intrinsics of the crop (same optical centre and rays as the full camera, pixel
        centres at integer coordinates): a point seen at crop pixel (i, j) lies on the ray of
        full-image pixel ``(x0 + (j + 0.5) / k - 0.5, y0 + (i + 0.5) / k - 0.5)``, ``k = size / side``.
    mask: (size, size) bool, the instance mask (nearest sample); False outside the image.
    depth: (size, size) float32 metres, observed depth (nearest sample), 0 = invalid or outside.
    box: (x0, y0, side), the crop in full-image pixels (it may extend past the image).
    """

    camera: Camera
    mask: np.ndarray
    depth: np.ndarray
    box: tuple[int, int, int]

    @property
    def n_mask(self) -> int:
        return int(self.mask.sum())


def crop_view(mask: np.ndarray, depth: np.ndarray, camera: Camera, *, size: int, margin: float) -> CropView:
    """The ``CropView`` of the square box around ``mask`` (H,W bool) grown by ``margin`` of its side
    on each side (``models.base.square_crop_box``), ``depth`` (H,W metres) sampled at the crop's
    ``size`` x ``size`` pixel centres. Raises InputError on an empty mask or mismatched shapes."""
    M = np.asarray(mask, dtype=bool)
    D = np.asarray(depth, dtype=np.float32)
    if M.shape != (camera.height, camera.width) or D.shape != M.shape:
        raise InputError(f"crop_view: mask {M.shape} and depth {D.shape} must be ({camera.height}, {camera.width})")
    if size < 8:
        raise InputError(f"crop_view: size must be >= 8, got {size}")
    x0, y0, side = square_crop_box(M, margin)
    k = size / side
    centres = (np.arange(size) + 0.5) / k - 0.5
    u = np.rint(x0 + centres).astype(np.int64)
    v = np.rint(y0 + centres).astype(np.int64)
    inside_u = (u >= 0) & (u < camera.width)
    inside_v = (v >= 0) & (v < camera.height)
    uu, vv = np.clip(u, 0, camera.width - 1), np.clip(v, 0, camera.height - 1)
    inside = inside_v[:, None] & inside_u[None, :]
    m = M[vv[:, None], uu[None, :]] & inside
    d = np.where(inside, D[vv[:, None], uu[None, :]], 0.0).astype(np.float32)
    return CropView(camera.cropped(x0, y0, side, size), m, d, (int(x0), int(y0), int(side)))
