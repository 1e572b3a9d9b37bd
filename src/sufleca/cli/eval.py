"""``sufleca eval``: score predictions against Scan2CAD annotations.

- ``sufleca eval scan2cad --annotations A.json --predictions P.csv [--center {none,scan2cad}]
  [--out DIR]``: scan-level matching of a benchmark CSV (each prediction against the GT of its scan
  and class, greedy by score, each GT once, rotation minimised over the GT CAD's symmetry).
- ``sufleca eval scenes --annotations A.json --predictions P.jsonl|P.csv [--ranking ...] [--out DIR]``:
  the scene-level Vid2CAD protocol on per-frame predictions (pool in world coordinates, NMS, per-class
  cap, greedy matching); P.csv is the CSV ``sufleca predict`` writes (poses in world coordinates).

Both print a per-category table with the category and instance averages and, with ``--out``, write
``eval_<mode>.json`` (per-category and averaged accuracy, per-instance errors, the settings).
"""

from __future__ import annotations

import argparse
import json
import sys

from ..eval.errors import SCALE_ERRORS, AccuracyConfig
from ..eval.protocol import RANKINGS, ProtocolConfig, evaluate, evaluate_frames
from ..eval.report import evaluation_table
from ..eval.scan2cad import CENTER_CONVENTIONS, read_annotations, read_frame_predictions, read_predictions_csv


def _common(p: argparse.ArgumentParser, predictions_help: str, default_ranking: str) -> None:
    p.add_argument("--annotations", required=True, help="Scan2CAD full_annotations.json")
    p.add_argument("--predictions", required=True, help=predictions_help)
    p.add_argument("--center", choices=CENTER_CONVENTIONS, default="none",
                   help="GT centre convention: 'none' (ROCA/Vid2CAD, default) or 'scan2cad' (applies each "
                        "CAD's centre offset, as Scan2CAD's benchmark does)")
    p.add_argument("--ranking", choices=RANKINGS, default=default_ranking,
                   help=f"ranking score (default {default_ranking}): mixed = product of per-scene percentile "
                        "ranks of detector confidence and fit score")
    p.add_argument("--scale-error", choices=SCALE_ERRORS, default="scan2cad",
                   help="scale error: scan2cad = |mean(s/s_gt) - 1| (default), release = mean |s/s_gt - 1|")
    p.add_argument("--max-translation-cm", type=float, default=20.0,
                   help="an alignment is correct only within this translation error (default 20 cm)")
    p.add_argument("--max-rotation-deg", type=float, default=20.0,
                   help="... and this rotation error, minimised over the CAD's symmetry (default 20 degrees)")
    p.add_argument("--max-scale-pct", type=float, default=20.0,
                   help="... and this scale error (--scale-error, default 20 %%)")
    p.add_argument("--exclude-scenes-without-predictions", action="store_true",
                   help="leave GT of scenes without any prediction out of the denominators (as the SUFLECA "
                        "release does; by default every GT instance counts)")
    p.add_argument("--out", default=None, help="folder for eval_<mode>.json")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("eval", help="score predictions against Scan2CAD annotations",
                              description="Score alignments against Scan2CAD annotations (docs/conventions.md, section Error metrics and accuracy).")
    sub = p.add_subparsers(dest="eval_mode", metavar="MODE", required=True)
    s = sub.add_parser("scan2cad", help="scan-level: a benchmark CSV of alignments in scan coordinates",
                       description="Scan-level matching of a Scan2CAD benchmark CSV.")
    _common(s, "CSV with scanId, objectCategory, alignedModelId, tx..tz, qw..qz, sx..sz "
               "[, detectionScore, fitScore, sym]", "detector")
    s.set_defaults(func=run)
    v = sub.add_parser("scenes", help="scene-level Vid2CAD protocol on per-frame predictions (JSON lines, or the CSV of sufleca predict)",
                       description="Pool per-frame predictions per scene, NMS, cap, greedy matching.")
    _common(v, "JSON lines of per-frame predictions with camera poses (see sufleca.eval.scan2cad), or the CSV "
               "of `sufleca predict` (world poses)", "mixed")
    v.set_defaults(func=run)


def _frame_predictions(path: str) -> list:
    """Per-frame predictions from JSON lines, or from a ``sufleca predict`` CSV (world poses: the
    camera pose is the identity, the frame is the row's source)."""
    if not str(path).lower().endswith(".csv"):
        return read_frame_predictions(path)
    from ..eval.protocol import FramePrediction
    from ..types import Transform9D

    return [FramePrediction(p.scene_id, p.source, p.category, p.T_world_from_cad, Transform9D.identity(),
                            p.detection_score, p.fit_score, p.symmetry, p.cad_id)
            for p in read_predictions_csv(path)]


def run(args: argparse.Namespace) -> int:
    from ..io import check_writable_dir

    out = check_writable_dir(args.out, "--out") if args.out else None
    accuracy = AccuracyConfig(max_translation_m=args.max_translation_cm / 100.0,
                              max_rotation_deg=args.max_rotation_deg, max_scale_pct=args.max_scale_pct,
                              scale_error=args.scale_error)
    options = {"accuracy": accuracy.to_dict(), "ranking": args.ranking,
               "count_scenes_without_predictions": not args.exclude_scenes_without_predictions}
    gts = read_annotations(args.annotations, center=args.center)
    if args.eval_mode == "scan2cad":
        config = ProtocolConfig.scan_level(**options)
        ev = evaluate(read_predictions_csv(args.predictions), gts, config)
        title = "scan-level (Scan2CAD benchmark matching)"
    else:
        config = ProtocolConfig.from_dict(options)
        ev = evaluate_frames(_frame_predictions(args.predictions), gts, config)
        title = "scene-level (Vid2CAD protocol: pooled, NMS, per-class cap)"
    print(f"{title}; GT centre convention {args.center!r}; ranking {args.ranking!r}; "
          f"{len(ev.pred_records)} predictions, {ev.n_gt} GT instances")
    if ev.unknown_scenes:
        names = sorted(ev.unknown_scenes)
        shown = ", ".join(names[:5]) + (f", ... ({len(names) - 5} more)" if len(names) > 5 else "")
        print(f"warning: {sum(ev.unknown_scenes.values())} predictions of {len(names)} scenes without annotations "
              f"are not scored: {shown}", file=sys.stderr)
    print(evaluation_table(ev))
    if out is not None:
        payload = {"mode": args.eval_mode, "annotations_file": str(args.annotations),
                   "predictions_file": str(args.predictions), "center": args.center, **ev.to_dict()}
        path = out / f"eval_{args.eval_mode}.json"
        path.write_text(json.dumps(payload, indent=1, allow_nan=False) + "\n")
        print(f"wrote {path}")
    return 0
