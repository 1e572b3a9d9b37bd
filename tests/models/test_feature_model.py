import numpy as np
import pytest
import torch

from sufleca.errors import ConfigError, InputError
from sufleca.models.base import DenseFeaturizer
from sufleca.models.feature_model import (
    VARIANTS,
    FeatureModel,
    FeatureModelConfig,
    default_model_path,
    load_model,
    read_model_file,
    save_model,
)

TINY = FeatureModelConfig(input_size=64, dim=8, n_bins=6, hidden=16, noc_hidden=8,
                          cnn_channels=(8, 8, 16, 16), cnn_blocks=(1, 1, 1, 1))


def _model(cfg=TINY, seed=0, noc=True):
    torch.manual_seed(seed)
    return FeatureModel(cfg, with_noc_head=noc)


def _image(h=50, w=70, seed=0):
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def test_forward_shapes():
    m = _model()
    out = m(torch.rand(2, 3, 64, 64))
    assert out["descriptors"].shape == (2, 8, 16, 16) and out["descriptors"].dtype == torch.float32
    assert out["features"].shape == (2, 8, 16, 16)
    assert out["noc_logits"].shape == (2, 18, 16, 16)
    torch.testing.assert_close(out["descriptors"].norm(dim=1), torch.ones(2, 16, 16))
    assert "noc_logits" not in m(torch.rand(1, 3, 64, 64), with_noc=False)
    assert "noc_logits" not in _model(noc=False)(torch.rand(1, 3, 64, 64))


def test_is_dense_featurizer():
    m = _model(noc=False)
    assert isinstance(m, DenseFeaturizer)
    assert m.dim == 8 and m.input_size == 64 and m.device == torch.device("cpu")
    fm = m.feature_maps(np.stack([_image(), _image(seed=1)]))
    assert fm.shape == (2, 8, 16, 16)
    torch.testing.assert_close(fm.norm(dim=1), torch.ones(2, 16, 16))
    full = m.featurize(_image())
    assert full.shape == (50, 70, 8) and full.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(full, axis=-1), 1, atol=1e-5)
    pts = m.featurize_points(_image(), np.array([[3, 4], [60, 40]]))
    assert pts.shape == (2, 8)


def test_feature_maps_restores_training_mode():
    m = _model()
    m.train()
    m.feature_maps(_image())
    assert m.training


def test_blend_dimension():
    cfg = TINY.replace(blend=True)
    m = _model(cfg)
    assert m.dim == 8 + 16
    out = m(torch.rand(1, 3, 64, 64))
    assert out["descriptors"].shape == (1, 24, 16, 16)
    torch.testing.assert_close(out["descriptors"].norm(dim=1), torch.ones(1, 16, 16))
    assert VARIANTS["blend"].out_dim == 1152


def test_variants_match_method():
    assert (VARIANTS["base"].dim, VARIANTS["base"].n_bins, VARIANTS["base"].input_size) == (384, 64, 448)
    assert (VARIANTS["s"].dim, VARIANTS["s"].n_bins) == (256, 50)
    assert VARIANTS["small"].encoder == "small_cnn"


def test_config_validation():
    with pytest.raises(ConfigError, match="input_size"):
        FeatureModelConfig(input_size=100)
    with pytest.raises(ConfigError, match="encoder"):
        FeatureModelConfig(encoder="resnet50")
    with pytest.raises(ConfigError, match="unknown key"):
        FeatureModelConfig.from_dict({"dims": 3})


def test_weights_hash_tracks_weights_not_noc_head():
    m = _model()
    h0 = m.weights_hash
    assert len(h0) == 16 and h0 == _model().weights_hash
    with torch.no_grad():
        m.noc_head.conv2.bias.add_(1.0)
    assert m.weights_hash == h0  # the NOC head is not part of featurisation
    with torch.no_grad():
        m.head.out.bias.add_(1.0)
    assert m.weights_hash != h0


def test_save_load_round_trip(tmp_path, capsys):
    m = _model()
    path = tmp_path / "m.pt"
    h = save_model(m, path, meta={"note": "test"})
    blob = read_model_file(path)
    assert blob["weights_hash"] == h and blob["meta"]["note"] == "test"
    loaded = load_model(path)
    assert loaded.noc_head is None and not loaded.training
    assert loaded.weights_hash == h
    err = capsys.readouterr().err
    assert str(path) in err and h in err and len(err.strip().splitlines()) == 1
    img = _image()
    m.eval()
    np.testing.assert_array_equal(m.featurize(img), loaded.featurize(img))
    with_head = load_model(path, with_noc_head=True, verbose=False)
    x = torch.rand(1, 3, 64, 64)
    torch.testing.assert_close(with_head(x)["noc_logits"], m(x)["noc_logits"], rtol=0, atol=0)


