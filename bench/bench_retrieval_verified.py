"""Retrieval decided by geometry: image-only retrieval vs aligning the K best and keeping the best verified.

    sufleca data make --split test --n 120 --seed 0 --degrade mono --out ../datasets/test
    sufleca data make --split test --n 120 --seed 0 --degrade none --out ../datasets/test_clean
    sufleca data make --split val --n 150 --seed 2 --degrade mono --out ../datasets/val
    .venv/bin/python bench/bench_retrieval_verified.py --split val=../datasets/val      # choose K
    .venv/bin/python bench/bench_retrieval_verified.py --split mono=../datasets/test --split clean=../datasets/test_clean

Per split: an index of every CAD of the split (``meshes/``, categories from the annotations, the
shipped model and retrieval head), then for every annotated instance of the first ``--frames``
frames: category-gated retrieval of the ``max(--ks)`` best CADs (the category is given, as
``--category`` gives it), each aligned to the instance (``Aligner.align_candidates``: one shared
featurisation), and, as the baseline, the true CAD aligned. For each K the chosen CAD is the best
verified among the first K (K = 1 is image-only retrieval: the top CAD). Reported per split:
``image_only`` {top1_same_category, inst_acc}, ``verified`` {K: {top1_same_category, inst_acc,
median_ms, true_cad_in_top_k}}, ``gt_cad`` {inst_acc}; top1_same_category: the chosen CAD is the instance's own CAD;
true_cad_in_top_k: the instance's own CAD is among the K candidates (what a perfect
choice would reach); inst_acc: alignment accuracy (%, 20 cm / 20 deg / 20 %, symmetry-aware) of the chosen CAD's pose
against the annotation; median_ms (at the largest K only): wall time of retrieval + alignment of the
K candidates per instance, render pools built beforehand (once per CAD, offline), with
``median_ms_serial`` the same call with ``Aligner.overlap_candidates`` off (the baseline: one
candidate after the other, the same results; the default fits each next candidate in a second
thread while it verifies the current one; the two alternate which runs first) and ``ratio_to_serial``. Prints a table, writes bench/results/retrieval_verified.json
(one entry per split name; an existing file's other splits are kept).

``--exclude-true-cad`` (what a user whose library lacks the object's own CAD gets; issue #27)::

    .venv/bin/python bench/bench_retrieval_verified.py --split mono_excluded=../datasets/test --ks 1,3,5,8 \
        --frames 60 --exclude-true-cad

adds, per instance, the same retrieval and verification from the index without the instance's own CAD
(``index_without``: the index's arrays less that CAD's templates, so the coarse search and its
widening run exactly as on a library built without it), once category-gated (as above) and once
over the whole library (no gate). The entry gets ``exclude_true_cad: true`` and
``true_cad_excluded`` {K: {inst_acc, inst_acc_no_category, top1_same_category}} for every K and, at
the largest K, the headline ``inst_acc`` (gated), ``inst_acc_no_category``,
``top1_same_category`` (without the gate: the chosen CAD is of the instance's category; with the
gate it is so by construction), ``inst_acc_true_cad_in_library`` (the same run's verified accuracy
with the full library) and ``inst_acc_true_cad`` (the true CAD given). Times are not reported for it
(candidates already aligned for the instance are reused).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sufleca.data.dataset import FrameDataset
from sufleca.eval.errors import AccuracyConfig, pose_errors
from sufleca.models.registry import load_featurizer
from sufleca.pipeline import Aligner, candidate_score
from sufleca.retrieval import CadSource, build_index, retrieve
from sufleca.retrieval.head import retrieval_featurizer
from sufleca.retrieval.index import RetrievalIndex
from sufleca.types import AlignmentResult, Observation
from sufleca.verification import RenderOutcome

ROOT = Path(__file__).resolve().parent.parent


VERIFY_TERMS = ("total", "score", "depth_agreement", "silhouette", "coverage", "free_space")


def verify_terms(result: AlignmentResult) -> dict:
    """The render-and-compare terms of a candidate's chosen pose, as result.json writes them (None
    without render-and-compare)."""
    ver = result.verification
    if not isinstance(ver, RenderOutcome):
        return dict.fromkeys(VERIFY_TERMS)
    terms = ver.score.to_dict()
    return {"total": ver.choice_score, **{k: terms[k] for k in VERIFY_TERMS[1:]}}


def dump_rows(rows: list[dict], path: Path) -> None:
    """One JSON line per instance: per candidate its retrieval score, verification terms, fit
    score, whether it is the true CAD and whether its pose is correct (to study choice rules)."""
    acc = AccuracyConfig()
    with open(path, "w") as f:
        for r in rows:
            n = len(r["cands"])
            correct = pose_errors(r["poses"], [r["gt"]] * n, [r["sym"]] * n, acc).correct(acc) if n else []
            f.write(json.dumps({"cands": r["cands"], "true": [c == r["cad"] for c in r["cands"]],
                                "correct": [bool(c) for c in correct], "ret_scores": r["ret_scores"],
                                "terms": r["terms"], "fit": r["fit"], "choice_score": r["scores"],
                                "gt_cad_correct": r["gt_correct"]}, default=float) + "\n")


def index_without(index: RetrievalIndex, cad_id: str) -> RetrievalIndex:
    """The index of the same library less the CAD ``cad_id``: its templates dropped, the other CADs'
    rows renumbered, the patches shared; every partition's ANN index built again from what is left."""
    rows = [i for i, c in enumerate(index.cads) if c.cad_id == cad_id]
    if len(rows) != 1:
        raise SystemExit(f"index_without: {len(rows)} CADs named {cad_id!r}")
    drop = rows[0]
    keep = index.template_cad != drop
    tc = index.template_cad[keep]
    return RetrievalIndex(meta=index.meta, cads=[c for i, c in enumerate(index.cads) if i != drop],
                          pooled=index.pooled[keep], template_cad=np.where(tc > drop, tc - 1, tc),
                          template_view=index.template_view[keep], patch_start=index.patch_start[keep],
                          patch_count=index.patch_count[keep], patches=index.patches)


