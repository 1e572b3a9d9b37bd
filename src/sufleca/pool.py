"""Render pools: per CAD, the descriptors and CAD-frame points of its fixed views (docs/method.md step 0).

A pool holds, per view v: the descriptors of ``n_select_points`` FPS points of the visible surface
(render selection), and ``n_match_points`` FPS points with their CAD-frame coordinates and
descriptors (matching), padded to those sizes with per-view valid counts (a view may see fewer
points), plus ``T_cam_from_cad`` of the view.

Descriptors are quantised to float16 when the pool is built (so a pool saved, float16 on disk, and
loaded again, float32 in memory, equals the built one exactly). Files are uncompressed ``.npz``
(fast to load), written atomically (a temporary file in the same folder, then ``os.replace``), and
carry a ``PoolKey``: the feature model's weights hash and input size, a hash of the pool settings
(views, point counts, background seed), the mesh hash and the format version. ``load_pool`` refuses
a file whose key differs from the expected one (``StaleCacheError`` naming what differs) and a
corrupt or truncated one (``InputError``); ``PoolCache`` builds missing pools on first use.

``build_pools(meshes, out, ...)`` builds the pools of many CAD files into one folder with its
``index.json`` (the work of ``sufleca pool build``), one task per CAD through ``sufleca.parallel``.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import json
import os
import sys
import time
import warnings
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import PoolConfig
from .errors import InputError, StaleCacheError
from .geometry.sampling import fps
from .io import atomic_write, write_text_atomic
from .models.base import DenseFeaturizer, crop_padded, sample_feature_map, square_crop_box
from .render.mesh import Mesh, mesh_hash
from .render.renderer import Renderer
from .render.views import view_cameras
from .resume import remove_stale_temporaries
from .types import Transform9D

STALE_TEMPORARY_S = 3600.0  # a pool's temporary file older than this, of a dead process, is removed
POOL_FORMAT_VERSION = 2  # 2: near/far widened where they would clip the object (other units)
# On disk (few members: each costs a zip entry and a header parse on load): "key" (JSON bytes),
# "counts" (V,2) int32 (n_select, n_match), "desc" (V, n_sel + n_mat, D) float16 (selection rows
# first), "match_xyz_cad" (V, n_mat, 3) float32, "T_cam_from_cad" (V,4,4) float64.
_MEMBERS = ("key", "counts", "desc", "match_xyz_cad", "T_cam_from_cad")


@dataclasses.dataclass(frozen=True)
class PoolKey:
    """What a pool was built from; two pools are interchangeable only when their keys are equal."""

    weights_hash: str
    input_size: int
    views_hash: str  # PoolConfig.config_hash(): views, n_select/n_match points, background seed
    mesh_hash: str
    version: int = POOL_FORMAT_VERSION
    inputs: str = "rgb"  # what the model reads (models.base.INPUTS): an rgb pool never serves an rgbn model

    @classmethod
    def for_build(cls, mesh: Mesh, featurizer: DenseFeaturizer, cfg: PoolConfig) -> PoolKey:
        return cls(str(featurizer.weights_hash), int(featurizer.input_size), cfg.config_hash(), mesh_hash(mesh),
                   inputs=str(getattr(featurizer, "inputs", "rgb")))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PoolKey:
        return cls(str(d["weights_hash"]), int(d["input_size"]), str(d["views_hash"]), str(d["mesh_hash"]),
                   int(d["version"]), str(d.get("inputs", "rgb")))

    def differences(self, other: PoolKey) -> list[str]:
        """Human-readable list of what differs from ``other`` (empty when equal)."""
        out = []
        if self.weights_hash != other.weights_hash:
            out.append(f"model weights hash {self.weights_hash} != {other.weights_hash}")
        if self.input_size != other.input_size:
            out.append(f"model input size {self.input_size} != {other.input_size}")
        if self.views_hash != other.views_hash:
            out.append(f"views/pool settings hash {self.views_hash} != {other.views_hash}")
        if self.mesh_hash != other.mesh_hash:
            out.append(f"mesh hash {self.mesh_hash} != {other.mesh_hash}")
        if self.version != other.version:
            out.append(f"format version {self.version} != {other.version}")
        if self.inputs != other.inputs:
            out.append(f"model inputs {self.inputs} != {other.inputs}")
        return out

    def file_stem(self) -> str:
        """``<mesh_hash>-<8 hex of the rest of the key>``: a cache file name for this key."""
        rest = json.dumps([self.weights_hash, self.input_size, self.views_hash, self.version]
                          + ([] if self.inputs == "rgb" else [self.inputs]))
        return f"{self.mesh_hash}-{hashlib.sha256(rest.encode()).hexdigest()[:8]}"


@dataclasses.dataclass(frozen=True, eq=False)
class RenderPool:
    """Per-view pool arrays of one CAD (V views, D descriptor channels).

    select_desc: (V, n_sel, D) float32 unit rows (zero padding); n_select: (V,) int32 valid rows.
    match_xyz_cad: (V, n_mat, 3) float32 CAD-frame points (NaN padding); match_desc: (V, n_mat, D)
    float32 (zero padding); n_match: (V,) int32 valid rows. T_cam_from_cad: (V, 4, 4) float64 rigid.
    """

    key: PoolKey
    select_desc: np.ndarray
    n_select: np.ndarray
    match_xyz_cad: np.ndarray
    match_desc: np.ndarray
    n_match: np.ndarray
    T_cam_from_cad: np.ndarray

    def __post_init__(self) -> None:
        V = self.T_cam_from_cad.shape[0]
        ok = (self.T_cam_from_cad.shape == (V, 4, 4) and self.select_desc.ndim == 3 and self.match_desc.ndim == 3
              and self.select_desc.shape[0] == V and self.match_desc.shape[0] == V
              and self.match_xyz_cad.shape == (V, self.match_desc.shape[1], 3)
              and self.select_desc.shape[2] == self.match_desc.shape[2]
              and self.n_select.shape == (V,) and self.n_match.shape == (V,)
              and np.all(self.n_select >= 0) and np.all(self.n_select <= self.select_desc.shape[1])
              and np.all(self.n_match >= 0) and np.all(self.n_match <= self.match_desc.shape[1]))
        if not ok:
            raise InputError("render pool: inconsistent array shapes or counts")

    @property
    def n_views(self) -> int:
        return int(self.T_cam_from_cad.shape[0])

    @property
    def dim(self) -> int:
        return int(self.match_desc.shape[2])

    def view(self, v: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """View ``v``'s ``(select_desc (n_s,D), match_xyz_cad (n_m,3), match_desc (n_m,D))``, valid rows only."""
        if not 0 <= v < self.n_views:
            raise InputError(f"render pool: view {v} outside [0, {self.n_views})")
        ns, nm = int(self.n_select[v]), int(self.n_match[v])
        return self.select_desc[v, :ns], self.match_xyz_cad[v, :nm], self.match_desc[v, :nm]

    def match_points(self, v: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """View ``v``'s ``(match_xyz_cad (m,3), match_desc (m,D))`` valid rows, at most ``n`` of them:
        when the view has more, an FPS of its points (first sample from ``seed``), rows in FPS order.

        Computed once per ``(v, n, seed)`` and kept with the pool (every instance aligned with this
        CAD, in every frame, asks for the same subset; at most half a view's rows at the defaults, 1024 of
        2048); the arrays are read-only.
        """
        key = (int(v), int(n), int(seed))
        if key not in self._match_subsets:
            _, xyz, desc = self.view(v)
            if len(xyz) > n:
                keep = fps(xyz, n, seed=seed)
                xyz, desc = xyz[keep], desc[keep]
            else:
                xyz, desc = xyz.view(), desc.view()  # read-only views of the pool's rows, no copy
            xyz.flags.writeable = desc.flags.writeable = False
            self._match_subsets[key] = (xyz, desc)
        return self._match_subsets[key]

    @functools.cached_property
    def _match_subsets(self) -> dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]]:
        return {}

    @functools.cached_property
    def surface_cad(self) -> np.ndarray:
        """The CAD surface as the pool saw it: every view's valid, finite ``match_xyz_cad`` rows (M,3)
        float32, views in order (computed once per pool)."""
        xyz = np.concatenate([self.match_xyz_cad[v, :int(self.n_match[v])] for v in range(self.n_views)])
        return xyz[np.isfinite(xyz).all(axis=1)]

    def transform(self, v: int) -> Transform9D:
        """``T_cam_from_cad`` of view ``v``."""
        M = self.T_cam_from_cad[v]
        return Transform9D.rigid(M[:3, :3], M[:3, 3])


