import numpy as np
import pytest

from sufleca.config import FilterConfig
from sufleca.errors import InputError
from sufleca.geometry.transforms import random_rotation
from sufleca.matching import consensus_graph, filter_correspondences, gate, max_clique, scale_mode
from sufleca.matching.consistency import agreement
from sufleca.types import Correspondences


def _box_surface(rng, m, extent):
    """m points uniformly over the faces of an axis-aligned box of the given extents (metres)."""
    face = rng.integers(0, 6, m)
    pts = rng.uniform(-0.5, 0.5, (m, 3))
    pts[np.arange(m), face % 3] = np.where(face < 3, -0.5, 0.5)
    return pts * extent


def synthetic_correspondences(rng, n=256, outlier_ratio=0.9, aniso_max=1.3, noise=0.005):
    """Correspondences under a known 9D transform: inliers q = R diag(s) p + t + noise; outliers pair
    a source point with the target of another point of the same object (a wrong match on the
    object, as descriptor matching makes them). Object ~1 m, s in [0.5, 2] with max/min <= aniso_max.

    Returns Correspondences, the inlier mask (n,) and the scales s (3,).
    """
    extent = np.array([1.0, 0.6, 0.8])
    P = _box_surface(rng, 4 * n, extent)
    a = rng.uniform(1.0, aniso_max)
    s = rng.uniform(0.5, 2.0) * rng.permutation([1.0, a, rng.uniform(1.0, a)])
    R = random_rotation(rng)
    t = rng.uniform(-1, 1, 3) + np.array([0.0, 0.0, 3.0])
    Q = (P * s) @ R.T + t
    n_in = round(n * (1 - outlier_ratio))
    p, q = P[:n].copy(), Q[:n].copy()
    q[n_in:] = Q[rng.choice(np.arange(n, 4 * n), n - n_in, replace=False)]
    q += rng.normal(0.0, noise, q.shape)
    inlier = np.arange(n) < n_in
    perm = rng.permutation(n)
    corr = Correspondences(q[perm], p[perm], np.linspace(1, 0.5, n), np.arange(n), perm.astype(np.int64))
    return corr, inlier[perm], s


def _pooled_precision_recall(outlier_ratio, n_instances, seed):
    rng = np.random.default_rng(seed)
    tp = kept = inliers = 0
    scale_err = []
    for _ in range(n_instances):
        corr, inl, s = synthetic_correspondences(rng, outlier_ratio=outlier_ratio)
        out, info = filter_correspondences(corr, FilterConfig())
        mask = np.isin(corr.target_idx, out.target_idx)
        tp += int((mask & inl).sum())
        kept += int(mask.sum())
        inliers += int(inl.sum())
        scale_err.append(info.scale / s.mean() - 1)
    return tp / kept, tp / inliers, np.abs(scale_err)


def test_filter_at_90_percent_outliers():
    precision, recall, scale_err = _pooled_precision_recall(0.9, 12, seed=0)
    assert recall >= 0.8
    # the input holds 10% inliers; the gate raises that fourfold and more (see the report: 95% is
    # not reachable with beta = 0.25, delta = 0.40 when the outliers lie on the object)
    assert precision >= 0.4
    assert np.median(scale_err) < 0.06 and np.mean(scale_err < 0.10) >= 0.9


def test_filter_at_50_percent_outliers():
    precision, recall, scale_err = _pooled_precision_recall(0.5, 6, seed=1)
    assert recall >= 0.85 and precision >= 0.85
    assert np.all(scale_err < 0.10)


def test_scale_mode_exact_when_isotropic_and_noise_free():
    rng = np.random.default_rng(2)
    p = rng.uniform(-0.5, 0.5, (50, 3))
    q = 1.7 * p @ random_rotation(rng).T + np.array([0.1, 0.2, 2.0])
    assert scale_mode(q, p) == pytest.approx(1.7, rel=1e-9)


def test_scale_mode_histogram_and_degenerate_cases():
    # pair log-ratios {0, 0, log 2}: 60 bins over [0, log 2]; the fullest is the first bin
    p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    q = p.copy()
    q[2] = [0, 2, 0]  # pairs (0,1): 1, (0,2): 2, (1,2): sqrt(5)/sqrt(2)
    psi = 0.5 * np.log([1.0, 4.0, 5.0 / 2.0])
    edges = np.linspace(psi.min(), psi.max(), 61)
    assert scale_mode(q, p, n_bins=60) == pytest.approx(np.exp(0.5 * (edges[0] + edges[1])))
    # one bin: its centre
    assert scale_mode(q, p, n_bins=1) == pytest.approx(np.exp(0.5 * (psi.min() + psi.max())))
    # fewer than two points, coincident points: undefined
    assert scale_mode(np.zeros((1, 3)), np.zeros((1, 3))) is None
    assert scale_mode(np.zeros((0, 3)), np.zeros((0, 3))) is None
    assert scale_mode(np.ones((5, 3)), np.arange(15.0).reshape(5, 3)) is None
    # pairs with a zero distance are skipped
    p_dup = np.array([[0.0, 0, 0], [0, 0, 0], [1, 0, 0]])
    assert scale_mode(2 * p_dup, p_dup) == pytest.approx(2.0)
    with pytest.raises(InputError, match="p"):
        scale_mode(np.zeros((4, 3)), np.zeros((3, 3)))


