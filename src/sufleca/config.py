"""Frozen, validated configurations with the paper's defaults (docs/method.md).

Every stage of the pipeline reads one of these dataclasses. ``from_dict`` builds a config from a
plain mapping (YAML, JSON) and rejects unknown keys with a message naming the key and the valid
ones; nested configs are built recursively. ``to_dict`` and ``config_hash`` give a stable,
JSON-serialisable form and a short hash of it (used to key caches and exported predictions).

An ablation is a config change: e.g. ``AlignerConfig.from_dict({"matcher": {"method": "nn"},
"filter": {"enabled": False}})``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from typing import Any, ClassVar

from typing_extensions import Self

from .errors import ConfigError


def check_field(cond: bool, cls: str, field: str, value: Any, what: str) -> None:
    """Raise ``ConfigError("<cls>.<field>=<value>: <what>")`` unless ``cond``: the one validation line of
    every config's ``__post_init__``."""
    if not cond:
        raise ConfigError(f"{cls}.{field}={value!r}: {what}")


@dataclasses.dataclass(frozen=True)
class ConfigBase:
    """Base for all configs: ``from_dict`` / ``to_dict`` / ``config_hash``.

    ``MOVED`` (a class attribute, not a field) maps a key a section no longer has to where it went:
    ``from_dict`` refuses such a key with a message saying so, before the unknown-key check."""

    MOVED: ClassVar[Mapping[str, str]] = {}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None = None, **overrides: Any) -> Self:
        """Build from a mapping; unknown keys raise ``ConfigError`` naming the valid ones, moved
        keys (``MOVED``) one naming where they went."""
        merged: dict[str, Any] = dict(data or {})
        merged.update(overrides)
        moved = [k for k in sorted(merged) if k in cls.MOVED]
        if moved:
            raise ConfigError(f"{cls.__name__}: " + "; ".join(f"key {k!r} moved: {cls.MOVED[k]}" for k in moved))
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(merged) - set(fields))
        if unknown:
            raise ConfigError(
                f"{cls.__name__}: unknown key(s) {', '.join(map(repr, unknown))}; "
                f"valid keys: {', '.join(sorted(fields))}"
            )
        kwargs: dict[str, Any] = {}
        for name, value in merged.items():
            default = fields[name].default
            factory = fields[name].default_factory  # type: ignore[misc]
            proto = default if default is not dataclasses.MISSING else (
                factory() if factory is not dataclasses.MISSING else None)
            if isinstance(proto, ConfigBase) and isinstance(value, Mapping):
                value = type(proto).from_dict(value)
            elif isinstance(proto, tuple) and isinstance(value, list):
                value = tuple(value)
            kwargs[name] = value
        try:
            return cls(**kwargs)
        except TypeError as exc:  # wrong types that __post_init__ did not catch
            raise ConfigError(f"{cls.__name__}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (nested configs become dicts, tuples lists)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, ConfigBase):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    def config_hash(self) -> str:
        """Stable 16-hex-digit hash of ``to_dict()``."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def replace(self, **changes: Any) -> Self:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class LiftConfig(ConfigBase):
    """docs/method.md step 1: lifting masked depth and cleaning it."""

    max_depth: float = 5.0  # metres; valid depth is 0 < z <= max_depth
    iqr_k: float = 1.5  # keep depths in [Q1 - k IQR, Q3 + k IQR]
    voxel_grid: int = 32  # voxels per axis over the bounding box
    voxel_min_points: int = 2  # drop points in voxels holding fewer than this
    min_mask_pixels: int = 500  # fewer -> status "insufficient_observation"
    min_points: int = 20  # fewer cleaned points -> "insufficient_observation"

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.max_depth > 0, n, "max_depth", self.max_depth, "must be > 0")
        check_field(self.iqr_k >= 0, n, "iqr_k", self.iqr_k, "must be >= 0")
        check_field(self.voxel_grid >= 1, n, "voxel_grid", self.voxel_grid, "must be >= 1")
        check_field(self.voxel_min_points >= 1, n, "voxel_min_points", self.voxel_min_points, "must be >= 1")
        check_field(self.min_mask_pixels >= 0, n, "min_mask_pixels", self.min_mask_pixels, "must be >= 0")
        check_field(self.min_points >= 1, n, "min_points", self.min_points, "must be >= 1")


@dataclasses.dataclass(frozen=True)
class SamplingConfig(ConfigBase):
    """docs/method.md steps 3-5: farthest point sampling of the target points."""

    n_target: int = 1024  # FPS target points used for matching
    n_select: int = 512  # FPS target points used for render selection
    seed: int = 0  # picks the FPS start point

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.n_target >= 1, n, "n_target", self.n_target, "must be >= 1")
        check_field(self.n_select >= 1, n, "n_select", self.n_select, "must be >= 1")


MATCHERS = ("nn", "mutual_nn", "mutual_knn")


@dataclasses.dataclass(frozen=True)
class MatcherConfig(ConfigBase):
    """docs/method.md step 6: descriptor matching."""

    method: str = "mutual_knn"  # one of MATCHERS
    k: int = 12  # mutual k-NN neighbourhood
    max_matches: int = 256  # M: cap by FPS over the source 3D points
    min_matches: int = 7  # fewer -> status "too_few_matches"
    nn_max_points: int = 8192  # NN baseline: subsample each side to at most this
    nn_min_cosine: float = 0.5  # NN baseline: cosine floor
    nn_max_matches: int = 512  # NN baseline: cap by 3D FPS
    block_size: int = 2048  # rows per similarity block (bounded memory)
    seed: int = 0

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.method in MATCHERS, n, "method", self.method, f"must be one of {MATCHERS}")
        check_field(self.k >= 1, n, "k", self.k, "must be >= 1")
        check_field(self.max_matches >= 1, n, "max_matches", self.max_matches, "must be >= 1")
        check_field(self.min_matches >= 1, n, "min_matches", self.min_matches, "must be >= 1")
        check_field(-1 <= self.nn_min_cosine <= 1, n, "nn_min_cosine", self.nn_min_cosine, "must be in [-1, 1]")
        check_field(self.block_size >= 1, n, "block_size", self.block_size, "must be >= 1")


@dataclasses.dataclass(frozen=True)
class FilterConfig(ConfigBase):
    """docs/method.md step 7: scale mode, consensus graph, bounded maximum clique, gate."""

    enabled: bool = True
    n_bins: int = 60  # histogram bins of the pairwise log-scale ratio
    beta: float = 0.25  # consensus tolerance
    clique_budget: int = 20000  # branch-and-bound expansions
    delta: float = 0.40  # gate: minimum fraction of the clique adjacent to a match
    min_gated: int = 7  # apply the gate only when at least this many survive

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.n_bins >= 1, n, "n_bins", self.n_bins, "must be >= 1")
        check_field(self.beta > 0, n, "beta", self.beta, "must be > 0")
        check_field(self.clique_budget >= 1, n, "clique_budget", self.clique_budget, "must be >= 1")
        check_field(0 <= self.delta <= 1, n, "delta", self.delta, "must be in [0, 1]")
        check_field(self.min_gated >= 1, n, "min_gated", self.min_gated, "must be >= 1")


@dataclasses.dataclass(frozen=True)
class RansacConfig(ConfigBase):
    """docs/method.md step 8: robust 9D fit with a final weighted refit."""

    sample_size: int = 4  # minimal sample (>= 4; the release uses 7)
    sampling: str = "prosac"  # "prosac" (ordered by match weight) or "uniform"
    scoring: str = "magsac"  # "magsac" (sigma-marginalised, robust at high outlier rates) or "msac"
    min_iterations: int = 500
    max_iterations: int = 300_000
    confidence: float = 0.999
    threshold_ratio: float = 0.30  # inlier threshold = max(ratio * r_pct, threshold_min)
    threshold_percentile: float = 96.0  # r_pct: this percentile of target distances to their median
    threshold_min: float = 0.08  # metres
    min_scale: float = 0.05
    max_scale: float = 5.0
    max_aspect: float = 2.0  # reject hypotheses with max(s)/min(s) >= this
    refit: bool = True  # iterate the weighted anisotropic Procrustes on the inliers
    use_weights: bool = True  # weight the refit by the match similarities
    batch_size: int = 256  # hypotheses evaluated per vectorised batch
    seed: int = 0
    degeneracy_tol: float = 0.01  # reject samples whose centred source/target singular-value ratio is below
    max_refit_rounds: int = 10  # refit / re-collect inliers at most this often (stops when stable)

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.sample_size >= 4, n, "sample_size", self.sample_size, "must be >= 4")
        check_field(self.sampling in ("prosac", "uniform"), n, "sampling", self.sampling,
               "must be 'prosac' or 'uniform'")
        check_field(self.scoring in ("msac", "magsac"), n, "scoring", self.scoring, "must be 'msac' or 'magsac'")
        check_field(1 <= self.min_iterations <= self.max_iterations, n, "min_iterations", self.min_iterations,
               "must be in [1, max_iterations]")
        check_field(0 < self.confidence < 1, n, "confidence", self.confidence, "must be in (0, 1)")
        check_field(self.threshold_ratio >= 0, n, "threshold_ratio", self.threshold_ratio, "must be >= 0")
        check_field(0 < self.threshold_percentile <= 100, n, "threshold_percentile", self.threshold_percentile,
               "must be in (0, 100]")
        check_field(self.threshold_min > 0, n, "threshold_min", self.threshold_min, "must be > 0")
        check_field(0 < self.min_scale < self.max_scale, n, "min_scale", self.min_scale,
               "must be in (0, max_scale)")
        check_field(self.max_aspect > 1, n, "max_aspect", self.max_aspect, "must be > 1")
        check_field(self.batch_size >= 1, n, "batch_size", self.batch_size, "must be >= 1")
        check_field(0 <= self.degeneracy_tol < 1, n, "degeneracy_tol", self.degeneracy_tol, "must be in [0, 1)")
        check_field(self.max_refit_rounds >= 1, n, "max_refit_rounds", self.max_refit_rounds, "must be >= 1")


# docs/method.md step 0: the six fixed views (degrees).
VIEW_AZIMUTHS_DEG = (18.0, 82.0, 146.0, 211.0, 287.0, 332.0)
VIEW_POLARS_DEG = (58.0, 63.0, 56.0, 61.0, 54.0, 60.0)


@dataclasses.dataclass(frozen=True)
class ViewsConfig(ConfigBase):
    """docs/method.md step 0: the render views of a CAD (azimuth / polar angle from the up axis)."""

    azimuths_deg: tuple[float, ...] = VIEW_AZIMUTHS_DEG
    polars_deg: tuple[float, ...] = VIEW_POLARS_DEG
    radius_factor: float = 1.75  # r = radius_factor * largest_extent + radius_offset
    radius_offset: float = 0.04
    size: int = 448  # square render, pixels
    fov_y_deg: float = 42.5
    near: float = 0.1
    far: float = 5.0

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(len(self.azimuths_deg) == len(self.polars_deg) and len(self.azimuths_deg) >= 1, n,
               "azimuths_deg", self.azimuths_deg, "needs as many entries as polars_deg (>= 1)")
        check_field(self.radius_factor > 0, n, "radius_factor", self.radius_factor, "must be > 0")
        check_field(self.size >= 8, n, "size", self.size, "must be >= 8")
        check_field(0 < self.fov_y_deg < 180, n, "fov_y_deg", self.fov_y_deg, "must be in (0, 180)")
        check_field(0 < self.near < self.far, n, "near", self.near, "must be in (0, far)")


@dataclasses.dataclass(frozen=True)
class PoolConfig(ConfigBase):
    """docs/method.md step 0: what a render pool stores per view."""

    views: ViewsConfig = dataclasses.field(default_factory=ViewsConfig)
    n_select_points: int = 512  # FPS points whose descriptors serve render selection
    n_match_points: int = 2048  # FPS points (3D CAD coordinates + descriptors) for matching
    background_seed: int = 0  # random background colour per view, from this seed
    # Featurise a square crop around the object, its side grown by this fraction on each side, for
    # the renders AND the image instance (our small CPU models are trained on such crops). None:
    # resize the whole image to the model's input (the release's behaviour; align_many then
    # featurises an image once for all its instances).
    crop_margin: float | None = 0.15

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.crop_margin is None or 0 <= self.crop_margin <= 2, n, "crop_margin", self.crop_margin,
               "must be None or in [0, 2]")
        check_field(self.n_select_points >= 1, n, "n_select_points", self.n_select_points, "must be >= 1")
        check_field(self.n_match_points >= 1, n, "n_match_points", self.n_match_points, "must be >= 1")


@dataclasses.dataclass(frozen=True)
class RenderCompareConfig(ConfigBase):
    """Render-and-compare verification (``verification``), used when ``verify.mode == "render"``.

    Hypotheses: the correspondence fits of the ``verify.n_views`` best views, each turned about the
    CAD's own up axis by multiples of ``360 / turns`` degrees (the posed box keeps its place and
    size). Each is rendered (z-buffered) in the observation's camera over the instance's square crop
    grown by ``crop_margin`` per side, at ``size`` x ``size`` pixels, and scored
    ``depth_weight * A + silhouette_weight * S - free_space_weight * V - anisotropy_weight * log(max s / min s)``
    (less ``turn_margin`` for a turned hypothesis: the correspondence fit's own orientation is preferred)
    (``verification.scoring``: depth agreement within ``tau = max(tau_min, tau_rel * spread)`` of the
    observed points, silhouette agreement where only free-space pixels outside the mask count
    against the pose, free-space share). The ``refine_top`` best are refined
    (``verification.refine``: up to ``refine_rounds`` renders, ``icp_steps`` ICP steps each, over at
    most ``max_observed_points`` lifted points; a round that raises the score by less than
    ``refine_min_gain`` is kept and ends the refinement), and the best-scoring pose is kept. It is
    ``confident`` when its depth agreement reaches ``confident_depth`` and its free-space share stays
    at or below ``confident_free_space`` (1: no limit; calibrated on val with exact and inexact CADs,
    docs/method.md step 10a.7).

    Upright prior: with ``upright`` (or whenever the observation gives ``up_cam``), each hypothesis
    also comes tilted upright, its CAD up axis along the scene's up direction (``Observation.up_cam``,
    else estimated from the depth map's dominant horizontal plane, ``geometry.gravity``), and every
    hypothesis's total loses ``tilt_weight * tilt / 90 degrees``. Off for objects that may lie on
    their side."""

    size: int = 64
    crop_margin: float = 0.25
    turns: int = 4
    tau_rel: float = 0.1
    tau_min: float = 0.02
    depth_weight: float = 1.0
    silhouette_weight: float = 1.0
    free_space_weight: float = 1.0
    anisotropy_weight: float = 0.5
    turn_margin: float = 0.1
    refine_top: int = 2
    refine_rounds: int = 6
    icp_steps: int = 2
    refine_min_gain: float = 0.02
    max_observed_points: int = 1500
    confident_depth: float = 0.1
    confident_free_space: float = 1.0
    upright: bool = False
    tilt_weight: float = 0.0

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(16 <= self.size <= 512, n, "size", self.size, "must be in [16, 512]")
        check_field(0 <= self.crop_margin <= 2, n, "crop_margin", self.crop_margin, "must be in [0, 2]")
        check_field(self.turns in (1, 2, 4), n, "turns", self.turns, "must be 1, 2 or 4")
        check_field(self.tau_rel > 0, n, "tau_rel", self.tau_rel, "must be > 0")
        check_field(self.tau_min > 0, n, "tau_min", self.tau_min, "must be > 0")
        for f in ("depth_weight", "silhouette_weight", "free_space_weight", "anisotropy_weight", "turn_margin"):
            check_field(getattr(self, f) >= 0, n, f, getattr(self, f), "must be >= 0")
        check_field(self.refine_top >= 0, n, "refine_top", self.refine_top, "must be >= 0")
        check_field(self.refine_rounds >= 0, n, "refine_rounds", self.refine_rounds, "must be >= 0")
        check_field(self.icp_steps >= 1, n, "icp_steps", self.icp_steps, "must be >= 1")
        check_field(self.refine_min_gain >= 0, n, "refine_min_gain", self.refine_min_gain, "must be >= 0")
        check_field(self.max_observed_points >= 64, n, "max_observed_points", self.max_observed_points, "must be >= 64")
        check_field(0 <= self.confident_depth <= 1, n, "confident_depth", self.confident_depth, "must be in [0, 1]")
        check_field(0 <= self.confident_free_space <= 1, n, "confident_free_space", self.confident_free_space,
               "must be in [0, 1]")
        check_field(self.tilt_weight >= 0, n, "tilt_weight", self.tilt_weight, "must be >= 0")


VERIFY_MODES = ("render", "points")
# Verified retrieval (retrieval/verified.py): how many retrieved CADs are aligned, the best verified
# one kept; chosen on the val split with bench/bench_retrieval_verified.py (docs/method.md).
DEFAULT_VERIFY_TOP = 8
# CAD-view hypotheses of retrieval's pooled search (retrieval.search.SearchConfig.coarse_k; paper 100, release 64)
DEFAULT_COARSE_K = 100


@dataclasses.dataclass(frozen=True)
class PointAgreementConfig(ConfigBase):
    """Point-agreement verification (``verification.points``), used when ``verify.mode == "points"``
    (the previous default; docs/method.md step 10b).

    The fits (steps 6-9) of the ``verify.n_views`` best-scoring views are each also turned about the
    CAD's up axis by multiples of ``360 / turns`` degrees (1: none, 2: a half turn, 4: quarter turns;
    the posed box keeps its place and size, ``turned_pose``). ``refine_iters`` > 0 moves each
    hypothesis by translation-only ICP onto the observed points (``refine_translation``). Each scores
    ``agreement - free_space_weight * violation``: the share of observed points within
    ``tau = max(tau_min, tau_rel * spread)`` of the posed CAD surface (``surface_agreement``) less the
    share of the posed surface that lies where the depth map sees through it
    (``free_space_violation``). The best view's own pose stands unless another hypothesis scores
    higher by more than ``margin``; ``margin = 1`` only falls back to the next views when a fit
    fails. The scores and the refinement use even subsamples of at most ``max_surface_points`` CAD
    surface samples (the pool's point maps) and ``max_observed_points`` lifted points."""

    turns: int = 1
    tau_rel: float = 0.1
    tau_min: float = 0.02
    margin: float = 0.05
    free_space_weight: float = 0.0
    refine_iters: int = 0
    max_surface_points: int = 8192
    max_observed_points: int = 2048

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.turns in (1, 2, 4), n, "turns", self.turns, "must be 1, 2 or 4")
        check_field(self.tau_rel > 0, n, "tau_rel", self.tau_rel, "must be > 0")
        check_field(self.tau_min > 0, n, "tau_min", self.tau_min, "must be > 0")
        check_field(0 <= self.margin <= 1, n, "margin", self.margin, "must be in [0, 1] (1: only when a view fails)")
        check_field(self.free_space_weight >= 0, n, "free_space_weight", self.free_space_weight, "must be >= 0")
        check_field(self.refine_iters >= 0, n, "refine_iters", self.refine_iters, "must be >= 0")
        check_field(self.max_observed_points >= 64, n, "max_observed_points", self.max_observed_points, "must be >= 64")
        check_field(self.max_surface_points >= 64, n, "max_surface_points", self.max_surface_points, "must be >= 64")


