import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.geometry.sampling import fps


def test_fps_spreads_and_is_deterministic():
    rng = np.random.default_rng(0)
    # two tight clusters far apart: 2 samples must take one from each
    pts = np.concatenate([rng.normal(0, 0.01, (500, 3)), rng.normal(10, 0.01, (500, 3))])
    idx = fps(pts, 2, seed=3)
    assert len(set(idx.tolist())) == 2 and (idx < 500).sum() == 1
    np.testing.assert_array_equal(fps(pts, 64, seed=3), fps(pts, 64, seed=3))
    assert fps(pts, 64, start_idx=7)[0] == 7


def test_fps_coverage_beats_random():
    rng = np.random.default_rng(1)
    pts = rng.uniform(size=(5000, 3))
    sel = pts[fps(pts, 100)]
    rnd = pts[rng.choice(5000, 100, replace=False)]

    def cover(s):
        return np.max(np.min(np.linalg.norm(pts[:, None] - s[None], axis=2), axis=1))

    assert cover(sel) < 0.8 * cover(rnd)


def test_fps_edge_cases():
    assert fps(np.zeros((0, 3)), 5).shape == (0,)
    np.testing.assert_array_equal(fps(np.ones((3, 3)), 5), [0, 1, 2])
    idx = fps(np.ones((10, 3)), 4)  # all identical: still k distinct valid indices
    assert len(idx) == 4 and len(set(idx.tolist())) == 4 and idx.max() < 10
    two = fps(np.concatenate([np.zeros((6, 3)), np.ones((6, 3))]), 5, start_idx=0)
    assert len(set(two.tolist())) == 5 and two[0] == 0 and two[1] >= 6  # the far cluster comes second
    with pytest.raises(InputError):
        fps(np.ones(5), 2)
