"""Training and evaluation data: procedural furniture, synthetic indoor scenes, degradations, NOCs.

Modules: ``procedural`` (parametric meshes of the nine Scan2CAD categories), ``appearance`` (their
colours, patterns and texture atlases), ``synthetic`` (rooms, object placement, cameras, rendering of
frames, synthetic counterparts), ``make`` (the dataset maker of ``sufleca data make``), ``objects``
(object-centric renders), ``degrade`` (monocular-like depth, imperfect masks, inexact CAD), ``noc``
(NOC derivation and verification, docs/method.md, Feature model), ``dataset`` (the on-disk format
and its reader, :class:`FrameDataset`) and ``scannet25k`` (the authors' layout).
"""

from __future__ import annotations

from .dataset import CATEGORIES, SYMMETRIES, Frame, FrameDataset, ObjectAnnotation

__all__ = ["CATEGORIES", "SYMMETRIES", "Frame", "FrameDataset", "ObjectAnnotation"]
