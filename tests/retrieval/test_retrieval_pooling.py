import numpy as np
import pytest

from sufleca.errors import InputError
from sufleca.retrieval.pooling import gem_pool, masked_patch_descriptors, patch_coverage


def test_patch_coverage_is_the_area_fraction():
    mask = np.zeros((16, 16), bool)
    mask[0:4, 0:4] = True  # patch (0,0) full
    mask[4:6, 4:8] = True  # patch (1,1) half
    mask[15, 15] = True  # patch (3,3) 1/16
    cov = patch_coverage(mask, (4, 4))
    want = np.zeros((4, 4))
    want[0, 0], want[1, 1], want[3, 3] = 1.0, 0.5, 1 / 16
    np.testing.assert_allclose(cov, want, atol=1e-7)


def _unit_fmap(D=8, h=4, w=4, seed=0):
    f = np.random.default_rng(seed).normal(size=(D, h, w)).astype(np.float32)
    return f / np.linalg.norm(f, axis=0, keepdims=True)


def test_masked_patch_descriptors_keep_covered_patches_in_row_major_order():
    f = _unit_fmap()
    mask = np.zeros((16, 16), bool)
    mask[0:4, 4:8] = True  # patch (0,1): 1.0
    mask[8:10, 0:4] = True  # patch (2,0): 0.5 -> kept at min_coverage 0.5
    mask[12, 12] = True  # patch (3,3): 1/16 -> dropped
    desc, rc = masked_patch_descriptors(f, mask, min_coverage=0.5)
    assert rc.tolist() == [[0, 1], [2, 0]]
    np.testing.assert_array_equal(desc, f[:, [0, 2], [1, 0]].T)
    desc, rc = masked_patch_descriptors(f, mask, min_coverage=0.75)
    assert rc.tolist() == [[0, 1]]


def test_masked_patch_descriptors_tiny_and_empty_masks():
    f = _unit_fmap()
    mask = np.zeros((16, 16), bool)
    mask[13, 9] = True  # 1/16 of patch (3,2), below any threshold
    desc, rc = masked_patch_descriptors(f, mask)
    assert rc.tolist() == [[3, 2]] and desc.shape == (1, 8)
    desc, rc = masked_patch_descriptors(f, np.zeros((16, 16), bool))
    assert desc.shape == (0, 8) and rc.shape == (0, 2)
    with pytest.raises(InputError):
        masked_patch_descriptors(f[0], mask)


def test_masked_patch_descriptors_cap_is_spread_and_deterministic():
    f = _unit_fmap(D=4, h=32, w=32)
    mask = np.ones((32, 32), bool)
    d1, rc1 = masked_patch_descriptors(f, mask, max_patches=16)
    _, rc2 = masked_patch_descriptors(f, mask, max_patches=16)
    assert rc1.shape == (16, 2)
    np.testing.assert_array_equal(rc1, rc2)
    assert len({tuple(r) for r in rc1}) == 16
    # farthest point sampling: every grid point lies within 8 cells of a sample (the first 16 patches
    # in row-major order would leave points 31 cells away)
    grid = np.argwhere(mask)
    dmin = np.sqrt(((grid[:, None] - rc1[None]) ** 2).sum(-1)).min(1)
    assert dmin.max() < 8.0
    np.testing.assert_array_equal(d1, f[:, rc1[:, 0], rc1[:, 1]].T)


def test_gem_pool_known_values():
    x = np.array([[0.6, 0.8], [0.8, -0.6]])
    # p = 1: the normalised mean
    m = x.mean(0)
    np.testing.assert_allclose(gem_pool(x, 1.0), m / np.linalg.norm(m), rtol=1e-6)
    # p = 2: signed mean of squares then signed root
    m2 = np.array([(0.36 + 0.64) / 2, (0.64 - 0.36) / 2])
    g = np.sign(m2) * np.sqrt(np.abs(m2))
    np.testing.assert_allclose(gem_pool(x, 2.0), g / np.linalg.norm(g), rtol=1e-6)


def test_gem_pool_is_a_mean_and_sign_symmetric():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 6))
    for p in (1.0, 2.0, 3.0, 7.5):
        g = gem_pool(x, p)
        assert abs(np.linalg.norm(g) - 1) < 1e-6
        np.testing.assert_allclose(gem_pool(-x, p), -g, atol=1e-6)
        flip = x * np.array([1, -1, 1, -1, 1, 1])
        np.testing.assert_allclose(gem_pool(flip, p), g * np.array([1, -1, 1, -1, 1, 1]), atol=1e-6)
    # before normalisation the pooled value lies between the component's min and max: check with
    # one descriptor repeated (the mean of identical values is that value)
    one = np.tile(np.array([[0.2, -0.5, 0.1]]), (5, 1))
    np.testing.assert_allclose(gem_pool(one, 3.0), one[0] / np.linalg.norm(one[0]), rtol=1e-6)


def test_gem_pool_large_p_tends_to_the_largest_magnitude():
    x = np.array([[0.1, 0.0], [0.9, 0.0], [0.2, 1e-3]])
    g = gem_pool(x, 60.0)
    # component 0 tends to max |x| = 0.9 times (1/3)^(1/p); component 1 stays tiny
    assert g[0] > 0.999


def test_gem_pool_rejects_bad_input():
    with pytest.raises(InputError):
        gem_pool(np.zeros((0, 3)), 3.0)
    with pytest.raises(InputError):
        gem_pool(np.ones((2, 3)), 0.5)
