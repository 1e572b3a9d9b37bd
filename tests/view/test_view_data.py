"""Reading what the commands write into the view's dataclasses (no viewer library needed)."""

import json

import numpy as np
import pytest
from view_fixtures import HEADER, PART_ROWS, write_run

from sufleca.errors import InputError
from sufleca.view.data import FAILED_COLOR, kind_of, read_alignment, read_dataset_run
from sufleca.viz import PALETTE


def test_demo_folder_reads_into_instances_with_posed_cads(demo_dir):
    data = json.loads((demo_dir / "result.json").read_text())
    view = read_alignment(demo_dir)
    assert len(view.instances) == data["n_objects"] == 5
    assert view.camera is not None and (view.camera.width, view.camera.height) == (640, 480)
    assert view.image is not None and view.image.shape == (480, 640, 3)
    assert view.overlay is not None and view.overlay.shape == (480, 640, 3)
    assert not np.array_equal(view.image, view.overlay)  # image.png is the input, not the drawing
    ok = [i for i in view.instances if i.status == "ok"]
    assert ok and all(i.has_cad for i in ok)
    for k, inst in enumerate(ok):
        assert inst.color == tuple(int(c) for c in PALETTE[k % len(PALETTE)])  # the overlay's colours
        assert inst.verification is not None and 0 <= inst.verification["depth_agreement"] <= 1
        assert inst.uncertainty is not None and len(inst.uncertainty["rotation_deg"]) == 3
        assert inst.errors is not None and "correct" in inst.errors


def test_demo_cads_are_the_meshes_posed_in_the_camera_frame(demo_dir):
    """scene.glb is in glTF's frame; turned back, each CAD is its mesh under result.json's T_cam_from_cad."""
    from sufleca.demo import make_demo_frame
    from sufleca.types import Transform9D

    data = json.loads((demo_dir / "result.json").read_text())
    _, meshes = make_demo_frame(data["scene_seed"], data["degrade"])
    view = read_alignment(demo_dir)
    for inst, row in zip(view.instances, data["objects"]):
        if not inst.has_cad:
            continue
        res = row["result"]
        T = Transform9D(np.array(res["R"]), np.array(res["t"]), np.array(res["s"]))
        expected = T.apply(meshes[row["instance_id"]].vertices)
        np.testing.assert_allclose(inst.vertices_cam, expected, atol=1e-4)


def test_demo_points_carry_the_colours_of_the_pixels_they_lift_from(demo_dir):
    view = read_alignment(demo_dir)
    cam, X = view.camera, view.points_cam
    assert len(X) > 1000 and np.all(X[:, 2] > 0)  # in front of the camera: the frame was turned back
    u = np.clip(np.round(X[:, 0] / X[:, 2] * cam.fx + cam.cx).astype(int), 0, cam.width - 1)
    v = np.clip(np.round(X[:, 1] / X[:, 2] * cam.fy + cam.cy).astype(int), 0, cam.height - 1)
    assert np.mean(np.all(view.image[v, u] == view.point_colors, axis=1)) > 0.95


def test_an_align_result_without_a_scene_is_one_failed_instance(tmp_path):
    (tmp_path / "result.json").write_text(json.dumps({
        "status": "too_few_matches", "R": None, "t": None, "s": None, "T_cam_from_cad": None, "fit_score": None,
        "n_correspondences": 3, "n_inliers": 0, "message": "3 matches, need 4", "cad": "/x/chair.ply",
        "confident": False, "uncertainty": None}))
    view = read_alignment(tmp_path)
    (inst,) = view.instances
    assert (inst.label, inst.status, inst.color, inst.has_cad) == ("chair", "too_few_matches", FAILED_COLOR, False)
    assert inst.message == "3 matches, need 4" and inst.confident is False
    assert view.camera is None and view.image is None and len(view.points_cam) == 0


@pytest.mark.parametrize("content, message", [("{not json", "not valid JSON"), ("[1, 2]", "expected a JSON object"),
                                              ('{"foo": 1}', "neither a result")])
def test_a_malformed_result_json_is_one_line(tmp_path, content, message):
    (tmp_path / "result.json").write_text(content)
    with pytest.raises(InputError, match=message):
        read_alignment(tmp_path)