def _view_backgrounds(cfg: PoolConfig, n: int) -> np.ndarray:
    """(n,3) uint8 random background colours, one per view, from ``cfg.background_seed``."""
    return np.random.default_rng(cfg.background_seed).integers(0, 256, (n, 3), dtype=np.uint8)


def _clip_planes(mesh: Mesh, views, near: float, far: float) -> tuple[float, float]:
    """The configured near/far planes, widened only where they would clip the object.

    Every view camera sits at distance ``r`` from the box centre, so the object lies within
    ``r ± ½·diagonal``; a very small or very large CAD (other units) would otherwise render empty.
    """
    r = min(float(np.linalg.norm(v.eye_cad - mesh.center)) for v in views)
    half = 0.5 * float(np.linalg.norm(mesh.extents))
    if r - half <= near:
        near = max(0.5 * (r - half), 1e-4 * r) if r > half else 1e-4 * r
    if r + half >= far:
        far = 2.0 * (r + half)
    return near, far


def build_pool(mesh: Mesh, featurizer: DenseFeaturizer, cfg: PoolConfig | None = None,
               renderer: Renderer | None = None) -> RenderPool:
    """Render ``mesh``'s views, sample FPS points on each visible surface and featurise them.

    Each view is rendered over a random background colour (``cfg.background_seed``); the visible
    pixels' CAD-frame points (from the renderer's point map) are sampled by FPS (start point from
    the same seed) to ``n_select_points`` and ``n_match_points``; descriptors are read from one
    batched ``featurizer.feature_maps`` call over all views at those pixels. With
    ``cfg.crop_margin`` set, each view is featurised on the square crop around the object (as the
    aligner featurises an instance), resized back to the view size. ``renderer`` (of the
    views' size) is created when not given. A view seeing nothing gets zero valid points.
    """
    cfg = cfg or PoolConfig()
    views = view_cameras(mesh, cfg.views)
    size = cfg.views.size
    if renderer is None:
        renderer = Renderer(size, size)
    elif (renderer.width, renderer.height) != (size, size):
        raise InputError(f"build_pool: renderer is {renderer.width}x{renderer.height}, the views need {size}x{size}")
    backgrounds = _view_backgrounds(cfg, len(views))
    near, far = _clip_planes(mesh, views, cfg.views.near, cfg.views.far)
    images, pixel_sets, xyz_sets = [], [], []
    depths, cameras = [], []  # read by rgbn models only
    for view, bg in zip(views, backgrounds):
        out = renderer.render(view.camera, [(mesh, view.T_cam_from_cad)], background=tuple(int(c) for c in bg),
                              near=near, far=far)
        vs, us = np.nonzero(out.instance == 1)
        xyz = out.points_cad[vs, us].astype(np.float32)
        mat = fps(xyz, cfg.n_match_points, seed=cfg.background_seed)
        # FPS is greedy: with the same start point, the first k of a longer run are a k-point FPS
        sel = mat[: cfg.n_select_points] if cfg.n_select_points <= cfg.n_match_points else \
            fps(xyz, cfg.n_select_points, seed=cfg.background_seed)
        pix = np.stack([us, vs], axis=1).astype(np.float32)
        image, depth, camera = out.rgb, out.depth, view.camera
        if cfg.crop_margin is not None and len(us):
            # the same square crop around the object that the aligner takes around an instance
            x0, y0, side = square_crop_box(out.instance == 1, cfg.crop_margin)
            image = crop_padded(out.rgb, x0, y0, side)
            depth = crop_padded(out.depth, x0, y0, side)
            camera = view.camera.cropped(x0, y0, side, side)
            pix = pix - np.array([x0, y0], np.float32)
        images.append(image)
        depths.append(depth)
        cameras.append(camera)
        pixel_sets.append((pix[sel], pix[mat]))
        xyz_sets.append(xyz[mat])

    V, D = len(views), int(featurizer.dim)
    ns_max, nm_max = cfg.n_select_points, cfg.n_match_points
    select_desc = np.zeros((V, ns_max, D), np.float32)
    match_desc = np.zeros((V, nm_max, D), np.float32)
    match_xyz = np.full((V, nm_max, 3), np.nan, np.float32)
    n_select = np.zeros(V, np.int32)
    n_match = np.zeros(V, np.int32)
    with torch.no_grad():
        # crops differ in size, so featurise them one by one (exactly as featurize_points does)
        same_size = len({im.shape for im in images}) == 1
        fmaps = featurizer.feature_maps(np.stack(images), depths, cameras) if same_size else None
        for v, ((pix_s, pix_m), xyz) in enumerate(zip(pixel_sets, xyz_sets)):
            n_select[v], n_match[v] = len(pix_s), len(pix_m)
            if len(pix_s) + len(pix_m) == 0:
                continue
            fmap = fmaps[v] if fmaps is not None else featurizer.feature_maps(images[v], depths[v], cameras[v])[0]
            h, w = images[v].shape[:2]
            desc = sample_feature_map(fmap, np.concatenate([pix_s, pix_m]), w, h).cpu().numpy()
            # quantise once, here, so that save -> load gives back exactly these values
            desc = desc.astype(np.float16).astype(np.float32)
            select_desc[v, : len(pix_s)] = desc[: len(pix_s)]
            match_desc[v, : len(pix_m)] = desc[len(pix_s):]
            match_xyz[v, : len(pix_m)] = xyz
    T = np.stack([view.T_cam_from_cad.matrix() for view in views])
    return RenderPool(PoolKey.for_build(mesh, featurizer, cfg), select_desc, n_select, match_xyz, match_desc,
                      n_match, T)


