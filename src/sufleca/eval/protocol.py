"""Scene-level evaluation: the Vid2CAD protocol (docs/conventions.md, Error metrics) and the scan-level Scan2CAD matching.

Scene level (ScanNet25k, ROCA's reference evaluator of the Vid2CAD protocol):

1. Pool a scene's per-frame predictions in world coordinates,
   ``T_world_from_cad = T_world_from_cam ∘ T_cam_from_cad`` (:meth:`FramePrediction.to_world`).
2. Rank them by a score (:func:`ranking_scores`): ``"mixed"`` (default) is the product of the
   per-scene percentile ranks ``rank/(n+1)`` of the detector confidence and of ``S_fit``;
   ``"fit"`` is ``S_fit`` alone, ``"detector"`` the detector confidence alone. Sorting is stable,
   so ties keep the input order.
3. Non-maximum suppression (:func:`suppress_duplicates`): in rank order, a prediction is a duplicate
   of an already kept one of the same class when ``‖t_i − t_j‖ ≤ 0.4 m``,
   ``|mean(s_i/s_j) − 1| ≤ 0.6`` and the rotation error under the kept one's symmetry is ``≤ 60°``
   (i the kept, j the candidate, as in ROCA).
4. Cap each class at the number of GT instances of that class in the scene (:func:`cap_per_class`).
5. Greedy matching in rank order (:func:`match_scene`): each prediction takes one unused GT instance
   of its class that it aligns correctly (the 20 cm / 20° / 20% test, rotation minimised over the GT
   CAD's symmetry); when several qualify, the one nearest in translation. Each GT is used once.
6. Accuracy per category, the category average (cat.) over the classes present in GT (by default
   the nine Scan2CAD classes) and the instance average (inst.). **Every GT instance counts in the
   denominators, including those of scenes without any prediction.** The SUFLECA release (and
   Scan2CAD's instance mean) leaves scenes without predictions out, which inflates accuracy;
   ``ProtocolConfig(count_scenes_without_predictions=False)`` reproduces that for comparison.

Scan level (``ProtocolConfig.scan_level()``, Scan2CAD's benchmark CSV): predictions are already in
the scan frame; no NMS, no cap; steps 2, 5 and 6 as above.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.stats import rankdata

from ..config import ConfigBase
from ..errors import ConfigError, InputError
from ..geometry.transforms import compose
from ..types import Transform9D
from .errors import (
    SYM_NONE,
    AccuracyConfig,
    PoseErrors,
    is_correct,
    pose_errors,
    rotation_error_deg,
    scale_error,
    symmetry_order,
    translation_error,
)

#: The nine Scan2CAD benchmark classes of ScanNet25k, in table order.
SCAN2CAD_CLASSES = ("bathtub", "bed", "bin", "bookshelf", "cabinet", "chair", "display", "sofa", "table")
RANKINGS = ("mixed", "fit", "detector")


@dataclasses.dataclass(frozen=True)
class GTInstance:
    """One annotated object: its class, pose ``T_world_from_cad`` (the scene or scan frame) and the
    Scan2CAD symmetry tag of its CAD."""

    scene_id: str
    category: str
    T_world_from_cad: Transform9D
    symmetry: str = SYM_NONE
    instance_id: str = ""
    cad_id: str = ""

    def __post_init__(self) -> None:
        symmetry_order(self.symmetry)


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One predicted alignment in the scene (world/scan) frame.

    detection_score: upstream detector confidence; fit_score: ``S_fit`` (``None`` when undefined);
    symmetry: the tag of the predicted CAD (used by NMS); source: where it came from, for reports.
    """

    scene_id: str
    category: str
    T_world_from_cad: Transform9D
    detection_score: float = 1.0
    fit_score: float | None = None
    symmetry: str = SYM_NONE
    cad_id: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        symmetry_order(self.symmetry)


@dataclasses.dataclass(frozen=True)
class FramePrediction:
    """One predicted alignment in a video frame: ``T_cam_from_cad`` and the frame's camera pose
    ``T_world_from_cam`` (rigid, e.g. ScanNet's ``pose/*.txt``)."""

    scene_id: str
    frame_id: str
    category: str
    T_cam_from_cad: Transform9D
    T_world_from_cam: Transform9D
    detection_score: float = 1.0
    fit_score: float | None = None
    symmetry: str = SYM_NONE
    cad_id: str = ""

    def to_world(self) -> Prediction:
        """The prediction in world coordinates: ``T_world_from_cam ∘ T_cam_from_cad``."""
        return Prediction(self.scene_id, self.category, compose(self.T_world_from_cam, self.T_cam_from_cad),
                          self.detection_score, self.fit_score, self.symmetry, self.cad_id,
                          source=f"frame {self.frame_id}")


