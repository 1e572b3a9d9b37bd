import math

import numpy as np
import pytest

from sufleca.config import RansacConfig
from sufleca.errors import InputError
from sufleca.geometry.procrustes import refit_anisotropic
from sufleca.geometry.transforms import random_rotation, rotation_angle_deg
from sufleca.robust import RansacResult, ransac_9d
from sufleca.robust.ransac import MAGSAC_K, _prosac_tprime, _sample_kernel, inlier_threshold, magsac_weights
from sufleca.types import Transform9D


def _problem(rng, n=256, outlier_ratio=0.5, noise=0.01, aspect=1.8, scale=(0.3, 3.0)):
    """A ~1 m object 2-3 m in front of the camera; outliers uniform in the target's bounding box.

    Returns q_cam, p_cad, the true T_cam_from_cad and the boolean inlier mask.
    """
    c = rng.uniform(*scale)
    s = c * aspect ** rng.uniform(-0.5, 0.5, 3)
    T = Transform9D(random_rotation(rng), np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5),
                                                    rng.uniform(2.0, 3.0)]), s)
    p = rng.uniform(-0.5, 0.5, (n, 3)) / s
    q = T.apply(p) + rng.normal(0, noise, (n, 3))
    n_out = round(outlier_ratio * n)
    out = rng.permutation(n)[:n_out]
    q[out] = rng.uniform(q.min(axis=0), q.max(axis=0), (n_out, 3))
    inl = np.ones(n, bool)
    inl[out] = False
    return q, p, T, inl


def _errors(est: Transform9D, T: Transform9D):
    return (float(np.linalg.norm(est.t - T.t)), rotation_angle_deg(est.R, T.R),
            float(np.max(np.abs(est.s / T.s - 1.0))))


def _success_count(cfg, outlier_ratio, trials, seed, tol=(0.02, 2.0, 0.02), weights=False, noise=0.005):
    rng = np.random.default_rng(seed)
    ok = 0
    for k in range(trials):
        q, p, T, inl = _problem(rng, outlier_ratio=outlier_ratio, noise=noise)
        w = np.where(inl, rng.uniform(0.5, 1.0, len(q)), rng.uniform(0.3, 0.8, len(q))) if weights else None
        res = ransac_9d(q, p, w, cfg.replace(seed=k))
        if res.ok:
            e = _errors(res.T, T)
            ok += e[0] < tol[0] and e[1] < tol[1] and e[2] < tol[2]
    return ok


@pytest.mark.parametrize("outlier_ratio", [0.5, 0.8])
def test_recovers_transform_magsac(outlier_ratio):
    """Default thresholds, MAGSAC-style scoring, 5 mm noise: 2 cm / 2 deg / 2 % in >= 99 of 100 trials.

    (With 1 cm noise the least-squares fit of the true inliers alone already misses 2 % scale now and
    then: 51 inliers give ~0.5 % scale noise per axis.)"""
    cfg = RansacConfig(scoring="magsac")
    assert _success_count(cfg, outlier_ratio, 100, seed=int(outlier_ratio * 10)) >= 99


@pytest.mark.parametrize("outlier_ratio", [0.5, 0.8])
def test_recovers_transform_msac_prosac(outlier_ratio):
    """MSAC scoring with PROSAC on weights. MSAC's hard threshold lets outliers within τ into the
    least-squares refit, so at the default τ (~0.25 m here) it is less accurate than MAGSAC-style
    scoring; with a 5 cm threshold it meets the same bound."""
    cfg = RansacConfig(scoring="msac", threshold_ratio=0.0, threshold_min=0.05)
    assert _success_count(cfg, outlier_ratio, 100, seed=7, weights=True) >= 99


def test_msac_default_threshold_coarse_accuracy():
    cfg = RansacConfig(scoring="msac")
    assert _success_count(cfg, 0.8, 50, seed=8, tol=(0.05, 5.0, 0.08)) >= 49


def test_prosac_uses_weight_order():
    """Only 13 of 256 matches are inliers (95 % outliers) but they carry the highest weights."""
    rng = np.random.default_rng(11)
    q, p, T, inl = _problem(rng, outlier_ratio=0.95, noise=0.005)
    w = np.where(inl, 0.9, 0.5) + rng.uniform(0, 0.05, len(q))
    cfg = RansacConfig(scoring="magsac", max_iterations=3000, min_iterations=500)
    tol = (0.05, 5.0, 0.05)
    res = ransac_9d(q, p, w, cfg)
    assert res.ok and all(e < b for e, b in zip(_errors(res.T, T), tol))
    assert np.array_equal(res.inliers & inl, inl)
    uni = ransac_9d(q, p, w, cfg.replace(sampling="uniform"))  # (13/256)^4: hopeless in 3000 draws
    assert not (uni.ok and all(e < b for e, b in zip(_errors(uni.T, T), tol)))


def test_prosac_schedule():
    N, m = 50, 4
    tp = _prosac_tprime(N, m, 20000)
    assert tp[m] == 1 and np.all(np.diff(tp[m:]) >= 1)
    order = np.arange(N)[::-1].copy()  # weights increasing with the index
    u = np.random.default_rng(0).random((400, m))
    out = np.empty((400, m), np.int64)
    t, n = _sample_kernel(order, u, tp, 0, m, True, out)
    assert t == 400 and m <= n <= N
    assert set(out[0].tolist()) == set(order[:m].tolist())  # the very first sample: the top m
    for b in range(400):
        assert len(set(out[b].tolist())) == m  # without replacement
    ranks = np.argsort(order)[out]  # rank of each sampled match in the weight order
    assert ranks.max() < n
    # uniform mode covers all matches
    t, n = _sample_kernel(order, u, tp, 0, m, False, out)
    assert n == N and len(np.unique(out)) > 0.9 * N


