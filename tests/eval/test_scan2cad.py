import copy
import json

import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.eval.errors import SYM_ROTATE_UP_2
from sufleca.eval.protocol import FramePrediction, Prediction
from sufleca.eval.scan2cad import (
    CATID_TO_CLASS,
    category_name,
    parse_annotations,
    read_annotations,
    read_frame_predictions,
    read_predictions_csv,
    trs_matrix,
    write_frame_predictions,
    write_predictions_csv,
)
from sufleca.geometry.transforms import matrix_from_quat, random_rotation
from sufleca.types import Transform9D

Q_SCAN = [np.cos(np.pi / 12), 0.0, 0.0, np.sin(np.pi / 12)]  # 30 deg about z
Q_CAD = [np.cos(np.pi / 8), 0.0, np.sin(np.pi / 8), 0.0]  # 45 deg about y

ANNOT = [{
    "id_scan": "scene0001_00",
    "trs": {"translation": [1.0, 2.0, 3.0], "rotation": Q_SCAN, "scale": [1.0, 1.0, 1.0]},
    "aligned_models": [
        {"catid_cad": "03001627", "id_cad": "chair-a", "sym": "__SYM_NONE",
         "trs": {"translation": [0.5, 0.0, 1.0], "rotation": Q_CAD, "scale": [0.8, 1.2, 0.5]},
         "center": [0.1, -0.2, 0.3], "bbox": [0.4, 0.5, 0.4]},
        {"catid_cad": "04379243", "id_cad": "table-b", "sym": "__SYM_ROTATE_UP_2",
         "trs": {"translation": [2.0, 0.0, 1.0], "rotation": [1.0, 0.0, 0.0, 0.0], "scale": [1.0, 1.0, 1.0]},
         "center": [0.0, 0.0, 0.0], "bbox": [1.0, 0.4, 0.6]},
        {"catid_cad": "03636649", "id_cad": "lamp-c", "sym": "__SYM_ROTATE_UP_INF",
         "trs": {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0], "scale": [1.0, 1.0, 1.0]},
         "center": [0.0, 0.0, 0.0], "bbox": [0.2, 0.5, 0.2]},
    ],
}]


def test_gt_is_inv_scan_times_cad():
    gts = parse_annotations(ANNOT, "none")
    assert [g.category for g in gts] == ["chair", "table", "03636649"]
    assert gts[1].symmetry == SYM_ROTATE_UP_2 and gts[0].cad_id == "chair-a"
    assert gts[0].instance_id == "scene0001_00/0"
    m = ANNOT[0]["aligned_models"][0]["trs"]
    s = ANNOT[0]["trs"]
    expect = np.linalg.inv(trs_matrix(s["translation"], s["rotation"], s["scale"])) @ trs_matrix(
        m["translation"], m["rotation"], m["scale"])
    np.testing.assert_allclose(gts[0].T_world_from_cad.matrix(), expect, atol=1e-12)
    np.testing.assert_allclose(gts[0].T_world_from_cad.s, [0.8, 1.2, 0.5], atol=1e-12)


def test_center_conventions_differ_by_exactly_the_center_offset():
    none = parse_annotations(ANNOT, "none")[0].T_world_from_cad
    s2c = parse_annotations(ANNOT, "scan2cad")[0].T_world_from_cad
    c = np.array(ANNOT[0]["aligned_models"][0]["center"])
    np.testing.assert_allclose(s2c.R, none.R, atol=1e-12)
    np.testing.assert_allclose(s2c.s, none.s, atol=1e-12)
    np.testing.assert_allclose(s2c.t, none.t - none.linear() @ c, atol=1e-12)
    # a CAD point p in the scan2cad frame is the point p - center of the plain frame
    p = np.array([[0.3, 0.1, -0.2]])
    np.testing.assert_allclose(s2c.apply(p), none.apply(p - c), atol=1e-12)


def test_trs_matrix_convention():
    M = trs_matrix([1, 2, 3], Q_CAD, [2, 3, 4])
    np.testing.assert_allclose(M[:3, :3], matrix_from_quat(np.array(Q_CAD)) @ np.diag([2, 3, 4]))
    np.testing.assert_allclose(M[:3, 3], [1, 2, 3])


