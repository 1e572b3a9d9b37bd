import dataclasses
import os

import numpy as np
import pytest
import trimesh

from sufleca.config import PoolConfig, ViewsConfig
from sufleca.errors import InputError, StaleCacheError
from sufleca.geometry.sampling import fps
from sufleca.models.random_features import RandomProjectionFeaturizer
from sufleca.pool import (
    POOL_FORMAT_VERSION,
    PoolCache,
    PoolKey,
    RenderPool,
    build_pool,
    default_cache_dir,
    load_pool,
    save_pool,
)
from sufleca.render.mesh import Mesh, mesh_hash
from sufleca.render.renderer import Renderer
from sufleca.render.views import view_cameras

CFG = PoolConfig(views=ViewsConfig(size=96), n_select_points=64, n_match_points=256)


@pytest.fixture(scope="module")
def renderer():
    return Renderer(96, 96)


@pytest.fixture(scope="module")
def featurizer():
    return RandomProjectionFeaturizer(input_size=48, dim=16)


def coloured_box(extents=(0.5, 0.8, 0.3), seed=0) -> Mesh:
    b = trimesh.creation.box(extents).subdivide().subdivide()
    colours = np.random.default_rng(seed).integers(0, 256, (len(b.vertices), 3), dtype=np.uint8)
    return Mesh(b.vertices, b.faces, vertex_colors=colours, name="cbox")


@pytest.fixture(scope="module")
def pool(featurizer, renderer):
    return build_pool(coloured_box(), featurizer, CFG, renderer=renderer)


def assert_pools_equal(a: RenderPool, b: RenderPool):
    assert a.key == b.key
    for name in ("select_desc", "n_select", "match_xyz_cad", "match_desc", "n_match", "T_cam_from_cad"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_build_pool_points_descriptors_and_poses(pool, featurizer, renderer):
    mesh = coloured_box()
    assert pool.n_views == 6 and pool.dim == 16
    assert pool.select_desc.shape == (6, 64, 16) and pool.match_desc.shape == (6, 256, 16)
    assert pool.select_desc.dtype == np.float32 and pool.match_xyz_cad.dtype == np.float32
    np.testing.assert_array_equal(pool.n_select, 64)
    np.testing.assert_array_equal(pool.n_match, 256)
    assert pool.key == PoolKey(featurizer.weights_hash, 48, CFG.config_hash(), mesh_hash(mesh), POOL_FORMAT_VERSION)
    half = np.array([0.25, 0.4, 0.15])
    views = view_cameras(mesh, CFG.views)
    for v, view in enumerate(views):
        sel, xyz, desc = pool.view(v)
        np.testing.assert_allclose(pool.T_cam_from_cad[v], view.T_cam_from_cad.matrix())
        # matching points lie on the box surface and on the side facing the camera
        assert np.abs(np.abs(xyz) - half).min(axis=1).max() < 1e-4
        X_cam = view.T_cam_from_cad.apply(xyz)
        assert np.all(X_cam[:, 2] > 0)
        np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1, atol=2e-3)
        # descriptors are the featuriser's at the points' pixels in this view's render
        bg = tuple(int(c) for c in np.random.default_rng(CFG.background_seed).integers(0, 256, (6, 3), dtype=np.uint8)[v])
        out = renderer.render(view.camera, [(mesh, view.T_cam_from_cad)], background=bg)
        uv = X_cam[:, :2] / X_cam[:, 2:] * [view.camera.fx, view.camera.fy] + [view.camera.cx, view.camera.cy]
        want = featurizer.featurize_points(out.rgb, np.rint(uv), crop_mask=out.instance == 1,
                                           crop_margin=CFG.crop_margin)
        np.testing.assert_allclose(desc, want, atol=2e-3)
        # selection points are the first FPS points of the same run: their descriptors lead the match ones
        np.testing.assert_array_equal(sel, desc[:64])
        # FPS spread: the 256 points cover the visible surface far better than 256 neighbours would
        vis = out.points_cad[out.mask]
        d = np.min(np.linalg.norm(vis[::7, None] - xyz[None], axis=2), axis=1)
        assert d.max() < 0.15


def test_fps_prefix_property_the_pool_relies_on():
    pts = np.random.default_rng(0).normal(size=(3000, 3))
    np.testing.assert_array_equal(fps(pts, 64, seed=3), fps(pts, 256, seed=3)[:64])


