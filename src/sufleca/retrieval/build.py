"""Building a retrieval index: render and featurise every CAD of a library (``build_index``).

One task per CAD (``describe_cad``: ``templates.render_templates`` + ``index.describe_crops``), run
in this process, in spawned worker processes or on Ray actors (``sufleca.parallel``), each worker
loading the featuriser named by a ``FeaturizerSpec`` once. The descriptions are added in the order
of the sources, so the index does not depend on what ran the tasks. Dense patches stream to disk
(``PatchSink``) when the index is written to a folder; the folder appears atomically
(``index.temp_sibling`` / ``index.commit_dir``).
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..render.mesh import load_mesh, mesh_hash
from .index import (
    CadRecord,
    CadSource,
    IndexConfig,
    RetrievalIndex,
    commit_dir,
    describe_crops,
    index_key,
    require_rgb,
    temp_sibling,
)
from .templates import TemplateConfig, render_templates


@dataclasses.dataclass(frozen=True)
class FeaturizerSpec:
    """How a worker loads the featuriser of a parallel build: the feature model (name or path),
    the retrieval head (a path, ``"auto"`` or ``"none"``/None) and the torch device."""

    model: str | None
    head: str | None = "auto"
    device: str = "cpu"

    def load(self) -> Any:
        """``models.registry.load_featurizer`` + ``head.retrieval_featurizer``."""
        from ..models.registry import load_featurizer
        from .head import retrieval_featurizer

        return retrieval_featurizer(load_featurizer(self.model, device=self.device), self.head)


class PatchSink:
    """Collects float16 patch rows in memory or streams them into a file."""

    def __init__(self, dim: int, file: Path | None) -> None:
        self.dim = dim
        self.n = 0
        self._chunks: list[np.ndarray] = []
        self._fh = open(file, "wb") if file is not None else None  # noqa: SIM115 - closed by close()

    def add(self, rows: np.ndarray) -> int:
        start = self.n
        r = np.ascontiguousarray(rows, dtype=np.float16)
        if self._fh is not None:
            self._fh.write(r.tobytes())
        else:
            self._chunks.append(r)
        self.n += r.shape[0]
        return start

    def close(self) -> np.ndarray | None:
        """Finish: the in-memory rows (P,D), or None when they went to the file (closed here)."""
        if self._fh is not None:
            self._fh.close()
            return None
        return np.concatenate(self._chunks) if self._chunks else np.zeros((0, self.dim), np.float16)

    def abandon(self) -> None:
        """Close the file, if any, without finishing (a failed build)."""
        if self._fh is not None and not self._fh.closed:
            self._fh.close()


@dataclasses.dataclass(frozen=True)
class CadDescription:
    """What indexing one CAD yields: its mesh hash and, per kept template view, the view index,
    the patch descriptors (n,D) float16 and the pooled descriptor (D,) float32; or ``skip`` (why
    the CAD is not indexed)."""

    mesh_hash: str = ""
    views: tuple[int, ...] = ()
    patches: tuple[np.ndarray, ...] = ()
    pooled: tuple[np.ndarray, ...] = ()
    skip: str | None = None


def describe_cad(src: CadSource, featurizer, renderer, *, tcfg: TemplateConfig, icfg: IndexConfig,
                 skip_invalid: bool) -> CadDescription:
    """Render and featurise one CAD's templates (``render_templates`` + ``describe_crops``)."""
    try:
        mesh = src.mesh if src.mesh is not None else load_mesh(src.path, up_axis=src.up_axis)
    except InputError as exc:
        if not skip_invalid:
            raise
        return CadDescription(skip=str(exc))
    tset = render_templates(mesh, renderer, tcfg, int(featurizer.input_size))
    described = describe_crops(featurizer, tset.crops, tset.masks, config=icfg)
    keep = [(int(v), d, g) for v, (d, g) in zip(tset.views, described) if d.shape[0] > 0]
    if not keep:
        return CadDescription(skip="no template view shows the object")
    return CadDescription(mesh_hash(mesh), tuple(k[0] for k in keep),
                          tuple(np.ascontiguousarray(k[1], dtype=np.float16) for k in keep),
                          tuple(np.asarray(k[2], dtype=np.float32) for k in keep))


