import numpy as np
import pytest

from sufleca.config import LiftConfig
from sufleca.errors import InputError
from sufleca.geometry.camera import lift_pixels
from sufleca.geometry.cleaning import INSUFFICIENT, LiftResult, clean_points, lift_and_clean
from sufleca.types import Camera

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)


def _scene():
    """A smooth cap at ~2 m seen in a disc mask, plus planted outliers (pixel sets returned)."""
    v, u = np.mgrid[0:480, 0:640]
    r2 = (u - 320.0) ** 2 + (v - 240.0) ** 2
    obj = r2 < 90.0 ** 2
    depth = np.zeros((480, 640), np.float32)
    depth[obj] = (2.0 - 0.15 * (1.0 - r2[obj] / 90.0 ** 2)).astype(np.float32)  # a paraboloid cap
    mask = obj.copy()
    rng = np.random.default_rng(0)
    # far outliers inside the object's mask: depth spikes behind it (still <= 5 m)
    ys, xs = np.nonzero(obj)
    pick = rng.choice(len(ys), 40, replace=False)
    far = set(zip(xs[pick].tolist(), ys[pick].tolist()))
    depth[ys[pick], xs[pick]] = rng.uniform(3.5, 4.9, 40)
    # isolated points: stray mask pixels far from the object, at the object's depth
    isolated = {(5, 5), (630, 10), (10, 470), (600, 400), (50, 300)}
    for x, y in isolated:
        mask[y, x] = True
        depth[y, x] = 1.95
    # invalid depth in the mask: beyond max_depth, zero, NaN, negative
    invalid = {(300, 200): 7.0, (310, 210): 0.0, (320, 220): np.nan, (330, 230): -1.0}
    for (x, y), z in invalid.items():
        depth[y, x] = z
    return depth, mask, obj, far, isolated, set(invalid)


def test_removes_planted_outliers_keeps_object():
    depth, mask, obj, far, isolated, invalid = _scene()
    res = lift_and_clean(depth, mask, CAM, LiftConfig())
    assert isinstance(res, LiftResult) and res.status is None
    assert res.n_mask_pixels == int(mask.sum())
    assert res.X_cam.dtype == np.float64 and res.pixels.dtype == np.int64
    kept = set(map(tuple, res.pixels.tolist()))
    assert not (kept & far) and not (kept & isolated) and not (kept & invalid)
    n_obj_valid = int(obj.sum()) - len(far) - len(invalid)
    assert len(kept) >= 0.99 * n_obj_valid
    # points and pixels agree with the pinhole lift
    u, v = res.pixels[:, 0], res.pixels[:, 1]
    np.testing.assert_allclose(res.X_cam, lift_pixels(u, v, depth[v, u].astype(np.float64), CAM))


def test_clean_points_known_answer():
    rng = np.random.default_rng(1)
    # a dense, slightly noisy curved surface patch (what a depth camera sees) of 0.3 m x 0.3 m
    xy = rng.uniform(-0.15, 0.15, (2000, 2))
    z = 2.0 + 0.2 * (xy[:, 0] ** 2 + xy[:, 1] ** 2) + rng.normal(0, 0.002, 2000)
    cluster = np.concatenate([xy, z[:, None]], axis=1)
    lone = np.array([[0.6, 0.6, 2.0]])  # in range of depth, alone in its voxel
    far = np.array([[0.0, 0.0, 4.0]])  # depth outlier
    X = np.concatenate([cluster, lone, far])
    keep = clean_points(X, LiftConfig())
    assert not keep[-1] and not keep[-2]
    assert keep[:2000].mean() > 0.98
    # the voxel rule alone: with iqr_k huge, the far point is isolated instead
    keep = clean_points(X, LiftConfig(iqr_k=1e6))
    assert not keep[-1] and not keep[-2]
    # voxel_min_points=1 keeps everything the IQR keeps
    keep = clean_points(X, LiftConfig(iqr_k=1e6, voxel_min_points=1))
    assert keep.all()
    assert clean_points(np.zeros((0, 3)), LiftConfig()).shape == (0,)
    # a flat, constant-depth patch (zero extent along z) is kept
    flat = np.concatenate([rng.uniform(-0.2, 0.2, (10000, 2)), np.full((10000, 1), 1.5)], axis=1)
    assert clean_points(flat, LiftConfig()).mean() > 0.99


@pytest.mark.parametrize("grid", [8, 32, 64])
def test_voxel_counts_by_table_and_by_occupied_voxels_agree(grid, monkeypatch):
    """Points per voxel come from a table over the grid (up to TABLE_MAX_VOXELS) or, for a finer
    grid, from the occupied voxels only: the same points survive either way."""
    from sufleca.geometry import cleaning

    rng = np.random.default_rng(3)
    X = np.concatenate([rng.normal(0, 0.05, (3000, 3)), rng.uniform(-0.5, 0.5, (300, 3))]) + [0, 0, 2.0]
    cfg = LiftConfig(voxel_grid=grid, iqr_k=1e6, voxel_min_points=3)
    by_table = clean_points(X, cfg)
    monkeypatch.setattr(cleaning, "TABLE_MAX_VOXELS", 0)
    by_voxels = clean_points(X, cfg)
    assert 0.1 < by_table.mean() < 0.99 and np.array_equal(by_table, by_voxels)


def test_insufficient_observation_statuses():
    depth, mask, *_ = _scene()
    empty = lift_and_clean(depth, np.zeros_like(mask), CAM, LiftConfig())
    assert empty.status == INSUFFICIENT and empty.n_mask_pixels == 0
    assert empty.X_cam.shape == (0, 3) and empty.pixels.shape == (0, 2)
    zero = lift_and_clean(np.zeros_like(depth), mask, CAM, LiftConfig())
    assert zero.status == INSUFFICIENT and zero.X_cam.shape == (0, 3)
    small = np.zeros_like(mask)
    small[240:250, 320:360] = True  # 400 pixels < 500, all with valid depth
    no_voxel_rule = LiftConfig(voxel_min_points=1, iqr_k=1e6)
    res = lift_and_clean(depth, small, CAM, no_voxel_rule)
    assert res.status == INSUFFICIENT and len(res.X_cam) == 400
    assert lift_and_clean(depth, small, CAM, no_voxel_rule.replace(min_mask_pixels=100)).status is None
    # enough mask pixels but too few valid depths
    sparse = np.zeros_like(depth)
    sparse[240, 320:330] = 2.0
    assert lift_and_clean(sparse, mask, CAM, LiftConfig()).status == INSUFFICIENT


def test_bad_shapes_raise():
    depth, mask, *_ = _scene()
    with pytest.raises(InputError):
        lift_and_clean(depth[:-1], mask[:-1], CAM, LiftConfig())
    with pytest.raises(InputError):
        lift_and_clean(depth, mask[:, :-1], CAM, LiftConfig())
    with pytest.raises(InputError):
        clean_points(np.zeros((5, 2)), LiftConfig())
    with pytest.raises(InputError):
        clean_points(np.full((5, 3), np.nan), LiftConfig())
