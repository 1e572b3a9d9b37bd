"""Point-agreement verification (``verify.mode: points``, docs/method.md step 10b).

Each successful correspondence fit gives one hypothesis per turn about the CAD's up axis
(``geometry.verify.turned_pose``), optionally moved by translation-only ICP onto the observed
points (``refine_translation``); each scores ``agreement - free_space_weight * violation``
(``surface_agreement``, ``free_space_violation``) and the best-ranked view's own pose stands unless
another scores higher by more than ``margin`` (``PointAgreementConfig``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..config import PointAgreementConfig
from ..geometry.sampling import even_subsample
from ..geometry.verify import (
    agreement_threshold,
    free_space_violation,
    refine_translation,
    surface_agreement,
    turned_pose,
)
from ..types import Camera, Transform9D
from .fits import FittedView


@dataclasses.dataclass(frozen=True)
class PointHypothesis:
    """One scored hypothesis: the view its fit came from, its turn (degrees), its pose, the share of
    observed points it explains (``agreement``), the share of its surface in free space
    (``free_space``, None when ``free_space_weight`` is 0) and ``score``."""

    view: int
    turn_deg: int
    T_cam_from_cad: Transform9D
    agreement: float
    free_space: float | None
    score: float

    def to_dict(self) -> dict[str, Any]:
        return {"view": int(self.view), "status": "ok", "turn_deg": int(self.turn_deg), "agreement": self.agreement,
                "free_space": self.free_space, "score": self.score}


@dataclasses.dataclass(frozen=True)
class PointsOutcome:
    """What point agreement chose (``types.VerificationOutcome``): ``chosen`` (None when no fit
    succeeded), every entry tried in order (a hypothesis, or the ``FittedView`` of a failed fit)
    and the agreement threshold ``tau`` (metres)."""

    chosen: PointHypothesis | None
    tried: tuple[PointHypothesis | FittedView, ...]
    tau: float
    mode: str = dataclasses.field(default="points", init=False)

    @property
    def view(self) -> int | None:
        return None if self.chosen is None else self.chosen.view

    @property
    def T_cam_from_cad(self) -> Transform9D | None:
        return None if self.chosen is None else self.chosen.T_cam_from_cad

    @property
    def confident(self) -> bool | None:
        return None  # point agreement gives no verdict

    @property
    def choice_score(self) -> float | None:
        return None if self.chosen is None else self.chosen.score

    def json_block(self) -> dict[str, Any] | None:
        return None  # result.json's ``verification`` block is render-and-compare's

    def json_diagnostics(self) -> dict[str, Any]:
        """``agreement``, ``verify_score``, ``turn_deg`` of the kept hypothesis (when there is one),
        ``verify`` (every entry tried) and ``verify_tau``."""
        out: dict[str, Any] = {}
        if self.chosen is not None:
            out.update({"agreement": self.chosen.agreement, "verify_score": self.chosen.score,
                        "turn_deg": self.chosen.turn_deg})
        out["verify"] = [e.to_dict() if isinstance(e, PointHypothesis)
                         else {"view": int(e.view), "status": e.status, "agreement": None} for e in self.tried]
        out["verify_tau"] = self.tau
        return out


def verify_points(fits: Sequence[FittedView], X_obs_cam: np.ndarray, *, surface_cad: np.ndarray, depth: np.ndarray,
                  camera: Camera, up_cad: np.ndarray, cfg: PointAgreementConfig) -> PointsOutcome:
    """Choose among the turned (and translation-refined) correspondence fits by point agreement.

    fits: one per ranked view, best first (failed ones are recorded, not scored). X_obs_cam: (N,3)
    lifted points, camera frame. surface_cad: (M,3) CAD surface samples (the pool's point maps),
    CAD frame; their box is the one the turns keep in place. depth: (H,W) metres of ``camera``'s
    image, 0 = invalid. up_cad: (3,) the CAD's up axis (``Mesh.up``). Scores use even subsamples of
    at most ``cfg.max_surface_points`` / ``cfg.max_observed_points`` (the scores are fractions, the
    refinement a mean offset). A hypothesis replaces the current choice only when it scores higher
    by more than ``cfg.margin``. Deterministic.
    """
    lo, hi = surface_cad.min(axis=0), surface_cad.max(axis=0)
    surface = even_subsample(surface_cad, cfg.max_surface_points)
    tau = agreement_threshold(X_obs_cam, cfg.tau_rel, cfg.tau_min)
    X_ver = even_subsample(X_obs_cam, cfg.max_observed_points)
    tried: list[PointHypothesis | FittedView] = []
    chosen: PointHypothesis | None = None
    for fit in fits:
        if not fit.ok:
            tried.append(fit)
            continue
        assert fit.T_cam_from_cad is not None
        for k in range(0, 4, 4 // cfg.turns):
            T = turned_pose(fit.T_cam_from_cad, k, lo_cad=lo, hi_cad=hi, up_cad=up_cad)
            if cfg.refine_iters > 0:
                T = refine_translation(X_ver, surface, T, tau=tau, iters=cfg.refine_iters)
            agree = surface_agreement(X_ver, surface, T, tau)
            score, violation = agree, None
            if cfg.free_space_weight > 0:
                violation = free_space_violation(depth, camera, surface, T_cam_from_cad=T, tau=tau)
                score -= cfg.free_space_weight * violation
            hyp = PointHypothesis(int(fit.view), 90 * k, T, agree, violation, score)
            tried.append(hyp)
            # the better-scored view's pose stands unless another explains clearly more
            if chosen is None or score > chosen.score + cfg.margin:
                chosen = hyp
    return PointsOutcome(chosen, tuple(tried), tau)
