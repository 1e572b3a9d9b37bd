import json

import numpy as np
import pytest

import sufleca.cli.bench as bench_cli
from sufleca.cli import main
from sufleca.data.dataset import Frame, FrameDataset, ObjectAnnotation, write_frame, write_info
from sufleca.errors import InputError, StaleCacheError
from sufleca.eval.benchmark import (
    export_predictions,
    gt_index,
    read_export,
    run_benchmark,
    score_variant,
)
from sufleca.eval.variants import LADDERS, VARIANTS, Variant, resolve_variants
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.render.mesh import Mesh, save_mesh
from sufleca.types import AlignmentResult, Camera, Transform9D

H, W = 24, 32


def _box_mesh():
    V = np.array([[x, y, z] for x in (-0.2, 0.2) for y in (0, 0.5) for z in (-0.2, 0.2)], float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(V, F, name="box")


def make_dataset(root, n_frames=3, split="test"):
    """n_frames frames of 2 scenes; each frame: a chair (no symmetry) and a table (ROTATE_UP_2)."""
    (root / "meshes").mkdir(parents=True)
    save_mesh(_box_mesh(), root / "meshes" / "box.ply")
    cam = Camera(40.0, 40.0, 15.5, 11.5, W, H)
    ids = []
    rng = np.random.default_rng(0)
    for f in range(n_frames):
        inst = np.zeros((H, W), np.int32)
        inst[2:10, 3 + f:12 + f] = 1
        inst[13:22, 10 + f:28] = 2
        objs = []
        for iid, cat, sym in ((1, "chair", "__SYM_NONE"), (2, "table", "__SYM_ROTATE_UP_2")):
            T = Transform9D(rotation_about_axis([0, 1, 0], rng.uniform(0, 6)), rng.normal(size=3) + [0, 0, 3],
                            rng.uniform(0.7, 1.3, 3))
            objs.append(ObjectAnnotation(iid, cat, sym, T, "meshes/box.ply", "meshes/box.ply", "box", 1.0))
        depth = np.where(inst > 0, 3.0, 0.0).astype(np.float32)
        frame = Frame(frame_id=f"{f:06d}", rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth=depth,
                      depth_gt=depth, masks=inst, instance_gt=inst, noc=np.full((H, W, 3), np.nan, np.float32),
                      camera=cam, objects=objs, T_world_from_cam=Transform9D.identity(), scene_id=f"s{f % 2}")
        write_frame(root, frame)
        ids.append(frame.frame_id)
    write_info(root, {"split": split, "seed": 7, "frame_ids": ids})
    return FrameDataset(root)


class OracleAligner:
    """Returns the GT pose (optionally perturbed per category) found by the instance's mask."""

    def __init__(self, dataset, config_hash="hash-a", perturb=None, status="ok", sym_turn=False):
        self.config_hash = config_hash
        self.calls = 0
        self._gt = {}
        for frame in dataset:
            for o in frame.objects:
                self._gt[(frame.masks == o.instance_id).tobytes()] = o
        self.perturb = perturb or {}
        self.status = status
        self.sym_turn = sym_turn

    def align(self, observation, cad):
        assert isinstance(cad, Mesh)
        self.calls += 1
        o = self._gt[observation.mask.tobytes()]
        timings = {"featurize": 10.0, "render_select": 2.0, "match": 3.0, "filter": 1.0, "ransac": 5.0,
                   "total": 21.0}
        if self.status != "ok":
            return AlignmentResult(self.status, timings_ms=timings, config_hash=self.config_hash)
        T = o.T_cam_from_cad
        R = T.R
        if self.sym_turn and o.symmetry == "__SYM_ROTATE_UP_2":
            R = R @ rotation_about_axis([0, 1, 0], np.pi)  # the same object for a 2-fold symmetric CAD
        t = T.t + self.perturb.get(o.category, np.zeros(3))
        return AlignmentResult("ok", Transform9D(R, t, T.s), fit_score=1.0, timings_ms=timings,
                               config_hash=self.config_hash)


class BatchOracle(OracleAligner):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.batches = 0

    def align_many(self, image, depth, camera, masks, cads, detection_scores=None):
        from sufleca.types import Observation

        self.batches += 1
        return [self.align(Observation(image, depth, m, camera), c) for m, c in zip(masks, cads)]


@pytest.fixture()
def ds(tmp_path):
    return make_dataset(tmp_path / "data")


def test_gt_poses_score_100_percent(ds, tmp_path):
    gt = gt_index(ds)
    assert len(gt) == 6 and gt[0].key == "000000/1"
    recs = export_predictions(ds, OracleAligner(ds), "oracle", path=tmp_path / "e.jsonl", gt=gt, progress=False)
    s = score_variant(gt, recs)
    assert s["cat_acc"] == 100.0 and s["inst_acc"] == 100.0
    assert s["per_category"] == {"chair": 100.0, "table": 100.0}
    assert s["median_errors"]["all"]["translation_cm"] == pytest.approx(0.0, abs=1e-9)
    assert s["per_instance_ms"]["ransac"] == 5.0 and s["status_counts"] == {"ok": 6}
    assert all(a == 100.0 for a in s["curves"]["rotation"]["cat_acc"])


def test_symmetric_turn_still_correct_and_perturbation_counts(ds, tmp_path):
    gt = gt_index(ds)
    sym = export_predictions(ds, OracleAligner(ds, sym_turn=True), "sym", path=tmp_path / "a.jsonl", gt=gt, progress=False)
    assert score_variant(gt, sym)["inst_acc"] == 100.0
    off = OracleAligner(ds, "hash-b", perturb={"table": np.array([0.3, 0.0, 0.0])})
    s = score_variant(gt, export_predictions(ds, off, "off", path=tmp_path / "b.jsonl", gt=gt, progress=False))
    assert s["per_category"] == {"chair": 100.0, "table": 0.0}
    assert s["cat_acc"] == 50.0 and s["inst_acc"] == 50.0
    assert s["median_errors"]["table"]["translation_cm"] == pytest.approx(30.0)
    # the translation curve crosses 30 cm: table becomes correct from there on
    curve = dict(zip(s["curves"]["translation"]["thresholds"], s["curves"]["translation"]["inst_acc"]))
    assert curve[29.0] == 50.0 and curve[31.0] == 100.0


def test_failures_are_wrong_with_infinite_errors(ds, tmp_path):
    gt = gt_index(ds)
    fail = OracleAligner(ds, status="too_few_matches")
    s = score_variant(gt, export_predictions(ds, fail, "fail", path=tmp_path / "f.jsonl", gt=gt, progress=False))
    assert s["cat_acc"] == 0.0 and s["inst_acc"] == 0.0
    assert s["median_errors"]["all"] == {"translation_cm": None, "rotation_deg": None, "scale_pct": None}
    assert s["status_counts"] == {"too_few_matches": 6}


def test_export_reused_when_hash_matches_and_rebuilt_when_stale(ds, tmp_path):
    path = tmp_path / "exports" / "full.jsonl"
    a = OracleAligner(ds, "hash-a")
    first = export_predictions(ds, a, "full", path=path, progress=False)
    assert a.calls == 6 and len(read_export(path)) == 6
    assert {r["config_hash"] for r in read_export(path)} == {"hash-a"}
    again = OracleAligner(ds, "hash-a")
    assert export_predictions(ds, again, "full", path=path, progress=False) == first
    assert again.calls == 0  # reused
    with pytest.raises(StaleCacheError, match="config hash hash-a != hash-b"):
        export_predictions(ds, OracleAligner(ds, "hash-b"), "full", path=path, on_stale="error", progress=False)
    assert again.calls == 0 and {r["config_hash"] for r in read_export(path)} == {"hash-a"}
    b = OracleAligner(ds, "hash-b")
    rebuilt = export_predictions(ds, b, "full", path=path, progress=False)
    assert b.calls == 6 and {r["config_hash"] for r in rebuilt} == {"hash-b"}
    assert {r["config_hash"] for r in read_export(path)} == {"hash-b"}


def test_export_of_another_dataset_is_stale(ds, tmp_path):
    other = make_dataset(tmp_path / "other", n_frames=2, split="val")
    path = tmp_path / "e.jsonl"
    export_predictions(other, OracleAligner(other), "full", path=path, progress=False)
    with pytest.raises(StaleCacheError, match="dataset"):
        export_predictions(ds, OracleAligner(ds), "full", path=path, on_stale="error", progress=False)


def test_interrupted_export_is_resumed(ds, tmp_path):
    path = tmp_path / "e.jsonl"
    export_predictions(ds, OracleAligner(ds), "full", path=path, progress=False)
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:3]) + "\n" + lines[3][:40])  # cut off mid-record
    a = OracleAligner(ds)
    recs = export_predictions(ds, a, "full", path=path, progress=False)
    assert a.calls == 3 and len(recs) == 6 and len(read_export(path)) == 6
    assert score_variant(gt_index(ds), recs)["inst_acc"] == 100.0


