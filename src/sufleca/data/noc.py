"""Normalised object coordinates (NOCs) and their derivation from posed depth (docs/method.md, Feature model).

NOC convention (NOCS, Wang et al. 2019): ``N = (X_cad - c) / l + 0.5`` with ``c`` the centre of the
CAD mesh's axis-aligned bounding box and ``l`` its largest extent, so the object lies in
``[0, 1]^3`` with its aspect kept.

Annotating a frame: back-project the depth inside the instance's mask, map the points to the CAD
frame with the inverse 9D pose and compute N (:func:`derive_noc`); compare with the NOCs rendered
from the CAD at the GT pose (:func:`verify_noc`) and reject the instance when the mean Euclidean NOC
error exceeds ``MAX_MEAN_NOC_ERROR``; drop the frame when its annotated pixels are fewer than
``MIN_ANNOTATED_FRACTION`` of the image (:func:`keep_frame`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError
from ..geometry.camera import lift_pixels
from ..geometry.transforms import inverse_apply
from ..render.mesh import Mesh
from ..types import Camera, Transform9D

MAX_MEAN_NOC_ERROR = 0.1  # reject an instance whose mean NOC error exceeds this
MIN_ANNOTATED_FRACTION = 0.025  # drop a frame with fewer valid annotated pixels than this fraction


def noc_normalisation(mesh: Mesh) -> tuple[np.ndarray, float]:
    """``(c (3,), l)``: the bounding-box centre and largest extent of ``mesh`` (CAD frame)."""
    ell = mesh.largest_extent
    if not ell > 0:
        raise InputError(f"mesh {mesh.name!r}: zero extent, NOCs undefined")
    return mesh.center, ell


def noc_from_points(points_cad: np.ndarray, mesh: Mesh) -> np.ndarray:
    """CAD-frame points (..., 3) -> NOCs (..., 3) float32, ``(X - c)/l + 0.5``; NaN stays NaN."""
    c, ell = noc_normalisation(mesh)
    P = np.asarray(points_cad)
    if P.shape[-1] != 3:
        raise InputError(f"points_cad: last axis must be 3, got shape {P.shape}")
    return ((P.astype(np.float64) - c) / ell + 0.5).astype(np.float32)


def points_from_noc(noc: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Inverse of :func:`noc_from_points`: NOCs (..., 3) -> CAD-frame points (..., 3) float64."""
    c, ell = noc_normalisation(mesh)
    return (np.asarray(noc, dtype=np.float64) - 0.5) * ell + c


def derive_noc(depth: np.ndarray, mask: np.ndarray, camera: Camera, *, T_cam_from_cad: Transform9D,
               mesh: Mesh) -> np.ndarray:
    """NOCs of the observed surface: lift ``depth`` (H,W) metres inside ``mask`` (H,W) bool through
    ``camera``, map ``X_cam -> X_cad = diag(1/s) R^T (X_cam - t)``, normalise by ``mesh``'s box.

    Returns (H,W,3) float32, NaN outside the mask and where the depth is invalid (<= 0 or not finite).
    """
    depth = np.asarray(depth)
    mask = np.asarray(mask, dtype=bool)
    H, W = camera.height, camera.width
    if depth.shape != (H, W) or mask.shape != (H, W):
        raise InputError(f"derive_noc: depth {depth.shape} and mask {mask.shape} must be ({H}, {W})")
    valid = mask & np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    out = np.full((H, W, 3), np.nan, dtype=np.float32)
    out[v, u] = derive_noc_at(u, v, depth[v, u], camera=camera, T_cam_from_cad=T_cam_from_cad, mesh=mesh)
    return out


def derive_noc_at(u: np.ndarray, v: np.ndarray, z: np.ndarray, *, camera: Camera, T_cam_from_cad: Transform9D,
                  mesh: Mesh) -> np.ndarray:
    """:func:`derive_noc` for a list of pixels (N,), (N,) with depths z (N,) > 0 -> NOCs (N,3) float32."""
    X_cam = lift_pixels(u, v, z, camera)
    return noc_from_points(inverse_apply(T_cam_from_cad, X_cam), mesh)


@dataclasses.dataclass(frozen=True)
class NocVerification:
    """Result of :func:`verify_noc`: ``accepted``, ``mean_error`` (Euclidean, NOC units; inf when
    no pixel could be compared) and ``n_pixels`` compared."""

    accepted: bool
    mean_error: float
    n_pixels: int


def verify_noc(noc_derived: np.ndarray, noc_rendered: np.ndarray, mask: np.ndarray, *,
               max_mean_error: float = MAX_MEAN_NOC_ERROR, min_pixels: int = 1) -> NocVerification:
    """Compare derived and rendered NOCs (H,W,3) over the pixels of ``mask`` (H,W) where both are
    finite; accept when their mean Euclidean distance is at most ``max_mean_error``. Fewer than
    ``min_pixels`` comparable pixels -> rejected with ``mean_error = inf``."""
    a, b = np.asarray(noc_derived), np.asarray(noc_rendered)
    m = np.asarray(mask, dtype=bool)
    if a.shape != b.shape or a.shape[:2] != m.shape or a.shape[-1] != 3:
        raise InputError(f"verify_noc: shapes {a.shape}, {b.shape} and mask {m.shape} do not agree")
    return verify_noc_values(a[m], b[m], max_mean_error, min_pixels)


def verify_noc_values(noc_derived: np.ndarray, noc_rendered: np.ndarray,
                      max_mean_error: float = MAX_MEAN_NOC_ERROR, min_pixels: int = 1) -> NocVerification:
    """:func:`verify_noc` on paired per-pixel values (N,3), (N,3); rows with a NaN are skipped."""
    a, b = np.asarray(noc_derived, dtype=np.float64), np.asarray(noc_rendered, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"verify_noc: expected two (N,3) arrays, got {a.shape} and {b.shape}")
    both = np.isfinite(a).all(1) & np.isfinite(b).all(1)
    n = int(both.sum())
    if n < max(int(min_pixels), 1):
        return NocVerification(False, float("inf"), n)
    err = float(np.linalg.norm(a[both] - b[both], axis=1).mean())
    return NocVerification(err <= max_mean_error, err, n)


def annotated_fraction(noc: np.ndarray) -> float:
    """Fraction of the image's pixels with a finite NOC annotation (noc (H,W,3))."""
    noc = np.asarray(noc)
    return float(np.all(np.isfinite(noc), -1).mean())


def keep_frame(noc: np.ndarray, min_fraction: float = MIN_ANNOTATED_FRACTION) -> bool:
    """True when at least ``min_fraction`` of the pixels are annotated (docs/method.md, Feature model: 2.5%)."""
    return annotated_fraction(noc) >= min_fraction