@dataclasses.dataclass
class IndexBuilder:
    """One worker's state (``parallel.run_tasks``): the featuriser, a renderer of the templates'
    side, the configs and whether unreadable meshes are skipped."""

    featurizer: Any
    renderer: Any
    template_config: TemplateConfig
    index_config: IndexConfig
    skip_invalid: bool


def _template_renderer(tcfg: TemplateConfig, featurizer) -> Any:
    from ..render.renderer import Renderer

    side = round(tcfg.render_scale * int(featurizer.input_size))
    return Renderer(side, side)


def open_index_builder(spec: FeaturizerSpec, tcfg: dict[str, Any], icfg: dict[str, Any],
                       skip_invalid: bool) -> IndexBuilder:
    """Load the featuriser and a renderer once per worker of a parallel build; one torch thread each."""
    from ..parallel import one_thread_per_worker

    one_thread_per_worker()
    feat = spec.load()
    t = TemplateConfig.from_dict(tcfg)
    return IndexBuilder(feat, _template_renderer(t, feat), t, IndexConfig.from_dict(icfg), bool(skip_invalid))


def _builder_here(featurizer, renderer, tcfg: TemplateConfig, icfg: IndexConfig, skip_invalid: bool) -> IndexBuilder:
    """The builder of a build in this process, from the given featuriser (and renderer, made when None)."""
    return IndexBuilder(featurizer, renderer if renderer is not None else _template_renderer(tcfg, featurizer),
                        tcfg, icfg, bool(skip_invalid))


def describe_task(builder: IndexBuilder, src: CadSource) -> CadDescription:
    """The ``parallel.run_tasks`` task of a build: ``describe_cad`` with the worker's state."""
    return describe_cad(src, builder.featurizer, builder.renderer, tcfg=builder.template_config,
                        icfg=builder.index_config, skip_invalid=builder.skip_invalid)


class _Assembly:
    """The arrays of an index being built, CAD by CAD (in the sources' order)."""

    def __init__(self, sink: PatchSink) -> None:
        self.sink = sink
        self.cads: list[CadRecord] = []
        self.skipped: list[dict[str, str]] = []
        self.pooled: list[np.ndarray] = []
        self.t_cad: list[int] = []
        self.t_view: list[int] = []
        self.p_start: list[int] = []
        self.p_count: list[int] = []

    def add(self, src: CadSource, d: CadDescription) -> None:
        if d.skip is not None:
            self.skipped.append({"cad_id": src.cad_id, "reason": d.skip})
            return
        row = len(self.cads)
        for v, pt, g in zip(d.views, d.patches, d.pooled):
            self.p_start.append(self.sink.add(pt))
            self.p_count.append(pt.shape[0])
            self.pooled.append(g)
            self.t_cad.append(row)
            self.t_view.append(v)
        self.cads.append(CadRecord(cad_id=src.cad_id, mesh_path=str(Path(src.path).resolve()) if src.path else None,
                                   category=src.category, mesh_hash=d.mesh_hash, n_templates=len(d.views)))

    def index(self, meta: dict[str, Any], patches: np.ndarray) -> RetrievalIndex:
        if not self.cads:
            raise InputError("retrieval index: no CAD could be indexed"
                             + (f" ({self.skipped[0]['cad_id']}: {self.skipped[0]['reason']})" if self.skipped
                                else ""))
        return RetrievalIndex(meta=meta, cads=self.cads, pooled=np.stack(self.pooled),
                              template_cad=np.asarray(self.t_cad), template_view=np.asarray(self.t_view),
                              patch_start=np.asarray(self.p_start), patch_count=np.asarray(self.p_count),
                              patches=patches, skipped=self.skipped)


def _checked_sources(sources: Iterable[CadSource]) -> list[CadSource]:
    src_list = list(sources)
    ids = [s.cad_id for s in src_list]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise InputError(f"cad_id {dup!r} appears more than once")
    return src_list


