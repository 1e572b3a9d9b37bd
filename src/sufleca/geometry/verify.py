"""Geometric verification of a 9D pose against the observed points (our addition to docs/method.md).

The render selection of docs/method.md step 5 commits to one view. Descriptors that confuse an object's
front with its back (a weak or untrained model, near-symmetric shapes) then give a consistent but
turned pose. With ``VerifyConfig.n_views > 1`` the aligner fits the best few views and verification
(step 10) keeps the best: ``turned_pose`` serves both modes, the agreement, free-space and
translation-ICP functions below the point-agreement mode (``verification.points``).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import Camera, Transform9D
from .camera import project
from .transforms import rotation_about_axis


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
    from scipy.spatial import cKDTree  # here: a one-shot render-mode align never loads scipy.spatial

    d, _ = cKDTree(T_cam_from_cad.apply(P)).query(X, k=1, distance_upper_bound=tau)
    return float(np.mean(np.isfinite(d)))


def turned_pose(T_cam_from_cad: Transform9D, quarter_turns: int, *, lo_cad: np.ndarray, hi_cad: np.ndarray,
                up_cad: np.ndarray | None = None) -> Transform9D:
    """The pose of the CAD turned by ``quarter_turns`` x 90 degrees about its up axis through the
    centre of its box ``[lo_cad, hi_cad]`` (CAD frame), with the per-axis scale chosen so that the
    posed box occupies the same region of the camera frame as under ``T_cam_from_cad``.

    up_cad: (3,) the CAD's up direction, a signed coordinate axis (``Mesh.up``; default +Y). A turn
    of an odd number of quarters exchanges the roles of the two horizontal extents (x and z for a
    +Y-up CAD, x and y for +Z-up): the new scale of one is ``s_other * extent_other / extent_own``,
    so an observed footprint keeps its size. ``T.apply(P)`` of the box centre is unchanged.
    Degenerate (zero) extents keep the old scale.
    """
    lo = np.asarray(lo_cad, dtype=np.float64)
    hi = np.asarray(hi_cad, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi < lo):
        raise InputError(f"lo_cad/hi_cad: expected (3,) with hi >= lo, got {lo.tolist()} and {hi.tolist()}")
    up = np.array([0.0, 1.0, 0.0]) if up_cad is None else np.asarray(up_cad, dtype=np.float64)
    axis = int(np.argmax(np.abs(up)))
    if up.shape != (3,) or not np.isclose(abs(up[axis]), 1.0) or np.count_nonzero(up) != 1:
        raise InputError(f"up_cad: expected a signed coordinate axis, got {up.tolist()}")
    k = int(quarter_turns) % 4
    if k == 0:
        return T_cam_from_cad
    c, s, ext = (lo + hi) / 2, T_cam_from_cad.s, hi - lo
    R_turn = np.rint(rotation_about_axis(up, k * np.pi / 2))
    s_new = s.copy()
    a, b = [i for i in range(3) if i != axis]
    if k % 2 == 1 and ext[a] > 0 and ext[b] > 0:
        s_new[a], s_new[b] = s[b] * ext[b] / ext[a], s[a] * ext[a] / ext[b]
    R_new = T_cam_from_cad.R @ R_turn
    t_new = T_cam_from_cad.apply(c[None])[0] - R_new @ (s_new * c)
    return Transform9D(R_new, t_new, s_new)


def free_space_violation(depth: np.ndarray, camera: Camera, P_cad: np.ndarray, *, T_cam_from_cad: Transform9D,
                         tau: float) -> float:
    """Fraction of the posed CAD surface samples that lie in observed free space.

    ``T_cam_from_cad(P_cad)`` (M,3) are projected into ``depth`` (H,W metres, 0 = invalid); a sample
    is in free space when the observed depth at its pixel is larger than its own depth by more than
    ``tau`` metres: the camera sees through the place where the CAD would be solid. Samples behind
    the camera, outside the image or on invalid depth are not counted. In [0, 1]; 0 when none counts.
    """
    D = np.asarray(depth)
    if D.ndim != 2 or D.shape != (camera.height, camera.width):
        raise InputError(f"depth: expected ({camera.height}, {camera.width}), got {D.shape}")
    if not tau > 0:
        raise InputError(f"tau: must be > 0, got {tau}")
    P = np.asarray(P_cad, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"P_cad: expected (M,3), got {P.shape}")
    P = P[np.isfinite(P).all(axis=1)]
    if len(P) == 0:
        return 0.0
    uv, z = project(T_cam_from_cad.apply(P), camera)
    ok = np.isfinite(uv).all(axis=1) & (z > 0)
    u = np.floor(uv[ok, 0]).astype(np.int64)
    v = np.floor(uv[ok, 1]).astype(np.int64)
    z = z[ok]
    inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    d_obs = D[v[inside], u[inside]].astype(np.float64)
    z = z[inside]
    valid = d_obs > 0
    if not valid.any():
        return 0.0
    return float(np.mean(d_obs[valid] > z[valid] + tau))


def refine_translation(X_cam: np.ndarray, P_cad: np.ndarray, T_cam_from_cad: Transform9D, *, tau: float,
                       iters: int = 10, reach: float = 3.0) -> Transform9D:
    """Translation-only ICP of the posed CAD surface onto the observed points.

    Each iteration pairs every observed point (N,3, camera frame) with its nearest posed surface
    sample ``T(P_cad)`` (M,3 CAD frame) within ``reach * tau`` metres and moves the pose by the mean
    offset of those pairs; rotation and scale stay. The reach shrinks linearly to ``tau`` over the
    iterations (coarse to fine). It stops early when the step is under 0.1 mm, or when fewer than 10
    points pair (then the pose is returned as it stands). Pure: returns a new ``Transform9D``.
    """
    X = np.asarray(X_cam, dtype=np.float64)
    P = np.asarray(P_cad, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3 or P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"X_cam/P_cad: expected (N,3) and (M,3), got {X.shape} and {P.shape}")
    if not tau > 0 or not reach >= 1:
        raise InputError(f"tau/reach: must be > 0 and >= 1, got {tau} and {reach}")
    P = P[np.isfinite(P).all(axis=1)]
    T = T_cam_from_cad
    if len(P) == 0 or len(X) == 0:
        return T
    from scipy.spatial import cKDTree

    tree = cKDTree(T.apply(P))  # a translation moves every sample alike: query X - offset instead
    offset = np.zeros(3)
    for i in range(int(iters)):
        r = tau * (reach - (reach - 1) * i / max(1, iters - 1))
        d, idx = tree.query(X - offset, k=1, distance_upper_bound=r)
        hit = np.isfinite(d)
        if hit.sum() < 10:
            break
        step = np.mean((X - offset)[hit] - tree.data[idx[hit]], axis=0)
        offset = offset + step
        if np.linalg.norm(step) < 1e-4:
            break
    return Transform9D(T.R, T.t + offset, T.s)
