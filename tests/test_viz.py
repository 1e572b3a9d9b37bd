"""Pictures of results: label placement, scenes with nothing to show."""

import numpy as np

from sufleca.viz import export_scene, label_anchor


def test_label_anchor_lies_inside_an_l_shaped_silhouette():
    """An L-shaped object (a chair's seat and back): its bounding box's corner is off the object, the
    label anchor is on it, in its widest part."""
    sil = np.zeros((100, 120), bool)
    sil[10:90, 10:30] = True  # the tall bar
    sil[60:90, 10:110] = True  # the foot, wider
    u, v = label_anchor(sil)
    assert sil[v, u]
    assert not sil[10, 109]  # the top-right bbox corner: where a corner label would float
    assert 60 <= v < 90  # the centre of the widest part, the foot
    assert label_anchor(np.zeros((5, 5), bool)) is None


def test_export_scene_with_nothing_writes_nothing(tmp_path):
    path = tmp_path / "scene.glb"
    assert export_scene(path, None, []) is False and not path.exists()
    assert export_scene(path, np.zeros((0, 3)), []) is False and not path.exists()
    assert export_scene(path, np.array([[0.0, 0.0, 1.0]]), []) is True
    assert path.read_bytes()[:4] == b"glTF"
