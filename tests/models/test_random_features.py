import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sufleca.errors import InputError
from sufleca.models.base import images_to_tensor
from sufleca.models.random_features import RandomProjectionFeaturizer
from sufleca.models.registry import load_featurizer


def image(seed=0, size=(60, 80)):
    return np.random.default_rng(seed).integers(0, 256, (*size, 3), dtype=np.uint8)


def test_matches_explicit_unfold_and_projection():
    f = RandomProjectionFeaturizer(input_size=16, patch_size=3, dim=8, seed=5)
    img = image(size=(16, 16))
    got = f.feature_maps(img)[0]  # (8,16,16)
    x = images_to_tensor(img, 16) - 0.5
    patches = F.unfold(F.pad(x, (1, 1, 1, 1), mode="replicate"), 3)[0]  # (27, 256)
    gen = torch.Generator().manual_seed(5)
    W = torch.randn(8, 27, generator=gen) / np.sqrt(27)
    want = F.normalize(W @ patches, dim=0).reshape(8, 16, 16)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_deterministic_unit_norm_shapes_and_hash():
    a, b = RandomProjectionFeaturizer(), RandomProjectionFeaturizer()
    imgs = np.stack([image(1), image(2)])
    fa = a.feature_maps(imgs)
    assert fa.shape == (2, 32, 112, 112) and fa.dtype == torch.float32
    torch.testing.assert_close(fa.norm(dim=1), torch.ones(2, 112, 112))
    torch.testing.assert_close(fa, b.feature_maps(imgs))
    assert a.weights_hash == b.weights_hash and len(a.weights_hash) == 16
    hashes = {RandomProjectionFeaturizer(seed=1).weights_hash, RandomProjectionFeaturizer(dim=16).weights_hash,
              RandomProjectionFeaturizer(patch_size=3).weights_hash,
              RandomProjectionFeaturizer(input_size=64).weights_hash,
              RandomProjectionFeaturizer(use_position=True).weights_hash, a.weights_hash}
    assert len(hashes) == 6
    pts = a.featurize_points(image(1), np.array([[0, 0], [79, 59], [40.5, 30.2]]))
    assert pts.shape == (3, 32)
    np.testing.assert_allclose(np.linalg.norm(pts, axis=1), 1, atol=1e-5)


def test_position_option_separates_identical_patches():
    flat = np.full((32, 32, 3), 120, np.uint8)
    plain = RandomProjectionFeaturizer(input_size=32, use_position=False).feature_maps(flat)[0]
    pos = RandomProjectionFeaturizer(input_size=32, use_position=True).feature_maps(flat)[0]
    # without position every pixel of a flat image has the same descriptor; with it they differ
    assert (plain - plain[:, :1, :1]).abs().max() < 1e-5
    assert (pos[:, 0, 0] @ pos[:, -1, -1]) < 0.999


def test_similar_patches_match_better_than_different_ones():
    f = RandomProjectionFeaturizer(input_size=64)
    img = image(3, (64, 64))
    noisy = np.clip(img.astype(int) + np.random.default_rng(4).integers(-10, 11, img.shape), 0, 255).astype(np.uint8)
    d1, d2 = f.feature_maps(img)[0].flatten(1), f.feature_maps(noisy)[0].flatten(1)
    same = (d1 * d2).sum(0)
    other = (d1 * d2.roll(7, dims=1)).sum(0)
    assert same.mean() > other.mean() + 0.3


def test_bad_parameters_and_registry():
    with pytest.raises(InputError, match="patch_size"):
        RandomProjectionFeaturizer(patch_size=4)
    with pytest.raises(InputError, match="dim"):
        RandomProjectionFeaturizer(dim=0)
    f = load_featurizer("random")
    assert isinstance(f, RandomProjectionFeaturizer) and f.weights_hash == RandomProjectionFeaturizer().weights_hash


def test_registry_defers_other_names_to_feature_model(monkeypatch):

    import sufleca.models.feature_model as fm

    with pytest.raises(InputError, match="no trained weights"):
        load_featurizer("small")  # a variant name without weights is refused, never random
    seen = {}

    def fake_load_model(spec, device):
        seen["args"] = (spec, device)
        return RandomProjectionFeaturizer(seed=9)

    monkeypatch.setattr(fm, "load_model", fake_load_model)
    assert load_featurizer("some/model.pt", device="cpu").seed == 9
    assert seen["args"] == ("some/model.pt", torch.device("cpu"))  # the device checked first
    with pytest.raises(InputError, match="'banana' is not a torch device"):
        load_featurizer("some/model.pt", device="banana")

