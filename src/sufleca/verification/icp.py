"""The compiled inner loop of the refinement's ICP (``refine.icp_round``): its nearest-neighbour
pairing and its Gauss-Newton steps, one call per round.

``nearest_pairs`` answers the two searches of ``refine.surface_pairs`` (every observed point's
nearest posed visible point, every posed visible point's nearest observed point) in one pass over a
uniform grid of cell side ``radius`` on the posed points: the points within ``radius`` of a point lie
in its cell or the 26 around it, so each pair within ``radius`` is met once, from its observed
point, and updates both ends' nearest neighbour. That is exactly what the pairing reads (a point
pairs only within ``radius``), except for an observed point the render does not cover, whose
silhouette pair has no reach: it is searched over every posed point when the grid has none near it.
The pairs are those of scipy k-d trees (a tie between equidistant neighbours keeps the lower index).

``icp_round`` runs the steps: per step the pairing, then the normal equations ``Σ J_iᵀ W_i J_i``
and ``−Σ J_iᵀ W_i r_i`` of ``geometry.procrustes.gauss_newton_plane_step`` summed pair by pair
(no (M,3,9) Jacobian or (M,3,3) weight arrays), the same solve and the same update. The poses are
that function's up to the order of floating-point sums (1e-13 here).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..types import Transform9D

MAX_GRID_CELLS = 1 << 18  # a grid over more cells than this gets larger cells (still exact, only slower)


@njit(cache=True, nogil=True)
def _grid(Y, h):
    """A uniform grid of cell side >= ``h`` over points ``Y`` (M,3): its origin, cell side, cells per
    axis, and the points sorted by cell (``order``, with ``start[c]:start[c+1]`` those of cell c)."""
    M = Y.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for k in range(3):
        lo[k] = Y[0, k]
        hi[k] = Y[0, k]
    for m in range(1, M):
        for k in range(3):
            lo[k] = min(lo[k], Y[m, k])
            hi[k] = max(hi[k], Y[m, k])
    dims = np.empty(3, dtype=np.int64)
    while True:
        n = 1
        for k in range(3):
            dims[k] = int((hi[k] - lo[k]) / h) + 1
            n *= dims[k]
        if n <= MAX_GRID_CELLS:
            break
        h *= 2.0
    cell = np.empty(M, dtype=np.int64)
    start = np.zeros(n + 1, dtype=np.int64)
    for m in range(M):
        c = 0
        for k in range(3):
            ck = min(int((Y[m, k] - lo[k]) / h), dims[k] - 1)
            c = c * dims[k] + ck
        cell[m] = c
        start[c + 1] += 1
    for c in range(n):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(M, dtype=np.int64)
    for m in range(M):
        order[fill[cell[m]]] = m
        fill[cell[m]] += 1
    return lo, h, dims, start, order


@njit(cache=True, nogil=True)
def _nearest_all(x, Y):
    """The index of the nearest point of ``Y`` (M,3) to ``x`` (3,) (ties: the lower index)."""
    best, bj = np.inf, -1
    for j in range(Y.shape[0]):
        d = (x[0] - Y[j, 0]) ** 2 + (x[1] - Y[j, 1]) ** 2 + (x[2] - Y[j, 2]) ** 2
        if d < best:
            best, bj = d, j
    return bj


@njit(cache=True, nogil=True)
def _pairing(Q, X, uncovered, free, radius):
    """``nearest_pairs`` (below) in one pass over the pairs within ``radius``: each observed point is
    looked up in a grid over ``Q`` and every posed point it meets there updates its own nearest
    observed point too (the relation is symmetric)."""
    N, K = X.shape[0], Q.shape[0]
    r2 = radius * radius
    lo, h, dims, start, order = _grid(Q, radius)
    Qs = np.empty((K, 3))
    for e in range(K):
        for k in range(3):
            Qs[e, k] = Q[order[e], k]
    j = np.full(N, -1, dtype=np.int64)
    use_o = np.zeros(N, dtype=np.bool_)
    i = np.full(K, -1, dtype=np.int64)
    d_m = np.full(K, np.inf)
    for o in range(N):
        x0, x1, x2 = X[o, 0], X[o, 1], X[o, 2]
        c0 = int(np.floor((x0 - lo[0]) / h))
        c1 = int(np.floor((x1 - lo[1]) / h))
        c2 = int(np.floor((x2 - lo[2]) / h))
        best, bj = np.inf, -1
        for a in range(max(c0 - 1, 0), min(c0 + 2, dims[0])):
            for b in range(max(c1 - 1, 0), min(c1 + 2, dims[1])):
                base = (a * dims[1] + b) * dims[2]
                lo_c, hi_c = max(c2 - 1, 0), min(c2 + 2, dims[2])
                if lo_c >= hi_c:
                    continue
                for e in range(start[base + lo_c], start[base + hi_c]):
                    d = (x0 - Qs[e, 0]) ** 2 + (x1 - Qs[e, 1]) ** 2 + (x2 - Qs[e, 2]) ** 2
                    if d > r2:
                        continue
                    m = order[e]
                    if d < best or (d == best and m < bj):
                        best, bj = d, m
                    if d < d_m[m]:  # observed points come in index order: ties keep the lower
                        d_m[m], i[m] = d, o
        if bj >= 0 and np.sqrt(best) <= radius:
            j[o], use_o[o] = bj, True
        elif uncovered[o]:
            j[o], use_o[o] = _nearest_all(X[o], Q), True
    use_m = free.copy()
    for m in range(K):
        if free[m]:
            i[m] = -1
        elif i[m] >= 0 and np.sqrt(d_m[m]) <= radius:
            use_m[m] = True
        else:
            i[m] = -1
    return j, use_o, i, use_m


def nearest_pairs(Q: np.ndarray, X: np.ndarray, uncovered: np.ndarray, free: np.ndarray,
                  radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pairing of ``refine.surface_pairs``: posed visible points ``Q`` (K,3) and observed points
    ``X`` (N,3), one frame. Returns ``j`` (N,) each observed point's nearest posed point and
    ``use_o`` (N,) whether it pairs (within ``radius``, or at any distance where ``uncovered``), then
    ``i`` (K,) each posed point's nearest observed point and ``use_m`` (K,) whether it pairs (within
    ``radius``, or always where ``free``: its target is elsewhere); an index is -1 where it does not
    pair. Exact: a point's nearest neighbour within ``radius``, as a k-d tree finds it."""
    Q = np.ascontiguousarray(Q, dtype=np.float64)
    X = np.ascontiguousarray(X, dtype=np.float64)
    unc = np.ascontiguousarray(uncovered, dtype=np.bool_)
    fr = np.ascontiguousarray(free, dtype=np.bool_)
    if len(Q) == 0 or len(X) == 0 or not radius > 0:
        return np.full(len(X), -1, np.int64), unc & (len(Q) > 0), np.full(len(Q), -1, np.int64), fr.copy()
    return _pairing(Q, X, unc, fr, float(radius))


