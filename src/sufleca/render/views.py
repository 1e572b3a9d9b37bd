"""The fixed render views of a CAD (docs/method.md step 0) and a general OpenCV look-at.

View v looks from ``o + r d(θ_v, φ_v)`` at the bounding-box centre ``o``, with
``d(θ, φ) = sinφ cosθ e1 + sinφ sinθ e2 + cosφ e3`` and ``r = radius_factor ℓ + radius_offset``
(ℓ the largest bounding-box extent). ``(e1, e2, e3)`` is a right-handed frame of the CAD whose
third axis ``e3`` is the mesh's up axis; φ is the polar angle from up, θ the azimuth from ``e1``
towards ``e2``. The first two axes chosen per up axis (``UP_FRAMES``):

=========  =====  =====  ====
up axis    e1     e2     e3
=========  =====  =====  ====
+y         +z     +x     +y     (θ = 0 looks at a glTF/ShapeNet model's front, +z)
-y         +z     -x     -y
+z         +x     +y     +z
-z         +x     -y     -z
+x         +y     +z     +x
-x         +y     -z     -x
=========  =====  =====  ====

The camera's image up (``-y_cam`` in OpenCV) points along the projection of the CAD up axis.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import ViewsConfig
from ..errors import InputError
from ..types import Camera, Transform9D
from .mesh import Mesh

UP_FRAMES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]]] = {
    "+y": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    "-y": ((0, 0, 1), (-1, 0, 0), (0, -1, 0)),
    "+z": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "-z": ((1, 0, 0), (0, -1, 0), (0, 0, -1)),
    "+x": ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    "-x": ((0, 1, 0), (0, 0, -1), (-1, 0, 0)),
}


@dataclasses.dataclass(frozen=True)
class View:
    """One render view: intrinsics, rigid ``T_cam_from_cad`` (OpenCV camera), camera centre (3,) in
    the CAD frame, and the angles it was built from (degrees)."""

    index: int
    camera: Camera
    T_cam_from_cad: Transform9D
    eye_cad: np.ndarray
    azimuth_deg: float = 0.0
    polar_deg: float = 0.0


def up_frame(up_axis: str) -> np.ndarray:
    """(3,3) float64 whose columns are ``e1, e2, e3`` (right-handed, ``e3`` = up) for ``up_axis``."""
    if up_axis not in UP_FRAMES:
        raise InputError(f"up_axis {up_axis!r} not in {sorted(UP_FRAMES)}")
    return np.asarray(UP_FRAMES[up_axis], dtype=np.float64).T


def view_direction(azimuth_deg: float, polar_deg: float, up_axis: str = "+y") -> np.ndarray:
    """Unit vector (3,) in the CAD frame: ``sinφ cosθ e1 + sinφ sinθ e2 + cosφ e3``."""
    th, ph = np.radians(azimuth_deg), np.radians(polar_deg)
    d = np.array([np.sin(ph) * np.cos(th), np.sin(ph) * np.sin(th), np.cos(ph)])
    return up_frame(up_axis) @ d


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> Transform9D:
    """Rigid ``T_cam_from_world`` of an OpenCV camera at ``eye`` (3,) looking at ``target`` (3,).

    Camera z points from eye to target, x = z × up (image right), y = z × x (image down), so the
    projection of ``up`` points up in the image. Raises ``InputError`` when eye == target or the
    viewing direction is parallel to ``up``.
    """
    eye = np.asarray(eye, dtype=np.float64).reshape(3)
    target = np.asarray(target, dtype=np.float64).reshape(3)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    f = target - eye
    nf = np.linalg.norm(f)
    if not np.isfinite(nf) or nf < 1e-12:
        raise InputError(f"look_at: eye {eye.tolist()} and target {target.tolist()} coincide")
    z = f / nf
    x = np.cross(z, up)
    nx = np.linalg.norm(x)
    if nx < 1e-9 * max(1.0, np.linalg.norm(up)):
        raise InputError(f"look_at: viewing direction {z.tolist()} is parallel to up {up.tolist()}")
    x /= nx
    y = np.cross(z, x)
    R_cam_from_world = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return Transform9D.rigid(R_cam_from_world, -R_cam_from_world @ eye)


def view_cameras(mesh: Mesh, cfg: ViewsConfig | None = None) -> list[View]:
    """The views of ``cfg`` (default: docs/method.md step 0's six) around ``mesh``'s bounding box.

    Returns one ``View`` per (azimuth, polar) pair, with ``Camera.from_fov(cfg.fov_y_deg, size,
    size)`` intrinsics and ``T_cam_from_cad`` looking at the box centre from distance
    ``cfg.radius_factor * largest_extent + cfg.radius_offset``.
    """
    cfg = cfg or ViewsConfig()
    o = mesh.center
    r = cfg.radius_factor * mesh.largest_extent + cfg.radius_offset
    up = mesh.up
    camera = Camera.from_fov(cfg.fov_y_deg, cfg.size, cfg.size)
    views = []
    for i, (az, pol) in enumerate(zip(cfg.azimuths_deg, cfg.polars_deg)):
        eye = o + r * view_direction(az, pol, mesh.up_axis)
        views.append(View(index=i, camera=camera, T_cam_from_cad=look_at(eye, o, up), eye_cad=eye,
                          azimuth_deg=float(az), polar_deg=float(pol)))
    return views
