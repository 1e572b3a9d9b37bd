"""The dataset maker (``sufleca data make``): synthetic scenes rendered into a ``FrameDataset`` folder.

``make_dataset(out, split, n, ...)`` draws ``ceil(n / n_views)`` scenes of the split
(``synthetic.make_scene``), renders each scene's frames (``synthetic.render_frame``; a frame with
too few annotated pixels is re-drawn from another camera, a scene that cannot give its frames is
re-drawn) and writes frames, meshes and ``dataset.json`` (format in :mod:`sufleca.data.dataset`).
One task per scene, run in this process or in spawned workers (``sufleca.parallel``, in scene
order); every draw derives from ``(seed, split, scene, attempt, ...)``, so the files do not depend
on ``workers``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError
from ..render.mesh import Mesh, save_mesh
from ..render.renderer import Renderer
from . import degrade as dg
from .dataset import CATEGORIES, Frame, write_frame, write_info
from .noc import keep_frame
from .synthetic import (
    SPLITS,
    Scene,
    SceneConfig,
    assign_inexact_cads,
    load_real_assets,
    make_counterpart,
    make_scene,
    mesh_relpath,
    render_frame,
    rng_from,
    sample_view,
)

GENERATOR_VERSION = "1"


@dataclasses.dataclass(frozen=True)
class SceneJob:
    """One task of a dataset: scene ``scene_index`` and how many frames it gives."""

    scene_index: int
    n_frames: int


@dataclasses.dataclass(frozen=True)
class MakeSpec:
    """What every worker of a dataset needs: the folder, the split, the seed, the degradations,
    the scene config, the counterpart probability and the real assets' folder (or None)."""

    out: str
    split: str
    seed: int
    degrade: dg.DegradeConfig
    scene_config: SceneConfig
    counterpart_probability: float
    assets_dir: str | None


