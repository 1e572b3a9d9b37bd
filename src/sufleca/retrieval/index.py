"""The retrieval index: pooled and dense template descriptors of a CAD library, built, saved, loaded.

On disk an index is a folder::

    INDEX/manifest.json        format, key (featuriser weights hash, input size, dim, template and
                               index configs), the CADs (id, mesh path, category, mesh hash, template
                               count), the partitions and their ANN files; written last
    INDEX/pooled.npy           (N,D) float32 unit rows: one pooled descriptor per template
    INDEX/template_cad.npy     (N,) int32 row of each template's CAD in manifest["cads"]
    INDEX/template_view.npy    (N,) int16 view index (``templates.template_directions``)
    INDEX/patch_start.npy      (N,) int64 first row of each template's patches in patches.f16
    INDEX/patch_count.npy      (N,) int32 number of patches of each template
    INDEX/patches.f16          (P,D) float16 raw, C order: masked patch descriptors (memory-mapped)
    INDEX/ann_<k>.faiss        serialised faiss index of partition k (HNSW partitions only; exact
                               partitions are rebuilt from pooled.npy on load)

Writes are atomic: everything goes to a temporary sibling folder, which is renamed into place at
the end (an existing index at the path is replaced only then). An index is keyed by the
featuriser's ``weights_hash``, ``input_size`` and ``dim`` and by the template and index configs;
``check_featurizer`` / ``load(..., featurizer=...)`` refuse a mismatch with ``StaleCacheError``.

Partitions: one per category (CADs without a category form the partition ``None``); the category
gate searches only the named partitions, and an ungated query searches all and merges.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import ConfigBase
from ..errors import ConfigError, InputError, StaleCacheError, SuflecaError
from ..render.mesh import Mesh
from ..resume import remove_stale_temporaries
from .ann import ANN_KINDS, AnnIndex, brute_force
from .pooling import gem_pool, masked_patch_descriptors, patch_positions
from .templates import TemplateConfig

FORMAT = "sufleca-retrieval-index"
FORMAT_VERSION = 1
MESH_EXTENSIONS = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")


@dataclasses.dataclass(frozen=True)
class IndexConfig(ConfigBase):
    """How template descriptors are extracted, pooled and indexed (part of the cache key, except the
    search-time ``ef_search``, which is not stored in the descriptors)."""

    pool_p: float = 3.0  # generalised-mean exponent (1 = masked mean, the release's choice)
    min_coverage: float = 0.5  # a patch is on the object when the mask covers this fraction of it
    max_patches: int = 256  # dense patch descriptors kept per template (FPS over grid positions)
    ann: str = "auto"  # "auto": exact up to exact_max vectors per partition, HNSW above
    exact_max: int = 200_000
    hnsw_m: int = 16  # HNSW links per node (faiss IndexHNSWFlat, inner product)
    hnsw_ef_construction: int = 100
    batch_size: int = 16  # template crops per featuriser call

    def __post_init__(self) -> None:
        n = type(self).__name__
        if not (np.isfinite(self.pool_p) and self.pool_p >= 1):
            raise ConfigError(f"{n}.pool_p={self.pool_p!r}: must be a finite number >= 1")
        if not 0 < self.min_coverage <= 1:
            raise ConfigError(f"{n}.min_coverage={self.min_coverage!r}: must be in (0, 1]")
        if self.max_patches < 1:
            raise ConfigError(f"{n}.max_patches={self.max_patches!r}: must be >= 1")
        if self.ann not in ANN_KINDS:
            raise ConfigError(f"{n}.ann={self.ann!r}: must be one of {ANN_KINDS}")
        if self.exact_max < 0 or self.hnsw_m < 2 or self.hnsw_ef_construction < 1 or self.batch_size < 1:
            raise ConfigError(f"{n}: exact_max >= 0, hnsw_m >= 2, hnsw_ef_construction >= 1 and "
                              f"batch_size >= 1 are required")

    def key_dict(self) -> dict[str, Any]:
        """The fields that change the stored descriptors or ANN graphs (``batch_size`` does not)."""
        d = self.to_dict()
        d.pop("batch_size")
        return d


@dataclasses.dataclass(frozen=True)
class CadSource:
    """One CAD to index: an id unique in the library, a mesh (or the path to load it from), an
    optional category (the search gate); ``up_axis`` is used when the mesh is loaded from ``path``."""

    cad_id: str
    path: str | None = None
    mesh: Mesh | None = None
    category: str | None = None
    up_axis: str = "+y"

    def __post_init__(self) -> None:
        if not isinstance(self.cad_id, str) or not self.cad_id:
            raise InputError(f"cad_id: expected a non-empty string, got {self.cad_id!r}")
        if self.mesh is None and self.path is None:
            raise InputError(f"CAD {self.cad_id!r}: needs a mesh or a path")
        if self.category is not None and (not isinstance(self.category, str) or not self.category):
            raise InputError(f"CAD {self.cad_id!r}: category must be a non-empty string or None")


@dataclasses.dataclass(frozen=True)
class CadRecord:
    """An indexed CAD: ``mesh_path`` is absolute (None for in-memory meshes)."""

    cad_id: str
    mesh_path: str | None
    category: str | None
    mesh_hash: str
    n_templates: int


def _read_category_map(path: str | os.PathLike) -> dict[str, str]:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"categories map {str(p)!r}: no such file")
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"categories map {str(p)!r}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not all(isinstance(k, str) and isinstance(v, str) and v
                                             for k, v in data.items()):
        raise InputError(f"categories map {str(p)!r}: expected a JSON object of string -> non-empty string")
    return data


def discover_cads(mesh_dirs: Sequence[str | os.PathLike], categories: Mapping[str, str] | str | os.PathLike | None = None,
                  up_axis: str = "+y") -> list[CadSource]:
    """Every mesh file under ``mesh_dirs`` (recursively, sorted), as ``CadSource``s.

    ``cad_id`` is the file's path relative to its directory, without extension, in POSIX form
    (prefixed by the directory's name when several directories are given). Category, first match:
    ``categories[cad_id]``, ``categories[relative path with extension]``, ``categories[file stem]``;
    else the first folder of the relative path, itself mapped through ``categories`` when listed
    there (e.g. a ShapeNet synset id -> "chair"); a file directly in the directory has none.
    ``categories`` is a mapping or the path of a JSON object file; ``up_axis`` is every mesh's.
    """
    cmap: Mapping[str, str] = {}
    if categories is not None:
        cmap = _read_category_map(categories) if isinstance(categories, (str, os.PathLike)) else dict(categories)
    out: list[CadSource] = []
    seen: dict[str, str] = {}
    for d in mesh_dirs:
        root = Path(d)
        if not root.is_dir():
            raise InputError(f"mesh directory {str(root)!r}: not a directory")
        files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)
        for f in files:
            rel = f.relative_to(root)
            cad_id = rel.with_suffix("").as_posix()
            if len(mesh_dirs) > 1:
                cad_id = f"{root.resolve().name}/{cad_id}"
            if cad_id in seen:
                raise InputError(f"CAD id {cad_id!r} is given by both {seen[cad_id]!r} and {str(f)!r}")
            seen[cad_id] = str(f)
            cat = cmap.get(cad_id) or cmap.get(rel.as_posix()) or cmap.get(f.stem)
            if cat is None and len(rel.parts) > 1:
                cat = cmap.get(rel.parts[0], rel.parts[0])
            out.append(CadSource(cad_id=cad_id, path=str(f.resolve()), category=cat, up_axis=up_axis))
    if not out:
        raise InputError(f"no mesh files ({', '.join(MESH_EXTENSIONS)}) under {', '.join(map(str, mesh_dirs))}")
    return out


def index_key(weights_hash: str, input_size: int, dim: int, *, template_config: TemplateConfig,
              index_config: IndexConfig) -> str:
    """16-hex-digit key of an index: the featuriser's weights hash, input size and dim, the template
    config and the descriptor-changing fields of the index config."""
    blob = json.dumps({"weights_hash": weights_hash, "input_size": int(input_size), "dim": int(dim),
                       "templates": template_config.to_dict(), "index": index_config.key_dict()},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def require_rgb(featurizer) -> None:
    """Retrieval featurises RGB templates and queries only (a query need not come with depth):
    an ``rgbn`` feature model is refused in one line."""
    if getattr(featurizer, "inputs", "rgb") != "rgb":
        raise InputError(f"retrieval: the feature model ({featurizer.weights_hash}) reads depth (inputs "
                         f"{featurizer.inputs!r}); retrieval reads RGB only: use an rgb model (--model default)")


def describe_crops(featurizer, crops: np.ndarray, masks: Sequence[np.ndarray], *, config: IndexConfig,
                   max_patches: int | None = None, positions: bool = False) -> list[tuple[np.ndarray, ...]]:
    """Featurise object crops and extract (patch descriptors (n,D) float32, pooled (D,) float32) each.

    crops: (B,S,S,3) uint8 at the featuriser's input size; masks: B crop masks (any square size).
    ``max_patches`` defaults to ``config.max_patches``. An empty mask gives an (0,D) / zero pair.
    ``positions`` adds a third entry: the patches' centres (n,2) float32 (x, y) in crop units,
    in [-0.5, 0.5] (``pooling.patch_positions``).
    """
    require_rgb(featurizer)
    cap = config.max_patches if max_patches is None else max_patches
    out: list[tuple[np.ndarray, ...]] = []
    for b0 in range(0, len(crops), config.batch_size):
        with torch.no_grad():
            fmaps = featurizer.feature_maps(np.ascontiguousarray(crops[b0:b0 + config.batch_size]))
        fm = fmaps.detach().float().cpu().numpy()
        for j in range(fm.shape[0]):
            desc, rc = masked_patch_descriptors(fm[j], masks[b0 + j], config.min_coverage, cap)
            pooled = gem_pool(desc, config.pool_p) if desc.shape[0] else np.zeros(fm.shape[1], np.float32)
            if positions:
                out.append((desc, pooled, patch_positions(rc, fm.shape[2:])))
            else:
                out.append((desc, pooled))
    return out


class RetrievalIndex:
    """Pooled + dense template descriptors of a CAD library with per-category ANN partitions.

    Build with ``build.build_index``, persist with ``save``, reopen with
    ``load``. Arrays: ``pooled`` (N,D) float32; ``template_cad`` (N,) int32; ``template_view`` (N,)
    int16; ``patch_start`` (N,) int64; ``patch_count`` (N,) int32; ``patches`` (P,D) float16
    (possibly a read-only memory map).
    """

    def __init__(self, *, meta: Mapping[str, Any], cads: Sequence[CadRecord], pooled: np.ndarray,
                 template_cad: np.ndarray, template_view: np.ndarray, patch_start: np.ndarray,
                 patch_count: np.ndarray, patches: np.ndarray, ann: Mapping[str | None, AnnIndex] | None = None,
                 skipped: Sequence[Mapping[str, str]] = ()) -> None:
        self.meta = dict(meta)
        self.cads = list(cads)
        self.pooled = np.ascontiguousarray(pooled, dtype=np.float32)
        self.template_cad = np.asarray(template_cad, dtype=np.int32)
        self.template_view = np.asarray(template_view, dtype=np.int16)
        self.patch_start = np.asarray(patch_start, dtype=np.int64)
        self.patch_count = np.asarray(patch_count, dtype=np.int32)
        self.patches = patches
        self.skipped = [dict(s) for s in skipped]
        n = self.pooled.shape[0]
        for name in ("template_cad", "template_view", "patch_start", "patch_count"):
            if getattr(self, name).shape != (n,):
                raise InputError(f"index: {name} has shape {getattr(self, name).shape}, expected ({n},)")
        if n and (self.template_cad.min() < 0 or self.template_cad.max() >= len(self.cads)):
            raise InputError("index: template_cad refers to CADs outside the CAD list")
        if n and int((self.patch_start + self.patch_count).max()) > self.patches.shape[0]:
            raise InputError("index: patch ranges run past the stored patches")
        self.template_config = TemplateConfig.from_dict(self.meta["template_config"])
        self.index_config = IndexConfig.from_dict(self.meta["index_config"])
        cats = sorted({c.category for c in self.cads}, key=lambda c: (c is not None, c or ""))
        code = {c: k for k, c in enumerate(cats)}
        cad_code = np.array([code[c.category] for c in self.cads], dtype=np.int64)
        tmpl_code = cad_code[self.template_cad] if n else np.zeros(0, np.int64)
        self._partition_ids: dict[str | None, np.ndarray] = {
            c: np.flatnonzero(tmpl_code == k).astype(np.int64) for k, c in enumerate(cats)}
        self._ann: dict[str | None, AnnIndex] = dict(ann or {})
        for cat, ids in self._partition_ids.items():
            if cat not in self._ann and ids.size:
                self._ann[cat] = self._build_ann(self.pooled[ids])

    # -- properties ---------------------------------------------------------------------------
    @property
    def weights_hash(self) -> str:
        return str(self.meta["weights_hash"])

    @property
    def input_size(self) -> int:
        return int(self.meta["input_size"])

    @property
    def dim(self) -> int:
        return int(self.meta["dim"])

    @property
    def key(self) -> str:
        return str(self.meta["key"])

    @property
    def n_cads(self) -> int:
        return len(self.cads)

    @property
    def n_templates(self) -> int:
        return int(self.pooled.shape[0])

    @property
    def categories(self) -> list[str | None]:
        """The partitions' categories (``None``: CADs without a category)."""
        return list(self._partition_ids)

    def partition_size(self, category: str | None) -> int:
        """Number of templates of the partition ``category``."""
        return int(self._partition_ids[category].size)

    def ann_kind(self, category: str | None) -> str:
        return self._ann[category].kind

    def _build_ann(self, vectors: np.ndarray) -> AnnIndex:
        c = self.index_config
        return AnnIndex.build(vectors, kind=c.ann, exact_max=c.exact_max, hnsw_m=c.hnsw_m,
                              ef_construction=c.hnsw_ef_construction)

    # -- key checks ---------------------------------------------------------------------------
    def check_featurizer(self, featurizer) -> None:
        """Raise ``StaleCacheError`` unless ``featurizer`` is the one this index was built with."""
        got = (str(featurizer.weights_hash), int(featurizer.input_size), int(featurizer.dim))
        want = (self.weights_hash, self.input_size, self.dim)
        if got != want:
            raise StaleCacheError(
                f"retrieval index {self.meta.get('path') or '(in memory)'} was built with weights "
                f"{want[0][:12]} (input {want[1]}, dim {want[2]}), the featuriser has {got[0][:12]} "
                f"(input {got[1]}, dim {got[2]}): rebuild it with `sufleca index build`")

    def check_configs(self, template_config: TemplateConfig | None = None,
                      index_config: IndexConfig | None = None) -> None:
        """Raise ``StaleCacheError`` when a given config differs from the one the index was built with."""
        if template_config is not None and template_config.to_dict() != self.template_config.to_dict():
            raise StaleCacheError(f"retrieval index {self.meta.get('path') or '(in memory)'}: built with another "
                                  f"template config ({self.template_config.config_hash()} != "
                                  f"{template_config.config_hash()})")
        if index_config is not None and index_config.key_dict() != self.index_config.key_dict():
            raise StaleCacheError(f"retrieval index {self.meta.get('path') or '(in memory)'}: built with another "
                                  f"index config")

    # -- access -------------------------------------------------------------------------------
    def template_patches(self, template: int) -> np.ndarray:
        """(n,D) float16 patch descriptors of template row ``template``."""
        s, n = int(self.patch_start[template]), int(self.patch_count[template])
        return np.asarray(self.patches[s:s + n])

    def resolve_categories(self, category: str | Sequence[str] | None) -> list[str | None]:
        """The partitions a category gate selects; ``None`` selects all. Unknown names raise
        ``InputError`` listing the known ones."""
        if category is None:
            return self.categories
        names = [category] if isinstance(category, str) else list(category)
        known = [c for c in self.categories if c is not None]
        bad = [c for c in names if c not in self._partition_ids or c is None]
        if bad or not names:
            raise InputError(f"category {bad[0] if bad else names!r}: not in the index; known categories: "
                             f"{', '.join(known) if known else '(none: the index has no categories)'}")
        return list(dict.fromkeys(names))

    def coarse_search(self, query: np.ndarray, k: int, *, category: str | Sequence[str] | None = None,
                      exact: bool = False, ef_search: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` templates by inner product with the pooled ``query`` (D,) within the gate.

        ``exact=True`` is the brute-force reference (numpy, every selected template). Returns
        ``(scores (k',) float32 descending, template rows (k',) int64)``; ties go to the smaller row.
        """
        q = np.asarray(query, dtype=np.float32).reshape(1, -1)
        if q.shape[1] != self.dim:
            raise InputError(f"query: dimension {q.shape[1]} != index dimension {self.dim}")
        scores, rows = [], []
        for cat in self.resolve_categories(category):
            ids = self._partition_ids[cat]
            if ids.size == 0:
                continue
            if exact:
                s, local = brute_force(self.pooled[ids], q, k)
            else:
                s, local = self._ann[cat].search(q, k, ef_search=ef_search)
            ok = local[0] >= 0
            scores.append(s[0][ok])
            rows.append(ids[local[0][ok]])
        if not scores:
            return np.zeros(0, np.float32), np.zeros(0, np.int64)
        s = np.concatenate(scores)
        r = np.concatenate(rows)
        order = np.lexsort((r, -s))[:k]
        return s[order].astype(np.float32), r[order]

    # -- persistence --------------------------------------------------------------------------
    def _manifest(self, partitions: list[dict[str, Any]]) -> dict[str, Any]:
        m = {k: v for k, v in self.meta.items() if k != "path"}
        m.update({"format": FORMAT, "format_version": FORMAT_VERSION, "n_cads": self.n_cads,
                  "n_templates": self.n_templates, "n_patches": int(self.patches.shape[0]),
                  "cads": [dataclasses.asdict(c) for c in self.cads], "skipped": self.skipped,
                  "partitions": partitions})
        return m

    def write_into(self, tmp: Path, *, patches_written: bool = False) -> None:
        """Write the index's files into the folder ``tmp`` (``patches_written``: its patches.f16 is
        there already), the manifest last and flushed to disk."""
        if not patches_written:
            with open(tmp / "patches.f16", "wb") as fh:
                P = self.patches.shape[0]
                step = 1 << 18
                fh.writelines(np.ascontiguousarray(self.patches[s:s + step], dtype=np.float16).tobytes() for s in range(0, P, step))
        np.save(tmp / "pooled.npy", self.pooled)
        np.save(tmp / "template_cad.npy", self.template_cad)
        np.save(tmp / "template_view.npy", self.template_view)
        np.save(tmp / "patch_start.npy", self.patch_start)
        np.save(tmp / "patch_count.npy", self.patch_count)
        partitions = []
        for k, (cat, ids) in enumerate(self._partition_ids.items()):
            entry: dict[str, Any] = {"category": cat, "n_templates": int(ids.size), "kind": None, "file": None}
            if cat in self._ann:
                ann = self._ann[cat]
                entry["kind"] = ann.kind
                if ann.kind == "hnsw":
                    entry["file"] = f"ann_{k}.faiss"
                    ann.to_bytes().tofile(tmp / entry["file"])
            partitions.append(entry)
        manifest = self._manifest(partitions)
        with open(tmp / "manifest.json", "w") as fh:
            json.dump(manifest, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())

    def save(self, path: str | os.PathLike) -> Path:
        """Write the index folder at ``path`` atomically (replacing an index already there)."""
        target = Path(path)
        tmp = temp_sibling(target)
        try:
            self.write_into(tmp)
            commit_dir(tmp, target)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        self.meta["path"] = str(target)
        return target

    @classmethod
    def load(cls, path: str | os.PathLike, featurizer=None, *, template_config: TemplateConfig | None = None,
             index_config: IndexConfig | None = None, mmap: bool = True) -> RetrievalIndex:
        """Open the index folder ``path``; with ``featurizer`` / configs given, refuse a stale index
        (``StaleCacheError``). ``mmap`` memory-maps the dense patches instead of reading them."""
        root = Path(path)
        mpath = root / "manifest.json"
        if not mpath.is_file():
            raise InputError(f"retrieval index {str(root)!r}: no manifest.json (not an index folder)")
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(f"retrieval index {str(root)!r}: unreadable manifest ({exc})") from None
        if manifest.get("format") != FORMAT:
            raise InputError(f"retrieval index {str(root)!r}: format {manifest.get('format')!r} is not {FORMAT!r}")
        if manifest.get("format_version") != FORMAT_VERSION:
            raise StaleCacheError(f"retrieval index {str(root)!r}: format version {manifest.get('format_version')} "
                                  f"!= {FORMAT_VERSION}; rebuild it")
        try:
            arrays = {name: np.load(root / f"{name}.npy") for name in
                      ("pooled", "template_cad", "template_view", "patch_start", "patch_count")}
        except (OSError, ValueError) as exc:
            raise InputError(f"retrieval index {str(root)!r}: unreadable array ({exc})") from None
        P, D = int(manifest["n_patches"]), int(manifest["dim"])
        pfile = root / "patches.f16"
        if not pfile.is_file() or pfile.stat().st_size != P * D * 2:
            raise InputError(f"retrieval index {str(root)!r}: patches.f16 missing or not {P}x{D} float16")
        if P == 0:
            patches = np.zeros((0, D), np.float16)
        elif mmap:
            patches = np.memmap(pfile, dtype=np.float16, mode="r", shape=(P, D))
        else:
            patches = np.fromfile(pfile, dtype=np.float16).reshape(P, D)
        cads = [CadRecord(**c) for c in manifest["cads"]]
        ann: dict[str | None, AnnIndex] = {}
        for entry in manifest["partitions"]:
            if entry.get("file"):
                f = root / entry["file"]
                if not f.is_file():
                    raise InputError(f"retrieval index {str(root)!r}: missing {entry['file']}")
                ann[entry["category"]] = AnnIndex.from_bytes(np.fromfile(f, dtype=np.uint8), kind=entry["kind"])
        try:
            meta = {k: manifest[k] for k in ("weights_hash", "featurizer", "input_size", "dim", "key",
                                              "template_config", "index_config", "build_seconds")}
            key = index_key(meta["weights_hash"], meta["input_size"], meta["dim"],
                            template_config=TemplateConfig.from_dict(meta["template_config"]),
                            index_config=IndexConfig.from_dict(meta["index_config"]))
        except (KeyError, TypeError, SuflecaError) as exc:
            raise InputError(f"retrieval index {str(root)!r}: incomplete or invalid manifest ({exc})") from None
        if key != meta["key"]:
            raise StaleCacheError(f"retrieval index {str(root)!r}: its key {meta['key']} does not match its "
                                  f"recorded configs ({key}); rebuild it")
        if manifest.get("head_path"):
            meta["head_path"] = str(manifest["head_path"])
        meta["path"] = str(root)
        index = cls(meta=meta, cads=cads, ann=ann, skipped=manifest.get("skipped", []), patches=patches,
                    **arrays)
        if featurizer is not None:
            index.check_featurizer(featurizer)
        index.check_configs(template_config, index_config)
        return index


def load_index(path: str | os.PathLike, featurizer=None, *, template_config: TemplateConfig | None = None,
               index_config: IndexConfig | None = None, mmap: bool = True) -> RetrievalIndex:
    """``RetrievalIndex.load``: open an index folder, refusing a stale one when ``featurizer`` (or a
    config) is given."""
    return RetrievalIndex.load(path, featurizer, template_config=template_config, index_config=index_config, mmap=mmap)


def temp_sibling(target: Path) -> Path:
    """A new temporary folder beside ``target`` (``.<name>.tmp-<pid>-<tag>``), after removing what
    killed writers left there."""
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target.parent, prefix=f".{target.name}.")  # what a killed build left
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    return tmp


def commit_dir(tmp: Path, target: Path) -> None:
    """Rename ``tmp`` to ``target``; an existing ``target`` must be an index folder (replaced)."""
    if target.exists():
        if not (target / "manifest.json").is_file() and not (target.is_dir() and not any(target.iterdir())):
            raise InputError(f"{str(target)!r} exists and is not a retrieval index; not overwriting it")
        old = target.parent / f".{target.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, target)
