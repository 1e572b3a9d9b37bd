"""The retrieval head: featuriser wrapper, file round trip and refusals, training on a known problem,
and the head training data built from procedural renders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sufleca.errors import InputError, StaleCacheError
from sufleca.models.random_features import RandomProjectionFeaturizer
from sufleca.retrieval.head import (
    HeadFeaturizer,
    RetrievalHead,
    RetrievalHeadConfig,
    default_head_path,
    featurizer_for_index,
    load_head,
    retrieval_featurizer,
    save_head,
)
from sufleca.retrieval.head_train import (
    HeadData,
    HeadTrainConfig,
    PatchSets,
    head_cads,
    make_head_data,
    retrieval_accuracy,
    train_head,
)


def _images(n=2, size=64, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=(n, size, size, 3), dtype=np.uint8)


@pytest.fixture()
def base():
    return RandomProjectionFeaturizer(input_size=64, dim=16, seed=3)


def test_head_featurizer_maps_are_unit_and_hash_covers_base_and_head(base):
    torch.manual_seed(0)
    head = RetrievalHead(RetrievalHeadConfig(in_dim=16, hidden=32, layers=1, out_dim=8))
    feat = HeadFeaturizer(base, head)
    fm = feat.feature_maps(_images())
    b = base.feature_maps(_images())
    assert fm.shape == (2, 8, b.shape[2], b.shape[3])
    assert torch.allclose(fm.norm(dim=1), torch.ones(2, b.shape[2], b.shape[3]), atol=1e-5)
    assert feat.dim == 8 and feat.input_size == base.input_size
    torch.manual_seed(1)
    other = HeadFeaturizer(base, RetrievalHead(RetrievalHeadConfig(in_dim=16, hidden=32, layers=1, out_dim=8)))
    assert len({feat.weights_hash, other.weights_hash, base.weights_hash}) == 3
    with pytest.raises(InputError, match="expects 32-dim"):
        HeadFeaturizer(base, RetrievalHead(RetrievalHeadConfig(in_dim=32)))


def test_head_file_round_trip_and_refusals(base, tmp_path, capsys):
    torch.manual_seed(0)
    head = RetrievalHead(RetrievalHeadConfig(in_dim=16, hidden=32, layers=2, out_dim=8))
    path = save_head(head, tmp_path / "h.pt", base.weights_hash, {"note": "test"})
    loaded = load_head(path, base)
    assert "loaded retrieval head" in capsys.readouterr().err
    ref = HeadFeaturizer(base, head)
    assert loaded.weights_hash == ref.weights_hash
    assert torch.equal(loaded.feature_maps(_images()), ref.feature_maps(_images()))
    other_base = RandomProjectionFeaturizer(input_size=64, dim=16, seed=4)
    with pytest.raises(StaleCacheError, match="trained on feature model"):
        load_head(path, other_base)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="bad.pt"):
        load_head(bad, base)
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not a sufleca retrieval head"):
        load_head(tmp_path / "other.pt", base)
    with pytest.raises(InputError, match="file not found"):
        load_head(tmp_path / "missing.pt", base)
    # auto: a base the shipped head was not trained on is used as is, with a note saying so;
    # "none" never adds a head and says nothing
    capsys.readouterr()
    assert retrieval_featurizer(base, "auto") is base
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "note" in err[0] and base.weights_hash in err[0]
    assert retrieval_featurizer(base, "none") is base
    assert capsys.readouterr().err == ""
    assert retrieval_featurizer(base, path).weights_hash == ref.weights_hash
    assert featurizer_for_index(base, {"weights_hash": base.weights_hash}, "auto") is base
    assert featurizer_for_index(base, {"weights_hash": "ffff"}, path).weights_hash == ref.weights_hash
    recorded = {"weights_hash": ref.weights_hash, "head_path": str(path)}
    assert featurizer_for_index(base, recorded, "auto").weights_hash == ref.weights_hash
    assert featurizer_for_index(base, recorded, "none") is base


def test_shipped_head_fits_the_shipped_model():
    from sufleca.models.registry import load_featurizer

    if not default_head_path().is_file():
        pytest.skip("no shipped retrieval head in this checkout")
    model = load_featurizer("default")
    feat = retrieval_featurizer(model, "auto")
    assert isinstance(feat, HeadFeaturizer) and feat.base is model
    assert featurizer_for_index(model, {"weights_hash": model.weights_hash}) is model  # built without a head


def _known_problem(n_cads, per_cad, rng, dim=16, signal=4):
    """Patch sets whose CAD identity lives in ``signal`` dims, drowned by a per-set nuisance of
    larger norm in the other dims: raw pooled descriptors are dominated by the nuisance, a head
    that suppresses those dims retrieves perfectly."""
    sig = rng.normal(size=(n_cads, signal))

    def sets(n_per):
        out, cads = [], []
        for c in range(n_cads):
            for _ in range(n_per):
                n = int(rng.integers(10, 30))
                x = np.zeros((n, dim))
                x[:, :signal] = sig[c] + 0.3 * rng.normal(size=(n, signal))
                x[:, signal:] = 3.0 * rng.normal(size=dim - signal) + 0.3 * rng.normal(size=(n, dim - signal))
                out.append((x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32))
                cads.append(c)
        return PatchSets.from_lists(out, cads, dim)

    cads = [("chair", i) for i in range(n_cads)]
    return HeadData(cads=cads, templates=sets(per_cad), queries=sets(2))


def test_train_head_learns_a_known_separable_problem():
    rng = np.random.default_rng(0)
    train, val = _known_problem(40, 4, rng), _known_problem(30, 4, rng)
    base_acc = retrieval_accuracy(None, val)
    cfg = HeadTrainConfig(steps=400, batch_cads=16, templates_per_cad=2, patches_per_set=8, eval_every=100,
                          warmup_steps=20, lr=1e-2, weight_decay=0.0,
                          head=RetrievalHeadConfig(in_dim=16, hidden=32, layers=1, out_dim=8))
    head, hist = train_head(train, val, cfg, progress=False)
    assert base_acc["top1"] < 0.2  # the nuisance dominates the raw descriptors
    assert hist["best"]["top1"] >= 0.75 and hist["best"]["top5"] >= 0.95
    assert hist["baseline"] == base_acc
    assert retrieval_accuracy(head, val) == hist["best"]  # the returned head is the best one
    short = cfg.replace(steps=40, eval_every=20)
    assert train_head(train, val, short, progress=False)[1]["loss"] == \
        train_head(train, val, short, progress=False)[1]["loss"]  # deterministic


def test_head_cads_are_distinct_per_category_and_split_disjoint():
    tr, va = head_cads("train", 5, 0), head_cads("val", 5, 1)
    assert len(tr) == 45 and len(set(tr)) == 45
    assert all(0 <= s < 800_000 for _, s in tr) and all(800_000 <= s < 900_000 for _, s in va)
    assert head_cads("train", 5, 0) == tr
    with pytest.raises(InputError, match="split"):
        head_cads("nope", 1, 0)


def test_make_head_data_shapes_and_determinism(silhouette_featurizer, renderer_for):
    renderer_for(80)  # skips without an OpenGL context
    cads = [("chair", 11), ("table", 12)]
    d = make_head_data(silhouette_featurizer, cads, 2, split="train", seed=0, progress=False)
    assert sorted(set(d.queries.cad.tolist())) == [0, 1] and (np.bincount(d.queries.cad) == 2).all()
    assert np.bincount(d.templates.cad).tolist() == [48, 48]
    assert d.templates.patches.shape[1] == silhouette_featurizer.dim
    assert (d.templates.count >= 1).all() and d.templates.count.sum() == d.templates.patches.shape[0]
    assert d.templates.pos.shape == (d.templates.patches.shape[0], 2) and np.abs(d.templates.pos).max() <= 0.5
    assert np.abs(d.queries.pos.astype(np.float32)).mean() > 0.1  # real positions, not the default centre
    d2 = make_head_data(silhouette_featurizer, cads, 2, split="train", seed=0, progress=False)
    assert np.array_equal(d.queries.patches, d2.queries.patches)
    # a query is nearer its own CAD's best view than the other CAD's in most cases (silhouettes)
    assert retrieval_accuracy(None, d)["top1"] >= 0.5


def test_patch_positions_and_a_position_head(base):
    from sufleca.retrieval.head import position_features
    from sufleca.retrieval.pooling import patch_positions

    xy = patch_positions(np.array([[0, 0], [3, 1], [1, 3]]), (4, 4))  # (row, col) -> (x, y)
    assert np.allclose(xy, [[-0.375, -0.375], [-0.125, 0.375], [0.375, -0.125]])
    f = position_features(torch.from_numpy(xy), 2)
    assert f.shape == (3, 10) and torch.allclose(f[:, :2], torch.from_numpy(xy))
    torch.manual_seed(0)
    head = RetrievalHead(RetrievalHeadConfig(in_dim=16, hidden=32, layers=1, out_dim=8, position_freqs=2))
    x = torch.nn.functional.normalize(torch.randn(3, 16), dim=1)
    with pytest.raises(InputError, match="needs the patch positions"):
        head(x)
    a, b = head(x, torch.from_numpy(xy)), head(x, torch.from_numpy(-xy))
    assert not torch.allclose(a, b)  # the position changes the descriptor
    # the featuriser feeds each map cell its own position: a cell's output equals the head applied
    # to that cell's base descriptor at that cell's position
    feat = HeadFeaturizer(base, head)
    img = _images(1)
    fb, fh = base.feature_maps(img)[0], feat.feature_maps(img)[0]
    h, w = fb.shape[1:]
    r, c = 2, w - 1
    want = head(fb[:, r, c][None], torch.from_numpy(patch_positions(np.array([[r, c]]), (h, w))))[0]
    assert torch.allclose(fh[:, r, c], want, atol=1e-5)


def test_index_records_the_shipped_head_without_a_machine_path():
    from sufleca.retrieval.head import SHIPPED_HEAD, head_reference, resolve_head_reference

    assert head_reference(default_head_path()) == SHIPPED_HEAD
    assert resolve_head_reference(SHIPPED_HEAD) == default_head_path()
    assert resolve_head_reference(head_reference("/elsewhere/head.pt")) == Path("/elsewhere/head.pt")
