import json

import numpy as np
import pytest

from sufleca.data.procedural import make_object
from sufleca.errors import InputError, StaleCacheError
from sufleca.render.mesh import save_mesh
from sufleca.retrieval import CadSource, IndexConfig, TemplateConfig, build_index, discover_cads, load_index
from sufleca.retrieval.ann import brute_force


class FakeFeaturizer:
    """Only the attributes an index is keyed by."""

    def __init__(self, weights_hash="aaaa", input_size=64, dim=16):
        self.weights_hash, self.input_size, self.dim = weights_hash, input_size, dim


def test_partitions_and_category_gate(synthetic_index):
    idx = synthetic_index()
    assert idx.categories == [None, "chair", "table"]
    assert idx.partition_size("chair") == 10 * 6
    q = idx.pooled[7]  # template 1 of cad001 (table)
    s, rows = idx.coarse_search(q, 5)
    assert rows[0] == 7 and abs(s[0] - 1) < 1e-5
    s, rows = idx.coarse_search(q, 12, category="chair")
    assert all(idx.cads[idx.template_cad[r]].category == "chair" for r in rows)
    s, rows = idx.coarse_search(q, 200, category=["chair", "table"])
    assert len(rows) == 120 and {idx.cads[idx.template_cad[r]].category for r in rows} == {"chair", "table"}
    with pytest.raises(InputError, match="known categories: chair, table"):
        idx.coarse_search(q, 5, category="sofa")


def test_coarse_search_equals_brute_force_with_hnsw_partitions(synthetic_index):
    idx = synthetic_index(n_cads=120, views=8, ann="hnsw")
    assert idx.ann_kind("chair") == "hnsw"
    rng = np.random.default_rng(5)
    for _ in range(20):
        q = rng.normal(size=16).astype(np.float32)
        q /= np.linalg.norm(q)
        for cat in (None, "table"):
            s_ann, r_ann = idx.coarse_search(q, 30, category=cat)
            s_bf, r_bf = idx.coarse_search(q, 30, category=cat, exact=True)
            np.testing.assert_array_equal(r_ann, r_bf)
            np.testing.assert_allclose(s_ann, s_bf, atol=1e-5)
    # and the merged ungated search is the global brute force
    _, r_all = brute_force(idx.pooled, q[None], 30)
    np.testing.assert_array_equal(idx.coarse_search(q, 30, exact=True)[1], r_all[0])


def test_save_load_round_trip_and_atomic_replace(tmp_path, synthetic_index):
    idx = synthetic_index(ann="hnsw")
    path = tmp_path / "lib.idx"
    idx.save(path)
    back = load_index(path, FakeFeaturizer())
    assert back.cads == idx.cads and back.meta["path"] == str(path)
    for name in ("pooled", "template_cad", "template_view", "patch_start", "patch_count"):
        np.testing.assert_array_equal(getattr(back, name), getattr(idx, name))
    np.testing.assert_array_equal(np.asarray(back.patches), idx.patches)
    assert isinstance(back.patches, np.memmap)
    np.testing.assert_array_equal(back.template_patches(11), idx.template_patches(11))
    q = idx.pooled[3]
    np.testing.assert_array_equal(back.coarse_search(q, 10)[1], idx.coarse_search(q, 10)[1])
    manifest = json.loads((path / "manifest.json").read_text())
    assert [p["kind"] for p in manifest["partitions"]] == ["hnsw"] * 3
    # replacing an existing index leaves no temporary folders behind
    synthetic_index(n_cads=9).save(path)
    assert load_index(path).n_cads == 9
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.idx"]


