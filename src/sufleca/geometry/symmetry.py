"""The symmetry of a CAD about its up axis, read off its surface: none, a half turn, quarter turns, or any turn.

A pose ``(R, t, s)`` of a CAD equals ``(R S, t, s)`` for a rotation ``S`` about the CAD's up axis
(through its origin) exactly when the rotated surface lies on the original one. ``up_symmetry_order``
samples the surface (area-weighted, seeded), rotates the samples about ``up`` and measures how far
they land from the samples, against how far a second, independent sample set of the same surface
lands (the sampling's own spacing):

- within ``tol`` for three unrelated angles (37, 71, 133 degrees): any turn, order 36 (the benchmark's
  stand-in for a full circle, ``__SYM_ROTATE_UP_INF``);
- else within ``tol`` at 90 (and 180) degrees: order 4; else at 180 degrees: order 2; else 1.

"Within" means the mean and the 95th percentile of the distances are at most ``SYMMETRY_RATIO``
times those of the second sample set, plus ``tol`` times the CAD's largest extent.
"""

from __future__ import annotations

import numpy as np

from .transforms import rotation_about_axis

SYMMETRY_TOL = 0.005  # slack, as a share of the largest extent, beyond the sampling's own spacing
SYMMETRY_RATIO = 1.5  # a turn maps the CAD onto itself when its distances are within this factor of a resample's
_ANY_TURN_DEG = (37.0, 71.0, 133.0)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """(n,3) points on the triangles ``faces`` (m,3) of ``vertices`` (v,3), uniform by area (seeded)."""
    V = np.asarray(vertices, dtype=np.float64)
    tri = V[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[pick]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def up_symmetry_order(points: np.ndarray, resample: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0), *,
                      tol: float = SYMMETRY_TOL) -> int:
    """1, 2, 4 or 36 for the surface samples ``points`` (n,3) and a second, independent sample set
    ``resample`` (m,3) of the same surface, CAD frame (module docstring)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    extent = float(np.ptp(P, axis=0).max())
    tree = cKDTree(P)
    base, _ = tree.query(np.asarray(resample, dtype=np.float64))
    limit_mean = SYMMETRY_RATIO * base.mean() + tol * extent
    limit_q95 = SYMMETRY_RATIO * np.quantile(base, 0.95) + tol * extent

    def maps_onto_itself(deg: float) -> bool:
        d, _ = tree.query(P @ rotation_about_axis(np.asarray(up, float), np.radians(deg)).T)
        return bool(d.mean() <= limit_mean and np.quantile(d, 0.95) <= limit_q95)

    if all(maps_onto_itself(a) for a in _ANY_TURN_DEG):
        return 36
    if maps_onto_itself(90.0) and maps_onto_itself(180.0):
        return 4
    return 2 if maps_onto_itself(180.0) else 1


def mesh_up_symmetry_order(vertices: np.ndarray, faces: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0), *,
                           n: int = 3000, seed: int = 0) -> int:
    """``up_symmetry_order`` of a triangle mesh, from two seeded sample sets of ``n`` points."""
    return up_symmetry_order(sample_surface(vertices, faces, n, seed=seed),
                             sample_surface(vertices, faces, n, seed=seed + 1), up)