def test_views_seeing_few_points_are_padded_with_counts(featurizer):
    cfg = PoolConfig(views=ViewsConfig(size=16), n_select_points=64, n_match_points=512)
    p = build_pool(coloured_box(), featurizer, cfg, Renderer(16, 16))
    assert np.all(p.n_match < 512) and np.all(p.n_match > 10)
    np.testing.assert_array_equal(p.n_select, np.minimum(64, p.n_match))
    for v in range(p.n_views):
        sel, xyz, desc = p.view(v)
        assert len(xyz) == len(desc) == p.n_match[v] and len(sel) == p.n_select[v]
        assert np.isfinite(xyz).all() and np.isnan(p.match_xyz_cad[v, p.n_match[v]:]).all()
        assert np.all(p.match_desc[v, p.n_match[v]:] == 0)
    with pytest.raises(InputError, match="view 6"):
        p.view(6)


def test_round_trip_is_exact(pool, tmp_path):
    path = save_pool(pool, tmp_path / "p.npz")
    assert_pools_equal(load_pool(path, expected=pool.key), pool)
    assert_pools_equal(load_pool(path), pool)
    assert [f.name for f in tmp_path.iterdir()] == ["p.npz"]


def test_stale_keys_are_refused_naming_the_difference(pool, tmp_path):
    path = save_pool(pool, tmp_path / "p.npz")
    k = pool.key
    other_model = RandomProjectionFeaturizer(input_size=48, dim=16, seed=1)
    cases = {
        "model weights": PoolKey(other_model.weights_hash, k.input_size, k.views_hash, k.mesh_hash),
        "input size": PoolKey(k.weights_hash, 64, k.views_hash, k.mesh_hash),
        "views": PoolKey(k.weights_hash, k.input_size, CFG.replace(views=ViewsConfig(size=96, fov_y_deg=50.0))
                         .config_hash(), k.mesh_hash),
        "mesh": PoolKey(k.weights_hash, k.input_size, k.views_hash, mesh_hash(coloured_box(seed=1))),
        "version": PoolKey(k.weights_hash, k.input_size, k.views_hash, k.mesh_hash, POOL_FORMAT_VERSION + 1),
    }
    for what, expected in cases.items():
        with pytest.raises(StaleCacheError, match=what):
            load_pool(path, expected=expected)
    assert CFG.replace(n_match_points=128).config_hash() != k.views_hash