def _pool_arrays(pool: RenderPool) -> dict[str, np.ndarray]:
    key_json = json.dumps(pool.key.to_dict(), sort_keys=True)
    return {
        "key": np.frombuffer(key_json.encode(), dtype=np.uint8),
        "counts": np.stack([pool.n_select, pool.n_match], axis=1).astype(np.int32),
        "desc": np.concatenate([pool.select_desc, pool.match_desc], axis=1).astype(np.float16),
        "match_xyz_cad": pool.match_xyz_cad.astype(np.float32),
        "T_cam_from_cad": pool.T_cam_from_cad.astype(np.float64),
    }


def save_pool(pool: RenderPool, path: str | os.PathLike) -> Path:
    """Write ``pool`` to ``path`` (uncompressed .npz) atomically; returns the path.

    The data goes to a temporary file in the same folder, is flushed to disk, then renamed over
    ``path``: an interrupted write leaves either the old file or none, never a partial one. The file
    gets the mode a plain ``open()`` would (``0o666 & ~umask``: 0o644 under umask 0o022), so a pool
    on a shared filesystem is readable by other users (``io.atomic_write``).
    """
    p = Path(path)
    if p.suffix != ".npz":
        raise InputError(f"render pool file {str(p)!r}: must end in .npz")
    p.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(p, fsync=True) as f:
        np.savez(f, **_pool_arrays(pool))
    return p


