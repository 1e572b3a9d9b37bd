"""The joint refinement of one scene's fused objects against their frames (``FusionConfig.refine``).

For each object fused from two agreeing members or more (``kind = "fused"``) whose CAD mesh can be
read: each agreeing member's frame is read once per scene (the dataset's ``load``: image, depth,
mask image, camera, pose), its evidence made with its frame's depth-scale factor and its member
weight (``refine.frame_evidence``), and the object's world pose refined against all of them
(``refine.refine_object``). The refined pose never scores below the fused one. The object is
confident when it was (the vote's support) and its frames' mean depth agreement and free-space share
pass single-view verification's thresholds (``FusionConfig.render``). Objects seen in one frame,
whose members disagree, with fewer than two frames that give evidence (a frame the dataset skips,
a mask that lifts to too few points) or without a readable mesh are kept as they are. With
``FusionConfig.refine_depth_scales`` the frames' depth scales are refined too, and the object's
``depth_scales`` are the placement's times the refinement's factors.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..config import RansacConfig
from ..data.scannet25k import FrameRef, SkippedFrame
from .config import FusionConfig
from .fuse import FusedObject
from .members import Member
from .refine import FrameEvidence, frame_evidence, refine_object


def _scale_bounds() -> tuple[float, float, float]:
    r = RansacConfig()
    return r.min_scale, r.max_scale, r.max_aspect


class _Frames:
    """One scene's frames, each read once (None for a frame the dataset skips)."""

    def __init__(self, data: Any, scene: str) -> None:
        self.data, self.scene, self.loaded = data, scene, {}

    def __call__(self, frame: str) -> Any:
        if frame not in self.loaded:
            try:
                self.loaded[frame] = self.data.load(FrameRef(self.scene, frame, ()))
            except SkippedFrame:
                self.loaded[frame] = None
        return self.loaded[frame]


def object_evidence(ob: FusedObject, frames: Callable[[str], Any], weights: np.ndarray,
                    config: FusionConfig) -> list[tuple[int, FrameEvidence]]:
    """The evidence of an object's agreeing members (``weights``: theirs, in order), each with the
    index of its member in ``ob.members``."""
    out = []
    agreeing = [(i, m, a) for i, (m, ok, a) in enumerate(zip(ob.members, ob.agree, ob.depth_scales)) if ok]
    for (i, m, a), w in zip(agreeing, weights):
        fr = frames(m.frame)
        if fr is None:
            continue
        ev = frame_evidence(fr.depth, fr.labels == m.instance, fr.camera, fr.T_world_from_cam, depth_scale=a,
                            weight=float(w), cfg=config.render)
        if ev is not None:
            out.append((i, ev))
    return out


def refine_scene(objects: Sequence[FusedObject], data: Any, cads: Any, config: FusionConfig,
                 weights_of: Callable[[Sequence[Member], FusionConfig], np.ndarray]) -> list[FusedObject]:
    """The scene's objects with each fused one refined (module docstring). ``data``: the dataset
    (``ScanNet25k``), ``cads``: ``run.CadMeshes``, ``weights_of``: ``fuse.member_weights``."""
    if not objects:
        return []
    frames = _Frames(data, objects[0].scene)
    out = []
    rc = config.render
    for ob in objects:
        mesh = cads.mesh(ob.catid, ob.model_id) if ob.kind == "fused" else None
        if mesh is None:
            out.append(ob)
            continue
        agreeing = [m for m, ok in zip(ob.members, ob.agree) if ok]
        indexed = object_evidence(ob, frames, weights_of(agreeing, config), config)
        if len(indexed) < 2:
            out.append(ob)
            continue
        ref = refine_object(mesh, ob.T_world_from_cad, [ev for _, ev in indexed], cfg=rc,
                            rounds=config.refine_rounds, icp_steps=config.refine_icp_steps,
                            scale_bounds=_scale_bounds(), free_depth_scales=config.refine_depth_scales)
        scales = list(ob.depth_scales)
        for (i, _), c in zip(indexed, ref.depth_scales):
            scales[i] *= c
        confident = (ob.confident and ref.score.depth_agreement >= rc.confident_depth
                     and ref.score.free_space <= rc.confident_free_space)
        out.append(dataclasses.replace(ob, T_world_from_cad=ref.T_world_from_cad, refine_score=ref.score.mean,
                                       confident=bool(confident), depth_scales=tuple(scales)))
    return out
