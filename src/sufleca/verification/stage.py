"""Render-and-compare verification (``verify.mode: render``, docs/method.md step 10a): hypotheses ->
render scores -> refinement -> choice."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..config import RenderCompareConfig
from ..geometry.gravity import tilt_deg, upright_pose
from ..geometry.sampling import even_subsample
from ..geometry.verify import agreement_threshold, turned_pose
from ..render.mesh import Mesh
from ..render.renderer import RenderOutput
from ..types import Transform9D
from .crop import CropView
from .fits import FittedView
from .refine import ObservedPoints, refine_pose
from .scoring import RenderScore, score_pose


@dataclasses.dataclass(frozen=True)
class Hypothesis:
    """One candidate pose: the pool view whose fit it came from, its turn about up (degrees), and
    its render score; ``total`` adds the anisotropy penalty."""

    view: int
    turn_deg: int
    T_cam_from_cad: Transform9D
    score: RenderScore
    total: float
    upright: bool = False
    tilt_deg: float | None = None
    render: RenderOutput | None = dataclasses.field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        return {"view": int(self.view), "turn_deg": int(self.turn_deg), "upright": bool(self.upright),
                "tilt_deg": None if self.tilt_deg is None else round(self.tilt_deg, 3),
                "total": None if not math.isfinite(self.total) else round(self.total, 6), **self.score.to_dict()}


@dataclasses.dataclass(frozen=True)
class RenderOutcome:
    """What render-and-compare chose (``types.VerificationOutcome``): the hypothesis, its refined
    pose and score (``total``: the score less the penalties), what it took, and every fitted view
    with its status (``fitted``, best-ranked first; empty when called without them)."""

    chosen: Hypothesis
    T_cam_from_cad: Transform9D
    score: RenderScore
    total: float
    refine_steps: int
    n_renders: int
    tau: float
    confident: bool
    hypotheses: tuple[Hypothesis, ...]
    up_cam: np.ndarray | None = None
    fitted: tuple[FittedView, ...] = ()
    mode: str = dataclasses.field(default="render", init=False)

    @property
    def view(self) -> int:
        return int(self.chosen.view)

    @property
    def choice_score(self) -> float | None:
        """``total`` as ``result.json`` writes it (6 decimals; None when not finite), so that a
        choice made again from ``result.json`` agrees with the one made here."""
        return None if not math.isfinite(self.total) else round(self.total, 6)

    def json_block(self) -> dict[str, Any]:
        """``result.json``'s top-level ``verification`` object: ``to_dict``."""
        return self.to_dict()

    def json_diagnostics(self) -> dict[str, Any]:
        """``turn_deg`` of the chosen pose and ``verified_views`` (each fitted view with its status)."""
        return {"turn_deg": self.chosen.turn_deg,
                "verified_views": [{"view": int(f.view), "status": f.status} for f in self.fitted]}

    def to_dict(self) -> dict[str, Any]:
        """The ``verification`` block of ``result.json``."""
        return {"mode": "render", "view": int(self.chosen.view), "turn_deg": int(self.chosen.turn_deg),
                "upright": bool(self.chosen.upright),
                "up_cam": None if self.up_cam is None else [round(float(x), 6) for x in self.up_cam],
                **self.score.to_dict(), "total": None if not math.isfinite(self.total) else round(self.total, 6),
                "before_refinement": self.chosen.score.to_dict(), "refine_steps": int(self.refine_steps),
                "n_renders": int(self.n_renders), "tau_m": round(self.tau, 6), "confident": bool(self.confident),
                "hypotheses": [h.to_dict() for h in self.hypotheses]}


def anisotropy(s: np.ndarray) -> float:
    """``log(max s / min s)`` of a per-axis scale (3,): 0 for a uniformly scaled CAD."""
    s = np.asarray(s, dtype=np.float64)
    return float(np.log(s.max() / s.min())) if s.min() > 0 else math.inf


def _weights(cfg: RenderCompareConfig) -> tuple[float, float, float]:
    return cfg.depth_weight, cfg.silhouette_weight, cfg.free_space_weight


@dataclasses.dataclass(frozen=True)
class RenderTarget:
    """What render-and-compare holds every pose of one observation against, whatever the CAD: the
    crop ``view``, the depth tolerance ``tau`` (m, ``geometry.verify.agreement_threshold`` of the
    lifted points) and the refinement's observed points (an even subsample of at most
    ``max_observed_points``) prepared for pairing (``observed``). Candidate CADs of one instance
    share it (``entry.render_target``)."""

    view: CropView
    tau: float
    observed: ObservedPoints


def target_of(view: CropView, X_obs_cam: np.ndarray, cfg: RenderCompareConfig) -> RenderTarget:
    """The ``RenderTarget`` of lifted points ``X_obs_cam`` (N,3) camera frame seen in ``view``."""
    X = np.asarray(X_obs_cam, dtype=np.float64)
    tau = agreement_threshold(X, cfg.tau_rel, cfg.tau_min)
    return RenderTarget(view, tau, ObservedPoints.of(even_subsample(X, cfg.max_observed_points), view))


