"""Benchmark of the feature models: featurisation time and peak memory, and the default model's NOC error.

Rows:
- default: the packaged default model (``load_model()``) at its input size; its symmetry-aware NOC
  error (mean Euclidean, NOC units, over the target object's annotated pixels of every val crop) on
  the held-out val split (``--val``, default ``../datasets/val``, made by ``sufleca data make --split
  val``); null with a note when that folder is absent.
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


def _measure(kind: str, threads: int, reps: int, val: str | None, queue: mp.Queue) -> None:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from sufleca.models.feature_model import VARIANTS, FeatureModel, load_model

    torch.manual_seed(0)
    if kind == "default":
        model = load_model(verbose=False)
    else:
        model = FeatureModel(VARIANTS[{"vit_s14_448": "s", "vit_b14_448": "base"}[kind]]).eval()
    img = (np.random.default_rng(0).random((480, 640, 3)) * 255).astype(np.uint8)
    model.feature_maps(img)  # warm-up
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fmap = model.feature_maps(img)
        times.append((time.perf_counter() - t) * 1000)
    row = {"input": model.input_size, "dim": model.dim, "out_grid": list(fmap.shape[-2:]),
           "ms": float(np.median(times)), "ms_min": float(np.min(times)), "reps": reps,
           "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
           "parameters": int(sum(p.numel() for p in model.parameters())), "weights_hash": model.weights_hash}
    if kind == "default":
        row["val_noc_error"] = None
        if val and Path(val, "dataset.json").is_file():
            from sufleca.data.dataset import FrameDataset
            from sufleca.train import build_crop_set, evaluate_noc

            ds = FrameDataset(val)
            meta_path = ROOT / "src" / "sufleca" / "assets" / "default_model.json"
            min_px = 500
            if meta_path.is_file():
                min_px = int(json.loads(meta_path.read_text()).get("train_config", {}).get("min_object_pixels", 500))
            noc_model = load_model(with_noc_head=True, verbose=False)
            crops = build_crop_set(list(ds), noc_model.input_size, 0.15, 1.0, min_px, desc="val crops",
                                   progress=False)
            r = evaluate_noc(noc_model, crops)
            row["val_noc_error"] = r["mean"]
            row["val"] = dict(r, split=ds.make_command(), frames=len(ds), min_object_pixels=min_px)
        else:
            row["val_note"] = f"val split not found at {val}: run `sufleca data make --split val ...`"
    queue.put(row)


def run(kind: str, threads: int, reps: int, val: str | None) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_measure, args=(kind, threads, reps, val, q))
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
    args = ap.parse_args()
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    results = {"default": run("default", args.threads, args.reps, args.val)}
    for kind in ("vit_s14_448", "vit_b14_448"):
        results[kind] = run(kind, args.threads, args.vit_reps, None)
    results["_meta"] = {"threads": args.threads, "machine": platform.platform(), "cpus": os.cpu_count(),
                        "image": [480, 640], "note": "ViT rows use random weights (architecture cost only)"}
    print(f"{'model':<14} {'input':>5} {'dim':>5} {'ms/image':>9} {'peak MB':>8} {'params':>11} {'val NOC err':>11}")
    for k in ("default", "vit_s14_448", "vit_b14_448"):
        r = results[k]
        v = r.get("val_noc_error")
        print(f"{k:<14} {r['input']:>5} {r['dim']:>5} {r['ms']:>9.1f} {r['peak_mb']:>8.0f} {r['parameters']:>11,} "
              f"{'-' if v is None else f'{v:.4f}':>11}")
    d = results["default"]
    print(f"ratios: vit_s14_448 / default = {results['vit_s14_448']['ms'] / d['ms']:.1f}x, "
          f"vit_b14_448 / default = {results['vit_b14_448']['ms'] / d['ms']:.1f}x")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
