"""``sufleca data make`` end to end: determinism, degradations, inexact CAD, real assets."""

from pathlib import Path

import numpy as np
import pytest

from sufleca.cli import main
from sufleca.data.dataset import FrameDataset

ASSETS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "polyhaven-furniture"


def _make(out, *extra):
    return main(["data", "make", "--split", "train", "--n", "2", "--out", str(out), "--no-progress",
                 "--views-per-scene", "2", *extra])


@pytest.mark.slow
def test_same_seed_same_bytes_different_seed_different_scene(tmp_path):
    assert _make(tmp_path / "a", "--seed", "3", "--degrade", "full", "--inexact-cad", "0.5") == 0
    assert _make(tmp_path / "b", "--seed", "3", "--degrade", "full", "--inexact-cad", "0.5", "--workers", "2") == 0
    assert _make(tmp_path / "c", "--seed", "4", "--degrade", "full", "--inexact-cad", "0.5") == 0
    a, b, c = (FrameDataset(tmp_path / x) for x in "abc")
    assert a.frame_ids == b.frame_ids == c.frame_ids and len(a) == 2
    for fid in a.frame_ids:
        for name in ("frame.npz", "meta.json", "rgb.png"):
            pa, pb = (tmp_path / x / "frames" / fid / name for x in "ab")
            assert pa.read_bytes() == pb.read_bytes(), (fid, name)
        pc = tmp_path / "c" / "frames" / fid / "meta.json"
        assert pc.read_bytes() != (tmp_path / "a" / "frames" / fid / "meta.json").read_bytes()
    fa, fc = a[0], c[0]
    assert [o.mesh_id for o in fa.objects] != [o.mesh_id for o in fc.objects]
    # the degraded inputs differ from the GT, the GT is consistent
    assert not np.array_equal(fa.depth, fa.depth_gt) and not np.array_equal(fa.masks, fa.instance_gt)
    assert a.info["degrade"] == "full" and a.info["counts"]["frames"] == 2
    # inexact CAD: the aligner's CAD is another instance of the category, and it exists on disk
    inexact = [o for f in a for o in f.objects if o.inexact_cad]
    assert inexact and all(o.mesh_file.split("/")[1].split("-")[0] == o.category for o in inexact)
    for f in a:
        for o in f.objects:
            assert (a.root / o.mesh_file).is_file() and (a.root / o.gt_mesh_file).is_file()
            a.load_mesh(o.mesh_file)


@pytest.mark.slow
def test_real_assets_split(tmp_path):
    if not ASSETS.is_dir():
        pytest.skip(f"reference data not found: {ASSETS}")
    assert main(["data", "make", "--split", "real-assets", "--n", "1", "--out", str(tmp_path / "r"),
                 "--assets", str(ASSETS), "--no-progress", "--views-per-scene", "1"]) == 0
    ds = FrameDataset(tmp_path / "r")
    ids = [o.mesh_id for o in ds[0].objects]
    assert any(i.startswith("real-") for i in ids)
    real = [o for o in ds[0].objects if o.mesh_id.startswith("real-")]
    for o in real:
        assert o.gt_mesh_file.endswith(".glb") and ds.load_mesh(o.gt_mesh_file).has_texture
    assert ds.info["shape_seed_range"] == [900000, 1000000]


def test_real_assets_without_a_folder_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("SUFLECA_ASSETS", raising=False)
    rc = main(["data", "make", "--split", "real-assets", "--n", "1", "--out", str(tmp_path / "r"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "--assets" in err and "SUFLECA_ASSETS" in err and "wooden_table_02_1k.gltf" in err
    assert "\n" not in err and "shared" not in err and not (tmp_path / "r").exists()
    monkeypatch.setenv("SUFLECA_ASSETS", str(tmp_path / "absent"))  # the variable is read when --assets is absent
    rc = main(["data", "make", "--split", "real-assets", "--n", "1", "--out", str(tmp_path / "r"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "absent" in err and "not found" in err


def test_missing_assets_folder_is_a_one_line_error(tmp_path, capsys):
    rc = main(["data", "make", "--split", "real-assets", "--n", "1", "--out", str(tmp_path / "r"),
               "--assets", str(tmp_path / "absent"), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "not found" in err and "\n" not in err