def test_interrupted_write_leaves_no_loadable_partial_file(pool, tmp_path, monkeypatch):
    import sufleca.pool as pool_mod

    target = tmp_path / "p.npz"
    real_savez = np.savez

    def savez_then_crash(f, **arrays):
        real_savez(f, **arrays)
        f.truncate(f.tell() // 2)
        raise KeyboardInterrupt  # e.g. Ctrl-C in the middle of writing

    monkeypatch.setattr(pool_mod.np, "savez", savez_then_crash)
    with pytest.raises(KeyboardInterrupt):
        save_pool(pool, target)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(pool_mod.np, "savez", real_savez)
    save_pool(pool, target)
    good = target.read_bytes()
    monkeypatch.setattr(pool_mod.np, "savez", savez_then_crash)
    with pytest.raises(KeyboardInterrupt):
        save_pool(pool, target)
    assert target.read_bytes() == good and list(tmp_path.iterdir()) == [target]  # old file intact
    # files cut short or garbled by other means are refused with one line
    for n in (10, len(good) // 2, len(good) - 5):
        bad = tmp_path / f"cut{n}.npz"
        bad.write_bytes(good[:n])
        with pytest.raises(InputError, match="corrupt or truncated") as info:
            load_pool(bad)
        assert "\n" not in str(info.value)
    monkeypatch.setattr(pool_mod.np, "savez", real_savez)
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(InputError, match="not a pool file"):
        load_pool(tmp_path / "other.npz")
    with pytest.raises(InputError, match="not found"):
        load_pool(tmp_path / "missing.npz")


def test_pool_cache_builds_once_and_keys_files(featurizer, renderer, tmp_path):
    mesh = coloured_box()
    cache = PoolCache(tmp_path, featurizer, CFG, renderer=renderer)
    a = cache.get(mesh)
    assert cache.n_built == 1 and cache.get(mesh) is a
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and files[0].name.startswith(mesh_hash(mesh))
    fresh = PoolCache(tmp_path, featurizer, CFG, renderer=renderer)  # a new process: reads the file
    assert_pools_equal(fresh.get(mesh), a)
    assert fresh.n_built == 0
    other = PoolCache(tmp_path, RandomProjectionFeaturizer(input_size=48, dim=16, seed=2), CFG, renderer=renderer)
    other.get(mesh)
    assert other.n_built == 1 and len(list(tmp_path.glob("*.npz"))) == 2
    # a corrupt cache file is rebuilt, with a warning
    files[0].write_bytes(b"garbage")
    again = PoolCache(tmp_path, featurizer, CFG, renderer=renderer)
    with pytest.warns(UserWarning, match="corrupt"):
        assert_pools_equal(again.get(mesh), a)
    assert again.n_built == 1
    # a file whose key disagrees with its name is refused, never reused
    save_pool(other.get(mesh), files[0])
    with pytest.raises(StaleCacheError, match="model weights"):
        PoolCache(tmp_path, featurizer, CFG, renderer=renderer).get(mesh)


def test_default_cache_dir_reads_environment_at_call_time(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "sufleca" / "pools"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "sufleca" / "pools"
    assert os.fspath(default_cache_dir()).endswith(os.path.join(".cache", "sufleca", "pools"))


def _cli_meshes(tmp_path):
    from sufleca.render.mesh import save_mesh

    paths = []
    for i, ext in enumerate((".ply", ".glb")):
        p = tmp_path / f"cad{i}{ext}"
        save_mesh(coloured_box(extents=(0.4 + 0.2 * i, 0.5, 0.3), seed=i), p)
        paths.append(p)
    return paths


def _check_cli_output(out, paths, capsys_text):
    import json

    index = json.loads((out / "index.json").read_text())
    assert set(index["pools"]) == {str(p.resolve()) for p in paths}
    feat = RandomProjectionFeaturizer()
    for p in paths:
        entry = index["pools"][str(p.resolve())]
        pool = load_pool(out / entry["pool"], expected=PoolKey.from_dict(entry["key"]))
        assert pool.key.weights_hash == feat.weights_hash and pool.n_views == 6
        assert entry["n_match"] == pool.n_match.tolist()
        assert p.name in capsys_text


def test_cli_pool_build_writes_pools_and_index(tmp_path, capsys):
    from sufleca.cli import main
    from sufleca.render.mesh import load_mesh

    paths = _cli_meshes(tmp_path)
    out = tmp_path / "pools"
    assert main(["pool", "build", *map(str, paths), "--out", str(out), "--model", "random"]) == 0
    _check_cli_output(out, paths, capsys.readouterr().out)
    # the output folder works as a PoolCache: nothing is rebuilt
    cache = PoolCache(out, RandomProjectionFeaturizer())
    cache.get(load_mesh(paths[0]))
    assert cache.n_built == 0
    # invalid input: exit 2 with one line, no traceback
    assert main(["pool", "build", str(tmp_path / "missing.obj"), "--out", str(out), "--model", "random"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.obj" in err[0] and "not found" in err[0]
    (tmp_path / "broken.glb").write_bytes(b"junk" * 20)
    assert main(["pool", "build", str(tmp_path / "broken.glb"), "--out", str(out), "--model", "random"]) == 2
    assert "broken.glb" in capsys.readouterr().err


def test_build_pools_api_reports_entries_and_errors_in_mesh_order(tmp_path):
    """``pool.build_pools``: the work of ``sufleca pool build`` as a function (the CLI only prints)."""
    import json

    from sufleca.pool import PoolKey, build_pools, load_pool

    paths = _cli_meshes(tmp_path)
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"junk" * 20)
    res = build_pools([broken, *paths], tmp_path / "pools", model="random", progress=False)
    assert list(res.entries) == [str(p.resolve()) for p in paths] and list(res.errors) == [str(broken.resolve())]
    assert "\n" not in res.errors[str(broken.resolve())]
    index = json.loads(res.index_path.read_text())["pools"]
    assert set(index) == set(res.entries)
    for m, e in res.entries.items():
        load_pool(res.out / e["pool"], expected=PoolKey.from_dict(e["key"]))
        assert index[m]["pool"] == e["pool"]


@pytest.mark.slow
def test_cli_pool_build_with_worker_processes(tmp_path, capsys):
    from sufleca.cli import main

    paths = _cli_meshes(tmp_path)
    out = tmp_path / "pools"
    assert main(["pool", "build", *map(str, paths), "--out", str(out), "--model", "random", "--workers", "2"]) == 0
    _check_cli_output(out, paths, capsys.readouterr().out)


def test_surface_is_every_views_valid_points_once(pool):
    surface = pool.surface_cad
    expected = np.concatenate([pool.view(v)[1] for v in range(pool.n_views)])
    expected = expected[np.isfinite(expected).all(axis=1)]
    assert surface.shape == expected.shape and len(surface) > 0 and np.array_equal(surface, expected)
    assert pool.surface_cad is surface  # cached: the pipeline asks for it once per alignment


def test_match_points_are_the_views_fps_subset_computed_once(pool):
    """At most n of a view's matching points: its FPS subset (the seed's start) when it has more,
    all of them otherwise; the same read-only arrays on the next call."""
    v = int(np.argmax(pool.n_match))
    _, xyz, desc = pool.view(v)
    n = len(xyz) // 2
    sub_xyz, sub_desc = pool.match_points(v, n, seed=5)
    keep = fps(xyz, n, seed=5)
    assert len(keep) == n and np.array_equal(sub_xyz, xyz[keep]) and np.array_equal(sub_desc, desc[keep])
    again = pool.match_points(v, n, seed=5)
    assert again[0] is sub_xyz and again[1] is sub_desc
    assert not sub_xyz.flags.writeable and not sub_desc.flags.writeable
    assert not np.array_equal(pool.match_points(v, n, seed=6)[0], sub_xyz)  # another seed, another start
    all_xyz, all_desc = pool.match_points(v, len(xyz) + 1, seed=5)
    assert np.array_equal(all_xyz, xyz) and np.array_equal(all_desc, desc)
    assert xyz.flags.writeable  # the pool's own arrays are untouched


@pytest.mark.parametrize("factor", [1000.0, 0.004])
def test_pool_of_a_cad_in_other_units_is_not_empty(featurizer, renderer, factor):
    """near/far widen with the object: a CAD in millimetres (or a tiny one) still renders every view."""
    pool = build_pool(coloured_box().scaled(factor), featurizer, CFG, renderer=renderer)
    reference = build_pool(coloured_box(), featurizer, CFG, renderer=renderer)
    assert (pool.n_match > 0).all()
    if factor > 1:  # at this size the views' radius offset is negligible: every view as full as before
        np.testing.assert_array_equal(pool.n_match, reference.n_match)


def test_rgbn_model_pools_are_keyed_apart_and_read_the_render_depth(tmp_path):
    import torch

    from sufleca.models.feature_model import FeatureModel, FeatureModelConfig

    torch.manual_seed(0)
    cfg = FeatureModelConfig(input_size=64, dim=8, n_bins=6, hidden=16, noc_hidden=8,
                             cnn_channels=(8, 8, 16, 16), cnn_blocks=(1, 1, 1, 1), inputs="rgbn")
    model = FeatureModel(cfg).eval()
    renderer = Renderer(96, 96)
    try:
        mesh = coloured_box()
        built = build_pool(mesh, model, CFG, renderer=renderer)
        assert built.key.inputs == "rgbn"
        assert (built.n_select > 0).all()
        # an rgb key that is otherwise identical names the inputs as the difference, and a
        # different file name: an rgb pool never serves an rgbn model
        as_rgb = PoolKey(built.key.weights_hash, built.key.input_size, built.key.views_hash, built.key.mesh_hash)
        assert as_rgb.file_stem() != built.key.file_stem()
        path = save_pool(built, tmp_path / "p.npz")
        with pytest.raises(StaleCacheError, match="model inputs rgbn != rgb"):
            load_pool(path, expected=as_rgb)
        assert_pools_equal(load_pool(path, expected=built.key), built)
        # the descriptors depend on the rendered depth: the same views with flattened depth differ
        import sufleca.pool as pool_mod

        real_render = renderer.render

        def flat_depth(*a, **kw):
            out = real_render(*a, **kw)
            return dataclasses.replace(out, depth=np.where(out.depth > 0, np.float32(2.0), np.float32(0.0)))

        renderer.render = flat_depth
        try:
            flat = pool_mod.build_pool(mesh, model, CFG, renderer=renderer)
        finally:
            renderer.render = real_render
        assert np.abs(flat.select_desc - built.select_desc).max() > 1e-3
    finally:
        renderer.release()


def test_a_killed_save_leaves_a_temporary_the_next_cache_removes(tmp_path):
    """Pool files are written as .<name>.<random>.<pid>.tmp then renamed; a cache opened on the folder
    removes those of dead processes once they are an hour old (the folder may be shared by machines)."""
    import os
    import subprocess
    import sys
    import time

    from sufleca.io import atomic_write
    from sufleca.models.random_features import RandomProjectionFeaturizer
    from sufleca.pool import PoolCache

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True).stdout.strip()
    with atomic_write(tmp_path / "x.npz") as fh:  # the temporary's name carries this process's id
        names = [p.name for p in tmp_path.iterdir()]
        fh.write(b"x")
    assert len(names) == 1 and names[0].startswith(".x.npz.") and names[0].endswith(f".{os.getpid()}.tmp")
    old, young = tmp_path / f".a.npz.k2j4.{dead}.tmp", tmp_path / f".b.npz.k2j4.{dead}.tmp"
    for p in (old, young):
        p.write_bytes(b"half a pool")
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    PoolCache(tmp_path, RandomProjectionFeaturizer())
    assert not old.exists() and young.exists() and (tmp_path / "x.npz").exists()
