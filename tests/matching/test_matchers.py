import numpy as np
import pytest

from sufleca.config import MatcherConfig
from sufleca.errors import InputError
from sufleca.geometry.sampling import fps
from sufleca.matching import match, mutual_knn, mutual_nn, nearest_neighbour
from sufleca.types import Correspondences


def _unit(x):
    x = np.asarray(x, dtype=np.float64)
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _planted(rng, n_pairs=150, n_extra_t=50, n_extra_s=150, dim=64, noise=0.05):
    """Targets/sources with a known one-to-one matching of n_pairs plus random distractors.

    Returns target_desc, source_desc and the planted map {target i: source j}.
    """
    base = _unit(rng.standard_normal((n_pairs, dim)))
    t = np.concatenate([base + noise * rng.standard_normal((n_pairs, dim)),
                        rng.standard_normal((n_extra_t, dim))])
    s_rows = np.concatenate([base + noise * rng.standard_normal((n_pairs, dim)),
                             rng.standard_normal((n_extra_s, dim))])
    pt, ps = rng.permutation(len(t)), rng.permutation(len(s_rows))
    t, s_rows = _unit(t[pt]), _unit(s_rows[ps])
    inv_t, inv_s = np.argsort(pt), np.argsort(ps)
    planted = {int(inv_t[i]): int(inv_s[i]) for i in range(n_pairs)}
    return t, s_rows, planted


def _reference_mutual_knn(t, s, k, one_to_one=True):
    """Brute force of the definition: full similarity, stable sorts, greedy one-to-one."""
    S = t.astype(np.float64) @ s.astype(np.float64).T
    kr, kc = min(k, s.shape[0]), min(k, t.shape[0])
    row_top = np.argsort(-S, axis=1, kind="stable")[:, :kr]
    col_top = np.argsort(-S, axis=0, kind="stable")[:kc, :]
    cand = [(i, int(j)) for i in range(t.shape[0]) for j in row_top[i] if i in col_top[:, j]]
    cand.sort(key=lambda ij: (-S[ij], ij[0], ij[1]))
    if not one_to_one:
        return cand
    used_t, used_s, out = set(), set(), []
    for i, j in cand:
        if i not in used_t and j not in used_s:
            used_t.add(i)
            used_s.add(j)
            out.append((i, j))
    return out


def _pairs(m):
    return m.pairs()


def test_mutual_knn_equals_its_definition_and_finds_planted_pairs():
    rng = np.random.default_rng(0)
    t, s, planted = _planted(rng)
    m = mutual_knn(t, s, k=12)
    got = _pairs(m)
    assert got == _reference_mutual_knn(t, s, 12)
    # one-to-one, every planted pair found, similarity is the cosine, descending order
    assert len(set(m.target_idx)) == len(m) and len(set(m.source_idx)) == len(m)
    assert set(planted.items()) <= set(got)
    np.testing.assert_allclose(m.similarity, np.sum(t[m.target_idx] * s[m.source_idx], axis=1), atol=1e-5)
    assert np.all(np.diff(m.similarity) <= 0)
    # the random distractors also form some mutual pairs: the matcher does not only return planted ones
    assert len(got) > len(planted)


def test_mutual_knn_without_one_to_one_and_blocks():
    rng = np.random.default_rng(1)
    t, s, _ = _planted(rng, n_pairs=40, n_extra_t=60, n_extra_s=80, dim=16, noise=0.3)
    full = mutual_knn(t, s, k=5, one_to_one=False)
    assert _pairs(full) == _reference_mutual_knn(t, s, 5, one_to_one=False)
    assert len(set(full.target_idx)) < len(full)  # many-to-many before the greedy step
    # blocks of 7 rows give exactly the single-block answer
    for one in (True, False):
        a = mutual_knn(t, s, k=5, block_size=7, one_to_one=one)
        b = mutual_knn(t, s, k=5, block_size=4096, one_to_one=one)
        assert _pairs(a) == _pairs(b)


