"""Start-up of a one-shot ``sufleca align``: a fresh process on one instance, run several times.

The instance is the demo scene's first object (its image, 16-bit depth, mask, intrinsics and CAD
written as files), aligned with the shipped model as a user runs it: ``.venv/bin/sufleca align ...``
in a new process each time. Its render pool is built by one untimed run first (a pool is built once
per CAD and cached), and the numba kernels are expected in their cache (``python -m
sufleca.warmup``, which ``scripts/setup.sh`` runs); the run says how many kernels a fresh process
compiled (0 after set-up).

Printed and written to ``bench/results/startup.json``:

- wall and CPU (user + system) seconds per process: median, min, max over ``--runs``;
- baselines in the same run: the same command with Python's garbage collector left running and
  the heap not frozen at exit (how it ran before; the ratio is printed); fresh processes that only start Python, only ``import torch``, and
  import every third-party package the command cannot do without (torch, numba, scipy.ndimage,
  PIL; trimesh and scipy.spatial are no longer loaded for a .ply/.obj CAD in render mode): the
  floor the command stands on;
- where the time goes in one more fresh process (the script re-run as a child that runs the
  command's ``main`` with timers around its steps): the feature model, the CAD, the alignment (and
  its stage times from result.json), numba's loading of cached kernels (its one-time set-up
  included; inside the alignment, not counted twice), the outputs, each with the imports it
  triggers; the imports outside these steps; the rest;
- the import-time breakdown of ``python -X importtime`` (self time summed per top-level package,
  so nothing counts twice; this run is slower than the others because of the measuring).

With ``--demo``: the first ``sufleca demo`` after set-up, with an empty numba cache folder
(``NUMBA_CACHE_DIR``) filled by ``python -m sufleca.warmup``, against the same with no warm-up (the
baseline: a fresh install before this set-up step); the demo's own stage times (scene, render
pools, warm-up alignment).

Run: ``.venv/bin/python bench/bench_startup.py [--runs 7] [--demo]`` -> bench/results/startup.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGET_S = 3.0  # issue #28: median wall of a fresh `sufleca align` on 2 cores
FLOOR_IMPORTS = "import torch, numba, scipy.ndimage, PIL.Image"
SUFLECA = [sys.executable, "-m", "sufleca"]
# The baseline in the same run: the command as it ran before the collector was paused for one-shot
# commands and the heap frozen before exit (the same main(), the collector running throughout).
COLLECTOR_ON = [sys.executable, "-c", ("import sys, sufleca.cli as c; c.ONE_SHOT_COMMANDS = frozenset(); "
                                       "sys.exit(c.main(sys.argv[1:]))")]


# --------------------------------------------------------------------------------------------
# The child: one `sufleca align` in this process, with timers around its steps
# --------------------------------------------------------------------------------------------
class _Timers:
    """Per wrapped step its wall seconds (the imports it triggers included, the steps inside it not),
    and the outermost imports outside every step."""

    def __init__(self) -> None:
        self.depth = 0  # nested module executions
        self.stack: list[float] = []  # per running step: the seconds of the steps inside it so far
        self.imports = 0.0
        self.steps: dict[str, float] = {}

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            self.stack.append(0.0)
            try:
                return fn(*args, **kwargs)
            finally:
                took = time.perf_counter() - t0
                inner = self.stack.pop()
                self.steps[name] = self.steps.get(name, 0.0) + took - inner
                if self.stack:
                    self.stack[-1] += took
        return timed


def _install_hooks(timers: _Timers) -> None:
    """Time every module's execution (only the outermost counts) and, once the modules that hold
    them have run, wrap the command's steps."""
    import importlib.abc

    patches = {  # module -> (step name, attribute path)
        "sufleca.models.registry": [("feature model", "load_featurizer")],
        "sufleca.render.mesh": [("CAD mesh", "load_mesh")],
        "sufleca.pipeline": [("alignment", "Aligner.align")],
        "sufleca.outputs": [("outputs", "write_alignment_outputs")],
        "numba.core.caching": [("numba: cached kernels loaded (its set-up included)", "Cache.load_overload")],
    }

    def patch(module) -> None:
        for step, path in patches.get(module.__name__, ()):
            owner_path, _, attr = path.rpartition(".")
            owner = getattr(module, owner_path) if owner_path else module
            if not hasattr(owner, attr):
                raise SystemExit(f"bench_startup: {module.__name__} has no {path} (the step list is out of date)")
            setattr(owner, attr, timers.wrap(step, getattr(owner, attr)))

    class Loader(importlib.abc.Loader):
        def __init__(self, inner) -> None:
            self.inner = inner

        def __getattr__(self, name: str):  # get_resource_reader, get_source, ...: the real loader's
            return getattr(self.inner, name)

        def create_module(self, spec):
            return self.inner.create_module(spec)

        def exec_module(self, module) -> None:
            t0 = time.perf_counter()
            timers.depth += 1
            try:
                self.inner.exec_module(module)
            finally:
                timers.depth -= 1
                if timers.depth == 0 and not timers.stack:
                    timers.imports += time.perf_counter() - t0
            patch(module)

    class Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(name, path, target)
                if spec is not None:
                    if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                        spec.loader = Loader(spec.loader)
                    return spec
            return None

    sys.meta_path.insert(0, Finder())


