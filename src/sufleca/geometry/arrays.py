"""Validation of corresponding point arrays shared by the solvers."""

from __future__ import annotations

import numpy as np

from ..errors import InputError


def point_pairs(a: np.ndarray, b: np.ndarray, a_name: str, b_name: str,
                finite: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Two (N,3) arrays of corresponding points as contiguous float64; InputError naming the
    argument on a wrong shape, a shape mismatch, or (``finite``) NaN or inf."""
    A = np.ascontiguousarray(a, dtype=np.float64)
    B = np.ascontiguousarray(b, dtype=np.float64)
    if A.ndim != 2 or A.shape[1] != 3:
        raise InputError(f"{a_name}: expected shape Nx3, got {A.shape}")
    if B.shape != A.shape:
        raise InputError(f"{b_name}: expected shape {A.shape} like {a_name}, got {B.shape}")
    if finite and not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise InputError(f"{a_name}/{b_name}: contain NaN or inf")
    return A, B


def match_weights(w: np.ndarray | None, n: int, finite: bool = True) -> np.ndarray | None:
    """Per-match weights (n,) as float64 (``None`` stays ``None``); InputError on another shape or,
    with ``finite``, on NaN, inf or a negative weight."""
    if w is None:
        return None
    W = np.asarray(w, dtype=np.float64)
    if W.shape != (n,):
        raise InputError(f"weights: expected shape ({n},), got {W.shape}")
    if finite and (not np.all(np.isfinite(W)) or np.any(W < 0)):
        raise InputError("weights: must be finite and >= 0")
    return W
