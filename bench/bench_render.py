"""Benchmark: render views, build and load render pools.

Measures, on this machine's GL (llvmpipe on CPU-only machines):
- ``view_ms``: median ms per 448x448 view (RGB + depth + CAD-frame point map + instance + normals,
  read back to numpy) of a reference CAD (Poly Haven cabinet; a procedural box set when the
  reference data is absent), over docs/method.md step 0's six views;
- ``view_ms_100k_faces``: the same for a ~100k-face UV sphere;
- ``pool_build_s_per_cad``: ``build_pool`` with the training-free ``RandomProjectionFeaturizer``
  (6 views, FPS, featurisation), median over the reference CADs;
- ``pool_load_ms``: ``load_pool`` of one CAD's pool file, median;
- baseline: exact ray casting of the same views with Open3D's ``RaycastingScene`` (depth and
  CAD-frame points only, no shading), the ratio to ours, and the point-map agreement between the
  two (median distance over pixels both hit). trimesh's own ray casting needs rtree or embreex,
  which are not installed here.

Run: ``.venv/bin/python bench/bench_render.py`` -> prints a table, writes bench/results/render.json.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from sufleca.config import PoolConfig
from sufleca.models.random_features import RandomProjectionFeaturizer
from sufleca.pool import build_pool, load_pool, save_pool
from sufleca.render.mesh import Mesh, load_mesh
from sufleca.render.renderer import Renderer, gl_context
from sufleca.render.views import view_cameras

ROOT = Path(__file__).resolve().parents[1]
# the Poly Haven meshes of the real-assets split ($SUFLECA_ASSETS; docs/formats.md), else the developers' copy
POLYHAVEN = Path(os.environ.get("SUFLECA_ASSETS") or ROOT.parent / "shared" / "data" / "polyhaven-furniture")
REPEATS = 5  # passes over the six views


def reference_meshes() -> list[Mesh]:
    files = sorted(POLYHAVEN.glob("*.gltf")) if POLYHAVEN.is_dir() else []
    if files:
        cab = [f for f in files if "cabinet" in f.name]
        return [load_mesh(f) for f in cab + [f for f in files if f not in cab]]
    print(f"reference data {POLYHAVEN} absent: using a procedural box set instead", file=sys.stderr)
    parts = []
    rng = np.random.default_rng(0)
    for k in range(12):
        b = trimesh.creation.box(rng.uniform(0.05, 0.6, 3))
        b.apply_translation(rng.uniform(-0.4, 0.4, 3))
        parts.append(b)
    m = trimesh.util.concatenate(parts)
    return [Mesh(m.vertices, m.faces, vertex_colors=rng.integers(0, 256, (len(m.vertices), 3), dtype=np.uint8),
                 name="box_set")]


def sphere_100k() -> Mesh:
    s = trimesh.creation.uv_sphere(radius=0.5, count=[160, 160])
    rng = np.random.default_rng(1)
    return Mesh(s.vertices, s.faces, vertex_colors=rng.integers(0, 256, (len(s.vertices), 3), dtype=np.uint8),
                name="uv_sphere")


def time_views(renderer: Renderer, mesh: Mesh) -> tuple[float, list]:
    views = view_cameras(mesh)
    renderer.render(views[0].camera, [(mesh, views[0].T_cam_from_cad)])  # upload + warm-up
    times, outs = [], []
    for _ in range(REPEATS):
        for v in views:
            t = time.perf_counter()
            out = renderer.render(v.camera, [(mesh, v.T_cam_from_cad)], background=(30, 60, 90))
            times.append(time.perf_counter() - t)
            if len(outs) < len(views):
                outs.append(out)
    return 1000 * statistics.median(times), outs


def time_raycast(mesh: Mesh, outs: list) -> tuple[float | None, float | None]:
    """Open3D ray casting of the same views: (median ms per view, median |p_ours - p_rays| in m)."""
    try:
        import open3d as o3d
    except ImportError:
        return None, None
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    views = view_cameras(mesh)
    cam = views[0].camera
    vv, uu = np.mgrid[0:cam.height, 0:cam.width]
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1)
    dirs_cam = pix @ np.linalg.inv(cam.K).T  # z = 1: t_hit is the camera depth
    times, errs = [], []
    for rep in range(REPEATS):
        for v, out in zip(views, outs):
            t = time.perf_counter()
            R, tr = v.T_cam_from_cad.R, v.T_cam_from_cad.t
            origin = -R.T @ tr
            d_cad = dirs_cam @ R  # rows: R^T d
            rays = np.concatenate([np.broadcast_to(origin, d_cad.shape), d_cad], axis=1).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))
            t_hit = hit["t_hit"].numpy()
            ok = np.isfinite(t_hit)
            points = np.full((len(rays), 3), np.nan, np.float32)
            points[ok] = rays[ok, :3] + t_hit[ok, None] * rays[ok, 3:]
            depth = np.where(ok, t_hit, 0).reshape(cam.height, cam.width)
            times.append(time.perf_counter() - t)
            if rep == 0:
                both = ok.reshape(cam.height, cam.width) & out.mask
                errs.append(float(np.median(np.linalg.norm(points.reshape(cam.height, cam.width, 3)[both]
                                                           - out.points_cad[both], axis=1))))
                del depth
    return 1000 * statistics.median(times), float(np.median(errs))


def main() -> int:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    ctx = gl_context()
    renderer = Renderer(448, 448)
    meshes = reference_meshes()
    ref = meshes[0]
    sphere = sphere_100k()
    view_ms, ref_outs = time_views(renderer, ref)
    view_ms_100k, sphere_outs = time_views(renderer, sphere)
    ray_ms, ray_err = time_raycast(ref, ref_outs)
    ray_ms_100k, ray_err_100k = time_raycast(sphere, sphere_outs)

    feat = RandomProjectionFeaturizer()
    cfg = PoolConfig()
    build_pool(ref, feat, cfg, renderer)  # warm-up (torch kernels)
    build_s, load_ms = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for mesh in meshes:
            for _ in range(2):
                t = time.perf_counter()
                pool = build_pool(mesh, feat, cfg, renderer)
                build_s.append(time.perf_counter() - t)
            path = save_pool(pool, Path(tmp) / f"{mesh.name}.npz")
            size_mb = path.stat().st_size / 1e6
            load_pool(path, expected=pool.key)
            for _ in range(20):
                t = time.perf_counter()
                load_pool(path, expected=pool.key)
                load_ms.append(1000 * (time.perf_counter() - t))

    result = {
        "view_ms": round(view_ms, 2),
        "view_ms_100k_faces": round(view_ms_100k, 2),
        "pool_build_s_per_cad": round(statistics.median(build_s), 3),
        "pool_load_ms": round(statistics.median(load_ms), 2),
        "targets": {"view_ms": 50.0, "pool_load_ms": 5.0},
        "reference_mesh": {"name": ref.name, "faces": int(ref.faces.shape[0])},
        "mesh_100k": {"name": sphere.name, "faces": int(sphere.faces.shape[0])},
        "baseline_open3d_raycast_ms": None if ray_ms is None else round(ray_ms, 2),
        "baseline_open3d_raycast_ms_100k_faces": None if ray_ms_100k is None else round(ray_ms_100k, 2),
        "ratio_raycast_over_ours": None if ray_ms is None else round(ray_ms / view_ms, 2),
        "ratio_raycast_over_ours_100k_faces": None if ray_ms_100k is None else round(ray_ms_100k / view_ms_100k, 2),
        "point_map_median_diff_to_raycast_m": ray_err,
        "point_map_median_diff_to_raycast_m_100k_faces": ray_err_100k,
        "pool_cads": [m.name for m in meshes],
        "pool_file_mb": round(size_mb, 2),
        "featurizer": repr(feat),
        "gl_renderer": ctx.info.get("GL_RENDERER"),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
    }
    rows = [
        ("view 448x448, RGB+depth+points", f"{ref.name} ({ref.faces.shape[0]} faces)", f"{view_ms:.1f} ms",
         "-" if ray_ms is None else f"{ray_ms:.1f} ms", "-" if ray_ms is None else f"{ray_ms / view_ms:.1f}x"),
        ("view 448x448, RGB+depth+points", f"{sphere.name} ({sphere.faces.shape[0]} faces)", f"{view_ms_100k:.1f} ms",
         "-" if ray_ms_100k is None else f"{ray_ms_100k:.1f} ms",
         "-" if ray_ms_100k is None else f"{ray_ms_100k / view_ms_100k:.1f}x"),
        ("pool build per CAD (random feats)", f"{len(meshes)} CADs", f"{result['pool_build_s_per_cad']:.3f} s", "-", "-"),
        ("pool load per CAD", f"{size_mb:.2f} MB file", f"{result['pool_load_ms']:.2f} ms", "-", "-"),
    ]
    header = ("measure", "input", "ours", "open3d raycast", "ratio")
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)))
    print(f"point map vs ray casting, median |diff|: {ray_err} m (ref), {ray_err_100k} m (100k); "
          f"GL: {result['gl_renderer']}")
    out = ROOT / "bench" / "results" / "render.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