def load_pool(path: str | os.PathLike, expected: PoolKey | None = None) -> RenderPool:
    """Read a pool written by ``save_pool``.

    Raises ``InputError`` for a missing, corrupt or truncated file, and ``StaleCacheError`` naming
    what differs when ``expected`` is given and the file's key is not equal to it.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"render pool file {str(p)!r}: not found")
    try:
        with np.load(p, allow_pickle=False) as data:
            missing = [k for k in _MEMBERS if k not in data.files]
            if missing:
                raise InputError(f"render pool file {str(p)!r}: missing arrays {missing} (not a pool file)")
            arrays = {k: data[k] for k in _MEMBERS}
        key = PoolKey.from_dict(json.loads(arrays["key"].tobytes().decode()))
        counts, desc, xyz, T = arrays["counts"], arrays["desc"], arrays["match_xyz_cad"], arrays["T_cam_from_cad"]
        n_sel = desc.shape[1] - xyz.shape[1]
        if counts.ndim != 2 or counts.shape[1] != 2 or desc.ndim != 3 or n_sel < 0:
            raise ValueError(f"array shapes counts {counts.shape}, desc {desc.shape}, xyz {xyz.shape}")
    except InputError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, TypeError, json.JSONDecodeError,
            UnicodeDecodeError) as exc:
        raise InputError(f"render pool file {str(p)!r}: corrupt or truncated ({type(exc).__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if expected is not None and key != expected:
        diffs = key.differences(expected)
        raise StaleCacheError(f"render pool file {str(p)!r} is stale (file vs expected: {'; '.join(diffs)}); "
                              f"rebuild it")
    if key.version != POOL_FORMAT_VERSION:
        raise StaleCacheError(f"render pool file {str(p)!r}: format version {key.version}, this build reads "
                              f"{POOL_FORMAT_VERSION}; rebuild it")
    desc32 = torch.from_numpy(np.ascontiguousarray(desc)).float().numpy()  # ~10x numpy's f16 -> f32
    try:
        return RenderPool(key=key, select_desc=desc32[:, :n_sel], n_select=counts[:, 0].astype(np.int32),
                          match_xyz_cad=xyz.astype(np.float32, copy=False), match_desc=desc32[:, n_sel:],
                          n_match=counts[:, 1].astype(np.int32),
                          T_cam_from_cad=T.astype(np.float64, copy=False))
    except InputError as exc:
        raise InputError(f"render pool file {str(p)!r}: {exc}") from None


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/sufleca/pools``, or ``~/.cache/sufleca/pools`` (read at call time)."""
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "sufleca" / "pools"


