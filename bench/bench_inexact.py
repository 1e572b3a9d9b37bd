"""Inexact CADs: accuracy when the CAD is another instance of the category, against the exact CAD and the ceiling.

Every split of ``bench_verify.py`` is made a second time with ``--inexact-cad 1.0``: the same
frames (same seeds: images, depth, masks and poses are byte for byte those of the exact split), but
every instance's CAD is another procedural instance of its category (for a real Poly Haven mesh of
the real-assets split: a procedural CAD of its category). Per split it aligns both with the variants
``paper`` (no verification) and ``full`` (the default) and reports, in % of instances at
20 cm / 20° / 20 %:

- ``exact``: the exact split (the CAD that was rendered);
- ``full``, ``paper``: the inexact split;
- ``ceiling``: the substitute CAD placed with the true rotation, its box scaled to the true object's
  box and its box centre on the true centre (``sufleca.eval.ceiling``), scored with the same metric:
  what a perfect fit of that CAD can reach (the annotation is the true mesh's pose, so a perfect fit
  of another shape is still wrong where the two boxes' proportions or origins differ);
- per split the confidence flag of ``full`` on inexact CADs, and for real-assets the same figures
  over the instances whose true mesh is a real one (``real_only``).

The splits (paths relative to the repository root)::

    sufleca data make --split test --n 120 --seed 0 --degrade mono --inexact-cad 1.0 --out ../datasets/test_inexact
    sufleca data make --split test --n 120 --seed 0 --degrade none --inexact-cad 1.0 --out ../datasets/test_clean_inexact
    sufleca data make --split real-assets --n 100 --seed 0 --degrade mono --assets ASSETS --inexact-cad 1.0 --out ../datasets/real_assets_inexact
    # and the exact splits of bench_verify.py: ../datasets/test, ../datasets/test_clean, ../datasets/real_assets

    .venv/bin/python bench/bench_inexact.py      # -> bench/results/inexact.json

``--val``: the val splits instead (``val_inexact`` / ``val``, ``val_clean_inexact`` / ``val_clean``:
``--split val --n 150 --seed 2 --degrade mono|none [--inexact-cad 1.0]``), with the candidate
settings ``TRY_VARIANTS`` (where changes for inexact CADs are tried; never on test); writes
``bench/results/inexact_val.json``.

``retrieval_true_cad_excluded`` in the result is copied from ``bench/results/retrieval_verified.json``
(the entry ``bench_retrieval_verified.py --exclude-true-cad`` writes, with its command), when there.

Each (split, variant) export is cached under ``--work``; ``--seed-exports DIR`` (default
``bench_out/verify``, bench_verify.py's work folder) lends its exact-split exports to a first run:
they are reused only when their config hash and dataset match, otherwise realigned.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from sufleca.data.dataset import FrameDataset, ObjectAnnotation
from sufleca.eval.benchmark import confidence_summary, instance_key, make_aligner_factory, run_benchmark
from sufleca.eval.ceiling import ceiling_errors
from sufleca.eval.errors import AccuracyConfig
from sufleca.eval.protocol import summarize_accuracy
from sufleca.eval.variants import VARIANTS, Variant
from sufleca.io import read_json
from sufleca.types import json_safe

ROOT = Path(__file__).resolve().parent.parent

# split -> (inexact dataset, exact dataset, bench_verify's name of the exact split)
SPLITS = {
    "mono": ("../datasets/test_inexact", "../datasets/test", "mono"),
    "clean": ("../datasets/test_clean_inexact", "../datasets/test_clean", "clean"),
    "real_assets": ("../datasets/real_assets_inexact", "../datasets/real_assets", "real_assets"),
}
VAL_SPLITS = {
    "val_mono": ("../datasets/val_inexact", "../datasets/val", None),
    "val_clean": ("../datasets/val_clean_inexact", "../datasets/val_clean", None),
}
VARIANTS_RUN = [VARIANTS["paper"], VARIANTS["full"]]
# settings tried for inexact CADs, on val only (bench_inexact.py --val)
TRY_VARIANTS: list[Variant] = [
    Variant("tau2", {"verify": {"render": {"tau_rel": 0.2, "tau_min": 0.04}}},
            description="render-and-compare with twice the depth tolerance (shape differences tolerated)"),
    Variant("margin2", {"verify": {"render": {"turn_margin": 0.2}}},
            description="twice the margin a turned hypothesis must beat the fit's own orientation by"),
    Variant("no_extent", {"verify": {"extent": {"enabled": False}}},
            description="the verified pose without the extent refit"),
    Variant("refine3", {"verify": {"render": {"refine_top": 3}}},
            description="three hypotheses refined instead of two (the right turn is often second or third)"),
    Variant("silhouette2", {"verify": {"render": {"silhouette_weight": 2.0}}},
            description="the silhouette agreement weighted twice (the outline depends less on the shape's details)"),
    Variant("depth_half", {"verify": {"render": {"depth_weight": 0.5}}},
            description="the depth agreement weighted half (another shape's depth agrees less whatever the pose)"),
    Variant("no_support", {"verify": {"support": {"enabled": False}}},
            description="the verified pose without being set down on the surface under the object"),
    Variant("upright", {"verify": {"render": {"upright": True}}},
            description="the upright prior: every fit also tilted upright along the estimated scene up"),
    Variant("upright_tilt", {"verify": {"render": {"upright": True, "tilt_weight": 0.2}}},
            description="the upright prior with a tilt penalty (0.2 per 90 degrees)"),
]


def _annotations(ds: FrameDataset) -> dict[str, ObjectAnnotation]:
    """Every annotated instance of the dataset by its benchmark key (from the frames' meta.json)."""
    out = {}
    for fid in ds.frame_ids:
        meta = read_json(ds.root / "frames" / fid / "meta.json")
        for o in meta["objects"]:
            a = ObjectAnnotation.from_dict(o, f"frame {fid}")
            out[instance_key(fid, a.instance_id)] = a
    return out


def ceiling(ds: FrameDataset, keys: list[str], acc: AccuracyConfig) -> dict[str, Any]:
    """The ceiling of the dataset's CADs over the instances ``keys``: per instance correct, and the
    share passing each criterion alone."""
    ann = _annotations(ds)
    a = [ann[k] for k in keys]
    err = ceiling_errors([o.T_cam_from_cad for o in a], [ds.load_mesh(o.gt_mesh_file).bounds for o in a],
                         [ds.load_mesh(o.mesh_file).bounds for o in a], [o.symmetry for o in a], acc)
    correct = err.correct(acc)
    _, cat, inst = summarize_accuracy([o.category for o in a], correct, None)
    return {"correct": correct, "inst_acc": inst, "cat_acc": cat,
            "translation_pass": 100.0 * float(np.mean(err.translation_m <= acc.max_translation_m)),
            "scale_pass": 100.0 * float(np.mean(err.scale_pct <= acc.max_scale_pct)),
            "median_translation_cm": 100.0 * float(np.median(err.translation_m)),
            "median_scale_pct": float(np.median(err.scale_pct))}


def _seed_exports(src: Path, dst: Path, names: dict[str, str]) -> None:
    """Copy ``src/<a>.jsonl`` to ``dst/<b>.jsonl`` for ``names`` {b: a} where ``dst`` has none
    (the variant field renamed): the runner reuses them only if their config hash and dataset match."""
    for b, a in names.items():
        s, d = src / f"{a}.jsonl", dst / f"{b}.jsonl"
        if s.is_file() and not d.exists():
            d.parent.mkdir(parents=True, exist_ok=True)
            lines = []
            for line in s.read_text().splitlines():
                if line.strip():
                    rec = json.loads(line)
                    rec["variant"] = b
                    lines.append(json.dumps(rec, allow_nan=False))
            d.write_text("\n".join(lines) + "\n")


def _instances(work: Path, name: str) -> dict[str, dict[str, Any]]:
    return {i["key"]: i for i in json.loads((work / f"instances_{name}.json").read_text())["instances"]}


def _subset_acc(inst: dict[str, dict[str, Any]], keys: list[str]) -> float:
    return 100.0 * float(np.mean([inst[k]["correct"] for k in keys])) if keys else float("nan")


def run_split(name: str, inexact_dir: str, exact_dir: str, seed_from: str | None, *, variants: list[Variant],
              work: Path, factory: Any, limit: int | None, seed_exports: Path | None) -> dict[str, Any]:
    """Both datasets of one split through the benchmark, plus the ceiling; one entry of the result."""
    acc = AccuracyConfig()
    ds_in, ds_ex = (FrameDataset(ROOT / d) for d in (inexact_dir, exact_dir))
    if ds_in.frame_ids != ds_ex.frame_ids:
        raise SystemExit(f"{name}: {inexact_dir} and {exact_dir} do not hold the same frames")
    if seed_exports is not None and seed_from is not None:
        _seed_exports(seed_exports / seed_from / "exports", work / f"{name}_exact" / "exports",
                      {"paper": "paper", "full": "render"})
    summaries = {}
    for kind, ds in (("exact", ds_ex), ("inexact", ds_in)):
        summaries[kind] = run_benchmark(ds, work / f"{name}_{kind}", variants=variants, limit=limit,
                                        aligner_factory=factory, plot=False, result_name=f"{kind}_{name}")
    inst = {kind: {v.name: _instances(work / f"{name}_{kind}", v.name) for v in variants} for kind in summaries}
    keys = list(inst["inexact"][variants[0].name])
    if list(inst["exact"][variants[0].name]) != keys:
        raise SystemExit(f"{name}: the exact and inexact runs scored different instances")
    ceil = ceiling(ds_in, keys, acc)
    entry: dict[str, Any] = {v.name: None for v in variants}
    entry.update({"ceiling": None, "exact": {}, "n_instances": len(keys), "data_inexact": ds_in.make_command(),
                  "data_exact": ds_ex.make_command(), "dataset_inexact": Path(inexact_dir).name,
                  "dataset_exact": Path(exact_dir).name, "cat": {"exact": {}}})
    for v in variants:
        s_in, s_ex = summaries["inexact"]["variants"][v.name], summaries["exact"]["variants"][v.name]
        entry[v.name] = s_in["inst_acc"]
        entry["exact"][v.name] = s_ex["inst_acc"]
        entry["cat"][v.name] = s_in["cat_acc"]
        entry["cat"]["exact"][v.name] = s_ex["cat_acc"]
        entry.setdefault("median_errors", {})[v.name] = s_in["median_errors"]["all"]
        entry.setdefault("per_category", {})[v.name] = s_in["per_category"]
        entry.setdefault("per_instance_ms", {})[v.name] = s_in["per_instance_ms"]["total"]
        entry.setdefault("status_counts", {})[v.name] = s_in["status_counts"]
        entry.setdefault("config_hash", {})[v.name] = s_in["config_hash"]
        if s_in.get("confidence"):
            entry.setdefault("confidence", {})[v.name] = s_in["confidence"]
    entry["ceiling"] = ceil["inst_acc"]
    entry["cat"]["ceiling"] = ceil["cat_acc"]
    entry["ceiling_detail"] = {k: ceil[k] for k in ("translation_pass", "scale_pass", "median_translation_cm",
                                                    "median_scale_pct")}
    correct_ceiling = dict(zip(keys, ceil["correct"].tolist()))
    for v in variants:  # how many of the fits are correct where even the ceiling is not
        entry.setdefault("correct_beyond_ceiling", {})[v.name] = int(sum(
            inst["inexact"][v.name][k]["correct"] and not correct_ceiling[k] for k in keys))
    ann = _annotations(ds_in)
    real = [k for k in keys if Path(ann[k].gt_mesh_file).name.startswith("real-")]
    if real:
        entry["real_only"] = {"n_instances": len(real),
                              "ceiling": 100.0 * float(np.mean([correct_ceiling[k] for k in real])),
                              **{v.name: _subset_acc(inst["inexact"][v.name], real) for v in variants},
                              "exact": {v.name: _subset_acc(inst["exact"][v.name], real) for v in variants}}
    entry["_flags"] = [(inst["inexact"]["full"][k]["correct"], inst["inexact"]["full"][k].get("confident"))
                       for k in keys] if "full" in inst["inexact"] else []
    return entry


def print_table(splits: dict[str, dict[str, Any]], variants: list[Variant]) -> None:
    names = list(splits)
    print(f"\n{'% of instances (20 cm / 20° / 20 %)':40} " + " ".join(f"{s:>12}" for s in names))
    print(f"{'instances':40} " + " ".join(f"{splits[s]['n_instances']:>12}" for s in names))
    for v in variants:
        print(f"{v.name + ', exact CAD':40} " + " ".join(f"{splits[s]['exact'][v.name]:>12.1f}" for s in names))
    for v in variants:
        print(f"{v.name + ', inexact CAD':40} " + " ".join(f"{splits[s][v.name]:>12.1f}" for s in names))
    print(f"{'ceiling of the inexact CAD':40} " + " ".join(f"{splits[s]['ceiling']:>12.1f}" for s in names))
    print(f"{'  ceiling: translation / scale pass':40} " + " ".join(
        f"{splits[s]['ceiling_detail']['translation_pass']:>5.1f}/{splits[s]['ceiling_detail']['scale_pass']:<6.1f}"
        for s in names))
    if "full" in splits[names[0]]:
        print(f"{'full / ceiling':40} " + " ".join(f"{splits[s]['full'] / splits[s]['ceiling']:>12.2f}" for s in names))
        print(f"{'full, inexact: median cm / deg / %':40} " + " ".join(
            "{:>4.0f}/{:>4.1f}/{:>4.1f}".format(*[splits[s]['median_errors']['full'][k] or float('inf') for k in
                                                  ("translation_cm", "rotation_deg", "scale_pct")]) for s in names))
    for s in names:
        if "real_only" in splits[s]:
            r = splits[s]["real_only"]
            print(f"{s} real meshes only ({r['n_instances']}): exact " + " / ".join(
                f"{v.name} {r['exact'][v.name]:.1f}" for v in variants) + "; inexact " + " / ".join(
                f"{v.name} {r[v.name]:.1f}" for v in variants) + f"; ceiling {r['ceiling']:.1f}")


def retrieval_excluded(path: Path) -> dict[str, Any] | None:
    """The ``--exclude-true-cad`` entries of bench_retrieval_verified.py's result file, printed: the
    first (test mono) at the top, any other under ``other_splits``; None when there is none."""
    if not path.is_file():
        return None
    excluded = {k: {**v["true_cad_excluded"], "split": k, "n_instances": v["n_instances"], "n_cads": v["n_cads"],
                    "data": v["data"], "command": v["command"]}
                for k, v in json.loads(path.read_text()).items() if v.get("exclude_true_cad")}
    for k, v in excluded.items():
        print(f"verified retrieval, true CAD left out ({k}, {v['n_instances']} instances): inst_acc "
              f"{v['inst_acc']:.1f} % at K = {v['k']} (true CAD in the library {v['inst_acc_true_cad_in_library']:.1f} %, "
              f"true CAD given {v['inst_acc_true_cad']:.1f} %); without the category gate {v['inst_acc_no_category']:.1f} %, "
              f"chosen CAD of the instance's category {v['top1_same_category']:.3f}")
    if not excluded:
        return None
    first, *rest = excluded
    return {**excluded[first], **({"other_splits": {k: excluded[k] for k in rest}} if rest else {})}


def merge_retrieval(out: Path) -> None:
    """``--merge-retrieval``: put the retrieval entries into an existing result without aligning."""
    result = json.loads(out.read_text())
    excluded = retrieval_excluded(ROOT / "bench" / "results" / "retrieval_verified.json")
    if excluded is None:
        raise SystemExit("bench/results/retrieval_verified.json has no --exclude-true-cad entry")
    result["retrieval_true_cad_excluded"] = excluded
    result["merge_command"] = "python bench/bench_inexact.py --merge-retrieval"
    out.write_text(json.dumps(json_safe(result), indent=1, allow_nan=False) + "\n")
    print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--val", action="store_true", help="the val splits with TRY_VARIANTS (choose settings)")
    ap.add_argument("--splits", nargs="+", default=None, help="only these splits")
    ap.add_argument("--variants", nargs="+", default=None, help="only these variants (of paper, full, TRY_VARIANTS)")
    ap.add_argument("--work", default="bench_out/inexact", help="folder for the exports and render pools")
    ap.add_argument("--seed-exports", default="bench_out/verify",
                    help="bench_verify.py's work folder, whose exact exports seed a first run ('' for none)")
    ap.add_argument("--limit", type=int, default=None, help="only the first N instances of each split")
    ap.add_argument("--out", default=None, help="JSON result (default bench/results/inexact[_val].json)")
    ap.add_argument("--merge-retrieval", action="store_true", help="only copy the --exclude-true-cad entries of "
                    "bench/results/retrieval_verified.json into an existing --out (no alignment)")
    args = ap.parse_args()
    if args.merge_retrieval:
        merge_retrieval(Path(args.out or ROOT / "bench" / "results" / "inexact.json"))
        return
    splits = VAL_SPLITS if args.val else SPLITS
    if args.splits:
        splits = {k: v for k, v in splits.items() if k in args.splits}
    variants = VARIANTS_RUN + (TRY_VARIANTS if args.val else [])
    if args.variants:
        variants = [v for v in variants if v.name in args.variants]
    work = Path(args.work)
    factory = make_aligner_factory(pool_cache=work / "pools")
    seed = Path(args.seed_exports) if args.seed_exports else None
    t0 = time.perf_counter()
    result: dict[str, Any] = {"splits": {}}
    flags: list[tuple[bool, Any]] = []
    for name, (inexact_dir, exact_dir, seed_from) in splits.items():
        entry = run_split(name, inexact_dir, exact_dir, seed_from, variants=variants, work=work, factory=factory,
                          limit=args.limit, seed_exports=seed)
        flags += entry.pop("_flags")
        result["splits"][name] = entry
    print_table(result["splits"], variants)
    conf = confidence_summary([c for c, _ in flags], [f for _, f in flags])
    if conf:
        result["confidence"] = conf
        f = {k: "-" if conf[k] is None else f"{conf[k]:.3f}" for k in
             ("precision_wrong_when_flagged", "share_correct_flagged", "share_wrong_flagged")}
        print(f"confidence of full on inexact CADs ({', '.join(splits)}): {conf['n_flagged']} of {conf['n']} "
              f"flagged; wrong when flagged {f['precision_wrong_when_flagged']}; correct flagged "
              f"{f['share_correct_flagged']}; wrong flagged {f['share_wrong_flagged']}")
    if not args.val:
        excluded = retrieval_excluded(ROOT / "bench" / "results" / "retrieval_verified.json")
        if excluded:
            result["retrieval_true_cad_excluded"] = excluded
    cmd = "python bench/bench_inexact.py" + (" --val" if args.val else "")
    for flag, value in (("--splits", args.splits), ("--variants", args.variants), ("--limit", args.limit),
                        ("--out", args.out)):
        if value:
            cmd += f" {flag} " + (" ".join(value) if isinstance(value, list) else str(value))
    result.update({"variants": {v.name: {"description": v.description, "config": dict(v.config)} for v in variants},
                   "accuracy": "instance accuracy in %, 20 cm / 20 deg / 20 %, symmetry-aware; ceiling: "
                               "sufleca.eval.ceiling", "command": cmd,
                   "seconds": round(time.perf_counter() - t0, 1),
                   "machine": f"{platform.machine()} {platform.processor() or ''}".strip()})
    out = Path(args.out or ROOT / "bench" / "results" / ("inexact_val.json" if args.val else "inexact.json"))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=1, allow_nan=False) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
