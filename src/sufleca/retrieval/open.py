"""Opening a retrieval index for querying: the index and the featuriser that reads it.

This module sits above ``index`` (the on-disk index) and ``head`` (the retrieval head and the
choice of featuriser), which know nothing of each other's loading; the commands (``sufleca
retrieve``, ``sufleca align --index``, ``sufleca predict --retrieve``) open an index here.
"""

from __future__ import annotations

from pathlib import Path

from ..models.base import DenseFeaturizer
from .head import featurizer_and_note_for_index, print_note
from .index import RetrievalIndex, load_index


def open_index(path: str | Path, base: DenseFeaturizer, head: str | Path | None = "auto"
               ) -> tuple[RetrievalIndex, DenseFeaturizer]:
    """``(index, featuriser)``: the retrieval index at ``path`` and the featuriser that reads it
    (``head.featurizer_for_index``), checked against it (``StaleCacheError`` on a mismatch)."""
    index = load_index(path)
    feat, note = featurizer_and_note_for_index(base, index.meta, head)
    index.check_featurizer(feat)  # a stale index is one line, with no note before it
    print_note(note)
    return index, feat
