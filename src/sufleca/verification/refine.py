"""Local 9D refinement of a pose by render -> visible surface -> trimmed anisotropic ICP -> re-render."""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry.camera import lift_pixels, project
from ..geometry.procrustes import gauss_newton_plane_step
from ..geometry.sampling import even_subsample
from ..render.mesh import Mesh
from ..render.renderer import Renderer, RenderOutput
from ..robust.ransac import within_scale_bounds
from ..types import Transform9D
from .crop import CropView
from .scoring import RenderScore, free_space_pixels, score_pose

MIN_PAIRS = 12  # fewer paired points than this end the refinement (the fit would be ill-posed)
SILHOUETTE_PULL = 1.0  # point-to-point weight of the silhouette pairs (surface pairs: 1, point-to-plane)
MAX_MODEL_POINTS = 1000  # rendered surface points per round (an even subsample of the covered pixels)
POINT_REGULARISER = 0.05  # point-to-point weight added to every surface pair (keeps the step well posed)


@dataclasses.dataclass(frozen=True)
class Refinement:
    """A refined pose with its render score, the rounds that improved it and the renders spent."""

    T_cam_from_cad: Transform9D
    score: RenderScore
    steps: int
    renders: int


def _free_space_targets(out: RenderOutput, view: CropView, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """For each rendered pixel (row-major over ``out.instance > 0``): whether it lies in observed free
    space (outside the mask, where the camera sees more than ``tau`` past the rendered surface) and,
    if so, where it should move: the camera-frame point at its rendered depth on the ray of the
    nearest crop pixel where the object may be (the mask, no depth, or a surface nearer than the
    object: an occluder). Returns ((K,) bool, (K,3) camera frame; NaN where not free)."""
    seen = out.instance > 0
    free = seen & free_space_pixels(out.depth, view, tau)
    targets = np.full((int(seen.sum()), 3), np.nan)
    flags = free[seen]
    # where the object may be: the mask, no depth, or a surface nearer than the object (an occluder;
    # off the render, nearer than the render's median depth)
    ref = np.where(seen, out.depth, np.median(out.depth[seen]) if seen.any() else 0.0)
    allowed = view.mask | (view.depth <= 0) | (view.depth < ref - tau)
    if free.any() and allowed.any():
        _, (ti, tj) = ndimage.distance_transform_edt(~allowed, return_indices=True)
        vs, us = np.nonzero(free)
        targets[flags] = lift_pixels(tj[vs, us], ti[vs, us], out.depth[vs, us], view.camera)
    else:
        flags = np.zeros_like(flags)
    return flags, targets


def refine_pose(mesh: Mesh, T_cam_from_cad: Transform9D, start: RenderScore, *, start_render: RenderOutput | None,
                view: CropView, X_obs_cam: np.ndarray, tau: float, weights: tuple[float, float, float],
                rounds: int, icp_steps: int, scale_bounds: tuple[float, float, float], reach: float = 3.0,
                silhouette_weight: float = SILHOUETTE_PULL, renderer: Renderer | None = None) -> Refinement:
    """Refine ``T_cam_from_cad`` (rotation, translation, per-axis scale) against the observation.

    Each round renders the current pose in ``view.camera`` and takes the CAD-frame points ``P`` and
    camera-frame normals of the pixels it covers (its visible surface), then runs ``icp_steps``
    Gauss-Newton steps (``geometry.procrustes.gauss_newton_plane_step``) over two kinds of pairs:

    - surface pairs, point-to-plane: every observed point (X_obs_cam, (N,3) camera frame) with its
      nearest posed visible point, and every posed visible point with its nearest observed point,
      within a reach that shrinks from ``reach * tau`` to ``tau`` over the rounds;
    - silhouette pairs, point-to-point with weight ``silhouette_weight``, at any distance: a visible
      point rendered in free space (outside the mask where the camera sees past it) with the point
      at its depth on the ray of the nearest crop pixel that is not free space (``_free_space_targets``:
      the outline moves to the mask or to an occluder's edge, never into what an occluder hides),
      and an observed point the render does not cover with its nearest visible point. They pull the
      outline onto the mask, which fixes the extent of faces seen edge-on that the surface pairs let
      slide.

    The new pose is rendered and scored (``scoring.compare``); it replaces the current one only when
    its score is higher, so the result never scores below ``start``. A round that does not improve,
    a fit outside ``scale_bounds`` = (min scale, max scale, max aspect) or fewer than ``MIN_PAIRS``
    pairs ends the refinement. Deterministic.
    """
    X = np.asarray(X_obs_cam, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"X_obs_cam: expected (N,3), got {X.shape}")
    best_T, best, out = T_cam_from_cad, start, start_render
    steps = renders = 0
    if len(X) < MIN_PAIRS or out is None or start.failed:
        return Refinement(best_T, best, steps, renders)
    tree_obs = cKDTree(X)
    size = view.camera.width
    uv, _ = project(X, view.camera)  # lifted points: z > 0, inside the crop (it holds the mask)
    pix = np.clip(np.rint(uv).astype(np.int64), 0, size - 1)
    for r in range(int(rounds)):
        seen = out.instance > 0
        P = out.points_cad[seen].astype(np.float64)
        N = out.normals_cam[seen].astype(np.float64)
        P_free, Q_free = _free_space_targets(out, view, tau)
        keep = even_subsample(np.flatnonzero(np.isfinite(P).all(axis=1)), MAX_MODEL_POINTS)
        P, N, P_free, Q_free = P[keep], N[keep], P_free[keep], Q_free[keep]
        if len(P) < MIN_PAIRS:
            break
        X_uncovered = ~seen[pix[:, 1], pix[:, 0]]
        radius = tau * (reach - (reach - 1.0) * r / max(1, rounds - 1))
        T, R_render = best_T, best_T.R
        for _ in range(int(icp_steps)):
            Q = T.apply(P)
            N_T = N @ (T.R @ R_render.T).T  # normals follow the rotation since the render
            d_om, j = cKDTree(Q).query(X, k=1)
            d_mo, i = tree_obs.query(Q, k=1)
            use_o = (d_om <= radius) | X_uncovered
            use_m = ((d_mo <= radius) & ~P_free) | P_free
            sil = np.concatenate([X_uncovered[use_o], P_free[use_m]])
            if len(sil) < MIN_PAIRS:
                break
            p = np.concatenate([P[j[use_o]], P[use_m]])
            q_m = np.where(P_free[:, None], Q_free, X[np.minimum(i, len(X) - 1)])
            q = np.concatenate([X[use_o], q_m[use_m]])
            n = np.concatenate([N_T[j[use_o]], N_T[use_m]])
            T = gauss_newton_plane_step(p, q, n, T, plane_weight=np.where(sil, 0.0, 1.0),
                                        point_weight=np.where(sil, silhouette_weight, POINT_REGULARISER))
        if T is best_T or not np.all(np.isfinite(T.s)) or not within_scale_bounds(T.s, *scale_bounds):
            break
        score, new_out = score_pose(mesh, T, view, tau=tau, weights=weights, renderer=renderer)
        renders += 1
        if new_out is None or not score.score > best.score + 1e-9:
            break
        best_T, best, out = T, score, new_out
        steps += 1
    return Refinement(best_T, best, steps, renders)
