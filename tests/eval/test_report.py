import math

from sufleca.eval.report import (
    ablation_table,
    accuracy_table,
    format_table,
    median_error_table,
    plot_accuracy_curves,
    timing_table,
)


def test_format_table_layout():
    text = format_table(["name", "value"], [["a", 1.25], ["long name", None], ["c", math.inf]], digits=1)
    assert text.splitlines() == [
        "| name      | value |",
        "|-----------|-------|",
        "| a         |   1.2 |",
        "| long name |     - |",
        "| c         |   inf |",
    ]


def _summary():
    curve = {"thresholds": [5.0, 20.0], "cat_acc": [10.0, 50.0], "inst_acc": [12.0, 55.0]}
    return {
        "full": {"description": "mutual k-NN + filter", "cat_acc": 50.0, "inst_acc": 55.0,
                 "per_category": {"chair": 40.0, "table": 60.0},
                 "median_errors": {"all": {"translation_cm": 12.0, "rotation_deg": 8.0, "scale_pct": None}},
                 "per_instance_ms": {"featurize": 10.0, "total": 20.0}, "status_counts": {"ok": 3, "ransac_failed": 1},
                 "curves": {"translation": curve, "rotation": curve, "scale": curve}},
        "nn": {"description": "NN", "cat_acc": 20.0, "inst_acc": 25.0, "per_category": {"chair": 20.0},
               "median_errors": {"all": {"translation_cm": 30.0, "rotation_deg": 40.0, "scale_pct": 10.0}},
               "per_instance_ms": {"featurize": 11.0, "total": 25.0}, "status_counts": {"ok": 4},
               "curves": {"translation": curve, "rotation": curve, "scale": curve}},
    }


def test_benchmark_tables_and_plot(tmp_path):
    v = _summary()
    acc = accuracy_table(v).splitlines()
    assert acc[0].split("|")[1:-1] == [" variant ", " chair ", " table ", " cat. ", " inst. "]
    assert acc[3].split("|")[3].strip() == "-"  # nn has no table instance
    assert "inf" in median_error_table(v)  # a None median is an infinite one
    assert timing_table(v).splitlines()[2].split("|")[2].strip() == "10.0"
    assert ablation_table(v).splitlines()[2].split("|")[-2].strip() == "1"  # one failure
    png = plot_accuracy_curves({k: x["curves"] for k, x in v.items()}, tmp_path / "c.png")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_report_prints_both_ladders_in_order():
    from sufleca.eval.report import benchmark_report

    base = _summary()
    v = {name: dict(base["nn"], description=name) for name in
         ("paper", "nn", "full", "nn_verify", "mutual_knn")}  # deliberately out of ladder order
    text = benchmark_report({"variants": v, "split": "test", "seed": 0, "n_instances": 4, "n_frames": 1})
    paper = text.split("Ablation ladder, paper (no verification):")[1].split("Ablation ladder")[0]
    rows = [ln.split("|")[1].strip() for ln in paper.strip().splitlines()[2:]]
    assert rows == ["nn", "mutual_knn", "paper"]
    verified = text.split("Ablation ladder, with verification:")[1]
    assert [ln.split("|")[1].strip() for ln in verified.strip().splitlines()[2:]] == ["nn_verify", "full"]