class FrameMaker:
    """Renders the frames of one scene index and writes them (and their meshes) under ``out``:
    one worker's state (``parallel.run_tasks``)."""

    MAX_SCENE_ATTEMPTS = 20
    MAX_VIEW_RETRIES = 5

    def __init__(self, spec: MakeSpec) -> None:
        self.out = Path(spec.out)
        self.split = spec.split
        self.split_index = tuple(SPLITS).index(spec.split)
        self.seed = int(spec.seed)
        self.degrade = spec.degrade
        self.cfg = spec.scene_config
        self.counterpart_probability = float(spec.counterpart_probability)
        self.assets = load_real_assets(spec.assets_dir) if spec.split == "real-assets" else None
        W, H = self.cfg.image_size
        self.renderer = Renderer(W, H)
        f = self.cfg.visibility_downscale
        self.vis_renderer = Renderer(max(W // f, 1), max(H // f, 1)) if f > 1 else None
        self._saved: set[str] = set()

    def _save(self, relpath: str, mesh: Mesh) -> None:
        if relpath in self._saved:
            return
        path = self.out / relpath
        if not path.exists():
            save_mesh(mesh, path)
        self._saved.add(relpath)

    def __call__(self, job: SceneJob) -> list[dict[str, Any]]:
        """Make, render and write scene ``job.scene_index``; one summary per frame written."""
        j = job.scene_index
        scene_id = f"{self.split}-{j:06d}"
        for attempt in range(self.MAX_SCENE_ATTEMPTS):
            key = [self.seed, self.split_index, j, attempt]
            try:
                scene = make_scene(np.random.SeedSequence(key + [0]), self.cfg, scene_id=scene_id, assets=self.assets)
            except InputError:
                continue
            scene = assign_inexact_cads(scene, self.degrade.inexact_cad, key + [1])
            frames, counterpart = self._frames(scene, job.n_frames, key)
            if len(frames) == job.n_frames:
                return self._write(scene, counterpart, frames, scene_id)
        raise InputError(f"scene {j}: no valid scene after {self.MAX_SCENE_ATTEMPTS} attempts "
                         f"(check the SceneConfig constraints)")

    def _frames(self, scene: Scene, n_frames: int, key: list[int]) -> tuple[list[Frame], Scene | None]:
        """Up to ``n_frames`` kept frames of ``scene`` (fewer when a view cannot be found), and the
        scene's counterpart when one was drawn."""
        view_rng = rng_from(np.random.SeedSequence(key + [2]))
        frames: list[Frame] = []
        counterpart: list[Scene | None] = [None]
        for v in range(n_frames):
            frame = self._one_frame(scene, v, key, view_rng, counterpart)
            if frame is None:
                break
            frames.append(frame)
        return frames, counterpart[0]

    def _one_frame(self, scene: Scene, v: int, key: list[int], view_rng: np.random.Generator,
                   counterpart: list[Scene | None]) -> Frame | None:
        """Frame ``v`` of ``scene``: its own view first, then new views until one is kept (None:
        none within ``MAX_VIEW_RETRIES``, or no view can be drawn)."""
        for retry in range(self.MAX_VIEW_RETRIES + 1):
            if v < len(scene.views) and retry == 0:
                view = scene.views[v]
            else:
                view = sample_view(scene.objects, scene.room_xz, self.cfg, view_rng)
                if view is None:
                    return None
            use_cp = view_rng.uniform() < self.counterpart_probability
            if use_cp and counterpart[0] is None:
                counterpart[0] = make_counterpart(scene, key + [3])
            src = counterpart[0] if use_cp else scene
            bg = src.backgrounds[min(v, len(src.backgrounds) - 1)] if src.backgrounds else None
            cand = render_frame(src, self.renderer, view, degrade=self.degrade, seed=key + [4, v, retry],
                                frame_id=f"{key[2]:06d}-{v:02d}", visibility_renderer=self.vis_renderer,
                                background=bg)
            shows_asset = self.assets is None or any(a.mesh_id.startswith("real-") for a in cand.objects)
            if keep_frame(cand.noc) and shows_asset:
                return cand
        return None

    def _write(self, scene: Scene, counterpart: Scene | None, frames: list[Frame],
               scene_id: str) -> list[dict[str, Any]]:
        """Write the frames and the meshes they name; one summary per frame."""
        summaries = []
        src_objects = {o.instance_id: o for o in scene.objects}
        cp_objects = {o.instance_id: o for o in counterpart.objects} if counterpart else {}
        for frame in frames:
            for a in frame.objects:
                for o in (src_objects.get(a.instance_id), cp_objects.get(a.instance_id)):
                    if o is None:
                        continue
                    if mesh_relpath(o.mesh_id, o.mesh) == a.gt_mesh_file:
                        self._save(a.gt_mesh_file, o.mesh)
                    if o.cad_mesh is not None and mesh_relpath(o.cad_mesh_id, o.cad_mesh) == a.mesh_file:
                        self._save(a.mesh_file, o.cad_mesh)
            write_frame(self.out, frame)
            summaries.append({"frame_id": frame.frame_id, "scene_id": scene_id,
                              "objects": [(a.category, a.mesh_id, a.symmetry, a.inexact_cad) for a in frame.objects],
                              "annotated_fraction": float(np.all(np.isfinite(frame.noc), -1).mean())})
        return summaries


def open_frame_maker(spec: MakeSpec) -> FrameMaker:
    """A worker's ``FrameMaker`` (one OpenMP thread by default in a worker among several)."""
    from ..parallel import in_worker

    if in_worker():
        os.environ.setdefault("OMP_NUM_THREADS", "1")
    return FrameMaker(spec)


def make_scene_frames(maker: FrameMaker, job: SceneJob) -> list[dict[str, Any]]:
    """The ``parallel.run_tasks`` task of a dataset: one scene's frames."""
    return maker(job)


def _check_arguments(split: str, n: int, seed: int, workers: int, counterpart_probability: float) -> None:
    if split not in SPLITS:
        raise InputError(f"split {split!r} not in {tuple(SPLITS)}")
    if int(n) != n or n < 1:
        raise InputError(f"n must be a positive integer, got {n!r}")
    if int(workers) != workers or workers < 1:
        raise InputError(f"workers must be a positive integer, got {workers!r}")
    if int(seed) != seed or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    if not 0 <= counterpart_probability <= 1:
        raise InputError(f"counterpart probability must lie in [0, 1], got {counterpart_probability}")


def _progress(progress: bool | Callable[[int], None], n: int, split: str) -> tuple[Callable[[int], Any], Any]:
    """(tick(k frames done), the bar to close or None)."""
    if progress is True:
        from tqdm import tqdm

        bar = tqdm(total=int(n), desc=f"data make {split}", unit="frame")
        return bar.update, bar
    if callable(progress):
        return progress, None
    return (lambda _k: None), None


def _run_jobs(spec: MakeSpec, jobs: Sequence[SceneJob], workers: int,
              tick: Callable[[int], Any]) -> list[dict[str, Any]]:
    """Every job's frame summaries, in job order (``parallel.run_tasks``, ordered)."""
    from ..parallel import run_tasks

    frames: list[dict[str, Any]] = []
    for _, res, err in run_tasks(make_scene_frames, jobs, init=open_frame_maker, init_args=(spec,),
                                 workers=int(workers), ordered=True):
        if err is not None:
            raise InputError(err)
        frames.extend(res)
        tick(len(res))
    return frames


def _dataset_info(spec: MakeSpec, frames: list[dict[str, Any]], *, degrade: str, inexact_cad: float,
                  n_scenes: int) -> dict[str, Any]:
    """The dataset.json header of the frames made."""
    per_category = {c: 0 for c in CATEGORIES}
    per_symmetry: dict[str, int] = {}
    mesh_ids = set()
    n_inexact = 0
    for f in frames:
        for cat, mid, sym, inexact in f["objects"]:
            per_category[cat] += 1
            per_symmetry[sym] = per_symmetry.get(sym, 0) + 1
            mesh_ids.add(mid)
            n_inexact += int(inexact)
    cfg, out = spec.scene_config, Path(spec.out)
    return {
        "generator_version": GENERATOR_VERSION,
        "split": spec.split,
        "seed": int(spec.seed),
        "degrade": degrade,
        "inexact_cad": float(inexact_cad),
        "counterpart_probability": float(spec.counterpart_probability),
        "degrade_config": spec.degrade.to_dict(),
        "scene_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.to_dict().items()},
        "shape_seed_range": list(SPLITS[spec.split]),
        "image_size": list(cfg.image_size),
        "counts": {"frames": len(frames), "scenes": n_scenes,
                   "objects": int(sum(per_category.values())), "per_category": per_category,
                   "per_symmetry": dict(sorted(per_symmetry.items())), "gt_meshes": len(mesh_ids),
                   "inexact_cad_objects": n_inexact,
                   "mesh_files": len(list((out / "meshes").iterdir()))},
        "frame_ids": [f["frame_id"] for f in frames],
    }


def make_dataset(out: str | os.PathLike, split: str, n: int, *, seed: int = 0, degrade: str = "none",
                 inexact_cad: float = 0.0, workers: int = 1, scene_config: SceneConfig | None = None,
                 counterpart_probability: float = 0.0, assets_dir: str | os.PathLike | None = None,
                 progress: bool | Callable[[int], None] = True) -> dict[str, Any]:
    """Generate ``n`` frames of ``split`` into the empty or new folder ``out`` (format in
    :mod:`sufleca.data.dataset`); returns the dataset.json header.

    split: "train", "val", "test" (disjoint procedural shape seeds, test held out) or "real-assets"
    (held-out seeds plus 1-3 real Poly Haven meshes per scene from ``assets_dir``; every frame shows
    at least one of them). Scenes give
    ``scene_config.n_views`` frames each; a frame with under 2.5% annotated pixels is re-drawn from
    another camera. degrade: "none", "mono" or "full" (``DegradeConfig.preset``); inexact_cad:
    probability of an inexact CAD per instance; counterpart_probability: chance that a frame shows
    the scene's synthetic counterpart instead of the room. Output depends only on the arguments
    (not on ``workers``).
    """
    _check_arguments(split, n, seed, workers, counterpart_probability)
    try:
        deg = dg.DegradeConfig.preset(degrade, inexact_cad)
    except ConfigError as exc:
        raise InputError(str(exc)) from None
    cfg = (scene_config or SceneConfig()).replace(seed_range=SPLITS[split])
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"output folder {str(out)!r} exists and is not empty")
    if split == "real-assets":
        if assets_dir is None:
            raise InputError("the real-assets split needs the folder of the Poly Haven meshes (assets_dir)")
        load_real_assets(assets_dir)  # fail early, in this process
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    (out / "frames").mkdir(exist_ok=True)
    nv = cfg.n_views
    n_scenes = -(-int(n) // nv)
    jobs = [SceneJob(j, min(nv, int(n) - j * nv)) for j in range(n_scenes)]
    spec = MakeSpec(str(out), split, int(seed), deg, cfg, float(counterpart_probability),
                    None if assets_dir is None else str(assets_dir))
    tick, bar = _progress(progress, n, split)
    try:
        frames = _run_jobs(spec, jobs, workers, tick)
    finally:
        if bar is not None:
            bar.close()
    info = _dataset_info(spec, frames, degrade=degrade, inexact_cad=inexact_cad, n_scenes=n_scenes)
    write_info(out, info)
    return info