def test_mutual_nn_is_mutual_argmax():
    rng = np.random.default_rng(2)
    t, s, _ = _planted(rng, noise=0.4, dim=32)
    m = mutual_nn(t, s)
    S = t.astype(np.float64) @ s.astype(np.float64).T
    ref = {(i, int(np.argmax(S[i]))) for i in range(len(t)) if np.argmax(S[:, np.argmax(S[i])]) == i}
    assert set(_pairs(m)) == ref
    assert len(set(m.source_idx)) == len(m)
    # mutual NN is a subset of mutual 12-NN before one-to-one
    assert set(_pairs(m)) <= set(_pairs(mutual_knn(t, s, k=12, one_to_one=False)))


def test_nearest_neighbour_assigns_each_source_and_applies_the_floor():
    rng = np.random.default_rng(3)
    t, s, planted = _planted(rng, dim=32, noise=0.05)
    S = t.astype(np.float64) @ s.astype(np.float64).T
    m = nearest_neighbour(t, s, min_cosine=-1.0)
    assert sorted(m.source_idx.tolist()) == list(range(len(s)))  # every source, once
    for i, j in _pairs(m):
        assert i == int(np.argmax(S[:, j]))
    assert len(set(m.target_idx)) < len(m)  # many-to-one is allowed
    floor = nearest_neighbour(t, s, min_cosine=0.5)
    keep = {(i, j) for i, j in _pairs(m) if S[i, j] >= 0.5}
    assert set(_pairs(floor)) == keep and np.all(floor.similarity >= 0.5)
    assert {j: i for i, j in planted.items()}.items() <= {(j, i) for i, j in _pairs(floor)}


def test_match_caps_by_fps_over_source_points():
    rng = np.random.default_rng(4)
    t, s, _ = _planted(rng, n_pairs=200, n_extra_t=20, n_extra_s=20, dim=64)
    q = rng.uniform(-1, 1, (len(t), 3))
    p = rng.uniform(-1, 1, (len(s), 3))
    uncapped = mutual_knn(t, s, k=12)
    assert len(uncapped) > 100
    cfg = MatcherConfig(max_matches=100, seed=5)
    c = match(t, s, q, p, cfg)
    assert isinstance(c, Correspondences) and len(c) == 100
    sel = np.sort(fps(p[uncapped.source_idx], 100, seed=5))
    np.testing.assert_array_equal(c.source_idx, uncapped.source_idx[sel])
    np.testing.assert_array_equal(c.target_idx, uncapped.target_idx[sel])
    np.testing.assert_allclose(c.q_cam, q[c.target_idx])
    np.testing.assert_allclose(c.p_cad, p[c.source_idx])
    np.testing.assert_allclose(c.weights, uncapped.similarity[sel])
    # no cap when under M
    c_all = match(t, s, q, p, MatcherConfig(max_matches=1000))
    assert _pairs(uncapped) == list(zip(c_all.target_idx.tolist(), c_all.source_idx.tolist()))
    # mutual NN: its only cap is max_matches, by the same FPS
    mnn = mutual_nn(t, s)
    c_mnn = match(t, s, q, p, MatcherConfig(method="mutual_nn", max_matches=50, seed=5))
    sel = np.sort(fps(p[mnn.source_idx], 50, seed=5))
    np.testing.assert_array_equal(c_mnn.source_idx, mnn.source_idx[sel])


def test_match_nn_baseline_subsamples_floors_and_caps():
    rng = np.random.default_rng(6)
    t, s, _ = _planted(rng, n_pairs=300, n_extra_t=100, n_extra_s=100, dim=32, noise=0.1)
    q = rng.uniform(-1, 1, (len(t), 3))
    p = rng.uniform(-1, 1, (len(s), 3))
    cfg = MatcherConfig(method="nn", nn_max_points=250, nn_min_cosine=0.5, nn_max_matches=80, seed=2)
    c = match(t, s, q, p, cfg)
    t_sub, s_sub = fps(q, 250, seed=2), fps(p, 250, seed=2)
    assert set(c.target_idx) <= set(t_sub.tolist()) and set(c.source_idx) <= set(s_sub.tolist())
    assert len(c) == 80 and np.all(c.weights >= 0.5)
    # reference: each subsampled source to its nearest subsampled target, floor, then FPS cap
    S = t[t_sub].astype(np.float64) @ s[s_sub].astype(np.float64).T
    nn_t = np.argmax(S, axis=0)
    ok = S[nn_t, np.arange(len(s_sub))] >= 0.5
    ref = {(int(t_sub[nn_t[j]]), int(s_sub[j])) for j in np.flatnonzero(ok)}
    got = set(zip(c.target_idx.tolist(), c.source_idx.tolist()))
    assert got <= ref and len(ref) > 80
    uncapped = match(t, s, q, p, cfg.replace(nn_max_matches=10_000))
    assert set(zip(uncapped.target_idx.tolist(), uncapped.source_idx.tolist())) == ref