def test_batch_norm_and_noc_on_raw_features(tmp_path):
    cfg = FeatureModelConfig.from_dict({**TINY.to_dict(), "norm": "batch", "noc_input": "features"})
    m = _model(cfg)
    assert any(isinstance(x, torch.nn.BatchNorm2d) for x in m.encoder.modules())
    assert any(isinstance(x, torch.nn.BatchNorm2d) for x in m.head.modules())
    assert not any(isinstance(x, torch.nn.GroupNorm) for x in m.modules())
    x = torch.rand(3, 3, 64, 64)
    m.train()
    m(x)  # one training-mode pass moves the running statistics
    m.eval()
    out = m(x)
    # the NOC head reads the raw DPT features: scaling them (not the unit descriptors) changes its logits
    torch.testing.assert_close(out["noc_logits"], m.noc_head(out["features"]))
    assert not torch.allclose(out["noc_logits"], m.noc_head(out["descriptors"]))
    # BatchNorm's integer buffers (num_batches_tracked) are part of the saved, hashed weights
    h = save_model(m, tmp_path / "bn.pt")
    loaded = load_model(tmp_path / "bn.pt", verbose=False)
    assert loaded.weights_hash == h
    img = _image()
    np.testing.assert_array_equal(m.featurize(img), loaded.featurize(img))
    with pytest.raises(ConfigError, match="norm"):
        FeatureModelConfig(norm="layer")
    with pytest.raises(ConfigError, match="noc_input"):
        FeatureModelConfig(noc_input="logits")


def test_inference_file_without_noc_head(tmp_path):
    m = _model()
    path = tmp_path / "m.pt"
    save_model(m, path, include_noc_head=False)
    assert not any(k.startswith("noc_head.") for k in read_model_file(path)["state_dict"])
    load_model(path, verbose=False)
    with pytest.raises(InputError, match="missing keys .*noc_head.conv1.weight"):
        load_model(path, with_noc_head=True, verbose=False)


def _write_blob(path, blob):
    torch.save(blob, path)


def test_missing_and_unexpected_keys_fail_listing_them(tmp_path):
    m = _model()
    path = tmp_path / "m.pt"
    save_model(m, path)
    blob = read_model_file(path)
    blob["state_dict"].pop("head.out.weight")
    blob["state_dict"]["head.extra.weight"] = torch.zeros(3)
    blob["weights_hash"] = ""
    _write_blob(tmp_path / "bad.pt", blob)
    with pytest.raises(InputError) as ei:
        load_model(tmp_path / "bad.pt", verbose=False)
    msg = str(ei.value)
    assert "missing keys (1): head.out.weight" in msg and "unexpected keys (1): head.extra.weight" in msg


def test_edited_weights_fail_hash_check(tmp_path):
    m = _model()
    path = tmp_path / "m.pt"
    save_model(m, path)
    blob = read_model_file(path)
    blob["state_dict"]["head.out.bias"] = blob["state_dict"]["head.out.bias"] + 1
    _write_blob(tmp_path / "edited.pt", blob)
    with pytest.raises(InputError, match="weights hash"):
        load_model(tmp_path / "edited.pt", verbose=False)


def test_variant_needs_allow_random(capsys):
    with pytest.raises(InputError, match="no trained weights exist"):
        load_model("small")
    m = load_model("small", allow_random=True)
    assert isinstance(m, FeatureModel) and m.dim == 64
    assert "RANDOM" in capsys.readouterr().err


