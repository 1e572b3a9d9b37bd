"""Pinhole lift and projection (OpenCV convention, pixel centres at integer coordinates)."""

from __future__ import annotations

import numpy as np

from ..types import Camera


def lift_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels (N,), (N,) with depths (N,) -> camera-frame points (N,3) float64."""
    z = np.asarray(z, dtype=np.float64)
    x = (np.asarray(u, dtype=np.float64) - camera.cx) * z / camera.fx
    y = (np.asarray(v, dtype=np.float64) - camera.cy) * z / camera.fy
    return np.stack([x, y, z], axis=-1)


def lift_depth(depth: np.ndarray, camera: Camera, mask: np.ndarray | None = None,
               max_depth: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Lift the pixels of a depth map (H,W) metres with ``0 < z <= max_depth`` (and in ``mask``).

    Returns ``(X_cam (N,3) float64, pixels (N,2) int64 as (u, v))`` in row-major pixel order.
    """
    depth = np.asarray(depth)
    valid = np.isfinite(depth) & (depth > 0) & (depth <= max_depth)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    v, u = np.nonzero(valid)
    X = lift_pixels(u, v, depth[v, u], camera)
    return X, np.stack([u, v], axis=1).astype(np.int64)


def project(X_cam: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N,3) -> (pixels (N,2) float64 as (u, v), depth z (N,)).

    Points with ``z <= 0`` get NaN pixels.
    """
    X = np.asarray(X_cam, dtype=np.float64)
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 0, z, np.nan)
        u = camera.fx * X[:, 0] / zs + camera.cx
        v = camera.fy * X[:, 1] / zs + camera.cy
    return np.stack([u, v], axis=1), z