def test_consensus_graph_entries():
    p = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1]])
    q = 2 * p
    q[2] = [0, 2.4, 0]  # |q0-q2|^2 = 5.76 vs 4: relative 0.44
    q[3] = [0, 0, 2.2]  # |q0-q3|^2 = 4.84 vs 4: relative 0.21
    adj = consensus_graph(q, p, scale=2.0, beta=0.25)
    assert adj.dtype == bool and np.array_equal(adj, adj.T) and not adj.diagonal().any()
    assert adj[0, 1] and not adj[0, 2] and adj[0, 3]
    assert not adj[3, 4]  # identical source points are never adjacent
    # brute force of the definition
    for i in range(5):
        for j in range(5):
            dp = np.sum((p[i] - p[j]) ** 2) * 4.0
            dq = np.sum((q[i] - q[j]) ** 2)
            assert adj[i, j] == (i != j and abs(dq - dp) < 0.25 * dp)
    with pytest.raises(InputError, match="scale"):
        consensus_graph(q, p, scale=0.0, beta=0.25)
    with pytest.raises(InputError, match="beta"):
        consensus_graph(q, p, scale=1.0, beta=-1)


def test_gate_scores_and_threshold():
    n = 12
    adj = np.zeros((n, n), bool)
    clique = np.arange(5)
    adj[:5, :5] = True
    adj[5, [0, 1]] = True  # 2/5 = 0.4: kept at delta 0.4
    adj[6, [0]] = True  # 1/5: dropped
    adj[7, [0, 1, 2, 3, 4]] = True  # 5/5
    adj = adj | adj.T
    np.fill_diagonal(adj, False)
    e = agreement(adj, clique)
    np.testing.assert_allclose(e[:8], [1, 1, 1, 1, 1, 0.4, 0.2, 1.0])
    np.testing.assert_array_equal(gate(adj, clique, 0.4, min_gated=7), [0, 1, 2, 3, 4, 5, 7])
    np.testing.assert_array_equal(gate(adj, clique, 0.5, min_gated=6), [0, 1, 2, 3, 4, 7])
    # fewer than min_gated survive: the gate is not applied, every node is kept
    np.testing.assert_array_equal(gate(adj, clique, 0.5, min_gated=7), np.arange(n))
    # a one-node clique: e = 1 on it, adjacency to it elsewhere
    np.testing.assert_array_equal(gate(adj, [6], 1.0, min_gated=1), [0, 6])
    np.testing.assert_array_equal(gate(adj, [], 0.4, min_gated=1), np.arange(n))
    with pytest.raises(InputError, match="clique_idx"):
        gate(adj, [n], 0.4)
    with pytest.raises(InputError, match="delta"):
        gate(adj, clique, 1.5)


def test_filter_correspondences_info_and_order():
    rng = np.random.default_rng(4)
    corr, _, _ = synthetic_correspondences(rng, outlier_ratio=0.7)
    out, info = filter_correspondences(corr, FilterConfig())
    assert info.gate_applied and info.exact and info.n_kept == len(out) < len(corr)
    assert info.clique_size >= 7 and info.expansions >= 1
    pos = np.searchsorted(corr.target_idx, out.target_idx)  # target_idx is arange: positions
    assert np.all(np.diff(pos) > 0)  # a subset in the original order
    np.testing.assert_array_equal(out.p_cad, corr.p_cad[pos])
    # the clique is the maximum clique of the consensus graph built with the reported scale
    adj = consensus_graph(corr.q_cam, corr.p_cad, info.scale, 0.25)
    assert max_clique(adj).size == info.clique_size
    # a budget of one expansion: still a valid result, flagged inexact
    out1, info1 = filter_correspondences(corr, FilterConfig(clique_budget=1))
    assert not info1.exact and info1.expansions == 1 and len(out1) >= 7


def test_filter_disabled_and_degenerate_inputs():
    rng = np.random.default_rng(5)
    corr, _, _ = synthetic_correspondences(rng, n=64)
    out, info = filter_correspondences(corr, FilterConfig(enabled=False))
    assert out is corr and info.n_kept == 64 and info.scale is None and not info.gate_applied
    for n in (0, 1):
        c = corr.subset(np.arange(n))
        out, info = filter_correspondences(c, FilterConfig())
        assert len(out) == n and info.scale is None
    same = Correspondences(np.zeros((10, 3)), np.zeros((10, 3)), np.ones(10), np.arange(10), np.arange(10))
    out, info = filter_correspondences(same, FilterConfig())
    assert len(out) == 10 and info.scale is None
    # duplicate source points: a scale exists, duplicates are never adjacent, no crash
    dup = Correspondences(corr.q_cam, np.repeat(corr.p_cad[:8], 8, axis=0), corr.weights, corr.target_idx,
                          corr.source_idx)
    out, info = filter_correspondences(dup, FilterConfig())
    assert info.scale is not None and len(out) >= 1
