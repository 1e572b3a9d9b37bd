"""Training data and contrastive training of a retrieval head (``retrieval.head``).

Data (``make_head_data``): for ``cads_per_category`` procedural CADs per category (shape seeds of
a split's range, ``data.synthetic.SPLITS``; train and validation use disjoint ranges), the index's
template views (``templates.render_templates``, grey, the ``TemplateConfig`` given) and
``queries_per_cad`` query-like renders of the same shape: a random palette or texture, a random
per-axis scale, a random camera, background clutter and occluders (``data.objects``), the mask
degraded like a segmenter's (``data.degrade.degrade_masks``), cut by ``templates.object_crop``.
Both are featurised by the frozen feature model into masked patch descriptors, exactly as the index
and the query path extract them (``index.describe_crops``).

Training (``train_head``): each step draws ``batch_cads`` CADs, one query and
``templates_per_cad`` template views of each, and ``patches_per_set`` random patches of every
query/template (the mean of a random subset estimates the masked mean). The head maps the patches,
each set is mean-pooled and normalised, and the loss is the cross entropy of the query over the
batch's CADs with the logit ``logsumexp_t(q . t / temperature)`` over each CAD's sampled views (a
soft best view, as retrieval keeps each CAD's best view). Validation: top-1/5 of every validation
query among all validation CADs by best pooled view (the coarse search's ranking), evaluated every
``eval_every`` steps; the best head (top-5, then top-1) is kept.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from functools import partial
from typing import Any

import numpy as np
import torch

from ..config import ConfigBase
from ..data.dataset import CATEGORIES
from ..data.degrade import DegradeConfig, degrade_masks
from ..data.objects import ObjectRenderConfig, sample_object_render
from ..data.procedural import make_object
from ..data.synthetic import SPLITS
from ..errors import ConfigError, InputError
from .head import RetrievalHead, RetrievalHeadConfig
from .index import IndexConfig, describe_crops
from .templates import TemplateConfig, object_crop, render_templates


@dataclasses.dataclass(frozen=True)
class HeadTrainConfig(ConfigBase):
    """Data and schedule of ``sufleca index train-head`` (defaults: the shipped head)."""

    cads_per_category: int = 64  # training CADs per category (split "train")
    queries_per_cad: int = 8
    val_cads_per_category: int = 16  # validation CADs per category (split "val")
    val_queries_per_cad: int = 4
    scenes: int = 500  # training room scenes whose objects are queries (``scene_head_data``; 0: none)
    val_scenes: int = 100
    scene_views: int = 3  # camera views per scene
    max_query_patches: int = 512  # as SearchConfig.max_query_patches
    steps: int = 3000
    batch_cads: int = 64
    templates_per_cad: int = 8
    patches_per_set: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    temperature: float = 0.05
    eval_every: int = 250
    seed: int = 0
    head: RetrievalHeadConfig = dataclasses.field(default_factory=RetrievalHeadConfig)
    query_render: ObjectRenderConfig = dataclasses.field(default_factory=ObjectRenderConfig)

    def __post_init__(self) -> None:
        n = type(self).__name__
        for name in ("cads_per_category", "queries_per_cad", "val_cads_per_category", "val_queries_per_cad",
                     "scene_views", "max_query_patches", "steps", "batch_cads", "templates_per_cad",
                     "patches_per_set", "eval_every"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"{n}.{name}={v!r}: must be an integer >= 1")
        if not (isinstance(self.scenes, (int, np.integer)) and isinstance(self.val_scenes, (int, np.integer))
                and self.scenes >= 0 and self.val_scenes >= 0):
            raise ConfigError(f"{n}.scenes={self.scenes!r}, val_scenes={self.val_scenes!r}: must be integers >= 0")
        if self.batch_cads < 2:
            raise ConfigError(f"{n}.batch_cads={self.batch_cads!r}: needs at least 2 CADs per batch")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.temperature > 0 and self.warmup_steps >= 0):
            raise ConfigError(f"{n}: lr > 0, weight_decay >= 0, temperature > 0 and warmup_steps >= 0 are required")


@dataclasses.dataclass
class PatchSets:
    """Variable-size patch descriptor sets stored back to back: ``patches`` (P,D) float16, set ``i``
    is the ``count[i]`` rows after the previous sets' (``start[i]``); ``pos`` (P,2) float16 each
    patch's crop position (``pooling.patch_positions``); ``cad`` (S,) int64 the CAD row of each set."""

    patches: np.ndarray
    pos: np.ndarray
    count: np.ndarray
    cad: np.ndarray

    FIELDS = ("patches", "pos", "count", "cad")

    @functools.cached_property
    def start(self) -> np.ndarray:
        """(S,) int64 first row of each set."""
        return (np.cumsum(self.count) - self.count).astype(np.int64)

    @classmethod
    def from_lists(cls, sets: list[np.ndarray], cads: list[int], dim: int,
                   positions: list[np.ndarray] | None = None) -> PatchSets:
        """``positions`` None: every patch at the crop centre."""
        count = np.array([s.shape[0] for s in sets], dtype=np.int64)
        patches = np.concatenate(sets).astype(np.float16) if sets else np.zeros((0, dim), np.float16)
        pos = np.concatenate(positions).astype(np.float16) if positions else np.zeros((len(patches), 2), np.float16)
        return cls(patches=patches, pos=pos, count=count, cad=np.asarray(cads, dtype=np.int64))

    @classmethod
    def concatenate(cls, sets: list[PatchSets]) -> PatchSets:
        """The sets of ``sets`` one after another (CAD rows unchanged)."""
        return cls(**{k: np.concatenate([getattr(ps, k) for ps in sets]) for k in cls.FIELDS})

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}_{k}": getattr(self, k) for k in self.FIELDS}

    @classmethod
    def from_arrays(cls, arrays: Any, prefix: str) -> PatchSets:
        return cls(**{k: np.asarray(arrays[f"{prefix}_{k}"]) for k in cls.FIELDS})


