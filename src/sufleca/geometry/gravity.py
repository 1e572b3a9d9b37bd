"""The up direction of a scene from its depth map, and poses turned upright along it.

Indoor furniture stands on the floor: its CAD up axis points against gravity. ``estimate_up``
finds the normal of the dominant horizontal-ish surface (floor, table tops) from the depth map;
``upright_pose`` tilts a pose by the least rotation that puts the CAD's up axis along it.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import Camera, Transform9D
from .camera import lift_pixels
from .transforms import rotation_about_axis

IMAGE_UP_CAM = np.array([0.0, -1.0, 0.0])  # OpenCV camera: image rows grow downwards


def depth_normals(depth: np.ndarray, camera: Camera, patch: int = 24, min_valid: float = 0.6,
                  max_thickness: float = 0.3, *, stride: int = 2) -> np.ndarray:
    """Unit normals (K,3), camera frame, facing the camera, of the planar patches of a depth map.

    depth: (H,W) metres, 0 = invalid. The image is cut into ``patch`` x ``patch`` cells; a cell with
    at least ``min_valid`` of its pixels valid gets the least-variance direction of its lifted points
    (a plane fit, robust to per-pixel depth noise that ruins finite differences), kept when the
    cell is flat: its smallest standard deviation is under ``max_thickness`` of the middle one. Every
    ``stride``-th pixel of a cell along each axis enters (``stride`` must divide ``patch``; 2: a
    quarter of the pixels, a plane fit of 144 points per 24 x 24 cell).
    """
    D = np.asarray(depth, dtype=np.float64)
    if D.shape != (camera.height, camera.width):
        raise InputError(f"depth: expected ({camera.height}, {camera.width}), got {D.shape}")
    if stride < 1 or patch % stride:
        raise InputError(f"depth_normals: stride {stride} must be >= 1 and divide patch {patch}")
    gh, gw = camera.height // patch, camera.width // patch
    if gh == 0 or gw == 0:
        return np.zeros((0, 3))
    v, u = np.mgrid[0:gh * patch:stride, 0:gw * patch:stride]
    D = D[v, u]
    X = lift_pixels(u, v, D, camera)
    p = patch // stride
    valid = (D > 0).reshape(gh, p, gw, p).transpose(0, 2, 1, 3).reshape(gh * gw, -1)
    X = X.reshape(gh, p, gw, p, 3).transpose(0, 2, 1, 3, 4).reshape(gh * gw, -1, 3)
    cnt = valid.sum(axis=1)
    keep = cnt >= min_valid * p * p
    X, valid, cnt = X[keep], valid[keep], cnt[keep]
    if len(X) == 0:
        return np.zeros((0, 3))
    w = valid[..., None].astype(np.float64)
    mean = (X * w).sum(axis=1) / cnt[:, None]
    Y = (X - mean[:, None]) * w
    cov = np.matmul(Y.transpose(0, 2, 1), Y) / cnt[:, None, None]  # per cell Y^T Y (einsum took a third of the time)
    evals, evecs = np.linalg.eigh(cov)
    flat = np.sqrt(np.maximum(evals[:, 0], 0)) < max_thickness * np.sqrt(np.maximum(evals[:, 1], 1e-18))
    n = evecs[flat, :, 0]
    return np.where((np.sum(n * mean[flat], axis=1) > 0)[:, None], -n, n)  # face the camera


def estimate_up(depth: np.ndarray, camera: Camera, prior_up: np.ndarray = IMAGE_UP_CAM,
                max_angle_deg: float = 40.0, min_share: float = 0.05) -> np.ndarray | None:
    """The scene's up direction (3,), unit, camera frame, from the depth map, or None.

    Normals (``depth_normals``) within ``max_angle_deg`` of ``prior_up`` (default: image up, for a
    camera held roughly upright) are candidates; the mean of the candidates within 10 degrees of the
    running mean is iterated three times (the dominant horizontal plane wins over scattered ones).
    None when fewer than ``min_share`` of all normals support the result.
    """
    n = depth_normals(depth, camera)
    if len(n) == 0:
        return None
    prior = np.asarray(prior_up, dtype=np.float64)
    prior = prior / np.linalg.norm(prior)
    cand = n[n @ prior >= np.cos(np.deg2rad(max_angle_deg))]
    if len(cand) < min_share * len(n):
        return None
    mean = cand.mean(axis=0)
    for _ in range(3):
        mean = mean / np.linalg.norm(mean)
        near = cand[cand @ mean >= np.cos(np.deg2rad(10.0))]
        if len(near) == 0:
            return None
        mean = near.mean(axis=0)
    if len(near) < min_share * len(n):
        return None
    return mean / np.linalg.norm(mean)


def tilt_deg(T_cam_from_cad: Transform9D, up_cad: np.ndarray, up_cam: np.ndarray) -> float:
    """Angle (degrees) between the posed CAD up axis ``R up_cad`` and the scene's up ``up_cam``."""
    a = T_cam_from_cad.R @ np.asarray(up_cad, dtype=np.float64)
    b = np.asarray(up_cam, dtype=np.float64)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def upright_pose(T_cam_from_cad: Transform9D, up_cad: np.ndarray, up_cam: np.ndarray,
                 centre_cad: np.ndarray) -> Transform9D:
    """``T_cam_from_cad`` tilted by the least rotation that takes the posed up axis ``R up_cad`` onto
    ``up_cam`` (camera frame), about the posed point ``centre_cad`` (CAD frame, e.g. the box
    centre), which stays in place; scales unchanged. An upside-down pose (tilt near 180 degrees) turns
    about the camera x axis."""
    a = T_cam_from_cad.R @ np.asarray(up_cad, dtype=np.float64)
    b = np.asarray(up_cam, dtype=np.float64)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < 1e-12:
        R_fix = np.eye(3) if c > 0 else rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.pi)
    else:
        R_fix = rotation_about_axis(axis / s, float(np.arctan2(s, c)))
    c_cad = np.asarray(centre_cad, dtype=np.float64)
    pivot = T_cam_from_cad.apply(c_cad[None])[0]
    R_new = R_fix @ T_cam_from_cad.R
    return Transform9D(R_new, pivot - R_new @ (T_cam_from_cad.s * c_cad), T_cam_from_cad.s)