def _descriptions(src_list: Sequence[CadSource], featurizer, renderer, tcfg: TemplateConfig, icfg: IndexConfig, *,
                  skip_invalid: bool, workers: int, ray: str | None,
                  featurizer_spec: FeaturizerSpec | None) -> Iterator[CadDescription]:
    """Each source's ``CadDescription``, in the sources' order (``parallel.run_tasks``)."""
    from ..parallel import run_tasks

    if workers > 1 or ray is not None:
        items = [dataclasses.replace(s, mesh=None) if s.path else s for s in src_list]  # meshes travel by path
        init, init_args = open_index_builder, (featurizer_spec, tcfg.to_dict(), icfg.to_dict(), skip_invalid)
    else:
        items = list(src_list)
        init, init_args = _builder_here, (featurizer, renderer, tcfg, icfg, skip_invalid)
    for _, desc, err in run_tasks(describe_task, items, init=init, init_args=init_args, workers=workers, ray=ray,
                                  ordered=True):
        if err is not None:
            raise InputError(err)
        yield desc


def _index_meta(featurizer, tcfg: TemplateConfig, icfg: IndexConfig, t0: float) -> dict[str, Any]:
    size, dim = int(featurizer.input_size), int(featurizer.dim)
    meta = {"weights_hash": str(featurizer.weights_hash), "featurizer": type(featurizer).__name__,
            "input_size": size, "dim": dim, "key": index_key(featurizer.weights_hash, size, dim, template_config=tcfg, index_config=icfg),
            "template_config": tcfg.to_dict(), "index_config": icfg.to_dict(),
            "build_seconds": round(time.perf_counter() - t0, 3)}
    if getattr(featurizer, "head_path", None):  # a retrieval head loaded from a file (retrieval.head)
        from .head import head_reference

        meta["head_path"] = head_reference(featurizer.head_path)
    return meta


def build_index(sources: Iterable[CadSource], featurizer, template_config: TemplateConfig | None = None, *,
                index_config: IndexConfig | None = None, renderer=None, out: str | Path | None = None,
                progress: bool = True, skip_invalid: bool = False, workers: int = 1, ray: str | None = None,
                featurizer_spec: FeaturizerSpec | None = None) -> RetrievalIndex:
    """Render, featurise and index every CAD of ``sources``.

    featurizer: any ``DenseFeaturizer``. renderer: a ``Renderer`` of side
    ``round(template_config.render_scale * featurizer.input_size)`` (created when None). With
    ``out``, dense patches stream to disk and the finished index is written there atomically (and
    returned memory-mapped); without, it stays in memory (``save`` it later). ``skip_invalid``
    records CADs whose mesh cannot be loaded in ``index.skipped`` instead of raising; a CAD none of
    whose template renders shows the object is always skipped (and recorded).

    workers > 1 or ray (``sufleca.parallel``): one task per CAD in worker processes or Ray actors,
    each loading the featuriser named by ``featurizer_spec`` (it must be what ``featurizer`` is;
    required then); the results are added in ``sources`` order, so the index is the same as one
    process builds. Meshes travel to the workers by path.
    """
    tcfg = template_config or TemplateConfig()
    icfg = index_config or IndexConfig()
    if (workers > 1 or ray is not None) and featurizer_spec is None:
        raise InputError("build_index: workers > 1 or ray need featurizer_spec (model, head, device)")
    src_list = _checked_sources(sources)
    require_rgb(featurizer)
    tmp = temp_sibling(Path(out)) if out is not None else None
    t0 = time.perf_counter()
    sink = None
    try:
        sink = PatchSink(int(featurizer.dim), tmp / "patches.f16" if tmp is not None else None)
        assembly = _Assembly(sink)
        descriptions = _descriptions(src_list, featurizer, renderer, tcfg, icfg, skip_invalid=skip_invalid,
                                     workers=workers, ray=ray, featurizer_spec=featurizer_spec)
        from tqdm import tqdm

        for src, desc in zip(src_list, tqdm(descriptions, total=len(src_list), desc="index", unit="cad",
                                            disable=not progress)):
            assembly.add(src, desc)
        patches = sink.close()
        if patches is None:  # streamed to tmp/patches.f16
            patches = np.memmap(tmp / "patches.f16", dtype=np.float16, mode="r", shape=(sink.n, int(featurizer.dim))) \
                if sink.n else np.zeros((0, int(featurizer.dim)), np.float16)
        index = assembly.index(_index_meta(featurizer, tcfg, icfg, t0), patches)
        if tmp is None:
            return index
        index.meta["build_seconds"] = round(time.perf_counter() - t0, 3)
        index.write_into(tmp, patches_written=True)
        del index, patches
        commit_dir(tmp, Path(out))
        return RetrievalIndex.load(out)
    finally:
        if sink is not None:
            sink.abandon()
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
