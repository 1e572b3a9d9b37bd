import numpy as np
import pytest

from sufleca.data.noc import (
    annotated_fraction,
    derive_noc,
    keep_frame,
    noc_from_points,
    points_from_noc,
    verify_noc,
)
from sufleca.data.procedural import make_object
from sufleca.errors import InputError
from sufleca.geometry.transforms import rotation_about_axis
from sufleca.render.views import look_at
from sufleca.types import Camera, Transform9D


def test_noc_convention_box_maps_into_unit_cube():
    mesh = make_object("sofa", 2).mesh
    lo, hi = mesh.bounds
    N = noc_from_points(np.stack([lo, hi, (lo + hi) / 2]), mesh)
    ell = mesh.largest_extent
    np.testing.assert_allclose(N[2], [0.5, 0.5, 0.5], atol=1e-6)
    np.testing.assert_allclose(N[1] - N[0], (hi - lo) / ell, atol=1e-6)  # aspect kept
    assert np.isclose((N[1] - N[0]).max(), 1.0)
    np.testing.assert_allclose(points_from_noc(N, mesh), np.stack([lo, hi, (lo + hi) / 2]), atol=1e-6)
    assert np.isnan(noc_from_points(np.full((2, 3), np.nan), mesh)).all()


@pytest.fixture(scope="module")
def rendered_chair():
    from sufleca.render.renderer import Renderer

    cam = Camera(300.0, 300.0, 159.5, 119.5, 320, 240)
    mesh = make_object("chair", 7).mesh
    T_world_from_cad = Transform9D(rotation_about_axis([0, 1, 0], 0.6), np.zeros(3), np.array([0.9, 1.1, 1.05]))
    T_cam_from_world = look_at(np.array([0.6, 1.4, 1.8]), np.array([0, 0.4, 0]), np.array([0, 1.0, 0]))
    from sufleca.geometry.transforms import compose

    T = compose(T_cam_from_world, T_world_from_cad)
    out = Renderer(320, 240).render(cam, [(mesh, T)], far=10.0)
    return cam, mesh, T, out


def test_derived_nocs_equal_rendered_nocs_and_perturbed_poses_are_rejected(rendered_chair):
    cam, mesh, T, out = rendered_chair
    mask = out.instance == 1
    assert mask.sum() > 2000 and mesh.largest_extent < 1.0
    rendered = noc_from_points(out.points_cad, mesh)
    derived = derive_noc(out.depth, mask, cam, T_cam_from_cad=T, mesh=mesh)
    assert np.isnan(derived[~mask]).all()
    ok = verify_noc(derived, rendered, mask)
    assert ok.accepted and ok.mean_error < 0.01 and ok.n_pixels == mask.sum()
    # 10 cm translation
    T_shift = Transform9D(T.R, T.t + np.array([0.1, 0.0, 0.0]), T.s)
    bad = verify_noc(derive_noc(out.depth, mask, cam, T_cam_from_cad=T_shift, mesh=mesh), rendered, mask)
    assert not bad.accepted and bad.mean_error > 0.1
    # 15 degrees about the camera's x axis (through the CAD origin)
    T_rot = Transform9D(rotation_about_axis([1, 0, 0], np.radians(15)) @ T.R, T.t, T.s)
    bad = verify_noc(derive_noc(out.depth, mask, cam, T_cam_from_cad=T_rot, mesh=mesh), rendered, mask)
    assert not bad.accepted and bad.mean_error > 0.1


def test_verify_without_pixels_and_bad_shapes():
    a = np.full((4, 5, 3), np.nan, np.float32)
    res = verify_noc(a, a, np.ones((4, 5), bool))
    assert not res.accepted and res.mean_error == float("inf") and res.n_pixels == 0
    with pytest.raises(InputError):
        verify_noc(a, a[:3], np.ones((4, 5), bool))
    with pytest.raises(InputError):
        derive_noc(np.zeros((4, 5)), np.ones((4, 5), bool), Camera(10, 10, 2, 2, 6, 5),
                   T_cam_from_cad=Transform9D.identity(), mesh=make_object("bin", 0).mesh)


def test_frame_drop_threshold():
    noc = np.full((100, 100, 3), np.nan, np.float32)
    noc[:2, :] = 0.5  # 2.0 %
    assert annotated_fraction(noc) == pytest.approx(0.02) and not keep_frame(noc)
    noc[2, :50] = 0.5  # 2.5 %
    assert keep_frame(noc)
