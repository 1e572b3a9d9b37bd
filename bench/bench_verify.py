"""Verification variants over several splits: accuracy, time and how well ``confident`` flags wrong fits.

Two uses:

- the benchmark (default): variants ``paper`` (no verification), ``points`` (point-agreement
  verification, the previous default) and ``render`` (render-and-compare, the default; the
  benchmark's ``full`` variant) on the test split with monocular-like depth, the test split clean and
  the real-assets split; writes ``bench/results/verify.json``;
- ``--sweep``: settings of the render-and-compare stage on the val split and the real-assets split
  (where defaults are chosen; never on test); writes ``bench/results/verify_sweep.json``.

The splits (paths relative to the repository root, as the README makes them)::

    sufleca data make --split test --n 120 --seed 0 --degrade mono --out ../datasets/test
    sufleca data make --split test --n 120 --seed 0 --degrade none --out ../datasets/test_clean
    sufleca data make --split real-assets --n 100 --seed 0 --degrade mono --assets ASSETS --out ../datasets/real_assets
    sufleca data make --split val --n 150 --seed 2 --degrade mono --out ../datasets/val

    .venv/bin/python bench/bench_verify.py            # or --sweep

Each (split, variant) alignment export is cached under ``--work`` (reused when its config hash
matches), so a rerun only aligns what changed. The baseline of every ratio is ``paper``, run in the
same process.

The same three splits with inexact CADs (every CAD another instance of its category), against these
exact-CAD figures and the ceiling of a perfect fit of the substitute CAD: ``bench/bench_inexact.py``
(``bench/results/inexact.json``; it reuses this script's exact exports from ``--work``).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from sufleca.data.dataset import FrameDataset
from sufleca.eval.benchmark import (
    confidence_summary,
    make_aligner_factory,
    read_export,
    run_benchmark,
)
from sufleca.eval.variants import VARIANTS, Variant
from sufleca.types import json_safe

ROOT = Path(__file__).resolve().parent.parent

BENCH_SPLITS = {"mono": "../datasets/test", "clean": "../datasets/test_clean", "real_assets": "../datasets/real_assets"}
SWEEP_SPLITS = {"val": "../datasets/val", "real_assets": "../datasets/real_assets"}


# The sweep's base: the first settings of render-and-compare (before the sweep chose the defaults)
FIRST = {"size": 96, "turns": 4, "turn_margin": 0.0, "anisotropy_weight": 0.0}


def _render(name: str, description: str, **render: Any) -> Variant:
    """A sweep variant: the first settings with ``render`` changed."""
    return Variant(name, {"verify": {"render": {**FIRST, **render}}}, description=description)


BENCH_VARIANTS = [VARIANTS["paper"], VARIANTS["points"], Variant("render", {}, description=VARIANTS["full"].description)]
SWEEP_VARIANTS = [
    VARIANTS["paper"], VARIANTS["points"],
    _render("render_first", "first settings: 96 px, quarter turns, no turn margin, no anisotropy penalty"),
    _render("render_norefine", "no refinement", refine_top=0),
    _render("render_refine1", "refine the best hypothesis only", refine_top=1),
    _render("render_turns2", "half turns only", turns=2),
    _render("render_noturn", "no turns", turns=1),
    _render("render_tau05", "tau_rel 0.05", tau_rel=0.05),
    _render("render_size64", "64 px crops", size=64),
    _render("render_aniso", "anisotropy penalty 0.5", anisotropy_weight=0.5),
    _render("render_nofree", "no free-space term", free_space_weight=0.0),
    _render("render_nosil", "no silhouette term", silhouette_weight=0.0),
    _render("render_upright", "upright prior (up estimated from the depth), no tilt penalty", upright=True),
    _render("render_upright_tilt", "upright prior and tilt penalty 0.5", upright=True, tilt_weight=0.5),
    Variant("render_views6", {"verify": {"n_views": 6, "render": FIRST}}, description="all six views fitted"),
    _render("r_t1_s64", "no turns, 64 px", turns=1, size=64),
    _render("r_t1_s64_nofree", "no turns, 64 px, no free-space term", turns=1, size=64, free_space_weight=0.0),
    _render("r_t1_s64_top3", "no turns, 64 px, refine 3", turns=1, size=64, refine_top=3),
    _render("r_t2_s64_aniso", "half turns, 64 px, anisotropy 0.5", turns=2, size=64, anisotropy_weight=0.5),
    _render("r_t4_s64_aniso1", "quarter turns, 64 px, anisotropy 1.0", turns=4, size=64, anisotropy_weight=1.0),
    _render("r_t4_s64_m05", "quarter turns, 64 px, turn margin 0.05", turns=4, size=64, turn_margin=0.05),
    _render("r_t4_s64_m15", "quarter turns, 64 px, turn margin 0.15", turns=4, size=64, turn_margin=0.15),
    _render("r_t2_s64_m10", "half turns, 64 px, turn margin 0.1", turns=2, size=64, turn_margin=0.1),
    _render("r_t4_s64_m10_a05", "quarter turns, 64 px, turn margin 0.1, anisotropy 0.5 (the defaults)", turns=4,
            size=64, turn_margin=0.1, anisotropy_weight=0.5),
]


def _p90_ms(export: Path) -> float:
    recs = [r for r in read_export(export) if r.get("status") == "ok"]
    return float(np.percentile([r["timings_ms"]["total"] for r in recs], 90)) if recs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", action="store_true", help="settings sweep on val and real-assets (choose defaults)")
    ap.add_argument("--variants", nargs="+", default=None, help="only these variants (names above)")
    ap.add_argument("--work", default="bench_out/verify", help="folder for the exports and render pools")
    ap.add_argument("--out", default=None, help="JSON result (default bench/results/verify[_sweep].json)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N instances of each split")
    ap.add_argument("--splits", nargs="+", default=None, help="only these splits (to run them in parallel)")
    args = ap.parse_args()
    splits = SWEEP_SPLITS if args.sweep else BENCH_SPLITS
    if args.splits:
        splits = {k: v for k, v in splits.items() if k in args.splits}
    variants = SWEEP_VARIANTS if args.sweep else BENCH_VARIANTS
    if args.variants:
        variants = [v for v in variants if v.name in args.variants]
    work = Path(args.work)
    factory = make_aligner_factory(pool_cache=work / "pools")
    t0 = time.perf_counter()
    rows: dict[str, dict[str, Any]] = {v.name: {"description": v.description, "config": dict(v.config)}
                                       for v in variants}
    per_split_conf: dict[str, list] = {v.name: [] for v in variants}
    commands = {}
    for split, path in splits.items():
        ds = FrameDataset(ROOT / path if not Path(path).is_absolute() else path)
        commands[split] = ds.make_command()
        # the benchmark's per-split summaries go to bench/results/synthetic_verify_<split>.json too
        summary = run_benchmark(ds, work / split, variants=variants, limit=args.limit, aligner_factory=factory,
                                plot=not args.sweep, result_name=f"verify_{split}",
                                results_dir=None if args.sweep or args.out else ROOT / "bench" / "results")
        for v in variants:
            s = summary["variants"][v.name]
            rows[v.name][f"{split}_inst"] = s["inst_acc"]
            rows[v.name][f"{split}_cat"] = s["cat_acc"]
            rows[v.name][f"{split}_median_ms"] = s["per_instance_ms"]["total"]
            rows[v.name][f"{split}_p90_ms"] = _p90_ms(work / split / "exports" / f"{v.name}.jsonl")
            rows[v.name][f"{split}_per_category"] = s["per_category"]
            if s.get("confidence"):
                rows[v.name][f"{split}_confidence"] = s["confidence"]
            inst = json.loads((work / split / f"instances_{v.name}.json").read_text())["instances"]
            per_split_conf[v.name] += [(i["correct"], i.get("confident")) for i in inst]
    for v in variants:
        r = rows[v.name]
        r["median_ms"] = float(np.median([r[f"{s}_median_ms"] for s in splits]))
        r["p90_ms"] = float(np.max([r[f"{s}_p90_ms"] for s in splits]))
        conf = confidence_summary([c for c, _ in per_split_conf[v.name]], [f for _, f in per_split_conf[v.name]])
        if conf:
            r["confidence"] = conf
    base = rows.get("paper", {})
    names = list(splits)
    print(f"{'variant':18} " + " ".join(f"{s + ' inst':>17}" for s in names) + f" {'median ms':>10} {'p90 ms':>8} {'x time':>7}")
    for name, r in rows.items():
        ratio = r["median_ms"] / base["median_ms"] if base.get("median_ms") else float("nan")
        print(f"{name:18} " + " ".join(f"{r[f'{s}_inst']:>17.1f}" for s in names)
              + f" {r['median_ms']:>10.0f} {r['p90_ms']:>8.0f} {ratio:>7.2f}")
    for name, r in rows.items():
        if r.get("confidence"):
            c = r["confidence"]
            print(f"confidence {name}: {c['n_flagged']} of {c['n']} flagged; wrong when flagged "
                  f"{c['precision_wrong_when_flagged']}; correct flagged {c['share_correct_flagged']}")
    result: dict[str, Any] = {
        "variants": rows, "splits": commands, "seconds": round(time.perf_counter() - t0, 1),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "command": "python bench/bench_verify.py" + (" --sweep" if args.sweep else ""),
    }
    if not args.sweep and "render" in rows and rows["render"].get("confidence"):
        c = rows["render"]["confidence"]
        result["confidence"] = {"precision_wrong_when_flagged": c["precision_wrong_when_flagged"],
                                "share_correct_flagged": c["share_correct_flagged"]}
    out = Path(args.out or ROOT / "bench" / "results" / ("verify_sweep.json" if args.sweep else "verify.json"))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=1, allow_nan=False) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
