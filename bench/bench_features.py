"""Benchmark of the feature models: featurisation time and peak memory, and the default model's NOC error.

Rows:
- default: the packaged default model (``load_model()``) at its input size; its symmetry-aware NOC
  error (mean Euclidean, NOC units, over the target object's annotated pixels of every val crop) on
  the held-out val split (``--val``, default ``../datasets/val``, made by ``sufleca data make --split
  val``); null with a note when that folder is absent. Also per category, the median over objects,
  and ``val_turn_share``: the share of val objects whose prediction is the object turned by a
  quarter or half turn about up (mean error above 0.15 and more than halved when any quarter turn
  is allowed).
- rgbn (with ``--rgbn MODEL``): the same for a model that reads RGB plus depth normals; its time
  includes the normals of a 480 x 640 depth map.
- vit_s14_448, vit_b14_448: the paper's ViT-S/14 and ViT-B/14 encoders (transformers, random weights:
  no pretrained weights can be downloaded here) + DPT head (variants ``s`` and ``base``) at 448 x 448.

Each row runs in its own spawned process so that its peak RSS (``ru_maxrss``, which includes the
~0.3 GB of the torch import) is its own; the time is the median over repeated ``feature_maps`` calls
on one 480 x 640 image (resize to the input size included) after a warm-up, with ``--threads`` torch
threads (default 2, as the paper's machine is not this one).
Run: ``OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_features.py`` -> prints a table, writes
bench/results/features.json.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "results" / "features.json"
ROOT = Path(__file__).resolve().parent.parent


TURN_MIN_ERROR = 0.15  # a val object counts as turned when its error is above this ...
TURN_GAIN = 0.5  # ... and allowing any quarter turn about up at least halves it


def noc_summary(model, val: str) -> dict:
    """Val NOC error of a model with a NOC head: mean, per category, median over objects, turn share."""
    import numpy as np

    from sufleca.data.dataset import FrameDataset
    from sufleca.train import build_crop_set, evaluate_noc

    ds = FrameDataset(val)
    meta_path = ROOT / "src" / "sufleca" / "assets" / "default_model.json"
    min_px = 500
    if meta_path.is_file():
        min_px = int(json.loads(meta_path.read_text()).get("train_config", {}).get("min_object_pixels", 500))
    frames = list(ds)
    crops = build_crop_set(frames, model.input_size, 0.15, context=1.0, min_object_pixels=min_px, desc="val crops", progress=False,
                           with_normals=model.inputs == "rgbn")
    r = evaluate_noc(model, crops, per_object=True)
    cat = {(f.frame_id, o.instance_id): o.category for f in frames for o in f.objects}
    objs = r.pop("objects")
    per_cat: dict[str, list[float]] = {}
    turned = 0
    for o in objs:
        per_cat.setdefault(cat[tuple(o["source"])], []).append(o["error"])
        turned += o["error"] > TURN_MIN_ERROR and o["quarter_turn_error"] < TURN_GAIN * o["error"]
    return {"val_noc_error": r["mean"], "val_noc_object_median": r["object_median"],
            "val_turn_share": turned / max(len(objs), 1),
            "val_per_category": {c: round(float(np.mean(v)), 4) for c, v in sorted(per_cat.items())},
            "val": dict(r, split=ds.make_command(), frames=len(ds), min_object_pixels=min_px)}


def _measure(kind: str, threads: int, reps: int, val: str | None, path: str | None, queue: mp.Queue) -> None:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from sufleca.models.feature_model import VARIANTS, FeatureModel, load_model
    from sufleca.types import Camera

    torch.manual_seed(0)
    if kind in ("default", "rgbn"):
        model = load_model(path, verbose=False)
    else:
        model = FeatureModel(VARIANTS[{"vit_s14_448": "s", "vit_b14_448": "base"}[kind]]).eval()
    img = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    cam = Camera(577.9, 577.9, 319.5, 239.5, 640, 480)
    depth = (2.0 + np.random.default_rng(1).random((480, 640)) * 0.05).astype(np.float32)
    model.feature_maps(img, depth, cam)  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fmap = model.feature_maps(img, depth, cam)  # an rgb model ignores the depth
        times.append((time.perf_counter() - t) * 1000)
    row = {"input": model.input_size, "inputs": model.inputs, "dim": model.dim, "out_grid": list(fmap.shape[-2:]),
           "ms": float(np.median(times)), "ms_min": float(np.min(times)), "reps": reps,
           "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "parameters": int(sum(p.numel() for p in model.parameters())), "weights_hash": model.weights_hash}
    if kind in ("default", "rgbn"):
        row["val_noc_error"] = None
        if val and Path(val, "dataset.json").is_file():
            row.update(noc_summary(load_model(path, with_noc_head=True, verbose=False), val))
        else:
            row["val_note"] = f"val split not found at {val}: run `sufleca data make --split val ...`"
    queue.put(row)


def run(kind: str, threads: int, reps: int, val: str | None, path: str | None = None) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_measure, args=(kind, threads, reps, val, path, q))
    p.start()
    row = q.get()
    p.join()
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--vit-reps", type=int, default=3)
    ap.add_argument("--val", default=str(ROOT.parent / "datasets" / "val"))
    ap.add_argument("--rgbn", default=None, metavar="MODEL", help="an rgbn model file: adds its row")
    ap.add_argument("--no-vit", action="store_true", help="skip the ViT rows (keep those of an existing file)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    old = json.loads(OUT.read_text()) if OUT.is_file() else {}
    results = {"default": run("default", args.threads, args.reps, args.val)}
    if args.rgbn:
        results["rgbn"] = run("rgbn", args.threads, args.reps, args.val, args.rgbn)
        results["rgbn"]["model"] = Path(args.rgbn).name
    for kind in ("vit_s14_448", "vit_b14_448"):
        if args.no_vit and kind in old:
            results[kind] = old[kind]
        elif not args.no_vit:
            results[kind] = run(kind, args.threads, args.vit_reps, None)
    results["_meta"] = {"threads": args.threads, "machine": platform.platform(), "cpus": os.cpu_count(),
                        "image": [480, 640], "note": "ViT rows use random weights (architecture cost only)",
                        "command": "OMP_WAIT_POLICY=PASSIVE python bench/bench_features.py"
                                   + (" --rgbn " + args.rgbn if args.rgbn else "") + (" --no-vit" if args.no_vit else "")}
    print(f"{'model':<14} {'inputs':>6} {'input':>5} {'dim':>5} {'ms/image':>9} {'peak MB':>8} {'params':>11} "
          f"{'val NOC err':>11} {'turn share':>10}")
    for k in [k for k in ("default", "rgbn", "vit_s14_448", "vit_b14_448") if k in results]:
        r = results[k]
        v, ts = r.get("val_noc_error"), r.get("val_turn_share")
        print(f"{k:<14} {r.get('inputs', 'rgb'):>6} {r['input']:>5} {r['dim']:>5} {r['ms']:>9.1f} {r['peak_mb']:>8.0f} "
              f"{r['parameters']:>11,} {'-' if v is None else f'{v:.4f}':>11} {'-' if ts is None else f'{ts:.3f}':>10}")
    if "rgbn" in results:
        print(f"ratio: rgbn / default = {results['rgbn']['ms'] / results['default']['ms']:.2f}x time")
    d = results["default"]
    print(f"ratios: vit_s14_448 / default = {results['vit_s14_448']['ms'] / d['ms']:.1f}x, "
          f"vit_b14_448 / default = {results['vit_b14_448']['ms'] / d['ms']:.1f}x")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
