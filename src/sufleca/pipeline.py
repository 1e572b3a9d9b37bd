"""The Aligner: docs/method.md's steps 0-10 composed, each stage chosen by ``AlignerConfig``.

::

    depth + mask ──1 lift/clean──> X_cam ──3 FPS──> targets ──4 featurise──> descriptors
    CAD ──2 scale check──> 0 render pool (cached) ──5 render selection──> ranked views
    per view: ──6 match──> ──7 scale mode / consensus graph / max clique / gate──>
              ──8 9D RANSAC + refit──> ──9 fit score──> fit
    fits of the ranked views ──10 verification.verify──> T_cam_from_cad, AlignmentResult

Only this object holds state (the feature model and the pool cache); every stage is a pure
function of the packages below it. An ablation is a config change: ``matcher.method`` picks NN,
mutual NN or mutual k-NN, ``filter.enabled`` switches the geometric filter, ``ransac`` holds the
robust fit's settings, and ``model`` picks the features.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .config import AlignerConfig
from .errors import InputError
from .geometry.cleaning import LiftResult, lift_and_clean
from .geometry.extent import cover_observed_extent
from .geometry.fit_score import PoseUncertainty, fit_score, pose_covariance
from .geometry.gravity import estimate_up
from .geometry.resize import ResizedFrame, resize_frame, size_within_budget
from .geometry.sampling import fps
from .geometry.support import rest_on_support, support_height
from .matching.consistency import FilterInfo, filter_correspondences
from .matching.matchers import match
from .matching.view_selection import select_view
from .models.base import DenseFeaturizer, sample_feature_map
from .pool import PoolCache, RenderPool, default_cache_dir
from .render.mesh import Mesh, load_mesh
from .robust.ransac import RansacResult, ransac_9d
from .types import (
    AlignmentArtifacts,
    AlignmentResult,
    Camera,
    Correspondences,
    Observation,
    ResizeNote,
    Transform9D,
    VerificationOutcome,
)
from .verification import FittedView, render_target, verify

CadLike = Mesh | str | Path
MIN_MATCH_WEIGHT = 1e-3  # RANSAC / refit weight of a match whose similarity is <= 0


# The scale-range check allows this much slack beyond ransac.min_scale / max_scale: a partly
# seen object spans less than its size, and the check is only there to catch wrong units.
SCALE_SLACK = 2.0


def observed_extent(X_cam: np.ndarray) -> float:
    """Largest side (m) of the 2nd-98th percentile box of the lifted points (N,3), camera frame."""
    lo, hi = np.percentile(X_cam, [2.0, 98.0], axis=0)
    return float(np.max(hi - lo))


class _Timer:
    """Accumulates wall-clock milliseconds per stage name."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self._t0 = time.perf_counter()
        self._start = self._t0

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (now - self._t0) * 1e3
        self._t0 = now

    def exclude(self) -> float:
        """Leave the time since the last lap out of every stage and the total; returns it (ms)."""
        now = time.perf_counter()
        skipped = now - self._t0
        self._start += skipped
        self._t0 = now
        return skipped * 1e3

    def total(self) -> dict[str, float]:
        out = dict(self.ms)
        out["total"] = (time.perf_counter() - self._start) * 1e3
        return out

    def fork(self) -> _Timer:
        """A timer that goes on from this one's stage times as if they had just been spent: its
        total is those times plus what it times itself, never the time since this one's last lap
        (one per candidate CAD: no candidate counts the time spent on the candidates before it)."""
        t = _Timer()
        t.ms = dict(self.ms)
        t._start = t._t0 - sum(self.ms.values()) / 1e3
        return t


@dataclasses.dataclass
class _Instance:
    """The state of one instance, filled by the steps in order (docs/method.md; None until its step
    has run). Shared by candidate CADs up to step 4 (``fork`` gives each its own copy and timer).

    obs: the observation; timer: its stage times; lifted: step 1 (``X_cam`` (M,3) camera frame,
    ``pixels`` (M,2), ``n_mask_pixels``); targets, target_pixels: step 3's FPS-ordered target points
    (N,3) camera frame and their pixels (N,2); desc: step 4's descriptors (N,D) float32 at them.
    For one CAD: mesh; scale_ratio: step 2; pool and pool_ms: step 0 and the time it took (left out
    of the stage times); view_scores (n_views,) and selected: step 5, ranked: the views to fit;
    fits: steps 6-9 per view fitted so far (``fork`` gives each candidate its own); target: the
    observation's render-and-compare target (``verification.render_target``), made once for the
    candidate CADs of ``align_candidates`` (None: ``verify`` makes it); candidates: whether the
    instance's CADs are compared (``align_candidates`` with more than one: the refinement ends by
    ``verify.candidates_min_gain``); up_support: the scene's up (3,) camera frame for step 12
    (``obs.up_cam``, else estimated; None when unknown or step 12 is off), support_m: the height
    along it of the surface under the object (step 1's points; None when none was found)."""

    obs: Observation
    timer: _Timer
    lifted: LiftResult | None = None
    targets: np.ndarray | None = None
    target_pixels: np.ndarray | None = None
    desc: np.ndarray | None = None
    mesh: Mesh | None = None
    scale_ratio: float | None = None
    pool: RenderPool | None = None
    pool_ms: float | None = None
    view_scores: np.ndarray | None = None
    selected: int | None = None
    ranked: list[int] | None = None
    fits: dict[int, _ViewFit] = dataclasses.field(default_factory=dict)
    target: Any = None
    candidates: bool = False
    up_support: np.ndarray | None = None
    support_m: float | None = None

    def fork(self) -> _Instance:
        """The same instance with its own timer (``_Timer.fork``) and fits, for one more candidate CAD."""
        return dataclasses.replace(self, timer=self.timer.fork(), fits={})