def _moved_to_points(key: str) -> str:
    also = (f" (render-and-compare's own is verify.render.{key})"
            if key in {f.name for f in dataclasses.fields(RenderCompareConfig)} else "")
    return f"the point-agreement mode's setting is now verify.points.{key}{also}"


@dataclasses.dataclass(frozen=True)
class ExtentConfig(ConfigBase):
    """The extent refit of the verified pose (``geometry.extent``, our addition, for CADs that are
    another instance of the object's category): along the kept rotation, the CAD's box grows (scale
    and translation) to cover the ``percentile`` .. ``100 - percentile`` extent of the lifted points,
    by at most ``max_change`` times per axis; it never shrinks. Chosen on val with inexact CADs
    (docs/method.md, step 11)."""

    enabled: bool = True
    percentile: float = 2.0
    max_change: float = 1.5

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(0 <= self.percentile < 50, n, "percentile", self.percentile, "must be in [0, 50)")
        check_field(self.max_change >= 1, n, "max_change", self.max_change, "must be >= 1")


SUPPORT_MODES = ("shift", "stretch", "auto")


@dataclasses.dataclass(frozen=True)
class SupportConfig(ConfigBase):
    """The verified box set down on the surface it stands on (``geometry.support``, our addition, for
    CADs that are another instance of the category): the height of the first horizontal surface
    under the object, read from the depth map around it along the scene's up (given as
    ``Observation.up_cam``, else estimated from the depth map, ``geometry.gravity``, without turning
    on the upright prior), and the box's bottom put on it when it lies within ``max_snap`` metres and
    the box is tilted by at most ``max_tilt_deg``. ``mode``: "shift" moves the box along up,
    "stretch" moves only its bottom (scale along the CAD's up axis, within ``max_change``), "auto"
    stretches when the object's top is seen at the box's top (within ``top_tolerance`` metres) and
    shifts otherwise. The rest sets the surface search: every ``stride``-th pixel outside the mask,
    horizontally within ``radius_factor`` times the object's footprint radius plus ``radius_margin``
    metres, from ``max_drop`` below to ``max_rise`` above the object's lowest seen point
    (``low_percentile``), heights binned by ``bin_m`` metres; a surface needs ``min_points`` pixels and
    ``min_peak_ratio`` times the mean bin count. Chosen on val with exact and inexact CADs
    (docs/method.md, step 12)."""

    enabled: bool = True
    mode: str = "auto"
    max_snap: float = 0.3
    max_tilt_deg: float = 15.0
    max_change: float = 1.5
    top_tolerance: float = 0.05
    stride: int = 4
    low_percentile: float = 2.0
    radius_factor: float = 1.5
    radius_margin: float = 0.3
    max_drop: float = 0.5
    max_rise: float = 0.05
    bin_m: float = 0.02
    min_points: int = 40
    min_peak_ratio: float = 3.0

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.mode in SUPPORT_MODES, n, "mode", self.mode, f"must be one of {SUPPORT_MODES}")
        for f in ("max_snap", "top_tolerance", "radius_factor", "radius_margin", "max_drop", "max_rise"):
            check_field(getattr(self, f) >= 0, n, f, getattr(self, f), "must be >= 0")
        check_field(0 <= self.max_tilt_deg <= 90, n, "max_tilt_deg", self.max_tilt_deg, "must be in [0, 90]")
        check_field(self.max_change >= 1, n, "max_change", self.max_change, "must be >= 1")
        check_field(self.stride >= 1, n, "stride", self.stride, "must be >= 1")
        check_field(0 <= self.low_percentile < 50, n, "low_percentile", self.low_percentile, "must be in [0, 50)")
        check_field(self.bin_m > 0, n, "bin_m", self.bin_m, "must be > 0")
        check_field(self.min_points >= 1, n, "min_points", self.min_points, "must be >= 1")
        check_field(self.min_peak_ratio >= 0, n, "min_peak_ratio", self.min_peak_ratio, "must be >= 0")

    def height_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``geometry.support.support_height``."""
        return {f: getattr(self, f) for f in ("stride", "low_percentile", "radius_factor", "radius_margin", "max_drop",
                                              "max_rise", "bin_m", "min_points", "min_peak_ratio")}

    def rest_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``geometry.support.rest_on_support``."""
        return {f: getattr(self, f) for f in ("mode", "max_snap", "max_tilt_deg", "max_change", "low_percentile",
                                              "top_tolerance")}