class _SetCollector:
    """Collects described crops (``describe_crops(..., positions=True)`` triples) per CAD row."""

    def __init__(self) -> None:
        self.desc: list[np.ndarray] = []
        self.pos: list[np.ndarray] = []
        self.cad: list[int] = []

    def add(self, described: tuple[np.ndarray, np.ndarray, np.ndarray], row: int, skip_empty: bool = False) -> None:
        d, _, xy = described
        if skip_empty and not d.shape[0]:
            return
        self.desc.append(d)
        self.pos.append(xy)
        self.cad.append(row)

    def build(self, dim: int) -> PatchSets:
        return PatchSets.from_lists(self.desc, self.cad, dim, self.pos)


@dataclasses.dataclass
class HeadData:
    """Templates and queries of a CAD set: ``cads`` the (category, seed) of each CAD row."""

    cads: list[tuple[str, int]]
    templates: PatchSets
    queries: PatchSets


def head_cads(split: str, per_category: int, seed: int) -> list[tuple[str, int]]:
    """``per_category`` distinct (category, shape seed) pairs per category from ``split``'s range."""
    if split not in SPLITS:
        raise InputError(f"split {split!r} not in {tuple(SPLITS)}")
    lo, hi = SPLITS[split]
    rng = np.random.default_rng([seed, 0x4EAD])
    out = []
    for cat in CATEGORIES:
        seeds = rng.choice(hi - lo, size=per_category, replace=False) + lo
        out += [(cat, int(s)) for s in seeds]
    return out