@njit(cache=True, nogil=True)
def _accumulate(A, g, J, WJ, p, q, n, a, b, R, s, t):
    """Add one pair's ``J_iᵀ W_i J_i`` to the upper triangle of ``A`` (9,9) and ``−J_iᵀ W_i r_i`` to
    ``g`` (9,): CAD point ``p``, target ``q``, normal ``n`` (3,), ``W_i = a n nᵀ + b I``; ``J``, ``WJ``
    (3,9) are scratch (``J``'s zeros and −I block preset)."""
    u0 = R[0, 0] * s[0] * p[0] + R[0, 1] * s[1] * p[1] + R[0, 2] * s[2] * p[2]
    u1 = R[1, 0] * s[0] * p[0] + R[1, 1] * s[1] * p[1] + R[1, 2] * s[2] * p[2]
    u2 = R[2, 0] * s[0] * p[0] + R[2, 1] * s[1] * p[1] + R[2, 2] * s[2] * p[2]
    r0, r1, r2 = q[0] - u0 - t[0], q[1] - u1 - t[1], q[2] - u2 - t[2]
    J[0, 1], J[0, 2] = -u2, u1
    J[1, 0], J[1, 2] = u2, -u0
    J[2, 0], J[2, 1] = -u1, u0
    for k in range(3):
        for c in range(3):
            J[k, 6 + c] = -R[k, c] * p[c]
    for c in range(9):  # W J = a n (nᵀ J) + b J
        nj = n[0] * J[0, c] + n[1] * J[1, c] + n[2] * J[2, c]
        for k in range(3):
            WJ[k, c] = a * n[k] * nj + b * J[k, c]
    for c in range(9):
        for d in range(c, 9):
            A[c, d] += J[0, c] * WJ[0, d] + J[1, c] * WJ[1, d] + J[2, c] * WJ[2, d]
        g[c] -= WJ[0, c] * r0 + WJ[1, c] * r1 + WJ[2, c] * r2


@njit(cache=True, nogil=True)
def _scratch():
    """Zeroed normal equations (9,9), (9,) and the per-pair scratch ``J`` (with its −I block), ``WJ``."""
    A = np.zeros((9, 9))
    g = np.zeros(9)
    J = np.zeros((3, 9))
    for k in range(3):
        J[k, 3 + k] = -1.0
    return A, g, J, np.zeros((3, 9))


@njit(cache=True, nogil=True)
def _symmetrise(A):
    """Copy the upper triangle of ``A`` (9,9) into the lower."""
    for c in range(9):
        for d in range(c):
            A[c, d] = A[d, c]