@dataclasses.dataclass(frozen=True)
class _ViewFit:
    """Steps 6-9 on one pool view: how far they got and what they gave.

    status: "ok" or the failure status (``message`` says why); n_matches: step 6's matches;
    filter_info: step 7's ``FilterInfo`` (None when the filter is disabled or was not reached);
    corr: the correspondences that went on (after step 7 once it ran; their count is
    ``n_correspondences``); ransac: step 8's ``RansacResult`` (None when not reached); inliers
    (len(corr),) bool, fit_score and uncertainty: step 9 (when "ok")."""

    view: int
    status: str
    n_matches: int
    corr: Correspondences
    message: str = ""
    filtered: bool = False
    filter_info: FilterInfo | None = None
    ransac: RansacResult | None = None
    inliers: np.ndarray | None = None
    fit_score: float | None = None
    uncertainty: PoseUncertainty | None = None

    @property
    def T_cam_from_cad(self) -> Transform9D | None:
        return self.ransac.T if self.status == "ok" and self.ransac is not None else None


@dataclasses.dataclass
class PreparedFrame:
    """One image's instances after the steps that need no CAD (``Aligner.prepare_many``), to be
    aligned once by ``Aligner.align_prepared``. seen: per mask, its state (``_Instance``) or its
    failure result (too few points); resized: the ``ResizeNote`` when the frame was scaled down;
    fmap_ms: each instance's share of the whole-image featurisation (``pool.crop_margin`` None);
    used: set once aligned."""

    seen: list[_Instance | AlignmentResult]
    resized: ResizeNote | None
    fmap_ms: float
    used: bool = False


def candidate_score(result: AlignmentResult) -> float:
    """How well an aligned candidate CAD explains its observation (higher is better; -inf when it did
    not align): the render-and-compare total, else the point-agreement score, else the fit score."""
    if not result.ok:
        return -math.inf
    ver = result.verification
    if ver is not None and ver.choice_score is not None:
        return float(ver.choice_score)
    return float(result.fit_score) if result.fit_score is not None and math.isfinite(result.fit_score) else -math.inf


