"""Robust 9D fit of 3D-3D matches: RANSAC with batched hypotheses and a final weighted refit.

Convention: ``q_cam ≈ R diag(s) p_cad + t`` (``T_cam_from_cad``), metres. docs/method.md step 8 with the
changes this project makes: a 4-point minimal sample by default (the release uses 7), a final
least-squares refit on the inliers, weighted by the match similarities, iterated until the inlier
set is stable.

Algorithm (``ransac_9d``)
- Inlier threshold ``τ = max(threshold_ratio · r_pct, threshold_min)``, ``r_pct`` the
  ``threshold_percentile``-th percentile of ``‖q_i − median(q)‖`` (per-axis median).
- Sampling: ``"prosac"`` (Chum & Matas, CVPR 2005) draws minimal samples from a pool of the
  highest-weighted matches that grows on the PROSAC schedule (``T_N = min(200000, max_iterations)``
  samples until the pool holds all matches; ties keep the input order); ``"uniform"`` draws from
  all matches. Without weights sampling is uniform. Samples are drawn without replacement by Floyd's
  algorithm from a ``numpy.random.default_rng(seed)`` stream, so results are deterministic.
- Hypotheses: the linear solver ``fit_anisotropic_samples`` (docs/method.md step 8) on ``batch_size``
  samples at once; a hypothesis is rejected when a sample is collinear/coplanar (singular-value ratio of the
  centred source or target sample below ``degeneracy_tol``), a scale lies outside
  ``[min_scale, max_scale]`` or ``max(s)/min(s) >= max_aspect``.
- Scoring on all matches (numba kernel), residual ``r_i = ‖q_i − R S p_i − t‖``:
  ``"msac"``: ``Σ_i max(0, 1 − r_i²/τ²)`` (MSAC's truncated quadratic, as a gain);
  ``"magsac"``: a marginalised-over-σ score in the spirit of MAGSAC++ (Barath et al., CVPR 2020):
  with σ uniform on ``(0, σ_max]``, ``σ_max = τ / k``, ``k = 3.368`` (the 0.99 quantile of the χ
  distribution with 3 degrees of freedom) and residual vectors Gaussian with the 3D density truncated
  at ``kσ``, the marginal inlier weight is ``w(r) = exp(−r²/2σ_max²) − exp(−k²/2)`` for ``r < τ``
  (0 beyond); the score is ``Σ_i (1 − ρ(r_i)/ρ(τ))`` with the M-estimator loss ``ρ(r) = ∫₀ʳ x w(x) dx
  = σ_max²(1 − exp(−r²/2σ_max²)) − exp(−k²/2) r²/2``. This is simpler than MAGSAC++'s incomplete-gamma
  loss (it integrates the χ density in closed form) and uses no SPRT.
- Early termination after ``max(min_iterations, k)`` hypotheses (checked per batch), ``k =
  log(1 − confidence) / log(1 − (I/N)^m)`` with I the inlier count (``r < τ``) of the best hypothesis;
  never more than ``max_iterations``.
- Refit (``refit=True``): ``refit_anisotropic`` on the inliers of the best hypothesis, weighted by the
  match weights when ``use_weights`` (and by ``w(r)`` with ``"magsac"``), started from it; then
  re-collect the inliers and refit again, until the inlier set is unchanged (with ``"magsac"`` also
  the model: max change of the 4x4 below 1e-6 τ, as the weights change with it) or
  ``max_refit_rounds``. A refit whose scales leave the allowed range, or that leaves fewer than
  ``sample_size`` inliers, is discarded (the previous model is kept). When the inliers' match weights
  are not usable (fewer than 4 positive) the refit weighs them uniformly.
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np

from ..config import RansacConfig
from ..geometry.arrays import match_weights, point_pairs
from ..geometry.procrustes import fit_anisotropic_samples, refit_anisotropic
from ..types import Transform9D

MAGSAC_K = 3.368  # sqrt(chi2.ppf(0.99, df=3)): 0.99 quantile of the χ distribution, 3 dof
PROSAC_T_N = 200_000  # Chum & Matas' T_N: samples after which PROSAC equals uniform sampling

OK = "ok"
FAILED = "ransac_failed"


@dataclasses.dataclass(frozen=True)
class RansacResult:
    """Outcome of ``ransac_9d``.

    T: the fitted ``T_cam_from_cad`` (``q_cam ≈ R diag(s) p_cad + t``), None when failed;
    inliers: (N,) bool, matches with residual < threshold under T (all False when failed);
    n_iterations: hypotheses drawn; threshold: the inlier threshold τ (metres);
    score: the MSAC/MAGSAC gain of T over all matches (higher is better; -inf when failed);
    status: "ok" or "ransac_failed"; message: one line on what happened.
    """

    T: Transform9D | None
    inliers: np.ndarray
    n_iterations: int
    threshold: float
    score: float
    status: str
    message: str

    @property
    def ok(self) -> bool:
        return self.status == OK

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


# ---------------------------------------------------------------------------------------------
# numba kernels
# ---------------------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _floyd(u, k, n, out, start):
    """k distinct indices from range(n) into out[start:start+k], uniform, from k uniforms u[0:k]."""
    for c, j in enumerate(range(n - k, n)):
        r = min(int(u[c] * (j + 1)), j)
        dup = False
        for a in range(c):
            if out[start + a] == r:
                dup = True
                break
        out[start + c] = j if dup else r


@numba.njit(cache=True, nogil=True)
def _sample_kernel(order, u, tprime, t0, n0, prosac, out):
    """Draw B minimal samples (B,m) of indices into the matches; returns the PROSAC state (t, n).

    order (N,): match indices by decreasing weight; u (B,m): uniforms in [0,1); tprime (N+1,):
    PROSAC's T'_n (entries n >= m used); (t0, n0): samples drawn so far and current pool size.
    """
    N = order.shape[0]
    B = u.shape[0]
    m = u.shape[1]
    t = t0
    n = n0
    tmp = np.empty(m, dtype=np.int64)
    for b in range(B):
        t += 1
        if prosac:
            while n < N and t > tprime[n]:
                n += 1
            forced = t <= tprime[n]
        else:
            n = N
            forced = False
        if forced:
            _floyd(u[b], m - 1, n - 1, tmp, 0)
            tmp[m - 1] = n - 1
        else:
            _floyd(u[b], m, n, tmp, 0)
        for a in range(m):
            out[b, a] = order[tmp[a]]
    return t, n


@numba.njit(cache=True, nogil=True)
def _magsac_gain(d2, sig2, c_trunc, rho_tau):
    rho = sig2 * (1.0 - math.exp(-0.5 * d2 / sig2)) - c_trunc * 0.5 * d2
    return 1.0 - rho / rho_tau


@numba.njit(cache=True, nogil=True)
def _score_kernel(R, s, t, valid, P, Q, thr2, magsac, min_scale, max_scale, max_aspect,
                  score_out, ninl_out):
    """Score B hypotheses on all N matches. R (B,3,3), s, t (B,3), valid (B,), P, Q (N,3)."""
    B = R.shape[0]
    N = P.shape[0]
    sig2 = thr2 / (MAGSAC_K * MAGSAC_K)
    c_trunc = math.exp(-0.5 * MAGSAC_K * MAGSAC_K)
    rho_tau = sig2 * (1.0 - c_trunc) - c_trunc * 0.5 * thr2
    for b in range(B):
        score_out[b] = -np.inf
        ninl_out[b] = 0
        if not valid[b]:
            continue
        s0 = s[b, 0]
        s1 = s[b, 1]
        s2 = s[b, 2]
        smin = min(s0, min(s1, s2))
        smax = max(s0, max(s1, s2))
        if smin < min_scale or smax > max_scale or smax >= max_aspect * smin:
            continue
        a00 = R[b, 0, 0] * s0
        a01 = R[b, 0, 1] * s1
        a02 = R[b, 0, 2] * s2
        a10 = R[b, 1, 0] * s0
        a11 = R[b, 1, 1] * s1
        a12 = R[b, 1, 2] * s2
        a20 = R[b, 2, 0] * s0
        a21 = R[b, 2, 1] * s1
        a22 = R[b, 2, 2] * s2
        t0 = t[b, 0]
        t1 = t[b, 1]
        t2 = t[b, 2]
        acc = 0.0
        cnt = 0
        for i in range(N):
            x = P[i, 0]
            y = P[i, 1]
            z = P[i, 2]
            r0 = Q[i, 0] - (a00 * x + a01 * y + a02 * z + t0)
            r1 = Q[i, 1] - (a10 * x + a11 * y + a12 * z + t1)
            r2 = Q[i, 2] - (a20 * x + a21 * y + a22 * z + t2)
            d2 = r0 * r0 + r1 * r1 + r2 * r2
            if d2 < thr2:
                cnt += 1
                if magsac:
                    acc += _magsac_gain(d2, sig2, c_trunc, rho_tau)
                else:
                    acc += 1.0 - d2 / thr2
        score_out[b] = acc
        ninl_out[b] = cnt


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------

def _prosac_tprime(N: int, m: int, T_N: int) -> np.ndarray:
    """PROSAC growth function T'_n for n = m..N (array of length N+1; entries below m unused)."""
    tp = np.zeros(N + 1, dtype=np.int64)
    # T_m = T_N * prod_{i<m} (m - i) / (N - i)
    T_n = float(T_N)
    for i in range(m):
        T_n *= (m - i) / (N - i)
    tp[m] = 1
    for n in range(m, N):
        T_next = T_n * (n + 1) / (n + 1 - m)
        tp[n + 1] = tp[n] + math.ceil(T_next - T_n)
        T_n = T_next
    return tp


