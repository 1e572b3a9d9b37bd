"""The ceiling of an inexact CAD: what a perfect fit of a substitute CAD can reach under the metric.

When the CAD handed to the aligner is not the mesh that was rendered (``--inexact-cad``), the
annotation is still the pose of the true mesh, so even a perfect placement of the substitute can be
marked wrong: its scale is compared with the true mesh's, its origin with the true mesh's origin.
The ceiling places the substitute the way a perfect fit would:

- rotation: the ground truth's ``R``;
- scale: per CAD axis, the substitute's box scaled to the true object's box,
  ``s_k = s_gt,k · e_gt,k / e_cad,k`` (``e``: the axis-aligned box sides of each mesh in its own CAD
  frame; both CADs share the category's canonical frame);
- translation: the substitute's box centre on the true object's box centre,
  ``t = R_gt diag(s_gt) c_gt + t_gt − R_gt diag(s) c_cad``.

Scored with the benchmark's own errors and thresholds (``eval.errors``), an exact CAD (the same box)
gets the ground truth back, hence a ceiling of 100 %.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import InputError
from ..types import Transform9D
from .errors import AccuracyConfig, PoseErrors, pose_errors


def _box(bounds: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """(centre, sides) of a (2,3) box [min corner, max corner]; every side must be > 0."""
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (2, 3) or not np.all(np.isfinite(b)):
        raise InputError(f"{what}: expected finite (2,3) bounds [min, max], got shape {b.shape}")
    sides = b[1] - b[0]
    if np.any(sides <= 0):
        raise InputError(f"{what}: box sides must be > 0, got {sides.tolist()}")
    return (b[0] + b[1]) / 2, sides


def box_fit_pose(T_gt: Transform9D, gt_bounds: np.ndarray, cad_bounds: np.ndarray) -> Transform9D:
    """The substitute CAD placed by a perfect fit (module doc): the true rotation, its box scaled to
    the true object's box, its box centre on the true object's box centre.

    T_gt: the annotated ``T_cam_from_cad`` of the true mesh; gt_bounds, cad_bounds: (2,3) boxes
    ``[min, max]`` of the true mesh and of the substitute CAD in their own CAD frames
    (``Mesh.bounds``). Returns the substitute's ``T_cam_from_cad``.
    """
    c_gt, e_gt = _box(gt_bounds, "gt_bounds")
    c_cad, e_cad = _box(cad_bounds, "cad_bounds")
    s = T_gt.s * e_gt / e_cad
    centre_cam = T_gt.R @ (T_gt.s * c_gt) + T_gt.t
    return Transform9D(T_gt.R, centre_cam - T_gt.R @ (s * c_cad), s)


def ceiling_errors(T_gt: Sequence[Transform9D], gt_bounds: Sequence[np.ndarray], cad_bounds: Sequence[np.ndarray],
                   symmetry: Sequence[str | None], config: AccuracyConfig | None = None) -> PoseErrors:
    """The errors (``eval.errors.pose_errors``) of the box fits of N instances against their ground
    truth: per instance its ``T_gt``, the true mesh's and the substitute's bounds and the true
    mesh's symmetry tag. ``errors.correct(config)`` is the per-instance ceiling."""
    n = len(T_gt)
    if not len(gt_bounds) == len(cad_bounds) == len(symmetry) == n:
        raise InputError(f"ceiling: {n} poses, {len(gt_bounds)} true boxes, {len(cad_bounds)} CAD boxes, "
                         f"{len(symmetry)} symmetry tags")
    fits = [box_fit_pose(T, g, c) for T, g, c in zip(T_gt, gt_bounds, cad_bounds)]
    return pose_errors(fits, list(T_gt), list(symmetry), config)
