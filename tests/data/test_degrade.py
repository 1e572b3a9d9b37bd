import numpy as np
import pytest

from sufleca.data.degrade import (
    DegradeConfig,
    InexactCadConfig,
    MaskConfig,
    MonoDepthConfig,
    degrade_depth,
    degrade_masks,
    depth_edges,
    occlude_mask,
    pick_inexact_cad,
    smooth_field,
)
from sufleca.errors import ConfigError


def _scene_depth():
    yy, _xx = np.mgrid[0:120, 0:160]
    depth = (3.0 + 0.005 * yy).astype(np.float32)  # a wall
    depth[40:90, 50:110] = 1.5  # a box in front
    return depth


def test_mono_depth_components():
    d = _scene_depth()
    only_scale = MonoDepthConfig(scale_range=(1.2, 1.2), warp_amplitude=0, noise_std=0, flying_probability=0,
                                 hole_rate=0)
    np.testing.assert_allclose(degrade_depth(d, only_scale, 0), 1.2 * d, rtol=1e-6)
    warp = MonoDepthConfig(scale_range=(1, 1), warp_amplitude=0.05, noise_std=0, flying_probability=0, hole_rate=0)
    r = degrade_depth(d, warp, 0) / d
    assert np.abs(r - 1).max() == pytest.approx(0.05, rel=1e-3)
    assert np.abs(np.diff(r, axis=1)).max() < 0.005  # low frequency (white noise would give ~0.1)
    fly = MonoDepthConfig(scale_range=(1, 1), warp_amplitude=0, noise_std=0, flying_probability=1.0, hole_rate=0)
    f = degrade_depth(d, fly, 0)
    edges = depth_edges(d, 0.1)
    changed = np.abs(f - d) > 1e-6
    assert changed.any() and not (changed & ~edges).any()
    assert np.all((f[edges] >= 1.5 - 1e-6) & (f[edges] <= d.max() + 1e-6))  # between near and far side
    holes = MonoDepthConfig(scale_range=(1, 1), warp_amplitude=0, noise_std=0, flying_probability=0, hole_rate=20)
    h = degrade_depth(d, holes, 3)
    assert 0 < (h == 0).mean() < 0.5
    noisy = MonoDepthConfig(scale_range=(1, 1), warp_amplitude=0, noise_std=0.01, flying_probability=0, hole_rate=0)
    rel = degrade_depth(d, noisy, 1) / d - 1
    assert rel.std() == pytest.approx(0.01, rel=0.1)


def test_depth_degradation_is_seeded_and_keeps_invalid_pixels():
    d = _scene_depth()
    d[:5] = 0
    cfg = MonoDepthConfig()
    a, b, c = degrade_depth(d, cfg, 7), degrade_depth(d, cfg, 7), degrade_depth(d, cfg, 8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(a[:5] == 0) and a.dtype == np.float32


def test_smooth_field_range():
    f = smooth_field((48, 64), (4, 3), np.random.default_rng(0))
    assert f.shape == (48, 64) and np.isclose(np.abs(f).max(), 1.0)


def test_occluder_keeps_two_thirds():
    m = np.zeros((100, 100), bool)
    m[20:80, 10:90] = True
    for side in ("left", "right", "top", "bottom"):
        out = occlude_mask(m, 0.67, side)
        assert out.sum() / m.sum() == pytest.approx(0.67, abs=0.02)
        assert not (out & ~m).any()
    assert occlude_mask(m, 0.67, "left")[:, 10:30].sum() == 0


def test_mask_degradation():
    inst = np.zeros((120, 160), np.int32)
    inst[10:60, 10:70] = 1
    inst[50:110, 60:150] = 2
    depth = np.where(inst == 2, 1.0, 3.0).astype(np.float32)
    erode = MaskConfig(erode_probability=1.0, dilate_probability=0.0, radius_px=(3, 3), occluder_probability=0)
    e = degrade_masks(inst, depth, erode, 0)
    for i in (1, 2):
        assert ((e == i) & (inst != i)).sum() == 0 and (e == i).sum() < (inst == i).sum()
    dilate = MaskConfig(erode_probability=0.0, dilate_probability=1.0, radius_px=(3, 3), occluder_probability=0)
    g = degrade_masks(inst, depth, dilate, 0)
    assert (g == 1).sum() > (inst == 1).sum()
    assert np.all(g[inst == 2] == 2)  # the nearer instance wins where dilations overlap
    occ = MaskConfig(erode_probability=0.0, dilate_probability=0.0, occluder_probability=1.0)
    o = degrade_masks(inst, depth, occ, 0)
    for i in (1, 2):
        assert (o == i).sum() / (inst == i).sum() == pytest.approx(0.67, abs=0.03)
    np.testing.assert_array_equal(degrade_masks(inst, depth, MaskConfig(), 5), degrade_masks(inst, depth, MaskConfig(), 5))


def test_inexact_cad_pick_and_presets():
    rng = np.random.default_rng(0)
    picks = [pick_inexact_cad(rng, 5, (0, 10), InexactCadConfig(0.5)) for _ in range(400)]
    got = [p for p in picks if p is not None]
    assert 150 < len(got) < 250 and 5 not in got and set(got) <= set(range(10))
    assert all(pick_inexact_cad(rng, 5, (0, 10), InexactCadConfig(0.0)) is None for _ in range(20))
    assert DegradeConfig.preset("none").depth_enabled is False
    mono = DegradeConfig.preset("mono")
    assert mono.depth_enabled and not mono.masks_enabled
    full = DegradeConfig.preset("full", inexact_cad=0.2)
    assert full.depth_enabled and full.masks_enabled and full.inexact_cad.probability == 0.2
    with pytest.raises(ConfigError):
        DegradeConfig.preset("heavy")
    with pytest.raises(ConfigError):
        MonoDepthConfig(scale_range=(1.2, 0.9))
    with pytest.raises(ConfigError):
        MaskConfig(erode_probability=0.8, dilate_probability=0.5)
    assert DegradeConfig.from_dict(full.to_dict()) == full