def query_crops(category: str, seed: int, n: int, *, rng: np.random.Generator, renderer, size: int,
                tcfg: TemplateConfig, render_cfg: ObjectRenderConfig, split: str
                ) -> tuple[np.ndarray, list[np.ndarray]]:
    """``n`` query-like object crops of one shape (see the module docstring): ((n,S,S,3), n masks)."""
    masks_cfg = DegradeConfig.preset("full").masks
    crops, masks = [], []
    while len(crops) < n:
        fr = sample_object_render(renderer, rng, split, cfg=render_cfg, shape=(category, seed))
        inst = degrade_masks(fr.masks, np.zeros(fr.masks.shape), masks_cfg, int(rng.integers(2**31)))
        m = inst == 1
        if m.sum() < render_cfg.min_object_pixels // 2:
            continue
        crop, cm = object_crop(fr.rgb, m, size, margin=tcfg.crop_margin, background=tcfg.background)
        crops.append(crop)
        masks.append(cm)
    return np.stack(crops), masks


def make_head_data(featurizer, cads: list[tuple[str, int]], queries_per_cad: int, *, split: str, seed: int,
                   template_config: TemplateConfig | None = None, index_config: IndexConfig | None = None,
                   render_cfg: ObjectRenderConfig | None = None, max_query_patches: int = 512,
                   progress: bool = True) -> HeadData:
    """Featurise the templates and query renders of ``cads`` with the frozen ``featurizer``."""
    from ..render.renderer import Renderer

    tcfg = template_config or TemplateConfig()
    icfg = index_config or IndexConfig()
    rcfg = render_cfg or ObjectRenderConfig()
    size = int(featurizer.input_size)
    side = round(tcfg.render_scale * size)
    r_t, r_q = Renderer(side, side), Renderer(rcfg.size, rcfg.size)
    templates, queries = _SetCollector(), _SetCollector()
    it = enumerate(cads)
    if progress:
        from tqdm import tqdm
        it = tqdm(list(it), desc=f"head data ({split})", unit="cad")
    for row, (cat, sd) in it:
        rng = np.random.default_rng([seed, row, sd])
        tset = render_templates(make_object(cat, sd).mesh, r_t, tcfg, size)
        for described in describe_crops(featurizer, tset.crops, tset.masks, config=icfg, positions=True):
            templates.add(described, row, skip_empty=True)
        crops, masks = query_crops(cat, sd, queries_per_cad, rng=rng, renderer=r_q, size=size, tcfg=tcfg, render_cfg=rcfg,
                                   split=split)
        for described in describe_crops(featurizer, crops, masks, config=icfg, max_patches=max_query_patches,
                                        positions=True):
            queries.add(described, row)
    dim = int(featurizer.dim)
    return HeadData(cads=list(cads), templates=templates.build(dim), queries=queries.build(dim))


def scene_head_data(featurizer, split: str, n_scenes: int, *, seed: int, n_views: int = 3,
                    min_mask_pixels: int = 500, template_config: TemplateConfig | None = None,
                    index_config: IndexConfig | None = None, max_query_patches: int = 512,
                    progress: bool = True) -> HeadData:
    """Queries as retrieval meets them: the objects of rendered room frames (``data.synthetic``,
    ``n_views`` cameras per scene, masks degraded with the "full" preset), each object whose
    degraded mask keeps ``min_mask_pixels`` pixels a query of its scene's CAD; the CADs' templates
    as in ``make_head_data``. Scenes whose camera sampling fails are skipped."""
    from ..data.synthetic import SceneConfig, make_scene, render_frame
    from ..errors import SuflecaError
    from ..render.renderer import Renderer

    tcfg = template_config or TemplateConfig()
    icfg = index_config or IndexConfig()
    scfg = SceneConfig(seed_range=SPLITS[split], n_views=n_views)
    size = int(featurizer.input_size)
    side = round(tcfg.render_scale * size)
    r_t, r_frame = Renderer(side, side), Renderer(*scfg.image_size)
    r_vis = Renderer(scfg.image_size[0] // scfg.visibility_downscale, scfg.image_size[1] // scfg.visibility_downscale)
    degrade = DegradeConfig.preset("full")
    rows: dict[tuple[str, int], int] = {}
    templates, queries = _SetCollector(), _SetCollector()
    it = range(n_scenes)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc=f"head scenes ({split})", unit="scene")
    for s_i in it:
        try:
            scene = make_scene([seed, s_i, 0x5C], scfg, scene_id=f"head{s_i:05d}")
        except SuflecaError:  # no valid camera for this seed
            continue
        by_id = {o.instance_id: o for o in scene.objects}
        crops: list[np.ndarray] = []
        masks: list[np.ndarray] = []
        owners: list[int] = []
        for v in range(len(scene.views)):
            frame = render_frame(scene, r_frame, v, degrade=degrade, seed=[seed, s_i, v, 1], visibility_renderer=r_vis)
            for ann in frame.objects:
                m = frame.masks == ann.instance_id
                if m.sum() < min_mask_pixels:
                    continue
                o = by_id[ann.instance_id]
                shape = (o.category, int(o.params["seed"]))
                if shape not in rows:
                    rows[shape] = len(rows)
                    tset = render_templates(make_object(*shape).mesh, r_t, tcfg, size)
                    for described in describe_crops(featurizer, tset.crops, tset.masks, config=icfg, positions=True):
                        templates.add(described, rows[shape], skip_empty=True)
                crop, cm = object_crop(frame.rgb, m, size, margin=tcfg.crop_margin,
                                       background=tcfg.background)
                crops.append(crop)
                masks.append(cm)
                owners.append(rows[shape])
        if crops:
            for described, row in zip(describe_crops(featurizer, np.stack(crops), masks, config=icfg,
                                                     max_patches=max_query_patches, positions=True), owners):
                queries.add(described, row)
    dim = int(featurizer.dim)
    return HeadData(cads=list(rows), templates=templates.build(dim), queries=queries.build(dim))


