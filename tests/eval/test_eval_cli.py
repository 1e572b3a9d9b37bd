import json

import numpy as np
import pytest

from sufleca.cli import main
from sufleca.eval.protocol import FramePrediction, Prediction
from sufleca.eval.scan2cad import parse_annotations, write_frame_predictions, write_predictions_csv
from sufleca.geometry.transforms import compose, inverse, random_rotation
from sufleca.types import Transform9D


def _annotations():
    models = []
    for j, (cat, t) in enumerate([("03001627", [0, 0, 1]), ("03001627", [2, 0, 1]), ("04379243", [1, 0, 3]),
                                  ("02871439", [4, 0, 0])]):
        models.append({"catid_cad": cat, "id_cad": f"m{j}", "sym": "__SYM_NONE", "center": [0.05, 0.1, 0.0],
                       "bbox": [0.3, 0.4, 0.3],
                       "trs": {"translation": t, "rotation": [np.cos(0.2), 0, np.sin(0.2), 0], "scale": [0.9, 1, 1.1]}})
    scan = {"id_scan": "scene0100_00", "aligned_models": models,
            "trs": {"translation": [0.5, 0.0, -1.0], "rotation": [1, 0, 0, 0], "scale": [1, 1, 1]}}
    empty = {"id_scan": "scene0200_00", "trs": scan["trs"], "aligned_models": [dict(models[0], id_cad="x")]}
    return [scan, empty]


@pytest.fixture()
def files(tmp_path):
    ann = _annotations()
    a = tmp_path / "full_annotations.json"
    a.write_text(json.dumps(ann))
    return ann, a


def test_eval_scan2cad_csv(files, tmp_path, capsys):
    ann, a = files
    gts = parse_annotations(ann, "none")
    # predictions = GT of scan 0100 except the bookshelf, which is off by 30 cm; none for scan 0200
    preds = [Prediction(g.scene_id, g.category, g.T_world_from_cad, 0.9) for g in gts[:3]]
    bs = gts[3].T_world_from_cad
    preds.append(Prediction(gts[3].scene_id, "bookshelf", Transform9D(bs.R, bs.t + [0.3, 0, 0], bs.s), 0.5))
    csv = write_predictions_csv(tmp_path / "p.csv", preds)
    out = tmp_path / "out"
    assert main(["eval", "scan2cad", "--annotations", str(a), "--predictions", str(csv), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| chair" in text and "cat. (mean over classes)" in text
    res = json.loads((out / "eval_scan2cad.json").read_text())
    # chair 2/3 (one chair of scan 0200 has no prediction), table 1/1, bookshelf 0/1
    assert res["per_category"]["chair"] == {"accuracy": pytest.approx(200 / 3), "n_gt": 3, "n_correct": 2}
    assert res["cat_acc"] == pytest.approx((200 / 3 + 100 + 0) / 3)
    assert res["inst_acc"] == pytest.approx(60.0)
    assert len(res["instances"]) == 5 and res["center"] == "none" and res["predictions_file"] == str(csv)
    assert len(res["predictions"]) == 4
    shelf = next(r for r in res["instances"] if r["category"] == "bookshelf")
    assert shelf["translation_m"] == pytest.approx(0.3) and not shelf["correct"]
    # the release's denominators leave scan 0200 out
    assert main(["eval", "scan2cad", "--annotations", str(a), "--predictions", str(csv), "--out", str(out),
                 "--exclude-scenes-without-predictions"]) == 0
    assert json.loads((out / "eval_scan2cad.json").read_text())["inst_acc"] == pytest.approx(75.0)
    # a looser threshold makes the bookshelf correct
    assert main(["eval", "scan2cad", "--annotations", str(a), "--predictions", str(csv), "--out", str(out),
                 "--max-translation-cm", "35"]) == 0
    assert json.loads((out / "eval_scan2cad.json").read_text())["per_category"]["bookshelf"]["accuracy"] == 100.0
    # predictions made in the plain frame are off by the centre offset under the scan2cad convention
    assert main(["eval", "scan2cad", "--annotations", str(a), "--predictions", str(csv), "--out", str(out),
                 "--center", "scan2cad", "--max-translation-cm", "5"]) == 0
    assert json.loads((out / "eval_scan2cad.json").read_text())["n_correct"] == 0


def test_eval_scenes_jsonl(files, tmp_path, capsys):
    ann, a = files
    gts = parse_annotations(ann, "none")
    rng = np.random.default_rng(0)
    frames = []
    for f in range(2):  # every object seen in two frames: the second sighting is a duplicate
        cam = Transform9D(random_rotation(rng), rng.normal(size=3), np.ones(3))
        for g in gts:
            frames.append(FramePrediction(g.scene_id, f"{f:06d}", g.category,
                                          compose(inverse(cam), g.T_world_from_cad), cam, 0.8, 10.0 + f))
    p = write_frame_predictions(tmp_path / "frames.jsonl", frames)
    out = tmp_path / "out"
    assert main(["eval", "scenes", "--annotations", str(a), "--predictions", str(p), "--out", str(out)]) == 0
    res = json.loads((out / "eval_scenes.json").read_text())
    assert res["inst_acc"] == pytest.approx(100.0) and res["cat_acc"] == pytest.approx(100.0)
    fates = [r["fate"] for r in res["predictions"]]
    assert fates.count("matched") == 5 and fates.count("duplicate") == 5
    assert "scene-level" in capsys.readouterr().out


def test_eval_bad_input_exits_2_with_one_line(files, tmp_path, capsys):
    _, a = files
    bad = tmp_path / "bad.csv"
    bad.write_text("scanId,objectCategory,alignedModelId,tx,ty,tz,qw,qx,qy,qz,sx,sy,sz\n"
                   "scene0100_00,chair,m0,0,0,oops,1,0,0,0,1,1,1\n")
    assert main(["eval", "scan2cad", "--annotations", str(a), "--predictions", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.csv line 2" in err[0] and "tz='oops'" in err[0]
    assert main(["eval", "scan2cad", "--annotations", str(tmp_path / "none.json"), "--predictions", str(bad)]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_eval_scenes_says_its_ranking_refuses_mixed_without_fit_and_names_unknown_scenes(files, tmp_path, capsys):
    ann, a = files
    gts = parse_annotations(ann, "none")
    # the oracle without fit scores (a CSV with no fit_score column), plus rows of a scene not annotated
    preds = [Prediction(g.scene_id, g.category, g.T_world_from_cad, 0.9) for g in gts]
    preds += [Prediction("scene0999_00", "chair", gts[0].T_world_from_cad, 0.9)] * 2
    csv = write_predictions_csv(tmp_path / "p.csv", preds)
    text = csv.read_text().splitlines()
    col = text[0].split(",").index("fitScore")
    csv.write_text("\n".join(",".join(c for k, c in enumerate(line.split(",")) if k != col) for line in text) + "\n")
    assert main(["eval", "scenes", "--annotations", str(a), "--predictions", str(csv)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ranking 'mixed' reads fit scores and none of the 7 predictions has one" in err[0] \
        and "--ranking detector" in err[0]
    assert main(["eval", "scenes", "--annotations", str(a), "--predictions", str(csv), "--ranking", "detector"]) == 0
    cap = capsys.readouterr()
    assert "ranking 'detector'" in cap.out
    assert cap.err.strip() == ("warning: 2 predictions of 1 scenes without annotations are not scored: "
                               "scene0999_00")
