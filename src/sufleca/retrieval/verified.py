"""Retrieval decided by geometry (docs/method.md, Verified retrieval).

The image-only ranking (``search.retrieve``) proposes the ``k`` best CADs; each is aligned to the
observation (``pipeline.Aligner.align_candidates``: one lifting and featurisation of the
observation shared by all, and one crop, depth tolerance and set of observed points for
render-and-compare; each CAD with its own cached render pool), and the CAD whose verified fit
explains the observation best (``pipeline.candidate_score``: the render-and-compare total) is kept.
Verification is coarse to fine (``verify.refine_candidates``): every candidate's selected view is
fitted and its turns rendered and compared, and only the best few by that are fitted on their other
views and refined. With ``k = 1`` this is exactly retrieval followed by alignment of the top CAD.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..errors import InputError
from ..render.mesh import Mesh, check_cad_units, load_mesh
from ..types import AlignmentResult, Observation, json_safe
from ..verification import RenderOutcome
from .search import RetrievalHit, retrieve


@dataclasses.dataclass
class Candidate:
    """One retrieved CAD and its alignment: retrieval ``rank`` (1-based) and score, the mesh, the
    ``AlignmentResult`` and the verification score that decided (``pipeline.candidate_score``;
    None when it did not align)."""

    hit: RetrievalHit
    mesh: Mesh
    result: AlignmentResult
    score: float | None
    chosen: bool = False

    def to_dict(self) -> dict[str, Any]:
        """The entry of ``result.json``'s ``candidates`` list."""
        r = self.result
        T = r.T_cam_from_cad
        ver = r.verification if isinstance(r.verification, RenderOutcome) else None  # render-and-compare's terms
        return json_safe({
            "rank": self.hit.rank, "cad_id": self.hit.cad_id, "mesh_path": self.hit.mesh_path,
            "category": self.hit.category, "retrieval_score": float(self.hit.score), "status": r.status,
            "verification_score": self.score, "confident": r.confident,
            "depth_agreement": None if ver is None else round(ver.score.depth_agreement, 6),
            "fit_score": r.fit_score, "chosen": self.chosen,
            "T_cam_from_cad": None if T is None else T.to_dict()})


def align_retrieved(aligner: Any, observation: Observation, index: Any, *, featurizer: Any, k: int,
                    category: str | None = None, up_axis: str = "+y", cad_scale: float = 1.0,
                    unit_check: bool = True, mesh_cache: dict[str, Mesh] | None = None
                    ) -> tuple[list[Candidate], int | None]:
    """Retrieve the ``k`` best CADs of ``index`` for ``observation`` (category-gated when given),
    align each with ``aligner`` and choose the best explained. Returns the candidates in retrieval
    order (the chosen one marked) and the chosen index (None when none aligned).

    featurizer: the one that reads ``index`` (``open.open_index``); CAD meshes are loaded from the
    index's mesh paths with ``up_axis``, scaled by ``cad_scale`` and, with ``unit_check``, checked
    (``check_cad_units``); ``mesh_cache`` (path -> mesh) keeps them across calls (dataset runs).
    """
    if k < 1:
        raise InputError(f"--verify-top: must be >= 1, got {k}")
    hits = retrieve(observation.image, observation.mask, index, featurizer=featurizer, category=category, top=k)
    if not hits:
        raise InputError(f"--index: no CAD in the index matches (category {category!r})")
    meshes = []
    for h in hits:
        if h.mesh_path is None:
            raise InputError(f"--index: the index holds no mesh file for CAD {h.cad_id!r}")
        mesh = None if mesh_cache is None else mesh_cache.get(h.mesh_path)
        if mesh is None:
            mesh = load_mesh(h.mesh_path, up_axis=up_axis)
            if cad_scale != 1.0:
                mesh = mesh.scaled(cad_scale)
            if unit_check:
                check_cad_units(mesh, h.mesh_path)
            if mesh_cache is not None:
                mesh_cache[h.mesh_path] = mesh
        meshes.append(mesh)
    if k == 1:  # exactly retrieval + alignment of the top CAD
        results, chosen = [aligner.align(observation, meshes[0])], 0
        chosen = 0 if results[0].ok else None
    else:
        results, chosen = aligner.align_candidates(observation, meshes)
    from ..pipeline import candidate_score

    cands = []
    for i, (h, m, r) in enumerate(zip(hits, meshes, results)):
        s = candidate_score(r)
        cands.append(Candidate(h, m, r, float(s) if np.isfinite(s) else None, chosen == i))
    return cands, chosen