def test_bad_specs(tmp_path):
    with pytest.raises(InputError, match="neither a model file nor a variant"):
        load_model(tmp_path / "nope.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InputError, match="cannot read"):
        load_model(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a sufleca-feature-model"):
        load_model(tmp_path / "other.pt")


def test_registry_routes_to_load_model(tmp_path):
    from sufleca.models.registry import load_featurizer
    path = tmp_path / "m.pt"
    h = save_model(_model(), path)
    assert load_featurizer(str(path)).weights_hash == h


def test_vit_variant_builds_tiny(monkeypatch):
    pytest.importorskip("transformers")
    from sufleca.models import encoders, feature_model
    spec = encoders.ViTSpec("dinov2_reg", 32, 12, 4, 14, 56)
    monkeypatch.setitem(encoders.VIT_SPECS, "tiny_vit", spec)
    cfg = FeatureModelConfig(encoder="tiny_vit", input_size=56, dim=16, n_bins=5, hidden=16, noc_hidden=8)
    m = feature_model.FeatureModel(cfg, with_noc_head=True)
    out = m(torch.rand(1, 3, 56, 56))
    assert out["descriptors"].shape == (1, 16, 16, 16) and out["noc_logits"].shape == (1, 15, 16, 16)
    trainable = {n.split(".")[0] for n, p in m.named_parameters() if p.requires_grad}
    assert trainable == {"head", "noc_head"}  # the encoder is frozen
    blend = feature_model.FeatureModel(cfg.replace(blend=True))
    assert blend(torch.rand(1, 3, 56, 56))["descriptors"].shape == (1, 48, 16, 16)


def test_shipped_default_model():
    if not default_model_path().is_file():
        pytest.skip(f"the default model asset is not shipped yet ({default_model_path()})")
    m = load_model(verbose=False)
    assert m.noc_head is None
    img = _image(120, 160)
    d = m.featurize(img)
    assert d.shape == (120, 160, m.dim)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-4)
    assert load_model("default", verbose=False).weights_hash == m.weights_hash


# -- rgbn: RGB plus depth normals --------------------------------------------------------------

TINY_RGBN = TINY.replace(inputs="rgbn")


def _depth_and_camera(h=50, w=70, tilt=0.0):
    from sufleca.types import Camera

    cam = Camera(60.0, 60.0, (w - 1) / 2, (h - 1) / 2, w, h)
    u = np.arange(w, dtype=np.float32)[None, :].repeat(h, 0)
    return (2.0 + tilt * (u - w / 2) / w).astype(np.float32), cam


def test_rgbn_featurisation_reads_depth_and_rgb_does_not():
    from sufleca.models.base import model_inputs

    rgbn, rgb = _model(TINY_RGBN, noc=False).eval(), _model(TINY, noc=False).eval()
    assert rgbn.inputs == "rgbn" and rgbn.config.in_channels == 6 and rgb.inputs == "rgb"
    img = _image()
    flat, cam = _depth_and_camera()
    slanted, _ = _depth_and_camera(tilt=1.5)
    pix = np.array([[10, 10], [35, 25], [60, 40]])
    a = rgbn.featurize_points(img, pix, depth=flat, camera=cam)
    b = rgbn.featurize_points(img, pix, depth=slanted, camera=cam)
    assert np.abs(a - b).max() > 1e-3  # only the depth changed
    np.testing.assert_array_equal(rgb.featurize_points(img, pix, depth=flat, camera=cam),
                                  rgb.featurize_points(img, pix, depth=slanted, camera=cam))
    np.testing.assert_array_equal(rgb.featurize_points(img, pix), rgb.featurize_points(img, pix, depth=flat, camera=cam))
    x = model_inputs(rgbn, img, flat, cam)
    assert x.shape == (1, 6, 64, 64)
    torch.testing.assert_close(x[0, 3:].norm(dim=0), torch.ones(64, 64), atol=1e-4, rtol=0)  # unit normals
    assert float(x[0, 5].mean()) < -0.99  # a fronto-parallel plane faces the camera: n = (0, 0, -1)
    # a crop sees the same normals as the whole image there (cropped depth and camera)
    mask = np.zeros((50, 70), bool)
    mask[10:40, 20:50] = True
    c = rgbn.featurize_points(img, pix[1:2], crop_mask=mask, depth=slanted, camera=cam)
    assert c.shape == (1, 8) and np.isfinite(c).all()
    with pytest.raises(InputError, match="reads depth"):
        rgbn.featurize_points(img, pix)
    with pytest.raises(InputError, match="reads depth"):
        rgbn.feature_maps(np.stack([img, img]))
    with pytest.raises(InputError, match="2 images"):
        rgbn.feature_maps(np.stack([img, img]), [flat], [cam])


def test_rgbn_config_validation_and_round_trip(tmp_path, capsys):
    with pytest.raises(ConfigError, match="inputs"):
        FeatureModelConfig(inputs="rgbd")
    with pytest.raises(ConfigError, match="small CNN"):
        FeatureModelConfig(encoder="dune_vits14_448", input_size=448, inputs="rgbn")
    m = _model(TINY_RGBN)
    path = tmp_path / "rgbn.pt"
    h = save_model(m, path)
    loaded = load_model(path)
    assert loaded.inputs == "rgbn" and loaded.weights_hash == h
    assert "inputs rgbn" in capsys.readouterr().err
    img = _image()
    depth, cam = _depth_and_camera(tilt=0.7)
    m.eval()
    np.testing.assert_array_equal(m.featurize(img, depth, cam), loaded.featurize(img, depth, cam))
    with pytest.raises(InputError, match=r"expected \(B,6,H,W\)"):
        m(torch.rand(1, 3, 64, 64))
    # an rgb file (no "inputs" in its config, as files written before rgbn existed) loads as rgb
    blob = read_model_file(default_model_path())
    assert "inputs" not in blob["config"] or blob["config"]["inputs"] == "rgb"
    assert load_model(verbose=False).inputs == "rgb"


def test_retrieval_refuses_an_rgbn_model():
    from sufleca.retrieval.index import IndexConfig, describe_crops

    m = _model(TINY_RGBN, noc=False).eval()
    with pytest.raises(InputError, match="retrieval reads RGB only"):
        describe_crops(m, np.stack([_image(64, 64)]), [np.ones((64, 64), bool)], config=IndexConfig())