@dataclasses.dataclass(frozen=True)
class VerifyConfig(ConfigBase):
    """Verification of the pose over several hypotheses (docs/method.md step 10), our addition to
    the paper's method; ``enabled = False`` is the paper's single render selection and fit, as written.

    The fits of the ``n_views`` best-scoring views are verified by ``mode``: ``"render"`` (the
    default): render-and-compare of the fits and their turns about the CAD's up axis, refinement
    and a confidence flag, all set in ``render`` (``RenderCompareConfig``); ``"points"``: point
    agreement, set in ``points`` (``PointAgreementConfig``). A turned or refined pose keeps the
    ``fit_score`` and the ``uncertainty`` of the correspondence fit it came from. ``n_views = 1``
    with no turns and no refinement verifies nothing, as ``enabled = False``.

    Candidate CADs of one instance (verified retrieval, ``Aligner.align_candidates``), in "render"
    mode: with ``refine_candidates`` = n > 0, every candidate's selected view is fitted and its
    turns rendered and compared (no refinement), and only the n best by that total get the other
    views and the refinement; 0: every candidate in full. Their refinement ends by
    ``candidates_min_gain`` instead of ``render.refine_min_gain``: the choice compares totals
    across CADs, which a refinement cut short reorders (0: every round that improves). The kept
    pose is then refitted to the observed extent (``extent``, ``ExtentConfig``)."""

    MOVED: ClassVar[Mapping[str, str]] = {key: _moved_to_points(key) for key in (
        "turns", "tau_rel", "tau_min", "margin", "free_space_weight", "refine_iters", "max_surface_points",
        "max_observed_points")}

    enabled: bool = True
    mode: str = "render"
    n_views: int = 3
    refine_candidates: int = 0
    candidates_min_gain: float = 0.0
    render: RenderCompareConfig = dataclasses.field(default_factory=RenderCompareConfig)
    points: PointAgreementConfig = dataclasses.field(default_factory=PointAgreementConfig)
    extent: ExtentConfig = dataclasses.field(default_factory=ExtentConfig)
    support: SupportConfig = dataclasses.field(default_factory=SupportConfig)

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.mode in VERIFY_MODES, n, "mode", self.mode, f"must be one of {VERIFY_MODES}")
        check_field(self.n_views >= 1, n, "n_views", self.n_views, "must be >= 1")
        check_field(self.refine_candidates >= 0, n, "refine_candidates", self.refine_candidates, "must be >= 0")
        check_field(self.candidates_min_gain >= 0, n, "candidates_min_gain", self.candidates_min_gain, "must be >= 0")

    @property
    def active(self) -> bool:
        """Whether any hypothesis beyond the best view's own pose is considered."""
        if not self.enabled:
            return False
        if self.mode == "render":
            return self.n_views > 1 or self.render.turns > 1 or (self.render.refine_top > 0
                                                                 and self.render.refine_rounds > 0)
        return self.n_views > 1 or self.points.turns > 1 or self.points.refine_iters > 0


