"""Descriptor matching between target (image) and source (render) points.

docs/method.md step 6 (Matching). Three matchers, chosen by ``MatcherConfig.method``:

- ``"mutual_knn"`` (default, docs/method.md step 6): keep (i, j) when source j is among the k most similar
  sources of target i *and* target i among the k most similar targets of source j (k = 12); make
  the set one-to-one greedily by descending similarity; if more than M = ``max_matches`` remain,
  keep M by farthest point sampling over their source 3D points ``p_cad``.
- ``"mutual_nn"``: mutual nearest neighbours (mutual k-NN with k = 1, one-to-one by construction);
  the only cap is the same FPS cap to ``max_matches``.
- ``"nn"`` (the paper's baseline, docs/method.md step 6): subsample each side to at most ``nn_max_points`` by FPS
  over its 3D points, assign each *source* point to its nearest *target* point in feature space
  (many sources may share a target), drop pairs with cosine below ``nn_min_cosine``, keep at most
  ``nn_max_matches`` by FPS over the source 3D points. (The paper subsamples "uniformly"; FPS is
  used here, as for every other subsampling in the pipeline.)

Similarity is the cosine: descriptor rows are L2-normalised here (a no-op for the unit rows the
feature model produces; an all-zero row stays zero and has similarity 0 with everything). It is
computed in float32 (torch matrix products on the CPU) in row blocks of ``block_size`` rows, so
memory stays O(block_size * N) for any problem size; the top-k lists are kept by a compiled single
pass over each block.

Tie-breaking is fixed, so results are deterministic: among equal similarities the lower index is the
nearer neighbour (top-k lists keep the lowest indices), and the greedy one-to-one step visits
candidates by descending similarity, then ascending target index, then ascending source index.
The mutual matchers return their pairs in that order; the NN baseline by descending similarity,
then ascending source index.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from numba import njit

from ..config import MatcherConfig
from ..errors import InputError
from ..geometry.sampling import fps
from ..types import Correspondences


@dataclasses.dataclass(frozen=True)
class Matches:
    """Index pairs with their cosine similarity, ordered by descending similarity.

    target_idx: (K,) int64 rows of the target descriptors; source_idx: (K,) int64 rows of the
    source descriptors; similarity: (K,) float64 cosine of each pair.
    """

    target_idx: np.ndarray
    source_idx: np.ndarray
    similarity: np.ndarray

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float64))

    def __len__(self) -> int:
        return int(self.target_idx.shape[0])

    def take(self, keep: np.ndarray) -> Matches:
        """The pairs selected by an index or boolean array (order kept)."""
        return Matches(self.target_idx[keep], self.source_idx[keep], self.similarity[keep])

    def pairs(self) -> list[tuple[int, int]]:
        """The (target, source) index pairs as a list of tuples."""
        return list(zip(self.target_idx.tolist(), self.source_idx.tolist()))


# ---------------------------------------------------------------------------------------------
# validation


def as_descriptors(name: str, desc: np.ndarray, dim: int | None = None) -> np.ndarray:
    """Validate (N,D) descriptors; return them float32, C-contiguous, rows L2-normalised.

    Zero rows stay zero. Raises ``InputError`` naming ``name`` on a wrong shape, D = 0, a dimension
    other than ``dim`` or a non-finite value.
    """
    arr = np.asarray(desc)
    if arr.ndim != 2:
        raise InputError(f"{name}: expected (N,D) descriptors, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise InputError(f"{name}: expected a real-valued array, got dtype {arr.dtype}")
    if arr.shape[1] == 0:
        raise InputError(f"{name}: descriptor dimension must be >= 1, got shape {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise InputError(f"{name}: descriptor dimension {arr.shape[1]} does not match {dim}")
    out = np.ascontiguousarray(arr, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise InputError(f"{name}: contains NaN or inf")
    sq = np.einsum("ij,ij->i", out, out)
    if out.shape[0] and not np.all(np.abs(sq - 1.0) < 1e-5):
        norms = np.sqrt(np.einsum("ij,ij->i", out, out, dtype=np.float64))
        scale = np.where(norms > 0, 1.0 / np.maximum(norms, 1e-300), 0.0).astype(np.float32)
        out = out * scale[:, None]
    return out


def _as_points(name: str, pts: np.ndarray, n: int) -> np.ndarray:
    arr = np.asarray(pts, dtype=np.float64)
    if arr.shape != (n, 3):
        raise InputError(f"{name}: expected shape ({n}, 3) to match the descriptors, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf")
    return arr


def _check_positive_int(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f"{name}: must be an integer >= 1, got {value!r}")
    return int(value)


# ---------------------------------------------------------------------------------------------
# compiled kernels


@njit(cache=True, nogil=True, inline="always")
def _insert(vals, idx, r, v, j):
    """Insert (v, j) into the descending list vals[r], idx[r] (v > vals[r, -1] is known)."""
    p = vals.shape[1] - 1
    while p > 0 and vals[r, p - 1] < v:
        vals[r, p] = vals[r, p - 1]
        idx[r, p] = idx[r, p - 1]
        p -= 1
    vals[r, p] = v
    idx[r, p] = j


@njit(cache=True, nogil=True, inline="always")
def _segment_max(S, a, j0, j1):
    """max(S[a, j0:j1]) (j1 > j0), with four independent running maxima."""
    m0 = S[a, j0]
    m1 = m0
    m2 = m0
    m3 = m0
    j = j0 + 1
    while j + 4 <= j1:
        m0 = max(m0, S[a, j])
        m1 = max(m1, S[a, j + 1])
        m2 = max(m2, S[a, j + 2])
        m3 = max(m3, S[a, j + 3])
        j += 4
    while j < j1:
        m0 = max(m0, S[a, j])
        j += 1
    return max(max(m0, m1), max(m2, m3))


@njit(cache=True, nogil=True)
def _update_topk(S, row0, row_vals, row_idx, col_vals, col_idx, col_thr, do_rows, do_cols):
    """One pass over the block S (b, Ns) = similarities of rows row0..row0+b-1.

    Keeps, per row, the k_r largest values of its row (row_vals/row_idx (Nr, k_r)) and, per
    column, the k_c largest values of its column over all blocks seen (col_vals/col_idx (Ns, k_c),
    col_thr (Ns,) = col_vals[:, -1]). Lists are descending; entries are offered in increasing
    index order and only a strictly larger value displaces a kept one, so ties keep lower indices.

    Speed: split a row into k_r consecutive chunks; the smallest of the k_r chunk maxima is a lower
    bound of the row's k_r-th largest value (the k_r maxima are k_r distinct entries at least that
    large), so only entries >= that bound (a few dozen) can end in the list and only those are
    offered, in index order, which leaves the final lists unchanged. Columns use the same bound
    from chunks of rows, within the block.
    """
    b, ns = S.shape
    kr = row_vals.shape[1]
    kc = col_vals.shape[1]
    buf = np.empty(ns, dtype=np.int64)
    col_bound = np.full(ns, -np.inf, dtype=np.float32)
    if do_cols and b >= kc:
        rows_per_chunk = b // kc
        chunk_max = np.empty(ns, dtype=np.float32)
        for ch in range(kc):
            a0 = ch * rows_per_chunk
            a1 = b if ch == kc - 1 else a0 + rows_per_chunk
            for j in range(ns):
                chunk_max[j] = S[a0, j]
            for a in range(a0 + 1, a1):
                for j in range(ns):
                    v = S[a, j]
                    chunk_max[j] = max(chunk_max[j], v)
            if ch == 0:
                for j in range(ns):
                    col_bound[j] = chunk_max[j]
            else:
                for j in range(ns):
                    col_bound[j] = min(col_bound[j], chunk_max[j])
    cols_per_chunk = ns // kr
    for a in range(b):
        r = row0 + a
        if do_rows:
            bound = -np.inf
            if cols_per_chunk >= 1:
                for ch in range(kr):
                    j0 = ch * cols_per_chunk
                    j1 = ns if ch == kr - 1 else j0 + cols_per_chunk
                    m = _segment_max(S, a, j0, j1)
                    bound = m if (ch == 0 or m < bound) else bound
            c = 0
            for j in range(ns):
                buf[c] = j
                c += S[a, j] >= bound
            for h in range(c):
                j = buf[h]
                v = S[a, j]
                if v > row_vals[r, kr - 1]:
                    _insert(row_vals, row_idx, r, v, j)
        if do_cols:
            c = 0
            for j in range(ns):
                v = S[a, j]
                buf[c] = j
                c += (v > col_thr[j]) & (v >= col_bound[j])
            for h in range(c):
                j = buf[h]
                _insert(col_vals, col_idx, j, S[a, j], r)
                col_thr[j] = col_vals[j, kc - 1]


@njit(cache=True, nogil=True)
def _mutual_pairs(row_vals, row_idx, col_idx):
    """Pairs (i, j, s) with j in row i's list and i in column j's list."""
    nr, kr = row_idx.shape
    kc = col_idx.shape[1]
    ti = np.empty(nr * kr, dtype=np.int64)
    si = np.empty(nr * kr, dtype=np.int64)
    sv = np.empty(nr * kr, dtype=np.float64)
    n = 0
    for i in range(nr):
        for a in range(kr):
            j = row_idx[i, a]
            if j < 0:
                continue
            for c in range(kc):
                if col_idx[j, c] == i:
                    ti[n] = i
                    si[n] = j
                    sv[n] = row_vals[i, a]
                    n += 1
                    break
    return ti[:n].copy(), si[:n].copy(), sv[:n].copy()


@njit(cache=True, nogil=True)
def _greedy_one_to_one(ti, si, n_target, n_source):
    """Positions of the pairs accepted when visiting them in the given order, each index once."""
    used_t = np.zeros(n_target, dtype=np.bool_)
    used_s = np.zeros(n_source, dtype=np.bool_)
    keep = np.empty(ti.shape[0], dtype=np.int64)
    n = 0
    for p in range(ti.shape[0]):
        i = ti[p]
        j = si[p]
        if used_t[i] or used_s[j]:
            continue
        used_t[i] = True
        used_s[j] = True
        keep[n] = p
        n += 1
    return keep[:n].copy()


def _topk_lists(rows: np.ndarray, cols: np.ndarray, k_rows: int, k_cols: int, block_size: int,
                do_cols: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Top-k lists of ``rows @ cols.T`` along both axes, computed block by block.

    The blocks are float32 matrix products through torch (its CPU BLAS), the lists are kept by the
    compiled ``_update_topk``.
    """
    nr, nc = rows.shape[0], cols.shape[0]
    row_vals = np.full((nr, k_rows), -np.inf, dtype=np.float32)
    row_idx = np.full((nr, k_rows), -1, dtype=np.int64)
    kc = k_cols if do_cols else 1
    col_vals = np.full((nc, kc), -np.inf, dtype=np.float32)
    col_idx = np.full((nc, kc), -1, dtype=np.int64)
    col_thr = np.full(nc, -np.inf, dtype=np.float32)
    rows_t = torch.from_numpy(rows)
    cols_t = torch.from_numpy(cols).T
    for r0 in range(0, nr, block_size):
        S = torch.matmul(rows_t[r0:r0 + block_size], cols_t).numpy()
        _update_topk(S, r0, row_vals, row_idx, col_vals, col_idx, col_thr, True, do_cols)
    return row_vals, row_idx, col_vals, col_idx