@pytest.mark.parametrize("path,mutate,msg", [
    ("$[0].trs.rotation", lambda a: a[0]["trs"].update(rotation=[1, 0, 0]), "list of 4 numbers"),
    ("$[0].aligned_models[1].trs.scale", lambda a: a[0]["aligned_models"][1]["trs"].update(scale=[1, 0, 1]),
     "must be > 0"),
    ("$[0].aligned_models[0].sym", lambda a: a[0]["aligned_models"][0].update(sym="__SYM_X"), "not one of"),
    ("$[0].aligned_models[2].catid_cad", lambda a: a[0]["aligned_models"][2].pop("catid_cad"), "missing"),
    ("$[0].aligned_models[0].trs.translation",
     lambda a: a[0]["aligned_models"][0]["trs"].update(translation=[0, "x", 0]), "finite numbers"),
    ("$[0].id_scan", lambda a: a[0].update(id_scan=7), "non-empty string"),
])
def test_malformed_annotations_name_the_json_path(tmp_path, path, mutate, msg):
    bad = copy.deepcopy(ANNOT)
    mutate(bad)
    f = tmp_path / "full_annotations.json"
    f.write_text(json.dumps(bad))
    with pytest.raises(InputError) as exc:
        read_annotations(f)
    assert str(f) in str(exc.value) and path in str(exc.value) and msg in str(exc.value)


def test_scan2cad_convention_needs_center(tmp_path):
    bad = copy.deepcopy(ANNOT)
    del bad[0]["aligned_models"][1]["center"]
    parse_annotations(bad, "none")
    with pytest.raises(InputError, match=r"aligned_models\[1\].center: missing"):
        parse_annotations(bad, "scan2cad")
    with pytest.raises(InputError, match="not valid JSON"):
        (tmp_path / "x.json").write_text("[{")
        read_annotations(tmp_path / "x.json")


def test_category_names():
    assert category_name("03001627") == "chair"
    assert category_name("3001627") == "chair"  # ROCA writes synset ids as integers
    assert category_name("Trashbin") == "bin"
    assert category_name("4379243") == "table"
    assert category_name("3636649") == "03636649"
    assert sorted(CATID_TO_CLASS.values()) == ["bathtub", "bed", "bin", "bookshelf", "cabinet", "chair",
                                               "display", "sofa", "table"]


HEADER = "scanId,objectCategory,alignedModelId,tx,ty,tz,qw,qx,qy,qz,sx,sy,sz"


