"""Lift the masked depth of one instance to camera-frame points and clean them (docs/method.md step 1)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import LiftConfig
from ..errors import InputError
from ..types import Camera
from .camera import lift_depth

INSUFFICIENT = "insufficient_observation"
TABLE_MAX_VOXELS = 1 << 22  # clean_points counts points per voxel by a table over grids up to this size


@dataclasses.dataclass(frozen=True)
class LiftResult:
    """The cleaned target points of one instance.

    X_cam: (N,3) float64 camera-frame points (metres); pixels: (N,2) int64 their pixels as (u, v);
    n_mask_pixels: the number of mask pixels; status: ``"insufficient_observation"`` when the mask
    has fewer than ``min_mask_pixels`` pixels or fewer than ``min_points`` points survive cleaning,
    else None. The points are returned in either case.
    """

    X_cam: np.ndarray
    pixels: np.ndarray
    n_mask_pixels: int
    status: str | None


def clean_points(X_cam: np.ndarray, cfg: LiftConfig) -> np.ndarray:
    """Which camera-frame points (N,3) survive cleaning: keep (N,) bool.

    1. Depth outliers: keep points whose depth z lies in ``[Q1 − k·IQR, Q3 + k·IQR]`` (``k =
       cfg.iqr_k``, quartiles of z over all N points, linear interpolation).
    2. Isolated points: over the bounding box of the survivors, a grid of cubic voxels of edge
       ``(longest box side) / cfg.voxel_grid`` (so ``cfg.voxel_grid`` voxels along the longest side
       and at most that many along the others); drop the points whose voxel holds fewer than
       ``cfg.voxel_min_points`` survivors. Cubic rather than per-axis cells: a per-axis grid over a
       thin box (a flat object facing the camera, a few mm deep) would slice depth noise into
       sub-millimetre cells and call most of the surface isolated.
    """
    X = np.asarray(X_cam, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"X_cam: expected shape Nx3, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise InputError("X_cam: contains NaN or inf")
    n = X.shape[0]
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    z = X[:, 2]
    q1, q3 = np.percentile(z, [25.0, 75.0])
    iqr = q3 - q1
    keep = (z >= q1 - cfg.iqr_k * iqr) & (z <= q3 + cfg.iqr_k * iqr)
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        return keep
    Y = X[idx]
    lo = Y.min(axis=0)
    extent = Y.max(axis=0) - lo
    g = cfg.voxel_grid
    longest = float(extent.max())
    cell = longest / g if longest > 0 else 1.0
    ijk = np.clip(np.floor((Y - lo) / cell).astype(np.int64), 0, g - 1)
    flat = (ijk[:, 0] * g + ijk[:, 1]) * g + ijk[:, 2]
    if g ** 3 <= TABLE_MAX_VOXELS:  # points per voxel by a table over the grid (no sort)
        per_point = np.bincount(flat, minlength=g ** 3)[flat]
    else:  # a grid too fine for a table: count the occupied voxels only
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
        per_point = counts[inverse]
    keep[idx[per_point < cfg.voxel_min_points]] = False
    return keep


def lift_and_clean(depth: np.ndarray, mask: np.ndarray, camera: Camera, cfg: LiftConfig) -> LiftResult:
    """Masked pixels with valid depth ``0 < z <= cfg.max_depth`` -> cleaned camera-frame points.

    depth: (H,W) metres (0, negative, NaN or inf = invalid); mask: (H,W) bool instance mask;
    camera: intrinsics of this image size (H = camera.height, W = camera.width). The pixels are lifted
    through the camera (``geometry.camera.lift_depth``, row-major order) and cleaned with
    ``clean_points``. An empty mask or a depth map without valid depth gives empty arrays and the
    status ``"insufficient_observation"``, never an exception; wrong shapes raise InputError.
    """
    depth = np.asarray(depth)
    mask = np.asarray(mask)
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.number):
        raise InputError(f"depth: expected an HxW numeric array, got shape {depth.shape} dtype {depth.dtype}")
    if depth.shape != (camera.height, camera.width):
        raise InputError(f"depth: shape {depth.shape} does not match the intrinsics' "
                         f"{camera.width}x{camera.height} image")
    if mask.shape != depth.shape:
        raise InputError(f"mask: shape {mask.shape} does not match the depth map {depth.shape}")
    mask = mask.astype(bool)
    n_mask = int(np.count_nonzero(mask))
    X, pix = lift_depth(depth.astype(np.float64), camera, mask=mask, max_depth=cfg.max_depth)
    keep = clean_points(X, cfg)
    X, pix = X[keep], pix[keep]
    status = INSUFFICIENT if (n_mask < cfg.min_mask_pixels or X.shape[0] < cfg.min_points) else None
    return LiftResult(X_cam=X, pixels=pix, n_mask_pixels=n_mask, status=status)
