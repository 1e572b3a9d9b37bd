"""Joint render-and-compare refinement of a fused object's world pose against all its frames.

Each agreeing member of an object is one piece of evidence (``FrameEvidence``): its detection's mask
in its frame, that frame's depth multiplied by the frame's depth-scale factor (the placement's
``a_f``, so every frame's depth is on the metric scale of the camera poses), seen through the crop
camera of render-and-compare verification (``verification.crop_view``), and the lifted, cleaned mask
points (``geometry.cleaning``). A world pose ``T`` (world from CAD) is scored by the weighted mean
over the frames of the render-and-compare score (``verification.scoring``) of
``T_cam_from_world_f · T``; a frame where the posed CAD renders nothing scores ``FAILED_FRAME_SCORE``.

Each round renders the current pose in every frame and takes each frame's visible surface
(``verification.refine.visible_surface``); ``icp_steps`` Gauss-Newton steps
(``geometry.procrustes.gauss_newton_plane_step``) then run over the pairs of all frames at once:
each frame's pairs (``verification.refine.surface_pairs``: surface pairs point-to-plane,
silhouette pairs point-to-point) taken into the world frame and weighted so that a frame counts by
its member weight whatever its number of pairs. The pairing radius shrinks from ``3 tau`` to
``tau`` over the rounds (each frame its own ``tau``, ``geometry.verify.agreement_threshold``). The
new pose replaces the current one only when the mean score rises: the refined pose never scores
below the fused one. A round that does not improve, a scale outside the bounds, or too few pairs
ends it. Deterministic.

With ``free_depth_scales`` each round first re-estimates every frame's depth scale at the current
pose (``depth_scale_update``: the median ratio of rendered to observed depth over the mask pixels
both cover and that lie within ``DEPTH_BAND`` of each other, at most ``DEPTH_SCALE_STEP`` per round
and ``DEPTH_SCALE_BOUND`` in all, either way, from the placement's factor) and keeps the new scales
only when the joint score at that pose rises with them: the depths are then free beside the pose,
and the result never scores below the fused pose with the placement's scales.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..config import LiftConfig, RenderCompareConfig
from ..geometry.cleaning import lift_and_clean
from ..geometry.procrustes import gauss_newton_plane_step
from ..geometry.sampling import even_subsample
from ..geometry.transforms import compose, inverse
from ..geometry.verify import agreement_threshold
from ..render.mesh import Mesh
from ..robust.ransac import within_scale_bounds
from ..types import Camera, Transform9D
from ..verification.crop import CropView, crop_view
from ..verification.refine import (
    MIN_PAIRS,
    ObservedPoints,
    PairSet,
    pull_radius,
    surface_pairs,
    visible_surface,
)
from ..verification.scoring import RenderScore, score_pose

DEPTH_BAND = 0.25  # pixels whose rendered and observed depths differ by more than this share vote on no scale
DEPTH_SCALE_STEP = 1.1  # one round changes a frame's depth scale by at most this factor, either way
DEPTH_SCALE_BOUND = 1.3  # ... and the refinement by at most this factor in all, from the placement's
FAILED_FRAME_SCORE = -1.0  # the score of a frame where the posed CAD renders nothing (the worst of w_d A + w_s S - w_f V is -1)
REACH = 3.0  # the first round pairs within REACH * tau (as single-view refinement)


@dataclasses.dataclass(frozen=True)
class FrameEvidence:
    """One agreeing member's frame as the refinement sees it: the crop ``view`` (depth scaled by the
    frame's factor), the observed points (camera frame), the frame's rigid ``T_cam_from_world``,
    the depth tolerance ``tau`` (m) and the member's weight."""

    view: CropView
    obs: ObservedPoints
    T_cam_from_world: Transform9D
    tau: float
    weight: float
    scale: float = 1.0  # the refinement's factor on the frame's depth, beyond the placement's

    def rescaled(self, c: float, cfg: RenderCompareConfig) -> FrameEvidence:
        """The same frame with its depth (crop depth and observed points) multiplied by ``c`` (the
        lifted points of a depth map scaled by ``c`` are the points scaled by ``c``)."""
        X = self.obs.X * c
        view = dataclasses.replace(self.view, depth=(self.view.depth * np.float32(c)).astype(np.float32))
        return dataclasses.replace(self, view=view, obs=dataclasses.replace(self.obs, X=X),
                                   tau=agreement_threshold(X, cfg.tau_rel, cfg.tau_min), scale=self.scale * c)


