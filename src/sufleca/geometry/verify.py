"""Geometric verification of a 9D pose against the observed points (our addition to METHOD §5).

The render selection of METHOD §5.4 commits to one view. Descriptors that confuse an object's
front with its back (a weak or untrained model, near-symmetric shapes) then give a consistent but
turned pose. With ``VerifyConfig.n_views > 1`` the aligner fits the best few views and keeps the
pose whose posed CAD surface explains most of the observed points: the agreement below.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..types import Transform9D


def agreement_threshold(X_cam: np.ndarray, tau_rel: float, tau_min: float) -> float:
    """``max(tau_min, tau_rel * median distance of X_cam (N,3) from its median)`` in metres."""
    X = np.asarray(X_cam, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or len(X) == 0:
        raise InputError(f"X_cam: expected a non-empty (N,3) array, got shape {X.shape}")
    spread = float(np.median(np.linalg.norm(X - np.median(X, axis=0), axis=1)))
    return max(float(tau_min), float(tau_rel) * spread)


def surface_agreement(X_cam: np.ndarray, P_cad: np.ndarray, T_cam_from_cad: Transform9D, tau: float) -> float:
    """Fraction of observed points (N,3, camera frame) within ``tau`` metres of the posed CAD
    surface samples ``T_cam_from_cad(P_cad)`` (M,3, CAD frame). In [0, 1]; 0 when either is empty."""
    X = np.asarray(X_cam, dtype=np.float64)
    P = np.asarray(P_cad, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"X_cam/P_cad: expected (N,3) and (M,3), got {X.shape} and {P.shape}")
    if not tau > 0:
        raise InputError(f"tau: must be > 0, got {tau}")
    P = P[np.isfinite(P).all(axis=1)]
    if len(X) == 0 or len(P) == 0:
        return 0.0
    d, _ = cKDTree(T_cam_from_cad.apply(P)).query(X, k=1, distance_upper_bound=tau)
    return float(np.mean(np.isfinite(d)))
