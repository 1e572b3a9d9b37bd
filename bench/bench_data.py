"""Benchmark of ``sufleca data make``: frames per second at 640x480.

Runs the dataset job in this process (and with two worker processes) with the "full" degradation
(monocular depth + imperfect masks, plus 30% inexact CAD) and, as the baseline, without
degradations. Reports wall-clock frames/s, CPU seconds per frame (this process and its workers'
threads: comparable when the machine is shared), bytes per frame on disk; prints a table and writes
bench/results/data.json.

    .venv/bin/python bench/bench_data.py [--n 12]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from sufleca.data.make import make_dataset


def _cpu_seconds() -> float:
    self_ = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return self_.ru_utime + self_.ru_stime + kids.ru_utime + kids.ru_stime


def run(n: int, degrade: str, inexact: float, workers: int, seed: int) -> dict:
    out = Path(tempfile.mkdtemp(prefix="bench_data_")) / "ds"
    try:
        c0, t0 = _cpu_seconds(), time.perf_counter()
        make_dataset(out, "train", n, seed=seed, degrade=degrade, inexact_cad=inexact, workers=workers, progress=False)
        wall = time.perf_counter() - t0
        cpu = _cpu_seconds() - c0
        size = sum(p.stat().st_size for p in (out / "frames").rglob("*") if p.is_file())
        return {"degrade": degrade, "inexact_cad": inexact, "workers": workers, "frames": n,
                "wall_s": round(wall, 3), "frames_per_s": round(n / wall, 3), "cpu_s_per_frame": round(cpu / n, 3),
                "kbytes_per_frame": round(size / n / 1024, 1)}
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=12, help="frames per run (default 12)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "data.json"))
    args = ap.parse_args()
    run(3, "none", 0.0, 1, 999)  # warm-up: imports, GL context, shader compilation
    load_before = os.getloadavg()[0]
    rows = [run(args.n, "full", 0.3, 1, 1), run(args.n, "none", 0.0, 1, 1),
            run(args.n, "full", 0.3, 2, 1), run(args.n, "none", 0.0, 2, 1)]
    load_after = os.getloadavg()[0]
    print(f"{'degrade':8} {'workers':>7} {'frames/s':>9} {'cpu s/frame':>12} {'kB/frame':>9}")
    for r in rows:
        print(f"{r['degrade']:8} {r['workers']:>7} {r['frames_per_s']:>9.2f} {r['cpu_s_per_frame']:>12.3f} "
              f"{r['kbytes_per_frame']:>9.0f}")
    full1, none1, full2, none2 = rows
    ratio = full1["frames_per_s"] / none1["frames_per_s"]
    print(f"full / none (1 worker): {ratio:.2f}x frames/s; machine load average {load_before:.1f} -> {load_after:.1f} "
          f"on {os.cpu_count()} cores")
    result = {
        "frames_per_s": full1["frames_per_s"],
        "frames_per_s_2_workers": full2["frames_per_s"],
        "baseline_frames_per_s": none1["frames_per_s"],
        "baseline_frames_per_s_2_workers": none2["frames_per_s"],
        "ratio_full_over_none_1_worker": round(ratio, 3),
        "cpu_s_per_frame_full": full1["cpu_s_per_frame"],
        "cpu_s_per_frame_none": none1["cpu_s_per_frame"],
        "image_size": [640, 480],
        "frames_per_run": args.n,
        "load_average": [round(load_before, 2), round(load_after, 2)],
        "cpu_count": os.cpu_count(),
        "runs": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
