"""The fusion stage's settings (docs/fusion.md lists each constant and why it has its value)."""

from __future__ import annotations

import dataclasses

from ..config import ConfigBase, RenderCompareConfig, check_field

PLACEMENTS = ("joint", "mean")
MEMBER_WEIGHTS = ("verified", "detector")


@dataclasses.dataclass(frozen=True)
class FusionConfig(ConfigBase):
    """Multi-view fusion of per-frame alignments into one pose per object.

    Association (``associate``): a detection joins an object of its class seen in other frames when,
    placed jointly with the object's members, its corrected centre lies within ``assoc_perp_m`` of
    the joint centre and its depth-scale factor within ``[1/assoc_depth_ratio, assoc_depth_ratio]``.
    Vote (``vote``): the rotation most members agree with within ``vote_deg`` (under the CAD's
    symmetry about its up axis ``up_cad``) wins; its agreeing members are averaged.
    Placement (``place``): the object's world centre and one depth-scale factor per frame, by
    weighted least squares with a residual scale ``sigma_position_m`` per member and a prior
    ``N(1, sigma_depth_scale)`` on each factor, Huber-reweighted (``huber``, in sigmas) over
    ``irls_iterations`` rounds. ``placement = "mean"`` (an ablation: the vote alone) takes the weighted
    mean of the agreeing members' centres and scales instead, every factor 1.
    ``confident_support``: an object is confident when the members that agree with its rotation
    carry at least this share of its total weight and there are two of them or more.
    Weights (``member_weight``): ``"verified"`` = detector score x the frame's verification score
    (``verify_score``, at least ``min_verify_score``) x ``unconfident_weight`` when the frame's
    verification flagged the pose not confident (a CSV without those columns: the detector score);
    ``"detector"`` = the detector score alone.
    Refinement (``refine``, ``fusion.refine``): the fused pose of an object of two agreeing members
    or more, refined against all their frames by render-and-compare (``render``: the crop, depth
    tolerance, score weights and confidence thresholds of single-view verification) over
    ``refine_rounds`` renders with ``refine_icp_steps`` Gauss-Newton steps each (with
    ``refine_depth_scales``, each frame's depth scale re-estimated too; ``fusion.refine``); a refined object is
    confident when, besides the support, its frames' mean depth agreement reaches
    ``render.confident_depth`` and their mean free-space share stays within
    ``render.confident_free_space``.
    """

    assoc_perp_m: float = 0.35
    assoc_depth_ratio: float = 1.6
    vote_deg: float = 20.0
    up_cad: tuple[float, float, float] = (0.0, 1.0, 0.0)
    placement: str = "joint"  # "joint" (centre and per-frame depth scales) or "mean"
    sigma_position_m: float = 0.05
    sigma_depth_scale: float = 0.15
    huber: float = 2.0
    irls_iterations: int = 5
    confident_support: float = 0.5
    member_weight: str = "verified"
    min_verify_score: float = 0.05
    unconfident_weight: float = 0.5
    refine: bool = False
    refine_rounds: int = 6
    refine_icp_steps: int = 2
    refine_depth_scales: bool = True
    render: RenderCompareConfig = dataclasses.field(default_factory=RenderCompareConfig)

    def __post_init__(self) -> None:
        n = type(self).__name__
        for name in ("assoc_perp_m", "vote_deg", "sigma_position_m", "sigma_depth_scale", "huber"):
            check_field(float(getattr(self, name)) > 0, n, name, getattr(self, name), "must be > 0")
        check_field(self.placement in PLACEMENTS, n, "placement", self.placement, f"must be one of {PLACEMENTS}")
        check_field(self.member_weight in MEMBER_WEIGHTS, n, "member_weight", self.member_weight,
                    f"must be one of {MEMBER_WEIGHTS}")
        check_field(float(self.min_verify_score) > 0, n, "min_verify_score", self.min_verify_score, "must be > 0")
        check_field(0 < self.unconfident_weight <= 1, n, "unconfident_weight", self.unconfident_weight,
                    "must lie in (0, 1]")
        for name in ("refine_rounds", "refine_icp_steps"):
            v = getattr(self, name)
            check_field(int(v) == v and v >= 1, n, name, v, "must be an integer >= 1")
        check_field(self.assoc_depth_ratio >= 1, n, "assoc_depth_ratio", self.assoc_depth_ratio, "must be >= 1")
        check_field(int(self.irls_iterations) == self.irls_iterations and self.irls_iterations >= 1, n,
                    "irls_iterations", self.irls_iterations, "must be an integer >= 1")
        check_field(0 <= self.confident_support <= 1, n, "confident_support", self.confident_support,
                    "must lie in [0, 1]")
        check_field(len(self.up_cad) == 3 and sum(float(x) ** 2 for x in self.up_cad) > 0, n, "up_cad", self.up_cad,
                    "must be a nonzero 3-vector")
