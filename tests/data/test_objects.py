import numpy as np
import pytest

from sufleca.data.noc import points_from_noc
from sufleca.data.objects import ObjectRenderConfig, sample_object_render
from sufleca.errors import ConfigError
from sufleca.geometry.camera import project


@pytest.fixture(scope="module")
def renderer():
    from sufleca.render.renderer import Renderer

    return Renderer(96, 96)


CFG = ObjectRenderConfig(size=96, min_object_pixels=100)


def test_nocs_map_back_onto_their_pixels(renderer):
    rng = np.random.default_rng(3)
    for _ in range(4):
        f = sample_object_render(renderer, rng, "train", cfg=CFG)
        ys, xs = np.nonzero(f.masks == 1)
        assert ys.size >= 100
        noc = f.noc[ys, xs]
        assert np.isfinite(noc).all() and noc.min() >= -1e-4 and noc.max() <= 1 + 1e-4
        # NOC -> CAD frame -> camera -> pixel: the pixel the NOC was read at (to rasterisation accuracy)
        X_cam = f.T_cam_from_cad.apply(points_from_noc(noc, f.mesh))
        uv, z = project(X_cam, f.camera)
        assert (z > 0).all()
        err = np.hypot(uv[:, 0] - xs, uv[:, 1] - ys)
        assert np.median(err) < 0.5 and np.percentile(err, 95) < 1.5
        # everything off the visible object is unannotated
        assert np.isnan(f.noc[f.masks == 0]).all()
        assert f.rgb.shape == (96, 96, 3) and f.rgb.dtype == np.uint8


def test_same_seed_same_render_and_splits_use_their_shape_seeds(renderer):
    a = sample_object_render(renderer, np.random.default_rng(5), "val", cfg=CFG)
    b = sample_object_render(renderer, np.random.default_rng(5), "val", cfg=CFG)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.masks, b.masks)
    assert np.array_equal(np.isnan(a.noc), np.isnan(b.noc))
    seed = int(a.mesh.name.split("-")[1])
    assert 800_000 <= seed < 900_000  # the val split's shape seed range


def test_config_rejects_bad_ranges():
    with pytest.raises(ConfigError, match="distance"):
        ObjectRenderConfig(distance=(0.2, 1.0))
    with pytest.raises(ConfigError, match="polar_deg"):
        ObjectRenderConfig(polar_deg=(100.0, 90.0))