def test_align_many_is_used_once_per_frame(ds, tmp_path):
    a = BatchOracle(ds)
    export_predictions(ds, a, "full", path=tmp_path / "e.jsonl", progress=False)
    assert a.batches == 3 and a.calls == 6


class PoolingOracle(OracleAligner):
    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.events = []

    def pool_for(self, cad):
        self.events.append(("pool", cad.name))

    def align(self, observation, cad):
        self.events.append(("align", cad.name))
        return super().align(observation, cad)


def test_render_pools_are_built_before_timed_alignment(ds, tmp_path):
    a = PoolingOracle(ds)
    export_predictions(ds, a, "full", path=tmp_path / "e.jsonl", progress=False)
    assert a.events[0][0] == "pool" and [e[0] for e in a.events].count("pool") == 1  # one CAD file
    assert [e[0] for e in a.events[1:]] == ["align"] * 6


def test_limit_and_missing_predictions(ds, tmp_path):
    gt = gt_index(ds, limit=3)
    assert [g.key for g in gt] == ["000000/1", "000000/2", "000001/1"]
    recs = export_predictions(ds, OracleAligner(ds), "full", path=tmp_path / "e.jsonl", gt=gt, progress=False)
    assert len(recs) == 3
    with pytest.raises(InputError, match="no prediction for 3"):
        score_variant(gt_index(ds), recs)
    with pytest.raises(InputError, match="limit"):
        gt_index(ds, limit=0)