def test_csv_reader(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text(HEADER + ",object_score\n"
                 "scene0001_00,3001627,chair-a,0.1,0.2,0.3,1,0,0,0,1,1,1,0.9\n"
                 "scene0001_00,table,,1,2,3,0,0,2,0,0.5,0.6,0.7,0.4\n")
    preds = read_predictions_csv(f)
    assert [p.category for p in preds] == ["chair", "table"]
    assert preds[0].detection_score == 0.9 and preds[0].fit_score is None
    np.testing.assert_allclose(preds[1].T_world_from_cad.R, np.diag([-1.0, 1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(preds[1].T_world_from_cad.s, [0.5, 0.6, 0.7])
    assert preds[1].source.endswith("line 3")


@pytest.mark.parametrize("row,msg", [
    ("scene0001_00,chair,a,0.1,abc,0.3,1,0,0,0,1,1,1", "ty='abc' is not a number"),
    ("scene0001_00,chair,a,0.1,0.2,0.3,0,0,0,0,1,1,1", "zero norm"),
    ("scene0001_00,chair,a,0.1,0.2,0.3,1,0,0,0,1,-1,1", "must be > 0"),
    ("scene0001_00,chair,a,0.1,0.2,0.3,1,0,0,0,1,1", "fewer fields"),
    ("scene0001_00,chair,a,0.1,0.2,0.3,1,0,0,0,1,1,1,7", "more fields"),
    (",chair,a,0.1,0.2,0.3,1,0,0,0,1,1,1", "scanId is empty"),
    ("scene0001_00,chair,a,0.1,0.2,nan,1,0,0,0,1,1,1", "not finite"),
])
def test_csv_reader_rejects_malformed_rows_with_the_line(tmp_path, row, msg):
    f = tmp_path / "p.csv"
    f.write_text(HEADER + "\nscene0001_00,chair,a,0,0,0,1,0,0,0,1,1,1\n" + row + "\n")
    with pytest.raises(InputError) as exc:
        read_predictions_csv(f)
    assert f"{f} line 3" in str(exc.value) and msg in str(exc.value)


def test_csv_reader_rejects_missing_columns(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("scanId,objectCategory,alignedModelId,tx,ty,tz,qw,qx,qy,qz,sx,sy\n")
    with pytest.raises(InputError, match="line 1: missing column.*sz"):
        read_predictions_csv(f)
    with pytest.raises(InputError, match="cannot read"):
        read_predictions_csv(tmp_path / "absent.csv")


def test_csv_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    preds = [Prediction("s1", "sofa", Transform9D(random_rotation(rng), rng.normal(size=3), rng.uniform(0.5, 2, 3)),
                        0.7, 12.5, SYM_ROTATE_UP_2, "cad-1"),
             Prediction("s2", "lamp", Transform9D.identity(), 0.2, None)]
    back = read_predictions_csv(write_predictions_csv(tmp_path / "out.csv", preds))
    for a, b in zip(preds, back):
        assert (a.scene_id, a.category, a.cad_id, a.detection_score, a.fit_score, a.symmetry) == \
            (b.scene_id, b.category, b.cad_id, b.detection_score, b.fit_score, b.symmetry)
        np.testing.assert_allclose(a.T_world_from_cad.matrix(), b.T_world_from_cad.matrix(), atol=1e-12)


def _frame_pred(rng):
    return FramePrediction("scene0002_00", "000030", "bed",
                           Transform9D(random_rotation(rng), rng.normal(size=3), rng.uniform(0.5, 2, 3)),
                           Transform9D(random_rotation(rng), rng.normal(size=3), np.ones(3)), 0.8, -3.5)


def test_frame_predictions_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    preds = [_frame_pred(rng) for _ in range(3)]
    back = read_frame_predictions(write_frame_predictions(tmp_path / "f.jsonl", preds))
    assert len(back) == 3
    for a, b in zip(preds, back):
        np.testing.assert_allclose(a.to_world().T_world_from_cad.matrix(), b.to_world().T_world_from_cad.matrix(),
                                   atol=1e-12)
        assert (b.scene_id, b.frame_id, b.category, b.fit_score) == (a.scene_id, a.frame_id, "bed", -3.5)


def test_frame_predictions_pose_forms_and_errors(tmp_path):
    rng = np.random.default_rng(2)
    R = random_rotation(rng)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, [1, 2, 3]
    ok = {"scene_id": "s", "frame_id": 4, "category": "02933112",
          "T_cam_from_cad": {"t": [0, 0, 2], "R": R.tolist(), "s": [1, 2, 1]},
          "T_world_from_cam": {"matrix": M.tolist()}}
    f = tmp_path / "f.jsonl"
    f.write_text(json.dumps(ok) + "\n\n")
    (p,) = read_frame_predictions(f)
    assert p.category == "cabinet" and p.frame_id == "4" and p.detection_score == 1.0 and p.fit_score is None
    np.testing.assert_allclose(p.T_world_from_cam.t, [1, 2, 3])
    cases = [
        ({**ok, "T_world_from_cam": {"t": [0, 0, 0], "q": [1, 0, 0, 0], "s": [2, 2, 2]}},
         "line 2: $.T_world_from_cam: a camera pose must be rigid"),
        ({**ok, "T_cam_from_cad": {"t": [0, 0, 2]}}, "line 2: $.T_cam_from_cad: expected a rotation"),
        ({k: v for k, v in ok.items() if k != "scene_id"}, "line 2: $.scene_id: missing"),
        ({**ok, "fit_score": "high"}, "line 2: $.fit_score"),
        ({**ok, "symmetry": "__SYM_ROTATE_UP_3"}, "line 2: $.symmetry"),
        ({**ok, "T_cam_from_cad": {"t": [0, 0, 2], "q": [1, 0, 0, 0], "s": [1, 0, 1]}},
         "line 2: $.T_cam_from_cad.s: scales must be > 0"),
    ]
    for obj, msg in cases:
        f.write_text(json.dumps(ok) + "\n" + json.dumps(obj) + "\n")
        with pytest.raises(InputError) as exc:
            read_frame_predictions(f)
        assert msg in str(exc.value), str(exc.value)
    f.write_text("{not json\n")
    with pytest.raises(InputError, match="line 1: not valid JSON"):
        read_frame_predictions(f)