def _by_similarity(sv: np.ndarray) -> np.ndarray:
    """Permutation by descending similarity; equal similarities keep their current order."""
    return np.argsort(-sv, kind="stable")


def _mutual_knn(t: np.ndarray, s: np.ndarray, k: int, block_size: int, one_to_one: bool) -> Matches:
    """``mutual_knn`` on validated, normalised float32 descriptors."""
    nt, ns = t.shape[0], s.shape[0]
    if nt == 0 or ns == 0:
        return Matches.empty()
    row_vals, row_idx, _, col_idx = _topk_lists(t, s, min(k, ns), min(k, nt), block_size, True)
    # pairs come by ascending target, and within a target by descending similarity then ascending
    # source: a stable sort on similarity alone gives (-similarity, target, source) order
    ti, si, sv = _mutual_pairs(row_vals, row_idx, col_idx)
    order = _by_similarity(sv)
    ti, si, sv = ti[order], si[order], sv[order]
    if one_to_one:
        keep = _greedy_one_to_one(ti, si, nt, ns)
        ti, si, sv = ti[keep], si[keep], sv[keep]
    return Matches(ti, si, sv)


def _nearest_neighbour(t: np.ndarray, s: np.ndarray, min_cosine: float, block_size: int) -> Matches:
    """``nearest_neighbour`` on validated, normalised float32 descriptors."""
    if t.shape[0] == 0 or s.shape[0] == 0:
        return Matches.empty()
    row_vals, row_idx, _, _ = _topk_lists(s, t, 1, 1, block_size, False)
    si = np.arange(s.shape[0], dtype=np.int64)
    ti = row_idx[:, 0].astype(np.int64)
    sv = row_vals[:, 0].astype(np.float64)
    ok = sv >= min_cosine
    ti, si, sv = ti[ok], si[ok], sv[ok]
    order = _by_similarity(sv)  # ties: ascending source index
    return Matches(ti[order], si[order], sv[order])


