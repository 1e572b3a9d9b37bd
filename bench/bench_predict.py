"""Throughput of ``sufleca predict`` on a synthetic ScanNet25k-layout export: 1 worker vs 2 workers.

    sufleca data make --split test --n 42 --seed 0 --degrade mono --layout scannet25k --out ../datasets/s25k_test
    .venv/bin/python bench/bench_predict.py --data ../datasets/s25k_test

The baseline is one worker, run in the same process first (render pools built once into a shared
cache before either timed run, as a dataset run builds them once per CAD). Then a rerun of the
finished one-worker output checks that no pool is rebuilt. Prints a table, writes
bench/results/predict.json. Ray is not measured (``--ray`` is not built yet).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

from sufleca.data.scannet25k import ScanNet25k
from sufleca.predict import predict

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a ScanNet25k-layout dataset (data make --layout scannet25k)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "predict.json"))
    args = ap.parse_args()
    data = ScanNet25k(args.data)
    n_det = sum(len(f.detections) for f in data.frames)
    work = Path(tempfile.mkdtemp(prefix="bench_predict_"))
    pools = work / "pools"
    t0 = time.perf_counter()
    predict(args.data, work / "warm.csv", limit=1, pool_cache=pools, progress=False)  # model load, numba
    startup = time.perf_counter() - t0
    # build every CAD's pool once (offline work of a dataset run), untimed
    predict(args.data, work / "pools.csv", pool_cache=pools, progress=False)
    rows = {}
    for workers in (1, 2):
        t = time.perf_counter()
        predict(args.data, work / f"w{workers}.csv", workers=workers, pool_cache=pools, progress=False)
        dt = time.perf_counter() - t
        rows[f"workers_{workers}"] = {"seconds": dt, "instances_per_s": n_det / dt}
    n_pools = len(list(pools.glob("*.npz")))
    predict(args.data, work / "w1.csv", pool_cache=pools, progress=False)  # a rerun: nothing to do
    rebuilt = len(list(pools.glob("*.npz"))) - n_pools
    same = (work / "w1.csv").read_text() == (work / "w2.csv").read_text()
    ratio = rows["workers_2"]["instances_per_s"] / rows["workers_1"]["instances_per_s"]
    result = {
        "instances_per_s": {k: round(v["instances_per_s"], 3) for k, v in rows.items()},
        "speedup_workers_2": round(ratio, 3), "startup_s": round(startup, 2),
        "per_instance_ms_median_1_worker": round(1e3 / rows["workers_1"]["instances_per_s"], 1),
        "peak_mb_main_process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "pools_built_on_rerun": rebuilt, "identical_rows_1_vs_2_workers": same,
        "frames": len(data.frames), "detections": n_det, "data": data.root.name,
        "machine": f"{platform.machine()}, {platform.processor() or ''}".strip(", "),
        "command": "python bench/bench_predict.py --data ../datasets/s25k_test",
    }
    print(f"{'run':12} {'seconds':>9} {'inst/s':>8} {'x':>6}")
    for k, v in rows.items():
        print(f"{k:12} {v['seconds']:>9.1f} {v['instances_per_s']:>8.2f} "
              f"{v['instances_per_s'] / rows['workers_1']['instances_per_s']:>6.2f}")
    print(f"start-up {startup:.1f} s (first frame, model load included); pools rebuilt on rerun {rebuilt}; "
          f"rows identical 1 vs 2 workers: {same}")
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
