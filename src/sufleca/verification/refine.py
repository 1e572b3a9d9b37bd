"""Local 9D refinement of a pose by render -> visible surface -> trimmed anisotropic ICP -> re-render."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy import ndimage

from ..errors import InputError
from ..geometry.camera import lift_pixels, project
from ..geometry.sampling import even_subsample
from ..render.mesh import Mesh
from ..render.renderer import Renderer, RenderOutput
from ..robust.ransac import within_scale_bounds
from ..types import Transform9D
from . import icp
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


@dataclasses.dataclass(frozen=True)
class VisibleSurface:
    """What one render of a pose shows (at most ``MAX_MODEL_POINTS`` covered pixels, evenly
    subsampled): the CAD-frame points ``P`` (K,3), their camera-frame normals ``N`` (K,3) at the
    render's rotation ``R_render`` (3,3, camera from CAD), and for each point whether it lies in
    observed free space with where it should move (``free`` (K,) bool, ``Q_free`` (K,3) camera frame,
    NaN where not free; ``_free_space_targets``); ``covered`` (size, size) bool, the pixels it covers."""

    P: np.ndarray
    N: np.ndarray
    free: np.ndarray
    Q_free: np.ndarray
    R_render: np.ndarray
    covered: np.ndarray


@dataclasses.dataclass(frozen=True)
class ObservedPoints:
    """The observed points of one view prepared for pairing: ``X`` (N,3) camera frame and their crop
    pixel (N,2) int (column, row)."""

    X: np.ndarray
    pix: np.ndarray

    @classmethod
    def of(cls, X_obs_cam: np.ndarray, view: CropView) -> ObservedPoints:
        X = np.asarray(X_obs_cam, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != 3:
            raise InputError(f"X_obs_cam: expected (N,3), got {X.shape}")
        size = view.camera.width
        uv, _ = project(X, view.camera)  # lifted points: z > 0, inside the crop (it holds the mask)
        return cls(X, np.clip(np.rint(uv).astype(np.int64), 0, size - 1))


@dataclasses.dataclass(frozen=True)
class PairSet:
    """Point pairs for ``gauss_newton_plane_step``: CAD points ``p`` (M,3), targets ``q`` (M,3) and
    normals ``n`` (M,3) in one frame, plane and point weights (M,)."""

    p: np.ndarray
    q: np.ndarray
    n: np.ndarray
    plane_weight: np.ndarray
    point_weight: np.ndarray

    def moved(self, T_to: Transform9D) -> PairSet:
        """The same pairs with targets and normals taken into another frame by the rigid ``T_to``."""
        return PairSet(self.p, T_to.apply(self.q), self.n @ T_to.R.T, self.plane_weight, self.point_weight)

    def weighted(self, w: float) -> PairSet:
        return PairSet(self.p, self.q, self.n, self.plane_weight * w, self.point_weight * w)

    @staticmethod
    def stack(sets: Sequence[PairSet]) -> PairSet:
        return PairSet(*(np.concatenate([getattr(s, f.name) for s in sets])
                         for f in dataclasses.fields(PairSet)))


def visible_surface(out: RenderOutput, view: CropView, tau: float, R_render: np.ndarray) -> VisibleSurface | None:
    """The ``VisibleSurface`` of a render ``out`` of a pose with rotation ``R_render`` (camera from
    CAD), or None when it covers fewer than ``MIN_PAIRS`` pixels."""
    seen = out.instance > 0
    P = out.points_cad[seen].astype(np.float64)
    N = out.normals_cam[seen].astype(np.float64)
    P_free, Q_free = _free_space_targets(out, view, tau)
    keep = even_subsample(np.flatnonzero(np.isfinite(P).all(axis=1)), MAX_MODEL_POINTS)
    if len(keep) < MIN_PAIRS:
        return None
    return VisibleSurface(P[keep], N[keep], P_free[keep], Q_free[keep], np.asarray(R_render), seen)


def surface_pairs(surf: VisibleSurface, obs: ObservedPoints, T_cam_from_cad: Transform9D, *, radius: float,
                  silhouette_weight: float = SILHOUETTE_PULL) -> PairSet | None:
    """The pairs of ``refine_pose``'s ICP at the pose ``T_cam_from_cad`` (camera frame): surface pairs
    (point-to-plane) within ``radius`` both ways, silhouette pairs (point-to-point, weight
    ``silhouette_weight``) for free-space points and for observed points the render does not cover.
    None when fewer than ``MIN_PAIRS``."""
    T, P, X = T_cam_from_cad, surf.P, obs.X
    X_uncovered = ~surf.covered[obs.pix[:, 1], obs.pix[:, 0]]
    Q = T.apply(P)
    N_T = surf.N @ (T.R @ surf.R_render.T).T  # normals follow the rotation since the render
    j, use_o, i, use_m = icp.nearest_pairs(Q, X, X_uncovered, surf.free, radius)
    sil = np.concatenate([X_uncovered[use_o], surf.free[use_m]])
    if len(sil) < MIN_PAIRS:
        return None
    p = np.concatenate([P[j[use_o]], P[use_m]])
    q_m = np.where(surf.free[:, None], surf.Q_free, X[i])  # i is -1 where a point does not pair
    q = np.concatenate([X[use_o], q_m[use_m]])
    n = np.concatenate([N_T[j[use_o]], N_T[use_m]])
    return PairSet(p, q, n, np.where(sil, 0.0, 1.0), np.where(sil, silhouette_weight, POINT_REGULARISER))


def pull_radius(tau: float, reach: float, r: int, rounds: int) -> float:
    """The pairing radius of round ``r`` of ``rounds``: from ``reach * tau`` down to ``tau``."""
    return tau * (reach - (reach - 1.0) * r / max(1, rounds - 1))


def refine_pose(mesh: Mesh, T_cam_from_cad: Transform9D, start: RenderScore, *, start_render: RenderOutput | None,
                view: CropView, X_obs_cam: np.ndarray, tau: float, weights: tuple[float, float, float],
                rounds: int, icp_steps: int, scale_bounds: tuple[float, float, float], reach: float = 3.0,
                silhouette_weight: float = SILHOUETTE_PULL, renderer: Renderer | None = None,
                observed: ObservedPoints | None = None, min_gain: float = 0.0) -> Refinement:
    """Refine ``T_cam_from_cad`` (rotation, translation, per-axis scale) against the observation.

    Each round renders the current pose in ``view.camera`` and takes the CAD-frame points ``P`` and
    camera-frame normals of the pixels it covers (its visible surface, ``visible_surface``), then
    runs ``icp_steps`` Gauss-Newton steps (``icp_round``: ``geometry.procrustes.gauss_newton_plane_step``'s
    step, compiled) over two kinds of pairs (``surface_pairs``):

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
    pairs ends the refinement, and so does a round that raises the score by less than ``min_gain``
    (its pose is kept). ``observed``: ``ObservedPoints.of(X_obs_cam, view)`` when the caller
    has it (several refinements against one observation). Deterministic.
    """
    obs = observed if observed is not None else ObservedPoints.of(X_obs_cam, view)
    best_T, best, out = T_cam_from_cad, start, start_render
    steps = renders = 0
    if len(obs.X) < MIN_PAIRS or out is None or start.failed:
        return Refinement(best_T, best, steps, renders)
    for r in range(int(rounds)):
        surf = visible_surface(out, view, tau, best_T.R)
        if surf is None:
            break
        T = icp_round(surf, obs, best_T, radius=pull_radius(tau, reach, r, rounds), steps=int(icp_steps),
                      silhouette_weight=silhouette_weight)
        if T is best_T or not np.all(np.isfinite(T.s)) or not within_scale_bounds(T.s, *scale_bounds):
            break
        score, new_out = score_pose(mesh, T, view, tau=tau, weights=weights, renderer=renderer)
        renders += 1
        if new_out is None or not score.score > best.score + 1e-9:
            break
        gain = score.score - best.score
        best_T, best, out = T, score, new_out
        steps += 1
        if gain < min_gain:  # the score has stopped rising: another round would hardly pay its render
            break
    return Refinement(best_T, best, steps, renders)


def icp_round(surf: VisibleSurface, obs: ObservedPoints, T_cam_from_cad: Transform9D, *, radius: float, steps: int,
              silhouette_weight: float = SILHOUETTE_PULL) -> Transform9D:
    """``steps`` Gauss-Newton steps from ``T_cam_from_cad`` over the pairs of ``surface_pairs``, made
    again at each step (``geometry.procrustes.gauss_newton_plane_step``'s step), in one compiled call
    (``icp.icp_round``). Returns ``T_cam_from_cad`` itself when no step moved it (too few pairs, a
    singular system)."""
    return icp.icp_round(surf.P, surf.N, surf.free, surf.Q_free, obs.X,
                         uncovered=~surf.covered[obs.pix[:, 1], obs.pix[:, 0]], T=T_cam_from_cad,
                         R_render=surf.R_render, radius=radius, steps=steps, silhouette_weight=silhouette_weight,
                         point_regulariser=POINT_REGULARISER, min_pairs=MIN_PAIRS)