class PoolCache:
    """Render pools of one featuriser and pool config, on disk under ``root`` and in memory.

    ``get(mesh)`` returns the pool, building and saving it on first use. Files are named
    ``<mesh_hash>-<hash of the rest of the key>.npz``, so pools of other models or settings sit
    beside each other; a file whose stored key disagrees with its name is refused
    (``StaleCacheError``), a corrupt one is rebuilt with a warning. Up to ``max_in_memory`` loaded
    pools are kept in memory (least recently used out first).
    """

    def __init__(self, root: str | os.PathLike, featurizer: DenseFeaturizer, cfg: PoolConfig | None = None, *,
                 renderer: Renderer | None = None, max_in_memory: int = 32) -> None:
        self.root = Path(root)
        # what killed builds left (an hour old at least: the folder may be shared by other machines)
        remove_stale_temporaries(self.root, min_age_s=STALE_TEMPORARY_S)
        self.featurizer = featurizer
        self.cfg = cfg or PoolConfig()
        self._renderer = renderer
        self.max_in_memory = int(max_in_memory)
        self._memory: collections.OrderedDict[PoolKey, RenderPool] = collections.OrderedDict()
        self.n_built = 0

    def key(self, mesh: Mesh) -> PoolKey:
        return PoolKey.for_build(mesh, self.featurizer, self.cfg)

    def path(self, mesh: Mesh) -> Path:
        return self.root / f"{self.key(mesh).file_stem()}.npz"

    def get(self, mesh: Mesh) -> RenderPool:
        key = self.key(mesh)
        pool = self._memory.get(key)
        if pool is not None:
            self._memory.move_to_end(key)
            return pool
        path = self.root / f"{key.file_stem()}.npz"
        pool = None
        if path.is_file():
            try:
                pool = load_pool(path, expected=key)
            except InputError as exc:  # corrupt or truncated (a StaleCacheError propagates)
                warnings.warn(f"{exc}; rebuilding it", stacklevel=2)
        if pool is None:
            if self._renderer is None:
                size = self.cfg.views.size
                self._renderer = Renderer(size, size)
            pool = build_pool(mesh, self.featurizer, self.cfg, self._renderer)
            save_pool(pool, path)
            self.n_built += 1
        self._memory[key] = pool
        while len(self._memory) > self.max_in_memory:
            self._memory.popitem(last=False)
        return pool


# -- building many pools into a folder (``sufleca pool build``) ---------------------------------

POOL_INDEX_VERSION = 1
POOL_INDEX_FILE = "index.json"


@dataclasses.dataclass(frozen=True)
class PoolBuildSpec:
    """What each worker of a pool build loads once (the feature model, on a device) and where it
    writes (the pools' folder, the meshes' up axis)."""

    model: str | None
    device: str
    up_axis: str
    out: str


@dataclasses.dataclass
class PoolBuilder:
    """One worker's state (``parallel.run_tasks``): the featuriser, a renderer, the spec."""

    spec: PoolBuildSpec
    featurizer: DenseFeaturizer
    renderer: Renderer | None = None


@dataclasses.dataclass(frozen=True)
class PoolBuildResult:
    """What ``build_pools`` did: per mesh path its index entry (``entries``) or its one-line error
    (``errors``), both in the order of the meshes given, and the index file written."""

    entries: dict[str, dict[str, Any]]
    errors: dict[str, str]
    index_path: Path
    out: Path