def test_deterministic_for_seed():
    rng = np.random.default_rng(12)
    q, p, _, _ = _problem(rng, outlier_ratio=0.7)
    a = ransac_9d(q, p, None, RansacConfig(seed=3))
    b = ransac_9d(q, p, None, RansacConfig(seed=3))
    assert isinstance(a, RansacResult) and a.status == "ok"
    np.testing.assert_array_equal(a.T.matrix(), b.T.matrix())
    np.testing.assert_array_equal(a.inliers, b.inliers)
    assert a.n_iterations == b.n_iterations and a.score == b.score


def test_refit_is_weighted_fixed_point():
    """The returned model is the weighted least-squares fit of its own inliers (MSAC, weights on)."""
    rng = np.random.default_rng(13)
    q, p, _, _ = _problem(rng, outlier_ratio=0.5)
    w = rng.uniform(0.2, 1.0, len(q))
    res = ransac_9d(q, p, w, RansacConfig(scoring="msac"))
    assert res.ok
    again = refit_anisotropic(p[res.inliers], q[res.inliers], w[res.inliers], init=res.T)
    np.testing.assert_allclose(again.matrix(), res.T.matrix(), atol=1e-8)
    unweighted = ransac_9d(q, p, w, RansacConfig(scoring="msac", use_weights=False))
    assert np.abs(unweighted.T.matrix() - res.T.matrix()).max() > 1e-6  # the weights matter
    raw = ransac_9d(q, p, w, RansacConfig(scoring="msac", refit=False))
    assert raw.ok and "refit" not in raw.message


def test_early_termination_and_limits():
    rng = np.random.default_rng(14)
    q, p, _, _ = _problem(rng, outlier_ratio=0.2, noise=0.001)
    res = ransac_9d(q, p, None, RansacConfig(min_iterations=100, batch_size=50))
    assert res.ok and res.n_iterations == 100  # (0.8)^4 = 0.41: ~14 draws suffice
    q, p, _, _ = _problem(rng, outlier_ratio=0.9)
    res = ransac_9d(q, p, None, RansacConfig(min_iterations=10, max_iterations=700, batch_size=256))
    assert res.n_iterations == 700  # capped, last batch truncated


def test_threshold_rule():
    rng = np.random.default_rng(15)
    q = rng.normal(size=(1000, 3))
    d = np.linalg.norm(q - np.median(q, axis=0), axis=1)
    cfg = RansacConfig()
    assert inlier_threshold(q, cfg) == pytest.approx(0.30 * np.percentile(d, 96))
    assert inlier_threshold(q * 0.01, cfg) == pytest.approx(0.08)  # floor
    res = ransac_9d(q, q, None, cfg)
    assert res.threshold == pytest.approx(0.30 * np.percentile(d, 96))


def test_magsac_weights_shape():
    w = magsac_weights(np.array([0.0, 0.25, 0.99, 1.0, 4.0]), threshold=1.0)
    assert w[0] == pytest.approx(1.0 - math.exp(-0.5 * MAGSAC_K ** 2))
    assert np.all(np.diff(w[:3]) < 0) and w[3] == 0 and w[4] == 0
    from scipy.stats import chi2
    assert MAGSAC_K == pytest.approx(math.sqrt(chi2.ppf(0.99, 3)), abs=1e-3)


def test_failures_and_bad_input():
    rng = np.random.default_rng(16)
    q, p, _, _ = _problem(rng, outlier_ratio=0.3)
    few = ransac_9d(q[:3], p[:3], None, RansacConfig())
    assert few.status == "ransac_failed" and few.T is None and few.inliers.shape == (3,)
    assert ransac_9d(q[:0], p[:0], None, RansacConfig()).status == "ransac_failed"
    # every hypothesis has scale ~10 > max_scale: all rejected
    short = RansacConfig(min_iterations=300, max_iterations=300)
    big = Transform9D(np.eye(3), np.zeros(3), np.full(3, 10.0))
    res = ransac_9d(big.apply(p), p, None, short)
    assert res.status == "ransac_failed" and "rejected" in res.message and not res.inliers.any()
    # aspect 3 >= max_aspect 2: rejected too
    wide = Transform9D(np.eye(3), np.zeros(3), np.array([3.0, 1.0, 1.0]))
    assert ransac_9d(wide.apply(p), p, None, short).status == "ransac_failed"
    # coplanar source points: every sample degenerate
    flat = p.copy()
    flat[:, 2] = 0.0
    assert ransac_9d(q, flat, None, short).status == "ransac_failed"
    collinear = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 0.5])
    assert ransac_9d(collinear + 2, collinear, None, short).status == "ransac_failed"
    for bad in (np.nan, np.inf):
        qb = q.copy()
        qb[5, 0] = bad
        with pytest.raises(InputError):
            ransac_9d(qb, p, None, RansacConfig())
        with pytest.raises(InputError):
            ransac_9d(q, p, np.where(np.arange(len(q)) == 3, bad, 1.0), RansacConfig())
    with pytest.raises(InputError):
        ransac_9d(q, p[:10], None, RansacConfig())
    with pytest.raises(InputError):
        ransac_9d(q, p, -np.ones(len(q)), RansacConfig())
    with pytest.raises(InputError):
        ransac_9d(q, p, np.ones(5), RansacConfig())