def inlier_threshold(q_cam: np.ndarray, cfg: RansacConfig) -> float:
    """``max(cfg.threshold_ratio · r_pct, cfg.threshold_min)`` metres for target points q_cam (N,3).

    ``r_pct``: the ``cfg.threshold_percentile``-th percentile of the distances of the points from
    their per-axis median. Empty input gives ``threshold_min``.
    """
    q = np.asarray(q_cam, dtype=np.float64)
    if q.shape[0] == 0:
        return float(cfg.threshold_min)
    d = np.linalg.norm(q - np.median(q, axis=0), axis=1)
    r_pct = float(np.percentile(d, cfg.threshold_percentile))
    return max(cfg.threshold_ratio * r_pct, float(cfg.threshold_min))


def _residuals2(T: Transform9D, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    r = q - T.apply(p)
    return np.einsum("ij,ij->i", r, r)


def magsac_weights(d2: np.ndarray, threshold: float) -> np.ndarray:
    """Marginalised inlier weights ``w(r) = exp(−r²/2σ_max²) − exp(−k²/2)`` (0 for r >= τ), (N,).

    d2: (N,) squared residuals (m²); threshold: τ = k σ_max (see the module docstring).
    """
    sig2 = threshold ** 2 / MAGSAC_K ** 2
    w = np.exp(-0.5 * d2 / sig2) - math.exp(-0.5 * MAGSAC_K ** 2)
    return np.where(d2 < threshold ** 2, np.maximum(w, 0.0), 0.0)


def _gain(d2: np.ndarray, threshold: float, magsac: bool) -> float:
    thr2 = threshold ** 2
    inl = d2 < thr2
    if not magsac:
        return float(np.sum(1.0 - d2[inl] / thr2))
    sig2 = thr2 / MAGSAC_K ** 2
    c = math.exp(-0.5 * MAGSAC_K ** 2)
    rho = sig2 * (1.0 - np.exp(-0.5 * d2[inl] / sig2)) - c * 0.5 * d2[inl]
    rho_tau = sig2 * (1.0 - c) - c * 0.5 * thr2
    return float(np.sum(1.0 - rho / rho_tau))


def within_scale_bounds(s: np.ndarray, min_scale: float, max_scale: float, max_aspect: float) -> bool:
    """Whether a per-axis scale (3,) lies in ``[min_scale, max_scale]`` with ``max(s)/min(s) < max_aspect``
    (the bounds every RANSAC hypothesis and every refined pose must keep)."""
    return bool(s.min() >= min_scale and s.max() <= max_scale and s.max() < max_aspect * s.min())


def _within_bounds(T: Transform9D, cfg: RansacConfig) -> bool:
    return within_scale_bounds(T.s, cfg.min_scale, cfg.max_scale, cfg.max_aspect)


def _failed(N: int, n_it: int, thr: float, message: str) -> RansacResult:
    return RansacResult(None, np.zeros(N, dtype=bool), n_it, thr, -math.inf, FAILED, message)


# ---------------------------------------------------------------------------------------------
# the estimator
# ---------------------------------------------------------------------------------------------

def ransac_9d(q_cam: np.ndarray, p_cad: np.ndarray, weights: np.ndarray | None,
              cfg: RansacConfig) -> RansacResult:
    """Robust 9D fit ``q_cam ≈ R diag(s) p_cad + t`` of N matches (see the module docstring).

    q_cam: (N,3) target points, camera frame (metres); p_cad: (N,3) source points, CAD frame;
    weights: (N,) match weights >= 0 (similarities; None: unweighted, uniform sampling); cfg: the
    RANSAC settings. Returns a ``RansacResult``; fewer than ``cfg.sample_size`` matches, every
    hypothesis rejected, or a best hypothesis with fewer than ``cfg.sample_size`` inliers give the
    status "ransac_failed" (no exception). Bad shapes, NaN/inf or negative weights raise InputError.
    """
    q, p = point_pairs(q_cam, p_cad, "q_cam", "p_cad")
    N = q.shape[0]
    w = match_weights(weights, N)
    m = cfg.sample_size
    thr = inlier_threshold(q, cfg)
    if N < m:
        return _failed(N, 0, thr, f"{N} matches, fewer than the minimal sample of {m}")
    magsac = cfg.scoring == "magsac"
    best, best_ninl, n_it = _search(p, q, w, thr, cfg)
    if best is None:
        return _failed(N, n_it, thr, f"all {n_it} hypotheses rejected (degenerate samples, or scales "
                                     f"outside [{cfg.min_scale}, {cfg.max_scale}] or aspect >= "
                                     f"{cfg.max_aspect})")
    if best_ninl < m:
        return _failed(N, n_it, thr, f"best hypothesis has {best_ninl} inliers, fewer than {m}")
    T, d2, inl, rounds = _refit(best, p, q, w, thr, cfg)
    n_inl = int(inl.sum())
    msg = (f"{n_inl} inliers of {N} (threshold {thr:.4f} m) after {n_it} hypotheses"
           + (f" and {rounds} refit round(s)" if cfg.refit else ""))
    return RansacResult(T, inl, n_it, thr, _gain(d2, thr, magsac), OK, msg)


def _search(p: np.ndarray, q: np.ndarray, w: np.ndarray | None, thr: float,
            cfg: RansacConfig) -> tuple[Transform9D | None, int, int]:
    """The hypothesis loop: sample minimal sets in batches (PROSAC order or uniform), fit and score
    each, keep the best, and stop when ``cfg.confidence`` of having drawn an all-inlier sample is
    reached (within ``[cfg.min_iterations, cfg.max_iterations]``).

    Returns (best transform or None when every hypothesis was rejected, its inlier count, the
    number of hypotheses drawn)."""
    N, m = q.shape[0], cfg.sample_size
    magsac = cfg.scoring == "magsac"
    prosac = cfg.sampling == "prosac" and w is not None
    order = (np.argsort(-w, kind="stable") if prosac else np.arange(N)).astype(np.int64)
    if prosac:
        tprime = _prosac_tprime(N, m, min(PROSAC_T_N, cfg.max_iterations))
    else:
        tprime = np.zeros(N + 1, dtype=np.int64)
    rng = np.random.default_rng(cfg.seed)
    B = cfg.batch_size
    idx = np.empty((B, m), dtype=np.int64)
    score = np.empty(B)
    ninl = np.empty(B, dtype=np.int64)
    best_score, best, best_ninl = -math.inf, None, 0
    st_t, st_n = 0, m
    n_it = 0
    needed = cfg.max_iterations
    log_fail = math.log(1.0 - cfg.confidence)
    while n_it < min(max(cfg.min_iterations, needed), cfg.max_iterations):
        b = min(B, cfg.max_iterations - n_it)
        u = rng.random((b, m))
        st_t, st_n = _sample_kernel(order, u, tprime, st_t, st_n, prosac, idx[:b])
        Rb, sb, tb, valid = fit_anisotropic_samples(p, q, idx[:b], tol=cfg.degeneracy_tol)
        _score_kernel(Rb, sb, tb, valid, p, q, thr * thr, magsac, cfg.min_scale, cfg.max_scale,
                      cfg.max_aspect, score[:b], ninl[:b])
        n_it += b
        j = int(np.argmax(score[:b]))
        if score[j] > best_score:
            best_score = float(score[j])
            best = Transform9D(R=Rb[j].copy(), t=tb[j].copy(), s=sb[j].copy())
            best_ninl = int(ninl[j])
            pm = (best_ninl / N) ** m
            if pm >= 1.0:
                needed = 0
            elif pm > 0.0:
                needed = math.ceil(log_fail / math.log1p(-pm))
    return best, best_ninl, n_it


def _refit(T: Transform9D, p: np.ndarray, q: np.ndarray, w: np.ndarray | None, thr: float,
           cfg: RansacConfig) -> tuple[Transform9D, np.ndarray, np.ndarray, int]:
    """Refit the best hypothesis on its inliers (weighted least squares; MAGSAC weights in that
    scoring) until the inlier set is stable, a refit leaves the scale bounds or keeps fewer than
    ``cfg.sample_size`` inliers, or ``cfg.max_refit_rounds`` is reached (no refit when
    ``cfg.refit`` is off).

    Returns (transform, (N,) squared residuals, (N,) inlier mask, refit rounds run)."""
    thr2 = thr * thr
    magsac = cfg.scoring == "magsac"
    d2 = _residuals2(T, p, q)
    inl = d2 < thr2
    rounds = 0
    if not cfg.refit:
        return T, d2, inl, rounds
    for rounds in range(1, cfg.max_refit_rounds + 1):
        wf = w[inl] if (cfg.use_weights and w is not None) else np.ones(int(inl.sum()))
        if np.count_nonzero(wf > 0) < 4:
            wf = np.ones(int(inl.sum()))
        if magsac:
            wm = magsac_weights(d2[inl], thr)
            wf = wf * wm if np.count_nonzero(wf * wm > 0) >= 4 else wm
        if np.count_nonzero(wf > 0) < 4:
            break
        T_new = refit_anisotropic(p[inl], q[inl], wf, init=T)
        if not _within_bounds(T_new, cfg):
            break
        d2_new = _residuals2(T_new, p, q)
        inl_new = d2_new < thr2
        if np.count_nonzero(inl_new) < cfg.sample_size:
            break
        moved = float(np.abs(T_new.matrix() - T.matrix()).max())
        stable = np.array_equal(inl_new, inl) and (not magsac or moved < 1e-6 * thr)
        T, d2, inl = T_new, d2_new, inl_new
        if stable:
            break
    return T, d2, inl, rounds