def child(out_json: str, argv: list[str]) -> int:
    t0 = time.perf_counter()
    timers = _Timers()
    _install_hooks(timers)
    from sufleca.cli import main

    rc = main(argv, exiting=True)  # as the console script runs it
    total = time.perf_counter() - t0
    from sufleca.warmup import kernel_report, kernels

    report = kernel_report(kernels())
    steps = {"imports (outside the steps below)": timers.imports, **timers.steps}
    steps["other (parsing, reading inputs, ...)"] = total - sum(steps.values())
    Path(out_json).write_text(json.dumps({"rc": rc, "main_s": total, "steps_s": steps,
                                          "numba_compiled": list(report.compiled),
                                          "numba_loaded": list(report.loaded)}))
    return 0


# --------------------------------------------------------------------------------------------
# The parent
# --------------------------------------------------------------------------------------------
def write_inputs(d: Path) -> list[str]:
    """The demo scene's first object as files; returns the ``sufleca align`` arguments for it."""
    import numpy as np
    from PIL import Image

    from sufleca.demo import make_demo_frame
    from sufleca.render.mesh import save_mesh

    frame, meshes = make_demo_frame()
    obj = next(o for o in frame.objects if np.any(frame.masks == o.instance_id))
    Image.fromarray(frame.rgb).save(d / "rgb.png")
    Image.fromarray(np.round(frame.depth * 1000).astype(np.uint16)).save(d / "depth.png")
    Image.fromarray(((frame.masks == obj.instance_id) * 255).astype(np.uint8)).save(d / "mask.png")
    c = frame.camera
    (d / "K.json").write_text(json.dumps({"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy}))
    save_mesh(meshes[obj.instance_id], d / f"{obj.category}.ply")
    return ["align", "--image", str(d / "rgb.png"), "--depth", str(d / "depth.png"), "--mask", str(d / "mask.png"),
            "--intrinsics", str(d / "K.json"), "--cad", str(d / f"{obj.category}.ply"),
            "--pool-cache", str(d / "pools"), "--out", str(d / "out")]


def timed_run(cmd: list[str], env: dict[str, str] | None = None) -> tuple[float, float, subprocess.CompletedProcess]:
    """(wall s, CPU s of the child, the finished process); exits on a failed command."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, check=False)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"bench_startup: {' '.join(cmd[:4])} ... failed (exit {proc.returncode}): "
                         f"{proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ''}")
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), proc


def spread(values: list[float]) -> dict[str, float | list[float]]:
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "all": values}


def repeat(cmds: dict[str, list[str]], runs: int) -> dict[str, dict]:
    """Each command ``runs`` times, in rounds of one run each (a change of the machine's load
    then touches every command alike)."""
    walls: dict[str, list[float]] = {k: [] for k in cmds}
    cpus: dict[str, list[float]] = {k: [] for k in cmds}
    for _ in range(runs):
        for key, cmd in cmds.items():
            wall, cpu, _ = timed_run(cmd)
            walls[key].append(wall)
            cpus[key].append(cpu)
    return {k: {"wall_s": spread(walls[k]), "cpu_s": spread(cpus[k])} for k in cmds}


def import_breakdown(stderr: str, top: int) -> tuple[float, list[tuple[str, float]]]:
    """(total self ms, the ``top`` packages by self ms) of a ``-X importtime`` log; sufleca's own
    modules by subpackage."""
    per: Counter[str] = Counter()
    for m in re.finditer(r"^import time:\s+(\d+) \|\s+\d+ \|\s*(\S+)$", stderr, re.MULTILINE):
        parts = m.group(2).split(".")
        per[".".join(parts[:2]) if parts[0] == "sufleca" else parts[0]] += int(m.group(1)) / 1000.0
    return sum(per.values()), per.most_common(top)


def demo_first_run(tmp: Path, warm: bool) -> dict:
    """A first `sufleca demo` with an empty numba cache folder, after `python -m sufleca.warmup` or not."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp / ("numba_warm" if warm else "numba_cold")),
               OMP_WAIT_POLICY="PASSIVE")
    out: dict = {}
    if warm:
        wall, _, proc = timed_run([sys.executable, "-m", "sufleca.warmup"], env)
        out["warmup_module_s"] = wall
        out["warmup_line"] = proc.stdout.strip().splitlines()[-1]
    wall, _, _ = timed_run(SUFLECA + ["demo", "--out", str(tmp / ("demo_warm" if warm else "demo_cold"))], env)
    payload = json.loads((tmp / ("demo_warm" if warm else "demo_cold") / "result.json").read_text())
    out.update({"demo_wall_s": wall, "scene_s": payload["scene_s"], "pool_s": payload["pool_s"],
                "warmup_alignment_s": payload["warmup_s"],
                "per_object_ms": [o["result"]["timings_ms"]["total"] for o in payload["objects"]]})
    return out


def print_table(res: dict) -> None:
    a, f = res["align"], res["floor"]
    print(f"fresh `sufleca align`, one instance ({res['instance']}), {res['runs']} runs, "
          f"{res['cpus']} CPUs, load average {res['load_avg_before']:.2f} before")
    print(f"{'process':<44}{'median s':>10}{'min s':>8}{'max s':>8}{'CPU s':>8}")
    rows = [("sufleca align", a), ("baseline: align, collector running", res["align_collector_running"]), ("baseline: python -c pass", f["python"]),
            ("baseline: import torch", f["import torch"]), (f"baseline: {FLOOR_IMPORTS[7:]}", f["needed imports"])]
    for name, r in rows:
        w = r["wall_s"]
        print(f"{name[:43]:<44}{w['median']:>10.2f}{w['min']:>8.2f}{w['max']:>8.2f}{r['cpu_s']['median']:>8.2f}")
    print(f"ratio to the collector-running baseline: {res['ratio_to_collector_running']:.2f}")
    print(f"target: median <= {TARGET_S:.1f} s -> {'met' if a['wall_s']['median'] <= TARGET_S else 'NOT met'}; "
          f"first run (builds the render pool) {res['first_run_s']:.2f} s")
    p = res["phases"]
    print(f"\nwhere the time goes (one more fresh process, main() {p['main_s']:.2f} s; numba kernels compiled "
          f"{len(p['numba_compiled'])}, loaded from the cache {len(p['numba_loaded'])}):")
    for k, v in sorted(p["steps_s"].items(), key=lambda kv: -kv[1]):
        print(f"  {k:<54}{1000 * v:>8.0f} ms")
    stages = res["align_stages_ms"]
    print("  alignment stages (result.json): " + ", ".join(f"{k} {v:.0f}" for k, v in stages.items()) + " ms")
    print(f"\nimport self time by package (python -X importtime, total {res['importtime_total_ms']:.0f} ms):")
    for name, ms in res["importtime_top"]:
        print(f"  {name:<54}{ms:>8.0f} ms")
    if "demo" in res:
        for key, label in (("cold", "first demo, no warm-up (baseline)"), ("warm", "first demo after warm-up")):
            d = res["demo"][key]
            print(f"{label:<36} demo {d['demo_wall_s']:.1f} s: scene {d['scene_s']:.1f} s, render pools "
                  f"{d['pool_s']:.1f} s, warm-up alignment {d['warmup_alignment_s']:.1f} s, slowest object "
                  f"{max(d['per_object_ms']):.0f} ms")
        print(f"  set-up's warm-up: {res['demo']['warm']['warmup_module_s']:.1f} s ({res['demo']['warm']['warmup_line']})")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7, help="fresh processes per measurement (default 7)")
    parser.add_argument("--demo", action="store_true", help="also time a first demo with and without the warm-up")
    parser.add_argument("--child", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        return child(args.child[0], args.child[1:])
    out_path = ROOT / "bench" / "results" / "startup.json"
    with tempfile.TemporaryDirectory(prefix="bench_startup_") as tmp_name:
        tmp = Path(tmp_name)
        argv = write_inputs(tmp)
        first, _, _ = timed_run(SUFLECA + argv)  # builds the render pool (cached for the timed runs)
        load0 = os.getloadavg()[0]
        res: dict = {"runs": args.runs, "cpus": os.cpu_count(), "load_avg_before": load0, "target_s": TARGET_S,
                     "instance": Path(argv[argv.index("--cad") + 1]).stem, "first_run_s": first}
        timed = repeat({"align": SUFLECA + argv, "align, collector running": COLLECTOR_ON + argv, "python": [sys.executable, "-c", "pass"],
                        "import torch": [sys.executable, "-c", "import torch"],
                        "needed imports": [sys.executable, "-c", FLOOR_IMPORTS]}, args.runs)
        res["align"] = timed.pop("align")
        res["align_collector_running"] = timed.pop("align, collector running")
        res["ratio_to_collector_running"] = (res["align"]["wall_s"]["median"]
                                             / res["align_collector_running"]["wall_s"]["median"])
        res["floor"] = timed
        res["align_stages_ms"] = json.loads((tmp / "out" / "result.json").read_text())["timings_ms"]
        phases_json = tmp / "phases.json"
        timed_run([sys.executable, __file__, "--child", str(phases_json), *argv])
        res["phases"] = json.loads(phases_json.read_text())
        _, _, proc = timed_run([sys.executable, "-X", "importtime", "-m", "sufleca", *argv])
        total, top = import_breakdown(proc.stderr, 15)
        res["importtime_total_ms"], res["importtime_top"] = total, top
        if args.demo:
            res["demo"] = {"cold": demo_first_run(tmp, warm=False), "warm": demo_first_run(tmp, warm=True)}
        res["load_avg_after"] = os.getloadavg()[0]
    print_table(res)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(res, indent=2))
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