@dataclasses.dataclass(frozen=True)
class JointScore:
    """The weighted mean score over the frames and each frame's ``RenderScore``."""

    mean: float
    frames: tuple[RenderScore, ...]

    @property
    def depth_agreement(self) -> float:
        return float(np.mean([s.depth_agreement for s in self.frames]))

    @property
    def free_space(self) -> float:
        return float(np.mean([s.free_space for s in self.frames]))


@dataclasses.dataclass(frozen=True)
class JointRefinement:
    """The refined world pose, its joint score, the fused pose's joint score, the rounds that
    improved and the renders spent."""

    T_world_from_cad: Transform9D
    score: JointScore
    start: JointScore
    steps: int
    renders: int
    depth_scales: tuple[float, ...] = ()  # per evidence, the refinement's factor on its depth (1: unchanged)


def frame_evidence(depth: np.ndarray, mask: np.ndarray, camera: Camera, T_world_from_cam: Transform9D, *,
                   depth_scale: float, weight: float, cfg: RenderCompareConfig,
                   lift: LiftConfig | None = None) -> FrameEvidence | None:
    """The ``FrameEvidence`` of one member: ``depth`` (H,W) metres of its frame, its ``mask`` (H,W)
    bool, the frame's camera and rigid pose, the frame's depth-scale factor; None when the mask
    lifts to fewer than ``MIN_PAIRS`` clean points."""
    scaled = np.asarray(depth, dtype=np.float32) * np.float32(depth_scale)
    lifted = lift_and_clean(scaled, mask, camera, lift or LiftConfig())
    if lifted.status is not None or len(lifted.X_cam) < MIN_PAIRS:
        return None
    X = even_subsample(lifted.X_cam, cfg.max_observed_points)
    view = crop_view(mask, scaled, camera, size=cfg.size, margin=cfg.crop_margin)
    return FrameEvidence(view, ObservedPoints.of(X, view), inverse(T_world_from_cam),
                         agreement_threshold(X, cfg.tau_rel, cfg.tau_min), float(weight))


def _weights(cfg: RenderCompareConfig) -> tuple[float, float, float]:
    return cfg.depth_weight, cfg.silhouette_weight, cfg.free_space_weight


def joint_score(mesh: Mesh, T_world_from_cad: Transform9D, evidence: Sequence[FrameEvidence],
                cfg: RenderCompareConfig) -> tuple[JointScore, list]:
    """The ``JointScore`` of a world pose and each frame's render (None where it renders nothing)."""
    scores, renders = [], []
    for ev in evidence:
        sc, out = score_pose(mesh, compose(ev.T_cam_from_world, T_world_from_cad), ev.view, tau=ev.tau,
                             weights=_weights(cfg))
        scores.append(sc)
        renders.append(out)
    w = np.array([ev.weight for ev in evidence])
    vals = np.array([FAILED_FRAME_SCORE if s.failed else s.score for s in scores])
    return JointScore(float(w @ vals / w.sum()), tuple(scores)), renders


def _joint_pairs(evidence: Sequence[FrameEvidence], surfaces: Sequence, T_world_from_cad: Transform9D,
                 radii: Sequence[float]) -> PairSet | None:
    """The pairs of every frame at the world pose, in the world frame, each frame weighted by its
    member weight over its pair count (times the mean pair count)."""
    sets = []
    for ev, surf, radius in zip(evidence, surfaces, radii):
        if surf is None:
            continue
        T_cam = compose(ev.T_cam_from_world, T_world_from_cad)
        pairs = surface_pairs(surf, ev.obs, T_cam, radius=radius)
        if pairs is not None:
            sets.append((ev.weight / len(pairs.p), pairs.moved(inverse(ev.T_cam_from_world))))
    if not sets:
        return None
    mean_n = np.mean([len(p.p) for _, p in sets])
    return PairSet.stack([p.weighted(w * mean_n) for w, p in sets])