def test_run_benchmark_writes_results(ds, tmp_path):
    made = []

    def factory(variant):
        perturb = {"chair": np.array([0.0, 0.25, 0.0])} if variant.name == "nn" else None
        al = OracleAligner(ds, f"hash-{variant.name}", perturb=perturb)
        made.append(al)
        return al

    out, res = tmp_path / "out", tmp_path / "results"
    summary = run_benchmark(ds, out, variants=["nn", "full"], aligner_factory=factory, results_dir=res, progress=False)
    assert set(summary["variants"]) == {"nn", "full"}
    assert summary["n_instances"] == 6 and summary["split"] == "test" and summary["seed"] == 7
    full, nn = summary["variants"]["full"], summary["variants"]["nn"]
    assert full["cat_acc"] == 100.0 and nn["per_category"]["chair"] == 0.0 and nn["inst_acc"] == 50.0
    for key in ("cat_acc", "inst_acc", "per_category", "median_errors", "per_instance_ms"):
        assert key in full
    on_disk = json.loads((res / "synthetic_test.json").read_text())
    assert on_disk == json.loads((out / "synthetic_test.json").read_text())
    assert on_disk["variants"]["nn"]["inst_acc"] == 50.0
    png = (out / "accuracy_vs_threshold.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "exports" / "nn.jsonl").is_file() and (out / "instances_full.json").is_file()
    # a second run reuses both exports
    run_benchmark(ds, out, variants=["nn", "full"], aligner_factory=factory, progress=False, plot=False)
    assert [a.calls for a in made] == [6, 6, 0, 0]


def test_variants():
    assert list(VARIANTS) == ["nn", "mutual_nn", "mutual_knn", "paper", "nn_verify", "mutual_nn_verify",
                              "mutual_knn_verify", "full", "points", "untrained", "turns"]
    # the two ladders differ in verification only: no step of the paper's ladder verifies, every step
    # of the other does, and step k of both has the same matcher and filter
    for paper_step, verified_step in zip(*LADDERS.values()):
        a, b = VARIANTS[paper_step].aligner_config(), VARIANTS[verified_step].aligner_config()
        assert not a.verify.active and b.verify.active
        assert a.matcher == b.matcher and a.filter == b.filter
    full = VARIANTS["full"].aligner_config().verify
    assert full.active and full.mode == "render" and full.n_views == 3
    points = VARIANTS["points"].aligner_config().verify
    assert points.mode == "points" and (points.n_views, points.points.turns, points.points.free_space_weight) == (3, 1, 0.0)
    assert not VARIANTS["paper"].aligner_config().verify.active
    turns = VARIANTS["turns"].aligner_config().verify
    assert (turns.n_views, turns.points.turns, turns.points.refine_iters) == (3, 2, 10)
    assert turns.points.free_space_weight > 0
    assert VARIANTS["nn"].aligner_config().matcher.method == "nn"
    assert not VARIANTS["mutual_knn"].aligner_config().filter.enabled
    assert VARIANTS["full"].aligner_config().filter.enabled and VARIANTS["untrained"].features == "untrained"
    assert [v.name for v in resolve_variants(None)] == list(VARIANTS)
    with pytest.raises(InputError, match="'best' unknown"):
        resolve_variants(["full", "best"])
    # ad-hoc variants for a settings sweep pass through, a repeated name counts once
    adhoc = Variant("r64", {"verify": {"render": {"size": 64}}})
    assert [v.name for v in resolve_variants(["paper", adhoc, "paper"])] == ["paper", "r64"]
    assert resolve_variants([adhoc])[0].aligner_config().verify.render.size == 64



def test_bench_synthetic_cli_with_an_injected_aligner(tmp_path, monkeypatch, capsys):
    ds = make_dataset(tmp_path / "data", split="val")
    seen = {}

    def fake_factory(model=None, device="cpu", pool_cache=None, seed=0):
        seen.update(model=model, pool_cache=str(pool_cache), seed=seed)
        return lambda variant: OracleAligner(ds, f"h-{variant.name}")

    monkeypatch.setattr(bench_cli, "make_aligner_factory", fake_factory)
    out, res = tmp_path / "out", tmp_path / "results"
    rc = main(["bench", "synthetic", "--data", str(ds.root), "--variant", "full", "nn", "paper", "--limit", "4",
               "--out", str(out), "--results", str(res), "--no-progress", "--model", "m.pt"])
    assert rc == 0
    assert seen == {"model": "m.pt", "pool_cache": str(out / "pools"), "seed": 0}
    text = capsys.readouterr().out
    assert "Accuracy" in text and "Ablation ladder, paper" in text and "| full" in text
    summary = json.loads((res / "synthetic_val.json").read_text())
    assert list(summary["variants"]) == ["full", "nn", "paper"] and summary["n_instances"] == 4
    assert summary["model"] == "m.pt"
    assert summary["variants"]["nn"]["inst_acc"] == 100.0
    assert (out / "accuracy_vs_threshold.png").is_file()


def test_bench_cli_errors(tmp_path, capsys):
    assert main(["bench", "synthetic", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "not a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["bench", "synthetic", "--data", "x", "--out", "y", "--variant", "best"])


@pytest.mark.slow
def test_real_aligner_through_the_factory(ds, tmp_path):
    """The runner with ``pipeline.Aligner`` (training-free random features): the contract holds and
    the tiny masks (< 500 pixels) give a defined failure status, not an exception."""
    from sufleca.eval.benchmark import make_aligner_factory

    factory = make_aligner_factory("random", pool_cache=tmp_path / "pools")
    summary = run_benchmark(ds, tmp_path / "out", variants=["full", "mutual_knn"], aligner_factory=factory,
                            progress=False, plot=False)
    full, mk = summary["variants"]["full"], summary["variants"]["mutual_knn"]
    assert full["status_counts"] == {"insufficient_observation": 6} and full["inst_acc"] == 0.0
    assert full["config_hash"] and full["config_hash"] != mk["config_hash"]
    assert full["weights_hash"] and full["weights_hash"] == mk["weights_hash"] and summary["model"] == "default"
    recs = read_export(tmp_path / "out" / "exports" / "full.jsonl")
    assert {r["config_hash"] for r in recs} == {full["config_hash"]}


def test_confidence_summary_counts_flagged_fits():
    from sufleca.eval.benchmark import confidence_summary

    correct = [True, True, True, False, False, False, True]
    confident = [True, True, False, False, False, True, None]  # the last was not verified by rendering
    c = confidence_summary(correct, confident)
    assert c["n"] == 6 and c["n_flagged"] == 3
    assert c["precision_wrong_when_flagged"] == pytest.approx(2 / 3)
    assert c["share_correct_flagged"] == pytest.approx(1 / 3)
    assert c["share_wrong_flagged"] == pytest.approx(2 / 3)
    assert confidence_summary([True], [None]) is None
