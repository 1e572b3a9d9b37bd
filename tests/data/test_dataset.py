import json

import numpy as np
import pytest

from sufleca.data.dataset import Frame, FrameDataset, ObjectAnnotation, read_frame, write_frame, write_info
from sufleca.errors import InputError
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.types import Camera, Transform9D


def _frame(seed: int = 0, frame_id: str = "000000") -> Frame:
    rng = np.random.default_rng(seed)
    cam = Camera(577.9, 577.9, 15.5, 11.5, 32, 24)
    inst = np.zeros((24, 32), np.int32)
    inst[4:12, 5:20] = 1
    inst[14:22, 10:30] = 2
    noc = np.full((24, 32, 3), np.nan, np.float32)
    noc[inst > 0] = rng.uniform(0, 1, (int((inst > 0).sum()), 3)).astype(np.float32)
    T = Transform9D(rotation_about_axis([0, 1, 0], 0.3), np.array([0.1, 0.2, 2.5]), np.array([0.9, 1.1, 1.0]))
    objs = [ObjectAnnotation(1, "chair", "__SYM_NONE", T, "meshes/chair-1.ply", "meshes/chair-1.ply", "chair-1", 0.8),
            ObjectAnnotation(2, "table", "__SYM_ROTATE_UP_2", T, "meshes/table-3.ply", "meshes/table-2.ply",
                             "table-2", 1.0)]
    depth = rng.uniform(0.5, 4, (24, 32)).astype(np.float32)
    return Frame(frame_id=frame_id, rgb=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), depth=depth * 1.05,
                 depth_gt=depth, masks=inst.copy(), instance_gt=inst, noc=noc, camera=cam, objects=objs,
                 T_world_from_cam=Transform9D.rigid(np.eye(3), [0, 1.5, 0]), scene_id="s0")


def test_round_trip(tmp_path):
    f = _frame()
    write_frame(tmp_path, f)
    write_info(tmp_path, {"split": "train", "seed": 0, "frame_ids": [f.frame_id]})
    ds = FrameDataset(tmp_path)
    assert len(ds) == 1 and ds.frame_ids == ("000000",) and ds.info["split"] == "train"
    g = ds[0]
    np.testing.assert_array_equal(g.rgb, f.rgb)
    np.testing.assert_allclose(g.depth, f.depth, atol=0.0005 + 1e-6)  # millimetres on disk
    np.testing.assert_allclose(g.depth_gt, f.depth_gt, atol=0.0005 + 1e-6)
    assert not np.allclose(g.depth, g.depth_gt)
    np.testing.assert_array_equal(g.instance_gt, f.instance_gt)
    assert g.masks.dtype == np.int32 and g.noc.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(g.noc), np.isnan(f.noc))
    np.testing.assert_array_equal(g.noc[~np.isnan(f.noc)], f.noc[~np.isnan(f.noc)].astype(np.float16))
    assert [o.to_dict() for o in g.objects] == [o.to_dict() for o in f.objects]
    assert g.objects[1].inexact_cad and not g.objects[0].inexact_cad
    assert g.camera == f.camera
    obs = g.observation(2)
    assert obs.mask.sum() == (f.instance_gt == 2).sum()
    with pytest.raises(InputError):
        g.observation(7)


def test_encodings_are_exact_and_small():
    from sufleca.data.dataset import decode_depth, decode_noc, encode_depth, encode_noc

    yy, xx = np.mgrid[0:48, 0:64]
    depth = (1.0 + 0.01 * xx + 0.02 * yy).astype(np.float32)
    depth[5:9, 10:20] = 0
    back = decode_depth(encode_depth(depth))
    np.testing.assert_allclose(back, depth, atol=0.0005 + 1e-6)
    assert np.all(back[5:9, 10:20] == 0) and np.all(back[depth > 0] > 0)
    noc = np.stack([xx / 64, yy / 48, 0.5 + 0 * xx], -1).astype(np.float32)
    noc[:10] = np.nan
    out = decode_noc(encode_noc(noc))
    np.testing.assert_array_equal(np.isnan(out), np.isnan(noc))
    np.testing.assert_array_equal(out[10:], noc[10:].astype(np.float16).astype(np.float32))
    assert decode_depth(encode_depth(np.array([[70.0, -1.0, np.nan]]))).tolist() == [[0.0, 0.0, 0.0]]


def test_same_frame_same_bytes(tmp_path):
    write_frame(tmp_path / "a", _frame())
    write_frame(tmp_path / "b", _frame())
    for name in ("frame.npz", "meta.json", "rgb.png"):
        assert (tmp_path / "a/frames/000000" / name).read_bytes() == (tmp_path / "b/frames/000000" / name).read_bytes()
    write_frame(tmp_path / "c", _frame(seed=1))
    assert (tmp_path / "a/frames/000000/frame.npz").read_bytes() != (tmp_path / "c/frames/000000/frame.npz").read_bytes()


def test_missing_and_corrupt_files_raise_one_line(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        FrameDataset(tmp_path / "nope")
    with pytest.raises(InputError, match="dataset.json: file not found"):
        FrameDataset(tmp_path)
    write_frame(tmp_path, _frame())
    write_info(tmp_path, {"frame_ids": ["000000"]})
    (tmp_path / "frames/000000/frame.npz").unlink()
    with pytest.raises(InputError) as err:
        FrameDataset(tmp_path)[0]
    assert "frame.npz: file not found" in str(err.value) and "\n" not in str(err.value)
    (tmp_path / "frames/000000/frame.npz").write_bytes(b"garbage")
    with pytest.raises(InputError, match="frame.npz: unreadable"):
        read_frame(tmp_path / "frames/000000")
    meta = json.loads((tmp_path / "frames/000000/meta.json").read_text())
    del meta["camera"]
    (tmp_path / "frames/000000/meta.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="missing field 'camera'"):
        read_frame(tmp_path / "frames/000000")
    with pytest.raises(InputError, match="mesh file not found"):
        FrameDataset(tmp_path).load_mesh("meshes/none.ply")
    with pytest.raises(IndexError):
        FrameDataset(tmp_path)[3]


def test_annotation_rejects_unknown_vocabulary():
    T = Transform9D.identity()
    with pytest.raises(InputError, match="category"):
        ObjectAnnotation(1, "lamp", "__SYM_NONE", T, "m", "m", "m", 1.0)
    with pytest.raises(InputError, match="symmetry"):
        ObjectAnnotation(1, "bin", "__SYM_ROTATE_UP_3", T, "m", "m", "m", 1.0)