def merge_head_data(parts: list[HeadData]) -> HeadData:
    """One ``HeadData`` of several (CAD rows renumbered; a CAD in several parts stays several rows)."""
    cads: list[tuple[str, int]] = []
    t, q = [], []
    for part in parts:
        off = len(cads)
        cads += part.cads
        t.append(dataclasses.replace(part.templates, cad=part.templates.cad + off))
        q.append(dataclasses.replace(part.queries, cad=part.queries.cad + off))

    return HeadData(cads=cads, templates=PatchSets.concatenate(t), queries=PatchSets.concatenate(q))


def _gather(sets: PatchSets, idx: np.ndarray, k: int, rng: np.random.Generator
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``k`` random patches (with replacement) of each set in ``idx``: ((len(idx)*k, D) float32
    descriptors, (len(idx)*k, 2) float32 positions, (len(idx)*k,) int64 the row's set in ``idx``)."""
    cnt = sets.count[idx]
    pick = ((rng.random((len(idx), k)) * cnt[:, None]).astype(np.int64) + sets.start[idx][:, None]).ravel()
    x = torch.from_numpy(sets.patches[pick].astype(np.float32))
    pos = torch.from_numpy(sets.pos[pick].astype(np.float32))
    seg = torch.arange(len(idx)).repeat_interleave(k)
    return x, pos, seg


def _pool(head: RetrievalHead, x: torch.Tensor, pos: torch.Tensor, seg: torch.Tensor, n: int) -> torch.Tensor:
    """Mean of the head's patch descriptors per set, L2-normalised: (n, out_dim)."""
    y = head(x, pos)
    s = torch.zeros(n, y.shape[1], dtype=y.dtype).index_add_(0, seg, y)
    return torch.nn.functional.normalize(s, dim=1)


def pooled_sets(head: RetrievalHead | None, sets: PatchSets, chunk: int = 65536) -> np.ndarray:
    """Masked-mean pooled (S, D') descriptors of every set, all patches (``head`` None: raw)."""
    out = np.zeros((len(sets.count), head.config.out_dim if head is not None else sets.patches.shape[1]), np.float32)
    seg_all = np.repeat(np.arange(len(sets.count)), sets.count)  # the sets lie back to back
    acc = torch.zeros(out.shape, dtype=torch.float32)
    with torch.no_grad():
        for a in range(0, len(seg_all), chunk):
            x = torch.from_numpy(sets.patches[a:a + chunk].astype(np.float32))
            y = head(x, torch.from_numpy(sets.pos[a:a + chunk].astype(np.float32))) if head is not None else x
            acc.index_add_(0, torch.from_numpy(seg_all[a:a + chunk]), y)
    out[:] = torch.nn.functional.normalize(acc, dim=1).numpy()
    return out


def retrieval_accuracy(head: RetrievalHead | None, data: HeadData) -> dict[str, float]:
    """Top-1/5 of every query of ``data`` among its CADs, each CAD scored by its best pooled view."""
    t = pooled_sets(head, data.templates)
    q = pooled_sets(head, data.queries)
    sims = q @ t.T  # (Q, T)
    n_cads = len(data.cads)
    best = np.full((len(q), n_cads), -np.inf, np.float32)
    for c in range(n_cads):
        cols = np.flatnonzero(data.templates.cad == c)
        if cols.size:
            best[:, c] = sims[:, cols].max(1)
    own = best[np.arange(len(q)), data.queries.cad]
    rank = (best > own[:, None]).sum(1) + 1
    return {"top1": round(float((rank <= 1).mean()), 4), "top5": round(float((rank <= 5).mean()), 4)}


def train_head(train: HeadData, val: HeadData, cfg: HeadTrainConfig, progress: bool = True
               ) -> tuple[RetrievalHead, dict[str, Any]]:
    """Train a head on ``train`` (see the module docstring); returns the best head on ``val`` and
    the history ``{"steps", "loss", "val", "best_step", "best", "baseline", "seconds"}``."""
    if train.templates.patches.shape[1] != cfg.head.in_dim:
        raise InputError(f"head.in_dim={cfg.head.in_dim}: the data's descriptors are "
                         f"{train.templates.patches.shape[1]}-dim")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng([cfg.seed, 0x7EA])
    head = RetrievalHead(cfg.head)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def lr_at(step: int) -> float:
        if step < cfg.warmup_steps:
            return cfg.lr * (step + 1) / cfg.warmup_steps
        frac = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, frac)))

    n_cads = len(train.cads)
    q_by_cad = [np.flatnonzero(train.queries.cad == c) for c in range(n_cads)]
    t_by_cad = [np.flatnonzero(train.templates.cad == c) for c in range(n_cads)]
    usable = np.array([c for c in range(n_cads) if q_by_cad[c].size and t_by_cad[c].size])
    if usable.size < 2:
        raise InputError("head training: fewer than 2 CADs have both templates and queries")
    B, T, K = min(cfg.batch_cads, usable.size), cfg.templates_per_cad, cfg.patches_per_set
    history: dict[str, Any] = {"steps": [], "loss": [], "val": [], "baseline": retrieval_accuracy(None, val)}
    best_key, best_state, best_step = (-1.0, -1.0), None, -1
    t0 = time.perf_counter()
    steps = range(cfg.steps)
    if progress:
        from tqdm import tqdm
        steps = tqdm(steps, desc="train head", unit="step")
    running = []
    for step in steps:
        head.train()
        cads = rng.choice(usable, size=B, replace=False)
        qi = np.array([rng.choice(q_by_cad[c]) for c in cads])
        ti = np.concatenate([rng.choice(t_by_cad[c], size=T, replace=t_by_cad[c].size < T) for c in cads])
        q = _pool(head, *_gather(train.queries, qi, K, rng), B)
        t = _pool(head, *_gather(train.templates, ti, K, rng), B * T)
        logits = torch.logsumexp((q @ t.T).view(B, B, T) / cfg.temperature, dim=2)
        loss = torch.nn.functional.cross_entropy(logits, torch.arange(B))
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        opt.zero_grad()
        loss.backward()
        opt.step()
        running.append(float(loss.detach()))
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            head.eval()
            acc = retrieval_accuracy(head, val)
            history["steps"].append(step + 1)
            history["loss"].append(round(float(np.mean(running)), 4))
            history["val"].append(acc)
            running = []
            key = (acc["top5"], acc["top1"])
            if key > best_key:
                best_key, best_step = key, step + 1
                best_state = {k: v.detach().clone() for k, v in head.state_dict().items()}
            if progress:
                steps.set_postfix(loss=history["loss"][-1], val_top5=acc["top5"])  # type: ignore[union-attr]
    head.load_state_dict(best_state)
    head.eval()
    history.update(best_step=best_step, best=history["val"][history["steps"].index(best_step)],
                   seconds=round(time.perf_counter() - t0, 1))
    return head, history