def mutual_knn(target_desc: np.ndarray, source_desc: np.ndarray, k: int = 12, block_size: int = 2048,
               one_to_one: bool = True) -> Matches:
    """Mutual k-nearest neighbours by cosine similarity (docs/method.md step 6).

    Args:
        target_desc: (Nt,D) target (image) descriptors.
        source_desc: (Ns,D) source (render) descriptors.
        k: neighbourhood size (the lists hold min(k, N) entries of the other side).
        block_size: target rows per similarity block.
        one_to_one: make the pairs one-to-one greedily by descending similarity.

    Returns:
        ``Matches`` ordered by descending similarity: (i, j) with j among the k most similar
        sources of i and i among the k most similar targets of j (ties: lower index first).
        Empty when either side is empty.
    """
    t = as_descriptors("target_desc", target_desc)
    s = as_descriptors("source_desc", source_desc, t.shape[1])
    return _mutual_knn(t, s, _check_positive_int("k", k), _check_positive_int("block_size", block_size),
                       bool(one_to_one))


def mutual_nn(target_desc: np.ndarray, source_desc: np.ndarray, block_size: int = 2048) -> Matches:
    """Mutual nearest neighbours: (i, j) when each is the other's most similar (ties: lower index).

    Equal to ``mutual_knn(..., k=1)``; one-to-one by construction. Ordered by descending similarity.
    """
    return mutual_knn(target_desc, source_desc, k=1, block_size=block_size, one_to_one=False)


