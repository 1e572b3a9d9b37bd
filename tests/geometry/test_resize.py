import numpy as np
import pytest

from sufleca.config import AlignerConfig
from sufleca.errors import ConfigError
from sufleca.geometry.camera import lift_depth, project
from sufleca.geometry.resize import resize_frame, size_within_budget
from sufleca.types import Camera


@pytest.mark.parametrize("size", [(640, 480), (1296, 968), (1920, 1440)])
def test_common_frames_are_within_the_default_budget(size):
    assert size_within_budget(*size, AlignerConfig().max_pixels) == size


def test_budget_size():
    assert size_within_budget(8000, 6000, 3_000_000) == (2000, 1500)
    assert size_within_budget(8000, 6000, 0) == size_within_budget(8000, 6000, None) == (8000, 6000)
    rng = np.random.default_rng(0)
    for W, H, budget in zip(rng.integers(1, 9000, 50), rng.integers(1, 9000, 50), rng.integers(1, 10**7, 50)):
        w, h = size_within_budget(int(W), int(H), int(budget))
        if W * H <= budget:
            assert (w, h) == (W, H)
        else:  # within the budget, each side within a pixel of the largest that keeps the aspect ratio
            assert 1 <= w < W and 1 <= h < H and (w * h <= budget or min(w, h) == 1)
            assert (w + 1) * (h + 1) > budget


def test_max_pixels_is_validated():
    assert AlignerConfig.from_dict({"max_pixels": None}).max_pixels is None
    for bad in (-1, 2.5, "3e6"):
        with pytest.raises(ConfigError, match="max_pixels"):
            AlignerConfig.from_dict({"max_pixels": bad})


def _frame(W=40, H=30):
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = np.where(np.arange(W)[None, :] < W // 2 + 1, 1.0, 3.0).astype(np.float32) * np.ones((H, 1), np.float32)
    depth[::5, ::3] = 0.0
    mask = np.zeros((H, W), bool)
    mask[5:20, 8:31] = True
    return image, depth, mask, Camera(50.0, 55.0, 19.5, 14.5, W, H)


def test_resize_frame_shapes_and_camera():
    image, depth, mask, cam = _frame()
    small = resize_frame(image, depth, [mask, ~mask], camera=cam, width=20, height=15)
    assert small.image.shape == (15, 20, 3) and small.image.dtype == np.uint8
    assert small.depth.shape == (15, 20) and small.depth.dtype == np.float32
    assert [m.shape for m in small.masks] == [(15, 20)] * 2 and small.masks[0].dtype == bool
    assert small.camera == cam.resized(20, 15)
    # pixel centres at integer coordinates: cx' = (cx + 0.5) f - 0.5
    assert small.camera.fx == 25.0 and small.camera.cx == (19.5 + 0.5) * 0.5 - 0.5 == 9.5


def test_image_is_area_averaged_depth_never_invented():
    image, depth, mask, cam = _frame()
    small = resize_frame(image, depth, [mask], camera=cam, width=20, height=15)
    blocks = image.astype(float).reshape(15, 2, 20, 2, 3).mean(axis=(1, 3))
    assert np.abs(small.image - blocks).max() <= 1.0
    assert set(np.unique(small.depth)) <= set(np.unique(depth))  # 0, 1 or 3 m: no 2 m at the edge
    # depth and mask come from the same input pixel
    rows, cols = np.arange(15) * 2 + 1, np.arange(20) * 2 + 1
    np.testing.assert_array_equal(small.depth, depth[np.ix_(rows, cols)])
    np.testing.assert_array_equal(small.masks[0], mask[np.ix_(rows, cols)])


def test_points_lift_to_the_same_place_at_both_resolutions():
    """Constant depth: a point lifted at the reduced resolution projects onto its pixel in the
    original frame, by the pixel-centre convention; no pose conversion is needed."""
    image, _, mask, cam = _frame(W=64, H=48)
    depth = np.full((48, 64), 2.0, np.float32)
    small = resize_frame(image, depth, [mask], camera=cam, width=25, height=19)
    X, pix = lift_depth(small.depth, small.camera)
    uv, _ = project(X, cam)
    expected = (pix + 0.5) * [64 / 25, 48 / 19] - 0.5
    np.testing.assert_allclose(uv, expected, atol=1e-9)


def test_resize_frame_is_pure():
    image, depth, mask, cam = _frame()
    copies = image.copy(), depth.copy(), mask.copy()
    resize_frame(image, depth, [mask], camera=cam, width=13, height=9)
    for a, b in zip((image, depth, mask), copies):
        np.testing.assert_array_equal(a, b)
