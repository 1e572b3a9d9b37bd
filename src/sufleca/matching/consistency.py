"""Geometric consistency of putative correspondences (docs/method.md step 7).

Correspondences (q_i, p_i), q_i in the camera frame and p_i in the CAD frame, related by the
unknown ``q = R diag(s) p + t``. For a pair (i, j), ``‖q_i − q_j‖² = Σ_k s_k² Δ_k²`` with
``Δ = p_i − p_j``; under a single isotropic scale ŝ, ``‖q_i − q_j‖² = ŝ² ‖p_i − p_j‖²``.

1. ``scale_mode``: ŝ = exp(mode of ψ_ij = ½ log(‖q_i − q_j‖² / ‖p_i − p_j‖²)) over all pairs i < j,
   the mode being the centre of the fullest bin of an ``n_bins`` histogram over the range of ψ.
2. ``consensus_graph``: G_ij = 1 when |‖q_i − q_j‖² − ŝ²‖p_i − p_j‖²| / (ŝ²‖p_i − p_j‖²) < β.
3. ``max_clique`` (``clique.py``) on G, under an expansion budget.
4. ``gate``: e_i = fraction of the clique C (without i) adjacent to i; keep e_i ≥ δ.

``filter_correspondences`` runs the four steps on a ``Correspondences`` set.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numba import njit

from ..config import FilterConfig
from ..errors import InputError
from ..geometry.arrays import point_pairs
from ..types import Correspondences
from .clique import check_adjacency, max_clique_unchecked


@dataclasses.dataclass(frozen=True)
class FilterInfo:
    """What ``filter_correspondences`` did.

    scale: ŝ from ``scale_mode`` (None when undefined or the filter is disabled); clique_size: |C|;
    n_kept: correspondences returned; expansions: branch-and-bound search nodes; exact: the clique
    search finished within its budget (True when no search ran); gate_applied: the gated subset
    was returned (False: the filter is disabled, could not run, or the gate left fewer than
    ``min_gated`` and every correspondence was kept).
    """

    scale: float | None
    clique_size: int
    n_kept: int
    expansions: int
    exact: bool
    gate_applied: bool = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _as_pairs(q: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return point_pairs(q, p, "q", "p")


@njit(cache=True, nogil=True, inline="always")
def _pair_sq_dists(q, p, i, j):
    """(‖q_i−q_j‖², ‖p_i−p_j‖²)."""
    a0 = q[i, 0] - q[j, 0]
    a1 = q[i, 1] - q[j, 1]
    a2 = q[i, 2] - q[j, 2]
    b0 = p[i, 0] - p[j, 0]
    b1 = p[i, 1] - p[j, 1]
    b2 = p[i, 2] - p[j, 2]
    return a0 * a0 + a1 * a1 + a2 * a2, b0 * b0 + b1 * b1 + b2 * b2


@njit(cache=True, nogil=True)
def _pair_psi(q, p):
    """ψ_ij = ½ log(‖q_i−q_j‖² / ‖p_i−p_j‖²) (K,) over pairs i < j with both distances > 0."""
    n = q.shape[0]
    psi = np.empty(max(n * (n - 1) // 2, 0))
    k = 0
    for i in range(n):
        for j in range(i + 1, n):
            dq, dp = _pair_sq_dists(q, p, i, j)
            if dq > 0.0 and dp > 0.0:
                psi[k] = 0.5 * np.log(dq / dp)
                k += 1
    return psi[:k]


@njit(cache=True, nogil=True)
def _mode_centre(psi, n_bins):
    """Centre of the fullest of ``n_bins`` equal bins over [min ψ, max ψ] (K >= 1 values).

    Bin b holds lo + b w <= ψ < lo + (b+1) w (the last bin also holds hi); ties go to the lowest
    bin; (lo + hi) / 2 when all values are equal.
    """
    lo = psi[0]
    hi = psi[0]
    for t in range(psi.shape[0]):
        lo = min(lo, psi[t])
        hi = max(hi, psi[t])
    if hi - lo <= 1e-12 * max(1.0, abs(lo)):
        return 0.5 * (lo + hi)
    counts = np.zeros(n_bins, dtype=np.int64)
    inv_w = n_bins / (hi - lo)
    for t in range(psi.shape[0]):
        b = int((psi[t] - lo) * inv_w)
        counts[min(max(b, 0), n_bins - 1)] += 1
    best = 0
    for b in range(1, n_bins):
        if counts[b] > counts[best]:
            best = b
    return lo + (best + 0.5) * ((hi - lo) / n_bins)


@njit(cache=True, nogil=True)
def _graph_from(q, p, s2, beta):
    """(N,N) bool: |‖q_i−q_j‖² − s2 ‖p_i−p_j‖²| < beta s2 ‖p_i−p_j‖² for i != j."""
    n = q.shape[0]
    adj = np.zeros((n, n), dtype=np.bool_)
    for i in range(n):
        for j in range(i + 1, n):
            dq, dp = _pair_sq_dists(q, p, i, j)
            pred = s2 * dp
            if abs(dq - pred) < beta * pred:
                adj[i, j] = True
                adj[j, i] = True
    return adj


def _scale_from(q: np.ndarray, p: np.ndarray, n_bins: int) -> float | None:
    psi = _pair_psi(q, p)
    return float(np.exp(_mode_centre(psi, int(n_bins)))) if psi.size else None


def _check_bins(n_bins: int) -> int:
    if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 1:
        raise InputError(f"n_bins: must be an integer >= 1, got {n_bins!r}")
    return int(n_bins)


def _check_scale_beta(scale: float, beta: float) -> None:
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"scale: must be finite and > 0, got {scale!r}")
    if not (np.isfinite(beta) and beta > 0):
        raise InputError(f"beta: must be finite and > 0, got {beta!r}")


def scale_mode(q: np.ndarray, p: np.ndarray, n_bins: int = 60) -> float | None:
    """Dominant isotropic scale ŝ between matched point sets (docs/method.md step 7).

    Args:
        q: (N,3) target points (camera frame); p: (N,3) matched source points (CAD frame).
        n_bins: histogram bins over [min ψ, max ψ].

    Returns:
        ŝ = exp(centre of the fullest bin of ψ_ij = ½ log(‖q_i−q_j‖²/‖p_i−p_j‖²)) over pairs i < j,
        skipping pairs with a zero distance on either side. The bins split [min ψ, max ψ] into
        ``n_bins`` equal half-open intervals (the last one closed); ties go to the lowest bin;
        exp(ψ) when all ψ are equal. None when no pair is usable (N < 2, coincident points).
    """
    qa, pa = _as_pairs(q, p)
    n_bins = _check_bins(n_bins)
    if qa.shape[0] < 2:
        return None
    return _scale_from(qa, pa, n_bins)


def consensus_graph(q: np.ndarray, p: np.ndarray, scale: float, beta: float) -> np.ndarray:
    """Consensus graph of correspondences under the isotropic scale ``scale`` (docs/method.md step 7).

    Args:
        q: (N,3) target points; p: (N,3) source points; scale: ŝ > 0; beta: relative tolerance > 0.

    Returns:
        (N,N) bool, symmetric, False on the diagonal: G_ij when
        |‖q_i−q_j‖² − ŝ²‖p_i−p_j‖²| < β ŝ²‖p_i−p_j‖² (so pairs with p_i = p_j are never adjacent).
    """
    qa, pa = _as_pairs(q, p)
    _check_scale_beta(scale, beta)
    return _graph_from(qa, pa, float(scale) ** 2, float(beta))


def _check_clique(c_idx: np.ndarray, n: int) -> np.ndarray:
    c = np.unique(np.asarray(c_idx, dtype=np.int64).reshape(-1))
    if c.size and (c.min() < 0 or c.max() >= n):
        raise InputError(f"clique_idx: indices must lie in [0, {n}), got range [{c.min()}, {c.max()}]")
    return c


def _agreement(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    n = a.shape[0]
    if c.size == 0:
        return np.zeros(n)
    hits = a[:, c].sum(axis=1).astype(np.float64)
    in_c = np.zeros(n, dtype=bool)
    in_c[c] = True
    denom = np.where(in_c, c.size - 1, c.size)
    return np.where(denom > 0, hits / np.maximum(denom, 1), 1.0)


def _gate(a: np.ndarray, c: np.ndarray, delta: float, min_gated: int) -> tuple[np.ndarray, bool]:
    keep = np.flatnonzero(_agreement(a, c) >= delta).astype(np.int64)
    if c.size == 0 or keep.size < min_gated:
        return np.arange(a.shape[0], dtype=np.int64), False
    return keep, True


def agreement(adj: np.ndarray, clique_idx: np.ndarray) -> np.ndarray:
    """(N,) float64 e_i: the fraction of the clique C (without i) adjacent to node i.

    e_i = |{j in C, j != i : G_ij}| / |C \\ {i}|, hence 1 on the clique (also for a one-node
    clique); all zeros for an empty clique.
    """
    a = check_adjacency(adj)
    return _agreement(a, _check_clique(clique_idx, a.shape[0]))


def gate(adj: np.ndarray, clique_idx: np.ndarray, delta: float, min_gated: int = 7) -> np.ndarray:
    """Correspondences agreeing with the clique (docs/method.md step 7).

    The gated set is {i : e_i >= delta} over all nodes, e_i from ``agreement``. It is applied only
    when at least ``min_gated`` nodes survive; otherwise the gate is not applied and every node is
    kept, as in the authors' release, which then hands the unfiltered set to RANSAC. (The gated
    set always contains the clique, so falling back to the clique alone would leave even fewer.)

    Args:
        adj: (N,N) bool consensus graph; clique_idx: (K,) int node indices of a clique;
        delta: threshold in [0, 1]; min_gated: integer >= 1.

    Returns:
        (M,) int64 sorted node indices to keep. An empty clique keeps every node.
    """
    a = check_adjacency(adj)
    c = _check_clique(clique_idx, a.shape[0])
    if not (np.isfinite(delta) and 0 <= delta <= 1):
        raise InputError(f"delta: must be in [0, 1], got {delta!r}")
    if isinstance(min_gated, bool) or not isinstance(min_gated, (int, np.integer)) or min_gated < 1:
        raise InputError(f"min_gated: must be an integer >= 1, got {min_gated!r}")
    return _gate(a, c, float(delta), int(min_gated))[0]


def filter_correspondences(corr: Correspondences, cfg: FilterConfig | None = None
                           ) -> tuple[Correspondences, FilterInfo]:
    """Scale mode, consensus graph, bounded maximum clique and gate (docs/method.md step 7).

    Args:
        corr: putative correspondences (``q_cam`` (N,3) camera frame, ``p_cad`` (N,3) CAD frame).
        cfg: ``FilterConfig`` (n_bins, beta, clique_budget, delta, min_gated, enabled).

    Returns:
        ``(kept, info)``: ``kept`` a subset of ``corr`` in its original order; ``info`` a
        ``FilterInfo``. ``cfg.enabled`` False returns ``corr`` unchanged; so do fewer than 2
        correspondences or no usable pair for the scale (nothing can be tested), and a gate that
        would leave fewer than ``cfg.min_gated`` (see ``gate``).
    """
    cfg = cfg if cfg is not None else FilterConfig()
    n = len(corr)
    if not cfg.enabled:
        return corr, FilterInfo(None, 0, n, 0, True, False)
    if n < 2:
        return corr, FilterInfo(None, 0, n, 0, True, False)
    qa, pa = _as_pairs(corr.q_cam, corr.p_cad)
    scale = _scale_from(qa, pa, cfg.n_bins)
    if scale is None:
        return corr, FilterInfo(None, 0, n, 0, True, False)
    adj = _graph_from(qa, pa, scale ** 2, float(cfg.beta))
    clique = max_clique_unchecked(adj, cfg.clique_budget)  # symmetric with a False diagonal by construction
    keep, applied = _gate(adj, clique.nodes, cfg.delta, cfg.min_gated)
    out = corr.subset(keep) if applied else corr
    return out, FilterInfo(float(scale), clique.size, int(keep.size), clique.expansions, clique.exact,
                           applied)
