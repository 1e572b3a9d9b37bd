"""The ScanNet25k layout: our synthetic frames written in it and read back, and `sufleca predict` on it."""

import csv
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from sufleca.data.scannet25k import ScanNet25k, scene_name
from sufleca.errors import InputError
from sufleca.eval.scan2cad import read_annotations
from sufleca.geometry.transforms import compose
from sufleca.predict import COLUMNS, frame_rows, predict
from sufleca.types import AlignmentResult, Transform9D


def test_export_reads_back(export):
    frames, root = export
    data = ScanNet25k(root, depth="true")
    assert len(data.frames) == len(frames) == 4 and len({r.scene for r in data.frames}) == 2
    gt = {(g.scene_id, g.cad_id): g for g in read_annotations(root / "full_annotations.json")}
    by_scene = {}
    for f in frames:
        by_scene.setdefault(scene_name(f.scene_id), []).append(f)
    for ref in data.frames:
        f = by_scene[ref.scene][int(ref.frame) // 100]
        loaded = data.load(ref)
        np.testing.assert_allclose(loaded.T_world_from_cam.matrix(), f.T_world_from_cam.matrix(), atol=1e-8)
        assert (loaded.camera.fx, loaded.camera.cy) == pytest.approx((f.camera.fx, f.camera.cy))
        np.testing.assert_allclose(loaded.depth, np.round(f.depth_gt * 1000) / 1000, atol=1e-6)  # millimetres
        assert np.abs(loaded.image.astype(int) - f.rgb).mean() < 4  # JPEG
        assert len(ref.detections) == len(f.objects)
        for det, o in zip(ref.detections, f.objects):
            np.testing.assert_array_equal(loaded.labels == det.index, f.masks == o.instance_id)
            assert det.category == o.category and data.cad_path(det).is_file()
            # the annotation's world pose is the frame's camera pose times the object's camera pose
            g = gt[(ref.scene, det.model_id)]
            T = compose(f.T_world_from_cam, o.T_cam_from_cad)
            np.testing.assert_allclose(g.T_world_from_cad.matrix(), T.matrix(), atol=1e-6)
    assert ScanNet25k(root).depth_folder == "finetuned_depth"


class _AlignManyOnly:
    """A stand-in aligner defined by its ``align_many``: ``prepare_many`` keeps the arguments and
    ``align_prepared`` passes them on (``predict`` calls the two halves)."""

    def prepare_many(self, image, depth, camera, *, masks, detection_scores):
        return image, depth, camera, masks, detection_scores

    def align_prepared(self, prepared, cads):
        image, depth, camera, masks, scores = prepared
        return self.align_many(image, depth, camera, masks=masks, cads=cads, detection_scores=scores)


class _OracleAligner(_AlignManyOnly):
    """Returns the true camera-frame pose of each mask (from the source frames); the objects whose
    mesh file is in ``wrong`` come 2 m off along the camera's x axis."""

    def __init__(self, frames, wrong=frozenset()):
        self.frames = list(frames)
        self.wrong = wrong

    def align_many(self, image, depth, camera, *, masks, cads, detection_scores):
        out = []
        for m in masks:
            for f in self.frames:
                for o in f.objects:
                    if f.masks.shape == m.shape and np.array_equal(f.masks == o.instance_id, m):
                        T = o.T_cam_from_cad
                        if o.mesh_file in self.wrong:
                            T = Transform9D(T.R, T.t + np.array([2.0, 0.0, 0.0]), T.s)
                        out.append(AlignmentResult("ok", T, fit_score=1.0))
        assert len(out) == len(masks)
        return out


class _FailingAligner(_AlignManyOnly):
    def align_many(self, image, depth, camera, *, masks, cads, detection_scores):
        return [AlignmentResult("ransac_failed", message="forced") for _ in masks]


def test_prediction_rows_are_world_poses(export):
    frames, root = export
    data = ScanNet25k(root)
    gt = {(g.scene_id, g.cad_id): g for g in read_annotations(root / "full_annotations.json")}
    rows = [r for ref in data.frames for r in frame_rows(data, ref, _OracleAligner(frames))]
    assert len(rows) == sum(len(f.objects) for f in frames)
    for r in rows:
        row = dict(zip(COLUMNS, r))
        g = gt[(row["id_scan"], row["alignedModelId"])].T_world_from_cad
        assert row["status"] == "ok"
        np.testing.assert_allclose([float(row[k]) for k in ("tx", "ty", "tz")], g.t, atol=1e-6)
        np.testing.assert_allclose([float(row[k]) for k in ("sx", "sy", "sz")], g.s, atol=1e-6)
        q = np.array([float(row[k]) for k in ("qw", "qx", "qy", "qz")])
        from sufleca.geometry.transforms import matrix_from_quat

        np.testing.assert_allclose(matrix_from_quat(q), g.R, atol=1e-6)


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def test_predict_resumes_and_workers_agree(export, tmp_path):
    _, root = export
    pools = tmp_path / "pools"
    full = predict(root, tmp_path / "a.csv", model="random", pool_cache=pools, progress=False)
    assert full["finished"] and full["rows"] == sum(len(r.detections) for r in ScanNet25k(root).frames)
    # stopped after 1 frame, then rerun: the same CSV
    part = predict(root, tmp_path / "b.csv", model="random", pool_cache=pools, limit=1, progress=False)
    assert not part["finished"] and not (tmp_path / "b.csv").exists()
    rest = predict(root, tmp_path / "b.csv", model="random", pool_cache=pools, progress=False)
    assert rest["done_before"] == 1 and rest["done_now"] == 3
    assert _csv(tmp_path / "a.csv") == _csv(tmp_path / "b.csv")
    two = predict(root, tmp_path / "c.csv", model="random", pool_cache=pools, workers=2, progress=False)
    assert two["finished"] and _csv(tmp_path / "c.csv") == _csv(tmp_path / "a.csv")
    header = _csv(tmp_path / "a.csv")[0]
    assert tuple(header) == COLUMNS


def test_bad_inputs_are_named_or_become_statuses(export, tmp_path):
    _, src = export
    root = tmp_path / "s25"
    shutil.copytree(src, root)
    data = ScanNet25k(root)
    ref = data.frames[0]
    per_frame = json.loads((root / "Dataset" / "roca_per_frame.json").read_text())
    key = f"{ref.scene}/color/{ref.frame}.jpg"
    # a detection whose mask id is absent and one whose CAD is unknown: statuses, the run goes on
    per_frame[key].append({"scene_cad_id": ["03001627", "no-such-chair"], "score": 0.5})
    per_frame[key].append({"scene_cad_id": ["03001627", "no-such-chair-2"], "score": 0.5})
    (root / "Dataset" / "roca_per_frame.json").write_text(json.dumps(per_frame))
    data = ScanNet25k(root)
    rows = frame_rows(data, data.frames[0], _FailingAligner())
    assert [r[-1] for r in rows] == ["ransac_failed"] * (len(rows) - 2) + ["no_mask", "no_mask"]
    assert all(r[5:15] == [""] * 10 for r in rows)  # no pose for a detection that was not aligned
    labels = np.asarray(Image.open(root / "Images" / ref.scene / "roca_sam_masks" / f"{ref.frame}.png")).copy()
    labels[:5, :5] = len(per_frame[key])  # the last detection now has a mask: its CAD is missing
    Image.fromarray(labels).save(root / "Images" / ref.scene / "roca_sam_masks" / f"{ref.frame}.png")
    rows = frame_rows(data, data.frames[0], _FailingAligner())
    assert rows[-1][-1] == "cad_missing"
    # a class outside the benchmark's nine: a status (the authors drop such detections)
    per_frame[key].append({"scene_cad_id": ["04379243x", "odd"], "score": 0.5})
    (root / "Dataset" / "roca_per_frame.json").write_text(json.dumps(per_frame))
    data = ScanNet25k(root)
    assert frame_rows(data, data.frames[0], _FailingAligner())[-1][-1] == "other_category"
    # frames the authors skip: a non-finite pose, a missing mask file -> every detection gets the status
    pose_file = root / "Images" / ref.scene / "pose" / f"{ref.frame}.txt"
    good_pose = pose_file.read_text()
    pose_file.write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")
    rows = frame_rows(data, data.frames[0], _FailingAligner())
    assert {r[-1] for r in rows} == {"bad_pose"} and len(rows) == len(data.frames[0].detections)
    pose_file.write_text(good_pose)
    mask_file = root / "Images" / ref.scene / "roca_sam_masks" / f"{ref.frame}.png"
    mask_file.rename(mask_file.with_suffix(".bak"))
    assert {r[-1] for r in frame_rows(data, data.frames[0], _FailingAligner())} == {"no_mask_file"}
    mask_file.with_suffix(".bak").rename(mask_file)
    # a malformed pose and a missing depth file: one line naming the file
    pose_file.write_text("1 2 x\n")
    with pytest.raises(InputError, match=r"pose: .*\.txt"):
        data.load(ref)
    pose_file.write_text("1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(InputError, match=r"pose: .*\.txt: expected a 4x4"):
        data.load(ref)
    other = data.frames[1]
    (root / "Images" / other.scene / "finetuned_depth" / f"{other.frame}.png").unlink()
    with pytest.raises(InputError, match=r"finetuned_depth/.*\.png: file not found"):
        data.load(other)
    with pytest.raises(InputError, match="--depth"):
        ScanNet25k(root, depth="sensor")
    # only the scenes of scan2cad_val_scenes.json (when present), as the authors' evaluation reads
    listed = root / "Dataset" / "scan2cad_val_scenes.json"
    listed.write_text(json.dumps({ref.scene: []}))
    assert {f.scene for f in ScanNet25k(root).frames} == {ref.scene}
    assert len({f.scene for f in ScanNet25k(root, val_scenes=False).frames}) == 2
    listed.unlink()
    assert len({f.scene for f in ScanNet25k(root).frames}) == 2


def test_predict_cli_and_eval_read_the_csv(export, tmp_path, capsys):
    from sufleca.cli import main
    from sufleca.eval.scan2cad import read_predictions_csv

    _, root = export
    out = tmp_path / "pred.csv"
    assert main(["predict", "--data", str(root), "--out", str(out), "--model", "random", "--no-progress",
                 "--pool-cache", str(tmp_path / "pools")]) == 0
    assert "wrote" in capsys.readouterr().out
    rows = _csv(out)[1:]
    preds = read_predictions_csv(out)
    assert len(preds) == sum(r[-1] == "ok" for r in rows) > 0  # rows without a pose are skipped
    header = _csv(out)[0]
    for r in rows:  # render-and-compare verification (the default) says for every aligned row
        row = dict(zip(header, r))
        if row["status"] == "ok":
            assert row["confident"] in ("0", "1") and np.isfinite(float(row["verify_score"]))
        else:
            assert row["confident"] == row["verify_score"] == ""
    # --fuse: the same run (every frame done) then fuses its rows into one row per object
    objects = tmp_path / "objects.csv"
    assert main(["predict", "--data", str(root), "--out", str(out), "--model", "random", "--no-progress",
                 "--pool-cache", str(tmp_path / "pools"), "--fuse", str(objects)]) == 0
    printed = capsys.readouterr().out
    assert "0 now" in printed and f"detections to {objects}" in printed
    fused = _csv(objects)
    assert fused[0][:2] == ["id_scan", "object"] and len(fused) > 1
    assert main(["predict", "--data", str(root), "--out", str(out), "--refine"]) == 2
    assert "need --fuse" in capsys.readouterr().err
    assert main(["predict", "--data", str(root), "--out", str(out), "--fuse", str(out)]) == 2
    assert main(["predict", "--data", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert main(["predict", "--data", str(root), "--out", str(tmp_path), "--model", "random"]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_eval_scenes_reads_the_predict_csv(export, tmp_path, capsys):
    """Oracle rows (the true world poses) in the CSV: the scene-level protocol finds every object."""
    import json as _json

    from sufleca.cli import main
    from sufleca.resume import write_csv_atomic

    frames, root = export
    data = ScanNet25k(root)
    rows = [r for ref in data.frames for r in frame_rows(data, ref, _OracleAligner(frames))]
    write_csv_atomic(tmp_path / "oracle.csv", rows, header=COLUMNS)
    assert main(["eval", "scenes", "--annotations", str(root / "full_annotations.json"), "--predictions",
                 str(tmp_path / "oracle.csv"), "--out", str(tmp_path / "ev")]) == 0
    ev = _json.loads((tmp_path / "ev" / "eval_scenes.json").read_text())
    n_gt = len(read_annotations(root / "full_annotations.json"))
    assert ev["n_gt"] == n_gt and ev["inst_acc"] == pytest.approx(100.0)
    # every other object 2 m off in all its frames: the scene-level accuracy is the share of the others
    objects = sorted({o.mesh_file for f in frames for o in f.objects})
    wrong = frozenset(objects[::2])
    rows = [r for ref in data.frames for r in frame_rows(data, ref, _OracleAligner(frames, wrong))]
    write_csv_atomic(tmp_path / "half.csv", rows, header=COLUMNS)
    assert main(["eval", "scenes", "--annotations", str(root / "full_annotations.json"), "--predictions",
                 str(tmp_path / "half.csv"), "--out", str(tmp_path / "ev2")]) == 0
    ev = _json.loads((tmp_path / "ev2" / "eval_scenes.json").read_text())
    assert len(objects) == n_gt and 0 < len(wrong) < n_gt
    assert ev["inst_acc"] == pytest.approx(100.0 * (n_gt - len(wrong)) / n_gt)


@pytest.mark.slow
def test_predict_retrieve_replaces_or_fills_the_cads(export, tmp_path):
    from sufleca.models.registry import load_featurizer
    from sufleca.retrieval import build_index, discover_cads

    _, src = export
    root = tmp_path / "s25"
    shutil.copytree(src, root)
    feat = load_featurizer("random")
    small = {"views_per_ring": (6,), "distance_factors": (1.0,)}
    from sufleca.retrieval import TemplateConfig

    build_index(discover_cads([root / "cads"]), feat, TemplateConfig.from_dict(small), out=tmp_path / "idx",
                progress=False)
    pools = tmp_path / "pools"
    plain = predict(root, tmp_path / "plain.csv", model="random", pool_cache=pools, progress=False)
    assert plain["finished"]
    # only where the CAD is missing: with every CAD present, the same CSV
    same = predict(root, tmp_path / "same.csv", model="random", pool_cache=pools, progress=False,
                   retrieve=tmp_path / "idx", verify_top=2, retrieve_only_missing=True)
    assert same["finished"] and _csv(tmp_path / "same.csv") == _csv(tmp_path / "plain.csv")
    # a detection whose CAD file is gone gets a retrieved CAD of its class instead of cad_missing
    data = ScanNet25k(root)
    per_class = {}
    for f in data.frames:
        for d in f.detections:
            per_class.setdefault(d.catid, set()).add(d.model_id)
    frame, det = next((f, d) for f in data.frames for d in f.detections if len(per_class[d.catid]) > 1)
    gone = data.cad_path(det)
    gone.rename(gone.with_suffix(".bak"))
    build_index(discover_cads([root / "cads"]), feat, TemplateConfig.from_dict(small), out=tmp_path / "idx2",
                progress=False)  # the library without it
    filled = predict(root, tmp_path / "filled.csv", model="random", pool_cache=pools, progress=False,
                     retrieve=tmp_path / "idx2", verify_top=2, retrieve_only_missing=True)
    assert filled["finished"]
    row = next(r for r in _csv(tmp_path / "filled.csv")[1:] if r[:3] == [frame.scene, frame.frame, str(det.index)])
    assert row[3] == det.catid and row[4] != det.model_id and row[-1] not in ("cad_missing", "retrieval_failed")
    assert (root / "cads" / row[3] / row[4] / "models" / "model_normalized.obj").is_file()
    gone.with_suffix(".bak").rename(gone)
    # every detection retrieves: each row names a CAD of its own class that exists in the library
    every = predict(root, tmp_path / "every.csv", model="random", pool_cache=pools, progress=False,
                    retrieve=tmp_path / "idx", verify_top=2)
    assert every["rows"] == plain["rows"]
    for r in _csv(tmp_path / "every.csv")[1:]:
        assert (root / "cads" / r[3] / r[4] / "models" / "model_normalized.obj").is_file()
    with pytest.raises(InputError, match="--verify-top"):
        predict(root, tmp_path / "bad.csv", model="random", retrieve=tmp_path / "idx", verify_top=0, progress=False)