@dataclasses.dataclass(frozen=True)
class ProtocolConfig(ConfigBase):
    """Settings of the scene-level protocol (defaults: ROCA's Vid2CAD evaluator, docs/conventions.md, Error metrics)."""

    accuracy: AccuracyConfig = dataclasses.field(default_factory=AccuracyConfig)
    ranking: str = "mixed"  # one of RANKINGS
    nms: bool = True  # suppress duplicates of the same class
    nms_translation_m: float = 0.4
    nms_scale_ratio: float = 0.6  # |mean(s_i/s_j) − 1|
    nms_rotation_deg: float = 60.0
    cap_per_class: bool = True  # at most as many predictions per class as GT instances
    categories: tuple[str, ...] = SCAN2CAD_CLASSES  # classes evaluated; () = every class in GT
    count_scenes_without_predictions: bool = True  # False reproduces the release's denominators

    def __post_init__(self) -> None:
        n = type(self).__name__
        if self.ranking not in RANKINGS:
            raise ConfigError(f"{n}.ranking={self.ranking!r}: must be one of {RANKINGS}")
        for name in ("nms_translation_m", "nms_scale_ratio", "nms_rotation_deg"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not v >= 0:
                raise ConfigError(f"{n}.{name}={v!r}: must be a number >= 0")
        if not isinstance(self.categories, tuple) or not all(isinstance(c, str) for c in self.categories):
            raise ConfigError(f"{n}.categories={self.categories!r}: must be a tuple of class names")

    @classmethod
    def scan_level(cls, **overrides: Any) -> ProtocolConfig:
        """Scan2CAD's benchmark matching: no NMS, no per-class cap."""
        return cls.from_dict({"nms": False, "cap_per_class": False, **overrides})


# ---------------------------------------------------------------------------------------------- ranking
def percentile_ranks(values: Sequence[float | None]) -> np.ndarray:
    """(n,) percentile ranks ``rank/(n+1)`` in (0, 1), rank 1 for the smallest value.

    Ties share their average rank; ``None`` and NaN rank below every number (tied among themselves).
    """
    v = np.array([_score_value(x) for x in values], dtype=np.float64)
    n = v.shape[0]
    if n == 0:
        return np.zeros(0)
    return rankdata(v, method="average") / (n + 1)


def _score_value(x: float | None) -> float:
    """A score as a float; ``None`` and NaN become −inf (below every number)."""
    if x is None:
        return -np.inf
    x = float(x)
    return -np.inf if math.isnan(x) else x


def _json_float(x: float) -> float | None:
    """``x`` as a float, ``None`` when not finite (JSON has no inf)."""
    x = float(x)
    return x if math.isfinite(x) else None


def ranking_scores(predictions: Sequence[Prediction], ranking: str = "mixed") -> np.ndarray:
    """(n,) ranking scores of the predictions of ONE scene (higher ranks first).

    ``"mixed"``: ``pr(detection_score) · pr(fit_score)`` with ``pr`` the per-scene percentile rank
    (:func:`percentile_ranks`); ``"fit"``: ``fit_score`` (``None`` → −inf); ``"detector"``:
    ``detection_score``.
    """
    if ranking not in RANKINGS:
        raise InputError(f"ranking: {ranking!r} is not one of {RANKINGS}")
    det = [p.detection_score for p in predictions]
    fit = [p.fit_score for p in predictions]
    if ranking == "detector":
        return np.array([_score_value(d) for d in det], dtype=np.float64)
    if ranking == "fit":
        return np.array([_score_value(f) for f in fit], dtype=np.float64)
    return percentile_ranks(det) * percentile_ranks(fit)


def rank_order(scores: np.ndarray) -> np.ndarray:
    """Indices sorting ``scores`` (n,) descending; stable, so ties keep their input order."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


# ---------------------------------------------------------------------------------------------- NMS, cap
def suppress_duplicates(predictions: Sequence[Prediction], config: ProtocolConfig | None = None) -> np.ndarray:
    """(n,) bool keep-mask of predictions given IN RANK ORDER (best first).

    A prediction is dropped when it duplicates an already kept one of the same class: translation
    ≤ ``nms_translation_m``, ``|mean(s_kept/s) − 1| ≤ nms_scale_ratio`` and the rotation error
    under the kept one's symmetry ≤ ``nms_rotation_deg``.
    """
    c = config or ProtocolConfig()
    n = len(predictions)
    keep = np.zeros(n, dtype=bool)
    kept_by_class: dict[str, list[int]] = defaultdict(list)
    for j, p in enumerate(predictions):
        kept = kept_by_class[p.category]
        if kept:
            T = p.T_world_from_cad
            K = [predictions[i].T_world_from_cad for i in kept]
            dt = translation_error(np.stack([k.t for k in K]), T.t[None])
            ds = scale_error(np.stack([k.s for k in K]), T.s[None], "scan2cad") / 100.0  # s_kept / s_j
            dr = rotation_error_deg(np.broadcast_to(T.R, (len(K), 3, 3)), np.stack([k.R for k in K]),
                                    [predictions[i].symmetry for i in kept], c.accuracy)
            if np.any((dt <= c.nms_translation_m) & (ds <= c.nms_scale_ratio) & (dr <= c.nms_rotation_deg)):
                continue
        keep[j] = True
        kept.append(j)
    return keep


def cap_per_class(categories: Sequence[str], gt_counts: Mapping[str, int], keep: np.ndarray | None = None
                  ) -> np.ndarray:
    """(n,) bool: of the predictions (in rank order) with ``keep`` set, the first ``gt_counts[c]``
    of each class c survive."""
    n = len(categories)
    keep = np.ones(n, dtype=bool) if keep is None else np.asarray(keep, dtype=bool).copy()
    used: Counter[str] = Counter()
    for i, c in enumerate(categories):
        if not keep[i]:
            continue
        if used[c] >= gt_counts.get(c, 0):
            keep[i] = False
        else:
            used[c] += 1
    return keep


# ---------------------------------------------------------------------------------------------- matching
def match_scene(predictions: Sequence[Prediction], gts: Sequence[GTInstance],
                config: AccuracyConfig | None = None) -> tuple[np.ndarray, PoseErrors]:
    """Greedy matching of predictions given IN RANK ORDER against the GT of one scene.

    Returns ``gt_index`` (n,) int64 (−1 when unmatched) and the errors (n,) of each prediction
    against its matched GT (inf when unmatched). A prediction takes, among the unused GT instances
    of its class that it aligns correctly, the nearest in translation; each GT is used once.
    """
    c = config or AccuracyConfig()
    n = len(predictions)
    gt_index = np.full(n, -1, dtype=np.int64)
    te, re, se = np.full(n, np.inf), np.full(n, np.inf), np.full(n, np.inf)
    used = np.zeros(len(gts), dtype=bool)
    by_class: dict[str, list[int]] = defaultdict(list)
    for g, gt in enumerate(gts):
        by_class[gt.category].append(g)
    for i, p in enumerate(predictions):
        cand = [g for g in by_class.get(p.category, []) if not used[g]]
        if not cand:
            continue
        err = pose_errors([p.T_world_from_cad] * len(cand), [gts[g].T_world_from_cad for g in cand],
                          [gts[g].symmetry for g in cand], c)
        ok = is_correct(err, c)
        if not ok.any():
            continue
        k = int(np.flatnonzero(ok)[np.argmin(err.translation_m[ok])])
        g = cand[k]
        used[g] = True
        gt_index[i] = g
        te[i], re[i], se[i] = err.translation_m[k], err.rotation_deg[k], err.scale_pct[k]
    return gt_index, PoseErrors(te, re, se)


# ---------------------------------------------------------------------------------------------- averages
@dataclasses.dataclass(frozen=True)
class CategoryAccuracy:
    n_gt: int
    n_correct: int

    @property
    def accuracy(self) -> float:
        """Percent correct (0 when the class has no GT)."""
        return 100.0 * self.n_correct / self.n_gt if self.n_gt else 0.0


def summarize_accuracy(gt_categories: Sequence[str], correct: Sequence[bool] | np.ndarray,
                       categories: Sequence[str] | None = None
                       ) -> tuple[dict[str, CategoryAccuracy], float, float]:
    """Per-category accuracy, category average and instance average (percent) of N GT instances.

    ``categories``: the classes evaluated (GT of other classes is left out); ``None`` or empty: every
    class present. The category average is over the evaluated classes present in GT.
    """
    correct = np.asarray(correct, dtype=bool)
    if len(gt_categories) != correct.shape[0]:
        raise InputError(f"accuracy: {len(gt_categories)} GT categories but {correct.shape[0]} flags")
    wanted = list(categories) if categories else sorted(set(gt_categories))
    n_gt: Counter[str] = Counter()
    n_ok: Counter[str] = Counter()
    for c, ok in zip(gt_categories, correct):
        n_gt[c] += 1
        n_ok[c] += int(ok)
    per = {c: CategoryAccuracy(n_gt[c], n_ok[c]) for c in wanted if n_gt[c] > 0}
    if not per:
        return per, 0.0, 0.0
    cat = float(np.mean([v.accuracy for v in per.values()]))
    inst = 100.0 * sum(v.n_correct for v in per.values()) / sum(v.n_gt for v in per.values())
    return per, cat, inst


@dataclasses.dataclass
class Evaluation:
    """The result of :func:`evaluate`: accuracies in percent and per-instance records.

    gt_records: one dict per evaluated GT instance (scene_id, category, instance_id, correct, the
    errors of the matched prediction, or of the nearest kept prediction of its class when unmatched).
    pred_records: one dict per prediction (its fate: "matched", "unmatched", "duplicate", "capped",
    "ignored_category"; its ranking score and errors against its match).
    unknown_scenes: the scenes of predictions that no GT instance belongs to (not scored: a wrong
    annotations file or scene names that differ), with their prediction counts.
    """

    per_category: dict[str, CategoryAccuracy]
    cat_acc: float
    inst_acc: float
    gt_records: list[dict[str, Any]]
    pred_records: list[dict[str, Any]]
    config: ProtocolConfig
    unknown_scenes: dict[str, int] = dataclasses.field(default_factory=dict)  # scene -> predictions not scored

    @property
    def n_gt(self) -> int:
        return sum(v.n_gt for v in self.per_category.values())

    @property
    def n_correct(self) -> int:
        return sum(v.n_correct for v in self.per_category.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "cat_acc": self.cat_acc,
            "inst_acc": self.inst_acc,
            "n_gt": self.n_gt,
            "n_correct": self.n_correct,
            "per_category": {c: {"accuracy": v.accuracy, "n_gt": v.n_gt, "n_correct": v.n_correct}
                             for c, v in self.per_category.items()},
            "config": self.config.to_dict(),
            "instances": self.gt_records,
            "predictions": self.pred_records,
            "unknown_scenes": dict(self.unknown_scenes),
        }


@dataclasses.dataclass
class _Tally:
    """What the scenes of one evaluation add up: per GT instance (index into the GT list) whether it
    was matched correctly and its errors, per prediction its record."""

    gt_correct: np.ndarray
    gt_err: dict[int, dict[str, Any]]
    pred_records: list[dict[str, Any]]


def evaluate(predictions: Iterable[Prediction], gts: Iterable[GTInstance],
             config: ProtocolConfig | None = None) -> Evaluation:
    """Score predictions (scene frame) against GT instances with the protocol of ``config``.

    A ranking that reads ``S_fit`` (``"mixed"``, ``"fit"``) is refused in one line when no prediction
    has one (``"detector"`` is the ranking for them); predictions of scenes without any GT instance
    are not scored and are counted in ``Evaluation.unknown_scenes``.
    """
    c = config or ProtocolConfig()
    wanted = set(c.categories) if c.categories else None
    preds = list(predictions)
    gts = list(gts)
    if c.ranking != "detector" and preds and all(p.fit_score is None for p in preds):
        raise InputError(f"ranking {c.ranking!r} reads fit scores and none of the {len(preds)} predictions has one "
                         f"(no fit_score column?); rank by the detector alone with --ranking detector")
    gt_all = [g for g in gts if wanted is None or g.category in wanted]
    gt_by_scene: dict[str, list[int]] = defaultdict(list)
    for g, gt in enumerate(gt_all):
        gt_by_scene[gt.scene_id].append(g)
    pred_by_scene: dict[str, list[int]] = defaultdict(list)
    for i, p in enumerate(preds):
        pred_by_scene[p.scene_id].append(i)

    tally = _Tally(np.zeros(len(gt_all), dtype=bool), {}, [{} for _ in preds])
    for scene, idx in pred_by_scene.items():
        _score_scene(preds, idx, gt_all, gt_by_scene.get(scene, []), c, wanted, tally)

    include = np.ones(len(gt_all), dtype=bool)
    if not c.count_scenes_without_predictions:
        include = np.array([g.scene_id in pred_by_scene for g in gt_all], dtype=bool)
    gt_used = [g for g, inc in zip(gt_all, include) if inc]
    per, cat, inst = summarize_accuracy([g.category for g in gt_used], tally.gt_correct[include],
                                        c.categories or None)
    gt_records = []
    for g, gt in enumerate(gt_all):
        if not include[g]:
            continue
        rec = {"scene_id": gt.scene_id, "category": gt.category, "instance_id": gt.instance_id,
               "cad_id": gt.cad_id, "correct": bool(tally.gt_correct[g])}
        rec.update(tally.gt_err.get(g, {"prediction": None, "translation_m": None, "rotation_deg": None,
                                        "scale_pct": None}))
        gt_records.append(rec)
    known = {g.scene_id for g in gts}
    unknown = {scene: len(idx) for scene, idx in sorted(pred_by_scene.items()) if scene not in known}
    return Evaluation(per, cat, inst, gt_records, tally.pred_records, c, unknown)


def _score_scene(preds: Sequence[Prediction], idx: Sequence[int], gt_all: Sequence[GTInstance],
                 scene_gt_ids: Sequence[int], c: ProtocolConfig, wanted: set[str] | None, tally: _Tally) -> None:
    """One scene of ``evaluate``: rank its predictions ``preds[idx]``, suppress duplicates, cap per
    class, match greedily against its GT instances ``gt_all[scene_gt_ids]``, and record the outcome
    of every prediction and GT instance in ``tally``."""
    scene_preds = [preds[i] for i in idx]
    scores = ranking_scores(scene_preds, c.ranking)
    order = rank_order(scores)
    ranked = [scene_preds[k] for k in order]
    ranked_idx = [idx[k] for k in order]
    fate = ["" for _ in ranked]
    active = np.array([wanted is None or p.category in wanted for p in ranked], dtype=bool)
    for k in np.flatnonzero(~active):
        fate[k] = "ignored_category"
    keep = active.copy()
    if c.nms and active.any():
        sub = np.flatnonzero(active)
        m = suppress_duplicates([ranked[k] for k in sub], c)
        for k in sub[~m]:
            fate[k] = "duplicate"
            keep[k] = False
    scene_gt = [gt_all[g] for g in scene_gt_ids]
    if c.cap_per_class:
        counts = Counter(g.category for g in scene_gt)
        capped = cap_per_class([p.category for p in ranked], counts, keep)
        for k in np.flatnonzero(keep & ~capped):
            fate[k] = "capped"
        keep = capped
    kept = np.flatnonzero(keep)
    gt_local, err = match_scene([ranked[k] for k in kept], scene_gt, c.accuracy)
    for j, k in enumerate(kept):
        fate[k] = "matched" if gt_local[j] >= 0 else "unmatched"
    for j, g_local in enumerate(gt_local):
        if g_local >= 0:
            g = scene_gt_ids[g_local]
            tally.gt_correct[g] = True
            tally.gt_err[g] = {"prediction": ranked[kept[j]].source, **err.row(j)}
    # errors of unmatched GT against the nearest kept prediction of their class
    for g_local, gt in enumerate(scene_gt):
        g = scene_gt_ids[g_local]
        if g in tally.gt_err:
            continue
        same = [ranked[k] for k in kept if ranked[k].category == gt.category]
        if same:
            e = pose_errors([p.T_world_from_cad for p in same], [gt.T_world_from_cad] * len(same),
                            gt.symmetry, c.accuracy)
            b = int(np.argmin(e.translation_m))
            tally.gt_err[g] = {"prediction": same[b].source, "nearest_unmatched": True, **e.row(b)}
    for k, (i, p) in enumerate(zip(ranked_idx, ranked)):
        rec: dict[str, Any] = {"scene_id": p.scene_id, "category": p.category, "source": p.source,
                               "rank_score": _json_float(scores[order[k]]), "fate": fate[k]}
        if fate[k] == "matched":
            j = int(np.flatnonzero(kept == k)[0])
            rec["gt"] = gt_all[scene_gt_ids[gt_local[j]]].instance_id
            rec.update(err.row(j))
        tally.pred_records[i] = rec


def evaluate_frames(frame_predictions: Iterable[FramePrediction], gts: Iterable[GTInstance],
                    config: ProtocolConfig | None = None) -> Evaluation:
    """The scene-level protocol on per-frame predictions: pool them in world coordinates, then
    :func:`evaluate`."""
    return evaluate([fp.to_world() for fp in frame_predictions], gts, config)
