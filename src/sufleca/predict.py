"""Align every detection of every frame of a ScanNet25k-layout dataset into one predictions CSV.

One task per frame: read the frame, align each detection's CAD to its mask, convert the poses to the
world (scan) frame, and write the frame's rows to ``OUT.parts/<scene>__<frame>.csv`` through a
temporary file renamed into place (``sufleca.resume``: each part ends with its row count, the
frame's detection count and a checksum). ``OUT.parts/run.json`` records the settings that make the
rows (data root, depth, CAD folder, scene filter, model file hash, config hash, retrieval index and
K, row format, the depth model when ``sufleca depth estimate`` wrote ``finetuned_depth/``); a rerun
with other settings is refused in one line (``restart=True`` starts over).
A rerun redoes every frame whose part is missing or does not verify (one line each), so a killed run
loses at most the frames in flight; a lock stops a second concurrent run on the same ``OUT``. At
the end the parts are merged, sorted by (scene, frame, instance), into ``OUT`` (again through a
temporary file). Each worker (a local process or a Ray actor, ``sufleca.parallel``) loads the model
once and keeps its render pools, which live in one cache folder shared by the run (on a cluster: a
shared filesystem). The rows do not depend on how many workers ran them, nor on what ran them.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from .config import DEFAULT_VERIFY_TOP
from .errors import InputError
from .io import file_sha256
from .resume import RunFolder, write_csv_atomic, write_part

# What a row means; bump when a change of code changes the rows (parts of another format are refused).
ROW_FORMAT = 3
COLUMNS = ("id_scan", "frame", "instance", "objectCategory", "alignedModelId", "tx", "ty", "tz", "qw", "qx", "qy",
           "qz", "sx", "sy", "sz", "object_score", "fit_score", "confident", "verify_score", "status")

def part_name(scene: str, frame: str) -> str:
    return f"{scene}__{frame}.csv"


@dataclasses.dataclass(frozen=True)
class RetrieveSpec:
    """``--retrieve``: the index folder, K (``--verify-top``), whether only detections whose CAD file
    is missing retrieve."""

    index: str
    k: int
    only_missing: bool


@dataclasses.dataclass(frozen=True)
class DataSpec:
    """Where a worker reads the dataset from (``ScanNet25k``'s arguments)."""

    root: str
    depth: str
    cad_root: str | None
    val_scenes: bool

    def open(self) -> Any:
        from .data.scannet25k import ScanNet25k

        return ScanNet25k(self.root, self.depth, self.cad_root, self.val_scenes)


@dataclasses.dataclass(frozen=True)
class WorkerSpec:
    """What each worker of a run loads once: the model, the device, the pool cache folder, the
    aligner config, the retrieval index (or None), the dataset and the parts folder it writes to."""

    model: str | None
    device: str
    pool_cache: str
    config: dict[str, Any] | None
    retrieve: RetrieveSpec | None
    data: DataSpec
    parts: str


@dataclasses.dataclass
class FrameWorker:
    """One worker's state (``parallel.run_tasks``): its ``Aligner``, retrieval (or None), dataset
    and parts folder.

    With ``order`` (the frames it will run, in that order: a run in this process), it plans the
    next frame (``plan_frame``: reading it, lifting, sampling and featurising its instances) in a
    second thread while it finishes the current one (matching, fitting, rendering), so both cores
    work; the rows are the same either way. ``close`` ends that thread."""

    aligner: Any
    retrieval: Retrieval | None
    data: Any
    parts: Path
    order: Sequence[int] | None = None
    _next: dict[int, int] = dataclasses.field(default_factory=dict)
    _pending: dict[int, Any] = dataclasses.field(default_factory=dict)
    _executor: Any = None

    def __post_init__(self) -> None:
        if self.order is not None and len(self.order) > 1:
            from concurrent.futures import ThreadPoolExecutor

            self._next = dict(zip(self.order[:-1], self.order[1:]))
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="sufleca-plan")

    def plan(self, index: int) -> FramePlan:
        """Frame ``index``'s plan (the one made ahead, else made now), with the next frame's started."""
        pending = self._pending.pop(index, None)
        nxt = self._next.get(index)
        if nxt is not None and self._executor is not None:
            self._pending[nxt] = self._executor.submit(plan_frame, self.data, self.data.frames[nxt], self.aligner,
                                                       self.retrieval)
        if pending is not None:
            return pending.result()  # an error of its planning is raised here, as without the thread
        return plan_frame(self.data, self.data.frames[index], self.aligner, self.retrieval)

    def close(self) -> None:
        """Stop planning ahead: cancel what has not started, wait for what has."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        self._pending.clear()


def open_worker(spec: WorkerSpec, data: Any = None, order: Sequence[int] | None = None) -> FrameWorker:
    """Load the model and make the worker's ``Aligner`` (once per worker); with ``spec.retrieve``
    also open the retrieval index. ``data``: the dataset already read (in this process; else it is
    read here); ``order``: the frames this worker runs, in order, to plan each next one ahead
    (``FrameWorker``)."""
    from .config import AlignerConfig
    from .parallel import in_worker, one_thread_per_worker
    from .pipeline import Aligner

    if in_worker():  # a worker among several
        one_thread_per_worker()
    cfg = AlignerConfig.from_dict(spec.config or {})
    aligner = Aligner(cfg, model=spec.model, pool_cache=spec.pool_cache, device=spec.device)
    retrieval = None
    if spec.retrieve is not None:
        from .retrieval.open import open_index

        index, feat = open_index(spec.retrieve.index, aligner.model)
        retrieval = Retrieval(index, feat, int(spec.retrieve.k), bool(spec.retrieve.only_missing))
    return FrameWorker(aligner, retrieval, data if data is not None else spec.data.open(), Path(spec.parts),
                       order)


@dataclasses.dataclass
class Retrieval:
    """``--retrieve``: the index and the featuriser that reads it, K (``--verify-top``), whether
    only detections whose CAD file is missing retrieve, and the meshes loaded so far."""

    index: Any
    featurizer: Any
    k: int
    only_missing: bool
    meshes: dict = dataclasses.field(default_factory=dict)


def cad_ids(cad_id: str, category: str | None) -> tuple[str, str]:
    """(catid, model id) of an index CAD: ``<catid>/<model_id>/...`` for an index built from a
    ShapeNet-layout folder, else (its category, its id)."""
    parts = cad_id.split("/")
    if len(parts) >= 2 and parts[0].isdigit():
        return parts[0], parts[1]
    return category or "", cad_id


@dataclasses.dataclass
class FramePlan:
    """One frame read and its detections sorted (``plan_frame``), ready for ``finish_frame``.

    skipped: the status of a frame the authors skip (``SkippedFrame``; then nothing else is set);
    frame: the ``LoadedFrame``; fixed: detection index -> the status of a detection that is not
    aligned (other class, empty mask, CAD file missing); to_retrieve: (detection, mask) of the
    detections whose CAD is retrieved; dets, cads: the detections aligned with their own CAD files
    and those files; prepared: their ``Aligner.prepare_many`` result (None when there are none)."""

    ref: Any
    skipped: str | None = None
    frame: Any = None
    fixed: dict[int, str] = dataclasses.field(default_factory=dict)
    to_retrieve: list[tuple[Any, Any]] = dataclasses.field(default_factory=list)
    dets: list[Any] = dataclasses.field(default_factory=list)
    cads: list[Path] = dataclasses.field(default_factory=list)
    prepared: Any = None


def plan_frame(data: Any, ref: Any, aligner: Any, retrieval: Retrieval | None = None) -> FramePlan:
    """Read frame ``ref`` of ``data``, sort its detections (``frame_rows``) and run the aligner's
    steps that need no CAD (``Aligner.prepare_many``) on those aligned with their own CAD. Renders
    nothing, so it may run in a thread while another frame is finished (``FrameWorker``)."""
    from .data.dataset import CATID_TO_CLASS
    from .data.scannet25k import SkippedFrame

    try:
        frame = data.load(ref)
    except SkippedFrame as skip:
        return FramePlan(ref, skipped=skip.status)
    plan = FramePlan(ref, frame=frame)
    masks = []
    for det in ref.detections:
        mask = frame.labels == det.index
        path = data.cad_path(det)
        if det.catid not in CATID_TO_CLASS:
            plan.fixed[det.index] = "other_category"
        elif not mask.any():
            plan.fixed[det.index] = "no_mask"
        elif retrieval is not None and (not retrieval.only_missing or not path.is_file()):
            plan.to_retrieve.append((det, mask))
        elif not path.is_file():
            plan.fixed[det.index] = "cad_missing"
        else:
            masks.append(mask)
            plan.cads.append(path)  # the Aligner loads each CAD file once and keeps it
            plan.dets.append(det)
    if plan.dets:
        plan.prepared = aligner.prepare_many(frame.image, frame.depth, frame.camera, masks=masks,
                                             detection_scores=[d.object_score for d in plan.dets])
    return plan


def finish_frame(plan: FramePlan, aligner: Any, retrieval: Retrieval | None = None) -> list[list[str]]:
    """The CSV rows of a planned frame (``frame_rows``): its alignments and retrievals done."""
    from .geometry.transforms import compose, quat_from_matrix

    ref, frame = plan.ref, plan.frame
    if plan.skipped is not None:
        return [[ref.scene, ref.frame, str(d.index), d.catid, d.model_id] + [""] * 10
                + [repr(d.object_score), "", "", "", plan.skipped] for d in ref.detections]
    fixed = dict(plan.fixed)
    retrieved = {det.index: _retrieve(retrieval, aligner, frame, mask, det) for det, mask in plan.to_retrieve}
    aligned = aligner.align_prepared(plan.prepared, plan.cads) if plan.prepared is not None else []
    results = dict(zip([d.index for d in plan.dets], aligned))
    rows = []
    for det in ref.detections:
        catid, model_id, res = det.catid, det.model_id, results.get(det.index)
        if det.index in retrieved:
            catid, model_id, res = retrieved[det.index]
            if isinstance(res, str):
                fixed[det.index], res = res, None
        head = [ref.scene, ref.frame, str(det.index), catid, model_id]
        if res is None or not res.ok:
            status = fixed.get(det.index) or res.status
            rows.append(head + [""] * 10 + [repr(det.object_score), "", "", "", status])
            continue
        T = compose(frame.T_world_from_cam, res.T_cam_from_cad)
        rows.append(head + [repr(float(x)) for x in (*T.t, *quat_from_matrix(T.R), *T.s)]
                    + [repr(det.object_score), *verification_columns(res), res.status])
    return rows


def frame_rows(data: Any, ref: Any, aligner: Any, retrieval: Retrieval | None = None) -> list[list[str]]:
    """The CSV rows of one frame (``ScanNet25k``, its ``FrameRef``, an ``Aligner``): one per detection.

    A detection whose class is not one of the benchmark's nine gets ``other_category`` (the authors
    drop those), one whose mask is empty or whose CAD file is missing ``no_mask`` / ``cad_missing``,
    every detection of a frame the authors skip (``SkippedFrame``: no mask file, non-finite pose)
    that frame's status; all with empty pose columns. A failed alignment gets its status.
    With ``retrieval``, a detection's CAD is the verified choice among the K best of the index
    (``retrieval.verified.align_retrieved``, gated by the detection's class), for every detection or
    only those whose CAD file is missing; the row names the chosen CAD.
    ``finish_frame(plan_frame(...))``: the two halves a worker overlaps (``FrameWorker``).
    """
    return finish_frame(plan_frame(data, ref, aligner, retrieval), aligner, retrieval)


def verification_columns(result: Any) -> list[str]:
    """``fit_score``, ``confident`` and ``verify_score`` of an aligned ``AlignmentResult`` as CSV
    fields: ``S_fit``, 1/0 (empty when the verification mode does not say), and the verification's
    choice score (``pipeline.candidate_score``'s render-and-compare total; empty when undefined)."""
    fit = "" if result.fit_score is None or not math.isfinite(result.fit_score) else repr(float(result.fit_score))
    confident = "" if result.confident is None else ("1" if result.confident else "0")
    ver = result.verification
    score = None if ver is None else ver.choice_score
    return [fit, confident, "" if score is None or not math.isfinite(score) else repr(float(score))]


class RetrievedCad(NamedTuple):
    """A detection's retrieved CAD: its ShapeNet catid and model id, and the alignment result
    (an ``AlignmentResult``) or, when there is none, a status string."""

    catid: str
    model_id: str
    result: Any


def _retrieve(retrieval: Retrieval, aligner: Any, frame: Any, mask: Any, det: Any) -> RetrievedCad:
    """(catid, model id, result) of the verified choice among the K best CADs of the detection's
    class, or (its catid, its model id, a status) when there is none: ``no_cad_of_class`` (the
    library has no CAD of it), ``retrieval_failed`` (a library mesh cannot be read)."""
    from .retrieval.verified import align_retrieved
    from .types import Observation

    if det.catid not in retrieval.index.categories:  # no CAD of this class in the library
        return RetrievedCad(det.catid, det.model_id, "no_cad_of_class")
    obs = Observation(frame.image, frame.depth, mask, frame.camera, det.object_score)
    try:
        cands, chosen = align_retrieved(aligner, obs, retrieval.index, featurizer=retrieval.featurizer, k=retrieval.k,
                                        category=det.catid, unit_check=False, mesh_cache=retrieval.meshes)
    except InputError:  # e.g. an index CAD whose mesh file is gone: a status, the run goes on
        return RetrievedCad(det.catid, det.model_id, "retrieval_failed")
    pick = cands[chosen if chosen is not None else 0]
    catid, model_id = cad_ids(pick.hit.cad_id, pick.hit.category)
    return RetrievedCad(catid, model_id, pick.result)


def run_frame(worker: FrameWorker, index: int) -> str:
    """Align frame ``index`` of the worker's dataset and write its part; returns the part's name
    (the ``parallel.run_tasks`` task of a run)."""
    ref = worker.data.frames[index]
    rows = finish_frame(worker.plan(index), worker.aligner, worker.retrieval)
    write_part(worker.parts / part_name(ref.scene, ref.frame), rows, len(ref.detections))
    return part_name(ref.scene, ref.frame)


def model_identity(model: str | None) -> str:
    """What decides a feature model's outputs, cheaply (no loading): ``sha256:<hex>`` of its model
    file (``None`` / ``"default"``: the packaged model), else the name given (e.g. ``random``)."""
    from .models.feature_model import default_model_path

    path = default_model_path() if model is None or model == "default" else Path(model)
    return f"sha256:{file_sha256(path)}" if path.is_file() else str(model)


def run_settings(data: Any, *, model: str | None, config: dict[str, Any] | None, retrieve: str | Path | None,
                 verify_top: int, retrieve_only_missing: bool) -> dict[str, Any]:
    """The settings that make a run's rows (``data``: the ``ScanNet25k`` read), as ``run.json``
    records them: a rerun with any of them changed is refused (module docstring). Not in it: the
    workers, Ray, the device, the pool cache and the scene / limit selection, which change only
    which frames run or how fast."""
    from .config import AlignerConfig

    index = None
    if retrieve is not None:
        manifest = Path(retrieve) / "manifest.json"
        index = {"index": str(Path(retrieve).resolve()), "verify_top": int(verify_top),
                 "only_missing": bool(retrieve_only_missing),
                 "manifest_sha256": file_sha256(manifest) if manifest.is_file() else None}
    return {"row_format": ROW_FORMAT, "columns": list(COLUMNS), "data": str(data.root.resolve()),
            "depth_folder": data.depth_folder, "cads": str(data.cad_root.resolve()),
            "scene_list": None if data.scene_list is None else str(data.scene_list.resolve()),
            "model": model_identity(model), "config_hash": AlignerConfig.from_dict(config or {}).config_hash(),
            "retrieve": index, "depth_model": depth_model_of(data)}


def depth_model_of(data: Any) -> str | None:
    """The weights hash of the monocular model whose ``sufleca depth estimate`` run wrote the
    ``finetuned_depth/`` maps read (``depth.dataset``), None for a sensor's or the authors' maps."""
    from .depth.dataset import DEPTH_FOLDER, recorded_depth_model

    return recorded_depth_model(data.root) if data.depth_folder == DEPTH_FOLDER else None


def predict(root: str | Path, out: str | Path, *, depth: str = "finetuned", workers: int = 1,
            scenes: Sequence[str] | None = None, limit: int | None = None, model: str | None = None,
            device: str = "cpu", pool_cache: str | Path | None = None, config: dict[str, Any] | None = None,
            cad_root: str | Path | None = None, progress: bool = True, ray: str | None = None,
            val_scenes: bool = True, retrieve: str | Path | None = None, verify_top: int = DEFAULT_VERIFY_TOP,
            retrieve_only_missing: bool = False, restart: bool = False, plan_ahead: bool = True) -> dict[str, Any]:
    """Predict every detection of the frames of ``root`` (ScanNet25k layout) into the CSV ``out``.

    scenes: only these scenes; limit: only the first ``limit`` frames still to do (then stops
    without merging: a partial run, finished by a later call); val_scenes: only the scenes of
    ``Dataset/scan2cad_val_scenes.json`` when it exists (the authors' rule); retrieve: a retrieval
    index whose verified top-``verify_top`` choice replaces each detection's CAD (with
    ``retrieve_only_missing``: only where the CAD file is missing; ``frame_rows``); workers: local processes, or with
    ``ray`` (a cluster address, ``""`` for a local instance) Ray actors (``sufleca.parallel``);
    restart: discard the parts of an earlier run (needed when its settings differ); plan_ahead: with
    one worker in this process, read and prepare each next frame in a second thread while the
    current one is aligned (``FrameWorker``; the same rows, faster on two or more cores).
    Returns counts: frames done before, done now, parts redone because they did not verify, rows
    written. See the module docstring for resume, verification, the lock and atomicity.
    """
    if workers < 1:
        raise InputError(f"--workers must be >= 1, got {workers}")
    if verify_top < 1:
        raise InputError(f"--verify-top: must be >= 1, got {verify_top}")
    data_spec = DataSpec(str(root), depth, None if cad_root is None else str(cad_root), bool(val_scenes))
    data = data_spec.open()
    refs = _selected_frames(data, scenes, root)
    out = Path(out)
    if out.exists() and out.is_dir():
        raise InputError(f"--out: {out} is a folder; give the CSV file to write")
    settings = run_settings(data, model=model, config=config, retrieve=retrieve, verify_top=verify_top,
                            retrieve_only_missing=retrieve_only_missing)
    with RunFolder(out.with_name(out.name + ".parts"), settings, restart=restart, what=f"--out {out}") as run:
        if restart:
            out.unlink(missing_ok=True)
        cache = pool_cache if pool_cache is not None else out.with_name(out.name + ".pools")
        rspec = None if retrieve is None else RetrieveSpec(str(retrieve), int(verify_top), bool(retrieve_only_missing))
        spec = WorkerSpec(model, device, str(cache), config, rspec, data_spec, str(run.path))
        todo, n_before, n_redo, verified = _frames_to_do(run, refs)
        if limit is not None:
            todo = todo[: max(0, int(limit))]
        _run_frames(spec, data, todo, workers=workers, ray=ray, n_total=len(refs), n_before=n_before,
                    progress=progress, plan_ahead=plan_ahead)
        n_rows = _merge_parts(run, refs, out, verified)
    return {"frames": len(refs), "done_before": n_before, "done_now": len(todo), "redone": n_redo,
            "finished": n_rows is not None, "rows": n_rows or 0, "csv": str(out) if n_rows is not None else None}


def _selected_frames(data: Any, scenes: Sequence[str] | None, root: str | Path) -> list[tuple[int, Any]]:
    """(index, FrameRef) of the frames of ``scenes`` (all without), refusing unknown scenes."""
    refs = [(i, r) for i, r in enumerate(data.frames) if not scenes or r.scene in scenes]
    if scenes:
        unknown = sorted(set(scenes) - {r.scene for _, r in refs})
        if unknown:
            raise InputError(f"--scenes: {', '.join(unknown)} not in {root}")
    return refs


def _frames_to_do(run: RunFolder, refs: list[tuple[int, Any]]
                  ) -> tuple[list[int], int, int, dict[str, list[list[str]]]]:
    """(frame indices whose part is missing or does not verify, frames done before, parts redone,
    the rows of the parts that verified, by part name)."""
    present = run.part_names()
    todo, n_redo, verified = [], 0, {}
    for i, r in refs:
        name = part_name(r.scene, r.frame)
        if name not in present:
            todo.append(i)
            continue
        rows, why = run.read_part(name, len(r.detections), len(COLUMNS))
        if rows is None:
            print(f"predict: redoing {name}: {why}", file=sys.stderr)
            todo.append(i)
            n_redo += 1
        else:
            verified[name] = rows
    return todo, len(refs) - len(todo), n_redo, verified


def _run_frames(spec: WorkerSpec, data: Any, todo: list[int], *, workers: int, ray: str | None, n_total: int,
                n_before: int, progress: bool, plan_ahead: bool = True) -> None:
    """Run ``run_frame`` on every frame of ``todo`` (``parallel.run_tasks``); the first error stops
    the run (``InputError``). One worker in this process plans each next frame ahead
    (``plan_ahead``; ``FrameWorker``)."""
    from tqdm import tqdm

    from .parallel import run_tasks

    here = workers == 1 and ray is None
    bar = tqdm(total=n_total, initial=n_before, desc="predict", unit="frame", disable=not progress)
    try:
        init_args = (spec, data, todo if plan_ahead else None) if here else (spec, None)
        for _, _, err in run_tasks(run_frame, todo, init=open_worker, init_args=init_args, workers=workers, ray=ray):
            if err is not None:
                raise InputError(err)
            bar.update(1)
    finally:
        bar.close()


def _merge_parts(run: RunFolder, refs: list[tuple[int, Any]], out: Path,
                 verified: dict[str, list[list[str]]]) -> int | None:
    """Merge every frame's part, sorted by (scene, frame, instance), into ``out``; returns the rows
    written, or None when a part is still missing (nothing written). ``verified``: the rows of the
    parts read and verified before the run; only the parts written since are read here."""
    merged: list[list[str]] = []
    for _, r in refs:
        name = part_name(r.scene, r.frame)
        if name in verified:
            merged += verified[name]
            continue
        rows, why = run.read_part(name, len(r.detections), len(COLUMNS))
        if rows is None:
            if why != "missing":
                raise InputError(f"--out {out}: part {part_name(r.scene, r.frame)} changed during the run ({why})")
            return None
        merged += rows
    merged.sort(key=lambda row: (row[0], row[1], int(row[2])))
    write_csv_atomic(out, merged, header=COLUMNS)
    return len(merged)
