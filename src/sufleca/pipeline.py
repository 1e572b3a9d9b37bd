"""The Aligner: docs/method.md composed, each stage chosen by ``AlignerConfig``.

::

    depth + mask ──lift/clean──> X_cam ──FPS──> targets ──featurise──> descriptors
    CAD ──render pool (cached)──> 6 views ──render selection──> V* ──match──> correspondences
    ──scale mode / consensus graph / max clique / gate──> filtered ──9D RANSAC + refit──> T, S_fit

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
from .geometry.cleaning import lift_and_clean
from .geometry.fit_score import fit_score, pose_covariance
from .geometry.gravity import estimate_up
from .geometry.resize import ResizedFrame, resize_frame, size_within_budget
from .geometry.sampling import even_subsample, fps
from .geometry.verify import (
    agreement_threshold,
    free_space_violation,
    refine_translation,
    surface_agreement,
    turned_pose,
)
from .matching.consistency import filter_correspondences
from .matching.matchers import match
from .matching.view_selection import select_view
from .models.base import DenseFeaturizer, sample_feature_map
from .pool import PoolCache, RenderPool, default_cache_dir
from .render.mesh import Mesh, load_mesh
from .robust.ransac import ransac_9d
from .types import AlignmentResult, Camera, Observation
from .verification import crop_view, verify_render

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


@dataclasses.dataclass
class _Instance:
    """What the stages after render selection share about one instance: the observation and its CAD
    (mesh, render pool and the pool's views as (select descriptors, match points, match descriptors)),
    the descriptors (N,D) at the FPS-ordered target points q_all (N,3, camera frame), every lifted
    point X_cam (M,3) and the stage timer."""

    obs: Observation
    mesh: Mesh
    pool: RenderPool
    views: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    desc: np.ndarray
    q_all: np.ndarray
    X_cam: np.ndarray
    timer: _Timer


@dataclasses.dataclass
class _Observed:
    """One instance after lifting, sampling and featurisation (shared by candidate CADs): the
    observation, descriptors (N,D) at the FPS-ordered points q_all (N,3), all lifted points X_cam
    (M,3), the diagnostics so far and the timer."""

    obs: Observation
    desc: np.ndarray
    q_all: np.ndarray
    X_cam: np.ndarray
    diag: dict[str, Any]
    timer: _Timer

    def copy(self) -> _Observed:
        """The same observation with its own diagnostics and timer (one per candidate CAD): the
        candidate's total is the shared observation's stage times plus its own, never the time
        spent on the candidates before it."""
        t = _Timer()
        now = time.perf_counter()
        t.ms, t._t0, t._start = dict(self.timer.ms), now, now - sum(self.timer.ms.values()) / 1e3
        return dataclasses.replace(self, diag=dict(self.diag), timer=t)


def candidate_score(result: AlignmentResult) -> float:
    """How well an aligned candidate CAD explains its observation (higher is better; -inf when it did
    not align): the render-and-compare total, else the point-agreement score, else the fit score."""
    if not result.ok:
        return -math.inf
    ver = result.diagnostics.get("verification")
    if isinstance(ver, dict) and ver.get("total") is not None:
        return float(ver["total"])
    if result.diagnostics.get("verify_score") is not None:
        return float(result.diagnostics["verify_score"])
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
                               [observation.mask], [cad], [observation.detection_score],
                               up_cam=observation.up_cam)[0]

    def align_many(self, image: np.ndarray, depth: np.ndarray, camera: Camera,
                   masks: Sequence[np.ndarray], cads: Sequence[CadLike],
                   detection_scores: Sequence[float] | None = None,
                   up_cam: np.ndarray | None = None) -> list[AlignmentResult]:
        """Align one CAD per instance mask of one image (H,W,3) uint8 with depth (H,W) metres.

        With ``config.pool.crop_margin`` None the whole image is featurised once for all
        instances; otherwise each instance's square crop is featurised. ``up_cam`` (3,): the scene's
        up direction in the camera frame when known (else, with ``verify.render.upright``, it is
        estimated once from the depth map). A frame of more than ``config.max_pixels`` pixels is
        aligned at a reduced resolution (``_within_budget``); the poses need no conversion.
        """
        if len(masks) != len(cads):
            raise InputError(f"align_many: {len(masks)} masks but {len(cads)} CADs")
        (image, depth, masks, camera), resized = self._within_budget(image, depth, masks, camera)
        scores = list(detection_scores) if detection_scores is not None else [1.0] * len(masks)
        vcfg = self.config.verify
        if up_cam is None and vcfg.active and vcfg.mode == "render" and vcfg.render.upright and masks:
            up_cam = estimate_up(depth, camera)  # once per image: the scene's up, for the upright prior
        observations = [Observation(image, depth, m, camera, s, up_cam) for m, s in zip(masks, scores)]
        fmap = None
        fmap_ms = 0.0
        if self.config.pool.crop_margin is None and observations:
            t0 = time.perf_counter()
            import torch

            with torch.no_grad():
                fmap = self.model.feature_maps(observations[0].image, observations[0].depth, observations[0].camera)[0]
            fmap_ms = (time.perf_counter() - t0) * 1e3 / len(observations)
        results = []
        for obs, cad in zip(observations, cads):
            res = self._align_one(obs, self._mesh(cad), fmap)
            res.timings_ms["featurize"] = res.timings_ms.get("featurize", 0.0) + fmap_ms
            res.timings_ms["total"] = res.timings_ms.get("total", 0.0) + fmap_ms
            if resized is not None:
                res.diagnostics["resized"] = dict(resized)
            results.append(res)
        return results

    def pool_for(self, cad: CadLike) -> RenderPool:
        """The (cached) render pool of a CAD."""
        return self.pools.get(self._mesh(cad))

    # ------------------------------------------------------------------ stages
    def _within_budget(self, image: np.ndarray, depth: np.ndarray, masks: Sequence[np.ndarray],
                       camera: Camera) -> tuple[ResizedFrame, dict[str, Any] | None]:
        """The frame at the resolution ``config.max_pixels`` allows (``geometry.resize``) and the
        diagnostic ``{"from": [W, H], "to": [W', H'], "max_pixels": N}`` that says so; the frame
        itself and None when it is within the budget (or its arrays disagree with the camera's
        size or the types ``Observation`` wants: it refuses them in one line)."""
        W, H = camera.width, camera.height
        size = size_within_budget(W, H, self.config.max_pixels)
        image = np.asarray(image)
        valid = (image.shape == (H, W, 3) and image.dtype == np.uint8 and np.shape(depth) == (H, W)
                 and all(np.shape(m) == (H, W) for m in masks))
        if size == (W, H) or not valid:
            return ResizedFrame(image, depth, list(masks), camera), None
        frame = resize_frame(image, np.asarray(depth), masks, camera=camera, width=size[0], height=size[1])
        return frame, {"from": [W, H], "to": list(size), "max_pixels": int(self.config.max_pixels)}

    def _mesh(self, cad: CadLike) -> Mesh:
        if isinstance(cad, Mesh):
            return cad
        key = str(Path(cad).resolve())
        if key not in self._meshes:
            self._meshes[key] = load_mesh(cad)
        return self._meshes[key]

    def _fail(self, status: str, message: str, timer: _Timer, diag: dict[str, Any],
              **kw: Any) -> AlignmentResult:
        return AlignmentResult(status, timings_ms=timer.total(), config_hash=self.config_hash,
                               message=message, diagnostics=diag, **kw)

    def align_candidates(self, observation: Observation, cads: Sequence[CadLike]) -> tuple[list[AlignmentResult], int | None]:
        """Align each of several candidate CADs to one instance and choose the one that explains it.

        The candidates share the observation's lifting, sampling and featurisation (done once); each
        gets its own pool, view selection, fit and verification. The choice is the ``ok`` result with
        the highest verification total (render-and-compare score less its penalties; with
        ``verify.mode`` "points", the point-agreement score; without verification, the fit score);
        ties keep the earlier candidate. Returns the results (in ``cads`` order) and the chosen index
        (None when no candidate aligned).
        """
        if not cads:
            raise InputError("align_candidates: no candidate CAD")
        obs = observation
        (image, depth, masks, camera), resized = self._within_budget(obs.image, obs.depth, [obs.mask], obs.camera)
        if resized is not None:
            obs = dataclasses.replace(obs, image=image, depth=depth, mask=masks[0], camera=camera)
        vcfg = self.config.verify
        if obs.up_cam is None and vcfg.active and vcfg.mode == "render" and vcfg.render.upright:
            obs = dataclasses.replace(obs, up_cam=estimate_up(obs.depth, obs.camera))
        seen = self._observe(obs, None)
        results = [seen if isinstance(seen, AlignmentResult) else self._align_observed(seen.copy(), self._mesh(c))
                   for c in cads]
        if resized is not None:
            for r in results:
                r.diagnostics["resized"] = dict(resized)
        best, best_key = None, -math.inf
        for i, r in enumerate(results):
            key = candidate_score(r)
            if r.ok and key > best_key:
                best, best_key = i, key
        return results, best

    def _observe(self, obs: Observation, fmap: Any) -> _Observed | AlignmentResult:
        """Steps 1-3 of one instance: lift and clean the masked depth, FPS, descriptors at the sampled
        pixels (from ``fmap`` when the whole image was featurised, else the instance's crop); or the
        failure result when too few points remain."""
        cfg = self.config
        diag: dict[str, Any] = {"matcher": cfg.matcher.method, "filter": cfg.filter.enabled}
        timer = _Timer()

        # 1. lift masked depth and clean it
        lifted = lift_and_clean(obs.depth, obs.mask, obs.camera, cfg.lift)
        diag["n_mask_pixels"] = int(lifted.n_mask_pixels)
        diag["n_points"] = len(lifted.X_cam)
        if lifted.status is not None:
            timer.lap("featurize")
            return self._fail(lifted.status, f"{lifted.n_mask_pixels} mask pixels, {len(lifted.X_cam)} "
                              "valid points after cleaning", timer, diag)
        # 3. FPS: the first n_select of the FPS order are themselves an FPS of that size
        order = fps(lifted.X_cam, cfg.sampling.n_target, seed=cfg.sampling.seed)
        q_all = lifted.X_cam[order]
        pix = lifted.pixels[order]
        # 2. descriptors at the sampled pixels
        if fmap is not None:
            import torch

            with torch.no_grad():
                desc = sample_feature_map(fmap, pix, obs.camera.width, obs.camera.height).cpu().numpy()
        else:
            desc = self.model.featurize_points(obs.image, pix, crop_mask=obs.mask,
                                               crop_margin=cfg.pool.crop_margin, depth=obs.depth, camera=obs.camera)
        timer.lap("featurize")
        return _Observed(obs, np.ascontiguousarray(desc, dtype=np.float32), q_all, lifted.X_cam, diag, timer)

    def _align_one(self, obs: Observation, mesh: Mesh, fmap: Any) -> AlignmentResult:
        seen = self._observe(obs, fmap)
        return seen if isinstance(seen, AlignmentResult) else self._align_observed(seen, mesh)

    def _align_observed(self, seen: _Observed, mesh: Mesh) -> AlignmentResult:
        """Steps 4-12 for one CAD: unit check, pool, render selection, fit(s) and verification."""
        cfg = self.config
        obs, diag, timer, X_cam = seen.obs, seen.diag, seen.timer, seen.X_cam
        # the CAD's units must admit a scale the 9D fit may take (e.g. not a CAD in millimetres)
        ratio = observed_extent(X_cam) / mesh.largest_extent
        diag["scale_ratio"] = float(ratio)
        if not (cfg.ransac.min_scale / SCALE_SLACK <= ratio <= cfg.ransac.max_scale * SCALE_SLACK):
            return self._fail("scale_out_of_range", f"the observed object spans {observed_extent(X_cam):.3g} m "
                              f"but the CAD {mesh.largest_extent:.3g} units: a scale near {ratio:.3g} is outside "
                              f"[{cfg.ransac.min_scale:g}, {cfg.ransac.max_scale:g}]; is the CAD in other units "
                              "(millimetres: scale it by 0.001)?", timer, diag)
        # the render pool (built on a CAD's first use) is offline work: timed apart from the stages
        timer.lap("featurize")
        pool = self.pools.get(mesh)
        diag["pool_ms"] = timer.exclude()

        # 4. render selection over the pool's views (and, with verify.n_views > 1, the runners-up)
        desc = seen.desc
        n_sel = min(cfg.sampling.n_select, len(desc))
        views = [pool.view(v) for v in range(pool.n_views)]
        best, view_scores = select_view(desc[:n_sel], [v[0] for v in views])
        diag["view_scores"] = [float(x) for x in view_scores]
        timer.lap("render_select")
        inst = _Instance(obs, mesh, pool, views, desc, seen.q_all, X_cam, timer)
        if not cfg.verify.active:
            return self._fit_view(inst, best, diag)
        # stable order: higher score first, ties by the lower index (the same V* as select_view)
        ranked = [best] + [int(v) for v in np.argsort(-np.asarray(view_scores), kind="stable") if v != best]
        ranked = ranked[: min(cfg.verify.n_views, len(views))]
        if cfg.verify.mode == "render":
            return self._verify_render(inst, ranked, diag)
        return self._verify_points(inst, ranked, diag)

    def _verify_render(self, inst: _Instance, ranked: Sequence[int], diag: dict[str, Any]) -> AlignmentResult:
        """Fit the ranked views, then keep the render-and-compare choice among their turned and refined
        poses (``verification.verify_render``); ``result.diagnostics["verification"]`` says what won."""
        rcfg = self.config.verify.render
        fits = [self._fit_view(inst, v, dict(diag)) for v in ranked]
        ok = [(v, r) for v, r in zip(ranked, fits) if r.status == "ok" and r.T_cam_from_cad is not None]
        if not ok:
            inst.timer.lap("verify")
            out = fits[0]
            out.timings_ms = inst.timer.total()
            return out
        view = crop_view(inst.obs.mask, inst.obs.depth, inst.obs.camera, rcfg.size, rcfg.crop_margin)
        r = self.config.ransac
        up = inst.obs.up_cam  # given, or estimated per image by align_many when rcfg.upright
        outcome = verify_render(inst.mesh, [(v, res.T_cam_from_cad) for v, res in ok], view, inst.X_cam, rcfg,
                                (r.min_scale, r.max_scale, r.max_aspect), up_cam=up)
        assert outcome is not None
        source = dict(ok)[outcome.chosen.view]  # the correspondence fit the chosen pose came from
        out = dataclasses.replace(source, T_cam_from_cad=outcome.T_cam_from_cad, diagnostics=dict(source.diagnostics))
        out.diagnostics["verification"] = outcome.to_dict()
        out.diagnostics["confident"] = outcome.confident
        out.diagnostics["turn_deg"] = outcome.chosen.turn_deg
        out.diagnostics["verified_views"] = [{"view": int(v), "status": res.status} for v, res in zip(ranked, fits)]
        inst.timer.lap("verify")
        out.timings_ms = inst.timer.total()
        return out

    def _verify_points(self, inst: _Instance, ranked: Sequence[int], diag: dict[str, Any]) -> AlignmentResult:
        """Fit the ranked views, try each pose's ``verify.turns`` turns about up, and keep the
        hypothesis with the best point-agreement score (``VerifyConfig``, mode "points"); the best
        view's own pose stands unless another scores higher by more than ``verify.margin``."""
        vcfg = self.config.verify
        timer, X_cam, obs = inst.timer, inst.X_cam, inst.obs
        surface = inst.pool.surface_cad
        lo, hi = surface.min(axis=0), surface.max(axis=0)
        # even subsamples: the scores are fractions, the refinement a mean offset
        surface = even_subsample(surface, vcfg.max_surface_points)
        tau = agreement_threshold(X_cam, vcfg.tau_rel, vcfg.tau_min)
        X_ver = even_subsample(X_cam, vcfg.max_observed_points)
        step = 4 // vcfg.turns
        first: AlignmentResult | None = None
        chosen: AlignmentResult | None = None
        tried = []
        for v in ranked:
            res = self._fit_view(inst, v, dict(diag))
            first = first or res
            if res.status != "ok" or res.T_cam_from_cad is None:
                tried.append({"view": int(v), "status": res.status, "agreement": None})
                timer.lap("verify")
                continue
            for k in range(0, 4, step):
                T = turned_pose(res.T_cam_from_cad, k, lo, hi, inst.mesh.up)
                if vcfg.refine_iters > 0:
                    T = refine_translation(X_ver, surface, T, tau, vcfg.refine_iters)
                agree = surface_agreement(X_ver, surface, T, tau)
                score = agree
                violation = None
                if vcfg.free_space_weight > 0:
                    violation = free_space_violation(obs.depth, obs.camera, surface, T, tau)
                    score -= vcfg.free_space_weight * violation
                tried.append({"view": int(v), "status": res.status, "turn_deg": 90 * k, "agreement": agree,
                              "free_space": violation, "score": score})
                # the better-scored view's pose stands unless another explains clearly more
                if chosen is None or score > chosen.diagnostics["verify_score"] + vcfg.margin:
                    chosen = dataclasses.replace(res, T_cam_from_cad=T, diagnostics=dict(res.diagnostics))
                    chosen.diagnostics.update({"agreement": agree, "verify_score": score, "turn_deg": 90 * k})
            timer.lap("verify")
        out = chosen if chosen is not None else first
        assert out is not None
        out.diagnostics["verify"] = tried
        out.diagnostics["verify_tau"] = tau
        out.timings_ms = timer.total()
        return out

    def _fit_view(self, inst: _Instance, view: int, diag: dict[str, Any]) -> AlignmentResult:
        """Steps 5-11 (matching, filter, RANSAC, fit score) against one view of the pool."""
        cfg = self.config
        best, timer, desc, q_all, X_cam = view, inst.timer, inst.desc, inst.q_all, inst.X_cam
        # 5. matching against (at most n_source_points FPS points of) the chosen view
        _, src_xyz, src_desc = inst.views[best]
        if len(src_xyz) > cfg.n_source_points:
            keep = fps(src_xyz, cfg.n_source_points, seed=cfg.sampling.seed)
            src_xyz, src_desc = src_xyz[keep], src_desc[keep]
        corr = match(desc, src_desc, q_all, src_xyz, cfg.matcher)
        diag["n_matches"] = len(corr)
        timer.lap("match")
        if len(corr) < cfg.matcher.min_matches:
            return self._fail("too_few_matches", f"{len(corr)} matches < {cfg.matcher.min_matches}",
                              timer, diag, view=best, n_correspondences=len(corr))

        # 6-9. scale mode, consensus graph, bounded maximum clique, gate
        corr, info = filter_correspondences(corr, cfg.filter)
        if cfg.filter.enabled:
            diag.update({"scale_mode": None if info.scale is None else float(info.scale),
                         "clique_size": int(info.clique_size), "clique_exact": bool(info.exact),
                         "clique_expansions": int(info.expansions)})
        diag["n_filtered"] = len(corr)
        timer.lap("filter")
        if len(corr) < cfg.ransac.sample_size:
            return self._fail("too_few_matches", f"{len(corr)} correspondences after filtering < "
                              f"{cfg.ransac.sample_size}", timer, diag, view=best, n_correspondences=len(corr))

        # 10. robust 9D fit with refit
        # weights = similarities (docs/method.md step 6); a mutual k-NN pair can have a negative cosine, which
        # carries no weight but must not be an error: floor them at a tiny positive weight
        rr = ransac_9d(corr.q_cam, corr.p_cad, np.maximum(corr.weights, MIN_MATCH_WEIGHT), cfg.ransac)
        diag.update({"ransac_iterations": int(rr.n_iterations), "inlier_threshold": float(rr.threshold)})
        timer.lap("ransac")
        if rr.status != "ok" or rr.T is None:
            return self._fail("ransac_failed", rr.message or "no valid hypothesis", timer, diag, view=best,
                              n_correspondences=len(corr))

        # 11. fit score over the inliers
        inl = np.asarray(rr.inliers, dtype=bool)
        score = fit_score(corr.p_cad[inl], corr.q_cam[inl], rr.T)
        uncertainty = pose_covariance(corr.p_cad[inl], corr.q_cam[inl], rr.T)
        diag["correspondences"] = corr
        diag["inliers"] = inl
        diag["X_cam"] = X_cam
        timer.lap("ransac")
        return AlignmentResult("ok", rr.T, fit_score=float(score), view=int(best), n_correspondences=len(corr),
                               n_inliers=int(inl.sum()), timings_ms=timer.total(),
                               config_hash=self.config_hash, diagnostics=diag, uncertainty=uncertainty)