@dataclasses.dataclass(frozen=True)
class _Penalty:
    """What a hypothesis's total loses: anisotropy, tilt, and the margin of a turned pose (the
    correspondence fit's own orientation is preferred)."""

    cfg: RenderCompareConfig
    up_cad: np.ndarray
    up_cam: np.ndarray | None

    def __call__(self, T: Transform9D, turned: bool) -> tuple[float, float | None]:
        """The penalty of pose ``T`` and its tilt (None without ``up_cam``)."""
        cfg = self.cfg
        tilt = None if self.up_cam is None else tilt_deg(T, self.up_cad, self.up_cam)
        return (cfg.anisotropy_weight * anisotropy(T.s) + (0.0 if tilt is None else cfg.tilt_weight * tilt / 90.0)
                + (cfg.turn_margin if turned else 0.0)), tilt


def _hypotheses(mesh: Mesh, fits: Sequence[tuple[int, Transform9D]], target: RenderTarget, cfg: RenderCompareConfig,
                penalty: _Penalty) -> list[Hypothesis]:
    """Every fit (and, with ``up_cam``, its upright tilt) turned, rendered and scored."""
    lo, hi = mesh.bounds
    up_cam = penalty.up_cam
    bases = [(v, T, False) for v, T in fits]
    if up_cam is not None:
        bases += [(v, upright_pose(T, mesh.up, up_cam, (lo + hi) / 2), True) for v, T in fits
                  if tilt_deg(T, mesh.up, up_cam) > 1.0]
    hyps: list[Hypothesis] = []
    for v, T, upright in bases:
        for k in range(0, 4, 4 // cfg.turns):
            Tk = turned_pose(T, k, lo_cad=lo, hi_cad=hi, up_cad=mesh.up)
            sc, out = score_pose(mesh, Tk, target.view, tau=target.tau, weights=_weights(cfg))
            pen, tilt = penalty(Tk, k != 0)
            hyps.append(Hypothesis(int(v), 90 * k, Tk, sc, sc.score - pen, upright, tilt, out))
    return hyps


def verify_render(mesh: Mesh, fits: Sequence[tuple[int, Transform9D]], view: CropView, *, X_obs_cam: np.ndarray,
                  cfg: RenderCompareConfig, scale_bounds: tuple[float, float, float],
                  up_cam: np.ndarray | None = None, target: RenderTarget | None = None) -> RenderOutcome | None:
    """Choose among the turned correspondence fits by render-and-compare, refine the best few.

    fits: (pool view, ``T_cam_from_cad``) of each successful fit, best-ranked view first; view: the
    observation's ``CropView``; X_obs_cam: (N,3) lifted points, camera frame; scale_bounds: (min
    scale, max scale, max aspect) a refined pose must keep; target: ``target_of(view, X_obs_cam,
    cfg)`` when the caller has it (candidate CADs of one observation). Every fit is
    turned by ``k * 360 / cfg.turns`` degrees about ``mesh.up`` (``geometry.verify.turned_pose``),
    rendered and scored (``scoring``); the ``cfg.refine_top`` best by total score with distinct
    scores (turns of a symmetric shape render alike) are refined (``refine.refine_pose``) and the
    best total wins. Ties keep the earlier hypothesis (the best view's own pose first). With
    ``up_cam`` (the scene's up, camera frame) every fit also comes tilted upright
    (``geometry.gravity.upright_pose``) and every total loses ``cfg.tilt_weight * tilt / 90``.
    Returns None when there is no fit. Deterministic.
    """
    if not fits:
        return None
    target = target if target is not None else target_of(view, X_obs_cam, cfg)
    penalty = _Penalty(cfg, mesh.up, up_cam)
    hyps = _hypotheses(mesh, fits, target, cfg, penalty)
    n_renders = len(hyps)
    order = sorted(range(len(hyps)), key=lambda i: (-hyps[i].total, i))  # stable: earlier wins ties
    best_i = order[0]
    best_T, best_score, best_total, best_steps = hyps[best_i].T_cam_from_cad, hyps[best_i].score, \
        hyps[best_i].total, 0
    if cfg.refine_rounds > 0:
        refined: list[float] = []
        for i in order:
            if len(refined) >= cfg.refine_top:
                break
            h = hyps[i]
            # a turn of a symmetric box renders the very same depth: refine each distinct render once
            if h.score.failed or any(abs(h.total - t) < 1e-6 for t in refined):
                continue
            refined.append(h.total)
            ref = refine_pose(mesh, h.T_cam_from_cad, h.score, start_render=h.render, view=target.view,
                              X_obs_cam=target.observed.X, tau=target.tau, weights=_weights(cfg),
                              rounds=cfg.refine_rounds, icp_steps=cfg.icp_steps, scale_bounds=scale_bounds,
                              observed=target.observed, min_gain=cfg.refine_min_gain)
            n_renders += ref.renders
            total = ref.score.score - penalty(ref.T_cam_from_cad, h.turn_deg != 0)[0]
            if total > best_total + 1e-9:
                best_i, best_T, best_score, best_total, best_steps = i, ref.T_cam_from_cad, ref.score, total, ref.steps
    confident = (not best_score.failed and best_score.depth_agreement >= cfg.confident_depth
                 and best_score.free_space <= cfg.confident_free_space)
    kept = tuple(dataclasses.replace(h, render=None) for h in hyps)
    return RenderOutcome(kept[best_i], best_T, best_score, best_total, best_steps, n_renders, target.tau,
                         confident, kept, None if up_cam is None else np.asarray(up_cam, dtype=np.float64))