def data_key(featurizer, kind: str, params: dict[str, Any], *, tcfg: TemplateConfig, icfg: IndexConfig) -> str:
    """Cache key of head data: the featuriser's hash, what was generated (``kind``, ``params``) and
    the template / index configs."""
    import hashlib
    import json

    blob = json.dumps({"w": featurizer.weights_hash, "kind": kind, "p": params, "t": tcfg.to_dict(),
                       "i": icfg.key_dict(), "v": 3}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cached(path, key: str, build, progress: bool = True) -> HeadData:
    """``build()`` through an ``.npz`` cache at ``path`` (rebuilt when its stored key differs)."""
    from pathlib import Path

    p = Path(path)
    if p.is_file():
        with np.load(p) as z:
            if str(z["key"]) == key:
                cads = [(c.split("/")[0], int(c.split("/")[1])) for c in z["cads"].tolist()]
                return HeadData(cads=cads, templates=PatchSets.from_arrays(z, "t"), queries=PatchSets.from_arrays(z, "q"))
        if progress:
            print(f"head data cache {p}: other key, rebuilding")
    data = build()
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.stem + ".tmp.npz")
    np.savez(tmp, key=np.array(key), cads=np.array([f"{c}/{s}" for c, s in data.cads]),
             **data.templates.to_arrays("t"), **data.queries.to_arrays("q"))
    tmp.replace(p)
    return data


