"""Nearest-neighbour search of pooled template descriptors (inner product on unit vectors).

Each partition of the library (one per category) has its own faiss index: an exact
``IndexFlatIP`` while the partition holds at most ``exact_max`` vectors, an ``IndexHNSWFlat``
(inner-product metric) above, so that 50,000 CADs x 48 templates stay fast. ``brute_force`` is the
exact reference both are compared with. faiss breaks ties between equal scores by id order in the
exact index; scores here are float32 inner products.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError

try:
    import faiss
except ImportError:  # pragma: no cover - faiss-cpu is a dependency
    faiss = None

ANN_KINDS = ("auto", "exact", "hnsw")


def _require_faiss() -> None:
    if faiss is None:  # pragma: no cover
        raise InputError("retrieval needs faiss: `pip install faiss-cpu`")


def brute_force(vectors: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-``k`` inner products: vectors (N,D), queries (Q,D) float32.

    Returns ``(scores (Q,k') float32 descending, ids (Q,k') int64)``, ``k' = min(k, N)``; ties go to
    the smaller id.
    """
    V = np.asarray(vectors, dtype=np.float32)
    Qm = np.atleast_2d(np.asarray(queries, dtype=np.float32))
    k = min(int(k), V.shape[0])
    sims = Qm @ V.T  # (Q,N)
    if k < V.shape[0]:
        part = np.argpartition(-sims, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(V.shape[0]), sims.shape)
    part_s = np.take_along_axis(sims, part, axis=1)
    order = np.lexsort((part, -part_s), axis=1)
    ids = np.take_along_axis(part, order, axis=1).astype(np.int64)
    return np.take_along_axis(sims, ids, axis=1).astype(np.float32), ids


@dataclasses.dataclass
class AnnIndex:
    """A faiss index over one partition's vectors; ``kind`` is "exact" or "hnsw".

    Search returns local row numbers (0..n-1) into the vectors it was built from.
    """

    kind: str
    index: object
    n: int
    dim: int
    ef_search: int = 256

    @classmethod
    def build(cls, vectors: np.ndarray, *, kind: str = "auto", exact_max: int = 200_000, hnsw_m: int = 16,
              ef_construction: int = 100, ef_search: int = 256) -> AnnIndex:
        """vectors: (N,D) float32, unit rows. ``kind="auto"`` picks exact up to ``exact_max`` rows."""
        _require_faiss()
        V = np.ascontiguousarray(vectors, dtype=np.float32)
        if V.ndim != 2 or V.shape[0] == 0:
            raise InputError(f"ann: expected (N,D) vectors with N >= 1, got shape {V.shape}")
        if kind not in ANN_KINDS:
            raise InputError(f"ann: kind must be one of {ANN_KINDS}, got {kind!r}")
        if kind == "auto":
            kind = "exact" if V.shape[0] <= exact_max else "hnsw"
        d = V.shape[1]
        if kind == "exact":
            index = faiss.IndexFlatIP(d)
        else:
            index = faiss.IndexHNSWFlat(d, int(hnsw_m), faiss.METRIC_INNER_PRODUCT)
            index.hnsw.efConstruction = int(ef_construction)
        index.add(V)
        return cls(kind=kind, index=index, n=V.shape[0], dim=d, ef_search=int(ef_search))

    def search(self, queries: np.ndarray, k: int, ef_search: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """queries (Q,D) -> ``(scores (Q,k') float32 descending, local ids (Q,k') int64)``,
        ``k' = min(k, n)``; HNSW explores ``max(ef_search, k)`` candidates."""
        Qm = np.ascontiguousarray(np.atleast_2d(queries), dtype=np.float32)
        if Qm.shape[1] != self.dim:
            raise InputError(f"ann: query dimension {Qm.shape[1]} != index dimension {self.dim}")
        k = min(int(k), self.n)
        if self.kind == "hnsw":
            params = faiss.SearchParametersHNSW()
            params.efSearch = max(int(ef_search or self.ef_search), k)
            scores, ids = self.index.search(Qm, k, params=params)
        else:
            scores, ids = self.index.search(Qm, k)
        # HNSW may return fewer than k valid ids (-1) on tiny graphs; drop those columns' entries
        valid = ids >= 0
        if not valid.all():
            scores = np.where(valid, scores, -np.inf).astype(np.float32)
        return scores.astype(np.float32), ids.astype(np.int64)

    def to_bytes(self) -> np.ndarray:
        """The serialised faiss index (uint8 array) for saving."""
        return faiss.serialize_index(self.index)

    @classmethod
    def from_bytes(cls, data: np.ndarray, kind: str, ef_search: int = 256) -> AnnIndex:
        _require_faiss()
        index = faiss.deserialize_index(np.ascontiguousarray(data, dtype=np.uint8))
        return cls(kind=kind, index=index, n=int(index.ntotal), dim=int(index.d), ef_search=int(ef_search))