def nearest_neighbour(target_desc: np.ndarray, source_desc: np.ndarray, min_cosine: float = -1.0,
                      block_size: int = 2048) -> Matches:
    """Each source point assigned to its most similar target point (the paper's NN baseline, docs/method.md step 6).

    Args:
        target_desc: (Nt,D); source_desc: (Ns,D).
        min_cosine: pairs with similarity below this are dropped.
        block_size: source rows per similarity block.

    Returns:
        ``Matches`` with one pair per kept source (targets may repeat), ordered by descending
        similarity; among equally similar targets the lowest index wins. Empty when a side is empty.
    """
    t = as_descriptors("target_desc", target_desc)
    s = as_descriptors("source_desc", source_desc, t.shape[1])
    if not np.isfinite(min_cosine):
        raise InputError(f"min_cosine: must be finite, got {min_cosine!r}")
    return _nearest_neighbour(t, s, float(min_cosine), _check_positive_int("block_size", block_size))


# ---------------------------------------------------------------------------------------------
# the stage


def _fps_cap(m: Matches, p_cad: np.ndarray, cap: int, seed: int) -> Matches:
    """Keep at most ``cap`` pairs, by FPS over their source points; the order is kept.

    FPS may repeat an index when source points coincide (every remaining point is then at distance
    0); the repeats are replaced by the first not yet chosen pairs in order (highest similarity).
    """
    if len(m) <= cap:
        return m
    chosen = np.zeros(len(m), dtype=bool)
    chosen[fps(p_cad[m.source_idx], cap, seed=seed)] = True
    missing = cap - int(chosen.sum())
    if missing > 0:
        chosen[np.flatnonzero(~chosen)[:missing]] = True
    return m.take(np.flatnonzero(chosen))