def training_data(featurizer, cfg: HeadTrainConfig, folder, *, tcfg: TemplateConfig | None = None,
                  icfg: IndexConfig | None = None, progress: bool = True) -> tuple[HeadData, HeadData]:
    """(train, val) head data of ``cfg`` (object renders + room scenes), cached in ``folder``."""
    from pathlib import Path

    tcfg, icfg, folder = tcfg or TemplateConfig(), icfg or IndexConfig(), Path(folder)
    out = []
    for split, n_cat, n_q, n_sc, seed in (("train", cfg.cads_per_category, cfg.queries_per_cad, cfg.scenes, cfg.seed),
                                          ("val", cfg.val_cads_per_category, cfg.val_queries_per_cad, cfg.val_scenes,
                                           cfg.seed + 1)):
        cads = head_cads(split, n_cat, seed)
        obj_params = {"cads": cads, "q": n_q, "seed": seed, "r": cfg.query_render.to_dict(), "mq": cfg.max_query_patches}
        parts = [cached(folder / f"objects_{split}.npz", data_key(featurizer, "objects", obj_params, tcfg=tcfg, icfg=icfg),
                        partial(make_head_data, featurizer, cads, n_q, split=split, seed=seed, template_config=tcfg,
                                index_config=icfg, render_cfg=cfg.query_render,
                                max_query_patches=cfg.max_query_patches, progress=progress), progress)]
        if n_sc:
            sc_params = {"split": split, "n": n_sc, "seed": seed, "views": cfg.scene_views, "mq": cfg.max_query_patches}
            parts.append(cached(folder / f"scenes_{split}.npz", data_key(featurizer, "scenes", sc_params, tcfg=tcfg, icfg=icfg),
                                partial(scene_head_data, featurizer, split, n_sc, seed=seed, n_views=cfg.scene_views,
                                        template_config=tcfg, index_config=icfg,
                                        max_query_patches=cfg.max_query_patches, progress=progress),
                                progress))
        out.append(merge_head_data(parts))
    return out[0], out[1]
