import numpy as np
import pytest

from sufleca.errors import ConfigError, InputError
from sufleca.eval.geometric import (
    GeometricConfig,
    aabb,
    add_s,
    box_iou_3d,
    diameter,
    geometric_metrics,
    icp_rotation_deg,
    sample_surface,
    surface_points,
)
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.render.mesh import Mesh
from sufleca.types import Transform9D

_CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
_CUBE_F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                    [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def box_mesh(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return _CUBE_V * (hi - lo) + lo, _CUBE_F.copy()


def asymmetric_mesh():
    """A slab with an off-centre post and a side block: no symmetry."""
    parts = [box_mesh([-0.5, 0, -0.2], [0.5, 0.1, 0.2]), box_mesh([0.3, 0.1, 0.05], [0.45, 0.8, 0.18]),
             box_mesh([-0.5, 0.1, -0.2], [-0.2, 0.35, 0.0])]
    V, F, off = [], [], 0
    for v, f in parts:
        V.append(v)
        F.append(f + off)
        off += len(v)
    return Mesh(np.concatenate(V), np.concatenate(F), name="asym")


def test_box_iou_known_values():
    unit = np.array([[0, 0, 0], [1, 1, 1]], float)
    assert box_iou_3d(unit, unit) == pytest.approx(1.0)
    assert box_iou_3d(unit, [[0.5, 0, 0], [1.5, 1, 1]]) == pytest.approx(0.5 / 1.5)
    assert box_iou_3d(unit, [[0, 0, 0], [2, 2, 2]]) == pytest.approx(1 / 8)
    assert box_iou_3d(unit, [[2, 2, 2], [3, 3, 3]]) == 0.0
    assert box_iou_3d(unit, [[1, 0, 0], [2, 1, 1]]) == 0.0  # touching faces
    batch = box_iou_3d(np.stack([unit, unit]), np.stack([unit, [[0.5, 0.5, 0.5], [1.5, 1.5, 1.5]]]))
    np.testing.assert_allclose(batch, [1.0, 0.125 / 1.875])
    with pytest.raises(InputError, match="max corner"):
        box_iou_3d([[1, 1, 1], [0, 0, 0]], unit)


def test_aabb_and_diameter():
    np.testing.assert_allclose(aabb(_CUBE_V * 2 - 1), [[-1, -1, -1], [1, 1, 1]])
    assert diameter(_CUBE_V) == pytest.approx(np.sqrt(3))
    assert diameter(np.array([[0, 0, 0], [0, 0, 2.0], [0, 0, 1.0]])) == pytest.approx(2.0)  # degenerate hull


def test_add_s_zero_for_identical_and_matches_brute_force():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(40, 3))
    assert add_s(a, a) == 0.0
    b = rng.normal(size=(55, 3)) + [0.3, 0, 0]
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    diam = np.linalg.norm(b[:, None] - b[None], axis=-1).max()
    ref = 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean()) / diam
    assert add_s(a, b) == pytest.approx(ref, rel=1e-12)
    assert add_s(a, b, gt_diameter=2.0) == pytest.approx(ref * diam / 2.0, rel=1e-12)


def test_sample_surface_lies_on_the_mesh_and_is_area_uniform():
    V, F = box_mesh([0, 0, 0], [2.0, 1.0, 0.5])
    pts = sample_surface(Mesh(V, F), 20000, seed=1)
    on_face = np.isclose(pts, 0) | np.isclose(pts, [2.0, 1.0, 0.5])
    assert np.all(on_face.any(axis=1))
    # faces normal to z (area 2 x 1, twice) hold 4/7 of the area of the box (2, 1 + 1, 0.5 + 0.5)
    frac_z = np.mean(np.isclose(pts[:, 2], 0) | np.isclose(pts[:, 2], 0.5))
    assert frac_z == pytest.approx(4 / 7, abs=0.02)
    np.testing.assert_array_equal(pts, sample_surface(Mesh(V, F), 20000, seed=1))


def test_icp_rot_recovers_a_known_small_rotation():
    mesh = asymmetric_mesh()
    cfg = GeometricConfig(n_points=2000, n_surface_samples=20000)
    gt_pts = surface_points(mesh, None, cfg)
    c = gt_pts.mean(axis=0)
    for deg in (3.0, 8.0):
        R = rotation_about_axis([0.3, 1.0, 0.2], np.radians(deg))
        pred_pts = (gt_pts - c) @ R.T + c
        rot = icp_rotation_deg(pred_pts, gt_pts, max_distance=0.2 * diameter(gt_pts))
        assert rot == pytest.approx(deg, abs=0.05)
    assert icp_rotation_deg(gt_pts, gt_pts, 0.1) == pytest.approx(0.0, abs=1e-6)


def test_geometric_metrics_identity_and_offset():
    mesh = asymmetric_mesh()
    cfg = GeometricConfig(n_points=1500, n_surface_samples=15000)
    T = Transform9D(rotation_about_axis([0, 1, 0], 0.4), np.array([1.0, 0.0, 2.0]), np.array([1.2, 0.9, 1.0]))
    same = geometric_metrics(mesh, T, mesh_gt=mesh, T_world_from_cad_gt=T, config=cfg)
    assert same["iou_3d"] == pytest.approx(1.0) and same["add_s"] == 0.0 and same["add_s_ok"]
    assert same["icp_rot_deg"] == pytest.approx(0.0, abs=1e-6)
    shifted = Transform9D(T.R, T.t + [0.3, 0, 0], T.s)
    far = geometric_metrics(mesh, shifted, mesh_gt=mesh, T_world_from_cad_gt=T, config=cfg)
    assert far["iou_3d"] < 0.8 and far["add_s"] > 0.05


def test_config_and_input_errors():
    with pytest.raises(ConfigError, match="n_points"):
        GeometricConfig(n_points=0)
    with pytest.raises(InputError, match="points_pred"):
        add_s(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(InputError, match="diameter"):
        add_s(np.zeros((4, 3)), np.zeros((4, 3)))
