"""``sufleca data make``: generate a synthetic frame dataset (format: ``sufleca.data.dataset``)."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from .options import add_run_options

ASSETS_ENV = "SUFLECA_ASSETS"  # the Poly Haven folder when --assets is not given (docs/formats.md)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="synthetic training/evaluation data",
                       description="Generate and inspect synthetic RGB-D frame datasets.")
    dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    m = dsub.add_parser("make", help="generate a dataset folder",
                        description="Render N annotated frames of procedural furniture in synthetic rooms into "
                                    "--out (dataset.json, meshes/, frames/). train/val/test draw shapes from "
                                    "disjoint seed ranges (test: held out); real-assets adds the Poly Haven meshes. "
                                    "The same arguments give the same files.")
    m.add_argument("--split", required=True, choices=("train", "val", "test", "real-assets"))
    m.add_argument("--n", type=int, required=True, help="number of frames")
    m.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    m.add_argument("--out", required=True, help="output folder (new or empty)")
    m.add_argument("--degrade", choices=("none", "mono", "full"), default="none",
                   help="input degradation: none, mono (monocular-like depth), full (mono + imperfect masks)")
    m.add_argument("--inexact-cad", type=float, default=0.0, metavar="P",
                   help="probability that an instance's CAD is another instance of its category (default 0)")
    m.add_argument("--counterparts", type=float, default=0.0, metavar="P",
                   help="probability that a frame shows the scene's synthetic counterpart (random background, "
                        "new textures) instead of the room (default 0)")
    m.add_argument("--views-per-scene", type=int, default=None, help="frames per scene (default 3)")
    m.add_argument("--assets", default=None,
                   help=f"folder of the Poly Haven meshes for --split real-assets (default: ${ASSETS_ENV}; "
                        "docs/formats.md, Synthetic datasets, says which files and where to get them)")
    m.add_argument("--layout", choices=("sufleca", "scannet25k"), default="sufleca",
                   help="folder layout: sufleca (our frame format, for bench/train) or scannet25k (the layout "
                        "of the authors' evaluation, for `sufleca predict`; docs/datasets.md)")
    add_run_options(m, workers_help="worker processes (default 1)", ray=False)
    m.set_defaults(func=run_make)
    i = dsub.add_parser("info", help="print a dataset's header counts")
    i.add_argument("root", help="dataset folder")
    i.set_defaults(func=run_info)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def real_assets_folder(args: argparse.Namespace) -> str:
    """The folder of the real-assets split's meshes: ``--assets``, else ``$SUFLECA_ASSETS``; one line when neither."""
    import os

    from ..data.synthetic import REAL_ASSETS
    from ..errors import InputError

    folder = args.assets or os.environ.get(ASSETS_ENV)
    if not folder:
        raise InputError(f"--split real-assets needs --assets DIR (or ${ASSETS_ENV}): a folder with the Poly Haven "
                         f"CC0 models {', '.join(sorted(REAL_ASSETS))} (glTF, 1k; see docs/formats.md, "
                         "Synthetic datasets)")
    return folder


def run_make(args: argparse.Namespace) -> int:
    from ..data.make import make_dataset
    from ..data.synthetic import SceneConfig
    from ..errors import InputError
    from ..io import check_writable_dir

    assets = real_assets_folder(args) if args.split == "real-assets" else None
    check_writable_dir(args.out, "--out")
    cfg = SceneConfig()
    if args.views_per_scene is not None:
        if args.views_per_scene < 1:
            raise InputError(f"--views-per-scene must be >= 1, got {args.views_per_scene}")
        cfg = cfg.replace(n_views=args.views_per_scene)
    t0 = time.perf_counter()
    target = Path(args.out)
    if args.layout == "scannet25k":
        if target.exists() and any(target.iterdir()):
            raise InputError(f"--out: {target} exists and is not empty")
        frames_dir = target.with_name(target.name + ".frames-tmp")
        if frames_dir.exists():
            shutil.rmtree(frames_dir)
        args_out = str(frames_dir)
    else:
        args_out = args.out
    info = make_dataset(args_out, args.split, args.n, seed=args.seed, degrade=args.degrade,
                        inexact_cad=args.inexact_cad, workers=args.workers, scene_config=cfg,
                        counterpart_probability=args.counterparts,
                        assets_dir=assets,
                        progress=not args.no_progress)
    if args.layout == "scannet25k":
        from ..data.dataset import FrameDataset
        from ..data.scannet25k import export_scannet25k

        counts = export_scannet25k(FrameDataset(frames_dir), target, progress=not args.no_progress)
        shutil.rmtree(frames_dir)
        print(f"scannet25k layout: {counts['frames']} frames, {counts['scenes']} scenes, "
              f"{counts['detections']} detections, {counts['cads']} CADs")
    dt = time.perf_counter() - t0
    c = info["counts"]
    print(f"wrote {c['frames']} frames ({c['scenes']} scenes, {c['objects']} annotated objects, "
          f"{c['mesh_files']} mesh files) to {args.out} in {dt:.1f} s ({c['frames'] / dt:.2f} frames/s)")
    print("per category: " + ", ".join(f"{k} {v}" for k, v in c["per_category"].items()))
    return 0


def run_info(args: argparse.Namespace) -> int:
    from ..data.dataset import FrameDataset

    ds = FrameDataset(args.root)
    info = {k: v for k, v in ds.info.items() if k != "frame_ids"}
    print(json.dumps(info, indent=1, sort_keys=True))
    return 0
