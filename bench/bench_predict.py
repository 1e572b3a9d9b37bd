"""Throughput of ``sufleca predict`` on a synthetic ScanNet25k-layout export: 1 worker, 2 workers, local Ray.

    sufleca data make --split test --n 42 --seed 0 --degrade mono --layout scannet25k --out ../datasets/s25k_test
    .venv/bin/python bench/bench_predict.py --data ../datasets/s25k_test

The baseline is one worker, run in the same process first (render pools built once into a shared
cache before any timed run, as a dataset run builds them once per CAD); it plans each next frame in
a second thread while it aligns the current one (``predict(plan_ahead=True)``, the default), and
``workers_1_serial`` is the same worker doing one frame after the other (``plan_ahead=False``, the
release before). Then 2 local worker processes and 2 actors on a local Ray instance (its start
included) do the same frames. Each of several workers runs one torch and one software-GL thread
and does not plan ahead: so also one worker held so (``workers_1_one_thread``, a spawned process,
warmed up), the baseline of ``speedup_vs_one_thread`` (how well the workers scale, apart from the
threads). Start-up is
what a fresh process costs beyond the work itself: the wall time of a fresh ``sufleca predict
--limit 1`` process (imports, model load, OpenGL context, the first calls' JIT and caches) minus the
same one-frame ``predict`` call (its model load included) in this warm process, with the pools built (``startup_s``; the raw wall
time is ``first_frame_fresh_s``) and with none (``startup_cold_s``: the first frame's pools built
too). Peak memory per worker: the one-worker process, and the largest spawned worker. A rerun of
the finished one-worker output checks that no pool is rebuilt. Prints a table, writes
bench/results/predict.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sufleca.data.scannet25k import ScanNet25k
from sufleca.predict import predict

ROOT = Path(__file__).resolve().parent.parent


def startup(data: str, out: Path, pools: Path) -> float:
    """Wall seconds of a fresh ``sufleca predict --limit 1`` process (one frame)."""
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "sufleca", "predict", "--data", data, "--out", str(out), "--limit", "1",
                    "--pool-cache", str(pools), "--no-progress"], check=True, capture_output=True)
    return time.perf_counter() - t


def _one_thread_run(data: str, work: str, pools: str, queue) -> None:
    """In a spawned process: one worker held to one torch and one llvmpipe thread (as each of
    several workers is), warmed up on one frame, then timed over every frame; puts the seconds."""
    from sufleca.parallel import one_thread_per_worker

    one_thread_per_worker()
    predict(data, Path(work) / "one_thread_warmup.csv", pool_cache=pools, progress=False, limit=1)
    t = time.perf_counter()
    predict(data, Path(work) / "one_thread.csv", pool_cache=pools, progress=False, plan_ahead=False)
    queue.put(time.perf_counter() - t)


def one_thread_seconds(data: str, work: Path, pools: Path) -> float:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_one_thread_run, args=(data, str(work), str(pools), queue))
    proc.start()
    seconds = queue.get()
    proc.join()
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="a ScanNet25k-layout dataset (data make --layout scannet25k)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "predict.json"))
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray run")
    args = ap.parse_args()
    data = ScanNet25k(args.data)
    n_det = sum(len(f.detections) for f in data.frames)
    work = Path(tempfile.mkdtemp(prefix="bench_predict_"))
    pools = work / "pools"
    # build every CAD's pool once (offline work of a dataset run), untimed
    predict(args.data, work / "pools.csv", pool_cache=pools, progress=False)
    rows = {}
    runs = [("workers_1", 1, None, True), ("workers_1_serial", 1, None, False), ("workers_2", 2, None, True)] \
        + ([] if args.no_ray else [("ray_local_2", 2, "", True)])
    peak_mb = {"workers_1": None, "workers_2": None}
    for name, workers, ray, ahead in runs:
        t = time.perf_counter()
        predict(args.data, work / f"{name}.csv", workers=workers, ray=ray, pool_cache=pools, progress=False,
                plan_ahead=ahead)
        dt = time.perf_counter() - t
        rows[name] = {"seconds": dt, "instances_per_s": n_det / dt}
        if name == "workers_1":
            peak_mb["workers_1"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        if name == "workers_2":  # the spawned workers have exited: the largest one's peak
            peak_mb["workers_2"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    if not args.no_ray:
        import ray

        ray.shutdown()
    one = one_thread_seconds(args.data, work, pools)
    rows["workers_1_one_thread"] = {"seconds": one, "instances_per_s": n_det / one}
    n_pools = len(list(pools.glob("*.npz")))
    predict(args.data, work / "workers_1.csv", pool_cache=pools, progress=False)  # a rerun: nothing to do
    rebuilt = len(list(pools.glob("*.npz"))) - n_pools
    ref = (work / "workers_1.csv").read_text()
    same = {name: (work / f"{name}.csv").read_text() == ref for name in rows
            if name not in ("workers_1", "workers_1_one_thread")}
    same["workers_1_one_thread"] = (work / "one_thread.csv").read_text() == ref
    t = time.perf_counter()
    predict(args.data, work / "frame0_warm.csv", pool_cache=pools, progress=False, limit=1)
    frame0 = time.perf_counter() - t  # the first frame's work in a warm process
    fresh = startup(args.data, work / "start_warm.csv", pools)
    fresh_cold = startup(args.data, work / "start_cold.csv", work / "empty_pools")
    warm, cold = fresh - frame0, fresh_cold - frame0
    base = rows["workers_1"]["instances_per_s"]
    result = {
        "instances_per_s": {k: round(v["instances_per_s"], 3) for k, v in rows.items()},
        "speedup": {k: round(v["instances_per_s"] / base, 3) for k, v in rows.items() if k != "workers_1"},
        # parallel efficiency: 2 workers against one worker held to one thread, as each of them is
        "speedup_vs_one_thread": {k: round(rows[k]["instances_per_s"] / rows["workers_1_one_thread"]["instances_per_s"],
                                           3) for k in rows if k.endswith("_2")},
        "startup_s": round(warm, 2), "startup_cold_s": round(cold, 2), "first_frame_fresh_s": round(fresh, 2),
        "first_frame_warm_s": round(frame0, 2),
        "per_instance_ms_median": round(1e3 / base, 1),  # one worker's wall time per instance
        "peak_mb_per_worker": {k: None if v is None else round(v, 1) for k, v in peak_mb.items()},
        "pools_built_on_rerun": rebuilt, "identical_rows_to_1_worker": same,
        "frames": len(data.frames), "detections": n_det, "data": data.root.name,
        "machine": f"{platform.machine()}, {platform.processor() or ''}".strip(", "),
        "command": "python bench/bench_predict.py --data ../datasets/s25k_test",
    }
    print(f"{'run':20} {'seconds':>9} {'inst/s':>8} {'x':>6}")
    for k, v in rows.items():
        print(f"{k:20} {v['seconds']:>9.1f} {v['instances_per_s']:>8.2f} {v['instances_per_s'] / base:>6.2f}")
    print(f"start-up {warm:.1f} s with the pools built, {cold:.1f} s without (a fresh process to its first frame, "
          f"{fresh:.1f} s, less that frame's {frame0:.1f} s in a warm process); "
          f"peak MB per worker {result['peak_mb_per_worker']}; pools rebuilt on rerun {rebuilt}; "
          f"rows identical to 1 worker: {same}")
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    shutil.rmtree(work)


if __name__ == "__main__":
    main()
