"""The fusion stage's settings (docs/fusion.md lists each constant and why it has its value)."""

from __future__ import annotations

import dataclasses

from ..config import ConfigBase
from ..errors import ConfigError

PLACEMENTS = ("joint", "mean")


@dataclasses.dataclass(frozen=True)
class FusionConfig(ConfigBase):
    """Multi-view fusion of per-frame alignments into one pose per object.

    Association (``associate``): a detection joins an object of its class seen in other frames when
    the object's centre lies within ``assoc_perp_m`` of the detection's viewing ray (the line from its
    camera through its fitted centre: exact in direction whatever the depth scale) and its distance
    along the ray is within a factor ``assoc_depth_ratio`` of the detection's own (the depth scale
    may be off by that much).
    Vote (``vote``): the rotation most members agree with within ``vote_deg`` (under the CAD's
    symmetry about its up axis ``up_cad``) wins; its agreeing members are averaged.
    Placement (``place``): the object's world centre and one depth-scale factor per frame, by
    weighted least squares with a residual scale ``sigma_position_m`` per member and a prior
    ``N(1, sigma_depth_scale)`` on each factor, Huber-reweighted (``huber``, in sigmas) over
    ``irls_iterations`` rounds. ``placement = "mean"`` (an ablation: the vote alone) takes the weighted
    mean of the agreeing members' centres and scales instead, every factor 1.
    ``confident_support``: an object is confident when the members that agree with its rotation
    carry at least this share of its total weight and there are two of them or more.
    """

    assoc_perp_m: float = 0.25
    assoc_depth_ratio: float = 1.35
    vote_deg: float = 20.0
    up_cad: tuple[float, float, float] = (0.0, 1.0, 0.0)
    placement: str = "joint"  # "joint" (centre and per-frame depth scales) or "mean"
    sigma_position_m: float = 0.05
    sigma_depth_scale: float = 0.15
    huber: float = 2.0
    irls_iterations: int = 5
    confident_support: float = 0.5

    def __post_init__(self) -> None:
        n = type(self).__name__
        positive = ("assoc_perp_m", "vote_deg", "sigma_position_m", "sigma_depth_scale", "huber")
        for name in positive:
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"{n}.{name}={getattr(self, name)!r}: must be > 0")
        if self.placement not in PLACEMENTS:
            raise ConfigError(f"{n}.placement={self.placement!r}: must be one of {PLACEMENTS}")
        if not self.assoc_depth_ratio >= 1:
            raise ConfigError(f"{n}.assoc_depth_ratio={self.assoc_depth_ratio!r}: must be >= 1")
        if int(self.irls_iterations) != self.irls_iterations or self.irls_iterations < 1:
            raise ConfigError(f"{n}.irls_iterations={self.irls_iterations!r}: must be an integer >= 1")
        if not 0 <= self.confident_support <= 1:
            raise ConfigError(f"{n}.confident_support={self.confident_support!r}: must lie in [0, 1]")
        if len(self.up_cad) != 3 or not sum(float(x) ** 2 for x in self.up_cad) > 0:
            raise ConfigError(f"{n}.up_cad={self.up_cad!r}: must be a nonzero 3-vector")
