"""Procrustes solvers for 3D-3D correspondences: similarity (Umeyama) and anisotropic 9D.

Vector convention everywhere in this module: ``q ≈ R diag(s) p + t`` with ``p`` (N,3) the source
points in the CAD frame (``p_cad``), ``q`` (N,3) the target points in the camera frame (``q_cam``),
``R`` (3,3) a rotation, ``s`` (3,) per-axis scales > 0 and ``t`` (3,) metres. The result is a
``Transform9D`` named ``T_cam_from_cad`` by the callers.

Solvers
- ``umeyama``: weighted least-squares similarity (isotropic scale) or rigid transform, closed form
  (Umeyama, "Least-squares estimation of transformation parameters between two point patterns",
  TPAMI 1991), reflection fixed.
- ``fit_anisotropic`` / ``fit_anisotropic_batch``: the linear 9D solver of docs/method.md step 8, used as
  the minimal solver of the RANSAC (>= 4 points): the least-squares linear map
  ``A = (Q Pᵀ)(P Pᵀ)⁻¹`` of the centred points, ``R`` the rotation of A's polar decomposition
  (reflection fixed), ``s_k = Σ_i (Rᵀ q_i)_k p_ik / Σ_i p_ik²`` and ``t = q̄ − R S p̄``. It is exact on
  noise-free data and a good, but not optimal, estimate on noisy data.
- ``refit_anisotropic``: the weighted least-squares optimum ``min Σ w_i ‖q_i − R S p_i − t‖²`` by
  block-coordinate descent followed by damped Newton steps on SO(3); translation and scales are
  eliminated in closed form, so after one pass over the points it works on 3x3 moments.

The numerical kernels are numba-compiled (``cache=True``: the first call in a fresh install
compiles them once, a few seconds; later processes load the cache).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from ..errors import InputError
from ..types import Transform9D
from .arrays import match_weights, point_pairs
from .fit_score import pose_jacobian
from .transforms import rotation_about_axis

# Numerical degeneracy of the single-problem solvers: a centred point set whose thinnest direction
# is below this fraction of its widest (ratio of singular values) is treated as coplanar/collinear.
# The tests work on Gram matrices (squared singular values), so ratios below ~1e-7 are not resolved.
DEFAULT_DEGENERACY_TOL = 1e-6


# ---------------------------------------------------------------------------------------------
# numba kernels (3x3 linear algebra without LAPACK calls, so that a batch costs ~1 µs / problem)
# ---------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _sym_eig3(a, lam, V):
    """Eigen-decomposition of the symmetric 3x3 ``a`` (overwritten) by cyclic Jacobi rotations.

    Writes eigenvalues into ``lam`` (3,) sorted descending and unit eigenvectors into the columns of
    ``V`` (3,3), so that ``a_in = V diag(lam) Vᵀ``.
    """
    for i in range(3):
        for j in range(3):
            V[i, j] = 1.0 if i == j else 0.0
    for _sweep in range(50):
        off = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
        diag = a[0, 0] * a[0, 0] + a[1, 1] * a[1, 1] + a[2, 2] * a[2, 2]
        if off <= 1e-34 * diag or off < 1e-300:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = a[p, q]
                if abs(apq) < 1e-300:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    tt = 0.5 / theta
                else:
                    tt = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        tt = -tt
                c = 1.0 / math.sqrt(tt * tt + 1.0)
                sn = tt * c
                a[p, p] -= tt * apq
                a[q, q] += tt * apq
                a[p, q] = 0.0
                a[q, p] = 0.0
                r = 3 - p - q  # the remaining index
                arp = a[r, p]
                arq = a[r, q]
                a[r, p] = c * arp - sn * arq
                a[p, r] = a[r, p]
                a[r, q] = sn * arp + c * arq
                a[q, r] = a[r, q]
                for k in range(3):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = c * vkp - sn * vkq
                    V[k, q] = sn * vkp + c * vkq
    for i in range(3):
        lam[i] = a[i, i]
    # sort descending (3 elements: insertion sort, swapping eigenvector columns)
    for i in range(1, 3):
        j = i
        while j > 0 and lam[j] > lam[j - 1]:
            tmp = lam[j]
            lam[j] = lam[j - 1]
            lam[j - 1] = tmp
            for k in range(3):
                tv = V[k, j]
                V[k, j] = V[k, j - 1]
                V[k, j - 1] = tv
            j -= 1


@numba.njit(cache=True, nogil=True)
def _sym_eigvals3_ratio(a):
    """Smallest over largest eigenvalue of the symmetric PSD 3x3 ``a`` (closed form, Smith 1961).

    Absolute accuracy ~1e-15 of the largest eigenvalue: enough for degeneracy tests with
    tolerances on the eigenvalue ratio above ~1e-13. Returns 0 for the zero matrix.
    """
    p1 = a[0, 1] * a[0, 1] + a[0, 2] * a[0, 2] + a[1, 2] * a[1, 2]
    qm = (a[0, 0] + a[1, 1] + a[2, 2]) / 3.0
    d0 = a[0, 0] - qm
    d1 = a[1, 1] - qm
    d2 = a[2, 2] - qm
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1
    if not (qm > 0.0):
        return 0.0
    if p2 <= 1e-30 * qm * qm:
        return 1.0
    pp = math.sqrt(p2 / 6.0)
    b00 = d0 / pp
    b11 = d1 / pp
    b22 = d2 / pp
    b01 = a[0, 1] / pp
    b02 = a[0, 2] / pp
    b12 = a[1, 2] / pp
    r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02)
               + b02 * (b01 * b12 - b11 * b02))
    if r <= -1.0:
        phi = math.pi / 3.0
    elif r >= 1.0:
        phi = 0.0
    else:
        phi = math.acos(r) / 3.0
    lmax = qm + 2.0 * pp * math.cos(phi)
    lmin = qm + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
    lmin = max(lmin, 0.0)
    return lmin / lmax


@numba.njit(cache=True, nogil=True)
def _det3(a):
    return (a[0, 0] * (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1])
            - a[0, 1] * (a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0])
            + a[0, 2] * (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]))


@numba.njit(cache=True, nogil=True)
def _inv_transpose3(a, out):
    """``out = a⁻ᵀ`` (cofactor matrix / det); returns False when ``a`` is singular."""
    d = _det3(a)
    if d == 0.0 or not math.isfinite(d):
        return False
    out[0, 0] = (a[1, 1] * a[2, 2] - a[1, 2] * a[2, 1]) / d
    out[0, 1] = -(a[1, 0] * a[2, 2] - a[1, 2] * a[2, 0]) / d
    out[0, 2] = (a[1, 0] * a[2, 1] - a[1, 1] * a[2, 0]) / d
    out[1, 0] = -(a[0, 1] * a[2, 2] - a[0, 2] * a[2, 1]) / d
    out[1, 1] = (a[0, 0] * a[2, 2] - a[0, 2] * a[2, 0]) / d
    out[1, 2] = -(a[0, 0] * a[2, 1] - a[0, 1] * a[2, 0]) / d
    out[2, 0] = (a[0, 1] * a[1, 2] - a[0, 2] * a[1, 1]) / d
    out[2, 1] = -(a[0, 0] * a[1, 2] - a[0, 2] * a[1, 0]) / d
    out[2, 2] = (a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]) / d
    return True


@numba.njit(cache=True, nogil=True)
def _polar_rotation(A, tol, R, G, lam, V, T):
    """Rotation of the polar decomposition of ``A`` (3,3), reflection fixed, into ``R``.

    With ``A = U Σ Vᵀ`` (σ1 >= σ2 >= σ3) the closest rotation is ``U diag(1, 1, det U det V) Vᵀ``.
    From the eigen-decomposition ``AᵀA = V Σ² Vᵀ``: ``u1 = A v1 / σ1``, ``u2 = A v2 / σ2`` (made
    orthogonal to u1) and the third column ``det(V) (u1 × u2)``, so that
    ``R = u1 v1ᵀ + u2 v2ᵀ + det(V) (u1 × u2) v3ᵀ``; this needs only σ2 > 0, so a rank-2 ``A`` (a planar
    point set) still has its rotation. Returns False when ``σ3 <= tol σ1`` (with ``tol > 0``: A
    numerically singular) or ``σ2 <= 1e-12 σ1``. ``G``, ``lam``, ``V``, ``T`` are scratch.
    """
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += A[k, i] * A[k, j]
            G[i, j] = acc
    _sym_eig3(G, lam, V)
    if not (lam[0] > 0.0) or not math.isfinite(lam[0]):
        return False
    if tol > 0.0 and lam[2] <= tol * tol * lam[0]:
        return False
    if lam[1] <= 1e-24 * lam[0]:
        return False
    # u1, u2 into the columns 0, 1 of T
    for c in range(2):
        for i in range(3):
            T[i, c] = A[i, 0] * V[0, c] + A[i, 1] * V[1, c] + A[i, 2] * V[2, c]
    n0 = math.sqrt(T[0, 0] ** 2 + T[1, 0] ** 2 + T[2, 0] ** 2)
    for i in range(3):
        T[i, 0] /= n0
    d01 = T[0, 0] * T[0, 1] + T[1, 0] * T[1, 1] + T[2, 0] * T[2, 1]
    for i in range(3):
        T[i, 1] -= d01 * T[i, 0]
    n1 = math.sqrt(T[0, 1] ** 2 + T[1, 1] ** 2 + T[2, 1] ** 2)
    if not (n1 > 0.0):
        return False
    for i in range(3):
        T[i, 1] /= n1
    dv = _det3(V)
    T[0, 2] = dv * (T[1, 0] * T[2, 1] - T[2, 0] * T[1, 1])
    T[1, 2] = dv * (T[2, 0] * T[0, 1] - T[0, 0] * T[2, 1])
    T[2, 2] = dv * (T[0, 0] * T[1, 1] - T[1, 0] * T[0, 1])
    for i in range(3):
        for j in range(3):
            R[i, j] = T[i, 0] * V[j, 0] + T[i, 1] * V[j, 1] + T[i, 2] * V[j, 2]
    return True


@numba.njit(cache=True, nogil=True)
def _aniso_batch_kernel(P, Q, W, idx, tol, R_out, s_out, t_out, valid_out):
    """Weighted linear 9D solver for B problems: points P, Q (N,3), weights W (N,), samples idx (B,m)
    -> R (B,3,3), s, t (B,3), valid (B,)."""
    B = idx.shape[0]
    m = idx.shape[1]
    C = np.empty((3, 3))
    CQ = np.empty((3, 3))
    M = np.empty((3, 3))
    Ci = np.empty((3, 3))
    A = np.empty((3, 3))
    G = np.empty((3, 3))
    V = np.empty((3, 3))
    T = np.empty((3, 3))
    Rb = np.empty((3, 3))
    lam = np.empty(3)
    pbar = np.empty(3)
    qbar = np.empty(3)
    pc = np.empty(3)
    qc = np.empty(3)
    for b in range(B):
        valid_out[b] = False
        for i in range(3):
            s_out[b, i] = np.nan
            t_out[b, i] = np.nan
            for j in range(3):
                R_out[b, i, j] = np.nan
        sw = 0.0
        npos = 0
        finite = True
        for i in range(3):
            pbar[i] = 0.0
            qbar[i] = 0.0
        for k in range(m):
            w = W[idx[b, k]]
            if not math.isfinite(w) or w < 0.0:
                finite = False
                break
            if w > 0.0:
                npos += 1
            sw += w
            for i in range(3):
                pi = P[idx[b, k], i]
                qi = Q[idx[b, k], i]
                if not (math.isfinite(pi) and math.isfinite(qi)):
                    finite = False
                pbar[i] += w * pi
                qbar[i] += w * qi
        if not finite or npos < 4 or not (sw > 0.0):
            continue
        for i in range(3):
            pbar[i] /= sw
            qbar[i] /= sw
            for j in range(3):
                C[i, j] = 0.0
                CQ[i, j] = 0.0
                M[i, j] = 0.0
        for k in range(m):
            n = idx[b, k]
            w = W[n]
            for i in range(3):
                pc[i] = P[n, i] - pbar[i]
                qc[i] = Q[n, i] - qbar[i]
            for i in range(3):
                wp = w * pc[i]
                wq = w * qc[i]
                for j in range(3):
                    C[i, j] += wp * pc[j]
                    CQ[i, j] += wq * qc[j]
                    M[i, j] += wq * pc[j]
        # degeneracy of the source and target sets (collinear / coplanar within tol)
        if _sym_eigvals3_ratio(C) <= tol * tol or _sym_eigvals3_ratio(CQ) <= tol * tol:
            continue
        # A = M C⁻¹ (C symmetric, so C⁻¹ = C⁻ᵀ)
        if not _inv_transpose3(C, Ci):
            continue
        for i in range(3):
            for j in range(3):
                A[i, j] = M[i, 0] * Ci[0, j] + M[i, 1] * Ci[1, j] + M[i, 2] * Ci[2, j]
        if not _polar_rotation(A, tol, Rb, G, lam, V, T):
            continue
        ok = True
        for kk in range(3):
            # s_k = (Rᵀ M)_kk / C_kk
            num = Rb[0, kk] * M[0, kk] + Rb[1, kk] * M[1, kk] + Rb[2, kk] * M[2, kk]
            sk = num / C[kk, kk]
            if not (sk > 0.0) or not math.isfinite(sk):
                ok = False
            s_out[b, kk] = sk
        if not ok:
            continue
        for i in range(3):
            acc = qbar[i]
            for j in range(3):
                R_out[b, i, j] = Rb[i, j]
                acc -= Rb[i, j] * s_out[b, j] * pbar[j]
            t_out[b, i] = acc
        valid_out[b] = True


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------

def _points_pair(p: np.ndarray, q: np.ndarray, w: np.ndarray | None, *, finite: bool = True):
    p, q = point_pairs(p, q, "p_cad", "q_cam", finite=finite)
    w = match_weights(w, p.shape[0], finite=finite)
    return p, q, (np.ones(p.shape[0]) if w is None else w)


# ---------------------------------------------------------------------------------------------
# public solvers
# ---------------------------------------------------------------------------------------------

def umeyama(p: np.ndarray, q: np.ndarray, w: np.ndarray | None = None,
            with_scale: bool = True) -> Transform9D:
    """Weighted least-squares similarity ``q ≈ c R p + t`` (Umeyama 1991), reflection fixed.

    p: (N,3) source points, CAD frame; q: (N,3) target points, camera frame; w: (N,) weights >= 0
    (None: all 1). Minimises ``Σ w_i ‖q_i − c R p_i − t‖²`` over a rotation R, a scale c > 0
    (``with_scale=False``: c = 1, the rigid Kabsch solution) and t. Returns
    ``Transform9D(R, t, s=(c, c, c))`` with convention ``q ≈ R diag(s) p + t``.

    Raises InputError on bad shapes, NaN/inf, negative weights, fewer than 3 points with positive
    weight, or source points that all coincide.
    """
    p, q, w = _points_pair(p, q, w)
    if np.count_nonzero(w > 0) < 3:
        raise InputError("umeyama: needs at least 3 points with positive weight")
    sw = w.sum()
    mu_p = w @ p / sw
    mu_q = w @ q / sw
    pc = p - mu_p
    qc = q - mu_q
    var_p = float(w @ np.einsum("ij,ij->i", pc, pc)) / sw
    if not var_p > 0:
        raise InputError("umeyama: source points all coincide")
    Sigma = (qc * w[:, None]).T @ pc / sw  # Σ w q̃ p̃ᵀ / Σ w
    U, D, Vt = np.linalg.svd(Sigma)
    E = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2] = -1.0
    R = (U * E) @ Vt
    c = float(D @ E) / var_p if with_scale else 1.0
    if not c > 0:
        raise InputError("umeyama: degenerate configuration (non-positive scale)")
    t = mu_q - c * (R @ mu_p)
    return Transform9D(R, t, np.full(3, c))


def fit_anisotropic_batch(P: np.ndarray, Q: np.ndarray, tol: float = DEFAULT_DEGENERACY_TOL
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linear 9D solver (docs/method.md step 8) for B problems of m >= 4 correspondences each.

    P: (B,m,3) source points (CAD frame); Q: (B,m,3) target points (camera frame); convention
    ``Q[b] ≈ R[b] diag(s[b]) P[b] + t[b]``. Returns ``R (B,3,3), s (B,3), t (B,3), valid (B,) bool``;
    rows with ``valid = False`` (fewer than 4 points, NaN/inf, source or target set collinear or
    coplanar, i.e. singular-value ratio of the centred set <= ``tol``, a linear map with singular-value
    ratio <= ``tol``, a non-positive scale) hold NaN.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.ndim != 3 or P.shape[2] != 3:
        raise InputError(f"P: expected shape Bxmx3, got {P.shape}")
    if Q.shape != P.shape:
        raise InputError(f"Q: expected shape {P.shape} like P, got {Q.shape}")
    B, m = P.shape[:2]
    idx = np.arange(B * m, dtype=np.int64).reshape(B, m)
    return fit_anisotropic_samples(P.reshape(B * m, 3), Q.reshape(B * m, 3), idx, tol)


def fit_anisotropic_samples(p: np.ndarray, q: np.ndarray, samples: np.ndarray,
                            tol: float = DEFAULT_DEGENERACY_TOL
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``fit_anisotropic_batch`` on index samples of one match set (no gathered copies).

    p: (N,3) source points (CAD frame); q: (N,3) target points (camera frame); samples: (B,m) int
    indices into them; problem b is ``q[samples[b]] ≈ R[b] diag(s[b]) p[samples[b]] + t[b]``.
    Returns ``R (B,3,3), s (B,3), t (B,3), valid (B,) bool`` as ``fit_anisotropic_batch``.
    """
    p = np.ascontiguousarray(p, dtype=np.float64)
    q = np.ascontiguousarray(q, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or q.shape != p.shape:
        raise InputError(f"p, q: expected two Nx3 arrays, got {p.shape} and {q.shape}")
    idx = np.ascontiguousarray(samples, dtype=np.int64)
    if idx.ndim != 2:
        raise InputError(f"samples: expected shape Bxm, got {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= p.shape[0]):
        raise InputError(f"samples: indices outside [0, {p.shape[0]})")
    B = idx.shape[0]
    R = np.empty((B, 3, 3))
    s = np.empty((B, 3))
    t = np.empty((B, 3))
    valid = np.zeros(B, dtype=np.bool_)
    if B:
        _aniso_batch_kernel(p, q, np.ones(p.shape[0]), idx, float(tol), R, s, t, valid)
    return R, s, t, valid


def fit_anisotropic(p: np.ndarray, q: np.ndarray, w: np.ndarray | None = None,
                    tol: float = DEFAULT_DEGENERACY_TOL) -> Transform9D | None:
    """Weighted linear 9D solver (docs/method.md step 8): ``q ≈ R diag(s) p + t`` from >= 4 points.

    p: (N,3) source points, CAD frame; q: (N,3) target points, camera frame; w: (N,) weights >= 0
    (None: all 1). On the weighted-centred points ``p̃, q̃``: ``A = (Σ w q̃ p̃ᵀ)(Σ w p̃ p̃ᵀ)⁻¹``;
    R = the rotation of A's polar decomposition (the closest rotation, reflection fixed);
    ``s_k = Σ w (Rᵀ q̃)_k p̃_k / Σ w p̃_k²``; ``t = q̄ − R diag(s) p̄``. Exact on noise-free data.

    Returns None for degenerate input: fewer than 4 points with positive weight, NaN/inf, negative
    weights, collinear or coplanar source or target points (singular-value ratio <= ``tol``), or a
    non-positive scale. Raises InputError only for wrong shapes.
    """
    p, q, w = _points_pair(p, q, w, finite=False)
    if p.shape[0] < 4:
        return None
    R, s, t, valid = np.empty((1, 3, 3)), np.empty((1, 3)), np.empty((1, 3)), np.zeros(1, np.bool_)
    _aniso_batch_kernel(np.ascontiguousarray(p), np.ascontiguousarray(q), np.ascontiguousarray(w),
                        np.arange(p.shape[0], dtype=np.int64)[None], float(tol), R, s, t, valid)
    if not valid[0]:
        return None
    return Transform9D(R[0], t[0], s[0])


@numba.njit(cache=True, nogil=True)
def _so3_exp_into(w0, w1, w2, E):
    """Rodrigues: axis-angle (w0, w1, w2) -> rotation written into E (3,3)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    th = math.sqrt(th2)
    if th < 1e-8:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    E[0, 0] = 1.0 - b * (w1 * w1 + w2 * w2)
    E[1, 1] = 1.0 - b * (w0 * w0 + w2 * w2)
    E[2, 2] = 1.0 - b * (w0 * w0 + w1 * w1)
    E[0, 1] = -a * w2 + b * w0 * w1
    E[1, 0] = a * w2 + b * w0 * w1
    E[0, 2] = a * w1 + b * w0 * w2
    E[2, 0] = -a * w1 + b * w0 * w2
    E[1, 2] = -a * w0 + b * w1 * w2
    E[2, 1] = a * w0 + b * w1 * w2


@numba.njit(cache=True, nogil=True)
def _col_dots(R, M, a):
    """a_k = R[:, k] · M[:, k]."""
    for k in range(3):
        a[k] = R[0, k] * M[0, k] + R[1, k] * M[1, k] + R[2, k] * M[2, k]


@numba.njit(cache=True, nogil=True)
def _reduced_gain(a, D, obs):
    """g(R) = Σ_k max(a_k, 0)² / D_k over the observable axes (the cost is c0 − g at optimal s)."""
    g = 0.0
    for k in range(3):
        if obs[k] and a[k] > 0.0:
            g += a[k] * a[k] / D[k]
    return g


@numba.njit(cache=True, nogil=True)
def _refit_kernel(M, D, obs, c0, R, s, max_iter, tol):
    """Minimise ``f(R, s) = c0 − 2 Σ_k s_k (Rᵀ M)_kk + Σ_k s_k² D_k`` over R ∈ SO(3), s > 0.

    ``M = Σ w q̃ p̃ᵀ``, ``D_k = Σ w p̃_k²`` and ``c0 = Σ w ‖q̃‖²`` of the weighted-centred points: ``f`` is
    exactly ``Σ w ‖q̃ − R S p̃‖²`` (``RᵀR = I`` removes the off-diagonal of ``Σ w p̃ p̃ᵀ``). R (3,3) and
    s (3,) hold the start on entry and the result on exit; axes with ``obs[k] = False`` keep s_k.
    Stage 1: block-coordinate descent (R = closest rotation to ``M diag(s)``; ``s_k = a_k / D_k``).
    Stage 2: Newton on SO(3) for ``g(R) = Σ a_k² / D_k`` (s eliminated), left perturbation
    ``R ← exp([δ]_×) R``, with Levenberg damping when the Hessian is not negative definite.
    Returns the number of Newton steps taken.
    """
    X = np.empty((3, 3))
    Rn = np.empty((3, 3))
    G = np.empty((3, 3))
    V = np.empty((3, 3))
    T = np.empty((3, 3))
    E = np.empty((3, 3))
    Hs = np.empty((3, 3))
    lam = np.empty(3)
    a = np.empty(3)
    grad = np.empty(3)
    delta = np.empty(3)

    def cost(a_, s_):
        f = c0
        for k in range(3):
            f += -2.0 * s_[k] * a_[k] + s_[k] * s_[k] * D[k]
        return f

    _col_dots(R, M, a)
    f_old = cost(a, s)
    s_new = s.copy()
    # stage 1: block-coordinate descent
    for _it in range(min(max_iter, 30)):
        for i in range(3):
            for j in range(3):
                X[i, j] = M[i, j] * s[j]
        if not _polar_rotation(X, 0.0, Rn, G, lam, V, T):
            break
        _col_dots(Rn, M, a)
        for k in range(3):
            s_new[k] = a[k] / D[k] if (obs[k] and a[k] > 0.0) else s[k]
        f_new = cost(a, s_new)
        if f_new > f_old:
            break
        dec = f_old - f_new
        for i in range(3):
            s[i] = s_new[i]
            for j in range(3):
                R[i, j] = Rn[i, j]
        f_old = f_new
        if dec <= tol * f_new or f_new <= 0.0:
            break

    # stage 2: Newton on g(R)
    _col_dots(R, M, a)
    g = _reduced_gain(a, D, obs)
    mu = 0.0
    steps = 0
    for _it in range(max_iter):
        f_cur = c0 - g
        if f_cur <= 0.0:
            break
        # gradient and Hessian of g in δ: a_k(δ) ≈ a_k + b_k·δ + ½ δᵀ H_k δ, b_k = r_k × m_k,
        # H_k = (m_k r_kᵀ + r_k m_kᵀ)/2 − a_k I
        for i in range(3):
            grad[i] = 0.0
            for j in range(3):
                Hs[i, j] = 0.0
        for k in range(3):
            if not (obs[k] and a[k] > 0.0):
                continue
            r0, r1, r2 = R[0, k], R[1, k], R[2, k]
            m0, m1, m2 = M[0, k], M[1, k], M[2, k]
            b0 = r1 * m2 - r2 * m1
            b1 = r2 * m0 - r0 * m2
            b2 = r0 * m1 - r1 * m0
            c = 2.0 / D[k]
            ak = a[k]
            grad[0] += c * ak * b0
            grad[1] += c * ak * b1
            grad[2] += c * ak * b2
            rr = (r0, r1, r2)
            mm = (m0, m1, m2)
            bb = (b0, b1, b2)
            for i in range(3):
                for j in range(3):
                    hk = 0.5 * (mm[i] * rr[j] + rr[i] * mm[j])
                    if i == j:
                        hk -= ak
                    # ∇²g = Σ c (b bᵀ + a H); we store its negative (PD at a maximum)
                    Hs[i, j] -= c * (bb[i] * bb[j] + ak * hk)
        for i in range(3):
            for j in range(3):
                G[i, j] = Hs[i, j]
        _sym_eig3(G, lam, V)
        shift = 0.0
        scale_h = max(abs(lam[0]), 1e-300)
        if lam[2] <= 1e-12 * scale_h:
            shift = -lam[2] + 1e-9 * scale_h
        accepted = False
        for _inner in range(40):
            for i in range(3):
                acc = 0.0
                for k in range(3):
                    vg = V[0, k] * grad[0] + V[1, k] * grad[1] + V[2, k] * grad[2]
                    acc += V[i, k] * vg / (lam[k] + shift + mu * scale_h)
                delta[i] = acc
            _so3_exp_into(delta[0], delta[1], delta[2], E)
            for i in range(3):
                for j in range(3):
                    Rn[i, j] = E[i, 0] * R[0, j] + E[i, 1] * R[1, j] + E[i, 2] * R[2, j]
            _col_dots(Rn, M, a)
            g_try = _reduced_gain(a, D, obs)
            if g_try >= g:
                accepted = True
                break
            mu = 1e-6 if mu == 0.0 else mu * 10.0
        if not accepted:
            _col_dots(R, M, a)
            break
        steps += 1
        inc = g_try - g
        for i in range(3):
            for j in range(3):
                R[i, j] = Rn[i, j]
        g = g_try
        mu = mu * 0.1 if mu > 1e-12 else 0.0
        dnorm = math.sqrt(delta[0] ** 2 + delta[1] ** 2 + delta[2] ** 2)
        if inc <= tol * (c0 - g) or dnorm < 1e-15:
            break
    # re-orthonormalise (Newton polish) and set the scales of the final R
    if _inv_transpose3(R, T):
        for i in range(3):
            for j in range(3):
                R[i, j] = 0.5 * (R[i, j] + T[i, j])
    _col_dots(R, M, a)
    for k in range(3):
        if obs[k] and a[k] > 0.0:
            s[k] = a[k] / D[k]
        elif obs[k]:
            s[k] = max(s[k] * 1e-12, 1e-300)  # the constrained optimum s_k -> 0+
    return steps


def refit_anisotropic(p: np.ndarray, q: np.ndarray, w: np.ndarray | None = None, *,
                      init: Transform9D | None = None, max_iter: int = 100,
                      tol: float = 1e-12) -> Transform9D:
    """Weighted least-squares 9D fit: ``argmin Σ w_i ‖q_i − R diag(s) p_i − t‖²``, ``s > 0``.

    p: (N,3) source points, CAD frame; q: (N,3) target points, camera frame (``q ≈ R diag(s) p + t``);
    w: (N,) weights >= 0 (None: all 1); init: starting transform (None: ``fit_anisotropic``, falling
    back to ``umeyama`` when that is degenerate).

    The optimal translation for given (R, s) is ``t = q̄ − R S p̄`` (weighted means). On the
    weighted-centred points the cost is exactly ``c0 − 2 Σ_k s_k (Rᵀ M)_kk + Σ_k s_k² D_k`` with
    ``M = Σ w q̃ p̃ᵀ``, ``D_k = Σ w p̃_k²``, ``c0 = Σ w ‖q̃‖²``, so after one O(N) pass the solver works on
    3x3 moments: block-coordinate descent (weighted Kabsch for R given s; ``s_k = (RᵀM)_kk / D_k``
    given R), then Newton steps on SO(3) (left perturbation ``R ← exp([δθ]_×) R``) for the
    s-eliminated objective ``Σ_k (RᵀM)_kk² / D_k``, until the relative decrease of the cost falls
    below ``tol`` or ``max_iter`` steps. An axis along which the centred source points have no extent
    keeps its initial scale (it is unobservable); a scale whose optimum is not positive ends at a
    tiny positive value.

    Raises InputError on bad shapes, NaN/inf, negative weights or fewer than 4 points with positive
    weight.
    """
    p, q, w = _points_pair(p, q, w)
    if np.count_nonzero(w > 0) < 4:
        raise InputError("refit_anisotropic: needs at least 4 points with positive weight")
    if max_iter < 0:
        raise InputError(f"refit_anisotropic: max_iter must be >= 0, got {max_iter}")
    w = w / w.sum()
    p_bar = w @ p
    q_bar = w @ q
    pc = p - p_bar
    qc = q - q_bar
    wq = qc * w[:, None]
    M = wq.T @ pc
    D = w @ (pc * pc)
    c0 = float(np.sum(wq * qc))
    obs = D > 1e-24 * max(float(D.max()), 1e-300)

    if init is None:
        init = fit_anisotropic(p, q, w)
        if init is None:
            init = umeyama(p, q, w)
    R = np.array(init.R, dtype=np.float64)
    s = np.array(init.s, dtype=np.float64)
    _refit_kernel(M, D, obs, c0, R, s, int(max_iter), float(tol))
    t = q_bar - R @ (s * p_bar)
    return Transform9D(R, t, s)


def gauss_newton_plane_step(p_cad: np.ndarray, q_cam: np.ndarray, n_cam: np.ndarray, T: Transform9D, *,
                            plane_weight: np.ndarray | float = 1.0,
                            point_weight: np.ndarray | float = 0.1) -> Transform9D:
    """One Gauss-Newton step of weighted point-to-plane plus point-to-point 9D alignment.

    p_cad: (N,3) source points, CAD frame; q_cam: (N,3) their targets, camera frame; n_cam: (N,3)
    unit normals of the posed source surface at ``T(p)``, camera frame; plane_weight, point_weight:
    scalars or (N,) weights ``a_i, b_i >= 0``. Minimises, linearised at ``T``,
    ``Σ_i a_i (n_iᵀ r_i)² + b_i ‖r_i‖²`` with ``r_i = q_i − R diag(s) p_i − t`` over
    ``x = [δθ, δt, δs]`` (the Jacobian ``J_i`` of ``geometry.fit_score.pose_jacobian``):
    ``(Σ J_iᵀ W_i J_i) δx = −Σ J_iᵀ W_i r_i``, ``W_i = a_i n_i n_iᵀ + b_i I``, then
    ``R ← exp([δθ]_×) R, t ← t + δt, s ← s + δs``. Sliding along a plane costs nothing, so it
    converges in a few steps where point-to-point ICP crawls. Returns ``T`` unchanged when the
    system is singular or the step would make a scale non-positive.
    """
    p, q = point_pairs(p_cad, q_cam, "p_cad", "q_cam")
    n = np.asarray(n_cam, dtype=np.float64)
    if n.shape != p.shape:
        raise InputError(f"n_cam: expected shape {p.shape}, got {n.shape}")
    a = np.broadcast_to(np.asarray(plane_weight, dtype=np.float64), (len(p),))
    b = np.broadcast_to(np.asarray(point_weight, dtype=np.float64), (len(p),))
    R, s, t = T.R, T.s, T.t
    J, r = pose_jacobian(p, q, T)
    W = a[:, None, None] * (n[:, :, None] * n[:, None, :]) + b[:, None, None] * np.eye(3)[None]  # (N,3,3)
    WJ = W @ J
    A = np.einsum("mia,mib->ab", J, WJ)
    rhs = -np.einsum("mia,mi->a", WJ, r)
    try:
        dx = np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(9), rhs)
    except np.linalg.LinAlgError:
        return T
    s_new = s + dx[6:9]
    if not np.all(np.isfinite(dx)) or np.any(s_new <= 0):
        return T
    theta = float(np.linalg.norm(dx[:3]))
    dR = np.eye(3) if theta < 1e-15 else rotation_about_axis(dx[:3] / theta, theta)
    return Transform9D(dR @ R, t + dx[3:6], s_new)
