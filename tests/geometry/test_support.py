"""The surface under an object, and its box set down on it (geometry.support)."""

import numpy as np
import pytest
import trimesh

from sufleca.data.degrade import DegradeConfig, degrade_depth
from sufleca.errors import InputError
from sufleca.geometry.camera import lift_depth
from sufleca.geometry.support import rest_on_support, support_height
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.render.mesh import Mesh
from sufleca.render.renderer import Renderer
from sufleca.render.views import look_at
from sufleca.types import Camera, Transform9D

CAM = Camera(500.0, 500.0, 319.5, 239.5, 640, 480)
BOUNDS = np.array([[-0.3, 0.0, -0.25], [0.3, 0.8, 0.25]])  # a CAD box, origin at its bottom centre, +Y up


def _scene(objects_world):
    """Render meshes placed in a world with +Y up (floor at y = 0) from 1.5 m high, pitched down
    25 degrees; returns the render and the up direction (camera frame)."""
    T_cw = look_at(np.array([0.0, 1.5, 3.0]), np.array([0.0, 1.5 - 3.0 * np.tan(np.deg2rad(25.0)), 0.0]),
                   np.array([0.0, 1.0, 0.0]))
    objs = []
    for mesh, centre in objects_world:
        objs.append((Mesh(mesh.vertices, mesh.faces, name=f"m{len(objs)}"),
                     Transform9D(T_cw.R, T_cw.apply(np.asarray(centre, float)[None])[0], np.ones(3))))
    out = Renderer(CAM.width, CAM.height).render(CAM, objs, near=0.05, far=30.0)
    return out, T_cw.R @ np.array([0.0, 1.0, 0.0])


def _floor():
    return trimesh.creation.box((20.0, 0.02, 20.0)), (0.0, -0.01, 0.0)


def _object_points(out, index, depth=None):
    mask = out.instance == index
    X, _ = lift_depth(out.depth if depth is None else depth, CAM, mask)
    return mask, X


def test_the_floor_under_a_box_whose_bottom_is_hidden():
    """A box standing on the floor, its lower part hidden behind a 35 cm screen in front: the support
    is the floor (0 in the world: -1.5 m along up from the camera), not the box's lowest seen point."""
    floor, fc = _floor()
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    screen = trimesh.creation.box((1.2, 0.35, 0.02))
    out, up = _scene([(floor, fc), (box, (0.0, 0.4, 0.0)), (screen, (0.0, 0.175, 0.5))])
    mask, X = _object_points(out, 2)
    h = support_height(out.depth, CAM, mask, X, up)  # heights are X . up: the floor is 1.5 m below the camera
    assert h is not None and abs(h - (-1.5)) < 0.01
    assert float(np.percentile(X @ up, 2)) > -1.5 + 0.15  # the box's seen bottom is well above it
    # monocular-like depth: the same surface, within a few centimetres of the box's depth error
    noisy = degrade_depth(out.depth, DegradeConfig.preset("mono").depth, 0)
    mask_n = mask & (noisy > 0)
    Xn, _ = lift_depth(noisy, CAM, mask_n)
    hn = support_height(noisy, CAM, mask_n, Xn, up)
    assert hn is not None and abs(hn - float(np.percentile(Xn @ up, 2))) < 0.3


def test_a_display_on_a_desk_rests_on_the_desk():
    """The highest surface under the object wins: a monitor on a desk top 0.75 m high."""
    floor, fc = _floor()
    desk = trimesh.creation.box((1.6, 0.04, 0.8))
    display = trimesh.creation.box((0.5, 0.35, 0.05))
    out, up = _scene([(floor, fc), (desk, (0.0, 0.73, 0.0)), (display, (0.0, 0.75 + 0.175, -0.1))])
    mask, X = _object_points(out, 3)
    h = support_height(out.depth, CAM, mask, X, up)
    assert h is not None and abs(h - (0.75 - 1.5)) < 0.01
    # with the floor within reach too (1 m down), still the desk
    h = support_height(out.depth, CAM, mask, X, up, max_drop=1.0)
    assert h is not None and abs(h - (0.75 - 1.5)) < 0.01
    # the desk's pixels left out (as if they were the object's): the floor
    h = support_height(out.depth, CAM, mask | (out.instance == 2), X, up, max_drop=1.0)
    assert h is not None and abs(h - (-1.5)) < 0.01


def test_no_surface_gives_none():
    """Only a wall behind the object: no horizontal surface, no support."""
    wall = trimesh.creation.box((20.0, 20.0, 0.02))
    box = trimesh.creation.box((0.6, 0.8, 0.5))
    out, up = _scene([(wall, (0.0, 0.0, -2.0)), (box, (0.0, 0.4, 0.0))])
    mask, X = _object_points(out, 2)
    assert support_height(out.depth, CAM, mask, X, up) is None
    assert support_height(out.depth, CAM, mask, X[:5], up) is None  # too few object points
    with pytest.raises(InputError, match="up_cam"):
        support_height(out.depth, CAM, mask, X, np.zeros(3))
    with pytest.raises(InputError, match="mask"):
        support_height(out.depth, CAM, mask[:10], X, up)


