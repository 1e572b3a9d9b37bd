"""Farthest point sampling (through torch-quickfps), deterministic for a given seed."""

from __future__ import annotations

import numpy as np
import torch
import torch_quickfps

from ..errors import InputError


def fps(points: np.ndarray, k: int, seed: int = 0, start_idx: int | None = None) -> np.ndarray:
    """Indices (min(k, N),) int64 of ``k`` farthest-point samples of ``points`` (N,D), D >= 1.

    The first sample is ``start_idx`` when given, else drawn from ``np.random.default_rng(seed)``;
    the same input and seed give the same indices, always distinct. ``N <= k`` returns ``arange(N)``.
    """
    pts = np.asarray(points)
    if pts.ndim != 2:
        raise InputError(f"fps: expected (N,D) points, got shape {pts.shape}")
    n = pts.shape[0]
    if k < 0:
        raise InputError(f"fps: k must be >= 0, got {k}")
    if n <= k:
        return np.arange(n, dtype=np.int64)
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.all(np.isfinite(pts)):
        raise InputError("fps: points contain NaN or inf")
    if start_idx is None:
        start_idx = int(np.random.default_rng(seed).integers(n))
    elif not 0 <= start_idx < n:
        raise InputError(f"fps: start_idx {start_idx} outside [0, {n})")
    x = torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32))
    idx = torch_quickfps.sample_idx(x, int(k), start_idx=int(start_idx)).numpy().astype(np.int64)
    # Coincident points make the sampler repeat indices once every remaining point is at distance
    # 0: keep the first occurrences and fill up with the unused indices in order (all equivalent).
    _, first = np.unique(idx, return_index=True)
    if len(first) < k:
        kept = idx[np.sort(first)]
        unused = np.setdiff1d(np.arange(n, dtype=np.int64), kept, assume_unique=True)
        idx = np.concatenate([kept, unused[: k - len(kept)]])
    return idx


def even_subsample(X: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` rows of ``X``, evenly spaced in its order (all of them when there are fewer)."""
    if len(X) <= n:
        return X
    return X[np.linspace(0, len(X) - 1, n).astype(np.int64)]
