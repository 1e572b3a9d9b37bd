"""The joint render-and-compare refinement of a fused object against all its frames (fusion.refine)."""

import csv

import numpy as np
import pytest
from test_fusion_run import _rows_with_depth_errors, _scenes_accuracy

from sufleca.cli import main
from sufleca.config import RenderCompareConfig
from sufleca.data.scannet25k import ScanNet25k
from sufleca.errors import InputError
from sufleca.eval.scan2cad import read_annotations
from sufleca.fusion import fuse_predictions
from sufleca.fusion.refine import frame_evidence, refine_object
from sufleca.geometry.transforms import rotation_about_axis, rotation_angle_deg
from sufleca.predict import COLUMNS
from sufleca.render.mesh import load_mesh
from sufleca.resume import write_csv_atomic
from sufleca.types import Transform9D

BOUNDS = (0.05, 5.0, 2.0)


def _object_in_two_frames(root, depth="true"):
    """(mesh, GT T_world_from_cad, [(LoadedFrame, detection)]) of the largest object both frames of
    the first scene see."""
    data = ScanNet25k(root, depth=depth)
    scene = data.frames[0].scene
    refs = [r for r in data.frames if r.scene == scene]
    frames = [data.load(r) for r in refs]
    common = set.intersection(*({d.model_id for d in r.detections} for r in refs))
    pixels = {m: min(int((f.labels == next(d.index for d in r.detections if d.model_id == m)).sum())
                     for f, r in zip(frames, refs)) for m in common}
    model_id = max(sorted(common), key=lambda m: pixels[m])
    g = next(g for g in read_annotations(root / "full_annotations.json")
             if g.scene_id == scene and g.cad_id == model_id)
    dets = [next(d for d in r.detections if d.model_id == model_id) for r in refs]
    return load_mesh(data.cad_path(dets[0])), g.T_world_from_cad, list(zip(frames, dets))


def _evidence(seen, cfg, depth_scale=1.0, depth_factor=1.0):
    return [frame_evidence(f.depth * depth_factor, f.labels == d.index, f.camera, f.T_world_from_cam,
                           depth_scale=depth_scale, weight=1.0, cfg=cfg) for f, d in seen]


def test_a_displaced_pose_comes_back_to_the_object(export):
    _, root = export
    mesh, T_gt, seen = _object_in_two_frames(root)
    cfg = RenderCompareConfig()
    evidence = _evidence(seen, cfg)
    assert all(ev is not None for ev in evidence)
    up = np.array([0.0, 1.0, 0.0])
    T0 = Transform9D(T_gt.R @ rotation_about_axis(up, np.deg2rad(4.0)), T_gt.t + np.array([0.06, 0.0, -0.05]),
                     T_gt.s * np.array([1.08, 0.95, 1.06]))
    ref = refine_object(mesh, T0, evidence, cfg=cfg, rounds=6, icp_steps=2, scale_bounds=BOUNDS)
    assert ref.steps >= 1 and ref.score.mean > ref.start.mean
    err0, err1 = np.linalg.norm(T0.t - T_gt.t), np.linalg.norm(ref.T_world_from_cad.t - T_gt.t)
    assert err1 < 0.5 * err0, (err0, err1)
    assert rotation_angle_deg(ref.T_world_from_cad.R, T_gt.R) < 4.0
    assert np.abs(ref.T_world_from_cad.s / T_gt.s - 1).max() < np.abs(T0.s / T_gt.s - 1).max()


def test_a_frame_depth_off_by_a_factor_is_undone_by_its_depth_scale(export):
    """Depth maps 12 % too near, with the placement's factor 1/0.88: the same refinement as exact depth."""
    _, root = export
    mesh, T_gt, seen = _object_in_two_frames(root)
    cfg = RenderCompareConfig()
    T0 = Transform9D(T_gt.R, T_gt.t + np.array([0.05, 0.0, 0.04]), T_gt.s)
    exact = refine_object(mesh, T0, _evidence(seen, cfg), cfg=cfg, rounds=4, icp_steps=2, scale_bounds=BOUNDS)
    undone = refine_object(mesh, T0, _evidence(seen, cfg, depth_scale=1 / 0.88, depth_factor=0.88), cfg=cfg,
                           rounds=4, icp_steps=2, scale_bounds=BOUNDS)
    np.testing.assert_allclose(undone.T_world_from_cad.t, exact.T_world_from_cad.t, atol=0.01)


