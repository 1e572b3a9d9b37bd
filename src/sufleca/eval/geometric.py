"""Geometric metrics without a canonical object frame (CO3D; docs/conventions.md, Error metrics).

Both geometries are compared in one frame (e.g. the world frame: the predicted CAD under
``T_world_from_cad_pred``, the GT geometry under its own pose):

- **3D-IoU**: volumetric IoU of the two axis-aligned bounding boxes (:func:`box_iou_3d`).
- **ICP-Rot**: rigidly register the predicted points to the GT points with point-to-point ICP
  (Open3D's ``registration_icp``, started from the identity) and report the angle of the rotation
  of that correction, in degrees (:func:`icp_rotation_deg`).
- **ADD-S**: the symmetric mean closest-point distance between the surfaces,
  ``½(mean_a min_b ‖a−b‖ + mean_b min_a ‖a−b‖)``, over 5,000 FPS points of each surface, divided by
  the GT diameter (:func:`add_s`); **ADD-S@0.1**: ADD-S below 0.1.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation

from ..config import ConfigBase
from ..errors import ConfigError, InputError
from ..geometry.sampling import fps
from ..render.mesh import Mesh
from ..types import Transform9D


@dataclasses.dataclass(frozen=True)
class GeometricConfig(ConfigBase):
    """Settings of the geometric metrics."""

    n_points: int = 5000  # FPS points per surface (paper: 5,000)
    n_surface_samples: int = 50_000  # area-uniform surface samples FPS picks from
    adds_threshold: float = 0.1  # ADD-S@threshold
    icp_max_distance_ratio: float = 0.2  # ICP correspondence distance, as a fraction of the GT diameter
    icp_max_iterations: int = 100
    seed: int = 0  # surface sampling and FPS start

    def __post_init__(self) -> None:
        n = type(self).__name__
        for name in ("n_points", "n_surface_samples", "icp_max_iterations"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"{n}.{name}={v!r}: must be an int >= 1")
        for name in ("adds_threshold", "icp_max_distance_ratio"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"{n}.{name}={v!r}: must be a number > 0")


def _points(name: str, x: Any, min_n: int = 1) -> np.ndarray:
    p = np.asarray(x, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < min_n:
        raise InputError(f"{name}: expected (N,3) points with N >= {min_n}, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name}: contains NaN or inf")
    return p


# ---------------------------------------------------------------------------------------------- 3D-IoU
def aabb(points: np.ndarray) -> np.ndarray:
    """(2,3) min and max corner of the axis-aligned box of ``points`` (N,3)."""
    p = _points("points", points)
    return np.stack([p.min(axis=0), p.max(axis=0)])


def box_iou_3d(box_a: np.ndarray, box_b: np.ndarray) -> np.ndarray:
    """Volumetric IoU of axis-aligned boxes (..., 2, 3) given as (min corner, max corner).

    Returns (...) in [0, 1]; two empty (zero-volume) boxes give 0.
    """
    a = np.asarray(box_a, dtype=np.float64)
    b = np.asarray(box_b, dtype=np.float64)
    if a.shape[-2:] != (2, 3) or b.shape[-2:] != (2, 3):
        raise InputError(f"boxes: expected (...,2,3), got {a.shape} and {b.shape}")
    if np.any(a[..., 1, :] < a[..., 0, :]) or np.any(b[..., 1, :] < b[..., 0, :]):
        raise InputError("boxes: a max corner lies below its min corner")
    lo = np.maximum(a[..., 0, :], b[..., 0, :])
    hi = np.minimum(a[..., 1, :], b[..., 1, :])
    inter = np.prod(np.clip(hi - lo, 0.0, None), axis=-1)
    vol_a = np.prod(a[..., 1, :] - a[..., 0, :], axis=-1)
    vol_b = np.prod(b[..., 1, :] - b[..., 0, :], axis=-1)
    union = vol_a + vol_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


# ---------------------------------------------------------------------------------------------- surfaces
def sample_surface(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n,3) points drawn uniformly by area on the triangles of ``mesh`` (CAD frame)."""
    if n < 1:
        raise InputError(f"sample_surface: n must be >= 1, got {n}")
    V = mesh.vertices.astype(np.float64)
    tri = V[mesh.faces]  # (F,3,3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not total > 0:
        raise InputError(f"mesh {mesh.name!r}: all faces are degenerate (zero area)")
    rng = np.random.default_rng(seed)
    f = rng.choice(area.shape[0], size=n, p=area / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[f]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def surface_points(mesh: Mesh, T: Transform9D | None = None, config: GeometricConfig | None = None
                   ) -> np.ndarray:
    """(n_points,3) FPS points of the mesh surface, mapped by ``T`` (e.g. ``T_world_from_cad``)."""
    c = config or GeometricConfig()
    dense = sample_surface(mesh, max(c.n_surface_samples, c.n_points), c.seed)
    pts = dense[fps(dense, c.n_points, seed=c.seed)]
    return T.apply(pts) if T is not None else pts


def diameter(points: np.ndarray) -> float:
    """Largest distance between two of the points (N,3), through their convex hull."""
    p = _points("points", points)
    try:
        hull = p[ConvexHull(p).vertices]
    except (QhullError, ValueError):  # flat or degenerate sets: all points
        hull = p
    best = 0.0
    for start in range(0, hull.shape[0], 2048):
        blk = hull[start:start + 2048]
        d2 = np.sum((blk[:, None, :] - hull[None, :, :]) ** 2, axis=-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


# ---------------------------------------------------------------------------------------------- ADD-S
def add_s(points_pred: np.ndarray, points_gt: np.ndarray, gt_diameter: float | None = None) -> float:
    """ADD-S of predicted and GT surface points (N,3), (M,3) in one frame, over the GT diameter.

    ``½(mean_i min_j ‖a_i − b_j‖ + mean_j min_i ‖a_i − b_j‖) / diameter(b)``; ``gt_diameter``
    overrides the diameter computed from ``points_gt``. Closest points by ``scipy.spatial.cKDTree``.
    """
    a = _points("points_pred", points_pred)
    b = _points("points_gt", points_gt)
    diam = diameter(b) if gt_diameter is None else float(gt_diameter)
    if not diam > 0:
        raise InputError(f"add_s: GT diameter must be > 0, got {diam}")
    d_ab = cKDTree(b).query(a, k=1)[0]
    d_ba = cKDTree(a).query(b, k=1)[0]
    return float(0.5 * (d_ab.mean() + d_ba.mean()) / diam)


# ---------------------------------------------------------------------------------------------- ICP-Rot
def _open3d() -> Any:
    try:
        import open3d
    except ImportError as exc:
        raise ImportError("ICP-Rot needs Open3D: pip install 'sufleca[eval]' (installs open3d-cpu)") from exc
    return open3d


def icp_correction(points_pred: np.ndarray, points_gt: np.ndarray, max_distance: float,
                   max_iterations: int = 100) -> np.ndarray:
    """4x4 rigid transform that point-to-point ICP (Open3D) finds from ``points_pred`` (N,3) to
    ``points_gt`` (M,3), started from the identity, pairs farther than ``max_distance`` ignored."""
    a = _points("points_pred", points_pred, 3)
    b = _points("points_gt", points_gt, 3)
    if not max_distance > 0:
        raise InputError(f"icp: max_distance must be > 0, got {max_distance}")
    o3d = _open3d()
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    result = reg.registration_icp(
        src, dst, float(max_distance), np.eye(4), reg.TransformationEstimationPointToPoint(with_scaling=False),
        reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=int(max_iterations)))
    return np.asarray(result.transformation, dtype=np.float64)


def icp_rotation_deg(points_pred: np.ndarray, points_gt: np.ndarray, max_distance: float,
                     max_iterations: int = 100) -> float:
    """ICP-Rot: the angle (degrees) of the rotation of :func:`icp_correction`."""
    M = icp_correction(points_pred, points_gt, max_distance, max_iterations)
    return float(np.degrees(Rotation.from_matrix(M[:3, :3]).magnitude()))


# ---------------------------------------------------------------------------------------------- together
def geometric_metrics(mesh_pred: Mesh, T_world_from_cad_pred: Transform9D, *, mesh_gt: Mesh,
                      T_world_from_cad_gt: Transform9D, config: GeometricConfig | None = None
                      ) -> dict[str, float | bool]:
    """3D-IoU, ICP-Rot (degrees), ADD-S and ADD-S@threshold of one predicted CAD against the GT.

    The boxes enclose all mesh vertices in the world frame; ICP and ADD-S use ``n_points`` FPS
    surface points of each mesh. Returns ``{"iou_3d", "icp_rot_deg", "add_s", "add_s_ok"}``.
    """
    c = config or GeometricConfig()
    box_p = aabb(T_world_from_cad_pred.apply(mesh_pred.vertices))
    box_g = aabb(T_world_from_cad_gt.apply(mesh_gt.vertices))
    pts_p = surface_points(mesh_pred, T_world_from_cad_pred, c)
    pts_g = surface_points(mesh_gt, T_world_from_cad_gt, c)
    diam = diameter(pts_g)
    adds = add_s(pts_p, pts_g, diam)
    return {
        "iou_3d": float(box_iou_3d(box_p, box_g)),
        "icp_rot_deg": icp_rotation_deg(pts_p, pts_g, c.icp_max_distance_ratio * diam, c.icp_max_iterations),
        "add_s": adds,
        "add_s_ok": bool(adds < c.adds_threshold),
    }