@njit(cache=True, nogil=True)
def _system(P, N, free, Q_free, X, uncovered, R, s, t, R_since, radius, sil_w, reg):
    """The normal equations of the pairs at (R, s, t) and their number (``icp_round``)."""
    K = P.shape[0]
    Q = np.empty((K, 3))
    NT = np.empty((K, 3))
    for m in range(K):
        for k in range(3):
            Q[m, k] = R[k, 0] * s[0] * P[m, 0] + R[k, 1] * s[1] * P[m, 1] + R[k, 2] * s[2] * P[m, 2] + t[k]
            NT[m, k] = R_since[k, 0] * N[m, 0] + R_since[k, 1] * N[m, 1] + R_since[k, 2] * N[m, 2]
    j, use_o, i, use_m = _pairing(Q, X, uncovered, free, radius)
    A, g, J, WJ = _scratch()
    n_pairs = 0
    for o in range(X.shape[0]):  # observed points first, then visible points (surface_pairs' order)
        if use_o[o]:
            sil = uncovered[o]
            _accumulate(A, g, J, WJ, P[j[o]], X[o], NT[j[o]], 0.0 if sil else 1.0, sil_w if sil else reg, R, s, t)
            n_pairs += 1
    for m in range(K):
        if use_m[m]:
            sil = free[m]
            _accumulate(A, g, J, WJ, P[m], Q_free[m] if sil else X[i[m]], NT[m], 0.0 if sil else 1.0,
                        sil_w if sil else reg, R, s, t)
            n_pairs += 1
    _symmetrise(A)
    return A, g, n_pairs


@njit(cache=True, nogil=True)
def _rotation_step(R, w):
    """``exp([w]_×) R`` (Rodrigues, as ``geometry.transforms.rotation_about_axis``)."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if theta < 1e-15:
        return R.copy()
    a = w / theta
    a = a / np.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    dR = np.eye(3) + np.sin(theta) * Kx + (1 - np.cos(theta)) * (Kx @ Kx)
    return dR @ R


@njit(cache=True, nogil=True)
def _icp_round_kernel(P, N, free, Q_free, X, uncovered, R, s, t, R_render, radius, sil_w, reg, steps, min_pairs):
    R, s, t = R.copy(), s.copy(), t.copy()
    moved = 0
    for _ in range(steps):
        A, g, n_pairs = _system(P, N, free, Q_free, X, uncovered, R, s, t, R @ R_render.T, radius, sil_w, reg)
        if n_pairs < min_pairs:
            break
        tr = 0.0
        for c in range(9):
            tr += A[c, c]
        try:
            dx = np.linalg.solve(A + 1e-12 * tr * np.eye(9), g)
        except Exception:  # noqa: BLE001 - numba raises LinAlgError as Exception: singular, no later step moves either
            break
        ok = True
        for c in range(9):
            ok = ok and np.isfinite(dx[c])
        for k in range(3):
            ok = ok and s[k] + dx[6 + k] > 0
        if not ok:
            break
        R = _rotation_step(R, dx[:3])
        t = t + dx[3:6]
        s = s + dx[6:9]
        moved += 1
    return R, t, s, moved


def icp_round(P: np.ndarray, N: np.ndarray, free: np.ndarray, Q_free: np.ndarray, X: np.ndarray, *,
              uncovered: np.ndarray, T: Transform9D, R_render: np.ndarray, radius: float, steps: int,
              silhouette_weight: float, point_regulariser: float, min_pairs: int) -> Transform9D:
    """``steps`` Gauss-Newton steps from ``T`` over the pairs of ``refine.surface_pairs``, made again at
    each step, all in one compiled call: visible surface ``P`` (K,3) CAD frame, ``N`` (K,3) its
    camera-frame normals at the render's rotation ``R_render``, ``free`` (K,) and ``Q_free`` (K,3) its
    free-space points and their targets; observed points ``X`` (N,3) and which of them the render
    does not cover (``uncovered`` (N,)). Surface pairs weigh 1 point-to-plane plus
    ``point_regulariser`` point-to-point, silhouette pairs ``silhouette_weight`` point-to-point. Each
    step is ``geometry.procrustes.gauss_newton_plane_step``'s (the same sums, one pair at a time,
    without its (M,3,9) Jacobians); the steps end early at fewer than ``min_pairs`` pairs, a singular
    system or a scale that would turn non-positive. Returns ``T`` itself when no step moved it."""
    f = np.ascontiguousarray
    R, t, s, moved = _icp_round_kernel(
        f(P, dtype=np.float64), f(N, dtype=np.float64), f(free, dtype=np.bool_), f(Q_free, dtype=np.float64),
        f(X, dtype=np.float64), f(uncovered, dtype=np.bool_), f(T.R, dtype=np.float64), f(T.s, dtype=np.float64),
        f(T.t, dtype=np.float64), f(R_render, dtype=np.float64), float(radius), float(silhouette_weight),
        float(point_regulariser), int(steps), int(min_pairs))
    return T if moved == 0 else Transform9D(R, t, s)