def test_identical_features_give_a_defined_diagonal():
    # exact one-hot rows: every similarity is exactly 1, so every comparison is a tie
    t = np.zeros((30, 8), np.float32)
    t[:, 0] = 1
    s = np.zeros((40, 8), np.float32)
    s[:, 0] = 1
    for block_size in (3, 2048):
        m = mutual_knn(t, s, k=12, block_size=block_size)
        assert _pairs(m) == [(i, i) for i in range(12)]
        assert _pairs(mutual_nn(t, s, block_size=block_size)) == [(0, 0)]
    nn = nearest_neighbour(t, s)
    assert set(nn.target_idx.tolist()) == {0} and len(nn) == 40
    q, p = np.zeros((30, 3)), np.zeros((40, 3))  # duplicate points too
    c = match(t, s, q, p, MatcherConfig(max_matches=5))
    assert len(c) == 5 and len(set(c.source_idx.tolist())) == 5
    np.testing.assert_array_equal(c.source_idx, match(t, s, q, p, MatcherConfig(max_matches=5)).source_idx)


def test_empty_single_and_zero_rows():
    d = 16
    one = _unit(np.ones((1, d)))
    empty = np.zeros((0, d), np.float32)
    for fn in (mutual_knn, mutual_nn, nearest_neighbour):
        assert len(fn(empty, one)) == 0 and len(fn(one, empty)) == 0
        assert len(fn(empty, empty)) == 0
    assert _pairs(mutual_knn(one, one)) == [(0, 0)]
    assert len(match(empty, one, np.zeros((0, 3)), np.zeros((1, 3)))) == 0
    c = match(one, one, np.ones((1, 3)), np.zeros((1, 3)))
    assert len(c) == 1 and c.weights[0] == pytest.approx(1.0)
    for method in ("nn", "mutual_nn", "mutual_knn"):
        assert len(match(empty, empty, np.zeros((0, 3)), np.zeros((0, 3)), MatcherConfig(method=method))) == 0
    # zero descriptors: similarity 0 with everything, no NaN
    z = np.zeros((5, d), np.float32)
    m = mutual_knn(z, _unit(np.random.default_rng(0).standard_normal((7, d))))
    assert np.all(m.similarity == 0) and len(m) == 5


def test_invalid_inputs_raise_input_error():
    rng = np.random.default_rng(7)
    t = _unit(rng.standard_normal((10, 8)))
    with pytest.raises(InputError, match="source_desc"):
        mutual_knn(t, _unit(rng.standard_normal((10, 9))))
    bad = t.copy()
    bad[3, 2] = np.nan
    with pytest.raises(InputError, match="target_desc"):
        mutual_knn(bad, t)
    with pytest.raises(InputError, match="q_cam"):
        match(t, t, np.zeros((9, 3)), np.zeros((10, 3)))
    with pytest.raises(InputError, match="p_cad"):
        match(t, t, np.zeros((10, 3)), np.zeros((10, 2)))
    with pytest.raises(InputError, match="k"):
        mutual_knn(t, t, k=0)
    with pytest.raises(InputError, match="target_desc"):
        mutual_knn(t[0], t)


def test_large_problem_in_bounded_blocks():
    # 8192 x 8192: blocks of 2048 rows keep memory to 64 MB per block; planted pairs all found
    rng = np.random.default_rng(8)
    n, d = 8192, 16
    base = _unit(rng.standard_normal((n, d)))
    perm = rng.permutation(n)
    s = _unit(base[perm] + 1e-3 * rng.standard_normal((n, d)))
    m = mutual_knn(base, s, k=12, block_size=2048)
    found = dict(zip(m.target_idx.tolist(), m.source_idx.tolist()))
    inv = np.argsort(perm)
    hit = np.mean([found.get(i, -1) == inv[i] for i in range(n)])
    assert hit > 0.99
