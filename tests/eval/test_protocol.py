import numpy as np
import pytest

from sufleca.errors import ConfigError, InputError
from sufleca.eval.errors import SYM_NONE, SYM_ROTATE_UP_4
from sufleca.eval.protocol import (
    FramePrediction,
    GTInstance,
    Prediction,
    ProtocolConfig,
    cap_per_class,
    evaluate,
    evaluate_frames,
    match_scene,
    percentile_ranks,
    rank_order,
    ranking_scores,
    summarize_accuracy,
    suppress_duplicates,
)
from sufleca.geometry.transforms import compose, inverse, random_rotation, rotation_about_axis
from sufleca.types import Transform9D


def T(t, yaw_deg=0.0, s=(1.0, 1.0, 1.0)):
    return Transform9D(rotation_about_axis([0, 1, 0], np.radians(yaw_deg)), np.asarray(t, float), np.asarray(s, float))


def gt(scene, cat, t, sym=SYM_NONE, name=""):
    return GTInstance(scene, cat, T(t), sym, instance_id=name or f"{scene}/{cat}/{t}")


def pred(scene, cat, t, det=1.0, fit=None, yaw=0.0, s=(1.0, 1.0, 1.0), sym=SYM_NONE, name=""):
    return Prediction(scene, cat, T(t, yaw, s), det, fit, sym, source=name)


def test_percentile_ranks_ties_and_missing():
    np.testing.assert_allclose(percentile_ranks([3.0, 1.0, 2.0]), [3 / 4, 1 / 4, 2 / 4])
    np.testing.assert_allclose(percentile_ranks([1.0, 1.0, 5.0]), [1.5 / 4, 1.5 / 4, 3 / 4])
    np.testing.assert_allclose(percentile_ranks([None, 2.0, float("nan")]), [1.5 / 4, 3 / 4, 1.5 / 4])


def test_mixed_rank_hand_computed():
    # det ranks (0.9, 0.5, 0.7, 0.2) -> 4, 2, 3, 1; fit ranks (10, 40, 30, 20) -> 1, 4, 3, 2; n + 1 = 5
    det, fit = [0.9, 0.5, 0.7, 0.2], [10.0, 40.0, 30.0, 20.0]
    preds = [pred("s", "chair", [i, 0, 0], d, f) for i, (d, f) in enumerate(zip(det, fit))]
    mixed = ranking_scores(preds, "mixed")
    np.testing.assert_allclose(mixed, [0.8 * 0.2, 0.4 * 0.8, 0.6 * 0.6, 0.2 * 0.4])
    assert rank_order(mixed).tolist() == [2, 1, 0, 3]
    assert rank_order(ranking_scores(preds, "fit")).tolist() == [1, 2, 3, 0]
    assert rank_order(ranking_scores(preds, "detector")).tolist() == [0, 2, 1, 3]
    with pytest.raises(InputError, match="ranking"):
        ranking_scores(preds, "average")


def test_rank_order_is_stable_for_ties():
    assert rank_order(np.array([0.5, 0.9, 0.5, 0.9])).tolist() == [1, 3, 0, 2]


def test_duplicates_suppressed():
    ranked = [
        pred("s", "chair", [0, 0, 0], name="a"),
        pred("s", "chair", [0.3, 0, 0], yaw=40, s=(1.5, 1.5, 1.5), name="dup of a"),
        pred("s", "chair", [0.5, 0, 0], name="too far"),  # 0.5 m > 0.4 m
        pred("s", "chair", [0, 0.1, 0], yaw=70, name="rotated 70"),  # 70 deg > 60 deg
        pred("s", "chair", [0, 0, 0.1], s=(1.7, 1.7, 1.7), name="scaled"),  # |1/1.7 - 1| = 0.41 <= 0.6
        pred("s", "chair", [0, 0, 0.1], s=(0.6, 0.6, 0.6), name="shrunk"),  # |1/0.6 - 1| = 0.67 > 0.6
        pred("s", "table", [0, 0, 0], name="other class"),
    ]
    keep = suppress_duplicates(ranked)
    assert keep.tolist() == [True, False, True, True, False, True, True]


def test_duplicate_rotation_uses_the_kept_ones_symmetry():
    a_sym = pred("s", "table", [0, 0, 0], sym=SYM_ROTATE_UP_4)
    a_none = pred("s", "table", [0, 0, 0], sym=SYM_NONE)
    b = pred("s", "table", [0.1, 0, 0], yaw=90)
    assert suppress_duplicates([a_sym, b]).tolist() == [True, False]  # 90 deg ~ 0 under the symmetry
    assert suppress_duplicates([a_none, b]).tolist() == [True, True]  # a real 90 deg turn


