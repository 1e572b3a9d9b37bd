import math

import numpy as np
import pytest
import trimesh

from sufleca.errors import ConfigError, InputError
from sufleca.geometry.camera import project
from sufleca.render.mesh import Mesh
from sufleca.retrieval.templates import (
    TemplateConfig,
    object_crop,
    render_templates,
    template_directions,
    template_poses,
)


def box_mesh(extents=(0.6, 1.0, 0.4), up_axis="+y"):
    b = trimesh.creation.box(extents)
    return Mesh(b.vertices + np.array([0.3, 0.5, -0.2]), b.faces, up_axis=up_axis, name="box")


def test_default_directions_spread_over_the_cap():
    cfg = TemplateConfig()
    d, ring = template_directions(cfg)
    assert d.shape == (48, 3) and cfg.n_views == 48
    assert np.bincount(ring).tolist() == [32, 16]
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1, atol=1e-12)
    polar = np.degrees(np.arccos(d[:, 2]))
    assert polar.min() > 20 and polar.max() < 100
    assert (polar < 90).mean() > 0.8  # biased to views from above
    cos = d @ d.T - 2 * np.eye(48)
    assert cos.max() < math.cos(math.radians(3.0))  # all 48 directions are distinct
    # each ring alone is evenly spread: its nearest-neighbour angles vary little
    for r in (0, 1):
        x = d[ring == r]
        c = x @ x.T - 2 * np.eye(len(x))
        nn = np.degrees(np.arccos(c.max(1)))
        assert nn.max() < 2.0 * nn.min()


def test_config_validation():
    with pytest.raises(ConfigError):
        TemplateConfig(views_per_ring=(10, 10), distance_factors=(1.0,))
    with pytest.raises(ConfigError, match="outside the bounding sphere"):
        TemplateConfig(distance_factors=(1.0, 0.3))
    with pytest.raises(ConfigError):
        TemplateConfig(polar_min_deg=90, polar_max_deg=80)
    cfg = TemplateConfig.from_dict({"views_per_ring": [8], "distance_factors": [1.2]})
    assert cfg.n_views == 8


@pytest.mark.parametrize("up_axis", ["+y", "+z"])
def test_template_poses_look_at_the_centre_from_the_configured_distance(up_axis):
    mesh = box_mesh(up_axis=up_axis)
    cfg = TemplateConfig()
    camera, poses, near, far = template_poses(mesh, cfg, 80)
    rho = np.linalg.norm(mesh.extents) / 2
    fit = rho / math.sin(math.radians(cfg.fov_deg / 2))
    _, ring = template_directions(cfg)
    corners = np.array([[x, y, z] for x in mesh.bounds[:, 0] for y in mesh.bounds[:, 1] for z in mesh.bounds[:, 2]])
    for T, r in zip(poses, ring):
        X = T.apply(mesh.center[None])[0]
        np.testing.assert_allclose(X[:2], 0, atol=1e-9)
        assert abs(X[2] - cfg.distance_factors[r] * fit) < 1e-9
        Xc = T.apply(corners)
        assert (Xc[:, 2] > near).all() and (Xc[:, 2] < far).all()
        uv, _ = project(Xc, camera)
        inside = (uv >= -0.5).all(1) & (uv <= 79.5).all(1)
        if r == 0:
            assert inside.all()  # whole-object ring: the box is in the frame
        # the up axis points up in the image (v decreases along +up)
        top = T.apply((mesh.center + 0.1 * mesh.up)[None])
        assert project(top, camera)[0][0, 1] < camera.cy
    assert camera.width == camera.height == 80


def test_object_crop_known_answer():
    img = np.zeros((40, 60, 3), np.uint8)
    img[..., 0] = np.arange(60)[None, :]
    mask = np.zeros((40, 60), bool)
    mask[5:15, 20:30] = True
    crop, cmask = object_crop(img, mask, 10, margin=0.0, background=(7, 8, 9))
    assert cmask.shape == (10, 10) and cmask.all()
    np.testing.assert_array_equal(crop[..., 0], np.tile(np.arange(20, 30), (10, 1)))
    mask[6, 21] = False  # a hole is painted with the background
    crop, cmask = object_crop(img, mask, 10, margin=0.0, background=(7, 8, 9))
    assert crop[1, 1].tolist() == [7, 8, 9] and not cmask[1, 1]
    # margin 0.5 doubles the side (10 -> 20), resized to 20: everything off the mask is background
    crop, cmask = object_crop(img, mask, 20, margin=0.5, background=(7, 8, 9))
    assert cmask.shape == (20, 20) and cmask.sum() == 99
    assert (crop[~cmask] == [7, 8, 9]).all()
    np.testing.assert_array_equal(crop[5:15, 5:15][cmask[5:15, 5:15], 0], img[5:15, 20:30][mask[5:15, 20:30], 0])
    # a box past the image border is padded (and painted) too
    mask[:] = False
    mask[0:10, 50:60] = True
    crop, cmask = object_crop(img, mask, 20, margin=0.5, background=(7, 8, 9))
    assert cmask.sum() == 100 and (crop[~cmask] == [7, 8, 9]).all()
    with pytest.raises(InputError, match="empty"):
        object_crop(img, np.zeros((40, 60), bool), 8, margin=0.1, background=(0, 0, 0))
    with pytest.raises(InputError, match="does not match"):
        object_crop(img, np.ones((40, 59), bool), 8, margin=0.1, background=(0, 0, 0))


def test_render_templates_are_grey_object_centred_crops(renderer_for):
    cfg = TemplateConfig()
    size = 48
    renderer = renderer_for(round(cfg.render_scale * size))
    mesh = Mesh(box_mesh().vertices, box_mesh().faces, vertex_colors=np.tile([[200, 10, 10]], (8, 1)))
    ts = render_templates(mesh, renderer, cfg, size)
    assert ts.crops.shape == (48, size, size, 3) and ts.views.tolist() == list(range(48))
    for crop, m in zip(ts.crops, ts.masks):
        assert (crop[..., 0] == crop[..., 1]).all() and (crop[..., 1] == crop[..., 2]).all()  # flat grey
        assert crop[0, 0].tolist() == list(cfg.background)
        assert m.any() and m[m.shape[0] // 2, m.shape[1] // 2]
    # whole-object views leave a margin around the object; zoomed views fill the crop more
    fill = np.array([m.mean() for m in ts.masks])
    assert fill[:32].mean() < fill[32:].mean()
    with pytest.raises(InputError, match="renderer"):
        render_templates(mesh, renderer_for(32), cfg, size)