def test_the_refined_pose_never_scores_below_the_start(export):
    _, root = export
    mesh, T_gt, seen = _object_in_two_frames(root)
    cfg = RenderCompareConfig()
    ref = refine_object(mesh, T_gt, _evidence(seen, cfg), cfg=cfg, rounds=6, icp_steps=2, scale_bounds=BOUNDS)
    assert ref.score.mean >= ref.start.mean
    assert np.linalg.norm(ref.T_world_from_cad.t - T_gt.t) < 0.02


def test_fuse_refine_writes_refined_objects_and_workers_agree(export, tmp_path):
    _, root = export
    preds = tmp_path / "pred.csv"
    write_csv_atomic(preds, _rows_with_depth_errors(root, (1.0,)), header=COLUMNS)
    outs = []
    for workers in ("1", "2"):
        out = tmp_path / f"objects_{workers}.csv"
        assert main(["fuse", "--predictions", str(preds), "--data", str(root), "--out", str(out), "--refine",
                     "--depth", "true", "--workers", workers, "--no-progress"]) == 0
        outs.append(out)
    assert outs[0].read_bytes() == outs[1].read_bytes()
    rows = list(csv.DictReader(outs[0].open()))
    fused = [r for r in rows if r["fusion"] == "fused"]
    assert fused and all(r["refine_score"] != "" for r in fused)
    assert all(r["refine_score"] == "" for r in rows if r["fusion"] != "fused")
    assert _scenes_accuracy(tmp_path, root / "full_annotations.json", outs[0], "ev_refined") == pytest.approx(100.0)
    with pytest.raises(InputError, match=r"^--depth: 'sideways' is not one of"):
        fuse_predictions(preds, root, tmp_path / "o.csv", depth="sideways", progress=False)


def test_free_depth_scales_undo_a_frame_depth_off_by_a_factor(export):
    """One frame's depth 8 % too near and left so by the placement (factor 1): with free depth
    scales the refinement finds that frame's factor (1/0.92 within 2 %), keeps the other within 4 % of 1,
    and ends nearer the object than with the scales held; never below the start's score."""
    _, root = export
    mesh, T_gt, seen = _object_in_two_frames(root)
    cfg = RenderCompareConfig()
    (f0, d0), (f1, d1) = seen
    evidence = [frame_evidence(f0.depth * 0.92, f0.labels == d0.index, f0.camera, f0.T_world_from_cam,
                               depth_scale=1.0, weight=1.0, cfg=cfg),
                frame_evidence(f1.depth, f1.labels == d1.index, f1.camera, f1.T_world_from_cam,
                               depth_scale=1.0, weight=1.0, cfg=cfg)]
    T0 = Transform9D(T_gt.R, T_gt.t + np.array([0.03, 0.0, 0.03]), T_gt.s)
    held = refine_object(mesh, T0, evidence, cfg=cfg, rounds=6, icp_steps=2, scale_bounds=BOUNDS)
    free = refine_object(mesh, T0, evidence, cfg=cfg, rounds=6, icp_steps=2, scale_bounds=BOUNDS,
                         free_depth_scales=True)
    assert held.depth_scales == (1.0, 1.0)
    assert free.depth_scales[0] == pytest.approx(1 / 0.92, rel=0.02)
    assert free.depth_scales[1] == pytest.approx(1.0, abs=0.04)  # the displaced start pulls it a little
    assert free.score.mean >= free.start.mean

    def err(r):
        return np.linalg.norm(r.T_world_from_cad.t - T_gt.t)

    assert err(free) < err(held), (err(free), err(held))
