"""Per-instance alignment time by stage on the demo scene, default model, warm render pools.

Baselines in the same process: the release's RANSAC settings (7-point samples, no final refit,
unweighted), everything else equal, so the ratio shows what our RANSAC costs or saves; and the
paper's pipeline without our geometric verification (``verify.enabled: false``), so the ratio shows
what the verification costs. The paper's
per-stage times (RTX 5090 + Ryzen 9 9950X) are printed for reference only.

Run: ``.venv/bin/python bench/bench_pipeline.py`` -> bench/results/pipeline.json
"""

from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sufleca.config import AlignerConfig
from sufleca.demo import DEMO_SEED, make_demo_frame
from sufleca.eval.errors import pose_errors
from sufleca.models.registry import load_featurizer
from sufleca.pipeline import Aligner
from sufleca.types import TIMING_KEYS

STAGES = TIMING_KEYS
PAPER_MS = {"featurize": 86.6, "render_select": 43.1, "match+filter": 68.7, "ransac": 332.0, "total": 530.0}
REPEATS = 3


def run_variant(name: str, cfg: AlignerConfig, frame, meshes, model, pool_dir: Path) -> dict:
    aligner = Aligner(cfg, model=model, pool_cache=pool_dir)
    objs = [o for o in frame.objects if np.any(frame.masks == o.instance_id)]
    cads = [meshes[o.instance_id] for o in objs]
    masks = [frame.masks == o.instance_id for o in objs]
    for m in cads:  # warm pools (built once, on disk)
        aligner.pool_for(m)
    aligner.align_many(frame.rgb, frame.depth, frame.camera, masks=masks[:1], cads=cads[:1])  # warm-up (numba, caches)
    per_stage: dict[str, list[float]] = {k: [] for k in STAGES}
    results = []
    for _ in range(REPEATS):
        results = aligner.align_many(frame.rgb, frame.depth, frame.camera, masks=masks, cads=cads)
        for r in results:
            for k in STAGES:
                per_stage[k].append(r.timings_ms.get(k, 0.0))
    errs = pose_errors([r.T_cam_from_cad if r.ok else None for r in results], [o.T_cam_from_cad for o in objs],
                       [o.symmetry for o in objs])
    return {"name": name, "per_instance_ms": {k: float(np.median(v)) for k, v in per_stage.items()},
            "n_instances": len(objs), "n_correct": int(errs.correct().sum())}


def main() -> int:
    out_path = Path(__file__).parent / "results" / "pipeline.json"
    frame, meshes = make_demo_frame(DEMO_SEED)
    model = load_featurizer(None)
    ours_cfg = AlignerConfig()
    release_cfg = AlignerConfig.from_dict({"ransac": {"sample_size": 7, "refit": False, "use_weights": False}})
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        ours = run_variant("ours", ours_cfg, frame, meshes, model, Path(tmp))
        base = run_variant("release_ransac", release_cfg, frame, meshes, model, Path(tmp))
        plain = run_variant("no_verify", AlignerConfig.from_dict({"verify": {"enabled": False}}), frame, meshes,
                            model, Path(tmp))
        wall = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    ratio = {k: (ours["per_instance_ms"][k] / base["per_instance_ms"][k]
                 if base["per_instance_ms"][k] > 0 else None) for k in STAGES}
    print(f"demo scene seed {DEMO_SEED}: {ours['n_instances']} instances x {REPEATS} repeats, median ms per instance")
    print(f"{'stage':<14}{'ours':>10}{'release RANSAC':>16}{'ratio':>8}{'paper (GPU)':>13}")
    for k in STAGES:
        paper = PAPER_MS.get(k, PAPER_MS["match+filter"] if k in ("match", "filter") else None)
        pr = "-" if paper is None else (f"{paper:.1f}" + ("*" if k in ("match", "filter") else ""))
        r = ratio[k]
        print(f"{k:<14}{ours['per_instance_ms'][k]:>10.1f}{base['per_instance_ms'][k]:>16.1f}"
              f"{'-' if r is None else f'{r:.2f}':>8}{pr:>13}")
    print("(* the paper reports match + filter together)")
    t_ours, t_plain = ours["per_instance_ms"]["total"], plain["per_instance_ms"]["total"]
    print(f"without verification: {t_plain:.1f} ms per instance (ours / no_verify {t_ours / t_plain:.2f}x), "
          f"correct {plain['n_correct']}/{plain['n_instances']}")
    print(f"correct: ours {ours['n_correct']}/{ours['n_instances']}, release RANSAC "
          f"{base['n_correct']}/{base['n_instances']}; peak RSS {peak_mb:.0f} MB; wall {wall:.0f} s")
    result = {"per_instance_ms": ours["per_instance_ms"], "peak_mb": peak_mb,
              "baseline_release_ransac_ms": base["per_instance_ms"], "ratio_ours_vs_release_ransac": ratio,
              "n_instances": ours["n_instances"], "repeats": REPEATS, "n_correct": ours["n_correct"],
              "n_correct_release_ransac": base["n_correct"], "baseline_no_verify_ms": plain["per_instance_ms"],
              "ratio_ours_vs_no_verify": t_ours / t_plain, "n_correct_no_verify": plain["n_correct"], "model": model.weights_hash, "scene_seed": DEMO_SEED,
              "paper_ms_rtx5090": PAPER_MS}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(result, indent=2))
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