@dataclasses.dataclass(frozen=True)
class AlignerConfig(ConfigBase):
    """The whole alignment of one instance (docs/method.md), stage by stage."""

    lift: LiftConfig = dataclasses.field(default_factory=LiftConfig)
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    matcher: MatcherConfig = dataclasses.field(default_factory=MatcherConfig)
    filter: FilterConfig = dataclasses.field(default_factory=FilterConfig)
    ransac: RansacConfig = dataclasses.field(default_factory=RansacConfig)
    pool: PoolConfig = dataclasses.field(default_factory=PoolConfig)
    verify: VerifyConfig = dataclasses.field(default_factory=VerifyConfig)
    n_source_points: int = 1024  # at most this many source points of the chosen view enter matching
    # pixel budget: a larger frame is aligned at a reduced resolution (geometry.resize; 2000x1500 for
    # 8000x6000); 0 or None = no limit. 3 MP leaves 640x480, 1296x968 and 1920x1440 frames untouched.
    max_pixels: int | None = 3_000_000

    def __post_init__(self) -> None:
        n = type(self).__name__
        check_field(self.n_source_points >= 1, n, "n_source_points", self.n_source_points, "must be >= 1")
        check_field(self.max_pixels is None or (isinstance(self.max_pixels, int) and self.max_pixels >= 0), n,
               "max_pixels", self.max_pixels, "must be an integer >= 0, or None (0 or None: no limit)")

