"""Training and evaluation data: procedural furniture, synthetic indoor scenes, degradations, NOCs.

Modules: ``procedural`` (parametric meshes of the nine Scan2CAD categories), ``synthetic`` (rooms,
object placement, cameras, rendering of frames, synthetic counterparts), ``degrade`` (monocular-like
depth, imperfect masks, inexact CAD), ``noc`` (NOC derivation and verification, docs/method.md, Feature model) and
``dataset`` (the on-disk format and its reader, :class:`FrameDataset`).
"""

from __future__ import annotations

from .dataset import CATEGORIES, SYMMETRIES, Frame, FrameDataset, ObjectAnnotation

__all__ = ["CATEGORIES", "SYMMETRIES", "Frame", "FrameDataset", "ObjectAnnotation"]