def test_cap_per_class():
    cats = ["chair", "table", "chair", "chair", "sofa"]
    keep = cap_per_class(cats, {"chair": 2, "table": 1})
    assert keep.tolist() == [True, True, True, False, False]
    pre = np.array([False, True, True, True, True])  # the first chair was suppressed before
    assert cap_per_class(cats, {"chair": 2, "table": 1}, pre).tolist() == [False, True, True, True, False]


def test_each_gt_matched_once_and_nearest_correct_gt():
    gts = [gt("s", "chair", [0, 0, 0], name="g0"), gt("s", "chair", [0.15, 0, 0], name="g1")]
    # p0 is correct for both but nearer g1; p1 then takes g0; p2 finds nothing left
    preds = [pred("s", "chair", [0.1, 0, 0]), pred("s", "chair", [0.05, 0, 0]), pred("s", "chair", [0.07, 0, 0])]
    idx, err = match_scene(preds, gts)
    assert idx.tolist() == [1, 0, -1]
    np.testing.assert_allclose(err.translation_m[:2], [0.05, 0.05])
    assert np.isinf(err.translation_m[2])


def test_match_respects_class_and_gt_symmetry():
    gts = [gt("s", "table", [0, 0, 0], sym=SYM_ROTATE_UP_4)]
    assert match_scene([pred("s", "chair", [0, 0, 0])], gts)[0].tolist() == [-1]
    assert match_scene([pred("s", "table", [0, 0, 0], yaw=90)], gts)[0].tolist() == [0]
    gts_none = [gt("s", "table", [0, 0, 0])]
    assert match_scene([pred("s", "table", [0, 0, 0], yaw=90)], gts_none)[0].tolist() == [-1]


def test_evaluate_nms_cap_and_averages_over_all_gt():
    gts = [
        gt("A", "chair", [0, 0, 0]), gt("A", "chair", [3, 0, 0]), gt("A", "table", [0, 0, 3]),
        gt("B", "chair", [0, 0, 0]), gt("B", "chair", [2, 0, 0]),  # B has no prediction at all
        gt("A", "lamp", [5, 5, 5]),  # not a Scan2CAD class: left out
    ]
    preds = [
        pred("A", "chair", [0.05, 0, 0], det=0.9, name="hit chair 0"),
        pred("A", "chair", [0.1, 0, 0], det=0.8, name="duplicate"),
        pred("A", "chair", [1.5, 0, 0], det=0.7, name="miss, the 2nd kept chair"),
        pred("A", "chair", [3.0, 0, 0], det=0.6, name="would hit chair 1 but capped"),
        pred("A", "table", [0, 0, 3.1], det=0.5, name="hit table"),
        pred("A", "lamp", [5, 5, 5], det=0.4, name="ignored"),
    ]
    ev = evaluate(preds, gts, ProtocolConfig(ranking="detector"))
    fates = [r["fate"] for r in ev.pred_records]
    assert fates == ["matched", "duplicate", "unmatched", "capped", "matched", "ignored_category"]
    assert ev.per_category["chair"].n_gt == 4 and ev.per_category["chair"].n_correct == 1
    assert ev.per_category["table"].n_gt == 1 and ev.per_category["table"].n_correct == 1
    assert "lamp" not in ev.per_category
    assert ev.cat_acc == pytest.approx((25.0 + 100.0) / 2)
    assert ev.inst_acc == pytest.approx(100.0 * 2 / 5)
    assert len(ev.gt_records) == 5 and sum(r["correct"] for r in ev.gt_records) == 2
    # the release's denominators: scene B left out
    rel = evaluate(preds, gts, ProtocolConfig(ranking="detector", count_scenes_without_predictions=False))
    assert rel.per_category["chair"].n_gt == 2
    assert rel.cat_acc == pytest.approx((50.0 + 100.0) / 2) and rel.inst_acc == pytest.approx(100.0 * 2 / 3)
    # without NMS and caps (scan level) the duplicate is merely unmatched and chair 1 is found
    scan = evaluate(preds, gts, ProtocolConfig.scan_level(ranking="detector"))
    assert scan.per_category["chair"].n_correct == 2
    assert [r["fate"] for r in scan.pred_records][:4] == ["matched", "unmatched", "unmatched", "matched"]


def test_ranking_decides_which_prediction_survives_the_cap():
    gts = [gt("A", "sofa", [0, 0, 0])]
    good = pred("A", "sofa", [0.02, 0, 0], det=0.6, fit=50.0)
    bad = pred("A", "sofa", [2.0, 0, 0], det=0.9, fit=10.0)
    assert evaluate([good, bad], gts, ProtocolConfig(ranking="detector")).inst_acc == 0.0
    assert evaluate([good, bad], gts, ProtocolConfig(ranking="fit")).inst_acc == 100.0


