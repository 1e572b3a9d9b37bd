"""The demo: a seeded synthetic room of procedural furniture, every object aligned, errors shown.

Nothing is downloaded: the scene comes from the embedded procedural generator
(``data.procedural`` + ``data.synthetic``), the model is the shipped default model. The CADs given
to the aligner are the exact procedural meshes, the depth is the clean rendered depth (or a
monocular-like degraded one with ``degrade="mono"``), and the masks are the true instance masks.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .config import AlignerConfig
from .eval.errors import AccuracyConfig, pose_errors

DEMO_SEED = 2


def make_demo_frame(seed: int = DEMO_SEED, degrade: str = "none"):
    """A rendered synthetic frame and its exact CAD meshes: ``(Frame, {instance_id: Mesh})``.

    The scene is ``data.synthetic.make_scene(seed)`` with at least three objects, seen from its
    first view at 640x480.
    """
    from .data.degrade import DegradeConfig
    from .data.synthetic import SceneConfig, make_scene, render_frame
    from .render.renderer import Renderer

    cfg = SceneConfig(n_objects=(3, 5), n_views=1)
    scene = make_scene(seed, cfg, scene_id=f"demo-{seed}")
    renderer = Renderer(scene.camera.width, scene.camera.height)
    frame = render_frame(scene, renderer, 0, degrade=DegradeConfig.preset(degrade), seed=seed,
                         frame_id=f"demo-{seed}")
    meshes = {o.instance_id: o.mesh for o in scene.objects}
    return frame, meshes


def run_demo(out_dir: str | Path, *, seed: int = DEMO_SEED, model=None, device: str = "cpu",
             config: AlignerConfig | None = None, pool_cache: str | Path | None = None,
             degrade: str = "none", echo=print) -> dict[str, Any]:
    """Build the demo scene, align every object, write result.json / overlay.png / scene.glb.

    Returns the JSON payload (also written to ``out_dir/result.json``).
    """
    from .models.registry import load_featurizer
    from .outputs import prepare_out_dir, write_alignment_outputs
    from .pipeline import Aligner

    out = prepare_out_dir(out_dir)
    t0 = time.perf_counter()
    frame, meshes = make_demo_frame(seed, degrade)
    t_scene = time.perf_counter() - t0
    featurizer = model if model is not None and not isinstance(model, str) else load_featurizer(model, device)
    aligner = Aligner(config, model=featurizer, pool_cache=pool_cache if pool_cache is not None
                      else out / "pools")
    objs = [o for o in frame.objects if np.any(frame.masks == o.instance_id)]
    cads = [meshes[o.instance_id] for o in objs]
    # Build (or load) the render pools first so that the per-object times are alignment times.
    t1 = time.perf_counter()
    for mesh in cads:
        aligner.pool_for(mesh)
    t_pools = time.perf_counter() - t1
    # One untimed alignment first: on a fresh install it compiles the numba kernels (tens of
    # seconds once; cached afterwards), which is not alignment time.
    t2 = time.perf_counter()
    if objs:
        aligner.align_many(frame.rgb, frame.depth, frame.camera, masks=[frame.masks == objs[0].instance_id],
                           cads=cads[:1])
    t_warm = time.perf_counter() - t2
    results = aligner.align_many(frame.rgb, frame.depth, frame.camera,
                                 masks=[frame.masks == o.instance_id for o in objs], cads=cads)
    acc = AccuracyConfig()
    errs = pose_errors([r.T_cam_from_cad if r.ok else None for r in results],
                       [o.T_cam_from_cad for o in objs], [o.symmetry for o in objs], acc)
    correct = errs.correct(acc)
    rows = []
    for i, (o, r) in enumerate(zip(objs, results)):
        row = {"object": i, "instance_id": o.instance_id, "category": o.category, "symmetry": o.symmetry,
               "mesh_id": o.mesh_id, "correct": bool(correct[i]), **errs.row(i), "result": r.to_dict(),
               "T_cam_from_cad_gt": o.T_cam_from_cad.matrix().tolist()}
        rows.append(row)
    payload = {
        "scene_seed": seed, "degrade": degrade, "frame_id": frame.frame_id,
        "camera": frame.camera.to_dict(), "model": featurizer.weights_hash,
        "thresholds": {"translation_m": acc.max_translation_m, "rotation_deg": acc.max_rotation_deg,
                       "scale_pct": acc.max_scale_pct},
        "n_objects": len(objs), "n_correct": int(correct.sum()),
        "scene_s": t_scene, "pool_s": t_pools, "warmup_s": t_warm, "objects": rows,
    }
    labels = [f"{i}:{o.category}" for i, o in enumerate(objs)]
    write_alignment_outputs(out, frame.rgb, frame.camera, results=results, meshes=cads, labels=labels,
                            payload=payload)
    echo(format_table(rows))
    echo(f"{int(correct.sum())}/{len(objs)} objects correct at 20 cm / 20° / 20%  "
         f"(scene {t_scene:.1f} s, render pools {t_pools:.1f} s, warm-up {t_warm:.1f} s)")
    echo(f"wrote {out / 'result.json'}, {out / 'overlay.png'}, {out / 'image.png'}, {out / 'scene.glb'}")
    return payload


def format_table(rows: list[dict[str, Any]]) -> str:
    """The demo's per-object table as text."""
    def num(x: float | None, fmt: str) -> str:
        return "-" if x is None else format(x, fmt)

    head = f"{'obj':>3}  {'category':<10} {'status':<24} {'t err cm':>8} {'R err °':>8} {'s err %':>8}  " \
           f"{'correct':<7} {'confident':<9} {'ms':>6}"
    lines = [head, "-" * len(head)]
    for r in rows:
        res = r["result"]
        t = r["translation_m"]
        lines.append(f"{r['object']:>3}  {r['category']:<10} {res['status']:<24} "
                     f"{num(None if t is None else 100 * t, '8.1f')} {num(r['rotation_deg'], '8.1f')} "
                     f"{num(r['scale_pct'], '8.1f')}  {'yes' if r['correct'] else 'no':<7} "
                     f"{ {True: 'yes', False: 'no', None: '-'}[res.get('confident')]:<9} "
                     f"{res['timings_ms']['total']:6.0f}")
    return "\n".join(lines)
