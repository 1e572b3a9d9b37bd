"""Maximum clique by branch and bound with a greedy-colouring bound, under an expansion budget.

docs/method.md step 7: the consensus graph of the putative correspondences is searched for its maximum
clique. The search follows Tomita and Seki's MCQ (2003) in the bitset form of San Segundo's BBMC
(2011):

- vertices are renumbered once by non-increasing degree (ties: lower original index first);
- at every search node the candidate set ``P`` is greedily coloured in that order (each colour
  class an independent set built with bitset masks); a vertex of colour ``k`` cannot extend the
  current clique ``C`` by more than ``k`` vertices, so branching visits vertices from the highest
  colour down and stops as soon as ``|C| + k <= |best|``; vertices whose colour cannot beat the
  incumbent are not even listed;
- the incumbent starts as a greedy clique (repeatedly take the candidate with most neighbours among
  the remaining candidates), so a search stopped early still returns a useful clique.

One *expansion* is one search node, i.e. one colouring of a candidate set (the root counts as the
first). When ``budget`` expansions have been made the search stops and returns the best clique
found so far, which is always a valid clique; ``exact`` tells whether the search finished, in which
case the clique is maximum. Everything is deterministic: no randomness, fixed tie-breaking.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numba import njit

from ..errors import InputError

# De Bruijn sequence for the index of the lowest set bit of a 64-bit word.
_DEBRUIJN_INT = 0x03F79D71B4CB0A89
_DEBRUIJN = np.uint64(_DEBRUIJN_INT)
_DEBRUIJN_TABLE = np.zeros(64, dtype=np.int64)
for _i in range(64):
    _DEBRUIJN_TABLE[(((1 << _i) * _DEBRUIJN_INT) % (1 << 64)) >> 58] = _i
del _i


@dataclasses.dataclass(frozen=True)
class CliqueResult:
    """A clique of an undirected graph.

    nodes: (K,) int64 vertex indices, sorted ascending; expansions: search nodes visited;
    exact: True when the search completed within the budget (``nodes`` is then a maximum clique).
    """

    nodes: np.ndarray
    expansions: int
    exact: bool

    @property
    def size(self) -> int:
        return int(self.nodes.shape[0])


@njit(cache=True, nogil=True)
def _lowest_bit(word):
    """Index (int64) of the lowest set bit of a non-zero uint64 ``word``."""
    low = word & (~word + np.uint64(1))
    return _DEBRUIJN_TABLE[(low * _DEBRUIJN) >> np.uint64(58)]


@njit(cache=True, nogil=True)
def _popcount(word):
    w = word - ((word >> np.uint64(1)) & np.uint64(0x5555555555555555))
    w = (w & np.uint64(0x3333333333333333)) + ((w >> np.uint64(2)) & np.uint64(0x3333333333333333))
    w = (w + (w >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (w * np.uint64(0x0101010101010101)) >> np.uint64(56)


@njit(cache=True, nogil=True)
def _colour(P, nbr, kmin, out_order, out_col):
    """Greedy colouring of the bitset ``P`` (W,) in vertex-index order.

    Writes the vertices whose colour is >= ``kmin`` to ``out_order`` with their colours in
    ``out_col`` (non-decreasing) and returns how many were written and the number of colours used.
    """
    W = P.shape[0]
    U = P.copy()
    Q = np.empty(W, dtype=np.uint64)
    k = 0
    cnt = 0
    first = 0  # words below ``first`` of U are empty
    while True:
        while first < W and U[first] == np.uint64(0):
            first += 1
        if first == W:
            break
        k += 1
        for x in range(first, W):
            Q[x] = U[x]
        for w in range(first, W):
            while Q[w] != np.uint64(0):
                b = _lowest_bit(Q[w])
                bit = np.uint64(1) << np.uint64(b)
                v = w * 64 + b
                U[w] ^= bit
                Q[w] ^= bit
                for x in range(w, W):
                    Q[x] &= ~nbr[v, x]
                if k >= kmin:
                    out_order[cnt] = v
                    out_col[cnt] = k
                    cnt += 1
    return cnt, k


@njit(cache=True, nogil=True)
def _greedy_clique(nbr, n):
    """A clique built greedily: repeatedly the candidate with most neighbours among candidates."""
    W = nbr.shape[1]
    cand = np.zeros(W, dtype=np.uint64)
    for v in range(n):
        cand[v >> 6] |= np.uint64(1) << np.uint64(v & 63)
    out = np.empty(n, dtype=np.int64)
    size = 0
    while True:
        best_v = -1
        best_deg = -1
        for w in range(W):
            word = cand[w]
            while word != np.uint64(0):
                b = _lowest_bit(word)
                word ^= np.uint64(1) << np.uint64(b)
                v = w * 64 + b
                deg = 0
                for x in range(W):
                    deg += _popcount(cand[x] & nbr[v, x])
                if deg > best_deg:
                    best_deg = deg
                    best_v = v
        if best_v < 0:
            break
        out[size] = best_v
        size += 1
        for x in range(W):
            cand[x] &= nbr[best_v, x]
    return out[:size].copy()


@njit(cache=True, nogil=True)
def _branch_and_bound(nbr, n, budget):
    """MCQ over bitset adjacency ``nbr`` (n, W) uint64 (vertices already in search order).

    Returns (clique vertices (K,) int64 in search numbering, expansions, exact).
    """
    W = nbr.shape[1]
    init = _greedy_clique(nbr, n)
    best = np.empty(n, dtype=np.int64)
    best_size = init.shape[0]
    best[:best_size] = init
    if n == 0:
        return best[:0].copy(), 0, True

    root = np.zeros(W, dtype=np.uint64)
    for v in range(n):
        root[v >> 6] |= np.uint64(1) << np.uint64(v & 63)
    root_order = np.empty(n, dtype=np.int64)
    root_col = np.empty(n, dtype=np.int64)
    cnt0, n_colours = _colour(root, nbr, best_size + 1, root_order, root_col)
    # a search node at depth d holds a clique of d vertices plus a non-empty candidate set, so
    # d + 1 <= omega <= n_colours: n_colours levels suffice.
    depth_max = n_colours + 1
    P = np.zeros((depth_max, W), dtype=np.uint64)
    order = np.empty((depth_max, n), dtype=np.int64)
    col = np.empty((depth_max, n), dtype=np.int64)
    pos = np.empty(depth_max, dtype=np.int64)
    C = np.empty(n, dtype=np.int64)
    c_size = 0
    P[0, :] = root
    order[0, :cnt0] = root_order[:cnt0]
    col[0, :cnt0] = root_col[:cnt0]
    pos[0] = cnt0 - 1
    expansions = 1
    exact = True
    newP = np.empty(W, dtype=np.uint64)
    d = 0
    while d >= 0:
        i = pos[d]
        if i < 0 or c_size + col[d, i] <= best_size:
            # level exhausted or pruned: back up and drop the vertex chosen at the parent level
            d -= 1
            if d >= 0:
                c_size -= 1
                v = C[c_size]
                P[d, v >> 6] &= ~(np.uint64(1) << np.uint64(v & 63))
            continue
        v = order[d, i]
        pos[d] = i - 1
        C[c_size] = v
        c_size += 1
        empty = True
        for x in range(W):
            newP[x] = P[d, x] & nbr[v, x]
            if newP[x] != np.uint64(0):
                empty = False
        if empty:
            if c_size > best_size:
                best_size = c_size
                best[:c_size] = C[:c_size]
            c_size -= 1
            P[d, v >> 6] &= ~(np.uint64(1) << np.uint64(v & 63))
            continue
        if expansions >= budget:
            exact = False
            break
        expansions += 1
        P[d + 1, :] = newP
        cnt, _ = _colour(P[d + 1], nbr, best_size - c_size + 1, order[d + 1], col[d + 1])
        pos[d + 1] = cnt - 1
        d += 1
    return best[:best_size].copy(), expansions, exact


@njit(cache=True, nogil=True)
def _pack_permuted(adj, perm):
    """Bitsets (n, W) uint64 of the graph relabelled by ``perm``: bit b of row a = adj[perm[a], perm[b]]."""
    n = adj.shape[0]
    W = max(1, (n + 63) // 64)
    nbr = np.zeros((n, W), dtype=np.uint64)
    for a in range(n):
        row = adj[perm[a]]
        for b in range(n):
            if row[perm[b]]:
                nbr[a, b >> 6] |= np.uint64(1) << np.uint64(b & 63)
    return nbr


def max_clique_unchecked(a: np.ndarray, budget: int) -> CliqueResult:
    """``max_clique`` on a validated bool adjacency (symmetric, False diagonal)."""
    n = a.shape[0]
    if n == 0:
        return CliqueResult(np.zeros(0, dtype=np.int64), 0, True)
    degree = a.sum(axis=1)
    perm = np.lexsort((np.arange(n), -degree)).astype(np.int64)  # degree descending, then index
    nodes, expansions, exact = _branch_and_bound(_pack_permuted(a, perm), n, int(budget))
    return CliqueResult(np.sort(perm[nodes]).astype(np.int64), int(expansions), bool(exact))


def check_adjacency(adj: np.ndarray, name: str = "adj") -> np.ndarray:
    """Validate a square, symmetric adjacency matrix; returns it as bool with a False diagonal."""
    a = np.asarray(adj)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise InputError(f"{name}: expected a square (N,N) adjacency matrix, got shape {a.shape}")
    if a.dtype != bool:
        if not (np.issubdtype(a.dtype, np.number) and np.all((a == 0) | (a == 1))):
            raise InputError(f"{name}: expected a boolean (or 0/1) matrix, got dtype {a.dtype}")
        a = a.astype(bool)
    if not np.array_equal(a, a.T):
        raise InputError(f"{name}: adjacency matrix is not symmetric")
    a = a.copy()
    np.fill_diagonal(a, False)
    return a


def max_clique(adj: np.ndarray, budget: int = 20000) -> CliqueResult:
    """Maximum clique of an undirected graph, by bounded branch and bound.

    Args:
        adj: (N,N) symmetric boolean adjacency (0/1 numbers accepted); the diagonal is ignored.
        budget: maximum number of expansions (search nodes, the root included), >= 1.

    Returns:
        ``CliqueResult(nodes (K,) int64 sorted, expansions, exact)``. An empty graph (N = 0) gives
        an empty clique; N >= 1 always gives at least one vertex. ``exact`` is False when the
        budget ran out, in which case ``nodes`` is the best clique found (still a clique).

    Raises:
        InputError: ``adj`` not square, not symmetric or not boolean; ``budget`` < 1.
    """
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)) or budget < 1:
        raise InputError(f"budget: must be an integer >= 1, got {budget!r}")
    return max_clique_unchecked(check_adjacency(adj), int(budget))


def is_clique(adj: np.ndarray, nodes: np.ndarray) -> bool:
    """True when every pair of distinct ``nodes`` is adjacent in ``adj`` (N,N) bool."""
    idx = np.asarray(nodes, dtype=np.int64)
    if idx.size != np.unique(idx).size:
        return False
    sub = np.asarray(adj, dtype=bool)[np.ix_(idx, idx)]
    return bool(np.all(sub | np.eye(idx.size, dtype=bool)))
