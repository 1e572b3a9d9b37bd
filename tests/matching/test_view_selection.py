import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.matching import select_view, view_scores


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def _reference(t, views):
    return np.array([np.mean(np.max(t.astype(np.float64) @ v.astype(np.float64).T, axis=1)) if len(v)
                     else -np.inf for v in views])


def test_picks_the_view_containing_the_target_descriptors():
    rng = np.random.default_rng(0)
    views = _unit(rng.standard_normal((6, 512, 32)))
    for true_view in range(6):
        t = views[true_view, rng.choice(512, 200, replace=False)]
        best, scores = select_view(t, views)
        assert best == true_view
        assert scores[true_view] == pytest.approx(1.0, abs=1e-5)
        assert np.all(np.delete(scores, true_view) < 0.9)
        np.testing.assert_allclose(scores, _reference(t, views), atol=1e-5)


def test_partial_overlap_and_noise():
    # each view shares a different fraction of its descriptors with the object; the target is
    # noisy copies of the shared part: the view sharing most wins
    rng = np.random.default_rng(1)
    obj = _unit(rng.standard_normal((400, 64)))
    shares = [0.1, 0.3, 0.8, 0.5]
    views = []
    for f in shares:
        k = int(f * 300)
        views.append(np.concatenate([obj[:k], _unit(rng.standard_normal((300 - k, 64)))]))
    t = _unit(obj[:300] + 0.02 * rng.standard_normal((300, 64)))
    best, scores = select_view(t, views)
    assert best == int(np.argmax(shares))
    assert list(np.argsort(scores)) == list(np.argsort(shares))


def test_ties_take_the_lowest_index_and_lists_of_any_size():
    rng = np.random.default_rng(2)
    a = _unit(rng.standard_normal((100, 16)))
    b = _unit(rng.standard_normal((80, 16)))
    t = b[:30]
    best, scores = select_view(t, [a, b, b.copy(), a[:10]])
    assert best == 1 and scores[1] == scores[2]
    best, _ = select_view(t, np.stack([b, b, b]))
    assert best == 0


def test_empty_views_and_targets():
    rng = np.random.default_rng(3)
    v = _unit(rng.standard_normal((5, 8)))
    best, scores = select_view(v[:2], [np.zeros((0, 8), np.float32), v])
    assert best == 1 and scores[0] == -np.inf
    best, scores = select_view(np.zeros((0, 8), np.float32), [v, v])
    assert best == 0 and np.all(scores == -np.inf)
    # a single point and identical descriptors
    one = _unit(np.ones((1, 8)))
    best, scores = select_view(one, [np.repeat(one, 4, 0), -np.repeat(one, 4, 0)])
    assert best == 0 and scores == pytest.approx([1.0, -1.0], abs=1e-6)


def test_invalid_inputs():
    v = _unit(np.ones((4, 8)))
    with pytest.raises(InputError, match="no views"):
        select_view(v, [])
    with pytest.raises(InputError, match=r"view_descs\[1\]"):
        select_view(v, [v, np.ones((4, 7), np.float32)])
    with pytest.raises(InputError, match="view_descs"):
        select_view(v, v)
    with pytest.raises(InputError, match="target_desc"):
        view_scores(np.full((2, 8), np.nan), [v])