def _upright_pose(h_bottom: float, up: np.ndarray, yaw: float = 0.4, s=(1.0, 1.0, 1.0)) -> Transform9D:
    """A pose whose CAD +Y is ``up`` (camera frame) and whose box bottom lies at height ``h_bottom``."""
    x = np.cross(up, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    R = np.c_[x, up, np.cross(x, up)] @ rotation_about_axis(np.array([0.0, 1.0, 0.0]), yaw)
    assert np.allclose(R[:, 1], up)
    t = np.array([0.2, 0.0, 3.0])
    t = t + (h_bottom - t @ up) * up  # the CAD origin (bottom centre) at that height
    return Transform9D(R, t, np.asarray(s, float))


UP = np.array([0.0, -np.cos(0.3), np.sin(0.3)])


def _bottom_top(T: Transform9D) -> tuple[float, float]:
    c = (BOUNDS[0] + BOUNDS[1]) / 2
    lo, hi = c.copy(), c.copy()
    lo[1], hi[1] = BOUNDS[0, 1], BOUNDS[1, 1]
    return float(T.apply(lo[None])[0] @ UP), float(T.apply(hi[None])[0] @ UP)


def test_shift_sets_the_bottom_on_the_support_and_keeps_the_rest():
    T = _upright_pose(-1.35, UP)
    out = rest_on_support(T, BOUNDS, np.array([0, 1.0, 0]), UP, -1.5, X_obj_cam=np.zeros((0, 3)), mode="shift")
    b, t = _bottom_top(out)
    assert abs(b - (-1.5)) < 1e-9 and abs(t - (-1.5 + 0.8)) < 1e-9
    np.testing.assert_allclose(out.R, T.R)
    np.testing.assert_allclose(out.s, T.s)
    np.testing.assert_allclose(out.t - T.t, -0.15 * UP, atol=1e-12)


def test_stretch_keeps_the_top():
    T = _upright_pose(-1.35, UP, s=(1.0, 1.1, 0.9))
    _, top = _bottom_top(T)
    out = rest_on_support(T, BOUNDS, np.array([0, 1.0, 0]), UP, -1.5, X_obj_cam=np.zeros((0, 3)), mode="stretch")
    b, t = _bottom_top(out)
    assert abs(b - (-1.5)) < 1e-9 and abs(t - top) < 1e-9
    assert out.s[0] == T.s[0] and out.s[2] == T.s[2] and out.s[1] > T.s[1]


def test_auto_stretches_only_when_the_top_is_seen():
    T = _upright_pose(-1.35, UP)
    _, top = _bottom_top(T)
    seen_top = np.array([[0.0, 0.0, 0.0]]) + top * UP  # points whose highest lies at the box's top
    stretched = rest_on_support(T, BOUNDS, np.array([0, 1.0, 0]), UP, -1.5, X_obj_cam=np.repeat(seen_top, 10, 0), mode="auto")
    assert abs(_bottom_top(stretched)[1] - top) < 1e-9
    low_top = np.repeat(seen_top - 0.3 * UP, 10, 0)  # the top not seen (cut or hidden): shift
    shifted = rest_on_support(T, BOUNDS, np.array([0, 1.0, 0]), UP, -1.5, X_obj_cam=low_top, mode="auto")
    np.testing.assert_allclose(shifted.s, T.s)
    assert abs(_bottom_top(shifted)[0] - (-1.5)) < 1e-9


def test_left_alone_when_tilted_or_far_or_a_cad_axis_is_not_up():
    T = _upright_pose(-1.35, UP)
    tilted = Transform9D(rotation_about_axis(np.array([1.0, 0, 0]), np.deg2rad(30)) @ T.R, T.t, T.s)
    assert rest_on_support(tilted, BOUNDS, np.array([0, 1.0, 0]), UP, -1.5, X_obj_cam=np.zeros((0, 3))) is tilted
    assert rest_on_support(T, BOUNDS, np.array([0, 1.0, 0]), UP, -1.8, X_obj_cam=np.zeros((0, 3)), max_snap=0.3) is T
    with pytest.raises(InputError, match="up_cad"):
        rest_on_support(T, BOUNDS, np.array([0, 1.0, 1.0]), UP, -1.5, X_obj_cam=np.zeros((0, 3)))
    with pytest.raises(InputError, match="mode"):
        rest_on_support(T, BOUNDS, np.array([0, 1.0, 0]), UP, -1.5, X_obj_cam=np.zeros((0, 3)), mode="drop")
