"""Training of the feature model with the binned, symmetry-aware NOC loss (docs/method.md, Feature model).

Samples are square crops around each annotated object's input mask (``models.base.square_crop_box``
with margin 0.15: exactly what the pipeline featurises), resized to the model's input size, with a
small random jitter of the box (scale and shift) and colour jitter; no flips (they would change the
handedness of the NOC). Every annotated pixel of a crop is supervised, grouped by instance for the
symmetry-aware minimum.

Schedule per step: linear warm-up ``lr_start -> lr_peak`` over ``warmup_epochs``, then cosine decay to
``lr_end`` at the last step. AdamW with ``weight_decay`` on conv/linear weights and none on biases and
normalisation parameters. Checkpoints hold model, optimiser, scheduler, step and RNG states; a resumed
run continues the same schedule and the same sample order (both derive from the seed and the step).

Single process: ``train(cfg)``. Several processes: ``torchrun --nproc_per_node N -m sufleca train
CONFIG`` (``launch`` reads RANK / WORLD_SIZE / LOCAL_RANK and starts ``torch.distributed`` with gloo
on the CPU, nccl on CUDA); each rank reads its share through a ``DistributedSampler``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
import random
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
import yaml
from torch import nn
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from .config import ConfigBase, _check
from .data.objects import ObjectRenderConfig
from .errors import ConfigError, InputError
from .geometry.normals import model_input_normals
from .io import load_torch_file, save_torch_atomic
from .models.base import crop_padded, images_to_tensor, square_crop_box
from .models.feature_model import FeatureModel, FeatureModelConfig, save_model
from .models.noc_head import noc_expectation, noc_loss, symmetric_noc_error, symmetry_order

CHECKPOINT_FORMAT = "sufleca-train-checkpoint"
MAX_INSTANCES = 16  # instances per crop that get supervised (the rest of the crop is ignored)
NORMAL_QUANT = 127  # cached normals are int8: round(n * NORMAL_QUANT)


@dataclasses.dataclass(frozen=True)
class TrainConfig(ConfigBase):
    """Everything one training run depends on (YAML: ``TrainConfig.from_yaml``; unknown keys fail).

    Optimisation defaults are docs/method.md, Feature model's; ``configs/default.yaml`` sets the values used for the
    shipped model. ``warmup_epochs`` may be fractional; ``max_steps`` (tests) caps the run.
    """

    train_data: str = ""
    val_data: str | None = None
    out_dir: str = "runs/default"
    model: FeatureModelConfig = dataclasses.field(default_factory=FeatureModelConfig)
    epochs: int = 10
    batch_size: int = 32
    lr_start: float = 1e-6
    lr_peak: float = 1.1e-4
    lr_end: float = 1e-6
    warmup_epochs: float = 1.0
    weight_decay: float = 3e-5
    grad_clip: float | None = None  # max gradient norm; None = no clipping
    noc_lambda: float = 0.33
    crop_margin: float = 0.15
    jitter_scale: float = 0.1  # box side scaled by U[1 - j, 1 + j]
    jitter_shift: float = 0.08  # box centre moved by U[-j, j] * side on each axis
    color_jitter: float = 0.25  # brightness, contrast, saturation factors in U[1 - c, 1 + c]
    min_object_pixels: int = 200  # objects with fewer annotated (input-mask) pixels are skipped
    loss_size: int | None = None  # target grid side for the loss; None = input_size / 2
    max_train_frames: int | None = None
    max_val_frames: int | None = None
    max_steps: int | None = None
    seed: int = 0
    num_threads: int = 2
    device: str = "cpu"
    log_every: int = 20
    checkpoint_every: int = 200  # steps between checkpoints (and at each epoch end)
    data_workers: int = 1  # processes reading frames and cutting crops
    cache_dir: str | None = None  # crop cache folder; None = <out_dir>/cache
    object_renders: int = 0  # object-centric renders added to the training crops (data.objects)
    # (fraction of the steps, k): until that fraction every instance is treated as at least k-fold
    # symmetric about up (an easier target first: NOCs up to a quarter / half turn), then as labelled
    symmetry_curriculum: tuple[tuple[float, int], ...] = ()
    object_render: ObjectRenderConfig = dataclasses.field(default_factory=ObjectRenderConfig)

    def __post_init__(self) -> None:
        n = type(self).__name__
        _check(self.epochs >= 1, n, "epochs", self.epochs, "must be >= 1")
        _check(self.batch_size >= 1, n, "batch_size", self.batch_size, "must be >= 1")
        _check(0 < self.lr_start and 0 < self.lr_peak and 0 < self.lr_end, n, "lr_peak", self.lr_peak,
               "learning rates must be > 0")
        _check(self.warmup_epochs >= 0, n, "warmup_epochs", self.warmup_epochs, "must be >= 0")
        _check(self.weight_decay >= 0, n, "weight_decay", self.weight_decay, "must be >= 0")
        _check(0 <= self.crop_margin < 2, n, "crop_margin", self.crop_margin, "must be in [0, 2)")
        _check(0 <= self.jitter_scale < 0.5, n, "jitter_scale", self.jitter_scale, "must be in [0, 0.5)")
        _check(0 <= self.jitter_shift < 0.5, n, "jitter_shift", self.jitter_shift, "must be in [0, 0.5)")
        _check(0 <= self.color_jitter < 1, n, "color_jitter", self.color_jitter, "must be in [0, 1)")
        _check(self.num_threads >= 1, n, "num_threads", self.num_threads, "must be >= 1")
        _check(self.data_workers >= 1, n, "data_workers", self.data_workers, "must be >= 1")
        _check(self.loss_size is None or self.loss_size >= 4, n, "loss_size", self.loss_size, "must be >= 4")
        _check(self.max_steps is None or self.max_steps >= 1, n, "max_steps", self.max_steps, "must be >= 1")
        _check(self.object_renders >= 0, n, "object_renders", self.object_renders, "must be >= 0")
        _check(all(len(x) == 2 and 0 < x[0] <= 1 and int(x[1]) >= 1 for x in self.symmetry_curriculum)
               and list(self.symmetry_curriculum) == sorted(self.symmetry_curriculum), n, "symmetry_curriculum",
               self.symmetry_curriculum, "needs (fraction in (0, 1], k >= 1) pairs in increasing fraction")

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides: Any) -> TrainConfig:
        """Read a YAML mapping; relative data paths stay relative to the working directory."""
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: file not found") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: invalid YAML ({str(exc).splitlines()[0]})") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        return cls.from_dict(data, **overrides)


# ---------------------------------------------------------------------------------------------
# schedule and optimiser


def lr_at(step: int, total_steps: int, warmup_steps: int, lr_start: float, lr_peak: float,
          lr_end: float) -> float:
    """Learning rate at ``step`` (0-based): linear ``lr_start -> lr_peak`` over ``warmup_steps``
    (reached at step ``warmup_steps``), then cosine to ``lr_end`` at step ``total_steps - 1``."""
    if warmup_steps > 0 and step < warmup_steps:
        return lr_start + (lr_peak - lr_start) * step / warmup_steps
    span = max(total_steps - 1 - warmup_steps, 1)
    t = min(max(step - warmup_steps, 0) / span, 1.0)
    return lr_end + (lr_peak - lr_end) * 0.5 * (1 + math.cos(math.pi * t))


def param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: trainable conv/linear weights with ``weight_decay``; biases and normalisation
    parameters (GroupNorm, LayerNorm, BatchNorm) with 0."""
    norm_types = (nn.GroupNorm, nn.LayerNorm, nn.BatchNorm1d, nn.BatchNorm2d, nn.InstanceNorm2d)
    no_decay_ids: set[int] = set()
    for mod in model.modules():
        if isinstance(mod, norm_types):
            no_decay_ids.update(id(p) for p in mod.parameters(recurse=False))
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if id(p) in no_decay_ids or name.endswith("bias") or p.ndim <= 1:
            no_decay.append(p)
        else:
            decay.append(p)
    return [{"params": decay, "weight_decay": weight_decay, "name": "decay"},
            {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"}]


# ---------------------------------------------------------------------------------------------
# data: crops around objects


@dataclasses.dataclass
class CropSet:
    """Cached crops of one split, each the context box around an object (``context`` times the
    square crop box) resized to ``side``.

    rgb: (N, 3, side, side) uint8; noc: (N, 3, side, side) float16, NaN where unannotated;
    inst: (N, side, side) int8 local instance index (-1 = none); sym: (N, MAX_INSTANCES) int64
    symmetry order per local index; target: (N,) int8 local index of the object the crop is about;
    sources: (frame_id, instance_id) per crop; normals: (N, 3, side, side) int8 camera-frame
    normals times ``NORMAL_QUANT`` (0 = undefined), for ``rgbn`` models only (else None).
    """

    rgb: torch.Tensor
    noc: torch.Tensor
    inst: torch.Tensor
    sym: torch.Tensor
    target: torch.Tensor
    sources: list[tuple[str, int]]
    context: float
    normals: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.rgb.shape[0])


def _object_mask(frame: Any, instance_id: int) -> np.ndarray:
    m = np.asarray(frame.masks) == instance_id
    return m if m.any() else np.asarray(frame.instance_gt) == instance_id


def crop_frame_object(frame: Any, instance_id: int, margin: float, context: float,
                      side: int, noc_filled: np.ndarray | None = None,
                      with_normals: bool = False) -> dict[str, Any] | None:
    """The context crop around one object of a frame, or None when its mask is empty.

    The square box of ``square_crop_box(mask, margin)`` grown about its centre by ``context``
    (>= 1) is cut (zero / NaN padded outside the image) and resized to ``side``: RGB bilinear with
    antialiasing (as ``images_to_tensor``), NOC and instances nearest. Local instance indices number
    the annotated objects visible in the crop (the target first). ``noc_filled``: the frame's NOC
    with NaN replaced by -1 (computed when not given). ``with_normals`` adds ``normals``: the
    crop's ``geometry.normals.model_input_normals`` of ``frame.depth`` at ``side`` (the function
    the pipeline and the pools use), int8 (3, side, side).
    """
    mask = _object_mask(frame, instance_id)
    if not mask.any():
        return None
    if noc_filled is None:
        noc_filled = np.nan_to_num(np.asarray(frame.noc, dtype=np.float32), nan=-1.0)
    x0, y0, s = square_crop_box(mask, margin)
    sc = round(s * context)
    cx0 = round(x0 + s / 2 - sc / 2)
    cy0 = round(y0 + s / 2 - sc / 2)
    H, W = mask.shape
    rgb = crop_padded(np.asarray(frame.rgb), cx0, cy0, sc)
    rgb_t = images_to_tensor(rgb, side)[0].mul(255).round().clamp(0, 255).to(torch.uint8)
    normals_t = None
    if with_normals:
        depth = crop_padded(np.asarray(frame.depth, dtype=np.float32), cx0, cy0, sc)
        n = np.nan_to_num(model_input_normals(depth, frame.camera.cropped(cx0, cy0, sc, sc), side), nan=0.0)
        normals_t = torch.from_numpy(np.round(n * NORMAL_QUANT).astype(np.int8)).permute(2, 0, 1).contiguous()
    # nearest samples of the crop at the output grid (pixel centres), read straight from the frame
    pos = (np.arange(side) + 0.5) * (sc / side) - 0.5
    pix = np.clip(np.round(pos), 0, sc - 1).astype(np.int64)
    ys, xs = cy0 + pix, cx0 + pix
    inside = ((ys >= 0) & (ys < H))[:, None] & ((xs >= 0) & (xs < W))[None, :]
    yi, xi = np.clip(ys, 0, H - 1), np.clip(xs, 0, W - 1)
    ids_s = torch.from_numpy(np.where(inside, np.asarray(frame.instance_gt)[yi][:, xi], 0).astype(np.int64))
    noc_np = noc_filled[yi][:, xi]
    noc_np[~inside] = -1.0
    noc_s = torch.from_numpy(np.ascontiguousarray(noc_np))  # (side,side,3)
    sym_by_id = {o.instance_id: symmetry_order(o.symmetry) for o in frame.objects}
    order = [instance_id] + [i for i in sym_by_id if i != instance_id]
    local = torch.full((side, side), -1, dtype=torch.int8)
    sym = torch.ones(MAX_INSTANCES, dtype=torch.int64)
    j = 0
    for iid in order:
        if j >= MAX_INSTANCES:
            break
        sel = ids_s == iid
        if iid != instance_id and not bool(sel.any()):
            continue
        local[sel] = j
        sym[j] = sym_by_id[iid]
        j += 1
    valid = (noc_s >= 0).all(dim=-1) & (local >= 0)
    noc_s[~valid] = float("nan")
    local[~valid] = -1
    out = {"rgb": rgb_t, "noc": noc_s.permute(2, 0, 1).to(torch.float16), "inst": local, "sym": sym}
    if normals_t is not None:
        out["normals"] = normals_t
    return out


def frame_crops(frame: Any, input_size: int, margin: float, context: float,
                min_object_pixels: int, with_normals: bool = False) -> list[dict[str, Any]]:
    """Crops (``crop_frame_object``) of every annotated object of one frame with at least
    ``min_object_pixels`` annotated pixels inside its input mask; each gets ``source``."""
    side = round(input_size * context)
    noc = np.asarray(frame.noc, dtype=np.float32)
    annotated = np.isfinite(noc).all(axis=-1)
    filled = np.nan_to_num(noc, nan=-1.0)
    gt = np.asarray(frame.instance_gt)
    out = []
    for obj in frame.objects:
        mask = _object_mask(frame, obj.instance_id)
        if int((mask & annotated & (gt == obj.instance_id)).sum()) < min_object_pixels:
            continue
        c = crop_frame_object(frame, obj.instance_id, margin, context, side, filled, with_normals)
        if c is None or not bool((c["inst"] == 0).any()):
            continue
        c["source"] = (str(frame.frame_id), int(obj.instance_id))
        out.append(c)
    return out


def _stack(crops: list[dict[str, Any]], context: float, desc: str, min_object_pixels: int) -> CropSet:
    if not crops:
        raise InputError(f"{desc}: no object with at least {min_object_pixels} annotated pixels")
    normals = torch.stack([c["normals"] for c in crops]) if "normals" in crops[0] else None
    return CropSet(torch.stack([c["rgb"] for c in crops]), torch.stack([c["noc"] for c in crops]),
                   torch.stack([c["inst"] for c in crops]), torch.stack([c["sym"] for c in crops]),
                   torch.zeros(len(crops), dtype=torch.int8), [c["source"] for c in crops], context, normals)


def build_crop_set(frames: Sequence[Any], input_size: int, margin: float, context: float,
                   min_object_pixels: int, desc: str = "crops", progress: bool = True,
                   with_normals: bool = False) -> CropSet:
    """Crops of every annotated object with at least ``min_object_pixels`` annotated mask pixels.

    frames: a sequence of ``data.dataset.Frame`` (or objects with its fields). ``context = 1``
    gives exactly the pipeline's crops (validation); > 1 leaves room for box jitter (training).
    """
    crops: list[dict[str, Any]] = []
    for frame in tqdm(frames, desc=desc, disable=not progress, leave=False):
        crops.extend(frame_crops(frame, input_size, margin, context, min_object_pixels, with_normals))
    return _stack(crops, context, desc, min_object_pixels)


_WORKER_DS: Any = None


def _init_crop_worker(root: str, threads: int) -> None:
    global _WORKER_DS
    from .data.dataset import FrameDataset

    torch.set_num_threads(threads)
    _WORKER_DS = FrameDataset(root)


def _to_pipe(crops: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Crops with numpy arrays, to leave a worker process: numpy arrays travel by value through the
    pipe (torch tensors would travel as shared-memory file descriptors, one per tensor, and exhaust
    the descriptor limit)."""
    return [{k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in c.items()} for c in crops]


def _from_pipe(crops: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Inverse of ``_to_pipe``."""
    return [{k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in c.items()} for c in crops]


def _cache_path(cache_dir: str | Path | None, prefix: str, key: Mapping[str, Any]) -> Path | None:
    """``cache_dir/<prefix>_<16 hex digits of the JSON of key>.pt`` (None without a cache folder)."""
    if cache_dir is None:
        return None
    digest = hashlib.sha256(json.dumps(dict(key), sort_keys=True, default=str).encode()).hexdigest()[:16]
    return Path(cache_dir) / f"{prefix}_{digest}.pt"


def _crop_job(args: tuple[int, int, float, float, int, bool]) -> list[dict[str, Any]]:
    i, input_size, margin, context, min_px, with_normals = args
    return _to_pipe(frame_crops(_WORKER_DS[i], input_size, margin, context, min_px, with_normals))


def crop_set_from_dataset(root: str | Path, input_size: int, margin: float, context: float,
                          min_object_pixels: int, limit: int | None = None, workers: int = 1,
                          cache_dir: str | Path | None = None, desc: str = "crops",
                          progress: bool = True, with_normals: bool = False) -> CropSet:
    """``build_crop_set`` over a ``FrameDataset`` folder, reading frames in ``workers`` processes.

    With ``cache_dir`` the result is stored there (``torch.save``) under a key of the dataset header,
    the crop settings and ``limit``, and reused when the key matches.
    """
    from .data.dataset import FrameDataset

    ds = FrameDataset(root)
    n = len(ds) if limit is None else min(limit, len(ds))
    key = {"info": ds.info, "input_size": input_size, "margin": margin, "context": context,
           "min_px": min_object_pixels, "n": n, "v": 1}
    if with_normals:
        key["normals"] = 1
    cache = _cache_path(cache_dir, "crops", key)
    if cache is not None and cache.is_file():
        return _load_crop_cache(cache)
    crops: list[dict[str, Any]] = []
    jobs = [(i, input_size, margin, context, min_object_pixels, with_normals) for i in range(n)]
    bar = tqdm(total=n, desc=desc, disable=not progress, leave=False)
    if workers <= 1:
        for i in range(n):
            crops.extend(frame_crops(ds[i], input_size, margin, context, min_object_pixels, with_normals))
            bar.update(1)
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_crop_worker, initargs=(str(root), 1)) as pool:
            for res in pool.imap(_crop_job, jobs, chunksize=4):
                crops.extend(_from_pipe(res))
                bar.update(1)
    bar.close()
    cs = _stack(crops, context, desc, min_object_pixels)
    if cache is not None:
        _save_crop_cache(cache, cs)
    return cs


def _load_crop_cache(path: Path) -> CropSet:
    blob = torch.load(path, map_location="cpu", weights_only=True)
    return CropSet(blob["rgb"], blob["noc"], blob["inst"], blob["sym"], blob["target"],
                   [(str(a), int(b)) for a, b in blob["sources"]], float(blob["context"]), blob.get("normals"))


def _save_crop_cache(path: Path, cs: CropSet) -> None:
    """Atomic ``torch.save`` of a crop set (temporary file, then rename)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    torch.save({"rgb": cs.rgb, "noc": cs.noc, "inst": cs.inst, "sym": cs.sym, "target": cs.target,
                "sources": [list(x) for x in cs.sources], "context": cs.context,
                **({"normals": cs.normals} if cs.normals is not None else {})}, tmp)
    tmp.replace(path)


OBJECT_CHUNK = 64  # object renders per deterministic chunk (its own seed)

_WORKER_RENDERER: Any = None


def _init_object_worker(size: int, threads: int) -> None:
    global _WORKER_RENDERER
    from .render.renderer import Renderer

    torch.set_num_threads(threads)
    _WORKER_RENDERER = Renderer(size, size)


def _object_chunk(renderer: Any, args: tuple[int, int, int, str, dict[str, Any], int, float, float, int, bool]
                  ) -> list[dict[str, Any]]:
    """The crops of one deterministic chunk of object renders (see ``object_crop_set``)."""
    from .data.objects import sample_object_render

    chunk, count, seed, split, rcfg, input_size, margin, context, min_px, with_normals = args
    cfg = ObjectRenderConfig.from_dict(rcfg)
    rng = np.random.default_rng([int(seed), int(chunk), 0x0B1EC7])
    side = round(input_size * context)
    out: list[dict[str, Any]] = []
    while len(out) < count:
        frame = sample_object_render(renderer, rng, split, cfg)
        if int(frame.masks.sum()) < min_px:
            continue
        c = crop_frame_object(frame, 1, margin, context, side, with_normals=with_normals)
        if c is None or not bool((c["inst"] == 0).any()):
            continue
        c["source"] = (f"object-{split}-{seed}", chunk * OBJECT_CHUNK + len(out))
        out.append(c)
    return out


def _object_job(args: tuple[int, int, int, str, dict[str, Any], int, float, float, int, bool]) -> list[dict[str, Any]]:
    return _to_pipe(_object_chunk(_WORKER_RENDERER, args))


def object_crop_set(n: int, seed: int, split: str, cfg: ObjectRenderConfig, input_size: int, margin: float,
                    context: float, min_object_pixels: int, workers: int = 1,
                    cache_dir: str | Path | None = None, desc: str = "object renders",
                    progress: bool = True, with_normals: bool = False) -> CropSet:
    """``n`` object-centric renders (``data.objects``) cut like the room crops, as a ``CropSet``.

    Deterministic: chunk ``i`` of ``OBJECT_CHUNK`` renders draws from the seed ``(seed, i)``, so the
    result does not depend on ``workers``. Cached under ``cache_dir`` like ``crop_set_from_dataset``.
    """
    if split not in ("train", "val", "test"):
        raise InputError(f"object renders: split {split!r} is not train, val or test")
    key = {"objects": cfg.to_dict(), "n": n, "seed": seed, "split": split, "input_size": input_size,
           "margin": margin, "context": context, "min_px": min_object_pixels, "v": 1}
    if with_normals:
        key["normals"] = 1
    cache = _cache_path(cache_dir, "objects", key)
    if cache is not None and cache.is_file():
        return _load_crop_cache(cache)
    jobs = [(i, min(OBJECT_CHUNK, n - i * OBJECT_CHUNK), seed, split, cfg.to_dict(), input_size, margin, context,
             min_object_pixels, with_normals) for i in range(math.ceil(n / OBJECT_CHUNK))]
    crops: list[dict[str, Any]] = []
    bar = tqdm(total=n, desc=desc, disable=not progress, leave=False)
    if workers <= 1:
        from .render.renderer import Renderer

        renderer = Renderer(cfg.size, cfg.size)
        try:
            for job in jobs:
                res = _object_chunk(renderer, job)
                crops.extend(res)
                bar.update(len(res))
        finally:
            renderer.release()
    else:
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_object_worker, initargs=(cfg.size, 1)) as pool:
            for res in pool.imap(_object_job, jobs):
                crops.extend(_from_pipe(res))
                bar.update(len(res))
    bar.close()
    cs = _stack(crops, context, desc, min_object_pixels)
    if cache is not None:
        _save_crop_cache(cache, cs)
    return cs


def concat_crop_sets(a: CropSet, b: CropSet, consume: bool = False) -> CropSet:
    """The crops of ``a`` then ``b`` (same side and context). With ``consume`` the tensors of ``a``
    and ``b`` are released field by field as they are joined (both are left empty): the peak
    memory is the two sets plus one joined field, not twice the two sets."""
    if a.rgb.shape[1:] != b.rgb.shape[1:] or a.context != b.context:
        raise InputError(f"crop sets differ: {tuple(a.rgb.shape[1:])} context {a.context} vs "
                         f"{tuple(b.rgb.shape[1:])} context {b.context}")
    if (a.normals is None) != (b.normals is None):
        raise InputError("crop sets differ: one has normals, the other not")
    joined: dict[str, torch.Tensor | None] = {}
    for name in ("rgb", "noc", "inst", "sym", "target", "normals"):
        x, y = getattr(a, name), getattr(b, name)
        joined[name] = None if x is None else torch.cat([x, y])
        if consume:
            del x, y
            setattr(a, name, torch.empty(0))
            setattr(b, name, torch.empty(0))
    sources = a.sources + b.sources
    if consume:
        a.sources, b.sources = [], []
    return CropSet(joined["rgb"], joined["noc"], joined["inst"], joined["sym"], joined["target"], sources,
                   a.context, joined["normals"])


def augment_batch(crops: CropSet, idx: torch.Tensor, input_size: int, loss_size: int,
                  jitter_scale: float, jitter_shift: float, color_jitter: float,
                  generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A training batch from cached context crops: jittered boxes and colours.

    Returns images (B,C,S,S) float: RGB in [0,1], then (crop sets with normals) the normals in
    [-1, 1] resampled with the same box (C = 6; colour jitter touches RGB only); noc (B,3,L,L)
    float32 NaN-masked; inst (B,L,L) int64; sym (B, MAX_INSTANCES) int64 (S = input_size,
    L = loss_size). With zero jitter the box is the exact pipeline crop (the central 1/context of
    the context crop).
    """
    B = idx.numel()
    g = generator
    scale = 1 + (torch.rand(B, generator=g) * 2 - 1) * jitter_scale
    shift = (torch.rand(B, 2, generator=g) * 2 - 1) * jitter_shift
    ctx = crops.context
    theta = torch.zeros(B, 2, 3)
    theta[:, 0, 0] = scale / ctx
    theta[:, 1, 1] = scale / ctx
    theta[:, :, 2] = shift * 2 / ctx  # shift is a fraction of the base box side (2/ctx wide)
    rgb = crops.rgb[idx].float() / 255
    grid = F.affine_grid(theta, (B, 3, input_size, input_size), align_corners=False)
    images = F.grid_sample(rgb, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    tg = F.affine_grid(theta, (B, 1, loss_size, loss_size), align_corners=False)
    noc = crops.noc[idx].float()
    nan = torch.isnan(noc).any(dim=1, keepdim=True)
    packed = torch.cat([torch.nan_to_num(noc, nan=0.0), (~nan).float(), crops.inst[idx][:, None].float()], 1)
    samp = F.grid_sample(packed, tg, mode="nearest", padding_mode="zeros", align_corners=False)
    ok = samp[:, 3] > 0.5
    noc_t = samp[:, :3].masked_fill(~ok[:, None], float("nan"))
    inst_t = samp[:, 4].round().long().masked_fill(~ok, 0)
    if color_jitter > 0:
        def factor(shape: tuple[int, ...]) -> torch.Tensor:
            return 1 + (torch.rand(shape, generator=g) * 2 - 1) * color_jitter
        images = images * factor((B, 1, 1, 1))  # brightness
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        images = (images - mean) * factor((B, 1, 1, 1)) + mean  # contrast
        grey = images.mean(dim=1, keepdim=True)
        images = (images - grey) * factor((B, 1, 1, 1)) + grey  # saturation
        images = images * (1 + (torch.rand((B, 3, 1, 1), generator=g) * 2 - 1) * 0.05)  # white balance
        images = images.clamp(0, 1)
    if crops.normals is not None:
        normals = F.grid_sample(crops.normals[idx].float() / NORMAL_QUANT, grid, mode="bilinear",
                                padding_mode="zeros", align_corners=False)
        images = torch.cat([images, normals], dim=1)
    return {"images": images, "noc": noc_t, "inst": inst_t, "sym": crops.sym[idx]}


# ---------------------------------------------------------------------------------------------
# validation


@torch.no_grad()
def evaluate_noc(model: FeatureModel, crops: CropSet, batch_size: int = 32,
                 device: torch.device | str = "cpu", per_object: bool = False) -> dict[str, Any]:
    """Symmetry-aware NOC error (Euclidean, NOC units) on the target object of each crop.

    ``crops`` must be built with ``context = 1`` (the pipeline's crops) at the model's input size;
    predictions are bilinearly upsampled logits' expectations at the crop resolution. Returns
    mean and median over all evaluated pixels, mean of per-object means, and counts. With
    ``per_object``, ``objects`` lists per crop ``source``, ``error`` (its mean symmetric error) and
    ``quarter_turn_error`` (the same error with any quarter turn about up allowed: far below
    ``error`` when the prediction is the object turned by a quarter or half turn).
    """
    if crops.context != 1:
        raise InputError(f"evaluate_noc: crops need context 1 (pipeline crops), got {crops.context}")
    if model.noc_head is None:
        raise InputError("evaluate_noc: the model has no NOC head")
    if (crops.normals is not None) != (model.inputs == "rgbn"):
        raise InputError(f"evaluate_noc: the model's inputs are {model.inputs!r} but the crops "
                         f"{'have' if crops.normals is not None else 'lack'} normals")
    was = model.training
    model.eval()
    errs, per_obj = [], []
    objects: list[dict[str, Any]] = []
    for s in range(0, len(crops), batch_size):
        sl = slice(s, s + batch_size)
        x = crops.rgb[sl].to(device).float() / 255
        if crops.normals is not None:
            x = torch.cat([x, crops.normals[sl].to(device).float() / NORMAL_QUANT], dim=1)
        logits = model(x)["noc_logits"]
        logits = F.interpolate(logits, size=x.shape[-2:], mode="bilinear", align_corners=False)
        pred = noc_expectation(logits, model.config.n_bins).cpu()  # (b,3,S,S)
        for j in range(pred.shape[0]):
            i = s + j
            sel = (crops.inst[i] == int(crops.target[i])) & torch.isfinite(crops.noc[i].float()).all(0)
            if not bool(sel.any()):
                continue
            k = int(crops.sym[i, int(crops.target[i])])
            e = symmetric_noc_error(pred[j][:, sel].T, crops.noc[i].float()[:, sel].T, k)
            errs.append(e)
            per_obj.append(float(e.mean()))
            if per_object:
                e4 = symmetric_noc_error(pred[j][:, sel].T, crops.noc[i].float()[:, sel].T, 4)
                objects.append({"source": list(crops.sources[i]), "error": float(e.mean()),
                                "quarter_turn_error": min(float(e4.mean()), float(e.mean()))})
    model.train(was)
    if not errs:
        return {"mean": float("nan"), "median": float("nan"), "object_mean": float("nan"),
                "n_objects": 0, "n_pixels": 0}
    allv = torch.cat(errs)
    out: dict[str, Any] = {"mean": float(allv.mean()), "median": float(allv.median()),
                           "object_mean": float(np.mean(per_obj)), "object_median": float(np.median(per_obj)),
                           "n_objects": len(per_obj), "n_pixels": int(allv.numel())}
    if per_object:
        out["objects"] = objects
    return out


# ---------------------------------------------------------------------------------------------
# checkpoints


def _rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                      "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
            "python": list(random.getstate()[1]), "python_version": int(random.getstate()[0])}


def _set_rng_state(s: Mapping[str, Any]) -> None:
    torch.set_rng_state(s["torch"])
    n = s["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    random.setstate((s["python_version"], tuple(s["python"]), None))


def save_checkpoint(path: str | Path, model: FeatureModel, optimizer: torch.optim.Optimizer,
                    scheduler: Any, step: int, cfg: TrainConfig, extra: Mapping[str, Any] | None = None) -> None:
    """Write a training checkpoint (atomic): model (with NOC head), optimiser, scheduler, step, RNG."""
    blob = {"format": CHECKPOINT_FORMAT, "model_config": model.config.to_dict(),
            "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "step": int(step),
            "rng": _rng_state(), "train_config": json.dumps(cfg.to_dict(), sort_keys=True),
            "extra": json.dumps(dict(extra or {}), sort_keys=True)}
    save_torch_atomic(blob, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a training checkpoint (``weights_only=True``); ``extra`` decoded from JSON."""
    path = Path(path)
    blob = load_torch_file(path, "checkpoint")
    if not isinstance(blob, dict) or blob.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"checkpoint {path}: not a {CHECKPOINT_FORMAT} file")
    blob["extra"] = json.loads(blob["extra"])
    return blob


# ---------------------------------------------------------------------------------------------
# the loop


@dataclasses.dataclass
class TrainResult:
    """What a run produced: the trained model (this rank's copy), final step, per-epoch history,
    best validation error and file paths."""

    model: FeatureModel
    step: int
    history: list[dict[str, Any]]
    best_val: dict[str, float] | None
    checkpoint: Path
    model_path: Path
    best_model_path: Path | None
    wall_s: float
    rank: int = 0


def train_context(cfg: TrainConfig) -> float:
    """Context factor of the cached training crops: room for the largest jittered box."""
    return 1 + cfg.jitter_scale + 2 * cfg.jitter_shift + 0.02


def symmetry_floor(curriculum: Sequence[Sequence[float]], step: int, total_steps: int) -> int:
    """The minimum symmetry order the loss uses at ``step`` (1 = the labels as they are)."""
    for frac, k in curriculum:
        if step < frac * total_steps:
            return int(k)
    return 1


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step * 7919 + rank * 104_729) % (2**63))


def train(cfg: TrainConfig, resume: str | Path | None = None, out_dir: str | Path | None = None,
          rank: int = 0, world_size: int = 1, train_crops: CropSet | None = None,
          val_crops: CropSet | None = None, progress: bool = True) -> TrainResult:
    """Run (or resume) one training run; returns a ``TrainResult``.

    cfg: the run's settings; resume: a checkpoint written by this function (continues its schedule,
    sample order and RNG); out_dir: overrides ``cfg.out_dir``; rank / world_size: set by ``launch``
    for DDP (the process group must already be initialised when ``world_size > 1``);
    train_crops / val_crops: pre-built crop sets (tests), else built from ``cfg.train_data`` /
    ``cfg.val_data``. Rank 0 writes ``out/checkpoint.pt`` (latest), ``out/model.pt`` (final weights,
    ``save_model`` format), ``out/best_model.pt`` (best validation), ``out/history.json``.
    """
    t_start = time.time()
    torch.set_num_threads(cfg.num_threads)
    out = Path(out_dir if out_dir is not None else cfg.out_dir)
    device = torch.device(cfg.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)
    mcfg = cfg.model
    show = progress and rank == 0
    cache_dir = cfg.cache_dir if cfg.cache_dir is not None else out / "cache"
    rgbn = mcfg.inputs == "rgbn"
    if train_crops is None:
        if not cfg.train_data:
            raise ConfigError("TrainConfig.train_data: a dataset folder is required")
        train_crops = crop_set_from_dataset(cfg.train_data, mcfg.input_size, cfg.crop_margin, train_context(cfg),
                                            cfg.min_object_pixels, cfg.max_train_frames, cfg.data_workers,
                                            cache_dir, desc="train crops", progress=show, with_normals=rgbn)
        if cfg.object_renders > 0:
            objs = object_crop_set(cfg.object_renders, cfg.seed, "train", cfg.object_render, mcfg.input_size,
                                   cfg.crop_margin, train_context(cfg), cfg.min_object_pixels, cfg.data_workers,
                                   cache_dir, progress=show, with_normals=rgbn)
            train_crops = concat_crop_sets(train_crops, objs, consume=True)
            del objs
    if val_crops is None and cfg.val_data:
        val_crops = crop_set_from_dataset(cfg.val_data, mcfg.input_size, cfg.crop_margin, 1.0,
                                          cfg.min_object_pixels, cfg.max_val_frames, cfg.data_workers,
                                          cache_dir, desc="val crops", progress=show, with_normals=rgbn)
    loss_size = cfg.loss_size or mcfg.input_size // 2

    model = FeatureModel(mcfg, with_noc_head=True).to(device)
    sampler = DistributedSampler(range(len(train_crops)), num_replicas=world_size, rank=rank,
                                 shuffle=True, seed=cfg.seed, drop_last=True)
    steps_per_epoch = max(1, len(sampler) // cfg.batch_size)
    total = cfg.epochs * steps_per_epoch
    if cfg.max_steps is not None:
        total = min(total, cfg.max_steps)
    warmup = round(cfg.warmup_epochs * steps_per_epoch)
    warmup = min(warmup, max(total - 1, 0))
    groups = param_groups(model, cfg.weight_decay)
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr_peak, betas=(0.9, 0.999))

    def factor(step: int) -> float:
        return lr_at(step, total, warmup, cfg.lr_start, cfg.lr_peak, cfg.lr_end) / cfg.lr_peak

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    step = 0
    history: list[dict[str, Any]] = []
    best: dict[str, float] | None = None
    wall_before = 0.0  # training time of the runs this one resumes
    if resume is not None:
        ck = load_checkpoint(resume)
        model.load_state_dict(ck["model"], strict=True)
        optimizer.load_state_dict(ck["optimizer"])
        scheduler.load_state_dict(ck["scheduler"])
        step = int(ck["step"])
        history = list(ck["extra"].get("history", []))
        best = ck["extra"].get("best")
        wall_before = float(ck["extra"].get("wall_s", 0.0))
        _set_rng_state(ck["rng"])
    net: nn.Module = model
    if world_size > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(cfg.to_dict(), indent=1, sort_keys=True) + "\n")
        n_par = sum(p.numel() for p in model.parameters() if p.requires_grad)
        print(f"sufleca train: {len(train_crops)} train crops, {len(val_crops) if val_crops else 0} val crops, "
              f"{steps_per_epoch} steps/epoch x {cfg.epochs} epochs = {total} steps, world {world_size}, "
              f"{n_par} trainable parameters", file=sys.stderr)

    ckpt_path = out / "checkpoint.pt"

    def wall() -> float:
        return wall_before + time.time() - t_start

    def epoch_end(epoch: int, stats: dict[str, float]) -> None:
        nonlocal best
        rec: dict[str, Any] = {"epoch": epoch, "step": step, "wall_s": round(wall(), 1), **stats}
        if val_crops is not None:
            v = evaluate_noc(model, val_crops, device=device)
            rec["val"] = v
            if best is None or v["mean"] < best["mean"]:
                best = dict(v, epoch=epoch, step=step)
                save_model(model, out / "best_model.pt", meta={"epoch": epoch, "step": step, "val_noc_error": v})
        history.append(rec)
        (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
        print(f"sufleca train: epoch {epoch} step {step} " + json.dumps(rec.get("val", stats)), file=sys.stderr)

    bar = tqdm(total=total, initial=step, desc="train", disable=not show, dynamic_ncols=True)
    run_loss = run_ce = run_l1 = 0.0
    run_n = 0
    net.train()
    while step < total:
        epoch = step // steps_per_epoch
        sampler.set_epoch(epoch)
        order = torch.tensor(list(iter(sampler)), dtype=torch.long)
        start_b = step - epoch * steps_per_epoch
        for b in range(start_b, steps_per_epoch):
            if step >= total:
                break
            idx = order[b * cfg.batch_size:(b + 1) * cfg.batch_size]
            batch = augment_batch(train_crops, idx, mcfg.input_size, loss_size, cfg.jitter_scale,
                                  cfg.jitter_shift, cfg.color_jitter, _step_generator(cfg.seed, step, rank))
            outp = net(batch["images"].to(device))
            logits = F.interpolate(outp["noc_logits"], size=(loss_size, loss_size), mode="bilinear",
                                   align_corners=False)
            sym = batch["sym"].clamp(min=symmetry_floor(cfg.symmetry_curriculum, step, total))
            L = noc_loss(logits, batch["noc"].to(device), batch["inst"].to(device), sym.to(device),
                         mcfg.n_bins, cfg.noc_lambda)
            optimizer.zero_grad(set_to_none=True)
            L.total.backward()
            if cfg.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            run_loss += float(L.total.detach()); run_ce += float(L.ce); run_l1 += float(L.l1); run_n += 1
            if show:
                bar.update(1)
                if step % max(cfg.log_every, 1) == 0:
                    bar.set_postfix(loss=f"{run_loss / run_n:.3f}", l1=f"{run_l1 / run_n:.3f}",
                                    lr=f"{optimizer.param_groups[0]['lr']:.2e}")
            if rank == 0 and cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0 and step < total:
                save_checkpoint(ckpt_path, model, optimizer, scheduler, step, cfg,
                                {"history": history, "best": best, "wall_s": wall()})
        if step % steps_per_epoch == 0 or step >= total:
            stats = {"loss": run_loss / max(run_n, 1), "ce": run_ce / max(run_n, 1), "l1": run_l1 / max(run_n, 1)}
            run_loss = run_ce = run_l1 = 0.0
            run_n = 0
            if rank == 0:
                epoch_end(epoch, stats)
                save_checkpoint(ckpt_path, model, optimizer, scheduler, step, cfg,
                                {"history": history, "best": best, "wall_s": wall()})
            if world_size > 1:
                dist.barrier()
    bar.close()
    model_path = out / "model.pt"
    if rank == 0:
        save_model(model, model_path, meta={"step": step, "history": history[-1:] if history else []})
    return TrainResult(model, step, history, best, ckpt_path, model_path,
                       (out / "best_model.pt") if best is not None else None, wall(), rank)


def launch(cfg: TrainConfig, resume: str | Path | None = None, out_dir: str | Path | None = None,
           progress: bool = True) -> TrainResult:
    """Entry point of ``sufleca train``: single process, or one DDP rank under torchrun.

    Reads RANK, WORLD_SIZE and LOCAL_RANK from the environment (set by torchrun); with WORLD_SIZE > 1
    it initialises the process group (gloo on the CPU, nccl on CUDA) and tears it down after.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if world <= 1:
        return train(cfg, resume=resume, out_dir=out_dir, progress=progress)
    cuda = cfg.device.startswith("cuda")
    if cuda:
        torch.cuda.set_device(local)
        cfg = cfg.replace(device=f"cuda:{local}")
    dist.init_process_group("nccl" if cuda else "gloo")
    try:
        return train(cfg, resume=resume, out_dir=out_dir, rank=rank, world_size=world, progress=progress)
    finally:
        dist.destroy_process_group()
