"""The scene's up direction from depth, and upright poses."""

import numpy as np
import pytest
import trimesh

from sufleca.data.degrade import DegradeConfig, degrade_depth
from sufleca.errors import InputError
from sufleca.geometry.gravity import depth_normals, estimate_up, tilt_deg, upright_pose
from sufleca.geometry.transforms import random_rotation, rotation_about_axis
from sufleca.render.mesh import Mesh
from sufleca.render.renderer import Renderer
from sufleca.render.views import look_at
from sufleca.types import Camera, Transform9D

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)


def _floor_scene(pitch_deg: float, roll_deg: float):
    """A floor (y = 0, world +Y up) and a box on it, seen from 1.5 m high, pitched down and rolled."""
    floor = trimesh.creation.box((20.0, 0.02, 20.0))
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    T_cw = look_at(np.array([0.0, 1.5, 3.0]), np.array([0.0, 1.5 - 3.0 * np.tan(np.deg2rad(pitch_deg)), 0.0]),
                   np.array([0.0, 1.0, 0.0]))
    roll = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.deg2rad(roll_deg))
    T_cw = Transform9D(roll @ T_cw.R, roll @ T_cw.t, T_cw.s)
    objs = [(Mesh(floor.vertices, floor.faces, name="floor"), Transform9D(T_cw.R, T_cw.apply(np.array([[0, -0.01, 0.0]]))[0], np.ones(3))),
            (Mesh(box.vertices, box.faces, name="box"), Transform9D(T_cw.R, T_cw.apply(np.array([[0, 0.4, 0.0]]))[0], np.ones(3)))]
    out = Renderer(CAM.width, CAM.height).render(CAM, objs, near=0.05, far=30.0)
    return out.depth, T_cw.R @ np.array([0.0, 1.0, 0.0])


@pytest.mark.parametrize("pitch,roll", [(20.0, 0.0), (35.0, 12.0)])
def test_up_from_a_floor(pitch, roll):
    depth, up_true = _floor_scene(pitch, roll)
    up = estimate_up(depth, CAM)
    assert up is not None and np.degrees(np.arccos(np.clip(up @ up_true, -1, 1))) < 0.5
    # monocular-like depth (scale, warp, noise, holes): still within a few degrees
    noisy = degrade_depth(depth, DegradeConfig.preset("mono").depth, 0)
    up = estimate_up(noisy, CAM)
    assert up is not None and np.degrees(np.arccos(np.clip(up @ up_true, -1, 1))) < 5.0


def test_subsampled_cells_give_the_full_cells_normals():
    """stride 2 (the default) fits each cell's plane to a quarter of its pixels: on a rendered floor
    the floor's normals are those of every pixel within a hundredth of a degree; a stride that does
    not divide the cell is refused."""
    depth, up_true = _floor_scene(30.0, 8.0)
    full, sub = depth_normals(depth, CAM, stride=1), depth_normals(depth, CAM)
    near = [n[n @ up_true > np.cos(np.deg2rad(1.0))] for n in (full, sub)]
    assert len(near[0]) == len(near[1]) > 100 and abs(len(full) - len(sub)) <= 2
    for n in near:
        assert np.degrees(np.arccos(np.clip(n @ up_true, -1, 1))).max() < 0.01
    with pytest.raises(InputError, match="stride 5"):
        depth_normals(depth, CAM, stride=5)


def test_no_horizontal_plane_gives_none():
    wall = trimesh.creation.box((20.0, 20.0, 0.02))  # a wall facing the camera: nothing horizontal
    out = Renderer(CAM.width, CAM.height).render(
        CAM, [(Mesh(wall.vertices, wall.faces, name="wall"), Transform9D(np.eye(3), np.array([0, 0, 3.0]), np.ones(3)))],
        near=0.05, far=30.0)
    assert estimate_up(out.depth, CAM) is None
    assert estimate_up(np.zeros((480, 640), np.float32), CAM) is None
    n = depth_normals(out.depth, CAM)
    assert len(n) > 100 and np.all(n @ np.array([0, 0, -1.0]) > 0.999)  # facing the camera


def test_upright_pose_puts_up_along_the_scene_up_and_keeps_the_centre():
    rng = np.random.default_rng(1)
    T = Transform9D(random_rotation(rng), rng.normal(size=3), np.array([1.2, 0.9, 1.1]))
    up_cad, up_cam, c = np.array([0.0, 0.0, 1.0]), np.array([0.1, -0.95, 0.2]), np.array([0.1, 0.2, 0.3])
    Tu = upright_pose(T, up_cad, up_cam, c)
    assert tilt_deg(Tu, up_cad, up_cam) < 1e-6 and tilt_deg(T, up_cad, up_cam) > 1.0
    np.testing.assert_allclose(Tu.apply(c[None]), T.apply(c[None]), atol=1e-12)
    np.testing.assert_array_equal(Tu.s, T.s)
    # the least rotation: the yaw about up is kept (the rotation between them is about an axis ⟂ up)
    R_fix = Tu.R @ T.R.T
    axis = np.array([R_fix[2, 1] - R_fix[1, 2], R_fix[0, 2] - R_fix[2, 0], R_fix[1, 0] - R_fix[0, 1]])
    assert abs(axis @ (up_cam / np.linalg.norm(up_cam))) < 1e-9
