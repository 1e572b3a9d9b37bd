"""Multi-view fusion against single-view alignment, scene level, on a synthetic ScanNet25k-layout export.

    sufleca data make --split test --n 320 --seed 11 --degrade mono --views-per-scene 8 --layout scannet25k \
        --out ../datasets/ftest
    sufleca predict --data ../datasets/ftest --out ../fuse/ftest_mono.csv                  # finetuned_depth
    sufleca predict --data ../datasets/ftest --depth true --out ../fuse/ftest_clean.csv    # true_depth
    .venv/bin/python bench/bench_fusion.py --data ../datasets/ftest --mono ../fuse/ftest_mono.csv \
        --clean ../fuse/ftest_clean.csv

For each depth, the scene-level protocol (``sufleca eval scenes``: pooled per scene, NMS, class caps,
20 cm / 20 deg / 20 %) scores: the per-frame predictions as they are (``single_view_nms``, the
baseline, same process), the fusion with the vote alone (``vote``: agreeing members averaged, no
depth-scale factors; ``FusionConfig(placement="mean")``), the default placement with the detector
scores alone as member weights (``placed_detector_weights``, an ablation of the verified weights),
the default fusion (``placed``: joint centre and per-frame depth scales) and the joint
render-and-compare refinement (``refined``, ``sufleca fuse --refine``; it reads the frames' masks and
depths: finetuned_depth for mono, true_depth for clean; each frame's depth scale refined too), and
the refinement with the placement's depth scales held (``refined_held_scales``, an ablation:
``FusionConfig(refine_depth_scales=False)``). Also: accuracy per group of GT objects by
the number of frames that see them (1, 2-3, 4+), the median translation error of the per-frame rows
and of the fused objects (each against the GT object whose CAD it names: in this synthetic layout a
detection names its own object's CAD), association purity (share of an object's members that are of
its majority GT object) and completeness (share of a GT object's detections in its largest object),
and the time per object of vote and placement. Prints a table; writes bench/results/fusion.json.
"""

from __future__ import annotations

import argparse
import collections
import json
import platform
import time
from pathlib import Path

import numpy as np

from sufleca.eval.protocol import ProtocolConfig, evaluate
from sufleca.eval.scan2cad import read_annotations, read_predictions_csv
from sufleca.fusion import FusionConfig, read_members
from sufleca.fusion.members import by_scene
from sufleca.fusion.run import CadMeshes, FuseSpec, open_fuse_worker, scene_objects

ROOT = Path(__file__).resolve().parent.parent
GROUPS = (("1", 1, 1), ("2-3", 2, 3), ("4+", 4, 10**9))


def _accuracy_by_group(ev, seen: dict[tuple[str, str], int], gt_cad: dict[tuple[str, str], str]) -> dict:
    out = {}
    for name, lo, hi in GROUPS:
        recs = [r for r in ev.gt_records
                if lo <= seen.get((r["scene_id"], gt_cad[(r["scene_id"], r["instance_id"])]), 0) <= hi]
        out[name] = {"n": len(recs), "inst": 100.0 * np.mean([r["correct"] for r in recs]) if recs else None}
    return out


VARIANTS = (("vote", {"placement": "mean"}), ("placed_detector_weights", {"member_weight": "detector"}),
            ("placed", {}), ("refined_held_scales", {"refine": True, "refine_depth_scales": False}),
            ("refined", {"refine": True}))


def _fused(members, root: Path, depth: str, overrides: dict, cads: CadMeshes):
    """(objects, seconds) of fusing every scene with ``FusionConfig(**overrides)``; the CAD meshes and
    symmetries (``cads``) are read before, outside the timing."""
    cfg = FusionConfig(**overrides)
    worker = open_fuse_worker(FuseSpec(str(root), depth, str(root / "cads"), cfg.to_dict(), "unused"))
    worker.cads = cads
    objects, t0 = [], time.perf_counter()
    for scene, group in by_scene(members).items():
        objects += scene_objects(worker, scene, group)[0]
    return objects, time.perf_counter() - t0


def _as_predictions(objects):
    from sufleca.eval.protocol import Prediction
    from sufleca.eval.scan2cad import category_name

    return [Prediction(o.scene, category_name(o.catid), o.T_world_from_cad, o.object_score, o.fit_score)
            for o in objects]