def excluded_candidates(frame, mask, obs, o, *, index, feat, aligner, ds, root, kmax, known) -> dict:
    """The verified-retrieval candidates of one instance from the library without its own CAD:
    {"category": ..., "none": ...} (gated, no gate), each {cands, cats, scores, poses}. ``known``
    {cad_id: AlignmentResult} holds the instance's candidates already aligned and gets the new ones."""
    lib = index_without(index, Path(o.mesh_file).stem)
    out = {}
    for gate in ("category", "none"):
        gated = gate == "category"
        # a category whose only CAD is the true one has no candidate left: the instance is wrong
        hits = ([] if gated and o.category not in lib.categories else
                retrieve(frame.rgb, mask, lib, featurizer=feat, category=o.category if gated else None, top=kmax))
        todo = [h for h in hits if h.cad_id not in known]
        if todo:
            res, _ = aligner.align_candidates(obs, [ds.load_mesh(Path(h.mesh_path).relative_to(root).as_posix())
                                                    for h in todo])
            known.update({h.cad_id: r for h, r in zip(todo, res)})
        out[gate] = {"cands": [h.cad_id for h in hits], "cats": [h.category for h in hits],
                     "scores": [candidate_score(known[h.cad_id]) for h in hits],
                     "poses": [known[h.cad_id].T_cam_from_cad if known[h.cad_id].ok else None for h in hits]}
    return out


def _choose(scores: list, k: int) -> int:
    """The chosen candidate among the first k: the best verified score (ties: the better rank)."""
    sc = scores[:k]
    return int(np.argmax(sc)) if sc and np.isfinite(max(sc)) else 0


def excluded_summary(rows: list[dict], ks: list[int], accuracy, *, in_library: dict, gt_cad: float) -> dict:
    """The ``true_cad_excluded`` block of a split (module doc)."""
    out: dict = {}
    for k in ks:
        e = {}
        for gate, key in (("category", "inst_acc"), ("none", "inst_acc_no_category")):
            picks = [_choose(r["excluded"][gate]["scores"], k) for r in rows]
            e[key] = accuracy([r["excluded"][gate]["poses"][j] if r["excluded"][gate]["poses"] else None
                               for r, j in zip(rows, picks)])
            if gate == "none":
                e["top1_same_category"] = round(float(np.mean(
                    [bool(r["excluded"][gate]["cats"]) and r["excluded"][gate]["cats"][j] == r["category"]
                     for r, j in zip(rows, picks)])), 4)
        out[str(k)] = e
    top = out[str(max(ks))]
    return {"k": max(ks), "inst_acc": top["inst_acc"], "inst_acc_no_category": top["inst_acc_no_category"],
            "top1_same_category": top["top1_same_category"],
            "inst_acc_true_cad_in_library": in_library[str(max(ks))]["inst_acc"], "inst_acc_true_cad": gt_cad,
            "per_k": out}


