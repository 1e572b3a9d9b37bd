"""The rgb and rgbn feature models side by side: val NOC error and alignment accuracy on three splits.

    sufleca data make --split val --n 150 --seed 2 --degrade mono --out ../datasets/val
    sufleca data make --split test --n 120 --seed 0 --degrade mono --out ../datasets/test
    sufleca data make --split test --n 120 --seed 0 --degrade none --out ../datasets/test_clean
    sufleca data make --split real-assets --n 100 --seed 0 --degrade mono --assets ASSETS --out ../datasets/real_assets
    OMP_WAIT_POLICY=PASSIVE sufleca train configs/rgbn.yaml
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_features_compare.py --rgbn runs/rgbn/best_model.pt

Per model (``rgb``: the shipped default; ``rgbn``: ``--rgbn MODEL``): the val NOC error, its object
median and the share of val objects turned by a quarter or half turn (``bench_features.noc_summary``),
then ``sufleca bench synthetic``'s default pipeline (variant ``full``: render-and-compare, exact
CADs) on the test split with monocular-like depth (``mono_inst``), the same clean (``clean_inst``)
and the real-assets split (``real_assets_inst``), instance accuracy at 20 cm / 20° / 20 % in
percent, and the training minutes (the last epoch's wall time in the run's history).
``retrieval_top5`` is ``bench/bench_retrieval.py``'s top-5 for the rgb model (its committed result)
and null for rgbn: retrieval reads RGB templates only (an rgbn model is refused there). The baseline
of every difference is the rgb model, run in the same process. ``--only rgb|rgbn`` runs one model and
keeps the other's entry of an existing file. Prints a table, writes
``bench/results/features_compare.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "results" / "features_compare.json"
SPLITS = {"mono_inst": "../datasets/test", "clean_inst": "../datasets/test_clean",
          "real_assets_inst": "../datasets/real_assets"}
SHIP_MARGIN = 3.0  # points on real-assets and on mono the rgbn model must gain to become the default

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_features import noc_summary


def train_minutes(model_path: Path) -> float | None:
    """Minutes of training: the last epoch's ``wall_s`` in the run's ``history.json`` (next to the
    model file) or in the shipped model's metadata (``<model>.json``)."""
    for meta in (model_path.parent / "history.json", model_path.with_suffix(".json")):
        if meta.is_file():
            data = json.loads(meta.read_text())
            hist = data if isinstance(data, list) else data.get("history", [])
            if hist:
                return round(float(hist[-1]["wall_s"]) / 60.0, 1)
    return None


def run_model(name: str, model: str | None, work: Path, val: str, limit: int | None) -> dict:
    from sufleca.data.dataset import FrameDataset
    from sufleca.eval.benchmark import make_aligner_factory, run_benchmark
    from sufleca.eval.variants import Variant
    from sufleca.models.feature_model import load_model

    path = (ROOT / "src" / "sufleca" / "assets" / "default_model.pt") if model is None else Path(model).resolve()
    feat = load_model(path, with_noc_head=True, verbose=False)
    row = {"model": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else path.name,
           "inputs": feat.inputs, "weights_hash": feat.weights_hash}
    row.update(noc_summary(feat, str(ROOT / val)))
    del feat
    factory = make_aligner_factory(model=None if model is None else str(path), pool_cache=work / name / "pools")
    full = Variant("full", {}, description="the default pipeline (render-and-compare)")
    for key, split in SPLITS.items():
        ds = FrameDataset(ROOT / split)
        t = time.perf_counter()
        s = run_benchmark(ds, work / name / key, variants=[full], limit=limit, aligner_factory=factory, plot=False,
                          model_label=name)["variants"]["full"]
        row[key] = s["inst_acc"]
        row[key.replace("_inst", "_cat")] = s["cat_acc"]
        row[key.replace("_inst", "_median_ms")] = s["per_instance_ms"]["total"]
        row[key.replace("_inst", "_command")] = ds.make_command()
        print(f"{name} {key}: {s['inst_acc']:.1f} % ({time.perf_counter() - t:.0f} s)", file=sys.stderr)
    row["train_minutes"] = train_minutes(path)
    retrieval = ROOT / "bench" / "results" / "retrieval.json"
    row["retrieval_top5"] = None
    if model is None and retrieval.is_file():  # the shipped model with its retrieval head
        row["retrieval_top5"] = json.loads(retrieval.read_text()).get("top5")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rgbn", default="runs/rgbn/best_model.pt", metavar="MODEL", help="the rgbn model file")
    ap.add_argument("--only", choices=("rgb", "rgbn"), default=None, help="run one model, keep the other's entry")
    ap.add_argument("--val", default="../datasets/val")
    ap.add_argument("--work", default="bench_out/features_compare", help="exports and render pools")
    ap.add_argument("--limit", type=int, default=None, help="only the first N instances of each split")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    out = Path(args.out)
    result = json.loads(out.read_text()) if out.is_file() else {}
    models = {"rgb": None, "rgbn": args.rgbn}
    command = ("OMP_WAIT_POLICY=PASSIVE python bench/bench_features_compare.py --rgbn "
               + (args.rgbn if not Path(args.rgbn).is_absolute() else Path(args.rgbn).name))
    for name, model in models.items():
        if args.only in (None, name):
            result[name] = run_model(name, model, Path(args.work), args.val, args.limit)
            result[name]["command"] = command + (f" --only {name}" if args.only else "")  # what made this entry
    result["command"] = command
    keys = ("val_noc_error", "val_noc_object_median", "val_turn_share", "mono_inst", "clean_inst",
            "real_assets_inst", "retrieval_top5", "train_minutes")
    print(f"{'':22} {'rgb':>8} {'rgbn':>8} {'rgbn-rgb':>9}")
    for k in keys:
        a, b = (result.get(m, {}).get(k) for m in ("rgb", "rgbn"))
        d = f"{b - a:>9.3f}" if isinstance(a, float | int) and isinstance(b, float | int) else f"{'':>9}"
        cell = [f"{x:>8.3f}" if isinstance(x, float) else f"{x if x is not None else '-':>8}" for x in (a, b)]
        print(f"{k:22} {cell[0]} {cell[1]} {d}")
    if "rgb" in result and "rgbn" in result:
        gain = {k: result["rgbn"][k] - result["rgb"][k] for k in ("mono_inst", "real_assets_inst")}
        result["ship_rgbn"] = bool(all(g >= SHIP_MARGIN for g in gain.values()))
        result["rgbn_gain_points"] = {k: round(v, 2) for k, v in gain.items()}
        print(f"rgbn gains {gain}: {'ship it' if result['ship_rgbn'] else 'keep rgb the default'} "
              f"(needs +{SHIP_MARGIN} points on mono and real-assets)")
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
