"""``sufleca pool build MESH... --out DIR``: precompute render pools (docs/method.md, section 0) for CAD files.

Writes one pool per CAD into DIR, named as ``PoolCache`` names them (``<mesh_hash>-<key>.npz``, so
DIR can serve directly as an ``Aligner``'s pool cache), and ``index.json``: mesh path -> pool
file, key, views and timings (updated, not replaced, when DIR already has one). ``--workers N``
builds in N spawned processes, each with its own GL context and featuriser; ``--ray [ADDRESS]``
sends the same one-task-per-CAD work to N Ray actors (``sufleca.parallel``). The files do not
depend on which ran them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..parallel import add_ray_argument, one_thread_per_worker

INDEX_VERSION = 1

# Per worker process only: the featuriser and renderer built once by ``_init_worker`` (a process
# pool's initializer), so each task does not reload the model or recreate GL resources.
_WORKER: dict[str, Any] = {}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pool", help="build render pools for CAD meshes",
                       description="Render pools: per CAD, descriptors and CAD-frame points of its fixed views.")
    psub = p.add_subparsers(dest="pool_command", metavar="SUBCOMMAND")
    b = psub.add_parser("build", help="build one pool file per CAD into --out, with index.json",
                        description="Build render pools for CAD meshes (.obj .ply .off .stl .glb .gltf).")
    b.add_argument("meshes", nargs="+", metavar="MESH", help="CAD mesh files")
    b.add_argument("--out", required=True, help="output folder for the pool files and index.json")
    b.add_argument("--model", default=None, help="feature model name or path ('random' for the training-free "
                                                 "baseline; default: the shipped model)")
    b.add_argument("--workers", type=int, default=1, help="parallel processes (default 1); with --ray, Ray actors")
    add_ray_argument(b)
    b.add_argument("--up-axis", default="+y", help="the meshes' up axis (default +y)")
    b.add_argument("--device", default="cpu", help="torch device of the feature model (default cpu)")
    b.set_defaults(func=run_build)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _init_worker(model: str | None, device: str, one_thread: bool = True) -> None:
    from ..models.registry import load_featurizer

    if one_thread:  # a worker among several
        one_thread_per_worker()
    _WORKER["featurizer"] = load_featurizer(model, device=device)


def _build_task(item: tuple[str, str, str]) -> dict[str, Any]:
    return _build_one(*item)


def _build_one(mesh_path: str, up_axis: str, out_dir: str) -> dict[str, Any]:
    """Load, build and save one CAD's pool with this process's featuriser; returns its index entry."""
    from ..config import PoolConfig
    from ..pool import build_pool, save_pool
    from ..render.mesh import load_mesh
    from ..render.renderer import Renderer

    cfg = PoolConfig()
    if "renderer" not in _WORKER:
        _WORKER["renderer"] = Renderer(cfg.views.size, cfg.views.size)
    t0 = time.perf_counter()
    mesh = load_mesh(mesh_path, up_axis=up_axis)
    pool = build_pool(mesh, _WORKER["featurizer"], cfg, _WORKER["renderer"])
    path = save_pool(pool, Path(out_dir) / f"{pool.key.file_stem()}.npz")
    return {"pool": path.name, "key": pool.key.to_dict(), "name": mesh.name, "up_axis": up_axis,
            "n_faces": int(mesh.faces.shape[0]), "n_views": pool.n_views,
            "n_select": pool.n_select.tolist(), "n_match": pool.n_match.tolist(),
            "build_s": round(time.perf_counter() - t0, 3)}


def _write_index(out: Path, entries: dict[str, dict[str, Any]]) -> Path:
    from ..io import atomic_write

    path = out / "index.json"
    index: dict[str, Any] = {"version": INDEX_VERSION, "pools": {}}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
            if isinstance(old, dict) and isinstance(old.get("pools"), dict):
                index["pools"].update(old["pools"])
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"index {str(path)!r}: exists but is not valid JSON; move it away") from None
    index["pools"].update(entries)
    with atomic_write(path, "w") as f:
        json.dump(index, f, indent=2, sort_keys=True)
    return path


def run_build(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ..io import check_writable_dir
    from ..models.registry import load_featurizer
    from ..parallel import run_tasks
    from ..render.mesh import UP_AXES

    if args.workers < 1:
        raise InputError(f"--workers must be >= 1, got {args.workers}")
    if args.up_axis not in UP_AXES:
        raise InputError(f"--up-axis {args.up_axis!r} not in {sorted(UP_AXES)}")
    meshes = [str(Path(m).resolve()) for m in args.meshes]
    for m in meshes:
        if not Path(m).is_file():
            raise InputError(f"mesh file {m!r}: not found")
    out = check_writable_dir(args.out, "--out")
    entries: dict[str, dict[str, Any]] = {}
    errors: dict[str, str] = {}
    load_featurizer(args.model, device=args.device)  # fail fast, here, on a bad --model or --device
    local = args.workers == 1 and args.ray is None
    bar = tqdm(total=len(meshes), desc="pool build", unit="cad", file=sys.stderr)
    try:
        for (m, _, _), entry, err in run_tasks(_build_task, [(m, args.up_axis, str(out)) for m in meshes],
                                               _init_worker, (args.model, args.device, not local),
                                               args.workers, args.ray):
            if err is None:
                entries[m] = entry
            else:
                errors[m] = err
            bar.update(1)
    finally:
        _WORKER.clear()
    bar.close()
    index_path = _write_index(out, entries)
    rows = [(Path(m).name, str(e["n_faces"]), str(e["n_views"]), str(min(e["n_match"])), f"{e['build_s']:.2f}",
             e["pool"]) for m, e in ((m, entries[m]) for m in meshes if m in entries)]
    header = ("mesh", "faces", "views", "min match pts", "build s", "pool file")
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    print(f"{len(entries)} pool(s) in {out}; index: {index_path}")
    for m, msg in errors.items():
        print(f"sufleca pool build: error: {msg}", file=sys.stderr)
    return 2 if errors else 0
