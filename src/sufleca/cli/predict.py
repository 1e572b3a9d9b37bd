"""``sufleca predict``: align every detection of a ScanNet25k-layout dataset into a predictions CSV."""

from __future__ import annotations

import argparse

from ..config import DEFAULT_VERIFY_TOP
from ..parallel import add_ray_argument


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="align every detection of a ScanNet25k-layout dataset (resumable)",
                       description="Align every detection of every frame of a dataset in the ScanNet25k layout "
                                   "(docs/datasets.md) and write one CSV row per detection in world coordinates. "
                                   "A rerun skips the frames already done (OUT.parts/, checked against the settings "
                                   "that made them and each part's checksum); the CSV is written when every frame "
                                   "is done.")
    p.add_argument("--data", required=True, help="dataset root (Images/, Dataset/, full_annotations.json)")
    p.add_argument("--out", required=True, help="predictions CSV to write")
    p.add_argument("--depth", choices=("true", "finetuned"), default="finetuned",
                   help="depth folder: true_depth or finetuned_depth (default finetuned, as the authors)")
    p.add_argument("--cads", default=None, help="ShapeNet-layout CAD folder (default DATA/cads)")
    p.add_argument("--workers", type=int, default=1, help="local worker processes (default 1); with --ray, Ray actors")
    add_ray_argument(p)
    p.add_argument("--scenes", nargs="+", default=None, help="only these scenes")
    p.add_argument("--all-scenes", action="store_true", help="every scene of roca_per_frame.json, not only those "
                   "of Dataset/scan2cad_val_scenes.json (which, when present, limits the run, as the authors do)")
    p.add_argument("--restart", action="store_true", help="discard the parts of an earlier run on --out and start "
                   "over (a rerun with other settings is refused without it)")
    p.add_argument("--limit", type=int, default=None, help="only the next N frames still to do (a partial run)")
    p.add_argument("--retrieve", default=None, metavar="INDEX", help="a retrieval index (sufleca index build): "
                   "each detection's CAD becomes the verified best of its --verify-top K retrieved CADs "
                   "(gated by the detection's class)")
    p.add_argument("--verify-top", type=int, default=DEFAULT_VERIFY_TOP, metavar="K", help="candidates per "
                   f"detection with --retrieve (default {DEFAULT_VERIFY_TOP})")
    p.add_argument("--retrieve-only-missing", action="store_true", help="with --retrieve: only for "
                   "detections whose CAD file is missing (the others keep their given CAD)")
    p.add_argument("--model", default=None, help="feature model name or path (default: the shipped model)")
    p.add_argument("--config", default=None, help="YAML/JSON AlignerConfig overrides")
    p.add_argument("--pool-cache", default=None, help="render pool folder (default OUT.pools)")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..io import check_writable_dir, check_writable_file, read_mapping_file
    from ..models.registry import resolve_device
    from ..predict import predict

    # the outputs (the CSV, its parts and render pools beside it) are checked before any work
    out = check_writable_file(args.out, "--out")
    check_writable_dir(out.with_name(out.name + ".parts"), "--out")
    check_writable_dir(args.pool_cache if args.pool_cache is not None else out.with_name(out.name + ".pools"),
                       "--pool-cache")
    resolve_device(args.device)
    config = read_mapping_file(args.config, "--config") if args.config else None
    if config:
        from ..config import AlignerConfig

        AlignerConfig.from_dict(config)  # unknown keys refused here, in one line, before any work
    info = predict(args.data, args.out, depth=args.depth, workers=args.workers, ray=args.ray, scenes=args.scenes,
                   limit=args.limit, model=args.model, device=args.device, pool_cache=args.pool_cache,
                   config=config, cad_root=args.cads, progress=not args.no_progress,
                   val_scenes=not args.all_scenes, retrieve=args.retrieve, verify_top=args.verify_top,
                   retrieve_only_missing=args.retrieve_only_missing, restart=args.restart)
    if info["finished"]:
        print(f"wrote {info['rows']} rows for {info['frames']} frames to {info['csv']} "
              f"({info['done_before']} frames done before, {info['done_now']} now"
              f"{', ' + str(info['redone']) + ' redone' if info['redone'] else ''})")
    else:
        print(f"{info['done_before'] + info['done_now']} of {info['frames']} frames done; rerun to finish "
              f"(parts in {args.out}.parts)")
    return 0