def run_split(name: str, root: Path, ks: list[int], frames: int, work: Path, dump: Path | None = None,
              exclude: bool = False) -> dict:
    root = root.resolve()
    ds = FrameDataset(root)
    cats: dict[str, str] = {}
    for i in range(len(ds)):
        for o in ds[i].objects:
            cats[o.mesh_file] = o.category
    sources = [CadSource(cad_id=Path(m).stem, path=str(root / m), category=c) for m, c in sorted(cats.items())]
    base = load_featurizer(None)
    feat = retrieval_featurizer(base, "auto")
    t0 = time.perf_counter()
    index = build_index(sources, feat, out=work / f"{name}.idx", progress=True)
    build_s = time.perf_counter() - t0
    aligner = Aligner(model=base, pool_cache=work / "pools")
    serial = Aligner(model=base, pool_cache=aligner.pools)
    serial.overlap_candidates = False
    kmax = max(ks)
    rows = []
    n = min(frames, len(ds))
    for fi in tqdm(range(n), desc=f"{name} frames", unit="frame", file=sys.stderr):
        frame = ds[fi]
        for o in frame.objects:
            mask = frame.masks == o.instance_id
            if not mask.any():
                continue
            obs = Observation(frame.rgb, frame.depth, mask, frame.camera)
            t = time.perf_counter()
            hits = retrieve(frame.rgb, mask, index, featurizer=feat, category=o.category, top=kmax)
            t_ret = (time.perf_counter() - t) * 1e3
            meshes = [ds.load_mesh(Path(h.mesh_path).relative_to(root).as_posix()) for h in hits]
            for m in meshes:  # render pools are offline work (built once per CAD): not timed
                aligner.pool_for(m)
            # the baseline: one candidate after the other (the same results); which runs first
            # alternates from one instance to the next
            walls = {}
            for which in (("overlap", "serial") if len(rows) % 2 == 0 else ("serial", "overlap")):
                t = time.perf_counter()
                got = (aligner if which == "overlap" else serial).align_candidates(obs, meshes)
                walls[which] = (time.perf_counter() - t) * 1e3
                if which == "overlap":
                    results = got[0]
            wall, wall_serial = walls["overlap"], walls["serial"]
            gt_res = aligner.align(obs, ds.load_mesh(o.mesh_file))
            excluded = None
            if exclude:
                excluded = excluded_candidates(frame, mask, obs, o, index=index, feat=feat, aligner=aligner, ds=ds,
                                               root=root, kmax=kmax,
                                               known={h.cad_id: r for h, r in zip(hits, results)})
            rows.append({"terms": [verify_terms(r) for r in results],
                         "ret_scores": [h.score for h in hits], "fit": [r.fit_score for r in results],
                         "gt": o.T_cam_from_cad, "sym": o.symmetry, "cad": Path(o.mesh_file).stem,
                         "cands": [h.cad_id for h in hits], "scores": [candidate_score(r) for r in results],
                         "poses": [r.T_cam_from_cad if r.ok else None for r in results],
                         "gt_pose": gt_res.T_cam_from_cad if gt_res.ok else None,
                         "t_ret": t_ret, "wall": wall,
                         "wall_serial": wall_serial,
                         **({"excluded": excluded, "category": o.category} if exclude else {})})
    acc = AccuracyConfig()

    def accuracy(poses):
        err = pose_errors(poses, [r["gt"] for r in rows], [r["sym"] for r in rows], acc)
        return round(100.0 * float(np.mean(err.correct(acc))), 2)

    out = {"verified": {}}
    for k in ks:
        chosen, poses = [], []
        for r in rows:
            sc = r["scores"][:k]
            j = int(np.argmax(sc)) if sc and np.isfinite(max(sc)) else 0
            chosen.append(bool(r["cands"]) and r["cands"][j] == r["cad"])
            poses.append(r["poses"][j] if r["poses"] else None)
        entry = {"top1_same_category": round(float(np.mean(chosen)), 4), "inst_acc": accuracy(poses),
                 "median_ms": None,
                 # the true CAD among the K candidates: what a perfect choice among them would reach
                 "true_cad_in_top_k": round(float(np.mean([r["cad"] in r["cands"][:k] for r in rows])), 4)}
        if k == kmax:  # wall times of the calls, measured at the largest K only (module doc)
            walls = [r["t_ret"] + r["wall"] for r in rows]
            serials = [r["t_ret"] + r["wall_serial"] for r in rows]
            entry.update(median_ms=round(statistics.median(walls), 1),
                         median_ms_serial=round(statistics.median(serials), 1),
                         ratio_to_serial=round(statistics.median(walls) / statistics.median(serials), 3))
        out["verified"][str(k)] = entry
        if k == 1:
            out["image_only"] = {"top1_same_category": entry["top1_same_category"], "inst_acc": entry["inst_acc"]}
    out["gt_cad"] = {"inst_acc": accuracy([r["gt_pose"] for r in rows])}
    if exclude:
        out["exclude_true_cad"] = True
        out["true_cad_excluded"] = excluded_summary(rows, ks, accuracy, in_library=out["verified"],
                                                    gt_cad=out["gt_cad"]["inst_acc"])
    if dump is not None:
        gt_ok = pose_errors([r["gt_pose"] for r in rows], [r["gt"] for r in rows], [r["sym"] for r in rows],
                            acc).correct(acc)
        for r, ok in zip(rows, gt_ok):
            r["gt_correct"] = bool(ok)
        dump_rows(rows, dump)
    out.update({"n_instances": len(rows), "frames": n, "n_cads": index.n_cads, "index_build_s": round(build_s, 1),
                "data": root.name, "chance_top1": round(float(np.mean(
                    [1.0 / max(1, sum(1 for c in cats.values() if c == cats[m])) for m in cats])), 4)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", action="append", required=True, metavar="NAME=DIR", help="a named dataset folder")
    ap.add_argument("--ks", default="1,2,3,5", help="candidate counts K (1 = image-only)")
    ap.add_argument("--frames", type=int, default=40, help="frames per split (default 40)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "retrieval_verified.json"))
    ap.add_argument("--dump", default=None, metavar="DIR", help="also write DIR/<split>.jsonl: every candidate's "
                    "scores and correctness")
    ap.add_argument("--exclude-true-cad", action="store_true", help="also retrieve and verify from the library "
                    "without each instance's own CAD (module doc)")
    args = ap.parse_args()
    ks = sorted({int(k) for k in args.ks.split(",")} | {1})
    path = Path(args.out)
    result = json.loads(path.read_text()) if path.is_file() else {}
    with tempfile.TemporaryDirectory(prefix="bench_rv_") as tmp:
        for spec in args.split:
            name, _, d = spec.partition("=")
            dump = None
            if args.dump:
                Path(args.dump).mkdir(parents=True, exist_ok=True)
                dump = Path(args.dump) / f"{name}.jsonl"
            res = run_split(name, Path(d), ks, args.frames, Path(tmp), dump, exclude=args.exclude_true_cad)
            res["command"] = (f"python bench/bench_retrieval_verified.py --split {name}=../datasets/{Path(d).name} "
                              f"--ks {args.ks} --frames {args.frames}"
                              + (" --exclude-true-cad" if args.exclude_true_cad else ""))
            result[name] = res
            print(f"\n{name}: {res['n_instances']} instances, {res['n_cads']} CADs (chance top-1 among the "
                  f"category {res['chance_top1']:.3f}); true CAD: inst_acc {res['gt_cad']['inst_acc']:.1f} %")
            print(f"{'K':>3} {'top1 same cat':>14} {'true CAD in K':>14} {'inst_acc %':>11} {'x image-only':>13} "
                  f"{'median ms':>10} {'serial ms':>10} {'x serial':>9}")
            base = res["image_only"]["top1_same_category"]
            for k, e in res["verified"].items():
                ratio = e["top1_same_category"] / base if base else float("nan")
                ms = "" if e["median_ms"] is None else f"{e['median_ms']:>10.0f} {e['median_ms_serial']:>10.0f} " \
                    f"{e['ratio_to_serial']:>9.2f}"
                print(f"{k:>3} {e['top1_same_category']:>14.3f} {e['true_cad_in_top_k']:>14.3f} {e['inst_acc']:>11.1f} "
                      f"{ratio:>13.2f} {ms}")
            if args.exclude_true_cad:
                x = res["true_cad_excluded"]
                print(f"true CAD left out of the library: {'K':>3} {'inst_acc %':>11} {'no category %':>14} "
                      f"{'chosen CAD same category (no gate)':>35}")
                for k, e in x["per_k"].items():
                    print(f"{'':33} {k:>3} {e['inst_acc']:>11.1f} {e['inst_acc_no_category']:>14.1f} "
                          f"{e['top1_same_category']:>35.3f}")
            path.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