def depth_scale_update(ev: FrameEvidence, rendered: np.ndarray | None) -> float:
    """The factor on a frame's depth that brings it to the posed CAD's rendered crop depth
    ``rendered`` (size,size) float32, 0 = background: the median of rendered over observed depth
    on the mask pixels where both are valid and within ``DEPTH_BAND`` of each other, within
    ``DEPTH_SCALE_STEP`` and keeping the frame's total factor within ``DEPTH_SCALE_BOUND``; 1 with
    fewer than ``MIN_PAIRS`` such pixels or no render."""
    if rendered is None:
        return 1.0
    D_o, D_r = ev.view.depth, rendered
    ok = ev.view.mask & (D_o > 0) & (D_r > 0)
    ratio = D_r[ok] / D_o[ok]
    ratio = ratio[np.abs(ratio - 1.0) <= DEPTH_BAND]
    if len(ratio) < MIN_PAIRS:
        return 1.0
    c = float(np.clip(np.median(ratio), 1 / DEPTH_SCALE_STEP, DEPTH_SCALE_STEP))
    return float(np.clip(ev.scale * c, 1 / DEPTH_SCALE_BOUND, DEPTH_SCALE_BOUND) / ev.scale)


def _rescale(mesh: Mesh, T_world_from_cad: Transform9D, evidence: Sequence[FrameEvidence], renders: list,
             cfg: RenderCompareConfig) -> tuple[list[FrameEvidence], JointScore, list] | None:
    """The evidence with every frame's depth scale re-estimated at the pose (``depth_scale_update``),
    its joint score and renders; None when no frame's scale moves (the score would be the current one)."""
    factors = [depth_scale_update(ev, None if out is None else out.depth) for ev, out in zip(evidence, renders)]
    if all(c == 1.0 for c in factors):
        return None
    moved = [ev if c == 1.0 else ev.rescaled(c, cfg) for ev, c in zip(evidence, factors)]
    score, outs = joint_score(mesh, T_world_from_cad, moved, cfg)
    return moved, score, outs


def refine_object(mesh: Mesh, T_world_from_cad: Transform9D, evidence: Sequence[FrameEvidence], *,
                  cfg: RenderCompareConfig, rounds: int, icp_steps: int,
                  scale_bounds: tuple[float, float, float], free_depth_scales: bool = False) -> JointRefinement:
    """Refine a fused object's world pose (and, with ``free_depth_scales``, its frames' depth
    scales) against its frames (module docstring); ``scale_bounds`` = (min scale, max scale, max
    aspect) a refined pose must keep."""
    best_T = T_world_from_cad
    evidence = list(evidence)
    start, renders_out = joint_score(mesh, best_T, evidence, cfg)
    best, n_renders, steps = start, len(evidence), 0
    for r in range(int(rounds)):
        rescaled = _rescale(mesh, best_T, evidence, renders_out, cfg) if free_depth_scales else None
        if rescaled is not None:
            moved, score, outs = rescaled
            n_renders += len(evidence)
            if score.mean > best.mean + 1e-9:
                evidence, best, renders_out = moved, score, outs
        surfaces = [None if out is None else
                    visible_surface(out, ev.view, ev.tau, compose(ev.T_cam_from_world, best_T).R)
                    for ev, out in zip(evidence, renders_out)]
        radii = [pull_radius(ev.tau, REACH, r, rounds) for ev in evidence]
        T = best_T
        for _ in range(int(icp_steps)):
            pairs = _joint_pairs(evidence, surfaces, T, radii)
            if pairs is None or len(pairs.p) < MIN_PAIRS:
                break
            T = gauss_newton_plane_step(pairs.p, pairs.q, pairs.n, T, plane_weight=pairs.plane_weight,
                                        point_weight=pairs.point_weight)
        if T is best_T or not np.all(np.isfinite(T.s)) or not within_scale_bounds(T.s, *scale_bounds):
            break
        score, outs = joint_score(mesh, T, evidence, cfg)
        n_renders += len(evidence)
        if not score.mean > best.mean + 1e-9:
            break
        best_T, best, renders_out = T, score, outs
        steps += 1
    return JointRefinement(best_T, best, start, steps, n_renders, tuple(ev.scale for ev in evidence))
