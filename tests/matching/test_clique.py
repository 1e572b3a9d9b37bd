import networkx as nx
import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.matching import max_clique
from sufleca.matching.clique import is_clique


def _random_graph(rng, n, p):
    upper = np.triu(rng.random((n, n)) < p, 1)
    return upper | upper.T


def _nx_max_clique_size(adj):
    return len(max(nx.find_cliques(nx.from_numpy_array(adj.astype(int))), key=len))


@pytest.mark.slow
def test_exact_against_networkx_on_random_graphs():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(20, 81))
        p = float(rng.uniform(0.05, 0.9))
        if p > 0.55:  # keep networkx (which enumerates all maximal cliques) fast
            n = min(n, 40 if p < 0.75 else 30)
        adj = _random_graph(rng, n, p)
        res = max_clique(adj)
        assert res.exact and res.expansions >= 1
        assert is_clique(adj, res.nodes)
        assert res.size == _nx_max_clique_size(adj), (n, p)
        assert np.all(np.diff(res.nodes) > 0) and res.nodes.dtype == np.int64


def test_planted_clique_and_two_components():
    rng = np.random.default_rng(1)
    adj = _random_graph(rng, 200, 0.1)
    planted = np.sort(rng.choice(200, 25, replace=False))
    adj[np.ix_(planted, planted)] = True
    np.fill_diagonal(adj, False)
    res = max_clique(adj)
    assert res.exact
    np.testing.assert_array_equal(res.nodes, planted)
    # two disjoint cliques of 5 and 6 vertices
    adj = np.zeros((11, 11), bool)
    adj[:5, :5] = True
    adj[5:, 5:] = True
    np.fill_diagonal(adj, False)
    np.testing.assert_array_equal(max_clique(adj).nodes, np.arange(5, 11))


def test_budget_returns_a_valid_clique_that_grows_with_the_budget():
    for seed in range(5):
        adj = _random_graph(np.random.default_rng(seed), 120, 0.5)
        one = max_clique(adj, budget=1)
        assert is_clique(adj, one.nodes) and one.size >= 1
        assert one.expansions == 1 and not one.exact
        sizes = []
        for budget in (1, 3, 10, 30, 100, 300, 1000, 10**7):
            r = max_clique(adj, budget=budget)
            assert is_clique(adj, r.nodes) and r.expansions <= budget
            sizes.append(r.size)
        assert sizes == sorted(sizes)  # the same deterministic search, a longer prefix of it
        assert r.exact
        if seed == 0:
            assert r.size == _nx_max_clique_size(adj)


def test_small_and_degenerate_graphs():
    r = max_clique(np.zeros((0, 0), bool))
    assert r.size == 0 and r.exact
    np.testing.assert_array_equal(max_clique(np.zeros((1, 1), bool)).nodes, [0])
    np.testing.assert_array_equal(max_clique(np.zeros((5, 5), bool)).nodes, [0])  # no edges
    full = ~np.eye(70, dtype=bool)  # spans two 64-bit words
    np.testing.assert_array_equal(max_clique(full).nodes, np.arange(70))
    # 0/1 integers are accepted; a self-loop on the diagonal is ignored
    a = np.array([[1, 1, 0], [1, 0, 1], [0, 1, 0]])
    assert max_clique(a).size == 2


def test_deterministic_and_relabelling_invariant_in_size():
    rng = np.random.default_rng(3)
    adj = _random_graph(rng, 120, 0.4)
    a, b = max_clique(adj), max_clique(adj)
    np.testing.assert_array_equal(a.nodes, b.nodes)
    assert a.expansions == b.expansions
    perm = rng.permutation(120)
    assert max_clique(adj[np.ix_(perm, perm)]).size == a.size


def test_invalid_adjacency():
    with pytest.raises(InputError, match="square"):
        max_clique(np.zeros((3, 4), bool))
    asym = np.zeros((3, 3), bool)
    asym[0, 1] = True
    with pytest.raises(InputError, match="symmetric"):
        max_clique(asym)
    with pytest.raises(InputError, match="budget"):
        max_clique(np.zeros((3, 3), bool), budget=0)
    with pytest.raises(InputError, match="boolean"):
        max_clique(np.full((2, 2), 0.5))
