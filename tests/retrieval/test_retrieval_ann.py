import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.retrieval.ann import AnnIndex, brute_force


def clustered_unit_vectors(n, d, n_clusters=20, spread=0.3, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_clusters, d))
    x = centres[rng.integers(n_clusters, size=n)] + spread * rng.normal(size=(n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_brute_force_matches_a_full_sort_and_breaks_ties_by_id():
    V = clustered_unit_vectors(300, 16)
    Q = clustered_unit_vectors(5, 16, seed=1)
    s, ids = brute_force(V, Q, 10)
    full = Q @ V.T
    for q in range(5):
        want = np.argsort(-full[q], kind="stable")[:10]
        np.testing.assert_array_equal(ids[q], want)
        np.testing.assert_allclose(s[q], full[q, want], rtol=1e-6)
    dup = np.repeat(V[:1], 4, axis=0)  # four identical vectors: ties
    _, ids = brute_force(dup, V[:1], 3)
    assert ids[0].tolist() == [0, 1, 2]
    s, ids = brute_force(V[:3], Q, 10)  # k > N
    assert ids.shape == (5, 3)


def test_exact_index_equals_brute_force():
    V = clustered_unit_vectors(500, 24)
    Q = clustered_unit_vectors(20, 24, seed=2)
    ann = AnnIndex.build(V, kind="auto", exact_max=1000)
    assert ann.kind == "exact"
    s, ids = ann.search(Q, 25)
    s_ref, ids_ref = brute_force(V, Q, 25)
    np.testing.assert_array_equal(ids, ids_ref)
    np.testing.assert_allclose(s, s_ref, atol=1e-5)


def test_hnsw_equals_brute_force_on_a_small_library_and_round_trips():
    V = clustered_unit_vectors(2000, 32)
    Q = clustered_unit_vectors(30, 32, seed=3)
    ann = AnnIndex.build(V, kind="auto", exact_max=100)
    assert ann.kind == "hnsw"
    s, ids = ann.search(Q, 20, ef_search=256)
    s_ref, ids_ref = brute_force(V, Q, 20)
    np.testing.assert_array_equal(ids, ids_ref)
    np.testing.assert_allclose(s, s_ref, atol=1e-5)
    back = AnnIndex.from_bytes(ann.to_bytes(), kind="hnsw")
    s2, ids2 = back.search(Q, 20, ef_search=256)
    np.testing.assert_array_equal(ids2, ids)
    np.testing.assert_array_equal(s2, s)


def test_ann_rejects_bad_input():
    with pytest.raises(InputError):
        AnnIndex.build(np.zeros((0, 4), np.float32))
    with pytest.raises(InputError):
        AnnIndex.build(np.ones((3, 4), np.float32), kind="ivf")
    ann = AnnIndex.build(clustered_unit_vectors(10, 4))
    with pytest.raises(InputError):
        ann.search(np.ones((1, 5), np.float32), 3)