def test_evaluate_frames_pools_in_world_coordinates():
    rng = np.random.default_rng(3)
    T_world_from_cad = Transform9D(random_rotation(rng), np.array([1.0, 0.5, 2.0]), np.array([0.8, 1.1, 0.9]))
    gts = [GTInstance("S", "cabinet", T_world_from_cad, SYM_NONE, "S/0")]
    frames = []
    for f in range(3):
        T_world_from_cam = Transform9D(random_rotation(rng), rng.normal(size=3), np.ones(3))
        T_cam_from_cad = compose(inverse(T_world_from_cam), T_world_from_cad)
        frames.append(FramePrediction("S", f"{f:06d}", "cabinet", T_cam_from_cad, T_world_from_cam,
                                      detection_score=0.5 + 0.1 * f, fit_score=float(f)))
    world = frames[0].to_world().T_world_from_cad
    np.testing.assert_allclose(world.matrix(), T_world_from_cad.matrix(), atol=1e-9)
    ev = evaluate_frames(frames, gts)
    assert ev.inst_acc == 100.0
    fates = sorted(r["fate"] for r in ev.pred_records)
    assert fates == ["duplicate", "duplicate", "matched"]
    matched = next(r for r in ev.pred_records if r["fate"] == "matched")
    assert matched["source"] == "frame 000002"  # highest detector and fit ranks
    assert matched["translation_m"] == pytest.approx(0.0, abs=1e-9)


def test_unmatched_gt_reports_the_nearest_prediction():
    gts = [gt("A", "bed", [0, 0, 0])]
    ev = evaluate([pred("A", "bed", [0.5, 0, 0], fit=1.0, name="p")], gts)
    rec = ev.gt_records[0]
    assert not rec["correct"] and rec["nearest_unmatched"] and rec["translation_m"] == pytest.approx(0.5)


def test_a_ranking_on_fit_scores_needs_them():
    gts = [gt("A", "bed", [0, 0, 0]), gt("A", "bed", [2, 0, 0])]
    preds = [pred("A", "bed", [0, 0, 0], det=0.9), pred("A", "bed", [2, 0, 0], det=0.8)]
    for ranking in ("mixed", "fit"):
        with pytest.raises(InputError, match=rf"^ranking '{ranking}' reads fit scores and none of the 2 predictions "
                                             r"has one .*--ranking detector$"):
            evaluate(preds, gts, ProtocolConfig(ranking=ranking))
    assert evaluate(preds, gts, ProtocolConfig(ranking="detector")).inst_acc == 100.0
    assert evaluate([], gts).inst_acc == 0.0  # no predictions: nothing to rank, nothing refused


def test_predictions_of_unknown_scenes_are_counted():
    gts = [gt("A", "bed", [0, 0, 0]), gt("B", "sofa", [0, 0, 0])]
    preds = [pred("A", "bed", [0, 0, 0], fit=1.0), pred("Z", "bed", [0, 0, 0], fit=1.0),
             pred("Z", "sofa", [0, 0, 0], fit=1.0), pred("Y", "bed", [0, 0, 0], fit=1.0)]
    ev = evaluate(preds, gts)
    assert ev.unknown_scenes == {"Y": 1, "Z": 2} and ev.to_dict()["unknown_scenes"] == {"Y": 1, "Z": 2}
    assert ev.inst_acc == 50.0  # scene B counts, without predictions
    only_known = ProtocolConfig(categories=("sofa",))  # a scene whose GT is all filtered out is still known
    assert evaluate(preds[:1], gts, only_known).unknown_scenes == {}


def test_summarize_accuracy_all_classes():
    per, cat, inst = summarize_accuracy(["a", "a", "b"], [True, False, False], None)
    assert per["a"].accuracy == 50.0 and per["b"].accuracy == 0.0
    assert cat == 25.0 and inst == pytest.approx(100 / 3)
    assert summarize_accuracy([], [], None) == ({}, 0.0, 0.0)


def test_protocol_config_validation():
    with pytest.raises(ConfigError, match="ranking"):
        ProtocolConfig(ranking="median")
    cfg = ProtocolConfig.from_dict({"accuracy": {"max_rotation_deg": 10}, "categories": ["chair"]})
    assert cfg.accuracy.max_rotation_deg == 10 and cfg.categories == ("chair",)


def test_records_are_json_ready_with_missing_fit_scores():
    import json

    ev = evaluate([pred("A", "bed", [0, 0, 0], fit=None), pred("A", "bed", [3, 0, 0], fit=2.0)],
                  [gt("A", "bed", [0, 0, 0])], ProtocolConfig(ranking="fit", cap_per_class=False))
    assert ev.pred_records[0]["rank_score"] is None and ev.inst_acc == 100.0
    json.dumps(ev.to_dict(), allow_nan=False)