def match(target_desc: np.ndarray, source_desc: np.ndarray, q_cam: np.ndarray, p_cad: np.ndarray,
          cfg: MatcherConfig | None = None) -> Correspondences:
    """Putative correspondences between target and source points (docs/method.md step 6).

    Args:
        target_desc: (Nt,D) descriptors of the target points (unit rows expected; normalised here).
        source_desc: (Ns,D) descriptors of the source points of the selected view.
        q_cam: (Nt,3) target points in the camera frame (metres).
        p_cad: (Ns,3) source points in the CAD frame.
        cfg: ``MatcherConfig``; ``cfg.method`` picks the matcher (see the module docstring).

    Returns:
        ``Correspondences`` ordered by descending similarity: ``q_cam``/``p_cad`` (K,3) float64,
        ``weights`` (K,) the cosine similarities, ``target_idx``/``source_idx`` (K,) int64 rows of
        the inputs. Possibly empty (an empty side, or nothing passes); the caller compares
        ``len()`` with ``cfg.min_matches``.

    Raises:
        InputError: wrong shapes, mismatched dimensions or counts, non-finite values.
    """
    cfg = cfg if cfg is not None else MatcherConfig()
    t = as_descriptors("target_desc", target_desc)
    s = as_descriptors("source_desc", source_desc, t.shape[1])
    q = _as_points("q_cam", q_cam, t.shape[0])
    p = _as_points("p_cad", p_cad, s.shape[0])
    if cfg.method == "mutual_knn":
        m = _fps_cap(_mutual_knn(t, s, cfg.k, cfg.block_size, True), p, cfg.max_matches, cfg.seed)
    elif cfg.method == "mutual_nn":
        m = _fps_cap(_mutual_knn(t, s, 1, cfg.block_size, False), p, cfg.max_matches, cfg.seed)
    elif cfg.method == "nn":
        ti_sub = fps(q, cfg.nn_max_points, seed=cfg.seed)
        si_sub = fps(p, cfg.nn_max_points, seed=cfg.seed)
        sub = _nearest_neighbour(t[ti_sub], s[si_sub], cfg.nn_min_cosine, cfg.block_size)
        m = Matches(ti_sub[sub.target_idx], si_sub[sub.source_idx], sub.similarity)
        m = _fps_cap(m, p, cfg.nn_max_matches, cfg.seed)
    else:  # MatcherConfig validates the method; this guards hand-built objects
        raise InputError(f"cfg.method: unknown matcher {cfg.method!r}")
    if len(m) == 0:
        return Correspondences.empty()
    return Correspondences(q[m.target_idx], p[m.source_idx], m.similarity.astype(np.float64),
                           m.target_idx.astype(np.int64), m.source_idx.astype(np.int64))
