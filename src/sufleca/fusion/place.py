"""World positions of objects seen in several frames, with one depth-scale factor per frame.

A frame's fitted centre ``t`` of an object (world frame) is exact in direction from that frame's
camera centre ``o`` but not in distance: with a depth map off by a factor, the fit is off by the
same factor along the viewing ray, and so is every object of that frame. So each member m (an
object j(m) seen in a frame f(m)) is modelled as ``X_j = o_m + a_f d_m`` with ``d_m = t_m - o_m`` and
one unknown factor ``a_f`` per frame (1 = the frame's depth was right). The centres ``X`` and the
factors ``a`` minimise, by weighted linear least squares,

    sum_m  w_m h_m |o_m + a_f(m) d_m - X_j(m)|^2 / sigma_p^2  +  sum_f  (a_f - 1)^2 / sigma_a^2,

with ``h_m`` Huber weights on the residual norms (in units of sigma_p) updated over a few rounds.
Views of an object from different directions pin the factors down (a triangulation), and a frame's
factor is shared by all its objects; views along one direction leave the factors at the prior.
Factors are kept within [1/2, 2]. The scale of an object is then the weighted mean of its members'
scales with their frames' factors applied (a depth off by a factor scales the fit by it too).
"""

from __future__ import annotations

import dataclasses

import numpy as np

MAX_FACTOR = 2.0  # depth-scale factors are kept within [1/MAX_FACTOR, MAX_FACTOR]


@dataclasses.dataclass(frozen=True)
class Placement:
    """``X`` (n_objects,3) the world centres, ``depth_scales`` (n_frames,) the factors ``a_f``,
    ``residual_m`` (n,) the distance of each member's corrected centre from its object's centre."""

    X: np.ndarray
    depth_scales: np.ndarray
    residual_m: np.ndarray


def place_objects(t_world: np.ndarray, o_world: np.ndarray, weights: np.ndarray, objects: np.ndarray,
                  frames: np.ndarray, *, sigma_position_m: float = 0.05, sigma_depth_scale: float = 0.15,
                  huber: float = 2.0, iterations: int = 5) -> Placement:
    """Joint centres and per-frame factors (module docstring) of members with fitted centres
    ``t_world`` (n,3), camera centres ``o_world`` (n,3), weights (n,) > 0, object indices (n,) in
    0..J-1 and frame indices (n,) in 0..F-1."""
    t = np.asarray(t_world, dtype=np.float64)
    o = np.asarray(o_world, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    j = np.asarray(objects, dtype=np.int64)
    f = np.asarray(frames, dtype=np.int64)
    n, J, F = t.shape[0], int(j.max()) + 1, int(f.max()) + 1
    d = t - o
    h = np.ones(n)
    rows = np.arange(n)
    for _ in range(int(iterations)):
        A = np.zeros((3 * n + F, 3 * J + F))
        b = np.zeros(3 * n + F)
        sw = np.sqrt(w * h) / sigma_position_m
        for k in range(3):  # the k-th coordinate of every member: a_f d_mk - X_jk = -o_mk
            r = 3 * rows + k
            A[r, 3 * j + k] = -sw
            A[r, 3 * J + f] = d[:, k] * sw
            b[r] = -o[:, k] * sw
        A[3 * n + np.arange(F), 3 * J + np.arange(F)] = 1.0 / sigma_depth_scale
        b[3 * n:] = 1.0 / sigma_depth_scale
        x = np.linalg.lstsq(A, b, rcond=None)[0]
        X, a = x[:3 * J].reshape(J, 3), np.clip(x[3 * J:], 1.0 / MAX_FACTOR, MAX_FACTOR)
        res = np.linalg.norm(o + a[f][:, None] * d - X[j], axis=1)
        z = res / sigma_position_m
        h = np.where(z <= huber, 1.0, huber / np.maximum(z, 1e-12))
    C = o + a[f][:, None] * d  # centres with the (clipped) factors; each object's weighted mean
    wh = w * h
    X = np.stack([wh[j == k] @ C[j == k] / wh[j == k].sum() for k in range(J)])
    return Placement(X, a, np.linalg.norm(C - X[j], axis=1))


def place(t_world: np.ndarray, o_world: np.ndarray, weights: np.ndarray, *, sigma_position_m: float = 0.05,
          sigma_depth_scale: float = 0.15, huber: float = 2.0, iterations: int = 5) -> Placement:
    """One object seen by members of distinct frames (one factor each): ``X`` (1,3). One member: its
    own centre, factor 1."""
    t = np.asarray(t_world, dtype=np.float64)
    n = t.shape[0]
    if n == 1:
        return Placement(t[:1].copy(), np.ones(1), np.zeros(1))
    return place_objects(t, o_world, weights, np.zeros(n, dtype=np.int64), np.arange(n),
                         sigma_position_m=sigma_position_m, sigma_depth_scale=sigma_depth_scale, huber=huber,
                         iterations=iterations)