def test_refuses_stale_and_foreign_folders(tmp_path, synthetic_index):
    idx = synthetic_index()
    path = idx.save(tmp_path / "lib.idx")
    with pytest.raises(StaleCacheError, match="rebuild"):
        load_index(path, FakeFeaturizer(weights_hash="bbbb"))
    with pytest.raises(StaleCacheError):
        load_index(path, FakeFeaturizer(input_size=128))
    with pytest.raises(StaleCacheError):
        load_index(path, template_config=TemplateConfig(fov_deg=40.0))
    with pytest.raises(StaleCacheError):
        load_index(path, index_config=IndexConfig(pool_p=1.0))
    load_index(path, index_config=IndexConfig(batch_size=3))  # batch size does not change descriptors
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="not a retrieval index"):
        idx.save(other)
    assert (other / "keep.txt").read_text() == "x"
    with pytest.raises(InputError, match="no manifest"):
        load_index(other)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["index_config"]["pool_p"] = 2.0  # edited by hand: no longer matches its key
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(StaleCacheError, match="does not match"):
        load_index(path)
    idx.save(path)
    (path / "patches.f16").write_bytes(b"\0" * 10)
    with pytest.raises(InputError, match="patches.f16"):
        load_index(path)


def test_discover_cads_categories_from_folders_and_map(tmp_path):
    mesh = make_object("bin", 0).mesh
    for rel in ("chair/a.ply", "chair/sub/b.obj", "03001627/c.ply", "loose.stl", "table/readme.txt"):
        p = tmp_path / "lib" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if rel.endswith(".txt"):
            p.write_text("not a mesh")
        else:
            save_mesh(mesh, p)
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"03001627": "chair", "loose": "bin"}))
    srcs = discover_cads([tmp_path / "lib"], cmap)
    got = {s.cad_id: s.category for s in srcs}
    assert got == {"03001627/c": "chair", "chair/a": "chair", "chair/sub/b": "chair", "loose": "bin"}
    assert all(s.path.startswith(str(tmp_path)) for s in srcs)
    assert {s.cad_id: s.category for s in discover_cads([tmp_path / "lib"])}["loose"] is None
    with pytest.raises(InputError, match="not a directory"):
        discover_cads([tmp_path / "nope"])
    cmap.write_text("[1, 2]")
    with pytest.raises(InputError, match="categories map"):
        discover_cads([tmp_path / "lib"], cmap)


def test_build_streams_to_disk_and_matches_the_in_memory_build(tmp_path, silhouette_featurizer, renderer_for):
    feat = silhouette_featurizer
    tcfg = TemplateConfig(views_per_ring=(6, 2))
    r = renderer_for(round(tcfg.render_scale * feat.input_size))
    srcs = [CadSource(f"{c}{s}", mesh=make_object(c, s).mesh, category=c) for c in ("bin", "display") for s in (0, 1)]
    mem = build_index(srcs, feat, tcfg, renderer=r, progress=False)
    disk = build_index(srcs, feat, tcfg, renderer=r, progress=False, out=tmp_path / "lib.idx")
    assert mem.n_cads == 4 and mem.n_templates == 4 * 8
    assert mem.template_view.tolist() == list(range(8)) * 4
    np.testing.assert_allclose(disk.pooled, mem.pooled, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(disk.patches), mem.patches)
    np.testing.assert_allclose(np.linalg.norm(mem.pooled, axis=1), 1, atol=1e-5)
    assert (mem.patch_count >= 1).all() and (mem.patch_count <= IndexConfig().max_patches).all()
    assert disk.meta["key"] == mem.meta["key"] and disk.cads == mem.cads
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.idx"]
    with pytest.raises(InputError, match="more than once"):
        build_index(srcs + srcs[:1], feat, tcfg, renderer=r, progress=False)


def test_build_skips_unreadable_meshes_when_asked(tmp_path, silhouette_featurizer, renderer_for):
    feat = silhouette_featurizer
    tcfg = TemplateConfig(views_per_ring=(4,), distance_factors=(1.0,))
    r = renderer_for(round(tcfg.render_scale * feat.input_size))
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nnot really\n")
    srcs = [CadSource("good", mesh=make_object("bin", 2).mesh), CadSource("bad", path=str(bad))]
    with pytest.raises(InputError):
        build_index(srcs, feat, tcfg, renderer=r, progress=False)
    idx = build_index(srcs, feat, tcfg, renderer=r, progress=False, skip_invalid=True)
    assert [c.cad_id for c in idx.cads] == ["good"] and idx.skipped[0]["cad_id"] == "bad"
