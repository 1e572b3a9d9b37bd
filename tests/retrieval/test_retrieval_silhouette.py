import numpy as np
import pytest
import torch

from sufleca.errors import InputError
from sufleca.retrieval.silhouette import SilhouetteFeaturizer


def disc_image(colour_fn, radius=20, centre=(32, 30), size=64, background=(128, 128, 128)):
    yy, xx = np.mgrid[:size, :size]
    inside = (yy - centre[0]) ** 2 + (xx - centre[1]) ** 2 <= radius ** 2
    img = np.empty((size, size, 3), np.uint8)
    img[:] = background
    img[inside] = colour_fn(yy[inside], xx[inside])
    return img, inside


def test_shape_output_unit_norm_and_determinism():
    f = SilhouetteFeaturizer()
    img, _ = disc_image(lambda y, x: np.array([200, 30, 30]))
    fm = f.feature_maps(np.stack([img, img]))
    assert fm.shape == (2, 32, 16, 16) and fm.dtype == torch.float32
    torch.testing.assert_close(fm.norm(dim=1), torch.ones(2, 16, 16))
    torch.testing.assert_close(SilhouetteFeaturizer().feature_maps(img), fm[:1])
    assert SilhouetteFeaturizer(seed=1).weights_hash != f.weights_hash
    assert SilhouetteFeaturizer().weights_hash == f.weights_hash


def test_only_the_silhouette_matters():
    f = SilhouetteFeaturizer()
    red, inside = disc_image(lambda y, x: np.array([200, 30, 30]))
    rng = np.random.default_rng(0)
    # a texture that stays away from the background grey in at least one channel
    textured, _ = disc_image(lambda y, x: np.stack([rng.integers(0, 100, y.size), rng.integers(0, 256, y.size),
                                                     rng.integers(160, 256, y.size)], 1))
    sil = f.silhouette(red)[0, 0].numpy().astype(bool)
    np.testing.assert_array_equal(sil, inside)
    torch.testing.assert_close(f.feature_maps(textured), f.feature_maps(red))
    # another shape gives other descriptors
    square = np.full((64, 64, 3), 128, np.uint8)
    square[12:52, 10:50] = (200, 30, 30)
    cos = (f.feature_maps(square) * f.feature_maps(red)).sum(1)
    assert cos.min() < 0.9


def test_rejects_bad_parameters():
    with pytest.raises(InputError):
        SilhouetteFeaturizer(input_size=60, grid=16)
    with pytest.raises(InputError):
        SilhouetteFeaturizer(scales=())
    with pytest.raises(InputError):
        SilhouetteFeaturizer(background=(0, 0, 300))