def test_kind_of_tells_alignments_from_runs_and_refuses_the_rest(tmp_path, demo_dir):
    csv_path = write_run(tmp_path / "run", complete=False)
    assert kind_of(demo_dir) == "alignment" and kind_of(demo_dir / "result.json") == "alignment"
    assert kind_of(tmp_path / "run") == "dataset"
    assert kind_of(csv_path) == "dataset"  # not written yet (a partial run), but its parts are there
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds neither result.json"):
        kind_of(tmp_path / "empty")
    with pytest.raises(InputError, match="does not exist"):
        kind_of(tmp_path / "nothing")


def test_a_partial_run_reads_its_parts_sorted(tmp_path):
    csv_path = write_run(tmp_path / "run", complete=False)
    for where in (tmp_path / "run", csv_path, csv_path.with_name("pred.csv.parts")):
        run = read_dataset_run(where)
        assert not run.complete and run.csv_path is None and run.parts_dir is not None
        assert len(run.rows) == sum(len(r) for r in PART_ROWS.values())
        assert [(r.scene, r.frame, r.instance) for r in run.rows] == sorted((r.scene, r.frame, r.instance)
                                                                            for r in run.rows)
    assert run.frames() == {"scene0000_00": ["000000"], "scene0001_00": ["000000", "000100"]}
    failed = run.rows_of("scene0001_00", "000000")[0]
    assert (failed.instance, failed.status, failed.t, failed.fit_score) == (1, "too_few_matches", None, None)
    assert failed.category_name == "table"
    assert run.status_counts() == {"ok": 3, "too_few_matches": 1}


def test_a_damaged_part_is_left_out_and_a_cut_row_is_one_line(tmp_path, capsys):
    csv_path = write_run(tmp_path / "run", complete=False)
    part = csv_path.with_name("pred.csv.parts") / "scene0000_00__000000.csv"
    part.write_bytes(part.read_bytes()[:50])  # cut short, as a crash of a foreign writer could leave it
    run = read_dataset_run(csv_path)
    assert len(run.rows) == sum(len(r) for r in PART_ROWS.values()) - 1
    assert f"sufleca view: {part} left out: no end line" in capsys.readouterr().err
    cut = tmp_path / "cut.csv"
    cut.write_text(HEADER + "\n" + PART_ROWS["scene0001_00__000100.csv"][0][:40] + "\n")
    with pytest.raises(InputError, match=rf"^{cut}:2: not a `sufleca predict` row \(TypeError"):
        read_dataset_run(cut)


def test_a_complete_run_reads_its_csv_eval_and_sweeps(run_dir):
    run = read_dataset_run(run_dir)
    assert run.complete and run.csv_path == run_dir / "pred.csv"
    ok = run.rows_of("scene0001_00", "000100")[0]
    assert ok.t == (0.1, 0.0, 2.0) and ok.q_wxyz == (0.7071, 0.0, 0.7071, 0.0) and ok.fit_score == 75.25
    (ev,) = run.evals  # found in the sub-folder eval/
    assert (ev.mode, ev.cat_acc, ev.n_gt, ev.per_category["chair"]) == ("scenes", 25.0, 3, (50.0, 2, 1))
    assert ev.thresholds["max_rotation_deg"] == 20.0
    (sweep,) = run.sweeps
    assert sweep.name == "tiny" and set(sweep.curves) == {"paper", "full"}


def test_extra_eval_files_and_bad_ones(run_dir, tmp_path):
    other = tmp_path / "elsewhere"
    other.mkdir()
    (other / "eval_scan2cad.json").write_text((run_dir / "eval" / "eval_scenes.json").read_text()
                                              .replace('"scenes"', '"scan2cad"'))
    assert sorted(e.mode for e in read_dataset_run(run_dir, [other]).evals) == ["scan2cad", "scenes"]
    with pytest.raises(InputError, match="--eval: .* does not exist"):
        read_dataset_run(run_dir, [tmp_path / "missing"])
    (run_dir / "eval" / "eval_scenes.json").write_text('{"mode": "scenes"}')
    with pytest.raises(InputError, match="not an eval_<mode>.json"):
        read_dataset_run(run_dir)


def test_a_folder_with_two_runs_asks_which(run_dir):
    (run_dir / "other.csv").write_text("")
    with pytest.raises(InputError, match="several runs"):
        read_dataset_run(run_dir)
