"""The view's tables: what each shows, and that Markdown and HTML keep cells intact."""

from sufleca.view.data import Instance, read_dataset_run
from sufleca.view.tables import (
    eval_table,
    fmt,
    frame_table,
    instance_table,
    run_summary,
    to_html,
    to_markdown,
)


def make_instance(**over):
    base = {"index": 0, "label": "0:chair", "status": "ok", "fit_score": 81.234, "confident": False,
            "n_correspondences": 90, "n_inliers": 60, "message": "", "color": (1, 2, 3),
            "verification": {"score": 1.5, "depth_agreement": 0.12, "free_space": 0.2},
            "uncertainty": {"rotation_deg": [0.5, 2.5, 1.0], "translation_cm": [1.0, 3.0, 2.0],
                            "scale_pct": [float("nan"), 4.0, 1.0]}}
    base.update(over)
    return Instance(**base)


def test_instance_table_shows_fit_verification_and_largest_std():
    head, rows = instance_table(make_instance())
    got = dict(map(tuple, rows))
    assert head == ["", "0:chair"]
    assert got["fit score"] == "81.23" and got["confident"] == "NO" and got["inliers / matches"] == "60 / 90"
    assert got["depth agreement"] == "0.120" and got["free space"] == "0.200" and "silhouette" not in got
    assert got["std rotation (°)"] == "2.50" and got["std translation (cm)"] == "3.00"
    assert "error t (cm)" not in got  # no ground truth outside the demo


def test_instance_table_of_a_failure_and_of_the_demo():
    got = dict(map(tuple, instance_table(make_instance(status="ransac_failed", fit_score=None, confident=None,
                                                        verification=None, uncertainty=None,
                                                        message="no consensus"))[1]))
    assert got["fit score"] == "-" and got["confident"] == "-" and got["message"] == "no consensus"
    assert not any(k.startswith("std") for k in got)
    demo = dict(map(tuple, instance_table(make_instance(errors={"translation_m": 0.031, "rotation_deg": 2.0,
                                                                 "scale_pct": None, "correct": True}))[1]))
    assert demo["error t (cm)"] == "3.1" and demo["error s (%)"] == "-" and demo["correct (GT)"] == "yes"


def test_markdown_and_html_escape_their_cells():
    table = (["a", "b"], [["x|y", "<b>&"]])
    md = to_markdown(table).splitlines()
    assert md == ["| a | b |", "| --- | --- |", "| x\\|y | <b>& |"]
    assert "<td>&lt;b&gt;&amp;</td>" in to_html(table) and "<th>a</th>" in to_html(table)
    assert fmt(float("nan")) == "-" and fmt(None) == "-" and fmt(1.0, 1) == "1.0"


def test_run_tables(run_dir):
    run = read_dataset_run(run_dir)
    summary = dict(map(tuple, run_summary(run)[1]))
    assert summary["scenes / frames"] == "2 / 3" and summary["detections"] == "4"
    assert summary["status ok"] == "3" and summary["state"].startswith("complete")
    _head, rows = frame_table(run.rows_of("scene0001_00", "000000"))
    assert [r[:4] for r in rows] == [["1", "table", "table-7", "too_few_matches"], ["2", "chair", "chair-1", "ok"]]
    assert rows[0][-1] == "-" and rows[1][-2] == "0.50, 0.20, 1.00"
    _, acc = eval_table(run.evals[0])
    assert acc[-2] == ["cat. mean", "3", "1", "25.0"] and acc[-1][-1] == "33.3"