def open_pool_builder(spec: PoolBuildSpec) -> PoolBuilder:
    """Load the featuriser once per worker (one thread each in a worker among several)."""
    from .models.registry import load_featurizer
    from .parallel import in_worker, one_thread_per_worker

    if in_worker():
        one_thread_per_worker()
    return PoolBuilder(spec, load_featurizer(spec.model, device=spec.device))


def build_pool_file(builder: PoolBuilder, mesh_path: str) -> dict[str, Any]:
    """Load, build and save one CAD's pool with the worker's featuriser; returns its index entry."""
    from .render.mesh import load_mesh

    cfg = PoolConfig()
    if builder.renderer is None:
        builder.renderer = Renderer(cfg.views.size, cfg.views.size)
    t0 = time.perf_counter()
    up_axis = builder.spec.up_axis
    mesh = load_mesh(mesh_path, up_axis=up_axis)
    pool = build_pool(mesh, builder.featurizer, cfg, builder.renderer)
    path = save_pool(pool, Path(builder.spec.out) / f"{pool.key.file_stem()}.npz")
    return {"pool": path.name, "key": pool.key.to_dict(), "name": mesh.name, "up_axis": up_axis,
            "n_faces": int(mesh.faces.shape[0]), "n_views": pool.n_views,
            "n_select": pool.n_select.tolist(), "n_match": pool.n_match.tolist(),
            "build_s": round(time.perf_counter() - t0, 3)}


def write_pool_index(out: str | os.PathLike, entries: dict[str, dict[str, Any]]) -> Path:
    """Add ``entries`` (mesh path -> entry) to ``out/index.json`` (created when missing; an
    existing one that is not JSON is refused); returns its path."""
    path = Path(out) / POOL_INDEX_FILE
    index: dict[str, Any] = {"version": POOL_INDEX_VERSION, "pools": {}}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
            if isinstance(old, dict) and isinstance(old.get("pools"), dict):
                index["pools"].update(old["pools"])
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise InputError(f"index {str(path)!r}: exists but is not valid JSON; move it away") from None
    index["pools"].update(entries)
    return write_text_atomic(path, json.dumps(index, indent=2, sort_keys=True))


def build_pools(meshes: Sequence[str | os.PathLike], out: str | os.PathLike, *, model: str | None = None,
                device: str = "cpu", up_axis: str = "+y", workers: int = 1, ray: str | None = None,
                progress: bool = True) -> PoolBuildResult:
    """Build one render pool per CAD file of ``meshes`` into the folder ``out`` and record them in
    ``out/index.json`` (mesh path -> pool file, key, views and timings; updated, not replaced).

    Pools are named as ``PoolCache`` names them (``<mesh_hash>-<key>.npz``), so ``out`` can serve
    as an ``Aligner``'s pool cache. ``workers`` spawned processes or, with ``ray``, Ray actors each
    load the featuriser once (``sufleca.parallel``); the files do not depend on which ran them. A
    mesh that cannot be read is reported in ``errors`` (the others are built).
    """
    from tqdm import tqdm

    from .io import check_writable_dir
    from .models.registry import load_featurizer
    from .parallel import run_tasks
    from .render.mesh import UP_AXES

    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if up_axis not in UP_AXES:
        raise InputError(f"--up-axis {up_axis!r} not in {sorted(UP_AXES)}")
    paths = [str(Path(m).resolve()) for m in meshes]
    for m in paths:
        if not Path(m).is_file():
            raise InputError(f"mesh file {m!r}: not found")
    folder = check_writable_dir(out, "--out")
    load_featurizer(model, device=device)  # fail fast, here, on a bad model or device
    spec = PoolBuildSpec(model, device, up_axis, str(folder))
    entries: dict[str, dict[str, Any]] = {}
    errors: dict[str, str] = {}
    with tqdm(total=len(paths), desc="pool build", unit="cad", file=sys.stderr, disable=not progress) as bar:
        for m, entry, err in run_tasks(build_pool_file, paths, init=open_pool_builder, init_args=(spec,),
                                       workers=workers, ray=ray):
            if err is None:
                entries[m] = entry
            else:
                errors[m] = err
            bar.update(1)
    entries = {m: entries[m] for m in paths if m in entries}
    errors = {m: errors[m] for m in paths if m in errors}
    return PoolBuildResult(entries, errors, write_pool_index(folder, entries), folder)
