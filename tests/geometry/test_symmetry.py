"""geometry.symmetry: a CAD's symmetry about up from its surface, on meshes whose symmetry is known."""

import numpy as np
import pytest
import trimesh

from sufleca.geometry.symmetry import mesh_up_symmetry_order, sample_surface


def _order(mesh: trimesh.Trimesh) -> int:
    return mesh_up_symmetry_order(mesh.vertices, mesh.faces, seed=1)


@pytest.mark.parametrize("make, order", [
    (lambda: trimesh.creation.cylinder(radius=0.3, height=0.8, sections=64,
                                       transform=trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])), 36),
    (lambda: trimesh.creation.box((0.6, 0.8, 0.6)), 4),
    (lambda: trimesh.creation.box((1.2, 0.8, 0.6)), 2),
])
def test_symmetric_solids(make, order):
    assert _order(make()) == order


def test_an_l_shape_and_an_off_centre_box_have_none():
    a = trimesh.creation.box((1.0, 0.4, 0.3), transform=trimesh.transformations.translation_matrix([0.35, 0, 0]))
    b = trimesh.creation.box((0.3, 0.4, 1.0), transform=trimesh.transformations.translation_matrix([0, 0, 0.35]))
    assert _order(trimesh.util.concatenate([a, b])) == 1
    # symmetric in shape but not about the CAD origin's up axis: a turn moves it, so no equivalence
    off = trimesh.creation.box((0.6, 0.8, 0.6), transform=trimesh.transformations.translation_matrix([0.5, 0, 0]))
    assert _order(off) == 1


def test_samples_lie_on_the_surface_and_are_seeded():
    box = trimesh.creation.box((1.0, 2.0, 3.0))
    p = sample_surface(box.vertices, box.faces, 500, seed=3)
    assert np.allclose(np.abs(p).max(axis=0), [0.5, 1.0, 1.5])
    on_face = np.isclose(np.abs(p), [0.5, 1.0, 1.5]).any(axis=1)
    assert on_face.all() and np.array_equal(p, sample_surface(box.vertices, box.faces, 500, seed=3))