def one_depth(root: Path, csv_path: Path, depth: str) -> dict:
    gts = read_annotations(root / "full_annotations.json")
    gt_pose = {(g.scene_id, g.cad_id): g.T_world_from_cad for g in gts}
    gt_cad = {(g.scene_id, g.instance_id): g.cad_id for g in gts}
    members, _ = read_members(csv_path)
    seen = collections.Counter((m.scene, m.model_id) for m in members)
    config = ProtocolConfig()
    res: dict = {"n_gt": len(gts), "n_rows_aligned": len(members)}
    base = evaluate(read_predictions_csv(csv_path), gts, config)
    res["single_view_nms"] = {"inst": base.inst_acc, "cat": base.cat_acc,
                              "by_frames": _accuracy_by_group(base, seen, gt_cad)}
    t_err = {"per_frame": float(np.median([100 * np.linalg.norm(m.T_world_from_cad.t - gt_pose[(m.scene, m.model_id)].t)
                                           for m in members]))}
    cads = CadMeshes(root / "cads", FusionConfig().up_cad)
    for m in members:  # read every CAD's mesh and symmetry once, outside the timed fusion
        cads.symmetry_of(m)
    res["cad_symmetry_orders"] = dict(sorted(collections.Counter(cads.orders.values()).items()))
    seconds = {}
    for name, overrides in VARIANTS:
        objects, seconds[name] = _fused(members, root, depth, overrides, cads)
        ev = evaluate(_as_predictions(objects), gts, config)
        res[name] = {"inst": ev.inst_acc, "cat": ev.cat_acc, "by_frames": _accuracy_by_group(ev, seen, gt_cad),
                     "n_objects": len(objects), "confident": int(sum(o.confident for o in objects))}
        t_err[name] = float(np.median([100 * np.linalg.norm(o.T_world_from_cad.t - gt_pose[(o.scene, o.model_id)].t)
                                       for o in objects]))
        if name == "placed":
            res["n_objects_placed"] = len(objects)
            pure = sum(collections.Counter(m.model_id for m in o.members).most_common(1)[0][1] for o in objects)
            parts: dict = collections.defaultdict(collections.Counter)
            for k, o in enumerate(objects):
                for m in o.members:
                    parts[(m.scene, m.model_id)][k] += 1
            res["association"] = {"purity": pure / len(members),
                                  "completeness": sum(max(c.values()) for c in parts.values()) / len(members)}
        if name == "refined":
            n_refined = sum(o.refine_score is not None for o in objects)
            res["n_refined"] = n_refined
    res["median_t_err_cm"] = t_err
    res["ms_per_object"] = {"vote_and_place": 1000 * seconds["placed"] / max(res["n_objects_placed"], 1),
                            "refine": 1000 * (seconds["refined"] - seconds["placed"]) / max(res["n_refined"], 1),
                            "refine_held_scales": 1000 * (seconds["refined_held_scales"] - seconds["placed"])
                            / max(res["n_refined"], 1)}
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="the ScanNet25k-layout export the predictions were made on")
    ap.add_argument("--mono", required=True, help="predictions CSV made with finetuned_depth (monocular-like)")
    ap.add_argument("--clean", required=True, help="predictions CSV made with true_depth (--depth true)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "fusion.json"))
    args = ap.parse_args()
    root = Path(args.data)
    result = {"dataset": "sufleca data make --split test --n 320 --seed 11 --degrade mono --views-per-scene 8 "
                         "--layout scannet25k", "n_scenes": len({p.name for p in (root / "Images").iterdir()}),
              "machine": f"{platform.machine()}, {platform.python_version()}"}
    for depth, path, folder in (("mono", args.mono, "finetuned"), ("clean", args.clean, "true")):
        result[depth] = one_depth(root, Path(path), folder)
    result["ms_per_object"] = result["mono"]["ms_per_object"]
    print(f"{result['n_scenes']} scenes; scene-level instance accuracy (category mean), 20 cm / 20 deg / 20 %")
    names = ("single_view_nms",) + tuple(n for n, _ in VARIANTS)
    print("| depth | " + " | ".join(names) + " | median t err cm: frame / " + " / ".join(n for n, _ in VARIANTS)
          + " | purity | completeness |")
    print("|---" * (len(names) + 4) + "|")
    for depth in ("mono", "clean"):
        r = result[depth]
        t = r["median_t_err_cm"]
        print(f"| {depth} | " + " | ".join(f"{r[k]['inst']:.1f} ({r[k]['cat']:.1f})" for k in names) + " | "
              + " / ".join(f"{t[k]:.1f}" for k in ("per_frame",) + tuple(n for n, _ in VARIANTS))
              + f" | {r['association']['purity']:.3f} | {r['association']['completeness']:.3f} |")
    print("\nby the number of frames that see a GT object (instance accuracy, n):")
    for depth in ("mono", "clean"):
        r = result[depth]
        line = "  ".join(f"{g}: " + " / ".join(
            f"{r[k]['by_frames'][g]['inst']:.1f}" if r[k]['by_frames'][g]['inst'] is not None else "-"
            for k in names) + f" (n={r['placed']['by_frames'][g]['n']})"
            for g, _, _ in GROUPS)
        print(f"  {depth}: {' / '.join(names)}  {line}")
    ms = result["ms_per_object"]
    print(f"\nvote and placement: {ms['vote_and_place']:.2f} ms per object; refinement {ms['refine']:.0f} ms per "
          f"refined object ({ms['refine_held_scales']:.0f} ms with the depth scales held)")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