class Aligner:
    """Align CAD models to instances in RGB-D images.

    Args:
        config: stage settings (paper defaults when ``None``).
        model: a ``DenseFeaturizer``, a model name or path (see ``models.registry``), or ``None``
            for the shipped default model.
        pool_cache: a ``PoolCache``, a folder for one, or ``None`` for the user cache folder
            (``pool.default_cache_dir()``). Render pools are built on first use of a CAD.
        device: torch device for the feature model when ``model`` is a name or path.

    One method per step of docs/method.md, run in this order (steps 1, 3 and 4 once per instance,
    shared by candidate CADs; the rest per CAD; steps 6-9 once per fitted view):

    ====  ===================  ==========================================================
    step  method               what
    ====  ===================  ==========================================================
    1     ``_lift``            lift the masked depth and clean it
    3     ``_sample``          farthest point sampling of the target points
    4     ``_describe``        descriptors at the sampled points
    2     ``_check_scale``     a scale the 9D fit may take exists (the CAD's units)
    0     ``_get_pool``        the CAD's render pool (cached; left out of the timings)
    5     ``_select_view``     render selection (and the ranking of the other views)
    6     ``_match``           matching against one view
    7     ``_filter``          scale mode, consensus graph, bounded maximum clique, gate
    8     ``_ransac``          9D RANSAC and refit
    9     ``_fit_score``       fit score and pose uncertainty over the inliers
    10    ``_verify``          ``verification.verify`` over the fits of the ranked views
    11    ``_extent_refit``    the verified pose's box grown to the observed extent
    12    ``_rest_on_support`` the box's bottom set on the surface under the object
    ====  ===================  ==========================================================

    ``_fit_view`` runs steps 6-9 on one view, ``_verify_views`` those of the ranked views not fitted
    yet and then step 10; ``_coarse_to_fine`` orders step 10 over candidate CADs
    (``verify.refine_candidates``), ``_align_overlapped`` fits candidate CADs in a second thread
    while this one verifies them (``overlap_candidates``, on by default); ``prepare_many`` and
    ``align_prepared`` are ``align_many``'s halves without and with a CAD; ``_result`` turns the instance's state and the kept fit into the
    ``AlignmentResult`` (the only place its diagnostics are composed).
    """

    def __init__(self, config: AlignerConfig | None = None, model: DenseFeaturizer | str | None = None,
                 pool_cache: PoolCache | str | Path | None = None, device: str = "cpu") -> None:
        self.config = config or AlignerConfig()
        if model is None or isinstance(model, (str, Path)):
            from .models.registry import load_featurizer

            model = load_featurizer(None if model is None else str(model), device=device)
        self.model: DenseFeaturizer = model
        if isinstance(pool_cache, PoolCache):
            self.pools = pool_cache
        else:
            root = Path(pool_cache) if pool_cache is not None else default_cache_dir()
            self.pools = PoolCache(root, self.model, self.config.pool)
        self._meshes: dict[str, Mesh] = {}
        # align_candidates: fit the candidates in a second thread while this one verifies them
        # (``_align_overlapped``; the same results either way, so not part of the config)
        self.overlap_candidates = True

    @property
    def config_hash(self) -> str:
        """Hash of the config and the model weights: keys exported predictions."""
        import hashlib

        blob = f"{self.config.config_hash()}:{self.model.weights_hash}".encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    # ------------------------------------------------------------------ public API
    def align(self, observation: Observation, cad: CadLike) -> AlignmentResult:
        """Align ``cad`` to the instance ``observation.mask`` of ``observation.image``."""
        return self.align_many(observation.image, observation.depth, observation.camera,
                               masks=[observation.mask], cads=[cad],
                               detection_scores=[observation.detection_score], up_cam=observation.up_cam)[0]

    def align_many(self, image: np.ndarray, depth: np.ndarray, camera: Camera, *,
                   masks: Sequence[np.ndarray], cads: Sequence[CadLike],
                   detection_scores: Sequence[float] | None = None,
                   up_cam: np.ndarray | None = None) -> list[AlignmentResult]:
        """Align one CAD per instance mask of one image (H,W,3) uint8 with depth (H,W) metres.

        With ``config.pool.crop_margin`` None the whole image is featurised once for all
        instances; otherwise each instance's square crop is featurised. ``up_cam`` (3,): the scene's
        up direction in the camera frame when known (else, with ``verify.render.upright``, it is
        estimated once from the depth map). A frame of more than ``config.max_pixels`` pixels is
        aligned at a reduced resolution (``_within_budget``); the poses need no conversion.
        The same as ``align_prepared(prepare_many(...), cads)``.
        """
        if len(masks) != len(cads):
            raise InputError(f"align_many: {len(masks)} masks but {len(cads)} CADs")
        prepared = self.prepare_many(image, depth, camera, masks=masks, detection_scores=detection_scores,
                                     up_cam=up_cam)
        return self.align_prepared(prepared, cads)

    def prepare_many(self, image: np.ndarray, depth: np.ndarray, camera: Camera, *,
                     masks: Sequence[np.ndarray], detection_scores: Sequence[float] | None = None,
                     up_cam: np.ndarray | None = None) -> PreparedFrame:
        """The part of ``align_many`` that needs no CAD: each instance's steps 1, 3 and 4 and the
        height of the surface under it (step 12), the up estimate and the resizing, once per image.

        It renders nothing and changes no state of the Aligner, so it may run in another thread
        while this Aligner aligns another frame (``predict`` prepares the next frame so); the
        ``PreparedFrame`` it returns is aligned once, by ``align_prepared``."""
        (image, depth, masks, camera), resized = self._within_budget(image, depth, masks, camera)
        scores = list(detection_scores) if detection_scores is not None else [1.0] * len(masks)
        if len(scores) != len(masks):
            raise InputError(f"detection_scores: {len(scores)} scores for {len(masks)} masks")
        if up_cam is None and self._wants_up() and masks:
            up_cam = estimate_up(depth, camera)  # once per image: the scene's up, for the upright prior
        up_support = self._support_up(up_cam, depth, camera) if masks else None
        observations = [Observation(image, depth, m, camera, s, up_cam) for m, s in zip(masks, scores)]
        fmap = None
        fmap_ms = 0.0
        if self.config.pool.crop_margin is None and observations:
            t0 = time.perf_counter()
            import torch

            with torch.no_grad():
                fmap = self.model.feature_maps(observations[0].image, observations[0].depth, observations[0].camera)[0]
            fmap_ms = (time.perf_counter() - t0) * 1e3 / len(observations)
        return PreparedFrame([self._observe(obs, fmap, up_support) for obs in observations], resized, fmap_ms)

    def align_prepared(self, prepared: PreparedFrame, cads: Sequence[CadLike]) -> list[AlignmentResult]:
        """Align one CAD per instance of a ``prepare_many`` result (in its masks' order): the rest
        of ``align_many``. Each instance's times leave out the wait between the two calls."""
        if prepared.used:
            raise InputError("align_prepared: this PreparedFrame was aligned already (prepare the frame again)")
        if len(cads) != len(prepared.seen):
            raise InputError(f"align_prepared: {len(prepared.seen)} prepared instances but {len(cads)} CADs")
        prepared.used = True
        results = []
        for seen, cad in zip(prepared.seen, cads):
            if isinstance(seen, AlignmentResult):
                res = seen
            else:
                seen.timer.exclude()  # the time since it was prepared: other work, or a wait
                res = self._align_cad(seen, self._mesh(cad))
            res.timings_ms["featurize"] = res.timings_ms.get("featurize", 0.0) + prepared.fmap_ms
            res.timings_ms["total"] = res.timings_ms.get("total", 0.0) + prepared.fmap_ms
            results.append(res if prepared.resized is None else dataclasses.replace(res, resized=prepared.resized))
        return results

    def align_candidates(self, observation: Observation, cads: Sequence[CadLike]) -> tuple[list[AlignmentResult], int | None]:
        """Align each of several candidate CADs to one instance and choose the one that explains it.

        The candidates share the observation's lifting, sampling and featurisation (done once); each
        gets its own pool, view selection, fit and verification. The choice is the ``ok`` result with
        the highest verification total (render-and-compare score less its penalties; with
        ``verify.mode`` "points", the point-agreement score; without verification, the fit score);
        ties keep the earlier candidate. With ``verify.refine_candidates`` = n > 0 and more candidates
        than n (render-and-compare), verification is coarse-to-fine (``_coarse_to_fine``). Returns
        the results (in ``cads`` order) and the chosen index (None when no candidate aligned).
        """
        if not cads:
            raise InputError("align_candidates: no candidate CAD")
        obs = observation
        (image, depth, masks, camera), resized = self._within_budget(obs.image, obs.depth, [obs.mask], obs.camera)
        if resized is not None:
            obs = dataclasses.replace(obs, image=image, depth=depth, mask=masks[0], camera=camera)
        if obs.up_cam is None and self._wants_up():
            obs = dataclasses.replace(obs, up_cam=estimate_up(obs.depth, obs.camera))
        seen = self._observe(obs, None, self._support_up(obs.up_cam, obs.depth, obs.camera))
        vcfg = self.config.verify
        render = vcfg.active and vcfg.mode == "render"
        if isinstance(seen, AlignmentResult):
            results = [seen for _ in cads]
        else:
            if render:  # one crop, tolerance and prepared observed points for every candidate
                seen.target = render_target(seen.obs, seen.lifted.X_cam, vcfg.render)
                seen.timer.lap("featurize")
            seen.candidates = len(cads) > 1
            if render and 0 < vcfg.refine_candidates < len(cads):
                results = self._coarse_to_fine(seen, [self._mesh(c) for c in cads], vcfg.refine_candidates)
            elif render and len(cads) > 1 and self.overlap_candidates:
                results = self._align_overlapped(seen, [self._mesh(c) for c in cads])
            else:
                results = [self._align_cad(seen.fork(), self._mesh(c)) for c in cads]
        if resized is not None:
            results = [dataclasses.replace(r, resized=resized) for r in results]
        best, best_key = None, -math.inf
        for i, r in enumerate(results):
            key = candidate_score(r)
            if r.ok and key > best_key:
                best, best_key = i, key
        return results, best

    def pool_for(self, cad: CadLike) -> RenderPool:
        """The (cached) render pool of a CAD."""
        return self.pools.get(self._mesh(cad))

    # ------------------------------------------------------------------ frame, CAD
    def _wants_up(self) -> bool:
        """Whether verification needs the scene's up direction (the upright prior of render mode)."""
        v = self.config.verify
        return v.active and v.mode == "render" and v.render.upright

    def _support_up(self, up_cam: np.ndarray | None, depth: np.ndarray, camera: Camera) -> np.ndarray | None:
        """The scene's up for step 12 (once per image): ``up_cam`` when given, else estimated from
        the depth map (which does not turn on the upright prior); None when step 12 is off."""
        v = self.config.verify
        if not (v.active and v.support.enabled):
            return None
        return up_cam if up_cam is not None else estimate_up(depth, camera)

    def _within_budget(self, image: np.ndarray, depth: np.ndarray, masks: Sequence[np.ndarray],
                       camera: Camera) -> tuple[ResizedFrame, ResizeNote | None]:
        """The frame at the resolution ``config.max_pixels`` allows (``geometry.resize``) and the
        ``ResizeNote`` that says so; the frame itself and None when it is within the budget (or its
        arrays disagree with the camera's size or the types ``Observation`` wants: it refuses them
        in one line)."""
        W, H = camera.width, camera.height
        size = size_within_budget(W, H, self.config.max_pixels)
        image = np.asarray(image)
        valid = (image.shape == (H, W, 3) and image.dtype == np.uint8 and np.shape(depth) == (H, W)
                 and all(np.shape(m) == (H, W) for m in masks))
        if size == (W, H) or not valid:
            return ResizedFrame(image, depth, list(masks), camera), None
        frame = resize_frame(image, np.asarray(depth), masks, camera=camera, width=size[0], height=size[1])
        return frame, ResizeNote((W, H), (int(size[0]), int(size[1])), int(self.config.max_pixels))

    def _mesh(self, cad: CadLike) -> Mesh:
        if isinstance(cad, Mesh):
            return cad
        key = str(Path(cad).resolve())
        if key not in self._meshes:
            self._meshes[key] = load_mesh(cad)
        return self._meshes[key]

    # ------------------------------------------------------------------ per instance: steps 1, 3, 4
    def _observe(self, obs: Observation, fmap: Any, up_support: np.ndarray | None = None) -> _Instance | AlignmentResult:
        """Steps 1, 3 and 4 of one instance (shared by its candidate CADs), and the height of the
        surface under it for step 12 (along ``up_support``, when given); the failure result when
        too few points remain after step 1."""
        inst = _Instance(obs, _Timer(), up_support=up_support)
        inst.lifted = self._lift(inst)
        if inst.lifted.status is not None:
            inst.timer.lap("featurize")
            return self._result(inst, status=inst.lifted.status,
                                message=f"{inst.lifted.n_mask_pixels} mask pixels, {len(inst.lifted.X_cam)} "
                                        "valid points after cleaning")
        inst.support_m = self._support(inst)
        inst.targets, inst.target_pixels = self._sample(inst)
        inst.desc = self._describe(inst, fmap)
        inst.timer.lap("featurize")
        return inst

    def _lift(self, inst: _Instance) -> LiftResult:
        """Step 1: lift the masked depth to camera-frame points and clean them (``lift``)."""
        return lift_and_clean(inst.obs.depth, inst.obs.mask, inst.obs.camera, self.config.lift)

    def _support(self, inst: _Instance) -> float | None:
        """For step 12: the height of the surface under the object along ``inst.up_support``
        (``geometry.support.support_height``), None without an up direction or a surface."""
        if inst.up_support is None:
            return None
        assert inst.lifted is not None
        obs = inst.obs
        return support_height(obs.depth, obs.camera, obs.mask, inst.lifted.X_cam, inst.up_support,
                              **self.config.verify.support.height_kwargs())

    def _sample(self, inst: _Instance) -> tuple[np.ndarray, np.ndarray]:
        """Step 3: the FPS-ordered target points (N,3) camera frame and their pixels (N,2); the
        first ``sampling.n_select`` of that order are themselves an FPS of that size."""
        assert inst.lifted is not None
        order = fps(inst.lifted.X_cam, self.config.sampling.n_target, seed=self.config.sampling.seed)
        return inst.lifted.X_cam[order], inst.lifted.pixels[order]

    def _describe(self, inst: _Instance, fmap: Any) -> np.ndarray:
        """Step 4: descriptors (N,D) float32 at the target pixels, from ``fmap`` when the whole image
        was featurised (``pool.crop_margin`` None), else from the instance's crop."""
        obs, pix = inst.obs, inst.target_pixels
        if fmap is not None:
            import torch

            with torch.no_grad():
                desc = sample_feature_map(fmap, pix, obs.camera.width, obs.camera.height).cpu().numpy()
        else:
            desc = self.model.featurize_points(obs.image, pix, crop_mask=obs.mask, crop_margin=self.config.pool.crop_margin,
                                               depth=obs.depth, camera=obs.camera)
        return np.ascontiguousarray(desc, dtype=np.float32)

    # ------------------------------------------------------------------ per CAD: steps 2, 0, 5, 10
    def _coarse_to_fine(self, seen: _Instance, meshes: Sequence[Mesh], n_full: int) -> list[AlignmentResult]:
        """Verification of candidate CADs, coarse to fine: each candidate's selected view fitted and
        that fit's turns rendered and compared, without refinement (``_align_cad`` ``coarse``); the
        ``n_full`` best by that total (ties: the earlier) then get their other ranked views fitted
        and the whole of step 10. The others keep their coarse result (a lower total than any of the
        ``n_full``, whose full totals can only be higher)."""
        insts, results = [], []
        for m in meshes:  # each fork starts its clock when its own pass starts (``_Timer.fork``)
            insts.append(seen.fork())
            results.append(self._align_cad(insts[-1], m, coarse=True))
        order = sorted(range(len(meshes)), key=lambda i: (-candidate_score(results[i]), i))
        for i in order[:n_full]:
            if insts[i].ranked is not None:  # it reached step 5
                insts[i].timer.exclude()  # the other candidates' time since its coarse pass
                results[i] = self._verify_views(insts[i])
        return results

    def _align_cad(self, inst: _Instance, mesh: Mesh, *, coarse: bool = False) -> AlignmentResult:
        """Steps 2, 0, 5, then 6-9 on the selected view (no verification) or on the ranked views and
        step 10, for one CAD (``coarse``: ``_verify_views`` coarse)."""
        failure = self._load_cad(inst, mesh)
        if failure is not None:
            return failure
        self._fit_ranked(inst, coarse=coarse)
        return self._finish_cad(inst, coarse=coarse)

    def _load_cad(self, inst: _Instance, mesh: Mesh) -> AlignmentResult | None:
        """Steps 2 and 0 for one CAD (a pool not built yet is rendered here): None, or the failure
        result of step 2."""
        inst.mesh = mesh
        failure = self._check_scale(inst)
        if failure is not None:
            return self._result(inst, status="scale_out_of_range", message=failure)
        inst.timer.lap("featurize")
        inst.pool, inst.pool_ms = self._get_pool(inst)
        return None

    def _fit_ranked(self, inst: _Instance, *, coarse: bool = False) -> None:
        """Step 5, then steps 6-9 on the views it ranks (the selected one only without verification
        or when ``coarse``). Renders nothing and touches only ``inst``, so candidates' fits may run
        in another thread (``_align_overlapped``)."""
        inst.ranked = self._select_view(inst)
        inst.timer.lap("render_select")
        self._fit_views(inst, inst.ranked[:1] if coarse or not self.config.verify.active else inst.ranked)

    def _fit_views(self, inst: _Instance, views: Sequence[int]) -> None:
        """Steps 6-9 on each of ``views`` not fitted yet (``inst.fits``)."""
        for v in views:
            if v not in inst.fits:
                inst.fits[v] = self._fit_view(inst, v)

    def _finish_cad(self, inst: _Instance, *, coarse: bool = False) -> AlignmentResult:
        """The result of a CAD whose views are fitted (``_fit_ranked``): the selected view's fit
        without verification, else step 10 (``_verify_views``)."""
        if not self.config.verify.active:
            return self._result(inst, inst.fits[inst.ranked[0]])
        return self._verify_views(inst, coarse=coarse)

    def _align_overlapped(self, seen: _Instance, meshes: Sequence[Mesh]) -> list[AlignmentResult]:
        """Every candidate CAD in full (``_align_cad``), with the candidates' view selection and
        fits (``_fit_ranked``: no rendering) in a second thread, in order, while this thread
        verifies the candidates already fitted (render-and-compare): the same results as one
        candidate after the other, sooner on two cores. Each candidate's stage times are the wall
        time of its own steps (they overlap the other candidates')."""
        from concurrent.futures import ThreadPoolExecutor

        insts: list[_Instance] = []
        results: list[AlignmentResult | None] = []
        for m in meshes:  # steps 2 and 0 here: a pool not built yet renders
            insts.append(seen.fork())
            results.append(self._load_cad(insts[-1], m))

        def fit(inst: _Instance) -> None:
            inst.timer.exclude()  # the wait for its turn
            self._fit_ranked(inst)

        todo = [i for i, r in enumerate(results) if r is None]
        ex = ThreadPoolExecutor(1, thread_name_prefix="sufleca-fit")
        try:
            fitted = {i: ex.submit(fit, insts[i]) for i in todo}
            for i in todo:
                fitted[i].result()
                insts[i].timer.exclude()  # the wait for this thread
                results[i] = self._finish_cad(insts[i])
        finally:
            ex.shutdown(wait=True, cancel_futures=True)
        done = [r for r in results if r is not None]
        assert len(done) == len(meshes)  # every candidate has its result: a failure or its verification
        return done

    def _verify_views(self, inst: _Instance, *, coarse: bool = False) -> AlignmentResult:
        """Steps 6-9 on each ranked view not fitted yet and step 10 over their fits; ``coarse``: the
        selected view only, and render-and-compare without refinement."""
        views = inst.ranked[:1] if coarse else inst.ranked
        self._fit_views(inst, views)
        return self._verify(inst, [inst.fits[v] for v in views], coarse=coarse)

    def _check_scale(self, inst: _Instance) -> str | None:
        """Step 2: the CAD's units must admit a scale the 9D fit may take (e.g. not a CAD in
        millimetres); records the ratio, returns the failure message or None."""
        r = self.config.ransac
        extent = observed_extent(inst.lifted.X_cam)
        ratio = extent / inst.mesh.largest_extent
        inst.scale_ratio = float(ratio)
        if r.min_scale / SCALE_SLACK <= ratio <= r.max_scale * SCALE_SLACK:
            return None
        return (f"the observed object spans {extent:.3g} m but the CAD {inst.mesh.largest_extent:.3g} units: a scale "
                f"near {ratio:.3g} is outside [{r.min_scale:g}, {r.max_scale:g}]; is the CAD in other units "
                "(millimetres: scale it by 0.001)?")

    def _get_pool(self, inst: _Instance) -> tuple[RenderPool, float]:
        """Step 0: the CAD's render pool (built on its first use: offline work, timed apart from
        the stages) and the milliseconds it took."""
        pool = self.pools.get(inst.mesh)
        return pool, inst.timer.exclude()

    def _select_view(self, inst: _Instance) -> list[int]:
        """Step 5: render selection over the pool's views; records the scores and returns the views
        to fit: the selected one, then (with verification) the runners-up by score, ties by index,
        ``verify.n_views`` in all."""
        n_sel = min(self.config.sampling.n_select, len(inst.desc))
        pool = inst.pool
        best, view_scores = select_view(inst.desc[:n_sel], [pool.view(v)[0] for v in range(pool.n_views)])
        inst.view_scores, inst.selected = np.asarray(view_scores), int(best)
        if not self.config.verify.active:
            return [int(best)]
        # stable order: higher score first, ties by the lower index (the same V* as select_view)
        ranked = [int(best)] + [int(v) for v in np.argsort(-np.asarray(view_scores), kind="stable") if v != best]
        return ranked[: min(self.config.verify.n_views, pool.n_views)]

    def _verify(self, inst: _Instance, fits: Sequence[_ViewFit], *, coarse: bool = False) -> AlignmentResult:
        """Step 10: ``verification.verify`` over the fits of the ranked views (the selected view's
        first; ``coarse``: no refinement); the result keeps the correspondence fit the chosen pose
        came from, with the chosen pose (the selected view's fit when no fit succeeded)."""
        cfg = self.config
        vcfg = cfg.verify
        if coarse:
            vcfg = vcfg.replace(render=vcfg.render.replace(refine_top=0))
        elif inst.candidates and vcfg.candidates_min_gain != vcfg.render.refine_min_gain:
            vcfg = vcfg.replace(render=vcfg.render.replace(refine_min_gain=vcfg.candidates_min_gain))
        outcome = verify(vcfg.mode, [FittedView(f.view, f.status, f.T_cam_from_cad) for f in fits],
                         observation=inst.obs, X_obs_cam=inst.lifted.X_cam, mesh=inst.mesh,
                         surface_cad=inst.pool.surface_cad, cfg=vcfg,
                         scale_bounds=(cfg.ransac.min_scale, cfg.ransac.max_scale, cfg.ransac.max_aspect),
                         target=inst.target)
        inst.timer.lap("verify")
        if outcome is None or outcome.view is None:
            return self._result(inst, fits[0], verification=outcome)
        source = next(f for f in fits if f.view == outcome.view)
        pose = self._rest_on_support(inst, self._extent_refit(inst, outcome.T_cam_from_cad))
        return self._result(inst, source, verification=outcome, pose=pose)

    def _extent_refit(self, inst: _Instance, T_cam_from_cad: Transform9D) -> Transform9D:
        """Step 11: the verified pose's box grown to cover the observed extent (``verify.extent``,
        ``geometry.extent.cover_observed_extent``); unchanged when it is disabled."""
        ecfg = self.config.verify.extent
        if not ecfg.enabled:
            return T_cam_from_cad
        return cover_observed_extent(T_cam_from_cad, inst.lifted.X_cam, np.asarray(inst.mesh.bounds),
                                     percentile=ecfg.percentile, max_change=ecfg.max_change)

    def _rest_on_support(self, inst: _Instance, T_cam_from_cad: Transform9D) -> Transform9D:
        """Step 12: the box's bottom set on the surface under the object (``verify.support``,
        ``geometry.support.rest_on_support``); unchanged without a surface or when it is off."""
        if inst.support_m is None:
            return T_cam_from_cad
        assert inst.mesh is not None and inst.lifted is not None and inst.up_support is not None
        return rest_on_support(T_cam_from_cad, np.asarray(inst.mesh.bounds), inst.mesh.up, inst.up_support,
                               inst.support_m, X_obj_cam=inst.lifted.X_cam, **self.config.verify.support.rest_kwargs())

    # ------------------------------------------------------------------ per view: steps 6-9
    def _fit_view(self, inst: _Instance, view: int) -> _ViewFit:
        """Steps 6-9 (matching, filter, RANSAC, fit score) against one view of the pool."""
        cfg = self.config
        corr = self._match(inst, view)
        inst.timer.lap("match")
        if len(corr) < cfg.matcher.min_matches:
            return _ViewFit(view, "too_few_matches", len(corr), corr,
                            message=f"{len(corr)} matches < {cfg.matcher.min_matches}")
        n_matches = len(corr)
        corr, info = self._filter(corr)
        inst.timer.lap("filter")
        if len(corr) < cfg.ransac.sample_size:
            return _ViewFit(view, "too_few_matches", n_matches, corr, filtered=True, filter_info=info,
                            message=f"{len(corr)} correspondences after filtering < {cfg.ransac.sample_size}")
        rr = self._ransac(corr)
        inst.timer.lap("ransac")
        if rr.status != "ok" or rr.T is None:
            return _ViewFit(view, "ransac_failed", n_matches, corr, filtered=True, filter_info=info, ransac=rr,
                            message=rr.message or "no valid hypothesis")
        inliers, score, uncertainty = self._fit_score(corr, rr)
        inst.timer.lap("ransac")
        return _ViewFit(view, "ok", n_matches, corr, filtered=True, filter_info=info, ransac=rr, inliers=inliers,
                        fit_score=score, uncertainty=uncertainty)

    def _match(self, inst: _Instance, view: int) -> Correspondences:
        """Step 6: mutual k-NN (``matcher``) between the target descriptors and at most
        ``n_source_points`` of the view's matching points (an FPS of them, seed ``sampling.seed``:
        the pool's stored order starts elsewhere, so this is not its prefix; computed once per pool
        view, ``RenderPool.match_points``)."""
        cfg = self.config
        src_xyz, src_desc = inst.pool.match_points(view, cfg.n_source_points, cfg.sampling.seed)
        return match(inst.desc, src_desc, inst.targets, src_xyz, cfg.matcher)

    def _filter(self, corr: Correspondences) -> tuple[Correspondences, FilterInfo]:
        """Step 7: scale mode, consensus graph, bounded maximum clique, gate (``filter``)."""
        return filter_correspondences(corr, self.config.filter)

    def _ransac(self, corr: Correspondences) -> RansacResult:
        """Step 8: robust 9D fit with refit (``ransac``). The weights are the similarities (step 6);
        a mutual k-NN pair can have a negative cosine, which carries no weight but must not be an
        error: they are floored at ``MIN_MATCH_WEIGHT``."""
        return ransac_9d(corr.q_cam, corr.p_cad, np.maximum(corr.weights, MIN_MATCH_WEIGHT), self.config.ransac)

    def _fit_score(self, corr: Correspondences, rr: RansacResult
                   ) -> tuple[np.ndarray, float, PoseUncertainty | None]:
        """Step 9: the inliers (len(corr),) bool, the fit score and the pose uncertainty over them."""
        inl = np.asarray(rr.inliers, dtype=bool)
        score = fit_score(corr.p_cad[inl], corr.q_cam[inl], rr.T)
        return inl, float(score), pose_covariance(corr.p_cad[inl], corr.q_cam[inl], rr.T)

    # ------------------------------------------------------------------ the result
    def _diagnostics(self, inst: _Instance, fit: _ViewFit | None) -> dict[str, Any]:
        """``AlignmentResult.diagnostics``: the facts of every step that ran (docs/formats.md)."""
        cfg = self.config
        d: dict[str, Any] = {"matcher": cfg.matcher.method, "filter": cfg.filter.enabled}
        if inst.lifted is not None:
            d.update(n_mask_pixels=int(inst.lifted.n_mask_pixels), n_points=len(inst.lifted.X_cam))
        if inst.scale_ratio is not None:
            d["scale_ratio"] = inst.scale_ratio
        if inst.pool_ms is not None:
            d["pool_ms"] = inst.pool_ms
        if inst.view_scores is not None:
            d["view_scores"] = [float(x) for x in inst.view_scores]
        if inst.support_m is not None:
            d["support_m"] = float(inst.support_m)
        if fit is None:
            return d
        d["n_matches"] = fit.n_matches
        if fit.filtered:
            info = fit.filter_info
            if cfg.filter.enabled and info is not None:
                d.update(scale_mode=None if info.scale is None else float(info.scale),
                         clique_size=int(info.clique_size), clique_exact=bool(info.exact),
                         clique_expansions=int(info.expansions))
            d["n_filtered"] = len(fit.corr)
        if fit.ransac is not None:
            d.update(ransac_iterations=int(fit.ransac.n_iterations), inlier_threshold=float(fit.ransac.threshold))
        return d

    def _result(self, inst: _Instance, fit: _ViewFit | None = None, *, status: str | None = None, message: str = "",
                verification: VerificationOutcome | None = None, pose: Transform9D | None = None) -> AlignmentResult:
        """The ``AlignmentResult`` of the instance: a failure before step 6 (``status``, ``message``),
        or the fit's (its pose, or ``pose`` chosen by ``verification``); stage times up to now."""
        common = {"timings_ms": inst.timer.total(), "config_hash": self.config_hash,
                  "diagnostics": self._diagnostics(inst, fit), "verification": verification}
        if fit is None:
            assert status is not None
            return AlignmentResult(status, message=message, **common)
        if fit.status != "ok":
            return AlignmentResult(fit.status, view=int(fit.view), n_correspondences=len(fit.corr), message=fit.message,
                                   **common)
        assert fit.inliers is not None and fit.T_cam_from_cad is not None
        return AlignmentResult("ok", fit.T_cam_from_cad if pose is None else pose, fit_score=fit.fit_score, view=int(fit.view),
                               n_correspondences=len(fit.corr), n_inliers=int(fit.inliers.sum()),
                               uncertainty=fit.uncertainty,
                               artifacts=AlignmentArtifacts(inst.lifted.X_cam, fit.corr, fit.inliers), **common)
